"""ABB arms over the open_abb RAPID socket protocol (``docs/protocols/open_abb.md``; section numbers below are its).

The client speaks the protocol exactly as the RAPID server on the controller does, so it works with
the upstream open_abb ``SERVER.mod`` as well as with the project's own server (``drivers/rapid/SERVER.mod``),
which adds two codes for digital I/O (97 set output, 96 read input) that the vacuum gripper needs, and
refuses with ``ok = 0`` what upstream accepts and then fails on (section 12). A refused I/O request says
which causes it can have (the upstream server, an index the server has no signal for, a device that is
not running); :attr:`ABBRobot.has_digital_io` tells whether input 0 could be read at connect.

What the protocol demands (section 13), and how this driver meets it:

- **Strict lock-step**: one request in flight (a lock), written with one ``sendall`` of at most
  80 bytes, every parameter followed by a space, ``#`` last. The server handles one receive as one
  request, so two requests in flight lose all but the first.
- **Replies have no terminator**: a reply is complete when it parses with the token count and the
  decimals its code has (``3``: 9 tokens, xyz with 2 decimals, quaternion with 3...); it is read
  until then or until the timeout. The echoed code and ``ok`` are checked on every reply.
- **Timeouts everywhere**, and a move's timeout from its length and speed. A timeout, an end of file,
  a garbled or unexpected reply leaves the robot's state unknown: the socket is closed, the error is
  raised (``DriverTimeout``, ``ConnectionLost``, ``ProtocolError``) and nothing is resent; the next
  command needs :meth:`connect` again. A refusal (``ok = 0``) keeps the session: ``MotionRefused`` for
  a motion, ``ProtocolError`` otherwise.
- **Only values both servers take**: speeds above 0 after rounding to what is sent, zones of 0 or
  more, unit quaternions, at most 10 parameters, at most 512 buffer points; anything else is refused
  here before it is sent (upstream would take it and stop at the next move, section 8).
- **Fine zones**: every move of the :class:`~drivers.protocols.Robot` protocol returns when the robot
  is at its target (captures, picks and placements need it), so the zone is a fine point; only
  :meth:`ABBRobot.move_path` flies by, through the server's buffer.
- **Everything set after every connect**: tool, work object (the robot base), speed and zone, then
  pose and joints read back; a program restart on the controller resets them.
- **Units at the boundary only**: the wire speaks mm and quaternions with w first; the rest of the
  project speaks 4x4 transforms in mm.
- After every move the pose is read back and checked against the target (upstream's ``ok`` only means
  "parsed", and a move refused by the project's server's error handler may have gone part of the way;
  section 8).

The protocol has no joint-space move to a Cartesian target, so :meth:`move_joint` is a linear move
(safe: its path is the one a person expects). The protocol has no stop either: a move cannot be
interrupted from here (use the controller's stop input or the pendant); :meth:`stop` says so when a
move may still be running.

The logger task's pose stream (port 5001, :class:`ABBLogger`) is used when it is available: it is
read in its own thread, reconnects on its own, and gives the pose while the motion port is busy.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConnectionLost, DriverError, DriverTimeout, MotionRefused, ProtocolError
from vision.poses import pose_difference

log = logging.getLogger(__name__)

DEFAULT_PORT = 5000
MAX_REQUEST_BYTES = 80  # the server's receive string
MAX_REPLY_CHARS = 80  # no reply is longer (a RAPID string)
MAX_PARAMS = 10
BUFFER_CAPACITY = 512
IO_INDICES = range(8)  # the digital I/O indices of drivers/rapid/SERVER.mod (doNames{8}, diNames{8})
_LOGGER_FIELDS = {"0": 11, "1": 10}  # tokens after '#': kind, date, time, t, then 7 pose or 6 joint values

# Data tokens of each reply, as regular expressions (decimals as the server prints them).
_MM = r"-?\d+\.\d{2}"
_Q = r"-?\d+\.\d{3}"
_DEG = r"-?\d+\.\d{2}"
_REPLY_DATA: dict[int, list[str]] = {
    3: [_MM] * 3 + [_Q] * 4,
    4: [_DEG] * 6,
    32: [r"\d+\.\d{2}"],
    96: [r"[01]"],
    98: [r"[^ ]+(?: [^ ]+)*"],
}
_MOTION_CODES = {1, 2, 33, 36}
_CODE_NAMES = {
    0: "ping",
    1: "move linear",
    2: "move joints",
    3: "get pose",
    4: "get joints",
    6: "set tool",
    7: "set work object",
    8: "set speed",
    9: "set zone",
    30: "buffer add",
    31: "buffer clear",
    32: "buffer length",
    33: "buffer execute",
    96: "read digital input",
    97: "set digital output",
    98: "robot info",
}


def pose_to_wire(T: np.ndarray) -> list[float]:
    """A 4x4 pose (mm) as the protocol's ``x y z q1 q2 q3 q4`` (quaternion w first, w >= 0)."""
    x, y, z, w = Rotation.from_matrix(np.asarray(T, float)[:3, :3]).as_quat()
    q = np.array([w, x, y, z])
    if q[0] < 0:
        q = -q
    return [*(float(v) for v in np.asarray(T, float)[:3, 3]), *(float(v) for v in q)]


