"""Random layouts of the simulated world and what the sim knows about them (ground truth).

Ground truth stays here, in the sim: the controller only ever sees frames. Tests and benchmarks use
:func:`visible_parts` to score detections against what a camera could really have seen.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.world.render import TOP_FACE, Render
from drivers.world.scene import Box, Chessboard, Scene, SceneError, material_color
from vision.camera import project
from vision.poses import (
    axis_angle_difference_deg,
    invert,
    pose_from_xyzrpy,
    transform_points,
    wrap_axis_angle_deg,
    yaw_deg,
)


def _footprint(x: float, y: float, yaw_deg: float, length: float, width: float, grow: float = 0.0):
    return ((float(x), float(y)), (float(length + 2 * grow), float(width + 2 * grow)), float(yaw_deg))


def _overlaps(a, b) -> bool:
    kind, _ = cv2.rotatedRectangleIntersection(a, b)
    return kind != cv2.INTERSECT_NONE


def random_pickup_scene(
    materials: Mapping[str, tuple[float, float, float]],
    n_parts: int,
    seed: int,
    area: tuple[float, float, float, float] = (-520.0, -290.0, 520.0, 290.0),
    stack_probability: float = 0.25,
    gap_mm: float = 20.0,
    table_z: float = 0.0,
    chessboard: Chessboard | None = None,
    names: list[str] | None = None,
    max_stack: int = 2,
    yaw_range_deg: float = 90.0,
) -> Scene:
    """Parts laid out at random on the pickup table, some stacked on others.

    ``materials`` maps a name to ``(length, width, thickness)`` mm. Parts on the table keep ``gap_mm``
    from each other; a stacked part lies within its support's top face, turned by up to 15 degrees.
    ``names`` fixes the material of each part in order (then ``n_parts`` is ignored); ``max_stack``
    is the most parts in one pile; parts on the table are turned by up to ``yaw_range_deg``. Parts
    that find no room are left out. The layout is the same for
    the same seed.
    """
    rng = np.random.default_rng(seed)
    piles = _Piles()
    sequence = list(names) if names is not None else None
    kinds = sorted(materials)
    for i in range(len(sequence) if sequence is not None else n_parts):
        name = sequence[i] if sequence is not None else kinds[int(rng.integers(len(kinds)))]
        # piles hold one material, as stock is delivered (a short module is never buried under long ones)
        stackable = [k for k in piles.tops if piles.level[k] < max_stack and piles.boxes[k].material == name]
        if stackable and rng.random() < stack_probability:
            if _stack_part(piles, rng, stackable, name, materials[name], f"part{i}", gap_mm):
                continue
        _lay_part(piles, rng, name, materials[name], f"part{i}", area, gap_mm, table_z, chessboard, yaw_range_deg)
    return Scene(boxes=piles.boxes, chessboard=chessboard, table_z=table_z, materials=dict(materials))


@dataclass
class _Piles:
    """A layout being built: the parts, and how they are piled."""

    boxes: list[Box] = field(default_factory=list)
    floor: list[tuple] = field(default_factory=list)  # footprints of parts on the table
    tops: list[int] = field(default_factory=list)  # indices of parts with nothing on them yet
    level: list[int] = field(default_factory=list)  # 1 for a part on the table, 2 on one part, ...
    pile: list[int] = field(default_factory=list)  # index into floor of the pile each part belongs to


def _stack_part(piles: _Piles, rng: np.random.Generator, stackable: list[int], name: str, size, label: str, gap_mm):
    """Put a part (``size`` (3,) mm) on one of the ``stackable`` parts at random; whether it found room there."""
    length, width, thick = size
    # on top of a part with nothing on it yet: turned by up to 8 degrees, its centre within
    # the middle of the support (so it rests stably), overhanging it where it is larger
    k = stackable[int(rng.integers(len(stackable)))]
    sup = piles.boxes[k]
    yaw_sup = yaw_deg(sup.T_base_box)
    local = rng.uniform(-1, 1, 2) * [0.2 * sup.size[0], 0.2 * sup.size[1]]
    c = transform_points(sup.T_base_box, [local[0], local[1], sup.size[2]])
    yaw = yaw_sup + rng.uniform(-8, 8)
    fp = _footprint(c[0], c[1], yaw, length, width, gap_mm / 2)
    # an overhang must not reach over the next pile
    if any(_overlaps(fp, other) for j, other in enumerate(piles.floor) if j != piles.pile[k]):
        return False
    T = pose_from_xyzrpy([c[0], c[1], c[2], 0, 0, yaw])
    piles.boxes.append(Box((length, width, thick), T, tinted_color(name, rng), name, label))
    piles.tops.remove(k)
    piles.tops.append(len(piles.boxes) - 1)
    piles.level.append(piles.level[k] + 1)
    piles.pile.append(piles.pile[k])
    return True


def _lay_part(piles: _Piles, rng, name: str, size, label: str, area, gap_mm, table_z, chessboard, yaw_range_deg):
    """Lay a part (``size`` (3,) mm) on the table at a random free place in ``area``, if 200 tries find one."""
    length, width, thick = size
    x0, y0, x1, y1 = area
    for _ in range(200):
        yaw = rng.uniform(-yaw_range_deg, yaw_range_deg)
        half = 0.5 * np.hypot(length, width)
        # the centre keeps the whole part in the area whatever its yaw (or sits mid-area if it can't)
        x = rng.uniform(x0 + half, x1 - half) if x1 - x0 > 2 * half else (x0 + x1) / 2
        y = rng.uniform(y0 + half, y1 - half) if y1 - y0 > 2 * half else (y0 + y1) / 2
        fp = _footprint(x, y, yaw, length, width, gap_mm / 2)
        if any(_overlaps(fp, other) for other in piles.floor):
            continue
        if chessboard is not None and _overlaps(fp, _board_footprint(chessboard, gap_mm / 2)):
            continue
        piles.floor.append(fp)
        piles.boxes.append(
            Box(
                (length, width, thick),
                pose_from_xyzrpy([x, y, table_z, 0, 0, yaw]),
                tinted_color(name, rng),
                name,
                label,
            )
        )
        piles.tops.append(len(piles.boxes) - 1)
        piles.level.append(1)
        piles.pile.append(len(piles.floor) - 1)
        return


def _board_footprint(board: Chessboard, grow: float):
    T, half = board.plate_box()
    return _footprint(T[0, 3], T[1, 3], yaw_deg(T), 2 * half[0], 2 * half[1], grow)


def tinted_color(name: str, rng: np.random.Generator) -> tuple[int, int, int]:
    """The material's colour with the batch-to-batch variation real boards have (+-6 %)."""
    c = np.asarray(material_color(name), float) * rng.uniform(0.94, 1.06)
    return tuple(int(v) for v in np.clip(np.rint(c), 0, 255))  # type: ignore[return-value]


