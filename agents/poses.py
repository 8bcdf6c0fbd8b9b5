"""The robot's poses on Zenoh: who it hears (issue 14) and what it says.

Heard at the full rate on ``robot/<id>/pose``: its leader, a leader's direct followers
(it waits for them) and its own key (its publisher is remote-only, so anything arriving
there is someone else's: a forgery, counted and logged).  Everybody else on the near keys
of the cells around it (formation.core.neighbourhood), every NEAR_EVERY-th tick.  Every
stream goes through the neighbour table's PoseGate; the leader's poses also go to the
leader input (agents.leader_input).

Subscriptions follow the robot: on the tick its square crosses a cell border, the new
cells are declared before the old ones are undeclared, so there is no instant without
the cells it needs.
"""
from __future__ import annotations

import math
import os
from functools import partial

from agents.estimator import NeighbourTable, neighbour_positions
from formation.core.agent import State
from formation.core.neighbourhood import NEAR_EVERY, Neighbourhood
from formation.core.planner import HEARD_WITHIN
from protocol import keys
from protocol.errors import ProtocolError
from protocol.messages import Pose
from protocol.payload import (MAX_POS, MAX_ROBOT_ID, MAX_SEQ, MAX_THETA, MAX_TIME, MAX_V,
                              MAX_W, MODES)
from protocol.rejects import decode_or_reject

# a neighbour heard only on the near keys whose pose is this old and whose predicted place
# is outside the cells we subscribe to has left (or we have): not kept as a phantom
NEAR_STALE = 3.0 * NEAR_EVERY            # ticks
# FORMATION_POSES=all: every robot's pose at the full rate, as before issue 14 (benchmarks'
# before/after figure only)
POSES_ALL = "all"
HALTED_MODES = ("overload", "halted", "fault", "stopping")   # a leader does not wait for these

try:
    from zenoh import Locality as _Locality
    _REMOTE = _Locality.REMOTE
except ImportError:                       # pragma: no cover
    _REMOTE = None


_MODES = frozenset(MODES)
_new = object.__new__


def own_pose(rid: int, seq: int, stamp: float, own: State, mode: str,
             frame: tuple[float, float] | None = None) -> Pose:
    """``Pose(rid, seq, stamp, own..., mode, *frame)`` of our own tick (``frame``: the
    Agent's ``frame_out``, None for our own heading and turn rate): the values the robot
    built from its checked state pass the constructor's limits in one chain of comparisons
    (NaN fails them) and are not validated field by field again; anything else goes
    through the constructor, which raises what it would."""
    x, y, th, v, w = own.x, own.y, own.theta, own.v, own.w
    fth, fom = (th, w) if frame is None else frame
    if (isinstance(x, float) and isinstance(y, float) and isinstance(th, float)
            and isinstance(v, float) and isinstance(w, float)
            and isinstance(fth, float) and isinstance(fom, float)):
        x, y, th, v, w = float(x), float(y), float(th), float(v), float(w)
        fth, fom = float(fth), float(fom)
        if (type(rid) is int and 0 <= rid <= MAX_ROBOT_ID and type(seq) is int and 0 <= seq <= MAX_SEQ
                and type(stamp) is float and 0.0 <= stamp <= MAX_TIME
                and -MAX_POS <= x <= MAX_POS and -MAX_POS <= y <= MAX_POS
                and -MAX_THETA <= th <= MAX_THETA and -MAX_V <= v <= MAX_V
                and -MAX_W <= w <= MAX_W and -MAX_THETA <= fth <= MAX_THETA
                and -MAX_W <= fom <= MAX_W and type(mode) is str and mode in _MODES):
            p = _new(Pose)
            p.__dict__.update(robot_id=rid, seq=seq, stamp=stamp, x=x, y=y, theta=th, v=v, w=w,
                              mode=mode, frame_theta=fth, frame_w=fom)
            return p
    return Pose(rid, seq, stamp, x, y, th, v, w, mode, fth, fom)


def pose_on_key(key, payload, key_id: int | None = None) -> Pose:
    """The Pose a sample on a robot's key carries; ProtocolError if it does not decode or
    names another robot than its key (``id_mismatch``).  ``key_id``: the key's robot id
    when the caller knows it (a subscriber of one concrete key), else parsed from ``key``."""
    rid = keys.robot_id_from_key(key) if key_id is None else key_id
    p = Pose.decode(payload)
    if rid != p.robot_id:
        raise ProtocolError(f"pose of robot {p.robot_id} on key {key}", "id_mismatch")
    return p


