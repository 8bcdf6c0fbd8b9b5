"""Follower reference: the separation-bearing (l-psi) slot (paper eq. 22) made unicycle-feasible.

The slot point follows from the leader's pose (eq. 22)::

    x_s = x_i - d cos(theta_i) + l cos(psi + theta_i)
    y_s = y_i - d sin(theta_i) + l sin(psi + theta_i)

and its velocity from the leader's (v_i, w_i) (time derivative of eq. 22).  Instead of
copying theta_j = theta_i, the follower advances its own reference unicycle toward the
slot: desired velocity u = slot velocity + k_slot (slot - reference), passed through a
safety filter (Assumption 2: keep clear of obstacles, moving ones too, and of the other
robots), then steered like eq. (11).  The reference never reverses: if the slot lies
just behind, it waits for the slot to come; farther behind, it turns toward it.  Heading and (v, w) are therefore those of a
unicycle, and when an obstacle is no longer near the k_slot term brings it back.  Its
speed and turn rate ramp with bounded jerk (formation.core.ramp): the slot velocity comes
from the leader's measured motion, and its tick-to-tick ripple would otherwise pass on as
an acceleration of +-max_accel on alternate ticks.

At rest in the slot (the leader at rest, the reference within ALIGN_RADIUS of the slot)
the reference turns in place to the leader's heading, as eq. (22)'s formation has it
(theta_j = theta_i): a follower's heading is the frame of its own followers' slots, so
a follower that stopped with the heading it arrived with would put every slot down its
chain somewhere else (and its followers into each other).

Safety filter (a first-order control-barrier condition per obstacle/robot): with h the
surface distance minus the safety margin and n the unit normal pointing away,
require n . (u - v_obstacle) >= -gamma h; a violated condition is fixed by the smallest
push along n.  Toward another robot (heard as a position only, so taken as standing)
the allowed closing speed is shared: each robot takes half of gamma h, and no more than
brakes its half to rest within h / 2 at its deceleration limit (``closing_limit``), so
two robots racing toward each other (one back to its slot) stop short of each other.
The reference moves along its heading, not along u, so on a filtered tick its forward
speed is also capped to what keeps every condition along that heading (``speed_bound``;
the leader planner caps its speed the same way toward the other robots).  In a 50-robot
V formation (formation.generate.v_formation(50)) the follower cap took the robot-robot
collisions of `formation simulate` from 15 to 2, the leader's (which had driven into
stopped followers) to 0.

Contraction (gaps narrower than the formation).  A slot that an obstacle makes unsafe
(the slot within body + margin of a static disc, or the disc between the slot and
the leader or the follower) is blended toward the follower's place in a column: the
point ``column`` metres behind its leader along the leader's own trail (the positions it
was heard at).  The blend weight rises at CONTRACT_RATE and falls at EXPAND_RATE once
the slot is safe again, so the formation contracts into a column through a gap and
re-expands after it.  Every robot's column distance comes from one global order
(``column_distances``: by the slot's distance behind the chain's leader, each follower
after its own leader), so the column has no two robots at one place.  ``slot_xy`` is
the commanded (blended) slot, ``nominal_xy`` the eq.-(22) one.
"""
from __future__ import annotations

import math

from .angles import wrap
from .make_way import MakeWay
from .ramp import ANGULAR_JERK, JERK, ramp
from .trail import TRAIL_POINTS, TRAIL_STEP, Trail, segment_gap  # noqa: F401  (slot.Trail etc.)
from .world import obstacle_rows

GAMMA = 1.5             # 1/s, barrier rate
ANGULAR_ACCEL = 2.0     # rad/s^2 (the robot itself manages ~4 at full torque)
K_THETA = 4.0           # heading gain of the follower's steering (eq. 11)
SENSE_RANGE = 1.5       # m beyond the margin where the filter starts to look
WAIT_RADIUS = 0.3       # m: a slot this close behind is waited for, not turned to
CONTRACT_RATE = 1.0     # 1/s: the blend toward the column reaches it in 1 s
EXPAND_RATE = 0.25      # 1/s: and leaves it in 4 s once the slot is safe
CONTRACT_AHEAD = 2.0    # s: slots are checked at the leader's pose now and this far ahead
COLUMN_SPACING = 1.1    # m between robots in the column (2 bodies + margin + 0.4)
REST = 0.02             # m/s and rad/s below which the leader counts as at rest
ALIGN_RADIUS = 0.05     # m: a reference this near its slot, the leader at rest, aligns


