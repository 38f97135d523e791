"""An emulator of a Universal Robots controller as ur-rtde sees it: the dashboard server, RTDE, and the
control script ur-rtde uploads, for tests and air runs of ``drivers/ur.py``.

It speaks the real wire formats over TCP, so the unmodified ur-rtde package (``RTDEReceiveInterface``,
``RTDEControlInterface``, ``RTDEIOInterface``, ``DashboardClient``) connects to it as to a robot. It was
written from ``docs/protocols/ur_rtde.md`` (what the project found of ur-rtde 1.6.5 and the controller's
protocols) and from watching what ur-rtde sends; no UR or ur-rtde code is copied.

What it reproduces (the note's sections in brackets):

- the dashboard server (port 29999, one line each way [2]): the banner, ``PolyscopeVersion``, ``robotmode``,
  ``safetymode``, ``safetystatus``, ``programState``, ``running``, ``power on``/``power off``,
  ``brake release``, ``unlock protective stop`` (refused for ``unlock_delay_s`` after the stop, as the
  controller does for 5 s), ``close safety popup``, ``play``/``pause``/``stop``, ``is in remote control``,
  ``get serial number``, ``get robot model``, ``load``, ``get loaded program``, ``isProgramSaved``,
  ``restart safety``, ``popup``/``close popup``, ``addToLog``, ``quit``; ``stop`` answers ``Stopped`` also when
  nothing runs (ur-rtde requires it); the commands the version lacks (``is in remote control`` before 5.6,
  ``safetystatus`` on CB3 before 3.11) are not understood; in local control (``remote_control=False``, 5.6 and
  later) what changes the robot is refused and programs from the script ports are ignored;
- RTDE (port 30004 [3]): protocol versions 1 and 2, the controller version, output recipes at their own
  frequency (at most 500 Hz on e-Series, 125 Hz on CB3), input recipes with ids per connection, fields owned
  by one connection at a time (``IN_USE``, released when it disconnects), ``NOT_FOUND`` for unknown fields and
  for fields the version does not have, start and pause; the data a robot would send: joints, TCP pose and
  speed, digital I/O, robot, safety and runtime modes and their bits, the speed slider, payload, registers;
  inputs keep their last value;
- the script ports (30001-30003 [4.1]): a URScript program (``def name(): ... end``) replaces the running
  one. ur-rtde's control script is recognised and its register protocol emulated natively [4.2]: the command
  number in ``input_int_register_0`` (plus the register offset the script was given), arguments in the input
  double registers, ``output_int_register_0`` 1 = ready and 2 = done, results in the output registers. A
  command takes effect only if the uploaded script's branch for it calls the URScript function behind it:
  ur-rtde drops the lines a controller version lacks (``get_inverse_kin_has_solution`` before PolyScope
  5.10 / CB3 3.15), so on an older controller ``getInverseKinematicsHasSolution`` answers "done" without
  writing ``output_int_register_1``, and ur-rtde reads whatever the last command left there [4.4]. A script
  that calls a function the controller's version does not have fails to compile: it never runs [5];
- the arm [8]: UR10e or UR10 kinematics (the standard UR DH parameters, analytic inverse kinematics with its
  eight solutions), ``movej``/``movel`` with a trapezoidal profile at the commanded speed and acceleration
  (the duration times ``time_scale``, divided by the speed slider; 0 = instantaneous), a ``movel`` checked
  along its path (no inverse kinematics on the way, or a joint that would have to turn faster than it can
  near a singularity, stops the program where the arm got to), ``stopl``/``stopj``, ``set_tcp``,
  ``get_tcp_offset``, forward and inverse kinematics, ``is_within_safety_limits`` (reachable, joints within
  ±360°), ``protective_stop``; a protective stop or a ``stop`` freezes the arm where it is and stops the
  program;
- test hooks: :meth:`URController.protective_stop`, :meth:`~URController.emergency_stop` and
  :meth:`~URController.release_emergency_stop`, :meth:`~URController.reset`,
  :meth:`~URController.set_joints`, :meth:`~URController.set_input` and :meth:`~URController.wire_input`
  (an input that follows an output, like a vacuum sensor), :meth:`~URController.drop_connections`, and the
  records :attr:`~URController.commands`, :attr:`~URController.scripts`, :attr:`~URController.dashboard_log`,
  :attr:`~URController.messages`.

What it does not model: a URScript interpreter (a program that is not ur-rtde's control script runs only the
few statements of :data:`SIMPLE_STATEMENTS`, one a line), dynamics (forces, torques and currents are zeros),
safety planes, blending, servo/speed/force modes (accepted, without motion), the primary, secondary and
realtime state streams, the ExternalControl URCap, and timing better than a Python thread's (a few ms); the
note's section 9 lists what it assumes of a real controller.

Run it::

    python -m drivers.emulators.ur_controller                        # PolyScope 5.11 (UR10e) on 127.0.0.1
    python -m drivers.emulators.ur_controller --version 3.14.3 -v    # a CB3 (UR10), every message logged
    python -m drivers.emulators.ur_controller --host 127.0.0.7 --time-scale 0

ur-rtde's ports are fixed (29999, 30004, 30003; [1]), so two emulators need two addresses: Linux routes all
of 127.0.0.0/8 to the loopback interface. Other clients may use other ports (``--dashboard-port 0`` and so on
pick free ones). It prints ``listening on HOST (...)`` once bound and runs until
SIGINT or SIGTERM. In Python::

    with URController("127.0.0.7", time_scale=0.0) as robot:
        ...  # URRobot("127.0.0.7").connect()

Do not make ur-rtde's control or dashboard clients in the process that runs the emulator: their
constructors hold the GIL while they wait for the controller's answer.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import re
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.emulators.harness import serve

__all__ = [
    "HOME_Q",
    "MODELS",
    "URController",
    "Version",
    "forward_kinematics",
    "inverse_kinematics",
    "main",
    "matrix_from_pose",
    "pose_from_matrix",
]

_log = logging.getLogger(__name__)

DASHBOARD_PORT = 29999
RTDE_PORT = 30004
SCRIPT_PORTS = (30001, 30002, 30003)
SCRIPT_PORT_NAMES = ("primary", "secondary", "realtime")  # all three take programs; ur-rtde uses the realtime one
HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
JOINT_LIMIT_RAD = 2 * math.pi  # every UR joint turns ±360°
BANNER = "Connected: Universal Robots Dashboard Server"
SERIAL_NUMBER = "20205500001"
COMPILE_DELAY_S = 0.05  # from a received program to runtime state PLAYING
RECV_SIZE = 65536

# -- controller enumerations (RTDE guide) -----------------------------------------------------------------------------
POWER_OFF, POWER_ON, IDLE, RUNNING = 3, 4, 5, 7
ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
}
NORMAL, PROTECTIVE_STOP, ROBOT_EMERGENCY_STOP, FAULT = 1, 3, 7, 9
SAFETY_MODE_NAMES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
}
STOPPED, PLAYING, PAUSED = 1, 2, 4
RUNTIME_STATE_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
# safety_status_bits: which safety modes set which bit (bit 7 "emergency stopped" and bit 10 "stopped due to
# safety" summarise the others)
_SAFETY_BIT = {1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 6, 8: 8, 9: 9}


# -- versions --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, order=True)
class Version:
    """A controller software version: CB3 is 3.x, e-Series 5.x."""

    major: int
    minor: int
    bugfix: int = 0
    build: int = 0

    @classmethod
    def parse(cls, text: str) -> Version:
        """``"5.11.1.108318"``, ``"3.14.3"`` or ``"5.11"``; ``ValueError`` for anything else.

        >>> Version.parse("3.14.3"), str(Version.parse("5.11.1.108318"))
        (Version(major=3, minor=14, bugfix=3, build=0), '5.11.1.108318')
        """
        match = re.fullmatch(r"\s*(\d+)\.(\d+)(?:\.(\d+))?(?:\.(\d+))?\s*", text)
        if not match:
            raise ValueError(f"not a controller version: {text!r} (major.minor[.bugfix[.build]], e.g. 5.11.1)")
        return cls(*(int(g) if g else 0 for g in match.groups()))

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.bugfix}.{self.build}"

    @property
    def e_series(self) -> bool:
        return self.major >= 5

    def at_least(self, e_series: tuple[int, int] | None, cb3: tuple[int, int] | None) -> bool:
        """Whether this version is at least ``e_series`` (for 5.x and later) or ``cb3`` (for 3.x); None = never."""
        floor = e_series if self.e_series else cb3
        return floor is not None and (self.major, self.minor) >= floor


# URScript functions newer than the first versions: a script calling one on an older controller does not compile
SCRIPT_FUNCTIONS_SINCE: dict[str, tuple[tuple[int, int] | None, tuple[int, int] | None]] = {
    "get_inverse_kin_has_solution": ((5, 10), (3, 15)),
    "set_target_payload": ((5, 10), (3, 15)),
    "tool_contact": ((5, 4), None),
    "get_target_waypoint": ((5, 3), None),
    "freedrive_mode": ((5, 10), None),
}

# the dashboard's release dates, for the PolyscopeVersion reply
_RELEASE_DATE = {(5, 11): "Mar 22 2021", (5, 10): "Dec 15 2020", (3, 15): "Jun 23 2021", (3, 14): "Jan 28 2021"}


# -- kinematics ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Model:
    """An arm: its standard DH parameters (m) and the joints' top speeds (rad/s)."""

    name: str
    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    max_joint_speed: tuple[float, ...]

    def dh(self) -> list[tuple[float, float, float]]:
        """(d, a, alpha) of the six joints."""
        half = math.pi / 2
        return [
            (self.d1, 0.0, half),
            (0.0, self.a2, 0.0),
            (0.0, self.a3, 0.0),
            (self.d4, 0.0, half),
            (self.d5, 0.0, -half),
            (self.d6, 0.0, 0.0),
        ]


_FAST_WRIST = (2.094, 2.094, 3.142, 3.142, 3.142, 3.142)  # base and shoulder 120 deg/s, the others 180 deg/s
MODELS = {
    "UR10e": Model("UR10e", 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655, _FAST_WRIST),
    "UR10": Model("UR10", 0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922, _FAST_WRIST),
    "UR5e": Model("UR5e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996, (3.142,) * 6),
}


def _dh_matrix(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]]
    )


def forward_kinematics(q: Sequence[float], model: Model, upto: int = 6) -> np.ndarray:
    """The flange (``upto=6``, or the frame of joint ``upto``) in the base frame, 4x4, m."""
    T = np.eye(4)
    for theta, (d, a, alpha) in list(zip(q, model.dh(), strict=True))[:upto]:
        T = T @ _dh_matrix(float(theta), d, a, alpha)
    return T


