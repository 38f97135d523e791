"""The simulated D435: geometry, the noise model's statistics, and determinism."""

import numpy as np
import pytest
from helpers import box, looking_down, scene_of

from drivers.world.render import NO_HIT, TABLE_ID, TOP_FACE, DepthNoise, Renderer
from drivers.world.scene import Chessboard, Scene
from vision.camera import base_height_map, project_from_base
from vision.poses import pose_from_xyzrpy


def test_ideal_depth_is_exact_geometry():
    part = box("cladding_long", 30, -20, 15)
    r = Renderer(scene_of(part)).render(looking_down(0, 0, 800), noise=DepthNoise.none())
    f = r.frame
    z = base_height_map(f.depth_mm, f.K, f.T_base_cam)
    uv, _ = project_from_base(part.top_center()[None], f.K, f.T_base_cam)
    u, v = np.rint(uv[0]).astype(int)
    assert f.depth_mm[v, u] == pytest.approx(780.0, abs=1e-3)  # camera 800 above, top face at 20
    assert r.object_id[v, u] == 0 and r.face[v, u] == TOP_FACE
    assert np.nanmax(np.abs(z[r.object_id == TABLE_ID])) < 1e-3  # the table is the plane z = 0
    assert (r.object_id != NO_HIT).all()


@pytest.mark.parametrize("distance", [450.0, 1000.0])
def test_depth_noise_follows_the_d435_model(distance):
    r = Renderer(scene_of()).render(looking_down(0, 0, distance), seed=1)
    d = r.frame.depth_mm
    centre = d[200:520, 400:880]
    valid = centre[centre > 0]
    expected = 0.08 * distance**2 / (430 * 50)  # 0.75 mm at 450 mm, 3.7 mm at 1 m
    measured = np.std(valid - np.median(valid))
    quantisation = 1 / np.sqrt(12)  # depth in whole millimetres
    assert measured == pytest.approx(np.hypot(expected, quantisation), rel=0.1)
    assert (d == 0).mean() == pytest.approx(0.01, abs=0.004)  # about 1 % dropouts


def test_stereo_shadow_falls_on_the_left_of_raised_parts():
    part = box("cladding_long", 0, 0, 0)
    part.size = (300.0, 100.0, 60.0)
    noise = DepthNoise(dropout_fraction=0.0, edge_drop_probability=0.0, flying_pixel_probability=0.0)
    r = Renderer(scene_of(part)).render(looking_down(0, 0, 500), noise=noise, seed=0)
    d = r.frame.depth_mm
    row = d[360]
    on_part = np.flatnonzero(r.object_id[360] == 0)
    left, right = on_part.min(), on_part.max()
    # the shadow is f * B * (1/440 - 1/500) = 12.4 px wide, left of the part only
    assert (row[left - 11 : left] == 0).all()
    assert (row[left - 20 : left - 14] > 0).all()
    assert (row[right + 1 : right + 12] > 0).all()


def test_edges_are_antialiased_and_noise_is_seeded():
    scene = scene_of(box("cladding_short", 13.3, 7.7, 21.0))
    a = Renderer(scene).render(looking_down(), seed=7).frame
    b = Renderer(scene).render(looking_down(), seed=7).frame
    c = Renderer(scene).render(looking_down(), seed=8).frame
    assert np.array_equal(a.depth_mm, b.depth_mm) and np.array_equal(a.color, b.color)
    assert not np.array_equal(a.depth_mm, c.depth_mm)
    ideal = Renderer(scene).render(looking_down(), noise=DepthNoise.none())
    gray = ideal.frame.color.mean(axis=2)
    edge = ideal.object_id != np.roll(ideal.object_id, 1, axis=1)
    table, top = gray[ideal.object_id == TABLE_ID].mean(), gray[ideal.object_id == 0].mean()
    between = (gray[edge] > table + 5) & (gray[edge] < top - 5)
    assert between.mean() > 0.5  # edge pixels mix the two colours by coverage


def test_chessboard_is_printed_with_a_black_first_square():
    board = Chessboard(pattern=(9, 6), square_mm=25.0, T_base_board=pose_from_xyzrpy([-100, -60, 4, 0, 0, 0]))
    scene = Scene(boxes=[], chessboard=board)
    r = Renderer(scene).render(looking_down(0, 0, 500), noise=DepthNoise.none())
    f = r.frame
    probe = board.T_base_board @ np.array([[-12.5, -12.5, 0, 1], [12.5, -12.5, 0, 1], [-37.5, -37.5, 0, 1]]).T
    uv, _ = project_from_base(probe[:3].T, f.K, f.T_base_cam)
    px = [f.color[int(round(v)), int(round(u))].mean() for u, v in uv]
    assert px[0] < 50 and px[1] > 200 and px[2] > 200  # black, white, white margin
    assert f.depth_mm[int(round(uv[0, 1])), int(round(uv[0, 0]))] == pytest.approx(496.0, abs=1e-3)


def test_render_speed_is_not_asserted_here_but_the_image_has_the_d435_size():
    f = Renderer(scene_of()).render(looking_down()).frame
    assert f.depth_mm.shape == (720, 1280) and f.color.shape == (720, 1280, 3)
    assert f.K[0, 0] == pytest.approx(909.0)
