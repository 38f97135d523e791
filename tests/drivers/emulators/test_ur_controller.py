"""The UR controller emulator (``drivers/emulators/ur_controller.py``; ``docs/protocols/ur_rtde.md``) seen from
raw sockets, its kinematics, and once with the real ur-rtde (in a subprocess: its constructors hold the GIL
while they wait for the controller, which runs in this process).

Raw-socket tests take free ports on 127.0.0.1 (the emulator's ports are options); the ones that need ur-rtde's
fixed ports take a loopback address of their own (127.0.0.10 and up). Nothing waits without a deadline; where
the controller's time matters (the protective stop's lock) it runs on a :class:`FakeClock`.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fake_clock import FakeClock
from helpers import cli_process

from drivers.emulators.ur_controller import (
    HOME_Q,
    MODELS,
    PLAYING,
    STOPPED,
    URController,
    Version,
    compile_errors,
    field_type,
    forward_kinematics,
    inverse_kinematics,
    main,
    matrix_from_pose,
    nearest_solution,
    parse_program,
    pose_from_matrix,
    rtde_package,
)

REPO = Path(__file__).resolve().parents[3]
WAIT_S = 10.0
FREE_PORTS = {"dashboard_port": 0, "rtde_port": 0, "script_ports": (0, 0, 0)}

# A control script shaped like ur-rtde's (a main loop reading the command register, one branch a command), written
# here: the emulator recognises the shape, and each command acts only if its branch calls the URScript function.
CONTROL_SCRIPT = """def rtde_control():
    global reg_offset_float = # float register offset
0    global reg_offset_int = # int register offset
0
    def rtde_cmd():
        return read_input_integer_register(0 + reg_offset_int)
    end
    def process_cmd(cmd):
        if cmd == 3:
            textmsg("movel")
            movel(pose, a=acceleration, v=velocity)
        elif cmd == 36:
            safe = is_within_safety_limits(pose)
            write_output_integer_register(1, safe)
        elif cmd == 60:
            textmsg("get_inverse_kin_has_solution_default")
{has_solution}        elif cmd == 255:
            textmsg("stop")
        end
        return cmd != 255
    end
    keep_running = True
    while keep_running:
        cmd = rtde_cmd()
        if cmd == 24 or cmd == 11:
            keep_running = process_cmd(cmd)
        end
        sync()
    end
