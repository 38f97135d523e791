"""The extruder board (Marlin-style firmware) over a serial port: :class:`MarlinExtruder`.

Written from the protocol note ``../shared/notes/marlin.md`` (section numbers below are the note's) and
tested against :class:`drivers.emulators.marlin_firmware.MarlinEmulator` on a pseudo-terminal with the real
``serial.Serial``. ``port`` is a device path (``/dev/ttyACM0``, ``/dev/serial/by-id/...``) or any pyserial
URL (``socket://host:port``, ``spy:///dev/ttyACM0?file=/tmp/trace.txt`` to capture real traffic, ...).

How the driver speaks the host side of the protocol:

- **Framing (2, 3).** Comments are stripped first, then every line is sent as ``N<n> <cmd>*<xor>``; the
  session starts with ``N0 M110 N0*125``. The last 256 numbered lines are kept for resends.
- **Ping-pong (5).** One command in flight: the next line goes out once the previous ``ok`` came. The
  only exceptions are the probe below and :meth:`~MarlinExtruder.safe_off`, which does not wait.
- **Timeouts (5).** ``reply_timeout_s`` is measured from the *last line received*, not from the send:
  ``echo:busy:`` keep-alives, ``wait``, temperature reports and echo lines all restart it, so a command
  that blocks with keep-alives (M109, M400, a full planner) never times out on it. It must therefore
  exceed the keep-alive interval (2 s stock). On a first timeout the driver sends a numbered ``M105``
  as a probe: a line the board never got then shows as ``Error:Line Number...`` + ``Resend``; a second
  timeout is a :class:`~drivers.errors.DriverTimeout`. Blocking commands also get an overall deadline
  (``timeout_s`` of :meth:`~MarlinExtruder.set_temperature` and :meth:`~MarlinExtruder.wait_idle`).
  After a timeout the session stays usable: the late replies are matched by the next call.
- **Resends (7).** ``Resend: r`` / ``Resend:N:r`` / ``rs r``: lines r.. are retransmitted with their
  original numbers, one at a time; the ``ok`` right after a Resend acknowledges the rejected
  transmission, not a command (if it does not come within ``resend_ok_grace_s``, as on some 2.0.x
  builds, the driver carries on). A line resent ``max_resends`` times in a row, or a Resend of a line no
  longer in the history, ends the session (``ConnectionLost`` / ``ProtocolError``; connect again).
  ``Error:`` lines about checksums and line numbers are logged: their Resend follows.
- **Halts (10).** ``kill() called``, ``Printer halted``, ``... system stopped!``, MINTEMP, MAXTEMP,
  Thermal Runaway, Heating failed, ``Printer stopped due to errors``: :class:`~drivers.errors.DeviceHalted`
  with the firmware's reason (also :attr:`MarlinExtruder.halt_reason`), and again on every later call
  until :meth:`~MarlinExtruder.connect` (after the operator fixed the cause and reset the board; an
  auto-reset board is reset by the reopen itself). Other ``Error:`` lines are logged as warnings and
  named in the reason of a halt that follows (an open thermocouple before its MAXTEMP).
- **Resets (6).** ``start`` after the handshake means the board rebooted and lost its targets, E mode and
  line counter: :class:`~drivers.errors.DeviceReset`, and again on every later call until ``connect()``.
- **Connect (6).** Open the port, wait up to ``boot_timeout_s`` for ``start`` (an AVR board resets when
  the port opens; a native-USB board prints nothing, and the wait simply ends), then ``M110 N0``,
  ``M115`` (firmware name and ``Cap:`` lines, informational), ``M83`` (relative E) and ``M105``.
- **Temperatures (4, 8).** ``M104 S<t>`` sets; waiting for a higher target is ``M109 S<t>`` with
  ``progress(current, target)`` from every report line it prints; waiting for a *lower* target is
  ``M104`` and ``M105`` polling every ``poll_interval_s``, because ``M109 S`` does not wait for cooling and
  ``M109 R`` gives up silently when the nozzle cools less than 1.5 °C in 60 s. On a heating timeout
  the firmware's wait is broken with ``M108`` (at once with ``EMERGENCY_PARSER``, else when it ends)
  and the target stays set: the caller's fault path turns the heater off.
- **Feeding (8).** ``G1 E<mm> F<mm/min>`` in relative mode, split into equal pieces of at most
  ``max_feed_chunk_mm`` (below ``EXTRUDE_MAXLENGTH``, 200 mm stock); the pieces add up exactly to the
  length asked for (5 decimals). ``echo: cold extrusion prevented`` and ``echo: too long extrusion
  prevented`` come with an ``ok`` but are job faults here: :class:`~drivers.errors.DriverError`.
- **safe_off (9).** ``M108`` (if a command is still in flight: break a heat wait), ``M410`` (quick-stop:
  abandon the queued feed) and ``M104 S0``, all sent at once without waiting for the previous ``ok``;
  the emergency parser, when the firmware has one, acts on M108/M410 as their bytes arrive. It never
  raises: a halted board already has its heater off, a reset board has no target, and a lost link is
  logged (the heater then keeps its target: closing a port changes nothing on the board, section 1).

:meth:`~MarlinExtruder.close` only closes the port, it does **not** call ``safe_off()``: the cell calls
``safe_off()`` explicitly on the Fault path, on Ctrl-C and at the end of every run. Everything sent
and received is in :attr:`MarlinExtruder.log` (``> `` sent, ``< `` received, ``# `` driver notes).
The driver is not meant to be shared between threads; a lock keeps one exchange at a time.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import serial

from drivers.errors import ConnectionLost, DeviceHalted, DeviceReset, DriverError, DriverTimeout, ProtocolError

log = logging.getLogger(__name__)

__all__ = ["MarlinExtruder", "checksum", "frame", "parse_temperatures", "split_feed", "strip_comment"]

MAX_LINE_CHARS = 95  # MAX_CMD_SIZE 96 with its terminator; the firmware drops what lies beyond
READ_SLICE_S = 0.02  # a read blocks at most this long, so deadlines are kept
RAW_LINE_CAP = 4096  # bytes without an end of line before they are taken as one (noise) line
REOPEN_PAUSE_S = 0.1  # between closing and reopening the port in connect()
E_DECIMALS = 5
COLD_EXTRUSION = "cold extrusion prevented"
LONG_EXTRUSION = "too long extrusion prevented"

_OK = re.compile(r"ok\b")
_RESEND = re.compile(r"(?:resend|rs)\b", re.IGNORECASE)
_BUSY = re.compile(r"(?:echo:\s*)?busy:", re.IGNORECASE)
_UNKNOWN = re.compile(r"echo:\s*unknown command", re.IGNORECASE)
_NUMBER = r"-?\d+(?:\.\d*)?"
_TEMPS = re.compile(rf"(?:^|\s)T0?:\s*({_NUMBER})\s*/\s*({_NUMBER})(?=\s|$)")
_COMM_ERROR = re.compile(r"checksum|line number|last line", re.IGNORECASE)
_HALT = re.compile(
    r"kill\(\) called|printer halted|system stopped|mintemp|maxtemp|thermal runaway|heating failed"
    r"|printer stopped|m112 shutdown",
    re.IGNORECASE,
)
_KILL_LINE = re.compile(r"kill\(\) called|printer halted", re.IGNORECASE)


# -- the wire format ---------------------------------------------------------------------------------------------------


def checksum(line: str) -> int:
    """The XOR of every byte of ``line`` (what goes before the ``*``).

    >>> checksum("N0 M110 N0"), checksum("N1 M105")
    (125, 38)
    """
    value = 0
    for byte in line.encode("ascii"):
        value ^= byte
    return value


def frame(number: int, command: str) -> str:
    """``N<number> <command>*<checksum>``, without the end of line.

    >>> frame(0, "M110 N0"), frame(4, "G92 E0")
    ('N0 M110 N0*125', 'N4 G92 E0*67')
    """
    line = f"N{number} {command}"
    return f"{line}*{checksum(line)}"


def strip_comment(command: str) -> str:
    """The command without its ``;`` comment and surrounding blanks (the firmware strips comments first).

    >>> strip_comment("G1 E5 F300 ; feed")
    'G1 E5 F300'
    """
    return command.split(";", 1)[0].strip()


def parse_temperatures(line: str) -> tuple[float, float] | None:
    """(current, target) of the hotend from ``ok T:201.30 /200.00 @:64`` or `` T:25.0/0.0 W:?``; else None.

    >>> parse_temperatures("ok T:201.30 /200.00 @:64"), parse_temperatures(" T:25.0/0.0 W:?")
    ((201.3, 200.0), (25.0, 0.0))
    >>> parse_temperatures("ok T:twenty /0.00") is None
    True
    """
    m = _TEMPS.search(line)
    if m is None:
        return None
    return float(m[1]), float(m[2])


def split_feed(length_mm: float, max_chunk_mm: float) -> list[str]:
    """``length_mm`` as equal pieces of at most ``max_chunk_mm``, written with 5 decimals, adding up exactly.

    >>> split_feed(120, 50), split_feed(0.1, 50), split_feed(0, 50)
    (['40', '40', '40'], ['0.1'], [])
    >>> split_feed(100, 30)
    ['25', '25', '25', '25']
    """
    scale = 10**E_DECIMALS
    units = round(length_mm * scale)
    max_units = max(1, math.floor(max_chunk_mm * scale))
    if units <= 0:
        return []
    pieces = math.ceil(units / max_units)
    bounds = [units * i // pieces for i in range(pieces + 1)]
    return [_decimal(b - a, E_DECIMALS) for a, b in itertools.pairwise(bounds)]


def _decimal(units: int, decimals: int) -> str:
    whole, frac = divmod(units, 10**decimals)
    text = f"{whole}.{frac:0{decimals}d}".rstrip("0").rstrip(".")
    return text or "0"


def _number(value: float, decimals: int = 2) -> str:
    """A G-code parameter: ``200`` rather than ``200.00``."""
    return _decimal(round(value * 10**decimals), decimals)


# -- the session's bookkeeping -----------------------------------------------------------------------------------------


@dataclass
class _Line:
    """A numbered line sent, in flight until its ``ok``."""

    number: int
    text: str  # the command without number and checksum
    wire: str  # what goes on the wire, without the end of line
    ok: str | None = None  # the ok that acknowledged it
    lines: list[str] = field(default_factory=list)  # echo, error and other lines received while it was first in flight
    done: bool = False


class _DeadlinePassed(Exception):
    """An exchange's overall deadline passed (the callers turn it into a DriverTimeout)."""


