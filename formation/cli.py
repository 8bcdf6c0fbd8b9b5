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

from .scenario import ScenarioError, load


class UsageError(Exception):
    """A command-line mistake: printed as one line, exit status 2."""


EXIT_SAFETY = 3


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
    out = Path(args.out) if args.out else _default_out(scn)
    out.mkdir(parents=True, exist_ok=True)
    print(f"formation simulate: {scn.name} ({len(scn.robots)} robots, "
          f"{len(scn.obstacles)} obstacles) -> {out}", file=sys.stderr)
    result = sim.run(scn, progress=not args.quiet)
    metrics = compute_metrics(scn, result.cols, result.wall_time)
    write_trajectory_csv(out / "trajectory.csv", result.cols)
    write_metrics_json(out / "metrics.json", metrics)
    if not args.no_figures:
        write_figures(scn, result.cols, out, metrics=metrics)
    print(summary_table(metrics))
    return safety_exit("simulate", metrics)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="formation", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser("simulate", help="deterministic lock-step run in one process")
    s.add_argument("scenario", help="scenario TOML file")
    s.add_argument("--out", help="output directory (default results/<name>)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    s.set_defaults(func=cmd_simulate)
    for register in _EXTRA_COMMANDS:
        register(sub)
    return p


# Other modules add subcommands here: each entry is a function(subparsers) that adds a
# parser and sets `func`.  Kept as a list so the launch/plant/robot commands live in
# their own modules.
_EXTRA_COMMANDS: list = []


def _register_optional() -> None:
    for mod in ("formation.sweep", "formation.campaign", "formation.launch", "agents.robot",
                "plant.process", "formation.animate"):
        try:
            module = __import__(mod, fromlist=["register_cli"])
        except ImportError:
            continue
        reg = getattr(module, "register_cli", None)
        if reg is not None and reg not in _EXTRA_COMMANDS:
            _EXTRA_COMMANDS.append(reg)


def main(argv: list[str] | None = None) -> int:
    _register_optional()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, UsageError) as e:
        print(f"formation: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formation: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # run the imported module's main, so that UsageError raised by a subcommand (which
    # imports formation.cli) is the class main catches, not __main__'s copy of it
    from formation.cli import main as _main
    sys.exit(_main())
