"""What the plant publishes: the world and the truth on Zenoh, its records in plant.mcap.

A mixin of :class:`plant.process.PlantProcess`.  The recorded ticks go to the stream only
after the sensor frames of the wake are out, so recording never delays them.
"""
from __future__ import annotations

from plant import checkpoint
from protocol import records
from protocol.messages import Obstacles, Truth


class Publish:
    def stream(self) -> None:
        """The ticks recorded since the last call into plant.mcap (after the sensor frames
        went out: recording never delays them); a flush when one is due."""
        w = self.recorder
        if w is None:
            return
        pending, self.to_stream = self.to_stream, []
        T, ids = self.T, self.ids
        for k in pending:
            ns = records.log_time(k * T)
            st = self.rec_state[k].tolist()
            for rid, s in zip(ids, st):
                w.write(f"/robot{rid}/pose", ns, records.pose_msg(ns, s[0], s[1], s[2]))
            w.write("/tf", ns, records.tf_msg(ns, [(rid, s[0], s[1], s[2]) for rid, s in zip(ids, st)]))
            w.write("/plant/state", ns, records.plant_state_msg(k, ids, st, self.rec_tau[k].tolist()))
        if w.due():
            w.flush()

    def stream_scene(self, t: float) -> None:
        if self.recorder is None or t < 0:
            return
        from formation.scene import scene_msg
        ns = records.log_time(t)
        self.recorder.write("/scene", ns, scene_msg(self.scn, t, dict(zip(self.ids, self.plant.state.tolist()))))

    def stream_status(self, mode: str, reason: str = "") -> None:
        if self.recorder is None:
            return
        t = (self.t_phys - self.t0) if self.t_phys is not None else 0.0
        self.recorder.write("/status", records.log_time(t), records.json_msg(
            {"process": "plant", "t": t, "mode": mode, "reason": reason, "overruns": None,
             "counters": dict(self.counters)}))
        self.recorder.flush()

    def publish_world(self, now: float) -> None:
        t = now - self.t0
        c, r, v = self.world.at(max(t, 0.0))
        self.world_seq += 1
        try:
            self.pub_world.put(Obstacles.from_arrays(self.world_seq, now, t, c, r, v).encode())
        except Exception:                     # a closing session must not stop the physics
            self.counters["zenoh_errors"] += 1

    def publish_truth(self, now: float) -> None:
        t = (self.t_phys - self.t0) if self.t_phys is not None else 0.0
        self.truth_seq += 1
        if self.t_phys is not None:
            self.stream_scene(t)
        checkpoint.save(self)                 # the world survives a plant restart (--resume)
        try:
            self.pub_truth.put(Truth(self.truth_seq, max(now, 0.0), t, tuple(self.ids),
                                     self.plant.state.tolist()).encode())
        except Exception:
            self.counters["zenoh_errors"] += 1
