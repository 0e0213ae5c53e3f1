"""The ray-traced schematic eye and the fundus camera looking through it (#26, items 1 and 2)."""

import math

import numpy as np
import pytest

from retinalib.errors import InputError
from retinalib.synthetic.scene import SceneConfig
from retinalib.synthetic.schematic_eye import (
    RAY_MISSED,
    RAY_OK,
    RAY_TIR,
    RayTraceError,
    SchematicEye,
    Surface,
    intersect_conicoid,
    paraxial_matrix,
    paraxial_properties,
    refract,
    trace,
    traced_paraxial,
)
from retinalib.synthetic.schematic_fundus import (
    centred_view,
    chief_ray_slopes,
    etdrs_views,
    make_schematic_fundus_eye,
    pixel_to_retina,
    retina_to_pixel,
    retinal_eccentricity_deg,
)

NAVARRO = SchematicEye.navarro_1999()


# ---------------------------------------------------------------- paraxial optics


@pytest.mark.parametrize("eye", [NAVARRO, NAVARRO.with_axial_length(21.0), NAVARRO.with_axial_length(27.0),
                                 SchematicEye.navarro_1999(retina_conic=0.2)])
def test_the_tracers_paraxial_limit_is_the_abcd_computation(eye):
    abcd, traced = paraxial_properties(eye), traced_paraxial(eye)
    assert abs(traced.equivalent_power_dpt - abcd.equivalent_power_dpt) < 0.1
    assert abs(traced.back_focal_distance_mm - abcd.back_focal_distance_mm) < 0.02


def test_navarro_eye_is_emmetropic_at_543_nm():
    """The published vitreous depth (16.3203 mm) puts the retina at the paraxial focus; power ~60.7 D here."""
    abcd = paraxial_properties(NAVARRO)
    assert abs(abcd.back_focal_distance_mm - 16.3203) < 0.01
    assert 59.0 < abcd.equivalent_power_dpt < 62.0  # a human eye; the exact figure is reported, not asserted
    assert NAVARRO.axial_length_mm == pytest.approx(0.55 + 3.05 + 4.0 + 16.3203, abs=1e-12)
    np.testing.assert_allclose(NAVARRO.retina_center_mm, [0, 0, NAVARRO.axial_length_mm - 12.0])


def test_abcd_of_a_reduced_eye_by_hand():
    """One surface R = 5.55 mm into n' = 1.333: F = 0.333 / 5.55 mm = 60 D, BFD = n' / F = 22.217 mm."""
    eye = SchematicEye("reduced", (Surface("cornea", 5.55, 0.0, 22.2, 1.333), Surface("retina", -11.0, 0.0, 0.0, 1.333)),
                       stop_surface=0)
    np.testing.assert_allclose(paraxial_matrix(eye), [[1.0, 0.0], [-0.333 / 5.55, 1.0]])
    assert paraxial_properties(eye).equivalent_power_dpt == pytest.approx(60.0, abs=1e-9)
    assert paraxial_properties(eye).back_focal_distance_mm == pytest.approx(1.333 / 0.06, abs=1e-9)
    assert traced_paraxial(eye).equivalent_power_dpt == pytest.approx(60.0, abs=1e-4)


def test_axial_length_scales_the_vitreous_and_the_retina():
    long = NAVARRO.with_axial_length(27.0)
    assert long.axial_length_mm == pytest.approx(27.0, abs=1e-12)
    assert long.surfaces[-2].thickness_mm == pytest.approx(16.3203 + 27.0 - NAVARRO.axial_length_mm)
    assert long.retina.radius_mm == pytest.approx(-12.0 * 27.0 / NAVARRO.axial_length_mm)
    assert long.surfaces[:3] == NAVARRO.surfaces[:3]
    with pytest.raises(InputError, match="axial_length_mm must be between 20 and 28"):
        NAVARRO.with_axial_length(35.0)


# ---------------------------------------------------------------- Snell's law and the intersection, by hand


