"""A synthetic cohort of ETDRS correspondence sets with their truth, written from the data contract.

Independent of :mod:`retinalib.synthetic.scene` (the scenes the estimators were developed on):
nothing of it is reused; only the README's data contract (correspondence CSV, sidecar, image
ids, pixel origin at the centre of the top-left pixel) and the physical geometry below.

**Eye.** Axial length ``AL ~ N(23.5, 1.0) mm`` clipped to [21, 27] (adult population means
23.4-23.6 mm with SD 0.9-1.2 mm: Atchison et al., IOVS 45:3380, 2004; Fotedar et al., Blue
Mountains Eye Study, Ophthalmology 117:417, 2010). The posterior globe is an ellipsoid of
revolution about the visual axis with axial semi-axis ``c = AL / 2`` and equatorial semi-axes
``a = b = 11.9 mm + 0.3 (AL - 23.5 mm) + N(0, 0.25 mm)``: emmetropic retinas are oblate (``a > c``)
and myopic eyes elongate about three times faster axially than equatorially, becoming less
oblate or prolate (Atchison et al., IOVS 46:2698, 2005: retinal radii about 11-12.5 mm). A share
of the eyes (``sphere_share``) is a sphere of radius ``AL / 2``.

**Camera.** A calibrated pinhole at the eye's nodal point, 7.3 mm behind the cornea (Gullstrand's
schematic eye, nodal point 7.08-7.33 mm), so ``AL / 2 - 7.3 mm`` in front of the globe centre
(about 4.5 mm). Two ETDRS fields 14-22 degrees apart horizontally (field 1 on the disc, field 2 on the
macula; the side depends on the eye, right or left) and up to 3 degrees vertically; each field a
stereo pair with the projection centre shifted laterally by a baseline of 1.8-3.2 mm within the
pupil. Each view has its own small tilt (roll about the optical axis, a few degrees, on top of a
per-set image orientation of up to 20 degrees) and jitter. The focal length gives a 30 +- 1 degree
horizontal field; image sizes vary. Optional Brown-Conrady lens distortion (radial k1, k2 and
tangential p1, p2 on coordinates normalised by the focal length), Gaussian pixel noise of
0.2-1.0 px, and missed detections (each observation lost with a probability of up to 15 %).

**Written set** (``eye_NNNN/``): ``correspondences.csv`` with the rows shuffled, point ids that
are arbitrary labels, image ids ``F1A F1B F2A F2B`` in a shuffled order of first appearance;
``correspondences.json`` with ``image_size``, ``focal_px`` and the metric scale that
``retinalib curvature`` accepts (``baseline_mm`` between ``baseline_images``, the true distance
between the projection centres of one stereo pair), so the radius comes out in mm; ``truth.json``.

**Truth** in the result's units: ``true_radius_mm`` is the least-squares sphere through the true
retinal points of the set (the globe radius for a sphere eye), and ``true_curvature_deg`` the
angle ``2 arcsin(l / 2R)`` (eq. 23) of the largest chord ``l`` between those points: what the
estimator's ``curvature_deg.largest_chord`` estimates. Every eye is reproducible from
``(seed, index)`` alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from retinalib import validation as check
from retinalib._version import __version__
from retinalib.errors import InputError

IMAGE_IDS = ("F1A", "F1B", "F2A", "F2B")
NODAL_BEHIND_CORNEA_MM = 7.3
IMAGE_SIZES_PX = ((1000, 1000), (1200, 1000), (1280, 960), (1024, 1024))


@dataclass(frozen=True)
class CohortConfig:
    """What varies across the cohort (ranges; every eye draws its own values from them)."""

    sphere_share: float = 0.4
    n_points_range: tuple[int, int] = (40, 120)
    noise_px_range: tuple[float, float] = (0.2, 1.0)
    missing_max: float = 0.15
    distortion_share: float = 0.5
    k1_max: float = 0.15

    def __post_init__(self):
        for name in ("sphere_share", "missing_max", "distortion_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"CohortConfig.{name} must be between 0 and 1, got {getattr(self, name)!r}")
        lo, hi = self.n_points_range
        if not 10 <= lo <= hi <= 2000:
            raise InputError(f"CohortConfig.n_points_range must satisfy 10 <= lo <= hi <= 2000, got {(lo, hi)}")
        if not 0.0 <= self.noise_px_range[0] <= self.noise_px_range[1] <= 10.0:
            raise InputError(f"CohortConfig.noise_px_range must be within 0..10 px, got {self.noise_px_range}")


@dataclass
class Eye:
    """One synthetic eye and acquisition: the set's observations and its truth."""

    index: int
    truth: dict
    rows: list  # (point_id, image_id, x, y)
    image_size: tuple[int, int]
    focal_px: float
    baseline_mm: float
    baseline_images: tuple[str, str]


