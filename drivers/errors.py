"""Errors of devices. Vendor exceptions are translated at the driver boundary (``raise ... from exc``).

Their branch of the tree (the whole tree, from ``CellError`` down, is drawn in :mod:`vision.errors`;
``tests/vision/test_errors.py`` checks both drawings against the classes)::

    DriverError(device=)                (drivers.errors)       a device failed or refused
    ├── DeviceError                     (drivers.errors)       a device cannot be built or reached (a bad URL,
    │                                                          none given, several down)
    ├── ConnectionLost                  (drivers.errors)       the link dropped, never came up, or was closed
    ├── DriverTimeout                   (drivers.errors)       the device did not answer in time
    ├── ProtocolError(request=, reply=) (drivers.errors)       a garbled or unexpected reply
    ├── MotionRefused(pose=)            (drivers.errors)       the robot refuses a motion (limits, reach, tool)
    ├── SafetyStop(kind=)               (drivers.errors)       the robot is in a protective or emergency stop
    ├── DeviceHalted                    (drivers.errors)       a device stopped itself (firmware kill(), thermal
    │                                                          runaway...)
    ├── DeviceReset                     (drivers.errors)       a device reset mid-session: everything it held is lost
    └── EndOfRecording                  (drivers.realsense)    a recording played back has no more frames
"""

from __future__ import annotations

import numpy as np

from vision.errors import CellError


class DriverError(CellError):
    """A device failed; ``device`` names it."""

    def __init__(self, message: str, device: str = "") -> None:
        self.device = device
        super().__init__(f"{device}: {message}" if device else message)


class DeviceError(DriverError):
    """A device cannot be built or reached: a bad robot URL, no device given, or (one message listing them
    all) several devices that failed to connect."""


class ConnectionLost(DriverError):
    """The connection to a device dropped, or could not be made."""


class DriverTimeout(DriverError):
    """A device did not answer within its timeout."""


class ProtocolError(DriverError):
    """A reply that does not follow the protocol."""

    def __init__(self, message: str, device: str = "", request: str = "", reply: str = "") -> None:
        self.request, self.reply = request, reply
        super().__init__(f"{message} (request {request!r}, reply {reply!r})", device)


class MotionRefused(DriverError):
    """The robot refuses to move there; ``pose`` is the refused TCP pose (4x4) when known."""

    def __init__(self, message: str, device: str = "", pose: np.ndarray | None = None) -> None:
        self.pose = pose
        super().__init__(message, device)


class SafetyStop(DriverError):
    """The robot's safety system stopped it (``kind``: "protective" or "emergency").

    Recovery is an operator action at the cell (find the cause, then ``cell robot unlock``), never automatic.
    """

    def __init__(self, message: str, device: str = "", kind: str = "protective") -> None:
        self.kind = kind
        super().__init__(message, device)


class DeviceHalted(DriverError):
    """A device stopped itself and will do nothing more until it is reset (e.g. a firmware ``kill()``)."""


class DeviceReset(DriverError):
    """A device reset mid-session (its start banner came again): its state (temperatures, positions) is lost."""
