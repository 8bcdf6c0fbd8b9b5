"""A plant and robot processes started one by one (not through the launcher, which ends
the run when a child dies), watched from the test's own Zenoh session: the session is the
hub the processes connect to (as the launcher's is), so killing any process never takes
the observer down.

Synchronisation is on events only: READY lines, liveliness tokens, status samples, truth
samples (bounded waits on conditions).  Every process is ended by pid (procs fixture).

Speed: FORMATION_FAULT_SPEED (default 1).  Measured on the loaded 2-core dev machine
(load average ~4-6 from parallel work), 20 s of paper-static through `formation launch`:
overruns per robot 0/0/0 at 1x, 0/1/1 at 2x, 5/4/10 at 3x, 19/43/49 at 4x; the full
paper-static with the issue's link at 2x: 35 overruns and 3 watchdog re-arms in 85 s (at
2x the 0.1 s axis watchdog is 50 ms wall).  The fault cases are short, so they run at
real time, where the timing assertions mean what they say.
"""
from __future__ import annotations

import itertools
import json
import math
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np

from protocol import keys
from protocol.messages import Obstacles, Status, Truth
from protocol.rejects import decode_or_reject
from protocol.zenoh_config import AliveWatcher, free_tcp_port, open_session, peer_config
from stack_helpers import ROOT, formation_cmd, pid_alive

SPEED = float(os.environ.get("FORMATION_FAULT_SPEED", "1"))
RT = os.environ.get("FORMATION_FAULT_RT", "1") == "1"       # SCHED_FIFO as the launcher asks
_n = itertools.count()


def scenario(tmp_path: Path, extra: str = "", duration: float = 40.0,
             name: str = "fault", base: str = "paper-static") -> Path:
    """scenarios/<base>.toml with a shorter duration, a [scenario] name and extra TOML."""
    import re
    src = (ROOT / f"scenarios/{base}.toml").read_text()
    src = src.replace(f'name = "{base}"', f'name = "{name}"')
    src = re.sub(r"(?m)^duration = .*$", f"duration = {duration}", src, count=1)
    p = tmp_path / f"{name}.toml"
    p.write_text(src + "\n" + extra + "\n")
    return p


