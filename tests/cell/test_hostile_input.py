"""No input takes the machine down: malformed and malicious files through every command that reads files.

Every case is made by the test in ``tmp_path`` and run in-process through :func:`cell.cli.main`. The
contract, for every refused input: exit status 2, nothing on stdout, exactly one line on stderr that starts
with an error type's name and ``": "``, no traceback, and never the content of a file outside the recipe's
folder (a marker written into ``outside/secret.txt``, which recipes point at by ``../`` and absolute paths).
A fuzz test (hypothesis) mutates the example recipes and makes random frame files, and holds every outcome
to the same contract (refused as above, or a success).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import sqlite3
import string
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cell.cli import main
from cell.runs import RunStore, finite_json, json_text, write_json_atomic
from recipes.loader import BUNDLED
from vision.frame import Frame

SECRET = "TOP-SECRET-MARKER-7f3a9c"
REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "tests" / "data" / "mini_panel.yaml"
LINE = re.compile(r"^[A-Z][A-Za-z0-9_]*: \S")


def _run(capsys, argv: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_refused(rc: int, out: str, err: str) -> str:
    """Exit 2, nothing on stdout, one ``Type: message`` line on stderr, no traceback, no secret."""
    assert rc == 2, (rc, out, err)
    assert out == "", out
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert LINE.match(lines[0]), lines[0]
    assert "Traceback" not in err
    assert SECRET not in err, err
    return lines[0]


def assert_contract(rc: int, out: str, err: str) -> None:
    """Refused (:func:`assert_refused`), or a success: exit 0 and no error line."""
    if rc == 0:
        assert "Traceback" not in err and SECRET not in out + err
        return
    assert_refused(rc, out, err)


# ------------------------------------------------------------------------------------------------------
# the tree: a recipe's folder, a folder outside it with a secret, bundled cells copied in
# ------------------------------------------------------------------------------------------------------
GOOD_PRINT = """name: hostile_print
cell: cells/print_cell.yaml
calibration: {{every: once}}
tasks:
  - kind: print
    tool: extruder
    toolpath: {{csv: {csv}}}
    bead_width_mm: 2.5
    speed_mm_s: 20
    nozzle_temperature_c: 210
    flow: 0.935
