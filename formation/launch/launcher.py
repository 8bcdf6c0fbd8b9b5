"""launch(): one run of the stack, as named steps (formation.launch's docstring says what a
run does and writes)."""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ..core.end_rule import EndRule
from ..scenario import load
from .children import Child, _open_when_up, exit_desc, stop_children
from .finish import finish, print_summary
from .merge import TRUTH_FILE, save_truth
from .progress import Progress, _capacity_warning, _on_status, _on_truth
from .supervisor import RESPAWN_DELAY, Supervisor

READY_TIMEOUT = 60.0             # wall s for every token to appear (at 1x or faster)
RT_PLANT = 30                    # SCHED_FIFO priorities (the plant is the "hardware")
RT_ROBOT = 20
ON_EXIT = ("continue", "stop")
CLOCK_END_GRACE = 0.5            # scenario s past the duration on the clock when no truth comes


def _wants_router(scn, flag: bool) -> bool:
    z = scn.extra.get("zenoh") if isinstance(scn.extra, dict) else None
    return bool(flag or (isinstance(z, dict) and z.get("router")))


def _check_options(on_exit: str, respawn: int, secure: bool) -> None:
    if on_exit not in ON_EXIT:
        raise ValueError(f"on_exit must be one of {ON_EXIT}, got {on_exit!r}")
    if respawn and on_exit == "stop":
        raise ValueError("respawn and on_exit='stop' exclude each other")
    if secure:                              # issue 13: before any work (one line, exit 2)
        from .. import secure as _secure
        from protocol.errors import UsageError
        try:
            _secure.check_available()
        except _secure.SecureProfileError as e:
            raise UsageError(str(e)) from None


