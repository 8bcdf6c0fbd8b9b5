"""The robot's records: the per-tick record and its MCAP stream (protocol.records).

Every tick's row (estimate, reference, torques, surfaces, mode) goes into arrays indexed
by the scenario tick k >= 0, and, when the robot streams, as three messages to
``robot<N>.mcap``, written at the end of every STREAM_BATCH-th tick for the ticks since
(after the torque frames and the pose put), and before any other message, so the stream
keeps its order; every FLUSH_EVERY wall s the rows, the loop samples since the last batch
and a flush to the kernel, so a SIGKILL loses at most that.  The arrays are written at
exit as ``robot<N>.npz``, a derived copy for older tools and benchmarks.
"""
from __future__ import annotations

import math

import numpy as np

from protocol import records

STREAM_BATCH = 10            # ticks whose rows are written together (within FLUSH_EVERY)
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
        self.pending: list[tuple[int, float, str]] = []    # rows not yet in the stream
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
        """Tick k's row for the stream (its three messages, written with the rows pending
        every STREAM_BATCH ticks); every FLUSH_EVERY the rows, the new loop samples and a
        flush."""
        w = self.writer
        if w is None or k >= self.n:
            return
        pending = self.pending
        pending.append((k, ferr, mode))
        due = w.due()
        if len(pending) >= STREAM_BATCH or due:
            self.write_pending()
        if due:
            self.stream_loop(records.log_time(k * self.T), loop_stats)
            w.flush()

    def write_pending(self) -> None:
        """The pending rows' messages, in tick order (one pass: a robot's loop runs cold
        between ticks, and formatting ten rows together costs less than ten apart)."""
        pending = self.pending
        if not pending:
            return
        w, top, T = self.writer, self.topic, self.T
        t_est, t_ref, t_ctl = top["estimate"], top["reference"], top["control"]
        rec = self.rec
        x_est, y_est, th_est = rec["x_est"], rec["y_est"], rec["theta_est"]
        x_ref, y_ref, th_ref = rec["x_ref"], rec["y_ref"], rec["theta_ref"]
        tau_r, tau_l, s1, s2 = rec["tau_right"], rec["tau_left"], rec["s1"], rec["s2"]
        v_ref, w_ref, v_est, w_est = rec["v_ref"], rec["w_ref"], rec["v_est"], rec["w_est"]
        age, done = rec["leader_age"], rec["done"]
        log_time, pose_msg, control_msg, hypot = (records.log_time, records.pose_msg,
                                                  records.control_msg, math.hypot)
        for k, ferr, mode in pending:
            t = k * T
            ns = log_time(t)
            xe, ye = x_est[k], y_est[k]
            w.write(t_est, ns, pose_msg(ns, xe, ye, th_est[k]))
            xr = x_ref[k]
            if xr == xr:                  # not NaN: this tick computed a reference
                yr = y_ref[k]
                w.write(t_ref, ns, pose_msg(ns, xr, yr, th_ref[k]))
                terr = hypot(xr - xe, yr - ye)
            else:
                terr = math.nan
            w.write(t_ctl, ns, control_msg(
                k, t, tau_r[k], tau_l[k], s1[k], s2[k], v_ref[k], w_ref[k], v_est[k], w_est[k],
                ferr, terr, age[k] * 1e3, mode, done[k] == 1.0))
        pending.clear()

    def stream_loop(self, ns: int, st) -> None:
        """The loop samples (agents.loop.LoopTiming ``st``) since the last batch, as one
        message: cheap per sample."""
        if self.writer is None or st is None or st.n <= self.loop_sent:
            return
        self.write_pending()
        a, b = self.loop_sent, st.n
        self.writer.write(self.topic["loop"], ns, records.json_msg(
            {"first": a, "latency": st._lat[a:b].tolist(), "exec": st._exec[a:b].tolist(),
             "wake": st._wake[a:b].tolist()}))
        self.loop_sent = b

    def stream_status(self, t: float, mode: str, reason: str, overruns, counters) -> None:
        if self.writer is None:
            return
        self.write_pending()              # the stream stays in time order
        self.writer.write("/status", records.log_time(t), records.json_msg(
            {"process": f"robot{self.rid}", "t": t, "mode": mode, "reason": reason,
             "overruns": overruns, "counters": counters}))

    def close(self) -> None:
        if self.writer is not None:
            try:
                self.write_pending()
            finally:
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
