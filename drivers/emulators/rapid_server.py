"""An emulator of the ABB controller's RAPID socket server and its logger, for tests and air runs.

It speaks the real wire format over TCP (loopback by default), so the real ABB driver (``drivers/abb.py``)
can be tested against it, or a recipe can be "air run" without a controller. It is written from the
protocol description ``docs/protocols/open_abb.md`` (the section numbers below are that file's) and from
the project's RAPID modules; no open_abb code was copied.

It imitates one of two servers, chosen by ``flavour``:

- ``"server_mod"`` (the default): the server this project ships, ``drivers/rapid/SERVER.mod`` with
  ``drivers/rapid/LOGGER.mod``, answer for answer. Every refusal of SERVER.mod (its ``! REFUSE:``
  markers) has its twin here, and ``tests/drivers/emulators/test_server_mod_twin.py`` checks it, with
  the codes and parameter counts SERVER.mod dispatches on;
- ``"upstream"``: the upstream open_abb server (``fuerte-devel`` HEAD), which has no digital I/O and
  lets through a number of requests it then fails on (section 12 lists the differences).

What both reproduce:

- connection lifecycle (2): one client at a time; a wait of ``accept_delay_s`` (0.5 s) after the accept
  before the first receive; code 99 and a client close both close the client *and* the listening socket
  and open a new one on the same port; tool, work object, speed, zone, motion buffer, circle point,
  external-axis target and the parser's last code survive sessions and are reset only by
  :meth:`RapidServer.restart_program` ("PP to main");
- framing (3): one ``recv`` of at most 80 bytes is one request (the rest of a longer request is read as
  the next request); the first ``#`` ends it and whatever follows in the same receive is discarded, so
  two requests arriving together get one reply; replies are ``<code> <ok> <data>`` with no terminator,
  ending with a space when there is no data; a malformed request echoes the last readable code;
- numbers (5): RAPID number literals only, IEEE single precision (``np.float32``) for every stored
  number, ``NumToStr`` fixed-point output (so ``3.7 #`` gets ``4 0``);
- the codes (6) with their parameter counts, reply formats and decimals; 33 keeps the buffer and each
  point's own speed;
- frames (5): a Cartesian target is the TCP of the current tool in the current work object; the
  emulator keeps the *flange* in the base frame, so a new tool or work object changes what code 3
  reports for the same physical pose; quaternions are w-first on the wire;
- motion errors that stop the SERVER task (8): a flange outside ``reach_mm`` or a degenerate circle:
  no reply, the socket stays open, nothing more is read until :meth:`RapidServer.restart_program`,
  which also resets the defaults;
- motion timing (9): a move takes ``max(distance / v_tcp, angle / v_ori) * time_scale`` seconds along a
  trajectory in time (``get_cartesian`` and the logger report the interpolated pose); the reply comes at
  the end for a fine point and ``0.1 s * time_scale`` early for a fly-by zone; nothing is read during a
  move, so requests sent meanwhile pile up and are read as one;
- the logger port (10): ``# 0 ...`` Cartesian (1 and 3 decimals) and ``# 1 ...`` joint messages (2
  decimals), ``logger_wait_s`` apart, no terminators, date and time fixed when the logger starts, a clock
  with 2 decimals.

Where they differ (SERVER.mod / upstream; section 12):

- a second client: refused at once (the listening socket is closed after the accept) / accepted into
  the backlog, never served, reset when the first session ends;
- parsing (4): an empty or unreadable parameter, or an 11th one, makes the request malformed (``<code>
  0``) / an unreadable parameter takes its slot's stale value and an 11th is a runtime error;
- refused with ok 0 and nothing changed / accepted: a quaternion with ``|sum q^2 - 1| > 0.1`` in codes
  1, 6, 7, 30, 35, 36 (upstream: the next move stops the task), a speed of 0 or less or a negative
  zone (the next move stops the task), a 513th buffer point (upstream: dropped, ``30 1``), code 36
  without a 35 (upstream: the all-zero circle point stops the task);
- runtime errors (8): the reply ``<code> 0`` and the session goes on / the client is dropped without a
  reply. Upstream raises them for a reply over 80 characters, code 5 on a value shorter than 8
  characters, and an 11th parameter; SERVER.mod avoids all three (a reply that does not fit is refused,
  values are cut only when longer, the 98 info is cut to fit) and raises one only when an I/O device
  is down (``io_offline``);
- digital I/O (7): 97 sets DO n and 96 reads DI n for the indices 0-7 whose signal is bound
  (``bound_outputs``, ``bound_inputs``; by default all eight, as SERVER.mod's default ``doNames`` and
  ``diNames``); any other index, a fraction or a value other than 0/1 is refused / the codes do not
  exist (``<code> 0``). With ``inputs_follow_outputs`` DI n reads what DO n was last set to;
- the logger (10): a message that would exceed 80 characters is sent with fewer decimals (or skipped),
  a second logger client is refused, ``<t>`` restarts after 4 000 000 s, 0.01 s between messages by
  default / the logger drops its client, a second one waits in the backlog, 0.1 s between messages.

For driver tests it can also misbehave on purpose (:meth:`RapidServer.inject`): garbage, partial, split,
silent, dropped, refused and wrongly echoed replies, a program stop, and a stale reply on connect.

What it does not model: the IRB kinematics (joints come from a deterministic toy mapping, see
:func:`joints_from_flange`), joint limits, corner blending of fly-by zones (the path goes through every
target), the upstream RETRY of a failed statement on the next client (section 8; the
``stale_on_connect`` fault gives the visible hazard), external-axis motion (code 34 stores the values and
completes at once), the speed override of the pendant, and the older upstream branches (``master``,
``legacy``, ``repo_reorg``).

Run it::

    python -m drivers.emulators.rapid_server                      # SERVER.mod on 127.0.0.1:5000, logger 5001
    python -m drivers.emulators.rapid_server --port 0 --no-logger -v
    python -m drivers.emulators.rapid_server --inputs 1,2 --outputs 1,2   # only those signals bound
    python -m drivers.emulators.rapid_server --upstream --time-scale 0.1  # the upstream open_abb server

It prints ``listening on HOST:PORT (logger HOST:PORT)`` once bound and runs until SIGINT or SIGTERM.
In Python::

    with RapidServer(accept_delay_s=0.01, time_scale=0.0) as server:                       # SERVER.mod
        ...  # connect to ("127.0.0.1", server.port)
    with RapidServer(flavour="upstream", accept_delay_s=0.01, time_scale=0.0) as server:  # upstream
        ...
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Context, Decimal

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.emulators.harness import serve

__all__ = [
    "FAULTS",
    "FLAVOURS",
    "RapidServer",
    "flange_from_joints",
    "joints_from_flange",
    "main",
    "num_to_str",
    "parse_request",
    "rapid_num",
    "usable_orient",
]

_log = logging.getLogger(__name__)

FLAVOURS = ("server_mod", "upstream")  # the project's drivers/rapid/SERVER.mod, the upstream open_abb server
SERVER_PORT = 5000  # serverPort
LOGGER_PORT = 5001  # loggerPort
MAX_STRING = 80  # RAPID strings hold 80 characters: the receive size and the longest reply (MAX_LINE)
MAX_DATA = 75  # SERVER.mod: the longest data part of a reply, 80 minus "NN N "
N_SLOTS = 10  # parameter slots of the parser (MAX_PARAMS)
BUFFER_CAPACITY = 512  # BUFFER_SIZE
IO_SLOTS = 8  # SERVER.mod: doNames{8} / diNames{8}, protocol indices 0-7 (MAX_IO)
USABLE_ORIENT = 0.1  # a quaternion is usable when |sum q^2 - 1| <= this
LOGGER_WAIT_S = {"server_mod": 0.01, "upstream": 0.1}  # loggerWaitTime of each LOGGER.mod
LOGGER_CLOCK_LIMIT_S = 4_000_000.0  # LOGGER.mod restarts its clock (and date and time) past this
# LOGGER.mod's decimals, tried in turn until a message fits 80 characters (CartesianMessage, JointMessage)
LOGGER_POSE_DECIMALS = ((1, 3, 2), (0, 3, 2), (0, 2, 2), (0, 2, 0))  # (x y z, quaternion, <t>)
LOGGER_JOINT_DECIMALS = ((2, 2), (1, 2), (1, 0))  # (joints, <t>)
FLYBY_LEAD_S = 0.1  # a fly-by move replies this much (times time_scale) before it arrives
SPLIT_GAP_S = 0.05
IDENTITY_FRAME = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
HOME_FLANGE = (1000.0, 0.0, 1000.0, 0.0, 0.0, 1.0, 0.0)  # flange pointing down, well within reach
ROBOT_INFO = "24-53243*ROBOTWARE_5.12.1021.01*2400/16 Type B"
GARBAGE = b"\x00\xfe?garbage"
STALE_REPLY = b"1 1 "
FAULTS = frozenset(
    {"garbage", "partial", "split", "silence", "drop", "drop_after", "bad", "wrong_code", "stop_program"}
    | {"stale_on_connect"}
)
_EXECUTING_FAULTS = frozenset({"partial", "split", "drop_after"})


# -- RAPID numbers ---------------------------------------------------------------------------------------------------

_LITERAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_F32_MAX = float(np.finfo(np.float32).max)
_DECIMAL = Context(prec=80)


def _f32(value: float) -> float:
    """``value`` as a RAPID ``num`` (IEEE single precision), returned as a Python float."""
    return float(np.float32(value))


def rapid_num(token: str) -> float | None:
    """StrToVal: the single-precision value of a RAPID number literal, or None if it does not convert.

    >>> rapid_num("+01.5E2"), rapid_num(".5"), rapid_num("5."), rapid_num("16777217")
    (150.0, 0.5, 5.0, 16777216.0)
    >>> [rapid_num(t) for t in ("", "abc", "0x10", "nan", "inf", "1e39", "03#", " 3")]
    [None, None, None, None, None, None, None, None]
    """
    if not _LITERAL.fullmatch(token):
        return None
    value = float(token)
    if not math.isfinite(value) or abs(value) > _F32_MAX:
        return None
    return _f32(value)


def num_to_str(value: float, decimals: int) -> str:
    """NumToStr: fixed point with ``decimals`` decimals, rounded half away from zero, no exponent.

    A negative value that rounds to zero keeps its sign (``-0.00``); how RAPID prints it is not checked yet.

    >>> num_to_str(3.7, 0), num_to_str(5, 2), num_to_str(9e9, 2), num_to_str(-0.0, 3), num_to_str(-0.001, 2)
    ('4', '5.00', '8999999488.00', '0.000', '-0.00')
    """
    v = _f32(value) + 0.0  # + 0.0 turns an exact -0.0 into 0.0
    quantum = Decimal(1).scaleb(-decimals)
    return f"{Decimal(v).quantize(quantum, rounding=ROUND_HALF_UP, context=_DECIMAL):f}"


@dataclass(frozen=True)
class ParsedRequest:
    """What the server's parser leaves in its globals after one receive."""

    code: float  # the instruction code dispatched on (the previous one if this request has none)
    slots: tuple[float, ...]  # the ten parameter slots (upstream: stale where a token did not convert)
    count: int  # number of parameters, -1 for a malformed request
    too_many: bool = False  # upstream: an 11th parameter, a runtime error (index out of bounds)


