"""A clock for tests that moves only when the test moves it (inject it where the code takes a ``clock``)."""

from __future__ import annotations

import threading
from collections.abc import Callable


class FakeClock:
    """Monotonic seconds that stand still until :meth:`advance`; every read is counted.

    ``on_advance`` callbacks run after each :meth:`advance` (e.g. ``RapidServer.wake``, so the server
    looks at the new time before the test goes on). :meth:`wait_reads` waits until the code under test
    has read the clock a number of times: a driver that has read it after an event is past that event.
    :meth:`sleep` records what was slept and moves the clock by it.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._reads = 0
        self._changed = threading.Condition()
        self.on_advance: list[Callable[[], object]] = []
        self.slept: list[float] = []

    def __call__(self) -> float:
        with self._changed:
            self._reads += 1
            self._changed.notify_all()
            return self._now

    @property
    def now(self) -> float:
        """The time, without counting a read."""
        with self._changed:
            return self._now

    @property
    def reads(self) -> int:
        with self._changed:
            return self._reads

    def advance(self, seconds: float) -> None:
        with self._changed:
            self._now += seconds
        for callback in self.on_advance:
            callback()

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.advance(max(0.0, seconds))

    def wait_reads(self, count: int, timeout_s: float = 10.0) -> bool:
        """Wait until the clock has been read ``count`` times in all (a bound on a hang, not a duration)."""
        with self._changed:
            return self._changed.wait_for(lambda: self._reads >= count, timeout_s)
