"""Issue 13: ``formation launch --secure`` (per-run CA, one certificate per process, mTLS
router on 127.0.0.1 with the run's ACL; formation/secure.py).

Fast: the credentials (0700 dir, 0600 files, CN = identity, SAN 127.0.0.1, no CA key on
disk, removed), the router's config (tls only, mTLS, ACL scopes), and the two one-line
errors (exit 2): no ``cryptography``; a router that cannot start with TLS.

Slow (one plain and one secure launch of paper-static's first CUT_AT s, sequentially, at
FORMATION_SECURE_SPEED, default 2x): while each run is going, a separate *forger process*
(only zenoh + the project's message codec) forges the leader's pose -- y + 3 m,
seq = genuine + 1e6, stamp extrapolated, 100 Hz for FORGE_S wall s:

* plain launch (control): it connects without a credential and its poses DO reach the
  followers (their leader estimate counts them ``implausible``): the measurement below can
  see a forged pose that arrives;
* ``--secure``: without a certificate it cannot open a session; with robot 2's
  certificate (taken from the run's command lines: a compromised robot) it connects, sees
  the genuine leader poses and the followers' subscriptions (matching), but its puts on
  robot 1's pose are denied by the router: the followers never receive one (no
  ``implausible``, no neighbour-table rejects), and the run goes on as usual.

Sync on events only: the launcher's "all N processes ready" line, the forger's first
genuine pose and its publisher's matching status.  The overhead of --secure (leader-pose
age p99, CPU per robot process) against the plain run is printed (``pytest -s``) and
written to ``secure-overhead.json`` in the test's tmp dir.
"""
from __future__ import annotations

import json
import os
import queue
import signal
import stat
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from formation import secure
from protocol import zenoh_config as zc

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "scenarios" / "paper-static.toml"
SPEED = float(os.environ.get("FORMATION_SECURE_SPEED", "2"))
FORGE_S = 6.0
CUT_AT = 60.0           # s of scenario: at 2x, 30 s of wall for two forgers of 6 s each
LEADER, FOLLOWERS, IMPOSTOR = 1, (2, 3), 2
READY_WAIT = 120.0


# --- fast --------------------------------------------------------------------------------------
def test_run_credentials_are_private_and_removed():
    from cryptography import x509
    pki = secure.make_run_pki(secure.identities([1, 2, 3]))
    try:
        assert stat.S_IMODE(pki.dir.stat().st_mode) == 0o700
        files = sorted(p.name for p in pki.dir.iterdir())
        assert "ca.key" not in files and len(files) == 1 + 2 * 6, files     # CA key: memory only
        for p in pki.dir.iterdir():
            assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        for cn in ("router", "launcher", "plant", "robot-1", "robot-2", "robot-3"):
            cert = x509.load_pem_x509_certificate(pki.certs[cn][0].read_bytes())
            assert cert.subject.rfc4514_string() == f"CN={cn}"
            san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
        args = pki.args("robot-2")
        assert args[:2] == ["--zenoh-mode", "client"] and str(pki.certs["robot-2"][1]) in args
    finally:
        pki.remove()
    assert not pki.dir.exists()


