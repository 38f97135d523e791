"""An emulator of the extruder board's Marlin firmware on a pseudo-terminal, for tests and dry runs.

The host driver opens :attr:`MarlinEmulator.device` (``/dev/pts/N``) with the real ``serial.Serial`` and
speaks the real wire protocol. It was written from a research note on the protocol (Marlin 2.1.2.x
behaviour, stock Configuration.h values; section numbers below are the note's); no Marlin code was copied.
The protocol as the project's host speaks it, with the firmware variants below, is ``docs/protocols/marlin.md``.

What it reproduces:

- the link (1, 12): a pty pair in raw mode; the slave is closed after set-up, so the emulator sees the host
  open and close the port (``POLLHUP``). With ``banner=True`` (an AVR board) every open is a DTR reset:
  the board boots (``boot_s``, at least 50 ms of wall time so that ``Serial.open()``'s input flush does not
  eat the banner), prints the start banner (6) and loses every byte received while booting. With
  ``banner=False`` (a native-USB board that was already running) opening changes nothing. Closing the port
  never changes anything on the board: a heater with a target keeps heating.
- framing (2): ``\\n`` or ``\\r`` ends a line, empty and comment-only lines get no reply, ``;`` comments are
  dropped as they are read (before the checksum check), characters past the 95th (``MAX_CMD_SIZE`` 96
  with its terminator) are dropped silently, leading spaces are skipped, commands are case-sensitive.
- line numbers and checksums (3) in Marlin's order: a line is numbered only if it starts with ``N``; a line
  containing ``M110`` skips the sequence check; then ``*`` and the XOR checksum; the last ``N`` is taken on
  success, and M110 ``N<n>`` sets it when executed (``N101 M110 N100`` expects ``N101`` next). An error
  prints ``Error:<why>, Last Line: <k>``, discards everything received so far (the RX buffer and what is
  waiting in the pty), prints ``Resend: <k+1>`` and ``ok`` (``ok_after_resend=False`` imitates 2.0.x builds
  without that ``ok``; ``ignore_repeats=True`` silently drops a repeat of ``N == k`` or ``k-1``).
- the 4-slot command queue (5): every complete line available is checked and queued (up to ``BUFSIZE``)
  before the next one executes, so a burst reproduces the note's transcript (the error lines and their
  ``ok`` come before the ``ok`` of a line queued earlier; lines behind the bad one get no answer). While a
  command blocks, nothing is read; bytes keep arriving in an RX buffer of ``rx_buffer_bytes`` (128, AVR)
  and the overflow is lost; ``None`` is a flow-controlled link that loses nothing.
- replies (4, 8): one ``ok`` per command when it is processed (``ADVANCED_OK`` ``ok N<n> P<p> B<b>`` if
  ``advanced_ok``), ``ok T:<cur> /<tgt> @:<pwm>`` for M105, ``echo:busy: processing`` every
  ``busy_interval_s`` while a command blocks (M109, M400, G4, M18/M84, G28, a full planner; M113 changes it),
  M109 progress `` T:.. /.. @:.. W:?`` / ``W:<s>`` each second, M155 auto-reports `` T:.. /.. @:..``,
  ``echo:Unknown command: "<cmd>"`` then ``ok``.
- temperature (8, 10): a first-order hotend (see below), targets clamped to 260 °C, M104 sets and returns,
  M109 ``S`` waits only while heating (returns at once if already at or above the target), ``R`` also
  waits for cooling and gives up when it fails to cool 1.5 °C in 60 s; the wait ends after the
  ``residency_s`` (``TEMP_RESIDENCY_TIME`` 10 s) residency within 1 °C (restarted beyond 3 °C), or, with
  ``residency_s=0``, as soon as the target is reached. M108 (only through the emergency parser) ends it.
- extrusion (8): G0/G1 with modal ``F`` (mm/min, capped at 25 mm/s for E), M82/M83, G90/G91, G92, M220,
  M221, a 16-block planner executing in modelled time; cold extrusion (current reading below
  ``min_extrude_temp_c``) prints ``echo: cold extrusion prevented``, a single move longer than
  ``max_extrude_mm`` (after the M221 flow factor) prints ``echo: too long extrusion prevented``; both
  still ``ok``, the E part is not fed but the logical E position advances. M302 as in the note.
- protections and halts (9, 10): MAXTEMP (reading above 275 °C, always), MINTEMP (below 5 °C while the
  heater has a target), Heating failed (the 40 s / 2 °C watch after a target well above the reading),
  Thermal Runaway (armed once the target is reached; more than 4 °C below it for 40 s); each prints
  ``Error:<what>, system stopped! Heater_ID: 0``, ``echo:<LCD text>``, ``Error:Printer halted. kill()
  called!``. M112 prints ``echo:M112 Shutdown`` and the halt line. Halted, the heater is off, moves are
  abandoned and the board neither reads nor answers until a reset (an injected one, or a reopen of the port
  when ``banner=True``). Without ``emergency_parser`` M112/M108/M410 act when their (unnumbered) line is
  read, so not during a blocking command; with it they act as their bytes arrive (``N12 M112`` too).

Firmware variants (constructor options, see :class:`MarlinEmulator`): ``ok_before_output`` (the ``ok`` before a
command's output and before its wait, as Repetier and OctoPrint's ``okBeforeCommandOutput``), ``report_style``
(reports without a target: ``"marlin1"`` M109 progress lines, ``"repetier"`` everywhere, with ``TargetExtr0:``
lines), ``halt_style`` (Repetier's ``fatal:``, Klipper's ``!!``), ``enforce_baud`` (a USB-serial bridge: the
wrong baud rate garbles both ways), ``busy_interval_s=0`` (silent M400, M109 and full planner),
``ok_after_resend``, ``ignore_repeats``, ``advanced_ok``, ``emergency_parser``.

Faults (:meth:`MarlinEmulator.inject`): ``corrupt``, ``lose``, ``reset``, ``thermal_runaway``, ``mintemp``,
``maxtemp``, ``busy``, ``silence``, ``garbage``, ``flood`` (a stream of random bytes), plus ``heater_failure``
(the heater cartridge dies and the modelled protections catch it), ``thermocouple_open`` (``Error:Temp
measurement error! MAX31855 Fault: (1) >> Open Circuit``, then MAXTEMP) and ``repair`` (ends the physical
faults). See :meth:`~MarlinEmulator.inject`.

Time: the firmware's clock runs ``1 / time_scale`` times faster than the wall clock; heating, moves, dwells,
the busy and report intervals and the protections all live on it. With ``time_scale=0`` that clock stands
still between commands and jumps through every wait: M109, M400, G4 and a full planner finish at once in
wall time with every report and busy line they would have printed. So at 0 a target set with M104 is
reached only through such a wait (or :meth:`~MarlinEmulator.advance`), and queued moves are fed only then.
Fault durations of ``silence`` are wall-clock seconds (they exist to exercise a host's own timeouts).

The hotend: ``dT/dt = P * heat_rate_c_s - (T - ambient_c) / cool_time_constant_s`` with ``P`` in 0..1,
so ``heat_rate_c_s`` is the full-power heating rate at ambient temperature. The controller is an ideal
PID: full power below the target, exactly the holding power at it (``@:`` = ``127 * P``), off above it.

Left out: acceleration and kinematics (a move takes length / feed rate), a bed, more hotends, SD cards,
M0/M1 and host prompts, the old "Stopped"/M999 state, ``\\`` escapes, ``wait`` pings, stepper and hotend
idle timeouts, M110 without N reporting ``Line:`` (2.1.3+), sensor noise; a halted Repetier or Klipper
board is as silent as a halted Marlin.

Run it::

    python -m drivers.emulators.marlin_firmware --time-scale 0.1 -v

It prints ``device /dev/pts/N`` once the pty exists and runs until SIGINT or SIGTERM. In Python::

    with MarlinEmulator(time_scale=0.0) as emu:
        port = serial.Serial(emu.device, 115200, timeout=1.0)  # then wait for "start"
"""

from __future__ import annotations

import argparse
import array
import contextlib
import fcntl
import logging
import math
import os
import random
import re
import select
import sys
import termios
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

from drivers.emulators.harness import open_raw_pty, serve

__all__ = [
    "BUSY_LINE",
    "COLD_EXTRUSION_LINE",
    "FAULTS",
    "GARBAGE",
    "HALT_LINE",
    "LONG_EXTRUSION_LINE",
    "MarlinEmulator",
    "banner_lines",
    "checksum",
    "garble",
    "host_baud",
    "main",
    "numbered",
]

_log = logging.getLogger(__name__)