def column_distances(scn) -> dict[int, float]:
    """Follower id -> distance behind its own leader in the column (see the module
    docstring): followers sorted by how far behind their chain's leader the slot lies,
    each after its own leader; consecutive places COLUMN_SPACING apart."""
    by_id = {r.id: r for r in scn.robots}
    off: dict[int, float] = {}

    def behind(rid: int) -> float:          # slot's distance behind the chain leader
        if rid not in off:
            r = by_id[rid]
            off[rid] = 0.0 if r.role == "leader" or r.leader not in by_id else \
                behind(r.leader) - r.separation * math.cos(r.bearing)
        return off[rid]

    for r in scn.robots:
        behind(r.id)
    pending = sorted(by_id, key=lambda rid: (off[rid], rid))
    placed: dict[int, int] = {}
    rank_of_root: dict[int, int] = {}
    while pending:
        for rid in pending:                  # the nearest whose leader is placed
            r = by_id[rid]
            if r.role == "leader" or r.leader not in by_id or r.leader in placed:
                break
        pending.remove(rid)
        root = rid
        while by_id[root].role != "leader" and by_id[root].leader in by_id:
            root = by_id[root].leader
        k = rank_of_root.get(root, -1) + 1
        rank_of_root[root] = k
        placed[rid] = k
    return {r.id: COLUMN_SPACING * (placed[r.id] - placed[r.leader])
            for r in scn.robots if r.role == "follower" and r.leader in by_id}


def slot_point(xl, yl, thl, separation, bearing, d=0.0):
    """Eq. (22): the follower's desired position from its leader's pose."""
    return (xl - d * math.cos(thl) + separation * math.cos(bearing + thl),
            yl - d * math.sin(thl) + separation * math.sin(bearing + thl))


def slot_velocity(thl, vl, wl, separation, bearing, d=0.0):
    """Time derivative of eq. (22) along the leader's unicycle motion."""
    a = bearing + thl
    return (vl * math.cos(thl) + wl * (d * math.sin(thl) - separation * math.sin(a)),
            vl * math.sin(thl) + wl * (-d * math.cos(thl) + separation * math.cos(a)))


def speed_bound(near, ct: float, st: float) -> float:
    """The largest forward speed along the heading (ct, st) that keeps every barrier
    condition in ``near`` ((dx, dy, reach, ovx, ovy, brake): reference minus centre, radius +
    body + margin, the other's velocity).  A unicycle moves along its heading, not along
    u, so u meeting n . (u - v_o) >= -gamma h does not make the robot's own motion meet
    it (while it turns toward u it may still head into the other)."""
    bound = math.inf
    for nx, ny, need, ovx, ovy in conditions(near):     # -need: the closing limit
        toward = -(nx * ct + ny * st)              # > 0: the heading closes the distance
        if toward > 1e-9:
            bound = min(bound, max(0.0, (-need + nx * ovx + ny * ovy) / toward))
    return bound


def closing_limit(h: float, brake: float) -> float:
    """The speed at which the robot may close a barrier distance h: GAMMA h toward an
    obstacle (``brake`` 0); toward another robot (``brake`` > 0: our deceleration limit)
    half of it, the other robot running the same filter (each takes half of the closing
    speed), and no more than stops our half within h/2 at ``brake``
    (sqrt(brake h / 2)): the first-order condition alone asks, at a robot's top speed,
    for more deceleration than the reference has, and two robots closing at full speed
    then run into each other."""
    if brake <= 0.0:
        return GAMMA * h
    return min(0.5 * GAMMA * h, math.sqrt(0.5 * brake * max(0.0, h)))


def obstacles_near(x: float, y: float, obstacles, body: float, margin: float) -> list:
    """Barrier conditions (dx, dy, reach, ovx, ovy, 0) of the obstacles near (x, y)
    (per-axis box): reference minus centre; reach = radius + body + margin."""
    far = body + margin + SENSE_RANGE
    near = []
    for cx, cy, ro, ovx, ovy in obstacle_rows(obstacles):
        box = ro + far
        dx = x - cx
        if abs(dx) < box:
            dy = y - cy
            if abs(dy) < box:
                near.append((dx, dy, ro + body + margin, ovx, ovy, 0.0))
    return near


