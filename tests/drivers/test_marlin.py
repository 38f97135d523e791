"""MarlinExtruder against the Marlin firmware emulator on a pty, through the real ``serial.Serial``.

The protocol is the one of ``docs/protocols/marlin.md`` (its firmware variants are the emulator's options
here, and OctoPrint's virtual printer in ``test_octoprint_virtual_printer.py``); every wait in here has a
timeout.
"""

from __future__ import annotations

import math
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from decimal import Decimal

import pytest

from drivers.emulators.marlin_firmware import BUSY_LINE, MarlinEmulator, checksum, numbered
from drivers.errors import ConnectionLost, DeviceHalted, DeviceReset, DriverError, DriverTimeout, ProtocolError
from drivers.marlin import MarlinExtruder, parse_temperatures, split_feed

HELLO = "N0 M110 N0*125"
FAST_BOARD = {"time_scale": 0.0, "residency_s": 0.0, "boot_s": 0.05}
FAST_DRIVER = {"reply_timeout_s": 0.5, "boot_timeout_s": 2.0}

Rig = Callable[..., tuple[MarlinEmulator, MarlinExtruder]]


@pytest.fixture
def rig() -> Iterator[Rig]:
    """``rig(driver={...}, connect=True, **emulator_kwargs)``: a started emulator and a driver on its pty."""
    stack = ExitStack()
    boards: list[MarlinEmulator] = []

    def make(
        driver: dict | None = None, connect: bool = True, **board: object
    ) -> tuple[MarlinEmulator, MarlinExtruder]:
        emu = MarlinEmulator(**{**FAST_BOARD, **board}).start()  # type: ignore[arg-type]
        stack.callback(emu.stop)
        boards.append(emu)
        ext = MarlinExtruder(emu.device, **{**FAST_DRIVER, **(driver or {})})
        stack.callback(ext.close)
        if connect:
            ext.connect()
        return emu, ext

    with stack:
        yield make
    assert all(emu.error is None for emu in boards)


