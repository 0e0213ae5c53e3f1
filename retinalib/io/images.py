"""Reading photographs: one pixel frame (EXIF orientation applied) and one value range for every command.

And the one grey conversion (:func:`to_grey`) the matcher, the calibration, the feature
detector, the evaluation and the commands share.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from retinalib.errors import InputError, RetinalibError


def read_image(path: str):
    """Return an image as RGB (or grey) uint8 or float, refusing what cannot be a photograph."""
    import cv2

    if not Path(path).is_file():
        raise RetinalibError(f"{path}: cannot read image (no such file)")
    from retinalib.io.files import quiet_native_stderr

    with quiet_native_stderr():
        # ANYDEPTH | ANYCOLOR: keeps 16-bit and grey images and, unlike IMREAD_UNCHANGED, applies the EXIF
        # orientation, as the calibration's reader does: one pixel frame for every command
        image = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if image is None:
        raise RetinalibError(f"{path}: cannot read image (corrupt or not an image)")
    if image.dtype == np.uint16:  # 16-bit photographs: keep the top 8 bits, as the matcher expects
        image = (image // 257).astype(np.uint8)
    if np.issubdtype(image.dtype, np.floating) and not np.isfinite(image).all():
        raise RetinalibError(f"{path}: image has NaN or infinite pixels")
    if np.issubdtype(image.dtype, np.floating) and image.size and image.min() >= 0.0 and image.max() <= 1.0:
        image = image * 255.0  # a float image in [0, 1] (TIFF): the commands work in grey levels 0-255
    if image.ndim == 3 and image.shape[2] in (3, 4):
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
    return image


def to_grey(image, name: str = "image", dtype=np.float32) -> np.ndarray:
    """Return ``image`` as a grey (H, W) array: grey kept, RGB or RGBA (alpha ignored) converted by OpenCV.

    The conversion is OpenCV's ``COLOR_RGB2GRAY`` (0.299 R + 0.587 G + 0.114 B). ``dtype`` is
    the depth it runs in and the result's: the image is cast to it first, so ``np.float32``
    keeps fractions of a grey level and ``np.uint8`` gives OpenCV's integer-rounded levels.
    ``None`` keeps the image's own depth where OpenCV converts in it (uint8, uint16, float32;
    a uint8 image then gives rounded levels) and converts any other depth in float32. A grey
    image is returned as given (``dtype=None``) or cast. Refused with ``InputError`` naming
    ``name``: an array that is neither (H, W) nor (H, W, 3 or 4).

    >>> rgb = np.array([[[255, 0, 0], [0, 255, 0]]], np.uint8)
    >>> to_grey(rgb).round(3)
    array([[ 76.245, 149.685]], dtype=float32)
    >>> to_grey(rgb, dtype=None)
    array([[ 76, 150]], dtype=uint8)
    """
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        return img if dtype is None else img.astype(dtype)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise InputError(f"{name}: expected a grey or RGB image, got shape {img.shape}")
    if dtype is None:
        depth = img.dtype if img.dtype in (np.uint8, np.uint16, np.float32) else np.float32
    else:
        depth = np.dtype(dtype)
    return cv2.cvtColor(img[..., :3].astype(depth, copy=False), cv2.COLOR_RGB2GRAY)
