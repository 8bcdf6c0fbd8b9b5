"""Liveliness helpers: this process's token, and the set of live tokens under a key
expression with blocking waits.  Followers watch their leader's token and the launcher
waits for readiness through them (the lease that bounds how late a frozen peer is
noticed is set in protocol.zenoh_config).
"""
from __future__ import annotations

import threading
from typing import Callable, Iterable

import zenoh


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare this process's liveliness token. Keep a reference to the returned token:
    dropping it undeclares it (zenoh-python 1.x); it also goes away with
    ``token.undeclare()``, session close or process death."""
    return session.liveliness().declare_token(key)


def watch_alive(session: zenoh.Session, key_expr: str, on_change: Callable[[str, bool], None],
                *, history: bool = True) -> zenoh.Subscriber:
    """Call ``on_change(key, alive)`` for each token appearing (True) / disappearing (False)
    on ``key_expr``; with ``history`` the tokens already alive are reported first."""
    def _cb(sample: zenoh.Sample) -> None:
        on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
    return session.liveliness().declare_subscriber(key_expr, _cb, history=history)


class AliveWatcher:
    """The set of live tokens under ``key_expr``, with blocking waits (bounded timeouts)."""

    def __init__(self, session: zenoh.Session, key_expr: str, *, history: bool = True,
                 on_change: Callable[[str, bool], None] | None = None):
        self._cond = threading.Condition()
        self._alive: set[str] = set()
        self._events: list[tuple[str, bool]] = []
        self._user = on_change
        self._sub = watch_alive(session, key_expr, self._on_change, history=history)

    def _on_change(self, key: str, alive: bool) -> None:
        with self._cond:
            (self._alive.add if alive else self._alive.discard)(key)
            self._events.append((key, alive))
            self._cond.notify_all()
        if self._user is not None:
            self._user(key, alive)

    @property
    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    @property
    def events(self) -> list[tuple[str, bool]]:
        with self._cond:
            return list(self._events)

    def is_alive(self, key: str) -> bool:
        with self._cond:
            return key in self._alive

    def wait(self, key: str, alive: bool = True, timeout: float = 5.0) -> bool:
        """Wait until ``key`` is (``alive=True``) or is not (``False``) alive."""
        with self._cond:
            return self._cond.wait_for(lambda: (key in self._alive) == alive, timeout)

    def wait_all(self, keys: Iterable[str], timeout: float = 5.0) -> bool:
        ks = set(keys)
        with self._cond:
            return self._cond.wait_for(lambda: ks <= self._alive, timeout)

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "AliveWatcher":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
