"""The plant's world state across a plant restart (``formation plant ... --resume``).

The plant process is the emulated hardware *and* the physical world.  Killing it and
starting it again models the axis controllers and the localisation source rebooting; the
robots themselves do not jump back to their start poses.  So the plant writes its world
to ``<out>/plant-checkpoint.json`` at the truth rate (10 Hz, atomic replace, no fsync):
start time t0 and its tick index, physics step count, the true states of all robots and
the world/truth sequence numbers.  A plant started with ``--resume`` reads it and goes on
from there: the physics first integrates from the checkpoint to "now" with the torques of
freshly booted axes (IDLE: zero), i.e. the robots coasted while their controllers were
down.  The axes come up as ODrives do after a reboot: IDLE, no error, encoder counts at 0,
so the robots must re-arm them (Clear_Errors, Set_Controller_Mode, CLOSED_LOOP) and re-base
their odometry.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.runtime import atomic_write_bytes

NAME = "plant-checkpoint.json"
VERSION = 1


def path_of(out: Path | None) -> Path | None:
    return None if out is None else Path(out) / NAME


def save(proc) -> None:
    """Write the plant's world (called at the truth rate once t0 is set)."""
    p = path_of(proc.out)
    if p is None or proc.t0 is None:
        return
    doc = {"v": VERSION, "scenario": proc.scn.name, "ids": proc.ids, "t0": proc.t0,
           "tick_base": proc.tick_base, "j_phys": proc.j_phys,
           "started": proc.t_phys is not None,
           "state": proc.plant.state.tolist(), "world_seq": proc.world_seq,
           "truth_seq": proc.truth_seq}
    try:
        atomic_write_bytes(p, json.dumps(doc).encode())
    except OSError:
        proc.counters["checkpoint_errors"] = proc.counters.get("checkpoint_errors", 0) + 1


def restore(proc) -> bool:
    """Load the checkpoint into a fresh PlantProcess; False when there is none (or it is
    of another scenario / robot set: then the plant starts afresh)."""
    p = path_of(proc.out)
    if p is None or not p.exists():
        return False
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    if doc.get("v") != VERSION or doc.get("scenario") != proc.scn.name or doc.get("ids") != proc.ids:
        return False
    proc.t0 = float(doc["t0"])
    proc.tick_base = int(doc["tick_base"])
    proc.plant.state[:] = np.asarray(doc["state"], dtype=float)
    proc.world_seq = int(doc["world_seq"])
    proc.truth_seq = int(doc["truth_seq"])
    if doc["started"]:
        proc.j_phys = int(doc["j_phys"])
        proc.t_phys = proc.t0 + proc.j_phys * proc.h
    proc.counters["resumed"] = 1
    return True
