"""The simulated cameras: render the world from the camera's real pose (on the flange, or fixed).

:class:`SimCamera` sees the scene (parts, chessboard); :class:`SimInspectionCamera` an inspection cell's
draped parts; :class:`SimBedCamera` a printing cell's bed and what was deposited on it; :class:`SimCellCamera`,
in a cell that does several kinds of task, all of them at once, composited by depth.

The frame it returns has ``T_base_cam`` left as identity, as a real camera would: the controller fills
it in from the robot pose and its own calibration, which may be wrong; the sim renders from the truth.
The noise-free view is kept while nothing in view moves, so repeated captures (verification averages three)
only draw new noise. Each has the :class:`~drivers.protocols.Camera` protocol's ``name``, ``serial``, ``K``,
``width`` and ``height`` from the start, and the lifecycle of :mod:`drivers.lifecycle`; a capture takes 1/30 s
of the world's clock.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from drivers.lifecycle import Lifecycle
from drivers.world.bed import PrintBed
from drivers.world.render import NO_HIT, TOP_FACE, CleanView, DepthNoise, Renderer, default_intrinsics
from drivers.world.scene import Scene
from drivers.world.world import SimWorld
from vision.camera import project, project_from_base
from vision.frame import Frame
from vision.poses import invert, transform_points

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def box_corners(boxes) -> np.ndarray:
    """The eight corners (n, 8, 3) of each of the scene's ``boxes`` in the base frame, as
    :meth:`Renderer.box_corners` gives them one box at a time."""
    T = np.stack([b.T_base_box for b in boxes])  # bottom-face centre poses (n, 4, 4)
    size = np.array([b.size for b in boxes], float)
    local = _SIGNS[None, :, :] * (size[:, None, :] / 2.0)
    local[..., 2] += size[:, None, 2] / 2.0  # from the box's centre to its bottom-face centre's frame
    return np.einsum("nij,nkj->nki", T[:, :3, :3], local) + T[:, None, :3, 3]


def boxes_in_view(scene: Scene, K: np.ndarray, width: int, height: int, T_base_cam: np.ndarray) -> np.ndarray:
    """Which of the scene's boxes (bool (n,)) a camera at ``T_base_cam`` may see: those whose corners' image
    bounds meet the image, and those reaching behind the camera."""
    if not scene.boxes:
        return np.zeros(0, bool)
    T_cam_base = invert(T_base_cam)
    uv, z = project(transform_points(T_cam_base, box_corners(scene.boxes).reshape(-1, 3)), K)
    u, v, z = uv[:, 0].reshape(-1, 8), uv[:, 1].reshape(-1, 8), z.reshape(-1, 8)
    front = (z > 1.0).all(axis=1)
    return ~front | ((u.max(axis=1) >= 0) & (u.min(axis=1) < width) & (v.max(axis=1) >= 0) & (v.min(axis=1) < height))


def missed_detection(world: SimWorld, scene: Scene, seen: np.ndarray) -> tuple[Scene, bool]:
    """The ``missed_detection`` fault on a capture whose boxes in view are ``seen``: while it is pending for the
    part being worked on and a part is in view, the capture sees no parts (fixtures and the chessboard stay), and
    it counts one of the fault's COUNT captures. Returns the scene to render and whether the parts were hidden."""
    fault = world.faults.pending("missed_detection", world.part_number)
    parts_seen = any(s and not b.name.startswith("fixture") for b, s in zip(scene.boxes, seen, strict=True))
    if fault is None or not parts_seen:
        return scene, False
    fault.value -= 1
    fault.fired = fault.value <= 0
    fixtures = [b for b in scene.boxes if b.name.startswith("fixture")]
    return Scene(boxes=fixtures, chessboard=scene.chessboard, table_z=scene.table_z), True


