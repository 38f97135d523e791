"""The print's alignment check on images of the simulated bed: older material registered against its plan keeps
only the directions its own evidence pins (a straight bead across itself; an end, a turn, a crossing both), so a
bed that moved along a line is seen at the line's end, and a bed that turned is seen turned; and the bed's move
and turn as the ``bed_shift`` fault gives them."""

import numpy as np
import pytest

from drivers.world.bed import PrintBed
from drivers.world.faults import FaultPlan, FaultSpecError
from vision.camera import intrinsics
from vision.deposit_map import DepositMap, GridSpec, Observation
from vision.poses import pose_from_xyzrpy
from vision.print_quality import capsules, register_pinned

K = intrinsics(878.0, 878.0, 323.5, 243.5)  # the printing cell's camera: 138 x 104 mm at 187 mm
T_BED = pose_from_xyzrpy([400.0, -150.0, 0.0, 0.0, 0.0, 0.0])
GRID = GridSpec((0.0, 0.0), (400.0, 300.0))
LINES = [((60.0, 60.0), (340.0, 60.0)), ((340.0, 60.0), (340.0, 78.0)), ((340.0, 78.0), (60.0, 78.0))]


def _bed(seed=3, leftovers=6) -> PrintBed:
    """The start of the example's first line, its turn and the line back, laid on a bed with leftover strands."""
    bed = PrintBed(T_BED, seed=seed, gap_probability_per_mm=0.0)
    bed.add_leftovers(leftovers)
    R, t = T_BED[:3, :3], T_BED[:3, 3]
    for k, (p, q) in enumerate(LINES):
        length = float(np.hypot(q[0] - p[0], q[1] - p[1]))
        bed.deposit(R @ [*p, 0.0] + t, R @ [*q, 0.0] + t, feed_mm=length * 0.935, line=0, move=k + 1)
    return bed


def _plan() -> np.ndarray:
    """The plan as the print state draws it: 2.5 mm beads, their ends seen 0.2 mm short."""
    return capsules(GRID, [(np.array(p), np.array(q)) for p, q in LINES], 2.5, end_mm=1.05)


def _look(bed: PrintBed, x: float, y: float, seed: int = 0, yaw: float = 0.0) -> tuple[Observation, DepositMap]:
    """One image of the bed from 187 mm above bed (x, y), fused into a map that knows nothing else."""
    m = DepositMap(GRID, T_base_bed=T_BED)
    T = pose_from_xyzrpy([T_BED[0, 3] + x, T_BED[1, 3] + y, T_BED[2, 3] + 187.0, 180.0, 0.0, yaw])
    color, _ = bed.render(K, T, 648, 488, np.random.default_rng(seed))
    m.fuse_image(color, K, T)
    return m.last, m


def test_a_line_seen_without_its_ends_pins_only_across_itself():
    bed = _bed()
    bed.shift(3.0, 0.0)  # along the line: it cannot show
    obs, _ = _look(bed, 200.0, 90.0)
    a = register_pinned(obs, _plan(), GRID)
    assert a is not None
    assert a.constrained == (False, True)
    assert abs(a.dx_mm) < 1e-9 and abs(a.dy_mm) < 0.3


@pytest.mark.parametrize("dx", [3.0, 1.0, -2.0])
def test_the_start_of_a_line_pins_a_shift_along_it(dx):
    bed = _bed()
    bed.shift(dx, 0.0)
    obs, _ = _look(bed, 110.0, 90.0)  # the start (60, 60) in view, the turn not
    a = register_pinned(obs, _plan(), GRID)
    assert a is not None and all(a.pinned)
    assert 2.4 <= min(a.pins_mm) < 10.0  # two ends (both lines start at x = 60): about their width of edge
    assert (a.dx_mm, a.dy_mm) == pytest.approx((dx, 0.0), abs=0.3)


