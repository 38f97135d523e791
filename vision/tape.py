"""Tape geometry from laser line profiles (after the paper on online NDE of automated fibre placement), on
real layups: curved and tilted tools, courses laid side by side, plies below at other angles.

A window of profiles — ``points`` (N profiles, P points, 3) in mm in the base frame, NaN where the
sensor saw nothing — is analysed so:

1. each profile in its own frame: ``a`` along the laser line (mm, from the profile's centroid, the line's
   direction from a least-squares fit of its points) and ``h`` its height, so a tool tilted or curved along
   the scan changes nothing across a profile;
2. steps along each profile: the mean height over :data:`STEP_SPAN_PX` points after a point less that over
   as many before it (after a robust quadratic of the profile is taken off, so tilt and curvature do not
   read as steps); local maxima past ``step_mm`` are edges, each refined to where the height crosses half
   way between least-squares lines fitted to either side of it (so the refinement is local: no plane);
3. an edge is kept only if the profile 1 mm before or after it along the scan has one of the same sign
   nearby (within half that): the course's edges run along the scan, the edges
   of a ply below at 45 or 90 degrees do not, and are not read as the course's;
4. the current course is the one the planned centre line crosses (the path; without one the middle of the
   laser line): its edges are the nearest rising edge on one side and falling edge on the other; a
   falling edge inside it is a neighbour's edge under it (an overlap, the course laid over its neighbour),
   a rising edge beyond it a neighbour across a gap: ``gap_left_mm`` and ``gap_right_mm`` per window,
   negative for an overlap, None where no neighbour is seen (left and right of the path's direction);
5. the surface under the course is a model, not a plane: per profile ``h = c0 + c1 a + c2 a^2 + t C +
   t_n B`` fitted by iteratively reweighted (Huber) least squares to the tool's points, the course's
   (``C``) and the neighbours' tops (``B``; in an overlap both), the points near every edge left out: the
   tool between and beyond the courses and the layer below fix the surface, the course's height ``t``
   above it is its thickness (along the surface's normal);
6. the width as the mean edge-to-edge distance (the paper's eq. 1) along the fitted surface (the arc, not
   the chord), taken across the tape's local direction (local cubics of the centre line over
   :data:`TANGENT_SPAN_MM`); out-of-plane buckles and doubled stretches where a profile's thickness stands
   off the window's; each edge's local least-squares cubics (over :data:`CURVATURE_SPAN_MM`) and their
   curvature (eq. 2), in-plane buckles past a limit; gaps where profiles see no course;
7. the lateral offset of the course's centre line against a planned path, or its own least-squares line.

A window whose segmentation fails (no course in most profiles, or edges that make no sense) says so.
:func:`analyse_recording` analyses a whole recording so, window by window. Every step works on all
profiles at once (cumulative sums, batched small least squares): a 200 x 1280 window takes some 27 to 36
ms of CPU on one core of a heavily loaded machine, where the flat-plate analysis before this one took 11 to
13 (``bench/tape.py``'s ``cpu_min_ms``).

Defect kinds (:class:`Defect`), each at a point (x, y) in mm in the base frame, with the length of tape
it spans (``length_mm``, from its first profile to its last; 0 for a bend):

- ``"gap"``: a run of profiles between profiles with the course that see no course (at the run's middle);
  a profile with few valid points is missing data, not a gap;
- ``"in_plane_buckle"``: an edge whose curvature passes ``max_curvature_per_mm``;
- ``"out_of_plane_buckle"``: a run of profiles whose course stands off the window's typical thickness by
  more than ``buckle_mm``;
- ``"doubled"``: the same, the run mostly about twice as thick (:data:`DOUBLED_RATIO`);
- ``"course_gap"``: a run of profiles whose gap to a neighbouring course passes ``max_gap_mm``, and
  ``"course_overlap"``: whose overlap with one passes ``max_overlap_mm`` (by more than
  :data:`COURSE_DEADBAND_MM`); both at the middle of the gap or overlap, with ``side`` (``"left"`` or
  ``"right"`` of the path's direction) and ``size_mm`` (the mean gap, or overlap, over the run);
- ``"segmentation_failed"``: the window could not be segmented (at the centroid of its points, or NaN).

Touching courses (no gap, no overlap, no groove between them) show no edge there: that side's edge, and
so the width, cannot be had from the profiles.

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
from scipy.ndimage import median_filter

from vision.errors import VisionError
from vision.profiles import ProfileRecording, windows

CURVATURE_SPAN_MM = 20.0
"""Length of edge (mm along the tape) each local cubic is fitted over: the curvature's resolution. A
window whose tape is shorter than half of it has no curvature (``max_curvature_per_mm`` None)."""

TANGENT_SPAN_MM = 10.0
"""Length of centre line (mm) each local cubic giving the tape's local direction is fitted over."""

DOUBLED_RATIO = (1.75, 2.25)
"""Thickness over the window's typical thickness that reads as two layers of tape."""

STEP_SPAN_PX = 8
"""Points either side of a point over which a step in the height is judged."""

STEP_MM = 0.06
"""The least step in height (mm) that is an edge (a tape, or a tow, is 0.1 to 0.3 mm thick)."""

COURSE_DEADBAND_MM = 0.025
"""A gap (overlap) must pass its limit by this much (the measurement's noise) to be a defect."""

