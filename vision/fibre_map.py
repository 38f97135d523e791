"""Fibre orientation per surface element (the composite digital twin paper's pipeline, steps d to f)."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.errors import NoValidDepth, VisionError
from vision.fibre import METHODS, fibre_directions_stack, lattice_directions_stack
from vision.poses import invert, transform_points
from vision.surface import SurfaceMesh, merge_points, surface_mesh

RANKS = ("good", "acceptable", "not_evaluated")


@dataclass
class ElementResult:
    """What one element shows.

    ``angles_deg`` are in (-90, 90], in the element's tangent plane, measured from the projection of the
    base x axis onto that plane, counter-clockwise about ``normal`` (which points to the camera);
    ``directions`` are the same fibre directions as unit 3D vectors in the base frame, one row a system.
    ``rank`` is one of :data:`RANKS`; ``view`` the index of the frame it was evaluated in (None: not
    evaluated), ``view_angle_deg`` the angle between the normal and the direction to that camera.
    """

    id: int
    centre: np.ndarray
    normal: np.ndarray
    rank: str
    view: int | None = None
    view_angle_deg: float | None = None
    n_systems: int = 0
    angles_deg: tuple[float, ...] = ()
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    confidence: float = 0.0
    spacing_mm: float | None = None  # the yarn spacing the lattice method found

    def to_json(self) -> dict:
        out = {
            "id": int(self.id),
            "x": round(float(self.centre[0]), 3),
            "y": round(float(self.centre[1]), 3),
            "z": round(float(self.centre[2]), 3),
            "n_systems": int(self.n_systems),
            "angles_deg": [round(float(a), 3) for a in self.angles_deg],
            "rank": self.rank,
            "confidence": round(float(self.confidence), 4),
        }
        if self.spacing_mm is not None:
            out["spacing_mm"] = round(float(self.spacing_mm), 4)
        return out


@dataclass
class FibreInspection:
    """The mesh and every element's result (``results[i]`` is element ``i`` of ``mesh``)."""

    mesh: SurfaceMesh
    results: list[ElementResult]
    method: str = "lattice"

    @property
    def evaluated(self) -> list[ElementResult]:
        return [r for r in self.results if r.rank != "not_evaluated"]

    def to_json(self) -> dict:
        return {
            "method": self.method,
            "elements": len(self.results),
            "evaluated": len(self.evaluated),
            "results": [r.to_json() for r in self.results],
        }


@dataclass
class ViewRanking:
    """For every element: the view it is evaluated in (-1: none), the angle between its normal and the
    direction to that camera (deg; NaN where no view sees it) and its rank."""

    view: np.ndarray
    angle_deg: np.ndarray
    rank: np.ndarray


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per normal (E, 3): ``e1``, the base x axis projected onto the tangent plane (the base y axis where the
    normal is within 8 degrees of x), and ``e2 = n x e1``; angles are counter-clockwise from e1 towards e2."""
    n = np.asarray(normals, float)
    ref = np.tile([1.0, 0.0, 0.0], (len(n), 1))
    ref[np.abs(n[:, 0]) > np.cos(np.radians(8.0))] = [0.0, 1.0, 0.0]
    e1 = ref - (ref * n).sum(axis=1, keepdims=True) * n
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def _project(frame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions (N, 2) and camera depths (N,) of base-frame points, with the frame's distortion."""
    T_cam_base = invert(frame.T_base_cam)
    cam = transform_points(T_cam_base, points)
    dist = frame.dist if frame.dist is not None else np.zeros(5)
    uv, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), frame.K, dist)
    uv = uv.reshape(-1, 2)
    uv[cam[:, 2] <= 0] = np.nan
    return uv, cam[:, 2]


def _squares(mesh: SurfaceMesh, scale: float = 1.0) -> np.ndarray:
    """(E, 4, 3) the corners of each element's square in its tangent plane, of side ``scale`` elements, in
    the order top-left, top-right, bottom-right, bottom-left as seen with e1 right and e2 up."""
    e1, e2 = tangent_frames(mesh.normals)
    h = 0.5 * mesh.element_mm * scale
    c = mesh.centres[:, None, :]
    signs = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], float)
    return c + h * (signs[None, :, 0, None] * e1[:, None, :] + signs[None, :, 1, None] * e2[:, None, :])


