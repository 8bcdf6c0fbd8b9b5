"""What the robot and plant processes share: command-line options, clock, buses, Zenoh,
signals, atomic file writes.  Its own layer (tests/test_structure.py): the two processes
and the launcher import it; it imports the library's clock and protocol, never a process.

Common options of ``formation plant`` and ``formation robot`` (the launcher passes them)::

    --speed X          clock speed (1 = real time)
    --epoch E          time.monotonic() reading shared by every process of a run
    --clock S          monotonic (default) | realtime (CLOCK_REALTIME, synchronised across
                       machines by chrony/PTP; docs/deploy.md)
    --team NAME        Zenoh key chunk of this run (isolates concurrent runs)
    --connect EP       Zenoh endpoint to connect to (repeatable), tcp/127.0.0.1:<port>
    --zenoh-mode M     peer (default) | client (no listener; every sample through the router)
    --allow-remote     accept Zenoh endpoints off 127.0.0.1 (deployments, test namespaces)
    --zenoh-ca F, --zenoh-cert F, --zenoh-key F
                       the mTLS secure profile (docs/zenoh-security.md): client of a tls/
                       router, this process's certificate (CN = robot-<id> | plant)
    --can-interface I  python-can interface: auto | socketcan | formation_udp | virtual
    --can-channel C    robot only: its CAN channel, e.g. can0 (default vcan<N> / robot<N>)
    --can-ifname IF, --can-local-address A, --can-ttl N
                       the UDP fallback bus's interface / address / multicast TTL (default
                       lo / 127.0.0.1 / 0: never leaves the host); ignored by SocketCAN
    --out DIR          where per-process files go (timing json, records)
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from formation.clock import from_args


def add_common_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--speed", type=float, default=1.0, help="clock speed (default 1 = real time)")
    ap.add_argument("--clock", choices=("monotonic", "realtime"), default="monotonic",
                    help="time source: monotonic (default; one machine: its processes, containers "
                    "and network namespaces) | realtime (CLOCK_REALTIME, kept in step across "
                    "machines by chrony/PTP; --epoch is then a Unix time, e.g. 0)")
    ap.add_argument("--epoch", type=float, default=None,
                    help="shared clock epoch (time.monotonic() of the launcher); default: now")
    ap.add_argument("--team", default=None, help="Zenoh team key chunk (default: scenario name)")
    ap.add_argument("--connect", action="append", default=[],
                    help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--listen", action="append", default=None,
                    help="Zenoh endpoint to listen on (default tcp/127.0.0.1:<ephemeral>)")
    ap.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                    help="Zenoh session mode (default peer; client: no listener, connect to a router)")
    ap.add_argument("--allow-remote", action="store_true",
                    help="allow Zenoh endpoints that are not on 127.0.0.1 (real deployment)")
    ap.add_argument("--zenoh-ca", default=None,
                    help="mTLS secure profile: the deployment CA (PEM); needs --zenoh-cert/--zenoh-key, "
                    "tls/ endpoints and --zenoh-mode client")
    ap.add_argument("--zenoh-cert", default=None, help="mTLS: this process's certificate (PEM)")
    ap.add_argument("--zenoh-key", default=None, help="mTLS: this process's private key (PEM)")
    ap.add_argument("--can-interface", default="auto",
                    help="python-can interface: auto | socketcan | formation_udp (default auto)")
    ap.add_argument("--can-ifname", default=None,
                    help="UDP fallback bus: network interface (default lo)")
    ap.add_argument("--can-local-address", default=None,
                    help="UDP fallback bus: this host's address on --can-ifname (default 127.0.0.1)")
    ap.add_argument("--can-ttl", type=int, default=None,
                    help="UDP fallback bus: multicast TTL (default 0 = this host only; 1 = one link)")
    ap.add_argument("--can-channel", default=None,
                    help="robot only: this robot's CAN channel, e.g. can0 on the robot's computer "
                    "(default vcan<N> for SocketCAN, <prefix>robot<N> for the fallback)")
    ap.add_argument("--can-prefix", default="",
                    help="prefix of the loopback fallback channel names (<prefix>robot<N>)")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="SCHED_FIFO priority 1..99 for this process (0 = normal scheduling)")
    ap.add_argument("--out", default=None, help="directory for timing.json and records")


def team_name(scn, team: str | None) -> str:
    if team:
        return team
    return re.sub(r"[^A-Za-z0-9_\-]", "_", scn.name)[:64] or "formation"


def can_channel(interface: str, robot_id: int, prefix: str = "") -> tuple[str, str]:
    """(interface, channel) of robot ``robot_id``'s own CAN bus.

    SocketCAN ``vcan<r>`` when that interface exists (auto) or is asked for; otherwise the
    loopback fallback channel ``<prefix>robot<r>``.  The launcher gives every run its own
    prefix, so concurrent runs on one host never share a fallback channel."""
    from protocol.bus import FALLBACK_INTERFACE, socketcan_available
    if interface in ("auto", "socketcan"):
        sc = f"vcan{robot_id}"
        if interface == "socketcan" or socketcan_available(sc):
            return "socketcan", sc
        interface = FALLBACK_INTERFACE
    return interface, f"{prefix}robot{robot_id}"


def can_options(args) -> dict:
    """Keywords for :func:`open_can` from --can-channel/--can-ifname/--can-local-address/--can-ttl
    (only the ones given, so SocketCAN and the loopback defaults are untouched)."""
    kw = {"channel": getattr(args, "can_channel", None),
          "ifname": getattr(args, "can_ifname", None),
          "local_address": getattr(args, "can_local_address", None),
          "ttl": getattr(args, "can_ttl", None)}
    return {k: v for k, v in kw.items() if v is not None}


def open_can(interface: str, robot_id: int, prefix: str = "", channel: str | None = None, **kw):
    """The CAN bus of robot ``robot_id`` (see :func:`can_channel`); ``channel`` (--can-channel,
    e.g. ``can0``) overrides the derived name (auto: SocketCAN if that interface exists)."""
    from protocol.bus import open_bus
    if channel:
        return open_bus(interface=interface, channel=channel, **kw)
    iface, channel = can_channel(interface, robot_id, prefix)
    return open_bus(interface=iface, channel=channel, **kw)


def open_zenoh(connect: list[str], listen: list[str] | None, mode: str = "peer",
               allow_remote: bool = False):
    from protocol.zenoh_config import client_config, open_session, peer_config
    if mode == "client":
        if listen:
            raise ValueError("--zenoh-mode client does not listen (drop --listen)")
        return open_session(client_config(connect, allow_remote=allow_remote))
    return open_session(peer_config(connect=connect, listen=listen, allow_remote=allow_remote))


def open_zenoh_from_args(args):
    """The process's Zenoh session from --connect/--listen/--zenoh-mode/--allow-remote and,
    for the secure profile, --zenoh-ca/--zenoh-cert/--zenoh-key.  Option mistakes raise
    protocol.errors.UsageError (one line, exit 2)."""
    from protocol.errors import UsageError
    tls = [getattr(args, f"zenoh_{k}", None) for k in ("ca", "cert", "key")]
    mode = getattr(args, "zenoh_mode", "peer")
    remote = getattr(args, "allow_remote", False)
    try:
        if any(tls):
            from protocol.zenoh_config import TlsFiles, open_session, secure_client_config
            if not all(tls):
                raise ValueError("--zenoh-ca, --zenoh-cert and --zenoh-key go together")
            if mode != "client" or args.listen:
                raise ValueError("the mTLS profile is client mode only (--zenoh-mode client, "
                                 "no --listen): every sample crosses the router's ACL")
            for f in tls:
                if not Path(f).is_file():
                    raise ValueError(f"no such file: {f}")
            return open_session(secure_client_config(
                args.connect, TlsFiles(ca=tls[0], cert=tls[1], key=tls[2]), allow_remote=remote))
        return open_zenoh(args.connect, args.listen, mode, remote)
    except ValueError as e:
        raise UsageError(str(e)) from None


def set_realtime(priority: int, prog: str) -> bool:
    """SCHED_FIFO at ``priority`` (1..99) for this process and the threads it creates
    afterwards (call before opening Zenoh so its threads inherit it); 0 = leave as is.
    Falls back to normal scheduling with one line on stderr when not permitted.
    The kernel's RT throttling (sched_rt_runtime_us) still leaves CPU to everyone else."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (AttributeError, PermissionError, OSError) as e:
        log(prog, f"real-time scheduling not available ({e}); running SCHED_OTHER")
        return False


