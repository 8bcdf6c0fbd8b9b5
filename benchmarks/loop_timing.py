"""Control-loop timing: the robot's FixedRateLoop with a real tick body against a bare
absolute-deadline sleep loop, in two processes running concurrently.

    python -m benchmarks.loop_timing [--rates 100,500] [--duration 60]

For each rate two child processes start together and run for the same wall time:

* ``robot``: :class:`agents.loop.FixedRateLoop` on the real clock, tick body = what a robot
  tick computes without the network: decode two Get_Encoder_Estimates frames and one E2E
  Pose frame, ``Agent.step`` of a follower (paper-static robot 2, moving leader, the
  scenario's obstacles, one neighbour), encode two Set_Input_Torque frames and one Zenoh
  Pose message (msgpack); gc collected, frozen and disabled as in ``formation robot``;
* ``bare``: ``while True: deadline += T; clock.sleep_until(deadline)`` with the same clock
  (same sleep-then-spin strategy) and nothing else: the limit of this kernel and interpreter.

Both run at the scheduling policy ``formation launch`` gives robot processes (SCHED_FIFO at
``formation.launch.RT_ROBOT``, falling back to SCHED_OTHER where not permitted;
``--rt-priority 0`` for SCHED_OTHER).  Both record wake-up times in :class:`agents.loop.LoopTiming`, so jitter
(|actual period - T| between consecutive wake-ups), latency and overruns are computed by the
same code.  The figure is the ratio robot p99 jitter / bare p99 jitter.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _robot_tick_body():
    import numpy as np

    from formation.core.agent import Agent, State
    from formation.core.world import World
    from formation.scenario import load
    from protocol import can_codec as cc
    from protocol.e2e import E2EReceiver, counter_at
    from protocol.messages import Pose

    scn = load(ROOT / "scenarios" / "paper-static.toml")
    agent = Agent.from_scenario(scn, 2)
    world = World.from_scenario(scn)
    lead0 = scn.robot_by_id(1).start
    own0 = scn.robot_by_id(2).start
    left, right = cc.axis_nodes(2)
    rx = E2EReceiver(timeout=0.1)
    T = 1.0 / scn.control["rate_hz"]
    c = math.cos(lead0[2]), math.sin(lead0[2])

    def body(k: int) -> None:
        t = k * T
        frames = (cc.encoder_estimates(left, 0.01 * k, 0.5), cc.encoder_estimates(right, 0.01 * k, -0.5),
                  cc.pose(2, own0[0], own0[1], own0[2], counter_at(k)))
        for f in frames[:2]:
            cc.decode(f)
        cc.decode_e2e(frames[2], rx, t)
        s = min(t, 30.0) * 0.4
        leader = State(lead0[0] + s * c[0], lead0[1] + s * c[1], lead0[2], 0.4, 0.0)
        own = State(own0[0] + s * c[0], own0[1] + s * c[1], own0[2], 0.4, 0.0)
        cmd = agent.step(t, own, leader, world.at(t), np.array([[leader.x - 2.0, leader.y + 2.0]]))
        cc.set_input_torque(right, cc.wheel_to_axis("right", cmd.tau_right))
        cc.set_input_torque(left, cc.wheel_to_axis("left", cmd.tau_left))
        Pose(2, k, t, own.x, own.y, own.theta, own.v, own.w, "run").encode()

    return body


def default_priority(prio: int | None) -> int:
    """The robots' SCHED_FIFO priority in ``formation launch`` unless given."""
    if prio is not None:
        return prio
    from formation.launch import RT_ROBOT
    return RT_ROBOT


