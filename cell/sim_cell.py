"""Building the simulated cell for a recipe, and scoring a dry run against the sim's ground truth.

The sim lays out on each pickup zone enough parts for any order of picks (row filling can take every
module short or every module long), in piles of one material; its camera is mounted a little off the
cell profile's nominal mounting (a seeded error of about 1.5 mm and 0.5 degrees), as real mountings
are, so the run must calibrate to place well.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict

import numpy as np

from drivers.sim.camera import SimCamera, SimInspectionCamera
from drivers.sim.faults import FaultPlan
from drivers.sim.printing import PrintBed, SimBedCamera, SimExtruder
from drivers.sim.robot import SimRobot
from drivers.sim.scene import Chessboard
from drivers.sim.world import SimTool, SimWorld, ZoneStock, build_world
from recipes.loader import LoadedRecipe
from states.context import Placement
from vision.camera import intrinsics
from vision.poses import axis_angle_difference_deg, pose_from_xyzrpy, yaw_deg
from vision.segments import intersect, nearest_on_segment

SPARE_PARTS = 1


def stock(loaded: LoadedRecipe) -> list[ZoneStock]:
    """Parts per zone and material the recipe may need, plus a spare of each."""
    need: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    mats = {m.name: m for m in loaded.materials}
    for task in loaded.recipe.tasks:
        if task.kind != "pick_place":
            continue
        if task.fill_rows is not None:
            f = task.fill_rows
            for m in f.modules:
                per_row = math.floor((f.row_length_mm + f.gap_mm) / (mats[m].length_mm + f.gap_mm))
                need[task.zone][m] += per_row * f.rows
        else:
            for m in task.materials:
                need[task.zone][m] += len(task.targets or [])
    out = []
    for zone in loaded.profile.pickup_zones:
        if zone.name not in need:
            continue
        parts = {
            m: ((mats[m].length_mm, mats[m].width_mm, mats[m].thickness_mm), n + SPARE_PARTS)
            for m, n in sorted(need[zone.name].items())
        }
        big = max(size[0] for size, _ in parts.values()) > 400  # boards lie on pallets, square to the zone
        out.append(
            ZoneStock(area=tuple(zone.area), z=zone.z, parts=parts, max_stack=5, yaw_range_deg=4.0 if big else 90.0)
        )
    return out


def mounting_error(seed: int) -> np.ndarray:
    """The sim camera's mounting error: a seeded pose of about 1.5 mm and 0.5 degrees."""
    rng = np.random.default_rng([seed, 7])
    t = rng.normal(0.0, 1.0, 3)
    t *= 1.5 / np.linalg.norm(t)
    r = rng.normal(0.0, 1.0, 3)
    r *= 0.5 / np.linalg.norm(r)
    return pose_from_xyzrpy([*t, *r])


def build_sim(loaded: LoadedRecipe, seed: int, faults: FaultPlan) -> SimWorld:
    p = loaded.profile
    tools = {
        t.name: SimTool(t.name, pose_from_xyzrpy(t.tcp), [tuple(c) for c in t.cups_mm], t.vacuum_output, t.vacuum_input)
        for t in p.tools
    }
    if p.camera.mounting == "fixed":
        T_flange_cam = np.eye(4)  # not on the robot: the sim camera renders from the profile's T_base_cam
    else:
        if p.camera.T_tcp_cam is None:
            raise ValueError("the simulated cell needs camera.T_tcp_cam (the nominal mounting) in the cell profile")
        cam_tool = tools[p.camera.tool]
        T_flange_cam = cam_tool.T_flange_tcp @ pose_from_xyzrpy(p.camera.T_tcp_cam) @ mounting_error(seed)
    board = Chessboard(tuple(p.chessboard.pattern), p.chessboard.square_mm, pose_from_xyzrpy(p.chessboard.pose))
    if p.bed is not None:
        return _print_world(loaded, tools, T_flange_cam, board, seed, faults)
    inspections = [t for t in loaded.recipe.tasks if t.kind == "inspect"]
    if inspections:
        return _inspection_world(loaded, inspections, tools, T_flange_cam, board, seed, faults)
    return build_world(
        stock(loaded),
        board,
        tools,
        p.tools[0].name,
        T_flange_cam,
        pose_from_xyzrpy(p.poses.home),
        seed,
        table_z=min((z.z for z in p.pickup_zones), default=0.0),
        faults=faults,
    )


