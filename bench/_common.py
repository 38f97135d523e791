"""Shared set-up of the benchmarks: one core, the demo materials, the D435 camera looking down."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# the project itself first (its packages, not the tests' folders of the same names), then the test-data makers
# (tests/makers), which the benchmarks share with the tests
_ROOT = Path(__file__).resolve().parents[1]
sys.path[1:1] = [str(_ROOT), str(_ROOT / "tests")]

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from vision.materials import Material  # noqa: E402
from vision.poses import pose_from_xyzrpy  # noqa: E402

cv2.setNumThreads(1)

SIZES = {"cladding_long": (300.0, 100.0, 20.0), "cladding_short": (200.0, 100.0, 20.0)}
MATERIALS = [Material(name, *size, 8.0) for name, size in SIZES.items()]


def looking_down(x: float, y: float, height: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Camera straight above (x, y) at ``height`` mm with its x axis along base ``yaw_deg``."""
    return pose_from_xyzrpy([x, y, height, 180, 0, 0]) @ pose_from_xyzrpy([0, 0, 0, 0, 0, -yaw_deg])
