"""The RAPID server emulator, seen from raw sockets (the protocol: ``docs/protocols/open_abb.md``).

Behaviour both servers share runs against both flavours (the ``server`` fixture is parametrised); what
differs is tested for each: ``SERVER_MOD`` marks a test of the project's ``drivers/rapid/SERVER.mod``
flavour (the default), ``UPSTREAM`` one of the upstream open_abb server. That every code and refusal of
SERVER.mod has its twin here is checked by ``test_server_mod_twin.py``, which reads SERVER.mod.

No test measures wall time. Where time matters (a move's duration, the accept delay) the server runs on a
:class:`FakeClock` the test moves; "no reply" is shown by what comes next on the wire (a connection's bytes
arrive in order, so the reply to the next request, or the end of the connection, comes first only if
nothing was sent before it); and the test waits for what the server records (:meth:`RapidServer.wait_until`).
"""

from __future__ import annotations

import contextlib
import math
import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fake_clock import FakeClock
from helpers import cli_process

from drivers.emulators.rapid_server import (
    FLAVOURS,
    GARBAGE,
    IDENTITY_FRAME,
    SPLIT_GAP_S,
    RapidServer,
    flange_from_joints,
    main,
    num_to_str,
    parse_request,
)

HOST = "127.0.0.1"
REPO = Path(__file__).resolve().parents[3]
WAIT_S = 10.0  # bounds a wait for what must happen (never a measure of anything)
POSE_REPLY = re.compile(r"3 1 (-?\d+\.\d{2} ){3}(-?\d\.\d{3} ){3}-?\d\.\d{3}")
JOINTS_REPLY = re.compile(r"4 1 (-?\d+\.\d{2} ){5}-?\d+\.\d{2}")
INFO_REPLY = re.compile(r"98 1 [^*]+\*[^*]+\*[^*]+")
FAST = {"accept_delay_s": 0.01, "time_scale": 0.0}
SERVER_MOD = pytest.mark.parametrize("server", ["server_mod"], indirect=True)
UPSTREAM = pytest.mark.parametrize("server", ["upstream"], indirect=True)


# -- helpers ---------------------------------------------------------------------------------------------------------


def connect(port: int) -> socket.socket:
    """A client of a server that listens (after start, or once :func:`reconnect` saw it listen again)."""
    sock = socket.create_connection((HOST, port), timeout=WAIT_S)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def read(sock: socket.socket, timeout: float = WAIT_S) -> bytes | None:
    """One receive: the bytes, ``b""`` at EOF or reset, None when nothing came within ``timeout``."""
    sock.settimeout(timeout)
    try:
        return sock.recv(4096)
    except TimeoutError:
        return None
    except ConnectionResetError:
        return b""


def send(sock: socket.socket, request: str) -> None:
    sock.sendall(request.encode("latin-1"))  # one request, one sendall


def ask(sock: socket.socket, request: str) -> str:
    send(sock, request)
    data = read(sock)
    assert data, f"no reply to {request!r} ({data!r})"
    return data.decode("latin-1")


def deliver(server: RapidServer, sock: socket.socket, request: str) -> None:
    """Send a request and wait until the server has read it (so the next one is a receive of its own)."""
    received = len(server.requests)
    send(sock, request)
    assert server.wait_until(lambda: len(server.requests) > received)


def nothing_before_the_next_reply(sock: socket.socket) -> bool:
    """Nothing was sent since the last reply read: the reply to a 98 is the first thing that comes."""
    return INFO_REPLY.fullmatch(ask(sock, "98 #")) is not None


def closed(sock: socket.socket) -> bool:
    """The connection ends (EOF or reset) without any data before the end."""
    return read(sock) == b""


def reconnect(server: RapidServer, listens_before: int) -> socket.socket:
    """Connect once the server listens again (avoids landing in the old listener's backlog)."""
    assert server.wait_until(lambda: server.listen_count > listens_before)
    return connect(server.port)


