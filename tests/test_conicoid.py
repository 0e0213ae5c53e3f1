"""The conicoid of revolution (geometry.conicoid) and the retinal shape of a curvature result (curvature.shape).

Points-level noise: 0.015 mm on a 12 mm retina over a 50-degree cap (rho <= 12 sin 25 deg = 5.1 mm),
100 points. That is the middle of 0.01-0.02 mm; the persp pipeline's own points (four ETDRS views at
0.5 px, a conicoid retina, 100 points) scatter by 0.037 mm RMS about the truth after a similarity,
much of it a smooth (correlated) deformation rather than independent noise.
"""

import functools
import json

import numpy as np
import pytest

from retinalib.errors import InputError
from retinalib.geometry.conicoid import (choose_shape, fit_conicoid, fit_sphere_geometric, points_on_conicoid)

NOISE_MM = 0.015
RADIUS_MM = 12.0
HALF_CAP_DEG = 25.0


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _cap(rng, q, n=100, noise=NOISE_MM, half_deg=HALF_CAP_DEG, radius=RADIUS_MM):
    """``n`` points (uniform in area over the disc rho <= R sin(half)) of a conicoid with a random axis
    and vertex, with isotropic Gaussian noise; returns (noisy points, axis, vertex)."""
    rho = radius * np.sin(np.radians(half_deg)) * np.sqrt(rng.random(n))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    axis, vertex = _unit(rng), rng.normal(0.0, 5.0, 3)
    pts = points_on_conicoid(radius, q, rho, phi, axis=axis, vertex=vertex)
    return pts + rng.normal(0.0, noise, pts.shape), axis, vertex


@pytest.mark.parametrize("q", [-0.5, -0.2, 0.0, 0.3])
def test_exact_recovery_noise_free(q):
    rng = np.random.default_rng([5, int(10 * q) + 10])
    pts, axis, vertex = _cap(rng, q, n=60, noise=0.0)
    fit = fit_conicoid(pts)
    assert abs(fit.vertex_radius - RADIUS_MM) < 1e-6 and abs(fit.asphericity - q) < 1e-6
    assert fit.rms_distance < 1e-9
    if q != 0.0:  # a sphere has no axis
        assert np.linalg.norm(fit.vertex - vertex) < 1e-6 and abs(fit.axis @ axis) > 1 - 1e-9
        assert fit.axis @ axis > 0  # from the vertex towards the centre of curvature
        assert fit.vertex_in_cap and fit.vertex_angle_deg < 0.25 * fit.cap_half_angle_deg
    assert choose_shape(fit) == ("sphere" if q == 0.0 else "conicoid")


