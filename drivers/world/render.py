"""The renderer of what an eye-in-hand D435 sees: depth aligned to colour, and colour.

:class:`Renderer` (what the sim uses) rasterises the scene face by face (:mod:`drivers.world.raster`):
exact plane depth at every pixel centre, and colour blended by each face's exact coverage of the pixels its
edges cross; the table and the chessboard are kept per camera pose. :class:`RayCastRenderer`, the reference
it is checked against, casts every pixel's ray from the camera centre against the table plane and each box
(slab test in the box's own frame, only for the pixels of the box's projected silhouette, nearest boxes
first), its colour supersampled with nine samples in a rotated grid at silhouette and face edges and over
the chessboard. In both, colour is a Lambertian shade of each surface's albedo (the chessboard's printed
squares are a texture on the plate's top face), so edges fall at their true sub-pixel places as on a real
sensor.

The depth noise model (:class:`DepthNoise`) follows the D435's stereo geometry:

- Gaussian depth noise with standard deviation ``0.08 * z**2 / (430 px * 50 mm)`` (0.75 mm at
  450 mm, 3.7 mm at 1 m);
- the stereo shadow: background pixels that the right imager cannot see, because a nearer surface
  hides them, get no depth (a band on the left of every raised object, as wide as the disparity
  step ``f * B * (1/z_near - 1/z_far)``);
- a band one pixel wide along every depth discontinuity where pixels are dropped or "fly" to a
  depth between the two sides;
- about 1 % random dropouts; depth quantised to the depth unit (1 mm).

Colour is blurred by the lens (Gaussian, 0.7 px) and gets Gaussian noise per channel.
Every random draw comes from one seeded generator (the image-wide ones from OpenCV's, seeded from it).
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.world import raster
from drivers.world.scene import Scene
from vision.camera import D435_BASELINE_MM, D435_COLOR_1280x720, intrinsics, project, rays_for_pixels
from vision.frame import Frame
from vision.poses import invert, transform_points

TABLE_ID = -1
NO_HIT = -2
#: Face codes: 0 -x, 1 +x, 2 -y, 3 +y, 4 -z, 5 +z (box frame); the table is 5.
TOP_FACE = 5

_LIGHT = np.array([0.25, 0.35, 1.0]) / np.linalg.norm([0.25, 0.35, 1.0])
_AMBIENT, _DIFFUSE = 0.35, 0.65
_BOARD_BLACK = np.array([22.0, 22.0, 24.0])
_BOARD_WHITE = np.array([236.0, 236.0, 232.0])
_BOARD_SIDE = np.array([200.0, 200.0, 200.0])


_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="render")


@functools.lru_cache(maxsize=4)
def _pixel_grid(K_bytes: bytes, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres (H*W, 2) in row-major order and their camera-frame rays (z = 1), per camera."""
    K = np.frombuffer(K_bytes, dtype=float).reshape(3, 3)
    vv, uu = np.mgrid[0:height, 0:width]
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(float)
    rays = rays_for_pixels(K, uv)
    uv.flags.writeable = False
    rays.flags.writeable = False
    return uv, rays


