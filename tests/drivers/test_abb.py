"""The ABB driver against the project's emulator of the RAPID server, over a loopback socket.

Every test that talks to a server runs against both servers the emulator imitates: the project's
``drivers/rapid/SERVER.mod`` (its default) and the upstream open_abb server (``flavour="upstream"``);
a few are about what only one of them does. The protocol: ``docs/protocols/open_abb.md``.

No test measures wall time: where time matters (a move's duration, a reply timeout) the driver and the
server run on a :class:`FakeClock` the test moves, and the test waits for what the server records.
"""

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from fake_clock import FakeClock

from drivers.abb import ABBLogger, ABBRobot, format_request, parse_reply, pose_from_wire, pose_to_wire
from drivers.emulators.rapid_server import FLAVOURS, RapidServer
from drivers.errors import ConnectionLost, DriverError, DriverTimeout, MotionRefused, ProtocolError
from vision.poses import pose_difference, pose_from_xyzrpy

GRIPPER = pose_from_xyzrpy([0, 0, 220, 0, 0, 0])


@pytest.fixture(params=FLAVOURS)
def flavour(request) -> str:
    return request.param


@pytest.fixture
def server(flavour):
    with RapidServer(flavour=flavour, accept_delay_s=0.01, time_scale=0.0, logger_wait_s=0.01) as s:
        yield s


SERVER_MOD = pytest.mark.parametrize("flavour", ["server_mod"])
UPSTREAM = pytest.mark.parametrize("flavour", ["upstream"])


def _robot(server, **kw) -> ABBRobot:
    opts = {"reply_timeout_s": 0.5, "move_timeout_margin_s": 0.5, "logger_port": None} | kw
    r = ABBRobot("127.0.0.1", server.port, **opts)
    r.connect()
    return r


def _sent(server) -> list[str]:
    return [b.decode() for b in server.requests]


class Call:
    """``fn()`` running in a thread of its own: :attr:`done` once it has returned or raised."""

    def __init__(self, fn: Callable[[], object]) -> None:
        self.done = threading.Event()
        self.result: object = None
        self.error: BaseException | None = None
        self._fn = fn
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        try:
            self.result = self._fn()
        except BaseException as exc:
            self.error = exc
        finally:
            self.done.set()

    def wait(self) -> "Call":
        assert self.done.wait(timeout=10.0), "the call never returned"
        return self


