"""The irreversible act of a pick and place: a part let go at its target, and a run stopped around it.

Releasing is committed as an intent before the vacuum goes off. A run stopped between the release and its
record (a hard kill, a power cut: nothing is written) must find out on resume whether the part was let go,
by looking, and never place a second part on it. The sim's world is saved with the checkpoint, so a real
cell's world, which goes on after the last checkpoint, is made here by moving the sim world on as the
release did while the run's record stays at the intent.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cell.journal import read_checkpoint
from cell.run import resume_run, run_recipe

TWO = "tests/data/two_boards.yaml"
ROOT = Path(__file__).resolve().parents[2]


def _stopped_after_the_release(tmp_path: Path, part_there: bool) -> Path:
    """A run folder as a run killed just after letting go of the second board leaves it: the record at the
    release's intent, the world with the board on its target (or, ``part_there`` False, lost elsewhere)."""
    r = run_recipe(TWO, sim=True, seed=4, runs_root=tmp_path, frames="none")
    assert r.state == "Done" and r.summary["sim_truth"]["missing"] == []
    run_dir = Path(r.summary["run_dir"])
    ckpt = json.loads((run_dir / "checkpoint.json").read_text())
    progress = ckpt["progress"]
    last = progress["placements"].pop()
    assert last["target"] == 1
    progress.update(
        task=0,
        done=False,
        holding=last["material"],
        T_tcp_part=np.eye(4).tolist(),
        intent={"act": "release", "placement": last},
    )
    if not part_there:  # it fell off on the way: it lies far from every target
        world = ckpt["world"]
        board = next(b for b in world["boxes"] if np.allclose(np.array(b["T"])[:2, 3], last["planned"][:2], atol=5))
        T = np.array(board["T"])
        T[:3, 3] = [300.0, 900.0, 0.0]
        board["T"] = T.tolist()
    ckpt["state"] = "Place"
    (run_dir / "checkpoint.json").write_text(json.dumps(ckpt))
    return run_dir


def _events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def test_a_release_stopped_before_its_record_is_resolved_by_looking_and_not_placed_twice(tmp_path):
    run_dir = _stopped_after_the_release(tmp_path, part_there=True)
    r = resume_run(run_dir)
    assert r.state == "Done", r.summary["faults"]
    (resolved,) = [e for e in _events(run_dir) if e["event"] == "release_resolved"]
    assert resolved["placed"] is True and resolved["target"] == 1
    assert r.summary["placed"] == r.summary["planned"] == 2
    truth = r.summary["sim_truth"]
    assert truth["double_placed"] == [] and truth["missing"] == []
    assert not [e for e in _events(run_dir) if e["event"] == "gripped" and e["time"] > resolved["time"]]
    assert json.loads((run_dir / "checkpoint.json").read_text())["progress"]["intent"] is None


def test_a_release_whose_part_is_not_at_its_target_is_dropped_and_the_target_filled_once(tmp_path):
    run_dir = _stopped_after_the_release(tmp_path, part_there=False)
    r = resume_run(run_dir)
    assert r.state == "Done", r.summary["faults"]
    names = [e["event"] for e in _events(run_dir)]
    assert "part_lost" in names
    (resolved,) = [e for e in _events(run_dir) if e["event"] == "release_resolved"]
    assert resolved["placed"] is False
    truth = r.summary["sim_truth"]
    assert truth["double_placed"] == [] and truth["missing"] == [] and r.summary["placed"] == 2
    assert truth["placement_error_mm"]["max"] <= 1.5


def _start(*argv: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cell.cli", *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _transitions(run_dir: Path) -> int:
    path = run_dir / "events.jsonl"
    if not path.exists():
        return 0
    return sum('"event": "transition"' in line for line in path.read_text().splitlines())


def _reference_transitions(tmp_path: Path) -> int:
    r = run_recipe(TWO, sim=True, seed=4, runs_root=tmp_path / "ref", frames="none")
    assert r.state == "Done"
    return _transitions(Path(r.summary["run_dir"]))


@pytest.mark.slow
def test_a_dry_run_killed_at_every_transition_resumes_with_every_part_once_where_it_belongs(tmp_path):
    total = _reference_transitions(tmp_path)
    assert total >= 12
    for n in range(1, total):
        runs = tmp_path / f"kill{n}"
        # the mechanics of kill and resume, without the Rerun recording (a kill with it on: test_journal.py)
        proc = _start("run", TWO, "--sim", "--seed", "4", "--json", "--frames", "none", "--no-rrd", "--runs", str(runs))
        deadline = time.monotonic() + 120
        run_dir = None
        while proc.poll() is None and time.monotonic() < deadline:
            folders = list(runs.glob("*")) if runs.exists() else []
            if folders and _transitions(folders[0]) >= n:
                run_dir = folders[0]
                break
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        assert run_dir is not None, f"the run ended before transition {n}"
        if not (run_dir / "checkpoint.json").exists():
            continue  # killed before its first checkpoint: nothing was done, nothing to resume
        ckpt = read_checkpoint(run_dir)  # the record and its journal, as a resume reads them
        if ckpt["progress"]["done"]:
            continue
        res = _start("resume", str(run_dir), "--json", "--no-rrd")
        out, err = res.communicate(timeout=180)
        assert res.returncode == 0, (n, err)
        s = json.loads(out.strip().splitlines()[-1])
        assert s["state"] == "Done" and s["placed"] == s["planned"] == 2, (n, s["faults"])
        t = s["sim_truth"]
        assert t["double_placed"] == [] and t["missing"] == [] and t["parts_scored"] == 2, (n, t)
        assert t["placement_error_mm"]["max"] <= 1.5, (n, t)
