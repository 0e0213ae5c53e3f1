"""Compile the numba kernels into their cache once, at set-up, so that a user's first command does not wait.

``python -m retinalib.cli.warm`` (``scripts/env.sh`` runs it when the cache folder of the kernels' current
sources, :func:`retinalib.cli.entry.kernel_sources_digest`, has not been warmed yet) runs the commands a
newcomer starts with, on small inputs of the same types, in a scratch folder: ``synth`` and ``curvature``
(the perspective bundle adjustment's kernels; then, on a second set with complete tracks, the affine one's
with ``--method caba-ldu``), ``synth-house`` and ``fuse`` with and without ``--boundary-fusion`` (the stereo
matcher's, the tracking's, the fusion's and the mesh's). numba compiles per argument type, not per size, so
the small inputs compile what the full-size ones use. A stamp file in the cache folder records that it ran; a
failure leaves no stamp, and the kernels then compile on first use as before.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

#: The stamp written into the numba cache folder once every warm-up command has run.
STAMP_NAME = ".warmed"

#: The commands run, in order, in a scratch folder (``{d}``): each compiles the kernels its stage needs.
COMMANDS = (
    ("synth", "--out", "{d}/s", "--noise-px", "0.5"),
    ("curvature", "{d}/s/correspondences.csv", "--baseline-mm", "2.4", "--baseline-images", "0", "1",
     "--out", "{d}/r", "--quiet"),
    # every 60-degree view sees the whole 50-degree cap: complete tracks, which the affine methods need
    ("synth", "--out", "{d}/sa", "--noise-px", "0.5", "--arc-deg", "50", "--field-of-view-deg", "60"),
    ("curvature", "{d}/sa/correspondences.csv", "--method", "caba-ldu", "--out", "{d}/a", "--quiet"),
    ("synth-house", "--out", "{d}/h", "--frames", "2", "--width-px", "160"),
    ("fuse", "{d}/h", "--calibration", "{d}/h/rig.json", "--out", "{d}/f", "--quiet"),
    ("fuse", "{d}/h", "--calibration", "{d}/h/rig.json", "--boundary-fusion", "--out", "{d}/g", "--quiet"),
)


def cache_folder() -> Path | None:
    """The numba cache folder in use (``NUMBA_CACHE_DIR``), or None when numba chooses its own."""
    folder = os.environ.get("NUMBA_CACHE_DIR")
    return Path(folder) if folder else None


def is_warm(folder: Path | None = None) -> bool:
    """Whether the warm-up has run into ``folder`` (default :func:`cache_folder`)."""
    folder = cache_folder() if folder is None else folder
    return folder is not None and (folder / STAMP_NAME).is_file()


def warm(log=sys.stderr, stamp_folder: Path | None = None) -> float:
    """Run :data:`COMMANDS` in a scratch folder and stamp ``stamp_folder`` (default the cache folder); return the
    seconds taken.

    Raises ``RuntimeError`` naming the command when one does not end with exit code 0 or 3 (3: a result
    flagged unreliable, which these small inputs may give; the kernels were compiled all the same).
    """
    from retinalib.cli.entry import use_user_numba_cache

    use_user_numba_cache()  # the folder the commands themselves would use
    from retinalib.cli.main import main as run_command

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="retinalib-warm-") as scratch:
        for command in COMMANDS:
            argv = [part.format(d=scratch) for part in command]
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
                code = run_command(argv)
            if code not in (0, 3):
                last = (printed.getvalue().strip().splitlines() or ["no output"])[-1]
                raise RuntimeError(f"retinalib {command[0]} exited with {code} while warming the kernels: {last}")
            log.write(f"[env]   {command[0]}: {time.perf_counter() - t0:.0f} s\n")
            log.flush()
    folder = cache_folder() if stamp_folder is None else Path(stamp_folder)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / STAMP_NAME).write_text(f"warmed in {time.perf_counter() - t0:.1f} s\n")
    return time.perf_counter() - t0


def main(argv=None) -> int:
    """Warm the cache unless it is warm already (``--force``: again); exit 0, or 1 naming what failed."""
    from retinalib.cli.entry import use_user_numba_cache

    use_user_numba_cache()  # the folder the commands would use (scripts/env.sh names one)
    args = sys.argv[1:] if argv is None else list(argv)
    if is_warm() and "--force" not in args:
        return 0
    folder = cache_folder()
    sys.stderr.write(f"[env] compiling the numba kernels once into {folder or 'numba default cache'} (a minute "
                     "or two; later commands start in seconds)\n")
    try:
        seconds = warm()
    except Exception as exc:  # noqa: BLE001  (set-up goes on: the kernels then compile on first use)
        sys.stderr.write(f"[env] warming the kernels failed ({exc}); they compile on first use instead\n")
        return 1
    sys.stderr.write(f"[env] kernels compiled in {seconds:.0f} s\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
