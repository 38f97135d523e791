"""The pinhole camera model: intrinsics, deprojection of depth images and projection of points.

Camera frame: OpenCV convention, x right, y down, z forward (mm). Pixel ``(u, v)``: u the column,
v the row; the centre of the top-left pixel is ``(0, 0)``. Depth is the z coordinate in the camera
frame (not the ray length), as a RealSense reports it; 0 means no data.

>>> import numpy as np
>>> K = intrinsics(fx=900.0, fy=900.0, cx=2.0, cy=1.5)
>>> depth = np.full((3, 4), 450.0, dtype=np.float32)
>>> pts = deproject(depth, K)
>>> pts.shape, np.round(pts[0, 0], 3).tolist()
((3, 4, 3), [-1.0, -0.75, 450.0])
>>> uv, z = project(pts.reshape(-1, 3), K)
>>> bool(np.allclose(uv[0], [0.0, 0.0])), float(z[0])
(True, 450.0)
"""

from __future__ import annotations

import numpy as np

from vision.errors import NoValidDepth
from vision.poses import invert, transform_points

#: Colour-stream intrinsics of a D435 at 1280x720 (typical factory values, no distortion).
D435_COLOR_1280x720 = {"width": 1280, "height": 720, "fx": 909.0, "fy": 909.0, "cx": 640.0, "cy": 360.0}
#: Distance between the D435's two infrared imagers, mm.
D435_BASELINE_MM = 50.0


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 intrinsic matrix ``K`` from focal lengths and principal point, all in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_rays(K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Camera-frame ray directions with z = 1 for every pixel of an image of ``shape`` (H, W).

    Returns an array of shape (H, W, 3); the point seen at depth d along pixel (v, u) is
    ``d * rays[v, u]``.
    """
    h, w = shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = (np.arange(w, dtype=np.float64) - cx) / fx
    v = (np.arange(h, dtype=np.float64) - cy) / fy
    rays = np.empty((h, w, 3))
    rays[..., 0] = u[None, :]
    rays[..., 1] = v[:, None]
    rays[..., 2] = 1.0
    return rays


def rays_for_pixels(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (z = 1) through sub-pixel positions ``uv`` of shape (N, 2)."""
    uv = np.asarray(uv, dtype=float)
    rays = np.ones((*uv.shape[:-1], 3))
    rays[..., 0] = (uv[..., 0] - K[0, 2]) / K[0, 0]
    rays[..., 1] = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return rays


def deproject(depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (H, W, 3) in mm from a depth image (H, W) in mm.

    Pixels without depth (0) give the point (0, 0, 0); use ``depth_mm > 0`` as the validity mask.
    """
    depth = np.asarray(depth_mm, dtype=np.float64)
    return pixel_rays(K, depth.shape) * depth[..., None]


def deproject_to_base(depth_mm: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Base-frame points (H, W, 3) in mm from a depth image; invalid pixels (depth 0) become NaN."""
    pts = transform_points(T_base_cam, deproject(depth_mm, K))
    pts[np.asarray(depth_mm) <= 0] = np.nan
    return pts


def base_height_map(depth_mm: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> np.ndarray:
    """Only the base-frame z (H, W) of every pixel, float32, NaN where there is no depth.

    Cheaper than :func:`deproject_to_base` when only heights are needed (top-face segmentation):
    ``z_base = d * (r20 * x + r21 * y + r22) + t_z`` with ``(x, y, 1)`` the pixel ray.
    """
    depth = np.asarray(depth_mm, dtype=np.float32)
    h, w = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    r = np.asarray(T_base_cam, dtype=np.float64)[2]
    a = ((np.arange(w) - cx) / fx * r[0]).astype(np.float32)
    b = ((np.arange(h) - cy) / fy * r[1] + r[2]).astype(np.float32)
    z = depth * (a[None, :] + b[:, None]) + np.float32(r[3])
    z[depth <= 0] = np.nan
    return z


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points (N, 3) into the image.

    Returns ``(uv, z)``: pixel coordinates (N, 2) and depths (N,). Points with ``z <= 0`` are behind
    the camera; their ``uv`` is NaN.
    """
    p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def project_from_base(points_base: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project base-frame points (N, 3) into the image of a camera at ``T_base_cam``."""
    return project(transform_points(invert(T_base_cam), points_base), K)


def intersect_rays_with_plane(
    rays_cam: np.ndarray, plane_point_cam: np.ndarray, plane_normal_cam: np.ndarray
) -> np.ndarray:
    """Points where camera rays (N, 3) from the camera centre meet a plane (camera frame, mm).

    Rays parallel to the plane give NaN.
    """
    n = np.asarray(plane_normal_cam, dtype=float)
    denom = rays_cam @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (np.asarray(plane_point_cam, dtype=float) @ n) / denom
    s = np.where(np.abs(denom) < 1e-12, np.nan, s)
    return rays_cam * s[..., None]


def fit_plane(points: np.ndarray, n_iter: int = 10, k_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Robust least-squares plane through points (N, 3), mm.

    Total least squares (SVD), refitted on the points within ``k_sigma`` robust standard deviations
    (1.4826 x the median absolute deviation of the residuals) until the inlier set settles, so
    flying pixels and other outliers do not tilt the plane.

    Returns
    -------
    (point, normal)
        A point on the plane (3,) (the inliers' centroid) and the unit normal (3,), oriented toward the
        origin (the camera centre for camera-frame points).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise NoValidDepth(f"too few points to fit a plane ({len(p)})")
    inliers = np.ones(len(p), bool)
    centre, normal = p.mean(axis=0), np.array([0.0, 0.0, 1.0])
    for _ in range(n_iter):
        q = p[inliers]
        centre = q.mean(axis=0)
        normal = np.linalg.svd(q - centre, full_matrices=False)[2][2]
        r = (p - centre) @ normal
        scale = 1.4826 * np.median(np.abs(r[inliers] - np.median(r[inliers])))
        if scale < 1e-9:  # quantised depth can make most residuals equal: fall back to their spread
            scale = float(np.std(r[inliers]))
        new = np.abs(r) <= max(k_sigma * scale, 1e-6)
        if np.array_equal(new, inliers) or new.sum() < 3:
            break  # settled, or the cut would leave too few points: keep the last fit
        inliers = new
    if normal @ centre > 0:
        normal = -normal
    return centre, normal
