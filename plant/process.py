"""Plant process: the true robots, their ODrive-like axes and localisation, the moving world.

    formation plant SCENARIO [--speed X --epoch E --team T --connect EP --out DIR]

The only holder of ground truth.  Per robot it opens the robot's CAN channel
(``robot<N>``) and emulates two axis nodes (:mod:`plant.axis`) and the localisation
source; on Zenoh it publishes the obstacle world (for planners and safety filters) and
the ground truth (for the launcher's progress and the recorder).

Time
----
Everything runs on one grid of the shared clock: control ticks at multiples of the
control period T, physics steps of h = 1 / physics_rate_hz (T is a multiple of h).
Before the start the physics is frozen (robots stand at their start poses) while axes,
heartbeats and sensor frames already run, so the robots can arm.  Once every robot's
liveliness token is present the plant picks the start ``t0`` (a control-tick boundary a
little in the future) and from then on publishes the world with scenario time
``t = clock - t0`` (robots learn ``t0 = stamp - t``).

Event loop: the process sleeps in ``select`` on the CAN sockets until the next due event
(control tick: sensor frames; heartbeat at 10 Hz; world at 20 Hz, truth at 10 Hz) or
until a frame arrives.  At every wake it first integrates the physics grid up to now
with the torques in force (Plant.step over k whole steps of h: the torque is constant
across them, so this is exactly k fixed 1 kHz steps), then applies the new commands,
runs the axis watchdogs, and emits what is due.  Truth is recorded at every control
tick (exact grid state) and streamed, once the sensor frames of the wake are out, to
``plant.mcap`` (protocol.records: ``/robot<N>/pose``, ``/plant/state``, ``/tf``, ``/scene``
at 10 Hz, ``/status``; flushed every FLUSH_EVERY wall s, so a SIGKILL loses at most that;
a resumed plant writes the next segment ``plant.<i>.mcap``).  At exit the same truth
also goes to ``plant.npz`` (a derived copy for older tools) with ``timing-plant.json``.
"""
from __future__ import annotations

import argparse
import math
import select
import sys
import time
from pathlib import Path

import numpy as np

from agents import runtime
from formation.core.dynamics import Plant, wheel_speeds
from formation.core.params import RobotParams
from formation.core.world import World
from formation.scenario import ScenarioError, load
from plant import checkpoint
from plant.axis import Axis
from plant.localisation import Localisation
from protocol import can_codec as cc
from protocol import keys
from protocol import records
from protocol.bus import send_burst
from protocol.e2e import counter_at
from protocol.errors import ProtocolError
from protocol.messages import Obstacles, Truth
from protocol.rejects import Rejects
from protocol.zenoh_config import AliveWatcher, declare_alive

HEARTBEAT_PERIOD = 0.1      # s (clock)
WORLD_PERIOD = 0.05
TRUTH_PERIOD = 0.1
START_MARGIN_WALL = 0.3     # wall s between picking t0 and t0


