"""CAN logging: a passive listener on each robot's channel writing candump .log files."""
from __future__ import annotations

from pathlib import Path


class CanLog:
    """Passive listener on each robot's channel writing candump .log files."""

    def __init__(self, scn, interface: str, out: Path, prefix: str = ""):
        import can

        from formation.runtime import open_can
        self.items = []
        for r in scn.robots:
            bus = open_can(interface, r.id, prefix)
            logger = can.Logger(str(out / f"can-robot{r.id}.log"))
            self.items.append((bus, logger, can.Notifier(bus, [logger], timeout=0.1)))

    def stop(self) -> None:
        for bus, logger, notifier in self.items:
            try:
                notifier.stop()
                logger.stop()
            finally:
                bus.shutdown()