def eventually(predicate, timeout_s: float = WAIT_S) -> bool:
    """For what the server cannot signal (bytes in flight to it): look until it holds, or give up."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def follow(clock: FakeClock, server: RapidServer) -> None:
    """Each advance of the clock: the server looks at the new time and does what fell due before the test goes on."""
    clock.on_advance.append(lambda: server.wake() or pytest.fail("the server did not look at its clock"))


def start_move(server: RapidServer, sock: socket.socket, request: str) -> int:
    """Send a move and wait until the server has planned it (from its clock's time then); returns how many
    payloads the server had sent by then."""
    moves = len(server.moves)
    send(sock, request)
    assert server.wait_until(lambda: len(server.moves) > moves)
    return len(server.replies)


def numbers(reply: str) -> list[float]:
    return [float(t) for t in reply.split()[2:]]


@pytest.fixture
def sockets():
    with contextlib.ExitStack() as stack:

        def open_(port: int) -> socket.socket:
            return stack.enter_context(contextlib.closing(connect(port)))

        yield open_


@pytest.fixture(params=FLAVOURS)
def server(request):
    with RapidServer(logger_port=None, flavour=request.param, **FAST) as srv:
        yield srv


@pytest.fixture(params=FLAVOURS)
def flavour(request) -> str:
    """For a test that makes its own server: run it against both."""
    return request.param


@pytest.fixture
def client(server, sockets):
    return sockets(server.port)


# -- parsing: the table of protocol section 4 ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("before", "request_", "reply"),
    [
        ([], "03  #", "3 0 "),  # the empty token counts as a parameter
        (["08 100 50 #"], "03#", "8 0 "),  # code token "03#" does not convert: previous code
        (["08 100 50 #"], "03", "8 0 "),  # no '#'
        (["08 100 50 #"], "garbage", "8 0 "),
        ([], "#", "0 0 "),  # the very first malformed request after a start
        ([], " 03 #", "0 0 "),  # a leading space: empty code token
        ([], "01 1 2 3 4 5 6 7#", "1 0 "),  # "7#" is not space-terminated before the '#': 6 parameters
        ([], "42 #", "42 0 "),
        ([], "3.7 #", "4 0 "),  # non-integer code, echoed rounded
        ([], "+0 #", "0 1 "),  # any number literal is a code
        ([], "1.0e0 1 #", "1 0 "),
        ([], "03 \r\n #", "3 0 "),  # CR/LF before the "#" are a parameter
        ([], "00 # trailing words are harmless", "0 1 "),
    ],
)
def test_parsing_rows_both_servers_answer_alike(client, before, request_, reply):
    for request in before:
        ask(client, request)
    assert ask(client, request_) == reply


def test_get_cartesian_has_nine_tokens(client):
    reply = ask(client, "03 #")
    assert POSE_REPLY.fullmatch(reply)
    assert len(reply.split()) == 9


@UPSTREAM
def test_upstream_unparsable_parameters_take_stale_slot_values(server, client):
    ask(client, "06 250 0 0 1 0 0 0 #")  # slot 1 := 250
    assert ask(client, "08 abc 55 #") == "8 1 "
    assert server.speed == (250.0, 55.0, 0.0, 0.0)
    for stale in ("1e39", "nan", "0x10", "inf"):
        assert ask(client, f"08 {stale} 60 #") == "8 1 "
        assert server.speed[:2] == (250.0, 60.0)


@SERVER_MOD
def test_server_mod_refuses_a_request_it_cannot_read_completely(server, client):
    ask(client, "06 250 0 0 1 0 0 0 #")
    for unreadable in ("abc", "1e39", "nan", "0x10", "inf", ""):
        assert ask(client, f"08 {unreadable} 60 #") == "8 0 "
    assert server.speed == (100.0, 50.0, 0.0, 0.0)  # the default, untouched
    assert ask(client, "03#") == "8 0 "  # the code of a refused request is still the last one read


def test_two_requests_in_one_receive_get_one_reply(server, client):
    assert ask(client, "00 #00 #") == "0 1 "
    assert nothing_before_the_next_reply(client)
    assert ask(client, "00 #03 #") == "0 1 "
    assert nothing_before_the_next_reply(client)
    assert server.requests[-2] == b"00 #03 #"


@UPSTREAM
def test_upstream_an_eleventh_parameter_drops_the_client_without_reply(server, client, sockets):
    listens = server.listen_count
    send(client, "00 1 2 3 4 5 6 7 8 9 10 11 #")
    assert closed(client)
    again = reconnect(server, listens)
    assert ask(again, "00 #") == "0 1 "


@SERVER_MOD
def test_server_mod_refuses_an_eleventh_parameter_and_goes_on(server, client):
    assert ask(client, "00 1 2 3 4 5 6 7 8 9 10 11 #") == "0 0 "
    assert ask(client, "08 1 2 3 4 5 6 7 8 9 10 11 #") == "8 0 "
    assert ask(client, "00 #") == "0 1 "


def test_a_126_byte_request_is_read_as_two_and_answered_twice_with_ok_0(server, client):
    request = "01 " + " ".join(["+01200.50000"] * 7) + " #"
    request = request[:3] + "0" * (126 - len(request)) + request[3:]
    assert len(request) == 126
    send(client, request)
    assert server.wait_until(lambda: len(server.replies) == 2)
    data = b""
    while len(re.findall(rb"\S+ \d ", data)) < 2:
        chunk = read(client)
        assert chunk
        data += chunk
    replies = re.findall(r"(\S+) (\d) ", data.decode())
    assert len(replies) == 2
    assert [ok for _, ok in replies] == ["0", "0"]
    assert [len(r) for r in server.requests] == [80, 46]
    assert nothing_before_the_next_reply(client)


def test_parser_globals_survive_sessions(server, client, sockets):
    ask(client, "06 250 40 0 1 0 0 0 #")
    listens = server.listen_count
    client.close()
    second = reconnect(server, listens)
    assert ask(second, "03#") == "6 0 "  # stale code from the previous session
    if server.flavour == "upstream":
        assert ask(second, "08 x y #") == "8 1 "  # stale slots from the previous session
        assert server.speed == (250.0, 40.0, 0.0, 0.0)
    else:
        assert ask(second, "08 x y #") == "8 0 "  # SERVER.mod never uses a stale slot
        assert server.speed == (100.0, 50.0, 0.0, 0.0)


def test_99_closes_listens_again_and_its_code_is_stale_afterwards(server, client, sockets):
    ask(client, "06 0 0 10 1 0 0 0 #")
    listens = server.listen_count
    send(client, "99 #")
    assert closed(client)
    second = reconnect(server, listens)
    assert ask(second, "03#") == "99 0 "
    assert ask(second, "99 0 0 0 #") == "99 0 "
    assert server.tool == (0.0, 0.0, 10.0, 1.0, 0.0, 0.0, 0.0)  # state survives the session
    assert ask(second, "00 #") == "0 1 "


def test_number_literals_and_single_precision(server, client):
    assert ask(client, "08 +1.5E2 .5 5. 16777217 #") == "8 1 "
    assert server.speed == (150.0, 0.5, 5.0, 16777216.0)  # 2**24 + 1 is not a float32
    ask(client, "06 0.1 0 0 1 0 0 0 #")
    assert server.tool[0] == float(np.float32(0.1)) != 0.1
    assert parse_request("00 1 2 #").count == 2
    assert num_to_str(2.5, 0) == "3"


# -- reply formats of section 6 --------------------------------------------------------------------------------------


def test_reply_formats(server, client):
    assert ask(client, "00 #") == "0 1 "
    assert ask(client, "01 1100 0 900 0 0 1 0 #") == "1 1 "
    assert POSE_REPLY.fullmatch(ask(client, "03 #"))
    assert ask(client, "02 0 10 20 0 60 0 #") == "2 1 "
    joints = ask(client, "04 #")
    assert JOINTS_REPLY.fullmatch(joints)
    assert numbers(joints) == [0.0, 10.0, 20.0, 0.0, 60.0, 0.0]
    assert ask(client, "06 0 0 100 1 0 0 0 #") == "6 1 "
    assert ask(client, "07 0 0 0 1 0 0 0 #") == "7 1 "
    assert ask(client, "08 100 50 50 50 #") == "8 1 "
    assert ask(client, "08 200 60 #") == "8 1 "
    assert server.speed == (200.0, 60.0, 50.0, 50.0)
    assert ask(client, "09 0 1 1 0.1 #") == "9 1 "
    assert ask(client, "30 1100 0 800 0 0 1 0 #") == "30 1 "
    assert ask(client, "30 1000 0 800 0 0 1 0 #") == "30 1 "
    assert ask(client, "32 #") == "32 1 2.00"
    assert ask(client, "33 #") == "33 1 "
    assert ask(client, "32 #") == "32 1 2.00"  # executing does not clear the buffer
    assert ask(client, "31 #") == "31 1 "
    assert ask(client, "32 #") == "32 1 0.00"
    assert ask(client, "33 #") == "33 1 "  # an empty buffer: at once (protocol section 6)
    info = ask(client, "98 #")
    assert re.fullmatch(r"98 1 [^*]+\*[^*]+\*[^*]+", info) and len(info) <= 80


@pytest.mark.parametrize(
    "request_",
    "00 1 #|01 1 2 3 #|02 1 #|03 1 #|04 1 #|05 1 #|06 1 #|07 1 #|08 1 2 3 #|09 1 #|30 1 #|31 1 #|32 1 #|33 1 #"
    "|34 1 #|35 1 #|36 1 #|98 1 #|99 1 #".split("|"),
)
def test_a_wrong_parameter_count_is_bad_and_does_nothing(server, client, request_):
    code = str(int(request_.split()[0]))
    assert ask(client, request_) == f"{code} 0 "
    assert server.moves == [] and server.tool == IDENTITY_FRAME


def test_zone_fine_is_exactly_1(server, client):
    ask(client, "09 1 5 5 5 #")
    assert server.zone == (True, 0.0, 0.0, 0.0)
    ask(client, "09 2 5 6 0.7 #")
    assert server.zone == (False, 5.0, 6.0, float(np.float32(0.7)))


def test_code_5_cuts_values_to_8_characters(server, client):
    assert ask(client, "05 #") == "5 1 " + " ".join(["89999994"] * 6)  # 9E9 as a float32
    assert ask(client, "34 12345.678 -1234.567 100000.5 22222.22 99999.99 -9999.99 #") == "34 1 "
    assert ask(client, "05 #") == "5 1 12345.68 -1234.57 100000.5 22222.22 99999.99 -9999.99"


@UPSTREAM
def test_upstream_code_5_on_short_values_drops_the_client(server, client):
    ask(client, "34 0 0 0 0 0 0 #")
    send(client, "05 #")
    assert closed(client)


@SERVER_MOD
def test_server_mod_code_5_leaves_short_values_whole(server, client):
    ask(client, "34 0 -550 1.5 0 0 0 #")
    assert ask(client, "05 #") == "5 1 0.00 -550.00 1.50 0.00 0.00 0.00"


@pytest.mark.parametrize(
    ("kwargs", "setup", "request_"),
    [
        ({}, ["07 1E13 1E13 1E13 1 0 0 0 #"], "03 #"),  # absurd coordinates: 82 characters
        ({"robot_info": "1*2*" + "x" * 80}, [], "98 #"),  # long system info
    ],
)
def test_upstream_a_reply_over_80_characters_drops_the_client(sockets, kwargs, setup, request_):
    with RapidServer(logger_port=None, flavour="upstream", **FAST, **kwargs) as server:
        client = sockets(server.port)
        for request in setup:
            ask(client, request)
        listens = server.listen_count
        send(client, request_)
        assert closed(client)
        assert ask(reconnect(server, listens), "00 #") == "0 1 "


def test_buffer_keeps_each_points_speed_and_holds_512(server, client):
    ask(client, "08 100 50 #")
    ask(client, "30 1100 0 900 0 0 1 0 #")
    ask(client, "08 200 60 #")
    ask(client, "30 1200 0 900 0 0 1 0 #")
    ask(client, "08 300 70 #")
    assert ask(client, "33 #") == "33 1 "
    assert server.moves[-2:] == [
        (33, (1100.0, 0.0, 900.0, 0.0, 0.0, 1.0, 0.0), (100.0, 50.0, 0.0, 0.0)),
        (33, (1200.0, 0.0, 900.0, 0.0, 0.0, 1.0, 0.0), (200.0, 60.0, 0.0, 0.0)),
    ]
    assert numbers(ask(client, "03 #"))[:3] == [1200.0, 0.0, 900.0]
    for _ in range(510):  # 2 + 510 = 512 points
        assert ask(client, "30 1000 0 900 0 0 1 0 #") == "30 1 "
    assert ask(client, "32 #") == "32 1 512.00"
    full = "30 1 " if server.flavour == "upstream" else "30 0 "  # upstream: ok 1, and the point dropped
    assert ask(client, "30 1000 0 900 0 0 1 0 #") == full
    assert ask(client, "32 #") == "32 1 512.00"


def test_server_mod_refuses_a_reply_that_does_not_fit_and_cuts_the_robot_info(sockets):
    with RapidServer(logger_port=None, robot_info="1*2*" + "x" * 80, **FAST) as server:
        client = sockets(server.port)
        assert ask(client, "07 1E13 1E13 1E13 1 0 0 0 #") == "7 1 "
        assert ask(client, "03 #") == "3 0 "  # absurd coordinates: refused, the session goes on
        info = ask(client, "98 #")
        assert info == "98 1 1*2*" + "x" * 71 and len(info) == 80
        assert ask(client, "00 #") == "0 1 "


# -- frames, joints, motion ------------------------------------------------------------------------------------------


def test_tool_and_work_object_change_what_is_reported_for_the_same_physical_pose(server, client):
    x, y, z = numbers(ask(client, "03 #"))[:3]
    flange = server.flange_pose()
    ask(client, "06 0 0 100 1 0 0 0 #")  # 100 mm along the flange z axis, which points down
    assert numbers(ask(client, "03 #"))[:3] == pytest.approx([x, y, z - 100.0])
    ask(client, "07 100 200 0 1 0 0 0 #")
    assert numbers(ask(client, "03 #"))[:3] == pytest.approx([x - 100.0, y - 200.0, z - 100.0])
    ask(client, "07 0 0 0 0 0 0 1 #")  # turned 180 degrees about z
    assert numbers(ask(client, "03 #"))[:3] == pytest.approx([-x, -y, z - 100.0])
    assert server.flange_pose() == flange and server.moves == []
    ask(client, "07 0 0 0 1 0 0 0 #")
    ask(client, "01 1000 0 500 0 0 1 0 #")  # the target is the TCP: the flange ends 100 mm higher
    assert server.flange_pose()[:3] == pytest.approx((1000.0, 0.0, 600.0))
    assert numbers(ask(client, "03 #"))[:3] == pytest.approx([1000.0, 0.0, 500.0])


def test_joint_moves_report_the_joints_and_a_consistent_pose(server, client):
    assert ask(client, "02 10 -20 30 40 50 60 #") == "2 1 "
    assert numbers(ask(client, "04 #")) == [10.0, -20.0, 30.0, 40.0, 50.0, 60.0]
    expected = flange_from_joints([10, -20, 30, 40, 50, 60])[:3, 3]
    assert numbers(ask(client, "03 #"))[:3] == pytest.approx(expected, abs=0.006)
    ask(client, "01 1000 300 900 0 0 1 0 #")
    j1 = numbers(ask(client, "04 #"))[0]
    assert j1 == pytest.approx(np.degrees(np.arctan2(300, 1000)), abs=0.006)


def test_circular_move_follows_the_circle_through_the_circle_point(sockets):
    clock = FakeClock()
    with RapidServer(logger_port=None, accept_delay_s=0.0, time_scale=0.5, clock=clock) as server:
        follow(clock, server)
        client = sockets(server.port)
        ask(client, "08 1000 500 #")
        ask(client, "09 1 0 0 0 #")
        assert ask(client, "35 1100 100 1000 0 0 1 0 #") == "35 1 "  # start is (1000, 0, 1000)
        start_move(server, client, "36 1200 0 1000 0 0 1 0 #")  # half circle about (1100, 0, 1000)
        duration = math.pi * 100.0 / 1000.0 * 0.5  # its length at 1000 mm/s, times 0.5
        for k in range(1, 5):
            clock.advance(duration / 5)
            x, y, z = server.tcp_pose()[:3]
            assert np.hypot(x - 1100, y) == pytest.approx(100.0, abs=0.5) and z == pytest.approx(1000)
            assert math.degrees(math.atan2(y, 1100 - x)) == pytest.approx(180.0 * k / 5, abs=0.5)  # on its way round
        clock.advance(duration / 5 + 0.001)
        assert read(client) == b"36 1 "
        assert server.tcp_pose()[:3] == pytest.approx((1200.0, 0.0, 1000.0))
        assert server.moves[-1][0] == 36


def _reply_due(server, clock, client, request: str, due_s: float) -> None:
    """``request`` (a move) is answered when the server's clock has gone ``due_s`` on, not 1 ms before."""
    replies = start_move(server, client, request)
    clock.advance(due_s - 0.001)
    assert len(server.replies) == replies, f"{request!r} answered before {due_s} s"
    clock.advance(0.002)
    assert read(client) == b"1 1 "


def test_move_duration_follows_speed_and_time_scale(sockets):
    clock = FakeClock()
    with RapidServer(logger_port=None, accept_delay_s=0.0, time_scale=0.5, clock=clock) as server:
        follow(clock, server)
        client = sockets(server.port)
        ask(client, "09 1 0 0 0 #")  # fine: the reply comes when the robot is there
        cases = [
            ("08 1000 500 #", "01 1200 0 1000 0 0 1 0 #", 0.1),  # 200 mm at 1000 mm/s, times 0.5
            ("08 500 500 #", "01 1000 0 1000 0 0 1 0 #", 0.2),  # 200 mm at 500 mm/s
            ("08 10000 450 #", "01 1000 0 1000 0 0.7071068 0.7071068 0 #", 0.1),  # 90 deg at 450 deg/s
        ]
        for speed, move, expected_s in cases:
            ask(client, speed)
            _reply_due(server, clock, client, move, expected_s)
        # requests sent during a move pile up and are read as one: only the first is answered
        ask(client, "08 500 500 #")
        start_move(server, client, "01 1200 0 1000 0 0 1 0 #")  # 0.2 s; the server took it alone
        send(client, "03 #")
        send(client, "04 #")
        assert eventually(lambda: server.unread_bytes() == 8)  # both wait, unread, while the robot moves
        clock.advance(0.201)
        data = b""
        while not re.fullmatch(rb"1 1 3 1 (\S+ ){6}\S+", data):
            chunk = read(client)
            assert chunk
            data += chunk
        assert server.requests[-1] == b"03 #04 #"
        assert nothing_before_the_next_reply(client)  # the 04 got no reply of its own


def test_time_scale_zero_is_instantaneous(sockets):
    clock = FakeClock()  # it never moves
    with RapidServer(logger_port=None, accept_delay_s=0.0, time_scale=0.0, clock=clock) as server:
        client = sockets(server.port)
        ask(client, "08 1 1 #")  # 1 mm/s: a 200 mm move would take 200 s
        assert ask(client, "01 1200 0 1000 0 0 1 0 #") == "1 1 "  # answered with the clock standing still
        assert numbers(ask(client, "03 #"))[:3] == [1200.0, 0.0, 1000.0]


def test_fly_by_replies_early_and_get_cartesian_is_short_of_the_target(sockets):
    clock = FakeClock()
    with RapidServer(logger_port=None, accept_delay_s=0.0, time_scale=2.0, clock=clock) as server:
        follow(clock, server)
        client = sockets(server.port)
        ask(client, "08 100 50 #")
        ask(client, "09 0 1 1 0.1 #")
        _reply_due(server, clock, client, "01 1020 0 1000 0 0 1 0 #", 0.2)  # a 0.4 s move, replied 0.2 s early
        x = numbers(ask(client, "03 #"))[0]
        assert x == pytest.approx(1010.0, abs=0.1)  # still on its way: halfway
        clock.advance(0.2)
        assert numbers(ask(client, "03 #"))[0] == 1020.0  # then it stops at the target
        ask(client, "09 1 0 0 0 #")
        _reply_due(server, clock, client, "01 1000 0 1000 0 0 1 0 #", 0.4)  # a fine point: at the end
        assert numbers(ask(client, "03 #"))[0] == 1000.0


# -- motion errors stop the program ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("server", "setup", "request_"),
    [
        ("server_mod", [], "01 3000 0 0 0 0 1 0 #"),  # flange outside reach
        ("server_mod", ["35 1090 0 950 0 0 1 0 #"], "36 1190 0 950 0 0 1 0 #"),  # in line with the start (990 0 950)
        ("upstream", [], "01 3000 0 0 0 0 1 0 #"),
        ("upstream", [], "01 1000 0 1000 0.5 0 0.5 0 #"),  # |q|^2 = 0.5
        ("upstream", ["08 0 50 #"], "01 1000 0 900 0 0 1 0 #"),  # zero speed, accepted by 08, fails at the move
        ("upstream", [], "36 1000 100 900 0 0 1 0 #"),  # 36 without a 35: all-zero circle point
        ("upstream", ["06 0 0 0 0 0 0 0 #"], "01 1000 0 900 0 0 1 0 #"),  # the tool quaternion is unusable
    ],
    ids=["reach", "circle-in-line", "upstream-reach", "quaternion", "zero-speed", "36-without-35", "tool-quaternion"],
    indirect=["server"],
)
def test_a_motion_error_stops_the_program_until_restart(server, client, setup, request_):
    for request in ["06 0 0 50 1 0 0 0 #", "07 10 0 0 1 0 0 0 #", "09 0 5 5 0.5 #", "08 200 100 #", *setup]:
        assert ask(client, request).split()[1] == "1"
    ask(client, "30 1000 0 900 0 0 1 0 #")
    flange = server.flange_pose()
    moves = list(server.moves)
    send(client, request_)
    assert server.wait_until(lambda: not server.program_running)
    received = len(server.requests)
    send(client, "00 #")  # pings hang: not even read
    assert server.moves == moves and server.flange_pose() == flange
    listens = server.listen_count
    server.restart_program()
    assert server.program_running is True
    assert closed(client)  # the end, with no byte before it: neither the move nor the ping got a reply
    assert len(server.requests) == received and server.listen_count == listens + 1  # open until the restart
    assert (server.tool, server.wobj) == (IDENTITY_FRAME, IDENTITY_FRAME)
    assert server.speed == (100.0, 50.0, 0.0, 0.0)
    assert server.zone == pytest.approx((False, 0.3, 0.3, 0.03))
    assert server.buffer == []
    again = reconnect(server, listens)
    assert ask(again, "03#") == "0 0 "  # parser globals reset too
    assert numbers(ask(again, "03 #"))[:3] == pytest.approx(flange[:3], abs=0.006)  # the robot stayed