def _print_world(loaded, tools, T_flange_cam, board, seed, faults) -> SimWorld:
    """A printing cell's world: the bed (with leftover strands of earlier prints) and the extruder."""
    p = loaded.profile
    T_bed = pose_from_xyzrpy(p.bed.pose)
    world = build_world(
        [],
        board,
        tools,
        p.tools[0].name,
        T_flange_cam,
        pose_from_xyzrpy(p.poses.home),
        seed,
        table_z=float(T_bed[2, 3]),
        faults=faults,
    )
    bed = PrintBed(T_bed, size_mm=tuple(p.bed.size), seed=seed)
    bed.add_leftovers(6)
    world.bed = bed
    world.extruder = SimExtruder(bed, world=world)
    return world


def _inspection_world(loaded, tasks, tools, T_flange_cam, board, seed, faults) -> SimWorld:
    """An inspection cell's world: the draped parts of its fibre tasks and the tapes of its tape tasks."""
    p = loaded.profile
    tapes = [t for t in tasks if t.inspect == "tape"]
    table_z = min((min(q[2] for q in t.path) for t in tapes), default=0.0)
    world = build_world(
        [], board, tools, p.tools[0].name, T_flange_cam, pose_from_xyzrpy(p.poses.home), seed, table_z, faults
    )
    attach_inspections(world, loaded, seed)
    return world


def attach_inspections(world: SimWorld, loaded: LoadedRecipe, seed: int) -> None:
    """Lay the recipe's inspected things in the world (also into a world restored for a resume, which does
    not save them): a tape per tape inspection, the draped parts of the fibre inspections."""
    tasks = [t for t in loaded.recipe.tasks if t.kind == "inspect"]
    world.tapes = [sim_tape(t, seed + k) for k, t in enumerate(t for t in tasks if t.inspect == "tape")]
    parts = [textile_part(t) for t in tasks if t.inspect == "fibre" and t.sim is not None]
    if parts:
        from drivers.sim.textile import TextileScene

        world.textile = TextileScene(parts, table_z_mm=world.scene.table_z)


def sim_tape(task, seed: int):
    """The tape the sim lays for a tape inspection: along the planned path, as the task's ``sim:`` says."""
    from drivers.sim.profiler import SimTape, TapeDefect

    path = np.asarray(task.path, float)
    s = task.sim
    return SimTape(
        path=path,
        width_mm=task.width_mm,
        thickness_mm=task.thickness_mm,
        offset_mm=s.offset_mm,
        tool_z=float(path[:, 2].mean()),
        edge_waviness_mm=s.waviness_mm,
        waviness_wavelength_mm=s.waviness_wavelength_mm,
        defects=[TapeDefect(d.kind, d.at_mm, d.length_mm, d.size_mm) for d in s.defects],
        seed=seed,
    )


class _Tapes:
    """Several tapes on one tool, as the profiler sees them: the highest surface at each point."""

    def __init__(self, tapes: list) -> None:
        self.tapes = tapes

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.max([t.height(x, y) for t in self.tapes], axis=0)


def sim_profiler(world: SimWorld, loaded: LoadedRecipe, robot: SimRobot, seed: int):
    """The sim profiler and pose stream of a cell that scans tapes, or ``(None, None)``."""
    spec = loaded.profile.profiler
    if spec is None or not world.tapes:
        return None, None
    from drivers.sim.profiler import SimPoseStream, SimProfiler

    tapes = world.tapes[0] if len(world.tapes) == 1 else _Tapes(world.tapes)
    profiler = SimProfiler(
        robot,
        tapes,
        pose_from_xyzrpy(spec.T_tcp_sensor),
        rate_hz=spec.rate_hz,
        points_per_profile=spec.points,
        fov_mm=spec.line_mm,
        seed=seed,
    )
    return profiler, SimPoseStream(robot, spec.pose_rate_hz)


