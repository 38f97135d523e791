"""The simulated world: a table plane, rectangular boxes (materials) and a chessboard target.

Scene files are YAML::

    table: {z: 0.0, color: [92, 94, 100]}          # optional; the table top is the plane z = table.z
    materials:                                     # optional: sizes boxes can refer to by name
      cladding_long: {size: [300, 100, 20]}        # length, width, thickness in mm (other keys ignored)
    boxes:
      - {material: cladding_long, pose: [400, 0, 0, 0, 0, 30]}
      - {size: [200, 100, 20], pose: [600, 150, 0, 0, 0, -15], color: [181, 140, 98]}
    chessboard:                                    # optional
      pattern: [9, 6]                              # inner corners along x, along y
      square_mm: 25
      thickness_mm: 4                              # the plate; its top face is the printed face
      pose: [300, -300, 4, 0, 0, 0]                # pose of the first inner corner, on the printed face

A box's ``pose`` is the pose of the centre of its bottom face in the base frame, x along its length,
y along its width, z up through its thickness (so a box lying on the table has z = table.z). The
same file can be given to ``cell detect --materials`` since it holds a ``materials:`` block.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from vision.errors import CellError
from vision.poses import pose_from_xyzrpy, transform_points, yaw_deg


class SceneError(CellError):
    """A scene description is malformed; the message names the file and the entry."""


#: Colours (RGB) the sim gives materials that do not say their own.
PALETTE = [(196, 160, 112), (170, 120, 90), (210, 206, 190), (226, 196, 58), (120, 160, 190), (150, 180, 120)]


@dataclass
class Box:
    """A rectangular solid: size (length x, width y, thickness z) in mm, bottom-face-centre pose."""

    size: tuple[float, float, float]
    T_base_box: np.ndarray
    color: tuple[int, int, int]
    material: str | None = None
    name: str = ""

    @property
    def T_base_center(self) -> np.ndarray:
        """Pose of the box's geometric centre."""
        T = self.T_base_box.copy()
        T[:3, 3] = transform_points(self.T_base_box, [0.0, 0.0, self.size[2] / 2.0])
        return T

    @property
    def half_extents(self) -> np.ndarray:
        return np.asarray(self.size, dtype=float) / 2.0

    def top_corners(self) -> np.ndarray:
        """The four top-face corners (4, 3) in the base frame, counter-clockwise from (-L/2, -W/2)."""
        L, W, H = self.size
        local = np.array([[-L / 2, -W / 2, H], [L / 2, -W / 2, H], [L / 2, W / 2, H], [-L / 2, W / 2, H]])
        return transform_points(self.T_base_box, local)

    def footprint(self, grow_mm: float = 0.0):
        """The box's outline on the x-y plane as an OpenCV rotated rectangle, grown by ``grow_mm``."""
        L, W, _ = self.size
        T = self.T_base_box
        return ((float(T[0, 3]), float(T[1, 3])), (L + 2 * grow_mm, W + 2 * grow_mm), yaw_deg(T))

    def top_center(self) -> np.ndarray:
        """Centre of the top face in the base frame (3,)."""
        return transform_points(self.T_base_box, [0.0, 0.0, self.size[2]])