def barrier_filter(ux: float, uy: float, near) -> tuple[float, float, bool]:
    """Apply the barrier conditions in ``near`` in order, each to the u left by the
    previous one: n . (u - v_o) >= -closing_limit(h), a violation fixed by the smallest
    push along n.  Returns (ux, uy, whether any condition changed u).

    A later push can undo an earlier condition (two that pull apart: a disc beside a
    robot).  The u left then heads into the first, and the speed bound along the
    heading stops the robot there for good (team-92: a follower on a disc's margin with a
    robot ahead of it).  So where the in-order u leaves a condition unmet, u is instead
    the nearest to the desired one that meets them all (``nearest_meeting_all``); where
    none meets them all, the in-order u stays."""
    filtered = False
    ux0, uy0 = ux, uy
    conds = conditions(near)
    for nx, ny, need, ovx, ovy in conds:
        rate = nx * (ux - ovx) + ny * (uy - ovy)
        if rate < need:                      # the smallest push along n
            ux += (need - rate) * nx
            uy += (need - rate) * ny
            filtered = True
    if filtered and not meets_all(ux, uy, conds):
        best = nearest_meeting_all(ux0, uy0, conds)
        if best is not None:
            ux, uy = best
    return ux, uy, filtered


MEET_TOLERANCE = 1e-9      # m/s: a condition short by no more than this is met


def conditions(near) -> list[tuple[float, float, float, float, float]]:
    """The barrier conditions in ``near`` within SENSE_RANGE, as (nx, ny, need, ovx,
    ovy): u must have n . (u - v_o) >= need."""
    out = []
    hypot = math.hypot
    for dx, dy, reach, ovx, ovy, brake in near:
        dc = hypot(dx, dy)
        h = dc - reach
        if h > SENSE_RANGE or dc < 1e-9:
            continue
        need = -GAMMA * h if brake <= 0.0 else -closing_limit(h, brake)
        out.append((dx / dc, dy / dc, need, ovx, ovy))
    return out


def meets_all(ux: float, uy: float, conds) -> bool:
    return all(nx * (ux - ovx) + ny * (uy - ovy) >= need - MEET_TOLERANCE
               for nx, ny, need, ovx, ovy in conds)


def nearest_meeting_all(ux: float, uy: float, conds) -> tuple[float, float] | None:
    """The u nearest to (ux, uy) that meets every condition, None if none does.  Each
    is a half-plane n . u >= need + n . v_o; in 2-D the nearest point lies on at most
    two of their boundaries: the projection onto one, or the corner of two, whichever
    meets all and is nearest (a handful of conditions, so trying them all is cheap)."""
    halves = [(nx, ny, need + nx * ovx + ny * ovy) for nx, ny, need, ovx, ovy in conds]
    best, best_d = None, math.inf
    for nx, ny, c in halves:                 # one condition active
        short = c - (nx * ux + ny * uy)
        if short > 0.0 and short * short < best_d:
            px, py = ux + short * nx, uy + short * ny
            if meets_all(px, py, conds):
                best, best_d = (px, py), short * short
    for i, (ax, ay, ca) in enumerate(halves):  # two active: their corner
        for bx, by, cb in halves[i + 1:]:
            det = ax * by - ay * bx
            if abs(det) < 1e-12:
                continue
            px, py = (ca * by - ay * cb) / det, (ax * cb - ca * bx) / det
            d = (px - ux) ** 2 + (py - uy) ** 2
            if d < best_d and meets_all(px, py, conds):
                best, best_d = (px, py), d
    return best


def robots_near(x: float, y: float, neighbours, body: float, margin: float,
                brake: float) -> list:
    """Barrier conditions (dx, dy, reach, 0, 0, brake) of the other robots near (x, y)
    (per-axis box); ``neighbours``: (K, 2) xy, an array or a list of pairs; ``brake``:
    our deceleration limit (closing_limit)."""
    pairs = neighbours
    if not isinstance(pairs, list) and hasattr(pairs, "tolist"):    # numpy (K, 2)
        pairs = pairs.tolist()
    reach = 2 * body + margin
    box = reach + SENSE_RANGE
    out = []
    for nx, ny in pairs:
        dx = x - nx
        if abs(dx) < box:
            dy = y - ny
            if abs(dy) < box:
                out.append((dx, dy, reach, 0.0, 0.0, brake))
    return out


