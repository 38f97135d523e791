"""Textile-covered parts for the simulated cell: woven, unidirectional and braided textures with a known
fibre-orientation field, ray-cast into aligned depth and colour (the composite digital twin paper's scenes).

A :class:`TextileScene` holds draped parts (:class:`TextilePart`: a flat panel, a spherical-cap dome or a
cylindrical panel, each with a pose) over a table plane. Every pixel's ray is cast analytically against
the table and each part's surface; colour is the textile's albedo, Lambert-shaded (ambient + diffuse)
with a little anisotropic fibre sheen; depth, lens blur, colour noise and the D435's depth noise come
from :class:`~drivers.world.render.DepthNoise` through :meth:`drivers.world.render.Renderer.apply_noise`.

Geometry (part frame, mm). Every shape is a height field ``z = h(x, y)`` over its footprint
``|x| <= size_x / 2, |y| <= size_y / 2``, the part origin at the footprint's centre, z up, and ``z = 0``
the plane of the part's rim:

- ``flat``: ``z = 0``;
- ``dome``: a spherical cap of radius ``radius_mm`` and height ``height_mm`` centred on the origin (apex
  at ``z = height_mm``), and outside the cap's base circle but inside the footprint the flat flange
  ``z = 0`` the fabric is draped onto;
- ``cylinder``: a panel curved about the part's y axis, convex up, ``z = sqrt(R**2 - x**2) - sqrt(R**2 -
  (size_x / 2)**2)`` (straight edges at ``z = 0``, crown at the origin); ``size_x`` is the chord.

Surface coordinates ``(s, t)`` are where the fabric's pattern is defined:

- ``flat`` and ``dome``: ``(s, t) = (x, y)``, the part-frame position, i.e. on the dome the fabric as
  seen projected from above. On the cap's slopes this stretches the yarn spacing radially and changes the
  angle between the systems in 3D, much as draping a dome does; the true directions below are the 3D
  ones, so this is part of the truth, not an error;
- ``cylinder``: ``s = R asin(x / R)``, the arc length around the axis from the crown, ``t = y``: the
  fabric is wrapped on without distortion, so its angles in the tangent plane are the flat ones.

Fibre systems and phase fields. The fabric frame ``(u, v)`` is ``(s, t)`` rotated by ``angle_deg``
(counter-clockwise about the part's z axis, from its x axis). System ``k`` runs at ``theta_k`` from u:
``0`` (UD), ``0, 90`` (plain, twill), ``0, +60, -60`` (triaxial). With ``a = d_k . (s, t)`` along it and
``b = n_k . (s, t)`` across it (``d_k``, ``n_k`` its unit direction and left normal), its phase is

    ``phi_k = p * (b - H_k(a, b))``,    ``p = yarns_per_cm / 10`` yarns per mm,

and yarn ``i`` of system k occupies ``phi_k in [i, i + 1)``; the yarns run along the level sets of
``phi_k``. ``H_k`` is the draping shear: its derivative along the yarn is ``c_k * gamma`` with
``gamma(u, v) = shear * 2 u v / rho**2`` (``rho`` the half diagonal of the footprint in (s, t)), zero
at the centre and along the yarn axes through it, largest (``shear``) towards the footprint's corners on
the diagonals, as draping a dome gives. ``c_k`` shares it between the systems (plain, twill: ``+1/2,
-1/2``; triaxial: ``0, +1/2, -1/2``, the axial yarns straight and the braid angle changing), so each
system turns by about ``c_k * gamma`` and the angle between the two systems of a weave is about
``90 - gamma`` (triaxial: between the two bias systems ``60 - gamma``, axial to bias ``60 + gamma/2``),
to first order (at 20 degrees the second-order terms add about 8 %). Whatever the approximation, the
truth is the exact direction of constant ``phi_k``, from the gradient of ``phi_k`` and the
parametrisation's Jacobian: the direction of the rendered yarns.

Texture. Across a yarn, the brightness is a rounded profile (``1 - x**4`` over the yarn's width, a dark
gap of ``1 - fill`` of the pitch between yarns); the weave picks which system is on top at each crossing
of yarn ``i`` of system 0 and yarn ``j`` of system 1: plain ``(i + j) % 2``, twill 2/2 ``(i + j) % 4 >= 2``
(floats over two yarns, stepping one yarn a row: the twill's diagonal); triaxial a plain interlacing of
every pair of systems (where the three pairs disagree, by ``(i + j + k) % 3``). The yarn on top is seen,
the one under it hidden, and where a float ends the crossing yarn's dark gap bounds it, so every edge of
the pattern runs along one of the systems. UD is one system with faint gaps. Each yarn gets its own
brightness (5 %) and a slow variation along its length (4 %), plus a fine streaky fibre texture along it
(3 %, small so it does not dominate the gradients) and a faint low-frequency cloudiness (4 %), all drawn
from the textile's seed. Shading: ambient + Lambert, plus a Kajiya-Kay sheen of the fibres (a highlight
that depends on the yarn's direction, so the systems differ in brightness as on real carbon).

Anti-aliasing: the yarn pitch can be only 3 to 5 pixels, and aliasing would fake orientations. A lens blurs
the texture *before* the sensor samples it, and so does this renderer: the yarn profile is a short cosine
series (6 harmonics) whose harmonics are attenuated analytically by the Gaussian that the pixel footprint
maps the lens blur (``DepthNoise.optical_blur_px``, at least ``AA_MIN_PX``) and the sample's share of the
pixel to, in yarns along each system's gradient. Every pixel is then the mean of ``supersample**2`` samples
(4 in a rotated grid, or 9 in an n-rooks pattern) placed in the tangent plane through the linearised
ray-surface map (exact to second order on these smooth surfaces), which resolves the weave's crossings;
pixels at a silhouette, a part's edge or the dome's rim crease are cast again ray by ray for every sample.
Where the yarn pitch falls below 2 pixels (far away, grazing), the texture fades to its mean, reaching
it at 1.2 pixels (a level of detail). The rest of the image (shading, silhouettes) gets the lens blur
after sampling, as in :mod:`drivers.world.render`; :meth:`~drivers.world.render.Renderer.apply_noise` then
adds the colour noise and the D435's depth noise (its ``optical_blur_px`` already spent here).

The truth (:meth:`TextileScene.true_field`) gives, for points on a part, the unit normal (pointing up,
out of the part) and the fibre angles of each system in the tangent plane, in degrees in (-90, 90],
measured from ``e1``, the projection of the base x axis onto the tangent plane, counter-clockwise about
the normal (``e2 = n x e1``), sorted ascending, as :mod:`vision.fibre_map` reports them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from drivers.world.render import NO_HIT, TABLE_ID, TOP_FACE, CleanView, DepthNoise, Renderer
from drivers.world.scene import Scene
from vision.camera import pixel_rays, rays_for_pixels
from vision.frame import Frame
from vision.poses import invert, pose_from_xyzrpy, transform_points

Weave = Literal["ud", "ncf", "plain", "twill", "twill31", "satin5", "satin8", "triaxial"]
Shape = Literal["flat", "dome", "cylinder"]

#: Fibre systems of each weave: (direction relative to the first system in degrees, share of the shear).
WEAVE_SYSTEMS: dict[str, tuple[tuple[float, float], ...]] = {
    "ud": ((0.0, 0.0),),
    "plain": ((0.0, 0.5), (90.0, -0.5)),
    "twill": ((0.0, 0.5), (90.0, -0.5)),
    "twill31": ((0.0, 0.5), (90.0, -0.5)),
    "satin5": ((0.0, 0.5), (90.0, -0.5)),
    "satin8": ((0.0, 0.5), (90.0, -0.5)),
    "ncf": ((0.0, 0.5), (90.0, -0.5)),  # two plies, the second seen through the first's gaps
    "triaxial": ((0.0, 0.0), (60.0, 0.5), (-60.0, -0.5)),
}

#: Default colours (RGB): yarn, gap between yarns, and the sheen's strength (fraction of white at its peak).
CARBON = ((64.0, 66.0, 72.0), (14.0, 14.0, 16.0), 0.22)
GLASS = ((228.0, 228.0, 220.0), (120.0, 122.0, 118.0), 0.06)
ARAMID = ((206.0, 172.0, 64.0), (96.0, 76.0, 24.0), 0.10)
MATERIALS = {"carbon": CARBON, "glass": GLASS, "aramid": ARAMID}
#: 2-system weaves: which system is on top at the crossing of yarn i (system 0) and yarn j (system 1)
_SATIN = {"satin5": (5, 2), "satin8": (8, 3)}  # harness and step

# Shading as in drivers.world.render (its _LIGHT, _AMBIENT, _DIFFUSE are private, so copied here).
DEFAULT_LIGHT = (0.25, 0.35, 1.0)
_AMBIENT, _DIFFUSE = 0.35, 0.65
_SHEEN_EXPONENT = 24.0  # Kajiya-Kay exponent of the fibres' anisotropic highlight
_FILL = {"ud": 0.94, "plain": 0.88, "twill": 0.88, "triaxial": 0.86}  # yarn width / pitch
_FILL_DEFAULT = 0.88
_EDGE = {"dark": 0.0, "soft": 0.55, "sharp": 0.0}  # brightness at a yarn's edge relative to its crown
_UD_GAP = 0.5  # UD: brightness of the (faint) gaps relative to the yarns' crowns
_YARN_SIGMA, _ALONG_SIGMA, _FINE_SIGMA, _CLOUD_SIGMA = 0.05, 0.04, 0.03, 0.04
_FADE_PX = (1.2, 2.0)  # yarn pitch (px) at which the texture has faded to its mean / is at full contrast

#: The least blur (px) the texture is filtered with before sampling, even in ideal images (anti-aliasing).
AA_MIN_PX = 0.4

_POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="textile")


@dataclass(frozen=True)
class TextileSpec:
    """A reinforcement textile.

    Attributes
    ----------
    weave:
        ``"ud"`` (one system), ``"plain"``, ``"twill"`` (2/2), ``"twill31"`` (3/1), ``"satin5"`` and
        ``"satin8"`` (5- and 8-harness satin, steps 2 and 3; the first system floats over 4 and 7 yarns),
        ``"ncf"`` (a biaxial non-crimp fabric: two plies at 90 degrees, the second seen through the gaps of
        the first; give it a ``fill`` below 1) -- all two systems at 90 degrees -- or ``"triaxial"`` (a braid:
        three systems at 0, +60 and -60 degrees).
    yarns_per_cm:
        Yarns a centimetre in every system (6: the paper's twill prepreg).
    angle_deg:
        Direction of the first system in the part's surface coordinates: counter-clockwise from the part's
        x axis seen from above (its +z). For a part whose pose does not turn it about z (the builders'
        default), that is the direction in the base x-y plane from +x.
    shear_deg:
        Largest draping shear: the angle between the systems departs from 90 (triaxial: 60) degrees by up
        to about this much, growing from the part's centre towards its corners along the diagonals.
    material:
        ``"carbon"`` (dark grey, with sheen), ``"glass"`` (white) or ``"aramid"`` (yellow): the default colours.
    colour, gap_colour, sheen:
        Override the material's yarn colour, gap colour (RGB, 0-255) and sheen strength (0-1).
    seed:
        Seed of the per-yarn brightness variation and the fine texture.
    profile:
        The yarn's brightness across it: ``"crowned"`` (``1 - x**4``), ``"flat"`` (a tape, ``1 - x**12``) or
        ``"elliptical"`` (``sqrt(1 - x**2)``).
    fill:
        Yarn width over pitch (1 - the gap between yarns); None: the weave's default.
    boundary:
        What bounds a yarn and a float: ``"dark"`` gaps (the profile falls to the gap colour), ``"soft"``
        (it stays at about half the crown's brightness) or ``"sharp"`` (a flat top with a hard edge).
    system_gain:
        Brightness of each system's yarns (the sheen of carbon depends on the fibre direction: the systems
        may differ in either order); None: all 1.
    streaks:
        Strength of the fine specular streaks along the filaments (0.03: faint).
    crimp:
        How much a yarn darkens where it dives under a crossing yarn at the end of a float (0-1).
    stitch:
        ``"none"``, ``"binder"`` (straight threads, e.g. across a UD) or ``"tricot"`` (zig-zag chains, as on
        a non-crimp fabric), ``stitch_mm`` apart, at ``stitch_angle_deg`` from the first system, in
        ``stitch_colour``. They are not fibre systems: the truth does not list them.
    """

    weave: Weave = "twill"
    yarns_per_cm: float = 6.0
    angle_deg: float = 0.0
    shear_deg: float = 0.0
    material: Literal["carbon", "glass", "aramid"] = "carbon"
    colour: tuple[float, float, float] | None = None
    gap_colour: tuple[float, float, float] | None = None
    sheen: float | None = None
    seed: int = 0
    profile: Literal["crowned", "flat", "elliptical"] = "crowned"
    fill: float | None = None
    boundary: Literal["dark", "soft", "sharp"] = "dark"
    system_gain: tuple[float, ...] | None = None
    streaks: float = _FINE_SIGMA
    crimp: float = 0.0
    stitch: Literal["none", "binder", "tricot"] = "none"
    stitch_mm: float = 5.0
    stitch_angle_deg: float = 90.0
    stitch_colour: tuple[float, float, float] = (205.0, 205.0, 198.0)

    def __post_init__(self) -> None:
        if self.weave not in WEAVE_SYSTEMS:
            raise ValueError(f"weave must be one of {', '.join(WEAVE_SYSTEMS)}, got {self.weave!r}")
        if not self.yarns_per_cm > 0:
            raise ValueError(f"yarns_per_cm must be positive, got {self.yarns_per_cm}")
        if self.material not in MATERIALS:
            raise ValueError(f"material must be one of {', '.join(MATERIALS)}, got {self.material!r}")
        if self.profile not in ("crowned", "flat", "elliptical") or self.boundary not in _EDGE:
            raise ValueError(f"unknown yarn profile {self.profile!r} or boundary {self.boundary!r}")
        if self.fill is not None and not 0.5 <= self.fill <= 1.0:
            raise ValueError(f"fill must be in [0.5, 1], got {self.fill}")
        if self.stitch not in ("none", "binder", "tricot") or not self.stitch_mm > 0:
            raise ValueError(f"unknown stitch {self.stitch!r} or stitch_mm {self.stitch_mm}")
        if abs(self.shear_deg) >= 45.0:
            raise ValueError(f"shear_deg must be below 45 degrees, got {self.shear_deg}")

    @property
    def n_systems(self) -> int:
        """Number of fibre systems (1, 2 or 3)."""
        return len(WEAVE_SYSTEMS[self.weave])

    def colours(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(yarn RGB, gap RGB, sheen) with the material's defaults filled in."""
        yarn, gap, sheen = MATERIALS[self.material]
        return (
            np.asarray(self.colour if self.colour is not None else yarn, float),
            np.asarray(self.gap_colour if self.gap_colour is not None else gap, float),
            float(self.sheen if self.sheen is not None else sheen),
        )


@dataclass
class TextilePart:
    """A part covered by a textile: its shape, pose and size (see the module docstring for the geometry).

    Attributes
    ----------
    shape:
        ``"flat"``, ``"dome"`` (a spherical cap on a flat flange) or ``"cylinder"`` (a panel curved about
        the part's y axis, convex up).
    T_base_part:
        (4, 4) pose of the part frame (footprint centre, z up, z = 0 the rim's plane) in the base frame, mm.
        A tilted flat part is just a rotated pose.
    size_mm:
        Footprint (x, y) in the part frame, centred on its origin; for the cylinder, x is the chord.
    textile:
        The textile on it.
    radius_mm:
        Dome and cylinder: radius of curvature.
    height_mm:
        Dome: height of the cap above the flange.
    """

    shape: Shape
    T_base_part: np.ndarray
    size_mm: tuple[float, float]
    textile: TextileSpec = field(default_factory=TextileSpec)
    radius_mm: float | None = None
    height_mm: float | None = None

    def __post_init__(self) -> None:
        self.T_base_part = np.asarray(self.T_base_part, dtype=float)
        if self.T_base_part.shape != (4, 4):
            raise ValueError(f"T_base_part must be 4x4, got shape {self.T_base_part.shape}")
        sx, sy = (float(v) for v in self.size_mm)
        if not (sx > 0 and sy > 0):
            raise ValueError(f"size_mm must be positive, got {self.size_mm}")
        self.size_mm = (sx, sy)
        if self.shape == "dome":
            if self.radius_mm is None or self.height_mm is None:
                raise ValueError("a dome needs radius_mm and height_mm")
            if not 0 < self.height_mm <= self.radius_mm:
                raise ValueError(f"a dome's height_mm must be in (0, radius_mm], got {self.height_mm}")
        elif self.shape == "cylinder":
            if self.radius_mm is None:
                raise ValueError("a cylinder needs radius_mm")
            if not self.radius_mm > sx / 2.0:
                raise ValueError(
                    f"a cylinder's radius_mm must exceed half its chord ({sx / 2.0}), got {self.radius_mm}"
                )
        elif self.shape != "flat":
            raise ValueError(f"shape must be flat, dome or cylinder, got {self.shape!r}")

    @property
    def cap_radius_mm(self) -> float:
        """Dome: radius of the cap's base circle on the flange."""
        R, h = float(self.radius_mm or 0.0), float(self.height_mm or 0.0)
        return math.sqrt(max(2.0 * R * h - h * h, 0.0))

    @property
    def rho_mm(self) -> float:
        """Half the diagonal of the footprint in surface coordinates (the shear field's scale)."""
        sx, sy = self.size_mm
        if self.shape == "cylinder":
            sx = 2.0 * float(self.radius_mm) * math.asin(sx / (2.0 * float(self.radius_mm)))
        return 0.5 * math.hypot(sx, sy)

    # -- the surface as a height field over the part's x-y ----------------------------------------
    def inside(self, x: np.ndarray, y: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Whether part-frame (x, y) lie in the footprint."""
        sx, sy = self.size_mm
        return (np.abs(x) <= sx / 2.0 + tol) & (np.abs(y) <= sy / 2.0 + tol)

    def height(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface height ``z`` and slopes ``dz/dx``, ``dz/dy`` at part-frame (x, y) (inside the footprint)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        zero = np.zeros(np.broadcast(x, y).shape)
        if self.shape == "flat":
            return zero, zero, zero.copy()
        R = float(self.radius_mm)
        if self.shape == "cylinder":
            c0 = math.sqrt(R * R - (self.size_mm[0] / 2.0) ** 2)
            root = np.sqrt(np.maximum(R * R - x * x, 1e-9))
            return root - c0 + zero, -x / root + zero, zero
        r2 = x * x + y * y
        cap = r2 < self.cap_radius_mm**2
        root = np.sqrt(np.maximum(R * R - r2, 1e-9))
        zc = float(self.height_mm) - R
        z = np.where(cap, root + zc, 0.0)
        return z, np.where(cap, -x / root, 0.0), np.where(cap, -y / root, 0.0)

    def surface_coordinates(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Surface coordinates ``(s, t)`` (mm) at part-frame (x, y), and ``ds/dx`` (``dt/dy = 1``, the others 0)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if self.shape != "cylinder":
            return x, y, np.ones_like(x)
        R = float(self.radius_mm)
        q = np.clip(x / R, -1.0, 1.0)
        return R * np.arcsin(q), y, 1.0 / np.sqrt(np.maximum(1.0 - q * q, 1e-12))

    def intersect(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ray parameters of the first hits of rays ``o + t d`` (part frame; ``o`` (3,), ``d`` (N, 3)).

        Returns ``(t, sub, x, y)``: t (inf for a miss), 0 on the surface (1 on the dome's flange), and the
        part-frame x, y of the hit.
        """
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        ox, oy, oz = (float(v) for v in o)
        t = np.full(len(d), np.inf)
        sub = np.zeros(len(d), np.int8)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if self.shape in ("flat", "dome"):
                tp = -oz / dz
                xp, yp = ox + tp * dx, oy + tp * dy
                ok = (tp > 1e-6) & self.inside(xp, yp)
                if self.shape == "dome":
                    ok &= xp * xp + yp * yp >= self.cap_radius_mm**2
                    sub[ok] = 1
                t = np.where(ok, tp, t)
            if self.shape in ("dome", "cylinder"):
                R = float(self.radius_mm)
                if self.shape == "dome":
                    c = np.array([0.0, 0.0, float(self.height_mm) - R])
                    oc = np.array([ox, oy, oz]) - c
                    A = dx * dx + dy * dy + dz * dz
                    B = 2.0 * (oc[0] * dx + oc[1] * dy + oc[2] * dz)
                    C = float(oc @ oc) - R * R
                else:
                    c0 = math.sqrt(R * R - (self.size_mm[0] / 2.0) ** 2)
                    A = dx * dx + dz * dz
                    B = 2.0 * (ox * dx + (oz + c0) * dz)
                    C = ox * ox + (oz + c0) ** 2 - R * R
                disc = B * B - 4.0 * A * C
                root = np.sqrt(np.where(disc >= 0, disc, np.nan))
                for tr in ((-B - root) / (2.0 * A), (-B + root) / (2.0 * A)):
                    xr, yr, zr = ox + tr * dx, oy + tr * dy, oz + tr * dz
                    ok = (tr > 1e-6) & (tr < t) & self.inside(xr, yr)
                    if self.shape == "dome":
                        ok &= zr >= 0.0
                    else:
                        ok &= zr + c0 > 0.0
                    t = np.where(ok, tr, t)
                    sub[ok] = 0
        hit = np.isfinite(t)
        th = np.where(hit, t, 0.0)
        return t, sub, ox + th * dx, oy + th * dy

    def footprint_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners (3,) of the part's bounding box in the base frame."""
        sx, sy = self.size_mm
        xs = np.linspace(-sx / 2.0, sx / 2.0, 41)
        ys = np.linspace(-sy / 2.0, sy / 2.0, 41)
        gx, gy = np.meshgrid(np.append(xs, 0.0), np.append(ys, 0.0))
        gz = self.height(gx, gy)[0]
        p = transform_points(self.T_base_part, np.stack([gx, gy, gz], axis=-1).reshape(-1, 3))
        return p.min(axis=0), p.max(axis=0)


class _Texture:
    """The phase fields of a textile on a part and its albedo at surface coordinates."""

    def __init__(self, spec: TextileSpec, rho_mm: float, reference: bool = False) -> None:
        """``reference``: the textile at angle 0 without shear (to measure its mean)."""
        self.spec = spec
        self.weave = spec.weave
        self.p = spec.yarns_per_cm / 10.0
        alpha = 0.0 if reference else math.radians(spec.angle_deg)
        g = 0.0 if reference else math.radians(spec.shear_deg)
        self.systems = []
        for rel_deg, share in WEAVE_SYSTEMS[spec.weave]:
            rel = math.radians(rel_deg)
            th = alpha + rel
            c = share * g / rho_mm**2
            self.systems.append((math.cos(th), math.sin(th), math.sin(2 * rel), math.cos(2 * rel), c))
        rng = np.random.default_rng(spec.seed)
        self.lattice = rng.standard_normal(256 * 256).astype(np.float32)
        self.yarn_var = rng.standard_normal((len(self.systems), 4096)).astype(np.float32)
        fill = _FILL.get(spec.weave, _FILL_DEFAULT) if spec.fill is None else float(spec.fill)
        self.fill = fill
        self.profile = _cosine_series(lambda f: _yarn_profile(f, fill, spec.profile, spec.boundary))
        gain = (1.0, 0.7) if spec.weave == "ncf" else (1.0,) * len(self.systems)  # the lower ply in shade
        self.gain = np.asarray(spec.system_gain if spec.system_gain is not None else gain, np.float32)
        if len(self.gain) != len(self.systems):
            raise ValueError(f"system_gain needs {len(self.systems)} values, got {len(self.gain)}")
        yarn, gap, _ = spec.colours()
        self.stitch_albedo = float((np.mean(spec.stitch_colour) - gap.mean()) / max(yarn.mean() - gap.mean(), 1.0))
        self.mean_albedo = (0.0, 0.0) if reference else _mean_albedo(spec)

    # -- phase fields ---------------------------------------------------------------------------
    def phases(self, s: np.ndarray, t: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Phase ``phi_k`` (yarns) and the coordinate along the yarns ``a_k`` (mm) of every system."""
        phis, alongs = [], []
        for cx, cy, S, C, c in self.systems:
            a = cx * s + cy * t
            b = cx * t - cy * s
            if c != 0.0:
                H = c * (a * a * (a * (S / 3.0) + b * C) - a * b * b * S)
                b = b - H
            phis.append(self.p * b)
            alongs.append(a)
        return phis, alongs

    def gradients(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Gradients of the phases with respect to (s, t): (K, N, 2), yarns per mm."""
        out = np.empty((len(self.systems), *np.shape(s), 2))
        for k, (cx, cy, S, C, c) in enumerate(self.systems):
            a = cx * s + cy * t
            b = cx * t - cy * s
            Ha = c * (a * a * S + 2.0 * a * b * C - b * b * S)
            Hb = c * (a * a * C - 2.0 * a * b * S)
            # grad phi = p ((1 - Hb) n - Ha d), with d = (cx, cy), n = (-cy, cx)
            out[k, ..., 0] = self.p * (-(1.0 - Hb) * cy - Ha * cx)
            out[k, ..., 1] = self.p * ((1.0 - Hb) * cx - Ha * cy)
        return out

    # -- albedo ---------------------------------------------------------------------------------
    def _noise2(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth value noise (about unit variance) on the integer lattice, periodic over 256."""
        ix = np.floor(x)
        iy = np.floor(y)
        fx = (x - ix).astype(np.float32)
        fy = (y - iy).astype(np.float32)
        fx = fx * fx * (3.0 - 2.0 * fx)
        fy = fy * fy * (3.0 - 2.0 * fy)
        i0 = (ix.astype(np.int64) & 255) << 8
        i1 = ((ix.astype(np.int64) + 1) & 255) << 8
        j0 = iy.astype(np.int64) & 255
        j1 = (j0 + 1) & 255
        L = self.lattice
        top = L[i0 | j0] + fy * (L[i0 | j1] - L[i0 | j0])
        bot = L[i1 | j0] + fy * (L[i1 | j1] - L[i1 | j0])
        return top + fx * (bot - top)

    def _noise1(self, row: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Smooth value noise along x on integer lattice rows ``row``."""
        ix = np.floor(x)
        fx = (x - ix).astype(np.float32)
        fx = fx * fx * (3.0 - 2.0 * fx)
        r = (row & 255) << 8
        i0 = ix.astype(np.int64)
        L = self.lattice
        a = L[r | (i0 & 255)]
        return a + fx * (L[r | ((i0 + 1) & 255)] - a)

    def albedo(
        self, s: np.ndarray, t: np.ndarray, blur: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The textile at surface coordinates (N,): ``(albedo, crown, top)``.

        ``albedo`` is 0 in a gap and about 1 on a yarn's crown (to mix the gap and yarn colours),
        ``crown`` the same without the brightness variations (it weights the sheen), ``top`` the system on
        top. ``blur`` (K, N): the standard deviation of the Gaussian each system's profiles are filtered
        with, in yarns (None: unfiltered).
        """
        phis, alongs = self.phases(s, t)
        n = len(phis)
        idx = [np.floor(phi) for phi in phis]
        ints = [i.astype(np.int64) for i in idx]
        if n == 1:
            top = np.zeros(len(s), np.int8)
        elif n == 2:
            top = self._top2(ints[0], ints[1], phis[0] - idx[0])
        else:
            o01 = ((ints[0] + ints[1]) & 1) == 0  # system 0 over system 1 at this crossing
            o12 = ((ints[1] + ints[2]) & 1) == 0
            o02 = ((ints[0] + ints[2]) & 1) == 0
            cyclic = (ints[0] + ints[1] + ints[2]) % 3
            top = np.where(o01 & o02, 0, np.where(~o01 & o12, 1, np.where(~o02 & ~o12, 2, cyclic))).astype(np.int8)
        if n == 1:
            phi_top, i_top, fl_top, a_top = phis[0], ints[0], idx[0], alongs[0]
            b_top = None if blur is None else blur[0]
        else:
            phi_top, i_top, fl_top, a_top = (_pick(top, x) for x in (phis, ints, idx, alongs))
            b_top = None if blur is None else _pick(top, list(blur))
        f_top = (phi_top - fl_top).astype(np.float32)
        att = None if b_top is None else _attenuation(b_top.astype(np.float32))
        yarn = _series(self.profile, f_top, att)
        var = self.yarn_var[top, i_top & 4095] * np.float32(_YARN_SIGMA)
        row = i_top * 7 + top.astype(np.int64) * 131  # each yarn its own row of the lattice
        var += self._noise1(row, a_top / 25.0) * np.float32(_ALONG_SIGMA * (1.5 if n == 1 else 1.0))
        streaks = np.float32(self.spec.streaks)
        if att is None:
            var += self._noise2(phi_top * 6.0, a_top / 2.0) * streaks
        else:  # streaks a sixth of a yarn wide fade like the 6th harmonic: skipped when they are gone
            e36 = att[0] ** 36
            if float(e36.max()) > _NEGLIGIBLE:
                var += self._noise2(phi_top * 6.0, a_top / 2.0) * (streaks * e36)
        if n == 1:
            crown = np.float32(_UD_GAP) + np.float32(1.0 - _UD_GAP) * yarn
            a = crown + np.float32(1.0 - _UD_GAP) * yarn * var
        else:
            if self.spec.crimp > 0 and n == 2 and self.weave != "ncf":
                yarn = yarn * (np.float32(1.0) - np.float32(self.spec.crimp) * self._dip(ints, phis, idx, top))
            a, crown = yarn * (np.float32(1.0) + var), yarn
        if self.spec.system_gain is not None or self.weave == "ncf":
            g = self.gain[top]
            a, crown = a * g, crown * g
        if self.spec.stitch != "none":
            cover = self._stitch(s, t, None if blur is None else blur[0] / self.p)
            a = a + cover * (np.float32(self.stitch_albedo) - a)
            crown = crown * (np.float32(1.0) - cover)
        return a, crown, top

    def _top2(self, i: np.ndarray, j: np.ndarray, f0: np.ndarray) -> np.ndarray:
        """Which system (0, 1) is on top at the crossing of yarn ``i`` of system 0 and ``j`` of system 1
        (``f0``: where across its yarn system 0 is, for a non-crimp fabric's gaps)."""
        w = self.weave
        if w == "plain":  # alternating
            return ((i + j) & 1).astype(np.int8)
        if w == "twill":  # 2/2: floats over two yarns, stepping one yarn a row
            return (((i + j) & 3) >> 1).astype(np.int8)
        if w == "twill31":  # 3/1: system 0 floats over three
            return (((i + j) & 3) == 0).astype(np.int8)
        if w in _SATIN:  # one binding point a repeat, stepping ``step`` yarns a row
            h, step = _SATIN[w]
            return (np.mod(j - step * i, h) == 0).astype(np.int8)
        return (np.abs(f0 - 0.5) > 0.5 * self.fill).astype(np.int8)  # ncf: the lower ply in the upper's gaps

    def _dip(self, ints, phis, idx, top) -> np.ndarray:
        """0-1: how far down the top yarn dives towards the end of its float (crimp), 1 at the crossing."""
        i, j = ints
        f0 = (phis[0] - idx[0]).astype(np.float32)
        f1 = (phis[1] - idx[1]).astype(np.float32)
        # along a yarn of system 0 the crossings are system 1's yarns j; the float ends where j -/+ 1 is not 0's
        end0 = np.where(f1 < 0.5, self._top2(i, j - 1, f0) != 0, self._top2(i, j + 1, f0) != 0)
        end1 = np.where(f0 < 0.5, self._top2(i - 1, j, f0) != 1, self._top2(i + 1, j, f0) != 1)
        d0 = (2.0 * f1 - 1.0) ** 2 * end0
        d1 = (2.0 * f0 - 1.0) ** 2 * end1
        return np.where(top == 0, d0, d1).astype(np.float32)

    def _stitch(self, s: np.ndarray, t: np.ndarray, sigma_mm: np.ndarray | None) -> np.ndarray:
        """0-1: how much of the point is covered by a stitching thread (0.25 mm wide, filtered with the
        pixel's blur ``sigma_mm``), the threads ``stitch_mm`` apart at ``stitch_angle_deg`` from system 0
        (tricot: zig-zag chains, 2.5 mm a stitch, swinging over 0.7 of the spacing)."""
        spec = self.spec
        th = math.radians(spec.angle_deg + spec.stitch_angle_deg)
        along = math.cos(th) * s + math.sin(th) * t
        across = math.cos(th) * t - math.sin(th) * s
        slope = 0.0
        if spec.stitch == "tricot":
            amp, length = 0.35 * spec.stitch_mm, 2.5
            q = np.mod(along / length, 2.0)
            across = across + amp * (np.abs(q - 1.0) - 0.5) * 2.0
            slope = 2.0 * amp / length
        d = (np.mod(across / spec.stitch_mm + 0.5, 1.0) - 0.5) * (spec.stitch_mm / math.hypot(1.0, slope))
        width = 0.25 / 2.5  # the thread's Gaussian sigma, mm
        var = width * width + (0.0 if sigma_mm is None else np.square(sigma_mm))
        return (np.exp(-0.5 * d * d / var) * (width / np.sqrt(var))).astype(np.float32)

    def cloud(self, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The faint low-frequency cloudiness (a factor near 1)."""
        return 1.0 + _CLOUD_SIGMA * self._noise2(s / 35.0 + 101.0, t / 35.0 + 37.0)


_HARMONICS = 6
_NEGLIGIBLE = 1e-4  # a harmonic's gain below which it is left out


def _yarn_profile(f: np.ndarray, fill: float, profile: str = "crowned", boundary: str = "dark") -> np.ndarray:
    """Brightness across a yarn at ``f`` in [0, 1) across its pitch: a rounded crown ``1 - x**4`` over the
    yarn's width (``fill`` of the pitch, centred), 0 in the gap (see :class:`TextileSpec` for the others)."""
    x = (f - 0.5) * (2.0 / fill)
    x2 = np.minimum(x * x, 1.0)
    if boundary == "sharp":
        shape = (x2 < 1.0).astype(float)
    elif profile == "flat":
        shape = 1.0 - x2**6
    elif profile == "elliptical":
        shape = np.sqrt(1.0 - x2)
    else:
        shape = 1.0 - x2 * x2
    edge = _EDGE[boundary]
    return np.where(x2 < 1.0, edge + (1.0 - edge) * shape, edge if fill >= 0.999 else 0.0)


def _cosine_series(fn) -> np.ndarray:
    """Coefficients ``c_0..c_H`` of ``fn(f) ~ c_0 + sum_n c_n cos(2 pi n f)`` for an fn symmetric about 0.5."""
    f = (np.arange(4096) + 0.5) / 4096
    A = np.fft.rfft(fn(f)) / len(f)
    phase = np.exp(-1j * np.pi * np.arange(len(A)) / len(f))  # the samples sit half a step off 0
    c = (A * phase).real[: _HARMONICS + 1] * 2.0
    c[0] /= 2.0
    return c.astype(np.float32)


def _attenuation(sigma: np.ndarray) -> list[np.ndarray]:
    """Gaussian filter gains ``exp(-2 pi**2 n**2 sigma**2)`` of harmonics n = 1..H (sigma in periods), up to
    the last one that still matters somewhere (the rest are dropped)."""
    e1 = np.exp(np.float32(-2.0 * np.pi**2) * sigma * sigma)
    e2 = e1 * e1
    e4 = e2 * e2
    e9 = e4 * e4 * e1
    e16 = e4 * e4 * e4 * e4
    gains = [e1, e4, e9, e16, e16 * e9, e16 * e16 * e4][:_HARMONICS]
    peak = float(e1.max()) if e1.size else 0.0
    keep = sum(1 for n in range(1, len(gains) + 1) if peak ** (n * n) > _NEGLIGIBLE)
    return gains[: max(keep, 1)]


def _series(c: np.ndarray, f: np.ndarray, att: list[np.ndarray] | None) -> np.ndarray:
    """A cosine series at ``f`` (periods), each harmonic scaled by ``att`` (Chebyshev recurrence); with
    ``att`` only as many harmonics as it has gains."""
    x = np.cos(np.float32(2.0 * np.pi) * f)
    t_prev, t_cur = np.ones_like(x), x
    out = np.full_like(x, c[0])
    last = len(c) - 1 if att is None else min(len(c) - 1, len(att))
    for n in range(1, last + 1):
        term = c[n] * t_cur
        out += term if att is None else term * att[n - 1]
        if n < last:
            t_prev, t_cur = t_cur, np.float32(2.0) * x * t_cur - t_prev
    return out


def _pick(which: np.ndarray, arrays: list[np.ndarray]) -> np.ndarray:
    out = arrays[0].copy()
    for k in range(1, len(arrays)):
        np.copyto(out, arrays[k], where=which == k)
    return out


@functools.lru_cache(maxsize=32)
def _mean_albedo(spec: TextileSpec) -> tuple[float, float]:
    """Mean (albedo, crown) of a textile over many repeats, the level a texture too fine to see fades to."""
    tex = _Texture(spec, 1.0, reference=True)
    g = (np.arange(384) + 0.5) * (12.0 / 384.0) / tex.p  # 12 x 12 yarns: whole repeats of every weave
    s, t = np.meshgrid(g, g)
    a, crown, _ = tex.albedo(s.ravel(), t.ravel())
    return float(a.mean()), float(crown.mean())


def _sample_offsets(n: int) -> np.ndarray:
    """Sub-pixel sample offsets (n*n, 2): 4 in a rotated grid, else an n-rooks pattern (as render.py's)."""
    if n <= 1:
        return np.zeros((1, 2))
    if n == 2:
        return np.array([[-0.125, -0.375], [0.375, -0.125], [0.125, 0.375], [-0.375, 0.125]])
    m = n * n
    k = np.arange(m)
    return np.stack([(k + 0.5) / m - 0.5, ((k * (n + 1)) % m + 0.5) / m - 0.5], axis=1)


def _wrap_axis_deg(a: np.ndarray) -> np.ndarray:
    """Axial angles (deg) into (-90, 90]."""
    return 90.0 - np.mod(90.0 - a, 180.0)


class TextileScene:
    """Textile-covered parts on a table plane ``z = table_z_mm``, and their true fibre field.

    >>> scene = flat_panel(weave="plain", angle_deg=30.0)
    >>> n, ang = scene.true_field(np.array([[500.0, 0.0, 5.0], [0.0, 0.0, 0.0]]))
    >>> np.round(n[0], 6).tolist(), np.round(ang[0], 6).tolist(), bool(np.isnan(ang[1]).all())
    ([0.0, 0.0, 1.0], [-60.0, 30.0], True)
    """

    def __init__(
        self,
        parts: Sequence[TextilePart],
        table_z_mm: float = 0.0,
        table_albedo: tuple[float, float, float] = (128.0, 130.0, 136.0),
    ) -> None:
        self.parts = list(parts)
        self.table_z_mm = float(table_z_mm)
        self.table_albedo = np.asarray(table_albedo, float)
        self._tex = [_Texture(p.textile, p.rho_mm) for p in self.parts]
        self._inv = [invert(p.T_base_part) for p in self.parts]
        self._noise_renderer = Renderer(Scene(table_z=self.table_z_mm))  # only its apply_noise is used

    def to_json(self) -> dict:
        """The parts and the table, as JSON (the texture and the field follow from them)."""
        return {
            "table_z_mm": self.table_z_mm,
            "table_albedo": self.table_albedo.tolist(),
            "parts": [
                {
                    "shape": p.shape,
                    "T_base_part": p.T_base_part.tolist(),
                    "size_mm": list(p.size_mm),
                    "textile": dataclasses.asdict(p.textile),
                    "radius_mm": p.radius_mm,
                    "height_mm": p.height_mm,
                }
                for p in self.parts
            ],
        }

    @classmethod
    def from_json(cls, d: dict) -> TextileScene:
        def spec(t: dict) -> TextileSpec:
            return TextileSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in t.items()})

        parts = [
            TextilePart(
                p["shape"],
                np.array(p["T_base_part"], float),
                tuple(p["size_mm"]),
                spec(p["textile"]),
                p["radius_mm"],
                p["height_mm"],
            )
            for p in d["parts"]
        ]
        return cls(parts, d["table_z_mm"], tuple(d["table_albedo"]))

    @property
    def n_systems(self) -> int:
        """Most fibre systems of any part (the width of :meth:`true_field`'s angles)."""
        return max((p.textile.n_systems for p in self.parts), default=0)

    def footprint_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners (3,) of the box holding every part, base frame (the space of interest)."""
        if not self.parts:
            raise ValueError("the scene has no parts")
        boxes = [p.footprint_box() for p in self.parts]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    # -- truth ----------------------------------------------------------------------------------
    def parts_at(self, points_base: np.ndarray, tol_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """Which part each base-frame point (N, 3) lies on (-1: none), and its part-frame (x, y) (N, 2).

        A point is on a part when it is inside the footprint and within ``tol_mm`` of the surface along
        the part's z; the nearest surface wins.
        """
        p = np.asarray(points_base, float).reshape(-1, 3)
        which = np.full(len(p), -1)
        best = np.full(len(p), np.inf)
        xy = np.full((len(p), 2), np.nan)
        for k, part in enumerate(self.parts):
            loc = transform_points(self._inv[k], p)
            with np.errstate(invalid="ignore"):
                inside = part.inside(loc[:, 0], loc[:, 1], 1e-6) & np.isfinite(loc).all(axis=1)
            z = np.full(len(p), np.nan)
            if np.any(inside):
                z[inside] = part.height(loc[inside, 0], loc[inside, 1])[0]
            err = np.abs(loc[:, 2] - z)
            take = inside & (err <= tol_mm) & (err < best)
            which[take] = k
            best[take] = err[take]
            xy[take] = loc[take, :2]
        return which, xy

    def _local_field(self, k: int, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At part-frame (x, y) (N,): unit normals (N, 3) and fibre directions (K, N, 3), part frame, and the
        phase gradients with respect to (x, y) (K, N, 2), yarns per mm."""
        part = self.parts[k]
        _, hx, hy = part.height(x, y)
        normal = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        normal /= np.sqrt(hx * hx + hy * hy + 1.0)[:, None]
        s, t, ds_dx = part.surface_coordinates(x, y)
        grad = self._tex[k].gradients(s, t)  # d phi / d(s, t)
        grad[..., 0] *= ds_dx  # d phi / dx
        gx, gy = grad[..., 0], grad[..., 1]
        # along the yarn phi is constant: (dx, dy) = (gy, -gx); in 3D: dx * P_x + dy * P_y, P_x = (1, 0, hx)...
        d = np.stack([gy, -gx, gy * hx - gx * hy], axis=-1)
        d /= np.sqrt(np.sum(d * d, axis=-1))[..., None]
        return normal, d, grad

    def phase_field(self, points_base: np.ndarray, tol_mm: float = 2.0) -> np.ndarray:
        """The phases ``phi_k`` (N, K) in yarns at base-frame points (N, 3), in system order (the first
        system first; yarn i of system k occupies ``phi_k in [i, i + 1)``); NaN off the parts."""
        which, xy = self.parts_at(points_base, tol_mm)
        out = np.full((len(which), self.n_systems), np.nan)
        for k, part in enumerate(self.parts):
            sel = np.flatnonzero(which == k)
            if sel.size:
                s, t, _ = part.surface_coordinates(xy[sel, 0], xy[sel, 1])
                out[sel, : part.textile.n_systems] = np.stack(self._tex[k].phases(s, t)[0], axis=1)
        return out

    def true_directions(self, points_base: np.ndarray, tol_mm: float = 2.0) -> np.ndarray:
        """Unit fibre directions (N, K, 3), base frame, in the order of :meth:`true_field`'s angles; NaN
        rows off the parts (and for the systems a part's textile does not have)."""
        return self._truth(points_base, tol_mm)[2]

    def true_field(self, points_base: np.ndarray, tol_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
        """The true surface normal and fibre angles at base-frame points (N, 3) on the parts.

        Returns
        -------
        (normals, angles_deg)
            Unit normals (N, 3) pointing up, out of the part; angles (N, K), K the most systems of any
            part, in degrees in (-90, 90], measured in the tangent plane from ``e1 = normalise(x - (x.n) n)``
            (x the base x axis) counter-clockwise about n (towards ``e2 = n x e1``), sorted ascending,
            NaN-padded for textiles with fewer systems. Points not on a part (see :meth:`parts_at`) give NaN rows.
        """
        normals, angles, _ = self._truth(points_base, tol_mm)
        return normals, angles

    def _truth(self, points_base: np.ndarray, tol_mm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        which, xy = self.parts_at(points_base, tol_mm)
        n_pts, kmax = len(which), self.n_systems
        normals = np.full((n_pts, 3), np.nan)
        angles = np.full((n_pts, kmax), np.nan)
        dirs = np.full((n_pts, kmax, 3), np.nan)
        for k, part in enumerate(self.parts):
            sel = np.flatnonzero(which == k)
            if sel.size == 0:
                continue
            n_loc, d_loc, _ = self._local_field(k, xy[sel, 0], xy[sel, 1])
            R = part.T_base_part[:3, :3]
            n = n_loc @ R.T
            d = d_loc @ R.T  # (K, M, 3)
            e1 = np.array([1.0, 0.0, 0.0]) - n[:, :1] * n  # x - (x.n) n
            e1 /= np.sqrt(np.sum(e1 * e1, axis=1))[:, None]
            e2 = np.cross(n, e1)
            ang = np.degrees(np.arctan2(np.sum(d * e2, axis=-1), np.sum(d * e1, axis=-1)))
            flip = (ang > 90.0) | (ang <= -90.0)
            d = np.where(flip[..., None], -d, d)  # the sign whose angle lies in (-90, 90]
            ang = _wrap_axis_deg(ang)
            order = np.argsort(ang, axis=0)
            ns = part.textile.n_systems
            normals[sel] = n
            angles[sel, :ns] = np.take_along_axis(ang, order, axis=0).T
            dirs[sel, :ns] = np.take_along_axis(d, order[..., None], axis=0).transpose(1, 0, 2)
        return normals, angles, dirs

    # -- ray casting ----------------------------------------------------------------------------
    def _cast(
        self, C: np.ndarray, D: np.ndarray, candidates=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rays from the camera centre ``C`` (3,) along base-frame ``D`` (N, 3), scaled to unit camera z;
        ``candidates(k)`` gives the indices of the rays to test against part k (None: all of them).

        Returns ``(t, pid, sub, xy)``: depth along the camera z (inf: no hit), part index (TABLE_ID,
        NO_HIT), 1 on a dome's flange, and the part-frame (x, y) of part hits.
        """
        n = len(D)
        t = np.full(n, np.inf)
        pid = np.full(n, NO_HIT, np.int16)
        sub = np.zeros(n, np.int8)
        xy = np.zeros((n, 2))
        if C[2] > self.table_z_mm:
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = (self.table_z_mm - C[2]) / D[:, 2]
            hit = (D[:, 2] < 0) & (tt > 0)
            t[hit] = tt[hit]
            pid[hit] = TABLE_ID
        for k, part in enumerate(self.parts):
            Ti = self._inv[k]
            o = Ti[:3, :3] @ C + Ti[:3, 3]
            sel = None if candidates is None else candidates(k)
            d = (D if sel is None else D[sel]) @ Ti[:3, :3].T
            tk, sk, xk, yk = part.intersect(o, d)
            near = tk < (t if sel is None else t[sel])
            at = np.flatnonzero(near) if sel is None else sel[near]
            t[at] = tk[near]
            pid[at] = k
            sub[at] = sk[near]
            xy[at, 0] = xk[near]
            xy[at, 1] = yk[near]
        return t, pid, sub, xy

    def _rect_of(self, k: int, T_base_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple | None:
        """Columns and rows ``(u0, u1, v0, v1)`` (inclusive) of part ``k``'s projected bounding box, clipped to
        the image (empty when ``u1 < u0``), or None when the box reaches behind the camera."""
        lo, hi = self.parts[k].footprint_box()
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = transform_points(invert(T_base_cam), corners)
        if np.any(cam[:, 2] <= 1.0):
            return None
        u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
        v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
        u0, u1 = max(int(np.floor(u.min())) - 2, 0), min(int(np.ceil(u.max())) + 2, width - 1)
        v0, v1 = max(int(np.floor(v.min())) - 2, 0), min(int(np.ceil(v.max())) + 2, height - 1)
        return (u0, u1, v0, v1) if u0 <= u1 and v0 <= v1 else (0, -1, 0, -1)

    def _cast_image(self, C: np.ndarray, D: np.ndarray, rects: list, width: int, height: int):
        """:meth:`_cast` of every pixel's ray (row-major ``D``), in two bands of rows cast in parallel, each
        part tested only in its rectangle ``rects[k]`` (see :meth:`_rect_of`)."""

        def band(r0: int, r1: int):
            def candidates(k: int) -> np.ndarray | None:
                rect = rects[k]
                if rect is None:
                    return None
                u0, u1, v0, v1 = rect
                a, b = max(v0, r0), min(v1, r1 - 1)
                if b < a or u1 < u0:
                    return np.empty(0, np.int64)
                if u0 == 0 and u1 == width - 1 and a == r0 and b == r1 - 1:
                    return None
                return ((np.arange(a, b + 1) - r0)[:, None] * width + np.arange(u0, u1 + 1)[None, :]).ravel()

            return self._cast(C, D[r0 * width : r1 * width], candidates)

        cut = height // 2
        parts = list(_POOL.map(lambda b: band(*b), [(0, cut), (cut, height)]))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))

    def _part_colour(
        self,
        k: int,
        xy: np.ndarray,
        D: np.ndarray,
        t: np.ndarray,
        light: np.ndarray,
        cam_axes: np.ndarray,
        offsets: np.ndarray,
        sigma_px: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Colour of part ``k`` seen at part-frame ``xy`` (M, 2) along base rays ``D`` (M, 3) at depths ``t``.

        The texture is the mean of the sample ``offsets`` (S, 2) (pixels), placed in the tangent plane
        through the pixel's footprint (``cam_axes``: the ray's derivatives per pixel column and row, base
        frame (2, 3)), its profiles filtered with a Gaussian of ``sigma_px``. Returns ``(base, detail)``
        (M, 3) float RGB: the colour with the texture at its mean, and what the texture adds to it.
        """
        part, tex = self.parts[k], self._tex[k]
        Rlb = self._inv[k][:3, :3]
        d = D @ Rlb.T
        L = Rlb @ light
        x, y = xy[:, 0], xy[:, 1]
        normal, dirs, gxy = self._local_field(k, x, y)
        nd = np.sum(normal * d, axis=1)
        ndl = np.clip((normal @ L) * np.where(nd > 0, -1.0, 1.0), 0.0, None)  # lit on the side the camera sees
        shade = _AMBIENT + _DIFFUSE * ndl
        Hv = L - d / np.sqrt(np.sum(d * d, axis=1))[:, None]  # half-way between the light and the camera
        Hv /= np.sqrt(np.sum(Hv * Hv, axis=1))[:, None]
        th = np.sum(dirs * Hv, axis=-1)
        sheen = np.clip(1.0 - th * th, 0.0, 1.0) ** (_SHEEN_EXPONENT / 2.0) * ndl  # (K, M), Kajiya-Kay
        s0, t0, _ = part.surface_coordinates(x, y)
        # the pixel's footprint: d(x, y)/d(column, row) in the tangent plane, dP = t (r' - r (N.r') / (N.r))
        r_uv = cam_axes @ Rlb.T  # (2, 3)
        nd = np.where(np.abs(nd) < 1e-9, 1e-9, nd)
        w = (normal @ r_uv.T) / nd[:, None]  # (M, 2)
        Jxy = t[:, None, None] * (r_uv[None, :, :2] - d[:, None, :2] * w[:, :, None])  # (M, column|row, x|y)
        # yarns a pixel of every system (K, M), for the filter and the level of detail
        du = gxy[..., 0] * Jxy[:, 0, 0] + gxy[..., 1] * Jxy[:, 0, 1]
        dv = gxy[..., 0] * Jxy[:, 1, 0] + gxy[..., 1] * Jxy[:, 1, 1]
        per_px = np.sqrt(du * du + dv * dv)
        pitch_px = 1.0 / np.maximum(per_px.max(axis=0), 1e-9)
        fade = np.clip((pitch_px - _FADE_PX[0]) / (_FADE_PX[1] - _FADE_PX[0]), 0.0, 1.0)
        n_s = len(offsets)
        if n_s > 1:
            xs = x[:, None] + offsets[None, :, 0] * Jxy[:, None, 0, 0] + offsets[None, :, 1] * Jxy[:, None, 1, 0]
            ys = y[:, None] + offsets[None, :, 0] * Jxy[:, None, 0, 1] + offsets[None, :, 1] * Jxy[:, None, 1, 1]
            ss, ts, _ = part.surface_coordinates(xs.ravel(), ys.ravel())
        else:
            ss, ts = s0, t0
        blur = np.repeat(per_px * sigma_px, n_s, axis=1) if n_s > 1 else per_px * sigma_px
        a, crown, top = tex.albedo(ss, ts, blur)
        top_s = top.reshape(-1, n_s).astype(np.int64)
        spec = (crown.reshape(-1, n_s) * np.take_along_axis(sheen.T.astype(np.float32), top_s, axis=1)).mean(axis=1)
        a = a.reshape(-1, n_s).mean(axis=1)
        a_mean, crown_mean = tex.mean_albedo
        spec_mean = crown_mean * sheen.mean(axis=0)
        yarn, gap, sheen_k = part.textile.colours()
        cloud = tex.cloud(s0, t0)
        base = (gap + (yarn - gap) * (a_mean * cloud)[:, None]) * shade[:, None] + (255.0 * sheen_k) * spec_mean[
            :, None
        ]
        detail = (
            (yarn - gap) * ((a - a_mean) * cloud * shade)[:, None] + (255.0 * sheen_k) * (spec - spec_mean)[:, None]
        ) * fade[:, None]
        return base, detail

    # -- images ---------------------------------------------------------------------------------
    def render_clean(
        self,
        T_base_cam: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        light: Sequence[float] = DEFAULT_LIGHT,
        supersample: int = 2,
        blur_px: float = 0.0,
    ) -> CleanView:
        """The noise-free view: depth (mm along the camera z, 0 = none), shaded colour (float RGB, lens blur
        ``blur_px`` applied) and which part each pixel sees (``object_id``: part index, ``TABLE_ID``, ``NO_HIT``).

        The texture is filtered with the lens blur (at least ``AA_MIN_PX``) before it is sampled, as a lens
        does (see the module docstring); the rest of the image is blurred after.
        """
        T_base_cam = np.asarray(T_base_cam, dtype=float)
        K = np.asarray(K, dtype=float)
        light_v = np.asarray(light, float)
        light_v = light_v / np.linalg.norm(light_v)
        R, C = T_base_cam[:3, :3], T_base_cam[:3, 3]
        D = pixel_rays(K, (height, width)).reshape(-1, 3) @ R.T
        rects = [self._rect_of(k, T_base_cam, K, width, height) for k in range(len(self.parts))]
        t, pid, sub, xy = self._cast_image(C, D, rects, width, height)
        n = width * height
        base = np.zeros((n, 3))
        detail = np.zeros((n, 3))
        table_rgb = self.table_albedo * (_AMBIENT + _DIFFUSE * max(float(light_v[2]), 0.0))
        base[pid == TABLE_ID] = table_rgb
        # pixels whose neighbourhood sees another surface: every sample is cast on its own
        code = (pid.astype(np.int32) * 2 + sub).reshape(height, width)
        edge = np.zeros((height, width), bool)
        if supersample > 1:
            dh = code[:, 1:] != code[:, :-1]
            dv = code[1:, :] != code[:-1, :]
            edge[:, 1:] |= dh
            edge[:, :-1] |= dh
            edge[1:, :] |= dv
            edge[:-1, :] |= dv
        edge = edge.ravel()
        offsets = _sample_offsets(supersample)
        sub_px = 1.0 / (max(supersample, 1) * math.sqrt(12.0))  # a sample's share of the pixel, as a Gaussian
        sigma_px = math.hypot(max(blur_px, AA_MIN_PX), sub_px)
        cam_axes = np.stack([R[:, 0] / K[0, 0], R[:, 1] / K[1, 1]])  # d ray / d column, d ray / d row (base)
        jobs = []
        chunk = max(2048, 160_000 // len(offsets))  # many small jobs keep both threads busy
        for k in range(len(self.parts)):
            idx = np.flatnonzero((pid == k) & ~edge)
            jobs += [(k, idx[i : i + chunk]) for i in range(0, idx.size, chunk)]

        def run(job) -> None:
            k, sel = job
            base[sel], detail[sel] = self._part_colour(k, xy[sel], D[sel], t[sel], light_v, cam_axes, offsets, sigma_px)

        list(_POOL.map(run, jobs))
        eidx = np.flatnonzero(edge)
        if eidx.size:
            uv = np.stack([eidx % width, eidx // width], axis=1).astype(float)
            uvs = (uv[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
            Ds = rays_for_pixels(K, uvs) @ R.T
            ts, ps, _, xys = self._cast(C, Ds)
            bs = np.zeros((len(Ds), 3))
            ds = np.zeros((len(Ds), 3))
            bs[ps == TABLE_ID] = table_rgb
            for k in range(len(self.parts)):
                sel = np.flatnonzero(ps == k)
                if sel.size:
                    bs[sel], ds[sel] = self._part_colour(
                        k, xys[sel], Ds[sel], ts[sel], light_v, cam_axes, offsets[:1] * 0.0, sigma_px
                    )
            base[eidx] = bs.reshape(eidx.size, len(offsets), 3).mean(axis=1)
            detail[eidx] = ds.reshape(eidx.size, len(offsets), 3).mean(axis=1)
        base_img = base.reshape(height, width, 3).astype(np.float32)
        if blur_px > 0:
            base_img = cv2.GaussianBlur(base_img, (0, 0), blur_px)
        rgb = base_img + detail.reshape(height, width, 3).astype(np.float32)
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(height, width)
        object_id = pid.reshape(height, width)
        face = np.where(object_id != NO_HIT, TOP_FACE, 0).astype(np.int8)
        return CleanView(depth_mm=depth, rgb=rgb, object_id=object_id, face=face, K=K, T_base_cam=T_base_cam)

    def render(
        self,
        T_base_cam: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        noise: DepthNoise | None = None,
        rng: np.random.Generator | int | None = None,
        light: Sequence[float] = DEFAULT_LIGHT,
        supersample: int = 2,
        timestamp: float = 0.0,
    ) -> Frame:
        """Render an aligned RGB-D :class:`~vision.frame.Frame` from a camera at ``T_base_cam`` (4x4, mm).

        ``noise`` defaults to :class:`DepthNoise` (as :class:`~drivers.world.render.Renderer` does; pass
        ``DepthNoise.none()`` for ideal images); its draws come from ``rng`` (a generator, a seed, or None
        for seed 0). ``light`` is the direction towards the light, base frame. ``supersample``: the
        texture is the mean of ``supersample**2`` samples a pixel (1: one).
        """
        noise = DepthNoise() if noise is None else noise
        clean = self.render_clean(T_base_cam, K, width, height, light, supersample, noise.optical_blur_px)
        if isinstance(rng, np.random.Generator):
            seed = int(rng.integers(1 << 31))
        else:
            seed = int(rng or 0)
        unblurred = dataclasses.replace(noise, optical_blur_px=0.0)  # the lens blur is in the clean view
        return self._noise_renderer.apply_noise(clean, unblurred, seed, timestamp).frame


# -- example scenes ---------------------------------------------------------------------------------
def _pose(pose: Sequence[float] | np.ndarray) -> np.ndarray:
    p = np.asarray(pose, float)
    return p if p.shape == (4, 4) else pose_from_xyzrpy(p)


def flat_panel(
    weave: Weave = "twill",
    angle_deg: float = 0.0,
    shear_deg: float = 0.0,
    size_mm: tuple[float, float] = (400.0, 300.0),
    pose: Sequence[float] | np.ndarray = (500.0, 0.0, 5.0, 0.0, 0.0, 0.0),
    table_z_mm: float = 0.0,
    **textile,
) -> TextileScene:
    """A flat 400 x 300 mm textile panel on a 5 mm tool plate (not drawn) on the table.

    ``pose`` is ``[x, y, z, roll, pitch, yaw]`` (mm, degrees) or a 4x4 ``T_base_part``; ``textile`` holds
    further :class:`TextileSpec` fields (``yarns_per_cm``, ``material``, ``seed``...).
    """
    spec = TextileSpec(weave=weave, angle_deg=angle_deg, shear_deg=shear_deg, **textile)
    return TextileScene([TextilePart("flat", _pose(pose), size_mm, spec)], table_z_mm)


def draped_dome(
    weave: Weave = "twill",
    angle_deg: float = 0.0,
    shear_deg: float = 12.0,
    radius_mm: float = 250.0,
    height_mm: float = 70.0,
    size_mm: tuple[float, float] = (420.0, 420.0),
    pose: Sequence[float] | np.ndarray = (500.0, 0.0, 5.0, 0.0, 0.0, 0.0),
    table_z_mm: float = 0.0,
    **textile,
) -> TextileScene:
    """A textile draped over a spherical-cap dome (radius 250 mm, 70 mm high, base 347 mm across) on a
    420 x 420 mm flange, 5 mm above the table, with draping shear growing along the diagonals."""
    spec = TextileSpec(weave=weave, angle_deg=angle_deg, shear_deg=shear_deg, **textile)
    part = TextilePart("dome", _pose(pose), size_mm, spec, radius_mm=radius_mm, height_mm=height_mm)
    return TextileScene([part], table_z_mm)


def curved_panel(
    weave: Weave = "twill",
    angle_deg: float = 0.0,
    shear_deg: float = 0.0,
    radius_mm: float = 400.0,
    size_mm: tuple[float, float] = (400.0, 300.0),
    pose: Sequence[float] | np.ndarray = (500.0, 0.0, 5.0, 0.0, 0.0, 0.0),
    table_z_mm: float = 0.0,
    **textile,
) -> TextileScene:
    """A panel curved about its y axis (radius 400 mm, 400 mm chord, 300 mm long: 54 mm high at the crown),
    its straight edges 5 mm above the table."""
    spec = TextileSpec(weave=weave, angle_deg=angle_deg, shear_deg=shear_deg, **textile)
    part = TextilePart("cylinder", _pose(pose), size_mm, spec, radius_mm=radius_mm)
    return TextileScene([part], table_z_mm)


# -- a broad family of textiles, and a held-out part of it ----------------------------------------------
#: The families :func:`random_textile` draws from.
FAMILIES: tuple[str, ...] = ("ud", "ncf", "plain", "twill", "twill31", "satin5", "satin8", "triaxial")
#: Seeds a method may be tuned on, of every family (0-99 are the ones the benchmark uses).
TUNING_SEEDS = range(0, 5000)
#: The held-out set: these seeds of every family. No parameter of the fibre methods is tuned on them, nor
#: looked at while tuning; the benchmark reports them separately. (Until the second round of issue 17 the
#: held-out set was seeds 1000-1099 and every seed of the 3/1 twill and the 8-harness satin; the first round
#: looked at those while tuning, so they are tuning seeds now and these seeds replace them.)
HELD_OUT_SEEDS = range(5000, 5100)
#: Families held out whole: none any more (the 3/1 twill and the 8-harness satin were, see above).
HELD_OUT_FAMILIES: tuple[str, ...] = ()


def held_out(family: str, seed: int) -> bool:
    """Whether a draw of :func:`random_textile` belongs to the held-out set (``family`` is kept for the
    callers: no family is held out whole any more)."""
    return family in HELD_OUT_FAMILIES or seed in HELD_OUT_SEEDS


@dataclass(frozen=True)
class Imaging:
    """How a frame of a random textile is taken: lens blur and colour noise (the :class:`DepthNoise`
    fields), JPEG quality (None: no compression), and a lighting gradient (the brightness changes by up to
    ``gradient`` of its mean across the image, along ``gradient_deg``)."""

    blur_px: float = 0.7
    color_sigma: float = 3.0
    jpeg_quality: int | None = None
    gradient: float = 0.0
    gradient_deg: float = 0.0
    light: tuple[float, float, float] = DEFAULT_LIGHT

    def noise(self) -> DepthNoise:
        """The D435's noise with this lens blur and colour noise."""
        return DepthNoise(optical_blur_px=self.blur_px, color_sigma=self.color_sigma)


def random_textile(family: str, seed: int) -> tuple[TextileSpec, Imaging]:
    """A textile of ``family`` (one of :data:`FAMILIES`) and the imaging conditions, drawn from ``seed``:
    yarn spacing 3-10 yarns/cm, profile, gaps 0-25 % (non-crimp fabrics 8-25 %: the lower ply shows
    through), float boundaries, each system's brightness (either way round, or equal), streaks, crimp,
    carbon, glass or aramid, first-system angle, stitching on UD (binder) and NCF (tricot); blur, noise,
    JPEG artefacts and a lighting gradient.

    >>> spec, imaging = random_textile("satin5", 3)
    >>> spec.weave, 3.0 <= spec.yarns_per_cm <= 10.0, held_out("satin5", 3), held_out("satin8", 5003)
    ('satin5', True, False, True)
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {', '.join(FAMILIES)}, got {family!r}")
    rng = np.random.default_rng([FAMILIES.index(family), int(seed)])
    n = len(WEAVE_SYSTEMS[family])
    gains = np.ones(n)
    kind = rng.integers(3)  # equal, the first brighter, the others brighter
    contrast = rng.uniform(0.35, 0.85)
    if kind == 1:
        gains[1:] = contrast
    elif kind == 2:
        gains[0] = contrast
    gap = rng.uniform(0.08, 0.25) if family == "ncf" else (rng.uniform(0.0, 0.25) if rng.random() < 0.8 else 0.0)
    material = str(rng.choice(["carbon", "carbon", "carbon", "glass", "aramid"]))
    stitch = "binder" if family == "ud" and rng.random() < 0.7 else ("tricot" if family == "ncf" else "none")
    spec = TextileSpec(
        weave=family,  # type: ignore[arg-type]
        yarns_per_cm=float(rng.uniform(3.0, 10.0)),
        angle_deg=float(rng.uniform(-90.0, 90.0)),
        material=material,  # type: ignore[arg-type]
        seed=int(rng.integers(1 << 30)),
        profile=str(rng.choice(["crowned", "flat", "elliptical"])),  # type: ignore[arg-type]
        fill=float(1.0 - gap),
        boundary=str(rng.choice(["dark", "soft", "sharp"])),  # type: ignore[arg-type]
        system_gain=tuple(float(g) for g in gains) if n > 1 else None,
        streaks=float(rng.uniform(0.01, 0.12)),
        crimp=float(rng.uniform(0.0, 0.5)) if family not in ("ud", "ncf") else 0.0,
        stitch=stitch,  # type: ignore[arg-type]
        stitch_mm=float(rng.uniform(4.0, 10.0)),
        stitch_angle_deg=float(rng.choice([90.0, 45.0, -45.0])) if family == "ud" else 45.0,
        sheen=float(rng.uniform(0.0, 0.3)) if material == "carbon" else None,
    )
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    imaging = Imaging(
        blur_px=float(rng.uniform(0.4, 1.0)),
        color_sigma=float(rng.uniform(1.0, 5.0)),
        jpeg_quality=int(rng.integers(60, 95)) if rng.random() < 0.5 else None,
        gradient=float(rng.uniform(0.0, 0.4)),
        gradient_deg=float(rng.uniform(0.0, 360.0)),
        light=tuple(float(v) for v in light / np.linalg.norm(light)),
    )
    return spec, imaging


def degrade(frame: Frame, imaging: Imaging) -> Frame:
    """A frame with ``imaging``'s lighting gradient and JPEG compression applied to its colour (the blur
    and the noise come with the render: :meth:`Imaging.noise`)."""
    rgb = frame.color.astype(np.float32)
    h, w = rgb.shape[:2]
    if imaging.gradient > 0:
        th = math.radians(imaging.gradient_deg)
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
        ramp = ((cols - w / 2.0) * math.cos(th) + (rows - h / 2.0) * math.sin(th)) / max(w, h)
        rgb *= (1.0 + imaging.gradient * ramp)[..., None]
    out = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    if imaging.jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(imaging.jpeg_quality)])
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return dataclasses.replace(frame, color=out)
