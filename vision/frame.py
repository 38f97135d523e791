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

Limits (a frame file may come from anywhere): at most :data:`MAX_FRAME_PIXELS` pixels; depth, the
intrinsics and the camera's translation within :data:`MAX_COORDINATE` (mm, px). :func:`read_npz` reads
every member's ``.npy`` header first and refuses, before anything is inflated, object arrays (pickles),
arrays larger than their format allows or than :data:`MAX_NPZ_BYTES` in all, special files and
archives of more than :data:`MAX_NPZ_MEMBERS` members.
"""

from __future__ import annotations

import math
import os
import stat
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vision.errors import FileContractError, FrameError, NoValidDepth
from vision.poses import is_rigid

REQUIRED_KEYS = ("depth_mm", "color", "K", "T_base_cam")
#: The largest frame, pixels (4096 x 4096; a D435 gives 1280 x 720, 4K video 3840 x 2160).
MAX_FRAME_PIXELS = 4096 * 4096
#: Depth (mm), intrinsics (px) and the camera's translation (mm) stay within this: 1 km, a million pixels.
MAX_COORDINATE = 1e6
#: At most this many bytes of arrays in one ``.npz`` once inflated (and on disk).
MAX_NPZ_BYTES = 1 << 30
#: At most this many arrays in one ``.npz``.
MAX_NPZ_MEMBERS = 64
#: Elements each key of a frame file may hold before it is read (other keys: as many as the colour image);
#: the small ones are then checked for their exact shapes, with messages that say what they should be.
FRAME_ELEMENTS = {
    "depth_mm": MAX_FRAME_PIXELS,
    "color": 3 * MAX_FRAME_PIXELS,
    **dict.fromkeys(("K", "T_base_cam", "timestamp", "dist", "serial", "frame_number"), 1024),
}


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
        arrays = read_npz(
            path,
            FrameError,
            "frame file",
            REQUIRED_KEYS,
            max_elements=FRAME_ELEMENTS,
            default_max_elements=3 * MAX_FRAME_PIXELS,
            check_headers=_frame_headers,
        )
        try:
            validate_arrays(arrays["depth_mm"], arrays["color"], arrays["K"], arrays["T_base_cam"])
            optional = _optional_keys(arrays)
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
            extra=extra,
            **optional,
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


#: What :func:`read_npz` knows of an array before inflating it: its shape and dtype, from its ``.npy`` header.
Header = tuple[tuple[int, ...], np.dtype]


def read_npz(
    path: str | os.PathLike[str],
    error: type[FileContractError],
    what: str,
    required: Sequence[str] = (),
    *,
    max_elements: Mapping[str, int] | None = None,
    default_max_elements: int | None = None,
    check_headers: Callable[[dict[str, Header]], str | None] | None = None,
    max_bytes: int = MAX_NPZ_BYTES,
) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` that holds at least the keys ``required``; a missing or unreadable file, or
    one without a required key, raises ``error`` naming the file and calling it ``what`` (a "frame file").

    Nothing is inflated before every member's ``.npy`` header has been read and checked: an object array (a
    pickle) is refused, as is an array of more elements than ``max_elements[key]`` (or
    ``default_max_elements``), arrays of more than ``max_bytes`` in all, and whatever ``check_headers``
    (given ``{key: (shape, dtype)}``) returns a message for. Special files (a FIFO, a device) are refused
    without being read.
    """
    name = str(path)
    try:
        mode = os.stat(path)  # a socket or a device is refused before it is opened, a FIFO never waited on
        if not stat.S_ISREG(mode.st_mode):
            raise error(f"not a readable .npz {what} (not a regular file: {file_kind(mode.st_mode)})", name)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise error("no such file", name) from None
    except (OSError, ValueError) as exc:
        raise error(
            f"not a readable .npz {what} ({getattr(exc, 'strerror', None) or type(exc).__name__})", name
        ) from None
    with os.fdopen(fd, "rb") as fh:
        mode = os.fstat(fh.fileno())
        if not stat.S_ISREG(mode.st_mode):
            raise error(f"not a readable .npz {what} (not a regular file: {file_kind(mode.st_mode)})", name)
        if mode.st_size > max_bytes:
            raise error(f"not a readable .npz {what} ({mode.st_size} bytes: larger than {max_bytes})", name)
        try:
            zf = zipfile.ZipFile(fh)
        except Exception as exc:  # not a zip, truncated
            raise error(f"not a readable .npz {what} ({type(exc).__name__}: {_short(exc)})", name) from None
        with zf:
            members = _npz_headers(zf, error, what, name, max_elements or {}, default_max_elements, max_bytes)
            missing = [k for k in required if k not in members]
            if missing:
                raise error(
                    f"missing key{'s' if len(missing) > 1 else ''} {', '.join(map(repr, missing))} "
                    f"(a {what} needs {', '.join(required)})",
                    name,
                )
            problem = check_headers({k: h for k, (_info, h) in members.items()}) if check_headers else None
            if problem:
                raise error(problem, name)
            arrays = {}
            for key, (info, _h) in members.items():
                try:
                    with zf.open(info) as member:
                        arrays[key] = np.lib.format.read_array(member, allow_pickle=False)
                except Exception as exc:  # truncated, corrupt, a bad CRC...
                    raise error(
                        f"not a readable .npz {what} ({key}: {type(exc).__name__}: {_short(exc)})", name
                    ) from None
    return arrays