class FollowerPlanner:
    def __init__(self, start, separation: float, bearing: float, cfg: dict,
                 body_radius: float, castor_offset: float = 0.0, reach: float = 0.0):
        """``reach``: the farthest slot of the robots that follow this one (chains); a
        follower that leads others limits its own turning like a leader does."""
        self.x, self.y, self.theta = (float(v) for v in start)
        self.v = self.w = 0.0
        self.a = self.alpha = 0.0    # the reference's accelerations (formation.core.ramp)
        self.l, self.psi, self.d = separation, bearing, castor_offset
        self.k_slot = cfg["k_slot"]
        self.margin = cfg["safety_margin"]
        self.max_speed = cfg["max_speed"]
        self.max_turn_rate = cfg["max_turn_rate"]
        self.max_accel = cfg["max_accel"]
        self.body = body_radius
        self.reach = reach
        self.angular_accel = ANGULAR_ACCEL
        if reach > 0:
            self.angular_accel = min(ANGULAR_ACCEL, 2.0 * cfg["max_accel"] / reach)
        self.jerk, self.angular_jerk = JERK, ANGULAR_JERK    # formation.core.ramp
        self.filtered = False        # the safety filter changed u on the last tick
        self._near: list = []        # its barrier conditions (dx, dy, reach, ovx, ovy, brake)
        self.slot_xy = (self.x, self.y)      # the commanded slot of the last tick (step)
        self.nominal_xy = self.slot_xy       # its eq.-(22) slot
        self.column = None           # m behind the leader in the column; None: no contraction
        self.contract = 0.0          # blend weight toward the column place (0..1)
        self.trail = Trail()         # the leader's positions
        self.siblings: list = []     # (l, psi) of every direct follower of our leader (set_siblings)
        self._sibling_reach = separation
        self.make_way = MakeWay(body_radius + self.margin, self.max_speed,   # movers
                                2 * body_radius + self.margin)

    def free_turning(self) -> None:
        """Turn like a follower no other robot's slot turns with (Agent.use_chain_frame)."""
        self.reach = 0.0
        self.angular_accel = ANGULAR_ACCEL

    def set_siblings(self, siblings) -> None:
        """(l, psi) of every direct follower of our leader, this one included."""
        self.siblings = list(siblings)
        self._sibling_reach = max([self.l] + [l for l, _ in self.siblings])

    def _unsafe(self, leader, sx, sy, obstacles, frame_heading: float) -> bool:
        """A slot of the sibling group (this follower's and its leader's other direct
        followers', ``siblings``), at the leader's pose now or CONTRACT_AHEAD s ahead,
        lies within body + margin of a static disc (the barrier keeps a follower out of
        it), or the disc's body cuts the straight way to it from the leader; or a disc
        cuts the way from this follower to its own slot (it is behind the disc).  The
        siblings evaluate the same condition, so the group contracts together and each
        takes its place in the column from the side it is on.  ``frame_heading``: what
        the slots' l-psi offsets turn with (``slot_motion``)."""
        if not obstacles:
            return False
        need, body = self.body + self.margin, self.body
        lx, ly, th = leader.x, leader.y, leader.theta
        ahead = max(0.0, leader.v) * CONTRACT_AHEAD
        fx, fy = self.x, self.y
        box = need + self._sibling_reach + ahead + max(abs(sx - fx), abs(sy - fy)) + 0.5
        rows = [(cx, cy, ro) for cx, cy, ro, ovx, ovy in obstacles
                if not (ovx or ovy)                # a mover is passed, not squeezed through
                and abs(cx - lx) < box + ro and abs(cy - ly) < box + ro]
        if not rows:
            return False
        ax, ay = lx + ahead * math.cos(th), ly + ahead * math.sin(th)
        for cx, cy, ro in rows:
            if segment_gap(fx, fy, sx, sy, cx, cy) < ro + body:
                return True
        for px, py in ((lx, ly), (ax, ay)) if ahead > 0.05 else ((lx, ly),):
            for l, psi in self.siblings or ((self.l, self.psi),):
                qx, qy = slot_point(px, py, frame_heading, l, psi, self.d)
                for cx, cy, ro in rows:
                    if (math.hypot(qx - cx, qy - cy) < ro + need
                            or segment_gap(px, py, qx, qy, cx, cy) < ro + body):
                        return True
        return False

    def _contracted(self, leader, motion, obstacles, dt: float, frame_heading: float):
        """The commanded slot motion: eq. (22)'s blended toward the column place."""
        self.trail.add(leader.x, leader.y)
        sx, sy, vx, vy, rate = motion
        if self._unsafe(leader, sx, sy, obstacles, frame_heading):
            self.contract = min(1.0, self.contract + CONTRACT_RATE * dt)
        else:
            self.contract = max(0.0, self.contract - EXPAND_RATE * dt)
        a = self.contract
        if a <= 0.0:
            return motion
        cx, cy, ch = self.trail.point(leader.x, leader.y, leader.theta, self.column)
        sp = max(0.0, leader.v)
        cvx, cvy = sp * math.cos(ch), sp * math.sin(ch)
        b = 1.0 - a
        return (b * sx + a * cx, b * sy + a * cy, b * vx + a * cvx, b * vy + a * cvy, b * rate)

    def slot_motion(self, leader, frame=None) -> tuple[float, float, float, float, float]:
        """Slot position (eq. 22), its velocity, and the rotation rate of that velocity.

        ``frame``: (heading, turn rate) the l-psi offset is turned by (the chain's root
        leader's, see ``Agent.chain_frame``); None: the leader's own, as eq. (22) has it.
        Velocity: eq. (22) differentiated, the leader moving as a unicycle and the offset
        turning with the frame.  Rotation rate (heading feed-forward): p'' = v w h_perp
        - w_f^2 r_slot, accelerations neglected.
        """
        th, v, w = leader.theta, leader.v, leader.w
        fth, fw = (th, w) if frame is None else frame
        ct, st = math.cos(th), math.sin(th)
        a = self.psi + fth
        rx = -self.d * math.cos(fth) + self.l * math.cos(a)      # slot offset from the leader
        ry = -self.d * math.sin(fth) + self.l * math.sin(a)
        vx, vy = v * ct - fw * ry, v * st + fw * rx
        sp2 = vx * vx + vy * vy
        rate = 0.0
        if sp2 >= 0.0025:
            ax = -v * w * st - fw * fw * rx
            ay = v * w * ct - fw * fw * ry
            rate = (vx * ay - vy * ax) / sp2
        return leader.x + rx, leader.y + ry, vx, vy, rate

    def desired_velocity(self, motion, obstacles, neighbours, way=None) -> tuple[float, float]:
        """u = slot velocity + k_slot (slot - reference), then the safety filter; ``way``
        (a velocity making way for a mover, formation.core.make_way) in place of the first.

        ``obstacles``: a ``World.at(t)`` tuple or its ``obstacle_rows``;
        ``neighbours``: (K, 2) xy of the other robots, an array or a list of pairs.
        Obstacles and robots near the reference (per axis) each give one barrier
        condition; the conditions are applied in that order, each to the u left by the
        previous one (so the order is part of the result), unless that leaves one unmet
        (barrier_filter)."""
        sx, sy, fvx, fvy, _ = motion
        x, y = self.x, self.y
        if way is None:
            ux = fvx + self.k_slot * (sx - x)
            uy = fvy + self.k_slot * (sy - y)
        else:
            ux, uy = way
        near = obstacles_near(x, y, obstacles, self.body, self.margin)
        if neighbours is not None:
            near += robots_near(x, y, neighbours, self.body, self.margin, self.max_accel)
        ux, uy, self.filtered = barrier_filter(ux, uy, near)
        self._near = near
        return ux, uy

    def reset_to(self, own) -> None:
        """The reference restarts at the robot's own state (Agent.resume), its speeds
        within the reference limits (the reference never reverses)."""
        self.x, self.y, self.theta = float(own.x), float(own.y), float(own.theta)
        self.v = min(self.max_speed, max(0.0, float(own.v)))
        self.w = min(self.max_turn_rate, max(-self.max_turn_rate, float(own.w)))
        self.a = self.alpha = 0.0

    def hold(self, dt: float):
        """No usable leader pose: decelerate the reference to a controlled stop."""
        return self._advance(0.0, 0.0, dt)

    def step(self, leader, obstacles, neighbours, dt: float, frame=None):
        """Advance the follower's reference by dt; returns (x, y, theta, v, w).

        ``frame``: see ``slot_motion``.  The slot of this tick is kept in ``self.slot_xy``."""
        obstacles = obstacle_rows(obstacles)          # converted once for this tick
        motion = self.slot_motion(leader, frame)
        rest_heading = leader.theta if frame is None else frame[0]
        self.nominal_xy = motion[:2]
        if self.column is not None:
            motion = self._contracted(leader, motion, obstacles, dt, rest_heading)
        self.slot_xy = motion[:2]
        standing = abs(leader.v) < REST and abs(leader.w) < REST
        # a mover that would hit us standing is made way for; a follower whose slot moves
        # makes way once the slot itself would be run over (it lies across the mover's
        # way, e.g. beside a leader that makes way) or the mover would hit us on our way
        # to the slot, as if it stood; otherwise its leader keeps the formation clear and
        # the barrier filter guards it
        way = None
        sx, sy, svx, svy = motion[:4]
        k = self.k_slot
        if (standing or self.make_way.sides
                or self.make_way.threatened(sx, sy, obstacles, svx, svy)
                or self.make_way.threatened(self.x, self.y, obstacles, svx + k * (sx - self.x),
                                            svy + k * (sy - self.y))):
            way = self.make_way.step(self.x, self.y, self.theta, obstacles,
                                     neighbours if neighbours is not None else (), (sx, sy))
            if way == (0.0, 0.0) and not standing:
                way = None
        else:
            self.make_way.active = False
        ux, uy = self.desired_velocity(motion, obstacles, neighbours, way)
        if (standing and way is None and not self.filtered
                and math.hypot(motion[0] - self.x, motion[1] - self.y) < ALIGN_RADIUS):
            # at rest in the slot: take the leader's (or the chain frame's) heading, the
            # formation at rest, which places our own followers' slots where it has them
            err = wrap(rest_heading - self.theta)
            return self._advance(0.0, self._turn(err), dt)
        speed = math.hypot(ux, uy)
        ct, st = math.cos(self.theta), math.sin(self.theta)
        if speed > 1e-3:
            heading = math.atan2(uy, ux)
            err = wrap(heading - self.theta)
            turn = self._turn(err)
            if math.cos(err) > 0.0:
                v_des = ux * ct + uy * st                    # eq. (11), k_p = 1
                if self.filtered:
                    v_des = min(v_des, speed_bound(self._near, ct, st))
                w_des = motion[4] + turn
            elif (math.hypot(motion[0] - self.x, motion[1] - self.y) < WAIT_RADIUS
                  and not self.filtered and way is None):
                v_des = w_des = 0.0                          # slot just behind: let it come
            else:                                            # turn toward u, then drive
                v_des = 0.0
                w_des = turn
        else:
            v_des = w_des = 0.0
        return self._advance(v_des, w_des, dt)

    def _turn(self, err: float) -> float:
        """Turn rate toward a heading ``err`` away, no faster than the angular-acceleration
        limit can brake."""
        return math.copysign(min(K_THETA * abs(err),
                                 math.sqrt(1.6 * self.angular_accel * abs(err))), err)

    def _advance(self, v_des: float, w_des: float, dt: float):
        v, w, th = self.v, self.w, self.theta
        max_speed, reach = self.max_speed, self.reach
        w_max = self.max_turn_rate
        if reach > 0:           # keep the slots of our own followers followable
            w_max = min(w_max, max(0.5, (max_speed - v) / reach))
        v_des = min(max_speed, max(0.0, v_des))
        w_des = min(w_max, max(-w_max, w_des))
        v, self.a = ramp(v, self.a, v_des, self.max_accel, self.jerk, dt, brake_now=True)
        w, self.alpha = ramp(w, self.alpha, w_des, self.angular_accel, self.angular_jerk, dt)
        th_mid = th + 0.5 * w * dt
        self.x = x = self.x + v * math.cos(th_mid) * dt
        self.y = y = self.y + v * math.sin(th_mid) * dt
        self.theta = th = wrap(th + w * dt)
        self.v, self.w = v, w
        return x, y, th, v, w
