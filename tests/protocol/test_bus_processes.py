"""Two processes exchange frames over the fallback bus; a private network namespace run proves
the bus needs nothing but loopback."""

import json
import os
import select
import shutil
import subprocess
import sys

import can
import pytest

from protocol import can_codec as c
from protocol.udp_bus import LoopbackUdpBus, stop_frame

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _readline(proc, timeout=10.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    if not ready:
        raise AssertionError(f"process {proc.pid} printed nothing within {timeout} s")
    return proc.stdout.readline()


def _end(proc):
    """End a process we started, by its pid, if it has not ended by itself."""
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def test_two_processes_exchange_frames():
    channel = f"t-proc-{os.getpid()}"
    bus = LoopbackUdpBus(channel=channel)        # open before the peer can answer
    peer = subprocess.Popen([sys.executable, "-m", "protocol.udp_bus", "echo", "--channel", channel],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert _readline(peer).startswith("ready")
        left, right = c.axis_nodes(2)
        sent = []
        for i in range(200):
            msg = c.set_input_torque(left if i % 2 else right, 0.01 * i)
            bus.send(msg)
            sent.append(msg)
        got = [bus.recv(timeout=2.0) for _ in sent]
        assert all(g is not None for g in got)
        for s, g in zip(sent, got):                 # echo: id + 1, same DLC and data
            assert g.arbitration_id == s.arbitration_id + 1 and g.dlc == s.dlc
            assert bytes(g.data) == bytes(s.data)
        bus.send(stop_frame())
        report = json.loads(_readline(peer))
        assert report["frames"] == 200 and report["lost"] == 0 and report["malformed"] == 0
        assert peer.wait(timeout=10) == 0
        assert bus.stats["lost"] == 0
    finally:
        _end(peer)
        bus.shutdown()


def _unshare_works() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    try:
        return subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


@pytest.mark.skipif(not _unshare_works(), reason="needs `unshare -n` (root or user namespaces) and `ip`")
def test_runs_in_private_network_namespace_with_only_lo():
    script = f"ip link set lo up && exec {sys.executable} -m protocol.udp_bus selftest --channel netns --frames 50"
    proc = subprocess.Popen(["unshare", "-n", "--", "sh", "-c", script], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        _end(proc)
    report = json.loads(out.strip().splitlines()[-1])
    assert report["interfaces"] == ["lo"]          # nothing else exists to send on
    assert report["ready"] and report["echoed"] == report["frames"] == 50
    assert proc.returncode == 0


VETH_SCRIPT = """
set -e
read go
ip link set lo up
ip addr add 10.253.0.2/24 dev fvb
ip link set fvb up
exec {py} -m protocol.udp_bus echo --channel veth --ifname fvb --local-address 10.253.0.2 --ttl 1
"""


def _veth_driver() -> int:
    """Runs inside a private network namespace (ns A, made by the test with ``unshare -n``):
    makes a second namespace B for an echo peer, joins them with a veth pair, and exchanges
    frames across it.  Prints one JSON line."""
    peer = subprocess.Popen(["unshare", "-n", "--", "sh", "-c", VETH_SCRIPT.format(py=sys.executable)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    bus = None
    try:
        subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
        subprocess.run(["ip", "link", "add", "fva", "type", "veth", "peer", "name", "fvb"], check=True)
        subprocess.run(["ip", "link", "set", "fvb", "netns", str(peer.pid)], check=True)
        subprocess.run(["ip", "addr", "add", "10.253.0.1/24", "dev", "fva"], check=True)
        subprocess.run(["ip", "link", "set", "fva", "up"], check=True)
        bus = LoopbackUdpBus(channel="veth", ifname="fva", local_address="10.253.0.1", ttl=1)
        peer.stdin.write("go\n")
        peer.stdin.flush()
        ready = _readline(peer, 20.0).startswith("ready")
        echoed = 0
        for i in range(20):
            bus.send(can.Message(arbitration_id=0x100 + i, data=bytes([i]), is_extended_id=False))
            reply = bus.recv(timeout=2.0)
            echoed += reply is not None and reply.arbitration_id == 0x101 + i
        bus.send(stop_frame())
        report = json.loads(_readline(peer, 10.0))
        print(json.dumps({"ready": ready, "echoed": echoed, "peer_frames": report["frames"]}), flush=True)
        return 0
    finally:
        if bus is not None:
            bus.shutdown()
        _end(peer)


@pytest.mark.skipif(not _unshare_works(), reason="needs `unshare -n` (root or user namespaces) and `ip`")
def test_runs_across_network_namespaces_over_veth():
    """The interface/address/ttl knobs let the bus span two namespaces that the test made."""
    proc = subprocess.Popen(["unshare", "-n", "--", sys.executable, os.path.abspath(__file__), "veth-driver"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        _end(proc)
    assert proc.returncode == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    assert report == {"ready": True, "echoed": 20, "peer_frames": 20}


if __name__ == "__main__" and sys.argv[1:] == ["veth-driver"]:
    sys.exit(_veth_driver())
