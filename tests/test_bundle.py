"""Bundle adjustment: analytic Jacobians, gauge, and recovery of exact affine scenes."""

import numpy as np
import pytest

from retinalib.curvature.affine.bundle import BundleProblem, Quadric, adjust
from retinalib.curvature.affine.factorization import factorize, project_affine
from retinalib.curvature.affine_route import initial_quadric, reconstruct_curvature
from retinalib.curvature.chords import curvature
from retinalib.evaluation.metrics import registration_error
from retinalib.geometry.distortion import DistortionFrame, distort_normalised, distortion_jacobians
from retinalib.synthetic.scene import SceneConfig, make_scene


def _numeric_jacobian(problem, g, pts, step=1e-6):
    x0 = np.concatenate([g, pts.reshape(-1)])
    ng = len(g)

    def f(x):
        return problem.residuals(x[:ng], x[ng:].reshape(-1, 3))

    cols = []
    for k in range(len(x0)):
        h = step * max(1.0, abs(x0[k]))
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h
        xm[k] -= h
        cols.append((f(xp) - f(xm)) / (2 * h))
    return np.array(cols).T


PAPER_K = np.array([0.03, -0.08, 0.02, 0.01, -0.02])


def _linearise(problem, g, points):
    """The numpy statement of the residual blocks and analytic Jacobians (the reference of the compiled normal
    equations, ``retinalib.curvature.affine._kernels``).

    Returns ``(r, jc, jk, jp, e, jq, jx)``: reprojection residuals (v, n, 2) with Jacobians wrt the camera
    (v, n, 2, 8), distortion (v, n, 2, |k|) and point (v, n, 2, 3); prior residuals (n,) with Jacobians wrt Q
    (n, 9) and the point (n, 3).
    """
    cameras, k, q = problem.unpack(g)
    a = cameras[:, :, :3]
    p = project_affine(cameras, points)
    xh = np.concatenate([points, np.ones((problem.n_points, 1))], axis=1)  # (n, 4)
    v, n = problem.n_views, problem.n_points
    jc = np.zeros((v, n, 2, 8))
    if problem.model is None:
        r = p - problem.obs
        jc[:, :, 0, :4] = xh
        jc[:, :, 1, 4:] = xh
        jp = np.broadcast_to(a[:, None], (v, n, 2, 3))
        jk = np.zeros((v, n, 2, 0))
    else:
        uv = problem.frame.normalise(p)
        r = problem.frame.to_pixels(distort_normalised(uv, k)) - problem.obs
        j_uv, j_k = distortion_jacobians(uv, k)  # d/d(uv) is d/d(p) since the scale cancels
        jc[..., :4] = j_uv[..., :, 0, None] * xh[None, :, None, :]
        jc[..., 4:] = j_uv[..., :, 1, None] * xh[None, :, None, :]
        jp = np.einsum("inrs,isc->inrc", j_uv, a)
        jk = problem.frame.scale_px * j_k[..., problem.k_index]
    if not problem.use_prior:
        return r, jc, jk, jp, None, None, None
    y = points - problem.origin
    am = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    w = problem.prior_weight
    e = w * (np.einsum("na,ab,nb->n", y, am, y) + 2.0 * y @ q[6:9] - 1.0)
    jq = w * np.stack([y[:, 0] ** 2, y[:, 1] ** 2, y[:, 2] ** 2, 2 * y[:, 0] * y[:, 1], 2 * y[:, 0] * y[:, 2],
                       2 * y[:, 1] * y[:, 2], 2 * y[:, 0], 2 * y[:, 1], 2 * y[:, 2]], axis=1)
    jx = w * 2.0 * (y @ am + q[6:9])
    return r, jc, jk, jp, e, jq, jx


