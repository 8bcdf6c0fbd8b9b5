#!/usr/bin/env python3
"""Run a command inside a throw-away Linux VM whose kernel has SocketCAN (vcan).

    python3 tests/vm/vm.py [--out DIR] [--timeout S] [--mem MB] [--smp N] -- COMMAND...

Why: the hosts this project is developed and tested on have kernels without CAN support,
so ``--can-interface socketcan`` can only be exercised in a VM.  Everything comes from
Debian packages (``.ci/run`` installs them)::

    apt-get install qemu-system-x86 linux-image-amd64 busybox-static can-utils iproute2

What it does, with the standard library only:

1. builds an initramfs (newc cpio, written here: no ``cpio`` needed) holding the static
   busybox, an ``/init`` and the kernel modules virtio*, netfs, fscache, 9p* (to mount
   the host filesystem), can, can-raw, can-dev and vcan, decompressed when the
   distribution ships them as ``.ko.xz`` / ``.ko.zst`` (busybox insmod reads plain ELF);
2. boots ``/boot/vmlinuz-<v>`` under qemu TCG (``-accel tcg -cpu max -nographic
   -no-reboot -nic none``: the guest has no network device at all, only its loopback);
3. in the guest: loads the modules, mounts the host's ``/`` read-only over 9p, then
   proc, sys, dev, a tmpfs on ``/dev/shm`` (Zenoh's shared memory), ``/tmp`` and
   ``/run``, and the writable output directory (a second 9p share) at ``/tmp/vm-out``
   (``$VM_OUT``), chroots into the host's filesystem, ``cd``s to the current directory
   and runs ``sh -c COMMAND`` as root with ``PATH`` led by ``$VIRTUAL_ENV/bin`` when set;
4. passes the command's output through (the guest's serial console: stdout of this
   script) and exits with the command's exit status.  125: the VM itself failed (no
   status came back, or the timeout: qemu is then killed by its pid); 77: this machine
   cannot run the VM (one line saying why; tests skip on it).

Teardown is unconditional: qemu is killed by pid if it is still running, the initramfs
and (without ``--out``) the output directory are removed.

Measured on the 2-core development host (itself a VM, so nested, TCG only: the issue
notes ``-enable-kvm`` hung): boot to the command in about 5 s.
"""
from __future__ import annotations

import argparse
import io
import lzma
import os
import re
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# load order matters: each module needs the ones before it
MODULES = ["virtio_ring", "virtio", "virtio_pci_modern_dev", "virtio_pci_legacy_dev", "virtio_pci",
           "netfs", "fscache", "9pnet", "9pnet_virtio", "9p",
           "can", "can-raw", "can-dev", "vcan"]
GUEST_OUT = "/tmp/vm-out"
STATUS_MARK = "VM-EXIT-STATUS"
EXIT_VM_FAILED = 125
EXIT_UNAVAILABLE = 77
POWEROFF_WAIT = 10.0      # s the guest has, after its status line, to power off by itself
QEMU = "qemu-system-x86_64"
BUSYBOX_CANDIDATES = ("/bin/busybox", "/usr/bin/busybox")


class Unavailable(Exception):
    """This machine cannot run the VM (the message says why, in one line)."""


def _kernels() -> list[tuple[str, Path, Path]]:
    """(version, vmlinuz, modules dir) of the installed kernels, newest first."""
    out = []
    for vmlinuz in sorted(Path("/boot").glob("vmlinuz-*"), reverse=True):
        ver = vmlinuz.name[len("vmlinuz-"):]
        mods = Path("/lib/modules") / ver
        if mods.is_dir() and os.access(vmlinuz, os.R_OK):
            out.append((ver, vmlinuz, mods))
    return out


def _module_files(mods: Path) -> dict[str, Path]:
    """{module name: file} under ``mods`` (one walk; .ko, .ko.xz, .ko.zst, .ko.gz)."""
    found: dict[str, Path] = {}
    for d, _, files in os.walk(mods / "kernel"):
        for f in files:
            name, sep, _ = f.partition(".ko")
            if sep and name in MODULES:
                found.setdefault(name, Path(d) / f)
    return found