class SimCamera(Lifecycle):
    """The sim camera of a pick-and-place cell: the scene (parts, chessboard) at the D435's 1280x720 colour
    intrinsics, from the camera's real pose on the flange."""

    name = "sim-camera"
    serial = "SIM-D435-0001"
    device_kind = "camera"

    def __init__(
        self, world: SimWorld, seed: int = 0, noise: DepthNoise | None = None, mount: str | None = None
    ) -> None:
        self.world = world
        self.seed = seed
        self.mount = mount  # None: the world's first camera (T_flange_cam); else one of its cam_mounts
        self.noise = noise
        self.K, self.width, self.height = default_intrinsics()
        self.captures = 0
        self._cache: tuple | None = None

    def _in_view(self, scene: Scene, T_base_cam: np.ndarray) -> bytes:
        """What of the world the camera can see, as a key: the poses of the boxes in its view."""
        seen = boxes_in_view(scene, self.K, self.width, self.height, T_base_cam)
        return b"".join(b.T_base_box.tobytes() for b, vis in zip(scene.boxes, seen, strict=True) if vis)

    def capture(self) -> Frame:
        self._require()
        w = self.world
        self.captures += 1
        T_base_cam = w.T_base_cam(self.mount)
        seen = boxes_in_view(w.scene, self.K, self.width, self.height, T_base_cam)
        scene, hidden = missed_detection(w, w.scene, seen)
        key = (hidden, T_base_cam.tobytes(), self._in_view(scene, T_base_cam))
        if self._cache is None or self._cache[0] != key:
            renderer = Renderer(scene)
            self._cache = (key, renderer, renderer.render_clean(T_base_cam))
        _, renderer, clean = self._cache
        render = renderer.apply_noise(
            clean, self.noise, seed=self.seed * 1_000_003 + self.captures, timestamp=w.clock_s
        )
        w.clock_s += 1.0 / 30.0
        f = render.frame
        return as_captured(f, self.serial, self.captures)


class SimInspectionCamera(Lifecycle):
    """The sim camera of an inspection cell: the draped parts (:mod:`drivers.world.textile`) rendered with their
    textiles when one is in view, else the cell as :class:`SimCamera` renders it (the chessboard, for the
    hand-eye calibration), both at the profile's intrinsics. Eye-in-hand, it renders from the camera's real
    pose on the flange; a fixed camera (``T_base_cam``) from where it stands."""

    name = "sim-inspection-camera"
    serial = "SIM-D435-0002"
    device_kind = "camera"

    def __init__(
        self,
        world: SimWorld,
        K: np.ndarray,
        width: int,
        height: int,
        seed: int = 0,
        T_base_cam: np.ndarray | None = None,
        noise: DepthNoise | None = None,
        mount: str | None = None,
    ) -> None:
        self.world, self.K, self.width, self.height = world, np.asarray(K, float), int(width), int(height)
        self.seed = seed
        self.fixed = None if T_base_cam is None else np.asarray(T_base_cam, float)
        self.noise = noise
        self.captures = 0
        self.mount = mount  # None: the world's first camera (T_flange_cam); else one of its cam_mounts

    def _sees_a_part(self, T_base_cam: np.ndarray) -> bool:
        return textile_in_view(self.world, self.K, self.width, self.height, T_base_cam)

    def capture(self) -> Frame:
        self._require()
        w = self.world
        self.captures += 1
        T_base_cam = self.fixed if self.fixed is not None else w.T_base_cam(self.mount)
        seed = self.seed * 1_000_003 + self.captures
        if self._sees_a_part(T_base_cam):
            f = w.textile.render(
                T_base_cam, self.K, self.width, self.height, noise=self.noise, rng=seed, timestamp=w.clock_s
            )
        else:
            f = (
                Renderer(w.scene)
                .render(T_base_cam, self.K, self.width, self.height, noise=self.noise, seed=seed, timestamp=w.clock_s)
                .frame
            )
        w.clock_s += 1.0 / 30.0
        return as_captured(f, self.serial, self.captures)


def textile_in_view(world: SimWorld, K: np.ndarray, width: int, height: int, T_base_cam: np.ndarray) -> bool:
    """Whether a camera at ``T_base_cam`` sees the centre of one of the world's draped parts."""
    parts = getattr(world.textile, "parts", [])
    if not parts:
        return False
    centres = np.array([p.T_base_part[:3, 3] for p in parts])
    uv, z = project(transform_points(invert(T_base_cam), centres), K)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return bool(np.any(inside))


def as_captured(f: Frame, serial: str, number: int) -> Frame:
    """A rendered frame as a camera hands it over: ``T_base_cam`` left as identity (the controller fills it
    in from the robot pose and its own calibration), with the camera's serial and frame counter."""
    return Frame(
        depth_mm=f.depth_mm,
        color=f.color,
        K=f.K,
        T_base_cam=np.eye(4),
        timestamp=f.timestamp,
        serial=serial,
        frame_number=number,
    )


