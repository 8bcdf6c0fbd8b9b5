"""Rejected input: garbage on a Zenoh key, a wrong schema version, NaN/inf, CAN frames with a
wrong DLC or unknown id, ... counted per source and ProtocolError kind, one log line per
kind, never an exception (the robot, the plant and the launcher share it)."""
from __future__ import annotations

import sys
import threading
from typing import Callable, TypeVar

from .errors import ProtocolError

M = TypeVar("M")


class Rejects:
    """Per-kind counters of rejected input, one log line per (source, kind)."""

    def __init__(self, prog: str, stream=None):
        self.prog = prog
        self.stream = stream
        self.counts: dict[str, int] = {}
        self.logged: set[str] = set()
        self.lock = threading.Lock()

    def reject(self, source: str, kind: str, detail: str = "") -> None:
        key = f"rej_{source}_{kind}"[:64]
        with self.lock:
            n = self.counts.get(key, 0) + 1
            self.counts[key] = n
        if n == 1:
            try:
                print(f"{self.prog}: rejected {source} input ({kind}): {detail[:160]} "
                      "(counted; logged once per kind)", file=self.stream or sys.stderr, flush=True)
            except Exception:
                pass

    def event(self, source: str, kind: str, detail: str = "") -> None:
        """Log a notable (not rejected) event once per (source, kind); not counted here
        (the component that had it counts it)."""
        key = f"evt_{source}_{kind}"
        with self.lock:
            first = key not in self.logged
            self.logged.add(key)
        if first:
            try:
                print(f"{self.prog}: {source} {kind}: {detail[:200]} (logged once per kind)",
                      file=self.stream or sys.stderr, flush=True)
            except Exception:
                pass

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts)


def decode_or_reject(decode: Callable[[bytes], M], payload, rejects: Rejects | None,
                     source: str) -> M | None:
    """``decode(payload)``, or None when it raises ProtocolError: counted and logged once
    per kind through ``rejects`` as ``source`` (not at all when ``rejects`` is None)."""
    try:
        return decode(payload)
    except ProtocolError as e:
        if rejects is not None:
            rejects.reject(source, e.kind, str(e))
        return None