class Stack:
    def __init__(self, procs, tmp_path: Path, scn_path: Path, speed: float = SPEED):
        from formation.scenario import load
        self.procs = procs
        self.scn = load(scn_path)
        self.scn_path = scn_path
        self.speed = speed
        self.out = tmp_path / "out"
        self.out.mkdir(exist_ok=True)
        self.T = 1.0 / self.scn.control["rate_hz"]
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.team = f"fault-{os.getpid()}-{next(_n)}"
        self.epoch = time.monotonic()
        self.prefix = f"t{os.getpid()}x{next(_n)}-"
        self.common = ["--speed", repr(float(speed)), "--epoch", repr(self.epoch),
                       "--team", self.team, "--out", str(self.out), "--can-prefix", self.prefix,
                       "--connect", self.ep]
        self.session = open_session(peer_config(listen=[self.ep]))
        self.cond = threading.Condition()
        self.status: dict[int, list[tuple[float, Status]]] = {r.id: [] for r in self.scn.robots}
        self.truth: list[tuple[float, Truth]] = []
        self.t0: float | None = None
        self.subs = [
            self.session.declare_subscriber(keys.all_status_key(self.team), self._on_status),
            self.session.declare_subscriber(keys.truth_key(self.team), self._on_truth),
            self.session.declare_subscriber(keys.obstacles_key(self.team), self._on_world)]
        self.alive = AliveWatcher(self.session, keys.all_alive_key(self.team))
        self.plant = None
        self.robots: dict[int, object] = {}
        self.ids = [r.id for r in self.scn.robots]

    # --- observation -----------------------------------------------------------------------
    def _on_status(self, sample) -> None:
        st = decode_or_reject(Status.decode, sample.payload, None, "status")
        if st is None:
            return
        with self.cond:
            self.status.setdefault(st.robot_id, []).append((time.monotonic(), st))
            self.cond.notify_all()

    def _on_truth(self, sample) -> None:
        tr = decode_or_reject(Truth.decode, sample.payload, None, "truth")
        if tr is None:
            return
        with self.cond:
            self.truth.append((time.monotonic(), tr))
            self.cond.notify_all()

    def _on_world(self, sample) -> None:
        w = decode_or_reject(Obstacles.decode, sample.payload, None, "world")
        if w is None:
            return
        with self.cond:
            if self.t0 is None:
                self.t0 = round((w.stamp - w.t) / self.T) * self.T
                self.cond.notify_all()

    def scn_time(self, mono: float | None = None) -> float:
        """Scenario time of a time.monotonic() reading."""
        m = time.monotonic() if mono is None else mono
        return (m - self.epoch) * self.speed - self.t0

    def wait_status(self, rid: int, pred, timeout: float, after: float = 0.0):
        """First status of robot rid received after monotonic ``after`` with pred(status)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                for mono, st in self.status.get(rid, []):
                    if mono >= after and pred(st):
                        return mono, st
                rest = deadline - time.monotonic()
                if rest <= 0:
                    last = [(round(m - after, 3), s.mode, s.reason) for m, s in self.status.get(rid, [])[-8:]]
                    raise AssertionError(f"robot {rid}: no matching status within {timeout} s; "
                                         f"last: {last}")
                self.cond.wait(rest)

    def latest_status(self, rid: int) -> Status:
        with self.cond:
            return self.status[rid][-1][1]

    def wait_time(self, t: float, timeout: float) -> None:
        """Until the plant's truth reports scenario time >= t."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not (self.truth and self.truth[-1][1].t >= t):
                rest = deadline - time.monotonic()
                if rest <= 0:
                    raise AssertionError(f"scenario time {t} not reached within {timeout} s")
                self.cond.wait(rest)

    def wait_truth(self, pred, timeout: float, after: float = 0.0):
        """First truth sample received after ``after`` with pred(t, ids, states (N, 5))."""
        deadline = time.monotonic() + timeout
        i = 0
        with self.cond:
            while True:
                while i < len(self.truth):
                    mono, tr = self.truth[i]
                    i += 1
                    if mono >= after and pred(tr.t, tr.robot_ids, np.asarray(tr.states)):
                        return mono, tr
                rest = deadline - time.monotonic()
                if rest <= 0:
                    raise AssertionError(f"no matching truth sample within {timeout} s")
                self.cond.wait(rest)

    # --- processes -----------------------------------------------------------------------
    def start_plant(self, *extra):
        rt = ["--rt-priority", "30"] if RT else []
        self.plant = self.procs.start(formation_cmd("plant", self.scn_path, *self.common, *rt, *extra))
        self.plant.wait_line(lambda l: l.startswith("READY plant"), timeout=60)
        return self.plant

    def start_robot(self, rid: int):
        rt = ["--rt-priority", "20"] if RT else []
        p = self.procs.start(formation_cmd("robot", self.scn_path, "--id", rid, *self.common, *rt))
        self.robots[rid] = p
        p.wait_line(lambda l: l.startswith(f"READY robot {rid}"), timeout=60)
        return p

    def start(self, run_until: float = 2.0) -> None:
        """Plant and every robot; returns once scenario time ``run_until`` is reached."""
        self.start_plant()
        for rid in self.ids:
            self.start_robot(rid)
        want = [keys.alive_plant_key(self.team)] + [keys.alive_robot_key(self.team, r) for r in self.ids]
        assert self.alive.wait_all(want, timeout=30), sorted(self.alive.alive)
        for rid in self.ids:
            self.wait_status(rid, lambda s: s.mode in ("run", "done"), timeout=30)
        self.wait_time(run_until, timeout=run_until / self.speed + 30)

    def alive_key(self, rid: int | None) -> str:
        return keys.alive_plant_key(self.team) if rid is None else keys.alive_robot_key(self.team, rid)

    def signal(self, rid: int | None, sig) -> float:
        """Send sig to robot rid (None: the plant); returns the monotonic time of sending."""
        p = self.plant if rid is None else self.robots[rid]
        t = time.monotonic()
        os.kill(p.pid, sig)
        return t

    def stop(self) -> dict[str, int]:
        """SIGINT every live process (robots first), by pid; their exit codes."""
        rcs = {}
        for name, p in [*((f"robot{r}", p) for r, p in self.robots.items()), ("plant", self.plant)]:
            if p is None:
                continue
            if pid_alive(p.pid):
                try:
                    os.kill(p.pid, signal.SIGCONT)
                    os.kill(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
            try:
                rcs[name] = p.wait(15)
            except Exception:
                rcs[name] = None
        return rcs

    def close(self) -> None:
        for s in self.subs:
            try:
                s.undeclare()
            except Exception:
                pass
        try:
            self.alive.close()
        except Exception:
            pass
        self.session.close()

    # --- results ---------------------------------------------------------------------------
    def plant_record(self):
        d = np.load(self.out / "plant.npz")
        return d["t"], d["state"], d["tau"], [int(i) for i in d["ids"]]

    def timing(self, name: str) -> dict:
        return json.loads((self.out / f"timing-{name}.json").read_text())


REST_WHEEL_SPEED = 1e-3     # rad/s: below this a wheel counts as at rest in braked()


def braked(scn, state: np.ndarray, tau: np.ndarray, i: int) -> np.ndarray:
    """(T,) True at the ticks where robot i's applied torques were its axes' watchdog
    brake (formation.core.dynamics.watchdog_brake): opposing each wheel's motion, no more
    than the law gives for the wheel speed the tick began with, no less than for the one
    it ended with (the plant re-evaluates the brake within a tick)."""
    from formation.core.dynamics import watchdog_brake, wheel_speeds
    from formation.core.params import RobotParams
    p = RobotParams.true(scn)
    b = scn.plant["watchdog_brake"]
    law = np.vectorize(lambda om: watchdog_brake(om, b))
    om0 = np.stack(wheel_speeds(state[:-1, i, 3], state[:-1, i, 4], p), 1)     # (T-1, 2)
    om1 = np.stack(wheel_speeds(state[1:, i, 3], state[1:, i, 4], p), 1)
    hi, lo = np.abs(law(om0)), np.abs(law(om1))
    tk = tau[1:, i]
    ok = ((np.abs(tk) <= np.maximum(hi, lo) + 1e-9) & (np.abs(tk) >= np.minimum(hi, lo) - 1e-9)
          & (tk * om0 <= 1e-12))
    # A wheel at rest: the brake law is linear there, so the torque is as small as the speed
    # and the bracket above is below the plant's sub-step resolution; what matters is that it
    # stays that small (a robot at rest under torque would fail this).
    at_rest = (np.abs(om0) < REST_WHEEL_SPEED) & (np.abs(om1) < REST_WHEEL_SPEED)
    ok |= at_rest & (np.abs(tk) <= abs(watchdog_brake(REST_WHEEL_SPEED, b)) + 1e-9)
    out = np.zeros(len(state), dtype=bool)
    out[1:] = np.all(ok, axis=1)
    return out


def safety(scn, state: np.ndarray) -> dict:
    """Collisions and clearances over a (T, N, 5) truth record (static obstacles)."""
    body = scn.robot["body_radius"]
    xy = state[:, :, :2]
    n = xy.shape[1]
    d = np.full(xy.shape[0], np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            d = np.fmin(d, np.hypot(*(xy[:, i] - xy[:, j]).T))
    d[np.isnan(xy).any(axis=(1, 2))] = np.nan
    robot_gap = d - 2 * body
    clear = np.full(xy.shape[0], np.inf)
    for o in scn.obstacles:
        cx, cy = o.center
        for i in range(n):
            clear = np.minimum(clear, np.hypot(xy[:, i, 0] - cx, xy[:, i, 1] - cy) - o.radius - body)
    keep = np.isfinite(robot_gap)                       # a resumed plant's record starts later
    robot_gap, clear = robot_gap[keep], clear[keep]
    hits = (robot_gap < 0) | (clear < 0)
    events = int(hits[0]) + int(np.count_nonzero(hits[1:] & ~hits[:-1]))
    return {"collisions": events, "min_robot_gap": float(robot_gap.min()),
            "min_obstacle_clearance": float(clear.min()) if scn.obstacles else math.inf}


def formation_error(scn, state: np.ndarray, ids: list[int]) -> dict[int, np.ndarray]:
    """Follower id -> (T,) distance to its eq.-22 slot from its leader's true pose."""
    from formation.metrics import slot_positions
    col = {rid: i for i, rid in enumerate(ids)}
    out = {}
    for r in scn.robots:
        if r.role != "follower":
            continue
        L = state[:, col[r.leader]]
        sx, sy = slot_positions(L[:, 0], L[:, 1], L[:, 2], r.separation, r.bearing,
                                scn.robot.get("castor_offset", 0.0))
        F = state[:, col[r.id]]
        out[r.id] = np.hypot(F[:, 0] - sx, F[:, 1] - sy)
    return out


def first_time(t: np.ndarray, cond: np.ndarray, after: float) -> float | None:
    """First t >= after at which cond holds (None if never)."""
    idx = np.nonzero((t >= after) & cond)[0]
    return float(t[idx[0]]) if len(idx) else None


def settled_time(t: np.ndarray, cond: np.ndarray, after: float) -> float | None:
    """First t >= after from which cond holds to the end of the record."""
    ok = cond & (t >= after)
    bad = np.nonzero(~ok & (t >= after))[0]
    if len(bad) == 0:
        return float(t[t >= after][0]) if np.any(t >= after) else None
    nxt = bad[-1] + 1
    return float(t[nxt]) if nxt < len(t) else None
