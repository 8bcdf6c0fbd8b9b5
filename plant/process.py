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
from pathlib import Path

import numpy as np

from formation import runtime
from formation.core.dynamics import Plant
from formation.core.params import RobotParams
from formation.core.world import World
from formation.scenario import ScenarioError, load
from plant import checkpoint
from plant.axis import Axis
from plant.can_io import CanIO
from plant.localisation import Localisation
from plant.physics import PhysicsGrid
from plant.publish import Publish
from protocol import can_codec as cc
from protocol.can_frames import SensorFrames
from protocol import keys
from protocol import records
from protocol.rejects import Rejects
from protocol.zenoh_config import AliveWatcher, declare_alive

HEARTBEAT_PERIOD = 0.1      # s (clock)
WORLD_PERIOD = 0.05
TRUTH_PERIOD = 0.1
START_MARGIN_WALL = 0.3     # wall s between picking t0 and t0


class PlantProcess(CanIO, PhysicsGrid, Publish):
    """The plant: CAN side (plant.can_io), physics grid (plant.physics), Zenoh and records
    (plant.publish) over one state; its event loop and exit here."""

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
        self._make_axes(scn)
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
        self._make_records(scn)

    def _make_axes(self, scn) -> None:
        """Two emulated axis nodes per robot, by node id and as (right, left) per robot."""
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
        # the sensor burst's frames, their nodes checked once (plant.can_io.send_sensors)
        self.sensor_frames = [SensorFrames(rid, (a_r.node_id, a_l.node_id))
                              for rid, (a_r, a_l) in zip(self.ids, self.robot_axes)]

    def _make_records(self, scn) -> None:
        """The truth per control tick (arrays for plant.npz), the checkpoint writer and the
        plant.mcap segment."""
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

    # --- main loop -----------------------------------------------------------------------
    def run(self) -> None:
        T = self.T
        self.token = declare_alive(self.session, keys.alive_plant_key(self.team))
        runtime.ready_line("plant")
        robot_keys = [keys.alive_robot_key(self.team, rid) for rid in self.ids]
        now = self.clock.now()
        tick = math.ceil(now / T)                       # integer index on the clock grid
        next_tick = tick * T
        next_hb = now
        next_world = math.inf if self.t0 is None else now      # resumed: t0 known
        next_truth = math.inf if self.t0 is None else now
        fds = list(self.fd_bus)
        if self.counters.get("resumed"):
            self.stream_status("resumed", "from the checkpoint")
        while not self.stop():
            ready = self.sleep(fds, min(next_tick, next_hb, next_world, next_truth))
            now = self.clock.now()
            self.counters["wakes"] += 1
            if self.t0 is not None and self.t_phys is None and now >= self.t0:
                self.t_phys = self.t0
                self.start_record()
            if now >= next_tick:
                tick = self.sensor_tick(tick, next_tick, now)
                next_tick = tick * T
            self.integrate_to(now)                    # old torques up to the arrival
            if ready:
                self.drain(ready, now)
            for ax in self.axes.values():
                if ax.check_watchdog(now):
                    self.counters["watchdog_trips"] += 1
            if now >= next_hb:
                self.send_heartbeats()
                next_hb = next_due(next_hb, now, HEARTBEAT_PERIOD)
            if self.t0 is None and self.alive.wait_all(robot_keys, timeout=0):
                self.pick_t0(now)
                next_world = now
                next_truth = now
            if self.t0 is not None:
                if now >= next_world:
                    self.publish_world(now)
                    next_world = next_due(next_world, now, WORLD_PERIOD)
                if now >= next_truth:
                    self.publish_truth(now)
                    next_truth = next_due(next_truth, now, TRUTH_PERIOD)
            if self.to_stream:
                self.stream()

    def sleep(self, fds, until: float) -> list:
        """Sleep in ``select`` on the CAN sockets until clock time ``until`` or a frame
        arrives; the sockets with frames."""
        wait = self.clock.to_wall(until - self.clock.now())
        if wait <= 0:
            return []
        try:
            ready, _, _ = select.select(fds, [], [], wait)
        except InterruptedError:
            ready = []
        return ready

    def sensor_tick(self, tick: int, at: float, now: float) -> int:
        """The sensor burst of clock-grid tick ``tick`` (due at clock time ``at``) from the
        state exactly at the tick; the index of the next tick (late ticks are skipped)."""
        self.integrate_to_tick(tick)          # the state exactly at the tick
        self.sensor_lat.append(self.clock.to_wall(now - at))
        self.sensor_clock.append(at)
        self.send_sensors(tick)
        missed = int((now - at) // self.T)
        if missed:
            self.counters["sensor_late"] += missed
        return tick + missed + 1

    def pick_t0(self, now: float) -> None:
        """Every robot is alive: the start is a control-tick boundary a little ahead."""
        margin = max(START_MARGIN_WALL * self.clock.speed, 5 * self.T)
        self.tick_base = math.ceil((now + margin) / self.T)
        self.t0 = self.tick_base * self.T
        self.stream_status("started", f"t0 = {self.t0:.3f} on the clock")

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


def next_due(due: float, now: float, period: float) -> float:
    """The next time of a periodic event due at ``due`` that ran at ``now`` (missed
    periods are skipped, not caught up)."""
    return due + period * max(1, math.ceil((now - due) / period + 1e-9))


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
        runtime.run_loop(proc.run, "plant")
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