def _dense_jacobian(problem, g, points) -> np.ndarray:
    """The full Jacobian (residuals x [global params, points]) from :func:`_linearise`, for small problems."""
    r, jc, jk, jp, e, jq, jx = _linearise(problem, g, points)
    v, n = problem.n_views, problem.n_points
    n_res = v * n * 2 + (n if problem.use_prior else 0)
    jac = np.zeros((n_res, problem.n_global + 3 * n))
    nc = 8 * v
    for i in range(v):
        for j in range(n):
            rows = slice((i * n + j) * 2, (i * n + j) * 2 + 2)
            jac[rows, i * 8:(i + 1) * 8] = jc[i, j]
            jac[rows, nc:nc + problem.n_k] = jk[i, j]
            jac[rows, problem.n_global + 3 * j:problem.n_global + 3 * j + 3] = jp[i, j]
    if problem.use_prior:
        base = v * n * 2
        for j in range(n):
            jac[base + j, nc + problem.n_k:problem.n_global] = jq[j]
            jac[base + j, problem.n_global + 3 * j:problem.n_global + 3 * j + 3] = jx[j]
    return jac


def _random_problem(rng, method, model, n_points, n_views=3):
    """Return (problem, g, points): random cameras and points, noisy observations, a generic quadric."""
    frame = DistortionFrame.for_image((400, 300), 500.0)
    cams = rng.normal(size=(n_views, 2, 4))
    cams[:, :, 3] = [200.0, 150.0]
    pts = rng.normal(scale=80.0, size=(n_points, 3))
    obs = project_affine(cams, pts) + rng.normal(size=(n_views, n_points, 2))
    problem = BundleProblem(obs, frame, method, model, rho=2.0, quadric_origin=[5.0, -3.0, 200.0], prior_scale=0.01)
    quad = Quadric.from_vector(problem.origin, [1e-5, 2e-5, 1.5e-5, 1e-6, -2e-6, 3e-6, 1e-4, -2e-4, 1e-3])
    return problem, problem.pack(cams, PAPER_K[problem.k_index], quad), pts


@pytest.mark.parametrize("method,model", [("aba", None), ("caba", None), ("caba-ldu", 1), ("caba-ldu", 2),
                                          ("caba-ldu", 3), ("caba-ldu", 4), ("caba-ldu", 5)])
def test_analytic_jacobian_matches_finite_differences(method, model, rng):
    problem, g, pts = _random_problem(rng, method, model, n_points=7)
    analytic = _dense_jacobian(problem, g, pts)
    numeric = _numeric_jacobian(problem, g, pts)
    scale = np.abs(numeric).max(axis=0) + 1e-9
    assert np.max(np.abs(analytic - numeric) / scale) < 1e-5


def test_gauge_leaves_camera_zero_and_camera_one_row_fixed(affine_scene):
    noisy = affine_scene.observations_px + np.random.default_rng(0).normal(0, 1.0, affine_scene.observations_px.shape)
    rec = factorize(noisy)
    frame = DistortionFrame.for_image((1000, 1000))
    res = adjust(BundleProblem(noisy, frame, "aba"), rec.cameras, rec.points)
    assert np.array_equal(res.cameras[0], rec.cameras[0])
    assert np.array_equal(res.cameras[1, 0], rec.cameras[1, 0])
    assert res.converged and res.cost_history[-1] <= res.cost_history[0]


@pytest.mark.parametrize("seed,arc", [(0, 30.0), (1, 45.0), (2, 60.0), (3, 75.0), (4, 90.0)])
@pytest.mark.parametrize("method", ["aba", "caba", "caba-ldu"])
def test_exact_affine_cameras_recover_curvature(seed, arc, method):
    config = SceneConfig(camera_model="affine", arc_deg=arc)
    scene = make_scene(config, seed)
    result = reconstruct_curvature(scene.observations_px, config.image_size_px, method=method,
                                   distortion_model=2, distortion_scale_px=config.focal_px)
    truth = curvature(scene.points_mm, np.zeros(3), config.globe_radius_mm,
                      horizontal_hint=scene.cameras[0].rotation[0])
    assert registration_error(result.points, scene.points_mm) < 1e-6
    assert abs(result.curvature.vertical_deg - truth.vertical_deg) < 0.1
    assert abs(result.curvature.horizontal_deg - truth.horizontal_deg) < 0.1
    assert abs(result.curvature.largest_deg - truth.largest_deg) < 0.1


