"""`formation` command line: simulate | sweep | launch | plant | robot.

The Zenoh router of a deployment is `python -m protocol.zenoh_config router`.

Exit status: 0 the run passed; 1 a process of the run failed (launch); 2 a user mistake
(a bad scenario, a missing file, a bad option: one line on stderr, never a traceback);
3 the run broke a safety invariant (a collision, or a robot beyond its physical
envelope: formation.metrics.safety_failures); 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.errors import UsageError  # noqa: F401  (re-exported: `from formation.cli import UsageError`)

from .program import run_parsed
from .scenario import load


EXIT_SAFETY = 3
MAX_ROBOT_TICKS = 20_000_000     # records of a run: ~100 bytes per robot and tick, ~2 GB
MAX_SPEED = 10.0                 # a 100 Hz tick is then 1 ms of wall time


def output_dir(arg: str | None, default: Path) -> Path:
    """The --out directory, created; a path that is a file or cannot be created is a
    one-line UsageError (before any work is done)."""
    out = Path(arg) if arg else default
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".formation-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write there ({e.strerror or e})") from None
    return out


def check_size(scn, speed: float | None = None) -> None:
    """Refuse, in one line, a run whose records would not fit in memory or whose clock
    speed the control loop cannot honour."""
    ticks = scn.duration * scn.control["rate_hz"] * len(scn.robots)
    if ticks > MAX_ROBOT_TICKS:
        raise UsageError(f"{scn.path}: duration {scn.duration:g} s x {len(scn.robots)} robots at "
                         f"{scn.control['rate_hz']:g} Hz is {ticks:.3g} robot-ticks of records; "
                         f"at most {MAX_ROBOT_TICKS:.0e} (shorten [scenario] duration)")
    if speed is not None and speed > MAX_SPEED:
        wall_us = 1e6 / scn.control["rate_hz"] / speed
        raise UsageError(f"--speed {speed:g}: a control tick would be {wall_us:.3g} us of wall "
                         f"time, which no process loop honours; at most {MAX_SPEED:g}")


def safety_exit(prog: str, metrics: dict) -> int:
    """EXIT_SAFETY (with one line per reason on stderr) if the run broke a safety
    invariant, else 0."""
    from .metrics import safety_failures
    why = safety_failures(metrics)
    for line in why:
        print(f"formation {prog}: safety: {line}", file=sys.stderr)
    return EXIT_SAFETY if why else 0


def _default_out(scn) -> Path:
    return Path("results") / scn.name


def cmd_simulate(args) -> int:
    from . import sim
    from .figures import write_figures
    from .metrics import compute_metrics
    from .report import summary_table, write_metrics_json, write_trajectory_csv

    scn = load(args.scenario)
    check_size(scn)
    out = output_dir(args.out, _default_out(scn))
    view = None
    if getattr(args, "foxglove", None) is not None:     # issue 16: before the run (bad port: 2)
        if not (0 < args.speed <= MAX_SPEED):
            raise UsageError(f"--speed {args.speed:g}: the playback pace is 0..{MAX_SPEED:g}")
        from .live import start_simulate_view
        view = start_simulate_view(scn, args.foxglove)
    print(f"formation simulate: {scn.name} ({len(scn.robots)} robots, "
          f"{len(scn.obstacles)} obstacles) -> {out}", file=sys.stderr)
    result = sim.run(scn, progress=not args.quiet)
    metrics = compute_metrics(scn, result.cols, result.wall_time, slots=result.slots)
    write_trajectory_csv(out / "trajectory.csv", result.cols)
    write_metrics_json(out / "metrics.json", metrics)
    from .run_records import write_sim_mcap
    write_sim_mcap(out, scn, result.cols, halted=result.halted)      # the run for Foxglove
    if not args.no_figures:
        write_figures(scn, result.cols, out, metrics=metrics)
    print(summary_table(metrics))
    if view is not None:                # --foxglove: play run.mcap at --speed on the wall clock
        from .live import replay
        try:
            replay(out / "run.mcap", args.foxglove, speed=args.speed, server=view)
        except KeyboardInterrupt:
            view.stop()
    return safety_exit("simulate", metrics)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("simulate", help="deterministic lock-step run in one process")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("--out", help="output directory (default results/<name>)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    from .live import add_argument as _add_live
    _add_live(s)                        # --foxglove [PORT] (issue 16)
    s.add_argument("--speed", type=float, default=1.0,
                   help="with --foxglove: pace of the live view's playback (1 = real time)")
    s.set_defaults(func=cmd_simulate)
    for register in _EXTRA_COMMANDS:
        register(sub)
    return p


# The modules of the other subcommands: each has register_cli(subparsers), which adds a
# parser and sets `func`.  A module that does not import is a broken install: one line
# naming it, exit 1, never a command that silently is not there.
COMMAND_MODULES = ("formation.sweep", "formation.campaign", "formation.launch", "agents.robot",
                   "plant.process", "formation.animate", "formation.rebuild", "formation.worlds")
_EXTRA_COMMANDS: list = []


def _register_commands() -> None:
    import importlib
    for mod in COMMAND_MODULES:
        try:
            module = importlib.import_module(mod)
        except ImportError as e:
            raise SystemExit(f"formation: error: the {mod} command does not import: {e}") from None
        reg = module.register_cli
        if reg not in _EXTRA_COMMANDS:
            _EXTRA_COMMANDS.append(reg)


def main(argv: list[str] | None = None) -> int:
    _register_commands()
    parser = build_parser()
    return run_parsed(parser.parse_args(argv))


if __name__ == "__main__":
    # the imported module's main: subcommands that import formation.cli (check_size,
    # output_dir) then share its one copy, not __main__'s
    from formation.cli import main as _main
    sys.exit(_main())
