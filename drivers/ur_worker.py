"""The child-process side of the UR driver: one ur-rtde session (:class:`URSession`) and its loop (:func:`serve`).

:class:`drivers.ur.URRobot` starts :func:`serve` in a process of its own and talks to it over a pipe; its
docstring says why (ur-rtde can take the whole process down). This module is the only one that touches
ur-rtde, and it imports the vendor modules lazily, in :meth:`URSession.connect`, so importing it (as the parent
does, to name :func:`serve` as the child's target) loads no ``rtde_*`` module.

Units, converted here and nowhere else
--------------------------------------
The project speaks 4x4 float64 ``T_base_tcp`` in mm. ur-rtde speaks ``[x, y, z, rx, ry, rz]``: metres and a
rotation vector (axis times angle, rad; not roll-pitch-yaw), tool speeds in m/s and m/s², joint speeds in rad/s and
rad/s², joints in rad (:func:`pose_to_ur`, :func:`pose_from_ur`). ``setTcp`` takes the flange-to-TCP pose in the
same form. Poses are compared as rotations (angle of ``R1ᵀR2``), never element-wise: a rotation vector and
``(2π-θ)·(-axis)`` are the same orientation.

Digital channels
----------------
The numbering of ur-rtde's ``getDigitalOutState`` / ``getDigitalInState`` (bits of the controller's digital
output / input word): 0-7 standard (``setStandardDigitalOut(n)``), 8-15 configurable
(``setConfigurableDigitalOut(n - 8)``), 16-17 tool (``setToolDigitalOut(n - 16)``; 16 is tool output 0). The IO
interface has no acknowledgement: a write is checked through the receive interface, which must show the new
level in fresh data within ``io_timeout_s``.

Checks
------
ur-rtde reports most motion failures by returning ``False``, and its getters keep returning the last values after
the connection dropped (``docs/protocols/ur_rtde.md``, section 6), so every result is checked. Before a move:
both RTDE links up, fresh data (the controller timestamp advances), no safety stop, the arm running, the control
script running, the target reachable (next section). After ``False``: safety stop -> :class:`SafetyStop`; control
script stopped -> :class:`MotionRefused` (unreachable pose or singularity on the way); else :class:`MotionRefused`.
After ``True``: the TCP read back (fresh) within 1 mm / 0.5 deg of the target. ur-rtde's ``RuntimeError`` /
``ValueError`` become the project's errors at the call (``raise ... from exc``). ``reconnect()`` is never called:
a session that lost its link is thrown away and the parent starts a fresh process.

Reachability and the controller's version
-----------------------------------------
ur-rtde's control script has ``get_inverse_kin_has_solution`` only on PolyScope 5.10 and later (e-Series) and 3.15
and later (CB3): for any other version ur-rtde drops those script lines before the upload, and
``getInverseKinematicsHasSolution`` then reads whatever ``output_int_register_1`` last held (often the ``True`` of
the previous ``isPoseWithinSafetyLimits``). So :meth:`URSession.connect` asks the dashboard for the version
(``PolyscopeVersion``, :func:`parse_controller_version`) and :func:`controller_checks_reachability` decides: where
the script has it, a target is refused when the controller finds no inverse kinematics solution; elsewhere it is
checked against the limits the driver knows (the flange within ``reach_mm`` of the base; for a joint move, the
joints within ±360°), and the session says so once in its connect reply (``reachability_note``, which the parent
logs). The controller's ``isPoseWithinSafetyLimits`` is asked on every version. ``docs/protocols/ur_rtde.md``
(section 5) has the versions and what needs which.

Recovery
--------
:meth:`URSession.unlock` is the operator's explicit recovery, never called on its own: refuse while an
emergency stop is active or the arm is not running (release the e-stop, power on and release the brakes at the
pendant first), close the safety popup, unlock a protective stop (the controller refuses for 5 s after the stop:
retried for ``unlock_wait_s``), re-upload the control script when it is not running, wait until it runs, and set
the tool's TCP again.

Requests
--------
``(id, op, args)`` -> ``(id, "ok", value)`` or ``(id, "err", class name, message, fields)``; the ops are the keys
of :data:`OPS`. ``close`` replies, then ends the loop. An end of file on the pipe (the parent died) closes the
session and ends the loop too.
"""

from __future__ import annotations

import importlib
import logging
import math
import multiprocessing
import os
import pickle
import re
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import (
    ConnectionLost,
    DriverError,
    MotionRefused,
    ProtocolError,
    SafetyStop,
)
from vision.poses import is_rigid, pose_difference

log = logging.getLogger(__name__)

POSITION_TOLERANCE_MM = 1.0  # a move that returned True must end this close to its target
ROTATION_TOLERANCE_DEG = 0.5
TCP_OFFSET_TOLERANCE_MM = 0.01  # getTCPOffset must echo setTcp this closely
TCP_OFFSET_TOLERANCE_DEG = 0.01
MAX_JOINT_SPEED_RAD_S = 1.05  # ur-rtde's default joint speed: the cap of move_joint
MAX_JOINT_ACCELERATION_RAD_S2 = 1.4
STOP_DECELERATION_M_S2 = 10.0  # stopL's default
DIGITAL_CHANNELS = range(18)
JOINT_LIMIT_DEG = 360.0  # every joint of a UR arm turns ±360°
# the first minor version, by major version, whose control script has get_inverse_kin_has_solution
IK_SOLUTION_CHECK_SINCE = {5: 10, 3: 15}

ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
ROBOT_MODE_RUNNING = 7
SAFETY_MODES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}
_SAFETY_OK = {1, 2}
_SAFETY_EMERGENCY = {6, 7}
_SAFETY_PROTECTIVE = {3, 4, 5, 12, 13}  # the rest (8-11) are faults: "restart safety" at the pendant
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}

