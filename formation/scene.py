"""The ``/scene`` message of a scenario at time t: obstacles where they are (moving ones
moved), the robots' bodies at the given poses, the leaders' goals and the followers'
l-psi slots from their leaders' poses (eq. 22), as a foxglove.SceneUpdate."""
from __future__ import annotations

from protocol import records


def scene_msg(scn, t: float, poses: dict) -> bytes:
    """``poses``: robot id -> (x, y, theta, ...) (the plant's truth, or the simulator's)."""
    from .metrics import obstacle_positions, slot_positions
    cx, cy, r = obstacle_positions(scn, [t])
    obstacles = [(float(cx[0, i]), float(cy[0, i]), float(r[i])) for i in range(len(r))]
    robots, slots, goal = [], [], None
    d = float(scn.robot.get("castor_offset", 0.0))
    for spec in scn.robots:
        p = poses.get(spec.id)
        if p is not None:
            robots.append((spec.id, spec.role, p[0], p[1], p[2]))
        if spec.goal is not None and goal is None:
            goal = spec.goal
        if spec.role == "follower":
            lp = poses.get(spec.leader)
            if lp is not None:
                sx, sy = slot_positions(lp[0], lp[1], lp[2], spec.separation, spec.bearing, d)
                slots.append((spec.id, float(sx), float(sy)))
    return records.scene_msg(records.log_time(t), obstacles, robots, goal, slots,
                             float(scn.robot["body_radius"]))