def _rotation(axis, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation matrix about a unit ``axis``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * k @ k


def _look_rotation(direction, roll_rad: float) -> np.ndarray:
    """World -> camera rotation of a camera looking along ``direction`` (z forward, y down), rolled."""
    z = np.asarray(direction, float) / np.linalg.norm(direction)
    x = np.cross([0.0, -1.0, 0.0], z)  # world "up" is -y, as in image coordinates
    x /= np.linalg.norm(x)
    rows = np.stack([x, np.cross(z, x), z])
    return _rotation([0, 0, 1], roll_rad) @ rows


def _ray_ellipsoid(origin, directions, semi_axes) -> np.ndarray:
    """Far intersections of rays from ``origin`` (inside the ellipsoid) with the ellipsoid (centre 0)."""
    inv = 1.0 / np.asarray(semi_axes, float) ** 2
    a = (directions ** 2 * inv).sum(axis=1)
    b = 2.0 * (directions * origin * inv).sum(axis=1)
    c = (origin ** 2 * inv).sum() - 1.0
    t = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    return origin + t[:, None] * directions


def _distort(xn, yn, k):
    """Brown-Conrady distortion of normalised coordinates: radial k1, k2 and tangential p1, p2."""
    k1, k2, p1, p2 = k
    r2 = xn * xn + yn * yn
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return (xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn),
            yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn)


def fit_sphere(points) -> tuple[np.ndarray, float]:
    """Least-squares (algebraic) sphere through ``points`` (n, 3): centre and radius.

    >>> c, r = fit_sphere(np.array([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0]]) * 2 + 3)
    >>> np.round(c, 9).tolist(), round(r, 9)
    ([3.0, 3.0, 3.0], 2.0)
    """
    p = check.finite_array(points, "points", shape=(None, 3), min_shape=(4, None))
    design = np.hstack([2 * p, np.ones((len(p), 1))])
    sol = np.linalg.lstsq(design, (p ** 2).sum(axis=1), rcond=None)[0]
    centre = sol[:3]
    return centre, float(np.sqrt(sol[3] + centre @ centre))


def _largest_chord(points) -> float:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=2)
    return float(d.max())


def _draw_eye(rng: np.random.Generator, config: CohortConfig) -> dict:
    axial = float(np.clip(rng.normal(23.5, 1.0), 21.0, 27.0))
    c = axial / 2
    sphere = rng.random() < config.sphere_share
    a = c if sphere else 11.9 + 0.3 * (axial - 23.5) + rng.normal(0.0, 0.25)
    shape = "sphere" if sphere else ("oblate" if a > c else "prolate")
    return {"axial_length_mm": axial, "shape": shape, "semi_axes_mm": [a, a, c]}


