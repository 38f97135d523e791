"""The per-run outputs of a fibre inspection: a table (CSV, JSON), a VTK file, an Abaqus fragment, an overlay.

The composite digital twin paper feeds the element-wise fibre orientations back into a finite element
model for an "as-built" analysis; these functions turn a :class:`vision.fibre_map.FibreInspection` into
what the people downstream open: a table for a spreadsheet, a legacy VTK file for ParaView, an Abaqus
input fragment (nodes, S4R shells, a distribution of local material orientations) for the analyst, and
the colour image with the elements and fibres drawn on it for whoever checks the inspection.

:func:`inspect_frames` runs the inspection on frames and :func:`export` writes all of these, into a folder
or through the caller's writer (a run's store); every other function is pure and returns a string or an
array. Lengths in mm in the base frame; angles in degrees as in :class:`vision.fibre_map.ElementResult`
(in the element's tangent plane, from the projection of the base x axis onto it, counter-clockwise
about the normal, in (-90, 90]); fibre directions are unit 3D vectors, axial (d and -d are the same
fibre system).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from vision.camera import project
from vision.errors import NoValidDepth, VisionError
from vision.fibre_map import RANKS, FibreInspection, inspect_fibre
from vision.poses import invert, transform_points

#: At most this many fibre systems per element go into the table and the VTK file.
MAX_SYSTEMS = 3

#: The table's columns, in order.
COLUMNS = (
    "id",
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "rank",
    "view",
    "view_angle_deg",
    "confidence",
    "n_systems",
    *(f"angle_{k}_deg" for k in range(1, MAX_SYSTEMS + 1)),
    *(f"d{k}{c}" for k in range(1, MAX_SYSTEMS + 1) for c in "xyz"),
)

#: The integer code of each rank in the VTK file: 0 good, 1 acceptable, 2 not evaluated.
RANK_CODES = {name: code for code, name in enumerate(RANKS)}


def _num(v, ndigits: int) -> float | None:
    """A rounded float, or None where there is no (finite) value."""
    if v is None:
        return None
    v = float(v)
    return round(v, ndigits) + 0.0 if math.isfinite(v) else None  # + 0.0: no "-0.0" in the table


def table_rows(inspection: FibreInspection) -> list[dict]:
    """One dict per element with the keys :data:`COLUMNS`, in the mesh's element order.

    Positions (the element centre) in mm rounded to 3 decimals, normals and fibre directions to 6,
    angles to 3, the confidence to 4 (as :meth:`FibreInspection.to_json`); ``rank`` is the rank's name;
    ``view`` the index of the frame the element was read in. Absent values (no view, fewer than three
    fibre systems) are None. Only the first :data:`MAX_SYSTEMS` systems are listed; ``n_systems`` is the
    number found.
    """
    rows = []
    vectors = _fibre_vectors(inspection).tolist()
    for r, dv in zip(inspection.results, vectors, strict=True):
        c = np.asarray(r.centre, float).reshape(3).tolist()
        n = np.asarray(r.normal, float).reshape(3).tolist()
        angles = list(r.angles_deg)[:MAX_SYSTEMS]
        d = dv[: min(len(np.asarray(r.directions).reshape(-1, 3)), MAX_SYSTEMS)]
        row = {
            "id": int(r.id),
            "x": _num(c[0], 3),
            "y": _num(c[1], 3),
            "z": _num(c[2], 3),
            "nx": _num(n[0], 6),
            "ny": _num(n[1], 6),
            "nz": _num(n[2], 6),
            "rank": r.rank,
            "view": None if r.view is None else int(r.view),
            "view_angle_deg": _num(r.view_angle_deg, 3),
            "confidence": _num(r.confidence, 4),
            "n_systems": int(r.n_systems),
        }
        for k in range(MAX_SYSTEMS):
            row[f"angle_{k + 1}_deg"] = _num(angles[k], 3) if k < len(angles) else None
        for k in range(MAX_SYSTEMS):
            for j, axis in enumerate("xyz"):
                row[f"d{k + 1}{axis}"] = _num(d[k][j], 6) if k < len(d) else None
        rows.append(row)
    return rows


def to_csv(inspection: FibreInspection) -> str:
    """The table of :func:`table_rows` as CSV text: a header of :data:`COLUMNS`, empty cells where absent.

    Lines end with ``\\n``; write it with ``newline=""`` (or ``Path.write_text``) to keep them so.
    """
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(table_rows(inspection))
    return out.getvalue()


def to_json_text(inspection: FibreInspection, indent: int | None = 1) -> str:
    """:meth:`FibreInspection.to_json` (schema unchanged) with the rows of :func:`table_rows` added under
    ``"table"``, as JSON text."""
    return json.dumps({**inspection.to_json(), "table": table_rows(inspection)}, indent=indent) + "\n"


# ---------------------------------------------------------------------------------------------- mesh


def _checked(inspection: FibreInspection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The used nodes (their indices into ``mesh.nodes``), their positions, and the elements renumbered
    to them; raises :class:`VisionError` when the results do not match the mesh."""
    mesh = inspection.mesh
    elements = np.asarray(mesh.elements, int).reshape(-1, 4)
    if len(inspection.results) != len(elements):
        raise VisionError(f"fibre export: {len(inspection.results)} results for a mesh of {len(elements)} elements")
    if len(elements) == 0:
        raise VisionError("fibre export: the mesh has no elements")
    nodes = np.asarray(mesh.nodes, float).reshape(-1, 3)
    if elements.min() < 0 or elements.max() >= len(nodes):
        raise VisionError(f"fibre export: an element refers to a node outside the mesh's {len(nodes)} nodes")
    used, inverse = np.unique(elements, return_inverse=True)
    if not np.all(np.isfinite(nodes[used])):
        raise VisionError("fibre export: a node of an element has no finite position")
    return used, nodes[used], inverse.reshape(-1, 4)


