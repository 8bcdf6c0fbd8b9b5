"""Start-up hook of benchmarks.tick_parts: never on a robot, never in the product.

benchmarks.tick_parts puts this folder first on PYTHONPATH of a launch it runs, so every
Python process of that launch imports this module at start-up (``site``).  With
``FORMATION_TICK_SKIP`` naming parts (``core``, ``records``) the robot process's tick
leaves them out, to measure what the rest of the tick costs against the floor process:

* ``core``: agents.control.Control.step runs the core (formation.core.agent.Agent.step)
  on every CORE_EVERY-th tick and repeats that tick's output on the others (the robots
  still move, the tick's other parts see what they would);
* ``records``: agents.recorder.Recorder keeps no per-tick row, MCAP message or age.

Without the variable nothing is imported or changed.
"""
import os

CORE_EVERY = 20

_skip = set(filter(None, os.environ.get("FORMATION_TICK_SKIP", "").split(",")))
if _skip:
    if "core" in _skip:
        from agents import control as _control

        _step = _control.Control.step

        def _sparse_step(self, t, own, leader, obstacles, neighbours, followers):
            n = getattr(self, "_skip_n", 0)
            self._skip_n = n + 1
            out = getattr(self, "_skip_out", None)
            if out is None or n % CORE_EVERY == 0:
                out = self._skip_out = _step(self, t, own, leader, obstacles, neighbours, followers)
            return out

        _control.Control.step = _sparse_step
    if "records" in _skip:
        from agents import recorder as _recorder

        def _nothing(self, *args, **kwargs):
            return None

        for _name in ("row", "stream_tick", "leader_age"):
            setattr(_recorder.Recorder, _name, _nothing)
