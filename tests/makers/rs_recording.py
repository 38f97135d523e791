"""Synthetic Intel RealSense D435 recordings (``.db3``) and live software cameras, with their ground truth.

What it is for
--------------
The RealSense driver is tested through the unmodified ``rs.pipeline`` code path. This module gives it
something to play: :func:`record` renders a :class:`~drivers.world.scene.Scene` with the project's
ray-casting renderer (:class:`drivers.world.render.Renderer`) and records it through pyrealsense2's own
``software_device`` + ``rs.recorder``, so playback with
``cfg.enable_device_from_file(path, repeat_playback=False)`` behaves like a file from a real D435:
a depth sensor ("Stereo Module", Z16, ``depth_units`` and ``stereo_baseline`` options), a colour sensor
("RGB Camera", RGB8 or BGR8), per-stream intrinsics, the depth-to-colour extrinsics, and the device's
camera_info (serial, name, firmware, product line, product id). :class:`RecordingTruth` holds what was
recorded and what a correct reader must get out of it (the clean depth rendered from the colour camera
is what ``rs.align(rs.stream.color)`` should produce). :func:`make_context_device` is the same camera
live, inside an ``rs.context``, for tests of the driver's "live camera" path.
:func:`analytic_scene` is a table with cladding boards in plain view of a camera 700 mm above it.

Geometry of the synthetic D435 (:class:`SynthCamera`): the depth stream is the left imager's view
(87 deg horizontal field of view), the colour stream the RGB camera's (about 70 deg; fx = 909 px at
1280x720, as :data:`vision.camera.D435_COLOR_1280x720`). ``T_color_depth`` (pose of the depth frame in
the colour frame, mm) puts the depth camera 14.7 mm along the colour camera's +x with a rotation of
under 0.1 deg, about what a D435 reports. The colour image is rendered from ``T_base_cam`` (the
project's camera pose is the colour camera's: depth is aligned to colour), the depth image from
``T_base_cam @ T_color_depth``, each with its own intrinsics.

Distortion, honestly: the renderer is a pinhole. The colour stream says so by default: model
``inverse_brown_conrady`` with five zero coefficients, which is what a D435 reports for its colour
stream (the depth stream: ``brown_conrady``, zeros). :attr:`SynthCamera.color_dist` may be set to
non-zero coefficients; they are then recorded in the intrinsics *only* (the image is still a pinhole
image, so it does not follow them). Use that only to test that the coefficients survive recording and
playback, never for geometry.

How it follows ``docs/protocols/realsense.md`` (sections 12 and 13; pyrealsense2 2.59.1) and the pitfalls it avoids
-------------------------------------------------------------------------------------------------------------------
- A new ``rs.software_video_frame`` for every frame (re-assigning ``pixels`` on one object is a double
  free), with ``pixels`` from ``np.ascontiguousarray`` of the exact dtype and shape (the binding copies
  raw memory and ignores strides), ``bpp`` and ``stride`` set, every array checked here because the SDK
  checks nothing.
- Timestamps are epoch milliseconds (``time.time() * 1000`` at the start plus ``1000 / fps`` a frame),
  the same for depth and colour, in the ``system_time`` domain; frame numbers 1..n. (Small timestamps
  make the SDK's computed ACTUAL_FPS bogus and the sync matcher give up; the ``actual_fps`` metadata is
  also set to ``fps * 1000`` on both sensors so readers see a sane value.)
- ``depth_units`` as a read-only option (so the sensor is a ``depth_sensor`` with a depth scale) and
  ``stereo_baseline`` (without it the disparity transform is a silent no-op).
- Extrinsics in librealsense's convention: rotation column-major, translation in metres.
- The recorder is created before the sensors start; the sensors are opened and started with a callback
  sink (frames pushed into a stopped sensor are dropped silently), and every pair is pushed in
  lock-step: after each pair the sink must have seen both frames (delivery is synchronous), else
  :func:`record` raises. The file is finalised before :func:`record` returns: sensors stopped and
  closed, recorder paused (which waits for its writer thread) and deleted.
- pyrealsense2 2.58+ writes only ROS2 ``.db3`` (a ``.bag`` path raises deep in the SDK): any other
  extension is refused here with a :class:`ValueError` saying what to do. 2.59 plays ``.db3`` and ``.bag``.
- Message times in the file are the wall-clock times of injection (hundreds of pairs a second), so
  real-time playback replays that rate: play the files non-real-time. The reliable way found here is to
  switch real time off *before* the pipeline starts, on the device of the resolved config (``pipe.start``
  reuses it)::

      cfg.enable_device_from_file(str(path), repeat_playback=False)  # + enable_stream(...) as recorded
      cfg.resolve(pipe).get_device().as_playback().set_real_time(False)
      profile = pipe.start(cfg)

  ``pb.pause(); pb.set_real_time(False); pb.resume()`` straight after ``pipe.start()`` (the sequence
  first tried; ``docs/protocols/realsense.md``, section 10) races with the playback thread, which starts
  in real time: on 848x480 recordings of this module it lost the first frames (up to 8) or mismatched
  the first pair in 17 of 100 runs. With real time off before the start, no run of 1,000 lost a later
  frame or mismatched a pair; what remains is a rarer race in the pipeline itself: 5 of the 1,000 lost
  the first frameset (probably its syncer releasing the first depth and colour frames singly: the
  pipeline publishes only complete sets).
  Readers must tolerate a missing first frameset (the file does hold it: a second playback delivers it).
- A software device added to an ``rs.context`` vanishes from ``query_devices()`` at once (the context
  keeps only a weak pointer): :func:`make_context_device` holds the device list handed to the
  devices-changed callback, which keeps it alive for ``rs.pipeline(ctx)``.
- pyrealsense2 is imported inside the functions that need it: this module imports without it.

What a reader gets back
-----------------------
Depth and colour bit-exact, frame numbers and timestamps as recorded, intrinsics (float32), extrinsics,
a depth scale of 0.0010000000474974513 (the float32 of 0.001). ``rs.align(rs.stream.color)`` writes
the *depth camera's* z into the colour pixels (librealsense does not re-express it), which differs from
:attr:`RecordingTruth.depth_mm_in_color` (the colour camera's z) by a fraction of a millimetre with the
default extrinsics (measured on :func:`analytic_scene`: every pixel more than 3 px from a depth edge within
1 mm, rounding to whole millimetres included). Its splatting leaves pixels along depth edges off by up to
the step height (about 2,300 pixels, 0.6 %, of the box scene at 848x480).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.world.render import CleanView, DepthNoise, Renderer
from drivers.world.scene import Box, Scene, material_color
from vision.camera import D435_COLOR_1280x720, intrinsics
from vision.poses import is_rigid, pose_from_xyzrpy

#: Horizontal field of view of the D435 depth imager, degrees.
DEPTH_HFOV_DEG = 87.0
#: Sizes (length, width, thickness, mm) of the materials in ``recipes/materials.yaml`` the analytic scene uses.
MATERIAL_SIZES = {"cladding_long": (300.0, 100.0, 20.0), "cladding_short": (200.0, 100.0, 20.0)}
#: The colour formats :func:`record` and :func:`make_context_device` can stream.
COLOR_FORMATS = ("rgb8", "bgr8")
#: The scenes :func:`analytic_scene` knows.
SCENE_KINDS = ("boxes", "plane")

_PIP = "pip install pyrealsense2==2.59.1.11053"


def _default_T_color_depth() -> np.ndarray:
    # depth imager 14.7 mm along the colour camera's +x (librealsense: depth->colour t = (+0.0147, ...) m),
    # a fraction of a millimetre off axis, rotated by under 0.1 deg, like a factory-calibrated D435
    return pose_from_xyzrpy([14.7, 0.1, 0.2, 0.03, -0.06, 0.05])


@dataclass(eq=False)
class SynthCamera:
    """The stream layout of the synthetic D435: both streams at ``width`` x ``height`` and ``fps``.

    Focal lengths and principal points left as ``None`` are filled in from the width: the depth imager's
    87 deg horizontal field of view (fx = 446.8 px at 848, 674.5 px at 1280), the colour camera's
    fx = 909 px at 1280x720 scaled to the width (602.2 px at 848), and principal points a few pixels off
    the image centre as on a real unit (pixel centres at integer coordinates, as in librealsense).
    Focal lengths scale with the width: right for the D435's 16:9 modes (848x480, 1280x720), not for 4:3.

    ``color_dist``: five coefficients of the colour stream's ``inverse_brown_conrady`` model. Keep the
    default zeros for anything geometric: the rendered image is a pinhole image whatever they say (see
    the module docstring). ``T_color_depth``: pose of the depth frame in the colour frame, 4x4, mm.
    ``stereo_baseline_mm``: the value of the depth sensor's ``stereo_baseline`` option.
    """

    width: int = 848
    height: int = 480
    fps: int = 30
    depth_fx: float | None = None
    depth_fy: float | None = None
    depth_ppx: float | None = None
    depth_ppy: float | None = None
    color_fx: float | None = None
    color_fy: float | None = None
    color_ppx: float | None = None
    color_ppy: float | None = None
    color_dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    T_color_depth: np.ndarray = field(default_factory=_default_T_color_depth)
    serial: str = "838212070000"
    firmware: str = "5.16.0.1"
    name: str = "Intel RealSense D435 (synthetic)"
    product_line: str = "D400"
    product_id: str = "0B07"
    depth_units_m: float = 0.001
    stereo_baseline_mm: float = 50.0

    def __post_init__(self) -> None:
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 2 or self.height < 2:
            raise ValueError(f"SynthCamera: width and height must be integers >= 2, got {self.width}x{self.height}")
        if int(self.fps) != self.fps or self.fps <= 0:
            raise ValueError(f"SynthCamera: fps must be a positive integer, got {self.fps!r}")
        self.width, self.height, self.fps = int(self.width), int(self.height), int(self.fps)
        s = self.width / 1280.0
        if self.depth_fx is None:
            self.depth_fx = self.width / 2.0 / math.tan(math.radians(DEPTH_HFOV_DEG / 2.0))
        if self.depth_fy is None:
            self.depth_fy = self.depth_fx
        if self.depth_ppx is None:
            self.depth_ppx = (self.width - 1) / 2.0 - 2.3 * s
        if self.depth_ppy is None:
            self.depth_ppy = (self.height - 1) / 2.0 - 1.6 * s
        if self.color_fx is None:
            self.color_fx = D435_COLOR_1280x720["fx"] * s
        if self.color_fy is None:
            self.color_fy = self.color_fx
        if self.color_ppx is None:
            self.color_ppx = (self.width - 1) / 2.0 + 3.9 * s
        if self.color_ppy is None:
            self.color_ppy = (self.height - 1) / 2.0 + 5.6 * s
        for name in ("depth_fx", "depth_fy", "color_fx", "color_fy"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"SynthCamera: {name} must be > 0, got {getattr(self, name)!r}")
        self.color_dist = tuple(float(c) for c in self.color_dist)
        if len(self.color_dist) != 5 or not all(math.isfinite(c) for c in self.color_dist):
            raise ValueError(f"SynthCamera: color_dist must be 5 finite numbers, got {self.color_dist!r}")
        self.T_color_depth = np.asarray(self.T_color_depth, dtype=float)
        if self.T_color_depth.shape != (4, 4) or not is_rigid(self.T_color_depth):
            raise ValueError("SynthCamera: T_color_depth must be a rigid 4x4 transform (mm)")
        if not self.depth_units_m > 0 or not self.stereo_baseline_mm > 0:
            raise ValueError("SynthCamera: depth_units_m and stereo_baseline_mm must be > 0")

    @property
    def K_depth(self) -> np.ndarray:
        """3x3 intrinsics of the depth stream, pixels."""
        return intrinsics(self.depth_fx, self.depth_fy, self.depth_ppx, self.depth_ppy)

    @property
    def K_color(self) -> np.ndarray:
        """3x3 intrinsics of the colour stream, pixels."""
        return intrinsics(self.color_fx, self.color_fy, self.color_ppx, self.color_ppy)

    @property
    def depth_unit_mm(self) -> float:
        return self.depth_units_m * 1000.0


@dataclass(eq=False)
class RecordingTruth:
    """What :func:`record` wrote and what a correct reader gets out of it.

    Attributes
    ----------
    path:
        The ``.db3`` file (``None`` from :func:`render_truth`, which records nothing).
    n_frames:
        Number of depth+colour pairs recorded, frame numbers 1..n_frames on both streams.
    camera:
        The stream layout.
    T_base_cam:
        float (4, 4), pose of the colour camera in the base frame, mm (the project's ``T_base_cam``).
    K_color, K_depth:
        float (3, 3), the intrinsics recorded for the colour and the depth stream.
    depth_mm_in_color:
        float32 (H, W), clean depth (mm, along the colour camera's z, 0 = no surface) rendered from the
        colour camera: what depth aligned to colour should be.
    depth_mm_in_depth:
        float32 (H, W), clean depth rendered from the depth camera (mm, unquantised).
    depth_z16:
        uint16 (H, W), ``depth_mm_in_depth`` in depth units: the Z16 image recorded in every frame
        (without noise; with ``noise_seed`` the frames are noisy draws around it).
    color:
        uint8 (H, W, 3), RGB: the colour image recorded in every frame (without noise), whatever the
        stream's channel order (a ``bgr8`` stream holds ``color[..., ::-1]``).
    object_id_in_color, object_id_in_depth:
        int16 (H, W), which object each pixel sees (box index, ``render.TABLE_ID`` or ``render.NO_HIT``).
    color_format:
        ``"rgb8"`` or ``"bgr8"``.
    timestamps_ms:
        float64 (n_frames,), the timestamp of each pair (epoch ms, both streams).
    noise_seed:
        ``None`` for identical noise-free frames; else the seed of the per-frame noise.
    """

    path: Path | None
    n_frames: int
    camera: SynthCamera
    T_base_cam: np.ndarray
    K_color: np.ndarray
    K_depth: np.ndarray
    depth_mm_in_color: np.ndarray
    depth_mm_in_depth: np.ndarray
    depth_z16: np.ndarray
    color: np.ndarray
    object_id_in_color: np.ndarray
    object_id_in_depth: np.ndarray
    color_format: str = "rgb8"
    timestamps_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise_seed: int | None = None

    @property
    def T_base_depth(self) -> np.ndarray:
        """Pose of the depth camera in the base frame, mm."""
        return self.T_base_cam @ self.camera.T_color_depth

    @property
    def frame_numbers(self) -> np.ndarray:
        return np.arange(1, self.n_frames + 1)


# -- scenes ------------------------------------------------------------------------------------------


def overview_pose(height_mm: float = 700.0) -> np.ndarray:
    """The colour camera looking straight down from ``height_mm`` above the base origin (image x = base x)."""
    return pose_from_xyzrpy([0.0, 0.0, height_mm, 180.0, 0.0, 0.0])


def analytic_scene(kind: str = "boxes") -> Scene:
    """A scene with known geometry for a camera at :func:`overview_pose` (700 mm).

    ``"boxes"``: the table plane z = 0 and three cladding boards (sizes of ``recipes/materials.yaml``,
    lying on the table, 60 mm and more apart, 90 mm and more inside the colour view at 16:9 sizes).
    ``"plane"``: the table only. The ground truth of the boxes is ``scene.boxes`` (sizes, poses).
    """
    if kind not in SCENE_KINDS:
        raise ValueError(f"analytic_scene: unknown kind {kind!r} (known: {', '.join(SCENE_KINDS)})")
    boxes = []
    if kind == "boxes":
        layout = [  # material, x, y, yaw (deg): bottom-face centre on the table
            ("cladding_long", -180.0, 90.0, 0.0),
            ("cladding_short", 170.0, -80.0, 30.0),
            ("cladding_short", -150.0, -100.0, -15.0),
        ]
        for i, (material, x, y, yaw) in enumerate(layout):
            boxes.append(
                Box(
                    size=MATERIAL_SIZES[material],
                    T_base_box=pose_from_xyzrpy([x, y, 0.0, 0.0, 0.0, yaw]),
                    color=material_color(material),
                    material=material,
                    name=f"{material}_{i}",
                )
            )
    return Scene(boxes=boxes, table_z=0.0, materials=dict(MATERIAL_SIZES))


# -- rendering ---------------------------------------------------------------------------------------


def to_z16(depth_mm: np.ndarray, depth_units_m: float = 0.001) -> np.ndarray:
    """Depth in mm (0 = none) to a Z16 image in depth units; depths beyond the Z16 range become 0."""
    z = np.rint(np.asarray(depth_mm, dtype=np.float64) / (depth_units_m * 1000.0))
    z[~np.isfinite(z) | (z < 0) | (z > 65535)] = 0
    return np.ascontiguousarray(z.astype(np.uint16))


def _render(scene: Scene, T_base_cam: np.ndarray, camera: SynthCamera):
    """The two clean views and the truth (not yet recorded) of a scene seen by ``camera``."""
    T_base_cam = np.asarray(T_base_cam, dtype=float)
    if T_base_cam.shape != (4, 4) or not is_rigid(T_base_cam, tol=1e-6):
        raise ValueError("T_base_cam must be a rigid 4x4 transform (mm)")
    renderer = Renderer(scene)
    w, h = camera.width, camera.height
    cview = renderer.render_clean(T_base_cam, camera.K_color, w, h)
    # the depth image needs no antialiased colour
    dview = renderer.render_clean(T_base_cam @ camera.T_color_depth, camera.K_depth, w, h, supersample=1)
    color = renderer.apply_noise(cview, DepthNoise.none()).frame.color  # rounded, saturated RGB
    truth = RecordingTruth(
        path=None,
        n_frames=0,
        camera=camera,
        T_base_cam=T_base_cam.copy(),
        K_color=camera.K_color,
        K_depth=camera.K_depth,
        depth_mm_in_color=cview.depth_mm,
        depth_mm_in_depth=dview.depth_mm,
        depth_z16=to_z16(dview.depth_mm, camera.depth_units_m),
        color=np.ascontiguousarray(color),
        object_id_in_color=cview.object_id,
        object_id_in_depth=dview.object_id,
    )
    return truth, renderer, cview, dview


def render_truth(scene: Scene, T_base_cam: np.ndarray, camera: SynthCamera | None = None) -> RecordingTruth:
    """The images and truth :func:`record` would record, without recording (``path`` None, 0 frames).

    Handy for pushing into a :func:`make_context_device` camera: ``live.push(t.depth_z16, t.color)``.
    """
    return _render(scene, T_base_cam, camera or SynthCamera())[0]


def _noisy_frames(renderer: Renderer, cview: CleanView, dview: CleanView, camera: SynthCamera, seed: int, n: int):
    """Per-frame noisy (depth_z16, rgb) pairs: the renderer's D435 depth noise, colour blur and grain."""
    base = DepthNoise()
    depth_noise = dataclasses.replace(base, color_sigma=0.0, optical_blur_px=0.0, depth_unit_mm=camera.depth_unit_mm)
    color_noise = dataclasses.replace(
        DepthNoise.none(), color_sigma=base.color_sigma, optical_blur_px=base.optical_blur_px
    )
    seeds = np.random.SeedSequence(seed).generate_state(2 * n)
    for k in range(n):
        depth = renderer.apply_noise(dview, depth_noise, seed=int(seeds[2 * k])).frame.depth_mm
        color = renderer.apply_noise(cview, color_noise, seed=int(seeds[2 * k + 1])).frame.color
        yield to_z16(depth, camera.depth_units_m), color


# -- the software device -----------------------------------------------------------------------------


def _import_rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # pragma: no cover - the project pins it
        raise ImportError(f"synthetic RealSense recordings need pyrealsense2 ({_PIP})") from exc
    version = getattr(rs, "__version__", "")
    try:
        major_minor = tuple(int(p) for p in version.split(".")[:2])
    except ValueError:
        major_minor = ()
    if major_minor and major_minor < (2, 58):
        raise RuntimeError(
            f"pyrealsense2 {version} records ROS1 .bag whatever the file name; "
            f"this module writes .db3 with 2.58+ ({_PIP})"
        )
    return rs


def _check_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".db3":
        raise ValueError(
            f"{path}: synthetic RealSense recordings are ROS2 .db3 files (pyrealsense2 2.58+ writes nothing "
            f"else), got {path.suffix or 'no extension'!r}; name the file *.db3 (2.59 plays .db3 and .bag; "
            f"to get a .bag, record with pyrealsense2 2.57.7 or convert a real camera's file)"
        )
    return path


def _check_images(camera: SynthCamera, depth_z16: np.ndarray, color: np.ndarray) -> None:
    h, w = camera.height, camera.width
    if not isinstance(depth_z16, np.ndarray) or depth_z16.dtype != np.uint16 or depth_z16.shape != (h, w):
        got = f"{depth_z16.dtype} {depth_z16.shape}" if isinstance(depth_z16, np.ndarray) else type(depth_z16).__name__
        raise ValueError(f"depth must be uint16 of shape ({h}, {w}) in depth units, got {got}")
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.shape != (h, w, 3):
        got = f"{color.dtype} {color.shape}" if isinstance(color, np.ndarray) else type(color).__name__
        raise ValueError(f"color must be uint8 RGB of shape ({h}, {w}, 3), got {got}")


class _SoftwareD435:
    """A ``software_device`` laid out like a D435: a depth and a colour sensor, one profile each."""

    def __init__(self, rs: Any, camera: SynthCamera, color_format: str) -> None:
        if color_format not in COLOR_FORMATS:
            raise ValueError(f"color_format must be one of {', '.join(COLOR_FORMATS)}, got {color_format!r}")
        self.rs, self.camera, self.color_format = rs, camera, color_format
        c = camera
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, c.name)
        dev.register_info(rs.camera_info.serial_number, c.serial)
        dev.register_info(rs.camera_info.firmware_version, c.firmware)
        dev.register_info(rs.camera_info.product_line, c.product_line)
        dev.register_info(rs.camera_info.product_id, c.product_id)
        dev.create_matcher(rs.matchers.default)  # timestamp matcher (what dlr_c falls back to without IR)
        depth_sensor = dev.add_sensor("Stereo Module")
        depth_sensor.add_read_only_option(rs.option.depth_units, float(c.depth_units_m))
        depth_sensor.add_read_only_option(rs.option.stereo_baseline, float(c.stereo_baseline_mm))
        color_sensor = dev.add_sensor("RGB Camera")

        def stream(kind, uid: int, bpp: int, fmt, K: np.ndarray, model, coeffs):
            intr = rs.intrinsics()
            intr.width, intr.height = c.width, c.height
            intr.fx, intr.fy, intr.ppx, intr.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
            intr.model = model
            intr.coeffs = [float(v) for v in coeffs]
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid  # uid unique per stream
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = c.width, c.height, c.fps, bpp, fmt
            vs.intrinsics = intr
            return vs

        dvs = stream(rs.stream.depth, 0, 2, rs.format.z16, c.K_depth, rs.distortion.brown_conrady, [0.0] * 5)
        fmt = rs.format.rgb8 if color_format == "rgb8" else rs.format.bgr8
        cvs = stream(rs.stream.color, 1, 3, fmt, c.K_color, rs.distortion.inverse_brown_conrady, c.color_dist)
        self.depth_profile = depth_sensor.add_video_stream(dvs, True).as_video_stream_profile()
        self.color_profile = color_sensor.add_video_stream(cvs, True).as_video_stream_profile()
        extr = rs.extrinsics()
        extr.rotation = [float(v) for v in c.T_color_depth[:3, :3].ravel(order="F")]  # column-major
        extr.translation = [float(v) / 1000.0 for v in c.T_color_depth[:3, 3]]  # metres
        self.depth_profile.register_extrinsics_to(self.color_profile, extr)
        for sensor in (depth_sensor, color_sensor):
            sensor.set_metadata(rs.frame_metadata_value.actual_fps, int(c.fps * 1000))
        self.device, self.depth_sensor, self.color_sensor = dev, depth_sensor, color_sensor
        self.frame_number = 0
        self._t0_ms: float | None = None

    def inject(self, depth_z16: np.ndarray, color_rgb: np.ndarray) -> tuple[int, float]:
        """Push one depth+colour pair with the next frame number and timestamp; returns both."""
        rs, c = self.rs, self.camera
        _check_images(c, depth_z16, color_rgb)
        if self._t0_ms is None:
            self._t0_ms = time.time() * 1000.0
        self.frame_number += 1
        timestamp = self._t0_ms + (self.frame_number - 1) * 1000.0 / c.fps
        color = color_rgb if self.color_format == "rgb8" else color_rgb[..., ::-1]
        for sensor, profile, image, bpp in (
            (self.depth_sensor, self.depth_profile, depth_z16, 2),
            (self.color_sensor, self.color_profile, color, 3),
        ):
            f = rs.software_video_frame()  # a new one every frame: reassigning pixels double-frees
            f.pixels = np.ascontiguousarray(image)  # copied raw, strides ignored
            f.bpp, f.stride = bpp, c.width * bpp
            f.timestamp = timestamp
            f.domain = rs.timestamp_domain.system_time
            f.frame_number = self.frame_number
            f.profile = profile
            sensor.on_video_frame(f)
        return self.frame_number, timestamp


# -- recording ---------------------------------------------------------------------------------------


def record(
    path: str | Path,
    scene: Scene,
    T_base_cam: np.ndarray,
    n_frames: int = 30,
    camera: SynthCamera | None = None,
    *,
    color_format: str = "rgb8",
    compress: bool = True,
    noise_seed: int | None = None,
) -> RecordingTruth:
    """Record ``n_frames`` depth+colour pairs of ``scene`` seen from ``T_base_cam`` into a ``.db3`` file.

    ``T_base_cam`` is the colour camera's pose (4x4, mm, OpenCV camera frame); the depth image is
    rendered from ``T_base_cam @ camera.T_color_depth``. Without ``noise_seed`` every frame holds the
    same noise-free images (``truth.depth_z16``, ``truth.color``); with it, each frame gets its own draw
    of the renderer's D435 noise (:class:`~drivers.world.render.DepthNoise`: depth noise, stereo shadow,
    edge dropouts and flying pixels, 1 % holes; colour blur and grain), reproducibly from the seed.
    ``compress`` is the recorder's lossless zstd compression. An existing file at ``path`` is replaced.
    The file is complete and closed when this returns.

    Raises ``ValueError`` for a path not ending in ``.db3``, a bad format or frame count.
    """
    path = _check_path(path)
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    if color_format not in COLOR_FORMATS:
        raise ValueError(f"color_format must be one of {', '.join(COLOR_FORMATS)}, got {color_format!r}")
    rs = _import_rs()
    camera = camera or SynthCamera()
    truth, renderer, cview, dview = _render(scene, T_base_cam, camera)
    if noise_seed is None:
        frames = ((truth.depth_z16, truth.color) for _ in range(n_frames))
    else:
        frames = _noisy_frames(renderer, cview, dview, camera, int(noise_seed), int(n_frames))

    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    synth = _SoftwareD435(rs, camera, color_format)
    delivered = [0]

    def sink(frame) -> None:  # runs synchronously in on_video_frame; keeps no frame
        delivered[0] += 1

    recorder = rs.recorder(str(path), synth.device, bool(compress))  # before the sensors start
    timestamps = []
    started = []
    try:
        for sensor, profile in ((synth.depth_sensor, synth.depth_profile), (synth.color_sensor, synth.color_profile)):
            sensor.open(profile)
            sensor.start(sink)
            started.append(sensor)
        for depth_z16, color in frames:
            number, timestamp = synth.inject(depth_z16, color)
            timestamps.append(timestamp)
            if delivered[0] != 2 * number:
                raise RuntimeError(
                    f"{path}: the software sensors delivered {delivered[0]} frames after pair {number} "
                    f"(expected {2 * number}); the recording would be incomplete"
                )
    finally:
        for sensor in started:
            sensor.stop()
            sensor.close()
        recorder.pause()  # queued behind the frames; waits for the writer thread
        del recorder  # the file is finalised when the recorder is destroyed
    del synth
    if not path.is_file() or path.stat().st_size == 0:
        raise RuntimeError(f"{path}: the recorder left no file")
    return dataclasses.replace(
        truth,
        path=path,
        n_frames=int(n_frames),
        color_format=color_format,
        timestamps_ms=np.asarray(timestamps, dtype=np.float64),
        noise_seed=None if noise_seed is None else int(noise_seed),
    )


# -- a live camera -----------------------------------------------------------------------------------


class LiveDevice:
    """A live synthetic D435 inside an ``rs.context``: stream it with ``rs.pipeline(live.ctx)``.

    ``cfg.enable_device(live.serial)`` and ``enable_stream`` with the camera's size and formats resolve
    to it. :meth:`push` injects one pair (frame numbers 1, 2, ...; epoch-ms timestamps one frame period
    apart); frames pushed while the pipeline is not started are dropped silently, as by the SDK. Push
    from one thread, in lock-step with the reader (push, then ``wait_for_frames``): a syncer left
    unread keeps at most 16 framesets. Stop the pipeline before :meth:`close`.

    Attributes: ``ctx``, ``device`` (the ``rs.software_device``), ``depth_sensor``, ``color_sensor``,
    ``depth_profile``, ``color_profile``, ``keep_alive`` (the device lists that keep the device in the
    context), ``camera``, ``color_format``.
    """

    def __init__(self, camera: SynthCamera | None = None, color_format: str = "rgb8") -> None:
        rs = _import_rs()
        self.camera = camera or SynthCamera()
        self.color_format = color_format
        self._synth = _SoftwareD435(rs, self.camera, color_format)
        self.device = self._synth.device
        self.depth_sensor, self.color_sensor = self._synth.depth_sensor, self._synth.color_sensor
        self.depth_profile, self.color_profile = self._synth.depth_profile, self._synth.color_profile
        self.ctx = rs.context()
        # WORKAROUND (2.57.7, 2.59.1): add_to() leaves the context only a weak_ptr to the device's info,
        # so the device disappears at once; the device list handed to this callback keeps it alive.
        self.keep_alive: list = []
        self.ctx.set_devices_changed_callback(lambda event: self.keep_alive.append(event.get_new_devices()))
        self.device.add_to(self.ctx)
        serials = [d.get_info(rs.camera_info.serial_number) for d in self.ctx.query_devices()]
        if self.camera.serial not in serials:
            raise RuntimeError(f"the software device {self.camera.serial} did not stay in the context ({serials})")

    @property
    def serial(self) -> str:
        return self.camera.serial

    @property
    def frame_number(self) -> int:
        """The number of the last pair pushed (0 before the first)."""
        return self._synth.frame_number

    def push(self, depth_z16: np.ndarray, color: np.ndarray) -> int:
        """Inject one pair: Z16 depth (uint16 (H, W), depth units) and RGB colour (uint8 (H, W, 3)).

        The colour is given as RGB whatever the stream format (a ``bgr8`` stream gets it reversed).
        Returns the frame number given to both frames.
        """
        if self._synth is None:
            raise RuntimeError(f"the synthetic camera {self.serial} is closed")
        return self._synth.inject(depth_z16, color)[0]

    def close(self) -> None:
        """Drop the device from this object (the pipeline using it must be stopped first)."""
        self.keep_alive.clear()
        self.depth_sensor = self.color_sensor = self.depth_profile = self.color_profile = None
        self.device = self._synth = None

    def __enter__(self) -> LiveDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_context_device(camera: SynthCamera | None = None, *, color_format: str = "rgb8") -> LiveDevice:
    """A live synthetic D435 in its own ``rs.context``, kept there by the keep-alive workaround."""
    return LiveDevice(camera, color_format)