def make_clock(args):
    if not args.speed > 0:
        raise SystemExit(2)
    return from_args(args.speed, args.epoch, getattr(args, "clock", "monotonic"))


class StopFlag:
    """Set by SIGINT/SIGTERM; the loops poll it (no exception in the middle of a tick).

    The signal handler only assigns attributes: a handler runs between two bytecodes of
    the main thread, and one that took a lock (threading.Event.set does) deadlocks when
    a second signal lands while the first handler holds it.  That left a robot hanging
    for good when the launcher's SIGINT and the parent-death SIGTERM came together."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self.signalled = False

    def handler(self, signum, _frame=None) -> None:
        if self.signal is None:
            self.signal = signum
        self.signalled = True

    def install(self) -> "StopFlag":
        signal.signal(signal.SIGINT, self.handler)
        signal.signal(signal.SIGTERM, self.handler)
        return self

    def __call__(self) -> bool:
        return self.signalled or self.event.is_set()

    def set(self) -> None:
        self.event.set()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, allow_nan=False, default=float) + "\n").encode())


def atomic_save_npz(path: Path, **arrays) -> None:
    import io

    import numpy as np
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def run_loop(run, name: str) -> None:
    """``run()``, the process's loop; with FORMATION_PROFILE=PREFIX (a developer aid) under
    cProfile on the loop thread's CPU time, the stats written to PREFIX.name."""
    prefix = os.environ.get("FORMATION_PROFILE")
    if not prefix:
        run()
        return
    import cProfile
    import time
    prof = cProfile.Profile(time.thread_time)
    try:
        prof.runcall(run)
    finally:
        prof.dump_stats(f"{prefix}.{name}")


def ready_line(what: str) -> None:
    """One line on stdout the launcher (and tests) may wait for."""
    print(f"READY {what}", flush=True)


def log(prog: str, msg: str) -> None:
    print(f"{prog}: {msg}", file=sys.stderr, flush=True)


def percentiles(values, qs=(50, 99)) -> dict:
    import numpy as np
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return {f"p{q}": None for q in qs} | {"max": None, "n": 0}
    out = {f"p{q}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(a.max())
    out["n"] = int(len(a))
    return out
