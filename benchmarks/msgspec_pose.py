"""Would msgspec pay for the Pose message?  ``python -m benchmarks.msgspec_pose``

The same Pose bytes decoded (and validated: the same key set, ranges and modes) by
protocol.messages.Pose.decode and by a msgspec Struct with the same constraints, and
encoded by each; best of 5 x 200 000 calls, in one run.  msgspec is not a dependency of
the project: install it into the venv to run this (``pip install msgspec``); without it
the command says so and exits 2.
"""

import sys
import timeit
from typing import Annotated, Literal

N = 200_000


def main() -> int:
    try:
        import msgspec
    except ImportError:
        print("benchmarks.msgspec_pose: msgspec is not installed (pip install msgspec)",
              file=sys.stderr)
        return 2
    import protocol.messages as pm
    from protocol.messages import Pose

    def bounded(lim: float):
        return Annotated[float, msgspec.Meta(ge=-lim, le=lim)]

    modes = tuple(sorted(pm.MODES))

    class MPose(msgspec.Struct, forbid_unknown_fields=True):
        v: Literal[pm.SCHEMA_VERSION]
        k: Literal["pose"]
        seq: Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]     # msgspec bounds are int64
        ts: Annotated[float, msgspec.Meta(ge=0.0, le=pm.MAX_TIME)]
        id: Annotated[int, msgspec.Meta(ge=0, le=pm.MAX_ROBOT_ID)]
        x: bounded(pm.MAX_POS)
        y: bounded(pm.MAX_POS)
        th: bounded(pm.MAX_THETA)
        vel: bounded(pm.MAX_V)
        om: bounded(pm.MAX_W)
        mode: Literal[modes]
        fth: bounded(pm.MAX_THETA)
        fom: bounded(pm.MAX_W)

    p = Pose(robot_id=2, seq=12345, stamp=12.345, x=1.0, y=2.0, theta=0.5, v=0.4, w=0.1,
             mode="run")
    b = p.encode()
    dec, enc = msgspec.msgpack.Decoder(MPose), msgspec.msgpack.Encoder()
    m = dec.decode(b)

    def best(fn) -> float:
        return min(timeit.repeat(fn, number=N, repeat=5)) / N * 1e6

    d_ours, d_ms = best(lambda: Pose.decode(b)), best(lambda: dec.decode(b))
    e_ours, e_ms = best(p.encode), best(lambda: enc.encode(m))
    print(f"Pose decode: protocol.messages {d_ours:.2f} us, msgspec {d_ms:.2f} us "
          f"({d_ours / d_ms:.1f}x)")
    print(f"Pose encode: protocol.messages {e_ours:.2f} us, msgspec {e_ms:.2f} us "
          f"({e_ours / e_ms:.1f}x); {len(b)} bytes either way")
    try:
        dec.decode(msgspec.msgpack.encode({**msgspec.structs.asdict(m), "x": 1e9}))
    except msgspec.ValidationError as e:
        print(f"msgspec's error for x = 1e9: {e}")
    try:
        Pose.decode(pm._pack({**{"v": pm.SCHEMA_VERSION, "k": "pose", "seq": 1, "ts": 1.0},
                              **p._body(), "x": 1e9}))
    except pm.ProtocolError as e:
        print(f"protocol.messages' error for x = 1e9: {e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