"""


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile")
    outside = root / "outside"
    outside.mkdir()
    # a file a recipe must never read, written so that any parser's error would show the marker
    (outside / "secret.txt").write_text(f"{SECRET}: {SECRET}\napi_key: {SECRET}\n")
    (outside / "secret.csv").write_text(f"polyline,x,y,z\nA,{SECRET},0,1\nA,1,1,1\n")
    (outside / "data").mkdir()
    (outside / "data" / "path.csv").write_text((BUNDLED / "tensile_mesh.csv").read_text())
    (outside / "data" / "bad.csv").write_text(f"polyline,x,y,z\nA,{SECRET},0,1\nA,1,1,1\n")
    (outside / "data" / "badheader.csv").write_text(f"{SECRET}\nA,1,1,1\n")
    t = root / "recipe"
    (t / "cells").mkdir(parents=True)
    shutil.copy(BUNDLED / "tensile_mesh.csv", t / "toolpath.csv")
    profile = (BUNDLED / "cells" / "sim_ur10_print.yaml").read_text()
    (t / "cells" / "print_cell.yaml").write_text(profile)
    (t / "cells" / "data_cell.yaml").write_text(profile + "data_dirs: [../../outside/data]\n")
    (t / "cells" / "root_cell.yaml").write_text(profile + "data_dirs: [/]\n")
    (t / "cells" / "etc_cell.yaml").write_text(profile + "data_dirs: [/etc]\n")
    (t / "cells" / "calib_cell.yaml").write_text(
        profile.replace("  T_tcp_cam: [-43, -72, -187, 0, 0, 0]", "  calibration: ../../outside/secret.txt")
    )
    (t / "cells" / "calib_abs_cell.yaml").write_text(
        profile.replace("  T_tcp_cam: [-43, -72, -187, 0, 0, 0]", f"  calibration: {outside / 'secret.txt'}")
    )
    (t / "binary.csv").write_bytes(b"polyline,x,y,z\nA,1,1,1\x00\x00\x01\nA,2,2,2\n")
    (t / "folder.csv").mkdir()
    os.mkfifo(t / "fifo.csv")
    (t / "link.csv").symlink_to(outside / "secret.csv")
    with open(t / "big.csv", "wb") as fh:  # sparse: 60 MB on paper, nothing on disk
        fh.truncate(60 * 2**20)
    (t / ".hidden").mkdir()
    shutil.copy(BUNDLED / "tensile_mesh.csv", t / ".hidden" / "toolpath.csv")
    (t / "badline.csv").write_text("polyline,x,y,z\nA,1,1,1\nA,x" + "y" * 500 + ",1,1\n")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(t / "socket.csv"))
    sock.close()
    return root


def write_recipe(tree: Path, name: str, text: str) -> Path:
    p = tree / "recipe" / f"{name}.yaml"
    p.write_text(text)
    return p


def print_recipe(tree: Path, name: str, csv: str, cell: str = "cells/print_cell.yaml") -> Path:
    return write_recipe(tree, name, GOOD_PRINT.format(csv=csv).replace("cells/print_cell.yaml", cell))


def _laughs() -> str:
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i, n in enumerate("bcdefgh"):
        prev = "abcdefgh"[i]
        lines.append(f"{n}: &{n} [{', '.join(['*' + prev] * 10)}]")
    return "\n".join(lines) + "\nname: *h\n"


def yaml_cases(tree: Path) -> dict[str, Path]:
    """Recipe files that must be refused."""
    outside = tree / "outside"
    spandrel = (BUNDLED / "spandrel_panel.yaml").read_text()
    cases = {
        "csv absolute secret": print_recipe(tree, "c1", str(outside / "secret.csv")),
        "csv ../ secret": print_recipe(tree, "c2", "../outside/secret.csv"),
        "csv ../ txt secret": print_recipe(tree, "c2b", "../outside/secret.txt"),
        "csv /etc/passwd": print_recipe(tree, "c3", "/etc/passwd"),
        "csv ../../../etc/passwd": print_recipe(tree, "c4", "../../../../../../../../etc/passwd"),
        "csv /proc/self/environ": print_recipe(tree, "c5", "/proc/self/environ"),
        "csv /dev/zero": print_recipe(tree, "c6", "/dev/zero"),
        "csv fifo": print_recipe(tree, "c7", "fifo.csv"),
        "csv socket": print_recipe(tree, "c7b", "socket.csv"),
        "csv folder": print_recipe(tree, "c8", "folder.csv"),
        "csv symlink out": print_recipe(tree, "c9", "link.csv"),
        "csv too large": print_recipe(tree, "c10", "big.csv"),
        "csv binary": print_recipe(tree, "c11", "binary.csv"),
        "csv hidden folder": print_recipe(tree, "c12", ".hidden/toolpath.csv"),
        "csv missing": print_recipe(tree, "c13", "none.csv"),
        "csv nul in name": print_recipe(tree, "c14", '"tool\\0path.csv"'),
        "csv in data_dirs, bad line": print_recipe(
            tree, "c15", str(outside / "data" / "bad.csv"), "cells/data_cell.yaml"
        ),
        "csv in data_dirs, bad header": print_recipe(
            tree, "c16", "../outside/data/badheader.csv", "cells/data_cell.yaml"
        ),
        "csv in data_dirs, secret beside": print_recipe(tree, "c17", "../outside/secret.csv", "cells/data_cell.yaml"),
        "csv bad line quoted short": print_recipe(tree, "c18", "badline.csv"),
        "data_dirs /": print_recipe(tree, "c19", "toolpath.csv", "cells/root_cell.yaml"),
        "data_dirs /etc": print_recipe(tree, "c20", "/etc/passwd", "cells/etc_cell.yaml"),
        "calibration ../ secret": print_recipe(tree, "c21", "toolpath.csv", "cells/calib_cell.yaml"),
        "calibration absolute secret": print_recipe(tree, "c22", "toolpath.csv", "cells/calib_abs_cell.yaml"),
        "cell absolute secret": write_recipe(
            tree, "p1", spandrel.replace("cells/sim_abb_irb4600.yaml", str(outside / "secret.txt"))
        ),
        "cell ../ secret": write_recipe(
            tree, "p2", spandrel.replace("cells/sim_abb_irb4600.yaml", "../outside/secret.txt")
        ),
        "cell /etc/passwd": write_recipe(tree, "p3", spandrel.replace("cells/sim_abb_irb4600.yaml", "/etc/passwd")),
        "cell /dev/zero": write_recipe(tree, "p4", spandrel.replace("cells/sim_abb_irb4600.yaml", "/dev/zero")),
        "billion laughs": write_recipe(tree, "y1", _laughs()),
        "deep nesting": write_recipe(tree, "y2", "name: " + "[" * 5000 + "]" * 5000 + "\n"),
        "deep mappings": write_recipe(
            tree, "y2b", "".join("  " * i + f"k{i}:\n" for i in range(200)) + "  " * 200 + "v\n"
        ),
        "5000-digit integer": write_recipe(tree, "y3", spandrel.replace("gap_mm: 5.25", "gap_mm: " + "9" * 5000)),
        "integer past 64 bits": write_recipe(tree, "y3b", spandrel.replace("gap_mm: 5.25", f"gap_mm: {2**64}")),
        ".inf": write_recipe(tree, "y4", spandrel.replace("gap_mm: 5.25", "gap_mm: .inf")),
        "nan as text": write_recipe(tree, "y4b", spandrel.replace("gap_mm: 5.25", "gap_mm: nan")),
        "1e400 as text": write_recipe(tree, "y4c", spandrel.replace("gap_mm: 5.25", "gap_mm: '1e400'")),
        "duplicated key": write_recipe(tree, "y5", spandrel.replace("name: spandrel_panel", "name: a\nname: b")),
        "recursive alias": write_recipe(tree, "y6", "name: &a [1, *a]\n"),
        "too many aliases": write_recipe(tree, "y6b", "a: &a 1\nb: [" + ", ".join(["*a"] * 150) + "]\n"),
        "truncated": write_recipe(tree, "y7", spandrel[: len(spandrel) // 2] + "\n  - [1, 2"),
        "a list": write_recipe(tree, "y8", "- name: x\n- cell: y\n"),
        "empty": write_recipe(tree, "y9", ""),
        "binary garbage": write_recipe(tree, "y10", ""),
        "wrong types": write_recipe(tree, "y11", "name: [1, 2]\ncell: {a: 1}\ntasks: 5\n"),
        "python tag": write_recipe(tree, "y12", "name: !!python/object/apply:os.system [echo hi]\n"),
        "tab characters": write_recipe(tree, "y13", "name:\t\tx\n\tcell: y\n"),
        # double-quoted YAML escapes: a carriage return, a line separator, a record separator in a key
        "line breaks in a key": write_recipe(tree, "y14", 'name: x\ncell: y\n"a\\rb\\u2028c\\x1ed": 1\ntasks: []\n'),
        "fibre mesh too fine": write_recipe(
            tree,
            "k1",
            (BUNDLED / "preform_inspection.yaml")
            .read_text()
            .replace("cells/sim_preform_cell.yaml", str(BUNDLED / "cells" / "sim_preform_cell.yaml"))
            .replace("element_mm: 10", "element_mm: 0.001"),
        ),
        "map cells too fine": write_recipe(
            tree,
            "k2",
            GOOD_PRINT.format(csv="toolpath.csv") + "    map: {cell_mm: 0.0001}\n",
        ),
        "scan too long": write_recipe(
            tree,
            "k3",
            (BUNDLED / "afp_tape_inspection.yaml")
            .read_text()
            .replace("cells/sim_afp_cell.yaml", str(BUNDLED / "cells" / "sim_afp_cell.yaml"))
            .replace("speed_mm_s: 50", "speed_mm_s: 0.0001"),
        ),
    }
    (tree / "recipe" / "y10.yaml").write_bytes(bytes(range(256)) * 8)
    return cases


RECIPE_CASES = [
    "csv absolute secret",
    "csv ../ secret",
    "csv ../ txt secret",
    "csv /etc/passwd",
    "csv ../../../etc/passwd",
    "csv /proc/self/environ",
    "csv /dev/zero",
    "csv fifo",
    "csv socket",
    "csv folder",
    "csv symlink out",
    "csv too large",
    "csv binary",
    "csv hidden folder",
    "csv missing",
    "csv nul in name",
    "csv in data_dirs, bad line",
    "csv in data_dirs, bad header",
    "csv in data_dirs, secret beside",
    "csv bad line quoted short",
    "data_dirs /",
    "data_dirs /etc",
    "calibration ../ secret",
    "calibration absolute secret",
    "cell absolute secret",
    "cell ../ secret",
    "cell /etc/passwd",
    "cell /dev/zero",
    "billion laughs",
    "deep nesting",
    "deep mappings",
    "5000-digit integer",
    "integer past 64 bits",
    ".inf",
    "nan as text",
    "1e400 as text",
    "duplicated key",
    "recursive alias",
    "too many aliases",
    "truncated",
    "a list",
    "empty",
    "binary garbage",
    "wrong types",
    "python tag",
    "tab characters",
    "line breaks in a key",
    "fibre mesh too fine",
    "map cells too fine",
    "scan too long",
]


@pytest.fixture(scope="module")
def recipes(tree) -> dict[str, Path]:
    return yaml_cases(tree)


@pytest.mark.parametrize("case", RECIPE_CASES)
@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_hostile_recipe_is_refused_in_one_line(capsys, tree, recipes, case, command):
    recipe = recipes[case]
    argv = ["validate", recipe] if command == "validate" else ["run", recipe, "--sim", "--runs", tree / "runs"]
    line = assert_refused(*_run(capsys, argv))
    assert line.startswith("RecipeError: ")
    assert not (tree / "runs").exists() or not any((tree / "runs").iterdir())  # refused before a run folder


def test_what_the_refusals_say(capsys, tree, recipes):
    def err(case: str) -> str:
        return assert_refused(*_run(capsys, ["validate", recipes[case]]))

    # the recipe's file, line, column and field, and the path as written
    assert f"{recipes['csv /etc/passwd']}:7:16: tasks[0].toolpath.csv: toolpath file '/etc/passwd': refused" in err(
        "csv /etc/passwd"
    )
    assert "outside the folders a recipe may name files in" in err("csv ../ secret")
    assert "outside the folders" in err("csv symlink out")
    assert "not a regular file (a FIFO)" in err("csv fifo")
    assert "not a regular file (a socket)" in err("csv socket")
    assert "not a regular file (a directory)" in err("csv folder")
    assert "62914560 bytes, more than the 52428800 a file may have" in err("csv too large")
    assert "a binary file" in err("csv binary")
    assert ":5:1: cell: cell profile" in err("cell ../ secret")
    assert "calibration file" in err("calibration ../ secret")
    assert "camera.calibration" in err("calibration absolute secret")
    assert "data_dirs[0]" in err("data_dirs /") and "a system folder" in err("data_dirs /etc")
    assert "YAML refused: the document expands to more than" in err("billion laughs")
    assert "YAML refused: nested deeper than 64 levels" in err("deep nesting")
    assert "YAML refused: an integer outside the 64-bit range" in err("5000-digit integer")
    assert "given twice" in err("duplicated key")
    assert "Input should be a finite number" in err("nan as text")
    assert "more than 4000000" in err("fibre mesh too fine")
    # a CSV of the recipe's own folder is quoted, at most 40 characters of the bad line
    quoted = err("csv bad line quoted short")
    assert "badline.csv:3: tasks[0].toolpath.csv: x, y, z must be numbers, got 'A,xyyyyy" in quoted
    assert "y" * 60 not in quoted
    # one found through data_dirs is read, but its lines are not quoted
    assert "bad.csv:2: tasks[0].toolpath.csv: x, y, z must be numbers" in err("csv in data_dirs, bad line")
    assert "the line is not quoted" in err("csv in data_dirs, bad header")


def test_data_dirs_let_a_recipe_name_files_outside_its_folder(capsys, tree):
    ok = print_recipe(tree, "d1", "../outside/data/path.csv", "cells/data_cell.yaml")
    rc, out, err = _run(capsys, ["validate", ok])
    assert rc == 0 and err == "" and "1 prints of 2 polylines" in out
    # a recipe in the bundled examples, and one naming the bundled cells and toolpath from elsewhere
    assert _run(capsys, ["validate", BUNDLED / "tensile_mesh_print.yaml"])[0] == 0
    elsewhere = write_recipe(
        tree,
        "d2",
        GOOD_PRINT.format(csv=BUNDLED / "tensile_mesh.csv").replace(
            "cells/print_cell.yaml", str(BUNDLED / "cells" / "sim_ur10_print.yaml")
        ),
    )
    assert _run(capsys, ["validate", elsewhere])[0] == 0


def test_a_recipe_that_is_a_special_file_is_refused(capsys, tree):
    for path in ("/dev/zero", tree / "recipe" / "fifo.csv", tree / "recipe", tree / "recipe" / "socket.csv"):
        line = assert_refused(*_run(capsys, ["validate", path]))
        assert "refused: not a regular file" in line


# ------------------------------------------------------------------------------------------------------
# frames: cell detect, cell inspect fibre
# ------------------------------------------------------------------------------------------------------
def good_arrays(h: int = 48, w: int = 64) -> dict[str, np.ndarray]:
    depth = np.full((h, w), 600.0, np.float32)
    depth[10:30, 20:50] = 580.0
    return {
        "depth_mm": depth,
        "color": np.full((h, w, 3), 128, np.uint8),
        "K": np.array([[60.0, 0, w / 2], [0, 60.0, h / 2], [0, 0, 1]]),
        "T_base_cam": np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 700], [0, 0, 0, 1]]),
    }


def _zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def _npy(a: np.ndarray, allow_pickle: bool = False) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, a, allow_pickle=allow_pickle)
    return buf.getvalue()


def _declared(shape: tuple, descr: str = "<f4") -> bytes:
    """A .npy of ``shape`` by its header, with a few bytes of data: a bomb's declaration."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + b"\0" * 64