def inverse_kinematics(T_base_flange: np.ndarray, model: Model, *, verify: bool = True) -> list[np.ndarray]:
    """Every joint solution (up to eight, each joint in (-π, π]) that puts the flange at ``T_base_flange`` (m).

    The closed form of the UR arms: the base joint from the wrist centre's direction (shoulder left or right),
    the wrist 2 joint from the flange's height in the base joint's plane (wrist up or down), wrist 3 from the
    orientation, then the planar shoulder-elbow-wrist 1 chain (elbow up or down). An empty list: out of reach.
    At a wrist singularity (wrist 2 at 0 or π) wrist 3 is chosen 0. ``verify`` checks each solution by forward
    kinematics (1 µm, 1 µrad); without it the caller checks the one it picks (:func:`reaches`).
    """
    T = np.asarray(T_base_flange, float)
    dh = model.dh()
    d4, d6, a2, a3 = model.d4, model.d6, model.a2, model.a3
    p05 = T @ np.array([0.0, 0.0, -d6, 1.0])
    radius = math.hypot(p05[0], p05[1])
    if radius < abs(d4):
        return []
    T_inv = np.linalg.inv(T)
    solutions = []
    for shoulder in (1.0, -1.0):
        q1 = math.atan2(p05[1], p05[0]) + shoulder * math.acos(d4 / radius) + math.pi / 2
        c1, s1 = math.cos(q1), math.sin(q1)
        cos5 = (T[0, 3] * s1 - T[1, 3] * c1 - d4) / d6
        if abs(cos5) > 1.0 + 1e-9:
            continue
        cos5 = max(-1.0, min(1.0, cos5))
        for wrist in (1.0, -1.0):
            q5 = wrist * math.acos(cos5)
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = 0.0
            else:
                x, y = T_inv[:3, 0], T_inv[:3, 1]
                q6 = math.atan2((-x[1] * s1 + y[1] * c1) / s5, (x[0] * s1 - y[0] * c1) / s5)
            T14 = (
                np.linalg.inv(_dh_matrix(q1, *dh[0]))
                @ T
                @ np.linalg.inv(_dh_matrix(q5, *dh[4]) @ _dh_matrix(q6, *dh[5]))
            )
            px, py = T14[0, 3], T14[1, 3]
            cos3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(cos3) > 1.0 + 1e-9:
                continue
            cos3 = max(-1.0, min(1.0, cos3))
            for elbow in (1.0, -1.0):
                q3 = elbow * math.acos(cos3)
                q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                q4 = math.atan2(T14[1, 0], T14[0, 0]) - q2 - q3
                q = np.array([q1, q2, q3, q4, q5, q6])
                solutions.append((q + math.pi) % (2 * math.pi) - math.pi)
    return [q for q in solutions if reaches(q, T, model)] if verify else solutions


def reaches(q: Sequence[float], T_base_flange: np.ndarray, model: Model) -> bool:
    """Whether joints ``q`` put the flange at ``T_base_flange`` (within 1e-6 in every element)."""
    return float(np.abs(forward_kinematics(q, model) - T_base_flange).max()) < 1e-6


def nearest_solution(solutions: Sequence[np.ndarray], q_near: Sequence[float]) -> np.ndarray | None:
    """The solution closest to ``q_near``, each joint shifted by whole turns to lie nearest ``q_near`` within ±2π."""
    near = np.asarray(q_near, float)
    best, best_d = None, math.inf
    for q in solutions:
        shifted = q + 2 * math.pi * np.round((near - q) / (2 * math.pi))
        shifted = np.where(shifted > JOINT_LIMIT_RAD, shifted - 2 * math.pi, shifted)
        shifted = np.where(shifted < -JOINT_LIMIT_RAD, shifted + 2 * math.pi, shifted)
        d = float(np.abs(shifted - near).max())
        if d < best_d:
            best, best_d = shifted, d
    return best


def matrix_from_pose(pose: Sequence[float]) -> np.ndarray:
    """``[x, y, z, rx, ry, rz]`` (m, rotation vector) as a 4x4 matrix."""
    p = np.asarray(pose, float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:]).as_matrix()
    T[:3, 3] = p[:3]
    return T


def pose_from_matrix(T: np.ndarray) -> list[float]:
    """A 4x4 matrix as ``[x, y, z, rx, ry, rz]`` (m, rotation vector)."""
    return [float(v) for v in T[:3, 3]] + [float(v) for v in Rotation.from_matrix(T[:3, :3]).as_rotvec()]


def _trapezoid(distance: float, speed: float, acceleration: float) -> tuple[float, Callable[[float], float]]:
    """Duration (s) of a rest-to-rest move over ``distance`` and its progress 0..1 as a function of time."""
    if distance <= 1e-12:
        return 0.0, lambda t: 1.0
    speed, acceleration = max(speed, 1e-6), max(acceleration, 1e-6)
    if speed * speed / acceleration >= distance:  # a triangle: never at full speed
        t_half = math.sqrt(distance / acceleration)

        def progress(t: float) -> float:
            if t <= t_half:
                return 0.5 * acceleration * t * t / distance
            r = max(0.0, 2 * t_half - t)
            return 1.0 - 0.5 * acceleration * r * r / distance

        return 2 * t_half, progress
    t_ramp = speed / acceleration
    duration = distance / speed + t_ramp

    def progress(t: float) -> float:
        if t <= t_ramp:
            return 0.5 * acceleration * t * t / distance
        if t <= duration - t_ramp:
            return (0.5 * speed * t_ramp + speed * (t - t_ramp)) / distance
        r = max(0.0, duration - t)
        return 1.0 - 0.5 * acceleration * r * r / distance

    return duration, progress


# -- RTDE fields -----------------------------------------------------------------------------------------------------
_FORMATS = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
_V6, _V3 = "VECTOR6D", "VECTOR3D"
OUTPUT_FIELDS: dict[str, str] = {
    "timestamp": "DOUBLE",
    **dict.fromkeys(
        [
            "target_q",
            "target_qd",
            "target_qdd",
            "target_current",
            "target_moment",
            "actual_q",
            "actual_qd",
            "actual_current",
            "actual_current_window",
            "joint_control_output",
            "actual_TCP_pose",
            "actual_TCP_speed",
            "actual_TCP_force",
            "target_TCP_pose",
            "target_TCP_speed",
            "joint_temperatures",
            "actual_joint_voltage",
            "ft_raw_wrench",
            "payload_inertia",
            "target_current_as_torque",
            "actual_current_as_torque",
        ],
        _V6,
    ),
    **dict.fromkeys(["actual_tool_accelerometer", "elbow_position", "elbow_velocity", "payload_cog"], _V3),
    **dict.fromkeys(["actual_digital_input_bits", "actual_digital_output_bits"], "UINT64"),
    **dict.fromkeys(["robot_mode", "safety_mode", "safety_status", "tool_output_voltage"], "INT32"),
    "joint_mode": "VECTOR6INT32",
    **dict.fromkeys(
        [
            "runtime_state",
            "robot_status_bits",
            "safety_status_bits",
            "analog_io_types",
            "euromap67_input_bits",
            "euromap67_output_bits",
            "tool_mode",
            "tool_analog_input_types",
            "output_bit_registers0_to_31",
            "output_bit_registers32_to_63",
            "input_bit_registers0_to_31",
            "input_bit_registers32_to_63",
            "script_control_line",
        ],
        "UINT32",
    ),
    **dict.fromkeys(["tool_output_mode", "tool_digital_output0_mode", "tool_digital_output1_mode"], "UINT8"),
    **dict.fromkeys(
        [
            "actual_execution_time",
            "speed_scaling",
            "target_speed_fraction",
            "actual_momentum",
            "actual_main_voltage",
            "actual_robot_voltage",
            "actual_robot_current",
            "standard_analog_input0",
            "standard_analog_input1",
            "standard_analog_output0",
            "standard_analog_output1",
            "io_current",
            "euromap67_24V_voltage",
            "euromap67_24V_current",
            "tool_analog_input0",
            "tool_analog_input1",
            "tool_output_current",
            "tool_temperature",
            "tcp_force_scalar",
            "payload",
            "joint_position_deviation_ratio",
            "collision_detection_ratio",
        ],
        "DOUBLE",
    ),
}
INPUT_FIELDS: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    **dict.fromkeys(
        [
            "standard_digital_output_mask",
            "standard_digital_output",
            "configurable_digital_output_mask",
            "configurable_digital_output",
            "tool_digital_output_mask",
            "tool_digital_output",
            "standard_analog_output_mask",
            "standard_analog_output_type",
        ],
        "UINT8",
    ),
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": _V6,
}
for _i in range(48):
    OUTPUT_FIELDS[f"output_int_register_{_i}"] = "INT32"
    OUTPUT_FIELDS[f"output_double_register_{_i}"] = "DOUBLE"
    INPUT_FIELDS[f"input_int_register_{_i}"] = "INT32"
    INPUT_FIELDS[f"input_double_register_{_i}"] = "DOUBLE"
for _i in range(64, 128):
    OUTPUT_FIELDS[f"output_bit_register_{_i}"] = "BOOL"
    INPUT_FIELDS[f"input_bit_register_{_i}"] = "BOOL"
for _name, _type in INPUT_FIELDS.items():  # an input can be read back in an output recipe
    OUTPUT_FIELDS.setdefault(_name, _type)

# fields younger than RTDE itself: (first e-Series version, first CB3 version or None)
FIELDS_SINCE: dict[str, tuple[tuple[int, int] | None, tuple[int, int] | None]] = {
    "ft_raw_wrench": ((5, 9), None),
    "payload": ((5, 5), (3, 11)),
    "payload_cog": ((5, 5), (3, 11)),
    "payload_inertia": ((5, 11), (3, 15)),
    "target_current_as_torque": ((5, 23), None),
    "actual_current_as_torque": ((5, 23), None),
    "script_control_line": ((5, 0), (3, 14)),
}
_UPPER_REGISTER = re.compile(r"(?:in|out)put_(?:int|double)_register_(\d+)")


def field_type(name: str, version: Version, output: bool) -> str | None:
    """The RTDE type of an output (or input) field on this controller version, None when it has no such field."""
    kind = (OUTPUT_FIELDS if output else INPUT_FIELDS).get(name)
    if kind is None:
        return None
    since = FIELDS_SINCE.get(name)
    if since is not None and not version.at_least(*since):
        return None
    register = _UPPER_REGISTER.fullmatch(name)
    if register and int(register.group(1)) >= 24 and not version.at_least((5, 3), (3, 9)):
        return None
    return kind


