"""Calibrated perspective bundle adjustment: Jacobians, calibration input, accuracy, uncertainty."""

import json

import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.curvature.affine.bundle import NormalEquations
from retinalib.curvature.perspective.adjustment import (
    N_POSE,
    DenseCoupling,
    Intrinsics,
    PerspectiveProblem,
    _chord_gradient,
)
from retinalib.curvature.perspective_route import reconstruct_curvature_perspective
from retinalib.errors import InputError
from retinalib.evaluation.studies import sweep, true_curvature
from retinalib.geometry.distortion import PAPER_DISTORTION_K, distortion_jacobians
from retinalib.synthetic.scene import SceneConfig, make_scene, observations_to_rows

pytestmark = pytest.mark.slow  # coverage over many noisy scenes: left out by -m "not slow"

# Real eyes differ from the nominal start: radius, and each view's pose.
ETDRS = SceneConfig(arc_deg=40.0, globe_radius_mm=11.5, pose_jitter_deg=0.5, pose_jitter_mm=0.1,
                    distortion_k=PAPER_DISTORTION_K)


def _intrinsics(config):
    return Intrinsics.centred(config.focal_px, config.image_size_px)


@pytest.mark.parametrize("method,model", [("persp", None), ("persp-caba", None), ("persp-caba-ldu", 2),
                                          ("persp-caba-ldu", 5)])
def test_normal_equations_match_finite_differences(method, model):
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=8, noise_px=1.0, distortion_k=PAPER_DISTORTION_K), 1)
    intr = _intrinsics(scene.config)
    obs = scene.observations_px.copy()
    obs[2, 3] = obs[0, 5] = np.nan  # missing observations contribute no residual
    rot = np.stack([c.rotation for c in scene.cameras])
    cen = np.stack([c.center_mm for c in scene.cameras])
    prob = PerspectiveProblem(obs, intr, method, model, rho=2.0, depth=17.0, gauge=(1, 3, 2))
    g = prob.pack(rot, cen, np.array(PAPER_DISTORTION_K)[prob.k_index], np.array([0.1, -0.2, 0.3, 12.5]))
    pts = scene.points_mm + np.random.default_rng(0).normal(0, 0.3, scene.points_mm.shape)
    r0 = prob.residuals(g, pts)
    cols = []
    for k in range(prob.n_global + pts.size):
        h = 1e-6
        if k < prob.n_global:
            e = np.zeros(prob.n_global)
            e[k] = h
            cols.append((prob.residuals(prob.retract(g, e), pts) - prob.residuals(prob.retract(g, -e), pts)) / (2 * h))
        else:
            d = np.zeros(pts.size)
            d[k - prob.n_global] = h
            cols.append((prob.residuals(g, pts + d.reshape(pts.shape)) - prob.residuals(g, pts - d.reshape(pts.shape)))
                        / (2 * h))
    jac = np.array(cols).T
    jtj, jtr = jac.T @ jac, jac.T @ r0
    ne = normal_equations_reference(prob, g, pts)
    ng = prob.n_global
    full = np.zeros_like(jtj)
    full[:ng, :ng] = ne.u
    w = ne.coupling.dense()
    for j in range(len(pts)):
        c = slice(ng + 3 * j, ng + 3 * j + 3)
        full[:ng, c], full[c, :ng], full[c, c] = w[j], w[j].T, ne.vblk[j]
    d = 1.0 / np.sqrt(np.diag(jtj))
    np.testing.assert_allclose(full * d[:, None] * d[None, :], jtj * d[:, None] * d[None, :], atol=1e-5)
    np.testing.assert_allclose(np.concatenate([ne.gc, ne.gp.reshape(-1)]) * d, jtr * d,
                               atol=1e-5 * np.abs(jtr * d).max())


