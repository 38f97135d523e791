"""Fibre orientation from image texture: the weave's lattice (default) and the paper's histogram of oriented
gradients (the baseline, ``hog``).

**The histogram (``hog``, after the composite digital twin paper).** A yarn's edges run along the yarn, so
the image gradients across a patch of textile point *across* the fibres: the peaks of a histogram of
gradient orientations, weighted by magnitude, give the fibre systems, each 90 degrees from its peak; their
number is the number of fibre systems (1 unidirectional, 2 woven, 3 triaxial). OpenCV 5 has no
HOGDescriptor: the histogram is computed here from Scharr gradients. Each peak is refined well below the bin
width with the structure tensor of the pixels that voted for it (the dominant orientation of their
gradients, a closed form), so the result does not depend on the bins.

**The lattice (:func:`lattice_directions_stack`).** The histogram alone takes float boundaries, a twill's
diagonal, a satin's binding points, the diagonals of a checkerboard of floats and stitching threads for
fibre systems. A woven pattern is a function of its yarns' indices, so its power spectrum lies on a
lattice; along the normal of a fibre system that lattice holds only the yarn frequency (1 / spacing) and
its harmonics, while the floats' coarser patterns lie off those lines or below the yarn frequency. So:

1. the histogram's peaks (low thresholds: up to 6) are the candidate systems;
2. the power spectrum of each element's window (1.5 elements, Hann-windowed, zero-padded) is read along
   each candidate's normal; the view's yarn frequency is a vote of the candidates' fundamentals, weighted
   by the gradients behind them, and each patch's is its strongest candidate's near that (where stitching
   threads' comb hid the yarns from that vote, their clean fundamentals, counted once each, show the
   yarns' frequency well beyond it, and a view that reads one system there is read at it);
3. a candidate is a system when its line has its peak in the band about the yarn frequency and stays
   clean below it (``PEAKNESS``); the second system of a weave is the strongest other clean line at least
   ``MIN_WOVEN_DEG`` from the first, searched also about 90 degrees from it in the spectrum (a satin's
   faint second system), down to ``MIN_POWER`` of the first (with a lower confidence); three strong
   candidates 40-80 degrees apart, each with its peak in the band, are a braid (its cyclic interlacing puts
   peaks at a third of the yarn frequency on its lines);
4. the angles are the histogram's structure-tensor refinement about the chosen directions; each result
   carries the yarn spacing found. Where the lattice shows nothing clean, the histogram's reading stands,
   held to the number of systems most of the view's lattice readings agree on.

Angles are in degrees in (-90, 90], counter-clockwise from the patch's x axis (image columns) towards
its -y axis (image rows up), i.e. as seen with y up; this module works on rectified patches, whose axes
the caller defines (:mod:`vision.fibre` users map them to the element's tangent plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft
from scipy.ndimage import convolve1d, map_coordinates, minimum_filter1d

from vision.errors import VisionError

BINS = 180  # one degree a bin over [0, 180)
#: the blur before the gradients, pixels: just enough to tame pixel noise; more rounds the corners of a
#: weave's floats, whose gradients then pull the peaks towards the twill line (measured: 0.5 px halves the
#: bias of 0.8 px on a rendered 2/2 twill at 7.6 px a yarn)
BLUR_PX = 0.5
#: a peak counts when its prominence is at least this fraction of the most prominent peak's
MIN_PROMINENCE = 0.2


@dataclass(frozen=True)
class FibreResult:
    """The fibre systems seen in a patch: their number, directions (deg, (-90, 90]) and a confidence (0-1)."""

    n_systems: int
    angles_deg: tuple[float, ...]
    confidence: float
    peaks: tuple[float, ...] = ()  # the peaks' heights, as fractions of the histogram's mass
    spacing_px: float | None = None  # the yarn spacing the lattice method found (pixels of the patch)


def _wrap90(a: np.ndarray | float) -> np.ndarray | float:
    """An axial angle (deg) in (-90, 90]."""
    return 90.0 - np.mod(90.0 - np.asarray(a, float), 180.0)


def gradients(patch: np.ndarray, blur_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The image gradient ``(gx, gy)`` at every pixel, float32, with y up (Scharr after a light blur)."""
    img = np.asarray(patch)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    img = img.astype(np.float32)
    blur_px = BLUR_PX if blur_px is None else blur_px
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    # Scharr, not Sobel: its orientation error is far smaller away from the axes (Sobel's reaches 0.5 deg)
    gx = cv2.Scharr(img, cv2.CV_32F, 1, 0)
    gy = cv2.Scharr(img, cv2.CV_32F, 0, 1)
    np.negative(gy, out=gy)  # y up
    return gx, gy


