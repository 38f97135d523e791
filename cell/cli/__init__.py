"""The ``cell`` command line.

Thin by design: every command parses its arguments, calls the layers below and prints. Each module adds
its own subcommands (``register``): :mod:`cell.cli.sim` (sim-frame, detect), :mod:`cell.cli.runs` (run,
resume), :mod:`cell.cli.robot`, :mod:`cell.cli.camera`, :mod:`cell.cli.recipes` (validate, schema,
machine), :mod:`cell.cli.inspect` and :mod:`cell.cli.view` (view, report); :mod:`cell.cli._common` holds what
they share. Exit status: 0 success, 2 bad input (one ``Type: message`` line on stderr, nothing on stdout), 1 a run
that ended in a fault, 128 + the signal when a stop signal ended it.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence

from cell.cli import calibrate, camera, inspect, recipes, robot, runs, sim, view
from cell.cli._common import Parser, UsageError
from vision.errors import CellError

__all__ = ["UsageError", "build_parser", "main", "one_line"]


def build_parser() -> argparse.ArgumentParser:
    """The ``cell`` parser, its subcommands in the order ``cell --help`` lists them."""
    p = Parser(prog="cell", description="Closed-loop robot cell controller.")
    sub = p.add_subparsers(dest="command", parser_class=Parser, metavar="COMMAND")
    sim.register(sub)
    runs.register(sub)
    robot.register(sub)
    camera.register(sub)
    recipes.register(sub)
    inspect.register(sub)
    calibrate.register(sub)
    view.register(sub)
    recipes.register_machine(sub)
    return p


def one_line(text: str) -> str:
    """``text`` as one printable line: its lines joined with ``"; "``, other control characters as ``?``."""
    parts = (part.strip() for part in text.splitlines())  # every line break Python knows, \r and \u2028 too
    return "".join(c if c.isprintable() else "?" for c in "; ".join(p for p in parts if p))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``cell`` command line; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        status = int(args.func(args))
        sys.stdout.flush()  # a reader gone (``cell schema | head``) shows here, not at exit
        return status
    except BrokenPipeError:
        # the reader of stdout went away: what it read was all it wanted; no traceback at exit either
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except CellError as exc:
        print(f"{type(exc).__name__}: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else 2
    except KeyboardInterrupt as exc:  # Ctrl-C, or a stop signal outside a run's machine (cell.stopping)
        print("Interrupted", file=sys.stderr)
        return int(getattr(exc, "exit_status", 130))