# -- digital I/O extension -------------------------------------------------------------------------------------------


@SERVER_MOD
def test_io_codes_set_outputs_and_inputs_follow_them(server, client):
    assert ask(client, "96 #") == "96 1 0"
    assert ask(client, "97 1 #") == "97 1 "
    assert server.outputs == {0: True}
    assert ask(client, "96 #") == "96 1 1"  # nothing to grip: the sensor reads the output
    assert ask(client, "97 1 3 #") == "97 1 "
    assert ask(client, "96 3 #") == "96 1 1"
    assert ask(client, "96 2 #") == "96 1 0"
    server.set_input(3, False)
    assert ask(client, "96 3 #") == "96 1 0"
    ask(client, "97 0 3 #")
    ask(client, "97 1 3 #")
    assert ask(client, "96 3 #") == "96 1 0"  # set_input wins over the output
    for bad in ("97 2 #", "97 1 -1 #", "97 1 0.5 #", "97 #", "97 1 2 3 #", "96 1 2 #", "96 -1 #", "97 1 8 #", "96 8 #"):
        assert ask(client, bad) == f"{bad[:2]} 0 "
    assert ask(client, "97 1 12 #") == "97 0 "  # no index beyond SERVER.mod's eight
    assert server.outputs == {0: True, 3: True}


