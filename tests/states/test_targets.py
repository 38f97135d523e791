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
