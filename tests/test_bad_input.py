"""Bad input is refused up front, in one line, exit 2: an --out that is a file or cannot be
written, a run whose records would not fit in memory, a clock speed no loop honours.
Each case used to end in a traceback (or, for --speed 1e9, in a misleading
'axes not armed' 32 s later)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper-static.toml"


def _cli(*args):
    exe = Path(sys.executable).with_name("formation")
    return subprocess.run([str(exe), *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


@pytest.fixture
def long_scenario(tmp_path):
    p = tmp_path / "long.toml"
    p.write_text(PAPER.read_text().replace("duration = 120.0", "duration = 1e7"))
    return p


@pytest.mark.parametrize("cmd", ["simulate", "launch"])
def test_bad_input_is_one_line_and_exit_2(cmd, tmp_path, long_scenario):
    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [([PAPER, "--out", afile], "exists and is not a directory"),
             ([PAPER, "--out", "/proc/formation-x"], "cannot write there"),
             ([long_scenario, "--out", tmp_path / "o"], "robot-ticks of records")]
    if cmd == "launch":
        cases.append(([PAPER, "--speed", "1e9", "--out", tmp_path / "o2"], "--speed"))
    for args, text in cases:
        r = _cli(cmd, *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and text in lines[0], (args, r.stderr)
        assert "Traceback" not in r.stderr
