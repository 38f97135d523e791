"""The UR driver end to end: the real ur-rtde, through :class:`URRobot` and its worker process, against the
project's UR controller emulator (:mod:`drivers.emulators.ur_controller`; ``docs/protocols/ur_rtde.md``).

The emulator runs in this process, in threads; ur-rtde runs in the driver's worker process (its constructors
hold the GIL while they wait, so it must not share a process with the emulator). ur-rtde's ports are fixed
(29999, 30004, 30003), so each emulator takes an address of its own on the loopback network (127.0.0.10 and up,
the first whose ports are free): two test runs on one machine, or a controller emulator someone runs by hand on
127.0.0.1, do not collide, and ur-rtde's remote-control check (skipped only for 127.0.0.1) is exercised too. Two
emulators run for the module: PolyScope 5.11 (UR10e), and CB3 3.14 (UR10) for the controller that cannot
tell reachability. Moves run in real time (``time_scale=1``), the protective stop stays locked for 1 s
(``unlock_delay_s``; 5 s on a robot: the driver's retry is the same). Each test starts from the same joints, no
stop and the control script running; most share one session (connected again when a test loses it), the
tests that need other driver options, a first connect or the command line make their own. Nothing here waits
without a deadline.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import socket
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.emulators.ur_controller import HOME_Q, STOPPED, URController
from drivers.errors import ConnectionLost, DriverError, DriverTimeout, MotionRefused, SafetyStop
from drivers.ur import URRobot
from vision.poses import make_pose, pose_difference

pytestmark = pytest.mark.slow  # real worker processes and ur-rtde's own waits: about 50 s for the module

NEW_VERSION = "5.11.1.108318"
OLD_VERSION = "3.14.3.1031232"
UNLOCK_DELAY_S = 1.0
WAIT_S = 10.0


def start_emulator(**options) -> URController:
    """A started emulator on the first loopback address whose ports are free: from 127.0.0.10 up (test_ur.py
    uses .2 and .3), starting where the process id says so parallel runs rarely try the same ones; .1 last."""
    first = os.getpid() % 240
    hosts = [f"127.0.0.{10 + (first + i) % 240}" for i in range(40)] + ["127.0.0.1"]
    errors = []
    for host in hosts:
        try:
            return URController(host, **options).start()
        except OSError as exc:
            errors.append(f"{host}: {exc}")
    pytest.fail("no loopback address with ur-rtde's ports free:\n" + "\n".join(errors[-5:]))


@pytest.fixture(scope="module")
def emulator():
    emu = start_emulator(polyscope_version=NEW_VERSION, time_scale=1.0, unlock_delay_s=UNLOCK_DELAY_S)
    yield emu
    emu.stop()


@pytest.fixture(scope="module")
def old_emulator():
    emu = start_emulator(polyscope_version=OLD_VERSION, time_scale=1.0, unlock_delay_s=UNLOCK_DELAY_S)
    yield emu
    emu.stop()


def wait_until_still(emulator: URController) -> None:
    assert emulator.wait_until(lambda: not emulator.state()["moving"], WAIT_S), "the emulated arm did not stop"


def fresh_robot(emulator: URController, **options) -> URRobot:
    """The emulator at rest at the home joints, no safety stop, and a connected robot with the bare flange."""
    wait_until_still(emulator)
    emulator.reset(HOME_Q)
    robot = URRobot(emulator.host, name="ur-emu", connect_timeout_s=15.0, **options)
    robot.connect()
    robot.set_tool("flange", np.eye(4))  # the controller keeps the TCP offset across sessions
    return robot


@pytest.fixture(scope="module")
def shared(emulator):
    """The module's session (``shared.robot``), made by :func:`robot` when none is open."""
    holder = SimpleNamespace(robot=None)
    yield holder
    if holder.robot is not None:
        holder.robot.close()