class SimBedCamera(Lifecycle):
    """The eye-in-hand colour camera of a printing cell, seeing the bed (and the chessboard when in view).

    The bed and its deposit are drawn by :meth:`PrintBed.render`; where the chessboard is in view (for
    calibration) the frame comes from the scene renderer instead, with the bed's plane as its table.
    """

    name = "sim-bed-camera"
    serial = "SIM-PRINT-CAM-0001"
    device_kind = "camera"

    def __init__(
        self,
        world: SimWorld,
        bed: PrintBed,
        K: np.ndarray,
        width: int,
        height: int,
        seed: int = 0,
        mount: str | None = None,
    ) -> None:
        self.world, self.bed = world, bed
        self.K, self.width, self.height = np.asarray(K, float), int(width), int(height)
        self.seed = seed
        self.captures = 0
        self.mount = mount  # None: the world's first camera (T_flange_cam); else one of its cam_mounts

    def _sees_chessboard(self, T_base_cam: np.ndarray) -> bool:
        board = self.world.scene.chessboard
        if board is None:
            return False
        cols, rows = board.pattern
        corners = np.array([[0, 0, 0], [cols - 1, 0, 0], [0, rows - 1, 0], [cols - 1, rows - 1, 0]], float)
        p = (board.T_base_board @ np.column_stack([corners * board.square_mm, np.ones(4)]).T).T[:, :3]
        uv, z = project_from_base(p, self.K, T_base_cam)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return bool(np.all(z > 0) and np.any(inside))

    def capture(self) -> Frame:
        self._require()
        self.captures += 1
        T = self.world.T_base_cam(self.mount)
        rng = np.random.default_rng([self.seed, self.captures])
        if self._sees_chessboard(T):
            r = Renderer(self.world.scene).render(
                T, K=self.K, width=self.width, height=self.height, seed=self.seed * 7919 + self.captures
            )
            color, depth = r.frame.color, r.frame.depth_mm
        else:
            color, depth = self.bed.render(self.K, T, self.width, self.height, rng)
        self.world.clock_s += 1.0 / 30.0
        return Frame(
            depth_mm=depth,
            color=color,
            K=self.K,
            T_base_cam=np.eye(4),
            timestamp=self.world.clock_s,
            serial=self.serial,
            frame_number=self.captures,
        )


#: Object id of the pixels where a :class:`SimCellCamera` sees the print bed (the scene's are box indices,
#: the chessboard, ``TABLE_ID`` and ``NO_HIT``).
BED_ID = -3


@dataclasses.dataclass
class BedView:
    """Where a camera sees the print bed: ``mask`` (H, W) the pixels whose ray meets the bed's rectangle on its
    top side, ``depth_mm`` the depth of the bed's plane there (0 elsewhere)."""

    mask: np.ndarray
    depth_mm: np.ndarray