def parse_request(
    text: str,
    code: float = 0.0,
    slots: Sequence[float] = (0.0,) * N_SLOTS,
    *,
    flavour: str = "server_mod",
) -> ParsedRequest:
    """Parse one received string the way the server of ``flavour`` does (protocol section 4).

    ``code`` and ``slots`` are the parser's globals before this request. SERVER.mod's ``ParseRequest``
    reads the request completely or not at all: an empty or unreadable parameter, or an 11th, makes it
    malformed (count -1), though the code, once read, is kept:

    >>> parse_request("01 1 2 3 4 5 6 7#").count
    6
    >>> p = parse_request("08 abc 55 #", 3.0)
    >>> p.code, p.count
    (8.0, -1)
    >>> parse_request("03#", 8.0).code, parse_request("03#", 8.0).count
    (8.0, -1)
    >>> parse_request("00 1 2 3 4 5 6 7 8 9 10 11 #").count
    -1

    The upstream parser counts every space-terminated token and leaves a stale value in the slot of one
    that does not convert; an 11th parameter is a runtime error:

    >>> p = parse_request("08 abc 55 #", 3.0, (100.0,) + (0.0,) * 9, flavour="upstream")
    >>> p.code, p.count, p.slots[:2]
    (8.0, 2, (100.0, 55.0))
    >>> parse_request("00 1 2 3 4 5 6 7 8 9 10 11 #", flavour="upstream").too_many
    True
    """
    if flavour not in FLAVOURS:
        raise ValueError(f"unknown flavour {flavour!r}; known: {', '.join(FLAVOURS)}")
    if flavour == "upstream":
        return _parse_upstream(text, code, tuple(slots))
    return _parse_server_mod(text, code, tuple(slots))


def _parse_server_mod(text: str, code: float, slots: tuple[float, ...]) -> ParsedRequest:
    """SERVER.mod's ``ParseRequest``, statement for statement (0-based positions here, 1-based there)."""
    hash_at = text.find("#")
    if not text or hash_at < 0:  # empty-request, no-hash
        return ParsedRequest(code, slots, -1)
    space = text.find(" ")  # the first space anywhere
    if space <= 0 or space > hash_at:  # leading-space, no-code-token (no space, or the first after the '#')
        return ParsedRequest(code, slots, -1)
    value = rapid_num(text[:space])
    if value is None:  # unreadable-code
        return ParsedRequest(code, slots, -1)
    new = list(slots)
    count = 0
    all_read = True
    start = space + 1
    while start < hash_at:
        end = text.find(" ", start)
        if end < 0 or end > hash_at:  # no space before the '#': the rest is not a parameter
            break
        count += 1
        if count > N_SLOTS:  # too-many-params
            all_read = False
        elif end == start:  # empty-param
            all_read = False
        else:
            converted = rapid_num(text[start:end])
            if converted is None:  # unreadable-param
                all_read = False
            else:
                new[count - 1] = converted
        start = end + 1
    return ParsedRequest(value, tuple(new), count if all_read else -1)


def _parse_upstream(text: str, code: float, slots: tuple[float, ...]) -> ParsedRequest:
    hash_at = text.find("#")
    if hash_at < 0:
        return ParsedRequest(code, slots, -1)
    space = text.find(" ")  # the first space anywhere, even after the '#'
    value = rapid_num(text if space < 0 else text[:space])
    if value is None:
        return ParsedRequest(code, slots, -1)
    new = list(slots)
    count = 0
    start = space + 1
    while True:
        end = text.find(" ", start)
        if end < 0 or end > hash_at:  # a parameter must end at a space before the '#'
            break
        if count == N_SLOTS:
            return ParsedRequest(value, tuple(new), count + 1, too_many=True)
        converted = rapid_num(text[start:end])
        if converted is not None:
            new[count] = converted
        count += 1
        start = end + 1
    return ParsedRequest(value, tuple(new), count)


def usable_orient(q: Sequence[float]) -> bool:
    """SERVER.mod's ``UsableOrient``: the squared norm of the quaternion within 0.1 of 1.

    >>> usable_orient((1, 0, 0, 0)), usable_orient((0.5, 0, 0.5, 0)), usable_orient((0, 0, 0, 0))
    (True, False, False)
    """
    return abs(sum(float(v) * float(v) for v in q) - 1.0) <= USABLE_ORIENT


def clip_join(head: str, tail: str, room: int = MAX_DATA) -> str:
    """SERVER.mod's ``ClipJoin``: ``head + tail``, the tail cut so that the result has at most ``room`` characters.

    >>> clip_join("abc", "defg", 5), clip_join("abcde", "f", 5)
    ('abcde', 'abcde')
    """
    left = room - len(head)
    if left <= 0 or not tail:
        return head
    return head + tail[:left]


# -- poses and the toy joint mapping ---------------------------------------------------------------------------------


def _rotation(q_wxyz: Sequence[float]) -> Rotation:
    """A rotation from a w-first quaternion; a (near) zero quaternion gives the identity."""
    w, x, y, z = (float(v) for v in q_wxyz)
    if w * w + x * x + y * y + z * z < 1e-12:
        return Rotation.identity()
    return Rotation.from_quat([x, y, z, w])


