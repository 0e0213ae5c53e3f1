"""A picture of every command's result (#27 item 3): retinalib.viz.previews and the commands that write them."""

import io

import numpy as np
import pytest
from PIL import Image

from retinalib.cli.main import main
from retinalib.viz import previews

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _image(data: bytes) -> Image.Image:
    assert data[:8] == PNG_MAGIC
    im = Image.open(io.BytesIO(data))
    im.load()  # a truncated or corrupt PNG fails here
    return im


def _varied(data: bytes) -> bool:
    """Not a blank canvas: the picture has many distinct colours."""
    return len(np.unique(np.asarray(_image(data).convert("RGB")).reshape(-1, 3), axis=0)) > 50


def test_curvature_preview_is_a_png_of_the_expected_size_and_the_same_bytes_for_the_same_input():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(80, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 3.0
    pts = 12.0 * d / np.linalg.norm(d, axis=1)[:, None]
    a = previews.curvature_preview(pts, np.zeros(3), 12.0, "curvature 40 deg", True, "mm", {"F1A": 0.5, "F1B": 0.4})
    b = previews.curvature_preview(pts, np.zeros(3), 12.0, "curvature 40 deg", True, "mm", {"F1A": 0.5, "F1B": 0.4})
    assert a == b and _varied(a)
    assert _image(a).size == (int(previews.FIGSIZE[0] * previews.DPI), int(previews.FIGSIZE[1] * previews.DPI))
    # without per-image residuals (the affine routes) the surface residuals are shown instead
    assert _varied(previews.curvature_preview(pts, np.zeros(3), 12.0, "t", False, "image-0 pixels (affine)"))


def test_disparity_preview_takes_maps_with_no_disparity_at_all():
    left = np.random.default_rng(1).integers(0, 255, (60, 80), dtype=np.uint8)
    disp = np.full((60, 80), np.nan, np.float32)
    png = previews.disparity_preview(left, left, disp, disp, "none", False, "as given")
    assert _image(png).size[0] > 0
    disp[10:50, 10:70] = 5.0
    assert _varied(previews.disparity_preview(left, left, disp, disp * 0.1, "some", True, "rectified"))


def test_fused_and_batch_previews():
    pts = np.column_stack([np.random.default_rng(2).uniform(-100, 100, (500, 2)), np.full(500, 1000.0)])
    rows = [{"frame": 0, "vertices": 500}, {"frame": 1, "vertices": 520, "fused": 480, "added": 20, "gated": 5}]
    assert _varied(previews.fused_model_preview(pts, np.ones(500), 500.0, (160, 120), (320, 240), rows, "t", True, "mm"))
    batch = [{"curvature_deg": 50.0 + k, "true_curvature_deg": 50.5 + k, "reliable": k != 2, "error": None}
             for k in range(5)] + [{"curvature_deg": None, "error": "no points", "reliable": None}]
    assert _varied(previews.batch_preview(batch, "6 sets"))
    no_truth = [{**r, "true_curvature_deg": None} for r in batch]
    assert _varied(previews.batch_preview(no_truth, "6 sets"))


def test_curvature_writes_its_preview_and_names_it_and_no_preview_leaves_none(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "s"), "--noise-px", "0.5", "--quiet"]) == 0
    csv = str(tmp_path / "s" / "correspondences.csv")
    capsys.readouterr()
    assert main(["curvature", csv, "--out", str(tmp_path / "r"), "--optics", "pinhole", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"{tmp_path / 'r' / 'preview.png'}" in out.splitlines()[-1]
    assert _varied((tmp_path / "r" / "preview.png").read_bytes())
    # a rerun without the preview removes the earlier one: no stale picture beside new numbers
    assert main(["curvature", csv, "--out", str(tmp_path / "r"), "--optics", "pinhole", "--quiet", "--overwrite",
                 "--no-preview"]) == 0
    assert not (tmp_path / "r" / "preview.png").exists() and "preview" not in capsys.readouterr().out


def test_stereo_writes_its_preview_beside_out_and_refuses_to_replace_one(tmp_path, capsys):
    from skimage import data
    from skimage.io import imsave

    left, right, _ = data.stereo_motorcycle()
    imsave(tmp_path / "l.png", left[::4, ::4])
    imsave(tmp_path / "r.png", right[::4, ::4])
    args = ["stereo", str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--max-disparity", "32", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "d.pfm")]) in (0, 3)
    preview = tmp_path / "d_preview.png"
    assert _varied(preview.read_bytes()) and str(preview) in capsys.readouterr().out
    (tmp_path / "e_preview.png").write_bytes(b"mine")
    assert main([*args, "--out", str(tmp_path / "e.pfm")]) == 2
    assert "e_preview.png: already exists" in capsys.readouterr().err
    assert (tmp_path / "e_preview.png").read_bytes() == b"mine" and not (tmp_path / "e.pfm").exists()
    assert main([*args, "--out", str(tmp_path / "e.pfm"), "--no-preview"]) in (0, 3)
    assert (tmp_path / "e_preview.png").read_bytes() == b"mine"


@pytest.mark.slow
def test_fuse_and_batch_write_their_previews(tmp_path, capsys):
    from retinalib.synthetic.cohort import write_cohort

    house = tmp_path / "house"
    assert main(["synth-house", "--out", str(house), "--frames", "2", "--width-px", "160", "--quiet"]) == 0
    code = main(["fuse", str(house), "--calibration", str(house / "rig.json"), "--out", str(tmp_path / "f"),
                 "--depth-range", "798", "1778", "--quiet"])  # what synth-house prints for its scene
    assert code in (0, 3) and _varied((tmp_path / "f" / "preview.png").read_bytes())
    write_cohort(tmp_path / "sets", 3, seed=5)
    capsys.readouterr()
    code = main(["batch", str(tmp_path / "sets"), "--out", str(tmp_path / "b"), "--workers", "1", "--no-dashboard",
                 "--quiet"])
    assert code in (0, 3)
    assert str(tmp_path / "b" / "preview.png") in capsys.readouterr().out
    assert _varied((tmp_path / "b" / "preview.png").read_bytes())
