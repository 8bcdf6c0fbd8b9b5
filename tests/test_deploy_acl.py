"""Issue 6, "who may publish": mTLS + access control on the router (secure profile).

Certificates are generated at test time with the openssl CLI (one per robot, CN = identity).
A router process enforces the ACL built by ``protocol.zenoh_config.acl_dict``; rogue
*processes* try to forge the leader's pose and liveliness token:

  * "intruder"   valid certificate of the deployment CA, unknown identity
  * "robot-2"    a legitimate robot's certificate, trying to speak for robot 0 (the leader)
  * no-cert      TLS without a client certificate
  * evil-ca      a certificate with CN "robot-0" signed by another CA

A follower (robot-1's session) must never receive a forged pose or see a forged token;
the router's log shows the denials; the leader's own puts are received. All on 127.0.0.1,
multicast scouting off.
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from protocol import keys, messages as m, zenoh_config as zc

REPO = Path(__file__).resolve().parents[1]
TEAM = "acl"
LEADER = 0
FOLLOWER = 1
TIMEOUT = 10.0
FORGED_X = 666.0

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not found")


# --- PKI --------------------------------------------------------------------------------------

def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _make_cert(d: Path, ca: str, cn: str, out: str | None = None) -> zc.TlsFiles:
    out = out or cn
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{out}.key", "-out", f"{out}.csr", "-subj", f"/CN={cn}", cwd=d)
    (d / f"{out}.ext").write_text("basicConstraints=CA:FALSE\n"
                                  "subjectAltName=IP:127.0.0.1,DNS:localhost\n"
                                  "keyUsage=digitalSignature\n"
                                  "extendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", f"{out}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{out}.pem", "-days", "2", "-extfile", f"{out}.ext", cwd=d)
    return zc.TlsFiles(ca=d / "ca.pem", cert=d / f"{out}.pem", key=d / f"{out}.key")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    _make_ca(d, "ca")
    _make_ca(d, "evil-ca")
    ids = {cn: _make_cert(d, "ca", cn) for cn in
           ("router", zc.robot_cn(0), zc.robot_cn(1), zc.robot_cn(2), "intruder")}
    ids["evil-robot-0"] = _make_cert(d, "evil-ca", zc.robot_cn(0), out="evil-robot-0")
    ids["no-cert"] = zc.TlsFiles(ca=d / "ca.pem")
    return ids


# --- router process ---------------------------------------------------------------------------

class RouterProcess:
    """``python -m protocol.zenoh_config router --config <file>`` with ACL tracing on stderr."""

    def __init__(self, cfg: dict, tmp: Path):
        path = tmp / "router.json5"
        path.write_text(json.dumps(cfg))
        self.endpoint = cfg["listen"]["endpoints"][0]
        env = dict(os.environ, RUST_LOG="warn,zenoh::net::routing::interceptor::access_control=trace")
        self.proc = subprocess.Popen([sys.executable, "-m", "protocol.zenoh_config", "router",
                                      "--config", str(path)], cwd=REPO, env=env, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self._cond = threading.Condition()
        self.log: list[str] = []
        self._ready: queue.Queue = queue.Queue()
        # zenoh's tracing output goes to stdout, next to our READY line: read both streams
        threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True).start()
        threading.Thread(target=self._read, args=(self.proc.stderr,), daemon=True).start()
        try:
            self._ready.get(timeout=TIMEOUT)
        except queue.Empty:
            self.stop()
            raise AssertionError("router did not report READY:\n" + "".join(self.log[-20:]))

    def _read(self, stream) -> None:
        ansi = re.compile(r"\x1b\[[0-9;]*m")
        for line in stream:
            line = ansi.sub("", line)
            if line.startswith("READY"):
                self._ready.put(line)
            with self._cond:
                self.log.append(line)
                self._cond.notify_all()

    def wait_log(self, pattern: str, timeout: float = TIMEOUT) -> bool:
        rx = re.compile(pattern)
        with self._cond:
            return self._cond.wait_for(lambda: any(rx.search(l) for l in self.log), timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=TIMEOUT)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def router_factory(pki, tmp_path):
    started: list[RouterProcess] = []

    def start(acl: bool = True) -> RouterProcess:
        ep = zc.tcp_endpoint(zc.free_tcp_port(), proto="tls")
        if acl:
            cfg = zc.secure_router_dict([ep], pki["router"], TEAM, [0, 1, 2])
        else:   # control experiment: same mTLS router, no access control
            cfg = zc.config_dict(mode="router", listen=[ep], tls=pki["router"], gossip=False,
                                 adminspace=True)
        r = RouterProcess(cfg, tmp_path)
        started.append(r)
        return r

    yield start
    for r in started:
        r.stop()


# --- rogue process ----------------------------------------------------------------------------

ROGUE = r"""
import sys, threading
import zenoh
from protocol import keys, messages as m, zenoh_config as zc
ep, ca, cert, key, team, wait_match = sys.argv[1:7]
tls = zc.TlsFiles(ca=ca, cert=cert or None, key=key or None)
cfg = zc.session_config(mode="client", listen=[], connect=[ep], tls=tls, gossip=False)
try:
    s = zenoh.open(cfg)
