"""What a follower believes about its leader, from the pose samples that reach it.

* samples carry the leader's sequence number and source timestamp; an out-of-order or
  duplicate sample (seq not newer than the newest) is discarded and counted;
* the estimate is the newest sample predicted forward to "now" along a unicycle with the
  sample's (v, w) (constant turn rate) -- or the raw sample when prediction is off;
* the estimate is *stale* once the newest sample is older than ``staleness_limit``: the
  follower then comes to a controlled stop, and rejoins when fresh samples return.

Plausibility (:class:`PoseGate`)
--------------------------------
Without authentication anyone on the network can put a pose on a robot's key, and a
single sample with a seq far ahead would make every genuine one "out of order" for
good.  So each sample is checked against the last *accepted* one (the anchor) and the
robot's limits; the first sample (no anchor yet) is accepted
as before, only the checks that need no anchor apply to it (future stamp, |v|, |w|).
In order, a sample is rejected and counted as

* ``future``: its stamp is more than FUTURE_TOLERANCE (0.1 s) ahead of the receiver's
  "now" (only when the caller passes ``now``).  A genuine stamp is the publisher's clock
  at its put, so it is never ahead of the receiver on one host; 0.1 s covers the stamp's
  rounding to the tick grid (one period) and the offset of chrony/PTP-synchronised
  clocks across hosts (ms).  Without the check a stamp far ahead would make every
  genuine sample look old for ever.
* ``duplicate`` / ``out_of_order``: seq equal to / below the anchor's (as before).
* ``implausible``: the robot cannot have got there.  With dt the stamp difference to
  the anchor, the sample must lie within

      reach = max_speed (1 + SPEED_SLACK) (max(dt, 0) + TIME_MARGIN) + pos_margin

  of the anchor, its heading within max_turn_rate (1 + SPEED_SLACK) (max(dt, 0) +
  TIME_MARGIN) + heading_margin, its own |v| <= VEL_FACTOR max_speed + VEL_MARGIN and
  |w| <= VEL_FACTOR max_turn_rate + TURN_MARGIN (the (v, w) the estimate predicts with:
  a forged v = 100 m/s would throw the prediction 50 m), and its stamp may not go back
  (dt >= -TIME_MARGIN with a newer seq).  The numbers: max_speed / max_turn_rate are the
  robot's role limits ([planner] for the leader, [follower] for a follower: the envelope
  monitor halts a robot 10 % above them, formation.core.envelope), SPEED_SLACK = 0.5
  (50 % above the limit: the true and the estimated speed never get there);
  TIME_MARGIN = 0.05 s (a stamp is rounded to its tick, one period; a late tick
  publishes the estimate of its tick; an old CAN burst is extrapolated); POS_MARGIN =
  0.2 m (+ 6 sigma of [plant] pose_noise): a robot whose feedback went silent
  publishes its pose extrapolated at its last speed while its safe stop brakes it
  (STOP_DECEL 1 m/s^2: 0.5 a t^2 = 0.08 m after 0.4 s) and snaps back on the next fix
  (a larger snap-back -- 0.57 m in one tick after follower 2's 1.5 s of silent feedback
  in tests/faults/test_can_faults.py -- is rejected until the reach from the anchor has
  grown past it, 18 ticks there, or resynced on after RESYNC_TIMEOUT);
  HEADING_MARGIN = 0.2 rad; VEL_FACTOR 2 (v, w are derived from the encoders and may
  spike, and they only steer the prediction), VEL_MARGIN 0.2 m/s, TURN_MARGIN 0.5
  rad/s.  For the leader of paper-static (0.5 m/s) 10 ms after the anchor the reach is
  0.245 m: a 3 m jump is rejected by a factor 12, and a genuine stream stays far below
  the bound (``worst_reach``, the largest share of the reach an accepted sample used:
  tests/core/test_pose_plausibility.py, tests/faults/test_pose_forgery.py).  The
  same reach is also checked from an older accepted sample (REF_AGE 0.25 s to 0.5 s
  back), so the absolute margins count once per such span and not once per sample: a
  stream cannot creep away 0.2 m per sample.
* ``seq_jump``: seq - anchor seq > max(dt, 0) rate (1 + SEQ_SLACK) + SEQ_MARGIN, when
  the stream's rate is known (the control rate: seq is the publisher's clock-grid tick
  index, agents/robot.py publish_pose).  SEQ_SLACK 10 %, SEQ_MARGIN 10 samples (the
  tick rounding of both stamps and a put in a late tick).  A restarted publisher jumps
  its seq by its downtime, and its stamp by as much: accepted.

Resynchronisation: a real leader whose estimate jumps (its feedback was silent for a
long time, a stream once accepted that was wrong) must not be silenced for good.  When
no sample has been accepted for ``resync_timeout`` (RESYNC_TIMEOUT 0.5 s, the staleness
limit: the follower has stopped by then anyway) while rejected samples with *newer
stamps* than the anchor keep arriving, the gate re-anchors on the newest of them
(counted as ``resync``), provided it belongs to a self-consistent track of at least
RESYNC_MIN (3) samples (each plausible from the previous one of its track, by the rules
above): one stray sample does not capture the estimate.  Why a forger cannot win by
out-shouting: the timeout counts from the last *accepted* sample, and every genuine
sample is accepted (it is plausible from the previous genuine one), so while the genuine
publisher keeps talking the timeout never expires, however many forged samples come in
between; they stay rejected.  Samples older than the anchor (a link that reorders,
genuine late copies) and future or duplicate samples never resync.  What a forger can
still do: stay within the reach of the genuine stream (~0.25 m at 10 ms); pre-empt the
genuine seqs (its seq + 1 makes the genuine sample of that seq a duplicate) and so
steer the estimate, but only along motion the robot could make (1.5 x its limits, plus
the margins); take over a stream that has gone silent (a dead leader: its followers
also watch its liveliness token).  The cure for forgery itself is an authenticated
transport (Zenoh access control / TLS, see the deploy guide), not plausibility.

The gate is pure (no I/O, no clock): the caller passes "now" in the stamps' time base.
Without ``now`` (the lock-step simulator) the future check is off and the resync timer
runs on the stamps.  The simulator builds ``LeaderEstimate(staleness_limit,
prediction)``: the defaults (limits of the faster role, no rate) accept every genuine
sample, so its trajectories are unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .agent import State
from .angles import wrap

SPEED_SLACK = 0.5         # share above the role's speed / turn-rate limit still plausible
TIME_MARGIN = 0.05        # s added to the stamp difference (tick rounding, late ticks)
POS_MARGIN = 0.2          # m: estimate corrections (fix after extrapolation, noise)
HEADING_MARGIN = 0.2      # rad
VEL_FACTOR = 2.0          # the sample's own |v|, |w|: at most twice the role's limit ...
VEL_MARGIN = 0.2          # ... + 0.2 m/s
TURN_MARGIN = 0.5         # ... + 0.5 rad/s
NOISE_SIGMAS = 6.0        # pose_noise standard deviations added to the margins
FUTURE_TOLERANCE = 0.1    # s a stamp may be ahead of the receiver's now
SEQ_SLACK = 0.1           # share above the stream's rate
SEQ_MARGIN = 10           # samples
REF_AGE = 0.25            # s: an older accepted sample the new one is also checked from
RESYNC_TIMEOUT = 0.5      # s without an accepted sample before a resync may happen
RESYNC_MIN = 3            # samples of a self-consistent track needed to resync on it
MAX_TRACKS = 4            # candidate tracks remembered while the stream is silent
ACCEPTED = ("accepted", "resync")     # kinds of :meth:`PoseGate.offer` that took the sample


def predict(state: State, dt: float) -> State:
    """Advance a unicycle state by dt at constant v and w (exact arc)."""
    if dt <= 0.0:
        return state
    v, w, th = state.v, state.w, state.theta
    x, y = predict_xy(state.x, state.y, th, v, w, dt)
    return State(x, y, wrap(th + w * dt), v, w)


def predict_xy(x: float, y: float, th: float, v: float, w: float, dt: float):
    """The position of :func:`predict` (dt > 0), from plain floats: the robots' neighbour
    table predicts every neighbour on every tick."""
    # the chord of the arc: length v dt sinc(w dt / 2), along the mid-arc heading; exact
    # for every w, and free of the v / w (sin - sin) cancellation at small turn rates
    half = 0.5 * w * dt
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    chord, mid = v * dt * sinc, th + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid)


@dataclass(frozen=True)
class PoseLimits:
    """What a robot's pose stream can do.  Defaults: the [follower] defaults (the faster
    role), rate unknown (no seq-window check)."""
    max_speed: float = 1.0            # m/s
    max_turn_rate: float = 2.0        # rad/s
    rate: float | None = None         # samples (seq steps) per stamp second
    pos_margin: float = POS_MARGIN
    heading_margin: float = HEADING_MARGIN

    @classmethod
    def for_robot(cls, scn, robot_id: int | None) -> "PoseLimits":
        """Robot ``robot_id``'s role limits and the control rate of scenario ``scn``; an
        id not in the scenario gets the larger limits of both roles."""
        from .envelope import role_limits
        try:
            role = scn.robot_by_id(robot_id).role
            v, w = role_limits(scn, role)
        except (KeyError, AttributeError):
            (v1, w1), (v2, w2) = role_limits(scn, "leader"), role_limits(scn, "follower")
            v, w = max(v1, v2), max(w1, w2)
        noise = float(scn.plant.get("pose_noise", 0.0) or 0.0)
        return cls(max_speed=v, max_turn_rate=w, rate=float(scn.control["rate_hz"]),
                   pos_margin=POS_MARGIN + NOISE_SIGMAS * noise,
                   heading_margin=HEADING_MARGIN + NOISE_SIGMAS * noise / 5.0)


class PoseGate:
    """The newest accepted (seq, stamp, state) of one robot's pose stream, and the checks
    a new sample must pass to replace it (module docstring)."""

    def __init__(self, limits: PoseLimits | None = None,
                 future_tolerance: float = FUTURE_TOLERANCE,
                 resync_timeout: float = RESYNC_TIMEOUT, resync_min: int = RESYNC_MIN):
        self.limits = limits or PoseLimits()
        self.future_tolerance = future_tolerance
        self.resync_timeout = resync_timeout
        self.resync_min = resync_min
        self.seq: int | None = None
        self.stamp = 0.0
        self.state: State | None = None
        self.rx = 0.0                 # receiver time of the last accepted sample
        self.ref_mid: tuple[float, State] | None = None   # accepted samples REF_AGE apart
        self.ref_old: tuple[float, State] | None = None
        self.tracks: list[list] = []  # [seq, stamp, state, n, rx] of rejected newer samples
        # kinds beyond these three appear when they first happen
        self.counters = {"accepted": 0, "out_of_order": 0, "duplicate": 0}
        self.detail = ""              # why the last sample was not plainly accepted
        self.worst_reach = 0.0        # largest distance / reach of an accepted sample
        self._share = 0.0

    def _count(self, kind: str) -> str:
        c = self.counters
        c[kind] = c.get(kind, 0) + 1
        return kind

    def _absolute(self, s: State) -> str | None:
        L, k = self.limits, VEL_FACTOR
        if not abs(s.v) <= L.max_speed * k + VEL_MARGIN:           # NaN fails too
            return f"speed {s.v:.2f} m/s beyond {L.max_speed * k + VEL_MARGIN:.2f}"
        if not abs(s.w) <= L.max_turn_rate * k + TURN_MARGIN:
            return f"turn rate {s.w:.2f} rad/s beyond {L.max_turn_rate * k + TURN_MARGIN:.2f}"
        if not (math.isfinite(s.x) and math.isfinite(s.y) and math.isfinite(s.theta)):
            return "pose not finite"
        return None

    def _step(self, seq0: int, stamp0: float, s0: State, seq: int, stamp: float,
              s: State) -> tuple[str, str] | None:
        """(kind, why) if (seq, stamp, s) cannot follow (seq0, stamp0, s0) of the same
        robot (seq > seq0 assumed), else None."""
        L, k = self.limits, 1.0 + SPEED_SLACK
        dt = stamp - stamp0
        if not dt >= -TIME_MARGIN:
            return "implausible", f"stamp {dt * 1e3:+.0f} ms behind a newer seq (+{seq - seq0})"
        span = max(dt, 0.0) + TIME_MARGIN
        d = math.hypot(s.x - s0.x, s.y - s0.y)
        reach = L.max_speed * k * span + L.pos_margin
        if not d <= reach:
            return "implausible", f"moved {d:.2f} m in {dt:.3f} s (reach {reach:.2f} m)"
        self._share = d / reach
        dth = abs(wrap(s.theta - s0.theta))
        turn = L.max_turn_rate * k * span + L.heading_margin
        if not dth <= turn:
            return "implausible", f"turned {dth:.2f} rad in {dt:.3f} s (reach {turn:.2f} rad)"
        why = self._absolute(s)
        if why is not None:
            return "implausible", why
        if L.rate is not None:
            window = max(dt, 0.0) * L.rate * (1.0 + SEQ_SLACK) + SEQ_MARGIN
            if seq - seq0 > window:
                return "seq_jump", f"seq +{seq - seq0} in {dt:.3f} s (window {window:.0f})"
        return None

    def _reach_from_ref(self, stamp: float, s: State) -> tuple[str, str] | None:
        """The sample must also be reachable from an accepted sample REF_AGE..2 REF_AGE
        older: the margins hold once per such span, not once per sample (a forger that
        pre-empts the genuine seqs cannot creep POS_MARGIN per sample)."""
        if self.ref_old is None:
            return None
        stamp0, s0 = self.ref_old
        L = self.limits
        span = max(stamp - stamp0, 0.0) + TIME_MARGIN
        d = math.hypot(s.x - s0.x, s.y - s0.y)
        reach = L.max_speed * (1.0 + SPEED_SLACK) * span + L.pos_margin
        if not d <= reach:
            return "implausible", (f"moved {d:.2f} m in {stamp - stamp0:.3f} s since an older "
                                   f"accepted sample (reach {reach:.2f} m)")
        return None

    def _anchor(self, seq: int, stamp: float, state: State, rx: float,
                fresh: bool = False) -> None:
        self.seq, self.stamp, self.state, self.rx = seq, stamp, state, rx
        self.tracks.clear()
        if fresh:                     # first sample, resync: no history
            self.ref_mid, self.ref_old = (stamp, state), None
        elif self.ref_mid is None or stamp - self.ref_mid[0] >= REF_AGE:
            self.ref_old, self.ref_mid = self.ref_mid, (stamp, state)

    def _track(self, seq: int, stamp: float, state: State, rx: float) -> int:
        """Add a rejected newer sample to the first candidate track it can follow (or a
        new one); its track's length."""
        for tr in self.tracks:
            if seq > tr[0] and self._step(tr[0], tr[1], tr[2], seq, stamp, state) is None:
                tr[0], tr[1], tr[2], tr[4] = seq, stamp, state, rx
                tr[3] += 1
                return tr[3]
        if len(self.tracks) >= MAX_TRACKS:
            self.tracks.remove(min(self.tracks, key=lambda tr: tr[4]))
        self.tracks.append([seq, stamp, state, 1, rx])
        return 1

    def offer(self, seq: int, stamp: float, state: State, now: float | None = None) -> str:
        """Offer one sample; returns its kind: "accepted" or "resync" (it is the newest
        now), else why it was rejected ("future", "duplicate", "out_of_order",
        "implausible", "seq_jump"; :attr:`detail` says more)."""
        rx = stamp if now is None else now
        if now is not None and not stamp <= now + self.future_tolerance:
            self.detail = f"stamp {(stamp - now) * 1e3:+.0f} ms ahead of now"
            return self._count("future")
        if self.seq is None:
            why = self._absolute(state)
            if why is not None:
                self.detail = why
                return self._count("implausible")
            self._anchor(seq, stamp, state, rx, fresh=True)
            return self._count("accepted")
        if seq == self.seq:
            self.detail = f"seq {seq} again"
            return self._count("duplicate")
        if seq < self.seq:
            kind, self.detail = "out_of_order", f"seq {seq} behind {self.seq}"
        else:
            bad = (self._step(self.seq, self.stamp, self.state, seq, stamp, state)
                   or self._reach_from_ref(stamp, state))
            if bad is None:
                if self._share > self.worst_reach:
                    self.worst_reach = self._share
                self._anchor(seq, stamp, state, rx)
                return self._count("accepted")
            kind, self.detail = bad
        if stamp > self.stamp and self._absolute(state) is None:
            # newer in source time: a candidate to re-anchor on once the accepted stream
            # has been silent for resync_timeout
            n = self._track(seq, stamp, state, rx)
            if n >= self.resync_min and rx - self.rx >= self.resync_timeout:
                self.detail = (f"re-anchored on seq {seq} after {rx - self.rx:.2f} s without "
                               f"an accepted sample ({kind}: {self.detail})")
                self._anchor(seq, stamp, state, rx, fresh=True)
                return self._count("resync")
        return self._count(kind)


class LeaderEstimate(PoseGate):
    def __init__(self, staleness_limit: float = 0.5, prediction: bool = True,
                 limits: PoseLimits | None = None, **gate):
        super().__init__(limits, **gate)
        self.staleness_limit = staleness_limit
        self.prediction = prediction

    def receive(self, seq: int, stamp: float, state: State, now: float | None = None) -> bool:
        """Offer one sample; returns True if it became the newest (:meth:`offer` says
        why not)."""
        return self.offer(seq, stamp, state, now) in ACCEPTED

    def age(self, now: float) -> float:
        return math.inf if self.state is None else now - self.stamp

    def stale(self, now: float) -> bool:
        return self.age(now) > self.staleness_limit

    def estimate(self, now: float) -> State | None:
        """The leader's state at ``now``, or None when there is none or it is stale."""
        if self.state is None or self.stale(now):
            return None
        return predict(self.state, now - self.stamp) if self.prediction else self.state