def test_caba_ldu_recovers_distortion_on_affine_scene():
    k_true = (0.03, -0.08, 0.02, 0.01, -0.02)
    config = SceneConfig(camera_model="affine", arc_deg=60.0, distortion_k=k_true)
    scene = make_scene(config, 5)
    result = reconstruct_curvature(scene.observations_px, config.image_size_px, method="caba-ldu",
                                   distortion_model=5, distortion_scale_px=config.focal_px)
    assert result.bundle.reprojection_rms_px < 1e-6
    np.testing.assert_allclose(result.distortion_k, k_true, atol=1e-4)
    assert registration_error(result.points, scene.points_mm) < 1e-5


def test_caba_prior_quadric_starts_from_sphere_fit(affine_scene):
    rec = factorize(affine_scene.observations_px)
    q, g0 = initial_quadric(rec.points)
    assert g0 > 0
    assert np.allclose(q.a, q.a[0, 0] * np.eye(3))


@pytest.mark.parametrize("method,model", [("aba", None), ("caba", None), ("caba-ldu", 1), ("caba-ldu", 2),
                                          ("caba-ldu", 3), ("caba-ldu", 4), ("caba-ldu", 5)])
def test_structured_normal_equations_equal_dense_jtj(method, model, rng):
    problem, g, pts = _random_problem(rng, method, model, n_points=9)
    jac = _dense_jacobian(problem, g, pts)
    res = problem.residuals(g, pts)
    assert problem.cost(g, pts) == pytest.approx(0.5 * res @ res, rel=1e-12)  # the compiled sum, the numpy residuals
    jtj, jtr = jac.T @ jac, jac.T @ res
    ne = problem.normal_equations(g, pts)
    u, gc, w, vblk, gp = ne.u, ne.gc, ne.coupling.dense(), ne.vblk, ne.gp
    ng = problem.n_global
    # parameters differ by many orders of magnitude: compare after Jacobi scaling
    d = 1.0 / np.sqrt(np.maximum(np.diag(jtj), 1e-300))
    jtj_s, jtr_s = jtj * d[:, None] * d[None, :], jtr * d
    full = np.zeros_like(jtj)
    full[:ng, :ng] = u
    for j in range(9):
        cols = slice(ng + 3 * j, ng + 3 * j + 3)
        full[:ng, cols], full[cols, :ng], full[cols, cols] = w[j], w[j].T, vblk[j]
    np.testing.assert_allclose(full * d[:, None] * d[None, :], jtj_s, atol=1e-10)
    np.testing.assert_allclose(np.concatenate([gc, gp.reshape(-1)]) * d, jtr_s, atol=1e-10 * np.abs(jtr_s).max())


