"""A synthetic stereo sequence with exact truth, after Koch's house scene (1995, fig. 5).

A house (a box with a gable roof) stands on a square turntable and turns about its vertical
axis by ``step_deg`` per frame in front of a rectified binocular rig (Koch: 230 mm baseline
at 1.3 m, 4 degrees per frame, 9 frames). Every face carries its own band-limited texture
(a raster of noise fixed on the face, in object coordinates), so it moves with the object and the images obey
brightness constancy exactly (no shading: the light turns with the object). One side wall
is texture-poor, as real walls are.

Conventions (OpenCV): camera x right, y down, z forward, pixels (x, y) with the origin at
the top-left pixel centre. The left camera is the world frame; the right camera sits at
``(baseline_mm, 0, 0)`` with the same orientation and intrinsics (a rectified pair, so the
disparity is ``d = f b / Z``). The object pose of frame k is ``X_cam = R_k X_obj + T_k``.

Rendering is exact ray casting of the polygons with ``supersample`` x ``supersample``
samples per pixel (box-filtered), so depth and images agree to the sampling.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numba import njit, prange

from retinalib import validation as check
from retinalib._version import __version__
from retinalib.errors import InputError


@dataclass(frozen=True)
class HouseConfig:
    """Scene, rig and sequence parameters (lengths in mm, angles in degrees)."""

    image_size_px: tuple[int, int] = (640, 480)
    focal_px: float = 800.0
    baseline_mm: float = 230.0
    distance_mm: float = 1300.0  # from the left camera to the turntable axis
    n_frames: int = 9
    step_deg: float = 4.0
    start_yaw_deg: float = 30.0
    house_size_mm: tuple[float, float, float] = (400.0, 300.0, 300.0)  # width (x), wall height (y), depth (z)
    roof_height_mm: float = 150.0
    ground_half_mm: float = 450.0
    background_grey: float = 0.0
    supersample: int = 2
    seed: int = 0

    def __post_init__(self):
        w, h = check.image_size(self.image_size_px, "image_size_px")
        object.__setattr__(self, "image_size_px", (w, h))
        for name in ("focal_px", "baseline_mm", "distance_mm", "roof_height_mm", "ground_half_mm"):
            check.positive_float(getattr(self, name), name)
        check.positive_int(self.n_frames, "n_frames")
        check.positive_int(self.supersample, "supersample")
        if min(self.house_size_mm) <= 0:
            raise InputError(f"house_size_mm must be positive, got {self.house_size_mm}")

    @property
    def principal_px(self) -> tuple[float, float]:
        w, h = self.image_size_px
        return ((w - 1) / 2.0, (h - 1) / 2.0)


@dataclass(frozen=True)
class Face:
    """A planar convex polygon of the object with its texture (object frame, mm)."""

    name: str
    vertices: np.ndarray  # (m, 3), counter-clockwise seen from outside
    texture_contrast: float = 0.35
    albedo: float = 0.55

    @property
    def normal(self) -> np.ndarray:
        v = self.vertices
        n = np.cross(v[1] - v[0], v[2] - v[0])
        return n / np.linalg.norm(n)

    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Two orthonormal in-plane axes (the texture's coordinates)."""
        u = self.vertices[1] - self.vertices[0]
        u = u / np.linalg.norm(u)
        return u, np.cross(self.normal, u)


