"""Two real Zenoh sessions on 127.0.0.1 (peer mode, multicast scouting off)."""

import queue
import threading

import pytest
import zenoh

from protocol import keys, messages as m, zenoh_config as zc

TEAM = "test-sessions"
TIMEOUT = 5.0


def _wait_matching(pub: zenoh.Publisher, timeout: float = TIMEOUT) -> bool:
    """Block until the publisher has a matching subscriber (event, bounded)."""
    ev = threading.Event()
    listener = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
    try:
        return pub.matching_status.matching or ev.wait(timeout)
    finally:
        listener.undeclare()


@pytest.fixture
def pair():
    """(leader, follower): the leader listens on tcp/127.0.0.1:0 (port read back from the admin
    space), the follower connects to exactly that locator and listens nowhere."""
    a = zc.open_session(adminspace=True)
    b = None
    try:
        locators = zc.listening_locators(a)
        assert locators and all(zc.endpoint_host(l)[1] == "127.0.0.1" for l in locators)
        assert all(zc.endpoint_host(l)[2] != 0 for l in locators)
        b = zc.open_session(connect=locators, listen=[])
        yield a, b
    finally:
        if b is not None:
            b.close()
        a.close()


def test_pose_exchange_and_liveliness(pair):
    leader, follower = pair
    got: queue.Queue = queue.Queue()
    sub = follower.declare_subscriber(keys.all_poses_key(TEAM),
                                      lambda s: got.put((str(s.key_expr), s.payload.to_bytes())))
    watcher = zc.AliveWatcher(follower, keys.all_alive_key(TEAM))
    alive_key = keys.alive_robot_key(TEAM, 0)
    assert not watcher.is_alive(alive_key)

    token = zc.declare_alive(leader, alive_key)
    assert watcher.wait(alive_key, alive=True, timeout=TIMEOUT), "token never appeared"

    pub = leader.declare_publisher(keys.pose_key(TEAM, 0))
    assert _wait_matching(pub), "subscriber never matched"
    sent = m.Pose(robot_id=0, seq=7, stamp=1.25, x=1.0, y=-2.0, theta=0.5, v=0.3, w=-0.1, mode="run")
    pub.put(sent.encode())
    key, data = got.get(timeout=TIMEOUT)
    assert keys.robot_id_from_key(key) == 0
    assert m.Pose.decode(data) == sent

    token.undeclare()
    assert watcher.wait(alive_key, alive=False, timeout=TIMEOUT), "token never disappeared"
    assert watcher.events == [(alive_key, True), (alive_key, False)]
    watcher.close()
    sub.undeclare()
    pub.undeclare()


def test_liveliness_history_reports_tokens_already_alive(pair):
    leader, follower = pair
    plant_key = keys.alive_plant_key(TEAM)
    token = zc.declare_alive(leader, plant_key)
    try:
        # a first watcher synchronises on the token; a second one, declared afterwards,
        # must get it from history
        with zc.AliveWatcher(follower, plant_key) as first:
            assert first.wait(plant_key, timeout=TIMEOUT)
        with zc.AliveWatcher(follower, plant_key, history=True) as late:
            assert late.wait(plant_key, timeout=TIMEOUT)
    finally:
        token.undeclare()


def test_token_disappears_when_session_closes():
    a = zc.open_session(adminspace=True)
    b = zc.open_session(connect=zc.listening_locators(a), listen=[])
    try:
        key = keys.alive_robot_key(TEAM, 5)
        with zc.AliveWatcher(b, key) as w:
            token = zc.declare_alive(a, key)   # noqa: F841 (dropping it would undeclare it)
            assert w.wait(key, timeout=TIMEOUT)
            a.close()
            assert w.wait(key, alive=False, timeout=TIMEOUT)
    finally:
        b.close()
        if not a.is_closed():
            a.close()


