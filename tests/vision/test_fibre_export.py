"""The outputs of a fibre inspection, read back: CSV, JSON, legacy VTK, the Abaqus fragment, the overlay."""

import csv
import io
import json

import numpy as np
import pytest

from vision.camera import intrinsics, project_from_base
from vision.errors import NoValidDepth, VisionError
from vision.fibre_export import (
    COLUMNS,
    abaqus_axes,
    export,
    overlay,
    require_depth,
    table_rows,
    to_abaqus,
    to_csv,
    to_json_text,
    to_vtk,
)
from vision.fibre_map import ElementResult, FibreInspection, tangent_frames
from vision.frame import Frame
from vision.poses import make_pose
from vision.surface import SurfaceMesh

# ------------------------------------------------------------------------------------------ the data


def _mesh() -> SurfaceMesh:
    """3 x 2 elements of 10 mm on z = 0, the last column (x 20..30) raised to z = 10 at x = 30, so its
    two elements are tilted 45 degrees about y. Elements in rows of x (id = 3 j + i), as surface_mesh."""
    xs, ys = np.arange(4) * 10.0, np.arange(3) * 10.0
    gx, gy = np.meshgrid(xs, ys)
    gz = np.where(gx == 30.0, 10.0, 0.0)
    nodes = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    quads, ij = [], []
    for j in range(2):
        for i in range(3):
            n00 = j * 4 + i
            quads.append([n00, n00 + 1, n00 + 5, n00 + 4])
            ij.append([i, j])
    quads = np.array(quads)
    c = nodes[quads]
    normals = np.cross(c[:, 2] - c[:, 0], c[:, 3] - c[:, 1])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return SurfaceMesh(10.0, nodes, quads, c.mean(axis=1), normals, np.array(ij))


#: element -> (rank, view, view angle, angles of the fibre systems, confidence)
_SPEC = {
    0: ("good", 0, 12.0, (30.0,), 0.9),  # UD
    1: ("acceptable", 0, 50.0, (0.0, 90.0), 0.7),  # woven
    2: ("not_evaluated", None, None, (), 0.0),  # tilted, not evaluated
    3: ("good", 1, 20.0, (-45.0,), 0.8),  # read in the other view
    4: ("good", 0, 5.0, (10.0, 100.0 - 180.0), 0.6),  # woven, -80
    5: ("acceptable", 0, 60.0, (0.0, 60.0, -60.0), 0.5),  # tilted, triaxial
}


def _inspection() -> FibreInspection:
    mesh = _mesh()
    e1, e2 = tangent_frames(mesh.normals)
    results = []
    for i in range(len(mesh)):
        rank, view, va, angles, conf = _SPEC[i]
        a = np.radians(np.asarray(angles, float))
        d = np.cos(a)[:, None] * e1[i] + np.sin(a)[:, None] * e2[i]
        results.append(
            ElementResult(
                i, mesh.centres[i], mesh.normals[i], rank, view, va, len(angles), angles, d.reshape(-1, 3), conf
            )
        )
    return FibreInspection(mesh, results)


def test_the_test_mesh_is_what_it_says():
    m = _mesh()
    assert len(m) == 6
    assert np.allclose(m.normals[0], [0, 0, 1])
    assert np.allclose(m.normals[2], [-np.sqrt(0.5), 0, np.sqrt(0.5)])
    assert np.allclose(m.centres[5], [25, 15, 5])


# ------------------------------------------------------------------------------------------- CSV, JSON


