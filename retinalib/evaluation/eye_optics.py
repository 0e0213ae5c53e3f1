"""Which lens-distortion model fits the eye's optics? (notebook 08, issue #26 item 3)

A fundus camera focused at infinity records a retinal point along its chief ray through the eye
(:mod:`retinalib.synthetic.schematic_fundus`); the camera itself adds no distortion, so every
non-linearity of the traced mapping retina -> pixel is the eye's. This module samples that mapping
for one view and fits each candidate lens model to it.

**The distortion the eye adds** (the definition used throughout). For a retinal point ``P`` (eye
optical frame, mm) the *ideal* pixel is the one a distortion-free pinhole camera would give:

    u = pi(R (P - s')),     x_ideal = c + f u,     pi(X) = (X_1 / X_3, X_2 / X_3)             (1)

- the projection centre ``s'`` is the view's **paraxial exit pupil point**, the point the chief rays
  pass through in the vitreous in the paraxial limit (:func:`~retinalib.synthetic.schematic_rig.paraxial_pinhole`:
  paraxially the view *is* this pinhole, exactly); it is held fixed: the lens models below act in the
  image, they cannot move a projection centre;
- ``c`` is the image centre (the principal point and the distortion centre, as in the paper's LDU and
  :meth:`~retinalib.geometry.distortion.DistortionFrame.for_image`); pixels are square;
- the **focal length** ``f`` (px) and the **orientation** ``R`` (three angles from the paraxial
  pinhole's) are free in every fit: a fundus camera's user knows neither the focal length of camera +
  eye nor the exact pose (structure from motion estimates both), so a model is not charged for what a
  focal length or a small turn of the camera absorbs.

The same fits are made with the projection centre **fitted** as well (``centre="fitted"``, three more
parameters common to every model: the best pinhole of all, a camera resection on the known retina, as
a reconstruction that estimates each camera's centre could find it). The two answers differ: the retina
is curved, so moving the centre along the axis moves its edge in the image radially, as kc1 does. On
the Navarro eye a centred view is nearly a pinhole (below 0.01 px RMS at 50 degrees) a few
millimetres behind the exit pupil, while against the exit pupil pinhole it shows a pincushion of kc1
about +0.2; an off-axis field leaves about a pixel with the centre held, whatever the model.

A lens model maps ``u`` to distorted normalised coordinates ``u_d = D(u; k)`` and the pixel is
``c + f u_d``; the distortion the eye adds is what remains between the traced pixel and the best
``f``, ``R`` with no ``D``, and a model fits it as far as its residual falls. The models
(:data:`FIT_MODELS`, number of coefficients in brackets):

- ``pinhole`` (0): no distortion, (1) alone (CABA's camera);
- ``LDU(1)``..``LDU(5)`` (3, 1, 2, 1, 5): table I's subsets of eq. 13-14 (kc1..kc5,
  :data:`~retinalib.geometry.distortion.DISTORTION_MODELS`);
- ``Brown-Conrady`` (5): OpenCV's (k1, k2, p1, p2, k3) through ``cv2.projectPoints``. It is the same
  model as LDU(5) (kc1..kc5 are OpenCV's k1, k2, k3, p1, p2); it is fitted by OpenCV's own code as an
  independent check of the fits, and must give LDU(5)'s residual;
- ``division`` (1): Fitzgibbon's one-parameter division model, ``u = u_d / (1 + lambda |u_d|^2)``,
  inverted in closed form, ``u_d = 2 u / (1 + sqrt(1 - 4 lambda |u|^2))``.

Fits are least squares (``scipy.optimize.least_squares``, Levenberg-Marquardt) on the traced pixels,
noise-free and with Gaussian noise of ``noise_px`` per coordinate (a seeded ``np.random.Generator``).
Per model: the RMS of the 2-D residual length (px), its maximum, and the BIC of the noisy fit in
:func:`retinalib.curvature.model_selection.model_bic`'s convention (``N ln(RSS / N) + p ln N`` over
``N = 2 n`` coordinates, ``p`` the model's coefficients; ``f`` and ``R`` are common to every model and
dropped). BIC on noise-free data only says which model is closest (its RSS is the model error, not a
likelihood), so selection uses the noisy fit.

**e2 does not apply.** The paper's e2 (eq. 22, :func:`retinalib.geometry.quadric.surface_error`) is the
departure of a 3-D reconstruction from its fitted sphere; a fit of one view's 2-D mapping has no
reconstruction, so no e2 is reported here (and no 2-D surrogate is offered in its place).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from retinalib.geometry.information import bic
from retinalib.errors import InputError
from retinalib.geometry.distortion import DISTORTION_MODELS, distort_normalised, focal_px_of_field
from retinalib.synthetic.scene import SceneConfig
from retinalib.synthetic.schematic_eye import SchematicEye
from retinalib.synthetic.schematic_fundus import EyeView, centred_view, etdrs_views, pixel_to_retina
from retinalib.synthetic.schematic_rig import paraxial_pinhole

#: The lens models fitted, with their number of coefficients (f and the orientation come on top, in every fit).
FIT_MODELS: dict[str, int] = {"pinhole": 0, **{f"LDU({m})": len(DISTORTION_MODELS[m]) for m in sorted(DISTORTION_MODELS)},
                              "Brown-Conrady": 5, "division": 1}
#: Models that contain a smaller one (every coefficient of the smaller is free in the larger): residuals must not rise.
NESTED = (("pinhole", "LDU(2)"), ("LDU(2)", "LDU(1)"), ("LDU(1)", "LDU(5)"), ("pinhole", "LDU(4)"),
          ("LDU(4)", "LDU(3)"), ("LDU(3)", "LDU(5)"), ("pinhole", "division"))
#: The image the camera makes (px): square, the field across its width, the circular aperture inscribed.
IMAGE_SIZE_PX = (1000, 1000)
_COMMON = 4  # f and three angles of the orientation, in every fit


@dataclass(frozen=True)
class MappingSamples:
    """Traced pairs of one view: ``pixels`` (n, 2) and the ``retina_mm`` (n, 3, eye optical frame) seen there.

    ``centre_mm`` and ``rotation`` are the paraxial pinhole's projection centre (held) and camera-from-eye
    axes (the start of the free orientation); ``principal_px`` the image centre; ``focal_px`` the paraxial
    pinhole's focal length (the start of the free one).
    """

    pixels: np.ndarray
    retina_mm: np.ndarray
    centre_mm: np.ndarray
    rotation: np.ndarray
    principal_px: tuple[float, float]
    focal_px: float


@dataclass(frozen=True)
class ModelFit:
    """One lens model fitted to traced pixels: its parameters and residuals (px)."""

    model: str
    n_coefficients: int
    focal_px: float
    rotation_vector: np.ndarray  # the orientation's turn from the paraxial pinhole's (rad)
    centre_mm: np.ndarray  # the projection centre (eye optical frame)
    coefficients: np.ndarray
    residual_px: np.ndarray  # (n, 2): traced (or noisy) pixel minus the model's pixel
    converged: bool
    centre: str = "exit pupil"

    @property
    def rms_px(self) -> float:
        """RMS of the 2-D residual length."""
        return float(np.sqrt(np.mean(np.sum(self.residual_px**2, axis=1))))

    @property
    def max_px(self) -> float:
        return float(np.max(np.linalg.norm(self.residual_px, axis=1)))

    def bic(self) -> float:
        """BIC in :func:`~retinalib.curvature.model_selection.model_bic`'s convention (RSS = RMS^2 n over 2 n coordinates)."""
        n = len(self.residual_px)
        return bic(self.rms_px**2 * n, 2 * n, self.n_coefficients)


