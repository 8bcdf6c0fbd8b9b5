"""Robot process: one robot's control core in a fixed-rate loop, fed by CAN and Zenoh.

    formation robot SCENARIO --id N [--speed X --epoch E --team T --connect EP --out DIR]

What the robot knows is only what reaches it: encoder estimates, heartbeats and its
localisation fix on its own CAN channel (``robot<N>``), its leader's and neighbours'
poses and the obstacle world on Zenoh.

Life cycle
----------
1. *arming* (agents/arming.py): arm both axes, declare the liveliness token
   ``alive/robot/<N>``, print ``READY robot N``, publish the pose from then on (so
   followers know their leader at t = 0).
2. the plant picks the start time t0 once every robot is alive; the robot learns it from
   the obstacle world (``stamp - t``) and runs :meth:`Robot.tick` on deadlines
   ``t0 + phase + k T`` (phase = a fraction of the period after the plant's sensor frames
   of tick k).
3. on SIGINT/SIGTERM, or a fatal axis error: zero torque and IDLE to both axes;
   ``timing-robot<N>.json`` (loop statistics, leader-pose age, counters) and
   ``robot<N>.npz`` (the per-tick record) are written at exit.

The tick: read -> update -> write, each step a part of its own
-------------------------------------------------------------
read     feedback (agents/feedback.py): the CAN channel drained, the fix's E2E check
         estimator (agents/estimator.py over formation/core/odometry.py): own state
         axis supervisor (agents/axes.py): fatal errors, re-arming, "axes not armed"
         leader input (agents/leader_input.py): link, leader estimate, liveliness
update   control (agents/control.py): the core's Agent.step, or the safe stop of a hold
write    command output (agents/command.py): the two torque frames
         pose exchange (agents/poses.py): our pose put, the subscriptions follow us
         recorder (agents/recorder.py), status (agents/status.py)
"""
from __future__ import annotations

import argparse
import copy
import gc
import math
import sys
import time
from pathlib import Path

import numpy as np

from agents import arming, faults
from agents.arming import ArmError, arm_limit  # noqa: F401 (the process's errors, tests)
from agents.axes import AxisSupervisor
from agents.command import CommandOutput
from agents.control import Control
from agents.estimator import estimate_own, quantised_filter
from agents.feedback import Feedback
from agents.leader_input import LeaderInput
from agents.loop import FixedRateLoop, LoopTiming
from agents.poses import PoseExchange
from agents.recorder import Recorder
from agents.status import StatusReporter, StatusSchedule
from formation import runtime
from formation.core.agent import State
from formation.core.obstacles import is_static, propagated_rows
from formation.core.odometry import OwnEstimate
from formation.core.params import RobotParams
from formation.scenario import ScenarioError, load
from protocol import keys, records
from protocol.fault_bus import FaultBus
from protocol.messages import Obstacles
from protocol.rejects import decode_or_reject
from protocol.zenoh_config import AliveWatcher

TWO_PI = 2.0 * math.pi
PHASE = 0.2                 # fraction of the period between the plant's sensor tick and ours
PHASE_STAGGER = 0.15        # extra phase per level of the leader chain (leaders tick first)
PHASE_MAX = 0.8
JOIN_TOLERANCE = 0.05       # m, rad off the scenario start: a restarted robot joins from there


