"""Inside the VM (tests/vm/vm.py): the stack over real SocketCAN, then over the fallback bus.

    python tests/vm/guest.py OUT --speed S [--steps socketcan,udp,errors,bench]

Steps (each writes under OUT, a summary in OUT/guest.json; the host-side test asserts):

* setup: ``docker/vcan-setup.sh up 1 2 3`` (its first real run) and ``check``;
* socketcan: ``candump -l`` of can-utils on vcan1..3, then ``formation launch`` of
  tests/vm/vm-short.toml with ``--can-interface socketcan``; once the scenario clock passes
  FAULT_AT (the launcher's progress line), ``ip link set vcan3 down``; the robots' Zenoh
  status reports are recorded;
* udp: the same scenario and speed on the loopback fallback (``formation_udp``), no fault;
  its frames are in the launcher's own candump-format logs (candump cannot read a UDP bus);
* errors: ``formation robot --can-interface socketcan`` on a channel that does not exist
  must end in one line, exit 2, naming it and docker/vcan-setup.sh (the kernel has CAN
  here: the ENODEV path; the host test covers a kernel without CAN);
* bench: the cost of one frame, send + receive between two bus objects of one process,
  SocketCAN against the fallback.

Runs go to a tmpfs and are copied to OUT afterwards (a 9p write per record is slow under
emulation).  Synchronisation is on events: candump's log file existing, the launcher's
progress lines, process exits.  Every process started here is ended by pid."""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCENARIO = ROOT / "tests" / "vm" / "vm-short.toml"
ROBOTS = (1, 2, 3)
FAULT_ROBOT = 3         # its link goes down in the SocketCAN run; robots 1 and 2 are compared
FAULT_AT = 2.0          # scenario s
MISSING = "vcan9"       # a channel that is never created


def sh(cmd: list[str], **kw) -> dict:
    t = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, **kw)
    return {"cmd": cmd, "rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr,
            "wall": time.monotonic() - t}


def formation(*args) -> list[str]:
    return [sys.executable, "-m", "formation.cli", *map(str, args)]


def start_candump(d: Path) -> subprocess.Popen:
    """candump -l (-D: keep going when one of the links goes down) in ``d``; returns once its
    log file exists (it opens it before reading any frame)."""
    d.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen(["candump", "-l", "-D", *(f"vcan{r}" for r in ROBOTS)], cwd=d,
                         stdout=subprocess.DEVNULL, stderr=open(d / "candump.stderr", "w"))
    deadline = time.monotonic() + 30
    while not list(d.glob("candump-*.log")):
        if p.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"candump did not start: {(d / 'candump.stderr').read_text()}")
        time.sleep(0.05)
    return p


def stop(p: subprocess.Popen) -> int:
    if p.poll() is None:
        os.kill(p.pid, signal.SIGTERM)
        try:
            return p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
    return p.wait()


class StatusLog:
    """The robots' Zenoh status reports (mode, reason changes) of a running launch."""

    def __init__(self, processes_json: Path):
        from protocol import keys
        from protocol.messages import Status
        from protocol.zenoh_config import open_session, peer_config
        info = json.loads(processes_json.read_text())
        cmd = next(p["cmd"] for p in info["processes"] if p["role"] == "plant")
        endpoint = cmd[cmd.index("--connect") + 1]
        self.epoch, self.speed = info["epoch"], info["speed"]
        self.changes: list[dict] = []
        self.last: dict[int, tuple] = {}
        self.lock = threading.Lock()
        self.session = open_session(peer_config(connect=[endpoint]))

        def on(sample):
            try:
                st = Status.decode(sample.payload)
            except Exception:
                return
            with self.lock:
                if self.last.get(st.robot_id) != (st.mode, st.reason):
                    self.last[st.robot_id] = (st.mode, st.reason)
                    self.changes.append({"robot": st.robot_id, "mode": st.mode, "reason": st.reason,
                                         "clock": (time.monotonic() - self.epoch) * self.speed})
        self.sub = self.session.declare_subscriber(keys.all_status_key(info["team"]), on)

    def close(self) -> None:
        try:
            self.sub.undeclare()
            self.session.close()
        except Exception:
            pass


PROGRESS = re.compile(r"t=\s*([-\d.]+)/")


