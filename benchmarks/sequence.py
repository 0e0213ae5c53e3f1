"""Benchmark: our tracking + Kalman fusion against Open3D's RGB-D odometry + TSDF on the same depth maps.

Writes ``reports/benchmarks/sequence.json``. The scene is the rendered house
(``retinalib.synthetic.house``, 640 x 480, 9 frames, 230 mm baseline at 1.3 m, 4 deg per
frame). Both sides get the same inputs: each frame's left image (with 1 grey level of noise)
and a depth map with the first-order stereo error of eq. 6 (sigma_Z = Z^2 sigma_d / (f b),
sigma_d = 0.1 px) and 10 % of pixels missing in blobs, drawn from one seeded generator; the stereo
step itself is left out (notebook 05 and ``stereo.json`` time it).

Timed, median of ``--repeats`` runs, per frame:

* ours: the library's sequence pipeline on these depth maps (``fuse_sequence`` with ``depths``):
  a start from sparse features (PnP against the previous frame's depth), the direct motion
  estimation (eq. 8-11), per-vertex Kalman fusion (eq. 12-14), model extension and the
  per-frame checks (the pair checks are left out: there is no right image here);
* Open3D: ``compute_rgbd_odometry`` (its photometric Jacobian: a direct method too) from the
  previous frame + ``UniformTSDFVolume.integrate`` (a dense 1 m cube of VOXEL_MM voxels: the
  sparse ``ScalableTSDFVolume`` extracts no points with this wheel) with the tracked pose.

Accuracy: the chained pose of every frame against the truth (rotation deg, translation mm),
and the fused model's depth error along frame 0's rays against the exact scene (mean and
median absolute, over the points frame 0 sees within 20 mm of the surface; the share kept is
reported), with tracked poses and with the true poses.

Open3D 0.20 is a benchmark-only peer (``benchmarks/peers.txt``; its wheel needs the system's
libusb-1.0). Without it the Open3D rows say why and ours are still written.

Usage: ``python benchmarks/sequence.py [--repeats 3] [--frames 9]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import cv2
import numpy as np

from retinalib._version import __version__
from retinalib.dense.options import StereoOptions
from retinalib.dense.sequence.pipeline import RectifiedRig, fuse_sequence
from retinalib.geometry.rotation import rotation_angle_deg
from retinalib.io.files import write_json
from retinalib.synthetic.house import HouseConfig, make_house_sequence

DISPARITY_SIGMA_PX = 0.1
MISSING_SHARE = 0.1
IMAGE_NOISE_GREY = 1.0
VOXEL_MM = 2.5
TRUNCATION_MM = 10.0
CUBE_M = 1.0


def _inputs(seq, rng):
    cfg = seq.config
    images, depths, sigmas = [], [], []
    for k in range(cfg.n_frames):
        img = np.clip(255.0 * seq.left[k] + rng.normal(0.0, IMAGE_NOISE_GREY, seq.left[k].shape), 0, 255)
        z = seq.depth_mm[k]
        sigma = np.where(np.isfinite(z), z**2 * DISPARITY_SIGMA_PX / (cfg.focal_px * cfg.baseline_mm), np.nan)
        noisy = np.where(np.isfinite(z), z + rng.normal(size=z.shape) * np.nan_to_num(sigma), np.inf)
        # missing depth comes in blobs, as a matcher leaves it (textureless patches, occlusions)
        blobs = cv2.GaussianBlur(rng.standard_normal(z.shape).astype(np.float32), (0, 0), 6.0)
        drop = blobs > np.quantile(blobs, 1.0 - MISSING_SHARE)
        images.append(img.astype(np.float32))
        depths.append(np.where(drop, np.inf, noisy))
        sigmas.append(np.where(drop, np.nan, sigma))
    return images, depths, sigmas


def _pose_errors(seq, poses):
    out = []
    for k, (r, t) in enumerate(poses):
        r_true, t_true = seq.relative_motion(0, k)
        d = r @ r_true.T
        out.append({"frame": k, "rotation_error_deg": rotation_angle_deg(d),
                    "translation_error_mm": float(np.linalg.norm(t - t_true))})
    return out


def _depth_error(seq, points):
    """Mean / median |Z - true Z along frame 0's ray| over points within 20 mm of the surface, and their share."""
    cfg = seq.config
    pts = np.asarray(points, float)
    pts = pts[pts[:, 2] > 0]
    u = cfg.focal_px * pts[:, 0] / pts[:, 2] + cfg.principal_px[0]
    v = cfg.focal_px * pts[:, 1] / pts[:, 2] + cfg.principal_px[1]
    w, h = cfg.image_size_px
    pts = pts[(u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)]
    e = np.abs(pts[:, 2] - seq.ray_depth_mm(0, pts))
    near = e[np.isfinite(e) & (e < 20.0)]
    return {"mean_abs_error_mm": float(np.mean(near)), "median_abs_error_mm": float(np.median(near)),
            "share_within_20_mm": float(near.size / max(len(pts), 1)), "points": int(len(pts))}