@dataclass
class PartTruth:
    """What the sim knows about one part in one view."""

    index: int
    material: str | None
    center: np.ndarray  # top-face centre, base frame
    yaw_deg: float  # long axis, (-90, 90]
    visible_fraction: float  # share of its top face the camera sees (0..1)
    corners_in_view: bool  # all four top corners at least `margin_px` inside the image

    @property
    def fully_visible(self) -> bool:
        """Whole top face seen: nothing on it or in front of it, no corner at the image border."""
        return self.corners_in_view and self.visible_fraction >= 0.995


def visible_parts(scene: Scene, render: Render, samples: int = 24, margin_px: float = 5.0) -> list[PartTruth]:
    """Ground truth of every part for one rendered view, with how much of its top face is seen."""
    frame = render.frame
    h, w = render.object_id.shape
    T_cam_base = invert(frame.T_base_cam)
    out = []
    for i, box in enumerate(scene.boxes):
        L, W, H = box.size
        # sample the top face up to 2 pixels from its edges (a pixel there may show the neighbour)
        depth = max(float(transform_points(T_cam_base, box.top_center())[2]), 1.0)
        inset = 2.0 * depth / frame.K[0, 0]
        gx, gy = np.meshgrid(
            np.linspace(-L / 2 + inset, L / 2 - inset, samples),
            np.linspace(-W / 2 + inset, W / 2 - inset, max(4, samples // 2)),
        )
        local = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, H)], axis=1)
        uv, z = project(transform_points(T_cam_base @ box.T_base_box, local), frame.K)
        ui = np.rint(uv[:, 0])
        vi = np.rint(uv[:, 1])
        inside = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        seen = np.zeros(len(local), bool)
        ii = np.flatnonzero(inside)
        seen[ii] = (render.object_id[vi[ii].astype(int), ui[ii].astype(int)] == i) & (
            render.face[vi[ii].astype(int), ui[ii].astype(int)] == TOP_FACE
        )
        cuv, cz = project(transform_points(T_cam_base, box.top_corners()), frame.K)
        in_view = bool(
            np.all(cz > 0)
            and np.all(cuv[:, 0] >= margin_px)
            and np.all(cuv[:, 0] <= w - 1 - margin_px)
            and np.all(cuv[:, 1] >= margin_px)
            and np.all(cuv[:, 1] <= h - 1 - margin_px)
        )
        yaw = float(wrap_axis_angle_deg(yaw_deg(box.T_base_box)))
        out.append(PartTruth(i, box.material, box.top_center(), yaw, float(seen.mean()), in_view))
    return out


@dataclass
class DetectionScore:
    """Detections scored against the sim's truth of one view."""

    found: int  # fully visible parts that were detected
    fully_visible: int
    false_positives: int  # detections of no part, of the wrong material, or of a part twice
    centre_errors_mm: list[float]  # of the fully visible parts found (top-face centre, 3D)
    yaw_errors_deg: list[float]
    matched: dict[int, object]  # part index -> its detection


