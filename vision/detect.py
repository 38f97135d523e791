"""Depth-based detection of rectangular materials, with sub-pixel rectangle fitting in the base frame.

The pipeline follows the paper (section 2.1) and goes past it:

1. Heights: every pixel's depth is transformed into the robot base frame (only z is needed for
   segmentation), at half resolution, median-filtered.
2. Top faces, every height layer: the pixels above the table form connected regions; in each region
   the highest layer (the points near its 95th height percentile, the paper's 90th-percentile rule
   applied per region) is one top face, and what is left of the region is searched again, so parts
   stacked on parts are found, the highest first.
3. Quadrilaterals: contours of each top face, ``cv2.approxPolyDP`` must give four corners.
4. The rectangle in the base frame, sub-pixel: a plane is fitted to the top face's depth points;
   along each of the four edges the colour image's intensity step is located to a fraction of a
   pixel; those edge pixels' rays are intersected with the top-face plane, and one rectangle (two
   perpendicular pairs of parallel lines, total least squares) is fitted to the four edge point sets.
   Not ``minAreaRect`` on noisy depth points.
5. Rejection: a rectangle touching the image border, lying next to a large region without depth, or
   touching something higher (it may be partly hidden) is not reported, so a 300 mm module clipped
   to 200 mm is never taken for a 200 mm one; nor is a top face that is not flat and whole.
6. Matching against the material dictionary by absolute length and width within tolerance.

Output is sorted by top-face height, highest first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.camera import D435_BASELINE_MM, base_height_map, fit_plane, rays_for_pixels
from vision.frame import Frame
from vision.materials import Material, match_material
from vision.poses import transform_points, wrap_axis_angle_deg


@dataclass
class DetectionParams:
    """Tuning of :func:`detect_materials`; the defaults suit a D435 from 350 to 1200 mm.

    Attributes
    ----------
    table_z_mm:
        Height of the table top in the base frame; None estimates it as the lowest large plane.
    min_height_mm:
        Smallest height above the table that counts as material.
    layer_tolerance_mm:
        Half-width of a height layer (at least; grows with the depth noise at the distance seen).
    edge_search_px:
        How far (full-resolution pixels) from the depth outline the colour edge is searched.
    stereo_baseline_mm:
        Baseline of the depth sensor, to tell its stereo shadow from a real hole in the depth.
    max_invalid_side_fraction:
        A side of a rectangle next to a strip that is more than this fraction without depth is
        rejected as next to a large invalid region.
    min_interior_fraction:
        Fraction of a rectangle's interior that must be valid depth at the top-face height.
    """

    table_z_mm: float | None = None
    min_height_mm: float = 4.0
    layer_tolerance_mm: float = 3.0
    edge_search_px: float = 4.5
    stereo_baseline_mm: float = D435_BASELINE_MM
    max_invalid_side_fraction: float = 0.5
    min_interior_fraction: float = 0.85
    border_margin_px: int = 3


@dataclass
class Detection:
    """A matched rectangular part.

    ``center`` is the top-face centre in the base frame (mm), ``yaw_deg`` the long axis angle about
    base z in (-90, 90], ``corners_base`` (4, 3) and ``corners_px`` (4, 2) the fitted rectangle.
    ``edge_rms_mm`` is the RMS distance of the edge points from the fitted rectangle.
    """

    material: str
    center: np.ndarray
    yaw_deg: float
    length_mm: float
    width_mm: float
    corners_base: np.ndarray
    corners_px: np.ndarray
    edge_rms_mm: float
    refined_edges: int = 4

    def to_json(self) -> dict[str, object]:
        """The public JSON form: material, x, y, z, yaw_deg, length, width (mm, degrees)."""
        return {
            "material": self.material,
            "x": round(float(self.center[0]), 3),
            "y": round(float(self.center[1]), 3),
            "z": round(float(self.center[2]), 3),
            "yaw_deg": round(float(self.yaw_deg), 3),
            "length": round(float(self.length_mm), 3),
            "width": round(float(self.width_mm), 3),
        }


@dataclass
class Rejection:
    """A candidate that was not reported, with the reason (for overlays and logs)."""

    reason: str
    contour_px: np.ndarray  # (N, 2) full-resolution pixel outline
    length_mm: float | None = None
    width_mm: float | None = None


@dataclass
class DetectionResult:
    detections: list[Detection] = field(default_factory=list)
    rejections: list[Rejection] = field(default_factory=list)
    table_z_mm: float = 0.0


# ------------------------------------------------------------------------------------------------
def detect_materials(
    frame: Frame, materials: Sequence[Material], params: DetectionParams | None = None
) -> DetectionResult:
    """Find the rectangular materials of ``materials`` in ``frame``.

    Parameters
    ----------
    frame:
        An aligned RGB-D frame with its camera pose ``T_base_cam``.
    materials:
        The material dictionary.
    params:
        Tuning; defaults to :class:`DetectionParams`.

    Returns
    -------
    DetectionResult
        ``detections`` sorted by top-face z, highest first; ``rejections`` with their reasons.

    Raises
    ------
    NoValidDepth
        When the frame holds no depth at all.
    """
    params = params or DetectionParams()
    frame.require_depth()
    return _Detector(frame, list(materials), params).run()


class _Detector:
    def __init__(self, frame: Frame, materials: list[Material], params: DetectionParams) -> None:
        self.f = frame
        self.materials = materials
        self.p = params
        self.K = frame.K
        self.T = frame.T_base_cam
        self.H, self.W = frame.depth_mm.shape
        # half resolution by striding: half pixel (i, j) is full pixel (2i, 2j)
        self.depth_h = np.ascontiguousarray(frame.depth_mm[::2, ::2])
        self.K_h = self.K.copy()
        self.K_h[:2] /= 2.0
        self.valid_h = self.depth_h > 0
        self._gray: np.ndarray | None = None

    @property
    def gray(self) -> np.ndarray:
        if self._gray is None:
            self._gray = cv2.cvtColor(self.f.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
        return self._gray

    # -- heights --------------------------------------------------------------------------------
    def run(self) -> DetectionResult:
        z = base_height_map(self.depth_h, self.K_h, self.T)
        valid = self.valid_h
        table_z = (
            self.p.table_z_mm if self.p.table_z_mm is not None else _estimate_table_z(z[::2, ::2][valid[::2, ::2]])
        )
        zfill = np.where(valid, z, np.float32(table_z)).astype(np.float32)
        zf = cv2.medianBlur(zfill, 5)
        vfrac = cv2.blur(valid.astype(np.float32), (5, 5))
        zf[vfrac < 0.5] = np.nan
        self.zf = zf
        self.table_z = float(table_z)
        d_med = float(np.median(self.depth_h[::4, ::4][valid[::4, ::4]]))
        sigma_raw = 0.08 * d_med**2 / (430.0 * 50.0)
        self.tol = max(self.p.layer_tolerance_mm, 1.2 * sigma_raw)
        above_thr = table_z + max(self.p.min_height_mm, 1.5 * sigma_raw)
        with np.errstate(invalid="ignore"):
            remaining = (zf > above_thr).astype(np.uint8)
        kernel = np.ones((3, 3), np.uint8)
        remaining = cv2.morphologyEx(remaining, cv2.MORPH_OPEN, kernel)
        result = DetectionResult(table_z_mm=self.table_z)
        min_area_h = self._min_area_half_px(d_med)
        self.higher = np.zeros_like(remaining)  # everything found above the current layer
        for _layer in range(8):
            if not remaining.any():
                break
            n, labels, stats, _ = cv2.connectedComponentsWithStats(remaining, connectivity=8)
            next_remaining = np.zeros_like(remaining)
            faces = []
            for lab in range(1, n):
                if stats[lab, cv2.CC_STAT_AREA] < min_area_h:
                    continue
                x0, y0, w, h = stats[lab, :4]
                sl = (slice(y0, y0 + h), slice(x0, x0 + w))
                comp = labels[sl] == lab
                zroi = zf[sl]
                zc = zroi[comp]
                top = float(np.percentile(zc[::3], 95))  # comp holds finite heights only
                # the layer: the pixels near the top height; take its own median as the layer height
                near = zc[np.abs(zc - top) < self.tol * 1.5]
                layer_z = float(np.median(near[::3])) if near.size else top
                face = comp & (np.abs(zroi - layer_z) < self.tol)
                rest = comp & ~face & (zroi < layer_z - self.tol)
                next_remaining[sl] |= rest.astype(np.uint8)
                faces.append((sl, face, layer_z))
            for sl, face, layer_z in faces:
                self._faces(sl, face, layer_z, min_area_h, result)
            for sl, face, _ in faces:
                self.higher[sl] |= face.astype(np.uint8)
            remaining = cv2.morphologyEx(next_remaining, cv2.MORPH_OPEN, kernel)
        result.detections.sort(key=lambda d: -float(d.center[2]))
        return result

    def _min_area_half_px(self, depth_mm: float) -> float:
        if not self.materials:
            return 50.0
        smallest = min(m.length_mm * m.width_mm for m in self.materials)
        px_per_mm = self.K_h[0, 0] / depth_mm
        return max(30.0, 0.3 * smallest * px_per_mm**2)

    # -- one top face -----------------------------------------------------------------------------
    def _faces(self, sl, face: np.ndarray, layer_z: float, min_area_h: float, result: DetectionResult) -> None:
        mask = np.zeros((face.shape[0] + 4, face.shape[1] + 4), np.uint8)
        mask[2:-2, 2:-2] = face
        kernel = np.ones((3, 3), np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        oy, ox = sl[0].start - 2, sl[1].start - 2
        hh, wh = self.depth_h.shape
        for c in contours:
            if cv2.contourArea(c) < min_area_h:
                continue
            pts_h = c[:, 0, :].astype(np.float64) + np.array([ox, oy])
            contour_full = pts_h * 2.0
            m = self.p.border_margin_px / 2.0 + 1
            if (
                (pts_h[:, 0] <= m).any()
                or (pts_h[:, 1] <= m).any()
                or (pts_h[:, 0] >= wh - 1 - m).any()
                or (pts_h[:, 1] >= hh - 1 - m).any()
            ):
                result.rejections.append(Rejection("touches the image border", contour_full))
                continue
            quad = _quadrilateral(c)
            if quad is None:
                result.rejections.append(Rejection("not a quadrilateral", contour_full))
                continue
            quad_h = quad + np.array([ox, oy])
            # the face's filled outline, in the region of interest sl (padded by 2 in `mask`)
            face_mask = np.zeros_like(mask)
            cv2.drawContours(face_mask, [c], -1, 1, thickness=cv2.FILLED)
            self._rectangle(quad_h, face_mask[2:-2, 2:-2], sl, layer_z, contour_full, result)

    def _rectangle(self, quad_h, face_mask, sl, layer_z, contour_full, result: DetectionResult) -> None:
        # plane of the top face from its depth points (camera frame)
        inner = cv2.erode(face_mask, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
        with np.errstate(invalid="ignore"):
            inner &= np.abs(self.zf[sl] - layer_z) < self.tol  # NaN (no depth) compares False
        inner &= self.valid_h[sl]
        vs, us = np.nonzero(inner)
        if vs.size < 30:
            result.rejections.append(Rejection("too few depth points on the top face", contour_full))
            return
        if vs.size > 500:
            pick = np.linspace(0, vs.size - 1, 500).astype(int)
            vs, us = vs[pick], us[pick]
        vs = vs + sl[0].start
        us = us + sl[1].start
        pts = rays_for_pixels(self.K_h, np.stack([us, vs], 1).astype(float)) * self.depth_h[vs, us, None]
        c_cam, n_cam = fit_plane(pts, n_iter=2)

        corners_full = quad_h * 2.0
        edges, from_colour = self._edge_points(corners_full, layer_z)
        refined = sum(from_colour)
        # edge pixels -> rays -> top-face plane -> base frame
        edges_base = []
        for uv in edges:
            rays = rays_for_pixels(self.K, uv)
            s = (c_cam @ n_cam) / (rays @ n_cam)
            edges_base.append(transform_points(self.T, rays * s[:, None]))
        fit = _fit_rectangle([e[:, :2] for e in edges_base])
        if fit is None:
            result.rejections.append(Rejection("edges do not form a rectangle", contour_full))
            return
        center_xy, axis_dir, size_a, size_b, rms = fit
        # top-face plane in base frame, to get z of the centre and corners
        n_base = self.T[:3, :3] @ n_cam
        c_base = transform_points(self.T, c_cam)
        perp = np.array([-axis_dir[1], axis_dir[0]])
        corners_xy = np.array(
            [
                center_xy + sa * size_a / 2 * axis_dir + sb * size_b / 2 * perp
                for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))
            ]
        )
        corners_z = (
            c_base[2]
            - ((corners_xy[:, 0] - c_base[0]) * n_base[0] + (corners_xy[:, 1] - c_base[1]) * n_base[1]) / n_base[2]
        )
        center_z = (
            c_base[2] - ((center_xy[0] - c_base[0]) * n_base[0] + (center_xy[1] - c_base[1]) * n_base[1]) / n_base[2]
        )
        corners_base = np.column_stack([corners_xy, corners_z])
        cam = transform_points(np.linalg.inv(self.T), corners_base)
        corners_px = cam[:, :2] / cam[:, 2:3] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        length, width = (size_a, size_b) if size_a >= size_b else (size_b, size_a)
        long_dir = axis_dir if size_a >= size_b else perp
        yaw = float(wrap_axis_angle_deg(np.degrees(np.arctan2(long_dir[1], long_dir[0]))))

        reason, steps = self._check(corners_px, layer_z, float(np.mean(cam[:, 2])))
        if reason:
            result.rejections.append(Rejection(reason, contour_full, length, width))
            return
        mat = match_material(length, width, self.materials, steps)
        if mat is None:
            result.rejections.append(
                Rejection(f"size {length:.1f} x {width:.1f} mm matches no material", contour_full, length, width)
            )
            return
        result.detections.append(
            Detection(
                material=mat.name,
                center=np.array([center_xy[0], center_xy[1], center_z]),
                yaw_deg=yaw,
                length_mm=float(length),
                width_mm=float(width),
                corners_base=corners_base,
                corners_px=corners_px,
                edge_rms_mm=float(rms),
                refined_edges=refined,
            )
        )

    # -- sub-pixel edges --------------------------------------------------------------------------
    def _edge_points(self, corners: np.ndarray, layer_z: float) -> tuple[list[np.ndarray], list[bool]]:
        """Sub-pixel colour-edge points along the four coarse edges of a quadrilateral (full resolution).

        For each edge ``corners[k] -> corners[k + 1]``: the points (M, 2) and whether they come from the
        colour edge (True) or, when the colour shows no clear step there (a part on a part of the same
        colour), from the full-resolution depth step (False). The four edges are profiled together.
        """
        inside = corners.mean(axis=0)
        r = self.p.edge_search_px
        step = 0.5
        # the outline of the half-resolution mask runs through its boundary pixels' centres, and the
        # depth band erodes it: the true edge lies about 2.5 px further out on average
        shift = 2.5
        offs = np.arange(shift - r, shift + r + step / 2, step)
        bases, normals, counts = [], [], []
        for k in range(4):
            a, b = corners[k], corners[(k + 1) % 4]
            d = b - a
            length = float(np.hypot(*d))
            t_dir = d / length
            normal = np.array([-t_dir[1], t_dir[0]])
            if np.dot(inside - (a + b) / 2, normal) > 0:
                normal = -normal  # outward
            n_samples = int(np.clip(length / 4.0, 8, 100))
            ts = np.linspace(0.12, 0.88, n_samples) * length
            bases.append(a[None, :] + ts[:, None] * t_dir[None, :])
            normals.append(np.broadcast_to(normal, (n_samples, 2)))
            counts.append(n_samples)
        base = np.concatenate(bases)
        nrm = np.concatenate(normals)
        grid = base[:, None, :] + offs[None, :, None] * nrm[:, None, :]
        prof = cv2.remap(
            self.gray,
            grid[..., 0].astype(np.float32),
            grid[..., 1].astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        gs = (prof[:, 2:] - prof[:, :-2]) / (2 * step)  # signed intensity change per pixel, outward
        g = np.abs(gs)
        g_offs = offs[1:-1]
        w = np.exp(-0.5 * ((g_offs - shift) / (0.6 * r)) ** 2)
        k = np.argmax(g * w[None, :], axis=1)
        rows = np.arange(len(k))
        peak = g[rows, k]
        # centroid of the gradient of the peak's sign around the peak (unbiased for a symmetric
        # blur; the opposite step of a dark side face next to the edge does not pull it)
        signed = gs * np.sign(gs[rows, k])[:, None]
        win = np.abs(g_offs[None, :] - g_offs[k][:, None]) <= 1.5
        wts = np.where(win, np.clip(signed - 0.25 * peak[:, None], 0.0, None), 0.0)
        s_edge = (wts * g_offs[None, :]).sum(axis=1) / np.maximum(wts.sum(axis=1), 1e-9)
        # gradient noise, from the samples just inside the face (flat there)
        inner = np.abs(np.diff(prof[:, : max(3, int(np.searchsorted(offs, 0.0)))], axis=1))
        out, colour = [], []
        start = 0
        for n in counts:
            sl = slice(start, start + n)
            start += n
            noise = 1.4826 * float(np.median(inner[sl])) / step + 1e-3
            strong = peak[sl] > max(4.0, 6.0 * noise)
            if strong.sum() >= max(5, n // 3):
                out.append(base[sl][strong] + s_edge[sl][strong, None] * nrm[sl][strong])
                colour.append(True)
            else:
                out.append(self._depth_edge_points(grid[sl], offs, base[sl], nrm[sl][0], layer_z))
                colour.append(False)
        return out, colour

    def _depth_edge_points(self, grid, offs, base, normal, layer_z: float) -> np.ndarray:
        """Edge points from where the full-resolution height leaves the layer, along each profile."""
        ui = np.clip(np.rint(grid[..., 0]).astype(int), 0, self.W - 1)
        vi = np.clip(np.rint(grid[..., 1]).astype(int), 0, self.H - 1)
        d = self.f.depth_mm[vi, ui].astype(np.float64)
        r = self.T[2]
        x = (ui - self.K[0, 2]) / self.K[0, 0]
        y = (vi - self.K[1, 2]) / self.K[1, 1]
        z = d * (r[0] * x + r[1] * y + r[2]) + r[3]
        at = (d > 0) & (np.abs(z - layer_z) < self.tol)
        # the run of layer-height samples from the inside end of each profile
        run = np.cumprod(at | (offs[None, :] < 0), axis=1).astype(bool) & at
        has = run.any(axis=1)
        last = np.where(has, run.shape[1] - 1 - np.argmax(run[:, ::-1], axis=1), 0)
        # the pixel boundary lies half a pixel beyond the centre of the last pixel at layer height
        s_edge = offs[last] + 0.5
        pts = base + s_edge[:, None] * normal[None, :]
        return pts[has] if has.sum() >= 3 else base

    # -- checks ------------------------------------------------------------------------------------
    def _check(self, corners_px: np.ndarray, layer_z: float, depth_top: float) -> tuple[str | None, list[float]]:
        """Why the rectangle must not be reported (or None), and the height steps seen beside its sides."""
        m = self.p.border_margin_px
        if (
            (corners_px[:, 0] < m).any()
            or (corners_px[:, 1] < m).any()
            or (corners_px[:, 0] > self.W - 1 - m).any()
            or (corners_px[:, 1] > self.H - 1 - m).any()
        ):
            return "clipped by the image border", []
        ch = corners_px / 2.0  # half-resolution pixels
        centre = ch.mean(axis=0)
        hh, wh = self.depth_h.shape
        # how far beside the part to look: past the stereo shadow a raised part casts
        z_table_cam = depth_top + (layer_z - self.table_z)
        shadow_px = self.K[0, 0] * self.p.stereo_baseline_mm * (1.0 / depth_top - 1.0 / max(z_table_cam, depth_top + 1))
        outer = (3.0 * shadow_px + 12.0) / 2.0
        pad = int(np.ceil(outer)) + 4
        x0 = int(max(0, np.floor(ch[:, 0].min()) - pad))
        y0 = int(max(0, np.floor(ch[:, 1].min()) - pad))
        x1 = int(min(wh, np.ceil(ch[:, 0].max()) + pad + 1))
        y1 = int(min(hh, np.ceil(ch[:, 1].max()) + pad + 1))
        off = np.array([x0, y0], float)
        roi_valid = self.valid_h[y0:y1, x0:x1]
        roi_z = self.zf[y0:y1, x0:x1]
        shape = roi_valid.shape

        def poly_mask(poly: np.ndarray) -> np.ndarray:
            mk = np.zeros(shape, np.uint8)
            cv2.fillConvexPoly(mk, np.round((poly - off) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
            return mk > 0

        # grow each side outward by a distance: move the corners along their (scaled) bisectors
        e_prev = ch - np.roll(ch, 1, axis=0)
        e_next = np.roll(ch, -1, axis=0) - ch
        n_prev = np.stack([e_prev[:, 1], -e_prev[:, 0]], 1) / np.linalg.norm(e_prev, axis=1)[:, None]
        n_next = np.stack([e_next[:, 1], -e_next[:, 0]], 1) / np.linalg.norm(e_next, axis=1)[:, None]
        flip = np.where(np.sum(n_prev * (ch - centre), axis=1) < 0, -1.0, 1.0)[:, None]
        n_prev, n_next = n_prev * flip, n_next * flip
        bis = n_prev + n_next
        bis /= np.maximum(np.sum(bis * n_prev, axis=1), 1e-6)[:, None]

        def grown(dist_px: float) -> np.ndarray:
            return ch + bis * dist_px

        # interior: valid depth at the layer height
        interior = poly_mask(grown(-2.0))
        if interior.sum() > 10:
            with np.errstate(invalid="ignore"):
                good = roi_valid & (np.abs(roi_z - layer_z) < self.tol * 1.5)
            if good[interior].mean() < self.p.min_interior_fraction:
                return "top face is not whole (holes or something on it)", []
        # something higher right next to it: it may be partly hidden
        ring = poly_mask(grown(3.0)) & ~poly_mask(grown(1.0))
        with np.errstate(invalid="ignore"):
            higher = roi_z > layer_z + self.tol * 2
        if ring.any() and higher[ring].mean() > 0.03:
            return "touches something higher (may be partly hidden)", []
        # a large region without depth next to a side
        g_in = grown(1.0)
        g_out = grown(outer)
        steps = []
        for i in range(4):
            j = (i + 1) % 4
            strip = poly_mask(np.array([g_in[i], g_out[i], g_out[j], g_in[j]]))
            if strip.sum() < 10:
                continue
            if 1.0 - roi_valid[strip].mean() > self.p.max_invalid_side_fraction:
                return "next to a large region without depth (may be cut off)", []
            with np.errstate(invalid="ignore"):
                below = roi_z[strip & (roi_z < layer_z - 2.0 * self.tol)]
            if below.size >= 10:
                steps.append(layer_z - float(np.median(below)))
        return None, steps


# ------------------------------------------------------------------------------------------------
def _estimate_table_z(z: np.ndarray) -> float:
    """The lowest height holding a large share of the points (the table top), mm.

    The smoothed height histogram's peaks are taken from below; the first that holds at least 10 %
    of the points within 6 mm of it is the table. Without one, the highest peak.
    """
    z = z[np.isfinite(z)]
    lo, hi = np.percentile(z, [0.5, 99.5])
    if hi - lo < 2.0:
        return float(np.median(z))
    edges = np.arange(lo - 3.0, hi + 4.0, 1.0)
    hist, edges = np.histogram(z, bins=edges)
    smooth = np.convolve(hist, np.ones(3) / 3, mode="same")
    peaks = _local_maxima(smooth)
    if peaks.size == 0:
        return float(np.median(z))
    mass = np.array([hist[max(0, k - 6) : k + 7].sum() for k in peaks])
    big = peaks[mass >= 0.10 * z.size]
    k = int(big[0]) if big.size else int(peaks[np.argmax(mass)])
    peak = 0.5 * (edges[k] + edges[k + 1])
    near = z[np.abs(z - peak) < 5.0]
    return float(np.median(near)) if near.size else float(peak)


def _local_maxima(x: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``x``: higher than both neighbours, a flat top at its middle.

    What ``scipy.signal.find_peaks(x)`` returns with no conditions, without importing ``scipy.signal``
    (half a second of start-up for ``cell detect``). The ends of ``x`` are never maxima.

    >>> _local_maxima(np.array([0, 2, 1, 3, 3, 3, 0, 1]))
    array([1, 4])
    """
    x = np.asarray(x)
    if x.size < 3:
        return np.zeros(0, dtype=np.intp)
    starts = np.flatnonzero(np.r_[True, x[1:] != x[:-1]])  # runs of equal values
    ends = np.r_[starts[1:], x.size] - 1
    v = x[starts]
    inner = np.arange(1, v.size - 1)
    top = inner[(v[inner] > v[inner - 1]) & (v[inner] > v[inner + 1])]
    return ((starts[top] + ends[top]) // 2).astype(np.intp)


def _quadrilateral(contour: np.ndarray) -> np.ndarray | None:
    """Four corners (4, 2) of a contour that is a quadrilateral, else None."""
    peri = cv2.arcLength(contour, True)
    for eps in (0.02, 0.03, 0.045):
        approx = cv2.approxPolyDP(contour, eps * peri, True)
        if len(approx) == 4 and cv2.isContourConvex(approx):
            return approx[:, 0, :].astype(np.float64)
    hull = cv2.convexHull(contour)
    # the outline must fill its hull, else it is an L, a T or two parts touching
    if cv2.contourArea(contour) < 0.93 * cv2.contourArea(hull):
        return None
    approx = cv2.approxPolyDP(hull, 0.03 * peri, True)
    if len(approx) == 4:
        return approx[:, 0, :].astype(np.float64)
    return None


def _fit_rectangle(edges: list[np.ndarray]):
    """Total-least-squares rectangle through four ordered edge point sets (each (M_k, 2)).

    Edges 0 and 2 are parallel, 1 and 3 perpendicular to them. Returns ``(centre (2,), axis (2,),
    size_along_axis, size_across, rms)`` or None when an edge has too few points.
    """
    if any(len(e) < 3 for e in edges):
        return None
    sets = [e.copy() for e in edges]
    weights = [np.ones(len(e), bool) for e in edges]
    for _ in range(3):
        rotated = []
        for k, e in enumerate(sets):
            pts = e[weights[k]]
            if k % 2 == 1:
                pts = pts @ np.array([[0.0, -1.0], [1.0, 0.0]])  # rotate by -90 deg: perpendicular -> parallel
            rotated.append(pts - pts.mean(axis=0))
        _, _, vt = np.linalg.svd(np.vstack(rotated), full_matrices=False)
        dir_a = vt[0]  # direction of edges 0 and 2
        n_a = np.array([-dir_a[1], dir_a[0]])
        # edges 0/2 lie along dir_a: their offsets along n_a; edges 1/3 along n_a: offsets along dir_a
        off = []
        for k, e in enumerate(sets):
            axis = n_a if k % 2 == 0 else dir_a
            off.append(float(np.mean(e[weights[k]] @ axis)))
        res = []
        changed = False
        for k, e in enumerate(sets):
            axis = n_a if k % 2 == 0 else dir_a
            r = e @ axis - off[k]
            res.append(r[weights[k]])
            s = 1.4826 * np.median(np.abs(r[weights[k]])) + 1e-3
            keep = np.abs(r) < max(3.0 * s, 0.3)
            if keep.sum() >= 3 and not np.array_equal(keep, weights[k]):
                weights[k] = keep
                changed = True
        if not changed:
            break
    center = 0.5 * (off[0] + off[2]) * n_a + 0.5 * (off[1] + off[3]) * dir_a
    size_along = abs(off[1] - off[3])  # distance between edges 1 and 3, measured along dir_a
    size_across = abs(off[0] - off[2])
    rms = float(np.sqrt(np.mean(np.concatenate(res) ** 2)))
    return center, dir_a, size_along, size_across, rms
