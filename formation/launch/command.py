"""`formation launch`'s command line: options, their checks, the live view, launch()."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..scenario import load
from .launcher import ON_EXIT, launch
from .supervisor import RESPAWN_DELAY, RESPAWN_MAX


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", help="output directory (default results/<name>-launch)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="clock speed: 1 = real time (default), X > 1 faster if the machine keeps up")
    p.add_argument("--router", action="store_true", help="run a Zenoh router process as the hub")
    p.add_argument("--secure", action="store_true",
                   help="mTLS + ACL profile (issue 13): per-run CA and one certificate per process "
                   "(temp dir, 0600, removed at the end), router on tls/127.0.0.1 requiring client "
                   "certificates; each robot may put only its own keys (implies --router)")
    p.add_argument("--can-interface", default="auto",
                   help="auto (socketcan vcan<N> if present, else loopback UDP) | socketcan | formation_udp")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not ask for SCHED_FIFO for the plant and robot processes")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures and run.mcap's /can channels (seconds of work after the run; `formation report DIR` writes both later)")
    p.add_argument("--quiet", action="store_true", help="no progress line, no summary")
    p.add_argument("--on-exit", choices=ON_EXIT, default="continue",
                   help="an unplanned child exit: continue (default: the others go on, the robots "
                   "make their safe stop; exit 1 at the end) | stop (stop everything at once, as "
                   "does a token missing for LIVELINESS_GRACE s)")
    p.add_argument("--respawn", nargs="?", type=int, const=RESPAWN_MAX, default=0, metavar="N",
                   help="start a robot or the plant again after it died unplanned, at most N "
                   f"times per process (default N {RESPAWN_MAX}); the death still counts "
                   "(complete: false, exit 1)")
    p.add_argument("--respawn-delay", type=float, default=RESPAWN_DELAY, metavar="S",
                   help=f"wall seconds between a death and its respawn (default {RESPAWN_DELAY:g})")
    from ..live import add_argument as _add_live
    _add_live(p)                                # --foxglove [PORT] (issue 16)


def run(args) -> int:
    from protocol.errors import UsageError

    from ..cli import check_size, output_dir
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UsageError(f"--speed must be a number > 0, got {args.speed}")
    if args.respawn < 0 or not (0.0 <= args.respawn_delay <= 60.0):
        raise UsageError(f"--respawn N needs N >= 0 and --respawn-delay S 0..60, got "
                         f"{args.respawn}, {args.respawn_delay:g}")
    if args.respawn and args.on_exit == "stop":
        raise UsageError("--respawn and --on-exit stop exclude each other")
    scn = load(args.scenario)
    check_size(scn, args.speed)
    out = output_dir(args.out, Path("results") / f"{scn.name}-launch")
    live = None
    if getattr(args, "foxglove", None) is not None:   # before any process (bad port: exit 2)
        from ..live import start_launch_view
        live = start_launch_view(scn, args.foxglove, out, args.speed)
    return launch(args.scenario, out, speed=args.speed, router=args.router,
                  can_interface=args.can_interface, figures=not args.no_figures, quiet=args.quiet,
                  realtime=not args.no_realtime, on_exit=args.on_exit, respawn=args.respawn,
                  respawn_delay=args.respawn_delay, secure=getattr(args, "secure", False),
                  live=live)


def register_cli(sub) -> None:
    p = sub.add_parser("launch", help="run the plant and every robot as separate processes")
    add_arguments(p)
    p.set_defaults(func=run)
