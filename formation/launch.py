"""`formation launch SCENARIO [--out DIR] [--speed X]`: the whole stack as OS processes.

Starts the plant and one process per robot (and a Zenoh router when asked: ``--router``
or ``[zenoh] router = true`` in the scenario), all on one shared clock (``--epoch`` =
the launcher's time.monotonic(), ``--speed``).  Zenoh: every process is a peer on
127.0.0.1 that connects to the launcher's listening endpoint (or to the router);
multicast scouting is off everywhere (protocol.zenoh_config).

Readiness through liveliness only: the launcher waits until the plant's and every
robot's token are alive (a robot declares its token once its axes are armed), the plant
then picks the start time.  Progress (simulated time, per-robot mode) goes to stderr:
one updating line on a tty, a line every few seconds otherwise.

The run ends at the scenario duration, or once every robot has been done for
``formation.sim.SETTLE`` s, or on Ctrl-C (exit 130), or when a process dies (exit 1,
with its last log lines).  Stopping: SIGINT to the robots, then to the plant (and the
router), each followed by SIGTERM and SIGKILL after bounded waits; every child also
gets PR_SET_PDEATHSIG so none outlives a killed launcher.

DIR receives: ``processes.json`` (as soon as the processes start), ``logs/*.log``,
``can-robot<N>.log`` (candump format, python-can's logger, one per channel, written by
a passive listener in the launcher), per-process ``timing-*.json`` and records
(``plant.npz``, ``robot<N>.npz``), and, merged by control tick, ``trajectory.csv`` and
``metrics.json`` with the schema of ``formation simulate`` plus a ``launch`` key (loop
timing, overruns, leader-pose age), the same figures and ``loop_timing.png``.
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from agents import runtime as _runtime  # noqa: F401  (registers the [zenoh] section)

from .scenario import ScenarioError, load

STOP_WAITS = (1.5, 1.0, 1.0)     # s after SIGINT, SIGTERM, SIGKILL
READY_TIMEOUT = 60.0             # wall s for every token to appear
LIVELINESS_GRACE = 3.0           # wall s a live child's token may be missing before the run
                                 # fails: with the 1 s Zenoh lease an overloaded launcher
                                 # (SCHED_OTHER under RT throttling) can drop a link that
                                 # reconnects at once; a dead child is caught by poll()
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
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self.log = open(log_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, preexec_fn=_pdeathsig, env=env)
        self.pid = self.proc.pid
        self.stopping = False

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
        return {"role": self.role, "robot": self.robot, "pid": self.pid, "cmd": self.cmd,
                "log": str(self.log_path)}


def stop_children(children: list[Child], waits=STOP_WAITS) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, each with a bounded wait."""
    alive = [c for c in children if c.poll() is None]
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


def merge(scn, out: Path) -> dict | None:
    """plant.npz + robot<N>.npz -> trajectory cols (same schema as simulate), by tick."""
    from .report import rows_from_grid
    from .sim import SETTLE
    pf = out / "plant.npz"
    if not pf.exists():
        return None
    plant = np.load(pf)
    state = plant["state"]                       # (K, N, 5)
    K = len(state)
    ids = [r.id for r in scn.robots]
    recs = {}
    for rid in ids:
        f = out / f"robot{rid}.npz"
        recs[rid] = np.load(f) if f.exists() else None
    last = K - 1
    for rid, r in recs.items():
        if r is None:
            return None
        valid = np.nonzero(~np.isnan(r["t"]))[0]
        if not len(valid):
            return None
        last = min(last, int(valid[-1]))
    last = min(last, int(np.nonzero(~np.isnan(state[:, 0, 0]))[0][-1]))
    if last < 1:
        return None
    # the simulator's end rule: every robot done for SETTLE s
    rate = scn.control["rate_hz"]
    done = np.ones(last + 1, dtype=bool)
    for rid in ids:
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
    # interpolated between its neighbours, the torque is held (as the axis holds it)
    for name in ("x_ref", "y_ref", "theta_ref", "tau_right", "tau_left", "s1", "s2"):
        cols = []
        for i, rid in enumerate(ids):
            a = recs[rid][name][:T]
            fill = {"x_ref": scn.robots[i].start[0], "y_ref": scn.robots[i].start[1],
                    "theta_ref": scn.robots[i].start[2]}.get(name, 0.0)
            if name.startswith("tau"):
                cols.append(_ffill(a, fill))
            else:
                cols.append(_interp(a, fill, angle=name == "theta_ref"))
        fields[name] = np.stack(cols, axis=1)
    for j, name in enumerate(("x", "y", "theta", "v", "w")):
        fields[name] = state[:T, :, j]
    return rows_from_grid(t, ids, fields)