def _skew(p: np.ndarray) -> np.ndarray:
    """Return [p]_x for vectors p (..., 3), shape (..., 3, 3)."""
    out = np.zeros(p.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -p[..., 2], p[..., 1]
    out[..., 1, 0], out[..., 1, 2] = p[..., 2], -p[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -p[..., 1], p[..., 0]
    return out


def normal_equations_reference(self, g, points) -> NormalEquations:
    """J^T J and J^T r of ``self`` (a PerspectiveProblem) split for the Schur complement: analytic Jacobians in
    vectorised numpy, the statement the compiled ``normal_equations`` is tested against."""
    rotations, pc, k, sphere = self._camera_points(g, points)
    v, n, nk = self.n_views, self.n_points, self.n_k
    nc = N_POSE * v
    z = pc[..., 2]
    uv = pc[..., :2] / z[..., None]
    ud, jd, jk = distortion_jacobians(uv, k, self.k_index, with_value=True)
    vis = self.visible[..., None]
    r = np.where(vis, self.frame.to_pixels(ud) - self.obs, 0.0)
    jd = jd * vis[..., None]  # a missing observation has no residual: zero rows
    f = self.frame.scale_px
    dudp = np.zeros((v, n, 2, 3))  # d(uv)/d(camera point)
    dudp[..., 0, 0] = dudp[..., 1, 1] = 1.0 / z
    dudp[..., 0, 2] = -uv[..., 0] / z
    dudp[..., 1, 2] = -uv[..., 1] / z
    a = f * np.matmul(jd, dudp)  # d(pixel)/d(camera point), (v, n, 2, 3)
    j_x = np.matmul(a, rotations[:, None])  # d/dX
    j_cam = np.concatenate([-np.matmul(a, _skew(pc)), -j_x], axis=3)  # d/d(omega), d/d(center)
    jk = f * jk * vis[..., None]
    big_p = self.n_global
    u = np.zeros((big_p, big_p))
    gc = np.zeros(big_p)
    ucc = np.einsum("inra,inrb->iab", j_cam, j_cam, optimize=True)
    for i in range(v):
        u[i * N_POSE:(i + 1) * N_POSE, i * N_POSE:(i + 1) * N_POSE] = ucc[i]
    gc[:nc] = np.einsum("inra,inr->ia", j_cam, r, optimize=True).reshape(-1)
    vblk = np.einsum("inra,inrb->nab", j_x, j_x, optimize=True)
    gp = np.einsum("inra,inr->na", j_x, r, optimize=True)
    w = np.empty((n, nc + nk, 3))
    w[:, :nc] = np.einsum("inra,inrb->niab", j_cam, j_x, optimize=True).reshape(n, nc, 3)
    if nk:
        uck = np.einsum("inra,inrb->iab", j_cam, jk, optimize=True).reshape(nc, nk)
        u[:nc, nc:nc + nk], u[nc:nc + nk, :nc] = uck, uck.T
        jk2 = jk.reshape(-1, nk)
        u[nc:nc + nk, nc:nc + nk] = jk2.T @ jk2
        gc[nc:nc + nk] = jk2.T @ r.reshape(-1)
        w[:, nc:] = np.einsum("inrk,inrb->nkb", jk, j_x, optimize=True)
    if self.use_prior:
        diff = points - sphere[:3]
        d = np.linalg.norm(diff, axis=1)
        unit = diff / d[:, None]
        e = self.prior_weight * (d - sphere[3])
        jx = self.prior_weight * unit
        jq = self.prior_weight * np.concatenate([-unit, -np.ones((n, 1))], axis=1)
        qs = slice(nc + nk, big_p)
        u[qs, qs] = jq.T @ jq
        gc[qs] = jq.T @ e
        vblk = vblk + jx[:, :, None] * jx[:, None, :]
        gp = gp + jx * e[:, None]
    if self.use_prior:  # the prior's global x point blocks jq_j jx_j^T, stored as the kernels store them
        w = np.concatenate([w, jq[:, :, None] * jx[:, None, :]], axis=1)
    return NormalEquations(u, gc, DenseCoupling(w), vblk, gp)


@pytest.mark.parametrize("method,model", [("persp", None), ("persp-caba", None), ("persp-caba-ldu", 1),
                                          ("persp-caba-ldu", 5)])
def test_compiled_normal_equations_equal_the_reference(method, model):
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=30, noise_px=1.0, distortion_k=PAPER_DISTORTION_K), 2)
    obs = scene.observations_px.copy()
    obs[1, ::4] = np.nan
    rot = np.stack([c.rotation for c in scene.cameras])
    cen = np.stack([c.center_mm for c in scene.cameras])
    prob = PerspectiveProblem(obs, _intrinsics(scene.config), method, model, rho=1.5, depth=17.0)
    g = prob.pack(rot, cen, np.array(PAPER_DISTORTION_K)[prob.k_index] * 0.7, np.array([0.2, 0.1, -0.3, 11.0]))
    pts = scene.points_mm + np.random.default_rng(1).normal(0, 0.2, scene.points_mm.shape)
    fast, ref = prob.normal_equations(g, pts), normal_equations_reference(prob, g, pts)
    scale = np.abs(ref.u).max()
    np.testing.assert_allclose(fast.u, ref.u, atol=1e-9 * scale)
    np.testing.assert_allclose(fast.gc, ref.gc, atol=1e-9 * np.abs(ref.gc).max())
    np.testing.assert_allclose(fast.coupling.dense(), ref.coupling.dense(), atol=1e-9 * scale)
    np.testing.assert_allclose(fast.vblk, ref.vblk, rtol=1e-10)
    np.testing.assert_allclose(fast.gp, ref.gp, atol=1e-9 * np.abs(ref.gp).max())
    r = prob.residuals(g, pts)
    assert prob.cost(g, pts) == pytest.approx(0.5 * r @ r, rel=1e-12)