def test_a_turn_pins_both_directions():
    bed = _bed()
    bed.shift(-1.5, 2.0)
    obs, _ = _look(bed, 300.0, 90.0)
    a = register_pinned(obs, _plan(), GRID)
    assert a is not None and all(a.pinned)
    # one view, one turn: within 0.4 mm (the turn's own beads vary in width; the run confirms over several views)
    assert (a.dx_mm, a.dy_mm) == pytest.approx((-1.5, 2.0), abs=0.4)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_no_false_alarm_from_lighting_leftovers_bead_width_or_noise(seed):
    """A bed that did not move: under the bed's mixed lighting, with leftover strands (the survey's pre-existing
    material taken as clutter), the bead's own width variation and the camera's noise, every view agrees."""
    bed = _bed(seed=seed, leftovers=10)
    bed.width_noise = 0.08
    # the survey: what is on the bed before the print is pre-existing
    empty = PrintBed(T_BED, seed=seed)
    empty.add_leftovers(10)
    for x, y in ((110.0, 90.0), (200.0, 90.0), (300.0, 90.0)):
        _, before = _look(empty, x, y, seed)
        obs, _ = _look(bed, x, y, seed + 10, yaw=float(seed) * 20.0)
        a = register_pinned(obs, _plan(), GRID, clutter=before.occupied())
        assert a is not None
        assert a.offset_mm <= 0.3 and abs(a.rotation_deg) <= 0.3, (x, a)


def test_a_turned_bed_is_seen_turned_where_a_long_line_is_in_view():
    bed = _bed()
    bed.shift(0.0, 0.0, 2.0)  # 2 degrees about the bed's centre (200, 150)
    obs, _ = _look(bed, 200.0, 90.0)
    a = register_pinned(obs, _plan(), GRID)
    assert a is not None
    assert a.rotation_deg == pytest.approx(2.0, abs=0.3)
    # across the line, at the view's centre: the turn moves (200, 60) by about 90 mm x 2 deg along x only
    assert a.dy_mm == pytest.approx(np.radians(2.0) * (a.centre_xy[0] - 200.0), abs=0.3)


def test_material_too_new_to_count_is_left_out_with_its_margin():
    bed = _bed()
    obs, _ = _look(bed, 110.0, 90.0)
    unseen = np.zeros(GRID.shape, bool)
    unseen[:, : int(100 / GRID.cell_mm)] = True  # x < 100 mm: the start no longer counts
    a = register_pinned(obs, _plan(), GRID, unseen=unseen)
    assert a is not None and a.constrained == (False, True)


def test_the_bed_turns_about_its_centre_and_moves_as_the_fault_says():
    bed = PrintBed(T_BED, seed=0)
    centre_base = T_BED @ np.array([200.0, 150.0, 0.0, 1.0])
    bed.shift((1.0, -2.0, 2.0))  # as a bed_shift=1,-2,2 fault gives it
    assert bed.rotation_deg == 2.0 and list(bed.shift_mm) == [1.0, -2.0]
    T = bed.T_base_bed_actual()
    moved = T @ np.array([200.0, 150.0, 0.0, 1.0])
    assert moved[:2] == pytest.approx(centre_base[:2] + np.array([1.0, -2.0]), abs=1e-9)
    assert np.degrees(np.arctan2(T[1, 0], T[0, 0])) == pytest.approx(2.0)
    back = PrintBed.from_json(bed.to_json())
    assert np.allclose(back.T_base_bed_actual(), T)


def test_bed_shift_faults_parse_with_a_turn_and_keep_the_old_form():
    plan = FaultPlan.parse(["bed_shift=3@10", "bed_shift=0,0,2@40", "bed_shift=-1.5,0.5,-1"])
    assert [(f.value, f.at) for f in plan.faults] == [(3.0, 10), ((0.0, 0.0, 2.0), 40), ((-1.5, 0.5, -1.0), 100)]
    assert [f.spec() for f in plan.faults] == ["bed_shift=3@10", "bed_shift=0,0,2@40", "bed_shift=-1.5,0.5,-1@100"]
    assert [f.value for f in FaultPlan.from_json(plan.to_json()).faults] == [f.value for f in plan.faults]
    with pytest.raises(FaultSpecError):
        FaultPlan.parse(["bed_shift=1,2@5"])
