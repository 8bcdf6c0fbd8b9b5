"""Leader loss through liveliness: a killed process's token goes at once (its sockets are
closed by the kernel), a frozen one's within the transport lease (protocol.zenoh_config
LEASE_MS = 1 s).  Real processes; the test watches with its own Zenoh session."""
import os
import signal
import time

import pytest

from protocol.zenoh_config import LEASE_MS, AliveWatcher, free_tcp_port, open_session, peer_config
from stack_helpers import PY, ROOT

HOLDER = """
import sys, time
from protocol.zenoh_config import declare_alive, open_session, peer_config
s = open_session(peer_config(connect=[sys.argv[1]]))
tok = declare_alive(s, sys.argv[2])
print("READY", flush=True)
while True:
    time.sleep(1)
"""


def _holder(procs, ep, key):
    p = procs.start([PY, "-c", HOLDER, ep, key], cwd=ROOT)
    p.wait_line(lambda l: l.startswith("READY"), timeout=30)
    return p


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_token_of_a_killed_or_frozen_process_goes(procs, how):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    key = f"formation/live-{os.getpid()}/alive/robot/1"
    session = open_session(peer_config(listen=[ep]))
    try:
        watcher = AliveWatcher(session, key)
        p = _holder(procs, ep, key)
        assert watcher.wait(key, True, timeout=10)
        t0 = time.monotonic()
        os.kill(p.pid, getattr(signal, how))
        try:
            assert watcher.wait(key, False, timeout=5), f"token still alive 5 s after {how}"
            dt = time.monotonic() - t0
        finally:
            if how == "SIGSTOP":
                os.kill(p.pid, signal.SIGCONT)
        print(f"\n{how}: token gone after {dt * 1e3:.0f} ms")
        limit = 0.05 if how == "SIGKILL" else LEASE_MS / 1e3 + 0.05    # the lease (+ its check)
        assert dt <= limit, f"{how}: {dt * 1e3:.0f} ms > {limit * 1e3:.0f} ms"
        watcher.close()
    finally:
        session.close()
