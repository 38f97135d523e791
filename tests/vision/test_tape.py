"""Tape geometry from synthetic laser profiles with known width, thickness and position."""

import itertools

import numpy as np
import pytest

from vision.errors import VisionError
from vision.profiles import ProfileRecording, windows
from vision.segments import nearest_on_segment
from vision.tape import _signed_offset, analyse_recording, analyse_window


def _scan(
    width=25.4,
    thickness=0.18,
    centre_x=0.3,
    n=200,
    p=1280,
    seed=0,
    gap=None,
    bulge=None,
    heading_deg=0.0,
    skew_deg=0.0,
    in_plane=None,
    doubled=None,
    dropout=0.0,
    lateral_mm=0.0,
):
    """Profiles across a tape on a slightly tilted plate: sensor noise 2 um, vibration 30 um.

    The tape runs at ``heading_deg`` from +y in the plane, the sensor advancing along it 0.25 mm a profile
    with its 40 mm line at ``skew_deg`` from the tape's normal (0, 0: the tape along y, the line along x).
    ``gap`` and ``bulge`` (out of plane, 0.3 mm) are intervals of the advance; ``in_plane`` is
    ``(s0, amplitude, sigma)`` mm, a lateral Gaussian bulge of both edges around advance ``s0``;
    ``doubled`` an interval of the advance where the tape is twice as thick; ``dropout`` the fraction of
    points missing at random; ``lateral_mm`` the arm's lateral vibration (rms, a shift of each profile in x).
    """
    rng = np.random.default_rng(seed)
    th = np.radians(heading_deg)
    along = np.array([np.sin(th), np.cos(th)])
    normal = np.array([np.cos(th), -np.sin(th)])  # to the right of the tape's direction
    line = np.array([np.cos(th + np.radians(skew_deg)), -np.sin(th + np.radians(skew_deg))])
    x = np.linspace(-20.0, 20.0, p)
    y = np.arange(n) * 0.25
    pts = np.empty((n, p, 3))
    for i, yi in enumerate(y):
        xy = yi * along + x[:, None] * line
        s, u = xy @ along, xy @ normal
        z0 = 0.001 * xy[:, 0] + 0.0005 * xy[:, 1] + rng.normal(0, 0.030)  # the plate, tilted; the arm vibrating
        c = centre_x
        if in_plane is not None:
            s0, amp, sig = in_plane
            c = centre_x + amp * np.exp(-0.5 * ((s - s0) / sig) ** 2)
        on = np.abs(u - c) <= width / 2
        if gap is not None and gap[0] <= yi <= gap[1]:
            on[:] = False
        h = np.where(on, thickness, 0.0)
        if bulge is not None and bulge[0] <= yi <= bulge[1]:
            h = np.where(on, thickness + 0.3, 0.0)
        if doubled is not None:
            h = np.where(on & (s >= doubled[0]) & (s <= doubled[1]), 2 * thickness, h)
        pts[i, :, :2] = xy
        pts[i, :, 2] = z0 + h + rng.normal(0, 0.002, p)
    extra = np.random.default_rng(seed + 1000)  # its own stream: the scan above stays the same
    if lateral_mm:
        pts[..., 0] += extra.normal(0, lateral_mm, (n, 1))
    if dropout:
        pts[extra.random((n, p)) < dropout] = np.nan
    return np.arange(n) / 100.0, pts


def _path(heading_deg=0.0):
    """The planned centre line: along the tape's direction through the origin."""
    th = np.radians(heading_deg)
    d = np.array([np.sin(th), np.cos(th), 0.0])
    return np.array([-10.0 * d, 100.0 * d])


def _assert_accurate(w, offset=-0.3):
    assert w.width_mm == pytest.approx(25.4, abs=0.03)
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)
    assert w.lateral_offset_mm == pytest.approx(offset, abs=0.05)  # right of the path's direction