def test_snell_at_a_flat_surface_between_1_and_1_5():
    d = np.array([math.sin(math.radians(30)), 0.0, math.cos(math.radians(30))])
    out, tir = refract(d, np.array([0.0, 0.0, 1.0]), 1.0, 1.5)  # the normal may face either way
    np.testing.assert_allclose(out, [1 / 3, 0.0, math.sqrt(8) / 3], atol=1e-15)
    assert not tir
    eye = SchematicEye("slab", (Surface("flat", math.inf, 0.0, 10.0, 1.5), Surface("back", math.inf, 0.0, 0.0, 1.5)),
                       stop_surface=0)
    ray = trace(eye, [0.0, 0.0, -2.0], d)
    np.testing.assert_allclose(ray.path_mm[1], [2 * math.tan(math.radians(30)), 0.0, 0.0], atol=1e-14)
    np.testing.assert_allclose(ray.points_mm, ray.path_mm[1] + 10.0 / (math.sqrt(8) / 3) * out, atol=1e-13)


@pytest.mark.parametrize("radius, conic, expected_z", [
    (10.0, 0.0, 10.0 - math.sqrt(96.0)),  # sphere: z = R - sqrt(R^2 - h^2)
    (10.0, -1.0, 4.0 / 20.0),  # paraboloid: z = h^2 / (2 R)
    (7.72, -0.26, (7.72 - math.sqrt(7.72 ** 2 - 0.74 * 4.0)) / 0.74),  # ellipsoid: z = (R - sqrt(R^2 - k h^2)) / k
    (-12.0, 0.0, -12.0 + math.sqrt(140.0)),  # a concave retina met from beyond its centre (the far root)
    (10.2, -3.1316, (10.2 - math.sqrt(10.2 ** 2 + 2.1316 * 4.0)) / -2.1316),  # hyperboloid, its vertex sheet
])
@pytest.mark.parametrize("start", [-5.0, -30.0])  # from -30 the ray crosses the hyperboloid's other sheet first
def test_an_axial_ray_at_height_h_meets_a_conicoid_where_hand_algebra_says(radius, conic, expected_z, start):
    start = start - 11.0 if radius < 0 else start  # the concave retina: from beyond its centre
    t, p = intersect_conicoid(np.array([[2.0, 0.0, start]]), np.array([[0.0, 0.0, 1.0]]), radius, conic)
    np.testing.assert_allclose(p, [[2.0, 0.0, expected_z]], atol=1e-12)
    assert t[0] == pytest.approx(expected_z - start, abs=1e-12)


def test_refraction_at_a_sphere_obeys_snell_in_the_plane_of_incidence():
    _, p = intersect_conicoid(np.array([2.0, 1.0, -5.0]), np.array([0.0, 0.0, 1.0]), 10.0, 0.0)
    normal = (p - [0.0, 0.0, 10.0]) / 10.0
    out, _ = refract(np.array([0.0, 0.0, 1.0]), normal, 1.0, 1.3377)
    sin_i = np.linalg.norm(np.cross(normal, [0.0, 0.0, 1.0]))
    sin_t = np.linalg.norm(np.cross(normal, out))
    assert 1.0 * sin_i == pytest.approx(1.3377 * sin_t, abs=1e-14)
    assert abs(np.dot(np.cross(normal, [0.0, 0.0, 1.0]), out)) < 1e-15  # coplanar


def test_a_ray_outside_the_clear_semi_diameter_misses():
    t, _ = intersect_conicoid(np.array([5.0, 0.0, -1.0]), np.array([0.0, 0.0, 1.0]), 10.0, 0.0, semi_diameter_mm=4.5)
    assert np.isnan(t)
    ray = trace(NAVARRO, [[0.0, 0.0, -1.0], [7.0, 0.0, -1.0]], [0.0, 0.0, 1.0], strict=False)
    assert ray.status.tolist() == [RAY_OK, RAY_MISSED] and ray.failed_surface.tolist() == [-1, 0]
    with pytest.raises(RayTraceError, match="ray 1 .* misses the surface .* at 'cornea front'"):
        trace(NAVARRO, [[0.0, 0.0, -1.0], [7.0, 0.0, -1.0]], [0.0, 0.0, 1.0])


# ---------------------------------------------------------------- reversibility and total internal reflection


