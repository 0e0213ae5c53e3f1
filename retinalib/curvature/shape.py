"""The retinal shape a curvature result reports: sphere or conicoid of revolution, chosen by BIC (``result.json``).

The reconstruction's points are fitted by :func:`retinalib.geometry.conicoid.fit_conicoid` (vertex
radius R, asphericity Q, axis free; Atchison et al., IOVS 46:2698, 2005) and by the geometric sphere;
:func:`retinalib.geometry.conicoid.choose_shape` names the model. ``result.json``'s ``retinal_shape``
holds (lengths in the result's ``length_unit``; the ``*_mm`` twins only with a metric scale, as
``radius_mm``): ``model`` (``"sphere"`` or ``"conicoid"``), ``criterion``, ``vertex_radius``,
``vertex_radius_sigma``, ``vertex_radius_interval95``, ``asphericity_q`` (dimensionless, so defined
without a scale too), ``asphericity_q_sigma``, ``asphericity_q_interval95``, ``bic_sphere``,
``bic_conicoid``, ``sphere_radius`` (the geometric sphere's), ``vertex``, ``axis`` (unit, from the
vertex towards the centre of curvature, in the points' frame), ``rms_distance``, ``n_points``,
``converged``, ``sphere_prior`` (false) and ``note`` (null).

**A sphere prior removes the asphericity.** persp-caba and persp-caba-ldu (and the affine CABA
methods) pull every point onto one sphere during the adjustment: on a conicoid retina with Q = 0.3
seen by four ETDRS views at 0.5 px, persp-caba's points lie within 3e-4 of their sphere (persp's:
0.015, in units of the reference baseline) and give Q = 0.002 +- 0.010, an interval that excludes the
truth. So a method with a prior reports no shape: ``{"model": null, "sphere_prior": true, "note"}``;
the shape needs ``persp`` (no prior).
"""

from __future__ import annotations

import numpy as np

from retinalib.errors import InputError

CRITERION = "conicoid only where its BIC is below the sphere's and the 95 % interval of Q excludes 0"
PRIOR_NOTE = ("not estimated: the method's sphere prior pulls the points onto a sphere, which takes Q to 0 "
              "whatever the retina's shape; use persp (no prior) for the retinal shape")


def retinal_shape(points, metric: bool, sphere_prior: bool) -> dict | None:
    """Return the ``retinal_shape`` entry of ``result.json`` for reconstructed ``points`` (n, 3), or None
    when they cannot carry a conicoid (fewer than 8 points, degenerate or not finite)."""
    from retinalib.geometry.conicoid import choose_shape, fit_conicoid

    if sphere_prior:
        return {"model": None, "criterion": CRITERION, "sphere_prior": True, "note": PRIOR_NOTE}
    pts = np.asarray(points, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
        return None
    try:
        fit = fit_conicoid(pts)
    except (InputError, np.linalg.LinAlgError, ValueError):
        return None
    model = choose_shape(fit)
    out = {"model": model, "criterion": CRITERION, "vertex_radius": fit.vertex_radius, "vertex_radius_sigma": fit.vertex_radius_sigma,
           "vertex_radius_interval95": list(fit.vertex_radius_interval95)}
    if metric:
        out.update(vertex_radius_mm=fit.vertex_radius, vertex_radius_sigma_mm=fit.vertex_radius_sigma)
    out.update(asphericity_q=fit.asphericity, asphericity_q_sigma=fit.asphericity_sigma,
               asphericity_q_interval95=list(fit.asphericity_interval95),
               bic_sphere=fit.bic_sphere, bic_conicoid=fit.bic, sphere_radius=fit.sphere.radius,
               vertex=fit.vertex.tolist(), axis=fit.axis.tolist(), rms_distance=fit.rms_distance,
               n_points=fit.n_points, converged=fit.converged, sphere_prior=False, note=None)
    return out
