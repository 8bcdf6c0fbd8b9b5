"""The plant's physics grid: the true robots integrated in whole steps of h, the truth
recorded at every control tick.

A mixin of :class:`plant.process.PlantProcess` (its Plant, axes, t0 and record arrays).
The torque is constant across the steps between two events, so integrating k steps at once
is exactly k fixed 1 kHz steps; a control tick and a watchdog expiry are events.
"""
from __future__ import annotations

import math

import numpy as np

from formation.core.dynamics import wheel_speeds


class PhysicsGrid:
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