class PlantProcess:
    def __init__(self, scn, clock, buses: dict, session, team: str, out_dir: str | None,
                 stop=None):
        self.scn = scn
        self.clock = clock
        self.buses = buses                      # robot id -> can bus
        self.session = session
        self.team = team
        self.out = Path(out_dir) if out_dir else None
        self.stop = stop or runtime.StopFlag()
        self.ids = [r.id for r in scn.robots]
        self.index = {rid: i for i, rid in enumerate(self.ids)}
        self.n = len(self.ids)
        self.params = RobotParams.true(scn)
        self.plant = Plant.from_scenario(scn)
        self.world = World.from_scenario(scn)
        self.loc = Localisation.from_scenario(scn)
        self.rate = scn.control["rate_hz"]
        self.T = 1.0 / self.rate
        self.h = 1.0 / scn.plant["physics_rate_hz"]
        self.substeps = max(1, int(round(self.T / self.h)))
        self.h = self.T / self.substeps                 # exact grid: T = substeps * h
        wd = scn.plant["watchdog_timeout"]
        brake = scn.plant["watchdog_brake"]
        lim = self.params.max_wheel_torque
        self.axes: dict[int, Axis] = {}
        self.robot_axes: list[tuple[Axis, Axis]] = []   # (right, left) per robot index
        for rid in self.ids:
            left, right = cc.axis_nodes(rid)
            a_l = Axis(left, "left", wd, lim, brake)
            a_r = Axis(right, "right", wd, lim, brake)
            self.axes[left], self.axes[right] = a_l, a_r
            self.robot_axes.append((a_r, a_l))
        self.fd_bus = {bus.fileno(): (rid, bus) for rid, bus in buses.items()}
        self.counters = {"can_rx": 0, "can_tx": 0, "can_errors": 0, "decode_errors": 0,
                         "foreign_frames": 0, "robot_status_rx": 0, "watchdog_trips": 0, "estops": 0,
                         "sensor_late": 0, "wakes": 0, "physics_steps": 0, "zenoh_errors": 0}
        self.rejects = Rejects("plant")              # bad frames per kind, logged once per kind
        self.t0: float | None = None
        self.t_phys: float | None = None                # clock time the physics state is at
        self.j_phys = 0                                 # physics steps done since t0
        self.tick_base = 0                              # t0 = tick_base * T
        self.pub_world = session.declare_publisher(keys.obstacles_key(team))
        self.pub_truth = session.declare_publisher(keys.truth_key(team))
        self.alive = AliveWatcher(session, keys.all_alive_robots_key(team))
        self.token = None
        self.world_seq = 0
        self.truth_seq = 0
        n = int(math.ceil(scn.duration * self.rate)) + 2
        self.n_rec = n
        self.rec_t = np.full(n, np.nan)
        self.rec_state = np.full((n, self.n, 5), np.nan)
        self.rec_tau = np.full((n, self.n, 2), np.nan)
        self.rec_k = -1
        self.sensor_lat: list[float] = []           # wall s each sensor burst was late
        self.sensor_clock: list[float] = []         # clock time of its tick
        cp = checkpoint.path_of(self.out)
        self.checkpoint_writer = None if cp is None else checkpoint.Writer(cp)
        self.to_stream: list[int] = []              # recorded ticks not yet in the stream
        self.recorder = None
        if self.out is not None:
            topics = {f"/robot{rid}/pose": "foxglove.PoseInFrame" for rid in self.ids}
            topics.update({t: records.GLOBAL_TOPICS[t] for t in
                           ("/plant/state", "/tf", "/scene", "/status")})
            self.recorder = records.open_segment(self.out, "plant", topics,
                                                 metadata={"process": "plant"})

    # --- CAN -----------------------------------------------------------------------------
    def send(self, bus, msg) -> None:
        self.send_many(bus, (msg,))

    def send_many(self, bus, msgs) -> None:
        try:
            send_burst(bus, msgs)
            self.counters["can_tx"] += len(msgs)
        except Exception:
            self.counters["can_errors"] += 1

    def handle(self, rid: int, msg, now: float) -> None:
        self.counters["can_rx"] += 1
        try:
            name, node, sig = cc.decode(msg)
        except ProtocolError as e:
            self.counters["decode_errors"] += 1
            self.rejects.reject(f"can{rid}", e.kind, str(e))
            return
        if name in (cc.NAME_ROBOT_STATUS, cc.NAME_POSE):
            self.counters["robot_status_rx"] += 1          # the robot's own status frames
            return
        axis = self.axes.get(node)
        if axis is None or node not in cc.axis_nodes(rid):
            self.counters["foreign_frames"] += 1
            return
        if name == cc.NAME_SET_INPUT_TORQUE:
            axis.set_input_torque(sig["input_torque"], now)
        elif name == cc.NAME_SET_AXIS_STATE:
            axis.set_axis_state(int(sig["axis_requested_state"]), now)
        elif name == cc.NAME_SET_CONTROLLER_MODE:
            axis.set_controller_mode(int(sig["control_mode"]), int(sig["input_mode"]))
        elif name == cc.NAME_CLEAR_ERRORS:
            axis.clear_errors()
        elif name == cc.NAME_ESTOP:
            axis.estop()
            self.counters["estops"] += 1

    def drain(self, fds, now: float) -> None:
        for fd in fds:
            rid, bus = self.fd_bus[fd]
            while True:
                msg = bus.recv(0.0)
                if msg is None:
                    break
                self.handle(rid, msg, now)

    # --- physics -----------------------------------------------------------------------
    @property
    def braking(self) -> bool:
        return any(a.braking for a in self.axes.values())

    def torques(self) -> np.ndarray:
        return np.array([[ar.wheel_torque(), al.wheel_torque()] for ar, al in self.robot_axes])

    def integrate_to(self, target: float) -> None:
        """Advance the physics over whole grid steps up to clock time ``target``."""
        if self.t_phys is None:
            return
        self.integrate_steps(int(math.floor((target - self.t0) / self.h + 1e-9)))

    def integrate_to_tick(self, tick_index: int) -> None:
        """Advance the physics exactly to the control tick ``tick_index`` of the clock grid
        (integer arithmetic: the sensor burst of a tick is never a step early or late)."""
        if self.t_phys is None:
            return
        self.integrate_steps((tick_index - self.tick_base) * self.substeps)

    def watchdog_step(self) -> int | None:
        """The physics step (after t0) at which the first armed axis's watchdog expires."""
        due = [a.last_feed + a.watchdog_timeout for a in self.axes.values() if a.armed]
        if not due:
            return None
        return max(self.j_phys + 1, math.floor((min(due) - self.t0) / self.h + 1e-9) + 1)

    def integrate_steps(self, j_end: int) -> None:
        """Advance over whole physics steps up to step ``j_end`` after t0, stopping at each
        control tick to record the truth, and at each watchdog expiry on the way: a plant
        process that woke up late (starved of CPU) must not apply a stale torque past the
        time the axis would have stopped applying it."""
        h, t0 = self.h, self.t0
        j_now = self.j_phys
        if j_end <= j_now:
            return
        tau = self.torques()
        p = self.plant
        j_wd = self.watchdog_step()
        while j_now < j_end:
            j_next = min(j_end, (j_now // self.substeps + 1) * self.substeps)
            if j_wd is not None and j_now < j_wd < j_next:
                j_next = j_wd
            steps = j_next - j_now
            if p.disturbance.amplitude == 0.0:
                p.step(tau, steps * h, j_now * h)
            else:
                for j in range(j_now, j_next):
                    p.step(tau, h, j * h)
            self._encoders(steps * h)
            self.counters["physics_steps"] += steps
            j_now = j_next
            if j_now % self.substeps == 0:
                self.record(j_now // self.substeps, tau)
            if j_wd is not None and j_now >= j_wd:
                for ax in self.axes.values():
                    if ax.check_watchdog(t0 + j_now * h):
                        self.counters["watchdog_trips"] += 1
                self.j_phys = j_now
                j_wd = self.watchdog_step()
                tau = self.torques()
            elif self.braking:          # a brake's torque follows the wheel speed
                tau = self.torques()
        self.j_phys = j_now
        self.t_phys = t0 + j_now * h

    def _encoders(self, dt: float) -> None:
        s = self.plant.state
        om_r, om_l = wheel_speeds(s[:, 3], s[:, 4], self.params)
        for i, (ar, al) in enumerate(self.robot_axes):
            ar.integrate_encoder(float(om_r[i]), dt)
            al.integrate_encoder(float(om_l[i]), dt)

    def record(self, k: int, tau: np.ndarray) -> None:
        if 0 <= k < self.n_rec:
            self.rec_t[k] = k * self.T
            self.rec_state[k] = self.plant.state
            self.rec_tau[k] = tau
            self.rec_k = max(self.rec_k, k)
            self.to_stream.append(k)

    def start_record(self) -> None:
        """Tick 0: the start poses, torque zero until the robots' first commands."""
        self.record(0, np.zeros((self.n, 2)))

    # --- outputs -----------------------------------------------------------------------
    def stream(self) -> None:
        """The ticks recorded since the last call into plant.mcap (after the sensor frames
        went out: recording never delays them); a flush when one is due."""
        w = self.recorder
        if w is None:
            return
        pending, self.to_stream = self.to_stream, []
        T, ids = self.T, self.ids
        for k in pending:
            ns = records.log_time(k * T)
            st = self.rec_state[k].tolist()
            for rid, s in zip(ids, st):
                w.write(f"/robot{rid}/pose", ns, records.pose_msg(ns, s[0], s[1], s[2]))
            w.write("/tf", ns, records.tf_msg(ns, [(rid, s[0], s[1], s[2]) for rid, s in zip(ids, st)]))
            w.write("/plant/state", ns, records.plant_state_msg(k, ids, st, self.rec_tau[k].tolist()))
        if w.due():
            w.flush()

    def stream_scene(self, t: float) -> None:
        if self.recorder is None or t < 0:
            return
        from formation.scene import scene_msg
        ns = records.log_time(t)
        self.recorder.write("/scene", ns, scene_msg(self.scn, t, dict(zip(self.ids, self.plant.state.tolist()))))

    def stream_status(self, mode: str, reason: str = "") -> None:
        if self.recorder is None:
            return
        t = (self.t_phys - self.t0) if self.t_phys is not None else 0.0
        self.recorder.write("/status", records.log_time(t), records.json_msg(
            {"process": "plant", "t": t, "mode": mode, "reason": reason, "overruns": None,
             "counters": dict(self.counters)}))
        self.recorder.flush()

    def send_sensors(self, tick: int) -> None:
        """Encoder estimates and localisation fixes of the clock-grid tick ``tick``.

        The fix's E2E alive counter is protocol.e2e.counter_at(tick) (+1 per frame, so a
        robot can tell a burst of an earlier or later tick from the current one)."""
        pose = self.loc.measure(self.plant.state)
        c = counter_at(tick)
        for i, rid in enumerate(self.ids):
            # one burst per robot (one datagram on the fallback bus), the fix last: it
            # ends the burst for the robot (agents.feedback.Feedback.drain)
            burst = [cc.encoder_estimates(ax.node_id, ax.pos, ax.vel) for ax in self.robot_axes[i]]
            try:
                burst.append(cc.pose(rid, float(pose[i, 0]), float(pose[i, 1]),
                                     float(pose[i, 2]), c))
            except ProtocolError:
                self.counters["can_errors"] += 1
            self.send_many(self.buses[rid], burst)

    def send_heartbeats(self) -> None:
        for i, rid in enumerate(self.ids):
            bus = self.buses[rid]
            for ax in self.robot_axes[i]:
                self.send(bus, cc.heartbeat(ax.node_id, ax.error, ax.state))

    def publish_world(self, now: float) -> None:
        t = now - self.t0
        c, r, v = self.world.at(max(t, 0.0))
        self.world_seq += 1
        try:
            self.pub_world.put(Obstacles.from_arrays(self.world_seq, now, t, c, r, v).encode())
        except Exception:                     # a closing session must not stop the physics
            self.counters["zenoh_errors"] += 1

    def publish_truth(self, now: float) -> None:
        t = (self.t_phys - self.t0) if self.t_phys is not None else 0.0
        self.truth_seq += 1
        if self.t_phys is not None:
            self.stream_scene(t)
        checkpoint.save(self)                 # the world survives a plant restart (--resume)
        try:
            self.pub_truth.put(Truth(self.truth_seq, max(now, 0.0), t, tuple(self.ids),
                                     self.plant.state.tolist()).encode())
        except Exception:
            self.counters["zenoh_errors"] += 1

    # --- main loop -----------------------------------------------------------------------
    def run(self) -> None:
        clock = self.clock
        T = self.T
        self.token = declare_alive(self.session, keys.alive_plant_key(self.team))
        runtime.ready_line("plant")
        robot_keys = [keys.alive_robot_key(self.team, rid) for rid in self.ids]
        now = clock.now()
        tick = math.ceil(now / T)                       # integer index on the clock grid
        next_tick = tick * T
        next_hb = now
        next_world = math.inf if self.t0 is None else now      # resumed: t0 known
        next_truth = math.inf if self.t0 is None else now
        fds = list(self.fd_bus)
        if self.counters.get("resumed"):
            self.stream_status("resumed", "from the checkpoint")
        while not self.stop():
            nxt = min(next_tick, next_hb, next_world, next_truth)
            wait = clock.to_wall(nxt - clock.now())
            if wait > 0:
                try:
                    ready, _, _ = select.select(fds, [], [], wait)
                except InterruptedError:
                    ready = []
            else:
                ready = []
            now = clock.now()
            self.counters["wakes"] += 1
            if self.t0 is not None and self.t_phys is None and now >= self.t0:
                self.t_phys = self.t0
                self.start_record()
            if now >= next_tick:
                self.integrate_to_tick(tick)          # the state exactly at the tick
                self.sensor_lat.append(clock.to_wall(now - next_tick))
                self.sensor_clock.append(next_tick)
                self.send_sensors(tick)
                missed = int((now - next_tick) // T)
                if missed:
                    self.counters["sensor_late"] += missed
                tick += missed + 1
                next_tick = tick * T
            self.integrate_to(now)                    # old torques up to the arrival
            if ready:
                self.drain(ready, now)
            for ax in self.axes.values():
                if ax.check_watchdog(now):
                    self.counters["watchdog_trips"] += 1
            if now >= next_hb:
                self.send_heartbeats()
                next_hb += HEARTBEAT_PERIOD * max(1, math.ceil((now - next_hb) / HEARTBEAT_PERIOD + 1e-9))
            if self.t0 is None and self.alive.wait_all(robot_keys, timeout=0):
                margin = max(START_MARGIN_WALL * clock.speed, 5 * T)
                self.tick_base = math.ceil((now + margin) / T)
                self.t0 = self.tick_base * T
                next_world = now
                next_truth = now
                self.stream_status("started", f"t0 = {self.t0:.3f} on the clock")
            if self.t0 is not None:
                if now >= next_world:
                    self.publish_world(now)
                    next_world += WORLD_PERIOD * max(1, math.ceil((now - next_world) / WORLD_PERIOD + 1e-9))
                if now >= next_truth:
                    self.publish_truth(now)
                    next_truth += TRUTH_PERIOD * max(1, math.ceil((now - next_truth) / TRUTH_PERIOD + 1e-9))
            if self.to_stream:
                self.stream()

    # --- exit ------------------------------------------------------------------------------
    def timing(self) -> dict:
        lat = np.asarray(self.sensor_lat) * 1e3
        return {"process": "plant", "clock": self.clock.describe(), "rate_hz": self.rate,
                "physics_rate_hz": 1.0 / self.h, "t0": self.t0,
                "ticks_recorded": int(self.rec_k + 1),
                "sensor_latency_ms": runtime.percentiles(lat),
                "counters": {**self.counters, **(self.checkpoint_writer.counters()
                                                 if self.checkpoint_writer else {})},
                "rejects": self.rejects.snapshot(),
                "watchdog_trips_per_axis": {str(n): a.watchdog_trips for n, a in self.axes.items()}}

    def write_files(self) -> None:
        if self.out is None:
            return
        n = self.rec_k + 1
        runtime.atomic_save_npz(self.out / "plant.npz", ids=np.asarray(self.ids),
                                t=self.rec_t[:n], state=self.rec_state[:n], tau=self.rec_tau[:n],
                                sensor_latency_ms=np.asarray(self.sensor_lat) * 1e3,
                                sensor_clock=np.asarray(self.sensor_clock))
        runtime.atomic_write_json(self.out / "timing-plant.json", self.timing())

    def shutdown(self) -> None:
        try:
            if self.checkpoint_writer is not None:
                self.checkpoint_writer.close()
            if self.recorder is not None:
                try:
                    self.stream()
                    self.stream_status("stopped")
                finally:
                    self.recorder.close()
            self.write_files()
        finally:
            for ent in (self.token, self.alive):
                try:
                    if ent is not None:
                        (ent.close if hasattr(ent, "close") else ent.undeclare)()
                except Exception:
                    pass


def add_arguments(ap: argparse.ArgumentParser) -> None:
    runtime.add_common_args(ap)
    ap.add_argument("--resume", action="store_true",
                    help="restart: go on from <out>/plant-checkpoint.json (the world as the "
                    "killed plant left it) instead of the start poses; axes boot IDLE")


def run(args) -> int:
    """``formation plant``: ScenarioError / UsageError propagate (one line, exit 2)."""
    from protocol.errors import UsageError
    scn = load(args.scenario)
    if not args.speed > 0:
        raise UsageError("--speed must be > 0")
    if args.can_channel:
        raise UsageError("--can-channel is a robot option: the plant opens one channel per robot")
    stop = runtime.StopFlag().install()
    runtime.set_realtime(args.rt_priority, "plant")
    clock = runtime.make_clock(args)
    team = runtime.team_name(scn, args.team)
    buses = {}
    try:
        for r in scn.robots:
            buses[r.id] = runtime.open_can(args.can_interface, r.id, args.can_prefix,
                                           **runtime.can_options(args))
        session = runtime.open_zenoh_from_args(args)
    except Exception as e:
        for b in buses.values():
            b.shutdown()
        runtime.log("plant", f"error: cannot open buses/session: {e}")
        return 1
    proc = PlantProcess(scn, clock, buses, session, team, args.out, stop=stop)
    if args.resume and not checkpoint.restore(proc):
        runtime.log("plant", "--resume: no usable checkpoint, starting afresh")
    try:
        proc.run()
    finally:
        proc.shutdown()
        try:
            session.close()
        except Exception:
            pass
        for b in buses.values():
            b.shutdown()
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("plant", help="the plant process (physics, axes, localisation, world)")
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    from formation.program import main as program_main
    return program_main("plant", register_cli, argv)


if __name__ == "__main__":
    sys.exit(main())