SCRIPT_NOT_RUNNING = (
    "the ur-rtde control script is not running on the controller: the pendant took control (a program was "
    "started or stopped, the arm was jogged) or the script stopped after an error; check the robot, then "
    "`cell robot unlock` (it uploads the script again)"
)
SCRIPT_STOPPED_BY_MOVE = (
    "the controller stopped the control script: unreachable pose or singularity on the way (or the pendant "
    "stopped it); check the robot, then `cell robot unlock`"
)
ESTOP_HELP = (
    "release the emergency stop button, power on and release the brakes at the pendant, then `cell robot unlock`"
)


# -- units ---------------------------------------------------------------------------------------------------------
def pose_to_ur(T: np.ndarray) -> list[float]:
    """A 4x4 pose in mm as ur-rtde's ``[x, y, z, rx, ry, rz]`` (m, rotation vector in rad)."""
    T = np.asarray(T, dtype=float)
    rotvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return [float(v) for v in T[:3, 3] / 1000.0] + [float(v) for v in rotvec]


def pose_from_ur(pose: Sequence[float]) -> np.ndarray:
    """ur-rtde's ``[x, y, z, rx, ry, rz]`` (m, rotation vector) as a 4x4 pose in mm."""
    p = np.asarray(pose, dtype=float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3] * 1000.0
    return T


def output_channel(channel: int) -> tuple[str, int]:
    """The ur-rtde IO call and its index for a digital output channel (numbering of ``getDigitalOutState``).

    >>> output_channel(3), output_channel(9), output_channel(16)
    (('setStandardDigitalOut', 3), ('setConfigurableDigitalOut', 1), ('setToolDigitalOut', 0))
    """
    _check_channel(channel, "output")
    if channel < 8:
        return "setStandardDigitalOut", channel
    if channel < 16:
        return "setConfigurableDigitalOut", channel - 8
    return "setToolDigitalOut", channel - 16


def _check_channel(channel: int, what: str) -> None:
    if isinstance(channel, bool) or not isinstance(channel, (int, np.integer)) or channel not in DIGITAL_CHANNELS:
        raise DriverError(
            f"no digital {what} {channel!r} on a UR controller: 0-7 standard, 8-15 configurable, "
            "16-17 tool (16 = tool 0)"
        )


def parse_controller_version(reply: object) -> tuple[int, ...] | None:
    """The software version in the dashboard's ``PolyscopeVersion`` reply, as numbers; None when there is none.

    ur-rtde's ``polyscopeVersion()`` returns the bare version; the dashboard itself answers with a banner.

    >>> parse_controller_version("5.11.1.108318"), parse_controller_version("URSoftware 3.14.3.1031232 (Jan 28 2021)")
    ((5, 11, 1, 108318), (3, 14, 3, 1031232))
    >>> parse_controller_version("could not understand: 'PolyscopeVersion'"), parse_controller_version(None)
    (None, None)
    """
    if not isinstance(reply, str):
        return None
    match = re.search(r"(?<![\d.])(\d+)\.(\d+)(?:\.(\d+))?(?:\.(\d+))?(?![\d.])", reply)
    if match is None:
        return None
    return tuple(int(part) for part in match.groups() if part is not None)


def controller_checks_reachability(version: Sequence[int] | None) -> bool:
    """Whether ur-rtde's control script has ``get_inverse_kin_has_solution`` on a controller of this version.

    PolyScope 5.10 and later on e-Series, 3.15 and later on CB3. ur-rtde keeps a version-tagged script line only
    for the controller's own major version, so no other major version (PolyScope X is 10.x) has it either; nor an
    unknown version.

    >>> [controller_checks_reachability(v) for v in [(5, 9, 4), (5, 10, 0), (3, 14, 3), (3, 15, 7), (10, 7), None]]
    [False, True, False, True, False, False]
    """
    if not version or len(version) < 2:
        return False
    since = IK_SOLUTION_CHECK_SINCE.get(int(version[0]))
    return since is not None and int(version[1]) >= since


def trapezoid_s(distance: float, speed: float, acceleration: float) -> float:
    """Duration (s) of a rest-to-rest move over ``distance`` with a trapezoidal speed profile (any one unit)."""
    if distance <= 0.0:
        return 0.0
    if speed * speed / acceleration >= distance:  # never reaches full speed
        return 2.0 * math.sqrt(distance / acceleration)
    return distance / speed + speed / acceleration


def joint_speed_for_tcp_speed(
    q_from: Sequence[float],
    q_to: Sequence[float],
    speed_mm_s: float,
    acceleration_mm_s2: float,
    lever_mm: float,
) -> tuple[float, float]:
    """Leading-joint speed and acceleration (rad/s, rad/s²) for a joint move whose TCP stays under ``speed_mm_s``.

    A joint move turns every joint in step: joint ``i`` turns at ``w_i = |Δq_i| / max|Δq|`` times the leading
    joint's speed ``ω``. A joint turning at ``ω_i`` moves the TCP at most ``ω_i·r_i``, ``r_i`` the TCP's
    distance from that joint's axis, and no ``r_i`` exceeds ``lever_mm`` (the arm's reach plus the tool's
    length). So the TCP moves at most ``ω·lever·Σw_i``, anywhere on the path, and ``ω = v / (lever·Σw_i)``
    keeps it under ``v``. Conservative: the contributions of the joints partly cancel and most joints sit
    closer than the reach, so the TCP usually moves slower than asked. The same for the acceleration. Capped at
    1.05 rad/s and 1.4 rad/s² (ur-rtde's defaults for joint moves).

    >>> w, a = joint_speed_for_tcp_speed([0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0.5], 300.0, 600.0, 1500.0)
    >>> round(w, 4), round(a, 4)
    (0.1333, 0.2667)
    """
    dq = np.abs(np.asarray(q_to, float) - np.asarray(q_from, float))
    lead = float(dq.max())
    weight = float(dq.sum() / lead) if lead > 1e-9 else 1.0
    omega = speed_mm_s / (lever_mm * weight)
    alpha = acceleration_mm_s2 / (lever_mm * weight)
    return min(omega, MAX_JOINT_SPEED_RAD_S), min(alpha, MAX_JOINT_ACCELERATION_RAD_S2)


