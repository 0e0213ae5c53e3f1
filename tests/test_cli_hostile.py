"""Hostile command-line inputs: every bad input exits 2 with one line on stderr and writes nothing.

Each case runs ``python -m retinalib.cli`` as a subprocess (so what C libraries print on
stderr is seen too) in a fresh folder, with ``RETINALIB_DEBUG`` unset, a 4 GiB address-space
limit and a 60 s timeout. The contract checked for every case:

1. exit code 2;
2. stderr is exactly one line, starting ``retinalib: error:``, and it names the offending
   option or file (a regular expression chosen per case);
3. the folder's full recursive listing (hidden files included, with each file's content hash
   and mode, and each link's target) is the same before and after the run: nothing is created
   or left behind, and an existing output folder or file is unchanged.

Cases marked ``unsure`` are ones whose expected behaviour is a judgement call (the reason is
given next to them). Separate tests show that the harness can pass (good inputs), that
outputs get the umask's mode, and that a planted symlink is not written through.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import resource
import stat
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.slow  # some 90 command lines run as processes (about 2 min): left out by -m "not slow"

MEMORY_LIMIT_BYTES = 4 << 30
TIMEOUT_S = 60
ERROR_PREFIX = "retinalib: error:"
#: In a case's argv: "--overwrite" where the subcommand has that option (replacing an earlier run's files is
#: then allowed, so a case that plants something at an output name tests the planted thing, not the refusal).
OVERWRITE = "@OVERWRITE"


# ---------------------------------------------------------------- running and snapshots


def _env() -> dict:
    env = dict(os.environ)
    env.pop("RETINALIB_DEBUG", None)
    # stage messages appear after 2 s of work: on a loaded machine a slow failure would print one before its
    # error line, so the contract "one line" is checked without them
    env["RETINALIB_PROGRESS_DELAY_S"] = "1e6"
    return env


def _preexec(umask: int | None = None):
    def limit():
        soft, hard = resource.getrlimit(resource.RLIMIT_AS)
        cap = MEMORY_LIMIT_BYTES if hard == resource.RLIM_INFINITY else min(MEMORY_LIMIT_BYTES, hard)
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
        if umask is not None:
            os.umask(umask)

    return limit


def run_cli(args, cwd, umask=None, timeout=TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "retinalib.cli", *map(str, args)], cwd=cwd, env=_env(),
                          preexec_fn=_preexec(umask), capture_output=True, encoding="utf-8", errors="replace",
                          timeout=timeout, stdin=subprocess.DEVNULL)


@functools.lru_cache(maxsize=None)
def has_overwrite_option(command: str) -> bool:
    proc = run_cli([command, "--help"], tempfile.gettempdir())
    return "--overwrite" in proc.stdout


def resolve(argv) -> list[str]:
    command = argv[0]
    return [a for a in argv if a != OVERWRITE] + (
        ["--overwrite"] if OVERWRITE in argv and has_overwrite_option(command) else [])


def snapshot(root: Path) -> dict:
    """Every entry under ``root`` (hidden ones included, links not followed) with its type, mode and content hash."""
    entries = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in dirnames + filenames:
            path = Path(dirpath, name)
            rel = str(path.relative_to(root))
            st = os.lstat(path)
            if stat.S_ISLNK(st.st_mode):
                entries[rel] = ("link", os.readlink(path))
            elif stat.S_ISDIR(st.st_mode):
                entries[rel] = ("dir", oct(stat.S_IMODE(st.st_mode)))
            elif stat.S_ISREG(st.st_mode):
                entries[rel] = ("file", oct(stat.S_IMODE(st.st_mode)), hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                entries[rel] = ("other", oct(st.st_mode))
    return entries


def _diff(before: dict, after: dict) -> list[str]:
    out = [f"created {k}" for k in sorted(after.keys() - before.keys())]
    out += [f"removed {k}" for k in sorted(before.keys() - after.keys())]
    out += [f"changed {k}" for k in sorted(before.keys() & after.keys()) if before[k] != after[k]]
    return out


def contract_problems(proc: subprocess.CompletedProcess | None, needle: str, before: dict, after: dict) -> list[str]:
    """Return how a run broke the bad-input contract (empty when it met it)."""
    if proc is None:
        return [f"timed out after {TIMEOUT_S} s"] + _diff(before, after)
    problems = []
    err = proc.stderr
    if proc.returncode != 2:
        problems.append(f"exit code {proc.returncode}, expected 2")
    lines = err.splitlines()
    if len(lines) != 1 or not err.endswith("\n"):
        problems.append(f"stderr has {len(lines)} line(s), expected exactly one")
    if not err.startswith(ERROR_PREFIX):
        problems.append(f"stderr does not start with {ERROR_PREFIX!r}")
    first = lines[0] if lines else ""
    error_lines = [ln for ln in lines if ln.startswith(ERROR_PREFIX)]
    named = error_lines[0] if error_lines else first
    if not re.search(needle, named):
        problems.append(f"the error line does not name {needle!r}")
    problems += _diff(before, after)
    return problems


def _report(proc, problems) -> str:
    if proc is None:
        return "; ".join(problems)
    return f"rc={proc.returncode} stderr={proc.stderr[:200]!r} problems: {'; '.join(problems)}"


# ---------------------------------------------------------------- generated data (once per module)


def _png(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def _texture(rng, shape, blur=1.5) -> np.ndarray:
    t = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape).astype(np.float32), (0, 0), blur)
    return ((t - t.min()) / (np.ptp(t) + 1e-12) * 255.0).astype(np.uint8)


def _chessboard() -> np.ndarray:
    """White background, 10 x 7 squares of 30 px (9 x 6 inner corners), 40 px margin."""
    sq, cols, rows, margin = 30, 10, 7, 40
    board = np.full((rows * sq + 2 * margin, cols * sq + 2 * margin), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                board[margin + r * sq:margin + (r + 1) * sq, margin + c * sq:margin + (c + 1) * sq] = 0
    return board


BOARD_JITTER = [  # corner offsets (px) of each view's homography
    [(0, 0), (0, 0), (0, 0), (0, 0)],
    [(20, 10), (-15, 5), (-5, -20), (10, -5)],
    [(-10, 25), (5, -10), (20, 15), (-20, 5)],
    [(30, 0), (0, 30), (-30, 0), (0, -30)],
    [(5, -20), (25, 10), (-10, 25), (-25, -15)],
    [(-25, -5), (10, 20), (15, -25), (5, 10)],
]


def _board_views() -> list[np.ndarray]:
    board = _chessboard()
    h, w = board.shape
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    views = []
    for jitter in BOARD_JITTER:
        dst = src + np.float32(jitter) + 30
        hom = cv2.getPerspectiveTransform(src, dst)
        views.append(cv2.warpPerspective(board, hom, (w + 60, h + 60), borderValue=255))
    return views


def _pfm(array: np.ndarray, kind: str = "Pf") -> bytes:
    h, w = array.shape[:2]
    return f"{kind}\n{w} {h}\n-1.0\n".encode("ascii") + np.ascontiguousarray(array[::-1]).astype("<f4").tobytes()


def _npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=allow_pickle)
    return buf.getvalue()


STEREO_H, STEREO_W, STEREO_D = 48, 80, 5


def _rig(**changes) -> dict:
    w, h = STEREO_W, STEREO_H
    k = [[100.0, 0.0, w / 2], [0.0, 100.0, h / 2], [0.0, 0.0, 1.0]]
    rig = {"image_size": [w, h], "camera_matrix_left": k, "dist_left": [0.0] * 5, "camera_matrix_right": k,
           "dist_right": [0.0] * 5, "rotation": np.eye(3).tolist(), "translation": [-10.0, 0.0, 0.0],
           "rms_left_px": 0.1, "rms_right_px": 0.1, "rms_stereo_px": 0.1,
           "pose_covariance": (np.eye(6) * 1e-6).tolist(), "pose_sigma": [1e-3] * 6, "n_views": 3}
    rig.update(changes)
    return rig


@pytest.fixture(scope="module")
def A():
    """Input data shared by the cases (bytes and rows; each case writes what it needs into its own folder)."""
    from retinalib.synthetic.scene import SceneConfig, make_scene, observations_to_rows

    scene = make_scene(SceneConfig(n_points=20, arc_deg=40.0, field_of_view_deg=60.0), seed=0)
    rows = [[str(p), str(i), repr(x), repr(y)] for p, i, x, y in observations_to_rows(scene.observations_px)]
    w, h = scene.config.image_size_px
    assert (w, h) == (1000, 1000)
    assert all(-0.5 <= float(r[2]) <= w - 0.5 and -0.5 <= float(r[3]) <= h - 0.5 for r in rows)

    rng = np.random.default_rng(7)
    files: dict[str, bytes] = {}
    wide = _texture(rng, (STEREO_H, STEREO_W + STEREO_D))
    files["l.png"] = _png(wide[:, :STEREO_W])  # left x sees right x - d: a fronto-parallel plane at d = 5
    files["r.png"] = _png(wide[:, STEREO_D:])
    files["rsmall.png"] = _png(_texture(rng, (STEREO_H, 60)))
    files["l8.png"] = _png(_texture(rng, (8, 8), blur=0.7))
    files["r8.png"] = _png(_texture(rng, (8, 8), blur=0.7))
    nan_image = _texture(rng, (STEREO_H, STEREO_W)).astype(np.float32)
    nan_image[10, 10] = np.nan
    files["nan.tiff"] = _png(nan_image, ".tiff")
    for i in range(4):
        files[f"i{i}.png"] = _png(cv2.cvtColor(_texture(rng, (64, 64)), cv2.COLOR_GRAY2BGR))
        files[f"t{i}.png"] = _png(np.full((1, 1, 3), 30 * i + 100, np.uint8))
    files["big.png"] = _png(cv2.cvtColor(_texture(rng, (64, 80)), cv2.COLOR_GRAY2BGR))
    views = _board_views()
    for i, v in enumerate(views):
        files[f"v{i}.png"] = _png(v)
        files[f"v16_{i}.png"] = _png(v.astype(np.uint16) * 257)
    files["v2big.png"] = _png(cv2.resize(views[2], None, fx=1.25, fy=1.25))
    for i in (3, 4, 5):
        files[f"v{i}big.png"] = _png(cv2.resize(views[i], None, fx=1.25, fy=1.25))
    files["blank.png"] = _png(np.full_like(views[0], 255))
    # a rendered rig (4 pairs, coarse supersampling: ~1 s) for the good calibrate-rig case; the homography views
    # above are no rig (each is its own warp), and calibrate-rig refuses them
    from retinalib.synthetic.chessboard import ChessboardRigConfig, render_chessboard_rig

    for i, (cl, cr) in enumerate(zip(*render_chessboard_rig(ChessboardRigConfig(n_poses=4, supersampling=2))[:2])):
        files[f"cl{i}.png"], files[f"cr{i}.png"] = _png(cl), _png(cr)
    files["fake.png"] = b"this is a text file, not a PNG\n"
    files["empty.png"] = b""
    gt = np.full((STEREO_H, STEREO_W), float(STEREO_D), np.float32)
    files["d.pfm"] = _pfm(gt + 0.1)
    files["gt.npy"] = _npy(gt)
    files["gt.pfm"] = _pfm(gt)
    return SimpleNamespace(rows=rows, focal=repr(float(scene.config.focal_px)), files=files, image_size=(w, h))


def put(d: Path, name: str, data: str | bytes = "") -> Path:
    path = d / name
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        path.write_text(data, encoding="utf-8")
    else:
        path.write_bytes(data)
    return path


def put_files(d: Path, A, *names: str) -> None:
    for name in names:
        put(d, name, A.files[name])


def old_output_folder(d: Path, name: str = "out") -> None:
    """An existing output folder (holding no file a command writes) whose content must survive a refused run."""
    put(d, f"{name}/notes.txt", "keep me\n")
    put(d, f"{name}/.hidden/inner.txt", "keep me too\n")


def regular_file(d: Path, name: str = "afile") -> None:
    put(d, name, "a regular file\n")


# ---------------------------------------------------------------- case builders


@dataclass(frozen=True)
class Case:
    id: str
    build: Callable  # (folder, assets) -> argv after "retinalib"
    needle: str  # regular expression the error line must match (names the option or file)
    unsure: str = ""  # why the expected behaviour is a judgement call, if it is


def _csv_text(rows, header=True) -> str:
    lines = (["point_id,image_id,x,y"] if header else []) + [",".join(r) for r in rows]
    return "\n".join(lines) + "\n"


SIDECAR = json.dumps({"image_size": [1000, 1000]}) + "\n"


def curvature(*extra, rows=None, csv=None, sidecar=SIDECAR, focal=True, out="out", setup=None, corr="corr.csv"):
    """``curvature corr.csv [--focal-px F] --out out EXTRA``; ``rows`` edits the good rows, ``csv`` replaces them."""

    def build(d, A):
        if csv is not None:
            data = csv(A) if callable(csv) else csv
            if data is not None:
                put(d, "corr.csv", data)
        else:
            put(d, "corr.csv", _csv_text(rows(A.rows) if rows else A.rows))
        if sidecar is not None:
            put(d, "corr.json", sidecar)
        if setup:
            setup(d, A)
        return ["curvature", corr, *(["--focal-px", A.focal] if focal else []), "--out", out, *extra]

    return build


def edit(row: int, col: int, value: str):
    """Rows with data row ``row`` (CSV line row + 2), column ``col`` (0 point_id .. 3 y) set to ``value``."""

    def f(rows):
        rows = [list(r) for r in rows]
        rows[row][col] = value
        return rows

    return f


def curvature_images(*images, extra=(), out="out", setup=None, files=()):
    images = images or ("i0.png", "i1.png", "i2.png", "i3.png")

    def build(d, A):
        put_files(d, A, *[n for n in dict.fromkeys(images + tuple(files)) if n in A.files])
        if setup:
            setup(d, A)
        return ["curvature-images", *images, "--focal-px", "100", "--out", out, *extra]

    return build


def stereo(*extra, left="l.png", right="r.png", out="d.pfm", rig=None, setup=None, max_d="16"):
    def build(d, A):
        put_files(d, A, *[n for n in (left, right) if n in A.files])
        if rig is not None:
            put(d, "rig.json", rig if isinstance(rig, str) else json.dumps(rig))
        if setup:
            setup(d, A)
        args = ["stereo", left, right, "--out", out]
        if max_d is not None:
            args += ["--max-disparity", max_d]
        return args + [*extra]

    return build


def stereo_eval(disp_name, disp, gt_name="gt.npy", gt=None, extra=()):
    def build(d, A):
        put(d, disp_name, disp(A) if callable(disp) else disp)
        put(d, gt_name, A.files[gt_name] if gt is None else (gt(A) if callable(gt) else gt))
        return ["stereo-eval", disp_name, gt_name, *extra]

    return build


def _eval_good(A):
    return A.files["d.pfm"]


def calibrate(*extra, images=("v0.png", "v1.png", "v2.png"), out="calib.json", setup=None, pattern="9x6"):
    def build(d, A):
        put_files(d, A, *[n for n in dict.fromkeys(images) if n in A.files])
        if setup:
            setup(d, A)
        args = ["calibrate", *images, "--out", out]
        if pattern is not None:
            args += ["--pattern", pattern]
        return args + [*extra]

    return build


def calibrate_rig(*extra, left=("v0.png", "v1.png", "v2.png"), right=("v3.png", "v4.png", "v5.png"), out="rig.json",
                  setup=None, pattern="9x6"):
    def build(d, A):
        put_files(d, A, *[n for n in dict.fromkeys(left + right) if n in A.files])
        if setup:
            setup(d, A)
        args = ["calibrate-rig", "--left", *left, "--right", *right, "--out", out]
        if pattern is not None:
            args += ["--pattern", pattern]
        return args + [*extra]

    return build


SYNTH_BASE = ("--n-points", "20", "--arc-deg", "40", "--field-of-view-deg", "60")


def synth(*extra, out="out", setup=None, base=SYNTH_BASE):
    def build(d, A):
        if setup:
            setup(d, A)
        # options given later on the command line override the base ones (argparse keeps the last)
        return ["synth", "--out", out, *base, *extra]

    return build


# setups take (folder, assets)


def _both(*setups):
    def f(d, A):
        for s in setups:
            s(d, A)

    return f


def _mkdir(name):
    return lambda d, A: (d / name).mkdir(parents=True)


def _put(name, data):
    return lambda d, A: put(d, name, data)


def _copies(asset, *names):
    return lambda d, A: [put(d, n, A.files[asset]) for n in names]


def _old_out(name="out"):
    return lambda d, A: old_output_folder(d, name)


def _regular(d, A):
    regular_file(d)


# ---------------------------------------------------------------- the cases

CURVATURE = [
    # output folder
    Case("points_csv_is_a_folder", curvature(OVERWRITE, setup=_both(_old_out(), _mkdir("out/points.csv"))),
         r"points\.csv"),
    Case("timings_json_is_a_folder", curvature(OVERWRITE, setup=_mkdir("out/timings.json")), r"timings\.json"),
    Case("result_json_is_a_folder", curvature(OVERWRITE, setup=_mkdir("out/result.json")), r"result\.json"),
    Case("out_under_a_regular_file", curvature(out="afile/sub/out", setup=_regular), r"afile"),
    Case("out_is_a_regular_file", curvature(out="afile", setup=_regular), r"--out|afile"),
    Case("out_empty_name", curvature(out=""), r"--out"),
    # CSV content
    Case("cell_200000_chars_x", curvature(rows=edit(0, 2, "9" * 200_000)), r"corr\.csv"),
    Case("cell_200000_chars_point_id", curvature(rows=edit(0, 0, "p" * 200_000)), r"corr\.csv"),
    Case("x_nan", curvature(rows=edit(0, 2, "nan")), r"corr\.csv, line 2"),
    Case("y_inf", curvature(rows=edit(0, 3, "inf")), r"corr\.csv, line 2"),
    Case("x_minus_infinity", curvature(rows=edit(3, 2, "-Infinity")), r"corr\.csv, line 5"),
    Case("x_hex", curvature(rows=edit(0, 2, "0x1F")), r"corr\.csv, line 2"),
    Case("x_underscore_1_000", curvature(rows=edit(0, 2, "1_000")), r"corr\.csv, line 2"),
    Case("x_overflow_1e999", curvature(rows=edit(0, 2, "1e999")), r"corr\.csv, line 2"),
    Case("y_empty_cell", curvature(rows=edit(1, 3, "")), r"corr\.csv, line 3"),
    Case("duplicate_rows", curvature(rows=lambda r: r + [r[5]]), r"corr\.csv.*line"),
    Case("missing_header", curvature(csv=lambda A: _csv_text(A.rows, header=False)), r"corr\.csv.*line 1"),
    Case("extra_column", curvature(csv=lambda A: "point_id,image_id,x,y,z\n" + "".join(",".join(r) + ",0\n"
                                                                                        for r in A.rows)),
         r"corr\.csv"),
    Case("ragged_row", curvature(rows=lambda r: r[:4] + [r[4][:3]] + r[5:]), r"corr\.csv, line 6"),
    Case("one_image", curvature(rows=lambda r: [x for x in r if x[1] == "0"]), r"corr\.csv"),
    Case("five_points", curvature(rows=lambda r: [x for x in r if int(x[0]) < 5]), r"corr\.csv"),
    Case("point_seen_once", curvature(rows=lambda r: [x for x in r if not (x[0] == "0" and x[1] != "0")]),
         r"corr\.csv"),
    Case("observation_outside_image", curvature(rows=edit(0, 2, "5000")), r"corr\.csv, line 2"),
    Case("observation_negative_outside", curvature(rows=edit(2, 3, "-3")), r"corr\.csv, line 4"),
    Case("nul_byte_in_point_id", curvature(rows=lambda r: [[x[0] + "\0" if x[0] == "0" else x[0], *x[1:]] for x in r]),
         r"corr\.csv", unsure="a NUL inside an identifier (every row of point 0) is taken here to be bad input"),
    Case("empty_file", curvature(csv=""), r"corr\.csv"),
    Case("header_only", curvature(csv="point_id,image_id,x,y\n"), r"corr\.csv"),
    Case("not_utf8", curvature(csv=lambda A: _csv_text(A.rows).encode() + b"\xff\xfe\xfa,0,1,1\n"), r"corr\.csv"),
    Case("csv_missing", curvature(csv=lambda A: None, sidecar=None, corr="nope.csv", setup=None), r"nope\.csv"),
    Case("csv_is_a_folder", curvature(csv=lambda A: None, setup=_mkdir("corr.csv")), r"corr\.csv"),
    # image size
    Case("image_size_0_0", curvature("--image-size", "0", "0", sidecar=None), r"--image-size"),
    Case("image_size_-5_5", curvature("--image-size", "-5", "5", sidecar=None), r"--image-size"),
    Case("image_size_huge", curvature("--image-size", "1000000000", "1000000000", sidecar=None), r"--image-size"),
    Case("image_size_fractional", curvature("--image-size", "1000.5", "1000", sidecar=None), r"--image-size"),
    Case("image_size_contradicts_sidecar", curvature("--image-size", "1000", "1001"), r"--image-size"),
    Case("no_image_size_anywhere", curvature(sidecar=None), r"--image-size|corr\.csv"),
    Case("sidecar_broken_json", curvature(sidecar='{"image_size": [1000, '), r"corr\.json"),
    Case("sidecar_float_size", curvature(sidecar='{"image_size": [1000.0, 1000]}'), r"corr\.json"),
    Case("sidecar_bool_size", curvature(sidecar='{"image_size": [true, 1000]}'), r"corr\.json"),
    Case("sidecar_three_numbers", curvature(sidecar='{"image_size": [1000, 1000, 3]}'), r"corr\.json"),
    Case("sidecar_deep_nesting", curvature(sidecar="[" * 100_000 + "]" * 100_000), r"corr\.json"),
    Case("sidecar_not_utf8", curvature(sidecar=b'{"image_size": [1000, 1000]}\xff'), r"corr\.json"),
    Case("sidecar_focal_px_nan", curvature(sidecar='{"image_size": [1000, 1000], "focal_px": NaN}', focal=False),
         r"corr\.json"),
    Case("sidecar_focal_px_string", curvature(sidecar='{"image_size": [1000, 1000], "focal_px": "866"}', focal=False),
         r"corr\.json"),
    Case("sidecar_is_a_folder", curvature(sidecar=None, setup=_mkdir("corr.json")), r"corr\.json"),
    # focal length, prior, scale
    Case("focal_px_0", curvature("--focal-px", "0", focal=False), r"--focal-px"),
    Case("focal_px_nan", curvature("--focal-px", "nan", focal=False, setup=_old_out()), r"--focal-px"),
    Case("focal_px_-1", curvature("--focal-px", "-1", focal=False), r"--focal-px"),
    Case("focal_px_inf", curvature("--focal-px", "inf", focal=False), r"--focal-px"),
    Case("focal_px_1e300", curvature("--focal-px", "1e300", focal=False), r"--focal-px",
         unsure="no upper bound is documented; 1e300 px is no camera and must not reach the adjustment"),
    Case("rho_-1", curvature("--rho", "-1", setup=_old_out()), r"--rho"),
    Case("rho_nan", curvature("--rho", "nan"), r"--rho"),
    Case("rho_1e7_above_documented_1e6", curvature("--rho", "1e7"), r"--rho",
         unsure="--help says 'weight ... 0 to 1e6'; a larger value may be meant to be accepted"),
    Case("baseline_mm_0", curvature("--baseline-mm", "0", setup=_old_out()), r"--baseline-mm"),
    Case("baseline_mm_nan", curvature("--baseline-mm", "nan"), r"--baseline-mm"),
    Case("baseline_mm_1e9", curvature("--baseline-mm", "1e9"), r"--baseline-mm"),
    Case("baseline_images_unknown_id", curvature("--baseline-mm", "2.4", "--baseline-images", "0", "F9"),
         r"--baseline-images"),
    Case("baseline_images_same_id", curvature("--baseline-mm", "2.4", "--baseline-images", "1", "1"),
         r"--baseline-images"),
    Case("baseline_images_without_baseline_mm", curvature("--baseline-images", "0", "1"), r"--baseline-images"),
    Case("camera_distance_mm_-1", curvature("--camera-distance-mm", "-1"), r"--camera-distance-mm"),
    Case("two_metric_scales", curvature("--baseline-mm", "2.4", "--camera-distance-mm", "20"),
         r"--baseline-mm|--camera-distance-mm"),
    Case("distortion_model_7", curvature("--distortion-model", "7"), r"--distortion-model"),
    Case("distortion_model_0", curvature("--distortion-model", "0"), r"--distortion-model"),
    Case("method_unknown", curvature("--method", "unknown"), r"--method"),
    Case("sphere_weight_with_persp", curvature("--sphere-weight", "1"), r"--sphere-weight"),
    Case("calibration_missing_file", curvature("--calibration", "nocalib.json", focal=False), r"nocalib\.json"),
    Case("calibration_broken_json", curvature("--calibration", "calib.json", focal=False,
                                              setup=_put("calib.json", "{not json")), r"calib\.json"),
    Case("calibration_nan_matrix", curvature(
        "--calibration", "calib.json", focal=False,
        setup=_put("calib.json", '{"camera_matrix": [[NaN, 0, 500], [0, NaN, 500], [0, 0, 1]], '
                                 '"dist_coeffs": [0, 0, 0, 0, 0], "image_size": [1000, 1000]}')), r"calib\.json"),
    Case("calibration_for_another_image_size", curvature(
        "--calibration", "calib.json", focal=False,
        setup=_put("calib.json", '{"camera_matrix": [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]], '
                                 '"dist_coeffs": [0, 0, 0, 0, 0], "image_size": [640, 480]}')), r"calib\.json"),
    Case("calibration_and_focal_px", curvature(
        "--calibration", "calib.json",
        setup=_put("calib.json", '{"camera_matrix": [[866, 0, 499.5], [0, 866, 499.5], [0, 0, 1]], '
                                 '"dist_coeffs": [0, 0, 0, 0, 0], "image_size": [1000, 1000]}')),
         r"--calibration|--focal-px"),
]

CURVATURE_IMAGES = [
    Case("missing_image", curvature_images("i0.png", "i1.png", "i2.png", "nope.png"), r"nope\.png"),
    Case("text_file_named_png", curvature_images("i0.png", "i1.png", "i2.png", "fake.png"), r"fake\.png"),
    Case("empty_file_named_png", curvature_images("i0.png", "empty.png", "i2.png", "i3.png"), r"empty\.png"),
    Case("one_by_one_images", curvature_images("t0.png", "t1.png", "t2.png", "t3.png"), r"t[0-3]\.png",
         unsure="which of the four 1x1 images is named is left open"),
    Case("same_image_four_times", curvature_images("i0.png", "i0.png", "i0.png", "i0.png"), r"i0\.png"),
    Case("images_of_different_sizes", curvature_images("i0.png", "i1.png", "i2.png", "big.png"),
         r"big\.png|i0\.png"),
    Case("overlay_png_is_a_folder",
         curvature_images(extra=(OVERWRITE,), setup=_both(_old_out(), _mkdir("out/overlay.png"))),
         r"overlay\.png"),
    Case("correspondences_csv_is_a_folder",
         curvature_images(extra=(OVERWRITE,), setup=_mkdir("out/correspondences.csv")),
         r"correspondences\.csv"),
    Case("out_under_a_regular_file", curvature_images(out="afile/x/out", setup=_regular), r"afile"),
    Case("focal_px_nan", curvature_images(extra=("--focal-px", "nan")), r"--focal-px",
         unsure="the four base images are noise (no vessels): this expects --focal-px to be checked before the "
                "images are registered"),
    Case("nan_float_tiff", curvature_images("i0.png", "i1.png", "i2.png", "nan.tiff"), r"nan\.tiff"),
    Case("textureless_noise_images", curvature_images(), r"i[0-3]\.png",
         unsure="blurred noise (no vessels) fails in registration; whether that message must name an image is open"),
]

_GOOD_RIG = _rig()
STEREO = [
    Case("sigma_out_same_path_as_out", stereo("--sigma-out", "d.pfm"), r"--sigma-out"),
    Case("sigma_out_same_path_dot_slash", stereo("--sigma-out", "./d.pfm"), r"--sigma-out"),
    Case("sigma_out_same_npy", stereo("--sigma-out", "d.npy", out="d.npy"), r"--sigma-out"),
    Case("sigma_out_under_a_regular_file", stereo("--sigma-out", "afile/x/s.pfm", setup=_regular),
         r"--sigma-out|afile"),
    Case("sigma_out_under_a_file_keeps_old_out",
         stereo("--sigma-out", "afile/x/s.pfm", OVERWRITE, setup=_both(_regular, _put("d.pfm", b"old disparity\n"))),
         r"--sigma-out|afile"),
    Case("sigma_out_is_a_folder", stereo("--sigma-out", "s.pfm", OVERWRITE, setup=_mkdir("s.pfm")),
         r"s\.pfm|--sigma-out"),
    Case("sigma_out_bad_suffix", stereo("--sigma-out", "s.txt"), r"--sigma-out"),
    Case("out_is_a_folder", stereo(OVERWRITE, setup=_mkdir("d.pfm")), r"d\.pfm"),
    Case("out_under_a_regular_file", stereo(out="afile/x/d.pfm", setup=_regular), r"afile|--out"),
    Case("out_bad_suffix", stereo(out="d.txt"), r"--out"),
    Case("out_empty_name", stereo(out=""), r"--out"),
    Case("ply_without_calibration", stereo("--ply", "c.ply"), r"--ply"),
    Case("ply_under_a_regular_file", stereo("--calibration", "rig.json", "--ply", "afile/x/c.ply", rig=_GOOD_RIG,
                                            setup=_regular), r"--ply|afile"),
    Case("ply_is_a_folder", stereo("--calibration", "rig.json", "--ply", "c.ply", OVERWRITE, rig=_GOOD_RIG,
                                   setup=_mkdir("c.ply")), r"--ply|c\.ply"),
    Case("window_larger_than_image", stereo("--window", "101"), r"--window"),
    Case("window_even", stereo("--window", "4"), r"--window"),
    Case("window_0", stereo("--window", "0"), r"--window"),
    Case("window_-3", stereo("--window", "-3"), r"--window"),
    Case("refine_window_even", stereo("--refine-window", "10"), r"--refine-window"),
    Case("refine_window_-1", stereo("--refine-window", "-1"), r"--refine-window"),
    Case("max_disparity_0", stereo(max_d="0"), r"--max-disparity"),
    Case("max_disparity_-1", stereo(max_d="-1"), r"--max-disparity"),
    Case("max_disparity_above_width", stereo(max_d="1000"), r"--max-disparity"),
    Case("images_of_different_sizes", stereo(right="rsmall.png"), r"rsmall\.png|l\.png"),
    Case("image_8x8_too_small_for_windows", stereo(left="l8.png", right="r8.png", max_d="4"),
         r"l8\.png|r8\.png|--window|--refine-window",
         unsure="an 8x8 pair is smaller than the 7 px correlation + 9 px refine windows; naming the image or a "
                "window option both accepted"),
    Case("left_missing", stereo(left="nope.png"), r"nope\.png"),
    Case("left_text_file_named_png", stereo(left="fake.png", setup=_put("fake.png", "not a png\n")), r"fake\.png"),
    Case("left_nan_float_tiff", stereo(left="nan.tiff"), r"nan\.tiff"),
    Case("mode_unknown", stereo("--mode", "sgbm"), r"--mode"),
    Case("rig_holding_nan", stereo("--calibration", "rig.json",
                                   rig=json.dumps(_rig(rotation=[[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]))),
         r"rig\.json"),
    Case("rig_rotation_not_a_rotation",
         stereo("--calibration", "rig.json", rig=_rig(rotation=(2 * np.eye(3)).tolist())),
         r"rig\.json"),
    Case("rig_rotation_reflection", stereo("--calibration", "rig.json",
                                           rig=_rig(rotation=np.diag([1.0, 1.0, -1.0]).tolist())), r"rig\.json"),
    Case("rig_zero_baseline", stereo("--calibration", "rig.json", rig=_rig(translation=[0.0, 0.0, 0.0])),
         r"rig\.json"),
    Case("rig_singular_camera_matrix", stereo("--calibration", "rig.json",
                                              rig=_rig(camera_matrix_left=np.zeros((3, 3)).tolist())), r"rig\.json"),
    Case("rig_size_mismatch", stereo("--calibration", "rig.json", rig=_rig(image_size=[640, 480])),
         r"rig\.json|l\.png"),
    Case("rig_broken_json", stereo("--calibration", "rig.json", rig="{broken"), r"rig\.json"),
    Case("rig_empty_object", stereo("--calibration", "rig.json", rig="{}"), r"rig\.json"),
    # rigs that calibrate-rig could never write (retinalib.geometry.rig.rig_geometry_problem)
    Case("rig_fx_1e12", stereo("--calibration", "rig.json", rig=_rig(camera_matrix_left=[[1e12, 0, 40], [0, 1e12, 24],
                                                                                          [0, 0, 1]])),
         r"rig\.json: key 'camera_matrix_left': field of view"),
    Case("rig_fy_a_quarter_of_fx", stereo("--calibration", "rig.json",
                                          rig=_rig(camera_matrix_right=[[100, 0, 40], [0, 25, 24], [0, 0, 1]])),
         r"rig\.json: key 'camera_matrix_right': fx / fy = 4"),
    Case("rig_baseline_along_the_optical_axis", stereo("--calibration", "rig.json", rig=_rig(translation=[0, 0, -10])),
         r"rig\.json: keys 'rotation', 'translation': rectification would turn"),
    Case("rig_roll_of_90_deg", stereo("--calibration", "rig.json",
                                      rig=_rig(rotation=[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])),
         r"rig\.json: key 'rotation': the cameras are turned 90"),
    Case("rig_toe_in_of_60_deg", stereo("--calibration", "rig.json", rig=_rig(
        rotation=cv2.Rodrigues(np.radians([0.0, -60.0, 0.0]))[0].tolist(),
        translation=(cv2.Rodrigues(np.radians([0.0, -30.0, 0.0]))[0] @ [-10.0, 0.0, 0.0]).tolist())),
         r"rig\.json: key 'rotation': the cameras are turned 60"),
    Case("rig_translation_1e300", stereo("--calibration", "rig.json", rig=_rig(translation=[-1e300, 0, 0])),
         r"rig\.json: key 'translation': baseline"),
    Case("rig_distortion_1e4", stereo("--calibration", "rig.json", rig=_rig(dist_right=[0, 1e4, 0, 0, 0])),
         r"rig\.json: key 'dist_right'"),
]

STEREO_EVAL = [
    Case("structured_dtype_npy", stereo_eval("s.npy", lambda A: _npy(np.zeros((STEREO_H, STEREO_W),
                                                                          dtype=[("a", "<f4"), ("b", "<i4")]))),
         r"s\.npy"),
    Case("text_file_named_npy", stereo_eval("t.npy", "just text\n"), r"t\.npy"),
    Case("complex_npy", stereo_eval("c.npy", lambda A: _npy(np.ones((STEREO_H, STEREO_W), np.complex64))), r"c\.npy"),
    Case("object_npy", stereo_eval("o.npy", lambda A: _npy(np.array([[None, 1]], dtype=object), allow_pickle=True)),
         r"o\.npy"),
    Case("one_d_arrays", stereo_eval("a1.npy", lambda A: _npy(np.ones(10, np.float32)), gt_name="b1.npy",
                                     gt=lambda A: _npy(np.ones(10, np.float32))), r"a1\.npy|b1\.npy"),
    Case("three_d_npy", stereo_eval("a3.npy", lambda A: _npy(np.ones((4, 5, 2), np.float32))), r"a3\.npy"),
    Case("shape_mismatch", stereo_eval("small.npy", lambda A: _npy(np.ones((STEREO_W, STEREO_H), np.float32))),
         r"small\.npy|gt\.npy"),
    Case("two_colour_pf_files", stereo_eval("c1.pfm", lambda A: _pfm(np.ones((4, 5, 3), np.float32), "PF"),
                                            gt_name="c2.pfm",
                                            gt=lambda A: _pfm(np.ones((4, 5, 3), np.float32), "PF")),
         r"c1\.pfm|c2\.pfm"),
    Case("truncated_pfm", stereo_eval("trunc.pfm", lambda A: A.files["d.pfm"][:200]), r"trunc\.pfm"),
    Case("pfm_huge_header", stereo_eval("huge.pfm", b"Pf\n100000000 100000000\n-1.0\n" + b"\0" * 64), r"huge\.pfm"),
    Case("pfm_zero_size", stereo_eval("zero.pfm", b"Pf\n0 0\n-1.0\n"), r"zero\.pfm"),
    Case("png_named_pfm", stereo_eval("p.pfm", lambda A: A.files["l.png"]), r"p\.pfm"),
    Case("missing_disparity", lambda d, A: (put(d, "gt.npy", A.files["gt.npy"]),
                                            ["stereo-eval", "nope.pfm", "gt.npy"])[1], r"nope\.pfm"),
    Case("ground_truth_all_unknown", stereo_eval("d.pfm", _eval_good, gt_name="inf.npy",
                                                 gt=lambda A: _npy(np.full((STEREO_H, STEREO_W), np.inf, np.float32))),
         r"inf\.npy", unsure="a ground truth without any valid pixel: bad input, but the file may go unnamed"),
    Case("scale_nan", stereo_eval("d.pfm", _eval_good, extra=("--scale", "nan")), r"--scale"),
    Case("scale_0", stereo_eval("d.pfm", _eval_good, extra=("--scale", "0")), r"--scale"),
    Case("scale_inf", stereo_eval("d.pfm", _eval_good, extra=("--scale", "inf")), r"--scale"),
]

CALIBRATE = [
    Case("pattern_50000x50000", calibrate(pattern="50000x50000"), r"--pattern"),
    Case("pattern_0x0", calibrate(pattern="0x0"), r"--pattern"),
    Case("pattern_1x1", calibrate(pattern="1x1"), r"--pattern"),
    Case("pattern_2x2", calibrate(pattern="2x2"), r"--pattern"),
    Case("pattern_9", calibrate(pattern="9"), r"--pattern"),
    Case("pattern_axb", calibrate(pattern="axb"), r"--pattern"),
    Case("pattern_-9x6", calibrate(pattern="-9x6"), r"--pattern"),
    Case("pattern_9x6x2", calibrate(pattern="9x6x2"), r"--pattern"),
    Case("square_size_0", calibrate("--square-size", "0", OVERWRITE, setup=_put("calib.json", '{"old": true}\n')),
         r"--square-size"),
    Case("square_size_nan", calibrate("--square-size", "nan"), r"--square-size"),
    Case("square_size_inf", calibrate("--square-size", "inf"), r"--square-size"),
    Case("square_size_-1", calibrate("--square-size", "-1"), r"--square-size"),
    Case("same_image_three_times", calibrate(images=("v0.png", "v0.png", "v0.png")), r"v0\.png"),
    Case("identical_copies_three_names", calibrate(images=("c0.png", "c1.png", "c2.png"),
                                                      setup=_copies("v1.png", "c0.png", "c1.png", "c2.png")),
         r"c[0-2]\.png"),
    Case("non_image_file", calibrate(images=("v0.png", "fake.png", "v2.png")), r"fake\.png"),
    Case("missing_image", calibrate(images=("v0.png", "v1.png", "nope.png")), r"nope\.png"),
    Case("no_board_in_image", calibrate(images=("v0.png", "blank.png", "v2.png")), r"blank\.png"),
    Case("only_two_images", calibrate(images=("v0.png", "v1.png")), r"at least 3|images"),
    Case("images_of_different_sizes", calibrate(images=("v0.png", "v1.png", "v2big.png")), r"v2big\.png"),
    Case("out_empty_name", calibrate(out=""), r"--out"),
    Case("out_is_a_folder", calibrate(OVERWRITE, setup=_mkdir("calib.json")), r"calib\.json"),
    Case("out_under_a_regular_file", calibrate(out="afile/x/calib.json", setup=_regular), r"afile|--out"),
]

CALIBRATE_RIG = [
    Case("left_right_counts_differ", calibrate_rig(right=("v3.png", "v4.png")), r"--left|--right"),
    Case("pattern_50000x50000", calibrate_rig(pattern="50000x50000"), r"--pattern"),
    Case("pattern_0x0", calibrate_rig(pattern="0x0"), r"--pattern"),
    Case("pattern_2x2", calibrate_rig(pattern="2x2"), r"--pattern"),
    Case("pattern_axb", calibrate_rig(pattern="axb"), r"--pattern"),
    Case("square_size_0", calibrate_rig("--square-size", "0", OVERWRITE, setup=_put("rig.json", '{"old": true}\n')),
         r"--square-size"),
    Case("square_size_nan", calibrate_rig("--square-size", "nan"), r"--square-size"),
    Case("square_size_-1", calibrate_rig("--square-size", "-1"), r"--square-size"),
    Case("same_image_three_times", calibrate_rig(left=("v0.png",) * 3, right=("v3.png",) * 3), r"v0\.png|v3\.png"),
    Case("non_image_file", calibrate_rig(right=("v3.png", "fake.png", "v5.png")), r"fake\.png"),
    Case("missing_image", calibrate_rig(left=("v0.png", "nope.png", "v2.png")), r"nope\.png"),
    Case("left_right_sizes_differ", calibrate_rig(right=("v3big.png", "v4big.png", "v5big.png")),
         r"v[0-5](big)?\.png"),
    Case("out_is_a_folder", calibrate_rig(OVERWRITE, setup=_mkdir("rig.json")), r"rig\.json"),
    Case("views_that_are_not_pairs", calibrate_rig(), r"--left, --right: the pairs calibrate to a rig no real one has"),
    Case("pairs_out_of_order", calibrate_rig(left=tuple(f"cl{i}.png" for i in range(4)),
                                             right=tuple(f"cr{i}.png" for i in (3, 2, 1, 0))), r"--left, --right"),
]

SYNTH = [
    Case("seed_-1", synth("--seed", "-1"), r"--seed"),
    Case("distortion_nan", synth("--distortion", "nan", "0", "0", "0", "0"), r"--distortion"),
    Case("distortion_1e300", synth("--distortion", "1e300", "0", "0", "0", "0"), r"--distortion"),
    Case("distortion_inf", synth("--distortion", "0", "inf", "0", "0", "0"), r"--distortion"),
    Case("n_points_0", synth("--n-points", "0"), r"--n-points"),
    Case("n_points_-3", synth("--n-points", "-3"), r"--n-points"),
    Case("n_points_1e9", synth("--n-points", "1000000000"), r"--n-points",
         unsure="no upper limit is documented; a billion points cannot be a fundus set and must not allocate"),
    Case("arc_deg_0", synth("--arc-deg", "0"), r"--arc-deg"),
    Case("arc_deg_400", synth("--arc-deg", "400"), r"--arc-deg"),
    Case("arc_deg_nan", synth("--arc-deg", "nan"), r"--arc-deg"),
    Case("noise_px_nan", synth("--noise-px", "nan"), r"--noise-px"),
    Case("field_of_view_deg_0", synth("--field-of-view-deg", "0"), r"--field-of-view-deg"),
    Case("field_of_view_deg_200", synth("--field-of-view-deg", "200"), r"--field-of-view-deg"),
    Case("out_under_a_regular_file", synth(out="afile/x/out", setup=_regular), r"afile|--out"),
    Case("out_is_a_regular_file", synth(out="afile", setup=_regular), r"afile|--out"),
    Case("out_empty_name", synth(out=""), r"--out"),
    Case("truth_points_csv_is_a_folder", synth(OVERWRITE, setup=_mkdir("out/truth_points.csv")), r"truth_points\.csv"),
    Case("manifest_json_is_a_folder", synth(OVERWRITE, setup=_both(_old_out(), _mkdir("out/manifest.json"))),
         r"manifest\.json"),
]

ALL_CASES = ([("curvature", c) for c in CURVATURE] + [("curvature-images", c) for c in CURVATURE_IMAGES]
             + [("stereo", c) for c in STEREO] + [("stereo-eval", c) for c in STEREO_EVAL]
             + [("calibrate", c) for c in CALIBRATE] + [("calibrate-rig", c) for c in CALIBRATE_RIG]
             + [("synth", c) for c in SYNTH])


def _run_case(command: str, case: Case, A, folder: Path):
    """Prepare ``case`` in ``folder``, run it there; return (process or None on timeout, before, after)."""
    argv = resolve(case.build(folder, A))
    assert argv[0] == command, argv
    before = snapshot(folder)
    try:
        proc = run_cli(argv, folder)
    except subprocess.TimeoutExpired:
        proc = None
    return proc, before, snapshot(folder)


#: Cases run concurrently (each a subprocess in its own folder), so the file stays within a few minutes.
WORKERS = max(2, min(6, 2 * (os.cpu_count() or 1)))


@pytest.fixture(scope="module")
def bad_runs(request, A, tmp_path_factory):
    """Run every selected bad-input case once, concurrently; map case id -> (process, before, after)."""
    from concurrent.futures import ThreadPoolExecutor

    selected = [item.callspec.params["case"] for item in request.session.items
                if getattr(item, "originalname", "") == "test_bad_input_exits_2_with_one_line_and_writes_nothing"]
    jobs = {f"{cmd}-{c.id}": (cmd, c) for cmd, c in ALL_CASES if c in selected}
    with ThreadPoolExecutor(WORKERS) as pool:
        futures = {key: pool.submit(_run_case, cmd, c, A, tmp_path_factory.mktemp(key[:40]))
                   for key, (cmd, c) in jobs.items()}
        return {key: f.result() for key, f in futures.items()}


@pytest.mark.parametrize("command,case", ALL_CASES, ids=[f"{cmd}-{c.id}" for cmd, c in ALL_CASES])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(command, case, bad_runs):
    proc, before, after = bad_runs[f"{command}-{case.id}"]
    problems = contract_problems(proc, case.needle, before, after)
    assert not problems, (f"[unsure: {case.unsure}] " if case.unsure else "") + _report(proc, problems)


def test_cases_cover_every_subcommand_and_ids_are_unique():
    ids = [f"{cmd}-{c.id}" for cmd, c in ALL_CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 60
    assert {cmd for cmd, _ in ALL_CASES} == {"curvature", "curvature-images", "stereo", "stereo-eval", "calibrate",
                                            "calibrate-rig", "synth"}


# ---------------------------------------------------------------- good inputs: the harness can pass


def _synth_good(d: Path, umask=None) -> subprocess.CompletedProcess:
    return run_cli(["synth", "--out", "s", *SYNTH_BASE], d, umask=umask)


def _curvature_good(d: Path, out="o", umask=None, overwrite=False) -> subprocess.CompletedProcess:
    focal = json.loads((d / "s" / "manifest.json").read_text())["focal_px"]
    argv = ["curvature", "s/correspondences.csv", "--focal-px", repr(float(focal)), "--out", out]
    return run_cli(resolve(argv + [OVERWRITE] if overwrite else argv), d, umask=umask)


SYNTH_FILES = ("s/correspondences.csv", "s/correspondences.json", "s/truth_points.csv", "s/manifest.json")
CURVATURE_FILES = ("o/result.json", "o/points.csv")  # and the run time, o/timings.json (o/timing.json before 0.1.0)


def _timing_file(folder: Path) -> Path:
    found = [folder / n for n in ("timings.json", "timing.json") if (folder / n).is_file()]
    assert found, f"no timings.json in {sorted(p.name for p in folder.iterdir())}"
    return found[0]


def _good(name, d, A):
    """Run one good command line; return (process, files it must have written)."""
    if name == "synth":
        return _synth_good(d), SYNTH_FILES
    if name == "curvature_on_synth_output":
        proc = _synth_good(d)
        assert proc.returncode == 0, proc.stderr
        return _curvature_good(d), CURVATURE_FILES
    if name == "stereo_small_pair":
        put_files(d, A, "l.png", "r.png")
        return run_cli(["stereo", "l.png", "r.png", "--out", "d.pfm", "--max-disparity", "16", "--sigma-out",
                        "s.npy"], d), ("d.pfm", "s.npy")
    if name == "stereo_calibrated_with_ply":
        put_files(d, A, "l.png", "r.png")
        put(d, "rig.json", json.dumps(_rig()))
        return run_cli(["stereo", "l.png", "r.png", "--out", "d.pfm", "--max-disparity", "16", "--calibration",
                        "rig.json", "--ply", "c.ply"], d), ("d.pfm", "c.ply")
    if name == "stereo_eval":
        put(d, "d.pfm", A.files["d.pfm"])
        put(d, "gt.npy", A.files["gt.npy"])
        return run_cli(["stereo-eval", "d.pfm", "gt.npy"], d), ()
    if name == "calibrate":
        put_files(d, A, "v0.png", "v1.png", "v2.png", "v3.png")
        return run_cli(["calibrate", "v0.png", "v1.png", "v2.png", "v3.png", "--out", "calib.json"], d), ("calib.json",)
    if name == "calibrate_rig":
        put_files(d, A, *[f"c{side}{i}.png" for side in "lr" for i in range(4)])
        return run_cli(["calibrate-rig", "--left", *[f"cl{i}.png" for i in range(4)], "--right",
                        *[f"cr{i}.png" for i in range(4)], "--out", "rig.json"], d), ("rig.json",)
    raise AssertionError(name)


@pytest.mark.parametrize("name", ["synth", "curvature_on_synth_output", "stereo_small_pair",
                                  "stereo_calibrated_with_ply", "stereo_eval", "calibrate", "calibrate_rig"])
def test_good_inputs_exit_0_or_3_and_write_their_outputs(name, A, tmp_path):
    proc, files = _good(name, tmp_path, A)
    assert proc.returncode in (0, 3), f"rc={proc.returncode} stderr={proc.stderr[:500]!r}"
    assert not any(ln.startswith(ERROR_PREFIX) for ln in proc.stderr.splitlines()), proc.stderr
    for f in files:
        assert (tmp_path / f).is_file() and (tmp_path / f).stat().st_size > 0, f
    if name == "curvature_on_synth_output":
        assert _timing_file(tmp_path / "o").stat().st_size > 0
    if name == "stereo_eval":
        assert "density" in proc.stdout
    if name == "stereo_small_pair":  # the pair's true disparity is STEREO_D everywhere
        from retinalib.io.disparity import read_pfm

        found = read_pfm(tmp_path / "d.pfm")
        found = found[np.isfinite(found)]
        assert found.size > 0.5 * STEREO_W * STEREO_H and abs(float(np.median(found)) - STEREO_D) < 0.25
    leftovers = [p.name for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]
    assert not leftovers, leftovers


def test_calibrate_16bit_png_works_or_fails_cleanly(A, tmp_path):
    """16-bit chessboard PNGs: a calibration (exit 0, or 3 when flagged unreliable) or the bad-input contract."""
    names = ["v16_0.png", "v16_1.png", "v16_2.png"]
    put_files(tmp_path, A, *names)
    before = snapshot(tmp_path)
    proc = run_cli(["calibrate", *names, "--out", "calib.json"], tmp_path)
    if proc.returncode in (0, 3):
        result = json.loads((tmp_path / "calib.json").read_text())
        assert result["reliable"] is (proc.returncode == 0)
        # three synthetic views leave fy poorly determined: each reason is a warning line
        assert all(line.startswith("retinalib: ") for line in proc.stderr.splitlines()), proc.stderr
        assert not any(line.startswith(ERROR_PREFIX) for line in proc.stderr.splitlines()), proc.stderr
    else:
        problems = contract_problems(proc, r"v16_[0-2]\.png", before, snapshot(tmp_path))
        assert not problems, _report(proc, problems)


# ---------------------------------------------------------------- file modes and symlinks


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o027, 0o640)], ids=["umask022", "umask027"])
def test_outputs_get_the_umask_mode(umask, mode, tmp_path):
    proc = _synth_good(tmp_path, umask=umask)
    assert proc.returncode == 0, proc.stderr
    proc = _curvature_good(tmp_path, umask=umask)
    assert proc.returncode in (0, 3), proc.stderr
    created = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert {str(p.relative_to(tmp_path)) for p in created} >= set(SYNTH_FILES + CURVATURE_FILES)
    modes = {str(p.relative_to(tmp_path)): oct(stat.S_IMODE(p.stat().st_mode)) for p in created}
    assert modes == {f: oct(mode) for f in modes}


def test_planted_symlinks_are_not_written_through(A, tmp_path):
    proc = _synth_good(tmp_path)
    assert proc.returncode == 0, proc.stderr
    outside = tmp_path / "outside"
    out = tmp_path / "o"
    out.mkdir()
    links = {}
    for name in ("result.json", "points.csv", "timings.json"):
        for planted in (name, f".{name}.tmp", f"{name}.tmp", f".{name}.XXXXXX.tmp", f".{name}.tmp.{name}"):
            target = put(outside, f"target_{planted.lstrip('.')}", f"precious {planted}\n")
            (out / planted).symlink_to(target)
            links[planted] = target
    dangling = outside / "must_not_appear.txt"
    (out / ".result.json.new").symlink_to(dangling)
    outside_before = snapshot(outside)
    proc = _curvature_good(tmp_path, overwrite=True)
    assert proc.returncode in (0, 3), f"rc={proc.returncode} stderr={proc.stderr[:300]!r}"
    assert snapshot(outside) == outside_before, _diff(outside_before, snapshot(outside))
    assert not dangling.exists()
    for name in ("result.json", "points.csv", "timings.json"):
        assert not (out / name).is_symlink() and (out / name).is_file(), name
    assert json.loads((out / "result.json").read_text())["n_points"] == 20


# ---------------------------------------------------------------- files that are not regular files (#27)


@pytest.mark.parametrize("kind", ["fifo", "device"])
@pytest.mark.parametrize("command", ["curvature", "stereo-eval"])
def test_a_fifo_or_device_is_refused_at_once_not_read(tmp_path, kind, command):
    """A named pipe would block the read forever and /dev/zero would fill memory: both are refused by kind."""
    if kind == "fifo":
        source = tmp_path / "pipe.csv"
        os.mkfifo(source)
    else:
        source = Path("/dev/zero")
    argv = (["curvature", source, "--focal-px", "1000", "--out", "out"] if command == "curvature"
            else ["stereo-eval", source, "gt.npy"])
    if command == "stereo-eval":
        np.save(tmp_path / "gt.npy", np.zeros((4, 5), np.float32))
    proc = run_cli(argv, tmp_path, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert re.search(r"must be a regular file, not (a FIFO|a device)", lines[0]) and str(source) in lines[0]
    assert not (tmp_path / "out").exists()


def test_stereo_eval_compares_the_sizes_from_the_headers_before_reading(tmp_path):
    """A 4.8 GB disparity against a small truth: the size mismatch is in the headers, so nothing is read
    (under the harness's 4 GiB address-space limit, reading it could not even be tried)."""
    big = tmp_path / "d.pfm"
    header = b"Pf\n40000 30000\n-1.0\n"
    with open(big, "wb") as f:
        f.write(header)
        f.truncate(len(header) + 40000 * 30000 * 4)  # sparse: no disk space used
    np.save(tmp_path / "gt.npy", np.zeros((30, 40), np.float32))
    proc = run_cli(["stereo-eval", "d.pfm", "gt.npy"], tmp_path, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "40000 x 30000" in lines[0] and "40 x 30" in lines[0] and "differ in size" in lines[0]


# ---------------------------------------------------------------- one writer per output (#27)


def test_an_output_changed_by_another_run_between_check_and_write_is_not_replaced(tmp_path):
    """In-process: the set is checked, another process writes the same file, then this run's write is refused."""
    from retinalib.errors import InputError
    from retinalib.io.files import check_output_folder, single_writer, write_outputs

    out = tmp_path / "out"
    with single_writer():
        check_output_folder(out, ["result.json"], overwrite=False)
        subprocess.run([sys.executable, "-c", f"import os; os.makedirs({str(out)!r}); "
                        f"open(os.path.join({str(out)!r}, 'result.json'), 'w').write('theirs')"], check=True)
        with pytest.raises(InputError, match="another run"):
            write_outputs(out, {"result.json": "mine"})
        assert (out / "result.json").read_text() == "theirs"
        assert sorted(p.name for p in out.iterdir()) == ["result.json"]  # no temporary file left
    with single_writer():  # unchanged since the check: written, and written again by the same run
        check_output_folder(out, ["result.json"], overwrite=True)
        write_outputs(out, {"result.json": "mine"})
        write_outputs(out, {"result.json": "mine again"})
    assert (out / "result.json").read_text() == "mine again"


def test_two_runs_given_the_same_out_at_once_never_both_succeed(tmp_path):
    """Two ``synth --out same`` started together: whatever the interleaving, one writes the set and the other
    is refused (by the earlier-results check, or at write time); before, both reported success."""
    procs = [subprocess.Popen([sys.executable, "-m", "retinalib.cli", "synth", "--out", "same", "--seed", str(seed)],
                              cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for seed in (1, 2)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]
    for p in procs:
        p.stdout.close()
        p.stderr.close()
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    refused = next(err for code, err in results if code == 2)
    assert "another run" in refused or "earlier run" in refused, refused
