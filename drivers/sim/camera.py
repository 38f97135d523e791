"""The simulated cameras: render the world from the camera's real pose (on the flange, or fixed).

:class:`SimCamera` sees the scene (parts, chessboard); :class:`SimInspectionCamera` an inspection cell's
draped parts; :class:`SimBedCamera` a printing cell's bed and what was deposited on it.

The frame it returns has ``T_base_cam`` left as identity, as a real camera would: the controller fills
it in from the robot pose and its own calibration, which may be wrong; the sim renders from the truth.
The noise-free view is kept while nothing in view moves, so repeated captures (verification averages three)
only draw new noise. Each has the :class:`~drivers.protocols.Camera` protocol's ``name``, ``serial``, ``K``,
``width`` and ``height`` from the start, and the lifecycle of :mod:`drivers.lifecycle`; a capture takes 1/30 s
of the world's clock.
"""

from __future__ import annotations

import numpy as np

from drivers.lifecycle import Lifecycle
from drivers.world.bed import PrintBed
from drivers.world.render import DepthNoise, Renderer, default_intrinsics
from drivers.world.scene import Scene
from drivers.world.world import SimWorld
from vision.camera import project, project_from_base
from vision.frame import Frame
from vision.poses import invert, transform_points


class SimCamera(Lifecycle):
    """The sim camera of a pick-and-place cell: the scene (parts, chessboard) at the D435's 1280x720 colour
    intrinsics, from the camera's real pose on the flange."""

    name = "sim-camera"
    serial = "SIM-D435-0001"
    device_kind = "camera"

    def __init__(self, world: SimWorld, seed: int = 0, noise: DepthNoise | None = None) -> None:
        self.world = world
        self.seed = seed
        self.noise = noise
        self.K, self.width, self.height = default_intrinsics()
        self.captures = 0
        self._cache: tuple | None = None

    def _in_view(self, scene: Scene, T_base_cam: np.ndarray) -> bytes:
        """What of the world the camera can see, as a key: the poses of the boxes in its view."""
        if not scene.boxes:
            return b""
        K, w, h = self.K, self.width, self.height
        T_cam_base = invert(T_base_cam)
        corners = np.stack([Renderer.box_corners(b) for b in scene.boxes])  # (n, 8, 3)
        uv, z = project(transform_points(T_cam_base, corners.reshape(-1, 3)), K)
        u, v, z = uv[:, 0].reshape(-1, 8), uv[:, 1].reshape(-1, 8), z.reshape(-1, 8)
        front = (z > 1.0).all(axis=1)
        inside = ~front | ((u.max(axis=1) >= 0) & (u.min(axis=1) < w) & (v.max(axis=1) >= 0) & (v.min(axis=1) < h))
        return b"".join(b.T_base_box.tobytes() for b, vis in zip(scene.boxes, inside, strict=True) if vis)

    def capture(self) -> Frame:
        self._require()
        w = self.world
        self.captures += 1
        T_base_cam = w.T_base_cam()
        scene = w.scene
        fault = w.faults.pending("missed_detection", w.part_number)
        hidden = False
        if fault is not None:
            fault.value -= 1
            if fault.value <= 0:
                fault.fired = True
            hidden = True
            scene = Scene(boxes=[], chessboard=w.scene.chessboard, table_z=w.scene.table_z)
        key = (hidden, T_base_cam.tobytes(), self._in_view(scene, T_base_cam))
        if self._cache is None or self._cache[0] != key:
            renderer = Renderer(scene)
            self._cache = (key, renderer, renderer.render_clean(T_base_cam))
        _, renderer, clean = self._cache
        render = renderer.apply_noise(
            clean, self.noise, seed=self.seed * 1_000_003 + self.captures, timestamp=w.clock_s
        )
        w.clock_s += 1.0 / 30.0
        f = render.frame
        return as_captured(f, self.serial, self.captures)