def _vendor_class(module: str, name: str) -> type:
    return getattr(importlib.import_module(module), name)


# -- the session ---------------------------------------------------------------------------------------------------
class URSession:
    """One ur-rtde session with a UR controller: receive, control and IO interfaces and a dashboard client.

    ``control_cls``, ``receive_cls``, ``io_cls`` and ``dashboard_cls`` default to the ur-rtde classes, imported
    in :meth:`connect`; tests pass ``create_autospec`` fakes of them. ``clock`` and ``sleep`` drive every wait
    (fresh data, IO read-back, unlock retries), so tests never sleep for real. Poses and speeds are the
    project's (mm, 4x4); the conversion to ur-rtde's units happens inside.
    """

    def __init__(
        self,
        host: str,
        *,
        name: str | None = None,
        control_cls: Callable[..., Any] | None = None,
        receive_cls: Callable[..., Any] | None = None,
        io_cls: Callable[..., Any] | None = None,
        dashboard_cls: Callable[..., Any] | None = None,
        frequency_hz: float = -1.0,
        acceleration_mm_s2: float = 500.0,
        reach_mm: float = 1300.0,
        fresh_timeout_s: float = 0.5,
        io_timeout_s: float = 0.5,
        settle_s: float = 0.25,
        unlock_wait_s: float = 6.0,
        script_start_timeout_s: float = 5.0,
        in_use_retry_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.host = host
        self.name = name or f"ur@{host}"
        self._classes = {"control": control_cls, "receive": receive_cls, "io": io_cls, "dashboard": dashboard_cls}
        self.frequency_hz = float(frequency_hz)
        self.acceleration_mm_s2 = float(acceleration_mm_s2)
        self.reach_mm = float(reach_mm)
        self.fresh_timeout_s = float(fresh_timeout_s)
        self.io_timeout_s = float(io_timeout_s)
        self.settle_s = float(settle_s)
        self.unlock_wait_s = float(unlock_wait_s)
        self.script_start_timeout_s = float(script_start_timeout_s)
        self.in_use_retry_s = float(in_use_retry_s)
        self._clock, self._sleep = clock, sleep
        self._control: Any = None
        self._receive: Any = None
        self._io: Any = None
        self._dashboard: Any = None
        self.retired: list[Any] = []
        self.controller_version: str | None = None
        self.version_numbers: tuple[int, ...] | None = None
        self.ik_solution_check = False  # whether the controller's script answers getInverseKinematicsHasSolution
        self.tool: str | None = None
        self.T_flange_tcp = np.eye(4)

    # -- vendor calls ----------------------------------------------------------------------------------------------
    def _ur(self, iface: str, method: str, *args: Any, refused: np.ndarray | None = None) -> Any:
        """Call ur-rtde's ``method`` on one interface; its exceptions become the project's.

        ``ValueError`` (an argument out of range, checked client side) is a :class:`MotionRefused` for a motion
        (``refused`` is its target) and a :class:`DriverError` otherwise; ``RuntimeError`` (pybind11's
        translation of std::runtime_error and boost::system_error) is a :class:`DriverError`.
        """
        obj = getattr(self, f"_{iface}")
        if obj is None:
            raise ConnectionLost("not connected to the controller: connect() first", self.name)
        try:
            return getattr(obj, method)(*args)
        except ValueError as exc:
            if refused is not None:
                raise MotionRefused(f"ur-rtde refused the arguments of {method}: {exc}", self.name, refused) from exc
            raise DriverError(f"ur-rtde refused the arguments of {method}: {exc}", self.name) from exc
        except RuntimeError as exc:
            raise DriverError(f"{iface} interface: {method} failed: {exc}", self.name) from exc

    # -- lifecycle -------------------------------------------------------------------------------------------------
    def connect(self) -> dict:
        """Open the receive, control and IO interfaces and the dashboard; ``ConnectionLost`` with ur-rtde's reason.

        The receive interface comes first: it fails at once when nothing listens. The control interface's
        constructor uploads the control script and waits (up to 5 s) until it runs.
        """
        if self._control is not None:
            return self._info()
        classes = {
            "receive": self._classes["receive"] or _vendor_class("rtde_receive", "RTDEReceiveInterface"),
            "control": self._classes["control"] or _vendor_class("rtde_control", "RTDEControlInterface"),
            "io": self._classes["io"] or _vendor_class("rtde_io", "RTDEIOInterface"),
            "dashboard": self._classes["dashboard"] or _vendor_class("dashboard_client", "DashboardClient"),
        }
        try:
            if self._receive is None:
                self._receive = self._construct("receive", classes["receive"], self.host, self.frequency_hz)
            try:
                self._control = self._construct("control", classes["control"], self.host, self.frequency_hz)
            except ConnectionLost as exc:
                self._explain_refused_script(exc)
                raise
            self._io = self._construct("io", classes["io"], self.host)
            if self._dashboard is None:
                self._dashboard = self._construct("dashboard", classes["dashboard"], self.host)
                self._connect_dashboard()
            self._require_link()
            self._fresh()
            if not self._ur("control", "isProgramRunning"):
                raise DriverError(
                    "the control interface connected but its control script is not running (the controller may "
                    "refuse programs: check the pendant for a safety stop or local mode)",
                    self.name,
                )
            self._read_version()
            offset = self._ur("control", "getTCPOffset")
            self.T_flange_tcp = pose_from_ur(offset)
        except BaseException:
            self.close()
            raise
        return self._info()

    def _read_version(self) -> None:
        """Ask the dashboard for the controller's version and decide how targets are checked (module docstring)."""
        try:
            reply = self._dashboard.polyscopeVersion()
        except RuntimeError:
            reply = None
        self.version_numbers = parse_controller_version(reply)
        if self.version_numbers is not None:
            self.controller_version = ".".join(str(n) for n in self.version_numbers)
        else:
            self.controller_version = None if reply is None else str(reply)
        self.ik_solution_check = controller_checks_reachability(self.version_numbers) and hasattr(
            self._control, "getInverseKinematicsHasSolution"
        )

    def reachability_note(self) -> str | None:
        """Why the controller cannot tell whether a target is reachable, and what is checked instead; None if it can."""
        if self.ik_solution_check:
            return None
        if self.version_numbers is None:
            why = f"its version is unknown (the dashboard answered PolyscopeVersion with {self.controller_version!r})"
        elif not controller_checks_reachability(self.version_numbers):
            why = (
                f"PolyScope {self.controller_version} has no get_inverse_kin_has_solution (5.10 or later on e-Series, "
                "3.15 or later on CB3)"
            )
        else:
            why = "this ur-rtde has no getInverseKinematicsHasSolution"
        return (
            f"the controller cannot tell whether a target is reachable: {why}; targets are checked against the "
            f"safety limits instead (the controller's isPoseWithinSafetyLimits, the flange within {self.reach_mm:g} mm "
            f"of the base, joints within ±{JOINT_LIMIT_DEG:g}°)"
        )

    def _explain_refused_script(self, exc: ConnectionLost) -> None:
        """A control script that does not start because the robot is stopped: say so (``SafetyStop``)."""
        try:
            pstop = bool(self._receive.isProtectiveStopped())
            estop = bool(self._receive.isEmergencyStopped())
        except (RuntimeError, AttributeError):
            return
        if estop:
            raise SafetyStop(f"the robot is in an emergency stop: {ESTOP_HELP}", self.name, "emergency") from exc
        if pstop:
            raise SafetyStop(
                "the robot is in a protective stop, so the control script cannot start: clear its cause, then "
                "`cell robot unlock`",
                self.name,
                "protective",
            ) from exc

    def recover(self) -> dict:
        """``unlock`` for a robot the control interface cannot connect to (its script does not start in a stop).

        Connects the receive interface and the dashboard only, releases the protective stop as :meth:`unlock`
        does, then connects fully (which uploads the control script).
        """
        classes = {
            "receive": self._classes["receive"] or _vendor_class("rtde_receive", "RTDEReceiveInterface"),
            "dashboard": self._classes["dashboard"] or _vendor_class("dashboard_client", "DashboardClient"),
        }
        try:
            if self._receive is None:
                self._receive = self._construct("receive", classes["receive"], self.host, self.frequency_hz)
            if self._dashboard is None:
                self._dashboard = self._construct("dashboard", classes["dashboard"], self.host)
                self._connect_dashboard()
            done = self._release_stops()
            self.connect()
        except BaseException:
            self.close()
            raise
        done.append("connected and uploaded the control script")
        self._require_safe()
        info = self._info()
        del info["T_flange_tcp"]
        return {"done": done, "program_running": True, "controller": info}

    def _release_stops(self) -> list[str]:
        """Refuse an emergency stop or an arm that is not running; close the popup; unlock a protective stop."""
        self._fresh()
        done: list[str] = []
        mode = int(self._ur("receive", "getSafetyMode"))
        if self._ur("receive", "isEmergencyStopped") or mode in _SAFETY_EMERGENCY:
            raise SafetyStop(
                f"cannot unlock an emergency stop ({SAFETY_MODES.get(mode, mode)}) from here: {ESTOP_HELP}",
                self.name,
                "emergency",
            )
        robot_mode = int(self._ur("receive", "getRobotMode"))
        if robot_mode != ROBOT_MODE_RUNNING:
            raise DriverError(
                f"cannot unlock: the arm is not running (robot mode {ROBOT_MODES.get(robot_mode, robot_mode)}); "
                "power on and release the brakes at the pendant, then `cell robot unlock` again",
                self.name,
            )
        self._ur("dashboard", "closeSafetyPopup")
        done.append("closed the safety popup")
        if self._ur("receive", "isProtectiveStopped") or mode == 3:
            self._unlock_protective_stop()
            done.append("unlocked the protective stop")
        return done

    def _construct(self, iface: str, cls: Callable[..., Any], *args: Any) -> Any:
        """Construct one interface; a field still held by a session that just died ("in use") is retried."""
        deadline = self._clock() + self.in_use_retry_s
        while True:
            try:
                return cls(*args)
            except (RuntimeError, ValueError) as exc:
                if "in use" in str(exc).lower() and self._clock() < deadline:
                    self._sleep(0.2)
                    continue
                raise ConnectionLost(
                    f"cannot connect to the UR controller at {self.host} ({iface} interface): {exc}", self.name
                ) from exc

    def _connect_dashboard(self) -> None:
        try:
            self._dashboard.connect()
        except RuntimeError as exc:
            raise ConnectionLost(
                f"cannot connect to the dashboard server of {self.host} (port 29999): {exc}", self.name
            ) from exc

    def _info(self) -> dict:
        return {
            "controller_version": self.controller_version,
            "T_flange_tcp": self.T_flange_tcp.copy(),
            "reachability_check": self._reachability_check(),
            "reachability_note": self.reachability_note(),
        }

    def _reachability_check(self) -> str:
        return "inverse kinematics" if self.ik_solution_check else "safety limits"

    def close(self) -> None:
        """Disconnect every interface; safe to call twice.

        ur-rtde's control and receive ``disconnect()`` each wait 0.5 s, and their destructors disconnect (and wait)
        again, so the disconnected interfaces are kept in :attr:`retired`: the worker process ends with
        ``os._exit`` and skips those destructors (and ur-rtde's threads at interpreter shutdown).
        """
        for iface in ("control", "io", "receive", "dashboard"):
            obj = getattr(self, f"_{iface}")
            setattr(self, f"_{iface}", None)
            if obj is None:
                continue
            self.retired.append(obj)
            try:
                obj.disconnect()
            except (RuntimeError, ValueError) as exc:  # closing anyway
                log.warning("%s: %s interface: disconnect failed: %s", self.name, iface, exc)

    @property
    def connected(self) -> bool:
        return self._control is not None

    # -- state checks ----------------------------------------------------------------------------------------------
    def _require_link(self, control: bool = True) -> None:
        """Both RTDE connections up (ur-rtde's getters keep answering with old values after a drop)."""
        if self._receive is None or self._control is None:
            raise ConnectionLost("not connected to the controller: connect() first", self.name)
        receive_up = bool(self._ur("receive", "isConnected"))
        control_up = bool(self._ur("control", "isConnected")) if control else True
        if not (receive_up and control_up):
            down = [n for n, up in (("receive", receive_up), ("control", control_up)) if not up]
            raise ConnectionLost(
                f"the RTDE connection to the controller is down ({', '.join(down)} interface); the session is not "
                "reconnected in place: connect() again for a fresh one",
                self.name,
            )

    def _fresh(self) -> float:
        """Wait until the controller's timestamp advances (new data); return it. ``ConnectionLost`` if it does not."""
        t0 = self._ur("receive", "getTimestamp")
        deadline = self._clock() + self.fresh_timeout_s
        while True:
            self._sleep(0.001)
            t = self._ur("receive", "getTimestamp")
            if t != t0:
                return float(t)
            if self._clock() >= deadline:
                raise ConnectionLost(
                    f"no fresh data from the controller: its timestamp stayed at {t0:.3f} s for "
                    f"{self.fresh_timeout_s:g} s",
                    self.name,
                )

    def _require_safe(self) -> None:
        """No safety stop and the arm running; raises :class:`SafetyStop` / :class:`DriverError` naming the mode."""
        mode = int(self._ur("receive", "getSafetyMode"))
        mode_name = SAFETY_MODES.get(mode, str(mode))
        if self._ur("receive", "isEmergencyStopped") or mode in _SAFETY_EMERGENCY:
            raise SafetyStop(f"the robot is in an emergency stop ({mode_name}): {ESTOP_HELP}", self.name, "emergency")
        if self._ur("receive", "isProtectiveStopped") or mode in _SAFETY_PROTECTIVE:
            raise SafetyStop(
                f"the robot is in a protective stop ({mode_name}): find and remove the cause, then `cell robot unlock`",
                self.name,
                "protective",
            )
        if mode not in _SAFETY_OK:
            raise SafetyStop(
                f"the robot's safety system reports {mode_name}: check the pendant (it may need 'restart safety'), "
                "then `cell robot unlock`",
                self.name,
                "fault",
            )
        robot_mode = int(self._ur("receive", "getRobotMode"))
        if robot_mode != ROBOT_MODE_RUNNING:
            raise DriverError(
                f"the arm is not running (robot mode {ROBOT_MODES.get(robot_mode, robot_mode)}): power on and "
                "release the brakes at the pendant, then `cell robot unlock`",
                self.name,
            )

    def _require_program(self) -> None:
        if not self._ur("control", "isProgramRunning"):
            raise DriverError(SCRIPT_NOT_RUNNING, self.name)

    def _require_ready(self) -> None:
        self._require_link()
        self._fresh()
        self._require_safe()
        self._require_program()

    def _require_reachable(self, target: np.ndarray, pose: list[float]) -> None:
        """The controller's inverse kinematics where its script can tell (module docstring), else the reach; then
        the controller's safety limits."""
        if self.ik_solution_check:
            if not self._ur("control", "getInverseKinematicsHasSolution", pose, refused=target):
                raise MotionRefused(
                    "the controller finds no inverse kinematics solution for the target: out of reach",
                    self.name,
                    target,
                )
        else:
            flange = target @ np.linalg.inv(self.T_flange_tcp)
            distance = float(np.linalg.norm(flange[:3, 3]))
            if distance > self.reach_mm:
                which = f", PolyScope {self.controller_version}," if self.version_numbers else ""
                raise MotionRefused(
                    f"the target puts the flange {distance:.0f} mm from the robot's base, beyond the arm's reach of "
                    f"{self.reach_mm:g} mm (checked by the driver: the controller{which} cannot tell reachability)",
                    self.name,
                    target,
                )
        if hasattr(self._control, "isPoseWithinSafetyLimits"):
            if not self._ur("control", "isPoseWithinSafetyLimits", pose, refused=target):
                raise MotionRefused("the target is outside the robot's safety limits", self.name, target)

    def _require_joint_limits(self, q: np.ndarray, target: np.ndarray) -> None:
        """The joints of an inverse kinematics solution within ±360°."""
        beyond = [(i, math.degrees(v)) for i, v in enumerate(q) if abs(math.degrees(v)) > JOINT_LIMIT_DEG + 1e-6]
        if beyond:
            joint, deg = beyond[0]
            raise MotionRefused(
                f"the controller's solution for the target turns joint {joint} to {deg:.1f}°, beyond "
                f"±{JOINT_LIMIT_DEG:g}°",
                self.name,
                target,
            )

    def _target(self, T_base_tcp: np.ndarray, speed_mm_s: float) -> np.ndarray:
        T = np.asarray(T_base_tcp, dtype=float)
        if not is_rigid(T):
            raise MotionRefused("the target is not a 4x4 rigid transform", self.name, T if T.shape == (4, 4) else None)
        if not (math.isfinite(speed_mm_s) and speed_mm_s > 0.0):
            raise MotionRefused(f"speed {speed_mm_s} mm/s is not a positive number", self.name, T)
        return T

    def _actual_pose(self) -> np.ndarray:
        return pose_from_ur(self._ur("receive", "getActualTCPPose"))

    def _speed_scaling(self) -> float:
        """The controller's speed scaling (slider times safety scaling), at least 0.1 for timeout estimates."""
        try:
            scaling = float(self._receive.getSpeedScalingCombined())
        except (RuntimeError, ValueError, AttributeError):
            scaling = 1.0
        return max(scaling, 0.1) if math.isfinite(scaling) else 1.0

    # -- motion ----------------------------------------------------------------------------------------------------
    def plan(self, kind: str, T_base_tcp: np.ndarray, speed_mm_s: float) -> dict:
        """What a move would take: ``duration_s`` (at the current speed scaling), and for ``"joint"`` its speeds.

        Runs every check a move runs, so an impossible move fails here already. The parent derives its
        deadline for the move from ``duration_s``.
        """
        target = self._target(T_base_tcp, speed_mm_s)
        pose = pose_to_ur(target)
        self._require_ready()
        self._require_reachable(target, pose)
        scaling = self._speed_scaling()
        v, a = speed_mm_s / 1000.0, self.acceleration_mm_s2 / 1000.0
        if kind == "linear":
            d_mm, d_deg = pose_difference(self._actual_pose(), target)
            # moveL interpolates position and orientation together; a pure rotation runs at v, a in rad/s, rad/s²
            nominal = max(trapezoid_s(d_mm / 1000.0, v, a), trapezoid_s(math.radians(d_deg), v, a))
            return {
                "kind": kind,
                "distance_mm": d_mm,
                "rotation_deg": d_deg,
                "speed_scaling": scaling,
                "duration_s": nominal / scaling,
            }
        if kind == "joint":
            q0 = np.asarray(self._ur("receive", "getActualQ"), float)
            q1 = np.asarray(self._ur("control", "getInverseKinematics", pose, list(q0), refused=target), float)
            self._require_joint_limits(q1, target)
            lever = self.reach_mm + float(np.linalg.norm(self.T_flange_tcp[:3, 3]))
            omega, alpha = joint_speed_for_tcp_speed(q0, q1, speed_mm_s, self.acceleration_mm_s2, lever)
            lead = float(np.abs(q1 - q0).max())
            return {
                "kind": kind,
                "joint_distance_rad": lead,
                "joint_speed_rad_s": omega,
                "joint_acceleration_rad_s2": alpha,
                "speed_scaling": scaling,
                "duration_s": trapezoid_s(lead, omega, alpha) / scaling,
            }
        raise DriverError(f"unknown kind of move {kind!r} (linear, joint)", self.name)

    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float) -> dict:
        """``moveL`` to ``T_base_tcp`` at ``speed_mm_s``, blocking; returns the final error (mm, deg)."""
        target = self._target(T_base_tcp, speed_mm_s)
        pose = pose_to_ur(target)
        self._require_ready()
        self._require_reachable(target, pose)
        ok = self._ur(
            "control", "moveL", pose, speed_mm_s / 1000.0, self.acceleration_mm_s2 / 1000.0, False, refused=target
        )
        if not ok:
            self._diagnose("moveL", target)
        return self._check_reached("moveL", target)

    def move_joint(
        self,
        T_base_tcp: np.ndarray,
        speed_mm_s: float,
        joint_speed_rad_s: float | None = None,
        joint_acceleration_rad_s2: float | None = None,
    ) -> dict:
        """``moveJ_IK`` to ``T_base_tcp``, blocking, at the joint speed :func:`joint_speed_for_tcp_speed` gives.

        The parent passes the speeds from :meth:`plan` (so its deadline and the move agree); without them they
        are planned here.
        """
        target = self._target(T_base_tcp, speed_mm_s)
        pose = pose_to_ur(target)
        if joint_speed_rad_s is None or joint_acceleration_rad_s2 is None:
            planned = self.plan("joint", target, speed_mm_s)
            joint_speed_rad_s, joint_acceleration_rad_s2 = (
                planned["joint_speed_rad_s"],
                planned["joint_acceleration_rad_s2"],
            )
        else:
            self._require_ready()
            self._require_reachable(target, pose)
        omega = min(float(joint_speed_rad_s), MAX_JOINT_SPEED_RAD_S)
        alpha = min(float(joint_acceleration_rad_s2), MAX_JOINT_ACCELERATION_RAD_S2)
        ok = self._ur("control", "moveJ_IK", pose, omega, alpha, False, refused=target)
        if not ok:
            self._diagnose("moveJ_IK", target)
        return self._check_reached("moveJ_IK", target)

    def _diagnose(self, call: str, target: np.ndarray, window_s: float = 0.1) -> None:
        """Why a move returned False: always raises. Safety stop first, then a stopped script, else a refusal.

        The control interface saw the cause on its own connection; the receive interface may show it a few
        samples later, so fresh samples are read for up to ``window_s``.
        """
        deadline = self._clock() + window_s
        while True:
            self._require_link()
            self._fresh()
            self._require_safe()
            if not self._ur("control", "isProgramRunning"):
                raise MotionRefused(f"{call} failed: {SCRIPT_STOPPED_BY_MOVE}", self.name, target)
            if self._clock() >= deadline:
                raise MotionRefused(
                    f"{call} returned False: the controller did not complete the move (no safety stop, the control "
                    "script still runs)",
                    self.name,
                    target,
                )

    def _check_reached(self, call: str, target: np.ndarray) -> dict:
        """The TCP read back (fresh) within tolerance of the target, allowing ``settle_s`` to settle."""
        deadline = self._clock() + self.settle_s
        while True:
            self._require_link(control=False)
            self._fresh()
            d_mm, d_deg = pose_difference(target, self._actual_pose())
            if d_mm <= POSITION_TOLERANCE_MM and d_deg <= ROTATION_TOLERANCE_DEG:
                return {"error_mm": d_mm, "error_deg": d_deg}
            if self._clock() >= deadline:
                raise MotionRefused(
                    f"{call} reported success but the TCP is {d_mm:.2f} mm / {d_deg:.2f} deg from the target "
                    f"(tolerance {POSITION_TOLERANCE_MM:g} mm / {ROTATION_TOLERANCE_DEG:g} deg)",
                    self.name,
                    target,
                )

    def stop(self) -> None:
        """``stopL``: decelerate the tool to rest. Harmless when nothing moves."""
        if self._control is None:
            raise ConnectionLost("not connected to the controller: connect() first", self.name)
        if not self._ur("control", "isConnected"):
            raise ConnectionLost("the RTDE control connection is down: cannot send stopL", self.name)
        if self._ur("control", "stopL", STOP_DECELERATION_M_S2, False) is False:
            raise DriverError("the controller did not accept stopL", self.name)

    # -- state -----------------------------------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """The actual TCP pose (4x4, mm) from fresh data."""
        self._require_link(control=False)
        self._fresh()
        return self._actual_pose()

    def joints_deg(self) -> np.ndarray:
        """The actual joint positions (6, degrees) from fresh data, base to wrist 3."""
        self._require_link(control=False)
        self._fresh()
        return np.degrees(np.asarray(self._ur("receive", "getActualQ"), float))

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        """``setTcp`` (m, rotation vector), then check that ``getTCPOffset`` reports it."""
        T = np.asarray(T_flange_tcp, dtype=float)
        if not is_rigid(T):
            raise DriverError(f"the TCP of tool {name!r} is not a 4x4 rigid transform", self.name)
        self._require_ready()
        self._apply_tcp(name, T)

    def _apply_tcp(self, name: str, T: np.ndarray) -> None:
        offset = pose_to_ur(T)
        if not self._ur("control", "setTcp", offset):
            raise DriverError(f"the controller did not accept setTcp({np.round(offset, 5).tolist()})", self.name)
        reported = self._ur("control", "getTCPOffset")
        d_mm, d_deg = pose_difference(T, pose_from_ur(reported))
        if d_mm > TCP_OFFSET_TOLERANCE_MM or d_deg > TCP_OFFSET_TOLERANCE_DEG:
            raise DriverError(
                f"after setTcp({np.round(offset, 5).tolist()}) the controller reports the TCP offset "
                f"{np.round(reported, 5).tolist()} ({d_mm:.3f} mm / {d_deg:.3f} deg off)",
                self.name,
            )
        self.tool, self.T_flange_tcp = name, T.copy()

    # -- I/O -------------------------------------------------------------------------------------------------------
    def set_digital_output(self, channel: int, on: bool) -> None:
        """Set a digital output and wait until fresh data from the controller shows it (no ack in ur-rtde)."""
        method, index = output_channel(channel)
        on = bool(on)
        self._require_link(control=False)
        self._fresh()
        if self._io is None:
            raise ConnectionLost("not connected to the controller: connect() first", self.name)
        if not self._ur("io", method, index, on):
            raise DriverError(f"the IO interface did not send {method}({index}, {on})", self.name)
        t0 = self._ur("receive", "getTimestamp")
        fresh = False
        deadline = self._clock() + self.io_timeout_s
        while True:
            self._sleep(0.001)
            if self._ur("receive", "getTimestamp") != t0:
                fresh = True
                if bool(self._ur("receive", "getDigitalOutState", channel)) == on:
                    return
            if self._clock() >= deadline:
                break
        self._require_link(control=False)
        if not fresh:
            raise ConnectionLost(
                f"no fresh data from the controller for {self.io_timeout_s:g} s after {method}({index}, {on})",
                self.name,
            )
        raise DriverError(
            f"digital output {channel} ({method}({index})) did not turn {'on' if on else 'off'} within "
            f"{self.io_timeout_s:g} s: the IO interface has no acknowledgement; another RTDE client or a fieldbus "
            "may own the outputs",
            self.name,
        )

    def digital_output(self, channel: int) -> bool:
        """The level of a digital output (channels as :func:`output_channel`), from fresh data."""
        _check_channel(channel, "output")
        self._require_link(control=False)
        self._fresh()
        return bool(self._ur("receive", "getDigitalOutState", channel))

    def digital_input(self, channel: int) -> bool:
        """The level of a digital input (0-7 standard, 8-15 configurable, 16-17 tool), from fresh data."""
        _check_channel(channel, "input")
        self._require_link(control=False)
        self._fresh()
        return bool(self._ur("receive", "getDigitalInState", channel))

    # -- diagnostics -----------------------------------------------------------------------------------------------
    def status(self) -> dict:
        """The controller's modes as the receive interface reports them; answers also when the data is stale."""
        if self._receive is None or self._control is None:
            raise ConnectionLost("not connected to the controller: connect() first", self.name)
        receive_up = bool(self._ur("receive", "isConnected"))
        control_up = bool(self._ur("control", "isConnected"))
        try:
            self._fresh()
            fresh = True
        except ConnectionLost:
            fresh = False
        robot_mode = int(self._ur("receive", "getRobotMode"))
        safety_mode = int(self._ur("receive", "getSafetyMode"))
        runtime_state = int(self._ur("receive", "getRuntimeState"))
        return {
            "robot_mode": robot_mode,
            "robot_mode_name": ROBOT_MODES.get(robot_mode, str(robot_mode)),
            "safety_mode": safety_mode,
            "safety_mode_name": SAFETY_MODES.get(safety_mode, str(safety_mode)),
            "runtime_state": runtime_state,
            "runtime_state_name": RUNTIME_STATES.get(runtime_state, str(runtime_state)),
            "protective_stopped": bool(self._ur("receive", "isProtectiveStopped")),
            "emergency_stopped": bool(self._ur("receive", "isEmergencyStopped")),
            "program_running": bool(self._ur("control", "isProgramRunning")),
            "controller_timestamp_s": float(self._ur("receive", "getTimestamp")),
            "connected": receive_up and control_up,
            "fresh": fresh,
            "speed_scaling": self._speed_scaling(),
            "tool": self.tool,
            "reachability_check": self._reachability_check(),
        }

    def ping(self) -> dict:
        """Proof of life: one fresh sample from the controller; its version (from the dashboard) if known, and how
        targets are checked (``"inverse kinematics"`` or ``"safety limits"``)."""
        self._require_link()
        return {
            "controller_version": self.controller_version,
            "reachability_check": self._reachability_check(),
            "controller_timestamp_s": self._fresh(),
        }

    def unlock(self) -> dict:
        """The operator's recovery after a protective stop or a stopped script; returns what was done.

        Refuses (:class:`SafetyStop`, kind "emergency") while an emergency stop is active, and
        (:class:`DriverError`) while the arm is not powered with brakes released: those need the pendant.
        """
        self._require_link()
        done = self._release_stops()
        if not self._ur("control", "isProgramRunning"):
            if not self._ur("control", "reuploadScript"):
                raise DriverError("reuploadScript() failed: the control script was not uploaded", self.name)
            self._wait_for_program()
            done.append("uploaded the control script again")
            if self.tool is not None:  # the controller may have dropped the TCP with the old program
                self._apply_tcp(self.tool, self.T_flange_tcp)
                done.append(f"set the TCP of tool {self.tool!r} again")
        self._require_safe()
        return {"done": done, "program_running": True}

    def _unlock_protective_stop(self) -> None:
        """``unlockProtectiveStop``, retried while the controller refuses (it does for 5 s after the stop)."""
        deadline = self._clock() + self.unlock_wait_s
        while True:
            try:
                self._dashboard.unlockProtectiveStop()
                break
            except RuntimeError as exc:
                if self._clock() >= deadline:
                    raise SafetyStop(
                        f"the controller refused to unlock the protective stop for {self.unlock_wait_s:g} s: {exc} "
                        "(on an e-Series robot in local mode, unlock at the pendant)",
                        self.name,
                        "protective",
                    ) from exc
                self._sleep(0.5)
        deadline = self._clock() + 1.0
        while True:
            self._fresh()
            if not self._ur("receive", "isProtectiveStopped"):
                return
            if self._clock() >= deadline:
                raise SafetyStop(
                    "the dashboard accepted the unlock but the controller still reports a protective stop",
                    self.name,
                    "protective",
                )

    def _wait_for_program(self) -> None:
        """reuploadScript() returns before the script runs: wait until the controller reports it running."""
        deadline = self._clock() + self.script_start_timeout_s
        while not self._ur("control", "isProgramRunning"):
            if self._clock() >= deadline:
                raise DriverError(
                    f"the control script did not start within {self.script_start_timeout_s:g} s of reuploadScript(): "
                    "check the pendant (remote control mode, a safety stop, another program)",
                    self.name,
                )
            self._sleep(0.01)

    # -- requests --------------------------------------------------------------------------------------------------
    def handle(self, op: str, args: Sequence[Any]) -> Any:
        """Run one request of the parent (:data:`OPS`)."""
        method = OPS.get(op)
        if method is None:
            raise ProtocolError("unknown request", self.name, request=op, reply="")
        return getattr(self, method)(*args)


