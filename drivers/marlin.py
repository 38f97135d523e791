"""The extruder board (Marlin-style firmware) over a serial port: :class:`MarlinExtruder`.

The protocol as this driver speaks it is described in ``docs/protocols/marlin.md`` (the section numbers
below are that document's). Tested against :class:`drivers.emulators.marlin_firmware.MarlinEmulator` and
OctoPrint's virtual printer, each on a pseudo-terminal with the real ``serial.Serial``. ``port`` is a
device path (``/dev/ttyACM0``, ``/dev/serial/by-id/...``) or any pyserial URL (``socket://host:port``,
``spy:///dev/ttyACM0?file=/tmp/trace.txt`` to capture real traffic, ...).

How the driver speaks the host side of the protocol:

- **Framing (2).** Comments are stripped first, then every line is sent as ``N<n> <cmd>*<xor>``; the
  session starts with ``N0 M110 N0*125``. The last 256 numbered lines are kept for resends.
- **Replies (3).** What the firmware says is read line by line and sorted: ``ok`` (plain, ``ok T:..``,
  extended ``ok N.. P.. B..``), Resend, errors, halts, keep-alives, ``wait``, temperature reports,
  ``echo:``, ``//`` and other printable lines. Self-describing lines are taken wherever they come, so a
  firmware that sends ``ok`` *before* a command's output (Repetier style) loses nothing: ``FIRMWARE_NAME``
  and ``Cap:`` lines, reports, refusals. A line that is not printable ASCII is noise: logged, and it does
  not count as the board answering.
- **Ping-pong (4).** One command in flight: the next line goes out once the previous ``ok`` came. The
  only exceptions are the probe below and :meth:`~MarlinExtruder.safe_off`, which does not wait.
- **Resends (5).** ``Resend: r`` / ``Resend:N:r`` / ``rs r``: lines r.. are retransmitted with their
  original numbers, one at a time; the ``ok`` right after a Resend acknowledges the rejected
  transmission, not a command (if it does not come within ``resend_ok_grace_s``, as on some 2.0.x
  builds, the driver carries on). A Resend of a line that was already acknowledged (it ran) is not
  obeyed by running it again: the firmware's counter is set back in step with ``M110`` under that
  number, and only what was not acknowledged is resent. Errors about checksums and line numbers
  (``Error:checksum mismatch``, ``Error: expected line 5 got 6``, ``Error: Missing checksum``, ``!! expected
  line..``) announce a Resend and are not firmware faults; one that no Resend follows within the grace
  (``No Line Number with checksum``: the line was dropped) is answered with the probe at once. A line
  resent ``max_resends`` times in a row, or a Resend of a line no longer in the history, ends the
  session (``ConnectionLost`` / ``ProtocolError``; connect again).
- **Timeouts and deadlines (10).** Every exchange has three limits. *Silence*: ``reply_timeout_s`` from the
  last line of the protocol received (busy keep-alives, reports, echo lines count; noise, chatter and
  ``wait`` do not); then a numbered ``M105`` probe (a line the board never got shows as a line-number
  error + Resend; a line whose ok was lost is acknowledged by the probe's answer), and a second silence
  is a :class:`~drivers.errors.DriverTimeout`. While a motion command is in flight (``M400``, ``G1``
  behind a full planner) silence is expected until the queued feed should have run (its length over its
  rate, times ``motion_time_factor``), then the same probe and timeout follow. *Noise*: when more than a
  few bytes of noise and no line of the protocol came for ``reply_timeout_s`` (a wrong baud rate, a flood
  of bytes) the exchange fails at once with a :class:`~drivers.errors.ProtocolError` naming the baud rate
  and port (after the probe, when only a few bytes came). *Deadline*: the caller's (``timeout_s`` of
  :meth:`~MarlinExtruder.set_temperature` and :meth:`~MarlinExtruder.wait_idle`), else
  ``exchange_timeout_s`` (longer by the queued feed for motion commands), whatever arrives. After a
  timeout the session stays usable: the late replies are matched by the next call.
- **Halts (9).** Marlin's ``kill() called``, ``Printer halted``, ``... system stopped!``, MINTEMP, MAXTEMP,
  Thermal Runaway, Heating failed, ``Printer stopped due to errors``; Repetier's ``fatal:``; Klipper's
  ``!! ...`` (other than line-number errors): :class:`~drivers.errors.DeviceHalted` with the firmware's
  words (also :attr:`MarlinExtruder.halt_reason`), and again on every later call until
  :meth:`~MarlinExtruder.connect` (after the operator fixed the cause and reset the board; an auto-reset
  board is reset by the reopen itself). Other ``Error:`` lines are logged as warnings and named in the
  reason of a halt that follows (an open thermocouple before its MAXTEMP).
- **Resets (9).** ``start`` after the handshake means the board rebooted and lost its targets, E mode and
  line counter: :class:`~drivers.errors.DeviceReset`, and again on every later call until ``connect()``.
- **Connect (6).** Open the port, wait up to ``boot_timeout_s`` for ``start`` (an AVR board resets when
  the port opens; a native-USB board prints nothing, and the wait simply ends), then ``M110 N0``,
  ``M115`` (firmware name and ``Cap:`` lines, informational), ``M83`` (relative E) and ``M105``. If any of
  it fails, the heater is switched off before the error is raised (``M104 S0``, acknowledged when the
  board answers at all), and the error says whether that worked.
- **Temperatures (7).** Reports are ``T:<cur> /<target>`` (Marlin, Klipper's ``T0:``, several hotends:
  ``T0:`` is ours) or ``T:<cur>`` without a target (Repetier, which names targets in ``TargetExtr0:``
  lines, and the progress lines of Marlin-likes during ``M109``): the target is then the one this
  session set (NaN if none). ``M104 S<t>`` sets; waiting for a higher target is ``M109 S<t>`` with
  ``progress(current, target)`` on every report line as it comes, then ``M105`` until the reading is
  within ``heat_window_c`` of the target (a firmware that acknowledges ``M109`` before waiting is
  waited for too); waiting for a *lower* target is ``M104`` and ``M105`` polling every ``poll_interval_s``,
  because ``M109 S`` does not wait for cooling and ``M109 R`` gives up silently when the nozzle cools
  less than 1.5 °C in 60 s. On a heating timeout the firmware's wait is broken with ``M108`` (at once
  with ``EMERGENCY_PARSER``, else when it ends) and the target stays set: the caller's fault path turns
  the heater off.
- **Feeding (8).** ``G1 E<mm> F<mm/min>`` in relative mode, split into equal pieces of at most
  ``max_feed_chunk_mm`` (below ``EXTRUDE_MAXLENGTH``, 200 mm stock); the pieces add up exactly to the
  length asked for (5 decimals). ``echo: cold extrusion prevented`` and ``echo: too long extrusion
  prevented`` come with an ``ok`` but are job faults here: :class:`~drivers.errors.DriverError`.
  :meth:`~MarlinExtruder.wait_idle` is ``M400`` (followed by ``M105`` on a firmware that acknowledges
  before it executes, whose answer then comes only once the moves are done).
- **safe_off (11).** ``M108`` (if a command is still in flight: break a heat wait), ``M410`` (quick-stop:
  abandon the queued feed) and ``M104 S0``, all sent at once without waiting for the previous ``ok``;
  the emergency parser, when the firmware has one, acts on M108/M410 as their bytes arrive. It never
  raises: after a halt or a reset ``M104 S0`` is still sent, unnumbered (a halted Marlin has its heater
  off already, a Repetier or Klipper board may not), and a lost link is logged (the heater then keeps
  its target: closing a port changes nothing on the board).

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
KILL_TAIL_S = 0.5  # how long the rest of a Marlin kill message is read after its first line
NOISE_BYTES = 32  # this much noise and no line of the protocol for reply_timeout_s: the wrong baud rate
E_DECIMALS = 5
COLD_EXTRUSION = "cold extrusion prevented"
LONG_EXTRUSION = "too long extrusion prevented"
#: commands whose ``ok`` may wait for queued moves (a full planner, a sync): silence is expected meanwhile
MOTION_COMMANDS = frozenset({"G0", "G1", "G2", "G3", "G4", "G28", "M18", "M84", "M400"})

_OK = re.compile(r"ok\b")
_RESEND = re.compile(r"(?:resend|rs)\b", re.IGNORECASE)
_BUSY = re.compile(r"(?:echo:\s*)?busy:", re.IGNORECASE)
_UNKNOWN = re.compile(r"echo:\s*unknown command", re.IGNORECASE)
_NUMBER = r"-?\d+(?:\.\d*)?"
# T: (the active hotend) or T0: (ours), its reading, and its target unless the firmware leaves it out; a
# slash without a number after it is a garbled report, not a missing target
_TEMPS = re.compile(rf"(?:^|\s)(T0?):\s*({_NUMBER})(?:\s*/\s*({_NUMBER})|(?!\s*/))(?=\s|$)")
_TEMP_WORD = re.compile(r"(?:^|\s)T0?:")
_REPETIER_TARGET = re.compile(rf"TargetExtr0:\s*({_NUMBER})\s*$")
_COMM_ERROR = re.compile(r"checksum|line ?number|last line|expected line|format error", re.IGNORECASE)
_HALT = re.compile(
    r"kill\(\) called|printer halted|system stopped|mintemp|maxtemp|thermal runaway|heating failed"
    r"|printer stopped|m112 shutdown",
    re.IGNORECASE,
)
_KILL_LINE = re.compile(r"kill\(\) called|printer halted", re.IGNORECASE)
_EDGE_JUNK = re.compile(r"^[^\x21-\x7e]+|[^\x21-\x7e]+$")  # blanks, control bytes and undecodable bytes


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


def parse_temperatures(line: str) -> tuple[float, float | None] | None:
    """(current, target) of our hotend from a report line; the target is None where the firmware gives none.

    ``T0:`` is taken over ``T:`` (the active hotend) when a report has both; None for a line with no
    hotend reading or a garbled one.

    >>> parse_temperatures("ok T:201.30 /200.00 @:64"), parse_temperatures(" T:25.0/0.0 W:?")
    ((201.3, 200.0), (25.0, 0.0))
    >>> parse_temperatures("T:150.00"), parse_temperatures("ok T:21.30 B:21.30 @:64")
    ((150.0, None), (21.3, None))
    >>> parse_temperatures("ok T:30.0 /0.0 T0:20.0 /0.0 T1:30.0 /0.0")
    (20.0, 0.0)
    >>> parse_temperatures("ok T:twenty /0.00") is None, parse_temperatures("ok T:22.00 /") is None
    (True, True)
    """
    found = {m[1]: m for m in _TEMPS.finditer(line)}
    m = found.get("T0") or found.get("T")
    if m is None:
        return None
    return float(m[2]), (float(m[3]) if m[3] is not None else None)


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


def _clean(text: str) -> str:
    """``text`` without blanks, control and undecodable bytes at either end (bootloader noise before ``start``)."""
    return _EDGE_JUNK.sub("", text)


def _printable(text: str) -> bool:
    return all(" " <= ch <= "~" or ch == "\t" for ch in text)


def _is_protocol(line: str) -> bool:
    """A line only a firmware of the family sends (not chatter, not noise that happens to be printable)."""
    prefixes = ("Error:", "!!", "fatal:", "echo:", "FIRMWARE_NAME:", "Cap:", "//")
    return (
        line in ("start", "wait")
        or line.startswith(prefixes)
        or bool(_OK.match(line) or _RESEND.match(line) or _BUSY.match(line) or _REPETIER_TARGET.match(line))
        or parse_temperatures(line) is not None
    )


def _word(command: str) -> str:
    """The command word: ``G1`` of ``G1 E5 F300``."""
    return command.split(None, 1)[0] if command else ""


# -- the session's bookkeeping -----------------------------------------------------------------------------------------


@dataclass
class _Line:
    """A numbered line sent, in flight until its ``ok``."""

    number: int
    text: str  # the command without number and checksum
    wire: str  # what goes on the wire, without the end of line
    ok: str | None = None  # the ok that acknowledged it
    lines: list[str] = field(default_factory=list)  # echo, error and other lines received while it was first in flight
    reports: list[tuple[float, float]] = field(default_factory=list)  # temperature reports received meanwhile
    done: bool = False
    probe: bool = False  # an M105 sent to provoke an answer, not asked for by a caller


class _DeadlinePassed(Exception):
    """The caller's deadline passed (the callers turn it into a DriverTimeout)."""


