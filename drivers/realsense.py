"""The Intel RealSense D435 behind the :class:`~drivers.protocols.Camera` protocol (``pyrealsense2`` 2.59).

One code path for every source (``docs/protocols/realsense.md``, section 2): a live camera (by serial,
or the only one attached), or a recording played back. Only the ``rs.config`` differs; everything
from ``pipeline.start(config)`` on is the same code: the active profile, depth scale and colour
intrinsics, the optional post-processing filters, ``rs.align`` of depth to colour, the frame loop and
shutdown.

- **Recordings** play deterministically: ``enable_device_from_file(path, repeat_playback=False)``, and
  real time switched off on the device the config resolves to, *before* ``pipeline.start`` (it reuses
  that device), so every frame is delivered, paced by the reader. Measured here over 1000 playbacks,
  this never lost or mismatched a frame after the first; 5 lost the very first frameset (the
  pipeline's syncer releases the first depth and colour frames singly; section 10). The
  ``pause(); set_real_time(False); resume()`` after ``start`` lost up to 8 leading frames in 17 of 100
  playbacks at 848x480. The end of the file raises :class:`EndOfRecording`
  (:meth:`RealSenseCamera.frames` just stops there).
- **Live cameras** get their streams, depth units and a warm-up of ``warmup_frames`` frames so
  auto-exposure settles; a frame that does not come within ``timeout_ms`` is ``DriverTimeout``.
- **Frames**: depth in mm aligned to colour (float32, 0 = no data), colour RGB, ``K`` and the
  distortion coefficients of the colour stream, timestamp (s), frame number and serial; ``T_base_cam``
  stays identity (the caller knows the pose). A frame with no valid depth raises ``NoValidDepth``.
- Filters, in librealsense's recommended order, each optional: decimation, spatial, temporal (in the
  disparity domain when the depth sensor has a stereo baseline), hole filling; then align.

pyrealsense2 is imported lazily (in :meth:`RealSenseCamera.connect` and the module functions); it needs
Debian's ``libusb-1.0-0``.

:class:`RecordingWriter` writes any frames (a run's captures, from any camera) as a ``.db3``
recording that this driver plays back: a software device with the frames' colour intrinsics, depth
already aligned to colour.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import ConnectionLost, DeviceError, DriverError, DriverTimeout
from vision.camera import intrinsics
from vision.errors import NoValidDepth
from vision.frame import Frame


class EndOfRecording(DriverError):
    """A recording has no more frames."""


@dataclass
class DepthFilters:
    """Post-processing of depth before it is aligned to colour; ``None`` / ``False`` leaves a filter out."""

    decimation: int | None = None  # magnitude 2..8
    spatial: bool = False
    temporal: bool = False
    hole_filling: int | None = None  # 0 fill from left, 1 farthest from around, 2 nearest from around

    def any(self) -> bool:
        return bool(self.decimation or self.spatial or self.temporal or self.hole_filling is not None)


@dataclass
class StreamSettings:
    """Streams to ask for. ``width``, ``height``, ``fps`` of ``None``: a recording's own (live: 1280x720 at 30)."""

    width: int | None = 1280
    height: int | None = 720
    fps: int | None = 30
    depth_units_m: float = 0.001
    filters: DepthFilters = field(default_factory=DepthFilters)
    warmup_frames: int = 30
    timeout_ms: int = 2000


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # pragma: no cover - the dependency is pinned
        raise DriverError(
            f"pyrealsense2 cannot be imported ({exc}); it needs Debian's libusb-1.0-0 (apt-get install libusb-1.0-0)",
            "realsense",
        ) from exc
    return rs


def _info(dev, key) -> str:
    return dev.get_info(key) if dev.supports(key) else ""


def describe_device(dev) -> dict[str, Any]:
    """Serial, name, firmware, USB type and the video stream profiles of a device (live or playback)."""
    rs = _rs()
    profiles = []
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.is_video_stream_profile():
                v = p.as_video_stream_profile()
                profiles.append(
                    {
                        "stream": str(p.stream_type()).split(".")[-1],
                        "format": str(p.format()).split(".")[-1],
                        "width": v.width(),
                        "height": v.height(),
                        "fps": p.fps(),
                    }
                )
    return {
        "serial": _info(dev, rs.camera_info.serial_number),
        "name": _info(dev, rs.camera_info.name),
        "firmware": _info(dev, rs.camera_info.firmware_version),
        "usb": _info(dev, rs.camera_info.usb_type_descriptor),
        "profiles": profiles,
    }


def list_cameras(context=None) -> list[dict[str, Any]]:
    """The cameras attached (``describe_device`` of each)."""
    rs = _rs()
    ctx = context or rs.context()
    return [describe_device(d) for d in ctx.query_devices()]