class SimInspectionCamera(Lifecycle):
    """The sim camera of an inspection cell: the draped parts (:mod:`drivers.world.textile`) rendered with their
    textiles when one is in view, else the cell as :class:`SimCamera` renders it (the chessboard, for the
    hand-eye calibration), both at the profile's intrinsics. Eye-in-hand, it renders from the camera's real
    pose on the flange; a fixed camera (``T_base_cam``) from where it stands."""

    name = "sim-inspection-camera"
    serial = "SIM-D435-0002"
    device_kind = "camera"

    def __init__(
        self,
        world: SimWorld,
        K: np.ndarray,
        width: int,
        height: int,
        seed: int = 0,
        T_base_cam: np.ndarray | None = None,
        noise: DepthNoise | None = None,
    ) -> None:
        self.world, self.K, self.width, self.height = world, np.asarray(K, float), int(width), int(height)
        self.seed = seed
        self.fixed = None if T_base_cam is None else np.asarray(T_base_cam, float)
        self.noise = noise
        self.captures = 0

    def _sees_a_part(self, T_base_cam: np.ndarray) -> bool:
        parts = getattr(self.world.textile, "parts", [])
        if not parts:
            return False
        centres = np.array([p.T_base_part[:3, 3] for p in parts])
        uv, z = project(transform_points(invert(T_base_cam), centres), self.K)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return bool(np.any(inside))

    def capture(self) -> Frame:
        self._require()
        w = self.world
        self.captures += 1
        T_base_cam = self.fixed if self.fixed is not None else w.T_base_cam()
        seed = self.seed * 1_000_003 + self.captures
        if self._sees_a_part(T_base_cam):
            f = w.textile.render(
                T_base_cam, self.K, self.width, self.height, noise=self.noise, rng=seed, timestamp=w.clock_s
            )
        else:
            f = (
                Renderer(w.scene)
                .render(T_base_cam, self.K, self.width, self.height, noise=self.noise, seed=seed, timestamp=w.clock_s)
                .frame
            )
        w.clock_s += 1.0 / 30.0
        return as_captured(f, self.serial, self.captures)


def as_captured(f: Frame, serial: str, number: int) -> Frame:
    """A rendered frame as a camera hands it over: ``T_base_cam`` left as identity (the controller fills it
    in from the robot pose and its own calibration), with the camera's serial and frame counter."""
    return Frame(
        depth_mm=f.depth_mm,
        color=f.color,
        K=f.K,
        T_base_cam=np.eye(4),
        timestamp=f.timestamp,
        serial=serial,
        frame_number=number,
    )


class SimBedCamera(Lifecycle):
    """The eye-in-hand colour camera of a printing cell, seeing the bed (and the chessboard when in view).

    The bed and its deposit are drawn by :meth:`PrintBed.render`; where the chessboard is in view (for
    calibration) the frame comes from the scene renderer instead, with the bed's plane as its table.
    """

    name = "sim-bed-camera"
    serial = "SIM-PRINT-CAM-0001"
    device_kind = "camera"

    def __init__(self, world: SimWorld, bed: PrintBed, K: np.ndarray, width: int, height: int, seed: int = 0) -> None:
        self.world, self.bed = world, bed
        self.K, self.width, self.height = np.asarray(K, float), int(width), int(height)
        self.seed = seed
        self.captures = 0

    def _sees_chessboard(self, T_base_cam: np.ndarray) -> bool:
        board = self.world.scene.chessboard
        if board is None:
            return False
        cols, rows = board.pattern
        corners = np.array([[0, 0, 0], [cols - 1, 0, 0], [0, rows - 1, 0], [cols - 1, rows - 1, 0]], float)
        p = (board.T_base_board @ np.column_stack([corners * board.square_mm, np.ones(4)]).T).T[:, :3]
        uv, z = project_from_base(p, self.K, T_base_cam)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)
        return bool(np.all(z > 0) and np.any(inside))

    def capture(self) -> Frame:
        self._require()
        self.captures += 1
        T = self.world.T_base_cam()
        rng = np.random.default_rng([self.seed, self.captures])
        if self._sees_chessboard(T):
            r = Renderer(self.world.scene).render(
                T, K=self.K, width=self.width, height=self.height, seed=self.seed * 7919 + self.captures
            )
            color, depth = r.frame.color, r.frame.depth_mm
        else:
            color, depth = self.bed.render(self.K, T, self.width, self.height, rng)
        self.world.clock_s += 1.0 / 30.0
        return Frame(
            depth_mm=depth,
            color=color,
            K=self.K,
            T_base_cam=np.eye(4),
            timestamp=self.world.clock_s,
            serial=self.serial,
            frame_number=self.captures,
        )
