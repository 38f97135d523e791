"""The run's recording in Rerun (run.rrd), read back with the command the SDK installs (``rerun rrd print``)."""

import io
import json
import os
import socket
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import yaml
from helpers import MINI

from cell.cli import main
from cell.run import resume_run, run_recipe

rr = pytest.importorskip("rerun")
#: Rerun's command line collects no usage data on CI: the commands these tests run are told they are on it
QUIET = {**os.environ, "CI": os.environ.get("CI", "1")}

from cell.recording import open_recorder, rrd_files, rrd_rows  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _events(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_pick_and_place_dry_run_is_recorded_with_a_camera_pose_per_capture_and_a_pose_per_part(tmp_path, capsys):
    rc = main(["run", MINI, "--sim", "--seed", "2", "--json", "--runs", str(tmp_path)])  # records by default
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    run = Path(summary["run_dir"])
    assert rrd_files(run) == [run / "run.rrd"]
    rows = rrd_rows([run / "run.rrd"])
    events = _events(run)
    kinds = Counter(e["event"] for e in events)
    captures = kinds["capture"]
    assert captures >= 8
    assert rows["/world/camera"] == captures  # the camera's pose at every capture
    assert rows["/world/camera/image"] == captures  # its pinhole at every capture
    kept = sum(1 for e in events if e["event"] == "capture" and e["frame"])
    assert rows["/world/camera/image/rgb"] == rows["/world/camera/image/depth"] == kept  # images of the frames kept
    assert rows["/world/pick_place/placed"] == summary["placed"] == kinds["placed"] >= 4  # one a part
    assert (
        rows["/world/pick_place/grasp"] == kinds["gripped"] and rows["/world/pick_place/verified"] == kinds["verified"]
    )
    assert rows["/plots/placement_error_mm"] == summary["inspect"]["measured"] == summary["placed"]
    assert rows["/world/pick_place/detections"] == kinds["chosen"]
    assert rows["/machine/log"] == len(events)  # every event, transitions and the summary included
    assert rows["/world/robot/tcp"] >= len(events)  # the dry run's robot at every event and capture
    for static in ("/world/cell/workspace", "/world/cell/zones", "/world/cell/assembly", "/world/pick_place/targets"):
        assert rows[static] == 1
    assert rows["/overlays"] == len(list((run / "overlays").glob("*.png")))


@pytest.mark.slow
def test_a_resumed_run_adds_a_recording_that_joins_the_first(tmp_path):
    first = run_recipe(MINI, sim=True, seed=4, runs_root=tmp_path, faults=["robot_disconnect@8"], rrd=True)
    assert first.state == "Fault"
    run = Path(first.summary["run_dir"])
    second = resume_run(run, rrd=True)
    assert second.state == "Done"
    files = rrd_files(run)
    assert [p.name for p in files] == ["run.rrd", "run.1.rrd"]
    both = rrd_rows(files)
    assert both["/world/pick_place/placed"] == second.summary["placed"] >= 4
    # the resume's own places in its own file
    assert rrd_rows(files[1:])["/world/pick_place/placed"] == second.summary["placed"] - first.summary["placed"] >= 1


def _two_layer_print(tmp_path: Path) -> Path:
    recipe = yaml.safe_load((ROOT / "tests/data/mini_print.yaml").read_text())
    recipe["cell"] = str(ROOT / "recipes/cells/sim_ur10_print.yaml")
    task = recipe["tasks"][0]
    first = task["toolpath"]["polylines"][0]
    task["toolpath"]["polylines"] = [first, [[x, y, 1.8] for x, y, _ in first[:4]]]
    path = tmp_path / "two_layers.yaml"
    path.write_text(yaml.safe_dump(recipe))
    return path


@pytest.mark.slow
def test_a_print_is_recorded_with_a_map_update_per_layer_and_its_alignment_checks(tmp_path):
    result = run_recipe(_two_layer_print(tmp_path), sim=True, seed=1, runs_root=tmp_path / "runs", rrd=True)
    assert result.state == "Done", result.summary["faults"]
    run = Path(result.summary["run_dir"])
    rows = rrd_rows([run / "run.rrd"])
    events = _events(run)
    maps = [e for e in events if e["event"] == "map_saved"]
    assert len(maps) == 2  # the first layer's, and the final one
    assert rows["/world/printing/map"] == rows["/printing/map_probability"] == len(maps)
    checks = sum(len(e["checks"]) for e in events if e["event"] == "line_printed")
    assert checks > 5
    for key in ("dx_mm", "dy_mm", "rotation_deg"):
        assert rows[f"/plots/alignment/{key}"] == checks
    assert rows["/world/printing/toolpath"] == 1 and rows["/world/cell/bed"] == 1
    assert rows["/world/printing/extruded"] == 2  # once a line
    captures = sum(1 for e in events if e["event"] == "capture")
    assert rows["/world/camera"] == captures


def test_without_rerun_a_run_is_not_recorded_and_says_once_how_to_get_the_view(tmp_path):
    code = (
        "import sys; sys.modules['rerun'] = None\n"
        "from cell.recording import open_recorder\n"
        "print(open_recorder(sys.argv[1]), open_recorder(sys.argv[1]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "None None"
    assert out.stderr.count('pip install -e ".[view]"') == 1
    assert not (tmp_path / "run.rrd").exists()


def test_a_viewer_that_cannot_be_reached_is_said_once_and_the_file_is_written(tmp_path):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    err = io.StringIO()
    recorder = open_recorder(tmp_path, view=f"127.0.0.1:{port}", out=err)
    assert recorder is not None and recorder.view is None
    recorder.event({"time": 1.0, "sim_s": 0.5, "state": "Home", "event": "transition", "source": "", "dest": "Home"})
    recorder.close()
    assert err.getvalue().count("no Rerun viewer at rerun+http://127.0.0.1:") == 1
    assert rrd_rows([tmp_path / "run.rrd"])["/machine/log"] == 1


def test_a_bad_view_url_is_bad_input_before_anything_moves(tmp_path, capsys):
    rc = main(["run", MINI, "--sim", "--runs", str(tmp_path), "--view", "ftp://"])
    assert rc == 2
    assert "--view ftp://: expected a Rerun URL" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_no_rrd_leaves_no_recording(tmp_path, capsys):
    argv = ["run", MINI, "--sim", "--json", "--no-rrd", "--fault", "robot_disconnect@1", "--runs", str(tmp_path)]
    assert main(argv) == 1  # a short run: the robot drops at its first motion
    (run,) = tmp_path.iterdir()
    assert (run / "events.jsonl").is_file() and rrd_files(run) == []


def test_the_offline_fibre_inspection_records_its_frame_mesh_and_fibre_directions(tmp_path, capsys):
    from drivers.world.render import DepthNoise
    from drivers.world.textile import flat_panel
    from vision.camera import intrinsics
    from vision.poses import pose_from_xyzrpy

    panel = flat_panel("twill", 20.0, size_mm=(300.0, 200.0))
    K = intrinsics(600.0, 600.0, 319.5, 239.5)
    frame = panel.render(pose_from_xyzrpy([500, 0, 425, 180, 0, 0]), K, 640, 480, noise=DepthNoise(), rng=0)
    frame.save(tmp_path / "textile.npz")
    lo, hi = panel.footprint_box()
    space = [f"{v:g}" for v in (lo[0], lo[1], lo[2] - 3, hi[0], hi[1], hi[2] + 3)]
    out = tmp_path / "out"
    assert main(["inspect", "fibre", str(tmp_path / "textile.npz"), "-o", str(out), "--space", *space]) == 0
    assert not (out / "run.rrd").exists()  # only when asked
    assert main(["inspect", "fibre", str(tmp_path / "textile.npz"), "-o", str(out), "--space", *space, "--rrd"]) == 0
    rows = rrd_rows([out / "run.rrd"])
    assert rows["/world/camera"] == rows["/world/camera/image/rgb"] == 1
    assert rows["/world/inspection/fibre/surface"] == rows["/world/inspection/fibre/directions"] == 1


@pytest.mark.slow
def test_a_calibration_is_recorded_from_its_folder_with_a_camera_pose_per_view(tmp_path, capsys):
    profile = str(ROOT / "recipes/cells/sim_abb_irb4600.yaml")
    assert main(["calibrate", profile, "--sim", "--poses", "5", "--runs", str(tmp_path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    run = Path(summary["run_dir"])
    views = [e for e in _events(run) if e["event"] == "view" and e.get("frame")]
    assert len(views) == summary["views"] >= 5
    rows = rrd_rows([run / "run.rrd"])
    assert rows["/world/camera"] == rows["/world/robot/tcp"] == len(views)
    assert rows["/machine/log"] == len(_events(run))


def test_a_run_streams_to_a_viewer_on_another_machine_and_still_writes_its_file(tmp_path):
    import time

    from cell.recording import rerun_command

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen(
        [rerun_command(), "--serve-grpc", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=QUIET,
    )
    try:
        for _ in range(100):  # its gRPC server up
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        err = io.StringIO()
        recorder = open_recorder(tmp_path, view=f"rerun+http://127.0.0.1:{port}/proxy", out=err)
        for k in range(3):
            recorder.event({"time": 1.0 + k, "sim_s": k, "state": "Home", "event": "task_done", "task": k})
        recorder.close()
        assert recorder.view == f"rerun+http://127.0.0.1:{port}/proxy" and err.getvalue() == ""
        assert rrd_rows([tmp_path / "run.rrd"])["/machine/log"] == 3
    finally:
        server.terminate()
        server.wait(timeout=10)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("recipe", "kind", "entities"),
    [
        ("tests/data/mini_preform.yaml", "fibre_inspected", ("fibre/surface", "fibre/directions")),
        ("recipes/afp_tape_inspection.yaml", "tape_inspected", ("tape/profiles", "tape/edges")),
    ],
)
def test_an_inspection_is_recorded_with_its_surface_or_its_profiles(tmp_path, recipe, kind, entities):
    result = run_recipe(recipe, sim=True, seed=1, runs_root=tmp_path, rrd=True)
    assert result.state == "Done", result.summary["faults"]
    run = Path(result.summary["run_dir"])
    rows = rrd_rows([run / "run.rrd"])
    events = _events(run)
    inspections = [e for e in events if e["event"] == kind]
    assert inspections
    for name in entities:  # one a task inspected
        assert rows[f"/world/inspection/{name}"] == len(inspections)
    if kind == "tape_inspected":
        with_defects = sum(1 for e in inspections if e["defects"])
        assert with_defects >= 1 and rows["/world/inspection/tape/defects"] == with_defects
    assert rows["/machine/log"] == len(events)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a screen is looked for as X or Wayland's")
def test_cell_view_records_a_run_made_without_one_and_says_where_there_is_no_screen(tmp_path, capsys, monkeypatch):
    argv = ["run", MINI, "--sim", "--json", "--no-rrd", "--fault", "robot_disconnect@1", "--runs", str(tmp_path)]
    assert main(argv) == 1
    (run,) = tmp_path.iterdir()
    assert rrd_files(run) == []
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_SOCKET", raising=False)
    capsys.readouterr()
    assert main(["view", str(run)]) == 2
    out = capsys.readouterr()
    assert "recording it from its folder" in out.out
    assert "no display here to show Rerun's viewer on" in out.err and "run.rrd" in out.err
    assert rrd_rows(rrd_files(run))["/machine/log"] == len(_events(run))