def recording_streams(path: str | Path) -> list[dict[str, Any]]:
    """The video streams in a recording, as :func:`describe_device` lists them; a file pyrealsense2 cannot
    read as a recording raises :class:`~drivers.errors.DeviceError`."""
    rs = _rs()
    _check_recording(path)
    try:
        dev = rs.context().load_device(str(path))
        try:
            return describe_device(dev)["profiles"]
        finally:
            del dev
    except RuntimeError as exc:  # SQLite error (26), "Key not found: encoding", a bad version line...
        raise _unreadable(path, exc) from exc


#: The ROS 2 message types of images: a ``.db3`` recording holds at least one such topic.
_IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")


def _check_recording(path: str | Path) -> None:
    """Refuse a ``.db3`` that is not a recording before pyrealsense2 sees it: an SQLite file without the
    ``topics`` table or without an image topic (pyrealsense2 2.59 waits forever on some such files)."""
    if Path(path).suffix != ".db3":
        return
    import sqlite3
    from urllib.parse import quote

    try:
        con = sqlite3.connect(f"file:{quote(str(Path(path).resolve()))}?mode=ro", uri=True)
        try:
            types = {row[0] for row in con.execute("SELECT type FROM topics")}
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise _unreadable(path, exc) from exc
    if not types & set(_IMAGE_TYPES):
        raise DeviceError(
            f"{path} is not a readable RealSense recording (.db3 or .bag): it holds no images", "realsense"
        )


def _unreadable(path: str | Path, exc: BaseException) -> DeviceError:
    """The error of a file pyrealsense2 cannot play: what the SDK said, shortened (it names no content)."""
    said = " ".join(str(exc).split())
    said = said if len(said) <= 160 else said[:157] + "..."
    return DeviceError(f"{path} is not a readable RealSense recording (.db3 or .bag): {said}", "realsense")


def _streams_text(profiles: list[dict[str, Any]]) -> str:
    seen = sorted({f"{p['stream']} {p['width']}x{p['height']} {p['format']} {p['fps']} fps" for p in profiles})
    return ", ".join(seen) or "none"


