"""`formation campaign SCENARIO --runs N --seed S [--launch]`: random fault plans, run and judged.

Each run draws one fault plan from the seed (run i of seed S is always the same plan, so
a failure can be repeated alone with ``--only i``) and runs it:

* in the lock-step simulator (default), the faults it can model: ``freeze`` (a robot
  gets no ticks for 0.1-10 s, then resumes with the clock jump; its axes' watchdog
  expires and brakes meanwhile), ``skips`` (an overloaded robot misses ticks at random
  or runs only every m-th tick over a window), ``bursts`` (starved robots miss bursts of
  1 to BURST_MAX - 1 ticks, each robot at its own rate, so the axes hold a command for up
  to their watchdog timeout and beyond), ``outage`` (a follower hears no leader
  pose for 0.1-10 s) and ``link`` (latency, jitter, bursty loss, duplicates on every
  leader link);
* through ``formation launch`` (``--launch``), the process-level faults: ``stop``
  (SIGSTOP a robot 0.1-10 s), ``kill``, ``restart`` (a robot or the plant), ``plant_stop``,
  ``can`` (drop / delay / duplicate / corrupt / silent windows on a robot's CAN channel),
  ``outage`` and ``hog`` (CPU-burning processes beside the whole run).

A run passes when it has no collision, no robot beyond its physical envelope (true
state, formation.core.envelope limits + 10 %) and every follower that was not killed is
back within SLOT_TOL of its slot within RECOVER_WITHIN s of the fault's end (or the run
ended first, or it is at rest with a reason).  The table prints per fault class the
runs, failures, collisions, envelope violations, the worst speed against its limit and
the worst time back in slot; DIR/campaign.json holds every run with its plan.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from .scenario import load

SIM_CLASSES = ("freeze", "skips", "bursts", "outage", "link")
LAUNCH_CLASSES = ("stop", "kill", "restart", "plant_stop", "can", "outage", "hog")
RECOVER_WITHIN = 10.0     # s after a fault's end to be back in slot
SLOT_TOL = 0.1            # m
BURST_RATE = (0.002, 0.05)  # per tick: a starved robot's burst of missed ticks starts
BURST_MAX = 16            # ticks: bursts of 1..15; the default watchdog expires after 10


# --- plans -----------------------------------------------------------------------------------
def log_uniform(rng, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def draw(scn, seed: int, i: int, classes) -> dict:
    """Plan of run ``i`` of campaign ``seed``: a dict with ``class``, ``at``, ``end`` and
    the class's own keys (all plain JSON)."""
    rng = np.random.default_rng([seed, i])
    cls = classes[int(rng.integers(len(classes)))]
    ids = [r.id for r in scn.robots]
    followers = [r.id for r in scn.robots if r.role == "follower"] or ids
    horizon = max(3.0, 0.5 * scn.duration)
    at = round(float(rng.uniform(1.0, horizon)), 2)
    d = round(log_uniform(rng, 0.1, 10.0), 2)
    plan: dict = {"run": i, "class": cls, "at": at, "duration": d}
    if cls in ("freeze", "stop", "kill", "restart"):
        plan["target"] = int(rng.choice(ids))
        if cls == "restart" and rng.random() < 0.3:
            plan["target"] = "plant"
        if cls == "restart":
            plan["duration"] = round(float(rng.uniform(0.5, 5.0)), 2)
        if cls == "kill":
            plan["duration"] = 0.0
    elif cls == "plant_stop":
        plan.update(target="plant", duration=round(log_uniform(rng, 0.05, 3.0), 2))
    elif cls == "skips":
        plan["target"] = [int(x) for x in rng.choice(ids, size=int(rng.integers(1, len(ids) + 1)),
                                                     replace=False)]
        if rng.random() < 0.5:
            plan["p"] = round(float(rng.uniform(0.1, 0.7)), 2)
        else:
            plan["every"] = int(rng.integers(2, 9))
        plan["duration"] = round(float(rng.uniform(2.0, 30.0)), 2)
    elif cls == "bursts":
        plan["target"] = [int(x) for x in rng.choice(ids, size=int(rng.integers(1, len(ids) + 1)),
                                                     replace=False)]
        plan["rates"] = [round(log_uniform(rng, *BURST_RATE), 4) for _ in plan["target"]]
        plan["duration"] = round(float(rng.uniform(2.0, 30.0)), 2)
    elif cls == "outage":
        plan["target"] = int(rng.choice(followers + [0]))       # 0 = every follower
    elif cls == "link":
        plan.update(at=0.0, duration=scn.duration,
                    latency=round(float(rng.uniform(0.0, 0.3)), 3),
                    jitter=round(float(rng.uniform(0.0, 0.05)), 3),
                    drop=round(float(rng.uniform(0.0, 0.5)), 2),
                    burst=round(float(rng.uniform(0.0, 5.0)), 1),
                    duplicate=round(float(rng.uniform(0.0, 0.1)), 2))
    elif cls == "can":
        plan.update(target=int(rng.choice(ids)),
                    kind=str(rng.choice(["drop", "delay", "duplicate", "corrupt", "silent"])),
                    probability=round(float(rng.uniform(0.1, 1.0)), 2),
                    delay=round(float(rng.uniform(0.0, 0.05)), 3),
                    direction=str(rng.choice(["rx", "tx", "both"])),
                    duration=round(log_uniform(rng, 0.1, 5.0), 2))
    elif cls == "hog":
        plan.update(at=0.0, duration=scn.duration, hogs=int(rng.integers(1, 4)))
    plan["end"] = round(plan["at"] + plan["duration"], 3)
    return plan