def test_perspective_geodesic_gradient_is_jt_times_the_second_derivative_along_the_retraction():
    """#28: the compiled perspective J^T r'' against finite differences of the residuals along the driver's retraction
    (rotations R <- exp(t d omega) R), each block on its own scale, with the sphere prior and LDU(2)."""
    from retinalib.curvature import levenberg_marquardt as lm
    from retinalib.curvature.perspective import _kernels as kernels

    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=30, noise_px=1.0, distortion_k=PAPER_DISTORTION_K), 5)
    rot = np.stack([c.rotation for c in scene.cameras])
    cen = np.stack([c.center_mm for c in scene.cameras])
    prob = PerspectiveProblem(scene.observations_px, _intrinsics(scene.config), "persp-caba-ldu", 2, depth=17.0,
                              gauge=(0, 1, 0))
    rng = np.random.default_rng(4)
    g = prob.pack(rot, cen, np.array([0.01]), np.array([0.1, -0.2, 0.3, 12.0]))
    pts = scene.points_mm + rng.normal(0, 0.1, scene.points_mm.shape)
    dg = rng.normal(0, 1e-3, g.shape)
    dpts = rng.normal(0, 0.05, pts.shape)
    h, eps = lm.GEODESIC_H, 1e-6
    r = prob.residuals

    def along(t):
        return r(prob.retract(g, t * dg), pts + t * dpts)

    rpp = (2.0 / h) * ((along(h) - along(0.0)) / h - (along(eps) - along(-eps)) / (2 * eps))
    cols = []
    for p in range(len(g)):
        d = np.zeros(len(g))
        d[p] = eps
        cols.append((r(prob.retract(g, d), pts) - r(prob.retract(g, -d), pts)) / (2 * eps))
    for p in range(pts.size):
        d = np.zeros(pts.size)
        d[p] = eps
        cols.append((r(g, pts + d.reshape(pts.shape)) - r(g, pts - d.reshape(pts.shape))) / (2 * eps))
    expected = np.array(cols) @ rpp
    rotations, centers, k, sphere = prob.unpack(g)
    cx, cy = prob.frame.center_px
    gc, gp = kernels.geodesic_gradient(rotations, centers, pts, k, np.asarray(prob.k_index, np.int64), prob.obs,
                                       prob.visible, prob.frame.scale_px, cx, cy, np.asarray(sphere, float),
                                       prob.prior_weight, prob.use_prior, dg, dpts, h)
    got = np.concatenate([gc, gp.reshape(-1)])
    nc = 6 * prob.n_views
    for name, part in {"poses": slice(0, nc), "distortion": slice(nc, nc + prob.n_k),
                       "sphere": slice(nc + prob.n_k, len(g)), "points": slice(len(g), None)}.items():
        scale = np.abs(expected[part]).max()
        assert scale > 0, name
        np.testing.assert_allclose(got[part], expected[part], atol=1e-4 * scale, err_msg=name)


