"""ODrive-like wheel axis node: state machine, watchdog, estop, encoder (no bytes here).

One :class:`Axis` per wheel.  The plant process feeds it the decoded CANSimple
commands addressed to its node and asks it, at every physics step, for the torque
to apply (``torque(t)``), which is zero unless the axis is in CLOSED_LOOP_CONTROL.

Semantics (a subset of ODrive firmware 0.6 behaviour):

* starts IDLE, no error;
* ``Set_Controller_Mode`` records the control/input mode;
* ``Set_Axis_State(CLOSED_LOOP_CONTROL)`` is accepted only with no active error and
  torque control mode; it (re)starts the watchdog; any other requested state -> IDLE;
* ``Set_Input_Torque`` feeds the watchdog; the set-point is used only in closed loop
  (clamped to the motor's torque limit);
* watchdog: no torque command for ``watchdog_timeout`` s while in closed loop -> error
  WATCHDOG_TIMER_EXPIRED, set-point zeroed, state IDLE until ``Clear_Errors`` and a new
  closed-loop request; meanwhile the axis brakes its wheel with at most ``brake_torque``
  (formation.core.dynamics.watchdog_brake, a VESC-style timeout brake; ``brake_torque``
  0 is ODrive's plain IDLE, the wheel coasts).  A controller that stopped commanding (a
  frozen or dead process) must not leave a frictionless robot coasting into a wall;
* ``Estop`` -> error ESTOP_REQUESTED, state IDLE;
* ``Clear_Errors`` clears the error flags (the state stays IDLE).

The encoder integrates the wheel angle from the true wheel speed the plant gives it.
Set-points and encoder values are axis-side (protocol.can_codec.WHEEL_SIGN: the left
motor is mounted mirrored); ``wheel_torque()`` is the forward-positive wheel torque.
"""
from __future__ import annotations

import math

from formation.core.dynamics import watchdog_brake
from protocol.can_codec import (AXIS_ERROR_ESTOP_REQUESTED as ERROR_ESTOP_REQUESTED,
                                AXIS_ERROR_NONE as ERROR_NONE,
                                AXIS_ERROR_WATCHDOG_TIMER_EXPIRED as ERROR_WATCHDOG_TIMER_EXPIRED,
                                AXIS_STATE_CLOSED_LOOP_CONTROL, AXIS_STATE_IDLE,
                                CONTROL_MODE_TORQUE_CONTROL as CONTROL_MODE_TORQUE,
                                CONTROL_MODE_VOLTAGE_CONTROL as CONTROL_MODE_VOLTAGE,
                                INPUT_MODE_INACTIVE, WHEEL_SIGN)


class Axis:
    def __init__(self, node_id: int, side: str, watchdog_timeout: float, torque_limit: float,
                 brake_torque: float = 0.0):
        self.node_id = node_id
        self.side = side
        self.sign = WHEEL_SIGN[side]
        self.watchdog_timeout = float(watchdog_timeout)
        self.torque_limit = float(torque_limit)
        self.brake_torque = min(float(brake_torque), self.torque_limit)
        self.braking = False        # the watchdog expired: brake until closed loop again
        self.state = AXIS_STATE_IDLE
        self.error = ERROR_NONE
        self.control_mode = CONTROL_MODE_VOLTAGE
        self.input_mode = INPUT_MODE_INACTIVE
        self.setpoint = 0.0
        self.last_feed = -math.inf
        self.pos = 0.0          # turns
        self.vel = 0.0          # turns/s
        self.watchdog_trips = 0
        self.torque_commands = 0

    # --- commands -------------------------------------------------------------------
    def set_axis_state(self, requested: int, t: float) -> None:
        if requested == AXIS_STATE_CLOSED_LOOP_CONTROL:
            if self.error == ERROR_NONE and self.control_mode == CONTROL_MODE_TORQUE:
                self.state = AXIS_STATE_CLOSED_LOOP_CONTROL
                self.setpoint = 0.0
                self.last_feed = t
                self.braking = False
            # else: refused, stays as it is (IDLE)
        else:
            self._idle()

    def set_controller_mode(self, control_mode: int, input_mode: int) -> None:
        self.control_mode = int(control_mode)
        self.input_mode = int(input_mode)

    def set_input_torque(self, torque: float, t: float) -> None:
        self.torque_commands += 1
        self.last_feed = t
        if self.state == AXIS_STATE_CLOSED_LOOP_CONTROL and math.isfinite(torque):
            self.setpoint = max(-self.torque_limit, min(self.torque_limit, float(torque)))

    def clear_errors(self) -> None:
        self.error = ERROR_NONE

    def estop(self) -> None:
        self.error |= ERROR_ESTOP_REQUESTED
        self._idle()

    def _idle(self) -> None:
        self.state = AXIS_STATE_IDLE
        self.setpoint = 0.0
        self.braking = False

    # --- time -----------------------------------------------------------------------
    def check_watchdog(self, t: float) -> bool:
        """Trip the watchdog if starved; True when it tripped now."""
        if (self.state == AXIS_STATE_CLOSED_LOOP_CONTROL
                and t - self.last_feed > self.watchdog_timeout):
            self.error |= ERROR_WATCHDOG_TIMER_EXPIRED
            self.watchdog_trips += 1
            self._idle()
            self.braking = self.brake_torque > 0.0
            return True
        return False

    def torque(self) -> float:
        """Axis-side torque applied now (N*m)."""
        if self.state == AXIS_STATE_CLOSED_LOOP_CONTROL:
            return self.setpoint
        if self.braking:            # forward wheel speed is sign * vel (turns/s) * 2 pi
            return self.sign * watchdog_brake(self.sign * self.vel * 2.0 * math.pi,
                                              self.brake_torque)
        return 0.0

    def wheel_torque(self) -> float:
        """Forward-positive wheel torque (the left axis is mounted mirrored)."""
        return self.sign * self.torque()

    def integrate_encoder(self, wheel_speed: float, dt: float) -> None:
        """Advance the encoder over dt s to the true forward wheel speed ``wheel_speed``
        (rad/s) at the end of the interval (axis-side turns).  Trapezoid rule: exact, since
        the plant steps intervals of constant torque (linear wheel speed)."""
        vel = self.sign * wheel_speed / (2.0 * math.pi)
        self.pos += 0.5 * (self.vel + vel) * dt
        self.vel = vel

    @property
    def armed(self) -> bool:
        return self.state == AXIS_STATE_CLOSED_LOOP_CONTROL