@dataclass
class Chessboard:
    """A printed chessboard on a flat plate.

    Board frame: origin at the first inner corner, x along the ``pattern[0]`` inner corners of a row,
    y along the ``pattern[1]`` rows, z out of the printed face. The square diagonally before the first
    inner corner (at board x, y = -square/2) is black. The printed squares span
    ``[-s, pattern[0] * s] x [-s, pattern[1] * s]``, with a white margin around them on the plate.
    The plate lies below the printed face: a board lying on the table has z = table z + thickness.
    """

    pattern: tuple[int, int]
    square_mm: float
    T_base_board: np.ndarray
    margin_mm: float = 25.0
    thickness_mm: float = 4.0

    def corners_board(self) -> np.ndarray:
        """Inner-corner positions (N, 3) in the board frame, in OpenCV's row-major order."""
        cols, rows = self.pattern
        j, i = np.mgrid[0:rows, 0:cols]
        return np.stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)], axis=1)

    def corners_base(self) -> np.ndarray:
        """Inner-corner positions (N, 3) in the base frame."""
        return transform_points(self.T_base_board, self.corners_board())

    def plate_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The plate as (T_base_center, half_extents): its top face is the printed face."""
        cols, rows = self.pattern
        s, m, t = self.square_mm, self.margin_mm, self.thickness_mm
        x0, x1 = -s - m, cols * s + m
        y0, y1 = -s - m, rows * s + m
        centre = transform_points(self.T_base_board, [(x0 + x1) / 2, (y0 + y1) / 2, -t / 2])
        T = self.T_base_board.copy()
        T[:3, 3] = centre
        return T, np.array([(x1 - x0) / 2, (y1 - y0) / 2, t / 2])


@dataclass
class Scene:
    """A table plane at ``table_z`` with boxes and an optional chessboard."""

    boxes: list[Box] = field(default_factory=list)
    chessboard: Chessboard | None = None
    table_z: float = 0.0
    table_color: tuple[int, int, int] = (92, 94, 100)
    materials: dict[str, tuple[float, float, float]] = field(default_factory=dict)


def material_color(name: str | None) -> tuple[int, int, int]:
    """A stable colour for a material name."""
    if not name:
        return PALETTE[0]
    return PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def _vector(value: object, n: int, where: str, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != n:
        raise SceneError(f"{where}: expected a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: expected numbers, got {value!r}") from None
    if not all(np.isfinite(out)):
        raise SceneError(f"{where}: values must be finite, got {value!r}")
    if positive and min(out) <= 0:
        raise SceneError(f"{where}: values must be > 0, got {value!r}")
    return out


def _color(value: object, where: str) -> tuple[int, int, int]:
    c = _vector(value, 3, where)
    if min(c) < 0 or max(c) > 255:
        raise SceneError(f"{where}: colour components must be in 0..255, got {value!r}")
    return tuple(round(v) for v in c)  # type: ignore[return-value]


def scene_from_dict(data: object, source: str = "scene") -> Scene:
    """Build a :class:`Scene` from parsed YAML; every problem raises :class:`SceneError` naming it."""
    if not isinstance(data, dict):
        raise SceneError(f"{source}: a scene is a mapping with boxes:, table:, chessboard:, materials:")
    unknown = set(data) - {"boxes", "chessboard", "table", "materials"}
    if unknown:
        raise SceneError(f"{source}: unknown key(s) {sorted(unknown)} (allowed: boxes, chessboard, table, materials)")
    table = data.get("table") or {}
    if not isinstance(table, dict):
        raise SceneError(f"{source}: table: expected a mapping like {{z: 0, color: [r, g, b]}}")
    table_z = float(_vector([table.get("z", 0.0)], 1, f"{source}: table.z")[0])
    table_color = _color(table.get("color", (92, 94, 100)), f"{source}: table.color")

    materials: dict[str, tuple[float, float, float]] = {}
    for name, spec in (data.get("materials") or {}).items():
        if not isinstance(spec, dict) or "size" not in spec:
            raise SceneError(f"{source}: materials.{name}: expected a mapping with size: [length, width, thickness]")
        materials[str(name)] = _vector(spec["size"], 3, f"{source}: materials.{name}.size", positive=True)  # type: ignore[assignment]

    boxes: list[Box] = []
    raw_boxes = data.get("boxes") or []
    if not isinstance(raw_boxes, list):
        raise SceneError(f"{source}: boxes: expected a list")
    for i, b in enumerate(raw_boxes):
        where = f"{source}: boxes[{i}]"
        if not isinstance(b, dict):
            raise SceneError(f"{where}: expected a mapping with pose: and size: or material:")
        extra = set(b) - {"size", "material", "pose", "color", "name"}
        if extra:
            raise SceneError(f"{where}: unknown key(s) {sorted(extra)}")
        material = b.get("material")
        if "size" in b:
            size = _vector(b["size"], 3, f"{where}.size", positive=True)
        elif material is not None:
            if material not in materials:
                raise SceneError(f"{where}.material: {material!r} is not in materials: ({sorted(materials) or 'none'})")
            size = materials[material]
        else:
            raise SceneError(f"{where}: needs size: [length, width, thickness] or material: NAME")
        if "pose" not in b:
            raise SceneError(f"{where}: needs pose: [x, y, z, roll, pitch, yaw]")
        pose = pose_from_xyzrpy(_vector(b["pose"], 6, f"{where}.pose"))
        color = _color(b["color"], f"{where}.color") if "color" in b else material_color(material)
        boxes.append(
            Box(size=size, T_base_box=pose, color=color, material=material, name=str(b.get("name", f"box{i}")))
        )  # type: ignore[arg-type]

    board = None
    if data.get("chessboard") is not None:
        cb = data["chessboard"]
        where = f"{source}: chessboard"
        if not isinstance(cb, dict):
            raise SceneError(f"{where}: expected a mapping with pattern:, square_mm:, pose:")
        extra = set(cb) - {"pattern", "square_mm", "pose", "margin_mm", "thickness_mm"}
        if extra:
            raise SceneError(f"{where}: unknown key(s) {sorted(extra)}")
        for key in ("pattern", "square_mm", "pose"):
            if key not in cb:
                raise SceneError(f"{where}: needs {key}:")
        pattern = _vector(cb["pattern"], 2, f"{where}.pattern", positive=True)
        if any(p != int(p) or p < 3 for p in pattern):
            raise SceneError(f"{where}.pattern: inner corners must be integers >= 3, got {cb['pattern']!r}")
        board = Chessboard(
            pattern=(int(pattern[0]), int(pattern[1])),
            square_mm=_vector([cb["square_mm"]], 1, f"{where}.square_mm", positive=True)[0],
            T_base_board=pose_from_xyzrpy(_vector(cb["pose"], 6, f"{where}.pose")),
            margin_mm=_vector([cb.get("margin_mm", 25.0)], 1, f"{where}.margin_mm", positive=True)[0],
            thickness_mm=_vector([cb.get("thickness_mm", 4.0)], 1, f"{where}.thickness_mm", positive=True)[0],
        )
    return Scene(boxes=boxes, chessboard=board, table_z=table_z, table_color=table_color, materials=materials)


def load_scene(path: str | Path) -> Scene:
    """Read a scene YAML file (see the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene ({exc.strerror or exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML ({exc})") from None
    return scene_from_dict(data, str(path))
