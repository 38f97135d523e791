"""A placed part judged in 3D: its top face's height and tilt, and its edges measured against the plan.

Two measurements on one aligned RGB-D frame, for a rectangle given in the base frame (a detected part's,
or the plan's when the camera cannot tell the part from its neighbours):

- :func:`measure_top_face`: the plane of the top face, fitted robustly (:func:`vision.camera.fit_plane`)
  to the depth points whose base x-y lies inside the rectangle shrunk away from its edges (so the stereo
  shadow, the flying pixels of the edges and a neighbour a few millimetres away stay out): its height at
  the rectangle's centre, its tilt (the angle between its normal and base z) and the direction it slopes
  down toward, and how many depth points it rests on. Too few valid depth points is refused
  (:class:`~vision.errors.NoValidDepth`), never answered with a guess.
- :func:`measure_against_plan`: a part the detection could not separate (tight joints merge neighbours
  into one blob): its top face as above inside the planned footprint, then each of the four sides found
  where it is, near the planned side: along profiles across the side, sampled on the fitted top-face plane
  and read in the colour image, where the intensity first leaves the face's own (the part's edge, before the
  joint and the neighbour beyond it), to a fraction of a millimetre; one rectangle fitted to the four sides'
  points.

Pure computation on arrays; millimetres and degrees at the interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from vision.camera import fit_plane, project_from_base, rays_for_pixels
from vision.detect import _fit_rectangle
from vision.errors import NoValidDepth
from vision.frame import Frame
from vision.poses import invert, pose_from_xyzrpy, transform_points, wrap_axis_angle_deg

#: The rectangle is shrunk by this fraction of its width on every side before its depth points are taken ...
INTERIOR_MARGIN_FRACTION = 0.15
#: ... and by at least this, mm.
INTERIOR_MARGIN_MM = 6.0
#: A top face needs at least this many valid depth points ...
MIN_POINTS = 50
#: ... and this fraction of the pixels its interior covers in the image to have depth.
MIN_VALID_FRACTION = 0.3
#: At most this many depth points go into the plane fit (evenly spread over the interior).
MAX_POINTS = 6000
#: The profiles across a side: one every this many mm along its middle part, sampled every this many mm.
PROFILE_SPACING_MM = 2.0
PROFILE_STEP_MM = 0.2
#: A side is found when at least this fraction of its profiles show an edge (and at least 3).
MIN_SIDE_FRACTION = 0.5
#: A profile leaves the face where its intensity differs from the face's by this many times the face's noise,
#: and by at least this many gray levels, for this long (mm) on end.
EDGE_NOISE_K = 5.0
EDGE_MIN_STEP = 10.0
EDGE_DEPARTURE_MM = 0.6


@dataclass
class TopFace:
    """A top face measured inside a rectangle of the base frame.

    Attributes
    ----------
    z_mm:
        Height (base z, mm) of the fitted plane at the rectangle's centre.
    normal:
        Unit normal (3,) of the plane in the base frame, pointing up.
    tilt_deg:
        Angle between the normal and base z, degrees.
    tilt_toward_deg:
        Direction about base z (degrees, from base x) the face slopes down toward; 0 for a level face.
    points:
        Depth points the plane rests on (the inliers of the robust fit).
    rms_mm:
        RMS distance of those points from the plane, mm.
    """

    z_mm: float
    normal: np.ndarray
    tilt_deg: float
    tilt_toward_deg: float
    points: int
    rms_mm: float


@dataclass
class PlanMeasurement:
    """A part measured against its planned rectangle (:func:`measure_against_plan`).

    ``top`` is its top face inside the planned footprint; ``center`` (3,) the centre of the fitted
    rectangle's top face and ``yaw_deg`` its long axis in (-90, 90], ``length_mm`` and ``width_mm`` its
    size, when every side was found (``sides`` of them were; ``center`` is None when fewer than four).
    ``edge_rms_mm`` is the RMS distance of the edge points from the fitted rectangle.
    """

    top: TopFace
    sides: int
    center: np.ndarray | None = None
    yaw_deg: float | None = None
    length_mm: float | None = None
    width_mm: float | None = None
    edge_rms_mm: float | None = None


def rectangle_frame(center_xy, yaw_deg: float) -> np.ndarray:
    """The 4x4 frame of a rectangle on the base x-y plane: origin at ``center_xy``, x along ``yaw_deg``."""
    return pose_from_xyzrpy([center_xy[0], center_xy[1], 0.0, 0.0, 0.0, yaw_deg])


def measure_top_face(
    frame: Frame,
    center_xy,
    yaw_deg: float,
    length_mm: float,
    width_mm: float,
    z_mm: float,
    margin_mm: float | None = None,
) -> TopFace:
    """The top face inside a rectangle of the base frame, from the frame's depth.

    Parameters
    ----------
    frame:
        An aligned RGB-D frame with its camera pose ``T_base_cam``.
    center_xy, yaw_deg, length_mm, width_mm:
        The rectangle on the base x-y plane (mm, degrees): a detected part's, or the plan's.
    z_mm:
        About how high the face is (base z, mm): where the rectangle is looked for in the image.
    margin_mm:
        How far inside the rectangle's sides the depth points are taken; default
        ``max(INTERIOR_MARGIN_MM, INTERIOR_MARGIN_FRACTION * width_mm)``.

    Raises
    ------
    NoValidDepth
        Fewer than :data:`MIN_POINTS` valid depth points, or less than :data:`MIN_VALID_FRACTION` of the
        interior's pixels with depth: the face is not measured.
    """
    if margin_mm is None:
        margin_mm = max(INTERIOR_MARGIN_MM, INTERIOR_MARGIN_FRACTION * width_mm)
    half = np.array([length_mm / 2.0 - margin_mm, width_mm / 2.0 - margin_mm])
    if np.any(half <= 0):
        raise NoValidDepth(f"a {length_mm:.0f} x {width_mm:.0f} mm face has no interior {margin_mm:.1f} mm in")
    T_rect = rectangle_frame(center_xy, yaw_deg)
    pts, covered = _interior_points(frame, T_rect, half, z_mm)
    if len(pts) < MIN_POINTS or len(pts) < MIN_VALID_FRACTION * covered:
        raise NoValidDepth(
            f"too few depth points on the top face at ({center_xy[0]:.1f}, {center_xy[1]:.1f}): {len(pts)} where "
            f"about {covered:.0f} were looked at (at least {MIN_POINTS} and {MIN_VALID_FRACTION:.0%} needed)"
        )
    if len(pts) > MAX_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_POINTS).astype(int)]
    centre, normal = fit_plane(pts, n_iter=10)
    if normal[2] < 0:
        normal = -normal
    resid = (pts - centre) @ normal
    scale = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
    inliers = np.abs(resid) <= max(3.0 * scale, 1e-6)
    c = np.asarray(center_xy, float)[:2]
    z = float(centre[2] - ((c[0] - centre[0]) * normal[0] + (c[1] - centre[1]) * normal[1]) / normal[2])
    tilt = float(np.degrees(np.arccos(np.clip(normal[2], -1.0, 1.0))))
    toward = float(np.degrees(np.arctan2(normal[1], normal[0]))) if np.hypot(normal[0], normal[1]) > 1e-12 else 0.0
    return TopFace(
        z_mm=z,
        normal=normal,
        tilt_deg=tilt,
        tilt_toward_deg=toward,
        points=int(inliers.sum()),
        rms_mm=float(np.sqrt(np.mean(resid[inliers] ** 2))),
    )


def _interior_points(frame: Frame, T_rect: np.ndarray, half: np.ndarray, z_mm: float) -> tuple[np.ndarray, float]:
    """The base-frame depth points (N, 3) whose x-y lies in the rectangle ``T_rect`` of half extents ``half``,
    and how many pixels that rectangle covers in the image (seen at height ``z_mm``)."""
    H, W = frame.shape
    corners = transform_points(T_rect, np.array([[sx * half[0], sy * half[1], 0.0] for sx, sy in _CORNERS]))
    corners[:, 2] = z_mm
    uv, depth = project_from_base(corners, frame.K, frame.T_base_cam)
    if not np.all(depth > 0):
        return np.empty((0, 3)), 0.0
    covered = float(cv2.contourArea(uv.astype(np.float32)))
    # the pixels that may see the interior: its projection grown for a face that is not at z_mm
    pad = 0.25 * float(np.ptp(uv, axis=0).max()) + 8.0
    u0, v0 = np.maximum(np.floor(uv.min(axis=0) - pad).astype(int), 0)
    u1, v1 = np.minimum(np.ceil(uv.max(axis=0) + pad).astype(int), [W - 1, H - 1])
    if u1 < u0 or v1 < v0:
        return np.empty((0, 3)), covered
    # every pixel of a small face; an even grid of them over a large one (the fit takes MAX_POINTS at most)
    step = max(1, int(np.sqrt(covered / (2.0 * MAX_POINTS))))
    d = frame.depth_mm[v0 : v1 + 1 : step, u0 : u1 + 1 : step]
    vs, us = np.nonzero(d > 0)
    if vs.size == 0:
        return np.empty((0, 3)), covered / step**2
    rays = rays_for_pixels(frame.K, np.stack([us * step + u0, vs * step + v0], axis=1).astype(float))
    pts = transform_points(frame.T_base_cam, rays * d[vs, us, None].astype(np.float64))
    local = transform_points(invert(T_rect), pts)
    inside = (np.abs(local[:, 0]) <= half[0]) & (np.abs(local[:, 1]) <= half[1])
    return pts[inside], covered / step**2


_CORNERS = ((-1, -1), (1, -1), (1, 1), (-1, 1))


def measure_against_plan(
    frame: Frame,
    center_xy,
    yaw_deg: float,
    length_mm: float,
    width_mm: float,
    z_mm: float,
    search_mm: float,
) -> PlanMeasurement:
    """A part measured against its planned rectangle: its top face inside it, then its four sides near the
    planned ones (see the module docstring).

    Parameters
    ----------
    frame:
        An aligned RGB-D frame with its camera pose ``T_base_cam``.
    center_xy, yaw_deg, length_mm, width_mm, z_mm:
        The planned rectangle of the part's top face (base frame, mm, degrees) and its planned height.
    search_mm:
        How far inside and outside each planned side its edge is looked for; keep it below the joint to the
        neighbours plus the expected error, and below half the part's width.

    Raises
    ------
    NoValidDepth
        Too few depth points in the planned footprint (:func:`measure_top_face`).
    """
    top = measure_top_face(frame, center_xy, yaw_deg, length_mm, width_mm, z_mm)
    T_rect = rectangle_frame(center_xy, yaw_deg)
    gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    L2, W2 = length_mm / 2.0, width_mm / 2.0
    # the four sides in the rectangle's frame, in the order _fit_rectangle takes: 0 and 2 along x, 1 and 3 across
    sides = [
        (np.array([0.0, -W2]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), length_mm),
        (np.array([L2, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), width_mm),
        (np.array([0.0, W2]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), length_mm),
        (np.array([-L2, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), width_mm),
    ]
    edges = []
    for mid, along, out, length in sides:
        pts = _side_points(frame, gray, T_rect, top, mid, along, out, length, search_mm)
        if pts is not None:
            edges.append(pts)
    found = len(edges)
    if found < 4:
        return PlanMeasurement(top=top, sides=found)
    fit = _fit_rectangle(edges)
    if fit is None:
        return PlanMeasurement(top=top, sides=found)
    centre_xy, axis, size_a, size_b, rms = fit
    length, width = (size_a, size_b) if size_a >= size_b else (size_b, size_a)
    long_dir = axis if size_a >= size_b else np.array([-axis[1], axis[0]])
    yaw = float(wrap_axis_angle_deg(np.degrees(np.arctan2(long_dir[1], long_dir[0]))))
    z = _plane_z(top, centre_xy, center_xy)
    return PlanMeasurement(
        top=top,
        sides=found,
        center=np.array([centre_xy[0], centre_xy[1], z]),
        yaw_deg=yaw,
        length_mm=float(length),
        width_mm=float(width),
        edge_rms_mm=float(rms),
    )


def _plane_z(top: TopFace, xy, ref_xy):
    """Height of the top face's plane at base points ``xy`` (..., 2), its height at ``ref_xy`` being ``top.z_mm``."""
    n = top.normal
    d = np.asarray(xy, float)[..., :2] - np.asarray(ref_xy, float)[:2]
    z = top.z_mm - (d[..., 0] * n[0] + d[..., 1] * n[1]) / n[2]
    return float(z) if np.ndim(z) == 0 else z