def test_the_geodesic_acceleration_shortens_the_start_screens():
    """#28: persp-caba-ldu's five starts (the data's and four relief hypotheses) on the bundle benchmark's 4 x 300
    scene take 237 plain iterations on the 120 selection points, the relief x4 and x-1 starts 71 and 106. The
    accelerated driver (the default) takes at most half as many in all and reaches each start's minimum (cost
    within 1e-5)."""
    from retinalib.curvature import perspective_route as route
    from retinalib.curvature.perspective.adjustment import mean_depth, prepare
    from retinalib.curvature.perspective.initialization import data_driven_start, relief_hypotheses

    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=300, n_fields=2, noise_px=1.0,
                                   distortion_k=PAPER_DISTORTION_K), 0)
    obs, intr = scene.observations_px, _intrinsics(scene.config)
    visible = np.isfinite(obs).all(axis=2)
    uv = intr.frame.normalise(np.where(visible[..., None], obs, 0.0))
    sub = route._subset(visible, route.MAX_SELECTION_POINTS)
    names = [f"v{i}" for i in range(len(obs))]
    start = data_driven_start(uv[:, sub], visible[:, sub], intr.focal_px, names)
    depth = mean_depth(start, visible[:, sub])
    plain_its = fast_its = 0
    for cand in [start] + relief_hypotheses(start, uv[:, sub], visible[:, sub], route.RELIEF_FACTORS, names):
        prob, g0, pts0 = prepare(obs[:, sub], intr, cand, "persp-caba-ldu", 2, 1.0, depth=depth)
        plain, fast = prob.solve(g0, pts0, 200, accelerate=False), prob.solve(g0, pts0, 200)
        assert plain.converged and fast.converged, cand.name
        assert fast.cost_history[-1] == pytest.approx(plain.cost_history[-1], rel=1e-5), cand.name
        plain_its, fast_its = plain_its + plain.iterations, fast_its + fast.iterations
    assert fast_its <= 0.5 * plain_its, (fast_its, plain_its)


def test_compiled_solver_reaches_the_python_solver_solution():
    from retinalib.curvature.affine.bundle import levenberg_marquardt

    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=40, noise_px=1.0, distortion_k=PAPER_DISTORTION_K), 5)
    rot = np.stack([c.rotation for c in scene.cameras])
    cen = np.stack([c.center_mm for c in scene.cameras])
    prob = PerspectiveProblem(scene.observations_px, _intrinsics(scene.config), "persp-caba-ldu", 5, depth=17.0,
                              gauge=(0, 1, 0))
    g0 = prob.pack(rot, cen, None, np.array([0.0, 0.0, 0.0, 12.0]))
    pts0 = scene.points_mm + np.random.default_rng(3).normal(0, 0.1, scene.points_mm.shape)
    slow = levenberg_marquardt(prob, g0, pts0, max_iterations=200, ftol=1e-12)
    fast = prob.solve(g0, pts0, 200, ftol=1e-12, accelerate=False)  # the same algorithm compiled
    assert fast.cost_history[-1] == pytest.approx(slow.cost_history[-1], rel=1e-9)
    np.testing.assert_allclose(fast.points, slow.points, atol=1e-6)
    assert fast.converged and fast.status == slow.status
    accelerated = prob.solve(g0, pts0, 200, ftol=1e-12)  # accelerated (the default): the same minimum
    assert accelerated.cost_history[-1] == pytest.approx(slow.cost_history[-1], rel=1e-9)
    np.testing.assert_allclose(accelerated.points, slow.points, atol=1e-5)
    assert accelerated.converged


