"""Leader path planner: incremental artificial potential field with a vortex term (section 2).

Every tick the planner evaluates the field at its reference pose and advances that
reference like a unicycle; the result is the leader's reference (x, y, theta, v, w).

* attractive field, parabolic within 1 m of the goal and conic beyond (eq. 4, 9);
* Khatib repulsion from each obstacle within the influence distance rho_0 of the
  (inflated) body surfaces, multiplied by the GNRON factor (rho_g / rho_0)^2 when the
  goal is nearer than rho_0, so the goal stays reachable beside an obstacle;
* a moving obstacle repels from where it will be at the time of closest approach
  (within a 3 s horizon) to a leader that goes on at its cruise speed;
* vortex (De Luca & Oriolo): the repulsive force rotated by 90 degrees, in one rotation
  sense that is chosen when the robot enters the influence of an obstacle cluster and
  held until it has left all of them -- so the robot walks round a wall instead of
  stalling in the local minimum in front of it;
* eq. (11): v = k_p (u . heading), w = k_theta (atan2(u) - theta), clipped to the
  speed and turn-rate limits and rate-limited (max_accel; the turn rate by its angular
  acceleration and a bounded jerk, formation.core.ramp);
* heading for the goal in free space (and within 1 m of it anywhere), the speed is no
  more than lets the turn-rate limit curve onto the goal on one arc, so a leader whose
  formation limits its turn rate does not overshoot and curl back round the goal, which
  swings the whole formation round at the end;
* the leader waits for its followers: with ``lag`` the largest distance of a direct
  follower from its slot, the forward speed and the turn rate are scaled by
  1 - (lag - WAIT_FROM) / WAIT_SPAN (clipped to [0, 1]), so a follower that fell behind (a leader-pose outage, a freeze)
  catches up instead of chasing a leader that drives on.  WAIT_FROM is above what
  dodging a moving obstacle takes (0.92 m in paper-dynamic-fast).
* progress monitoring: a reference that has not come PROGRESS_GAIN nearer the goal in
  PROGRESS_WINDOW s of driving (waiting for followers does not count) is in a local
  minimum of the field (a loop or a dead stop).  It then follows the guide
  (formation.core.guide: a navigation function over the static obstacles, made with
  the planner) toward a carrot LOOK_AHEAD down it, the moving obstacles still repelling
  it and a barrier filter (formation.core.slot) keeping it off the static ones, until
  it is nearer the goal (in cost-to-go) than the best the field reached, by
  PROGRESS_GAIN, and the straight way to the goal is beyond the field's influence of
  every known disc: then the field finishes.  Not as soon as the way is open to the
  formation: discs beside an open way can still hold the field (repulsion within
  ``influence`` beats the attraction), and handing back there drops the leader into
  the minimum it just left, round and round; past the field's best, every escape ends
  nearer the goal than the last.  If the goal cannot be reached, or the guide makes no
  progress for GIVE_UP_WINDOW s, the leader stops where it is and ``outcome`` says
  ``no_progress`` (an honest stop, not a wander until the time runs out).  A field
  that makes progress is never overridden, so the paper's scenes run the paper's
  planner.
"""
from __future__ import annotations

import math

from .angles import wrap
from .make_way import MakeWay
from .ramp import ANGULAR_JERK, JERK, ramp
from .slot import barrier_filter, obstacles_near, robots_near, speed_bound
from .world import obstacle_rows

HORIZON = 3.0            # s, look-ahead for moving obstacles
ANGULAR_ACCEL = 2.0      # rad/s^2, reference angular-acceleration limit
SLOT_SPEED_SHARE = 0.6   # share of the followers' top speed a turning leader may ask of a slot
JERK_REACH = 1.5         # m: slots within it may see a turn's onset with a follower's jerk
HELD_SPEED = 0.05         # m/s: a leader's reference below this, and asked for no more, is
                          # held at rest (step: it makes way for a mover)