# -- firmware constants (stock Configuration.h / Configuration_adv.h, note section 16) ---------------------------------
BUFSIZE = 4
MAX_CMD_SIZE = 96  # bytes with the terminator: 95 characters are kept
BLOCK_BUFFER_SIZE = 16
HEATER_MAXTEMP_C = 275.0
HEATER_MINTEMP_C = 5.0
HOTEND_OVERSHOOT_C = 15.0
TEMP_WINDOW_C = 1.0
TEMP_HYSTERESIS_C = 3.0
WATCH_TEMP_PERIOD_S = 40.0
WATCH_TEMP_INCREASE_C = 2.0
THERMAL_PROTECTION_PERIOD_S = 40.0
THERMAL_PROTECTION_HYSTERESIS_C = 4.0
MIN_COOLING_SLOPE_DEG_C = 1.5
MIN_COOLING_SLOPE_TIME_S = 60.0
MAX_FEEDRATE_E_MM_S = 25.0
MAX_FEEDRATE_XYZ_MM_S = 300.0
DEFAULT_FEEDRATE_MM_MIN = 1500.0
STEPS_PER_MM = (80.0, 80.0, 400.0)
MAX31855_TMAX_C = 1024.0
PWM_MAX = 127

# -- emulator constants ------------------------------------------------------------------------------------------------
BOOT_GAP_S = 0.05  # wall seconds at least between the host's open and the banner
MAX_STEP_S = 0.1  # model seconds between two looks at the world while a command waits
MAX_WALL_SLEEP_S = 0.05
WRITE_STALL_S = 2.0  # output is dropped when the host has not read for this long
RAW_LINE_CAP = 4096
EPS = 1e-9

OK = "ok"
HALT_LINE = "Error:Printer halted. kill() called!"
BUSY_LINE = "echo:busy: processing"
COLD_EXTRUSION_LINE = "echo: cold extrusion prevented"
LONG_EXTRUSION_LINE = "echo: too long extrusion prevented"
M112_LINE = "echo:M112 Shutdown"
MAX31855_OPEN_LINE = "Error:Temp measurement error! MAX31855 Fault: (1) >> Open Circuit"
REPETIER_FATAL = (
    "fatal:{reason} - Printer stopped and heaters disabled due to this error. Fix error and restart with M999."
)
KLIPPER_SHUTDOWN = {  # what Klipper says for the halts the model has
    "Thermal Runaway": "Heater extruder not heating at expected rate",
    "Heating failed": "Heater extruder not heating at expected rate",
    "MAXTEMP triggered": "ADC out of range",
    "MINTEMP triggered": "ADC out of range",
    "M112 Shutdown": "Shutdown due to M112 command",
}
KLIPPER_STATE_LINE = "// Klipper state: Shutdown"
REPORT_STYLES = ("marlin", "marlin1", "repetier")
HALT_STYLES = ("marlin", "repetier", "klipper")
GARBAGE = b"\xfe\x00\x91\xff\xc3(\xa0\x7f~\x1b\x8a\xf0\xed\n"
FAULTS = frozenset(
    {"corrupt", "lose", "reset", "thermal_runaway", "mintemp", "maxtemp", "busy", "silence", "garbage", "flood"}
    | {"heater_failure", "thermocouple_open", "repair"}
)
_FAULT_KW: dict[str, dict[str, object]] = {
    "corrupt": {"count": 1},
    "lose": {"count": 1},
    "reset": {"reason": "external"},
    "thermal_runaway": {},
    "mintemp": {"reading_c": -15.0},
    "maxtemp": {"reading_c": 290.0},
    "busy": {"seconds": 6.0},
    "silence": {"seconds": 2.0},
    "garbage": {"data": GARBAGE},
    "flood": {"seconds": 2.0, "bytes_per_s": 11520.0},
    "heater_failure": {},
    "thermocouple_open": {},
    "repair": {},
}
RESET_REASONS = {
    "power": "PowerUp",
    "external": " External Reset",
    "watchdog": " Watchdog Reset",
    "brownout": " Brown out Reset",
    "software": " Software Reset",
}
VERSION = "2.1.2.1"
FIRMWARE_LINE = (
    f"FIRMWARE_NAME:Marlin {VERSION} (cell emulator) SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin"
    " PROTOCOL_VERSION:1.0 MACHINE_TYPE:Cell extruder EXTRUDER_COUNT:1 UUID:cede2a2f-41a2-4748-9b12-c55c62f367ff"
)
_CAPS = (
    "SERIAL_XON_XOFF:0",
    "BINARY_FILE_TRANSFER:0",
    "EEPROM:0",
    "AUTOREPORT_TEMP:1",
    "PROGRESS:0",
    "PRINT_JOB:0",
    "AUTOLEVEL:0",
    "Z_PROBE:0",
    "SOFTWARE_POWER:0",
    "EMERGENCY_PARSER:{ep}",
    "HOST_ACTION_COMMANDS:0",
    "PROMPT_SUPPORT:0",
    "SDCARD:0",
    "AUTOREPORT_SD_STATUS:0",
    "THERMAL_PROTECTION:1",
    "ARCS:0",
)
_CRITICAL = ("M108", "M112", "M410")
_WORD = re.compile(r"([GMT])(\d+)(?:\.(\d+))?")
_PARAM = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))?")
_STRTOL = re.compile(rb"\s*([-+]?\d+)")
_EP_COMMAND = re.compile(rb"\s*(?:N\d+\s*)?(M108|M112|M410)(?!\d)")


def checksum(line: str | bytes) -> int:
    """The XOR of every byte of ``line`` (what goes before the ``*``).

    >>> checksum("N0 M110 N0"), checksum("N1 M105"), checksum("N3 T0")
    (125, 38, 57)
    """
    data = line.encode("latin-1") if isinstance(line, str) else line
    value = 0
    for byte in data:
        value ^= byte
    return value


def numbered(n: int, command: str) -> str:
    """``N<n> <command>*<checksum>`` without the end of line.

    >>> numbered(4, "G92 E0"), numbered(-1, "M110 N-1")
    ('N4 G92 E0*67', 'N-1 M110 N-1*125')
    """
    line = f"N{n} {command}"
    return f"{line}*{checksum(line)}"


def banner_lines(reason: str = "power") -> list[str]:
    """What the board prints after a reset (note section 6); ``reason`` is a key of ``RESET_REASONS``."""
    return [
        "start",
        f"echo:{RESET_REASONS[reason]}",
        f"echo:Marlin {VERSION}",
        "echo: Last Updated: 2023-07-01 | Author: (cell emulator)",
        "echo: Compiled: Jul  1 2023",
        "echo: Free Memory: 2663  PlannerBufferBytes: 1232",
        "echo:Hardcoded Default Settings Loaded",
        "echo:; Steps per unit:",
        "echo:  M92 X80.00 Y80.00 Z400.00 E93.00",
        "echo:; Maximum feedrates (units/s):",
        "echo:  M203 X300.00 Y300.00 Z5.00 E25.00",
    ]


_TCGETS2 = 0x802C542A  # Linux on x86, ARM and RISC-V: struct termios2 with the speeds in hertz


def host_baud(fd: int) -> int | None:
    """The baud rate the host set on the pty whose master is ``fd`` (None when it cannot be read).

    A pty keeps one set of terminal settings, the slave's, and the master's ioctls read them, so the
    board's end sees what ``serial.Serial(..., baudrate)`` asked for, 250000 included.
    """
    buf = array.array("I", [0] * 16)  # struct termios2 is 44 bytes: 4 flags, c_line, 19 c_cc, 2 speeds
    try:
        fcntl.ioctl(fd, _TCGETS2, buf)
        return int(buf[10])  # c_ospeed
    except OSError:
        pass
    try:
        code = termios.tcgetattr(fd)[5]
    except termios.error:
        return None
    rates = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n.startswith("B") and n[1:].isdigit()}
    return rates.get(code)


def garble(data: bytes) -> bytes:
    """``data`` as the other end of a serial line at the wrong baud rate gets it: noise, line ends kept.

    Every byte but ``\\n`` and ``\\r`` becomes a byte with the high bit set (framing errors read as
    garbage), so neither end sees a line it understands.

    >>> garble(b"ok\\n")
    b'\\x96\\x82\\n'
    """
    return bytes(b if b in (10, 13) else 0x80 | ((b * 37 + 11) & 0x7F) for b in data)


def _strtol(data: bytes) -> int:
    """C ``strtol(s, nullptr, 10)``: the leading integer, 0 if there is none."""
    m = _STRTOL.match(data)
    return int(m[1]) if m else 0


class _Stop(Exception):
    """stop() was called."""


