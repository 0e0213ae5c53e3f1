"""The retinal shape a curvature result reports: sphere or conicoid of revolution, chosen by BIC (``result.json``).

The reconstruction's points are fitted by :func:`retinalib.geometry.conicoid.fit_conicoid` (vertex
radius R, asphericity Q, axis free; Atchison et al., IOVS 46:2698, 2005) and by the geometric sphere;
:func:`retinalib.geometry.conicoid.choose_shape` names the model. ``result.json``'s ``retinal_shape``
holds (lengths in the result's ``length_unit``; the ``*_mm`` twins only with a metric scale, as
``radius_mm``): ``model`` (``"sphere"``, ``"conicoid"``, or ``"undetermined"`` where the conicoid wins
by BIC but its vertex lies off the points' cap or its Q outside :data:`PLAUSIBLE_ASPHERICITY`), ``criterion``, ``vertex_radius``,
``vertex_radius_sigma``, ``vertex_radius_interval95``, ``asphericity_q`` (dimensionless, so defined
without a scale too), ``asphericity_q_sigma`` (linearised), ``asphericity_q_interval95`` (the hull of the profile-likelihood
and linearised intervals, :attr:`~retinalib.geometry.conicoid.ConicoidFit.asphericity_interval95`; null at an end
the points leave open, and at both ends when the fitted vertex lies off the points' cap),
``asphericity_q_interval95_kind`` (:data:`INTERVAL_KIND` or :data:`OPEN_KIND`), ``bic_sphere``,
``bic_conicoid``, ``sphere_radius`` (the geometric sphere's), ``vertex``, ``axis`` (unit, from the
vertex towards the centre of curvature, in the points' frame), ``vertex_in_cap``
(:attr:`~retinalib.geometry.conicoid.ConicoidFit.vertex_in_cap`), ``rms_distance``, ``n_points``,
``converged``, ``sphere_prior`` (false), ``q_variance_factor`` (how much the reconstruction's covariance of its
points widened Q's uncertainty; see :func:`retinal_shape`), ``q_interval_calibrated`` (false: the interval under-covers,
see below) and ``note`` (why Q is not to be trusted).

**A sphere prior removes the asphericity.** persp-caba and persp-caba-ldu (and the affine CABA
methods) pull every point onto one sphere during the adjustment: on a conicoid retina with Q = 0.3
seen by four ETDRS views at 0.5 px, persp-caba's points lie within 3e-4 of their sphere (persp's:
0.015, in units of the reference baseline) and give Q = 0.002 +- 0.010, an interval that excludes the
truth; persp-caba-ldu's (40 seeds per Q) read Q = 0.000 +- 0.008 whatever the truth (Q = -0.5, 0, +0.3:
bias +0.49, 0.00, -0.30; coverage 0 %, 95 %, 0 %). So a method with a prior reports no shape: ``{"model": null, "sphere_prior": true, "note"}``;
the shape needs ``persp`` (no prior).

**Q is the relief.** Scaling a sphere's depth along the axis by ``s`` gives a conicoid with
``R' = R / s`` and ``Q = 1 / s^2 - 1``: a relief 5 % too deep reads Q = -0.09. The relief is what four
ETDRS views determine worst (docs/design.md, "the hard part"), so Q carries that error on top of the
points' scatter, and the points' errors are correlated, which their residuals alone do not show. The
reconstruction's own covariance of the points widens Q's uncertainty by a
factor of about 1.35 in variance (``q_variance_factor``). Through persp at 0.5 px (100 seeds per Q) the
hull interval then covered Q in 85 / 95 / 96 / 88 % of seeds for Q = -0.5 / -0.2 / 0 / +0.3 (without
that factor 77 / 83 / 92 / 81 %; the linearised interval alone 54 / 57 / 88 / 53 %). Most of its misses
were fits whose vertex lies off the points' cap (11 of 15 at Q = -0.5, 8 of 12 at +0.3), where Q is an
extrapolation; there the stated interval is open, and it covers Q in 96 / 96 / 96 / 96 % of seeds, with
28-38 % of the retinas' intervals open (four views often do not determine Q), and in 94 % of those
with the vertex in the cap (tests/test_conicoid.py). The affine methods, whose
upgrade can stretch the relief freely (on a sphere scene of the distant family, aba reads Q = 0.53),
report no shape.
"""

from __future__ import annotations

import numpy as np

from retinalib.errors import InputError

CRITERION = "conicoid only where its BIC is below the sphere's and the 95 % interval of Q excludes 0"
PRIOR_NOTE = ("not estimated: the method's sphere prior pulls the points onto a sphere, which takes Q to 0 "
              "whatever the retina's shape; use persp (no prior) for the retinal shape")

AFFINE_NOTE = ("not estimated: an affine reconstruction's relief is not determined (its upgrade can stretch the "
               "depth), and a depth scaled by s turns a sphere into a conicoid with Q = 1 / s^2 - 1; use persp")
