"""Robot process: one robot's control core in a fixed-rate loop, fed by CAN and Zenoh.

    formation robot SCENARIO --id N [--speed X --epoch E --team T --connect EP --out DIR]

What the robot knows is only what reaches it: encoder estimates, heartbeats and its
localisation fix on its own CAN channel (``robot<N>``), its leader's and neighbours'
poses and the obstacle world on Zenoh.

Life cycle
----------
1. *arming* (pre-start loop at the control rate): wait for both axes' heartbeats, send
   Clear_Errors, Set_Controller_Mode(TORQUE, PASSTHROUGH), Set_Axis_State(CLOSED_LOOP),
   feed the watchdogs with zero torque until both heartbeats report CLOSED_LOOP without
   error; then declare the liveliness token ``alive/robot/<N>`` and print ``READY robot N``.
   The pose is published on Zenoh from here on (so followers know their leader at t = 0).
2. the plant picks the start time t0 once every robot is alive; the robot learns it from
   the obstacle world (``stamp - t``) and runs its main loop on deadlines
   ``t0 + phase + k T`` (phase = a fraction of the period after the plant's sensor frames
   of tick k): read the newest CAN feedback, estimate (odometry + fix), Agent.step, two
   Set_Input_Torque frames, one Zenoh pose put.
3. on SIGINT/SIGTERM, or a fault (estop, fatal axis error): zero torque and IDLE to both
   axes; files are written at exit: ``timing-robot<N>.json`` (loop statistics, leader-pose
   age, counters) and ``robot<N>.npz`` (the per-tick record, a derived copy for older
   tools and benchmarks).

Records are streamed while the loop runs (protocol.records): every tick's estimate,
reference and control message goes to ``robot<N>.mcap`` at the end of the tick (after
the torque frames and the pose put), loop-timing samples and ``/status`` as they come;
the file is flushed every FLUSH_EVERY wall s, so a SIGKILL loses at most that.  A
restarted robot writes the next segment (``robot<N>.1.mcap``).

A watchdog trip of an axis is re-armed (clear errors, closed loop) and counted; a stale
localisation fix (E2E timeout) holds the robot (zero torque) until fixes are back; a
follower whose leader's token is gone or whose leader pose is stale
(formation.core.leader_estimate) runs the core's controlled stop and rejoins after.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from agents import faults, runtime
from agents.estimator import NeighbourTable, neighbour_positions, quantised_filter
from agents.loop import FixedRateLoop, LoopTiming
from formation.core.agent import Agent, State
from formation.core.dynamics import body_velocity
from formation.core.leader_estimate import LeaderEstimate
from formation.core.neighbourhood import NEAR_EVERY, Neighbourhood
from formation.core.params import RobotParams
from formation.scenario import ScenarioError, load
from formation.core.planner import HEARD_WITHIN
from protocol import can_codec as cc
from protocol import keys
from protocol import records
from protocol.bus import send_burst
from protocol.e2e import E2EReceiver, E2EStatus, counter_age, next_counter
from protocol.fault_bus import FaultBus
from protocol.errors import ProtocolError
from protocol.messages import LoopStats, Obstacles, Pose, Status
from protocol.rejects import decode_or_reject
from protocol.zenoh_config import AliveWatcher, declare_alive

TWO_PI = 2.0 * math.pi
PHASE = 0.2                 # fraction of the period between the plant's sensor tick and ours
PHASE_STAGGER = 0.15        # extra phase per level of the leader chain (leaders tick first)
PHASE_MAX = 0.8
ARM_TIMEOUT = 10.0          # s to see heartbeats and a closed-loop confirmation (arm_limit)
ARM_RETRY = 0.5             # wall s between re-sent arming requests
POSE_TIMEOUT_TICKS = 10     # E2E timeout of the localisation fix, in control periods
# The fix's counter check tolerates as many lost frames as its timeout does (a jump of up
# to POSE_TIMEOUT_TICKS is OK; 11..14 are frames from the past, up to 4 back): loss is the
# timeout's job, the counter catches repeats and reordering.  A smaller max_delta would
# also throw away the first good fix after a short loss burst, so random loss would add
# up to the timeout's hold long before the timeout's own limit is lost.
POSE_MAX_DELTA = POSE_TIMEOUT_TICKS
FATAL_AXIS_ERRORS = cc.AXIS_ERROR_ESTOP_REQUESTED
HALTED_MODES = ("overload", "halted", "fault", "stopping")   # a leader does not wait for these
# a neighbour heard only on the near keys whose pose is this old and whose predicted place
# is outside the cells we subscribe to has left (or we have): not kept as a phantom
NEAR_STALE = 3.0 * NEAR_EVERY            # ticks
# FORMATION_POSES=all: every robot's pose at the full rate, as before issue 14 (benchmarks'
# before/after figure only)
POSES_ALL = "all"
ENCODER_JUMP = 0.5          # m or rad of wheel travel between two bursts: not motion, a reset
MODE_CODES = {"arming": 0, "run": 1, "hold": 2, "done": 3, "fault": 4, "stopping": 5,
              "overload": 6, "halted": 7}
CAN_MODE = {"arming": cc.MODE_WAITING, "run": cc.MODE_RUNNING, "hold": cc.MODE_WAITING,
            "done": cc.MODE_DONE, "fault": cc.MODE_FAULT, "stopping": cc.MODE_WAITING,
            "overload": cc.MODE_FAULT, "halted": cc.MODE_FAULT}


def arm_limit(clock) -> float:
    """Wall seconds the axes have to arm in: ARM_TIMEOUT, or ARM_TIMEOUT of the clock when
    that is longer (the plant's heartbeats come on its clock: every 2 s of wall time at
    0.05x, so a wall-time limit ran out before a slow clock armed)."""
    return max(ARM_TIMEOUT, clock.to_wall(ARM_TIMEOUT))


class ArmError(RuntimeError):
    pass


class Robot:
    def __init__(self, scn, robot_id: int, clock, bus, session, team: str,
                 out_dir: str | None, phase: float = PHASE, pose_gain: float = 0.02,
                 stop=None, stream: bool = True):
        self.scn = scn
        self.rid = robot_id
        self.spec = scn.robot_by_id(robot_id)
        self.clock = clock
        self.bus = bus
        self.session = session
        self.team = team
        self.out = Path(out_dir) if out_dir else None
        self.stop = stop or runtime.StopFlag()
        self.agent = Agent.from_scenario(scn, robot_id)
        self.params = RobotParams.nominal(scn)
        self.rate = scn.control["rate_hz"]
        self.T = 1.0 / self.rate
        self.phase = phase * self.T
        self.left, self.right = cc.axis_nodes(robot_id)
        self.nodes = (self.left, self.right)
        self.pose_id = cc.POSE_BASE_ID | robot_id
        self.leader_id = self.spec.leader if self.spec.role == "follower" else None

        # --- CAN feedback (written by drain_can) ---
        self.hb: dict[int, tuple[int, int, float]] = {}          # node -> (error, state, t)
        self.axis_ok: dict[int, bool] = {}      # node -> its last heartbeat: closed loop, no error
        self.pending: dict[int, tuple[float, float]] = {}        # node -> (pos, vel) this burst
        self.sample = None             # (right (pos, vel), left (pos, vel), fix, counter)
        self.sample_new = False
        self.enc_base: tuple[float, float] | None = None
        self.sample_t: float | None = None
        self.pose_rx = E2EReceiver(timeout=POSE_TIMEOUT_TICKS * self.T, max_delta=POSE_MAX_DELTA)
        self.filter = quantised_filter(scn.plant["pose_noise"], pose_gain)
        self.last_predict_t: float | None = None
        self.counters = {"can_rx": 0, "can_tx": 0, "can_errors": 0, "pose_not_ok": 0,
                         "zenoh_errors": 0, "watchdog_rearms": 0, "hold_ticks": 0,
                         "leader_missing": 0, "pose_timeouts": 0, "stale_fix_ticks": 0,
                         "stale_encoder_ticks": 0, "old_bursts": 0}

        # --- Zenoh ---
        # newest plausible pose per robot (each stream through the core's PoseGate: a
        # forged pose must not teleport a robot in the safety filter's view, issue 13)
        self.poses: NeighbourTable = NeighbourTable(scn)
        self.world: Obstacles | None = None
        self.t0: float | None = None
        # not delivered to our own subscriber of our own key (that one hears forgeries)
        self.pub_pose = _declare_remote_publisher(session, keys.pose_key(team, robot_id))
        self.pub_status = session.declare_publisher(keys.status_key(team, robot_id))
        # leader poses through the scenario's impaired [link] into the core's estimate
        self.rejects = faults.Rejects(f"robot{robot_id}")
        self.leader_link = faults.LeaderLink(scn, robot_id, scn.follower["staleness_limit"],
                                             scn.follower["prediction"], rejects=self.rejects)
        self.belief: LeaderEstimate = self.leader_link.belief
        self.safe_stop = faults.SafeStop(self.params, self.rate)
        self.vel_pred = faults.VelocityPredictor(self.params, self.rate)
        self.held = False                 # the last tick was a feedback hold (safe stop)
        self.held_rest = False            # ... and the safe stop had brought it to rest
        self.enc_t: float | None = None   # tick time of the newest encoder sample used
        self.can_rx_t: float | None = None    # clock time of the newest frame of our axes/fix
        self.pose_bad: str | None = None      # last non-OK E2E status of the fix (since OK)
        # the fix's timeout counts our own executed ticks too (as AUTOSAR's E2E check counts
        # its cycles): after a stall of this process (or of the whole machine) the first
        # tick must not call the feedback silent before the plant's frames had a tick to come
        self.fix_seen = False
        self.ticks_without_fix = 0
        if isinstance(bus, FaultBus):
            bus.time_fn = lambda: None if self.t0 is None else self.clock.now() - self.t0
        self.leader_watch = (AliveWatcher(session, keys.alive_robot_key(team, self.leader_id))
                             if self.leader_id is not None else None)
        self.token = None
        self.seq = 0
        self.status_seq = 0
        self.can_counter = 0
        self.mode = "arming"
        self.reason = ""

        # --- per-tick record (scenario ticks k >= 0) ---
        n = int(math.ceil(scn.duration * self.rate)) + 2
        self.n_rec = n
        self.rec = {name: np.full(n, np.nan) for name in (
            "t", "x_ref", "y_ref", "theta_ref", "v_ref", "w_ref", "tau_right", "tau_left",
            "s1", "s2", "x_est", "y_est", "theta_est", "v_est", "w_est", "leader_age",
            "done", "mode")}
        self.leader_ages: list[float] = []
        # benchmark figures: leader publish -> our receive, leader tick -> our torque frame
        self.leader_rx_ages: list[float] = []
        self.leader_e2e: list[float] = []
        self.torque_sent = math.nan
        self.pose_puts: list[tuple[int, float]] = []      # (seq, clock) of our pose puts
        self.leader_rx: list[tuple[int, float]] = []      # (seq, clock) our leader's poses arrived
        self.loop: FixedRateLoop | None = None
        self.exit_reason = "running"
        self.recorder = None
        self.loop_cpu = None
        self.loop_sent = 0                # loop samples already in the stream
        if self.out is not None and stream:
            topics = {t: sch for t, sch in records.robot_topics(robot_id).items()
                      if not t.endswith("/pose")}            # the true pose is the plant's
            topics["/status"] = records.GLOBAL_TOPICS["/status"]
            self.recorder = records.open_segment(self.out, f"robot{robot_id}", topics,
                                                 metadata={"process": f"robot{robot_id}"})
            self.topic = {n: f"/robot{robot_id}/{n}" for n in ("estimate", "reference",
                                                              "control", "loop")}
        self.slot = (None if self.leader_id is None else
                     (self.spec.separation, self.spec.bearing,
                      float(scn.robot.get("castor_offset", 0.0))))
        # --- who we hear (issue 14, formation.core.neighbourhood): our leader, a leader's
        # direct followers (it waits for them) and our own key (anything there is forged)
        # at the full rate on robot/<id>/pose; everybody else on the near keys of the
        # cells around us, every NEAR_EVERY-th tick
        self.full_ids = {robot_id}
        if self.leader_id is not None:
            self.full_ids.add(self.leader_id)
        if self.agent.role == "leader":
            self.full_ids.update(self.agent.follower_slots or ())
        self.all_poses = os.environ.get("FORMATION_POSES", "") == POSES_ALL
        self.hood = None if self.all_poses else Neighbourhood.for_scenario(scn)
        self.near_subs: dict = {}
        self.near_cell = None
        self.near_key = None
        self.near_count = robot_id % NEAR_EVERY       # robots' near puts on different ticks
        self.near_stale = NEAR_STALE * self.T
        self.counters["rx_pose"] = 0                  # samples that reached our callbacks
        self.counters["rx_near"] = 0
        # subscribe last: a sample may arrive at once, and its callback (on Zenoh's thread)
        # uses the state above (a pose in the middle of __init__ once hit a missing attribute)
        if self.all_poses:
            self.sub_poses = [session.declare_subscriber(keys.all_poses_key(team), self._on_pose)]
        else:
            self.sub_poses = [session.declare_subscriber(keys.pose_key(team, rid), self._on_pose)
                              for rid in sorted(self.full_ids)]
            self.update_neighbourhood(*self.spec.start[:2])
        self.sub_world = session.declare_subscriber(keys.obstacles_key(team), self._on_world)

    # --- Zenoh callbacks (zenoh threads) ------------------------------------------------
    def _on_pose(self, sample) -> None:
        self.counters["rx_pose"] += 1
        try:
            p = Pose.decode(sample.payload)
            if keys.robot_id_from_key(sample.key_expr) != p.robot_id:
                raise ProtocolError(f"pose of robot {p.robot_id} on key {sample.key_expr}",
                                    "id_mismatch")
        except ProtocolError as e:
            self.counters["zenoh_errors"] += 1
            self.rejects.reject("pose", e.kind, str(e))
            return
        if p.robot_id != self.rid:
            now = self.clock.now()
            fresh = self.poses.offer(p, now, self.rejects)
            if p.robot_id == self.leader_id:
                # every leader pose goes to the link; the core's leader estimate gates it
                self.leader_link.offer(p, now)
                if fresh and self.loop is not None:
                    self.leader_rx_ages.append(self.clock.to_wall(now - p.stamp))
                    self.leader_rx.append((p.seq, now))

    def _on_near(self, sample) -> None:
        """A decimated pose on a cell around us: for the neighbour table only (the ones we
        hear at the full rate are skipped before decoding)."""
        self.counters["rx_near"] += 1
        try:
            rid = keys.robot_id_from_key(sample.key_expr)
            if rid in self.full_ids:
                return
            p = Pose.decode(sample.payload)
            if rid != p.robot_id:
                raise ProtocolError(f"pose of robot {p.robot_id} on key {sample.key_expr}",
                                    "id_mismatch")
        except ProtocolError as e:
            self.counters["zenoh_errors"] += 1
            self.rejects.reject("pose", e.kind, str(e))
            return
        self.poses.offer(p, self.clock.now(), self.rejects)

    def update_neighbourhood(self, x: float, y: float) -> None:
        """Subscribe to the cells that came within the rule's square, then drop the ones
        that left it (so there is no instant without the cells we need)."""
        added, removed = self.hood.update(x, y)
        for cell in sorted(added):
            try:
                self.near_subs[cell] = self.session.declare_subscriber(
                    keys.near_cell_key(self.team, *cell), self._on_near)
            except Exception:
                self.counters["zenoh_errors"] += 1
                self.hood.cells = self.hood.cells - {cell}
                self.hood._bounds = None            # try again next tick
        for cell in removed:
            sub = self.near_subs.pop(cell, None)
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception:
                    pass
        if added or removed:
            self.counters["near_resubscribes"] = self.counters.get("near_resubscribes", 0) + 1

    def neighbours_now(self, now: float):
        """(K, 2) positions of the other robots now for the safety filter; a neighbour
        heard only on the near keys that is stale and predicted outside our cells is
        forgotten (it left; its pose gate stays, so it is checked as before on return)."""
        with self.poses.lock:
            others = [p for rid, p in self.poses.items() if rid != self.rid]
        pts = neighbour_positions(others, now)
        hood = self.hood
        if hood is not None:
            gone = [p.robot_id for i, p in enumerate(others)
                    if p.robot_id not in self.full_ids and now - p.stamp > self.near_stale
                    and not hood.covers(pts[i, 0], pts[i, 1])]
            if gone:
                with self.poses.lock:
                    for rid in gone:
                        self.poses.pop(rid, None)
                self.counters["near_forgotten"] = self.counters.get("near_forgotten", 0) + len(gone)
                keep = [i for i, p in enumerate(others) if p.robot_id not in gone]
                pts = pts[keep]
        return pts

    def _on_world(self, sample) -> None:
        w = decode_or_reject(Obstacles.decode, sample.payload, self.rejects, "world")
        if w is None:
            self.counters["zenoh_errors"] += 1
            return
        self.world = w
        if self.t0 is None:
            self.t0 = round((w.stamp - w.t) / self.T) * self.T

    # --- CAN ------------------------------------------------------------------------------
    def send(self, msg) -> None:
        self.send_many((msg,))

    def drain_can(self, now: float) -> None:
        bus = self.bus
        while True:
            msg = bus.recv(0.0)
            if msg is None:
                return
            self.counters["can_rx"] += 1
            try:
                if msg.arbitration_id == self.pose_id:
                    # the fix ends the plant's sensor burst of one tick: commit the
                    # burst's encoder estimates together with it (never mix two ticks)
                    status, _, _, sig = cc.decode_e2e(msg, self.pose_rx, now)
                    self.can_rx_t = now
                    pend = self.pending
                    if status is E2EStatus.OK:
                        fix = (sig["x"], sig["y"], sig["theta"])
                        counter = int(sig["counter"])
                        self.pose_bad = None
                        self.fix_seen = True
                    else:
                        self.counters["pose_not_ok"] += 1
                        self.rejects.reject("fix", status.value, f"localisation fix {status.value}")
                        self.pose_bad = status.value
                        fix, counter = None, None
                    if self.left in pend and self.right in pend:
                        self.sample = (pend[self.right], pend[self.left], fix, counter)
                        self.sample_new = True
                    elif fix is not None:
                        self.sample = (None, None, fix, counter)
                        self.sample_new = True
                    pend.clear()
                    continue
                name, node, sig = cc.decode(msg)
            except ProtocolError as e:
                self.counters["can_errors"] += 1
                self.rejects.reject("can", e.kind, str(e))
                continue
            if node not in self.nodes:
                continue
            self.can_rx_t = now
            if name == cc.NAME_ENCODER_ESTIMATES:
                self.pending[node] = (sig["pos_estimate"], sig["vel_estimate"])
            elif name == cc.NAME_HEARTBEAT:
                err, state = int(sig["axis_error"]), int(sig["axis_state"])
                self.hb[node] = (err, state, now)
                self.axis_ok[node] = err == 0 and state == cc.AXIS_STATE_CLOSED_LOOP_CONTROL

    def send_many(self, msgs) -> None:
        try:
            send_burst(self.bus, msgs)
            self.counters["can_tx"] += len(msgs)
        except Exception:            # a full/closed bus must not kill the loop
            self.counters["can_errors"] += 1

    def send_torque(self, tau_right: float, tau_left: float) -> None:
        """Set_Input_Torque to both axes, as one burst (one datagram on the fallback bus)."""
        self.send_many((cc.set_input_torque(self.right, cc.wheel_to_axis("right", tau_right)),
                        cc.set_input_torque(self.left, cc.wheel_to_axis("left", tau_left))))
        self.torque_sent = self.clock.now()

    def send_arm(self) -> None:
        for node in self.nodes:
            self.send(cc.clear_errors(node))
            self.send(cc.set_controller_mode(node, cc.CONTROL_MODE_TORQUE_CONTROL,
                                             cc.INPUT_MODE_PASSTHROUGH))
            self.send(cc.set_axis_state(node, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))

    def send_idle(self) -> None:
        self.send_torque(0.0, 0.0)
        for node in self.nodes:
            self.send(cc.set_axis_state(node, cc.AXIS_STATE_IDLE))

    def armed(self, since: float) -> bool:
        return all(n in self.hb and self.hb[n][2] > since and self.hb[n][0] == 0
                   and self.hb[n][1] == cc.AXIS_STATE_CLOSED_LOOP_CONTROL for n in self.nodes)

    # --- estimation -----------------------------------------------------------------------
    def estimate(self, t: float, tick_index: int | None = None) -> State:
        """Own state at tick time t.

        Odometry from the encoder positions (exact wheel travel since the last sample),
        then the localisation fix of the same sensor burst.  With ``tick_index`` (this
        tick's index on the clock grid) the fix's alive counter tells how many ticks old
        the burst is (the plant sends a tick's encoder estimates, then its fix); an old
        burst is extrapolated to t at its v, w, and so is the estimate when no burst came
        (counted as stale)."""
        f = self.filter
        if self.sample_new:
            self.sample_new = False
            right, left, fix, counter = self.sample
            age = 0
            if counter is not None and tick_index is not None and f.initialised:
                # ticks the burst is older than this tick (negative: this tick runs late
                # and already sees the next tick's burst)
                age = counter_age(counter, tick_index)
            if age:
                self.counters["old_bursts"] += 1
            if right is not None:
                pr = cc.axis_to_wheel("right", right[0]) * TWO_PI
                pl = cc.axis_to_wheel("left", left[0]) * TWO_PI
                v, w = body_velocity(cc.axis_to_wheel("right", right[1]) * TWO_PI,
                                     cc.axis_to_wheel("left", left[1]) * TWO_PI, self.params)
                if self.enc_base is not None:
                    ds, dth = body_velocity(pr - self.enc_base[0], pl - self.enc_base[1],
                                            self.params)
                    if abs(ds) > ENCODER_JUMP or abs(dth) > ENCODER_JUMP:
                        # the counts restarted (a rebooted axis, e.g. a restarted plant):
                        # re-base the odometry here, the fixes place the robot
                        self.counters["encoder_jumps"] = self.counters.get("encoder_jumps", 0) + 1
                        f.v, f.w = v, w
                    else:
                        f.advance(ds, dth, v, w)
                else:
                    f.v, f.w = v, w
                self.enc_base = (pr, pl)
                self.enc_t = t
            else:
                self.counters["stale_encoder_ticks"] += 1
            if fix is not None:
                f.correct(*fix)
            self.sample_t = t - age * self.T
        else:
            self.counters["stale_fix_ticks"] += 1
        lag = t - self.sample_t if self.sample_t is not None else 0.0
        if self.vel_pred.stale >= 2 and lag > 0.0:
            # no encoders for a while (feedback silent, the robot braking): the mean of the
            # last measured and the torque-predicted (v, w), exact for a constant
            # deceleration; at the last measured speed the pose ran on and snapped back
            # when the fixes returned
            v_p, w_p = self.vel_pred.at(t)
            x, y, th = f.extrapolated(lag, 0.5 * (f.v + v_p), 0.5 * (f.w + w_p))
        else:
            x, y, th = f.extrapolated(lag)
        return State(x, y, th, f.v, f.w)

    def followers_heard(self, now: float) -> dict[int, State] | None:
        """A leader's direct followers it hears from and that are running (their newest
        pose at most HEARD_WITHIN old, not halted): the ones it waits for if they fall
        behind (formation.core.planner).  A dead or frozen follower is not waited for."""
        slots = self.agent.follower_slots
        if not slots or self.agent.role != "leader":
            return None
        out = {}
        for rid in slots:
            p = self.poses.get(rid)
            if p is not None and now - p.stamp <= HEARD_WITHIN and p.mode not in HALTED_MODES:
                out[rid] = State(p.x, p.y, p.theta, p.v, p.w)
        return out

    def publish_pose(self, now: float, own: State) -> None:
        # seq: the clock-grid tick index of the put (at least +1), so it stays monotone
        # across a restart of this process: a follower's leader estimate drops a seq not
        # newer than the newest, so a restarted leader counting from 1 again would be
        # ignored until it passed its old self
        self.seq = max(self.seq + 1, math.floor(now / self.T))
        if self.loop is not None:
            self.pose_puts.append((self.seq, self.clock.now()))
        try:
            payload = Pose(self.rid, self.seq, now, own.x, own.y, own.theta,
                           own.v, own.w, self.mode).encode()
            self.pub_pose.put(payload)
        except Exception:
            self.counters["zenoh_errors"] += 1
            return
        hood = self.hood
        if hood is None:
            return
        self.update_neighbourhood(own.x, own.y)
        self.near_count -= 1
        if self.near_count <= 0:
            self.near_count = NEAR_EVERY
            cell = hood.cell_of(own.x, own.y)
            if cell != self.near_cell:
                self.near_cell, self.near_key = cell, keys.near_key(self.team, self.rid, *cell)
            try:
                self.session.put(self.near_key, payload, allowed_destination=_REMOTE)
            except Exception:
                self.counters["zenoh_errors"] += 1

    def publish_status(self, now: float) -> None:
        self.status_seq += 1
        st = LoopStats()
        if self.loop is not None and self.loop.stats.n:
            s = self.loop.stats.summary(last=int(self.rate * 2))
            st = LoopStats(ticks=s["ticks"], overruns=s["overruns"],
                           jitter_p50=s["jitter_ms"]["p50"] / 1e3,
                           jitter_p99=s["jitter_ms"]["p99"] / 1e3,
                           jitter_max=s["jitter_ms"]["max"] / 1e3,
                           exec_p50=s["exec_ms"]["p50"] / 1e3, exec_p99=s["exec_ms"]["p99"] / 1e3,
                           exec_max=s["exec_ms"]["max"] / 1e3)
        try:
            self.pub_status.put(Status(self.rid, self.status_seq, max(now, 0.0), self.mode,
                                       self.reason[:200], st, self.all_counters()).encode())
        except Exception:
            self.counters["zenoh_errors"] += 1
        if self.loop is not None:
            self.stream_status(now)

    def all_counters(self) -> dict[str, int]:
        """The loop's counters, per-kind rejects, leader link/estimate and CAN faults."""
        c = dict(self.counters)
        c["resumes"] = self.agent.resumes
        c.update(self.rejects.snapshot())
        c.update(self.leader_link.counters())
        if self.poses.resyncs:
            c["neighbour_resync"] = self.poses.resyncs
        if isinstance(self.bus, FaultBus):
            c.update({f"can_fault_{k}": v for k, v in self.bus.counts.items()})
        return c

    def hold_reason(self, now: float) -> str:
        """Why the fix is missing: nothing at all from the plant, frames failing E2E, or late."""
        timeout = self.pose_rx.timeout
        if self.can_rx_t is None or now - self.can_rx_t > timeout:
            return "feedback silent"
        if self.pose_bad is not None:
            return f"pose e2e {self.pose_bad}"
        return "pose timeout"

    def send_can_status(self, done: bool) -> None:
        self.can_counter = next_counter(self.can_counter)
        stats = self.loop.stats if self.loop is not None else None
        exec_s = 0.0
        if stats is not None and stats.n:
            exec_s = min(0.65535, self.clock.to_wall(float(stats._exec[stats.n - 1])))
        try:
            self.send(cc.robot_status(
                self.rid, CAN_MODE.get(self.mode, cc.MODE_WAITING), self.can_counter, done=done,
                leader_timeout=self.mode == "hold" and self.reason.startswith("leader"),
                pose_timeout=self.mode == "hold" and self.reason.startswith(("pose", "feedback")),
                axis_fault=self.mode == "fault", loop_time=exec_s,
                overruns=min(65535, stats.overruns if stats else 0)))
        except ProtocolError:
            self.counters["can_errors"] += 1

    # --- phases -------------------------------------------------------------------------
    def arm_and_wait_start(self) -> bool:
        """Pre-start loop: arm, declare liveliness, wait for t0.  False if stopped."""
        clock = self.clock
        t_begin = time.monotonic()
        limit = arm_limit(clock)
        phase = {"state": "wait_hb", "sent": -math.inf, "sent_wall": 0.0}

        def tick(k, deadline):
            now = clock.now()
            self.drain_can(now)
            st = phase["state"]
            if st == "wait_hb":
                if all(n in self.hb for n in self.nodes):
                    self.send_arm()
                    phase.update(state="arming", sent=now, sent_wall=time.monotonic())
            elif st == "arming":
                self.send_torque(0.0, 0.0)
                if self.armed(phase["sent"]):
                    phase["state"] = "armed"
                    self.token = declare_alive(self.session, keys.alive_robot_key(self.team, self.rid))
                    runtime.ready_line(f"robot {self.rid}")
                elif time.monotonic() - phase["sent_wall"] > ARM_RETRY:
                    self.send_arm()
                    phase.update(sent=now, sent_wall=time.monotonic())
            else:
                self.send_torque(0.0, 0.0)
                own = self.estimate(deadline)
                if self.filter.initialised:
                    self.publish_pose(now, own)
            if phase["state"] != "armed" and time.monotonic() - t_begin > limit:
                missing = [n for n in self.nodes if n not in self.hb]
                raise ArmError(f"axes not armed within {limit:.0f} s "
                               f"(no heartbeat from nodes {missing})" if missing else
                               f"axes not armed within {limit:.0f} s (heartbeats: {self.hb})")

        def done() -> bool:
            if self.stop():
                return True
            return (phase["state"] == "armed" and self.t0 is not None
                    and self.filter.initialised          # a restart mid-run knows where it is
                    and clock.now() >= self.t0 + self.phase - self.T)

        FixedRateLoop(clock, self.T, t0=clock.now()).run(tick, done)
        return not self.stop()

    def warm_up(self) -> None:
        """Run every code path of a tick once off the clock (lazy imports, first-call
        caches), on a throw-away copy of the agent."""
        import copy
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
        import gc
        gc.collect()
        gc.freeze()                       # what exists now is never scanned again

    def run(self) -> None:
        import gc
        clock = self.clock
        gc.disable()                      # no collector pauses inside ticks (collected in warm_up)
        self.loop = loop = FixedRateLoop(clock, self.T, t0=self.t0, phase=self.phase)
        loop.k = 0                        # a late first tick runs late, then skips
        if clock.now() > loop.deadline(1):    # restarted mid-run: join the running grid
            loop.start_at_or_after(clock.now())
        self.sample_t = None              # scenario time from here on
        self.mode = "run"
        status_every = max(1, int(round(self.rate * clock.speed)))      # ~1 wall second
        can_status_every = max(1, int(round(self.rate / 10)))
        # each robot on its own tick of the second (and of the CAN status period): the
        # status publications of all processes must not land on one tick of two CPUs
        status_slot = (self.rid * 37) % status_every
        can_status_slot = self.rid % can_status_every
        last_mode = self.mode
        T = self.T
        leader_id = self.leader_id
        leader_key = keys.alive_robot_key(self.team, leader_id) if leader_id is not None else None
        rec = self.rec
        tick_base = int(round(self.t0 / T))
        if self.filter.initialised:       # restarted mid-run: join from where we stand
            x, y, th = self.filter.extrapolated(0.0)
            sx, sy, sth = self.spec.start
            if math.hypot(x - sx, y - sy) > 0.05 or abs(math.remainder(th - sth, TWO_PI)) > 0.05:
                self.agent = faults.agent_at(self.scn, self.rid, (x, y, th), self.agent)
                self.counters["joined_midrun"] = 1
        last_reason = self.reason

        def tick(k, deadline):
            nonlocal last_mode, last_reason
            now = clock.now()
            self.drain_can(now)
            self.ticks_without_fix = 0 if self.fix_seen else self.ticks_without_fix + 1
            self.fix_seen = False
            t = k * T
            own = self.estimate(t, tick_base + k)
            if self.enc_t == t:
                self.vel_pred.measured(own.v, own.w, self.sample_t)
            elif self.vel_pred.stale >= 2:    # no encoder sample for 2+ ticks: (v, w) from
                v_p, w_p = self.vel_pred.at(t)          # the torques sent since the last one
                own = own._replace(v=v_p, w=w_p)
            # --- health ---
            hold = None
            for node in self.nodes:
                hb = self.hb.get(node)
                if hb is None:
                    continue
                err, state, _ = hb
                if err & FATAL_AXIS_ERRORS:
                    self.mode, self.reason = "fault", f"axis {node} error 0x{err:08X}"
                    self.stop.set()
                    self.exit_reason = "fault"
                    return
                if err & cc.AXIS_ERROR_WATCHDOG_TIMER_EXPIRED or state != cc.AXIS_STATE_CLOSED_LOOP_CONTROL:
                    # re-arm (once per heartbeat): clear errors, closed loop again
                    self.counters["watchdog_rearms"] += 1
                    self.send(cc.clear_errors(node))
                    self.send(cc.set_controller_mode(node, cc.CONTROL_MODE_TORQUE_CONTROL,
                                                     cc.INPUT_MODE_PASSTHROUGH))
                    self.send(cc.set_axis_state(node, cc.AXIS_STATE_CLOSED_LOOP_CONTROL))
                    self.hb[node] = (0, cc.AXIS_STATE_CLOSED_LOOP_CONTROL, now)
            if self.ticks_without_fix >= POSE_TIMEOUT_TICKS and \
                    self.pose_rx.check(now) is E2EStatus.TIMEOUT:
                hold = self.hold_reason(now)
            elif not all(self.axis_ok.get(n, False) for n in self.nodes):
                # the axes do not apply our torques (tripped, re-arming): stepping the
                # controller on would wind up its surface against a robot that brakes
                hold = "axes not armed"
            leader = None
            leader_why = ""
            lp = None
            ferr = math.nan
            if leader_id is not None:
                # the leader's poses (each its estimate at its tick) through the link into
                # the core's leader estimate (seq order, prediction to our tick, staleness)
                self.leader_link.update(now, self.t0, T)
                lp = self.leader_link.newest
                if lp is not None:
                    age = now - lp.stamp
                    self.leader_ages.append(clock.to_wall(age))
                    if k < self.n_rec:
                        rec["leader_age"][k] = clock.to_wall(age)
                if not self.leader_watch.is_alive(leader_key):
                    leader_why = "leader lost (liveliness)"
                else:
                    leader = self.belief.estimate(t)
                    if leader is None:
                        leader_why = ("leader stale" if self.belief.state is not None
                                      else "leader pose missing")
                if leader is None:
                    self.counters["leader_missing"] += 1
            if hold is not None:
                # own feedback gone or failing E2E: brake to rest on the nominal model
                # (measured v, w while the encoders still report), zero torque at rest
                self.counters["hold_ticks"] += 1
                if not self.held:
                    self.safe_stop.start(own.v, own.w)
                    self.held = True
                fresh = self.enc_t == t
                tr, tl, self.held_rest = self.safe_stop.step(own.v if fresh else None,
                                                             own.w if fresh else None)
                self.mode, self.reason = "hold", hold
                self.send_torque(tr, tl)
                self.vel_pred.commanded(tr, tl, t)
                self.publish_pose(now, own)
                if k < self.n_rec:
                    rec["t"][k] = t
                    rec["tau_right"][k], rec["tau_left"][k] = tr, tl
                    rec["mode"][k] = MODE_CODES["hold"]
            else:
                if self.held:                 # back from a feedback hold
                    self.held = False
                    if self.held_rest:        # braked to rest (it may have moved unseen, e.g.
                        # coasted while the plant was down): the core starts from here at rest
                        old = self.agent
                        self.agent = faults.agent_at(self.scn, self.rid, (own.x, own.y, own.theta), old)
                        self.agent.resumes = old.resumes
                        if old.halted is not None:    # a halt is for the rest of the run
                            self.agent.halt(old.halted, own)
                        self.counters["reseeds"] = self.counters.get("reseeds", 0) + 1
                    else:                     # the reference and the surface restart from
                        self.agent.resume(own)    # where the brake left the robot
                        self.agent.last_t = t - T
                w_ = self.world
                dtw = t - w_.t
                obstacles = (np.asarray(w_.centers, float).reshape(-1, 2)
                             + np.asarray(w_.velocities, float).reshape(-1, 2) * dtw,
                             np.asarray(w_.radii, float), np.asarray(w_.velocities, float).reshape(-1, 2))
                neighbours = self.neighbours_now(now)
                cmd = self.agent.step(t, own, leader, obstacles, neighbours,
                                      self.followers_heard(now))
                if leader is not None:        # our own view of our slot error (eq. 22)
                    sep, psi, d = self.slot
                    ferr = math.hypot(own.x - leader.x + d * math.cos(leader.theta)
                                      - sep * math.cos(psi + leader.theta),
                                      own.y - leader.y + d * math.sin(leader.theta)
                                      - sep * math.sin(psi + leader.theta))
                self.send_torque(cmd.tau_right, cmd.tau_left)
                self.vel_pred.commanded(cmd.tau_right, cmd.tau_left, t)
                # a follower without a usable leader runs the core's controlled stop
                self.mode = "done" if cmd.done else ("hold" if leader_why else "run")
                self.reason = leader_why
                if self.agent.halted is not None:     # envelope or overload: braking for good
                    halted = self.agent.halted
                    self.mode = "overload" if halted.startswith("overload") else "halted"
                    if not self.counters.get("halts"):
                        self.counters["halts"] = 1
                        runtime.log(f"robot{self.rid}", f"controlled stop: {halted}")
                    self.reason = halted
                self.publish_pose(now, own)
                if k < self.n_rec:
                    r = cmd.ref
                    rec["t"][k] = t
                    rec["x_ref"][k], rec["y_ref"][k], rec["theta_ref"][k] = r.x, r.y, r.theta
                    rec["v_ref"][k], rec["w_ref"][k] = r.v, r.w
                    rec["tau_right"][k], rec["tau_left"][k] = cmd.tau_right, cmd.tau_left
                    rec["s1"][k], rec["s2"][k] = cmd.s1, cmd.s2
                    rec["done"][k] = float(cmd.done)
                    rec["mode"][k] = MODE_CODES[self.mode]
            if k < self.n_rec:
                rec["x_est"][k], rec["y_est"][k], rec["theta_est"][k] = own.x, own.y, own.theta
                rec["v_est"][k], rec["w_est"][k] = own.v, own.w
            if leader_id is not None and lp is not None and self.mode in ("run", "done"):
                self.leader_e2e.append(clock.to_wall(self.torque_sent - lp.stamp))
            if k % can_status_every == can_status_slot:
                self.send_can_status(self.mode == "done")
            if k % status_every == status_slot or k == 0 or self.mode != last_mode \
                    or self.reason != last_reason:
                self.publish_status(now)
                last_mode, last_reason = self.mode, self.reason
            if self.recorder is not None and k < self.n_rec:
                self.stream_tick(k, ferr)

        cpu0 = time.thread_time()
        try:
            loop.run(tick, self.stop)
        finally:
            self.loop_cpu = time.thread_time() - cpu0     # the loop thread's own CPU
            gc.enable()
        if self.exit_reason == "running":
            self.exit_reason = "stopped"

    # --- records ------------------------------------------------------------------------
    def stream_tick(self, k: int, ferr: float) -> None:
        """Tick k's row of the record into the stream (its three messages); every
        FLUSH_EVERY the new loop samples and a flush."""
        w, rec, top = self.recorder, self.rec, self.topic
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
            rec["leader_age"][k] * 1e3, self.mode, rec["done"][k] == 1.0))
        if w.due():
            self.stream_loop(ns)
            w.flush()

    def stream_loop(self, ns: int) -> None:
        """The loop samples since the last batch (one message: cheap per sample)."""
        st = self.loop.stats if self.loop is not None else None
        if st is None or st.n <= self.loop_sent:
            return
        a, b = self.loop_sent, st.n
        self.recorder.write(self.topic["loop"], ns, records.json_msg(
            {"first": a, "latency": st._lat[a:b].tolist(), "exec": st._exec[a:b].tolist(),
             "wake": st._wake[a:b].tolist()}))
        self.loop_sent = b

    def stream_status(self, now: float) -> None:
        if self.recorder is None or self.t0 is None or now < self.t0:
            return
        t = now - self.t0
        stats = self.loop.stats if self.loop is not None else None
        self.recorder.write("/status", records.log_time(t), records.json_msg(
            {"process": f"robot{self.rid}", "t": t, "mode": self.mode, "reason": self.reason,
             "overruns": stats.overruns if stats is not None else None,
             "counters": self.all_counters()}))

    def close_records(self) -> None:
        if self.recorder is None:
            return
        try:
            now = self.clock.now()
            ns = records.log_time(now - self.t0) if self.t0 is not None else 0
            self.stream_loop(ns)
            self.stream_status(now)
        finally:
            self.recorder.close()

    # --- exit -----------------------------------------------------------------------------
    def timing(self) -> dict:
        out = {"process": f"robot{self.rid}", "role": self.spec.role, "robot": self.rid,
               "clock": self.clock.describe(), "rate_hz": self.rate,
               "phase_ms": self.clock.to_wall(self.phase) * 1e3,
               "exit": self.exit_reason, "counters": self.all_counters(),
               "cpu_s": time.process_time(), "loop_cpu_s": self.loop_cpu,
               "records": None if self.recorder is None else
               {"messages": self.recorder.count, "file": self.recorder.path.name},
               "pose_rx": {s.value: n for s, n in self.pose_rx.counts.items()}}
        if self.loop is not None:
            out["loop"] = self.loop.stats.summary()
        if self.leader_id is not None:
            pa = runtime.percentiles(np.asarray(self.leader_ages) * 1e3)
            out["leader_pose_age_ms"] = pa
        return out

    def write_files(self) -> None:
        if self.out is None:
            return
        rec = dict(self.rec)
        if self.loop is not None:
            smp = self.loop.stats.samples()
            rec.update({f"loop_{k}": v for k, v in smp.items()})
        rec["leader_ages_ms"] = np.asarray(self.leader_ages) * 1e3
        rec["leader_rx_ages_ms"] = np.asarray(self.leader_rx_ages) * 1e3
        rec["leader_e2e_ms"] = np.asarray(self.leader_e2e) * 1e3
        rec["pose_puts"] = np.asarray(list(self.pose_puts), dtype=float).reshape(-1, 2)
        rec["leader_rx"] = np.asarray(list(self.leader_rx), dtype=float).reshape(-1, 2)
        runtime.atomic_save_npz(self.out / f"robot{self.rid}.npz", **rec)
        runtime.atomic_write_json(self.out / f"timing-robot{self.rid}.json", self.timing())

    def shutdown(self) -> None:
        self.mode = "stopping"
        try:
            self.drain_can(self.clock.now())
            self.send_idle()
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


try:
    from zenoh import Locality as _Locality
    _REMOTE = _Locality.REMOTE
except ImportError:                       # pragma: no cover
    _REMOTE = None


def _declare_remote_publisher(session, key: str):
    """A publisher whose samples go to other sessions only (a robot's own subscriber of
    its own key hears what others put there)."""
    try:
        import zenoh
        return session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
    except (ImportError, AttributeError, TypeError):
        return session.declare_publisher(key)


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
            if os.environ.get("FORMATION_PROFILE"):         # developer aid: cProfile the loop
                import cProfile                             # (CPU time of the loop's thread)
                prof = cProfile.Profile(time.thread_time)
                try:
                    prof.runcall(robot.run)
                finally:
                    prof.dump_stats(f"{os.environ['FORMATION_PROFILE']}.robot{args.id}")
            else:
                robot.run()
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