def test_a_traced_ray_reversed_returns_to_its_start():
    rng = np.random.default_rng(3)
    starts = np.column_stack([rng.uniform(-2.0, 2.0, (40, 2)), np.full(40, -5.0)])
    dirs = np.column_stack([rng.uniform(-0.35, 0.35, (40, 2)), np.ones(40)])
    forward = trace(NAVARRO, starts, dirs, strict=False)
    assert forward.ok.sum() >= 30  # some leave the lens's clear aperture
    starts, dirs = starts[forward.ok], dirs[forward.ok]
    forward = trace(NAVARRO, starts, dirs)
    back = trace(NAVARRO, forward.points_mm, -forward.directions, len(NAVARRO.surfaces) - 2, 0)
    np.testing.assert_allclose(back.path_mm[::-1][:-1], forward.path_mm[1:-1], atol=1e-9, rtol=0)
    d = back.directions
    returned = back.points_mm + ((-5.0 - back.points_mm[:, 2]) / d[:, 2])[:, None] * d
    np.testing.assert_allclose(returned, starts, atol=1e-9, rtol=0)
    np.testing.assert_allclose(-d, dirs / np.linalg.norm(dirs, axis=1, keepdims=True), atol=1e-12)


def test_total_internal_reflection_is_refused_or_flagged_never_bent():
    glass = SchematicEye("glass block", (Surface("exit face", math.inf, 0.0, 5.0, 1.0),
                                         Surface("screen", math.inf, 0.0, 0.0, 1.0)), index_before=1.5, stop_surface=0)
    critical = math.degrees(math.asin(1 / 1.5))  # 41.81 deg

    def ray(angle_deg):
        return [math.sin(math.radians(angle_deg)), 0.0, math.cos(math.radians(angle_deg))]

    with pytest.raises(RayTraceError, match="ray 1 .* totally internally reflected at 'exit face'"):
        trace(glass, [0.0, 0.0, -1.0], [ray(critical - 1.0), ray(critical + 1.0)])
    flagged = trace(glass, [0.0, 0.0, -1.0], [ray(critical - 1.0), ray(critical + 1.0)], strict=False)
    assert flagged.status.tolist() == [RAY_OK, RAY_TIR]
    assert np.isnan(flagged.directions[1]).all() and np.isnan(flagged.points_mm[1]).all()
    assert flagged.directions[0, 0] == pytest.approx(1.5 * math.sin(math.radians(critical - 1.0)), abs=1e-14)
    _, tir = refract(np.array(ray(critical + 1.0)), np.array([0.0, 0.0, -1.0]), 1.5, 1.0)
    assert tir


# ---------------------------------------------------------------- the camera through the eye


def test_the_image_to_retina_mapping_is_smooth_and_monotone_over_the_field():
    theta = np.arange(0.0, 30.01, 0.5)
    ecc = retinal_eccentricity_deg(NAVARRO, theta)
    step = np.diff(ecc)
    assert ecc[0] == pytest.approx(0.0, abs=1e-9) and (step > 0).all()
    assert np.abs(np.diff(step)).max() < 0.05 * step.mean()  # the slope changes by < 5 % per half degree
    assert np.abs(np.diff(step, 2)).max() < 0.005 * step.mean()


def _radial_table(eye, n=20001, max_aqueous_deg=35.0):
    """Direct tracing of the centred camera's chief rays: a fan from the pupil's centre in the x-z plane."""
    alpha = np.radians(np.linspace(0.0, max_aqueous_deg, n))
    dirs = np.column_stack([np.sin(alpha), np.zeros(n), np.cos(alpha)])
    centre = eye.stop_center_mm - [0.0, 0.0, 1e-9]
    inward = trace(eye, np.broadcast_to(centre, dirs.shape), dirs, eye.stop_surface)
    outward = trace(eye, np.broadcast_to(centre, dirs.shape), -dirs, eye.stop_surface - 1, 0)
    rel = inward.points_mm - eye.retina_center_mm
    ecc = np.arctan2(rel[:, 0], rel[:, 2])
    tan_theta = -outward.directions[:, 0] / -outward.directions[:, 2]
    return ecc, tan_theta


