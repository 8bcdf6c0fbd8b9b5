"""Every Zenoh session of the project is configured here.

Network rule: multicast scouting is always OFF, endpoints are explicit, and by default every
endpoint must be on 127.0.0.1 (``allow_remote=True`` lifts the address check for real
deployments; multicast stays off regardless).

Exact zenoh 1.x (verified with eclipse-zenoh 1.10.2) configuration keys written here:

    mode                                   "peer" | "client" | "router"
    listen/endpoints, connect/endpoints    ["tcp/127.0.0.1:7447", ...]
    scouting/multicast/enabled             false
    scouting/multicast/listen              false
    scouting/gossip/enabled                true for peers (locators gossiped are the
                                           explicit 127.0.0.1 ones), false if gossip=False
    scouting/gossip/multihop               false
    adminspace/enabled                     only when asked (listening_locators needs it)
    transport/link/tx/lease                LEASE_MS = 1000 (zenoh's default is 10000): a
                                           frozen peer's liveliness tokens and links go
                                           within 1 s; a killed one's at once (socket closed)
    transport/link/tx/keep_alive           4 keep-alives per lease (zenoh's default)
    transport/link/protocols               ["tls"] when TLS is configured
    transport/link/tls/root_ca_certificate, listen_certificate, listen_private_key,
        connect_certificate, connect_private_key, enable_mtls, verify_name_on_connect
    access_control/{enabled, default_permission, rules, subjects, policies}

Liveliness helpers (``declare_alive``, ``AliveWatcher``) are in protocol.liveliness and
importable from here too: followers watch their leader's token and the launcher waits for
readiness through them.
"""

from __future__ import annotations

import json
import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import zenoh

from protocol.liveliness import AliveWatcher, declare_alive, watch_alive  # noqa: F401

LOOPBACK = "127.0.0.1"
DEFAULT_ROUTER_PORT = 7447
DEFAULT_ROUTER_LISTEN = (f"tcp/{LOOPBACK}:{DEFAULT_ROUTER_PORT}",)
DEFAULT_PEER_LISTEN = (f"tcp/{LOOPBACK}:0",)
_PROTOCOLS = ("tcp", "tls", "udp", "quic")
LEASE_MS = 1000             # transport lease (<= 1 s): a silent (frozen) peer is dropped within it
KEEP_ALIVE = 4              # keep-alive messages per lease period


# --- endpoints ----------------------------------------------------------------------------

