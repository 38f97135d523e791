"""What the deposit map tells about a print: alignment against the plan, crossings, line width, scores.

All in the bed frame (mm) on a :class:`~vision.deposit_map.GridSpec`. Pure computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.deposit_map import DepositMap, GridSpec, Observation


def rasterise(
    grid: GridSpec, segments: list[tuple[np.ndarray, np.ndarray]], width_mm: float, window=None
) -> np.ndarray:
    """Planned coverage (0-1, float32) of straight segments ``(p, q)`` (bed x-y, mm) of ``width_mm`` on the grid,
    or on the window ``(i0, j0, rows, cols)`` of it."""
    i0, j0, rows, cols = window if window is not None else (0, 0, *grid.shape)
    shift = 4  # fixed-point sub-cell coordinates for cv2.line
    img = np.zeros((rows, cols), np.uint8)
    thick = max(1, int(round(width_mm / grid.cell_mm)))
    for p, q in segments:
        a = grid.cell_of(np.asarray(p, float)[None, :2])[0] - (i0, j0)
        b = grid.cell_of(np.asarray(q, float)[None, :2])[0] - (i0, j0)
        pa = (int(round(a[1] * 16)), int(round(a[0] * 16)))
        pb = (int(round(b[1] * 16)), int(round(b[0] * 16)))
        cv2.line(img, pa, pb, 255, thick, cv2.LINE_AA, shift)
    return img.astype(np.float32) / 255.0


def capsules(
    grid: GridSpec,
    segments: list[tuple[np.ndarray, np.ndarray]],
    width_mm: float,
    window=None,
    end_mm: float | None = None,
) -> np.ndarray:
    """Planned coverage (0-1, float32) of beads of ``width_mm`` along straight segments ``(p, q)`` (bed x-y, mm),
    as a nozzle lays them: round at the ends, each cell covered by the fraction of it within ``width_mm / 2`` of
    the path (to about a tenth of a cell; :func:`rasterise` draws them about a cell wider); on the grid or on the
    window ``(i0, j0, rows, cols)`` of it. ``end_mm``: how far a bead reaches beyond its path's ends (default
    ``width_mm / 2``; a camera sees a round end shorter, its blur and the segmentation's median filter
    rounding it off)."""
    i0, j0, rows, cols = window if window is not None else (0, 0, *grid.shape)
    out = np.zeros((rows, cols), np.float32)
    c = grid.cell_mm
    half = width_mm / 2.0
    short = 0.0 if end_mm is None else half - end_mm
    for p, q in segments:
        a = np.asarray(p, float)[:2]
        b = np.asarray(q, float)[:2]
        n = float(np.linalg.norm(b - a))
        if short and n > 2 * short:
            u = (b - a) / n
            a, b = a + short * u, b - short * u
        lo = grid.cell_of(np.minimum(a, b)[None] - half - c)[0]
        hi = grid.cell_of(np.maximum(a, b)[None] + half + c)[0]
        r0, c0 = max(int(np.floor(lo[0])) - i0, 0), max(int(np.floor(lo[1])) - j0, 0)
        r1, c1 = min(int(np.ceil(hi[0])) + 1 - i0, rows), min(int(np.ceil(hi[1])) + 1 - j0, cols)
        if r0 >= r1 or c0 >= c1:
            continue
        ys = grid.origin_mm[1] + (np.arange(r0, r1) + i0 + 0.5) * c
        xs = grid.origin_mm[0] + (np.arange(c0, c1) + j0 + 0.5) * c
        X, Y = np.meshgrid(xs, ys)
        d = b - a
        L2 = float(d @ d)
        t = np.clip(((X - a[0]) * d[0] + (Y - a[1]) * d[1]) / max(L2, 1e-12), 0.0, 1.0)
        dist = np.hypot(X - (a[0] + t * d[0]), Y - (a[1] + t * d[1]))
        cov = np.clip((half - dist) / c + 0.5, 0.0, 1.0).astype(np.float32)
        np.maximum(out[r0:r1, c0:c1], cov, out=out[r0:r1, c0:c1])
    return out


@dataclass
class Alignment:
    """Where the observed print lies against the plan: observed = plan moved by (dx, dy), turned by ``rotation``.

    ``constrained`` says which of x and y the view pins down (parallel lines alone do not fix the offset
    along them); an unconstrained component is reported as 0. ``score`` is the normalised correlation.
    """

    dx_mm: float
    dy_mm: float
    rotation_deg: float
    constrained: tuple[bool, bool]
    score: float
    cells: int

    @property
    def offset_mm(self) -> float:
        return float(np.hypot(self.dx_mm, self.dy_mm))


def _window(
    obs: Observation, planned: np.ndarray, unseen: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The observation's window of the grid: the cells seen (less ``unseen`` ones), the material observed there
    (0 where not seen) and the planned coverage under it, as float32."""
    rows, cols = obs.frac.shape
    i0, j0 = obs.i0, obs.j0
    seen = obs.seen.copy()
    if unseen is not None:
        seen &= ~unseen[i0 : i0 + rows, j0 : j0 + cols]
    observed = np.where(seen, obs.frac, 0.0).astype(np.float32)
    win = np.ascontiguousarray(planned[i0 : i0 + rows, j0 : j0 + cols], dtype=np.float32)
    return seen, observed, win


