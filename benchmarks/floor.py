"""The floor process (issue 14, point 5): the least a robot's loop must do, in a bare
Python process, run alongside a launch so it sees the same machine and the same receive
load as a robot.

    python -m benchmarks.floor --connect tcp/127.0.0.1:PORT --team TEAM --scenario S.toml
                               [--as-robot K] [--epoch E] [--speed X] [--duration S]
                               [--rt-priority P] [--json FILE]

What it does, and nothing else:

* one Zenoh session (``protocol.zenoh_config.peer_config``: multicast scouting off, the
  endpoints on 127.0.0.1 only), connected to ``--connect`` like a robot of the launch;
* a 100 Hz absolute-deadline loop (:class:`agents.loop.FixedRateLoop`, the robots' loop),
  on the launch's clock (``--epoch``, ``--speed``) at robot K's phase of the period;
* the keys robot K of the scenario subscribes to (``protocol.keys``): its leader's (and, for
  a leader, its direct followers') ``robot/<id>/pose`` at the full rate, and the
  neighbourhood's ``robot/*/near/<cx>/<cy>`` cells around K (``formation.core.neighbourhood``,
  re-declared as K moves: K's own near samples, which land in those cells, say where it
  is), each on a ``zenoh.handlers.RingChannel`` pulled with ``try_recv`` every tick, every
  sample decoded with ``protocol.messages.Pose.decode``;
* one UDP datagram sent and received per tick on 127.0.0.1 (a socket sending to itself; the
  size of a robot's torque burst on the fallback CAN bus, ``protocol.udp_bus``);
* one put per tick of its own 56-byte pose (``struct`` ``<7d``) on a key of its own team
  (``floor-<pid>``), which no robot subscribes to, so it adds nothing to their load.

At exit (``--duration`` over, or SIGTERM/SIGINT) it prints one JSON line: ticks, overruns
(and ``overrun_at``: the clock time of the deadline after each overrun and the ticks skipped),
samples pulled per second (over the first to the last sample), the leader-pose age at the
pull (pose stamp -> the floor tick that pulled it, wall ms), and its own CPU time by thread
(``/proc/self/task/*/stat``, summed by thread name; ``main`` is the loop thread).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import sys
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")
POSE = struct.Struct("<7d")          # stamp, x, y, theta, v, w, seq: 56 bytes
RING = 64


def threads(pid: int | None = None) -> dict[int, tuple[str, float]]:
    """CPU seconds per thread of ``pid`` (default: this process): {tid: (name, seconds)};
    the main thread (a robot's control loop) is ``main``.  In a robot process the others
    are Zenoh's: its Rust runtime (``rx-*``, ``tx-*``, ``acc-*``, ``net-*``, ``app-*``;
    trailing numbers dropped) and the thread that runs the Python subscriber callbacks
    (named ``python`` like the process; any other Python thread is named so too)."""
    pid = os.getpid() if pid is None else pid
    out: dict[int, tuple[str, float]] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                head, rest = f.read().rsplit(")", 1)
            name = "main" if int(tid) == pid else head.split("(", 1)[1]
            name = name.rstrip("0123456789").rstrip("-") or name
            fields = rest.split()
            out[int(tid)] = (name, (int(fields[11]) + int(fields[12])) / CLK_TCK)
        except (OSError, IndexError, ValueError):
            continue
    return out


def thread_cpu() -> dict[str, float]:
    """CPU seconds of this process per thread name (:func:`threads` summed by name)."""
    out: dict[str, float] = {}
    for name, sec in threads().values():
        out[name] = out.get(name, 0.0) + sec
    return out


def _pct(vals: list[float]) -> dict:
    if not vals:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    import numpy as np
    a = np.asarray(vals)
    return {"n": len(vals), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


class Floor:
    def __init__(self, session, team: str, scn, as_robot: int, clock, period: float):
        import zenoh

        from formation.core.neighbourhood import Neighbourhood
        from protocol import keys
        self.zenoh, self.keys = zenoh, keys
        self.session, self.team, self.clock, self.T = session, team, clock, period
        spec = scn.robot_by_id(as_robot)
        self.rid = as_robot
        full = set()
        if spec.role == "follower":
            full.add(spec.leader)
        else:                                   # a leader hears its direct followers
            full.update(r.id for r in scn.robots if r.role == "follower" and r.leader == as_robot)
        self.leader_id = spec.leader if spec.role == "follower" else None
        self.full_ids = full
        self.subs = [(rid, session.declare_subscriber(keys.pose_key(team, rid), zenoh.handlers.RingChannel(RING)))
                     for rid in sorted(full)]
        self.hood = Neighbourhood.for_scenario(scn)
        self.near: dict = {}
        self.resubscribes = 0
        self.last_k = -1
        self.overrun_at: list[tuple[float, int]] = []
        self._update_cells(*spec.start[:2])
        own_team = f"floor-{os.getpid()}"
        self.pub = session.declare_publisher(keys.pose_key(own_team, 0))
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp.setblocking(False)
        self.udp_to = self.udp.getsockname()
        # a torque burst of two frames on the fallback bus: two 28-byte records + 8 data bytes
        self.dgram = bytes(2 * (28 + 8))
        self.buf = bytearray(2048)
        self.rx_full = self.rx_near = self.udp_rx = self.decode_errors = 0
        self.first_rx = self.last_rx = None
        self.ages: list[float] = []

    def _update_cells(self, x: float, y: float) -> None:
        added, removed = self.hood.update(x, y)
        for cell in sorted(added):
            self.near[cell] = self.session.declare_subscriber(
                self.keys.near_cell_key(self.team, *cell), self.zenoh.handlers.RingChannel(RING))
        for cell in removed:
            sub = self.near.pop(cell, None)
            if sub is not None:
                sub.undeclare()
        if added or removed:
            self.resubscribes += 1

    def tick(self, k: int, deadline: float) -> None:
        from protocol.messages import Pose
        from protocol.errors import ProtocolError
        now = self.clock.now()
        if k > self.last_k + 1 and self.last_k >= 0:      # the loop skipped: an overrun
            self.overrun_at.append((deadline, k - self.last_k - 1))
        self.last_k = k
        n = 0
        for rid, sub in self.subs:
            while (s := sub.try_recv()) is not None:
                n += 1
                try:
                    p = Pose.decode(s.payload)
                except ProtocolError:
                    self.decode_errors += 1
                    continue
                self.rx_full += 1
                if rid == self.leader_id:
                    self.ages.append(self.clock.to_wall(now - p.stamp) * 1e3)
        where = None
        for sub in self.near.values():
            while (s := sub.try_recv()) is not None:
                n += 1
                try:
                    p = Pose.decode(s.payload)
                except ProtocolError:
                    self.decode_errors += 1
                    continue
                self.rx_near += 1
                if p.robot_id == self.rid:
                    where = p
        if where is not None:
            self._update_cells(where.x, where.y)
        if n:
            if self.first_rx is None:
                self.first_rx = (now, self.rx_full + self.rx_near - n)
            self.last_rx = (now, self.rx_full + self.rx_near)
        try:
            self.udp.sendto(self.dgram, self.udp_to)
            self.udp.recv_into(self.buf)
            self.udp_rx += 1
        except BlockingIOError:
            pass
        self.pub.put(POSE.pack(now, 1.0, 2.0, 0.3, 0.5, 0.0, float(k)))

    def reset(self) -> None:
        self.last_k = -1
        self.overrun_at = []
        self.rx_full = self.rx_near = self.udp_rx = self.decode_errors = 0
        self.first_rx = self.last_rx = None
        self.ages = []

    def summary(self) -> dict:
        rate = None
        if self.first_rx is not None and self.last_rx[0] > self.first_rx[0]:
            rate = (self.last_rx[1] - self.first_rx[1]) / self.clock.to_wall(self.last_rx[0] - self.first_rx[0])
            rate *= self.clock.to_wall(1.0)         # per clock second, as benchmarks.scale's robots
        return {"as_robot": self.rid, "full_rate_ids": sorted(self.full_ids),
                "rx_full": self.rx_full, "rx_near": self.rx_near, "decode_errors": self.decode_errors,
                "rx_per_s": rate, "udp_rx": self.udp_rx, "near_cells": len(self.near),
                "resubscribes": self.resubscribes, "leader_age_at_pull_ms": _pct(self.ages),
                "overrun_at": self.overrun_at}


def run(connect: list[str], team: str, scenario: str, as_robot: int, epoch: float | None,
        speed: float, duration: float, rt_priority: int = 0, listen: list[str] | None = None) -> dict:
    import gc

    from agents.loop import FixedRateLoop
    from agents.runtime import set_realtime
    from formation.clock import from_args
    from formation.scenario import load
    from protocol.zenoh_config import open_session, peer_config

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    rt = set_realtime(rt_priority, "floor")       # before Zenoh: its threads inherit it
    t_begin = time.monotonic()
    scn = load(scenario)
    period = 1.0 / float(scn.control["rate_hz"])
    clock = from_args(speed, epoch)
    session = open_session(peer_config(connect=connect, listen=listen))
    floor = Floor(session, team, scn, as_robot, clock, period)
    try:                                          # robot K's phase of the period
        from agents.robot import default_phase
        phase = default_phase(scn, as_robot) * period
    except Exception:                             # the robots' rule: 0.2 + 0.15 per level
        spec, depth = scn.robot_by_id(as_robot), 0
        while spec.role == "follower":
            spec, depth = scn.robot_by_id(spec.leader), depth + 1
        phase = min(0.8, 0.2 + 0.15 * depth) * period
    for k in range(20):                           # first-call caches off the clock
        floor.tick(-1, 0.0)
    floor.reset()                                 # count from the loop's start only
    gc.collect()
    gc.freeze()
    gc.disable()
    loop = FixedRateLoop(clock, period, phase=phase)
    loop.start_at_or_after(clock.now() + period)
    t_end = clock.now() + duration * speed
    cpu0 = thread_cpu()
    w0 = time.monotonic()
    loop.run(floor.tick, lambda: bool(stop) or clock.now() >= t_end)
    wall = time.monotonic() - w0
    cpu1 = thread_cpu()
    gc.enable()
    session.close()
    floor.udp.close()
    by_thread = {k: v - cpu0.get(k, 0.0) for k, v in cpu1.items()}
    out = loop.stats.summary()
    out.update(floor.summary())
    out.update(kind="floor", rate_hz=1.0 / period, speed=speed, loop_wall_s=wall,
               sched=f"SCHED_FIFO {rt_priority}" if rt else "SCHED_OTHER",
               cpu_by_thread_s=dict(sorted(cpu1.items(), key=lambda kv: -kv[1])),
               cpu_loop_by_thread=({k: v / wall for k, v in sorted(by_thread.items(), key=lambda kv: -kv[1])}
                                   if wall > 0 else {}),
               cpu_loop=sum(by_thread.values()) / wall if wall > 0 else None,
               process_s=time.monotonic() - t_begin)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.floor", description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (127.0.0.1 only)")
    ap.add_argument("--listen", action="append", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--team", required=True)
    ap.add_argument("--scenario", required=True, help="the launch's scenario (robot K's keys, the rate)")
    ap.add_argument("--as-robot", type=int, default=2, help="the robot whose subscriptions it copies")
    ap.add_argument("--epoch", type=float, default=None, help="the launch's clock epoch (monotonic s)")
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=60.0, help="wall seconds of the loop")
    ap.add_argument("--rt-priority", type=int, default=0)
    ap.add_argument("--json", default=None, help="also write the result here")
    a = ap.parse_args(argv)
    res = run(a.connect, a.team, a.scenario, a.as_robot, a.epoch, a.speed, a.duration,
              a.rt_priority, a.listen)
    line = json.dumps(res)
    if a.json:
        Path(a.json).write_text(line + "\n")
    print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