def _side_points(
    frame: Frame,
    gray: np.ndarray,
    T_rect: np.ndarray,
    top: TopFace,
    mid: np.ndarray,
    along: np.ndarray,
    out: np.ndarray,
    length: float,
    search_mm: float,
) -> np.ndarray | None:
    """Base x-y points (M, 2) of one side, where the profiles across it find the part's edge; None when too few
    of them do."""
    n_prof = max(5, int(0.8 * length / PROFILE_SPACING_MM))
    t = np.linspace(-0.4 * length, 0.4 * length, n_prof)
    s = np.arange(-search_mm, search_mm + PROFILE_STEP_MM / 2, PROFILE_STEP_MM)
    local = mid[None, None, :] + t[:, None, None] * along[None, None, :] + s[None, :, None] * out[None, None, :]
    xy = transform_points(T_rect, np.concatenate([local, np.zeros((*local.shape[:2], 1))], axis=2))[..., :2]
    pts = np.concatenate([xy, _plane_z(top, xy, T_rect[:2, 3])[..., None]], axis=2).reshape(-1, 3)
    uv, depth = project_from_base(pts, frame.K, frame.T_base_cam)
    if not np.all(depth > 0):
        return None
    uv = uv.reshape(n_prof, len(s), 2).astype(np.float32)
    prof = cv2.remap(gray, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    h, w = gray.shape
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    edge = _face_edge(prof, s)
    ok = np.isfinite(edge) & inside.all(axis=1)
    if ok.sum() < max(3, MIN_SIDE_FRACTION * n_prof):
        return None
    at = mid[None, :] + t[ok, None] * along[None, :] + edge[ok, None] * out[None, :]
    return transform_points(T_rect, np.column_stack([at, np.zeros(len(at))]))[:, :2]


def _face_edge(prof: np.ndarray, s: np.ndarray) -> np.ndarray:
    """For each intensity profile (rows of ``prof``, sampled at offsets ``s`` from inside the face to outside it),
    the offset where it leaves the face, to a fraction of a sample; NaN where it does not, or not clearly.

    The face's intensity and noise are those of the profile's inner half; the profile leaves the face where it
    first differs from that intensity by :data:`EDGE_NOISE_K` times the noise (and at least :data:`EDGE_MIN_STEP`
    gray levels) for :data:`EDGE_DEPARTURE_MM` on end. Not the steepest step: where a narrow joint shows its
    floor for a pixel before the neighbour's darker side, the two steps blur into one whose middle lies beyond
    the edge, but the first departure from the face's own intensity is the edge's (a fraction of a pixel inside
    it, by the same amount on every side against the same background, so the centre is not pulled).
    """
    ds = float(s[1] - s[0])
    inner = s <= s[0] / 2.0
    level = np.median(prof[:, inner], axis=1)
    noise = 1.4826 * np.median(np.abs(prof[:, inner] - level[:, None]), axis=1)
    threshold = np.maximum(EDGE_NOISE_K * noise, EDGE_MIN_STEP)
    dev = np.abs(prof - level[:, None])
    off = dev > threshold[:, None]
    n = max(1, int(np.ceil(EDGE_DEPARTURE_MM / ds)))
    held = sliding_window_view(off, n, axis=1).all(axis=2)  # off the face from there for n samples
    first = np.argmax(held, axis=1)
    ok = held.any(axis=1) & (first > np.flatnonzero(inner)[-1])
    out = np.full(len(prof), np.nan)
    rows = np.flatnonzero(ok)
    k = first[rows]
    a, b = dev[rows, k - 1], dev[rows, k]
    frac = np.clip((threshold[rows] - a) / np.maximum(b - a, 1e-9), 0.0, 1.0)
    out[rows] = s[k - 1] + frac * ds
    return out