def _check_model(model: str) -> str:
    if model not in FIT_MODELS:
        raise InputError(f"model must be one of {', '.join(FIT_MODELS)}, got {model!r}")
    return model


def ldu_number(model: str) -> int | None:
    """Return table I's number of ``"LDU(m)"`` (None for the other models).

    >>> ldu_number("LDU(2)"), ldu_number("division")
    (2, None)
    """
    return int(model[4:-1]) if model.startswith("LDU(") else None


def ideal_normalised(retina_mm: np.ndarray, centre_mm: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Return ``u = pi(R (P - s'))`` of (1): the ideal pinhole's normalised coordinates (n, 2)."""
    q = (np.asarray(retina_mm, float) - np.asarray(centre_mm, float)) @ np.asarray(rotation, float).T
    return q[:, :2] / q[:, 2:3]


def divide_normalised(uv: np.ndarray, lam: float) -> np.ndarray:
    """Return the division model's distorted coordinates of undistorted ``uv`` (n, 2): the closed-form inverse.

    >>> u_d = divide_normalised(np.array([[0.3, 0.1]]), 0.2)
    >>> bool(np.allclose(u_d / (1 + 0.2 * np.sum(u_d**2)), [[0.3, 0.1]]))
    True
    """
    uv = np.asarray(uv, float)
    r2 = np.sum(uv**2, axis=-1, keepdims=True)
    return 2.0 * uv / (1.0 + np.sqrt(np.maximum(1.0 - 4.0 * lam * r2, 0.0)))


def _expand_ldu(model: str, coefficients: np.ndarray) -> np.ndarray:
    k = np.zeros(5)
    k[list(DISTORTION_MODELS[ldu_number(model)])] = coefficients
    return k


def model_pixels(model: str, focal_px: float, rotation: np.ndarray, centre_mm: np.ndarray, coefficients,
                 samples: MappingSamples) -> np.ndarray:
    """Return the pixels (n, 2) that ``model`` with ``focal_px``, camera-from-eye ``rotation``, projection centre
    ``centre_mm`` and its ``coefficients`` gives for ``samples.retina_mm`` (principal point ``samples.principal_px``)."""
    _check_model(model)
    coefficients = np.asarray(coefficients, float)
    c = np.asarray(samples.principal_px)
    if model == "Brown-Conrady":  # OpenCV's own projection: an independent implementation of LDU(5)
        rvec = cv2.Rodrigues(np.asarray(rotation, float))[0]
        tvec = -np.asarray(rotation, float) @ np.asarray(centre_mm, float)
        k = np.array([[focal_px, 0.0, c[0]], [0.0, focal_px, c[1]], [0.0, 0.0, 1.0]])
        return cv2.projectPoints(samples.retina_mm.reshape(-1, 1, 3), rvec, tvec, k, coefficients)[0].reshape(-1, 2)
    u = ideal_normalised(samples.retina_mm, centre_mm, rotation)
    if model == "division":
        u = divide_normalised(u, coefficients[0])
    elif model != "pinhole":
        u = distort_normalised(u, _expand_ldu(model, coefficients))
    return c + focal_px * u


#: Where the ideal pinhole's projection centre is: held at the paraxial exit pupil point, or fitted too.
CENTRES = ("exit pupil", "fitted")


def fit_model(model: str, samples: MappingSamples, pixels: np.ndarray | None = None,
              centre: str = "exit pupil") -> ModelFit:
    """Fit ``model`` to ``pixels`` (default ``samples.pixels``) by least squares: f, orientation, coefficients.

    ``centre="exit pupil"`` holds the projection centre at ``samples.centre_mm`` (definition (1));
    ``"fitted"`` frees it too (three more parameters: the best pinhole of all, a camera resection on the
    known retina). The start is the paraxial pinhole (``samples.focal_px``, ``samples.rotation``,
    ``samples.centre_mm``) with no distortion.
    """
    n_k = FIT_MODELS[_check_model(model)]
    if centre not in CENTRES:
        raise InputError(f"centre must be one of {', '.join(CENTRES)}, got {centre!r}")
    pixels = samples.pixels if pixels is None else np.asarray(pixels, float)
    n_c = 3 if centre == "fitted" else 0
    start = samples.rotation

    def unpack(x):
        shift = x[4:4 + n_c] if n_c else 0.0
        return x[0], Rotation.from_rotvec(x[1:4]).as_matrix() @ start, samples.centre_mm + shift, x[4 + n_c:]

    def residual(x):
        return (pixels - model_pixels(model, *unpack(x), samples)).ravel()

    x0 = np.concatenate([[samples.focal_px], np.zeros(3 + n_c + n_k)])
    scale = np.concatenate([[0.01 * samples.focal_px], np.full(3, 1e-3), np.full(n_c, 0.1), np.full(n_k, 1e-2)])
    fit = least_squares(residual, x0, x_scale=scale, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=1000)
    f, _, centre_mm, k = unpack(fit.x)
    return ModelFit(model, n_k, float(f), fit.x[1:4].copy(), np.asarray(centre_mm, float).copy(), k.copy(),
                    fit.fun.reshape(-1, 2), bool(fit.success), centre)


def view_through_eye(eye: SchematicEye, field_deg: float, off_axis_deg: float = 0.0,
                     image_size_px: tuple[int, int] = IMAGE_SIZE_PX) -> EyeView:
    """Return a fundus camera of field ``field_deg`` (in air, across the image width) through ``eye``.

    ``off_axis_deg`` 0: the centred view (:func:`~retinalib.synthetic.schematic_fundus.centred_view`, pupil
    point at the pupil's centre); otherwise the ETDRS field at that angle
    (:func:`~retinalib.synthetic.schematic_fundus.etdrs_views`: the eye turned about its centre of rotation,
    the camera re-centred on the pupil, no stereo shift).
    """
    if not 1.0 <= field_deg <= 80.0:
        raise InputError(f"field_deg must be between 1 and 80 degrees, got {field_deg!r}")
    w, h = image_size_px
    focal = focal_px_of_field(w, field_deg)
    if off_axis_deg == 0.0:
        return replace(centred_view(eye, focal, ((w - 1) / 2.0, (h - 1) / 2.0)), name=f"centred {field_deg:g} deg")
    config = SceneConfig(field_of_view_deg=float(field_deg), image_size_px=tuple(image_size_px), pupil_shift_mm=0.0,
                         field_rotation_deg=abs(float(off_axis_deg)), n_fields=2)
    view = etdrs_views(eye, config)[2 if off_axis_deg > 0 else 0]
    return replace(view, name=f"field at {off_axis_deg:+g} deg, {field_deg:g} deg")


def sample_mapping(view: EyeView, n_points: int, rng: np.random.Generator, aperture: float = 0.5) -> MappingSamples:
    """Return ``n_points`` traced pairs: pixels uniform over the circular aperture, the retina seen there.

    The aperture is a disc of radius ``aperture`` times the image width about the principal point (0.5:
    inscribed, as the field angle is quoted across it). Pixels that see no retina are dropped.
    """
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)) or n_points < 20:
        raise InputError(f"n_points must be a whole number >= 20, got {n_points!r}")
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy Generator, got {type(rng).__name__}")
    width = 2.0 * view.principal_px[0] + 1.0
    radius = aperture * width * np.sqrt(rng.uniform(0.0, 1.0, n_points))
    angle = rng.uniform(0.0, 2.0 * np.pi, n_points)
    pixels = np.asarray(view.principal_px) + np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    return samples_at(view, pixels)


def samples_at(view: EyeView, pixels: np.ndarray) -> MappingSamples:
    """Return the traced pairs of ``view`` at ``pixels`` (n, 2); pixels that see no retina are dropped."""
    pixels = np.asarray(pixels, float)
    retina = pixel_to_retina(view, pixels)
    seen = np.isfinite(retina).all(axis=1)
    if seen.sum() < 20:
        raise InputError(f"view {view.name!r}: only {int(seen.sum())} of {len(pixels)} pixels see the retina")
    k, rot, centre = paraxial_pinhole(view)
    return MappingSamples(pixels[seen], retina[seen], centre, rot, tuple(view.principal_px), float(k[0, 0]))


@dataclass(frozen=True)
class ViewStudy:
    """Every model fitted to one view: ``exact`` (noise-free) and ``noisy`` fits, keyed by model."""

    view: EyeView
    samples: MappingSamples
    noise_px: float
    noisy_pixels: np.ndarray  # the traced pixels with the noise drawn once
    exact: dict
    noisy: dict
    centre: str = "exit pupil"

    def selected(self) -> str:
        """The model with the lowest BIC of the noisy fit (ties: the one with fewer coefficients, then the first)."""
        return min(self.noisy, key=lambda m: (round(self.noisy[m].bic(), 9), FIT_MODELS[m]))

    def rows(self) -> list[dict]:
        """One row per model: coefficients, RMS and max (noise-free and noisy, px), BIC (noisy), BIC rank."""
        order = sorted(self.noisy, key=lambda m: (round(self.noisy[m].bic(), 9), FIT_MODELS[m]))
        best = self.noisy[order[0]].bic()
        out = []
        for m, exact in self.exact.items():
            noisy = self.noisy[m]
            common = _COMMON + (3 if self.centre == "fitted" else 0)
            depth = float(exact.centre_mm[2] - self.samples.centre_mm[2])
            out.append({"model": m, "centre": self.centre, "n_coefficients": FIT_MODELS[m],
                        "n_parameters": FIT_MODELS[m] + common, "centre_behind_exit_pupil_mm": depth,
                        "rms_exact_px": exact.rms_px, "max_exact_px": exact.max_px, "rms_noisy_px": noisy.rms_px,
                        "max_noisy_px": noisy.max_px, "bic": noisy.bic(), "delta_bic": noisy.bic() - best,
                        "bic_rank": order.index(m) + 1, "focal_px": exact.focal_px,
                        "coefficients": [float(v) for v in exact.coefficients]})
        return out


def study_view(view: EyeView, n_points: int, noise_px: float, rng: np.random.Generator,
               models=tuple(FIT_MODELS), centre: str = "exit pupil") -> ViewStudy:
    """Sample ``view``'s traced mapping and fit every model in ``models``, noise-free and with ``noise_px`` noise.

    ``centre``: the projection centre held at the exit pupil point or fitted (:func:`fit_model`).
    """
    if not (math.isfinite(noise_px) and noise_px > 0):
        raise InputError(f"noise_px must be > 0 (BIC needs noise), got {noise_px!r}")
    samples = sample_mapping(view, n_points, rng)
    noisy_pixels = samples.pixels + rng.normal(0.0, noise_px, samples.pixels.shape)
    exact = {m: fit_model(m, samples, centre=centre) for m in models}
    noisy = {m: fit_model(m, samples, noisy_pixels, centre=centre) for m in models}
    return ViewStudy(view, samples, float(noise_px), noisy_pixels, exact, noisy, centre)


def refit(study: ViewStudy, centre: str) -> ViewStudy:
    """Return ``study`` with every model fitted again on the same samples and noise, the centre ``centre``."""
    exact = {m: fit_model(m, study.samples, centre=centre) for m in study.exact}
    noisy = {m: fit_model(m, study.samples, study.noisy_pixels, centre=centre) for m in study.exact}
    return ViewStudy(study.view, study.samples, study.noise_px, study.noisy_pixels, exact, noisy, centre)


def residual_map(study: ViewStudy, model: str, grid: int = 15) -> list[dict]:
    """Return the noise-free fit's residual vectors (px) of ``model`` on a ``grid`` x ``grid`` lattice in the aperture.

    Rows: pixel x, y and residual dx, dy (traced minus model) for the plots; the fit is the one of
    :func:`study_view` (on its random samples), evaluated at lattice pixels traced afresh.
    """
    fit = study.exact[_check_model(model)]
    c = np.asarray(study.samples.principal_px)
    radius = c[0] + 0.5
    xs = np.linspace(-radius, radius, grid) * (1 - 1e-9)
    xx, yy = np.meshgrid(xs, xs)
    inside = np.hypot(xx, yy) <= radius
    lattice = samples_at(study.view, c + np.column_stack([xx[inside], yy[inside]]))
    rot = Rotation.from_rotvec(fit.rotation_vector).as_matrix() @ study.samples.rotation
    d = lattice.pixels - model_pixels(model, fit.focal_px, rot, fit.centre_mm, fit.coefficients, lattice)
    return [{"model": model, "centre": study.centre, "x_px": float(p[0]), "y_px": float(p[1]), "dx_px": float(v[0]),
             "dy_px": float(v[1])}
            for p, v in zip(lattice.pixels, d)]


def distortion_kind(study: ViewStudy) -> str:
    """``"pincushion"`` where LDU(2)'s fitted kc1 is positive (points land further out than the pinhole's),
    ``"barrel"`` where negative (noise-free fit)."""
    kc1 = float(study.exact["LDU(2)"].coefficients[0])
    return "pincushion" if kc1 > 0 else "barrel" if kc1 < 0 else "none"


#: LDU(2) is called adequate where its systematic misfit (noise-free RMS) is at most this many times the noise sigma.
ADEQUATE_MISFIT_OVER_NOISE = 1.0


def answer_rows(model_rows: list[dict], noise_px: float) -> list[dict]:
    """Per field width, view and centre, over the axial lengths: the model BIC picks, whether LDU(2) is adequate.

    ``model_rows`` are :meth:`ViewStudy.rows` with ``field_deg``, ``view`` and ``axial_length_mm`` added.
    LDU(2) is *adequate* where its noise-free RMS is at most :data:`ADEQUATE_MISFIT_OVER_NOISE` times
    ``noise_px`` on every eye (a systematic misfit no larger than the noise sigma per coordinate: the noisy
    residual then rises by at most sqrt(3 / 2) over the noise's own).
    """
    out = []
    for key in dict.fromkeys((r["field_deg"], r["view"], r["centre"]) for r in model_rows):
        rows = [r for r in model_rows if (r["field_deg"], r["view"], r["centre"]) == key]
        eyes = list(dict.fromkeys(r["axial_length_mm"] for r in rows))
        picks = [next(r["model"] for r in rows if r["axial_length_mm"] == a and r["bic_rank"] == 1) for a in eyes]
        ldu2 = [r for r in rows if r["model"] == "LDU(2)"]
        pin = [r for r in rows if r["model"] == "pinhole"]
        worst = max(r["rms_exact_px"] for r in ldu2)
        out.append({"field_deg": key[0], "view": key[1], "centre": key[2], "bic_picks": " / ".join(picks),
                    "bic_pick_most_eyes": max(dict.fromkeys(picks), key=picks.count),
                    "pinhole_rms_exact_px_max": max(r["rms_exact_px"] for r in pin),
                    "ldu2_rms_exact_px_max": worst, "ldu2_max_exact_px_max": max(r["max_exact_px"] for r in ldu2),
                    "ldu2_delta_bic_max": max(r["delta_bic"] for r in ldu2), "noise_px": noise_px,
                    "ldu2_adequate": bool(worst <= ADEQUATE_MISFIT_OVER_NOISE * noise_px),
                    "axial_lengths_mm": " / ".join(f"{a:g}" for a in eyes)})
    return out