def test_csv_has_the_columns_and_the_values():
    ins = _inspection()
    rows = list(csv.DictReader(io.StringIO(to_csv(ins))))
    assert tuple(rows[0].keys()) == COLUMNS
    assert COLUMNS[:12] == (
        "id", "x", "y", "z", "nx", "ny", "nz", "rank", "view", "view_angle_deg", "confidence", "n_systems"
    )  # fmt: skip
    assert len(rows) == 6
    ud, woven, none, _, _, tri = rows
    assert (ud["id"], ud["x"], ud["y"], ud["z"]) == ("0", "5.0", "5.0", "0.0")
    assert (ud["nx"], ud["ny"], ud["nz"]) == ("0.0", "0.0", "1.0")
    assert (ud["rank"], ud["view"], ud["view_angle_deg"], ud["confidence"]) == ("good", "0", "12.0", "0.9")
    assert ud["n_systems"] == "1" and ud["angle_1_deg"] == "30.0"
    assert ud["angle_2_deg"] == ud["angle_3_deg"] == ""
    assert [float(ud[f"d1{c}"]) for c in "xyz"] == pytest.approx([np.cos(np.radians(30)), 0.5, 0.0], abs=1e-6)
    assert all(ud[f"d{k}{c}"] == "" for k in (2, 3) for c in "xyz")
    assert woven["n_systems"] == "2" and (woven["angle_1_deg"], woven["angle_2_deg"]) == ("0.0", "90.0")
    assert [float(woven[f"d2{c}"]) for c in "xyz"] == pytest.approx([0, 1, 0], abs=1e-6)
    assert none["rank"] == "not_evaluated" and none["view"] == none["view_angle_deg"] == none["angle_1_deg"] == ""
    assert none["n_systems"] == "0" and none["d1x"] == ""
    # the tilted triaxial element: 3D directions in its tangent plane, e1 along the slope
    s = np.sqrt(0.5)
    assert [float(tri[f"d1{c}"]) for c in "xyz"] == pytest.approx([s, 0, s], abs=1e-6)
    assert tri["angle_3_deg"] == "-60.0"
    d3 = np.array([float(tri[f"d3{c}"]) for c in "xyz"])
    assert np.linalg.norm(d3) == pytest.approx(1.0, abs=1e-5)
    assert d3 @ ins.mesh.normals[5] == pytest.approx(0.0, abs=1e-5)


def test_table_rows_are_plain_values_and_json_keeps_its_schema():
    ins = _inspection()
    rows = table_rows(ins)
    assert rows[2]["view"] is None and rows[2]["angle_1_deg"] is None
    assert isinstance(rows[0]["x"], float) and isinstance(rows[0]["view"], int)
    doc = json.loads(to_json_text(ins))
    base = ins.to_json()
    assert {k: doc[k] for k in base} == json.loads(json.dumps(base))
    assert set(doc) == {*base, "table"}
    assert doc["table"] == rows


def test_more_than_three_systems_keeps_the_first_three():
    ins = _inspection()
    r = ins.results[0]
    r.angles_deg = (0.0, 45.0, 90.0, -45.0)
    r.n_systems = 4
    r.directions = np.array([[1, 0, 0], [s := np.sqrt(0.5), s, 0], [0, 1, 0], [s, -s, 0]])
    row = table_rows(ins)[0]
    assert row["n_systems"] == 4 and row["angle_3_deg"] == 90.0 and row["d3y"] == 1.0


# ----------------------------------------------------------------------------------------------- VTK


def _parse_vtk(text: str) -> dict:
    """A reader for the legacy ASCII unstructured grids to_vtk writes (points, cells, cell and point
    data), strict about counts and keywords."""
    lines = text.split("\n")
    assert lines[0] == "# vtk DataFile Version 3.0"
    assert lines[2] == "ASCII" and lines[3] == "DATASET UNSTRUCTURED_GRID"
    tok = " ".join(lines[4:]).split()
    pos = 0

    def take(n=1):
        nonlocal pos
        out = tok[pos : pos + n]
        assert len(out) == n, "the file ends early"
        pos += n
        return out

    out = {"title": lines[1], "cell_data": {}, "point_data": {}}
    kw, n, kind = take(3)
    assert (kw, kind) == ("POINTS", "double")
    out["points"] = np.array(take(3 * int(n)), float).reshape(-1, 3)
    kw, n, size = take(3)
    assert kw == "CELLS"
    flat = np.array(take(int(size)), int)
    cells, k = [], 0
    while k < len(flat):
        cells.append(flat[k + 1 : k + 1 + flat[k]].tolist())
        k += 1 + flat[k]
    assert len(cells) == int(n)
    out["cells"] = cells
    kw, n2 = take(2)
    assert kw == "CELL_TYPES" and int(n2) == len(cells)
    out["cell_types"] = np.array(take(len(cells)), int)
    section, count = None, 0
    while pos < len(tok):
        kw = take()[0]
        if kw in ("CELL_DATA", "POINT_DATA"):
            section, count = ("cell_data" if kw == "CELL_DATA" else "point_data"), int(take()[0])
        elif kw == "SCALARS":
            name, kind, ncomp = take(3)
            assert ncomp == "1" and take(2) == ["LOOKUP_TABLE", "default"]
            out[section][name] = np.array(take(count), int if kind == "int" else float)
        elif kw == "VECTORS":
            name, kind = take(2)
            assert kind == "double"
            out[section][name] = np.array(take(3 * count), float).reshape(-1, 3)
        else:
            raise AssertionError(f"unexpected keyword {kw}")
    return out