def score_detections(truth: list[PartTruth], detections, max_error_mm: float = 10.0) -> DetectionScore:
    """Match each detection (``center``, ``material``, ``yaw_deg``) to the nearest part of ``truth``."""
    matched: dict[int, object] = {}
    fp, cerr, yerr = 0, [], []
    for d in detections:
        best = min(truth, key=lambda p: float(np.linalg.norm(p.center[:2] - d.center[:2])))
        err = float(np.linalg.norm(best.center - d.center))
        if err > max_error_mm or best.material != d.material or best.index in matched:
            fp += 1
            continue
        matched[best.index] = d
        if best.fully_visible:
            cerr.append(err)
            yerr.append(float(axis_angle_difference_deg(best.yaw_deg, d.yaw_deg)))
    visible = [p.index for p in truth if p.fully_visible]
    return DetectionScore(sum(i in matched for i in visible), len(visible), fp, cerr, yerr, matched)


@dataclass
class ZoneStock:
    """What the sim lays out on one pickup zone: its area and height, and parts per material.

    Parts come in piles of one material, at most ``max_stack`` high, the piles laid out at random
    (turned by up to ``yaw_range_deg``), each part of a pile a little off the one below it. ``name`` is the
    zone's, for the messages.
    """

    area: tuple[float, float, float, float]
    z: float
    parts: Mapping[str, tuple[tuple[float, float, float], int]]  # material -> (size, count)
    max_stack: int = 4
    yaw_range_deg: float = 90.0
    name: str = ""

    def label(self, index: int) -> str:
        """How messages name the zone: by its name, or by its place in the list when it has none."""
        return f"pickup zone {self.name!r}" if self.name else f"pickup zone {index}"

    def check_fits(self, index: int = 0) -> None:
        """Raise :class:`~drivers.world.scene.SceneError` naming the zone when a material cannot lie in its area:
        longer or wider than the area along its sides (across them too when the parts may turn that far)."""
        x0, y0, x1, y1 = self.area
        dx, dy = x1 - x0, y1 - y0
        if dx <= 0 or dy <= 0:
            raise SceneError(f"{self.label(index)}: its area {list(self.area)} is empty (x_min, y_min, x_max, y_max)")
        for m, ((length, width, _), _n) in self.parts.items():
            straight = length <= dx and width <= dy
            turned = self.yaw_range_deg >= 90.0 and length <= dy and width <= dx
            if not (straight or turned):
                raise SceneError(
                    f"{self.label(index)}: a {m} ({length:g} x {width:g} mm) does not fit in its area "
                    f"{list(self.area)} ({dx:g} x {dy:g} mm)"
                )


def pickup_piles(zones: Sequence[ZoneStock], seed: int) -> list[Box]:
    """Every zone's parts in piles of one material laid out at random (seeded), named ``p000``, ``p001``...

    A material that cannot lie in its zone, or piles that find no room there, raise
    :class:`~drivers.world.scene.SceneError` naming the zone.
    """
    boxes: list[Box] = []
    k = 0
    for zi, zone in enumerate(zones):
        zone.check_fits(zi)
        rng = np.random.default_rng([seed, zi])
        piles: list[tuple[str, int]] = []
        for m, (_, n) in zone.parts.items():
            full, rest = divmod(n, zone.max_stack)
            piles += [(m, zone.max_stack)] * full + ([(m, rest)] if rest else [])
        order = rng.permutation(len(piles))
        piles = [piles[i] for i in order]
        materials = {m: size for m, (size, _) in zone.parts.items()}
        for _attempt in range(200):
            layout = random_pickup_scene(
                materials,
                len(piles),
                int(rng.integers(1 << 31)),
                area=zone.area,
                stack_probability=0.0,
                gap_mm=20.0,
                table_z=zone.z,
                names=[m for m, _ in piles],
                yaw_range_deg=zone.yaw_range_deg,
            )
            if len(layout.boxes) == len(piles):
                break
        else:
            raise SceneError(
                f"{zone.label(zi)}: no room for {len(piles)} piles of {', '.join(sorted(materials))} "
                f"in its area {list(zone.area)}"
            )
        for base, (m, height) in zip(layout.boxes, piles, strict=True):
            T = base.T_base_box
            yaw0 = yaw_deg(T)
            x0, y0, z = T[0, 3], T[1, 3], T[2, 3]
            for level in range(height):
                dx, dy = (0.0, 0.0) if level == 0 else rng.uniform(-12.0, 12.0, 2)
                dyaw = 0.0 if level == 0 else rng.uniform(-3.0, 3.0)
                pose = pose_from_xyzrpy([x0 + dx, y0 + dy, z, 0.0, 0.0, yaw0 + dyaw])
                boxes.append(Box(base.size, pose, tinted_color(m, rng), m, f"p{k:03d}"))
                k += 1
                z += base.size[2]
    return boxes
