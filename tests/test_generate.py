"""formation.generate: V formations and their TOML form (read back by the loader)."""
from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from formation.generate import to_toml, v_formation
from formation.scenario import load, parse

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("n", [1, 2, 3, 10, 25])
def test_v_formation_toml_round_trip(n, tmp_path):
    scn = v_formation(n, duration=12.5)
    f = tmp_path / "v.toml"
    f.write_text(to_toml(scn))
    back = load(f)
    assert dataclasses.replace(back, path=scn.path) == scn
    assert len(back.robots) == n and back.duration == 12.5


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.stem)
def test_scenario_files_round_trip(path):
    scn = load(path)
    back = parse(tomllib.loads(to_toml(scn)), str(path))
    assert back == scn


def test_to_toml_rejects_what_toml_cannot_hold():
    scn = v_formation(2)
    bad = dataclasses.replace(scn, control={**scn.control, "rate_hz": float("nan")})
    with pytest.raises(ValueError):
        to_toml(bad)