@pytest.fixture
def robot(shared, emulator):
    """The module's session, the arm at rest at the home joints, no stop, the control script running, the bare
    flange; connected again when an earlier test lost it (a connect and a close cost ur-rtde about 2 s)."""
    wait_until_still(emulator)
    emulator.reset(HOME_Q)
    if shared.robot is None:
        shared.robot = URRobot(emulator.host, name="ur-emu", connect_timeout_s=15.0)
    session = shared.robot
    if not session.connected:
        session.connect()
    elif not session.status()["program_running"]:
        session.unlock()
    session.set_tool("flange", np.eye(4))
    sees_now(session, emulator)
    return session


@pytest.fixture
def alone(shared):
    """No shared session: a controller takes one control interface at a time (the others get IN_USE)."""
    if shared.robot is not None:
        shared.robot.close()
        shared.robot = None


def sees_now(robot: URRobot, emulator: URController) -> None:
    """Wait until the driver's data is newer than this moment. "Fresh" means newer than the last sample, not newer
    than the request: a data package the controller made just before a reset can arrive after it, as fresh."""
    t = emulator.now()
    deadline = time.monotonic() + WAIT_S
    while robot.status()["controller_timestamp_s"] <= t:
        assert time.monotonic() < deadline, "the driver sees no data newer than the reset"


def dashboard(host: str, *requests: str) -> list[str]:
    """Requests to the dashboard server on a plain socket, as an operator's tool sends them; the replies."""
    with socket.create_connection((host, 29999), timeout=3.0) as sock:
        stream = sock.makefile("rwb", buffering=0)
        stream.readline()  # the banner
        replies = []
        for request in requests:
            sock.sendall(request.encode() + b"\n")
            replies.append(stream.readline().decode().strip())
        return replies


def emulator_T(emulator: URController) -> np.ndarray:
    """The emulator's TCP as a 4x4 pose in mm (converted here, independently of the driver)."""
    tcp = emulator.tcp_pose()
    return make_pose(Rotation.from_rotvec(tcp[3:]), np.asarray(tcp[:3]) * 1000.0)


def commands_since(emulator: URController, mark: int) -> list[dict]:
    return emulator.commands[mark:]


