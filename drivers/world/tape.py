"""A simulated tape laid on a tool, for the simulated laser profiler to scan.

:class:`SimTape`: a tape of ``width_mm`` and ``thickness_mm`` laid along a planned path (a polyline,
mm, base frame) on a tool surface (flat at ``tool_z``, optionally sloped and gently curved), a known
``offset_mm`` to the left of the path, its edges waving (``edge_waviness_mm`` over
``waviness_wavelength_mm``, each edge in its own phase, so the width varies by up to twice that), with
:class:`TapeDefect` s: a gap (no tape), a doubled stretch (twice the thickness), an in-plane buckle
(both edges bulge sideways together over a few mm: a sheared strip, whose width across its local
direction narrows by the cosine of its turn, :meth:`SimTape.width_across_at`) and an out-of-plane
buckle (the tape lifted). Positions along and across the tape are arc length ``s`` along the planned
path and the signed distance ``u`` from it (positive to the left), both in the base x-y plane: the tape
lies on the surface below them (exact on a flat tool, a small approximation on a gently curved one).
Each edge is a linear ramp ``edge_ramp_mm`` wide centred on the true edge (a prepreg's edge is not a
perfect step, and the laser spot has a width), so a profile crosses half the thickness at the edge.

Ground truth stays here; the controller sees the tape only through the profiles.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

DEFECT_KINDS = ("gap", "doubled", "in_plane_buckle", "out_of_plane_buckle")


@dataclass(frozen=True)
class TapeDefect:
    """A defect over ``[s_mm, s_mm + length_mm]`` of arc length along the tape's path.

    ``amount_mm``: the lateral bulge of an in-plane buckle (positive: to the left), the lift of an
    out-of-plane buckle; unused by a gap and a doubled stretch. Buckles have a raised-cosine shape:
    zero at both ends, ``amount_mm`` in the middle.
    """

    kind: str
    s_mm: float
    length_mm: float
    amount_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in DEFECT_KINDS:
            raise ValueError(f"tape defect kind {self.kind!r} is not one of {', '.join(DEFECT_KINDS)}")
        if not self.length_mm > 0:
            raise ValueError(f"tape defect {self.kind}: length_mm must be > 0, got {self.length_mm}")

    @property
    def centre_mm(self) -> float:
        return self.s_mm + self.length_mm / 2.0

    def inside(self, s: np.ndarray) -> np.ndarray:
        return (s >= self.s_mm) & (s <= self.s_mm + self.length_mm)

    def bump(self, s: np.ndarray) -> np.ndarray:
        """The raised cosine: 0 outside and at both ends, 1 in the middle."""
        f = (s - self.s_mm) / self.length_mm
        return np.where(self.inside(s), 0.5 * (1.0 - np.cos(2.0 * np.pi * f)), 0.0)


@dataclass
class SimTape:
    """A tape laid along ``path`` on a tool surface (see the module docstring).

    ``path``: (K, 2) or (K, 3) mm, the planned centre line (its z is not used: the tape lies on the tool).
    The tool surface is ``tool_z + slope . (x, y) - (kxx dx^2 + kyy dy^2) / 2`` with ``(dx, dy)`` from the
    path's first point (``tool_curvature_per_mm = (kxx, kyy)``, 1/radius; keep it gentle). The tape lies
    from ``s = 0`` to the path's end.
    """

    path: np.ndarray
    width_mm: float = 25.4
    thickness_mm: float = 0.18
    offset_mm: float = 0.0
    tool_z: float = 0.0
    tool_slope: tuple[float, float] = (0.0, 0.0)
    tool_curvature_per_mm: tuple[float, float] = (0.0, 0.0)
    edge_waviness_mm: float = 0.0
    waviness_wavelength_mm: float = 150.0
    edge_ramp_mm: float = 0.05
    defects: list[TapeDefect] = field(default_factory=list)
    seed: int = 0

    def to_json(self) -> dict:
        """The tape's parameters (what it is made from: the rest follows), as JSON."""
        d = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        d["path"] = self.path.tolist()
        d["defects"] = [asdict(x) for x in self.defects]
        return d

    @classmethod
    def from_json(cls, d: dict) -> SimTape:
        d = dict(d)
        d["path"] = np.array(d["path"], float)
        d["defects"] = [TapeDefect(**x) for x in d["defects"]]
        d["tool_slope"] = tuple(d["tool_slope"])
        d["tool_curvature_per_mm"] = tuple(d["tool_curvature_per_mm"])
        return cls(**d)

    def __post_init__(self) -> None:
        p = np.asarray(self.path, dtype=float)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 2:
            raise ValueError(f"tape path must be (K >= 2, 2 or 3) points, got shape {p.shape}")
        self.path = p
        self._a = p[:-1, :2]
        seg = p[1:, :2] - p[:-1, :2]
        self._len = np.linalg.norm(seg, axis=1)
        if np.any(self._len < 1e-9):
            raise ValueError("tape path has a zero-length segment (repeated point)")
        self._d = seg / self._len[:, None]
        self._s0 = np.r_[0.0, np.cumsum(self._len)[:-1]]
        self.defects = list(self.defects)
        rng = np.random.default_rng([self.seed, 61])
        self._phase = rng.uniform(0.0, 2.0 * np.pi, 2)  # left, right edge

    # -- geometry ----------------------------------------------------------------------------------
    @property
    def length_mm(self) -> float:
        return float(self._len.sum())

    def surface_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height of the bare tool surface (mm) under base x-y."""
        x0, y0 = self.path[0, :2]
        dx, dy = np.asarray(x, float) - x0, np.asarray(y, float) - y0
        kxx, kyy = self.tool_curvature_per_mm
        sx, sy = self.tool_slope
        return self.tool_z + sx * dx + sy * dy - 0.5 * (kxx * dx**2 + kyy * dy**2)

    def along(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length ``s`` along the path and signed distance ``u`` from it (left positive) of base x-y
        points, each against its nearest path segment (the first and last extended beyond the ends)."""
        x = np.asarray(x, float)
        shape = x.shape
        q = np.stack([x.ravel(), np.asarray(y, float).ravel()], axis=1)  # (n, 2)
        rel = q[:, None, :] - self._a[None]  # (n, K-1, 2)
        t = np.einsum("nkj,kj->nk", rel, self._d)  # along each segment, mm
        u = rel[..., 1] * self._d[None, :, 0] - rel[..., 0] * self._d[None, :, 1]
        if len(self._len) == 1:
            return t[:, 0].reshape(shape), u[:, 0].reshape(shape)
        tc = np.clip(t, 0.0, self._len[None])
        dist = np.hypot(rel[..., 0] - tc * self._d[None, :, 0], rel[..., 1] - tc * self._d[None, :, 1])
        k = np.argmin(dist, axis=1)
        i = np.arange(len(q))
        lo = np.where(k == 0, -np.inf, 0.0)
        hi = np.where(k == len(self._len) - 1, np.inf, self._len[k])
        s = self._s0[k] + np.clip(t[i, k], lo, hi)
        return s.reshape(shape), u[i, k].reshape(shape)

    def point(self, s: np.ndarray, u: np.ndarray | float = 0.0) -> np.ndarray:
        """Base-frame points (..., 3) on the tool surface at arc length ``s`` and lateral ``u`` (left)."""
        s = np.asarray(s, float)
        u = np.broadcast_to(np.asarray(u, float), s.shape)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1)
        d = self._d[k]
        xy = self._a[k] + (s - self._s0[k])[..., None] * d + u[..., None] * np.stack([-d[..., 1], d[..., 0]], -1)
        return np.concatenate([xy, self.surface_z(xy[..., 0], xy[..., 1])[..., None]], axis=-1)

    def direction(self, s: float) -> np.ndarray:
        """Unit x-y direction of the path at arc length ``s``."""
        k = int(np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1))
        return self._d[k].copy()

    # -- truth -------------------------------------------------------------------------------------
    def _lateral(self, s: np.ndarray) -> np.ndarray:
        """The edges' common lateral shift: the offset and in-plane buckles."""
        c = np.full(np.shape(s), float(self.offset_mm))
        for d in self.defects:
            if d.kind == "in_plane_buckle":
                c = c + d.amount_mm * d.bump(s)
        return c

    def _wave(self, s: np.ndarray, side: int) -> np.ndarray:
        if self.edge_waviness_mm == 0.0:
            return np.zeros(np.shape(s))
        return self.edge_waviness_mm * np.sin(2.0 * np.pi * s / self.waviness_wavelength_mm + self._phase[side])

    def left_u(self, s: np.ndarray) -> np.ndarray:
        """Lateral position (mm, left of the path) of the tape's left edge at arc length ``s``."""
        s = np.asarray(s, float)
        return self._lateral(s) + self.width_mm / 2.0 + self._wave(s, 0)

    def right_u(self, s: np.ndarray) -> np.ndarray:
        """Lateral position (mm, left of the path) of the tape's right edge at arc length ``s``."""
        s = np.asarray(s, float)
        return self._lateral(s) - self.width_mm / 2.0 + self._wave(s, 1)

    def width_at(self, s: np.ndarray) -> np.ndarray:
        """True width (mm) across the path at arc length ``s`` (the nominal width and the edges' waviness)."""
        return self.left_u(s) - self.right_u(s)

    def width_across_at(self, s: np.ndarray, ds_mm: float = 0.01) -> np.ndarray:
        """True width (mm) across the tape's LOCAL direction at arc length ``s``: where the centre line turns
        (an in-plane buckle shifts both edges sideways together, a sheared strip), the lateral width times
        the cosine of the centre line's angle to the path."""
        s = np.asarray(s, float)
        slope = (self.centre_offset_at(s + ds_mm) - self.centre_offset_at(s - ds_mm)) / (2.0 * ds_mm)
        return self.width_at(s) / np.sqrt(1.0 + slope**2)

    def centre_offset_at(self, s: np.ndarray) -> np.ndarray:
        """True signed offset (mm, left positive) of the tape's centre from the path at arc length ``s``."""
        return (self.left_u(s) + self.right_u(s)) / 2.0

    def thickness_at(self, s: np.ndarray) -> np.ndarray:
        """Height (mm) of the tape's top above the tool at arc length ``s``: 0 in a gap and off the ends,
        twice the thickness where doubled, lifted in an out-of-plane buckle."""
        s = np.asarray(s, float)
        h = np.full(s.shape, float(self.thickness_mm))
        for d in self.defects:
            if d.kind == "doubled":
                h = np.where(d.inside(s), 2.0 * self.thickness_mm, h)
        for d in self.defects:
            if d.kind == "out_of_plane_buckle":
                h = h + d.amount_mm * d.bump(s)
        for d in self.defects:
            if d.kind == "gap":
                h = np.where(d.inside(s), 0.0, h)
        return np.where((s >= 0.0) & (s <= self.length_mm), h, 0.0)

    def centreline(self, s: np.ndarray) -> np.ndarray:
        """The tape's true centre line (..., 3) at arc length ``s`` (on the tool surface)."""
        s = np.asarray(s, float)
        return self.point(s, self.centre_offset_at(s))

    def edges(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tape's true left and right edge points (..., 3) at arc length ``s``."""
        s = np.asarray(s, float)
        return self.point(s, self.left_u(s)), self.point(s, self.right_u(s))

    def defect_truth(self) -> list[dict]:
        """Where every defect is: kind, arc length interval and its centre on the true centre line."""
        out = []
        for d in self.defects:
            c = self.centreline(np.array(d.centre_mm))
            out.append(
                {
                    "kind": d.kind,
                    "s0_mm": d.s_mm,
                    "s1_mm": d.s_mm + d.length_mm,
                    "x": float(c[0]),
                    "y": float(c[1]),
                    "amount_mm": d.amount_mm,
                }
            )
        return out

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height (mm) of the surface the profiler sees (tool plus tape) under base x-y, vectorised."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        s, u = self.along(x, y)
        e = max(self.edge_ramp_mm, 1e-9)
        inside = np.minimum(self.left_u(s) - u, u - self.right_u(s))
        cover = np.clip(inside / e + 0.5, 0.0, 1.0)
        return self.surface_z(x, y) + self.thickness_at(s) * cover


class TapeLayup:
    """Several tapes on one tool, as the profiler sees them: the highest surface at each point."""

    def __init__(self, tapes: list) -> None:
        self.tapes = tapes

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.max([t.height(x, y) for t in self.tapes], axis=0)
