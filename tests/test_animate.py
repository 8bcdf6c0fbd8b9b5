"""`formation animate DIR`: a GIF of a short simulated run; bad input -> exit 2, one line."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from formation import animate
from formation.cli import UsageError, main

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper-static.toml"
SIZE = round(animate.FIG_INCHES * animate.DPI)


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """A paper-static copy of 5 s (own name: no scenarios/<name>.toml), simulated."""
    d = tmp_path_factory.mktemp("animate")
    text = PAPER.read_text()
    text = re.sub(r"(?m)^duration = .*$", "duration = 5.0", text, count=1)
    text = re.sub(r'(?m)^name = "paper-static"$', 'name = "paper-static-5s"', text, count=1)
    scn = d / "short.toml"
    scn.write_text(text)
    run = d / "run"
    assert main(["simulate", str(scn), "--out", str(run), "--quiet", "--no-figures"]) == 0
    return scn, run


def gif_frames(path: Path) -> tuple[int, tuple[int, int]]:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return im.n_frames, im.size


def test_animate_writes_gif(short, capsys):
    scn, run = short
    out = run / "formation.gif"
    assert main(["animate", str(run), "--scenario", str(scn)]) == 0
    n, size = gif_frames(out)
    assert size == (SIZE, SIZE)
    # 5 s at 4x and 10 fps: a frame every 0.4 s, plus the hold on the last one (Pillow
    # may merge identical frames into one longer one)
    expected = len(animate.frame_times(np.arange(0, 5.001, 0.01), 10, 4.0))
    assert n > 1
    assert expected <= n <= expected + animate.HOLD_S * 10
    err = capsys.readouterr().err
    assert "25 %" in err and "100 %" in err          # stderr is no tty here


def test_animate_options(short, tmp_path, capsys):
    scn, run = short
    out = tmp_path / "sub" / "a.gif"
    assert main(["animate", str(run), "--scenario", str(scn), "--out", str(out),
                 "--fps", "5", "--speedup", "2", "--quiet"]) == 0
    n, size = gif_frames(out)
    assert size == (SIZE, SIZE) and n >= 10         # a frame every 0.4 s of 5 s
    assert "%" not in capsys.readouterr().err


def test_scenario_found_from_run_files(short, tmp_path):
    scn, run = short
    d = tmp_path / "by-name"
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps({"scenario": "paper-static"}))
    assert animate.find_scenario(d).name == "paper-static"          # scenarios/<name>.toml
    (d / "processes.json").write_text(json.dumps({     # what `formation launch` writes
        "scenario": "paper-static-5s",
        "processes": [{"role": "plant", "cmd": ["python", "-m", "plant.process", str(scn)]}]}))
    (d / "metrics.json").write_text(json.dumps({"scenario": "paper-static-5s"}))
    assert animate.find_scenario(d).path == str(scn)
    with pytest.raises(UsageError, match="--scenario"):
        animate.find_scenario(run)                   # paper-static-5s is in no scenarios/


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("formation: error: ")
    return err[0]


@pytest.mark.parametrize("what", ["missing", "file", "empty", "garbage"])
def test_bad_dir_exits_2(tmp_path, capsys, what):
    d = tmp_path / "run"
    if what == "file":
        d.write_text("x")
    elif what != "missing":
        d.mkdir()
        if what == "garbage":
            (d / "trajectory.csv").write_bytes(b"\x00\xff not a csv\n1,2\n")
    assert main(["animate", str(d), "--scenario", str(PAPER)]) == 2
    assert str(d) in one_error_line(capsys)
    assert not (d.is_dir() and (d / "formation.gif").exists())


def test_no_scenario_exits_2(short, capsys):
    _, run = short
    assert main(["animate", str(run)]) == 2
    assert "--scenario" in one_error_line(capsys)


def test_wrong_scenario_exits_2(short, capsys):
    _, run = short
    assert main(["animate", str(run), "--scenario", str(ROOT / "scenarios" / "chain-5.toml")]) == 2
    assert "do not match" in one_error_line(capsys)


@pytest.mark.parametrize("opt", [["--fps", "0"], ["--speedup", "-1"], ["--out", "a.png"]])
def test_bad_options_exit_2(short, capsys, opt):
    scn, run = short
    assert main(["animate", str(run), "--scenario", str(scn), *opt]) == 2
    one_error_line(capsys)
