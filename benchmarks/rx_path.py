"""Receive path (issue 14, item 2): a pose subscriber's CPU with the samples decoded in
Zenoh's callback thread against pulled (RingChannel + try_recv) in a 100 Hz loop.

    python -m benchmarks.rx_path [--rate 300] [--duration 10] [--rounds 2]

A publisher process puts ``--rate`` poses per second (robots 0..2 at rate / 3 each) on
127.0.0.1; this process subscribes with each mode in turn (alternating, ``--rounds``
times) and reports its own CPU (time.process_time) per wall second and per sample,
including its 100 Hz loop.  A third mode, ``none``, subscribes to nothing: the loop's
own cost, to subtract.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time

PUBS = 3


def publisher(ep: str, rate: float, duration: float) -> None:
    from protocol.messages import Pose
    from protocol.zenoh_config import open_session, peer_config
    s = open_session(peer_config(listen=[ep]))
    pubs = [s.declare_publisher(f"bench/robot/{i}/pose") for i in range(PUBS)]
    time.sleep(1.0)
    t0, k, per = time.monotonic(), 0, rate / PUBS
    while time.monotonic() - t0 < duration:
        k += 1
        for i, p in enumerate(pubs):
            p.put(Pose(i, k, 1.0 + k / per, 1.0, 2.0, 0.3, 0.5, 0.0, "run").encode())
        time.sleep(max(0.0, t0 + k / per - time.monotonic()))
    s.close()


def subscriber(ep: str, mode: str, duration: float) -> dict:
    import zenoh

    from protocol.messages import Pose
    from protocol.zenoh_config import open_session, peer_config
    s = open_session(peer_config(connect=[ep]))
    got, table = [0], {}
    sub = None
    if mode == "callback":
        def cb(sample):
            p = Pose.decode(sample.payload)
            table[p.robot_id] = p
            got[0] += 1
        sub = s.declare_subscriber("bench/robot/*/pose", cb)
    elif mode == "pull":
        sub = s.declare_subscriber("bench/robot/*/pose", zenoh.handlers.RingChannel(64))
    time.sleep(1.0)
    c0, t0, k = time.process_time(), time.monotonic(), 0
    while time.monotonic() - t0 < duration:
        k += 1
        if mode == "pull":
            while (smp := sub.try_recv()) is not None:
                p = Pose.decode(smp.payload)
                table[p.robot_id] = p
                got[0] += 1
        time.sleep(max(0.0, t0 + k / 100.0 - time.monotonic()))
    c1, t1 = time.process_time(), time.monotonic()
    s.close()
    return {"mode": mode, "samples_per_s": got[0] / (t1 - t0), "cpu": (c1 - c0) / (t1 - t0),
            "cpu_us_per_sample": (c1 - c0) / got[0] * 1e6 if got[0] else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.rx_path", description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=300.0, help="poses per second in all")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--publisher", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.publisher:
        publisher(a.publisher, a.rate, a.duration)
        return 0
    from protocol.zenoh_config import free_tcp_port
    for _ in range(a.rounds):
        for mode in ("none", "callback", "pull"):
            ep = f"tcp/127.0.0.1:{free_tcp_port()}"
            pub = subprocess.Popen([sys.executable, "-m", "benchmarks.rx_path", "--publisher", ep,
                                    "--rate", repr(a.rate), "--duration", repr(a.duration + 2.5)])
            try:
                time.sleep(0.5)
                r = subscriber(ep, mode, a.duration)
            finally:
                pub.wait(timeout=a.duration + 30)
            per = r["cpu_us_per_sample"]
            print(f"{mode:>8}: {r['samples_per_s']:.0f} samples/s, CPU {r['cpu']:.2%} of a core"
                  + (f", {per:.0f} us per sample incl. the loop" if per else ""), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
