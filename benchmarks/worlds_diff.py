"""Two runs of benchmarks.worlds compared world by world: which worlds changed at all, which
changed outcome, and by how much the time to goal and the followers' errors moved.

    python -m benchmarks.worlds_diff BEFORE/worlds.json AFTER/worlds.json [BEFORE2 AFTER2 ...]

A world is changed when any of its figures differs (sim time, time to goal, final distance,
the followers' commanded median and max, nominal max).  Pairs are read in order; worlds
in only one file of a pair are counted as missing, not compared.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

FIGURES = ("sim_time", "time_to_goal", "final_distance_to_goal", "commanded_median",
           "commanded_max", "nominal_max")


def _worlds(path: str) -> dict[str, dict]:
    try:
        return {w["world"]: w for w in json.loads(Path(path).read_text())["worlds"]}
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"python -m benchmarks.worlds_diff: {path}: not a worlds.json of "
              f"benchmarks.worlds ({type(e).__name__})", file=sys.stderr)
        raise SystemExit(2) from None


def _worst(values) -> float | None:
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def compare(pairs: list[tuple[str, str]]) -> dict:
    changed: dict[str, list[str]] = {}
    outcome: list[tuple[str, str | None, str | None]] = []
    deltas: dict[str, list[float]] = {"time_to_goal": [], "worst_median": [], "worst_max": []}
    total = missing = 0
    for before, after in pairs:
        a, b = _worlds(before), _worlds(after)
        missing += len(a.keys() ^ b.keys())
        for name in sorted(a.keys() & b.keys()):
            wa, wb = a[name], b[name]
            total += 1
            if all(wa.get(f) == wb.get(f) for f in FIGURES):
                continue
            changed.setdefault(wa["family"], []).append(name)
            if wa.get("cause") != wb.get("cause"):
                outcome.append((name, wa.get("cause"), wb.get("cause")))
            for key, fa, fb in (("time_to_goal", wa.get("time_to_goal"), wb.get("time_to_goal")),
                                ("worst_median", _worst(wa.get("commanded_median") or []),
                                 _worst(wb.get("commanded_median") or [])),
                                ("worst_max", _worst(wa.get("commanded_max") or []),
                                 _worst(wb.get("commanded_max") or []))):
                if fa is not None and fb is not None and fa != fb:
                    deltas[key].append(fb - fa)
    return {"worlds": total, "missing": missing, "changed": changed, "outcome_changed": outcome,
            "deltas": deltas}


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 2 or len(args) % 2:
        print("python -m benchmarks.worlds_diff: give BEFORE AFTER pairs of worlds.json files",
              file=sys.stderr)
        return 2
    r = compare(list(zip(args[::2], args[1::2])))
    n = sum(len(v) for v in r["changed"].values())
    print(f"{n} of {r['worlds']} worlds changed" + (f" ({r['missing']} in one file only)"
                                                      if r["missing"] else ""))
    for fam, names in r["changed"].items():
        print(f"  {fam}: {len(names)}")
    print(f"outcome changed: {len(r['outcome_changed'])}")
    for name, a, b in sorted(r["outcome_changed"]):
        print(f"  {name}: {a or 'ok'} -> {b or 'ok'}")
    for key, label in (("time_to_goal", "time to goal (s)"),
                       ("worst_median", "worst follower's commanded median (m)"),
                       ("worst_max", "worst follower's commanded max (m)")):
        d = np.asarray(r["deltas"][key])
        if len(d):
            print(f"{label}: {len(d)} changed, after - before {d.min():+.4f} .. {d.max():+.4f}, "
                  f"median |change| {np.median(np.abs(d)):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