@pytest.fixture(scope="module")
def frames(tree) -> dict[str, Path]:
    d = tree / "frames"
    d.mkdir()
    good = good_arrays()
    out: dict[str, Path] = {}

    def save(name: str, **changes) -> None:
        arrays = {**good, **changes}
        arrays = {k: v for k, v in arrays.items() if v is not None}
        np.savez(d / f"{name}.npz", **arrays)
        out[name] = d / f"{name}.npz"

    save("missing K", K=None)
    save("missing everything", depth_mm=None, color=None, K=None, T_base_cam=None, other=np.zeros(3))
    save("timestamp yesterday", timestamp=np.array("yesterday"))
    save("timestamp nan", timestamp=np.array(np.nan))
    save("timestamp array", timestamp=np.zeros(7))
    save("frame_number text", frame_number=np.array("seven"))
    save("frame_number negative", frame_number=np.array(-1))
    save("serial array", serial=np.arange(1000))
    save("dist text", dist=np.array(["a", "b", "c"]))
    T = good["T_base_cam"].copy()
    T[0, 3] = 1e308
    save("translation 1e308", T_base_cam=T)
    T = good["T_base_cam"].copy()
    T[0, 3] = np.inf
    save("translation inf", T_base_cam=T)
    save("K nan", K=np.full((3, 3), np.nan))
    save("K huge", K=np.array([[1e300, 0, 32], [0, 1e300, 24], [0, 0, 1]]))
    save("K wrong type", K=np.array([["a", "b", "c"]] * 3))
    save("depth huge values", depth_mm=np.full((48, 64), 1e30, np.float32))
    save("depth negative", depth_mm=np.full((48, 64), -1, np.float32))
    save("depth int", depth_mm=np.zeros((48, 64), np.int32))
    save("depth 1-D", depth_mm=np.zeros(48, np.float32))
    save("depth 3-D", depth_mm=np.zeros((2, 2, 2), np.float32))
    save("color mismatched", color=np.zeros((10, 10, 3), np.uint8))
    save("no depth", depth_mm=np.zeros((48, 64), np.float32))
    members = {f"{k}.npy": _npy(v) for k, v in good.items()}
    out["object array"] = _zip(d / "object.npz", {**members, "extra.npy": _npy(np.array([None, {}]), True)})
    out["object depth"] = _zip(d / "object_depth.npz", {**members, "depth_mm.npy": _npy(np.array([[None]]), True)})
    out["huge declared depth"] = _zip(d / "huge.npz", {**members, "depth_mm.npy": _declared((20000, 20000))})
    out["huge declared colour"] = _zip(
        d / "huge_colour.npz", {**members, "color.npy": _declared((48, 64 * 10**6, 3), "|u1")}
    )
    out["huge declared extra"] = _zip(d / "huge_extra.npz", {**members, "x.npy": _declared((10**6, 10**6))})
    out["declared shape overflows"] = _zip(d / "overflow.npz", {**members, "x.npy": _declared((2**62, 2**62))})
    out["truncated member"] = _zip(
        d / "truncated_member.npz", {**members, "depth_mm.npy": _npy(good["depth_mm"])[:200]}
    )
    out["member not npy"] = _zip(d / "notnpy.npz", {**members, "readme.txt": b"hello"})
    out["bad npy header"] = _zip(d / "badheader.npz", {**members, "K.npy": b"\x93NUMPY\x01\x00garbage"})
    out["many members"] = _zip(d / "many.npz", {**members, **{f"m{i}.npy": _npy(np.zeros(1)) for i in range(100)}})
    out["empty zip"] = _zip(d / "empty.npz", {})
    (d / "notzip.npz").write_bytes(b"this is not a zip at all" * 10)
    out["not a zip"] = d / "notzip.npz"
    good_path = d / "good.npz"
    Frame(**good).save(good_path)
    (d / "cut.npz").write_bytes(good_path.read_bytes()[:300])
    out["truncated zip"] = d / "cut.npz"
    np.save(d / "plain.npy", good["depth_mm"])
    out["a .npy, not .npz"] = d / "plain.npy"
    (d / "binary.npz").write_bytes(os.urandom(4096))
    out["random bytes"] = d / "binary.npz"
    out["a folder"] = d
    out["dev zero"] = Path("/dev/zero")
    os.mkfifo(d / "fifo.npz")
    out["fifo"] = d / "fifo.npz"
    out["missing"] = d / "none.npz"
    return out