except Exception as e:
    print("REFUSED", type(e).__name__, str(e).splitlines()[0] if str(e) else "", flush=True)
    sys.exit(3)
print("ZID", s.zid(), flush=True)
token = zc.declare_alive(s, keys.alive_robot_key(team, 0))        # forged leader token
pub = s.declare_publisher(keys.pose_key(team, 0))
if wait_match == "1":   # only identities that can see the subscriber ever match
    ev = threading.Event()
    ml = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
    print("MATCHED", pub.matching_status.matching or ev.wait(5.0), flush=True)
for i in range(5):
    pub.put(m.Pose(robot_id=0, seq=1000 + i, stamp=0.0, x=%r, y=0.0, theta=0.0, v=0.0, w=0.0,
                   mode="run").encode())
token.undeclare()
s.close()
print("DONE", flush=True)
""" % FORGED_X


def run_rogue(endpoint: str, tls: zc.TlsFiles, wait_match: bool) -> tuple[int, dict[str, str]]:
    cp = subprocess.run([sys.executable, "-c", ROGUE, endpoint, str(tls.ca), str(tls.cert or ""),
                         str(tls.key or ""), TEAM, "1" if wait_match else "0"],
                        cwd=REPO, capture_output=True, text=True, timeout=30)
    out = {}
    for line in cp.stdout.splitlines():
        word, _, rest = line.partition(" ")
        out[word] = rest
    return cp.returncode, out


# --- legit follower/leader --------------------------------------------------------------------

class Follower:
    def __init__(self, session: zenoh.Session):
        self.poses: queue.Queue = queue.Queue()
        self.all: list = []
        self._sub = session.declare_subscriber(keys.pose_key(TEAM, LEADER), self._on)
        self.alive = zc.AliveWatcher(session, keys.alive_robot_key(TEAM, LEADER))

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            p = m.Pose.decode(sample.payload)
        except m.ProtocolError as e:
            p = e
        self.all.append(p)
        self.poses.put(p)


def leader_publishes(session: zenoh.Session, n: int = 3):
    """(sent poses, token, publisher): keep the token referenced, dropping it undeclares it."""
    token = zc.declare_alive(session, keys.alive_robot_key(TEAM, LEADER))
    pub = session.declare_publisher(keys.pose_key(TEAM, LEADER))
    ev = threading.Event()
    ml = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
    assert pub.matching_status.matching or ev.wait(TIMEOUT), "leader never matched the follower"
    ml.undeclare()
    sent = [m.Pose(robot_id=LEADER, seq=i, stamp=0.1 * i, x=1.0 + i, y=2.0, theta=0.0, v=0.5,
                   w=0.0, mode="run") for i in range(n)]
    for p in sent:
        pub.put(p.encode())
    return sent, token, pub


# --- tests ------------------------------------------------------------------------------------

@pytest.mark.slow
def test_only_the_leader_may_publish_the_leader_pose(pki, router_factory):
    router = router_factory(acl=True)
    ep = router.endpoint
    follower_s = zenoh.open(zc.secure_client_config([ep], pki[zc.robot_cn(FOLLOWER)]))
    leader_s = None
    try:
        follower = Follower(follower_s)

        # 1. rogues, one after the other, each a separate process
        rc, out = run_rogue(ep, pki["intruder"], wait_match=False)
        assert rc == 0 and "DONE" in out, out
        intruder = out["ZID"]
        rc, out = run_rogue(ep, pki[zc.robot_cn(2)], wait_match=True)
        assert rc == 0 and "DONE" in out, out
        impostor = out["ZID"]
        assert out["MATCHED"] == "True"    # it sees the follower, so its puts really went out
        rc, out = run_rogue(ep, pki["no-cert"], wait_match=False)
        assert rc == 3 and "REFUSED" in out, out
        rc, out = run_rogue(ep, pki["evil-robot-0"], wait_match=False)
        assert rc == 3 and "REFUSED" in out, out

        # 2. the router saw and denied them
        assert router.wait_log(rf"{intruder} did not match any configured ACL subject\. "
                               r"Default permission `Deny`"), "".join(router.log[-30:])
        leader_pose = re.escape(keys.pose_key(TEAM, LEADER))
        assert router.wait_log(rf"{impostor}.* is unauthorized to Put \(ingress\) on {leader_pose}"), \
            "".join(router.log[-30:])
        assert router.wait_log(rf"{impostor}.* is unauthorized to .*Liveliness.*\(ingress\)"), \
            "".join(router.log[-30:])

        # 3. the legit leader's puts arrive
        leader_s = zenoh.open(zc.secure_client_config([ep], pki[zc.robot_cn(LEADER)]))
        sent, _token, _pub = leader_publishes(leader_s)
        received = [follower.poses.get(timeout=TIMEOUT) for _ in sent]
        assert received == sent
        alive_key = keys.alive_robot_key(TEAM, LEADER)
        assert follower.alive.wait(alive_key, timeout=TIMEOUT)

        # 4. nothing forged ever reached the follower (everything the rogues sent was handled
        #    by the router before the leader's first put, on the same router->follower link)
        assert follower.all == sent
        assert all(not isinstance(p, Exception) and p.x != FORGED_X for p in follower.all)
        assert follower.alive.events == [(alive_key, True)], follower.alive.events
    finally:
        if leader_s is not None:
            leader_s.close()
        follower_s.close()


@pytest.mark.slow
def test_control_without_acl_the_impostor_gets_through(pki, router_factory):
    """Same mTLS router without access control: the forged pose IS delivered, so the test
    above would notice a broken ACL."""
    router = router_factory(acl=False)
    follower_s = zenoh.open(zc.secure_client_config([router.endpoint], pki[zc.robot_cn(FOLLOWER)]))
    try:
        follower = Follower(follower_s)
        rc, out = run_rogue(router.endpoint, pki[zc.robot_cn(2)], wait_match=True)
        assert rc == 0 and out.get("MATCHED") == "True", out
        p = follower.poses.get(timeout=TIMEOUT)
        assert p.x == FORGED_X
    finally:
        follower_s.close()


def test_acl_dict_scopes_each_identity_to_its_own_keys():
    acl = zc.acl_dict(TEAM, [0, 1], observers=("recorder",))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["robot-0"]["cert_common_names"] == ["robot-0"]
    grants: dict[str, list[dict]] = {}
    for pol in acl["policies"]:
        for sub in pol["subjects"]:
            grants.setdefault(sub, []).extend(rules[r] for r in pol["rules"])

    def ingress_puts(subject):
        return {k for r in grants[subject] if "ingress" in r["flows"] and "put" in r["messages"]
                for k in r["key_exprs"]}

    assert ingress_puts("robot-0") == {f"formation/{TEAM}/robot/0/**"}
    assert ingress_puts("robot-1") == {f"formation/{TEAM}/robot/1/**"}
    assert ingress_puts("plant") == {f"formation/{TEAM}/world/**"}
    assert ingress_puts("recorder") == set()
    ke = zenoh.KeyExpr
    assert not any(ke(k).intersects(ke(keys.pose_key(TEAM, 0))) for k in ingress_puts("robot-1"))
    # issue 14: a robot's near keys (its decimated pose on its cell) are its own too
    assert any(ke(k).includes(ke(keys.near_key(TEAM, 1, -3, 4))) for k in ingress_puts("robot-1"))
    assert not any(ke(k).intersects(ke(keys.near_key(TEAM, 0, -3, 4))) for k in ingress_puts("robot-1"))
    # zenoh itself accepts the section (message names, flows)
    zenoh.Config.from_json5(json.dumps({"access_control": acl}))


def test_secure_profile_is_tls_only_on_loopback_without_multicast(pki):
    ep = "tls/127.0.0.1:7447"
    for cfg in (zc.secure_router_config([ep], pki["router"], TEAM, [0, 1]),
                zc.secure_client_config([ep], pki[zc.robot_cn(0)])):
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
        assert json.loads(cfg.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(ValueError):
        zc.secure_client_config([ep], pki["no-cert"])
    with pytest.raises(ValueError):
        zc.secure_router_config(["tcp/127.0.0.1:7447"], pki["router"], TEAM, [0])