def gradient_orientations(patch: np.ndarray, blur_px: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Orientation (deg in [0, 180), counter-clockwise with y up) and magnitude of the gradient at every pixel."""
    gx, gy = gradients(patch, blur_px)
    return np.degrees(np.arctan2(gy, gx)) % 180.0, cv2.magnitude(gx, gy)


def _smooth(hist: np.ndarray, smooth_bins: float) -> np.ndarray:
    """Circular Gaussian smoothing of histograms along their last axis."""
    if smooth_bins <= 0:
        return hist
    k = np.arange(-int(4 * smooth_bins), int(4 * smooth_bins) + 1)
    kernel = np.exp(-0.5 * (k / smooth_bins) ** 2)
    return convolve1d(hist, kernel / kernel.sum(), axis=-1, mode="wrap")


def _histograms(gx: np.ndarray, gy: np.ndarray, smooth_bins: float, weight: np.ndarray | None = None):
    """Per patch of a stack of gradients (E, h, w): the smoothed, normalised magnitude-weighted histogram of
    their orientations (E, BINS), and per bin the structure tensor's terms ``2 gx gy`` and ``gx**2 - gy**2``
    (i.e. ``|g|**2 (sin, cos)(2 angle)``, exact: the bins only decide which pixels a peak gathers)."""
    e = gx.shape[0]
    gx = np.ascontiguousarray(gx, np.float32).reshape(-1)
    gy = np.ascontiguousarray(gy, np.float32).reshape(-1)
    ang = cv2.phase(gx, gy, angleInDegrees=True).reshape(-1)  # about 0.3 deg: enough to pick 1 deg bins
    mag = cv2.magnitude(gx, gy).reshape(-1).astype(np.float64)
    w = np.ones_like(mag) if weight is None else np.ascontiguousarray(weight, np.float64).reshape(-1)
    b = (ang * (BINS / 180.0)).astype(np.int64) % BINS
    key = b + BINS * np.repeat(np.arange(e), gx.size // max(e, 1))
    hist = np.bincount(key, mag * w, e * BINS).reshape(e, BINS)
    gx64, gy64 = gx.astype(np.float64), gy.astype(np.float64)
    s2 = np.bincount(key, 2.0 * gx64 * gy64 * w, e * BINS).reshape(e, BINS)
    c2 = np.bincount(key, (gx64 * gx64 - gy64 * gy64) * w, e * BINS).reshape(e, BINS)
    energy = np.bincount(key, (gx64 * gx64 + gy64 * gy64) * w, e * BINS).reshape(e, BINS)
    hist = _smooth(hist, smooth_bins)
    total = hist.sum(axis=1, keepdims=True)
    return np.divide(hist, total, out=np.zeros_like(hist), where=total > 0), s2, c2, energy


def orientation_histogram(patch: np.ndarray, smooth_bins: float = 2.0) -> np.ndarray:
    """The magnitude-weighted histogram of gradient orientations (``BINS`` bins over [0, 180)), circularly
    smoothed, normalised to sum 1. Border pixels (where Scharr sees the padding) are left out."""
    gx, gy = gradients(patch)
    return _histograms(gx[None, 2:-2, 2:-2], gy[None, 2:-2, 2:-2], smooth_bins)[0][0]


def _analyse(
    gx: np.ndarray,
    gy: np.ndarray,
    weight: np.ndarray | None,
    max_systems: int,
    min_fraction: float,
    min_separation_deg: float,
    min_contrast: float,
    refine_window_deg: float,
    smooth_bins: float = 2.0,
    min_prominence: float = MIN_PROMINENCE,
) -> list[FibreResult]:
    """The fibre systems of every patch of a stack of gradients (E, h, w)."""
    hist, s2, c2, energy = _histograms(gx, gy, smooth_bins, weight)
    cand = _peak_candidates(hist, min_fraction, min_separation_deg, min_contrast, min_prominence)
    kept = _separated_peaks(hist, cand, max_systems, min_separation_deg)
    pr = np.array([r for r in range(len(kept)) for _ in kept[r]], dtype=np.int64)
    pc = np.array([c for r in range(len(kept)) for c in kept[r]], dtype=np.int64)
    angles = _refined_angles(s2, c2, energy, pr, pc, min_separation_deg, refine_window_deg)
    n = np.array([len(k) for k in kept])
    confidence = _confidence(hist, pr, pc, n, min_separation_deg)
    return _results(n, angles, hist[pr, pc], confidence)


def _peak_candidates(
    hist: np.ndarray, min_fraction: float, min_separation_deg: float, min_contrast: float, min_prominence: float
) -> np.ndarray:
    """Which bins of histograms (E, BINS) are peaks: high enough, prominent enough, in a textured patch (E, BINS)."""
    top = hist.max(axis=1)
    textured = (top > 0) & (top >= min_contrast / BINS)
    # candidate peaks: circular local maxima above the fraction of their histogram's highest
    cand = (hist >= np.roll(hist, 1, axis=1)) & (hist > np.roll(hist, -1, axis=1))
    cand &= (hist >= min_fraction * top[:, None]) & textured[:, None]
    # and prominent: standing above the lower of the histogram's minima within half the separation on either
    # side. A weave's crossings give broad low humps between its systems' peaks (strongest on the diagonals
    # of a plain weave seen blurred); a fibre system's peak is narrow and stands out
    half_reach = max(1, int(min_separation_deg / 4.0 * BINS / 180.0))
    centred = minimum_filter1d(hist, 2 * half_reach + 1, axis=1, mode="wrap")  # min over [c - r, c + r]
    left = np.roll(centred, half_reach + 1, axis=1)  # min over [c - 2r - 1, c - 1]
    right = np.roll(centred, -(half_reach + 1), axis=1)  # min over [c + 1, c + 2r + 1]
    prominence = hist - np.maximum(left, right)
    cand &= prominence >= min_prominence * np.max(np.where(cand, prominence, 0.0), axis=1, keepdims=True)
    return cand


def _separated_peaks(hist: np.ndarray, cand: np.ndarray, max_systems: int, min_separation_deg: float):
    """Per patch, the bins of its highest candidate peaks (at most ``max_systems``, ``min_separation_deg`` apart)."""
    rows, cols = np.nonzero(cand)
    order = np.lexsort((-hist[rows, cols], rows))  # by patch, highest first
    sep_bins = min_separation_deg * BINS / 180.0
    kept: list[list[int]] = [[] for _ in range(hist.shape[0])]
    for r, c in zip(rows[order].tolist(), cols[order].tolist(), strict=True):
        mine = kept[r]
        if len(mine) < max_systems and all(min(abs(c - j), BINS - abs(c - j)) >= sep_bins for j in mine):
            mine.append(c)
    return kept


def _refined_angles(s2, c2, energy, pr: np.ndarray, pc: np.ndarray, min_separation_deg: float, refine_window_deg):
    """The fibre direction (deg, (-90, 90]) of each peak (P,) at bin ``pc`` of patch ``pr``, from its gradients."""
    # each peak refined by the structure tensor of the gradients that voted close to it: their dominant
    # axial orientation in closed form (a wider window lets the other systems' and the crossings'
    # gradients pull the estimate to one side)
    half = int(min(min_separation_deg / 2.0, refine_window_deg) * BINS / 180.0)
    idx = (pc[:, None] + np.arange(-half, half + 1)[None, :]) % BINS
    # the gradients under the peak, less a straight baseline through the window's ends: what lies under a
    # peak from its neighbours (the other systems' flanks, a twill's diagonal steps) pulls the estimate
    en = energy[pr[:, None], idx]
    left, right = en[:, :2].mean(axis=1), en[:, -2:].mean(axis=1)
    ramp = np.linspace(0.0, 1.0, 2 * half + 1)[None, :]
    base = left[:, None] + (right - left)[:, None] * ramp
    keep = np.clip(en - base, 0.0, None) / np.maximum(en, 1e-12)
    refined = 0.5 * np.degrees(
        np.arctan2((s2[pr[:, None], idx] * keep).sum(axis=1), (c2[pr[:, None], idx] * keep).sum(axis=1))
    )
    return _wrap90(refined + 90.0)  # fibres run across their gradients


def _confidence(hist: np.ndarray, pr: np.ndarray, pc: np.ndarray, n: np.ndarray, min_separation_deg: float):
    """Per patch (E,), 0-1: how much of the histogram its ``n`` (E,) peaks explain, against a flat histogram."""
    e = hist.shape[0]
    span = np.round(np.arange(-min_separation_deg / 2, min_separation_deg / 2) * BINS / 180.0).astype(np.int64)
    explained = np.bincount(pr, hist[pr[:, None], (pc[:, None] + span[None, :]) % BINS].sum(axis=1), e)
    flat = n * min_separation_deg / 180.0
    return np.clip((explained - flat) / np.maximum(1.0 - flat, 1e-9), 0.0, 1.0)


def _results(n: np.ndarray, angles: np.ndarray, heights: np.ndarray, confidence: np.ndarray) -> list[FibreResult]:
    """One :class:`FibreResult` a patch, from its ``n`` (E,) peaks' angles and heights (P,, patch by patch)."""
    out: list[FibreResult] = []
    at = 0
    for r in range(len(n)):
        k = n[r]
        if k == 0:
            out.append(FibreResult(0, (), 0.0))
            continue
        a, h = angles[at : at + k], heights[at : at + k]
        at += k
        o = np.argsort(a)
        out.append(
            FibreResult(
                int(k),
                tuple(round(float(x), 4) for x in a[o]),
                round(float(confidence[r]), 4),
                tuple(round(float(x), 5) for x in h[o]),
            )
        )
    return out


def fibre_directions(
    patch: np.ndarray,
    max_systems: int = 3,
    min_fraction: float = 0.35,
    min_separation_deg: float = 25.0,
    min_contrast: float = 1.5,
    refine_window_deg: float = 5.0,
) -> FibreResult:
    """The fibre systems of a textile patch (grey or RGB image).

    Parameters
    ----------
    max_systems
        At most this many systems are reported (the strongest).
    min_fraction
        A peak counts if it is at least this fraction of the highest.
    min_separation_deg
        Peaks closer than this are one system.
    min_contrast
        The highest peak must stand this many times above the histogram's mean (else: no texture, 0 systems).
    refine_window_deg
        Gradients within this of a peak refine it (structure tensor).

    Fibres at 30 degrees (y up), 8 pixels apart:

    >>> rows, x = np.mgrid[0:96, 0:96]
    >>> t = np.radians(30.0)
    >>> stripes = 127 + 100 * np.sin(2 * np.pi * (-x * np.sin(t) - rows * np.cos(t)) / 8)
    >>> r = fibre_directions(stripes.astype(np.uint8))
    >>> r.n_systems, round(r.angles_deg[0])
    (1, 30)
    """
    img = np.asarray(patch)
    if img.ndim not in (2, 3) or min(img.shape[:2]) < 8:
        raise VisionError(f"fibre_directions: expected an image of at least 8 x 8 pixels, got {img.shape}")
    gx, gy = gradients(img)
    return _analyse(
        gx[None, 2:-2, 2:-2],
        gy[None, 2:-2, 2:-2],
        None,
        max_systems,
        min_fraction,
        min_separation_deg,
        min_contrast,
        refine_window_deg,
    )[0]


def fibre_directions_stack(
    tiles: np.ndarray,
    margin: int = 4,
    max_systems: int = 3,
    min_fraction: float = 0.35,
    min_separation_deg: float = 25.0,
    min_contrast: float = 1.5,
    refine_window_deg: float = 5.0,
) -> list[FibreResult]:
    """:func:`fibre_directions` of many patches at once: ``tiles`` (E, h, w) grey, each patch with a frame
    of ``margin`` pixels of its surroundings that is used for the gradients but left out of the histogram
    (at least 4: the blur and the Scharr kernel reach that far into the neighbouring tile)."""
    t = np.asarray(tiles)
    if t.ndim != 3 or min(t.shape[1:]) < 2 * margin + 8:
        raise VisionError(f"fibre_directions_stack: expected tiles (E, h, w) of at least {2 * margin + 8} px")
    if margin < 4:
        raise VisionError(f"fibre_directions_stack: the margin must be at least 4 px, got {margin}")
    e, h, w = t.shape
    gx, gy = gradients(t.reshape(e * h, w))  # one image: the tiles stacked
    gx = gx.reshape(e, h, w)[:, margin:-margin, margin:-margin]
    gy = gy.reshape(e, h, w)[:, margin:-margin, margin:-margin]
    return _analyse(gx, gy, None, max_systems, min_fraction, min_separation_deg, min_contrast, refine_window_deg)


# ------------------------------------------------------------------------------- the lattice method
#: The methods :func:`fibre_directions_stack` knows: the weave's lattice (default) and the paper's histogram.
METHODS = ("lattice", "hog")
#: A system's spectral peak lies within this factor of the patch's yarn frequency.
BAND = (0.88, 1.14)
#: Along a system's normal the spectrum holds only the yarn frequency and its harmonics: below the yarn
#: frequency (over ``_BELOW`` of it) the line's power must stay under its peak's over ``PEAKNESS``.
PEAKNESS = 2.0
_BELOW = (0.3, 0.75)
#: A second (third) system must hold at least this fraction of the strongest one's peak power.
MIN_POWER = (0.006, 0.05)
#: ... and stand this many times above the band's power in no particular direction, over 12 directions 15
#: degrees apart: a histogram's candidate above its lower quartile (a checkerboard of floats spills its
#: diagonals' peaks, at 0.7 of the yarn frequency, into the band on a third of those directions, the systems
#: take two more), a direction only the spectrum suggests above its median (a twill's float lattice leaks
#: into the band near the systems).
ABOVE_FLOOR = 1.5
FLOOR_PERCENTILE = (25.0, 50.0)
#: A checkerboard of floats (a plain weave): both diagonals between the first system and 90 degrees from it
#: peak, over ``CHECKER_BAND`` of the yarn frequency (about 1 / sqrt(2)), at least ``CHECKER`` times the first
#: system's peak in the band (a twill's float lattice and its products with the yarns' profile reach both
#: diagonals too, but weaker against its yarns' own lines).
CHECKER = 4.0
CHECKER_BAND = np.linspace(0.62, 0.8, 5)
#: A checkerboard read from its diagonals alone: they hold at least ``BOARD`` times the power of the
#: histogram's strongest peak's own line at the yarn frequency (a grid of gaps between the yarns puts weaker
#: peaks on the diagonals of its cells: read the wrong way round, its axes would look like a checkerboard's
#: diagonals).
BOARD = 8.0
#: ... whose angles are the lattice's, unless the histogram's refined ones are all within this of them.
BOARD_AGREE_DEG = 3.0
CHECKER_DEG = 6.0  # ... and the second system is then taken within this of 90 degrees from the first
#: The two systems of a woven or stitched fabric are at least this far apart (90 less the largest shear).
MIN_WOVEN_DEG = 65.0
#: The view's yarn frequency is the finest peak of the vote of the patches' fundamentals with at least this
#: fraction of the vote's highest.
VOTE_FINEST = 0.5
#: Stitching (see :func:`lattice_directions_stack`): the view is read at the finest peak of the clean
#: fundamentals' vote (with at least ``STITCH_VOTE`` of its highest) where that lies at least ``STITCH_RATIO``
#: times beyond the vote's; an element's strongest candidate is the stitching's comb where its fundamental is
#: at most ``STITCH_COMB`` of the yarn frequency; that reading stands where at least ``STITCH_UD`` of the
#: elements read one system.
STITCH_VOTE = 0.25
STITCH_RATIO = 2.2
STITCH_COMB = 0.6
STITCH_UD = 0.6
#: A histogram reading is held to the view's number of systems where that many of its lattice readings, of
#: at least so many patches, agree on it (:func:`_agree`).
AGREE = (0.8, 10)
_RADII = 32  # samples along a line of the spectrum
_HYPOTHESES = np.arange(-12.0, 12.1, 2.0)  # offsets (deg) searched about 90 and +-60 degrees from the first system
_CHUNK = 1024  # patches a batch (bounds the memory of the spectra)


def _spectra(tiles: np.ndarray) -> tuple[np.ndarray, int]:
    """The power spectra (E, n, n // 2 + 1) of Hann-windowed, mean-free patches (E, S, S), zero-padded to
    ``n`` (about 1.5 S), with the zero row frequency moved to row ``n // 2``; each normalised to sum 1."""
    s = tiles.shape[1]
    w = np.hanning(s + 2)[1:-1].astype(np.float32)
    t = tiles.astype(np.float32) - tiles.mean(axis=(1, 2), keepdims=True, dtype=np.float32)
    t *= np.outer(w, w)[None]
    n = scipy.fft.next_fast_len(int(1.5 * s), real=True)
    f = scipy.fft.rfft2(t, s=(n, n), workers=1)
    p = np.fft.fftshift(f.real * f.real + f.imag * f.imag, axes=1)
    p[:, n // 2, 0] = 0.0
    total = p.sum(axis=(1, 2), keepdims=True)
    return p / np.maximum(total, 1e-20), n


def _lines(p: np.ndarray, n: int, phi_deg: np.ndarray, radii: np.ndarray, scale: np.ndarray | None = None):
    """Power along lines of the spectra: for each patch e and each of its directions ``phi_deg`` (E, C) (of
    the wave vector, y up, [0, 180)), at ``radii`` (R,) cycles a pixel (times the patch's ``scale`` (E,)
    if given): (E, C, R), bilinear."""
    e, c = phi_deg.shape
    ph = np.radians(phi_deg)[..., None]
    rr = radii[None, None, :] if scale is None else radii[None, None, :] * scale[:, None, None]
    kx = rr * np.cos(ph)
    ky = rr * np.sin(ph)  # y up
    sign = np.where(kx < 0, -1.0, 1.0)  # the spectrum of a real patch is symmetric: use the half with kx >= 0
    cols = sign * kx * n
    rows = n // 2 - sign * ky * n  # row frequencies run down the image: -ky (after the sign flip)
    idx = np.broadcast_to(np.arange(e)[:, None, None], cols.shape)
    coords = np.stack([idx.ravel(), rows.ravel(), cols.ravel()])
    return map_coordinates(p, coords, order=1, mode="nearest").reshape(e, c, len(radii))


def _circ(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (deg, [0, 90]) between axial angles."""
    d = np.abs(np.mod(a - b, 180.0))
    return np.minimum(d, 180.0 - d)


def _fundamental(lines: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per line of the spectrum (..., R): the radius of its first peak of at least 0.3 of its highest (its
    fundamental: a yarn's harmonics lie beyond it) and that peak's power."""
    top = lines.max(axis=-1, keepdims=True)
    left = np.concatenate([lines[..., :1], lines[..., :-1]], axis=-1)
    right = np.concatenate([lines[..., 1:], lines[..., -1:]], axis=-1)
    peak = (lines >= left) & (lines >= right) & (lines >= 0.3 * top) & (top > 0)
    first = np.argmax(peak, axis=-1)
    return radii[first], np.take_along_axis(lines, first[..., None], axis=-1)[..., 0]


def _finest_peak(vote: np.ndarray, fraction: float) -> int:
    """The index of the finest (highest-frequency) local maximum of ``vote`` holding at least ``fraction`` of
    its highest value: a weave's yarn frequency is its finest fundamental (stitching threads, floats and the
    lighting repeat over coarser periods, and may carry more edges)."""
    left = np.concatenate([[-np.inf], vote[:-1]])
    right = np.concatenate([vote[1:], [-np.inf]])
    peaks = np.flatnonzero((vote >= left) & (vote > right) & (vote >= fraction * vote.max()) & (vote > 0))
    return int(peaks[-1]) if len(peaks) else int(np.argmax(vote))


def _checkerboard(phi, lines, lines_of, lines_at, radii):
    """Per patch (E,): whether it is a checkerboard of floats without visible yarns (a plain weave whose systems
    differ in brightness, coarse or blurred): the two strongest lines of its spectrum lie on the diagonals
    45 degrees either side of the histogram's strongest peak (the floats' edges run along the systems), at
    one radius, well above the peak's own line; the yarn frequency that follows (sqrt(2) times the
    diagonals'), and the systems' fibre directions (E, 2) (deg, (-90, 90]), from the diagonals': the
    histogram's refinement is biased on a checkerboard (its corners' gradients).

    ``lines_of(directions, radii)`` reads the spectra of all patches, ``lines_at(ids, directions, radii)``
    those of patches ``ids`` (sorted) only: the fine search runs where a coarse one found both diagonals."""
    e_all = phi.shape[0]
    h0_all = np.nan_to_num(phi[:, 0])
    top_all = np.max(np.where(np.isfinite(phi)[..., None], lines[:, : phi.shape[1]], 0.0), axis=(1, 2))
    coarse = lines_of((h0_all[:, None] + np.array([45.0, -45.0])[None, :]) % 180.0, radii).max(axis=2)  # (E, 2)
    ids = np.flatnonzero(np.isfinite(phi[:, 0]) & (coarse.min(axis=1) >= 0.25 * np.maximum(top_all, coarse.max(1))))
    board_all = np.zeros(e_all, bool)
    r_all, deg_all = np.ones(e_all), np.zeros((e_all, 2))
    if not len(ids):
        return board_all, r_all, deg_all
    e, h0, top = len(ids), h0_all[ids], top_all[ids]
    offs = np.arange(-6.0, 6.1, 1.0)
    dd = (h0[:, None, None] + np.array([45.0, -45.0])[None, :, None] + offs[None, None, :]) % 180.0
    dl = lines_at(ids, dd.reshape(e, -1), radii).reshape(e, 2, len(offs), len(radii))
    strength = dl.sum(axis=3)  # (E, 2, O): a line's power (smoother in angle than its peak's)
    best = np.argmax(strength, axis=2)  # (E, 2): each diagonal's best offset
    # sub-step: a parabola through the best offset and its neighbours
    b0, b1 = np.clip(best - 1, 0, len(offs) - 1), np.clip(best + 1, 0, len(offs) - 1)
    y0, y1, y2 = (np.take_along_axis(strength, b[..., None], axis=2)[..., 0] for b in (b0, best, b1))
    den = y0 - 2.0 * y1 + y2
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where((b0 < best) & (b1 > best) & (den < 0), 0.5 * (y0 - y2) / den, 0.0)
    diag_deg = h0[:, None] + np.array([45.0, -45.0])[None, :] + offs[best] + frac * (offs[1] - offs[0])
    dline = np.take_along_axis(dl, best[:, :, None, None], axis=2)[:, :, 0, :]  # (E, 2, R)
    at = np.argmax(dline, axis=2)
    rd, pd = radii[at], dline.max(axis=2)  # (E, 2)
    r_yarn = np.sqrt(2.0) * rd.mean(axis=1)
    own = lines_at(ids, h0[:, None], radii)[:, 0]  # (E, R) the first system's line
    # nothing on it from half the yarn frequency on (a grid of gaps has its yarn frequency there, and its cells'
    # diagonals at sqrt(2) times it: read as a checkerboard's, they would double the yarn frequency)
    lo = np.maximum(0.42 * r_yarn, 2.1 * radii[0])  # (beyond the window's leakage of the mean)
    near = (radii[None, :] >= lo[:, None]) & (radii[None, :] <= 1.15 * r_yarn[:, None])
    own_peak = np.max(np.where(near, own, 0.0), axis=1)
    board = (
        (np.abs(rd[:, 0] - rd[:, 1]) <= 0.12 * rd.mean(axis=1))
        & (at.min(axis=1) > 0)
        & (pd.min(axis=1) >= BOARD * own_peak)
        & (pd.min(axis=1) >= 0.5 * np.maximum(top, pd.max(axis=1)))
        & (r_yarn <= radii[-1])
    )
    # the systems' normals: the sum and the difference of the diagonals' (unit) wave vectors
    rad = np.radians(diag_deg)
    vp = np.stack([np.cos(rad[:, 0]), np.sin(rad[:, 0])], axis=1)
    vm = np.stack([np.cos(rad[:, 1]), np.sin(rad[:, 1])], axis=1)
    k0, k1 = vp + vm, vp - vm
    normals = np.degrees(np.stack([np.arctan2(k0[:, 1], k0[:, 0]), np.arctan2(k1[:, 1], k1[:, 0])], axis=1))
    board_all[ids], r_all[ids], deg_all[ids] = board, r_yarn, _wrap90(normals + 90.0)
    return board_all, r_all, deg_all


def _lattice_select(phi, lines, radii, r_view, max_systems, window_px, strong=None, floor=None, checker=None):
    """Per patch: which candidate directions are fibre systems, from their lines of the spectrum.

    ``phi`` (E, C) candidate normals (NaN: none), ``lines`` (E, C, R) their spectra's lines, ``r_view`` the
    view's yarn frequency, ``window_px`` the side of the analysed windows, ``strong`` (E, C) the candidates
    a braid's systems may be taken from, ``floor`` (E,) or (E, C) the band's power in no particular direction
    (a weave's second system stands ``ABOVE_FLOOR`` times above it), ``checker`` (E,) where the spectrum
    shows a plain weave's checkerboard of floats (its second system then need only have a peak in the band,
    about 90 degrees from the first). Returns the chosen candidates (lists of indices, strongest first), each
    patch's yarn frequency (cycles/px) and the weakest chosen system's power over the strongest's.
    """
    e = lines.shape[0]
    fin = np.isfinite(phi)
    lines = np.where(fin[..., None], lines, 0.0)
    w = lines * (radii**2)[None, None, :]
    best_r, best_p = _fundamental(lines, radii)  # (E, C)
    best_w = best_p * best_r**2
    near = (best_r >= 0.9 * r_view) & (best_r <= 1.12 * r_view) & (best_w > 0)
    anchor = np.argmax(np.where(near, best_w, -1.0), axis=1)
    r_tile = np.where(near.any(axis=1), best_r[np.arange(e), anchor], r_view)
    in_band = (radii[None, :] >= BAND[0] * r_tile[:, None]) & (radii[None, :] <= BAND[1] * r_tile[:, None])
    # (from beyond the window's leakage of the mean and the lighting: 2.5 bins of the unpadded window)
    lo = np.maximum(_BELOW[0] * r_tile, 2.5 / window_px)
    below = (radii[None, :] >= lo[:, None]) & (radii[None, :] <= _BELOW[1] * r_tile[:, None])
    peak = np.max(np.where(in_band[:, None, :], w, 0.0), axis=2)  # (E, C)
    peak_unweighted = np.max(np.where(in_band[:, None, :], lines, 0.0), axis=2)
    under = np.max(np.where(below[:, None, :], lines, 0.0), axis=2)
    ok = fin & (peak_unweighted > PEAKNESS * under) & (peak > 0)
    # a braid's cyclic interlacing puts peaks at a third of the yarn frequency on its systems' lines: three
    # strong candidates about 60 degrees apart, the strongest line among them, each with its peak in the
    # band, need no clean line
    strong = fin if strong is None else strong & fin
    above = np.ones_like(ok) if floor is None else peak_unweighted >= ABOVE_FLOOR * floor.reshape(e, -1)
    top_strong = np.max(np.where(strong, peak, 0.0), axis=1)
    ok3 = strong & (peak >= MIN_POWER[1] * top_strong[:, None])
    order3 = np.argsort(-np.where(ok3, peak, -1.0), axis=1)[:, :6]
    k3 = order3.shape[1]
    ok3s = np.take_along_axis(ok3, order3, axis=1)
    phi3 = np.take_along_axis(np.nan_to_num(phi), order3, axis=1)
    s3 = _circ(phi3[:, :, None], phi3[:, None, :])
    pair3 = (s3 >= 40.0) & (s3 <= 80.0) & ok3s[:, :, None] & ok3s[:, None, :]
    tri = pair3[:, :, :, None] & pair3[:, None, :, :] & pair3[:, :, None, :]
    x, y, z = np.meshgrid(np.arange(k3), np.arange(k3), np.arange(k3), indexing="ij")
    tri &= ((x == 0) & (y > 0) & (y < z))[None]
    tri &= (np.take_along_axis(peak, order3[:, :1], axis=1)[:, 0] >= 0.999 * top_strong)[:, None, None, None]
    has3 = tri.reshape(e, -1).any(axis=1) & (max_systems >= 3)
    first3 = np.argmax(tri.reshape(e, -1), axis=1)
    # else one or two: the strongest clean line, and the strongest other one at least 60 degrees from it
    sep = _circ(np.nan_to_num(phi)[:, :, None], np.nan_to_num(phi)[:, None, :])  # (E, C, C)
    order = np.argsort(-np.where(ok, peak, -1.0), axis=1)
    oks = np.take_along_axis(ok, order, axis=1)
    a = order[:, 0]
    rows = np.arange(e)
    pa = peak[rows, a]
    # where the lattice expects it (90 degrees from the first, give or take a shear) a second system's line
    # need only peak in the band (a twill's off-axis peaks leak into it from below)
    near90 = np.abs(90.0 - sep[rows, a]) <= 14.0
    ok2 = ok | (near90 & fin & (peak_unweighted > under) & (peak > 0))
    if checker is not None:
        ok2 |= checker[:, None] & (np.abs(90.0 - sep[rows, a]) <= CHECKER_DEG) & fin & (peak > 0)
        above = above | checker[:, None]
    oks = np.take_along_axis(ok2, order, axis=1)
    oks[:, 0] = np.take_along_axis(ok, order[:, :1], axis=1)[:, 0]
    second = oks & (np.take_along_axis(sep[rows, a], order, axis=1) >= MIN_WOVEN_DEG)
    second &= np.take_along_axis(above, order, axis=1)
    second &= np.take_along_axis(peak, order, axis=1) >= MIN_POWER[0] * pa[:, None]
    second[:, 0] = False
    has2 = second.any(axis=1) & (max_systems >= 2)
    # of those, the strongest weighted by how near 90 degrees it is (a twill's or satin's off-axis lattice
    # peaks lie 15-40 degrees from a system's normal)
    sep_o = np.take_along_axis(sep[rows, a], order, axis=1)
    pref = np.take_along_axis(peak, order, axis=1) * np.exp(-(((90.0 - sep_o) / 15.0) ** 2))
    b = order[rows, np.argmax(np.where(second, pref, -1.0), axis=1)]
    chosen: list[list[int]] = []
    weakest = np.zeros(e)
    for i in range(e):
        if has3[i]:
            xi, yi, zi = np.unravel_index(first3[i], (k3, k3, k3))
            sel = [int(order3[i, xi]), int(order3[i, yi]), int(order3[i, zi])]
        elif oks[i, 0]:
            sel = [int(a[i]), int(b[i])] if has2[i] else [int(a[i])]
        else:
            chosen.append([])
            continue
        chosen.append(sel)
        weakest[i] = min(peak[i, j] for j in sel) / max(peak[i, j] for j in sel)
    return chosen, r_tile, weakest


def lattice_directions_stack(
    tiles: np.ndarray,
    inner: int,
    margin: int = 4,
    max_systems: int = 3,
    min_contrast: float = 1.5,
    refine_window_deg: float = 5.0,
) -> list[FibreResult]:
    """The fibre systems of many patches by the weave's lattice (see the module docstring).

    ``tiles`` (E, S, S) grey are the analysis windows, each centred on its patch of ``inner`` pixels;
    the gradients are taken over the patch and ``margin`` pixels around it (as
    :func:`fibre_directions_stack`), the spectrum over the whole window. Each result carries the yarn
    spacing found (``spacing_px``)."""
    t = np.asarray(tiles, np.float32)
    if t.ndim != 3 or t.shape[1] != t.shape[2]:
        raise VisionError(f"lattice_directions_stack: expected square tiles (E, S, S), got {t.shape}")
    e, s, _ = t.shape
    off = (s - inner) // 2 - margin
    if inner < 8 or off < 0:
        raise VisionError(f"lattice_directions_stack: a patch of {inner} px and margin {margin} does not fit {s} px")
    hog = t[:, off : off + inner + 2 * margin, off : off + inner + 2 * margin]
    sz = hog.shape[1]
    gx, gy = gradients(hog.reshape(e * sz, sz))
    gx = gx.reshape(e, sz, sz)[:, margin:-margin, margin:-margin]
    gy = gy.reshape(e, sz, sz)[:, margin:-margin, margin:-margin]
    hist, s2, c2, energy = _histograms(gx, gy, 2.0, None)
    cand = _peak_candidates(hist, 0.1, 10.0, min_contrast, 0.05)
    kept = _separated_peaks(hist, cand, 6, 10.0)
    textured = np.array([len(k) > 0 for k in kept])
    radii = np.linspace(1.2 / s, 0.47, _RADII)
    # candidates: the histogram's peaks, as wave-vector directions (deg, [0, 180)), and their heights
    phi = np.full((e, 6), np.nan)
    height = np.zeros((e, 6))
    for i, k in enumerate(kept):
        phi[i, : len(k)] = np.asarray(k, float) * (180.0 / BINS)
        height[i, : len(k)] = hist[i, k]
    strong = height >= 0.25 * height.max(axis=1, keepdims=True)
    chunks = range(0, e, _CHUNK)
    spectra = [_spectra(t[c0 : c0 + _CHUNK]) for c0 in chunks]

    def lines_of(directions: np.ndarray, radii_: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        return np.concatenate(
            [
                _lines(
                    p,
                    n,
                    np.nan_to_num(directions[c0 : c0 + _CHUNK]),
                    radii_,
                    None if scale is None else scale[c0 : c0 + _CHUNK],
                )
                for (p, n), c0 in zip(spectra, chunks, strict=True)
            ]
        )

    def lines_at(ids: np.ndarray, directions: np.ndarray, radii_: np.ndarray) -> np.ndarray:
        out = []
        for (p, n), c0 in zip(spectra, chunks, strict=True):
            sel = ids[(ids >= c0) & (ids < c0 + _CHUNK)]
            if len(sel):
                out.append(_lines(p[sel - c0], n, np.nan_to_num(directions[np.searchsorted(ids, sel)]), radii_))
        return np.concatenate(out)

    lines = lines_of(phi, radii)
    # the view's yarn frequency: a vote over the patches of their strong candidates' fundamentals, each
    # weighted by the gradients behind it (edges run along the yarns: the floats' coarser patterns, a
    # twill's diagonal, a satin's binding points, hold much power in the spectrum but few edges)
    # (each line's fundamental with its power weighted by the radius, halfway to the gradients' spectrum: the
    # yarns' edges hold the gradients, a float pattern's coarser period more of the image's power)
    fin = np.isfinite(phi)[..., None]
    fr, fp = _fundamental(np.where(fin, lines, 0.0), radii)
    at = np.clip(np.searchsorted(radii, _fundamental(np.where(fin, lines * radii, 0.0), radii)[0]), 0, len(radii) - 1)
    at_image = np.clip(np.searchsorted(radii, fr), 0, len(radii) - 1)
    peak_w = height / np.maximum(height.max(axis=1, keepdims=True), 1e-20)
    vote = np.bincount(at.ravel(), np.where(peak_w >= 0.3, peak_w, 0.0).ravel(), len(radii))
    vote = np.convolve(vote, [0.5, 1.0, 0.5], mode="same")
    r_view = float(radii[_finest_peak(vote, VOTE_FINEST)])
    # stitching or binder threads (a UD's, at 45 or 90 degrees to its yarns) are sparse, bright, thin lines: their
    # comb of harmonics may carry the strongest edges and set the vote at a fraction of the yarn frequency.
    # The candidates' clean fundamentals (no power over ``_BELOW`` of them), each counted once whatever its
    # edges, vote again: where their finest peak lies ``STITCH_RATIO`` times beyond the view's, the view is read
    # at that frequency too (below)
    r_stitch = None
    below = (radii[None, None, :] >= _BELOW[0] * fr[..., None]) & (radii[None, None, :] <= _BELOW[1] * fr[..., None])
    clean = fp > PEAKNESS * np.max(np.where(below, lines, 0.0), axis=2)
    fine_vote = np.bincount(at_image.ravel(), ((peak_w >= 0.1) & clean).ravel().astype(float), len(radii))
    r_fine = float(radii[_finest_peak(np.convolve(fine_vote, [0.5, 1.0, 0.5], mode="same"), STITCH_VOTE)])
    if r_fine >= STITCH_RATIO * r_view:
        r_stitch = r_fine
    phi0, lines0, strong0 = phi, lines, strong

    def read(r_view: float, view_stitched: bool) -> list[FibreResult]:
        """Every patch read at the view's yarn frequency ``r_view`` (``view_stitched``: one the stitching's
        comb had hidden)."""
        phi, lines, strong = phi0, lines0, strong0
        chosen, r_tile, _ = _lattice_select(phi, lines, radii, r_view, 1, s)
        # about the first system: the lattice's hypotheses (a second at about 90 degrees, a braid's at +-60),
        # of each group of offsets the direction with the strongest peak in the band
        first = np.array([phi[i, ch[0]] if ch else np.nan for i, ch in enumerate(chosen)])
        hyp = np.concatenate([first[:, None] + d + _HYPOTHESES[None, :] for d in (90.0, 60.0, -60.0)], axis=1) % 180.0
        hv = lines_of(hyp, np.linspace(BAND[0], BAND[1], 5), r_tile).max(axis=2)
        m = len(_HYPOTHESES)
        pick = np.argmax(hv.reshape(e, 3, m), axis=2)  # (E, 3)
        hyp_phi = hyp.reshape(e, 3, m)[np.arange(e)[:, None], np.arange(3)[None, :], pick]
        with np.errstate(invalid="ignore"):
            near = np.nanmin(_circ(hyp_phi[:, :, None], phi[:, None, :]), axis=2, initial=90.0) < 3.0
        hyp_phi = np.where(near, np.nan, hyp_phi)
        hyp_lines = lines_of(hyp_phi, radii)
        phi = np.concatenate([phi, hyp_phi], axis=1)
        lines = np.concatenate([lines, hyp_lines], axis=1)
        strong = np.concatenate([strong, np.zeros(hyp_phi.shape, bool)], axis=1)
        # a plain weave whose systems differ in brightness is a checkerboard of floats: its strongest lattice peaks
        # lie on both diagonals between the systems, at 1 / sqrt(2) of the yarn frequency (a twill or a satin has
        # its float lattice on one oblique line only), and its yarns' own lines are faint
        offs = np.arange(-6.0, 6.1, 3.0)
        diag = (
            np.nan_to_num(first)[:, None, None] + np.array([45.0, -45.0])[None, :, None] + offs[None, None, :]
        ) % 180.0
        dv = lines_of(diag.reshape(e, -1), CHECKER_BAND, r_tile).max(axis=2).reshape(e, 2, len(offs)).max(axis=2)
        pf = lines_of(np.nan_to_num(first)[:, None], np.linspace(BAND[0], BAND[1], 5), r_tile).max(axis=2)[:, 0]
        checker = np.isfinite(first) & (dv.min(axis=1) >= CHECKER * pf)
        around = (np.nan_to_num(first)[:, None] + np.arange(0.0, 180.0, 15.0)[None, :]) % 180.0
        band = lines_of(around, np.linspace(BAND[0], BAND[1], 5), r_tile).max(axis=2)
        # a histogram candidate (edges run along it) against the band's lower quartile, a direction only the
        # spectrum suggests against its median
        floor = np.where(
            np.arange(phi.shape[1])[None, :] < height.shape[1],
            np.percentile(band, FLOOR_PERCENTILE[0], axis=1)[:, None],
            np.percentile(band, FLOOR_PERCENTILE[1], axis=1)[:, None],
        )
        chosen, r_tile, weakest = _lattice_select(phi, lines, radii, r_view, max_systems, s, strong, floor, checker)
        found = np.array([bool(ch) and textured[i] for i, ch in enumerate(chosen)])
        # one system only where the histogram agrees: its direction must be one of the histogram's main peaks
        # (a checkerboard of floats without a yarn grid shows one clean diagonal line; its edges do not)
        # (in a stitched view, where the element's strongest edges are the stitching's comb, a fundamental at
        # most ``STITCH_COMB`` of the yarn frequency, any histogram candidate of 0.15 of the highest counts)
        stitched = view_stitched & (fr[:, 0] <= STITCH_COMB * r_tile)
        main_h = np.where(stitched[:, None], 0.15, 0.5) * height.max(axis=1, keepdims=True)
        main = np.where(height >= main_h, phi[:, : height.shape[1]], np.nan)
        for i, ch in enumerate(chosen):
            if found[i] and len(ch) == 1:
                with np.errstate(invalid="ignore"):
                    found[i] = bool(np.nanmin(_circ(main[i], phi[i, ch[0]]), initial=90.0) <= 6.0)
        chosen = [ch if found[i] else [] for i, ch in enumerate(chosen)]
        dirs = [[float(phi[i, j]) for j in ch] for i, ch in enumerate(chosen)]
        if max_systems >= 2:
            board, board_r, board_deg = _checkerboard(phi, lines, lines_of, lines_at, radii)
            for i in np.flatnonzero(board & textured):
                h0 = float(phi[i, 0])
                # the second: the histogram's peak nearest 90 degrees from the first, if near, else 90 degrees on
                others = phi[i, 1 : height.shape[1]]
                d90 = np.abs(90.0 - _circ(np.nan_to_num(others, nan=h0), h0))
                k = int(np.argmin(d90))
                dirs[i] = [h0, float(others[k]) if d90[k] <= 8.0 else (h0 + 90.0) % 180.0]
                found[i], r_tile[i], weakest[i] = True, board_r[i], 1.0
        if view_stitched:
            # a UD's element whose strongest edges are a stitching comb and whose lattice shows nothing clean:
            # its histogram candidate with its fundamental at the yarn frequency, if any, is the system
            nc = height.shape[1]
            at_yarn = (
                (fr >= BAND[0] * r_view) & (fr <= BAND[1] * r_view) & (height >= 0.1 * height.max(1, keepdims=True))
            )
            at_yarn &= np.isfinite(phi[:, :nc])
            for i in np.flatnonzero(~found & textured & (fr[:, 0] <= STITCH_COMB * r_view) & at_yarn.any(axis=1)):
                j = int(np.argmax(np.where(at_yarn[i], height[i], -1.0)))
                dirs[i], found[i], r_tile[i], weakest[i] = [float(phi[i, j])], True, fr[i, j], 1.0
        pr = np.array([i for i, d in enumerate(dirs) for _ in d], dtype=np.int64)
        pc = np.array([int(round(a * BINS / 180.0)) % BINS for d in dirs for a in d], np.int64)
        angles = _refined_angles(s2, c2, energy, pr, pc, 25.0, refine_window_deg)
        nsys = np.array([len(d) for d in dirs])
        conf = _confidence(hist, pr, pc, nsys, 25.0)
        conf = np.where(nsys > 1, conf * np.sqrt(np.clip(weakest * 10.0, 0.0, 1.0)), conf)
        out = _results(nsys, angles, hist[pr, pc] if len(pr) else np.zeros(0), conf)
        # where the lattice shows nothing clean, the histogram's reading (without a spacing)
        missing = np.flatnonzero(~found & textured)
        if len(missing):
            base = _analyse(gx[missing], gy[missing], None, max_systems, 0.35, 25.0, min_contrast, refine_window_deg)
            for i, r in zip(missing, base, strict=True):
                out[i] = r
        if max_systems >= 2:  # a checkerboard's angles from its lattice
            for i in np.flatnonzero(board & textured):
                r = out[i]
                # (the histogram's refined angles stand where both are within BOARD_AGREE_DEG of the lattice's:
                # its bias is several degrees where the board's corners pull it, its precision finer elsewhere)
                if r.n_systems == 2:
                    off = _circ(np.asarray(r.angles_deg)[:, None], board_deg[i][None, :]).min(axis=1)
                    if np.all(off <= BOARD_AGREE_DEG):
                        continue
                out[i] = FibreResult(2, tuple(sorted(round(float(a), 4) for a in board_deg[i])), r.confidence, r.peaks)
        spacing = np.round(1.0 / r_tile, 4).tolist()
        return [
            FibreResult(r.n_systems, r.angles_deg, r.confidence, r.peaks, spacing[i]) if found[i] else r
            for i, r in enumerate(out)
        ]

    base = read(r_view, False)
    if r_stitch is None:
        return _agree(base)
    # a UD whose binder or stitching threads' comb set the view's frequency: where both readings are one
    # system, the one at the finer (yarn) frequency
    fine = read(r_stitch, True)
    # ... and taken where it reads mostly one system (a UD: a weave whose floats' vote was coarse reads two),
    # element by element where it reads one system with the finer spacing and the view's reading one (the
    # binder) or two (the binder and the yarns)
    read_any = [f.n_systems for f in fine if f.n_systems > 0]
    if not read_any or np.mean(np.equal(read_any, 1)) < STITCH_UD:
        return _agree(base)
    return _agree(
        [
            f if f.n_systems == 1 and (b.n_systems == 1 or (b.n_systems == 2 and f.spacing_px is not None)) else b
            for b, f in zip(base, fine, strict=True)
        ]
    )


def _agree(results: list[FibreResult]) -> list[FibreResult]:
    """The histogram's readings (no spacing: the lattice showed nothing clean) held to the view's: where at
    least ``AGREE[0]`` of the view's lattice readings (of at least ``AGREE[1]`` patches) have one number of
    systems, a histogram reading with more keeps those of its peaks nearest the lattice readings' directions
    (the view's histogram of their angles, smoothed over 3 degrees): a UD's binder thread or a twill's diagonal
    is not a system there."""
    lat = [r for r in results if r.spacing_px is not None and r.n_systems > 0]
    if len(lat) < AGREE[1]:
        return results
    counts = np.bincount([r.n_systems for r in lat])
    n = int(np.argmax(counts))
    if counts[n] < AGREE[0] * len(lat):
        return results
    angles = np.concatenate([np.asarray(r.angles_deg, float) for r in lat if r.n_systems == n])
    bins = np.bincount(np.round(np.mod(angles, 180.0)).astype(int) % 180, minlength=180).astype(float)
    k = np.arange(-9, 10)
    kernel = np.exp(-0.5 * (k / 3.0) ** 2)
    density = np.convolve(np.concatenate([bins[-9:], bins, bins[:9]]), kernel, mode="same")[9:-9]
    out = []
    for r in results:
        if r.spacing_px is None and r.n_systems > n:
            score = density[np.round(np.mod(r.angles_deg, 180.0)).astype(int) % 180]
            keep = np.sort(np.argsort(-score, kind="stable")[:n])
            r = FibreResult(
                n,
                tuple(r.angles_deg[j] for j in keep),
                r.confidence,
                tuple(r.peaks[j] for j in keep) if len(r.peaks) == r.n_systems else r.peaks,
            )
        out.append(r)
    return out