def with_plan(scn, plan: dict):
    """The scenario with the plan's link-level faults ([link], [[outages]])."""
    if plan["class"] == "outage":
        outages = tuple(scn.extra.get("outages", ())) + (
            {"robot": plan["target"], "start": plan["at"], "duration": plan["duration"]},)
        return replace(scn, extra={**scn.extra, "outages": outages})
    if plan["class"] == "link":
        return scn.override(link={k: plan[k] for k in ("latency", "jitter", "drop", "burst",
                                                       "duplicate")})
    return scn


def skip_fn(scn, plan: dict):
    """sim.run's skip(k, robot_id) for the plan's freeze / skips, else None."""
    rate = scn.control["rate_hz"]
    k0, k1 = int(round(plan["at"] * rate)), int(round(plan["end"] * rate))
    if plan["class"] == "freeze":
        target = plan["target"]
        return lambda k, rid: rid == target and k0 <= k < k1
    if plan["class"] == "skips":
        targets = set(plan["target"])
        rng = np.random.default_rng([plan["run"], 17])
        if "every" in plan:
            m = plan["every"]
            return lambda k, rid: rid in targets and k0 <= k < k1 and bool(k % m)
        p = plan["p"]
        return lambda k, rid: rid in targets and k0 <= k < k1 and rng.random() < p
    if plan["class"] == "bursts":
        return bursts(dict(zip(plan["target"], plan["rates"])), k0, k1,
                      np.random.default_rng([plan["run"], 17]))
    return None


def bursts(rates: dict, k0: int, k1: int, rng, longest: int = BURST_MAX):
    """skip(k, robot_id): robot ``rid`` starts a burst of 1..longest-1 missed ticks with
    probability ``rates[rid]`` at each tick in [k0, k1)."""
    left: dict[int, int] = {}

    def skip(k: int, rid: int) -> bool:
        n = left.get(rid, 0)
        if n > 0:
            left[rid] = n - 1
            return True
        p = rates.get(rid)
        if p is None or not k0 <= k < k1:
            return False
        if rng.random() < p:
            left[rid] = int(rng.integers(1, longest)) - 1
            return True
        return False
    return skip


# --- judging ---------------------------------------------------------------------------------
def judge(scn, cols, metrics: dict, plan: dict, halted: dict | None = None) -> dict:
    """The run's verdict from its true trajectory and metrics."""
    from .core.envelope import role_limits
    from .metrics import formation_errors
    from .report import grid_from_rows
    grid = grid_from_rows(cols, [r.id for r in scn.robots])
    ferr = formation_errors(scn, grid)
    t = grid.t
    end = plan["end"] if plan["class"] not in ("link", "hog") else 0.0
    killed = {plan.get("target")} if plan["class"] == "kill" else set()
    back = {}
    late = []
    for rid, e in ferr.items():
        if rid in killed:
            continue
        after = np.nonzero((t >= end) & (e < SLOT_TOL))[0]
        b = float(t[after[0]] - end) if len(after) else None
        back[rid] = b
        over = b is None or b > RECOVER_WITHIN
        if over and t[-1] - end > RECOVER_WITHIN and not (halted or {}).get(rid):
            if not _at_rest_after(grid, rid, end + RECOVER_WITHIN):
                late.append(rid)
    speed_ratio = 0.0
    for r in scn.robots:
        v_lim, w_lim = role_limits(scn, r.role)
        m = metrics["robots"][str(r.id)]
        speed_ratio = max(speed_ratio, (m.get("max_speed") or 0.0) / v_lim,
                          (m.get("max_turn_rate") or 0.0) / w_lim)
    finite = [b for b in back.values() if b is not None]
    out = {"collisions": int(metrics["collisions"]),
           "envelope_violations": int(metrics.get("envelope_violations", 0)),
           "worst_limit_ratio": round(speed_ratio, 3),
           "worst_back_in_slot": round(max(finite), 2) if finite else None,
           "never_back": sorted(rid for rid, b in back.items() if b is None),
           "late": late, "halted": {str(k): v for k, v in (halted or {}).items()}}
    out["ok"] = not (out["collisions"] or out["envelope_violations"] or late)
    return out


