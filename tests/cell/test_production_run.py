"""A production run's wiring: the real robot's driver (against the RAPID emulator) and a real camera's driver
(playing a recording), no simulated world. The recording shows no chessboard, so the run stops in Fault at
calibration, having moved the robot there, with the checkpoint written and nothing simulated in the summary."""

import json
from pathlib import Path

import pytest
from helpers import MINI

from cell.cli import main
from drivers.emulators.rapid_server import RapidServer
from drivers.realsense import RecordingWriter
from drivers.world.render import Renderer
from drivers.world.scene import load_scene
from vision.poses import pose_from_xyzrpy


@pytest.mark.slow
def test_a_production_run_uses_the_real_drivers_and_faults_cleanly(tmp_path, capsys):
    scene = load_scene("drivers/world/scenes/demo_pickup.yaml")
    frame = Renderer(scene).render(pose_from_xyzrpy([300, 300, 1000, 180, 0, 0]), seed=1).frame
    recording = tmp_path / "cam.db3"
    writer = RecordingWriter(recording, serial="838212070001")
    for _ in range(12):
        writer.add(frame)
    writer.close()
    with RapidServer(accept_delay_s=0.01, time_scale=0.0, logger_port=None) as server:
        argv = ["run", MINI, "--robot", f"abb://127.0.0.1:{server.port}", "--camera", str(recording)]
        code = main([*argv, "--yes", "--json", "--runs", str(tmp_path / "runs")])
        s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert code == 1 and s["state"] == "Fault"
        assert any("chessboard" in f.lower() for f in s["faults"]), s["faults"]
        assert "sim_truth" not in s and s["sim_seconds"] is None
        assert s["camera"].startswith("recording")
        requests = [b.decode() for b in server.requests]
        assert any(r.startswith("96 1 ") for r in requests)  # the panel gripper's vacuum sensor was read at start
        assert sum(r.startswith("01 ") for r in requests) >= 2  # the robot went to calibrate
    run_dir = Path(s["run_dir"])
    info = json.loads((run_dir / "run.json").read_text())
    assert info["sim"] is False and info["camera"] == str(recording)
    assert json.loads((run_dir / "checkpoint.json").read_text())["state"] == "Fault"
    assert "world" not in json.loads((run_dir / "checkpoint.json").read_text())