_TRACK_MM = 1.0  # an edge is looked for in the profiles this far along the scan before and after
_TRACK_SLOPE = 0.5  # an edge moves at most this far across per mm along the scan (27 deg)
_RAMP_PX = 2  # points either side of an edge's middle on its ramp (left out of the plateaus' lines)
_MARGIN_PX = 3  # points either side of an edge left out of the surface fit
_FIT_STRIDE = 4  # every this many points of a profile in the surface fit
_MIN_POINTS = 20  # valid points a profile needs
_MAX_ACROSS = 4  # edges of a ply below per profile that the surface fit takes in
_STEADY_MM = 0.12  # an edge further than this off its neighbours' running median is no edge of the course
_STEADY_SPAN_MM = 3.0  # the length of scan that running median is over
_MIN_RUN = 3  # profiles a buckle, a doubled stretch, a course gap or overlap needs
_CHORD_MM = 0.5  # a profile's edge-to-edge chord this far off the window's median is not measured
_GAUSS = np.polynomial.legendre.leggauss(6)  # nodes and weights of the arc lengths' quadrature


@dataclass
class Defect:
    """A flaw: where it is (its middle, base frame mm), and how long a stretch of the tape it spans (0 for a
    bend, placed at its most curved point) over how many profiles; a course gap or overlap also its side
    and size."""

    kind: str  # see the module docstring
    x: float
    y: float
    length_mm: float = 0.0
    profiles: int = 1
    side: str | None = None  # course_gap, course_overlap: "left" or "right" of the path's direction
    size_mm: float | None = None  # course_gap, course_overlap: the mean gap or overlap, mm

    def to_json(self) -> dict:
        def r(v, n):
            return None if v is None else round(float(v), n)

        d = {"kind": self.kind, "x": r(self.x, 2), "y": r(self.y, 2), "length_mm": r(self.length_mm, 2)}
        if self.side is not None:
            d["side"] = self.side
            d["size_mm"] = r(self.size_mm, 4)
        return d


@dataclass
class TapeWindow:
    """The tape geometry over one window of profiles.

    ``profiles_with_tape`` counts the profiles measured: the course seen, both edges located, a thickness.
    ``max_curvature_per_mm`` is None where the window's tape is too short to fit curvature to.
    ``gap_left_mm`` / ``gap_right_mm``: the mean gap to the neighbouring course on that side of the path's
    direction (negative: an overlap), None where no neighbour is seen.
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
    gap_left_mm: float | None = None
    gap_right_mm: float | None = None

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
            "gap_left_mm": r(self.gap_left_mm),
            "gap_right_mm": r(self.gap_right_mm),
            "defects": [d.to_json() for d in self.defects],
        }


# -- each profile in its own frame -----------------------------------------------------------------------
@dataclass
class _Profiles:
    ok: np.ndarray  # (N, P) valid points
    a: np.ndarray  # (N, P) mm along the line from the centroid (0 where not ok)
    h: np.ndarray  # (N, P) height above the centroid (0 where not ok)
    c: np.ndarray  # (N, 3) centroids
    e: np.ndarray  # (N, 2) the line's direction in x-y (towards higher point index)
    rows: np.ndarray  # (N,) profiles with enough points
    pitch: float  # mm between points


def _profiles(points: np.ndarray) -> _Profiles:
    p = points.shape[1]
    q = np.moveaxis(points, 2, 0).copy()  # x, y, z each contiguous (one pass)
    ok = np.isfinite(q.sum(axis=0))
    if not ok.all():
        q[:, ~ok] = 0.0
    x0, y0, z0 = q
    cnt = np.count_nonzero(ok, axis=1).astype(float)
    rows = cnt >= _MIN_POINTS
    safe = np.maximum(cnt, 1.0)
    c = np.stack([x0.sum(axis=1), y0.sum(axis=1), z0.sum(axis=1)], axis=1) / safe[:, None]
    # the line's direction from every eighth point: x and y against the point index
    k = 8 if p >= 160 else 1
    w8 = ok[:, ::k].astype(float)
    j = np.arange(0, p, k, dtype=float)
    jm = (w8 @ j) / np.maximum(w8.sum(axis=1), 1.0)
    dj = w8 * (j[None, :] - jm[:, None])
    sjj = np.maximum(np.einsum("ij,ij->i", dj, dj), 1e-9)
    bx = np.einsum("ij,ij->i", dj, x0[:, ::k]) / sjj
    by = np.einsum("ij,ij->i", dj, y0[:, ::k]) / sjj
    step = np.hypot(bx, by)
    e = np.stack([bx, by], axis=1) / np.maximum(step, 1e-12)[:, None]
    a = x0 * e[:, 0:1]
    a += y0 * e[:, 1:2]
    a -= (c[:, 0] * e[:, 0] + c[:, 1] * e[:, 1])[:, None]
    a[~ok] = 0.0
    z0 -= c[:, 2:3]
    z0[~ok] = 0.0
    pitch = float(np.median(step[rows])) if rows.any() else 1.0
    return _Profiles(ok, a, z0, c, e, rows, max(pitch, 1e-6))


def _solve(m: np.ndarray, v: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Batched small linear systems ``m x = v`` (R, k, k), (R, k) where ``good``; zeros elsewhere."""
    x = np.zeros(v.shape)
    if good.any():
        mg = m[good]
        scale = np.sqrt(np.maximum(np.abs(np.diagonal(mg, axis1=1, axis2=2)), 1e-12))
        ms = mg / scale[:, :, None] / scale[:, None, :]
        ms = ms + 1e-9 * np.eye(m.shape[1])
        x[good] = np.linalg.solve(ms, (v[good] / scale)[..., None])[..., 0] / scale
    return x


