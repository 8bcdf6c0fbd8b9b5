"""The merge of a launch's records into the simulator's trajectory columns, by control
tick, on the plant's truth (formation.run_records reads the records)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..core.angles import wrap
from ..core.end_rule import settled_tick

LEAD_FILL_TICKS = 5      # a record starting this few ticks late: start pose, as a skipped tick
TRUTH_FILE = "truth-launcher.npz"        # (formation.run_records reads it)
TRUTH_GAP = 0.25         # s: launcher truth samples (10 Hz) further apart are not interpolated
REF_FIELDS = ("x_ref", "y_ref", "theta_ref", "tau_right", "tau_left", "s1", "s2")


def _ffill(a: np.ndarray, fill: float = 0.0) -> np.ndarray:
    """Forward-fill NaN along axis 0 (leading NaN -> fill)."""
    a = np.array(a, dtype=float)
    ok = ~np.isnan(a)
    idx = np.where(ok, np.arange(len(a)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = a[idx]
    out[~ok & (np.cumsum(ok) == 0)] = fill
    return out


def _interp(a: np.ndarray, fill: float = 0.0, angle: bool = False) -> np.ndarray:
    """Fill NaN gaps (ticks a robot skipped after an overrun) by linear interpolation
    between the neighbouring recorded ticks (angles unwrapped); leading NaN -> fill,
    trailing NaN -> last value."""
    a = np.array(a, dtype=float)
    ok = ~np.isnan(a)
    if not ok.any():
        return np.full_like(a, fill)
    k = np.arange(len(a))
    v = np.unwrap(a[ok]) if angle else a[ok]
    out = np.interp(k, k[ok], v)
    out[k < k[ok][0]] = fill
    if angle:
        out = wrap(out)
    return out


def save_truth(scn, out: Path, samples) -> Path | None:
    """The plant's truth samples the launcher received (10 Hz) -> ``truth-launcher.npz``
    (t (M,), ids (N,), state (M, N, 5)): what merge falls back on where plant.npz has no
    ticks (a killed plant writes none; a restarted one's record starts at its resume)."""
    ids = [r.id for r in scn.robots]
    rows = {}
    for t, rids, states in samples:
        col = {rid: i for i, rid in enumerate(rids)}
        if set(col) != set(ids):
            continue
        rows[round(float(t), 6)] = np.asarray([states[col[rid]] for rid in ids], dtype=float)
    if not rows:
        return None
    tt = np.array(sorted(rows))
    from formation.runtime import atomic_save_npz
    p = out / TRUTH_FILE
    atomic_save_npz(p, t=tt, ids=np.asarray(ids), state=np.stack([rows[t] for t in tt]))
    return p


def _truth_at(tk: np.ndarray, tt: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(len(tk), N, 5) states at times tk linearly interpolated between truth samples
    (theta on the short way), NaN where the neighbouring samples are > TRUTH_GAP apart."""
    out = np.full((len(tk), S.shape[1], S.shape[2]), np.nan)
    if not len(tt):
        return out
    hi = np.searchsorted(tt, tk)
    exact = (hi < len(tt)) & (tt[np.minimum(hi, len(tt) - 1)] == tk)
    out[exact] = S[hi[exact]]
    mid = ~exact & (hi > 0) & (hi < len(tt))
    lo, h = hi[mid] - 1, hi[mid]
    ok = tt[h] - tt[lo] <= TRUTH_GAP
    lo, h, k = lo[ok], h[ok], np.nonzero(mid)[0][ok]
    f = ((tk[k] - tt[lo]) / (tt[h] - tt[lo]))[:, None, None]
    d = S[h] - S[lo]
    d[:, :, 2] = wrap(d[:, :, 2])
    v = S[lo] + f * d
    v[:, :, 2] = wrap(v[:, :, 2])
    out[k] = v
    return out


def _truth_ticks(truth, rate: float) -> int:
    """Ticks up to the last launcher truth sample."""
    return int(math.floor(float(truth["t"][-1]) * rate + 1e-9)) + 1


def _plant_backbone(plant, truth, n: int, rate: float, info: dict | None):
    """(state (K, N, 5), plant torques (K, N, 2) or None): the plant's record, made as
    long as the launcher's truth reaches (a killed plant's stream ends first) and its
    missing ticks filled from that truth; None without either."""
    has_truth = truth is not None and len(truth["t"])
    if plant is not None:
        state, ptau = plant["state"], plant["tau"]          # (K, N, 5); (K, N, 2): right, left
        if has_truth:
            k_end = _truth_ticks(truth, rate)
            if k_end > len(state):
                state = np.concatenate([state, np.full((k_end - len(state), n, 5), np.nan)])
                if ptau is not None:
                    ptau = np.concatenate([ptau, np.full((k_end - len(ptau), n, 2), np.nan)])
    elif has_truth:
        state, ptau = np.full((_truth_ticks(truth, rate), n, 5), np.nan), None
    else:
        return None
    if truth is not None:
        miss = np.nonzero(np.isnan(state).any(axis=(1, 2)))[0]
        if len(miss):
            got = _truth_at(miss / rate, np.asarray(truth["t"], float), np.asarray(truth["state"], float))
            ok = ~np.isnan(got).any(axis=(1, 2))
            state[miss[ok]] = got[ok]
            if info is not None:
                info["truth_filled_ticks"] = int(ok.sum())
    return state, ptau


def _robot_records(rr, out: Path, ids, dr, K: int, gone: set):
    """Each robot's record (None: none, or no valid tick; its id joins ``gone``) and the
    first and last valid tick of each record."""
    recs, span = {}, {}
    for rid in ids:
        r = rr.robot_record(out, rid, dr, length=K)
        valid = np.nonzero(~np.isnan(r["t"]))[0] if r is not None else []
        if r is None or not len(valid):
            recs[rid] = None
            gone.add(rid)
            continue
        recs[rid] = r
        span[rid] = (int(valid[0]), int(valid[-1]))
    return recs, span


def _settled_end(recs, ids, last: int, rate: float) -> int:
    """The last tick: where the simulator's end rule (formation.core.end_rule) ends the
    run within ticks 0..last, else last."""
    done = np.ones(last + 1, dtype=bool)
    for rid in ids:
        if recs[rid] is None:
            done[:] = False
            break
        done &= np.nan_to_num(recs[rid]["done"][:last + 1]) > 0.5
    k = settled_tick(done, rate)
    return last if k is None else k


def _robot_column(scn, i: int, name: str, r, span, T: int, ptau) -> np.ndarray:
    """One robot's column ``name`` over T ticks.  A tick the robot skipped (overrun) has no
    record: the reference and the surfaces are interpolated between its neighbours, the
    torque is held (as the axis holds it); outside its record's span: NaN, the torque
    the plant applied."""
    if name.startswith("tau"):
        j = 0 if name == "tau_right" else 1
        outside = (ptau[:T, i, j].astype(float) if ptau is not None and len(ptau) >= T
                   else np.full(T, np.nan))
    else:
        outside = np.full(T, np.nan)
    if r is None:
        return outside
    a = np.full(T, np.nan)
    n = min(T, len(r[name]))
    a[:n] = r[name][:n]
    k0, k1 = span
    start = scn.robots[i].start
    fill = {"x_ref": start[0], "y_ref": start[1], "theta_ref": start[2]}.get(name, 0.0)
    lo = 0 if k0 <= LEAD_FILL_TICKS else k0
    hi = min(T, k1 + 1)
    col = outside.copy()
    if hi > lo:
        seg = a[lo:hi]
        if name.startswith("tau"):
            col[lo:hi] = _ffill(seg, fill)
        else:
            col[lo:hi] = _interp(seg, fill, angle=name == "theta_ref")
    return col


def merge(scn, out: Path, gone=(), info: dict | None = None, recs=None) -> dict | None:
    """The plant's and the robots' records (formation.run_records: the streamed MCAP
    segments, or the .npz copies) -> trajectory cols (same schema as simulate), by tick.

    The plant's truth is the backbone.  A robot whose record is missing or that is in
    ``gone`` (its process was not running at the end) does not cut the run short: after
    its record ends (a SIGKILLed robot's stream ends within a flush period of the kill;
    without a record: throughout) its reference and surface columns are NaN and its
    torques are the ones the plant applied (``tau``).  A restarted robot's record is its
    segments in order (the restart's starts where it joined).  Only the records of
    robots that ran to the end bound the last tick.  Ticks the plant's record
    lacks (the plant was down, or its stream lost its last flush period) are filled from
    the launcher's 10 Hz truth (TRUTH_FILE, interpolated); ``info["truth_filled_ticks"]``
    counts them."""
    from .. import run_records as rr
    from ..report import rows_from_grid
    rate = scn.control["rate_hz"]
    ids = [r.id for r in scn.robots]
    dr = recs if recs is not None else rr.DirRecords(out)
    truth = rr.truth_record(out, ids)
    backbone = _plant_backbone(rr.plant_record(out, ids, dr), truth, len(ids), rate, info)
    if backbone is None:
        return None
    state, ptau = backbone
    K = len(state)
    gone = set(gone)
    recs, span = _robot_records(rr, out, ids, dr, K, gone)
    pvalid = np.nonzero(~np.isnan(state[:, 0, 0]))[0]
    if not len(pvalid):
        return None
    last = min(K - 1, int(pvalid[-1]))
    for rid in ids:
        if rid not in gone:
            last = min(last, span[rid][1])
    if last < 1:
        return None
    T = _settled_end(recs, ids, last, rate) + 1
    t = np.arange(T) / rate
    fields = {name: np.stack([_robot_column(scn, i, name, recs[rid], span.get(rid), T, ptau)
                              for i, rid in enumerate(ids)], axis=1)
              for name in REF_FIELDS}
    for j, name in enumerate(("x", "y", "theta", "v", "w")):
        fields[name] = state[:T, :, j]
    return rows_from_grid(t, ids, fields)
