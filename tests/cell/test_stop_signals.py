"""Stop signals and the ownership of a run folder, on real processes.

A dry run is started as its own process (``python -m cell.cli run ... --sim``) and sent SIGTERM, SIGHUP or
SIGINT at a chosen moment, read from its event log: while a part is held, and in the middle of a print
whose extruder is the Marlin emulator on a pseudo-terminal (the board's own record says whether the
heater went off). The run must end in Fault, safe, with its checkpoint and summary written and the exit
status ``128 + signal``; resumed, it must end with every part placed once.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import MINI

from cell.runs import RunFolderBusy, RunLock, RunStore

MINI_PRINT = "tests/data/mini_print.yaml"
ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow


def _start(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cell.cli", *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _events(run_dir: Path) -> list[dict]:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    return [json.loads(line) for line in lines if line.endswith("}")]


def _wait_for(runs: Path, proc: subprocess.Popen, done, timeout_s: float = 120.0) -> Path:
    """Wait until the run's event log satisfies ``done(events)``; returns the run folder."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"the run ended before the moment: {proc.communicate()}"
        folders = [p for p in runs.iterdir() if p.is_dir()] if runs.exists() else []
        if folders and done(_events(folders[0])):
            return folders[0]
        time.sleep(0.02)
    proc.kill()
    raise AssertionError("the moment never came")


def _finish(proc: subprocess.Popen) -> tuple[int, dict]:
    out, err = proc.communicate(timeout=120)
    assert out.strip(), err
    return proc.returncode, json.loads(out.strip().splitlines()[-1])


def _holding(events: list[dict]) -> bool:
    """A part is in the air: gripped, and not yet placed."""
    gripped = sum(e["event"] == "gripped" for e in events)
    placed = sum(e["event"] == "placed" for e in events)
    return gripped > placed


#: a dry run whose motions take a tenth of their time (a transfer of 8 simulated seconds takes 0.8 s):
#: the moment a part is in the air lasts long enough to be hit
PACED = ("--sim", "--seed", "4", "--json", "--frames", "none", "--time-scale", "0.1")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_while_a_part_is_held_ends_in_fault_holding_it_and_resume_places_it_once(tmp_path, sig):
    runs = tmp_path / "runs"
    proc = _start("run", MINI, *PACED, "--runs", str(runs))
    run_dir = _wait_for(runs, proc, _holding)
    proc.send_signal(sig)
    rc, s = _finish(proc)
    assert rc == 128 + sig
    assert s["state"] == "Fault" and s["stopped_by"] == signal.Signals(sig).name
    assert s["faults"] == [f"StopRequested: {signal.Signals(sig).name}"]
    ckpt = json.loads((run_dir / "checkpoint.json").read_text())
    assert ckpt["state"] == "Fault" and ckpt["progress"]["holding"] is not None
    assert json.loads((run_dir / "summary.json").read_text())["stopped_by"] == signal.Signals(sig).name
    assert not list(run_dir.glob("**/*.tmp"))
    (fault,) = [e for e in _events(run_dir) if e["event"] == "fault"]
    assert "motion stopped" in fault["safe"] and "vacuum held" in fault["safe"]
    assert ckpt["world"]["attached"] is not None  # the sim's truth: the part is still on the cups

    proc = _start("resume", str(run_dir), "--json")
    rc, r = _finish(proc)
    assert rc == 0 and r["state"] == "Done", r["faults"]
    assert r["placed"] == r["planned"] >= 4
    assert r["sim_truth"]["missing"] == [] and r["sim_truth"]["double_placed"] == []
    assert r["sim_truth"]["placement_error_mm"]["max"] <= 1.5


def test_a_second_signal_does_not_interrupt_the_safing(tmp_path):
    runs = tmp_path / "runs"
    proc = _start("run", MINI, *PACED, "--runs", str(runs))
    run_dir = _wait_for(runs, proc, _holding)
    proc.send_signal(signal.SIGTERM)
    for _ in range(20):  # an impatient supervisor
        if proc.poll() is not None:
            break
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.005)
    rc, s = _finish(proc)
    assert rc == 128 + signal.SIGTERM and s["state"] == "Fault"
    assert len(s["faults"]) == 1
    (fault,) = [e for e in _events(run_dir) if e["event"] == "fault"]
    assert "motion stopped" in fault["safe"] and "vacuum held" in fault["safe"]
    assert json.loads((run_dir / "checkpoint.json").read_text())["state"] == "Fault"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_stop_signal_mid_print_switches_the_boards_heater_off(tmp_path, sig):
    from drivers.emulators.marlin_firmware import MarlinEmulator

    runs = tmp_path / "runs"
    with MarlinEmulator(time_scale=0.0, residency_s=0.0, banner=False) as board:
        proc = _start(
            "run", MINI_PRINT, "--sim", "--json", "--frames", "none", "--runs", str(runs), "--extruder", board.device
        )
        run_dir = _wait_for(runs, proc, lambda ev: any(e["event"] == "heated" for e in ev))
        time.sleep(0.3)  # into the bead
        assert board.target_c > 150.0  # the heater is on now
        proc.send_signal(sig)
        rc, s = _finish(proc)
        assert rc == 128 + sig and s["state"] == "Fault"
        assert board.target_c == 0.0
        assert any(line.startswith("M104 S0") or " M104 S0" in line for line in board.executed)
    names = [e["event"] for e in _events(run_dir)]
    assert "extruder_off" in names
    (fault,) = [e for e in _events(run_dir) if e["event"] == "fault"]
    assert "heater off, feed stopped" in fault["safe"]
    assert json.loads((run_dir / "checkpoint.json").read_text())["state"] == "Fault"
    assert not list(run_dir.glob("**/*.tmp"))


def test_two_resumes_of_one_folder_cannot_run_together(tmp_path):
    runs = tmp_path / "runs"
    proc = _start("run", MINI, "--sim", "--seed", "4", "--json", "--fault", "drop_part@2", "--runs", str(runs))
    rc, s = _finish(proc)
    assert rc == 1
    run_dir = Path(s["run_dir"])
    first = _start("resume", str(run_dir), "--json")
    _wait_for(runs, first, lambda ev: any(e["event"] == "resume" for e in ev))
    second = _start("resume", str(run_dir), "--json")
    out, err = second.communicate(timeout=60)
    assert second.returncode == 2 and out == ""
    assert err.startswith("RunFolderBusy: ") and f"PID {first.pid}" in err and len(err.strip().splitlines()) == 1
    rc, r = _finish(first)
    assert rc == 0 and r["state"] == "Done"
    placed = [(e["task"], e["target"]) for e in _events(run_dir) if e["event"] == "placed"]
    assert len(placed) == len(set(placed)) == r["planned"]
    assert r["sim_truth"]["double_placed"] == []


def test_a_run_folder_has_one_owner_and_runs_started_together_get_folders_of_their_own(tmp_path):
    a = RunStore.create(tmp_path, "same")
    try:
        with pytest.raises(RunFolderBusy, match=f"PID {os.getpid()}"):
            RunLock(a.path)
        names = {a.path.name}
        others = [RunStore.create(tmp_path, "same") for _ in range(5)]
        names |= {o.path.name for o in others}
        assert len(names) == 6  # the same second: suffixed, never shared
        for o in others:
            o.close()
    finally:
        a.close()
    RunLock(a.path).release()  # released with the store
