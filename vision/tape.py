"""Tape geometry from laser line profiles (after the paper on online NDE of automated fibre placement).

A window of profiles — ``points`` (N profiles, P points, 3) in mm in the base frame, NaN where the
sensor saw nothing — is analysed as the paper does:

1. the heights to an 8-bit image, whose pixel (i, j) is point j of profile i (the pixel to point map);
2. Otsu's threshold, then preliminary markers: sure background, sure tape, and between them the edge band;
3. a marker-based watershed (OpenCV), whose labels are mapped back to the points;
4. on every profile the tape's left and right edges, refined to where the height crosses half the tape's
   thickness; the width as the mean distance between paired edge points (the paper's eq. 1), taken across
   the tape: the part of each pair's distance along the tape's local direction (local cubics of the centre
   line over :data:`TANGENT_SPAN_MM`) is left out, so profiles that cross the tape obliquely, or a tape
   that turns, measure its width, not the length of the profile's chord;
5. the thickness as the tape's mean height above its profile's background (a line fitted to the
   background, so vibration and tilt cancel), with out-of-plane buckles detected rather than averaged in;
6. each edge fitted with least-squares cubics along the tape, each over :data:`CURVATURE_SPAN_MM` of it
   (one cubic for the whole window would put every bend at the window's ends), and their curvature
   (eq. 2); in-plane buckles where the curvature passes a limit; gaps where profiles see no tape;
7. the lateral offset of the tape's centre line against a planned path, or its own least-squares line.

A window whose segmentation fails (no tape in most profiles, or edges that make no sense) says so.
:func:`analyse_recording` analyses a whole recording so, window by window.
Every step works on all profiles at once (masked closed-form line fits, comparisons and ``argmax``
instead of per-profile loops): a 200 x 1280 window (2 s of profiles) takes some 15 to 20 ms on one core.

Defect kinds (:class:`Defect`), each at a point (x, y) in mm in the base frame, with the length of tape
it spans (``length_mm``, from its first profile to its last; 0 for a bend):

- ``"gap"``: a run of profiles between profiles with tape that see background where the tape should be
  (at the run's middle); a profile with no valid points at all is missing data, not a gap;
- ``"in_plane_buckle"``: an edge whose curvature passes ``max_curvature_per_mm``; one defect for each
  stretch of tape where it does, at the centre line where both edges bend, else on the edge that does;
- ``"out_of_plane_buckle"``: a run of profiles whose tape stands off the window's typical thickness by
  more than ``buckle_mm`` (at the tape's centre line in the run's middle);
- ``"doubled"``: the same, but the run's thickness is mostly about twice the typical one
  (:data:`DOUBLED_RATIO`): two layers of tape (an overlap or a fold across the whole width) rather than
  a tape lifting off; a user fixes those differently;
- ``"segmentation_failed"``: the window could not be segmented (at the centroid of its points, or NaN).

Missing points (NaN) are left out throughout; at a half-height crossing a run of up to three of them
is interpolated across (an error of at most half the run's length), a longer one leaves that edge
unknown. A profile whose tape is seen but one of whose edges cannot be located is left out of the width
and the curvature, and is no gap.

>>> x = np.linspace(-20.0, 20.0, 641)
>>> z = np.where(np.abs(x) <= 12.7, 0.18, 0.0)
>>> pts = np.stack(np.broadcast_arrays(x, np.arange(60)[:, None] * 0.25, z), axis=-1)
>>> w = analyse_window(np.arange(60) / 100.0, pts)
>>> round(w.width_mm, 1), round(w.thickness_mm, 3), w.lateral_offset_mm, w.defects
(25.4, 0.18, 0.0, [])
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.errors import VisionError
from vision.profiles import ProfileRecording, windows

CURVATURE_SPAN_MM = 20.0
"""Length of edge (mm along the tape) each local cubic is fitted over: the curvature's resolution. A
window whose tape is shorter than half of it has no curvature (``max_curvature_per_mm`` None)."""

TANGENT_SPAN_MM = 10.0
"""Length of centre line (mm) each local cubic giving the tape's local direction is fitted over."""

DOUBLED_RATIO = (1.75, 2.25)
"""Thickness over the window's typical thickness that reads as two layers of tape."""

_MIN_TAPE_PX = 5  # tape points a profile needs to see the tape
_MIN_BG_PX = 5  # background points a profile needs on each side of the tape
_BRIDGE_PX = 3  # missing points at a half-height crossing that are interpolated across
_EDGE_WINDOW_PX = 24  # columns either side of the tape's labelled ends searched for its edges first (>= 4)


@dataclass
class Defect:
    """A flaw: where it is (its middle, base frame mm), and how long a stretch of the tape it spans (0 for a
    bend, placed at its most curved point) over how many profiles."""

    kind: str  # "gap", "in_plane_buckle", "out_of_plane_buckle", "doubled", "segmentation_failed"
    x: float
    y: float
    length_mm: float = 0.0
    profiles: int = 1