def _eventually(predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """For what signals nothing (the logger reader's latest message): look until it holds, or give up."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


# -- the wire format -------------------------------------------------------------------------------
def test_requests_are_one_line_of_at_most_80_bytes_with_every_parameter_space_terminated():
    T = pose_from_xyzrpy([-1234.56, 2345.67, -345.1, 170, -20, 135])
    req = format_request(1, ABBRobot._pose_params(T))
    assert req.startswith(b"01 ") and req.endswith(b" #") and len(req) <= 80
    assert req.count(b" ") == 8 and b"e" not in req.lower()
    with pytest.raises(ValueError, match="9-character field"):
        ABBRobot._pose_params(pose_from_xyzrpy([123456789.0, 0, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="at most 10 parameters"):
        format_request(0, ["1"] * 11)


def test_poses_cross_the_boundary_as_mm_and_w_first_quaternions():
    T = pose_from_xyzrpy([100, -200, 300, 180, 0, 90])
    wire = pose_to_wire(T)
    assert wire[:3] == [100.0, -200.0, 300.0]
    assert wire[3] >= 0 and np.isclose(np.linalg.norm(wire[3:]), 1.0)
    # rounded to what the server prints (3 decimals), the pose comes back within its precision
    back = pose_from_wire([round(v, 3) for v in wire])
    dist, angle = pose_difference(back, T)
    assert dist < 1e-9 and angle < 0.2
    with pytest.raises(ValueError, match="not a rotation"):
        pose_from_wire([0, 0, 0, 0.5, 0, 0, 0])


@pytest.mark.parametrize(
    ("raw", "code", "complete"),
    [
        ("1 1 ", 1, True),
        ("1 1", 1, False),
        ("1 0 ", 1, True),
        ("3 1 100.00 200.00 300.00 1.000 0.000 0.000 0.0", 3, False),
        ("3 1 100.00 200.00 300.00 1.000 0.000 0.000 0.000", 3, True),
        ("96 1 1", 96, True),
        ("3", 3, False),
    ],
)
def test_a_reply_is_complete_only_with_all_its_fields_and_decimals(raw, code, complete):
    reply = parse_reply(raw, code)
    assert (reply is not None) == complete


@pytest.mark.parametrize(
    "raw", ["2 1 ", "1 2 ", "\x00\xfe?garbage", "1 1 extra", "3 1 1.00 x", "3 1 " + "1.00 " * 8 + "1.000", " 1 1 "]
)
def test_what_can_never_become_the_reply_is_refused_at_once(raw):
    with pytest.raises(ValueError):
        parse_reply(raw, 1 if raw[:1] in "12 " else 3)


# -- a session -------------------------------------------------------------------------------------
def test_connect_sets_tool_work_object_speed_and_zone_explicitly_and_reads_pose_back(server):
    server.tool = (5.0, 5.0, 5.0, 1.0, 0.0, 0.0, 0.0)  # left over by an earlier client
    r = _robot(server)
    codes = [s.split(" ")[0] for s in _sent(server)]
    assert codes[0] == "00"  # ping first
    for code in ("06", "07", "08", "09", "03", "04"):
        assert code in codes
    assert server.tool == (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    assert server.wobj == (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    assert server.zone[0] is True  # a fine point
    assert r.has_digital_io is (server.flavour == "server_mod")  # input 0 is bound by default
    r.close()


def test_a_linear_move_arrives_in_the_tool_frame_and_the_pose_reads_back(server):
    r = _robot(server)
    r.set_tool("gripper", GRIPPER)
    assert server.tool == (0.0, 0.0, 220.0, 1.0, 0.0, 0.0, 0.0)
    target = pose_from_xyzrpy([1100, 150, 600, 180, 0, 30])
    r.move_linear(target, 200.0)
    dist, angle = pose_difference(r.tcp_pose(), target)
    assert dist < 0.02 and angle < 0.2
    # the flange is 220 mm above the TCP (the tool points down)
    assert server.flange_pose()[2] == pytest.approx(820.0, abs=0.01)
    code, _, speed = server.moves[-1]
    assert code == 1 and speed[0] == pytest.approx(200.0)
    assert all(len(b) <= 80 and b.endswith(b"#") for b in server.requests)
    r.close()


def test_a_move_takes_as_long_as_its_length_at_its_speed_and_the_driver_waits_for_it(flavour):
    clock = FakeClock()  # the controller's and the driver's
    with RapidServer(flavour=flavour, accept_delay_s=0.0, time_scale=1.0, logger_port=None, clock=clock) as server:
        clock.on_advance.append(lambda: server.wake() or pytest.fail("the server did not look at its clock"))
        r = _robot(server, clock=clock)
        T = r.tcp_pose()
        x0 = T[0, 3]
        T[0, 3] += 60.0
        move = Call(lambda: r.move_linear(T, 200.0))  # 60 mm at 200 mm/s: 0.3 s
        assert server.wait_until(lambda: len(server.moves) == 1)  # the server took the move at t = 0
        replies = len(server.replies)
        clock.advance(0.15)
        assert server.tcp_pose()[0] == pytest.approx(x0 + 30.0, abs=0.01)  # halfway at half the time
        clock.advance(0.149)  # the server has looked at the time, 1 ms short of the end:
        assert len(server.replies) == replies  # no reply yet...
        assert not move.done.is_set()  # ...and the driver is still waiting for it
        clock.advance(0.002)
        assert move.wait().error is None
        assert server.replies[replies] == b"1 1 "
        assert pose_difference(r.tcp_pose(), T)[0] < 0.02
        r.close()


def test_the_move_buffer_flies_through_every_pose_to_the_last(server):
    r = _robot(server)
    start = r.tcp_pose()
    poses = []
    for k in range(1, 6):
        T = start.copy()
        T[:3, 3] += [20.0 * k, 10.0 * k, -5.0 * k]
        poses.append(T)
    r.move_path(poses, 150.0, zone_mm=2.0)
    assert len(server.buffer) == 5
    assert pose_difference(r.tcp_pose(), poses[-1])[0] < 0.02
    assert server.zone[0] is True  # fine again after the path
    r.close()


def test_joint_moves_and_joints_read_back(server):
    r = _robot(server)
    q = r.joints_deg() + np.array([5.0, -3.0, 2.0, 0.0, 4.0, -6.0])
    r.move_joints_deg(q)
    assert np.allclose(r.joints_deg(), q, atol=0.01)
    r.close()


@SERVER_MOD
def test_digital_io_through_the_projects_codes(server):
    r = _robot(server)
    r.set_digital_output(2, True)
    assert server.outputs[2] is True
    assert r.digital_input(2) is True
    server.set_input(2, False)
    assert r.digital_input(2) is False
    r.set_digital_output(2, False)
    assert server.outputs[2] is False
    r.close()


@UPSTREAM
def test_the_upstream_server_has_no_io_and_says_so(server):
    r = _robot(server)
    assert r.has_digital_io is False
    with pytest.raises(ProtocolError, match=r"upstream open_abb server.*drivers/rapid/SERVER\.mod") as err:
        r.set_digital_output(1, True)
    assert err.value.request == "97 1 1 #" and err.value.reply == "97 0 "
    r.ping()  # a refusal keeps the session
    r.close()


def test_an_index_without_a_signal_is_refused_naming_every_cause():
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None, bound_outputs=(1,), bound_inputs=(1,)) as s:
        r = _robot(s)
        assert r.has_digital_io is False  # input 0 has no signal: only reported
        r.set_digital_output(1, True)
        assert r.digital_input(1) is True
        with pytest.raises(ProtocolError, match=r"index 2 has no signal bound in its doNames") as err:
            r.set_digital_output(2, True)
        assert err.value.reply == "97 0 " and "upstream" in str(err.value)
        with pytest.raises(ProtocolError, match=r"index 8 is outside 0-7.*diNames"):  # a vacuum_input of 8
            r.digital_input(8)
        r.ping()
        r.close()


def test_speeds_and_zones_no_server_can_use_are_refused_before_they_are_sent(server):
    r = _robot(server)
    sent = len(server.requests)
    with pytest.raises(MotionRefused, match=r"0\.1 mm/s"):
        r.set_speed(0.04)  # 0.0 once rounded: SERVER.mod refuses it, upstream stops at the next move
    with pytest.raises(MotionRefused, match="orientation speed"):
        r.set_speed(100.0, rotation_deg_s=0.0)
    with pytest.raises(MotionRefused, match="0 or more"):
        r.set_zone(2.0, zone_ori_deg=-0.1)
    assert len(server.requests) == sent
    r.set_speed(0.05)  # 0.1 mm/s: taken by both
    assert server.speed[0] == pytest.approx(0.1)
    r.close()


def test_a_robot_info_the_server_cut_to_80_characters_is_read_whole():
    info = "S" * 36 + "*" + "V" * 38 + "*IRB 4600"  # SERVER.mod drops the type: no room left after the version
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None, robot_info=info) as s:
        r = _robot(s)
        assert r.robot_info() == ["S" * 36, "V" * 38]
        r.close()


def test_a_second_driver_is_told_the_server_is_busy(server):
    first = _robot(server)
    clock = FakeClock()
    second = ABBRobot("127.0.0.1", server.port, connect_attempts=2, first_reply_timeout_s=0.2, sleep=clock.sleep)
    if server.flavour == "server_mod":  # nothing listens while a client is served
        with pytest.raises(ConnectionLost, match="another client is connected"):
            second.connect()
        assert clock.slept == pytest.approx([0.2, 0.4])
    else:  # the connection waits in the backlog, unanswered
        with pytest.raises(DriverTimeout, match="serving another client"):
            second.connect()
    first.ping()
    first.close()


def test_close_ends_the_session_and_the_server_takes_the_next_client(server):
    r = _robot(server)
    listens = server.listen_count
    r.close()
    assert server.wait_until(lambda: server.listen_count > listens)
    assert server.requests[-1] == b"99 #" and server.listen_count == listens + 1
    with pytest.raises(ConnectionLost, match="after close"):
        r.connect()
    r2 = _robot(server)
    assert r2.ping() >= 0.0 and server.accept_count == 2
    r2.close()


def test_a_stale_reply_on_connect_is_discarded_and_logged(server):
    server.inject("stale_on_connect")
    r = _robot(server)
    assert any(line.startswith("stale reply") for line in r.log)
    r.ping()
    r.close()


def test_the_logger_stream_gives_the_pose_while_it_is_there(server):
    r = _robot(server, logger_port=server.logger_port)
    r.set_tool("gripper", GRIPPER)
    target = pose_from_xyzrpy([1000, -100, 650, 180, 0, 0])
    r.move_linear(target, 300.0)

    def arrived() -> bool:
        got = r.streamed_pose()
        return got is not None and pose_difference(got[0], target)[0] < 0.2

    assert _eventually(arrived)
    got = r.streamed_pose()
    assert got is not None
    assert pose_difference(got[0], target)[0] < 0.2  # the logger prints 0.1 mm
    r.close()


def test_the_logger_reader_splits_on_hash_and_waits_for_whole_messages():
    reader = ABBLogger("127.0.0.1", 1)
    pose = "# 0 2026-12-14 03:00:00 12.34 1000.0 0.0 780.0 0.000 0.000 1.000 0.000"
    joints = "# 1 2026-12-14 03:00:00 12.44 0.00 10.00 20.00 0.00 60.00 0.00"
    stream = "stray" + pose + joints + pose.replace("1000.0", "1001.5")
    for i in range(0, len(stream), 7):  # in arbitrary pieces
        reader.feed(stream[i : i + 7])
    T, t, _ = reader.latest_pose()
    assert T[0, 3] == pytest.approx(1001.5) and t == pytest.approx(12.34)
    q, t_q, _ = reader.latest_joints()
    assert q.tolist() == [0, 10, 20, 0, 60, 0] and t_q == pytest.approx(12.44)
    assert reader.messages == 3 and reader.garbled == 0
    reader.feed("# 0 2026 x# 1 a b")
    assert reader.garbled == 1


def test_the_logger_reader_takes_the_fewer_decimals_of_a_message_that_would_not_fit_80_characters():
    reader = ABBLogger("127.0.0.1", 1)
    long_pose = (
        "# 0 2026-12-14 03:00:00 1234.56 -9999000 -10000000 -9999000 0.71 0.00 0.71 0.00"  # LOGGER.mod's fallback
    )
    reader.feed(long_pose)
    assert reader.latest_pose() is None  # 2 decimals could be the start of 3: it waits for the next '#'
    reader.feed("# 1 2026-12-14 03:00:00 1234 0.0 10.0 20.0 0.0 60.0 0.0# ")
    T, t, _ = reader.latest_pose()
    assert T[:3, 3].tolist() == [-9999000, -10000000, -9999000] and t == pytest.approx(1234.56)
    assert reader.latest_joints()[1] == 1234.0 and reader.garbled == 0


# -- failures ----------------------------------------------------------------------------------------
def test_nothing_listening_is_connection_lost_naming_the_address_after_backing_off():
    clock = FakeClock()
    r = ABBRobot("127.0.0.1", 1, connect_attempts=3, connect_timeout_s=0.5, clock=clock, sleep=clock.sleep)
    with pytest.raises(ConnectionLost, match=r"127.0.0.1:1"):
        r.connect()
    assert clock.slept == pytest.approx([0.2, 0.4, 0.6])  # three refused attempts, a longer pause after each


def test_garbage_is_a_protocol_error_with_request_and_reply_and_the_session_ends(server):
    r = _robot(server)
    server.inject("garbage", code=3)
    with pytest.raises(ProtocolError, match="garbled") as err:
        r.tcp_pose()
    assert err.value.request == "03 #" and "garbage" in err.value.reply
    with pytest.raises(ConnectionLost, match="connect first"):
        r.tcp_pose()
    r.connect()  # the operator (or resume) reconnects
    r.tcp_pose()
    r.close()


def test_a_partial_reply_is_a_protocol_error_once_the_reply_timeout_has_passed(server):
    clock = FakeClock()
    r = _robot(server, clock=clock, reply_timeout_s=0.2)
    server.inject("partial", code=3)
    assert server.wait_until(lambda: len(server.replies) == len(server.requests))  # every reply so far recorded
    replies = len(server.replies)
    pose = Call(r.tcp_pose)
    assert server.wait_until(lambda: len(server.replies) > replies)  # half the reply is on the wire
    half = server.replies[-1].decode()
    assert half.startswith("3 1") and len(half) < 40
    # three more looks at its clock: at least the last one came after the driver had the half reply
    assert clock.wait_reads(clock.reads + 3)
    assert not pose.done.is_set()  # its clock short of the deadline, it waits for the rest
    clock.advance(0.2)
    error = pose.wait().error
    assert isinstance(error, ProtocolError) and "incomplete reply after 0.2 s" in str(error)
    assert error.reply == half
    with pytest.raises(ConnectionLost, match="connect first"):  # and the session is over
        r.tcp_pose()
    r.close()


def test_a_reply_split_across_segments_is_reassembled(flavour):
    server_clock, clock = FakeClock(), FakeClock()
    with RapidServer(
        flavour=flavour, accept_delay_s=0.0, time_scale=0.0, logger_port=None, clock=server_clock
    ) as server:
        server_clock.on_advance.append(lambda: server.wake() or pytest.fail("the server did not look at its clock"))
        r = _robot(server, clock=clock)
        before = r.tcp_pose()
        server.inject("split", code=3)
        assert server.wait_until(lambda: len(server.replies) == len(server.requests))  # every reply so far recorded
        replies = len(server.replies)
        pose = Call(r.tcp_pose)
        assert server.wait_until(lambda: len(server.replies) > replies)  # the first half is on the wire
        assert clock.wait_reads(clock.reads + 3)  # the driver has the first half, and waits
        assert not pose.done.is_set()
        server_clock.advance(0.05)  # the server's gap between the two halves
        assert pose.wait().error is None
        assert pose_difference(pose.result, before)[0] < 0.01
        r.close()


def test_silence_is_a_timeout_never_a_hang(server):
    clock = FakeClock()
    r = _robot(server, clock=clock, reply_timeout_s=0.2)
    server.inject("silence", code=0)
    received = len(server.requests)
    ping = Call(r.ping)
    assert server.wait_until(lambda: len(server.requests) > received)  # the ping arrived; no reply will come
    assert clock.wait_reads(clock.reads + 1)  # the driver has set its deadline
    assert not ping.done.is_set()
    clock.advance(0.2)
    error = ping.wait().error
    assert isinstance(error, DriverTimeout) and "no reply to '00 #' within 0.2 s" in str(error)
    r.close()


def test_a_dropped_connection_during_a_move_is_connection_lost_and_the_motion_state_unknown(server):
    r = _robot(server)
    server.inject("drop_after", code=1)
    T = r.tcp_pose()
    T[1, 3] += 50.0
    with pytest.raises(ConnectionLost, match="closed the connection"):
        r.move_linear(T, 100.0)
    with pytest.raises(ConnectionLost, match="during a move"):
        r.tcp_pose()
    with pytest.raises(DriverError, match="cannot stop it"):
        r.stop()
    r.connect()
    assert pose_difference(r.tcp_pose(), T)[0] < 0.02  # the server did carry it out
    r.stop()
    r.close()


def test_a_refused_move_is_motion_refused_with_the_pose_and_the_session_goes_on(server):
    r = _robot(server)
    T = r.tcp_pose()
    T[2, 3] -= 30.0
    server.inject("bad", code=1)
    with pytest.raises(MotionRefused, match="refused the move linear") as err:
        r.move_linear(T, 100.0)
    assert np.array_equal(err.value.pose, T)
    r.move_linear(T, 100.0)
    r.close()


def test_a_wrong_echoed_code_is_a_protocol_error(server):
    r = _robot(server)
    server.inject("wrong_code", code=4)
    with pytest.raises(ProtocolError, match="echoed code"):
        r.joints_deg()
    r.close()


def test_a_stopped_program_times_the_move_out_and_no_move_is_resent(server):
    clock = FakeClock()
    r = _robot(server, clock=clock, move_timeout_factor=0.1, move_timeout_margin_s=0.05)
    far = r.tcp_pose()
    far[:3, 3] = [2400, 0, 1000]  # out of reach: the SERVER task stops
    move = Call(lambda: r.move_linear(far, 1000.0))  # 1400 mm at 1000 mm/s: the timeout is 1.4 s * 0.1 + 0.05 s
    assert server.wait_until(lambda: not server.program_running)
    assert clock.wait_reads(clock.reads + 1)  # the driver has set the move's deadline
    clock.advance(0.185)
    assert clock.wait_reads(clock.reads + 1)  # and looked at its clock since: 5 ms short, it waits on
    assert not move.done.is_set()
    clock.advance(0.01)
    error = move.wait().error
    assert isinstance(error, DriverTimeout) and "within 0.2 s" in str(error) and "01 " in str(error)
    assert server.program_running is False
    n = sum(1 for b in server.requests if b.startswith(b"01 "))
    assert n == 1
    with pytest.raises(DriverError, match="may still be moving"):
        r.stop()