def test_calibration_json_variants_and_errors(tmp_path):
    good = tmp_path / "calib.json"
    good.write_text(json.dumps({"camera_matrix": [[1800, 0, 500], [0, 1805, 480], [0, 0, 1]], "image_size": [1000, 1000]}))
    intr = Intrinsics.from_json(good, (1000, 1000))
    assert intr.focal_px == pytest.approx(1802.5) and intr.principal_px == (500.0, 480.0)
    cases = {
        "size": ({"focal_px": 1800, "principal_px": [500, 500], "image_size": [640, 480]}, "calibration is for 640 x 480"),
        "square": ({"camera_matrix": [[1800, 0, 500], [0, 1500, 500], [0, 0, 1]]}, "square pixels"),
        "outside": ({"focal_px": 1800, "principal_px": [1500, 500]}, "outside"),
        "negative": ({"focal_px": -3, "principal_px": [500, 500]}, "positive"),
        "missing": ({"principal_px": [500, 500]}, "needs 'camera_matrix' or 'focal_px'"),
    }
    for name, (data, message) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(data))
        with pytest.raises(InputError, match=message):
            Intrinsics.from_json(path, (1000, 1000))


@pytest.fixture(scope="module")
def accuracy_rows():
    noise, seeds = (0.5, 1.0, 2.0), range(10)
    affine = sweep(ETDRS, noise, seeds, (("ABA", "aba", None), ("CABA", "caba", None),
                                        ("CABA-LDU(2)", "caba-ldu", 2)))
    rows = [{"method": r["method"], "noise_px": r["noise_px"], "error": r["curvature_error_deg"]} for r in affine]
    import dataclasses

    for n in noise:
        for seed in seeds:
            scene = make_scene(dataclasses.replace(ETDRS, noise_px=n), seed)
            truth = true_curvature(scene).largest_deg
            for label, method in (("persp", "persp"), ("persp-caba-ldu", "persp-caba-ldu")):
                res = reconstruct_curvature_perspective(scene.observations_px, _intrinsics(ETDRS), method)
                rows.append({"method": label, "noise_px": n, "error": abs(res.curvature.largest_deg - truth)})
    return rows


def _mean(rows, method, noise=None):
    return float(np.mean([r["error"] for r in rows if r["method"] == method and (noise is None or r["noise_px"] == noise)]))


def test_persp_caba_ldu_beats_affine_methods_and_persp(accuracy_rows):
    best = _mean(accuracy_rows, "persp-caba-ldu")
    for other in ("ABA", "CABA", "CABA-LDU(2)", "persp"):
        assert best < _mean(accuracy_rows, other), other


def test_persp_caba_ldu_under_two_degrees_at_one_pixel(accuracy_rows):
    assert _mean(accuracy_rows, "persp-caba-ldu", 1.0) < 2.0


def test_curvature_interval_covers_truth_95_percent():
    """Delta-method 95 % intervals from the Jacobian at the solution, over 100 noisy scenes."""
    import dataclasses

    config = dataclasses.replace(ETDRS, noise_px=1.0)
    hits = []
    for seed in range(100):
        scene = make_scene(config, seed)
        res = reconstruct_curvature_perspective(scene.observations_px, _intrinsics(config), "persp-caba-ldu", 5)
        info = res.curvature_info
        a, b = info["chords"]["largest_chord"]
        truth, _ = _chord_gradient(scene.points_mm[a], scene.points_mm[b], config.globe_radius_mm)
        z = (np.radians(info["curvature"].largest_deg) - truth) / np.radians(info["sigma_deg"]["largest_chord"])
        hits.append(abs(z) < 1.96)
    assert 0.88 <= np.mean(hits) <= 0.99


