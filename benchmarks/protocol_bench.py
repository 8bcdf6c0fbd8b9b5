"""CAN protocol benchmark: ``python -m benchmarks.protocol_bench [--quick]``.

Prints
1. encode + decode cost per frame of every CAN message (protocol.can_codec, compiled from
   formation.dbc as cantools reads it);
2. round-trip latency (p50 / p99) of the loopback UDP fallback bus between two processes
   (this process <-> an ``echo`` peer process);
3. the fallback bus's loss-free rate: frames/s sent to a ``sink`` peer process, stepping the
   rate up until frames are lost;
4. the CAN bus load table of one robot (and three robots on one shared bus).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import statistics
import subprocess
import sys
import time

import can

from protocol import can_codec as c
from protocol.busload import load_table
from protocol.udp_bus import LoopbackUdpBus, stop_frame


def _codec_costs(n: int) -> list[tuple[str, float, float]]:
    makers = {
        c.NAME_SET_INPUT_TORQUE: lambda: c.set_input_torque(4, 0.75),
        c.NAME_SET_AXIS_STATE: lambda: c.set_axis_state(4, c.AXIS_STATE_CLOSED_LOOP_CONTROL),
        c.NAME_SET_CONTROLLER_MODE: lambda: c.set_controller_mode(4, 1, 1),
        c.NAME_CLEAR_ERRORS: lambda: c.clear_errors(4),
        c.NAME_ESTOP: lambda: c.estop(4),
        c.NAME_HEARTBEAT: lambda: c.heartbeat(4, 0, 8, 0, False),
        c.NAME_ENCODER_ESTIMATES: lambda: c.encoder_estimates(4, 12.25, -3.5),
        c.NAME_POSE: lambda: c.pose(2, 10.5, -3.25, 1.0, 7),
        c.NAME_ROBOT_STATUS: lambda: c.robot_status(2, c.MODE_RUNNING, 3, loop_time=0.0012),
    }
    rows = []
    for name, make in makers.items():
        t0 = time.perf_counter()
        for _ in range(n):
            msg = make()
        t1 = time.perf_counter()
        for _ in range(n):
            c.decode(msg)
        t2 = time.perf_counter()
        rows.append((name, (t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6))
    return rows


def _peer(mode: str, channel: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "protocol.udp_bus", mode, "--channel", channel],
                         stdout=subprocess.PIPE, text=True)
    if not select.select([p.stdout], [], [], 10.0)[0] or not p.stdout.readline().startswith("ready"):
        p.kill()
        raise RuntimeError(f"{mode} peer did not start")
    return p


def _finish(p: subprocess.Popen, bus: can.BusABC) -> dict:
    """Send STOP until the peer reports (a STOP frame may itself be lost under overload)."""
    try:
        for _ in range(200):
            bus.send(stop_frame())
            if select.select([p.stdout], [], [], 0.05)[0]:
                return json.loads(p.stdout.readline())
        raise RuntimeError("peer did not report")
    finally:
        try:
            p.wait(timeout=5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _round_trip(samples: int) -> tuple[float, float, float]:
    channel = f"bench-rtt-{os.getpid()}"
    bus = LoopbackUdpBus(channel=channel)
    peer = _peer("echo", channel)
    try:
        msg = c.set_input_torque(4, 0.5)
        for _ in range(50):                      # warm-up
            bus.send(msg)
            bus.recv(2.0)
        rtt = []
        for _ in range(samples):
            t0 = time.perf_counter()
            bus.send(msg)
            reply = bus.recv(2.0)
            t1 = time.perf_counter()
            if reply is None:
                raise RuntimeError("echo reply lost")
            rtt.append((t1 - t0) * 1e6)
        _finish(peer, bus)
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
        bus.shutdown()
    rtt.sort()
    return statistics.median(rtt), rtt[int(0.99 * (len(rtt) - 1))], rtt[-1]


def _rate_step(rate: float | None, seconds: float) -> tuple[float, int, int]:
    """Send at ``rate`` frames/s (None: as fast as possible) for ``seconds``; -> (achieved, sent, lost)."""
    channel = f"bench-rate-{os.getpid()}"
    bus = LoopbackUdpBus(channel=channel)
    peer = _peer("sink", channel)
    try:
        msgs = [c.encoder_estimates(4, float(i), 0.0) for i in range(16)]
        n = int((rate or 400_000) * seconds)
        period = 0.0 if rate is None else 1.0 / rate
        t0 = time.perf_counter()
        nxt = t0
        for i in range(n):
            if period:
                nxt += period
                while time.perf_counter() < nxt:
                    pass
            bus.send(msgs[i & 15])
        elapsed = time.perf_counter() - t0
        report = _finish(peer, bus)
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
        bus.shutdown()
    return n / elapsed, n, n - report["frames"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.protocol_bench")
    ap.add_argument("--quick", action="store_true", help="fewer samples (CI smoke run)")
    a = ap.parse_args(argv)
    n_codec, n_rtt, step_s = (500, 300, 0.2) if a.quick else (5000, 3000, 0.5)

    print("== CAN codec (protocol.can_codec, compiled from formation.dbc), per frame ==")
    print(f"{'message':<24}{'encode us':>10}{'decode us':>10}{'sum us':>9}")
    for name, enc, dec in _codec_costs(n_codec):
        print(f"{name:<24}{enc:>10.1f}{dec:>10.1f}{enc + dec:>9.1f}")

    p50, p99, worst = _round_trip(n_rtt)
    print(f"\n== fallback bus (formation_udp, loopback multicast) round trip, 2 processes, {n_rtt} samples ==")
    print(f"p50 {p50:.0f} us   p99 {p99:.0f} us   max {worst:.0f} us")

    print(f"\n== fallback bus loss-free rate (one sender process -> one sink process, {step_s:g} s steps) ==")
    print(f"{'target/s':>10}{'achieved/s':>12}{'sent':>9}{'lost':>8}")
    best, first_loss = 0.0, None
    for rate in (1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000, None):
        achieved, sent, lost = _rate_step(rate, step_s)
        label = "max" if rate is None else f"{rate}"
        print(f"{label:>10}{achieved:>12.0f}{sent:>9}{lost:>8}")
        if lost == 0:
            best = max(best, achieved)
        elif first_loss is None:
            first_loss = achieved
    print(f"loss-free up to {best:.0f} frames/s"
          + (f"; first loss at {first_loss:.0f} frames/s" if first_loss else "; no loss at any tested rate"))
    print("(one robot at 100 Hz sends 530 frames/s, see the load table)")

    print("\n== CAN bus load ==")
    print(load_table())
    print()
    print(load_table(robots=3))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
