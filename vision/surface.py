"""A surface mesh of a part from RGB-D points: merged in the base frame, cropped, gridded into elements.

The composite digital twin paper merges the point clouds of its cameras, crops them to a space of
interest, thins them to the element size (10 mm for its twill prepreg) and meshes them. Here the part
is 2.5D over the base frame's xy plane (parts with undercuts need more views, as the paper says): the
points are binned on a square grid of the element size, each node of the grid gets the robust mean
height of the points around it, and every grid square whose four nodes have a height is an element,
with its centre (the bilinear centre) and unit normal (the cross product of its diagonals, pointing
up, towards cameras above the part).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision.errors import VisionError
from vision.poses import transform_points

#: The most grid nodes a surface mesh may have (about as many elements): refused before anything is allocated.
MAX_MESH_NODES = 4_000_000


def grid_nodes(width_mm: float, height_mm: float, element_mm: float) -> float:
    """How many nodes a mesh of ``element_mm`` over ``width_mm`` x ``height_mm`` has (a float: ``inf`` when it
    does not fit one; compare it with :data:`MAX_MESH_NODES`)."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        nx = np.ceil(max(float(width_mm), 0.0) / float(element_mm) - 1e-9)
        ny = np.ceil(max(float(height_mm), 0.0) / float(element_mm) - 1e-9)
        n = (max(nx, 1.0) + 1.0) * (max(ny, 1.0) + 1.0)
    return float(n) if np.isfinite(n) else float("inf")


@dataclass
class SurfaceMesh:
    """Quadrilateral elements over a grid of nodes, in the base frame (mm).

    Attributes
    ----------
    element_mm:
        The grid pitch.
    nodes:
        (M, 3) float, node positions.
    elements:
        (E, 4) int, node indices of each element, counter-clockwise seen from the side its normal points to.
    centres:
        (E, 3) float, element centres.
    normals:
        (E, 3) float, unit element normals.
    ij:
        (E, 2) int, the grid cell (column along x, row along y) of each element.
    """

    element_mm: float
    nodes: np.ndarray
    elements: np.ndarray
    centres: np.ndarray
    normals: np.ndarray
    ij: np.ndarray

    def __len__(self) -> int:
        return len(self.elements)

    def corners(self) -> np.ndarray:
        """(E, 4, 3) the corner points of every element."""
        return self.nodes[self.elements]


def frame_points(frame, stride: int = 2) -> np.ndarray:
    """The base-frame points (N, 3) of a frame's valid depth pixels, every ``stride``-th row and column.

    The pixel rays are undistorted with the frame's distortion coefficients when it has any.
    """
    depth = np.asarray(frame.depth_mm)[::stride, ::stride].astype(np.float64)
    h, w = depth.shape
    vv, uu = np.mgrid[0:h, 0:w]
    uv = np.stack([uu.ravel() * stride, vv.ravel() * stride], axis=1).astype(np.float64)
    ok = depth.ravel() > 0
    uv, d = uv[ok], depth.ravel()[ok]
    if frame.dist is not None and np.any(np.asarray(frame.dist) != 0):
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), frame.K, frame.dist).reshape(-1, 2)
    else:
        K = frame.K
        xy = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    cam = np.column_stack([xy * d[:, None], d])
    return transform_points(frame.T_base_cam, cam)


def merge_points(frames, box: tuple | None = None, stride: int = 2) -> np.ndarray:
    """The points of every frame in the base frame, merged, and cropped to ``box`` = ``(lo_xyz, hi_xyz)``
    (the space of interest: the part, not its mounting, the table or the cell around it)."""
    pts = np.vstack([frame_points(f, stride) for f in frames]) if frames else np.zeros((0, 3))
    if box is not None:
        lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    return pts


def surface_mesh(
    points: np.ndarray,
    element_mm: float = 10.0,
    box: tuple | None = None,
    min_points: int = 8,
    trim_sigma: float = 3.0,
) -> SurfaceMesh:
    """Mesh points (N, 3), base frame, into square elements of ``element_mm`` over their footprint.

    The grid spans ``box``'s xy (or the points' own xy extent) with nodes every ``element_mm``. A node's
    height comes from the points within half an element of it: those more than ``trim_sigma`` standard
    deviations (at least 1 mm) from their mean are dropped (flying pixels, stray points), and the
    least-squares plane through the rest is evaluated at the node, so nodes on the footprint's border are
    not biased towards the inside; a node needs ``min_points`` points. An element is a grid square whose
    four nodes have heights and
    which holds ``min_points`` points itself, so holes in the data are not bridged.

    A plane tilted 30 degrees about x:

    >>> yy, xx = np.mgrid[0:100:0.5, 0:100:0.5]
    >>> pts = np.column_stack([xx.ravel(), yy.ravel(), np.tan(np.radians(30)) * yy.ravel()])
    >>> m = surface_mesh(pts, 10.0)
    >>> len(m), np.round(m.normals[0], 3).tolist()
    (100, [0.0, -0.5, 0.866])
    """
    pts, (x0, y0, x1, y1) = _space_of_interest(points, element_mm, box, min_points)
    e = float(element_mm)
    nodes_needed = grid_nodes(x1 - x0, y1 - y0, e)
    if nodes_needed > MAX_MESH_NODES:
        raise VisionError(
            f"surface_mesh: elements of {e:g} mm over {float(x1 - x0):.6g} x {float(y1 - y0):.6g} mm would make "
            f"{nodes_needed:.3g} nodes, more than {MAX_MESH_NODES}: give a larger element size or a smaller space"
        )
    nx = max(1, int(np.ceil((x1 - x0) / e - 1e-9)))
    ny = max(1, int(np.ceil((y1 - y0) / e - 1e-9)))
    k, dx, dy, zk = _trimmed_node_points(pts, x0, y0, e, nx, ny, trim_sigma)
    zn = _node_plane_heights(k, dx, dy, zk, (nx + 1) * (ny + 1), min_points)
    gx, gy = np.meshgrid(x0 + e * np.arange(nx + 1), y0 + e * np.arange(ny + 1))
    nodes = np.column_stack([gx.ravel(), gy.ravel(), zn])
    quads, ij = _grid_elements(pts, nodes, x0, y0, e, nx, ny, min_points)
    # renumber the nodes that are used
    used, inverse = np.unique(quads, return_inverse=True)
    nodes = nodes[used]
    quads = inverse.reshape(-1, 4)
    c = nodes[quads]
    normals = np.cross(c[:, 2] - c[:, 0], c[:, 3] - c[:, 1])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return SurfaceMesh(e, nodes, quads, c.mean(axis=1), normals, ij)


