"""The UR driver without a controller: :class:`URSession` against autospec fakes of ur-rtde, and the parent's
supervision of real child processes (nothing listening, a controller that never answers, a killed worker).

The fakes are ``create_autospec`` of the real ur-rtde classes, so a misspelt or removed ur-rtde method fails the
test; pybind11 methods carry no signature Python can read, so the arguments are *not* checked by autospec: the
tests assert the calls explicitly. Their return values are set for every call used (an autospec method returns
a truthy mock otherwise). Waits run on a fake clock: nothing sleeps for real.
"""

from __future__ import annotations

import inspect
import math
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from unittest.mock import create_autospec

import dashboard_client
import numpy as np
import pytest
import rtde_control
import rtde_io
import rtde_receive
from scipy.spatial.transform import Rotation

from drivers.errors import ConnectionLost, DriverError, DriverTimeout, MotionRefused, ProtocolError, SafetyStop
from drivers.ur import URRobot, describe_exit, rebuild_error
from drivers.ur_worker import (
    URSession,
    controller_checks_reachability,
    error_reply,
    joint_speed_for_tcp_speed,
    output_channel,
    parse_controller_version,
    pose_from_ur,
    pose_to_ur,
    serve,
)
from vision.poses import make_pose, pose_from_xyzrpy

HOST = "10.0.0.5"
HOME_Q = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
HOME_POSE = [0.4, -0.1, 0.5, math.pi, 0.0, 0.0]  # ur-rtde's form: m, rotation vector (TCP pointing down)
REPO = Path(__file__).resolve().parents[2]


class FakeClock:
    """``monotonic`` and ``sleep`` for the session: sleeping advances the time, instantly."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


def _fakes(clock: FakeClock) -> SimpleNamespace:
    """A healthy controller at rest: autospec fakes of the four ur-rtde classes, kept consistent by ``state``."""
    state = SimpleNamespace(pose=list(HOME_POSE), q=list(HOME_Q), tcp=[0.0] * 6, outputs=set(), inputs={2, 17})
    control = create_autospec(rtde_control.RTDEControlInterface, instance=True)
    receive = create_autospec(rtde_receive.RTDEReceiveInterface, instance=True)
    io = create_autospec(rtde_io.RTDEIOInterface, instance=True)
    dashboard = create_autospec(dashboard_client.DashboardClient, instance=True)

    receive.isConnected.return_value = True
    receive.getTimestamp.side_effect = lambda: round(clock.now / 0.002) * 0.002  # a new sample every 2 ms
    receive.getActualTCPPose.side_effect = lambda: list(state.pose)
    receive.getActualQ.side_effect = lambda: list(state.q)
    receive.getSafetyMode.return_value = 1
    receive.getRobotMode.return_value = 7
    receive.getRuntimeState.return_value = 2
    receive.isProtectiveStopped.return_value = False
    receive.isEmergencyStopped.return_value = False
    receive.getSpeedScalingCombined.return_value = 1.0
    receive.getDigitalOutState.side_effect = lambda ch: ch in state.outputs
    receive.getDigitalInState.side_effect = lambda ch: ch in state.inputs

    def arrive(pose, *_args):
        state.pose = list(pose)
        return True

    def set_tcp(offset):
        state.tcp = list(offset)
        return True

    control.isConnected.return_value = True
    control.isProgramRunning.return_value = True
    control.getInverseKinematicsHasSolution.return_value = True
    control.isPoseWithinSafetyLimits.return_value = True
    control.getInverseKinematics.side_effect = lambda pose, qnear: [q + 0.1 for q in qnear]
    control.moveL.side_effect = arrive
    control.moveJ_IK.side_effect = arrive
    control.setTcp.side_effect = set_tcp
    control.getTCPOffset.side_effect = lambda: list(state.tcp)
    control.reuploadScript.return_value = True
    control.stopL.return_value = None  # ur-rtde 1.6.5: stopL returns nothing

    def writer(offset):
        def write(index, on):
            (state.outputs.add if on else state.outputs.discard)(index + offset)
            return True

        return write

    io.isConnected.return_value = True
    io.setStandardDigitalOut.side_effect = writer(0)
    io.setConfigurableDigitalOut.side_effect = writer(8)
    io.setToolDigitalOut.side_effect = writer(16)
    dashboard.polyscopeVersion.return_value = "5.11.1.108318"

    classes = {
        "control_cls": create_autospec(rtde_control.RTDEControlInterface),
        "receive_cls": create_autospec(rtde_receive.RTDEReceiveInterface),
        "io_cls": create_autospec(rtde_io.RTDEIOInterface),
        "dashboard_cls": create_autospec(dashboard_client.DashboardClient),
    }
    for key, fake in zip(classes, (control, receive, io, dashboard), strict=True):
        classes[key].return_value = fake
    return SimpleNamespace(control=control, receive=receive, io=io, dashboard=dashboard, state=state, classes=classes)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def ur(clock):
    """A connected :class:`URSession` over the fakes; ``ur.session``, ``ur.control``... ``ur.state``."""
    f = _fakes(clock)
    f.session = URSession(HOST, name="ur-test", clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    f.session.connect()
    yield f
    f.control.reconnect.assert_not_called()  # never, whatever happened
    f.receive.reconnect.assert_not_called()
    f.io.reconnect.assert_not_called()


def _target(dx_mm=50.0, dy_mm=-30.0, dz_mm=-40.0, yaw_deg=10.0) -> np.ndarray:
    """A pose near the fakes' home pose."""
    home = pose_from_ur(HOME_POSE)
    R = home[:3, :3] @ Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    return make_pose(R, home[:3, 3] + [dx_mm, dy_mm, dz_mm])


