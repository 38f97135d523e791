"""The simulated print bed: beads deposited along the TCP path, and what a camera sees of them.

Ground truth stays here; the controller sees the bed only through the camera image.

- :class:`PrintBed`: a blue bed (as in the paper) in the base frame, with two coverage rasters at
  0.1 mm: the print deposited in this run and leftover filament strands from earlier prints (the
  paper could not tell them from the print: same filament, same colour). The bed can be shifted and
  turned (``bed_shift``; the turn about base z through the bed's centre), and everything on it moves with it.
- :meth:`PrintBed.deposit` lays a bead along a straight nozzle path: its width follows from the
  filament fed per mm of path (the bead's cross-section is the filament's, ``pi d^2 / 4``, spread
  over ``bead_height_mm``), varies along the path (``width_noise``), has under-extrusion gaps
  (``gap_probability_per_mm``) and can drift sideways (``drift_mm_per_m``).
- :meth:`PrintBed.render` draws the bed and the deposit into a colour image from a camera pose, under
  mixed lighting (a daylight gradient and a warm artificial spot, fixed per bed), with lens blur and
  noise. Beads are drawn on the bed plane (their height, about 1 mm, is not modelled in the image).

The simulated extruder (:class:`drivers.sim.extruder.SimExtruder`) deposits on it as the robot moves; the
simulated print camera (:class:`drivers.sim.camera.SimBedCamera`) renders it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from vision.poses import invert

BED_RGB = (38, 88, 196)
FILAMENT_RGB = (238, 234, 224)
TABLE_RGB = (70, 70, 74)
FILAMENT_DIAMETER_MM = 1.75


@dataclass
class Bead:
    """Truth of one deposited stretch: bed x-y (mm) from ``p0`` to ``p1``, its width, and its line."""

    p0: tuple[float, float]
    p1: tuple[float, float]
    width_mm: float
    line: int
    move: int = 0  # the extruding move that laid it


@dataclass
class PrintBed:
    """The bed (see the module docstring). ``T_base_bed``: nominal pose; ``shift_mm``: how far it has moved (base
    x-y) and ``rotation_deg`` how far it has turned (about base z through its nominal centre, before the shift)."""

    T_base_bed: np.ndarray
    size_mm: tuple[float, float] = (400.0, 300.0)
    raster_mm: float = 0.1
    bead_height_mm: float = 0.9
    width_noise: float = 0.04
    gap_probability_per_mm: float = 0.002
    drift_mm_per_m: float = 0.0
    seed: int = 0
    shift_mm: np.ndarray = field(default_factory=lambda: np.zeros(2))
    rotation_deg: float = 0.0
    beads: list[Bead] = field(default_factory=list)
    extruded_path_mm: float = 0.0
    leftovers: int = 0  # strands of earlier prints laid by add_leftovers

    def __post_init__(self) -> None:
        self.T_base_bed = np.asarray(self.T_base_bed, float)
        nx = int(round(self.size_mm[0] / self.raster_mm))
        ny = int(round(self.size_mm[1] / self.raster_mm))
        self.new = np.zeros((ny, nx), np.uint8)  # coverage 0-255 of this run's print
        self.old = np.zeros((ny, nx), np.uint8)  # leftover strands
        self._rng = np.random.default_rng([self.seed, 31])
        self._drift = 0.0
        self._light = self._lighting()

    # -- saving ------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        """The bed as JSON: its parameters, where it has moved, every bead, and its random state (the
        rasters are redrawn from them)."""
        return {
            "T_base_bed": self.T_base_bed.tolist(),
            "size_mm": list(self.size_mm),
            "raster_mm": self.raster_mm,
            "bead_height_mm": self.bead_height_mm,
            "width_noise": self.width_noise,
            "gap_probability_per_mm": self.gap_probability_per_mm,
            "drift_mm_per_m": self.drift_mm_per_m,
            "seed": self.seed,
            "shift_mm": self.shift_mm.tolist(),
            "rotation_deg": self.rotation_deg,
            "extruded_path_mm": self.extruded_path_mm,
            "leftovers": self.leftovers,
            "beads": [asdict(b) for b in self.beads],
            "drift": self._drift,
            "rng": self._rng.bit_generator.state,
        }

    @classmethod
    def from_json(cls, d: dict) -> PrintBed:
        keys = ("raster_mm", "bead_height_mm", "width_noise", "gap_probability_per_mm", "drift_mm_per_m", "seed")
        bed = cls(np.array(d["T_base_bed"], float), tuple(d["size_mm"]), **{k: d[k] for k in keys})
        bed.add_leftovers(d["leftovers"])  # the first draws of the bed's generator: the same strands again
        for b in d["beads"]:
            bead = Bead(tuple(b["p0"]), tuple(b["p1"]), b["width_mm"], b["line"], b["move"])
            bed._capsule(bed.new, np.array(bead.p0), np.array(bead.p1), bead.width_mm)
            bed.beads.append(bead)
        bed.shift_mm = np.array(d["shift_mm"], float)
        bed.rotation_deg = float(d.get("rotation_deg", 0.0))
        bed.extruded_path_mm = d["extruded_path_mm"]
        bed._drift = d["drift"]
        bed._rng.bit_generator.state = d["rng"]
        return bed

    # -- frames ------------------------------------------------------------------------------------
    def T_base_bed_actual(self) -> np.ndarray:
        """Where the bed really is: the nominal pose turned by ``rotation_deg`` about base z through the bed's
        nominal centre, then moved by ``shift_mm`` in the base x-y."""
        T = self.T_base_bed.copy()
        if self.rotation_deg:
            th = np.radians(self.rotation_deg)
            c, s = np.cos(th), np.sin(th)
            R = np.array([[c, -s], [s, c]])
            centre = (self.T_base_bed @ np.array([self.size_mm[0] / 2, self.size_mm[1] / 2, 0.0, 1.0]))[:2]
            M = np.eye(4)
            M[:2, :2] = R
            M[:2, 3] = centre - R @ centre
            T = M @ T
        T[:2, 3] += self.shift_mm
        return T

    def to_bed(self, p_base: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) to bed x-y (N, 2) on the real bed."""
        p = np.atleast_2d(np.asarray(p_base, float))
        q = (invert(self.T_base_bed_actual()) @ np.column_stack([p, np.ones(len(p))]).T).T
        return q[:, :2]

    # -- deposition --------------------------------------------------------------------------------
    def width_from_feed(self, feed_mm: float, path_mm: float) -> float:
        """Bead width (mm) when ``feed_mm`` of filament is laid over ``path_mm`` of path."""
        if path_mm <= 0:
            return 0.0
        area = np.pi * FILAMENT_DIAMETER_MM**2 / 4.0 * feed_mm / path_mm
        return float(area / self.bead_height_mm)

    def deposit(self, p0_base: np.ndarray, p1_base: np.ndarray, feed_mm: float, line: int, move: int = 0) -> float:
        """Lay the bead of ``feed_mm`` of filament along the nozzle path p0 -> p1 (base frame, mm).

        Returns the mean width laid (mm); stretches of about 2 mm get their own width (noise), some are
        gaps (under-extrusion), and the whole bead may drift sideways.
        """
        a, b = self.to_bed(np.array([p0_base, p1_base]))
        length = float(np.linalg.norm(b - a))
        if length < 1e-6 or feed_mm <= 0:
            return 0.0
        w_nominal = self.width_from_feed(feed_mm, length)
        d = (b - a) / length
        normal = np.array([-d[1], d[0]])
        n = max(1, int(np.ceil(length / 2.0)))
        widths = []
        gap_left = 0.0
        for k in range(n):
            s0, s1 = k * length / n, (k + 1) * length / n
            step = s1 - s0
            self._drift += self.drift_mm_per_m * step / 1000.0
            if gap_left > 0.0:
                gap_left -= step
                continue
            if self._rng.random() < self.gap_probability_per_mm * step:
                gap_left = float(self._rng.uniform(1.0, 3.0))
                continue
            w = max(0.2, w_nominal * (1.0 + self.width_noise * float(self._rng.normal())))
            q0 = a + d * s0 + normal * self._drift
            q1 = a + d * s1 + normal * self._drift
            self._capsule(self.new, q0, q1, w)
            self.beads.append(Bead(tuple(q0), tuple(q1), w, line, move))
            widths.append(w)
        self.extruded_path_mm += length
        return float(np.mean(widths)) if widths else 0.0

    def _capsule(self, raster: np.ndarray, q0: np.ndarray, q1: np.ndarray, width: float) -> None:
        """Anti-aliased coverage of a stroke of ``width`` from q0 to q1 (bed mm) into ``raster``."""
        r = self.raster_mm
        half = width / 2.0
        lo = np.floor((np.minimum(q0, q1) - half) / r).astype(int) - 1
        hi = np.ceil((np.maximum(q0, q1) + half) / r).astype(int) + 2
        ny, nx = raster.shape
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], nx), min(hi[1], ny)
        if x0 >= x1 or y0 >= y1:
            return
        xs = (np.arange(x0, x1) + 0.5) * r
        ys = (np.arange(y0, y1) + 0.5) * r
        X, Y = np.meshgrid(xs, ys)
        seg = q1 - q0
        L2 = float(seg @ seg)
        t = np.clip(((X - q0[0]) * seg[0] + (Y - q0[1]) * seg[1]) / max(L2, 1e-12), 0.0, 1.0)
        dist = np.hypot(X - (q0[0] + t * seg[0]), Y - (q0[1] + t * seg[1]))
        cov = np.clip((half - dist) / r + 0.5, 0.0, 1.0)
        win = raster[y0:y1, x0:x1]
        np.maximum(win, np.round(cov * 255).astype(np.uint8), out=win)

    def add_leftovers(self, n: int = 6, width_mm: tuple[float, float] = (1.6, 2.8)) -> None:
        """Leftover strands of earlier prints: ``n`` wavy strands lying anywhere on the bed."""
        w_bed, h_bed = self.size_mm
        self.leftovers += n
        for _ in range(n):
            p = np.array([self._rng.uniform(0.1, 0.9) * w_bed, self._rng.uniform(0.1, 0.9) * h_bed])
            heading = self._rng.uniform(0, 2 * np.pi)
            w = float(self._rng.uniform(*width_mm))
            for _k in range(int(self._rng.integers(10, 40))):
                heading += float(self._rng.normal(0.0, 0.25))
                q = p + 2.0 * np.array([np.cos(heading), np.sin(heading)])
                self._capsule(self.old, p, q, w)
                p = q

    def shift(self, dx_mm, dy_mm: float = 0.0, rotation_deg: float = 0.0) -> None:
        """The bed moves by (dx, dy) in base x-y and turns by ``rotation_deg`` about base z through its centre
        (everything on it moves with it). ``dx_mm`` may be the whole motion, (dx, dy, deg), as a
        ``bed_shift=DX,DY,DEG`` fault gives it."""
        if np.ndim(dx_mm) == 1:
            dx_mm, dy_mm, rotation_deg = (float(v) for v in dx_mm)
        # a turn about the centre where the bed is now, then the move: the centre it turns about moves with
        # the shift, so the turns add up and so do the moves
        self.rotation_deg = self.rotation_deg + float(rotation_deg)
        self.shift_mm = self.shift_mm + np.array([dx_mm, dy_mm], float)

    # -- what a camera sees -------------------------------------------------------------------------
    def _lighting(self) -> np.ndarray:
        """Mixed lighting over the bed: RGB gain (40 x 30 samples over the bed), fixed by the seed."""
        gy, gx = np.mgrid[0:30, 0:40].astype(np.float32)
        gx /= 39.0
        gy /= 29.0
        rng = np.random.default_rng([self.seed, 37])
        angle = rng.uniform(0, 2 * np.pi)
        grad = 0.75 + 0.3 * (np.cos(angle) * (gx - 0.5) + np.sin(angle) * (gy - 0.5))
        sx, sy = rng.uniform(0.2, 0.8, 2)
        spot = 0.35 * np.exp(-((gx - sx) ** 2 + (gy - sy) ** 2) / 0.05)
        day = np.stack([grad * 0.95, grad * 1.0, grad * 1.08], axis=-1)  # cool
        lamp = np.stack([spot * 1.1, spot * 0.95, spot * 0.7], axis=-1)  # warm
        return (day + lamp).astype(np.float32)

    def image_from_bed(
        self, K: np.ndarray, T_base_cam: np.ndarray, sx_mm: float, sy_mm: float | None = None
    ) -> np.ndarray:
        """Homography from the pixels of a bed raster (``sx_mm`` by ``sy_mm`` a pixel, centres at
        (i + 0.5) times that) to image pixels."""
        sy_mm = sx_mm if sy_mm is None else sy_mm
        T_cam_bed = invert(np.asarray(T_base_cam, float)) @ self.T_base_bed_actual()
        P = np.asarray(K, float) @ np.column_stack([T_cam_bed[:3, 0], T_cam_bed[:3, 1], T_cam_bed[:3, 3]])
        return P @ np.array([[sx_mm, 0, 0.5 * sx_mm], [0, sy_mm, 0.5 * sy_mm], [0, 0, 1.0]])

    def render(
        self, K: np.ndarray, T_base_cam: np.ndarray, width: int, height: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """The colour image (uint8 RGB) and the depth (mm, float32) a camera at ``T_base_cam`` sees."""
        size = (width, height)
        flags = cv2.INTER_LINEAR
        H = self.image_from_bed(K, T_base_cam, self.raster_mm)
        cover = np.maximum(self.new, self.old)
        c = cv2.warpPerspective(cover, H, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        w_bed, h_bed = self.size_mm
        on_bed = cv2.warpPerspective(
            np.full((30, 40), 255, np.uint8),
            self.image_from_bed(K, T_base_cam, w_bed / 40, h_bed / 30),
            size,
            flags=cv2.INTER_NEAREST,
            borderValue=0,
        )
        Hl = self.image_from_bed(K, T_base_cam, w_bed / 40, h_bed / 30)
        light = cv2.warpPerspective(self._light, Hl, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        f = (c.astype(np.float32) / 255.0)[..., None]
        base = np.where((on_bed > 0)[..., None], np.float32(BED_RGB), np.float32(TABLE_RGB))
        rgb = (base * (1.0 - f) + np.float32(FILAMENT_RGB) * f) * light
        rgb = cv2.GaussianBlur(rgb, (0, 0), 0.7)
        rgb += rng.normal(0.0, 3.0, rgb.shape).astype(np.float32)
        color = np.clip(rgb, 0, 255).astype(np.uint8)
        depth = self._plane_depth(K, T_base_cam, width, height)
        return color, depth

    def _plane_depth(self, K: np.ndarray, T_base_cam: np.ndarray, width: int, height: int) -> np.ndarray:
        """Depth (z in the camera, mm) of the bed plane at every pixel; 0 where the ray misses it."""
        T_cam_bed = invert(np.asarray(T_base_cam, float)) @ self.T_base_bed_actual()
        n, p0 = T_cam_bed[:3, 2], T_cam_bed[:3, 3]
        u = (np.arange(width) - K[0, 2]) / K[0, 0]
        v = (np.arange(height) - K[1, 2]) / K[1, 1]
        denom = n[0] * u[None, :] + n[1] * v[:, None] + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (n @ p0) / denom
        return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)

    # -- truth for scoring --------------------------------------------------------------------------
    def truth_on_grid(
        self,
        origin_mm: tuple[float, float],
        cell_mm: float,
        shape: tuple[int, int],
        T_base_grid: np.ndarray | None = None,
    ) -> np.ndarray:
        """Fraction of each cell covered by this run's print (4 x 4 samples a cell), for a grid laid in the
        frame ``T_base_grid`` (default: the nominal bed frame); the material sits on the real bed."""
        ny, nx = shape
        k = 4
        sub = (np.arange(k) + 0.5) / k
        xs = origin_mm[0] + (np.arange(nx)[:, None] + sub[None, :]).reshape(-1) * cell_mm
        ys = origin_mm[1] + (np.arange(ny)[:, None] + sub[None, :]).reshape(-1) * cell_mm
        X, Y = np.meshgrid(xs, ys)
        frame = self.T_base_bed if T_base_grid is None else np.asarray(T_base_grid, float)
        A = invert(self.T_base_bed_actual()) @ frame  # grid frame -> real bed frame (a rigid map in the plane)
        bx = A[0, 0] * X + A[0, 1] * Y + A[0, 3]
        by = A[1, 0] * X + A[1, 1] * Y + A[1, 3]
        mx = (bx / self.raster_mm - 0.5).astype(np.float32)
        my = (by / self.raster_mm - 0.5).astype(np.float32)
        samples = cv2.remap(self.new, mx, my, cv2.INTER_LINEAR, borderValue=0).astype(np.float32) / 255.0
        return samples.reshape(ny, k, nx, k).mean(axis=(1, 3))

    def mean_width_mm(self) -> float:
        """Length-weighted mean width of everything deposited."""
        if not self.beads:
            return 0.0
        lengths = np.array([np.hypot(b.p1[0] - b.p0[0], b.p1[1] - b.p0[1]) for b in self.beads])
        widths = np.array([b.width_mm for b in self.beads])
        return float((lengths * widths).sum() / max(lengths.sum(), 1e-9))