def test_vtk_reads_back_with_the_mesh_and_every_array():
    ins = _inspection()
    vtk = _parse_vtk(to_vtk(ins, title="run 7\nfibres"))
    assert vtk["title"] == "run 7 fibres"
    m = ins.mesh
    assert np.allclose(vtk["points"], m.nodes)
    assert vtk["cells"] == m.elements.tolist()
    assert np.all(vtk["cell_types"] == 9)
    cd = vtk["cell_data"]
    assert cd["rank"].tolist() == [0, 1, 2, 0, 0, 1]
    assert cd["n_systems"].tolist() == [1, 2, 0, 1, 2, 3]
    assert cd["view"].tolist() == [0, 0, -1, 1, 0, 0]
    assert cd["id"].tolist() == list(range(6))
    assert cd["confidence"] == pytest.approx([0.9, 0.7, 0.0, 0.8, 0.6, 0.5])
    assert cd["view_angle_deg"] == pytest.approx([12, 50, -1, 20, 5, 60])
    assert np.allclose(cd["normal"], m.normals, atol=1e-8)
    for i, r in enumerate(ins.results):
        for k in range(3):
            want = r.directions[k] if k < len(r.directions) else np.zeros(3)
            assert np.allclose(cd[f"fibre_{k + 1}"][i], want, atol=1e-8)
    assert vtk["point_data"]["node"].tolist() == list(range(len(m.nodes)))


def test_vtk_writes_only_the_nodes_the_elements_use():
    ins = _inspection()
    m = ins.mesh
    # an unused node without height first: the points and cells are renumbered around it
    m.nodes = np.vstack([[np.nan, np.nan, np.nan], m.nodes])
    m.elements = m.elements + 1
    vtk = _parse_vtk(to_vtk(ins))
    assert len(vtk["points"]) == 12 and np.all(np.isfinite(vtk["points"]))
    assert vtk["point_data"]["node"].tolist() == list(range(1, 13))
    corners = vtk["points"][np.array(vtk["cells"])]
    assert np.allclose(corners, m.corners())


def test_a_result_list_that_does_not_match_the_mesh_is_refused():
    ins = _inspection()
    ins.results.pop()
    with pytest.raises(VisionError, match="5 results for a mesh of 6"):
        to_vtk(ins)
    with pytest.raises(VisionError):
        to_abaqus(ins)


# -------------------------------------------------------------------------------------------- Abaqus


def _parse_inp(text: str) -> list[tuple[str, dict, list[list[str]]]]:
    """(keyword, parameters, data lines split at commas) for each keyword of an Abaqus input text."""
    blocks = []
    for line in text.splitlines():
        assert len(line) < 256
        if line.startswith("**") or not line.strip():
            continue
        if line.startswith("*"):
            head, *params = [p.strip() for p in line[1:].split(",")]
            blocks.append((head.upper(), dict(p.upper().split("=", 1) for p in params), []))
        else:
            fields = [f.strip() for f in line.split(",")]
            assert len(fields) <= 16
            blocks[-1][2].append(fields)
    return blocks


def _one(blocks, keyword, **params):
    found = [b for b in blocks if b[0] == keyword and all(b[1].get(k) == v for k, v in params.items())]
    assert len(found) == 1, (keyword, params, [b[:2] for b in blocks])
    return found[0]


