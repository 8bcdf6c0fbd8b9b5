"""The end of a run, one rule for the simulator, the launcher and the merge of a launch's
records: the run is over once every robot has been done (the leader at rest at its goal,
every follower at rest in its slot) for SETTLE seconds, counted in control ticks so that
the three agree to the tick."""
from __future__ import annotations

SETTLE = 1.0    # s every robot must stay done before the run ends early


class EndRule:
    """Fed tick by tick (``k`` need not be consecutive: the launcher sees the plant's truth
    at 10 Hz); ``update`` is True at the first tick ``k`` with every robot done at every
    tick fed since tick ``k0`` and ``k - k0 >= round((SETTLE + extra) * rate)``."""

    def __init__(self, rate_hz: float, extra: float = 0.0):
        self.need = int(round((SETTLE + extra) * rate_hz))
        self.since: int | None = None

    def update(self, k: int, all_done: bool) -> bool:
        if not all_done:
            self.since = None
            return False
        if self.since is None:
            self.since = k
        return k - self.since >= self.need


def settled_tick(done, rate_hz: float) -> int | None:
    """The tick the rule ends a run whose ticks' all-robots-done flags are ``done``."""
    rule = EndRule(rate_hz)
    for k, d in enumerate(done):
        if rule.update(k, bool(d)):
            return k
    return None