@dataclass
class TapeWindow:
    """The tape geometry over one window of profiles.

    ``profiles_with_tape`` counts the profiles measured: tape seen, both edges located, a thickness.
    ``max_curvature_per_mm`` is None where the window's tape is too short to fit curvature to.
    """

    t0: float
    t1: float
    width_mm: float | None
    thickness_mm: float | None
    lateral_offset_mm: float | None
    max_curvature_per_mm: float | None
    defects: list[Defect] = field(default_factory=list)
    profiles: int = 0
    profiles_with_tape: int = 0

    def to_json(self) -> dict:
        def r(v, n=4):
            return None if v is None else round(float(v), n)

        return {
            "t0": r(self.t0, 3),
            "t1": r(self.t1, 3),
            "width_mm": r(self.width_mm),
            "thickness_mm": r(self.thickness_mm, 5),
            "lateral_offset_mm": r(self.lateral_offset_mm),
            "max_curvature_per_mm": r(self.max_curvature_per_mm, 6),
            "defects": [
                {"kind": d.kind, "x": r(d.x, 2), "y": r(d.y, 2), "length_mm": r(d.length_mm, 2)} for d in self.defects
            ],
        }


def _row_quantile(z: np.ndarray, ok: np.ndarray, q: float, scratch: np.ndarray | None = None) -> np.ndarray:
    """Per row of ``z`` (R, P) the ``q`` quantile of its ``ok`` values, interpolated linearly as
    ``np.nanpercentile`` does; every row needs at least one ``ok`` value. ``scratch``, an array like ``z``,
    is used (and overwritten) for the partition when all values are ``ok``."""
    cnt = ok.sum(axis=1)
    pos = q * (cnt - 1)
    lo = np.floor(pos).astype(np.intp)
    frac = pos - lo
    out = np.empty(len(z))
    full = cnt == z.shape[1]
    if full.any():  # the same ranks in all these rows: one partition, and the next value is the least above
        k = int(lo[full][0])
        if full.all() and scratch is not None:
            np.copyto(scratch, z)
            part = scratch
            part.partition(k, axis=1)
        else:
            part = np.partition(z if full.all() else z[full], k, axis=1)
        v_lo = part[:, k]
        v_hi = part[:, k + 1 :].min(axis=1) if k + 1 < z.shape[1] else v_lo
        out[full] = v_lo + frac[full] * (v_hi - v_lo)
    if not full.all():
        part = np.sort(np.where(ok[~full], z[~full], np.inf), axis=1)
        lo_, hi_ = lo[~full, None], np.minimum(lo + 1, cnt - 1)[~full, None]
        v_lo = np.take_along_axis(part, lo_, axis=1)[:, 0]
        v_hi = np.take_along_axis(part, hi_, axis=1)[:, 0]
        out[~full] = v_lo + frac[~full] * (v_hi - v_lo)
    return out


def _index(p: int) -> np.ndarray:
    """The point index along a profile of ``p`` points, centred (so the line fits' sums stay small)."""
    return np.arange(p, dtype=float) - (p - 1) / 2.0