def _space_of_interest(points, element_mm: float, box: tuple | None, min_points: int):
    """The finite points (N, 3) in ``box`` and the grid's xy extent ``(x0, y0, x1, y1)``, mm; checks the sizes."""
    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not np.isfinite(element_mm) or element_mm <= 0:
        raise VisionError(f"surface_mesh: element_mm must be a finite number > 0, got {element_mm}")
    if box is not None:
        lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise VisionError("surface_mesh: the space of interest must be finite")
        pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
        x0, y0, x1, y1 = lo[0], lo[1], hi[0], hi[1]
    elif len(pts):
        (x0, y0), (x1, y1) = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
    if len(pts) < 3 * min_points:
        raise VisionError(f"surface_mesh: too few points to mesh ({len(pts)} in the space of interest)")
    return pts, (x0, y0, x1, y1)


def _trimmed_node_points(pts: np.ndarray, x0, y0, e: float, nx: int, ny: int, trim_sigma: float):
    """Points within half an element of a grid node, less outliers: node index (K,), dx, dy from it, z (K,), mm."""
    ni = np.round((pts[:, 0] - x0) / e).astype(int)
    nj = np.round((pts[:, 1] - y0) / e).astype(int)
    inside = (ni >= 0) & (ni <= nx) & (nj >= 0) & (nj <= ny)
    key = (nj * (nx + 1) + ni)[inside]
    z = pts[inside, 2]
    size = (nx + 1) * (ny + 1)
    cnt = np.bincount(key, minlength=size).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(key, z, size) / cnt
        sd = np.sqrt(np.maximum(np.bincount(key, z * z, size) / cnt - mean**2, 0.0))
    keep = np.abs(z - mean[key]) <= np.maximum(trim_sigma * sd[key], 1.0)
    k = key[keep]
    dx = pts[inside, 0][keep] - (x0 + e * (k % (nx + 1)))
    dy = pts[inside, 1][keep] - (y0 + e * (k // (nx + 1)))
    return k, dx, dy, z[keep]


def _node_plane_heights(k: np.ndarray, dx: np.ndarray, dy: np.ndarray, zk: np.ndarray, size: int, min_points: int):
    """Per node (size,), the height (mm, NaN without enough points) at it of the least-squares plane of its points."""
    # a plane through each node's points, evaluated at the node: unbiased also where the points lie on
    # one side of it only (the border of the footprint, the edge of a hole)
    cnt = np.bincount(k, minlength=size).astype(float)
    terms = (dx, dy, dx * dx, dx * dy, dy * dy, zk, zk * dx, zk * dy)
    sx, sy, sxx, sxy, syy, sz, szx, szy = (np.bincount(k, t, size) for t in terms)
    A = np.stack([np.stack([cnt, sx, sy], -1), np.stack([sx, sxx, sxy], -1), np.stack([sy, sxy, syy], -1)], -2)
    b = np.stack([sz, szx, szy], -1)
    good = (cnt >= min_points) & (np.abs(np.linalg.det(A)) > 1e-9 * np.maximum(cnt, 1.0) ** 3)
    zn = np.full(size, np.nan)
    zn[good] = np.linalg.solve(A[good], b[good][..., None])[:, 0, 0]
    return zn


def _grid_elements(pts: np.ndarray, nodes: np.ndarray, x0, y0, e: float, nx: int, ny: int, min_points: int):
    """The grid squares with four node heights and ``min_points`` points: node indices (E, 4), cells (E, 2)."""
    ci = np.floor((pts[:, 0] - x0) / e).astype(int)
    cj = np.floor((pts[:, 1] - y0) / e).astype(int)
    ok = (ci >= 0) & (ci < nx) & (cj >= 0) & (cj < ny)
    ccount = np.bincount((cj * nx + ci)[ok], minlength=nx * ny)
    jj, ii = np.mgrid[0:ny, 0:nx]
    ii, jj = ii.ravel(), jj.ravel()
    n00 = jj * (nx + 1) + ii
    quads = np.stack([n00, n00 + 1, n00 + nx + 2, n00 + nx + 1], axis=1)  # counter-clockwise from above
    valid = np.all(np.isfinite(nodes[quads, 2]), axis=1) & (ccount >= min_points)
    quads, ij = quads[valid], np.stack([ii, jj], axis=1)[valid]
    if not len(quads):
        raise VisionError("surface_mesh: no element has data at its four corners")
    return quads, ij
