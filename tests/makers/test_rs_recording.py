"""Synthetic D435 recordings: made with pyrealsense2's software device, read back with plain pyrealsense2.

The recordings are made once per module into a temporary directory and played back with plain
pyrealsense2 (``enable_device_from_file(path, False)``, non-real-time, to the end of the file), never
through the project's driver. Real time is switched off on the resolved config's device before
``pipe.start``: the pause / ``set_real_time(False)`` / resume sequence after ``pipe.start`` loses or
mismatches the first frames in about one run in six here (see the module docstring of rs_recording),
and even so the pipeline drops the first frameset in about 5 playbacks of 1,000 (see :func:`play`).
"""

from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import dataclass, field

import cv2
import makers.rs_recording as rsr
import numpy as np
import pytest
import yaml
from makers.rs_recording import (
    SynthCamera,
    analytic_scene,
    make_context_device,
    overview_pose,
    record,
    render_truth,
)

from drivers.world.render import NO_HIT, TABLE_ID
from vision.camera import base_height_map

rs = pytest.importorskip("pyrealsense2")

SIZES = [(848, 480), (1280, 720)]


@dataclass
class Playback:
    """What plain pyrealsense2 playback gave, compared frame by frame as it went."""

    depth_numbers: list[int] = field(default_factory=list)
    color_numbers: list[int] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    domains: set = field(default_factory=set)
    depth_exact: list[bool] = field(default_factory=list)
    color_exact: list[bool] = field(default_factory=list)
    depths: list[np.ndarray] = field(default_factory=list)
    depth_intr: object = None
    color_intr: object = None
    extrinsics: object = None
    depth_scale: float = 0.0
    info: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    aligned_z16: np.ndarray | None = None
    status: object = None


def play(truth, fmt: str | None = None, keep_depth: bool = False) -> Playback:
    """Play ``truth.path`` to the end, non-real-time, comparing each pair with the recorded images.

    librealsense 2.59's pipeline over a playback device now and then loses the very first frameset
    (5 playbacks of 1,000 here, with real time off before the start), probably because its syncer can
    release the first depth and colour frames on their own and the pipeline's aggregator publishes
    only complete sets. The file holds the frame (a replay gives it), so exactly that case is played again, at most
    twice; anything else (a gap, a duplicate, a mismatched pair) is returned as it came.
    """
    for _ in range(2):
        out = _play_once(truth, fmt, keep_depth)
        if out.depth_numbers != list(range(2, truth.n_frames + 1)):
            return out
    return _play_once(truth, fmt, keep_depth)


def _play_once(truth, fmt: str | None, keep_depth: bool) -> Playback:
    cam = truth.camera
    fmt = fmt or truth.color_format
    expected_color = truth.color if fmt == "rgb8" else truth.color[..., ::-1]
    out = Playback()
    pipe = rs.pipeline()
    cfg = rs.config()
    cfg.enable_device_from_file(str(truth.path), False)
    cfg.enable_stream(rs.stream.depth, cam.width, cam.height, rs.format.z16, cam.fps)
    cfg.enable_stream(rs.stream.color, cam.width, cam.height, getattr(rs.format, fmt), cam.fps)
    cfg.resolve(pipe).get_device().as_playback().set_real_time(False)  # before any frame is read
    profile = pipe.start(cfg)
    try:
        device = profile.get_device()
        playback = device.as_playback()
        assert not playback.is_real_time()  # pipe.start used the resolved device
        for key in ("serial_number", "name", "firmware_version", "product_line", "product_id"):
            info = getattr(rs.camera_info, key)
            out.info[key] = device.get_info(info) if device.supports(info) else None
        sensor = device.first_depth_sensor()
        out.depth_scale = sensor.get_depth_scale()
        out.options = {o: sensor.get_option(o) for o in sensor.get_supported_options()}
        dprof = profile.get_stream(rs.stream.depth).as_video_stream_profile()
        cprof = profile.get_stream(rs.stream.color).as_video_stream_profile()
        out.depth_intr, out.color_intr = dprof.get_intrinsics(), cprof.get_intrinsics()
        out.extrinsics = dprof.get_extrinsics_to(cprof)
        align = rs.align(rs.stream.color)
        while True:
            ok, fs = pipe.try_wait_for_frames(250)
            if not ok:
                break
            d, c = fs.get_depth_frame(), fs.get_color_frame()
            out.depth_numbers.append(d.get_frame_number())
            out.color_numbers.append(c.get_frame_number())
            out.timestamps.append(d.get_timestamp())
            out.domains.add(d.get_frame_timestamp_domain())
            depth = np.asanyarray(d.get_data())
            out.depth_exact.append(np.array_equal(depth, truth.depth_z16))
            out.color_exact.append(np.array_equal(np.asanyarray(c.get_data()), expected_color))
            if keep_depth:
                out.depths.append(depth.copy())
            if out.aligned_z16 is None:
                out.aligned_z16 = np.asanyarray(align.process(fs).get_depth_frame().get_data()).copy()
        out.status = playback.current_status()
    finally:
        pipe.stop()
    return out


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """One 30-frame noise-free recording of the box scene per size: (truth, playback)."""
    folder = tmp_path_factory.mktemp("rs_recordings")
    made = {}
    for w, h in SIZES:
        truth = record(folder / f"boxes_{w}x{h}.db3", analytic_scene(), overview_pose(), 30, SynthCamera(w, h))
        made[(w, h)] = (truth, play(truth))
    return made