def camera_intrinsics(loaded: LoadedRecipe) -> tuple[np.ndarray, int, int]:
    """The sim camera's K, width and height: the profile's size and focal length, else the D435's."""
    from drivers.sim.render import default_intrinsics

    c = loaded.profile.camera
    K, w, h = default_intrinsics()
    if c.fx_px is None and (c.width, c.height) == (w, h):
        return K, w, h
    f = c.fx_px or K[0, 0] * c.width / w
    return intrinsics(f, f, (c.width - 1) / 2.0, (c.height - 1) / 2.0), c.width, c.height


def sim_drivers(world: SimWorld, loaded: LoadedRecipe, seed: int, time_scale: float = 0.0):
    """The sim robot and camera of a world (a printing cell's camera sees its bed); ``time_scale``: wall
    seconds a motion takes a simulated second (0: as fast as it computes)."""
    p = loaded.profile
    robot = SimRobot(world, (p.workspace.min, p.workspace.max), p.speeds.max_mm_s, time_scale=time_scale)
    if world.bed is not None:
        K, w, h = camera_intrinsics(loaded)
        robot.motion_listeners.append(world.extruder.motion)
        return robot, SimBedCamera(world, world.bed, K, w, h, seed=seed)
    if world.textile is not None or p.camera.mounting == "fixed":
        K, w, h = camera_intrinsics(loaded)
        fixed = pose_from_xyzrpy(p.camera.T_base_cam) if p.camera.mounting == "fixed" else None
        return robot, SimInspectionCamera(world, K, w, h, seed=seed, T_base_cam=fixed)
    return robot, SimCamera(world, seed=seed)


def sim_truth(world: SimWorld, loaded: LoadedRecipe, placements: list[Placement]) -> dict:
    """Each placed part's true pose against its planned pose; targets left empty or filled twice."""
    mats = {m.name: m for m in loaded.materials}
    parts = [world.scene.boxes[i] for i in world.parts() if i != world.attached]
    errors, yaws, double, missing = [], [], [], []
    planned_targets: list[tuple[str, list[float], str]] = [
        (p.material, p.planned, f"{p.task}:{p.target}") for p in placements
    ]
    for ti, task in enumerate(loaded.recipe.tasks):
        if task.kind == "pick_place" and task.targets is not None:
            done = {p.target for p in placements if p.task == ti}
            for k in range(len(task.targets)):
                if k not in done:
                    missing.append(f"{ti}:{k}")
    # each part lying in the footprint of a placement's target is the target's whose position it is nearest
    # in 3D, at any height: a part lying on a part makes its target doubled, wherever it came to rest
    targets = [(mats[material], pose_from_xyzrpy(planned), label) for material, planned, label in planned_targets]
    owned: list[list] = [[] for _ in targets]
    for b in parts:
        best, best_d = None, np.inf
        for k, (m, T, _) in enumerate(targets):
            if np.linalg.norm(b.T_base_box[:2, 3] - T[:2, 3]) >= m.width_mm / 2:
                continue
            d = float(np.linalg.norm(b.T_base_box[:3, 3] - T[:3, 3]))
            if d < best_d:
                best, best_d = k, d
        if best is not None:
            owned[best].append((best_d, b))
    for (_, T, label), near in zip(targets, owned, strict=True):
        if not near:
            missing.append(label)
            continue
        if len(near) > 1:
            double.append(label)
        d, b = min(near, key=lambda x: x[0])
        errors.append(d)
        yaws.append(float(axis_angle_difference_deg(yaw_deg(b.T_base_box), yaw_deg(T))))

    def stats(v):
        return (
            {"mean": round(float(np.mean(v)), 4), "max": round(float(np.max(v)), 4)}
            if v
            else {"mean": None, "max": None}
        )

    return {
        "placement_error_mm": stats(errors),
        "yaw_error_deg": stats(yaws),
        "double_placed": double,
        "missing": missing,
        "parts_scored": len(errors),
    }