@pytest.mark.parametrize("n_points", [11, 300])  # one block of points, and three with a partial last one
@pytest.mark.parametrize("method,model", [("aba", None), ("caba", None), ("caba-ldu", 2), ("caba-ldu", 5)])
def test_factored_schur_complement_equals_dense(method, model, n_points, rng):
    from retinalib.curvature.affine import _kernels

    assert n_points < _kernels._CHUNK or n_points % _kernels._CHUNK  # the cases the docstring names
    frame = DistortionFrame.for_image((400, 300), 500.0)
    cams = rng.normal(size=(4, 2, 4))
    pts = rng.normal(scale=80.0, size=(n_points, 3))
    obs = project_affine(cams, pts) + rng.normal(size=(4, n_points, 2))
    problem = BundleProblem(obs, frame, method, model, rho=1.0, quadric_origin=[0.0, 0.0, 300.0], prior_scale=0.01)
    quad = Quadric.from_sphere([0.0, 0.0, 300.0], 300.0)
    k_free = np.array([0.03, -0.08, 0.02, 0.01, -0.02])[list(problem.k_index)] if model else None
    g = problem.pack(cams, k_free, quad)
    ne = problem.normal_equations(g, pts)
    v_inv = np.linalg.inv(ne.vblk)
    w = ne.coupling.dense()
    s, rhs = ne.coupling.schur(v_inv, ne.gp)
    np.testing.assert_allclose(s, np.einsum("npa,nab,nqb->pq", w, v_inv, w), rtol=1e-9, atol=1e-9 * np.abs(s).max())
    np.testing.assert_allclose(rhs, np.einsum("npa,nab,nb->p", w, v_inv, ne.gp), rtol=1e-9,
                               atol=1e-9 * np.abs(rhs).max())
    dg = rng.normal(size=problem.n_global)
    np.testing.assert_allclose(ne.coupling.times(dg), np.einsum("npa,p->na", w, dg), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("method,model", [("aba", None), ("caba", None), ("caba-ldu", 1), ("caba-ldu", 2),
                                          ("caba-ldu", 3), ("caba-ldu", 4), ("caba-ldu", 5)])
def test_geodesic_gradient_is_jt_times_the_second_directional_derivative(method, model, rng):
    """#28: the geodesic acceleration's right-hand side J^T r'' (compiled, one pass over the observations) against
    numpy: r'' by the same finite difference of the residuals along v, J from the numpy statement."""
    from retinalib.curvature import levenberg_marquardt as lm

    problem, g, pts = _random_problem(rng, method, model, n_points=9)
    dg = rng.normal(scale=1e-3, size=problem.n_global) * np.maximum(np.abs(g), 1e-6)
    dpts = rng.normal(scale=0.5, size=pts.shape)
    h = lm.GEODESIC_H
    jac = _dense_jacobian(problem, g, pts)
    v = np.concatenate([dg, dpts.reshape(-1)])
    r0, rh = problem.residuals(g, pts), problem.residuals(g + h * dg, pts + h * dpts)
    rpp = (2.0 / h) * ((rh - r0) / h - jac @ v)
    expected = jac.T @ rpp
    gc, gp = problem.geodesic_gradient(g, pts, dg, dpts)
    got = np.concatenate([gc, gp.reshape(-1)])
    nc, nq = 8 * problem.n_views, 9 if problem.use_prior else 0
    blocks = {"cameras": slice(0, nc), "distortion": slice(nc, nc + problem.n_k),
              "quadric": slice(nc + problem.n_k, nc + problem.n_k + nq), "points": slice(problem.n_global, None)}
    for name, part in blocks.items():  # each part on its own scale: the quadric's dwarfs the others
        if part.stop == part.start:
            continue
        scale = np.abs(expected[part]).max()
        assert scale > 0, name
        np.testing.assert_allclose(got[part], expected[part], atol=1e-6 * scale, err_msg=name)
    if model is None:  # the reprojection is bilinear in (A, X): r'' = 2 dA dX exactly, whatever h
        dcams = problem.unpack(dg)[0]
        bilinear = 2.0 * np.einsum("irc,nc->inr", dcams[:, :, :3], dpts).reshape(-1)
        np.testing.assert_allclose(rpp[:bilinear.size], bilinear, atol=1e-6 * np.abs(bilinear).max())


@pytest.mark.parametrize("method,model", [("caba", None), ("caba-ldu", 2)])
def test_the_damped_system_solves_another_right_hand_side(method, model, rng):
    """The acceleration reuses the step's damped system for J^T r'': the same solution as the dense damped normal
    equations (gauge parameters held), and the coupling's transpose product equals the dense W."""
    from retinalib.curvature.affine.bundle import _solve_damped, _solve_step

    problem, g, pts = _random_problem(rng, method, model, n_points=12)
    ne = problem.normal_equations(g, pts)
    y = rng.normal(size=pts.shape)
    np.testing.assert_allclose(ne.coupling.times_transpose(y), np.einsum("npa,na->p", ne.coupling.dense(), y),
                               rtol=1e-10, atol=1e-10 * np.abs(ne.coupling.dense()).max())
    lam = 1e-2
    *_, system = _solve_step(problem, ne, lam)
    gc, gp = rng.normal(size=problem.n_global), rng.normal(size=pts.shape)
    dg, dpts = _solve_damped(problem, ne, system, gc, gp)
    jac = _dense_jacobian(problem, g, pts)
    jtj = jac.T @ jac
    damp = np.concatenate([ne.damp_u, ne.damp_v.reshape(-1)])
    keep = np.concatenate([problem.free, np.ones(pts.size, bool)])
    a = (jtj + lam * np.diag(damp))[np.ix_(keep, keep)]
    expected = np.linalg.solve(a, -np.concatenate([gc, gp.reshape(-1)])[keep])
    got = np.concatenate([dg, dpts.reshape(-1)])[keep]
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())
    assert np.all(dg[~problem.free] == 0.0)  # the gauge is held