@pytest.fixture(params=SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def recorded(request, recordings):
    return recordings[request.param]


def test_every_frame_arrives_in_order_and_bit_exact(recorded):
    truth, pb = recorded
    assert truth.path.suffix == ".db3" and truth.path.stat().st_size > 0
    assert pb.depth_numbers == list(range(1, 31)) == pb.color_numbers
    assert all(pb.depth_exact) and all(pb.color_exact)
    assert np.allclose(pb.timestamps, truth.timestamps_ms, rtol=0, atol=1e-3)
    assert np.allclose(np.diff(truth.timestamps_ms), 1000 / 30)
    assert truth.timestamps_ms[0] > 1.5e12  # epoch milliseconds
    assert pb.domains == {rs.timestamp_domain.system_time}
    assert pb.status == rs.playback_status.stopped


def test_the_recording_holds_the_ground_truth_images(recorded):
    truth, _ = recorded
    cam = truth.camera
    assert truth.depth_z16.dtype == np.uint16 and truth.depth_z16.shape == (cam.height, cam.width)
    assert truth.color.dtype == np.uint8 and truth.color.shape == (cam.height, cam.width, 3)
    valid = truth.depth_mm_in_depth > 0
    assert valid.all()  # the table fills the view
    assert np.array_equal(truth.depth_z16, np.rint(truth.depth_mm_in_depth).astype(np.uint16))
    # each view, deprojected with its own intrinsics and pose, puts the table at z = 0 and the tops at 20 mm
    for depth, K, T, ids in (
        (truth.depth_mm_in_color, truth.K_color, truth.T_base_cam, truth.object_id_in_color),
        (truth.depth_mm_in_depth, truth.K_depth, truth.T_base_depth, truth.object_id_in_depth),
    ):
        z = base_height_map(depth, K, T)
        assert np.nanmax(np.abs(z[ids == TABLE_ID])) < 1e-3
        top = (ids >= 0) & (np.abs(z - 20.0) < 1e-3)
        assert top.sum() > 0.9 * (ids >= 0).sum()  # the rest are the boards' sides


def test_intrinsics_come_back_as_given(recorded):
    truth, pb = recorded
    cam = truth.camera
    for intr, K, model, coeffs in (
        (pb.depth_intr, truth.K_depth, rs.distortion.brown_conrady, [0.0] * 5),
        (pb.color_intr, truth.K_color, rs.distortion.inverse_brown_conrady, [0.0] * 5),
    ):
        assert (intr.width, intr.height) == (cam.width, cam.height)
        got = [intr.fx, intr.fy, intr.ppx, intr.ppy]
        assert got == pytest.approx([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], rel=1e-6)
        assert intr.model == model
        assert list(intr.coeffs) == coeffs
    # the D435's fields of view: depth 87 deg, colour about 70 deg across
    assert 2 * math.degrees(math.atan(cam.width / 2 / pb.depth_intr.fx)) == pytest.approx(87.0, abs=1e-3)
    assert pb.color_intr.fx * 1280 / cam.width == pytest.approx(909.0, rel=1e-6)


def test_depth_to_color_extrinsics_come_back_as_given(recorded):
    truth, pb = recorded
    T = truth.camera.T_color_depth
    R = np.array(pb.extrinsics.rotation).reshape(3, 3, order="F")  # librealsense: column-major
    assert np.allclose(R, T[:3, :3], atol=1e-6)
    assert np.allclose(np.array(pb.extrinsics.translation) * 1000.0, T[:3, 3], atol=1e-4)
    assert T[0, 3] == pytest.approx(14.7)  # the depth imager ~15 mm along the colour camera's +x
    assert np.degrees(np.arccos((np.trace(T[:3, :3]) - 1) / 2)) < 0.1


def test_device_info_depth_scale_and_options(recorded):
    truth, pb = recorded
    assert pb.depth_scale == pytest.approx(0.001, rel=1e-6)
    assert pb.info == {
        "serial_number": "838212070000",
        "name": "Intel RealSense D435 (synthetic)",
        "firmware_version": truth.camera.firmware,
        "product_line": "D400",
        "product_id": "0B07",
    }
    assert pb.options[rs.option.stereo_baseline] == pytest.approx(50.0)
    assert pb.options[rs.option.depth_units] == pytest.approx(0.001, rel=1e-6)


def test_depth_aligned_by_librealsense_matches_the_truth(recorded):
    truth, pb = recorded
    aligned_mm = pb.aligned_z16.astype(np.float64) * pb.depth_scale * 1000.0
    ids = truth.object_id_in_color
    edges = np.zeros(ids.shape, np.uint8)
    edges[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    edges[1:, :] |= ids[1:, :] != ids[:-1, :]
    near_edge = cv2.dilate(edges, np.ones((7, 7), np.uint8)).astype(bool)  # 3 px either side
    close = np.abs(aligned_mm - truth.depth_mm_in_color) <= 2.0  # holes (0) count as wrong
    for region in (ids >= 0, ids == TABLE_ID):  # box tops (and sides), the table
        keep = region & (truth.depth_mm_in_color > 0) & ~near_edge
        assert keep.sum() > 1000
        assert close[keep].mean() >= 0.98
    assert (ids != NO_HIT).all()


def test_the_scene_is_in_full_view(recorded):
    truth, _ = recorded
    cam = truth.camera
    ids = truth.object_id_in_color
    boxes = analytic_scene().boxes
    margin = 75 * cam.width // 848  # about 85 mm on the table
    for k, box in enumerate(boxes):
        rows, cols = np.nonzero(ids == k)
        assert rows.min() >= margin and rows.max() < cam.height - margin
        assert cols.min() >= margin and cols.max() < cam.width - margin
        L, W, H = box.size
        expected_px = L * W * (cam.color_fx / (700.0 - H)) ** 2  # the top face, seen from above
        assert (ids == k).sum() == pytest.approx(expected_px, rel=0.05)
        for j in range(k):
            a = cv2.dilate((ids == j).astype(np.uint8), np.ones((41, 41), np.uint8))
            assert not (a.astype(bool) & (ids == k)).any()  # well separated (20 px and more)


def test_analytic_scenes_use_the_recipe_materials():
    with open("recipes/materials.yaml") as fh:
        materials = yaml.safe_load(fh)["materials"]
    scene = analytic_scene("boxes")
    assert len(scene.boxes) == 3
    for box in scene.boxes:
        assert tuple(box.size) == tuple(float(v) for v in materials[box.material]["size"])
        assert box.T_base_box[2, 3] == 0.0  # lying on the table
    assert analytic_scene("plane").boxes == []
    with pytest.raises(ValueError, match="unknown kind 'stack'"):
        analytic_scene("stack")


def test_a_plane_recording_is_the_table_only(tmp_path):
    truth = record(tmp_path / "plane.db3", analytic_scene("plane"), overview_pose(), 2)
    assert (truth.object_id_in_color == TABLE_ID).all()
    pb = play(truth)
    assert pb.depth_numbers == [1, 2] and all(pb.depth_exact) and all(pb.color_exact)


def test_bgr8_uncompressed_recording_plays_back(tmp_path):
    truth = record(tmp_path / "bgr.db3", analytic_scene(), overview_pose(), 3, color_format="bgr8", compress=False)
    pb = play(truth)
    assert pb.color_numbers == [1, 2, 3] and all(pb.color_exact) and all(pb.depth_exact)
    with pytest.raises(RuntimeError, match="resolve"):  # the file holds only what was recorded
        play(truth, fmt="rgb8")


def test_distortion_coefficients_survive_recording(tmp_path):
    coeffs = (0.12, -0.25, 0.001, -0.0005, 0.1)
    truth = record(tmp_path / "dist.db3", analytic_scene("plane"), overview_pose(), 2, SynthCamera(color_dist=coeffs))
    pb = play(truth)
    assert pb.color_intr.model == rs.distortion.inverse_brown_conrady
    assert list(pb.color_intr.coeffs) == pytest.approx(coeffs, rel=1e-6)
    assert list(pb.depth_intr.coeffs) == [0.0] * 5


def test_noisy_frames_differ_and_repeat_with_the_seed(tmp_path):
    path = tmp_path / "noisy.db3"
    runs = []
    for _ in range(2):  # the second recording replaces the first
        truth = record(path, analytic_scene(), overview_pose(), 3, noise_seed=7)
        runs.append(play(truth, keep_depth=True))
    a, b = runs
    assert a.depth_numbers == [1, 2, 3] == b.depth_numbers
    assert all(np.array_equal(x, y) for x, y in zip(a.depths, b.depths, strict=True))
    assert not np.array_equal(a.depths[0], a.depths[1])
    assert not any(a.depth_exact) and not any(a.color_exact)
    d = a.depths[0].astype(np.float64)
    valid = d > 0
    assert 0.01 < 1 - valid.mean() < 0.1  # dropouts, edge holes and the stereo shadow
    assert np.median(np.abs(d - truth.depth_z16)[valid]) <= 1.0  # ~0.8 mm noise at 700 mm, 1 mm units


def test_other_extensions_are_refused_before_anything_is_written(tmp_path):
    for name in ("x.bag", "x"):
        with pytest.raises(ValueError, match=r"\.db3"):
            record(tmp_path / name, analytic_scene(), overview_pose(), 1)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="n_frames"):
        record(tmp_path / "x.db3", analytic_scene(), overview_pose(), 0)
    with pytest.raises(ValueError, match="color_format"):
        record(tmp_path / "x.db3", analytic_scene(), overview_pose(), 1, color_format="yuyv")


def test_synth_camera_checks_its_fields():
    with pytest.raises(ValueError, match="color_dist"):
        SynthCamera(color_dist=(0.1, 0.2))
    with pytest.raises(ValueError, match="T_color_depth"):
        SynthCamera(T_color_depth=np.diag([1.0, 1.0, 2.0, 1.0]))
    cam = SynthCamera(1280, 720)
    assert cam.color_fx == 909.0 and abs(cam.color_ppx - 639.5) < 5 and abs(cam.color_ppy - 359.5) < 10


def test_live_device_streams_through_a_pipeline(recordings):
    truth, _ = recordings[(848, 480)]
    cam = truth.camera
    live = make_context_device(cam)
    with live:
        pipe = rs.pipeline(live.ctx)
        cfg = rs.config()
        cfg.enable_device(live.serial)
        cfg.enable_stream(rs.stream.depth, cam.width, cam.height, rs.format.z16, cam.fps)
        cfg.enable_stream(rs.stream.color, cam.width, cam.height, rs.format.rgb8, cam.fps)
        profile = pipe.start(cfg)
        try:
            assert profile.get_device().first_depth_sensor().get_depth_scale() == pytest.approx(0.001, rel=1e-6)
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            assert intr.fx == pytest.approx(cam.color_fx, rel=1e-6)
            numbers = []
            for k in range(1, 6):
                assert live.push(truth.depth_z16, truth.color) == k
                fs = pipe.wait_for_frames(2000)
                d, c = fs.get_depth_frame(), fs.get_color_frame()
                numbers.append((d.get_frame_number(), c.get_frame_number()))
                assert np.array_equal(np.asanyarray(d.get_data()), truth.depth_z16)
                assert np.array_equal(np.asanyarray(c.get_data()), truth.color)
            assert numbers == [(k, k) for k in range(1, 6)]
            with pytest.raises(ValueError, match="uint16"):
                live.push(truth.depth_z16.astype(np.float32), truth.color)
            with pytest.raises(ValueError, match="uint8 RGB"):
                live.push(truth.depth_z16, truth.color[:, :, :2])
        finally:
            pipe.stop()
    with pytest.raises(RuntimeError, match="closed"):
        live.push(truth.depth_z16, truth.color)


def test_render_truth_is_what_record_records(recordings):
    truth, _ = recordings[(848, 480)]
    again = render_truth(analytic_scene(), overview_pose(), truth.camera)
    assert again.path is None and again.n_frames == 0
    assert np.array_equal(again.depth_z16, truth.depth_z16) and np.array_equal(again.color, truth.color)


def test_the_module_imports_without_pyrealsense2(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import pyrealsense2 -> ImportError
    spec = importlib.util.spec_from_file_location("rs_recording_without_sdk", rsr.__file__)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    assert len(module.analytic_scene().boxes) == 3
    with pytest.raises(ImportError, match="pip install pyrealsense2"):
        module.record(tmp_path / "x.db3", module.analytic_scene(), module.overview_pose(), 1)
