"""Realistic fundus views with ground truth: a real fundus photograph mapped onto a model retina.

No public ETDRS image sets are available offline, so the four views (fields 1 and 2, each a
stereo pair) are rendered: ``skimage.data.retina()`` is wrapped onto the posterior part of
the eye (a sphere, or an Atchison-like ellipsoid, centre at the origin, posterior pole on
+z) by an azimuthal equidistant map about the pole, and each pixel of each view is traced
back through the lens distortion and the pinhole to the retina. On top: a circular
aperture, vignetting (cos^4 fall-off), a smooth uneven illumination and Gaussian sensor
noise, all drawn from an explicit generator. The exact 3-D surface, the camera poses and
the true image position of every surface point (:meth:`FundusEye.project`) are kept.

Geometry and camera placement are those of :mod:`retinalib.synthetic.scene`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from retinalib.errors import InputError
from retinalib.geometry.distortion import DistortionFrame, distort_pixels, opencv_from_kc, undistort_pixels
from retinalib.synthetic.scene import Camera, SceneConfig, etdrs_cameras

#: Half-angle (from the globe centre) covered by the fundus photograph when wrapped on the eye,
PHOTO_HALF_ANGLE_DEG = 27.5  # so that the fovea-disc angle of skimage.data.retina() is the anatomical ~17.8 deg


@dataclass(frozen=True)
class EyeModel:
    """Retina surface ``(x/a)^2 + (y/b)^2 + (z/c)^2 = 1`` (mm); a sphere when a = b = c."""

    semi_axes_mm: tuple[float, float, float] = (12.0, 12.0, 12.0)

    @classmethod
    def sphere(cls, radius_mm: float) -> "EyeModel":
        return cls((radius_mm, radius_mm, radius_mm))

    @classmethod
    def atchison(cls, radius_mm: float = 12.0, asphericity: float = 0.9) -> "EyeModel":
        """Return an oblate-in-depth ellipsoid (Atchison 2006-like): lateral axes R, axial axis ``asphericity`` R."""
        return cls((radius_mm, radius_mm, asphericity * radius_mm))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Return the far intersection (along +t) of rays with the surface, NaN where none (n, 3)."""
        s = 1.0 / np.asarray(self.semi_axes_mm)
        o, d = origins * s, directions * s
        a = np.sum(d * d, axis=-1)
        b = 2.0 * np.sum(o * d, axis=-1)
        c = np.sum(o * o, axis=-1) - 1.0
        disc = b * b - 4 * a * c
        t = (-b + np.sqrt(np.where(disc >= 0, disc, np.nan))) / (2 * a)
        return origins + t[..., None] * directions