def _fibre_vectors(inspection: FibreInspection) -> np.ndarray:
    """(E, MAX_SYSTEMS, 3) unit fibre direction per element and system, zeros where absent."""
    out = np.zeros((len(inspection.results), MAX_SYSTEMS, 3))
    for i, r in enumerate(inspection.results):
        d = np.asarray(r.directions, float).reshape(-1, 3)[:MAX_SYSTEMS]
        out[i, : len(d)] = d
    n = np.linalg.norm(out, axis=2, keepdims=True)
    return np.divide(out, n, out=np.zeros_like(out), where=n > 0)


# ----------------------------------------------------------------------------------------------- VTK


def _vtk_floats(values: np.ndarray, per_line: int, digits: int = 9) -> list[str]:
    a = np.asarray(values, float).reshape(-1, per_line)
    a = np.where(np.abs(a) < 1e-12, 0.0, a)
    fmt = " ".join([f"%.{digits}g"] * per_line)
    return [fmt % row for row in map(tuple, a.tolist())]


def to_vtk(inspection: FibreInspection, title: str = "fibre orientation") -> str:
    """The mesh and its results as a legacy ASCII VTK file (``DATASET UNSTRUCTURED_GRID`` of VTK_QUAD
    cells), for ParaView.

    POINTS are the nodes the elements use (base frame, mm), CELLS the quads in the mesh's element order
    and node order (counter-clockwise about the normal). CELL_DATA: SCALARS ``rank`` (int: 0 good,
    1 acceptable, 2 not evaluated), ``n_systems`` (int), ``view`` (int, -1 where none), ``id`` (int, the
    result's id), ``confidence`` (float), ``view_angle_deg`` (float, -1 where none); VECTORS ``fibre_1``,
    ``fibre_2``, ``fibre_3`` (unit direction of each system, zeros where absent) and ``normal``.
    POINT_DATA: ``node`` (int, the node's index in ``mesh.nodes``). Fibre vectors are axial: show them in
    ParaView with a Glyph of type Line (or a two-sided arrow), scaled to about the element size.
    """
    used, points, cells = _checked(inspection)
    results = inspection.results
    e = len(results)
    head = " ".join(str(title).split())[:250] or "fibre orientation"
    lines = ["# vtk DataFile Version 3.0", head, "ASCII", "DATASET UNSTRUCTURED_GRID"]
    lines.append(f"POINTS {len(points)} double")
    lines += _vtk_floats(points, 3, 10)
    lines.append(f"CELLS {e} {5 * e}")
    lines += ["4 " + " ".join(str(int(k)) for k in q) for q in cells]
    lines.append(f"CELL_TYPES {e}")
    lines += ["9"] * e  # VTK_QUAD
    lines.append(f"CELL_DATA {e}")

    def scalars(name: str, kind: str, values) -> None:
        lines.extend([f"SCALARS {name} {kind} 1", "LOOKUP_TABLE default"])
        if kind == "int":
            lines.extend(str(int(v)) for v in values)
        else:
            lines.extend(_vtk_floats(values, 1))

    for r in results:
        if r.rank not in RANK_CODES:
            raise VisionError(f"fibre export: element {r.id} has an unknown rank {r.rank!r} (one of {RANKS})")
    scalars("rank", "int", [RANK_CODES[r.rank] for r in results])
    scalars("n_systems", "int", [r.n_systems for r in results])
    scalars("view", "int", [-1 if r.view is None else r.view for r in results])
    scalars("id", "int", [r.id for r in results])
    scalars("confidence", "double", [_num(r.confidence, 6) or 0.0 for r in results])
    va = [_num(r.view_angle_deg, 6) for r in results]
    scalars("view_angle_deg", "double", [-1.0 if v is None else v for v in va])
    fibres = _fibre_vectors(inspection)
    for k in range(MAX_SYSTEMS):
        lines.append(f"VECTORS fibre_{k + 1} double")
        lines += _vtk_floats(fibres[:, k], 3)
    normals = np.array([np.asarray(r.normal, float).reshape(3) for r in results])
    lines.append("VECTORS normal double")
    lines += _vtk_floats(np.nan_to_num(normals), 3)
    lines.append(f"POINT_DATA {len(points)}")
    lines += ["SCALARS node int 1", "LOOKUP_TABLE default"]
    lines += [str(int(k)) for k in used]
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------------------------------- Abaqus

