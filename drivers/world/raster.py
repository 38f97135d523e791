"""A rasteriser of the sim's scene: the table plane, boxes and the chessboard plate, drawn face by face.

What the ray caster (:class:`drivers.world.render.RayCastRenderer`) finds one ray at a time, this draws one
face at a time, with the same answers:

- **Depth** is exact plane depth. Over a planar face the inverse of the camera-frame depth is affine in the
  pixel coordinates (``1/z = a u + b v + c``), so each pixel centre inside a face's projected polygon gets
  the depth of the face's plane along its ray, z-buffered against what was drawn before (the table first).
  Which pixel centres a face holds is decided exactly, row by row, from its projected edges (a projected
  straight edge is a straight line); faces reaching behind the camera are clipped at ``z = NEAR_MM`` first.
- **Colour** is the face's Lambert shade (constant over a flat face under a directional light), and at the
  pixels an edge passes through, the mean colour over the pixel's square: each face's exact area coverage
  of those pixels (Green's theorem over its edges, in closed form). Boxes are drawn near to far, each taking
  of such a pixel what its faces cover less what nearer boxes took, from the colour of what lies behind all
  of them (so parts butted together show no seam, and a part in front hides the edges behind it). The
  chessboard's printed squares are exact-coverage decals on the plate's top face.

A view of only the table and chessboard (the *static layer*) is kept per camera pose and intrinsics
(:func:`static_layer`), so that a pose seen again draws only its boxes.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from vision.camera import project
from vision.poses import invert, transform_points

#: Faces are clipped at this camera-frame depth (mm) when they reach behind the camera.
NEAR_MM = 1.0
TABLE_ID = -1
NO_HIT = -2
TOP_FACE = 5

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


@dataclass
class Surface:
    """A solid to draw: centre pose, half extents, flat albedo, and for the chessboard plate its pattern.

    ``board`` is ``(square_mm, (cols, rows), T_center_board, black, white)``: the printed squares span
    ``[-s, cols*s] x [-s, rows*s]`` of the board frame, the square at ``(-s/2, -s/2)`` black; the top face is
    ``white`` elsewhere (the other faces have ``color``).
    """

    T_base_center: np.ndarray
    half: np.ndarray
    color: np.ndarray
    board: tuple | None = None


@dataclass
class Layer:
    """Depth (float32, inf where nothing), float RGB, object ids and face codes over an image."""

    depth: np.ndarray
    rgb: np.ndarray
    obj: np.ndarray
    face: np.ndarray

    def copy(self) -> Layer:
        return Layer(self.depth.copy(), self.rgb.copy(), self.obj.copy(), self.face.copy())


def shade(normal_base: np.ndarray, light: np.ndarray, ambient: float, diffuse: float) -> float:
    """Lambert shade of a surface with base-frame normal ``normal_base`` (3,)."""
    return float(ambient + diffuse * max(float(normal_base @ light), 0.0))


# -- polygons ---------------------------------------------------------------------------------------


def _clip_near(poly_cam: np.ndarray) -> np.ndarray:
    """A convex polygon (n, 3) in the camera frame clipped to ``z >= NEAR_MM`` (Sutherland-Hodgman)."""
    out = []
    n = len(poly_cam)
    for k in range(n):
        a, b = poly_cam[k], poly_cam[(k + 1) % n]
        ina, inb = a[2] >= NEAR_MM, b[2] >= NEAR_MM
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR_MM - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


class _Polygons:
    """A batch of convex polygons in pixel coordinates, padded to the same vertex count by repeating the last.

    The pixel ``(i, j)`` has its centre at ``(i, j)`` and covers ``[i - 1/2, i + 1/2] x [j - 1/2, j + 1/2]``.
    :meth:`scan` finds, row by row, which pixel centres each polygon holds and the exact area it covers of
    each pixel its edges cross, for all the polygons at once.
    """

    def __init__(self, polys: list[np.ndarray], width: int, height: int) -> None:
        self.n = len(polys)
        self.width, self.height = width, height
        m = max((len(p) for p in polys), default=3)
        xy = np.empty((self.n, m, 2))
        for k, p in enumerate(polys):
            xy[k, : len(p)] = p
            xy[k, len(p) :] = p[-1]
        self.xy = xy
        # edges (P, m): from vertex k to vertex k + 1
        self.x0, self.y0 = xy[..., 0], xy[..., 1]
        self.x1, self.y1 = np.roll(self.x0, -1, axis=1), np.roll(self.y0, -1, axis=1)
        self.ymin = self.y0.min(axis=1)
        self.ymax = self.y0.max(axis=1)
        self.xmin = self.x0.min(axis=1)
        self.xmax = self.x0.max(axis=1)
        dy = self.y1 - self.y0
        slanted = dy != 0
        self.slope = np.where(slanted, (self.x1 - self.x0) / np.where(slanted, dy, 1.0), 0.0)
        # which side of the polygon an edge bounds: with the polygon's turning sense, an edge going down
        # (image y growing) bounds it on one side, going up on the other
        area2 = (self.x0 * self.y1 - self.x1 * self.y0).sum(axis=1, keepdims=True)
        left = slanted & ((dy < 0) == (area2 > 0))
        right = slanted & ~left
        self.left_pen = np.where(left, 0.0, -np.inf)
        self.right_pen = np.where(right, 0.0, np.inf)
        # the pixel rows each polygon spans (those whose squares it may meet), within the image
        self.r0 = np.maximum(np.floor(self.ymin + 0.5), 0).astype(np.int64)
        self.r1 = np.minimum(np.floor(self.ymax + 0.5) + 1, height).astype(np.int64)
        self.c0 = np.maximum(np.floor(self.xmin + 0.5), 0).astype(np.int64)
        self.c1 = np.minimum(np.floor(self.xmax + 0.5) + 1, width).astype(np.int64)
        self.nrows = np.maximum(self.r1 - self.r0, 0)
        self.row_start = np.concatenate([[0], np.cumsum(self.nrows)])

    def bounds(self, k: int) -> tuple[int, int, int, int] | None:
        """The pixel rows ``r0:r1`` and columns ``c0:c1`` whose squares may meet polygon ``k``, in the image."""
        r0, r1, c0, c1 = int(self.r0[k]), int(self.r1[k]), int(self.c0[k]), int(self.c1[k])
        if r1 <= r0 or c1 <= c0:
            return None
        return r0, r1, c0, c1

    def _sections(self, pid: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The left and right ends (xl, xr) (N, S) of polygon ``pid``'s (N,) sections by the lines at ``y`` (N, S).

        A convex polygon is the intersection of its edges' half-planes: its section's left end is the
        greatest x of its left edges' lines at y, the right end the least of its right edges'. A line that
        misses the polygon gives ``xl = inf, xr = -inf``."""
        x0, y0, slope = self.x0[pid][:, None, :], self.y0[pid][:, None, :], self.slope[pid][:, None, :]
        x = x0 + (y[:, :, None] - y0) * slope
        xl = (x + self.left_pen[pid][:, None, :]).max(axis=2)
        xr = (x + self.right_pen[pid][:, None, :]).min(axis=2)
        out = (y < self.ymin[pid][:, None]) | (y > self.ymax[pid][:, None]) | ~(xl <= xr) | np.isinf(xl - xr)
        xl[out] = np.inf
        xr[out] = -np.inf
        return xl, xr

    def scan(self, with_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
        """Row by row over each polygon's rows (``row_start[k]:row_start[k + 1]`` are polygon k's rows
        ``r0[k]..r1[k] - 1``): the first and last column whose pixel centre it holds (``lo > hi`` for none); and
        for the polygons ``with_cells`` the pixels its edges cross, ``(polygon, row, column, coverage)``,
        polygon by polygon, no pixel twice for a polygon, all inside the image (a few fully inside or outside
        the polygon, next to its edges, are among them)."""
        counts = self.nrows
        pid = np.repeat(np.arange(self.n), counts)
        e = np.empty(0, np.int64)
        if pid.size == 0:
            return e, e, (e, e, e, np.empty(0))
        start = self.row_start[:-1]
        row = np.arange(pid.size) - np.repeat(start, counts) + self.r0[pid]
        top = np.maximum(row - 0.5, self.ymin[pid])
        bot = np.minimum(row + 0.5, self.ymax[pid])
        with np.errstate(invalid="ignore"):
            xl, xr = self._sections(pid, np.stack([top, bot, row.astype(float)], axis=1))
        xl_t, xl_b, xl_c = xl[:, 0], xl[:, 1], xl[:, 2]
        xr_t, xr_b, xr_c = xr[:, 0], xr[:, 1], xr[:, 2]
        lo = np.clip(np.ceil(xl_c), -2, self.width + 1).astype(np.int32)
        hi = np.clip(np.floor(xr_c), -2, self.width + 1).astype(np.int32)
        sel = with_cells[pid]
        if not sel.any():
            return lo, hi, (e, e, e, np.empty(0))
        idx = np.flatnonzero(sel)
        pid, row, top, bot = pid[idx], row[idx], top[idx], bot[idx]
        xl_t, xl_b, xr_t, xr_b = xl_t[idx], xl_b[idx], xr_t[idx], xr_b[idx]
        xl_lo, xl_hi = np.minimum(xl_t, xl_b), np.maximum(xl_t, xl_b)
        xr_lo, xr_hi = np.minimum(xr_t, xr_b), np.maximum(xr_t, xr_b)
        # a vertex inside a row band can stretch its section's ends beyond those at the band's edges
        where = np.full(self.n, -1, np.int64)
        first = np.searchsorted(pid, np.arange(self.n))
        has = with_cells & (counts > 0)
        where[has] = first[has]
        vp = np.repeat(np.arange(self.n), self.xy.shape[1])
        vx, vy = self.x0.ravel(), self.y0.ravel()
        vrow = np.floor(vy + 0.5).astype(np.int64)
        ok = (where[vp] >= 0) & (vrow >= self.r0[vp]) & (vrow < self.r1[vp])
        at = where[vp[ok]] + vrow[ok] - self.r0[vp[ok]]
        x = vx[ok]
        left = x <= 0.5 * (xl_lo[at] + xr_hi[at])  # a vertex of the left chain, else of the right one
        np.minimum.at(xl_lo, at[left], x[left])
        np.maximum.at(xl_hi, at[left], x[left])
        np.minimum.at(xr_lo, at[~left], x[~left])
        np.maximum.at(xr_hi, at[~left], x[~left])
        partial = (top > row - 0.5) | (bot < row + 0.5)
        plain = ~partial & (np.bincount(at, minlength=pid.size) == 0)  # linear ends over the whole band
        # column ranges (pixel i covers [i - 1/2, i + 1/2])
        a0, a1 = np.floor(xl_lo + 0.5), np.floor(xl_hi + 0.5)
        b0, b1 = np.floor(xr_lo + 0.5), np.floor(xr_hi + 0.5)
        merged = partial | (a1 >= b0 - 1)
        a1 = np.where(merged, b1, a1)
        r_lo = np.maximum(np.concatenate([a0, np.where(merged, 1.0, b0)]), 0)
        r_hi = np.minimum(np.concatenate([a1, np.where(merged, 0.0, b1)]), self.width - 1)
        rr = np.concatenate([np.arange(pid.size)] * 2)
        with np.errstate(invalid="ignore"):
            m = np.where(np.isfinite(r_lo) & np.isfinite(r_hi), r_hi - r_lo + 1, 0)
        keep = np.flatnonzero(m > 0)
        keep = keep[np.argsort(rr[keep], kind="stable")]  # row by row, so polygon by polygon
        m, r_lo, rr = m[keep].astype(np.int64), r_lo[keep].astype(np.int64), rr[keep]
        crr = np.repeat(rr, m)
        col = np.arange(crr.size) - np.repeat(np.cumsum(m) - m, m) + np.repeat(r_lo, m)
        cov = np.empty(crr.size)
        easy = plain[crr]
        k = np.flatnonzero(easy)
        if k.size:
            c = crr[k]
            left_edge = col[k] - 0.5
            cov[k] = _mean_clamp(xr_t[c] - left_edge, xr_b[c] - left_edge) - _mean_clamp(
                xl_t[c] - left_edge, xl_b[c] - left_edge
            )
        k = np.flatnonzero(~easy)
        if k.size:
            cov[k] = self.coverage(pid[crr[k]], row[crr[k]], col[k])
        return lo, hi, (pid[crr], row[crr], col, np.clip(cov, 0.0, 1.0))

    def coverage(self, pid: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """The exact area (N,) of polygon ``pid`` inside pixel ``(row, col)``'s square.

        Green's theorem: the area of P within the square [i, i+1] x [j, j+1] (shifted frame) is the integral
        over P's boundary of ``X(x) dy`` for y in [j, j+1], X the part of [i, i+1] left of x; along a straight
        edge that integral is closed form."""
        x0 = self.x0[pid] + 0.5 - col[:, None]
        x1 = self.x1[pid] + 0.5 - col[:, None]
        y0 = self.y0[pid] + 0.5 - row[:, None]
        y1 = self.y1[pid] + 0.5 - row[:, None]
        dy = y1 - y0
        ylo = np.clip(np.minimum(y0, y1), 0.0, 1.0)
        yhi = np.clip(np.maximum(y0, y1), 0.0, 1.0)
        slope = np.where(dy != 0, (x1 - x0) / np.where(dy != 0, dy, 1.0), 0.0)
        xs = x0 + (ylo - y0) * slope
        xe = x0 + (yhi - y0) * slope
        area = (np.sign(dy) * (yhi - ylo) * _mean_clamp(xs, xe)).sum(axis=1)
        return np.clip(np.abs(area), 0.0, 1.0)


def _mean_clamp(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The mean of clamp(x, 0, 1) over x going linearly from ``a`` to ``b``."""
    d = b - a
    steep = np.abs(d) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(steep, np.clip(0.5 * (a + b), 0.0, 1.0), (_Q(b) - _Q(a)) / np.where(steep, 1.0, d))


def _Q(t: np.ndarray) -> np.ndarray:
    """The integral from 0 to t of clamp(x, 0, 1)."""
    c = np.clip(t, 0.0, 1.0)
    return 0.5 * c * c + np.maximum(t - 1.0, 0.0)


# -- the static layer ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _axes(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u = np.arange(width, dtype=float)
    v = np.arange(height, dtype=float)
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v


def _plane_inverse_depth(n_cam: np.ndarray, d: float, Kinv: np.ndarray) -> np.ndarray:
    """Coefficients (a, b, c) of ``1/z = a u + b v + c`` over the plane ``n_cam . X = d`` (camera frame)."""
    return (n_cam @ Kinv) / d


def table_layer(
    table_z: float, table_rgb: np.ndarray, K: np.ndarray, width: int, height: int, T_base_cam: np.ndarray
) -> Layer:
    """The table plane alone: depth along the camera z axis (inf where a ray misses it), its shade, ids."""
    C = T_base_cam[:3, 3]
    depth = np.full((height, width), np.inf, np.float32)
    rgb = np.zeros((height, width, 3), np.float32)
    obj = np.full((height, width), NO_HIT, np.int16)
    face = np.zeros((height, width), np.int8)
    if C[2] > table_z:
        # base-frame ray direction z component, for camera-frame rays (u, v, 1) K^-T: affine in u, v
        Kinv = np.linalg.inv(K)
        g = T_base_cam[2, :3] @ Kinv  # Dz = g . (u, v, 1)
        u, v = _axes(width, height)
        dz = (g[0] * u)[None, :] + (g[1] * v + g[2])[:, None]
        hit = dz < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (table_z - C[2]) / dz
        if hit.all():
            depth[:] = t
            rgb[:] = table_rgb
            obj[:] = TABLE_ID
            face[:] = TOP_FACE
        else:
            np.copyto(depth, t, where=hit, casting="unsafe")
            np.copyto(rgb, table_rgb.astype(np.float32), where=hit[..., None])
            obj[hit] = TABLE_ID
            face[hit] = TOP_FACE
    return Layer(depth, rgb, obj, face)


_STATIC: OrderedDict[bytes, Layer] = OrderedDict()
#: How much memory the kept static layers may take (bytes): a 1280 x 720 layer is 17 MB.
STATIC_BYTES = 128 << 20


def _nbytes(layer: Layer) -> int:
    return layer.depth.nbytes + layer.rgb.nbytes + layer.obj.nbytes + layer.face.nbytes


def static_layer(key: bytes, make) -> tuple[Layer, Layer]:
    """A copy of the static layer stored under ``key``, made by ``make()`` the first time (the least recently
    used layers are dropped beyond :data:`STATIC_BYTES`), and the stored layer itself (read only)."""
    layer = _STATIC.get(key)
    if layer is None:
        layer = make()
        _STATIC[key] = layer
        while len(_STATIC) > 1 and sum(_nbytes(v) for v in _STATIC.values()) > STATIC_BYTES:
            _STATIC.popitem(last=False)
    else:
        _STATIC.move_to_end(key)
    return layer.copy(), layer


# -- boxes --------------------------------------------------------------------------------------------


@dataclass
class _Face:
    solid: int
    code: int
    poly: int  # index in the batch of polygons
    inv_depth: np.ndarray  # (a, b, c): 1/z = a u + b v + c
    rgb: np.ndarray  # (3,) shaded colour
    shade: float
    depth_range: tuple[float, float]  # of its corners, camera z


def _face_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For the face codes 0..5 (-x, +x, -y, +y, -z, +z): the axis, the sign and the corners' signs (6, 4, 3) in
    the box frame, counter-clockwise seen from outside or not (a loop, either way)."""
    axes = np.repeat(np.arange(3), 2)
    signs = np.tile([-1.0, 1.0], 3)
    quad = np.zeros((6, 4, 3))
    for code in range(6):
        a, sg = axes[code], signs[code]
        b, e = (a + 1) % 3, (a + 2) % 3
        for q, (sb, se) in enumerate(((-1, -1), (1, -1), (1, 1), (-1, 1))):
            quad[code, q, a], quad[code, q, b], quad[code, q, e] = sg, sb, se
    return axes, signs, quad


_FACE_AXIS, _FACE_SIGN, _FACE_QUAD = _face_template()


def _faces_of(
    k: int, s: Surface, T_cam_base: np.ndarray, K: np.ndarray, Kinv: np.ndarray, light, ambient, diffuse, polys
) -> list[_Face]:
    """The faces of solid ``k`` turned towards the camera, their polygons appended to ``polys``."""
    Rb = s.T_base_center[:3, :3]
    R = T_cam_base[:3, :3] @ Rb
    c = T_cam_base[:3, :3] @ s.T_base_center[:3, 3] + T_cam_base[:3, 3]
    normals = (R[:, _FACE_AXIS] * _FACE_SIGN).T  # (6, 3) camera frame
    centres = c + normals * s.half[_FACE_AXIS][:, None]
    d = np.einsum("ij,ij->i", normals, centres)
    visible = np.flatnonzero(d < 0)  # the camera is in front of these faces' planes
    if visible.size == 0:
        return []
    quads = (_FACE_QUAD[visible] * s.half) @ R.T + c  # (n, 4, 3)
    inv_depth = (normals[visible] @ Kinv) / d[visible][:, None]
    normals_base = (Rb[:, _FACE_AXIS] * _FACE_SIGN).T[visible]
    shades = ambient + diffuse * np.maximum(normals_base @ light, 0.0)
    z = quads[..., 2]
    uv = np.stack([K[0, 0] * quads[..., 0] / z + K[0, 2], K[1, 1] * quads[..., 1] / z + K[1, 2]], axis=2)
    out = []
    for i, code in enumerate(visible):
        if np.any(z[i] < NEAR_MM):
            clipped = _clip_near(quads[i])
            if len(clipped) < 3:
                continue
            polys.append(project(clipped, K)[0])
        else:
            polys.append(uv[i])
        albedo = s.board[4] if s.board is not None and code == TOP_FACE else s.color
        sh = float(shades[i])
        zr = (float(z[i].min()), float(z[i].max()))
        out.append(_Face(k, int(code), len(polys) - 1, inv_depth[i], np.asarray(albedo, float) * sh, sh, zr))
    return out


def draw_solids(
    layer: Layer,
    solids: list[Surface],
    ids: list[int],
    K: np.ndarray,
    T_base_cam: np.ndarray,
    light: np.ndarray,
    ambient: float,
    diffuse: float,
    antialias: bool = True,
    background: np.ndarray | None = None,
) -> None:
    """Draw ``solids`` (object ids ``ids``) into ``layer`` in place: z-buffered depth, ids and faces at pixel
    centres; colour with exact coverage at the pixels edges cross (``antialias``).

    Solids are drawn near to far, each pixel's area shared out as it goes: a solid takes of what is left of a
    pixel its faces' coverage there, less what nearer solids already took, from the ``background`` colour
    (H, W, 3) of what lies behind every solid (the layer's colour before, by default). So parts side by side
    share a pixel without a seam, and a part in front hides what is behind it, edges included."""
    height, width = layer.depth.shape
    K = np.asarray(K, float)
    Kinv = np.linalg.inv(K)
    T_cam_base = invert(T_base_cam)
    polys: list[np.ndarray] = []
    cells_of: list[bool] = []
    todo = []
    for k, s in enumerate(solids):
        corners = transform_points(T_cam_base, transform_points(s.T_base_center, _SIGNS * s.half))
        if np.all(corners[:, 2] < NEAR_MM):
            continue
        fs = _faces_of(k, s, T_cam_base, K, Kinv, light, ambient, diffuse, polys)
        if not fs:
            continue
        cells_of += [True] * len(fs)
        squares = []
        if s.board is not None and any(f.code == TOP_FACE for f in fs):
            squares = _board_squares(s, T_cam_base, K, polys)
            cells_of += [True] * len(squares)
        todo.append((float(np.linalg.norm(corners.mean(axis=0))), k, fs, squares))  # near to far: by the centre
    if not todo:
        return
    batch = _Polygons(polys, width, height)
    lo, hi, cells = batch.scan(np.array(cells_of) & antialias)
    cell_start = np.searchsorted(cells[0], np.arange(batch.n + 1))
    u_axis, v_axis = _axes(width, height)
    shared = None
    if antialias:
        bg = layer.rgb.copy() if background is None else background
        # the part of each pixel taken so far, where a solid took only a part
        shared = (bg, np.zeros((height, width), np.float32), np.zeros((height, width), bool))
    for _, k, fs, squares in sorted(todo, key=lambda t: (t[0], t[1])):
        bounds = [batch.bounds(f.poly) for f in fs]
        live = [b for b in bounds if b is not None]
        if not live:
            continue
        box = (min(b[0] for b in live), max(b[1] for b in live), min(b[2] for b in live), max(b[3] for b in live))
        r0, r1, c0, c1 = box
        # the solid's outline, row by row: its faces' sections of a row are next to each other
        s_lo = np.full(r1 - r0, width + 1, np.int32)
        s_hi = np.full(r1 - r0, -2, np.int32)
        for f, b in zip(fs, bounds, strict=True):
            if b is None:  # beside the image
                continue
            rows = slice(batch.row_start[f.poly], batch.row_start[f.poly + 1])
            at = slice(b[0] - r0, b[1] - r0)
            np.minimum(s_lo[at], lo[rows], out=s_lo[at])
            np.maximum(s_hi[at], hi[rows], out=s_hi[at])
        view = Layer(*(a[r0:r1, c0:c1] for a in (layer.depth, layer.rgb, layer.obj, layer.face)))
        part = None
        if shared is not None:
            sub = (slice(r0, r1), slice(c0, c1))
            part = (shared[0][sub], shared[1][sub], shared[2][sub])
            earlier = part[2].copy()
            edge = _blend_edges(box, fs, cells, cell_start, (min(ids), max(ids)), (layer, shared))
            part = (part[0], part[1], earlier)
        else:
            edge = None
        _fill_solid(view, box, fs, bounds, ids[k], s_lo, s_hi, edge, u_axis, v_axis, part)
        if squares:
            _paint_squares(view, box, ids[k], solids[k], fs, squares, batch, lo, hi, cells, cell_start, u_axis)


def _blend_edges(box, fs: list[_Face], cells, cell_start, id_range, whole_image) -> np.ndarray:
    """Solid ``fs``'s colour at the pixels its faces' edges cross (inside ``box``, rows ``r0:r1`` and columns
    ``c0:c1``): of each such pixel it takes its faces' summed exact coverage, less what nearer solids took
    before, from the background, its nearer faces first (``whole_image``: the layer, and the background's
    colour, the part of each pixel taken and where a part was, over the whole image). A pixel a solid drawn
    before (ids in ``id_range``) holds whole at its centre, and did not share, is taken. Returns the mask
    (over ``box``) of those pixels."""
    _, crow, ccol, cov = cells
    r0, r1, c0, c1 = box
    bw = c1 - c0
    sl = [slice(cell_start[f.poly], cell_start[f.poly + 1]) for f in fs]
    rr = np.concatenate([crow[s] for s in sl]) - r0
    cc = np.concatenate([ccol[s] for s in sl]) - c0
    ww = np.concatenate([cov[s] for s in sl])
    fi = np.repeat(np.arange(len(fs)), [s.stop - s.start for s in sl])
    ok = (rr >= 0) & (rr < r1 - r0) & (cc >= 0) & (cc < bw)  # a crossing rounded to the next pixel
    if not ok.all():
        rr, cc, ww, fi = rr[ok], cc[ok], ww[ok], fi[ok]
    if rr.size == 0:
        return np.zeros((r1 - r0, bw), bool)
    # within a pixel the solid's nearer faces come first: the depth of a face there is its plane's at the pixel
    # centre, kept within the depths of its corners (of two as near, the one not continued beyond itself)
    planes = np.stack([f.inv_depth for f in fs])[fi]
    zr = np.array([f.depth_range for f in fs])[fi]
    w = planes[:, 0] * (cc + c0) + planes[:, 1] * (rr + r0) + planes[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        plane = np.where(w > 0, 1.0 / w, np.inf)
        z = np.clip(plane, zr[:, 0], zr[:, 1])
        off = np.abs(plane - z)  # how far the plane is continued beyond the face: the face off the centre
    flat = rr * bw + cc
    order = np.lexsort((off, z, flat))
    flat, ww, fi = flat[order], ww[order], fi[order]
    new_pixel = np.empty(flat.size, bool)
    new_pixel[0] = True
    np.not_equal(flat[1:], flat[:-1], out=new_pixel[1:])
    first = np.flatnonzero(new_pixel)
    touched = flat[first]
    group = np.cumsum(new_pixel) - 1
    tr, tc = np.divmod(touched, bw)
    layer, (bg, taken, seen) = whole_image
    at = (tr + r0) * layer.obj.shape[1] + (tc + c0)  # flat indices in the whole image: quicker to gather
    obj = layer.obj.reshape(-1)[at]
    whole = (obj >= id_range[0]) & (obj <= id_range[1])  # a nearer solid holds all of it
    prev = np.where(seen.reshape(-1)[at], taken.reshape(-1)[at], whole.astype(np.float32))
    cum = np.cumsum(ww)
    before = cum - ww - (cum[first] - ww[first])[group]  # what the solid's nearer faces took of the pixel
    take = np.clip(np.minimum(ww, 1.0 - prev[group] - before), 0.0, None)
    colours = np.stack([f.rgb for f in fs])
    gain = np.stack([np.bincount(group, weights=take * colours[fi, ch], minlength=first.size) for ch in range(3)], 1)
    took = np.bincount(group, weights=take, minlength=first.size)
    rgb = layer.rgb.reshape(-1, 3)
    rgb[at] = rgb[at] + (gain - took[:, None] * bg.reshape(-1, 3)[at])
    taken.reshape(-1)[at] = prev + took
    seen.reshape(-1)[at] = True
    edge = np.zeros((r1 - r0) * bw, bool)
    edge[touched] = True
    return edge.reshape(r1 - r0, bw)


def _fill_solid(view: Layer, box, fs: list[_Face], bounds, obj_id: int, lo, hi, edge, u_axis, v_axis, shared) -> None:
    """Solid ``fs`` (its faces' rows and columns ``bounds``) at the pixel centres inside its outline (the
    columns ``lo..hi`` of each row of ``box``) where it is nearer than what is drawn: depth, id, face code,
    and its colour away from the pixels edges cross (``edge``, blended); where a nearer solid took a part of a
    pixel (``shared``: background, part taken, where), the rest. A ray into a convex solid enters it through
    the farthest of the planes of its faces turned towards the camera: its inverse depth is the least of
    theirs."""
    r0, r1, c0, c1 = box
    du = u_axis[: c1 - c0]
    dv = v_axis[: r1 - r0]
    cu = _int_axis(c1)[None, c0:c1]
    inside = np.greater_equal(cu, lo[:, None])
    inside &= cu <= hi[:, None]
    # each face's plane over its own rows and columns only: a pixel centre inside the outline is inside its
    # entry face, whose rows and columns hold it
    order = sorted(range(len(fs)), key=lambda i: -_area(bounds[i]))
    w = None
    label = np.zeros(inside.shape, np.int8) if len(fs) > 1 else None
    for i in order:
        if bounds[i] is None:
            continue
        a0, a1, b0, b1 = bounds[i]
        a, b, c = fs[i].inv_depth
        sub = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
        # float64: exact plane depth
        wf = np.add((a * du[b0 - c0 : b1 - c0])[None, :], (a * c0 + b * r0 + c + b * dv[a0 - r0 : a1 - r0])[:, None])
        if w is None:
            if (a0, a1, b0, b1) == box:
                w = wf
            else:
                w = np.full(inside.shape, np.inf)
                w[sub] = wf
            if label is not None:
                label[:] = i
            continue
        ws = w[sub]
        less = wf < ws
        np.minimum(ws, wf, out=ws)
        np.copyto(label[sub], np.int8(i), where=less)
    with np.errstate(divide="ignore"):
        z = np.reciprocal(w, out=w).astype(np.float32)
    win = np.less(z, view.depth)
    win &= inside
    np.copyto(view.depth, z, where=win)
    np.copyto(view.obj, np.int16(obj_id), where=win)
    paint = win if edge is None else win & ~edge
    rest = None
    if shared is not None:  # pixels it covers whole, of which nearer solids took a part: the rest is its
        rest = inside & shared[2]
        if edge is not None:
            rest &= ~edge
        if rest.any():
            paint &= ~rest
        else:
            rest = None
    for i, f in enumerate(fs):
        if bounds[i] is None:
            continue
        a0, a1, b0, b1 = bounds[i]
        sub = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))  # the face's own rows and columns
        wi = win[sub] if label is None else win[sub] & (label[sub] == i)
        np.copyto(view.face[sub], np.int8(f.code), where=wi)
        pi = paint[sub] if label is None else paint[sub] & (label[sub] == i)
        rgb = f.rgb.astype(np.float32)
        for ch in range(3):  # one channel at a time: numpy's masked copy is slow over interleaved channels
            np.copyto(view.rgb[(*sub, ch)], rgb[ch], where=pi)
    if rest is not None:  # what a nearer solid left of these pixels
        bg, taken, _ = shared
        rr, cc = np.nonzero(rest)
        colour = np.stack([f.rgb for f in fs])[label[rr, cc] if label is not None else np.zeros(rr.size, int)]
        left = (1.0 - taken[rr, cc])[:, None]
        view.rgb[rr, cc] = (view.rgb[rr, cc] + left * (colour - bg[rr, cc])).astype(np.float32)
        taken[rr, cc] = 1.0


def _area(b) -> int:
    return 0 if b is None else (b[1] - b[0]) * (b[3] - b[2])


@functools.lru_cache(maxsize=4)
def _int_axis(n: int) -> np.ndarray:
    a = np.arange(n, dtype=np.int32)
    a.flags.writeable = False
    return a


def _board_squares(s: Surface, T_cam_base: np.ndarray, K: np.ndarray, polys: list[np.ndarray]) -> list[int]:
    """The black printed squares of the plate ``s`` as polygons appended to ``polys``; their indices."""
    square, (cols, rows), T_center_board = s.board[:3]
    T_cam_board = T_cam_base @ s.T_base_center @ T_center_board
    out = []
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2:
                continue
            x0, y0 = (i - 1) * square, (j - 1) * square
            local = np.array([[x0, y0, 0], [x0 + square, y0, 0], [x0 + square, y0 + square, 0], [x0, y0 + square, 0]])
            cam = transform_points(T_cam_board, local)
            if np.any(cam[:, 2] < NEAR_MM):
                cam = _clip_near(cam)
                if len(cam) < 3:
                    continue
            polys.append(project(cam, K)[0])
            out.append(len(polys) - 1)
    return out


def _paint_squares(view: Layer, box, obj_id: int, s: Surface, fs, squares, batch, lo, hi, cells, cell_start, u_axis):
    """The printed squares on a plate's top face where it is seen at the pixel centre (away from the plate's
    own edges): black inside a square, and where a square's edge crosses a pixel, white and black mixed by the
    square's exact coverage."""
    r0, r1, c0, c1 = box
    shape = (r1 - r0, c1 - c0)
    top = next(f for f in fs if f.code == TOP_FACE)
    black_rgb, white_rgb = np.asarray(s.board[3]) * top.shade, np.asarray(s.board[4]) * top.shade
    blackness = np.zeros(shape[0] * shape[1])
    crossed = np.zeros(shape, bool)
    plate_edge = np.zeros(shape, bool)
    _, crow, ccol, cov = cells
    if cov.size:
        t = slice(cell_start[top.poly], cell_start[top.poly + 1])
        rr, cc = crow[t] - r0, ccol[t] - c0
        ok = (rr >= 0) & (rr < shape[0]) & (cc >= 0) & (cc < shape[1])
        plate_edge[rr[ok], cc[ok]] = True
        sl = slice(cell_start[squares[0]], cell_start[squares[-1] + 1])
        rr, cc = crow[sl] - r0, ccol[sl] - c0
        ok = (rr >= 0) & (rr < shape[0]) & (cc >= 0) & (cc < shape[1])
        blackness += np.bincount(rr[ok] * shape[1] + cc[ok], weights=cov[sl][ok], minlength=blackness.size)
        crossed[rr[ok], cc[ok]] = True
    blackness = blackness.reshape(shape)
    for q in squares:
        b = batch.bounds(q)
        if b is None:
            continue
        a0, a1, b0, b1 = b
        rows = slice(batch.row_start[q], batch.row_start[q + 1])
        cu = u_axis[b0:b1][None, :]
        sub = (slice(a0 - r0, a1 - r0), slice(b0 - c0, b1 - c0))
        inside = (cu >= lo[rows][:, None]) & (cu <= hi[rows][:, None]) & ~crossed[sub]
        blackness[sub][inside] = 1.0
    seen = (view.obj == obj_id) & (view.face == TOP_FACE) & ~plate_edge
    rr, cc = np.nonzero(seen & ((blackness > 0) | crossed))
    bl = np.clip(blackness[rr, cc], 0.0, 1.0)[:, None]
    view.rgb[rr, cc] = (white_rgb * (1.0 - bl) + black_rgb * bl).astype(np.float32)