def rank_views(
    mesh: SurfaceMesh,
    frames,
    good_deg: float = 45.0,
    acceptable_deg: float = 65.0,
    occlusion_mm: float = 10.0,
) -> ViewRanking:
    """Rank every element in every view by the angle between its normal and the direction to the camera
    (the paper's element quality); each element is evaluated in its best view only.

    A view sees an element when the element's square lies inside the image, faces the camera, and the
    frame's depth at its centre is that of the element (within ``occlusion_mm``, or no depth there).
    Ranks: "good" up to ``good_deg``, "acceptable" up to ``acceptable_deg``, else "not_evaluated".
    """
    if not 0 < good_deg <= acceptable_deg < 90:
        raise VisionError(f"rank_views: need 0 < good_deg <= acceptable_deg < 90, got {good_deg}, {acceptable_deg}")
    e = len(mesh)
    best = np.full(e, -1)
    best_angle = np.full(e, np.inf)
    corners = _squares(mesh).reshape(-1, 3)
    for v, frame in enumerate(frames):
        h, w = frame.shape
        to_cam = frame.T_base_cam[:3, 3] - mesh.centres
        cosang = (to_cam * mesh.normals).sum(axis=1) / np.linalg.norm(to_cam, axis=1)
        angle = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        uv, _ = _project(frame, corners)
        uv = uv.reshape(e, 4, 2)
        inside = np.all((uv[..., 0] >= 1) & (uv[..., 0] <= w - 2) & (uv[..., 1] >= 1) & (uv[..., 1] <= h - 2), axis=1)
        cuv, cz = _project(frame, mesh.centres)
        seen = inside & (angle < 90.0)
        iu = np.clip(np.nan_to_num(np.round(cuv[:, 0]), nan=0).astype(int), 0, w - 1)
        iv = np.clip(np.nan_to_num(np.round(cuv[:, 1]), nan=0).astype(int), 0, h - 1)
        d = frame.depth_mm[iv, iu].astype(float)
        seen &= (d <= 0) | (np.abs(d - cz) <= occlusion_mm)
        better = seen & (angle < best_angle)
        best[better] = v
        best_angle[better] = angle[better]
    rank = np.full(e, "not_evaluated", dtype=object)
    rank[best_angle <= acceptable_deg] = "acceptable"
    rank[best_angle <= good_deg] = "good"
    best[rank == "not_evaluated"] = -1
    return ViewRanking(best, np.where(np.isfinite(best_angle), best_angle, np.nan), rank)