_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def _abq(v: float, digits: int = 10) -> str:
    """A float as Abaqus reads it: always with a decimal point (``1.``, ``-0.25``, ``1.5e-07``)."""
    v = float(v)
    if not np.isfinite(v):
        raise VisionError(f"fibre export: cannot write the non-finite value {v} to Abaqus")
    if abs(v) < 1e-12:
        return "0."
    s = f"{v:.{digits}g}"
    mantissa, _, exponent = s.partition("e")
    if "." not in mantissa:
        mantissa += "."
    return mantissa + ("e" + exponent if exponent else "")


def _id_lines(ids, per_line: int = 16) -> list[str]:
    ids = [str(int(i)) for i in ids]
    return [", ".join(ids[k : k + per_line]) for k in range(0, len(ids), per_line)]


def abaqus_axes(inspection: FibreInspection) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """The local axes written to Abaqus: for each element with a fibre direction (rank not
    "not_evaluated", at least one system), its 1-based Abaqus id -> ``(a, b)``: ``a`` the unit fibre
    direction of system 1 (the local 1-axis), ``b = normal x a`` normalised (in the local 1-2 plane, so
    that the local 3-axis is the element's normal)."""
    results = inspection.results
    if not results:
        return {}
    a = _fibre_vectors(inspection)[:, 0]  # (E, 3), zeros where there is no system
    normals = np.array([np.asarray(r.normal, float).reshape(3) for r in results])
    b = np.cross(normals, a)
    nb = np.linalg.norm(b, axis=1)
    evaluated = np.array([r.rank != "not_evaluated" for r in results])
    # (a fibre along the normal is not a direction in the surface)
    keep = evaluated & np.any(a != 0, axis=1) & (nb >= 1e-6)
    return {int(i) + 1: (a[i], b[i] / nb[i]) for i in np.flatnonzero(keep)}


