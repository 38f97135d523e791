"""MarlinExtruder against OctoPrint's virtual printer, a third-party Marlin emulation, on a pty.

OctoPrint's ``VirtualPrinter`` (installed with the ``test`` extras, unmodified) is put behind a pseudo-terminal
by :mod:`peers.octoprint_printer`, so the driver opens a device path with the real pyserial, as on a board.
Each test runs one of its modes (its settings) or injects one of its faults (its ``!!DEBUG:`` commands) and
checks what the driver made of it: the firmware name and capabilities after ``connect()``, temperatures
reached, feeds counted (the printer's own E position), resends recovered without running a line twice,
halts raised with the firmware's words, silence, noise and a wrong baud rate as clear errors within their
deadlines, the heater off at the end. The protocol and these variants: ``docs/protocols/marlin.md``.

The virtual printer heats at 10 °C/s and prints its M109 progress once a second (so the reply timeout here
exceeds a second where it heats), runs moves ten times faster than their feed rate, and answers from two
threads of its own; every wait in here has a timeout.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
from peers.octoprint_printer import VirtualPrinterPty

from drivers.errors import ConnectionLost, DeviceHalted, DeviceReset, DriverTimeout, ProtocolError
from drivers.marlin import MarlinExtruder

FIRMWARE = "FIRMWARE_NAME:Virtual Marlin 1.0 PROTOCOL_VERSION:1.0"
CAPABILITIES = {
    "AUTOREPORT_TEMP": True,
    "AUTOREPORT_SD_STATUS": True,
    "AUTOREPORT_POS": False,
    "EMERGENCY_PARSER": True,
    "EXTENDED_M20": False,
    "LFN_WRITE": False,
}
AMBIENT_C = 21.3  # the virtual printer's default ambient temperature
TARGET_C = 30.0  # low, so that heating takes two of its one-second steps
DRIVER = {"reply_timeout_s": 1.5, "boot_timeout_s": 1.0, "resend_ok_grace_s": 0.3}

Rig = Callable[..., tuple[VirtualPrinterPty, MarlinExtruder]]


@pytest.fixture
def virtual(tmp_path: Path) -> Iterator[Rig]:
    """``virtual(driver={...}, connect=True, baud=None, **settings)``: a virtual printer on a pty and a driver."""
    stack = ExitStack()
    printers: list[VirtualPrinterPty] = []

    def make(
        driver: dict | None = None, connect: bool = True, baud: int | None = None, **settings: object
    ) -> tuple[VirtualPrinterPty, MarlinExtruder]:
        vp = VirtualPrinterPty(tmp_path / f"printer{len(printers)}", baud=baud, **settings).start()
        stack.callback(vp.stop)
        printers.append(vp)
        ext = MarlinExtruder(vp.device, **{**DRIVER, **(driver or {})})
        stack.callback(ext.close)
        if connect:
            ext.connect()
        return vp, ext

    with stack:
        yield make
    assert all(vp.error is None for vp in printers)


def fed_mm(vp: VirtualPrinterPty) -> float:
    """Filament the printer moved (its own E position: relative moves add up from 0)."""
    assert vp.printer is not None
    return vp.printer._lastE[0]


def heater_target(vp: VirtualPrinterPty) -> float:
    assert vp.printer is not None
    return vp.printer.targetTemp[0]


def assert_heater_goes_off(vp: VirtualPrinterPty) -> None:
    vp.wait_for(lambda: heater_target(vp) == 0.0)


# -- its modes ---------------------------------------------------------------------------------------------------------

MODES = {  # its settings, and a line of the driver's log that shows the mode at work
    "defaults": ({}, "< ok T:21.30/ 0.00 B:21.30/ 0.00 @:64"),
    "ok before the output (okBeforeCommandOutput)": (
        {"okBeforeCommandOutput": True},
        "< T:21.30/ 0.00 B:21.30/ 0.00 @:64",
    ),
    "extended ok N.. P.. B..": ({"okFormatString": "ok N{lastN} P15 B{buffer}"}, "< ok N2 P15 B4"),
    "busy keep-alives (sendBusy)": ({"sendBusy": True, "busyInterval": 0.5}, "< echo:busy: processing"),
    "no wait lines (sendWait off)": ({"sendWait": False}, None),
    "two extruders": ({"numExtruders": 2}, "< ok T:21.30/ 0.00 T0:21.30/ 0.00 T1:21.30/ 0.00 B:21.30/ 0.00 @:64"),
    "Klipper-style T0: reports": ({"klipperTemperatureReporting": True}, "< ok T0:21.30/ 0.00 B:21.30/ 0.00 @:64"),
    "Repetier-style reports without a target": ({"repetierStyleTargetTemperature": True}, "< TargetExtr0:30"),
    "checksums required (forceChecksum)": ({"forceChecksum": True}, None),
    "no reset banner (simulateReset off)": (
        {"simulateReset": False},
        "# no start banner within 1 s: a board that does not reset on open",
    ),
    "no capability report": ({"m115ReportCapabilities": False}, None),
}
HEATED = {
    "defaults",
    "ok before the output (okBeforeCommandOutput)",
    "busy keep-alives (sendBusy)",
    "two extruders",
    "Klipper-style T0: reports",
    "Repetier-style reports without a target",
}


@pytest.mark.parametrize("mode", MODES)
def test_each_mode_connects_with_the_firmwares_name_and_capabilities_and_feeds(virtual, mode):
    settings, evidence = MODES[mode]
    vp, ext = virtual(**settings)
    assert ext.firmware == FIRMWARE
    assert ext.capabilities == ({} if mode == "no capability report" else CAPABILITIES)
    assert ext.banner_seen == (mode != "no reset banner (simulateReset off)")
    current, target = ext.temperature()
    assert current == AMBIENT_C
    assert math.isnan(target) if mode.startswith("Repetier") else target == 0.0  # its reports name no target
    assert ext.ok_before_output == mode.startswith("ok before")
    if mode in HEATED:
        reports: list[tuple[float, float]] = []
        ext.set_temperature(TARGET_C, wait=True, timeout_s=10, progress=lambda c, t: reports.append((c, t)))
        assert reports[0][0] < TARGET_C - 5 and reports[-1] == (TARGET_C, TARGET_C)
        assert all(t == TARGET_C for _, t in reports)
        assert ext.temperature() == (TARGET_C, TARGET_C)
    ext.feed(12.5, 25)
    ext.feed(60, 25)  # two pieces
    ext.wait_idle(timeout_s=10)
    assert fed_mm(vp) == pytest.approx(72.5) and ext.fed_mm_total == pytest.approx(72.5)
    ext.safe_off()
    assert_heater_goes_off(vp)
    assert evidence is None or evidence in ext.log
    assert not any(e.startswith("< Error") for e in ext.log)


def test_ok_before_the_output_wait_idle_still_waits_for_the_moves(virtual):
    vp, ext = virtual(okBeforeCommandOutput=True, sendWait=False)
    ext.feed(20, 2)  # 10 s by its rate, one second in the virtual printer
    start = time.monotonic()
    ext.wait_idle(timeout_s=10)  # M400's ok comes at once; the M105 after it only once the moves are done
    assert time.monotonic() - start > 0.8
    assert fed_mm(vp) == 20.0


# -- its injected faults -----------------------------------------------------------------------------------------------

RECOVERED = {
    "trigger_resend_lineno": {},
    "trigger_resend_checksum": {},
    "trigger_missing_checksum": {},
    "trigger_resend_checksum, no ok after the Resend": {"brokenResend": True},
    "trigger_missing_lineno": {},  # the line is dropped with an error and no Resend
    "dont_answer": {},  # the line is dropped silently
}


@pytest.mark.parametrize("fault", RECOVERED)
def test_resends_and_dropped_lines_are_recovered_without_running_a_line_twice(virtual, fault):
    vp, ext = virtual(**RECOVERED[fault])
    ext.feed(2, 25)
    vp.debug(fault.split(",")[0])  # it acts on the next numbered line
    start = time.monotonic()
    ext.feed(3, 25)  # the line the fault hits
    assert time.monotonic() - start < DRIVER["reply_timeout_s"] + 0.2  # no silence waited out but a `wait` line
    assert ext.temperature() == (AMBIENT_C, 0.0)
    ext.wait_idle(timeout_s=5)
    assert fed_mm(vp) == 5.0 and ext.fed_mm_total == 5.0  # once each
    assert vp.printer is not None and vp.printer.lastN == last_number(ext)
    assert not any("firmware error" in e for e in ext.log)


def last_number(ext: MarlinExtruder) -> int:
    """The number of the last numbered line the driver sent."""
    sent = [e for e in ext.log if e.startswith("> N")]
    return int(sent[-1][3:].split()[0])


def test_the_default_simulated_errors_of_a_long_session_are_recovered(virtual):
    """Lines 100, 105, 110 and 115 of every session: a Resend, a Resend whose resent line gets no answer, a
    missing line number (the line dropped) and a checksum mismatch."""
    vp, ext = virtual()
    while last_number(ext) < 120:
        current, target = ext.temperature()
        assert (current, target) == (AMBIENT_C, 0.0)
    assert sum("probing the link" in e for e in ext.log) == 2  # lines 105 and 110
    assert vp.printer is not None and vp.printer.lastN == last_number(ext)
    for _ in range(10):
        ext.feed(1, 25)
    ext.wait_idle(timeout_s=5)
    assert fed_mm(vp) == 10.0 and ext.fed_mm_total == 10.0


def test_a_line_rejected_for_ever_ends_the_session(virtual):
    vp, ext = virtual(driver={"max_resends": 4})
    vp.debug("rerequest_last")
    vp.wait_for(lambda: any("rerequest" in line for line in vp.sent))
    with pytest.raises(ConnectionLost, match="rejected 5 times in a row"):
        ext.feed(1, 25)
    ext.safe_off()  # the session is over: M410 and M104 S0 unnumbered
    assert_heater_goes_off(vp)


HALTS = {  # the fault: what the driver's error says, the printer's line to wait for (Klipper's comes with a command)
    "trigger_fatal_error_marlin": (r"Thermal Runaway, system stopped! Heater_ID: bed", "kill() called!"),
    "trigger_fatal_error_repetier": (r"fatal: Heater/sensor error - Printer stopped and heaters disabled", "fatal:"),
    "toggle_klipper_connection": (r"Lost communication with MCU 'mcu'", None),
    "mintemp_error": (r"MINTEMP triggered!", "MINTEMP"),
    "maxtemp_error": (r"MAXTEMP triggered!", "MAXTEMP"),
}


@pytest.mark.parametrize("fault", HALTS)
def test_halts_of_marlin_repetier_and_klipper_are_device_halted_and_the_feed_is_not_counted(virtual, fault):
    words, marker = HALTS[fault]
    vp, ext = virtual()
    ext.set_temperature(TARGET_C)
    vp.debug(fault)
    if marker is not None:
        vp.wait_for(lambda: any(marker in line for line in vp.sent))
        time.sleep(0.05)  # on the wire to the driver
    with pytest.raises(DeviceHalted, match=words) as err:
        ext.feed(5, 25)
    assert err.value.device == ext.name
    assert ext.fed_mm_total == 0.0 and fed_mm(vp) == 0.0
    if marker is not None:  # the halt was there before the feed: nothing of it went out
        assert not any(" G1 " in e for e in ext.log if e.startswith("> "))
    for call in (ext.temperature, lambda: ext.feed(1, 1), ext.wait_idle):
        with pytest.raises(DeviceHalted, match=words):
            call()
    ext.safe_off()
    assert ext.log[-2] == "> M104 S0"  # sent all the same
    if fault == "toggle_klipper_connection":  # it refuses every command while its MCU is lost, M104 S0 too
        vp.wait_for(lambda: vp.received[-1] == "M104 S0" and vp.sent[-1] == "ok")
        assert vp.sent[-2] == "!! Lost communication with MCU 'mcu'"
    else:  # the virtual printer only says it halted: the M104 S0 switches it off
        assert_heater_goes_off(vp)


def test_a_reset_is_device_reset_until_connect(virtual):
    vp, ext = virtual()
    ext.set_temperature(TARGET_C)
    vp.debug("reset")
    vp.wait_for(lambda: vp.sent.count("start") == 2)
    time.sleep(0.05)  # on the wire to the driver
    with pytest.raises(DeviceReset, match=r"reset mid-session \(Marlin: Virtual Marlin!\)"):
        ext.temperature()
    with pytest.raises(DeviceReset):
        ext.feed(1, 25)
    ext.safe_off()
    assert_heater_goes_off(vp)
    ext.connect()  # the reopen resets it again, as an AVR board
    assert vp.sent.count("start") == 3
    current, target = ext.temperature()  # its reset keeps its temperatures: it was heating until safe_off
    assert current == pytest.approx(AMBIENT_C, abs=2.0) and target == 0.0


def test_going_silent_is_a_timeout_within_twice_the_reply_timeout(virtual):
    vp, ext = virtual(driver={"reply_timeout_s": 0.5})
    ext.set_temperature(TARGET_C)
    vp.debug("go_awol")
    time.sleep(0.1)  # it takes it at once (its "// Going AWOL" may never get out: it stops answering first)
    start = time.monotonic()
    with pytest.raises(DriverTimeout, match=r"nor to an M105 probe: no Marlin reply at 115200 baud on /dev/pts/"):
        ext.temperature()
    assert time.monotonic() - start < 1.3
    ext.safe_off()
    assert any("not yet acknowledged" in e for e in ext.log)  # and it says so: nothing can switch it off now
    assert heater_target(vp) == TARGET_C


def test_a_pause_is_a_timeout_and_the_late_replies_are_matched_later(virtual):
    vp, ext = virtual(driver={"reply_timeout_s": 0.4})
    vp.debug("sleep 2")
    time.sleep(0.1)  # it takes it at once, and holds back everything it says for 2 s
    with pytest.raises(DriverTimeout, match="nor to an M105 probe"):
        ext.temperature()
    ext.reply_timeout_s = 3.0
    assert ext.temperature() == (AMBIENT_C, 0.0)
    ext.feed(1, 25)
    ext.wait_idle(timeout_s=5)
    assert fed_mm(vp) == 1.0


def test_a_dropped_connection_is_connection_lost(virtual):
    vp, ext = virtual()
    vp.debug("drop_connection")
    vp.wait_for(lambda: vp.dropped)
    with pytest.raises(ConnectionLost, match="dropped"):
        ext.temperature()
    ext.safe_off()  # logged, not raised
    with pytest.raises(ConnectionLost, match="cannot open"):
        ext.connect()  # the device is gone


# -- long moves, silence, noise ----------------------------------------------------------------------------------------


def test_wait_idle_honours_the_callers_timeout_through_a_silent_m400(virtual):
    vp, ext = virtual(sendWait=False, driver={"reply_timeout_s": 0.3})
    ext.feed(30, 2)  # 15 s by its rate, 1.5 s in the virtual printer, which says nothing meanwhile
    start = time.monotonic()
    ext.wait_idle(timeout_s=120)
    assert time.monotonic() - start > 1.2  # much more than twice the reply timeout
    ext.feed(30, 2)
    start = time.monotonic()
    with pytest.raises(DriverTimeout, match=r"did not finish within 0\.8 s \(M400 still pending"):
        ext.wait_idle(timeout_s=0.8)
    assert time.monotonic() - start < 1.1
    assert ext.temperature() == (AMBIENT_C, 0.0)  # after the late ok of M400, not a timeout
    assert fed_mm(vp) == 60.0


def test_a_wrong_baud_rate_is_a_clear_error_and_says_what_became_of_the_heater(virtual):
    vp, ext = virtual(baud=250000, connect=False, driver={"baud": 250000, "reply_timeout_s": 0.5})
    ext.connect()  # at its rate
    ext.set_temperature(TARGET_C)
    ext.close()
    time.sleep(0.1)  # the board sees the port closed: the next open resets it (its banner, garbled)
    wrong = MarlinExtruder(vp.device, baud=115200, reply_timeout_s=0.5, boot_timeout_s=1.0)
    start = time.monotonic()
    try:
        with pytest.raises(ProtocolError, match=r"no Marlin reply at 115200 baud on .*is the baud rate right") as e:
            wrong.connect()
    finally:
        wrong.close()
    assert time.monotonic() - start < 0.8
    assert "the heater could not be switched off" in str(e.value) and heater_target(vp) == TARGET_C  # as it says
    time.sleep(0.1)
    right = MarlinExtruder(vp.device, baud=250000, reply_timeout_s=0.5, boot_timeout_s=1.0)
    try:
        right.connect()
        right.safe_off()
    finally:
        right.close()
    assert heater_target(vp) == 0.0


def test_a_wrong_baud_rate_on_a_board_without_a_banner_is_named_after_the_probe(virtual):
    vp, ext = virtual(baud=250000, simulateReset=False, connect=False, driver={"reply_timeout_s": 0.5})
    ext.boot_timeout_s = 0.2
    start = time.monotonic()
    with pytest.raises(ProtocolError, match=r"and to an M105 probe, only \d+ bytes of noise: is the baud rate right"):
        ext.connect()  # it answers each garbled line with a garbled `ok`: a few bytes, then the probe's
    assert time.monotonic() - start < 1.5
    assert vp.received and all("M110" not in line for line in vp.received)  # it never read a line of ours


def test_a_board_sending_only_garbage_fails_connect_within_the_reply_timeout(virtual):
    vp, ext = virtual(connect=False, simulateReset=False, driver={"reply_timeout_s": 0.5})
    vp.debug("go_awol")  # the printer itself says nothing...
    vp.flood(seconds=10.0)  # ...and the wire carries a stream of noise, newlines among it
    start = time.monotonic()
    with pytest.raises(ProtocolError, match=r"within 0\.5 s.*bytes of noise: is the baud rate right") as err:
        ext.connect()
    assert time.monotonic() - start < 1.0
    assert "could not be switched off" in str(err.value)
