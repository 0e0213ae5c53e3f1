"""A ray-traced schematic eye: exact tracing through rotationally symmetric conicoids.

Frame (the **eye optical frame**, millimetres): origin at the corneal vertex, +z along the
optical axis into the eye, x right, y down (as the fundus cameras of
:mod:`retinalib.synthetic.scene`). Every surface is a conicoid of revolution about the z axis
with its vertex at ``(0, 0, vertex_z_mm)``; in its vertex frame (``z`` measured from the vertex)
it is the quadric

    c (x^2 + y^2 + (1 + Q) z^2) - 2 z = 0,    c = 1 / R,                       (1)

whose sheet through the vertex is the sag z = c r^2 / (1 + sqrt(1 - (1 + Q) c^2 r^2)); written
with the curvature c, a flat surface (R infinite) is c = 0. Q = 0 is a sphere, -1 < Q < 0 a
prolate and Q > 0 an oblate ellipsoid, Q = -1 a paraboloid, Q < -1 a hyperboloid.

A ray ``o + t d`` meets (1) where ``a t^2 + 2 b t + g = 0`` with
``a = c (dx^2 + dy^2 + (1+Q) dz^2)``, ``b = c (ox dx + oy dy + (1+Q) oz dz) - dz`` and
``g = c (ox^2 + oy^2 + (1+Q) oz^2) - 2 oz`` (Spencer & Murty 1962, J. Opt. Soc. Am. 52, 672).
Of the two roots the tracer keeps the nearest one ahead of the ray (t > 0) that lies on the
vertex sheet (``1 - (1+Q) c z >= 0``, the sign of the square root in the sag) and within the
surface's clear semi-diameter; a ray with no such root *misses*. Refraction is the vector form of
Snell's law (e.g. Glassner, *An Introduction to Ray Tracing*, 1989, ch. 6):

    d' = mu d + (mu cos_i - sqrt(1 - mu^2 (1 - cos_i^2))) N,   mu = n / n',  cos_i = -N . d   (2)

with the unit normal N facing the incoming ray. Where ``mu^2 (1 - cos_i^2) > 1`` the ray is
totally internally reflected: that is refused (:class:`RayTraceError`) or flagged, never bent.

The default eye is the Escudero-Sanz & Navarro (1999) wide-angle schematic eye (J. Opt. Soc.
Am. A 16, 1881), unaccommodated, at 543 nm (:meth:`SchematicEye.navarro_1999`). Its paraxial
properties come twice: from the tracer (a ray at a small height, :func:`traced_paraxial`) and
from the ray-transfer (ABCD) matrices of the same surfaces (:func:`paraxial_matrix`, eq. 3);
the tests hold them together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from retinalib.errors import InputError

#: Failure codes of a traced ray (:attr:`RayTrace.status`).
RAY_OK, RAY_MISSED, RAY_TIR = 0, 1, 2
_STATUS_TEXT = {RAY_MISSED: "misses the surface (no intersection on its vertex sheet within its clear semi-diameter)",
                RAY_TIR: "is totally internally reflected"}


class RayTraceError(InputError):
    """A ray cannot pass a surface: it misses it, or is totally internally reflected there."""


@dataclass(frozen=True)
class Surface:
    """One refracting (or, for the retina, image) surface: a conicoid of revolution, eq. (1).

    ``radius_mm`` is signed (positive: centre of curvature behind the vertex, +z); ``math.inf``
    is a plane. ``thickness_mm`` is the axial distance to the next surface's vertex and
    ``index_after`` the refractive index behind this surface.
    """

    name: str
    radius_mm: float
    conic: float
    thickness_mm: float
    index_after: float
    semi_diameter_mm: float = math.inf

    def __post_init__(self):
        for key in ("radius_mm", "conic", "thickness_mm", "index_after", "semi_diameter_mm"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise InputError(f"surface {self.name!r}: {key} must be a number, got {value!r}")
        if self.radius_mm == 0:
            raise InputError(f"surface {self.name!r}: radius_mm must be non-zero (math.inf for a plane)")
        if self.thickness_mm < 0 or not math.isfinite(self.thickness_mm):
            raise InputError(f"surface {self.name!r}: thickness_mm must be finite and >= 0, got {self.thickness_mm}")
        if not 1.0 <= self.index_after <= 3.0:
            raise InputError(f"surface {self.name!r}: index_after must be between 1 and 3, got {self.index_after}")
        if not self.semi_diameter_mm > 0:
            raise InputError(f"surface {self.name!r}: semi_diameter_mm must be > 0, got {self.semi_diameter_mm}")

    @property
    def curvature_per_mm(self) -> float:
        return 0.0 if math.isinf(self.radius_mm) else 1.0 / self.radius_mm


@dataclass(frozen=True)
class SchematicEye:
    """A schematic eye: surfaces front to back, the last one the retina (eye optical frame, mm).

    ``stop_surface`` is the index of the surface whose vertex plane holds the aperture stop (the
    pupil, of radius ``pupil_radius_mm``); the index in front of the cornea is ``index_before``.
    """

    name: str
    surfaces: tuple[Surface, ...]
    index_before: float = 1.0
    wavelength_nm: float = 543.0
    stop_surface: int = 2
    pupil_radius_mm: float = 4.0

    def __post_init__(self):
        if len(self.surfaces) < 2 or not all(isinstance(s, Surface) for s in self.surfaces):
            raise InputError(f"eye {self.name!r}: surfaces must be a tuple of at least two Surface (the last the retina)")
        object.__setattr__(self, "surfaces", tuple(self.surfaces))
        if not 0 <= self.stop_surface < len(self.surfaces) - 1:
            raise InputError(f"eye {self.name!r}: stop_surface must index a refracting surface, got {self.stop_surface}")
        if not 1.0 <= self.index_before <= 3.0:
            raise InputError(f"eye {self.name!r}: index_before must be between 1 and 3, got {self.index_before}")
        if not self.pupil_radius_mm > 0:
            raise InputError(f"eye {self.name!r}: pupil_radius_mm must be > 0, got {self.pupil_radius_mm}")

    @classmethod
    def navarro_1999(cls, retina_conic: float = 0.0, pupil_radius_mm: float = 4.0) -> "SchematicEye":
        """Return the Escudero-Sanz & Navarro (1999) wide-angle eye, unaccommodated, at 543 nm.

        Surfaces (radius mm, conic Q, thickness mm, index after): cornea front 7.72, -0.26, 0.55,
        1.3777; cornea back 6.50, 0, 3.05, 1.3391; lens front 10.2, -3.1316, 4.0, 1.4222; lens back
        -6.0, -1.0, 16.3203, 1.3377; retina -12.0 (a sphere; ``retina_conic`` makes it a conicoid).
        The stop is at the lens front. The pupil radius is not the paper's: 4 mm is a dilated pupil
        as in fundus photography (only the chief rays are traced, so it bounds where a camera's
        entrance pupil may sit). Clear semi-diameters (5.5 mm cornea, 4.5 mm lens, 12 mm retina) are
        ours: they only refuse rays no real eye passes.
        """
        surfaces = (Surface("cornea front", 7.72, -0.26, 0.55, 1.3777, 5.5),
                    Surface("cornea back", 6.50, 0.0, 3.05, 1.3391, 5.5),
                    Surface("lens front", 10.2, -3.1316, 4.0, 1.4222, 4.5),
                    Surface("lens back", -6.0, -1.0, 16.3203, 1.3377, 4.5),
                    Surface("retina", -12.0, float(retina_conic), 0.0, 1.3377, 12.0))
        return cls("navarro_1999", surfaces, pupil_radius_mm=pupil_radius_mm)

    def with_axial_length(self, axial_length_mm: float) -> "SchematicEye":
        """Return this eye made ``axial_length_mm`` long (corneal vertex to retinal vertex).

        What is scaled: the vitreous chamber depth (the thickness behind the last refracting
        surface) takes the whole change of axial length, and the retinal radius of curvature is
        scaled in proportion to the axial length (the retina's conic is kept); the cornea and the
        crystalline lens are unchanged. This follows the finding (Atchison et al. 2004-2005, myopic
        eyes by MRI) that axial elongation is mostly vitreous chamber depth, with a globe that
        grows; it is not Atchison's fitted model (his retinal shape change with refraction is not
        reproduced). A longer eye is then myopic, a shorter one hyperopic. Allowed: 20-28 mm.
        """
        if isinstance(axial_length_mm, bool) or not isinstance(axial_length_mm, (int, float)) \
                or not 20.0 <= axial_length_mm <= 28.0:
            raise InputError(f"axial_length_mm must be between 20 and 28 mm (a human eye), got {axial_length_mm!r}")
        change = axial_length_mm - self.axial_length_mm
        vitreous = self.surfaces[-2]
        if vitreous.thickness_mm + change <= 1.0:
            raise InputError(f"axial_length_mm {axial_length_mm:g} leaves no vitreous chamber behind "
                             f"{vitreous.name!r}")
        retina = self.surfaces[-1]
        scale = axial_length_mm / self.axial_length_mm
        surfaces = self.surfaces[:-2] + (replace(vitreous, thickness_mm=vitreous.thickness_mm + change),
                                         replace(retina, radius_mm=retina.radius_mm * scale,
                                                 semi_diameter_mm=retina.semi_diameter_mm * scale))
        return replace(self, name=f"{self.name}_axial_{axial_length_mm:g}mm", surfaces=surfaces)

    @property
    def vertex_z_mm(self) -> np.ndarray:
        """The z of every surface's vertex in the eye optical frame (the cornea front at 0)."""
        return np.concatenate([[0.0], np.cumsum([s.thickness_mm for s in self.surfaces[:-1]])])

    @property
    def axial_length_mm(self) -> float:
        """Corneal vertex to retinal vertex along the axis."""
        return float(self.vertex_z_mm[-1])

    @property
    def retina(self) -> Surface:
        return self.surfaces[-1]

    @property
    def retina_center_mm(self) -> np.ndarray:
        """Centre of the retinal conicoid (of its sphere when Q = 0) in the eye optical frame.

        The centre of (1) in its vertex frame is z = 1 / ((1 + Q) c) = R / (1 + Q).
        """
        k = 1.0 + self.retina.conic
        if k <= 0:
            raise InputError(f"eye {self.name!r}: a retina with conic {self.retina.conic} (<= -1) has no centre")
        return np.array([0.0, 0.0, self.vertex_z_mm[-1] + self.retina.radius_mm / k])

    @property
    def retina_semi_axes_mm(self) -> tuple[float, float, float]:
        """Semi-axes (lateral, lateral, axial) of the retinal ellipsoid: |R| / sqrt(1 + Q), |R| / (1 + Q)."""
        k = 1.0 + self.retina.conic
        self.retina_center_mm  # refuses k <= 0
        r = abs(self.retina.radius_mm)
        return (r / math.sqrt(k), r / math.sqrt(k), r / k)

    def index_before_surface(self, i: int) -> float:
        return self.index_before if i == 0 else self.surfaces[i - 1].index_after

    @property
    def stop_center_mm(self) -> np.ndarray:
        """Centre of the pupil (the stop's vertex) in the eye optical frame."""
        return np.array([0.0, 0.0, self.vertex_z_mm[self.stop_surface]])


