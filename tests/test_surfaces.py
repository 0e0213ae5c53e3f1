"""Surfaces from depth (Koch 1995, §3): normals, segmentation by the normal histogram, thin-plate filling."""

import numpy as np
import pytest
import scipy.ndimage as ndi

from retinalib.dense.sequence.surfaces import (
    histogram_peaks,
    normal_histogram,
    normals_from_depth,
    segment_by_normals,
    thin_plate_fill,
)
from retinalib.errors import InputError
from retinalib.synthetic.house import HouseConfig, make_house_sequence

CONFIG = HouseConfig(image_size_px=(320, 240), focal_px=400.0, n_frames=1)
F, C = CONFIG.focal_px, CONFIG.principal_px


@pytest.fixture(scope="module")
def seq():
    return make_house_sequence(CONFIG)


def _true_normals(seq):
    """Camera-frame normals of the faces, turned to face the camera (n . X < 0)."""
    r, t = seq.rotations[0], seq.translations_mm[0]
    out = []
    for face in seq.faces:
        n = r @ face.normal
        out.append(-n if n @ (r @ face.vertices[0] + t) > 0 else n)
    return np.array(out)


def _sigma_mm(z):
    """First-order stereo depth error (eq. 6) for 0.1 px disparity noise: sigma_Z = Z^2 0.1 / (f b)."""
    return np.where(np.isfinite(z), z**2 * 0.1 / (F * CONFIG.baseline_mm), np.nan)


def _noisy(seq, rng, holes: bool):
    """Truth + Gaussian depth noise; with ``holes`` 10 % of the pixels dropped in blobs and a texture-poor disc."""
    z = seq.depth_mm[0]
    zn = np.where(np.isfinite(z), z + rng.standard_normal(z.shape) * np.nan_to_num(_sigma_mm(z)), np.inf)
    if holes:
        blob = ndi.gaussian_filter(rng.standard_normal(z.shape), 3.0)
        yy, xx = np.mgrid[0:z.shape[0], 0:z.shape[1]]
        poor = (xx - 175) ** 2 + (yy - 140) ** 2 < 18**2  # inside the front wall
        zn = np.where(np.isfinite(z) & ((blob > np.quantile(blob, 0.9)) | poor), np.nan, zn)
    return zn


def _boundary(labels):
    b = np.zeros(labels.shape, bool)
    dx, dy = labels[:, :-1] != labels[:, 1:], labels[:-1] != labels[1:]
    b[:, :-1] |= dx
    b[:, 1:] |= dx
    b[:-1] |= dy
    b[1:] |= dy
    return b


def _scores(seq, labels):
    """Per true face over 1 % of the image: (share of its pixels in its dominant segment, that segment);
    and the distances (px) from the labelling's inner boundary pixels to the nearest true face boundary."""
    fi = seq.face_index[0]
    share = {}
    for i, face in enumerate(seq.faces):
        m = fi == i
        if m.mean() >= 0.01:
            ids, counts = np.unique(labels[m], return_counts=True)
            share[face.name] = (counts.max() / m.sum(), ids[np.argmax(counts)])
    dist = ndi.distance_transform_edt(~_boundary(fi))
    inner = _boundary(labels) & (labels >= 0) & ~ndi.binary_dilation(labels < 0)  # between two segments
    return share, dist[inner]


def test_normals_are_exact_on_planes_and_nan_off_the_object(seq):
    z, fi = seq.depth_mm[0], seq.face_index[0]
    normals = normals_from_depth(z, F, C, window_px=5)
    truth = _true_normals(seq)
    for i in np.unique(fi[fi >= 0]):
        inner = ndi.binary_erosion(fi == i, np.ones((5, 5), bool))  # the whole window on the face
        if inner.any():
            assert np.max(np.abs(normals[inner] - truth[i])) < 1e-6, seq.faces[i].name
    assert np.all(np.isnan(normals[~np.isfinite(z)]))
    assert np.allclose(np.linalg.norm(normals[fi >= 0], axis=-1)[np.isfinite(normals[fi >= 0, 0])], 1.0)


