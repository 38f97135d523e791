"""The run's recording in Rerun (``run.rrd``), and its live view: one recorder a run, fed by the run store.

The states do not log anything themselves: :class:`cell.runs.RunStore` hands the recorder every event it writes
to ``events.jsonl``, every captured frame and every overlay, and the recorder turns them into Rerun's entities,
in the robot's base frame (mm), on two timelines, ``sim`` (the cell's clock, simulated in a dry run) and
``wall`` (the time of day). What goes where (the entity paths a reader can count on):

==================================  ==============================================================================
``world/cell/workspace``            the workspace box; ``world/cell/zones`` the pickup zones, ``world/cell/assembly``
                                    the assembly table, ``world/cell/bed`` a print bed (static)
``world/robot/tcp``                 the TCP pose (Transform3D) at each event and capture (of a dry run's robot: a real
                                    one is not asked), ``world/robot/trail`` its path, ``world/robot/tcp/tool``
                                    the tool on the flange; ``world/robot/planned`` / ``world/robot/reached`` the
                                    planned and reached poses of each place
``world/camera``                    the camera's pose at each capture (Transform3D), ``world/camera/image`` its
                                    ``Pinhole`` with ``rgb``, ``depth``, ``detections`` and ``rejected`` (outlines);
                                    ``world/camera_points`` the depth's points in the base frame (decimated)
``world/pick_place/...``            ``targets`` (static), ``detections`` (boxes, labelled), ``grasp``, ``verified``,
                                    ``placed`` (one a part), ``measured`` (Inspect's); ``plots/placement_error_mm``
``world/printing/...``              ``toolpath`` (static), ``extruded``, ``map`` (the deposit map over the bed, a
                                    textured quad, one a saved map: a layer and the final one), ``crossings``;
                                    ``printing/map_probability`` (its probabilities), ``plots/alignment/*``
``world/inspection/...``            ``fibre/surface`` (mesh), ``fibre/directions`` (arrows coloured by angle),
                                    ``tape/profiles`` (points), ``tape/edges``, ``tape/defects``
``machine/log``                     every event as a text log entry (transitions, faults, warnings)
``overlays``                        every overlay image the run keeps
==================================  ==============================================================================

Rerun is an optional extra (``pip install -e ".[view]"``): without it :func:`open_recorder` says once how to get
the view and returns None, and the run goes on. The recording is made on a thread of its own (Rerun's import, about
a second, too), so the run waits on it only to hand over what it logged; images are logged at the frames the run
keeps (JPEG, at most 640 pixels wide), depth points every 8th pixel.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import queue
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from vision.errors import CellError

#: What to install for the view and the report (said once a process when Rerun is missing).
INSTALL_HINT = 'the run\'s 3D view (run.rrd) and its report need Rerun and matplotlib: pip install -e ".[view]"'
#: The file a run's recording goes to, in its folder (a resumed run adds ``run.1.rrd``, ``run.2.rrd``...).
RRD_NAME = "run.rrd"
#: Images wider than this are logged scaled down (the frames themselves are kept whole in ``frames/``).
MAX_IMAGE_WIDTH = 640
#: The depth's points are taken every this many pixels (of the full image).
POINT_STEP = 8
#: Rerun's default port for a viewer's gRPC server.
DEFAULT_PORT = 9876

_hinted = False


class ViewError(CellError):
    """The view cannot be had as asked (a bad ``--view`` URL)."""


def available() -> bool:
    """Whether Rerun is installed (without importing it)."""
    return importlib.util.find_spec("rerun") is not None


def hint_once(out=None) -> None:
    """Say, once a process, how to get the view."""
    global _hinted
    if not _hinted:
        _hinted = True
        print(f"note: {INSTALL_HINT}", file=out or sys.stderr, flush=True)


def rrd_files(folder: Path) -> list[Path]:
    """A run folder's recordings, in the order they were made (``run.rrd``, then a resume's ``run.1.rrd``...)."""
    folder = Path(folder)
    files = [folder / RRD_NAME] if (folder / RRD_NAME).is_file() else []
    more = sorted(
        folder.glob("run.*.rrd"), key=lambda p: int(p.name.split(".")[1]) if p.name.split(".")[1].isdigit() else 0
    )
    return files + [p for p in more if p.name.split(".")[1].isdigit()]


def _next_rrd(folder: Path) -> Path:
    if not (folder / RRD_NAME).exists():
        return folder / RRD_NAME
    k = 1
    while (folder / f"run.{k}.rrd").exists():
        k += 1
    return folder / f"run.{k}.rrd"


def viewer_url(view: str) -> str:
    """The gRPC URL of a viewer given as ``--view``: a Rerun URL (``rerun+http://HOST:PORT/proxy``), or
    ``HOST[:PORT]`` (port 9876 by default)."""
    text = view.strip()
    if "://" not in text:
        host, _, port = text.partition(":")
        if not host or (port and not port.isdigit()):
            raise ViewError(f"--view {view}: expected a Rerun URL (rerun+http://HOST:PORT/proxy) or HOST[:PORT]")
        return f"rerun+http://{host}:{port or DEFAULT_PORT}/proxy"
    u = urlparse(text)
    if u.scheme not in ("rerun", "rerun+http", "rerun+https", "http", "https") or not u.hostname:
        raise ViewError(f"--view {view}: expected a Rerun URL (rerun+http://HOST:PORT/proxy) or HOST[:PORT]")
    return text


def _reachable(url: str, timeout_s: float = 2.0) -> str | None:
    """None when a TCP connection to the URL's host and port opens, else why not."""
    u = urlparse(url)
    port = u.port or (443 if u.scheme.endswith("https") else DEFAULT_PORT)
    try:
        with socket.create_connection((u.hostname, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"


def display() -> bool:
    """Whether there is a screen to show a viewer on (Linux: an X or Wayland display)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("WAYLAND_SOCKET"))


def open_recorder(
    folder: Path,
    enabled: bool = True,
    view: str | None = None,
    pose: Callable[[], np.ndarray] | None = None,
    out=None,
) -> Recorder | None:
    """The recorder of the run in ``folder`` (its ``run.rrd``), or None: not ``enabled`` (``--no-rrd``), or Rerun
    is not installed (said once). ``view``: ``"spawn"`` to start a viewer on this machine, or a viewer's URL to
    stream to as the run goes (one that cannot be reached is said once, and the file is written alone). ``pose``:
    where the TCP is (a dry run's robot), read at each event and capture."""
    if not enabled:
        return None
    if view is not None and view != "spawn":
        viewer_url(view)  # a malformed URL is the caller's error, said now (ViewError)
    if not available():
        hint_once(out)
        return None
    try:
        return Recorder(Path(folder), view=view, pose=pose, out=out)
    except OSError as exc:  # the folder takes no recording (read-only, full): the run goes on without one
        print(f"note: no recording: {exc}", file=out or sys.stderr)
        return None


def recording_id(folder: Path) -> str:
    """One recording id a run folder: a resumed run's recording joins the first one's in the viewer."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "cell-run:" + str(Path(folder).resolve())))


class Recorder:
    """Writes one run's recording (module docstring). Its methods only queue what they are given; a thread logs it.

    ``event(record)`` takes an event log record (``time``, ``sim_s``, ``state``, ``event`` and its data);
    ``frame(name, frame, kept, sim_s)`` a captured frame (its images only when the run keeps it);
    ``image(name, rgb, sim_s)`` an overlay; ``scene(loaded)`` the cell and the plan, once.
    """

    def __init__(
        self, folder: Path, view: str | None = None, pose: Callable[[], np.ndarray] | None = None, out=None
    ) -> None:
        self.folder = Path(folder)
        self.path = _next_rrd(self.folder)
        self.path.touch()  # taken: a second recorder of the folder writes the next file
        self.pose = pose
        self.out = out or sys.stderr
        #: the viewer streamed to (None: the file alone), once the recorder's thread has set up the stream
        self.view: str | None = None
        self.rec = None
        self._queue: queue.Queue = queue.Queue(maxsize=64)  # at most so much waits (frames kept: a few MB each)
        self._error: BaseException | None = None  # the recording could not be opened
        self._failed, self._first_failure = 0, ""  # items that could not be logged
        self._trail: list[np.ndarray] = []
        self._extruded: list[np.ndarray] = []
        self._materials: dict[str, tuple[float, float, float]] = {}
        self._scale = 1.0
        # Rerun takes about a second to import: the thread does it while the run goes on
        self._thread = threading.Thread(target=self._work, args=(view,), name="run-recorder", daemon=True)
        self._thread.start()

    def _setup(self, view: str | None) -> None:
        """Import Rerun, open the file and (``view``) the stream to a viewer."""
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("cell", recording_id=recording_id(self.folder))
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if view == "spawn" and sys.platform.startswith("linux") and not display():
            print(
                f"note: no display to show a Rerun viewer on (DISPLAY, WAYLAND_DISPLAY); recording to {self.path} only "
                "(--view HOST streams to a viewer on another machine)",
                file=self.out,
            )
        elif view == "spawn":
            try:  # the viewer the SDK installed beside this Python (a venv not activated has it off the PATH)
                rr.spawn(connect=False, executable_path=rerun_command(), recording=self.rec)
                sinks.append(rr.GrpcSink())
                self.view = "spawned viewer"
            except Exception as exc:  # no viewer to start: the file is still written
                why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                print(f"note: cannot start a Rerun viewer ({why}); recording to {self.path} only", file=self.out)
        elif view is not None:
            url = viewer_url(view)
            why = _reachable(url)
            if why is None:
                sinks.append(rr.GrpcSink(url))
                self.view = url
            else:
                print(f"note: no Rerun viewer at {url} ({why}); recording to {self.path} only", file=self.out)
        self.rec.set_sinks(*sinks)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # -- what the run store hands over (main thread: cheap) ---------------------------------------------
    def _put(self, item: tuple) -> None:
        if self._error is None:
            self._queue.put(item)

    def _tcp(self) -> np.ndarray | None:
        if self.pose is None:
            return None
        try:
            return np.array(self.pose(), float)
        except Exception:  # the robot is gone (closed, disconnected): no pose, nothing more
            return None

    def event(self, record: dict) -> None:
        self._put(("event", dict(record), self._tcp()))

    def frame(self, name: str, frame, kept: bool, sim_s: float, wall: float | None = None) -> None:
        # a frame not kept is logged as its pose alone: only that is held until the thread gets to it
        pose = (np.array(frame.T_base_cam, float), np.array(frame.K, float), frame.color.shape[:2])
        when = time.time() if wall is None else float(wall)
        self._put(("frame", name, pose, frame if kept else None, when, float(sim_s), self._tcp()))

    def image(self, name: str, rgb: np.ndarray, sim_s: float) -> None:
        self._put(("image", name, rgb, time.time(), float(sim_s)))

    def scene(self, loaded, tool: str | None = None) -> None:
        """The cell and the plan (static), and ``tool``, the one on the flange at the start."""
        self._put(("scene", loaded))
        if tool is not None:
            self._put(("tool", tool, time.time()))

    def close(self) -> None:
        """Log what is queued, then close the file (and the stream to a viewer)."""
        self._queue.put(None)
        self._thread.join()
        if self.rec is not None:
            try:
                if self._trail and self._error is None:
                    self._log("world/robot/trail", self.rr.LineStrips3D([np.array(self._trail)], radii=1.0))
                # a viewer gone away is not waited on for long: the file is the record
                self.rec.flush(timeout_sec=5.0 if self.view is not None else 1e38)
            except RuntimeError as exc:  # the stream to the viewer failed: said, the file is written all the same
                print(f"note: the Rerun viewer did not get the whole run ({exc})", file=self.out)
            finally:
                self.rec.disconnect()
        if self.rec is None and self.path.is_file() and self.path.stat().st_size == 0:
            self.path.unlink()  # never opened: no empty recording left behind
        if self._error is not None:
            print(f"note: no recording: {type(self._error).__name__}: {self._error}", file=self.out)
        if self._failed:
            print(
                f"note: {self._failed} items were left out of {self.path} (the first, {self._first_failure})",
                file=self.out,
            )

    # -- the recorder's thread -----------------------------------------------------------------------
    def _work(self, view: str | None) -> None:
        try:
            self._setup(view)
        except Exception as exc:
            self._error, self.rec = exc, None
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.rec is None:
                continue  # never opened (said at close)
            try:
                getattr(self, "_on_" + item[0])(*item[1:])
            except Exception as exc:  # the recording must never stop the run: what it cannot log, it leaves out
                self._failed += 1
                self._first_failure = self._first_failure or f"{item[0]}: {type(exc).__name__}: {exc}"

    def _log(self, path: str, what, static: bool = False) -> None:
        self.rec.log(path, what, static=static)

    def _at(self, wall: float, sim_s: float) -> None:
        self.rec.set_time("sim", duration=float(sim_s))
        self.rec.set_time("wall", timestamp=float(wall))

    def _on_scene(self, loaded) -> None:
        rr = self.rr
        p = loaded.profile
        self._materials = {m.name: (m.length_mm, m.width_mm, m.thickness_mm) for m in loaded.materials}
        lo, hi = np.array(p.workspace.min, float), np.array(p.workspace.max, float)
        self._log("world/cell/workspace", rr.Boxes3D(mins=[lo], sizes=[hi - lo], labels=["workspace"]), static=True)
        if p.pickup_zones:
            mins = [[z.area[0], z.area[1], z.z - 5.0] for z in p.pickup_zones]
            sizes = [[z.area[2] - z.area[0], z.area[3] - z.area[1], 5.0] for z in p.pickup_zones]
            zones = rr.Boxes3D(mins=mins, sizes=sizes, labels=[z.name for z in p.pickup_zones], colors=[80, 160, 255])
            self._log("world/cell/zones", zones, static=True)
        if p.assembly is not None:
            a = p.assembly
            box = rr.Boxes3D(
                mins=[[a.area[0], a.area[1], a.z - 5.0]],
                sizes=[[a.area[2] - a.area[0], a.area[3] - a.area[1], 5.0]],
                labels=["assembly"],
                colors=[120, 220, 120],
            )
            self._log("world/cell/assembly", box, static=True)
        bed = getattr(p, "bed", None)
        if bed is not None:
            T = _pose(bed.pose)
            w, h = bed.size
            corners = (T @ np.array([[0, 0, 0, 1], [w, 0, 0, 1], [w, h, 0, 1], [0, h, 0, 1], [0, 0, 0, 1]], float).T).T
            self._log("world/cell/bed", rr.LineStrips3D([corners[:, :3]], labels=["bed"]), static=True)
        targets, labels, paths = [], [], []
        for i, task in enumerate(loaded.recipe.tasks):
            if task.kind == "pick_place" and task.targets is not None:
                for k, t in enumerate(task.targets):
                    targets.append(t)
                    labels.append(f"task {i} target {k}")
            if task.kind == "print":
                paths += _toolpath(task, loaded, bed)
        if targets:
            self._log(
                "world/pick_place/targets",
                rr.Points3D([t[:3] for t in targets], radii=6.0, labels=labels, colors=[255, 255, 255]),
                static=True,
            )
        if paths:
            self._log("world/printing/toolpath", rr.LineStrips3D(paths, radii=0.4, colors=[200, 200, 200]), static=True)

    def _on_event(self, r: dict, tcp: np.ndarray | None) -> None:
        rr = self.rr
        self._at(r.get("time", time.time()), r.get("sim_s", 0.0))
        kind = r.get("event", "")
        data = {k: v for k, v in r.items() if k not in ("time", "sim_s", "state", "event")}
        if tcp is not None:
            self._tcp_pose(tcp)
        level = "ERROR" if kind in ("fault", "misaligned") else "WARN" if "warning" in data else "INFO"
        if kind == "transition":
            text = f"{data.get('source')} -> {data.get('dest')} ({data.get('trigger')})"
        else:
            text = f"{r.get('state', '')}: {kind} {_short(data)}"
        self._log("machine/log", rr.TextLog(text, level=level))
        handler = getattr(self, "_ev_" + kind, None)
        if handler is not None:
            handler(data, tcp)

    def _on_tcp(self, T: np.ndarray, wall: float, sim_s: float) -> None:
        self._at(wall, sim_s)
        self._tcp_pose(T)

    def _tcp_pose(self, T: np.ndarray) -> None:
        rr = self.rr
        self._log("world/robot/tcp", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if not self._trail or np.linalg.norm(self._trail[-1] - T[:3, 3]) > 0.5:
            self._trail.append(T[:3, 3].copy())
            if len(self._trail) % 20 == 0:
                self._log("world/robot/trail", rr.LineStrips3D([np.array(self._trail)], radii=1.0))

    def _on_frame(self, name: str, pose, frame, wall: float, sim_s: float, tcp: np.ndarray | None) -> None:
        rr = self.rr
        self._at(wall, sim_s)
        if tcp is not None:
            self._tcp_pose(tcp)
        T, K, (h, w) = pose
        self._log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        s = min(1.0, MAX_IMAGE_WIDTH / w)
        sw, sh = round(w * s), round(h * s)
        K = K.copy()
        K[:2] *= s
        self._scale = s
        pinhole = rr.Pinhole(
            image_from_camera=K, resolution=[sw, sh], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=80.0
        )
        self._log("world/camera/image", pinhole)
        if frame is None:  # not kept by the run: its pose alone
            return
        import cv2

        small = frame.color if s == 1.0 else cv2.resize(frame.color, (sw, sh), interpolation=cv2.INTER_AREA)
        self._log("world/camera/image/rgb", _jpeg(rr, small))
        depth = frame.depth_mm if s == 1.0 else cv2.resize(frame.depth_mm, (sw, sh), interpolation=cv2.INTER_NEAREST)
        self._log("world/camera/image/depth", rr.DepthImage(np.clip(depth, 0, 65535).astype(np.uint16), meter=1000.0))
        pts, cols = _depth_points(frame, POINT_STEP)
        if len(pts):
            self._log("world/camera_points", rr.Points3D(pts, colors=cols, radii=0.8))

    def _on_image(self, name: str, rgb: np.ndarray, wall: float, sim_s: float) -> None:
        import cv2

        self._at(wall, sim_s)
        h, w = rgb.shape[:2]
        s = min(1.0, MAX_IMAGE_WIDTH / w)
        small = rgb if s == 1.0 else cv2.resize(rgb, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        self._log("overlays", _jpeg(self.rr, small))
        self._log("overlays/name", self.rr.TextLog(name))

    # -- events that carry what the recording shows ----------------------------------------------------
    def _boxes(self, centres, yaws, sizes, labels, colors):
        rr = self.rr
        quats = [
            rr.Quaternion(xyzw=[0.0, 0.0, math.sin(math.radians(y) / 2), math.cos(math.radians(y) / 2)]) for y in yaws
        ]
        return rr.Boxes3D(
            centers=centres, half_sizes=np.asarray(sizes, float) / 2, quaternions=quats, labels=labels, colors=colors
        )

    def _ev_chosen(self, d: dict, tcp) -> None:
        found = d.get("detections") or [d]
        centres, yaws, sizes, labels = [], [], [], []
        for x in found:
            if not all(k in x for k in ("x", "y", "z", "yaw_deg", "length", "width")):
                continue
            centres.append([x["x"], x["y"], x["z"] - 1.0])
            yaws.append(x["yaw_deg"])
            sizes.append([x["length"], x["width"], 2.0])
            labels.append(x.get("material", d.get("material", "")))
        if centres:
            colors = [[255, 200, 0]] + [[0, 200, 255]] * (len(centres) - 1)
            self._log("world/pick_place/detections", self._boxes(centres, yaws, sizes, labels, colors))
        self._rejected(d.get("rejected_outlines"))

    def _ev_no_match(self, d: dict, tcp) -> None:
        self._rejected(d.get("rejected_outlines"))

    def _rejected(self, outlines) -> None:
        if not outlines:
            return
        s = self._scale
        strips = [np.asarray(o["outline_px"], float) * s for o in outlines if len(o.get("outline_px", [])) > 1]
        if strips:
            strips = [np.vstack([q, q[:1]]) for q in strips]
            labels = [o.get("reason", "")[:60] for o in outlines if len(o.get("outline_px", [])) > 1]
            self._log(
                "world/camera/image/rejected",
                self.rr.LineStrips2D(strips, labels=labels, colors=[255, 60, 60], radii=1.0),
            )

    def _ev_verified(self, d: dict, tcp) -> None:
        size = self._materials.get(d.get("material", ""), (d.get("length", 10.0), 10.0, 2.0))
        box = self._boxes(
            [[d["x"], d["y"], d["z"] - size[2] / 2]],
            [d["yaw_deg"]],
            [[d.get("length", size[0]), size[1], size[2]]],
            [d.get("material", "")],
            [[255, 160, 0]],
        )
        self._log("world/pick_place/verified", box)

    def _ev_gripped(self, d: dict, tcp) -> None:
        T = _pose(d["tcp"])
        self._log(
            "world/pick_place/grasp",
            self.rr.Arrows3D(
                origins=[T[:3, 3] - 60.0 * T[:3, 2]], vectors=[60.0 * T[:3, 2]], labels=[d.get("material", "")]
            ),
        )

    def _ev_placed(self, d: dict, tcp) -> None:
        planned = d["planned"]
        size = self._materials.get(d.get("material", ""), (100.0, 100.0, 10.0))
        T = _pose(planned)
        centre = T[:3, 3] + T[:3, 2] * size[2] / 2
        label = f"{d.get('material', '')} target {d.get('target')}"
        self._log("world/pick_place/placed", self._boxes([centre], [planned[5]], [size], [label], [[120, 220, 120]]))
        self._log(
            "world/robot/planned",
            self.rr.Points3D([centre + np.array([0.0, 0.0, size[2] / 2])], radii=4.0, labels=[label]),
        )
        if tcp is not None:
            self._log("world/robot/reached", self.rr.Points3D([tcp[:3, 3]], radii=4.0, colors=[255, 120, 0]))

    def _ev_inspected(self, d: dict, tcp) -> None:
        rr = self.rr
        along, across = d.get("along_mm"), d.get("across_mm")
        if along is not None and across is not None:
            self._log("plots/placement_error_mm", rr.Scalars(float(math.hypot(along, across))))
        if d.get("yaw_err_deg") is not None:
            self._log("plots/placement_yaw_error_deg", rr.Scalars(float(d["yaw_err_deg"])))
        m = d.get("measured")
        if m is not None:
            size = self._materials.get(d.get("material", ""), (100.0, 100.0, 10.0))
            z = d.get("measured_top_z")
            z = (z - size[2] / 2) if z is not None else size[2] / 2
            box = self._boxes([[m[0], m[1], z]], [m[2]], [size], [d.get("material", "")], [[255, 255, 0]])
            self._log("world/pick_place/measured", box)

    def _ev_tool_changed(self, d: dict, tcp) -> None:
        self._tool(str(d.get("new")))

    def _on_tool(self, name: str, wall: float) -> None:
        self._at(wall, 0.0)
        self._tool(name)

    def _tool(self, name: str) -> None:
        box = self.rr.Boxes3D(half_sizes=[[20, 20, 40]], centers=[[0, 0, -40]], labels=[name])
        self._log("world/robot/tcp/tool", box)

    def _ev_line_printed(self, d: dict, tcp) -> None:
        rr = self.rr
        for seg in d.get("extruded") or []:
            self._extruded.append(np.asarray(seg, float))
        if self._extruded:
            self._log("world/printing/extruded", rr.LineStrips3D(self._extruded, radii=1.2, colors=[255, 140, 0]))
        cross = d.get("crossings") or []
        if cross:
            pts = [c["observed"] or c["planned"] for c in cross]
            cols = [[0, 255, 0] if c["observed"] is not None else [255, 0, 0] for c in cross]
            self._log("world/printing/crossings", rr.Points3D(pts, radii=1.5, colors=cols))
        for c in d.get("checks") or []:
            self.rec.set_time("move", sequence=int(c["move"]))
            for key in ("dx_mm", "dy_mm", "rotation_deg"):
                self._log(f"plots/alignment/{key}", rr.Scalars(float(c[key])))
        self.rec.disable_timeline("move")

    def _ev_map_saved(self, d: dict, tcp) -> None:
        import cv2

        rr = self.rr
        prob = np.load(d["npy"])
        if "T_base_bed" not in d:
            return
        T, cell = np.asarray(d["T_base_bed"], float), float(d["cell_mm"])
        ox, oy = d.get("origin_mm", (0.0, 0.0))
        h, w = prob.shape
        quad = np.array(
            [
                [ox, oy, 0.2, 1],
                [ox + w * cell, oy, 0.2, 1],
                [ox + w * cell, oy + h * cell, 0.2, 1],
                [ox, oy + h * cell, 0.2, 1],
            ]
        )
        verts = (T @ quad.T).T[:, :3]
        rgb = cv2.cvtColor(cv2.imread(d["png"]), cv2.COLOR_BGR2RGB) if d.get("png") else None
        if rgb is None:
            rgb = np.repeat((prob * 255).astype(np.uint8)[..., None], 3, axis=2)
        mesh = rr.Mesh3D(
            vertex_positions=verts,
            triangle_indices=[[0, 1, 2], [0, 2, 3]],
            vertex_texcoords=[[0, 0], [1, 0], [1, 1], [0, 1]],
            albedo_texture=rgb,
        )
        self._log("world/printing/map", mesh)
        self._log("printing/map_probability", rr.Image(prob.astype(np.float32)))

    def _ev_fibre_inspected(self, d: dict, tcp) -> None:
        vtk = (d.get("files") or {}).get("vtk")
        if vtk:
            self._on_fibre(self.folder / vtk)

    def fibre(self, vtk_path: Path) -> None:
        """Log the surface mesh and fibre directions of a fibre inspection's ``surface.vtk`` (``cell inspect``)."""
        self._put(("fibre", Path(vtk_path)))

    def _on_fibre(self, vtk_path: Path) -> None:
        rr = self.rr
        mesh = read_vtk(Path(vtk_path))
        pts, quads = mesh["points"], mesh["cells"]
        tris = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
        self._log(
            "world/inspection/fibre/surface",
            rr.Mesh3D(vertex_positions=pts, triangle_indices=tris, albedo_factor=[180, 180, 190, 255]),
        )
        centres = pts[quads].mean(axis=1)
        size = (
            float(np.median(np.linalg.norm(pts[quads[:, 0]] - pts[quads[:, 2]], axis=1))) * 0.35 if len(quads) else 5.0
        )
        origins, vectors, colors = [], [], []
        for name in ("fibre_1", "fibre_2", "fibre_3"):
            v = mesh["vectors"].get(name)
            if v is None:
                continue
            ok = np.linalg.norm(v, axis=1) > 0.5
            ang = np.degrees(np.arctan2(v[ok, 1], v[ok, 0])) % 180.0
            origins.append(centres[ok] - v[ok] * size)
            vectors.append(2 * v[ok] * size)
            colors.append(_hue(ang / 180.0))
        if origins:
            self._log(
                "world/inspection/fibre/directions",
                rr.Arrows3D(
                    origins=np.vstack(origins), vectors=np.vstack(vectors), colors=np.vstack(colors), radii=0.3
                ),
            )

    def _ev_tape_inspected(self, d: dict, tcp) -> None:
        rel = (d.get("files") or {}).get("profiles")
        if rel:
            self._on_tape(self.folder / rel, d.get("defects") or [])

    def _on_tape(self, npz: Path, defects: list[dict]) -> None:
        """A tape inspection's profiles (decimated) as points, and its defects."""
        rr = self.rr
        with np.load(npz) as z:
            pts = np.asarray(z["points"], float)
        n = pts.shape[0]
        step = max(1, n // 400)
        sub = pts[::step, :: max(1, pts.shape[1] // 200)].reshape(-1, 3)
        sub = sub[np.isfinite(sub).all(axis=1)]
        zs = sub[:, 2]
        rel = (zs - zs.min()) / max(float(np.ptp(zs)), 1e-6) if len(zs) else zs
        self._log("world/inspection/tape/profiles", rr.Points3D(sub, radii=0.3, colors=_hue(0.66 * (1 - rel))))
        edges = _tape_edges(pts[::step])
        if edges is not None:
            self._log("world/inspection/tape/edges", rr.LineStrips3D(edges, radii=0.4, colors=[255, 255, 255]))
        if defects:
            z0 = float(np.nanmax(pts[..., 2])) if np.isfinite(pts[..., 2]).any() else 0.0
            self._log(
                "world/inspection/tape/defects",
                rr.Points3D(
                    [[x["x"], x["y"], z0 + 2.0] for x in defects],
                    radii=2.5,
                    colors=[255, 0, 0],
                    labels=[f"{x['kind']} {x.get('length_mm', 0):.1f} mm" for x in defects],
                ),
            )

    def _ev_fault(self, d: dict, tcp) -> None:
        self._log("machine/faults", self.rr.TextLog(str(d.get("reason", "")), level="ERROR"))


# -- helpers ------------------------------------------------------------------------------------------------
def _pose(xyzrpy) -> np.ndarray:
    from vision.poses import pose_from_xyzrpy

    return pose_from_xyzrpy(list(xyzrpy))


def _short(data: dict, limit: int = 300) -> str:
    text = json.dumps(data, default=str)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _jpeg(rr, rgb: np.ndarray):
    import cv2

    _ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80]
    )
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")


def _hue(h: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 of hues in [0, 1]."""
    import cv2

    h = np.asarray(h, float).reshape(-1)
    if not len(h):
        return np.zeros((0, 3), np.uint8)
    hsv = np.stack([(h * 179).astype(np.uint8), np.full(len(h), 230, np.uint8), np.full(len(h), 255, np.uint8)], axis=1)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def _depth_points(frame, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth every ``step`` pixels as points in the base frame, with their colours."""
    d = np.asarray(frame.depth_mm)[::step, ::step].astype(np.float64)
    vs, us = np.mgrid[0 : frame.depth_mm.shape[0] : step, 0 : frame.depth_mm.shape[1] : step]
    ok = d > 0
    K = frame.K
    z = d[ok]
    x = (us[ok] - K[0, 2]) / K[0, 0] * z
    y = (vs[ok] - K[1, 2]) / K[1, 1] * z
    T = np.asarray(frame.T_base_cam, float)
    pts = np.stack([x, y, z], axis=1) @ T[:3, :3].T + T[:3, 3]
    return pts.astype(np.float32), frame.color[::step, ::step][ok]


def _tape_edges(profiles: np.ndarray) -> list[np.ndarray] | None:
    """The tape's two edges along the profiles (P, N, 3): in each profile, the outermost points standing above
    the midway height between the background (its lowest points) and the tape's top (most of the rest)."""
    left, right = [], []
    for row in profiles:
        row = row[np.isfinite(row).all(axis=1)]
        if len(row) < 5:
            continue
        z = row[:, 2]
        base, top = (float(v) for v in np.percentile(z, [2, 90]))  # the background, the tape (not a buckle)
        up = np.flatnonzero(z > (base + top) / 2) if top - base > 0.02 else []
        if len(up):
            left.append(row[up[0]])
            right.append(row[up[-1]])
    return [np.array(left), np.array(right)] if len(left) > 1 else None


def _toolpath(task, loaded, bed) -> list[np.ndarray]:
    """A print task's toolpath in the base frame (polylines)."""
    if bed is None:
        return []
    from states.print_ import toolpath_of

    T = _pose(bed.pose)
    out = []
    for line in toolpath_of(task, loaded.recipe_path):
        pts = np.c_[np.asarray(line, float)[:, :3], np.ones(len(line))]
        out.append((T @ pts.T).T[:, :3])
    return out


def read_vtk(path: Path) -> dict:
    """The points, quads and cell vectors of a legacy ASCII VTK file as the fibre export writes it
    (:func:`vision.fibre_export.to_vtk`)."""
    lines = Path(path).read_text().splitlines()
    out: dict = {"vectors": {}}
    i = 0
    while i < len(lines):
        words = lines[i].split()
        if not words:
            i += 1
            continue
        if words[0] == "POINTS":
            n = int(words[1])
            out["points"] = np.loadtxt(lines[i + 1 : i + 1 + n], ndmin=2).reshape(-1, 3)
            i += 1 + n
        elif words[0] == "CELLS":
            n = int(words[1])
            cells = np.loadtxt(lines[i + 1 : i + 1 + n], dtype=int, ndmin=2)
            out["cells"] = cells[:, 1:5] if n else np.zeros((0, 4), int)
            i += 1 + n
        elif words[0] == "VECTORS":
            n = len(out.get("cells", []))
            out["vectors"][words[1]] = np.loadtxt(lines[i + 1 : i + 1 + n], ndmin=2).reshape(-1, 3)
            i += 1 + n
        else:
            i += 1
    if "points" not in out or "cells" not in out:
        raise ValueError(f"{path}: not a VTK unstructured grid of quads (no POINTS or CELLS)")
    return out


def attach(store, loaded, enabled: bool = True, view: str | None = None, pose=None, tool: str | None = None) -> None:
    """Give the run store ``store`` its recorder (:func:`open_recorder`), with the cell and the plan of ``loaded``
    (and ``tool``, on the flange) logged first; nothing when not ``enabled`` or Rerun is missing."""
    recorder = open_recorder(store.path, enabled, view, pose)
    if recorder is not None:
        recorder.scene(loaded, tool)
        store.recorder = recorder


def rerun_command() -> str:
    """The ``rerun`` command the SDK installs (beside this Python, else on the PATH)."""
    import shutil

    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.is_file() else (shutil.which("rerun") or "rerun")


def rrd_rows(paths: list[Path]) -> dict[str, int]:
    """How many rows (logged values, over time) each entity of the recordings holds, read back by ``rerun rrd
    print`` (the command the SDK installs): ``{"/world/camera": 12, ...}``."""
    import re
    import subprocess

    env = dict(os.environ, CI=os.environ.get("CI", "1"))  # Rerun's command line collects no usage data on CI
    out = subprocess.run(
        [rerun_command(), "rrd", "print", *map(str, paths)], capture_output=True, text=True, env=env, check=True
    ).stdout
    rows: dict[str, int] = {}
    for m in re.finditer(r"with (\d+) rows .*? - (/\S*) - data columns", out):
        rows[m.group(2)] = rows.get(m.group(2), 0) + int(m.group(1))
    return rows


def record_folder(folder: Path, out=None) -> Path | None:
    """Record a finished run folder from what it keeps (its event log, the frames it names, its overlays): for a
    run whose own recorder was not there (``cell calibrate``, which writes the folder itself). Returns the
    recording's path, or None without Rerun (said once)."""
    from vision.frame import Frame

    folder = Path(folder)
    recorder = open_recorder(folder, out=out)
    if recorder is None:
        return None
    try:
        last = (time.time(), 0.0)
        for line in (folder / "events.jsonl").read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a last line cut short
            last = (rec.get("time", last[0]), rec.get("sim_s", last[1]))
            for v in rec.values():
                if isinstance(v, str) and v.startswith("frames/") and v.endswith(".npz") and (folder / v).is_file():
                    frame = Frame.load(folder / v)
                    T = frame.extra.get("T_base_tcp")
                    if T is not None:
                        recorder._put(("tcp", np.asarray(T, float), last[0], last[1]))
                    recorder.frame(Path(v).stem, frame, True, last[1], wall=last[0])
            recorder.event(rec)
        if (folder / "overlays").is_dir():
            import cv2

            for p in sorted((folder / "overlays").glob("*.png"), key=lambda p: p.stat().st_mtime):
                bgr = cv2.imread(str(p))
                if bgr is not None:
                    recorder._put(("image", p.stem, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), last[0], last[1]))
    finally:
        recorder.close()
    return recorder.path
