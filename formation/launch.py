"""`formation launch SCENARIO [--out DIR] [--speed X]`: the whole stack as OS processes.

Starts the plant and one process per robot (and a Zenoh router when asked: ``--router``
or ``[zenoh] router = true`` in the scenario), all on one shared clock (``--epoch`` =
the launcher's time.monotonic(), ``--speed``).  Zenoh: every process is a peer on
127.0.0.1 that connects to the launcher's listening endpoint (or to the router);
multicast scouting is off everywhere (protocol.zenoh_config).  ``--secure`` (issue 13,
formation/secure.py): a per-run CA and certificate per process, an mTLS router on
``tls/127.0.0.1`` with the run's ACL, every process (launcher too) its client.

Readiness through liveliness only: the launcher waits until the plant's and every
robot's token are alive (a robot declares its token once its axes are armed), the plant
then picks the start time.  Progress (simulated time, per-robot mode) goes to stderr:
one updating line on a tty, a line every few seconds otherwise.

The run ends at the scenario duration (the plant's truth time, or the shared clock when
no truth comes: the plant is down), or once every robot has been done for
``formation.sim.SETTLE`` s, or on Ctrl-C (exit 130).  A process that dies unplanned does
not end it (the robots detect a dead leader or plant and make their safe stop): the exit
is recorded, and the launcher exits 1 at the end with its last log lines;
``--on-exit stop`` stops everything at the first exit instead (and on a live process's
token missing for LIVELINESS_GRACE s).  ``--respawn [N]`` starts a robot or the plant
that died unplanned (after the start) again after ``--respawn-delay`` wall s, at most N
times per process, through the restart fault's code path (a robot joins from where it
stands, the plant resumes from its checkpoint).  The rule: a respawned death still
counts -- it is in ``launch.exits`` (``respawned: true``), metrics.json says
``complete: false`` ("child died: robot3 (SIGKILL), respawned") and the exit status is 1.  A lost token of a live process (e.g. frozen
longer than the 1 s Zenoh lease) is logged once, and once more when it is back.  Without
a robot process left, without the Zenoh router, or after a death before the start (the
plant starts the clock only once every robot is there), the run stops.

Fault plans: the scenario's ``[[process_faults]]`` (``target`` "robot N" | "plant",
``kind`` kill | stop | restart, ``at``, ``duration``) are applied on the scenario clock
(``(time.monotonic() - epoch) * speed - t0``, t0 from the plant's truth): kill = SIGKILL;
stop = SIGSTOP, SIGCONT after ``duration``; restart = SIGKILL, then the same command
line again after ``duration`` (the plant's with ``--resume``: it goes on from its
checkpoint; a robot joins the running grid by itself).  A planned kill is no failure.

Exit status: 130 interrupted > 1 a child died unplanned (or failed, or never got ready)
> 3 collisions or envelope violations in metrics.json > 0.  Stopping: SIGCONT (a
SIGSTOPped child ignores the rest), SIGINT to the robots, then to the plant (and the
router), each followed by SIGTERM and SIGKILL after bounded waits; every child also
gets PR_SET_PDEATHSIG so none outlives a killed launcher.

DIR receives: ``processes.json`` (as soon as the processes start), ``logs/*.log``,
``can-robot<N>.log`` (candump format, python-can's logger, one per channel, written by
a passive listener in the launcher), per-process ``timing-*.json``, the records each
process streams while it runs (``plant.mcap``, ``robot<N>.mcap``, restarts in further
segments; protocol.records) and their ``.npz`` copies written at exit, ``run.mcap``
(every segment merged, plus ``/faults``), and, merged by control tick, ``trajectory.csv`` and
``metrics.json`` with the schema of ``formation simulate`` plus a ``launch`` key (loop
timing, overruns, leader-pose age, ``events``: liveliness lost/back, exits, faults, each
``{"t", "what", "process", "pid"}``; ``exits``: the unplanned ones), ``faults`` (one
entry per [[process_faults]] entry: kind, target, at, applied_at, ended_at, pid and per
follower ``back_in_slot_after``), ``complete`` and ``incomplete_reason``; the same
figures and ``loop_timing.png``.  The merge (records read by formation.run_records)
rests on the plant's truth: a robot killed for good has its stream up to within a flush
period (0.5 s) of the kill, its reference columns are NaN after it; a restarted robot's
or plant's record is its segments in order.  The plant's truth samples the launcher
received (10 Hz) go to ``truth-launcher.npz``; the merge fills the ticks no plant stream
holds from them (``launch.truth_filled_ticks``).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from agents import runtime as _runtime  # noqa: F401  (registers the [zenoh] section)

from .scenario import ScenarioError, load

STOP_WAITS = (1.5, 1.0, 1.0)     # s after SIGINT, SIGTERM, SIGKILL
READY_TIMEOUT = 60.0             # wall s for every token to appear (at 1x or faster)
LIVELINESS_GRACE = 3.0           # wall s a live child's token may be missing before the run
                                 # fails under --on-exit stop (by default a lost token is
                                 # only logged): with the 1 s Zenoh lease an overloaded
                                 # launcher (SCHED_OTHER under RT throttling) can drop a link
                                 # that reconnects at once; a dead child is caught by poll()
LOG_TAIL = 15
RT_PLANT = 30                    # SCHED_FIFO priorities (the plant is the "hardware")
RT_ROBOT = 20


# --- child processes ------------------------------------------------------------------------
def _pdeathsig() -> None:                       # runs in the child before exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)           # PR_SET_PDEATHSIG
    except Exception:
        pass


class Child:
    def __init__(self, role: str, robot: int | None, cmd: list[str], log_path: Path, env=None):
        self.role, self.robot, self.cmd, self.log_path = role, robot, cmd, log_path
        self.env = env
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "wb")
        self.pids: list[int] = []
        self._start(cmd)

    def _start(self, cmd: list[str]) -> None:
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, preexec_fn=_pdeathsig, env=self.env)
        self.pid = self.proc.pid
        self.pids.append(self.pid)
        self.stopping = False
        self.planned_exit = False     # killed by a [[process_faults]] entry: not a failure
        self.exit_seen = False        # its exit has been recorded (event / planned)
        self.frozen = False           # SIGSTOPped by a [[process_faults]] entry
        self.token_seen = False       # this process's liveliness token has appeared
        self.lost_at: float | None = None     # wall time its token went missing (alive)
        self.lost_reported = False
        self.started_wall = time.monotonic()

    def restart(self, extra: list[str] = ()) -> None:
        """Start the same command again (the old process is gone), same log (appended)."""
        self.log.write(f"--- formation launch: restarted (was pid {self.pid}) ---\n".encode())
        self.log.flush()
        self._start([*self.cmd, *extra])
        self.restarted = True

    restarted = False

    @property
    def name(self) -> str:
        return self.role if self.robot is None else f"{self.role}{self.robot}"

    def poll(self):
        return self.proc.poll()

    def tail(self, n: int = LOG_TAIL) -> list[str]:
        try:
            if not self.log.closed:
                self.log.flush()
            lines = self.log_path.read_text(errors="replace").splitlines()
        except (OSError, ValueError):
            return []
        return lines[-n:]

    def info(self) -> dict:
        return {"role": self.role, "robot": self.robot, "pid": self.pid, "pids": list(self.pids),
                "cmd": self.cmd, "log": str(self.log_path)}


def exit_desc(code: int | None) -> str:
    """'SIGKILL' for a death by signal, 'status 1' for an exit."""
    if code is None:
        return "running"
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return f"status {code}"


def stop_children(children: list[Child], waits=STOP_WAITS) -> None:
    """SIGCONT (a SIGSTOPped child ignores the rest until continued), then SIGINT, then
    SIGTERM, then SIGKILL, each with a bounded wait."""
    alive = [c for c in children if c.poll() is None]
    for c in alive:
        try:
            os.kill(c.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
        c.frozen = False
    for sig, wait in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), waits):
        for c in alive:
            c.stopping = True
            try:
                os.kill(c.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait
        for c in alive:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        alive = [c for c in alive if c.poll() is None]
        if not alive:
            break
    for c in children:
        try:
            c.log.close()
        except Exception:
            pass


# --- recording and merging ----------------------------------------------------------------------
def _ffill(a: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Forward-fill NaN along axis 0 (leading NaN -> fill)."""
    a = np.array(a, dtype=float)
    ok = ~np.isnan(a)
    idx = np.where(ok, np.arange(len(a)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = a[idx]
    out[~ok & (np.cumsum(ok) == 0)] = fill
    return out


def _interp(a: np.ndarray, fill: float = 0.0, angle: bool = False) -> np.ndarray:
    """Fill NaN gaps (ticks a robot skipped after an overrun) by linear interpolation
    between the neighbouring recorded ticks (angles unwrapped); leading NaN -> fill,
    trailing NaN -> last value."""
    a = np.array(a, dtype=float)
    ok = ~np.isnan(a)
    if not ok.any():
        return np.full_like(a, fill)
    k = np.arange(len(a))
    v = np.unwrap(a[ok]) if angle else a[ok]
    out = np.interp(k, k[ok], v)
    out[k < k[ok][0]] = fill
    if angle:
        out = (out + np.pi) % (2 * np.pi) - np.pi
    return out


LEAD_FILL_TICKS = 5      # a record starting this few ticks late: start pose, as a skipped tick
TRUTH_FILE = "truth-launcher.npz"        # (formation.run_records reads it)
TRUTH_GAP = 0.25         # s: launcher truth samples (10 Hz) further apart are not interpolated


def save_truth(scn, out: Path, samples) -> Path | None:
    """The plant's truth samples the launcher received (10 Hz) -> ``truth-launcher.npz``
    (t (M,), ids (N,), state (M, N, 5)): what merge falls back on where plant.npz has no
    ticks (a killed plant writes none; a restarted one's record starts at its resume)."""
    ids = [r.id for r in scn.robots]
    rows = {}
    for t, rids, states in samples:
        col = {rid: i for i, rid in enumerate(rids)}
        if set(col) != set(ids):
            continue
        rows[round(float(t), 6)] = np.asarray([states[col[rid]] for rid in ids], dtype=float)
    if not rows:
        return None
    tt = np.array(sorted(rows))
    from agents.runtime import atomic_save_npz
    p = out / TRUTH_FILE
    atomic_save_npz(p, t=tt, ids=np.asarray(ids), state=np.stack([rows[t] for t in tt]))
    return p


def _truth_at(tk: np.ndarray, tt: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(len(tk), N, 5) states at times tk linearly interpolated between truth samples
    (theta on the short way), NaN where the neighbouring samples are > TRUTH_GAP apart."""
    out = np.full((len(tk), S.shape[1], S.shape[2]), np.nan)
    if not len(tt):
        return out
    hi = np.searchsorted(tt, tk)
    exact = (hi < len(tt)) & (tt[np.minimum(hi, len(tt) - 1)] == tk)
    out[exact] = S[hi[exact]]
    mid = ~exact & (hi > 0) & (hi < len(tt))
    lo, h = hi[mid] - 1, hi[mid]
    ok = tt[h] - tt[lo] <= TRUTH_GAP
    lo, h, k = lo[ok], h[ok], np.nonzero(mid)[0][ok]
    f = ((tk[k] - tt[lo]) / (tt[h] - tt[lo]))[:, None, None]
    d = S[h] - S[lo]
    d[:, :, 2] = (d[:, :, 2] + np.pi) % (2 * np.pi) - np.pi
    v = S[lo] + f * d
    v[:, :, 2] = (v[:, :, 2] + np.pi) % (2 * np.pi) - np.pi
    out[k] = v
    return out


def merge(scn, out: Path, gone=(), info: dict | None = None, recs=None) -> dict | None:
    """The plant's and the robots' records (formation.run_records: the streamed MCAP
    segments, or the .npz copies) -> trajectory cols (same schema as simulate), by tick.

    The plant's truth is the backbone.  A robot whose record is missing or that is in
    ``gone`` (its process was not running at the end) does not cut the run short: after
    its record ends (a SIGKILLed robot's stream ends within a flush period of the kill;
    without a record: throughout) its reference and surface columns are NaN and its
    torques are the ones the plant applied (``tau``).  A restarted robot's record is its
    segments in order (the restart's starts where it joined).  Only the records of
    robots that ran to the end bound the last tick, as before.  Ticks the plant's record
    lacks (the plant was down, or its stream lost its last flush period) are filled from
    the launcher's 10 Hz truth (TRUTH_FILE, interpolated); ``info["truth_filled_ticks"]``
    counts them."""
    from . import run_records as rr
    from .report import rows_from_grid
    from .sim import SETTLE
    rate = scn.control["rate_hz"]
    ids = [r.id for r in scn.robots]
    dr = recs if recs is not None else rr.DirRecords(out)
    truth = rr.truth_record(out, ids)
    plant = rr.plant_record(out, ids, dr)
    if plant is not None:
        state = plant["state"]                                      # (K, N, 5)
        ptau = plant["tau"]                                         # (K, N, 2): right, left
        if truth is not None and len(truth["t"]):
            # the launcher's truth may reach further than a killed plant's stream
            k_end = int(math.floor(float(truth["t"][-1]) * rate + 1e-9)) + 1
            if k_end > len(state):
                state = np.concatenate([state, np.full((k_end - len(state), len(ids), 5), np.nan)])
                if ptau is not None:
                    ptau = np.concatenate([ptau, np.full((k_end - len(ptau), len(ids), 2), np.nan)])
    elif truth is not None and len(truth["t"]):
        state = np.full((int(math.floor(float(truth["t"][-1]) * rate + 1e-9)) + 1, len(ids), 5), np.nan)
        ptau = None
    else:
        return None
    if truth is not None:
        miss = np.nonzero(np.isnan(state).any(axis=(1, 2)))[0]
        if len(miss):
            got = _truth_at(miss / rate, np.asarray(truth["t"], float), np.asarray(truth["state"], float))
            ok = ~np.isnan(got).any(axis=(1, 2))
            state[miss[ok]] = got[ok]
            if info is not None:
                info["truth_filled_ticks"] = int(ok.sum())
    K = len(state)
    gone = set(gone)
    recs = {}
    span: dict[int, tuple[int, int]] = {}        # first, last valid tick of each record
    for rid in ids:
        r = rr.robot_record(out, rid, dr, length=K)
        valid = np.nonzero(~np.isnan(r["t"]))[0] if r is not None else []
        if r is None or not len(valid):
            recs[rid] = None
            gone.add(rid)
            continue
        recs[rid] = r
        span[rid] = (int(valid[0]), int(valid[-1]))
    pvalid = np.nonzero(~np.isnan(state[:, 0, 0]))[0]
    if not len(pvalid):
        return None
    last = min(K - 1, int(pvalid[-1]))
    for rid in ids:
        if rid not in gone:
            last = min(last, span[rid][1])
    if last < 1:
        return None
    # the simulator's end rule: every robot done for SETTLE s
    done = np.ones(last + 1, dtype=bool)
    for rid in ids:
        if recs[rid] is None:
            done[:] = False
            break
        done &= np.nan_to_num(recs[rid]["done"][:last + 1]) > 0.5
    need = int(round(SETTLE * rate))
    run = 0
    for k in range(last + 1):
        run = run + 1 if done[k] else 0
        if run > need:
            last = k
            break
    T = last + 1
    t = np.arange(T) / rate
    fields = {}
    # a tick a robot skipped (overrun) has no record: the reference and the surfaces are
    # interpolated between its neighbours, the torque is held (as the axis holds it);
    # outside its record's span: NaN, the torque the plant applied
    for name in ("x_ref", "y_ref", "theta_ref", "tau_right", "tau_left", "s1", "s2"):
        cols = []
        for i, rid in enumerate(ids):
            r = recs[rid]
            if name.startswith("tau"):
                j = 0 if name == "tau_right" else 1
                outside = (ptau[:T, i, j].astype(float) if ptau is not None and len(ptau) >= T
                           else np.full(T, np.nan))
            else:
                outside = np.full(T, np.nan)
            if r is None:
                cols.append(outside)
                continue
            a = np.full(T, np.nan)
            n = min(T, len(r[name]))
            a[:n] = r[name][:n]
            k0, k1 = span[rid]
            fill = {"x_ref": scn.robots[i].start[0], "y_ref": scn.robots[i].start[1],
                    "theta_ref": scn.robots[i].start[2]}.get(name, 0.0)
            lo = 0 if k0 <= LEAD_FILL_TICKS else k0
            hi = min(T, k1 + 1)
            col = outside.copy()
            if hi > lo:
                seg = a[lo:hi]
                if name.startswith("tau"):
                    col[lo:hi] = _ffill(seg, fill)
                else:
                    col[lo:hi] = _interp(seg, fill, angle=name == "theta_ref")
            cols.append(col)
        fields[name] = np.stack(cols, axis=1)
    for j, name in enumerate(("x", "y", "theta", "v", "w")):
        fields[name] = state[:T, :, j]
    return rows_from_grid(t, ids, fields)


def launch_extras(scn, out: Path, recs=None) -> dict:
    """Loop timing, overruns and leader-pose age of every process (metrics.json 'launch')."""
    from . import run_records as rr
    recs = recs if recs is not None else rr.DirRecords(out)
    ext: dict = {"robots": {}}
    ages = []
    for r in scn.robots:
        f = out / f"timing-robot{r.id}.json"
        if not f.exists():
            continue
        tm = json.loads(f.read_text())
        loop = tm.get("loop", {})
        filled = None
        rec = rr.robot_record(out, r.id, recs)
        if rec is not None:
            t_rec = rec["t"]
            valid = np.nonzero(~np.isnan(t_rec))[0]
            if len(valid):
                filled = int(np.isnan(t_rec[:valid[-1] + 1]).sum())
        ext["robots"][str(r.id)] = {
            "skipped_ticks_filled": filled,
            "overruns": loop.get("overruns"), "ticks": loop.get("ticks"),
            "jitter_ms": loop.get("jitter_ms"), "latency_ms": loop.get("latency_ms"),
            "exec_ms": loop.get("exec_ms"), "leader_pose_age_ms": tm.get("leader_pose_age_ms"),
            "counters": tm.get("counters")}
        if rec is not None and r.role == "follower":
            ages.append(np.asarray(rec["leader_ages_ms"], float))
    if ages:
        a = np.concatenate(ages)
        a = a[np.isfinite(a)]
        if len(a):
            ext["leader_pose_age_ms"] = {"p50": float(np.percentile(a, 50)),
                                         "p99": float(np.percentile(a, 99)),
                                         "max": float(a.max()), "n": int(len(a))}
    f = out / "timing-plant.json"
    if f.exists():
        tm = json.loads(f.read_text())
        ext["plant"] = {"sensor_latency_ms": tm.get("sensor_latency_ms"),
                        "counters": tm.get("counters")}
    ext["overruns_total"] = int(sum((v.get("overruns") or 0) for v in ext["robots"].values()))
    return ext


def write_loop_figure(scn, out: Path, recs=None) -> Path | None:
    import matplotlib
    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure

    from . import run_records as rr
    recs = recs if recs is not None else rr.DirRecords(out)
    series = []
    for r in scn.robots:
        d = rr.robot_record(out, r.id, recs)
        if d is not None:
            if "loop_exec" in d and len(d["loop_exec"]):
                series.append((r.id, d["loop_latency"], d["loop_exec"], d["loop_wake"]))
    if not series:
        return None
    speed = 1.0
    tp = out / "timing-plant.json"
    if tp.exists():
        speed = float(json.loads(tp.read_text()).get("clock", {}).get("speed", 1.0))
    fig = Figure(figsize=(9, 7))
    ax1, ax2, ax3 = fig.subplots(3, 1)
    period = 1.0 / scn.control["rate_hz"]
    for rid, lat, ex, wake in series:
        ax1.plot(np.arange(len(lat)), lat / speed * 1e3, lw=0.5, label=f"robot {rid}")
        ax2.plot(np.arange(len(ex)), ex / speed * 1e3, lw=0.5, label=f"robot {rid}")
        jit = np.abs(np.diff(wake) - period) / speed * 1e3
        if len(jit):
            ax3.hist(jit, bins=100, histtype="step", label=f"robot {rid}", log=True)
    ax1.set_ylabel("wake latency (ms)")
    ax2.set_ylabel("exec time (ms)")
    ax2.axhline(period / speed * 1e3, color="r", lw=0.8, ls="--", label="period")
    ax2.set_xlabel("tick")
    ax3.set_xlabel("period jitter |dt - T| (ms)")
    ax3.set_ylabel("ticks")
    for ax in (ax1, ax2, ax3):
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{scn.name}: robot control-loop timing (wall clock, speed {speed:g}x)")
    fig.tight_layout()
    p = out / "loop_timing.png"
    fig.savefig(p, dpi=100)
    return p


IN_SLOT = 0.1            # m: a follower is back in its slot below this formation error


def fault_report(scn, cols: dict | None, faults: list[dict]) -> list[dict]:
    """metrics.json 'faults': the launcher's entries plus, per follower, back_in_slot_after:
    the first time from the end of the fault (its SIGCONT / restart; for a kill the
    kill) at which the follower's formation error (to its slot from the leader's TRUE
    pose) is < IN_SLOT, minus that time (None if never)."""
    out = [dict(f) for f in faults]
    if cols is None:
        return out
    from .metrics import formation_errors
    from .report import grid_from_rows
    grid = grid_from_rows(cols, [r.id for r in scn.robots])
    ferr = formation_errors(scn, grid)
    t = grid.t
    for f in out:
        ref = f.get("applied_at") if f.get("kind") == "kill" else f.get("ended_at")
        back = {}
        for rid, e in ferr.items():
            if ref is None:
                back[str(rid)] = None
                continue
            hit = np.nonzero((t >= ref - 1e-9) & (e < IN_SLOT))[0]
            back[str(rid)] = float(t[hit[0]] - ref) if len(hit) else None
        f["back_in_slot_after"] = back
    return out


def finish(scn, out: Path, wall: float, figures: bool = True, run: dict | None = None) -> dict | None:
    """Merge the records, write trajectory.csv, metrics.json (+ launch extras), figures.

    ``run`` (from the launcher): ``gone`` (robot ids not running at the end), ``faults``
    (the applied [[process_faults]]), ``events`` (liveliness, exits, faults), ``complete``
    and ``incomplete_reason``; metrics.json gets ``faults``, ``launch.events``,
    ``complete`` and ``incomplete_reason``."""
    from . import run_records as rr
    from .metrics import compute_metrics
    from .report import write_metrics_json, write_trajectory_csv
    run = run or {}
    info: dict = {}
    recs = rr.DirRecords(out)
    cols = merge(scn, out, gone=run.get("gone", ()), info=info, recs=recs)
    extras = launch_extras(scn, out, recs)
    if "truth_filled_ticks" in info:
        extras["truth_filled_ticks"] = info["truth_filled_ticks"]
    extras["events"] = list(run.get("events", []))
    if run.get("exits") is not None:
        extras["exits"] = list(run["exits"])
    complete = bool(run.get("complete", True))
    reason = run.get("incomplete_reason")
    faults = fault_report(scn, cols, run.get("faults", []))
    if recs.by_file:
        try:
            rr.write_run_mcap(out, scn, recs, events=extras["events"], faults=faults)
        except Exception as e:            # run.mcap must not lose the metrics
            print(f"formation launch: run.mcap failed: {e}", file=sys.stderr)
    if cols is None:
        if complete:
            complete, reason = False, ("no plant record" if not rr.has_plant(out)
                                       else "records could not be merged")
        write_metrics_json(out / "metrics.json", {
            "scenario": scn.name, "complete": False, "incomplete_reason": reason,
            "faults": faults, "launch": extras})
        return None
    write_trajectory_csv(out / "trajectory.csv", cols)
    metrics = compute_metrics(scn, cols, wall)
    metrics["launch"] = extras
    metrics["faults"] = faults
    metrics["complete"] = complete
    metrics["incomplete_reason"] = None if complete else reason
    write_metrics_json(out / "metrics.json", metrics)
    if figures:
        try:
            from .figures import write_figures
            write_figures(scn, cols, out, metrics=metrics)
        except Exception as e:            # figures must not lose the run's data
            print(f"formation launch: figures failed: {e}", file=sys.stderr)
        try:
            write_loop_figure(scn, out, recs)
        except Exception as e:
            print(f"formation launch: loop figure failed: {e}", file=sys.stderr)
    return metrics


# --- CAN logging ------------------------------------------------------------------------------
class CanLog:
    """Passive listener on each robot's channel writing candump .log files."""

    def __init__(self, scn, interface: str, out: Path, prefix: str = ""):
        import can

        from agents.runtime import open_can
        self.items = []
        for r in scn.robots:
            bus = open_can(interface, r.id, prefix)
            logger = can.Logger(str(out / f"can-robot{r.id}.log"))
            self.items.append((bus, logger, can.Notifier(bus, [logger], timeout=0.1)))

    def stop(self) -> None:
        for bus, logger, notifier in self.items:
            try:
                notifier.stop()
                logger.stop()
            finally:
                bus.shutdown()


# --- progress -------------------------------------------------------------------------------
class Progress:
    def __init__(self, scn, stream=sys.stderr):
        self.scn = scn
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0
        self.every = 0.2 if self.tty else 5.0
        self.t = 0.0
        self.t0: float | None = None      # the plant's start time on the clock (from truth)
        self.T = 1.0 / scn.control["rate_hz"]
        self.modes: dict[int, str] = {r.id: "starting" for r in scn.robots}
        self.truth: list[tuple[float, tuple[int, ...], tuple]] = []    # (t, ids, states) at 10 Hz
        self.lock = threading.Lock()
        from agents.faults import Rejects
        self.rejects = Rejects("formation launch", stream)   # bad status/truth samples

    def line(self, wall: float) -> str:
        d = self.scn.duration
        frac = min(1.0, self.t / d) if d else 0.0
        n = 24
        bar = "#" * int(frac * n) + "-" * (n - int(frac * n))
        robots = " ".join(f"{rid}:{m}" for rid, m in sorted(self.modes.items()))
        return f"[{bar}] t={self.t:6.1f}/{d:.0f} s wall {wall:6.1f} s  {robots}"

    def show(self, wall: float, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < self.every:
            return
        self.last = now
        with self.lock:
            text = self.line(wall)
        if self.tty:
            cols = shutil.get_terminal_size().columns    # (80, 24) when not a terminal
            self.stream.write("\r" + text[:160].ljust(160)[:max(20, cols - 1)])
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# --- the launcher -------------------------------------------------------------------------------
def _wants_router(scn, flag: bool) -> bool:
    z = scn.extra.get("zenoh") if isinstance(scn.extra, dict) else None
    return bool(flag or (isinstance(z, dict) and z.get("router")))


ON_EXIT = ("continue", "stop")
LOST_CONFIRM = 0.1               # wall s a token must stay missing (process alive) to count:
                                 # a dying process's token may go a moment before poll() sees it
CLOCK_END_GRACE = 0.5            # scenario s past the duration on the clock when no truth comes
RESPAWN_MAX = 3                  # --respawn: restarts per child at most (a crash loop ends)
RESPAWN_DELAY = 1.0              # wall s between a child's death and its respawn


def _r(t: float | None) -> float | None:
    return None if t is None else round(float(t), 3)


class Supervisor:
    """The run's bookkeeping: the scenario's [[process_faults]] on the scenario clock,
    child exits (planned or not), liveliness lost/back, and the events of it all."""

    def __init__(self, scn, children: list[Child], speed: float, quiet: bool,
                 restart_args=None, on_restart=None, stream=sys.stderr,
                 respawn: int = 0, respawn_delay: float = RESPAWN_DELAY):
        from .scenario import process_fault_robot
        self.scn, self.children, self.speed, self.quiet = scn, children, speed, quiet
        self.respawn, self.respawn_delay = respawn, respawn_delay
        self.respawns: list[tuple[float, Child]] = []         # (wall time due, child)
        self.respawned: dict[str, int] = {}                   # name -> times respawned
        self.stream = stream
        self.restart_args = restart_args or (lambda c: [])
        self.on_restart = on_restart or (lambda c: None)
        self.pending: list[tuple[dict, Child]] = []
        for f in sorted(scn.extra.get("process_faults", ()), key=lambda f: f["at"]):
            rid = process_fault_robot(f["target"])
            c = next(c for c in children if (c.role == "plant" if rid is None
                                             else c.role == "robot" and c.robot == rid))
            self.pending.append((f, c))
        self.active: list[tuple[float, dict, Child]] = []     # (scenario end, entry, child)
        self.faults: list[dict] = []
        self.events: list[dict] = []
        self.exits: list[dict] = []                           # unplanned
        self.dead_unplanned: list[Child] = []

    def say(self, text: str) -> None:
        if not self.quiet:
            print(f"formation launch: {text}", file=self.stream, flush=True)

    def event(self, t: float | None, what: str, c: Child, **extra) -> None:
        self.events.append({"t": _r(t), "what": what, "process": c.name, "pid": c.pid, **extra})

    def next_due(self) -> float | None:
        due = [f["at"] for f, _ in self.pending] + [end for end, _, _ in self.active]
        return min(due) if due else None

    # --- faults --------------------------------------------------------------------------
    def run_due(self, t: float, now_t) -> None:
        """Apply every fault due at scenario time t (ends of running faults first)."""
        for item in sorted([a for a in self.active if a[0] <= t], key=lambda a: a[0]):
            self.active.remove(item)
            self._end(item[1], item[2], now_t())
        while self.pending and self.pending[0][0]["at"] <= t:
            f, c = self.pending.pop(0)
            self._apply(f, c, now_t)

    def _apply(self, f: dict, c: Child, now_t) -> None:
        entry = {"kind": f["kind"], "target": f["target"], "at": f["at"],
                 "duration": f["duration"], "applied_at": None, "ended_at": None, "pid": c.pid}
        self.faults.append(entry)
        if c.poll() is not None:
            entry["skipped"] = f"{c.name} not running ({exit_desc(c.poll())})"
            self.event(now_t(), f"fault {f['kind']} skipped: not running", c)
            self.say(f"{c.name}: fault {f['kind']} at t={f['at']:g} s skipped: not running")
            return
        sig = signal.SIGSTOP if f["kind"] == "stop" else signal.SIGKILL
        if sig == signal.SIGKILL:
            c.planned_exit = True
        try:
            os.kill(c.pid, sig)
        except ProcessLookupError:
            pass
        t = now_t()
        entry["applied_at"] = _r(t)
        if f["kind"] == "stop":
            c.frozen = True
            self.active.append((t + f["duration"], entry, c))
        elif f["kind"] == "restart":
            self.active.append((t + f["duration"], entry, c))
        self.event(t, f"fault {f['kind']} applied ({sig.name})", c)
        self.say(f"{c.name} (pid {c.pid}): fault {f['kind']} ({sig.name}) at t={t:.3f} s"
                 + (f" for {f['duration']:g} s" if f["duration"] else ""))

    def _end(self, entry: dict, c: Child, t: float | None, run_over: bool = False) -> None:
        if entry["kind"] == "stop":
            try:
                os.kill(c.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            c.frozen = False
            entry["ended_at"] = _r(t)
            self.event(t, "fault stop ended (SIGCONT)" + (": the run is over" if run_over else ""), c)
            self.say(f"{c.name} (pid {c.pid}): SIGCONT at t={t:.3f} s")
        elif run_over:
            entry["not_restarted"] = "the run ended first"
        else:                                          # restart: the same command again
            self._restart(c, t, "restarted")
            entry["ended_at"] = _r(t)
            entry["new_pid"] = c.pid

    def _restart(self, c: Child, t: float | None, what: str) -> None:
        """The same command line again (a robot joins from where it stands, the plant
        resumes from its checkpoint: restart_args) -- the restart fault's and --respawn's
        one way of starting a child again."""
        try:
            c.proc.wait(timeout=5.0)                   # dead already: reaped at once
        except subprocess.TimeoutExpired:
            pass
        old = c.pid
        c.exit_seen = True
        c.restart(self.restart_args(c))
        self.event(t, f"{what} (was pid {old})", c)
        self.say(f"{c.name}: {what} at t={t if t is not None else math.nan:.3f} s, pid {c.pid} "
                 f"(was {old})")
        self.on_restart(c)

    # --- --respawn -------------------------------------------------------------------------
    def respawn_pending(self, role: str | None = None) -> bool:
        return any(role is None or c.role == role for _, c in self.respawns)

    def run_respawns(self, t: float | None) -> None:
        """Start again every child whose respawn delay is over."""
        now = time.monotonic()
        for item in [r for r in self.respawns if r[0] <= now]:
            self.respawns.remove(item)
            c = item[1]
            self.respawned[c.name] = self.respawned.get(c.name, 0) + 1
            self._restart(c, t, f"respawned ({self.respawned[c.name]} of {self.respawn})")
            for e in reversed(self.exits):
                if e["process"] == c.name:
                    e["respawned"] = True
                    break

    def finalize(self, t: float | None) -> None:
        """The run is over: continue what is stopped, note what never came."""
        for end, entry, c in sorted(self.active, key=lambda a: a[0]):
            self._end(entry, c, t, run_over=True)
        self.active = []
        for f, c in self.pending:
            self.faults.append({"kind": f["kind"], "target": f["target"], "at": f["at"],
                                "duration": f["duration"], "applied_at": None, "ended_at": None,
                                "pid": None, "skipped": "the run ended first"})
        self.pending = []

    # --- exits and liveliness ------------------------------------------------------------
    def check_exits(self, t: float | None, progress) -> list[Child]:
        """Record children that exited since the last call; returns the unplanned ones."""
        new = []
        for c in self.children:
            code = c.poll()
            if code is None or c.exit_seen:
                continue
            c.exit_seen = True
            if c.robot is not None:
                with progress.lock:
                    progress.modes[c.robot] = "dead"
            if c.planned_exit:
                self.event(t, f"exited ({exit_desc(code)}, planned)", c)
                continue
            new.append(c)
            self.dead_unplanned.append(c)
            self.exits.append({"process": c.name, "pid": c.pid, "status": code if code >= 0 else None,
                               "signal": exit_desc(code) if code < 0 else None, "t": _r(t)})
            self.event(t, f"exited unplanned ({exit_desc(code)})", c)
            self.say(f"{c.name} (pid {c.pid}) exited: {exit_desc(code)}"
                     + (f" at t={t:.2f} s" if t is not None else ""))
            if c.role in ("robot", "plant") and t is not None and not c.stopping:
                if self.respawned.get(c.name, 0) < self.respawn:
                    self.respawns.append((time.monotonic() + self.respawn_delay, c))
                    self.say(f"{c.name}: respawn in {self.respawn_delay:g} s")
                elif self.respawn:
                    self.event(t, f"not respawned: {self.respawn} respawns used", c)
                    self.say(f"{c.name}: not respawned ({self.respawn} respawns used)")
        return new

    def check_liveliness(self, watcher, keyof, t: float | None) -> list[Child]:
        """Log a lost token of a live process once, and once more when it is back.
        Returns the live, not-frozen children whose token has been missing for more than
        LIVELINESS_GRACE (the strict policy, --on-exit stop, ends the run on them)."""
        now = time.monotonic()
        long_lost = []
        for c in self.children:
            key = keyof(c)
            if key is None or c.poll() is not None:
                c.lost_at = None
                c.lost_reported = False
                continue
            if watcher.is_alive(key):
                if not c.token_seen:
                    c.token_seen = True
                    if c.restarted:
                        dt = now - c.started_wall
                        self.event(t, f"ready {dt:.1f} s after its restart", c)
                        self.say(f"{c.name}: ready {dt:.1f} s after its restart")
                if c.lost_at is not None and c.lost_reported:
                    dt = now - c.lost_at
                    self.event(t, f"liveliness back after {dt:.1f} s", c, after=round(dt, 3))
                    self.say(f"{c.name}: liveliness back after {dt:.1f} s")
                c.lost_at = None
                c.lost_reported = False
                continue
            if not c.token_seen:
                continue                        # (re)starting: not ready yet
            if c.lost_at is None:
                c.lost_at = now
                c.lost_t = t
            elif not c.lost_reported and now - c.lost_at >= LOST_CONFIRM:
                c.lost_reported = True
                self.event(c.lost_t, "liveliness lost (process alive)", c)
                self.say(f"{c.name}: liveliness lost (process alive)")
            if c.lost_at is not None and now - c.lost_at > LIVELINESS_GRACE and not c.frozen:
                long_lost.append(c)
        return long_lost


def launch(scenario: str, out: Path, speed: float = 1.0, router: bool = False,
           can_interface: str = "auto", figures: bool = True, quiet: bool = False,
           extra_robot_args: list[str] | None = None, realtime: bool = True,
           on_exit: str = "continue", respawn: int = 0,
           respawn_delay: float = RESPAWN_DELAY, secure: bool = False, live=None) -> int:
    from agents.runtime import can_channel, team_name
    from protocol import keys
    from protocol.zenoh_config import AliveWatcher, free_tcp_port, open_session, peer_config
    from .sim import SETTLE

    if on_exit not in ON_EXIT:
        raise ValueError(f"on_exit must be one of {ON_EXIT}, got {on_exit!r}")
    if respawn and on_exit == "stop":
        raise ValueError("respawn and on_exit='stop' exclude each other")
    if secure:                              # issue 13: before any work (one line, exit 2)
        from . import secure as _secure
        from .cli import UsageError
        try:
            _secure.check_available()
        except _secure.SecureProfileError as e:
            raise UsageError(str(e)) from None
    scn = load(scenario)
    ids = [r.id for r in scn.robots]
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("plant.npz", "trajectory.csv", "metrics.json", "plant-checkpoint.json", TRUTH_FILE,
                  "run.mcap", *(f"robot{r.id}.npz" for r in scn.robots)):
        try:
            (out / stale).unlink()
        except FileNotFoundError:
            pass
    for stale in [*out.glob("plant*.mcap"), *out.glob("robot*.mcap")]:
        stale.unlink()              # an earlier run's segments would join this run's
    epoch = time.monotonic()
    team = team_name(scn, None)[:48] + f"-{os.getpid()}"
    py = sys.executable
    interrupted = threading.Event()

    def on_sigint(signum, frame):
        interrupted.set()
    old_int = signal.signal(signal.SIGINT, on_sigint)
    old_term = signal.signal(signal.SIGTERM, on_sigint)

    children: list[Child] = []
    session = watcher = canlog = None
    failed: list[Child] = []
    reasons: list[str] = []
    sup: Supervisor | None = None
    pki = None                                  # --secure: this run's credentials
    gone: set[int] = set()
    t_start = time.monotonic()
    progress = Progress(scn)
    rc = 0
    can_prefix = f"f{os.getpid()}-"             # this run's own fallback CAN channels
    common = ["--speed", repr(float(speed)), "--epoch", repr(epoch), "--team", team,
              "--out", str(out), "--can-interface", can_interface, "--can-prefix", can_prefix]

    def write_processes():
        (out / "processes.json").write_text(json.dumps(
            {"scenario": scn.name, "team": team, "epoch": epoch, "speed": speed,
             "zenoh": {"endpoint": endpoint, "secure": bool(secure),
                       "credentials": str(pki.dir) if pki is not None else None},
             "can": {str(rid): "/".join(can_channel(can_interface, rid, can_prefix)) for rid in ids},
             "launcher_pid": os.getpid(), "processes": [c.info() for c in children]},
            indent=2) + "\n")

    def scn_t() -> float | None:
        """Scenario time now on the shared clock (None until the plant's t0 is known)."""
        with progress.lock:
            t0 = progress.t0
        return None if t0 is None else (time.monotonic() - epoch) * speed - t0

    def keyof(c: Child) -> str | None:
        if c.role == "plant":
            return keys.alive_plant_key(team)
        if c.role == "robot":
            return keys.alive_robot_key(team, c.robot)
        return None

    endpoint = None
    try:
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        if secure:                  # issue 13: mTLS router with the run's ACL, all clients
            endpoint = f"tls/127.0.0.1:{port}"
            pki = _secure.make_run_pki(_secure.identities(ids))
            router_cfg = _secure.write_router_config(pki, endpoint, team, ids)
            children.append(Child("router", None, [py, "-m", "protocol.zenoh_config", "router",
                                                   "--config", str(router_cfg)],
                                  out / "logs" / "router.log"))
            write_processes()
            try:
                session = _open_when_up(children[0], endpoint, open_session,
                                        lambda connect: _secure.client_config(
                                            pki, _secure.LAUNCHER_CN, connect[0]))
            except Exception as e:
                raise UsageError(f"--secure: the TLS router on {endpoint} did not start or "
                                 f"refused the launcher: {_secure.first_line(e)}"
                                 f"{_secure.log_hint(children[0].log_path)}") from None
        elif _wants_router(scn, router):
            children.append(Child("router", None, [py, "-m", "protocol.zenoh_config", "router",
                                                   "--listen", endpoint], out / "logs" / "router.log"))
            write_processes()
            session = _open_when_up(children[0], endpoint, open_session, peer_config)
        else:
            session = open_session(peer_config(listen=[endpoint]))
        watcher = AliveWatcher(session, keys.all_alive_key(team))
        status_sub = session.declare_subscriber(keys.all_status_key(team),      # noqa: F841
                                                lambda s: _on_status(s, progress, live))
        truth_sub = session.declare_subscriber(keys.truth_key(team),            # noqa: F841
                                               lambda s: _on_truth(s, progress, live))
        canlog = CanLog(scn, can_interface, out, can_prefix)
        if live is not None:                    # --foxglove: torques for the live view
            for _, _, notifier in canlog.items:
                notifier.add_listener(live.on_can)
        zc = ["--connect", endpoint]
        rt_plant = ["--rt-priority", str(RT_PLANT)] if realtime else []
        rt_robot = ["--rt-priority", str(RT_ROBOT)] if realtime else []

        def cred(cn: str) -> list[str]:     # --secure: client of the router, own certificate
            return pki.args(cn) if pki is not None else []
        from protocol.zenoh_config import PLANT_CN, robot_cn
        children.append(Child("plant", None, [py, "-m", "plant.process", scenario, *common, *zc,
                                              *cred(PLANT_CN), *rt_plant],
                              out / "logs" / "plant.log"))
        for r in scn.robots:
            children.append(Child("robot", r.id, [py, "-m", "agents.robot", scenario, "--id", str(r.id),
                                                  *common, *zc, *cred(robot_cn(r.id)), *rt_robot,
                                                  *(extra_robot_args or [])],
                                  out / "logs" / f"robot{r.id}.log"))
        write_processes()
        # a restarted plant goes on from its checkpoint (plant/checkpoint.py); a restarted
        # robot joins the running grid by itself
        sup = Supervisor(scn, children, speed, quiet,
                         restart_args=lambda c: ["--resume"] if c.role == "plant" else [],
                         on_restart=lambda c: write_processes(),
                         respawn=respawn, respawn_delay=respawn_delay)
        if not quiet:
            print(f"formation launch: {scn.name}: plant + {len(scn.robots)} robots, speed {speed:g}x "
                  f"-> {out}", file=sys.stderr)
            if secure:
                print(f"formation launch: zenoh: secured (--secure): mTLS router on {endpoint}, "
                      "per-run CA, one certificate per process; ACL: each robot puts only its "
                      "own keys, the plant only the world's", file=sys.stderr)
            else:
                print("formation launch: zenoh: no authentication (any process on the endpoint "
                      "may read and put poses; docs/zenoh-security.md); use --secure",
                      file=sys.stderr)
            _capacity_warning(scn, speed)

        # --- readiness (liveliness tokens) ---
        want = [keys.alive_plant_key(team)] + [keys.alive_robot_key(team, r.id) for r in scn.robots]
        ready_limit = READY_TIMEOUT * max(1.0, 1.0 / speed)  # arming runs on the clock (issue 17)
        deadline = time.monotonic() + ready_limit
        while not watcher.wait_all(want, timeout=0.1):
            dead = [c for c in children if c.poll() is not None]
            if dead or interrupted.is_set() or time.monotonic() > deadline:
                failed = dead
                sup.check_exits(None, progress)
                if dead:
                    reasons.append("not ready: " + ", ".join(f"{c.name} exited ({exit_desc(c.poll())})"
                                                             for c in dead))
                if not dead and not interrupted.is_set():
                    missing = sorted(set(want) - set(watcher.alive))
                    print(f"formation launch: not ready after {ready_limit:.0f} s: {missing}",
                          file=sys.stderr)
                    reasons.append(f"not ready after {ready_limit:.0f} s")
                    rc = 1
                break
        ready_wall = time.monotonic() - t_start
        if not quiet and not failed and rc == 0 and not interrupted.is_set():
            print(f"formation launch: all {len(want)} processes ready after {ready_wall:.1f} s",
                  file=sys.stderr)

        # --- run ---
        done_since: float | None = None
        while rc == 0 and not failed and not interrupted.is_set():
            wait = 0.05
            due, now_t = sup.next_due(), scn_t()
            if due is not None and now_t is not None:
                wait = min(wait, max(0.0, (due - now_t) / speed))
            if wait > 0 and interrupted.wait(wait):
                break
            now_t = scn_t()
            if now_t is not None:
                sup.run_due(now_t, scn_t)
            now_t = scn_t()
            new_dead = sup.check_exits(now_t, progress)
            sup.run_respawns(now_t)
            if new_dead and (on_exit == "stop" or now_t is None
                             or any(c.role == "router" for c in new_dead)):
                failed = new_dead
                if on_exit != "stop":
                    why = ("the Zenoh router is gone" if any(c.role == "router" for c in new_dead)
                           else "a process died before the start (the plant waits for every robot)")
                    print(f"formation launch: {why}: stopping", file=sys.stderr)
                break
            if now_t is None and time.monotonic() - t_start - ready_wall > ready_limit:
                print(f"formation launch: no truth from the plant {ready_limit:.0f} s after "
                      "readiness: stopping", file=sys.stderr)
                reasons.append("the run never started")
                rc = 1
                break
            if not any(c.poll() is None for c in children if c.role == "robot") and \
                    not any(c.role == "robot" for _, _, c in sup.active) and \
                    not sup.respawn_pending("robot"):
                print("formation launch: no robot process left: stopping", file=sys.stderr)
                break
            long_lost = sup.check_liveliness(watcher, keyof, scn_t())
            if long_lost and on_exit == "stop":
                names = sorted(c.name for c in long_lost)
                print(f"formation launch: liveliness lost: {names}", file=sys.stderr)
                reasons.append("liveliness lost: " + ", ".join(names))
                rc = 1
                break
            with progress.lock:
                t = progress.t
                all_done = all(m == "done" for m in progress.modes.values())
            if not quiet:
                progress.show(time.monotonic() - t_start)
            if t >= scn.duration:
                break
            now_t = scn_t()
            if now_t is not None and now_t >= scn.duration + CLOCK_END_GRACE:
                break                               # no truth (the plant is down): the clock
            if all_done:
                done_since = t if done_since is None else done_since
                if t - done_since >= SETTLE + 1.0:
                    break
            else:
                done_since = None
        if not quiet:
            progress.show(time.monotonic() - t_start, force=True)
            progress.end()
    finally:
        gone = {c.robot for c in children if c.role == "robot" and c.poll() is not None}
        if sup is not None:
            try:
                sup.finalize(scn_t())                # SIGCONT what a fault stopped
            except Exception as e:
                print(f"formation launch: ending the faults: {e}", file=sys.stderr)
        robots = [c for c in children if c.role == "robot"]
        stop_children(robots)
        stop_children([c for c in children if c.role == "plant"])
        if canlog is not None:
            canlog.stop()
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        stop_children([c for c in children if c.role == "router"])
        if live is not None:
            live.stop()                         # --foxglove: the run is over
        if pki is not None:
            pki.remove()                        # the run's keys go with the run
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)
        if children:
            try:
                write_processes()
            except OSError:
                pass

    wall = time.monotonic() - t_start
    try:
        with progress.lock:
            samples = list(progress.truth)
        save_truth(scn, out, samples)
    except Exception as e:
        print(f"formation launch: could not save the truth samples: {e}", file=sys.stderr)
    unplanned = list(sup.dead_unplanned) if sup is not None else []
    bad = list(dict.fromkeys([*failed, *unplanned]))
    for e in (sup.exits if sup is not None else []):
        reasons.append(f"child died: {e['process']} ({e['signal'] or 'status ' + str(e['status'])})"
                       + (", respawned" if e.get("respawned") else ""))
    for c in children:
        code = c.poll()
        if c not in bad and code not in (0, None) and not c.planned_exit \
                and not (c.stopping and code in (-2, -15, 130)):
            bad.append(c)
            reasons.append(f"child failed: {c.name} ({exit_desc(code)})")
    for c in bad:
        print(f"formation launch: {c.name} (pid {c.pid}) exited with status {c.poll()}; last lines "
              f"of {c.log_path}:", file=sys.stderr)
        for line in c.tail():
            print(f"  | {line}", file=sys.stderr)
    if interrupted.is_set():
        reasons.insert(0, "interrupted")
    run_info = {"gone": gone, "faults": sup.faults if sup else [], "events": sup.events if sup else [],
                "exits": sup.exits if sup else [], "complete": not reasons,
                "incomplete_reason": "; ".join(dict.fromkeys(reasons)) or None}
    try:
        metrics = finish(scn, out, wall, figures=figures and not interrupted.is_set(), run=run_info)
    except Exception as e:
        print(f"formation launch: could not merge the records: {e}", file=sys.stderr)
        metrics = None
    if metrics is not None and not quiet:
        from .report import summary_table
        print(summary_table(metrics))
        ext = metrics.get("launch", {})
        pa = ext.get("leader_pose_age_ms")
        lines = [f"overruns: {ext.get('overruns_total')}"]
        for rid, v in ext.get("robots", {}).items():
            j = v.get("jitter_ms") or {}
            lines.append(f"robot {rid}: jitter p50 {j.get('p50', 0):.3f} ms p99 {j.get('p99', 0):.3f} ms "
                         f"max {j.get('max', 0):.3f} ms, exec p99 {(v.get('exec_ms') or {}).get('p99', 0):.3f} ms, "
                         f"overruns {v.get('overruns')}")
        if pa:
            lines.append(f"leader-pose age seen by followers: p50 {pa['p50']:.3f} ms, "
                         f"p99 {pa['p99']:.3f} ms (wall, publish to use)")
        rej = progress.rejects.snapshot()
        if rej:
            lines.append("rejected samples: " + ", ".join(f"{k} {v}" for k, v in sorted(rej.items())))
        for f in metrics.get("faults", []):
            back = ", ".join(f"{k}: {'never' if v is None else f'{v:.2f} s'}"
                             for k, v in (f.get("back_in_slot_after") or {}).items())
            lines.append(f"fault {f['kind']} {f['target']} at {f['at']:g} s: applied "
                         f"{f['applied_at']}, ended {f['ended_at']}; back in slot after: {back or '-'}")
        print("\n".join(lines))
    if interrupted.is_set():
        print("formation launch: interrupted", file=sys.stderr)
        return 130
    if bad or rc:
        why = "; ".join(dict.fromkeys(reasons)) or "a process failed"
        print(f"formation launch: exit 1: {why}", file=sys.stderr)
        return 1
    if metrics is not None:
        coll = int(metrics.get("collisions") or 0)
        env = int(metrics.get("envelope_violations", 0) or 0)
        if coll > 0 or env > 0:
            print(f"formation launch: exit 3: {coll} collision(s), {env} envelope violation(s)",
                  file=sys.stderr)
            return 3
    return 0


def _capacity_warning(scn, speed: float) -> None:
    """One line when the team is beyond what this machine sustains (formation.capacity):
    its robots would overrun and stop with 'overload' instead of holding the formation."""
    from .capacity import HEADROOM, estimate
    try:
        est = estimate(scn, speed)
    except Exception:                     # an estimate must never stop a launch
        return
    if not est["fits"]:
        print(f"formation launch: warning: {est['robots']} robots at {speed:g}x need about "
              f"{est['need_cores']:.1f} CPUs by this machine's measured cost, it has "
              f"{est['cores']} (plan: {HEADROOM:.0%}); expect overruns, and robots that cannot "
              "hold their rate stop with 'overload'", file=sys.stderr)


def _open_when_up(router: Child, endpoint: str, open_session, peer_config):
    """Wait for the router's READY line in its log (an event, bounded), then connect."""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        if router.poll() is not None:
            raise RuntimeError(f"zenoh router exited with status {router.poll()}")
        try:
            if "READY" in router.log_path.read_text(errors="replace"):
                return open_session(peer_config(connect=[endpoint]))
        except OSError:
            pass
        time.sleep(0.02)
    raise RuntimeError("zenoh router not ready after 20 s")


def _on_status(sample, progress: Progress, live=None) -> None:
    from protocol.errors import ProtocolError
    from protocol.messages import Status
    try:
        st = Status.decode(sample.payload)
    except ProtocolError as e:
        progress.rejects.reject("status", e.kind, str(e))
        return
    with progress.lock:
        progress.modes[st.robot_id] = st.mode
    if live is not None:
        live.on_status(st)


def _on_truth(sample, progress: Progress, live=None) -> None:
    from protocol.errors import ProtocolError
    from protocol.messages import Truth
    try:
        tr = Truth.decode(sample.payload)
    except ProtocolError as e:
        progress.rejects.reject("truth", e.kind, str(e))
        return
    with progress.lock:
        progress.t = max(progress.t, tr.t)
        progress.truth.append((tr.t, tr.robot_ids, tr.states))
        if tr.t > 0:      # stamp = clock now, t = now - t0 (within a physics step); the
            # samples before the start (the plant publishes from the moment it picks t0)
            # carry t = 0 and say nothing about t0
            progress.t0 = round((tr.stamp - tr.t) / progress.T) * progress.T
    if live is not None:
        live.on_truth(tr)


# --- CLI ------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", help="output directory (default results/<name>-launch)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="clock speed: 1 = real time (default), X > 1 faster if the machine keeps up")
    p.add_argument("--router", action="store_true", help="run a Zenoh router process as the hub")
    p.add_argument("--secure", action="store_true",
                   help="mTLS + ACL profile (issue 13): per-run CA and one certificate per process "
                   "(temp dir, 0600, removed at the end), router on tls/127.0.0.1 requiring client "
                   "certificates; each robot may put only its own keys (implies --router)")
    p.add_argument("--can-interface", default="auto",
                   help="auto (socketcan vcan<N> if present, else loopback UDP) | socketcan | formation_udp")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not ask for SCHED_FIFO for the plant and robot processes")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress line, no summary")
    p.add_argument("--on-exit", choices=ON_EXIT, default="continue",
                   help="an unplanned child exit: continue (default: the others go on, the robots "
                   "make their safe stop; exit 1 at the end) | stop (stop everything at once, as "
                   "does a token missing for LIVELINESS_GRACE s)")
    p.add_argument("--respawn", nargs="?", type=int, const=RESPAWN_MAX, default=0, metavar="N",
                   help="start a robot or the plant again after it died unplanned, at most N "
                   f"times per process (default N {RESPAWN_MAX}); the death still counts "
                   "(complete: false, exit 1)")
    p.add_argument("--respawn-delay", type=float, default=RESPAWN_DELAY, metavar="S",
                   help=f"wall seconds between a death and its respawn (default {RESPAWN_DELAY:g})")
    from .live import add_argument as _add_live
    _add_live(p)                                # --foxglove [PORT] (issue 16)


def run(args) -> int:
    from .cli import UsageError, check_size, output_dir
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UsageError(f"--speed must be a number > 0, got {args.speed}")
    if args.respawn < 0 or not (0.0 <= args.respawn_delay <= 60.0):
        raise UsageError(f"--respawn N needs N >= 0 and --respawn-delay S 0..60, got "
                         f"{args.respawn}, {args.respawn_delay:g}")
    if args.respawn and args.on_exit == "stop":
        raise UsageError("--respawn and --on-exit stop exclude each other")
    scn = load(args.scenario)
    check_size(scn, args.speed)
    out = output_dir(args.out, Path("results") / f"{scn.name}-launch")
    live = None
    if getattr(args, "foxglove", None) is not None:   # before any process (bad port: exit 2)
        from .live import start_launch_view
        live = start_launch_view(scn, args.foxglove)
    return launch(args.scenario, out, speed=args.speed, router=args.router,
                  can_interface=args.can_interface, figures=not args.no_figures, quiet=args.quiet,
                  realtime=not args.no_realtime, on_exit=args.on_exit, respawn=args.respawn,
                  respawn_delay=args.respawn_delay, secure=getattr(args, "secure", False),
                  live=live)


def register_cli(sub) -> None:
    p = sub.add_parser("launch", help="run the plant and every robot as separate processes")
    add_arguments(p)
    p.set_defaults(func=run)
