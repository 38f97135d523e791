"""The command line, in-process: sim-frame -> detect, and bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cell.cli import main
from drivers.world.render import default_intrinsics, sim_intrinsics
from vision.frame import Frame

SCENE = "drivers/world/scenes/demo_pickup.yaml"


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "frame.npz"
    assert main(["sim-frame", SCENE, "--camera-pose", "0", "0", "1000", "180", "0", "0", "-o", str(out)]) == 0
    return out


def test_sim_frame_writes_the_frame_contract(frame_file):
    f = Frame.load(frame_file)
    assert f.depth_mm.shape == (720, 1280)
    assert np.allclose(f.T_base_cam[:3, 3], [0, 0, 1000])


def test_detect_prints_sorted_detections_and_writes_an_overlay(frame_file, tmp_path, capsys):
    capsys.readouterr()
    overlay = tmp_path / "o.png"
    assert main(["detect", str(frame_file), "--materials", "recipes/materials.yaml", "--overlay", str(overlay)]) == 0
    out = json.loads(capsys.readouterr().out)
    dets = out["detections"]
    assert [d["material"] for d in dets].count("cladding_long") == 2
    assert [d["material"] for d in dets].count("cladding_short") == 3
    assert dets[0]["z"] == pytest.approx(40.0, abs=1.0)  # the stacked one first
    assert [d["z"] for d in dets] == sorted((d["z"] for d in dets), reverse=True)
    assert set(dets[0]) == {"material", "x", "y", "z", "yaw_deg", "length", "width"}
    long_one = next(d for d in dets if d["material"] == "cladding_long" and d["x"] < -200)
    assert (long_one["x"], long_one["y"], long_one["yaw_deg"]) == pytest.approx((-330, 120, 12), abs=0.5)
    assert overlay.stat().st_size > 10_000


def test_sim_frame_truth_output(tmp_path, capsys):
    truth = tmp_path / "t.json"
    args = ["sim-frame", SCENE, "--camera-pose", "0", "0", "1000", "180", "0", "0", "-o", str(tmp_path / "f.npz")]
    assert main([*args, "--width", "640", "--height", "360", "--truth", str(truth)]) == 0
    parts = json.loads(truth.read_text())["parts"]
    assert len(parts) == 7 and sum(p["fully_visible"] for p in parts) == 5
    f = Frame.load(tmp_path / "f.npz")
    assert f.shape == (360, 640)
    # the D435's field of view at the other size, the principal point at the image centre (as the dry runs)
    assert np.allclose(f.K, sim_intrinsics(640, 360)[0]) and (f.K[0, 2], f.K[1, 2]) == (319.5, 179.5)


def test_the_default_frame_has_the_d435s_intrinsics(frame_file):
    assert np.array_equal(Frame.load(frame_file).K, default_intrinsics()[0])


def test_python_m_cell_cli_is_the_command():
    done = subprocess.run([sys.executable, "-m", "cell.cli", "--help"], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and done.stdout.startswith("usage: cell ")
    assert "inspect" in done.stdout and done.stderr == ""


def _bad_npz(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, depth_mm=np.zeros((4, 4), np.float32), color=np.zeros((4, 4, 3), np.uint8))
    return p


def _no_depth(tmp_path):
    p = tmp_path / "nodepth.npz"
    np.savez(
        p,
        depth_mm=np.zeros((40, 40), np.float32),
        color=np.zeros((40, 40, 3), np.uint8),
        K=np.array([[50.0, 0, 20], [0, 50, 20], [0, 0, 1]]),
        T_base_cam=np.eye(4),
    )
    return p


@pytest.mark.parametrize(
    ("make_args", "expected"),
    [
        (lambda t: ["detect", str(t / "none.npz"), "--materials", "recipes/materials.yaml"], "FrameError: "),
        (
            lambda t: ["detect", str(_bad_npz(t)), "--materials", "recipes/materials.yaml"],
            "missing keys 'K', 'T_base_cam'",
        ),
        (lambda t: ["detect", str(_no_depth(t)), "--materials", "recipes/materials.yaml"], "NoValidDepth: "),
        (lambda t: ["detect", str(_no_depth(t)), "--materials", str(t / "m.yaml")], "RecipeError: "),
        (lambda t: ["detect", str(_no_depth(t))], "UsageError: the following arguments are required: --materials"),
        (
            lambda t: ["sim-frame", str(t / "s.yaml"), "--camera-pose", *"0 0 1 0 0 0".split(), "-o", "x.npz"],
            "SceneError",
        ),
        (lambda t: ["sim-frame", SCENE, "--camera-pose", *"0 0 x 0 0 0".split(), "-o", "x.npz"], "six numbers"),
        (lambda t: ["frobnicate"], "UsageError: argument COMMAND: invalid choice"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, make_args, expected):
    capsys.readouterr()
    assert main(make_args(tmp_path)) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0]