def ours(seq, images, depths, sigmas, known: bool):
    """The library's own sequence pipeline on the given depth maps (tracking from a sparse start, fusion, checks)."""
    cfg = seq.config
    rig = RectifiedRig(cfg.focal_px, cfg.principal_px, cfg.baseline_mm)
    poses = [seq.relative_motion(0, k) for k in range(len(images))] if known else None
    result = fuse_sequence(images, images, rig, StereoOptions.improved(), poses=poses,
                           depths=list(zip(depths, sigmas, strict=True)), check_pairs=False)
    frame_s = [row["time_s"] for row in result.log[1:]]
    return [(p.rotation, p.translation) for p in result.poses], result.points(), frame_s


def open3d_run(seq, images, depths, known: bool):
    import open3d as o3d

    cfg = seq.config
    w, h = cfg.image_size_px
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, cfg.focal_px, cfg.focal_px, *cfg.principal_px)
    rgbd = []
    for img, z in zip(images, depths, strict=True):
        colour = o3d.geometry.Image(np.ascontiguousarray(np.repeat(img[..., None], 3, axis=2).astype(np.uint8)))
        depth = o3d.geometry.Image(np.ascontiguousarray(np.where(np.isfinite(z), z, 0.0).astype(np.float32)))
        rgbd.append(o3d.geometry.RGBDImage.create_from_color_and_depth(colour, depth, depth_scale=1000.0,
                                                                       depth_trunc=5.0, convert_rgb_to_intensity=False))
    grey = [o3d.geometry.RGBDImage.create_from_color_and_depth(r.color, r.depth, depth_scale=1.0, depth_trunc=5.0,
                                                               convert_rgb_to_intensity=True) for r in rgbd]
    # the dense volume: with this wheel ScalableTSDFVolume (and the tensor VoxelBlockGrid) extract no points at
    # all, even from one fronto-parallel plane; a 1 m cube around the turntable at VOXEL_MM holds the scene
    volume = o3d.pipelines.integration.UniformTSDFVolume(
        length=CUBE_M, resolution=int(round(1000.0 * CUBE_M / VOXEL_MM)), sdf_trunc=TRUNCATION_MM / 1000.0,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8,
        origin=[cfg.baseline_mm / 2000.0 - CUBE_M / 2.0, -0.55, cfg.distance_mm / 1000.0 - CUBE_M / 2.0])
    volume.integrate(rgbd[0], intr, np.eye(4))
    # a point moves up to ~90 mm per frame here: allow that depth difference between correspondences
    option = o3d.pipelines.odometry.OdometryOption(depth_diff_max=0.1)
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm()  # photometric, as ours
    poses, step, frame_s = [(np.eye(3), np.zeros(3))], np.eye(4), []
    for k in range(1, cfg.n_frames):
        t0 = time.perf_counter()
        if known:
            r, t = seq.relative_motion(0, k)
        else:
            # T maps the source frame's camera coordinates to the target's (here k-1 -> k); metres
            ok, step, _ = o3d.pipelines.odometry.compute_rgbd_odometry(grey[k - 1], grey[k], intr, step, jac, option)
            r = step[:3, :3] @ poses[-1][0]
            t = step[:3, :3] @ poses[-1][1] + 1000.0 * step[:3, 3]
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = r, t / 1000.0  # world (frame 0) -> camera k
        volume.integrate(rgbd[k], intr, extrinsic)
        frame_s.append(time.perf_counter() - t0)
        poses.append((r, t))
    points = 1000.0 * np.asarray(volume.extract_point_cloud().points)
    return poses, points, frame_s