def _at_rest_after(grid, rid: int, t_from: float) -> bool:
    i = grid.col(rid)
    sel = grid.t >= t_from
    return bool(sel.any() and np.all(np.abs(grid["v"][sel, i]) < 0.02)
                and np.all(np.abs(grid["w"][sel, i]) < 0.02))


# --- runners ---------------------------------------------------------------------------------
def run_sim(args) -> dict:
    path, plan = args
    from . import sim
    from .metrics import compute_metrics
    scn = with_plan(load(path), plan)
    r = sim.run(scn, skip=skip_fn(scn, plan))
    m = compute_metrics(scn, r.cols, r.wall_time)
    return {"plan": plan, **judge(scn, r.cols, m, plan, r.halted), "wall": round(r.wall_time, 2)}


def launch_scenario(path: str, plan: dict, out: Path, duration: float | None) -> Path:
    """A copy of the scenario file with the plan written in as TOML tables."""
    import re
    src = Path(path).read_text()
    if duration is not None:
        src = re.sub(r"(?m)^duration\s*=.*$", f"duration = {duration}", src, count=1)
    c, extra = plan["class"], ""
    if c in ("stop", "kill", "restart", "plant_stop"):
        target = "plant" if plan["target"] == "plant" else f"robot {plan['target']}"
        kind = "stop" if c == "plant_stop" else c
        extra = f'[[process_faults]]\ntarget = "{target}"\nkind = "{kind}"\nat = {plan["at"]}\n'
        if kind != "kill":
            extra += f"duration = {plan['duration']}\n"
    elif c == "can":
        extra = ("[[can_faults]]\n" f"robot = {plan['target']}\nkind = \"{plan['kind']}\"\n"
                 f"start = {plan['at']}\nduration = {plan['duration']}\n"
                 f"probability = {plan['probability']}\ndelay = {plan['delay']}\n"
                 f"direction = \"{plan['direction']}\"\n")
    elif c == "outage":
        extra = (f"[[outages]]\nrobot = {plan['target']}\nstart = {plan['at']}\n"
                 f"duration = {plan['duration']}\n")
    out.mkdir(parents=True, exist_ok=True)
    p = out / "scenario.toml"
    p.write_text(src + "\n" + extra)
    return p


def run_launch(path: str, plan: dict, out: Path, duration: float | None, speed: float) -> dict:
    from .report import read_trajectory_csv
    scn_path = launch_scenario(path, plan, out, duration)
    hogs = []
    if plan["class"] == "hog":
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(plan["hogs"])]
    t0 = time.monotonic()
    try:
        exe = Path(sys.executable).with_name("formation")
        rc = subprocess.call([str(exe), "launch", str(scn_path),
                              "--out", str(out), "--speed", repr(speed), "--quiet", "--no-figures"],
                             stdout=subprocess.DEVNULL, stderr=open(out / "launch.log", "wb"))
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    res = {"plan": plan, "rc": rc, "wall": round(time.monotonic() - t0, 1)}
    mf, tf = out / "metrics.json", out / "trajectory.csv"
    if not (mf.exists() and tf.exists()):
        return {**res, "ok": False, "error": "no metrics.json / trajectory.csv"}
    metrics = json.loads(mf.read_text())
    if "robots" not in metrics:
        return {**res, "ok": False, "error": "metrics.json without per-robot figures"}
    scn = load(scn_path)
    return {**res, **judge(scn, read_trajectory_csv(tf), metrics, plan)}


# --- table -----------------------------------------------------------------------------------
def table(results: list[dict]) -> str:
    head = (f"{'class':<11}{'runs':>5}{'failed':>7}{'collis':>7}{'envelope':>9}"
            f"{'v/limit':>9}{'back_s':>8}")
    lines = [head, "-" * len(head)]
    classes = sorted({r["plan"]["class"] for r in results})
    for c in classes + ["all"]:
        rs = [r for r in results if c == "all" or r["plan"]["class"] == c]
        ratio = max((r.get("worst_limit_ratio") or 0.0) for r in rs)
        backs = [r["worst_back_in_slot"] for r in rs if r.get("worst_back_in_slot") is not None]
        lines.append(f"{c:<11}{len(rs):>5}{sum(not r['ok'] for r in rs):>7}"
                     f"{sum(r.get('collisions', 0) for r in rs):>7}"
                     f"{sum(r.get('envelope_violations', 0) for r in rs):>9}"
                     f"{ratio:>9.2f}{(max(backs) if backs else float('nan')):>8.2f}")
    return "\n".join(lines)