def test_abaqus_nodes_elements_sets_distribution_and_orientation():
    ins = _inspection()
    text = to_abaqus(ins, part="PREFORM")
    assert text.startswith("**") and "mm" in text.split("*DISTRIBUTION TABLE")[0]
    blocks = _parse_inp(text)
    m = ins.mesh
    _, _, nodes = _one(blocks, "NODE")
    assert [int(f[0]) for f in nodes] == list(range(1, 13))
    assert np.allclose([[float(v) for v in f[1:]] for f in nodes], m.nodes)
    assert all("." in v for f in nodes for v in f[1:])  # floats as Abaqus reads them
    _, params, elements = _one(blocks, "ELEMENT")
    assert params == {"TYPE": "S4R", "ELSET": "PREFORM"}
    assert [int(f[0]) for f in elements] == list(range(1, 7))
    assert [[int(v) for v in f[1:]] for f in elements] == (m.elements + 1).tolist()  # 1-based, same order

    def elset(name):
        return [int(v) for f in _one(blocks, "ELSET", ELSET=name)[2] for v in f if v]

    assert elset("PREFORM_EVALUATED") == [1, 2, 4, 5, 6]
    assert elset("PREFORM_NOT_EVALUATED") == [3]
    assert elset("PREFORM_GOOD") == [1, 4, 5]
    assert elset("PREFORM_ACCEPTABLE") == [2, 6]

    _, _, table = _one(blocks, "DISTRIBUTION TABLE", NAME="PREFORM_FIBRE_TABLE")
    assert table == [["COORD3D", "COORD3D"]]
    _, params, dist = _one(blocks, "DISTRIBUTION", NAME="PREFORM_FIBRE")
    assert params == {"NAME": "PREFORM_FIBRE", "LOCATION": "ELEMENT", "TABLE": "PREFORM_FIBRE_TABLE"}
    assert dist[0][0] == "" and [float(v) for v in dist[0][1:]] == [1, 0, 0, 0, 1, 0]  # the default line
    lines = {int(f[0]): np.array(f[1:], float) for f in dist[1:]}
    assert sorted(lines) == [1, 2, 4, 5, 6]  # the one not evaluated takes the default
    for eid, v in lines.items():
        r = ins.results[eid - 1]
        a, b = v[:3], v[3:]
        assert np.allclose(a, r.directions[0], atol=1e-8)  # local 1 = fibre system 1
        assert abs(a @ b) < 1e-8 and np.linalg.norm(b) == pytest.approx(1.0)
        assert np.allclose(np.cross(a, b), r.normal, atol=1e-8)  # local 3 = the element normal
    _, params, data = _one(blocks, "ORIENTATION", NAME="PREFORM_FIBRE_ORI")
    assert params["DEFINITION"] == "COORDINATES" and params["SYSTEM"] == "RECTANGULAR"
    assert data == [["PREFORM_FIBRE"], ["3", "0."]]  # the distribution, no extra rotation about the normal
    # the table comes before the distribution that uses it, elements before the sets and distribution
    order = [b[0] for b in blocks]
    assert order.index("DISTRIBUTION TABLE") < order.index("DISTRIBUTION")
    assert order.index("ELEMENT") < order.index("ELSET") < order.index("DISTRIBUTION") < order.index("ORIENTATION")


def test_abaqus_axes_and_names():
    ins = _inspection()
    axes = abaqus_axes(ins)
    assert sorted(axes) == [1, 2, 4, 5, 6]
    a, b = axes[6]  # the tilted triaxial: system 1 along the slope
    s = np.sqrt(0.5)
    assert np.allclose(a, [s, 0, s]) and np.allclose(b, [0, 1, 0])
    assert "*ELEMENT, TYPE=S4, ELSET=PLY_2" in to_abaqus(ins, part="PLY_2", element_type="S4")
    for bad in ("2PLY", "PLY 2", "A,B", ""):
        with pytest.raises(ValueError):
            to_abaqus(ins, part=bad)


def test_abaqus_with_nothing_evaluated_has_only_the_default_line():
    ins = _inspection()
    for r in ins.results:
        r.rank, r.view = "not_evaluated", None
    blocks = _parse_inp(to_abaqus(ins))
    assert len(_one(blocks, "DISTRIBUTION")[2]) == 1
    assert not [b for b in blocks if b[1].get("ELSET") in ("PREFORM_EVALUATED", "PREFORM_GOOD")]
    assert len(_one(blocks, "ELSET", ELSET="PREFORM_NOT_EVALUATED")[2][0]) == 6


# ------------------------------------------------------------------------------------------- overlay

K = intrinsics(800.0, 800.0, 320.0, 240.0)
SHAPE = (480, 640, 3)
#: 300 mm above the mesh's middle, looking straight down, image x along base x
T_ABOVE = make_pose(np.diag([1.0, -1.0, -1.0]), [15.0, 10.0, 300.0])


def _px(points, T=T_ABOVE):
    uv, _ = project_from_base(np.asarray(points, float).reshape(-1, 3), K, T)
    return np.round(uv).astype(int)