def _csv(tmp_path, scene):
    """Write the scene's observations that fall inside the images (incomplete tracks)."""
    path = tmp_path / "c.csv"
    w, h = scene.config.image_size_px
    obs = scene.observations_px.copy()
    outside = (obs[..., 0] < -0.5) | (obs[..., 0] > w - 0.5) | (obs[..., 1] < -0.5) | (obs[..., 1] > h - 0.5)
    obs[outside] = np.nan
    rows = [r for r in observations_to_rows(obs) if np.isfinite(r[2])]
    path.write_text("point_id,image_id,x,y\n" + "".join(f"{p},{i},{x!r},{y!r}\n" for p, i, x, y in rows))
    return path


def test_cli_perspective_result_has_uncertainty(tmp_path, capsys):
    scene = make_scene(ETDRS.__class__(**{**ETDRS.__dict__, "noise_px": 0.5}), 3)
    out = tmp_path / "o"
    assert main(["curvature", str(_csv(tmp_path, scene)), "--image-size", "1000", "1000", "--method",
                 "persp-caba-ldu", "--focal-px", str(ETDRS.focal_px), "--out", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["details"]["model_selection"]["selected"] in (3, 5) and res["curvature_sigma_deg"]["largest_chord"] > 0
    assert res["distortion_source"] == "estimated" and res["reliable"] is True and res["length_unit"] != "mm"
    assert abs(res["curvature_deg"]["largest_chord"] - true_curvature(scene).largest_deg) < 3.0


@pytest.mark.parametrize("extra,message", [(["--calibration", "missing.json"], "cannot read calibration"),
                                           (["--focal-px", "-5"], "--focal-px"), (["--focal-px", "0"], "--focal-px"),
                                           (["--focal-px", "inf"], "--focal-px"),
                                           (["--focal-px", "1e300"], "--focal-px: focal length 1e+300 px is not "
                                                                     "plausible")])
def test_cli_perspective_bad_calibration(tmp_path, capsys, extra, message):
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=20), 0)
    out = tmp_path / "o"
    code = main(["curvature", str(_csv(tmp_path, scene)), "--image-size", "1000", "1000", "--method", "persp",
                 "--out", str(out)] + [e if e != "missing.json" else str(tmp_path / e) for e in extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1 and not out.exists()


def test_cli_without_focal_length_says_what_it_assumes(tmp_path, capsys):
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=60), 0)
    out = tmp_path / "o"
    code = main(["curvature", str(_csv(tmp_path, scene)), "--image-size", "1000", "1000", "--out", str(out)])
    err = capsys.readouterr().err
    res = json.loads((out / "result.json").read_text())
    assert code == 0 and "no focal length given" in err and "assuming a 30-degree field over the image width" in err
    assert res["method"] == "persp-caba-ldu" and res["details"]["focal_source"] == "estimated"
    fe = res["details"]["focal_estimate"]
    assert fe["prior_px"] == pytest.approx(1866.03, abs=0.01) and len(fe["profile"]) == 5
    assert abs(fe["focal_px"] / scene.config.focal_px - 1) < 0.02  # exact data: the images give f
    assert any("assuming" in w for w in res["warnings"]) and res["reliable"] is True
    assert abs(res["curvature_deg"]["largest_chord"] - true_curvature(scene).largest_deg) < 0.2