def test_width_thickness_and_offset_from_a_clean_tape():
    t, pts = _scan()
    w = analyse_window(t, pts, path=np.array([[0.0, -10.0, 0.0], [0.0, 100.0, 0.0]]))
    assert w.width_mm == pytest.approx(25.4, abs=0.03)
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)
    assert w.lateral_offset_mm == pytest.approx(-0.3, abs=0.05)  # right of the path's direction (+y)
    assert w.defects == []
    assert w.max_curvature_per_mm < 0.002
    assert w.profiles_with_tape == 200  # the first and last profiles too


def test_a_gap_and_a_buckle_are_found_where_they_are():
    t, pts = _scan(gap=(10.0, 12.0), bulge=(30.0, 31.0))
    w = analyse_window(t, pts)
    gaps = [d for d in w.defects if d.kind == "gap"]
    bulges = [d for d in w.defects if d.kind == "out_of_plane_buckle"]
    # one defect each, in the middle of its stretch and as long as it (profiles every 0.25 mm)
    (gap,) = gaps
    (bulge,) = bulges
    assert gap.y == pytest.approx(11.0, abs=0.2) and gap.length_mm == pytest.approx(2.0, abs=0.3)
    assert bulge.y == pytest.approx(30.5, abs=0.2) and bulge.length_mm == pytest.approx(1.0, abs=0.3)
    assert w.to_json()["defects"][0].keys() == {"kind", "x", "y", "length_mm"}
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)  # the buckle is not averaged in


def test_no_tape_is_a_failed_segmentation():
    t, pts = _scan(gap=(-1.0, 1e9))
    w = analyse_window(t, pts)
    assert [d.kind for d in w.defects] == ["segmentation_failed"]
    assert w.width_mm is None
    j = w.to_json()
    assert j["defects"][0]["kind"] == "segmentation_failed"


@pytest.mark.parametrize("skew_deg", [0.0, -30.0, 20.0])
def test_a_tape_at_30_degrees_measures_its_width_across_it_however_the_profiles_cross(skew_deg):
    # skew -30: the line along x, crossing the tape over 29.3 mm; the width is still the tape's
    t, pts = _scan(heading_deg=30.0, skew_deg=skew_deg)
    w = analyse_window(t, pts, path=_path(30.0))
    _assert_accurate(w)
    assert w.defects == []
    assert w.max_curvature_per_mm < 0.002


@pytest.mark.parametrize(
    ("heading_deg", "skew_deg", "s0"),
    [(0.0, 0.0, 30.0), (0.0, 0.0, 8.0), (0.0, 0.0, 46.0), (30.0, -30.0, 25.0)],
)
def test_an_in_plane_buckle_is_flagged_where_it_is(heading_deg, skew_deg, s0):
    amp = 0.6
    t, pts = _scan(heading_deg=heading_deg, skew_deg=skew_deg, in_plane=(s0, amp, 1.5))
    w = analyse_window(t, pts, path=_path(heading_deg))
    th = np.radians(heading_deg)
    truth = s0 * np.array([np.sin(th), np.cos(th)]) + (0.3 + amp) * np.array([np.cos(th), -np.sin(th)])
    assert [d.kind for d in w.defects] == ["in_plane_buckle"]  # one, where both edges bend
    d = w.defects[0]
    assert np.hypot(d.x - truth[0], d.y - truth[1]) < 5.0
    assert w.max_curvature_per_mm > 0.002
    assert w.thickness_mm == pytest.approx(0.18, abs=0.01)


def test_lateral_vibration_of_the_arm_is_no_in_plane_buckle():
    for seed in range(5):
        t, pts = _scan(seed=seed, lateral_mm=0.03)
        w = analyse_window(t, pts, path=_path())
        assert w.defects == []
        assert w.max_curvature_per_mm < 0.002
        _assert_accurate(w)


def test_a_doubled_stretch_is_told_from_a_buckle_and_not_averaged_in():
    t, pts = _scan(doubled=(20.0, 23.0))
    w = analyse_window(t, pts, path=_path())
    kinds = {d.kind for d in w.defects}
    assert kinds == {"doubled"}
    (d,) = w.defects  # one defect for the stretch, as long as it is
    assert 20.0 <= d.y <= 23.0 and d.length_mm == pytest.approx(3.0, abs=0.6) and d.profiles >= 10
    _assert_accurate(w)