def rectified_tiles(frame, mesh: SurfaceMesh, ids: np.ndarray, tile_px: int, margin_px: int = 4) -> np.ndarray:
    """The patches of elements ``ids`` rectified onto their tangent planes (the paper's step f): for each,
    the image of its square (e1 right, e2 up) with ``margin_px`` of its surroundings, through the
    homography from the square's corners projected into the colour image. (len(ids), S, S) grey, float32,
    S = ``tile_px + 2 * margin_px``."""
    grey = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY).astype(np.float32)
    size = tile_px + 2 * margin_px
    scale = size / tile_px
    sq = _squares(mesh, scale)[ids]
    uv, _ = _project(frame, sq.reshape(-1, 3))
    uv = uv.reshape(-1, 4, 2).astype(np.float32)
    # tile pixel centres are at integer coordinates: the square's corners are half a pixel outside them
    src = np.array([[-0.5, -0.5], [size - 0.5, -0.5], [size - 0.5, size - 0.5], [-0.5, size - 0.5]], np.float32)
    out = np.empty((len(ids), size, size), np.float32)
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    for k in range(len(ids)):
        H = cv2.getPerspectiveTransform(src, uv[k])
        out[k] = cv2.warpPerspective(grey, H, (size, size), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return out


def evaluate(
    mesh: SurfaceMesh,
    frames,
    good_deg: float = 45.0,
    acceptable_deg: float = 65.0,
    max_systems: int = 3,
    min_tile_px: int = 16,
    max_tile_px: int = 96,
    oversample: float = 1.0,
    method: str = "lattice",
) -> FibreInspection:
    """Fibre orientation on every element of ``mesh`` that a frame sees well enough.

    Each element is read in its best view (:func:`rank_views`), its patch rectified onto its tangent plane
    at the view's resolution (the tile side is the elements' median size in pixels there, within
    [``min_tile_px``, ``max_tile_px``], times ``oversample``: 1.5 reads a 2/2 twill at 7 px a yarn about
    0.3 degrees better, at twice the time), and its fibre systems found by
    :func:`vision.fibre.fibre_directions` on the rectified patch, so angles are in the tangent plane from e1
    towards e2 (:func:`tangent_frames`).

    ``method``: ``"lattice"`` (:func:`vision.fibre.lattice_directions_stack`: the weave's lattice in the
    spectrum of a window of 1.5 elements about each element, the systems' angles from the element's
    gradients; each element gets the yarn spacing found, ``spacing_mm``) or ``"hog"`` (the paper's
    histogram of gradient orientations alone, :func:`vision.fibre.fibre_directions_stack`).
    """
    if method not in METHODS:
        raise VisionError(f"evaluate: method must be one of {', '.join(METHODS)}, got {method!r}")
    ranking = rank_views(mesh, frames, good_deg, acceptable_deg)
    e1, e2 = tangent_frames(mesh.normals)
    results = [ElementResult(i, mesh.centres[i], mesh.normals[i], str(ranking.rank[i])) for i in range(len(mesh))]
    for v, frame in enumerate(frames):
        ids = np.flatnonzero(ranking.view == v)
        if not len(ids):
            continue
        _, z = _project(frame, mesh.centres[ids])
        px_per_mm = frame.K[0, 0] / np.maximum(z, 1e-6)
        tile = int(np.clip(np.round(np.median(px_per_mm) * mesh.element_mm * oversample), min_tile_px, max_tile_px))
        if method == "hog":
            found = fibre_directions_stack(rectified_tiles(frame, mesh, ids, tile), 4, max_systems)
        else:
            window = max(4, int(round(0.25 * tile)))  # a window of 1.5 elements for the spectrum
            found = lattice_directions_stack(rectified_tiles(frame, mesh, ids, tile, window), tile, 4, max_systems)
        mm_per_px = mesh.element_mm / tile
        for i, f in zip(ids, found, strict=True):
            a = np.radians(np.asarray(f.angles_deg, float))
            r = results[i]
            r.view = v
            r.view_angle_deg = float(ranking.angle_deg[i])
            r.n_systems = f.n_systems
            r.angles_deg = f.angles_deg
            r.directions = np.cos(a)[:, None] * e1[i] + np.sin(a)[:, None] * e2[i]
            r.confidence = f.confidence
            r.spacing_mm = None if f.spacing_px is None else f.spacing_px * mm_per_px
    return FibreInspection(mesh, results, method)


def inspect_fibre(
    frames,
    box: tuple | None = None,
    element_mm: float = 10.0,
    good_deg: float = 45.0,
    acceptable_deg: float = 65.0,
    max_systems: int = 3,
    stride: int = 4,
    oversample: float = 1.0,
    method: str = "lattice",
) -> FibreInspection:
    """The whole pipeline on frames (each with its ``T_base_cam``): merge their points in the base frame,
    crop to ``box`` (the space of interest), mesh, rank, rectify, read the fibres. ``stride``: every so
    many pixels' depth (rows and columns) builds the mesh (4: about 100 points an element at 4 px/mm);
    ``method``: ``"lattice"`` or ``"hog"`` (:func:`evaluate`)."""
    if not frames:
        raise VisionError("inspect_fibre: no frames")
    for k, f in enumerate(frames):
        if not np.any(f.depth_mm > 0):
            raise NoValidDepth(f"inspect_fibre: frame {k} has no valid depth (every depth_mm pixel is 0)")
    mesh = surface_mesh(merge_points(frames, box, stride), element_mm, box)
    return evaluate(mesh, frames, good_deg, acceptable_deg, max_systems, oversample=oversample, method=method)
