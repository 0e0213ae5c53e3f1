"""Synthetic ETDRS scenes: points on a partial sphere seen by four fundus views.

Geometry (millimetres, eye frame): the globe centre is the origin, the posterior pole
is at ``(0, 0, R)`` and the nominal camera sits at the eye's nodal point
``(0, 0, -nodal_offset_mm)`` looking along +z (x right, y down). ETDRS fields 1 and 2
are reached by rotating that camera about the globe centre by ``-/+field_rotation_deg``
about the vertical axis; each field is a stereo pair made by shifting the projection
centre laterally by ``-/+pupil_shift_mm`` and turning it back onto the field centre.
Views are ordered F1A, F1B, F2A, F2B.

The paper's fig. 5 set is a 90-degree cap of n = 300 points; with a 30-degree ETDRS
field most of such a cap lies outside the frames, which the paper's synthetic study
ignores. We keep every observation (factorization needs each point in each view) and
report the fraction inside the frames, so the difference stays visible.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from retinalib._version import __version__
from retinalib.errors import InputError
from retinalib.geometry.distortion import DistortionFrame, distort_pixels, nominal_focal_px

VIEW_NAMES = ("F1A", "F1B", "F2A", "F2B")
DISTORTION_NORMALISATIONS = ("focal", "half_width")


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of a synthetic ETDRS scene (all literal, so a manifest can store them)."""

    arc_deg: float = 90.0
    n_points: int = 300
    globe_radius_mm: float = 12.0
    nodal_offset_mm: float = 5.0
    field_rotation_deg: float = 8.0
    n_fields: int = 2  # ETDRS fields 1 and 2; more fields (evenly spaced) make larger benchmark scenes
    pose_jitter_deg: float = 0.0  # random deviation of each view from the nominal geometry (rotation)
    pose_jitter_mm: float = 0.0  # and of its projection centre, so a nominal start is not the truth
    pupil_shift_mm: float = 1.2
    field_of_view_deg: float = 30.0
    image_size_px: tuple[int, int] = (1000, 1000)
    noise_px: float = 0.0
    distortion_k: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    camera_model: str = "perspective"  # or "affine" (weak perspective, exact affine cameras)
    #: What the distortion's normalised coordinates are divided by: "focal" (the focal length in px,
    #: OpenCV's convention) or "half_width" (half the image width). The paper's k is strong under
    #: "half_width" and weak under "focal" when the field of view is narrow.
    distortion_normalisation: str = "focal"

    def __post_init__(self):
        import math

        for name in ("arc_deg", "globe_radius_mm", "nodal_offset_mm", "field_rotation_deg", "pose_jitter_deg",
                     "pose_jitter_mm", "pupil_shift_mm", "field_of_view_deg", "noise_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"{name} must be a finite number, got {value!r}")
        if not 0.0 < self.arc_deg < 180.0:
            raise InputError(f"arc_deg must be in (0, 180), got {self.arc_deg}")
        if not 0.0 < self.globe_radius_mm <= 100.0:
            raise InputError(f"globe_radius_mm must be in (0, 100] mm, got {self.globe_radius_mm}")
        if not 1.0 <= self.field_of_view_deg <= 150.0:
            raise InputError(f"field_of_view_deg must be between 1 and 150 degrees, got {self.field_of_view_deg}")
        if isinstance(self.n_points, bool) or not isinstance(self.n_points, int) or not 6 <= self.n_points <= 1_000_000:
            raise InputError(f"n_points must be a whole number between 6 and 1000000, got {self.n_points!r}")
        if self.camera_model not in ("perspective", "affine"):
            raise InputError(f"camera_model must be 'perspective' or 'affine', got {self.camera_model!r}")
        if self.distortion_normalisation not in DISTORTION_NORMALISATIONS:
            raise InputError(f"distortion_normalisation must be one of {', '.join(DISTORTION_NORMALISATIONS)}, "
                             f"got {self.distortion_normalisation!r}")
        if isinstance(self.n_fields, bool) or not isinstance(self.n_fields, int) or not 1 <= self.n_fields <= 100:
            raise InputError(f"n_fields must be a whole number between 1 and 100, got {self.n_fields!r}")
        if self.noise_px < 0:
            raise InputError(f"noise_px must be >= 0, got {self.noise_px}")
        if len(self.distortion_k) != 5:
            raise InputError("distortion_k must have five coefficients kc1..kc5")
        size = tuple(self.image_size_px)
        if len(size) != 2 or any(isinstance(v, bool) or int(v) != v or not 16 <= v <= 100_000 for v in size):
            raise InputError(f"image_size_px must be two whole numbers of pixels between 16 and 100000, got {size!r}")
        object.__setattr__(self, "image_size_px", tuple(int(v) for v in self.image_size_px))
        k = tuple(float(v) for v in self.distortion_k)
        if not all(math.isfinite(v) for v in k):
            raise InputError(f"distortion_k must be finite, got {k!r}")
        object.__setattr__(self, "distortion_k", k)
        self._check_distortion_plausible()

    def _check_distortion_plausible(self) -> None:
        """Refuse a distortion that moves a frame corner by more than 30 % of its distance from the centre."""
        w, h = self.image_size_px
        corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
        frame = self.distortion_frame
        with np.errstate(all="ignore"):
            moved = distort_pixels(corners, np.asarray(self.distortion_k), frame)
            shift = np.linalg.norm(moved - corners, axis=1) / np.linalg.norm(corners - frame.center_px, axis=1)
        if not np.isfinite(shift).all() or shift.max() > 0.3:
            raise InputError(f"distortion_k {list(self.distortion_k)} moves an image corner by "
                             f"{float(np.nanmax(shift)) if np.isfinite(shift).any() else float('inf'):.3g} of its "
                             "distance from the centre (at most 0.3 is plausible for a fundus camera)")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels implied by the field of view and image width."""
        return nominal_focal_px(self.image_size_px, self.field_of_view_deg)

    @property
    def distortion_scale_px(self) -> float:
        """The length in px that normalises the distortion's coordinates (see ``distortion_normalisation``)."""
        return self.focal_px if self.distortion_normalisation == "focal" else self.image_size_px[0] / 2.0

    @property
    def distortion_frame(self) -> DistortionFrame:
        """Distortion centre (the image centre) and normalisation (:attr:`distortion_scale_px`)."""
        return DistortionFrame.for_image(self.image_size_px, self.distortion_scale_px)


def distant_camera_config(**changes) -> SceneConfig:
    """Return the paper's own regime: a distant camera that sees the whole 90-degree cap in every view.

    The projection centre is 60 mm from the globe centre with a 20-degree field of view, so
    the cap's relative depth delta/Dz (eq. 7) is 4.2 %, inside the paper's 3-6 % for ETDRS,
    and every point lies in every frame; the views keep the ETDRS arrangement (two fields
    rotated -/+8 degrees about the globe centre, each a stereo pair). The distortion is
    normalised by half the image width: under the focal-length normalisation of a narrow
    view the paper's k would move pixels by only a few px.

    >>> config = distant_camera_config()
    >>> round(config.nodal_offset_mm), config.field_of_view_deg, config.distortion_normalisation
    (60, 20.0, 'half_width')
    >>> round(affine_validity_ratio(make_scene(config, 0).points_mm, make_scene(config, 0).cameras[0]), 3)
    0.042
    """
    values = {"arc_deg": 90.0, "nodal_offset_mm": 60.0, "field_of_view_deg": 20.0,
              "distortion_normalisation": "half_width", **changes}
    return SceneConfig(**values)


@dataclass
class Camera:
    """A pinhole view: world-to-camera rotation, projection centre (mm), focal length and centre (px)."""

    rotation: np.ndarray
    center_mm: np.ndarray
    focal_px: float
    principal_px: tuple[float, float]

    def to_camera(self, points_mm: np.ndarray) -> np.ndarray:
        """Return the points (n, 3) in this camera's frame."""
        return (points_mm - self.center_mm) @ self.rotation.T

    def project(self, points_mm: np.ndarray, model: str = "perspective") -> np.ndarray:
        """Project world points (n, 3) to pixels (n, 2), perspective or weak perspective."""
        pc = self.to_camera(points_mm)
        depth = pc[:, 2:3] if model == "perspective" else np.full((len(pc), 1), pc[:, 2].mean())
        return self.focal_px * pc[:, :2] / depth + np.asarray(self.principal_px)


@dataclass
class Scene:
    """Ground truth and observations of one synthetic set."""

    config: SceneConfig
    seed: int
    points_mm: np.ndarray  # (n, 3) true retina points
    cameras: list[Camera]
    observations_px: np.ndarray  # (v, n, 2) observed (distorted, noisy) image points
    ideal_px: np.ndarray = field(repr=False)  # (v, n, 2) before distortion and noise

    @property
    def n_views(self) -> int:
        return len(self.cameras)

    @property
    def true_center_mm(self) -> np.ndarray:
        return np.zeros(3)

    @property
    def true_radius_mm(self) -> float:
        return self.config.globe_radius_mm

    def fraction_in_frame(self) -> float:
        """Fraction of observations whose ideal image position lies inside the image."""
        w, h = self.config.image_size_px
        x, y = self.ideal_px[..., 0], self.ideal_px[..., 1]
        inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
        return float(inside.mean())


def _rot_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _look_at(center: np.ndarray, target: np.ndarray, down_hint: np.ndarray) -> np.ndarray:
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(down_hint, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def etdrs_cameras(config: SceneConfig) -> list[Camera]:
    """Return the four ETDRS views F1A, F1B, F2A, F2B of ``config``."""
    radius, nodal = config.globe_radius_mm, config.nodal_offset_mm
    w, h = config.image_size_px
    principal = ((w - 1) / 2.0, (h - 1) / 2.0)
    cameras = []
    field_angles = np.linspace(-1.0, 1.0, config.n_fields) if config.n_fields > 1 else np.zeros(1)
    for field_sign in field_angles:
        field_rot = _rot_y(np.radians(field_sign * config.field_rotation_deg))
        nominal_center = field_rot @ np.array([0.0, 0.0, -nodal])
        field_target = field_rot @ np.array([0.0, 0.0, radius])  # where the field's axis meets the retina
        lateral = field_rot @ np.array([1.0, 0.0, 0.0])
        for stereo_sign in (-1.0, 1.0):
            center = nominal_center + stereo_sign * config.pupil_shift_mm * lateral
            # y points down in the image and eye frames alike; the hint is the world's "down".
            rotation = _look_at(center, field_target, down_hint=np.array([0.0, 1.0, 0.0]))
            cameras.append(Camera(rotation, center, config.focal_px, principal))
    return cameras


def sample_cap(n_points: int, radius_mm: float, arc_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Return ``n_points`` uniform on the spherical cap of full angle ``arc_deg`` around +z.

    >>> p = sample_cap(50, 12.0, 60.0, np.random.default_rng(0))
    >>> bool(np.allclose(np.linalg.norm(p, axis=1), 12.0)), bool(p[:, 2].min() >= 12 * np.cos(np.pi / 6) - 1e-9)
    (True, True)
    """
    cos_min = np.cos(np.radians(arc_deg) / 2.0)
    cos_phi = rng.uniform(cos_min, 1.0, n_points)  # uniform area on a cap
    azimuth = rng.uniform(0.0, 2.0 * np.pi, n_points)
    sin_phi = np.sqrt(1.0 - cos_phi**2)
    return radius_mm * np.stack([sin_phi * np.cos(azimuth), sin_phi * np.sin(azimuth), cos_phi], axis=1)


def make_scene(config: SceneConfig, seed: int) -> Scene:
    """Return a synthetic ETDRS scene drawn with ``np.random.default_rng(seed)``.

    >>> s = make_scene(SceneConfig(n_points=20), seed=1)
    >>> s.observations_px.shape
    (4, 20, 2)
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a whole number >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    points = sample_cap(config.n_points, config.globe_radius_mm, config.arc_deg, rng)
    cameras = etdrs_cameras(config)
    if config.pose_jitter_deg > 0 or config.pose_jitter_mm > 0:
        from scipy.spatial.transform import Rotation

        for cam in cameras:
            turn = Rotation.from_rotvec(np.radians(config.pose_jitter_deg) * rng.normal(size=3)).as_matrix()
            cam.rotation = turn @ cam.rotation
            cam.center_mm = cam.center_mm + config.pose_jitter_mm * rng.normal(size=3)
    ideal = np.stack([cam.project(points, config.camera_model) for cam in cameras])
    observed = distort_pixels(ideal, np.asarray(config.distortion_k), config.distortion_frame)
    if config.noise_px > 0:
        observed = observed + rng.normal(0.0, config.noise_px, observed.shape)
    return Scene(config, int(seed), points, cameras, observed, ideal)


def affine_validity_ratio(points_mm: np.ndarray, camera: Camera) -> float:
    """Return delta / Dz of eq. 7 over every point of the cap, in frame or not, in ``camera``.

    Dz is the depth of the reference plane (the points' mean depth) and delta the largest
    distance of a point from it. The affine camera is justified when this is small (3-6 % for
    ETDRS per the paper). (The depth range over the mean depth, used before, is about twice
    this: it counts both sides of the plane.)
    """
    depth = camera.to_camera(points_mm)[:, 2]
    reference = float(depth.mean())
    return float(np.abs(depth - reference).max() / reference)


def field_relative_depth(scene: Scene, view: int) -> float:
    """Return delta / Dz of eq. 7 as the paper measures it: one field, the points that view sees.

    Dz is the depth of the reference plane (the mean depth, in ``view``'s camera, of the points
    inside its frame) and delta the largest distance of those points from that plane. The
    cap-wide :func:`affine_validity_ratio` instead takes every point of the cap, in frame or
    not, so it is larger where the cap overflows the frame (0.16-0.24 against 0.06 for the
    90-degree cap seen from the nodal point).

    >>> round(field_relative_depth(make_scene(SceneConfig(arc_deg=40.0), 0), 0), 3)
    0.033
    """
    w, h = scene.config.image_size_px
    obs = scene.observations_px[view]
    inside = (obs[:, 0] >= -0.5) & (obs[:, 0] <= w - 0.5) & (obs[:, 1] >= -0.5) & (obs[:, 1] <= h - 0.5)
    if inside.sum() < 3:
        raise InputError(f"view {view} sees {int(inside.sum())} of the points: too few for a relative depth")
    depth = scene.cameras[view].to_camera(scene.points_mm[inside])[:, 2]
    reference = float(depth.mean())
    return float(np.abs(depth - reference).max() / reference)


# ---------------------------------------------------------------- save / load


def observations_to_rows(observations_px: np.ndarray) -> list[tuple[int, int, float, float]]:
    """Return correspondence rows ``(point_id, image_id, x, y)`` of observations (v, n, 2); NaN ones are left out."""
    v, n, _ = observations_px.shape
    return [
        (j, i, float(observations_px[i, j, 0]), float(observations_px[i, j, 1]))
        for j in range(n)
        for i in range(v)
        if np.isfinite(observations_px[i, j]).all()
    ]


def in_frame_observations(scene: Scene) -> np.ndarray:
    """Return the observations a real camera would record: NaN outside the image, and for points seen in < 2 views.

    Points keep their ids (columns); the persp methods accept such incomplete tracks.
    """
    w, h = scene.config.image_size_px
    obs = scene.observations_px.copy()
    inside = ((obs[..., 0] >= -0.5) & (obs[..., 0] <= w - 0.5) & (obs[..., 1] >= -0.5) & (obs[..., 1] <= h - 0.5))
    inside &= (inside.sum(axis=0) >= 2)[None, :]
    obs[~inside] = np.nan
    return obs


SCENE_FILES = ("correspondences.csv", "correspondences.json", "truth_points.csv", "manifest.json")


def save_scene(scene: Scene, directory: str | os.PathLike, in_frame_only: bool = False, overwrite: bool = True) -> Path:
    """Write ``correspondences.csv`` (+ its ``.json`` sidecar), ``truth_points.csv`` and ``manifest.json``.

    The four files are written as one set (atomically); the manifest holds every parameter,
    the seed and the retinalib version, so :func:`load_scene` can regenerate the set exactly.
    The sidecar holds the image size and the focal length in pixels, which ``retinalib curvature``
    reads. With ``in_frame_only`` only the observations inside the images are written (see
    :func:`in_frame_observations`), as a real camera would record them.
    """
    from retinalib.io.files import check_output_folder, format_rows, write_outputs

    check_output_folder(directory, SCENE_FILES, overwrite=overwrite)
    obs = in_frame_observations(scene) if in_frame_only else scene.observations_px
    corr = format_rows(["point_id", "image_id", "x", "y"], observations_to_rows(obs))
    truth = format_rows(["X", "Y", "Z"], [tuple(p) for p in scene.points_mm])
    manifest = {
        "kind": "retinalib synthetic ETDRS scene",
        "retinalib_version": __version__,
        "seed": scene.seed,
        "config": asdict(scene.config),
        "image_size": list(scene.config.image_size_px),
        "focal_px": scene.config.focal_px,
        "view_names": list(VIEW_NAMES) if scene.n_views == 4 else [f"V{i}" for i in range(scene.n_views)],
        "true_radius_mm": scene.true_radius_mm,
        "true_center_mm": scene.true_center_mm.tolist(),
        "fraction_in_frame": scene.fraction_in_frame(),
        "in_frame_only": bool(in_frame_only),
        "cameras": [
            {"rotation": c.rotation.tolist(), "center_mm": c.center_mm.tolist(), "focal_px": c.focal_px}
            for c in scene.cameras
        ],
    }
    sidecar = {"image_size": list(scene.config.image_size_px), "focal_px": scene.config.focal_px,
               "optics": "pinhole"}  # pinhole cameras: no eye's optics to name
    write_outputs(directory, {"correspondences.csv": corr, "correspondences.json": json.dumps(sidecar) + "\n",
                              "truth_points.csv": truth, "manifest.json": json.dumps(manifest, indent=2) + "\n"})
    return Path(directory)


def load_scene(directory: str | os.PathLike, check: bool = True) -> Scene:
    """Regenerate the scene described by ``directory/manifest.json``.

    With ``check`` the stored correspondences must equal the regenerated ones (to 1e-9 px),
    which catches edited files and a change of generator between versions.
    """
    path = Path(directory) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
        config = SceneConfig(**{**manifest["config"], "image_size_px": tuple(manifest["config"]["image_size_px"])})
        seed = int(manifest["seed"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a readable retinalib scene manifest ({exc})") from None
    scene = make_scene(config, seed)
    if check:
        from retinalib.io.correspondences import read_correspondences

        table = read_correspondences(Path(directory) / "correspondences.csv")
        expected = in_frame_observations(scene) if manifest.get("in_frame_only") else scene.observations_px
        seen = np.isfinite(expected)
        stored = np.full_like(expected, np.nan)  # the CSV's ids are the scene's view and point indices
        try:
            rows = [int(i) for i in table.image_ids]
            cols = [int(j) for j in table.point_ids]
            stored[np.ix_(rows, cols)] = table.observations_px
        except (ValueError, IndexError):
            stored = None
        if stored is None or not np.array_equal(np.isfinite(stored), seen) or not np.allclose(
            stored[seen], expected[seen], atol=1e-9, rtol=0):
            raise InputError(
                f"{Path(directory) / 'correspondences.csv'}: does not match the set regenerated from the "
                f"manifest (seed {seed}, retinalib {manifest.get('retinalib_version')})"
            )
    return scene


def truth_rows(scene: Scene) -> list[tuple]:
    """Return rows of the ground-truth points (for tables)."""
    return [tuple(p) for p in scene.points_mm]