def _rz(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def _close_to(T_a: np.ndarray, T_b: np.ndarray, mm: float = 0.1, deg: float = 0.05) -> bool:
    d_mm, d_deg = pose_difference(T_a, T_b)
    return d_mm <= mm and d_deg <= deg


# -- connect, state, motion ----------------------------------------------------------------------------------------
def test_connect_reports_what_the_emulator_simulates(robot, emulator):
    state = emulator.state()
    assert state["control_script"] and state["program"] == "rtde_control"  # ur-rtde's script, uploaded, running
    assert _close_to(robot.tcp_pose(), emulator_T(emulator), mm=1e-3, deg=1e-3)
    assert robot.joints_deg() == pytest.approx(np.degrees(emulator.joints()), abs=1e-3)
    status = robot.status()
    assert (status["robot_mode"], status["safety_mode"], status["runtime_state"]) == (7, 1, 2)
    assert status["program_running"] and status["connected"] and status["fresh"]
    assert not status["protective_stopped"] and not status["emergency_stopped"]
    assert status["controller_timestamp_s"] > 0 and status["reachability_check"] == "inverse kinematics"
    ping = robot.ping()
    assert ping["controller_version"] == NEW_VERSION and ping["round_trip_ms"] > 0  # PolyscopeVersion, parsed
    assert robot.controller_version == NEW_VERSION and robot.reachability_check == "inverse kinematics"
    assert ("PolyscopeVersion", f"URSoftware {NEW_VERSION} (Mar 22 2021)") in emulator.dashboard_log
    robot.stop()  # nothing moves: harmless
    assert robot.status()["program_running"]


def test_move_linear_reaches_the_target(robot, emulator):
    start = robot.tcp_pose()
    target = start @ make_pose(_rz(15.0), [40.0, -30.0, 50.0])  # in the tool frame: 50 mm along the tool axis
    mark = len(emulator.commands)
    t0 = time.monotonic()
    robot.move_linear(target, 250.0)
    took_s = time.monotonic() - t0
    assert _close_to(emulator_T(emulator), target)
    assert _close_to(robot.tcp_pose(), target)
    moves = [c for c in commands_since(emulator, mark) if c["cmd"] == "movel"]
    assert len(moves) == 1 and (moves[0]["v"], moves[0]["a"]) == (pytest.approx(0.25), pytest.approx(0.5))  # m/s
    assert took_s >= moves[0]["duration_s"] > 0.5  # at the commanded speed: 15° at 0.25 rad/s, most of it


def test_move_joint_reaches_the_target(robot, emulator):
    start = robot.tcp_pose()
    target = make_pose(_rz(10.0) @ start[:3, :3], start[:3, 3] + [60.0, 40.0, -30.0])
    q_before = np.array(emulator.joints())
    mark = len(emulator.commands)
    robot.move_joint(target, 1500.0)
    assert _close_to(emulator_T(emulator), target)
    assert np.abs(np.array(emulator.joints()) - q_before).max() > 0.05
    (move,) = [c for c in commands_since(emulator, mark) if c["cmd"] == "movej_ik"]
    assert 0 < move["v"] <= 1.05  # rad/s of the leading joint


def test_set_tool_moves_the_reported_tcp_with_the_tool(robot, emulator):
    flange = robot.tcp_pose()
    T_flange_tcp = make_pose(_rz(90.0), [0.0, 0.0, 150.0])
    robot.set_tool("gripper", T_flange_tcp)
    assert emulator.state()["tcp_offset"] == pytest.approx([0, 0, 0.15, 0, 0, math.pi / 2])
    assert _close_to(robot.tcp_pose(), flange @ T_flange_tcp, mm=0.01, deg=0.01)
    assert _close_to(emulator_T(emulator), flange @ T_flange_tcp, mm=0.01, deg=0.01)
    target = robot.tcp_pose()
    target[2, 3] -= 50.0
    robot.move_linear(target, 200.0)  # a target for the gripper's TCP
    assert _close_to(emulator_T(emulator), target)
    assert robot.status()["tool"] == "gripper"


def test_digital_outputs_standard_configurable_and_tool(robot, emulator):
    for channel in (3, 9, 16, 17):
        robot.set_digital_output(channel, True)
        assert robot.digital_output(channel) is True
        assert emulator.state()["digital_outputs"] >> channel & 1 == 1
        robot.set_digital_output(channel, False)
        assert robot.digital_output(channel) is False
        assert emulator.state()["digital_outputs"] >> channel & 1 == 0


def test_digital_inputs_a_vacuum_sensor_wired_to_its_valve(robot, emulator):
    emulator.wire_input(2, 0)  # the vacuum switch on input 2 closes when the valve on output 0 opens
    emulator.set_input(17, True)  # tool input 1, held high
    try:
        assert robot.digital_input(2) is False
        robot.set_digital_output(0, True)
        assert robot.digital_input(2) is True and robot.digital_input(17) is True
        robot.set_digital_output(0, False)
        assert robot.digital_input(2) is False
        assert [robot.digital_input(ch) for ch in (0, 8, 16)] == [False, False, False]
    finally:
        emulator.set_input(2, False)
        emulator.set_input(17, False)


# -- safety stops and recovery -------------------------------------------------------------------------------------
def test_a_protective_stop_refuses_moves_until_unlock(robot, emulator):
    target = robot.tcp_pose()
    target[2, 3] -= 60.0
    emulator.protective_stop()
    with pytest.raises(SafetyStop, match=r"protective stop") as info:
        robot.move_linear(target, 200.0)
    assert info.value.kind == "protective"
    status = robot.status()
    assert status["protective_stopped"] and status["safety_mode_name"] == "PROTECTIVE_STOP"
    done = robot.unlock()  # the controller refuses for UNLOCK_DELAY_S after the stop: retried
    assert "unlocked the protective stop" in done["done"] and done["program_running"]
    assert [reply for request, reply in emulator.dashboard_log if request == "unlock protective stop"][-1] == (
        "Protective stop releasing"
    )
    robot.move_linear(target, 200.0)
    assert _close_to(emulator_T(emulator), target)


def test_a_protective_stop_during_a_move_is_a_safety_stop(robot, emulator):
    start = robot.tcp_pose()
    target = start.copy()
    target[2, 3] -= 300.0  # about 2 s at 150 mm/s
    threading.Timer(0.5, emulator.protective_stop).start()
    with pytest.raises(SafetyStop, match=r"protective stop"):
        robot.move_linear(target, 150.0)
    stopped_at = emulator_T(emulator)
    assert pose_difference(stopped_at, target)[0] > 50.0 and pose_difference(stopped_at, start)[0] > 1.0
    robot.unlock()
    robot.move_linear(target, 300.0)
    assert _close_to(emulator_T(emulator), target)


def test_an_emergency_stop_is_not_unlocked_from_here(robot, emulator):
    target = robot.tcp_pose()
    target[2, 3] -= 60.0
    emulator.emergency_stop()
    with pytest.raises(SafetyStop, match=r"emergency stop") as info:
        robot.move_linear(target, 200.0)
    assert info.value.kind == "emergency"
    with pytest.raises(SafetyStop, match=r"release the emergency stop button, power on and release the brakes"):
        robot.unlock()
    # the operator releases the button, then powers on and releases the brakes (through the dashboard here)
    emulator.release_emergency_stop()
    assert dashboard(emulator.host, "power on", "brake release", "robotmode") == [
        "Powering on",
        "Brake releasing",
        "Robotmode: RUNNING",
    ]
    with pytest.raises(DriverError, match=r"control script is not running"):
        robot.move_linear(target, 200.0)
    assert "uploaded the control script again" in robot.unlock()["done"]
    robot.move_linear(target, 200.0)
    assert _close_to(emulator_T(emulator), target)


def test_an_unreachable_target_is_refused_before_anything_moves(robot, emulator):
    q_before = emulator.joints()
    far = robot.tcp_pose()
    far[:3, 3] = [3000.0, 0.0, 500.0]
    mark = len(emulator.commands)
    with pytest.raises(MotionRefused, match=r"no inverse kinematics solution") as info:
        robot.move_linear(far, 200.0)
    assert info.value.pose == pytest.approx(far)
    with pytest.raises(MotionRefused, match=r"no inverse kinematics solution"):
        robot.move_joint(far, 200.0)
    asked = [c for c in commands_since(emulator, mark) if c["cmd"] == "get_inverse_kin_has_solution"]
    assert [c["result"] for c in asked] == [False, False]  # the controller answered, and said no
    assert not {c["cmd"] for c in commands_since(emulator, mark)} & {"movel", "movej_ik", "get_inverse_kin"}
    assert emulator.joints() == q_before and robot.status()["program_running"]


def test_a_path_through_a_singularity_stops_the_script_until_unlock(robot, emulator):
    start = robot.tcp_pose()
    across = start.copy()
    across[:3, 3] = [690.0, 170.0, 677.0]  # reachable, but the straight line passes the base axis
    with pytest.raises(MotionRefused, match=r"stopped the control script: unreachable pose or singularity"):
        robot.move_linear(across, 500.0)
    assert emulator.state()["runtime_state"] == STOPPED
    assert any("singularity" in m for m in emulator.messages)
    with pytest.raises(DriverError, match=r"control script is not running.*cell robot unlock"):
        robot.move_linear(start, 200.0)
    assert "uploaded the control script again" in robot.unlock()["done"]
    robot.move_linear(start, 1000.0)
    assert _close_to(emulator_T(emulator), start)


# -- a controller that cannot tell reachability ----------------------------------------------------------------------
def test_an_old_controller_checks_targets_against_the_limits_and_says_so_once(old_emulator, caplog):
    caplog.set_level(logging.WARNING, logger="drivers.ur")
    robot = fresh_robot(old_emulator)
    try:
        assert robot.ping()["controller_version"] == OLD_VERSION
        assert robot.reachability_check == "safety limits" == robot.status()["reachability_check"]
        mark = len(old_emulator.commands)
        q_before = old_emulator.joints()
        far = robot.tcp_pose()
        far[:3, 3] = [3000.0, 0.0, 500.0]
        with pytest.raises(MotionRefused, match=r"3041 mm from the robot's base, beyond the arm's reach of 1300 mm"):
            robot.move_linear(far, 200.0)
        column = robot.tcp_pose()
        column[:3, 3] = [50.0, 0.0, 500.0]  # within the reach, but over the base: no inverse kinematics
        with pytest.raises(MotionRefused, match=r"outside the robot's safety limits"):
            robot.move_joint(column, 200.0)
        assert old_emulator.joints() == q_before
        target = robot.tcp_pose()
        target[:3, 3] += [30.0, 20.0, -40.0]
        robot.move_linear(target, 200.0)
        assert _close_to(emulator_T(old_emulator), target)
        asked = {c["cmd"] for c in commands_since(old_emulator, mark)}
        assert "is_within_safety_limits" in asked and not any(a.startswith("get_inverse_kin_has") for a in asked)
    finally:
        robot.close()
    notes = [r.getMessage() for r in caplog.records if "cannot tell whether a target is reachable" in r.getMessage()]
    assert notes == [
        f"ur-emu: the controller cannot tell whether a target is reachable: PolyScope {OLD_VERSION} has no "
        "get_inverse_kin_has_solution (5.10 or later on e-Series, 3.15 or later on CB3); targets are checked against "
        "the safety limits instead (the controller's isPoseWithinSafetyLimits, the flange within 1300 mm of the "
        "base, joints within ±360°)"
    ]


# -- lost connections, crashes, deadlines --------------------------------------------------------------------------
def test_a_dropped_rtde_connection_is_connection_lost_and_connect_starts_afresh(robot, emulator):
    assert emulator.drop_connections() >= 2  # the receive, control and IO interfaces' connections
    deadline = time.monotonic() + 8.0  # it crashed 0.7 to 2.9 s after the drop (docs/protocols/ur_rtde.md, 6)
    while robot.connected and time.monotonic() < deadline:  # give ur-rtde's auto-reconnect its chance to crash
        time.sleep(0.05)
    with pytest.raises(ConnectionLost, match=r"SIGSEGV|RTDE connection to the controller is down|no fresh data"):
        robot.tcp_pose()
    # this process is alive (the worker crashed or was killed), and the session stays lost until connect()
    assert robot.worker_pid is None
    with pytest.raises(ConnectionLost, match=r"call connect\(\)"):
        robot.move_linear(np.eye(4), 100.0)
    robot.connect()
    assert _close_to(robot.tcp_pose(), emulator_T(emulator), mm=1e-3, deg=1e-3)
    target = robot.tcp_pose()
    target[0, 3] += 40.0
    robot.move_linear(target, 200.0)
    assert _close_to(emulator_T(emulator), target)


def test_a_killed_worker_is_connection_lost_and_connect_starts_afresh_with_the_tool(robot, emulator):
    T_flange_tcp = make_pose(np.eye(3), [0.0, 0.0, 120.0])
    robot.set_tool("gripper", T_flange_tcp)
    os.kill(robot.worker_pid, signal.SIGKILL)
    with pytest.raises(ConnectionLost, match=r"killed by signal SIGKILL"):
        robot.tcp_pose()
    with pytest.raises(ConnectionLost, match=r"lost"):
        robot.status()
    other = URRobot(emulator.host, name="ur-other", connect_timeout_s=15.0)  # meanwhile, someone sets another TCP
    other.connect()
    other.set_tool("flange", np.eye(4))
    other.close()
    robot.connect()
    assert robot.status()["program_running"]
    assert emulator.state()["tcp_offset"] == pytest.approx([0, 0, 0.12, 0, 0, 0])  # the tool, set again
    assert _close_to(robot.tcp_pose(), emulator_T(emulator), mm=1e-3, deg=1e-3)


def test_a_move_past_its_deadline_is_a_timeout_and_the_program_is_stopped(emulator, alone):
    robot = fresh_robot(emulator, command_timeout_s=1.0, motion_timeout_factor=0.1)
    try:
        start = robot.tcp_pose()
        target = start.copy()
        target[2, 3] -= 300.0  # about 10 s at 30 mm/s; the deadline is a tenth of that plus 1 s
        with pytest.raises(DriverTimeout, match=r"was killed; the program on the controller was stopped"):
            robot.move_linear(target, 30.0)
        wait_until_still(emulator)
        assert emulator.state()["runtime_state"] == STOPPED
        assert ("stop", "Stopped") in emulator.dashboard_log
        assert pose_difference(emulator_T(emulator), target)[0] > 50.0  # it stopped on the way
        with pytest.raises(ConnectionLost, match=r"did not answer move_linear"):
            robot.tcp_pose()
        robot.connect()
        robot.move_linear(start, 1000.0)
        assert _close_to(emulator_T(emulator), start)
    finally:
        robot.close()


# -- the command line on a UR ----------------------------------------------------------------------------------------
def test_cell_robot_commands_on_a_ur(emulator, alone, capsys):
    import json

    from cell.cli import main

    url = f"ur://{emulator.host}"
    wait_until_still(emulator)
    emulator.reset(HOME_Q)
    assert main(["robot", "ping", url]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["robot"] == url and out["round_trip_ms"]["controller_version"] == NEW_VERSION
    assert main(["robot", "pose", url]) == 0
    pose = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    here = emulator_T(emulator)
    assert (pose["x"], pose["y"], pose["z"]) == pytest.approx(tuple(here[:3, 3]), abs=0.01)
    target = [pose["x"] + 30.0, pose["y"], pose["z"] - 20.0, pose["roll"], pose["pitch"], pose["yaw"]]
    assert main(["robot", "move", url, *map(str, target), "--speed-mm-s", "80", "--yes"]) == 0
    moved = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (moved["x"], moved["z"]) == pytest.approx((target[0], target[2]), abs=0.1)
    emulator.protective_stop()
    assert main(["robot", "unlock", url]) == 0
    unlocked = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert unlocked["unlocked"] is True and unlocked["status"]["program_running"]


def test_connecting_to_a_protectively_stopped_robot_says_so_and_unlock_recovers_it(emulator, alone):
    wait_until_still(emulator)
    emulator.reset(HOME_Q)
    emulator.protective_stop()
    robot = URRobot(emulator.host, name="ur-emu", connect_timeout_s=15.0)
    try:
        with pytest.raises(SafetyStop, match=r"protective stop, so the control script cannot start") as err:
            robot.connect()  # ur-rtde waits 5 s for its script, which the controller does not start
        assert err.value.kind == "protective"
        done = robot.unlock()  # the operator's recovery, from no session at all
        assert "unlocked the protective stop" in done["done"]
        assert robot.status()["program_running"] and not robot.status()["protective_stopped"]
        assert robot.controller_version == NEW_VERSION and robot.reachability_check == "inverse kinematics"
        here = robot.tcp_pose()
        robot.set_tool("flange", np.eye(4))
        robot.move_linear(here @ make_pose(np.eye(3), [0.0, 0.0, 20.0]), 100.0)
    finally:
        robot.close()