def house_faces(config: HouseConfig) -> list[Face]:
    """Return the faces of the house and the turntable, in the object frame (y down, ground at +y)."""
    w, h, d = (s / 2.0 for s in config.house_size_mm)
    top, ridge, g = -h, -h - config.roof_height_mm, config.ground_half_mm

    def quad(*pts):
        return np.array(pts, float)

    faces = [
        Face("front", quad((-w, h, -d), (w, h, -d), (w, top, -d), (-w, top, -d))),
        Face("back", quad((w, h, d), (-w, h, d), (-w, top, d), (w, top, d))),
        Face("left", quad((-w, h, d), (-w, h, -d), (-w, top, -d), (-w, ridge, 0.0), (-w, top, d)),
             texture_contrast=0.03, albedo=0.7),  # texture-poor
        Face("right", quad((w, h, -d), (w, h, d), (w, top, d), (w, ridge, 0.0), (w, top, -d))),
        Face("roof_front", quad((-w, top, -d), (w, top, -d), (w, ridge, 0.0), (-w, ridge, 0.0)), albedo=0.4),
        Face("roof_back", quad((w, top, d), (-w, top, d), (-w, ridge, 0.0), (w, ridge, 0.0)), albedo=0.4),
        Face("ground", quad((-g, h, g), (g, h, g), (g, h, -g), (-g, h, -g)), albedo=0.45),
    ]
    return faces


TEXEL_MM = 0.5


def _texture_raster(face: Face, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited noise on the face (texels of TEXEL_MM), unit standard deviation; and its uv origin (mm).

    Three octaves (Gaussian-filtered white noise, sigma 2, 6 and 18 mm): features from a couple
    of pixels to a few centimetres at the rig's 1.6 mm per pixel.
    """
    import cv2

    u_ax, v_ax = face.axes()
    rel = face.vertices - face.vertices[0]
    uv = np.stack([rel @ u_ax, rel @ v_ax], axis=1)
    lo = uv.min(axis=0) - 4.0
    shape = tuple(int(np.ceil(v / TEXEL_MM)) + 1 for v in (uv.max(axis=0) - lo + 4.0)[::-1])  # rows (v), cols (u)
    tex = np.zeros(shape, np.float32)
    for sigma_mm, weight in ((2.0, 1.0), (6.0, 0.8), (18.0, 0.6)):
        noise = rng.standard_normal(shape).astype(np.float32)
        band = cv2.GaussianBlur(noise, (0, 0), sigma_mm / TEXEL_MM)
        tex += weight * band / band.std()
    return tex / tex.std(), lo


@dataclass
class HouseSequence:
    """The rendered sequence and its truth."""

    config: HouseConfig
    faces: list
    rotations: np.ndarray  # (n, 3, 3) object -> left camera
    translations_mm: np.ndarray  # (n, 3)
    left: list = field(repr=False, default_factory=list)  # float32 images in [0, 1]
    right: list = field(repr=False, default_factory=list)
    depth_mm: list = field(repr=False, default_factory=list)  # left-view Z, inf where no object
    face_index: list = field(repr=False, default_factory=list)  # left-view face id, -1 where none

    def relative_motion(self, k: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Return (R, t) with ``X_j = R X_k + t`` for points in left-camera coordinates of frames k and j."""
        r = self.rotations[j] @ self.rotations[k].T
        return r, self.translations_mm[j] - r @ self.translations_mm[k]

    def ray_depth_mm(self, k: int, points_cam_mm) -> np.ndarray:
        """True depth along the left-camera rays of frame ``k`` through points (n, 3) in its camera frame.

        The ray from the projection centre through each point is cast into the true scene; the
        depth (camera z) of the nearest hit is returned (inf where the ray meets nothing), so
        ``points[:, 2] - ray_depth_mm(...)`` is each point's depth error along its line of sight.
        """
        pts = np.asarray(points_cam_mm, float)
        dirs = pts / pts[:, 2:3]  # z = 1: the ray parameter is the depth
        t, fid, _ = _cast(self.faces, _face_frames(self.faces), None, self.rotations[k].T @ -self.translations_mm[k],
                          dirs @ self.rotations[k], shade=False)
        return np.where(fid >= 0, t, np.inf)

    def disparity_px(self, k: int) -> np.ndarray:
        """Exact left-view disparity ``f b / Z`` of frame ``k`` (inf where no object)."""
        return self.config.focal_px * self.config.baseline_mm / self.depth_mm[k]


def frame_poses(config: HouseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Object poses per frame: turning about the object's y axis, centred between the two cameras."""
    yaw = np.radians(config.start_yaw_deg + config.step_deg * np.arange(config.n_frames))
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((config.n_frames, 3, 3))
    rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = c, s, 1.0, -s, c
    tilt = np.radians(12.0)  # the rig looks slightly down onto the turntable
    tilt_r = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]])
    rot = tilt_r[None] @ rot
    centre = np.array([config.baseline_mm / 2.0, 0.0, config.distance_mm])
    return rot, np.repeat(centre[None], config.n_frames, axis=0)