def test_retina_to_pixel_agrees_with_direct_tracing_of_the_chief_ray():
    focal, principal = 1207.1, (499.5, 499.5)  # a 45-degree camera over 1000 px
    view = centred_view(NAVARRO, focal, principal)
    rng = np.random.default_rng(5)
    ecc = np.radians(rng.uniform(0.0, 32.0, 60))
    azimuth = rng.uniform(0.0, 2 * np.pi, 60)
    points = NAVARRO.retina_center_mm + 12.0 * np.column_stack(
        [np.sin(ecc) * np.cos(azimuth), np.sin(ecc) * np.sin(azimuth), np.cos(ecc)])
    table_ecc, table_tan = _radial_table(NAVARRO)
    assert (np.diff(table_ecc) > 0).all()
    radius_px = focal * np.interp(ecc, table_ecc, table_tan)
    direct = np.asarray(principal) + radius_px[:, None] * np.column_stack([np.cos(azimuth), np.sin(azimuth)])
    np.testing.assert_allclose(retina_to_pixel(view, points), direct, atol=0.05, rtol=0)


@pytest.mark.parametrize("recentre", [True, False])
def test_etdrs_views_map_pixels_to_the_retina_and_back(recentre):
    config = SceneConfig(field_of_view_deg=45.0, image_size_px=(1000, 1000))
    views = etdrs_views(NAVARRO, config, recentre_on_pupil=recentre)
    assert [v.name for v in views] == ["F1A", "F1B", "F2A", "F2B"]
    rng = np.random.default_rng(7)
    radius, angle = 480.0 * np.sqrt(rng.uniform(0, 1, 200)), rng.uniform(0, 2 * np.pi, 200)
    pixels = 499.5 + np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    for view in views:
        points = pixel_to_retina(view, pixels, strict=True)
        np.testing.assert_allclose(retina_to_pixel(view, points), pixels, atol=0.05, rtol=0)
        # the chief ray found for each point passes the view's pupil point and meets the point
        uv = chief_ray_slopes(view, points)
        g = np.column_stack([uv, np.ones(len(uv))])
        hit = trace(NAVARRO, np.broadcast_to(view.pupil_point_mm, g.shape), g, NAVARRO.stop_surface).points_mm
        np.testing.assert_allclose(hit, points, atol=1e-6, rtol=0)


def test_the_two_views_of_a_stereo_pair_differ_but_fields_turn_the_eye():
    views = etdrs_views(NAVARRO, SceneConfig(field_of_view_deg=45.0))
    pole = NAVARRO.retina_center_mm + [0.0, 0.0, 12.0]
    px = np.array([retina_to_pixel(v, pole[None])[0] for v in views])
    assert px[0, 0] > 499.5 > px[2, 0]  # field 1 turns the camera to -x: the pole moves to +x in the image
    assert abs(px[0, 0] - px[1, 0]) > 0.1 and abs(px[2, 0] - px[3, 0]) > 0.1  # the pair sees it through other rays
    assert abs(px[0, 1] - 499.5) < 1e-6 and abs(px[2, 1] - 499.5) < 1e-6  # turned about the vertical axis only


def test_a_point_off_the_retina_or_a_pupil_point_outside_the_pupil_is_refused():
    view = centred_view(NAVARRO)
    with pytest.raises(InputError, match=r"point 0 .* mm off the retina"):
        retina_to_pixel(view, np.array([[0.0, 0.0, 20.0]]))
    with pytest.raises(InputError, match="outside the 4 mm pupil"):
        etdrs_views(NAVARRO, SceneConfig(pupil_shift_mm=4.5))


def test_a_schematic_fundus_eye_renders_and_its_known_points_land_on_their_pixels():
    fe = make_schematic_fundus_eye(config=SceneConfig(field_of_view_deg=45.0, image_size_px=(96, 96)),
                                   texture=np.full((64, 64, 3), 128.0))
    np.testing.assert_allclose(fe.eye.semi_axes_mm, (12.0, 12.0, 12.0))
    rng = np.random.default_rng(11)
    pixels = rng.uniform(10, 86, (50, 2))
    for view in range(4):
        points = fe.surface_points(view, pixels)  # globe frame: the retina's centre at the origin
        np.testing.assert_allclose(np.linalg.norm(points, axis=1), 12.0, atol=1e-9)
        assert (points[:, 2] > 0).all()
        np.testing.assert_allclose(fe.project(view, points), pixels, atol=0.05, rtol=0)
    image = fe.render(0, np.random.default_rng(1))
    assert image.shape == (96, 96, 3) and image[48, 48].mean() > 50 and image[0, 0].max() == 0
    summary = fe.eye_model_summary()
    assert summary["name"] == "navarro_1999" and summary["camera_field_deg"] == 45.0
    assert summary["retinal_field_deg"] == pytest.approx(2 * retinal_eccentricity_deg(NAVARRO, 22.5)[0])