def make_eye(index: int, seed: int = 0, config: CohortConfig | None = None) -> Eye:
    """Draw eye ``index`` of the cohort of ``seed``: its four views' observations and its truth."""
    config = config or CohortConfig()
    rng = np.random.default_rng([int(seed), int(index)])
    eye = _draw_eye(rng, config)
    semi = np.array(eye["semi_axes_mm"])
    # world: globe centre at 0, visual axis +z towards the posterior pole, x to the subject's side
    nodal = np.array([0.0, 0.0, -(eye["axial_length_mm"] / 2 - NODAL_BEHIND_CORNEA_MM)])
    w, h = IMAGE_SIZES_PX[rng.integers(len(IMAGE_SIZES_PX))]
    fov = np.radians(rng.uniform(29.0, 31.0))
    focal = (w / 2) / np.tan(fov / 2)
    side = rng.choice([-1.0, 1.0])  # right or left eye: the disc field lies on either side of the macula
    separation = np.radians(rng.uniform(14.0, 22.0))
    vertical = np.radians(rng.uniform(-3.0, 3.0))
    orientation = np.radians(rng.uniform(-20.0, 20.0))
    baseline = rng.uniform(1.8, 3.2)
    field_dirs = {"F1": np.array([side * np.sin(separation / 2), np.sin(vertical), 1.0]),
                  "F2": np.array([-side * np.sin(separation / 2), 0.0, 1.0])}
    distorted = rng.random() < config.distortion_share
    k = (rng.uniform(-config.k1_max, config.k1_max), rng.normal(0, 0.02), rng.normal(0, 1e-3),
         rng.normal(0, 1e-3)) if distorted else (0.0, 0.0, 0.0, 0.0)
    cameras = {}
    for field, direction in field_dirs.items():
        for sign, suffix in ((-0.5, "A"), (0.5, "B")):
            rot = _look_rotation(direction, orientation + np.radians(rng.normal(0, 3.0)))
            jitter = rng.normal(0, 0.05, 3)
            cameras[field + suffix] = (rot, nodal + rot.T @ np.array([sign * baseline, 0, 0]) + jitter)
    # retinal points: rays from the nodal point spread over both fields, to the far wall of the globe
    n = int(rng.integers(config.n_points_range[0], config.n_points_range[1] + 1))
    n_draw = 4 * n
    axis = field_dirs["F1"] / np.linalg.norm(field_dirs["F1"]) + field_dirs["F2"] / np.linalg.norm(field_dirs["F2"])
    frame = _look_rotation(axis, 0.0)
    half = np.radians(rng.uniform(22.0, 26.0))
    u, v = rng.uniform(-np.tan(half), np.tan(half), (2, n_draw))
    rays = np.stack([u, 0.75 * v, np.ones(n_draw)], axis=1) @ frame  # camera-like frame -> world
    points = _ray_ellipsoid(nodal, rays, semi)
    noise = rng.uniform(*config.noise_px_range)
    missing = rng.uniform(0.0, config.missing_max)
    obs = {}
    for name, (rot, centre) in cameras.items():
        pc = (points - centre) @ rot.T
        xd, yd = _distort(pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2], k)
        px = np.stack([focal * xd + (w - 1) / 2, focal * yd + (h - 1) / 2], axis=1) + rng.normal(0, noise, (n_draw, 2))
        inside = (pc[:, 2] > 0) & (px[:, 0] >= -0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] <= h - 0.5)
        obs[name] = (px, inside & (rng.random(n_draw) >= missing))
    seen = np.sum([m for _, m in obs.values()], axis=0) >= 2
    keep = np.flatnonzero(seen)[:n]
    labels = rng.permutation(10 * len(keep) + 10)[:len(keep)]
    rows = [(f"b{labels[j]:05d}", name, float(px[p, 0]), float(px[p, 1]))
            for j, p in enumerate(keep) for name, (px, m) in obs.items() if m[p]]
    rows = [rows[i] for i in rng.permutation(len(rows))]
    true_points = points[keep]
    pair = ("F1A", "F1B") if rng.random() < 0.5 else ("F2B", "F2A")
    b_true = float(np.linalg.norm(cameras[pair[0]][1] - cameras[pair[1]][1]))
    truth = _truth(eye, true_points, semi, nodal, cameras, focal, noise, missing, k, index, seed)
    return Eye(index, truth, rows, (int(w), int(h)), float(focal), b_true, pair)