def _silhouette_pixels(cuv: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Row-major indices of the pixels inside the convex hull of projected points (grown by a pixel)."""
    gh, gw = grid
    u0, v0 = np.floor(cuv.min(axis=0)).astype(int) - 2
    u1, v1 = np.ceil(cuv.max(axis=0)).astype(int) + 2
    c0, c1 = max(0, u0), min(gw - 1, u1)
    r0, r1 = max(0, v0), min(gh - 1, v1)
    if c1 < c0 or r1 < r0:
        return np.empty(0, dtype=np.int64)
    if (u1 - u0) * (v1 - v0) > 16 * gh * gw:  # very near the camera: the hull is not worth drawing
        return (np.arange(r0, r1 + 1)[:, None] * gw + np.arange(c0, c1 + 1)[None, :]).ravel()
    hull = cv2.convexHull(np.round((cuv - [c0, r0]) * 16).astype(np.int32))
    mask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    rr, cc = np.nonzero(mask)
    return (rr + r0) * gw + (cc + c0)


def default_intrinsics() -> tuple[np.ndarray, int, int]:
    """The D435 colour camera at 1280x720: ``(K, width, height)``."""
    c = D435_COLOR_1280x720
    return intrinsics(c["fx"], c["fy"], c["cx"], c["cy"]), int(c["width"]), int(c["height"])


def sim_intrinsics(width: int | None = None, height: int | None = None, fx: float | None = None):
    """The sim camera's ``(K, width, height)``: the D435's colour camera at 1280x720, or at another size its
    field of view (or the focal length ``fx``, px), square pixels, the principal point at the image centre
    (``(w - 1) / 2``, ``(h - 1) / 2``: pixel centres are at integers)."""
    K, w0, h0 = default_intrinsics()
    w, h = int(width or w0), int(height or h0)
    if fx is None and (w, h) == (w0, h0):
        return K, w, h
    f = float(fx) if fx is not None else K[0, 0] * w / w0
    return intrinsics(f, f, (w - 1) / 2.0, (h - 1) / 2.0), w, h


@dataclass
class DepthNoise:
    """Parameters of the D435-like depth noise; ``DepthNoise.none()`` renders ideal depth."""

    sigma_coeff: float = 0.08 / (430.0 * 50.0)  # sigma_mm = sigma_coeff * z_mm**2
    baseline_mm: float = D435_BASELINE_MM
    stereo_shadow: bool = True
    edge_drop_probability: float = 0.5
    flying_pixel_probability: float = 0.15
    discontinuity_mm: float = 5.0
    dropout_fraction: float = 0.01
    depth_unit_mm: float = 1.0
    min_depth_mm: float = 200.0
    max_depth_mm: float = 4000.0
    color_sigma: float = 3.0
    optical_blur_px: float = 0.7

    @classmethod
    def none(cls) -> DepthNoise:
        return cls(
            sigma_coeff=0.0,
            stereo_shadow=False,
            edge_drop_probability=0.0,
            flying_pixel_probability=0.0,
            dropout_fraction=0.0,
            depth_unit_mm=0.0,
            color_sigma=0.0,
            optical_blur_px=0.0,
        )

    def sigma_mm(self, z_mm: np.ndarray | float) -> np.ndarray | float:
        """Depth noise standard deviation at depth ``z_mm``."""
        return self.sigma_coeff * np.square(z_mm)


@dataclass
class Render:
    """A rendered view: the frame plus what only the sim knows (which object each pixel sees)."""

    frame: Frame
    object_id: np.ndarray  # int16 (H, W): box index, TABLE_ID, or NO_HIT; the chessboard is len(boxes)
    face: np.ndarray  # int8 (H, W): face code of the surface seen
    clean_depth_mm: np.ndarray  # float32 (H, W): noise-free depth


@dataclass
class CleanView:
    """A noise-free view: depth, shaded colour (float RGB) and which object each pixel sees."""

    depth_mm: np.ndarray
    rgb: np.ndarray
    object_id: np.ndarray
    face: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray
    structure: tuple | None = None  # cached geometry of the depth noise (see Renderer._depth_structure)


class _Solid:
    """An oriented box for ray casting: centre pose, half extents, and how to colour its faces."""

    def __init__(self, T_base_center: np.ndarray, half: np.ndarray, color, board=None) -> None:
        self.T = T_base_center
        self.T_inv = invert(T_base_center)
        self.half = np.asarray(half, dtype=float)
        self.color = np.asarray(color, dtype=float)
        self.board = board  # (Chessboard, T_center_board) for the printed plate

    def corners(self) -> np.ndarray:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
        return transform_points(self.T, signs * self.half)

    def albedo(self, local: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) of hits at box-frame points ``local`` (N, 3) on faces ``face`` (N,)."""
        if self.board is None:
            return np.broadcast_to(self.color, (len(face), 3))
        board, T_board_center = self.board
        out = np.broadcast_to(_BOARD_SIDE, (len(face), 3)).copy()
        top = face == TOP_FACE
        if np.any(top):
            p = transform_points(T_board_center, local[top])
            s = board.square_mm
            cols, rows = board.pattern
            inside = (p[:, 0] >= -s) & (p[:, 0] < cols * s) & (p[:, 1] >= -s) & (p[:, 1] < rows * s)
            i = np.floor(p[:, 0] / s).astype(int) + 1
            j = np.floor(p[:, 1] / s).astype(int) + 1
            black = inside & ((i + j) % 2 == 0)
            out[top] = np.where(black[:, None], _BOARD_BLACK, _BOARD_WHITE)
        return out


def _slab_entries(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slab test, box frame, of rays ``o + t d`` (d (M, 3)) on box ``|x| <= half``: t in, t out, entry axis (M,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_d = 1.0 / d
        t1 = (-half - o) * inv_d
        t2 = (half - o) * inv_d
    tmin_axes = np.minimum(t1, t2)
    tmax_axes = np.maximum(t1, t2)
    # rays parallel to a slab: inside it -> (-inf, inf), outside -> empty
    parallel = d == 0
    if np.any(parallel):
        inside = np.abs(o)[None, :] <= half[None, :]
        tmin_axes = np.where(parallel, np.where(inside, -np.inf, np.inf), tmin_axes)
        tmax_axes = np.where(parallel, np.where(inside, np.inf, -np.inf), tmax_axes)
    axis = np.argmax(tmin_axes, axis=1)
    tmin = np.take_along_axis(tmin_axes, axis[:, None], axis=1)[:, 0]
    tmax = np.min(tmax_axes, axis=1)
    return tmin, tmax, axis


def _shade(solid: _Solid, local: np.ndarray, axis: np.ndarray, sign: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Lambert-shaded colour (M, 3) of hits at box-frame ``local`` (M, 3), face normals ``sign`` (M,) * ``axis``."""
    normal_local = np.zeros((axis.size, 3))
    normal_local[np.arange(axis.size), axis] = sign
    normal_base = normal_local @ solid.T[:3, :3].T
    shade = _AMBIENT + _DIFFUSE * np.clip(normal_base @ _LIGHT, 0.0, None)
    return solid.albedo(local, face) * shade[:, None]


def _view_intrinsics(K: np.ndarray | None, width: int | None, height: int | None) -> tuple[np.ndarray, int, int]:
    """The intrinsics and size of a view: the D435 colour camera's where ``K`` is not given."""
    if K is None:
        K0, w0, h0 = default_intrinsics()
        K, width, height = K0, width or w0, height or h0
    if width is None or height is None:
        raise ValueError("width and height are needed with explicit intrinsics")
    return K, width, height


class RayCastRenderer:
    """Renders a :class:`Scene` from any camera pose and intrinsics by casting a ray per pixel (the reference:
    :class:`Renderer` rasterises the same scene, with the same figures, and is what the sim uses)."""

    @staticmethod
    def box_corners(box) -> np.ndarray:
        """The eight corners (8, 3) of a scene box in the base frame."""
        return _Solid(box.T_base_center, box.half_extents, box.color).corners()

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.solids = [_Solid(b.T_base_center, b.half_extents, b.color) for b in scene.boxes]
        self.board_id: int | None = None
        if scene.chessboard is not None:
            T_center, half = scene.chessboard.plate_box()
            T_board_center = invert(scene.chessboard.T_base_board) @ T_center
            self.board_id = len(self.solids)
            self.solids.append(_Solid(T_center, half, _BOARD_SIDE, board=(scene.chessboard, T_board_center)))

    # -- ray casting ---------------------------------------------------------------------------
    def _cast(
        self,
        uv: np.ndarray,
        K: np.ndarray,
        T_base_cam: np.ndarray,
        want_color: bool = True,
        grid=None,
        candidates: dict[int, np.ndarray] | None = None,
        rays_cam: np.ndarray | None = None,
        row0: int = 0,
    ):
        """Cast rays through pixel positions ``uv`` (N, 2).

        Which rays a box is tested against: with ``grid=(H, W)`` (``uv`` is the whole pixel grid in
        row-major order), the pixels of the box's projected silhouette; with ``candidates``, the ray
        indices given for each box; otherwise every ray in its projected bounding rectangle. Boxes are
        tested nearest first, and a ray that already hit something nearer than a box's nearest corner
        skips that box.

        Returns ``(t, obj, face, rgb)``: depth along the camera z axis (inf for no hit), object id,
        face code, and the shaded colour (N, 3) float (None unless ``want_color``).
        """
        R = T_base_cam[:3, :3]
        C = T_base_cam[:3, 3]
        if rays_cam is None:
            rays_cam = rays_for_pixels(K, uv)
        D = rays_cam @ R.T  # base-frame directions, scaled so t is camera-frame z
        t, obj, face, rgb = self._cast_table(C, D, want_color)
        corners, order = self._solids_nearest_first(T_base_cam)
        for k in order:
            sel = self._rays_to_test(k, corners[k], uv, K, t, grid, candidates, row0)
            if sel is not None and sel.size:
                self._cast_solid(k, sel, C, D, t, obj, face, rgb)
        return t, obj, face, rgb

    def _cast_table(self, C: np.ndarray, D: np.ndarray, want_color: bool):
        """Rays from ``C`` (3,) along base directions ``D`` (N, 3) against the table: ``_cast``'s 4 outputs, no box."""
        n = len(D)
        dz = D[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tt = (self.scene.table_z - C[2]) / dz
        hit = (dz < 0) & (tt > 0) if C[2] > self.scene.table_z else np.zeros(n, bool)
        t = np.where(hit, tt, np.inf)
        obj = np.where(hit, np.int16(TABLE_ID), np.int16(NO_HIT)).astype(np.int16)
        face = np.where(hit, np.int8(TOP_FACE), np.int8(0)).astype(np.int8)
        rgb = None
        if want_color:
            table_rgb = np.asarray(self.scene.table_color, float) * (_AMBIENT + _DIFFUSE * _LIGHT[2])
            rgb = np.empty((n, 3))
            rgb[:] = table_rgb
            rgb[~hit] = 0.0
        return t, obj, face, rgb

    def _solids_nearest_first(self, T_base_cam: np.ndarray) -> tuple[list[np.ndarray], list[int]]:
        """Each solid's corners (8, 3) in the camera frame, mm, and the solid indices by their nearest corner's z."""
        T_cam_base = invert(T_base_cam)
        corners = [transform_points(T_cam_base, solid.corners()) for solid in self.solids]
        order = sorted(range(len(self.solids)), key=lambda k: float(corners[k][:, 2].min()))
        return corners, order

    def _rays_to_test(
        self, k: int, corners_cam: np.ndarray, uv: np.ndarray, K: np.ndarray, t: np.ndarray, grid, candidates, row0: int
    ) -> np.ndarray | None:
        """Indices (M,) of the rays solid ``k`` is tested against (see :meth:`_cast`), less the occluded; or None."""
        near_z = float(corners_cam[:, 2].min())
        if candidates is not None:
            sel = candidates.get(k)
            if sel is None:
                return None
        elif np.all(corners_cam[:, 2] > 1.0):
            cuv, _ = project(corners_cam, K)
            if grid is not None:
                sel = _silhouette_pixels(cuv - np.array([0.0, row0]), grid)
            else:
                u0, v0 = cuv.min(axis=0) - 1.0
                u1, v1 = cuv.max(axis=0) + 1.0
                sel = np.flatnonzero((uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1))
        elif np.all(corners_cam[:, 2] <= 0):
            return None
        else:
            sel = np.arange(len(uv))
        if sel.size and np.isfinite(near_z):
            sel = sel[t[sel] > near_z]  # occluded by something nearer than any point of this box
        return sel

    def _cast_solid(self, k, sel, C, D, t, obj, face, rgb) -> None:
        """Rays ``sel`` (M,) against solid ``k``: where it is the nearest hit yet, write t, obj, face, rgb in place."""
        solid = self.solids[k]
        Rinv = solid.T_inv[:3, :3]
        o = Rinv @ C + solid.T_inv[:3, 3]  # camera centre in the box frame
        d = D[sel] @ Rinv.T
        tmin, tmax, axis = _slab_entries(o, d, solid.half)
        ok = (tmin <= tmax) & (tmin > 1e-6) & (tmin < t[sel])
        if not np.any(ok):
            return
        idx = sel[ok]
        a = axis[ok]
        dk = d[ok]
        entering_sign = -np.sign(np.take_along_axis(dk, a[:, None], axis=1)[:, 0])  # face normal sign
        fc = (2 * a + (entering_sign > 0)).astype(np.int8)
        t[idx] = tmin[ok]
        obj[idx] = k
        face[idx] = fc
        if rgb is not None:
            rgb[idx] = _shade(solid, o + dk * tmin[ok][:, None], a, entering_sign, fc)

    # -- images ---------------------------------------------------------------------------------
    def render(
        self,
        T_base_cam: np.ndarray,
        K: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        noise: DepthNoise | None = None,
        seed: int = 0,
        timestamp: float = 0.0,
        supersample: int = 3,
    ) -> Render:
        """Render depth and colour from a camera at ``T_base_cam`` (4x4, mm).

        ``K``, ``width``, ``height`` default to the D435 colour camera at 1280x720; ``noise``
        defaults to :class:`DepthNoise` (pass ``DepthNoise.none()`` for ideal images).
        """
        clean = self.render_clean(T_base_cam, K, width, height, supersample)
        return self.apply_noise(clean, noise, seed, timestamp)

    def render_clean(
        self,
        T_base_cam: np.ndarray,
        K: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        supersample: int = 3,
    ) -> CleanView:
        """The noise-free view (geometry and shaded colour); noise is added by :meth:`apply_noise`."""
        K, width, height = _view_intrinsics(K, width, height)
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        uv, rays = _pixel_grid(np.asarray(K, float).tobytes(), width, height)
        # two bands of rows cast in parallel (numpy releases the GIL in its array loops)
        cut = height // 2

        def band(r0: int, r1: int):
            sl = slice(r0 * width, r1 * width)
            return self._cast(uv[sl], K, T_base_cam, grid=(r1 - r0, width), rays_cam=rays[sl], row0=r0)

        parts = list(_POOL.map(lambda b: band(*b), [(0, cut), (cut, height)]))
        t, obj, face, rgb = (np.concatenate([p[i] for p in parts]) for i in range(4))
        t = t.reshape(height, width)
        obj = obj.reshape(height, width)
        face = face.reshape(height, width)
        rgb = rgb.reshape(height, width, 3)
        if supersample > 1:
            self._antialias(rgb, obj, face, K, T_base_cam, supersample)
        clean = np.where(np.isfinite(t), t, 0.0).astype(np.float32)
        return CleanView(
            depth_mm=clean,
            rgb=rgb.astype(np.float32),
            object_id=obj,
            face=face,
            K=np.asarray(K, float),
            T_base_cam=T_base_cam,
        )

    def apply_noise(
        self, clean: CleanView, noise: DepthNoise | None = None, seed: int = 0, timestamp: float = 0.0
    ) -> Render:
        """A frame from a clean view with the sensor's noise drawn from ``seed``."""
        noise = DepthNoise() if noise is None else noise
        rng = np.random.default_rng(seed)
        depth = self._noisy_depth(clean, noise, rng)
        rgb = clean.rgb
        if noise.optical_blur_px > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), noise.optical_blur_px)
        if noise.color_sigma > 0:
            grain = np.empty(rgb.shape, np.float32)
            cv2.setRNGSeed(int(rng.integers(1 << 31)))  # OpenCV's generator, seeded from ours
            cv2.randn(grain, 0.0, float(noise.color_sigma))
            rgb = cv2.add(rgb, grain)
        color = cv2.convertScaleAbs(cv2.max(rgb, 0.0))  # rounds and saturates to 0..255
        frame = Frame(depth_mm=depth, color=color, K=clean.K, T_base_cam=clean.T_base_cam, timestamp=timestamp)
        return Render(frame=frame, object_id=clean.object_id, face=clean.face, clean_depth_mm=clean.depth_mm)

    def _antialias(self, rgb, obj, face, K, T_base_cam, s: int) -> None:
        """Replace the colour of edge pixels (and chessboard pixels) by the mean of s x s samples."""
        key = obj.astype(np.int32) * 8 + face
        edge = np.zeros(key.shape, bool)
        dh = key[:, 1:] != key[:, :-1]
        dv = key[1:, :] != key[:-1, :]
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        if self.board_id is not None:
            edge |= obj == self.board_id
        vs, us = np.nonzero(edge)
        if us.size == 0:
            return
        # s*s samples in an "n-rooks" pattern (a rotated grid): every sample has its own row and its
        # own column, so an edge along the pixel grid still sees s*s coverage levels, not s
        n = s * s
        k = np.arange(n)
        sub = np.stack([(k + 0.5) / n - 0.5, ((k * (s + 1)) % n + 0.5) / n - 0.5], axis=1)  # (s*s, 2)
        pad = np.pad(obj, 1, mode="edge")

        def shade(vs: np.ndarray, us: np.ndarray) -> np.ndarray:
            uv = (np.stack([us, vs], axis=1)[:, None, :] + sub[None, :, :]).reshape(-1, 2).astype(float)
            # a sub-pixel ray can only meet a box seen in its pixel's 3x3 neighbourhood
            neigh = np.stack([pad[vs + dy, us + dx] for dy in range(3) for dx in range(3)], axis=1)
            candidates = {}
            for k in np.unique(neigh):
                if k < 0:
                    continue
                px = np.flatnonzero((neigh == k).any(axis=1))
                candidates[int(k)] = (px[:, None] * (s * s) + np.arange(s * s)[None, :]).ravel()
            _, o2, _, c2 = self._cast(uv, K, T_base_cam, candidates=candidates)
            c2[o2 == NO_HIT] = 0.0
            return c2.reshape(us.size, s * s, 3).mean(axis=1)

        half = us.size // 2
        halves = [(vs[:half], us[:half]), (vs[half:], us[half:])]
        rgb[vs, us] = np.concatenate(list(_POOL.map(lambda h: shade(*h), halves)))

    @staticmethod
    def _depth_structure(clean: np.ndarray, K: np.ndarray, noise: DepthNoise):
        """What of the depth noise depends only on the geometry: (in range, shadowed, band, other side).

        ``band`` are the flat indices of pixels next to a depth step, ``other`` the depth across it.
        """
        depth = clean
        valid = (depth >= noise.min_depth_mm) & (depth <= noise.max_depth_mm)
        h, w = depth.shape
        shadow = np.zeros((h, w), bool)
        if noise.stereo_shadow and noise.baseline_mm > 0:
            # A pixel is hidden from the right imager when a nearer pixel to its right maps further
            # left in the right image: s(u) = u - f B / z, hidden if min_{u' > u} s(u') < s(u) - 0.5.
            u = np.arange(w, dtype=np.float32)[None, :]
            fb = np.float32(K[0, 0] * noise.baseline_mm)
            s = np.where(valid, u - fb / np.where(valid, depth, np.float32(1.0)), np.float32(np.inf))
            suffix_min = np.minimum.accumulate(s[:, ::-1], axis=1)[:, ::-1]
            shadow[:, :-1] = valid[:, :-1] & (suffix_min[:, 1:] < s[:, :-1] - 0.5)
        # discontinuity band: both sides of every depth step larger than discontinuity_mm
        d = np.where(valid, depth, np.float32(0.0))
        other = np.zeros((h, w), np.float32)
        step_h = np.abs(d[:, 1:] - d[:, :-1]) > noise.discontinuity_mm
        step_v = np.abs(d[1:, :] - d[:-1, :]) > noise.discontinuity_mm
        other[:, :-1] = np.where(step_h, d[:, 1:], other[:, :-1])
        other[:, 1:] = np.where(step_h & (other[:, 1:] == 0), d[:, :-1], other[:, 1:])
        other[:-1, :] = np.where(step_v & (other[:-1, :] == 0), d[1:, :], other[:-1, :])
        other[1:, :] = np.where(step_v & (other[1:, :] == 0), d[:-1, :], other[1:, :])
        band = np.zeros((h, w), bool)
        band[:, :-1] |= step_h
        band[:, 1:] |= step_h
        band[:-1, :] |= step_v
        band[1:, :] |= step_v
        band &= valid
        idx = np.flatnonzero(band)
        return valid, shadow, idx, other.ravel()[idx]

    def _noisy_depth(self, clean: CleanView, noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
        key = id(noise), noise.min_depth_mm, noise.max_depth_mm, noise.baseline_mm, noise.stereo_shadow
        if clean.structure is None or clean.structure[0] != key:
            valid, shadow, band, other = self._depth_structure(clean.depth_mm, clean.K, noise)
            clean.structure = (key, (valid, ~valid | shadow, band, other))
        valid, no_depth, band, other = clean.structure[1]
        h, w = clean.depth_mm.shape
        depth = np.where(valid, clean.depth_mm, np.float32(0.0))
        # the image-wide draws come from OpenCV's generator (several times numpy's speed), seeded from ours
        cv2.setRNGSeed(int(rng.integers(1 << 31)))
        if noise.sigma_coeff > 0:
            grain = np.empty((h, w), np.float32)
            cv2.randn(grain, 0.0, 1.0)
            grain *= depth
            grain *= depth
            grain *= np.float32(noise.sigma_coeff)  # sigma_mm = sigma_coeff * z**2
            depth += grain
        flat = depth.reshape(-1)
        invalid = no_depth.copy()
        inv = invalid.reshape(-1)
        r = rng.random(band.size, dtype=np.float32)
        if noise.flying_pixel_probability > 0:
            fly = (r < noise.flying_pixel_probability) & (other > 0)
            wgt = rng.random(band.size, dtype=np.float32)[fly]
            flat[band[fly]] = wgt * flat[band[fly]] + (1 - wgt) * other[fly]
        if noise.edge_drop_probability > 0:
            drop = (r >= noise.flying_pixel_probability) & (
                r < noise.flying_pixel_probability + noise.edge_drop_probability
            )
            inv[band[drop]] = True
        if noise.dropout_fraction > 0:
            u = np.empty((h, w), np.float32)
            cv2.randu(u, 0.0, 1.0)
            invalid |= u < noise.dropout_fraction
        if noise.depth_unit_mm > 0:
            unit = np.float32(noise.depth_unit_mm)
            if unit != 1:
                depth /= unit
            np.rint(depth, out=depth)
            if unit != 1:
                depth *= unit
        invalid |= depth <= 0
        np.copyto(depth, np.float32(0.0), where=invalid)
        return depth


class Renderer(RayCastRenderer):
    """Renders a :class:`Scene` from any camera pose and intrinsics by rasterising it face by face
    (:mod:`drivers.world.raster`): exact plane depth at every pixel centre, colour with exact coverage where
    edges cross a pixel. The table and the chessboard (the static layer) are kept per camera pose, so a pose
    seen again draws only the boxes. Same outputs as :class:`RayCastRenderer`, noise included."""

    def render_clean(
        self,
        T_base_cam: np.ndarray,
        K: np.ndarray | None = None,
        width: int | None = None,
        height: int | None = None,
        supersample: int = 3,
    ) -> CleanView:
        """The noise-free view (geometry and shaded colour); noise is added by :meth:`apply_noise`.

        ``supersample`` > 1 (the default) blends colour by exact coverage where edges cross pixels; 1 gives
        each pixel the colour at its centre."""
        K, width, height = _view_intrinsics(K, width, height)
        K = np.asarray(K, float)
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        antialias = supersample > 1
        n_boxes = len(self.scene.boxes)
        boxes = [raster.Surface(s.T, s.half, s.color) for s in self.solids[:n_boxes]]
        key = b"".join(
            [
                K.tobytes(),
                np.array([width, height, antialias, self.scene.table_z], float).tobytes(),
                np.asarray(self.scene.table_color, float).tobytes(),
                T_base_cam.tobytes(),
                self._board_key(),
            ]
        )
        layer, background = raster.static_layer(
            key, lambda: self._static_layer(K, width, height, T_base_cam, antialias)
        )
        raster.draw_solids(
            layer,
            boxes,
            list(range(n_boxes)),
            K,
            T_base_cam,
            _LIGHT,
            _AMBIENT,
            _DIFFUSE,
            antialias=antialias,
            background=background.rgb,
        )
        depth = layer.depth
        if not np.isfinite(depth).all():
            depth[~np.isfinite(depth)] = 0.0
        return CleanView(
            depth_mm=depth, rgb=layer.rgb, object_id=layer.obj, face=layer.face, K=K, T_base_cam=T_base_cam
        )

    def _board_key(self) -> bytes:
        board = self.scene.chessboard
        if board is None:
            return b"no board"
        return np.concatenate(
            [board.T_base_board.ravel(), [board.square_mm, board.margin_mm, board.thickness_mm], board.pattern]
        ).tobytes()

    def _static_layer(self, K, width: int, height: int, T_base_cam, antialias: bool) -> raster.Layer:
        """The table and the chessboard alone."""
        table_rgb = np.asarray(self.scene.table_color, float) * (_AMBIENT + _DIFFUSE * _LIGHT[2])
        layer = raster.table_layer(self.scene.table_z, table_rgb, K, width, height, T_base_cam)
        if self.board_id is not None:
            plate = self.solids[self.board_id]
            board, T_board_center = plate.board
            surface = raster.Surface(
                plate.T,
                plate.half,
                plate.color,
                board=(board.square_mm, board.pattern, invert(T_board_center), _BOARD_BLACK, _BOARD_WHITE),
            )
            raster.draw_solids(
                layer, [surface], [self.board_id], K, T_base_cam, _LIGHT, _AMBIENT, _DIFFUSE, antialias=antialias
            )
        return layer


def render_frame(scene: Scene, T_base_cam: np.ndarray, seed: int = 0, noise: DepthNoise | None = None, **kw) -> Frame:
    """Convenience: render and return only the :class:`~vision.frame.Frame`."""
    return Renderer(scene).render(T_base_cam, noise=noise, seed=seed, **kw).frame