# ---------------------------------------------------------------- the equivalent rig and synth-fundus --eye-model navarro


def test_the_paraxial_pinhole_of_a_view_is_exact_near_its_axis():
    from retinalib.synthetic.schematic_rig import paraxial_pinhole

    # paraxial in field and in pupil: the camera on the eye's axis, its pupil points 0.05 mm off it (at the 1.2 mm
    # of a real pair the pupil's own spherical aberration shifts the image by 0.3 px, which the fitted rig takes up)
    for view in etdrs_views(NAVARRO, SceneConfig(n_fields=1, field_of_view_deg=45.0, pupil_shift_mm=0.05)):
        k, rot, centre = paraxial_pinhole(view)
        angle = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        pixels = 499.5 + 20.0 * np.column_stack([np.cos(angle), np.sin(angle)])  # 0.95 degrees off the axis
        points = pixel_to_retina(view, pixels, strict=True)
        seen = (k @ rot @ (points - centre).T).T
        np.testing.assert_allclose(seen[:, :2] / seen[:, 2:], pixels, atol=0.01, rtol=0)


def test_the_fitted_rig_reproduces_the_traced_pair():
    from retinalib.synthetic.schematic_rig import equivalent_rig

    fe = make_schematic_fundus_eye(config=SceneConfig(image_size_px=(600, 600)), texture=np.zeros((8, 8, 3)))
    rig, left, right = equivalent_rig(fe)
    assert left.rms_px < 1.0 and right.rms_px < 1.0 and max(left.max_px, right.max_px) < 2.0
    np.testing.assert_allclose(np.linalg.norm(rig.translation), np.linalg.norm(left.center_mm - right.center_mm))
    points = fe.surface_points(0, np.array([[299.5, 299.5], [200.0, 350.0]])) + fe.optical_from_globe_mm
    assert np.abs(left.project(points) - [[299.5, 299.5], [200.0, 350.0]]).max() < 2.0


@pytest.mark.slow
def test_synth_fundus_renders_through_the_navarro_eye(tmp_path, capsys):
    import json

    from retinalib.cli.main import main
    from retinalib.geometry.rig import RigCalibration

    out = tmp_path / "eye"
    assert main(["synth-fundus", "--eye-model", "navarro", "--image-size-px", "600", "--out", str(out), "--quiet"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    eye = manifest["eye_model"]
    assert eye["name"] == "navarro_1999" and eye["retina_radius_mm"] == 12.0 and eye["camera_field_deg"] == 30.0
    assert eye["equivalent_power_dpt"] == pytest.approx(paraxial_properties(NAVARRO).equivalent_power_dpt)
    assert eye["axial_length_mm"] == pytest.approx(23.9203) and eye["retinal_field_deg"] > 30.0
    lo, hi = manifest["rectified_disparity_range_F1_px"]
    assert lo < hi and manifest["rig_F1_fit_rms_px"][0] < 1.0 and len(manifest["views_through_eye"]) == 4
    rig = RigCalibration.from_json(out / "rig_F1.json")
    assert rig.length_unit == "mm" and abs(np.linalg.norm(rig.translation) - manifest["baseline_F1A_F1B_mm"]) < 1e-9
    assert all((out / name).stat().st_size > 1000 for name in ("F1A.png", "F1B.png", "F2A.png", "F2B.png"))
    capsys.readouterr()
    assert main(["synth-fundus", "--eye-model", "navarro", "--radius-mm", "11", "--out", str(tmp_path / "b")]) == 2
    assert "--radius-mm sets the pinhole eye's retina" in capsys.readouterr().err
    assert main(["synth-fundus", "--eye-model", "navarro", "--paper-distortion", "--out", str(tmp_path / "c")]) == 2
    assert "--paper-distortion is a lens model of the pinhole eye" in capsys.readouterr().err