FRAME_CASES = [
    "missing K",
    "missing everything",
    "timestamp yesterday",
    "timestamp nan",
    "timestamp array",
    "frame_number text",
    "frame_number negative",
    "serial array",
    "dist text",
    "translation 1e308",
    "translation inf",
    "K nan",
    "K huge",
    "K wrong type",
    "depth huge values",
    "depth negative",
    "depth int",
    "depth 1-D",
    "depth 3-D",
    "color mismatched",
    "no depth",
    "object array",
    "object depth",
    "huge declared depth",
    "huge declared colour",
    "huge declared extra",
    "declared shape overflows",
    "truncated member",
    "member not npy",
    "bad npy header",
    "many members",
    "empty zip",
    "not a zip",
    "truncated zip",
    "a .npy, not .npz",
    "random bytes",
    "a folder",
    "dev zero",
    "fifo",
    "missing",
]


@pytest.mark.parametrize("case", FRAME_CASES)
@pytest.mark.parametrize("command", ["detect", "fibre"])
def test_a_hostile_frame_is_refused_in_one_line(capsys, tree, frames, case, command):
    f = frames[case]
    if command == "detect":
        argv = ["detect", f, "--materials", BUNDLED / "materials.yaml"]
    else:
        argv = ["inspect", "fibre", f, "-o", tree / "fibre_out"]
    line = assert_refused(*_run(capsys, argv))
    assert line.split(":")[0] in ("FrameError", "NoValidDepth")


def test_frame_refusals_say_what_and_inflate_nothing(capsys, frames):
    def err(case: str) -> str:
        return assert_refused(*_run(capsys, ["detect", frames[case], "--materials", BUNDLED / "materials.yaml"]))

    assert "depth_mm declares shape (20000, 20000): more than" in err("huge declared depth")
    assert "holds Python objects (a pickle), which are never loaded" in err("object array")
    assert "timestamp must be a finite number of seconds" in err("timestamp yesterday")
    assert "translation is beyond" in err("translation 1e308")
    assert "not a regular file: a FIFO" in err("fifo")


def test_a_frame_with_extra_keys_is_a_frame(capsys, tree):
    p = tree / "frames" / "extra_keys.npz"
    np.savez(p, **good_arrays(), note=np.arange(3), name=np.array("x"))
    rc, out, err = _run(capsys, ["detect", p, "--materials", BUNDLED / "materials.yaml"])
    assert rc == 0 and err == "" and "detections" in json.loads(out)


