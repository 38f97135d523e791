"""The command line every emulator shares: parse, log, start, say where it listens, serve until told to stop.

:func:`serve` is the whole ``main`` of an emulator but its own options and its start-up::

    def main(argv=None) -> int:
        return serve(
            argv,
            prog="python -m drivers.emulators.thing",
            description="Emulator of the thing.",
            verbose_help="log every message to stderr",
            add_arguments=lambda parser: parser.add_argument("--port", type=int, default=5000),
            start=lambda args: Thing(args.port).start(),
            describe=lambda thing, args: f"listening on {thing.port}",
        )

Exit status: 0 after a clean stop on SIGINT or SIGTERM; 2 for bad arguments (argparse's own exit) or a
``ValueError`` from ``start`` (a value the emulator refuses); 1 for an ``OSError`` (a port in use, a
pseudo-terminal that cannot be made). The error is printed to stderr as ``<Type>: <message>``.

Like the emulators, it imports nothing of the project.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import tty
from collections.abc import Callable, Sequence
from typing import Protocol, TypeVar

__all__ = ["STOP_SIGNALS", "Stoppable", "serve"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stoppable(Protocol):
    def stop(self) -> None: ...


S = TypeVar("S", bound=Stoppable)


def open_raw_pty() -> tuple[int, str]:
    """A pseudo-terminal for an emulated serial device: (its master, non-blocking; the slave's device path, in
    raw mode, for the host to open). The slave is closed here, so ``poll()`` on the master tells when the host
    opens and closes it."""
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        device = os.ttyname(slave)
    finally:
        os.close(slave)
    os.set_blocking(master, False)
    return master, device


def serve(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    verbose_help: str,
    add_arguments: Callable[[argparse.ArgumentParser], object],
    start: Callable[[argparse.Namespace], S],
    describe: Callable[[S, argparse.Namespace], str],
) -> int:
    """Run an emulator from the command line; returns the exit status.

    ``add_arguments`` adds the emulator's options (``-v``/``--verbose``, with ``verbose_help``, comes
    last); ``start`` builds and starts the emulator from the parsed arguments and returns what
    :meth:`~Stoppable.stop` ends; ``describe`` gives the line printed (and flushed) to stdout once it
    serves. The emulator is stopped and the previous signal handlers restored however serving ends.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help=verbose_help)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(message)s",
    )
    try:
        emulator = start(args)
    except (OSError, ValueError) as exc:
        return _failed(exc)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, _stop_handler(stop)) for sig in STOP_SIGNALS}
    try:
        print(describe(emulator, args), flush=True)
        stop.wait()
    except OSError as exc:
        return _failed(exc)
    finally:
        emulator.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _stop_handler(stop: threading.Event) -> Callable[[int, object], None]:
    """A handler that records the stop in ``stop``.

    A Python signal handler runs in the main thread between two of its bytecodes, possibly while that
    thread holds the event's internal lock inside ``stop.wait()``; calling ``stop.set()`` right there could
    deadlock on that lock. So the handler leaves the ``set()`` to a short-lived thread, and does nothing
    once the stop is recorded (a second Ctrl-C while stopping).
    """

    def handler(signum: int, frame: object) -> None:
        if not stop.is_set():
            threading.Thread(target=stop.set, name="emulator-stop", daemon=True).start()

    return handler


def _failed(exc: BaseException) -> int:
    print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
    return 2 if isinstance(exc, ValueError) else 1
