"""A rendered chessboard set on disk: PNG pairs, a manifest with the truth and every file's SHA-256, regenerated on demand."""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from retinalib._version import __version__
from retinalib.errors import InputError
from retinalib.synthetic.chessboard import ChessboardRigConfig, ChessboardRigTruth, render_chessboard_rig

MANIFEST_KIND = "retinalib rendered chessboard rig"


#: folder of the committed manifest (the PNGs beside it are generated on demand and not committed)
DEFAULT_MANIFEST = Path(__file__).resolve().parents[2] / "data_synthetic" / "chessboard_rig" / "manifest.json"


def image_names(n: int) -> tuple[list[str], list[str]]:
    """File names ``left01.png``.. and ``right01.png``.. of ``n`` pairs."""
    return [f"left{i + 1:02d}.png" for i in range(n)], [f"right{i + 1:02d}.png" for i in range(n)]


def _encode_png(image: np.ndarray, name: str) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 grey image
        raise InputError(f"{name}: could not be encoded as PNG")
    return buf.tobytes()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _rendered_files(config: ChessboardRigConfig):
    lefts, rights, truth = render_chessboard_rig(config)
    names_l, names_r = image_names(len(lefts))
    files, hashes = {}, {}
    for name, img in zip([*names_l, *names_r], [*lefts, *rights], strict=True):
        data = _encode_png(img, name)
        files[name] = data
        hashes[name] = {"sha256": _sha256(data), "pixels_sha256": _sha256(np.ascontiguousarray(img).tobytes())}
    return files, hashes, truth, (names_l, names_r)


def _manifest(config, truth, hashes, names) -> dict:
    return {"kind": MANIFEST_KIND, "retinalib_version": __version__, "config": asdict(config),
            "truth": truth.to_dict(), "pairs": [list(p) for p in zip(*names, strict=True)], "files": hashes}


def write_chessboard_set(folder: str | os.PathLike, config: ChessboardRigConfig = ChessboardRigConfig()) -> Path:
    """Render ``config`` and write ``left01.png``.., ``right01.png``.. and ``manifest.json`` into ``folder``.

    The manifest holds the config, the true camera matrices, distortion, ``R``, ``T`` (mm),
    ``baseline_mm``, the board poses and each image's sha256 (of the PNG file and of its
    pixels). Files are written as one set (atomically). Returns the manifest's path.
    """
    from retinalib.io.files import write_outputs

    files, hashes, truth, names = _rendered_files(config)
    manifest = _manifest(config, truth, hashes, names)
    files["manifest.json"] = json.dumps(manifest, indent=2) + "\n"
    write_outputs(folder, files, earlier=_earlier_images(folder))
    return Path(folder) / "manifest.json"


def load_manifest(path: str | os.PathLike = DEFAULT_MANIFEST) -> tuple[ChessboardRigConfig, dict]:
    """Read a chessboard-set manifest; return its config and the whole manifest (a dict).

    Raises ``InputError`` naming the file (and the key) when it is unreadable or malformed.
    """
    path = Path(path)
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable chessboard-set manifest ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("kind") != MANIFEST_KIND:
        raise InputError(f"{path}: 'kind' is not {MANIFEST_KIND!r}")
    for key in ("config", "files", "pairs", "truth"):
        if key not in manifest:
            raise InputError(f"{path}: missing key {key!r}")
    try:
        config = ChessboardRigConfig.from_dict(manifest["config"], f"{path}: config")
    except TypeError as exc:
        raise InputError(f"{path}: config: {exc}") from None
    files = manifest["files"]
    if not isinstance(files, dict) or not all(isinstance(v, dict) and isinstance(v.get("sha256"), str)
                                              and isinstance(v.get("pixels_sha256"), str) for v in files.values()):
        raise InputError(f"{path}: 'files' must map each image name to its sha256 and pixels_sha256")
    if sorted(files) != sorted([*image_names(config.n_poses)[0], *image_names(config.n_poses)[1]]):
        raise InputError(f"{path}: 'files' does not list left01.png.. / right01.png.. for n_poses "
                         f"{config.n_poses}")
    return config, manifest


def generate_from_manifest(manifest_path: str | os.PathLike = DEFAULT_MANIFEST, folder: str | os.PathLike | None = None
                           ) -> tuple[list[Path], list[Path], ChessboardRigTruth]:
    """Render the set a manifest describes into ``folder`` and check it is byte-identical.

    Parameters
    ----------
    manifest_path : path
        A ``manifest.json`` written by :func:`write_chessboard_set` (default: the committed one,
        ``data_synthetic/chessboard_rig/manifest.json``).
    folder : path, optional
        Where to write the PNGs (and a copy of the manifest); default the manifest's folder.

    Returns
    -------
    lefts, rights : list of Path
        The written image files, in pair order.
    truth : ChessboardRigTruth
        The rendering's truth (``T`` in mm).

    Raises
    ------
    InputError
        The manifest is malformed, or a rendered image's sha256 (its pixels, or its PNG file)
        differs from the manifest's: the generator or the environment changed. Nothing is
        written then.
    """
    from retinalib.io.files import write_outputs

    manifest_path = Path(manifest_path)
    config, manifest = load_manifest(manifest_path)
    folder = manifest_path.parent if folder is None else Path(folder)
    files, hashes, truth, names = _rendered_files(config)
    for name, h in hashes.items():
        expected = manifest["files"][name]
        if h["pixels_sha256"] != expected["pixels_sha256"]:
            raise InputError(f"{manifest_path}: {name} renders with different pixels (sha256 {h['pixels_sha256'][:12]}"
                             f".. vs the manifest's {expected['pixels_sha256'][:12]}..): the generator changed")
        if h["sha256"] != expected["sha256"]:
            raise InputError(f"{manifest_path}: {name} has the manifest's pixels but a different PNG file (sha256 "
                             f"{h['sha256'][:12]}.. vs {expected['sha256'][:12]}..): the PNG encoder changed")
    if folder.resolve() != manifest_path.parent.resolve():
        files["manifest.json"] = manifest_path.read_text()
    write_outputs(folder, files, earlier=_earlier_images(folder))
    return [folder / n for n in names[0]], [folder / n for n in names[1]], truth


def _earlier_images(folder) -> list[str]:
    """Names of rendered pairs already in ``folder`` (an earlier, possibly larger, set: removed with the new one)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if re.fullmatch(r"(left|right)[0-9]{2}\.png", p.name))