# -- the fakes themselves ------------------------------------------------------------------------------------------
def test_autospec_fakes_have_the_real_api_but_no_signatures():
    control = create_autospec(rtde_control.RTDEControlInterface, instance=True)
    with pytest.raises(AttributeError):
        control.moveLinear  # noqa: B018 - a method ur-rtde does not have
    # pybind11 builtins have no __text_signature__: autospec cannot check arguments, the tests assert them
    with pytest.raises(ValueError, match=r"no signature found"):
        inspect.signature(rtde_control.RTDEControlInterface.moveL)
    assert callable(control.moveJ_IK) and callable(control.reuploadScript)


# -- connect -------------------------------------------------------------------------------------------------------
def test_connect_opens_every_interface_with_the_host(ur):
    ur.classes["receive_cls"].assert_called_once_with(HOST, -1.0)
    ur.classes["control_cls"].assert_called_once_with(HOST, -1.0)
    ur.classes["io_cls"].assert_called_once_with(HOST)
    ur.classes["dashboard_cls"].assert_called_once_with(HOST)
    ur.dashboard.connect.assert_called_once_with()
    assert ur.session.controller_version == "5.11.1.108318"


def test_connect_refused_is_connection_lost_with_ur_rtde_message(clock):
    f = _fakes(clock)
    vendor = RuntimeError("Error: Could not connect to: 10.0.0.5 at 30004, verify the IP")
    f.classes["receive_cls"].side_effect = vendor
    session = URSession(HOST, clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    with pytest.raises(ConnectionLost, match=r"Could not connect to: 10.0.0.5 at 30004") as info:
        session.connect()
    assert info.value.__cause__ is vendor
    f.classes["control_cls"].assert_not_called()
    assert not session.connected


def test_a_failing_control_interface_disconnects_the_receive_interface(clock):
    f = _fakes(clock)
    f.classes["control_cls"].side_effect = RuntimeError(
        "ur_rtde: Failed to start control script, before timeout of 5 s"
    )
    session = URSession(HOST, clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    with pytest.raises(ConnectionLost, match=r"control interface.*Failed to start control script"):
        session.connect()
    f.receive.disconnect.assert_called_once_with()


def test_registers_still_in_use_by_a_dead_session_are_retried(clock):
    f = _fakes(clock)
    in_use = RuntimeError("One of the RTDE input registers are already in use! Currently you must disable ...")
    f.classes["control_cls"].side_effect = [in_use, in_use, f.control]
    session = URSession(HOST, clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    session.connect()
    assert f.classes["control_cls"].call_count == 3 and session.connected


def test_close_disconnects_everything_once(ur):
    ur.session.close()
    ur.session.close()
    for fake in (ur.control, ur.receive, ur.io, ur.dashboard):
        fake.disconnect.assert_called_once_with()
    with pytest.raises(ConnectionLost, match=r"not connected"):
        ur.session.tcp_pose()


# -- units ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "xyzrpy", [[400, -100, 300, 180, 0, 45], [0, 0, 0, 0, 0, 0], [-250, 800, 10, 179.9, -0.1, -170]]
)
def test_pose_conversion_is_metres_and_rotation_vectors(xyzrpy):
    T = pose_from_xyzrpy(xyzrpy)
    ur_pose = pose_to_ur(T)
    assert ur_pose[:3] == pytest.approx(np.asarray(xyzrpy[:3]) / 1000.0)
    assert Rotation.from_rotvec(ur_pose[3:]).as_matrix() == pytest.approx(T[:3, :3], abs=1e-12)
    assert np.linalg.norm(ur_pose[3:]) <= math.pi + 1e-12  # a rotation vector, not roll-pitch-yaw
    assert pose_from_ur(ur_pose) == pytest.approx(T, abs=1e-9)


def test_move_linear_sends_metres_rotation_vector_and_m_s(ur):
    target = pose_from_xyzrpy([450, -80, 420, 180, 0, 45])
    ur.session.move_linear(target, 250.0)
    (pose, speed, acceleration, asynchronous), _ = ur.control.moveL.call_args
    assert pose[:3] == pytest.approx([0.45, -0.08, 0.42])
    assert pose[3:] == pytest.approx(Rotation.from_euler("xyz", [180, 0, 45], degrees=True).as_rotvec())
    assert (speed, acceleration, asynchronous) == (pytest.approx(0.25), pytest.approx(0.5), False)
    ur.control.getInverseKinematicsHasSolution.assert_called_with(pose)
    ur.control.isPoseWithinSafetyLimits.assert_called_with(pose)


def test_tcp_pose_and_joints_come_back_in_mm_and_degrees(ur):
    ur.state.pose = [0.5, 0.1, 0.2, 0.0, 0.0, math.pi / 2]
    T = ur.session.tcp_pose()
    assert T == pytest.approx(make_pose(Rotation.from_euler("z", 90, degrees=True), [500, 100, 200]), abs=1e-9)
    assert ur.session.joints_deg() == pytest.approx([0, -90, 90, -90, -90, 0], abs=1e-3)


def test_set_tool_sends_metres_and_rotation_vector_and_checks_the_offset(ur):
    T_flange_tcp = make_pose(Rotation.from_euler("z", 90, degrees=True), [0, 0, 150])
    ur.session.set_tool("gripper", T_flange_tcp)
    (offset,), _ = ur.control.setTcp.call_args
    assert offset == pytest.approx([0, 0, 0.15, 0, 0, math.pi / 2])
    assert ur.session.tool == "gripper"


def test_set_tool_not_reflected_by_get_tcp_offset_is_an_error(ur):
    ur.control.setTcp.side_effect = None
    ur.control.setTcp.return_value = True  # accepted, but the controller keeps its old TCP
    with pytest.raises(DriverError, match=r"reports the TCP offset"):
        ur.session.set_tool("gripper", make_pose(np.eye(3), [0, 0, 150]))
    assert ur.session.tool is None


def test_set_tool_refused_by_the_controller_is_an_error(ur):
    ur.control.setTcp.side_effect = None
    ur.control.setTcp.return_value = False
    with pytest.raises(DriverError, match=r"did not accept setTcp"):
        ur.session.set_tool("gripper", make_pose(np.eye(3), [0, 0, 150]))


def test_joint_speed_keeps_the_tcp_under_the_requested_speed(ur):
    # the fake IK turns every joint by 0.1 rad: sum of weights 6, lever = reach (no tool)
    ur.session.move_joint(_target(), 300.0)
    (_pose, omega, alpha, asynchronous), _ = ur.control.moveJ_IK.call_args
    assert omega == pytest.approx(300.0 / (1300.0 * 6))
    assert alpha == pytest.approx(500.0 / (1300.0 * 6))
    assert asynchronous is False
    # the bound: each joint moves the TCP at most its speed times the lever
    assert omega * sum([1.0] * 6) * 1300.0 <= 300.0 + 1e-9


def test_joint_speed_is_capped():
    omega, alpha = joint_speed_for_tcp_speed([0] * 6, [0, 0, 0, 0, 0, 1.0], 5000.0, 20000.0, 100.0)
    assert (omega, alpha) == (1.05, 1.4)
    omega, _ = joint_speed_for_tcp_speed([0] * 6, [1.0, 0, 0, 0, 0, 1.0], 300.0, 600.0, 1500.0)
    assert omega == pytest.approx(0.1)  # two joints turning as fast: half the single-joint speed


def test_plan_estimates_a_trapezoidal_duration_and_the_speed_scaling(ur):
    target = pose_from_ur(HOME_POSE)
    target[0, 3] += 100.0
    plan = ur.session.plan("linear", target, 100.0)
    assert plan["duration_s"] == pytest.approx(0.1 / 0.1 + 0.1 / 0.5)  # d/v + v/a
    ur.receive.getSpeedScalingCombined.return_value = 0.5  # the operator's speed slider at 50 %
    assert ur.session.plan("linear", target, 100.0)["duration_s"] == pytest.approx(2.4)


# -- the controller's version and the reachability check -------------------------------------------------------------
@pytest.mark.parametrize(
    ("reply", "version"),
    [
        ("5.11.1.108318", (5, 11, 1, 108318)),  # ur-rtde's polyscopeVersion(): the bare version
        ("URSoftware 5.9.4.1031232 (Sep 03 2020)", (5, 9, 4, 1031232)),  # the dashboard's own reply
        ("URSoftware 3.15.7.106331 (Jun 23 2021)", (3, 15, 7, 106331)),
        ("3.14.3", (3, 14, 3)),
        ("URSoftware 10.7.0 (Feb 2025)", (10, 7, 0)),
        ("could not understand: 'PolyscopeVersion'", None),
        ("", None),
        (None, None),
    ],
)
def test_the_controller_version_is_read_from_the_dashboard_reply(reply, version):
    assert parse_controller_version(reply) == version


@pytest.mark.parametrize(
    ("version", "tells"),
    [
        ((5, 9, 4), False),
        ((5, 10, 0), True),
        ((5, 23, 1), True),
        ((3, 14, 3), False),  # the README's CB3 range starts at 3.4: most of it cannot
        ((3, 15, 0), True),
        ((3, 4, 0), False),
        ((10, 7, 0), False),  # PolyScope X: ur-rtde keeps version-tagged lines only for 3.x and 5.x
        (None, False),
    ],
)
def test_which_controllers_tell_reachability(version, tells):
    assert controller_checks_reachability(version) is tells


def _old_controller(clock, reply="3.14.3.1031232"):
    f = _fakes(clock)
    if isinstance(reply, Exception):
        f.dashboard.polyscopeVersion.side_effect = reply
    else:
        f.dashboard.polyscopeVersion.return_value = reply
    f.session = URSession(HOST, name="ur-test", clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    f.info = f.session.connect()
    return f


def test_a_new_controller_is_asked_for_an_inverse_kinematics_solution(ur):
    assert ur.session.connect()["reachability_check"] == "inverse kinematics"
    assert ur.session.reachability_note() is None and ur.session.status()["reachability_check"] == "inverse kinematics"
    plan = ur.session.plan("joint", _target(), 200.0)  # as the parent does: plan, then the move
    ur.session.move_joint(_target(), 200.0, plan["joint_speed_rad_s"], plan["joint_acceleration_rad_s2"])
    assert ur.control.getInverseKinematicsHasSolution.call_count == 2
    assert ur.session.ping()["reachability_check"] == "inverse kinematics"


def test_an_old_controller_is_never_asked_and_the_safety_limits_are_checked(clock):
    f = _old_controller(clock)
    assert f.session.controller_version == "3.14.3.1031232"
    assert f.info["reachability_check"] == "safety limits"
    assert f.info["reachability_note"] == (
        "the controller cannot tell whether a target is reachable: PolyScope 3.14.3.1031232 has no "
        "get_inverse_kin_has_solution (5.10 or later on e-Series, 3.15 or later on CB3); targets are checked against "
        "the safety limits instead (the controller's isPoseWithinSafetyLimits, the flange within 1300 mm of the base, "
        "joints within ±360°)"
    )
    target = _target()
    f.session.move_linear(target, 200.0)
    plan = f.session.plan("joint", target, 200.0)
    f.session.move_joint(target, 200.0, plan["joint_speed_rad_s"], plan["joint_acceleration_rad_s2"])
    f.control.getInverseKinematicsHasSolution.assert_not_called()  # its register would be stale
    assert f.control.isPoseWithinSafetyLimits.call_count == 3 and f.control.moveJ_IK.call_count == 1


@pytest.mark.parametrize(("op", "call"), [("move_linear", "moveL"), ("move_joint", "moveJ_IK")])
def test_an_old_controller_refuses_a_target_beyond_the_reach_before_asking_anything(clock, op, call):
    f = _old_controller(clock, "URSoftware 5.9.4.1031232 (Sep 03 2020)")
    far = pose_from_xyzrpy([1200, 600, 300, 180, 0, 0])  # 1375 mm from the base
    with pytest.raises(
        MotionRefused, match=r"the flange 1375 mm from the robot's base, beyond the arm's reach of 1300"
    ) as info:
        getattr(f.session, op)(far, 200.0)
    assert info.value.pose == pytest.approx(far)
    getattr(f.control, call).assert_not_called()
    f.control.isPoseWithinSafetyLimits.assert_not_called()
    f.control.getInverseKinematics.assert_not_called()


def test_the_reach_is_the_flanges_the_tool_does_not_count(clock):
    f = _old_controller(clock)
    f.session.set_tool("lance", make_pose(np.eye(3), [0, 0, 400]))  # a long tool, pointing down at the target
    target = pose_from_xyzrpy([1000, 0, -150, 180, 0, 0])  # the TCP at 1011 mm, the flange 1000 mm out, 250 up
    f.session.move_linear(target, 200.0)
    far = pose_from_xyzrpy([1300, 0, -400, 180, 0, 0])  # the flange 1300 mm out at height 0: just inside
    f.session.move_linear(far, 200.0)
    with pytest.raises(MotionRefused, match=r"beyond the arm's reach"):
        f.session.move_linear(pose_from_xyzrpy([1301, 0, -400, 180, 0, 0]), 200.0)


def test_an_unknown_version_counts_as_a_controller_that_cannot_tell(clock):
    f = _old_controller(clock, RuntimeError("Timeout reading dashboard reply"))
    assert f.session.controller_version is None and f.info["reachability_check"] == "safety limits"
    assert "its version is unknown" in f.info["reachability_note"]
    f.session.move_linear(_target(), 200.0)
    f.control.getInverseKinematicsHasSolution.assert_not_called()
    with pytest.raises(MotionRefused, match=r"\(checked by the driver: the controller cannot tell reachability\)"):
        f.session.move_linear(pose_from_xyzrpy([1500, 0, 300, 180, 0, 0]), 200.0)


def test_a_joint_solution_beyond_360_degrees_is_refused(ur):
    ur.control.getInverseKinematics.side_effect = lambda pose, qnear: [7.0, -1.5, 1.5, -1.5, -1.5, 0.0]
    with pytest.raises(MotionRefused, match=r"turns joint 0 to 401.1°, beyond ±360°"):
        ur.session.move_joint(_target(), 200.0)
    ur.control.moveJ_IK.assert_not_called()


# -- every False, and what comes before a move ---------------------------------------------------------------------
MOVES = [("move_linear", "moveL"), ("move_joint", "moveJ_IK")]


def _fail_with(ur, call, **receive_after):
    """The ur-rtde move returns False; afterwards the receive/control fakes report ``receive_after``."""

    def fail(*_args):
        for name, value in receive_after.items():
            fake = ur.control if name == "isProgramRunning" else ur.receive
            getattr(fake, name).return_value = value
        return False

    getattr(ur.control, call).side_effect = fail


@pytest.mark.parametrize(("op", "call"), MOVES)
def test_false_with_a_protective_stop_is_safety_stop(ur, op, call):
    _fail_with(ur, call, isProtectiveStopped=True, getSafetyMode=3, isProgramRunning=False)
    with pytest.raises(SafetyStop, match=r"protective stop") as info:
        getattr(ur.session, op)(_target(), 200.0)
    assert info.value.kind == "protective"


@pytest.mark.parametrize(("op", "call"), MOVES)
def test_false_with_an_emergency_stop_is_safety_stop(ur, op, call):
    _fail_with(ur, call, isEmergencyStopped=True, getSafetyMode=7, getRobotMode=3, isProgramRunning=False)
    with pytest.raises(SafetyStop, match=r"release the emergency stop") as info:
        getattr(ur.session, op)(_target(), 200.0)
    assert info.value.kind == "emergency"


@pytest.mark.parametrize(("op", "call"), MOVES)
def test_false_with_the_script_stopped_is_motion_refused(ur, op, call):
    _fail_with(ur, call, isProgramRunning=False)
    target = _target()
    with pytest.raises(MotionRefused, match=r"stopped the control script: unreachable pose or singularity") as info:
        getattr(ur.session, op)(target, 200.0)
    assert info.value.pose == pytest.approx(target)


@pytest.mark.parametrize(("op", "call"), MOVES)
def test_false_without_a_cause_is_motion_refused(ur, op, call):
    _fail_with(ur, call)
    with pytest.raises(MotionRefused, match=r"did not complete the move"):
        getattr(ur.session, op)(_target(), 200.0)


@pytest.mark.parametrize(("op", "call"), MOVES)
def test_true_but_not_there_is_motion_refused(ur, op, call):
    getattr(ur.control, call).side_effect = None
    getattr(ur.control, call).return_value = True  # the fake arm does not move
    with pytest.raises(MotionRefused, match=r"reported success but the TCP is \d+\.\d+ mm"):
        getattr(ur.session, op)(_target(), 200.0)


def test_a_small_residual_is_accepted(ur):
    target = _target()

    def nearly(pose, *_args):
        ur.state.pose = list(pose)
        ur.state.pose[0] += 0.0005  # 0.5 mm short
        return True

    ur.control.moveL.side_effect = nearly
    assert ur.session.move_linear(target, 200.0)["error_mm"] == pytest.approx(0.5)


def _stale(ur):
    ur.receive.getTimestamp.side_effect = None
    ur.receive.getTimestamp.return_value = 1234.5


BEFORE = {
    "stale data": (_stale, ConnectionLost, "no fresh data from the controller"),
    "control link down": (lambda ur: setattr(ur.control.isConnected, "return_value", False), ConnectionLost, "control"),
    "receive link down": (lambda ur: setattr(ur.receive.isConnected, "return_value", False), ConnectionLost, "receive"),
    "protective stop": (
        lambda ur: setattr(ur.receive.isProtectiveStopped, "return_value", True),
        SafetyStop,
        "protect",
    ),
    "emergency stop": (
        lambda ur: setattr(ur.receive.isEmergencyStopped, "return_value", True),
        SafetyStop,
        "emergency",
    ),
    "safeguard stop": (lambda ur: setattr(ur.receive.getSafetyMode, "return_value", 5), SafetyStop, "SAFEGUARD_STOP"),
    "power off": (lambda ur: setattr(ur.receive.getRobotMode, "return_value", 3), DriverError, "power on"),
    "script not running": (
        lambda ur: setattr(ur.control.isProgramRunning, "return_value", False),
        DriverError,
        "control script is not running.*pendant took control.*`cell robot unlock`",
    ),
    "out of reach": (
        lambda ur: setattr(ur.control.getInverseKinematicsHasSolution, "return_value", False),
        MotionRefused,
        "no inverse kinematics solution",
    ),
    "safety limits": (
        lambda ur: setattr(ur.control.isPoseWithinSafetyLimits, "return_value", False),
        MotionRefused,
        "safety limits",
    ),
}


@pytest.mark.parametrize(("op", "call"), MOVES)
@pytest.mark.parametrize("case", list(BEFORE))
def test_checks_before_a_move(ur, op, call, case):
    arrange, error, message = BEFORE[case]
    arrange(ur)
    target = _target()
    with pytest.raises(error, match=message) as info:
        getattr(ur.session, op)(target, 200.0)
    assert type(info.value) is error
    if isinstance(info.value, MotionRefused):
        assert info.value.pose == pytest.approx(target)
    getattr(ur.control, call).assert_not_called()


def test_stale_data_makes_reads_connection_lost(ur):
    _stale(ur)
    for read in (ur.session.tcp_pose, ur.session.joints_deg, lambda: ur.session.digital_input(0)):
        with pytest.raises(ConnectionLost, match=r"no fresh data"):
            read()


def test_a_target_that_is_not_a_pose_or_a_bad_speed_is_refused(ur):
    with pytest.raises(MotionRefused, match=r"rigid"):
        ur.session.move_linear(np.ones((4, 4)), 100.0)
    with pytest.raises(MotionRefused, match=r"speed"):
        ur.session.move_linear(_target(), 0.0)
    ur.control.moveL.assert_not_called()


def test_stop_calls_stop_l_also_when_idle_and_needs_the_link(ur):
    ur.session.stop()
    ur.control.stopL.assert_called_once_with(10.0, False)
    ur.control.isConnected.return_value = False
    with pytest.raises(ConnectionLost):
        ur.session.stop()


# -- digital I/O ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("channel", "method", "index"),
    [
        (0, "setStandardDigitalOut", 0),
        (7, "setStandardDigitalOut", 7),
        (8, "setConfigurableDigitalOut", 0),
        (15, "setConfigurableDigitalOut", 7),
        (16, "setToolDigitalOut", 0),
        (17, "setToolDigitalOut", 1),
    ],
)
def test_output_channels_map_to_the_io_calls(ur, channel, method, index):
    assert output_channel(channel) == (method, index)
    ur.session.set_digital_output(channel, True)
    getattr(ur.io, method).assert_called_once_with(index, True)
    ur.receive.getDigitalOutState.assert_called_with(channel)
    assert ur.session.digital_output(channel) is True
    ur.session.set_digital_output(channel, False)
    getattr(ur.io, method).assert_called_with(index, False)
    assert ur.session.digital_output(channel) is False


@pytest.mark.parametrize("channel", [-1, 18, 2.0, True])
def test_channels_outside_0_to_17_are_refused(ur, channel):
    with pytest.raises(DriverError, match=r"0-7 standard, 8-15 configurable, 16-17 tool"):
        ur.session.set_digital_output(channel, True)
    with pytest.raises(DriverError, match=r"no digital input"):
        ur.session.digital_input(channel)
    ur.io.setStandardDigitalOut.assert_not_called()


def test_an_output_not_reflected_in_fresh_data_is_an_error(ur):
    ur.io.setToolDigitalOut.side_effect = None
    ur.io.setToolDigitalOut.return_value = True  # sent (no ack), but the controller never shows it
    with pytest.raises(DriverError, match=r"digital output 16 .* did not turn on within 0.5 s"):
        ur.session.set_digital_output(16, True)


def test_an_output_the_io_interface_did_not_send_is_an_error(ur):
    ur.io.setStandardDigitalOut.side_effect = None
    ur.io.setStandardDigitalOut.return_value = False
    with pytest.raises(DriverError, match=r"did not send setStandardDigitalOut"):
        ur.session.set_digital_output(4, True)


def test_inputs_use_the_same_numbering(ur):
    assert [ur.session.digital_input(ch) for ch in (0, 2, 16, 17)] == [False, True, False, True]
    ur.receive.getDigitalInState.assert_called_with(17)


# -- unlock --------------------------------------------------------------------------------------------------------
def test_unlock_refuses_an_emergency_stop(ur):
    ur.receive.isEmergencyStopped.return_value = True
    ur.receive.getSafetyMode.return_value = 7
    ur.receive.getRobotMode.return_value = 3
    with pytest.raises(SafetyStop, match=r"release the emergency stop button, power on and release the brakes") as info:
        ur.session.unlock()
    assert info.value.kind == "emergency"
    ur.dashboard.unlockProtectiveStop.assert_not_called()
    ur.control.reuploadScript.assert_not_called()


def test_unlock_refuses_an_arm_that_is_not_powered(ur):
    ur.receive.getRobotMode.return_value = 5  # IDLE: powered, brakes on
    with pytest.raises(DriverError, match=r"robot mode IDLE.*power on and release the brakes"):
        ur.session.unlock()
    ur.dashboard.unlockProtectiveStop.assert_not_called()


def _protective_stop(ur, clock, refused_for_s=5.0):
    """A protective stop at t=0: the dashboard refuses to unlock it for ``refused_for_s``; the script stopped."""
    ur.receive.isProtectiveStopped.return_value = True
    ur.receive.getSafetyMode.return_value = 3
    ur.control.isProgramRunning.return_value = False

    def unlock():
        if clock.now < refused_for_s:
            raise RuntimeError(
                "Unlock protective stop failure: Cannot unlock protective stop until 5s after occurrence. "
                "Always inspect cause of protective stop before unlocking"
            )
        ur.receive.isProtectiveStopped.return_value = False
        ur.receive.getSafetyMode.return_value = 1

    def reupload():
        ur.control.isProgramRunning.return_value = True
        return True

    ur.dashboard.unlockProtectiveStop.side_effect = unlock
    ur.control.reuploadScript.side_effect = reupload


def test_unlock_waits_out_the_five_seconds_then_uploads_the_script_and_sets_the_tcp(ur, clock):
    T_flange_tcp = make_pose(np.eye(3), [0, 0, 120])
    ur.session.set_tool("gripper", T_flange_tcp)
    ur.state.tcp = [0.0] * 6  # the controller forgot the TCP with the old program
    _protective_stop(ur, clock)
    done = ur.session.unlock()
    assert clock.now >= 5.0
    assert ur.dashboard.unlockProtectiveStop.call_count > 1
    ur.dashboard.closeSafetyPopup.assert_called_once_with()
    ur.control.reuploadScript.assert_called_once_with()
    assert ur.state.tcp == pytest.approx([0, 0, 0.12, 0, 0, 0])
    assert done["program_running"] and "unlocked the protective stop" in done["done"]
    ur.session.move_linear(_target(), 200.0)


def test_unlock_reports_a_controller_that_keeps_refusing(ur, clock):
    _protective_stop(ur, clock, refused_for_s=60.0)
    with pytest.raises(SafetyStop, match=r"refused to unlock the protective stop for 6 s: .*Cannot unlock") as info:
        ur.session.unlock()
    assert info.value.kind == "protective"
    assert 6.0 <= clock.now < 7.0
    ur.control.reuploadScript.assert_not_called()


def test_unlock_reports_a_script_that_does_not_upload_or_start(ur, clock):
    ur.control.isProgramRunning.return_value = False
    ur.control.reuploadScript.return_value = False
    with pytest.raises(DriverError, match=r"reuploadScript\(\) failed"):
        ur.session.unlock()
    ur.control.reuploadScript.return_value = True  # uploaded, but it never runs
    with pytest.raises(DriverError, match=r"did not start within 5 s"):
        ur.session.unlock()
    ur.dashboard.unlockProtectiveStop.assert_not_called()  # there was no protective stop to unlock


def test_unlock_with_nothing_to_do(ur):
    assert ur.session.unlock() == {"done": ["closed the safety popup"], "program_running": True}
    ur.control.reuploadScript.assert_not_called()


# -- ur-rtde's exceptions, translated at the boundary --------------------------------------------------------------
VENDOR = [
    # (what the session does, which fake raises, the vendor exception, the project's error)
    (
        "connect",
        "receive_cls",
        RuntimeError("Error: Could not connect to: 10.0.0.5 at 30004, verify the IP"),
        ConnectionLost,
    ),
    ("connect", "control_cls", RuntimeError("ur_rtde: Please enable remote control on the robot!"), ConnectionLost),
    ("connect", "io_cls", ValueError("bad host"), ConnectionLost),
    ("connect", "dashboard.connect", RuntimeError("Timeout connecting to UR dashboard server."), ConnectionLost),
    ("move_linear", "control.moveL", ValueError("The value is not within [0;3]"), MotionRefused),
    ("move_linear", "control.moveL", RuntimeError("RTDE control script is not running!"), DriverError),
    ("move_joint", "control.moveJ_IK", ValueError("The value is not within [0;3.14]"), MotionRefused),
    ("move_joint", "control.getInverseKinematics", RuntimeError("getInverseKinematics() failed"), DriverError),
    ("move_linear", "control.getInverseKinematicsHasSolution", ValueError("bad pose"), MotionRefused),
    ("tcp_pose", "receive.getActualTCPPose", RuntimeError("unable to get state data for specified key"), DriverError),
    ("set_tool", "control.getTCPOffset", RuntimeError("getTCPOffset() function did not succeed!"), DriverError),
    ("set_tool", "control.setTcp", ValueError("bad offset"), DriverError),
    ("set_digital_output", "io.setStandardDigitalOut", RuntimeError("RTDE IO: send failed"), DriverError),
    ("digital_input", "receive.getDigitalInState", ValueError("index out of range"), DriverError),
    ("stop", "control.stopL", RuntimeError("stopL failed"), DriverError),
    ("status", "receive.getRobotMode", RuntimeError("unable to get state data"), DriverError),
    ("unlock", "dashboard.closeSafetyPopup", RuntimeError("Timeout reading dashboard reply"), DriverError),
]
_ARGS = {
    "connect": (),
    "move_linear": (_target(), 200.0),
    "move_joint": (_target(), 200.0),
    "tcp_pose": (),
    "set_tool": ("gripper", make_pose(np.eye(3), [0, 0, 100])),
    "set_digital_output": (3, True),
    "digital_input": (3,),
    "stop": (),
    "status": (),
    "unlock": (),
}


@pytest.mark.parametrize(
    ("op", "where", "vendor", "error"), VENDOR, ids=[f"{v[0]}-{v[1]}-{type(v[2]).__name__}" for v in VENDOR]
)
def test_ur_rtde_exceptions_are_translated(clock, op, where, vendor, error):
    f = _fakes(clock)
    session = URSession(HOST, clock=clock.monotonic, sleep=clock.sleep, **f.classes)
    if op != "connect":
        session.connect()
    owner, _, method = where.partition(".")
    target = f.classes[owner] if owner.endswith("_cls") else getattr(getattr(f, owner), method)
    target.side_effect = vendor
    with pytest.raises(error) as info:
        session.handle(op, _ARGS[op])
    assert type(info.value) is error
    assert info.value.__cause__ is vendor
    assert str(vendor) in str(info.value)


def test_every_exception_ur_rtde_raises_is_mapped():
    # pybind11 turns std::runtime_error, std::logic_error and boost::system::system_error into RuntimeError,
    # std::invalid_argument and std::range_error into ValueError (docs/protocols/ur_rtde.md, section 6)
    assert {type(v[2]) for v in VENDOR} == {RuntimeError, ValueError}


# -- the request loop and the errors crossing the pipe -------------------------------------------------------------
def test_serve_answers_requests_and_sends_errors_with_their_fields(clock):
    f = _fakes(clock)
    f.control.getInverseKinematicsHasSolution.return_value = False
    options = {"name": "ur-test", "clock": clock.monotonic, "sleep": clock.sleep, **f.classes}
    parent, child = multiprocessing.Pipe()
    worker = threading.Thread(target=serve, args=(child, HOST, options), daemon=True)
    worker.start()

    def ask(request_id, op, *args):
        parent.send((request_id, op, args))
        assert parent.poll(5.0), f"no reply to {op}"
        return parent.recv()

    assert ask(1, "connect")[:2] == (1, "ok")
    assert ask(2, "tcp_pose")[2] == pytest.approx(pose_from_ur(HOME_POSE))
    target = _target()
    request_id, kind, name, message, fields = ask(3, "move_linear", target, 200.0)
    assert (request_id, kind, name) == (3, "err", "MotionRefused")
    assert message.startswith("the controller finds no inverse kinematics solution")  # without the device
    assert fields["pose"] == pytest.approx(target) and fields["device"] == "ur-test"
    rebuilt = rebuild_error(name, message, fields, "ur-test")
    assert isinstance(rebuilt, MotionRefused) and str(rebuilt) == f"ur-test: {message}"
    assert ask(4, "no_such_op")[2] == "ProtocolError"
    assert ask(5, "close") == (5, "ok", None)
    worker.join(5.0)
    assert not worker.is_alive()
    f.control.disconnect.assert_called_once_with()


@pytest.mark.parametrize(
    "exc",
    [
        SafetyStop("e-stop", "ur-test", kind="emergency"),
        MotionRefused("no", "ur-test", pose=np.eye(4)),
        ProtocolError("odd", "ur-test", request="plan", reply="?"),
        ConnectionLost("gone", "ur-test"),
        DriverTimeout("slow", "ur-test"),
        DriverError("broken", "ur-test"),
    ],
    ids=lambda e: type(e).__name__,
)
def test_errors_are_rebuilt_as_the_same_class_with_their_fields(exc):
    _, _, name, message, fields = error_reply(7, exc)
    rebuilt = rebuild_error(name, message, fields, "ur-test")
    assert type(rebuilt) is type(exc) and str(rebuilt) == str(exc)
    for attr in ("kind", "request", "reply"):
        assert getattr(rebuilt, attr, None) == getattr(exc, attr, None)
    if isinstance(exc, MotionRefused):
        assert np.array_equal(rebuilt.pose, exc.pose)


def test_a_bug_in_the_worker_arrives_as_a_driver_error():
    rebuilt = rebuild_error(*error_reply(1, TypeError("bad operand"))[2:], "ur-test")
    assert type(rebuilt) is DriverError and "TypeError: bad operand" in str(rebuilt)


def test_exit_codes_in_words():
    assert describe_exit(-signal.SIGSEGV) == "killed by signal SIGSEGV"
    assert describe_exit(1) == "exit code 1"


# -- the parent: real child processes, no controller ---------------------------------------------------------------
@pytest.fixture
def silent_controller():
    """Something on 127.0.0.2:30004 that accepts and never answers: ur-rtde's constructor waits forever."""
    server = socket.socket()
    try:
        server.bind(("127.0.0.2", 30004))
    except OSError as exc:
        server.close()
        pytest.skip(f"cannot listen on 127.0.0.2:30004 ({exc}); this test needs Linux loopback aliases")
    server.listen(8)
    yield "127.0.0.2"
    server.close()


def test_nothing_listening_is_connection_lost_with_ur_rtde_message():
    robot = URRobot("127.0.0.3", name="ur-test", connect_timeout_s=15.0)
    with pytest.raises(ConnectionLost, match=r"Could not connect to: 127.0.0.3 at 30004"):
        robot.connect()
    assert robot.worker_pid is None and not robot.connected
    with pytest.raises(ConnectionLost, match=r"not connected: call connect"):
        robot.tcp_pose()
    robot.close()
    robot.close()


def test_a_controller_that_never_answers_is_a_timeout_and_the_worker_is_killed(silent_controller):
    robot = URRobot(silent_controller, name="ur-test", connect_timeout_s=2.0)
    with pytest.raises(DriverTimeout, match=r"did not answer connect within 2.0 s and was killed"):
        robot.connect()
    assert robot.worker_pid is None
    with pytest.raises(ConnectionLost):
        robot.tcp_pose()
    robot.close()


def test_a_killed_worker_is_connection_lost_and_the_parent_lives_on(silent_controller):
    robot = URRobot(silent_controller, name="ur-test", connect_timeout_s=30.0)
    killed = []

    def kill_the_worker():
        deadline = time.monotonic() + 20.0
        while robot.worker_pid is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # let it get into ur-rtde's constructor
        killed.append(robot.worker_pid)
        os.kill(robot.worker_pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_the_worker, daemon=True)
    killer.start()
    with pytest.raises(ConnectionLost, match=r"killed by signal SIGKILL"):
        robot.connect()
    killer.join(5.0)
    assert killed and robot.worker_pid is None
    with pytest.raises(ConnectionLost, match=r"connect"):
        robot.move_linear(np.eye(4), 100.0)
    with pytest.raises(ConnectionLost):
        robot.stop()
    robot.close()
    robot.close()
    with pytest.raises(ConnectionLost, match=r"after close"):
        robot.connect()


def test_the_parent_never_imports_ur_rtde():
    code = (
        "import sys\n"
        "from drivers.errors import ConnectionLost\n"
        "from drivers.ur import URRobot\n"
        "if __name__ == '__main__':\n"
        "    robot = URRobot('127.0.0.3', connect_timeout_s=15.0)\n"
        "    try:\n"
        "        robot.connect()\n"
        "    except ConnectionLost as exc:\n"
        "        print('lost:', exc)\n"
        "    robot.close()\n"
        "    print(sorted(m for m in sys.modules if m.startswith(('rtde', 'dashboard_client', 'script_client'))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "lost:" in out.stdout and "Could not connect" in out.stdout
    assert out.stdout.strip().splitlines()[-1] == "[]"