def to_abaqus(inspection: FibreInspection, part: str = "PREFORM", element_type: str = "S4R") -> str:
    """An Abaqus input fragment of the inspected surface with its as-built fibre orientation.

    ``*NODE`` (1-based ids: index in ``mesh.nodes`` + 1; only the nodes the elements use),
    ``*ELEMENT, TYPE={element_type}, ELSET={part}`` (id: element index + 1, nodes counter-clockwise about the
    normal, so the shells' positive normal is the element's, towards the camera), element sets
    ``{part}_EVALUATED`` (elements with a fibre direction), ``{part}_NOT_EVALUATED`` (the others),
    ``{part}_GOOD`` and ``{part}_ACCEPTABLE`` (the ranks), then ``*DISTRIBUTION TABLE, NAME={part}_FIBRE_TABLE``
    (``COORD3D, COORD3D``), ``*DISTRIBUTION, NAME={part}_FIBRE, LOCATION=ELEMENT, TABLE={part}_FIBRE_TABLE``
    with a default line (global x and y, which Abaqus projects onto each shell: the angle-0 reference of
    the inspection) and one line per evaluated element, ``element, a1, a2, a3, b1, b2, b3`` with ``a``
    the fibre direction of system 1 and ``b = normal x a`` (:func:`abaqus_axes`), and
    ``*ORIENTATION, NAME={part}_FIBRE_ORI, DEFINITION=COORDINATES, SYSTEM=RECTANGULAR`` whose data line is
    the distribution's name, with ``3, 0.`` (no additional rotation about the shell normal).

    With the origin ``c`` at its default (the global origin) the points ``a`` and ``b`` are direction
    vectors. Elements not evaluated take the default line. The section is left to the analyst (a comment
    shows the line to add). Lines hold at most 16 fields and stay well under 256 characters.
    """
    if not _NAME.fullmatch(part) or len(part) > 60:
        raise ValueError(f"to_abaqus: part must be a letter then letters, digits or _, at most 60 long: {part!r}")
    if not _NAME.fullmatch(element_type):
        raise ValueError(f"to_abaqus: bad element type {element_type!r}")
    used, points, _ = _checked(inspection)
    mesh, results = inspection.mesh, inspection.results
    elements = np.asarray(mesh.elements, int).reshape(-1, 4)
    axes = abaqus_axes(inspection)
    evaluated = sorted(axes)
    others = [i + 1 for i in range(len(results)) if i + 1 not in axes]
    table, dist, ori = f"{part}_FIBRE_TABLE", f"{part}_FIBRE", f"{part}_FIBRE_ORI"
    multi = sum(1 for r in results if r.n_systems > 1)
    lines = [
        f"** {part}: as-built fibre orientation from a vision inspection (cell, vision.fibre_export)",
        f"** {len(results)} {element_type} elements, {len(evaluated)} with a measured fibre direction,"
        f" {len(others)} without (ELSET {part}_NOT_EVALUATED)",
        "** Units: mm; coordinates in the robot base frame. Element id = inspection element index + 1,",
        "** node id = mesh node index + 1; element nodes counter-clockwise about the normal (towards the camera).",
        "** Local material axes per element (*DISTRIBUTION below): 1 = the fibre direction of system 1,",
        "** 3 = the element normal, 2 = 3 x 1. Fibre angles in the inspection's table are in the element's",
        "** tangent plane, from the projection of the base x axis onto it, counter-clockwise about the normal,",
        "** in (-90, 90] degrees; fibre directions are axial (d and -d are the same system).",
        f"** {multi} elements show more than one fibre system (woven, triaxial): only system 1 sets the axes",
        "** here; the others' directions are in the inspection's CSV / VTK outputs.",
        "** Elements not evaluated (or without a fibre system) take the default line: global x and y projected",
        "** onto the shell, the inspection's angle-0 reference (except within 8 deg of vertical).",
        "** The *DISTRIBUTION TABLE is model-level data: keep it outside *PART ... *END PART.",
        "** Add the section, e.g.:",
        f"**   *SHELL SECTION, ELSET={part}, MATERIAL=<material>, ORIENTATION={ori}",
        "**   <thickness>, <integration points>",
        "**",
        f"*DISTRIBUTION TABLE, NAME={table}",
        "COORD3D, COORD3D",
        f"*NODE, NSET={part}_NODES",
    ]
    lines += [f"{int(k) + 1}, " + ", ".join(_abq(v) for v in p) for k, p in zip(used, points, strict=True)]
    lines.append(f"*ELEMENT, TYPE={element_type}, ELSET={part}")
    lines += [f"{i + 1}, " + ", ".join(str(int(k) + 1) for k in q) for i, q in enumerate(elements)]
    sets = {
        f"{part}_EVALUATED": evaluated,
        f"{part}_NOT_EVALUATED": others,
        f"{part}_GOOD": [i + 1 for i, r in enumerate(results) if r.rank == "good"],
        f"{part}_ACCEPTABLE": [i + 1 for i, r in enumerate(results) if r.rank == "acceptable"],
    }
    for name, ids in sets.items():
        if ids:
            lines.append(f"*ELSET, ELSET={name}")
            lines += _id_lines(ids)
        else:
            lines.append(f"** (no element in {name})")
    lines.append(f"*DISTRIBUTION, NAME={dist}, LOCATION=ELEMENT, TABLE={table}")
    lines.append(", 1., 0., 0., 0., 1., 0.")
    for eid in evaluated:
        a, b = axes[eid]
        lines.append(f"{eid}, " + ", ".join(_abq(v, 9) for v in (*a, *b)))
    lines.append(f"*ORIENTATION, NAME={ori}, DEFINITION=COORDINATES, SYSTEM=RECTANGULAR")
    lines.append(dist)
    lines.append("3, 0.")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------- overlay