class RealSenseCamera:
    """A D435: live (``serial``, or the only one attached) or a recording (``recording``).

    ``context`` is the ``rs.context`` to find live cameras in (a software device's context in tests).

    The :class:`~drivers.protocols.Camera` attributes: ``K`` (the colour stream's 3x3 intrinsics, px),
    ``width`` and ``height`` (px, the colour stream's, which the aligned depth has too) are read from the
    device by :meth:`connect`: before it they are ``None`` (the settings only *ask* for a size, and a
    recording has its own). ``serial`` is the one asked for, or ``""`` for "the only camera" or a recording
    until connected. They stay as they were after :meth:`close`.
    """

    def __init__(
        self,
        serial: str | None = None,
        *,
        recording: str | Path | None = None,
        settings: StreamSettings | None = None,
        context=None,
        name: str | None = None,
    ) -> None:
        if serial and recording:
            raise ValueError("give a serial or a recording, not both")
        self.requested_serial = serial
        self.recording = Path(recording) if recording is not None else None
        self.settings = settings or StreamSettings()
        self.serial = serial or ""
        self.name = name or (f"recording {self.recording}" if self.recording else f"realsense:{serial or 'any'}")
        self._context = context
        self._pipe = None
        self._align = None
        self._filters: list = []
        self._depth_scale_mm = 1.0
        self._K: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        self._dist: np.ndarray | None = None
        self._dist_model = ""
        self._closed = False
        self.frames_delivered = 0
        self.info: dict[str, Any] = {}

    @property
    def K(self) -> np.ndarray | None:
        """The colour stream's intrinsics (3x3, px) once connected; ``None`` before."""
        return None if self._K is None else self._K.copy()

    @property
    def width(self) -> int | None:
        """The colour stream's width (px) once connected; ``None`` before."""
        return None if self._size is None else self._size[0]

    @property
    def height(self) -> int | None:
        """The colour stream's height (px) once connected; ``None`` before."""
        return None if self._size is None else self._size[1]

    # -- lifecycle -------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._closed:
            raise ConnectionLost("connect() after close(): make a new driver", self.name)
        rs = _rs()
        s = self.settings
        ctx = self._context or rs.context()
        cfg = rs.config()
        if self.recording is not None:
            if not self.recording.is_file():
                raise ConnectionLost(f"recording {self.recording} does not exist", self.name)
            _check_recording(self.recording)
            try:
                cfg.enable_device_from_file(str(self.recording), repeat_playback=False)
            except RuntimeError as exc:
                raise _unreadable(self.recording, exc) from exc
        else:
            devices = list(ctx.query_devices())
            if not devices:
                raise ConnectionLost(
                    "no RealSense camera attached (check the USB 3 cable; `cell camera info` lists cameras)", self.name
                )
            attached = [_info(d, rs.camera_info.serial_number) for d in devices]
            if self.requested_serial is None:
                if len(attached) > 1:
                    raise ConnectionLost(
                        f"{len(attached)} cameras attached ({', '.join(attached)}): give a serial", self.name
                    )
                self.serial = attached[0]
            elif self.requested_serial not in attached:
                raise ConnectionLost(
                    f"no camera with serial {self.requested_serial}; attached: {', '.join(attached)}", self.name
                )
            cfg.enable_device(self.serial)
        fps = s.fps or (0 if self.recording is not None else 30)
        for stream, fmt in ((rs.stream.depth, rs.format.z16), (rs.stream.color, rs.format.rgb8)):
            if s.width is None or s.height is None:
                if self.recording is None:
                    cfg.enable_stream(stream, 1280, 720, fmt, fps)
                else:
                    cfg.enable_stream(stream, fmt, fps)  # the size recorded
            else:
                cfg.enable_stream(stream, s.width, s.height, fmt, fps)
        pipe = rs.pipeline(ctx)
        try:
            if self.recording is not None:
                # non-real-time on the resolved device, before start: every frame delivered, paced by the reader
                cfg.resolve(pipe).get_device().as_playback().set_real_time(False)
            profile = pipe.start(cfg)
        except RuntimeError as exc:
            if self.recording is not None:
                have = _streams_text(recording_streams(self.recording))
                size = f"{s.width}x{s.height}" if s.width and s.height else "of any size"
                raise DriverError(
                    f"the recording does not have the streams asked for (depth z16 and colour rgb8 {size}"
                    f"{f' at {s.fps} fps' if s.fps else ''}): it has {have}",
                    self.name,
                ) from exc
            raise ConnectionLost(f"cannot start the camera's streams ({exc})", self.name) from exc
        self._pipe = pipe
        try:
            self._configure(rs, profile)
        except RuntimeError as exc:
            self._stop()
            if self.recording is not None:
                raise _unreadable(self.recording, exc) from exc
            raise
        except BaseException:
            self._stop()
            raise

    def _configure(self, rs, profile) -> None:
        dev = profile.get_device()
        self.info = describe_device(dev)
        self.serial = self.info["serial"] or self.serial
        depth_sensor = dev.first_depth_sensor()
        if self.recording is None and depth_sensor.supports(rs.option.depth_units):
            try:
                depth_sensor.set_option(rs.option.depth_units, self.settings.depth_units_m)
            except RuntimeError:
                pass  # read-only on this device: its units are used as they are
        self._depth_scale_mm = depth_sensor.get_depth_scale() * 1000.0
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        intr = color.get_intrinsics()
        self._K = intrinsics(intr.fx, intr.fy, intr.ppx, intr.ppy)
        self._size = (int(intr.width), int(intr.height))
        self._dist = np.asarray(intr.coeffs, float)
        self._dist_model = str(intr.model).split(".")[-1]
        self._align = rs.align(rs.stream.color)
        self._filters = self._make_filters(rs, depth_sensor)
        if self.recording is None:
            for _ in range(self.settings.warmup_frames):
                self._wait()

    def _make_filters(self, rs, depth_sensor) -> list:
        f = self.settings.filters
        chain: list = []
        if f.decimation:
            dec = rs.decimation_filter()
            dec.set_option(rs.option.filter_magnitude, float(f.decimation))
            chain.append(dec)
        stereo = depth_sensor.supports(rs.option.stereo_baseline)
        if (f.spatial or f.temporal) and stereo:
            chain.append(rs.disparity_transform(True))
        if f.spatial:
            chain.append(rs.spatial_filter())
        if f.temporal:
            chain.append(rs.temporal_filter())
        if (f.spatial or f.temporal) and stereo:
            chain.append(rs.disparity_transform(False))
        if f.hole_filling is not None:
            hole = rs.hole_filling_filter()
            hole.set_option(rs.option.holes_fill, float(f.hole_filling))
            chain.append(hole)
        return chain

    def close(self) -> None:
        self._stop()
        self._closed = True

    def _stop(self) -> None:
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass

    # -- frames ------------------------------------------------------------------------------------
    def _wait(self):
        if self._pipe is None:
            raise ConnectionLost("the camera is not connected", self.name)
        ok, fs = self._pipe.try_wait_for_frames(self.settings.timeout_ms)
        if not ok:
            if self.recording is not None:
                raise EndOfRecording(f"end of {self.recording} after {self.frames_delivered} frames", self.name)
            raise DriverTimeout(f"no frame within {self.settings.timeout_ms} ms", self.name)
        return fs

    def capture(self) -> Frame:
        """The next frame: depth in mm aligned to colour, RGB colour, the colour intrinsics."""
        fs = self._wait()
        for flt in self._filters:  # stream filters act on the depth frame of the frameset, pass the rest
            fs = flt.process(fs).as_frameset()
        aligned = self._align.process(fs)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        if not depth or not color:
            raise DriverError("an incomplete frameset (depth or colour missing)", self.name)
        depth_mm = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._depth_scale_mm)
        rgb = np.ascontiguousarray(np.asanyarray(color.get_data()))
        if not np.any(depth_mm > 0):
            raise NoValidDepth(f"{self.name}: frame {color.get_frame_number()} has no valid depth")
        self.frames_delivered += 1
        return Frame(
            depth_mm=depth_mm,
            color=rgb,
            K=self._K,
            T_base_cam=np.eye(4),
            timestamp=color.get_timestamp() / 1000.0,
            dist=self._dist,
            serial=self.serial or None,
            frame_number=int(color.get_frame_number()),
            extra={"distortion_model": np.array(self._dist_model)},
        )

    def frames(self):
        """Every frame to the end of a recording (live: forever)."""
        while True:
            try:
                yield self.capture()
            except EndOfRecording:
                return


