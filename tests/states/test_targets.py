"""Row filling with mixed module sizes (the paper's counters, and its end-of-row rule)."""

import numpy as np
import pytest

from recipes.schema import FillRows
from states.context import RowState
from states.targets import advance_rows, commit_row, fitting_modules, row_target
from vision.materials import Material

MATS = {"long": Material("long", 300, 100, 20, 8), "short": Material("short", 200, 100, 20, 8)}
FILL = FillRows(origin=(100, 200, 62, 0, 0, 0), row_length_mm=1120, rows=2, gap_mm=5.25, modules=["long", "short"])


def test_targets_follow_the_running_counter():
    s = RowState()
    T = row_target(FILL, s, MATS["long"], MATS)
    assert np.allclose(T[:3, 3], [100 + 150, 200 + 50, 62])
    commit_row(FILL, s, MATS["long"])
    T = row_target(FILL, s, MATS["short"], MATS)
    assert np.allclose(T[:3, 3], [100 + 305.25 + 100, 250, 62])


def test_near_the_row_end_only_the_short_module_is_allowed_then_the_next_row():
    s = RowState()
    for m in ("long", "long", "long"):
        assert "long" in fitting_modules(FILL, s, MATS)
        commit_row(FILL, s, MATS[m])
    # 3 x 300 + 3 x 5.25 = 915.75 used: a long one (300) no longer fits in 1120, a short one (200) does
    assert fitting_modules(FILL, s, MATS) == ["short"]
    commit_row(FILL, s, MATS["short"])
    assert advance_rows(FILL, s, MATS) == ["long", "short"]
    assert (s.row, s.progress_mm) == (1, 0.0)
    T = row_target(FILL, s, MATS["short"], MATS)
    assert T[1, 3] == pytest.approx(200 + 105.25 + 50)


def test_rows_run_out():
    s = RowState(row=1, progress_mm=1000.0)
    assert advance_rows(FILL, s, MATS) == []


def test_measured_drift_shifts_the_rest_of_the_row():
    s = RowState()
    commit_row(FILL, s, MATS["long"])
    s.offset_mm = 0.8  # Inspect saw the module 0.8 mm further along than planned
    T = row_target(FILL, s, MATS["long"], MATS)
    assert T[0, 3] == pytest.approx(100 + 305.25 + 0.8 + 150)


@pytest.mark.parametrize(
    ("along", "across", "first", "second_row"),
    [
        ("+x", "+y", (150, 50), (150, 155.25)),
        ("-x", "+y", (-150, 50), (-150, 155.25)),
        ("+y", "-x", (-50, 150), (-155.25, 150)),
        ("-y", "+x", (50, -150), (155.25, -150)),
    ],
)
def test_rows_run_along_and_follow_across_any_axis_of_the_origin(along, across, first, second_row):
    fill = FILL.model_copy(update={"along": along, "across": across})
    s = RowState()
    T = row_target(fill, s, MATS["long"], MATS)
    assert np.allclose(T[:3, 3], [100 + first[0], 200 + first[1], 62])
    # the module's x axis runs along the row: its length lies along the row
    assert np.allclose(T[:2, 0], {"+x": (1, 0), "-x": (-1, 0), "+y": (0, 1), "-y": (0, -1)}[along], atol=1e-9)
    s = RowState(row=1)
    T = row_target(fill, s, MATS["long"], MATS)
    assert np.allclose(T[:3, 3], [100 + second_row[0], 200 + second_row[1], 62])


def test_along_and_across_must_be_at_right_angles():
    with pytest.raises(ValueError, match="right angles"):
        FillRows(**{**FILL.model_dump(), "along": "+y", "across": "-y"})


def test_courses_stack_upward_each_a_module_and_a_bed_joint_higher():
    fill = FILL.model_copy(update={"courses": 3})
    s = RowState()
    for _ in range(3):
        commit_row(fill, s, MATS["long"])
    commit_row(fill, s, MATS["short"])
    # course 0 has rows 0 and 1; the row counter runs on into course 1 (row 2)
    assert advance_rows(fill, s, MATS) == ["long", "short"] and s.row == 1
    s = RowState(row=2)
    T = row_target(fill, s, MATS["long"], MATS, bed_joint_mm=10.0)
    assert np.allclose(T[:3, 3], [100 + 150, 200 + 50, 62 + 20 + 10])  # row 0 of course 1
    s = RowState(row=5)
    T = row_target(fill, s, MATS["short"], MATS, bed_joint_mm=10.0)
    assert np.allclose(T[:3, 3], [100 + 100, 200 + 105.25 + 50, 62 + 2 * 30])  # row 1 of course 2
    assert advance_rows(fill, RowState(row=5, progress_mm=1000.0), MATS) == []