def register(
    obs: Observation,
    planned: np.ndarray,
    grid: GridSpec,
    max_shift_mm: float = 6.0,
    ignore: np.ndarray | None = None,
    blur_mm: float = 1.2,
    min_score: float = 0.7,
    min_area_mm2: float = 200.0,
) -> Alignment | None:
    """Register one observation (an image on the grid) against the planned coverage of what was printed.

    The offset is found by an exhaustive search (``cv2.matchTemplate`` of the blurred plan over the blurred
    observation), then refined with the rotation by a Euclidean ECC alignment (``cv2.findTransformECC``)
    started there, kept only if it stays within 1 mm of the search; over the cells seen (``ignore``
    cells, pre-existing material, left out). Parallel
    lines pin the offset only across them: the structure tensor of the planned coverage tells which
    directions are pinned, and the offset is kept along those only. ``None`` when the window holds less than
    ``min_area_mm2`` of planned material (about 80 mm of a 2.5 mm bead), or the alignment does not converge
    within ``max_shift_mm`` with a correlation of at least ``min_score``.
    """
    seen, observed, win = _window(obs, planned, ignore)
    rows, cols = seen.shape
    m = int(np.ceil(max_shift_mm / grid.cell_mm))
    if rows <= 2 * m + 4 or cols <= 2 * m + 4:
        return None
    inner = seen.copy()
    inner[:m, :] = inner[-m:, :] = False
    inner[:, :m] = inner[:, -m:] = False
    if (win * inner).sum() * grid.cell_mm**2 < min_area_mm2:  # too little planned material in view
        return None
    sigma = blur_mm / grid.cell_mm
    tmpl = cv2.GaussianBlur(win, (0, 0), sigma)
    img = cv2.GaussianBlur(observed, (0, 0), sigma)
    # 1. the offset by exhaustive search (no local optimum to fall into): the plan's inner window slid over the
    #    observation within +- max_shift
    inner_t = np.ascontiguousarray(tmpl[m : rows - m, m : cols - m] * inner[m : rows - m, m : cols - m])
    res = cv2.matchTemplate(img, inner_t, cv2.TM_CCORR_NORMED)
    _, best, _, (bx, by) = cv2.minMaxLoc(res)
    sx, _ = _peak_1d(res[by, :], bx)
    sy, _ = _peak_1d(res[:, bx], by)
    t0 = np.array([bx + sx - m, by + sy - m], float)
    # 2. rotation and a finer offset by ECC, started there; kept only if it agrees with the search
    warp = np.array([[1.0, 0.0, t0[0]], [0.0, 1.0, t0[1]]], np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-5)
    try:
        score, warp = cv2.findTransformECC(tmpl, img, warp, cv2.MOTION_EUCLIDEAN, criteria, inner.astype(np.uint8), 5)
    except cv2.error:
        score, warp = best, np.array([[1.0, 0.0, t0[0]], [0.0, 1.0, t0[1]]], np.float32)
    # the warp maps window coordinates of the plan to those of the observation, about the window's corner:
    # re-express the rotation about the window's centre so the offset is that of the material in view
    c = np.array([cols / 2.0, rows / 2.0])
    R = warp[:, :2].astype(float)
    t = warp[:, 2].astype(float) + R @ c - c  # (column, row) cells
    rotation = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
    if np.hypot(*(t - t0)) * grid.cell_mm > 1.0:  # ECC wandered off: trust the search, no rotation
        t, rotation, score = t0, 0.0, best
    gx = cv2.Sobel(tmpl, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(tmpl, cv2.CV_32F, 0, 1)
    wts = inner.astype(np.float32)
    J = np.array([[(gx * gx * wts).sum(), (gx * gy * wts).sum()], [(gx * gy * wts).sum(), (gy * gy * wts).sum()]])
    evals, evecs = np.linalg.eigh(J)
    strong = evals > 0.15 * max(float(evals.max()), 1e-12)
    kept = sum(((evecs[:, k] @ t) * evecs[:, k] for k in range(2) if strong[k]), np.zeros(2))
    constrained = (
        bool(strong.all() or abs(evecs[0, int(np.argmax(evals))]) > 0.7),
        bool(strong.all() or abs(evecs[1, int(np.argmax(evals))]) > 0.7),
    )
    off = kept * grid.cell_mm
    if np.hypot(*off) > max_shift_mm or score < min_score:
        return None
    return Alignment(float(off[0]), float(off[1]), rotation, constrained, float(score), int(inner.sum()))


def _rot2(deg: float) -> np.ndarray:
    th = np.radians(deg)
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


#: The turns (deg) the coarse search tries: ECC refines from the nearest, within about 1 deg of it.
COARSE_TURNS = (-4.5, -3.0, -1.5, 0.0, 1.5, 3.0, 4.5)


def _coarse_turn(
    full: np.ndarray, img: np.ndarray, valid: np.ndarray, m: int, c: np.ndarray
) -> tuple[float, np.ndarray]:
    """The turn of the plan (deg, about the window's centre ``c``) among :data:`COARSE_TURNS` and the offset
    ``u`` (cells: the turned plan at x + u matches what is seen at x) with the least squared difference, at half
    the resolution."""
    half_full, half_img = cv2.pyrDown(full), cv2.pyrDown(img)
    hv = cv2.resize(valid.astype(np.uint8), (half_img.shape[1], half_img.shape[0]), interpolation=cv2.INTER_NEAREST)
    hm = max(1, m // 2)
    h, w = half_img.shape
    inner_o = np.ascontiguousarray(half_img[hm : h - hm, hm : w - hm])
    inner_m = np.ascontiguousarray(hv[hm : h - hm, hm : w - hm].astype(np.float32))
    hc = c / 2.0
    best = None
    for theta in COARSE_TURNS:
        A = cv2.getRotationMatrix2D((float(hc[0]), float(hc[1])), -theta, 1.0)  # OpenCV's angle: image y down
        turned = cv2.warpAffine(half_full, A, (w, h), flags=cv2.INTER_LINEAR) if theta else half_full
        res = cv2.matchTemplate(turned, inner_o, cv2.TM_SQDIFF, mask=inner_m)
        v, _, (bx, by), _ = cv2.minMaxLoc(res)
        if best is None or v < best[0]:
            best = (v, theta, np.array([bx - hm, by - hm], float) * 2.0)
    return float(best[1]), best[2]


def _peak_1d(v: np.ndarray, k: int) -> tuple[float, float]:
    """Parabolic sub-sample offset of the peak at ``k`` and the curvature there (0 at the edges)."""
    if k <= 0 or k >= len(v) - 1:
        return 0.0, 0.0
    a, b, c = float(v[k - 1]), float(v[k]), float(v[k + 1])
    curv = a - 2 * b + c
    if curv >= 0:
        return 0.0, 0.0
    return float(np.clip(0.5 * (a - c) / curv, -0.5, 0.5)), -curv


def sample(field: np.ndarray, grid: GridSpec, xy_mm: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grid field at bed points (N, 2) mm; NaN off the grid."""
    ij = grid.cell_of(np.asarray(xy_mm, float))
    mx = ij[:, 1].astype(np.float32).reshape(1, -1)
    my = ij[:, 0].astype(np.float32).reshape(1, -1)
    out = cv2.remap(
        field.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
    )
    return out.reshape(-1)


def find_crossing(
    dmap: DepositMap, planned_xy: np.ndarray, direction: np.ndarray, half_mm: float = 4.0, step_mm: float = 0.1
) -> tuple[np.ndarray | None, bool]:
    """Where an earlier line crosses the path through ``planned_xy`` along ``direction``, as the map sees it.

    Returns ``(observed point or None, in_view)``: the centre (coverage-weighted) of the occupied run nearest
    the planned crossing along the path, and whether the stretch was observed at all.
    """
    d = np.asarray(direction, float)[:2]
    d = d / np.linalg.norm(d)
    s = np.arange(-half_mm, half_mm + step_mm / 2, step_mm)
    pts = np.asarray(planned_xy, float)[None, :2] + s[:, None] * d[None, :]
    obs = sample(dmap.observations.astype(np.float32), dmap.grid, pts)
    in_view = bool(np.mean(np.nan_to_num(obs) > 0) > 0.8)
    if not in_view:
        return None, False
    p = sample(dmap.probability(), dmap.grid, pts)
    occ = np.nan_to_num(p) > 0.5
    if not occ.any():
        return None, True
    # runs of occupied samples; take the one nearest s = 0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], occ.astype(int), [0]])))
    runs = list(zip(edges[::2], edges[1::2], strict=True))
    a, b = min(runs, key=lambda r: abs(s[r[0]] + s[r[1] - 1]))  # the run whose centre is nearest s = 0
    cov = sample(dmap.coverage(), dmap.grid, pts[a:b])
    w = np.clip(np.nan_to_num(cov), 1e-6, None)
    centre = float((s[a:b] * w).sum() / w.sum())
    return np.asarray(planned_xy, float)[:2] + centre * d, True


def line_width_mm(dmap: DepositMap, p: np.ndarray, q: np.ndarray, spacing_mm: float = 5.0, half_mm: float = 5.0):
    """Widths (mm) of the bead along p -> q, across it every ``spacing_mm`` (coverage integrated across the
    line); only where the whole cross-section was observed and no other line crosses."""
    p, q = np.asarray(p, float)[:2], np.asarray(q, float)[:2]
    length = float(np.linalg.norm(q - p))
    if length < 2 * spacing_mm:
        return []
    d = (q - p) / length
    n = np.array([-d[1], d[0]])
    cov = dmap.coverage()
    obs = dmap.observations.astype(np.float32)
    step = dmap.grid.cell_mm / 2
    t = np.arange(-half_mm, half_mm + step / 2, step)
    out = []
    for a in np.arange(spacing_mm, length - spacing_mm + 1e-9, spacing_mm):
        pts = (p + a * d)[None, :] + t[:, None] * n[None, :]
        if np.any(np.nan_to_num(sample(obs, dmap.grid, pts)) <= 0):
            continue
        c = np.nan_to_num(sample(cov, dmap.grid, pts))
        if c[0] > 0.05 or c[-1] > 0.05:  # something else at the ends: a crossing or a neighbour
            continue
        out.append(float(c.sum() * step))
    return out


def confusion(predicted: np.ndarray, truth: np.ndarray, scored: np.ndarray) -> dict:
    """Accuracy, sensitivity and specificity of a predicted occupancy against truth over ``scored`` cells."""
    tp = int(np.sum(predicted & truth & scored))
    tn = int(np.sum(~predicted & ~truth & scored))
    fp = int(np.sum(predicted & ~truth & scored))
    fn = int(np.sum(~predicted & truth & scored))
    n = tp + tn + fp + fn

    def ratio(a: int, b: int) -> float | None:
        return round(a / b, 4) if b else None

    return {
        "cells": n,
        "accuracy": ratio(tp + tn, n),
        "sensitivity": ratio(tp, tp + fn),
        "specificity": ratio(tn, tn + fp),
        "tp": tp,
        "tn": tn,
        "fp": fp,
        "fn": fn,
    }


def _edge_energy_per_mm(cell_mm: float, blur_mm: float, width_mm: float = 2.5) -> float:
    """The structure tensor's eigenvalue across a straight planned bead, per mm of its edges (two a mm of bead):
    what one mm of edge tells about the offset across it."""
    key = (round(cell_mm, 6), round(blur_mm, 6), round(width_mm, 3))
    if key not in _EDGE_ENERGY:
        _EDGE_ENERGY[key] = _edge_energy(cell_mm, blur_mm, width_mm)
    return _EDGE_ENERGY[key]


_EDGE_ENERGY: dict = {}


def _edge_energy(cell_mm: float, blur_mm: float, width_mm: float) -> float:
    grid = GridSpec((0.0, 0.0), (60.0, 30.0), cell_mm)
    p = capsules(grid, [(np.array([-10.0, 15.0]), np.array([70.0, 15.0]))], width_mm)
    t = cv2.GaussianBlur(p, (0, 0), blur_mm / cell_mm)
    gy = cv2.Sobel(t, cv2.CV_32F, 0, 1)
    return float((gy * gy).sum()) / (2.0 * 60.0)


@dataclass
class Pinned:
    """An offset of material against its plan with what pins it: ``observed = plan moved by (dx, dy)``, turned by
    ``rotation_deg`` about the window's centre; ``pins_mm``, the two eigenvalues of the plan's structure tensor in
    mm of bead edge (a straight bead of length L gives 2 L across itself and about its width along itself, an
    end), ``axes`` their directions (columns, bed x-y); only the components along axes with at least
    ``min_edge_mm`` of edge are kept (``pinned``)."""

    dx_mm: float
    dy_mm: float
    rotation_deg: float
    pins_mm: tuple[float, float]
    axes: np.ndarray
    pinned: tuple[bool, bool]
    score: float
    cells: int
    centre_xy: tuple[float, float]
    turn_pin_mm3: float = 0.0

    @property
    def offset_mm(self) -> float:
        return float(np.hypot(self.dx_mm, self.dy_mm))

    @property
    def constrained(self) -> tuple[bool, bool]:
        """Which of bed x and y the pinned axes fix."""
        if all(self.pinned):
            return True, True
        if not any(self.pinned):
            return False, False
        k = 0 if self.pinned[0] else 1
        return bool(abs(self.axes[0, k]) > 0.7), bool(abs(self.axes[1, k]) > 0.7)


def register_pinned(
    obs: Observation,
    planned: np.ndarray,
    grid: GridSpec,
    max_shift_mm: float = 6.0,
    blur_mm: float = 1.2,
    min_score: float = 0.6,
    min_area_mm2: float = 60.0,
    min_edge_mm: float = 1.2,
    rotation: bool = True,
    unseen: np.ndarray | None = None,
    clutter: np.ndarray | None = None,
    min_turn_mm3: float = 80.0**3 / 6.0,
) -> Pinned | None:
    """Register one observation against planned coverage (of material laid some time ago, say), keeping the offset
    only along the directions the plan in view pins down by its own evidence, counted absolutely: a straight
    bead pins only across itself, an end, a turn or a crossing also along it (``min_edge_mm`` of edge: about one
    end of a 2.5 mm bead). ``unseen`` cells (the grid's shape) are taken as not seen (material too new to
    count), with the margin the search needs around them; the turn is kept when the plan in view pins it as much
    as a straight bead of 80 mm would (``min_turn_mm3``, else 0); ``clutter`` cells (pre-existing material) are taken as
    seen empty. The offset is found by an exhaustive search of the masked sum of squared differences, then
    refined with the rotation by ECC (``rotation``) as in :func:`register`.
    ``None`` when too little planned material is in view or the match is poor."""
    seen, observed, win = _window(obs, planned, unseen)
    (rows, cols), i0, j0 = seen.shape, obs.i0, obs.j0
    if clutter is not None:
        observed[clutter[i0 : i0 + rows, j0 : j0 + cols]] = 0.0
    m = int(np.ceil(max_shift_mm / grid.cell_mm))
    if rows <= 4 * m + 4 or cols <= 4 * m + 4:
        return None
    # the plan counts where everything within the search's reach was seen: cut at the edge of the view it
    # would make ends that are not there
    box = np.ones((2 * m + 1, 2 * m + 1), np.uint8)
    valid = cv2.erode(seen.astype(np.uint8), box, borderValue=0).astype(bool)
    if (win * valid).sum() * grid.cell_mm**2 < min_area_mm2:
        return None
    sigma = blur_mm / grid.cell_mm
    full = cv2.GaussianBlur(win, (0, 0), sigma)
    img = cv2.GaussianBlur(observed, (0, 0), sigma)
    # 1. the offset by an exhaustive search of the sum of squared differences over the cells that count, fixed on
    #    the bed while the whole plan slides under them: material seen where the plan has none counts against an
    #    offset as much as plan where none is seen, so an end is found where it is, not anywhere along the line
    #    beyond it; and the same cells count at every offset, so clutter (a leftover strand, material too new to
    #    count) weighs the same at all of them
    #    The plan is first scaled to as much material as is seen (a thinner bead than planned, under-extruded,
    #    would otherwise cost as much laid beyond an end as missing before it, and pin nothing)
    inner_o = np.ascontiguousarray(img[m : rows - m, m : cols - m])
    inner_m = np.ascontiguousarray(valid[m : rows - m, m : cols - m].astype(np.float32))
    planned_mass = float((full[m : rows - m, m : cols - m] * inner_m).sum())
    if planned_mass <= 0.0:
        return None
    near = cv2.dilate((full[m : rows - m, m : cols - m] > 0.02).astype(np.uint8), box).astype(np.float32) * inner_m
    unscaled = full
    # never up: a leftover strand near the plan is not a wider bead
    full = full * float(np.clip((inner_o * near).sum() / planned_mass, 0.25, 1.0))
    res = cv2.matchTemplate(full, inner_o, cv2.TM_SQDIFF, mask=inner_m)
    _, _, (bx, by), _ = cv2.minMaxLoc(res)
    sx, _ = _peak_1d(-res[by, :], bx)
    sy, _ = _peak_1d(-res[:, bx], by)
    # the plan at x + u matches what is seen at x: what is seen is the plan moved by -u
    t0 = -np.array([bx + sx - m, by + sy - m], float)
    patch = full[by : by + rows - 2 * m, bx : bx + cols - 2 * m]
    a_, b_ = inner_o[inner_m > 0], patch[inner_m > 0]
    best = float(np.corrcoef(a_, b_)[0, 1]) if a_.std() > 0 and b_.std() > 0 else 0.0
    c = np.array([cols / 2.0, rows / 2.0])
    t, rot, score = t0, 0.0, float(best)
    per_mm = _edge_energy_per_mm(grid.cell_mm, blur_mm)
    gx = cv2.Sobel(unscaled, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(unscaled, cv2.CV_32F, 0, 1)
    core = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(np.float32)
    # what pins the turn: the gradients' moments about the centre (mm of edge times mm^2; a straight bead of
    # length L gives L^3 / 6); an end or a short stretch alone does not
    yy, xx = np.mgrid[0:rows, 0:cols].astype(np.float32)
    torque = ((xx - c[0]) * gy - (yy - c[1]) * gx) * grid.cell_mm * core
    rot_pin = float((torque * torque).sum()) / per_mm
    rotation = rotation and rot_pin >= min_turn_mm3
    # what pins the offset: the gradients of the whole plan (not of its cut) where it counts
    J = np.array(
        [[(gx * gx * core).sum(), (gx * gy * core).sum()], [(gx * gy * core).sum(), (gy * gy * core).sum()]], float
    )
    evals, evecs = np.linalg.eigh(J)
    pins = evals / per_mm
    pinned = pins >= min_edge_mm
    strong = pins >= 10.0 * min_edge_mm

    def across_strong(d: np.ndarray) -> float:
        return float(np.hypot(*sum(((evecs[:, k] @ d) * evecs[:, k] for k in range(2) if strong[k]), np.zeros(2))))

    if rotation:
        # 2. the turn: a coarse search over turns of the plan (half the resolution), then ECC from the best, the
        #    plan warped onto what is seen over the same cells; ECC alone does not find a turn that moves the
        #    ends of the lines in view by more than about a bead's width
        theta, seed_u = _coarse_turn(full, img, valid, m, c)
        R0 = _rot2(theta)  # the plan at p is seen at R0 (p - c) + c - u
        warp = np.column_stack([R0, c - R0 @ c - seed_u]).astype(np.float32)
        seed_t = -seed_u if theta else t0
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 80, 1e-6)
        mask = (valid & (cv2.dilate((img > 0.02).astype(np.uint8), box) > 0)).astype(np.uint8)
        try:
            s_ecc, warp = cv2.findTransformECC(full, img, warp, cv2.MOTION_EUCLIDEAN, criteria, mask, 5)
            R = warp[:, :2].astype(float)  # the plan at p is seen at R p + w
            t1 = R @ c + warp[:, 2].astype(float) - c
            # kept if it stays within 1.5 mm of the search where the plan pins it well (along a line it may drift)
            if across_strong(t1 - seed_t) * grid.cell_mm <= 1.5:
                t, rot, score = t1, float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))), float(s_ecc)
                if theta:
                    t0 = seed_t  # a turned view: the offset of the search without a turn does not hold
        except cv2.error:
            pass
    inner = valid
    # along a direction pinned only by a few ends ECC's gradient steps wander: there the search's offset holds
    if rot:
        # along a direction nothing pins, ECC may slide the turned material by any amount along itself, which
        # moves it across by the turn times the slide: take the slide back along the turned direction
        Rt = _rot2(rot)
        for k in range(2):
            if not pinned[k]:
                t = t - (evecs[:, k] @ t) * (Rt @ evecs[:, k])
    kept = sum(((evecs[:, k] @ (t if strong[k] else t0)) * evecs[:, k] for k in range(2) if pinned[k]), np.zeros(2))
    off = kept * grid.cell_mm
    if np.hypot(*off) > max_shift_mm or score < min_score:
        return None
    centre = grid.xy_of(np.array([i0 + rows / 2.0, j0 + cols / 2.0]))  # the warp turns about (cols/2, rows/2)
    return Pinned(
        float(off[0]),
        float(off[1]),
        rot,
        (float(pins[0]), float(pins[1])),
        evecs,
        (bool(pinned[0]), bool(pinned[1])),
        score,
        int(inner.sum()),
        (float(centre[0]), float(centre[1])),
        rot_pin,
    )
