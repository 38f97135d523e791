"""What the one-frame commands import at start-up (issue 21): only what they use.

``python -X importtime`` lists every module a process imports. ``cell detect`` needs NumPy, OpenCV and the
materials block's schema; ``cell inspect fibre`` NumPy, OpenCV and its FFT. Neither needs SciPy's signal,
stats, sparse or spatial packages (a second of imports between them before), nor the whole recipe schema,
nor the sim, the drivers, the machine or the viewer. The time itself is measured by ``bench/startup.py``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.world.layout import random_pickup_scene
from drivers.world.render import DepthNoise, Renderer
from drivers.world.textile import flat_panel
from vision.camera import intrinsics
from vision.poses import pose_from_xyzrpy

ROOT = Path(__file__).resolve().parents[2]
#: imported by neither command (each a package and everything below it)
NEVER = (
    "scipy.signal",
    "scipy.stats",
    "scipy.sparse",
    "scipy.spatial",
    "scipy.optimize",
    "scipy.interpolate",
    "matplotlib",
    "rerun",
    "transitions",
    "serial",
    "pyrealsense2",
    "rtde_control",
    "drivers",
    "states",
    "cell.machine",
    "cell.run",
    "recipes.schema",
    "recipes.loader",
)


def imported(argv: list[str]) -> set[str]:
    """Every module the process ``cell ARGV`` imports (it must succeed)."""
    run = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cell.cli", *argv],
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    names = set()
    for line in run.stderr.splitlines():
        if line.startswith("import time:") and "cumulative" not in line:
            names.add(line.split("|")[2].strip())
    return names


def below(names: set[str], package: str) -> list[str]:
    return sorted(n for n in names if n == package or n.startswith(package + "."))


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("startup")
    sizes = {"cladding_long": (300.0, 100.0, 20.0), "cladding_short": (200.0, 100.0, 20.0)}
    scene = random_pickup_scene(sizes, 6, 0, area=(-400, -250, 400, 250), gap_mm=10)
    T = pose_from_xyzrpy([0, 0, 1000, 180, 0, 0])
    Renderer(scene).render(T, seed=0).frame.save(tmp / "pickup.npz")
    (tmp / "materials.yaml").write_text(
        "materials:\n" + "".join(f"  {n}: {{size: [{a:g}, {b:g}, {c:g}]}}\n" for n, (a, b, c) in sizes.items())
    )
    panel = flat_panel("twill", 20.0, size_mm=(300.0, 200.0))
    K = intrinsics(600.0, 600.0, 319.5, 239.5)
    panel.render(pose_from_xyzrpy([500, 0, 425, 180, 0, 0]), K, 640, 480, noise=DepthNoise(), rng=0).save(
        tmp / "textile.npz"
    )
    lo, hi = panel.footprint_box()
    pad = np.array([0.0, 0.0, 3.0])
    space = [*(np.asarray(lo) - pad), *(np.asarray(hi) + pad)]
    return tmp, space


def test_cell_detect_imports_neither_scipy_nor_the_recipe_schema(frames):
    tmp, _ = frames
    names = imported(["detect", str(tmp / "pickup.npz"), "--materials", str(tmp / "materials.yaml")])
    assert {"numpy", "cv2", "vision.detect", "recipes.material_schema"} <= names  # what it uses
    assert [m for p in NEVER for m in below(names, p)] == []
    assert below(names, "scipy") == []  # no SciPy at all: its peak finder was the last use


def test_cell_inspect_fibre_imports_no_schema_and_no_scipy_beyond_its_transforms(frames):
    tmp, space = frames
    argv = ["inspect", "fibre", str(tmp / "textile.npz"), "-o", str(tmp / "out"), "--json"]
    names = imported([*argv, "--space", *(f"{v:g}" for v in space)])
    assert {"numpy", "cv2", "vision.fibre", "vision.fibre_export"} <= names
    assert [m for p in (*NEVER, "pydantic", "yaml") for m in below(names, p)] == []