def _npz_headers(
    zf: zipfile.ZipFile,
    error: type[FileContractError],
    what: str,
    name: str,
    max_elements: Mapping[str, int],
    default_max_elements: int | None,
    max_bytes: int,
) -> dict[str, tuple[zipfile.ZipInfo, Header]]:
    """``{key: (member, (shape, dtype))}`` of an ``.npz``'s members, from their headers, checked (see
    :func:`read_npz`)."""

    def bad(problem: str) -> FileContractError:
        return error(f"not a readable .npz {what} ({problem})", name)

    infos = zf.infolist()
    if len(infos) > MAX_NPZ_MEMBERS:
        raise bad(f"{len(infos)} members: more than {MAX_NPZ_MEMBERS}")
    out: dict[str, tuple[zipfile.ZipInfo, Header]] = {}
    total = 0
    for info in infos:
        if not info.filename.endswith(".npy"):
            raise bad(f"member {_short(info.filename)!r} is not a .npy array")
        key = info.filename[:-4]
        if key in out:
            raise bad(f"member {_short(key)!r} appears twice")
        try:
            with zf.open(info) as member:
                version = np.lib.format.read_magic(member)
                if version == (1, 0):
                    shape, _fortran, dtype = np.lib.format.read_array_header_1_0(member)
                elif version in ((2, 0), (3, 0)):  # 3.0 differs in the header's text encoding only
                    shape, _fortran, dtype = np.lib.format.read_array_header_2_0(member)
                else:
                    raise ValueError(f"unknown .npy format version {version}")
        except Exception as exc:  # not an array, an encrypted or unsupported member, a bad header
            raise bad(f"{_short(key)}: {type(exc).__name__}: {_short(exc)}") from None
        if dtype.hasobject:
            raise bad(f"{_short(key)}: holds Python objects (a pickle), which are never loaded")
        n = math.prod(shape)
        limit = max_elements.get(key, default_max_elements)
        if limit is not None and n > limit:
            raise bad(f"{_short(key)} declares shape {shape}: more than {limit} elements")
        total += n * dtype.itemsize
        if total > max_bytes:
            raise bad(f"its arrays declare more than {max_bytes} bytes")
        if info.file_size > max_bytes:  # the zip's own size of the member: what it inflates to at most
            raise bad(f"{_short(key)}: {info.file_size} bytes inflated, more than {max_bytes}")
        out[key] = (info, (tuple(shape), dtype))
    return out


def file_kind(mode: int) -> str:
    """What a file that is not a regular file is, in words, from its ``st_mode`` (``a FIFO``...)."""
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):
        if test(mode):
            return kind
    return "a special file"