def launch_extras(scn, out: Path) -> dict:
    """Loop timing, overruns and leader-pose age of every process (metrics.json 'launch')."""
    ext: dict = {"robots": {}}
    ages = []
    for r in scn.robots:
        f = out / f"timing-robot{r.id}.json"
        if not f.exists():
            continue
        tm = json.loads(f.read_text())
        loop = tm.get("loop", {})
        filled = None
        npz0 = out / f"robot{r.id}.npz"
        if npz0.exists():
            t_rec = np.load(npz0)["t"]
            valid = np.nonzero(~np.isnan(t_rec))[0]
            if len(valid):
                filled = int(np.isnan(t_rec[:valid[-1] + 1]).sum())
        ext["robots"][str(r.id)] = {
            "skipped_ticks_filled": filled,
            "overruns": loop.get("overruns"), "ticks": loop.get("ticks"),
            "jitter_ms": loop.get("jitter_ms"), "latency_ms": loop.get("latency_ms"),
            "exec_ms": loop.get("exec_ms"), "leader_pose_age_ms": tm.get("leader_pose_age_ms"),
            "counters": tm.get("counters")}
        npz = out / f"robot{r.id}.npz"
        if npz.exists() and r.role == "follower":
            ages.append(np.load(npz)["leader_ages_ms"])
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


def write_loop_figure(scn, out: Path) -> Path | None:
    import matplotlib
    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure
    series = []
    for r in scn.robots:
        f = out / f"robot{r.id}.npz"
        if f.exists():
            d = np.load(f)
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


def finish(scn, out: Path, wall: float, figures: bool = True) -> dict | None:
    """Merge the records, write trajectory.csv, metrics.json (+ launch extras), figures."""
    from .metrics import compute_metrics
    from .report import write_metrics_json, write_trajectory_csv
    cols = merge(scn, out)
    extras = launch_extras(scn, out)
    if cols is None:
        (out / "metrics.json").write_text(json.dumps({"scenario": scn.name, "complete": False,
                                                      "launch": extras}, indent=2) + "\n")
        return None
    write_trajectory_csv(out / "trajectory.csv", cols)
    metrics = compute_metrics(scn, cols, wall)
    metrics["launch"] = extras
    write_metrics_json(out / "metrics.json", metrics)
    if figures:
        try:
            from .figures import write_figures
            write_figures(scn, cols, out, metrics=metrics)
        except Exception as e:            # figures must not lose the run's data
            print(f"formation launch: figures failed: {e}", file=sys.stderr)
        try:
            write_loop_figure(scn, out)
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
        self.modes: dict[int, str] = {r.id: "starting" for r in scn.robots}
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
            self.stream.write("\r" + text[:160].ljust(160)[:max(20, os.get_terminal_size().columns - 1)])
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