def child(kind: str, rate: float, duration: float, start_at: float, rt_priority: int = 0) -> dict:
    """Run one loop until ``duration`` wall s after the shared monotonic ``start_at``."""
    from agents.loop import FixedRateLoop, LoopTiming
    from agents.runtime import set_realtime
    from formation.clock import RealClock

    rt = set_realtime(rt_priority, f"loop_timing {kind}")
    import signal
    import threading
    stop = threading.Event()                       # SIGTERM ends the loop early, results printed
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    period = 1.0 / rate
    clock = RealClock(epoch=start_at)              # clock 0 = the shared start instant
    body = _robot_tick_body() if kind == "robot" else None
    if body is not None:
        for k in range(20):                        # first-call caches off the clock
            body(k)
    gc.collect()
    gc.freeze()
    gc.disable()
    t_end = duration
    exec_s = 0.0
    if kind == "robot":
        loop = FixedRateLoop(clock, period)
        loop.run(lambda k, deadline: body(k), lambda: clock.now() >= t_end or stop.is_set())
        stats = loop.stats
    else:
        stats = LoopTiming(period, clock.to_wall)
        k = 0
        while True:
            deadline = k * period
            clock.sleep_until(deadline)
            wake = clock.now()
            if wake >= t_end or stop.is_set():
                break
            stats.add(deadline, wake, wake)
            k += 1
            if wake > k * period:                  # woke after the next deadline: overrun
                missed = int(math.floor((wake - k * period) / period)) + 1
                stats.overruns += 1
                stats.skipped += missed
                k += missed
    gc.enable()
    out = stats.summary()
    out.update(kind=kind, rate_hz=rate, duration_s=duration,
               sched=f"SCHED_FIFO {rt_priority}" if rt else "SCHED_OTHER")
    if kind == "robot":
        import numpy as np
        ex = stats._exec[:stats.n]
        exec_s = float(np.mean(ex)) if len(ex) else 0.0
        out["exec_mean_ms"] = exec_s * 1e3
    return out


def run_pair(rate: float, duration: float, rt_priority: int = 0) -> dict:
    """Robot loop and bare loop in two processes started together (concurrently), both
    at ``rt_priority`` (SCHED_FIFO; 0 = SCHED_OTHER)."""
    start_at = time.monotonic() + 3.0              # both import, warm up, then start on one instant
    procs = {kind: subprocess.Popen([sys.executable, "-m", "benchmarks.loop_timing", "--child", kind,
                                     "--rate", repr(rate), "--duration", repr(duration),
                                     "--start-at", repr(start_at), "--rt-priority", str(rt_priority)],
                                    stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for kind in ("robot", "bare")}
    res = {}
    try:
        for kind, p in procs.items():
            out, _ = p.communicate(timeout=duration + 60)
            if p.returncode != 0:
                raise RuntimeError(f"loop_timing {kind} child exited with {p.returncode}")
            res[kind] = json.loads(out.strip().splitlines()[-1])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    r, b = res["robot"]["jitter_ms"], res["bare"]["jitter_ms"]
    res["ratio_p99"] = r["p99"] / b["p99"] if b["p99"] > 0 else math.inf
    res["mode"] = "concurrent (two processes, same start instant, same duration)"
    return res


def run(rates=(100.0, 500.0), duration: float = 60.0, rt_priority: int = 0) -> dict:
    return {f"{rate:g}Hz": run_pair(rate, duration, rt_priority) for rate in rates}


def table(rows: dict) -> str:
    lines = [f"{'rate':>6} {'loop':<6} {'ticks':>7} {'jit p50 ms':>11} {'jit p99 ms':>11} "
             f"{'jit max ms':>11} {'overruns':>9} {'exec p99 ms':>12} {'p99 ratio':>10}"]
    for name, r in rows.items():
        for kind in ("robot", "bare"):
            s = r[kind]
            j = s["jitter_ms"]
            ratio = f"{r['ratio_p99']:.2f}x" if kind == "robot" else "1"
            ex = f"{s['exec_ms']['p99']:.3f}" if kind == "robot" else "-"
            lines.append(f"{name:>6} {kind:<6} {s['ticks']:>7} {j['p50']:>11.3f} {j['p99']:>11.3f} "
                         f"{j['max']:>11.3f} {s['overruns']:>9} {ex:>12} {ratio:>10}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.loop_timing", description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="100,500")
    ap.add_argument("--duration", type=float, default=60.0, help="wall seconds per rate")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="SCHED_FIFO priority of both loops (default: the launcher's robot "
                    "priority, formation.launch.RT_ROBOT; 0 = SCHED_OTHER)")
    ap.add_argument("--child", choices=("robot", "bare"), help=argparse.SUPPRESS)
    ap.add_argument("--rate", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.child, a.rate, a.duration, a.start_at, a.rt_priority or 0)), flush=True)
        return 0
    rows = run(tuple(float(x) for x in a.rates.split(",")), a.duration, default_priority(a.rt_priority))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