@pytest.mark.parametrize(
    "options",
    [
        ["--element-mm", "0.01"],
        ["--element-mm", "1e-300"],
        ["--element-mm", "nan"],
        ["--element-mm", "-1"],
        ["--element-mm", "1e9"],
        ["--good-deg", "inf"],
        ["--acceptable-deg", "nan"],
        ["--space", "0", "0", "0", "1e300", "1e300", "1"],
        ["--space", "0", "0", "0", "nan", "1", "1"],
        ["--space", "0", "0", "0", "100000", "100000", "1", "--element-mm", "1"],
    ],
)
def test_fibre_options_are_range_checked_before_anything_is_allocated(capsys, tree, frames, options):
    good = tree / "frames" / "good.npz"
    line = assert_refused(*_run(capsys, ["inspect", "fibre", good, "-o", tree / "fibre_out", *options]))
    assert line.split(":")[0] in ("UsageError", "VisionError")


# ------------------------------------------------------------------------------------------------------
# profile recordings: cell inspect tape
# ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recordings(tree) -> dict[str, Path]:
    d = tree / "profiles"
    d.mkdir()
    n, p = 250, 32
    t = np.arange(n) / 100.0
    pts = np.zeros((n, p, 3))
    out: dict[str, Path] = {}

    def save(name: str, **arrays) -> None:
        np.savez(d / f"{name}.npz", **arrays)
        out[name] = d / f"{name}.npz"

    save("missing points", t=t)
    save("t text", t=np.array(["a"] * n), points=pts)
    save("t 2-D", t=t[:, None], points=pts)
    save("points mismatched", t=t, points=pts[:10])
    save("points int", t=t, points=pts.astype(np.int32))
    save("points inf", t=t, points=np.full_like(pts, np.inf))
    members = {"t.npy": _npy(t), "points.npy": _npy(pts)}
    out["object points"] = _zip(d / "object.npz", {**members, "points.npy": _npy(np.array([None] * n), True)})
    out["huge declared points"] = _zip(d / "huge.npz", {**members, "points.npy": _declared((n, 10**8, 3), "<f8")})
    out["huge declared t"] = _zip(d / "huge_t.npz", {**members, "t.npy": _declared((10**9,), "<f8")})
    (d / "notzip.npz").write_text("t,points\n1,2\n")
    out["not a zip"] = d / "notzip.npz"
    out["a frame, not a recording"] = tree / "frames" / "good.npz"
    out["dev zero"] = Path("/dev/zero")
    return out


@pytest.mark.parametrize(
    "case",
    [
        "missing points",
        "t text",
        "t 2-D",
        "points mismatched",
        "points int",
        "points inf",
        "object points",
        "huge declared points",
        "huge declared t",
        "not a zip",
        "a frame, not a recording",
        "dev zero",
    ],
)
def test_a_hostile_recording_is_refused_in_one_line(capsys, recordings, case):
    line = assert_refused(*_run(capsys, ["inspect", "tape", recordings[case]]))
    assert line.startswith("ProfileFileError: ")


@pytest.fixture(scope="module")
def good_recording(tree) -> Path:
    from vision.profiles import ProfileRecording

    n, p = 300, 64
    x = np.linspace(-20, 20, p)
    rng = np.random.default_rng(0)
    z = np.where(np.abs(x) < 12.7, 0.18, 0.0) + rng.normal(0, 0.002, (n, p))
    pts = np.stack([np.broadcast_to(np.arange(n)[:, None] * 0.5, (n, p)), np.broadcast_to(x, (n, p)), z], -1)
    return ProfileRecording(np.arange(n) / 100.0, pts).save(tree / "profiles" / "good.npz")


@pytest.mark.parametrize(
    "options",
    [
        ["--window-s", "nan"],
        ["--window-s", "0"],
        ["--window-s", "-2"],
        ["--window-s", "inf"],
        ["--window-s", "1e20"],
        ["--path", "{tree}/outside/secret.txt"],
        ["--path", "{tree}/recipe/binary.csv"],
        ["--path", "/dev/zero"],
        ["--path", "{tree}/recipe/fifo.csv"],
        ["--path", "{tree}/recipe/big.csv"],
        ["--path", "{tree}/recipe"],
        ["--path", "{tree}/frames/good.npz"],
    ],
)
def test_tape_options_and_paths_are_checked(capsys, tree, good_recording, options):
    options = [o.format(tree=tree) for o in options]
    line = assert_refused(*_run(capsys, ["inspect", "tape", good_recording, *options]))
    assert line.startswith("UsageError: ")


def test_json_outputs_are_strict_json_without_nan(capsys, tree):
    from vision.profiles import ProfileRecording

    nothing = ProfileRecording(np.arange(300) / 100.0, np.full((300, 16, 3), np.nan)).save(
        tree / "profiles" / "nan.npz"
    )
    rc, out, err = _run(capsys, ["inspect", "tape", nothing, "--json"])
    assert rc == 0, err

    def refuse(name: str):
        raise AssertionError(f"{name} in JSON output")

    doc = json.loads(out, parse_constant=refuse)
    assert doc["windows"] and doc["windows"][0]["defects"][0]["x"] is None


def test_the_shared_json_helper_turns_nan_into_null(tmp_path):
    data = {"a": float("nan"), "b": [np.float32("inf"), 1.5, np.int64(3)], "c": np.array([np.nan, 2.0]), 4: Path("x")}
    assert finite_json(data) == {"a": None, "b": [None, 1.5, 3], "c": [None, 2.0], "4": "x"}
    assert json_text(data) == '{"a": null, "b": [null, 1.5, 3], "c": [null, 2.0], "4": "x"}'
    write_json_atomic(tmp_path / "s.json", {"x": float("-inf")})
    assert json.loads((tmp_path / "s.json").read_text()) == {"x": None}
    store = RunStore(tmp_path / "run", frames="none")
    store.event("odd", value=float("nan"), array=np.array([np.inf]))
    store.close()
    record = json.loads((tmp_path / "run" / "events.jsonl").read_text().splitlines()[-1])
    assert record["value"] is None and record["array"] == [None]


