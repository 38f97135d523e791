"""The simulated world saved with the checkpoint comes back whole: parts, print bed, tapes and textiles."""

import json

import numpy as np
from helpers import MINI

from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan
from drivers.world.world import SimWorld
from recipes.loader import load_recipe


def _round_trip(world: SimWorld) -> SimWorld:
    return SimWorld.from_json(json.loads(json.dumps(world.to_json())))


def test_a_print_bed_comes_back_with_every_bead_and_its_random_state():
    loaded = load_recipe("tests/data/mini_print.yaml")
    world = build_sim(loaded, 2, FaultPlan.parse(None))
    bed = world.bed
    bed.deposit(np.array([620.0, -40.0, 0.0]), np.array([700.0, -10.0, 0.0]), 4.0, line=0, move=1)
    bed.shift(1.5, -0.5)
    back = _round_trip(world).bed
    assert np.array_equal(back.new, bed.new) and np.array_equal(back.old, bed.old)
    assert back.beads == bed.beads and back.leftovers == bed.leftovers == 6
    assert np.array_equal(back.shift_mm, bed.shift_mm)
    # the generator goes on where it was: the next bead is the same bead
    p, q = np.array([640.0, 10.0, 0.0]), np.array([720.0, 30.0, 0.0])
    assert back.deposit(p, q, 4.0, 1, 2) == bed.deposit(p, q, 4.0, 1, 2)
    assert np.array_equal(back.new, bed.new)


def test_tapes_and_textiles_come_back_with_their_truth():
    tape_world = build_sim(load_recipe("recipes/afp_tape_inspection.yaml"), 1, FaultPlan.parse(None))
    back = _round_trip(tape_world)
    assert len(tape_world.tapes) == len(back.tapes) == 3  # the example's three courses
    for a, b in zip(tape_world.tapes, back.tapes, strict=True):
        s = np.linspace(0.0, a.length_mm, 57)
        assert np.array_equal(a.width_at(s), b.width_at(s)) and np.array_equal(a.thickness_at(s), b.thickness_at(s))
        assert a.defect_truth() == b.defect_truth()

    fibre_world = build_sim(load_recipe("recipes/preform_inspection.yaml"), 1, FaultPlan.parse(None))
    back = _round_trip(fibre_world)
    lo, hi = fibre_world.textile.footprint_box()
    pts = np.column_stack([np.linspace(lo[0], hi[0], 31), np.linspace(lo[1], hi[1], 31), np.full(31, hi[2])])
    n0, a0 = fibre_world.textile.true_field(pts)
    n1, a1 = back.textile.true_field(pts)
    assert np.array_equal(n0, n1, equal_nan=True) and np.array_equal(a0, a1, equal_nan=True)


def test_a_pick_and_place_world_comes_back_part_for_part():
    world = build_sim(load_recipe(MINI), 3, FaultPlan.parse(["drop_part@2"]))
    back = _round_trip(world)
    assert [b.name for b in back.scene.boxes] == [b.name for b in world.scene.boxes]
    pairs = zip(back.scene.boxes, world.scene.boxes, strict=True)
    assert all(np.array_equal(x.T_base_box, y.T_base_box) for x, y in pairs)
    assert back.bed is None and back.textile is None and back.tapes == []
    assert back.faults.to_json() == world.faults.to_json()