OPS: dict[str, str] = {
    "connect": "connect",
    "close": "close",
    "plan": "plan",
    "move_linear": "move_linear",
    "move_joint": "move_joint",
    "stop": "stop",
    "tcp_pose": "tcp_pose",
    "joints_deg": "joints_deg",
    "set_tool": "set_tool",
    "set_digital_output": "set_digital_output",
    "digital_output": "digital_output",
    "digital_input": "digital_input",
    "status": "status",
    "ping": "ping",
    "unlock": "unlock",
    "recover": "recover",
}


def error_reply(request_id: int, exc: BaseException) -> tuple:
    """``(id, "err", class name, message, fields)`` for an exception; the message without the device prefix."""
    fields: dict[str, Any] = {}
    message = str(exc)
    if isinstance(exc, DriverError):
        if exc.device and message.startswith(f"{exc.device}: "):
            message = message[len(exc.device) + 2 :]
        fields["device"] = exc.device
        if isinstance(exc, ProtocolError):
            fields["request"], fields["reply"] = exc.request, exc.reply
            suffix = f" (request {exc.request!r}, reply {exc.reply!r})"
            message = message.removesuffix(suffix)
        if isinstance(exc, MotionRefused):
            fields["pose"] = None if exc.pose is None else np.asarray(exc.pose, float)
        if isinstance(exc, SafetyStop):
            fields["kind"] = exc.kind
    else:
        fields["traceback"] = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return (request_id, "err", type(exc).__name__, message, fields)


def serve(conn: Any, host: str, options: dict | None = None) -> None:
    """The worker's main loop: read ``(id, op, args)`` from ``conn``, run it on a :class:`URSession`, reply.

    SIGINT, SIGTERM and SIGHUP are ignored (Ctrl-C, a hang-up and a supervisor's stop reach the whole process
    group or cgroup; the parent decides, and it needs this worker to stop the arm). Ends after ``close`` or
    when the parent goes away (end of file), closing the session.
    """
    try:
        for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(s, signal.SIG_IGN)
    except ValueError:  # not the main thread (tests run the loop in a thread)
        pass
    session = URSession(host, **(options or {}))
    try:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                break
            request_id, op, args = request
            try:
                reply: tuple = (request_id, "ok", session.handle(op, args))
            except Exception as exc:
                reply = error_reply(request_id, exc)
            try:
                conn.send(reply)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:  # a value that does not pickle: a bug here
                conn.send(
                    error_reply(request_id, DriverError(f"the reply to {op} cannot be sent: {exc}", session.name))
                )
            except (OSError, ValueError):
                break
            if op == "close":
                break
    finally:
        session.close()
        conn.close()
    if multiprocessing.parent_process() is not None:  # the worker process (not a test running the loop in a thread)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