def print_truth(bed: PrintBed, job) -> dict:
    """A print's map against the sim's truth over the observed cells (pre-existing material excluded from the
    print, so a leftover strand the map took for print is a false positive), the true mean line width, and
    how many crossings the map found within 1 mm of where the earlier line really is."""
    from vision.print_quality import confusion

    dmap = job.dmap
    truth = bed.truth_on_grid(dmap.grid.origin_mm, dmap.grid.cell_mm, dmap.grid.shape, dmap.T_base_bed) >= 0.5
    scored = dmap.observed()
    predicted = dmap.probability() > 0.5
    within = 0
    errors = []
    for c in job.crossings:
        if c.observed is None:
            continue
        true = _true_crossing(bed, c)
        if true is None:
            continue
        err = float(np.hypot(c.observed[0] - true[0], c.observed[1] - true[1]))
        errors.append(err)
        within += err <= 1.0
    after = None
    if job.corrected_at_move is not None:
        after = _placement_error(bed, job, job.corrected_at_move)
    return {
        "map": confusion(predicted, truth, scored),
        "after_correction_error_mm": after,
        "line_width_mm_mean": round(bed.mean_width_mm(), 4),
        "found_within_1mm": within,
        "crossing_error_mm": {"mean": round(float(np.mean(errors)), 4), "max": round(float(np.max(errors)), 4)}
        if errors
        else None,
    }


def _true_crossing(bed: PrintBed, c) -> tuple[float, float] | None:
    """Where an earlier bead really crosses the path through the planned crossing (bed frame): the nearest
    intersection of that path with a deposited bead that runs across it."""
    p = np.array(c.planned)
    u = np.array(c.direction)
    best = None
    for b in bed.beads:
        r, s = np.array(b.p0), np.array(b.p1)
        d = s - r
        L = float(np.linalg.norm(d))
        tw = intersect(p, u, r, d, min_cross=0.5 * L) if L >= 1e-9 else None  # parallel-ish: the path, a neighbour
        if tw is None:
            continue
        t, w = tw
        if -0.05 <= w <= 1.05 and abs(t) < 5.0 and (best is None or abs(t) < abs(best[0])):
            best = (t, p + t * u)
    return None if best is None else (float(best[1][0]), float(best[1][1]))


def _placement_error(bed: PrintBed, job, after_move: int) -> dict | None:
    """How far the beads laid after ``after_move`` are from the planned toolpath, on the real bed (mm)."""
    segs = [(a[:2], b[:2]) for line in job.polylines for a, b in itertools.pairwise(line)]
    errs = []
    for b in bed.beads:
        if b.move <= after_move:
            continue
        m = (np.array(b.p0) + np.array(b.p1)) / 2.0
        d = min(nearest_on_segment(m, p, q)[1] for p, q in segs)
        errs.append(d)
    if not errs:
        return None
    return {"mean": round(float(np.mean(errs)), 4), "max": round(float(np.max(errs)), 4), "beads": len(errs)}


def inspection_truth(world: SimWorld, loaded: LoadedRecipe, results: dict) -> dict:
    """Each inspection against the sim's truth: a tape's width, thickness and lateral offset per window and
    where its defects are; a preform's fibre angles on the elements ranked good."""
    out = {}
    tape_k = 0
    for i, task in enumerate(loaded.recipe.tasks):
        if task.kind != "inspect":
            continue
        if task.inspect == "tape":
            tape = world.tapes[tape_k] if tape_k < len(world.tapes) else None
            tape_k += 1
            if tape is not None and i in results:
                out[str(i)] = tape_truth(tape, task, results[i])
        elif i in results and world.textile is not None:
            out[str(i)] = fibre_truth(world.textile, results[i])
    return out