def test_overlay_draws_where_the_centres_project_and_nowhere_far():
    ins = _inspection()
    blank = np.zeros(SHAPE, np.uint8)
    out = overlay(blank, K, T_ABOVE, ins, view=0)
    assert out.shape == SHAPE and out.dtype == np.uint8
    assert np.all(blank == 0)  # the input is not drawn on
    changed = np.any(out != blank, axis=2)
    for i, (u, v) in enumerate(_px(ins.mesh.centres)):
        r = ins.results[i]
        # every fibre line of an element of this view crosses its centre; the others have no line there
        assert changed[v, u] == (r.view == 0), i
    # outlines: green for good, amber for acceptable (outer edge midpoints, drawn once), grey otherwise
    (u, v) = _px([[5.0, 0.0, 0.0]])[0]  # element 0, good, lower edge
    g = out[v, u]
    assert g[1] > 150 and g[1] > g[0] + 80 and g[1] > g[2] + 80
    (u, v) = _px([[15.0, 20.0, 0.0]])[0]  # element 4, good, outer edge
    assert out[v, u][1] > 150
    (u, v) = _px([[0.0, 5.0, 0.0]])[0]  # element 0 left edge
    assert out[v, u][1] > 150
    (u, v) = _px([[5.0, 20.0, 0.0]])[0]  # element 3, read in view 1: grey
    assert out[v, u].max() - out[v, u].min() < 10 and out[v, u].max() > 60
    (u, v) = _px([[30.0, 15.0, 10.0]])[0]  # element 5, acceptable: amber, red over blue
    a = out[v, u]
    assert a[0] > 150 and a[0] > a[2] + 100
    # the fibre of element 0 (30 deg): a point 3 mm along it is drawn, 3 mm across it is not
    c = ins.mesh.centres[0]
    d = ins.results[0].directions[0]
    across = np.cross(ins.mesh.normals[0], d)
    (u, v) = _px(c + 3 * d)[0]
    assert changed[v, u]
    (u, v) = _px(c + 3 * across)[0]
    assert not changed[v, u]
    # far from the mesh (it spans about 80 x 55 px around the image centre) and the legend: untouched
    assert not changed[300:, :].any() and not changed[:, 420:].any()
    assert changed[8:40, 8:120].any()  # the legend
    quiet = overlay(blank, K, T_ABOVE, ins, view=0, legend=False)
    assert not np.any(quiet[:150, :200])


def test_overlay_of_the_other_view_draws_its_element():
    ins = _inspection()
    blank = np.zeros(SHAPE, np.uint8)
    out = overlay(blank, K, T_ABOVE, ins, view=1, legend=False)
    changed = np.any(out != blank, axis=2)
    centres = _px(ins.mesh.centres)
    assert changed[centres[3][1], centres[3][0]]
    assert not changed[centres[0][1], centres[0][0]]


def test_overlay_with_distortion_draws_at_the_distorted_centre():
    import cv2

    ins = _inspection()
    dist = np.array([0.15, -0.05, 0.0, 0.0, 0.0])
    blank = np.zeros(SHAPE, np.uint8)
    # a camera off to the side so that distortion moves the centres by pixels
    T = make_pose(np.diag([1.0, -1.0, -1.0]), [-40.0, 30.0, 200.0])
    out = overlay(blank, K, T, ins, view=0, dist=dist, legend=False)
    changed = np.any(out != blank, axis=2)
    cam = (ins.mesh.centres - T[:3, 3]) @ T[:3, :3]
    uv, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    for i, (u, v) in enumerate(np.round(uv.reshape(-1, 2)).astype(int)):
        assert changed[v, u] == (ins.results[i].view == 0), i


def test_overlay_never_draws_what_is_behind_the_camera():
    ins = _inspection()
    # a wide camera at x = 15, 10 mm above the mesh, looking along base +x (image right = base -y,
    # image down = base -z): the column x 0..10 is behind it, x 10..20 straddles its plane
    R = np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    T = make_pose(R, [15.0, 10.0, 10.0])
    Kw = intrinsics(100.0, 100.0, 320.0, 240.0)
    blank = np.zeros(SHAPE, np.uint8)
    out = overlay(blank, Kw, T, ins, view=0, legend=False)
    changed = np.any(out != blank, axis=2)
    # everything in front of the camera is below it (z <= 10): it projects onto the lower half; a point
    # behind the camera would land, mirrored, in the upper half (the naive projection of the behind
    # elements' centres is there)
    for c in ins.mesh.centres[[0, 3]]:
        p = (c - T[:3, 3]) @ R
        assert p[2] < 0
        u, v = Kw[0, 0] * p[0] / p[2] + Kw[0, 2], Kw[1, 1] * p[1] / p[2] + Kw[1, 2]
        assert 0 <= u < 640 and 0 <= v < 235
    assert not changed[:235].any()
    # the elements straddling the camera's plane (x 10..20) are not drawn either, nor their fibres
    for c in ins.mesh.centres[[1, 4]]:
        assert abs((c - T[:3, 3]) @ R[:, 2]) < 1.0
    # the element in front (x 20..30) of view 0 is drawn, with its fibres through its centre
    uv, z = project_from_base(ins.mesh.centres[[5]], Kw, T)
    assert z[0] > 0 and changed[int(round(uv[0, 1])), int(round(uv[0, 0]))]


