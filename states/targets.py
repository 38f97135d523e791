"""Where the next part goes: fixed target lists, and row filling with mixed module sizes.

Row filling follows the paper (section 3.2.3) and its future work: running counters per row; near a
row's end, only the modules that still fit are allowed, so the pick is constrained to the short one
when the long one would not fit; a row with no room for any module is closed and the next begins.
Inspect feeds the measured drift of the row forward (``RowState.offset_mm``), so error does not
accrue along a row.

Rows run along ``fill_rows.along`` (an axis of the origin pose) and follow each other along
``fill_rows.across``; ``fill_rows.courses`` stacks the whole layer of rows upward, each course on the one
below, its modules' thickness plus the task's ``bed_joint_mm`` higher. ``RowState.row`` counts rows over all
courses: row ``r`` is row ``r % rows`` of course ``r // rows``. A module's target frame has its x axis along
the row, so Inspect's along-the-part error is the drift along the row.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from recipes.schema import FillRows, PickPlaceTask
from states.context import RowState
from vision.materials import Material
from vision.poses import pose_from_xyzrpy

FIT_TOLERANCE_MM = 0.5


def row_width(fill: FillRows, materials: dict[str, Material]) -> float:
    return max(materials[m].width_mm for m in fill.modules)


def fitting_modules(fill: FillRows, state: RowState, materials: dict[str, Material]) -> list[str]:
    """The modules that fit in what is left of the current row (longest first)."""
    room = fill.row_length_mm - (state.progress_mm + state.offset_mm) + FIT_TOLERANCE_MM
    fits = [m for m in fill.modules if materials[m].length_mm <= room]
    return sorted(fits, key=lambda m: -materials[m].length_mm)


#: Unit vectors of the origin frame's axes an ``along`` / ``across`` direction names.
AXES = {"+x": (1.0, 0.0), "-x": (-1.0, 0.0), "+y": (0.0, 1.0), "-y": (0.0, -1.0)}


def total_rows(fill: FillRows) -> int:
    """Rows over all courses."""
    return fill.rows * fill.courses


def course_height(fill: FillRows, materials: dict[str, Material], bed_joint_mm: float = 0.0) -> float:
    """How far a course lies above the one below it, mm: the thickest module plus the bed joint."""
    return max(materials[m].thickness_mm for m in fill.modules) + bed_joint_mm


def advance_rows(fill: FillRows, state: RowState, materials: dict[str, Material]) -> list[str]:
    """Close full rows; the modules allowed next, or [] when every row of every course is full."""
    while state.row < total_rows(fill):
        fits = fitting_modules(fill, state, materials)
        if fits:
            return fits
        state.row += 1
        state.progress_mm = 0.0
        state.offset_mm = 0.0
    return []


def row_target(
    fill: FillRows, state: RowState, module: Material, materials: dict[str, Material], bed_joint_mm: float = 0.0
) -> np.ndarray:
    """The bottom-face-centre pose (4x4) for ``module`` at the current place in the current row, its x axis
    along the row."""
    return module_pose(fill, state.row, state.progress_mm + state.offset_mm, module, materials, bed_joint_mm)


def module_pose(
    fill: FillRows,
    row: int,
    start_mm: float,
    module: Material,
    materials: dict[str, Material],
    bed_joint_mm: float = 0.0,
) -> np.ndarray:
    """The bottom-face-centre pose (4x4) of ``module`` starting ``start_mm`` along row ``row`` (counted over
    all courses), its x axis along the row."""
    w = row_width(fill, materials)
    course, r = divmod(row, fill.rows)
    along = start_mm + module.length_mm / 2.0
    across = r * (w + fill.gap_mm) + w / 2.0
    (ax, ay), (cx, cy) = AXES[fill.along], AXES[fill.across]
    x, y = ax * along + cx * across, ay * along + cy * across
    z = course * course_height(fill, materials, bed_joint_mm)
    yaw = float(np.degrees(np.arctan2(ay, ax)))
    return pose_from_xyzrpy(fill.origin) @ pose_from_xyzrpy([x, y, z, 0.0, 0.0, yaw])


def commit_row(fill: FillRows, state: RowState, module: Material) -> None:
    """Count a placed module in the row's running counter."""
    state.progress_mm += module.length_mm + fill.gap_mm


def allowed_materials(
    task: PickPlaceTask, placed: int, state: RowState | None, materials: dict[str, Material]
) -> Sequence[str]:
    """What the next pick may take for ``task``; [] when the task is complete."""
    if task.fill_rows is not None:
        assert state is not None
        return advance_rows(task.fill_rows, state, materials)
    return list(task.materials) if placed < len(task.targets or []) else []