def tape_truth(tape, task, result: dict) -> dict:
    """Each window's width, thickness and lateral offset against the sim tape's over the same stretch (the
    true width and centre offset averaged over the profiles, the nominal thickness), and every injected
    defect: found when a defect of a matching kind was reported within 5 mm of its stretch."""
    windows, rec = result["windows"], result["recording"]
    werr, terr, lerr = [], [], []
    for w, sl in zip(windows, result["slices"], strict=True):
        if w["width_mm"] is None:
            continue
        with np.errstate(invalid="ignore"):
            c = np.nanmean(rec.points[sl], axis=1)  # each profile's mean point: where it crosses the tape
        c = c[np.all(np.isfinite(c), axis=1)]
        s, _ = tape.along(c[:, 0], c[:, 1])
        on = s[(s >= 0) & (s <= tape.length_mm)]
        werr.append(abs(w["width_mm"] - float(np.mean(tape.width_at(on)))))
        terr.append(abs(w["thickness_mm"] - task.thickness_mm))
        if w["lateral_offset_mm"] is not None:
            lerr.append(abs(w["lateral_offset_mm"] - float(np.mean(tape.centre_offset_at(on)))))
    reported = [d for w in windows for d in w["defects"]]
    like = {
        "gap": ("gap", "segmentation_failed"),
        "in_plane_buckle": ("in_plane_buckle",),
        "out_of_plane_buckle": ("out_of_plane_buckle",),
        "doubled": ("doubled", "out_of_plane_buckle"),
    }
    defects = []
    for d in tape.defect_truth():
        near = [
            float(np.hypot(r["x"] - d["x"], r["y"] - d["y"]))
            for r in reported
            if r["kind"] in like[d["kind"]] and r["x"] is not None and np.isfinite(r["x"])
        ]
        half = (d["s1_mm"] - d["s0_mm"]) / 2.0
        found = bool(near) and min(near) <= half + 5.0
        defects.append(
            {
                "kind": d["kind"],
                "x": round(d["x"], 2),
                "y": round(d["y"], 2),
                "found": found,
                "distance_mm": round(min(near), 2) if near else None,
            }
        )

    def worst(v):
        return round(float(max(v)) * 1000.0, 2) if v else None

    return {
        "windows_measured": len(werr),
        "width_error_um_max": worst(werr),
        "thickness_error_um_max": worst(terr),
        "lateral_error_um_max": worst(lerr),
        "defects": defects,
        "defects_found": sum(d["found"] for d in defects),
    }


def textile_part(task):
    """The draped part the sim lays for a fibre inspection, from the task's ``sim:`` and ``textile:``."""
    from drivers.sim.textile import TextilePart, TextileSpec

    s = task.sim
    spec = TextileSpec(
        weave=task.textile.weave, yarns_per_cm=task.textile.yarns_per_cm, angle_deg=s.angle_deg, shear_deg=s.shear_deg
    )
    return TextilePart(
        s.shape, pose_from_xyzrpy(s.pose), tuple(s.size_mm), spec, radius_mm=s.radius_mm, height_mm=s.height_mm
    )


def fibre_truth(textile, result, with_errors: bool = False) -> dict:
    """A fibre inspection against the sim's known orientation field, on the elements ranked good: how many
    show the true number of systems, and the error of each measured angle against the nearest true one
    (every error as ``errors`` too, ``with_errors``: the benchmark pools them over its cases)."""
    good = [r for r in result.results if r.rank == "good"]
    _, truth = textile.true_field(np.array([r.centre for r in good])) if good else (None, [])
    errors, right, scored = [], 0, 0
    for r, a in zip(good, truth, strict=True):
        a = a[np.isfinite(a)]
        if not len(a):
            continue  # the element's centre is off the part (its edge)
        scored += 1
        if r.n_systems != len(a):
            continue
        right += 1
        errors += [float(np.min(np.abs(axis_angle_difference_deg(m, a)))) for m in r.angles_deg]
    out = {
        "good": len(good),
        "scored": scored,
        "systems_right": right,
        "systems_right_fraction": round(right / scored, 4) if scored else None,
        "angle_error_deg": {
            "mean": round(float(np.mean(errors)), 4),
            "p95": round(float(np.percentile(errors, 95)), 4),
            "max": round(float(np.max(errors)), 4),
        }
        if errors
        else None,
    }
    if with_errors:
        out["errors"] = errors
    return out