def test_server_mod_refuses_an_index_with_no_signal_bound_or_whose_device_is_down(sockets):
    with RapidServer(logger_port=None, bound_outputs=(1, 2), bound_inputs=(1,), io_offline=(2,), **FAST) as server:
        client = sockets(server.port)
        assert ask(client, "96 #") == "96 0 "  # index 0 has no input: the driver only reports it
        assert ask(client, "97 1 #") == "97 0 "
        assert ask(client, "97 1 1 #") == "97 1 "
        assert ask(client, "96 1 #") == "96 1 1"
        assert ask(client, "96 2 #") == "96 0 "
        assert ask(client, "97 1 2 #") == "97 0 "  # bound, but SetDO fails: the error handler refuses it
        assert ask(client, "00 #") == "0 1 "  # and the session goes on
        assert server.outputs == {1: True}


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"flavour": "upstream", "io_codes": True}, "no digital I/O"),
        ({"bound_outputs": (8,)}, "not an I/O index"),
        ({"bound_inputs": (0.5,)}, "not an I/O index"),
        ({"flavour": "server.mod"}, "unknown flavour"),
    ],
)
def test_what_no_server_has_is_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RapidServer(logger_port=None, **kwargs)


def test_inputs_that_do_not_follow_outputs(sockets):
    with RapidServer(logger_port=None, inputs_follow_outputs=False, **FAST) as server:
        client = sockets(server.port)
        ask(client, "97 1 #")
        assert ask(client, "96 #") == "96 1 0"
        server.set_input(0, True)
        assert ask(client, "96 #") == "96 1 1"