WAIT_FROM = 1.0          # m: a follower this far from its slot starts to slow the leader
WAIT_SPAN = 1.0          # m more and the leader stops for it
HEARD_WITHIN = 0.5       # s: only a follower heard from this recently is waited for
PROGRESS_WINDOW = 15.0   # s of driving without PROGRESS_GAIN toward the goal: a local minimum
PROGRESS_GAIN = 0.5      # m
GIVE_UP_WINDOW = 60.0    # s the guide may go without PROGRESS_GAIN along it
LOOK_AHEAD = 1.5         # m, carrot distance down the guide
ARC_SPARE = 3.0          # free-space arcs (wide_arcs): radius at least this times the reach


class LeaderPlanner:
    def __init__(self, start, goal, cfg: dict, clearance: float, reach: float = 0.0,
                 follower_speed: float = 1.0, follower_accel: float = 1.0,
                 body: float = 0.2, robot_margin: float = 0.3):
        """``clearance``: radius kept clear around the reference path (body + formation).

        ``reach``: the largest separation of a follower.  Turning the leader at w moves a
        slot at w * reach, so the turn rate and angular acceleration are limited to what
        the followers can follow (``follower_speed``, ``follower_accel``).
        """
        self.x, self.y, self.theta = (float(v) for v in start)
        self.v = self.w = 0.0
        self.alpha = 0.0           # the turn rate's acceleration (formation.core.ramp)
        self.gx, self.gy = goal
        self.cfg = cfg
        self.clearance = clearance
        self.reach = reach
        self.wide_arcs = False    # free-space arcs of at least ARC_SPARE x reach (_wide_arc)
        self.follower_speed = follower_speed
        self.body, self.robot_margin = body, robot_margin     # for the other robots
        self.angular_accel = ANGULAR_ACCEL
        self.angular_jerk = ANGULAR_JERK
        if reach > 0:
            self.angular_accel = min(ANGULAR_ACCEL, 0.5 * follower_accel / reach)
            # a slot at the reach sees the turn's jerk times the reach as its sideways jerk,
            # which its follower's ramp follows late, and a slot farther than JERK_REACH
            # is reached through more followers, each late: it gets JERK_REACH / reach of
            # a follower's jerk, so deep chains start turning gently and narrow teams not
            self.angular_jerk = min(ANGULAR_JERK, JERK * JERK_REACH / (reach * reach))
        self.sense = 0            # vortex rotation sense: 0 = free, +1 ccw, -1 cw
        self.stalled_time = 0.0
        self.arrived = False
        self.guide = None         # NavigationField over the static obstacles (set_guide)
        self.guide_missing = False  # set_guide(None): the known obstacles close the way
        self.escapes = 0          # times the monitor handed over to the guide
        self.mode = "field"       # "field" -> "guide" (local minimum) -> "stopped"
        self._best = math.inf
        self._since = 0.0         # s of driving since the last PROGRESS_GAIN
        self._handback = math.inf  # cost-to-go the guide must pass to hand back (_progress)
        self._repelled = False    # an obstacle was within the field's influence (field)
        self._own_limits = False  # making way: turn at the leader's own limits (_stand)
        self.make_way = MakeWay(body + robot_margin, cfg["max_speed"],   # standing (_stand)
                                2 * body + robot_margin)
        self._home = (self.gx, self.gy)   # where a standing leader stands: its goal, or
                                          # where it stopped
        self.rest_heading = self.theta    # and its heading there (set when it comes to stand)

    def set_guide(self, guide) -> None:
        """The guide (formation.core.guide.NavigationField) for local minima; None if
        the known obstacles close every way to the goal."""
        self.guide = guide
        self.guide_missing = guide is None

    @property
    def outcome(self) -> str | None:
        """``no_progress`` once the leader gave up (see the module docstring)."""
        return "no_progress" if self.mode == "stopped" else None

    def _progress(self, dt: float, waiting: bool) -> None:
        """Progress monitor: field -> guide -> stopped."""
        if self.arrived or self.mode == "stopped" or waiting:
            return
        if self.guide is not None:                   # cost-to-go: a detour round a disc
            d = self.guide.value(self.x, self.y)     # is progress
        else:
            d = math.hypot(self.gx - self.x, self.gy - self.y)
        if (self.mode == "guide" and d < self._handback      # the field finishes only
                and self.guide.open_to_goal(self.x, self.y, self._field_reach())):
            self.mode, self._since = "field", 0.0        # where no known disc holds it
        if d < self._best - PROGRESS_GAIN:
            self._best, self._since = d, 0.0
            return
        self._since += dt
        window = GIVE_UP_WINDOW if self.mode == "guide" else PROGRESS_WINDOW
        if self._since < window:
            return
        if self.mode == "field" and self.guide is not None:
            self.mode, self._since = "guide", 0.0
            self.escapes += 1
            self._handback = self._best - PROGRESS_GAIN
            self._best = self.guide.value(self.x, self.y)
        elif self.mode == "field" and not self.guide_missing:
            self._since = 0.0        # no guide was set: the field alone, as the paper
        else:
            self.mode = "stopped"
            self._home = (self.x, self.y)
            self.rest_heading = self.theta

    def _field_reach(self) -> float:
        """Distance from a disc surface within which the field feels the disc: a minimum
        of the field can lie on a straight way that is open to the formation (discs
        beside it repel more than the goal attracts), so the guide hands back only
        where the way keeps this far from every disc."""
        return self.clearance + self.cfg["influence"]

    def reset_to(self, own) -> None:
        """The reference restarts at the robot's own state (Agent.resume), its speeds
        within the reference limits (the reference never reverses)."""
        c = self.cfg
        self.x, self.y, self.theta = float(own.x), float(own.y), float(own.theta)
        self.v = min(c["max_speed"], max(0.0, float(own.v)))
        self.w = min(c["max_turn_rate"], max(-c["max_turn_rate"], float(own.w)))
        self.alpha = 0.0
        self.stalled_time = 0.0

    def _attraction(self, guided: bool):
        """(f_x, f_y, e_x, e_y, distance) of the attraction (eq. 9): toward the goal, or
        on the guide toward its carrot; paraboloid within 1 m of it, conic beyond."""
        k = self.cfg["k_att"]
        gx, gy = self.gx, self.gy
        if guided:
            gx, gy = self.guide.carrot(self.x, self.y, LOOK_AHEAD)
        ex, ey = gx - self.x, gy - self.y
        dist = math.hypot(ex, ey)
        if guided and math.hypot(self.gx - self.x, self.gy - self.y) > 1.0:
            dist = max(dist, 1.0 + 1e-9)          # conic toward the carrot: full speed
        if dist <= 1.0:
            return k * ex, k * ey, ex, ey, dist
        return k * ex / dist, k * ey / dist, ex, ey, dist

    def field(self, obstacles) -> tuple[float, float]:
        """Desired Cartesian velocity u (m/s) at the reference position (eq. 9 + vortex).

        ``obstacles``: a ``World.at(t)`` tuple or its ``obstacle_rows``.  On the
        guide (mode "guide") the attraction is toward the carrot down the guide and only
        the moving obstacles repel (step's barrier filter keeps off the static ones)."""
        c = self.cfg
        guided = self.mode == "guide"
        fx, fy, ex, ey, dist = self._attraction(guided)
        rho0 = c["influence"]
        rx = ry = 0.0            # sum of repulsive (radial) forces
        side = 0.0               # which side of the goal line the active obstacles lie on
        active = False
        # a mover's closest approach is the one at our cruise speed on our heading: "where
        # is it when I pass, if I go on", not at the speed of this tick, which the
        # repulsion then changes (a period-2 swing of the reference's speed beside movers;
        # and a leader that had slowed saw the mover reach it and stopped and turned)
        vx, vy = c["max_speed"] * math.cos(self.theta), c["max_speed"] * math.sin(self.theta)
        clearance = self.clearance
        for cx, cy, ro, ovx, ovy in obstacle_rows(obstacles):
            if guided and not (ovx or ovy):
                continue
            if ovx or ovy:       # moving: position at closest approach within the horizon
                px, py = cx - self.x, cy - self.y
                dvx, dvy = ovx - vx, ovy - vy
                dv2 = dvx * dvx + dvy * dvy
                tca = min(HORIZON, max(0.0, -(px * dvx + py * dvy) / dv2)) if dv2 > 1e-9 else 0.0
                cx, cy = cx + ovx * tca, cy + ovy * tca
            dx, dy = self.x - cx, self.y - cy
            dc = math.hypot(dx, dy)
            rho = dc - ro - clearance
            if rho >= rho0 or dc < 1e-9:
                continue
            active = True
            rho = max(rho, 0.02)
            nx, ny = dx / dc, dy / dc
            inv = 1.0 / rho - 1.0 / rho0
            mag = c["k_rep"] * inv / (rho * rho)
            if dist < rho0:                                  # GNRON
                g = dist / rho0
                mag *= g * g
                pull = c["k_rep"] * inv * inv * dist / (rho0 * rho0)
                if dist > 1e-9:
                    fx += pull * ex / dist
                    fy += pull * ey / dist
            rx += mag * nx
            ry += mag * ny
            side += mag * (ex * (-dy) - ey * (-dx))          # cross(goal dir, to obstacle)
        self._repelled = active
        if c["vortex"] and active:
            if self.sense == 0:
                self.sense = 1 if side >= 0.0 else -1
            s = self.sense
            fx += rx - s * ry                                # radial + rotated (vortex)
            fy += ry + s * rx
        else:
            if not active:
                self.sense = 0
            fx += rx
            fy += ry
        norm = math.hypot(fx, fy)
        scale = c["max_speed"] / max(norm, 1.0)
        return fx * scale, fy * scale

    def _arc_speed(self, radius: float) -> float:
        """The top speed v at which the turn rate allowed at v, w_max(v), still curves on an
        arc of ``radius``: v <= w_max(v) radius.  w_max falls as v rises (the slots' share
        of the followers' speed), so the bound is solved at its fixed point, not evaluated
        at the current v: evaluated there, a radius above the reach overshoots it down and
        up on alternate ticks, a +-max_accel bang of the reference that the torques follow."""
        cap = self.cfg["max_turn_rate"] * radius
        if self.reach > 0:            # w_max(v) = clip((S - v) / reach, 0.05, max_turn_rate)
            fixed = SLOT_SPEED_SHARE * self.follower_speed * radius / (self.reach + radius)
            cap = min(cap, max(0.05 * radius, fixed))
        return cap

    def _wide_arc(self, w_des: float, dist: float, off: float) -> float:
        """With ``wide_arcs`` (a formation whose chains all turn with this leader's frame,
        Agent.use_chain_frame), in free space turn on arcs of radius v / w at least
        ARC_SPARE times the formation's reach, or the widest arc that still curves onto
        the goal (1 m short of it) if that is less: on a tighter arc a slot far behind
        swings across the turn faster than its robot can turn after it, and one on the
        inner side beyond the arc's centre would have to move backwards, which a
        follower's reference never does."""
        if not self.wide_arcs or self.reach <= 0.0:
            return w_des
        r = self.reach * ARC_SPARE
        if off > 1e-3:                    # no wider than still curves onto the goal
            r = min(r, (dist - 1.0) / (2.0 * off))
        if r <= 1.0:
            return w_des
        w_arc = self.v / r
        return min(w_arc, max(-w_arc, w_des))

    def _stand(self, rows, neighbours) -> tuple[float, float]:
        """(v_des, w_des) of a leader that stands (at its goal, or stopped): it makes way
        for a mover that would hit it (formation.core.make_way), and goes home after.
        ``rows``: the obstacles' ``obstacle_rows``."""
        c = self.cfg
        u = self.make_way.step(self.x, self.y, self.theta, rows,
                               neighbours if neighbours is not None else (), self._home)
        if u is not None and u != (0.0, 0.0):
            return self._escape(u, rows, neighbours)
        home = u is None
        w_max = self._turn_limit()
        if home:                                       # home, on the attraction (eq. 9)
            ex, ey = self._home[0] - self.x, self._home[1] - self.y
            d = math.hypot(ex, ey)
            if d <= 0.25 * c["goal_tolerance"]:      # home: face as it came to stand, so
                err = wrap(self.rest_heading - self.theta)   # the formation at rest is
                if abs(err) < 1e-3:                  # where it was before it made way
                    return 0.0, 0.0
                # in the chain frame the slots keep the rest heading (Agent.step), so
                # the turn swings none of them: the leader's own limits
                self._own_limits = self.wide_arcs
                w_max = c["max_turn_rate"] if self.wide_arcs else self._turn_limit()
                return 0.0, min(w_max, max(-w_max, c["k_theta"] * err))
            k = c["k_att"] / max(d, 1.0)
            u = (k * ex, k * ey)
        return self._drive(u, rows, neighbours, w_max, (d, ex, ey) if home else None)

    def _escape(self, u, rows, neighbours) -> tuple[float, float]:
        """(v_des, w_des) along a velocity that makes way for a mover: its own safety
        first, so it turns at its own limits; the slots swing, and the followers make way
        for themselves."""
        self._own_limits = True
        return self._drive(u, rows, neighbours, self.cfg["max_turn_rate"], None)

    def _drive(self, u, rows, neighbours, w_max: float, home) -> tuple[float, float]:
        """(v_des, w_des) toward the velocity ``u`` through the barrier filter; ``home``:
        (distance, ex, ey) to the place it goes back to, on one arc."""
        c = self.cfg
        near = obstacles_near(self.x, self.y, rows, self.body, self.robot_margin)
        if neighbours is not None and len(neighbours):
            near += robots_near(self.x, self.y, neighbours, self.body, self.robot_margin,
                                c["max_accel"])
        ux, uy, _ = barrier_filter(u[0], u[1], near)
        if math.hypot(ux, uy) < 1e-6:
            return 0.0, 0.0
        ct, st = math.cos(self.theta), math.sin(self.theta)
        v_des = min(c["max_speed"], max(0.0, c["k_p"] * (ux * ct + uy * st)))   # eq. (11)
        if near:
            v_des = min(v_des, speed_bound(near, ct, st))
        w_des = c["k_theta"] * wrap(math.atan2(uy, ux) - self.theta)
        if home is not None:    # on one arc, as the field's last metre (step), or it orbits
            d, ex, ey = home
            off = abs(math.sin(wrap(math.atan2(ey, ex) - self.theta)))
            if off > 1e-3:
                v_des = min(v_des, self._arc_speed(d / (2.0 * off)))
        return v_des, min(w_max, max(-w_max, w_des))

    def _turn_limit(self) -> float:
        """The turn rate that keeps every slot's speed within the followers' limit."""
        w_max = self.cfg["max_turn_rate"]
        if self.reach > 0:
            w_max = min(w_max, max(0.05, (SLOT_SPEED_SHARE * self.follower_speed - self.v) / self.reach))
        return w_max

    def step(self, obstacles, dt: float, neighbours=None, lag: float = 0.0):
        """Advance the reference by dt; returns (x, y, theta, v, w).

        ``neighbours`` ((K, 2) xy of the other robots): the forward speed is capped by
        the followers' barrier condition toward each (slot.speed_bound), so a leader
        that turns back into its own formation does not drive into a robot."""
        c = self.cfg
        obstacles = obstacle_rows(obstacles)          # converted once for this tick
        dist = math.hypot(self.gx - self.x, self.gy - self.y)
        waiting = lag > WAIT_FROM
        self._own_limits = False
        if self.arrived or dist <= 0.25 * c["goal_tolerance"]:
            if not self.arrived:
                self.arrived = True
                self.rest_heading = self.theta
            v_des, w_des = self._stand(obstacles, neighbours)
        elif self.mode == "stopped":
            v_des, w_des = self._stand(obstacles, neighbours)
        else:
            ux, uy = self.field(obstacles)
            if self.mode == "guide":
                ux, uy, _ = barrier_filter(
                    ux, uy, obstacles_near(self.x, self.y, obstacles, self.body, self.robot_margin))
            ct, st = math.cos(self.theta), math.sin(self.theta)
            v_des = c["k_p"] * (ux * ct + uy * st)                       # eq. (11)
            speed = math.hypot(ux, uy)
            w_des = c["k_theta"] * wrap(math.atan2(uy, ux) - self.theta) if speed > 1e-6 else 0.0
            v_des = min(c["max_speed"], max(0.0, v_des))
            if lag > WAIT_FROM:                # wait for a follower that fell behind; a
                wait = max(0.0, 1.0 - (lag - WAIT_FROM) / WAIT_SPAN)   # turn moves the slots too
                v_des *= wait
                w_des *= wait
            near = []
            if self.mode == "guide":          # the path cuts no corner into a disc
                near = obstacles_near(self.x, self.y, obstacles, self.body, self.robot_margin)
            if neighbours is not None and len(neighbours):
                near += robots_near(self.x, self.y, neighbours, self.body, self.robot_margin,
                                    c["max_accel"])
            if near:
                v_des = min(v_des, speed_bound(near, ct, st))
            w_max = self._turn_limit()
            w_des = min(w_max, max(-w_max, w_des))
            if dist < 1.0 or (self.mode == "field" and not self._repelled):
                # heading for the goal: no faster than the turn limit can curve onto it on
                # one arc (radius dist / (2 sin off)); faster, the leader overshoots and
                # orbits or curls back, and the formation swings round the goal with it
                off = abs(math.sin(wrap(math.atan2(self.gy - self.y, self.gx - self.x)
                                        - self.theta)))
                if off > 1e-3:
                    v_des = min(v_des, self._arc_speed(dist / (2.0 * off)))
                w_des = self._wide_arc(w_des, dist, off)
            if (self.v < HELD_SPEED and v_des < HELD_SPEED) or self.make_way.sides:
                # held at rest (waiting for a follower, or by the barrier condition): a
                # robot standing still that a mover will hit gets out of its way; the
                # field takes it on from wherever it makes way to
                u = self.make_way.step(self.x, self.y, self.theta, obstacles,
                                       neighbours if neighbours is not None else ())
                if u is not None and u != (0.0, 0.0):
                    v_des, w_des = self._escape(u, obstacles, neighbours)
        # the forward speed is bounded in acceleration only: none of its caps depends on
        # the speed it caps (the arc's is solved at its fixed point, a mover's closest
        # approach is taken at cruise speed); the turn is jerk-bounded for the slots
        dv = c["max_accel"] * dt
        self.v += min(dv, max(-dv, v_des - self.v))
        own = self._own_limits
        self.w, self.alpha = ramp(self.w, self.alpha, w_des,
                                  ANGULAR_ACCEL if own else self.angular_accel,
                                  ANGULAR_JERK if own else self.angular_jerk, dt)
        self.stalled_time = self.stalled_time + dt if (self.v < 0.01 and not self.arrived) else 0.0
        self._progress(dt, waiting)
        th_mid = self.theta + 0.5 * self.w * dt
        self.x += self.v * math.cos(th_mid) * dt
        self.y += self.v * math.sin(th_mid) * dt
        self.theta = wrap(self.theta + self.w * dt)
        return self.x, self.y, self.theta, self.v, self.w