class Robot:
    """One robot process's parts, wired; :meth:`tick` runs them in order."""

    def __init__(self, scn, robot_id: int, clock, bus, session, team: str,
                 out_dir: str | None, phase: float = PHASE, pose_gain: float = 0.02,
                 stop=None, stream: bool = True):
        self.scn, self.rid, self.clock, self.bus = scn, robot_id, clock, bus
        self.session, self.team = session, team
        self.spec = scn.robot_by_id(robot_id)
        self.out = Path(out_dir) if out_dir else None
        self.stop = stop or runtime.StopFlag()
        self.params = RobotParams.nominal(scn)
        self.rate = scn.control["rate_hz"]
        self.T = 1.0 / self.rate
        self.phase = phase * self.T
        self.counters = {"can_rx": 0, "can_tx": 0, "can_errors": 0, "pose_not_ok": 0,
                         "zenoh_errors": 0, "watchdog_rearms": 0, "hold_ticks": 0,
                         "leader_missing": 0, "pose_timeouts": 0, "stale_fix_ticks": 0,
                         "stale_encoder_ticks": 0, "old_bursts": 0, "rx_pose": 0, "rx_near": 0}
        self.rejects = faults.Rejects(f"robot{robot_id}")
        self.world: Obstacles | None = None
        self._rows_of, self._rows = None, None    # a static world sample and its rows
        self.t0: float | None = None
        self.mode, self.reason, self.exit_reason = "arming", "", "running"
        self.loop: FixedRateLoop | None = None
        self.loop_cpu = None
        self.token = None
        self.tick_base = 0                # the scenario's tick 0 on the clock grid
        self.schedule: StatusSchedule | None = None
        if isinstance(bus, FaultBus):
            bus.time_fn = lambda: None if self.t0 is None else self.clock.now() - self.t0
        # read -> update -> write, each part on its own (agents/<part>.py)
        self.feedback = Feedback(bus, robot_id, self.T, self.counters, self.rejects)
        self.filter = quantised_filter(scn.plant["pose_noise"], pose_gain)
        self.own = OwnEstimate(self.filter, self.params, self.rate, self.counters)
        self.output = CommandOutput(bus, robot_id, clock, self.counters)
        self.axes = AxisSupervisor(self.feedback, self.output, self.counters)
        self.control = Control(scn, robot_id, self.params, self.rate, self.counters)
        self.leader_id = self.spec.leader if self.spec.role == "follower" else None
        self.leader_watch = (AliveWatcher(session, keys.alive_robot_key(team, self.leader_id))
                             if self.leader_id is not None else None)
        self.leader = LeaderInput(scn, robot_id, self.rejects, self.counters, self.leader_watch,
                                  None if self.leader_id is None else
                                  keys.alive_robot_key(team, self.leader_id))
        agent = self.control.agent
        followers = (agent.follower_slots or ()) if agent.role == "leader" else ()
        self.exchange = PoseExchange(scn, robot_id, session, team, clock, self.counters,
                                     self.rejects, self.leader, followers)
        self.status = StatusReporter(robot_id, self.rate, clock,
                                     session.declare_publisher(keys.status_key(team, robot_id)),
                                     self.output, self.counters)
        self.recorder = Recorder(robot_id, scn.duration, self.rate, self.out, stream)
        # subscribe last: a sample may arrive at once, and its callback (on Zenoh's thread)
        # uses every part above
        self.exchange.subscribe(*self.spec.start[:2])
        self.sub_world = session.declare_subscriber(keys.obstacles_key(team), self._on_world)

    # what tests and tools read of the parts
    agent = property(lambda self: self.control.agent)
    poses = property(lambda self: self.exchange.poses)
    hood = property(lambda self: self.exchange.hood)
    sub_poses = property(lambda self: self.exchange.sub_poses)
    near_subs = property(lambda self: self.exchange.near_subs)

    def _on_world(self, sample) -> None:
        w = decode_or_reject(Obstacles.decode, sample.payload, self.rejects, "world")
        if w is None:
            self.counters["zenoh_errors"] += 1
            return
        self.world = w
        if self.t0 is None:
            self.t0 = round((w.stamp - w.t) / self.T) * self.T

    def publish_pose(self, now: float, own: State) -> None:
        self.exchange.publish(now, own, self.mode, self.control.agent.frame_out)

    # --- the tick: read -> update -> write ----------------------------------------------
    def tick(self, k: int, deadline: float) -> None:
        now, t = self.clock.now(), k * self.T
        # read: own feedback and state, the axes' health, the leader
        self.feedback.read(now)
        own = estimate_own(self.own, self.feedback.take(), t, self.tick_base + k)
        own = self.own.velocities(t, own)
        fatal = self.axes.supervise(now)
        if fatal is not None:
            self.mode, self.reason, self.exit_reason = "fault", fatal, "fault"
            self.stop.set()
            return
        hold = self.feedback.hold_reason(now) or self.axes.hold_reason()
        leader = self.leader.read(now, t, self.t0, self.T)
        if leader.newest is not None:
            self.recorder.leader_age(k, self.clock.to_wall(now - leader.newest.stamp))
        # update: the core's step, or the safe stop of a hold
        if hold is not None:
            out = self.control.hold(hold, own, self.own.fresh(t))
        else:
            out = self.control.step(t, own, leader, self.obstacles(t),
                                    self.exchange.neighbours_now(now),
                                    self.exchange.followers_heard(now))
        # write: torques, our pose, then the records and the status
        self.output.torque(out.tau_right, out.tau_left)
        self.own.commanded(out.tau_right, out.tau_left, t)
        self.mode, self.reason = out.mode, out.reason
        self.publish_pose(now, own)
        self.recorder.row(k, t, own, out)
        self.report(k, now, leader, out)

    def obstacles(self, t: float) -> list:
        """The world sample's obstacles at scenario time t, as the core's rows (a static
        world's rows built once per sample: most worlds do not move)."""
        w = self.world
        if self._rows_of is w:
            return self._rows
        rows = propagated_rows(w.centers, w.radii, w.velocities, t - w.t)
        if is_static(w.velocities):
            self._rows_of, self._rows = w, rows
        return rows

    def report(self, k: int, now: float, leader, out) -> None:
        """The tick's figures, status and records, after its frames and its pose are out."""
        if leader.newest is not None and self.mode in ("run", "done"):
            self.recorder.leader_e2e.append(
                self.clock.to_wall(self.output.torque_sent - leader.newest.stamp))
        if self.schedule.can(k):
            self.status.send_can(self.mode, self.reason, self.loop)
        if self.schedule.zenoh(k, self.mode, self.reason):
            self.publish_status(now)
        self.recorder.stream_tick(k, out.ferr, self.mode,
                                  self.loop.stats if self.loop is not None else None)

    def publish_status(self, now: float) -> None:
        self.status.publish(now, self.mode, self.reason, self.loop, self.all_counters())
        if self.loop is not None:
            self.stream_status(now)

    def stream_status(self, now: float) -> None:
        if self.t0 is None or now < self.t0:
            return
        stats = self.loop.stats if self.loop is not None else None
        self.recorder.stream_status(now - self.t0, self.mode, self.reason,
                                    stats.overruns if stats is not None else None,
                                    self.all_counters())

    def all_counters(self) -> dict[str, int]:
        """The loop's counters, per-kind rejects, leader link/estimate and CAN faults."""
        c = dict(self.counters)
        c["resumes"] = self.agent.resumes
        c.update(self.rejects.snapshot())
        c.update(self.leader.link.counters())
        if self.poses.resyncs:
            c["neighbour_resync"] = self.poses.resyncs
        if isinstance(self.bus, FaultBus):
            c.update({f"can_fault_{k}": v for k, v in self.bus.counts.items()})
        return c

    # --- phases -------------------------------------------------------------------------
    def arm_and_wait_start(self) -> bool:
        """Pre-start loop: arm, declare liveliness, wait for t0.  False if stopped."""
        return arming.arm_and_wait_start(self)

    def warm_up(self) -> None:
        """Run every code path of a tick once off the clock (lazy imports, first-call
        caches), on a throw-away copy of the agent."""
        own = State(*self.spec.start)
        obstacles = (np.array([[own.x + 50.0, own.y + 50.0]]), np.array([1.0]), np.zeros((1, 2)))
        leader = own if self.leader_id is not None else None
        try:
            ag = copy.deepcopy(self.agent)
            ag.step(0.0, own, leader, obstacles, np.zeros((1, 2)))
            ag.step(self.T, own, leader, obstacles, np.zeros((1, 2)))
        except Exception:
            pass
        stats = LoopTiming(self.T, self.clock.to_wall)
        stats.add(0.0, 0.0, 0.0)
        stats.add(self.T, self.T, self.T)
        stats.summary()
        runtime.percentiles([1.0, 2.0])
        self.publish_status(max(0.0, self.clock.now()))
        gc.collect()
        gc.freeze()                       # what exists now is never scanned again

    def run(self) -> None:
        """The main loop on the scenario's tick grid until stopped or a fatal axis error."""
        self.start()
        gc.disable()                      # no collector pauses inside ticks (collected in warm_up)
        cpu0 = time.thread_time()
        try:
            self.loop.run(self.tick, self.stop)
        finally:
            self.loop_cpu = time.thread_time() - cpu0     # the loop thread's own CPU
            gc.enable()
        if self.exit_reason == "running":
            self.exit_reason = "stopped"

    def start(self) -> None:
        """The loop on the grid t0 + phase + k T (a restart mid-run joins the running grid
        and starts its core from where it stands)."""
        clock = self.clock
        self.loop = loop = FixedRateLoop(clock, self.T, t0=self.t0, phase=self.phase)
        loop.k = 0                        # a late first tick runs late, then skips
        if clock.now() > loop.deadline(1):
            loop.start_at_or_after(clock.now())
        self.own.sample_t = None          # scenario time from here on
        self.mode = "run"
        self.exchange.recording = True
        self.tick_base = int(round(self.t0 / self.T))
        self.schedule = StatusSchedule(self.rid, self.rate, clock.speed)
        self.schedule.last = (self.mode, self.reason)
        if self.filter.initialised:
            x, y, th = self.filter.extrapolated(0.0)
            sx, sy, sth = self.spec.start
            if math.hypot(x - sx, y - sy) > JOIN_TOLERANCE or \
                    abs(math.remainder(th - sth, TWO_PI)) > JOIN_TOLERANCE:
                self.control.join_at((x, y, th))
                self.counters["joined_midrun"] = 1

    # --- exit -----------------------------------------------------------------------------
    def timing(self) -> dict:
        w = self.recorder.writer
        out = {"process": f"robot{self.rid}", "role": self.spec.role, "robot": self.rid,
               "clock": self.clock.describe(), "rate_hz": self.rate,
               "phase_ms": self.clock.to_wall(self.phase) * 1e3,
               "exit": self.exit_reason, "counters": self.all_counters(),
               "cpu_s": time.process_time(), "loop_cpu_s": self.loop_cpu,
               "records": None if w is None else {"messages": w.count, "file": w.path.name},
               "pose_rx": {s.value: n for s, n in self.feedback.pose_rx.counts.items()}}
        if self.loop is not None:
            out["loop"] = self.loop.stats.summary()
        if self.leader_id is not None:
            out["leader_pose_age_ms"] = runtime.percentiles(
                np.asarray(self.recorder.leader_ages) * 1e3)
        return out

    def write_files(self) -> None:
        if self.out is None:
            return
        ex = self.exchange
        rec = self.recorder.arrays(
            self.loop.stats if self.loop is not None else None,
            leader_rx_ages_ms=np.asarray(ex.leader_rx_ages) * 1e3,
            pose_puts=np.asarray(list(ex.pose_puts), dtype=float).reshape(-1, 2),
            leader_rx=np.asarray(list(ex.leader_rx), dtype=float).reshape(-1, 2))
        runtime.atomic_save_npz(self.out / f"robot{self.rid}.npz", **rec)
        runtime.atomic_write_json(self.out / f"timing-robot{self.rid}.json", self.timing())

    def close_records(self) -> None:
        if self.recorder.writer is None:
            return
        try:
            now = self.clock.now()
            ns = records.log_time(now - self.t0) if self.t0 is not None else 0
            self.recorder.stream_loop(ns, self.loop.stats if self.loop is not None else None)
            self.stream_status(now)
        finally:
            self.recorder.close()

    def shutdown(self) -> None:
        self.mode = "stopping"
        try:
            self.feedback.drain(self.clock.now())
            self.output.idle()
        except Exception:
            pass
        try:
            self.publish_status(self.clock.now())
        except Exception:
            pass
        try:
            self.close_records()
        except Exception as e:             # the records must not keep the axes armed
            runtime.log(f"robot{self.rid}", f"records: {e}")
        try:
            self.write_files()
        finally:
            for ent in (self.token, self.leader_watch, *self.sub_poses,
                        *self.near_subs.values(), self.sub_world):
                try:
                    if ent is None:
                        continue
                    (ent.close if hasattr(ent, "close") else ent.undeclare)()
                except Exception:
                    pass