# ------------------------------------------------------------------------------------------------------
# run folders: cell resume
# ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_folder(tree) -> Path:
    """A dry run's folder as a run stopped in Fault leaves it (made without running: the world as built)."""
    from drivers.world.build import build_sim
    from drivers.world.faults import FaultPlan
    from recipes.loader import load_recipe
    from states.context import Progress

    world = build_sim(load_recipe(MINI), 1, FaultPlan.parse([]))
    d = tree / "run_template"
    d.mkdir()
    info = {
        "recipe": str(MINI),
        "sim": True,
        "robot": "sim",
        "camera": None,
        "speed_scale": 1.0,
        "seed": 1,
        "faults": [],
        "frames": "none",
        "wall_seconds": 0.0,
    }
    write_json_atomic(d / "run.json", info)
    ckpt = {"state": "Fault", "progress": Progress(active_tool=world.active_tool).to_json(), "world": world.to_json()}
    write_json_atomic(d / "checkpoint.json", ckpt)
    return d


def _mutate(ckpt: dict, path: tuple, value) -> dict:
    ckpt = json.loads(json.dumps(ckpt))
    node = ckpt
    for part in path[:-1]:
        node = node[part]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return ckpt


_DELETE = object()
RESUME_CASES = {
    "checkpoint a list": ("checkpoint.json", "[1, 2, 3]"),
    "checkpoint null": ("checkpoint.json", "null"),
    "checkpoint empty": ("checkpoint.json", ""),
    "checkpoint binary": ("checkpoint.json", b"\x00\xff\xfe garbage \x01"),
    "checkpoint not UTF-8": ("checkpoint.json", b'{"state": "\xff"}'),
    "checkpoint deep": ("checkpoint.json", "[" * 100000 + "]" * 100000),
    "checkpoint 5000 digits": ("checkpoint.json", '{"state": "Fault", "progress": {"task": ' + "9" * 5000 + "}}"),
    "checkpoint truncated": ("checkpoint.json", None),
    "checkpoint missing": ("checkpoint.json", _DELETE),
    "checkpoint a folder": ("checkpoint.json", "folder"),
    "progress a list": ("checkpoint", (("progress",), [])),
    "progress task text": ("checkpoint", (("progress", "task"), "x")),
    "progress task float": ("checkpoint", (("progress", "task"), 1.5)),
    "progress task out of range": ("checkpoint", (("progress", "task"), 99)),
    "progress rows not a mapping": ("checkpoint", (("progress", "rows"), 5)),
    "progress unknown tool": ("checkpoint", (("progress", "active_tool"), "hammer")),
    "progress placements garbage": ("checkpoint", (("progress", "placements"), [{"task": 0}])),
    "progress unknown key": ("checkpoint", (("progress", "colour"), "red")),
    "progress pose not rigid": (
        "checkpoint",
        (("progress", "calibrations"), {"camera": {"T_flange_cam": [[2, 0, 0, 0]] * 4, "picks": 0, "task": 0}}),
    ),
    "progress calibration of no camera": (
        "checkpoint",
        (("progress", "calibrations"), {"lens": {"T_flange_cam": np.eye(4).tolist(), "picks": 0, "task": 0}}),
    ),
    "progress pose not rigid (a checkpoint of before cameras:)": (
        "checkpoint",
        (("progress", "T_flange_cam"), [[2, 0, 0, 0]] * 4),
    ),
    "no state": ("checkpoint", (("state",), _DELETE)),
    "world missing": ("checkpoint", (("world",), _DELETE)),
    "world a list": ("checkpoint", (("world",), [])),
    "world without boxes": ("checkpoint", (("world", "boxes"), _DELETE)),
    "world box pose text": ("checkpoint", (("world", "boxes", 0, "T"), "x")),
    "world box pose 3x3": ("checkpoint", (("world", "boxes", 0, "T"), [[1, 0, 0]] * 3)),
    "world clock text": ("checkpoint", (("world", "clock_s"), "noon")),
    "world releases garbage": ("checkpoint", (("world", "releases"), [{"part": 5, "T": "x", "time_s": 0}])),
    "world unknown tool": ("checkpoint", (("world", "active_tool"), "hammer")),
    "run.json a list": ("run.json", "[]"),
    "run.json no recipe": ("run", ("recipe", _DELETE)),
    "run.json recipe a number": ("run", ("recipe", 5)),
    "run.json recipe missing file": ("run", ("recipe", "/nonexistent/recipe.yaml")),
    "run.json recipe a secret": ("run", ("recipe", "{tree}/outside/secret.txt")),
    "run.json seed negative": ("run", ("seed", -1)),
    "run.json seed text": ("run", ("seed", "one")),
    "run.json speed 5": ("run", ("speed_scale", 5)),
    "run.json frames bad": ("run", ("frames", "some")),
    "run.json robot a list": ("run", ("robot", [1])),
    "run.json binary": ("run.json", b"\x89PNG\r\n\x1a\n"),
}


@pytest.mark.parametrize("case", list(RESUME_CASES))
def test_a_damaged_run_folder_is_refused_in_one_line(capsys, tree, run_folder, case):
    d = tree / "runs_resume" / re.sub(r"\W+", "_", case)
    shutil.copytree(run_folder, d)
    target, change = RESUME_CASES[case]
    if target == "checkpoint":
        ckpt = json.loads((d / "checkpoint.json").read_text())
        (d / "checkpoint.json").write_text(json.dumps(_mutate(ckpt, *change)))
    elif target == "run":
        info = json.loads((d / "run.json").read_text())
        key, value = change
        if isinstance(value, str):
            value = value.format(tree=tree)
        (d / "run.json").write_text(json.dumps(_mutate(info, (key,), value)))
    elif change is _DELETE:
        (d / target).unlink()
    elif change is None:
        (d / target).write_text((d / target).read_text()[:500])
    elif change == "folder":
        (d / target).unlink()
        (d / target).mkdir()
    elif isinstance(change, bytes):
        (d / target).write_bytes(change)
    else:
        (d / target).write_text(change)
    line = assert_refused(*_run(capsys, ["resume", d, "--json"]))
    assert line.split(":")[0] in ("RunError", "RecipeError"), line


