"""The checkpoint's journal (:mod:`cell.journal`): what a reader gets back is what was written last, whatever
happened to the process in between."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.checkpoint import read_run_file
from cell.journal import JOURNAL, RECORD, CheckpointWriter, read_checkpoint
from cell.runs import RunError

ROOT = Path(__file__).resolve().parents[2]
MINI = ROOT / "tests" / "data" / "mini_panel.yaml"

keys = st.sampled_from(["state", "progress", "world", "boxes", "pose", "holding", "a", "b"])
leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 5),
    st.floats(-10, 10),
    st.text(max_size=3),
    st.lists(st.integers(), max_size=3),
)
records = st.recursive(leaves, lambda inner: st.dictionaries(keys, inner, max_size=4), max_leaves=12).filter(
    lambda r: isinstance(r, dict)
)


def read(folder: Path) -> object:
    return read_checkpoint(folder)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(records, st.booleans()), min_size=1, max_size=12), st.integers(1, 5))
def test_the_reader_gets_back_the_last_record_written(tmp_path_factory, writes, compact_every):
    folder = tmp_path_factory.mktemp("j")
    w = CheckpointWriter(folder, compact_every=compact_every)
    for record, durable in writes:
        w.write(record, durable)
        assert read(folder) == record
    w.close()
    assert not (folder / JOURNAL).exists() and read(folder) == writes[-1][0]


def sim_like(k: int) -> dict:
    """A record like a dry run's: a world of parts, one of which moves, and a progress that grows."""
    boxes = [
        {"material": "cladding_long", "pose": [[1.0, 0, 0, i], [0, 1, 0, 0], [0, 0, 1, 20], [0, 0, 0, 1]]}
        for i in range(30)
    ]
    boxes[k % 30]["pose"][0][3] = 1000.0 + k
    return {
        "state": ["Pick", "Verify", "Place"][k % 3],
        "progress": {"task": 0, "placements": [{"part": i, "error_mm": np.float64(0.1 * i)} for i in range(k // 3)]},
        "world": {"boxes": boxes, "clock_s": np.float64(1.5 * k), "attached": None if k % 2 else k},
    }


def test_a_journal_line_holds_what_changed_not_the_whole_record(tmp_path):
    w = CheckpointWriter(tmp_path)
    for k in range(20):
        w.write(sim_like(k))
    record_bytes = (tmp_path / RECORD).stat().st_size
    lines = (tmp_path / JOURNAL).read_text().splitlines()
    assert len(lines) == 19  # the first write is the whole record
    assert max(len(line) for line in lines) < record_bytes / 4
    assert read(tmp_path) == json.loads(json.dumps(sim_like(19), default=float))
    w.close()


def test_a_line_cut_short_by_a_kill_is_ignored_and_a_damaged_one_named(tmp_path):
    w = CheckpointWriter(tmp_path)
    for k in range(5):
        w.write(sim_like(k))
    w.close_journal()
    whole = (tmp_path / JOURNAL).read_bytes()
    (tmp_path / JOURNAL).write_bytes(whole + b'{"journal": "x", "set": [[["sta')  # the kill, mid-line
    assert read(tmp_path)["state"] == sim_like(4)["state"]
    lines = whole.split(b"\n")
    lines[1] = b'{"journal": 3'
    (tmp_path / JOURNAL).write_bytes(b"\n".join(lines))
    with pytest.raises(RunError, match=r"checkpoint\.jsonl line 2 is not JSON"):
        read(tmp_path)
    lines[1] = b'{"journal": "t", "set": [[[], 1]], "del": []}'
    (tmp_path / JOURNAL).write_bytes(b"\n".join(lines))
    with pytest.raises(RunError, match=r"checkpoint\.jsonl line 2 is not a checkpoint's change"):
        read(tmp_path)


def test_a_compaction_killed_between_its_two_steps_reads_the_new_record(tmp_path):
    w = CheckpointWriter(tmp_path, compact_every=3)
    for k in range(4):
        w.write(sim_like(k))  # the whole record, then three lines
    stale = (tmp_path / JOURNAL).read_bytes()  # the journal before the compaction
    assert stale.count(b"\n") == 3
    w.write(sim_like(4))  # compacts: a new record, a new journal
    w.close_journal()
    (tmp_path / JOURNAL).write_bytes(stale)  # as if killed before the journal was started afresh
    assert (tmp_path / JOURNAL).read_bytes() == stale
    assert read(tmp_path)["state"] == sim_like(4)["state"]
    assert read(tmp_path)["world"]["boxes"][4]["pose"][0][3] == 1004.0


@pytest.mark.slow
def test_a_dry_run_killed_mid_run_leaves_its_journal_and_resumes_from_it(tmp_path):
    runs = tmp_path / "runs"
    cmd = [sys.executable, "-m", "cell.cli", "run", str(MINI), "--sim", "--seed", "3", "--json", "--frames", "none"]
    proc = subprocess.Popen([*cmd, "--runs", str(runs)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        journals = list(runs.glob(f"*/{JOURNAL}"))
        if journals and journals[0].read_text().count("\n") >= 8:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    run_dir = journals[0].parent
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines() if line.endswith("}")]
    last_state = [e["dest"] for e in events if e["event"] == "transition"][-1]
    record = read(run_dir)
    assert record["state"] == last_state  # the journal has every transition the event log has
    base = read_run_file(run_dir, RECORD)
    assert base["progress"] != record["progress"] or base["state"] != record["state"]  # it was in the journal
    res = subprocess.run(
        [sys.executable, "-m", "cell.cli", "resume", str(run_dir), "--json"], cwd=ROOT, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert s["state"] == "Done" and s["placed"] == s["planned"]
    assert s["sim_truth"]["double_placed"] == [] and s["sim_truth"]["missing"] == []
    assert not (run_dir / JOURNAL).exists()
    assert read(run_dir)["progress"]["done"] is True