class _Rebooted(Exception):
    """``start`` during the handshake: the board booted late; the handshake starts over."""


class MarlinExtruder:
    """The extruder board behind a serial port, implementing :class:`~drivers.protocols.Extruder`.

    Parameters
    ----------
    port
        A device path or a pyserial URL, opened with ``serial.serial_for_url`` in :meth:`connect`.
    baud
        The baud rate (meaningless over USB-CDC, a pty or TCP; a USB-serial bridge garbles everything at
        the wrong one, which the errors then say).
    name
        The device name in errors and logs (default ``marlin:<port>``).
    reply_timeout_s
        Silence allowed while waiting for a reply, measured from the last line of the protocol received.
        Must exceed the firmware's keep-alive interval (``M113``, 2 s stock) and the interval of its
        ``M109`` progress lines (1 s).
    boot_timeout_s
        How long :meth:`connect` waits for the ``start`` banner of a board that resets when the port opens
        (0: do not wait).
    exchange_timeout_s
        The deadline of an exchange the caller gives none to, whatever arrives (default
        ``max(30, 6 * reply_timeout_s)``); motion commands get the queued feed's time on top.
    max_feed_chunk_mm
        The longest single ``G1 E`` move; keep it below the firmware's ``EXTRUDE_MAXLENGTH`` (200 mm stock).
    max_target_c
        The highest target accepted (the firmware clamps to ``HEATER_0_MAXTEMP - HOTEND_OVERSHOOT``,
        260 °C stock, and would then wait for a temperature it never aims at).
    heat_window_c
        After ``M109`` the reading must be at most this far below the target, else ``M105`` polling goes on
        (Marlin's ``TEMP_HYSTERESIS``, 3 °C, ends its own wait at worst this far off).
    poll_interval_s, cooling_window_c
        Cooling waits poll ``M105`` at this interval until the reading is within the window above the target.
    motion_time_factor
        How much longer than length / rate the firmware may take to run the queued feed (acceleration, its
        own speed limits) before silence during ``M400`` counts as a fault.
    resend_ok_grace_s, max_resends, history_lines
        The resend rules (section 5).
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
        exchange_timeout_s: float | None = None,
        max_feed_chunk_mm: float = 50.0,
        max_target_c: float = 260.0,
        heat_window_c: float = 3.0,
        poll_interval_s: float = 1.0,
        cooling_window_c: float = 1.0,
        motion_time_factor: float = 2.0,
        resend_ok_grace_s: float = 1.0,
        max_resends: int = 10,
        history_lines: int = 256,
        log_lines: int = 20000,
    ) -> None:
        if exchange_timeout_s is None and math.isfinite(reply_timeout_s):
            exchange_timeout_s = max(30.0, 6.0 * reply_timeout_s)
        positive = {
            "reply_timeout_s": reply_timeout_s,
            "exchange_timeout_s": exchange_timeout_s,
            "max_feed_chunk_mm": max_feed_chunk_mm,
            "max_target_c": max_target_c,
            "poll_interval_s": poll_interval_s,
        }
        for key, value in positive.items():
            if not (value is not None and math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be a positive number, got {value!r}")
        at_least = {
            "boot_timeout_s": (boot_timeout_s, 0.0),
            "cooling_window_c": (cooling_window_c, 0.0),
            "heat_window_c": (heat_window_c, 0.0),
            "resend_ok_grace_s": (resend_ok_grace_s, 0.0),
            "motion_time_factor": (motion_time_factor, 1.0),
        }
        for key, (value, low) in at_least.items():
            if not (math.isfinite(value) and value >= low):
                raise ValueError(f"{key} must be a number >= {low:g}, got {value!r}")
        self.port = port
        self.baud = int(baud)
        self.name = name or f"marlin:{port}"
        self.reply_timeout_s = float(reply_timeout_s)
        self.boot_timeout_s = float(boot_timeout_s)
        self.exchange_timeout_s = float(exchange_timeout_s)  # type: ignore[arg-type]
        self.max_feed_chunk_mm = float(max_feed_chunk_mm)
        self.max_target_c = float(max_target_c)
        self.heat_window_c = float(heat_window_c)
        self.poll_interval_s = float(poll_interval_s)
        self.cooling_window_c = float(cooling_window_c)
        self.motion_time_factor = float(motion_time_factor)
        self.resend_ok_grace_s = float(resend_ok_grace_s)
        self.max_resends = max(1, int(max_resends))
        self.history_lines = max(16, int(history_lines))

        self.log: deque[str] = deque(maxlen=log_lines)  # "> " sent, "< " received, "# " notes
        self.banner_seen = False  # the last connect() saw the start banner (the board reset on open)
        self.firmware = ""  # the M115 FIRMWARE_NAME line
        self.capabilities: dict[str, bool] = {}  # the M115 Cap: lines
        self.ok_before_output = False  # the firmware acknowledges a command before its output (seen on M105)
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
        self._resend_due: float | None = None  # a line-number or checksum error came: its Resend is due by then
        self._resend_counts: dict[int, int] = {}
        self._idle_ping = False
        self._stray_probe_oks = 0  # oks of probes given up on that may still come
        self._recent_errors: deque[str] = deque(maxlen=3)
        self._refusals: deque[str] = deque(maxlen=8)  # cold / too long extrusion lines not yet raised
        self._target_c: float | None = None  # the target as far as this session knows it
        self._report_count = 0
        self._motion_until = 0.0  # monotonic time by which the queued feed should have run (with its factor)
        self._feed_until = 0.0  # ... and by its rate alone
        self._heard_any = False  # a line of the protocol came this session (the link works)
        self._noise_bytes = 0  # noise received since the last line of the protocol
        self._noise_sample = ""

    # -- lifecycle -----------------------------------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port and start a session: banner (if the board resets), ``M110 N0``, ``M115``, ``M83``, ``M105``.

        Also the way back after a halt or a reset (a new session). Raises ``ConnectionLost`` when the port
        cannot be opened, ``DriverTimeout`` when the board does not answer, ``ProtocolError`` when what it
        says is noise or not the protocol. On any failure after the port opened the heater is switched off
        first (``M104 S0``) and the error says whether the board acknowledged that.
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
            except DriverError as exc:
                note = self._heater_off_after_failure()
                self._drop_port()
                raise _amend(exc, note) from exc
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
        self.ok_before_output = False
        self.last_temperature_c = None
        self.fed_mm_total = 0.0
        self._target_c = None
        self._heard_any = False
        self._reset_link_state()

    def _reset_link_state(self) -> None:
        self._rx.clear()
        self._next_n = 0
        self._history.clear()
        self._in_flight.clear()
        self._replay.clear()
        self._resend_ok_until = None
        self._resend_due = None
        self._resend_counts.clear()
        self._idle_ping = False
        self._stray_probe_oks = 0
        self._recent_errors.clear()
        self._refusals.clear()
        self._motion_until = self._feed_until = 0.0
        self._noise_bytes = 0
        self._noise_sample = ""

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
                self._command("M115", optional=True)  # FIRMWARE_NAME and Cap: lines are taken as they come
                self._command("M83")
                self._live = True
                self._read_temperature()
                return
            except _Rebooted:
                self._note("the board booted during the handshake: starting over")
        self._drop_port()
        raise ConnectionLost("the board rebooted twice during the handshake", self.name)

    def _wait_for_banner(self) -> bool:
        """Up to ``boot_timeout_s`` for ``start``: True if it came (the board reset when the port opened).

        ``ProtocolError`` once nothing but noise came for ``reply_timeout_s`` (the wrong baud rate).
        """
        start = time.monotonic()
        deadline = start + self.boot_timeout_s
        while True:
            now = time.monotonic()
            if self._noisy() and now >= start + self.reply_timeout_s and not self._heard_any:
                raise self._noise_error("", self.reply_timeout_s, " (waiting for its start banner)")
            if now >= deadline:
                break
            text = self._read_line(min(deadline, start + self.reply_timeout_s) if not self._heard_any else deadline)
            if text is None:
                continue
            self._record("<", text)
            line = _clean(text)
            if _is_protocol(line):
                self._heard_any = True
                if line == "start":
                    return True
            elif not (line and _printable(line)):
                self._count_noise(text)
        self._note(f"no start banner within {self.boot_timeout_s:g} s: a board that does not reset on open")
        return False

    def _heater_off_after_failure(self) -> str:
        """After a failed handshake: ``M104 S0`` if the link allows; what became of the heater, for the error."""
        if self._port is None:
            return "the link is gone, so the heater could not be switched off (a target it had stays set)"
        if not self._heard_any:
            with contextlib.suppress(DriverError):
                self._write("M104 S0")
            return "the board never answered, so the heater could not be switched off (M104 S0 sent blind)"
        if self.halt_reason is None and self._dead is None:
            try:
                self._command("M104 S0", deadline=time.monotonic() + 2 * self.reply_timeout_s)
            except (DriverError, _DeadlinePassed, _Rebooted) as exc:
                self._note(f"M104 S0 after the failed handshake: {exc or 'no ok in time'}")
            else:
                self._target_c = 0.0
                return "the heater was switched off (M104 S0 acknowledged)"
        with contextlib.suppress(DriverError):
            self._write("M104 S0")
        if self.halt_reason is not None:
            return "the firmware halted, which switches its heater off (M104 S0 sent as well, unacknowledged)"
        if self._dead is not None and self._dead[0] is DeviceReset:
            return "the board reset, which clears its target (M104 S0 sent as well, unacknowledged)"
        return "M104 S0 was sent but not acknowledged: the heater may still be on"

    def _take_capability(self, line: str) -> None:
        if line.startswith("FIRMWARE_NAME:"):
            self.firmware = line
        else:
            key, _, value = line[4:].rpartition(":")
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

        Heating waits with ``M109 S`` (``progress(current, target)`` on every report it prints, as it
        comes, then on every ``M105`` until the reading is within ``heat_window_c``), cooling with ``M104``
        and ``M105`` polling (``progress`` on every poll). A target of 0 turns the heater off and cannot be
        waited for. ``ValueError`` for a target outside 0..``max_target_c``.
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
                self._target_c = float(target_c)
                return
            deadline = time.monotonic() + timeout_s
            try:
                current, _ = self._read_temperature(deadline=deadline)
                if current > target_c + self.cooling_window_c:
                    self._cool(target, target_c, deadline, progress)
                else:
                    self._heat(target, target_c, deadline, progress)
            except _DeadlinePassed:
                current = self.last_temperature_c[0] if self.last_temperature_c else float("nan")
                pending = [x.text for x in self._in_flight]
                if any(_word(text) == "M109" for text in pending):
                    with contextlib.suppress(DriverError):
                        self._send("M108")  # break the firmware's wait; both oks are matched by the next call
                    broken = " (the wait was broken with M108; the target stays set)"
                else:
                    broken = " (the target stays set)"
                verb = "reached" if current <= target_c + self.cooling_window_c else "cooled"
                raise DriverTimeout(
                    f"the nozzle reads {current:.1f} °C, target {target_c:g} °C: not {verb} within {timeout_s:g} s"
                    + broken,
                    self.name,
                ) from None

    def _heat(
        self, target: str, target_c: float, deadline: float, progress: Callable[[float, float], None] | None
    ) -> None:
        self._target_c = float(target_c)  # M109's progress lines may not carry it
        self._command(f"M109 S{target}", deadline=deadline, on_report=progress)
        while True:  # M109's last report comes before the target is reached; some firmware acks M109 at once
            current, _ = self._read_temperature(deadline=deadline, on_report=progress)
            if current >= target_c - self.heat_window_c:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise _DeadlinePassed
            self._note(f"M109 ended at {current:.1f} °C, below {target_c:g} °C: polling M105")
            time.sleep(min(self.poll_interval_s, left))

    def _cool(
        self, target: str, target_c: float, deadline: float, progress: Callable[[float, float], None] | None
    ) -> None:
        self._command(f"M104 S{target}", deadline=deadline)
        self._target_c = float(target_c)
        while True:
            current, reported = self._read_temperature(deadline=deadline)
            if progress is not None:
                progress(current, reported)
            if current <= target_c + self.cooling_window_c:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise _DeadlinePassed
            time.sleep(min(self.poll_interval_s, left))

    def temperature(self) -> tuple[float, float]:
        """(current, target) nozzle temperature in °C, from ``M105``; ``ProtocolError`` if the report does not parse.

        The target is NaN when the firmware's reports carry none and this session set none.
        """
        with self._lock:
            self._require()
            return self._read_temperature()

    def _read_temperature(
        self, deadline: float | None = None, on_report: Callable[[float, float], None] | None = None
    ) -> tuple[float, float]:
        line = self._command("M105", deadline=deadline, on_report=on_report)
        reply = line.ok or ""
        temps = parse_temperatures(reply)
        if temps is not None:
            return self._known(temps)
        if _TEMP_WORD.search(reply):  # a report that does not parse
            raise ProtocolError("the temperature report does not parse", self.name, line.wire, reply)
        if line.reports and not self.ok_before_output:  # printed before a bare ok
            return line.reports[-1]
        # a bare ok first, the report after it (okBeforeCommandOutput, Repetier style)
        if not self.ok_before_output:
            self.ok_before_output = True
            self._note("the firmware sends ok before a command's output: waiting for the report after it")
        return self._await_report(line, deadline, on_report)

    def _await_report(
        self, line: _Line, deadline: float | None, on_report: Callable[[float, float], None] | None
    ) -> tuple[float, float]:
        count = self._report_count
        limit = time.monotonic() + self.reply_timeout_s
        if deadline is not None:
            limit = min(limit, deadline)
        while self._report_count == count:
            if time.monotonic() >= limit:
                if deadline is not None and limit >= deadline:
                    raise _DeadlinePassed
                raise ProtocolError(
                    f"M105 was acknowledged but no temperature report came within {self.reply_timeout_s:g} s",
                    self.name,
                    line.wire,
                    line.ok or "",
                )
            text = self._read_line(limit)
            if text is not None:
                self._handle(text, on_report)
        assert self.last_temperature_c is not None
        return self.last_temperature_c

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
                self._command(f"G1 E{piece} F{rate}")
                self._raise_refusal(piece)
                self.fed_mm_total += float(piece)
                seconds, now = float(piece) / feedrate_mm_s, time.monotonic()
                self._feed_until = max(self._feed_until, now) + seconds
                self._motion_until = max(self._motion_until, now) + seconds * self.motion_time_factor

    def _raise_refusal(self, piece: str | None) -> None:
        """A cold or too long extrusion the firmware reported (with the ok of its move, or after it)."""
        if not self._refusals:
            return
        said = self._refusals.popleft().lower()
        self._refusals.clear()
        what = f"{piece} mm" if piece is not None else "a queued feed"
        if COLD_EXTRUSION in said:
            raise DriverError(self._cold_message(what), self.name)
        raise DriverError(
            f"the firmware refused a single feed of {what} (too long extrusion prevented): its "
            "EXTRUDE_MAXLENGTH (or the M221 flow factor) does not allow it; lower max_feed_chunk_mm "
            f"(now {self.max_feed_chunk_mm:g} mm)",
            self.name,
        )

    def _cold_message(self, what: str) -> str:
        try:
            current, target = self._read_temperature()
            where = f"the nozzle reads {current:.1f} °C (target {target:g} °C)"
        except DriverError as exc:
            where = f"the temperature could not be read ({exc})"
        return (
            f"the firmware refused to feed {what} (cold extrusion prevented): {where}, below its minimum "
            "extrusion temperature (170 °C stock); heat with set_temperature(..., wait=True) first"
        )

    def wait_idle(self, timeout_s: float = 120.0) -> None:
        """Return once everything queued has been fed (``M400``); ``DriverTimeout`` after ``timeout_s``.

        A firmware that is silent while ``M400`` runs is waited for as long as the queued feed should take
        (times ``motion_time_factor``) and ``reply_timeout_s`` more, within ``timeout_s``.
        """
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number, got {timeout_s!r}")
        with self._lock:
            self._require()
            deadline = time.monotonic() + timeout_s
            try:
                self._command("M400", deadline=deadline)
                if self.ok_before_output:  # its ok came before the wait: M105 is answered only after it
                    self._read_temperature(deadline=deadline)
            except _DeadlinePassed:
                left = self._feed_until - time.monotonic()
                queued = f"; about {left:.1f} s of feed still queued by its rate" if left > 0 else ""
                raise DriverTimeout(
                    f"the queued feed did not finish within {timeout_s:g} s (M400 still pending{queued})", self.name
                ) from None
            self._motion_until = self._feed_until = 0.0
            self._raise_refusal(None)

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
        self._motion_until = self._feed_until = 0.0
        if self.halt_reason is not None:  # Marlin's kill() has switched it off; Repetier and Klipper may not
            self._write("M104 S0")
            self._note(f"safe_off: the board halted ({self.halt_reason}); sent M104 S0 unnumbered all the same")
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
            self._target_c = 0.0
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
        self._poll_input(on_report)
        if self._in_flight or self._replay or self._resend_ok_until is not None:
            self._await(deadline=deadline, on_report=on_report)  # replies still owed from an earlier timeout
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
        self._idle_ping = False  # a `wait` from before this line says nothing about it
        self._write(wire)
        return line

    def _retransmit(self, number: int) -> None:
        line = self._history[number]
        line.done, line.ok = False, None
        self._in_flight.append(line)
        self._idle_ping = False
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
        """Read and handle lines until every line sent is acknowledged and nothing is left to resend.

        Raises ``_DeadlinePassed`` at the caller's ``deadline``; without one, a ``DriverTimeout`` at the
        exchange's own. Silence and noise are handled as the module docstring says.
        """
        start = time.monotonic()
        heard_at = start  # the last line of the protocol
        probed_at: float | None = None
        self._noise_bytes, self._noise_sample = 0, ""
        self._idle_ping = False  # a `wait` from before this exchange says nothing about it
        while self._in_flight or self._replay or self._resend_ok_until is not None:
            now = time.monotonic()
            if self._resend_ok_until is not None and now >= self._resend_ok_until:
                self._resend_ok_until = None
                self._note("no ok after the Resend (a 2.0.x build): resending anyway")
            if self._resend_ok_until is None and not self._in_flight and self._replay:
                self._retransmit(self._replay.popleft())  # ping-pong: one line at a time
                continue
            head = self._in_flight[0] if self._in_flight else None
            # a motion command may wait for the queued feed: silence is expected until it should have run
            motion_end = self._motion_until if head is not None and _word(head.text) in MOTION_COMMANDS else 0.0
            limit = deadline
            if limit is None:
                limit = max(start, motion_end) + self.exchange_timeout_s
            if now >= limit:
                if deadline is not None:
                    raise _DeadlinePassed
                raise self._expired(head, limit - start)
            if self._noisy() and now >= heard_at + self.reply_timeout_s:
                raise self._noise_error(head.wire if head else "a Resend", now - heard_at)
            quiet_from = max(heard_at, probed_at or start, motion_end)
            silent = now >= quiet_from + self.reply_timeout_s
            resend_late = self._resend_due is not None and now >= self._resend_due
            if probed_at is None and head is not None and (silent or self._idle_ping or resend_late):
                if self._idle_ping:
                    why = "the board says `wait` (idle)"
                elif resend_late:
                    why = "a line-number or checksum error without a Resend (the line was dropped)"
                else:
                    why = f"nothing within {self.reply_timeout_s:g} s"
                self._idle_ping = False
                self._resend_due = None
                self._note(f"no reply to {head.wire!r} ({why}): probing the link with M105")
                self._send("M105").probe = True
                probed_at = time.monotonic()
                continue
            if silent and probed_at is not None:
                if self._in_flight and all(x.probe for x in self._in_flight) and not self._replay:
                    self._drop_probes("silence")  # its answer acknowledged the line before it
                    continue
                raise self._silence_error(head.wire if head else "a Resend")
            if resend_late:
                self._resend_due = None
            events = [limit, quiet_from + self.reply_timeout_s, heard_at + self.reply_timeout_s]
            events += [t for t in (self._resend_ok_until, self._resend_due) if t is not None]
            text = self._read_line(min((t for t in events if t > now), default=now + READ_SLICE_S))
            if text is not None and self._handle(text, on_report):
                heard_at = time.monotonic()
                self._noise_bytes, self._noise_sample = 0, ""

    def _drop_probes(self, why: str) -> None:
        """Only probes are left in flight and the firmware says nothing more: the answer to the line before them
        was the probe's; no further ok is coming."""
        self._note(f"{why} after the probe's answer: no ok is owed for it any more")
        while self._in_flight and self._in_flight[0].probe:
            self._in_flight.popleft().done = True
            self._stray_probe_oks += 1  # should its ok come after all, it is known by its temperatures

    def _noisy(self) -> bool:
        return self._noise_bytes + len(self._rx) >= NOISE_BYTES

    def _count_noise(self, text: str) -> None:
        self._noise_bytes += len(text)
        if not self._noise_sample:
            self._noise_sample = text[:24]

    def _noise_error(self, request: str, waited_s: float, when: str = "") -> ProtocolError:
        sample = self._noise_sample or bytes(self._rx[:24]).decode("ascii", errors="replace")
        message = (
            f"no Marlin reply at {self.baud} baud on {self.port} within {waited_s:.1f} s{when}, only "
            f"{self._noise_bytes + len(self._rx)} bytes of noise: is the baud rate right?"
        )
        self._note(message)
        return ProtocolError(message, self.name, request, sample)

    def _silence_error(self, request: str) -> DriverError:
        if self._noise_bytes:  # it talks, but nothing it says is the protocol
            return self._noise_error(request, 2 * self.reply_timeout_s, " and to an M105 probe")
        message = (
            f"no reply to {request!r} within {self.reply_timeout_s:g} s, nor to an M105 probe: no Marlin reply at "
            f"{self.baud} baud on {self.port} (stalled, unpowered, the wrong baud rate, or not a Marlin board?)"
        )
        self._note(message)
        return DriverTimeout(message, self.name)

    def _expired(self, head: _Line | None, budget_s: float) -> DriverError:
        last = next((e[2:] for e in reversed(self.log) if e.startswith("< ")), "nothing")
        what = repr(head.wire) if head is not None else "a Resend"
        message = (
            f"no complete reply to {what} within {budget_s:.1f} s (the exchange's deadline), although the board "
            f"keeps sending (last {last!r})"
        )
        self._note(message)
        if self._noise_bytes:
            return ProtocolError(
                message + f"; {self._noise_bytes} bytes of noise: is {self.baud} baud right?",
                self.name,
                head.wire if head else "",
                last,
            )
        return DriverTimeout(message, self.name)

    def _poll_input(self, on_report: Callable[[float, float], None] | None = None) -> None:
        """Handle whatever arrived between exchanges (a reset banner, a halt, auto-reports), without waiting."""
        end = time.monotonic() + READ_SLICE_S  # a flood of input must not keep us here
        while (text := self._read_line(0.0)) is not None:
            self._handle(text, on_report)
            if time.monotonic() >= end:
                break

    def _read_line(self, until: float) -> str | None:
        """The next non-empty line, or None once ``until`` (monotonic) has passed, whatever keeps arriving."""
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
            if time.monotonic() >= until:  # bytes keep coming: return to the caller's deadlines anyway
                return self._take_line()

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
    def _handle(self, text: str, on_report: Callable[[float, float], None] | None) -> bool:
        """Act on one line received; False if it was noise (which does not count as the board answering)."""
        self._record("<", text)
        line = _clean(text)
        head = self._in_flight[0] if self._in_flight else None
        if line == "start":
            self._on_start()
        elif _OK.match(line):
            self._on_ok(line, on_report)
        elif _RESEND.match(line):
            self._on_resend(line)
        elif line.startswith(("Error:", "!!", "fatal:")):
            self._on_error(line, head)
        elif _BUSY.match(line):
            pass  # a keep-alive: it only restarts the reply timeout
        elif line == "wait":  # the firmware is idle: an idle ping, not an answer
            if head is not None and head.probe:
                self._drop_probes("`wait`")
            else:
                self._idle_ping = True  # a line in flight was lost
            return False
        elif line.startswith(("FIRMWARE_NAME:", "Cap:")):
            self._take_capability(line)
            if head is not None:
                head.lines.append(line)
        elif line.startswith("echo:"):
            self._on_echo(line, head)
        elif (temps := parse_temperatures(line)) is not None:
            self._take_report(temps, on_report, head)
        elif (m := _REPETIER_TARGET.match(line)) is not None:
            self._target_c = float(m[1])  # Repetier names the target apart from its reports
        elif line.startswith("//"):  # host comments and actions (Klipper, OctoPrint's virtual printer)
            log.info("%s: %s", self.name, line)
            if head is not None:
                head.lines.append(line)
        elif line and _printable(line):  # other chatter and command output: kept, but no sign of the protocol
            if head is not None:
                head.lines.append(line)
            return False
        else:
            self._count_noise(text)
            return False
        self._heard_any = True
        return True

    def _on_echo(self, line: str, head: _Line | None) -> None:
        log.info("%s: %s", self.name, line)
        lower = line.lower()
        if COLD_EXTRUSION in lower or LONG_EXTRUSION in lower:
            self._refusals.append(line)
        if "M112 Shutdown" in line:
            self._recent_errors.append(line[5:].strip())
        if head is not None:
            head.lines.append(line)

    def _known(self, temps: tuple[float, float | None]) -> tuple[float, float]:
        """A report's (current, target), the target filled in from what this session knows (NaN: nothing)."""
        current, target = temps
        if target is None:
            return current, (self._target_c if self._target_c is not None else math.nan)
        return current, target

    def _take_report(
        self,
        temps: tuple[float, float | None],
        on_report: Callable[[float, float], None] | None,
        line: _Line | None,
    ) -> None:
        if temps[1] is not None:
            self._target_c = temps[1]
        reading = self._known(temps)
        self.last_temperature_c = reading
        self._report_count += 1
        if line is not None:
            line.reports.append(reading)
        if on_report is not None:
            on_report(*reading)

    def _on_ok(self, line: str, on_report: Callable[[float, float], None] | None) -> None:
        temps = parse_temperatures(line)
        if self._resend_ok_until is not None:
            self._resend_ok_until = None  # it acknowledges the rejected transmission, not a command
            if temps is not None:
                self._take_report(temps, None, None)
            return
        if not self._in_flight:
            self._note(f"an ok nobody waited for: {line!r}")
            if temps is not None:
                self._stray_probe_oks = max(0, self._stray_probe_oks - 1)
                self._take_report(temps, None, None)
            return
        head = self._in_flight.popleft()
        if temps is not None and not head.text.startswith("M105"):  # only M105's ok carries temperatures
            probe = next((x for x in self._in_flight if x.text.startswith("M105")), None)
            if probe is not None:  # the M105 probe's answer: the ok of the lines before it was lost
                self._note(f"the ok of {head.wire!r} was lost; the probe answered")
                head.done = True
                while head is not probe:
                    head = self._in_flight.popleft()
                    head.done = True
            elif self._stray_probe_oks:  # the late answer of a probe given up on, not this line's ok
                self._in_flight.appendleft(head)
                self._stray_probe_oks -= 1
                self._note(f"the late answer of a probe given up on: {line!r}")
                self._take_report(temps, None, None)
                return
        head.ok, head.done = line, True
        self._resend_counts.pop(head.number, None)
        if temps is not None:
            self._take_report(temps, on_report, head)

    def _on_resend(self, line: str) -> None:
        rest = re.sub(r"N:|N|:", " ", line[_RESEND.match(line).end() :])  # type: ignore[union-attr]
        m = re.search(r"-?\d+", rest)
        if m is None:
            raise ProtocolError("a Resend without a line number", self.name, self._head_wire(), line)
        self._resend_due = None
        first, newest = int(m[0]), self._next_n - 1
        open_lines = [x.number for x in self._in_flight] + list(self._replay)
        oldest_open = min(open_lines) if open_lines else self._next_n  # the oldest line not acknowledged
        needed = range(max(first, oldest_open), newest + 1)
        if first > newest + 1 or first < 0 or not all(n in self._history for n in needed):
            message = f"the firmware asks for line {first}, which is not in the history (newest {newest})"
            self._dead = (ProtocolError, f"{message}: the session cannot go on; connect() again")
            raise ProtocolError(message, self.name, self._head_wire(), line)
        count = self._resend_counts.get(first, 0) + 1
        self._resend_counts[first] = count
        if count > self.max_resends:
            message = f"line {first} was rejected {count} times in a row: the serial link is too noisy"
            self._dead = (ConnectionLost, f"{message}; connect() again")
            raise ConnectionLost(message, self.name)
        if first < oldest_open:  # it ran already (its ok came): set the firmware's counter instead of rerunning it
            sync = oldest_open - 1
            text = f"M110 N{sync}"
            self._history[sync] = _Line(sync, text, frame(sync, text))
            self._note(f"Resend of line {first}, acknowledged already: resynchronising with {text} under N{sync}")
            first = sync
        self._in_flight = deque(x for x in self._in_flight if x.number < first)
        self._replay = deque(range(first, newest + 1))
        self._resend_ok_until = time.monotonic() + self.resend_ok_grace_s

    def _on_error(self, line: str, head: _Line | None) -> None:
        if line.startswith("Error:"):
            body = line[6:].strip()
        elif line.startswith("!!"):
            body = line[2:].strip()
        else:
            body = line  # Repetier's fatal: keeps its prefix, it is part of what the firmware says
        if _COMM_ERROR.search(body):
            log.info("%s: %s (a Resend follows)", self.name, line)
            self._resend_due = time.monotonic() + self.resend_ok_grace_s
            return
        if not line.startswith("Error:") or _HALT.search(body):
            self._on_halt(body, marlin=line.startswith("Error:"))
        log.warning("%s: firmware error: %s", self.name, line)
        self._recent_errors.append(body)
        if head is not None:
            head.lines.append(line)

    def _on_halt(self, body: str, *, marlin: bool) -> None:
        """kill(): the reason, the rest of a Marlin kill message for the log, then DeviceHalted."""
        if marlin and _KILL_LINE.search(body):
            earlier = [e for e in self._recent_errors if _HALT.search(e)]
            reason = earlier[-1] if earlier else body
        else:
            reason = body
            if marlin:  # the rest of the kill message, for the log
                deadline = time.monotonic() + KILL_TAIL_S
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
        self._resend_due = None
        self._motion_until = self._feed_until = 0.0
        self._note(f"the board halted: {reason}")
        log.error("%s: the board halted: %s", self.name, reason)
        raise DeviceHalted(self._halt_message(reason), self.name)

    @staticmethod
    def _halt_message(reason: str) -> str:
        return (
            f"the board halted: {reason}; it runs nothing more until it is reset (fix the cause, reset the board, "
            "then connect())"
        )

    def _on_start(self) -> None:
        if not self._live:
            raise _Rebooted
        cause = ""
        with contextlib.suppress(DriverError):
            text = self._read_line(time.monotonic() + 0.3)  # the banner's next line names the cause
            if text is not None:
                self._record("<", text)
                cause = f" ({_clean(text).removeprefix('echo:').strip()})"
        message = (
            f"the board reset mid-session{cause}: its target, E mode and line numbers are lost; connect() again "
            "and heat up again"
        )
        self._dead = (DeviceReset, message)
        self._in_flight.clear()
        self._replay.clear()
        self._resend_ok_until = None
        self._resend_due = None
        self._motion_until = self._feed_until = 0.0
        self._target_c = None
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


def _amend(exc: DriverError, note: str) -> DriverError:
    """``exc`` again, its message followed by ``note`` (what became of the heater after a failed connect)."""
    text = str(exc)
    if exc.device:
        text = text.removeprefix(f"{exc.device}: ")
    if isinstance(exc, ProtocolError):
        text = text.removesuffix(f" (request {exc.request!r}, reply {exc.reply!r})")
        return ProtocolError(f"{text}; {note}", exc.device, exc.request, exc.reply)
    return type(exc)(f"{text}; {note}", exc.device)