def launch(scenario: str, out: Path, speed: float = 1.0, router: bool = False,
           can_interface: str = "auto", figures: bool = True, quiet: bool = False,
           extra_robot_args: list[str] | None = None, realtime: bool = True) -> int:
    from agents.runtime import can_channel, team_name
    from protocol import keys
    from protocol.messages import Status, Truth
    from protocol.zenoh_config import AliveWatcher, free_tcp_port, open_session, peer_config
    from .sim import SETTLE

    scn = load(scenario)
    ids = [r.id for r in scn.robots]
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("plant.npz", "trajectory.csv", "metrics.json", *(f"robot{r.id}.npz" for r in scn.robots)):
        try:
            (out / stale).unlink()
        except FileNotFoundError:
            pass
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
    t_start = time.monotonic()
    progress = Progress(scn)
    rc = 0
    can_prefix = f"f{os.getpid()}-"             # this run's own fallback CAN channels
    common = ["--speed", repr(float(speed)), "--epoch", repr(epoch), "--team", team,
              "--out", str(out), "--can-interface", can_interface, "--can-prefix", can_prefix]

    def write_processes():
        (out / "processes.json").write_text(json.dumps(
            {"scenario": scn.name, "team": team, "epoch": epoch, "speed": speed,
             "can": {str(rid): "/".join(can_channel(can_interface, rid, can_prefix)) for rid in ids},
             "launcher_pid": os.getpid(), "processes": [c.info() for c in children]},
            indent=2) + "\n")

    try:
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        if _wants_router(scn, router):
            children.append(Child("router", None, [py, "-m", "protocol.zenoh_config", "router",
                                                   "--listen", endpoint], out / "logs" / "router.log"))
            write_processes()
            session = _open_when_up(children[0], endpoint, open_session, peer_config)
        else:
            session = open_session(peer_config(listen=[endpoint]))
        watcher = AliveWatcher(session, keys.all_alive_key(team))
        status_sub = session.declare_subscriber(keys.all_status_key(team),
                                                lambda s: _on_status(s, progress))
        truth_sub = session.declare_subscriber(keys.truth_key(team), lambda s: _on_truth(s, progress))
        canlog = CanLog(scn, can_interface, out, can_prefix)
        zc = ["--connect", endpoint]
        rt_plant = ["--rt-priority", str(RT_PLANT)] if realtime else []
        rt_robot = ["--rt-priority", str(RT_ROBOT)] if realtime else []
        children.append(Child("plant", None, [py, "-m", "plant.process", scenario, *common, *zc,
                                              *rt_plant],
                              out / "logs" / "plant.log"))
        for r in scn.robots:
            children.append(Child("robot", r.id, [py, "-m", "agents.robot", scenario, "--id", str(r.id),
                                                  *common, *zc, *rt_robot,
                                                  *(extra_robot_args or [])],
                                  out / "logs" / f"robot{r.id}.log"))
        write_processes()
        if not quiet:
            print(f"formation launch: {scn.name}: plant + {len(scn.robots)} robots, speed {speed:g}x "
                  f"-> {out}", file=sys.stderr)

        # --- readiness (liveliness tokens) ---
        want = [keys.alive_plant_key(team)] + [keys.alive_robot_key(team, r.id) for r in scn.robots]
        deadline = time.monotonic() + READY_TIMEOUT
        while not watcher.wait_all(want, timeout=0.1):
            dead = [c for c in children if c.poll() is not None]
            if dead or interrupted.is_set() or time.monotonic() > deadline:
                failed = dead
                if not dead and not interrupted.is_set():
                    missing = sorted(set(want) - set(watcher.alive))
                    print(f"formation launch: not ready after {READY_TIMEOUT:.0f} s: {missing}",
                          file=sys.stderr)
                    rc = 1
                break
        ready_wall = time.monotonic() - t_start
        if not quiet and not failed and rc == 0 and not interrupted.is_set():
            print(f"formation launch: all {len(want)} processes ready after {ready_wall:.1f} s",
                  file=sys.stderr)

        # --- run ---
        done_since: float | None = None
        lost_since: dict[str, float] = {}
        while rc == 0 and not failed and not interrupted.is_set():
            interrupted.wait(0.05)
            dead = [c for c in children if c.poll() is not None]
            if dead:
                failed = dead
                break
            now_w = time.monotonic()
            for k in want:
                if watcher.is_alive(k):
                    lost_since.pop(k, None)
                else:
                    lost_since.setdefault(k, now_w)
            lost = sorted(k for k, t_lost in lost_since.items() if now_w - t_lost > LIVELINESS_GRACE)
            if lost:
                print(f"formation launch: liveliness lost: {lost}", file=sys.stderr)
                rc = 1
                break
            with progress.lock:
                t = progress.t
                all_done = all(m == "done" for m in progress.modes.values())
            if not quiet:
                progress.show(time.monotonic() - t_start)
            if t >= scn.duration:
                break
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
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)

    wall = time.monotonic() - t_start
    bad = list(failed)
    for c in children:
        code = c.poll()
        if c not in bad and code not in (0, None) and not (c.stopping and code in (-2, -15, 130)):
            bad.append(c)
    for c in bad:
        print(f"formation launch: {c.name} (pid {c.pid}) exited with status {c.poll()}; last lines "
              f"of {c.log_path}:", file=sys.stderr)
        for line in c.tail():
            print(f"  | {line}", file=sys.stderr)
    try:
        metrics = finish(scn, out, wall, figures=figures and not interrupted.is_set())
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
        print("\n".join(lines))
    if interrupted.is_set():
        print("formation launch: interrupted", file=sys.stderr)
        return 130
    if bad or rc:
        return 1
    return 0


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


def _on_status(sample, progress: Progress) -> None:
    from protocol.errors import ProtocolError
    from protocol.messages import Status
    try:
        st = Status.decode(sample.payload)
    except ProtocolError as e:
        progress.rejects.reject("status", e.kind, str(e))
        return
    with progress.lock:
        progress.modes[st.robot_id] = st.mode


def _on_truth(sample, progress: Progress) -> None:
    from protocol.errors import ProtocolError
    from protocol.messages import Truth
    try:
        tr = Truth.decode(sample.payload)
    except ProtocolError as e:
        progress.rejects.reject("truth", e.kind, str(e))
        return
    with progress.lock:
        progress.t = max(progress.t, tr.t)


# --- CLI ------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", help="output directory (default results/<name>-launch)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="clock speed: 1 = real time (default), X > 1 faster if the machine keeps up")
    p.add_argument("--router", action="store_true", help="run a Zenoh router process as the hub")
    p.add_argument("--can-interface", default="auto",
                   help="auto (socketcan vcan<N> if present, else loopback UDP) | socketcan | formation_udp")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not ask for SCHED_FIFO for the plant and robot processes")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress line, no summary")


def run(args) -> int:
    from .cli import UsageError
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UsageError(f"--speed must be a number > 0, got {args.speed}")
    scn = load(args.scenario)
    out = Path(args.out) if args.out else Path("results") / f"{scn.name}-launch"
    return launch(args.scenario, out, speed=args.speed, router=args.router,
                  can_interface=args.can_interface, figures=not args.no_figures, quiet=args.quiet,
                  realtime=not args.no_realtime)


def register_cli(sub) -> None:
    p = sub.add_parser("launch", help="run the plant and every robot as separate processes")
    add_arguments(p)
    p.set_defaults(func=run)
