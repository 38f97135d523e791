"""The one lifecycle of the simulated drivers and of the drivers that wrap another (guard, air run, recording).

::

    new ──connect()──> connected ──close()──> closed (for good: make a new driver)
     ▲                   │
     └── the link drops ─┘   (a fault: not connected, not closed; connect() again is allowed)

A driver with this lifecycle refuses every use (what its protocol's methods do, besides ``stop()`` /
``safe_off()``, which are safe at any time) while it is not connected, with :class:`ConnectionLost` naming the
device; refuses ``connect()`` after ``close()``; and ``close()`` is idempotent (a second one does nothing).
It is the rule the real drivers follow too (``ABBRobot``, ``URRobot``, ``MarlinExtruder``, ``RealSenseCamera``);
here it is written once, for the fakes and the wrappers.
"""

from __future__ import annotations

from typing import ClassVar

from drivers.errors import ConnectionLost


class Lifecycle:
    """``connect()`` / ``close()`` and the check every method of a device makes first (:meth:`_require`).

    A class sets ``name`` (the device, as every error names it) and ``device_kind`` (what it is, in the
    messages: "robot", "camera"...), and puts what connecting and closing do besides into :meth:`_connect`
    and :meth:`_close` (a wrapper connects and closes the driver it wraps there).
    """

    name: str
    #: what the device is, as the messages say it ("not connected to the robot")
    device_kind: ClassVar[str] = "device"
    #: connected now (a dropped link, a fault, sets it back to False)
    connected: bool = False
    #: closed for good
    closed: bool = False

    def connect(self) -> None:
        if self.closed:
            raise ConnectionLost("connect() after close(): make a new driver", self.name)
        self._connect()
        self.connected = True

    def close(self) -> None:
        if self.closed:
            return
        self.connected, self.closed = False, True
        self._close()

    def _connect(self) -> None:
        """What connecting does besides marking the device connected (nothing, for a plain fake)."""

    def _close(self) -> None:
        """What closing does besides marking the device closed (called once)."""

    def _require(self) -> None:
        """Refuse use of a device that is not connected (never was, its link dropped, or it was closed)."""
        if not self.connected:
            why = " (it was closed: make a new driver)" if self.closed else ""
            raise ConnectionLost(f"not connected to the {self.device_kind}{why}", self.name)