def _short(text: object, n: int = 80) -> str:
    """At most ``n`` printable characters of ``text``, for messages."""
    out = "".join(c if c.isprintable() else "?" for c in str(text))
    return out if len(out) <= n else out[: n - 3] + "..."


def _frame_headers(headers: dict[str, Header]) -> str | None:
    """What is wrong with a frame file's image arrays, from their headers (before they are inflated)."""
    shape, dtype = headers["depth_mm"]
    if dtype != np.float32 or len(shape) != 2:
        return f"depth_mm must be float32 of shape (H, W), got {dtype} of shape {shape}"
    h, w = shape
    if h * w > MAX_FRAME_PIXELS:
        return f"depth_mm is {h}x{w}: more than the {MAX_FRAME_PIXELS} pixels of the largest frame"
    cshape, cdtype = headers["color"]
    if cdtype != np.uint8 or cshape != (h, w, 3):
        return f"color must be uint8 of shape ({h}, {w}, 3) to match depth_mm, got {cdtype} of shape {cshape}"
    return None


def _optional_keys(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """``timestamp``, ``dist``, ``serial`` and ``frame_number`` of a frame file, checked (FrameError)."""
    out: dict[str, Any] = {}
    if "timestamp" in arrays:
        t = arrays["timestamp"]
        if t.size != 1 or t.dtype.kind not in "iuf" or not np.isfinite(t).all():
            raise FrameError(f"timestamp must be a finite number of seconds, got {_describe(t)}")
        out["timestamp"] = float(t.reshape(()))
    if "dist" in arrays:
        d = arrays["dist"]
        if d.dtype.kind not in "iuf" or d.ndim != 1 or not np.isfinite(d).all() or np.abs(d).max(initial=0) > 1e6:
            raise FrameError(f"dist must be finite float distortion coefficients of shape (N,), got {_describe(d)}")
        out["dist"] = d
    if "serial" in arrays:
        s = arrays["serial"]
        if s.size != 1 or s.dtype.kind not in "US" or s.dtype.itemsize > 256:
            raise FrameError(f"serial must be a short string, got {_describe(s)}")
        v = s.reshape(())[()]
        out["serial"] = v.decode("ascii", "replace") if isinstance(v, bytes) else str(v)
    if "frame_number" in arrays:
        n = arrays["frame_number"]
        if n.size != 1 or n.dtype.kind not in "iu" or int(n.reshape(())) < 0:
            raise FrameError(f"frame_number must be a non-negative integer, got {_describe(n)}")
        out["frame_number"] = int(n.reshape(()))
    return out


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
    if depth_mm.max() > MAX_COORDINATE:
        raise FrameError(f"depth_mm holds values beyond {MAX_COORDINATE:g} mm")
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.shape != (h, w, 3):
        raise FrameError(f"color must be uint8 of shape ({h}, {w}, 3) to match depth_mm, got {_describe(color)}")
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.floating) or not np.all(np.isfinite(K)):
        raise FrameError(f"K must be a finite float 3x3 matrix, got {_describe(K)}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[2, 0] != 0:
        raise FrameError(f"K is not an intrinsic matrix [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0: {K.tolist()}")
    if np.abs(K).max() > MAX_COORDINATE:
        raise FrameError(f"K holds values beyond {MAX_COORDINATE:g} px")
    T = np.asarray(T_base_cam)
    if T.shape != (4, 4) or not np.issubdtype(T.dtype, np.floating):
        raise FrameError(f"T_base_cam must be a float 4x4 matrix, got {_describe(T)}")
    if not is_rigid(T, tol=1e-3):
        raise FrameError("T_base_cam is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    if np.abs(T[:3, 3]).max() > MAX_COORDINATE:
        raise FrameError(f"T_base_cam's translation is beyond {MAX_COORDINATE:g} mm (1 km)")


def _describe(a: object) -> str:
    if isinstance(a, np.ndarray):
        return f"{a.dtype} of shape {a.shape}"
    return type(a).__name__