# -- RTDE packages ---------------------------------------------------------------------------------------------------
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")


def rtde_package(kind: int, payload: bytes = b"") -> bytes:
    """One RTDE package: ``uint16 size`` (header included), ``uint8 type``, the payload; big-endian."""
    return struct.pack(">HB", len(payload) + 3, kind) + payload


@dataclass
class _Recipe:
    recipe_id: int
    names: list[str]
    codec: struct.Struct
    period_s: float = 0.0
    next_s: float = 0.0
    getters: list[Callable[[dict], object]] = field(default_factory=list)


@dataclass
class _Program:
    """A program on the controller: its text, whether it is ur-rtde's control script, and what it may do."""

    name: str
    text: str
    control_script: bool
    float_offset: int = 0
    int_offset: int = 0
    branches: dict[int, str] = field(default_factory=dict)  # command -> the URScript of its branch
    realtime: frozenset[int] = frozenset()
    stopped: threading.Event = field(default_factory=threading.Event)

    def calls(self, cmd: int, function: str) -> bool:
        """Whether the branch for ``cmd`` calls the URScript ``function`` (outside comments and strings)."""
        return re.search(rf"\b{re.escape(function)}\s*\(", self.branches.get(cmd, "")) is not None


_STRING = re.compile(r'"[^"\n]*"')
_PROGRAM_START = re.compile(r"^(def|sec)\s+\w+\s*\(\s*\)\s*:", re.MULTILINE)
_PROGRAM_END = re.compile(r"^end[ \t]*\r?\n", re.MULTILINE)
_BRANCH = re.compile(r"^\s*(?:el)?if\s+cmd\s*==\s*(\d+)\s*:", re.MULTILINE)
_DEF = re.compile(r"^def\s+(\w+)\s*\(\s*\)\s*:\s*$", re.MULTILINE)


def _code_only(text: str) -> str:
    """URScript without comments and string literals."""
    lines = []
    for line in text.splitlines():
        line = _STRING.sub('""', line)
        lines.append(line.split("#", 1)[0])
    return "\n".join(lines)


def parse_program(text: str) -> _Program:
    """What the controller makes of a received program (``def name(): ... end``)."""
    match = _DEF.search(text)
    name = match.group(1) if match else "<unnamed>"
    code = _code_only(text)
    control = "rtde_cmd()" in code and "process_cmd" in code
    program = _Program(name, text, control)
    if not control:
        return program
    for attr, pattern in (
        ("float_offset", r"reg_offset_float\s*=\s*(\d+)"),
        ("int_offset", r"reg_offset_int\s*=\s*(\d+)"),
    ):
        found = re.search(pattern, code)
        setattr(program, attr, int(found.group(1)) if found else 0)
    start = code.find("def process_cmd")
    end = code.find("\n    end\n", start) if start >= 0 else -1
    body = code[start : end if end > 0 else len(code)]
    marks = list(_BRANCH.finditer(body))
    for mark, after in zip(marks, [*marks[1:], None], strict=True):
        program.branches[int(mark.group(1))] = body[mark.end() : after.start() if after else len(body)]
    loop = code[code.find("while keep_running") :] if "while keep_running" in code else ""
    first_if = re.search(r"if\s+((?:cmd\s*==\s*\d+\s*(?:or\s+)?)+):", loop)
    if first_if:
        program.realtime = frozenset(int(n) for n in re.findall(r"\d+", first_if.group(1)))
    return program


def compile_errors(text: str, version: Version) -> list[str]:
    """The URScript functions ``text`` calls that this controller version does not have."""
    code = _code_only(text)
    return [
        f"{function}() needs PolyScope {'.'.join(map(str, since[0])) if since[0] else '-'} / CB3 "
        f"{'.'.join(map(str, since[1])) if since[1] else '-'}"
        for function, since in SCRIPT_FUNCTIONS_SINCE.items()
        if re.search(rf"\b{function}\s*\(", code) and not version.at_least(*since)
    ]


# statements a program that is not ur-rtde's control script may hold, one a line (a usable-by-hand subset)
SIMPLE_STATEMENTS = (
    "set_standard_digital_out(n, b)",
    "set_configurable_digital_out(n, b)",
    "set_tool_digital_out(n, b)",
    "set_digital_out(n, b)",
    "write_output_integer_register(n, v)",
    "write_output_float_register(n, v)",
    "textmsg(...)",
    "sleep(s)",
    "sync()",
)


