"""Stop signals: SIGINT (Ctrl-C), SIGTERM (systemd, Docker, a supervisor) and SIGHUP (a closed terminal)
all end a run the same way.

While a run holds :func:`stop_signals`, the first of these signals raises :class:`StopRequested` where the
main thread is (a ``KeyboardInterrupt``, so whatever handles Ctrl-C handles it); the machine routes it to
Fault, which stops motion, puts the vacuum in the tool's safe state and switches the heater and the feed
off, and the run writes its checkpoint and summary. From then on further signals are recorded and
ignored: nothing can interrupt the safing. Should the safing itself hang (a device that never answers,
past its drivers' timeouts), a watchdog ends the process after ``deadline_s`` with the same exit status
(``128 + signal``), saying so on stderr.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

#: The signals that stop a run.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

#: Longest the safing after a stop signal may take before the process is ended anyway, s.
SAFING_DEADLINE_S = 60.0


class StopRequested(KeyboardInterrupt):
    """A stop signal arrived; ``signum`` names it and ``exit_status`` is ``128 + signum``."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


class StopSignals:
    """The handler of the stop signals for one run: the first one raises, the later ones are only counted.

    :meth:`disarm` makes the first one count only, too (the run is making itself safe already: a fault).
    """

    def __init__(self, deadline_s: float = SAFING_DEADLINE_S) -> None:
        self.deadline_s = deadline_s
        self.received: list[int] = []
        self.armed = True
        self._watchdog: threading.Timer | None = None

    @property
    def first(self) -> int | None:
        """The first stop signal received, if any."""
        return self.received[0] if self.received else None

    def disarm(self) -> None:
        self.armed = False

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received.append(signum)
        if self._watchdog is None:
            self._watchdog = threading.Timer(self.deadline_s, self._give_up, args=(signum,))
            self._watchdog.daemon = True
            self._watchdog.start()
        if self.armed:
            self.armed = False
            raise StopRequested(signum)

    def _give_up(self, signum: int) -> None:
        sys.stderr.write(
            f"\nthe cell did not finish making itself safe within {self.deadline_s:.0f} s of "
            f"{signal.Signals(signum).name}: exiting; check the heater, the vacuum and the robot by hand\n"
        )
        sys.stderr.flush()
        os._exit(128 + signum)

    def stand_down(self) -> None:
        """The run has ended (safe or done): the watchdog is not needed any more."""
        if self._watchdog is not None:
            self._watchdog.cancel()


@contextmanager
def stop_signals(deadline_s: float = SAFING_DEADLINE_S) -> Iterator[StopSignals]:
    """Handle the stop signals for the duration of a run (in the main thread; elsewhere they are left as they
    are). After a stop signal they are ignored from then on: the process is ending."""
    stops = StopSignals(deadline_s)
    if threading.current_thread() is not threading.main_thread():
        yield stops
        return
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    for s in STOP_SIGNALS:
        signal.signal(s, stops._handle)
    try:
        yield stops
    finally:
        stops.stand_down()
        for s, handler in previous.items():
            # after a stop the process is on its way out: further stop signals are ignored, so that one
            # while the summary is printed, or the interpreter ends, does not kill it with another status
            signal.signal(s, signal.SIG_IGN if stops.received else handler)
