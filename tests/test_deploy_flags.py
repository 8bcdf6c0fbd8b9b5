"""Deployment options of `formation plant` / `formation robot` (agents.runtime): the defaults
stay loopback-only, remote endpoints and the mTLS profile need explicit flags, mistakes are
one-line usage errors (exit 2)."""
from __future__ import annotations

import argparse
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from agents import runtime
from formation.cli import UsageError

ROOT = Path(__file__).resolve().parents[1]
DOC_ADDR = "192.0.2.1"        # TEST-NET-1 (documentation range): rejected before any socket


def _args(*argv: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    runtime.add_common_args(ap)
    return ap.parse_args(["scenario.toml", *argv])


def test_defaults_are_loopback_peer():
    a = _args()
    assert a.zenoh_mode == "peer" and not a.allow_remote
    assert runtime.can_options(a) == {}            # LoopbackUdpBus defaults: lo, 127.0.0.1, TTL 0
    assert (a.zenoh_ca, a.zenoh_cert, a.zenoh_key) == (None, None, None)


def test_can_options_pass_only_what_is_given():
    a = _args("--can-ifname", "eth0", "--can-local-address", "10.77.6.11", "--can-ttl", "1")
    assert runtime.can_options(a) == {"ifname": "eth0", "local_address": "10.77.6.11", "ttl": 1}
    assert runtime.can_options(_args("--can-ttl", "1")) == {"ttl": 1}


@pytest.mark.parametrize("argv, message", [
    (["--connect", f"tcp/{DOC_ADDR}:7447"], "not on 127.0.0.1"),
    (["--zenoh-mode", "client"], "needs at least one router"),
    (["--zenoh-mode", "client", "--connect", "tcp/127.0.0.1:7447", "--listen", "tcp/127.0.0.1:0"],
     "does not listen"),
    (["--zenoh-ca", "ca.pem", "--connect", "tls/127.0.0.1:7447"], "go together"),
    (["--zenoh-ca", "ca.pem", "--zenoh-cert", "c.pem", "--zenoh-key", "c.key",
      "--connect", "tls/127.0.0.1:7447"], "client mode only"),
    (["--zenoh-ca", "nope/ca.pem", "--zenoh-cert", "nope/c.pem", "--zenoh-key", "nope/c.key",
      "--zenoh-mode", "client", "--connect", "tls/127.0.0.1:7447"], "no such file"),
])
def test_zenoh_option_mistakes_are_usage_errors(argv, message):
    with pytest.raises(UsageError, match=message):
        runtime.open_zenoh_from_args(_args(*argv))


def test_client_mode_session_on_loopback():
    from protocol.zenoh_config import free_tcp_port, open_session, peer_config
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    hub = open_session(peer_config(listen=[ep]))
    try:
        s = runtime.open_zenoh_from_args(_args("--zenoh-mode", "client", "--connect", ep))
        s.close()
    finally:
        hub.close()


def test_robot_cli_remote_endpoint_without_allow_remote_exits_2():
    exe = Path(sys.executable).parent / "formation"
    if not exe.exists():
        pytest.skip("the formation console script is not installed next to this python")
    r = subprocess.run([str(exe), "robot", "scenarios/paper-static.toml",
                        "--id", "1", "--can-interface", "virtual", "--connect", f"tcp/{DOC_ADDR}:7447"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("formation: error:"), r.stderr
    assert "not on 127.0.0.1" in lines[0], r.stderr


def test_can_channel_override():
    a = _args("--can-channel", "can0")
    assert runtime.can_options(a) == {"channel": "can0"}
    name = f"t{uuid.uuid4().hex[:8]}"          # auto: no SocketCAN interface of that name here
    bus = runtime.open_can("auto", 1, **runtime.can_options(_args("--can-channel", name)))
    try:
        assert bus.channel == name and bus.ttl == 0 and bus.ifname == "lo"
    finally:
        bus.shutdown()


def test_plant_rejects_can_channel():
    from formation import cli
    cli._register_commands()
    with pytest.raises(UsageError, match="robot option"):
        args = cli.build_parser().parse_args(["plant", "scenarios/paper-static.toml",
                                              "--can-channel", "can0"])
        args.scenario = str(ROOT / args.scenario)
        args.func(args)


def test_realtime_clock_for_several_machines():
    import time

    from formation.clock import ScaledClock
    a = _args("--clock", "realtime", "--epoch", "0")
    clock = runtime.make_clock(a)
    assert clock.source == "realtime" and clock.describe()["source"] == "realtime"
    assert abs(clock.now() - time.time()) < 0.5          # Unix seconds with --epoch 0
    t = clock.now() + 0.02
    clock.sleep_until(t)
    assert clock.now() >= t
    fast = ScaledClock(4.0, time.time(), "realtime")
    assert 0.0 <= fast.now() < 1.0
    assert runtime.make_clock(_args()).source == "monotonic"     # the default is unchanged
    with pytest.raises(ValueError, match="clock source"):
        ScaledClock(1.0, 0.0, "gps")