def test_the_acceleration_is_refused_for_a_problem_without_its_second_derivative():
    from retinalib.curvature.affine.bundle import levenberg_marquardt
    from retinalib.errors import InputError

    class Plain:  # e.g. the perspective problem: rotations, no geodesic_gradient
        n_global = 2

    with pytest.raises(InputError, match="accelerate=True needs a problem with geodesic_gradient"):
        levenberg_marquardt(Plain(), np.zeros(2), np.zeros((1, 3)), accelerate=True)


def test_the_geodesic_acceleration_halves_caba_ldu_iterations_on_90_degree_caps():
    """#28: on distorted 90-degree caps of 100 points (1 px, the paper's k) CABA-LDU(2) crept along the relief's
    valley: 472 iterations for 6 seeds, 2 stopped at 100 unconverged. With the geodesic acceleration it takes at
    most half as many, every run converges, and no final cost is above the unaccelerated one (by 1e-4)."""
    from retinalib.curvature.affine.bundle import levenberg_marquardt
    from retinalib.geometry.distortion import PAPER_DISTORTION_K

    plain_its, fast_its = 0, 0
    for seed in range(6):
        scene = make_scene(SceneConfig(arc_deg=90.0, n_points=100, n_fields=2, noise_px=1.0,
                                       distortion_k=PAPER_DISTORTION_K), seed)
        rec = factorize(scene.observations_px)
        q0, g0 = initial_quadric(rec.points)
        problem = BundleProblem(scene.observations_px, scene.config.distortion_frame, "caba-ldu", 2, 1.0,
                                quadric_origin=q0.origin, prior_scale=g0)
        start = problem.pack(rec.cameras, np.zeros(problem.n_k), q0)
        plain = levenberg_marquardt(problem, start, rec.points, accelerate=False)
        fast = levenberg_marquardt(problem, start, rec.points)
        assert fast.converged, seed
        assert fast.cost_history[-1] <= (1 + 1e-4) * plain.cost_history[-1], seed
        plain_its += plain.iterations
        fast_its += fast.iterations
    assert fast_its <= 0.5 * plain_its, (fast_its, plain_its)