def _status_log(processes_json: Path, launcher: subprocess.Popen) -> StatusLog | None:
    deadline = time.monotonic() + 120
    while launcher.poll() is None and time.monotonic() < deadline:
        try:
            return StatusLog(processes_json)
        except (OSError, ValueError, KeyError, StopIteration):    # not there / half written
            time.sleep(0.1)
    return None


WORK = Path("/tmp/vm-work")     # tmpfs in the VM: no 9p round trip per record write


def launch(name: str, out: Path, bus: str, speed: float, fault: bool = False) -> dict:
    """Run ``name`` in WORK/name (tmpfs), then copy it to out/name."""
    try:
        return _launch(name, WORK / name, bus, speed, fault)
    finally:
        if (WORK / name).exists():     # what the test reads (records stay: slow over 9p)
            shutil.copytree(WORK / name, out / name, dirs_exist_ok=True,
                            ignore=shutil.ignore_patterns("*.mcap", "*.npz", "trajectory.csv"))
            shutil.rmtree(WORK / name, ignore_errors=True)


def _launch(name: str, d: Path, bus: str, speed: float, fault: bool) -> dict:
    run = d / "run"
    if fault:       # import (and pay for) Zenoh before the run, not in the middle of it
        import protocol.messages, protocol.zenoh_config  # noqa: F401,E401
    dump = start_candump(d / "candump") if bus == "socketcan" else None
    cmd = formation("launch", SCENARIO, "--can-interface", bus, "--speed", speed,
                    "--out", run, "--no-figures")
    t_start = time.monotonic()
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    res: dict = {"bus": bus, "speed": speed, "cmd": cmd[2:]}
    lines: list[str] = []
    status = None
    try:
        if fault:   # the launcher writes processes.json (its endpoint) before any child starts
            status = _status_log(run / "processes.json", p)
        for line in p.stdout:
            line = line.rstrip("\n")
            lines.append(line)
            print(f"[{name}] {line}", flush=True)
            if not fault:
                continue
            m = PROGRESS.search(line)
            if m and "fault_at" not in res and float(m.group(1)) >= FAULT_AT:
                r = sh(["ip", "link", "set", f"vcan{FAULT_ROBOT}", "down"])
                res["fault_at"] = float(m.group(1))
                res["fault_wall"] = time.monotonic() - t_start
                if status is not None:
                    res["fault_clock"] = (time.monotonic() - status.epoch) * status.speed
                res["fault_cmd_rc"] = r["rc"]
                print(f"[{name}] ip link set vcan{FAULT_ROBOT} down at t~{m.group(1)}: rc {r['rc']}",
                      flush=True)
        res["rc"] = p.wait()
    finally:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGINT)
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
        if status is not None:
            with status.lock:
                res["status_changes"] = list(status.changes)
            status.close()
        if dump is not None:
            res["candump_rc"] = stop(dump)
            logs = sorted((d / "candump").glob("candump-*.log"))
            if logs:
                logs[-1].rename(d / "candump.log")
                res["candump"] = f"{name}/candump.log"
        if fault:
            sh(["ip", "link", "set", f"vcan{FAULT_ROBOT}", "up"])
    res["wall"] = time.monotonic() - t_start
    res["output_tail"] = lines[-40:]
    return res


