"""A `formation` command run as a program, with the exit statuses every command and process
shares: 2 for a scenario or option mistake (one line on stderr, never a traceback), 130
when interrupted.  ``python -m agents.robot ARGS`` is ``formation robot ARGS`` through
:func:`main`, without importing the CLI (which imports every process)."""
from __future__ import annotations

import argparse
import sys

from protocol.errors import UsageError

from .scenario import ScenarioError


def run_parsed(args) -> int:
    """``args.func(args)`` (a subcommand's run) as an exit status."""
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, UsageError) as e:
        print(f"formation: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("formation: interrupted", file=sys.stderr)
        return 130


def main(command: str, register_cli, argv: list[str] | None = None) -> int:
    """The one subcommand ``command`` that ``register_cli(subparsers)`` adds, run on
    ``argv`` (default sys.argv[1:]) as ``formation COMMAND ARGS`` would run it."""
    parser = argparse.ArgumentParser(prog="formation")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    register_cli(sub)
    return run_parsed(parser.parse_args([command, *(sys.argv[1:] if argv is None else argv)]))