@dataclass
class FundusEye:
    """One rendered eye: surface, cameras, distortion, and how the photograph is wrapped on it."""

    eye: EyeModel
    cameras: list[Camera]
    config: SceneConfig
    texture: np.ndarray = field(repr=False)  # RGB float32 photograph

    @property
    def frame(self) -> DistortionFrame:
        return self.config.distortion_frame

    def texture_coords(self, points_mm: np.ndarray) -> np.ndarray:
        """Return the photograph pixel (x, y) of retina points: azimuthal equidistant about the pole."""
        p = np.asarray(points_mm, float) / np.asarray(self.eye.semi_axes_mm)  # on the unit sphere
        polar = np.arccos(np.clip(p[..., 2], -1, 1))
        azimuth = np.arctan2(p[..., 1], p[..., 0])
        h, w = self.texture.shape[:2]
        rho = polar / np.radians(PHOTO_HALF_ANGLE_DEG) * (min(h, w) / 2.0)
        return np.stack([(w - 1) / 2.0 + rho * np.cos(azimuth), (h - 1) / 2.0 + rho * np.sin(azimuth)], axis=-1)

    def project(self, view: int, points_mm: np.ndarray) -> np.ndarray:
        """Return the true (distorted) image positions of surface points in ``view`` (n, 2)."""
        ideal = self.cameras[view].project(np.asarray(points_mm, float))
        return distort_pixels(ideal, np.asarray(self.config.distortion_k), self.frame)

    def surface_points(self, view: int, pixels: np.ndarray) -> np.ndarray:
        """Return the retina point seen at (distorted) ``pixels`` (n, 2) of ``view``; NaN where none."""
        cam = self.cameras[view]
        ideal = undistort_pixels(np.asarray(pixels, float), np.asarray(self.config.distortion_k), self.frame)
        rays_cam = np.concatenate([(ideal - np.asarray(cam.principal_px)) / cam.focal_px,
                                   np.ones(ideal.shape[:-1] + (1,))], axis=-1)
        rays = rays_cam @ cam.rotation  # to the eye frame
        return self.eye.intersect(np.broadcast_to(cam.center_mm, rays.shape), rays)

    def render(self, view: int, rng: np.random.Generator, noise_grey: float = 2.0, vignetting: float = 0.35,
               illumination: float = 0.25, aperture: float = 0.48) -> np.ndarray:
        """Return the rendered RGB uint8 image of ``view`` with aperture, vignetting, illumination and noise."""
        w, h = self.config.image_size_px
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        pts = self.surface_points(view, np.stack([xx, yy], axis=-1).reshape(-1, 2))
        uv = self.texture_coords(pts).reshape(h, w, 2).astype(np.float32)
        uv[~np.isfinite(uv)] = -1.0
        img = cv2.remap(self.texture, uv[..., 0], uv[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        r = np.hypot(xx - (w - 1) / 2.0, yy - (h - 1) / 2.0) / max(w, h)
        gain = (1.0 - vignetting) + vignetting * np.cos(np.clip(r * np.pi / 2, 0, np.pi / 2)) ** 4
        angle = rng.uniform(0, 2 * np.pi)
        gain = gain * (1.0 + illumination * ((xx - w / 2) * np.cos(angle) + (yy - h / 2) * np.sin(angle)) / max(w, h))
        img = img * gain[..., None]
        img = img + rng.normal(0.0, noise_grey, img.shape)
        img[r > aperture] = 0.0
        return np.clip(img, 0, 255).astype(np.uint8)


def make_fundus_eye(eye: EyeModel, distortion_k=(0.0,) * 5, image_size=(1000, 1000), texture=None) -> FundusEye:
    """Return a :class:`FundusEye` with the nominal ETDRS views of ``SceneConfig`` for this eye."""
    a, b, c = eye.semi_axes_mm
    if min(a, b, c) <= 0:
        raise InputError(f"eye semi-axes must be positive, got {eye.semi_axes_mm}")
    config = SceneConfig(globe_radius_mm=c, image_size_px=tuple(image_size), distortion_k=tuple(distortion_k))
    if texture is None:
        from skimage.data import retina

        texture = retina()
    return FundusEye(eye, etdrs_cameras(config), config, np.asarray(texture, np.float32))


def six_eyes() -> list[tuple[str, EyeModel, tuple]]:
    """Return the six test eyes: radius 11-13 mm, sphere or Atchison-like ellipsoid, with or without distortion."""
    from retinalib.geometry.distortion import PAPER_DISTORTION_K

    none = (0.0,) * 5
    return [("sphere_11", EyeModel.sphere(11.0), none), ("sphere_12", EyeModel.sphere(12.0), PAPER_DISTORTION_K),
            ("sphere_13", EyeModel.sphere(13.0), none), ("atchison_11", EyeModel.atchison(11.0), PAPER_DISTORTION_K),
            ("atchison_12", EyeModel.atchison(12.0), none), ("atchison_13", EyeModel.atchison(13.0),
                                                             (-0.2, 0.0, 0.0, 0.0, 0.0))]


def texture_to_surface(fundus: FundusEye, texture_px: np.ndarray) -> np.ndarray:
    """Return the retina points (n, 3) that the photograph pixels (x, y) are wrapped onto (inverse of texture_coords)."""
    h, w = fundus.texture.shape[:2]
    xy = np.asarray(texture_px, float) - [(w - 1) / 2.0, (h - 1) / 2.0]
    polar = np.hypot(xy[..., 0], xy[..., 1]) / (min(h, w) / 2.0) * np.radians(PHOTO_HALF_ANGLE_DEG)
    azimuth = np.arctan2(xy[..., 1], xy[..., 0])
    unit = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=-1)
    return unit * np.asarray(fundus.eye.semi_axes_mm)


def landmarks(texture: np.ndarray) -> dict:
    """Return photograph pixels (x, y) of the optic disc (brightest blob) and fovea (darkest central spot)."""
    grey = cv2.GaussianBlur(np.asarray(texture, np.float32).mean(axis=2), (0, 0), 25)
    h, w = grey.shape
    disc = np.unravel_index(np.argmax(grey), grey.shape)
    yy, xx = np.mgrid[0:h, 0:w]
    central = np.hypot(xx - w / 2, yy - h / 2) < 0.25 * min(h, w)
    fovea = np.unravel_index(np.argmin(np.where(central, grey, np.inf)), grey.shape)
    return {"disc": np.array([disc[1], disc[0]], float), "fovea": np.array([fovea[1], fovea[0]], float)}


def stereo_rig(fundus: FundusEye, left: int = 0, right: int = 1):
    """Return the exact :class:`~retinalib.geometry.rig.RigCalibration` of two rendered views.

    OpenCV orders distortion as (k1, k2, p1, p2, k3) = (kc1, kc2, kc4, kc5, kc3); the
    renderer's distortion is on coordinates normalised by the focal length, as OpenCV's.
    """
    from retinalib.geometry.rig import RigCalibration

    c0, c1 = fundus.cameras[left], fundus.cameras[right]
    k = np.array([[c0.focal_px, 0, c0.principal_px[0]], [0, c0.focal_px, c0.principal_px[1]], [0, 0, 1.0]])
    dist = opencv_from_kc(fundus.config.distortion_k)
    rot = c1.rotation @ c0.rotation.T
    trans = c1.rotation @ (c0.center_mm - c1.center_mm)
    return RigCalibration(tuple(fundus.config.image_size_px), k, dist, k.copy(), dist.copy(), rot, trans,
                          0.0, 0.0, 0.0, np.zeros((6, 6)), 0, length_unit="mm")


def true_rectified_disparity(fundus: FundusEye, rect, left: int = 0, right: int = 1) -> np.ndarray:
    """Return the exact disparity of every rectified left pixel of a rendered pair (NaN off the retina)."""
    w, h = fundus.config.image_size_px
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    p1 = rect.p_left
    # rectified left pixel -> ray in the rectified left frame -> original left camera frame -> eye frame
    rays_rect = np.stack([(xx - p1[0, 2]) / p1[0, 0], (yy - p1[1, 2]) / p1[1, 1], np.ones_like(xx)], axis=-1)
    rays_cam = rays_rect.reshape(-1, 3) @ rect.r_left  # R1 maps camera to rectified: inverse is R1^T
    cam = fundus.cameras[left]
    rays = rays_cam @ cam.rotation
    pts = fundus.eye.intersect(np.broadcast_to(cam.center_mm, rays.shape), rays)
    # the same point in the rectified right frame
    cr = fundus.cameras[right]
    pc = ((pts - cr.center_mm) @ cr.rotation.T) @ rect.r_right.T
    p2 = rect.p_right
    x_right = p2[0, 0] * pc[:, 0] / pc[:, 2] + p2[0, 2]
    return (xx.reshape(-1) - x_right).reshape(h, w)
