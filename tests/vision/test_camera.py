import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vision.camera import (
    base_height_map,
    deproject,
    deproject_to_base,
    fit_plane,
    intersect_rays_with_plane,
    intrinsics,
    project,
    project_from_base,
    rays_for_pixels,
)
from vision.poses import pose_from_xyzrpy

K = intrinsics(909.0, 905.0, 641.3, 358.7)


@settings(max_examples=40)
@given(st.floats(0, 1279), st.floats(0, 719), st.floats(200, 3000))
def test_deproject_then_project_returns_the_pixel(u, v, depth):
    p = rays_for_pixels(K, np.array([[u, v]])) * depth
    uv, z = project(p, K)
    assert np.allclose(uv[0], [u, v], atol=1e-6)
    assert np.isclose(z[0], depth)


def test_deproject_image_matches_per_pixel_rays():
    rng = np.random.default_rng(0)
    depth = rng.uniform(300, 900, (48, 64)).astype(np.float32)
    Ks = intrinsics(50.0, 52.0, 31.5, 23.5)
    pts = deproject(depth, Ks)
    v, u = 17, 40
    expected = np.array([(u - 31.5) / 50.0, (v - 23.5) / 52.0, 1.0]) * depth[v, u]
    assert np.allclose(pts[v, u], expected, rtol=1e-6)


def test_base_frame_points_and_heights_agree():
    rng = np.random.default_rng(1)
    depth = rng.uniform(400, 600, (30, 40)).astype(np.float32)
    depth[3, 4] = 0.0
    Ks = intrinsics(40.0, 40.0, 19.5, 14.5)
    T = pose_from_xyzrpy([100, 50, 800, 170, 10, 30])
    pts = deproject_to_base(depth, Ks, T)
    z = base_height_map(depth, Ks, T)
    assert np.isnan(pts[3, 4]).all() and np.isnan(z[3, 4])
    ok = depth > 0
    assert np.allclose(pts[..., 2][ok], z[ok], atol=1e-3)
    # and projecting the base points back gives the pixel grid
    uv, _ = project_from_base(pts[ok], Ks, T)
    vv, uu = np.nonzero(ok)
    assert np.allclose(uv, np.stack([uu, vv], 1), atol=1e-6)


def test_points_behind_the_camera_do_not_project():
    uv, z = project(np.array([[0.0, 0.0, -100.0]]), K)
    assert np.isnan(uv).all() and z[0] == -100.0


def test_ray_plane_intersection():
    rays = rays_for_pixels(K, np.array([[641.3, 358.7], [100.0, 100.0]]))
    pts = intersect_rays_with_plane(rays, np.array([0, 0, 500.0]), np.array([0, 0, 1.0]))
    assert np.allclose(pts[:, 2], 500.0)
    assert np.allclose(pts[0], [0, 0, 500.0])


def test_plane_fit_survives_quantised_depth():
    # a flat face seen square-on in whole millimetres: most residuals are exactly equal
    rng = np.random.default_rng(3)
    xy = rng.uniform(-50, 50, (500, 2))
    z = np.full(500, 450.0)
    z[:40] = 451.0
    point, normal = fit_plane(np.column_stack([xy, z]))
    assert abs(abs(normal[2]) - 1.0) < 1e-3 and abs(point[2] - 450.0) < 0.2
