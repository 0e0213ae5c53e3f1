"""The command line: outputs, and one-line errors with exit code 2 and no files for bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from retinalib.cli.main import main
from retinalib.io.disparity import read_disparity
from retinalib.synthetic.scene import SceneConfig, make_scene, observations_to_rows


def _write_csv(path, rows, header="point_id,image_id,x,y"):
    lines = [header] + [",".join(str(v) for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def good_rows():
    scene = make_scene(SceneConfig(camera_model="affine", arc_deg=60.0, n_points=20, field_of_view_deg=60.0), seed=0)
    return observations_to_rows(scene.observations_px)


def _planar_rows(collinear=False):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(12, 3)) * [100, 100, 0]  # z = 0: coplanar
    if collinear:
        pts[:, 1] = 0.5 * pts[:, 0]
    cams = 0.5 * rng.normal(size=(4, 2, 3))  # keeps every point inside a 1000 x 1000 image
    rows = []
    for j, p in enumerate(pts):
        for i, a in enumerate(cams):
            x, y = a @ p + 500
            rows.append((j, i, x, y))
    return rows


def _bad_inputs(good):
    header_ok = "point_id,image_id,x,y"
    cases = {
        "missing_point": (good[:-1], header_ok, "missing from image_id"),
        "nan": ([good[0][:2] + ("nan", good[0][3])] + good[1:], header_ok, "not finite"),
        "inf": ([good[0][:3] + ("inf",)] + good[1:], header_ok, "not finite"),
        "duplicate": (good + [good[5]], header_ok, "duplicate observation"),
        "few_points": ([r for r in good if r[0] < 5], header_ok, "at least 6"),
        "one_image": ([r for r in good if r[1] == 0], header_ok, "at least 2"),
        "separator": ([good[0][:2] + ("1_000", good[0][3])] + good[1:], header_ok, "'1_000' is not a number"),
        "huge": ([good[0][:2] + ("1e300", good[0][3])] + good[1:], header_ok, "line 2: point_id=0 in image_id=0"),
        "same_image": ([(p, i, *next(r[2:] for r in good if r[0] == p and r[1] == 0)) for p, i, *_ in good],
                       header_ok, "identical coordinates"),
        "non_numeric": ([good[0][:2] + ("abc", good[0][3])] + good[1:], header_ok, "'abc' is not a number"),
        "wrong_column": (good, "point_id,image_id,x,z", "missing column(s) 'y'"),
        "missing_column": ([r[:3] for r in good], "point_id,image_id,x", "missing column(s) 'y'"),
        "coplanar": (_planar_rows(), header_ok, "coplanar"),
        "collinear": (_planar_rows(collinear=True), header_ok, "collinear"),
    }
    return cases


@pytest.mark.parametrize("case", ["missing_point", "nan", "inf", "duplicate", "few_points", "one_image",
                                  "non_numeric", "wrong_column", "missing_column", "coplanar", "collinear",
                                  "empty", "separator", "huge", "same_image"])
def test_bad_input_is_one_line_exit_2_and_no_output(case, good_rows, tmp_path, capsys):
    path = tmp_path / "corr.csv"
    if case == "empty":
        path.write_text("")
        expect = "file is empty"
    else:
        rows, header, expect = _bad_inputs(good_rows)[case]
        _write_csv(path, rows, header)
    out = tmp_path / "out"
    code = main(["curvature", str(path), "--image-size", "1000", "1000", "--method", "caba", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("retinalib: error: ")
    assert expect in err
    assert not out.exists()


def test_error_names_line_and_column(good_rows, tmp_path, capsys):
    rows = list(good_rows)
    rows[3] = rows[3][:3] + ("1.2.3",)
    path = _write_csv(tmp_path / "c.csv", rows)
    assert main(["curvature", str(path), "--image-size", "1000", "1000", "--method", "caba",
                 "--out", str(tmp_path / "o")]) == 2
    assert "line 5, column 'y'" in capsys.readouterr().err


def test_curvature_writes_result_and_points(good_rows, tmp_path, capsys):
    path = _write_csv(tmp_path / "c.csv", good_rows)
    out = tmp_path / "out"
    assert main(["curvature", str(path), "--image-size", "1000", "1000", "--method", "caba",
                 "--focal-px", "1866.0", "--optics", "pinhole", "--out", str(out), "--json"]) == 0
    printed = capsys.readouterr().out
    stored = json.loads((out / "result.json").read_text())
    assert printed == (out / "result.json").read_text()
    for key in ("method", "distortion_model", "n_views", "n_points", "radius", "center", "curvature_deg",
                "surface_error", "reprojection_rms_px", "distortion_k", "converged", "iterations", "reliable",
                "warnings", "length_unit"):
        assert key in stored
    assert "runtime_s" not in stored and json.loads((out / "timings.json").read_text())["runtime_s"] > 0
    assert stored["reliable"] is True and stored["warnings"] == [] and "mm" not in json.dumps(stored)
    assert stored["n_views"] == 4 and stored["n_points"] == 20
    assert 55.0 < stored["curvature_deg"]["largest_chord"] < 60.5
    pts = np.loadtxt(out / "points.csv", delimiter=",", skiprows=1)
    assert pts.shape == (20, 3)
    assert not [p for p in os.listdir(out) if p.endswith(".tmp")]


def test_image_size_from_sidecar(good_rows, tmp_path, capsys):
    path = _write_csv(tmp_path / "c.csv", good_rows)
    (tmp_path / "c.json").write_text(json.dumps({"image_size": [1000, 1000]}))
    assert main(["curvature", str(path), "--method", "caba", "--out", str(tmp_path / "o")]) == 0


@pytest.mark.parametrize("size,message", [([1000.5, 1000], "two positive integers"), ([True, 1000], "two positive"),
                                          (["1000", 1000], "two positive"), ([0, 1000], "between 1 and")])
def test_bad_sidecar_image_size(good_rows, tmp_path, capsys, size, message):
    path = _write_csv(tmp_path / "c.csv", good_rows)
    (tmp_path / "c.json").write_text(json.dumps({"image_size": size}))
    assert main(["curvature", str(path), "--method", "caba", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert message in err and "c.json" in err and err.count("\n") == 1 and not (tmp_path / "o").exists()


def test_missing_image_size_is_an_error(good_rows, tmp_path, capsys):
    path = _write_csv(tmp_path / "c.csv", good_rows)
    assert main(["curvature", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "image size unknown" in capsys.readouterr().err


def test_synth_then_curvature_round_trip(tmp_path, capsys):
    d = tmp_path / "set"
    assert main(["synth", "--out", str(d), "--camera-model", "affine", "--arc-deg", "50", "--n-points", "40",
                 "--seed", "7", "--field-of-view-deg", "60"]) == 0
    manifest = json.loads((d / "manifest.json").read_text())
    assert manifest["seed"] == 7 and manifest["retinalib_version"]
    assert json.loads((d / "correspondences.json").read_text()) == {"image_size": manifest["image_size"],
                                                                     "focal_px": manifest["focal_px"],
                                                                     "optics": "pinhole"}
    assert main(["curvature", str(d / "correspondences.csv"), "--method", "aba", "--out", str(tmp_path / "r")]) == 0


def test_human_summary_names_the_answer_its_uncertainty_and_the_files(tmp_path, capsys):
    d = tmp_path / "set"
    assert main(["synth", "--out", str(d), "--n-points", "60", "--noise-px", "0.5", "--seed", "3"]) == 0
    printed = capsys.readouterr().out
    assert "focal length 1866.03 px" in printed and f"retinalib curvature {d / 'correspondences.csv'}" in printed
    # the sidecar carries the focal length, so curvature needs no --focal-px and assumes nothing
    code = main(["curvature", str(d / "correspondences.csv"), "--baseline-mm", "2.4", "--distortion-model", "1",
                 "--out", str(tmp_path / "r"), "--quiet"])
    out, err = capsys.readouterr()
    result = json.loads((tmp_path / "r" / "result.json").read_text())
    assert code in (0, 3) and result["details"]["focal_source"] == "sidecar focal_px" and "assuming" not in err
    first, second = out.splitlines()
    curv, sigma = result["curvature_deg"]["largest_chord"], result["curvature_sigma_deg"]["largest_chord"]
    assert first.startswith(f"curvature {curv:.3g} ± {sigma:.2g} deg") and " mm;" in first
    assert second.startswith("wrote ") and str(tmp_path / "r" / "result.json") in second
    assert "..." not in err  # --quiet: no progress lines


def test_an_earlier_run_is_not_replaced_without_overwrite(tmp_path, capsys):
    d = tmp_path / "set"
    assert main(["synth", "--out", str(d), "--n-points", "30", "--camera-model", "affine", "--arc-deg", "50",
                 "--field-of-view-deg", "60"]) == 0
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    assert main(["synth", "--out", str(d), "--n-points", "40", "--seed", "2"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    r = tmp_path / "r"
    r.mkdir()
    (r / "result.json").write_bytes(b"an earlier result")
    (r / "overlay.png").write_bytes(b"an image of the user's (curvature never writes one)")
    (r / "notes.txt").write_text("the user's own file")
    args = ["curvature", str(d / "correspondences.csv"), "--method", "aba", "--out", str(r)]
    assert main(args) == 2 and "result.json" in capsys.readouterr().err
    assert main(args + ["--overwrite"]) == 0
    # the new set replaces the earlier one: no stale output beside it, the user's files kept
    assert sorted(p.name for p in r.iterdir()) == ["notes.txt", "overlay.png", "points.csv", "preview.png",
                                                   "result.json", "timings.json"]
    (r / "timing.json").write_text("{}")  # the name of the timings file before it became timings.json
    assert main(args + ["--overwrite"]) == 0 and not (r / "timing.json").exists()
    # results written beside their own input never replace it
    assert main(["curvature", str(d / "correspondences.csv"), "--method", "aba", "--out", str(d), "--overwrite"]) == 0
    assert (d / "correspondences.csv").read_bytes() == before["correspondences.csv"]


def test_console_command_has_no_traceback(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("point_id,image_id,x\n1,1,2\n")
    exe = Path(sys.executable).parent / "retinalib"
    proc = subprocess.run([str(exe), "curvature", str(bad), "--image-size", "10", "10", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1


#: What a refused input must not have loaded: the solvers' libraries (about a second to import, #28).
SOLVER_MODULES = ("numba", "scipy.optimize")


@pytest.mark.parametrize("argv", [
    ["curvature", "{d}/bad.csv", "--image-size", "100", "100", "--out", "{d}/o"],
    ["curvature", "{d}/good.csv", "--image-size", "100", "100", "--field-deg", "500", "--out", "{d}/o"],
    ["curvature", "{d}/good.csv", "--image-size", "100", "100", "--focal-px", "-3", "--out", "{d}/o"],
    ["curvature", "{d}/good.csv", "--image-size", "100", "100", "--baseline-mm", "5000", "--out", "{d}/o"],
    ["curvature", "{d}/good.csv", "--image-size", "100", "100", "--sphere-weight", "2", "--out", "{d}/o"],
    ["curvature", "{d}/good.csv", "--image-size", "100", "100", "--method", "caba", "--baseline-mm", "5", "--out",
     "{d}/o"],
    ["curvature-images", "{d}/fake.png", "{d}/fake2.png", "--out", "{d}/o"],
    ["stereo", "{d}/fake.png", "{d}/fake2.png", "--out", "{d}/d.pfm"],
    ["calibrate", "{d}/fake.png", "{d}/fake2.png", "{d}/fake3.png", "--out", "{d}/c.json"],
    ["synth", "--out", "{d}/s", "--arc-deg", "400"],
], ids=lambda argv: "-".join(a.lstrip("-") for a in argv if not a.startswith("{") and not a[0].isdigit())[:60])
def test_a_bad_input_is_refused_before_the_solvers_load(argv, tmp_path):
    """Each command reads and checks its inputs and options before it imports numba or scipy.optimize, so that a
    mistake is answered at once (docs/design.md)."""
    (tmp_path / "bad.csv").write_text("point_id,image_id,x,y\n1,a,nan,3\n")
    (tmp_path / "good.csv").write_text("point_id,image_id,x,y\n" + "".join(  # 8 points in 3 images, inside 100 x 100
        f"{p},{im},{10 + 9 * p + i},{15 + 7 * p + 2 * i}\n" for p in range(8) for i, im in enumerate("abc")))
    for name in ("fake.png", "fake2.png", "fake3.png"):
        (tmp_path / name).write_text(f"{name}: a text file, not an image\n")
    args = [a.format(d=tmp_path) for a in argv]
    code = ("import sys\nfrom retinalib.cli.main import main\ncode = main(sys.argv[1:])\n"
            f"print(code, *[m for m in {SOLVER_MODULES!r} if m in sys.modules])")
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)
    assert proc.stdout.split() == ["2"], (proc.stdout, proc.stderr)
    assert proc.stderr.startswith("retinalib: error:") and proc.stderr.count("\n") == 1, proc.stderr


def test_collapsed_upgrade_is_flagged_not_silent(tmp_path, capsys):
    """Perspective ETDRS views, plain ABA: the depth axis collapses; the result says so and the exit code is 3."""
    scene = make_scene(SceneConfig(arc_deg=40.0), seed=0)
    inside = np.isfinite(scene.observations_px).all(axis=2) & (np.abs(scene.observations_px - 499.5) < 500).all(axis=2)
    keep = inside.all(axis=0)
    path = _write_csv(tmp_path / "c.csv", observations_to_rows(scene.observations_px[:, keep]))
    out = tmp_path / "out"
    code = main(["curvature", str(path), "--image-size", "1000", "1000", "--method", "aba", "--out", str(out)])
    err = capsys.readouterr().err
    result = json.loads((out / "result.json").read_text())
    assert code == 3 and result["reliable"] is False
    assert "not affine" in err and any("not affine" in w for w in result["warnings"])
    assert {"check": "affine validity", "critical": True} in [{k: f[k] for k in ("check", "critical")}
                                                              for f in result["findings"]]


def _persp_set(tmp_path):
    """A perspective set whose observations all lie inside 1000 x 1000 images (focal length 1373.7 px)."""
    scene = make_scene(SceneConfig(arc_deg=30.0, n_points=40, field_of_view_deg=40.0, noise_px=0.3), 0)
    path = _write_csv(tmp_path / "c.csv", observations_to_rows(scene.observations_px))
    return path, scene


def _calibration(tmp_path, **changes):
    data = {"camera_matrix": [[1373.7, 0, 499.5], [0, 1373.7, 499.5], [0, 0, 1]], "dist_coeffs": [0, 0, 0, 0, 0],
            "image_size": [1000, 1000], **changes}
    path = tmp_path / "calib.json"
    path.write_text(json.dumps(data))
    return str(path)


HOSTILE = {
    "long cell": (lambda t, p: (_write_csv(t / "c.csv", [("0", "0", "1" * 200_000, "1")]), []), "not a readable CSV"),
    "full-width digits": (lambda t, p: (_write_csv(t / "c.csv", [("0", "0", "５１２", "1")]), []), "is not a number"),
    "nbsp": (lambda t, p: (_write_csv(t / "c.csv", [("0", "0", "512\u00a0", "1")]), []), "is not a number"),
    "image size 1_000": (lambda t, p: (p, ["--image-size", "1_000", "1000"]), "expected a whole number"),
    "focal 1_373.7": (lambda t, p: (p, ["--focal-px", "1_373.7"]), "plain decimal"),
    "focal 1e6": (lambda t, p: (p, ["--focal-px", "1e6"]), "not plausible"),
    "rho 1e9": (lambda t, p: (p, ["--focal-px", "1373.7", "--rho", "1e9"]), "--rho"),
    "baseline 1e-300": (lambda t, p: (p, ["--focal-px", "1373.7", "--baseline-mm", "1e-300"]), "--baseline-mm"),
    "baseline images unknown": (lambda t, p: (p, ["--baseline-mm", "2", "--baseline-images", "0", "9"]), "no image '9'"),
    "sphere weight with persp": (lambda t, p: (p, ["--sphere-weight", "1"]), "affine methods only"),
    "skewed calibration": (lambda t, p: (p, ["--calibration", _calibration(t, camera_matrix=[[1373.7, 0, 499.5],
                                                                                          [0, 1373.7, 499.5],
                                                                                          [0, 0, 0]])]),
                           "no skew"),
    "absurd distortion": (lambda t, p: (p, ["--calibration", _calibration(t, dist_coeffs=[100, 0, 0, 0, 0])]),
                          "not a plausible fundus-camera lens"),
    "nested calibration": (lambda t, p: (p, ["--calibration", str(_nested(t / "deep.json"))]), "deep.json"),
    "nested sidecar": (lambda t, p: (_sidecar(p, _nested(p.with_suffix(".json"))), []), "c.json"),
    "size contradicts sidecar": (lambda t, p: (_sidecar(p, None), ["--image-size", "900", "900"]), "contradicts"),
    "empty out": (lambda t, p: (p, ["--focal-px", "1373.7", "--out", ""]), "--out"),
    "collinear": (lambda t, p: (_write_csv(t / "c.csv", [(j, i, 100.0 + 20 * j + 7 * i, 500.0) for j in range(20)
                                                         for i in range(4)]), ["--focal-px", "1373.7"]),
                  "collinear"),
}


def _nested(path):
    path.write_text("[" * 100_000 + "]" * 100_000)
    return path


def _sidecar(csv_path, written):
    if written is None:
        csv_path.with_suffix(".json").write_text(json.dumps({"image_size": [1000, 1000]}))
    return csv_path


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_curvature_input_is_one_line_exit_2_and_nothing_written(case, tmp_path, capsys):
    good, _ = _persp_set(tmp_path)
    make, expect = HOSTILE[case]
    path, extra = make(tmp_path, good)
    out = tmp_path / "out"
    args = ["curvature", str(path), "--out", str(out)]
    if "--image-size" not in extra and not path.with_suffix(".json").exists():
        args += ["--image-size", "1000", "1000"]
    code = main(args + extra)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("retinalib: error: ") and "Traceback" not in err
    assert expect in err
    assert not out.exists()


def test_no_output_is_left_when_one_output_cannot_be_written(tmp_path, capsys):
    path, _ = _persp_set(tmp_path)
    out = tmp_path / "out"
    (out / "points.csv").mkdir(parents=True)
    code = main(["curvature", str(path), "--image-size", "1000", "1000", "--focal-px", "1373.7", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "points.csv" in err and err.count("\n") == 1
    assert sorted(p.name for p in out.iterdir()) == ["points.csv"]


def test_outputs_get_the_umask_mode_and_reruns_are_identical(tmp_path, capsys):
    path, scene = _persp_set(tmp_path)
    old = os.umask(0o022)
    try:
        for name in ("a", "b"):
            assert main(["curvature", str(path), "--image-size", "1000", "1000", "--focal-px", "1373.7",
                         "--out", str(tmp_path / name)]) == 0
        assert main(["curvature", str(path), "--image-size", "1000", "1000", "--focal-px", "1373.7",
                     "--out", str(tmp_path / "b"), "--overwrite"]) == 0
    finally:
        os.umask(old)
    assert (tmp_path / "a" / "result.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "a" / "result.json").read_bytes() == (tmp_path / "b" / "result.json").read_bytes()
    from retinalib.evaluation.studies import true_curvature

    res = json.loads((tmp_path / "a" / "result.json").read_text())
    assert abs(res["curvature_deg"]["largest_chord"] - true_curvature(scene).largest_deg) < 1.0


@pytest.mark.slow
def test_synth_fundus_images_give_the_true_radius_and_a_rectifiable_pair(tmp_path, capsys):
    """The README's quick start on images: rendered eye -> curvature-images (metric) and stereo (rectified)."""
    eye = tmp_path / "eye"
    assert main(["synth-fundus", "--out", str(eye), "--radius-mm", "11.5", "--quiet"]) == 0
    manifest = json.loads((eye / "manifest.json").read_text())
    lines = capsys.readouterr().out.splitlines()
    curvature_cmd = next(line for line in lines if line.startswith("next: retinalib curvature-images")).split()[2:]
    stereo_cmd = next(line for line in lines if line.startswith("next: retinalib stereo")).split()[2:]
    assert main(curvature_cmd + ["--quiet"]) == 0  # the printed command runs as printed
    capsys.readouterr()
    result = json.loads((eye / "result" / "result.json").read_text())
    assert result["reliable"] and abs(result["radius_mm"] - 11.5) < max(0.6, 3 * result["radius_sigma_mm"])
    assert abs(result["radius_mm"] - 11.5) < 4 * result["radius_sigma_mm"] + 0.1  # the stated sigma is honest
    assert main(stereo_cmd + ["--quiet", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    lo, hi = manifest["rectified_disparity_range_F1_px"]
    disp = read_disparity(eye / "F1_disparity.pfm")
    found = disp[np.isfinite(disp)]
    assert report["density"] > 0.1 and found.size and lo <= np.median(found) <= hi
    assert report["n_ply_points"] == found.size and (eye / "F1.ply").read_bytes().startswith(b"ply\n")


@pytest.mark.slow
def test_result_json_is_byte_identical_across_processes(tmp_path):
    """Two separate runs of the same input give the same result.json bytes; the run times live in timings.json."""
    d = tmp_path / "set"
    assert main(["synth", "--out", str(d), "--n-points", "80", "--noise-px", "0.7", "--seed", "11", "--quiet"]) == 0
    outputs = []
    for name in ("a", "b"):
        proc = subprocess.run([sys.executable, "-m", "retinalib.cli", "curvature", str(d / "correspondences.csv"),
                               "--baseline-mm", "2.4", "--baseline-images", "0", "1", "--out", str(tmp_path / name),
                               "--quiet"], capture_output=True, text=True, timeout=600)
        assert proc.returncode in (0, 3), proc.stderr
        outputs.append((tmp_path / name / "result.json").read_bytes())
    assert outputs[0] == outputs[1]
    assert b"runtime" not in outputs[0] and json.loads((tmp_path / "a" / "timings.json").read_text())["runtime_s"] > 0


def test_example_stereo_writes_motorcycle_with_its_truth_and_keeps_an_earlier_run(tmp_path, capsys):
    from retinalib.io.disparity import read_disparity

    assert main(["example-stereo", "--out", str(tmp_path / "m"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "741 x 500 px" in out and f"next: retinalib stereo {tmp_path / 'm' / 'left.png'}" in out
    gt = read_disparity(tmp_path / "m" / "gt.pfm")
    assert gt.shape == (500, 741) and np.isinf(gt).any() and 50 < gt[np.isfinite(gt)].max() < 80
    assert main(["example-stereo", "--out", str(tmp_path / "m")]) == 2  # an earlier run is not replaced
    assert "--overwrite" in capsys.readouterr().err
