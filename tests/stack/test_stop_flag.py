"""The stop flag's signal handler takes no lock: a handler runs between two bytecodes of
the main thread, so one that locks (threading.Event.set) deadlocks when a second signal
lands while the first holds the lock; a robot process hung that way for good when the
launcher's SIGINT and the parent-death SIGTERM came together."""
import signal
import threading

from agents.runtime import StopFlag


def test_the_handler_returns_while_the_events_lock_is_held():
    flag = StopFlag()
    done = threading.Event()
    with flag.event._cond:                 # as if a handler below us were inside set()
        t = threading.Thread(target=lambda: (flag.handler(signal.SIGTERM), done.set()),
                             daemon=True)
        t.start()
        assert done.wait(2.0), "the handler blocked on the event's lock"
    assert flag() and flag.signal == signal.SIGTERM
    flag.handler(signal.SIGINT)
    assert flag.signal == signal.SIGTERM   # the first signal is kept


def test_set_from_code_still_stops():
    flag = StopFlag()
    assert not flag()
    flag.set()
    assert flag()