def test_scattered_dropouts_neither_cost_accuracy_nor_make_gaps():
    for heading_deg, skew_deg in ((0.0, 0.0), (30.0, -30.0)):
        t, pts = _scan(dropout=0.04, heading_deg=heading_deg, skew_deg=skew_deg)
        w = analyse_window(t, pts, path=_path(heading_deg))
        assert w.defects == []
        _assert_accurate(w)
        assert w.profiles_with_tape >= 180


def test_missing_points_at_the_tape_edge():
    x = np.linspace(-20.0, 20.0, 1280)
    j = int(np.searchsorted(x, 0.3 - 25.4 / 2))  # the left edge's first tape point
    # a long run on every 4th profile: that edge is unknown there, the profile left out, and no gap
    t, pts = _scan()
    pts[::4, j - 3 : j + 3] = np.nan
    w = analyse_window(t, pts, path=_path())
    assert w.defects == []
    assert w.profiles_with_tape == 150
    _assert_accurate(w)
    # a short run (3) on every profile, as a shadow would: bridged, at most half the run's length off
    t, pts = _scan()
    pts[:, j - 1 : j + 2] = np.nan
    w = analyse_window(t, pts, path=_path())
    assert w.defects == []
    assert w.profiles_with_tape == 200
    _assert_accurate(w)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_a_short_window_gives_width_and_thickness_but_no_curvature(n):
    t, pts = _scan(n=n)
    w = analyse_window(t, pts, path=_path())
    _assert_accurate(w)
    assert w.profiles_with_tape == n
    assert w.defects == []
    assert w.max_curvature_per_mm is None  # too short a stretch of edge to fit curvature to
    assert w.to_json()["max_curvature_per_mm"] is None


def test_bad_input_is_refused():
    t, pts = _scan(n=10)
    with pytest.raises(VisionError):
        analyse_window(t[:5], pts)
    with pytest.raises(VisionError):
        analyse_window(t, pts[:, :, :2])
    with pytest.raises(VisionError):
        analyse_window(t, pts, path=np.array([[0.0, 0.0, 0.0]]))


def test_signed_offset_is_the_nearest_segments_for_many_points_at_once():
    rng = np.random.default_rng(3)
    path = np.cumsum(rng.normal(0.0, 1.0, (300, 2)), axis=0)
    path[5] = path[4]  # a zero-length segment too
    pts = rng.uniform(path.min(axis=0), path.max(axis=0), (200, 2))

    def one(p):  # the definition: the nearest segment (the first of equally near ones), its side
        best = None
        for a, b in itertools.pairwise(path):
            _, dist = nearest_on_segment(p, a, b)
            d = b - a
            side = np.sign(d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0]))
            if best is None or dist < abs(best):
                best = side * dist
        return best

    np.testing.assert_allclose(_signed_offset(pts, path), [one(p) for p in pts], atol=1e-9)
    assert _signed_offset(np.array([0.0, 1.0]), np.array([[0.0, 0.0], [1.0, 0.0]])) == pytest.approx(1.0)


def test_a_recording_is_analysed_window_by_window():
    t, pts = _scan(n=450, gap=(60.0, 62.0))  # 4.5 s: two windows, the last with the 0.5 s tail
    rec = ProfileRecording(t, pts)
    got = analyse_recording(rec, _path(), window_s=2.0, max_curvature_per_mm=0.003, buckle_mm=0.04)
    assert got.slices == windows(t, 2.0) == [slice(0, 200), slice(200, 450)]
    for w, sl in zip(got.windows, got.slices, strict=True):
        assert w == analyse_window(t[sl], pts[sl], _path(), max_curvature_per_mm=0.003, buckle_mm=0.04)
    assert got.to_json() == {"windows": [w.to_json() for w in got.windows]}
    assert [d["kind"] for d in got.to_json()["windows"][1]["defects"]] == ["gap"]
    own = analyse_recording(rec)  # against the tape's own line
    assert abs(own.windows[0].lateral_offset_mm) < 0.05