class _Rebooted(Exception):
    """``start`` during the handshake: the board booted late; the handshake starts over."""


class MarlinExtruder:
    """The extruder board behind a serial port, implementing :class:`~drivers.protocols.Extruder`.

    Parameters
    ----------
    port
        A device path or a pyserial URL, opened with ``serial.serial_for_url`` in :meth:`connect`.
    baud
        The baud rate (meaningless over USB-CDC, a pty or TCP).
    name
        The device name in errors and logs (default ``marlin:<port>``).
    reply_timeout_s
        Silence allowed while waiting for a reply, measured from the last line received. Must exceed the
        firmware's keep-alive interval (``M113``, 2 s stock).
    boot_timeout_s
        How long :meth:`connect` waits for the ``start`` banner of a board that resets when the port opens
        (0: do not wait).
    max_feed_chunk_mm
        The longest single ``G1 E`` move; keep it below the firmware's ``EXTRUDE_MAXLENGTH`` (200 mm stock).
    max_target_c
        The highest target accepted (the firmware clamps to ``HEATER_0_MAXTEMP - HOTEND_OVERSHOOT``,
        260 °C stock, and would then wait for a temperature it never aims at).
    poll_interval_s, cooling_window_c
        Cooling waits poll ``M105`` at this interval until the reading is within the window above the target.
    resend_ok_grace_s, max_resends, history_lines
        The resend rules of the note's section 7.
    log_lines
        How many entries :attr:`log` keeps.
    """

    def __init__(
        self,
        port: str,
        *,
        baud: int = 115200,
        name: str | None = None,
        reply_timeout_s: float = 5.0,
        boot_timeout_s: float = 3.0,
        max_feed_chunk_mm: float = 50.0,
        max_target_c: float = 260.0,
        poll_interval_s: float = 1.0,
        cooling_window_c: float = 1.0,
        resend_ok_grace_s: float = 1.0,
        max_resends: int = 10,
        history_lines: int = 256,
        log_lines: int = 20000,
    ) -> None:
        positive = {
            "reply_timeout_s": reply_timeout_s,
            "max_feed_chunk_mm": max_feed_chunk_mm,
            "max_target_c": max_target_c,
            "poll_interval_s": poll_interval_s,
        }
        for key, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value!r}")
        for key, value in {"boot_timeout_s": boot_timeout_s, "cooling_window_c": cooling_window_c}.items():
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be a number >= 0, got {value!r}")
        self.port = port
        self.baud = int(baud)
        self.name = name or f"marlin:{port}"
        self.reply_timeout_s = float(reply_timeout_s)
        self.boot_timeout_s = float(boot_timeout_s)
        self.max_feed_chunk_mm = float(max_feed_chunk_mm)
        self.max_target_c = float(max_target_c)
        self.poll_interval_s = float(poll_interval_s)
        self.cooling_window_c = float(cooling_window_c)
        self.resend_ok_grace_s = float(resend_ok_grace_s)
        self.max_resends = max(1, int(max_resends))
        self.history_lines = max(16, int(history_lines))

        self.log: deque[str] = deque(maxlen=log_lines)  # "> " sent, "< " received, "# " notes
        self.banner_seen = False  # the last connect() saw the start banner (the board reset on open)
        self.firmware = ""  # the M115 FIRMWARE_NAME line
        self.capabilities: dict[str, bool] = {}  # the M115 Cap: lines
        self.halt_reason: str | None = None
        self.last_temperature_c: tuple[float, float] | None = None  # (current, target) of the latest report
        self.fed_mm_total = 0.0  # filament the firmware accepted to feed, this session

        self._lock = threading.RLock()
        self._port: serial.SerialBase | None = None
        self._closed = False
        self._lost: str | None = None  # why the link dropped
        self._dead: tuple[type[DriverError], str] | None = None  # a session that cannot go on (reset, resend)
        self._live = False  # the handshake is done
        self._rx = bytearray()
        self._next_n = 0
        self._history: dict[int, _Line] = {}
        self._in_flight: deque[_Line] = deque()
        self._replay: deque[int] = deque()
        self._resend_ok_until: float | None = None
        self._resend_counts: dict[int, int] = {}
        self._idle_ping = False
        self._recent_errors: deque[str] = deque(maxlen=3)

    # -- lifecycle -----------------------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port and start a session: banner (if the board resets), ``M110 N0``, ``M115``, ``M83``, ``M105``.

        Also the way back after a halt or a reset (a new session). Raises ``ConnectionLost`` when the port
        cannot be opened, ``DriverTimeout`` when the board does not answer.
        """
        with self._lock:
            if self._closed:
                raise ConnectionLost("connect() after close(): make a new driver", self.name)
            if self._port is not None:
                self._drop_port()
                time.sleep(REOPEN_PAUSE_S)  # let the board (and the OS) see the close before the reopen
            self._new_session()
            try:
                port = serial.serial_for_url(
                    self.port, baudrate=self.baud, timeout=READ_SLICE_S, write_timeout=self.reply_timeout_s
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                self._note(f"cannot open {self.port}: {exc}")
                raise ConnectionLost(f"cannot open {self.port!r}: {exc}", self.name) from exc
            self._port = port
            self._note(f"opened {self.port} at {self.baud} baud")
            try:
                self._handshake()
            except BaseException:
                self._drop_port()
                raise
            log.info("%s: connected (%s)", self.name, self.firmware or "firmware unknown")

    def close(self) -> None:
        """Close the port. Does not turn anything off (call :meth:`safe_off` first); the driver cannot reopen."""
        with self._lock:
            self._drop_port()
            self._closed = True
            self._note("closed")

    def _new_session(self) -> None:
        self._lost = None
        self._dead = None
        self._live = False
        self.halt_reason = None
        self.banner_seen = False
        self.firmware = ""
        self.capabilities = {}
        self.last_temperature_c = None
        self.fed_mm_total = 0.0
        self._reset_link_state()

    def _reset_link_state(self) -> None:
        self._rx.clear()
        self._next_n = 0
        self._history.clear()
        self._in_flight.clear()
        self._replay.clear()
        self._resend_ok_until = None
        self._resend_counts.clear()
        self._idle_ping = False
        self._recent_errors.clear()

    def _drop_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()

    def _handshake(self) -> None:
        for attempt in range(2):
            try:
                if attempt == 0:
                    self.banner_seen = self._wait_for_banner()
                self._reset_link_state()
                self._command("M110 N0")  # N0 M110 N0*125: the numbering starts over
                self._next_n = 1
                m115 = self._command("M115", optional=True)
                self._take_capabilities(m115.lines)
                self._command("M83")
                self._live = True
                self._read_temperature()
                return
            except _Rebooted:
                self._note("the board booted during the handshake: starting over")
        self._drop_port()
        raise ConnectionLost("the board rebooted twice during the handshake", self.name)

    def _wait_for_banner(self) -> bool:
        """Up to ``boot_timeout_s`` for ``start``: True if it came (the board reset when the port opened)."""
        deadline = time.monotonic() + self.boot_timeout_s
        while (text := self._read_line(deadline)) is not None:
            self._record("<", text)
            if text.strip() == "start":
                return True
        self._note(f"no start banner within {self.boot_timeout_s:g} s: a board that does not reset on open")
        return False

    def _take_capabilities(self, lines: list[str]) -> None:
        for text in lines:
            text = text.strip()
            if text.startswith("FIRMWARE_NAME:"):
                self.firmware = text
            elif text.startswith("Cap:"):
                key, _, value = text[4:].rpartition(":")
                if key:
                    self.capabilities[key] = value.strip() == "1"

    # -- the Extruder protocol -----------------------------------------------------------------------------------------
    def set_temperature(
        self,
        target_c: float,
        wait: bool = False,
        timeout_s: float = 600.0,
        progress: Callable[[float, float], None] | None = None,
    ) -> None:
        """Set the nozzle's target (``M104``); with ``wait``, return once it is reached or raise ``DriverTimeout``.

        Heating waits with ``M109 S`` (``progress(current, target)`` on every report it prints, and once
        more from an ``M105`` when it is done), cooling
        with ``M104`` and ``M105`` polling (``progress`` on every poll). A target of 0 turns the heater off
        and cannot be waited for. ``ValueError`` for a target outside 0..``max_target_c``.
        """
        if not (math.isfinite(target_c) and 0 <= target_c <= self.max_target_c):
            raise ValueError(f"target {target_c!r} °C must lie in 0..{self.max_target_c:g} °C")
        if wait and target_c <= 0:
            raise ValueError("a target of 0 °C turns the heater off: there is nothing to wait for")
        if wait and not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number, got {timeout_s!r}")
        target = _number(target_c)
        with self._lock:
            self._require()
            if not wait:
                self._command(f"M104 S{target}")
                return
            deadline = time.monotonic() + timeout_s
            current, _ = self._read_temperature()
            if current > target_c + self.cooling_window_c:
                self._cool(target, target_c, deadline, timeout_s, progress)
            else:
                self._heat(target, target_c, deadline, timeout_s, progress)

    def _heat(
        self,
        target: str,
        target_c: float,
        deadline: float,
        timeout_s: float,
        progress: Callable[[float, float], None] | None,
    ) -> None:
        try:
            self._command(f"M109 S{target}", deadline=deadline, on_report=progress)
        except _DeadlinePassed:
            current = self.last_temperature_c[0] if self.last_temperature_c else float("nan")
            with contextlib.suppress(DriverError):
                self._send("M108")  # break the firmware's wait; both oks are matched by the next call
            raise DriverTimeout(
                f"the nozzle reads {current:.1f} °C, target {target_c:g} °C: not reached within {timeout_s:g} s "
                "(the wait was broken with M108; the target stays set)",
                self.name,
            ) from None
        reading = self._read_temperature()  # M109's last report comes before the target is reached
        if progress is not None:
            progress(*reading)

    def _cool(
        self,
        target: str,
        target_c: float,
        deadline: float,
        timeout_s: float,
        progress: Callable[[float, float], None] | None,
    ) -> None:
        self._command(f"M104 S{target}")
        while True:
            current, reported = self._read_temperature()
            if progress is not None:
                progress(current, reported)
            if current <= target_c + self.cooling_window_c:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise DriverTimeout(
                    f"the nozzle reads {current:.1f} °C, target {target_c:g} °C: not cooled within {timeout_s:g} s",
                    self.name,
                )
            time.sleep(min(self.poll_interval_s, left))

    def temperature(self) -> tuple[float, float]:
        """(current, target) nozzle temperature in °C, from ``M105``; ``ProtocolError`` if the report does not parse."""
        with self._lock:
            self._require()
            return self._read_temperature()

    def _read_temperature(self) -> tuple[float, float]:
        line = self._command("M105")
        reply = line.ok or ""
        temps = parse_temperatures(reply)
        if temps is None and reply.strip() == "ok":  # firmwares that print the report before a bare ok
            reports = [t for t in (parse_temperatures(text) for text in line.lines) if t is not None]
            temps = reports[-1] if reports else None
        if temps is None:
            raise ProtocolError("the temperature report does not parse", self.name, line.wire, reply)
        self.last_temperature_c = temps
        return temps

    def feed(self, length_mm: float, feedrate_mm_s: float) -> None:
        """Queue ``length_mm`` of filament at ``feedrate_mm_s`` (``G1 E.. F..`` in pieces); returns once queued.

        ``ValueError`` for a negative or non-finite length or a feed rate that is not positive;
        ``DriverError`` when the firmware refuses the move (cold nozzle, too long a move): what was
        queued before it stays queued, nothing after it is sent.
        """
        if not (math.isfinite(length_mm) and length_mm >= 0):
            raise ValueError(f"feed length {length_mm!r} mm must be a finite number >= 0")
        if not (math.isfinite(feedrate_mm_s) and feedrate_mm_s > 0):
            raise ValueError(f"feed rate {feedrate_mm_s!r} mm/s must be a positive number")
        with self._lock:
            self._require()
            rate = _number(feedrate_mm_s * 60.0)  # F is mm/min
            for piece in split_feed(length_mm, self.max_feed_chunk_mm):
                line = self._command(f"G1 E{piece} F{rate}")
                said = " ".join(line.lines).lower()
                if COLD_EXTRUSION in said:
                    raise DriverError(self._cold_message(piece), self.name)
                if LONG_EXTRUSION in said:
                    raise DriverError(
                        f"the firmware refused a single feed of {piece} mm (too long extrusion prevented): its "
                        "EXTRUDE_MAXLENGTH (or the M221 flow factor) does not allow it; lower max_feed_chunk_mm "
                        f"(now {self.max_feed_chunk_mm:g} mm)",
                        self.name,
                    )
                self.fed_mm_total += float(piece)

    def _cold_message(self, piece: str) -> str:
        try:
            current, target = self._read_temperature()
            where = f"the nozzle reads {current:.1f} °C (target {target:g} °C)"
        except DriverError as exc:
            where = f"the temperature could not be read ({exc})"
        return (
            f"the firmware refused to feed {piece} mm (cold extrusion prevented): {where}, below its minimum "
            "extrusion temperature (170 °C stock); heat with set_temperature(..., wait=True) first"
        )

    def wait_idle(self, timeout_s: float = 120.0) -> None:
        """Return once everything queued has been fed (``M400``); ``DriverTimeout`` after ``timeout_s``."""
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number, got {timeout_s!r}")
        with self._lock:
            self._require()
            try:
                self._command("M400", deadline=time.monotonic() + timeout_s)
            except _DeadlinePassed:
                raise DriverTimeout(
                    f"the queued feed did not finish within {timeout_s:g} s (M400 still pending)", self.name
                ) from None

    def safe_off(self) -> None:
        """Feed stopped (``M410``) and heater off (``M104 S0``); safe at any time, never raises (failures are logged).

        Sent without waiting for a command still in flight (``M108`` first then, to break a heat wait).
        Without the firmware's emergency parser a blocking command (M109, M400) delays them until it
        ends; the confirmation is awaited at most ``2 * reply_timeout_s`` and its absence logged.
        """
        if not self._lock.acquire(timeout=self.reply_timeout_s):
            self._warn("safe_off: another call holds the driver; nothing sent")
            return
        try:
            self._safe_off()
        except (DriverError, serial.SerialException, OSError) as exc:
            self._warn(f"safe_off: {exc}")
        finally:
            self._lock.release()

    def _safe_off(self) -> None:
        if self._port is None:
            why = self._lost or ("closed" if self._closed else "not connected")
            self._warn(f"safe_off: no link to the board ({why}): nothing sent; a heater with a target keeps heating")
            return
        if self.halt_reason is not None:
            self._note(f"safe_off: the board halted ({self.halt_reason}): its heater and steppers are already off")
            return
        if self._dead is not None:  # no session (a reset board has no target anyway): unnumbered lines
            self._write("M410")
            self._write("M104 S0")
            self._note(f"safe_off: the session is over ({self._dead[1]}); sent M410 and M104 S0 unnumbered")
            return
        commands = ["M108"] if self._in_flight else []
        for text in [*commands, "M410", "M104 S0"]:
            self._send(text)
        try:
            self._await(deadline=time.monotonic() + 2 * self.reply_timeout_s)
        except _DeadlinePassed:
            self._warn("safe_off: M410 and M104 S0 sent but not yet acknowledged (the board is busy)")
        else:
            self._note("safe_off: heater off and feed stopped (acknowledged)")

    # -- exchanges -----------------------------------------------------------------------------------------------------
    def _require(self) -> None:
        if self._closed:
            raise ConnectionLost("the driver was closed: make a new one", self.name)
        if self.halt_reason is not None:
            raise DeviceHalted(self._halt_message(self.halt_reason), self.name)
        if self._dead is not None:
            cls, message = self._dead
            raise cls(message, self.name)
        if self._port is None:
            raise ConnectionLost(f"not connected ({self._lost or 'call connect() first'})", self.name)

    def _command(
        self,
        text: str,
        *,
        deadline: float | None = None,
        on_report: Callable[[float, float], None] | None = None,
        optional: bool = False,
    ) -> _Line:
        """Send one command once the link is quiet and wait for its ``ok`` (and for the link to be quiet again)."""
        self._poll_input()
        if self._in_flight or self._replay or self._resend_ok_until is not None:
            self._await()  # replies still owed from an earlier timeout
        line = self._send(text)
        self._await(deadline=deadline, on_report=on_report)
        unknown = next((t for t in line.lines if _UNKNOWN.match(t.strip())), None)
        if unknown is not None and not optional:
            raise ProtocolError("the firmware does not know the command", self.name, line.wire, unknown)
        return line

    def _send(self, text: str) -> _Line:
        command = strip_comment(text)
        number = self._next_n
        wire = frame(number, command)
        if len(wire) > MAX_LINE_CHARS:
            raise ValueError(f"{wire!r} is longer than the firmware's {MAX_LINE_CHARS} characters")
        self._next_n += 1
        line = _Line(number, command, wire)
        self._history[number] = line
        while len(self._history) > self.history_lines:
            del self._history[next(iter(self._history))]
        self._in_flight.append(line)
        self._write(wire)
        return line

    def _retransmit(self, number: int) -> None:
        line = self._history[number]
        line.done, line.ok = False, None
        self._in_flight.append(line)
        self._write(line.wire)

    def _write(self, wire: str) -> None:
        port = self._port
        if port is None:
            raise ConnectionLost(f"not connected ({self._lost or 'call connect() first'})", self.name)
        try:
            port.write(wire.encode("ascii") + b"\n")
        except serial.SerialTimeoutException as exc:
            raise DriverTimeout(f"writing {wire!r} blocked for {self.reply_timeout_s:g} s", self.name) from exc
        except (serial.SerialException, OSError) as exc:
            self._link_lost(f"writing {wire!r} failed: {exc}", exc)
        self._record(">", wire)

    def _await(
        self,
        *,
        deadline: float | None = None,
        on_report: Callable[[float, float], None] | None = None,
    ) -> None:
        """Read and handle lines until every line sent is acknowledged and nothing is left to resend."""
        idle_until = time.monotonic() + self.reply_timeout_s
        probed = False
        self._idle_ping = False  # a `wait` from before this exchange says nothing about it
        while self._in_flight or self._replay or self._resend_ok_until is not None:
            now = time.monotonic()
            if self._resend_ok_until is not None and now >= self._resend_ok_until:
                self._resend_ok_until = None
                self._note("no ok after the Resend (a 2.0.x build): resending anyway")
            if self._resend_ok_until is None and not self._in_flight and self._replay:
                self._retransmit(self._replay.popleft())  # ping-pong: one line at a time
                continue
            if deadline is not None and now >= deadline:
                raise _DeadlinePassed
            idle = self._idle_ping and bool(self._in_flight) and not probed
            if now >= idle_until or idle:
                self._idle_ping = False
                head = self._in_flight[0].wire if self._in_flight else "a Resend"
                if probed:
                    raise DriverTimeout(
                        f"no reply to {head!r} within {self.reply_timeout_s:g} s, nor to an M105 probe: the board "
                        "is silent (stalled, unpowered, or not a Marlin board on this port?)",
                        self.name,
                    )
                why = "the board says `wait` (idle)" if idle else f"nothing within {self.reply_timeout_s:g} s"
                self._note(f"no reply to {head!r} ({why}): probing the link with M105")
                self._send("M105")
                probed = True
                idle_until = time.monotonic() + self.reply_timeout_s
                continue
            until = min(t for t in (idle_until, deadline, self._resend_ok_until) if t is not None)
            text = self._read_line(until)
            if text is None:
                continue
            idle_until = time.monotonic() + self.reply_timeout_s
            self._handle(text, on_report)

    def _poll_input(self) -> None:
        """Handle whatever arrived between exchanges (a reset banner, a halt, auto-reports), without waiting."""
        while (text := self._read_line(0.0)) is not None:
            self._handle(text, None)

    def _read_line(self, until: float) -> str | None:
        """The next non-empty line, or None once ``until`` (monotonic) has passed."""
        port = self._port
        if port is None:
            raise ConnectionLost(f"not connected ({self._lost or 'call connect() first'})", self.name)
        while True:
            text = self._take_line()
            if text is not None:
                return text
            try:
                waiting = port.in_waiting
                if waiting:
                    chunk = port.read(waiting)
                elif time.monotonic() >= until:
                    return None
                else:
                    chunk = port.read(1)  # blocks at most READ_SLICE_S
            except (serial.SerialException, OSError) as exc:
                self._link_lost(f"reading failed: {exc}", exc)
            self._rx += chunk

    def _take_line(self) -> str | None:
        while True:
            ends = [i for i in (self._rx.find(b"\n"), self._rx.find(b"\r")) if i >= 0]
            if not ends:
                if len(self._rx) < RAW_LINE_CAP:
                    return None
                data, end = bytes(self._rx), len(self._rx) - 1
            else:
                end = min(ends)
                data = bytes(self._rx[:end])
            del self._rx[: end + 1]
            if data.strip():
                return data.decode("ascii", errors="replace")

    def _link_lost(self, why: str, exc: BaseException) -> None:
        self._lost = f"the link dropped: {why}"
        self._drop_port()
        self._note(self._lost)
        raise ConnectionLost(f"the serial link to {self.port} dropped ({why})", self.name) from exc

    # -- what the firmware says ----------------------------------------------------------------------------------------
    def _handle(self, text: str, on_report: Callable[[float, float], None] | None) -> None:
        self._record("<", text)
        line = text.strip()
        head = self._in_flight[0] if self._in_flight else None
        if line == "start":
            self._on_start()
        elif _OK.match(line):
            self._on_ok(line)
        elif _RESEND.match(line):
            self._on_resend(line)
        elif line.startswith("Error:") or line.startswith("!!"):
            self._on_error(line, head)
        elif _BUSY.match(line):
            pass  # a keep-alive: it only restarts the reply timeout
        elif line == "wait":
            self._idle_ping = True  # the firmware is idle: a line in flight was lost
        elif (temps := parse_temperatures(line)) is not None and not line.startswith("echo:"):
            self.last_temperature_c = temps
            if on_report is not None:
                on_report(*temps)
        else:
            if line.startswith("echo:"):
                log.info("%s: %s", self.name, line)
                if "M112 Shutdown" in line:
                    self._recent_errors.append(line[5:].strip())
            if head is not None:
                head.lines.append(line)

    def _on_ok(self, line: str) -> None:
        temps = parse_temperatures(line)
        if temps is not None:
            self.last_temperature_c = temps
        if self._resend_ok_until is not None:
            self._resend_ok_until = None  # it acknowledges the rejected transmission, not a command
            return
        if not self._in_flight:
            self._note(f"an ok nobody waited for: {line!r}")
            return
        head = self._in_flight.popleft()
        if temps is not None and not head.text.startswith("M105"):
            probe = next((x for x in self._in_flight if x.text.startswith("M105")), None)
            if probe is not None:  # the M105 probe's answer: the ok of the lines before it was lost
                self._note(f"the ok of {head.wire!r} was lost; the probe answered")
                head.done = True
                while head is not probe:
                    head = self._in_flight.popleft()
                    head.done = True
        head.ok, head.done = line, True
        self._resend_counts.pop(head.number, None)

    def _on_resend(self, line: str) -> None:
        rest = re.sub(r"N:|N|:", " ", line[_RESEND.match(line).end() :])  # type: ignore[union-attr]
        m = re.search(r"-?\d+", rest)
        if m is None:
            raise ProtocolError("a Resend without a line number", self.name, self._head_wire(), line)
        first, newest = int(m[0]), self._next_n - 1
        if first > newest + 1 or not all(n in self._history for n in range(first, newest + 1)):
            message = f"the firmware asks for line {first}, which is not in the history (newest {newest})"
            self._dead = (ProtocolError, f"{message}: the session cannot go on; connect() again")
            raise ProtocolError(message, self.name, self._head_wire(), line)
        count = self._resend_counts.get(first, 0) + 1
        self._resend_counts[first] = count
        if count > self.max_resends:
            message = f"line {first} was rejected {count} times in a row: the serial link is too noisy"
            self._dead = (ConnectionLost, f"{message}; connect() again")
            raise ConnectionLost(message, self.name)
        self._in_flight = deque(x for x in self._in_flight if x.number < first)
        self._replay = deque(range(first, newest + 1))
        self._resend_ok_until = time.monotonic() + self.resend_ok_grace_s

    def _on_error(self, line: str, head: _Line | None) -> None:
        body = line.split(":", 1)[1].strip() if line.startswith("Error:") else line[2:].strip()
        if _HALT.search(body):
            self._on_halt(body)
        if _COMM_ERROR.search(body):
            log.info("%s: %s (a Resend follows)", self.name, line)
            return
        log.warning("%s: firmware error: %s", self.name, line)
        self._recent_errors.append(body)
        if head is not None:
            head.lines.append(line)

    def _on_halt(self, body: str) -> None:
        """kill(): the reason, the rest of the kill message for the log, then DeviceHalted."""
        if _KILL_LINE.search(body):
            earlier = [e for e in self._recent_errors if _HALT.search(e)]
            reason = earlier[-1] if earlier else body
        else:
            reason = body
            deadline = time.monotonic() + 0.5
            with contextlib.suppress(DriverError):
                while (text := self._read_line(deadline)) is not None:
                    self._record("<", text)
                    if _KILL_LINE.search(text):
                        break
        before = [e for e in self._recent_errors if e != reason and not _HALT.search(e)]
        if before:
            reason = f"{reason} (after: {before[-1]})"
        self.halt_reason = reason
        self._in_flight.clear()
        self._replay.clear()
        self._resend_ok_until = None
        self._note(f"the board halted: {reason}")
        log.error("%s: the board halted: %s", self.name, reason)
        raise DeviceHalted(self._halt_message(reason), self.name)

    @staticmethod
    def _halt_message(reason: str) -> str:
        return (
            f"the board halted: {reason}; its heaters and steppers are off and it answers nothing until it is "
            "reset (fix the cause, reset the board, then connect())"
        )

    def _on_start(self) -> None:
        if not self._live:
            raise _Rebooted
        cause = ""
        with contextlib.suppress(DriverError):
            text = self._read_line(time.monotonic() + 0.3)  # the banner's next line names the cause
            if text is not None:
                self._record("<", text)
                cause = f" ({text.strip().removeprefix('echo:').strip()})"
        message = (
            f"the board reset mid-session{cause}: its target, E mode and line numbers are lost; connect() again "
            "and heat up again"
        )
        self._dead = (DeviceReset, message)
        self._in_flight.clear()
        self._replay.clear()
        self._resend_ok_until = None
        self._note(message)
        log.error("%s: %s", self.name, message)
        raise DeviceReset(message, self.name)

    def _head_wire(self) -> str:
        return self._in_flight[0].wire if self._in_flight else ""

    # -- the log -------------------------------------------------------------------------------------------------------
    def _record(self, direction: str, text: str) -> None:
        self.log.append(f"{direction} {text}")
        log.debug("%s %s %s", self.name, direction, text)

    def _note(self, text: str) -> None:
        self.log.append(f"# {text}")
        log.debug("%s: %s", self.name, text)

    def _warn(self, text: str) -> None:
        self.log.append(f"# {text}")
        log.warning("%s: %s", self.name, text)