def test_the_levenberg_marquardt_rules_are_one_set_for_python_and_compiled_drivers():
    """#24: the affine driver runs the rules as Python, the perspective kernel compiled: same values."""
    from retinalib.curvature import levenberg_marquardt as lm

    rng = np.random.default_rng(3)
    for _ in range(200):
        lam, nu = 10.0 ** rng.uniform(-12, 12), 2.0 ** rng.integers(1, 30)
        decrease, predicted = 10.0 ** rng.uniform(-8, 2), 10.0 ** rng.uniform(-8, 2) * rng.choice([-1, 1])
        # the cube rounds once more or less compiled (numba's integer power) than in numpy: 1 ulp at most
        compiled, python = lm.accepted_damping(lam, decrease, predicted), lm.accepted_damping.py_func(lam, decrease,
                                                                                                       predicted)
        assert compiled[1] == python[1] and compiled[0] == pytest.approx(python[0], rel=4e-16, abs=0)
        assert lm.rejected_damping(lam, nu) == lm.rejected_damping.py_func(lam, nu)
        args = (10.0 ** rng.uniform(-9, 0), 1.0, 10.0 ** rng.uniform(-12, 0), 1.0, 1e-5, 1e-10)
        assert lm.stop_status(*args) == lm.stop_status.py_func(*args)
        args = (10.0 ** rng.uniform(-9, 0), 1.0, 1e-5)
        assert lm.certified_stop(*args) == lm.certified_stop.py_func(*args)
    # an accepted step may leave the damping above the bound: kept, not a saturation; rejections saturate
    lam, nu = lm.accepted_damping(0.9 * lm.MAX_DAMPING, 1e-9, 1.0)  # gain ~0: the damping nearly doubles
    assert lam > lm.MAX_DAMPING and nu == lm.START_GROWTH
    assert lm.rejected_damping(0.6 * lm.MAX_DAMPING, 2.0)[2] and not lm.rejected_damping(1.0, 2.0)[2]
    assert lm.STATUS[lm.stop_status(1e-7, 1.0, 1.0, 1.0, 1e-5, 1e-10)] == "relative cost decrease below ftol"
    assert lm.stop_status(1.0, 1.0, 1e-12, 1.0, 1e-5, 1e-10) == lm.BELOW_XTOL
    assert lm.stop_status(1.0, 1.0, 1.0, 1.0, 1e-5, 1e-10) == lm.GOING_ON
    # an ftol stop stands only where the Gauss-Newton model sees at most ftol of the cost to go
    assert lm.certified_stop(1e-6, 1.0, 1e-5) and not lm.certified_stop(1e-4, 1.0, 1e-5)


def test_a_zig_zag_step_in_the_relief_valley_does_not_stop_caba_ldu():
    """#28: CABA-LDU on the bundle benchmark's 4 x 3 000 scene of seed 2 stopped after one step of 7e-6 between
    steps of 7e-4, at a cost 7.8 % above its minimum with half of its relief; with the Gauss-Newton check of an
    ftol stop (lm.certified_stop) it goes on to within 1e-4 of the minimum a tight tolerance reaches."""
    from retinalib.curvature.affine.bundle import levenberg_marquardt
    from retinalib.curvature.affine.factorization import factorize
    from retinalib.curvature.affine_route import initial_quadric
    from retinalib.geometry.distortion import PAPER_DISTORTION_K
    from retinalib.synthetic.scene import SceneConfig, make_scene

    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=3000, n_fields=2, noise_px=1.0,
                                   distortion_k=PAPER_DISTORTION_K), 2)
    rec = factorize(scene.observations_px)
    q0, g0 = initial_quadric(rec.points)
    problem = BundleProblem(scene.observations_px, scene.config.distortion_frame, "caba-ldu", 2, 1.0,
                            quadric_origin=q0.origin, prior_scale=g0)
    start = problem.pack(rec.cameras, np.zeros(problem.n_k), q0)
    default = levenberg_marquardt(problem, start, rec.points)
    tight = levenberg_marquardt(problem, start, rec.points, max_iterations=400, ftol=1e-9)
    assert default.converged and default.cost_history[-1] <= (1 + 1e-4) * tight.cost_history[-1]
    assert default.points[:, 2].std() == pytest.approx(tight.points[:, 2].std(), rel=0.01)


