"""Tape geometry on real layups: curved and tilted tools, courses side by side, plies below at other angles.

The recordings come from ``tests/makers/afp_layup.py``, a generator written from the geometry alone (it shares
no code with the sim): its truth is per profile; a window's is the mean over its profiles.
"""

import numpy as np
import pytest
from makers.afp_layup import Course, Layup, PlyBelow, record

from vision.profiles import windows
from vision.tape import analyse_recording, analyse_window

C, B = Course, PlyBelow


def _first_window(layup, **kw):
    rec = record(layup, length_mm=50.0)
    sl = windows(rec.t)[0]
    w = analyse_window(rec.t[sl], rec.points[sl], rec.path, **kw)
    truth = {k: float(np.mean(v[sl])) for k, v in rec.truth.items()}
    return w, truth


def _assert_accurate(w, truth):
    assert w.width_mm == pytest.approx(truth["width_mm"], abs=0.030)
    assert w.thickness_mm == pytest.approx(truth["thickness_mm"], abs=0.010)
    assert w.lateral_offset_mm == pytest.approx(truth["offset_mm"], abs=0.050)


@pytest.mark.parametrize(
    "layup",
    [
        Layup(tilt_across_deg=15.0),
        Layup(tilt_along_deg=15.0),
        Layup(mould="cylinder", radius_mm=-300.0),  # the concave mould: no window was analysed
        Layup(mould="cylinder", radius_mm=150.0),  # the convex one: 3.8 mm of width off
        Layup(mould="cylinder", radius_mm=100.0),
        Layup(mould="cylinder", radius_mm=-100.0),
        Layup(mould="cylinder", radius_mm=100.0, axis_deg=90.0),  # curved along the course
        Layup(mould="sphere", radius_mm=100.0),
        Layup(mould="sphere", radius_mm=-100.0),
        Layup(mould="saddle", radius_mm=100.0, radius_along_mm=100.0),
    ],
    ids=[
        "tilt15",
        "tilt15along",
        "concave300",
        "convex150",
        "convex100",
        "concave100",
        "along100",
        "dome",
        "bowl",
        "saddle",
    ],
)
def test_a_course_on_a_curved_or_tilted_tool_is_measured_above_the_tool_not_a_plane(layup):
    w, truth = _first_window(layup)
    assert w.defects == []
    assert w.profiles_with_tape >= 190
    _assert_accurate(w, truth)
    assert w.gap_left_mm is None and w.gap_right_mm is None  # no neighbour seen


def test_a_gap_to_a_neighbour_past_the_limit_is_reported_on_its_side_and_a_smaller_one_is_not():
    # the case: an earlier course 0.8 mm to the left; another 0.2 mm to the right
    w, truth = _first_window(Layup(courses=[C(26.5), C(-25.3), C(0.3)], current=2))
    _assert_accurate(w, truth)
    assert w.gap_left_mm == pytest.approx(0.8, abs=0.05)
    assert w.gap_right_mm == pytest.approx(0.2, abs=0.05)
    (d,) = w.defects
    assert (d.kind, d.side) == ("course_gap", "left") and d.size_mm == pytest.approx(0.8, abs=0.05)
    assert d.y == pytest.approx(13.0 + 0.4, abs=0.2)  # in the middle of the gap (the course along base x)
    assert w.to_json()["defects"][0] == {
        "kind": "course_gap",
        "x": round(d.x, 2),
        "y": round(d.y, 2),
        "length_mm": round(d.length_mm, 2),
        "side": "left",
        "size_mm": round(d.size_mm, 4),
    }
    assert {"gap_left_mm", "gap_right_mm"} <= w.to_json().keys()
    # a wider limit: no defect
    w, _ = _first_window(Layup(courses=[C(26.5), C(0.3)], current=1), max_gap_mm=1.0)
    assert w.defects == [] and w.gap_left_mm == pytest.approx(0.8, abs=0.05)


def test_an_overlap_is_a_negative_gap_and_reported_past_its_limit():
    w, truth = _first_window(Layup(courses=[C(-24.6), C(0.3)], current=1))
    _assert_accurate(w, truth)
    assert w.gap_right_mm == pytest.approx(-0.5, abs=0.05)
    assert [(d.kind, d.side) for d in w.defects] == [("course_overlap", "right")]
    w, _ = _first_window(Layup(courses=[C(-24.6), C(0.3)], current=1), max_overlap_mm=0.6)
    assert w.defects == []


def test_an_overlap_and_a_gap_on_a_curved_tool_where_the_tool_is_seen_only_in_the_gap():
    layup = Layup(mould="cylinder", radius_mm=100.0, courses=[C(25.3), C(-25.4), C(0.3)], current=2)
    w, truth = _first_window(layup)
    _assert_accurate(w, truth)
    assert w.gap_left_mm == pytest.approx(-0.4, abs=0.05)
    assert w.gap_right_mm == pytest.approx(0.3, abs=0.05)
    assert [(d.kind, d.side) for d in w.defects] == [("course_overlap", "left")]


@pytest.mark.parametrize("angle", [90.0, 45.0])
def test_the_edges_of_a_ply_below_are_not_read_as_the_courses(angle):
    w, truth = _first_window(Layup(below=B(angle)))
    _assert_accurate(w, truth)
    assert w.gap_left_mm is None and w.gap_right_mm is None
    assert not [d for d in w.defects if d.kind in ("course_gap", "course_overlap", "segmentation_failed")]


def test_a_recording_passes_the_limits_to_every_window():
    rec = record(Layup(courses=[C(26.5), C(0.3)], current=1), length_mm=110.0)
    got = analyse_recording(rec, rec.path, max_gap_mm=1.0)
    assert len(got.windows) == 2 and all(w.defects == [] for w in got.windows)
    got = analyse_recording(rec, rec.path)
    assert all([d.kind for d in w.defects] == ["course_gap"] for w in got.windows)