def test_scale_is_relative_without_a_metric_input_and_mm_with_one():
    scene = make_scene(SceneConfig(arc_deg=40.0, n_points=80, globe_radius_mm=11.0, nodal_offset_mm=6.0), 4)
    intr = _intrinsics(scene.config)
    baseline = np.linalg.norm(scene.cameras[1].center_mm - scene.cameras[0].center_mm)
    rel = reconstruct_curvature_perspective(scene.observations_px, intr, "persp-caba-ldu")
    d = rel.as_dict()
    assert "mm" not in json.dumps(d) and d["radius"] == pytest.approx(11.0 / baseline, rel=1e-6)
    from retinalib import MetricScale

    distance = np.linalg.norm(scene.cameras[2].center_mm)  # the globe centre is the origin
    by_distance = reconstruct_curvature_perspective(scene.observations_px, intr, "persp-caba",
                                                    metric=MetricScale.camera_distance(distance, 2)).as_dict()
    assert by_distance["length_unit"] == "mm" and by_distance["radius_mm"] == pytest.approx(11.0, rel=1e-6)
    with pytest.raises(InputError, match="needs the globe's sphere"):
        reconstruct_curvature_perspective(scene.observations_px, intr, "persp",
                                          metric=MetricScale.camera_distance(distance, 2))
    with pytest.raises(InputError, match="between 0.01 and 1000"):
        MetricScale.baseline(float("inf"))


def test_metric_scale_refuses_views_that_are_not_indices():
    from retinalib import MetricScale

    for views in ((-1, 0), (0.9, 1.2), (True, 1)):
        with pytest.raises(InputError, match="view indices"):
            MetricScale.baseline(2.4, views)


def _clean_scene(seed=3):
    return make_scene(SceneConfig(arc_deg=40.0, globe_radius_mm=12.0, noise_px=0.5), seed)


def test_a_copied_image_is_flagged():
    """One image given twice (a JPEG copy): was 'radius 8.5e3 +- 1.1e5 mm ... reliable' on the image route."""
    scene = _clean_scene()
    obs = scene.observations_px
    rng = np.random.default_rng(0)
    copied = np.concatenate([obs, obs[:1] + rng.normal(0.0, 0.05, obs[:1].shape)])  # image 0 again, re-encoded
    res = reconstruct_curvature_perspective(copied, _intrinsics(scene.config), "persp-caba")
    assert not res.reliable and any("one camera pose" in w or "undetermined" in w for w in res.warnings), res.warnings
    assert reconstruct_curvature_perspective(obs, _intrinsics(scene.config), "persp-caba").reliable


def test_a_radius_no_eye_has_is_flagged():
    """A metric scale ten times too large (the wrong images for --baseline-mm, or a typo) makes a 120 mm eye."""
    from retinalib.curvature.result import MetricScale

    scene = _clean_scene()
    baseline = float(np.linalg.norm(scene.cameras[0].center_mm - scene.cameras[1].center_mm))
    right = reconstruct_curvature_perspective(scene.observations_px, _intrinsics(scene.config), "persp-caba",
                                              metric=MetricScale.baseline(baseline, (0, 1)))
    assert right.reliable and abs(right.radius - 12.0) < 1.0
    wrong = reconstruct_curvature_perspective(scene.observations_px, _intrinsics(scene.config), "persp-caba",
                                              metric=MetricScale.baseline(10 * baseline, (0, 1)))
    assert not wrong.reliable and any("no human eye" in w for w in wrong.warnings), wrong.warnings


def test_a_prior_that_overrides_the_data_is_flagged():
    """--rho 1e6 was accepted: the interval then misses the truth and the result said reliable."""
    scene = _clean_scene()
    res = reconstruct_curvature_perspective(scene.observations_px, _intrinsics(scene.config), "persp-caba", rho=1e6)
    assert not res.reliable and any("prior, not the images" in w for w in res.warnings), res.warnings


def test_an_image_size_twice_the_real_one_is_flagged():
    """--image-size twice the real size puts the principal point at the observations' corner: was 62.8 deg for a
    61.2 deg truth with a 95 % interval [61.5, 64.1], 'reliable' (#23)."""
    scene = _clean_scene()
    w, h = scene.config.image_size_px
    wrong = Intrinsics.centred(scene.config.focal_px, (2 * w, 2 * h))
    res = reconstruct_curvature_perspective(scene.observations_px, wrong, "persp-caba")
    assert not res.reliable and any("do not surround the principal point" in w for w in res.warnings), res.warnings
