"""Firmware parity: the C codec that firmware generates from formation.dbc (``cantools
generate_c_source``) packs byte-identical frames to the Python codec, and unpacks/decodes
Python's frames to the same values.  CRC and counter are compared as plain signals.

Note for firmware authors: the generated ``<msg>_<signal>_encode(double)`` helpers convert with
a C cast, i.e. they *truncate* toward zero, while cantools (Python) *rounds* to the nearest
raw value.  Firmware must round (``lround((v - offset) / scale)``) before filling the struct;
this test therefore feeds both sides the same raw struct values and checks the scaled
``_decode`` helpers against Python's decoded physical values.
"""

import math
import random
import shutil
import struct
import subprocess
import sys

import pytest

from protocol import can_codec as c

CC = shutil.which("gcc") or shutil.which("cc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (gcc/cc/clang) on this machine")
N = 40


def _vectors():
    rnd = random.Random(20240611)
    f32 = lambda lo, hi: struct.unpack("<f", struct.pack("<f", rnd.uniform(lo, hi)))[0]  # noqa: E731
    node = lambda: rnd.randint(0, c.MAX_AXIS_NODE)                                         # noqa: E731
    robot = lambda: rnd.randint(1, c.MAX_ROBOT_ID)                                          # noqa: E731
    out = []
    for i in range(N):
        out += [
            c.set_input_torque(node(), f32(-5, 5)),
            c.set_axis_state(node(), rnd.choice([1, 8, rnd.randint(0, 2**32 - 1)])),
            c.set_controller_mode(node(), rnd.randint(0, 2**32 - 1), rnd.randint(0, 8)),
            c.clear_errors(node(), rnd.randint(0, 1)),
            c.estop(node()),
            c.heartbeat(node(), rnd.randint(0, 2**32 - 1), rnd.randint(0, 255), rnd.randint(0, 255),
                        rnd.random() < 0.5),
            c.encoder_estimates(node(), f32(-1e4, 1e4), f32(-50, 50)),
            c.pose(robot(), rnd.uniform(-262.1, 262.1), rnd.uniform(-262.1, 262.1),
                   rnd.uniform(-4, 4), rnd.randint(0, 14)),
            c.robot_status(robot(), rnd.randint(0, 5), rnd.randint(0, 14), done=rnd.random() < .5,
                           leader_timeout=rnd.random() < .5, pose_timeout=rnd.random() < .5,
                           axis_fault=rnd.random() < .5, torque_saturated=rnd.random() < .5,
                           loop_time=rnd.uniform(0, 0.65), overruns=rnd.randint(0, 65535)),
        ]
    return out


def _c_literal(sig, raw):
    if sig.is_float:
        bits = struct.unpack("<I", struct.pack("<f", raw))[0]
        return f"f32(0x{bits:08x}u)"
    return f"{int(raw)}{'ll' if sig.is_signed else 'ull'}"


def _harness(frames):
    lines = ['#include <stdio.h>', '#include <string.h>', '#include <stdint.h>', '#include "formation.h"',
             'static float f32(uint32_t b) { float f; memcpy(&f, &b, 4); return f; }',
             'static uint32_t bits(float f) { uint32_t b; memcpy(&b, &f, 4); return b; }',
             'static void hex(int i, const uint8_t *d, int n) { printf("P %d ", i);'
             ' for (int k = 0; k < n; k++) printf("%02x", d[k]); printf("\\n"); }',
             'int main(void) {', '  uint8_t buf[8]; int n;']
    for i, msg in enumerate(frames):
        name, _, _ = c.decode(msg)
        dbm = c.DB.get_message_by_name(name)
        sn = f"formation_{name.lower()}"
        raw = dbm.decode(bytes(msg.data), scaling=False, decode_choices=False) if dbm.signals else {}
        lines.append(f"  {{ struct {sn}_t m; memset(&m, 0, sizeof m); memset(buf, 0xAA, sizeof buf);")
        for sig in dbm.signals:
            lines.append(f"    m.{sig.name.lower()} = {_c_literal(sig, raw[sig.name])};")
        lines.append(f"    n = {sn}_pack(buf, &m, sizeof buf); if (n < 0) return 10; hex({i}, buf, n); }}")
        data = ", ".join(f"0x{b:02x}" for b in msg.data) or "0"
        lines.append(f"  {{ struct {sn}_t u; const uint8_t d[] = {{{data}}};")
        lines.append(f"    if ({sn}_unpack(&u, d, {len(msg.data)}) != 0) return 11;")
        for sig in dbm.signals:
            fn = f"{sn}_{sig.name.lower()}"
            if sig.is_float:
                lines.append(f'    printf("U {i} {sig.name} %lu %.17g\\n", (unsigned long) bits(u.{sig.name.lower()}),'
                             f' {fn}_decode(u.{sig.name.lower()}));')
            else:
                lines.append(f'    printf("U {i} {sig.name} %lld %.17g\\n", (long long) u.{sig.name.lower()},'
                             f' {fn}_decode(u.{sig.name.lower()}));')
        lines.append("  }")
    lines += ["  return 0;", "}"]
    return "\n".join(lines) + "\n"


def test_c_codec_generated_from_dbc_matches_python(tmp_path):
    gen = subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", str(c.DBC_PATH),
                          "-o", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert gen.returncode == 0, gen.stderr
    assert (tmp_path / "formation.c").exists() and (tmp_path / "formation.h").exists()
    frames = _vectors()
    (tmp_path / "main.c").write_text(_harness(frames))
    exe = tmp_path / "parity"
    build = subprocess.run([CC, "-std=c99", "-O1", "-Wall", "-Werror", "-I", str(tmp_path),
                            str(tmp_path / "main.c"), str(tmp_path / "formation.c"), "-o", str(exe)],
                           capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, f"harness failed with {run.returncode}"

    packed, unpacked = {}, {}
    for line in run.stdout.splitlines():
        parts = line.split()
        if parts[0] == "P":
            packed[int(parts[1])] = parts[2] if len(parts) > 2 else ""
        else:
            unpacked[(int(parts[1]), parts[2])] = (int(parts[3]), float(parts[4]))
    assert len(packed) == len(frames)
    assert len(unpacked) == sum(len(c.DB.get_message_by_name(c.decode(m)[0]).signals) for m in frames)
    for i, msg in enumerate(frames):
        name, _, phys = c.decode(msg)
        assert packed[i] == bytes(msg.data).hex(), f"frame {i} {name}: C {packed[i]} != Python {msg.data.hex()}"
        dbm = c.DB.get_message_by_name(name)
        raw = dbm.decode(bytes(msg.data), scaling=False, decode_choices=False) if dbm.signals else {}
        for sig in dbm.signals:
            c_raw, c_phys = unpacked[(i, sig.name)]
            if sig.is_float:
                assert c_raw == struct.unpack("<I", struct.pack("<f", raw[sig.name]))[0]
            else:
                assert c_raw == raw[sig.name], f"{name}.{sig.name}"
            if sig.name.lower() in phys:
                assert math.isclose(c_phys, phys[sig.name.lower()], rel_tol=1e-12, abs_tol=1e-12), \
                    f"{name}.{sig.name}: C {c_phys} != Python {phys[sig.name.lower()]}"