def _pose(seven: Sequence[float]) -> np.ndarray:
    """4x4 transform from ``x y z q1 q2 q3 q4`` (mm, w-first quaternion, normalised here)."""
    T = np.eye(4)
    T[:3, :3] = _rotation(seven[3:7]).as_matrix()
    T[:3, 3] = [float(v) for v in seven[:3]]
    return T


def _seven(T: np.ndarray) -> tuple[float, ...]:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat(canonical=True)
    return (float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), float(w), float(x), float(y), float(z))


def _transform(p: np.ndarray, r: Rotation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = r.as_matrix()
    T[:3, 3] = p
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# A plausible-looking arm, NOT the IRB kinematics: a shoulder this high above the base origin and two
# equal links reach the flange position (elbow up); the wrist angles are XYX Euler angles of the flange
# orientation relative to the j1 frame, zero when the flange points along base x (ABB's home).
SHOULDER_Z_MM = 500.0
LINK_MM = 1600.0
_R_HOME = Rotation.from_euler("y", 90, degrees=True)


def joints_from_flange(T_base_flange: np.ndarray) -> np.ndarray:
    """Six joint values (degrees) for a flange pose: a deterministic, continuous toy mapping.

    j1 is the azimuth of the flange position, j2 and j3 the shoulder and elbow of a two-link arm
    (``LINK_MM`` links, shoulder ``SHOULDER_Z_MM`` above the base) reaching that position, j4..j6 the
    XYX Euler angles of the flange orientation relative to the j1 frame (j5 = 0 is the wrist
    singularity, as on the real arm). It is not a kinematic model of any ABB robot. It inverts
    :func:`flange_from_joints` for 0 < j5 < 180 and for positions in front of the shoulder.

    >>> np.round(joints_from_flange(_pose(HOME_FLANGE)), 2).tolist()
    [0.0, -6.12, 49.1, 0.0, 90.0, 0.0]
    """
    x, y, z = (float(v) for v in T_base_flange[:3, 3])
    r = math.hypot(x, y)
    j1 = math.atan2(y, x) if r > 1e-9 else 0.0
    h = z - SHOULDER_Z_MM
    d = min(max(math.hypot(r, h), 1e-6), 2 * LINK_MM)
    elbow = math.acos(max(-1.0, min(1.0, 1.0 - d * d / (2 * LINK_MM * LINK_MM))))
    lift = math.acos(max(-1.0, min(1.0, d / (2 * LINK_MM))))
    j2 = math.atan2(r, h) - lift
    j3 = math.pi / 2 - elbow
    wrist = Rotation.from_euler("z", j1).inv() * Rotation.from_matrix(T_base_flange[:3, :3]) * _R_HOME.inv()
    j4, j5, j6 = wrist.as_euler("XYX")
    return np.degrees([j1, j2, j3, j4, j5, j6])


def flange_from_joints(joints_deg: Sequence[float]) -> np.ndarray:
    """The flange pose (4x4, mm) of six joint values under the toy mapping of :func:`joints_from_flange`.

    >>> T = flange_from_joints([10, -20, 30, 40, 50, 60])
    >>> np.round(joints_from_flange(T), 6).tolist()
    [10.0, -20.0, 30.0, 40.0, 50.0, 60.0]
    """
    j1, j2, j3, j4, j5, j6 = np.radians(np.asarray(joints_deg, float))
    elbow = math.pi / 2 - j3
    d = LINK_MM * math.sqrt(max(0.0, 2.0 - 2.0 * math.cos(elbow)))
    lift = math.acos(max(-1.0, min(1.0, d / (2 * LINK_MM))))
    phi = j2 + lift
    r, h = d * math.sin(phi), d * math.cos(phi)
    p = np.array([r * math.cos(j1), r * math.sin(j1), h + SHOULDER_Z_MM])
    rot = Rotation.from_euler("z", j1) * Rotation.from_euler("XYX", [j4, j5, j6]) * _R_HOME
    return _transform(p, rot)


@dataclass
class _Segment:
    """One planned motion from ``t0`` to ``t1`` (monotonic seconds); ``at(s)`` gives (flange, joints)."""

    t0: float
    t1: float
    at: Callable[[float], tuple[np.ndarray, np.ndarray]]
    end: tuple[np.ndarray, np.ndarray]

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if t >= self.t1:
            return self.end
        return self.at(max(0.0, (t - self.t0) / (self.t1 - self.t0)))


class _Arc:
    """The circle through p0, pc, p1 (MoveC), traversed from p0 through pc to p1."""

    def __init__(self, p0: np.ndarray, pc: np.ndarray, p1: np.ndarray) -> None:
        ab, ac = pc - p0, p1 - p0
        n = np.cross(ab, ac)
        nn = float(n @ n)
        shortest = min(np.linalg.norm(ab), np.linalg.norm(ac), np.linalg.norm(p1 - pc))
        if shortest < 0.1 or nn < 1e-6 * float(ab @ ab) * float(ac @ ac):
            raise _MotionError("circle points too close or in line (MoveC)")
        self.center = p0 + (np.cross(n, ab) * float(ac @ ac) + np.cross(ac, n) * float(ab @ ab)) / (2 * nn)
        self.radius = float(np.linalg.norm(p0 - self.center))
        self.u = (p0 - self.center) / self.radius
        self.v = np.cross(n / math.sqrt(nn), self.u)
        q = p1 - self.center
        self.sweep = math.atan2(float(q @ self.v), float(q @ self.u)) % (2 * math.pi)
        self.p1 = p1
        self.length = self.radius * self.sweep

    def point(self, s: float) -> np.ndarray:
        if s >= 1.0:
            return self.p1
        a = s * self.sweep
        return self.center + self.radius * (math.cos(a) * self.u + math.sin(a) * self.v)


# -- control flow inside the emulated tasks --------------------------------------------------------------------------


class _Interrupted(Exception):
    """A wait was interrupted from outside the task."""


class _Stop(_Interrupted):
    """stop(): leave the task."""


class _Restart(_Interrupted):
    """restart_program(): PP to main."""


class _MotionError(Exception):
    """A motion error that stops the SERVER task (protocol section 8)."""


class _RuntimeError(Exception):
    """A RAPID runtime error (protocol section 8): upstream drops the client without a reply, SERVER.mod answers
    ``<code> 0`` and goes on."""


class _BadMessage(Exception):
    """The command rejects its parameters: reply ``<code> 0``."""


class _Waiter:
    """Interruptible waits for one task thread: ``poke()`` wakes it, ``check`` decides what to raise.

    Deadlines are on ``clock``. After a poke the thread looks at the clock again; :meth:`looked` lets
    another thread wait until it has and is waiting again, having done whatever fell due (for a test
    that moves an injected clock).
    """

    def __init__(self, check: Callable[[], None], clock: Callable[[], float]) -> None:
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._check = check
        self._clock = clock
        self._looks = threading.Condition()
        self._pokes = 0  # pokes sent
        self._seen = 0  # pokes sent before the thread last looked at the clock and waited again

    def poke(self) -> int:
        """Wake the thread; returns the number of this poke (for :meth:`looked`)."""
        with self._looks:
            self._pokes += 1
            number = self._pokes
        try:
            self._w.send(b"!")
        except OSError:
            pass
        return number

    def looked(self, poke: int, timeout: float) -> bool:
        """Wait until the thread has looked at the clock after poke number ``poke`` and blocks again."""
        with self._looks:
            return self._looks.wait_for(lambda: self._seen >= poke, timeout)

    def wait(self, sock: socket.socket | None, timeout: float | None) -> bool:
        """Wait until ``sock`` is readable (True) or ``timeout`` passes (False); raise when interrupted."""
        return self._wait_until(sock, None if timeout is None else self._clock() + timeout)

    def _wait_until(self, sock: socket.socket | None, deadline: float | None) -> bool:
        while True:
            with self._looks:
                pokes = self._pokes
            self._check()
            remaining = None if deadline is None else max(0.0, deadline - self._clock())
            if remaining != 0.0:  # it will block: what the pokes so far asked for is done
                with self._looks:
                    self._seen = max(self._seen, pokes)
                    self._looks.notify_all()
            ready, _, _ = select.select([self._r] if sock is None else [sock, self._r], [], [], remaining)
            if self._r in ready:
                try:
                    while self._r.recv(256):
                        pass
                except OSError:
                    pass
                continue
            if ready:
                return True
            if deadline is not None and self._clock() >= deadline:
                return False

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.wait(None, seconds)
        else:
            self._check()

    def sleep_until(self, t: float) -> None:
        """Wait until the clock reads ``t`` (at once if it is past)."""
        self._wait_until(None, t)

    def close(self) -> None:
        self._r.close()
        self._w.close()


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    deadline = time.monotonic() + 2.0
    while True:
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
            sock.listen(4)
            return sock
        except OSError:
            sock.close()
            if port == 0 or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _close(sock: socket.socket | None) -> None:
    if sock is not None:
        try:
            sock.close()
        except OSError:
            pass


def _send(sock: socket.socket, payload: bytes) -> None:
    try:
        sock.sendall(payload)
    except OSError as exc:  # the client went away: the next receive notices
        _log.debug("send failed: %s", exc)


def _io_indices(indices: Iterable[int], what: str) -> frozenset[int]:
    """A set of digital I/O indices, each a whole number 0-7 (SERVER.mod's slots)."""
    out = set()
    for index in indices:
        if isinstance(index, bool) or int(index) != index or not 0 <= int(index) < IO_SLOTS:
            raise ValueError(f"{what}: {index!r} is not an I/O index 0-{IO_SLOTS - 1}")
        out.add(int(index))
    return frozenset(out)


# the parameter counts an instruction accepts, and the command that runs it (its reply data, None for no reply)
_Instruction = tuple[tuple[int, ...], Callable[[tuple[float, ...]], "str | None"]]


# -- the emulator ----------------------------------------------------------------------------------------------------


class RapidServer:
    """The ``SERVER`` (motion port) and ``LOGGER`` (logger port) tasks of one ABB controller.

    ``flavour`` is the server it imitates: ``"server_mod"`` (the project's ``drivers/rapid/SERVER.mod``
    and ``LOGGER.mod``, the default) or ``"upstream"`` (the open_abb server; see the module docstring).

    ``port=0`` and ``logger_port=0`` pick free ports (read :attr:`port` and :attr:`logger_port` after
    :meth:`start`); ``logger_port=None`` runs no logger. ``time_scale`` multiplies every move duration
    (0 = instantaneous). ``start_flange`` is the flange pose in the base frame at start-up
    (``x y z q1 q2 q3 q4``, mm, w-first). ``robot_info`` is what code 98 reports (serial number,
    RobotWare version and robot type joined by ``*``). ``logger_wait_s`` is the logger's pause after each
    message (by default the flavour's ``loggerWaitTime``: 0.01 s for SERVER.mod, 0.1 s upstream).

    Digital I/O (SERVER.mod only): ``bound_outputs`` and ``bound_inputs`` are the indices (0-7) whose
    ``doNames`` / ``diNames`` entry names a signal that ``AliasIO`` bound at program start; requests for
    any other index are refused. By default all eight, as SERVER.mod's default names. ``io_offline``
    are bound indices whose I/O device is not running: a request for them raises a runtime error, which
    SERVER.mod's handler answers with ``<code> 0``. ``io_codes=False`` gives a server without the codes
    96 and 97 (``<code> 0``, the same answer SERVER.mod gives when nothing is bound); the upstream server
    never has them.

    ``clock`` is the controller's clock (monotonic seconds, ``time.monotonic`` by default): every wait of
    the tasks (moves, the accept delay, the gap of a split reply, the logger's period) and the logger's
    time stamps run on it. A test can give a clock that stands still until it moves it; after moving
    it, :meth:`wake` has the tasks look at it again. :attr:`replies` holds every payload sent on the
    motion port (a split reply is two) and :meth:`unread_bytes` what the client sent that is not read yet.

    The state attributes (:attr:`tool`, :attr:`wobj`, :attr:`speed`, :attr:`zone`, :attr:`outputs`,
    :attr:`inputs`, :attr:`buffer`, :attr:`requests`, :attr:`replies`, :attr:`moves`,
    :attr:`program_running`) are written under a lock by the server thread and can be read by tests at
    any time; :meth:`wait_until` waits for a condition on them. :attr:`listen_count` and
    :attr:`accept_count` count (re)opened listening sockets and accepted clients of the motion port
    (:attr:`logger_listen_count` for the logger), so a test can wait for a re-listen.
    The logger also waits ``accept_delay_s`` after its accept; keep ``logger_wait_s`` above 0 (at 0 it
    sends as fast as the socket takes, and drops a client that stops reading for 2 s).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        logger_port: int | None = 0,
        *,
        flavour: str = "server_mod",
        io_codes: bool | None = None,
        bound_outputs: Iterable[int] = range(IO_SLOTS),
        bound_inputs: Iterable[int] = range(IO_SLOTS),
        io_offline: Iterable[int] = (),
        accept_delay_s: float = 0.5,
        time_scale: float = 1.0,
        logger_wait_s: float | None = None,
        reach_mm: float = 2550.0,
        inputs_follow_outputs: bool = True,
        start_flange: Sequence[float] = HOME_FLANGE,
        robot_info: str = ROBOT_INFO,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if flavour not in FLAVOURS:
            raise ValueError(f"unknown flavour {flavour!r}; known: {', '.join(FLAVOURS)}")
        if io_codes is None:
            io_codes = flavour == "server_mod"
        if io_codes and flavour == "upstream":
            raise ValueError("the upstream open_abb server has no digital I/O codes (96, 97)")
        if logger_wait_s is None:
            logger_wait_s = LOGGER_WAIT_S[flavour]
        if time_scale < 0 or accept_delay_s < 0 or logger_wait_s < 0:
            raise ValueError("time_scale, accept_delay_s and logger_wait_s must be >= 0")
        if len(start_flange) != 7:
            raise ValueError("start_flange is x y z q1 q2 q3 q4")
        self.flavour = flavour
        self.host = host
        self.port = int(port)
        self.logger_port = None if logger_port is None else int(logger_port)
        self.io_codes = io_codes
        self.bound_outputs = _io_indices(bound_outputs, "bound_outputs")
        self.bound_inputs = _io_indices(bound_inputs, "bound_inputs")
        self.io_offline = _io_indices(io_offline, "io_offline")
        self.accept_delay_s = float(accept_delay_s)
        self.time_scale = float(time_scale)
        self.logger_wait_s = float(logger_wait_s)
        self.reach_mm = float(reach_mm)
        self.inputs_follow_outputs = inputs_follow_outputs
        self.robot_info = robot_info
        self._clock = clock
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)  # notified when the state tests read changes
        self._init_state(start_flange)
        self._commands = self._command_table(io_codes)
        self._init_tasks()

    @property
    def server_mod(self) -> bool:
        """True when imitating the project's SERVER.mod (the default flavour)."""
        return self.flavour == "server_mod"

    def _init_state(self, start_flange: Sequence[float]) -> None:
        """The robot at ``start_flange``, the I/O, the records tests read, and the program's defaults."""
        flange = _pose(start_flange)
        self._rest: tuple[np.ndarray, np.ndarray] = (flange, joints_from_flange(flange))
        self._segments: list[_Segment] = []
        self.outputs: dict[int, bool] = {}
        self.inputs: dict[int, bool] = {}
        self._forced_inputs: set[int] = set()
        self.buffer: list[tuple[tuple[float, ...], tuple[float, ...]]] = []
        self.requests: list[bytes] = []
        self.replies: list[bytes] = []
        self.moves: list[tuple] = []
        self.listen_count = 0
        self.accept_count = 0
        self.logger_listen_count = 0
        self._faults: list[list] = []  # [fault, code, remaining, to skip first]
        self._reset_program()

    def _command_table(self, io_codes: bool) -> dict[int, _Instruction]:
        """Instruction code -> (the parameter counts it accepts, the command)."""
        commands: dict[int, _Instruction] = {
            0: ((0,), lambda p: ""),
            1: ((7,), self._cmd_set_cartesian),
            2: ((6,), self._cmd_set_joints),
            3: ((0,), self._cmd_get_cartesian),
            4: ((0,), self._cmd_get_joints),
            5: ((0,), self._cmd_get_external_axis),
            6: ((7,), self._cmd_set_tool),
            7: ((7,), self._cmd_set_workobject),
            8: ((4, 2), self._cmd_set_speed),
            9: ((4,), self._cmd_set_zone),
            30: ((7,), self._cmd_buffer_add),
            31: ((0,), self._cmd_clear_buffer),
            32: ((0,), lambda p: num_to_str(len(self.buffer), 2)),
            33: ((0,), self._cmd_buffer_execute),
            34: ((6,), self._cmd_set_external_axis),
            35: ((7,), self._cmd_circle_point),
            36: ((7,), self._cmd_move_circular),
            98: ((0,), self._cmd_robot_info),
            99: ((0,), lambda p: None),
        }
        if io_codes:
            commands[96] = ((0, 1), self._cmd_read_input)
            commands[97] = ((1, 2), self._cmd_set_output)
        return commands

    def _init_tasks(self) -> None:
        """The SERVER and LOGGER tasks' waits, sockets and threads (nothing runs before :meth:`start`)."""
        self._stopping = False
        self._restart_pending = False
        self._restart_done = threading.Event()
        self._waiter = _Waiter(self._check_motion_task, self._clock)
        self._log_waiter = _Waiter(self._check_logger_task, self._clock)
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._log_listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._started = False
        self._closed = False

    # -- lifecycle ---------------------------------------------------------------------------------------------------
    def start(self) -> RapidServer:
        """Bind both ports and start the SERVER and LOGGER threads. Returns self."""
        if self._started:
            raise RuntimeError("RapidServer.start() called twice")
        self._started = True
        try:
            self._listener = _listen(self.host, self.port)
            self.port = self._listener.getsockname()[1]
            self.listen_count = 1
            if self.logger_port is not None:
                self._log_listener = _listen(self.host, self.logger_port)
                self.logger_port = self._log_listener.getsockname()[1]
                self.logger_listen_count = 1
        except OSError:
            self.stop()
            raise
        self._start_logger_clock()
        self._threads = [threading.Thread(target=self._motion_task, name=f"rapid-server:{self.port}", daemon=True)]
        if self._log_listener is not None:
            self._threads.append(
                threading.Thread(target=self._logger_task, name=f"rapid-logger:{self.logger_port}", daemon=True)
            )
        for thread in self._threads:
            thread.start()
        _log.info("RAPID server emulator on %s:%s (logger %s)", self.host, self.port, self.logger_port)
        return self

    def stop(self) -> None:
        """Close every socket and join the threads. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        self._waiter.poke()
        self._log_waiter.poke()
        for thread in self._threads:
            thread.join(timeout=5.0)
        with self._lock:
            _close(self._client)
            self._client = None
        _close(self._listener)
        _close(self._log_listener)
        self._waiter.close()
        self._log_waiter.close()

    def __enter__(self) -> RapidServer:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- what tests read and do --------------------------------------------------------------------------------------
    def tcp_pose(self) -> tuple[float, ...]:
        """The TCP of the current tool in the current work object now: ``x y z q1 q2 q3 q4`` (mm, w first)."""
        with self._lock:
            flange = self._state_now()[0]
            tool, wobj = self.tool, self.wobj
        return _seven(_inv(_pose(wobj)) @ flange @ _pose(tool))

    def flange_pose(self) -> tuple[float, ...]:
        """The flange in the robot base frame now: ``x y z q1 q2 q3 q4``."""
        with self._lock:
            return _seven(self._state_now()[0])

    def joints(self) -> tuple[float, ...]:
        """The six joint values now, degrees (toy mapping, see :func:`joints_from_flange`)."""
        with self._lock:
            return tuple(float(j) for j in self._state_now()[1])

    def restart_program(self) -> None:
        """The operator's "PP to main": the program runs again with the defaults of protocol section 2.

        Tool, work object, speed, zone, motion buffer, circle point, external-axis target and parser
        globals are reset; the robot stays where it is; digital outputs keep their values. The current
        client is closed and a new listening socket is opened, as a fresh program start does. Any move
        in progress stops where it is.
        """
        thread = self._threads[0] if self._threads else None
        if thread is None or not thread.is_alive():
            with self._lock:
                self._reset_program()
            return
        self._restart_done.clear()
        with self._lock:
            self._restart_pending = True
        self._waiter.poke()
        if not self._restart_done.wait(5.0):
            raise RuntimeError("the emulated SERVER task did not restart")

    def inject(self, fault: str, *, code: int | None = None, count: int = 1, after: int = 0) -> None:
        """Give the next ``count`` requests (with dispatched code ``code``, if given) ``fault`` instead,
        once ``after`` such requests have been served normally.

        Faults: ``garbage``, ``partial``, ``split``, ``silence``, ``drop``, ``drop_after``, ``bad``,
        ``wrong_code``, ``stop_program``, and ``stale_on_connect`` (the next ``count`` accepted
        connections get an unsolicited ``1 1`` reply at once; ``code`` is ignored).
        """
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; known: {', '.join(sorted(FAULTS))}")
        if count < 1 or after < 0:
            raise ValueError("count must be >= 1 and after >= 0")
        with self._lock:
            self._faults.append([fault, code, int(count), int(after)])

    def set_input(self, index: int, value: bool) -> None:
        """Set digital input ``index`` (it then no longer follows its output)."""
        with self._lock:
            self.inputs[int(index)] = bool(value)
            self._forced_inputs.add(int(index))

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
        """Wait until ``predicate()`` holds (True) or ``timeout_s`` passes (False).

        It is checked now and again whenever the state tests read changes: a request received, a reply
        sent, a move planned, a client accepted or dropped, a listening socket reopened, the program
        stopped or restarted. (Not as the robot moves: a pose changes with the clock, not with events.)
        """
        with self._changed:
            return self._changed.wait_for(predicate, timeout_s)

    def wake(self, timeout_s: float = 10.0) -> bool:
        """After moving an injected clock: wake the tasks and return once each has looked at the clock
        again, done what fell due (a reply at the end of a move, a logger message) and waits again
        (True), or after ``timeout_s`` (False). A task that is not running is skipped.
        """
        pokes = []
        for thread, waiter in zip(self._threads, (self._waiter, self._log_waiter), strict=False):
            if thread.is_alive():
                pokes.append((thread, waiter, waiter.poke()))
        return all(waiter.looked(poke, timeout_s) or not thread.is_alive() for thread, waiter, poke in pokes)

    def unread_bytes(self) -> int:
        """How many bytes the motion port's client has sent that the SERVER task has not read yet."""
        import fcntl
        import termios

        with self._lock:
            client = self._client
            if client is None:
                return 0
            try:
                return int.from_bytes(fcntl.ioctl(client.fileno(), termios.FIONREAD, b"\0\0\0\0"), sys.byteorder)
            except OSError:
                return 0

    def _notify(self) -> None:
        """Wake :meth:`wait_until`."""
        with self._changed:
            self._changed.notify_all()

    # -- program state -----------------------------------------------------------------------------------------------
    def _reset_program(self) -> None:
        """The routine that initialises the defaults (``InitDefaults``, protocol section 2), and the parser globals."""
        self.tool: tuple[float, ...] = IDENTITY_FRAME
        self.wobj: tuple[float, ...] = IDENTITY_FRAME
        self.speed: tuple[float, ...] = (100.0, 50.0, 0.0, 0.0)
        self.zone: tuple = (False, _f32(0.3), _f32(0.3), _f32(0.03))
        self.buffer.clear()
        self._circle: tuple[float, ...] = (0.0,) * 7
        self._circle_set = False  # SERVER.mod's circPointSet
        self._external_axes: tuple[float, ...] = (_f32(9e9),) * 6
        self._code = 0.0
        self._slots: tuple[float, ...] = (0.0,) * N_SLOTS
        self.program_running = True

    def _check_motion_task(self) -> None:
        if self._stopping:
            raise _Stop
        if self._restart_pending:
            raise _Restart

    def _check_logger_task(self) -> None:
        if self._stopping:
            raise _Stop

    def _take_fault(self, code: float) -> str | None:
        with self._lock:
            for entry in self._faults:
                fault, want, _, after = entry
                if fault != "stale_on_connect" and (want is None or float(want) == code):
                    if after > 0:
                        entry[3] -= 1
                        continue
                    entry[2] -= 1
                    if entry[2] <= 0:
                        self._faults.remove(entry)
                    return fault
        return None

    def _take_connect_fault(self) -> bool:
        with self._lock:
            for entry in self._faults:
                if entry[0] == "stale_on_connect":
                    entry[2] -= 1
                    if entry[2] <= 0:
                        self._faults.remove(entry)
                    return True
        return False

    # -- the SERVER task ---------------------------------------------------------------------------------------------
    def _motion_task(self) -> None:
        try:
            while True:
                try:
                    self._session()
                except _Restart:
                    with self._lock:
                        self._restart_pending = False
                        self._freeze()
                        self._reset_program()
                        self._notify()
                    _log.info("program restarted (PP to main): defaults restored")
                    self._end_session()
                    self._restart_done.set()
        except _Stop:
            pass
        except Exception:  # a bug in the emulator: make it loud, the thread is gone
            _log.exception("the emulated SERVER task crashed")
            raise

    def _session(self) -> None:
        assert self._listener is not None
        self._waiter.wait(self._listener, None)
        try:
            client, peer = self._listener.accept()
        except OSError:
            return
        if self.server_mod:  # AcceptClient closes the listening socket: a second client is refused at once
            _close(self._listener)
            self._listener = None
        client.settimeout(2.0)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._client = client
            self.accept_count += 1
            self._notify()
        _log.info("client %s connected", peer)
        if self._take_connect_fault():
            _log.debug("fault stale_on_connect: %r", STALE_REPLY)
            self._reply(client, STALE_REPLY)
        self._waiter.sleep(self.accept_delay_s)
        while True:
            if not self.program_running:
                self._waiter.wait(None, None)  # stopped: only restart_program() or stop() gets out
            self._waiter.wait(client, None)
            try:
                data = client.recv(MAX_STRING)
            except OSError:
                data = b""
            if not data:
                _log.info("client %s closed the connection", peer)
                break
            if not self._handle(client, data):
                break
        self._end_session()

    def _reply(self, client: socket.socket, payload: bytes) -> None:
        """Send on the motion port, and record it in :attr:`replies`."""
        _send(client, payload)
        with self._lock:
            self.replies.append(bytes(payload))
            self._notify()

    def _end_session(self) -> None:
        """Close the client and the listening socket, then listen again on the same port."""
        with self._lock:
            client, self._client = self._client, None
        _close(client)
        _close(self._listener)
        self._listener = _listen(self.host, self.port)
        with self._lock:
            self.listen_count += 1
            self._notify()

    def _handle(self, client: socket.socket, data: bytes) -> bool:
        """Serve one receive. False ends the session (close, listen again)."""
        with self._lock:
            self.requests.append(bytes(data))
            parsed = parse_request(data.decode("latin-1"), self._code, self._slots, flavour=self.flavour)
            self._notify()
        fault = self._take_fault(parsed.code)
        code_text = num_to_str(parsed.code, 0)
        _log.debug("<- %r (code %s, %d params)%s", data, code_text, parsed.count, f" fault {fault}" if fault else "")
        if fault is None or fault in _EXECUTING_FAULTS:
            with self._lock:
                self._code, self._slots = parsed.code, parsed.slots
            if parsed.too_many:  # upstream only
                _log.info("runtime error: more than %d parameters; dropping the client", N_SLOTS)
                return False
            try:
                reply = self._dispatch(parsed)
            except _MotionError as exc:
                self._stop_program(str(exc))
                return True
            except _RuntimeError as exc:
                if not self.server_mod:
                    _log.info("runtime error: %s; dropping the client", exc)
                    return False
                _log.info("runtime error: %s; refused, the session goes on", exc)
                reply = f"{code_text} 0 "  # HandleRequest's ERROR handler
            if reply is None:  # 99
                _log.info("close requested (99)")
                return False
            if len(reply) > MAX_STRING:  # upstream only: SERVER.mod's ReplyText never builds one
                _log.info("runtime error: reply %r is longer than %d characters", reply, MAX_STRING)
                return False
            payload = reply.encode("latin-1")
            _log.debug("-> %r", payload)
            if fault == "drop_after":
                return False
            if fault == "partial":
                self._reply(client, payload[: max(1, len(payload) // 2)])
            elif fault == "split":
                half = max(1, len(payload) // 2)
                self._reply(client, payload[:half])
                self._waiter.sleep(SPLIT_GAP_S)
                self._reply(client, payload[half:])
            else:
                self._reply(client, payload)
            return True
        if fault == "garbage":
            self._reply(client, GARBAGE)
        elif fault == "bad":
            self._reply(client, f"{code_text} 0 ".encode())
        elif fault == "wrong_code":
            self._reply(client, f"{num_to_str(parsed.code + 1, 0)} 1 ".encode())
        elif fault == "drop":
            return False
        elif fault == "stop_program":
            self._stop_program("injected fault")
        # "silence": nothing at all
        return True

    def _dispatch(self, parsed: ParsedRequest) -> str | None:
        """The reply to a parsed request (None for none); SERVER.mod's ``HandleRequest`` in that flavour.

        A malformed request, an unknown code, a wrong parameter count or a command that refuses its
        values (:class:`_BadMessage`) is ``<code> 0``. In SERVER.mod a reply whose data would exceed
        ``MAX_DATA`` characters is ``<code> 0`` too (the command has been carried out all the same).
        """
        code_text = num_to_str(parsed.code, 0)
        bad = f"{code_text} 0 "
        if parsed.count < 0 or not float(parsed.code).is_integer() or int(parsed.code) not in self._commands:
            return bad
        counts, command = self._commands[int(parsed.code)]
        if parsed.count not in counts:
            return bad
        try:
            data = command(parsed.slots[: parsed.count])
        except _BadMessage:
            return bad
        if data is None:
            return None
        if self.server_mod and len(data) > MAX_DATA:  # AddField: replyTooLong
            return bad
        reply = f"{code_text} 1 {data}"
        if self.server_mod and len(reply) > MAX_STRING:  # ReplyText's guard
            return bad
        return reply

    def _stop_program(self, reason: str) -> None:
        with self._lock:
            self.program_running = False
            self._freeze()
            self._notify()
        _log.warning("motion error, the SERVER task stops: %s", reason)

    # -- commands ----------------------------------------------------------------------------------------------------
    # In SERVER.mod a command checks its values first and refuses (_BadMessage) with nothing changed; the
    # comments name the ``! REFUSE:`` markers of drivers/rapid/SERVER.mod. Upstream takes what parses.
    def _check_orient(self, p: Sequence[float]) -> None:
        """``UsableOrient`` on the quaternion of a 7-value pose (SERVER.mod only)."""
        if self.server_mod and not usable_orient(p[3:7]):
            raise _BadMessage

    def _cmd_set_cartesian(self, p: tuple[float, ...]) -> str:
        self._check_orient(p)  # 1-orient
        self._move_linear(1, p, self.speed)
        return ""

    def _cmd_set_joints(self, p: tuple[float, ...]) -> str:
        self._move_joints(p, self.speed)
        return ""

    def _cmd_get_cartesian(self, p: tuple[float, ...]) -> str:
        pose = self.tcp_pose()
        return " ".join([num_to_str(v, 2) for v in pose[:3]] + [num_to_str(v, 3) for v in pose[3:]])

    def _cmd_get_joints(self, p: tuple[float, ...]) -> str:
        return " ".join(num_to_str(v, 2) for v in self.joints())

    def _cmd_get_external_axis(self, p: tuple[float, ...]) -> str:
        """Each stored value with 2 decimals, cut to 8 characters (upstream: always, an error when shorter)."""
        fields = []
        for value in self._external_axes:
            text = num_to_str(value, 2)
            if len(text) < 8 and not self.server_mod:
                raise _RuntimeError(f"StrPart past the end of {text!r} (code 5 cuts values to 8 characters)")
            fields.append(text[:8])
        return " ".join(fields)

    def _cmd_set_tool(self, p: tuple[float, ...]) -> str:
        self._check_orient(p)  # 6-orient
        with self._lock:
            self.tool = tuple(p)
        return ""

    def _cmd_set_workobject(self, p: tuple[float, ...]) -> str:
        self._check_orient(p)  # 7-orient
        with self._lock:
            self.wobj = tuple(p)
        return ""

    def _cmd_set_speed(self, p: tuple[float, ...]) -> str:
        if self.server_mod:
            if not (p[0] > 0 and p[1] > 0):  # 8-speed
                raise _BadMessage
            if len(p) == 4 and not (p[2] >= 0 and p[3] >= 0):  # 8-axis-speed
                raise _BadMessage
        with self._lock:
            self.speed = tuple(p) if len(p) == 4 else (p[0], p[1], *self.speed[2:])
        return ""

    def _cmd_set_zone(self, p: tuple[float, ...]) -> str:
        fine = p[0] == 1
        if self.server_mod and not fine and not all(v >= 0 for v in p[1:4]):  # 9-zone
            raise _BadMessage
        with self._lock:
            self.zone = (True, 0.0, 0.0, 0.0) if fine else (False, p[1], p[2], p[3])
        return ""

    def _cmd_buffer_add(self, p: tuple[float, ...]) -> str:
        with self._lock:
            full = len(self.buffer) >= BUFFER_CAPACITY
        if self.server_mod and full:  # 30-full
            raise _BadMessage
        self._check_orient(p)  # 30-orient
        with self._lock:
            if not full:  # upstream: a point past the capacity is dropped, and ok 1 all the same
                self.buffer.append((tuple(p), self.speed))
        return ""

    def _cmd_clear_buffer(self, p: tuple[float, ...]) -> str:
        with self._lock:
            self.buffer.clear()
        return ""

    def _cmd_buffer_execute(self, p: tuple[float, ...]) -> str:
        with self._lock:
            points = list(self.buffer)
        for target, speed in points:
            self._move_linear(33, target, speed)
        return ""

    def _cmd_set_external_axis(self, p: tuple[float, ...]) -> str:
        speed = self.speed
        self._check_speed(speed)
        with self._lock:
            self._external_axes = tuple(p)
            self.moves.append((34, tuple(p), speed))
            self._notify()
        return ""

    def _cmd_circle_point(self, p: tuple[float, ...]) -> str:
        self._check_orient(p)  # 35-orient
        with self._lock:
            self._circle = tuple(p)
            self._circle_set = True
        return ""

    def _cmd_move_circular(self, p: tuple[float, ...]) -> str:
        if self.server_mod and not self._circle_set:  # 36-no-circle-point
            raise _BadMessage
        self._check_orient(p)  # 36-orient
        self._move_circular(p, self.speed)
        return ""

    def _cmd_robot_info(self, p: tuple[float, ...]) -> str:
        """``<serial>*<RobotWare version>*<robot type>``; SERVER.mod's ``SystemInfo`` cuts it to fit ``MAX_DATA``."""
        if not self.server_mod:
            return self.robot_info
        serial, version, kind = [*self.robot_info.split("*", 2), "", ""][:3]
        info = clip_join(serial, "*")
        info = clip_join(info, version)
        info = clip_join(info, "*")
        return clip_join(info, kind)

    def _io_index(self, value: float, bound: frozenset[int]) -> int:
        """SERVER.mod's ``IoIndexOk``: a whole index 0-7 whose signal is bound, else refused."""
        if value < 0 or value > IO_SLOTS - 1:  # io-index-range
            raise _BadMessage
        if not float(value).is_integer():  # io-index-fraction
            raise _BadMessage
        if int(value) not in bound:  # output-unbound, input-unbound
            raise _BadMessage
        if int(value) in self.io_offline:  # runtime-error: SetDO / DInput on a device that is not running
            raise _RuntimeError(f"the I/O device of index {int(value)} is not running")
        return int(value)

    def _cmd_set_output(self, p: tuple[float, ...]) -> str:
        value = p[0]
        if value not in (0.0, 1.0):  # 97-value
            raise _BadMessage
        index = self._io_index(p[1] if len(p) == 2 else 0.0, self.bound_outputs)  # 97-index
        with self._lock:
            self.outputs[index] = value == 1.0
            if self.inputs_follow_outputs and index not in self._forced_inputs:
                self.inputs[index] = value == 1.0
        return ""

    def _cmd_read_input(self, p: tuple[float, ...]) -> str:
        index = self._io_index(p[0] if p else 0.0, self.bound_inputs)  # 96-index
        with self._lock:
            return "1" if self.inputs.get(index, False) else "0"

    # -- motion ------------------------------------------------------------------------------------------------------
    def _state_now(self) -> tuple[np.ndarray, np.ndarray]:
        """(flange, joints) now; retires finished segments. Call with the lock held."""
        now = self._clock()
        while self._segments and self._segments[0].t1 <= now:
            self._rest = self._segments.pop(0).end
        if self._segments and self._segments[0].t0 <= now:
            return self._segments[0].state(now)
        return self._rest

    def _freeze(self) -> None:
        """Stop the robot where it is now. Call with the lock held."""
        self._rest = self._state_now()
        self._segments.clear()

    def _plan_start(self) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
        """When and where the next move starts: at the end of what is planned, or now."""
        with self._lock:
            now = self._clock()
            state = self._state_now()
            if self._segments:
                return self._segments[-1].t1, self._segments[-1].end
            return now, state

    def _frame(self, seven: Sequence[float], what: str) -> np.ndarray:
        q = np.asarray(seven[3:7], float)
        if abs(float(q @ q) - 1.0) > 0.1:
            raise _MotionError(f"unusable orientation in the {what} (|q|^2 = {float(q @ q):.3g})")
        return _pose(seven)

    def _check_reach(self, T_base_flange: np.ndarray, what: str) -> None:
        distance = float(np.linalg.norm(T_base_flange[:3, 3]))
        if distance > self.reach_mm:
            raise _MotionError(f"{what} outside reach (50050): flange {distance:.1f} mm from the base")

    @staticmethod
    def _check_speed(speed: Sequence[float]) -> None:
        if not (speed[0] > 0 and speed[1] > 0):
            raise _MotionError(f"speed {tuple(speed)} cannot move the robot")

    def _tool_and_wobj(self) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            tool, wobj = self.tool, self.wobj
        return self._frame(tool, "tool"), self._frame(wobj, "work object")

    def _move_linear(self, code: int, target: Sequence[float], speed: Sequence[float]) -> None:
        """MoveL: the TCP goes in a straight line, the orientation turns about one axis."""
        tool, wobj = self._tool_and_wobj()
        tcp_end = wobj @ self._frame(target, "target")
        flange_end = tcp_end @ _inv(tool)
        self._check_reach(flange_end, "target")
        self._check_speed(speed)
        t0, (flange_start, _) = self._plan_start()
        tcp_start = flange_start @ tool
        p0, p1 = tcp_start[:3, 3], tcp_end[:3, 3]
        r0 = Rotation.from_matrix(tcp_start[:3, :3])
        turn = (r0.inv() * Rotation.from_matrix(tcp_end[:3, :3])).as_rotvec()
        untool = _inv(tool)

        def at(s: float) -> tuple[np.ndarray, np.ndarray]:
            flange = _transform(p0 * (1 - s) + p1 * s, r0 * Rotation.from_rotvec(turn * s)) @ untool
            return flange, joints_from_flange(flange)

        distance = float(np.linalg.norm(p1 - p0))
        angle = math.degrees(float(np.linalg.norm(turn)))
        self._run(code, target, speed, t0, distance, angle, at, (flange_end, joints_from_flange(flange_end)))

    def _move_joints(self, joints: Sequence[float], speed: Sequence[float]) -> None:
        """MoveAbsJ: every joint goes linearly; the flange follows the toy mapping."""
        j1 = np.asarray(joints, float)
        flange_end = flange_from_joints(j1)
        tool, _ = self._tool_and_wobj()
        self._check_reach(flange_end, "joint target")
        self._check_speed(speed)
        t0, (flange_start, j0) = self._plan_start()
        j0 = np.asarray(j0, float)

        def at(s: float) -> tuple[np.ndarray, np.ndarray]:
            j = j0 * (1 - s) + j1 * s
            return flange_from_joints(j), j

        distance = float(np.linalg.norm((flange_end @ tool)[:3, 3] - (flange_start @ tool)[:3, 3]))
        angle = float(np.max(np.abs(j1 - j0)))  # the largest joint turn against v_ori
        self._run(2, tuple(joints), speed, t0, distance, angle, at, (flange_end, j1))

    def _move_circular(self, target: Sequence[float], speed: Sequence[float]) -> None:
        """MoveC via the stored circle point; the orientation turns from start to target."""
        tool, wobj = self._tool_and_wobj()
        with self._lock:
            circle = self._circle
        tcp_via = wobj @ self._frame(circle, "circle point")
        tcp_end = wobj @ self._frame(target, "target")
        untool = _inv(tool)
        self._check_reach(tcp_via @ untool, "circle point")
        flange_end = tcp_end @ untool
        self._check_reach(flange_end, "target")
        self._check_speed(speed)
        t0, (flange_start, _) = self._plan_start()
        tcp_start = flange_start @ tool
        arc = _Arc(tcp_start[:3, 3], tcp_via[:3, 3], tcp_end[:3, 3])
        r0 = Rotation.from_matrix(tcp_start[:3, :3])
        turn = (r0.inv() * Rotation.from_matrix(tcp_end[:3, :3])).as_rotvec()

        def at(s: float) -> tuple[np.ndarray, np.ndarray]:
            flange = _transform(arc.point(s), r0 * Rotation.from_rotvec(turn * s)) @ untool
            return flange, joints_from_flange(flange)

        angle = math.degrees(float(np.linalg.norm(turn)))
        self._run(36, target, speed, t0, arc.length, angle, at, (flange_end, joints_from_flange(flange_end)))

    def _run(
        self,
        code: int,
        target: Sequence[float],
        speed: Sequence[float],
        t0: float,
        distance: float,
        angle: float,
        at: Callable[[float], tuple[np.ndarray, np.ndarray]],
        end: tuple[np.ndarray, np.ndarray],
    ) -> None:
        """Plan one segment and block until its reply is due (at the end; early for a fly-by zone)."""
        duration = max(distance / speed[0], angle / speed[1]) * self.time_scale
        segment = _Segment(t0, t0 + duration, at, end)
        with self._lock:
            self._segments.append(segment)
            self.moves.append((code, tuple(target), tuple(speed)))
            fine = self.zone[0]
            self._notify()
        due = segment.t1 if fine else segment.t1 - FLYBY_LEAD_S * self.time_scale
        self._waiter.sleep_until(due)

    # -- the LOGGER task ---------------------------------------------------------------------------------------------
    def _logger_task(self) -> None:
        try:
            while True:
                assert self._log_listener is not None
                self._log_waiter.wait(self._log_listener, None)
                try:
                    client, peer = self._log_listener.accept()
                except OSError:
                    continue
                if self.server_mod:  # AcceptLoggerClient closes the listening socket: a second client is refused
                    _close(self._log_listener)
                    self._log_listener = None
                client.settimeout(2.0)
                _log.info("logger client %s connected", peer)
                try:
                    self._log_waiter.sleep(self.accept_delay_s)
                    while True:
                        for kind in (0, 1):
                            message = self._logger_message(kind)
                            if len(message) > MAX_STRING:  # upstream only: LOGGER.mod never builds one
                                raise _RuntimeError(f"logger message longer than {MAX_STRING} characters")
                            if message:  # LOGGER.mod skips a message that cannot fit even with fewer decimals
                                client.sendall(message.encode())
                            self._log_waiter.sleep(self.logger_wait_s)
                except (_RuntimeError, OSError) as exc:
                    _log.info("logger drops its client: %s", exc)
                finally:
                    _close(client)
                _close(self._log_listener)
                self._log_listener = _listen(self.host, self.logger_port or 0)
                with self._lock:
                    self.logger_listen_count += 1
                    self._notify()
        except _Stop:
            pass

    def _start_logger_clock(self) -> None:
        """``StartLoggerClock``: the date and time of the messages, and ``<t>`` counting from now."""
        self._logger_t0 = self._clock()
        self._logger_date = time.strftime("%Y-%m-%d")
        self._logger_time = time.strftime("%H:%M:%S")

    def _logger_message(self, kind: int) -> str:
        """One logger message: ``# 0 ...`` (pose) or ``# 1 ...`` (joints); ``""`` when LOGGER.mod sends none.

        Upstream always uses the full decimals (and the message may exceed 80 characters). LOGGER.mod
        drops decimals until it fits: for a pose x y z 1 -> 0, then the quaternion 3 -> 2, then ``<t>``
        2 -> 0; for joints 2 -> 1, then ``<t>`` 2 -> 0; and sends nothing when it still does not fit.
        It restarts its clock (with a new date and time) once ``<t>`` passes 4 000 000 s.
        """
        if self.server_mod and self._clock() - self._logger_t0 > LOGGER_CLOCK_LIMIT_S:
            self._start_logger_clock()
        t = self._clock() - self._logger_t0
        values = self.tcp_pose() if kind == 0 else self.joints()

        def build(step: Sequence[int]) -> str:
            """With the decimals of one step of LOGGER_POSE_DECIMALS or LOGGER_JOINT_DECIMALS."""
            decimals = [step[0]] * 3 + [step[1]] * 4 if kind == 0 else [step[0]] * 6
            head = f"# {kind} {self._logger_date} {self._logger_time} {num_to_str(t, step[-1])}"
            return " ".join([head, *(num_to_str(v, d) for v, d in zip(values, decimals, strict=True))])

        steps = LOGGER_POSE_DECIMALS if kind == 0 else LOGGER_JOINT_DECIMALS
        if not self.server_mod:
            return build(steps[0])
        for step in steps:
            message = build(step)
            if len(message) <= MAX_STRING:
                return message
        return ""


# -- command line ----------------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers.emulators.rapid_server``: serve until SIGINT or SIGTERM; 0 on a clean stop."""
    return serve(
        argv,
        prog="python -m drivers.emulators.rapid_server",
        description="Emulator of the ABB controller's RAPID socket server: the project's drivers/rapid/SERVER.mod "
        "and LOGGER.mod, or with --upstream the upstream open_abb server.",
        verbose_help="log every request and reply to stderr",
        add_arguments=_add_arguments,
        start=_start,
        describe=_describe,
    )


def _indices(text: str) -> list[int]:
    """``"0,1,2"`` -> [0, 1, 2]; ``""`` -> [] (no signal bound)."""
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of indices 0-7") from None


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=SERVER_PORT, help="motion port, 0 = a free port (default 5000)")
    logger_group = parser.add_mutually_exclusive_group()
    logger_group.add_argument("--logger-port", type=int, default=LOGGER_PORT, help="logger port, 0 = a free port")
    logger_group.add_argument("--no-logger", action="store_true", help="run no logger task")
    parser.add_argument(
        "--upstream",
        action="store_true",
        help="imitate the upstream open_abb server (no I/O codes 96/97) instead of drivers/rapid/SERVER.mod",
    )
    all_indices = ",".join(str(i) for i in range(IO_SLOTS))
    parser.add_argument(
        "--outputs",
        type=_indices,
        default=list(range(IO_SLOTS)),
        metavar="INDICES",
        help=f"digital output indices with a signal bound in doNames, e.g. 1,2 ('' = none; default {all_indices})",
    )
    parser.add_argument(
        "--inputs",
        type=_indices,
        default=list(range(IO_SLOTS)),
        metavar="INDICES",
        help=f"digital input indices with a signal bound in diNames (default {all_indices})",
    )
    parser.add_argument("--time-scale", type=float, default=1.0, help="multiply move durations (0 = instant)")
    parser.add_argument("--accept-delay", type=float, default=0.5, help="seconds between accept and first receive")


def _start(args: argparse.Namespace) -> RapidServer:
    return RapidServer(
        args.host,
        args.port,
        None if args.no_logger else args.logger_port,
        flavour="upstream" if args.upstream else "server_mod",
        bound_outputs=args.outputs,
        bound_inputs=args.inputs,
        accept_delay_s=args.accept_delay,
        time_scale=args.time_scale,
    ).start()


def _describe(server: RapidServer, args: argparse.Namespace) -> str:
    logger_text = "no logger" if server.logger_port is None else f"logger {args.host}:{server.logger_port}"
    return f"listening on {args.host}:{server.port} ({logger_text})"


if __name__ == "__main__":
    sys.exit(main())