# -- the motion ------------------------------------------------------------------------------------------------------
class _Motion:
    """A move in time: joints and TCP as functions of the controller's clock; frozen while paused.

    ``at(u)`` gives (q, T_base_tcp) at the fraction ``u`` of the duration; a move that fails on the way ends at
    ``stop_at`` (a fraction of the duration) for the reason ``failure``.
    """

    def __init__(
        self,
        t0: float,
        duration_s: float,
        at: Callable[[float], tuple[np.ndarray, np.ndarray]],
        end: tuple[np.ndarray, np.ndarray],
        stop_at: float | None = None,
        failure: str | None = None,
    ) -> None:
        self.t0, self.duration_s, self._at, self.end = t0, duration_s, at, end
        self.stop_at, self.failure = stop_at, failure
        self.paused_since: float | None = None
        self.paused_total = 0.0

    def elapsed(self, now: float) -> float:
        if self.paused_since is not None:
            now = self.paused_since
        return max(0.0, now - self.t0 - self.paused_total)

    def limit_s(self) -> float:
        return self.duration_s if self.stop_at is None else self.duration_s * self.stop_at

    def done(self, now: float) -> bool:
        return self.elapsed(now) >= self.limit_s()

    def state(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """(q, T_base_tcp) at ``now``."""
        t = self.elapsed(now)
        if self.stop_at is None and t >= self.duration_s:
            return self.end
        if self.duration_s <= 0:
            return self._at(1.0)
        return self._at(min(t, self.limit_s()) / self.duration_s)


class _ProgramStopped(Exception):
    """The running program ended (stopped, replaced, a protective stop): its thread unwinds."""


class _ScriptError(Exception):
    """A runtime error of the program (no inverse kinematics, a singularity): the program stops."""


# -- the emulator ----------------------------------------------------------------------------------------------------
class URController:
    """One UR controller: dashboard server, RTDE server and script ports on ``host``, and the arm behind them.

    ``polyscope_version`` is the software version (``"5.11.1"``, CB3 ``"3.14.3"``; a missing build number
    becomes 0); ``model`` the arm (UR10e for e-Series, UR10 for CB3 by default, see :data:`MODELS`).
    ``time_scale`` multiplies every move's duration (0 = instantaneous); ``unlock_delay_s`` is how long the
    dashboard refuses to unlock a protective stop after it happened. ``remote_control`` is what
    ``is in remote control`` answers (ur-rtde refuses a robot in local control on 5.6 and later unless it
    talks to 127.0.0.1). The ports default to ur-rtde's fixed ones; 0 picks a free port (read
    :attr:`ports` after :meth:`start`) for clients other than ur-rtde. ``start_q`` are the joints at
    start-up (rad).

    The state tests read (:meth:`state`, :meth:`joints`, :meth:`tcp_pose`, :attr:`commands`,
    :attr:`scripts`, :attr:`dashboard_log`) is written under a lock by the server threads;
    :meth:`wait_until` waits for a condition on it.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        *,
        polyscope_version: str = "5.11.1.108318",
        model: str | None = None,
        time_scale: float = 1.0,
        unlock_delay_s: float = 5.0,
        remote_control: bool = True,
        dashboard_port: int = DASHBOARD_PORT,
        rtde_port: int = RTDE_PORT,
        script_ports: Sequence[int] = SCRIPT_PORTS,
        start_q: Sequence[float] = HOME_Q,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.version = Version.parse(polyscope_version)
        if self.version.major not in (3, 5):
            raise ValueError(f"PolyScope {self.version} is neither a CB3 (3.x) nor an e-Series (5.x) version")
        name = model or ("UR10e" if self.version.e_series else "UR10")
        if name not in MODELS:
            raise ValueError(f"unknown model {name!r}: {', '.join(MODELS)}")
        if time_scale < 0 or unlock_delay_s < 0:
            raise ValueError("time_scale and unlock_delay_s must be >= 0")
        if len(start_q) != 6:
            raise ValueError("start_q holds six joint positions (rad)")
        self.host = host
        self.model = MODELS[name]
        self.time_scale = float(time_scale)
        self.unlock_delay_s = float(unlock_delay_s)
        self.remote_control = bool(remote_control)
        self.frequency_hz = 500.0 if self.version.e_series else 125.0
        if len(script_ports) != 3:
            raise ValueError("script_ports are the primary, secondary and realtime ports")
        self.ports = {"dashboard": int(dashboard_port), "rtde": int(rtde_port)}
        self.ports.update({name: int(p) for name, p in zip(SCRIPT_PORT_NAMES, script_ports, strict=True)})
        self._clock = clock
        self._t0 = clock()
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._q = np.asarray(start_q, float).copy()
        self._motion: _Motion | None = None
        self.tcp_offset = [0.0] * 6
        self._rest_key: tuple | None = None  # the kinematics at rest, cached
        self._rest: tuple[np.ndarray, np.ndarray] = (self._q, np.eye(4))
        self._kinematics_key: tuple | None = None
        self._kinematics: dict = {}
        self.payload_kg, self.payload_cog = 0.0, [0.0, 0.0, 0.0]
        self.robot_mode, self.safety_mode = RUNNING, NORMAL
        self.runtime_state = STOPPED
        self.program: _Program | None = None
        self.loaded_program: str | None = None
        self.popup: str | None = None
        self._stopped_at: float | None = None  # when the last protective stop happened
        self.digital_outputs = 0  # bits 0-7 standard, 8-15 configurable, 16-17 tool
        self._inputs_set = 0
        self._wiring: dict[int, tuple[int, bool]] = {}  # input channel -> (output channel, inverted)
        self.speed_slider = 1.0
        self.inputs: dict[str, Any] = {}  # the RTDE input fields, as last written
        self.output_ints = [0] * 48
        self.output_doubles = [0.0] * 48
        self._owners: dict[str, int] = {}  # input field -> connection that owns it
        self.commands: list[dict] = []  # every script command executed, with its arguments
        self.scripts: list[str] = []  # every program received on a script port
        self.dashboard_log: list[tuple[str, str]] = []  # (request, reply)
        self.messages: list[str] = []  # textmsg and runtime errors, like the pendant's log
        self._listeners: dict[str, socket.socket] = {}
        self._clients: dict[int, socket.socket] = {}  # id -> an open connection of any server
        self._rtde_clients: set[int] = set()
        self._threads: list[threading.Thread] = []
        self._next_id = 0
        self._stopping = threading.Event()
        self._started = False

    # -- lifecycle ----------------------------------------------------------------------------------------------------
    def start(self) -> URController:
        """Bind every port and start serving. Returns self."""
        if self._started:
            raise RuntimeError("URController.start() called twice")
        self._started = True
        try:
            for name, port in self.ports.items():
                self._listeners[name] = _listen(self.host, port)
                self.ports[name] = self._listeners[name].getsockname()[1]
        except OSError:
            self.stop()
            raise
        self._spawn(self._accept_loop, "ur-accept")
        _log.info("UR controller %s (%s) on %s: %s", self.version, self.model.name, self.host, self.ports)
        return self

    def stop(self) -> None:
        """Close every socket, end the program and join the threads. Idempotent."""
        if self._stopping.is_set():
            return
        self._stopping.set()
        with self._lock:
            if self.program is not None:
                self.program.stopped.set()
            sockets = list(self._listeners.values()) + list(self._clients.values())
            self._notify()
        for sock in sockets:
            _close(sock)
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5.0)

    def __enter__(self) -> URController:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _spawn(self, target: Callable[..., None], name: str, *args: object) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads = [t for t in self._threads if t.is_alive()]
        self._threads.append(thread)
        thread.start()

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()

    def now(self) -> float:
        """The controller's clock: seconds since it started (RTDE ``timestamp``)."""
        return self._clock() - self._t0

    # -- what tests read ----------------------------------------------------------------------------------------------
    def joints(self) -> list[float]:
        """The joint positions now (rad)."""
        with self._lock:
            return [float(v) for v in self._state_now()[0]]

    def tcp_pose(self) -> list[float]:
        """The TCP now: ``[x, y, z, rx, ry, rz]`` (m, rotation vector), the active TCP offset applied."""
        with self._lock:
            return pose_from_matrix(self._state_now()[1])

    def state(self) -> dict:
        """A snapshot: joints, TCP, TCP offset, modes, program, I/O bits, whether the arm moves."""
        with self._lock:
            q, T = self._state_now()
            return {
                "q": [float(v) for v in q],
                "tcp": pose_from_matrix(T),
                "tcp_offset": list(self.tcp_offset),
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "runtime_state": self.runtime_state,
                "program": None if self.program is None else self.program.name,
                "control_script": self.program is not None and self.program.control_script,
                "digital_outputs": self.digital_outputs,
                "digital_inputs": self._input_bits(),
                "moving": self._motion is not None,
                "speed_slider": self.speed_slider,
                "version": str(self.version),
                "rtde_clients": len(self._rtde_clients),
            }

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        """Wait until ``predicate()`` holds (True) or ``timeout_s`` passes (False); rechecked on every change of
        modes, program, I/O, a command run or a move ended, and every 50 ms."""
        deadline = time.monotonic() + timeout_s  # wall time: the controller's clock may be a test's fake
        with self._changed:
            while not predicate():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, 0.05))
            return True

    # -- test hooks ---------------------------------------------------------------------------------------------------
    def protective_stop(self, reason: str = "protective stop (test hook)") -> None:
        """A protective stop: the arm stops where it is, the program stops, safety mode PROTECTIVE_STOP."""
        with self._lock:
            self._freeze()
            self.safety_mode = PROTECTIVE_STOP
            self._stopped_at = self._clock()
            self.popup = reason
            self._end_program(f"protective stop: {reason}")

    def emergency_stop(self) -> None:
        """The emergency stop button: the arm stops, loses power (POWER_OFF), the program stops."""
        with self._lock:
            self._freeze()
            self.safety_mode = ROBOT_EMERGENCY_STOP
            self.robot_mode = POWER_OFF
            self.popup = "emergency stop"
            self._end_program("emergency stop")

    def release_emergency_stop(self) -> None:
        """The operator releases the button: safety NORMAL, the arm still off (``power on``, ``brake release``)."""
        with self._lock:
            if self.safety_mode == ROBOT_EMERGENCY_STOP:
                self.safety_mode = NORMAL
            self._notify()

    def reset(self, q: Sequence[float] | None = None) -> None:
        """Whatever happened, a healthy robot: no stop, powered and brakes released, at rest (at ``q``, rad).

        The program keeps running if it runs; a stopped one stays stopped.
        """
        with self._lock:
            self._freeze()
            self.safety_mode, self.robot_mode = NORMAL, RUNNING
            self._stopped_at, self.popup = None, None
            if q is not None:
                self._q = np.asarray(q, float).copy()
            self._notify()

    def set_joints(self, q: Sequence[float]) -> None:
        """Put the arm at rest at ``q`` (rad), as if jogged there; refused while it moves."""
        with self._lock:
            if self._motion is not None:
                raise RuntimeError("the arm moves: set_joints() only at rest")
            self._q = np.asarray(q, float).reshape(6).copy()
            self._notify()

    def set_input(self, channel: int, value: bool) -> None:
        """Set digital input ``channel`` (0-7 standard, 8-15 configurable, 16-17 tool)."""
        _check_channel(channel)
        with self._lock:
            self._wiring.pop(channel, None)
            self._inputs_set = _with_bit(self._inputs_set, channel, value)
            self._notify()

    def wire_input(self, input_channel: int, output_channel: int, *, inverted: bool = False) -> None:
        """Make digital input ``input_channel`` follow output ``output_channel`` (a vacuum sensor on a valve)."""
        _check_channel(input_channel)
        _check_channel(output_channel)
        with self._lock:
            self._wiring[input_channel] = (output_channel, inverted)
            self._notify()

    def drop_connections(self) -> int:
        """Close every RTDE connection from the controller's side (a controller restart, a cable pulled).

        Returns how many were closed.
        """
        with self._lock:
            doomed = [self._clients[i] for i in self._rtde_clients if i in self._clients]
        for sock in doomed:
            _shutdown(sock)
        return len(doomed)

    # -- the arm ------------------------------------------------------------------------------------------------------
    def _state_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, T_base_tcp) now; a move that is over becomes the rest position."""
        motion = self._motion
        if motion is None:
            key = (self._q.tobytes(), tuple(self.tcp_offset))
            if key != self._rest_key:
                self._rest = (self._q, forward_kinematics(self._q, self.model) @ matrix_from_pose(self.tcp_offset))
                self._rest_key = key
            return self._rest
        now = self._clock()
        q, T = motion.state(now)
        if motion.done(now) and motion.paused_since is None:
            self._q, self._motion = np.asarray(q, float).copy(), None
            self._notify()
        return q, T

    def _freeze(self) -> None:
        """Stop the arm where it is now."""
        q, _ = self._state_now()
        self._q, self._motion = np.asarray(q, float).copy(), None

    def _tcp_matrix(self) -> np.ndarray:
        return matrix_from_pose(self.tcp_offset)

    def _solve(self, pose: Sequence[float], q_near: Sequence[float] | None = None) -> np.ndarray | None:
        """Inverse kinematics of a TCP pose with the active TCP, nearest ``q_near`` (the current joints)."""
        flange = matrix_from_pose(pose) @ np.linalg.inv(self._tcp_matrix())
        near = self._state_now()[0] if q_near is None else q_near
        return nearest_solution(inverse_kinematics(flange, self.model), near)

    def _duration(self, nominal_s: float) -> float:
        return nominal_s * self.time_scale / max(self.speed_slider, 0.01)

    def _plan_movej(self, q_target: np.ndarray, v: float, a: float) -> _Motion:
        q0 = self._state_now()[0].copy()
        dq = q_target - q0
        nominal, progress = _trapezoid(float(np.abs(dq).max()), v, a)
        duration = self._duration(nominal)
        tcp = self._tcp_matrix()

        def at(u: float) -> tuple[np.ndarray, np.ndarray]:
            q = q0 + dq * progress(u * nominal)
            return q, forward_kinematics(q, self.model) @ tcp

        end_q = q_target.copy()
        return _Motion(self._clock(), duration, at, (end_q, forward_kinematics(end_q, self.model) @ tcp))

    def _plan_movel(self, pose: Sequence[float], v: float, a: float) -> _Motion:
        """A straight line of the TCP, its orientation turning along; the joints follow by inverse kinematics.

        The path is checked every 5 mm / 0.6°: where no solution continues the last one, or a joint would have to
        turn more than 1.5 times its top speed at the planned pace (near a singularity), the arm stops and the
        program with it (:attr:`_Motion.failure`). A rotation runs at ``v``, ``a`` read as rad/s, rad/s².
        """
        q0, T0 = self._state_now()
        q0 = q0.copy()
        T1 = matrix_from_pose(pose)
        distance = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        r0 = Rotation.from_matrix(T0[:3, :3])
        turn = r0.inv() * Rotation.from_matrix(T1[:3, :3])
        angle = float(turn.magnitude())
        nominal, progress = max(_trapezoid(distance, v, a), _trapezoid(angle, v, a), key=lambda plan: plan[0])
        rotvec, p0, dp = turn.as_rotvec(), T0[:3, 3].copy(), T1[:3, 3] - T0[:3, 3]
        untool = np.linalg.inv(self._tcp_matrix())

        def pose_at(s: float) -> np.ndarray:
            T = np.eye(4)
            T[:3, :3] = (r0 * Rotation.from_rotvec(rotvec * s)).as_matrix()
            T[:3, 3] = p0 + dp * s
            return T

        steps = max(2, min(1000, int(max(distance / 0.005, angle / 0.01)) + 1))
        samples = np.linspace(0.0, 1.0, steps + 1)
        limits = 1.5 * np.asarray(self.model.max_joint_speed)
        qs, failure = [q0], None
        for s_prev, s in itertools.pairwise(samples):
            flange = pose_at(s) @ untool
            q = nearest_solution(inverse_kinematics(flange, self.model, verify=False), qs[-1])
            if q is not None and not reaches(q, flange, self.model):
                q = nearest_solution(inverse_kinematics(flange, self.model), qs[-1])
            if q is None:
                failure = "movel: no inverse kinematics solution on the way"
                break
            if np.any(np.abs(q - qs[-1]) / ((s - s_prev) * max(nominal, 1e-6)) > limits):
                failure = "movel: a joint would exceed its speed limit near a singularity"
                break
            qs.append(q)
        q_path, s_path = np.array(qs), samples[: len(qs)]
        s_end = float(s_path[-1])

        def at(u: float) -> tuple[np.ndarray, np.ndarray]:
            s = min(progress(u * nominal), s_end)
            return np.array([np.interp(s, s_path, q_path[:, j]) for j in range(6)]), pose_at(s)

        duration = self._duration(nominal)
        if failure is None:
            return _Motion(self._clock(), duration, at, (q_path[-1], T1))
        # the arm follows the path up to the last good point, where the program stops: when does it get there?
        lo, hi = 0.0, 1.0
        for _ in range(40):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if progress(mid * nominal) < s_end else (lo, mid)
        return _Motion(self._clock(), duration, at, at(hi), stop_at=hi, failure=failure)

    # -- program lifecycle --------------------------------------------------------------------------------------------
    def _end_program(self, why: str) -> None:
        """Stop the running program (if any): runtime state STOPPED. Caller holds the lock."""
        program = self.program
        if program is not None and not program.stopped.is_set():
            program.stopped.set()
            self.messages.append(f"program {program.name} stopped: {why}")
            _log.info("program %s stopped: %s", program.name, why)
        self.runtime_state = STOPPED
        self._notify()

    def _receive_program(self, text: str) -> None:
        """A program from a script port replaces the running one (if it compiles and the arm may run it)."""
        with self._lock:
            self.scripts.append(text)
            program = parse_program(text)
            if self._local_control():
                self.messages.append(f"program {program.name} ignored: the robot is in local control")
                return
            errors = compile_errors(text, self.version)
            self._freeze()
            self._end_program(f"replaced by {program.name}")
            self.program = None
            if errors:
                self.messages.append(f"compile error in {program.name}: {'; '.join(errors)}")
                _log.warning("program %s does not compile on %s: %s", program.name, self.version, errors)
                return
            if self.safety_mode != NORMAL or self.robot_mode != RUNNING:
                self.messages.append(
                    f"program {program.name} not started: robot {ROBOT_MODE_NAMES.get(self.robot_mode)}, "
                    f"safety {SAFETY_MODE_NAMES.get(self.safety_mode)}"
                )
                return
            self.program = program
        self._spawn(self._run_program, f"ur-program:{program.name}", program)

    def _run_program(self, program: _Program) -> None:
        if program.stopped.wait(COMPILE_DELAY_S):
            return
        with self._lock:
            if program.stopped.is_set() or self.program is not program:
                return
            self.runtime_state = PLAYING
            self._notify()
        _log.info("program %s running (%s)", program.name, "ur-rtde control script" if program.control_script else "")
        try:
            if program.control_script:
                self._control_loop(program)
            else:
                self._simple_program(program)
            reason = "it ended"
        except _ProgramStopped:
            return
        except _ScriptError as exc:
            reason = f"runtime error: {exc}"
            with self._lock:
                self.popup = str(exc)
        with self._lock:
            if self.program is program:
                self._end_program(reason)

    def _check_running(self, program: _Program) -> None:
        """Raise :class:`_ProgramStopped` once the program no longer runs; wait while it is paused."""
        while True:
            if program.stopped.is_set() or self._stopping.is_set():
                raise _ProgramStopped
            if self.runtime_state != PAUSED:
                return
            program.stopped.wait(0.01)

    def _sync(self, program: _Program) -> None:
        """URScript ``sync()``: one controller cycle."""
        program.stopped.wait(1.0 / self.frequency_hz)
        self._check_running(program)

    # -- ur-rtde's control script -------------------------------------------------------------------------------------
    def _in_int(self, program: _Program, index: int) -> int:
        return int(self.inputs.get(f"input_int_register_{index + program.int_offset}", 0))

    def _in_double(self, program: _Program, index: int) -> float:
        return float(self.inputs.get(f"input_double_register_{index + program.float_offset}", 0.0))

    def _in_doubles(self, program: _Program, first: int, n: int = 6) -> list[float]:
        return [self._in_double(program, first + i) for i in range(n)]

    def _out_int(self, program: _Program, index: int, value: int) -> None:
        with self._lock:
            self.output_ints[index + program.int_offset] = int(value)

    def _out_doubles(self, program: _Program, first: int, values: Sequence[float]) -> None:
        with self._lock:
            for i, value in enumerate(values):
                self.output_doubles[first + i + program.float_offset] = float(value)

    def _control_loop(self, program: _Program) -> None:
        """The main loop of ur-rtde's control script: 1 = ready, run a command once, 2 = done (note 4.2)."""
        self._out_int(program, 2, 0)
        self._out_int(program, 0, 1)
        executing = False
        while True:
            self._check_running(program)
            cmd = self._in_int(program, 0)
            if cmd in program.realtime:
                self._command(program, cmd)
                self._out_int(program, 0, 1)
            elif cmd == 0:
                executing = False
                self._out_int(program, 0, 1)
            elif not executing:
                executing = True
                if not self._command(program, cmd):
                    return
            self._sync(program)

    def _record(self, name: str, **args: object) -> None:
        with self._lock:
            self.commands.append({"cmd": name, "t": self.now(), **args})
            self._notify()
        _log.debug("script command %s %s", name, args)

    def _command(self, program: _Program, cmd: int) -> bool:
        """Run one command of the script's ``process_cmd``; False for "stop script" (255)."""
        if cmd == 255:
            self._record("stop_script")
            return False
        handler = _COMMANDS.get(cmd)
        if handler is None or cmd not in program.branches:
            self._record(f"cmd {cmd}", implemented=False)
        else:
            name, function, run = handler
            if function is None or program.calls(cmd, function):
                run(self, program)
            else:  # ur-rtde left the branch empty for this version: done, nothing written
                self._record(name, implemented=False)
        if cmd not in program.realtime:
            self._check_running(program)
            self._out_int(program, 0, 2)
        return True

    def _wait_motion(self, program: _Program, motion: _Motion) -> None:
        """A blocking move: until it is over; a move that fails on the way stops the program there."""
        while True:
            with self._lock:
                if self._motion is not motion:  # frozen by a stop: the program ends or ended
                    break
                if motion.done(self._clock()) and motion.paused_since is None:
                    self._state_now()
                    break
            program.stopped.wait(0.005)
            self._check_running(program)
        self._check_running(program)
        if motion.failure:
            raise _ScriptError(motion.failure)

    def _start_motion(self, motion: _Motion, record: dict) -> _Motion:
        with self._lock:
            self._freeze()
            self._motion = motion
            self.commands.append(record | {"t": self.now(), "duration_s": motion.duration_s})
            self._notify()
        return motion

    def _cmd_movej(self, program: _Program) -> None:
        q = np.asarray(self._in_doubles(program, 0), float)
        v, a = self._in_double(program, 6), self._in_double(program, 7)
        motion = self._plan_movej(q, v, a)
        self._start_motion(motion, {"cmd": "movej", "q": q.tolist(), "v": v, "a": a})
        self._wait_motion(program, motion)

    def _cmd_movej_ik(self, program: _Program) -> None:
        pose = self._in_doubles(program, 0)
        v, a = self._in_double(program, 6), self._in_double(program, 7)
        with self._lock:
            q = self._solve(pose)
        if q is None:
            self._record("movej_ik", pose=pose, v=v, a=a, error="no inverse kinematics solution")
            raise _ScriptError(f"get_inverse_kin(p{[round(x, 4) for x in pose]}): no solution")
        motion = self._plan_movej(q, v, a)
        self._start_motion(motion, {"cmd": "movej_ik", "pose": pose, "q": q.tolist(), "v": v, "a": a})
        self._wait_motion(program, motion)

    def _cmd_movel(self, program: _Program, from_joints: bool = False) -> None:
        values = self._in_doubles(program, 0)
        v, a = self._in_double(program, 6), self._in_double(program, 7)
        with self._lock:
            if from_joints:
                pose = pose_from_matrix(forward_kinematics(values, self.model) @ self._tcp_matrix())
            else:
                pose = values
            if self._solve(pose) is None:
                self._record("movel", pose=pose, v=v, a=a, error="unreachable")
                raise _ScriptError(f"movel(p{[round(x, 4) for x in pose]}): no inverse kinematics solution")
            motion = self._plan_movel(pose, v, a)
        self._start_motion(motion, {"cmd": "movel_fk" if from_joints else "movel", "pose": pose, "v": v, "a": a})
        self._wait_motion(program, motion)

    def _cmd_stop(self, program: _Program, name: str) -> None:
        with self._lock:
            self._freeze()
            self._record(name, a=self._in_double(program, 0))
            self._notify()

    def _cmd_set_tcp(self, program: _Program) -> None:
        pose = self._in_doubles(program, 0)
        with self._lock:
            self._freeze()
            self.tcp_offset = pose
            self._record("set_tcp", pose=pose)
            self._notify()

    def _cmd_get_tcp_offset(self, program: _Program) -> None:
        self._out_doubles(program, 0, self.tcp_offset)
        self._record("get_tcp_offset")

    def _cmd_inverse_kin(self, program: _Program, with_args: bool) -> None:
        pose = self._in_doubles(program, 0)
        q_near = self._in_doubles(program, 6) if with_args else None
        with self._lock:
            q = self._solve(pose, q_near)
        self._record("get_inverse_kin", pose=pose, qnear=q_near, solved=q is not None)
        if q is None:
            raise _ScriptError(f"get_inverse_kin(p{[round(x, 4) for x in pose]}): no solution")
        self._out_doubles(program, 0, q)

    def _cmd_has_solution(self, program: _Program, with_args: bool) -> None:
        pose = self._in_doubles(program, 0)
        q_near = self._in_doubles(program, 6) if with_args else None
        with self._lock:
            found = self._solve(pose, q_near) is not None
        self._out_int(program, 1, 1 if found else 0)
        self._record("get_inverse_kin_has_solution", pose=pose, result=found)

    def _cmd_pose_safety(self, program: _Program) -> None:
        pose = self._in_doubles(program, 0)
        with self._lock:
            q = self._solve(pose)
        ok = q is not None and bool(np.all(np.abs(q) <= JOINT_LIMIT_RAD))
        self._out_int(program, 1, 1 if ok else 0)
        self._record("is_within_safety_limits", pose=pose, result=ok)

    def _cmd_joints_safety(self, program: _Program) -> None:
        q = self._in_doubles(program, 0)
        ok = bool(np.all(np.abs(q) <= JOINT_LIMIT_RAD))
        self._out_int(program, 1, 1 if ok else 0)
        self._record("is_within_safety_limits", q=q, result=ok)

    def _cmd_forward_kin(self, program: _Program, with_args: bool) -> None:
        with self._lock:
            if with_args:
                q, tcp = self._in_doubles(program, 0), matrix_from_pose(self._in_doubles(program, 6))
            else:
                q, tcp = self._state_now()[0], self._tcp_matrix()
            pose = pose_from_matrix(forward_kinematics(q, self.model) @ tcp)
        self._out_doubles(program, 0, pose)
        self._record("get_forward_kin")

    def _cmd_pose_trans(self, program: _Program) -> None:
        T = matrix_from_pose(self._in_doubles(program, 0)) @ matrix_from_pose(self._in_doubles(program, 6))
        self._out_doubles(program, 0, pose_from_matrix(T))
        self._record("pose_trans")

    def _cmd_is_steady(self, program: _Program) -> None:
        with self._lock:
            self._state_now()
            steady = self._motion is None
        self._out_int(program, 1, 1 if steady else 0)
        self._record("is_steady", result=steady)

    def _cmd_protective_stop(self, program: _Program) -> None:
        self._record("protective_stop")
        self.protective_stop("protective_stop() called by the program")

    def _cmd_set_payload(self, program: _Program) -> None:
        mass, cog = self._in_double(program, 0), self._in_doubles(program, 1, 3)
        with self._lock:
            self.payload_kg = mass
            if any(cog):
                self.payload_cog = cog
        self._record("set_payload", mass=mass, cog=cog)

    def _cmd_flange_pose(self, program: _Program) -> None:
        with self._lock:
            pose = pose_from_matrix(forward_kinematics(self._state_now()[0], self.model))
        self._out_doubles(program, 0, pose)

    # -- other programs -----------------------------------------------------------------------------------------------
    def _simple_program(self, program: _Program) -> None:
        """A program that is not ur-rtde's control script: the statements of :data:`SIMPLE_STATEMENTS`, in order."""
        lines = [line.strip() for line in _code_only(program.text).splitlines()]
        for line in lines:
            if not line or line.startswith("def ") or line == "end":
                continue
            self._check_running(program)
            self._simple_statement(program, line)

    def _simple_statement(self, program: _Program, line: str) -> None:
        try:
            self._run_statement(program, line)
        except (ValueError, IndexError) as exc:
            raise _ScriptError(f"not understood by the emulator: {line!r} ({exc})") from exc

    def _run_statement(self, program: _Program, line: str) -> None:
        match = re.fullmatch(r"(\w+)\((.*)\)", line)
        if not match:
            raise ValueError("not a call")
        name, raw = match.groups()
        args = [a.strip() for a in raw.split(",")] if raw.strip() else []
        offsets = {"set_standard_digital_out": 0, "set_digital_out": 0, "set_configurable_digital_out": 8}
        offsets["set_tool_digital_out"] = 16
        if name in offsets and len(args) == 2:
            channel = int(args[0]) + offsets[name]
            with self._lock:
                self.digital_outputs = _with_bit(self.digital_outputs, channel, args[1] == "True")
                self._notify()
        elif name == "write_output_integer_register" and len(args) == 2:
            with self._lock:
                self.output_ints[int(args[0])] = int(args[1])
        elif name == "write_output_float_register" and len(args) == 2:
            with self._lock:
                self.output_doubles[int(args[0])] = float(args[1])
        elif name == "textmsg":
            with self._lock:
                self.messages.append(raw)
        elif name == "sleep" and len(args) == 1:
            deadline = self._clock() + float(args[0])
            while self._clock() < deadline:
                self._sync(program)
        elif name == "sync" and not args:
            self._sync(program)
        else:
            raise ValueError(f"not one of {', '.join(SIMPLE_STATEMENTS)}")

    # -- servers ------------------------------------------------------------------------------------------------------
    def _accept_loop(self) -> None:
        listeners = {sock: name for name, sock in self._listeners.items()}
        while not self._stopping.is_set():
            try:
                ready, _, _ = select.select(list(listeners), [], [], 0.1)
            except (OSError, ValueError):
                return
            for sock in ready:
                try:
                    client, peer = sock.accept()
                except OSError:
                    continue
                name = listeners[sock]
                client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                with self._lock:
                    self._next_id += 1
                    conn_id = self._next_id
                    self._clients[conn_id] = client
                    if name == "rtde":
                        self._rtde_clients.add(conn_id)
                _log.debug("%s client %s connected (%s)", name, peer, conn_id)
                serve_client = {"dashboard": self._dashboard_client, "rtde": self._rtde_client}.get(
                    name, self._script_client
                )
                self._spawn(self._client_thread, f"ur-{name}:{conn_id}", serve_client, conn_id, client)

    def _client_thread(
        self, serve_client: Callable[[int, socket.socket], None], conn_id: int, sock: socket.socket
    ) -> None:
        try:
            serve_client(conn_id, sock)
        except OSError as exc:
            _log.debug("connection %s: %s", conn_id, exc)
        finally:
            with self._lock:
                self._clients.pop(conn_id, None)
                self._rtde_clients.discard(conn_id)
                for name in [n for n, owner in self._owners.items() if owner == conn_id]:
                    del self._owners[name]
                self._notify()
            _close(sock)

    # -- the dashboard server -----------------------------------------------------------------------------------------
    def _dashboard_client(self, conn_id: int, sock: socket.socket) -> None:
        sock.sendall(BANNER.encode() + b"\n")
        buffer = b""
        while not self._stopping.is_set():
            data = sock.recv(4096)
            if not data:
                return
            buffer += data
            while b"\n" in buffer:
                raw, buffer = buffer.split(b"\n", 1)
                request = raw.decode(errors="replace").strip()
                reply, close = self._dashboard(request)
                with self._lock:
                    self.dashboard_log.append((request, reply))
                _log.debug("dashboard %r -> %r", request, reply)
                sock.sendall(reply.encode() + b"\n")
                if close:
                    return

    def _dashboard(self, request: str) -> tuple[str, bool]:
        """The reply to one dashboard request, and whether the server then closes the connection."""
        command, _, argument = request.partition(" ")
        lowered = request.lower()
        with self._lock:
            if lowered == "quit":
                return "Disconnected", True
            if self._local_control() and lowered in _NEEDS_REMOTE_CONTROL:
                return (
                    "Command is not allowed due to safety reasons. Please switch robot to Remote Control mode.",
                    False,
                )
            handler = _DASHBOARD_COMMANDS.get(lowered)
            if handler is not None:
                reply = handler(self)
            elif command in _DASHBOARD_WITH_ARGUMENT:
                reply = _DASHBOARD_WITH_ARGUMENT[command](self, argument)
            else:
                reply = None
            self._notify()
        return (f"could not understand: '{request}'" if reply is None else reply), False

    # the dashboard's commands, one method each: the reply, or None for a command this version does not have
    def _db_version(self) -> str:
        v = self.version
        date = _RELEASE_DATE.get((v.major, v.minor), "Jan 01 2021")
        return f"URSoftware {v.major}.{v.minor}.{v.bugfix}.{v.build} ({date})"

    def _db_robot_mode(self) -> str:
        return f"Robotmode: {ROBOT_MODE_NAMES.get(self.robot_mode, 'UNKNOWN')}"

    def _db_safety_mode(self) -> str:
        return f"Safetymode: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}"

    def _db_safety_status(self) -> str | None:
        if not self.version.at_least((5, 0), (3, 11)):
            return None
        return f"Safetystatus: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}"

    def _db_program_state(self) -> str:
        name = self.program.name if self.program is not None else (self.loaded_program or "<unnamed>")
        return f"{RUNTIME_STATE_NAMES.get(self.runtime_state, 'STOPPED')} {name}"

    def _db_running(self) -> str:
        return f"Program running: {'true' if self.runtime_state == PLAYING else 'false'}"

    def _db_power_on(self) -> str:
        if self.safety_mode != NORMAL:
            return "Failed to execute: power on"
        if self.robot_mode == POWER_OFF:
            self.robot_mode = IDLE
        return "Powering on"

    def _db_power_off(self) -> str:
        self._freeze()
        self.robot_mode = POWER_OFF
        self._end_program("power off")
        return "Powering off"

    def _db_brake_release(self) -> str:
        if self.safety_mode != NORMAL or self.robot_mode == POWER_OFF:
            return "Failed to execute: brake release"
        self.robot_mode = RUNNING
        return "Brake releasing"

    def _db_unlock(self) -> str:
        if self.safety_mode != PROTECTIVE_STOP:
            return "Protective stop releasing"
        if self._stopped_at is not None and self._clock() - self._stopped_at < self.unlock_delay_s:
            return (
                "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop "
                "before unlocking"
            )
        self.safety_mode, self._stopped_at = NORMAL, None
        return "Protective stop releasing"

    def _db_close_safety_popup(self) -> str:
        self.popup = None
        return "closing safety popup"

    def _db_restart_safety(self) -> str:
        self._freeze()
        self.safety_mode, self.robot_mode = NORMAL, POWER_OFF
        self._end_program("restart safety")
        return "Restarting safety"

    def _db_stop(self) -> str:
        """``Stopped`` also when nothing runs: ur-rtde stops its own script, then sends this and requires it."""
        if self.runtime_state in (PLAYING, PAUSED):
            self._freeze()
            self._end_program("stopped from the dashboard")
        return "Stopped"

    def _db_pause(self) -> str:
        if self.runtime_state != PLAYING or self.program is None:
            return "Failed to execute: pause"
        self.runtime_state = PAUSED
        if self._motion is not None:
            self._motion.paused_since = self._clock()
        return "Pausing program"

    def _db_play(self) -> str:
        if self.runtime_state != PAUSED or self.safety_mode != NORMAL or self.robot_mode != RUNNING:
            return "Failed to execute: play"
        motion = self._motion
        if motion is not None and motion.paused_since is not None:
            motion.paused_total += self._clock() - motion.paused_since
            motion.paused_since = None
        self.runtime_state = PLAYING
        return "Starting program"

    def _db_remote_control(self) -> str | None:
        if not self.version.at_least((5, 6), None):
            return None
        return "true" if self.remote_control else "false"

    def _db_serial_number(self) -> str | None:
        return SERIAL_NUMBER if self.version.at_least((5, 6), (3, 12)) else None

    def _db_loaded_program(self) -> str:
        return f"Loaded program: {self.loaded_program}" if self.loaded_program else "No program loaded"

    def _db_popup(self, text: str | None) -> str:
        self.popup = text
        return "showing popup" if text is not None else "closing popup"

    def _db_add_to_log(self, text: str) -> str:
        self.messages.append(text)
        return "Added log message"

    def _local_control(self) -> bool:
        """In local control (e-Series 5.6 and later) the controller takes no programs or commands from outside."""
        return not self.remote_control and self.version.at_least((5, 6), None)

    # -- the script ports ---------------------------------------------------------------------------------------------
    def _script_client(self, conn_id: int, sock: socket.socket) -> None:
        """Programs arrive as text: a ``def name():`` ... ``end`` block at the margin is one program, any other
        line a program of its own (the connection's end completes a last line without its newline)."""
        buffer = ""
        while not self._stopping.is_set():
            ready, _, _ = select.select([sock], [], [], 0.2)
            if not ready:
                continue
            data = sock.recv(RECV_SIZE)
            if not data:
                break
            buffer = self._take_programs(buffer + data.decode("utf-8", errors="replace"))
        if buffer.strip():
            self._take_programs(buffer + "\n")

    def _take_programs(self, buffer: str) -> str:
        """Run every complete program in ``buffer``; return what is left (an incomplete program or line)."""
        while True:
            start = _PROGRAM_START.search(buffer)
            head = buffer if start is None else buffer[: start.start()]
            lines = head.split("\n")
            if start is None:
                head, rest = lines[:-1], lines[-1]
            else:
                head, rest = lines, ""
            for line in head:
                if line.strip():
                    self._receive_program(f"def one_line():\n  {line.strip()}\nend\n")
            if start is None:
                return rest
            block = buffer[start.start() :]
            end = _PROGRAM_END.search(block)
            if end is None:
                return block
            text, buffer = block[: end.end()], block[end.end() :]
            if start.group(1) == "sec":
                with self._lock:
                    self.scripts.append(text)  # a secondary program runs beside the primary one: not modelled
            else:
                self._receive_program(text)

    # -- the RTDE server ----------------------------------------------------------------------------------------------
    def _rtde_client(self, conn_id: int, sock: socket.socket) -> None:
        protocol = 1
        outputs: list[_Recipe] = []
        inputs: dict[int, _Recipe] = {}
        started = False
        buffer = b""
        sock.setblocking(False)
        while not self._stopping.is_set():
            now = self._clock()
            timeout = 0.05
            if started and outputs:
                timeout = max(0.0, min(r.next_s for r in outputs) - now)
            ready, _, _ = select.select([sock], [], [], timeout)
            if ready:
                try:
                    data = sock.recv(RECV_SIZE)
                except BlockingIOError:
                    data = None
                if data == b"":
                    return
                if data:
                    buffer += data
                while len(buffer) >= 3:
                    size, kind = struct.unpack_from(">HB", buffer)
                    if size < 3:
                        return  # garbage: drop the client
                    if len(buffer) < size:
                        break
                    payload, buffer = buffer[3:size], buffer[size:]
                    reply: bytes | None = None
                    if kind == RTDE_REQUEST_PROTOCOL_VERSION:
                        (asked,) = struct.unpack(">H", payload[:2])
                        accepted = asked in (1, 2)
                        protocol = asked if accepted else protocol
                        reply = rtde_package(kind, struct.pack(">B", accepted))
                    elif kind == RTDE_GET_URCONTROL_VERSION:
                        v = self.version
                        reply = rtde_package(kind, struct.pack(">IIII", v.major, v.minor, v.bugfix, v.build))
                    elif kind == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
                        reply, recipe = self._setup_outputs(payload, protocol, len(outputs) + 1)
                        if recipe is not None:
                            outputs.append(recipe)
                    elif kind == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
                        reply, recipe = self._setup_inputs(conn_id, payload, len(inputs) + 1)
                        if recipe is not None:
                            inputs[recipe.recipe_id] = recipe
                    elif kind == RTDE_CONTROL_PACKAGE_START:
                        started = bool(outputs) or bool(inputs)
                        for recipe in outputs:
                            recipe.next_s = self._clock()
                        reply = rtde_package(kind, struct.pack(">B", started))
                    elif kind == RTDE_CONTROL_PACKAGE_PAUSE:
                        started = False
                        reply = rtde_package(kind, struct.pack(">B", 1))
                    elif kind == RTDE_DATA_PACKAGE:
                        self._input_data(inputs, payload)
                    else:
                        _log.debug("RTDE connection %s: package type %s ignored", conn_id, kind)
                    if reply is not None:
                        _send_all(sock, reply)
            if started and outputs:
                now = self._clock()
                due = [r for r in outputs if now >= r.next_s]
                if due:
                    snapshot = self._snapshot()
                    for recipe in due:
                        values = [get(snapshot) for get in recipe.getters]
                        body = recipe.codec.pack(*_flatten(values))
                        head = struct.pack(">B", recipe.recipe_id) if protocol >= 2 else b""
                        _send_all(sock, rtde_package(RTDE_DATA_PACKAGE, head + body))
                        recipe.next_s += recipe.period_s
                        if recipe.next_s < now - 0.1:  # far behind (a slow machine): skip, do not burst
                            recipe.next_s = now + recipe.period_s

    def _setup_outputs(self, payload: bytes, protocol: int, recipe_id: int) -> tuple[bytes, _Recipe | None]:
        frequency = self.frequency_hz
        if protocol >= 2:
            (frequency,) = struct.unpack(">d", payload[:8])
            payload = payload[8:]
        names = [n for n in payload.decode(errors="replace").split(",") if n]
        types = [field_type(n, self.version, output=True) or "NOT_FOUND" for n in names]
        ok = bool(names) and "NOT_FOUND" not in types and 0 < frequency <= self.frequency_hz
        text = ",".join(types).encode()
        _log.debug("RTDE output setup at %g Hz: %s", frequency, names)
        if not ok:
            _log.info("output setup refused: %s", [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"])
        recipe = None
        if ok:
            codec = struct.Struct(">" + "".join(_FORMATS[t] for t in types))
            recipe = _Recipe(recipe_id, names, codec, 1.0 / frequency, getters=[self._getter(n) for n in names])
        if protocol >= 2:
            return rtde_package(
                RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS, struct.pack(">B", recipe_id if ok else 0) + text
            ), recipe
        return rtde_package(RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS, text), recipe

    def _setup_inputs(self, conn_id: int, payload: bytes, recipe_id: int) -> tuple[bytes, _Recipe | None]:
        names = [n for n in payload.decode(errors="replace").split(",") if n]
        types = []
        with self._lock:
            for name in names:
                kind = field_type(name, self.version, output=False)
                owner = self._owners.get(name)
                if kind is None:
                    types.append("NOT_FOUND")
                elif owner is not None and owner != conn_id:
                    types.append("IN_USE")
                else:
                    types.append(kind)
            ok = bool(names) and not {"NOT_FOUND", "IN_USE"} & set(types)
            if ok:
                for name in names:
                    self._owners[name] = conn_id
        text = ",".join(types).encode()
        _log.debug("RTDE input setup %s: %s", recipe_id, names)
        recipe = None
        if ok:
            recipe = _Recipe(recipe_id, names, struct.Struct(">" + "".join(_FORMATS[t] for t in types)))
        else:
            _log.info("input setup refused: %s", dict(zip(names, types, strict=True)))
        return rtde_package(RTDE_CONTROL_PACKAGE_SETUP_INPUTS, struct.pack(">B", recipe_id if ok else 0) + text), recipe

    def _input_data(self, recipes: dict[int, _Recipe], payload: bytes) -> None:
        if not payload:
            return
        recipe = recipes.get(payload[0])
        if recipe is None or len(payload) - 1 != recipe.codec.size:
            return
        flat = list(recipe.codec.unpack(payload[1:]))
        with self._lock:
            values: dict[str, Any] = {}
            for name in recipe.names:
                n = 6 if INPUT_FIELDS[name] == _V6 else 1
                values[name] = flat[0] if n == 1 else flat[:n]
                del flat[:n]
            self.inputs.update(values)
            for kind, first in (("standard", 0), ("configurable", 8), ("tool", 16)):
                mask = values.get(f"{kind}_digital_output_mask")
                if mask:
                    level = int(values.get(f"{kind}_digital_output", 0))
                    for bit in range(8 if kind != "tool" else 2):
                        if int(mask) >> bit & 1:
                            self.digital_outputs = _with_bit(self.digital_outputs, first + bit, bool(level >> bit & 1))
            if values.get("speed_slider_mask"):
                self.speed_slider = min(1.0, max(0.0, float(values.get("speed_slider_fraction", 1.0))))
            self._notify()

    def _input_bits(self) -> int:
        bits = self._inputs_set
        for channel, (output, inverted) in self._wiring.items():
            bits = _with_bit(bits, channel, bool(self.digital_outputs >> output & 1) != inverted)
        return bits

    def _snapshot(self) -> dict:
        """What every output field is computed from, once per send (the kinematics cached while at rest)."""
        with self._lock:
            now = self._clock()
            q, T = self._state_now()
            motion = self._motion
            key = None if motion is not None else (self._q.tobytes(), tuple(self.tcp_offset))
            if key is None or key != self._kinematics_key:
                if motion is not None:
                    q_before, T_before = motion.state(now - 0.002)
                    qd = (np.asarray(q) - np.asarray(q_before)) / 0.002
                    tcp_speed = [*((T[:3, 3] - T_before[:3, 3]) / 0.002), 0.0, 0.0, 0.0]
                else:
                    qd, tcp_speed = np.zeros(6), [0.0] * 6
                self._kinematics = {
                    "q": [float(v) for v in q],
                    "qd": [float(v) for v in qd],
                    "tcp": pose_from_matrix(T),
                    "tcp_speed": [float(v) for v in tcp_speed],
                    "elbow": [float(v) for v in forward_kinematics(q, self.model, upto=3)[:3, 3]],
                }
                self._kinematics_key = key
            mode = self.safety_mode
            safety_bits = 1 << _SAFETY_BIT.get(mode, 9)
            if mode in (6, 7):
                safety_bits |= 1 << 7
            if mode not in (1, 2):
                safety_bits |= 1 << 10
            status_bits = (1 if self.robot_mode >= POWER_ON else 0) | (2 if self.runtime_state == PLAYING else 0)
            return {
                **self._kinematics,
                "timestamp": self.now(),
                "robot_mode": self.robot_mode,
                "safety_mode": mode,
                "safety_status_bits": safety_bits,
                "robot_status_bits": status_bits,
                "runtime_state": self.runtime_state,
                "digital_outputs": self.digital_outputs,
                "digital_inputs": self._input_bits(),
                "speed_slider": self.speed_slider,
                "speed_scaling": 1.0 if mode in (1, 2) else 0.0,
                "ints": list(self.output_ints),
                "doubles": list(self.output_doubles),
                "inputs": dict(self.inputs),
                "payload": self.payload_kg,
                "payload_cog": list(self.payload_cog),
            }

    def _getter(self, name: str) -> Callable[[dict], object]:
        """How one output field's value comes out of a snapshot; zeros for what the emulator does not model."""
        if name in _SNAPSHOT_FIELDS:
            key = _SNAPSHOT_FIELDS[name]
            return lambda s: s[key]
        if name in _CONSTANT_FIELDS:
            constant = _CONSTANT_FIELDS[name]
            return lambda s: constant
        register = re.fullmatch(r"output_(int|double)_register_(\d+)", name)
        if register:
            table, index = ("ints" if register.group(1) == "int" else "doubles"), int(register.group(2))
            return lambda s: s[table][index]
        kind = OUTPUT_FIELDS[name]
        zero = _ZEROS[kind]
        if name in INPUT_FIELDS:
            return lambda s: s["inputs"].get(name, zero)
        return lambda s: zero


# what the dashboard refuses in local control
_NEEDS_REMOTE_CONTROL = frozenset(
    {"power on", "power off", "brake release", "play", "unlock protective stop", "restart safety"}
)

# dashboard request (lower case) -> its handler; and the commands that take an argument
_DASHBOARD_COMMANDS: dict[str, Callable[[URController], str | None]] = {
    "polyscopeversion": URController._db_version,
    "robotmode": URController._db_robot_mode,
    "safetymode": URController._db_safety_mode,
    "safetystatus": URController._db_safety_status,
    "programstate": URController._db_program_state,
    "running": URController._db_running,
    "power on": URController._db_power_on,
    "power off": URController._db_power_off,
    "brake release": URController._db_brake_release,
    "unlock protective stop": URController._db_unlock,
    "close safety popup": URController._db_close_safety_popup,
    "restart safety": URController._db_restart_safety,
    "stop": URController._db_stop,
    "pause": URController._db_pause,
    "play": URController._db_play,
    "is in remote control": URController._db_remote_control,
    "get serial number": URController._db_serial_number,
    "get robot model": lambda c: c.model.name.removesuffix("e"),
    "get loaded program": URController._db_loaded_program,
    "isprogramsaved": lambda c: f"true {c.loaded_program or '<unnamed>'}",
    "close popup": lambda c: c._db_popup(None),
}
_DASHBOARD_WITH_ARGUMENT: dict[str, Callable[[URController, str], str]] = {
    "load": lambda c, name: f"File not found: {name}",
    "popup": URController._db_popup,
    "addToLog": URController._db_add_to_log,
}

# command number -> (name, the URScript function its branch must call, or None, the emulation)
_COMMANDS: dict[int, tuple[str, str | None, Callable[[URController, _Program], None]]] = {
    1: ("movej", "movej", URController._cmd_movej),
    2: ("movej_ik", "get_inverse_kin", URController._cmd_movej_ik),
    3: ("movel", "movel", URController._cmd_movel),
    4: ("movel_fk", "movel", lambda c, p: c._cmd_movel(p, from_joints=True)),
    15: ("speed_stop", None, lambda c, p: c._cmd_stop(p, "speed_stop")),
    16: ("servo_stop", None, lambda c, p: c._cmd_stop(p, "servo_stop")),
    17: ("set_payload", "set_payload", URController._cmd_set_payload),
    29: ("set_tcp", "set_tcp", URController._cmd_set_tcp),
    30: ("get_inverse_kin", "get_inverse_kin", lambda c, p: c._cmd_inverse_kin(p, with_args=True)),
    31: ("protective_stop", "protective_stop", URController._cmd_protective_stop),
    33: ("stopl", None, lambda c, p: c._cmd_stop(p, "stopl")),
    34: ("stopj", None, lambda c, p: c._cmd_stop(p, "stopj")),
    36: ("is_within_safety_limits", "is_within_safety_limits", URController._cmd_pose_safety),
    37: ("is_within_safety_limits", "is_within_safety_limits", URController._cmd_joints_safety),
    39: ("pose_trans", "pose_trans", URController._cmd_pose_trans),
    40: ("get_tcp_offset", "get_tcp_offset", URController._cmd_get_tcp_offset),
    43: ("get_forward_kin", "get_forward_kin", lambda c, p: c._cmd_forward_kin(p, with_args=False)),
    44: ("get_forward_kin", "get_forward_kin", lambda c, p: c._cmd_forward_kin(p, with_args=True)),
    46: ("get_inverse_kin", "get_inverse_kin", lambda c, p: c._cmd_inverse_kin(p, with_args=False)),
    47: ("is_steady", "is_steady", URController._cmd_is_steady),
    58: ("get_actual_tool_flange_pose", "get_actual_tool_flange_pose", URController._cmd_flange_pose),
    60: (
        "get_inverse_kin_has_solution",
        "get_inverse_kin_has_solution",
        lambda c, p: c._cmd_has_solution(p, with_args=False),
    ),
    61: (
        "get_inverse_kin_has_solution",
        "get_inverse_kin_has_solution",
        lambda c, p: c._cmd_has_solution(p, with_args=True),
    ),
}


# output fields taken from the snapshot (field -> snapshot key), constants, and the zeros of each type
_SNAPSHOT_FIELDS = {
    "timestamp": "timestamp",
    "actual_q": "q",
    "target_q": "q",
    "actual_qd": "qd",
    "target_qd": "qd",
    "actual_TCP_pose": "tcp",
    "target_TCP_pose": "tcp",
    "actual_TCP_speed": "tcp_speed",
    "target_TCP_speed": "tcp_speed",
    "elbow_position": "elbow",
    "robot_mode": "robot_mode",
    "safety_mode": "safety_mode",
    "safety_status": "safety_mode",
    "safety_status_bits": "safety_status_bits",
    "robot_status_bits": "robot_status_bits",
    "runtime_state": "runtime_state",
    "actual_digital_output_bits": "digital_outputs",
    "actual_digital_input_bits": "digital_inputs",
    "speed_scaling": "speed_scaling",
    "target_speed_fraction": "speed_slider",
    "payload": "payload",
    "payload_cog": "payload_cog",
}
_CONSTANT_FIELDS: dict[str, object] = {
    "joint_temperatures": [30.0] * 6,
    "actual_main_voltage": 48.0,
    "actual_robot_voltage": 48.0,
    "actual_joint_voltage": [48.0] * 6,
    "actual_tool_accelerometer": [0.0, 0.0, 9.81],
    "joint_mode": [253] * 6,  # JOINT_RUNNING_MODE
    "tool_output_voltage": 24,
}
_ZEROS: dict[str, object] = {
    "BOOL": False,
    "UINT8": 0,
    "UINT32": 0,
    "UINT64": 0,
    "INT32": 0,
    "DOUBLE": 0.0,
    "VECTOR3D": [0.0] * 3,
    "VECTOR6D": [0.0] * 6,
    "VECTOR6INT32": [0] * 6,
    "VECTOR6UINT32": [0] * 6,
}


# -- sockets and bits ------------------------------------------------------------------------------------------------
def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(8)
    except OSError as exc:
        sock.close()
        raise OSError(exc.errno, f"cannot listen on {host}:{port}: {exc.strerror}") from exc
    return sock


def _close(sock: socket.socket | None) -> None:
    if sock is None:
        return
    _shutdown(sock)
    try:
        sock.close()
    except OSError:
        pass


def _shutdown(sock: socket.socket) -> None:
    try:
        sock.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


def _send_all(sock: socket.socket, data: bytes, timeout_s: float = 1.0) -> None:
    """Send on a non-blocking socket; a client that reads nothing for ``timeout_s`` is dropped (``OSError``)."""
    view = memoryview(data)
    deadline = time.monotonic() + timeout_s
    while view:
        try:
            sent = sock.send(view)
            view = view[sent:]
        except BlockingIOError:
            if time.monotonic() > deadline:
                raise OSError("the client reads nothing: dropped") from None
            select.select([], [sock], [], 0.05)


def _flatten(values: Sequence[object]) -> list:
    flat: list = []
    for value in values:
        if isinstance(value, (list, tuple, np.ndarray)):
            flat.extend(value)
        else:
            flat.append(value)
    return flat


def _with_bit(bits: int, channel: int, on: bool) -> int:
    return bits | (1 << channel) if on else bits & ~(1 << channel)


def _check_channel(channel: int) -> None:
    if not (isinstance(channel, int) and 0 <= channel < 18):
        raise ValueError(f"digital channel {channel!r}: 0-7 standard, 8-15 configurable, 16-17 tool")


# -- command line ----------------------------------------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers.emulators.ur_controller``: serve until SIGINT or SIGTERM; 0 on a clean stop."""
    return serve(
        argv,
        prog="python -m drivers.emulators.ur_controller",
        description="Emulator of a Universal Robots controller (dashboard, RTDE, ur-rtde's control script).",
        verbose_help="log every dashboard request, RTDE setup and script command to stderr",
        add_arguments=_add_arguments,
        start=_start,
        describe=_describe,
    )


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    parser.add_argument(
        "--version", default="5.11.1.108318", help="PolyScope version: 5.x e-Series, 3.x CB3 (default 5.11.1.108318)"
    )
    parser.add_argument("--model", choices=sorted(MODELS), help="the arm (default UR10e on 5.x, UR10 on 3.x)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="multiply move durations (0 = instant)")
    parser.add_argument("--unlock-delay", type=float, default=5.0, help="seconds a protective stop stays locked")
    parser.add_argument("--local-control", action="store_true", help="answer 'false' to 'is in remote control'")
    parser.add_argument("--dashboard-port", type=int, default=DASHBOARD_PORT, help="default 29999")
    parser.add_argument("--rtde-port", type=int, default=RTDE_PORT, help="default 30004")
    parser.add_argument(
        "--script-ports", type=int, nargs=3, default=list(SCRIPT_PORTS), help="default 30001 30002 30003"
    )


def _start(args: argparse.Namespace) -> URController:
    return URController(
        args.host,
        polyscope_version=args.version,
        model=args.model,
        time_scale=args.time_scale,
        unlock_delay_s=args.unlock_delay,
        remote_control=not args.local_control,
        dashboard_port=args.dashboard_port,
        rtde_port=args.rtde_port,
        script_ports=args.script_ports,
    ).start()


def _describe(robot: URController, args: argparse.Namespace) -> str:
    ports = ", ".join(f"{name} {port}" for name, port in robot.ports.items())
    return f"listening on {args.host} ({ports}): {robot.model.name}, PolyScope {robot.version}"


if __name__ == "__main__":
    sys.exit(main())
