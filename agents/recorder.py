"""The robot's records: the per-tick record and its MCAP stream (protocol.records).

Every tick's row (estimate, reference, torques, surfaces, mode) goes into arrays indexed
by the scenario tick k >= 0, and, when the robot streams, as three messages to
``robot<N>.mcap`` at the end of the tick (after the torque frames and the pose put);
every FLUSH_EVERY wall s the loop samples since the last batch and a flush to the kernel,
so a SIGKILL loses at most that.  The arrays are written at exit as ``robot<N>.npz``, a
derived copy for older tools and benchmarks.
"""
from __future__ import annotations

import math

import numpy as np

from protocol import records

MODE_CODES = {"arming": 0, "run": 1, "hold": 2, "done": 3, "fault": 4, "stopping": 5,
              "overload": 6, "halted": 7}
COLUMNS = ("t", "x_ref", "y_ref", "theta_ref", "v_ref", "w_ref", "tau_right", "tau_left",
           "s1", "s2", "x_est", "y_est", "theta_est", "v_est", "w_est", "leader_age",
           "done", "mode")


class Recorder:
    def __init__(self, robot_id: int, duration: float, rate_hz: float, out=None,
                 stream: bool = True):
        self.rid = robot_id
        self.T = 1.0 / rate_hz
        self.n = int(math.ceil(duration * rate_hz)) + 2
        self.rec = {name: np.full(self.n, np.nan) for name in COLUMNS}
        self.leader_ages: list[float] = []      # wall s, every tick with a leader pose
        self.leader_e2e: list[float] = []       # leader tick -> our torque frame, wall s
        self.writer = None
        self.loop_sent = 0                      # loop samples already in the stream
        if out is not None and stream:
            topics = {t: sch for t, sch in records.robot_topics(robot_id).items()
                      if not t.endswith("/pose")}            # the true pose is the plant's
            topics["/status"] = records.GLOBAL_TOPICS["/status"]
            self.writer = records.open_segment(out, f"robot{robot_id}", topics,
                                               metadata={"process": f"robot{robot_id}"})
            self.topic = {n: f"/robot{robot_id}/{n}" for n in ("estimate", "reference",
                                                              "control", "loop")}

    def leader_age(self, k: int, age: float) -> None:
        """The age (wall s) of the newest leader pose at tick k."""
        self.leader_ages.append(age)
        if k < self.n:
            self.rec["leader_age"][k] = age

    def row(self, k: int, t: float, own, out) -> None:
        """Tick k's row: ``own`` the estimate, ``out`` the agents.control.Output."""
        if k >= self.n:
            return
        rec = self.rec
        rec["t"][k] = t
        rec["tau_right"][k], rec["tau_left"][k] = out.tau_right, out.tau_left
        rec["mode"][k] = MODE_CODES[out.mode]
        cmd = out.cmd
        if cmd is not None:
            r = cmd.ref
            rec["x_ref"][k], rec["y_ref"][k], rec["theta_ref"][k] = r.x, r.y, r.theta
            rec["v_ref"][k], rec["w_ref"][k] = r.v, r.w
            rec["s1"][k], rec["s2"][k] = cmd.s1, cmd.s2
            rec["done"][k] = float(cmd.done)
        rec["x_est"][k], rec["y_est"][k], rec["theta_est"][k] = own.x, own.y, own.theta
        rec["v_est"][k], rec["w_est"][k] = own.v, own.w

    def stream_tick(self, k: int, ferr: float, mode: str, loop_stats) -> None:
        """Tick k's row into the stream (its three messages); every FLUSH_EVERY the new
        loop samples and a flush."""
        w = self.writer
        if w is None or k >= self.n:
            return
        rec, top = self.rec, self.topic
        t = k * self.T
        ns = records.log_time(t)
        xe, ye, the = rec["x_est"][k], rec["y_est"][k], rec["theta_est"][k]
        w.write(top["estimate"], ns, records.pose_msg(ns, xe, ye, the))
        xr = rec["x_ref"][k]
        if xr == xr:                      # not NaN: this tick computed a reference
            yr = rec["y_ref"][k]
            w.write(top["reference"], ns, records.pose_msg(ns, xr, yr, rec["theta_ref"][k]))
            terr = math.hypot(xr - xe, yr - ye)
        else:
            terr = math.nan
        w.write(top["control"], ns, records.control_msg(
            k, t, rec["tau_right"][k], rec["tau_left"][k], rec["s1"][k], rec["s2"][k],
            rec["v_ref"][k], rec["w_ref"][k], rec["v_est"][k], rec["w_est"][k], ferr, terr,
            rec["leader_age"][k] * 1e3, mode, rec["done"][k] == 1.0))
        if w.due():
            self.stream_loop(ns, loop_stats)
            w.flush()

    def stream_loop(self, ns: int, st) -> None:
        """The loop samples (agents.loop.LoopTiming ``st``) since the last batch, as one
        message: cheap per sample."""
        if self.writer is None or st is None or st.n <= self.loop_sent:
            return
        a, b = self.loop_sent, st.n
        self.writer.write(self.topic["loop"], ns, records.json_msg(
            {"first": a, "latency": st._lat[a:b].tolist(), "exec": st._exec[a:b].tolist(),
             "wake": st._wake[a:b].tolist()}))
        self.loop_sent = b

    def stream_status(self, t: float, mode: str, reason: str, overruns, counters) -> None:
        if self.writer is None:
            return
        self.writer.write("/status", records.log_time(t), records.json_msg(
            {"process": f"robot{self.rid}", "t": t, "mode": mode, "reason": reason,
             "overruns": overruns, "counters": counters}))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def arrays(self, loop_stats=None, **lists) -> dict:
        """The npz copy: the record, the loop's samples, the figures' lists (in ms)."""
        rec = dict(self.rec)
        if loop_stats is not None:
            rec.update({f"loop_{k}": v for k, v in loop_stats.samples().items()})
        rec["leader_ages_ms"] = np.asarray(self.leader_ages) * 1e3
        rec["leader_e2e_ms"] = np.asarray(self.leader_e2e) * 1e3
        for name, values in lists.items():
            rec[name] = values
        return rec
