"""The RealSense driver, unmodified, on recordings made during the tests with pyrealsense2's software device
(analytic scenes: the table and boxes), and on a live software device; the export -> detect path; errors.

Tests that need a real camera run only with ``CELL_HARDWARE=1``.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from makers.rs_recording import SynthCamera, analytic_scene, make_context_device, overview_pose, record, to_z16

from cell.cli import main
from drivers.errors import ConnectionLost, DriverError, DriverTimeout
from drivers.realsense import DepthFilters, RealSenseCamera, RecordingWriter, StreamSettings, list_cameras
from vision.errors import NoValidDepth
from vision.frame import Frame

pytest.importorskip("pyrealsense2")

SIZES = [(848, 480), (1280, 720)]


@pytest.fixture(scope="module", params=SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def recording(request, tmp_path_factory):
    w, h = request.param
    path = tmp_path_factory.mktemp("rs") / f"boxes_{w}x{h}.db3"
    return record(path, analytic_scene("boxes"), overview_pose(), n_frames=20, camera=SynthCamera(width=w, height=h))


def _camera(truth, **kw) -> RealSenseCamera:
    c = truth.camera
    return RealSenseCamera(recording=truth.path, settings=StreamSettings(width=c.width, height=c.height, **kw))


def _edges(depth_mm: np.ndarray, px: int = 3) -> np.ndarray:
    import cv2

    steps = cv2.morphologyEx(depth_mm, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 2.0
    return cv2.dilate(steps.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def test_a_recording_plays_every_frame_aligned_to_colour_with_the_colour_intrinsics(recording):
    cam = _camera(recording)
    assert cam.K is None and cam.width is None and cam.height is None  # read from the device by connect()
    cam.connect()
    assert np.allclose(cam.K, recording.K_color)
    assert (cam.width, cam.height) == (recording.camera.width, recording.camera.height)
    frames = list(cam.frames())
    cam.close()
    numbers = [f.frame_number for f in frames]
    # every frame in order; the pipeline may drop the very first frameset (measured: 5 playbacks in 1000)
    assert numbers in (list(range(1, 21)), list(range(2, 21)))
    f = frames[-1]
    assert f.serial == recording.camera.serial
    assert np.allclose(f.K, recording.K_color)
    assert f.dist is not None and f.dist.shape == (5,)
    assert np.array_equal(f.color, recording.color)  # bit-exact
    assert np.array_equal(f.T_base_cam, np.eye(4))  # the caller fills in the pose
    truth = recording.depth_mm_in_color
    away = (truth > 0) & ~_edges(truth)
    err = np.abs(f.depth_mm - truth)[away]
    assert np.mean(err <= 1.0) == 1.0  # depth in mm, aligned to colour: within 1 mm away from depth edges
    assert np.mean(f.depth_mm[truth > 0] > 0) > 0.99
    assert f.timestamp > 1.6e9  # seconds, the recording's epoch-like clock


def test_after_the_end_of_a_recording_capture_says_so(recording):
    from drivers.realsense import EndOfRecording

    cam = _camera(recording)
    cam.connect()
    n = sum(1 for _ in cam.frames())
    with pytest.raises(EndOfRecording, match=f"after {n} frames"):
        cam.capture()
    cam.close()


def test_filters_run_before_alignment(tmp_path):
    truth = record(tmp_path / "noisy.db3", analytic_scene("boxes"), overview_pose(), n_frames=4, noise_seed=3)
    raw = _camera(truth)
    raw.connect()
    holes_raw = np.mean(raw.capture().depth_mm == 0)
    raw.close()
    filt = _camera(truth, filters=DepthFilters(decimation=2, spatial=True, temporal=True, hole_filling=1))
    filt.connect()
    f = filt.capture()
    filt.close()
    assert holes_raw > 0.001  # the noise model's dropouts and shadows
    assert np.mean(f.depth_mm == 0) < holes_raw / 2, (np.mean(f.depth_mm == 0), holes_raw)
    assert f.depth_mm.shape == (truth.camera.height, truth.camera.width)  # aligned back to colour size


def test_a_missing_recording_or_other_streams_are_clear_errors(recording, tmp_path):
    with pytest.raises(ConnectionLost, match="does not exist"):
        RealSenseCamera(recording=tmp_path / "nope.db3").connect()
    other = (1280, 720) if recording.camera.width == 848 else (848, 480)
    cam = RealSenseCamera(recording=recording.path, settings=StreamSettings(width=other[0], height=other[1]))
    w, h = recording.camera.width, recording.camera.height
    with pytest.raises(DriverError, match=rf"it has color {w}x{h} rgb8 30 fps, depth {w}x{h} z16 30 fps"):
        cam.connect()


def test_a_frame_with_no_depth_is_refused(tmp_path):
    blank = Frame(
        depth_mm=np.zeros((48, 64), np.float32),
        color=np.full((48, 64, 3), 90, np.uint8),
        K=np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]),
        T_base_cam=np.eye(4),
    )
    w = RecordingWriter(tmp_path / "blank.db3")
    for _ in range(3):
        w.add(blank)
    w.close()
    cam = RealSenseCamera(recording=tmp_path / "blank.db3", settings=StreamSettings(width=64, height=48))
    cam.connect()
    with pytest.raises(NoValidDepth, match="no valid depth"):
        cam.capture()
    cam.close()


# -- live cameras (a software device in a context) ------------------------------------------------------
class _FedCamera(RealSenseCamera):
    """The driver as it is, but each of its waits for a frame (the warm-up's and every capture's) is preceded
    by one frame pushed to the software device while :attr:`feed` is set: push, then wait, in lock-step, as the
    software device wants it (``makers.rs_recording.LiveDevice``), with no clock involved."""

    def __init__(self, live, z16: np.ndarray, color: np.ndarray, **kw) -> None:
        super().__init__(context=live.ctx, **kw)
        self.feed = True
        self.pushed: list[int] = []
        self._live, self._z16, self._color = live, z16, color

    def _wait(self):
        if self.feed:
            self.pushed.append(self._live.push(self._z16, self._color))
        return super()._wait()


def test_a_live_camera_streams_after_its_warm_up_and_times_out_without_frames():
    cam_spec = SynthCamera(width=848, height=480)
    live = make_context_device(cam_spec)
    from makers.rs_recording import render_truth

    truth = render_truth(analytic_scene("boxes"), overview_pose(), cam_spec)
    z16 = to_z16(truth.depth_mm_in_depth)
    # a generous timeout while frames are fed: it only bounds a hang
    settings = StreamSettings(width=848, height=480, warmup_frames=5, timeout_ms=10_000)
    cam = _FedCamera(live, z16, truth.color, settings=settings)
    cam.connect()  # the only camera attached
    assert cam.serial == cam_spec.serial
    assert cam.pushed == [1, 2, 3, 4, 5]  # the warm-up took five frames...
    f = cam.capture()
    assert f.frame_number == 6 > settings.warmup_frames  # ...and dropped them: the first captured is the sixth
    assert np.array_equal(f.color, truth.color)
    cam.feed = False
    cam.settings.timeout_ms = 400
    with pytest.raises(DriverTimeout, match="no frame within 400 ms"):
        cam.capture()
    cam.close()
    with pytest.raises(ConnectionLost, match=f"no camera with serial 123; attached: {cam_spec.serial}"):
        RealSenseCamera("123", context=live.ctx).connect()
    assert [c["serial"] for c in list_cameras(live.ctx)] == [cam_spec.serial]
    live.close()


def test_no_camera_attached_is_a_clear_error(capsys):
    import pyrealsense2 as rs

    if len(rs.context().query_devices()):
        pytest.skip("a camera is attached")
    with pytest.raises(ConnectionLost, match="no RealSense camera attached"):
        RealSenseCamera().connect()
    assert main(["camera", "record", "/tmp/never.db3", "--seconds", "1"]) == 2
    assert "no RealSense camera attached" in capsys.readouterr().err
    assert main(["camera", "info"]) == 0
    assert json.loads(capsys.readouterr().out) == {"cameras": []}


# -- the command line: export a recording, detect on an exported frame ---------------------------------------
def test_export_then_detect_finds_the_boxes_of_the_analytic_scene(recording, tmp_path, capsys):
    out = tmp_path / "frames"
    assert (
        main(["camera", "export", str(recording.path), str(out), "--camera-pose", "0", "0", "700", "180", "0", "0"])
        == 0
    )
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] in (19, 20) and len(list(out.glob("frame_*.npz"))) == info["frames"]
    frame = Frame.load(info["first"])
    assert np.allclose(frame.T_base_cam, overview_pose())
    assert main(["detect", info["first"], "--materials", "recipes/materials.yaml"]) == 0
    dets = json.loads(capsys.readouterr().out)["detections"]
    boxes = analytic_scene("boxes").boxes
    assert len(dets) == len(boxes)
    for b in boxes:
        x, y = b.T_base_box[:2, 3]
        d = min(dets, key=lambda d: (d["x"] - x) ** 2 + (d["y"] - y) ** 2)
        assert d["material"] == b.material
        assert np.hypot(d["x"] - x, d["y"] - y) < 2.0
        assert d["z"] == pytest.approx(b.size[2], abs=2.0)
    assert main(["camera", "info", "--recording", str(recording.path)]) == 0
    streams = json.loads(capsys.readouterr().out)["profiles"]
    assert {s["stream"] for s in streams} == {"depth", "color"}


@pytest.mark.slow
def test_a_run_can_keep_its_captured_frames_as_a_recording(tmp_path, capsys):
    rec = tmp_path / "run.db3"
    argv = ["run", "tests/data/mini_panel.yaml", "--sim", "--json", "--runs", str(tmp_path), "--frames", "none"]
    assert main([*argv, "--record", str(rec)]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    events = [json.loads(line) for line in open(os.path.join(s["run_dir"], "events.jsonl"))]
    captures = sum(1 for e in events if e.get("event") == "capture")
    cam = RealSenseCamera(recording=rec)
    cam.connect()
    played = sum(1 for _ in cam.frames())
    cam.close()
    assert captures > 10 and played in (captures, captures - 1)
    assert main([*argv, "--record", str(tmp_path / "run.bag")]) == 2


@pytest.mark.skipif(os.environ.get("CELL_HARDWARE") != "1", reason="needs a D435 on USB 3: set CELL_HARDWARE=1")
def test_a_real_camera_streams_aligned_frames():
    cams = list_cameras()
    assert cams, "CELL_HARDWARE=1 but no RealSense camera is attached"
    cam = RealSenseCamera(cams[0]["serial"])
    cam.connect()
    f = cam.capture()
    cam.close()
    assert f.depth_mm.shape == f.color.shape[:2] == (720, 1280)
    assert np.mean(f.depth_mm > 0) > 0.5