def _row_lines(z: np.ndarray, w: np.ndarray, z0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``z`` (R, P) the least-squares line through its points where ``w`` against the point index
    (:func:`_index`): intercepts and slopes (R,), NaN where fewer than two points are given. The sums are
    closed-form and masked, so all rows are fitted at once. ``z0``, if given, is ``z`` where ``w`` and 0
    elsewhere (it is overwritten)."""
    s = _index(z.shape[1])
    if z0 is None:
        z0 = np.where(w, z, 0.0)
    z1 = z0.sum(axis=1)
    sz = z0 @ s  # matrix-vector products: one pass each
    wf = z0  # its memory again (already touched: cheaper than a new array), for the mask as 0.0 / 1.0
    np.copyto(wf, w)
    n = np.count_nonzero(w, axis=1).astype(float)
    s1 = wf @ s
    s2 = wf @ (s * s)
    den = n * s2 - s1 * s1
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(n >= 2, (n * sz - s1 * z1) / den, np.nan)
        icpt = (z1 - slope * s1) / n
    return icpt, slope


def levelled_heights(points: np.ndarray) -> np.ndarray:
    """Heights above each profile's own background: a line through its lowest quarter subtracted, so a
    profile lifted or tilted by the arm's vibration is not read as tape or background.

    ``points`` (N, P, 3) mm; returns (N, P) mm, NaN where a point is missing and on profiles with fewer
    than 10 valid points (or fewer than 5 in their lowest quarter). All profiles are levelled at once.
    """
    z = np.asarray(points, float)[..., 2].copy()
    ok = np.isfinite(z)
    rows = ok.sum(axis=1) >= 10
    if not rows.all():
        out = np.full(z.shape, np.nan)
        if rows.any():
            out[rows] = levelled_heights(np.asarray(points, float)[rows])
        return out
    z0 = np.empty_like(z)  # scratch: for the partition, then the line fit (one array: fewer page faults)
    q = _row_quantile(z, ok, 0.25, z0)
    z -= q[:, None]  # near zero: the sums of the line fit keep their precision
    low = z <= 0.0  # False at NaN
    np.fmin(z, 0.0, out=z0)  # z where low, 0 elsewhere (NaN too)
    icpt, slope = _row_lines(z, low, z0)
    z -= icpt[:, None]
    out = np.subtract(z, np.multiply(slope[:, None], _index(z.shape[1]), out=z0), out=z)
    enough = low.sum(axis=1) >= 5
    if not enough.all():
        out[~enough] = np.nan
    return out


def _image(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    valid = np.isfinite(z)
    if valid.sum() < 10:
        raise VisionError("tape: the window holds almost no valid points")
    # the robust range from a sample of some 16k points or more (every k-th point of each profile)
    k = max(1, z.size // 16384)
    sample = z[:, ::k]
    sample = sample[np.isfinite(sample)]
    if len(sample) < 10:
        sample = z[valid]
    lo, hi = np.percentile(sample, (1.0, 99.0))
    scale = 255.0 / max(hi - lo, 1e-6)
    buf = np.subtract(z, lo, dtype=np.float32)
    buf *= scale
    np.fmax(buf, np.float32(0.0), out=buf)  # NaN (invalid) -> 0
    np.minimum(buf, np.float32(255.0), out=buf)
    img = buf.astype(np.uint8)
    return img, valid


def height_image(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The profiles' levelled heights as an 8-bit image (robust range: 1st to 99th percentile) and its valid
    mask, both (N, P): pixel (i, j) is point j of profile i."""
    return _image(levelled_heights(points))


def _segment(points: np.ndarray, edge_band_px: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """:func:`segment_tape`'s labels and the levelled heights they were found on."""
    z = levelled_heights(points)
    img, valid = _image(z)
    _, tape = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    tape = (tape > 0) & valid
    k = np.ones((1, 2 * edge_band_px + 1), np.uint8)  # across the tape (along each profile)
    sure_tape = cv2.erode(tape.view(np.uint8), k) > 0
    sure_bg = cv2.erode((~tape & valid).view(np.uint8), k) > 0
    # markers 1 background, 2 tape (disjoint); OpenCV's watershed makes the image's outermost pixels
    # boundaries: pad by one, so the window's first and last profiles (a one-profile window's only one)
    # keep their labels
    mk = np.zeros((img.shape[0] + 2, img.shape[1] + 2), np.int32)
    mk[1:-1, 1:-1] = sure_bg.view(np.uint8) + 2 * sure_tape.view(np.uint8)
    big = cv2.copyMakeBorder(img, 1, 1, 1, 1, cv2.BORDER_REPLICATE)
    cv2.watershed(cv2.cvtColor(big, cv2.COLOR_GRAY2BGR), mk)
    # 2 -> 1, 1 -> 0, the watershed's boundaries (-1) and anything left unlabelled -> -1; invalid -> -1
    m = mk[1:-1, 1:-1]
    labels = (m == 2).view(np.int8) - (m < 1).view(np.int8)
    labels[~valid] = -1
    return labels, z


def segment_tape(points: np.ndarray, edge_band_px: int = 3) -> np.ndarray:
    """Labels per point (N, P): 1 tape, 0 background, -1 edge or invalid (Otsu, markers, watershed)."""
    return _segment(points, edge_band_px)[0]


def _crossings(lev, points, r, cols, inb, icpt, slope, half, a, b):
    """The half-height crossings on rows ``r`` within their columns ``cols`` (R, C; ``inb`` where they lie
    on the profile): the left edge (the last point below half height before the first point above it within
    the tape's labels ``[a, b]``, and the first valid point after it) and the right one (mirrored). Up to
    :data:`_BRIDGE_PX` missing points at a crossing are bridged. Returns the left and right edge points
    (R, 3; NaN where unknown) and, per side, whether the search needs more columns than it was given."""
    nr, nc = cols.shape
    rr = r[:, None]
    h = lev[rr, cols] - (icpt[r, None] + slope[r, None] * _index(lev.shape[1])[cols])  # above the background
    h[~inb] = np.nan
    fin = np.isfinite(h)
    with np.errstate(invalid="ignore"):
        above = fin & (h > half[r, None])
    below = fin & ~above
    inside = above & (cols >= a[r, None]) & (cols <= b[r, None])
    has = inside.any(axis=1)
    a2 = np.argmax(inside, axis=1)
    b2 = nc - 1 - np.argmax(inside[:, ::-1], axis=1)
    pos = np.arange(nc)
    look = np.arange(1, _BRIDGE_PX + 2)
    i = np.arange(nr)
    before = below & (pos < a2[:, None])
    kl = nc - 1 - np.argmax(before[:, ::-1], axis=1)
    nxt = fin[i[:, None], np.minimum(kl[:, None] + look, nc - 1)]
    jl = np.minimum(kl + 1 + np.argmax(nxt, axis=1), nc - 1)
    ok_l = has & before.any(axis=1) & nxt.any(axis=1)
    after = below & (pos > b2[:, None])
    kr = np.argmax(after, axis=1)
    prv = fin[i[:, None], np.maximum(kr[:, None] - look, 0)]
    jr = np.maximum(kr - 1 - np.argmax(prv, axis=1), 0)
    ok_r = has & after.any(axis=1) & prv.any(axis=1)
    # the search ran out of columns: no anchor in them, or no point below half height beyond the anchor
    more_l = ~has | ~before.any(axis=1)
    more_r = ~has | ~after.any(axis=1)

    def crossing(ok, j, k):
        j, k = np.where(ok, j, 0), np.where(ok, k, 0)
        hj, hk = h[i, j], h[i, k]
        with np.errstate(invalid="ignore"):
            f = (hj - half[r]) / np.maximum(hj - hk, 1e-9)  # from j towards k
        pj, pk = points[r, cols[i, j]], points[r, cols[i, k]]
        return np.where(ok[:, None], pj + f[:, None] * (pk - pj), np.nan)

    return crossing(ok_l, jl, kl), crossing(ok_r, jr, kr), more_l, more_r


def _edges(points: np.ndarray, labels: np.ndarray, lev: np.ndarray | None = None):
    """Per profile: left and right edge points (x, y, z) refined to half height, the tape's mean height
    above the profile's background line, and whether the profile sees tape at all; NaN rows where an edge
    or the thickness cannot be had. All profiles at once, the edges searched in :data:`_EDGE_WINDOW_PX`
    columns either side of the tape's labelled first and last points (all of a profile where that is not
    enough), the thickness from masked sums; the heights above the background are never formed in full."""
    n, p = labels.shape
    if lev is None:
        lev = levelled_heights(points)
    s = _index(p)
    r = np.arange(n)
    tape = labels == 1
    bg = labels == 0
    n_tape = np.count_nonzero(tape, axis=1)
    seen = n_tape >= _MIN_TAPE_PX
    a = np.argmax(tape, axis=1)
    b = p - 1 - np.argmax(tape[:, ::-1], axis=1)
    icpt, slope = _row_lines(lev, bg)  # the background's own line
    # windows of columns around a and b
    off = np.arange(-_EDGE_WINDOW_PX, _EDGE_WINDOW_PX + 1)
    cl, cr = a[:, None] + off, b[:, None] + off
    inb_l, inb_r = (cl >= 0) & (cl < p), (cr >= 0) & (cr < p)
    cl, cr = np.clip(cl, 0, p - 1), np.clip(cr, 0, p - 1)
    # background on either side (counted in the windows, in full where they hold too little)
    bg_l = np.count_nonzero(bg[r[:, None], cl] & inb_l & (cl < a[:, None]), axis=1)
    bg_r = np.count_nonzero(bg[r[:, None], cr] & inb_r & (cr > b[:, None]), axis=1)
    idx = np.arange(p)
    for cnt, sign, end in ((bg_l, -1, a), (bg_r, 1, b)):
        few = np.flatnonzero(seen & (cnt < _MIN_BG_PX))
        if len(few):
            cnt[few] = np.count_nonzero(bg[few] & (sign * (idx - end[few, None]) > 0), axis=1)
    # the tape's mean height above the background line over its inner points (more than 3 from its ends):
    # the sums over all its points less those over its first and last four (within the windows)
    end_l = inb_l & (off >= 0) & (off <= 3) & (cl <= b[:, None])
    end_r = inb_r & (off >= -3) & (off <= 0) & (cr >= a[:, None]) & (cr > a[:, None] + 3)
    t_l, t_r = tape[r[:, None], cl] & end_l, tape[r[:, None], cr] & end_r
    n_in = n_tape - np.count_nonzero(t_l, axis=1) - np.count_nonzero(t_r, axis=1)
    with np.errstate(invalid="ignore"):
        z_in = np.add.reduce(lev, axis=1, where=tape)
        z_in -= np.add.reduce(np.where(t_l, lev[r[:, None], cl], 0.0), axis=1)
        z_in -= np.add.reduce(np.where(t_r, lev[r[:, None], cr], 0.0), axis=1)
        s_in = np.add.reduce(np.broadcast_to(s, tape.shape), axis=1, where=tape)
        s_in -= np.add.reduce(np.where(t_l, s[cl], 0.0), axis=1) + np.add.reduce(np.where(t_r, s[cr], 0.0), axis=1)
    rows = seen & (bg_l >= _MIN_BG_PX) & (bg_r >= _MIN_BG_PX) & (n_in >= 3) & (b - a > 6)
    with np.errstate(invalid="ignore", divide="ignore"):
        thick = np.where(rows, (z_in - icpt * n_in - slope * s_in) / n_in, np.nan)
    half = thick / 2.0
    left = np.full((n, 3), np.nan)
    right = np.full((n, 3), np.nan)
    ri = np.flatnonzero(rows)
    m = len(ri)
    # one search over the windows around a (the left edge) and then those around b (the right one)
    rr, cc, ii = np.r_[ri, ri], np.concatenate([cl[ri], cr[ri]]), np.concatenate([inb_l[ri], inb_r[ri]])
    L, R, more_l, more_r = _crossings(lev, points, rr, cc, ii, icpt, slope, half, a, b)
    left[ri], right[ri] = L[:m], R[m:]
    more = ri[more_l[:m] | more_r[m:]]
    if len(more):  # the whole profile
        full = np.broadcast_to(idx, (len(more), p))
        L, R, _, _ = _crossings(lev, points, more, full, np.ones(full.shape, bool), icpt, slope, half, a, b)
        left[more], right[more] = L, R
    return left, right, thick, seen


def _cubics(s: np.ndarray, u: np.ndarray, centres: np.ndarray, half: float):
    """Least-squares cubics of ``u(s)``, one over each ``[c - half, c + half]`` for the ``centres`` (K,), in
    ``t = (s - c) / half``: coefficients (K, 4), constant first, and whether each window had enough points
    on both sides of its centre to be fitted. All are solved at once from their masked normal equations."""
    t = (s[None, :] - centres[:, None]) / half  # (K, M)
    w = np.abs(t) <= 1.0 + 1e-9
    tw = np.where(w, t, 0.0)
    powers = np.empty((7, *t.shape))  # the masked t**q, q = 0..6
    powers[0] = w
    for q in range(1, 7):
        np.multiply(powers[q - 1], tw, out=powers[q])
    m = powers.sum(axis=2)  # (7, K): the normal equations' matrix is m[i + j]
    A = m[np.add.outer(np.arange(4), np.arange(4))].transpose(2, 0, 1)
    rhs = (powers[:4] @ u).T  # (K, 4)
    usable = (m[0] >= 6) & (tw.min(axis=1) < -0.5) & (tw.max(axis=1) > 0.5)
    c = np.zeros((len(centres), 4))
    if usable.any():
        c[usable] = np.linalg.solve(A[usable], rhs[usable][..., None])[..., 0]
    return c, usable


def _window_centres(s: np.ndarray, span: float, step: float) -> tuple[np.ndarray, float]:
    """Centres every ~``step`` mm of windows ``span`` long (at most the edge's length) along ``s``
    (ascending), and their half length."""
    length = float(s[-1] - s[0])
    half = min(span, length) / 2.0
    m = max(1, int(np.ceil((length - 2.0 * half) / step)) + 1)
    return np.linspace(s[0] + half, s[-1] - half, m), half


def _local_curvature(s: np.ndarray, u: np.ndarray, span: float, step: float, within=None, reach: float = 0.5):
    """Curvature (eq. 2) of an edge ``u(s)`` (mm, ``s`` along the tape, ascending) from least-squares cubics,
    each over ``span`` mm of it, centred every ``step`` mm (only those within ``within = (lo, hi)`` if given),
    evaluated at each cubic's centre, and the first and last cubic's also out to ``reach`` of their half
    length towards the edge's ends. Returns ``(s_at, kappa, u_at)``, or None when the edge is shorter than
    ``span / 2``."""
    if len(s) < 6 or s[-1] - s[0] < span / 2.0:
        return None
    centres, half = _window_centres(s, span, step)
    m = len(centres)
    k_at = [np.zeros(1)] * m
    k_at[0] = np.linspace(-reach, 0.0, 3)
    k_at[-1] = np.linspace(0.0, reach, 3) if m > 1 else np.linspace(-reach, reach, 5)
    keep = np.ones(m, bool) if within is None else (centres >= within[0]) & (centres <= within[1])
    if within is not None and not keep.any():
        keep[np.argmin(np.abs(centres - 0.5 * (within[0] + within[1])))] = True
    u0 = u.mean()
    c, usable = _cubics(s, u - u0, centres[keep], half)
    if not usable.any():
        return None
    k_at = [te for te, k in zip(k_at, keep, strict=True) if k]
    k_at = [te for te, ok in zip(k_at, usable, strict=True) if ok]
    win = np.concatenate([np.full(len(te), i) for i, te in enumerate(k_at)])
    te = np.concatenate(k_at)
    c0, c1, c2, c3 = c[usable][win].T
    d1 = (c1 + 2.0 * c2 * te + 3.0 * c3 * te**2) / half
    d2 = (2.0 * c2 + 6.0 * c3 * te) / half**2
    kappa = np.abs(d2) / (1.0 + d1**2) ** 1.5
    u_at = c0 + c1 * te + c2 * te**2 + c3 * te**3 + u0
    return centres[keep][usable][win] + te * half, kappa, u_at


def _local_slopes(s: np.ndarray, u: np.ndarray, span: float) -> np.ndarray:
    """``du/ds`` at every ``s`` (ascending) from the least-squares cubic of the window (``span`` mm long,
    centred every tenth of it) whose centre is nearest; one cubic (or a lower degree) for a short edge."""
    if len(s) >= 6 and s[-1] - s[0] >= span:
        centres, half = _window_centres(s, span, 0.1 * span)
        c, usable = _cubics(s, u - u.mean(), centres, half)
        if usable.any():
            centres, c = centres[usable], c[usable]
            k = np.argmin(np.abs(s[:, None] - centres[None, :]), axis=1)
            t = (s - centres[k]) / half
            return (c[k, 1] + 2.0 * c[k, 2] * t + 3.0 * c[k, 3] * t**2) / half
    return np.polyval(np.polyder(np.polyfit(s, u, min(3, len(s) - 1))), s)


def _stretch_defect(kind: str, mids: np.ndarray) -> Defect:
    """One defect over a run of consecutive profiles, from the points (k, 3) where they cross the tape: at
    the run's middle, as long as from its first profile to its last."""
    c = mids.mean(axis=0)
    length = float(np.linalg.norm(mids[-1, :2] - mids[0, :2])) if len(mids) > 1 else 0.0
    return Defect(kind, float(c[0]), float(c[1]), length, len(mids))


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """The runs of consecutive True in a 1-D mask, as index arrays."""
    i = np.flatnonzero(mask)
    if len(i) == 0:
        return []
    return np.split(i, np.flatnonzero(np.diff(i) > 1) + 1)


def analyse_window(
    t: np.ndarray,
    points: np.ndarray,
    path: np.ndarray | None = None,
    max_curvature_per_mm: float = 0.002,
    buckle_mm: float = 0.05,
) -> TapeWindow:
    """The tape geometry of one window: ``t`` (N,) s, ``points`` (N, P, 3) mm (NaN: nothing seen).

    ``path`` is the planned centre line as (M, 3) mm points; without it the lateral offset is against
    the tape's own least-squares line (so it is 0 on average, and only its spread means something).
    ``max_curvature_per_mm`` is the edge curvature past which an in-plane buckle is reported,
    ``buckle_mm`` how far a profile's tape may stand off the window's typical thickness.
    """
    t, points = _window_arrays(t, points)
    n = points.shape[0]
    win = TapeWindow(float(t[0]), float(t[-1]), None, None, None, None, profiles=n)
    try:
        labels, lev = _segment(points)
    except VisionError:
        win.defects.append(Defect("segmentation_failed", float("nan"), float("nan")))
        return win
    left, right, thick, seen = _edges(points, labels, lev)
    ok = np.isfinite(left[:, 0]) & np.isfinite(right[:, 0]) & np.isfinite(thick)
    win.profiles_with_tape = int(ok.sum())
    good, failed = _consistent_profiles(points, left, right, ok)
    if failed is not None:
        win.defects.append(failed)
        return win
    centre = (left + right) / 2.0
    gaps = _gaps(points, labels, seen)
    stand_off, buckles = _thickness_defects(thick, good, centre, buckle_mm)
    win.defects.extend(buckles)
    win.defects.extend(gaps)  # listed after the buckles
    flat = good & ~stand_off
    if not flat.any():
        return win
    win.thickness_mm = float(np.mean(thick[flat]))
    fl = np.flatnonzero(flat)
    cpts = centre[fl, :2]
    mean, d, nrm = _tape_axes(cpts, (right - left)[fl, :2])
    # the width across the tape's local direction (eq. 1)
    win.width_mm = float(np.mean(_across((right - left)[fl], (cpts - mean) @ d, (cpts - mean) @ nrm, d, nrm)))
    win.max_curvature_per_mm, bends = _in_plane_buckles(
        (left[fl, :2], right[fl, :2]), mean, d, nrm, max_curvature_per_mm
    )
    win.defects.extend(bends)
    # lateral offset of the centre line
    if path is not None:
        win.lateral_offset_mm = float(np.mean(_signed_offset(cpts, np.asarray(path, float))))
    else:
        win.lateral_offset_mm = float(np.mean((cpts - mean) @ nrm))
    return win


def _window_arrays(t, points) -> tuple[np.ndarray, np.ndarray]:
    """``t`` (N,) and ``points`` (N, P, 3) as float arrays, N > 0; else :class:`VisionError`."""
    points = np.asarray(points, float)
    t = np.asarray(t, float)
    if points.ndim != 3 or points.shape[2] != 3:
        raise VisionError(f"tape: points must be (N profiles, P points, 3), got {points.shape}")
    n = points.shape[0]
    if n == 0 or t.shape != (n,):
        raise VisionError(f"tape: t must be (N,) for N = {n} profiles (N > 0), got shape {t.shape}")
    return t, points


def _consistent_profiles(points, left, right, ok) -> tuple[np.ndarray, Defect | None]:
    """The profiles measured (``ok``) whose edge-to-edge chord is within 20 % of the median one, or a
    "segmentation_failed" defect when fewer than half the profiles are measured, or than half of those agree."""
    n = len(ok)
    if ok.sum() < max(1.0, 0.5 * n):
        with np.errstate(invalid="ignore"):
            c = np.nanmean(points.reshape(-1, 3), axis=0) if np.isfinite(points).any() else np.full(3, np.nan)
        return ok, Defect("segmentation_failed", float(c[0]), float(c[1]))
    chord = np.linalg.norm(right - left, axis=1)
    med = np.median(chord[ok])
    good = ok & (np.abs(chord - med) < 0.2 * med)
    if good.sum() < 0.5 * ok.sum():
        return good, Defect("segmentation_failed", float(np.mean(left[ok, 0])), float(np.mean(left[ok, 1])))
    return good, None


def _gaps(points: np.ndarray, labels: np.ndarray, seen: np.ndarray) -> list[Defect]:
    """Gaps: runs of profiles between profiles with tape that see only background."""
    n = len(seen)
    first, last = np.flatnonzero(seen)[[0, -1]]
    has_bg = (labels == 0).sum(axis=1) >= 10
    inside = np.zeros(n, bool)
    inside[first + 1 : last] = True
    gaps = []
    for run in _runs(has_bg & ~seen & inside):
        mids = np.array([points[i][np.isfinite(points[i]).all(axis=1)].mean(axis=0) for i in run])
        gaps.append(_stretch_defect("gap", mids))
    return gaps


def _thickness_defects(thick, good, centre, buckle_mm: float) -> tuple[np.ndarray, list[Defect]]:
    """Out-of-plane buckles: runs of profiles whose tape stands off the window's typical thickness by more
    than ``buckle_mm``; a run mostly about twice as thick is two layers of tape ("doubled"). Returns which
    profiles stand off, and the defects."""
    th_med = float(np.median(thick[good]))
    stand_off = good & (np.abs(thick - th_med) > buckle_mm)
    gi = np.flatnonzero(good)
    defects = []
    for run in _runs(stand_off[gi]):
        rows = gi[run]
        ratio = thick[rows] / th_med if th_med > 0 else np.zeros(len(rows))
        twice = (ratio >= DOUBLED_RATIO[0]) & (ratio <= DOUBLED_RATIO[1])
        kind = "doubled" if twice.mean() >= 0.75 else "out_of_plane_buckle"
        defects.append(_stretch_defect(kind, centre[rows]))
    return stand_off, defects


def _tape_axes(cpts: np.ndarray, across: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The tape's frame in the plane from its centre points ``cpts`` (M, 2): their mean, the direction along
    the tape (their principal axis) and its normal to the left; a stretch too short to have a direction
    takes the mean of the edge-to-edge vectors ``across`` (M, 2) as its normal."""
    mean = cpts.mean(axis=0)
    if len(cpts) >= 2 and np.ptp(cpts, axis=0).max() > 0.5:
        _, _, vt = np.linalg.svd(cpts - mean, full_matrices=False)
        d = vt[0]
        nrm = np.array([-d[1], d[0]])
    else:  # too short a stretch to have a direction: across the profiles
        nrm = np.mean(across, axis=0)
        nrm /= np.linalg.norm(nrm)
        d = np.array([nrm[1], -nrm[0]])
    return mean, d, nrm


def _in_plane_buckles(edges_xy, mean, d, nrm, max_curvature_per_mm: float) -> tuple[float | None, list[Defect]]:
    """Each edge's (left, right: (M, 2) each) local cubics along the tape and their curvature: the highest
    (None where both edges are too short to fit), and an in-plane buckle for each stretch of tape where an
    edge's curvature passes ``max_curvature_per_mm``."""
    edges = []
    for edge in edges_xy:
        se, ue = (edge - mean) @ d, (edge - mean) @ nrm
        o = np.argsort(se)
        edges.append((se[o], ue[o]))
    span = CURVATURE_SPAN_MM
    fits = [_local_curvature(se, ue, span, 0.1 * span) for se, ue in edges]
    top = max(float(f[1].max()) for f in fits if f is not None) if any(f is not None for f in fits) else None
    hits = [(s_at, side) for side, f in enumerate(fits) if f is not None for s_at in f[0][f[1] > max_curvature_per_mm]]
    defects = []
    for lo, hi, sides in _stretches(hits, span / 2.0):
        # where along the stretch: the most curved point of cubics half as long (noisier, but only placing it)
        at = []
        for side in sides:
            se, ue = edges[side]
            loc = _local_curvature(se, ue, span / 2.0, 0.05 * span, (lo - span / 2.0, hi + span / 2.0), 0.25)
            if loc is not None:
                i = int(np.argmax(loc[1]))
                at.append(mean + loc[0][i] * d + loc[2][i] * nrm)
        if at:
            xy = np.mean(at, axis=0)
            defects.append(Defect("in_plane_buckle", float(xy[0]), float(xy[1])))
    return top, defects


@dataclass
class RecordingAnalysis:
    """A recording analysed window by window: ``slices`` into its profiles (:func:`vision.profiles.windows`)
    and the :class:`TapeWindow` of each."""

    slices: list[slice]
    windows: list[TapeWindow]

    def to_json(self) -> dict:
        """``{"windows": [...]}``, each window as :meth:`TapeWindow.to_json`."""
        return {"windows": [w.to_json() for w in self.windows]}


def analyse_recording(
    recording: ProfileRecording,
    path: np.ndarray | None = None,
    window_s: float = 2.0,
    max_curvature_per_mm: float = 0.002,
    buckle_mm: float = 0.05,
) -> RecordingAnalysis:
    """Every window of ``window_s`` of a recording (:func:`vision.profiles.windows`) analysed against the
    planned centre line ``path`` (or, without it, the tape's own line) by :func:`analyse_window`."""
    slices = windows(recording.t, window_s)
    return RecordingAnalysis(
        slices,
        [analyse_window(recording.t[w], recording.points[w], path, max_curvature_per_mm, buckle_mm) for w in slices],
    )


def _across(v: np.ndarray, s: np.ndarray, u: np.ndarray, d: np.ndarray, nrm: np.ndarray) -> np.ndarray:
    """The lengths of the edge-to-edge vectors ``v`` (G, 3) mm across the tape: without their part along the
    centre line's local direction, from local least-squares cubics ``u(s)`` of the centres (``s`` along the
    tape's direction ``d``, ``u`` along its normal ``nrm``) over :data:`TANGENT_SPAN_MM`."""
    full = np.linalg.norm(v, axis=1)
    if len(s) < 2 or np.ptp(s) < 0.5:
        return full
    o = np.argsort(s)
    slope = np.empty(len(s))
    slope[o] = _local_slopes(s[o], u[o], TANGENT_SPAN_MM)
    tan = (d[None, :] + slope[:, None] * nrm[None, :]) / np.sqrt(1.0 + slope**2)[:, None]
    along = np.einsum("ij,ij->i", v[:, :2], tan)
    return np.sqrt(np.maximum(full**2 - along**2, 0.0))


def _stretches(hits: list, gap_mm: float) -> list[tuple[float, float, list[int]]]:
    """The stretches of tape where an edge's curvature passes the limit: ``hits`` are ``(s, side)`` samples
    over it; samples closer than ``gap_mm`` along the tape are one stretch. ``(s_from, s_to, sides)``."""
    hits = sorted(hits)
    out = []
    start = 0
    for i in range(1, len(hits) + 1):
        if i < len(hits) and hits[i][0] - hits[i - 1][0] <= gap_mm:
            continue
        group = hits[start:i]
        start = i
        out.append((group[0][0], group[-1][0], sorted({side for _, side in group})))
    return out


def _signed_offset(p: np.ndarray, path: np.ndarray) -> np.ndarray | float:
    """Signed distance of ``p`` (2,) or (M, 2) mm from a polyline ``path`` (S + 1, 2 or 3) mm, positive to
    the left of its direction: to the nearest segment (the first of equally near ones), all at once."""
    path = np.asarray(path, float)[:, :2]
    if len(path) < 2:
        raise VisionError(f"tape: a path needs at least two points, got {len(path)}")
    p = np.asarray(p, float)
    q = np.atleast_2d(p)[:, :2]
    a = path[:-1]
    d = path[1:] - a  # (S, 2)
    rel = q[:, None, :] - a[None, :, :]  # (M, S, 2)
    u = np.clip(np.einsum("msk,sk->ms", rel, d) / np.maximum(np.einsum("sk,sk->s", d, d), 1e-12), 0.0, 1.0)
    off = rel - u[..., None] * d
    dist = np.hypot(off[..., 0], off[..., 1])
    k = np.argmax(dist <= dist.min(axis=1, keepdims=True) + 1e-9, axis=1)  # the first of equally near ones
    m = np.arange(len(q))
    side = np.sign(d[k, 0] * rel[m, k, 1] - d[k, 1] * rel[m, k, 0])
    out = side * dist[m, k]
    return float(out[0]) if p.ndim == 1 else out