@pytest.mark.parametrize("what", ["a file", "missing", "dev null", "an empty folder"])
def test_resume_of_what_is_not_a_run_folder(capsys, tree, what):
    path = {
        "a file": tree / "outside" / "secret.txt",
        "missing": tree / "nothing_here",
        "dev null": Path("/dev/null"),
        "an empty folder": tree / "outside" / "data",
    }[what]
    line = assert_refused(*_run(capsys, ["resume", path]))
    assert line.startswith("RunError: ") and "not a run folder" in line


# ------------------------------------------------------------------------------------------------------
# recordings: cell camera export, cell camera info --recording
# ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bad_recordings(tree) -> dict[str, Path]:
    pytest.importorskip("pyrealsense2")
    d = tree / "recordings"
    d.mkdir()
    (d / "random.db3").write_bytes(os.urandom(8192))
    (d / "random.bag").write_bytes(os.urandom(8192))
    (d / "text.db3").write_text("not a recording\n")
    con = sqlite3.connect(d / "empty.db3")
    con.execute("create table x(a)")
    con.commit()
    con.close()
    con = sqlite3.connect(d / "topics.db3")
    con.execute(
        "create table topics(id INTEGER PRIMARY KEY, name TEXT, type TEXT, serialization_format TEXT, "
        "offered_qos_profiles TEXT)"
    )
    con.execute("create table messages(id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB)")
    con.execute("insert into topics values (1, '/file_version', 'std_msgs/msg/UInt32', 'cdr', '')")
    con.execute("insert into messages values (1, 1, 0, x'0001000002000000')")
    con.commit()
    con.close()
    (d / "a folder.db3").mkdir()
    return {p.name: p for p in d.iterdir()} | {"missing.db3": d / "missing.db3"}


@pytest.mark.parametrize(
    "name", ["random.db3", "random.bag", "text.db3", "empty.db3", "topics.db3", "a folder.db3", "missing.db3"]
)
@pytest.mark.parametrize("command", ["export", "info"])
def test_a_damaged_recording_is_refused_in_one_line(capsys, tree, bad_recordings, name, command):
    rec = bad_recordings[name]
    argv = (
        ["camera", "export", rec, tree / "exported"] if command == "export" else ["camera", "info", "--recording", rec]
    )
    line = assert_refused(*_run(capsys, argv))
    assert line.split(":")[0] in ("DeviceError", "ConnectionLost", "UsageError", "DriverError"), line


# ------------------------------------------------------------------------------------------------------
# scenes: cell sim-frame; and the numeric options of every command
# ------------------------------------------------------------------------------------------------------
POSE = ["--camera-pose", "0", "0", "1000", "180", "0", "0"]


@pytest.fixture(scope="module")
def scenes(tree) -> dict[str, Path]:
    d = tree / "scenes"
    d.mkdir()
    texts = {
        "laughs": _laughs(),
        "deep": "boxes: " + "[" * 3000 + "]" * 3000,
        "a list": "- 1\n- 2\n",
        "materials a list": "materials: [1, 2]\n",
        "boxes garbage": "boxes: [{size: [a, b, c], pose: x}]\n",
        "pose huge": "boxes: [{size: [1, 1, 1], pose: [1e308, 0, 0, 0, 0, 0]}]\n",
        "chessboard huge": "chessboard: {pattern: [100000000, 100000000], square_mm: 1, pose: [0, 0, 0, 0, 0, 0]}\n",
        "python tag": "boxes: !!python/object/apply:os.system [echo hi]\n",
    }
    out = {}
    for name, text in texts.items():
        p = d / (re.sub(r"\W+", "_", name) + ".yaml")
        p.write_text(text)
        out[name] = p
    (d / "binary.yaml").write_bytes(os.urandom(2048))
    out["binary"] = d / "binary.yaml"
    out["secret"] = tree / "outside" / "secret.txt"
    out["dev zero"] = Path("/dev/zero")
    out["missing"] = d / "none.yaml"
    return out


@pytest.mark.parametrize(
    "case",
    [
        "laughs",
        "deep",
        "a list",
        "materials a list",
        "boxes garbage",
        "pose huge",
        "chessboard huge",
        "python tag",
        "binary",
        "dev zero",
        "missing",
    ],
)
def test_a_hostile_scene_is_refused_in_one_line(capsys, tree, scenes, case):
    line = assert_refused(*_run(capsys, ["sim-frame", scenes[case], *POSE, "-o", tree / "sim.npz"]))
    assert line.startswith("SceneError: ")


SCENE = REPO / "drivers" / "world" / "scenes" / "demo_pickup.yaml"


@pytest.mark.parametrize(
    "argv",
    [
        ["run", MINI, "--sim", "--seed", "-1"],
        ["run", MINI, "--sim", "--seed", "1e3"],
        ["run", MINI, "--sim", "--seed", "99999999999999999999"],
        ["run", MINI, "--sim", "--time-scale", "nan"],
        ["run", MINI, "--sim", "--speed-scale", "2"],
        ["run", MINI, "--sim", "--runs", "{tree}/outside/secret.txt"],
        ["run", MINI, "--sim", "--runs", "{tree}/outside/secret.txt/runs"],
        ["run", MINI, "--sim", "--fault", "drop_part@" + "9" * 5000],
        ["sim-frame", SCENE, "--camera-pose", "0", "0", "1000", "1e20", "0", "0", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, "--camera-pose", "0", "0", "inf", "180", "0", "0", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, "--camera-pose", "1e300", "0", "1000", "180", "0", "0", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, *POSE, "--width", "100000", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, *POSE, "--width", "8000", "--height", "8000", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, *POSE, "--fx", "nan", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, *POSE, "--seed", "-5", "-o", "{tree}/f.npz"],
        ["sim-frame", SCENE, *POSE, "--width", "32", "--height", "32", "-o", "/proc/f.npz"],
        ["detect", "{tree}/frames/good.npz", "--materials", BUNDLED / "materials.yaml", "--table-z", "nan"],
        ["detect", "{tree}/frames/good.npz", "--materials", "{tree}/outside/secret.txt"],
        ["detect", "{tree}/frames/good.npz", "--materials", "/dev/zero"],
        ["robot", "move", "abb://127.0.0.1:1", "0", "0", "0", "0", "0", "0", "--speed-mm-s", "nan"],
        ["robot", "move", "abb://127.0.0.1:1", "0", "0", "0", "1e20", "0", "0", "--yes"],
        ["camera", "record", "{tree}/r.db3", "--seconds", "nan"],
        ["camera", "record", "{tree}/r.db3", "--seconds", "1", "--fps", "0"],
        ["camera", "export", "{tree}/r.db3", "{tree}/out", "--width", "-1", "--height", "10"],
        ["camera", "export", "{tree}/r.db3", "{tree}/out", "--camera-pose", "0", "0", "0", "nan", "0", "0"],
    ],
)
def test_numeric_options_are_range_checked(capsys, tree, frames, argv):
    argv = [str(a).format(tree=tree) for a in argv]
    assert_refused(*_run(capsys, argv))


