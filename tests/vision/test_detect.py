"""Material detection on simulated frames with the D435 noise model (the targets of the issue)."""

import numpy as np
import pytest
from helpers import CLADDING, box, looking_down, scene_of

from drivers.world.layout import random_pickup_scene, score_detections, visible_parts
from drivers.world.render import DepthNoise, Renderer
from vision.detect import DetectionParams, detect_materials
from vision.errors import NoValidDepth
from vision.frame import Frame
from vision.materials import Material
from vision.poses import axis_angle_difference_deg, pose_from_xyzrpy


@pytest.mark.parametrize("seed", [8, 11])
def test_overview_from_1000_mm_finds_every_visible_part(cladding, seed):
    scene = random_pickup_scene(CLADDING, 10, seed)
    render = Renderer(scene).render(looking_down(height=1000), seed=seed)
    result = detect_materials(render.frame, cladding)
    sc = score_detections(visible_parts(scene, render), result.detections)
    assert sc.fully_visible >= 6
    assert sc.found == sc.fully_visible
    assert sc.false_positives == 0
    assert np.mean(sc.centre_errors_mm) <= 2.0 and np.mean(sc.yaw_errors_deg) <= 0.5
    zs = [d.center[2] for d in result.detections]
    assert zs == sorted(zs, reverse=True)


@pytest.mark.parametrize(("material", "yaw"), [("cladding_long", 37.0), ("cladding_short", -61.0)])
def test_rotated_verification_from_450_mm_is_sub_millimetre(cladding, material, yaw):
    part = box(material, 412.0, -87.0, yaw)
    scene = scene_of(part, box("cladding_long", 700, 250, 10))
    errors, yaws = [], []
    for k in range(3):
        render = Renderer(scene).render(looking_down(412.0, -87.0, 450.0 + 20, yaw), seed=100 + k)
        (d,) = detect_materials(render.frame, cladding).detections
        assert d.material == material
        errors.append(np.linalg.norm(d.center - part.top_center()))
        yaws.append(axis_angle_difference_deg(d.yaw_deg, yaw))
        assert d.length_mm == pytest.approx(CLADDING[material][0], abs=1.0)
        assert d.width_mm == pytest.approx(100.0, abs=1.0)
    assert np.mean(errors) <= 0.3 and max(errors) <= 1.0
    assert np.mean(yaws) <= 0.1


def test_tilted_camera_and_raised_table(cladding):
    part = box("cladding_long", 100.0, 50.0, 20.0, z=80.0)
    scene = scene_of(part, table_z=80.0)
    T = pose_from_xyzrpy([-150, 50, 800, 180, -18, 0])  # looking down at the part from the side
    render = Renderer(scene).render(T, seed=5)
    result = detect_materials(render.frame, cladding)
    assert result.table_z_mm == pytest.approx(80.0, abs=1.0)
    (d,) = result.detections
    assert np.linalg.norm(d.center - part.top_center()) < 1.0
    assert axis_angle_difference_deg(d.yaw_deg, 20.0) < 0.3


def test_module_clipped_by_the_image_border_is_not_a_short_module(cladding):
    # a 300 mm module of which only about 200 mm is in the image
    T = looking_down(0, 0, 600)
    half_width_mm = 640 / 909 * 580  # image half width at the top face, ~408 mm
    part = box("cladding_long", half_width_mm - 100, 0, 0)
    render = Renderer(scene_of(part)).render(T, seed=2)
    result = detect_materials(render.frame, cladding)
    assert result.detections == []
    assert any("border" in r.reason for r in result.rejections)


def test_module_cut_by_a_large_hole_in_the_depth_is_rejected(cladding):
    part = box("cladding_long", 0, 0, 0)
    render = Renderer(scene_of(part)).render(looking_down(0, 0, 700), seed=4)
    frame = render.frame
    depth = frame.depth_mm.copy()
    depth[:, 700:900] = 0.0  # e.g. sunlight on the right third of the module: no depth there
    cut = Frame(depth_mm=depth, color=frame.color, K=frame.K, T_base_cam=frame.T_base_cam)
    result = detect_materials(cut, cladding)
    assert result.detections == []
    # the same frame without the hole: the module is found
    assert [d.material for d in detect_materials(frame, cladding).detections] == ["cladding_long"]


def test_stacked_parts_highest_first_and_the_covered_one_left(cladding):
    lower = box("cladding_long", 0, 0, 10)
    upper = box("cladding_short", 20, 5, 25, z=20.0)
    beside = box("cladding_short", -50, 250, 0)
    render = Renderer(scene_of(lower, upper, beside)).render(looking_down(0, 50, 1000), seed=6)
    result = detect_materials(render.frame, cladding)
    assert [d.material for d in result.detections] == ["cladding_short", "cladding_short"]
    top, other = result.detections
    assert top.center[2] == pytest.approx(40.0, abs=1.0)
    assert np.linalg.norm(top.center[:2] - upper.top_center()[:2]) < 2.0
    assert other.center[2] == pytest.approx(20.0, abs=1.0)


def test_matching_is_by_absolute_size_not_ratio():
    # a 240 x 80 board has the ratio of a 300 x 100 module: it must not match it
    materials = [Material("cladding_long", 300, 100, 20, 8)]
    small = scene_of(box("cladding_long", 0, 0, 0))
    small.boxes[0].size = (240.0, 80.0, 20.0)
    render = Renderer(small).render(looking_down(0, 0, 700), seed=1)
    result = detect_materials(render.frame, materials)
    assert result.detections == []
    (rej,) = result.rejections
    assert "matches no material" in rej.reason
    assert rej.length_mm == pytest.approx(240, abs=1) and rej.width_mm == pytest.approx(80, abs=1)


def test_known_table_height_can_be_given(cladding):
    render = Renderer(scene_of(box("cladding_short", 0, 0, 45))).render(looking_down(0, 0, 900), seed=8)
    result = detect_materials(render.frame, cladding, DetectionParams(table_z_mm=0.0))
    assert result.table_z_mm == 0.0
    assert len(result.detections) == 1


def test_no_valid_depth_is_an_error(cladding):
    render = Renderer(scene_of(box("cladding_short", 0, 0, 0))).render(looking_down(), noise=DepthNoise.none())
    f = render.frame
    empty = Frame(depth_mm=np.zeros_like(f.depth_mm), color=f.color, K=f.K, T_base_cam=f.T_base_cam)
    with pytest.raises(NoValidDepth):
        detect_materials(empty, cladding)


def test_empty_table_gives_no_detections(cladding):
    render = Renderer(scene_of()).render(looking_down(), seed=3)
    result = detect_materials(render.frame, cladding)
    assert result.detections == [] and result.rejections == []


def test_table_height_peaks_are_scipys_local_maxima():
    """``vision.detect`` finds the height histogram's peaks without importing SciPy's signal package (half a
    second of start-up): the same indices as ``scipy.signal.find_peaks`` with no conditions, flat tops and
    ends included."""
    from scipy.signal import find_peaks

    from vision.detect import _local_maxima

    rng = np.random.default_rng(7)
    for n in range(0, 60):
        for _ in range(20):
            x = rng.integers(0, 4, size=n).astype(float)
            if n and rng.random() < 0.5:
                x = np.convolve(x, np.ones(3) / 3, mode="same")
            assert _local_maxima(x).tolist() == find_peaks(x)[0].tolist(), x