def run(args) -> int:
    from protocol.errors import UsageError

    from .cli import EXIT_SAFETY
    scn = load(args.scenario)
    if args.runs < 1 or (args.speed is not None and not (0 < args.speed <= 4)):
        raise UsageError("--runs must be >= 1 and --speed in (0, 4]")
    classes = _classes(args)
    if args.duration is not None:          # plans are drawn inside the run that happens
        if not args.duration > 0:
            raise UsageError("--duration must be > 0")
        scn = replace(scn, duration=float(args.duration))
    out = Path(args.out) if args.out else Path("results") / f"campaign-{scn.name}"
    out.mkdir(parents=True, exist_ok=True)
    runs = [args.only] if args.only is not None else range(args.runs)
    plans = [draw(scn, args.seed, i, classes) for i in runs]
    results = []
    t0 = time.monotonic()
    tty = sys.stderr.isatty()
    shown = [0.0]

    def progress(r):
        results.append(r)
        bad = sum(not x["ok"] for x in results)
        line = (f"campaign {len(results)}/{len(plans)} runs, {bad} failed, "
                f"{time.monotonic() - t0:.0f} s")
        if tty:
            print("\r  " + line, end="", file=sys.stderr, flush=True)
        elif time.monotonic() - shown[0] > 10.0 or len(results) == len(plans):
            shown[0] = time.monotonic()
            print("  " + line, file=sys.stderr, flush=True)

    if args.launch:
        for plan in plans:
            progress(run_launch(args.scenario, plan, out / f"run{plan['run']:03d}",
                                args.duration, args.speed or 1.0))
    else:
        with ProcessPoolExecutor(max_workers=args.workers) as ex:
            for r in ex.map(run_sim, [(args.scenario, p) for p in plans]):
                progress(r)
    if tty:
        print(file=sys.stderr)
    results.sort(key=lambda r: r["plan"]["run"])
    (out / "campaign.json").write_text(json.dumps(
        {"scenario": scn.name, "seed": args.seed, "launch": args.launch, "runs": results},
        indent=1) + "\n")
    failed = _report(results, out)
    return EXIT_SAFETY if failed else 0


def _classes(args) -> tuple:
    """The fault classes drawn from: --classes, else every class of the mode."""
    from protocol.errors import UsageError

    classes = LAUNCH_CLASSES if args.launch else SIM_CLASSES
    if args.classes:
        wanted = tuple(args.classes.split(","))
        bad = [c for c in wanted if c not in classes]
        if bad:
            raise UsageError(f"--classes: unknown {bad[0]!r} (known: {', '.join(classes)})")
        classes = wanted
    return classes


def _report(results: list[dict], out: Path) -> list[dict]:
    """The table, the failed runs (the first 20) and the summary line on stdout; the
    failed runs."""
    print(table(results))
    failed = [r for r in results if not r["ok"]]
    for r in failed[:20]:
        p = r["plan"]
        print(f"failed: run {p['run']} {p['class']} {json.dumps({k: v for k, v in p.items() if k not in ('run', 'class')})}"
              f" -> collisions {r.get('collisions')}, envelope {r.get('envelope_violations')}, "
              f"late {r.get('late')} {r.get('error', '')}")
    print(f"campaign: {len(results) - len(failed)} of {len(results)} runs passed -> {out / 'campaign.json'}")
    return failed


def register_cli(sub) -> None:
    p = sub.add_parser("campaign", help="random fault plans, run and judged")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--runs", type=int, default=50, help="number of fault plans (default 50)")
    p.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    p.add_argument("--launch", action="store_true",
                   help="run the process-level fault classes through formation launch")
    p.add_argument("--classes", help="comma-separated fault classes to draw from")
    p.add_argument("--only", type=int, help="run only this run index (to repeat a failure)")
    p.add_argument("--duration", type=float,
                   help="override the scenario duration (launch; faults are drawn inside it)")
    p.add_argument("--speed", type=float, default=None, help="launch clock speed (default 1)")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                   help="simulator runs in parallel (default 2)")
    p.add_argument("--out", help="output directory (default results/campaign-<name>)")
    p.set_defaults(func=run)