def _trend(pr: _Profiles) -> np.ndarray:
    """Per profile the least-squares quadratic in ``a`` of its points (every fourth): all its heights less
    it (N, P)."""
    ok, a, h = pr.ok[:, ::4], pr.a[:, ::4], pr.h[:, ::4]
    w = ok.astype(float)
    pw = [w, w * a]
    for _ in range(3):
        pw.append(pw[-1] * a)
    s = np.stack([q.sum(axis=1) for q in pw], axis=1)  # (N, 5)
    m = s[:, np.add.outer(np.arange(3), np.arange(3))]
    v = np.stack([np.einsum("ij,ij->i", q, h) for q in pw[:3]], axis=1)
    cf = _solve(m, v, pr.rows & (w.sum(axis=1) >= 5))
    a = pr.a
    return pr.h - (cf[:, :1] + a * (cf[:, 1:2] + cf[:, 2:3] * a))


def _steps(pr: _Profiles, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Step candidates (N, P) bool, rising and falling with the point index: local maxima of the mean
    height over :data:`STEP_SPAN_PX` points after a point less that before it, past ``step_mm``."""
    n, p = pr.ok.shape
    k = STEP_SPAN_PX
    r = np.where(pr.ok, _trend(pr), 0.0).astype(np.float32)

    def padded_cumsum(v):  # k zeros, the running sum from 0, and k + 1 copies of the total
        out = np.zeros((n, p + 2 * k + 2), np.float32)
        np.cumsum(v, axis=1, out=out[:, k + 1 : k + 1 + p])
        out[:, k + 1 + p :] = out[:, k + p : k + 1 + p]
        return out

    cw, cr = padded_cumsum(pr.ok.astype(np.float32)), padded_cumsum(r)
    # sums over [j - k, j) and [j + 1, j + 1 + k): the running sum at index i is column k + i
    wl, wr = cw[:, k : k + p] - cw[:, 0:p], cw[:, 2 * k + 1 : 2 * k + 1 + p] - cw[:, k + 1 : k + 1 + p]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = (cr[:, 2 * k + 1 : 2 * k + 1 + p] - cr[:, k + 1 : k + 1 + p]) / wr - (cr[:, k : k + p] - cr[:, 0:p]) / wl
    d[(wl < k / 2) | (wr < k / 2) | ~pr.rows[:, None]] = 0.0
    kern = np.ones((1, 2 * k + 1), np.uint8)
    out = []
    for sign in (1.0, -1.0):
        ds = np.maximum(sign * d, 0.0)
        ds[ds < step_mm] = 0.0
        peak = (ds > 0) & (ds >= cv2.dilate(ds, kern))
        peak[:, 1:] &= ~peak[:, :-1]  # the first of a flat top
        out.append(peak)
    return out[0], out[1]


def _tracked(peaks: np.ndarray, pr: _Profiles) -> np.ndarray:
    """The step candidates that the profile :data:`_TRACK_MM` before or after (along the scan) has too,
    within :data:`_TRACK_SLOPE` times that (an edge along the scan; a ply's edge below at 45 or 90 degrees
    is not; a course's edge beside a gap in it still has the other side), and all of them where the scan
    stood still."""
    n = len(peaks)
    if n < 3:
        return peaks
    step = np.hypot(*(np.diff(pr.c[:, :2], axis=0).T))
    step[~(pr.rows[1:] & pr.rows[:-1])] = 0.0
    dist = np.r_[0.0, np.cumsum(step)]
    r_px = int(np.ceil((0.05 + _TRACK_SLOPE * _TRACK_MM) / pr.pitch))
    dil = cv2.dilate(peaks.view(np.uint8), np.ones((1, 2 * r_px + 1), np.uint8)) > 0
    before = np.searchsorted(dist, dist - _TRACK_MM, side="right") - 1  # the last row that far back (-1: none)
    after = np.searchsorted(dist, dist + _TRACK_MM, side="left")  # the first that far on (n: none)
    has_b, has_a = before >= 0, after < n
    prev = has_b[:, None] & dil[np.clip(before, 0, n - 1)]
    nxt = has_a[:, None] & dil[np.clip(after, 0, n - 1)]
    alone = ~(has_b | has_a)  # the scan stood still over the whole window
    return peaks & (prev | nxt | alone[:, None])


@dataclass
class _Edges:
    """Refined edges: row, position ``a`` along the line, sign (+1 rising with the point index), step (mm),
    the point (3,) at half height."""

    row: np.ndarray
    a: np.ndarray
    sign: np.ndarray
    step: np.ndarray
    xyz: np.ndarray
    tracked: np.ndarray  # an edge along the scan (else: a ply's below, across it)

    def only(self, m: np.ndarray) -> _Edges:
        return _Edges(self.row[m], self.a[m], self.sign[m], self.step[m], self.xyz[m], self.tracked[m])


def _refine(pr: _Profiles, points: np.ndarray, up: np.ndarray, dn: np.ndarray, step_mm: float) -> _Edges:
    p = up.shape[1]
    tracked = _tracked(up, pr) | _tracked(dn, pr)
    ri, ji = np.nonzero(up | dn)
    sign = np.where(up[ri, ji], 1.0, -1.0)
    o = np.lexsort((ji, ri))
    ri, ji, sign = ri[o], ji[o], sign[o]
    c = len(ri)
    same_prev = np.r_[False, ri[1:] == ri[:-1]]
    same_next = np.r_[ri[:-1] == ri[1:], False]
    jprev = np.where(same_prev, np.r_[-(10**6), ji[:-1]], -(10**6))
    jnext = np.where(same_next, np.r_[ji[1:], 10**6], 10**6)
    k, g = STEP_SPAN_PX, _RAMP_PX
    off = np.arange(1, k + 1)
    # plateau lines either side: [j - g - k, j - g) and (j + g, j + g + k], not past the next edge's ramp
    cl = ji[:, None] - g - off[::-1]
    cr = ji[:, None] + g + off
    ml = (cl >= 0) & (cl > (jprev + g)[:, None])
    mr = (cr < p) & (cr < (jnext - g)[:, None])
    cl, cr = np.clip(cl, 0, p - 1), np.clip(cr, 0, p - 1)
    rr = ri[:, None]
    ml &= pr.ok[rr, cl]
    mr &= pr.ok[rr, cr]

    def line(cols, m):
        aa, hh = np.where(m, pr.a[rr, cols], 0.0), np.where(m, pr.h[rr, cols], 0.0)
        sw = m.sum(axis=1).astype(float)
        sa, sh = aa.sum(axis=1), hh.sum(axis=1)
        saa, sah = (aa * aa).sum(axis=1), (aa * hh).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            den = sw * saa - sa * sa
            b = np.where(den > 1e-12, (sw * sah - sa * sh) / den, 0.0)
            a0 = (sh - b * sa) / sw
        return a0, b, sw

    a_l, b_l, n_l = line(cl, ml)
    a_r, b_r, n_r = line(cr, mr)
    # the crossing of half way between the two lines, on the ramp (the points j - g - 3 .. j + g + 3: a run
    # of up to three missing points is bridged)
    cc = np.clip(ji[:, None] + np.arange(-g - 3, g + 4), 0, p - 1)
    okc = pr.ok[rr, cc]
    ac = pr.a[rr, cc]
    f = (pr.h[rr, cc] - 0.5 * (a_l[:, None] + b_l[:, None] * ac + a_r[:, None] + b_r[:, None] * ac)) * sign[:, None]
    found = np.zeros(c, bool)
    lo = np.zeros(c, int)
    hi = np.zeros(c, int)
    last = np.full(c, -1)
    for q in range(cc.shape[1]):
        v = okc[:, q]
        hit = v & ~found & (last >= 0) & (q - last <= 4) & (f[:, q] > 0)
        prev_f = f[np.arange(c), np.maximum(last, 0)]
        hit &= prev_f <= 0
        lo = np.where(hit, last, lo)
        hi = np.where(hit, q, hi)
        found |= hit
        last = np.where(v, q, last)
    i = np.arange(c)
    flo, fhi = f[i, lo], f[i, hi]
    t = np.clip(-flo / np.maximum(fhi - flo, 1e-12), 0.0, 1.0)
    a_e = ac[i, lo] + t * (ac[i, hi] - ac[i, lo])
    p_lo, p_hi = points[ri, cc[i, lo]], points[ri, cc[i, hi]]
    xyz = p_lo + t[:, None] * (p_hi - p_lo)
    step = (a_r + b_r * a_e) - (a_l + b_l * a_e)
    keep = found & (n_l >= 3) & (n_r >= 3) & (step * sign >= step_mm)
    return _Edges(ri[keep], a_e[keep], sign[keep], step[keep], xyz[keep], tracked[ri, ji][keep])


def _dense(edges: _Edges, n: int, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """The edges of one sign as (N, K) positions (NaN padded) and their indices into ``edges`` (-1)."""
    sel = np.flatnonzero(edges.sign == sign)
    rows = edges.row[sel]
    cnt = np.bincount(rows, minlength=n)
    k = max(1, int(cnt.max()) if len(cnt) else 1)
    pos = np.full((n, k), np.nan)
    idx = np.full((n, k), -1)
    start = np.r_[0, np.cumsum(cnt)[:-1]]
    col = np.arange(len(sel)) - start[rows]
    pos[rows, col] = edges.a[sel]
    idx[rows, col] = sel
    return pos, idx


def _pick(pos, idx, mask, largest: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per row the position (NaN) and edge index (-1) of the least (largest) ``pos`` where ``mask``."""
    with np.errstate(invalid="ignore"):
        v = np.where(mask, pos, -np.inf if largest else np.inf)
    k = np.argmax(v, axis=1) if largest else np.argmin(v, axis=1)
    r = np.arange(len(pos))
    got = np.isfinite(v[r, k])
    return np.where(got, pos[r, k], np.nan), np.where(got, idx[r, k], -1)


@dataclass
class _Course:
    lo: np.ndarray  # (N,) a of the course's edge towards lower point indices (NaN)
    hi: np.ndarray
    lo_i: np.ndarray  # edge indices (-1)
    hi_i: np.ndarray
    bur_lo: np.ndarray  # a of a neighbour's edge under the course (an overlap) on the low side (NaN)
    bur_hi: np.ndarray
    nb_lo: np.ndarray  # a of a neighbour's edge across a gap on the low side (NaN)
    nb_hi: np.ndarray
    nb_lo_i: np.ndarray
    nb_hi_i: np.ndarray
    bur_lo_i: np.ndarray
    bur_hi_i: np.ndarray


def _course(edges: _Edges, n: int, a_c: np.ndarray) -> _Course:
    """The current course on each profile: the rising edge nearest below ``a_c`` (the planned centre) and the
    falling edge nearest above it; falling edges between the first and ``a_c`` and rising ones between
    ``a_c`` and the second are neighbours' edges under it; beyond them, the neighbours across gaps."""
    up, up_i = _dense(edges, n, 1.0)
    dn, dn_i = _dense(edges, n, -1.0)
    ac = a_c[:, None]
    with np.errstate(invalid="ignore"):
        lo, lo_i = _pick(up, up_i, up < ac, True)
        hi, hi_i = _pick(dn, dn_i, dn > ac, False)
        bur_lo, bur_lo_i = _pick(dn, dn_i, (dn > lo[:, None]) & (dn < ac), False)
        bur_hi, bur_hi_i = _pick(up, up_i, (up < hi[:, None]) & (up > ac), True)
        nb_lo, nb_lo_i = _pick(dn, dn_i, dn < lo[:, None], True)
        nb_hi, nb_hi_i = _pick(up, up_i, up > hi[:, None], False)
    return _Course(lo, hi, lo_i, hi_i, bur_lo, bur_hi, nb_lo, nb_hi, nb_lo_i, nb_hi_i, bur_lo_i, bur_hi_i)


def _steady(cs: _Course, a_c: np.ndarray, pr: _Profiles) -> _Course:
    """The course without the edges that jump off those of the profiles around them (a ply's edge below
    crossing the course's, taken for it): more than :data:`_STEADY_MM` from their running median over
    :data:`_STEADY_SPAN_MM` along the scan."""
    step = np.hypot(*(np.diff(pr.c[:, :2], axis=0).T))
    adv = float(np.median(step)) if len(step) else 0.0
    size = int(min(len(a_c), max(3, round(_STEADY_SPAN_MM / max(adv, 1e-3))))) | 1
    if size < 3:
        return cs
    for name in ("lo", "hi"):
        v = getattr(cs, name) - a_c
        ok = np.flatnonzero(np.isfinite(v))
        if len(ok) < 3:
            continue
        med = median_filter(v[ok], size=min(size, len(ok) | 1), mode="nearest")
        bad = ok[np.abs(v[ok] - med) > _STEADY_MM]
        getattr(cs, name)[bad] = np.nan
        getattr(cs, f"{name}_i")[bad] = -1
    return cs


def _surface(pr: _Profiles, cs: _Course, across: _Edges | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per profile the surface under the course and the course's height above it (module docstring, step
    5): coefficients (N, 3) of ``c0 + c1 a + c2 a^2``, the thickness (N,) along the surface's normal
    across (NaN where the tool is not seen beside it), and whether the fit was had."""
    sl = slice(None, None, _FIT_STRIDE)
    a, h, ok = pr.a[:, sl], pr.h[:, sl], pr.ok[:, sl]
    m = _MARGIN_PX * pr.pitch
    lo, hi = cs.lo[:, None], cs.hi[:, None]
    with np.errstate(invalid="ignore"):
        course = (a > lo + m) & (a < hi - m)
        # the neighbours' tops either side: under the course (an overlap) or across a gap; each its own height
        bl, nl, bh, nh = cs.bur_lo[:, None], cs.nb_lo[:, None], cs.bur_hi[:, None], cs.nb_hi[:, None]
        nb_lo = (np.isfinite(bl) & (a < bl - m)) | (np.isfinite(nl) & (a < nl - m))
        nb_hi = (np.isfinite(bh) & (a > bh + m)) | (np.isfinite(nh) & (a > nh + m))
        nb = nb_lo | nb_hi
        near = np.zeros(a.shape, bool)
        for e in (lo, hi, bl, nl, bh, nh):
            near |= np.abs(a - e) < m
        # the edges of a ply below crossing the profile: a step each, of its own height, in the surface
        steps = []
        if across is not None and len(across.a):
            pos, _ = _dense(across, len(a), 1.0)
            neg, _ = _dense(across, len(a), -1.0)
            allp = np.sort(np.concatenate([pos, neg], axis=1), axis=1)[:, :_MAX_ACROSS]
            for k in range(allp.shape[1]):
                e = allp[:, k : k + 1]
                if not np.isfinite(e).any():
                    continue
                near |= np.abs(a - e) < m
                steps.append(np.where(np.isfinite(e), (a > e).astype(float), 0.0))
    use = ok & ~near & pr.rows[:, None] & np.isfinite(cs.lo)[:, None] & np.isfinite(cs.hi)[:, None]
    base = use & ~course & ~nb
    w = use.astype(float)
    fitted = (course & use).sum(axis=1) >= 10  # the surface's shape, from the course and what is beside it
    good = fitted & (base.sum(axis=1) >= 3)  # and its height: the tool seen
    cols = [np.ones(a.shape), a, a * a, course.astype(float), nb_lo.astype(float), nb_hi.astype(float)]
    unused = [None, None, None, None, (nb_lo & use).sum(axis=1) < 6, (nb_hi & use).sum(axis=1) < 6]
    for st in steps:
        cols.append(st)
        unused.append(None)
    k = len(cols)
    cf = np.zeros((len(a), k))

    def fit(rows, w):
        """The weighted least squares of the profiles ``rows``: coefficients (R, k)."""
        c_, w_, h_ = [c[rows] for c in cols], w[rows], h[rows]
        wc = [w_ * c for c in c_]
        mm = np.empty((len(w_), k, k))
        for i in range(k):  # the normal equations, from row sums
            for j in range(i, k):
                mm[:, i, j] = mm[:, j, i] = np.einsum("ij,ij->i", wc[i], c_[j])
        vv = np.stack([np.einsum("ij,ij->i", c, h_) for c in wc], axis=-1)
        for i, u in enumerate(unused):
            if u is not None:
                mm[u[rows], i, i] += 1.0  # no such neighbour: its height unused
        for i in range(6, k):
            mm[:, i, i] += 1e-6  # a step a profile does not have
        return _solve(mm, vv, fitted[rows])

    every = np.arange(len(a))
    cf = fit(every, w)
    model = cf[:, 0:1] + cf[:, 1:2] * cols[1] + cf[:, 2:3] * cols[2]
    for i in range(3, k):
        model += cf[:, i : i + 1] * cols[i]
    res = np.abs(h - model)
    r_use = res[use][::3]  # a third of them: the scale needs no more
    scale = max(1.4826 * float(np.median(r_use)), 0.002) if len(r_use) else 0.002
    # reweighted (Huber) where a profile has points off the fit: the others are already its solution
    off = np.flatnonzero((use & (res > 4.0 * scale)).sum(axis=1) > 0)
    if len(off):
        w = np.where(use, np.minimum(1.0, 2.0 * scale / np.maximum(res, 1e-12)), 0.0)
        cf[off] = fit(off, w)
    mid = 0.5 * (cs.lo + cs.hi)
    slope = cf[:, 1] + 2.0 * cf[:, 2] * mid
    thick = np.where(good, cf[:, 3] / np.sqrt(1.0 + slope**2), np.nan)
    return cf[:, :3], thick, good


def _arc(cf: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The arc length (N,) of the surface ``c0 + c1 a + c2 a^2`` (coefficients (N, 3)) from ``lo`` to ``hi``
    (signed: negative where ``hi < lo``)."""
    xg, wg = _GAUSS
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    aa = mid[:, None] + half[:, None] * xg[None, :]
    d = cf[:, 1:2] + 2.0 * cf[:, 2:3] * aa
    return half * (np.sqrt(1.0 + d * d) @ wg)


def _arc_ratio(cf: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The arc length of the surface ``c0 + c1 a + c2 a^2`` from ``lo`` to ``hi`` over its chord (N,)."""
    arc = _arc(cf, lo, hi)
    f = lambda x: cf[:, 1] * x + cf[:, 2] * x * x  # noqa: E731
    chord = np.hypot(hi - lo, f(hi) - f(lo))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(chord > 0, arc / chord, 1.0)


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


def _centre_on_line(pr: _Profiles, path: np.ndarray | None, p: int) -> tuple[np.ndarray, np.ndarray]:
    """Per profile where the planned centre line crosses it (``a``, mm; the line's middle without a path)
    and whether increasing ``a`` goes to the left of the path's direction (+1, else -1)."""
    n = len(pr.c)
    if path is not None:
        off0 = _signed_offset(pr.c[:, :2], path)
        off1 = _signed_offset(pr.c[:, :2] + pr.e, path)
        slope = np.asarray(off1 - off0, float)
        ok = np.abs(slope) > 0.2
        a_c = np.where(ok, -np.asarray(off0) / np.where(ok, slope, 1.0), 0.0)
        return a_c, np.where(slope >= 0, 1.0, -1.0)
    # the middle of the line: a is (nearly) linear in the point index
    j = np.arange(p, dtype=float)
    w = pr.ok.astype(float)
    cnt = np.maximum(w.sum(axis=1), 1.0)
    jm = (w @ j) / cnt
    dj = np.where(pr.ok, j[None] - jm[:, None], 0.0)
    b = np.einsum("ij,ij->i", dj, pr.a) / np.maximum(np.einsum("ij,ij->i", dj, dj), 1e-9)
    a_c = b * ((p - 1) / 2.0 - jm)
    side = np.ones(n)
    rows = np.flatnonzero(pr.rows)
    if len(rows) >= 2:
        d = pr.c[rows[-1], :2] - pr.c[rows[0], :2]
        if np.linalg.norm(d) > 1.0:
            left = np.array([-d[1], d[0]])
            side[:] = 1.0 if float(np.median(pr.e[rows] @ left)) >= 0 else -1.0
    return a_c, side


def analyse_window(
    t: np.ndarray,
    points: np.ndarray,
    path: np.ndarray | None = None,
    max_curvature_per_mm: float = 0.002,
    buckle_mm: float = 0.05,
    max_gap_mm: float = 0.76,
    max_overlap_mm: float = 0.0,
    step_mm: float = STEP_MM,
) -> TapeWindow:
    """The tape geometry of one window: ``t`` (N,) s, ``points`` (N, P, 3) mm (NaN: nothing seen).

    ``path`` is the planned centre line as (M, 3) mm points; without it the lateral offset is against
    the course's own least-squares line (so it is 0 on average, and only its spread means something), and
    the current course is the one under the laser line's middle. ``max_curvature_per_mm`` is the edge
    curvature past which an in-plane buckle is reported, ``buckle_mm`` how far a profile's course may stand
    off the window's typical thickness, ``max_gap_mm`` and ``max_overlap_mm`` the gap and overlap to a
    neighbouring course past which a ``course_gap`` or ``course_overlap`` is reported, ``step_mm`` the least
    height of an edge.
    """
    t, points = _window_arrays(t, points)
    if path is not None:
        path = np.asarray(path, float)
        if path.ndim != 2 or path.shape[1] not in (2, 3) or len(path) < 2:
            raise VisionError(f"tape: a path needs at least two (x, y[, z]) points, got shape {path.shape}")
    n, p = points.shape[:2]
    win = TapeWindow(float(t[0]), float(t[-1]), None, None, None, None, profiles=n)
    pr = _profiles(points)
    if not pr.rows.any():
        win.defects.append(Defect("segmentation_failed", float("nan"), float("nan")))
        return win
    up, dn = _steps(pr, step_mm)
    every = _refine(pr, points, up, dn, step_mm)
    a_c, side = _centre_on_line(pr, path, p)
    edges = every.only(every.tracked)
    raw = _course(edges, n, a_c)
    seen = np.isfinite(raw.lo) | np.isfinite(raw.hi)  # the course seen (a gap where not)
    cs = _steady(raw, a_c, pr)
    cf, thick, _ = _surface(pr, cs, every.only(~every.tracked))
    edges = _to_foot(edges, cf, pr)
    _moved(cs, edges)
    # where the tool is not seen beside the course (neighbours touching or overlapping it, or narrow gaps)
    # the steps at its own edges give its thickness
    thick = np.where(np.isfinite(thick), thick, _edge_thickness(edges, cs, cf))
    both = np.isfinite(cs.lo) & np.isfinite(cs.hi)
    nan3 = np.full(3, np.nan)
    left = np.where((cs.lo_i >= 0)[:, None], edges.xyz[np.maximum(cs.lo_i, 0)] if len(edges.a) else nan3, np.nan)
    right = np.where((cs.hi_i >= 0)[:, None], edges.xyz[np.maximum(cs.hi_i, 0)] if len(edges.a) else nan3, np.nan)
    ok = both & np.isfinite(thick)
    win.profiles_with_tape = int(ok.sum())
    good, failed = _consistent_profiles(points, left, right, ok)
    if failed is not None:
        win.defects.append(failed)
        return win
    centre = _arc_middle(pr, cf, cs)
    gaps = _gaps(points, pr.rows, seen)
    stand_off, buckles = _thickness_defects(thick, good, centre, buckle_mm)
    win.defects.extend(buckles)
    win.defects.extend(gaps)  # listed after the buckles
    course_defects = _neighbours(win, cs, edges, cf, side, good, max_gap_mm, max_overlap_mm)
    flat = good & ~stand_off
    if not flat.any():
        win.defects.extend(course_defects)
        return win
    # the thickness along the surface's normal: across it from the fit, along it from the centre line's rise
    fl = np.flatnonzero(flat)
    cpts = centre[fl, :2]
    mean, d, nrm = _tape_axes(cpts, (right - left)[fl, :2])
    s_fl = (cpts - mean) @ d
    rise = _along_slope(s_fl, centre[fl, 2])
    win.thickness_mm = float(np.mean(thick[fl] / np.sqrt(1.0 + rise**2)))
    # the width across the tape's local direction (eq. 1), along the surface (the arc over the chord)
    ratio = _arc_ratio(cf[fl], cs.lo[fl], cs.hi[fl])
    win.width_mm = float(np.mean(ratio * _across((right - left)[fl], s_fl, (cpts - mean) @ nrm, d, nrm)))
    win.max_curvature_per_mm, bends = _in_plane_buckles(
        (left[fl, :2], right[fl, :2]), mean, d, nrm, max_curvature_per_mm
    )
    win.defects.extend(bends)
    win.defects.extend(course_defects)
    if path is not None:
        win.lateral_offset_mm = float(np.mean(_signed_offset(cpts, path)))
    else:
        win.lateral_offset_mm = float(np.mean((cpts - mean) @ nrm))
    return win


def _to_foot(edges: _Edges, cf: np.ndarray, pr: _Profiles) -> _Edges:
    """Each edge moved from its point at half height to its foot on the fitted surface along the surface's
    normal (a layer lies along the normal: on a tilted or curved tool its edge's top is off its foot)."""
    r = edges.row
    c = cf[r]
    f = c[:, 0] + c[:, 1] * edges.a + c[:, 2] * edges.a**2
    d = c[:, 1] + 2.0 * c[:, 2] * edges.a
    height = edges.xyz[:, 2] - pr.c[r, 2] - f
    da = np.where(np.isfinite(height), height * d / (1.0 + d * d), 0.0)
    xyz = edges.xyz.copy()
    xyz[:, :2] += da[:, None] * pr.e[r]
    xyz[:, 2] += d * da - height  # onto the surface
    return _Edges(r, edges.a + da, edges.sign, edges.step, xyz, edges.tracked)


def _arc_middle(pr: _Profiles, cf: np.ndarray, cs: _Course) -> np.ndarray:
    """Per profile the course's middle (N, 3): half way along the fitted surface from one edge to the other
    (on a tilted or curved tool not the middle of the chord)."""
    with np.errstate(invalid="ignore"):
        half = 0.5 * _arc(cf, cs.lo, cs.hi)
        a = 0.5 * (cs.lo + cs.hi)
        for _ in range(2):
            d = cf[:, 1] + 2.0 * cf[:, 2] * a
            a = a - (_arc(cf, cs.lo, a) - half) / np.sqrt(1.0 + d * d)
    f = cf[:, 0] + cf[:, 1] * a + cf[:, 2] * a * a
    return np.stack([pr.c[:, 0] + a * pr.e[:, 0], pr.c[:, 1] + a * pr.e[:, 1], pr.c[:, 2] + f], axis=1)


def _moved(cs: _Course, edges: _Edges) -> None:
    """The course's edges at the (moved) positions of ``edges`` (the same edges, by index)."""
    for name in ("lo", "hi", "bur_lo", "bur_hi", "nb_lo", "nb_hi"):
        i = getattr(cs, f"{name}_i")
        v = np.full(len(i), np.nan)
        if len(edges.a):
            v = np.where(i >= 0, edges.a[np.maximum(i, 0)], np.nan)
        setattr(cs, name, v)


def _edge_thickness(edges: _Edges, cs: _Course, cf: np.ndarray) -> np.ndarray:
    """Per profile the course's thickness from the steps at its two edges (along the surface's normal)."""
    out = np.full(len(cs.lo), np.nan)
    both = (cs.lo_i >= 0) & (cs.hi_i >= 0)
    if not both.any() or not len(edges.a):
        return out
    st = 0.5 * (np.abs(edges.step[np.maximum(cs.lo_i, 0)]) + np.abs(edges.step[np.maximum(cs.hi_i, 0)]))
    slope = cf[:, 1] + cf[:, 2] * (cs.lo + cs.hi)
    return np.where(both, st / np.sqrt(1.0 + slope**2), np.nan)


def _along_slope(s: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The rise ``dz/ds`` of the centre line at each of its points (least-squares cubics over
    :data:`TANGENT_SPAN_MM`; a line for a short stretch; 0 for a single point)."""
    if len(s) < 2 or np.ptp(s) < 0.5:
        return np.zeros(len(s))
    o = np.argsort(s)
    out = np.empty(len(s))
    out[o] = _local_slopes(s[o], z[o] - z.mean(), TANGENT_SPAN_MM)
    return out


def _neighbours(win: TapeWindow, cs: _Course, edges: _Edges, cf, side, good, max_gap_mm, max_overlap_mm):
    """The gaps (negative: overlaps) to the neighbouring courses, along the fitted surface, per side of the
    path's direction, into ``win``; ``course_gap`` / ``course_overlap`` defects for runs of profiles past
    the limits."""
    with np.errstate(invalid="ignore"):
        gap_lo = np.where(np.isfinite(cs.bur_lo), -_arc(cf, cs.lo, cs.bur_lo), _arc(cf, cs.nb_lo, cs.lo))
        gap_hi = np.where(np.isfinite(cs.bur_hi), -_arc(cf, cs.bur_hi, cs.hi), _arc(cf, cs.hi, cs.nb_hi))
    # the middle of each gap or overlap: between the course's edge and the neighbour's
    xyz = edges.xyz if len(edges.a) else np.full((1, 3), np.nan)

    def pt(i):
        return np.where((i >= 0)[:, None], xyz[np.maximum(i, 0)], np.nan)

    lo_pt, hi_pt = pt(cs.lo_i), pt(cs.hi_i)
    other_lo = np.where((cs.bur_lo_i >= 0)[:, None], pt(cs.bur_lo_i), pt(cs.nb_lo_i))
    other_hi = np.where((cs.bur_hi_i >= 0)[:, None], pt(cs.bur_hi_i), pt(cs.nb_hi_i))
    # "lo" (towards lower point indices) is the right side where increasing a goes left
    left_is_hi = side > 0
    out = []
    for name in ("left", "right"):
        hi_side = left_is_hi if name == "left" else ~left_is_hi
        g = np.where(hi_side, gap_hi, gap_lo)
        mid = np.where(hi_side[:, None], 0.5 * (hi_pt + other_hi), 0.5 * (lo_pt + other_lo))
        m = good & np.isfinite(g)
        setattr(win, f"gap_{name}_mm", float(np.mean(g[m])) if m.any() else None)
        with np.errstate(invalid="ignore"):
            for kind, bad in (
                ("course_gap", g > max_gap_mm + COURSE_DEADBAND_MM),
                ("course_overlap", -g > max_overlap_mm + COURSE_DEADBAND_MM),
            ):
                hit = bad & m
                for run in _runs(hit | ~m):  # profiles not measured between bridge a stretch, not ending it
                    run = run[hit[run]]
                    if len(run) < _MIN_RUN:
                        continue
                    d = _stretch_defect(kind, mid[run])
                    d.side, d.size_mm = name, float(np.mean(np.abs(g[run])))
                    out.append(d)
    return out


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
    """The profiles measured (``ok``) whose edge-to-edge chord is within :data:`_CHORD_MM` of the median
    one, or a "segmentation_failed" defect when fewer than half the profiles are measured, or than half of
    those are within 20 % of it."""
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
    # measured: within 0.5 mm of the median (a tape's width varies by far less; a ply's edge below taken
    # for the course's, or a neighbour's, does not)
    return good & (np.abs(chord - med) < _CHORD_MM), None


def _gaps(points: np.ndarray, rows: np.ndarray, seen: np.ndarray) -> list[Defect]:
    """Gaps: runs of profiles (with enough points: ``rows``) between profiles that see the course and
    do not see it."""
    n = len(seen)
    if not seen.any():
        return []
    first, last = np.flatnonzero(seen)[[0, -1]]
    inside = np.zeros(n, bool)
    inside[first + 1 : last] = True
    gaps = []
    for run in _runs(rows & ~seen & inside):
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
        if len(run) < _MIN_RUN:  # one or two profiles: noise (a ply's edge below at the course's), not a buckle
            continue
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
    max_gap_mm: float = 0.76,
    max_overlap_mm: float = 0.0,
) -> RecordingAnalysis:
    """Every window of ``window_s`` of a recording (:func:`vision.profiles.windows`) analysed against the
    planned centre line ``path`` (or, without it, the tape's own line) by :func:`analyse_window`."""
    slices = windows(recording.t, window_s)
    return RecordingAnalysis(
        slices,
        [
            analyse_window(
                recording.t[w], recording.points[w], path, max_curvature_per_mm, buckle_mm, max_gap_mm, max_overlap_mm
            )
            for w in slices
        ],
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
