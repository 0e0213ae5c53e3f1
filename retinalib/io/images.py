"""Reading photographs: one pixel frame (EXIF orientation applied) and one value range for every command."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from retinalib.errors import RetinalibError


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