@pytest.mark.parametrize("kwargs", [{"flavour": "upstream"}, {"io_codes": False}], ids=["upstream", "no-io-codes"])
def test_a_server_without_io_codes_refuses_them(sockets, kwargs):
    with RapidServer(logger_port=None, **kwargs, **FAST) as server:
        client = sockets(server.port)
        assert ask(client, "97 1 #") == "97 0 "
        assert ask(client, "96 #") == "96 0 "
        assert server.outputs == {}


# -- connection lifecycle --------------------------------------------------------------------------------------------


def test_the_first_reply_comes_after_the_default_accept_delay(sockets, flavour):
    clock = FakeClock()
    with RapidServer(logger_port=None, flavour=flavour, time_scale=0.0, clock=clock) as server:
        client = sockets(server.port)
        send(client, "00 #")
        assert server.wait_until(lambda: server.accept_count == 1)
        assert server.wake()  # it waits from the accept, at t = 0
        follow(clock, server)
        clock.advance(0.499)
        assert server.requests == [] and server.replies == []  # 1 ms short of 0.5 s: not even read
        clock.advance(0.002)
        assert read(client) == b"0 1 "


@UPSTREAM
def test_upstream_a_second_client_connects_but_is_never_served_concurrently(server, sockets):
    first = sockets(server.port)
    assert ask(first, "00 #") == "0 1 "
    second = sockets(server.port)  # the listening socket stays open: connect succeeds
    send(second, "00 #")
    assert ask(first, "00 #") == "0 1 "  # the first client is served meanwhile
    listens = server.listen_count
    first.close()
    assert closed(second)  # the old listening socket is closed: the waiting client is reset
    third = reconnect(server, listens)
    assert ask(third, "00 #") == "0 1 "
    assert server.accept_count == 2