def test_hand_worked_paraboloid_and_sphere():
    # z = (x^2 + y^2) / 2R with R = 4: x^2 + y^2 + (1 + Q) z^2 - 2 R z = 0 with Q = -1
    xy = np.array([[x, y] for x in np.linspace(-3, 3, 7) for y in np.linspace(-3, 3, 7)])
    par = np.column_stack([xy, (xy**2).sum(axis=1) / 8.0])
    fit = fit_conicoid(par)
    assert fit.vertex_radius == pytest.approx(4.0, abs=1e-8) and fit.asphericity == pytest.approx(-1.0, abs=1e-8)
    np.testing.assert_allclose(fit.vertex, 0.0, atol=1e-8)
    np.testing.assert_allclose(fit.axis, [0.0, 0.0, 1.0], atol=1e-8)
    assert fit.semi_axes is None  # a paraboloid is no ellipsoid
    # a sphere of radius 5 about (1, 2, 3): R = 5, Q = 0; the geometric sphere agrees
    d = np.random.default_rng(0).normal(size=(80, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 1.0
    sph = np.array([1.0, 2.0, 3.0]) + 5.0 * d / np.linalg.norm(d, axis=1)[:, None]
    fit = fit_conicoid(sph)
    assert fit.vertex_radius == pytest.approx(5.0, abs=1e-8) and abs(fit.asphericity) < 1e-8
    assert fit.sphere.radius == pytest.approx(5.0, abs=1e-10)
    np.testing.assert_allclose(fit_sphere_geometric(sph).center, [1.0, 2.0, 3.0], atol=1e-10)
    assert fit.semi_axes == pytest.approx((5.0, 5.0), abs=1e-8)


def test_ellipsoid_of_revolution_is_the_conicoid():
    # the cohort's globe: axial semi-axis c, equatorial a -> R = a^2 / c, Q = a^2 / c^2 - 1 (oblate: Q > 0)
    a, c = 12.2, 11.5
    rng = np.random.default_rng(1)
    t = np.radians(rng.uniform(0, 35, 80))
    phi = rng.uniform(0, 2 * np.pi, 80)
    pts = np.column_stack([a * np.sin(t) * np.cos(phi), a * np.sin(t) * np.sin(phi), c - c * np.cos(t)])
    fit = fit_conicoid(pts)
    assert fit.vertex_radius == pytest.approx(a * a / c, abs=1e-7)
    assert fit.asphericity == pytest.approx(a * a / c**2 - 1, abs=1e-7) and fit.asphericity > 0
    assert fit.semi_axes == pytest.approx((c, a), abs=1e-6)


def test_bad_input_is_named():
    with pytest.raises(InputError, match="points"):
        fit_conicoid(np.zeros((5, 3)))
    with pytest.raises(InputError, match="radial"):
        points_on_conicoid(1.0, 0.0, [2.0], [0.0])


@functools.lru_cache(maxsize=None)
def _fits(q, seeds, noise):
    """The fits of the coverage studies, made once per (Q, seeds, noise) and shared by the tests that read them
    (each fit computes its profile once, on first use)."""
    return tuple(fit_conicoid(_cap(np.random.default_rng([26, seed]), q, noise=noise)[0]) for seed in range(seeds))


def _coverage(q, seeds=100, noise=NOISE_MM, interval="asphericity_interval95"):
    hits, errors, shapes = [], [], []
    for fit in _fits(q, seeds, noise):
        lo, hi = getattr(fit, interval)
        hits.append(lo <= q <= hi)
        errors.append(fit.asphericity - q)
        shapes.append(choose_shape(fit))
    return float(np.mean(hits)), float(np.mean(errors)), shapes


#: Measured (100 seeds, 0.015 mm, 50-degree cap, 100 points), for Q = -0.5 / -0.2 / 0 / +0.3: the stated
#: interval (the hull of the profile and linearised ones, open where the fitted vertex lies off the cap) covers
#: 0.93 / 0.95 / 0.93 / 0.96, with 15-21 % of the intervals open; the hull alone 0.88 / 0.93 / 0.93 / 0.92, the
#: profile alone 0.88 / 0.93 / 0.89 / 0.89, the linearised alone 0.62 / 0.77 / 0.92 / 0.68 (bias of Q within
#: +-0.06, SD 0.38-0.46 against a linearised sigma of 0.25-0.31). The linearised interval misses fits whose axis
#: tilts 20-85 degrees off the cap (near a sphere the axis is barely determined, the fit slides along that valley,
#: where its sigma is small); the profile follows the valley, but at and near Q = 0, where the axis is not
#: identified, the fit's RSS gains from a free axis that the F(1, n - 7) limit does not allow for. Off the cap
#: the hull held Q for 67 % of the fits at Q = -0.5 and 76 % at +0.3.


@pytest.mark.parametrize("q", [-0.5, -0.2, 0.0, 0.3])
@pytest.mark.slow
def test_q_within_its_95_interval_in_90_to_99_percent_of_seeds(q):
    """The issue's acceptance at the level of 3-D points (module docstring for the noise)."""
    coverage, bias, _ = _coverage(q)
    assert 0.90 <= coverage <= 0.99, f"Q = {q}: coverage {coverage:.2f}, bias {bias:+.3f}"
    fits = _fits(q, 100, NOISE_MM)
    assert all(np.isinf(f.asphericity_interval95).all() for f in fits if not f.vertex_in_cap)  # open off the cap
    assert 0.75 <= np.mean([f.vertex_in_cap for f in fits]) <= 0.90  # measured 0.79-0.85: most intervals are finite


@pytest.mark.slow
def test_each_part_of_the_hull_fails_where_the_other_holds():
    """Off the sphere the profile interval covers Q far more often than the linearised one (measured 0.88
    against 0.62 at Q = -0.5, 0.89 against 0.68 at +0.3, 100 seeds); at Q = 0 it is the other way round
    (0.89 against 0.92; at 0.002 mm 0.82 against 0.92)."""
    for q in (-0.5, 0.3):
        profile, _, _ = _coverage(q, interval="asphericity_profile_interval95")
        linear, _, _ = _coverage(q, interval="asphericity_wald_interval95")
        assert profile >= linear + 0.10 and profile >= 0.80, (q, profile, linear)
    profile, _, _ = _coverage(0.0, seeds=100, noise=0.002, interval="asphericity_profile_interval95")
    linear, _, _ = _coverage(0.0, seeds=100, noise=0.002, interval="asphericity_wald_interval95")
    assert linear >= profile + 0.05, (profile, linear)


def test_the_profile_search_ends_where_q_plus_its_reach_rounds_below_the_reach():
    """#28: the search for an open end compared q - q_hat, recomputed from q, with the reach: for q_hat =
    8.331537542398147 (cohort eye 25 in notebook 07 on one machine) q_hat + 10 - q_hat is 9.999999999999998 and
    the search never ended (the main job hung). On a 2-degree cap, where the points do not bound Q, it ends now
    with an open end."""
    import dataclasses
    import threading

    from retinalib.geometry.conicoid import PROFILE_Q_REACH, profile_asphericity_interval

    q_hat = 8.331537542398147
    assert (q_hat + PROFILE_Q_REACH) - q_hat < PROFILE_Q_REACH
    pts, _, _ = _cap(np.random.default_rng(3), 0.0, n=20, noise=0.1, half_deg=2.0)
    fit = dataclasses.replace(fit_conicoid(pts), asphericity=q_hat)
    ends = []
    search = threading.Thread(target=lambda: ends.append(profile_asphericity_interval(fit)), daemon=True)
    search.start()
    search.join(60.0)  # a daemon thread: a search that hangs fails this test instead of the run
    assert ends, "the profile search did not end"
    assert ends[0][1] == np.inf


def test_the_sampson_jacobian_is_the_derivative_of_the_distance():
    """The compiled Jacobian of the fits and the profile (geometry._kernels) against central differences of the
    compiled distance, at a point off the solution (tilted axis, Q and R away from the surface's)."""
    from retinalib.geometry.conicoid import _perpendicular, _sampson, _sampson_jacobian

    pts, axis, _ = _cap(np.random.default_rng(5), -0.4, n=60, noise=0.05)
    a0 = axis
    e1, e2 = _perpendicular(a0)
    p = np.array([0.3, -0.2, 0.1, 0.15, -0.1, 10.0, 0.2])

    def distance(pp):
        a = a0 + pp[3] * e1 + pp[4] * e2
        return _sampson(pts, pp[:3], a / np.linalg.norm(a), pp[5], pp[6])

    jac = _sampson_jacobian(pts, p, a0, e1, e2)
    step = 1e-6
    numeric = np.column_stack([(distance(p + step * e) - distance(p - step * e)) / (2 * step) for e in np.eye(7)])
    assert jac.shape == (60, 7)
    np.testing.assert_allclose(jac, numeric, rtol=0, atol=1e-7 * np.abs(numeric).max())


def test_profile_interval_is_the_likelihood_ratio_limit():
    """At each end of the stated interval the best conicoid with that Q (vertex, axis, R refitted) raises the
    RSS by F(0.95; 1, n - 7) s^2 over the fit's, and the ends bracket the estimate."""
    from scipy.optimize import least_squares
    from scipy.stats import f as f_dist

    from retinalib.geometry.conicoid import _perpendicular, _sampson

    pts, _, _ = _cap(np.random.default_rng(11), -0.3, n=150, noise=0.005, half_deg=35.0)
    fit = fit_conicoid(pts)
    lo, hi = fit.asphericity_profile_interval95
    assert lo < fit.asphericity < hi and np.isfinite([lo, hi]).all()
    (a, b), (c, d) = fit.asphericity_wald_interval95, fit.asphericity_interval95
    assert fit.vertex_in_cap and (c, d) == (min(a, lo), max(b, hi))  # the stated interval is the hull of the two
    s2 = fit.rss / (len(pts) - 7)
    e1, e2 = _perpendicular(fit.axis)

    def profile_rss(q):  # an independent refit: full least squares in millimetres, the fit's solution as start
        def residual(p):
            a = fit.axis + p[3] * e1 + p[4] * e2
            return _sampson(pts, p[:3], a / np.linalg.norm(a), p[5], q)
        p0 = np.concatenate([fit.vertex, [0.0, 0.0, fit.vertex_radius]])
        return 2.0 * least_squares(residual, p0, method="lm", xtol=1e-12, ftol=1e-12).cost

    limit = f_dist.ppf(0.95, 1, len(pts) - 7)
    for end in (lo, hi):
        assert (profile_rss(end) - fit.rss) / s2 == pytest.approx(limit, abs=0.15)
    wald_lo, wald_hi = fit.asphericity_wald_interval95
    assert abs((hi - lo) / (wald_hi - wald_lo) - 1.0) < 0.3  # well inside the cap the two agree


@pytest.mark.parametrize("q", [-0.5, -0.2, 0.0, 0.3])
@pytest.mark.slow
def test_q_interval_holds_where_the_fit_is_nearly_linear(q):
    """At 0.002 mm (sigma of Q about 0.05) the stated interval holds: 92-94 % measured."""
    coverage, bias, _ = _coverage(q, noise=0.002)
    assert 0.90 <= coverage <= 0.99 and abs(bias) < 0.02, f"Q = {q}: coverage {coverage:.2f}, bias {bias:+.3f}"


@pytest.mark.slow
def test_bic_prefers_the_sphere_on_sphere_data():
    _, _, shapes = _coverage(0.0)
    assert np.mean([s == "sphere" for s in shapes]) >= 0.90


def test_result_json_reports_the_shape(tmp_path):
    """persp reports the conicoid's fit under retinal_shape; a sphere-prior method reports none."""
    from retinalib.curvature.perspective.adjustment import Intrinsics
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
    from retinalib.synthetic.scene import SceneConfig, etdrs_cameras

    config = SceneConfig()
    cams = etdrs_cameras(config)
    rng = np.random.default_rng(7)
    rho, phi = 4.0 * np.sqrt(rng.random(60)), rng.uniform(0, 2 * np.pi, 60)
    pts = points_on_conicoid(12.0, 0.3, rho, phi, axis=(0, 0, -1.0), vertex=(0, 0, 12.0))
    obs = np.stack([c.project(pts) for c in cams]) + rng.normal(0, 0.5, (4, 60, 2))
    w, h = config.image_size_px
    intr = Intrinsics(config.focal_px, ((w - 1) / 2, (h - 1) / 2), (w, h))
    res = reconstruct_curvature_perspective(obs, intr, "persp", distortion_model=None)
    d = json.loads(json.dumps(res.as_dict()))
    shape = d["retinal_shape"]
    assert shape["model"] in ("sphere", "conicoid", "undetermined") and shape["sphere_prior"] is False
    assert "vertex_radius_mm" not in shape  # no metric scale: R in the reference baseline's unit
    lo, hi = shape["asphericity_q_interval95"]
    assert lo < shape["asphericity_q"] < hi and shape["bic_sphere"] is not None
    assert isinstance(shape["vertex_in_cap"], bool)
    assert shape["asphericity_q_interval95_kind"].startswith("hull of the profile" if shape["vertex_in_cap"] else "open")
    assert list(d)[-2:] == ["retinal_shape", "details"]
    prior = reconstruct_curvature_perspective(obs, intr, "persp-caba", distortion_model=None).as_dict()
    assert prior["retinal_shape"]["model"] is None and prior["retinal_shape"]["sphere_prior"] is True


def _etdrs_conicoid(q, seed, noise_px=0.5, n=100, radius=12.0, rho_max_mm=6.5):
    """``n`` points of a conicoid retina (vertex at the scene's pole, axis towards the globe centre) seen
    by the four ETDRS views of :func:`retinalib.synthetic.scene.etdrs_cameras` (SceneConfig's defaults:
    30-degree field, nodal point 5 mm in front of the centre, fields +-8 degrees), ``noise_px`` Gaussian
    noise, NaN outside a frame; only points in >= 2 frames are kept. Returns (points, observations,
    intrinsics)."""
    from retinalib.curvature.perspective.adjustment import Intrinsics
    from retinalib.synthetic.scene import SceneConfig, etdrs_cameras

    config = SceneConfig()
    cams = etdrs_cameras(config)
    w, h = config.image_size_px
    rng = np.random.default_rng([2605, seed])
    pts_all, obs_all = [], []
    while sum(len(p) for p in pts_all) < n:
        rho, phi = rho_max_mm * np.sqrt(rng.random(4 * n)), rng.uniform(0, 2 * np.pi, 4 * n)
        pts = points_on_conicoid(radius, q, rho, phi, axis=(0, 0, -1.0), vertex=(0, 0, config.globe_radius_mm))
        obs = np.stack([c.project(pts) for c in cams]) + rng.normal(0, noise_px, (len(cams), len(pts), 2))
        inside = (obs[..., 0] >= -0.5) & (obs[..., 0] <= w - 0.5) & (obs[..., 1] >= -0.5) & (obs[..., 1] <= h - 0.5)
        obs[~inside] = np.nan
        seen = inside.sum(axis=0) >= 2
        pts_all.append(pts[seen])
        obs_all.append(obs[:, seen])
    return (np.concatenate(pts_all)[:n], np.concatenate(obs_all, axis=1)[:, :n],
            Intrinsics(config.focal_px, ((w - 1) / 2, (h - 1) / 2), (w, h)))


def _pipeline_shapes(q, seeds):
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective

    out = []
    for seed in range(seeds):
        _, obs, intr = _etdrs_conicoid(q, seed)
        out.append(reconstruct_curvature_perspective(obs, intr, "persp", distortion_model=None).retinal_shape)
    return out


#: Measured through persp (four ETDRS views, 0.5 px, 100 points, 100 seeds per Q): the stated interval covers
#: Q in 96 / 96 / 96 / 96 % for Q = -0.5 / -0.2 / 0 / +0.3, open for 28-38 % of the retinas (vertex off the
#: cap), and 94 % of those in the cap; the hull alone 85 / 95 / 96 / 88 % (without the adjustment's covariance
#: 77 / 83 / 92 / 81 %; the linearised interval alone 54 / 57 / 88 / 53 %). The sphere is kept in 95-100 % of
#: the retinas of every Q (four views do not show an asphericity of 0.5).


@pytest.mark.parametrize("q", [-0.5, -0.2, 0.0, 0.3])
@pytest.mark.slow
def test_pipeline_q_within_its_interval_and_the_sphere_kept(q):
    """The issue's acceptance through the pipeline: Q within its stated interval in 90-99 % of 100 seeds, and in
    90-99 % of those whose interval is finite (vertex in the cap); on a spherical retina the sphere is the
    reported model in at least 90 % of them."""
    shapes = _pipeline_shapes(q, 100)
    if q == 0.0:
        assert np.mean([s["model"] == "sphere" for s in shapes]) >= 0.90
    intervals = [(-np.inf if lo is None else lo, np.inf if hi is None else hi)
                 for lo, hi in (s["asphericity_q_interval95"] for s in shapes)]
    hits = np.array([lo <= q <= hi for lo, hi in intervals])
    finite = np.array([s["vertex_in_cap"] for s in shapes])
    assert 0.90 <= hits.mean() <= 0.99, hits.mean()
    assert 0.90 <= hits[finite].mean() <= 0.99 and finite.mean() >= 0.55, (hits[finite].mean(), finite.mean())


def test_q_gradient_propagates_independent_noise_to_the_linearised_sigma():
    """With independent noise of the residuals' variance on every point, dQ/dX gives back the fit's own sigma of Q,
    and it moves Q as a refit does."""
    from retinalib.geometry.conicoid import asphericity_point_gradient

    pts, _, _ = _cap(np.random.default_rng(4), 0.3, n=150, noise=0.003, half_deg=35.0)
    fit = fit_conicoid(pts)
    grad = asphericity_point_gradient(fit)
    s2 = fit.rss / (len(pts) - 7)
    assert np.sqrt(s2 * np.sum(grad**2)) == pytest.approx(fit.asphericity_sigma, rel=0.05)
    step = 2e-5 * np.random.default_rng(5).normal(size=pts.shape)
    assert fit_conicoid(pts + step).asphericity - fit.asphericity == pytest.approx(np.sum(grad * step), rel=0.35)
    wider = fit.inflated(4.0)
    assert wider.asphericity_sigma == pytest.approx(2.0 * fit.asphericity_sigma)
    (a, b), (c, d) = fit.asphericity_profile_interval95, wider.asphericity_profile_interval95
    assert c < a < fit.asphericity < b < d
    with pytest.raises(InputError, match="factor"):
        fit.inflated(0.5)


def test_the_adjustment_propagates_a_point_function_as_its_full_covariance_does():
    """PerspectiveResult.variance_of_point_function equals g^T Cov g with Cov from PerspectiveResult.covariance."""
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective

    _, obs, intr = _etdrs_conicoid(0.3, 0, n=40)
    adj = reconstruct_curvature_perspective(obs, intr, "persp", distortion_model=None).adjustment
    grad = np.zeros_like(adj.points)
    grad[[3, 17]] = np.random.default_rng(1).normal(size=(2, 3))
    full = grad[[3, 17]].ravel() @ adj.covariance([3, 17]) @ grad[[3, 17]].ravel()
    assert adj.variance_of_point_function(grad) == pytest.approx(full, rel=1e-9)
    with pytest.raises(InputError, match="gradient"):
        adj.variance_of_point_function(grad[:5])


def test_the_reported_shape_is_widened_by_the_reconstructions_covariance():
    """Through persp the reported Q carries the factor by which the adjustment's covariance of the points widens it."""
    from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
    from retinalib.curvature.shape import retinal_shape

    _, obs, intr = _etdrs_conicoid(0.3, 1)
    result = reconstruct_curvature_perspective(obs, intr, "persp", distortion_model=None)
    shape = result.retinal_shape
    assert shape["q_variance_factor"] > 1.0  # measured: a median of 1.35 over 60 such scenes
    plain = retinal_shape(result.points, False, False)  # the points alone, as if their errors were independent
    assert plain["q_variance_factor"] == 1.0
    assert shape["asphericity_q_sigma"] == pytest.approx(plain["asphericity_q_sigma"]
                                                         * np.sqrt(shape["q_variance_factor"]))
    (a, b), (c, d) = shape["asphericity_q_interval95"], plain["asphericity_q_interval95"]
    assert a <= c and b >= d


def test_affine_and_prior_methods_report_no_shape():
    from retinalib.curvature.shape import retinal_shape

    pts, _, _ = _cap(np.random.default_rng(3), 0.3, noise=0.0)
    assert retinal_shape(pts, True, sphere_prior=False, perspective=False)["model"] is None
    assert retinal_shape(pts, True, sphere_prior=True)["sphere_prior"] is True
    shape = retinal_shape(pts, True, sphere_prior=False)
    assert shape["model"] == "conicoid" and shape["vertex_radius_mm"] == pytest.approx(12.0, abs=1e-6)
    assert retinal_shape(pts[:5], False, sphere_prior=False) is None  # too few points for 7 parameters


def test_on_the_independent_cohort_no_absurd_or_extrapolated_conicoid_is_reported(tmp_path):
    """On the cohort generator's near-spherical eyes (true |Q| < 0.1) persp's conicoid often wins by BIC with Q
    of -28 .. +11 or its vertex off the cap (notebook 07): such a fit is reported as "undetermined", never as
    a conicoid, and a reported conicoid has a retina's Q."""
    from retinalib.curvature.shape import PLAUSIBLE_ASPHERICITY
    from retinalib.evaluation.studies import asphericity_rows
    from retinalib.synthetic.cohort import CohortConfig, write_cohort

    folders = write_cohort(tmp_path / "sets", 10, seed=2026, config=CohortConfig(sphere_share=0.4,
                                                                                 noise_px_range=(0.2, 1.0)))
    rows = asphericity_rows(folders)
    assert all(r["error"] is None for r in rows)
    assert any(r["model"] == "undetermined" for r in rows)  # the gate is exercised (4 of these 10 eyes)
    for r in rows:
        if r["model"] == "conicoid":
            assert abs(r["q"]) <= PLAUSIBLE_ASPHERICITY and r["vertex_in_cap"], r