def wait_for(predicate: Callable[[], bool], timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


def g1_lengths(emu: MarlinEmulator) -> list[Decimal]:
    return [Decimal(re.search(r"E(\S+)", c)[1]) for c in emu.executed if c.startswith("G1")]  # type: ignore[index]


def last_sent(ext: MarlinExtruder, command: str) -> str:
    """The wire line of the last ``command`` the driver sent."""
    pattern = re.compile(rf"> (N\d+ {re.escape(command)}\*\d+)")
    return next(m[1] for e in reversed(ext.log) if (m := pattern.fullmatch(e)))


# -- connecting --------------------------------------------------------------------------------------------------------


def test_connect_waits_for_the_banner_then_numbers_and_checksums_every_line(rig):
    emu, ext = rig(banner=True)
    assert ext.banner_seen and emu.boots == 1
    assert emu.received == [HELLO, numbered(1, "M115"), numbered(2, "M83"), numbered(3, "M105")]
    assert emu.executed == ["M110 N0", "M115", "M83", "M105"]
    assert emu.relative_e
    assert ext.firmware.startswith("FIRMWARE_NAME:Marlin ")
    assert ext.capabilities["THERMAL_PROTECTION"] and not ext.capabilities["EMERGENCY_PARSER"]
    assert ext.last_temperature_c == (22.0, 0.0)
    assert "< start" in ext.log and f"> {HELLO}" in ext.log and "< ok T:22.00 /0.00 @:0" in ext.log

    ext.set_temperature(200, wait=True, timeout_s=5)
    ext.feed(60, 5)
    ext.wait_idle(timeout_s=5)
    assert ext.temperature() == (200.0, 200.0)
    for n, raw in enumerate(emu.received):  # as on the wire: N0, N1, ... each with its XOR checksum
        body, star, value = raw.rpartition("*")
        assert star and body.startswith(f"N{n} ") and checksum(body) == int(value), raw


def test_connect_to_a_board_without_auto_reset_and_reconnect(rig):
    emu, ext = rig(banner=False, driver={"boot_timeout_s": 0.2})
    assert not ext.banner_seen and emu.boots == 0
    assert emu.received[0] == HELLO
    ext.set_temperature(200)
    ext.connect()  # a reopen: the board keeps running, the numbering starts over
    assert emu.boots == 0 and emu.received[-4:] == [HELLO, numbered(1, "M115"), numbered(2, "M83"), numbered(3, "M105")]
    assert ext.temperature() == (22.0, 200.0)  # closing the port changed nothing on the board


@pytest.mark.parametrize("port", ["bogus://nowhere", "/dev/does-not-exist-ttyEXT9"])
def test_a_bad_url_or_a_missing_device_is_connection_lost_naming_it(port):
    ext = MarlinExtruder(port, reply_timeout_s=0.5, boot_timeout_s=0.1)
    with pytest.raises(ConnectionLost, match=re.escape(port)):
        ext.connect()
    with pytest.raises(ConnectionLost, match="not connected"):
        ext.temperature()
    ext.safe_off()  # no link: logged, not raised
    assert any("safe_off" in e for e in ext.log)


def test_a_closed_driver_refuses_everything_but_safe_off(rig):
    _, ext = rig()
    ext.close()
    with pytest.raises(ConnectionLost, match="after close"):
        ext.connect()
    with pytest.raises(ConnectionLost, match="closed"):
        ext.feed(1, 1)
    ext.safe_off()


# -- temperatures ------------------------------------------------------------------------------------------------------


def test_set_temperature_waits_with_m109_and_reports_progress(rig):
    emu, ext = rig()
    reports: list[tuple[float, float]] = []
    ext.set_temperature(200, wait=True, timeout_s=5, progress=lambda c, t: reports.append((c, t)))
    assert "M109 S200" in emu.executed
    assert len(reports) > 10 and all(target == 200.0 for _, target in reports)
    currents = [c for c, _ in reports]
    assert currents == sorted(currents) and currents[0] == 22.0
    assert reports[-1] == (200.0, 200.0)  # the M105 after M109
    assert emu.hotend_c == 200.0 and ext.temperature() == (200.0, 200.0)


def test_set_temperature_without_wait_only_sets_the_target(rig):
    emu, ext = rig()
    ext.set_temperature(210.5)
    assert emu.executed[-1] == "M104 S210.5" and emu.target_c == 210.5
    assert ext.temperature() == (22.0, 210.5)


@pytest.mark.parametrize(("target", "wait"), [(-1, False), (300, False), (float("nan"), False), (0, True)])
def test_set_temperature_refuses_bad_targets(rig, target, wait):
    emu, ext = rig()
    before = list(emu.executed)
    with pytest.raises(ValueError):
        ext.set_temperature(target, wait=wait)
    assert emu.executed == before


def test_cooling_to_a_lower_target_polls_m105(rig):
    emu, ext = rig(time_scale=0.005, driver={"poll_interval_s": 0.01})
    ext.set_temperature(200, wait=True, timeout_s=10)
    reports: list[tuple[float, float]] = []
    ext.set_temperature(150, wait=True, timeout_s=10, progress=lambda c, t: reports.append((c, t)))
    assert "M104 S150" in emu.executed and not any(c.startswith("M109 R") for c in emu.executed)
    assert len(reports) > 1 and all(target == 150.0 for _, target in reports)
    assert reports[-1][0] <= 151.0 and reports[0][0] > 151.0
    assert emu.hotend_c <= 151.0


@pytest.mark.parametrize("emergency_parser", [False, True])
def test_a_heat_up_timeout_names_current_and_target_and_the_session_goes_on(rig, emergency_parser):
    emu, ext = rig(time_scale=0.05, emergency_parser=emergency_parser)  # 22 -> 200 degC: ~1.4 s of wall time
    with pytest.raises(DriverTimeout, match=r"reads \d+\.\d °C, target 200 °C: not reached within 0.3 s") as err:
        ext.set_temperature(200, wait=True, timeout_s=0.3)
    assert err.value.device == ext.name
    assert emu.target_c == 200.0  # the target stays set: the fault path turns it off
    current, target = ext.temperature()  # the late oks of M109 and M108 are matched first
    assert target == 200.0
    assert emu.executed[-3:] == ["M109 S200", "M108", "M105"]
    if emergency_parser:
        assert current < 199.0  # M108 broke the wait at once
    else:
        assert current == pytest.approx(200.0, abs=0.5)  # M109 ran to its end first


def test_temperature_reports_are_parsed_strictly():
    assert parse_temperatures("ok T:201.30 /200.00 @:64") == (201.3, 200.0)
    assert parse_temperatures(" T:200.02 /200.00 @:64 W:?") == (200.02, 200.0)
    assert parse_temperatures("ok T:25.0/0.0") == (25.0, 0.0)
    assert parse_temperatures("ok T0:25.0 /0.0 B:60.0 /60.0") == (25.0, 0.0)
    assert parse_temperatures("T:21.30/ 0.00 B:21.30/ 0.00 @:64") == (21.3, 0.0)  # OctoPrint's virtual printer
    assert parse_temperatures("ok T:50.0 /60.0 T0:21.0 /0.0 T1:50.0 /60.0 B:20 /0") == (21.0, 0.0)  # T0 is ours
    # without a target: Repetier's reports, the M109 progress lines of Marlin-likes
    assert parse_temperatures("ok T:22.00") == (22.0, None)
    assert parse_temperatures("T:150.0 E:0 W:?") == (150.0, None)
    assert parse_temperatures("ok T:21.30 B:21.30 @:64") == (21.3, None)
    for bad in ("ok", "ok T:", "ok T:twenty /0.00", "ok T:22.00 /", "ok T:nan /0", "ok B:60 /60", "TargetExtr0:200"):
        assert parse_temperatures(bad) is None, bad


Script = Callable[[str], list[str]]


@pytest.fixture
def scripted() -> Iterator[Callable[[Script], MarlinExtruder]]:
    """``scripted(answer, connect=True, **driver)``: a driver on ``socket://`` to a board that answers each wire
    line with ``answer(wire_line)`` (for the firmware variants the emulator does not play)."""
    servers: list[tuple[socket.socket, threading.Thread, MarlinExtruder]] = []

    def make(answer: Script, connect: bool = True, **driver: object) -> MarlinExtruder:
        server = socket.create_server(("127.0.0.1", 0))
        server.settimeout(5.0)

        def serve() -> None:
            conn, _ = server.accept()
            conn.settimeout(10.0)
            with conn, conn.makefile("rwb", buffering=0) as wire:
                for raw in wire:
                    for reply in answer(raw.decode().strip()):
                        wire.write(reply.encode() + b"\n")

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        url = f"socket://127.0.0.1:{server.getsockname()[1]}"
        ext = MarlinExtruder(url, **{"reply_timeout_s": 3.0, "boot_timeout_s": 0, **driver})  # type: ignore[arg-type]
        servers.append((server, thread, ext))
        if connect:
            ext.connect()
        return ext

    yield make
    for server, thread, ext in servers:
        ext.close()
        server.close()
        thread.join(timeout=5.0)


def test_an_unparseable_m105_answer_is_a_protocol_error_with_the_raw_line(scripted):
    answers = iter(["ok T:22.00 /0.00 @:0", "ok T:twenty /0.00 @:0"])
    ext = scripted(lambda wire: [next(answers) if wire.startswith("N") and " M105*" in wire else "ok"])
    assert ext.last_temperature_c == (22.0, 0.0)
    with pytest.raises(ProtocolError, match="does not parse") as err:
        ext.temperature()
    assert err.value.reply == "ok T:twenty /0.00 @:0"
    assert err.value.request == numbered(4, "M105")


def test_other_resend_spellings_are_understood(scripted):
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        if wire == numbered(2, "M83") and seen.count(wire) == 1:
            return ["Error:checksum mismatch, Last Line: 1", "rs N2 Expected checksum 26", "ok"]  # Teacup
        if wire == numbered(3, "M105") and seen.count(wire) == 1:
            return ["Resend:N:3", "ok"]
        return ["ok T:22.00 /0.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer)
    assert seen == [HELLO, numbered(1, "M115"), *[numbered(2, "M83")] * 2, *[numbered(3, "M105")] * 2]
    assert ext.temperature() == (22.0, 0.0)


def test_a_wait_while_a_line_is_in_flight_probes_at_once(scripted):
    """``wait`` (builds with NO_TIMEOUTS) means the board is idle: the line in flight was lost."""
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        if wire == numbered(3, "M105") and seen.count(wire) == 1:
            return ["wait"]  # as if the line never arrived
        if wire == numbered(4, "M105") and seen.count(wire) == 1:
            return ["Error:Line Number is not Last Line Number+1, Last Line: 2", "Resend: 3", "ok"]
        return ["ok T:22.00 /0.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer)
    assert seen[3:] == [numbered(3, "M105"), numbered(4, "M105"), numbered(3, "M105"), numbered(4, "M105")]
    assert any("says `wait`" in e and "probing" in e for e in ext.log)
    assert ext.last_temperature_c == (22.0, 0.0)


# -- feeding -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("length_mm", "pieces"), [(123.45678, 3), (100.00001, 3), (50.0, 1), (0.25, 1)])
def test_a_long_feed_is_split_into_chunks_that_add_up_to_what_was_fed(rig, length_mm, pieces):
    emu, ext = rig()
    ext.set_temperature(200, wait=True, timeout_s=5)
    ext.feed(length_mm, 10)
    lengths = g1_lengths(emu)
    assert len(lengths) == pieces and all(piece <= 50 for piece in lengths)
    assert sum(lengths) == Decimal(str(length_mm))
    assert all(c.endswith(" F600") for c in emu.executed if c.startswith("G1"))  # 10 mm/s = 600 mm/min
    ext.wait_idle(timeout_s=5)
    assert emu.feed_mm_total == pytest.approx(length_mm, abs=1e-9)
    assert ext.fed_mm_total == pytest.approx(length_mm, abs=1e-9)


def test_split_feed_keeps_pieces_equal_and_exact():
    assert split_feed(200, 50) == ["50"] * 4
    assert split_feed(100.00001, 50) == ["33.33333", "33.33334", "33.33334"]
    assert split_feed(0.000001, 50) == []  # below the 5 decimals sent


def test_cold_extrusion_is_a_driver_error_naming_the_temperature(rig):
    emu, ext = rig()
    with pytest.raises(DriverError, match="cold extrusion prevented") as err:
        ext.feed(120, 5)
    assert type(err.value) is DriverError
    assert "nozzle reads 22.0 °C (target 0 °C)" in str(err.value)
    assert g1_lengths(emu) == [Decimal(40)]  # nothing after the refused piece
    assert emu.feed_mm_total == 0.0 and ext.fed_mm_total == 0.0


def test_too_long_extrusion_is_a_driver_error_naming_the_length(rig):
    emu, ext = rig(max_extrude_mm=30.0)  # a firmware built with a shorter EXTRUDE_MAXLENGTH than the chunks
    ext.set_temperature(200, wait=True, timeout_s=5)
    with pytest.raises(DriverError, match=r"single feed of 45 mm \(too long extrusion prevented\)"):
        ext.feed(45, 10)
    assert emu.feed_mm_total == 0.0


@pytest.mark.parametrize(("length_mm", "rate_mm_s"), [(-1, 5), (float("nan"), 5), (float("inf"), 5), (1, 0), (1, -2)])
def test_feed_refuses_bad_lengths_and_rates(rig, length_mm, rate_mm_s):
    emu, ext = rig()
    before = list(emu.executed)
    with pytest.raises(ValueError):
        ext.feed(length_mm, rate_mm_s)
    ext.feed(0, 5)  # nothing to feed: nothing sent
    assert emu.executed == before


def test_wait_idle_keeps_waiting_through_keepalives_and_times_out_on_its_deadline(rig):
    emu, ext = rig(time_scale=0.05, busy_interval_s=1.0, min_extrude_temp_c=0.0, driver={"reply_timeout_s": 0.3})
    ext.feed(30, 2)  # 15 s of firmware time, 0.75 s of wall time: longer than the reply timeout
    ext.wait_idle(timeout_s=10)
    assert emu.feed_mm_total == pytest.approx(30.0)
    assert ext.log.count(f"< {BUSY_LINE}") >= 10
    ext.feed(20, 1)  # 20 s of firmware time, 1 s of wall time
    with pytest.raises(DriverTimeout, match=r"did not finish within 0\.3 s"):
        ext.wait_idle(timeout_s=0.3)
    ext.wait_idle(timeout_s=10)  # the pending M400 is matched first
    assert emu.feed_mm_total == pytest.approx(50.0)


# -- link faults -------------------------------------------------------------------------------------------------------


def test_corrupted_lines_are_resent_transparently_and_run_once(rig):
    emu, ext = rig()
    ext.set_temperature(200, wait=True, timeout_s=5)
    emu.inject("corrupt", count=3)  # the line and its first two retransmissions
    ext.feed(10, 5)
    wire = last_sent(ext, "G1 E10 F300")
    assert emu.received[-4:-1] != [wire] * 3 and emu.received[-1] == wire
    assert emu.executed.count("G1 E10 F300") == 1
    n = int(wire[1:].split()[0])
    assert ext.log.count(f"< Resend: {n}") == 3 and ext.log.count(f"> {wire}") == 4
    assert f"< Error:checksum mismatch, Last Line: {n - 1}" in ext.log
    ext.wait_idle(timeout_s=5)
    assert emu.feed_mm_total == pytest.approx(10.0)


def test_a_noisy_link_ends_the_session_after_max_resends(rig):
    emu, ext = rig(driver={"max_resends": 3})
    emu.inject("corrupt", count=10)
    with pytest.raises(ConnectionLost, match="rejected 4 times in a row"):
        ext.temperature()
    with pytest.raises(ConnectionLost, match="too noisy"):
        ext.temperature()
    ext.safe_off()  # logged, not raised


def test_a_lost_line_is_found_by_the_probe_and_resent(rig):
    emu, ext = rig(driver={"reply_timeout_s": 0.3})
    ext.set_temperature(200, wait=True, timeout_s=5)
    emu.inject("lose")
    ext.feed(10, 5)
    assert emu.executed.count("G1 E10 F300") == 1
    assert emu.executed[-2:] == ["G1 E10 F300", "M105"]  # the line, then the probe that found it missing
    assert any(line.startswith("Error:Line Number is not Last Line Number+1") for line in emu.sent)
    emu.inject("lose")
    assert ext.temperature() == (200.0, 200.0)


def test_resends_without_an_ok_after_them(rig):
    emu, ext = rig(ok_after_resend=False, driver={"resend_ok_grace_s": 0.2})  # the 2.0.x builds
    emu.inject("corrupt")
    assert ext.temperature() == (22.0, 0.0)
    assert emu.executed.count("M105") == 2
    assert ext.temperature() == (22.0, 0.0)


def test_silence_is_a_timeout_and_the_late_replies_are_matched_later(rig):
    emu, ext = rig(driver={"reply_timeout_s": 0.3})
    emu.inject("silence", seconds=1.0)
    with pytest.raises(DriverTimeout, match="nor to an M105 probe"):
        ext.temperature()
    ext.reply_timeout_s = 3.0  # a patient second call: the board speaks again after its silence
    assert ext.temperature() == (22.0, 0.0)
    assert emu.executed.count("M105") == 4  # connect, the call, its probe, the second call


def test_busy_keepalives_longer_than_the_reply_timeout_do_not_time_out(rig):
    emu, ext = rig(time_scale=0.05, busy_interval_s=1.0, driver={"reply_timeout_s": 0.3})
    emu.inject("busy", seconds=20.0)  # M105 blocks ~1 s of wall time, a keep-alive every 0.05 s
    assert ext.temperature() == (22.0, 0.0)
    assert ext.log.count(f"< {BUSY_LINE}") >= 15
    assert emu.executed.count("M105") == 2  # no probe was needed


def test_garbage_on_the_line_is_logged_and_ignored(rig):
    emu, ext = rig()
    emu.inject("garbage")
    deadline = time.monotonic() + 3.0
    while not any("\ufffd" in e for e in ext.log):  # decoded with errors="replace"
        assert time.monotonic() < deadline, "the noise never arrived"
        assert ext.temperature() == (22.0, 0.0)
    assert ext.temperature() == (22.0, 0.0)


# -- resets and halts --------------------------------------------------------------------------------------------------


def test_a_reset_mid_session_is_device_reset_and_later_calls_are_refused(rig):
    emu, ext = rig()
    ext.set_temperature(200)
    emu.inject("reset")
    wait_for(lambda: emu.boots == 2)
    with pytest.raises(DeviceReset, match=r"reset mid-session \(External Reset\)"):
        ext.temperature()
    for call in (ext.temperature, lambda: ext.feed(1, 1), lambda: ext.set_temperature(0), ext.wait_idle):
        with pytest.raises(DeviceReset):
            call()
    ext.safe_off()  # does not raise
    assert emu.target_c == 0.0
    ext.connect()
    assert emu.boots == 3 and ext.temperature()[1] == 0.0


def test_a_reset_while_heating_is_device_reset(rig):
    emu, ext = rig(time_scale=0.01, boot_s=0.0)  # M109 takes ~0.3 s of wall time
    timer = threading.Timer(0.1, emu.inject, ("reset",), {"reason": "watchdog"})
    timer.start()
    try:
        with pytest.raises(DeviceReset, match="Watchdog Reset"):
            ext.set_temperature(200, wait=True, timeout_s=5)
    finally:
        timer.cancel()


def test_thermal_runaway_is_device_halted_with_the_reason_until_connect(rig):
    emu, ext = rig()
    ext.set_temperature(200, wait=True, timeout_s=5)
    emu.inject("thermal_runaway")
    wait_for(lambda: emu.halted)
    with pytest.raises(DeviceHalted, match="Thermal Runaway") as err:
        ext.temperature()
    assert err.value.device == ext.name
    assert ext.halt_reason is not None and ext.halt_reason.startswith("Thermal Runaway, system stopped!")
    assert "< Error:Printer halted. kill() called!" in ext.log
    for call in (ext.temperature, lambda: ext.feed(1, 1), lambda: ext.set_temperature(0), ext.wait_idle):
        with pytest.raises(DeviceHalted, match="Thermal Runaway"):
            call()
    ext.safe_off()  # does not raise: the heater is already off
    ext.connect()  # the operator reset the board: here the reopen resets it
    assert not emu.halted and ext.halt_reason is None
    assert ext.temperature()[1] == 0.0


def test_heating_failed_during_m109_is_device_halted(rig):
    emu, ext = rig()
    emu.inject("heater_failure")
    with pytest.raises(DeviceHalted, match="Heating failed"):
        ext.set_temperature(200, wait=True, timeout_s=5)
    assert emu.halted


def test_an_open_thermocouple_is_named_with_its_maxtemp_halt(rig):
    emu, ext = rig()
    emu.inject("thermocouple_open")
    wait_for(lambda: emu.halted)
    with pytest.raises(DeviceHalted, match=r"MAXTEMP triggered.*MAX31855 Fault"):
        ext.temperature()


def test_mintemp_is_device_halted(rig):
    emu, ext = rig()
    emu.inject("mintemp")
    ext.set_temperature(200)  # acknowledged; the halt follows at once
    with pytest.raises(DeviceHalted, match="MINTEMP triggered"):
        ext.temperature()


# -- safe_off ----------------------------------------------------------------------------------------------------------


def test_safe_off_turns_the_heater_off_and_stops_the_feed(rig):
    emu, ext = rig()
    ext.set_temperature(200)
    ext.safe_off()
    assert emu.target_c == 0.0
    assert emu.executed[-2:] == ["M410", "M104 S0"]
    assert any("acknowledged" in e for e in ext.log)
    assert ext.temperature() == (22.0, 0.0)


def test_safe_off_during_a_feed_quick_stops_it(rig):
    emu, ext = rig(time_scale=0.05, emergency_parser=True, min_extrude_temp_c=0.0, driver={"reply_timeout_s": 0.3})
    ext.set_temperature(200)
    ext.feed(50, 1)  # 50 s of firmware time, 2.5 s of wall time
    with pytest.raises(DriverTimeout):
        ext.wait_idle(timeout_s=0.2)
    ext.safe_off()  # M108 (M400 is in flight), M410, M104 S0 at once; the emergency parser acts on M410
    assert emu.target_c == 0.0
    assert emu.executed[-3:] == ["M108", "M410", "M104 S0"]
    assert emu.feed_mm_total < 25.0
    assert ext.temperature()[1] == 0.0


def test_safe_off_does_not_raise_once_the_port_is_gone(rig):
    emu, ext = rig()
    emu.stop()
    ext.safe_off()
    assert any(e.startswith("# safe_off") for e in ext.log)
    with pytest.raises(ConnectionLost):
        ext.temperature()
    ext.safe_off()  # no link at all now


# -- firmware variants (docs/protocols/marlin.md, section 12) ----------------------------------------------------------


def test_a_firmware_that_sends_ok_before_the_output_loses_nothing(rig):
    emu, ext = rig(ok_before_output=True, time_scale=0.02, min_extrude_temp_c=0.0)
    assert "ok\n T:22.00 /0.00 @:0" in "\n".join(emu.sent)  # the ok first, the report after it
    assert ext.ok_before_output
    assert ext.firmware.startswith("FIRMWARE_NAME:Marlin ") and ext.capabilities["THERMAL_PROTECTION"]
    assert ext.last_temperature_c == (22.0, 0.0)
    reports: list[tuple[float, float]] = []
    ext.set_temperature(100, wait=True, timeout_s=10, progress=lambda c, t: reports.append((c, t)))
    assert emu.hotend_c == pytest.approx(100.0, abs=0.01)  # M109's ok came before its wait: the wait was waited for
    assert len(reports) > 5 and reports[-1] == (100.0, 100.0)
    assert ext.temperature() == (100.0, 100.0)
    ext.feed(20, 20)  # 1 s of firmware time, 20 ms of wall time
    ext.wait_idle(timeout_s=5)  # M400's ok comes before its wait: the M105 after it comes after the moves
    assert emu.feed_mm_total == pytest.approx(20.0)


@pytest.mark.parametrize("style", ["marlin1", "repetier"])
def test_reports_without_a_target_connect_and_report_heat_up_progress_as_it_comes(rig, style):
    emu, ext = rig(report_style=style, time_scale=0.02)  # M109 to 200 degC: about 0.5 s of wall time
    current, target = ext.temperature()
    assert current == 22.0
    assert math.isnan(target) if style == "repetier" else target == 0.0  # Repetier's reports name no target
    times: list[float] = []
    reports: list[tuple[float, float]] = []

    def progress(c: float, t: float) -> None:
        times.append(time.monotonic())
        reports.append((c, t))

    ext.set_temperature(200, wait=True, timeout_s=10, progress=progress)
    progress_lines = [line for line in emu.sent if line.startswith("T:") and " E:0" in line]
    assert len(progress_lines) > 10  # `T:150.0 E:0 W:?`: no target in them
    assert len(reports) >= len(progress_lines) and all(t == 200.0 for _, t in reports)
    assert [c for c, _ in reports] == sorted(c for c, _ in reports) and reports[0][0] < 30.0
    assert times[len(times) // 2] < times[-1] - 0.1  # reported while M109 waited, not all at its end
    assert ext.temperature() == (200.0, 200.0)
    if style == "repetier":
        assert "TargetExtr0:200" in emu.sent


def test_wait_idle_waits_through_a_silent_m400_for_the_queued_feed(rig):
    """No keep-alives during M400 (``busy_interval_s=0``): silence is expected as long as the feed runs."""
    emu, ext = rig(time_scale=0.05, busy_interval_s=0.0, min_extrude_temp_c=0.0, driver={"reply_timeout_s": 0.2})
    ext.feed(30, 1)  # 30 s of firmware time, 1.5 s of wall time: far more than twice the reply timeout
    start = time.monotonic()
    ext.wait_idle(timeout_s=20)
    assert time.monotonic() - start > 1.0
    assert emu.feed_mm_total == pytest.approx(30.0)
    assert emu.executed[-1] == "M400"  # no probe was needed
    ext.feed(30, 1)
    start = time.monotonic()
    with pytest.raises(DriverTimeout, match=r"did not finish within 0\.5 s \(M400 still pending; about 29\.\d s"):
        ext.wait_idle(timeout_s=0.5)  # the caller's timeout, not the reply timeout's
    assert 0.45 < time.monotonic() - start < 0.9
    assert ext.temperature() == (22.0, 0.0)  # the late ok of M400 is matched first: no timeout either
    assert emu.feed_mm_total == pytest.approx(60.0)


def test_a_board_silent_beyond_the_queued_feed_is_probed_then_a_timeout(rig):
    emu, ext = rig(time_scale=0.05, busy_interval_s=0.0, min_extrude_temp_c=0.0, driver={"reply_timeout_s": 0.2})
    ext.feed(2, 2)  # 1 s of firmware time, 50 ms of wall time; the driver expects at most 2 s of it
    emu.inject("silence", seconds=4.0)  # then the board stalls
    start = time.monotonic()
    with pytest.raises(DriverTimeout, match="nor to an M105 probe"):
        ext.wait_idle(timeout_s=60)
    assert 2.0 < time.monotonic() - start < 3.5  # the feed's time (twice its rate's), then the probe's


@pytest.mark.parametrize(
    ("style", "words"),
    [
        ("marlin", r"Thermal Runaway, system stopped!"),
        ("repetier", r"fatal:Thermal Runaway - Printer stopped and heaters disabled"),
        ("klipper", r"Heater extruder not heating at expected rate"),
    ],
)
def test_halts_of_marlin_repetier_and_klipper_are_device_halted_with_the_firmwares_words(rig, style, words):
    emu, ext = rig(halt_style=style, min_extrude_temp_c=0.0)
    ext.set_temperature(200, wait=True, timeout_s=5)
    emu.inject("thermal_runaway")
    wait_for(lambda: emu.halted)
    with pytest.raises(DeviceHalted, match=words):
        ext.feed(5, 5)
    assert ext.fed_mm_total == 0.0  # the feed is not counted as done
    with pytest.raises(DeviceHalted, match=words):
        ext.temperature()
    ext.safe_off()
    assert "> M104 S0" in ext.log  # sent after a halt too: a Repetier or Klipper board may not have switched off


def test_a_wrong_baud_rate_is_a_clear_error_within_the_reply_timeout(rig):
    emu, ext = rig(
        connect=False, baud=250000, enforce_baud=True, driver={"reply_timeout_s": 0.5, "boot_timeout_s": 2.0}
    )
    start = time.monotonic()
    with pytest.raises(ProtocolError, match=r"no Marlin reply at 115200 baud on /dev/pts/\d+ .*is the baud rate right"):
        ext.connect()
    assert time.monotonic() - start < 1.0
    assert emu.garbled_bytes > 0  # the board never understood a line either: all it ran is junk
    assert not any(c[:1].isascii() for c in emu.executed) and emu.target_c == 0.0
    time.sleep(0.1)  # so that the board sees the port closed: the next open resets it
    good = MarlinExtruder(emu.device, baud=250000, **FAST_DRIVER)
    try:
        good.connect()
        assert good.banner_seen and good.temperature() == (22.0, 0.0)
    finally:
        good.close()


def test_a_flood_of_bytes_at_connect_is_a_clear_error_and_says_the_heater_could_not_be_switched_off(rig):
    emu, first = rig(banner=False, driver={"boot_timeout_s": 0.2})
    first.set_temperature(200)  # an earlier session left a target
    first.close()
    emu.inject("flood", seconds=5.0)
    ext = MarlinExtruder(emu.device, reply_timeout_s=0.5, boot_timeout_s=0.2)
    start = time.monotonic()
    try:
        with pytest.raises(ProtocolError, match="bytes of noise: is the baud rate right") as err:
            ext.connect()
    finally:
        ext.close()
    assert time.monotonic() - start < 1.5
    assert "the heater could not be switched off" in str(err.value)
    assert emu.target_c == 200.0  # as the error says


def test_a_flood_mid_session_is_a_protocol_error_then_the_session_goes_on(rig):
    emu, ext = rig(driver={"reply_timeout_s": 0.5})
    ext.set_temperature(150)
    emu.inject("flood", seconds=1.5)
    start = time.monotonic()
    with pytest.raises(ProtocolError, match="noise"):
        ext.temperature()
    assert time.monotonic() - start < 1.0
    time.sleep(1.2)  # the flood ends
    ext.safe_off()
    assert emu.target_c == 0.0
    assert ext.temperature() == (22.0, 0.0)


def test_a_failed_handshake_switches_the_heater_off_and_says_so(scripted):
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        return ["ok T:twenty /0.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer, connect=False)
    with pytest.raises(ProtocolError, match=r"does not parse; the heater was switched off \(M104 S0 acknowledged\)"):
        ext.connect()
    assert seen[-1] == numbered(4, "M104 S0")


def test_every_exchange_has_a_deadline_whatever_arrives(rig):
    emu, ext = rig(time_scale=0.05, busy_interval_s=1.0, driver={"reply_timeout_s": 0.3, "exchange_timeout_s": 1.0})
    emu.inject("busy", seconds=1000.0)  # keep-alives every 50 ms for ever
    start = time.monotonic()
    with pytest.raises(DriverTimeout, match=r"within 1\.0 s \(the exchange's deadline\).*busy: processing"):
        ext.temperature()
    assert 0.9 < time.monotonic() - start < 1.5


def test_a_resend_of_a_line_that_ran_resynchronises_instead_of_running_it_again(scripted):
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        if wire == numbered(4, "G1 E5 F300") and seen.count(wire) == 1:
            return ["Error: expected line 3 got 4", "Resend:3", "ok"]  # OctoPrint's trigger_resend_lineno
        return ["ok T:200.00 /200.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer)
    ext.feed(5, 5)
    assert seen[3:] == [
        numbered(3, "M105"),
        numbered(4, "G1 E5 F300"),
        numbered(3, "M110 N3"),
        numbered(4, "G1 E5 F300"),
    ]
    assert ext.fed_mm_total == 5.0
    assert ext.temperature() == (200.0, 200.0)
    assert not any("firmware error" in e for e in ext.log)


def test_a_line_number_error_without_resend_is_probed_at_once_and_not_kept_as_a_firmware_error(scripted):
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        if wire == numbered(4, "M105") and seen.count(wire) == 1:
            return ["Error: No Line Number with checksum, Last Line: 3"]  # the line dropped, no Resend, no ok
        if wire == numbered(5, "M105") and seen.count(wire) == 1:
            return ["Error: expected line 4 got 5", "Resend:4", "ok"]
        if wire == numbered(6, "M104 S0"):
            return ["Error:Printer halted. kill() called!"]
        return ["ok T:22.00 /0.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer, reply_timeout_s=3.0, resend_ok_grace_s=0.2)
    start = time.monotonic()
    assert ext.temperature() == (22.0, 0.0)
    assert time.monotonic() - start < 1.0  # well within the reply timeout
    assert seen[4:] == [numbered(4, "M105"), numbered(5, "M105"), numbered(4, "M105"), numbered(5, "M105")]
    with pytest.raises(DeviceHalted) as err:
        ext.set_temperature(0)
    assert "expected line" not in str(err.value) and "Line Number" not in str(err.value)


def test_a_probe_answered_late_after_it_was_given_up_on_is_not_taken_for_the_next_commands_ok(scripted):
    seen: list[str] = []

    def answer(wire: str) -> list[str]:
        seen.append(wire)
        if wire == numbered(4, "G1 E5 F300"):
            time.sleep(0.5)  # longer than the reply timeout: the driver probes
            return ["ok"]
        if wire == numbered(5, "M105"):
            time.sleep(0.5)  # the probe's answer comes after the driver gave up on it
            return ["ok T:11.00 /0.00 @:0"]
        return ["ok T:22.00 /100.00 @:0" if " M105*" in wire else "ok"]

    ext = scripted(answer, reply_timeout_s=0.3)
    ext.feed(5, 5)
    assert any("no ok is owed for it any more" in e for e in ext.log)
    ext.set_temperature(100)  # the probe's late `ok T:11.00` comes while this is in flight
    assert any("the late answer of a probe given up on: 'ok T:11.00 /0.00 @:0'" in e for e in ext.log)
    assert ext.temperature() == (22.0, 100.0)  # every ok went to its own line
    assert seen[-2:] == [numbered(6, "M104 S100"), numbered(7, "M105")]