@pytest.mark.parametrize("model", [5, 2])
def test_a_converged_caba_ldu_is_at_its_minimum_on_distorted_90_degree_caps(model):
    """#28: with the ftol test alone 2 of 8 CABA-LDU(5) runs on 90-degree caps of 100 points (1 px, the paper's k)
    stopped 1-10 % above their minimum, reported as converged. Now a run that says it converged is within 1e-4 of
    the cost a tight tolerance reaches; the others say they did not converge (the valley of the relief needs
    100-330 iterations there)."""
    from retinalib.curvature.affine.bundle import levenberg_marquardt
    from retinalib.curvature.affine.factorization import factorize
    from retinalib.curvature.affine_route import initial_quadric
    from retinalib.geometry.distortion import PAPER_DISTORTION_K
    from retinalib.synthetic.scene import SceneConfig, make_scene

    n_converged = 0
    for seed in range(8):
        scene = make_scene(SceneConfig(arc_deg=90.0, n_points=100, noise_px=1.0, distortion_k=PAPER_DISTORTION_K),
                           seed)
        rec = factorize(scene.observations_px)
        q0, g0 = initial_quadric(rec.points)
        problem = BundleProblem(scene.observations_px, scene.config.distortion_frame, "caba-ldu", model, 1.0,
                                quadric_origin=q0.origin, prior_scale=g0)
        start = problem.pack(rec.cameras, np.zeros(problem.n_k), q0)
        default = levenberg_marquardt(problem, start, rec.points)
        if not default.converged:
            assert default.status == "maximum iterations reached"
            continue
        n_converged += 1
        tight = levenberg_marquardt(problem, start, rec.points, max_iterations=400, ftol=1e-10)
        assert default.cost_history[-1] <= (1 + 1e-4) * tight.cost_history[-1], seed
    assert n_converged >= 4


def test_the_blas_libraries_are_found_again_only_after_an_import():
    """Finding the loaded BLAS costs about 1 ms, as much as a small adjustment: threadpoolctl's cache is used, kept
    until a module is imported."""
    import importlib
    import sys

    from retinalib.curvature import levenberg_marquardt as lm

    first = lm._blas_controller()
    assert lm._blas_controller() is first
    name = next(m for m in ("colorsys", "graphlib", "netrc", "wave") if m not in sys.modules)
    importlib.import_module(name)
    again = lm._blas_controller()
    assert again is not first and lm._blas_controller() is again
    assert any(lib["user_api"] == "blas" for lib in again.info())  # it sees numpy's BLAS


def test_the_solver_sets_blas_to_one_thread_and_puts_it_back():
    """#28: under load a BLAS thread pool made CABA-LDU six times slower; the solver limits BLAS itself, whatever
    the environment says, and restores the limits after it (nested and threaded blocks included)."""
    import threading

    from threadpoolctl import threadpool_info, threadpool_limits

    from retinalib.curvature import levenberg_marquardt as lm

    def blas_threads():
        return {lib["filepath"]: lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"}

    original = blas_threads()
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        assert before and all(n == 2 for n in before.values())
        seen = []

        class Spy(BundleProblem):  # records the limits the solver loop runs under
            def cost(self, g, points):
                seen.append(set(blas_threads().values()))
                return super().cost(g, points)

        scene_obs = np.random.default_rng(0).normal(0, 50, (4, 20, 2))
        from retinalib.curvature.affine.factorization import factorize
        from retinalib.geometry.distortion import DistortionFrame

        rec = factorize(scene_obs)
        adjust(Spy(scene_obs, DistortionFrame.for_image((100, 100)), "aba"), rec.cameras, rec.points, max_iterations=3)
        assert seen and all(s == {1} for s in seen)
        assert blas_threads() == before
        with lm.one_blas_thread():
            with lm.one_blas_thread():
                assert set(blas_threads().values()) == {1}
            assert set(blas_threads().values()) == {1}  # the inner block leaves the outer one's limit
        assert blas_threads() == before
    with lm.one_blas_thread():  # the main thread sets and restores the limit outside any threadpoolctl block ...
        pass
    assert blas_threads() == original
    # ... and threads still can: threadpoolctl 3.8 lets one thread at a time set OpenBLAS's limit (the first
    # that sets it), and before lm._release_openblas_control the main thread kept that control, so the threads'
    # limits were dropped; and a block closed by another thread than the one that opened it never restored
    inside = []  # threads (without an outer limit: threadpoolctl's own limits do not nest across threads)

    def worker():
        for _ in range(20):
            with lm.one_blas_thread():
                inside.append(set(blas_threads().values()))

    threads = [threading.Thread(target=worker) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(inside) == 40 and all(s == {1} for s in inside)
    assert lm._OPEN_BLOCKS == 0 and blas_threads() == original
