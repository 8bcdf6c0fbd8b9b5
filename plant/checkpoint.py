"""The plant's world state across a plant restart (``formation plant ... --resume``).

The plant process is the emulated hardware *and* the physical world.  Killing it and
starting it again models the axis controllers and the localisation source rebooting; the
robots themselves do not jump back to their start poses.  So the plant writes its world
to ``<out>/plant-checkpoint.json`` at the truth rate (10 Hz, atomic replace, no fsync):
start time t0 and its tick index, physics step count, the true states of all robots and
the world/truth sequence numbers.  The file is written by a background thread, never by
the control loop: an ``os.replace`` over an existing file on ext4 forces the new data
out to disk first (auto_da_alloc), which under other disk traffic can take seconds, long
enough for every robot to call its feedback silent.  The loop only hands the
newest document to the writer (latest wins; one that was superseded before it was
written is counted as ``checkpoint_superseded``), so the checkpoint may be one disk
stall old.  A plant started with ``--resume`` reads it and goes on
from there: the physics first integrates from the checkpoint to "now" with the torques of
freshly booted axes (IDLE: zero), i.e. the robots coasted while their controllers were
down.  The axes come up as ODrives do after a reboot: IDLE, no error, encoder counts at 0,
so the robots must re-arm them (Clear_Errors, Set_Controller_Mode, CLOSED_LOOP) and re-base
their odometry.
"""
from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import numpy as np

from formation.runtime import atomic_write_bytes

NAME = "plant-checkpoint.json"
VERSION = 1


def path_of(out: Path | None) -> Path | None:
    return None if out is None else Path(out) / NAME


class Writer:
    """Writes the newest checkpoint document to ``path`` off the control thread."""

    def __init__(self, path: Path, write=None):
        self.path = path
        self._write = write or atomic_write_bytes
        self._cond = threading.Condition()
        self._pending: bytes | None = None
        self._closing = False
        self.written = 0
        self.superseded = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="checkpoint", daemon=True)
        self._thread.start()

    def submit(self, data: bytes) -> None:
        """Never blocks on the disk: replaces a document not yet written."""
        with self._cond:
            if self._pending is not None:
                self.superseded += 1
            self._pending = data
            self._cond.notify()

    def _run(self) -> None:
        try:                  # housekeeping: not at the plant's SCHED_FIFO priority (this thread only)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass
        while True:
            with self._cond:
                while self._pending is None and not self._closing:
                    self._cond.wait()
                if self._pending is None:
                    return
                data, self._pending = self._pending, None
            try:
                self._write(self.path, data)
                self.written += 1
            except OSError:
                self.errors += 1

    def close(self, timeout: float = 5.0) -> None:
        """Write what is pending, then end the thread (bounded: a dead disk must not hang
        the plant's exit)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout)

    def counters(self) -> dict:
        return {"checkpoint_writes": self.written, "checkpoint_superseded": self.superseded,
                "checkpoint_errors": self.errors}


def save(proc) -> None:
    """Hand the plant's world to its writer (called at the truth rate once t0 is set)."""
    if proc.checkpoint_writer is None or proc.t0 is None:
        return
    doc = {"v": VERSION, "scenario": proc.scn.name, "ids": proc.ids, "t0": proc.t0,
           "tick_base": proc.tick_base, "j_phys": proc.j_phys,
           "started": proc.t_phys is not None,
           "state": proc.plant.state.tolist(), "world_seq": proc.world_seq,
           "truth_seq": proc.truth_seq}
    proc.checkpoint_writer.submit(json.dumps(doc).encode())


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