@SERVER_MOD
def test_server_mod_refuses_a_second_client_at_once(server, sockets):
    first = sockets(server.port)
    assert ask(first, "00 #") == "0 1 "
    with pytest.raises(ConnectionRefusedError):
        connect(server.port)  # nothing listens while a client is served
    assert ask(first, "00 #") == "0 1 "
    listens = server.listen_count
    first.close()
    second = reconnect(server, listens)
    assert ask(second, "00 #") == "0 1 "
    assert server.accept_count == 2


# -- logger port -----------------------------------------------------------------------------------------------------


def _messages(data: bytes) -> list[list[str]]:
    """Complete logger messages: split on '#', drop the unfinished last one."""
    return [m.split() for m in data.decode().split("#")[1:-1]]


def _logger_messages(log: socket.socket, n: int) -> list[list[str]]:
    data = b""
    while len(_messages(data)) < n:
        chunk = read(log)
        assert chunk
        data += chunk
    assert b"\n" not in data
    return _messages(data)


def test_logger_stream(sockets, flavour):
    with RapidServer(flavour=flavour, logger_wait_s=0.01, **FAST) as server:
        idle = RapidServer(flavour=flavour, logger_port=None)
        idle.stop()
        assert idle.logger_wait_s == {"server_mod": 0.01, "upstream": 0.1}[flavour]  # each loggerWaitTime
        messages = _logger_messages(sockets(server.logger_port), 6)
        assert [m[0] for m in messages[:4]] in (["0", "1", "0", "1"], ["1", "0", "1", "0"])
        assert {(m[1], m[2]) for m in messages} == {(messages[0][1], messages[0][2])}  # fixed at start
        assert re.fullmatch(r"\d{4}-\d\d-\d\d", messages[0][1]) and re.fullmatch(r"\d\d:\d\d:\d\d", messages[0][2])
        clock = [float(m[3]) for m in messages]
        assert clock == sorted(clock) and all(re.fullmatch(r"\d+\.\d\d", m[3]) for m in messages)
        pose = next(m for m in messages if m[0] == "0")
        joints = next(m for m in messages if m[0] == "1")
        assert len(pose) == 11 and len(joints) == 10
        assert all(re.fullmatch(r"-?\d+\.\d", v) for v in pose[4:7])
        assert all(re.fullmatch(r"-?\d\.\d{3}", v) for v in pose[7:])
        assert all(re.fullmatch(r"-?\d+\.\d\d", v) for v in joints[4:])
        assert [float(v) for v in pose[4:]] == pytest.approx(server.tcp_pose(), abs=0.051)
        assert [float(v) for v in joints[4:]] == pytest.approx(server.joints(), abs=0.006)


