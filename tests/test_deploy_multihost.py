"""Several hosts on one machine: the paper scenario with every process in its own network
namespace, against the same scenario on loopback.

Topology (all of it created by this test, under a unique name prefix, deleted in a
``finally`` even on failure)::

    netns <p>sw:   bridge br0 (no address), multicast snooping off
                   ports p-router, p-plant, p-r1, p-r2, p-r3 (veth)
    netns <p>router  eth0 10.77.6.1/24   Zenoh router, tcp/10.77.6.1:7447
    netns <p>plant   eth0 10.77.6.2/24   formation plant (CAN channels robot1..3)
    netns <p>r<N>    eth0 10.77.6.1N/24  formation robot --id N (CAN channel robot<N>)
    netns <p>obs     eth0 10.77.6.9/24   run observer (tests/deploy_observer.py)

Zenoh: every process is a *client* of the router (no peer links, multicast scouting off),
with the deployment's secure profile when the openssl CLI is there: mTLS (one certificate
per process, CN = identity, router certificate for IP 10.77.6.1) and the router's ACL
(docs/zenoh-security.md); plain TCP otherwise (the report says which).
CAN: the UDP fallback bus bound to each namespace's ``eth0`` and address, TTL 1, so a
robot's channel reaches the plant across the bridge.  No address of the machine's own
interfaces is used: the 10.77.6.0/24 addresses exist only inside these namespaces.

Scheduling as the launcher's: plant and robots SCHED_FIFO (formation.launch.RT_PLANT /
RT_ROBOT); the router too (``chrt``, the robots' priority: every sample crosses it, and
a router host runs nothing else); the observer normal.

Outcome checked over paper-static's first CUT_AT s (the same as on loopback): the leader
on its way (not stopped), zero collisions,
each follower's formation error within the loopback run's bounds (rms within 1.5x, worst
instant within 2x + 5 cm).  The loopback run is ``formation launch --router`` at the same
``--speed`` (FORMATION_MULTIHOST_SPEED, default 2).  FORMATION_MULTIHOST_ZENOH=tcp runs
the namespaces without TLS.  The numbers of both runs go to ``comparison.json`` in the
test's tmp dir and to stdout (``pytest -s``).
"""
from __future__ import annotations

import ctypes
import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper-static.toml"
CUT_AT = 40.0              # s of scenario: about 20 m of the leader's way (CI's time)
SCENARIO = PAPER           # the test runs its cut copy (_cut)
OBSERVER = ROOT / "tests" / "deploy_observer.py"
SPEED = float(os.environ.get("FORMATION_MULTIHOST_SPEED", "2"))
SUBNET = "10.77.6"
ROUTER_PORT = 7447
READY_WAIT = 60.0          # wall s for one process's READY line
STOP_WAITS = (3.0, 2.0, 2.0)
# multi-host vs loopback (measured on the idle 2-core machine at 2x: loopback rms 0.014 m,
# max 0.058-0.073 m; multi-host rms 0.014-0.016 m, max 0.058-0.12 m, the max being one
# instant of a late leader pose): rms within 1.5x (the project's launch-vs-simulate rule),
# worst instant within 2x + 5 cm
RMS_FACTOR = 1.5
MAX_FACTOR, MAX_SLACK = 2.0, 0.05

pytestmark = pytest.mark.slow


