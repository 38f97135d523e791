"""OctoPrint's virtual printer on a pseudo-terminal: a third-party Marlin emulation for the extruder's tests.

OctoPrint's ``VirtualPrinter`` (``octoprint.plugins.virtual_printer.virtual``, the Marlin emulation its own
serial layer is developed against) is a Python object with ``write()`` and ``readline()``, normally handed
to OctoPrint in place of a ``serial.Serial``. :class:`VirtualPrinterPty` puts it, unmodified, behind a pty
pair, so that :class:`drivers.marlin.MarlinExtruder` opens a real device path with the real pyserial and
speaks to it exactly as to a board:

- the printer is built with OctoPrint's own settings machinery (a ``Settings`` in a folder of the test's, a
  ``PluginSettings`` of the plugin's defaults with the test's overrides, under a key of its own per
  printer), when the host first opens the port: its reset lines (``start``...) are the boot banner;
- with ``reset_on_open`` (an AVR board), every later open resets it through its own ``!!DEBUG:reset``;
- host to printer: whole lines, written as the printer's 64-byte RX queue takes them; printer to host:
  every ``readline()``, with the end of line the printer leaves off added;
- :meth:`VirtualPrinterPty.debug` sends one of its ``!!DEBUG:`` commands (``trigger_resend_lineno``,
  ``go_awol``, ``drop_connection``...) between two of the host's lines, as OctoPrint's terminal would;
- ``drop_connection`` (the printer's read and write then raise) closes the pty, as an unplugged board;
- :meth:`VirtualPrinterPty.flood` puts random bytes on the wire; with ``baud`` set, a host that opened the
  port at another rate gets (and sends) garbage both ways, as through a USB-serial bridge.

Its threads are made daemons (they are started from the bridge's daemon thread): a printer stuck in one of
its waits cannot keep the test process alive. :attr:`VirtualPrinterPty.printer` is the ``VirtualPrinter``
itself, for its public state (``temp``, ``targetTemp``, ``lastN``).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import random
import select
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from octoprint.plugin import PluginSettings, plugin_manager
from octoprint.plugins.virtual_printer import VirtualPrinterPlugin
from octoprint.plugins.virtual_printer.virtual import VirtualPrinter
from octoprint.settings import Settings
from serial import SerialTimeoutException

from drivers.emulators.harness import open_raw_pty
from drivers.emulators.marlin_firmware import garble, host_baud

BOOT_GAP_S = 0.05  # after the host's open, before the banner (pyserial's open flushes what came before)
WRITE_TIMEOUT_S = 0.1  # the printer's RX queue full for this long: try again later
WRITE_STALL_S = 2.0  # the host has not read for this long: output is dropped
_keys = itertools.count(1)
_manager_lock = threading.Lock()


def _plugin_manager() -> None:
    """The printer asks OctoPrint's plugin manager for hooks when it is built: one, with no plugins loaded."""
    with _manager_lock:
        try:
            plugin_manager()
        except ValueError:
            plugin_manager(init=True, plugin_folders=[], plugin_entry_points=[], plugin_disabled_list=[])


