"""MarlinExtruder against the Marlin firmware emulator on a pty, through the real ``serial.Serial``.

The protocol is the one of ``../shared/notes/marlin.md``; every wait in here has a timeout.
"""

from __future__ import annotations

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
    for bad in ("ok", "ok T:", "ok T:twenty /0.00", "ok T:22.00", "ok T:22.00 /", "ok T:nan /0", "ok B:60 /60"):
        assert parse_temperatures(bad) is None, bad


Script = Callable[[str], list[str]]


@pytest.fixture
def scripted() -> Iterator[Callable[[Script], MarlinExtruder]]:
    """``scripted(answer)``: a connected driver on ``socket://`` to a board that answers each wire line with
    ``answer(wire_line)`` (for the firmware variants the emulator does not play)."""
    servers: list[tuple[socket.socket, threading.Thread, MarlinExtruder]] = []

    def make(answer: Script) -> MarlinExtruder:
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
        ext = MarlinExtruder(f"socket://127.0.0.1:{server.getsockname()[1]}", reply_timeout_s=3.0, boot_timeout_s=0)
        servers.append((server, thread, ext))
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
