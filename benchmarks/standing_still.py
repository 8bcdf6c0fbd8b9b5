"""A team at rest in a mover's way: what happens with the run taken to its full duration.

    python benchmarks/standing_still.py DIR      (DIR: scenario files, e.g. from
                                                  formation worlds crossing --seeds 0-49)

Runs every scenario in DIR twice in the lock-step simulator (the chain frame on): once as
it is, and once with the end rule off, so the run goes on to its duration even when every
robot is done.  Prints how many runs end before the first mover comes within its radius +
body + 0.2 m of a robot's place at rest (the margin in s), and how many of the full-length
runs have a collision.  Run as a script, so that ``PYTHONPATH=<another checkout>`` measures
that checkout's ``formation`` (the tree before a change) on the same files.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import formation.core.end_rule as end_rule
from formation import sim
from formation.metrics import compute_metrics
from formation.scenario import load


def first_arrival(scn) -> float:
    """The first time a mover comes within its radius + body + 0.2 m of a robot's place
    at rest (the robots' start offsets from the leader, at the leader's goal)."""
    lead = scn.leaders[0]
    places = [(lead.goal[0] + r.start[0] - lead.start[0], lead.goal[1] + r.start[1] - lead.start[1])
              for r in scn.robots]
    body = float(scn.robot["body_radius"])
    first = math.inf
    for o in scn.obstacles:
        for k in range(int(scn.duration / 0.05)):
            t = k * 0.05
            p = (o.center[0] + o.velocity[0] * t, o.center[1] + o.velocity[1] * t)
            if min(math.dist(p, q) for q in places) < o.radius + body + 0.2:
                first = min(first, t)
                break
    return first


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    a = ap.parse_args(argv)
    files = sorted(a.dir.glob("*.toml"))
    if not files:
        ap.error(f"no scenario files in {a.dir}")
    chain = lambda agent: agent.use_chain_frame()       # noqa: E731
    margins, hit = [], []
    update = end_rule.EndRule.update
    for k, f in enumerate(files, 1):
        scn = load(f)
        end_rule.EndRule.update = update
        r = sim.run(scn, configure=chain)
        margins.append(first_arrival(scn) - r.sim_time)
        end_rule.EndRule.update = lambda self, k, all_done: False
        full = sim.run(scn, configure=chain)
        if compute_metrics(scn, full.cols, full.wall_time)["collisions"]:
            hit.append(scn.name)
        print(f"\r  {k}/{len(files)} {scn.name}", end="", file=sys.stderr, flush=True)
    end_rule.EndRule.update = update
    print(file=sys.stderr)
    margins.sort()
    n = len(margins)
    print(f"runs that end before the first mover reaches a place: {sum(m > 0 for m in margins)}/{n}"
          f" (by {margins[0]:.1f} / {margins[n // 2]:.1f} / {margins[-1]:.1f} s, min / median / max)")
    print(f"runs to the full duration with a collision: {len(hit)}/{n} {' '.join(hit)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
