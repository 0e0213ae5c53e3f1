"""Rigid poses with named frames and units: the one pose type of the stereo and sequence half.

A :class:`Pose` maps points of its ``source`` frame into its ``target`` frame,
``X_target = R X_source + t`` (OpenCV's convention, ``R`` a rotation, ``t`` in ``length_unit``).
Frames are named in words (:func:`left_camera`, :func:`rectified_left_camera`), and
:meth:`Pose.then` refuses to chain poses whose frames do not meet, so a point can only be
moved into the frame its name says. Camera frames follow OpenCV: x right, y down, z forward.

Rectification is a rotation of each camera about its projection centre
(``X_rectified = R1 X_camera``), so a pose between rectified frames and the same pose between
the cameras themselves differ by a change of basis (:meth:`Pose.rebased`); outputs are always
written in the cameras' own frames.

>>> step = Pose(rotation_from_vector([0.0, np.radians(4.0), 0.0]), [10.0, 0.0, 0.0],
...             left_camera(0), left_camera(1), "mm")
>>> back = step.then(step.inverse())
>>> back.source, back.target, bool(np.allclose(back.apply([[1.0, 2.0, 3.0]]), [[1.0, 2.0, 3.0]]))
('left camera of frame 0', 'left camera of frame 0', True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retinalib.errors import InputError
from retinalib.geometry.rotation import is_rotation, rotation_from_vector  # noqa: F401 (doctest)

#: The axes every camera frame uses (said in every file that holds a pose, a cloud or a mesh).
CAMERA_AXES = "OpenCV camera axes: x right, y down, z forward"


def length_unit_name(unit: str | None) -> str:
    """The name outputs give a length unit: the unit itself, or "the rig's translation unit" when none is known."""
    return unit or "the rig's translation unit"


def left_camera(k: int) -> str:
    """Name of the (unrectified) left camera's frame of sequence frame ``k``."""
    return f"left camera of frame {int(k)}"


def rectified_left_camera(k: int) -> str:
    """Name of the rectified left camera's frame of sequence frame ``k`` (an internal frame)."""
    return f"rectified left camera of frame {int(k)}"


@dataclass(frozen=True)
class Pose:
    """``X_target = R X_source + t``: a rigid motion between two named frames, ``t`` in ``length_unit``."""

    rotation: np.ndarray
    translation: np.ndarray
    source: str
    target: str
    length_unit: str

    def __post_init__(self):
        r = np.array(self.rotation, float)
        t = np.array(self.translation, float).reshape(-1)
        if not is_rotation(r) or t.shape != (3,) or not np.isfinite(t).all():
            raise InputError(f"pose {self.source} -> {self.target}: rotation must be a 3 x 3 rotation matrix and "
                             "translation 3 finite numbers")
        r.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def identity(cls, frame: str, length_unit: str) -> "Pose":
        return cls(np.eye(3), np.zeros(3), frame, frame, length_unit)

    def apply(self, points) -> np.ndarray:
        """Move points (..., 3) of ``source`` into ``target``."""
        return np.asarray(points, float) @ self.rotation.T + self.translation

    def inverse(self) -> "Pose":
        return Pose(self.rotation.T, -self.rotation.T @ self.translation, self.target, self.source, self.length_unit)

    def then(self, other: "Pose") -> "Pose":
        """Return ``other`` after ``self`` (source of ``self`` to target of ``other``); the frames must meet."""
        if other.source != self.target or other.length_unit != self.length_unit:
            raise InputError(f"cannot chain {self.source} -> {self.target} ({self.length_unit}) with {other.source} -> "
                             f"{other.target} ({other.length_unit})")
        return Pose(other.rotation @ self.rotation, other.rotation @ self.translation + other.translation,
                    self.source, other.target, self.length_unit)

    def rebased(self, source_rotation, target_rotation, source: str, target: str) -> "Pose":
        """The same motion between frames rotated about their origins: ``X_new = S X_old`` at the source, ``T`` at the target.

        ``X_target' = T R S^T X_source' + T t``: e.g. a pose between rectified frames
        (``X_rect = R1 X_camera``) re-expressed between the cameras with ``S = T = R1^T``.
        """
        s, t = np.asarray(source_rotation, float), np.asarray(target_rotation, float)
        return Pose(t @ self.rotation @ s.T, t @ self.translation, source, target, self.length_unit)

    def as_dict(self) -> dict:
        """JSON-ready: the convention in words, the frames, the unit, R and t."""
        return {"convention": "X_target = R X_source + t", "source": self.source, "target": self.target,
                "axes": CAMERA_AXES, "length_unit": self.length_unit, "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist()}


def rebased_covariance(covariance, rotation) -> np.ndarray:
    """Covariance (6 x 6: rotation vector, translation) of a pose perturbation seen in a frame rotated by ``rotation``.

    A left perturbation ``(dw, dt)`` of ``X' = R X + t`` in one frame is ``(B dw, B dt)`` in a
    frame with ``X_new = B X_old``, so the covariance becomes ``diag(B, B) C diag(B, B)^T``.
    """
    b = np.zeros((6, 6))
    b[:3, :3] = b[3:, 3:] = np.asarray(rotation, float)
    return b @ np.asarray(covariance, float) @ b.T