def _truth(eye, true_points, semi, nodal, cameras, focal, noise, missing, k, index, seed) -> dict:
    out = {"index": int(index), "seed": int(seed), **eye, "n_points": int(len(true_points))}
    if len(true_points) >= 4:
        centre, radius = fit_sphere(true_points)
        chord = _largest_chord(true_points)
        out.update(true_radius_mm=radius, true_center_mm=centre.tolist(), largest_chord_mm=chord,
                   true_curvature_deg=float(np.degrees(2 * np.arcsin(min(1.0, chord / (2 * radius))))))
    a, c = semi[0], semi[2]
    out.update(pole_radius_of_curvature_mm=float(a * a / c), nodal_to_centre_mm=float(-nodal[2]),
               focal_px=float(focal), noise_px=float(noise), missing_fraction=float(missing),
               distortion_brown_k1_k2_p1_p2=[float(x) for x in k],
               camera_centres_mm={n: cam[1].tolist() for n, cam in cameras.items()})
    return out


def write_cohort(out_dir, n_eyes: int, seed: int = 0, config: CohortConfig | None = None) -> list[Path]:
    """Write ``n_eyes`` sets ``eye_0000 ...`` and ``cohort.json`` under ``out_dir``; return the set folders.

    Refuses a folder that already holds a cohort (no silent mixing of two seeds).
    """
    from retinalib.io.files import format_rows, write_files

    config = config or CohortConfig()
    n_eyes = check.positive_int(n_eyes, "n_eyes")
    seed = check.non_negative_int(seed, "seed")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder")
    if (out / "cohort.json").exists():
        raise InputError(f"{out}: already holds a cohort (cohort.json); choose another folder")
    files, folders = {}, []
    for i in range(n_eyes):
        eye = make_eye(i, seed, config)
        folder = out / f"eye_{i:04d}"
        folders.append(folder)
        sidecar = {"image_size": list(eye.image_size), "focal_px": eye.focal_px, "baseline_mm": eye.baseline_mm,
                   "baseline_images": list(eye.baseline_images), "optics": "pinhole"}
        files[folder / "correspondences.csv"] = format_rows(["point_id", "image_id", "x", "y"], eye.rows)
        files[folder / "correspondences.json"] = json.dumps(sidecar, indent=2) + "\n"
        files[folder / "truth.json"] = json.dumps(eye.truth, indent=2) + "\n"
    files[out / "cohort.json"] = json.dumps({"kind": "retinalib synthetic cohort", "retinalib_version": __version__,
                                             "seed": int(seed), "n_eyes": n_eyes, "config": asdict(config)},
                                            indent=2) + "\n"
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    write_files(files)
    return folders


def read_truth(set_dir) -> dict:
    """Return a written set's ``truth.json``."""
    return json.loads((Path(set_dir) / "truth.json").read_text(encoding="utf-8"))


def with_truth(sets_dir, rows) -> list[dict]:
    """Join results-table rows with their sets' truth: one flat dict per row (``true_*`` and the eye's shape)."""
    out = []
    for row in rows:
        t = read_truth(Path(sets_dir) / row["set_id"])
        out.append({**row, "true_curvature_deg": t.get("true_curvature_deg"), "true_radius_mm": t.get("true_radius_mm"),
                    "axial_length_mm": t["axial_length_mm"], "shape": t["shape"], "noise_px": t["noise_px"],
                    "distorted": any(t["distortion_brown_k1_k2_p1_p2"])})
    return out


def agreement(estimated, true) -> dict:
    """Bland-Altman agreement of ``estimated`` with ``true``: bias, SD of the differences, 95 % limits.

    >>> agreement([1.0, 2.0, 3.0], [1.0, 1.0, 1.0])["bias"]
    1.0
    """
    d = np.asarray(estimated, float) - np.asarray(true, float)
    if d.size < 2:
        raise InputError(f"agreement needs at least 2 pairs, got {d.size}")
    sd = float(np.std(d, ddof=1))
    bias = float(np.mean(d))
    return {"n": int(d.size), "bias": bias, "sd": sd, "lower_limit": bias - 1.96 * sd, "upper_limit": bias + 1.96 * sd,
            "median_abs": float(np.median(np.abs(d)))}