def _face_frames(faces):
    """Per face, packed for the compiled caster: plane, in-plane axes, and polygon edges as 2-D half-planes."""
    m = max(len(f.vertices) for f in faces)
    planes = np.zeros((len(faces), 4, 3))  # normal, v0, u axis, v axis
    inward = np.zeros((len(faces), m, 2))
    offset = np.full((len(faces), m), -np.inf)  # unused edge slots always pass
    for i, face in enumerate(faces):
        u_ax, v_ax = face.axes()
        rel = face.vertices - face.vertices[0]
        poly = np.stack([rel @ u_ax, rel @ v_ax], axis=1)
        edges = np.roll(poly, -1, axis=0) - poly
        n_in = np.stack([-edges[:, 1], edges[:, 0]], axis=1)  # left normal of each counter-clockwise edge
        planes[i] = face.normal, face.vertices[0], u_ax, v_ax
        inward[i, :len(poly)], offset[i, :len(poly)] = n_in, np.sum(n_in * poly, axis=1)
    return planes, inward, offset


@njit(cache=True, parallel=True)
def _cast_kernel(origin, dirs, planes, inward, offset):  # pragma: no cover - compiled
    n, n_faces, n_edges = dirs.shape[0], planes.shape[0], inward.shape[1]
    best_t = np.full(n, np.inf)
    best_id = np.full(n, -1, np.int64)
    best_uv = np.zeros((n, 2))
    for r in prange(n):
        for i in range(n_faces):
            denom = dirs[r, 0] * planes[i, 0, 0] + dirs[r, 1] * planes[i, 0, 1] + dirs[r, 2] * planes[i, 0, 2]
            if denom == 0.0:
                continue
            num = 0.0
            for a in range(3):
                num += (planes[i, 1, a] - origin[a]) * planes[i, 0, a]
            t = num / denom
            if t <= 0.0 or t >= best_t[r]:
                continue
            u = 0.0
            v = 0.0
            for a in range(3):
                pa = origin[a] - planes[i, 1, a] + t * dirs[r, a]
                u += pa * planes[i, 2, a]
                v += pa * planes[i, 3, a]
            ok = True
            for e in range(n_edges):
                if u * inward[i, e, 0] + v * inward[i, e, 1] < offset[i, e]:
                    ok = False
                    break
            if ok:
                best_t[r], best_id[r] = t, i
                best_uv[r, 0], best_uv[r, 1] = u, v
    return best_t, best_id, best_uv


def _cast(faces, frames, textures, origin_obj, dirs_obj, shade: bool = True):
    """Nearest face hit per ray (object frame): (t, face id, intensity or None)."""
    import cv2

    best_t, best_id, best_uv = _cast_kernel(np.asarray(origin_obj, float), np.ascontiguousarray(dirs_obj), *frames)
    if not shade:
        return best_t, best_id, None
    value = np.zeros(len(dirs_obj))
    for i, face in enumerate(faces):
        idx = np.nonzero(best_id == i)[0]
        if len(idx):
            raster, lo = textures[i]
            texel = (best_uv[idx] - lo) / TEXEL_MM
            pad = -len(idx) % 1024  # remap wants maps under 32767 rows: fold the list into 1024 columns
            maps = np.pad(texel, ((0, pad), (0, 0))).astype(np.float32).reshape(-1, 1024, 2)
            tex = cv2.remap(raster, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR).ravel()[:len(idx)]
            value[idx] = face.albedo * (1.0 + face.texture_contrast * tex)
    return best_t, best_id, value