def _busybox() -> str | None:
    for p in BUSYBOX_CANDIDATES:
        if os.path.isfile(p) and os.access(p, os.X_OK):
            # busybox-static's /bin/busybox; a dynamic one would need its libraries in the image
            with open(p, "rb") as f:
                head = f.read(1 << 16)
            if b"ld-linux" not in head:
                return p
    return None


def find_setup(kernel: str | None = None) -> tuple[str, Path, dict[str, Path], str, str]:
    """(kernel version, vmlinuz, {module: file}, busybox, qemu), or Unavailable."""
    qemu = shutil.which(QEMU)
    if qemu is None:
        raise Unavailable(f"no {QEMU} (apt-get install qemu-system-x86)")
    for tool, pkg in (("candump", "can-utils"), ("ip", "iproute2")):   # run from the host's /
        if shutil.which(tool, path=os.environ.get("PATH", "") + ":/usr/sbin:/sbin") is None:
            raise Unavailable(f"no {tool} (apt-get install {pkg})")
    bb = _busybox()
    if bb is None:
        raise Unavailable("no static busybox (apt-get install busybox-static)")
    kernels = _kernels()
    if kernel:
        kernels = [k for k in kernels if k[0] == kernel]
    if not kernels:
        raise Unavailable("no readable /boot/vmlinuz-<v> with /lib/modules/<v> "
                          "(apt-get install linux-image-amd64)")
    why = []
    for ver, vmlinuz, mods in kernels:
        found = _module_files(mods)
        missing = [m for m in MODULES if m not in found]
        if not missing:
            return ver, vmlinuz, {m: found[m] for m in MODULES}, bb, qemu
        why.append(f"{ver} lacks {', '.join(missing)}")
    raise Unavailable("no kernel with the modules the VM needs: " + "; ".join(why))


def _decompress(path: Path) -> bytes:
    data = path.read_bytes()
    if path.suffix == ".xz":
        return lzma.decompress(data)
    if path.suffix == ".gz":
        import gzip
        return gzip.decompress(data)
    if path.suffix == ".zst":
        try:
            import zstandard   # type: ignore[import-not-found]
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        except ImportError:
            zstd = shutil.which("zstd")
            if zstd is None:
                raise Unavailable(f"{path.name} is zstd-compressed and there is no zstd "
                                  "(apt-get install zstd)") from None
            return subprocess.run([zstd, "-dc", str(path)], check=True, capture_output=True).stdout
    return data


class Cpio:
    """A newc ("070701") cpio archive, the format the kernel unpacks as initramfs."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"") -> None:
        nameb = name.encode() + b"\0"
        hdr = "070701" + "".join(f"{v:08X}" for v in (
            self.ino, mode, 0, 0, 1, 0, len(data), 0, 0, 0, 0, len(nameb), 0))
        self.ino += 1
        self.buf.write(hdr.encode() + nameb)
        self.buf.write(b"\0" * (-(110 + len(nameb)) % 4))
        self.buf.write(data)
        self.buf.write(b"\0" * (-len(data) % 4))

    def dir(self, name: str) -> None:
        self._entry(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        self._entry(name, stat.S_IFREG | mode, data)

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        return self.buf.getvalue()


INIT = r"""#!/bin/busybox sh
/bin/busybox mkdir -p /proc /sys /dev /sbin /usr/bin /usr/sbin /host
/bin/busybox --install -s
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
fail() { echo "vm-init: $*"; echo "@MARK@ 125"; poweroff -f; }
for m in @MODULES@; do insmod /lib/modules/$m.ko || fail "insmod $m failed"; done
ip link set lo up
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144,cache=loose host /host \
    || fail "mounting the host filesystem over 9p failed"