def _clean_out(scn, out: Path) -> None:
    """An earlier run's files in DIR would be read as this run's."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("plant.npz", "trajectory.csv", "metrics.json", "plant-checkpoint.json", TRUTH_FILE,
                  "run.mcap", *(f"robot{r.id}.npz" for r in scn.robots)):
        try:
            (out / stale).unlink()
        except FileNotFoundError:
            pass
    for stale in [*out.glob("plant*.mcap"), *out.glob("robot*.mcap")]:
        stale.unlink()              # an earlier run's segments would join this run's


def launch(scenario: str, out: Path, speed: float = 1.0, router: bool = False,
           can_interface: str = "auto", figures: bool = True, quiet: bool = False,
           extra_robot_args: list[str] | None = None, realtime: bool = True,
           on_exit: str = "continue", respawn: int = 0,
           respawn_delay: float = RESPAWN_DELAY, secure: bool = False, live=None) -> int:
    _check_options(on_exit, respawn, secure)
    scn = load(scenario)
    _clean_out(scn, out)
    run = _Launch(scenario, scn, out, speed=speed, router=router, can_interface=can_interface,
                  figures=figures, quiet=quiet, extra_robot_args=extra_robot_args,
                  realtime=realtime, on_exit=on_exit, respawn=respawn,
                  respawn_delay=respawn_delay, secure=secure, live=live)
    return run.execute()


class _Launch:
    """The state of one run and the steps of it: start, readiness, run, stop, merge, report."""

    def __init__(self, scenario: str, scn, out: Path, *, speed, router, can_interface, figures,
                 quiet, extra_robot_args, realtime, on_exit, respawn, respawn_delay, secure, live):
        from formation.runtime import team_name
        self.scenario, self.scn, self.out, self.speed = scenario, scn, out, speed
        self.router, self.can_interface, self.figures, self.quiet = router, can_interface, figures, quiet
        self.extra_robot_args, self.realtime, self.on_exit = extra_robot_args, realtime, on_exit
        self.respawn, self.respawn_delay, self.secure, self.live = respawn, respawn_delay, secure, live
        self.ids = [r.id for r in scn.robots]
        self.epoch = time.monotonic()
        # the same instant on the wall clock: the CAN logs carry wall time stamps, and the
        # two clocks' offset drifts (clock steps and slews) between the run and a report
        self.wall_epoch = time.time() - (time.monotonic() - self.epoch)
        self.team = team_name(scn, None)[:48] + f"-{os.getpid()}"
        self.py = sys.executable
        self.interrupted = threading.Event()
        self.children: list[Child] = []
        self.session = self.watcher = self.canlog = None
        self.subscribers: list = []
        self.failed: list[Child] = []
        self.reasons: list[str] = []
        self.sup: Supervisor | None = None
        self.pki = None                                 # --secure: this run's credentials
        self.endpoint: str | None = None
        self.gone: set[int] = set()
        self.t_start = time.monotonic()
        self.progress = Progress(scn)
        self.rc = 0
        self.can_prefix = f"f{os.getpid()}-"            # this run's own fallback CAN channels
        self.common = ["--speed", repr(float(speed)), "--epoch", repr(self.epoch), "--team", self.team,
                       "--out", str(out), "--can-interface", can_interface,
                       "--can-prefix", self.can_prefix]

    # --- helpers ------------------------------------------------------------------------------
    def write_processes(self) -> None:
        from formation.runtime import can_channel
        pki = self.pki
        (self.out / "processes.json").write_text(json.dumps(
            {"scenario": self.scn.name, "team": self.team, "epoch": self.epoch,
             "wall_epoch": self.wall_epoch, "speed": self.speed,
             "zenoh": {"endpoint": self.endpoint, "secure": bool(self.secure),
                       "credentials": str(pki.dir) if pki is not None else None},
             "can": {str(rid): "/".join(can_channel(self.can_interface, rid, self.can_prefix))
                     for rid in self.ids},
             "launcher_pid": os.getpid(), "processes": [c.info() for c in self.children]},
            indent=2) + "\n")

    def scn_t(self) -> float | None:
        """Scenario time now on the shared clock (None until the plant's t0 is known)."""
        with self.progress.lock:
            t0 = self.progress.t0
        return None if t0 is None else (time.monotonic() - self.epoch) * self.speed - t0

    def keyof(self, c: Child) -> str | None:
        from protocol import keys
        if c.role == "plant":
            return keys.alive_plant_key(self.team)
        if c.role == "robot":
            return keys.alive_robot_key(self.team, c.robot)
        return None

    def say(self, text: str) -> None:
        print(f"formation launch: {text}", file=sys.stderr)

    # --- the run --------------------------------------------------------------------------------
    def execute(self) -> int:
        def on_sigint(signum, frame):
            self.interrupted.set()
        old_int = signal.signal(signal.SIGINT, on_sigint)
        old_term = signal.signal(signal.SIGTERM, on_sigint)
        try:
            self.open_zenoh()
            self.start_children()
            self.announce()
            self.wait_ready()
            self.run_loop()
        finally:
            self.shutdown()
            signal.signal(signal.SIGINT, old_int)
            signal.signal(signal.SIGTERM, old_term)
            if self.children:
                try:
                    self.write_processes()
                except OSError:
                    pass
        wall = time.monotonic() - self.t_start
        self.save_truth()
        bad = self.failures()
        metrics = self.merge(wall)
        if metrics is not None and not self.quiet:
            print_summary(metrics, self.progress.rejects.snapshot())
        return self.exit_status(bad, metrics)

    def open_zenoh(self) -> None:
        """The launcher's Zenoh session (a listening peer, or a client of the router it
        starts), its liveliness watcher, the status and truth subscribers, the CAN logs."""
        from protocol import keys
        from protocol.zenoh_config import AliveWatcher, free_tcp_port, open_session, peer_config
        port = free_tcp_port()
        self.endpoint = endpoint = f"tcp/127.0.0.1:{port}"
        router_cmd = [self.py, "-m", "protocol.zenoh_config", "router"]
        if self.secure:             # issue 13: mTLS router with the run's ACL, all clients
            from .. import secure as _secure
            from protocol.errors import UsageError
            self.endpoint = endpoint = f"tls/127.0.0.1:{port}"
            self.pki = pki = _secure.make_run_pki(_secure.identities(self.ids))
            router_cfg = _secure.write_router_config(pki, endpoint, self.team, self.ids)
            self.children.append(Child("router", None, [*router_cmd, "--config", str(router_cfg)],
                                       self.out / "logs" / "router.log"))
            self.write_processes()
            try:
                self.session = _open_when_up(self.children[0], endpoint, open_session,
                                             lambda connect: _secure.client_config(
                                                 pki, _secure.LAUNCHER_CN, connect[0]))
            except Exception as e:
                raise UsageError(f"--secure: the TLS router on {endpoint} did not start or "
                                 f"refused the launcher: {_secure.first_line(e)}"
                                 f"{_secure.log_hint(self.children[0].log_path)}") from None
        elif _wants_router(self.scn, self.router):
            self.children.append(Child("router", None, [*router_cmd, "--listen", endpoint],
                                       self.out / "logs" / "router.log"))
            self.write_processes()
            self.session = _open_when_up(self.children[0], endpoint, open_session, peer_config)
        else:
            self.session = open_session(peer_config(listen=[endpoint]))
        progress, live = self.progress, self.live
        self.watcher = AliveWatcher(self.session, keys.all_alive_key(self.team))
        self.subscribers = [
            self.session.declare_subscriber(keys.all_status_key(self.team),
                                            lambda s: _on_status(s, progress, live)),
            self.session.declare_subscriber(keys.truth_key(self.team),
                                            lambda s: _on_truth(s, progress, live))]
        from .canlog import CanLog
        self.canlog = CanLog(self.scn, self.can_interface, self.out, self.can_prefix)
        if live is not None:                    # --foxglove: torques for the live view
            for _, _, notifier in self.canlog.items:
                notifier.add_listener(live.on_can)

    def start_children(self) -> None:
        """The plant and one process per robot, clients of the launcher's endpoint, and the
        supervisor over them."""
        from protocol.zenoh_config import PLANT_CN, robot_cn
        zc = ["--connect", self.endpoint]
        rt_plant = ["--rt-priority", str(RT_PLANT)] if self.realtime else []
        rt_robot = ["--rt-priority", str(RT_ROBOT)] if self.realtime else []

        def cred(cn: str) -> list[str]:     # --secure: client of the router, own certificate
            return self.pki.args(cn) if self.pki is not None else []
        logs = self.out / "logs"
        self.children.append(Child("plant", None, [self.py, "-m", "plant.process", self.scenario,
                                                   *self.common, *zc, *cred(PLANT_CN), *rt_plant],
                                   logs / "plant.log"))
        for r in self.scn.robots:
            self.children.append(Child("robot", r.id, [
                self.py, "-m", "agents.robot", self.scenario, "--id", str(r.id), *self.common, *zc,
                *cred(robot_cn(r.id)), *rt_robot, *(self.extra_robot_args or [])],
                logs / f"robot{r.id}.log"))
        self.write_processes()
        # a restarted plant goes on from its checkpoint (plant/checkpoint.py); a restarted
        # robot joins the running grid by itself
        self.sup = Supervisor(self.scn, self.children, self.speed, self.quiet,
                              restart_args=lambda c: ["--resume"] if c.role == "plant" else [],
                              on_restart=lambda c: self.write_processes(),
                              respawn=self.respawn, respawn_delay=self.respawn_delay,
                              on_event=self.live.on_event if self.live is not None else None)

    def announce(self) -> None:
        if self.quiet:
            return
        self.say(f"{self.scn.name}: plant + {len(self.scn.robots)} robots, speed {self.speed:g}x "
                 f"-> {self.out}")
        if self.secure:
            self.say(f"zenoh: secured (--secure): mTLS router on {self.endpoint}, "
                     "per-run CA, one certificate per process; ACL: each robot puts only its "
                     "own keys, the plant only the world's")
        else:
            self.say("zenoh: no authentication (any process on the endpoint "
                     "may read and put poses; docs/zenoh-security.md); use --secure")
        _capacity_warning(self.scn, self.speed)

    def wait_ready(self) -> None:
        """Until the plant's and every robot's liveliness token are alive, a child dies,
        Ctrl-C or READY_TIMEOUT (scaled for slow clocks: arming runs on the clock)."""
        from protocol import keys
        want = [keys.alive_plant_key(self.team)] + [keys.alive_robot_key(self.team, r.id)
                                                    for r in self.scn.robots]
        self.ready_limit = READY_TIMEOUT * max(1.0, 1.0 / self.speed)
        deadline = time.monotonic() + self.ready_limit
        while not self.watcher.wait_all(want, timeout=0.1):
            dead = [c for c in self.children if c.poll() is not None]
            if dead or self.interrupted.is_set() or time.monotonic() > deadline:
                self.failed = dead
                self.sup.check_exits(None, self.progress)
                if dead:
                    self.reasons.append("not ready: " + ", ".join(
                        f"{c.name} exited ({exit_desc(c.poll())})" for c in dead))
                if not dead and not self.interrupted.is_set():
                    missing = sorted(set(want) - set(self.watcher.alive))
                    self.say(f"not ready after {self.ready_limit:.0f} s: {missing}")
                    self.reasons.append(f"not ready after {self.ready_limit:.0f} s")
                    self.rc = 1
                break
        self.ready_wall = time.monotonic() - self.t_start
        if not self.quiet and not self.failed and self.rc == 0 and not self.interrupted.is_set():
            self.say(f"all {len(want)} processes ready after {self.ready_wall:.1f} s")

    def run_loop(self) -> None:
        """The run: faults, exits, respawns, liveliness and the end rule, every 50 ms at
        most (sooner when a fault is due)."""
        # the records must hold the simulator's settle period: a second more of margin
        self.end = EndRule(self.scn.control["rate_hz"], extra=1.0)
        while self.rc == 0 and not self.failed and not self.interrupted.is_set():
            if self.wait_next() or self.supervise() or self.run_over():
                break
        if not self.quiet:
            self.progress.show(time.monotonic() - self.t_start, force=True)
            self.progress.end()

    def wait_next(self) -> bool:
        """Sleep until the next check or the next due fault; True when interrupted."""
        wait = 0.05
        due, now_t = self.sup.next_due(), self.scn_t()
        if due is not None and now_t is not None:
            wait = min(wait, max(0.0, (due - now_t) / self.speed))
        return bool(wait > 0 and self.interrupted.wait(wait))

    def supervise(self) -> bool:
        """Faults due, exits, respawns, liveliness; True when the run must stop."""
        sup = self.sup
        now_t = self.scn_t()
        if now_t is not None:
            sup.run_due(now_t, self.scn_t)
        now_t = self.scn_t()
        new_dead = sup.check_exits(now_t, self.progress)
        sup.run_respawns(now_t)
        router_gone = any(c.role == "router" for c in new_dead)
        if new_dead and (self.on_exit == "stop" or now_t is None or router_gone):
            self.failed = new_dead
            if self.on_exit != "stop":
                why = ("the Zenoh router is gone" if router_gone
                       else "a process died before the start (the plant waits for every robot)")
                self.say(f"{why}: stopping")
            return True
        if now_t is None and time.monotonic() - self.t_start - self.ready_wall > self.ready_limit:
            self.say(f"no truth from the plant {self.ready_limit:.0f} s after readiness: stopping")
            self.reasons.append("the run never started")
            self.rc = 1
            return True
        if not any(c.poll() is None for c in self.children if c.role == "robot") and \
                not any(c.role == "robot" for _, _, c in sup.active) and \
                not sup.respawn_pending("robot"):
            self.say("no robot process left: stopping")
            return True
        long_lost = sup.check_liveliness(self.watcher, self.keyof, self.scn_t())
        if long_lost and self.on_exit == "stop":
            names = sorted(c.name for c in long_lost)
            self.say(f"liveliness lost: {names}")
            self.reasons.append("liveliness lost: " + ", ".join(names))
            self.rc = 1
            return True
        return False

    def run_over(self) -> bool:
        """The scenario duration (truth, or the clock when no truth comes: the plant is
        down), or every robot done for SETTLE + 1 s (formation.core.end_rule)."""
        with self.progress.lock:
            t = self.progress.t
            all_done = all(m == "done" for m in self.progress.modes.values())
        if not self.quiet:
            self.progress.show(time.monotonic() - self.t_start)
        if t >= self.scn.duration:
            return True
        now_t = self.scn_t()
        if now_t is not None and now_t >= self.scn.duration + CLOCK_END_GRACE:
            return True
        return self.end.update(round(t * self.scn.control["rate_hz"]), all_done)

    def shutdown(self) -> None:
        """Continue what a fault stopped; stop the robots, the plant, the CAN logs, the
        session, the router, the live view; remove the run's keys."""
        children = self.children
        self.gone = {c.robot for c in children if c.role == "robot" and c.poll() is not None}
        if self.sup is not None:
            try:
                self.sup.finalize(self.scn_t())          # SIGCONT what a fault stopped
            except Exception as e:
                self.say(f"ending the faults: {e}")
        stop_children([c for c in children if c.role == "robot"])
        stop_children([c for c in children if c.role == "plant"])
        if self.canlog is not None:
            self.canlog.stop()
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
        stop_children([c for c in children if c.role == "router"])
        if self.live is not None:
            self.live.stop()                    # --foxglove: the run is over
        if self.pki is not None:
            self.pki.remove()                   # the run's keys go with the run

    # --- after the run ----------------------------------------------------------------------------
    def save_truth(self) -> None:
        try:
            with self.progress.lock:
                samples = list(self.progress.truth)
            save_truth(self.scn, self.out, samples)
        except Exception as e:
            self.say(f"could not save the truth samples: {e}")

    def failures(self) -> list[Child]:
        """The children that failed (died unplanned, or exited with an error), each with
        its reason in self.reasons and its last log lines on stderr."""
        sup = self.sup
        bad = list(dict.fromkeys([*self.failed, *(sup.dead_unplanned if sup is not None else [])]))
        for e in (sup.exits if sup is not None else []):
            self.reasons.append(f"child died: {e['process']} ({e['signal'] or 'status ' + str(e['status'])})"
                                + (", respawned" if e.get("respawned") else ""))
        for c in self.children:
            code = c.poll()
            if c not in bad and code not in (0, None) and not c.planned_exit \
                    and not (c.stopping and code in (-2, -15, 130)):
                bad.append(c)
                self.reasons.append(f"child failed: {c.name} ({exit_desc(code)})")
        for c in bad:
            self.say(f"{c.name} (pid {c.pid}) exited with status {c.poll()}; last lines "
                     f"of {c.log_path}:")
            for line in c.tail():
                print(f"  | {line}", file=sys.stderr)
        if self.interrupted.is_set():
            self.reasons.insert(0, "interrupted")
        return bad

    def merge(self, wall: float) -> dict | None:
        sup = self.sup
        run_info = {"gone": self.gone, "faults": sup.faults if sup else [],
                    "events": sup.events if sup else [], "exits": sup.exits if sup else [],
                    "complete": not self.reasons,
                    "incomplete_reason": "; ".join(dict.fromkeys(self.reasons)) or None}
        try:
            return finish(self.scn, self.out, wall, figures=self.figures and not self.interrupted.is_set(),
                          run=run_info)
        except Exception as e:
            self.say(f"could not merge the records: {e}")
            return None

    def exit_status(self, bad: list[Child], metrics: dict | None) -> int:
        """130 interrupted > 1 a child failed > 3 collisions or envelope violations > 0."""
        if self.interrupted.is_set():
            self.say("interrupted")
            return 130
        if bad or self.rc:
            why = "; ".join(dict.fromkeys(self.reasons)) or "a process failed"
            self.say(f"exit 1: {why}")
            return 1
        if metrics is not None:
            coll = int(metrics.get("collisions") or 0)
            env = int(metrics.get("envelope_violations", 0) or 0)
            if coll > 0 or env > 0:
                self.say(f"exit 3: {coll} collision(s), {env} envelope violation(s)")
                return 3
        return 0
