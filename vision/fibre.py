"""Fibre orientation from image texture: histograms of oriented gradients (after the composite digital twin paper).

A yarn's edges run along the yarn, so the image gradients across a patch of textile point *across* the
fibres: the peaks of a histogram of gradient orientations, weighted by magnitude, give the fibre systems,
each 90 degrees from its peak; their number is the number of fibre systems (1 unidirectional, 2 woven,
3 triaxial). OpenCV 5 has no HOGDescriptor: the histogram is computed here from Scharr gradients.

Each peak is refined well below the bin width with the structure tensor of the pixels that voted for it
(the dominant orientation of their gradients, a closed form), so the result does not depend on the bins.

Angles are in degrees in (-90, 90], counter-clockwise from the patch's x axis (image columns) towards
its -y axis (image rows up), i.e. as seen with y up; this module works on rectified patches, whose axes
the caller defines (:mod:`vision.fibre` users map them to the element's tangent plane).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import convolve1d, minimum_filter1d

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