mount -t proc proc /host/proc
mount -t sysfs sys /host/sys
mount -t devtmpfs dev /host/dev
mkdir -p /host/dev/shm /host/dev/pts
mount -t tmpfs -o mode=1777 shm /host/dev/shm
mount -t devpts devpts /host/dev/pts
mount -t tmpfs -o mode=1777 tmp /host/tmp
mount -t tmpfs -o mode=755 run /host/run 2>/dev/null
mkdir -p /host@OUT@
mount -t 9p -o trans=virtio,version=9p2000.L,rw,msize=262144 out /host@OUT@ \
    || fail "mounting the output directory over 9p failed"
echo "vm-init: up $(cut -d' ' -f1 /proc/uptime) s after boot, kernel $(uname -r)"
chroot /host /usr/bin/env -i @ENV@ /bin/sh -c 'cd "$1" && shift && exec /bin/sh -c "$@"' \
    sh @CWD@ @CMD@ </dev/null 2>&1
rc=$?
sync
echo "@MARK@ $rc"
umount /host@OUT@ 2>/dev/null
poweroff -f
"""


def build_initramfs(dest: Path, modules: dict[str, Path], busybox: str, command: str,
                    cwd: str, env: dict[str, str]) -> None:
    c = Cpio()
    for d in ("bin", "lib", "lib/modules", "tmp"):
        c.dir(d)
    c.file("bin/busybox", Path(busybox).read_bytes(), 0o755)
    for name, path in modules.items():
        c.file(f"lib/modules/{name}.ko", _decompress(path))
    init = (INIT.replace("@MODULES@", " ".join(MODULES)).replace("@MARK@", STATUS_MARK)
            .replace("@OUT@", GUEST_OUT).replace("@CWD@", shlex.quote(cwd))
            .replace("@CMD@", shlex.quote(command))
            .replace("@ENV@", " ".join(shlex.quote(f"{k}={v}") for k, v in env.items())))
    c.file("init", init.encode(), 0o755)
    dest.write_bytes(c.finish())


def guest_env(out: str = GUEST_OUT) -> dict[str, str]:
    path = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
    venv = os.environ.get("VIRTUAL_ENV")
    if venv:
        path = f"{venv}/bin:{path}"
    env = {"PATH": path, "HOME": "/tmp", "LANG": "C.UTF-8", "TERM": "dumb",
           "PYTHONDONTWRITEBYTECODE": "1", "PYTHONUNBUFFERED": "1",
           "MPLCONFIGDIR": "/tmp/matplotlib", "MPLBACKEND": "Agg", "VM_OUT": out}
    if venv:
        env["VIRTUAL_ENV"] = venv
    for k, v in os.environ.items():     # the caller's own settings for the guest
        if k.startswith(("FORMATION_", "VM_ENV_")):
            env[k.removeprefix("VM_ENV_")] = v
    return env


def qemu_command(qemu: str, vmlinuz: Path, initrd: Path, out: Path, mem: int, smp: int) -> list[str]:
    accel = "tcg,thread=multi" if smp > 1 else "tcg"     # one host thread per guest CPU
    return [qemu, "-accel", accel, "-cpu", "max", "-m", str(mem), "-smp", str(smp),
            "-nographic", "-monitor", "none", "-no-reboot",
            "-kernel", str(vmlinuz), "-initrd", str(initrd),
            "-append", "console=ttyS0 panic=-1 quiet loglevel=3",
            "-nic", "none",
            "-virtfs", "local,path=/,mount_tag=host,security_model=none,readonly=on,multidevs=remap",
            "-virtfs", f"local,path={out},mount_tag=out,security_model=none,multidevs=remap"]


def run(command: str, out: Path | None = None, timeout: float = 900.0, mem: int = 1024,
        smp: int = 1, kernel: str | None = None, echo=sys.stdout,
        cwd: str | Path | None = None) -> tuple[int, str]:
    """Run ``sh -c command`` in the VM, in ``cwd`` (default: the current directory; the
    host's filesystem is the guest's); (exit status, console text).  The guest sees the
    output directory ``out`` (created; a temporary one removed afterwards when None) at
    $VM_OUT = /tmp/vm-out.  Raises Unavailable when this machine cannot run the VM."""
    ver, vmlinuz, modules, busybox, qemu = find_setup(kernel)
    work = Path(tempfile.mkdtemp(prefix="formation-vm-"))
    keep_out = out is not None
    out = Path(out).resolve() if keep_out else work / "out"
    out.mkdir(parents=True, exist_ok=True)
    proc = None
    lines: list[str] = []
    try:
        initrd = work / "initramfs.cpio"
        build_initramfs(initrd, modules, busybox, command, str(Path(cwd or os.getcwd()).resolve()),
                        guest_env())
        proc = subprocess.Popen(qemu_command(qemu, vmlinuz, initrd, out, mem, smp),
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        status = None
        import selectors
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        pending = b""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                lines.append(f"vm: timeout after {timeout:g} s: qemu (pid {proc.pid}) killed")
                if echo:
                    print(lines[-1], file=echo, flush=True)
                break
            if not sel.select(timeout=min(left, 1.0)):
                continue
            chunk = os.read(proc.stdout.fileno(), 65536)
            if not chunk:
                break
            pending += chunk
            *done, pending = pending.split(b"\n")
            for raw in done:
                line = _clean(raw)
                m = re.fullmatch(rf"{STATUS_MARK} (\d+)", line.strip())
                if m:
                    status = int(m.group(1))
                    continue
                lines.append(line)
                if echo:
                    print(line, file=echo, flush=True)
        if pending:
            lines.append(_clean(pending))
        sel.close()
        return (EXIT_VM_FAILED if status is None else status), "\n".join(lines)
    finally:
        try:
            if proc is not None and proc.poll() is None:
                try:
                    proc.wait(timeout=0 if sys.exc_info()[0] else POWEROFF_WAIT)  # poweroff -f is on its way
                except subprocess.TimeoutExpired:
                    pass
        finally:
            # also when a signal (a SIGTERM handler's exception) ends the wait above: a qemu
            # left behind keeps two emulated CPUs spinning on the host's cores, and its
            # initramfs stays in /tmp
            if proc is not None:
                if proc.poll() is None:
                    os.kill(proc.pid, signal.SIGKILL)
                    proc.wait()
                proc.stdout.close()
            if not keep_out:
                shutil.rmtree(out, ignore_errors=True)
            shutil.rmtree(work, ignore_errors=True)


_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]|\x1bc")


def _clean(raw: bytes) -> str:
    return _ANSI.sub("", raw.decode("utf-8", "replace")).rstrip("\r")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="tests/vm/vm.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="host directory the guest writes at $VM_OUT "
                    "(default: a temporary one, removed)")
    ap.add_argument("--timeout", type=float, default=900.0, help="wall seconds (default 900)")
    ap.add_argument("--mem", type=int, default=1024, help="guest memory, MB (default 1024)")
    ap.add_argument("--smp", type=int, default=1, help="guest CPUs (default 1)")
    ap.add_argument("--kernel", default=None, help="kernel version (default: the newest in /boot)")
    ap.add_argument("--check", action="store_true", help="only say whether the VM can run here")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND...")
    a = ap.parse_args(argv)

    def on_term(signum, _frame):       # SIGTERM/SIGHUP: the same teardown as Ctrl-C
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGHUP, on_term)
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    try:
        if a.check:
            ver, *_ = find_setup(a.kernel)
            print(f"vm: ok, kernel {ver}")
            return 0
        if not cmd:
            ap.error("no command (usage: vm.py [options] -- COMMAND...)")
        if not (a.timeout > 0 and a.mem >= 128 and a.smp >= 1):
            ap.error("--timeout > 0, --mem >= 128, --smp >= 1")
        rc, _ = run(shlex.join(cmd) if len(cmd) > 1 else cmd[0], Path(a.out) if a.out else None,
                    a.timeout, a.mem, a.smp, a.kernel)
        return rc
    except Unavailable as e:
        print(f"vm: unavailable: {e}", file=sys.stderr)
        return EXIT_UNAVAILABLE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