# ------------------------------------------------------------------------------------------------------
# an artifact that cannot be written
# ------------------------------------------------------------------------------------------------------
def test_a_write_error_is_reported_once_and_the_store_still_closes(tmp_path, monkeypatch):
    def full(self, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Frame, "save", full)
    store = RunStore(tmp_path / "run", frames="all")
    frame = Frame(**good_arrays())
    store.save_frame("a", frame)
    store._pending[-1].exception()  # written (and failed) by now
    with pytest.raises(OSError, match="No space"):
        store.save_frame("b", frame)  # the first error surfaces at the next save ...
    store.close()  # ... and is not raised again; the one still pending is reported as an event
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    failed = [e for e in events if e["event"] == "artifact_write_failed"]
    assert len(failed) == 1 and "No space left on device" in failed[0]["error"]
    store.close()  # idempotent


@pytest.mark.slow
def test_a_run_whose_frames_cannot_be_written_ends_in_fault_with_its_summary(tmp_path, capsys, monkeypatch):
    saved = Frame.save
    calls = {"n": 0}

    def failing(self, path):
        calls["n"] += 1
        if calls["n"] >= 3:
            raise OSError(28, "No space left on device")
        return saved(self, path)

    monkeypatch.setattr(Frame, "save", failing)
    rc, out, err = _run(capsys, ["run", MINI, "--sim", "--json", "--frames", "all", "--runs", tmp_path])
    assert rc == 1, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["state"] == "Fault" and "No space left on device" in summary["faults"][0]
    assert json.loads((Path(summary["run_dir"]) / "summary.json").read_text())["state"] == "Fault"


# ------------------------------------------------------------------------------------------------------
# fuzz: mutated example recipes, random frames
# ------------------------------------------------------------------------------------------------------
EXAMPLES = ["spandrel_panel.yaml", "tensile_mesh_print.yaml", "preform_inspection.yaml", "afp_tape_inspection.yaml"]


def _example_data(name: str) -> dict:
    data = yaml.safe_load((BUNDLED / name).read_text())
    data["cell"] = str(BUNDLED / data["cell"])
    for task in data["tasks"]:
        if isinstance(task.get("toolpath"), dict) and "csv" in task["toolpath"]:
            task["toolpath"]["csv"] = str(BUNDLED / task["toolpath"]["csv"])
    return data


SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(alphabet=string.printable, max_size=30),
    st.sampled_from(["../outside/secret.txt", "/etc/passwd", "/dev/zero", "on", "no", "nan", "1e400", "-1", "0"]),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def _paths(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*path, i))


@st.composite
def mutated_recipe(draw) -> str:
    data = _example_data(draw(st.sampled_from(EXAMPLES)))
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(data) if p]
        path = draw(st.sampled_from(paths))
        parent = data
        for part in path[:-1]:
            parent = parent[part]
        key = path[-1]
        op = draw(st.sampled_from(["drop", "replace", "swap type", "nest", "wrap", "duplicate"]))
        if op == "drop":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(VALUES)
        elif op == "swap type":
            v = parent[key]
            parent[key] = str(v) if not isinstance(v, str) else draw(st.sampled_from([[v], {"v": v}, 0, 1.5, None]))
        elif op == "nest":
            v = parent[key]
            for _ in range(draw(st.integers(1, 80))):
                v = [v]
            parent[key] = v
        elif op == "wrap":
            parent[key] = {"value": parent[key]}
        elif isinstance(parent, list):
            parent.append(parent[key])
        else:
            parent[f"{key}_copy" if draw(st.booleans()) else key] = parent[key]
    text = yaml.safe_dump(data, sort_keys=False)
    if draw(st.booleans()):  # a duplicated top-level key, as text
        first = text.splitlines()[0]
        text = text + first + "\n"
    return text


@pytest.mark.slow  # about 4 s: 60 recipes validated
@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(text=mutated_recipe())
def test_fuzz_mutated_recipes_are_refused_in_one_line_or_valid(capsys, tree, text):
    p = tree / "recipe" / "fuzz.yaml"
    p.write_text(text)
    rc, out, err = _run(capsys, ["validate", p])
    if rc == 0:
        assert err == "" and out.count("\n") == 1 and ": ok (" in out
    else:
        assert_refused(rc, out, err)


ARRAY = hnp.arrays(
    dtype=st.sampled_from([np.float32, np.float64, np.uint8, np.int32, np.bool_, np.dtype("<U3"), np.complex64]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=12),
)


@st.composite
def random_frame(draw) -> dict[str, np.ndarray]:
    arrays = good_arrays(draw(st.integers(2, 24)), draw(st.integers(2, 24)))
    for key in list(arrays):
        choice = draw(st.sampled_from(["keep", "keep", "drop", "random"]))
        if choice == "drop":
            del arrays[key]
        elif choice == "random":
            arrays[key] = draw(ARRAY)
    for key in draw(
        st.lists(st.sampled_from(["timestamp", "dist", "serial", "frame_number", "extra", "x y"]), max_size=3)
    ):
        arrays[key] = draw(ARRAY)
    return arrays


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(arrays=random_frame(), command=st.sampled_from(["detect", "fibre"]))
def test_fuzz_random_frames_are_refused_in_one_line_or_read(capsys, tree, arrays, command):
    p = tree / "frames" / "fuzz.npz"
    np.savez(p, **arrays)
    if command == "detect":
        argv = ["detect", p, "--materials", BUNDLED / "materials.yaml"]
    else:
        argv = ["inspect", "fibre", p, "-o", tree / "fuzz_out", "--element-mm", "5"]
    assert_contract(*_run(capsys, argv))