def render_view(config: HouseConfig, faces, textures, rotation, translation, camera_x_mm: float = 0.0):
    """Render one view: (image in [0, 1], depth Z mm of the pixel centre, face id of the pixel centre)."""
    w, h = config.image_size_px
    cx, cy = config.principal_px
    s = config.supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    cam = np.array([camera_x_mm, 0.0, 0.0])
    origin_obj = rotation.T @ (cam - translation)

    def rays(px, py):
        d_cam = np.stack([(px - cx) / config.focal_px, (py - cy) / config.focal_px, np.ones_like(px)], axis=-1)
        return d_cam.reshape(-1, 3) @ rotation  # camera -> object directions (rows times R)

    frames = _face_frames(faces)
    acc = np.zeros(w * h)
    for oy in offsets:
        for ox in offsets:
            t, fid, val = _cast(faces, frames, textures, origin_obj, rays(xx + ox, yy + oy))
            acc += np.where(fid >= 0, val, config.background_grey)
    image = (acc / (s * s)).reshape(h, w)
    t, fid, _ = _cast(faces, frames, textures, origin_obj, rays(xx, yy), shade=False)
    depth = np.where(fid >= 0, t, np.inf).reshape(h, w)  # camera z of a ray with d_z = 1 is t
    return np.clip(image, 0.0, 1.0).astype(np.float32), depth, fid.reshape(h, w)


def make_house_sequence(config: HouseConfig | None = None, right: bool = True) -> HouseSequence:
    """Render the whole sequence (left and right views, left depth and face ids) from ``config``.

    ``right=False`` skips the right views (``seq.right`` stays empty), e.g. for tracking alone.
    """
    config = HouseConfig() if config is None else config
    faces = house_faces(config)
    rng = np.random.default_rng(config.seed)
    textures = [_texture_raster(face, rng) for face in faces]
    rot, trans = frame_poses(config)
    seq = HouseSequence(config, faces, rot, trans)
    for k in range(config.n_frames):
        left, depth, fid = render_view(config, faces, textures, rot[k], trans[k])
        seq.left.append(left)
        if right:
            seq.right.append(render_view(config, faces, textures, rot[k], trans[k], camera_x_mm=config.baseline_mm)[0])
        seq.depth_mm.append(depth)
        seq.face_index.append(fid)
    return seq


def write_manifest_text(config: HouseConfig) -> str:
    """Return the JSON manifest from which :func:`read_manifest` regenerates the sequence exactly."""
    data = {"generator": "retinalib.synthetic.house", "retinalib_version": __version__, "config": asdict(config)}
    return json.dumps(data, indent=2) + "\n"


def write_manifest(config: HouseConfig, path) -> Path:
    """Write :func:`write_manifest_text` to ``path`` (atomically)."""
    from retinalib.io.files import atomic_write_text

    path = Path(path)
    atomic_write_text(path, write_manifest_text(config))
    return path


def house_rig(config: HouseConfig):
    """Return the rig of the sequence as a :class:`~retinalib.geometry.rig.RigCalibration` (mm, exact)."""
    from retinalib.geometry.rig import RigCalibration

    (cx, cy), f = config.principal_px, config.focal_px
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    return RigCalibration(tuple(config.image_size_px), k, np.zeros(5), k.copy(), np.zeros(5), np.eye(3),
                          np.array([-config.baseline_mm, 0.0, 0.0]), 0.0, 0.0, 0.0, np.zeros((6, 6)), 0,
                          length_unit="mm")


def read_manifest(path) -> HouseConfig:
    """Return the :class:`HouseConfig` of a manifest written by :func:`write_manifest`."""
    data = json.loads(Path(path).read_text())
    if data.get("generator") != "retinalib.synthetic.house":
        raise InputError(f"{path}: not a house-sequence manifest")
    cfg = dict(data["config"])
    cfg["image_size_px"] = tuple(cfg["image_size_px"])
    cfg["house_size_mm"] = tuple(cfg["house_size_mm"])
    return HouseConfig(**cfg)