def pose_from_wire(values: list[float]) -> np.ndarray:
    """The protocol's ``x y z q1 q2 q3 q4`` as a 4x4 pose; the quaternion (3 decimals) renormalised."""
    w, x, y, z = values[3:7]
    q = np.array([x, y, z, w], float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or abs(n - 1.0) > 0.05:
        raise ValueError(f"quaternion {values[3:7]} is not a rotation (norm {n:.3f})")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / n).as_matrix()
    T[:3, 3] = values[:3]
    return T


def _field(v: float, decimals: int) -> str:
    """A number as the server's StrToVal reads it: fixed point, never an exponent, at most 9 characters."""
    if not math.isfinite(v):
        raise ValueError(f"{v} is not a finite number")
    s = f"{v:.{decimals}f}"
    if s.startswith("-") and float(s) == 0.0:
        s = s[1:]
    if len(s) > 9:
        raise ValueError(f"{v} does not fit the protocol's 9-character field")
    return s


def format_request(code: int, params: list[str]) -> bytes:
    """One request: ``<code> p1 p2 ... #``; every parameter followed by a space, at most 80 bytes."""
    if len(params) > MAX_PARAMS:
        raise ValueError(f"at most {MAX_PARAMS} parameters, got {len(params)}")
    text = f"{code:02d} " + "".join(f"{p} " for p in params) + "#"
    data = text.encode("ascii")
    if len(data) > MAX_REQUEST_BYTES:
        raise ValueError(f"request {text!r} is {len(data)} bytes, the server reads at most {MAX_REQUEST_BYTES}")
    return data


@dataclass
class Reply:
    code: int
    ok: bool
    data: list[str]
    raw: str