# --- skip conditions --------------------------------------------------------------------------
def _netns_unavailable() -> str | None:
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CI runs as root)"
    if shutil.which("ip") is None:
        return "iproute2 `ip` not found"
    name = f"fprobe{uuid.uuid4().hex[:8]}"
    r = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` failed: {r.stderr.strip() or r.returncode}"
    try:
        r = subprocess.run(["ip", "-n", name, "link", "add", "pb0", "type", "bridge"],
                           capture_output=True, text=True)
        if r.returncode != 0:
            return f"cannot create a bridge inside a namespace: {r.stderr.strip()}"
        r = subprocess.run(["ip", "-n", name, "link", "add", "pv0", "type", "veth", "peer",
                            "name", "pv1"], capture_output=True, text=True)
        if r.returncode != 0:
            return f"cannot create a veth pair inside a namespace: {r.stderr.strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


# --- namespaces ------------------------------------------------------------------------------
def _ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


def _our_namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.startswith(prefix)]


class Lan:
    """One bridge namespace and one namespace per host, each with eth0 on the bridge."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.sw = f"{prefix}sw"
        self.hosts: dict[str, str] = {}          # host name -> address

    def ns(self, host: str) -> str:
        return f"{self.prefix}{host}"

    def create(self, hosts: dict[str, str]) -> None:
        _ip("netns", "add", self.sw)
        _ip("-n", self.sw, "link", "set", "lo", "up")
        _ip("-n", self.sw, "link", "add", "br0", "type", "bridge", "mcast_snooping", "0")
        _ip("-n", self.sw, "link", "set", "br0", "up")
        for host, addr in hosts.items():
            ns, port = self.ns(host), f"p-{host}"[:15]
            _ip("netns", "add", ns)
            self.hosts[host] = addr
            # both ends are created inside our namespaces: nothing touches the root namespace
            _ip("-n", self.sw, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", self.sw, "link", "set", port, "master", "br0")
            _ip("-n", self.sw, "link", "set", port, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def delete(self) -> list[str]:
        """Delete every namespace with our prefix (veths go with them); -> leftovers."""
        for ns in _our_namespaces(self.prefix):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        return _our_namespaces(self.prefix)


# --- processes --------------------------------------------------------------------------------
def _pdeathsig() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except Exception:
        pass


class Proc:
    """A process in a namespace (``ip netns exec`` execs, so the pid is the process's);
    stdout lines go to a queue (READY/END events) and to a log file, stderr to the log."""

    def __init__(self, name: str, ns: str | None, cmd: list[str], logdir: Path):
        self.name = name
        self.log_path = logdir / f"{name}.log"
        self.log = open(self.log_path, "w")
        full = (["ip", "netns", "exec", ns] if ns else []) + cmd
        self.p = subprocess.Popen(full, stdout=subprocess.PIPE, stderr=self.log,
                                  stdin=subprocess.DEVNULL, text=True, cwd=ROOT,
                                  preexec_fn=_pdeathsig)
        self.pid = self.p.pid
        self.lines: "queue.Queue[str | None]" = queue.Queue()
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        for line in self.p.stdout:
            self.log.write(line)
            self.log.flush()
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_line(self, prefix: str, timeout: float) -> str:
        """The first stdout line starting with ``prefix`` (bounded; fails if the process ends)."""
        deadline = time.monotonic() + timeout
        while True:
            rest = deadline - time.monotonic()
            if rest <= 0:
                raise AssertionError(f"{self.name}: no {prefix!r} line within {timeout:.0f} s; "
                                     f"log:\n{self.tail()}")
            try:
                line = self.lines.get(timeout=rest)
            except queue.Empty:
                continue
            if line is None:
                self.p.wait()
                raise AssertionError(f"{self.name} exited ({self.p.returncode}) before {prefix!r}; "
                                     f"log:\n{self.tail()}")
            if line.startswith(prefix):
                return line

    def tail(self, n: int = 20) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def stop(self, waits=STOP_WAITS) -> int | None:
        for sig, wait in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), waits):
            if self.p.poll() is not None:
                break
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.p.wait(timeout=wait)
            except subprocess.TimeoutExpired:
                pass
        self._t.join(timeout=5)
        self.log.close()
        return self.p.poll()


def _stop_all(procs: list[Proc]) -> None:
    for p in procs:
        try:
            p.stop()
        except Exception:
            pass


# --- PKI (secure profile) ------------------------------------------------------------------
def _openssl(d: Path, *args: str) -> None:
    subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=30)


def make_pki(d: Path, router_ip: str, names: list[str]) -> dict:
    """CA + one certificate per name (CN = name), router with subjectAltName = its IP."""
    d.mkdir(parents=True, exist_ok=True)
    _openssl(d, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
             "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj", "/CN=formation-ca",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    files = {}
    for cn in names:
        _openssl(d, "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
                 "-keyout", f"{cn}.key", "-out", f"{cn}.csr", "-subj", f"/CN={cn}")
        (d / f"{cn}.ext").write_text(f"basicConstraints=CA:FALSE\nsubjectAltName=IP:{router_ip}\n"
                                     "keyUsage=digitalSignature\n"
                                     "extendedKeyUsage=serverAuth,clientAuth\n")
        _openssl(d, "x509", "-req", "-in", f"{cn}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                 "-CAcreateserial", "-out", f"{cn}.pem", "-days", "2", "-extfile", f"{cn}.ext")
        files[cn] = (str(d / "ca.pem"), str(d / f"{cn}.pem"), str(d / f"{cn}.key"))
    return files


# --- runs ------------------------------------------------------------------------------------
def _metrics(out: Path, wall: float) -> dict:
    from formation.launch import finish
    from formation.scenario import load
    m = finish(load(str(SCENARIO)), out, wall, figures=False)
    assert m is not None, f"records in {out} could not be merged: {sorted(os.listdir(out))}"
    return m


def _summary(m: dict) -> dict:
    rob = m["robots"]
    return {"leader_outcome": rob["1"]["outcome"],
            "collisions": m["collisions"],
            "form_rms": {k: v["formation_error_rms"] for k, v in rob.items() if v["role"] == "follower"},
            "form_max": {k: v["formation_error_max"] for k, v in rob.items() if v["role"] == "follower"},
            "leader_pose_age_ms": m.get("launch", {}).get("leader_pose_age_ms"),
            "overruns": m.get("launch", {}).get("overruns_total"),
            "sim_time": m["sim_time"], "wall_time": m["wall_time"]}


def run_loopback(out: Path) -> dict:
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "formation.cli", "launch", str(SCENARIO), "--router",
                        "--speed", repr(SPEED), "--out", str(out), "--no-figures", "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"loopback launch failed ({r.returncode}):\n{r.stderr[-3000:]}"
    m = json.loads((out / "metrics.json").read_text())
    m.setdefault("wall_time", time.monotonic() - t0)
    return m


def run_multihost(lan: Lan, out: Path, secure: bool) -> dict:
    from formation.scenario import load
    from protocol import zenoh_config as zc
    scn = load(str(SCENARIO))
    ids = [r.id for r in scn.robots]
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    team = f"mh{os.getpid()}"
    router_ip = lan.hosts["router"]
    cfg = out / "router.json5"
    tls: dict[str, list[str]] = {}
    if secure:
        names = ["router", zc.PLANT_CN, "recorder"] + [zc.robot_cn(r) for r in ids]
        pki = make_pki(out / "pki", router_ip, names)
        tls = {cn: ["--zenoh-ca", ca, "--zenoh-cert", cert, "--zenoh-key", key]
               for cn, (ca, cert, key) in pki.items()}
        router_ep = f"tls/{router_ip}:{ROUTER_PORT}"
        ca, cert, key = pki["router"]
        doc = zc.secure_router_dict([router_ep], zc.TlsFiles(ca=ca, cert=cert, key=key), team, ids,
                                    allow_remote=True)
    else:
        router_ep = f"tcp/{router_ip}:{ROUTER_PORT}"
        doc = zc.config_dict(mode="router", listen=[router_ep], gossip=False, adminspace=True,
                             allow_remote=True)
    cfg.write_text(json.dumps(doc, indent=2))
    epoch = time.monotonic()       # CLOCK_MONOTONIC is shared by all network namespaces
    py = sys.executable
    from formation.launch import RT_PLANT, RT_ROBOT   # the launcher's SCHED_FIFO priorities
    common = ["--speed", repr(SPEED), "--epoch", repr(epoch), "--team", team, "--out", str(out),
              "--zenoh-mode", "client", "--allow-remote", "--connect", router_ep,
              "--can-interface", "formation_udp", "--can-ifname", "eth0", "--can-ttl", "1"]
    obs_tls: list[str] = []
    if secure:
        ca, cert, key = pki["recorder"]
        obs_tls = ["--ca", ca, "--cert", cert, "--key", key]
    procs: list[Proc] = []
    robots: list[Proc] = []
    try:
        # the router host runs nothing else: give its process the robots' priority, or
        # SCHED_FIFO robots and plant starve it on a small machine (poses queue up in it)
        chrt = ["chrt", "-f", str(RT_ROBOT)]
        if shutil.which("chrt") is None or subprocess.run([*chrt, "true"],
                                                          capture_output=True).returncode != 0:
            chrt = []                         # SCHED_FIFO not permitted: normal scheduling
        router = Proc("router", lan.ns("router"),
                      [*chrt, py, "-m", "protocol.zenoh_config", "router", "--config", str(cfg)], logs)
        procs.append(router)
        ready = router.wait_line("READY", READY_WAIT)
        assert router_ep in ready, ready
        obs = Proc("observer", lan.ns("obs"),
                   [py, str(OBSERVER), "--connect", router_ep, "--allow-remote", "--team", team,
                    "--robots", ",".join(map(str, ids)), "--duration", repr(scn.duration),
                    "--timeout", repr(scn.duration / SPEED + 120.0), *obs_tls], logs)
        procs.append(obs)
        plant = Proc("plant", lan.ns("plant"),
                     [py, "-m", "plant.process", str(SCENARIO), *common,
                      "--can-local-address", lan.hosts["plant"], "--rt-priority", str(RT_PLANT),
                      *tls.get(zc.PLANT_CN, [])], logs)
        procs.append(plant)
        plant.wait_line("READY plant", READY_WAIT)
        t_start = time.monotonic()
        for rid in ids:
            r = Proc(f"robot{rid}", lan.ns(f"r{rid}"),
                     [py, "-m", "agents.robot", str(SCENARIO), "--id", str(rid), *common,
                      "--can-local-address", lan.hosts[f"r{rid}"], "--rt-priority", str(RT_ROBOT),
                      *tls.get(zc.robot_cn(rid), [])], logs)
            procs.append(r)
            robots.append(r)
        for r in robots:
            r.wait_line("READY robot", READY_WAIT)
        obs.wait_line("READY all", READY_WAIT)
        end = obs.wait_line("END", scn.duration / SPEED + 120.0)
        wall = time.monotonic() - t_start
    except BaseException:
        for p in procs:
            print(f"--- {p.name} (pid {p.pid}) ---\n{p.tail()}", file=sys.stderr)
        raise
    finally:
        _stop_all(robots)
        _stop_all([p for p in procs if p.name == "plant"])
        _stop_all([p for p in procs if p.name not in ("plant",) and p not in robots])
    for p in procs:
        assert p.p.poll() is not None, f"{p.name} (pid {p.pid}) still running"
    m = _metrics(out, wall)
    m["multihost"] = {"end": end, "router": router_ep, "hosts": dict(lan.hosts),
                      "zenoh": "mtls+acl" if secure else "tcp"}
    for rid in ids:
        tm = json.loads((out / f"timing-robot{rid}.json").read_text())
        m["multihost"][f"robot{rid}_counters"] = tm.get("counters")
    return m


@pytest.fixture
def lan():
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    prefix = f"fm6{uuid.uuid4().hex[:6]}"
    net = Lan(prefix)
    hosts = {"router": f"{SUBNET}.1", "plant": f"{SUBNET}.2", "obs": f"{SUBNET}.9",
             "r1": f"{SUBNET}.11", "r2": f"{SUBNET}.12", "r3": f"{SUBNET}.13"}
    try:
        net.create(hosts)
        yield net
    finally:
        left = net.delete()
        assert not left, f"namespaces left behind: {left}"


def test_paper_static_across_namespaces_matches_loopback(lan, tmp_path, monkeypatch):
    from formation.generate import cut
    monkeypatch.setattr(sys.modules[__name__], "SCENARIO", cut(PAPER, CUT_AT, tmp_path))
    loop = _summary(run_loopback(tmp_path / "loopback"))
    want = os.environ.get("FORMATION_MULTIHOST_ZENOH", "mtls")      # mtls | tcp
    secure = want == "mtls" and shutil.which("openssl") is not None
    multi_m = run_multihost(lan, tmp_path / "multihost", secure)
    multi = _summary(multi_m)
    report = {"speed": SPEED, "loopback": loop, "multihost": multi,
              "multihost_detail": multi_m["multihost"]}
    (tmp_path / "comparison.json").write_text(json.dumps(report, indent=2, default=float))
    print(json.dumps(report, indent=2, default=float))
    # the loopback run is the reference: it must itself show the paper outcome
    # (cut at CUT_AT s: the leader is still on its way, metrics' "timeout", not stopped)
    assert loop["leader_outcome"] == "timeout", f"loopback run: leader stopped: {loop}"
    assert loop["collisions"] == 0, loop
    # the same outcome across the namespaces
    assert multi["leader_outcome"] == "timeout", f"multi-host: leader stopped: {report}"
    assert multi["collisions"] == 0, report
    for rid in loop["form_rms"]:
        for key, bound in (("form_rms", RMS_FACTOR * loop["form_rms"][rid]),
                           ("form_max", MAX_FACTOR * loop["form_max"][rid] + MAX_SLACK)):
            assert multi[key][rid] <= bound, (f"robot {rid} {key} {multi[key][rid]:.4f} m > "
                                              f"{bound:.4f} m (loopback {loop[key][rid]:.4f} m)")
    # nothing was lost on the way: the CAN fallback delivered, Zenoh delivered
    for rid in loop["form_rms"]:
        c = multi_m["multihost"][f"robot{rid}_counters"]
        assert c["can_rx"] > 0 and c["zenoh_errors"] == 0, c