class _Reset(Exception):
    """The board resets: whatever it was doing is abandoned."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class _Killed(Exception):
    """kill(): the board halted."""


@dataclass
class _Command:
    text: str  # without the N prefix and the checksum
    line: int | None  # its line number, if numbered


@dataclass
class _Block:
    duration_s: float
    fed_mm: float  # filament this move pushes (0 when its E part was refused)
    e_start: float  # logical E positions
    e_end: float


class MarlinEmulator:
    """A Marlin 2.1.2.x extruder board on a pseudo-terminal (see the module docstring for the behaviour).

    Parameters (all keyword-only; times are the firmware's, i.e. modelled, seconds):

    - ``time_scale``: wall seconds per modelled second (0 = waits are instantaneous).
    - ``ambient_c``, ``heat_rate_c_s``, ``cool_time_constant_s``: the first-order hotend model.
    - ``max_extrude_mm`` (``EXTRUDE_MAXLENGTH``), ``min_extrude_temp_c`` (``EXTRUDE_MINTEMP``, M302 S).
    - ``busy_interval_s`` (``DEFAULT_KEEPALIVE_INTERVAL``, M113 S; 0 = no keep-alives).
    - ``residency_s`` (``TEMP_RESIDENCY_TIME``; 0 = M109 returns as soon as the target is reached).
    - ``boot_s``: boot time after a reset before the banner (at least 50 ms of wall time).
    - ``banner``: True = an AVR board reset by every open of the port; False = a board that keeps running.
    - ``baud``: informational (meaningless on a pty, as over USB-CDC).
    - ``emergency_parser``, ``ok_after_resend``, ``ignore_repeats``, ``advanced_ok``: firmware build variants.
    - ``rx_buffer_bytes``: the RX ring buffer (128 on AVR); ``None`` = a flow-controlled link.
    - ``ok_before_output``: the ``ok`` goes out as a command is taken, before it runs and before its output
      (Repetier, OctoPrint's ``okBeforeCommandOutput``): ``ok`` then `` T:.. /.. @:..`` for M105, and the
      ``ok`` of M109 and M400 before their wait.
    - ``report_style``: ``"marlin"`` (`` T:22.00 /0.00 @:0``), ``"marlin1"`` (M109 progress ``T:150.0 E:0 W:?``
      without the target, as old Marlin and its forks print it), ``"repetier"`` (no target in any report,
      ``TargetExtr0:<t>`` after M104 and M109, M109 progress ``T:150.00 E:0 W:?``).
    - ``halt_style``: how a halt is printed: ``"marlin"`` (``Error:<why>, system stopped!``, the LCD line,
      ``Error:Printer halted. kill() called!``), ``"repetier"`` (``fatal:<why> - Printer stopped and heaters
      disabled...``), ``"klipper"`` (``!! <Klipper's words>``, ``// Klipper state: Shutdown``).
    - ``enforce_baud``: a board behind a USB-serial bridge (FTDI, 16U2): when the host opened the pty at
      another rate than ``baud``, both directions are garbled (:func:`garble`).

    Silent blocking commands (no keep-alives during M400, M109 or a full planner) are ``busy_interval_s=0``.

    State written by the emulator thread, readable at any time: :attr:`hotend_c` (what the sensor reads),
    :attr:`target_c`, :attr:`heater_pwm`, :attr:`e_mm` (logical E position), :attr:`relative_e`,
    :attr:`feed_mm_total` (filament actually fed, survives resets), :attr:`line_number` (last N),
    :attr:`received` (every non-empty raw line the firmware read, after an injected corruption),
    :attr:`executed` (every command executed, without N and checksum), :attr:`sent` (every line written),
    :attr:`halted`, :attr:`halt_reason` (``"Thermal Runaway"``, ``"MAXTEMP triggered"``, ``"MINTEMP
    triggered"``, ``"Heating failed"`` or ``"M112 Shutdown"``), :attr:`connected` (the host has the port
    open), :attr:`boots` (banners printed), :attr:`rx_dropped` (bytes lost to RX overflow) and
    :attr:`garbled_bytes` (bytes garbled by a baud-rate mismatch, both ways).
    """

    def __init__(
        self,
        *,
        time_scale: float = 1.0,
        ambient_c: float = 22.0,
        heat_rate_c_s: float = 8.0,
        cool_time_constant_s: float = 60.0,
        max_extrude_mm: float = 200.0,
        min_extrude_temp_c: float = 170.0,
        busy_interval_s: float = 2.0,
        residency_s: float = 10.0,
        boot_s: float = 1.0,
        banner: bool = True,
        baud: int = 115200,
        emergency_parser: bool = False,
        ok_after_resend: bool = True,
        ignore_repeats: bool = False,
        advanced_ok: bool = False,
        rx_buffer_bytes: int | None = 128,
        ok_before_output: bool = False,
        report_style: str = "marlin",
        halt_style: str = "marlin",
        enforce_baud: bool = False,
    ) -> None:
        _check_settings(
            {
                "time_scale": (time_scale, 0.0),
                "heat_rate_c_s": (heat_rate_c_s, EPS),
                "cool_time_constant_s": (cool_time_constant_s, EPS),
                "max_extrude_mm": (max_extrude_mm, EPS),
                "min_extrude_temp_c": (min_extrude_temp_c, 0.0),
                "busy_interval_s": (busy_interval_s, 0.0),
                "residency_s": (residency_s, 0.0),
                "boot_s": (boot_s, 0.0),
            },
            ambient_c=ambient_c,
            baud=baud,
            rx_buffer_bytes=rx_buffer_bytes,
        )
        if report_style not in REPORT_STYLES:
            raise ValueError(f"report_style must be one of {', '.join(REPORT_STYLES)}, got {report_style!r}")
        if halt_style not in HALT_STYLES:
            raise ValueError(f"halt_style must be one of {', '.join(HALT_STYLES)}, got {halt_style!r}")
        self.time_scale = float(time_scale)
        self.ambient_c = float(ambient_c)
        self.heat_rate_c_s = float(heat_rate_c_s)
        self.cool_time_constant_s = float(cool_time_constant_s)
        self.max_extrude_mm = float(max_extrude_mm)
        self.min_extrude_temp_c = float(min_extrude_temp_c)
        self.busy_interval_s = float(busy_interval_s)
        self.residency_s = float(residency_s)
        self.boot_s = float(boot_s)
        self.banner = banner
        self.baud = baud
        self.emergency_parser = emergency_parser
        self.ok_after_resend = ok_after_resend
        self.ignore_repeats = ignore_repeats
        self.advanced_ok = advanced_ok
        self.rx_buffer_bytes = rx_buffer_bytes
        self.ok_before_output = ok_before_output
        self.report_style = report_style
        self.halt_style = halt_style
        self.enforce_baud = enforce_baud
        self._init_records()
        self._init_thread()
        self._init_world()
        # the board: powered at start() for banner=False, at the first open of the port otherwise
        self._powered = not banner
        self._booting = False
        self._reset_request: str | None = None
        self._defaults()

    def _init_records(self) -> None:
        """What tests read: the wire's records and the board's readings."""
        self.device: str = ""
        self.received: list[str] = []
        self.executed: list[str] = []
        self.sent: list[str] = []
        self.connected = False
        self.boots = 0
        self.rx_dropped = 0
        self.garbled_bytes = 0
        self.feed_mm_total = 0.0
        self.hotend_c = self.ambient_c
        self.heater_pwm = 0

    def _init_thread(self) -> None:
        """The pty, the wake-up pipe and the firmware thread (made by :meth:`start`), the actions queued for it."""
        self._master: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._thread: threading.Thread | None = None
        self._started = False
        self._closed = False
        self._stopping = False
        self._actions: deque[tuple[str, dict, threading.Event | None]] = deque()
        self.error: BaseException | None = None  # what crashed the emulator thread, if anything

    def _init_world(self) -> None:
        """The model clock, the physical nozzle and the faults that survive resets."""
        self._model_t = 0.0  # model seconds (plus wall time / time_scale when time_scale > 0)
        self._wall0 = time.monotonic()
        self._last_update = 0.0
        self._temp_c = self.ambient_c  # physical nozzle temperature
        self._sensor_c: float | None = None  # a faulty sensor's reading
        self._heater_failed = False
        self._tc_open = False
        self._runaway_pending = False
        self._corrupt_left = 0
        self._lose_left = 0
        self._busy_faults: deque[float] = deque()

    # -- lifecycle -----------------------------------------------------------------------------------------------------
    def start(self) -> MarlinEmulator:
        """Open the pty pair (raw mode) and start the firmware thread. Returns self.

        The banner appears a moment after the host opens :attr:`device` (with ``banner=True``), because
        ``Serial.open()`` flushes whatever the port received before.
        """
        if self._started:
            raise RuntimeError("MarlinEmulator.start() called twice")
        self._started = True
        master, self.device = open_raw_pty()
        self._master = master
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._wall0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"marlin-emulator:{self.device}", daemon=True)
        self._thread.start()
        _log.info("Marlin emulator on %s (time scale %g)", self.device, self.time_scale)
        return self

    def stop(self) -> None:
        """Stop the thread and close the pty (a host still holding the port sees a disconnect). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for fd in (self._master, self._wake_r, self._wake_w):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._wake_r = self._wake_w = None

    def __enter__(self) -> MarlinEmulator:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- what tests do -------------------------------------------------------------------------------------------------
    def inject(self, fault: str, **kw: object) -> None:
        """Make the board misbehave; each fault shows on the wire as the note describes.

        - ``corrupt`` (``count=1``): the next ``count`` non-empty lines have one byte (the one before the
          ``*``) altered before they are checked: a numbered line gets ``Error:checksum mismatch`` + Resend;
          an unnumbered one runs corrupted, since nothing checks it.
        - ``lose`` (``count=1``): the next ``count`` lines vanish as if never sent; the following numbered
          line gets ``Error:Line Number is not Last Line Number+1`` + ``Resend`` of the lost one.
        - ``reset`` (``reason="external"``, a key of ``RESET_REASONS``): the board resets at once, aborting
          what it does (no ``ok``); after ``boot_s`` it prints the banner; targets, E position, modes, line
          numbers are back to defaults (the nozzle itself stays as hot as it is).
        - ``thermal_runaway``: the runaway protection fires, at once if the heater has a target, else as
          soon as one is set: ``Error:Thermal Runaway, system stopped! Heater_ID: 0``, ``echo:THERMAL
          RUNAWAY``, the halt line; then silence until a reset.
        - ``heater_failure``: the cartridge stops heating; the modelled protections catch it (Heating failed
          while heating from well below the target, Thermal Runaway once at the target) after their 40 s.
        - ``mintemp`` (``reading_c=-15``): the sensor reads ``reading_c`` (< 5 °C); MINTEMP halts the board
          as soon as the heater has a target (until then M105 shows the reading).
        - ``maxtemp`` (``reading_c=290``): the sensor reads ``reading_c`` (> 275 °C): MAXTEMP halts at once.
        - ``thermocouple_open``: the MAX31855 error line, then the reading forced to its maximum: MAXTEMP.
        - ``repair``: ends the heater and sensor faults above (they are physical and survive resets).
        - ``busy`` (``seconds=6``): the next command first blocks for ``seconds`` of modelled time, with the
          busy keep-alives of any blocking command, then runs and answers normally.
        - ``silence`` (``seconds=2``): the board stalls for ``seconds`` of wall time: no output and no
          processing (received bytes wait in the RX buffer), then it carries on.
        - ``garbage`` (``data=GARBAGE``): line noise on the wire, at once.
        - ``flood`` (``seconds=2``, ``bytes_per_s=11520``): random bytes (newlines among them) for ``seconds`` of
          wall time, as a board on the wrong baud rate or with a broken UART sends; the board is stalled
          meanwhile (received bytes wait in the RX buffer).
        """
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; expected one of {', '.join(sorted(FAULTS))}")
        unknown = set(kw) - set(_FAULT_KW[fault])
        if unknown:
            raise TypeError(f"fault {fault!r} takes no argument {', '.join(sorted(unknown))}")
        args = {**_FAULT_KW[fault], **kw}
        if fault == "reset" and args["reason"] not in RESET_REASONS:
            raise ValueError(f"reset reason must be one of {', '.join(RESET_REASONS)}, got {args['reason']!r}")
        if fault == "mintemp" and not float(args["reading_c"]) < HEATER_MINTEMP_C:
            raise ValueError(f"mintemp reading_c must be below {HEATER_MINTEMP_C:g}")
        if fault == "maxtemp" and not float(args["reading_c"]) > HEATER_MAXTEMP_C:
            raise ValueError(f"maxtemp reading_c must be above {HEATER_MAXTEMP_C:g}")
        self._actions.append((fault, args, None))
        self._wake()

    def advance(self, seconds: float, timeout_s: float = 5.0) -> None:
        """Move the firmware's clock ``seconds`` ahead (for ``time_scale=0``); returns once applied.

        Applied at the firmware's next look at the world (a command that is waiting sees the jump as time
        gone by). Heating, moves and the protections run through it in steps of 0.1 s; periodic lines come at
        most once a step.
        """
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"seconds must be a finite number >= 0, got {seconds!r}")
        done = threading.Event()
        self._actions.append(("advance", {"seconds": float(seconds)}, done))
        self._wake()
        if not done.wait(timeout_s):
            raise TimeoutError(f"the emulator did not advance its clock within {timeout_s} s")

    @property
    def model_time_s(self) -> float:
        """The firmware's clock (modelled seconds since start)."""
        return self._now()

    # -- the firmware's state ------------------------------------------------------------------------------------------
    def _defaults(self) -> None:
        """Everything a reset forgets."""
        self.line_number = 0
        self.target_c = 0.0
        self.e_mm = 0.0
        self.relative_e = False
        self.halted = False
        self.halt_reason: str | None = None
        self._relative_xyz = False
        self._xyz = [0.0, 0.0, 0.0]
        self._feedrate_mm_min = DEFAULT_FEEDRATE_MM_MIN
        self._feed_pct = 100.0
        self._flow_pct = 100.0
        self._allow_cold = False
        self._extrude_min_c = self.min_extrude_temp_c
        self._keepalive_s = self.busy_interval_s
        self._autoreport_s = 0.0
        self._next_autoreport = 0.0
        self._autoreport_paused = False
        self._in_handler = False
        self._in_wait = False
        self._next_busy = 0.0
        self._wait_for_heatup = False
        self._watch_target: float | None = None
        self._watch_next: float | None = None
        self._tr_target = 0.0
        self._tr_state = "inactive"
        self._tr_timer = 0.0
        self._tc_reported = False
        self._queue: deque[_Command] = deque()
        self._ring = bytearray()
        self._line = bytearray()
        self._raw = bytearray()
        self._in_comment = False
        self._ep_line = bytearray()
        self._blocks: deque[_Block] = deque()
        self._block_t0 = 0.0
        self._head_fed = 0.0

    # -- the clock -----------------------------------------------------------------------------------------------------
    def _now(self) -> float:
        if self.time_scale == 0.0:
            return self._model_t
        return self._model_t + (time.monotonic() - self._wall0) / self.time_scale

    # -- the thread ----------------------------------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._main()
        except _Stop:
            pass
        except BaseException as exc:  # pragma: no cover - a bug; keep it visible to tests
            self.error = exc
            _log.exception("the Marlin emulator thread crashed")

    def _main(self) -> None:
        while True:
            try:
                if self._reset_request is not None:
                    self._boot(self._reset_request)
                if not self._powered:
                    self._check_stop()
                    self._io(0.05)
                    self._take_actions()
                    self._update()
                elif self.halted:
                    self._check_stop()
                    self._io(0.05)
                    self._take_actions()
                    self._update()
                else:
                    self._service()
                    self._read_commands()
                    if self._queue:
                        self._execute(self._queue.popleft())
                    elif self.time_scale == 0.0:
                        self._io(0.1)
                    else:
                        self._sleep_step()
            except _Reset as reset:
                self._reset_request = reset.reason
            except _Killed:
                pass

    def _check_stop(self) -> None:
        if self._stopping:
            raise _Stop

    def _wake(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"!")

    def _service(self) -> None:
        """One look at the world: input, injected faults, physics, protections, periodic output."""
        self._check_stop()
        self._io(0.0)
        self._take_actions()
        if self._reset_request is not None:
            raise _Reset(self._reset_request)
        self._update()
        self._thermal_checks()
        self._periodic()

    def _sleep_step(self, events: Iterable[float | None] = ()) -> None:
        """Let modelled time pass up to the next thing that happens (at most ``MAX_STEP_S``)."""
        now = self._now()
        nxt = now + MAX_STEP_S
        for t in (*events, *self._events()):
            if t is not None and t > now + EPS:
                nxt = min(nxt, t)
        if self.time_scale == 0.0:
            self._model_t = nxt
            self._io(0.0)
        else:
            self._io(min((nxt - now) * self.time_scale, MAX_WALL_SLEEP_S))

    def _events(self) -> list[float | None]:
        out: list[float | None] = [self._watch_next]
        if self._in_handler and self._keepalive_s > 0:
            out.append(self._next_busy)
        if self._autoreport_s > 0 and not self._autoreport_paused:
            out.append(self._next_autoreport)
        if self._blocks:
            out.append(self._block_t0 + self._blocks[0].duration_s)
        if self._tr_state == "stable":
            out.append(self._tr_timer)
        return out

    def _wait(self, done: Callable[[], bool], until: float | None = None) -> None:
        """Block inside a command handler until ``done()`` or the model time ``until``."""
        self._in_wait = True
        try:
            while True:
                self._service()
                if done() or (until is not None and self._now() >= until - EPS):
                    return
                self._sleep_step([until])
        finally:
            self._in_wait = False

    def _boot(self, reason: str) -> None:
        """A reset: forget everything, boot, print the banner."""
        self._reset_request = None
        self._powered = True
        self._booting = True
        self._update()
        self._defaults()
        _log.info("board reset (%s)", reason)
        try:
            deadline = time.monotonic() + max(BOOT_GAP_S, self.boot_s * self.time_scale)
            while (left := deadline - time.monotonic()) > 0:
                self._check_stop()
                self._io(min(left, 0.02))  # the bootloader eats what arrives
                self._take_actions()
                self._update()
                if self._reset_request is not None:  # reset again while booting
                    reason, self._reset_request = self._reset_request, None
                    deadline = time.monotonic() + max(BOOT_GAP_S, self.boot_s * self.time_scale)
            if self.time_scale == 0.0:
                self._model_t += self.boot_s
            self._update()
        finally:
            self._booting = False
        self._ring.clear()
        self._last_update = self._now()
        self._next_autoreport = self._now()
        self.boots += 1
        for line in banner_lines(reason):
            self._emit(line)

    # -- I/O -----------------------------------------------------------------------------------------------------------
    def _io(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` (wall) for input or a wake-up, and take in what arrived."""
        master, wake = self._master, self._wake_r
        if master is None or wake is None:
            raise _Stop
        poller = select.poll()
        if not self.connected:
            probe = select.poll()
            probe.register(master, select.POLLIN)
            if any(ev & select.POLLHUP for _, ev in probe.poll(0)):
                poller.register(wake, select.POLLIN)  # nobody has the slave open: only a wake-up is news
                if poller.poll(int(min(timeout_s, 0.005) * 1000)):
                    self._drain_wake()
                return
            self._on_connect()
        poller.register(master, select.POLLIN)
        poller.register(wake, select.POLLIN)
        blocked = self._in_wait or self.halted or self._booting or not self._powered
        if not blocked and self.rx_buffer_bytes is not None and len(self._ring) >= self.rx_buffer_bytes:
            poller.unregister(master)  # the ring is full and the reader will empty it: leave bytes in the pty
        for fd, ev in poller.poll(max(0, math.ceil(timeout_s * 1000))):
            if fd == wake:
                self._drain_wake()
            elif ev & select.POLLIN:
                self._read_master(blocked)
            elif ev & (select.POLLHUP | select.POLLERR):
                self._on_disconnect()

    def _drain_wake(self) -> None:
        with contextlib.suppress(OSError):
            while os.read(self._wake_r, 256):  # type: ignore[arg-type]
                pass

    def _read_master(self, blocked: bool) -> None:
        """Move bytes from the pty into the RX ring (the UART interrupt), all of them when ``blocked``."""
        while True:
            if blocked or self.rx_buffer_bytes is None:
                size = 4096
            else:
                size = self.rx_buffer_bytes - len(self._ring)
                if size <= 0:
                    return
            try:
                data = os.read(self._master, size)  # type: ignore[arg-type]
            except BlockingIOError:
                return
            except OSError:
                self._on_disconnect()
                return
            if not data:
                return
            if self._baud_mismatch():
                data = garble(data)
                self.garbled_bytes += len(data)
            self._receive(data)
            if not blocked:
                return

    def _receive(self, data: bytes) -> None:
        if self._booting or self.halted or not self._powered:
            return  # nobody is listening
        if self.emergency_parser:
            self._emergency_scan(data)
        if self.rx_buffer_bytes is None:
            self._ring += data
            return
        room = max(0, self.rx_buffer_bytes - len(self._ring))
        self._ring += data[:room]
        if len(data) > room:
            self.rx_dropped += len(data) - room
            _log.debug("RX overflow: %d bytes lost", len(data) - room)

    def _drain_master(self) -> None:
        """Discard everything waiting in the pty (the emergency parser still sees it)."""
        if self._master is None:
            return
        while True:
            try:
                data = os.read(self._master, 4096)
            except OSError:
                return
            if not data:
                return
            if self.emergency_parser and not self.halted:
                self._emergency_scan(data)

    def _on_connect(self) -> None:
        self.connected = True
        _log.info("host opened %s", self.device)
        if self.banner:  # DTR resets an AVR board
            self._reset_request = "external" if self._powered else "power"

    def _on_disconnect(self) -> None:
        if self.connected:
            _log.info("host closed %s", self.device)
        self.connected = False

    def _emit(self, line: str) -> None:
        if not self.connected:
            _log.debug("< %s (nobody listening)", line)
            return
        _log.debug("< %s", line)
        self.sent.append(line)
        self._write((line + "\n").encode("latin-1", "replace"))

    def _baud_mismatch(self) -> bool:
        if not self.enforce_baud or self._master is None:
            return False
        rate = host_baud(self._master)
        return rate is not None and rate != self.baud

    def _write(self, data: bytes) -> None:
        if not self.connected or self._master is None:
            return  # nobody is listening: the line is lost
        if self._baud_mismatch():
            data = garble(data)
            self.garbled_bytes += len(data)
        view = memoryview(data)
        stall_since: float | None = None
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
                stall_since = None
            except BlockingIOError:
                now = time.monotonic()
                if stall_since is None:
                    stall_since = now
                elif now - stall_since > WRITE_STALL_S:
                    _log.warning("the host does not read: %d bytes of output dropped", len(view))
                    return
                self._check_stop()
                out = select.poll()
                out.register(self._master, select.POLLOUT)
                out.poll(10)
            except OSError:
                self._on_disconnect()
                return

    # -- injected faults -----------------------------------------------------------------------------------------------
    def _take_actions(self) -> None:
        while self._actions:
            fault, args, done = self._actions.popleft()
            try:
                self._take_action(fault, args)
            finally:
                if done is not None:
                    done.set()

    def _take_action(self, fault: str, args: dict) -> None:
        _log.info("fault %s %s", fault, args)
        if fault == "corrupt":
            self._corrupt_left += int(args["count"])
        elif fault == "lose":
            self._lose_left += int(args["count"])
        elif fault == "reset":
            self._reset_request = str(args["reason"])
        elif fault == "thermal_runaway":
            self._runaway_pending = True
        elif fault == "heater_failure":
            self._heater_failed = True
        elif fault in ("mintemp", "maxtemp"):
            self._sensor_c = float(args["reading_c"])
        elif fault == "thermocouple_open":
            self._tc_open = True
            self._sensor_c = MAX31855_TMAX_C
        elif fault == "repair":
            self._heater_failed = self._tc_open = self._runaway_pending = False
            self._sensor_c = None
        elif fault == "busy":
            self._busy_faults.append(float(args["seconds"]))
        elif fault == "silence":
            self._silence(float(args["seconds"]))
        elif fault == "flood":
            self._flood(float(args["seconds"]), float(args["bytes_per_s"]))  # type: ignore[arg-type]
        elif fault == "garbage":
            data = bytes(args["data"])  # type: ignore[arg-type]
            _log.debug("< %r", data)
            self._write(data)
        elif fault == "advance":
            self._advance(float(args["seconds"]))
        self._update_reading()

    def _silence(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        was_waiting, self._in_wait = self._in_wait, True  # stalled: bytes pile up in the RX buffer
        try:
            while (left := deadline - time.monotonic()) > 0:
                self._check_stop()
                self._io(min(left, 0.02))
        finally:
            self._in_wait = was_waiting

    def _flood(self, seconds: float, bytes_per_s: float) -> None:
        """Random bytes on the wire for ``seconds`` of wall time (newlines among them), the board stalled."""
        rng = random.Random(0xF100D)
        deadline = time.monotonic() + seconds
        was_waiting, self._in_wait = self._in_wait, True
        last = time.monotonic()
        owed = 0.0
        try:
            while (now := time.monotonic()) < deadline:
                self._check_stop()
                owed += (now - last) * bytes_per_s
                last = now
                if not self.connected:
                    owed = 0.0  # nobody listens: nothing piles up
                elif owed >= 1:
                    data = rng.randbytes(int(owed))
                    _log.debug("< %d bytes of noise", len(data))
                    self._write(data)
                    owed -= len(data)
                self._io(min(deadline - now, 0.01))
        finally:
            self._in_wait = was_waiting

    def _advance(self, seconds: float) -> None:
        left = seconds
        while left > EPS:
            step = min(MAX_STEP_S, left)
            self._model_t += step
            left -= step
            self._update()
            if self._powered and not self.halted and not self._booting:
                self._thermal_checks()
                self._periodic()

    # -- physics -------------------------------------------------------------------------------------------------------
    def _update(self) -> None:
        """Bring the hotend and the planner up to now."""
        now = self._now()
        dt = now - self._last_update
        if dt > 0:
            self._last_update = now
            self._heat(dt)
            self._run_planner(now)
        self._update_reading()

    def _update_reading(self) -> None:
        self.hotend_c = self._temp_c if self._sensor_c is None else self._sensor_c
        target, reading = self.target_c, self.hotend_c
        if self.halted or target <= 0:
            self.heater_pwm = 0
        elif reading < target - EPS:
            self.heater_pwm = PWM_MAX
        elif reading <= target + EPS and target > self.ambient_c:
            hold = (target - self.ambient_c) / (self.heat_rate_c_s * self.cool_time_constant_s)
            self.heater_pwm = round(PWM_MAX * min(1.0, hold))
        else:
            self.heater_pwm = 0

    def _heat(self, dt: float) -> None:
        """Integrate the hotend over ``dt`` exactly (piecewise exponentials)."""
        amb, tau = self.ambient_c, self.cool_time_constant_s
        t_full = amb + self.heat_rate_c_s * tau  # where full power would settle
        target = 0.0 if self.halted else self.target_c
        while dt > EPS:
            temp = self._temp_c
            if target <= 0 or self._heater_failed:
                mode = "off"
            elif self._sensor_c is not None:  # the controller acts on a wrong reading
                mode = "full" if self._sensor_c < target else "off"
            elif temp < target - EPS:
                mode = "heat"
            elif temp <= target + EPS and target >= amb:
                mode = "hold"
            else:
                mode = "cool"
            if mode == "hold":
                self._temp_c = target
                return
            if mode == "heat" and t_full > target:
                t_reach = tau * math.log((t_full - temp) / (t_full - target))
                if t_reach <= dt:
                    self._temp_c = target
                    dt -= t_reach
                    continue
            if mode == "cool" and target > amb:
                t_reach = tau * math.log((temp - amb) / (target - amb))
                if t_reach <= dt:
                    self._temp_c = target
                    dt -= t_reach
                    continue
            settle = t_full if mode in ("heat", "full") else amb
            self._temp_c = settle + (temp - settle) * math.exp(-dt / tau)
            return

    def _run_planner(self, now: float) -> None:
        while self._blocks:
            block = self._blocks[0]
            end = self._block_t0 + block.duration_s
            if now >= end - EPS:
                self.feed_mm_total += block.fed_mm - self._head_fed
                self._head_fed = 0.0
                self._block_t0 = end
                self._blocks.popleft()
            else:
                fed = block.fed_mm * max(0.0, (now - self._block_t0) / block.duration_s)
                self.feed_mm_total += fed - self._head_fed
                self._head_fed = fed
                return

    def _quickstop(self) -> None:
        """M410: abandon the planned moves; the position becomes where the extruder is."""
        self._update()
        if self._blocks:
            head = self._blocks[0]
            frac = min(1.0, max(0.0, (self._now() - self._block_t0) / head.duration_s))
            self.e_mm = head.e_start + (head.e_end - head.e_start) * frac
        self._blocks.clear()
        self._head_fed = 0.0

    # -- protections ---------------------------------------------------------------------------------------------------
    def _thermal_checks(self) -> None:
        now, reading, target = self._now(), self.hotend_c, self.target_c
        if self._tc_open and not self._tc_reported:
            self._tc_reported = True
            self._emit(MAX31855_OPEN_LINE)
        if reading > HEATER_MAXTEMP_C:
            self._kill("MAXTEMP triggered", "Err: MAXTEMP")
        if reading < HEATER_MINTEMP_C and target > 0:
            self._kill("MINTEMP triggered", "Err: MINTEMP")
        if self._runaway_pending and target > 0:
            self._runaway_pending = False
            self._kill("Thermal Runaway", "THERMAL RUNAWAY")
        if self._watch_next is not None and now >= self._watch_next - EPS:
            if self._watch_target is not None and reading < self._watch_target:
                self._kill("Heating failed", "Heating Failed")
            self._start_watching()
        if target != self._tr_target:
            self._tr_target = target
            self._tr_state = "first_heating" if target > 0 else "inactive"
        if self._tr_state == "first_heating" and reading >= target:
            self._tr_state = "stable"
            self._tr_timer = now + THERMAL_PROTECTION_PERIOD_S
        if self._tr_state == "stable":
            if reading >= target - THERMAL_PROTECTION_HYSTERESIS_C:
                self._tr_timer = now + THERMAL_PROTECTION_PERIOD_S
            elif now >= self._tr_timer - EPS:
                self._kill("Thermal Runaway", "THERMAL RUNAWAY")

    def _start_watching(self) -> None:
        """The heating watch: armed when the target is well above the reading."""
        if self.target_c > 0 and self.hotend_c < self.target_c - (WATCH_TEMP_INCREASE_C + TEMP_HYSTERESIS_C + 1):
            self._watch_target = self.hotend_c + WATCH_TEMP_INCREASE_C
            self._watch_next = self._now() + WATCH_TEMP_PERIOD_S
        else:
            self._watch_target = self._watch_next = None

    def _kill(self, reason: str, lcd: str | None = None) -> None:
        """kill(): heater off, moves abandoned, the reason and the halt line printed, then nothing."""
        self._update()
        self.halted = True
        self.halt_reason = reason
        self.target_c = 0.0
        self._blocks.clear()
        self._head_fed = 0.0
        self._queue.clear()
        self._ring.clear()
        self._line.clear()
        self._raw.clear()
        self._in_comment = False
        self._in_handler = self._in_wait = False
        self._watch_next = self._watch_target = None
        self._update_reading()
        _log.warning("board halted: %s", reason)
        if self.halt_style == "repetier":
            self._emit(REPETIER_FATAL.format(reason=reason))
        elif self.halt_style == "klipper":
            self._emit(f"!! {KLIPPER_SHUTDOWN.get(reason, reason)}")
            self._emit(KLIPPER_STATE_LINE)
        else:
            if lcd is None:
                self._emit(M112_LINE)
            else:
                self._emit(f"Error:{reason}, system stopped! Heater_ID: 0")
                self._emit(f"echo:{lcd}")
            self._emit(HALT_LINE)
        raise _Killed

    def _periodic(self) -> None:
        now = self._now()
        if self._autoreport_s > 0 and not self._autoreport_paused and now >= self._next_autoreport - EPS:
            self._next_autoreport = now + self._autoreport_s
            self._emit(" " + self._temps())
        if self._in_handler and self._keepalive_s > 0 and now >= self._next_busy - EPS:
            self._next_busy = now + self._keepalive_s
            self._emit(BUSY_LINE)

    def _temps(self) -> str:
        if self.report_style == "repetier":
            return f"T:{self.hotend_c:.2f} @:{self.heater_pwm}"
        return f"T:{self.hotend_c:.2f} /{self.target_c:.2f} @:{self.heater_pwm}"

    # -- the serial reader (queue.cpp) ---------------------------------------------------------------------------------
    def _read_commands(self) -> None:
        """Read complete lines from the RX ring into the command queue while it has room."""
        while len(self._queue) < BUFSIZE and self._ring:
            ends = [i for i in (self._ring.find(b"\n"), self._ring.find(b"\r")) if i >= 0]
            if not ends:
                self._take_chars(bytes(self._ring))
                self._ring.clear()
                return
            end = min(ends)
            chunk = bytes(self._ring[:end])
            del self._ring[: end + 1]
            self._take_chars(chunk)
            self._end_of_line()

    def _take_chars(self, chunk: bytes) -> None:
        if len(self._raw) < RAW_LINE_CAP:
            self._raw += chunk[: RAW_LINE_CAP - len(self._raw)]
        if self._in_comment:
            return
        semicolon = chunk.find(b";")
        if semicolon >= 0:
            self._in_comment = True
            chunk = chunk[:semicolon]
        room = MAX_CMD_SIZE - 1 - len(self._line)
        self._line += chunk[: max(0, room)]

    def _end_of_line(self) -> None:
        raw, line = self._raw, self._line
        self._raw, self._line, self._in_comment = bytearray(), bytearray(), False
        if not line.strip(b" "):
            if raw:
                self.received.append(raw.decode("latin-1"))
            return  # empty or comment-only: ignored, no ok
        if self._lose_left > 0:
            self._lose_left -= 1
            _log.debug("> %r (lost: fault)", bytes(raw))
            return
        if self._corrupt_left > 0:
            self._corrupt_left -= 1
            index = _corrupt(line)
            raw[index] = line[index]
        self.received.append(raw.decode("latin-1"))
        _log.debug("> %s", raw.decode("latin-1"))
        command = bytes(line).lstrip(b" ")
        number: int | None = None
        if command.startswith(b"N"):
            number = _strtol(command[1:])
            is_m110 = b"M110" in command
            if self.ignore_repeats and not is_m110 and number in (self.line_number, self.line_number - 1):
                _log.debug("repeat of line %d dropped", number)
                return
            if number != self.line_number + 1 and not is_m110:
                self._line_error("Line Number is not Last Line Number+1")
                return
            star = command.rfind(b"*")
            if star < 0:
                self._line_error("No Checksum with line number")
                return
            if _strtol(command[star + 1 :]) != checksum(command[:star]):
                self._line_error("checksum mismatch")
                return
            self.line_number = number
        elif not self.emergency_parser and command[:4] in (c.encode() for c in _CRITICAL):
            self._critical(command[:4].decode())  # acted on as it is read (note section 9)
        body = command
        if number is not None:
            body = re.sub(rb"^N[-+]?\d*\s*", b"", body)
        star = body.find(b"*")
        if star >= 0:
            body = body[:star]
        self._queue.append(_Command(body.decode("latin-1").rstrip(), number))

    def _line_error(self, why: str) -> None:
        self._emit(f"Error:{why}, Last Line: {self.line_number}")
        self._ring.clear()
        self._raw, self._line, self._in_comment = bytearray(), bytearray(), False
        self._drain_master()
        self._emit(f"Resend: {self.line_number + 1}")
        if self.ok_after_resend:
            self._emit(self._ok_line(None, executing=False))

    def _ok_line(self, command: _Command | None, executing: bool = True) -> str:
        if not self.advanced_ok:
            return OK
        n = f" N{command.line}" if command is not None and command.line is not None else ""
        free_blocks = BLOCK_BUFFER_SIZE - len(self._blocks)
        free_slots = BUFSIZE - len(self._queue) - (1 if executing else 0)
        return f"{OK}{n} P{free_blocks} B{free_slots}"

    def _critical(self, word: str) -> None:
        if word == "M112":
            self._kill("M112 Shutdown")
        elif word == "M108":
            self._wait_for_heatup = False
        elif word == "M410":
            self._quickstop()

    def _emergency_scan(self, data: bytes) -> None:
        """EMERGENCY_PARSER: M108, M112 and M410 act as soon as their line ends, even while a command blocks."""
        for byte in data:
            if byte in (10, 13):
                m = _EP_COMMAND.match(bytes(self._ep_line))
                self._ep_line.clear()
                if m and self._powered and not self.halted and not self._booting:
                    self._critical(m[1].decode())
            elif len(self._ep_line) < 32:
                self._ep_line.append(byte)

    # -- execution -----------------------------------------------------------------------------------------------------
    def _execute(self, command: _Command) -> None:
        self.executed.append(command.text)
        if self.ok_before_output:
            self._emit(self._ok_line(command))  # taken: acknowledged before it runs
        self._in_handler = True
        self._next_busy = self._now() + self._keepalive_s
        try:
            if self._busy_faults:
                seconds = self._busy_faults.popleft()
                end = self._now() + seconds
                self._wait(lambda: False, until=end)
            reply = self._dispatch(command.text)
        finally:
            self._in_handler = False
        if self.ok_before_output:
            if reply is not None:
                self._emit(reply.removeprefix(OK))  # the report, after the ok
        else:
            self._emit(reply if reply is not None else self._ok_line(command))

    def _dispatch(self, text: str) -> str | None:
        """Run one command; returns the line that replaces the plain ``ok``, if any."""
        m = _WORD.match(text)
        if not m:
            return self._unknown(text)
        letter, code = m[1], int(m[2])
        params: dict[str, float | None] = {}
        for p in _PARAM.finditer(text, m.end()):
            params[p[1]] = float(p[2]) if p[2] is not None else None
        if letter == "T":
            if code != 0:
                self._emit(f"echo:T{code} Invalid extruder")
            return None
        handler = getattr(self, f"_{letter.lower()}{code}", None)
        if handler is None or m[3] is not None:
            return self._unknown(text)
        return handler(params)

    def _unknown(self, text: str) -> None:
        self._emit(f'echo:Unknown command: "{text}"')

    def _bad_extruder(self, code: int, params: dict[str, float | None]) -> bool:
        tool = params.get("T")
        if tool is not None and int(tool) != 0:
            self._emit(f"echo:M{code} Invalid extruder {int(tool)}")
            return True
        return False

    def _sync(self) -> None:
        """planner.synchronize(): wait until every queued move has run."""
        self._wait(lambda: not self._blocks)

    # G-codes
    def _g0(self, p: dict[str, float | None]) -> None:
        return self._g1(p)

    def _g1(self, p: dict[str, float | None]) -> None:
        feed = p.get("F")
        if feed is not None and feed > 0:
            self._feedrate_mm_min = feed
        xyz = list(self._xyz)
        for i, axis in enumerate("XYZ"):
            value = p.get(axis)
            if value is not None:
                xyz[i] = value + (self._xyz[i] if self._relative_xyz else 0.0)
        e_end = self.e_mm
        value = p.get("E")
        if value is not None:
            e_end = value + (self.e_mm if self.relative_e else 0.0)
        self._plan(xyz, e_end)

    def _plan(self, xyz: list[float], e_end: float) -> None:
        if len(self._blocks) >= BLOCK_BUFFER_SIZE:
            self._wait(lambda: len(self._blocks) < BLOCK_BUFFER_SIZE)
        de = e_end - self.e_mm
        fed = de * self._flow_pct / 100.0
        if de != 0:
            if not self._allow_cold and self.hotend_c < self._extrude_min_c:
                self._emit(COLD_EXTRUSION_LINE)
                fed = 0.0
            elif abs(fed) > self.max_extrude_mm:
                self._emit(LONG_EXTRUSION_LINE)
                fed = 0.0
        distance = math.dist(xyz, self._xyz)
        e_start = self.e_mm
        self._xyz = xyz
        self.e_mm = e_end  # the logical position advances even when the E part was refused
        speed = max(1e-3, self._feedrate_mm_min / 60.0 * self._feed_pct / 100.0)
        if distance > 0:
            duration = distance / min(speed, MAX_FEEDRATE_XYZ_MM_S)
            duration = max(duration, abs(fed) / MAX_FEEDRATE_E_MM_S)
        elif fed != 0:
            duration = abs(fed) / min(speed, MAX_FEEDRATE_E_MM_S)  # an E-only move: F is the filament speed
        else:
            return
        self._update()
        if not self._blocks:
            self._block_t0 = self._now()
            self._head_fed = 0.0
        self._blocks.append(_Block(duration, fed, e_start, e_end))

    def _g4(self, p: dict[str, float | None]) -> None:
        self._sync()
        seconds = 0.0
        if p.get("P") is not None:
            seconds = p["P"] / 1000.0  # type: ignore[operator]
        if p.get("S") is not None:
            seconds = p["S"]  # type: ignore[assignment]
        self._wait(lambda: False, until=self._now() + max(0.0, seconds))

    def _g28(self, p: dict[str, float | None]) -> None:
        self._sync()
        self._xyz = [0.0, 0.0, 0.0]

    def _g90(self, p: dict[str, float | None]) -> None:
        self._relative_xyz = self.relative_e = False

    def _g91(self, p: dict[str, float | None]) -> None:
        self._relative_xyz = self.relative_e = True

    def _g92(self, p: dict[str, float | None]) -> None:
        for i, axis in enumerate("XYZ"):
            if p.get(axis) is not None:
                self._xyz[i] = p[axis]  # type: ignore[assignment]
        if p.get("E") is not None:
            self.e_mm = p["E"]  # type: ignore[assignment]

    # M-codes
    def _m17(self, p: dict[str, float | None]) -> None:
        return None

    def _m18(self, p: dict[str, float | None]) -> None:
        if "S" not in p:  # S only sets the idle timeout; otherwise wait for the moves, then disable
            self._sync()

    _m84 = _m18

    def _m82(self, p: dict[str, float | None]) -> None:
        self.relative_e = False

    def _m83(self, p: dict[str, float | None]) -> None:
        self.relative_e = True

    def _set_target(self, celsius: float) -> None:
        self.target_c = min(max(0.0, celsius), HEATER_MAXTEMP_C - HOTEND_OVERSHOOT_C)
        self._update_reading()
        self._start_watching()

    def _m104(self, p: dict[str, float | None]) -> None:
        if self._bad_extruder(104, p):
            return
        if p.get("S") is not None:
            self._set_target(p["S"])  # type: ignore[arg-type]
            self._announce_target()

    def _announce_target(self) -> None:
        if self.report_style == "repetier":
            self._emit(f"TargetExtr0:{self.target_c:g}")

    def _m105(self, p: dict[str, float | None]) -> str | None:
        if self._bad_extruder(105, p):
            return None
        self._update()
        return f"{OK} {self._temps()}"

    def _m106(self, p: dict[str, float | None]) -> None:
        return None

    _m107 = _m106
    _m111 = _m106
    _m117 = _m106
    _m999 = _m106

    def _m108(self, p: dict[str, float | None]) -> None:
        self._wait_for_heatup = False

    def _m109(self, p: dict[str, float | None]) -> None:
        if self._bad_extruder(109, p):
            return
        no_wait_for_cooling = p.get("S") is not None
        value = p.get("S") if no_wait_for_cooling else p.get("R")
        if value is None:
            return
        self._set_target(value)
        self._announce_target()
        if no_wait_for_cooling and not self.target_c > self.hotend_c:
            return  # already there or hotter: M109 S does not wait for cooling
        self._wait_for_hotend()

    def _wait_for_hotend(self) -> None:
        target = self.target_c
        wants_to_cool = self.hotend_c > target
        residency_start: float | None = None
        next_report = self._now()
        old_temp = 9999.0
        next_cool_check: float | None = None
        self._wait_for_heatup = True
        self._autoreport_paused = True  # M109 prints its own report every second
        self._in_wait = True
        try:
            while True:
                self._update()
                now = self._now()
                if now >= next_report - EPS:
                    next_report = now + 1.0
                    line = self._progress_line()
                    if self.residency_s > 0:
                        if residency_start is None:
                            line += " W:?"
                        else:
                            left_ms = round(self.residency_s * 1000) - int((now - residency_start) * 1000)
                            line += f" W:{max(0, left_ms) // 1000}"
                    self._emit(line)
                self._service()
                temp = self.hotend_c
                if self.residency_s > 0:
                    diff = abs(target - temp)
                    if residency_start is None:
                        if diff < TEMP_WINDOW_C:
                            residency_start = now
                    elif diff > TEMP_HYSTERESIS_C:
                        residency_start = now
                if wants_to_cool and (next_cool_check is None or now >= next_cool_check - EPS):
                    if old_temp - temp < MIN_COOLING_SLOPE_DEG_C:
                        return  # failed to cool fast enough: give up
                    next_cool_check = now + MIN_COOLING_SLOPE_TIME_S
                    old_temp = temp
                if not self._wait_for_heatup:
                    return  # M108
                residency_end = None
                if self.residency_s > 0:
                    if residency_start is not None:
                        residency_end = residency_start + self.residency_s
                        if now >= residency_end - EPS:
                            return
                elif (temp <= target) if wants_to_cool else (temp >= target):
                    return
                self._sleep_step([next_report, residency_end, next_cool_check])
        finally:
            self._in_wait = False
            self._autoreport_paused = False
            self._wait_for_heatup = False

    def _progress_line(self) -> str:
        """M109's report of each second, before its ``W:`` part."""
        if self.report_style == "marlin1":
            return f"T:{self.hotend_c:.1f} E:0"
        if self.report_style == "repetier":
            return f"T:{self.hotend_c:.2f} E:0"
        return " " + self._temps()

    def _m110(self, p: dict[str, float | None]) -> None:
        if p.get("N") is not None:
            self.line_number = int(p["N"])  # type: ignore[arg-type]

    def _m112(self, p: dict[str, float | None]) -> None:
        self._kill("M112 Shutdown")

    def _m113(self, p: dict[str, float | None]) -> None:
        if p.get("S") is not None:
            self._keepalive_s = min(60.0, max(0.0, p["S"]))  # type: ignore[type-var]
        else:
            self._emit(f"echo:M113 S{self._keepalive_s:g}")

    def _m114(self, p: dict[str, float | None]) -> None:
        x, y, z = self._xyz
        counts = " ".join(f"{a}:{round(v * s)}" for a, v, s in zip("XYZ", self._xyz, STEPS_PER_MM, strict=True))
        self._emit(f"X:{x:.2f} Y:{y:.2f} Z:{z:.2f} E:{self.e_mm:.2f} Count {counts}")

    def _m115(self, p: dict[str, float | None]) -> None:
        self._emit(FIRMWARE_LINE)
        for cap in _CAPS:
            self._emit("Cap:" + cap.format(ep=int(self.emergency_parser)))

    def _m155(self, p: dict[str, float | None]) -> None:
        if p.get("S") is not None:
            self._autoreport_s = min(60.0, max(0.0, p["S"]))  # type: ignore[type-var]
            self._next_autoreport = self._now() + self._autoreport_s

    def _m220(self, p: dict[str, float | None]) -> None:
        if p.get("S") is not None:
            self._feed_pct = max(1.0, p["S"])  # type: ignore[type-var]

    def _m221(self, p: dict[str, float | None]) -> None:
        if self._bad_extruder(221, p):
            return
        if p.get("S") is not None:
            self._flow_pct = max(0.0, p["S"])  # type: ignore[type-var]

    def _m302(self, p: dict[str, float | None]) -> None:
        seen_s, seen_p = p.get("S") is not None, "P" in p
        if seen_s:
            self._extrude_min_c = p["S"]  # type: ignore[assignment]
            self._allow_cold = self._extrude_min_c == 0
        if seen_p:
            self._allow_cold = self._extrude_min_c == 0 or p["P"] is None or bool(p["P"])
        if not seen_s and not seen_p:
            state = "en" if self._allow_cold else "dis"
            self._emit(f"echo:Cold extrudes are {state}abled (min temp {self._extrude_min_c:g}C)")

    def _m400(self, p: dict[str, float | None]) -> None:
        self._sync()

    def _m410(self, p: dict[str, float | None]) -> None:
        if not self.emergency_parser:
            self._quickstop()


def _check_settings(
    numbers: dict[str, tuple[float, float]], *, ambient_c: float, baud: int, rx_buffer_bytes: int | None
) -> None:
    """Refuse settings the model cannot run with: ``numbers`` maps a name to (its value, the lowest allowed)."""
    for name, (value, low) in numbers.items():
        if not math.isfinite(value) or value < low:
            raise ValueError(f"{name} must be a finite number >= {low:g}, got {value!r}")
    if not math.isfinite(ambient_c) or not -40.0 <= ambient_c <= 60.0:
        raise ValueError(f"ambient_c must lie in [-40, 60] degC, got {ambient_c!r}")
    if baud <= 0:
        raise ValueError(f"baud must be positive, got {baud!r}")
    if rx_buffer_bytes is not None and rx_buffer_bytes < MAX_CMD_SIZE:
        raise ValueError(f"rx_buffer_bytes must be None or >= {MAX_CMD_SIZE}, got {rx_buffer_bytes!r}")


def _corrupt(line: bytearray) -> int:
    """Alter one byte of ``line`` in place (the one before the ``*``, or the last); returns its index."""
    star = line.rfind(b"*")
    index = star - 1 if star > 0 else len(line) - 1
    for mask in (1, 2, 4, 8, 16, 64):
        value = line[index] ^ mask
        if 0x20 < value < 0x7F and value not in b"*;N":
            line[index] = value
            break
    return index


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers.emulators.marlin_firmware``: serve until SIGINT or SIGTERM; 0 on a clean stop."""
    return serve(
        argv,
        prog="python -m drivers.emulators.marlin_firmware",
        description="Emulator of the extruder board's Marlin firmware on a pseudo-terminal.",
        verbose_help="log every line received and sent to stderr",
        add_arguments=_add_arguments,
        start=_start,
        describe=lambda served, args: f"device {served.emulator.device}",
    )


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--time-scale", type=float, default=1.0, help="wall seconds per firmware second (0 = instant)")
    parser.add_argument("--no-banner", action="store_true", help="a board that does not reset when the port opens")
    parser.add_argument("--emergency-parser", action="store_true", help="build with EMERGENCY_PARSER")
    parser.add_argument("--ok-before-output", action="store_true", help="ok before a command's output (Repetier)")
    parser.add_argument("--report-style", choices=REPORT_STYLES, default="marlin", help="temperature report format")
    parser.add_argument("--halt-style", choices=HALT_STYLES, default="marlin", help="how a halt is printed")
    parser.add_argument("--baud", type=int, default=115200, help="the board's baud rate (with --enforce-baud)")
    parser.add_argument("--enforce-baud", action="store_true", help="garble both ways when the host's rate differs")
    parser.add_argument("--link", help="also make this symlink to the pty (removed on exit)")


@dataclass
class _Served:
    """The started emulator and the symlink made to its pty (``--link``), both undone by :meth:`stop`."""

    emulator: MarlinEmulator
    link: str | None

    def stop(self) -> None:
        self.emulator.stop()
        link, device = self.link, self.emulator.device
        if link and os.path.islink(link) and os.readlink(link) == device:
            os.unlink(link)


def _start(args: argparse.Namespace) -> _Served:
    emulator = MarlinEmulator(
        time_scale=args.time_scale,
        banner=not args.no_banner,
        emergency_parser=args.emergency_parser,
        ok_before_output=args.ok_before_output,
        report_style=args.report_style,
        halt_style=args.halt_style,
        baud=args.baud,
        enforce_baud=args.enforce_baud,
    ).start()
    served = _Served(emulator, args.link)
    if args.link:
        try:
            os.symlink(emulator.device, args.link)
        except OSError:
            served.stop()
            raise
    return served


if __name__ == "__main__":
    sys.exit(main())