@dataclass
class RayTrace:
    """Rays after a trace (eye optical frame, mm): where they end, where they go, what stopped them.

    ``path_mm`` (k + 1, n, 3) holds the origins and every surface's intersection, in tracing
    order; ``status`` is :data:`RAY_OK`, :data:`RAY_MISSED` or :data:`RAY_TIR` per ray and
    ``failed_surface`` the surface that stopped it (-1 if none). Failed rays are NaN from there on.
    """

    points_mm: np.ndarray
    directions: np.ndarray
    path_mm: np.ndarray
    status: np.ndarray
    failed_surface: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.status == RAY_OK


def intersect_conicoid(origins_mm: np.ndarray, directions: np.ndarray, radius_mm: float, conic: float,
                       semi_diameter_mm: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(t, points)`` where rays meet a conicoid (1) given in its vertex frame.

    ``t`` is the ray parameter (distance along unit ``directions``), NaN where the ray misses:
    no real root ahead (t > 1e-12), none on the vertex sheet (``1 - (1+Q) c z >= 0``), or the
    point beyond ``semi_diameter_mm`` from the axis. Of valid roots the nearest is kept.
    """
    o = np.asarray(origins_mm, float)
    d = np.asarray(directions, float)
    c = 0.0 if math.isinf(radius_mm) else 1.0 / radius_mm
    k = 1.0 + conic
    a = c * (d[..., 0] ** 2 + d[..., 1] ** 2 + k * d[..., 2] ** 2)
    b = c * (o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1] + k * o[..., 2] * d[..., 2]) - d[..., 2]
    g = c * (o[..., 0] ** 2 + o[..., 1] ** 2 + k * o[..., 2] ** 2) - 2.0 * o[..., 2]
    disc = b * b - a * g
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.where(disc >= 0, disc, np.nan))
        q = -(b + np.where(b >= 0, 1.0, -1.0) * root)  # no cancellation (Numerical Recipes 5.6)
        t1 = np.where(a != 0, q / a, np.nan)
        t2 = np.where(q != 0, g / q, np.nan)
        best = np.full(np.shape(b), np.nan)
        limit = semi_diameter_mm * semi_diameter_mm
        for t in (t1, t2):
            x, y, z = (o[..., i] + t * d[..., i] for i in range(3))
            good = (t > 1e-12) & (1.0 - k * c * z >= -1e-12) & ~(t >= best)
            if math.isfinite(limit):
                good &= x * x + y * y <= limit
            best = np.where(good, t, best)
    return best, o + best[..., None] * d


def conicoid_normals(points_mm: np.ndarray, radius_mm: float, conic: float) -> np.ndarray:
    """Return unit normals of (1) at points in its vertex frame: grad = (c x, c y, c (1+Q) z - 1)."""
    p = np.asarray(points_mm, float)
    c = 0.0 if math.isinf(radius_mm) else 1.0 / radius_mm
    n = np.stack([c * p[..., 0], c * p[..., 1], c * (1.0 + conic) * p[..., 2] - 1.0], axis=-1)
    return n / np.sqrt(np.einsum("...i,...i->...", n, n))[..., None]


def refract(directions: np.ndarray, normals: np.ndarray, index_before: float, index_after: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(refracted unit directions, tir)`` by the vector Snell law, eq. (2).

    ``normals`` may face either way (they are turned against the incoming ray). Where ``tir``
    is true the ray is totally internally reflected and its direction is NaN (never bent).
    """
    d = np.asarray(directions, float)
    n = np.asarray(normals, float)
    cos_i = -np.einsum("...i,...i->...", n, d)
    n = np.where((cos_i < 0)[..., None], -n, n)
    cos_i = np.abs(cos_i)
    mu = index_before / index_after
    sin2_t = mu * mu * (1.0 - cos_i * cos_i)
    tir = sin2_t > 1.0
    cos_t = np.sqrt(np.where(tir, np.nan, 1.0 - sin2_t))
    out = mu * d + (mu * cos_i - cos_t)[..., None] * n
    return out / np.sqrt(np.einsum("...i,...i->...", out, out))[..., None], tir


def trace(eye: SchematicEye, origins_mm, directions, first: int = 0, last: int | None = None,
          strict: bool = True) -> RayTrace:
    """Trace rays through surfaces ``first`` to ``last`` of ``eye`` (inclusive, eye optical frame, mm).

    ``first <= last`` traces forward (into the eye), ``first > last`` backwards (out of it, each
    surface refracting from its ``index_after`` to the index before it). The rays start in the
    medium before ``first``; ``directions`` need not be unit. The retina (the last surface) is
    met, never refracted. With ``strict`` a ray that misses a surface or is totally internally
    reflected raises :class:`RayTraceError` naming the ray and the surface; otherwise it is flagged
    in the result's ``status`` and NaN from there on.
    """
    n_surf = len(eye.surfaces)
    last = n_surf - 1 if last is None else last
    if not (0 <= first < n_surf and 0 <= last < n_surf):
        raise InputError(f"first and last must index the {n_surf} surfaces of {eye.name!r}, got {first}, {last}")
    o = np.array(origins_mm, float)
    d = np.array(directions, float)
    o, d = np.broadcast_arrays(o, d)
    if o.shape[-1] != 3:
        raise InputError(f"origins_mm and directions must be (..., 3), got {np.shape(origins_mm)}, {np.shape(directions)}")
    shape = o.shape[:-1]
    o = o.reshape(-1, 3).copy()
    d = d.reshape(-1, 3) / np.linalg.norm(d.reshape(-1, 3), axis=-1, keepdims=True)
    status = np.zeros(len(o), int)
    failed = np.full(len(o), -1)
    step = 1 if last >= first else -1
    order = list(range(first, last + step, step))
    path = [o.copy()]
    z = eye.vertex_z_mm
    for i in order:
        s = eye.surfaces[i]
        vertex = np.array([0.0, 0.0, z[i]])
        t, p_local = intersect_conicoid(o - vertex, d, s.radius_mm, s.conic, s.semi_diameter_mm)
        missed = ~np.isfinite(t) & (status == RAY_OK)
        status[missed], failed[missed] = RAY_MISSED, i
        o = p_local + vertex
        if i != n_surf - 1:
            n_in, n_out = (eye.index_before_surface(i), s.index_after) if step > 0 else \
                (s.index_after, eye.index_before_surface(i))
            d, tir = refract(d, conicoid_normals(p_local, s.radius_mm, s.conic), n_in, n_out)
            tir &= status == RAY_OK
            status[tir], failed[tir] = RAY_TIR, i
        bad = status != RAY_OK
        o[bad], d[bad] = np.nan, np.nan
        path.append(o.copy())
        if strict and bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise RayTraceError(f"ray {j} (of {len(o)}) {_STATUS_TEXT[int(status[j])]} at {s.name!r} of "
                                f"{eye.name!r} ({int(bad.sum())} rays fail there)")
    return RayTrace(o.reshape(shape + (3,)), d.reshape(shape + (3,)), np.stack(path).reshape((-1,) + shape + (3,)),
                    status.reshape(shape), failed.reshape(shape))


# ---------------------------------------------------------------- paraxial optics


def paraxial_matrix(eye: SchematicEye, first: int = 0, last: int | None = None) -> np.ndarray:
    """Return the 2 x 2 ray-transfer matrix from just before ``first`` to just after ``last`` (refracting).

    On the reduced ray ``(y, n u)`` (height mm, index times slope): each surface refracts by
    ``[[1, 0], [-P, 1]]`` with power ``P = (n' - n) c`` (per mm; the conic does not act
    paraxially) and each gap of thickness ``t`` in index ``n`` transfers by ``[[1, t / n], [0, 1]]``
    (e.g. Gerrard & Burch, *Introduction to Matrix Methods in Optics*, 1975). Default ``last``: the
    last refracting surface (the one before the retina).                                   (3)
    """
    last = len(eye.surfaces) - 2 if last is None else last
    if not 0 <= first <= last < len(eye.surfaces) - 1:
        raise InputError(f"first and last must index refracting surfaces of {eye.name!r}, got {first}, {last}")
    m = np.eye(2)
    for i in range(first, last + 1):
        s = eye.surfaces[i]
        if i > first:
            gap = eye.surfaces[i - 1]
            m = np.array([[1.0, gap.thickness_mm / gap.index_after], [0.0, 1.0]]) @ m
        power = (s.index_after - eye.index_before_surface(i)) * s.curvature_per_mm
        m = np.array([[1.0, 0.0], [-power, 1.0]]) @ m
    return m


@dataclass(frozen=True)
class ParaxialProperties:
    """Equivalent power (D) and back focal distance (mm, from the last refracting surface's vertex)."""

    equivalent_power_dpt: float
    back_focal_distance_mm: float
    image_index: float

    @property
    def focal_length_image_mm(self) -> float:
        """Image-space (second) equivalent focal length n' / F."""
        return self.image_index / self.equivalent_power_dpt * 1000.0


def paraxial_properties(eye: SchematicEye) -> ParaxialProperties:
    """Return the eye's equivalent power and back focal distance from the ABCD matrix (3).

    For ``M = [[A, B], [C, D]]``, ``F = -C`` and a ray from infinity at height 1 leaves at height
    A with reduced slope C, so it crosses the axis ``BFD = -A n' / C`` behind the last surface.
    """
    (a, _), (c, _) = paraxial_matrix(eye)
    n_image = eye.surfaces[-2].index_after
    return ParaxialProperties(float(-c * 1000.0), float(-a * n_image / c), n_image)


def traced_paraxial(eye: SchematicEye, height_mm: float = 1e-4) -> ParaxialProperties:
    """Return the equivalent power and back focal distance from the exact tracer, near the axis.

    A ray parallel to the axis at ``height_mm`` is traced through every refracting surface; its
    reduced slope after the last one is ``n' u' = -F h`` and where it crosses the axis is the
    back focal point. Spherical aberration makes the error O(h^2) (1e-9 relative at 1e-4 mm).
    """
    if not 0 < height_mm < 1.0:
        raise InputError(f"height_mm must be in (0, 1) mm for a paraxial ray, got {height_mm}")
    ray = trace(eye, [height_mm, 0.0, -1.0], [0.0, 0.0, 1.0], 0, len(eye.surfaces) - 2)
    p, d = ray.points_mm, ray.directions
    n_image = eye.surfaces[-2].index_after
    slope = d[0] / d[2]
    power = -n_image * slope / height_mm * 1000.0
    bfd = p[2] - p[0] / slope - eye.vertex_z_mm[-2]
    return ParaxialProperties(float(power), float(bfd), n_image)
