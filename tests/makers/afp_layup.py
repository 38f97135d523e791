"""Laser profile recordings of AFP layups, made here from the geometry alone: independent of the project's
sim (``drivers/world/tape.py``, ``drivers/sim/profiler.py``), which it shares no code with, for held-out
tests and benchmarks of ``vision.tape``.

The layup is built in the mould's own frame (X along the courses, Y across them, Z the mould's outward
normal at its origin), then the mould frame is turned by a tilt into the base frame:

- moulds: ``plane``; ``cylinder`` of radius R whose axis runs along X (curved across the courses) or, with
  ``axis_deg`` 90, along Y (curved along them), or anything between; ``sphere`` (a dome) of radius R;
  ``saddle`` ``Z = X^2 / 2 R_along - Y^2 / 2 R_across``; a negative radius is concave;
- the plies' courses are strips of constant width in the surface's own lateral coordinate: on a cylinder
  and on a sphere the exact geodesic distance from the course's centre line (the unrolled cylinder; the
  great circle ``Y = 0``), on the saddle the arc length across (a closed form), each course's top a
  thickness above what lies below it along the surface normal;
- a ply below at ``angle_deg`` to the courses, tows of a width with gaps between them, on the same
  lateral coordinates;
- the sensor looks straight down in the base frame and moves along the base projection of the course
  line, its 40 mm line across it, 100 profiles a second; each laser ray is intersected with the layup's top
  by Newton steps on the height along the ray; Gaussian range noise, the arm's vibration (a per-profile
  offset of the sensor the poses do not see: along z, and a tenth of it across).

:func:`record` returns the recording (``t``, ``points``) and, per profile, the truth: the current
course's edges and centre (base frame), its width (along the surface), thickness, and the gaps to its
neighbours (negative: overlaps) on either side.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Course:
    """A course of the top ply: its centre line ``centre_mm`` across (the mould's lateral coordinate) from the
    planned line, ``width_mm``, ``thickness_mm``; courses later in the list are laid later (on top)."""

    centre_mm: float
    width_mm: float = 25.4
    thickness_mm: float = 0.18


@dataclass
class PlyBelow:
    """A ply under the courses: tows at ``angle_deg`` to them, ``width_mm`` wide with ``gap_mm`` between."""

    angle_deg: float = 45.0
    width_mm: float = 6.35
    gap_mm: float = 1.0
    thickness_mm: float = 0.18
    phase_mm: float = 0.0


@dataclass
class Layup:
    mould: str = "plane"  # plane, cylinder, sphere, saddle
    radius_mm: float = 0.0  # cylinder / sphere; saddle: across (positive: convex across)
    radius_along_mm: float = 0.0  # saddle: along
    axis_deg: float = 0.0  # cylinder: its axis from X (0: along the courses)
    tilt_across_deg: float = 0.0  # the mould frame turned about X, then about Y
    tilt_along_deg: float = 0.0
    courses: list[Course] = field(default_factory=lambda: [Course(0.3)])
    current: int = 0  # which course is scanned (its planned line is Y = 0)
    below: PlyBelow | None = None
    ramp_mm: float = 0.05


def _rot(layup: Layup) -> np.ndarray:
    ax, ay = np.radians(layup.tilt_across_deg), np.radians(layup.tilt_along_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    return ry @ rx


def _mould(layup: Layup, X: np.ndarray, Y: np.ndarray):
    """The mould's height Z(X, Y), its gradient, and the lateral (U) and along (V) surface coordinates."""
    R = layup.radius_mm
    if layup.mould == "plane":
        return np.zeros_like(X), np.zeros_like(X), np.zeros_like(X), Y, X
    if layup.mould == "cylinder":
        c, s = np.cos(np.radians(layup.axis_deg)), np.sin(np.radians(layup.axis_deg))
        q = -s * X + c * Y  # across the axis
        r = np.abs(R)
        qq = np.clip(q, -0.999 * r, 0.999 * r)
        root = np.sqrt(r * r - qq * qq)
        sg = 1.0 if R > 0 else -1.0  # convex: falling away from the top
        Z = -sg * (r - root)
        dq = -sg * qq / root
        arc = r * np.arcsin(qq / r)  # unrolled across the axis
        along = c * X + s * Y
        # unrolled coordinates (along the axis, around it) turned back to the courses' frame
        U = s * along + c * arc
        V = c * along - s * arc
        return Z, -s * dq, c * dq, U, V
    if layup.mould == "sphere":
        r = np.abs(R)
        sg = 1.0 if R > 0 else -1.0
        rho2 = np.minimum(X * X + Y * Y, (0.999 * r) ** 2)
        root = np.sqrt(r * r - rho2)
        Z = -sg * (r - root)
        U = r * np.arcsin(np.clip(Y / r, -1, 1))  # geodesic distance from the great circle Y = 0
        V = r * np.arctan2(X, root)
        return Z, -sg * X / root, -sg * Y / root, U, V
    if layup.mould == "saddle":
        ra, rc = layup.radius_along_mm, layup.radius_mm
        Z = X * X / (2 * ra) - Y * Y / (2 * rc)
        k = 1.0 / rc
        # arc length across of Z = -Y^2 / 2 rc at fixed X: (Y sqrt(1 + (kY)^2) + asinh(kY) / k) / 2
        U = 0.5 * (Y * np.sqrt(1 + (k * Y) ** 2) + np.arcsinh(k * Y) / k)
        return Z, X / ra, -Y / rc, U, X
    raise ValueError(f"mould {layup.mould!r}")


def _cover(u: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float, ramp: float) -> np.ndarray:
    return np.clip(np.minimum(u - lo, hi - u) / ramp + 0.5, 0.0, 1.0)


def _stack(layup: Layup, U: np.ndarray, V: np.ndarray) -> np.ndarray:
    """The layup's thickness (mm along the normal) over the mould at surface coordinates (U, V)."""
    T = np.zeros_like(U)
    b = layup.below
    if b is not None:
        th = np.radians(b.angle_deg)
        q = -np.sin(th) * V + np.cos(th) * U + b.phase_mm  # across the tows below
        pitch = b.width_mm + b.gap_mm
        m = np.mod(q, pitch)
        T = T + b.thickness_mm * _cover(m, 0.0, b.width_mm, layup.ramp_mm)
        T = T + b.thickness_mm * _cover(m - pitch, 0.0, b.width_mm, layup.ramp_mm)  # the tow before, its ramp
    for c in layup.courses:
        T = T + c.thickness_mm * _cover(U, c.centre_mm - c.width_mm / 2, c.centre_mm + c.width_mm / 2, layup.ramp_mm)
    return T


def _gap_to_top(layup: Layup, R: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """How far (mm, along the mould's Z) the base point (x, y, z) lies above the layup's top."""
    P = np.stack([x, y, z], axis=-1) @ R  # base -> mould frame (R orthonormal: p_m = R^T p_b)
    X, Y, Zl = P[..., 0], P[..., 1], P[..., 2]
    Zm, gx, gy, _, _ = _mould(layup, X, Y)
    # the layers are offset along the mould's normal: the point's foot on the mould, to first order
    g2 = 1 + gx * gx + gy * gy
    H = (Zl - Zm) / g2
    _, _, _, U, V = _mould(layup, X + H * gx, Y + H * gy)
    return Zl - Zm - _stack(layup, U, V) * np.sqrt(g2)


def top_height(layup: Layup, x: np.ndarray, y: np.ndarray, z0: np.ndarray, iterations: int = 8) -> np.ndarray:
    """Where vertical rays at base (x, y), starting at ``z0``, meet the layup's top: Newton steps on
    :func:`_gap_to_top` along the ray, its slope by a difference (the ramps at the edges are steep)."""
    R = _rot(layup)
    z = np.array(z0, float, copy=True)
    for _ in range(iterations):
        g = _gap_to_top(layup, R, x, y, z)
        dg = (_gap_to_top(layup, R, x, y, z + 1e-4) - g) / 1e-4
        z = z - g / np.where(np.abs(dg) > 0.05, dg, 0.05)
    return z


@dataclass
class Recording:
    t: np.ndarray
    points: np.ndarray
    path: np.ndarray  # the planned centre line in the base frame (2, 3)
    truth: dict  # per profile arrays: width_mm, thickness_mm, offset_mm, gap_left_mm, gap_right_mm


def record(
    layup: Layup,
    length_mm: float = 100.0,
    speed_mm_s: float = 25.0,
    rate_hz: float = 100.0,
    points: int = 1280,
    line_mm: float = 40.0,
    noise_um: float = 2.0,
    vibration_um: float = 30.0,
    seed: int = 0,
) -> Recording:
    """Scan the current course from X = 0 to ``length_mm`` (the module docstring)."""
    rng = np.random.default_rng(seed)
    R = _rot(layup)
    n = int(length_mm / speed_mm_s * rate_hz)
    t = np.arange(n) / rate_hz
    X = t * speed_mm_s
    # the planned line: the mould's X axis over the surface, in the base frame; the scan follows its projection
    Zm, *_ = _mould(layup, X, np.zeros_like(X))
    line = np.stack([X, np.zeros_like(X), Zm], axis=-1) @ R.T
    d = np.gradient(line[:, :2], axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    left = np.stack([-d[:, 1], d[:, 0]], axis=1)
    s = np.linspace(line_mm / 2, -line_mm / 2, points)  # the sensor's x from the left to the right
    vib = rng.normal(0.0, vibration_um / 1000.0, n)
    lat = rng.normal(0.0, vibration_um / 10000.0, n)
    xy = line[:, None, :2] + (s[None, :] + lat[:, None])[..., None] * left[:, None, :]
    z = top_height(layup, xy[..., 0], xy[..., 1], np.repeat(line[:, 2:3], points, axis=1) + 0.1)
    z = z + rng.normal(0.0, noise_um / 1000.0, z.shape) - vib[:, None]
    # reported where the robot believes the sensor is: the lateral vibration is not in the poses
    xy_rep = line[:, None, :2] + s[None, :, None] * left[:, None, :]
    pts = np.concatenate([xy_rep, z[..., None]], axis=-1)
    path = np.array([line[0], line[-1]]) if layup.mould == "plane" else line[:: max(1, n // 50)]
    return Recording(t, pts, path, _truth(layup, X, R, left))


def _truth(layup: Layup, X: np.ndarray, R: np.ndarray, left: np.ndarray) -> dict:
    c = layup.courses[layup.current]
    lo, hi = c.centre_mm - c.width_mm / 2, c.centre_mm + c.width_mm / 2
    gl, gr = [], []
    for o in layup.courses:
        if o is c:
            continue
        olo, ohi = o.centre_mm - o.width_mm / 2, o.centre_mm + o.width_mm / 2
        if o.centre_mm > c.centre_mm:
            gl.append(olo - hi)
        else:
            gr.append(lo - ohi)
    n = len(X)
    # the course's centre on the surface: Y such that U(X, Y) = its centre (bisection), in the base frame
    yc = np.full(n, c.centre_mm)
    for _ in range(40):  # Newton, the slope dU/dY by a difference
        _, _, _, U, _ = _mould(layup, X, yc)
        _, _, _, U1, _ = _mould(layup, X, yc + 1e-4)
        yc = yc - (U - c.centre_mm) / ((U1 - U) / 1e-4)
    Zc, *_ = _mould(layup, X, yc)
    Z0, *_ = _mould(layup, X, np.zeros(n))
    cb = np.stack([X, yc, Zc], axis=-1) @ R.T
    lb = np.stack([X, np.zeros(n), Z0], axis=-1) @ R.T
    off = np.einsum("ij,ij->i", cb[:, :2] - lb[:, :2], left)
    return {
        "width_mm": np.full(n, c.width_mm),
        "thickness_mm": np.full(n, c.thickness_mm),
        "offset_mm": off,
        "gap_left_mm": np.full(n, min(gl, key=abs) if gl else np.nan),
        "gap_right_mm": np.full(n, min(gr, key=abs) if gr else np.nan),
    }


def random_layup(seed: int) -> Layup:
    """A random layup for held-out checks: any mould (radii 100 to 600 mm, convex or concave, the cylinder's
    axis along, across or oblique), turned up to 15 degrees, the course 0 to 0.5 mm off its plan, a
    neighbour on each side at random (none, a gap of 0.1 to 1.5 mm, an overlap of 0.1 to 1.5 mm) and at
    random a ply below at 45 or 90 degrees."""
    rng = np.random.default_rng(10_000 + seed)
    mould = str(rng.choice(["plane", "cylinder", "sphere", "saddle"]))
    sgn = float(rng.choice([-1.0, 1.0]))
    r = sgn * float(rng.uniform(100.0, 600.0))
    lay = Layup(
        mould=mould,
        radius_mm=abs(r) if mould == "saddle" else r,
        radius_along_mm=float(rng.uniform(100.0, 600.0)),
        axis_deg=float(rng.choice([0.0, 90.0, rng.uniform(0.0, 180.0)])),
        tilt_across_deg=float(rng.uniform(-15.0, 15.0)),
        tilt_along_deg=float(rng.uniform(-15.0, 15.0)),
    )
    tilt = np.hypot(lay.tilt_across_deg, lay.tilt_along_deg)
    if tilt > 15.0:
        lay.tilt_across_deg *= 15.0 / tilt
        lay.tilt_along_deg *= 15.0 / tilt
    centre = float(rng.uniform(-0.5, 0.5))
    courses = []
    for side in (1.0, -1.0):
        what = rng.choice(["none", "gap", "overlap"])
        if what != "none":
            g = float(rng.uniform(0.1, 1.5)) * (1.0 if what == "gap" else -1.0)
            courses.append(Course(centre + side * (25.4 + g), thickness_mm=float(rng.uniform(0.15, 0.25))))
    lay.courses = [*courses, Course(centre)]
    lay.current = len(courses)
    if rng.random() < 0.3:
        lay.below = PlyBelow(float(rng.choice([45.0, 90.0])), float(rng.choice([6.35, 12.7])), 1.0)
    return lay


def describe(layup: Layup) -> dict:
    """What a layup is, for a benchmark's JSON."""
    return {
        "mould": layup.mould,
        "radius_mm": round(layup.radius_mm, 1),
        "radius_along_mm": round(layup.radius_along_mm, 1) if layup.mould == "saddle" else None,
        "axis_deg": round(layup.axis_deg, 1) if layup.mould == "cylinder" else None,
        "tilt_deg": [round(layup.tilt_across_deg, 2), round(layup.tilt_along_deg, 2)],
        "courses": len(layup.courses),
        "below_deg": None if layup.below is None else layup.below.angle_deg,
    }