_GOOD = (40, 220, 60)
_ACCEPTABLE = (255, 176, 0)
_GREY = (150, 150, 150)


def angle_colour(angle_deg: float) -> tuple[int, int, int]:
    """The overlay's colour of a fibre direction: a hue around the colour wheel over (-90, 90], so one
    direction has one colour everywhere (a red -90/90, yellow-green -30, cyan 0... blue-magenta 60)."""
    hue = int(round((float(angle_deg) + 90.0) % 180.0))  # OpenCV's hue: 0-179 for 0-358 degrees
    rgb = cv2.cvtColor(np.array([[[hue, 255, 255]]], np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return int(rgb[0]), int(rgb[1]), int(rgb[2])


_NEAR_MM = 1.0  # points closer to the camera plane than this are not drawn
_FAR_PX = 1e5  # nor what projects this far outside the image


def _to_pixels(points_base: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray, dist, shape) -> tuple:
    """Pixels (N, 2) of base-frame points, with the distortion when there is one, and whether each can be
    drawn: in front of the camera (by more than 1 mm), and with a distortion model also, by the pinhole
    model, within an image's size of the image (distortion polynomials fold points far outside the field
    of view back into it)."""
    cam = transform_points(invert(T_base_cam), np.asarray(points_base, float).reshape(-1, 3))
    uv, z = project(cam, K)
    with np.errstate(invalid="ignore"):
        ok = (z > _NEAR_MM) & np.all(np.abs(uv) < _FAR_PX, axis=1)
        if dist is None or not np.any(np.asarray(dist, float) != 0):
            return uv, ok
        h, w = shape
        ok &= (uv[:, 0] > -w) & (uv[:, 0] < 2 * w) & (uv[:, 1] > -h) & (uv[:, 1] < 2 * h)
    if ok.any():
        d, _ = cv2.projectPoints(cam[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float), dist)
        uv = uv.copy()
        uv[ok] = d.reshape(-1, 2)
        ok &= np.all(np.abs(uv) < _FAR_PX, axis=1)
    return uv, ok


def _fix(uv: np.ndarray) -> np.ndarray:
    """Sub-pixel coordinates for cv2 drawing with ``shift=4``."""
    return np.round(np.asarray(uv) * 16).astype(np.int32)


def overlay(
    color: np.ndarray,
    K: np.ndarray,
    T_base_cam: np.ndarray,
    inspection: FibreInspection,
    view: int,
    dist: np.ndarray | None = None,
    fibre_half_length: float = 0.5,
    legend: bool = True,
) -> np.ndarray:
    """A copy of ``color`` (H, W, 3 uint8 RGB, the frame of ``view``) with the inspection drawn on it.

    Elements evaluated in ``view``: the outline, green for "good" and amber for "acceptable", and a line
    per fibre system through the projected centre along the system's 3D direction (from
    ``centre - h d`` to ``centre + h d``, ``h = fibre_half_length`` elements), coloured by its angle
    (:func:`angle_colour`). Every other element (read in another view, or not evaluated) that projects into
    the image gets a thin grey outline. Nothing behind the camera (closer than 1 mm to its plane) is
    drawn: an outline needs its four corners in front, a fibre line both its ends. ``K`` (3x3) and
    ``dist`` (OpenCV distortion coefficients, or None) are the colour camera's, ``T_base_cam`` its pose.
    A legend goes in the top-left corner unless ``legend`` is False.
    """
    img = np.ascontiguousarray(np.array(color, dtype=np.uint8, copy=True))
    if img.ndim != 3 or img.shape[2] != 3:
        raise VisionError(f"overlay: the colour image must be (H, W, 3), got {img.shape}")
    _checked(inspection)
    mesh, results = inspection.mesh, inspection.results
    h, w = img.shape[:2]
    thick = max(1, round(h / 480))
    corners = mesh.corners()
    uv, ok = _to_pixels(corners.reshape(-1, 3), K, T_base_cam, dist, (h, w))
    uv, ok = uv.reshape(-1, 4, 2), ok.reshape(-1, 4).all(axis=1)
    here = np.array([r.view == view and r.rank in ("good", "acceptable") for r in results])
    with np.errstate(invalid="ignore"):
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        in_image = ok & (hi[:, 0] >= 0) & (lo[:, 0] <= w - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= h - 1)
    for i in np.flatnonzero(in_image & ~here):
        cv2.polylines(img, [_fix(uv[i]).reshape(-1, 1, 2)], True, _GREY, 1, cv2.LINE_AA, shift=4)
    for i in np.flatnonzero(ok & here):
        colour = _GOOD if results[i].rank == "good" else _ACCEPTABLE
        cv2.polylines(img, [_fix(uv[i]).reshape(-1, 1, 2)], True, colour, 2 * thick, cv2.LINE_AA, shift=4)
    half = fibre_half_length * mesh.element_mm
    idx = np.flatnonzero(here)
    if len(idx):  # every fibre line's ends projected at once
        d = _fibre_vectors(inspection)[idx]  # (M, S, 3), zeros where absent
        has = np.linalg.norm(d, axis=2) > 0
        c = np.asarray(mesh.centres, float)[idx][:, None, :]
        ends = np.concatenate([(c - half * d).reshape(-1, 3), (c + half * d).reshape(-1, 3)])
        e_uv, e_ok = _to_pixels(ends, K, T_base_cam, dist, (h, w))
        e_uv = np.where(e_ok[:, None], e_uv, 0.0)  # what is not drawn: no NaN to cast
        m = len(idx) * MAX_SYSTEMS
        p_all, q_all = _fix(e_uv[:m]).tolist(), _fix(e_uv[m:]).tolist()
        drawn = (e_ok[:m] & e_ok[m:] & has.reshape(-1)).reshape(len(idx), MAX_SYSTEMS)
        for row, i in enumerate(idx):
            angles = results[i].angles_deg
            for s in np.flatnonzero(drawn[row]):
                k = row * MAX_SYSTEMS + s
                colour = angle_colour(angles[s]) if s < len(angles) else _GREY
                cv2.line(img, tuple(p_all[k]), tuple(q_all[k]), colour, thick + 1, cv2.LINE_AA, shift=4)
    if legend:
        _legend(img, view, thick)
    return img


def _legend(img: np.ndarray, view: int, thick: int) -> None:
    """A small key in the top-left corner."""
    h = img.shape[0]
    scale = max(0.35, h / 1800)
    row = int(round(22 * scale / 0.4))
    items = [
        ("good", _GOOD, "box"),
        ("acceptable", _ACCEPTABLE, "box"),
        ("other view / not evaluated", _GREY, "box"),
        *((f"fibres at {a:+d} deg", angle_colour(a), "line") for a in (-60, -30, 0, 30, 60, 90)),
    ]
    x0, y0 = 8, 8
    width = int(round(250 * scale / 0.4))
    height = row * (len(items) + 1) + 6
    box = img[y0 : y0 + height, x0 : x0 + width]
    box[:] = (box.astype(np.float32) * 0.35).astype(np.uint8)  # darken the background under the key
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(
        img, f"fibre inspection, view {view}", (x0 + 6, y0 + row - 6), font, scale, (255, 255, 255), 1, cv2.LINE_AA
    )
    for k, (text, colour, kind) in enumerate(items, start=1):
        yc = y0 + row * k + row // 2
        if kind == "box":
            cv2.rectangle(img, (x0 + 8, yc - row // 3), (x0 + 8 + row, yc + row // 3), colour, thick, cv2.LINE_AA)
        else:
            cv2.line(img, (x0 + 8, yc), (x0 + 8 + row, yc), colour, thick + 1, cv2.LINE_AA)
        cv2.putText(img, text, (x0 + 16 + row, yc + row // 4), font, scale, colour, 1, cv2.LINE_AA)


# ------------------------------------------------------------------------------------ the pipeline


def require_depth(frames: Sequence, names: Sequence[str]) -> None:
    """Raise :class:`NoValidDepth` naming the first of ``frames`` (called ``names``) without a pixel of depth."""
    for name, f in zip(names, frames, strict=True):
        if not np.any(f.depth_mm > 0):
            raise NoValidDepth(f"{name}: the frame has no valid depth (every depth_mm pixel is 0): nothing to mesh")


def inspect_frames(
    frames: Sequence,
    element_mm: float = 10.0,
    space: tuple | None = None,
    good_deg: float = 45.0,
    acceptable_deg: float = 65.0,
    max_systems: int = 3,
    method: str = "lattice",
) -> FibreInspection:
    """The fibre inspection of ``frames`` (each with its ``T_base_cam``, from one or more views): their points
    merged in the base frame and cropped to ``space = (lo_xyz, hi_xyz)`` (default: every point), meshed into
    elements of ``element_mm``, each ranked by its view angle (``good_deg``, ``acceptable_deg``) and read for
    up to ``max_systems`` fibre systems in its best view by ``method`` (``"lattice"`` or ``"hog"``,
    :func:`vision.fibre_map.inspect_fibre`)."""
    box = None if space is None else (np.asarray(space[0], float), np.asarray(space[1], float))
    return inspect_fibre(frames, box, element_mm, good_deg, acceptable_deg, max_systems=max_systems, method=method)


class FibreWriter(Protocol):
    """Where :func:`export` puts its outputs; each method returns what it wrote (a path), or None when the
    writer keeps no such output."""

    def text(self, name: str, text: str) -> str | None: ...

    def image(self, view: int, rgb: np.ndarray) -> str | None: ...


class FolderWriter:
    """A :class:`FibreWriter` into a folder (made if need be): the texts by their names, the overlay of view
    ``v`` as ``overlay_<v:03d>.png``; it returns the paths written."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def text(self, name: str, text: str) -> str:
        path = self.folder / name
        path.write_text(text)
        return str(path)

    def image(self, view: int, rgb: np.ndarray) -> str:
        path = self.folder / f"overlay_{view:03d}.png"
        # fast PNG compression (the default level takes several times as long for a few % smaller files)
        if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1]):
            raise OSError(f"{path}: could not write the image")
        return str(path)


def export(
    inspection: FibreInspection,
    frames: Sequence,
    to: str | os.PathLike[str] | FibreWriter,
    title: str = "fibre orientation",
    every_view: bool = True,
) -> dict[str, str]:
    """Write an inspection's outputs: the element table as ``elements.csv`` (:func:`to_csv`) and
    ``elements.json`` (:meth:`FibreInspection.to_json`), the mesh for ParaView as ``surface.vtk``
    (:func:`to_vtk`, with ``title``), the Abaqus fragment as ``orientations.inp`` (:func:`to_abaqus`), then
    the :func:`overlay` of each of ``frames`` (the inspection's views; without ``every_view`` only of those an
    element was read in).

    ``to`` is a folder (:class:`FolderWriter`) or a :class:`FibreWriter`. Returns what was written, by key:
    ``csv``, ``json``, ``vtk``, ``abaqus`` and ``overlay_<view>``. The writer's ``OSError`` is the caller's.
    """
    writer = FolderWriter(to) if isinstance(to, (str, os.PathLike)) else to
    files = {
        "csv": writer.text("elements.csv", to_csv(inspection)),
        "json": writer.text("elements.json", json.dumps(inspection.to_json()) + "\n"),
        "vtk": writer.text("surface.vtk", to_vtk(inspection, title=title)),
        "abaqus": writer.text("orientations.inp", to_abaqus(inspection)),
    }
    for v, f in enumerate(frames):
        if every_view or any(r.view == v for r in inspection.results):
            files[f"overlay_{v}"] = writer.image(v, overlay(f.color, f.K, f.T_base_cam, inspection, v, f.dist))
    return {k: w for k, w in files.items() if w is not None}
