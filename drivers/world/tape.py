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


MOULD_KINDS = ("plane", "cylinder", "dome", "saddle")


@dataclass(frozen=True)
class Mould:
    """A tool surface in the base frame, an explicit height ``z(x, y)`` (mm).

    ``kind``: ``"plane"``; ``"cylinder"`` of ``radius_mm`` whose axis runs through ``origin`` along
    ``axis_deg`` (from base x, in the x-y plane); ``"dome"`` (a sphere of ``radius_mm`` whose top is at
    ``origin``); ``"saddle"`` ``z = xi^2 / 2 radius_along_mm - eta^2 / 2 radius_mm`` (``xi`` along the axis,
    ``eta`` across it). A positive radius is convex (the surface falls away from ``origin``), a negative one
    concave. ``slope``: a tilt added to all of them, ``dz/dx, dz/dy``.
    """

    kind: str = "plane"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius_mm: float = 0.0
    radius_along_mm: float = 0.0
    axis_deg: float = 0.0
    slope: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in MOULD_KINDS:
            raise ValueError(f"mould kind {self.kind!r} is not one of {', '.join(MOULD_KINDS)}")
        if self.kind in ("cylinder", "dome", "saddle") and abs(self.radius_mm) < 1.0:
            raise ValueError(f"a {self.kind} mould needs |radius_mm| >= 1, got {self.radius_mm}")
        if self.kind == "saddle" and abs(self.radius_along_mm) < 1.0:
            raise ValueError(f"a saddle mould needs |radius_along_mm| >= 1, got {self.radius_along_mm}")

    def _local(self, x, y):
        c, s = np.cos(np.radians(self.axis_deg)), np.sin(np.radians(self.axis_deg))
        dx, dy = np.asarray(x, float) - self.origin[0], np.asarray(y, float) - self.origin[1]
        return dx, dy, c * dx + s * dy, -s * dx + c * dy, c, s

    def z_and_gradient(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The height and its gradient ``(dz/dx, dz/dy)`` at base x-y."""
        dx, dy, xi, eta, c, s = self._local(x, y)
        r = self.radius_mm
        sg = 1.0 if r > 0 else -1.0
        if self.kind == "plane":
            z, gx, gy = np.zeros_like(dx), np.zeros_like(dx), np.zeros_like(dx)
        elif self.kind == "cylinder":
            q = np.clip(eta, -0.999 * abs(r), 0.999 * abs(r))
            root = np.sqrt(r * r - q * q)
            z = -sg * (abs(r) - root)
            dq = -sg * q / root
            gx, gy = -s * dq, c * dq
        elif self.kind == "dome":
            rho2 = np.minimum(dx * dx + dy * dy, (0.999 * r) ** 2)
            root = np.sqrt(r * r - rho2)
            z = -sg * (abs(r) - root)
            gx, gy = -sg * dx / root, -sg * dy / root
        else:
            z = xi * xi / (2.0 * self.radius_along_mm) - eta * eta / (2.0 * r)
            dxi, deta = xi / self.radius_along_mm, -eta / r
            gx, gy = c * dxi - s * deta, s * dxi + c * deta
        sx, sy = self.slope
        return self.origin[2] + z + sx * dx + sy * dy, gx + sx, gy + sy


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
    mould: Mould | None = None

    def to_json(self) -> dict:
        """The tape's parameters (what it is made from: the rest follows), as JSON."""
        d = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        d["path"] = self.path.tolist()
        d["defects"] = [asdict(x) for x in self.defects]
        d["mould"] = None if self.mould is None else asdict(self.mould)
        return d

    @classmethod
    def from_json(cls, d: dict) -> SimTape:
        d = dict(d)
        d["path"] = np.array(d["path"], float)
        d["defects"] = [TapeDefect(**x) for x in d["defects"]]
        d["tool_slope"] = tuple(d["tool_slope"])
        d["tool_curvature_per_mm"] = tuple(d["tool_curvature_per_mm"])
        m = d.get("mould")
        if m is not None:
            m = dict(m)
            m["origin"], m["slope"] = tuple(m["origin"]), tuple(m["slope"])
            d["mould"] = Mould(**m)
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
        if self.mould is not None:
            return self.mould.z_and_gradient(x, y)[0]
        x0, y0 = self.path[0, :2]
        dx, dy = np.asarray(x, float) - x0, np.asarray(y, float) - y0
        kxx, kyy = self.tool_curvature_per_mm
        sx, sy = self.tool_slope
        return self.tool_z + sx * dx + sy * dy - 0.5 * (kxx * dx**2 + kyy * dy**2)

    def along(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length ``s`` along the path and signed distance ``u`` from it (left positive) of base x-y
        points, each against its nearest path segment (the first and last extended beyond the ends); on a
        :class:`Mould` ``u`` is the length along the surface across the path (:meth:`across_arc`)."""
        s, u, k = self._along_xy(x, y)
        if self.mould is None:
            return s, u
        return s, self._arc(s, u, k)

    def _foot(self, s: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The path's point (..., 2) at arc length ``s`` on segment ``k`` and its left normal there."""
        d = self._d[k]
        return self._a[k] + (s - self._s0[k])[..., None] * d, np.stack([-d[..., 1], d[..., 0]], -1)

    def _arc(self, s: np.ndarray, u_xy: np.ndarray, k: np.ndarray) -> np.ndarray:
        """The length along the mould's surface from the path's point at ``s`` to ``u_xy`` (mm in x-y)
        across it (Gauss-Legendre, 8 nodes)."""
        p0, m = self._foot(s, k)
        xg, wg = np.polynomial.legendre.leggauss(8)
        out = np.zeros(np.shape(u_xy))
        for xk, wk in zip(xg, wg, strict=True):
            q = p0 + (0.5 * u_xy * (1.0 + xk))[..., None] * m
            _, gx, gy = self.mould.z_and_gradient(q[..., 0], q[..., 1])
            out += wk * np.sqrt(1.0 + (gx * m[..., 0] + gy * m[..., 1]) ** 2)
        return 0.5 * u_xy * out

    def _xy_offset(self, s: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The x-y distance across the path at ``s`` whose length along the surface is ``u`` (Newton)."""
        s = np.asarray(s, float)
        u = np.broadcast_to(np.asarray(u, float), s.shape)
        if self.mould is None:
            return np.array(u, float)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1)
        v = np.array(u, float)
        for _ in range(4):
            a = self._arc(s, v, k)
            a1 = self._arc(s, v + 1e-4, k)
            v = v - (a - u) / np.maximum((a1 - a) / 1e-4, 1e-3)
        return v

    def _along_xy(self, x, y):
        x = np.asarray(x, float)
        shape = x.shape
        q = np.stack([x.ravel(), np.asarray(y, float).ravel()], axis=1)  # (n, 2)
        rel = q[:, None, :] - self._a[None]  # (n, K-1, 2)
        t = np.einsum("nkj,kj->nk", rel, self._d)  # along each segment, mm
        u = rel[..., 1] * self._d[None, :, 0] - rel[..., 0] * self._d[None, :, 1]
        if len(self._len) == 1:
            return t[:, 0].reshape(shape), u[:, 0].reshape(shape), np.zeros(shape, int)
        tc = np.clip(t, 0.0, self._len[None])
        dist = np.hypot(rel[..., 0] - tc * self._d[None, :, 0], rel[..., 1] - tc * self._d[None, :, 1])
        k = np.argmin(dist, axis=1)
        i = np.arange(len(q))
        lo = np.where(k == 0, -np.inf, 0.0)
        hi = np.where(k == len(self._len) - 1, np.inf, self._len[k])
        s = self._s0[k] + np.clip(t[i, k], lo, hi)
        return s.reshape(shape), u[i, k].reshape(shape), k.reshape(shape)

    def point(self, s: np.ndarray, u: np.ndarray | float = 0.0) -> np.ndarray:
        """Base-frame points (..., 3) on the tool surface at arc length ``s`` and lateral ``u`` (left)."""
        s = np.asarray(s, float)
        u = self._xy_offset(s, np.broadcast_to(np.asarray(u, float), s.shape))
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

    def centre_offset_xy_at(self, s: np.ndarray) -> np.ndarray:
        """True signed x-y distance (mm, left positive) of the tape's centre from the path at ``s`` (on a
        curved or tilted mould the x-y projection of :meth:`centre_offset_at`)."""
        s = np.asarray(s, float)
        return self._xy_offset(s, self.centre_offset_at(s))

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

    def layer(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The tape's own thickness (mm, along the surface's normal) at base x-y: 0 off it."""
        s, u = self.along(np.asarray(x, float), np.asarray(y, float))
        e = max(self.edge_ramp_mm, 1e-9)
        inside = np.minimum(self.left_u(s) - u, u - self.right_u(s))
        cover = np.clip(inside / e + 0.5, 0.0, 1.0)
        return self.thickness_at(s) * cover

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height (mm) of the surface the profiler sees (tool plus tape) under base x-y, vectorised."""
        return stacked_height(self.surface_gradient, [self], x, y)

    def surface_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The bare tool's height and gradient at base x-y (the gradient is 0 on the old quadratic tool: a
        layer there lies vertically over its footprint, as it always did)."""
        if self.mould is not None:
            return self.mould.z_and_gradient(x, y)
        z = self.surface_z(x, y)
        return z, np.zeros_like(z), np.zeros_like(z)


def stacked_height(surface, tapes: list, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The top of ``tapes`` laid one over another on ``surface`` (``(z, dz/dx, dz/dy)`` of x-y): each layer's
    thickness along the tool's normal, every layer read at the point's foot on the tool. The stack's height
    ``h`` over the point's foot is solved for by Newton steps on ``h - H(foot(h))`` (its slope by a
    difference: at an edge the thickness changes fast across its ramp)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z, gx, gy = surface(x, y)
    if not (np.any(gx) or np.any(gy)):  # a level tool (or the old one): the layers lie straight above
        return z + np.sum([t.layer(x, y) for t in tapes], axis=0)
    g2 = 1.0 + gx * gx + gy * gy
    root = np.sqrt(g2)

    def stack(h):  # the stack's vertical height over (x, y) read at the foot of a point h above it
        fx, fy = x + h * gx / g2, y + h * gy / g2
        return root * np.sum([t.layer(fx, fy) for t in tapes], axis=0)

    h = stack(np.zeros(np.shape(z)))
    for _ in range(3):
        f = h - stack(h)
        df = 1.0 - (stack(h + 1e-3) - stack(h)) / 1e-3
        h = h - f / np.where(np.abs(df) > 0.1, df, 0.1)
    return z + h


@dataclass
class SimPly:
    """A ply of tows laid straight across a region (a ply below the courses): tows ``width_mm`` wide with
    ``gap_mm`` between them, along ``angle_deg`` (from base x) through ``origin`` (x, y) shifted ``phase_mm``
    across; positions across in the x-y plane (a small approximation on a curved tool)."""

    origin: tuple[float, float]
    angle_deg: float
    width_mm: float = 6.35
    gap_mm: float = 1.0
    thickness_mm: float = 0.18
    phase_mm: float = 0.0
    edge_ramp_mm: float = 0.05

    def layer(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        a = np.radians(self.angle_deg)
        q = -(np.asarray(x, float) - self.origin[0]) * np.sin(a) + (np.asarray(y, float) - self.origin[1]) * np.cos(a)
        pitch = self.width_mm + self.gap_mm
        m = np.mod(q + self.phase_mm, pitch)
        e = max(self.edge_ramp_mm, 1e-9)

        def cover(v):
            return np.clip(np.minimum(v, self.width_mm - v) / e + 0.5, 0.0, 1.0)

        return self.thickness_mm * (cover(m) + cover(m - pitch))

    def to_json(self) -> dict:
        return asdict(self)


class TapeLayup:
    """Several tapes on one tool (the last's: the course scanned), as the profiler sees them: each laid over
    those before it (thicknesses add where they overlap). ``laid``: how many of them are laid so far (all unless told);
    :meth:`lay_for` lays those up to the one a scan starting at x-y is over (a course is scanned just after
    it is laid: later ones are not there yet)."""

    def __init__(self, tapes: list) -> None:
        self.tapes = tapes
        self.laid = len(tapes)

    def lay_for(self, x: float, y: float) -> int:
        """Lay the tapes up to the one whose path starts nearest x-y (mm; the last of those as near within
        1 mm); returns how many are laid. Tapes without a path (a :class:`SimPly`) are always laid."""
        d = np.array([float(np.hypot(*(t.path[0, :2] - (x, y)))) if hasattr(t, "path") else np.inf for t in self.tapes])
        if np.isfinite(d).any():
            self.laid = int(np.flatnonzero(d <= d.min() + 1.0)[-1]) + 1
        return self.laid

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return stacked_height(self.tapes[-1].surface_gradient, self.tapes[: self.laid], x, y)


@dataclass
class Layup:
    """A randomised layup around one course (:func:`random_layup`): the ``surface`` the profiler sees (all of
    it laid), the scanned ``course``, its neighbours in the same ply (``left``, ``right``: None where there is
    none) and the tapes of a ply ``below`` it (at ``below_deg`` to the course)."""

    surface: TapeLayup
    course: SimTape
    left: SimTape | None
    right: SimTape | None
    below: list[SimPly]
    below_deg: float | None
    mould: Mould

    def gap_at(self, s: np.ndarray, side: str) -> np.ndarray:
        """The true gap (mm along the surface; negative: an overlap) to the neighbour on ``side`` at ``s``
        (NaN where there is none)."""
        s = np.asarray(s, float)
        if side == "left":
            return np.full(s.shape, np.nan) if self.left is None else self.left.right_u(s) - self.course.left_u(s)
        return np.full(s.shape, np.nan) if self.right is None else self.course.right_u(s) - self.right.left_u(s)

    def describe(self) -> dict:
        m = self.mould
        return {
            "mould": m.kind,
            "radius_mm": m.radius_mm,
            "radius_along_mm": m.radius_along_mm,
            "axis_deg": round(m.axis_deg, 1),
            "tilt_deg": round(float(np.degrees(np.arctan(np.hypot(*m.slope)))), 2),
            "gap_left_mm": None if self.left is None else round(float(self.gap_at(np.array(50.0), "left")), 3),
            "gap_right_mm": None if self.right is None else round(float(self.gap_at(np.array(50.0), "right")), 3),
            "below_deg": self.below_deg,
        }


def random_layup(seed: int, length_mm: float = 110.0, kind: str | None = None) -> Layup:
    """A course of 25.4 x 0.18 mm laid ``length_mm`` along a straight path at a random heading on a random
    mould (``kind`` or any of :data:`MOULD_KINDS`: tilted up to 15 degrees, radii 100 to 600 mm convex or
    concave, the cylinder's axis along, across or oblique to the course), a random offset and edge
    waviness, with, each at random, a neighbouring course on either side (a gap of 0.05 to 1.5 mm or an
    overlap of 0.1 to 1.5 mm, its own thickness 0.15 to 0.25 mm) and a ply below at 45 or 90 degrees (tows
    of 6.35 or 12.7 mm with gaps of 0.5 to 2 mm)."""
    rng = np.random.default_rng([seed, 173])
    kind = kind or str(rng.choice(MOULD_KINDS))
    origin = (float(rng.uniform(300, 700)), float(rng.uniform(-200, 200)), float(rng.uniform(0, 50)))
    tilt = np.radians(rng.uniform(0.0, 15.0))
    az = rng.uniform(0, 2 * np.pi)
    slope = (float(np.tan(tilt) * np.cos(az)), float(np.tan(tilt) * np.sin(az)))

    def radius():
        return float(rng.choice([-1.0, 1.0]) * rng.uniform(100.0, 600.0))

    heading = rng.uniform(0.0, 360.0)
    axis = heading + float(rng.choice([0.0, 90.0, rng.uniform(0.0, 180.0)]))
    r = radius() if kind != "plane" else 0.0
    if kind == "saddle":
        r = abs(r)
    mould = Mould(kind, origin, r, abs(radius()) if kind == "saddle" else 0.0, axis, slope)
    d = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading))])
    start = np.array(origin[:2]) - 0.5 * length_mm * d
    path = np.array([start, start + length_mm * d])
    common = {"tool_z": origin[2], "mould": mould}
    offset = float(rng.uniform(-0.5, 0.5))
    course = SimTape(
        path,
        offset_mm=offset,
        edge_waviness_mm=float(rng.uniform(0.0, 0.03)),
        waviness_wavelength_mm=float(rng.uniform(80.0, 200.0)),
        seed=seed,
        **common,
    )

    def neighbour(sign: float) -> SimTape | None:
        what = rng.choice(["none", "gap", "overlap"], p=[0.25, 0.45, 0.30])
        if what == "none":
            return None
        g = rng.uniform(0.05, 1.5) if what == "gap" else -rng.uniform(0.1, 1.5)
        th = float(rng.uniform(0.15, 0.25))
        return SimTape(path, offset_mm=offset + sign * (25.4 + g), thickness_mm=th, seed=seed + 7, **common)

    left, right = neighbour(1.0), neighbour(-1.0)
    below: list[SimPly] = []
    below_deg = None
    if rng.random() < 0.35:
        below_deg = float(rng.choice([45.0, 90.0, -45.0]))
        w = float(rng.choice([6.35, 12.7]))
        gap = float(rng.uniform(0.5, 2.0))
        below.append(SimPly(origin[:2], heading + below_deg, w, gap, 0.18, float(rng.uniform(0.0, w + gap))))
    tapes = below + [t for t in (left, right) if t is not None] + [course]
    return Layup(TapeLayup(tapes), course, left, right, below, below_deg, mould)
