"""The deposit occupancy map on images of the simulated print bed: segmentation under mixed lighting, fusion
from several poses against the sim's truth, unseen cells, and the projection's geometry."""

import numpy as np
import pytest

from drivers.world.bed import PrintBed
from vision.camera import intrinsics
from vision.deposit_map import DepositMap, GridSpec, segment
from vision.errors import VisionError
from vision.poses import pose_from_xyzrpy

K = intrinsics(878.0, 878.0, 323.5, 243.5)  # 648 x 488: 138 x 104 mm at 187 mm, as in the paper
T_BED = pose_from_xyzrpy([500.0, -200.0, 10.0, 0.0, 0.0, 0.0])


def _bed_with_mesh(seed=2, leftovers=6) -> PrintBed:
    bed = PrintBed(T_BED, seed=seed, gap_probability_per_mm=0.0)
    bed.add_leftovers(leftovers)
    R, t = T_BED[:3, :3], T_BED[:3, 3]
    for k in range(6):
        y = 100 + 12 * k
        bed.deposit(R @ [50, y, 0] + t, R @ [350, y, 0] + t, feed_mm=300 * 0.935, line=k)
    for k in range(6):
        x = 150 + 15 * k
        bed.deposit(R @ [x, 60, 0] + t, R @ [x, 250, 0] + t, feed_mm=190 * 0.935, line=6 + k)
    return bed


def _camera_over(x, y, yaw=0.0):
    return pose_from_xyzrpy([T_BED[0, 3] + x, T_BED[1, 3] + y, T_BED[2, 3] + 187.0, 180, 0, yaw])


def _grid() -> GridSpec:
    return GridSpec((0.0, 0.0), (400.0, 300.0))


def test_segmentation_finds_the_filament_under_mixed_lighting_and_not_the_bed():
    bed = _bed_with_mesh()
    T = _camera_over(200, 130)
    color, depth = bed.render(K, T, 648, 488, np.random.default_rng(0))
    assert depth[244, 324] == pytest.approx(187.0, abs=0.01)
    mask = segment(color).astype(bool)
    # truth in the image: the bed's coverage rasters warped into the camera
    import cv2

    H = bed.image_from_bed(K, T, bed.raster_mm)
    truth = cv2.warpPerspective(np.maximum(bed.new, bed.old), H, (648, 488)) > 127
    edge = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5))) != cv2.erode(truth.astype(np.uint8), np.ones((5, 5)))
    inner = ~edge
    assert np.mean(mask[truth & inner]) > 0.99  # sensitivity away from bead edges
    assert np.mean(~mask[~truth & inner]) > 0.995  # specificity


def test_fusing_a_survey_maps_the_print_against_truth_and_leaves_unseen_cells_at_one_half():
    bed = _bed_with_mesh()
    m = DepositMap(_grid(), T_base_bed=T_BED)
    rng = np.random.default_rng(1)
    for x in (120, 200, 280):
        for y in (90, 170):
            T = _camera_over(x, y, yaw=float(rng.uniform(-30, 30)))
            color, _ = bed.render(K, T, 648, 488, rng)
            m.fuse_image(color, K, T)
    assert m.images == 6
    p = m.probability()
    seen = m.observed()
    assert 0.3 < seen.mean() < 0.9
    assert np.all(p[~seen] == 0.5)
    truth = bed.truth_on_grid(m.grid.origin_mm, m.grid.cell_mm, m.grid.shape) >= 0.5
    leftover = _leftover_on_grid(bed, m.grid)
    scored = seen & ~leftover  # cells of earlier prints are the survey's business, not this test's
    pred = p > 0.5
    tp = np.sum(pred & truth & scored)
    tn = np.sum(~pred & ~truth & scored)
    fp = np.sum(pred & ~truth & scored)
    fn = np.sum(~pred & truth & scored)
    sensitivity, specificity = tp / (tp + fn), tn / (tn + fp)
    assert sensitivity > 0.95 and specificity > 0.99, (sensitivity, specificity)


def _leftover_on_grid(bed: PrintBed, grid: GridSpec) -> np.ndarray:
    saved = bed.new
    bed.new = bed.old
    try:
        return bed.truth_on_grid(grid.origin_mm, grid.cell_mm, grid.shape) > 0.0
    finally:
        bed.new = saved


def test_line_width_from_coverage_is_within_a_tenth_of_a_millimetre():
    bed = PrintBed(T_BED, seed=4, gap_probability_per_mm=0.0, width_noise=0.0)
    R, t = T_BED[:3, :3], T_BED[:3, 3]
    w = bed.deposit(R @ [100, 150, 0] + t, R @ [300, 150, 0] + t, feed_mm=200 * 0.935, line=0)
    m = DepositMap(_grid(), T_base_bed=T_BED)
    for x in (150, 200, 250):
        color, _ = bed.render(K, _camera_over(x, 150), 648, 488, np.random.default_rng(x))
        m.fuse_image(color, K, _camera_over(x, 150))
    cov = m.coverage()
    i0, i1 = (np.array([140.0, 160.0]) / m.grid.cell_mm).astype(int)
    cols = (np.arange(160.0, 240.0, 5.0) / m.grid.cell_mm).astype(int)
    widths = cov[i0:i1, cols].sum(axis=0) * m.grid.cell_mm
    assert w == pytest.approx(bed.width_from_feed(200 * 0.935, 200), rel=1e-9)
    assert np.mean(widths) == pytest.approx(w, abs=0.1)


def test_the_projection_puts_a_bed_point_where_the_camera_sees_it():
    m = DepositMap(_grid(), T_base_bed=T_BED)
    T = _camera_over(200, 130, yaw=25.0)
    H = m.image_from_cells(K, T)
    ij = m.grid.cell_of(np.array([[210.0, 140.0]]))[0]
    uv = H @ np.array([ij[1], ij[0], 1.0])
    uv = uv[:2] / uv[2]
    from vision.camera import project_from_base

    p_base = T_BED[:3, :3] @ np.array([210.0, 140.0, 0.0]) + T_BED[:3, 3]
    uv_ref, _ = project_from_base(p_base[None], K, T)
    assert np.allclose(uv, uv_ref[0], atol=1e-6)


def test_a_camera_not_looking_at_the_bed_is_refused():
    m = DepositMap(_grid(), T_base_bed=T_BED)
    sideways = pose_from_xyzrpy([700, -70, 197, 90, 0, 0])
    with pytest.raises(VisionError, match=r"not looking at the bed|horizon"):
        m.fuse(np.zeros((488, 648), np.uint8), K, sideways)
    with pytest.raises(VisionError, match="p_hit"):
        DepositMap(_grid(), p_hit=0.4)