def parse_reply(raw: str, code: int) -> Reply | None:
    """Parse a complete reply to ``code``; ``None`` while it may still be incomplete.

    Raises ``ValueError`` for what can never become a valid reply (another code, bad characters, too
    many tokens). A refusal (``<code> 0 ``) is complete with no data.
    """
    if raw and not all(32 <= ord(c) < 127 for c in raw):
        raise ValueError("non-printable characters")
    if raw.startswith(" "):
        raise ValueError("starts with a space")
    tokens = raw.split(" ")
    # the echoed code
    if len(tokens) == 1:
        if raw and not raw.isdigit():
            raise ValueError(f"echoed code {raw!r} is not a number")
        if raw and len(raw) >= len(str(code)) and raw != str(code):
            raise ValueError(f"echoed code {raw} is not the code sent ({code})")
        return None
    if tokens[0] != str(code):
        raise ValueError(f"echoed code {tokens[0]!r} is not the code sent ({code})")
    ok_tok = tokens[1]
    if len(tokens) == 2:
        if ok_tok not in ("", "0", "1"):
            raise ValueError(f"ok field {ok_tok!r} is neither 0 nor 1")
        return None
    if ok_tok not in ("0", "1"):
        raise ValueError(f"ok field {ok_tok!r} is neither 0 nor 1")
    rest = " ".join(tokens[2:])
    if ok_tok == "0":
        if rest:
            raise ValueError("data after a refusal")
        return Reply(code, False, [], raw)
    patterns = _REPLY_DATA.get(code)
    if patterns is None:  # commands without data: "<code> 1 "
        if rest:
            raise ValueError("data in a reply that has none")
        return Reply(code, True, [], raw)
    if code == 98:
        # the project's server cuts the info to fit 80 characters, so a reply of 80 is whole however it ends
        if (rest.count("*") >= 2 and not rest.endswith("*")) or len(raw) >= MAX_REPLY_CHARS:
            return Reply(code, True, rest.split("*"), raw)
        return None
    data = tokens[2:]
    if len(data) > len(patterns):
        raise ValueError(f"{len(data)} data fields, {len(patterns)} expected")
    for tok, pat in zip(data[:-1], patterns, strict=False):
        if not re.fullmatch(pat, tok):
            raise ValueError(f"field {tok!r} is not a number as the server prints it")
    if len(data) < len(patterns) or not re.fullmatch(patterns[len(data) - 1], data[-1]):
        last = data[-1]
        if not re.fullmatch(r"-?[\d.]*", last):
            raise ValueError(f"field {last!r} is not a number")
        return None
    return Reply(code, True, data, raw)