def endpoint_host(endpoint: str) -> tuple[str, str, int]:
    """("tcp", "127.0.0.1", 7447) from "tcp/127.0.0.1:7447[?params][#config]"."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"invalid zenoh endpoint {endpoint!r} (expected <proto>/<host>:<port>)")
    proto, addr = endpoint.split("/", 1)
    addr = addr.split("?", 1)[0].split("#", 1)[0]
    host, sep, port = addr.rpartition(":")
    if proto not in _PROTOCOLS or not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"invalid zenoh endpoint {endpoint!r} (expected <proto>/<host>:<port>, "
                         f"proto in {_PROTOCOLS})")
    return proto, host.strip("[]"), int(port)


def check_endpoints(endpoints: Iterable[str], *, allow_remote: bool = False) -> list[str]:
    eps = list(endpoints)
    for ep in eps:
        _, host, _ = endpoint_host(ep)
        if not allow_remote and host != LOOPBACK:
            raise ValueError(f"endpoint {ep!r} is not on {LOOPBACK} (pass allow_remote=True for "
                             "a real deployment)")
    return eps


def tcp_endpoint(port: int, host: str = LOOPBACK, proto: str = "tcp") -> str:
    return f"{proto}/{host}:{int(port)}"


def free_tcp_port(host: str = LOOPBACK) -> int:
    """A port that was free on ``host`` a moment ago (bind port 0, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


# --- TLS / access control -----------------------------------------------------------------

@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one node. ``mtls=True``: the node presents ``cert`` both when it listens
    and when it connects, and requires the other side's certificate signed by ``ca``."""

    ca: str | Path
    cert: str | Path | None = None
    key: str | Path | None = None
    mtls: bool = True
    verify_name: bool = True   # check the server certificate's SAN against the endpoint host

    def to_json(self) -> dict:
        d: dict[str, Any] = {"root_ca_certificate": str(self.ca),
                             "enable_mtls": bool(self.mtls),
                             "verify_name_on_connect": bool(self.verify_name)}
        if (self.cert is None) != (self.key is None):
            raise ValueError("TlsFiles: cert and key go together")
        if self.cert is not None:
            d.update(listen_certificate=str(self.cert), listen_private_key=str(self.key),
                     connect_certificate=str(self.cert), connect_private_key=str(self.key))
        return d


def _set(doc: dict, path: str, value: Any) -> None:
    node = doc
    parts = path.split("/")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value


def config_dict(*, mode: str = "peer", listen: Sequence[str] | None = None,
                connect: Sequence[str] = (), tls: TlsFiles | None = None,
                gossip: bool = True, adminspace: bool = False,
                access_control: Mapping[str, Any] | None = None,
                allow_remote: bool = False) -> dict:
    """The JSON document behind ``session_config`` (inspectable, serialisable)."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"invalid zenoh mode {mode!r}")
    if listen is None:
        if mode == "peer":
            listen = [ep.replace("tcp/", "tls/", 1) if tls else ep for ep in DEFAULT_PEER_LISTEN]
        elif mode == "router":
            listen = [ep.replace("tcp/", "tls/", 1) if tls else ep for ep in DEFAULT_ROUTER_LISTEN]
        else:
            listen = []
    listen = check_endpoints(listen, allow_remote=allow_remote)
    connect = check_endpoints(connect, allow_remote=allow_remote)
    if mode == "client" and listen:
        raise ValueError("a client does not listen")
    if mode == "client" and not connect:
        raise ValueError("a client needs at least one router endpoint to connect to")
    if tls is not None:
        for ep in [*listen, *connect]:
            if endpoint_host(ep)[0] != "tls":
                raise ValueError(f"TLS profile but endpoint {ep!r} is not tls/")
    d: dict[str, Any] = {"mode": mode}
    _set(d, "listen/endpoints", list(listen))
    _set(d, "connect/endpoints", list(connect))
    _set(d, "scouting/multicast/enabled", False)
    _set(d, "scouting/multicast/listen", False)
    _set(d, "scouting/gossip/enabled", bool(gossip))
    _set(d, "scouting/gossip/multihop", False)
    _set(d, "adminspace/enabled", bool(adminspace))
    _set(d, "transport/link/tx/lease", LEASE_MS)
    _set(d, "transport/link/tx/keep_alive", KEEP_ALIVE)
    if tls is not None:
        _set(d, "transport/link/protocols", ["tls"])
        _set(d, "transport/link/tls", tls.to_json())
    if access_control is not None:
        d["access_control"] = dict(access_control)
    return d


def session_config(*, mode: str = "peer", listen: Sequence[str] | None = None,
                   connect: Sequence[str] = (), tls: TlsFiles | None = None,
                   gossip: bool = True, adminspace: bool = False,
                   access_control: Mapping[str, Any] | None = None,
                   allow_remote: bool = False,
                   extra: Mapping[str, Any] | None = None) -> zenoh.Config:
    """The one builder of every session's ``zenoh.Config``.

    Defaults: peer mode, listening on tcp/127.0.0.1:<ephemeral>, connecting to ``connect``,
    multicast scouting off. ``extra`` maps further config paths (e.g.
    ``"transport/link/tx/lease"``) to JSON values, applied with ``insert_json5``; it cannot
    re-enable multicast scouting.
    """
    d = config_dict(mode=mode, listen=listen, connect=connect, tls=tls, gossip=gossip,
                    adminspace=adminspace, access_control=access_control,
                    allow_remote=allow_remote)
    cfg = zenoh.Config.from_json5(json.dumps(d))
    for path, value in (extra or {}).items():
        if path.strip("/").startswith("scouting/multicast"):
            raise ValueError("multicast scouting stays disabled")
        if path.strip("/") in ("listen/endpoints", "connect/endpoints"):
            check_endpoints(value, allow_remote=allow_remote)
        cfg.insert_json5(path, json.dumps(value))
    return cfg


def peer_config(connect: Sequence[str] = (), listen: Sequence[str] | None = None, **kw) -> zenoh.Config:
    return session_config(mode="peer", listen=listen, connect=connect, **kw)


def client_config(routers: Sequence[str] = DEFAULT_ROUTER_LISTEN, **kw) -> zenoh.Config:
    """Client mode: no listener, all traffic through the given router(s)."""
    return session_config(mode="client", listen=[], connect=routers, **kw)


def router_config(listen: Sequence[str] = DEFAULT_ROUTER_LISTEN, connect: Sequence[str] = (),
                  **kw) -> zenoh.Config:
    kw.setdefault("adminspace", True)
    return session_config(mode="router", listen=listen, connect=connect, **kw)


def open_session(config: zenoh.Config | None = None, **kw) -> zenoh.Session:
    """``zenoh.open(config or session_config(**kw))``.  A host without a usable /dev/shm
    (Zenoh's shared-memory segment) is one line, ``protocol.errors.UsageError`` (exit 2)."""
    try:
        return zenoh.open(config if config is not None else session_config(**kw))
    except zenoh.ZError as e:
        if "shm" not in str(e).lower():
            raise
        from .errors import UsageError
        why = str(e).split(" at /")[0]          # drop the Rust source location
        raise UsageError(f"Zenoh needs a writable /dev/shm (a tmpfs) and cannot use this "
                         f"host's ({why}): mount one, e.g. `mount -t tmpfs -o mode=1777 shm "
                         "/dev/shm` (containers: --shm-size / shm_size)") from None


def listening_locators(session: zenoh.Session, timeout: float = 2.0) -> list[str]:
    """Locators the session actually listens on (resolves tcp/127.0.0.1:0). Needs a config
    built with ``adminspace=True`` (routers have it by default)."""
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout):
        ok = reply.ok
        if ok is None:
            continue
        try:
            info = json.loads(ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(info, dict) and "locators" in info:
            return [str(x) for x in info["locators"]]
    raise RuntimeError("no locators in the admin space (was the session opened with adminspace=True?)")


def run_router(listen: Sequence[str] = DEFAULT_ROUTER_LISTEN, *, connect: Sequence[str] = (),
               stop: threading.Event | None = None,
               ready: Callable[[zenoh.Session], None] | None = None,
               config: zenoh.Config | None = None, **kw) -> None:
    """Run a Zenoh router (a session in router mode) until ``stop`` is set.

    ``ready(session)`` is called once the router is open (e.g. to report
    ``listening_locators(session)``). Without ``stop`` it runs until KeyboardInterrupt.
    """
    cfg = config if config is not None else router_config(listen=listen, connect=connect, **kw)
    stop = stop if stop is not None else threading.Event()
    session = zenoh.open(cfg)
    try:
        if ready is not None:
            ready(session)
        try:
            stop.wait()
        except KeyboardInterrupt:
            pass
    finally:
        session.close()


# --- `python -m protocol.zenoh_config router ...` ----------------------------------------

ROUTER_CLOSE_GRACE = 3.0           # s from SIGTERM to the router's exit, closed or not


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone router: prints ``READY <locator> ...`` on stdout once listening."""
    import argparse
    import signal
    import sys

    ap = argparse.ArgumentParser(prog="python -m protocol.zenoh_config")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("router", help="run a Zenoh router until SIGTERM/SIGINT")
    r.add_argument("--listen", action="append", help="endpoint (repeatable); default "
                   + DEFAULT_ROUTER_LISTEN[0])
    r.add_argument("--config", help="JSON5 file with a complete router config "
                   "(e.g. written from config_dict / secure_router_dict)")
    a = ap.parse_args(argv)
    zenoh.try_init_log_from_env()   # RUST_LOG=... makes the router log (e.g. ACL decisions)
    stop = threading.Event()

    def on_term(*_) -> None:
        # a router keeps no records: if closing its session hangs (its clients going at
        # the same moment, a loaded host), it still ends within ROUTER_CLOSE_GRACE, so a
        # SIGINT (the launcher's first) or SIGTERM (its second, and its PDEATHSIG) always
        # ends it; the timer starts here, before the close, whose Rust call would keep a
        # later signal's handler from running
        if not stop.is_set():
            t = threading.Timer(ROUTER_CLOSE_GRACE, os._exit, (0,))
            t.daemon = True
            t.start()
        stop.set()
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    cfg = zenoh.Config.from_file(a.config) if a.config else None

    def ready(session: zenoh.Session) -> None:
        try:
            locs = listening_locators(session)
        except RuntimeError:
            locs = []
        print("READY", *locs, flush=True)
        sys.stdout.flush()

    run_router(a.listen or DEFAULT_ROUTER_LISTEN, stop=stop, ready=ready, config=cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


# --- secure deployment profile (mTLS + access control on the router) -----------------------
#
# Every node presents a certificate signed by the deployment CA; its Common Name is its
# identity: "robot-<id>", "plant", or an observer name (recorder, launcher). Robots, plant
# and observers are *clients* of the router (no peer-to-peer links that would bypass the
# router's ACL); the router listens on tls/ only and requires client certificates.

PLANT_CN = "plant"
DEFAULT_OBSERVERS = ("recorder", "launcher")

# zenoh 1.x ACL message names (verified against 1.10.2)
_READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_DELIVER_MESSAGES = ["put", "delete", "declare_subscriber", "declare_liveliness_subscriber",
                     "liveliness_token", "liveliness_query", "reply"]


def robot_cn(robot_id: int) -> str:
    """Certificate Common Name of a robot process."""
    from protocol.keys import check_robot_id
    return f"robot-{check_robot_id(robot_id)}"


def acl_dict(team: str, robot_ids: Iterable[int], *, plant: bool = True,
             observers: Sequence[str] = DEFAULT_OBSERVERS) -> dict:
    """``access_control`` section for the router: default deny; every known identity may
    subscribe/watch everything of the team and be delivered to; robot <id> may put/delete
    only on ``formation/<team>/robot/<id>/**`` and hold only the token
    ``formation/<team>/alive/robot/<id>``; the plant only ``world/**`` and ``alive/plant``;
    observers only read. Unknown identities (and connections without a certificate, which
    the TLS listener refuses anyway) get nothing."""
    from protocol import keys as K
    ids = sorted({K.check_robot_id(r) for r in robot_ids})
    team_all = K.team_keys(team)
    rules: list[dict] = [
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": _READ_MESSAGES, "key_exprs": [team_all]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": _DELIVER_MESSAGES, "key_exprs": [team_all]},
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    everyone: list[str] = []
    for rid in ids:
        sid = robot_cn(rid)
        subjects.append({"id": sid, "cert_common_names": [sid]})
        rules.append({"id": f"{sid}-publish", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": [K.robot_keys_of(team, rid)]})
        rules.append({"id": f"{sid}-alive", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [K.alive_robot_key(team, rid)]})
        policies.append({"rules": [f"{sid}-publish", f"{sid}-alive"], "subjects": [sid]})
        everyone.append(sid)
    if plant:
        subjects.append({"id": PLANT_CN, "cert_common_names": [PLANT_CN]})
        rules.append({"id": "plant-publish", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": [f"{K.team_prefix(team)}/world/**"]})
        rules.append({"id": "plant-alive", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [K.alive_plant_key(team)]})
        policies.append({"rules": ["plant-publish", "plant-alive"], "subjects": [PLANT_CN]})
        everyone.append(PLANT_CN)
    for name in observers:
        if name in everyone:
            raise ValueError(f"observer name {name!r} collides with another identity")
        subjects.append({"id": name, "cert_common_names": [name]})
        everyone.append(name)
    if everyone:
        policies.append({"rules": ["read", "deliver"], "subjects": everyone})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def secure_router_dict(listen: Sequence[str], tls: TlsFiles, team: str, robot_ids: Iterable[int],
                       *, allow_remote: bool = False, **acl_kw) -> dict:
    """Router of the secure profile: tls/ only, client certificates required, ACL on.
    ``allow_remote=True`` for a router listening on a real (non-loopback) address."""
    if not tls.mtls or tls.cert is None:
        raise ValueError("the secure router needs mTLS and its own certificate")
    return config_dict(mode="router", listen=listen, tls=tls, gossip=False, adminspace=True,
                       access_control=acl_dict(team, robot_ids, **acl_kw),
                       allow_remote=allow_remote)


def secure_router_config(listen: Sequence[str], tls: TlsFiles, team: str,
                         robot_ids: Iterable[int], *, allow_remote: bool = False,
                         **acl_kw) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(secure_router_dict(
        listen, tls, team, robot_ids, allow_remote=allow_remote, **acl_kw)))


def secure_client_config(routers: Sequence[str], tls: TlsFiles, *,
                         allow_remote: bool = False) -> zenoh.Config:
    """A robot / plant / observer session of the secure profile (client of the router);
    ``allow_remote=True`` to reach a router on a real (non-loopback) address."""
    if not tls.mtls or tls.cert is None:
        raise ValueError("a secure client needs mTLS and its own certificate")
    return session_config(mode="client", listen=[], connect=routers, tls=tls, gossip=False,
                          allow_remote=allow_remote)