def test_histogram_peaks_are_the_visible_face_orientations(seq):
    z, fi = seq.depth_mm[0], seq.face_index[0]
    hist, edges = normal_histogram(normals_from_depth(z, F, C))
    peaks = histogram_peaks(hist, edges)
    truth = _true_normals(seq)
    visible = [i for i in range(len(seq.faces)) if (fi == i).mean() >= 0.01]
    assert len(peaks) == len(visible)
    angle = np.degrees(np.arccos(np.clip(peaks @ truth[visible].T, -1, 1)))
    assert np.all(angle.min(axis=1) < 2.0)  # one bin is about 1.8 degrees at the centre
    assert sorted(np.argmin(angle, axis=1)) == list(range(len(visible)))


@pytest.mark.parametrize("case", ["exact", "noisy", "noisy_holes"])
def test_segmentation_recovers_faces_and_boundaries(seq, case):
    """The issue's acceptance: every face over 1 % is one segment holding >= 90 % of its pixels (and distinct
    faces get distinct segments); boundaries between segments lie within 2 px of the true ones (95th percentile).
    Measured at 320 x 240: exact depth 0.9997-1.0 per face, p95 0 px; noise 0.9986-0.9994, p95 0 px; noise and
    holes 0.974-0.989 (holes open to the background stay unlabelled), p95 1 px. At 640 x 480 (not run here):
    0.9999-1.0, 0.9992-0.9998 and 0.959-0.989, p95 0, 0 and 1 px."""
    rng = np.random.default_rng(7)
    z = seq.depth_mm[0] if case == "exact" else _noisy(seq, rng, holes=case == "noisy_holes")
    labels = segment_by_normals(z, F, C)
    share, dist = _scores(seq, labels)
    assert set(share) == {"front", "right", "roof_front", "ground"}
    floor = 0.99 if case != "noisy_holes" else 0.9
    assert all(s >= floor for s, _ in share.values()), share
    assert len({k for _, k in share.values()}) == len(share)
    assert len(dist) > 500 and np.percentile(dist, 95) <= 2.0, np.percentile(dist, 95)
    assert np.all(labels[~np.isfinite(seq.depth_mm[0])] == -1)


def test_histogram_stage_alone_is_close_and_refinement_sharpens(seq):
    """Without the plane-residual refinement the classes come from the histogram alone: still >= 90 % per face,
    the boundaries blurred by the fitting window's half width."""
    labels = segment_by_normals(seq.depth_mm[0], F, C, refine_px=0)
    share, dist = _scores(seq, labels)
    assert all(s >= 0.9 for s, _ in share.values()), share
    assert np.percentile(dist, 95) <= 4.0


def test_depth_step_between_parallel_planes_splits_one_orientation():
    yy, xx = np.mgrid[0:80, 0:100].astype(float)
    z = np.where(xx < 50, 1000.0, 1100.0) + 0.0 * yy  # one orientation (fronto-parallel), a 100 mm step
    labels = segment_by_normals(z, 400.0, (49.5, 39.5), min_segment_px=50)
    assert labels.max() == 1
    assert len(np.unique(labels[:, :50])) == 1 and len(np.unique(labels[:, 50:])) == 1
    assert labels[0, 0] != labels[0, -1]
    labels = segment_by_normals(z, 400.0, (49.5, 39.5), min_segment_px=50, refine_px=0)  # the jump test alone
    assert labels[0, 0] != labels[0, -1]


@pytest.fixture(scope="module")
def measured(seq):
    rng = np.random.default_rng(3)
    z = _noisy(seq, rng, holes=True)
    return z, np.nan_to_num(_sigma_mm(seq.depth_mm[0]), nan=1.0), segment_by_normals(z, F, C)


@pytest.mark.parametrize("krylov", [True, False])
def test_multigrid_equals_direct_solve(measured, krylov):
    """Acceptance: multigrid equals the direct sparse solve of the same energy within 1e-3 of the depth range
    (measured at tol 1e-10: 7e-9 with conjugate gradients in 21 cycles, 7e-7 with plain V-cycles in 85)."""
    z, sigma, labels = measured
    direct = thin_plate_fill(z, sigma, labels, 1.0, method="direct")
    multi, info = thin_plate_fill(z, sigma, labels, 1.0, krylov=krylov, max_cycles=200, return_info=True)
    assert np.array_equal(np.isnan(direct), np.isnan(multi))
    span = np.nanmax(direct) - np.nanmin(direct)
    assert np.nanmax(np.abs(multi - direct)) <= 1e-3 * span
    assert info.relative_residual <= 1e-8 and len(info.level_sizes) >= 3
    assert info.cycles < (30 if krylov else 120)


