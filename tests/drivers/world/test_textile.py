"""The simulated textile parts: geometry, the rendered texture against its known fibre field, the truth."""

import doctest
import time

import cv2
import numpy as np
import pytest
from helpers import looking_down

import drivers.world.textile as textile
from drivers.world.render import NO_HIT, DepthNoise, default_intrinsics
from drivers.world.textile import TextilePart, TextileScene, TextileSpec, curved_panel, draped_dome, flat_panel
from vision.camera import intrinsics, project_from_base
from vision.frame import Frame
from vision.poses import pose_from_xyzrpy

W, H = 320, 240
K_WIDE = intrinsics(450.0, 450.0, (W - 1) / 2, (H - 1) / 2)
K_NARROW = intrinsics(900.0, 900.0, (W - 1) / 2, (H - 1) / 2)  # 4.5 px a yarn (6 a cm) from 333 mm
CENTRE = np.array([500.0, 0.0, 5.0])  # the builders' part origin


def _fibre_angle_in_image(rgb: np.ndarray) -> float:
    """Fibre axis (deg, (-90, 90], image x right and y up) from the structure tensor of Scharr gradients."""
    g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0)[2:-2, 2:-2]
    gy = -cv2.Scharr(g, cv2.CV_32F, 0, 1)[2:-2, 2:-2]  # rows run down, base y up
    across = 0.5 * np.degrees(np.arctan2(2.0 * np.sum(gx * gy), np.sum(gx * gx - gy * gy)))
    return float(90.0 - np.mod(90.0 - (across + 90.0), 180.0))  # the fibres run across their gradients


def _axis_diff(a: float, b: float) -> float:
    return abs((a - b + 90.0) % 180.0 - 90.0)


def _on_surface(scene: TextileScene, x: float, y: float, k: int = 0) -> np.ndarray:
    """The base-frame point of part k's surface over its part-frame (x, y)."""
    part = scene.parts[k]
    z = part.height(np.array([x]), np.array([y]))[0][0]
    return part.T_base_part[:3, :3] @ [x, y, z] + part.T_base_part[:3, 3]