def chain_depth(scn, robot_id: int) -> int:
    spec, depth = scn.robot_by_id(robot_id), 0
    while spec.role == "follower":
        spec, depth = scn.robot_by_id(spec.leader), depth + 1
    return depth


def default_phase(scn, robot_id: int) -> float:
    """Leaders tick first after the sensor frames, each follower level a bit later, so a
    follower uses its leader's pose of the same tick."""
    return min(PHASE_MAX, PHASE + PHASE_STAGGER * chain_depth(scn, robot_id))


def add_arguments(ap: argparse.ArgumentParser) -> None:
    runtime.add_common_args(ap)
    ap.add_argument("--id", type=int, required=True, help="robot id in the scenario")
    ap.add_argument("--phase", type=float, default=None,
                    help="tick offset after the plant's sensor frames, fraction of the period "
                    f"(default {PHASE} + {PHASE_STAGGER} per leader-chain level)")
    ap.add_argument("--no-records", action="store_true",
                    help="do not stream the records to <out>/robot<N>.mcap (benchmarks.record_cost)")
    ap.add_argument("--pose-gain", type=float, default=0.02,
                    help="complementary-filter gain of the localisation fix when [plant] "
                    "pose_noise > 0 (noise-free fixes: set-membership, gain 1 beyond the band)")