def bed_in_view(bed: PrintBed, K: np.ndarray, width: int, height: int, T_base_cam: np.ndarray) -> BedView | None:
    """The pixels of a camera at ``T_base_cam`` that see the bed (where it really is: shifted, if it was) and the
    depth of its plane there; None when the camera sees none of it (or is not above its surface)."""
    T_cam_bed = invert(np.asarray(T_base_cam, float)) @ bed.T_base_bed_actual()
    R, p0 = T_cam_bed[:3, :3], T_cam_bed[:3, 3]
    n = R[:, 2]
    if float(n @ -p0) <= 0.0:  # the camera is below the bed's surface, or in its plane
        return None
    u = ((np.arange(width) - K[0, 2]) / K[0, 0])[None, :]
    v = ((np.arange(height) - K[1, 2]) / K[1, 1])[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (n @ p0) / (n[0] * u + n[1] * v + n[2])
        # the hit's bed coordinates: R^T (z (u, v, 1) - p0)
        bx = z * (R[0, 0] * u + R[1, 0] * v + R[2, 0]) - R[:, 0] @ p0
        by = z * (R[0, 1] * u + R[1, 1] * v + R[2, 1]) - R[:, 1] @ p0
        w_bed, h_bed = bed.size_mm
        mask = np.isfinite(z) & (z > 0) & (bx >= 0) & (bx <= w_bed) & (by >= 0) & (by <= h_bed)
    if not mask.any():
        return None
    return BedView(mask, np.where(mask, z, 0.0).astype(np.float32))


class SimCellCamera(Lifecycle):
    """The sim camera of a cell that does several kinds of task (picks, prints, inspects): one RGB-D camera at
    the profile's intrinsics that renders whatever is in view, composited by depth, nearest first:

    - the scene's parts, fixtures and chessboard, ray cast with the D435's depth noise as :class:`SimCamera`
      renders them (a view that sees nothing else is exactly :class:`SimCamera`'s frame, at its intrinsics);
    - the print bed and what was deposited on it, its colour as :class:`SimBedCamera` draws it
      (:meth:`PrintBed.render`), its depth the bed's plane (with the same depth noise): where the bed and a
      surface of the scene lie within :attr:`BED_TOLERANCE_MM` (a base plate under it), the bed is seen;
    - the draped parts of the fibre inspections, as :class:`SimInspectionCamera` renders them, when one is in
      view.

    Only what the bed does not hide is ray cast (the pixels around it, and over it what rises above its surface):
    a print's frames, all bed, cost the bed's drawing alone. The ``missed_detection`` fault hides the parts as
    :class:`SimCamera` does. Eye-in-hand, it renders from the camera's real pose on the flange; a fixed camera
    (``T_base_cam``) from where it stands.
    """

    name = "sim-cell-camera"
    serial = "SIM-D435-0003"
    device_kind = "camera"

    #: Where the bed's plane and a surface of the scene are this close along a ray (mm), the bed is seen.
    BED_TOLERANCE_MM = 0.5
    #: The tiles (rows, columns of pixels) the scene is ray cast in where the bed is in view, and the margin
    #: each window is cast with (for the lens blur and the edges the renderer smooths).
    TILE_PX = (48, 64)
    MARGIN_PX = 4

    def __init__(
        self,
        world: SimWorld,
        K: np.ndarray,
        width: int,
        height: int,
        seed: int = 0,
        T_base_cam: np.ndarray | None = None,
        noise: DepthNoise | None = None,
        mount: str | None = None,
    ) -> None:
        self.world, self.K, self.width, self.height = world, np.asarray(K, float), int(width), int(height)
        self.seed = seed
        self.fixed = None if T_base_cam is None else np.asarray(T_base_cam, float)
        self.noise = noise
        self.captures = 0
        self.mount = mount  # None: the world's first camera (T_flange_cam); else one of its cam_mounts
        self._noise_renderer = Renderer(Scene())  # only its apply_noise is used
        self._cache: tuple | None = None  # (key, the scene's depth, colour, ids and faces over the image)

    def capture(self) -> Frame:
        self._require()
        w = self.world
        self.captures += 1
        T = self.fixed if self.fixed is not None else w.T_base_cam(self.mount)
        noise = self.noise if self.noise is not None else DepthNoise()
        seen = boxes_in_view(w.scene, self.K, self.width, self.height, T)
        scene, hidden = missed_detection(w, w.scene, seen)
        bed = None if w.bed is None else bed_in_view(w.bed, self.K, self.width, self.height, T)
        view = self._scene_view(scene, hidden, T, bed, noise)
        on_bed = np.zeros((self.height, self.width), bool)
        if bed is not None:
            d = view.depth_mm
            on_bed = bed.mask & ((d <= 0) | (bed.depth_mm <= d + self.BED_TOLERANCE_MM))
            view.depth_mm[on_bed] = bed.depth_mm[on_bed]
            view.object_id[on_bed] = BED_ID
            view.face[on_bed] = TOP_FACE
        if w.textile is not None and textile_in_view(w, self.K, self.width, self.height, T):
            tex = w.textile.render_clean(T, self.K, self.width, self.height, blur_px=noise.optical_blur_px)
            d = view.depth_mm
            nearer = (tex.object_id >= 0) & (tex.depth_mm > 0) & ((d <= 0) | (tex.depth_mm < d))
            view.depth_mm[nearer] = tex.depth_mm[nearer]
            view.rgb[nearer] = tex.rgb[nearer]
            view.object_id[nearer] = tex.object_id[nearer]
            on_bed &= ~nearer
        unblurred = dataclasses.replace(noise, optical_blur_px=0.0)  # the colour is blurred already
        seed = self.seed * 1_000_003 + self.captures
        f = self._noise_renderer.apply_noise(view, unblurred, seed=seed, timestamp=w.clock_s).frame
        if on_bed.any():
            rng = np.random.default_rng([self.seed, self.captures])  # as SimBedCamera draws its noise
            color, _ = w.bed.render(self.K, T, self.width, self.height, rng)
            f.color[on_bed] = color[on_bed]
        w.clock_s += 1.0 / 30.0
        return as_captured(f, self.serial, self.captures)

    def _windows(self, scene: Scene, T: np.ndarray, bed: BedView | None) -> tuple[tuple[int, int, int, int], ...]:
        """The image windows (rows r0:r1, columns c0:c1) the scene must be ray cast in: the whole image, or with the
        bed in view the tiles (:attr:`TILE_PX`, a row's neighbours merged) holding what the bed does not hide: the
        pixels off it, and where a box or the chessboard rises above its surface. None at all when the bed hides
        everything."""
        h, w = self.height, self.width
        if bed is None:
            return ((0, h, 0, w),)
        need = ~bed.mask
        T_bed_base = invert(self.world.bed.T_base_bed_actual())
        solids = [Renderer.box_corners(b) for b in scene.boxes]
        if scene.chessboard is not None:
            T_c, half = scene.chessboard.plate_box()
            signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
            solids.append(transform_points(T_c, signs * half))
        T_cam_base = invert(T)
        for corners in solids:
            if transform_points(T_bed_base, corners)[:, 2].max() <= self.BED_TOLERANCE_MM:
                continue  # on or below the bed's surface: the bed hides it where it is seen
            uv, z = project(transform_points(T_cam_base, corners), self.K)
            if np.all(z <= 1.0):
                continue
            if np.any(z <= 1.0):
                return ((0, h, 0, w),)
            c0, r0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 2, 0, [w, h])
            c1, r1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 3, 0, [w, h])
            need[r0:r1, c0:c1] = True
        th, tw = self.TILE_PX
        rows, cols = -(-h // th), -(-w // tw)
        padded = np.zeros((rows * th, cols * tw), bool)
        padded[:h, :w] = need
        tiles = padded.reshape(rows, th, cols, tw).any(axis=(1, 3))
        if tiles.all():
            return ((0, h, 0, w),)
        out = []
        for i in range(rows):
            j = 0
            while j < cols:
                if not tiles[i, j]:
                    j += 1
                    continue
                k = j
                while k + 1 < cols and tiles[i, k + 1]:
                    k += 1
                out.append((i * th, min((i + 1) * th, h), j * tw, min((k + 1) * tw, w)))
                j = k + 1
        return tuple(out)

    def _scene_view(
        self, scene: Scene, hidden: bool, T: np.ndarray, bed: BedView | None, noise: DepthNoise
    ) -> CleanView:
        """The scene's noise-free view over the whole image, its colour blurred by the lens: ray cast in the windows
        the bed leaves (:meth:`_windows`; kept while nothing in them moves), nothing elsewhere. Each window is cast
        with a margin, so the edges the renderer smooths are found across the windows' borders too."""
        h, w = self.height, self.width
        windows = self._windows(scene, T, bed)
        seen = boxes_in_view(scene, self.K, w, h, T)
        boxes = b"".join(b.T_base_box.tobytes() for b, vis in zip(scene.boxes, seen, strict=True) if vis)
        key = (hidden, T.tobytes(), boxes, windows, noise.optical_blur_px)
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self._cast(scene, T, windows, noise))
        depth, rgb, obj, face = (a.copy() for a in self._cache[1])
        return CleanView(depth_mm=depth, rgb=rgb, object_id=obj, face=face, K=self.K, T_base_cam=np.asarray(T, float))

    def _cast(
        self, scene: Scene, T: np.ndarray, windows: tuple[tuple[int, int, int, int], ...], noise: DepthNoise
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Depth, colour (blurred by the lens), object ids and faces of the scene over the whole image, cast in
        ``windows`` (each a camera of its own: the principal point moved to its corner), empty elsewhere."""
        h, w = self.height, self.width
        depth = np.zeros((h, w), np.float32)
        rgb = np.zeros((h, w, 3), np.float32)
        obj = np.full((h, w), NO_HIT, np.int16)
        face = np.zeros((h, w), np.int8)
        renderer = Renderer(scene)
        m = 0 if windows == ((0, h, 0, w),) else self.MARGIN_PX
        for r0, r1, c0, c1 in windows:
            a0, a1, b0, b1 = max(r0 - m, 0), min(r1 + m, h), max(c0 - m, 0), min(c1 + m, w)
            K = self.K.copy()
            K[0, 2] -= b0
            K[1, 2] -= a0
            clean = renderer.render_clean(T, K, b1 - b0, a1 - a0)
            colour = clean.rgb
            if noise.optical_blur_px > 0:
                colour = cv2.GaussianBlur(clean.rgb, (0, 0), noise.optical_blur_px)
            inner = (slice(r0 - a0, r1 - a0), slice(c0 - b0, c1 - b0))
            depth[r0:r1, c0:c1] = clean.depth_mm[inner]
            rgb[r0:r1, c0:c1] = colour[inner]
            obj[r0:r1, c0:c1] = clean.object_id[inner]
            face[r0:r1, c0:c1] = clean.face[inner]
        return depth, rgb, obj, face