@pytest.mark.parametrize("scene", [flat_panel("twill"), draped_dome("plain"), curved_panel("triaxial")])
def test_renders_valid_frames(scene):
    T = looking_down(500, 0, 700)
    f = scene.render(T, K_WIDE, W, H, rng=np.random.default_rng(3))
    assert isinstance(f, Frame)
    assert f.depth_mm.dtype == np.float32 and f.depth_mm.shape == (H, W)
    assert f.color.dtype == np.uint8 and f.color.shape == (H, W, 3)
    np.testing.assert_array_equal(f.T_base_cam, T)
    np.testing.assert_array_equal(f.K, K_WIDE)
    centre = f.color[H // 2 - 20 : H // 2 + 20, W // 2 - 20 : W // 2 + 20]
    assert centre.std() > 3.0  # textured
    assert (f.depth_mm > 0).mean() > 0.9


def test_noise_is_seeded():
    scene = flat_panel("plain")
    T = looking_down(500, 0, 600)
    a, b = (scene.render(T, K_WIDE, W, H, rng=7) for _ in range(2))
    c = scene.render(T, K_WIDE, W, H, rng=8)
    assert np.array_equal(a.color, b.color) and np.array_equal(a.depth_mm, b.depth_mm)
    assert not np.array_equal(a.depth_mm, c.depth_mm)


def test_depth_of_a_tilted_flat_part_is_the_analytic_distance():
    T_part = pose_from_xyzrpy([480.0, 20.0, 60.0, 25.0, -15.0, 10.0])
    scene = TextileScene([TextilePart("flat", T_part, (300.0, 200.0), TextileSpec("twill"))])
    T_cam = looking_down(500, 0, 600, yaw=20)
    view = scene.render_clean(T_cam, K_WIDE, W, H)
    f = scene.render(T_cam, K_WIDE, W, H, noise=DepthNoise.none())
    on = view.object_id == 0
    assert on.mean() > 0.3
    # the plane n . (p - p0) = 0 meets the ray C + z R r (r with unit camera z) at z = n . (p0 - C) / n . R r
    n, p0 = T_part[:3, 2], T_part[:3, 3]
    R, C = T_cam[:3, :3], T_cam[:3, 3]
    vv, uu = np.mgrid[0:H, 0:W]
    r = np.stack([(uu - K_WIDE[0, 2]) / K_WIDE[0, 0], (vv - K_WIDE[1, 2]) / K_WIDE[1, 1], np.ones((H, W))], axis=-1)
    z = (n @ (p0 - C)) / (r @ (R.T @ n))
    np.testing.assert_allclose(f.depth_mm[on], z[on], atol=1e-3)
    table = view.object_id == -1
    np.testing.assert_allclose(f.depth_mm[table], 600.0, atol=1e-3)  # the table z = 0, straight below
    assert not (view.object_id == NO_HIT).any()


def test_ud_texture_orientation_matches_the_truth_to_a_degree():
    scene = flat_panel("ud", angle_deg=30.0)
    f = scene.render(looking_down(500, 0, 5 + 333), K_NARROW, W, H, rng=1)  # 4.5 px a yarn, D435 noise
    patch = f.color[H // 2 - 50 : H // 2 + 50, W // 2 - 50 : W // 2 + 50]
    measured = _fibre_angle_in_image(patch)  # looking down with image x = base x: image y up = base y
    _, truth = scene.true_field(CENTRE[None])
    assert truth[0, 0] == pytest.approx(30.0)
    assert _axis_diff(measured, 30.0) < 1.0


@pytest.mark.parametrize("shape", ["cylinder", "dome"])
def test_rendered_yarns_on_curved_parts_run_along_the_true_directions(shape):
    if shape == "cylinder":
        scene, (x, y) = curved_panel("ud", angle_deg=30.0), (110.0, -20.0)
    else:
        scene, (x, y) = draped_dome("ud", angle_deg=-40.0), (-90.0, 70.0)
    p = _on_surface(scene, x, y)
    T = looking_down(p[0], p[1], p[2] + 333)
    f = scene.render(T, K_NARROW, W, H, rng=2)
    d = scene.true_directions(p[None])[0, 0]
    uv, _ = project_from_base(np.stack([p - 0.5 * d, p + 0.5 * d]), K_NARROW, T)
    expected = np.degrees(np.arctan2(-(uv[1, 1] - uv[0, 1]), uv[1, 0] - uv[0, 0]))
    patch = f.color[H // 2 - 30 : H // 2 + 30, W // 2 - 30 : W // 2 + 30]
    assert _axis_diff(_fibre_angle_in_image(patch), expected) < 1.0


def test_true_field_of_a_part_tilted_about_x():
    for angle, expected in [(0.0, 0.0), (90.0, 90.0), (45.0, 45.0), (-20.0, -20.0)]:
        T = pose_from_xyzrpy([500.0, 0.0, 100.0, 40.0, 0.0, 0.0])
        scene = TextileScene([TextilePart("flat", T, (300.0, 200.0), TextileSpec("ud", angle_deg=angle))])
        p = T[:3, :3] @ [30.0, -20.0, 0.0] + T[:3, 3]
        n, ang = scene.true_field(p[None])
        s, c = np.sin(np.radians(40.0)), np.cos(np.radians(40.0))
        np.testing.assert_allclose(n[0], [0.0, -s, c], atol=1e-12)
        # e1 = base x lies in this plane; e2 = n x e1 = (0, cos 40, sin 40) is the part's y: angles are kept
        assert ang[0, 0] == pytest.approx(expected, abs=1e-9)
        a = np.radians(angle)
        np.testing.assert_allclose(
            np.abs(scene.true_directions(p[None])[0, 0] @ [np.cos(a), np.sin(a) * c, np.sin(a) * s]), 1.0, atol=1e-12
        )


def test_true_field_follows_the_definition_on_a_turned_and_tilted_part():
    T = pose_from_xyzrpy([450.0, 30.0, 80.0, 10.0, 35.0, 50.0])
    scene = TextileScene([TextilePart("flat", T, (300.0, 200.0), TextileSpec("plain", angle_deg=20.0))])
    p = T[:3, :3] @ [-40.0, 25.0, 0.0] + T[:3, 3]
    n, ang = scene.true_field(p[None])
    nz = T[:3, 2]
    np.testing.assert_allclose(n[0], nz, atol=1e-12)
    e1 = np.array([1.0, 0.0, 0.0]) - nz[0] * nz
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nz, e1)
    expected = []
    for a in (20.0, 110.0):  # the fibres in the part frame, then in base
        d = T[:3, :3] @ [np.cos(np.radians(a)), np.sin(np.radians(a)), 0.0]
        expected.append(np.degrees(np.arctan2(d @ e2, d @ e1)))
    expected = sorted(90.0 - np.mod(90.0 - np.array(expected), 180.0))
    np.testing.assert_allclose(ang[0], expected, atol=1e-9)
    assert ang[0, 0] < ang[0, 1]


def test_shear_changes_the_angle_between_the_systems_away_from_the_centre():
    scene = flat_panel("plain", angle_deg=0.0, shear_deg=20.0)
    diagonal = np.array([[t * 200.0, t * 150.0, 0.0] for t in (0.0, 0.25, 0.5, 0.75, 1.0)]) + CENTRE
    axes = np.array([[150.0, 0.0, 0.0], [-180.0, 0.0, 0.0], [0.0, 120.0, 0.0], [0.0, -140.0, 0.0]]) + CENTRE
    mirrored = diagonal * [-1.0, 1.0, 1.0] + [2 * CENTRE[0], 0.0, 0.0]

    def between(points):  # the acute angle between the two systems' lines
        _, ang = scene.true_field(points)
        d = np.abs(ang[:, 1] - ang[:, 0])
        return np.minimum(d, 180.0 - d)

    on_diagonal = between(diagonal)
    assert on_diagonal[0] == pytest.approx(90.0, abs=1e-9)  # no shear at the centre
    np.testing.assert_allclose(between(axes), 90.0, atol=1e-9)  # nor along the yarn axes through it
    assert np.all(np.diff(on_diagonal) < 0)  # growing towards the corner
    assert 65.0 < on_diagonal[-1] < 75.0  # about shear_deg (19 deg at the corner to first order) less
    np.testing.assert_allclose(between(mirrored), on_diagonal, atol=1e-9)  # the same on the other diagonal
    # each system turns by about half the shear, towards the other
    _, ang = scene.true_field(diagonal[-1:])
    assert ang[0, 0] > 5.0 and 90.0 - ang[0, 1] > 5.0
    assert ang[0, 0] == pytest.approx(90.0 - ang[0, 1], abs=1.5)


def test_triaxial_has_three_systems_60_degrees_apart():
    for scene in (flat_panel("triaxial", angle_deg=10.0), curved_panel("triaxial", angle_deg=10.0)):
        pts = CENTRE + np.array([[0.0, 0.0, 0.0], [120.0, -60.0, 0.0]])
        pts[:, 2] = [_on_surface(scene, *(p - CENTRE)[:2])[2] for p in pts]
        _, ang = scene.true_field(pts)
        np.testing.assert_allclose(ang, [[-50.0, 10.0, 70.0]] * 2, atol=1e-9)


def test_true_directions_run_along_the_level_sets_of_the_phase_fields():
    scene = draped_dome("twill", angle_deg=25.0, shear_deg=15.0)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-200.0, 200.0, (50, 2))
    p = np.array([_on_surface(scene, x, y) for x, y in xy])
    dirs = scene.true_directions(p)
    phi = scene.phase_field(p)
    assert np.all(np.isfinite(dirs)) and np.all(np.isfinite(phi))
    zeroed = []
    for j in range(2):
        # 0.2 mm along a true direction (back on the surface): the phase of that direction's system stays
        # put (to second order), the other one's changes by about a tenth of a yarn
        step = np.array([_on_surface(scene, *(q - CENTRE)[:2]) for q in p + 0.2 * dirs[:, j]])
        change = np.abs(scene.phase_field(step) - phi)
        assert np.all(change.min(axis=1) < 2e-4) and np.all(change.max(axis=1) > 0.03)
        zeroed.append(change.argmin(axis=1))
    assert np.all(zeroed[0] != zeroed[1])  # the two directions are the two systems'
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nki,ni->nk", dirs, scene.true_field(p)[0]), 0.0, atol=1e-9)


def test_points_off_the_parts_give_nan():
    scene = draped_dome("plain")
    top = _on_surface(scene, 0.0, 0.0)
    assert top[2] == pytest.approx(5.0 + 70.0)
    pts = np.array(
        [
            top,
            top + np.array([0.0, 0.0, 10.0]),  # above the cap
            CENTRE + np.array([150.0, 150.0, 0.0]),  # on the flange (on the part)
            CENTRE + np.array([300.0, 0.0, 0.0]),  # beyond the footprint
            [0.0, 0.0, 0.0],  # the table
            [np.nan, 0.0, 0.0],
        ]
    )
    n, ang = scene.true_field(pts)
    on = [True, False, True, False, False, False]
    assert np.isfinite(ang[on]).all() and np.isnan(ang[np.logical_not(on)]).all()
    assert np.isnan(n[np.logical_not(on)]).all()
    np.testing.assert_allclose(n[[0, 2]], [[0.0, 0.0, 1.0]] * 2, atol=1e-9)
    assert np.isnan(scene.true_directions(pts)[np.logical_not(on)]).all()


def test_footprint_box_holds_the_parts():
    lo, hi = draped_dome().footprint_box()
    np.testing.assert_allclose(lo, [290.0, -210.0, 5.0], atol=1e-9)
    np.testing.assert_allclose(hi, [710.0, 210.0, 75.0], atol=1e-9)
    lo, hi = curved_panel().footprint_box()
    assert hi[2] == pytest.approx(5.0 + 400.0 - np.sqrt(400.0**2 - 200.0**2))


def test_a_texture_too_fine_to_resolve_fades_instead_of_aliasing():
    scene = flat_panel("twill", angle_deg=17.0)
    far = scene.render(looking_down(500, 0, 1800), K_WIDE, W, H, noise=DepthNoise.none())  # 0.4 px a yarn
    near = scene.render(looking_down(500, 0, 300), K_WIDE, W, H, noise=DepthNoise.none())  # 2.5 px a yarn
    mid = (slice(H // 2 - 15, H // 2 + 15), slice(W // 2 - 15, W // 2 + 15))
    grey = [cv2.cvtColor(f.color, cv2.COLOR_RGB2GRAY)[mid] for f in (far, near)]
    assert grey[0].std() < 1.5 < 4.0 < grey[1].std()


def test_bad_parts_are_refused():
    with pytest.raises(ValueError, match="weave"):
        TextileSpec("satin")
    with pytest.raises(ValueError, match="radius"):
        TextilePart("cylinder", np.eye(4), (400.0, 300.0), radius_mm=150.0)
    with pytest.raises(ValueError, match="height_mm"):
        TextilePart("dome", np.eye(4), (400.0, 300.0), radius_mm=250.0)


def test_docstring_examples():
    assert doctest.testmod(textile).failed == 0


def test_render_time_at_d435_resolutions():
    K, w, h = default_intrinsics()
    scene = draped_dome("twill", shear_deg=10.0)
    scene.render(looking_down(500, 0, 600), K, w, h)  # warm up (caches)
    t0 = time.perf_counter()
    scene.render(looking_down(500, 0, 600), K, w, h)
    print(f"\ntextile render 1280x720: {time.perf_counter() - t0:.2f} s")
