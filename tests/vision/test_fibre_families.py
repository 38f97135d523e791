"""Fibre orientation by the lattice method on rendered textiles of the broad family: the number of systems and
their angles on elements ranked good, against the sim's known field (plain weave at 0/90 and +-45 degrees, a
2/2 twill on a plane tilted 30 degrees, a triaxial braid, a 5-harness satin whose second system is faint),
and the paper's histogram kept as the ``hog`` baseline."""

import numpy as np
import pytest

from drivers.world.textile import (
    FAMILIES,
    HELD_OUT_FAMILIES,
    TextilePart,
    TextileScene,
    TextileSpec,
    held_out,
    random_textile,
)
from vision.camera import intrinsics
from vision.errors import VisionError
from vision.fibre_map import inspect_fibre
from vision.poses import pose_from_xyzrpy

W, H = 400, 320


def _frame(spec: TextileSpec, px_per_yarn: float = 8.0, tilt_deg: float = 0.0, blur_px: float = 0.7):
    """A flat panel of ``spec`` tilted ``tilt_deg`` about base x, seen from 300 mm above with a lens giving
    ``px_per_yarn``; D435-like noise."""
    from drivers.world.render import DepthNoise

    part = TextilePart("flat", pose_from_xyzrpy([500.0, 0.0, 60.0, tilt_deg, 0.0, 0.0]), (300.0, 300.0), spec)
    scene = TextileScene([part])
    f = px_per_yarn * 300.0 / (10.0 / spec.yarns_per_cm)
    K = intrinsics(f, f, (W - 1) / 2.0, (H - 1) / 2.0)
    frame = scene.render(
        pose_from_xyzrpy([500.0, 0.0, 360.0, 180.0, 0.0, 0.0]), K, W, H, noise=DepthNoise(optical_blur_px=blur_px)
    )
    lo, hi = scene.footprint_box()
    pad = np.array([0.0, 0.0, 3.0])
    return scene, frame, (np.asarray(lo) - pad, np.asarray(hi) + pad)


def _read(scene, frame, box, method="lattice"):
    """The good elements' readings and their true angles."""
    r = inspect_fibre([frame], box, 10.0, method=method)
    good = [e for e in r.results if e.rank == "good"]
    _, truth = scene.true_field(np.array([e.centre for e in good]))
    keep = np.isfinite(truth).any(axis=1)
    return r, [e for e, k in zip(good, keep, strict=True) if k], truth[keep]


def _errors(elements, truth, n):
    """Fraction of elements with ``n`` systems, and the angle errors (deg) of those."""
    right = [(e, t) for e, t in zip(elements, truth, strict=True) if e.n_systems == n]
    err = [min(abs((a - b + 90.0) % 180.0 - 90.0) for b in t[np.isfinite(t)]) for e, t in right for a in e.angles_deg]
    return len(right) / len(elements), np.array(err)


@pytest.mark.parametrize(
    ("angle", "expected"),
    [(0.0, [0.0, 90.0]), (45.0, [-45.0, 45.0])],
)
def test_a_plain_weave_at_0_90_and_45_has_two_systems_at_its_angles(angle, expected):
    spec = TextileSpec("plain", yarns_per_cm=6.0, angle_deg=angle, fill=0.9, system_gain=(1.0, 0.6), seed=3)
    scene, frame, box = _frame(spec, 7.0)
    r, good, truth = _read(scene, frame, box)
    assert r.method == "lattice" and len(good) >= 30
    np.testing.assert_allclose(np.sort(truth[0]), expected, atol=1e-6)
    right, err = _errors(good, truth, 2)
    assert right >= 0.95
    assert err.mean() < 1.0 and np.percentile(err, 95) < 2.5
    # the spacing found is the yarn pitch (10 / 6 mm)
    spacing = [e.spacing_mm for e in good if e.spacing_mm is not None]
    assert len(spacing) >= 0.9 * len(good) and np.median(spacing) == pytest.approx(10.0 / 6.0, rel=0.1)
    doc = r.to_json()
    assert doc["method"] == "lattice" and sum("spacing_mm" in d for d in doc["results"]) >= len(spacing)


def test_a_twill_on_a_plane_tilted_30_degrees():
    spec = TextileSpec("twill", yarns_per_cm=5.0, angle_deg=-30.0, boundary="soft", seed=5)
    scene, frame, box = _frame(spec, 8.0, tilt_deg=30.0)
    _, good, truth = _read(scene, frame, box)
    assert len(good) >= 25
    assert truth[0] == pytest.approx([-30.0, 60.0], abs=0.5)  # tilted about base x: e1 is base x, angles kept
    right, err = _errors(good, truth, 2)
    assert right >= 0.95 and err.mean() < 1.0


def test_a_triaxial_braid_has_three_systems():
    spec = TextileSpec("triaxial", yarns_per_cm=5.0, angle_deg=10.0, seed=2)
    scene, frame, box = _frame(spec, 9.0)
    _, good, truth = _read(scene, frame, box)
    assert len(good) >= 25
    np.testing.assert_allclose(truth[0], [-50.0, 10.0, 70.0], atol=1e-6)
    right, err = _errors(good, truth, 3)
    assert right >= 0.9 and err.mean() < 1.0


def test_unidirectional_with_binder_threads_has_one_system():
    spec = TextileSpec("ud", yarns_per_cm=6.0, angle_deg=25.0, stitch="binder", stitch_mm=6.0, seed=4)
    scene, frame, box = _frame(spec, 7.0)
    _, good, truth = _read(scene, frame, box)
    right, err = _errors(good, truth, 1)
    assert right >= 0.95 and err.mean() < 1.0