def test_peer_on_explicit_prebound_port():
    port = zc.free_tcp_port()
    ep = zc.tcp_endpoint(port)
    a = zc.open_session(listen=[ep])
    b = zc.open_session(connect=[ep], listen=[])
    try:
        got: queue.Queue = queue.Queue()
        sub = b.declare_subscriber(keys.status_key(TEAM, 1), lambda s: got.put(s.payload.to_bytes()))
        pub = a.declare_publisher(keys.status_key(TEAM, 1))
        assert _wait_matching(pub)
        st = m.Status(robot_id=1, seq=1, stamp=0.0, mode="hold", reason="waiting for leader",
                      stats=m.LoopStats(ticks=10), counters={"stale_leader": 2})
        pub.put(st.encode())
        assert m.Status.decode(got.get(timeout=TIMEOUT)) == st
        sub.undeclare()
    finally:
        b.close()
        a.close()


def test_router_runs_until_stopped_and_clients_meet_through_it():
    stop = threading.Event()
    ready: queue.Queue = queue.Queue()
    port = zc.free_tcp_port()
    ep = zc.tcp_endpoint(port)
    th = threading.Thread(target=zc.run_router, args=([ep],), daemon=True,
                          kwargs=dict(stop=stop, ready=lambda s: ready.put(zc.listening_locators(s))))
    th.start()
    try:
        assert ready.get(timeout=TIMEOUT) == [ep]
        c1 = zc.open_session(zc.client_config([ep]))
        c2 = zc.open_session(zc.client_config([ep]))
        try:
            with zc.AliveWatcher(c2, keys.all_alive_robots_key(TEAM)) as w:
                tok = zc.declare_alive(c1, keys.alive_robot_key(TEAM, 2))
                assert w.wait(keys.alive_robot_key(TEAM, 2), timeout=TIMEOUT)
                tok.undeclare()
                assert w.wait(keys.alive_robot_key(TEAM, 2), alive=False, timeout=TIMEOUT)
        finally:
            c1.close()
            c2.close()
    finally:
        stop.set()
        th.join(TIMEOUT)
    assert not th.is_alive()


def test_router_process_reports_ready_and_ends_on_sigterm():
    import signal
    import subprocess
    import sys

    ep = zc.tcp_endpoint(zc.free_tcp_port())
    proc = subprocess.Popen([sys.executable, "-m", "protocol.zenoh_config", "router", "--listen", ep],
                            stdout=subprocess.PIPE, text=True)
    try:
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put(l) for l in proc.stdout], daemon=True).start()
        assert lines.get(timeout=10).split() == ["READY", ep]
        c = zc.open_session(zc.client_config([ep]))
        assert c.info.routers_zid(), "client not connected to the router"
        c.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=TIMEOUT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


HUNG_CLOSE = """
import sys, threading, protocol.zenoh_config as zc
def run_router(listen, *, stop, ready, config=None, **kw):
    s = zc.zenoh.open(zc.router_config(listen=listen))
    ready(s)
    stop.wait()
    threading.Event().wait()          # a session close that never returns
zc.run_router = run_router
sys.exit(zc.main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_router_process_ends_on_a_signal_even_if_its_close_hangs(signame):
    """The launcher stops its router with SIGINT, then SIGTERM (its PDEATHSIG is a SIGTERM
    too): a router whose session close hangs (its clients closing at the same moment on a
    loaded host) must still end, within its grace."""
    import signal
    import subprocess
    import sys
    import time

    ep = zc.tcp_endpoint(zc.free_tcp_port())
    proc = subprocess.Popen([sys.executable, "-c", HUNG_CLOSE, "router", "--listen", ep],
                            stdout=subprocess.PIPE, text=True)
    try:
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put(l) for l in proc.stdout], daemon=True).start()
        assert lines.get(timeout=10).split() == ["READY", ep]
        t0 = time.monotonic()
        proc.send_signal(getattr(signal, signame))
        assert proc.wait(timeout=zc.ROUTER_CLOSE_GRACE + 10) == 0
        assert time.monotonic() - t0 >= zc.ROUTER_CLOSE_GRACE * 0.9   # it did wait for the close
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