class ABBRobot:
    """An ABB arm behind the RAPID socket server, implementing :class:`~drivers.protocols.Robot`.

    Parameters
    ----------
    host, port
        The controller's address and the server's motion port (5000).
    logger_port
        The logger task's port for the pose stream (usually ``port + 1``), or ``None`` not to use it.
        A logger that cannot be reached is not an error: the stream is used when it is there.
    rotation_speed_deg_s
        The orientation speed sent with every speed (``v_ori``).
    reply_timeout_s
        For requests that do not move the robot. The first reply of a session comes at least 0.5 s
        after connecting (the server waits), hence ``first_reply_timeout_s``.
    move_timeout_factor, move_timeout_margin_s
        A move's timeout is its nominal duration times the factor plus the margin. At a pendant speed
        override below 100 % the robot is slower: raise the factor.
    clock, sleep
        What the reply deadlines are measured on (monotonic seconds) and what waits between connection
        attempts; for tests. A deadline bounds the socket waits: each receive waits at most the time left.
    """

    def __init__(
        self,
        host: str,
        port: int = DEFAULT_PORT,
        *,
        logger_port: int | None = None,
        name: str | None = None,
        connect_timeout_s: float = 3.0,
        connect_attempts: int = 3,
        reply_timeout_s: float = 2.0,
        first_reply_timeout_s: float = 3.0,
        rotation_speed_deg_s: float = 45.0,
        move_timeout_factor: float = 3.0,
        move_timeout_margin_s: float = 10.0,
        arrival_tolerance_mm: float = 0.5,
        arrival_tolerance_deg: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.host, self.port = host, int(port)
        self.name = name or f"abb://{host}:{port}"
        self.logger_port = logger_port
        self.connect_timeout_s = connect_timeout_s
        self.connect_attempts = max(1, connect_attempts)
        self.reply_timeout_s = reply_timeout_s
        self.first_reply_timeout_s = first_reply_timeout_s
        self.rotation_speed_deg_s = rotation_speed_deg_s
        self.move_timeout_factor = move_timeout_factor
        self.move_timeout_margin_s = move_timeout_margin_s
        self.arrival_tolerance_mm = arrival_tolerance_mm
        self.arrival_tolerance_deg = arrival_tolerance_deg
        self._clock, self._sleep = clock, sleep
        self.has_digital_io = False
        self.info: list[str] = []
        self.tool_name: str | None = None
        self._T_flange_tcp = np.eye(4)
        self._speed: tuple[float, float] | None = None
        self._zone: tuple[int, float, float, float] | None = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._motion_unknown: str | None = None  # set when a move's outcome is unknown
        self._logger: ABBLogger | None = None
        self.log: list[str] = []  # what the controller was told, as requests

    # -- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the session, set tool, work object, speed and zone, and read pose and joints back."""
        if self._closed:
            raise ConnectionLost("connect() after close(): make a new driver", self.name)
        self._drop()
        last: Exception | None = None
        for attempt in range(self.connect_attempts):
            try:
                sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
            except OSError as exc:
                last = exc
                self._sleep(0.2 * (attempt + 1))  # the server re-listens after a session; back off
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
            try:
                self._ping_first()
                break
            except ConnectionLost as exc:  # reset right after connecting: the old listener's backlog
                last = exc
                self._drop()
                self._sleep(0.2 * (attempt + 1))
        else:
            raise ConnectionLost(
                f"cannot reach the RAPID server at {self.host}:{self.port} ({last}); is the SERVER task running "
                "and ipController set to the controller's address? (The project's SERVER.mod also refuses a "
                "connection while another client is connected.)",
                self.name,
            ) from last
        self._motion_unknown = None
        self.has_digital_io = self._probe_io()
        self._speed = self._zone = None
        self._send_tool(self._T_flange_tcp)
        self._request(7, [*(_field(v, 2) for v in (0, 0, 0)), "1.000000", "0.000000", "0.000000", "0.000000"])
        self.set_speed(100.0)
        self.set_zone_fine()
        self.tcp_pose()
        self.joints_deg()
        if self.logger_port is not None and self._logger is None:
            self._logger = ABBLogger(self.host, self.logger_port, name=f"{self.name} logger")
            self._logger.start()
        self.log.append("connect")

    def close(self) -> None:
        """End the session (code 99, which has no reply) and stop the logger reader."""
        if self._sock is not None:
            try:
                self._sock.sendall(format_request(99, []))
            except OSError:
                pass
        self._drop()
        if self._logger is not None:
            self._logger.stop()
            self._logger = None
        self._closed = True
        self.log.append("close")

    def _drop(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()

    def _ping_first(self) -> None:
        """The session's first request: a ping whose reply may follow a stale one (upstream's RETRY, section 8).

        A reply to an earlier session's request, sent by the upstream server's error handler to the new
        client, is discarded with a warning (the previous session's last command may have been carried
        out). The project's server retries nothing, so there it never happens.
        """
        assert self._sock is not None
        request = format_request(0, [])
        self._sock.sendall(request)
        deadline = self._clock() + self.first_reply_timeout_s
        buf = ""
        while not buf.endswith("0 1 ") or (len(buf) > 4 and buf[-5] != " "):
            remaining = deadline - self._clock()
            if remaining <= 0:
                self._drop()
                raise DriverTimeout(
                    f"no reply to a ping within {self.first_reply_timeout_s} s: the SERVER task may be stopped "
                    "(check the pendant) or, if it is the upstream server, serving another client",
                    self.name,
                )
            chunk = self._recv(remaining, request.decode())
            buf += chunk.decode("ascii", "replace")
            if len(buf) > 4 * MAX_REQUEST_BYTES:
                self._drop()
                raise ProtocolError("unexpected data from the server", self.name, request.decode(), buf[:160])
        stale = buf[: -len("0 1 ")].strip()
        if stale:
            log.warning(
                "%s: discarded a stale reply %r: the previous session's last command was retried", self.name, stale
            )
            self.log.append(f"stale reply {stale!r}")

    def _probe_io(self) -> bool:
        """Whether input 0 can be read (``96 0 #``): the upstream server refuses code 96.

        Informational only: the project's server also refuses an index it has no signal for, and index 0
        need not have one, so the cell checks the very inputs a recipe needs
        (:func:`cell.devices.start_devices`).
        """
        reply = self._request(96, ["0"], check_ok=False)
        return reply.ok

    # -- the wire ---------------------------------------------------------------------------------
    def _recv(self, timeout_s: float, request: str) -> bytes:
        assert self._sock is not None
        self._sock.settimeout(max(timeout_s, 1e-3))
        try:
            chunk = self._sock.recv(4096)
        except TimeoutError:
            return b""
        except OSError as exc:
            self._drop()
            raise ConnectionLost(f"connection dropped waiting for the reply to {request!r} ({exc})", self.name) from exc
        if not chunk:
            self._drop()
            raise ConnectionLost(f"the server closed the connection before replying to {request!r}", self.name)
        return chunk

    def _request(self, code: int, params: list[str], timeout_s: float | None = None, check_ok: bool = True) -> Reply:
        """Send one request and read its whole reply, in lock-step."""
        with self._lock:
            if self._sock is None:
                raise ConnectionLost(
                    self._motion_unknown or "not connected to the RAPID server (connect first)", self.name
                )
            try:
                data = format_request(code, params)
            except ValueError as exc:
                raise MotionRefused(f"cannot send {_CODE_NAMES.get(code, code)}: {exc}", self.name) from None
            request = data.decode()
            timeout_s = self.reply_timeout_s if timeout_s is None else timeout_s
            try:
                self._sock.sendall(data)
            except OSError as exc:
                self._drop()
                raise ConnectionLost(f"connection dropped sending {request!r} ({exc})", self.name) from exc
            self.log.append(request)
            deadline = self._clock() + timeout_s
            raw = b""
            while True:
                remaining = deadline - self._clock()
                if remaining <= 0:
                    self._drop()
                    if code in _MOTION_CODES:
                        self._motion_unknown = (
                            f"a move ({request!r}) timed out after {timeout_s:.1f} s: the robot may still be moving"
                        )
                    if raw:
                        raise ProtocolError(
                            f"incomplete reply after {timeout_s:.1f} s",
                            self.name,
                            request,
                            raw.decode("ascii", "replace"),
                        )
                    raise DriverTimeout(
                        f"no reply to {request!r} within {timeout_s:.1f} s (the server may have stopped)", self.name
                    )
                try:
                    chunk = self._recv(remaining, request)
                except ConnectionLost:
                    if code in _MOTION_CODES:
                        self._motion_unknown = f"the connection dropped during a move ({request!r})"
                    raise
                raw += chunk
                text = raw.decode("ascii", "replace")
                try:
                    reply = parse_reply(text, code)
                except ValueError as exc:
                    self._drop()
                    if code in _MOTION_CODES:
                        self._motion_unknown = f"a garbled reply to a move ({request!r}): the robot's state is unknown"
                    raise ProtocolError(f"garbled reply: {exc}", self.name, request, text) from None
                if reply is not None:
                    break
        if check_ok and not reply.ok:
            what = _CODE_NAMES.get(code, f"code {code}")
            if code in _MOTION_CODES:
                raise MotionRefused(f"the controller refused the {what} ({request!r})", self.name)
            raise ProtocolError(f"the controller refused the {what}", self.name, request, reply.raw)
        return reply

    # -- settings ---------------------------------------------------------------------------------
    def set_speed(self, speed_mm_s: float, rotation_deg_s: float | None = None) -> None:
        """The TCP speed (mm/s) and orientation speed (deg/s) of the following moves.

        Both are sent rounded (0.1 mm/s, 0.01 deg/s) and must stay above 0 after that: the project's
        server refuses a speed of 0 (``8 0``), the upstream one takes it and stops at the next move.
        """
        if not (speed_mm_s > 0 and math.isfinite(speed_mm_s)):
            raise MotionRefused(f"speed {speed_mm_s} mm/s must be positive", self.name)
        v_ori = float(self.rotation_speed_deg_s if rotation_deg_s is None else rotation_deg_s)
        want = (round(float(speed_mm_s), 1), round(v_ori, 2))
        if not want[0] > 0:
            raise MotionRefused(f"speed {speed_mm_s} mm/s is 0 at the 0.1 mm/s the server is sent", self.name)
        if not (want[1] > 0 and math.isfinite(want[1])):
            raise MotionRefused(f"orientation speed {v_ori} deg/s must be at least 0.01 deg/s", self.name)
        if want == self._speed:
            return
        self._request(8, [_field(want[0], 1), _field(want[1], 2), _field(want[0], 1), _field(want[1], 2)])
        self._speed = want

    def set_zone_fine(self) -> None:
        """A fine point: each move replies when the robot is at its target."""
        self._set_zone((1, 0.0, 0.0, 0.0))

    def set_zone(self, pzone_mm: float, zone_ori_deg: float = 0.1) -> None:
        """A fly-by zone (mm): the reply comes before the robot is there (section 9); 0 or less is a fine point.

        A negative ``zone_ori_deg`` is refused here (the project's server refuses it, upstream fails at
        the next move).
        """
        if not (zone_ori_deg >= 0 and math.isfinite(zone_ori_deg)) or not math.isfinite(pzone_mm):
            raise MotionRefused(f"zone {pzone_mm} mm / {zone_ori_deg} deg: both must be finite, 0 or more", self.name)
        if pzone_mm <= 0:
            self.set_zone_fine()
        else:
            self._set_zone((0, float(pzone_mm), float(pzone_mm), float(zone_ori_deg)))

    def _set_zone(self, zone: tuple[int, float, float, float]) -> None:
        if zone == self._zone:
            return
        self._request(9, [str(zone[0]), *(_field(v, 4) for v in zone[1:])])
        self._zone = zone

    def _send_tool(self, T_flange_tcp: np.ndarray) -> None:
        self._request(6, self._pose_params(T_flange_tcp))

    def set_tool(self, name: str, T_flange_tcp: np.ndarray) -> None:
        """Declare the tool on the flange: its TCP becomes the frame every pose is given in."""
        T = np.asarray(T_flange_tcp, float)
        self._send_tool(T)
        self.tool_name, self._T_flange_tcp = name, T.copy()
        self.log.append(f"tool {name}")

    @staticmethod
    def _pose_params(T: np.ndarray) -> list[str]:
        v = pose_to_wire(T)
        return [_field(x, 2) for x in v[:3]] + [_field(q, 6) for q in v[3:]]

    # -- state ------------------------------------------------------------------------------------
    def tcp_pose(self) -> np.ndarray:
        """The TCP pose the controller reports (0.01 mm; the quaternion to 3 decimals, about 0.1 degrees)."""
        reply = self._request(3, [])
        try:
            return pose_from_wire([float(v) for v in reply.data])
        except ValueError as exc:
            raise ProtocolError(f"unusable pose: {exc}", self.name, "03 #", reply.raw) from None

    def joints_deg(self) -> np.ndarray:
        """The six joint angles, degrees."""
        return np.array([float(v) for v in self._request(4, []).data])

    def robot_info(self) -> list[str]:
        """The controller's ``98`` reply fields (serial number, RobotWare version, robot type)."""
        self.info = self._request(98, []).data
        return self.info

    def ping(self) -> float:
        """Round trip of a no-op request, seconds."""
        t0 = time.perf_counter()
        self._request(0, [])
        return time.perf_counter() - t0

    def streamed_pose(self) -> tuple[np.ndarray, float, float] | None:
        """The logger's latest pose: ``(T_base_tcp, controller time s, local monotonic time s)``, if any."""
        return None if self._logger is None else self._logger.latest_pose()

    # -- motion -----------------------------------------------------------------------------------
    def _move_timeout(self, here: np.ndarray, there: np.ndarray, speed_mm_s: float) -> float:
        dist, angle = pose_difference(here, there)
        nominal = max(dist / speed_mm_s, angle / self.rotation_speed_deg_s)
        return nominal * self.move_timeout_factor + self.move_timeout_margin_s

    def move_linear(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """MoveL to the TCP pose in a fine zone; returns when the robot is there (checked)."""
        T = np.asarray(T_base_tcp, float)
        here = self.tcp_pose()
        self.set_speed(speed_mm_s)
        self.set_zone_fine()
        try:
            params = self._pose_params(T)
        except ValueError as exc:
            raise MotionRefused(f"target cannot be sent: {exc}", self.name, T) from None
        try:
            self._request(1, params, timeout_s=self._move_timeout(here, T, speed_mm_s))
        except MotionRefused as exc:
            raise MotionRefused(str(exc), self.name, T) from None
        self._check_arrival(T)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mm_s: float, tool: str | None = None) -> None:
        """The protocol has no joint-space move to a TCP pose; this is :meth:`move_linear`."""
        self.move_linear(T_base_tcp, speed_mm_s, tool)

    def move_joints_deg(self, joints_deg: np.ndarray, speed_deg_s: float = 10.0) -> None:
        """MoveAbsJ to six joint angles (degrees); the timeout assumes the joints turn at ``speed_deg_s``."""
        q = np.asarray(joints_deg, float)
        if q.shape != (6,):
            raise MotionRefused(f"six joint angles expected, got {q.shape}", self.name)
        delta = float(np.max(np.abs(q - self.joints_deg())))
        self.set_zone_fine()
        timeout = delta / speed_deg_s * self.move_timeout_factor + self.move_timeout_margin_s
        self._request(2, [_field(v, 2) for v in q], timeout_s=timeout)

    def move_path(self, poses: list[np.ndarray], speed_mm_s: float, zone_mm: float = 1.0) -> None:
        """MoveL through the poses without stopping (the server's buffer, fly-by zones), to the last one.

        At most 512 poses (the buffer's size: the project's server refuses a 513th, upstream drops it
        and still says ok). The buffer is cleared, filled, its length checked, executed, and the zone
        set back to a fine point.
        """
        if not poses:
            return
        if len(poses) > BUFFER_CAPACITY:
            raise MotionRefused(f"{len(poses)} poses, the server's buffer holds {BUFFER_CAPACITY}", self.name)
        here = self.tcp_pose()
        self.set_speed(speed_mm_s)
        self._request(31, [])
        total = 0.0
        prev = here
        for T in poses:
            T = np.asarray(T, float)
            self._request(30, self._pose_params(T))
            total += self._move_timeout(prev, T, speed_mm_s) - self.move_timeout_margin_s
            prev = T
        n = int(float(self._request(32, []).data[0]))
        if n != len(poses):
            self._request(31, [])
            raise ProtocolError(f"the buffer holds {n} poses, {len(poses)} were added", self.name, "32 #", str(n))
        self.set_zone(zone_mm)
        try:
            self._request(33, [], timeout_s=total + self.move_timeout_margin_s)
        finally:
            if self._sock is not None:
                self.set_zone_fine()
        self._check_arrival(np.asarray(poses[-1], float))

    def _check_arrival(self, T: np.ndarray) -> None:
        got = self.tcp_pose()
        dist, angle = pose_difference(got, T)
        if dist > self.arrival_tolerance_mm or angle > self.arrival_tolerance_deg:
            raise MotionRefused(
                f"the robot stopped {dist:.2f} mm / {angle:.2f} deg from its target "
                f"(at {np.round(got[:3, 3], 2).tolist()}, target {np.round(T[:3, 3], 2).tolist()})",
                self.name,
                T,
            )

    def stop(self) -> None:
        """The protocol cannot stop a move; moves here block, so none is running unless one timed out."""
        if self._motion_unknown is not None:
            raise DriverError(
                f"{self._motion_unknown}; this protocol cannot stop it: use the pendant or the stop input", self.name
            )
        self.log.append("stop")

    # -- I/O --------------------------------------------------------------------------------------
    def _io(self, code: int, params: list[str], what: str, channel: int) -> Reply:
        reply = self._request(code, params, check_ok=False)
        if not reply.ok:
            names = "doNames" if code == 97 else "diNames"
            if channel not in IO_INDICES:
                cause = (
                    f"index {channel} is outside {IO_INDICES[0]}-{IO_INDICES[-1]}, the indices of "
                    f"drivers/rapid/SERVER.mod's {names} (and the upstream open_abb server has no digital I/O)"
                )
            else:
                cause = (
                    "either it is the upstream open_abb server, which has no digital I/O codes (load the project's "
                    f"drivers/rapid/SERVER.mod), or index {channel} has no signal bound in its {names} (the "
                    "FlexPendant says so at program start), or that signal's I/O device is not running"
                )
            raise ProtocolError(
                f"the RAPID server refused to {what} {channel}: {cause}",
                self.name,
                format_request(code, params).decode(),
                reply.raw,
            )
        return reply

    def set_digital_output(self, channel: int, on: bool) -> None:
        self._io(97, ["1" if on else "0", str(int(channel))], "set digital output", channel)

    def digital_input(self, channel: int) -> bool:
        return self._io(96, [str(int(channel))], "read digital input", channel).data[0] == "1"

    def time_s(self) -> float:
        return time.monotonic()


class ABBLogger:
    """Reads the logger task's stream (section 10) in a thread; reconnects on its own after a drop.

    Messages start with ``#`` and have no terminator: ``# 0 date time t x y z q1 q2 q3 q4`` (pose) and
    ``# 1 date time t j1 .. j6`` (joints); one is accepted when it has its full field count and its
    last value the usual decimals, or else when the next ``#`` arrives (the project's logger sends
    fewer decimals when a message would not fit 80 characters).
    """

    def __init__(self, host: str, port: int, name: str = "abb logger", reconnect_s: float = 0.5) -> None:
        self.host, self.port, self.name = host, int(port), name
        self.reconnect_s = reconnect_s
        self._pose: tuple[np.ndarray, float, float] | None = None
        self._joints: tuple[np.ndarray, float, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.messages = 0
        self.connections = 0
        self.garbled = 0
        self._buf = ""

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def latest_pose(self) -> tuple[np.ndarray, float, float] | None:
        return self._pose

    def latest_joints(self) -> tuple[np.ndarray, float, float] | None:
        return self._joints

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                with socket.create_connection((self.host, self.port), timeout=1.0) as sock:
                    self.connections += 1
                    sock.settimeout(0.5)
                    self._read(sock)
            except OSError:
                pass
            self._stop.wait(self.reconnect_s)

    def _read(self, sock: socket.socket) -> None:
        self._buf = ""
        while not self._stop.is_set():
            try:
                chunk = sock.recv(4096)
            except TimeoutError:
                continue
            if not chunk:
                return
            self.feed(chunk.decode("ascii", "replace"))

    def feed(self, text: str) -> None:
        """Take received text: every message followed by a ``#``, and the last one once it is whole."""
        self._buf += text
        parts = self._buf.split("#")
        for msg in parts[1:-1]:
            self._accept(msg)
        tail = parts[-1]
        if len(parts) > 1 and self._whole(tail):
            self._accept(tail)
            self._buf = ""
        else:
            self._buf = "#" + tail if len(parts) > 1 else ""  # bytes before the first '#' are not a message

    @staticmethod
    def _whole(msg: str) -> bool:
        tokens = msg.split()
        if not tokens or tokens[0] not in _LOGGER_FIELDS:
            return False
        last = r"-?\d+\.\d{3}" if tokens[0] == "0" else r"-?\d+\.\d{2}"
        return len(tokens) == _LOGGER_FIELDS[tokens[0]] and re.fullmatch(last, tokens[-1]) is not None

    def _accept(self, msg: str) -> None:
        tokens = msg.split()
        if not tokens or tokens[0] not in _LOGGER_FIELDS or len(tokens) != _LOGGER_FIELDS[tokens[0]]:
            self.garbled += 1
            return
        try:
            t = float(tokens[3])
            values = [float(v) for v in tokens[4:]]
            now = time.monotonic()
            if tokens[0] == "0":
                self._pose = (pose_from_wire(values), t, now)
            else:
                self._joints = (np.array(values), t, now)
        except ValueError:
            self.garbled += 1
            return
        self.messages += 1