class RecordingWriter:
    """Writes frames (depth aligned to colour) as a ``.db3`` recording that :class:`RealSenseCamera` plays.

    The recording has a depth stream (Z16, in ``depth_units_m``) and a colour stream (RGB8) of the same
    size with the frames' colour intrinsics and an identity extrinsic between them (the depth is
    already aligned). The first frame fixes size and intrinsics; later ones must match.
    """

    def __init__(
        self, path: str | Path, *, serial: str = "recorded", fps: int = 30, depth_units_m: float = 0.001
    ) -> None:
        self.path = Path(path)
        if self.path.suffix != ".db3":
            raise ValueError(f"{self.path}: pyrealsense2 2.58+ records .db3 files only")
        self.serial, self.fps, self.depth_units_m = serial, fps, depth_units_m
        self.count = 0
        self._dev = None

    def _open(self, frame: Frame) -> None:
        rs = _rs()
        h, w = frame.shape
        K = frame.K
        intr = rs.intrinsics()
        intr.width, intr.height = w, h
        intr.fx, intr.fy, intr.ppx, intr.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        intr.model = rs.distortion.none
        intr.coeffs = [0.0] * 5
        dev = rs.software_device()
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.name, "Intel RealSense D435 (frames of a run)")
        dev.create_matcher(rs.matchers.default)
        ds = dev.add_sensor("Stereo Module")
        ds.add_read_only_option(rs.option.depth_units, self.depth_units_m)
        cs = dev.add_sensor("RGB Camera")
        streams = []
        for sensor, kind, uid, bpp, fmt in (
            (ds, rs.stream.depth, 0, 2, rs.format.z16),
            (cs, rs.stream.color, 1, 3, rs.format.rgb8),
        ):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = w, h, self.fps, bpp, fmt
            vs.intrinsics = intr
            streams.append(sensor.add_video_stream(vs, True).as_video_stream_profile())
        ext = rs.extrinsics()
        ext.rotation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        ext.translation = [0.0, 0.0, 0.0]
        streams[0].register_extrinsics_to(streams[1], ext)
        self._recorder = rs.recorder(str(self.path), dev)
        for sensor, prof in ((ds, streams[0]), (cs, streams[1])):
            sensor.open(prof)
            sensor.start(lambda f: None)
        self._dev, self._sensors, self._profiles, self._shape = dev, (ds, cs), streams, (h, w)
        self._t0 = time.time() * 1000.0

    def add(self, frame: Frame) -> None:
        rs = _rs()
        if self._dev is None:
            self._open(frame)
        if frame.shape != self._shape:
            raise ValueError(f"frame of {frame.shape} in a recording of {self._shape}")
        w = self._shape[1]
        units_mm = self.depth_units_m * 1000.0
        z16 = np.ascontiguousarray(np.clip(np.round(frame.depth_mm / units_mm), 0, 65535).astype(np.uint16))
        rgb = np.ascontiguousarray(frame.color, dtype=np.uint8)
        self.count += 1
        ts = self._t0 + self.count * 1000.0 / self.fps
        for sensor, prof, pixels, bpp in (
            (self._sensors[0], self._profiles[0], z16, 2),
            (self._sensors[1], self._profiles[1], rgb, 3),
        ):
            f = rs.software_video_frame()  # a new one every time (reusing one double-frees)
            f.pixels = pixels
            f.bpp, f.stride = bpp, w * bpp
            f.timestamp = ts
            f.domain = rs.timestamp_domain.system_time
            f.frame_number = self.count
            f.profile = prof
            sensor.on_video_frame(f)

    def close(self) -> None:
        if self._dev is None:
            return
        for sensor in self._sensors:
            sensor.stop()
            sensor.close()
        self._recorder.pause()
        del self._recorder
        self._dev = None
