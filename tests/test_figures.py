"""write_figures writes every figure as a non-empty valid PNG, quickly, on small synthetic runs."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from formation.figures import FIGURE_NAMES, _envelope, _stride, write_figures
from formation.metrics import compute_metrics, slot_positions
from formation.report import FLOAT_COLUMNS, rows_from_grid
from formation.scenario import parse

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EXPECTED = ("fig4a_orientation.png", "fig4b_paths.png", "fig4c_tracking.png",
            "fig4d_velocity.png", "fig4e_errors.png", "fig4f_sliding.png",
            "fig4g_torques.png", "formation_error.png")


def scenario(moving: bool, followers: int = 2):
    robots = [{"id": 1, "role": "leader", "start": [0.0, 0.0, 0.0], "goal": [20.0, 10.0]}]
    for k in range(followers):
        side = 1 if k % 2 else -1
        robots.append({"id": 2 + k, "role": "follower", "leader": 1 if k < 2 else k,
                       "start": [-1.5 - k, side * 1.5, 0.0], "separation": 2.0,
                       "bearing": side * 3 * math.pi / 4})
    obstacles = [{"center": [10.0, 2.0], "radius": 1.0}]
    if moving:
        obstacles.append({"center": [2.0, 6.0], "radius": 0.5, "velocity": [0.4, 0.0]})
    return parse({"scenario": {"name": "fig-test", "duration": 30.0},
                  "robots": robots, "obstacles": obstacles})


def synthetic_run(scn, T=3000, dt=0.01):
    """Leader on a smooth arc, followers near their slots, decaying errors and torques."""
    t = np.arange(T) * dt
    s = t / t[-1]
    lx, ly = 20 * s, 10 * s + 2 * np.sin(np.pi * s)
    th = np.arctan2(np.gradient(ly), np.gradient(lx))
    decay = np.exp(-t / 2)
    ids = [r.id for r in scn.robots]
    f = {c: np.zeros((T, len(ids))) for c in FLOAT_COLUMNS}
    for k, r in enumerate(scn.robots):
        if r.role == "leader":
            rx, ry = lx, ly
        else:
            rx, ry = slot_positions(lx, ly, th, r.separation, r.bearing)
        f["x_ref"][:, k], f["y_ref"][:, k], f["theta_ref"][:, k] = rx, ry, th
        f["x"][:, k], f["y"][:, k] = rx - 0.2 * decay, ry + 0.1 * decay
        f["theta"][:, k] = th + 0.05 * decay
        f["v"][:, k] = np.hypot(np.gradient(rx, t), np.gradient(ry, t))
        f["w"][:, k] = np.gradient(th, t)
        f["tau_right"][:, k] = 0.5 * decay + 0.02 * np.sign(np.sin(40 * t))
        f["tau_left"][:, k] = 0.4 * decay
        f["s1"][:, k], f["s2"][:, k] = 0.3 * decay, -0.2 * decay
    return rows_from_grid(t, ids, f)


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 200 and height > 200, (path.name, width, height)
    assert len(data) > 5000, f"{path.name} is suspiciously small ({len(data)} bytes)"


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving-obstacle"])
def test_write_figures_writes_all_pngs(tmp_path, moving):
    scn = scenario(moving)
    cols = synthetic_run(scn)
    metrics = compute_metrics(scn, cols, 0.1)
    paths = write_figures(scn, cols, tmp_path / "figs", metrics)
    assert tuple(p.name for p in paths) == EXPECTED == FIGURE_NAMES
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == sorted(EXPECTED)
    for p in paths:
        assert_png(p)


def test_write_figures_without_metrics_and_without_followers(tmp_path):
    scn = scenario(False, followers=0)
    paths = write_figures(scn, synthetic_run(scn, T=200), tmp_path)
    assert len(paths) == len(EXPECTED)
    for p in paths:
        assert_png(p)


def test_write_figures_rejects_empty_trajectory(tmp_path):
    scn = scenario(False)
    empty = {c: np.zeros(0) for c in ("t", "robot", *FLOAT_COLUMNS)}
    with pytest.raises(ValueError, match="no rows"):
        write_figures(scn, empty, tmp_path)


def test_figures_for_3_robots_120_s(tmp_path):
    scn = scenario(True)
    cols = synthetic_run(scn, T=12000)           # 100 Hz x 120 s
    metrics = compute_metrics(scn, cols, 0.1)
    paths = write_figures(scn, cols, tmp_path, metrics)
    assert paths and all(p.stat().st_size > 1000 for p in paths)


def test_decimation_keeps_at_most_4000_points_and_the_extremes():
    t = np.arange(100_000) * 1e-3
    y = np.sin(t)
    y[54_321] = 7.0                              # a single spike must survive
    tt, yy = _envelope(t, y)
    assert len(tt) <= 4100 and len(tt) == len(yy)
    assert yy.max() == 7.0 and yy.min() == pytest.approx(y.min())
    assert np.all(np.diff(tt) > 0)
    idx = _stride(100_000)
    assert len(idx) <= 4100 and idx[0] == 0 and idx[-1] == 99_999
    assert len(_envelope(t[:100], y[:100])[0]) == 100
