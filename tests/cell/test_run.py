"""End to end: dry runs of the example recipes, injected faults, and resume."""

import json

import pytest
from helpers import MINI, SPANDREL

from cell.cli import main
from vision.frame import Frame


def run_cli(capsys, *argv) -> tuple[int, dict]:
    capsys.readouterr()
    rc = main(list(argv))
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


@pytest.mark.slow
def test_the_spandrel_panel_dry_run_places_every_part(tmp_path, capsys):
    rc, s = run_cli(capsys, "run", SPANDREL, "--sim", "--seed", "5", "--json", "--runs", str(tmp_path))
    assert rc == 0 and s["state"] == "Done"
    assert s["placed"] == s["planned"] >= 30
    truth = s["sim_truth"]
    assert truth["missing"] == [] and truth["double_placed"] == []
    assert truth["placement_error_mm"]["mean"] <= 0.5 and truth["placement_error_mm"]["max"] <= 1.5
    assert truth["yaw_error_deg"]["mean"] <= 0.2
    assert s["sim_seconds"] > 0 and s["faults"] == []
    run = tmp_path / s["run_dir"].split("/")[-1]
    lines = (run / "events.jsonl").read_text().splitlines()
    log = [json.loads(line) for line in lines]
    assert {"time", "state", "event"} <= set(log[0])
    states = [e["dest"] for e in log if e["event"] == "transition"]
    assert states[-1] == "Done" and {"ChangeTool", "Calibrate", "Pick", "Verify", "Place", "Inspect"} <= set(states)
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["state"] == "Done" and ckpt["progress"]["done"]
    assert json.loads((run / "summary.json").read_text())["placed"] == s["placed"]
    frames = sorted((run / "frames").glob("*.npz"))
    assert len(frames) >= s["placed"]
    f = Frame.load(frames[0])
    assert f.depth_mm.shape == (720, 1280) and abs(f.T_base_cam[2, 3]) > 100
    assert len(list((run / "overlays").glob("*.png"))) >= s["placed"]


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["missed_detection@2", "no_grip@3", "drop_part@3", "robot_disconnect@30"])
def test_each_fault_ends_in_fault_safely_and_resume_completes(tmp_path, capsys, fault):
    rc, s = run_cli(capsys, "run", MINI, "--sim", "--seed", "4", "--json", "--fault", fault, "--runs", str(tmp_path))
    assert rc == 1 and s["state"] == "Fault" and len(s["faults"]) == 1
    run = tmp_path / s["run_dir"].split("/")[-1]
    ckpt = json.loads((run / "checkpoint.json").read_text())
    assert ckpt["state"] == "Fault" and ckpt["progress"]["faults"] == s["faults"]
    log = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    (fault_event,) = [e for e in log if e["event"] == "fault"]
    assert "motion stopped" in fault_event["safe"]
    placed_before = s["placed"]

    rc, r = run_cli(capsys, "resume", str(run), "--json")
    assert rc == 0 and r["state"] == "Done"
    assert r["placed"] == r["planned"] >= placed_before
    assert r["sim_truth"]["missing"] == [] and r["sim_truth"]["double_placed"] == []
    assert r["sim_truth"]["placement_error_mm"]["max"] <= 1.5
    # resuming a finished run is refused
    capsys.readouterr()
    assert main(["resume", str(run)]) == 2
    assert "already complete" in capsys.readouterr().err


def test_bad_input_to_run(tmp_path, capsys):
    capsys.readouterr()
    assert main(["run", str(tmp_path / "none.yaml"), "--sim"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["run", MINI, "--sim", "--fault", "gremlins@2"]) == 2
    assert "NAME[=VALUE][@N]" in capsys.readouterr().err
    assert main(["resume", str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
