"""Scale: how many robots (plant + N robot processes at 100 Hz) this machine runs.

    python -m benchmarks.scale [--sizes 3,6,10,15,20,25] [--duration 60] [--out DIR]
                               [--poses near|all|near,all] [--speed X] [--json FILE]
                               [--scenario FILE]

``--scenario FILE`` runs that scenario's team (e.g. scenarios/two-chains-16.toml, the
sixteen processes of issue 14's bar) with the same baselines alongside, instead of the V
formations.

Per size it also reports the pose samples received per robot per (clock) second
(``rx_per_robot_per_s``, issue 14); ``--poses all`` runs the robots with every pose at
the full rate (``FORMATION_POSES=all``, the rule before issue 14), ``near,all`` both in
one run; ``--speed 0.25`` runs the same ticks and keys at a quarter of the CPU (where 1x
overloads the machine and the senders skip ticks).

For each N (upward, stopping at the first failure) the V formation
``formation.generate.v_formation(N)`` is written as TOML and run with
``formation launch SCENARIO --out DIR --no-figures`` (real time).  While it runs, every
second, the CPU time of each process (``/proc/<pid>/stat`` utime + stime of the pids in
``processes.json``) is sampled; CPU per process = its CPU seconds over the wall seconds of
the run phase (from the launcher's "ready" line to the last sample).

Alongside every size a bare 100 Hz sleep loop (benchmarks.loop_timing, the robots'
scheduling policy) runs as the same-minute baseline of the machine's own noise; its
overruns and jitter are recorded with the size.  Next to it runs the *floor process*
(benchmarks.floor, issue 14 point 5): a bare Python process with a Zenoh session on the
launch's endpoint, the robots' 100 Hz loop, a pull of the same pose keys robot
``--floor-as`` (default 2) subscribes to (its leader's at the full rate, the
neighbourhood's cells), one loopback UDP datagram sent and received and one 56-byte put
per tick.  Its CPU by thread is sampled like the robots' (``/proc/<pid>/task/<tid>/stat``,
over the same seconds: only while the robots run), and the size reports, for the robots
and for the floor: CPU by thread (``main`` = the loop thread, ``python`` = Zenoh's Python
callback thread, ``rx``/``tx``/``acc``/``net``/``app`` = Zenoh's runtime), samples
received per second, overruns and pose age p99; and ``cpu_robot_over_floor``, CPU per
robot process over the floor's.

A size passes when the launch exits 0, every robot ran at least 95 % of its ticks, the
robots' loops had zero overruns in total, and the followers' leader-pose age p99
(pooled, see benchmarks.pose_age) is under the limit (10 ms) -- the age used is named by
``--age`` (``pub_rx``: the leader's put -> the follower's receive, default; ``tick_rx``:
the leader's tick -> receive; ``use``: the leader's tick -> the follower tick that uses it;
``e2e``: the leader's tick -> the follower's torque frame).  All four are recorded, and the
largest N under each of them is reported too.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.floor import threads as _thread_cpu
from benchmarks.pose_age import stack_ages
from formation.generate import to_toml, v_formation

ROOT = Path(__file__).resolve().parents[1]
AGE_LIMIT_MS = 10.0
AGES = ("pub_rx", "tick_rx", "use", "e2e")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_seconds(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
        return (int(rest[11]) + int(rest[12])) / CLK_TCK      # utime, stime (fields 14, 15)
    except (OSError, IndexError, ValueError):
        return None


def _by_name(first: dict, last: dict, seconds: float) -> dict[str, float]:
    """Fraction of a CPU per thread name between two snapshots of :func:`_thread_cpu`;
    ``last`` keeps a thread that ended at its last value (so an exit is not a negative)."""
    out: dict[str, float] = {}
    for tid, (name, c2) in last.items():
        c1 = first.get(tid, (name, 0.0))[1]
        out[name] = out.get(name, 0.0) + (c2 - c1) / seconds
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def rx_rates(out: Path, n: int, rate_hz: float) -> dict:
    """Pose samples that reached each robot's callbacks per second of its run (issue 14):
    ``rx_pose`` (full-rate keys) + ``rx_near`` (the neighbourhood's cells), over the
    loop's run time ((executed + skipped ticks) / rate).  Mean and max over the robots;
    ``put_share``: the robots' executed ticks over all their ticks (below 1 the machine
    was overloaded and the senders put less than they would)."""
    per = {}
    done = total = 0
    for rid in range(1, n + 1):
        try:
            tj = json.loads((out / f"timing-robot{rid}.json").read_text())
        except (OSError, ValueError):
            continue
        c = tj.get("counters", {})
        loop = tj.get("loop") or {}
        ticks = (loop.get("ticks") or 0) + (loop.get("skipped") or 0)
        if ticks:
            per[rid] = (c.get("rx_pose", 0) + c.get("rx_near", 0)) / (ticks / rate_hz)
            done += loop.get("ticks") or 0
            total += ticks
    vals = list(per.values())
    return {"mean": sum(vals) / len(vals) if vals else None, "max": max(vals) if vals else None,
            "put_share": done / total if total else None, "per_robot": per}


def _start_floor(out: Path, toml: Path, n: int, duration: float, speed: float, as_robot: int | None):
    """The floor process on the launch's Zenoh endpoint and team (from processes.json)."""
    from benchmarks.loop_timing import default_priority
    procs = json.loads((out / "processes.json").read_text())
    endpoint = (procs.get("zenoh") or {}).get("endpoint")
    if not endpoint or not str(endpoint).startswith("tcp/127.0.0.1:"):
        return None                     # a secured or unknown endpoint: no floor
    k = as_robot if as_robot is not None else (2 if n >= 2 else 1)
    return subprocess.Popen([sys.executable, "-m", "benchmarks.floor", "--connect", endpoint,
                             "--team", procs["team"], "--scenario", str(toml), "--as-robot", str(k),
                             "--epoch", repr(procs["epoch"]), "--speed", repr(procs.get("speed", speed)),
                             "--duration", repr(duration / speed + 60.0),
                             "--rt-priority", str(default_priority(None))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _end_child(p, timeout: float = 30.0):
    """SIGTERM (it prints what it measured), its last stdout line as JSON (None if none)."""
    if p is None:
        return None
    try:
        if p.poll() is None:
            p.terminate()
        o, _ = p.communicate(timeout=timeout)
        return json.loads(o.strip().splitlines()[-1]) if p.returncode == 0 else None
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        return None
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def run_size(n: int, duration: float, out: Path, rate_hz: float = 100.0, age: str = "pub_rx",
             scn=None, poses: str = "near", speed: float = 1.0, floor: bool = True,
             floor_as: int | None = None) -> dict:
    scn = scn or v_formation(n, duration=duration)
    if rate_hz != scn.control["rate_hz"]:
        scn = scn.override(control={"rate_hz": rate_hz})
    out.mkdir(parents=True, exist_ok=True)
    toml = out / f"{scn.name}.toml"
    toml.write_text(to_toml(scn))
    cmd = [sys.executable, "-m", "formation.cli", "launch", str(toml), "--out", str(out), "--no-figures"]
    if speed != 1.0:                    # a slower clock: the same ticks and keys per clock s
        cmd += ["--speed", repr(speed)]
    t_start = time.monotonic()
    # the machine's own noise in the same minute: a bare 100 Hz sleep loop at the robots'
    # scheduling policy, over the launch's start-up and run
    from benchmarks.loop_timing import default_priority
    bare = subprocess.Popen([sys.executable, "-m", "benchmarks.loop_timing", "--child", "bare",
                             "--rate", repr(rate_hz), "--duration", repr(duration / speed + 15.0),
                             "--start-at", repr(time.monotonic() + 1.0),
                             "--rt-priority", str(default_priority(None))],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    env = dict(os.environ)
    if poses == "all":                  # every pose at the full rate (before issue 14)
        env["FORMATION_POSES"] = "all"
    else:
        env.pop("FORMATION_POSES", None)
    launcher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                cwd=ROOT, env=env)
    ready = threading.Event()
    err_lines: list[str] = []

    def read_err():
        for line in launcher.stderr:
            err_lines.append(line.rstrip())
            if "ready after" in line:
                ready.set()

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    pids: dict[str, int] = {}
    first: dict[str, tuple[float, float]] = {}
    last: dict[str, tuple[float, float]] = {}
    first_threads: dict[str, dict[int, tuple[str, float]]] = {}   # per process, per tid
    last_threads: dict[str, dict[int, tuple[str, float]]] = {}
    t_ready = None
    t_robots_last = None
    floor_p = None
    settle = min(2.0, duration / 4)
    timeout = duration / speed + 120.0
    try:
        while True:
            try:
                launcher.wait(timeout=1.0)          # the sampling period; returns at exit
                break
            except subprocess.TimeoutExpired:
                pass
            if time.monotonic() - t_start > timeout:
                raise RuntimeError(f"launch of {n} robots did not end within {timeout:.0f} s")
            if not pids:
                try:
                    procs = json.loads((out / "processes.json").read_text())["processes"]
                    if len(procs) == n + 1:
                        pids = {(p["role"] if p["robot"] is None else f"robot{p['robot']}"): p["pid"]
                                for p in procs}
                        if floor:
                            floor_p = _start_floor(out, toml, n, duration, speed, floor_as)
                            if floor_p is not None:
                                pids["floor"] = floor_p.pid
                except (OSError, ValueError, KeyError):
                    pass
            if not ready.is_set():
                continue
            now = time.monotonic()
            if t_ready is None:
                t_ready = now
            robots_alive = any(_cpu_seconds(pid) is not None
                               for name, pid in pids.items() if name.startswith("robot"))
            if robots_alive:
                t_robots_last = now
            for name, pid in pids.items():
                if name == "floor" and not robots_alive:
                    continue                    # the floor over the robots' seconds only
                c = _cpu_seconds(pid)
                if c is None:
                    continue
                threads = _thread_cpu(pid) if name.startswith("robot") or name == "floor" else {}
                if now - t_ready >= settle and name not in first:   # past the start transient
                    first[name] = (now, c)
                    first_threads[name] = threads
                last[name] = (now, c)
                if name in first:               # ended threads stay at their last value
                    last_threads.setdefault(name, {}).update(threads)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        stdout = launcher.stdout.read() if launcher.stdout else ""
        reader.join(timeout=5.0)
        floor_res = _end_child(floor_p)
        bare_res = _end_child(bare)           # SIGTERM ends its loop; it prints what it measured
    rc = launcher.returncode
    cpu = {}
    for name, (t1, c1) in first.items():
        t2, c2 = last[name]
        if t2 - t1 >= 1.0:
            cpu[name] = (c2 - c1) / (t2 - t1)
    cpu_floor = cpu.pop("floor", None)
    floor_threads: dict[str, float] = {}
    if cpu_floor is not None:
        t1, t2 = first["floor"][0], last["floor"][0]
        floor_threads = _by_name(first_threads["floor"], last_threads["floor"], t2 - t1)
    robots_cpu = [v for k, v in cpu.items() if k.startswith("robot")]
    by_thread: dict[str, float] = {}              # mean over the robots, fraction of a CPU
    per_robot_threads: dict[str, dict[str, float]] = {}
    for name in first_threads:
        if name == "floor":
            continue
        t1, t2 = first[name][0], last[name][0]
        if t2 - t1 < 1.0:
            continue
        per_robot_threads[name] = _by_name(first_threads[name], last_threads[name], t2 - t1)
        for th, v in per_robot_threads[name].items():
            by_thread[th] = by_thread.get(th, 0.0) + v / max(1, len(robots_cpu))
    metrics = {}
    try:
        metrics = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError):
        pass
    ext = metrics.get("launch", {})
    ticks = [v.get("ticks") or 0 for v in ext.get("robots", {}).values()]
    expect = duration * rate_hz
    ages = stack_ages(out, scn)
    overruns = ext.get("overruns_total")
    age_p99 = ages[age]["p99"]
    age_ok = {k: (n == 1) or (ages[k]["p99"] is not None and ages[k]["p99"] < AGE_LIMIT_MS)
              for k in AGES}
    checks = {
        "exit_0": rc == 0,
        "all_robots_reported": len(ticks) == n,
        "ticks_ge_95pct": bool(ticks) and min(ticks) >= 0.95 * expect,
        "zero_overruns": overruns == 0,
        f"pose_age_{age}_p99_lt_{AGE_LIMIT_MS:g}ms": age_ok[age],
    }
    plant = ext.get("plant") or {}
    rx = rx_rates(out, n, rate_hz)
    cpu_mean = sum(robots_cpu) / len(robots_cpu) if robots_cpu else None
    floor_row = None
    if floor_p is not None:
        fr = floor_res or {}
        # the floor's overruns while the robots ran (from the launcher's ready line to the
        # last second a robot was alive), on the launch's clock
        in_run = None
        try:
            pj = json.loads((out / "processes.json").read_text())
            if t_ready is not None and t_robots_last is not None and floor_res is not None:
                lo = (t_ready - pj["epoch"]) * pj["speed"]
                hi = (t_robots_last - pj["epoch"]) * pj["speed"]
                hits = [(t, m) for t, m in fr.get("overrun_at") or [] if lo <= t <= hi]
                in_run = {"overruns": len(hits), "skipped": sum(m for _, m in hits),
                          "ticks": int((hi - lo) * rate_hz) - sum(m for _, m in hits)}
        except (OSError, ValueError, KeyError, TypeError):
            pass
        floor_row = {
            "as_robot": fr.get("as_robot"), "cpu": cpu_floor,
            "cpu_by_thread": dict(sorted(floor_threads.items(), key=lambda kv: -kv[1])),
            "rx_per_s": fr.get("rx_per_s"), "ticks": fr.get("ticks"), "overruns": fr.get("overruns"),
            "skipped": fr.get("skipped"), "jitter_ms": fr.get("jitter_ms"), "exec_ms": fr.get("exec_ms"),
            "leader_age_at_pull_ms": fr.get("leader_age_at_pull_ms"), "sched": fr.get("sched"),
            "udp_rx": fr.get("udp_rx"), "near_cells": fr.get("near_cells"),
            "cpu_own_by_thread": fr.get("cpu_loop_by_thread"), "reported": floor_res is not None,
            "while_robots_ran": in_run}
    as_k = (floor_row or {}).get("as_robot")
    return {
        "robots": n, "rate_hz": rate_hz, "duration_s": duration, "exit": rc, "poses": poses,
        "speed": speed,
        "rx_per_robot_per_s": rx,
        "passed": all(checks.values()), "checks": checks,
        "overruns_total": overruns, "min_ticks": min(ticks) if ticks else 0, "expected_ticks": expect,
        "ticks_total": sum(ticks),
        "overruns_per_robot": {k: v.get("overruns") for k, v in ext.get("robots", {}).items()},
        "jitter_p99_ms_max": max(((v.get("jitter_ms") or {}).get("p99") or 0.0)
                                 for v in ext.get("robots", {}).values()) if ext.get("robots") else None,
        "exec_p99_ms_max": max(((v.get("exec_ms") or {}).get("p99") or 0.0)
                               for v in ext.get("robots", {}).values()) if ext.get("robots") else None,
        "pose_age_ms": {k: ages[k] for k in (*AGES, "e2e_excess")},
        "age_p99_ok": age_ok,
        "passed_without_age": all(v for k, v in checks.items() if not k.startswith("pose_age")),
        "pose_age_per_follower": ages["per_follower"],
        "cpu_per_robot_mean": cpu_mean,
        "cpu_per_robot_max": max(robots_cpu) if robots_cpu else None,
        "cpu_per_robot_by_thread": dict(sorted(by_thread.items(), key=lambda kv: -kv[1])),
        "cpu_by_thread_per_robot": per_robot_threads,
        "floor_alongside": floor_row,
        "cpu_robot_over_floor": (cpu_mean / cpu_floor if cpu_mean is not None and cpu_floor else None),
        "floor_as_robot_cpu": cpu.get(f"robot{as_k}") if as_k is not None else None,
        "floor_as_robot_rx_per_s": rx["per_robot"].get(as_k) if as_k is not None else None,
        "cpu_plant": cpu.get("plant"), "cpu_total": sum(cpu.values()) if cpu else None,
        "bare_loop_alongside": None if bare_res is None else {
            "overruns": bare_res["overruns"], "ticks": bare_res["ticks"],
            "jitter_ms": bare_res["jitter_ms"], "sched": bare_res.get("sched")},
        "plant_counters": plant.get("counters"),
        "plant_sensor_latency_ms": plant.get("sensor_latency_ms"),
        "load_avg_1min_after": os.getloadavg()[0],
        "wall_s": time.monotonic() - t_start,
        "launcher_tail": (err_lines + stdout.splitlines())[-12:] if rc != 0 else [],
        "out": str(out),
    }


def search(sizes=(3, 6, 10, 15, 20, 25), duration: float = 60.0, out: Path | None = None,
           age: str = "pub_rx", log=print, alongside_first=None, keep_going: bool = False,
           poses: str = "near", speed: float = 1.0, floor: bool = True,
           floor_as: int | None = None, scn=None) -> dict:
    """``alongside_first``: a callable run in a thread while the first size runs (the raw
    Zenoh baseline, so it sees the same machine load); its result is ``alongside``.
    ``scn``: one scenario's team instead of the V formations (``sizes`` its robot count)."""
    base = Path(out) if out else Path(tempfile.mkdtemp(prefix="bench-scale-"))
    rows = []
    along: dict = {}
    for i, n in enumerate(sizes):
        th = None
        if i == 0 and alongside_first is not None:
            def target():
                try:
                    along["result"] = alongside_first()
                except Exception as e:          # reported, the scale search goes on
                    along["error"] = repr(e)
            th = threading.Thread(target=target, daemon=True)
            th.start()
        try:
            sub = f"n{n}" if poses == "near" else f"n{n}-{poses}"
            r = run_size(n, duration, base / sub, age=age, poses=poses, speed=speed,
                         floor=floor, floor_as=floor_as, scn=scn)
        finally:
            if th is not None:
                th.join()
        rows.append(r)
        if log:
            log(row_line(r))
        if not r["passed"] and not keep_going:
            break
    passed = [r["robots"] for r in rows if r["passed"]]

    def upto(ok):                    # largest N before the first size failing ``ok``
        best = 0
        for r in rows:
            if not ok(r):
                break
            best = r["robots"]
        return best
    by_age = {k: upto(lambda r, k=k: r["passed_without_age"] and r["age_p99_ok"][k]) for k in AGES}
    return {"age_criterion": age, "age_limit_ms": AGE_LIMIT_MS, "sizes": rows, "alongside": along,
            "max_robots_by_age_criterion": by_age,
            "max_robots_without_age_criterion": upto(lambda r: r["passed_without_age"]),
            "max_robots": max(passed) if passed else 0,
            "first_failure": next((r["robots"] for r in rows if not r["passed"]), None)}


def _f(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def row_line(r: dict) -> str:
    a = r["pose_age_ms"]
    failed = [k for k, v in r["checks"].items() if not v]
    b = r.get("bare_loop_alongside") or {}
    rx = r.get("rx_per_robot_per_s") or {}
    return (f"N={r['robots']:>3}  {'pass' if r['passed'] else 'FAIL'}  overruns {r['overruns_total']}  "
            f"rx/robot/s ({r.get('poses', 'near')}) mean {_f(rx.get('mean'), '{:.0f}')} max {_f(rx.get('max'), '{:.0f}')} "
            f"(ticks run {_f(rx.get('put_share'), '{:.0%}')})  "
            f"age p99 pub_rx/tick_rx/use/e2e {'/'.join(_f(a[k]['p99']) for k in AGES)} ms  "
            f"cpu/robot {_f(r['cpu_per_robot_mean'], '{:.1%}')}  plant {_f(r['cpu_plant'], '{:.1%}')}  "
            f"total {_f(r['cpu_total'], '{:.0%}')}  (robot by thread: "
            f"{', '.join(f'{k} {v:.1%}' for k, v in list((r.get('cpu_per_robot_by_thread') or {}).items())[:4])})  "
            f"bare loop alongside: overruns {b.get('overruns')}, "
            f"jitter p99 {_f((b.get('jitter_ms') or {}).get('p99'), '{:.3f}')} ms"
            + (f"  failed: {', '.join(failed)}" if failed else "")
            + (f"\n       {floor_line(r)}" if r.get("floor_alongside") else ""))


def _threads(d: dict | None, k: int = 5) -> str:
    return ", ".join(f"{name} {v:.1%}" for name, v in list((d or {}).items())[:k])


def floor_line(r: dict) -> str:
    """The floor process of the same run against the robots (issue 14, point 5)."""
    f = r.get("floor_alongside") or {}
    rx = r.get("rx_per_robot_per_s") or {}
    age = (f.get("leader_age_at_pull_ms") or {})
    return (f"floor (as robot {f.get('as_robot')}): cpu {_f(f.get('cpu'), '{:.1%}')} "
            f"({_threads(f.get('cpu_by_thread'))})  rx/s {_f(f.get('rx_per_s'), '{:.0f}')} "
            f"(robots mean {_f(rx.get('mean'), '{:.0f}')}, robot {f.get('as_robot')} "
            f"{_f(r.get('floor_as_robot_rx_per_s'), '{:.0f}')})  overruns {f.get('overruns')} in "
            f"{f.get('ticks')} ticks ({(f.get('while_robots_ran') or {}).get('overruns')} in "
            f"{(f.get('while_robots_ran') or {}).get('ticks')} while the robots ran)  leader age at pull p99 {_f(age.get('p99'))} ms (robots' use "
            f"p99 {_f(r['pose_age_ms']['use']['p99'])} ms)  robot cpu / floor cpu "
            f"{_f(r.get('cpu_robot_over_floor'), '{:.2f}x')}")


def table_lines(rows: list[dict]) -> list[str]:
    """Per N, robots against the floor (the README's table)."""
    out = ["| N | overruns / robot ticks | robot CPU (main / python / rx / tx) | floor CPU (main / python / rx / tx) "
           "| robot / floor | rx per s robot (mean) / floor | overruns floor (while the robots ran) | pose age p99 robots use / floor pull (ms) |",
           "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        f = r.get("floor_alongside") or {}
        rt, ft = r.get("cpu_per_robot_by_thread") or {}, f.get("cpu_by_thread") or {}
        th = lambda d: " / ".join(_f(d.get(k), "{:.1%}") for k in ("main", "python", "rx", "tx"))
        rx = r.get("rx_per_robot_per_s") or {}
        out.append(f"| {r['robots']} | {r['overruns_total']} / {r.get('ticks_total')} | {_f(r['cpu_per_robot_mean'], '{:.1%}')} ({th(rt)}) "
                   f"| {_f(f.get('cpu'), '{:.1%}')} ({th(ft)}) | {_f(r.get('cpu_robot_over_floor'), '{:.2f}x')} "
                   f"| {_f(rx.get('mean'), '{:.0f}')} / {_f(f.get('rx_per_s'), '{:.0f}')} | {(f.get('while_robots_ran') or {}).get('overruns')} / {(f.get('while_robots_ran') or {}).get('ticks')} "
                   f"| {_f(r['pose_age_ms']['use']['p99'])} / {_f((f.get('leader_age_at_pull_ms') or {}).get('p99'))} |")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.scale", description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="3,6,10,15,20,25")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--age", choices=AGES, default="pub_rx")
    ap.add_argument("--out", help="directory for the launch runs (default: a temporary directory)")
    ap.add_argument("--keep-going", action="store_true", help="run every size, past the first failure")
    ap.add_argument("--poses", default="near",
                    help="near (the neighbourhood rule, issue 14) | all (every pose at the full "
                    "rate, as before) | near,all (both at every size, the same-run comparison)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="clock speed of the launches (e.g. 0.25: the same ticks per clock s at a "
                    "quarter of the CPU, to compare receive loads where 1x overloads the machine)")
    ap.add_argument("--no-floor", action="store_true", help="no floor process alongside")
    ap.add_argument("--floor-as", type=int, default=None,
                    help="the robot whose pose subscriptions the floor process copies (default 2)")
    ap.add_argument("--scenario", default=None,
                    help="run this scenario's team (e.g. scenarios/two-chains-16.toml, for its "
                    "duration) instead of the V formations of --sizes")
    a = ap.parse_args(argv)
    modes = [m for m in a.poses.split(",") if m]
    if not modes or any(m not in ("near", "all") for m in modes):
        ap.error("--poses: near, all or near,all")
    scn = None
    if a.scenario:
        from formation.scenario import ScenarioError, load
        try:
            scn = load(a.scenario)
        except (OSError, ScenarioError) as e:
            ap.error(f"--scenario: {e}")
        sizes, a.duration = (len(scn.robots),), scn.duration
    else:
        try:
            sizes = tuple(int(s) for s in a.sizes.split(","))
        except ValueError:
            ap.error(f"--sizes: comma-separated robot counts, not {a.sizes!r}")
    results = {}
    for m in modes:
        results[m] = res = search(sizes, a.duration, Path(a.out) if a.out else None, a.age,
                                  keep_going=a.keep_going, poses=m, speed=a.speed,
                                  floor=not a.no_floor, floor_as=a.floor_as, scn=scn)
        if not a.no_floor:
            print("\n".join(table_lines(res["sizes"])))
    if len(modes) > 1 or a.json:
        for n in sizes:
            cells = []
            for m in modes:
                row = next((r for r in results[m]["sizes"] if r["robots"] == n), None)
                rx = (row or {}).get("rx_per_robot_per_s") or {}
                cells.append(f"{m} {_f(rx.get('mean'), '{:.0f}')}")
            print(f"N={n:>3}  pose samples received per robot per clock s (speed {a.speed:g}): {', '.join(cells)}")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2, default=str))
    print(f"largest passing N: {res['max_robots']}"
          + (f" (first failure at N={res['first_failure']})" if res["first_failure"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