def test_overlay_refuses_an_image_that_is_not_rgb():
    with pytest.raises(VisionError, match="H, W, 3"):
        overlay(np.zeros((48, 64), np.uint8), K, T_ABOVE, _inspection(), view=0)


def test_a_fibre_direction_has_one_colour_whatever_its_system_number():
    from vision.fibre_export import angle_colour

    assert angle_colour(90.0) == angle_colour(-90.0)  # the same axis
    assert angle_colour(0.0) != angle_colour(45.0) != angle_colour(-45.0)
    ins = _inspection()
    out = overlay(np.zeros(SHAPE, np.uint8), K, T_ABOVE, ins, view=0, legend=False)
    c, d = ins.mesh.centres[0], ins.results[0].directions[0]
    (u, v) = _px(c + 2.5 * d)[0]  # on element 0's first fibre line, away from the outline
    want = np.array(angle_colour(ins.results[0].angles_deg[0]))
    assert np.abs(out[v, u].astype(int) - want).max() < 60


# -------------------------------------------------------------------------------------------- export


def _frame(depth_mm: float = 300.0) -> Frame:
    return Frame(np.full(SHAPE[:2], depth_mm, np.float32), np.zeros(SHAPE, np.uint8), K, T_ABOVE)


def test_export_into_a_folder_writes_every_output_and_an_overlay_of_every_view(tmp_path):
    ins = _inspection()
    frames = [_frame(), _frame(), _frame()]  # view 2: no element was read in it
    files = export(ins, frames, tmp_path / "out")
    names = ["elements.csv", "elements.json", "surface.vtk", "orientations.inp"]
    assert files == {
        **{k: str(tmp_path / "out" / n) for k, n in zip(("csv", "json", "vtk", "abaqus"), names, strict=True)},
        **{f"overlay_{v}": str(tmp_path / "out" / f"overlay_{v:03d}.png") for v in range(3)},
    }
    assert (tmp_path / "out" / "elements.csv").read_text() == to_csv(ins)
    assert json.loads((tmp_path / "out" / "elements.json").read_text()) == ins.to_json()
    assert (tmp_path / "out" / "surface.vtk").read_text() == to_vtk(ins)
    assert (tmp_path / "out" / "orientations.inp").read_text() == to_abaqus(ins)
    assert all((tmp_path / "out" / f"overlay_{v:03d}.png").stat().st_size > 1000 for v in range(3))


class _Writer:
    """Keeps what it is given; keeps no texts when ``texts`` is False."""

    def __init__(self, texts: bool = True) -> None:
        self.texts, self.kept = texts, {}

    def text(self, name, text):
        if not self.texts:
            return None
        self.kept[name] = text
        return f"t/{name}"

    def image(self, view, rgb):
        self.kept[view] = rgb
        return f"i/{view}"


def test_export_through_a_writer_with_a_title_and_only_the_views_read_in():
    ins = _inspection()
    w = _Writer()
    files = export(ins, [_frame(), _frame(), _frame()], w, title="task 3", every_view=False)
    assert list(files) == ["csv", "json", "vtk", "abaqus", "overlay_0", "overlay_1"]
    assert files["vtk"] == "t/surface.vtk" and files["overlay_1"] == "i/1"
    assert w.kept["surface.vtk"].splitlines()[1] == "task 3"
    assert np.array_equal(w.kept[0], overlay(np.zeros(SHAPE, np.uint8), K, T_ABOVE, ins, 0))
    # a writer that keeps no texts: only the overlays are reported
    assert list(export(ins, [_frame()], _Writer(texts=False))) == ["overlay_0"]


def test_a_frame_without_depth_is_named():
    require_depth([_frame(), _frame()], ["a.npz", "b.npz"])
    with pytest.raises(NoValidDepth, match=r"^b\.npz: the frame has no valid depth"):
        require_depth([_frame(), _frame(0.0)], ["a.npz", "b.npz"])
