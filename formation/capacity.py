"""What a team costs this machine, estimated before a launch starts it.

A robot process's CPU share (of one core) at N robots and clock speed s, measured with
``python -m benchmarks.scale`` on the 2-core development machine (2026-12-16: 11.5 % at
N = 3, 16.4 % at N = 6; every robot receives every pose, so a robot's cost grows with N)
is ``s * (BASE + PER_ROBOT * N)``, the plant's ``s * (PLANT_BASE + PLANT_PER_ROBOT * N)``.
The machine at hand is compared with that one by timing the control core's own step
(``calibrate``), and the figures are scaled by the ratio.  ``formation launch`` warns when
the estimate exceeds HEADROOM of the cores: such a team overruns, and its robots stop
with ``overload`` (formation.core.overload) instead of holding the formation.
"""
from __future__ import annotations

import os
import time

BASE = 0.066              # CPU share of a robot process, without pose traffic
PER_ROBOT = 0.0163        # ... per robot in the team (pose receive load)
PLANT_BASE = 0.10
PLANT_PER_ROBOT = 0.018
REF_STEP_S = 9.8e-6       # calibrate() of paper-static on that machine (2026-12-16)
HEADROOM = 0.8            # share of the cores a team may plan to use


def calibrate(steps: int = 300) -> float:
    """Seconds per Agent.step of paper-static's follower 2, here: always the same
    workload (a scenario's own step costs differ with its formation), so the ratio to
    REF_STEP_S is the machine's speed alone."""
    import numpy as np

    from .core.agent import Agent, State
    from .scenario import load
    from pathlib import Path
    scn = load(Path(__file__).resolve().parents[1] / "scenarios" / "paper-static.toml")
    spec = scn.robot_by_id(2)
    ag = Agent.from_scenario(scn, spec.id)
    lead = scn.robot_by_id(spec.leader).start if spec.role == "follower" else None
    obstacles = (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))
    own, leader = State(*spec.start), (State(*lead, 0.3, 0.0) if lead else None)
    nb = np.zeros((0, 2))
    T = 1.0 / scn.control["rate_hz"]
    best = float("inf")
    for rep in range(3):          # CPU time: the cost, not what other work left us of
        t0 = time.process_time()  # the cores (a wall clock read 31 CPUs for 3 robots at
        for k in range(steps):    # 2x on a machine busy with other runs)
            ag.step((rep * steps + k) * T, own, leader, obstacles, nb)
        best = min(best, (time.process_time() - t0) / steps)
    return best


def estimate(scn, speed: float, step_s: float | None = None) -> dict:
    """Estimated CPU use of the plant and the team (cores), against the cores here."""
    n = len(scn.robots)
    factor = (calibrate() if step_s is None else step_s) / REF_STEP_S
    rate = scn.control["rate_hz"] / 100.0
    robot = speed * rate * factor * (BASE + PER_ROBOT * n)
    plant = speed * rate * factor * (PLANT_BASE + PLANT_PER_ROBOT * n)
    cores = os.cpu_count() or 1
    need = n * robot + plant
    return {"robots": n, "speed": speed, "cores": cores, "machine_factor": round(factor, 2),
            "robot_cpu": round(robot, 3), "need_cores": round(need, 2),
            "fits": need <= HEADROOM * cores}