def test_the_hog_baseline_is_still_there_and_unknown_methods_are_refused():
    spec = TextileSpec("plain", yarns_per_cm=6.0, angle_deg=20.0, seed=1)
    scene, frame, box = _frame(spec, 9.0)
    r, good, truth = _read(scene, frame, box, method="hog")
    assert r.method == "hog" and all(e.spacing_mm is None for e in good)
    right, err = _errors(good, truth, 2)
    assert right >= 0.9 and err.mean() < 1.5
    with pytest.raises(VisionError, match="method"):
        inspect_fibre([frame], box, method="fft")


def test_the_random_family_and_its_held_out_part():
    assert set(HELD_OUT_FAMILIES) <= set(FAMILIES)
    # the held-out set is seeds 5000-5099 of every family (the first round's, 1000-1099, are tuning seeds now)
    assert held_out("plain", 5000) and held_out("satin8", 5099) and not held_out("plain", 5100)
    assert not held_out("satin8", 0) and not held_out("plain", 1000) and not held_out("twill31", 3)
    a, b = random_textile("twill", 7), random_textile("twill", 7)
    assert a == b and random_textile("twill", 8) != a  # seeded
    specs = [random_textile(f, s)[0] for f in FAMILIES for s in range(6)]
    assert {s.weave for s in specs} == set(FAMILIES)
    assert all(3.0 <= s.yarns_per_cm <= 10.0 and 0.75 <= s.fill <= 1.0 for s in specs)
    assert {s.material for s in specs} >= {"carbon", "glass", "aramid"}
    assert {s.stitch for s in specs} == {"none", "binder", "tricot"}
    with pytest.raises(ValueError, match="family"):
        random_textile("leno", 0)


@pytest.mark.parametrize(("angle", "px_per_yarn"), [(-4.0, 5.0), (20.0, 7.0)])
def test_a_plain_weave_that_is_a_checkerboard_of_floats(angle, px_per_yarn):
    # no gaps, sharp float boundaries, one system half as bright: the spectrum's strongest lattice is the
    # checkerboard's diagonals, the yarns' own lines are faint or absent (issue 17's plain weave at 5 px a
    # yarn); the systems and their angles come from the diagonals
    spec = TextileSpec(
        "plain",
        yarns_per_cm=4.0,
        angle_deg=angle,
        fill=1.0,
        boundary="sharp",
        profile="elliptical",
        system_gain=(0.5, 1.0),
        seed=3,
    )
    scene, frame, box = _frame(spec, px_per_yarn, blur_px=0.8)
    _, good, truth = _read(scene, frame, box)
    assert len(good) >= 50
    np.testing.assert_allclose(np.sort(truth[0]), np.sort([angle, angle + 90.0 - 180.0 * (angle > 0)]), atol=1e-6)
    right, err = _errors(good, truth, 2)
    assert right >= 0.98 and err.mean() < 1.0
    spacing = [e.spacing_mm for e in good if e.spacing_mm is not None]
    assert np.median(spacing) == pytest.approx(2.5, rel=0.1)


def test_unidirectional_with_binder_threads_at_45_degrees_at_12_px_a_yarn():
    # the bright binder threads carry more edges than the yarns: the yarn frequency is the finest the patches
    # agree on, not the one with the most edges behind it
    spec = TextileSpec(
        "ud",
        yarns_per_cm=5.3,
        angle_deg=-68.7,
        fill=0.96,
        profile="flat",
        stitch="binder",
        stitch_mm=6.9,
        stitch_angle_deg=45.0,
        seed=4,
    )
    scene, frame, box = _frame(spec, 12.0, blur_px=0.45)
    _, good, truth = _read(scene, frame, box)
    assert len(good) >= 10
    right, err = _errors(good, truth, 1)
    assert right >= 0.6 and err.mean() < 1.0
    spacing = [e.spacing_mm for e in good if e.spacing_mm is not None and e.n_systems == 1]
    assert np.median(spacing) == pytest.approx(10.0 / 5.3, rel=0.1)


@pytest.mark.parametrize("px_per_yarn", [5.0, 7.0, 9.0])
def test_unidirectional_whose_binder_threads_set_the_strongest_lattice(px_per_yarn):
    # binder threads across the yarns, about 3 yarns apart, bright and sharp: their comb carries the strongest
    # edges and the strongest lines of the spectrum, and its fundamental is a third of the yarn frequency (the
    # second round read the binder as the fibre direction here, 90 degrees out); the yarns' clean lines say
    # where the yarn frequency is
    spec = TextileSpec(
        "ud",
        yarns_per_cm=7.4,
        angle_deg=58.0,
        fill=0.86,
        profile="crowned",
        boundary="sharp",
        stitch="binder",
        stitch_mm=4.1,
        stitch_angle_deg=90.0,
        sheen=0.17,
        seed=6,
    )
    scene, frame, box = _frame(spec, px_per_yarn, blur_px=0.88)
    _, good, truth = _read(scene, frame, box)
    assert len(good) >= 12
    np.testing.assert_allclose(truth[0], [58.0], atol=1e-6)
    right, err = _errors(good, truth, 1)
    assert right >= 0.9 and np.median(err) < 1.0 and np.mean(err < 3.0) >= 0.9
    spacing = [e.spacing_mm for e in good if e.spacing_mm is not None and e.n_systems == 1]
    assert np.median(spacing) == pytest.approx(10.0 / 7.4, rel=0.1)
