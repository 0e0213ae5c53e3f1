"""Bifurcation correspondences across the four ETDRS images by hybrid registration.

For each image k against the reference image 0 (the paper's step 1):

1. feature-based affine estimate: SIFT key points of the green channels matched with the
   ratio test, ``cv2.estimateAffine2D`` with RANSAC;
2. ICP on vessel points: skeleton points of image 0 mapped by the affine, nearest
   skeleton points of image k (k-d tree), affine re-fitted by least squares on the pairs
   closer than a shrinking gate;
3. area-based refinement: every bifurcation of image 0 is located in image k by normalised
   cross-correlation of a green-channel patch around its predicted position (sub-pixel by a
   parabola through the correlation peak).

A correspondence is kept when, in every image, the correlation peak is strong and a detected
bifurcation lies close to it (so it is a bifurcation there too).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from retinalib.curvature.imaging.vessels import VesselMap, bifurcations, green_channel, segment_vessels
from retinalib.errors import InputError


@dataclass
class Correspondences:
    """Image points (v, n, 2) of n bifurcations seen in all v images, and diagnostics."""

    points_px: np.ndarray
    reference_bifurcations: np.ndarray  # (n, 2) in image 0 (== points_px[0])
    affines: list  # 2 x 3 affine image 0 -> image k after ICP
    peak_ncc: np.ndarray  # (v, n)


def _green_u8(image) -> np.ndarray:
    """Return the contrast-equalised (CLAHE) green channel as uint8: fundus contrast is low."""
    g = np.clip(green_channel(image) * 255.0, 0, 255).astype(np.uint8)
    return cv2.createCLAHE(clipLimit=3.0, tileGridSize=(8, 8)).apply(g)


def sift_features(image_u8, mask=None):
    """SIFT key points (k, 2) px and their descriptors (k, 128) of a (CLAHE) green channel inside ``mask``."""
    keys, desc = cv2.SIFT_create(nfeatures=3000).detectAndCompute(image_u8, mask)
    points = np.float32([k.pt for k in keys]).reshape(-1, 2)
    return points, desc


def affine_from_features(ref, img) -> np.ndarray:
    """Return the 2 x 3 affine taking image-0 pixels to image-k pixels from SIFT features (:func:`sift_features`)
    matched with the ratio test, by RANSAC."""
    (p1, d1), (p2, d2) = ref, img
    if d1 is None or d2 is None or len(p1) < 10 or len(p2) < 10:
        raise InputError("too few image features to register the images")
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in (p for p in matches if len(p) == 2) if m.distance < 0.75 * n.distance]
    if len(good) < 10:
        raise InputError(f"only {len(good)} reliable feature matches; cannot register the images")
    src = p1[[m.queryIdx for m in good]]
    dst = p2[[m.trainIdx for m in good]]
    affine, inliers = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=3.0)
    if affine is None or inliers.sum() < 6:
        raise InputError("feature-based registration failed (no consistent affine)")
    return affine


def feature_affine(ref_u8, img_u8, mask_ref=None, mask_img=None) -> np.ndarray:
    """Return the 2 x 3 affine taking image-0 pixels to image-k pixels from SIFT matches + RANSAC."""
    return affine_from_features(sift_features(ref_u8, mask_ref), sift_features(img_u8, mask_img))


def front_end_threads(n_images: int) -> int:
    """Threads for the per-image work (vessels, SIFT; numpy, scipy and OpenCV release the GIL there): the
    ``OMP_NUM_THREADS`` a caller set (the batch's workers set 1), else the usable cores, at most one per image."""
    import os

    given = os.environ.get("OMP_NUM_THREADS", "")
    cores = int(given) if given.isdigit() and int(given) > 0 else (
        len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
    return max(1, min(cores, n_images))


def icp_affine(affine, ref_points, img_points, iterations: int = 15, gate_px=(20.0, 3.0)) -> np.ndarray:
    """Refine an affine by ICP: nearest image-k skeleton point for every mapped image-0 skeleton point."""
    tree = cKDTree(img_points)
    a = np.asarray(affine, float)
    src_h = np.concatenate([ref_points, np.ones((len(ref_points), 1))], axis=1)
    for it in range(iterations):
        gate = gate_px[0] + (gate_px[1] - gate_px[0]) * it / max(iterations - 1, 1)
        mapped = src_h @ a.T
        dist, idx = tree.query(mapped, distance_upper_bound=gate)
        ok = np.isfinite(dist)
        if ok.sum() < 20:
            break
        sol, *_ = np.linalg.lstsq(src_h[ok], img_points[idx[ok]], rcond=None)
        a = sol.T
    return a


def locate_by_correlation(ref_g, img_g, points_ref, predicted, patch_px: int = 15, search_px: int = 8):
    """Return (positions in image k, peak NCC) of image-0 patches around ``points_ref`` near ``predicted``."""
    h, w = img_g.shape
    out = np.full((len(points_ref), 2), np.nan)
    peak = np.zeros(len(points_ref))
    r, s = patch_px, search_px
    for i, ((x0, y0), (xp, yp)) in enumerate(zip(points_ref, predicted, strict=True)):
        xi0, yi0, xpi, ypi = int(round(x0)), int(round(y0)), int(round(xp)), int(round(yp))
        if not (r <= xi0 < ref_g.shape[1] - r and r <= yi0 < ref_g.shape[0] - r
                and r + s <= xpi < w - r - s and r + s <= ypi < h - r - s):
            continue
        tpl = ref_g[yi0 - r:yi0 + r + 1, xi0 - r:xi0 + r + 1]
        win = img_g[ypi - r - s:ypi + r + s + 1, xpi - r - s:xpi + r + s + 1]
        res = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(res)
        dx = dy = 0.0
        if 0 < bx < res.shape[1] - 1:
            c0, cm, cp = res[by, bx], res[by, bx - 1], res[by, bx + 1]
            dx = 0.5 * (cm - cp) / (cm - 2 * c0 + cp) if (cm - 2 * c0 + cp) != 0 else 0.0
        if 0 < by < res.shape[0] - 1:
            c0, cm, cp = res[by, bx], res[by - 1, bx], res[by + 1, bx]
            dy = 0.5 * (cm - cp) / (cm - 2 * c0 + cp) if (cm - 2 * c0 + cp) != 0 else 0.0
        # the subpixel offset of the reference point inside its integer patch
        out[i] = (xpi - s + bx + dx + (x0 - xi0), ypi - s + by + dy + (y0 - yi0))
        peak[i] = best
    return out, peak


def find_correspondences(images, min_ncc: float = 0.7, bifurcation_gate_px: float = 4.0,
                         names=None) -> Correspondences:
    """Return the bifurcations found in all images (image 0 is the reference), by hybrid registration."""
    names = names or [f"image {i}" for i in range(len(images))]
    if len(images) < 2:
        raise InputError("need at least two images")
    shapes = {np.asarray(im).shape[:2] for im in images}
    if len(shapes) != 1:
        raise InputError(f"images differ in size: {', '.join(f'{n} {np.asarray(im).shape[1::-1]}' for n, im in zip(names, images, strict=True))}")
    from concurrent.futures import ThreadPoolExecutor

    def per_image(k):
        vessels = segment_vessels(images[k], name=names[k])
        return (vessels, green_channel(images[k]).astype(np.float32),
                sift_features(_green_u8(images[k]), vessels.aperture.astype(np.uint8)), bifurcations(vessels.skeleton))

    # each image's own work once (the reference's SIFT features too), the images side by side on the cores
    with ThreadPoolExecutor(front_end_threads(len(images))) as pool:
        maps, greens, features, bifs = (list(x) for x in zip(*pool.map(per_image, range(len(images)))))
    maps: list[VesselMap]
    ref_bif = bifs[0]
    if len(ref_bif) < 6:
        raise InputError(f"{names[0]}: only {len(ref_bif)} vessel bifurcations found")
    ref_skel = np.argwhere(maps[0].skeleton)[:, ::-1].astype(float)
    points = [ref_bif]
    peaks = [np.ones(len(ref_bif))]
    affines = []
    keep = np.ones(len(ref_bif), bool)
    for k in range(1, len(images)):
        a0 = affine_from_features(features[0], features[k])
        a = icp_affine(a0, ref_skel, np.argwhere(maps[k].skeleton)[:, ::-1].astype(float))
        affines.append(a)
        predicted = np.concatenate([ref_bif, np.ones((len(ref_bif), 1))], axis=1) @ a.T
        located, peak = locate_by_correlation(greens[0], greens[k], ref_bif, predicted)
        bif_k = bifs[k]
        near = np.zeros(len(ref_bif), bool)
        if len(bif_k):
            dist, _ = cKDTree(bif_k).query(np.nan_to_num(located, nan=-1e6))
            near = dist <= bifurcation_gate_px
        keep &= np.isfinite(located).all(axis=1) & (peak >= min_ncc) & near
        points.append(located)
        peaks.append(peak)
    pts = np.stack([p[keep] for p in points])
    if keep.sum() < 6:
        raise InputError(f"only {int(keep.sum())} bifurcations found in all {len(images)} images; at least 6 "
                         "are needed for the reconstruction")
    return Correspondences(pts, ref_bif[keep], affines, np.stack([p[keep] for p in peaks]))


def correspondence_rows(corr: Correspondences, image_ids) -> list[tuple]:
    """Return ``(point_id, image_id, x, y)`` rows of the correspondence CSV contract."""
    v, n, _ = corr.points_px.shape
    return [(j, image_ids[i], float(corr.points_px[i, j, 0]), float(corr.points_px[i, j, 1]))
            for j in range(n) for i in range(v)]


def overlay_png(images, corr: Correspondences, names) -> bytes:
    """Return a PNG (bytes) of the four images side by side with the matched bifurcations numbered."""
    tiles = []
    for i, img in enumerate(images):
        tile = cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_RGB2BGR) if np.asarray(img).ndim == 3 else \
            cv2.cvtColor(np.asarray(img, np.uint8), cv2.COLOR_GRAY2BGR)
        for j, (x, y) in enumerate(corr.points_px[i]):
            cv2.circle(tile, (int(round(x)), int(round(y))), 6, (0, 255, 255), 2)
            cv2.putText(tile, str(j), (int(x) + 7, int(y) - 7), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
        cv2.putText(tile, names[i], (15, 35), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2)
        tiles.append(tile)
    ok, buf = cv2.imencode(".png", np.hstack(tiles))
    return buf.tobytes()
