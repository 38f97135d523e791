"""The RGB-D frame and its file format.

A :class:`Frame` is one aligned capture: depth in mm registered to the colour image, the colour
image, the colour camera's intrinsics and the camera pose in the robot base frame at capture.

File format (a public contract: ``cell detect`` reads it, runs write it): a NumPy ``.npz`` with the keys

=============  =====================  ====================================================
key            dtype, shape           meaning
=============  =====================  ====================================================
``depth_mm``   float32 (H, W)         depth along the camera z axis in mm, 0 = no data
``color``      uint8 (H, W, 3)        colour image, RGB channel order
``K``          float (3, 3)           intrinsics of the colour camera, pixels
``T_base_cam`` float (4, 4)           pose of the camera in the robot base frame, mm
=============  =====================  ====================================================

and optionally ``timestamp`` (float, seconds), ``dist`` (float (N,), OpenCV distortion
coefficients), ``serial`` (str) and ``frame_number`` (int). Other keys are kept in
:attr:`Frame.extra` and written back unchanged.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vision.errors import FileContractError, FrameError, NoValidDepth
from vision.poses import is_rigid

REQUIRED_KEYS = ("depth_mm", "color", "K", "T_base_cam")


@dataclass
class Frame:
    """One aligned RGB-D capture.

    Attributes
    ----------
    depth_mm:
        float32 (H, W), depth in mm aligned to the colour image, 0 where there is no data.
    color:
        uint8 (H, W, 3), RGB.
    K:
        float64 (3, 3), colour intrinsics in pixels.
    T_base_cam:
        float64 (4, 4), camera pose in the robot base frame at capture (mm).
    timestamp:
        Capture time in seconds (device or simulated clock); 0.0 when unknown.
    dist:
        OpenCV distortion coefficients of the colour camera, or None for none.
    serial, frame_number:
        Camera serial and frame counter when the source knows them.
    extra:
        Any further arrays read from or to be written to the file.
    """

    depth_mm: np.ndarray
    color: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray
    timestamp: float = 0.0
    dist: np.ndarray | None = None
    serial: str | None = None
    frame_number: int | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.T_base_cam = np.asarray(self.T_base_cam, dtype=np.float64)
        validate_arrays(self.depth_mm, self.color, self.K, self.T_base_cam)
        if self.dist is not None:
            self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)

    @property
    def shape(self) -> tuple[int, int]:
        """Image size as (H, W)."""
        return self.depth_mm.shape  # type: ignore[return-value]

    @property
    def valid(self) -> np.ndarray:
        """Boolean (H, W) mask of pixels with depth."""
        return self.depth_mm > 0

    def require_depth(self) -> None:
        """Raise :class:`NoValidDepth` when not a single pixel has depth."""
        if not np.any(self.depth_mm > 0):
            raise NoValidDepth("frame has no valid depth (every depth_mm pixel is 0)")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the frame as a compressed ``.npz`` (see the module docstring for the keys)."""
        path = Path(path)
        arrays: dict[str, Any] = dict(self.extra)
        arrays.update(
            depth_mm=self.depth_mm.astype(np.float32, copy=False),
            color=self.color.astype(np.uint8, copy=False),
            K=self.K,
            T_base_cam=self.T_base_cam,
            timestamp=np.float64(self.timestamp),
        )
        if self.dist is not None:
            arrays["dist"] = self.dist
        if self.serial is not None:
            arrays["serial"] = np.str_(self.serial)
        if self.frame_number is not None:
            arrays["frame_number"] = np.int64(self.frame_number)
        return write_npz(path, arrays)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Frame:
        """Read and check a frame file; any deviation from the contract raises :class:`FrameError`."""
        name = str(path)
        arrays = read_npz(path, FrameError, "frame file", REQUIRED_KEYS)
        try:
            validate_arrays(arrays["depth_mm"], arrays["color"], arrays["K"], arrays["T_base_cam"])
        except FrameError as exc:
            raise FrameError(str(exc), name) from None
        extra = {
            k: v for k, v in arrays.items() if k not in (*REQUIRED_KEYS, "timestamp", "dist", "serial", "frame_number")
        }
        return cls(
            depth_mm=arrays["depth_mm"],
            color=arrays["color"],
            K=arrays["K"],
            T_base_cam=arrays["T_base_cam"],
            timestamp=float(arrays["timestamp"]) if "timestamp" in arrays else 0.0,
            dist=arrays.get("dist"),
            serial=str(arrays["serial"]) if "serial" in arrays else None,
            frame_number=int(arrays["frame_number"]) if "frame_number" in arrays else None,
            extra=extra,
        )


def write_npz(path: str | os.PathLike[str], arrays: dict[str, Any]) -> Path:
    """Write arrays as an ordinary ``.npz`` (``np.load`` reads it), atomically (a temporary file, then a
    rename), deflated at level 1: several times faster than ``np.savez_compressed`` and nearly as small
    for noisy sensor data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for key, value in arrays.items():
            with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)
    return path


def read_npz(
    path: str | os.PathLike[str], error: type[FileContractError], what: str, required: Sequence[str] = ()
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` that holds at least the keys ``required``; a missing or unreadable file, or
    one without a required key, raises ``error`` naming the file and calling it ``what`` (a "frame file")."""
    name = str(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise error("no such file", name) from None
    except Exception as exc:  # not a zip, truncated, pickled object arrays, a directory...
        raise error(f"not a readable .npz {what} ({type(exc).__name__}: {exc})", name) from exc
    missing = [k for k in required if k not in arrays]
    if missing:
        raise error(
            f"missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
            f"(a {what} needs {', '.join(required)})",
            name,
        )
    return arrays


def validate_arrays(depth_mm: np.ndarray, color: np.ndarray, K: np.ndarray, T_base_cam: np.ndarray) -> None:
    """Check the four frame arrays against the contract; raise :class:`FrameError` naming the problem."""
    if not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.float32 or depth_mm.ndim != 2:
        raise FrameError(f"depth_mm must be float32 of shape (H, W), got {_describe(depth_mm)}")
    h, w = depth_mm.shape
    if h < 2 or w < 2:
        raise FrameError(f"depth_mm is too small ({h}x{w})")
    if not np.all(np.isfinite(depth_mm)):
        raise FrameError("depth_mm holds NaN or infinite values (use 0 for no data)")
    if np.any(depth_mm < 0):
        raise FrameError("depth_mm holds negative values (use 0 for no data)")
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.shape != (h, w, 3):
        raise FrameError(f"color must be uint8 of shape ({h}, {w}, 3) to match depth_mm, got {_describe(color)}")
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.floating) or not np.all(np.isfinite(K)):
        raise FrameError(f"K must be a finite float 3x3 matrix, got {_describe(K)}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[2, 0] != 0:
        raise FrameError(f"K is not an intrinsic matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
    T = np.asarray(T_base_cam)
    if T.shape != (4, 4) or not np.issubdtype(T.dtype, np.floating):
        raise FrameError(f"T_base_cam must be a float 4x4 matrix, got {_describe(T)}")
    if not is_rigid(T, tol=1e-3):
        raise FrameError("T_base_cam is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")


def _describe(a: object) -> str:
    if isinstance(a, np.ndarray):
        return f"{a.dtype} of shape {a.shape}"
    return type(a).__name__