class VirtualPrinterPty:
    """OctoPrint's ``VirtualPrinter`` behind :attr:`device` (``/dev/pts/N``); a context manager.

    ``folder`` holds OctoPrint's settings, the printer's virtual SD card and EEPROM file; ``settings``
    override the plugin's defaults (``okBeforeCommandOutput=True``, ``numExtruders=2``, ...), ``read_timeout_s``
    is what OctoPrint would pass as its serial read timeout (how long ``readline()`` blocks, and the slice in
    which the printer sleeps through long moves).
    """

    def __init__(
        self,
        folder: Path,
        *,
        reset_on_open: bool = True,
        baud: int | None = None,
        read_timeout_s: float = 0.05,
        **settings: Any,
    ) -> None:
        self.folder = Path(folder)
        self.reset_on_open = reset_on_open
        self.baud = baud
        self.read_timeout_s = read_timeout_s
        self.settings = settings
        self.device = ""
        self.printer: VirtualPrinter | None = None
        self.received: list[str] = []  # every line the host sent, as the printer got it
        self.sent: list[str] = []  # every line the printer sent, before any garbling
        self.opens = 0
        self.connected = False
        self.dropped = False  # drop_connection: the pty is gone
        self.error: BaseException | None = None  # what crashed a bridge thread, if anything
        self._master: int | None = None
        self._wake_r, self._wake_w = os.pipe()
        self._stopping = threading.Event()
        self._debug: deque[tuple[bytes, threading.Event]] = deque()
        self._write_lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    # -- lifecycle -----------------------------------------------------------------------------------------------------
    def start(self) -> VirtualPrinterPty:
        _plugin_manager()
        master, self.device = open_raw_pty()
        self._master = master
        self._spawn(self._bridge, "bridge")
        return self

    def stop(self) -> None:
        """Stop the bridge, close the printer and the pty. Idempotent."""
        self._stopping.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"!")
        for thread in self._threads:
            thread.join(timeout=5.0)
        if self.printer is not None:
            self.printer.close()
        self._close_master()
        for fd in (self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> VirtualPrinterPty:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- what tests do -------------------------------------------------------------------------------------------------
    def debug(self, command: str, timeout_s: float = 5.0) -> None:
        """Send ``!!DEBUG:<command>`` to the printer between two of the host's lines; returns once it took it.

        Before the host first opened the port (there is no printer yet) it is queued: the printer gets it as
        soon as it is built, before any line of the host's. The printer acts on it in its own time: wait for
        what it says (:attr:`sent`) where that matters.
        """
        taken = threading.Event()
        self._debug.append((f"!!DEBUG:{command}\n".encode(), taken))
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"!")
        if self.printer is not None and not taken.wait(timeout_s):
            raise TimeoutError(f"the virtual printer did not take {command!r} within {timeout_s} s")

    def flood(self, seconds: float, bytes_per_s: float = 11520.0) -> None:
        """Random bytes to the host for ``seconds`` (in a thread of its own; the printer carries on)."""
        self._spawn(lambda: self._flood(seconds, bytes_per_s), "flood")

    def wait_for(self, predicate: Any, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() > deadline:
                raise AssertionError("condition not met in time")
            time.sleep(0.005)

    # -- the bridge ----------------------------------------------------------------------------------------------------
    def _spawn(self, target: Any, name: str) -> None:
        def run() -> None:
            try:
                target()
            except BaseException as exc:  # pragma: no cover - a bug in the bridge: keep it visible to tests
                self.error = exc
                raise

        thread = threading.Thread(target=run, name=f"virtual-printer-{name}:{self.device}", daemon=True)
        self._threads.append(thread)
        thread.start()

    def _make_printer(self) -> VirtualPrinter:
        """A new printer, built as OctoPrint's plugin builds it (in this daemon thread: its threads are daemons)."""
        folder = self.folder / f"octoprint-{next(_keys)}"
        data = folder / "virtual_printer"
        data.mkdir(parents=True)
        settings = Settings(basedir=str(folder))
        plugin = PluginSettings(
            settings, f"virtual_printer_{folder.name}", defaults=VirtualPrinterPlugin().get_settings_defaults()
        )
        for key, value in self.settings.items():
            plugin.set([key], value)
        return VirtualPrinter(
            plugin, None, data_folder=str(data), read_timeout=self.read_timeout_s, write_timeout=WRITE_TIMEOUT_S
        )

    def _bridge(self) -> None:
        pending = b""  # host bytes not yet a whole line
        waiting: deque[bytes] = deque()  # whole lines the printer's RX queue has not taken yet
        while not self._stopping.is_set() and not self.dropped:
            master = self._master
            if master is None:
                return
            probe = select.poll()
            probe.register(master, select.POLLIN)
            if any(ev & select.POLLHUP for _, ev in probe.poll(0)):  # nobody has the port open
                self.connected = False  # (if the host just closed it: the board keeps running)
                self._sleep(0.005)
                continue
            if not self.connected:
                self._on_open()
                pending = b""
                waiting.clear()
            poller = select.poll()
            poller.register(master, select.POLLIN)
            poller.register(self._wake_r, select.POLLIN)
            events = dict(poller.poll(10))
            if self._wake_r in events:
                self._drain_wake()
            if events.get(master, 0) & select.POLLIN:
                with contextlib.suppress(BlockingIOError, OSError):
                    data = os.read(master, 4096)
                    pending += garble(data) if self._mismatch() else data
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                self.received.append(line.decode("ascii", "replace"))
                waiting.append(line + b"\n")
            if not pending and not waiting and self._debug and self.printer is not None:
                line, taken = self._debug.popleft()
                self._write_all(line)
                self.received.append(line.decode().rstrip("\n"))
                taken.set()
            while waiting and self.printer is not None and not self._stopping.is_set():
                left = self._to_printer(waiting[0])
                if left:
                    waiting[0] = left
                    break
                waiting.popleft()

    def _write_all(self, line: bytes) -> None:
        """The whole of ``line`` into the printer's RX queue (it takes it as fast as it reads)."""
        deadline = time.monotonic() + 5.0
        while line and time.monotonic() < deadline and not self._stopping.is_set():
            line = self._to_printer(line)

    def _sleep(self, seconds: float) -> None:
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        if poller.poll(int(seconds * 1000)):
            self._drain_wake()

    def _drain_wake(self) -> None:
        with contextlib.suppress(OSError):
            os.read(self._wake_r, 256)

    def _on_open(self) -> None:
        self.connected = True
        self.opens += 1
        time.sleep(BOOT_GAP_S)  # the board boots; pyserial's open flushes what came before
        if self.printer is None:
            self.printer = self._make_printer()
            self._spawn(self._from_printer, "reader")
        elif self.reset_on_open:
            self.printer.write(b"!!DEBUG:reset\n")  # DTR resets an AVR board

    def _to_printer(self, line: bytes) -> bytes:
        """Write ``line`` to the printer; what its full RX queue did not take."""
        printer = self.printer
        assert printer is not None
        try:
            written = printer.write(line)
        except SerialTimeoutException:
            return line  # its RX queue is full (or the connection was dropped: the reader sees to that)
        return line[written:] if written else line

    def _from_printer(self) -> None:
        printer = self.printer
        assert printer is not None
        while not self._stopping.is_set():
            try:
                data = printer.readline()
            except SerialTimeoutException:  # drop_connection: the board is gone, as if unplugged
                self.dropped = True
                self._close_master()
                return
            except AttributeError:  # closed under us
                return
            if not data:
                continue
            if not data.endswith(b"\n"):
                data += b"\n"
            self.sent.append(data.decode("utf-8", "replace").rstrip("\n"))
            if self.connected:
                self._to_host(garble(data) if self._mismatch() else data)

    def _to_host(self, data: bytes) -> None:
        view = memoryview(data)
        stall = time.monotonic() + WRITE_STALL_S
        with self._write_lock:
            while view and not self._stopping.is_set():
                master = self._master
                if master is None:
                    return
                try:
                    view = view[os.write(master, view) :]
                except BlockingIOError:
                    if time.monotonic() > stall:
                        return  # the host does not read: the output is lost
                    time.sleep(0.001)
                except OSError:
                    return

    def _flood(self, seconds: float, bytes_per_s: float) -> None:
        rng = random.Random(0xF100D)
        end = time.monotonic() + seconds
        while time.monotonic() < end and not self._stopping.is_set():
            if self.connected:
                self._to_host(rng.randbytes(max(1, int(bytes_per_s / 100))))
            time.sleep(0.01)

    def _mismatch(self) -> bool:
        if self.baud is None or self._master is None:
            return False
        rate = host_baud(self._master)
        return rate is not None and rate != self.baud

    def _close_master(self) -> None:
        with self._write_lock:
            master, self._master = self._master, None
        if master is not None:
            with contextlib.suppress(OSError):
                os.close(master)
