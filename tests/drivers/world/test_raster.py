"""The rasteriser against the ray caster it replaced, and its exact coverage."""

import numpy as np
import pytest
from helpers import CLADDING, box, looking_down, scene_of

from drivers.world import raster
from drivers.world.layout import random_pickup_scene
from drivers.world.render import NO_HIT, TABLE_ID, DepthNoise, RayCastRenderer, Renderer, default_intrinsics
from drivers.world.scene import Chessboard
from vision.poses import pose_from_xyzrpy


def _shoelace(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _coverage_image(poly: np.ndarray, w: int = 60, h: int = 50) -> np.ndarray:
    """Each pixel's covered area: the exact coverage where an edge crosses it, else 1 where its centre is inside."""
    batch = raster._Polygons([poly], w, h)
    lo, hi, (_, rows, cols, cov) = batch.scan(np.array([True]))
    img = np.zeros((h, w))
    for j, a, b in zip(range(int(batch.r0[0]), int(batch.r1[0])), lo, hi, strict=True):
        if a <= b:
            img[j, max(a, 0) : min(b, w - 1) + 1] = 1.0
    img[rows, cols] = cov
    return img


@pytest.mark.parametrize("seed", range(6))
def test_coverage_adds_up_to_the_polygons_area(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(20, 30, 2)
    length, width, angle = rng.uniform(4, 30), rng.uniform(0.2, 12) if seed % 2 else 0.4, rng.uniform(0, np.pi)
    d1 = np.array([np.cos(angle), np.sin(angle)])
    d2 = np.array([-d1[1], d1[0]])
    quad = np.array([c - length / 2 * d1 - width / 2 * d2, c + length / 2 * d1 - width / 2 * d2])
    quad = np.concatenate([quad, quad[::-1] + width * d2])
    img = _coverage_image(quad)
    assert img.min() >= 0.0 and img.max() <= 1.0
    assert img.sum() == pytest.approx(_shoelace(quad), abs=1e-9)


def test_coverage_of_a_rectangle_is_its_overlap_with_each_pixel():
    rect = np.array([[10.2, 5.5], [20.7, 5.5], [20.7, 8.25], [10.2, 8.25]])
    img = _coverage_image(rect)
    # pixel (row 6, column 10) covers [9.5, 10.5] x [5.5, 6.5]: the rectangle holds x from 10.2
    assert img[6, 10] == pytest.approx(0.3)
    assert img[8, 15] == pytest.approx(0.75)  # y from 7.5 to 8.25
    assert img[8, 21] == pytest.approx(0.2 * 0.75)  # the corner: x from 20.5 to 20.7, y from 7.5 to 8.25
    assert img[7, 15] == 1.0 and img[4, 15] == 0.0


def _views(scene, T):
    return RayCastRenderer(scene).render_clean(T), Renderer(scene).render_clean(T)


@pytest.mark.parametrize(
    "pose",
    [[0, 0, 1000, 180, 0, 0], [100, -200, 700, 160, 15, 30], [-300, 100, 450, 170, -8, 95]],
    ids=["above", "tilted", "near"],
)
def test_the_rasteriser_sees_what_the_ray_caster_sees(pose):
    scene = random_pickup_scene(CLADDING, 18, 3, area=(-650, -360, 650, 360), stack_probability=0.3, gap_mm=10)
    scene.chessboard = Chessboard((9, 6), 25.0, pose_from_xyzrpy([-500, 200, 4, 0, 0, 12]))
    T = pose_from_xyzrpy(pose)
    old, new = _views(scene, T)
    assert np.array_equal(old.object_id, new.object_id) and np.array_equal(old.face, new.face)
    seen = old.object_id != NO_HIT
    assert np.abs(old.depth_mm - new.depth_mm)[seen].max() < 0.01  # exact plane depth, float32
    colour = np.abs(old.rgb - new.rgb).max(axis=2)
    assert colour.mean() < 0.5 and np.percentile(colour, 99.9) < 40  # the same but at edges (3x3 samples there)


def test_edge_colour_is_closer_to_the_true_pixel_mean_than_nine_samples():
    scene = scene_of(box("cladding_short", 13.3, 7.7, 21.0), box("cladding_long", -200, 100, 60.0))
    scene.boxes.append(box("cladding_short", -180, 110, 70.0, z=20.0))
    T = pose_from_xyzrpy([20, 10, 600, 165, 10, 20])
    truth = RayCastRenderer(scene).render_clean(T, supersample=10)  # 100 samples a pixel
    old, new = _views(scene, T)
    err_old = np.abs(old.rgb - truth.rgb).max(axis=2)
    err_new = np.abs(new.rgb - truth.rgb).max(axis=2)
    assert err_new.max() < 8 < err_old.max() and err_new.mean() < err_old.mean() / 3


def test_parts_butted_together_show_no_seam():
    tiles = [box("cladding_short", 400.3 + k * 200.0, 0, 0) for k in range(3)]  # joints off pixel centres
    r = Renderer(scene_of(*tiles)).render_clean(looking_down(600, 0, 470))
    gray = r.rgb.mean(axis=2)
    top = gray[r.object_id == 1].max()
    cols = np.flatnonzero(r.object_id[360] >= 0)
    band = gray[300:420, cols.min() + 3 : cols.max() - 2]  # along the row of tiles, off its two ends
    assert len(np.unique(r.object_id[300:420, cols.min() + 3 : cols.max() - 2])) == 3
    assert np.abs(band - top).max() < 0.5  # the joints between the tiles are as bright as their tops


def test_a_part_reaching_behind_the_camera_is_clipped_not_lost():
    long_part = box("cladding_long", 150.37, 0.21, 90)
    long_part.size = (3000.0, 100.0, 20.0)  # along y, from y = -1500 to 1500
    T = pose_from_xyzrpy([0, -300, 60, -90, 0, 0])  # looking along +y from above and beside the part's middle
    old, new = _views(scene_of(long_part), T)
    assert (new.object_id == 0).sum() > 1000
    assert (old.object_id != new.object_id).sum() < 10  # pixel centres on an edge may go either way
    seen = (old.object_id == 0) & (new.object_id == 0)
    assert np.abs(old.depth_mm - new.depth_mm)[seen].max() < 0.01


def test_a_pose_seen_again_gives_the_same_view_and_owns_its_arrays():
    board = Chessboard((9, 6), 25.0, pose_from_xyzrpy([-100, -60, 4, 0, 0, 10]))
    scene = scene_of(box("cladding_long", 200, 150, 30))
    scene.chessboard = board
    r = Renderer(scene)
    a = r.render_clean(looking_down(0, 0, 600))
    a.rgb[:] = 0.0
    a.depth_mm[:] = 0.0
    b = r.render_clean(looking_down(0, 0, 600))
    c = Renderer(scene).render_clean(looking_down(0, 0, 600))
    assert b.rgb.max() > 200 and (b.object_id == TABLE_ID).any()
    assert np.array_equal(b.rgb, c.rgb) and np.array_equal(b.depth_mm, c.depth_mm)


def test_smaller_images_and_other_intrinsics_match_the_ray_caster():
    K, _, _ = default_intrinsics()
    K = K.copy()
    K[0, 2] -= 300.0  # a window of the image, as the cell camera casts around a bed
    K[1, 2] -= 200.0
    scene = scene_of(box("cladding_long", 30, -20, 15), box("cladding_short", -150, 40, 80))
    old = RayCastRenderer(scene).render_clean(looking_down(0, 0, 700), K, 320, 240)
    new = Renderer(scene).render_clean(looking_down(0, 0, 700), K, 320, 240)
    assert new.depth_mm.shape == (240, 320)
    assert np.array_equal(old.object_id, new.object_id)
    assert np.abs(old.depth_mm - new.depth_mm).max() < 0.01
    with pytest.raises(ValueError, match="width and height"):
        Renderer(scene).render_clean(looking_down(), K)


def test_noise_is_added_to_the_rasterised_view_as_before():
    scene = scene_of(box("cladding_short", 0, 0, 0))
    noisy = Renderer(scene).render(looking_down(0, 0, 450), seed=3).frame
    ideal = Renderer(scene).render(looking_down(0, 0, 450), noise=DepthNoise.none()).frame
    top = np.isclose(ideal.depth_mm, 430.0)
    assert top.sum() > 10000
    d = noisy.depth_mm[top]
    assert np.median(d[d > 0]) == pytest.approx(430.0, abs=0.5)


def test_parts_beside_the_image_are_left_out_and_those_across_its_border_cut():
    parts = [box("cladding_long", x, 0, yaw) for x, yaw in ((0, 10), (760, 30), (900, 0), (-2000, 5))]
    old, new = _views(scene_of(*parts), looking_down(0, 0, 1000))
    assert set(np.unique(new.object_id)) == {TABLE_ID, 0, 1}  # part 2 lies just beyond the right border
    assert (old.object_id != new.object_id).sum() < 10


def test_the_cameras_corners_of_all_boxes_at_once_are_each_boxs_corners():
    from drivers.sim.camera import box_corners

    parts = [box("cladding_long", 10, 20, 30), box("cladding_short", -100, 5, 80, z=20)]
    parts[1].T_base_box = pose_from_xyzrpy([1, 2, 3, 10, 20, 30])
    expected = np.stack([Renderer.box_corners(b) for b in parts])
    assert np.allclose(box_corners(parts), expected, atol=1e-9)