def test_multigrid_equals_direct_in_inverse_depth(measured):
    z, sigma, labels = measured
    direct = thin_plate_fill(z, sigma, labels, 10.0, method="direct", inverse_depth=True)
    multi = thin_plate_fill(z, sigma, labels, 10.0, inverse_depth=True)
    assert np.nanmax(np.abs(multi - direct)) <= 1e-3 * (np.nanmax(direct) - np.nanmin(direct))


@pytest.mark.parametrize("inverse", [False, True])
def test_thin_plate_fills_holes_and_reduces_noise_on_a_face(seq, inverse):
    """On the front wall (true labels), with noise and holes: every hole is filled, and the depth is closer to
    the truth than the measurement (measured RMS at 320 x 240: 1.48 mm in, 0.18 mm out, 0.31 mm in the holes)."""
    rng = np.random.default_rng(5)
    z = _noisy(seq, rng, holes=True)
    truth, fi = seq.depth_mm[0], seq.face_index[0]
    front = ndi.binary_opening(fi == 0)  # the wall, less any single-pixel spurs no stencil reaches
    labels = np.where(front, 0, -1)
    out = thin_plate_fill(z, _sigma_mm(truth), labels, 10.0, inverse_depth=inverse)
    holes = front & np.isnan(z)
    assert holes.sum() > 1000 and np.all(np.isfinite(out[front]))
    assert np.all(np.isnan(out[~front]))
    meas = front & np.isfinite(z)
    rms_in = np.sqrt(np.mean((z[meas] - truth[meas]) ** 2))
    rms_out = np.sqrt(np.mean((out[meas] - truth[meas]) ** 2))
    rms_holes = np.sqrt(np.mean((out[holes] - truth[holes]) ** 2))
    print(f"front wall RMS mm: measured {rms_in:.3f}, filled {rms_out:.3f}, in the holes {rms_holes:.3f}")
    assert rms_out < 0.3 * rms_in and rms_holes < rms_in, (rms_in, rms_out, rms_holes)


def test_step_between_segments_survives():
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:60, 0:80].astype(float)
    truth = np.where(xx < 40, 1000.0 + 0.5 * yy, 1200.0 - 0.3 * xx)  # two tilted planes, a 190 mm step
    labels = (xx >= 40).astype(int)
    z = truth + rng.standard_normal(truth.shape) * 2.0
    z[20:40, 30:50] = np.nan  # a hole across the boundary
    out = thin_plate_fill(z, 2.0, labels, 100.0)
    assert np.all(np.isfinite(out))
    # Next to the boundary each side keeps its own plane: errors of the noise's order, not of the step.
    assert np.max(np.abs(out - truth)[:, 38:42]) < 3.0
    mixed = thin_plate_fill(z, 2.0, np.zeros_like(labels), 100.0)  # one segment smooths the step away
    assert np.max(np.abs(mixed - truth)[:, 38:42]) > 20.0


def test_bad_inputs_raise_input_error(seq):
    z = seq.depth_mm[0]
    with pytest.raises(InputError, match="window_px"):
        normals_from_depth(z, F, C, window_px=4)
    with pytest.raises(InputError, match="depth_mm"):
        normals_from_depth(z[0], F, C)
    with pytest.raises(InputError, match="depth_mm"):
        segment_by_normals(-np.ones((10, 10)), F, C)
    with pytest.raises(InputError, match="labels"):
        thin_plate_fill(z, 1.0, np.zeros((3, 3), int), 1.0)
    with pytest.raises(InputError, match="sigma_mm"):
        thin_plate_fill(z, 0.0, np.zeros(z.shape, int), 1.0)
    with pytest.raises(InputError, match="method"):
        thin_plate_fill(z, 1.0, np.zeros(z.shape, int), 1.0, method="jacobi")
    with pytest.raises(InputError, match="smoothness"):
        thin_plate_fill(z, 1.0, np.zeros(z.shape, int), -1.0)