def test_router_config_is_mtls_on_loopback_with_the_runs_acl():
    pki = secure.make_run_pki(secure.identities([1, 2, 3]))
    try:
        doc = json.loads(secure.write_router_config(pki, "tls/127.0.0.1:7447", "t", [1, 2, 3])
                         .read_text())
    finally:
        pki.remove()
    assert doc["listen"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert doc["scouting"]["multicast"]["enabled"] is False
    assert doc["transport"]["link"]["protocols"] == ["tls"]
    assert doc["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = doc["access_control"]
    rules = {r["id"]: r for r in acl["rules"]}
    puts: dict[str, set] = {}
    for pol in acl["policies"]:
        for sub in pol["subjects"]:
            puts.setdefault(sub, set()).update(
                k for r in pol["rules"] for k in rules[r]["key_exprs"]
                if "put" in rules[r]["messages"] and "ingress" in rules[r]["flows"])
    assert acl["default_permission"] == "deny"
    assert puts == {"robot-1": {"formation/t/robot/1/**"}, "robot-2": {"formation/t/robot/2/**"},
                    "robot-3": {"formation/t/robot/3/**"}, "plant": {"formation/t/world/**"},
                    "launcher": set()}


def _cli(code: str, tmp: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, str(SCENARIO), str(tmp / "out")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_secure_without_cryptography_is_one_line_exit_2(tmp_path):
    r = _cli("import sys; sys.modules['cryptography'] = None\n"
             "from formation.cli import main\n"
             "sys.exit(main(['launch', sys.argv[1], '--secure', '--out', sys.argv[2], '--quiet']))",
             tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cryptography" in lines[0], r.stderr
    assert not (tmp_path / "out" / "processes.json").exists()       # before any work


def test_router_that_cannot_start_tls_is_one_line_exit_2(tmp_path):
    """A broken router key (the router exits at once): one line naming it, exit 2, no
    process left, the credentials removed."""
    r = _cli("import sys\n"
             "from formation import secure\n"
             "real = secure.make_run_pki\n"
             "def broken(*a, **k):\n"
             "    pki = real(*a, **k)\n"
             "    pki.certs['router'][1].write_text('not a key')\n"
             "    print('PKI', pki.dir, flush=True)\n"
             "    return pki\n"
             "secure.make_run_pki = broken\n"
             "from formation.cli import main\n"
             "sys.exit(main(['launch', sys.argv[1], '--secure', '--out', sys.argv[2], '--quiet']))",
             tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--secure: the TLS router" in lines[0], r.stderr
    pki_dir = Path(r.stdout.split("PKI", 1)[1].split()[0])
    assert not pki_dir.exists()
    procs = json.loads((tmp_path / "out" / "processes.json").read_text())["processes"]
    assert [p["role"] for p in procs] == ["router"]
    for pid in procs[0]["pids"]:
        assert not Path(f"/proc/{pid}").exists() or \
            Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z", f"router {pid} still running"


# --- slow: launches with a forger ----------------------------------------------------------------
FORGER = r"""
import sys, threading, time
import zenoh
from protocol import keys, messages as m, zenoh_config as zc
ep, ca, cert, key, team, leader, seconds = sys.argv[1:8]
leader, seconds = int(leader), float(seconds)
if ca:
    tls = zc.TlsFiles(ca=ca, cert=cert or None, key=key or None)
    cfg = zc.session_config(mode="client", listen=[], connect=[ep], tls=tls, gossip=False)
else:       # the plain launch: a peer of the launcher's endpoint, no credential
    cfg = zc.session_config(mode="peer", connect=[ep])
try:
    s = zenoh.open(cfg)
except Exception as e:
    print("REFUSED", type(e).__name__, (str(e).splitlines() or [""])[0][:200], flush=True)
    sys.exit(3)
last = {}
got = threading.Event()
def on_pose(sample):
    try:
        p = m.Pose.decode(sample.payload)
    except m.ProtocolError:
        return
    if p.seq < 1_000_000:
        last["p"], last["rx"] = p, time.monotonic()
        last["n"] = last.get("n", 0) + 1
        got.set()
sub = s.declare_subscriber(keys.pose_key(team, leader), on_pose)
if not got.wait(30.0):
    print("NO_GENUINE", flush=True)
    s.close()
    sys.exit(4)
pub = s.declare_publisher(keys.pose_key(team, leader))
ev = threading.Event()
ml = pub.declare_matching_listener(lambda st: ev.set() if st.matching else None)
print("MATCHED", bool(pub.matching_status.matching or ev.wait(10.0)), flush=True)
sent, t_end = 0, time.monotonic() + seconds
while time.monotonic() < t_end:
    g, rx = last["p"], last["rx"]
    age = time.monotonic() - rx
    pub.put(m.Pose(robot_id=leader, seq=g.seq + 1_000_000 + sent, stamp=g.stamp + age,
                   x=g.x, y=g.y + 3.0, theta=g.theta, v=g.v, w=g.w, mode=g.mode).encode())
    sent += 1
    time.sleep(0.01)              # 100 Hz (a forging rate, not a synchronisation)
print("GENUINE", last["n"], flush=True)
print("SENT", sent, flush=True)
s.close()
print("DONE", flush=True)
"""


def run_forger(endpoint: str, team: str, tls: tuple[str, str, str] | None) -> tuple[int, dict]:
    ca, cert, key = tls or ("", "", "")
    cp = subprocess.run([sys.executable, "-c", FORGER, endpoint, ca, cert, key, team, str(LEADER),
                         repr(FORGE_S)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    out = {}
    for line in cp.stdout.splitlines():
        word, _, rest = line.partition(" ")
        out[word] = rest
    out["stderr"] = cp.stderr[-2000:]
    return cp.returncode, out


def _arg(cmd: list[str], opt: str) -> str:
    return cmd[cmd.index(opt) + 1]


class Launch:
    """``formation launch`` as a child; its stderr lines read by a thread."""

    def __init__(self, scenario: Path, out: Path, secure_: bool):
        self.out = out
        cmd = [sys.executable, "-m", "formation.cli", "launch", str(scenario), "--out", str(out),
               "--speed", repr(SPEED), "--no-figures"] + (["--secure"] if secure_ else [])
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.lines: list[str] = []
        self.ready: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, args=(self.proc.stderr,), daemon=True).start()
        threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)
            if "processes ready after" in line:
                self.ready.put(line)
        self.ready.put(None)                    # EOF: no readiness will come

    def wait_ready(self) -> None:
        line = self.ready.get(timeout=READY_WAIT)
        assert line is not None, "launch ended before readiness:\n" + "".join(self.lines[-30:])

    def finish(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)       # the launcher stops its children
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            raise AssertionError("launch did not end in time:\n" + "".join(self.lines[-30:]))


def _forged_seen(out: Path) -> dict[int, int]:
    """Per follower: leader poses its estimate rejected as implausible / seq_jump / future,
    plus its neighbour table's rejects of robot 1's poses (a forged pose that arrived)."""
    seen = {}
    for rid in FOLLOWERS:
        c = json.loads((out / f"timing-robot{rid}.json").read_text())["counters"]
        seen[rid] = (sum(c.get(f"leader_{k}", 0) for k in ("implausible", "seq_jump", "future"))
                     + sum(v for k, v in c.items() if k.startswith("rej_neighbour_pose_")))
    return seen


def _summary(out: Path) -> dict:
    m = json.loads((out / "metrics.json").read_text())
    rob = m["robots"]
    cpu = {rid: json.loads((out / f"timing-robot{rid}.json").read_text())["cpu_s"]
           for rid in (LEADER, *FOLLOWERS)}
    return {"leader_outcome": rob[str(LEADER)]["outcome"],
            "collisions": m["collisions"],
            "form_rms": {r: rob[str(r)]["formation_error_rms"] for r in FOLLOWERS},
            "form_max": {r: rob[str(r)]["formation_error_max"] for r in FOLLOWERS},
            "pose_age_ms": m["launch"]["leader_pose_age_ms"],
            "wall_time": m["wall_time"], "sim_time": m["sim_time"],
            "cpu_s": cpu, "cpu_per_wall": {r: v / m["wall_time"] for r, v in cpu.items()},
            "cpu_per_sim_s": {r: v / m["sim_time"] for r, v in cpu.items()},
            "overruns": m["launch"]["overruns_total"],
            "forged_seen": _forged_seen(out)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The plain run (control) and the secure run, one after the other, each with forgers."""
    base = tmp_path_factory.mktemp("secure")
    # the first CUT_AT s: the forgers' whole window and the followers' slots along the
    # leader's first leg (the rest of the way to the goal adds nothing here)
    from formation.generate import cut
    scenario = cut(SCENARIO, CUT_AT, base)
    res: dict = {}
    for name in ("plain", "secure"):
        out = base / name
        la = Launch(scenario, out, secure_=name == "secure")
        try:
            la.wait_ready()
            info = json.loads((out / "processes.json").read_text())
            ep, team = info["zenoh"]["endpoint"], info["team"]
            forgers = {}
            if name == "secure":
                robot2 = next(p for p in info["processes"] if p["robot"] == IMPOSTOR)["cmd"]
                ca = _arg(robot2, "--zenoh-ca")
                forgers["no-cert"] = run_forger(ep, team, (ca, "", ""))
                forgers["robot-2"] = run_forger(ep, team, (ca, _arg(robot2, "--zenoh-cert"),
                                                           _arg(robot2, "--zenoh-key")))
            else:
                forgers["no-cert"] = run_forger(ep, team, None)
            rc = la.finish(timeout=300.0 / SPEED + 120.0)
        except BaseException:
            if la.proc.poll() is None:
                la.proc.send_signal(signal.SIGINT)
                la.proc.wait(timeout=60)
            raise
        res[name] = {"rc": rc, "info": info, "forgers": forgers, "stderr": "".join(la.lines),
                     "out": out}
        if rc == 0:
            res[name]["summary"] = _summary(out)
    if all("summary" in r for r in res.values()):
        p, s = res["plain"]["summary"], res["secure"]["summary"]
        overhead = {"speed": SPEED, "plain": p, "secure": s,
                    "pose_age_p99_ms": {"plain": p["pose_age_ms"]["p99"],
                                        "secure": s["pose_age_ms"]["p99"]},
                    "cpu_per_sim_s_per_robot": {r: {"plain": p["cpu_per_sim_s"][r],
                                                    "secure": s["cpu_per_sim_s"][r]}
                                                for r in p["cpu_s"]}}
        (base / "secure-overhead.json").write_text(json.dumps(overhead, indent=2, default=str))
        print("\nsecure-overhead:", json.dumps(overhead, default=str))
    return res


@pytest.mark.slow
def test_control_plain_launch_lets_the_forger_reach_the_followers(runs):
    r = runs["plain"]
    assert r["rc"] == 0, r["stderr"][-3000:]
    assert "zenoh: no authentication" in r["stderr"] and "use --secure" in r["stderr"]
    rc, out = r["forgers"]["no-cert"]
    assert rc == 0 and out.get("MATCHED") == "True" and int(out["SENT"]) > 100, out
    seen = r["summary"]["forged_seen"]
    assert all(n > 0 for n in seen.values()), seen     # forged poses arrived (and were gated)


@pytest.mark.slow
def test_secure_launch_keeps_forgers_away_from_the_followers(runs):
    r = runs["secure"]
    assert r["rc"] == 0, r["stderr"][-3000:]
    assert "zenoh: secured (--secure)" in r["stderr"] and "no authentication" not in r["stderr"]
    ep = r["info"]["zenoh"]["endpoint"]
    assert ep.startswith("tls/127.0.0.1:") and r["info"]["zenoh"]["secure"] is True
    assert not Path(r["info"]["zenoh"]["credentials"]).exists()     # removed with the run
    rc, out = r["forgers"]["no-cert"]
    assert rc == 3 and "REFUSED" in out, out                         # no session at all
    rc, out = r["forgers"]["robot-2"]
    assert rc == 0, out
    assert int(out["GENUINE"]) > 0 and out["MATCHED"] == "True" and int(out["SENT"]) > 100, out
    s = r["summary"]
    assert s["forged_seen"] == {rid: 0 for rid in FOLLOWERS}, s["forged_seen"]
    # the cut run ends with the leader still on its way (metrics' "timeout"), not stopped
    assert s["leader_outcome"] == "timeout" and s["collisions"] == 0, s
    assert all(v <= 0.05 for v in s["form_rms"].values()), s["form_rms"]
    if "summary" in runs["plain"]:          # slot error within 0.03 m of the plain run's
        p = runs["plain"]["summary"]
        for rid in FOLLOWERS:
            assert abs(s["form_rms"][rid] - p["form_rms"][rid]) <= 0.03, (s["form_rms"], p["form_rms"])
    assert (r["out"] / "metrics.json").is_file() and (r["out"] / "trajectory.csv").is_file()
