"""Pose age: how old the leader's pose is when a follower uses it, against raw Zenoh.

    python -m benchmarks.pose_age [--duration 20]       # the raw Zenoh baseline alone

Baseline (same run): a publisher process puts the same payload a robot puts (a msgpack
:class:`protocol.messages.Pose`, stamped with the shared monotonic clock) at 100 Hz on a
Zenoh peer session; a subscriber process (peer, loopback TCP, multicast scouting off, the
project's session config) records receive time - stamp.  Both run at the robots'
scheduling policy in ``formation launch`` (SCHED_FIFO, formation.launch.RT_ROBOT).  Readiness: the
subscriber is declared before a liveliness token the publisher waits for (declarations
travel in order on the link), so no sample is put before the route exists.

Stack figures come from a ``formation launch`` run (benchmarks.scale writes them): every
follower records, per tick, for its own leader's pose (agents/robot.py)

* ``pub_rx``: the leader's put -> the follower's Zenoh callback (the records ``pose_puts``
  of the leader and ``leader_rx`` of the follower joined by seq): the transport, as the
  baseline measures it;
* ``tick_rx``: the leader's tick (its pose stamp, the clock read at the tick start) ->
  receive (adds the leader's computation before the put);
* ``use``: the leader's tick -> the follower tick that uses the pose;
* ``e2e``: the leader's tick -> the follower's Set_Input_Torque frames on CAN (end to
  end: adds the follower's phase offset and its tick computation);
* ``e2e_excess``: ``e2e`` minus the scheduled offset between the leader's and the
  follower's tick phases (what the stack adds beyond its own schedule).
"""
from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KEY = "bench/pose-age/{pid}/pose"
READY_KEY = "bench/pose-age/{pid}/alive"


def pct(a) -> dict:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if not len(a):
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(len(a))}


def publisher(endpoint: str, key: str, ready_key: str, epoch: float, rate: float, count: int,
              rt_priority: int = 0) -> int:
    from agents.loop import FixedRateLoop
    from agents.runtime import set_realtime
    from formation.clock import RealClock
    from protocol.messages import Pose
    from protocol.zenoh_config import AliveWatcher, open_session, peer_config

    set_realtime(rt_priority, "pose_age publisher")       # before Zenoh: its threads inherit
    session = open_session(peer_config(connect=[endpoint]))
    try:
        watcher = AliveWatcher(session, ready_key)
        if not watcher.wait(ready_key, timeout=20.0):
            print("publisher: subscriber not ready", file=sys.stderr)
            return 1
        pub = session.declare_publisher(key)
        clock = RealClock(epoch=epoch)
        loop = FixedRateLoop(clock, 1.0 / rate, t0=clock.now() + 0.05)
        sent = [0]

        def tick(k, deadline):
            now = clock.now()
            pub.put(Pose(1, k + 1, now, 1.0 + 0.01 * k, 2.0, 0.5, 0.4, 0.01, "run").encode())
            sent[0] += 1

        loop.run(tick, lambda: sent[0] >= count)
        print(json.dumps({"sent": sent[0], "overruns": loop.stats.overruns}), flush=True)
        watcher.close()
    finally:
        session.close()
    return 0


def subscriber(endpoint: str, key: str, ready_key: str, epoch: float, count: int,
               rt_priority: int = 0) -> int:
    """Listen on ``endpoint``, subscribe, declare the ready token, print READY; on a line on
    stdin (the publisher has ended) wait a little for samples in flight, print the ages."""
    from agents.runtime import set_realtime
    from protocol.messages import Pose
    from protocol.zenoh_config import declare_alive, open_session, peer_config

    set_realtime(rt_priority, "pose_age subscriber")
    ages: list[float] = []
    lock = threading.Lock()
    got_all = threading.Event()

    def on_sample(sample):
        now = time.monotonic() - epoch
        p = Pose.decode(sample.payload)
        with lock:
            ages.append(now - p.stamp)
            if len(ages) >= count:
                got_all.set()

    session = open_session(peer_config(listen=[endpoint]))
    try:
        sub = session.declare_subscriber(key, on_sample)
        token = declare_alive(session, ready_key)
        print("READY", flush=True)
        sys.stdin.readline()
        got_all.wait(2.0)                 # the last samples may still be in flight
        token.undeclare()
        sub.undeclare()
    finally:
        session.close()
    with lock:
        print(json.dumps({"ages_ms": [a * 1e3 for a in ages]}), flush=True)
    return 0