#: Retinas are conicoids of modest asphericity (Atchison et al. 2005 report Q within about -0.5..+0.5); a fit
#: outside this is an artefact of points that do not determine the shape.
PLAUSIBLE_ASPHERICITY = 1.0
IMPLAUSIBLE_NOTE = ("undetermined: the fitted Q is outside the range a retina has (|Q| <= {limit:g}); the points do not "
                    "determine the shape beyond the sphere (on the cohort's near-spherical eyes persp gave such Q for a "
                    "third of them)")
INTERVAL_KIND = "hull of the profile-likelihood and linearised intervals"
OPEN_KIND = "open: the fitted vertex lies off the points' cap, where the points do not determine Q"
INTERVAL_NOTE = ("the 95 % interval of Q held the truth in 94 % of simulated retinas whose fit had its vertex in the "
                 "cap (persp, four ETDRS views at 0.5 px, Q = -0.5 .. +0.3, tests/test_conicoid.py), but in 75 % of "
                 "the cohort generator's eyes with a finite interval (notebook 07); treat Q as indicative, not measured")
VERTEX_NOTE = ("the fitted vertex lies outside the points' cap: Q describes the surface where no point is, so no "
               "interval of Q is stated (open at both ends)")


def retinal_shape(points, metric: bool, sphere_prior: bool, perspective: bool = True,
                  point_variance=None) -> dict | None:
    """Return the ``retinal_shape`` entry of ``result.json`` for reconstructed ``points`` (n, 3), or None
    when they cannot carry a conicoid (fewer than 8 points, degenerate or not finite). A method with a
    sphere prior, or an affine one (``perspective`` false), gets ``{"model": null, ..., "note"}``.

    ``point_variance``: a function that gives the variance of a scalar function of the points from its
    gradient (n, 3), from the reconstruction's own covariance of the points
    (:meth:`~retinalib.curvature.perspective.adjustment.PerspectiveResult.variance_of_point_function`).
    With it the fit's uncertainty is widened by the ratio of Q's variance so propagated to the one its
    residuals alone give, when that is above 1 (``q_variance_factor``; :meth:`ConicoidFit.inflated`): the
    points of a reconstruction share the errors of its cameras, which their residuals do not show.
    Through persp at 0.5 px (100 seeds per Q) the factor's median is 1.3-1.4, and the stated interval's
    coverage rises from 77 / 83 / 92 / 81 % to 85 / 95 / 96 / 88 % for Q = -0.5 / -0.2 / 0 / +0.3.
    """
    from retinalib.geometry.conicoid import asphericity_point_gradient, choose_shape, fit_conicoid

    if sphere_prior or not perspective:
        return {"model": None, "criterion": CRITERION, "sphere_prior": bool(sphere_prior),
                "note": PRIOR_NOTE if sphere_prior else AFFINE_NOTE}
    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        return None
    try:
        fit = fit_conicoid(pts)
    except (InputError, np.linalg.LinAlgError, ValueError):
        return None
    factor = 1.0
    if point_variance is not None and fit.asphericity_sigma > 0:
        propagated = float(point_variance(asphericity_point_gradient(fit)))
        factor = max(1.0, propagated / fit.asphericity_sigma**2) if np.isfinite(propagated) else 1.0
        fit = fit.inflated(factor)
    model = choose_shape(fit)
    plausible = abs(fit.asphericity) <= PLAUSIBLE_ASPHERICITY
    if model == "conicoid" and not (plausible and fit.vertex_in_cap):
        model = "undetermined"  # a "better" conicoid off the cap or of absurd Q is an artefact, not a finding
    out = {"model": model, "criterion": CRITERION, "vertex_radius": fit.vertex_radius,
           "vertex_radius_sigma": fit.vertex_radius_sigma,
           "vertex_radius_interval95": list(fit.vertex_radius_interval95)}
    if metric:
        out.update(vertex_radius_mm=fit.vertex_radius, vertex_radius_sigma_mm=fit.vertex_radius_sigma)
    out.update(asphericity_q=fit.asphericity, asphericity_q_sigma=fit.asphericity_sigma,
               asphericity_q_interval95=list(fit.asphericity_interval95),
               asphericity_q_interval95_kind=INTERVAL_KIND if fit.vertex_in_cap else OPEN_KIND,
               bic_sphere=fit.bic_sphere, bic_conicoid=fit.bic, sphere_radius=fit.sphere.radius,
               vertex=fit.vertex.tolist(), axis=fit.axis.tolist(), rms_distance=fit.rms_distance,
               vertex_in_cap=fit.vertex_in_cap, n_points=fit.n_points, converged=fit.converged, sphere_prior=False,
               q_variance_factor=factor, q_interval_calibrated=False,
               note=(INTERVAL_NOTE if fit.vertex_in_cap else VERTEX_NOTE) if plausible
               else IMPLAUSIBLE_NOTE.format(limit=PLAUSIBLE_ASPHERICITY))
    return out
