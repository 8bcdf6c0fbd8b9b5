"""The link model inside `formation simulate`: latency, loss, prediction, outages."""
import dataclasses
from pathlib import Path

import numpy as np

from formation import sim
from formation.metrics import compute_metrics
from formation.report import grid_from_rows
from formation.scenario import load
from formation.sweep import run_sweep, table, with_link

ROOT = Path(__file__).resolve().parents[1]
STATIC = ROOT / "scenarios" / "paper-static.toml"


def worst_formation_error(scn):
    r = sim.run(scn)
    m = compute_metrics(scn, r.cols, r.wall_time)
    fe = max(x["formation_error_rms"] for x in m["robots"].values() if x["role"] == "follower")
    return fe, m, r


def test_issue_link_case_latency_jitter_drop():
    fe, m, _ = worst_formation_error(with_link(load(STATIC), True, latency=0.1, jitter=0.02,
                                               drop=0.2, burst=3.0))
    assert m["collisions"] == 0 and m["robots"]["1"]["reached_goal"]
    assert fe <= 0.2


def test_prediction_at_least_halves_the_excess_error_at_200ms():
    base, *_ = worst_formation_error(load(STATIC))
    on, *_ = worst_formation_error(with_link(load(STATIC), True, latency=0.2))
    off, *_ = worst_formation_error(with_link(load(STATIC), False, latency=0.2))
    assert off > base
    assert (on - base) <= 0.5 * (off - base)


def test_outage_stops_followers_and_they_rejoin():
    scn = load(STATIC)
    scn = dataclasses.replace(scn, extra={**scn.extra, "outages": (
        {"robot": 0, "start": 20.0, "duration": 4.0},)})
    fe, m, r = worst_formation_error(scn)
    assert m["collisions"] == 0 and m["robots"]["1"]["reached_goal"]
    g = grid_from_rows(r.cols)
    t = g.t
    for rid in (2, 3):
        v = g["v"][:, g.col(rid)]
        # staleness limit 0.5 s, then a controlled stop within the deceleration time
        stopped = (t > 20.0 + 0.5 + 1.5) & (t < 24.0)
        assert np.abs(v[stopped]).max() < 0.05
        assert v[(t > 24.5) & (t < 30)].max() > 0.3        # moving again: rejoined
    assert fe < 0.6


def test_sweep_table_small():
    rows = run_sweep(STATIC, [0.0, 0.2], [0.0, 0.4], workers=2, progress=False)
    assert len(rows) == 8
    text = table(rows, [0.0, 0.2], [0.0, 0.4])
    assert "prediction on" in text and "prediction off" in text
    on = {(r["latency"], r["drop"]): r["formation_error_rms"] for r in rows if r["prediction"]}
    off = {(r["latency"], r["drop"]): r["formation_error_rms"] for r in rows
           if not r["prediction"]}
    assert off[(0.2, 0.4)] > on[(0.2, 0.4)]