def raw_zenoh(duration: float = 20.0, rate: float = 100.0, rt_priority: int = 0) -> dict:
    """Raw Zenoh put -> subscribe age of the Pose payload between two processes (ms), both
    at ``rt_priority`` (SCHED_FIFO; 0 = SCHED_OTHER), as the robots are launched."""
    from protocol.zenoh_config import free_tcp_port

    pid = os.getpid()
    key, ready_key = KEY.format(pid=pid), READY_KEY.format(pid=pid)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    epoch = time.monotonic()
    count = int(duration * rate)
    common = ["--endpoint", endpoint, "--key", key, "--ready-key", ready_key, "--epoch", repr(epoch),
              "--rate", repr(rate), "--count", str(count), "--rt-priority", str(rt_priority)]
    me = [sys.executable, "-m", "benchmarks.pose_age"]
    sub = pub = None
    try:
        sub = subprocess.Popen(me + ["--subscriber", *common], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True, cwd=ROOT)
        if not select.select([sub.stdout], [], [], 30.0)[0] or sub.stdout.readline().strip() != "READY":
            raise RuntimeError("pose_age subscriber did not start")
        pub = subprocess.Popen(me + ["--publisher", *common], stdout=subprocess.PIPE, text=True, cwd=ROOT)
        out, _ = pub.communicate(timeout=duration + 60)
        if pub.returncode != 0:
            raise RuntimeError(f"pose_age publisher exited with {pub.returncode}")
        report = json.loads(out.strip().splitlines()[-1])
        got, _ = sub.communicate("done\n", timeout=30)
        if sub.returncode != 0:
            raise RuntimeError(f"pose_age subscriber exited with {sub.returncode}")
        a = np.asarray(json.loads(got.strip().splitlines()[-1])["ages_ms"])
    finally:
        for p in (pub, sub):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    res = pct(a)
    res.update(sent=report["sent"], received=int(len(a)), lost=report["sent"] - int(len(a)),
               rate_hz=rate, publisher_overruns=report["overruns"],
               sched=f"SCHED_FIFO {rt_priority}" if rt_priority > 0 else "SCHED_OTHER")
    return res


def stack_ages(out_dir: Path, scn) -> dict:
    """Pooled follower pose ages (ms) of a launch run from the robot<N>.npz records.

    ``pub_rx``: leader's put -> follower's receive, joined by seq (leader ``pose_puts``,
    follower ``leader_rx``); ``tick_rx``: leader's tick (pose stamp) -> receive; ``use``:
    leader's tick -> the follower tick that uses it; ``e2e``: leader's tick -> the
    follower's torque frames."""
    out_dir = Path(out_dir)
    recs, speed, phase = {}, {}, {}
    for r in scn.robots:
        f = out_dir / f"robot{r.id}.npz"
        if f.exists():
            recs[r.id] = np.load(f)
        try:
            tm = json.loads((out_dir / f"timing-robot{r.id}.json").read_text())
            speed[r.id] = float(tm["clock"].get("speed", 1.0))
            phase[r.id] = float(tm["phase_ms"])
        except (OSError, ValueError, KeyError):
            speed[r.id] = 1.0
    fields = {"tick_rx": "leader_rx_ages_ms", "use": "leader_ages_ms", "e2e": "leader_e2e_ms"}
    pools: dict[str, list] = {k: [] for k in ("pub_rx", *fields, "e2e_excess")}
    per: dict[str, dict] = {}
    for r in scn.robots:
        if r.role != "follower" or r.id not in recs:
            continue
        d = recs[r.id]
        row = {}
        for name, field in fields.items():
            if field in d:
                pools[name].append(d[field])
                row[name] = pct(d[field])
        if "leader_e2e_ms" in d and r.id in phase and r.leader in phase:
            # the part of e2e beyond the scheduled offset between the two ticks
            row["phase_offset_ms"] = phase[r.id] - phase[r.leader]
            pools["e2e_excess"].append(d["leader_e2e_ms"] - row["phase_offset_ms"])
            row["e2e_excess"] = pct(pools["e2e_excess"][-1])
        lead = recs.get(r.leader)
        if lead is not None and "pose_puts" in lead and "leader_rx" in d and len(lead["pose_puts"]):
            puts = dict(zip(lead["pose_puts"][:, 0].astype(int), lead["pose_puts"][:, 1]))
            rx = d["leader_rx"]
            ages = [(t - puts[int(q)]) / speed[r.id] * 1e3 for q, t in rx if int(q) in puts]
            pools["pub_rx"].append(np.asarray(ages))
            row["pub_rx"] = pct(ages)
        per[str(r.id)] = row
    out = {k: pct(np.concatenate(v) if v else []) for k, v in pools.items()}
    out["per_follower"] = per
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pose_age", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="SCHED_FIFO priority of both processes (default: the launcher's robot "
                    "priority; 0 = SCHED_OTHER)")
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--subscriber", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--key", help=argparse.SUPPRESS)
    ap.add_argument("--ready-key", help=argparse.SUPPRESS)
    ap.add_argument("--epoch", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--count", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.publisher:
        return publisher(a.endpoint, a.key, a.ready_key, a.epoch, a.rate, a.count, a.rt_priority or 0)
    if a.subscriber:
        return subscriber(a.endpoint, a.key, a.ready_key, a.epoch, a.count, a.rt_priority or 0)
    from benchmarks.loop_timing import default_priority
    r = raw_zenoh(a.duration, a.rate, default_priority(a.rt_priority))
    print(f"raw Zenoh put->subscribe, Pose payload, {r['rate_hz']:g} Hz, 2 processes: "
          f"p50 {r['p50']:.3f} ms  p99 {r['p99']:.3f} ms  max {r['max']:.3f} ms  "
          f"({r['received']}/{r['sent']} received)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