def bench(n: int, rounds: int = 5) -> dict:
    """Per frame: wall and CPU (this process) of one send plus the matching receive, between
    two bus objects on one channel, two ways: python-can's message path (``send`` /
    ``recv``) and the raw path the loops use (``protocol.bus.send_raw`` / ``raw_receiver``);
    ``rounds`` rounds of ``n`` frames, the buses and paths alternating (a disturbance of the
    VM hits all), the least disturbed round kept."""
    import can

    from protocol.bus import open_bus, raw_receiver, send_raw
    buses = {"socketcan": "vcan1", "formation_udp": "vmbench"}
    pairs = {b: (open_bus(interface=b, channel=ch), open_bus(interface=b, channel=ch))
             for b, ch in buses.items()}
    msg = can.Message(arbitration_id=0x02E, data=bytes(4), is_extended_id=False)
    raw = (0x02E, 4, bytes(4))

    def message_path(tx, rx) -> bool:
        tx.send(msg)
        return rx.recv(1.0) is not None

    def raw_path(tx, rx_raw) -> bool:
        send_raw(tx, (raw,))
        deadline = time.monotonic() + 1.0
        while rx_raw() is None:                 # never blocks: poll, as the loops drain
            if time.monotonic() > deadline:
                return False
        return True
    paths = {"message": message_path, "raw": raw_path}
    res = {f"{b} {pth}": {"frames": 0, "received": 0, "wall_us": [], "cpu_us": []}
           for b in buses for pth in paths}
    # (the path, its sender, its receiver) per key: the raw path receives with raw_receiver
    ends = {(b, pth): (paths[pth], tx, rx if pth == "message" else raw_receiver(rx))
            for b, (tx, rx) in pairs.items() for pth in paths}
    try:
        for one, tx, other in ends.values():    # warm up
            for _ in range(50):
                one(tx, other)
        for _ in range(rounds):
            for (b, pth), (one, tx, other) in ends.items():
                got = 0
                w0, c0 = time.perf_counter(), time.process_time()
                for _ in range(n):
                    got += one(tx, other)
                w, c = time.perf_counter() - w0, time.process_time() - c0
                r = res[f"{b} {pth}"]
                r["frames"] += n
                r["received"] += got
                r["wall_us"].append(w / n * 1e6)
                r["cpu_us"].append(c / n * 1e6)
    finally:
        for tx, rx in pairs.values():
            tx.shutdown()
            rx.shutdown()
    for k, r in res.items():
        r["wall_us_per_frame"] = min(r["wall_us"])
        r["cpu_us_per_frame"] = min(r["cpu_us"])
        print(f"[bench] {k}: {r['wall_us_per_frame']:.0f} us wall, {r['cpu_us_per_frame']:.0f} us CPU "
              f"per frame (send + receive; best of {rounds} rounds of {n}: "
              + ", ".join(f"{x:.0f}" for x in r["wall_us"]) + ")", flush=True)
    return res


def vm_state() -> dict:
    """Memory and /dev/shm use of the guest (the second run of a boot has been the one that
    overloads: 4 of 4 times so far, the first 3 of 3 fine; kept to find out why)."""
    shm = sum(f.stat().st_size for f in Path("/dev/shm").iterdir() if f.is_file())
    return {"free": sh(["free", "-m"])["stdout"], "shm_bytes": shm,
            "shm_files": len(list(Path("/dev/shm").iterdir())),
            "loadavg": Path("/proc/loadavg").read_text().strip()}


def clear_shm() -> None:
    """Every process of the run has ended: what it left in /dev/shm (Zenoh's segments) is
    garbage that only takes the small guest's memory."""
    for f in Path("/dev/shm").iterdir():
        try:
            f.unlink()
        except OSError:
            pass


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--speed", type=float, required=True)
    ap.add_argument("--steps", default="socketcan,udp,errors,bench")
    ap.add_argument("--bench-frames", type=int, default=500)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    steps = a.steps.split(",")
    summary: dict = {"speed": a.speed, "kernel": os.uname().release, "steps": steps,
                     "fault_robot": FAULT_ROBOT, "fault_at": FAULT_AT}
    walls = summary["step_wall"] = {}

    def save():
        (out / "guest.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")

    t0 = time.monotonic()
    summary["vcan_setup"] = sh(["sh", str(ROOT / "docker" / "vcan-setup.sh"), "up",
                                *map(str, ROBOTS)])
    summary["vcan_check"] = sh(["sh", str(ROOT / "docker" / "vcan-setup.sh"), "check",
                                *map(str, ROBOTS)])
    save()
    runs = {"socketcan": ("socketcan", True), "udp": ("formation_udp", False)}
    for name in [x for x in steps if x in runs]:      # in the order given
        bus, fault = runs[name]
        if True:
            t = time.monotonic()
            summary[f"before_{name}"] = vm_state()
            summary[name] = launch(name, out, bus, a.speed, fault)
            walls[name] = time.monotonic() - t
            clear_shm()
            save()
    if "errors" in steps:
        t = time.monotonic()
        summary["error_missing_channel"] = sh(formation(
            "robot", SCENARIO, "--id", 2, "--can-interface", "socketcan", "--can-channel", MISSING),
            cwd=ROOT)
        walls["errors"] = time.monotonic() - t
        save()
    if "bench" in steps:
        t = time.monotonic()
        summary["bench"] = bench(a.bench_frames)
        walls["bench"] = time.monotonic() - t
    summary["wall"] = time.monotonic() - t0
    save()
    return 0

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