end
"""
HAS_SOLUTION = "            write_output_integer_register(1, get_inverse_kin_has_solution(x))\n"
FAR = [3.0, 0.0, 0.5, math.pi, 0.0, 0.0]


def eventually(predicate, timeout_s: float = WAIT_S) -> bool:
    """Poll ``predicate`` (which may read sockets: not under the emulator's lock, as ``wait_until`` would)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def control_script(has_solution: bool = True) -> str:
    return CONTROL_SCRIPT.replace("{has_solution}", HAS_SOLUTION if has_solution else "")


def start_on_own_address(**options) -> URController:
    """An emulator on ur-rtde's fixed ports, on the first loopback address from 127.0.0.10 up that has them free
    (tests/drivers/test_ur.py uses .2 and .3)."""
    first = (os.getpid() + 97) % 240
    errors = []
    for i in range(40):
        host = f"127.0.0.{10 + (first + i) % 240}"
        try:
            return URController(host, **options).start()
        except OSError as exc:
            errors.append(f"{host}: {exc}")
    pytest.fail("no loopback address with ur-rtde's ports free:\n" + "\n".join(errors[-5:]))


@pytest.fixture
def emu():
    with URController(time_scale=0.0, **FREE_PORTS) as emulator:
        yield emulator


# -- a raw RTDE client -----------------------------------------------------------------------------------------------
class Rtde:
    """One RTDE connection, spoken by hand: packages out, replies and data packages in."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.sock = socket.create_connection((host, port), timeout=WAIT_S)
        self.buffer = b""

    def close(self) -> None:
        self.sock.close()

    def send(self, kind: str, payload: bytes = b"") -> None:
        self.sock.sendall(rtde_package(ord(kind), payload))

    def receive(self) -> tuple[str, bytes]:
        while True:
            if len(self.buffer) >= 3:
                size, kind = struct.unpack_from(">HB", self.buffer)
                if len(self.buffer) >= size:
                    payload, self.buffer = self.buffer[3:size], self.buffer[size:]
                    return chr(kind), payload
            data = self.sock.recv(65536)
            assert data, "the emulator closed the connection"
            self.buffer += data

    def ask(self, kind: str, payload: bytes = b"") -> bytes:
        """A request and its reply (data packages in between are skipped)."""
        self.send(kind, payload)
        while True:
            got, reply = self.receive()
            if got == kind:
                return reply

    def handshake(self) -> None:
        assert self.ask("V", struct.pack(">H", 2)) == b"\x01"

    def outputs(self, names: list[str], frequency: float = 125.0) -> tuple[int, list[str]]:
        reply = self.ask("O", struct.pack(">d", frequency) + ",".join(names).encode())
        return reply[0], reply[1:].decode().split(",")

    def inputs(self, names: list[str]) -> tuple[int, list[str]]:
        reply = self.ask("I", ",".join(names).encode())
        return reply[0], reply[1:].decode().split(",")

    def data(self, fmt: str) -> tuple:
        """The next data package, unpacked (``fmt`` after the recipe id)."""
        while True:
            kind, payload = self.receive()
            if kind == "U":
                return struct.unpack(">B" + fmt, payload)


@pytest.fixture
def rtde(emu):
    clients: list[Rtde] = []

    def connect() -> Rtde:
        client = Rtde(emu.ports["rtde"])
        client.handshake()
        clients.append(client)
        return client

    yield connect
    for client in clients:
        client.close()


def dashboard(port: int, *requests: str, host: str = "127.0.0.1") -> list[str]:
    """The banner, then the reply to each request."""
    with socket.create_connection((host, port), timeout=WAIT_S) as sock:
        stream = sock.makefile("rwb", buffering=0)
        replies = [stream.readline().decode().strip()]
        for request in requests:
            sock.sendall(request.encode() + b"\n")
            replies.append(stream.readline().decode().strip())
        return replies


def upload(emu: URController, text: str, port: str = "realtime") -> None:
    """Send a program to a script port, as ur-rtde does, and wait until the controller took it."""
    before = len(emu.scripts)
    with socket.create_connection(("127.0.0.1", emu.ports[port]), timeout=WAIT_S) as sock:
        sock.sendall(text.encode())
    assert emu.wait_until(lambda: len(emu.scripts) > before, WAIT_S)
    assert text.startswith("def ") <= (emu.scripts[-1] == text)  # a program is kept as it came


# -- kinematics ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", sorted(MODELS))
def test_inverse_kinematics_inverts_forward_kinematics(model):
    arm = MODELS[model]
    rng = np.random.default_rng(7)
    for q in rng.uniform(-math.pi, math.pi, (200, 6)):
        T = forward_kinematics(q, arm)
        solutions = inverse_kinematics(T, arm)
        assert 1 <= len(solutions) <= 8
        for solution in solutions:
            assert forward_kinematics(solution, arm) == pytest.approx(T, abs=1e-6)
        wrapped = [np.abs((s - q + math.pi) % (2 * math.pi) - math.pi).max() for s in solutions]
        assert min(wrapped) < 1e-6  # the joints we started from are one of them


def test_out_of_reach_and_over_the_base_have_no_solution():
    arm = MODELS["UR10e"]
    assert inverse_kinematics(matrix_from_pose([3.0, 0.0, 0.5, math.pi, 0, 0]), arm) == []
    assert inverse_kinematics(matrix_from_pose([0.05, 0.0, 0.5, math.pi, 0, 0]), arm) == []  # inside the column


def test_the_nearest_solution_keeps_the_joints_near_and_within_360_degrees():
    arm = MODELS["UR10e"]
    near = np.array([6.0, -1.5, 1.5, -1.5, -1.5, -6.0])  # two joints past a full turn
    T = forward_kinematics(near + 0.01, arm)
    q = nearest_solution(inverse_kinematics(T, arm), near)
    assert q == pytest.approx(near + 0.01, abs=1e-6) and np.all(np.abs(q) <= 2 * math.pi)
    assert nearest_solution([], near) is None


def test_pose_conversion_round_trip():
    pose = [0.4, -0.2, 0.3, 0.1, -2.0, 0.5]
    assert pose_from_matrix(matrix_from_pose(pose)) == pytest.approx(pose)


# -- versions and what they have -------------------------------------------------------------------------------------
def test_versions_and_the_fields_and_functions_they_have():
    e, cb3, old_cb3 = Version.parse("5.11.1.108318"), Version.parse("3.15.7"), Version.parse("3.14.3.1031232")
    assert (str(e), str(cb3)) == ("5.11.1.108318", "3.15.7.0")
    with pytest.raises(ValueError, match=r"not a controller version"):
        Version.parse("5.x")
    assert field_type("actual_q", old_cb3, output=True) == "VECTOR6D"
    assert field_type("ft_raw_wrench", e, output=True) == "VECTOR6D"
    assert field_type("ft_raw_wrench", cb3, output=True) is None  # e-Series only
    assert field_type("payload_inertia", cb3, output=True) == "VECTOR6D"
    assert field_type("payload_inertia", old_cb3, output=True) is None
    assert field_type("input_int_register_30", Version(3, 8), output=False) is None  # the upper range: 3.9 / 5.3
    assert field_type("standard_digital_output", e, output=False) == "UINT8"
    assert field_type("actual_q", e, output=False) is None and field_type("nonsense", e, output=True) is None
    script = control_script(has_solution=True)
    assert compile_errors(script, e) == [] and compile_errors(script, cb3) == []
    assert compile_errors(script, old_cb3) == ["get_inverse_kin_has_solution() needs PolyScope 5.10 / CB3 3.15"]
    assert compile_errors(control_script(has_solution=False), old_cb3) == []


def test_the_control_script_is_recognised_with_its_offsets_branches_and_realtime_commands():
    program = parse_program(control_script().replace("# float register offset\n0", "# float register offset\n24"))
    assert program.control_script and program.name == "rtde_control"
    assert (program.float_offset, program.int_offset) == (24, 0)
    assert sorted(program.branches) == [3, 36, 60, 255] and program.realtime == frozenset({24, 11})
    assert program.calls(60, "get_inverse_kin_has_solution")  # a call, not the textmsg naming it
    assert not parse_program(control_script(has_solution=False)).calls(60, "get_inverse_kin_has_solution")
    assert not parse_program("def hello():\n  textmsg(1)\nend\n").control_script


# -- the dashboard server ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("version", "polyscope", "remote"),
    [
        ("5.11.1.108318", "URSoftware 5.11.1.108318 (Mar 22 2021)", "true"),
        ("3.14.3.1031232", "URSoftware 3.14.3.1031232 (Jan 28 2021)", "could not understand: 'is in remote control'"),
    ],
)
def test_dashboard_replies(version, polyscope, remote):
    with URController(polyscope_version=version, **FREE_PORTS) as emu:
        replies = dashboard(
            emu.ports["dashboard"],
            "PolyscopeVersion",
            "robotmode",
            "safetymode",
            "programState",
            "running",
            "is in remote control",
            "get robot model",
            "stop",
            "pause",
            "play",
            "load /programs/x.urp",
            "frobnicate",
        )
    assert replies == [
        "Connected: Universal Robots Dashboard Server",
        polyscope,
        "Robotmode: RUNNING",
        "Safetymode: NORMAL",
        "STOPPED <unnamed>",
        "Program running: false",
        remote,
        "UR10",
        "Stopped",  # also when nothing runs: ur-rtde stops its script first, then asks the dashboard and expects this
        "Failed to execute: pause",
        "Failed to execute: play",
        "File not found: /programs/x.urp",
        "could not understand: 'frobnicate'",
    ]
    assert ("robotmode", "Robotmode: RUNNING") in emu.dashboard_log


def test_local_control_refuses_what_changes_the_robot_and_ignores_programs():
    with URController(remote_control=False, **FREE_PORTS) as emu:
        replies = dashboard(emu.ports["dashboard"], "is in remote control", "power on", "robotmode")
        assert replies[1:3] == [
            "false",
            "Command is not allowed due to safety reasons. Please switch robot to Remote Control mode.",
        ]
        upload(emu, control_script())
        assert emu.state()["program"] is None and "local control" in emu.messages[-1]


def test_a_protective_stop_stays_locked_for_the_delay_then_unlocks():
    clock = FakeClock(100.0)
    with URController(unlock_delay_s=5.0, clock=clock, **FREE_PORTS) as emu:
        emu.protective_stop("a test")
        port = emu.ports["dashboard"]
        assert dashboard(port, "safetymode", "unlock protective stop")[1:] == [
            "Safetymode: PROTECTIVE_STOP",
            "Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective stop "
            "before unlocking",
        ]
        clock.advance(5.0)
        assert dashboard(port, "close safety popup", "unlock protective stop", "safetymode")[1:] == [
            "closing safety popup",
            "Protective stop releasing",
            "Safetymode: NORMAL",
        ]
        assert emu.popup is None


def test_after_an_emergency_stop_the_arm_needs_power_and_brakes():
    with URController(**FREE_PORTS) as emu:
        emu.emergency_stop()
        port = emu.ports["dashboard"]
        assert dashboard(port, "power on", "robotmode")[1:] == ["Failed to execute: power on", "Robotmode: POWER_OFF"]
        emu.release_emergency_stop()
        assert dashboard(port, "brake release", "power on", "robotmode", "brake release", "robotmode")[1:] == [
            "Failed to execute: brake release",
            "Powering on",
            "Robotmode: IDLE",
            "Brake releasing",
            "Robotmode: RUNNING",
        ]


# -- RTDE ----------------------------------------------------------------------------------------------------------
def test_rtde_versions_and_recipe_setup(emu, rtde):
    client = rtde()
    assert client.ask("V", struct.pack(">H", 3)) == b"\x00"  # protocol 3 refused, 2 kept
    assert struct.unpack(">IIII", client.ask("v")) == (5, 11, 1, 108318)
    assert client.outputs(["timestamp", "actual_q", "robot_mode", "runtime_state", "actual_digital_output_bits"]) == (
        1,
        ["DOUBLE", "VECTOR6D", "INT32", "UINT32", "UINT64"],
    )
    assert client.outputs(["timestamp", "no_such_field"]) == (0, ["DOUBLE", "NOT_FOUND"])
    assert client.outputs(["timestamp"], frequency=1000.0)[0] == 0  # above the controller's 500 Hz
    assert client.inputs(["input_int_register_0", "input_double_register_5"]) == (1, ["INT32", "DOUBLE"])
    assert client.inputs(["input_int_register_1,"])[0] == 2  # ids count per connection; a trailing comma is fine


def test_rtde_streams_data_at_the_requested_frequency(emu, rtde):
    client = rtde()
    assert client.outputs(["timestamp", "actual_q", "robot_mode", "safety_status_bits"], frequency=125.0)[0] == 1
    assert client.ask("S") == b"\x01"
    packages = [client.data("d6diI") for _ in range(12)]
    assert {p[0] for p in packages} == {1}
    stamps = np.array([p[1] for p in packages])
    assert np.median(np.diff(stamps)) == pytest.approx(1 / 125, rel=0.2)  # the controller's clock, 8 ms apart
    assert list(packages[-1][2:8]) == pytest.approx(HOME_Q)
    assert packages[-1][8:] == (7, 1)  # RUNNING; safety status bit 0, normal
    assert client.ask("P") == b"\x01"


def test_an_input_belongs_to_one_connection_until_it_closes(emu, rtde):
    first, second = rtde(), rtde()
    assert first.inputs(["input_int_register_0", "standard_digital_output"])[0] == 1
    assert second.inputs(["input_int_register_0"]) == (0, ["IN_USE"])
    assert second.inputs(["input_int_register_1"])[0] == 1
    first.close()
    assert eventually(lambda: second.inputs(["input_int_register_0"])[0] != 0)


def test_digital_outputs_by_mask_and_an_input_wired_to_an_output(emu, rtde):
    io, reader = rtde(), rtde()
    recipe, _ = io.inputs(["standard_digital_output_mask", "standard_digital_output", "tool_digital_output_mask"])
    assert reader.outputs(["actual_digital_output_bits", "actual_digital_input_bits"])[0] == 1
    reader.ask("S")
    emu.wire_input(2, 3)  # input 2 follows output 3
    emu.set_input(17, True)
    io.ask("S")
    io.send("U", struct.pack(">BBBB", recipe, 0b1010, 0b1111, 0))  # mask 1 and 3: set 1 and 3, 0 and 2 untouched
    assert emu.wait_until(lambda: emu.state()["digital_outputs"] == 0b1010, WAIT_S)
    assert eventually(lambda: reader.data("QQ")[1:] == (0b1010, (1 << 17) | (1 << 2)))
    io.send("U", struct.pack(">BBBB", recipe, 0b1000, 0, 0))  # clear 3 only
    assert eventually(lambda: reader.data("QQ")[1:] == (0b0010, 1 << 17))


# -- the control script ----------------------------------------------------------------------------------------------
class Script:
    """ur-rtde's side of the register protocol, by hand: a command and its arguments in, 2 = done, back to ready."""

    def __init__(self, rtde) -> None:
        self.client = rtde()
        recipe, _ = self.client.outputs(["runtime_state", "output_int_register_0", "output_int_register_1"], 500.0)
        assert recipe == 1
        self.command_recipe, _ = self.client.inputs(
            ["input_int_register_0"] + [f"input_double_register_{i}" for i in range(8)]
        )
        assert self.client.ask("S") == b"\x01"

    def state(self) -> tuple[int, int, int]:
        return self.client.data("Iii")[1:]

    def wait(self, predicate) -> tuple[int, int, int]:
        deadline = time.monotonic() + WAIT_S
        while True:
            state = self.state()
            if predicate(*state):
                return state
            assert time.monotonic() < deadline, f"the script did not get there: {state}"

    def run(self, cmd: int, *doubles: float) -> int:
        """One command: wait for done (2), clear, wait for ready (1); ``output_int_register_1`` as it was done."""
        args = list(doubles) + [0.0] * (8 - len(doubles))
        self.client.send("U", struct.pack(">Bi8d", self.command_recipe, cmd, *args))
        _, _, result = self.wait(lambda runtime, out0, out1: out0 == 2)
        self.client.send("U", struct.pack(">Bi8d", self.command_recipe, 0, *[0.0] * 8))
        self.wait(lambda runtime, out0, out1: out0 == 1)
        return result


@pytest.mark.parametrize("has_solution", [True, False], ids=["with the call", "the call dropped"])
def test_the_register_protocol_and_a_branch_without_its_call_leaving_a_stale_register(emu, rtde, has_solution):
    upload(emu, control_script(has_solution))
    script = Script(rtde)
    assert script.wait(lambda runtime, out0, out1: runtime == PLAYING and out0 == 1)
    home = emu.tcp_pose()
    assert script.run(36, *home) == 1  # is_within_safety_limits(home): 1
    if has_solution:
        assert script.run(60, *FAR) == 0  # the controller finds no solution
        assert script.run(60, *home) == 1
    else:
        assert script.run(60, *FAR) == 1  # "done", but nothing written: the 1 of the last command
        assert emu.commands[-1]["cmd"] == "get_inverse_kin_has_solution" and not emu.commands[-1]["implemented"]
    assert script.run(36, *FAR) == 0
    script.client.send("U", struct.pack(">Bi8d", script.command_recipe, 255, *[0.0] * 8))
    assert script.wait(lambda runtime, out0, out1: runtime == STOPPED)


def test_movel_runs_at_the_commanded_speed_in_simulated_time():
    with URController(time_scale=1.0, **FREE_PORTS) as emu:
        upload(emu, control_script())
        client = Rtde(emu.ports["rtde"])
        try:
            client.handshake()
            recipe, _ = client.inputs(["input_int_register_0"] + [f"input_double_register_{i}" for i in range(8)])
            client.ask("S")
            assert emu.wait_until(lambda: emu.state()["runtime_state"] == PLAYING, WAIT_S)
            target = emu.tcp_pose()
            target[2] -= 0.1
            client.send("U", struct.pack(">Bi8d", recipe, 3, *target, 0.25, 1.25))  # 100 mm at 0.25 m/s, 1.25 m/s²
            assert emu.wait_until(lambda: emu.state()["moving"], WAIT_S)
            (move,) = [c for c in emu.commands if c["cmd"] == "movel"]
            assert (move["v"], move["a"]) == (0.25, 1.25)
            assert move["duration_s"] == pytest.approx(0.1 / 0.25 + 0.25 / 1.25)  # d/v + v/a: it reaches 0.25 m/s
            assert eventually(lambda: target[2] + 0.01 < emu.tcp_pose()[2] < target[2] + 0.09)  # on the way
            assert emu.wait_until(lambda: not emu.state()["moving"], WAIT_S)
            assert emu.tcp_pose() == pytest.approx(target, abs=1e-9)
        finally:
            client.close()


def test_a_path_through_a_singularity_stops_the_program_where_it_fails(emu, rtde):
    upload(emu, control_script())
    script = Script(rtde)
    script.wait(lambda runtime, out0, out1: runtime == PLAYING and out0 == 1)
    home = emu.tcp_pose()
    across = [0.69, 0.17, 0.677, *home[3:]]  # the straight line passes the base axis
    script.client.send("U", struct.pack(">Bi8d", script.command_recipe, 3, *across, 0.5, 1.2))
    assert script.wait(lambda runtime, out0, out1: runtime == STOPPED)[1] == 1  # never done
    stopped_at = emu.tcp_pose()
    assert 0.2 < np.linalg.norm(np.subtract(stopped_at[:3], home[:3])) < 0.8  # part of the way (1.42 m)
    assert "singularity" in emu.messages[-1]


def test_a_script_the_controller_version_cannot_compile_never_runs():
    with URController(polyscope_version="3.14.3", **FREE_PORTS) as emu:
        upload(emu, control_script(has_solution=True))
        assert emu.state()["runtime_state"] == STOPPED and emu.state()["program"] is None
        assert "compile error" in emu.messages[-1] and "get_inverse_kin_has_solution" in emu.messages[-1]


def test_a_protective_stop_freezes_the_arm_and_stops_the_program(emu, rtde):
    upload(emu, control_script())
    script = Script(rtde)
    script.wait(lambda runtime, out0, out1: runtime == PLAYING)
    emu.protective_stop()
    assert script.wait(lambda runtime, out0, out1: runtime == STOPPED)
    state = emu.state()
    assert (state["safety_mode"], state["robot_mode"], state["moving"]) == (3, 7, False)
    upload(emu, control_script())  # refused while stopped: ur-rtde waits for it in vain
    assert emu.state()["program"] is None and "not started" in emu.messages[-1]


def test_a_simple_program_sets_outputs(emu):
    upload(emu, "def outputs():\n  set_standard_digital_out(2, True)\n  set_tool_digital_out(1, True)\nend\n")
    assert emu.wait_until(lambda: emu.state()["digital_outputs"] == (1 << 2) | (1 << 17), WAIT_S)
    upload(emu, "set_standard_digital_out(2, False)\n", port="secondary")  # one line: a program of its own
    assert emu.wait_until(lambda: emu.state()["digital_outputs"] == 1 << 17, WAIT_S)


# -- with the real ur-rtde ---------------------------------------------------------------------------------------------
UR_RTDE_CLIENT = """
import json, sys
import rtde_control, rtde_receive
host = sys.argv[1]
receive = rtde_receive.RTDEReceiveInterface(host)
control = rtde_control.RTDEControlInterface(host)
pose = receive.getActualTCPPose()
far = [3.0] + list(pose[1:])
out = {"safe": control.isPoseWithinSafetyLimits(pose), "far_has_solution": control.getInverseKinematicsHasSolution(far)}
out["far_safe"] = control.isPoseWithinSafetyLimits(far)
control.stopScript()
control.disconnect()
receive.disconnect()
print(json.dumps(out))
"""


@pytest.mark.slow  # ur-rtde in a process of its own
@pytest.mark.parametrize(
    ("version", "has_function", "far_has_solution"),
    [("3.14.3.1031232", False, True), ("3.15.7.106331", True, False)],
    ids=["CB3 3.14: the stale 1", "CB3 3.15: the answer"],
)
def test_ur_rtde_on_an_old_controller_reads_a_stale_register(version, has_function, far_has_solution):
    emu = start_on_own_address(polyscope_version=version, time_scale=0.0)
    try:
        out = subprocess.run(
            [sys.executable, "-c", UR_RTDE_CLIENT, emu.host], capture_output=True, text=True, timeout=60, cwd=REPO
        )
        assert out.returncode == 0, out.stderr[-2000:]
        assert json.loads(out.stdout.strip().splitlines()[-1]) == {
            "safe": True,
            "far_has_solution": far_has_solution,
            "far_safe": False,
        }
        assert ("get_inverse_kin_has_solution(" in emu.scripts[0]) is has_function  # ur-rtde's own filtering
    finally:
        emu.stop()


# -- command line ----------------------------------------------------------------------------------------------------
def test_cli_prints_where_it_listens_serves_and_stops_on_sigterm():
    command = [sys.executable, "-m", "drivers.emulators.ur_controller", "--dashboard-port", "0", "--rtde-port", "0"]
    command += ["--script-ports", "0", "0", "0", "--version", "3.14.3", "--time-scale", "0", "-v"]
    with cli_process(command, REPO) as proc:
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=WAIT_S)
        assert lines and lines[0].startswith("listening on 127.0.0.1 (dashboard "), lines
        assert lines[0].rstrip().endswith("UR10, PolyScope 3.14.3.0")
        port = int(lines[0].split("dashboard ")[1].split(",")[0])
        assert dashboard(port, "PolyscopeVersion")[1] == "URSoftware 3.14.3.0 (Jan 28 2021)"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=WAIT_S) == 0
        assert "PolyscopeVersion" in proc.stderr.read()


def test_cli_refuses_bad_input(capsys):
    assert main(["--version", "4.1", "--dashboard-port", "0"]) == 2
    assert "neither a CB3 (3.x) nor an e-Series (5.x)" in capsys.readouterr().err
    assert main(["--time-scale", "-1"]) == 2
    assert capsys.readouterr().err.startswith("ValueError: ")
