"""The Marlin firmware emulator, seen through the real ``serial.Serial`` on its pty.

What it plays is described in its module docstring; the protocol and its variants in ``docs/protocols/marlin.md``.
"""

from __future__ import annotations

import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import serial
from helpers import cli_process

from drivers.emulators.marlin_firmware import (
    BUSY_LINE,
    COLD_EXTRUSION_LINE,
    GARBAGE,
    HALT_LINE,
    KLIPPER_STATE_LINE,
    LONG_EXTRUSION_LINE,
    MarlinEmulator,
    banner_lines,
    checksum,
    garble,
    host_baud,
    main,
    numbered,
)

REPO = Path(__file__).resolve().parents[3]
QUIET_S = 0.1  # how long "no reply" is watched
M105_REPLY = re.compile(r"ok T:-?\d+\.\d{2} /\d+\.\d{2} @:\d+")
REPORT = re.compile(r" T:-?\d+\.\d{2} /\d+\.\d{2} @:\d+")
M109_REPORT = re.compile(r" T:-?\d+\.\d{2} /\d+\.\d{2} @:\d+ W:(\?|\d+)")
HELLO = "N0 M110 N0*125"


# -- helpers -----------------------------------------------------------------------------------------------------------


class Host:
    """A minimal host on the real pyserial: whole lines in, lines out, every read with a deadline."""

    def __init__(self, device: str) -> None:
        self.port = serial.Serial(device, 115200, timeout=0.02)
        self._buf = b""

    def close(self) -> None:
        self.port.close()

    def send(self, *lines: str) -> None:
        self.port.write("".join(line + "\n" for line in lines).encode("latin-1"))

    def raw(self, data: bytes) -> None:
        self.port.write(data)

    def line(self, timeout: float = 3.0) -> str:
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buf:
            if time.monotonic() > deadline:
                raise AssertionError(f"no line within {timeout} s (partial {self._buf!r})")
            self._buf += self.port.read(self.port.in_waiting or 1)
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("latin-1")

    def lines(self, count: int, timeout: float = 3.0) -> list[str]:
        return [self.line(timeout) for _ in range(count)]

    def until(self, match: str | Callable[[str], bool], timeout: float = 3.0) -> list[str]:
        """Every line up to and including the first that equals (or satisfies) ``match``."""
        test = match if callable(match) else (lambda line: line == match)
        out: list[str] = []
        deadline = time.monotonic() + timeout
        while True:
            out.append(self.line(max(0.01, deadline - time.monotonic())))
            if test(out[-1]):
                return out

    def quiet(self, seconds: float = QUIET_S) -> bytes:
        """Whatever arrives within ``seconds`` (expected: nothing)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._buf += self.port.read(self.port.in_waiting or 1)
        out, self._buf = self._buf, b""
        return out

    def ask(self, line: str, timeout: float = 3.0) -> list[str]:
        """Send one line; every line up to its ``ok`` (or a line starting with ``ok``)."""
        self.send(line)
        return self.until(lambda reply: reply.startswith("ok"), timeout)

    def banner(self, reason: str = "power") -> list[str]:
        """The banner, and whatever came before its ``start`` (expected: nothing)."""
        before = self.until("start")
        return [*before, *self.lines(len(banner_lines(reason)) - 1)]

    def hello(self) -> None:
        assert self.ask(HELLO) == ["ok"]


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


@pytest.fixture
def emu() -> Iterator[MarlinEmulator]:
    with MarlinEmulator(time_scale=0.0) as emulator:
        yield emulator
    assert emulator.error is None


@pytest.fixture
def host(emu: MarlinEmulator) -> Iterator[Host]:
    h = Host(emu.device)
    try:
        assert h.banner() == banner_lines("power")
        h.hello()
        yield h
    finally:
        h.close()


def connect(emu: MarlinEmulator, reason: str = "power") -> Host:
    h = Host(emu.device)
    assert h.banner() == banner_lines(reason)
    h.hello()
    return h


def heat(h: Host, celsius: int = 200) -> list[str]:
    lines = h.ask(f"M109 S{celsius}")
    assert lines[-1] == "ok"
    return lines


# -- framing, line numbers, checksums ----------------------------------------------------------------------------------


NOTE_EXAMPLES = ("N3 T0*57", "N4 G92 E0*67", "N5 G28*22", "N0 M110 N0*125", "N-1 M110 N-1*125", "N1 M105*38")


@pytest.mark.parametrize("wire", [*NOTE_EXAMPLES, "N24 G1 X120.405 Y76.035 E2.23535*97"])
def test_checksum_matches_the_notes_worked_examples(wire):
    line, _, value = wire.partition("*")
    assert checksum(line) == int(value)
    n, _, command = line.partition(" ")
    assert numbered(int(n[1:]), command) == wire


def test_banner_after_the_host_opens_then_hello(emu):
    h = Host(emu.device)
    try:
        lines = h.banner()
        assert lines == banner_lines("power")
        assert lines[0] == "start" and lines[1] == "echo:PowerUp"
        assert h.ask(HELLO) == ["ok"]
        assert emu.received == [HELLO]
        assert emu.executed == ["M110 N0"]
        assert emu.connected and emu.boots == 1
    finally:
        h.close()


def test_bytes_sent_while_the_board_boots_are_lost():
    with MarlinEmulator(time_scale=0.0, boot_s=0.0) as emu:
        h = Host(emu.device)
        try:
            h.send(HELLO)  # before the banner: the bootloader eats it
            assert h.banner() == banner_lines("power")
            assert h.quiet() == b""
            assert emu.received == []
            h.hello()
        finally:
            h.close()


def test_numbered_lines_with_checksums_are_accepted(emu, host):
    assert host.ask("N1 M105*38") == ["ok T:22.00 /0.00 @:0"]
    assert host.ask(numbered(2, "G92 E0")) == ["ok"]
    assert host.ask("M105*99") == ["ok T:22.00 /0.00 @:0"]  # a checksum on an unnumbered line is ignored
    assert host.ask("M105") == ["ok T:22.00 /0.00 @:0"]  # unnumbered lines never move the counter
    assert host.ask(numbered(3, "M105"))[-1].startswith("ok T:")
    assert emu.line_number == 3
    assert emu.executed == ["M110 N0", "M105", "G92 E0", "M105", "M105", "M105"]


def test_bad_checksum_gives_error_resend_ok_and_the_resent_line_is_taken(emu, host):
    assert host.ask("N1 M105*99") == ["Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok"]
    assert host.ask("N1 M105*38") == ["ok T:22.00 /0.00 @:0"]
    assert emu.executed == ["M110 N0", "M105"]


def test_numbered_line_without_checksum(host):
    assert host.ask("N1 M105") == ["Error:No Checksum with line number, Last Line: 0", "Resend: 1", "ok"]


def test_line_number_mismatch_asks_for_the_missing_line(host):
    assert host.ask(numbered(1, "M105"))[0].startswith("ok T:")
    assert host.ask(numbered(3, "M105")) == [
        "Error:Line Number is not Last Line Number+1, Last Line: 1",
        "Resend: 2",
        "ok",
    ]
    assert host.ask(numbered(1, "M105"))[0].startswith("Error:Line Number")  # a repeat is an error too


def test_m110_sets_the_line_number(emu, host):
    assert host.ask(numbered(101, "M110 N100")) == ["ok"]  # M110 skips the sequence check
    assert host.ask(numbered(101, "M105"))[0].startswith("ok T:")
    assert host.ask("M110 N0") == ["ok"]
    assert host.ask(numbered(1, "M105"))[0].startswith("ok T:")
    assert host.ask("N-1 M110 N-1*125") == ["ok"]
    assert host.ask(numbered(0, "M105"))[0].startswith("ok T:")
    assert emu.line_number == 0
    assert host.ask(numbered(5, "M110")) == ["ok"]  # no N: 2.1.2 only takes the line's own number
    assert emu.line_number == 5


def test_a_burst_with_one_bad_line_reproduces_the_notes_transcript(emu, host):
    bad = "N2 M105*99"
    host.raw(("N1 M105*38\n" + bad + "\n" + numbered(3, "M105") + "\n" + numbered(4, "M105") + "\n").encode())
    assert host.lines(4) == [
        "Error:checksum mismatch, Last Line: 1",
        "Resend: 2",
        "ok",  # belongs to the rejected N2
        "ok T:22.00 /0.00 @:0",  # N1, queued before N2 was rejected
    ]
    assert host.quiet() == b""  # N3 and N4 were flushed
    assert emu.received == [HELLO, "N1 M105*38", bad]


def test_comments_are_stripped_before_the_checksum_and_empty_lines_ignored(emu, host):
    assert host.ask("N1 M105*38 ; poll the nozzle")[0].startswith("ok T:")
    host.raw(b"\r\n\n   \n; only a comment\n")
    assert host.quiet() == b""
    assert host.ask(numbered(2, "G92 E0") + "\r") == ["ok"]  # \r\n: the empty line after \r gets nothing
    assert host.quiet() == b""
    assert host.ask("N3 G1 E5 ;feed*71") == ["Error:No Checksum with line number, Last Line: 2", "Resend: 3", "ok"]
    assert "; only a comment" in emu.received


def test_characters_past_the_95th_are_dropped(host):
    command = "M117 " + "x" * 100
    assert host.ask(numbered(1, command))[0] == "Error:No Checksum with line number, Last Line: 0"
    assert host.ask(numbered(1, "M117 " + "x" * 80)) == ["ok"]


def test_unknown_commands_are_echoed_then_acknowledged(emu, host):
    assert host.ask("M9999") == ['echo:Unknown command: "M9999"', "ok"]
    assert host.ask("m105") == ['echo:Unknown command: "m105"', "ok"]  # commands are case-sensitive
    assert host.ask("T1") == ["echo:T1 Invalid extruder", "ok"]
    assert host.ask("M104 T1 S200") == ["echo:M104 Invalid extruder 1", "ok"]
    assert emu.target_c == 0


def test_advanced_ok_ok_without_resend_and_ignored_repeats():
    with MarlinEmulator(time_scale=0.0, advanced_ok=True, ok_after_resend=False, ignore_repeats=True) as emu:
        h = Host(emu.device)
        try:
            h.banner()
            assert h.ask(HELLO) == ["ok N0 P16 B3"]
            assert h.ask("M83") == ["ok P16 B3"]
            h.send("N1 M105*1")
            assert h.lines(2) == ["Error:checksum mismatch, Last Line: 0", "Resend: 1"]
            assert h.quiet() == b""  # the 2.0.x builds without an ok after Resend
            assert h.ask(numbered(1, "G92 E0")) == ["ok N1 P16 B3"]
            h.send(numbered(1, "G92 E0"), numbered(0, "G92 E0"))  # repeats of N and N-1 are dropped silently
            assert h.quiet() == b""
            assert h.ask(numbered(2, "G92 E0")) == ["ok N2 P16 B3"]
        finally:
            h.close()


# -- temperatures ------------------------------------------------------------------------------------------------------


def test_m105_reports_current_target_and_power(emu, host):
    assert M105_REPLY.fullmatch(host.ask("M105")[0])
    assert host.ask("M104 S210") == ["ok"]
    assert host.ask("M105") == ["ok T:22.00 /210.00 @:127"]  # time stands still at time_scale 0
    assert host.ask("M104 S300") == ["ok"]
    assert emu.target_c == 260.0  # clamped to HEATER_0_MAXTEMP - HOTEND_OVERSHOOT
    assert host.ask("M104 S0") == ["ok"]
    assert host.ask("M105") == ["ok T:22.00 /0.00 @:0"]


def test_m109_reports_each_second_keeps_alive_every_two_and_oks_after_the_residency(emu, host):
    t0 = emu.model_time_s
    lines = heat(host, 200)
    reports = [line for line in lines if line.startswith(" T:")]
    busy = [line for line in lines if line == BUSY_LINE]
    assert all(M109_REPORT.fullmatch(line) for line in reports)
    assert len(reports) + len(busy) + 1 == len(lines)
    assert reports[0] == " T:22.00 /200.00 @:127 W:?"
    assert [r.rsplit("W:", 1)[1] for r in reports[-10:]] == [str(n) for n in range(9, -1, -1)]
    assert reports[-1].startswith(" T:200.00 /200.00 @:")
    elapsed = emu.model_time_s - t0  # 22 -> 200 degC on the first-order model (~28 s), then 10 s residency
    assert 35 < elapsed < 42
    assert len(reports) == pytest.approx(elapsed, abs=1.5)
    assert len(busy) == int(elapsed // 2)
    assert emu.hotend_c == 200.0 and emu.heater_pwm > 0
    assert host.ask("M109 S180") == ["ok"]  # already hotter: M109 S does not wait for cooling
    assert emu.target_c == 180


def test_m109_returns_as_soon_as_reached_without_residency():
    with MarlinEmulator(time_scale=0.0, residency_s=0.0, busy_interval_s=0.0) as emu:
        h = connect(emu)
        try:
            lines = heat(h, 200)
            assert BUSY_LINE not in lines  # M113 S0 / busy_interval_s=0: no keep-alives
            assert lines[-2].startswith(" T:") and "W:" not in lines[-2]
            assert emu.hotend_c == 200.0
        finally:
            h.close()


def test_m109_r_waits_for_cooling_too(emu, host):
    heat(host, 200)
    lines = host.ask("M109 R150", timeout=5)
    assert lines[-1] == "ok"
    assert any(line.startswith(" T:1") for line in lines)
    assert emu.hotend_c == pytest.approx(150.0, abs=1.0)


def test_m155_auto_reports_and_m113_sets_the_keepalive(emu, host):
    assert host.ask("M155 S1") == ["ok"]
    emu.advance(3.0)
    assert host.lines(3) == [" T:22.00 /0.00 @:0"] * 3
    assert host.ask("M155 S0") == ["ok"]
    assert host.ask("M113") == ["echo:M113 S2", "ok"]
    assert host.ask("M113 S1") == ["ok"]
    lines = host.ask("G4 S3")
    assert lines.count(BUSY_LINE) == 3


def test_the_heater_keeps_heating_after_the_host_closes_the_port():
    with MarlinEmulator(time_scale=0.0, banner=False) as emu:
        h = Host(emu.device)
        h.hello()
        assert h.ask("M104 S200") == ["ok"]
        h.close()
        wait_for(lambda: not emu.connected)
        emu.advance(60.0)
        assert emu.hotend_c == 200.0
        h = Host(emu.device)  # a board without auto-reset: no banner, the target survives
        try:
            assert h.quiet() == b""
            assert h.ask("M105")[0].startswith("ok T:200.00 /200.00 @:")
        finally:
            h.close()


# -- extrusion ---------------------------------------------------------------------------------------------------------


def test_relative_and_absolute_e_moves_update_position_and_feed(emu, host):
    heat(host)
    assert host.ask("M83") == ["ok"]
    assert emu.relative_e
    assert host.ask("G1 E5 F300") == ["ok"]
    assert host.ask("G1 E2.5") == ["ok"]
    assert emu.e_mm == 7.5
    assert emu.feed_mm_total == 0.0  # queued, not run: no time has passed
    assert host.ask("M400") == ["ok"]
    assert emu.feed_mm_total == pytest.approx(7.5)
    assert host.ask("M82") == ["ok"]
    assert host.ask("G92 E0") == ["ok"]
    assert host.ask("G1 E10 F1500") == ["ok"]
    assert host.ask("M221 S50") == ["ok"]
    assert host.ask("G1 E20") == ["ok"]  # +10 mm at 50 % flow
    assert host.ask("M400") == ["ok"]  # 10 mm at 25 mm/s, then 5 mm: 0.6 s, no keep-alive

    assert emu.e_mm == 20.0
    assert emu.feed_mm_total == pytest.approx(22.5)
    assert host.ask("M114") == ["X:0.00 Y:0.00 Z:0.00 E:20.00 Count X:0 Y:0 Z:0", "ok"]


def test_cold_extrusion_is_refused_but_acknowledged_and_the_position_advances(emu, host):
    assert host.ask("M83") == ["ok"]
    assert host.ask("G1 E5 F300") == [COLD_EXTRUSION_LINE, "ok"]
    assert COLD_EXTRUSION_LINE == "echo: cold extrusion prevented"
    assert host.ask("M104 S220") == ["ok"]
    assert host.ask("G1 E5") == [COLD_EXTRUSION_LINE, "ok"]  # the current reading counts, not the target
    assert host.ask("M400") == ["ok"]
    assert emu.e_mm == 10.0 and emu.feed_mm_total == 0.0
    assert host.ask("M302") == ["echo:Cold extrudes are disabled (min temp 170C)", "ok"]
    assert host.ask("M302 P1") == ["ok"]
    assert host.ask("M302") == ["echo:Cold extrudes are enabled (min temp 170C)", "ok"]
    assert host.ask("G1 E5") == ["ok"]
    assert host.ask("M400") == ["ok"]
    assert emu.feed_mm_total == 5.0


def test_too_long_extrusion_is_refused(emu, host):
    heat(host)
    assert host.ask("M83") == ["ok"]
    assert host.ask("G1 E250 F1500") == [LONG_EXTRUSION_LINE, "ok"]
    assert LONG_EXTRUSION_LINE == "echo: too long extrusion prevented"
    assert emu.e_mm == 250.0
    assert host.ask("G1 E200") == ["ok"]  # the limit itself is allowed
    assert host.ask("M400") == [BUSY_LINE] * 4 + ["ok"]  # 8 s at 25 mm/s
    assert emu.feed_mm_total == 200.0


def test_m400_waits_for_the_moves_with_keepalives(emu, host):
    heat(host)
    host.ask("M83")
    t0 = emu.model_time_s
    assert host.ask("G1 E20 F60") == ["ok"]  # 20 mm at 1 mm/s: acknowledged when queued
    lines = host.ask("M400")
    assert lines == [BUSY_LINE] * 10 + ["ok"]
    assert emu.model_time_s - t0 == pytest.approx(20.0)
    assert emu.feed_mm_total == pytest.approx(20.0)


def test_a_full_planner_blocks_the_next_move(emu, host):
    heat(host)
    host.ask("M83")
    t0 = emu.model_time_s
    for _ in range(16):
        assert host.ask("G1 E1 F60") == ["ok"]
    assert emu.model_time_s == t0
    assert host.ask("G1 E1") == ["ok"]  # waits for the first block to finish
    assert emu.model_time_s - t0 == pytest.approx(1.0)
    assert host.ask("M400")[-1] == "ok"
    assert emu.model_time_s - t0 == pytest.approx(17.0)
    assert emu.feed_mm_total == pytest.approx(17.0)


def test_g4_dwells(emu, host):
    t0 = emu.model_time_s
    assert host.ask("G4 S5") == [BUSY_LINE, BUSY_LINE, "ok"]
    assert emu.model_time_s - t0 == pytest.approx(5.0)


def test_m115_reports_capabilities(host):
    lines = host.ask("M115")
    assert lines[0].startswith("FIRMWARE_NAME:Marlin ")
    assert {"Cap:AUTOREPORT_TEMP:1", "Cap:EMERGENCY_PARSER:0", "Cap:THERMAL_PROTECTION:1"} <= set(lines)
    assert lines[-1] == "ok"


# -- injected faults ---------------------------------------------------------------------------------------------------


def test_corrupt_gives_a_checksum_error_and_resend(emu, host):
    emu.inject("corrupt")
    assert host.ask("N1 M105*38") == ["Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok"]
    assert emu.received[-1] != "N1 M105*38"
    assert host.ask("N1 M105*38")[0].startswith("ok T:")


def test_lose_makes_the_next_line_a_mismatch_or_leaves_the_host_waiting(emu, host):
    emu.inject("lose")
    host.send(numbered(1, "M105"))
    assert host.quiet() == b""  # nothing follows: the host times out
    assert host.ask(numbered(2, "M105")) == [
        "Error:Line Number is not Last Line Number+1, Last Line: 0",
        "Resend: 1",
        "ok",
    ]
    assert host.ask(numbered(1, "M105"))[0].startswith("ok T:")
    assert numbered(1, "M105") in emu.received


def test_reset_prints_the_banner_and_forgets_everything(emu, host):
    heat(host)
    for line in ("M83", "G92 E5", numbered(1, "M105")):
        assert host.ask(line)[-1].startswith("ok")
    emu.inject("reset")
    assert host.banner("external") == banner_lines("external")
    assert banner_lines("external")[1] == "echo: External Reset"
    assert (emu.target_c, emu.e_mm, emu.relative_e, emu.line_number) == (0.0, 0.0, False, 0)
    assert 190 < emu.hotend_c < 200  # the nozzle itself is still hot (it cooled while the board booted)
    assert re.fullmatch(r"ok T:19\d\.\d\d /0\.00 @:0", host.ask(numbered(1, "M105"))[0])


def test_reset_during_m109_abandons_it_without_ok():
    with MarlinEmulator(time_scale=0.01, boot_s=0.0) as emu:
        h = connect(emu)
        try:
            h.send("M109 S200")
            assert M109_REPORT.fullmatch(h.line())
            emu.inject("reset", reason="watchdog")
            lines = h.until("start")
            assert "ok" not in lines
            assert h.lines(len(banner_lines()) - 1) == banner_lines("watchdog")[1:]
            assert emu.target_c == 0.0
        finally:
            h.close()


def test_thermal_runaway_at_temperature_halts_the_board(emu, host):
    heat(host)
    emu.inject("thermal_runaway")
    assert host.lines(3) == [
        "Error:Thermal Runaway, system stopped! Heater_ID: 0",
        "echo:THERMAL RUNAWAY",
        HALT_LINE,
    ]
    assert emu.halted and emu.halt_reason == "Thermal Runaway"
    assert emu.target_c == 0.0 and emu.heater_pwm == 0
    host.send(numbered(1, "M105"), "M105", "M999")
    assert host.quiet() == b""  # the board neither reads nor answers


def test_thermal_runaway_while_heating_ends_m109_without_ok():
    with MarlinEmulator(time_scale=0.01) as emu:
        h = connect(emu)
        try:
            h.send("M109 S200")
            assert M109_REPORT.fullmatch(h.line())
            emu.inject("thermal_runaway")
            lines = h.until(HALT_LINE)
            assert "ok" not in lines
            assert lines[-3:-1] == ["Error:Thermal Runaway, system stopped! Heater_ID: 0", "echo:THERMAL RUNAWAY"]
            assert emu.halted
        finally:
            h.close()


def test_thermal_runaway_waits_for_the_heater_to_have_a_target(emu, host):
    emu.inject("thermal_runaway")
    assert host.ask("M105") == ["ok T:22.00 /0.00 @:0"]
    assert host.ask("M104 S200") == ["ok"]
    assert host.lines(3)[0] == "Error:Thermal Runaway, system stopped! Heater_ID: 0"


def test_heater_failure_while_heating_is_heating_failed(emu, host):
    emu.inject("heater_failure")
    t0 = emu.model_time_s
    host.send("M109 S200")
    lines = host.until(HALT_LINE)
    assert lines[-3:] == ["Error:Heating failed, system stopped! Heater_ID: 0", "echo:Heating Failed", HALT_LINE]
    assert "ok" not in lines and BUSY_LINE in lines
    assert emu.model_time_s - t0 == pytest.approx(40.0, abs=0.2)  # WATCH_TEMP_PERIOD
    assert emu.halt_reason == "Heating failed"


def test_heater_failure_at_temperature_is_a_thermal_runaway_after_the_period(emu, host):
    heat(host)
    emu.inject("heater_failure")
    emu.advance(30.0)
    assert host.quiet() == b""
    emu.advance(15.0)  # > 4 degC below the target for 40 s
    assert host.lines(3)[0] == "Error:Thermal Runaway, system stopped! Heater_ID: 0"
    assert emu.hotend_c < 196


def test_mintemp_halts_once_the_heater_has_a_target(emu, host):
    emu.inject("mintemp")
    assert host.ask("M105") == ["ok T:-15.00 /0.00 @:0"]  # an open thermistor, heater off: only shown
    assert host.ask("M104 S200") == ["ok"]
    assert host.lines(3) == ["Error:MINTEMP triggered, system stopped! Heater_ID: 0", "echo:Err: MINTEMP", HALT_LINE]
    assert emu.halt_reason == "MINTEMP triggered"


def test_maxtemp_halts_at_once_and_persists_until_repaired(emu, host):
    emu.inject("maxtemp", reading_c=300.0)
    assert host.lines(3) == ["Error:MAXTEMP triggered, system stopped! Heater_ID: 0", "echo:Err: MAXTEMP", HALT_LINE]
    assert emu.halted and emu.hotend_c == 300.0
    emu.inject("reset")
    assert host.banner("external")[0] == "start"
    assert host.lines(3)[0].startswith("Error:MAXTEMP triggered")  # the sensor is still broken
    emu.inject("repair")
    emu.inject("reset")
    host.banner("external")
    assert host.ask(numbered(1, "M105")) == ["ok T:22.00 /0.00 @:0"]
    assert not emu.halted


def test_an_open_thermocouple_ends_in_maxtemp(emu, host):
    emu.inject("thermocouple_open")
    assert host.lines(4) == [
        "Error:Temp measurement error! MAX31855 Fault: (1) >> Open Circuit",
        "Error:MAXTEMP triggered, system stopped! Heater_ID: 0",
        "echo:Err: MAXTEMP",
        HALT_LINE,
    ]


def test_busy_makes_the_next_command_slow_with_keepalives(emu, host):
    emu.inject("busy", seconds=5.0)
    t0 = emu.model_time_s
    assert host.ask("M105") == [BUSY_LINE, BUSY_LINE, "ok T:22.00 /0.00 @:0"]
    assert emu.model_time_s - t0 == pytest.approx(5.0)
    assert host.ask("M105") == ["ok T:22.00 /0.00 @:0"]


def test_busy_keepalives_come_in_wall_time_when_time_runs():
    with MarlinEmulator(time_scale=0.05, busy_interval_s=1.0) as emu:
        h = connect(emu)
        try:
            emu.inject("busy", seconds=3.5)  # 0.175 s of wall time: keep-alives at 1, 2 and 3 s
            h.send("M105")
            assert h.lines(3) == [BUSY_LINE] * 3
            assert h.line().startswith("ok T:")
        finally:
            h.close()


def test_silence_stalls_the_board_then_it_answers(emu, host):
    emu.inject("silence", seconds=0.4)
    host.send("M105")
    assert host.quiet(0.25) == b""
    assert host.line(timeout=2.0) == "ok T:22.00 /0.00 @:0"


def test_garbage_is_a_line_of_noise(emu, host):
    emu.inject("garbage")
    deadline = time.monotonic() + 2.0
    data = b""
    while not data.endswith(b"\n") and time.monotonic() < deadline:
        data += host.port.read(64)
    assert data == GARBAGE
    assert host.ask("M105")[0].startswith("ok T:")


def test_inject_rejects_unknown_faults_and_arguments(emu):
    with pytest.raises(ValueError, match="unknown fault"):
        emu.inject("meltdown")
    with pytest.raises(TypeError, match="seconds"):
        emu.inject("corrupt", seconds=1)
    with pytest.raises(ValueError, match="reason"):
        emu.inject("reset", reason="cosmic ray")
    with pytest.raises(ValueError):
        MarlinEmulator(time_scale=-1)
    with pytest.raises(ValueError, match="report_style"):
        MarlinEmulator(report_style="smoothie")
    with pytest.raises(ValueError, match="halt_style"):
        MarlinEmulator(halt_style="grbl")


def test_flood_sends_a_stream_of_noise_then_the_board_answers(emu, host):
    emu.inject("flood", seconds=0.5, bytes_per_s=20000.0)
    data = b""
    deadline = time.monotonic() + 0.4
    while time.monotonic() < deadline:
        data += host.port.read(host.port.in_waiting or 1)
    assert len(data) > 4000 and data.count(b"\n") > 5  # lines of noise keep coming
    host.quiet(0.3)
    host.send("M105")
    assert host.until(lambda line: line.startswith("ok T:"))[-1] == "ok T:22.00 /0.00 @:0"


# -- firmware variants -------------------------------------------------------------------------------------------------


def test_ok_before_output_acknowledges_a_command_before_its_output():
    with MarlinEmulator(time_scale=0.0, residency_s=0.0, ok_before_output=True) as emu:
        h = connect(emu)
        try:
            assert h.ask(numbered(1, "M105")) == ["ok"]
            assert h.line() == " T:22.00 /0.00 @:0"
            assert h.ask(numbered(2, "M115")) == ["ok"]
            assert h.line().startswith("FIRMWARE_NAME:Marlin")
            h.until(lambda line: line.startswith("Cap:ARCS"))
            lines = h.ask(numbered(3, "M109 S60"))
            assert lines == ["ok"]  # before the wait
            after = h.until(lambda line: line.startswith(" T:60.00"))
            assert len(after) > 3 and emu.hotend_c == 60.0
        finally:
            h.close()


@pytest.mark.parametrize(
    ("style", "m105", "progress"),
    [
        ("marlin", "ok T:22.00 /0.00 @:0", re.compile(r" T:\d+\.\d{2} /60\.00 @:\d+")),
        ("marlin1", "ok T:22.00 /0.00 @:0", re.compile(r"T:\d+\.\d E:0")),
        ("repetier", "ok T:22.00 @:0", re.compile(r"T:\d+\.\d{2} E:0")),
    ],
)
def test_report_styles(style, m105, progress):
    with MarlinEmulator(time_scale=0.0, residency_s=0.0, report_style=style) as emu:
        h = connect(emu)
        try:
            assert h.ask("M105") == [m105]
            lines = h.ask("M109 S60")
            assert lines[-1] == "ok" and len(lines) > 3
            reports = [line for line in lines if line.startswith(("T:", " T:"))]
            assert reports and all(progress.fullmatch(line) for line in reports), reports
            assert ("TargetExtr0:60" in lines) == (style == "repetier")
            assert h.ask("M104 S0") == (["TargetExtr0:0", "ok"] if style == "repetier" else ["ok"])
        finally:
            h.close()


@pytest.mark.parametrize(
    ("style", "lines"),
    [
        ("marlin", ["Error:Thermal Runaway, system stopped! Heater_ID: 0", "echo:THERMAL RUNAWAY", HALT_LINE]),
        (
            "repetier",
            [
                "fatal:Thermal Runaway - Printer stopped and heaters disabled due to this error. Fix error and restart "
                "with M999."
            ],
        ),
        ("klipper", ["!! Heater extruder not heating at expected rate", KLIPPER_STATE_LINE]),
    ],
)
def test_halt_styles(style, lines):
    with MarlinEmulator(time_scale=0.0, halt_style=style) as emu:
        h = connect(emu)
        try:
            assert h.ask("M104 S200") == ["ok"]
            emu.inject("thermal_runaway")
            assert h.lines(len(lines)) == lines
            wait_for(lambda: emu.halted)
            assert emu.target_c == 0.0 and emu.heater_pwm == 0
            h.send("M105")
            assert h.quiet() == b""  # halted: silent until a reset
        finally:
            h.close()


@pytest.mark.parametrize("rate", [9600, 115200, 250000])
def test_host_baud_reads_the_rate_the_host_opened_the_pty_at(emu, rate):
    port = serial.Serial(emu.device, rate, timeout=0.02)
    try:
        assert host_baud(emu._master) == rate  # type: ignore[arg-type]
    finally:
        port.close()


def test_enforce_baud_garbles_both_ways_at_another_rate():
    with MarlinEmulator(time_scale=0.0, baud=250000, enforce_baud=True) as emu:
        port = serial.Serial(emu.device, 115200, timeout=0.05)
        try:
            data = b""
            deadline = time.monotonic() + 2.0
            while data.count(b"\n") < len(banner_lines()) and time.monotonic() < deadline:
                data += port.read(port.in_waiting or 1)
            assert data == garble("".join(line + "\n" for line in banner_lines()).encode())
            assert all(b >= 0x80 for b in data.replace(b"\n", b""))
            port.write(HELLO.encode() + b"\n")
            wait_for(lambda: emu.received)
            junk = garble(HELLO.encode()).decode("latin-1")
            assert emu.received == [junk] and emu.executed == [junk]  # a line of noise to the board too
            assert port.read(200).startswith(garble(b"echo:Unknown command"))
        finally:
            port.close()
        time.sleep(0.1)  # the board sees the port closed: the next open resets it
        port = serial.Serial(emu.device, 250000, timeout=0.05)  # the right rate works
        try:
            data = b""
            deadline = time.monotonic() + 2.0
            while b"start\n" not in data and time.monotonic() < deadline:
                data += port.read(port.in_waiting or 1)
            assert b"start\n" in data
        finally:
            port.close()


# -- halts and the emergency parser ------------------------------------------------------------------------------------


def test_m112_halts_and_reopening_the_port_resets_the_board(emu, host):
    host.send("M112")
    assert host.lines(2) == ["echo:M112 Shutdown", HALT_LINE]
    assert emu.halted and emu.halt_reason == "M112 Shutdown"
    host.send("M105")
    assert host.quiet() == b""
    host.close()
    wait_for(lambda: not emu.connected)
    h = connect(emu, "external")  # DTR reset on open
    try:
        assert not emu.halted
        assert h.ask("M105") == ["ok T:22.00 /0.00 @:0"]
    finally:
        h.close()


def test_without_emergency_parser_m112_waits_for_a_blocking_command():
    with MarlinEmulator(time_scale=0.01) as emu:
        h = connect(emu)
        try:
            h.send("M109 S200")
            assert M109_REPORT.fullmatch(h.line())
            h.send("M112")
            lines = h.until(HALT_LINE, timeout=5.0)
            assert lines[-3:] == ["ok", "echo:M112 Shutdown", HALT_LINE]  # M109 finished first
            assert emu.hotend_c == 200.0
        finally:
            h.close()


def test_with_emergency_parser_m112_acts_at_once():
    with MarlinEmulator(time_scale=0.01, emergency_parser=True) as emu:
        h = connect(emu)
        try:
            assert "Cap:EMERGENCY_PARSER:1" in h.ask("M115")
            h.send("M109 S200")
            assert M109_REPORT.fullmatch(h.line())
            h.send("N7 M112")  # a line number and no checksum are fine for the emergency parser
            lines = h.until(HALT_LINE)
            assert "ok" not in lines and lines[-2] == "echo:M112 Shutdown"
            assert emu.hotend_c < 200
        finally:
            h.close()


def test_with_emergency_parser_m108_ends_the_heat_wait():
    with MarlinEmulator(time_scale=0.01, emergency_parser=True) as emu:
        h = connect(emu)
        try:
            h.send("M109 S200")
            assert M109_REPORT.fullmatch(h.line())
            h.send("M108")
            assert h.until("ok")[-1] == "ok"  # M109's
            assert emu.hotend_c < 199 and emu.target_c == 200
            assert h.line() == "ok"  # the queued M108 is acknowledged too
            assert h.ask("M105")[-1].startswith("ok T:")
        finally:
            h.close()


def test_bytes_beyond_the_rx_buffer_are_lost_while_a_command_blocks():
    with MarlinEmulator(time_scale=0.05) as emu:
        h = connect(emu)
        try:
            h.send("G4 S4")  # 0.2 s of wall time, nothing read meanwhile
            wait_for(lambda: emu.executed[-1] == "G4 S4")
            h.send(*[f"M117 {'x' * 80}"] * 3)
            h.until("ok")
            wait_for(lambda: emu.rx_dropped > 0)
        finally:
            h.close()


# -- the port and the command line -------------------------------------------------------------------------------------


def test_a_board_without_auto_reset_keeps_its_state_across_reopens():
    with MarlinEmulator(time_scale=0.0, banner=False) as emu:
        h = Host(emu.device)
        assert h.quiet() == b""
        h.hello()
        assert h.ask(numbered(1, "M83")) == ["ok"]
        h.close()
        wait_for(lambda: not emu.connected)
        h = Host(emu.device)
        try:
            assert h.quiet() == b""
            assert h.ask(numbered(2, "M105"))[0].startswith("ok T:")  # the line counter survived
            assert emu.relative_e and emu.boots == 0
        finally:
            h.close()


def test_an_auto_reset_board_reboots_on_every_open(emu, host):
    assert host.ask("M104 S200") == ["ok"]
    host.close()
    wait_for(lambda: not emu.connected)
    h = connect(emu, "external")
    try:
        assert emu.target_c == 0.0 and emu.boots == 2
    finally:
        h.close()


def test_stop_disconnects_the_host(emu, host):
    emu.stop()
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            host.port.read(1)
            host.port.write(b"M105\n")
            time.sleep(0.01)


def test_cli_prints_its_device_serves_and_stops_on_sigterm(tmp_path):
    link = tmp_path / "ttyEXT0"
    emulator = "drivers.emulators.marlin_firmware"
    command = [sys.executable, "-m", emulator, "--time-scale", "0", "-v", "--link", str(link)]
    with cli_process(command, REPO) as proc:
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(timeout=10.0)
        assert lines, "the emulator printed nothing"
        match = re.fullmatch(r"device (/dev/pts/\d+)\n", lines[0])
        assert match, lines
        assert link.resolve() == Path(match[1])
        h = Host(str(link))
        try:
            assert h.banner() == banner_lines("power")
            assert h.ask("M105") == ["ok T:22.00 /0.00 @:0"]
        finally:
            h.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5.0) == 0
        assert "M105" in proc.stderr.read()
        assert not link.exists()


def test_cli_refuses_bad_input(capsys):
    assert main(["--time-scale", "-1"]) == 2
    assert capsys.readouterr().err.startswith("ValueError: ")
    with pytest.raises(SystemExit) as exit_:
        main(["--halt-style", "grbl"])  # the firmware variants are choices
    assert exit_.value.code == 2 and "invalid choice: 'grbl'" in capsys.readouterr().err
