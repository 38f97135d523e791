"""Fibre orientation per element: ranking by view angle, occlusion, rectification of tilted surfaces, and
the whole pipeline on analytic frames of a striped plane with a known fibre direction."""

import numpy as np
import pytest

from vision.camera import intrinsics
from vision.errors import NoValidDepth, VisionError
from vision.fibre import fibre_directions
from vision.fibre_map import inspect_fibre, rank_views, tangent_frames
from vision.frame import Frame
from vision.poses import pose_from_xyzrpy
from vision.surface import surface_mesh

K = intrinsics(900.0, 900.0, 319.5, 239.5)
W, H = 640, 480


def _plane_frame(tilt_deg, fibre_deg, T_base_cam, period_mm=1.6, centre=(0.0, 0.0, 0.0)):
    """A frame of the plane through ``centre`` tilted ``tilt_deg`` about base x, striped along the direction
    ``fibre_deg`` in its tangent plane (from base x, counter-clockwise about the upward normal)."""
    t = np.radians(tilt_deg)
    n = np.array([0.0, -np.sin(t), np.cos(t)])
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.cross(n, [1.0, 0.0, 0.0])
    a = np.radians(fibre_deg)
    across = -np.sin(a) * e1 + np.cos(a) * e2  # the stripes vary across the fibres
    R, c = T_base_cam[:3, :3], T_base_cam[:3, 3]
    vv, uu = np.mgrid[0:H, 0:W]
    grey = np.zeros((H, W))
    depth = np.zeros((H, W))
    offsets = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
    for du, dv in offsets:  # 4 samples a pixel against aliasing
        rays = np.stack([(uu + du - K[0, 2]) / K[0, 0], (vv + dv - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
        d = rays @ R.T
        s = ((np.asarray(centre) - c) @ n) / (d @ n)
        p = c + s[..., None] * d
        q = (p - centre) @ across
        grey += 0.5 + 0.5 * np.cos(2 * np.pi * q / period_mm)
        depth += s / len(offsets)
    img = (40 + 170 * grey / len(offsets)).astype(np.uint8)
    return Frame(depth.astype(np.float32), np.dstack([img] * 3), K, T_base_cam)


def _above(tilt_deg=0.0, distance=300.0):
    """A camera looking straight down at the origin from ``distance``."""
    return pose_from_xyzrpy([0, 0, distance, 180, 0, 0])


def test_the_tangent_frame_starts_from_base_x_and_turns_about_the_normal():
    n = np.array([[0.0, 0.0, 1.0], [0.0, -np.sin(0.7), np.cos(0.7)], [1.0, 0.0, 0.0]])
    e1, e2 = tangent_frames(n)
    assert np.allclose(e1[0], [1, 0, 0]) and np.allclose(e2[0], [0, 1, 0])
    assert np.allclose(e1[1], [1, 0, 0]) and np.allclose(e2[1], np.cross(n[1], [1, 0, 0]))
    assert np.allclose(e1[2], [0, 1, 0])  # a normal along x: base y is the reference
    assert np.allclose((e1 * n).sum(1), 0) and np.allclose(np.cross(e1, e2), n)


@pytest.mark.parametrize("tilt", [0.0, 40.0])
def test_angles_on_a_flat_and_a_40_degree_tilted_plane_are_read_in_its_tangent_plane(tilt):
    f = _plane_frame(tilt, 30.0, _above())
    box = ([-60, -45, -80], [60, 45, 80])
    r = inspect_fibre([f], box, 10.0)
    good = [e for e in r.results if e.rank == "good"]
    assert len(good) >= 40
    assert all(e.n_systems == 1 for e in good)
    err = np.abs(np.array([e.angles_deg[0] for e in good]) - 30.0)
    assert err.mean() < 0.5 and err.max() < 1.5
    # the 3D directions lie in the plane along the stripes
    t = np.radians(tilt)
    d_true = np.cos(np.radians(30)) * np.array([1, 0, 0]) + np.sin(np.radians(30)) * np.array([0, np.cos(t), np.sin(t)])
    assert min(abs(float(e.directions[0] @ d_true)) for e in good) > np.cos(np.radians(1.5))
    # without rectification the tilted plane's stripes look turned: the image itself is not the tangent plane
    if tilt:
        raw = fibre_directions(f.color[200:280, 280:360])
        assert abs(raw.angles_deg[0] - 30.0) > 5.0


def test_ranks_follow_the_view_angle_and_each_element_is_read_in_its_best_view():
    f_above = _plane_frame(50.0, 0.0, _above())
    m = surface_mesh(_points(f_above), 10.0)
    ranking = rank_views(m, [f_above], good_deg=45.0, acceptable_deg=65.0)
    # the angle to the camera centre: 50 degrees under the camera, more or less towards the plane's ends
    centre = np.argmin(np.linalg.norm(m.centres[:, :2], axis=1))
    assert ranking.angle_deg[centre] == pytest.approx(50.0, abs=1.5)
    a, rank = ranking.angle_deg, ranking.rank
    seen = ranking.view >= 0
    assert np.all(rank[seen & (a <= 45.0)] == "good") and np.all(rank[seen & (a > 45.0) & (a <= 65.0)] == "acceptable")
    assert np.all(rank[a > 65.0] == "not_evaluated") and np.all(ranking.view[a > 65.0] == -1)
    assert {"good", "acceptable"} <= set(rank[seen])
    # a second camera square to the plane: every element it sees is read there, and is good
    T = pose_from_xyzrpy([0, 0, 0, 50, 0, 0]) @ pose_from_xyzrpy([0, 0, 300, 180, 0, 0])
    f_square = _plane_frame(50.0, 0.0, T)
    both = rank_views(m, [f_above, f_square])
    in_square = both.view == 1
    assert in_square.sum() > 150  # the part of the plane that camera sees
    assert np.all(both.angle_deg[in_square] < 25.0) and set(both.rank[in_square]) == {"good"}
    first = np.isfinite(ranking.angle_deg)
    assert np.all(both.angle_deg[first] <= ranking.angle_deg[first] + 1e-9)  # never a worse view than before
    with pytest.raises(VisionError, match="good_deg"):
        rank_views(m, [f_above], good_deg=70.0, acceptable_deg=60.0)


def test_an_element_hidden_behind_something_nearer_is_not_read_in_that_view():
    f = _plane_frame(0.0, 0.0, _above())
    m = surface_mesh(_points(f), 10.0)
    blocked = f.depth_mm.copy()
    blocked[:, : W // 2] = 150.0  # a board 150 mm from the camera over the left half
    g = Frame(blocked, f.color, f.K, f.T_base_cam)
    r = rank_views(m, [g])
    left = m.centres[:, 0] < -5.0  # the camera's left (image u < cx) is base x < 0 looking down
    inner_right = (m.centres[:, 0] > 5.0) & (m.centres[:, 0] < 90.0) & (np.abs(m.centres[:, 1]) < 70.0)
    assert np.all(r.view[left] == -1) and np.all(r.view[inner_right] == 0)


def _points(frame):
    from vision.surface import frame_points

    return frame_points(frame, 2)


def test_the_json_output_lists_every_element():
    f = _plane_frame(0.0, -45.0, _above())
    r = inspect_fibre([f], ([-50, -40, -5], [50, 40, 5]))
    doc = r.to_json()
    assert doc["elements"] == len(r.results) == 80 and doc["evaluated"] == len(r.evaluated)
    first = doc["results"][0]
    assert set(first) == {"id", "x", "y", "z", "n_systems", "angles_deg", "rank", "confidence", "spacing_mm"}
    assert doc["method"] == "lattice" and first["spacing_mm"] == pytest.approx(1.6, rel=0.08)  # the stripes' period
    hog = inspect_fibre([f], ([-50, -40, -5], [50, 40, 5]), method="hog").to_json()
    assert hog["method"] == "hog" and set(hog["results"][0]) == set(first) - {"spacing_mm"}
    assert all(abs(a + 45.0) < 1.5 for e in doc["results"] if e["rank"] == "good" for a in e["angles_deg"])
    with pytest.raises(VisionError, match="no frames"):
        inspect_fibre([])
    dark = Frame(np.zeros_like(f.depth_mm), f.color, f.K, f.T_base_cam)
    with pytest.raises(NoValidDepth, match="frame 1 has no valid depth"):
        inspect_fibre([f, dark])