def test_upstream_logger_drops_its_client_on_a_message_over_80_characters(sockets):
    with RapidServer(flavour="upstream", logger_wait_s=0.01, **FAST) as server:
        log = sockets(server.logger_port)
        assert read(log).startswith(b"# ")
        motion = sockets(server.port)
        listens = server.logger_listen_count
        ask(motion, "07 10000000 10000000 10000000 1 0 0 0 #")  # the Cartesian message grows past 80
        while chunk := read(log):  # what was sent before, then the end
            pass
        assert chunk == b""
        assert server.wait_until(lambda: server.logger_listen_count > listens)  # it listens again
        listens = server.logger_listen_count
        assert closed(sockets(server.logger_port))  # and drops the next client the same way
        assert server.wait_until(lambda: server.logger_listen_count > listens)
        ask(motion, "07 0 0 0 1 0 0 0 #")
        assert read(sockets(server.logger_port)).startswith(b"# 0 ")


def test_server_mod_logger_sends_fewer_decimals_rather_than_over_80_characters(sockets):
    with RapidServer(logger_wait_s=0.01, **FAST) as server:
        motion = sockets(server.port)
        ask(motion, "07 10000000 10000000 10000000 1 0 0 0 #")  # 1 decimal would make 85 characters
        log = sockets(server.logger_port)
        messages = _logger_messages(log, 4)
        pose = next(m for m in messages if m[0] == "0")
        assert [re.fullmatch(r"-?\d+", v) is not None for v in pose[4:7]] == [True] * 3  # x y z with 0 decimals
        assert all(re.fullmatch(r"-?\d\.\d{3}", v) for v in pose[7:])  # the quaternion keeps its 3
        assert len("# " + " ".join(pose)) <= 80
        assert float(pose[4]) == pytest.approx(-9999000.0, abs=0.5)
        ask(motion, "07 -1E13 -1E13 -1E13 1 0 0 0 #")  # no decimals are few enough: no pose message is sent
        n = server.logger_listen_count
        data = b""
        while [m[0] for m in _messages(data)][-3:] != ["1", "1", "1"]:  # the joints go on alone
            chunk = read(log)
            assert chunk, "the logger dropped its client"
            data += chunk
        assert all(len("# " + " ".join(m)) <= 80 for m in _messages(data))
        assert server.logger_listen_count == n
        with pytest.raises(ConnectionRefusedError):  # one logger client at a time
            connect(server.logger_port)


# -- injected faults -------------------------------------------------------------------------------------------------

SET_TOOL = "06 0 0 100 1 0 0 0 #"
TOOL = (0.0, 0.0, 100.0, 1.0, 0.0, 0.0, 0.0)


def test_fault_garbage(server, client):
    server.inject("garbage")
    send(client, SET_TOOL)
    assert read(client) == GARBAGE
    assert server.tool == IDENTITY_FRAME
    assert ask(client, "00 #") == "0 1 "


