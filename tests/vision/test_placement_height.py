"""A placed part's top face in 3D from rendered D435 frames: its height and tilt, and its edges against the plan
where tight joints merge it with its neighbours (rendered by the sim, which renders boxes in any pose)."""

import numpy as np
import pytest
from helpers import looking_down, scene_of

from drivers.world.render import DepthNoise, Renderer
from drivers.world.scene import Box
from vision.camera import deproject_to_base
from vision.errors import NoValidDepth
from vision.frame import Frame
from vision.placement import measure_against_plan, measure_top_face
from vision.poses import pose_from_xyzrpy, yaw_deg

TILE = (200.0, 100.0, 20.0)
#: The noise draws each case is measured on.
SEEDS = range(4)


def _box(pose, size=TILE, color=(170, 120, 90)) -> Box:
    return Box(size, pose_from_xyzrpy(pose), color, "tile")


def _true_top(b: Box) -> tuple[np.ndarray, float, float]:
    """The top face's centre, its tilt (deg) and the direction it slopes down toward (deg about base z)."""
    n = b.T_base_box[:3, 2]
    return b.top_center(), float(np.degrees(np.arccos(n[2]))), float(np.degrees(np.arctan2(n[1], n[0])))


@pytest.mark.parametrize(
    "pose",
    [
        [400, 0, 0, 0, 0, 15],  # flat on the table
        [400, 0, 30, 0, 0, -40],  # flat on something 30 mm up
        [400, 0, 0, 3, 0, 20],  # tilted 3 deg about its length
        [400, 0, 0, 0, -8, 20],  # tilted 8 deg about its width
        [400, 20, 10, 2, 19.5, -35],  # tipped into a gap
    ],
)
def test_the_top_faces_height_and_tilt_are_measured_within_half_a_millimetre_and_a_third_of_a_degree(pose):
    b = _box(pose)
    top, tilt, toward = _true_top(b)
    renderer = Renderer(scene_of(b))
    clean = renderer.render_clean(looking_down(top[0] + 5, top[1] - 3, top[2] + 450, yaw=pose[5]))
    for seed in SEEDS:
        f = renderer.apply_noise(clean, seed=seed).frame
        face = measure_top_face(f, top[:2], yaw_deg(b.T_base_box), TILE[0], TILE[1], top[2])
        assert face.z_mm == pytest.approx(top[2], abs=0.5)
        assert face.tilt_deg == pytest.approx(tilt, abs=0.3)
        if tilt > 1.0:
            assert abs((face.tilt_toward_deg - toward + 180) % 360 - 180) < 3.0
        assert face.points > 2000 and face.rms_mm < 2.0


def test_a_board_seen_from_its_inspection_height_is_measured_as_well():
    b = _box([700, 0, 50, 1.5, 0.5, 0], size=(600.0, 400.0, 12.0))
    top, tilt, _ = _true_top(b)
    f = Renderer(scene_of(b)).render(looking_down(top[0], top[1], top[2] + 656), seed=2).frame
    face = measure_top_face(f, top[:2], 0.0, 600, 400, top[2])
    assert face.z_mm == pytest.approx(top[2], abs=0.5) and face.tilt_deg == pytest.approx(tilt, abs=0.3)


def test_the_sim_renders_a_tilted_box_where_it_is():
    b = _box([400, 0, 0, 4, -7, 30])
    top, _, _ = _true_top(b)
    r = Renderer(scene_of(b)).render(looking_down(top[0], top[1], top[2] + 450), noise=DepthNoise.none())
    pts = deproject_to_base(r.frame.depth_mm, r.frame.K, r.frame.T_base_cam)[(r.object_id == 0) & (r.face == 5)]
    # every depth point of its top face lies on the plane of the box's top face
    n = b.T_base_box[:3, 2]
    assert np.abs((pts - top) @ n).max() < 0.05 and len(pts) > 10_000


def test_no_depth_is_refused_never_guessed():
    b = _box([400, 0, 0, 0, 0, 0])
    f = Renderer(scene_of(b)).render(looking_down(400, 0, 470), seed=1).frame
    empty = Frame(np.zeros_like(f.depth_mm), f.color, f.K, f.T_base_cam)
    with pytest.raises(NoValidDepth, match="too few depth points"):
        measure_top_face(empty, (400, 0), 0.0, *TILE[:2], 20.0)
    # depth left only on a few pixels of the face: too few to trust
    sparse = f.depth_mm.copy()
    sparse[np.random.default_rng(0).random(sparse.shape) < 0.97] = 0.0
    with pytest.raises(NoValidDepth, match="too few depth points"):
        measure_top_face(Frame(sparse, f.color, f.K, f.T_base_cam), (400, 0), 0.0, *TILE[:2], 20.0)
    # a rectangle out of view has no depth either
    with pytest.raises(NoValidDepth):
        measure_top_face(f, (2400, 0), 0.0, *TILE[:2], 20.0)


def _tight_row(gap_mm: float, seed: int = 5) -> tuple[list[Box], np.ndarray]:
    """Two rows of four tiles ``gap_mm`` apart, each off its planned place by a few tenths (the planned centres)."""
    rng = np.random.default_rng(seed)
    boxes, planned = [], []
    for k in range(4):
        for r in range(2):
            c = np.array([400 + k * (200 + gap_mm), r * (100 + gap_mm)])
            e = rng.normal(0.0, 0.3, 3)
            boxes.append(_box([c[0] + e[0], c[1] + e[1], 0, 0, 0, 0.2 * e[2]]))
            planned.append(c)
    return boxes, np.array(planned)


def test_a_tile_3mm_from_its_neighbours_is_measured_against_the_plans_edges():
    boxes, planned = _tight_row(3.0)
    renderer = Renderer(scene_of(*boxes))
    for k in (2, 5):  # tiles with neighbours on three sides
        b = boxes[k]
        top, _, _ = _true_top(b)
        f = renderer.render(looking_down(planned[k][0], planned[k][1], 470), seed=k).frame
        m = measure_against_plan(f, planned[k], 0.0, TILE[0], TILE[1], 20.0, search_mm=6.0)
        assert m.sides == 4 and m.center is not None
        assert np.hypot(*(m.center[:2] - top[:2])) < 0.3
        assert abs(m.yaw_deg - yaw_deg(b.T_base_box)) < 0.1
        # each side found a fraction of a pixel inside the true edge (the centre is not pulled)
        assert 198.5 < m.length_mm < 200.2 and 98.5 < m.width_mm < 100.2
        assert m.center[2] == pytest.approx(20.0, abs=0.5) and m.top.tilt_deg < 0.3


def test_tiles_butted_together_show_no_edge_between_them_and_are_measured_in_height_only():
    boxes = [_box([400 + k * 200.0, 0, 0, 0, 0, 0]) for k in range(3)]
    f = Renderer(scene_of(*boxes)).render(looking_down(600, 0, 470), seed=3).frame
    m = measure_against_plan(f, (600, 0), 0.0, TILE[0], TILE[1], 20.0, search_mm=6.0)
    assert m.sides == 2 and m.center is None  # its ends touch its neighbours: no joint to see
    assert m.top.z_mm == pytest.approx(20.0, abs=0.5)
