"""The simulated world and camera of a cell that does every kind of task: parts, a print bed and a tape in one
world, one camera that renders them all, the missed-detection fault's count, and layouts the sim refuses."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from cell.devices import sim_drivers
from drivers.sim.camera import SimBedCamera, SimCamera, SimCellCamera
from drivers.world.bed import BED_RGB
from drivers.world.build import build_sim
from drivers.world.faults import FaultPlan, FaultSpecError
from drivers.world.layout import ZoneStock, pickup_piles
from drivers.world.render import default_intrinsics
from drivers.world.scene import SceneError
from drivers.world.world import SimWorld
from recipes.loader import load_recipe
from vision.camera import project
from vision.poses import invert, pose_from_xyzrpy, transform_points

DEMO = "recipes/mixed_cell_demo.yaml"
CELL = "recipes/cells/sim_mixed_cell.yaml"


def _world(seed: int = 1, faults: list[str] | None = None) -> SimWorld:
    return build_sim(load_recipe(DEMO), seed, FaultPlan.parse(faults))


def _look(world: SimWorld, x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """Put the flange where the camera really looks straight down from (x, y, z); returns the camera pose."""
    T_base_cam = pose_from_xyzrpy([x, y, z, 180.0, 0.0, yaw])
    world.move_flange(T_base_cam @ invert(world.T_flange_cam))
    return world.T_base_cam()


def _on(camera):
    """The camera, connected."""
    camera.connect()
    return camera


def _pixel(T_base_cam: np.ndarray, p) -> tuple[int, int, float]:
    """The pixel (row, column) where a base-frame point is seen, and its depth (mm)."""
    K, _, _ = default_intrinsics()
    uv, z = project(transform_points(invert(T_base_cam), np.atleast_2d(p)), K)
    return int(round(uv[0, 1])), int(round(uv[0, 0])), float(z[0])


def _median(a: np.ndarray, r: int, c: int, k: int = 4) -> np.ndarray:
    """The median over a (2k+1)^2 window, of the valid (non-zero) depths or of each colour channel."""
    win = a[r - k : r + k + 1, c - k : c + k + 1]
    if win.ndim == 2:
        return np.median(win[win > 0])
    return np.median(win.reshape(-1, win.shape[-1]), axis=0)


def test_the_mixed_world_has_parts_a_bed_and_a_tape_each_on_its_own_surface():
    loaded = load_recipe(DEMO)
    world = build_sim(loaded, 1, FaultPlan.parse(None))
    zone = loaded.profile.zone("plate_stock")
    x0, y0, x1, y1 = zone.area
    parts = [world.scene.boxes[i] for i in world.parts()]
    assert [b.material for b in parts] == ["base_plate", "base_plate"]  # the target and a spare
    for b in parts:  # in the zone, on its table (a pile of two: 0 and 20 mm up)
        corners = b.top_corners()
        assert np.all((corners[:, 0] >= x0) & (corners[:, 0] <= x1) & (corners[:, 1] >= y0) & (corners[:, 1] <= y1))
    assert sorted(round(b.T_base_box[2, 3], 6) for b in parts) == [0.0, 20.0]
    assert world.scene.table_z == 0.0 and len(world.scene.boxes) == 2  # zones and assembly at the table: no stands
    assert np.allclose(world.bed.T_base_bed[:3, 3], [620.0, -230.0, 20.0]) and world.bed.leftovers == 6
    (tape,) = world.tapes
    assert np.allclose(tape.path[:, :2], [[650, 250], [1000, 250]]) and tape.width_mm == 25.4
    drivers = sim_drivers(world, loaded, seed=1)
    (camera,) = drivers.cameras.values()
    assert isinstance(camera, SimCellCamera)
    assert drivers.extruder is not None and drivers.profiler is not None and drivers.pose_stream is not None
    assert (camera.width, camera.height) == (1280, 720)
    assert np.allclose(camera.K, default_intrinsics()[0])


def test_the_cell_camera_sees_depth_on_a_part_and_on_the_bed_and_the_bed_where_it_is():
    world = _world()
    part = world.scene.boxes[world.parts()[0]]
    part.T_base_box = pose_from_xyzrpy([1150.0, -100.0, 0.0, 0.0, 0.0, 0.0])  # on the assembly table, off the bed
    T = _look(world, 950.0, -100.0, 700.0)
    K, w, h = default_intrinsics()
    frame = _on(SimCellCamera(world, K, w, h, seed=3)).capture()
    assert frame.depth_mm.shape == (720, 1280) and frame.color.shape == (720, 1280, 3)
    r, c, z = _pixel(T, part.top_center())
    assert abs(_median(frame.depth_mm, r, c) - z) < 3.0  # the part's top face, 680 mm away
    assert np.allclose(_median(frame.color, r, c), part.color, atol=40)
    r, c, z = _pixel(T, [800.0, -100.0, 20.0])  # the bed's middle, 20 mm above the table
    assert abs(_median(frame.depth_mm, r, c) - z) < 3.0
    rgb = _median(frame.color, r, c)
    assert rgb[2] > rgb[0] + 60 and np.allclose(rgb, BED_RGB, atol=45)  # blue: the bed
    r, c, z = _pixel(T, [1150.0, 300.0, 0.0])  # the table beside them
    assert abs(_median(frame.depth_mm, r, c) - z) < 5.0
    assert abs(int(frame.color[r, c, 2]) - int(frame.color[r, c, 0])) < 30  # grey


def test_a_view_without_the_bed_is_the_pick_cameras_frame_exactly():
    world = _world(2)
    _look(world, 700.0, 950.0, 800.0)  # the plate stock's overview
    K, w, h = default_intrinsics()
    mixed = _on(SimCellCamera(world, K, w, h, seed=5)).capture()
    pick = _on(SimCamera(world, seed=5)).capture()
    assert np.array_equal(mixed.depth_mm, pick.depth_mm) and np.array_equal(mixed.color, pick.color)
    assert np.count_nonzero((mixed.depth_mm > 0) & (mixed.depth_mm < 775)) > 10_000  # the pile is in view


def test_a_view_of_the_bed_alone_is_the_print_cameras_colour_with_the_beds_depth():
    world = _world(3)
    world.bed.deposit(np.array([700.0, -120.0, 20.0]), np.array([900.0, -120.0, 20.0]), 190.0, line=0, move=1)
    T = _look(world, 800.0, -100.0, 270.0)  # 250 mm above the bed: the view lies on it
    K, w, h = default_intrinsics()
    mixed = _on(SimCellCamera(world, K, w, h, seed=4)).capture()
    printed = _on(SimBedCamera(world, world.bed, K, w, h, seed=4)).capture()
    assert np.array_equal(mixed.color, printed.color)
    valid = mixed.depth_mm > 0
    assert valid.mean() > 0.9
    assert abs(float(np.median(mixed.depth_mm[valid] - printed.depth_mm[valid]))) < 0.5
    r, c, _ = _pixel(T, [800.0, -120.0, 20.0])  # on the bead: filament white
    assert min(_median(mixed.color, r, c)) > 150


@pytest.mark.parametrize("camera", ["pick", "cell"])
def test_missed_detection_blanks_exactly_count_captures_that_would_see_parts(camera):
    world = _world(1, ["missed_detection=3@1"])
    K, w, h = default_intrinsics()
    cam = _on(SimCamera(world, seed=1) if camera == "pick" else SimCellCamera(world, K, w, h, seed=1))
    pile = max((world.scene.boxes[i] for i in world.parts()), key=lambda b: b.top_center()[2])
    _look(world, 80.0, 2.5, 424.0)  # the chessboard alone: no part in view, not counted
    cam.capture()
    T = _look(world, 700.0, 950.0, 800.0)
    r, c, z = _pixel(T, pile.top_center())
    seen = []
    for _ in range(5):
        seen.append(abs(_median(cam.capture().depth_mm, r, c) - z) < 4.0)
    assert seen == [False, False, False, True, True]
    assert world.faults.faults[0].fired


@pytest.mark.parametrize("spec", ["missed_detection=0@1", "missed_detection=2.5@1", "no_grip=0"])
def test_a_count_of_captures_or_grasps_is_a_whole_number_from_one(spec):
    with pytest.raises(FaultSpecError, match="COUNT is a whole number from 1"):
        FaultPlan.parse([spec])


def test_a_material_larger_than_its_zone_is_named_with_the_zone():
    zone = ZoneStock(area=(0.0, 0.0, 500.0, 350.0), z=0.0, parts={"panel": ((600.0, 400.0, 12.0), 2)}, name="tiny")
    with pytest.raises(SceneError, match=r"pickup zone 'tiny': a panel \(600 x 400 mm\) does not fit in its area"):
        pickup_piles([zone], 1)
    # turned a quarter, a part that may turn fits; one laid square to the zone (big boards) does not
    tall = ZoneStock(area=(0.0, 0.0, 350.0, 700.0), z=0.0, parts={"board": ((600.0, 300.0, 12.0), 1)}, name="tall")
    assert len(pickup_piles([tall], 1)) == 1
    square = ZoneStock(
        area=(0.0, 0.0, 350.0, 700.0), z=0.0, parts={"board": ((600.0, 300.0, 12.0), 1)}, yaw_range_deg=4.0, name="sq"
    )
    with pytest.raises(SceneError, match="pickup zone 'sq'"):
        pickup_piles([square], 1)


def _variant(tmp_path: Path, recipe_changes=None, cell_changes=None) -> str:
    """The demo and its cell copied to ``tmp_path``, changed by the functions given."""
    cell = yaml.safe_load(Path(CELL).read_text())
    recipe = yaml.safe_load(Path(DEMO).read_text())
    (cell_changes or (lambda c: None))(cell)
    (recipe_changes or (lambda r: None))(recipe)
    recipe["cell"] = "cell.yaml"
    (tmp_path / "cell.yaml").write_text(yaml.safe_dump(cell))
    (tmp_path / "recipe.yaml").write_text(yaml.safe_dump(recipe))
    return str(tmp_path / "recipe.yaml")


def test_the_sim_layout_of_a_too_big_material_names_the_zone_not_a_traceback(tmp_path):
    def bigger(r):
        r["materials"]["base_plate"]["size"] = [800, 700, 20]

    loaded = load_recipe(_variant(tmp_path, recipe_changes=bigger))  # the loader alone: the preflight refuses it
    with pytest.raises(SceneError, match=r"pickup zone 'plate_stock': a base_plate \(800 x 700 mm\)"):
        build_sim(loaded, 1, FaultPlan.parse(None))


def test_a_pickup_zone_over_the_bed_is_refused_naming_both(tmp_path):
    def bed_on_the_stock(c):
        c["bed"]["pose"] = [700, 800, 20, 0, 0, 0]

    loaded = load_recipe(_variant(tmp_path, cell_changes=bed_on_the_stock))
    with pytest.raises(SceneError, match=r"pickup zone 'plate_stock' \(area .*\) overlaps the print bed"):
        build_sim(loaded, 1, FaultPlan.parse(None))


def test_a_raised_zone_stands_on_a_fixture_at_its_height(tmp_path):
    def raised(c):
        c["pickup_zones"][0]["z"] = 100
        c["pickup_zones"][0]["overview"] = [[700, 950, 900, 180, 0, 0]]

    world = build_sim(load_recipe(_variant(tmp_path, cell_changes=raised)), 1, FaultPlan.parse(None))
    assert world.scene.table_z == 0.0
    (stand,) = [b for b in world.scene.boxes if b.name.startswith("fixture")]
    assert stand.name == "fixture_zone_plate_stock" and stand.top_center()[2] == pytest.approx(100.0)
    assert stand.size[:2] == (700.0, 600.0)
    parts = [world.scene.boxes[i] for i in world.parts()]
    assert len(parts) == 2 and min(b.T_base_box[2, 3] for b in parts) == pytest.approx(100.0)