def run(args) -> int:
    """``formation robot``: ScenarioError / UsageError propagate (one line, exit 2)."""
    from protocol.errors import UsageError
    prog = f"robot{args.id}"
    scn = load(args.scenario)
    try:
        scn.robot_by_id(args.id)
    except KeyError:
        raise ScenarioError(f"{args.scenario}: robots: no robot with id {args.id}") from None
    if args.phase is None:
        args.phase = default_phase(scn, args.id)
    if not args.speed > 0 or not 0.0 <= args.phase < 1.0 or not 0.0 < args.pose_gain <= 1.0:
        raise UsageError("--speed must be > 0, --phase in [0, 1), --pose-gain in (0, 1]")
    stop = runtime.StopFlag().install()
    runtime.set_realtime(args.rt_priority, prog)
    sys.setswitchinterval(0.0005)         # zenoh callback threads give the GIL back fast
    clock = runtime.make_clock(args)
    team = runtime.team_name(scn, args.team)
    bus = runtime.open_can(args.can_interface, args.id, args.can_prefix, **runtime.can_options(args))
    bus = faults.wrap_bus(bus, scn, args.id)      # the scenario's [[can_faults]], if any
    try:
        session = runtime.open_zenoh_from_args(args)
    except BaseException:
        bus.shutdown()                    # a Zenoh option mistake stays a one-line error
        raise
    robot = Robot(scn, args.id, clock, bus, session, team, args.out, phase=args.phase,
                  pose_gain=args.pose_gain, stop=stop, stream=not args.no_records)
    rc = 0
    try:
        robot.warm_up()
        if robot.arm_and_wait_start():
            runtime.run_loop(robot.run, f"robot{args.id}")
        if robot.exit_reason == "fault":
            runtime.log(prog, f"fault: {robot.reason}")
            rc = 1
    except ArmError as e:
        runtime.log(prog, f"error: {e}")
        robot.exit_reason = "arm_failed"
        rc = 1
    finally:
        robot.shutdown()
        try:
            session.close()
        except Exception:
            pass
        bus.shutdown()
    return rc


def register_cli(sub) -> None:
    p = sub.add_parser("robot", help="one robot process (CAN + Zenoh)")
    add_arguments(p)
    p.set_defaults(func=run)


def main(argv=None) -> int:
    from formation.program import main as program_main
    return program_main("robot", register_cli, argv)


if __name__ == "__main__":
    sys.exit(main())