def test_fault_partial(server, client):
    server.inject("partial", code=6)
    assert ask(client, "00 #") == "0 1 "  # other codes are not affected
    assert ask(client, SET_TOOL) == "6 "  # the first half of "6 1 "
    assert server.tool == TOOL  # executed
    assert ask(client, "00 #") == "0 1 "  # the other half never comes: this reply is the next thing


def test_fault_split(sockets):
    clock = FakeClock()
    with RapidServer(logger_port=None, accept_delay_s=0.0, time_scale=0.0, clock=clock) as server:
        follow(clock, server)
        client = sockets(server.port)
        server.inject("split", code=3)
        send(client, "03 #")
        assert server.wait_until(lambda: len(server.replies) == 1)  # the first half is sent, the rest waits
        first = read(client)
        assert first == server.replies[0] and not POSE_REPLY.fullmatch(first.decode())
        clock.advance(SPLIT_GAP_S)
        rest = read(client)
        assert rest and POSE_REPLY.fullmatch((first + rest).decode())


def test_fault_silence_counts_and_codes(server, client):
    server.inject("silence", code=3, count=2)
    assert ask(client, "00 #") == "0 1 "
    for _ in range(2):
        deliver(server, client, "03 #")
    assert POSE_REPLY.fullmatch(ask(client, "03 #"))  # the first reply since the ping: the two got none
    server.inject("silence")
    deliver(server, client, SET_TOOL)
    assert server.tool == IDENTITY_FRAME
    assert ask(client, "00 #") == "0 1 "


def test_fault_drop(server, client):
    server.inject("drop")
    listens = server.listen_count
    send(client, SET_TOOL)
    assert closed(client)
    assert server.tool == IDENTITY_FRAME
    assert ask(reconnect(server, listens), "00 #") == "0 1 "


def test_fault_drop_after(server, client):
    server.inject("drop_after", code=1)
    send(client, "01 1100 0 900 0 0 1 0 #")
    assert closed(client)
    assert server.moves[-1][:2] == (1, (1100.0, 0.0, 900.0, 0.0, 0.0, 1.0, 0.0))
    assert server.tcp_pose()[:3] == pytest.approx((1100.0, 0.0, 900.0))


def test_fault_bad_and_wrong_code(server, client):
    server.inject("bad")
    assert ask(client, SET_TOOL) == "6 0 "
    server.inject("wrong_code")
    assert ask(client, SET_TOOL) == "7 1 "
    assert server.tool == IDENTITY_FRAME
    assert ask(client, SET_TOOL) == "6 1 "


def test_fault_stop_program(server, client):
    server.inject("stop_program", code=0)
    send(client, "00 #")
    assert server.wait_until(lambda: not server.program_running)
    received = len(server.requests)
    send(client, "00 #")
    listens = server.listen_count
    server.restart_program()
    assert closed(client)  # no reply to either ping, and the second was never read
    assert len(server.requests) == received
    assert ask(reconnect(server, listens), "00 #") == "0 1 "


def test_fault_stale_on_connect(server, sockets):
    server.inject("stale_on_connect")
    first = sockets(server.port)
    assert read(first) == b"1 1 "  # before any request
    assert ask(first, "00 #") == "0 1 "
    listens = server.listen_count
    first.close()
    second = reconnect(server, listens)
    assert ask(second, "00 #") == "0 1 "  # no stale reply before it: the fault was for one connection


def test_unknown_faults_are_refused(server):
    with pytest.raises(ValueError, match="unknown fault"):
        server.inject("explode")


def test_stop_is_idempotent_and_start_twice_is_refused():
    server = RapidServer(logger_port=None, **FAST).start()
    with pytest.raises(RuntimeError):
        server.start()
    server.stop()
    server.stop()


# -- command line ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("options", "exchanges"),
    [
        (["--upstream"], [("97 1 #", "97 0 "), ("08 0 50 #", "8 1 ")]),  # no I/O, speed 0 taken
        (["--outputs", "1,2", "--inputs", ""], [("97 1 1 #", "97 1 "), ("97 1 #", "97 0 "), ("96 1 #", "96 0 ")]),
    ],
    ids=["upstream", "server-mod"],
)
def test_cli_prints_its_ports_serves_and_stops_on_sigterm(options, exchanges):
    command = [sys.executable, "-m", "drivers.emulators.rapid_server", "--port", "0", "--logger-port", "0"]
    command += ["--accept-delay", "0.01", "--time-scale", "0", *options, "-v"]
    with cli_process(command, REPO) as proc:
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=WAIT_S)
        assert lines, "the emulator printed nothing"
        match = re.fullmatch(r"listening on 127\.0\.0\.1:(\d+) \(logger 127\.0\.0\.1:(\d+)\)\n", lines[0])
        assert match, lines
        port, logger_port = int(match[1]), int(match[2])
        with contextlib.closing(connect(port)) as client:
            assert ask(client, "00 #") == "0 1 "
            for request, reply in exchanges:
                assert ask(client, request) == reply
        with contextlib.closing(connect(logger_port)) as log:
            assert read(log).startswith(b"# ")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=WAIT_S) == 0
        assert exchanges[0][0] in proc.stderr.read()


def test_cli_refuses_bad_input(capsys):
    assert main(["--port", "0", "--no-logger", "--time-scale", "-1"]) == 2
    assert capsys.readouterr().err.startswith("ValueError: ")
    assert main(["--port", "0", "--no-logger", "--outputs", "0,9"]) == 2
    assert "not an I/O index" in capsys.readouterr().err