def _summary(seq, poses, points, frame_times):
    errs = _pose_errors(seq, poses)
    return {"median_frame_s": statistics.median(frame_times), "frame_times_s": frame_times,
            "last_frame_rotation_error_deg": errs[-1]["rotation_error_deg"],
            "last_frame_translation_error_mm": errs[-1]["translation_error_mm"], "pose_errors": errs,
            "depth_error": _depth_error(seq, points)}


def run(repeats: int, n_frames: int) -> dict:
    cfg = HouseConfig(n_frames=n_frames)
    seq = make_house_sequence(cfg, right=False)
    images, depths, sigmas = _inputs(seq, np.random.default_rng(0))
    result = {"benchmark": "stereo sequence: tracking + fusion per frame, house 640 x 480", "retinalib_version":
              __version__, "repeats": repeats, "frames": n_frames, "image_size": list(cfg.image_size_px),
              "inputs": {"disparity_sigma_px": DISPARITY_SIGMA_PX, "missing_share": MISSING_SHARE,
                         "image_noise_grey": IMAGE_NOISE_GREY}, "open3d": {"voxel_mm": VOXEL_MM,
                                                                         "truncation_mm": TRUNCATION_MM}}
    try:
        import open3d as o3d

        result["open3d"]["version"] = o3d.__version__
        peers = {"open3d": open3d_run}
    except (ImportError, OSError) as exc:  # a missing wheel, or its libusb-1.0
        result["open3d"]["unavailable"] = f"{exc.__class__.__name__}: {exc}"
        peers = {}
    runners = {"ours": lambda known: ours(seq, images, depths, sigmas, known),
               **{name: (lambda known, fn=fn: fn(seq, images, depths, known)) for name, fn in peers.items()}}
    for name, fn in runners.items():
        for known in (False, True):
            if name == "ours":  # warm-up: numba compilation on the first two frames (Open3D compiles nothing)
                ours(seq, images[:2], depths[:2], sigmas[:2], known)
            times, out = [], None
            for _ in range(repeats):
                out = fn(known)
                times.append(statistics.median(out[2]))
            key = f"{name}_{'known_poses' if known else 'tracked'}"
            result[key] = _summary(seq, out[0], out[1], out[2])
            result[key]["median_frame_s"] = statistics.median(times)
            r = result[key]
            print(f"{key:22s} {r['median_frame_s'] * 1e3:7.1f} ms/frame  last pose {r['last_frame_rotation_error_deg']:.4f}"
                  f" deg {r['last_frame_translation_error_mm']:.3f} mm  depth |e| mean "
                  f"{r['depth_error']['mean_abs_error_mm']:.3f} mm median {r['depth_error']['median_abs_error_mm']:.3f}"
                  f" (share {r['depth_error']['share_within_20_mm']:.2f})", flush=True)
    if "open3d_tracked" in result:
        result["ratio_to_open3d"] = {k: result[f"ours_{k}"]["median_frame_s"] / result[f"open3d_{k}"]["median_frame_s"]
                                     for k in ("tracked", "known_poses")}
        print(f"time ratio ours / Open3D: {result['ratio_to_open3d']}")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames", type=int, default=9)
    parser.add_argument("--out", default="reports/benchmarks/sequence.json")
    args = parser.parse_args(argv)
    result = run(args.repeats, args.frames)
    print(f"wrote {write_json(args.out, result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