def declare_remote_publisher(session, key: str):
    """A publisher whose samples go to other sessions only (a robot's own subscriber of
    its own key hears what others put there)."""
    try:
        import zenoh
        return session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
    except (ImportError, AttributeError, TypeError):
        return session.declare_publisher(key)


class PoseExchange:
    """The robot's pose subscriptions, its neighbour table and its pose publication.
    Call :meth:`subscribe` once every other part the callbacks reach exists: a sample may
    arrive at once, on Zenoh's thread."""

    def __init__(self, scn, robot_id: int, session, team: str, clock, counters: dict,
                 rejects, leader_input, follower_ids=()):
        self.rid = robot_id
        self.session = session
        self.team = team
        self.clock = clock
        self.counters = counters
        self.rejects = rejects
        self.leader = leader_input
        self.T = 1.0 / scn.control["rate_hz"]
        self.follower_ids = tuple(follower_ids)
        self.poses = NeighbourTable(scn)      # newest plausible pose per robot (issue 13)
        self.full_ids = {robot_id, *self.follower_ids}
        if leader_input.leader_id is not None:
            self.full_ids.add(leader_input.leader_id)
        self.all_poses = os.environ.get("FORMATION_POSES", "") == POSES_ALL
        self.hood = None if self.all_poses else Neighbourhood.for_scenario(scn)
        self.near_subs: dict = {}
        self.near_cell = None
        self.near_key = None
        self.near_count = robot_id % NEAR_EVERY       # robots' near puts on different ticks
        self.near_stale = NEAR_STALE * self.T
        self.seq = 0
        self.recording = False        # the loop runs: keep the figures' samples
        self.leader_rx_ages: list[float] = []    # leader publish -> our receive, wall s
        self.leader_rx: list[tuple[int, float]] = []     # (seq, clock) our leader's poses arrived
        self.pose_puts: list[tuple[int, float]] = []     # (seq, clock) of our pose puts
        counters.setdefault("zenoh_errors", 0)
        counters.setdefault("rx_pose", 0)             # samples that reached our callbacks
        counters.setdefault("rx_near", 0)
        self.pub_pose = declare_remote_publisher(session, keys.pose_key(team, robot_id))
        self.sub_poses: list = []

    def subscribe(self, x: float, y: float) -> None:
        if self.all_poses:
            self.sub_poses = [self.session.declare_subscriber(keys.all_poses_key(self.team),
                                                              self._on_pose)]
        else:
            # one concrete key per subscriber: its samples are on that key, so the id it
            # names is bound here, not parsed from every sample's key (issue 14's lean tick)
            self.sub_poses = []
            for rid in sorted(self.full_ids):
                key = keys.pose_key(self.team, rid)
                decode = partial(pose_on_key, key, key_id=rid)
                self.sub_poses.append(self.session.declare_subscriber(
                    key, partial(self._on_pose_of, decode)))
            self.follow(x, y)

    # --- Zenoh callbacks (zenoh threads) ------------------------------------------------
    def _decode(self, sample, decode=None) -> Pose | None:
        """``decode`` (default: pose_on_key of the sample's key) of the sample's payload, or
        None, rejected and counted."""
        p = decode_or_reject(decode or partial(pose_on_key, sample.key_expr), sample.payload,
                             self.rejects, "pose")
        if p is None:
            self.counters["zenoh_errors"] += 1
        return p

    def _on_pose(self, sample) -> None:
        """A pose on any robot's key (the wildcard of FORMATION_POSES=all)."""
        self.counters["rx_pose"] += 1
        self._take_pose(self._decode(sample))

    def _on_pose_of(self, decode, sample) -> None:
        """A pose on one robot's own key, ``decode`` its key's pose_on_key (id bound)."""
        self.counters["rx_pose"] += 1
        self._take_pose(self._decode(sample, decode))

    def _take_pose(self, p) -> None:
        if p is None or p.robot_id == self.rid:
            return
        now = self.clock.now()
        fresh = self.poses.offer(p, now, self.rejects)
        if p.robot_id == self.leader.leader_id:
            self.leader.offer(p, now)
            if fresh and self.recording:
                self.leader_rx_ages.append(self.clock.to_wall(now - p.stamp))
                self.leader_rx.append((p.seq, now))

    def _on_near(self, sample) -> None:
        """A decimated pose on a cell around us: for the neighbour table only (the ones we
        hear at the full rate are skipped before decoding)."""
        self.counters["rx_near"] += 1
        try:
            if keys.robot_id_from_key(sample.key_expr) in self.full_ids:
                return
        except ProtocolError:
            pass                          # rejected by the decode below
        p = self._decode(sample)
        if p is not None:
            self.poses.offer(p, self.clock.now(), self.rejects)

    # --- loop thread ----------------------------------------------------------------------
    def follow(self, x: float, y: float) -> None:
        """Subscribe to the cells that came within the rule's square, then drop the ones
        that left it."""
        added, removed = self.hood.update(x, y)
        for cell in sorted(added):
            try:
                self.near_subs[cell] = self.session.declare_subscriber(
                    keys.near_cell_key(self.team, *cell), self._on_near)
            except Exception:
                self.counters["zenoh_errors"] += 1
                self.hood.retry(cell)
        for cell in removed:
            sub = self.near_subs.pop(cell, None)
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception:
                    pass
        if added or removed:
            self.counters["near_resubscribes"] = self.counters.get("near_resubscribes", 0) + 1

    def neighbours_now(self, now: float) -> list:
        """[(x, y), ...] of the other robots now for the safety filter; a neighbour
        heard only on the near keys that is stale and predicted outside our cells is
        forgotten (it left; its pose gate stays, so it is checked as before on return)."""
        with self.poses.lock:
            others = [p for rid, p in self.poses.items() if rid != self.rid]
        pts = neighbour_positions(others, now)
        hood = self.hood
        if hood is not None:
            full, stale = self.full_ids, self.near_stale
            gone = [p.robot_id for p, (x, y) in zip(others, pts)
                    if p.robot_id not in full and now - p.stamp > stale and not hood.covers(x, y)]
            if gone:
                with self.poses.lock:
                    for rid in gone:
                        self.poses.pop(rid, None)
                self.counters["near_forgotten"] = self.counters.get("near_forgotten", 0) + len(gone)
                pts = [xy for p, xy in zip(others, pts) if p.robot_id not in gone]
        return pts

    def followers_heard(self, now: float) -> dict[int, State] | None:
        """A leader's direct followers it hears from and that are running (their newest
        pose at most HEARD_WITHIN old, not halted): the ones it waits for if they fall
        behind (formation.core.planner).  A dead or frozen follower is not waited for."""
        if not self.follower_ids:
            return None
        out = {}
        for rid in self.follower_ids:
            p = self.poses.get(rid)
            if p is not None and now - p.stamp <= HEARD_WITHIN and p.mode not in HALTED_MODES:
                out[rid] = State(p.x, p.y, p.theta, p.v, p.w)
        return out

    def publish(self, now: float, own: State, mode: str, frame=None) -> None:
        """Our pose (``mode``, and ``frame``: the frame our followers turn their slots with,
        None for our own heading) at clock time ``now`` on our key, every NEAR_EVERY-th tick on our cell's
        near key too; the subscriptions follow us."""
        # seq: the clock-grid tick index of the put (at least +1), so it stays monotone
        # across a restart of this process: a follower's leader estimate drops a seq not
        # newer than the newest, so a restarted leader counting from 1 again would be
        # ignored until it passed its old self
        self.seq = max(self.seq + 1, math.floor(now / self.T))
        if self.recording:
            self.pose_puts.append((self.seq, self.clock.now()))
        try:
            payload = own_pose(self.rid, self.seq, now, own, mode, frame).encode()
            self.pub_pose.put(payload)
        except Exception:
            self.counters["zenoh_errors"] += 1
            return
        if self.hood is None:
            return
        self.follow(own.x, own.y)
        self.near_count -= 1
        if self.near_count <= 0:
            self.near_count = NEAR_EVERY
            self._put_near(own, payload)

    def _put_near(self, own: State, payload) -> None:
        cell = self.hood.cell_of(own.x, own.y)
        if cell != self.near_cell:
            self.near_cell, self.near_key = cell, keys.near_key(self.team, self.rid, *cell)
        try:
            self.session.put(self.near_key, payload, allowed_destination=_REMOTE)
        except Exception:
            self.counters["zenoh_errors"] += 1
