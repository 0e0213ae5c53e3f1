"""The installed ``retinalib`` command's entry point: application settings first, then the command.

:func:`run` picks numba's cache folder before anything imports numba: a setting of the
application, so the library itself never changes a process's environment.
"""

import hashlib
import os
import sys
from pathlib import Path


def kernel_sources_digest(root=None) -> str:
    """A digest of every source under ``root`` (the package) that defines compiled kernels (16 hex digits).

    numba's cache checks only the file of the function it loads, not the files of the kernels
    that function calls (``curvature.perspective._kernels`` calls ``geometry._kernels``): a cache
    folder per digest means an edited kernel can never be run from a stale caller.
    """
    root = Path(__file__).resolve().parents[1] if root is None else Path(root)
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        text = path.read_bytes()
        if b"@njit" in text:
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + text)
    return digest.hexdigest()[:16]


def use_user_numba_cache() -> None:
    """Send numba's compiled-kernel cache to the user's cache folder, not into the installed package.

    Respects an explicit ``NUMBA_CACHE_DIR``; uses ``$XDG_CACHE_HOME/retinalib/numba/<digest>``
    (default ``~/.cache/retinalib/numba/<digest>``, :func:`kernel_sources_digest`) when it can be
    created, else leaves numba's own choice (beside the sources, or numba's user-wide folder when
    they are read-only).
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if not os.path.isabs(base):  # a relative XDG_CACHE_HOME, or no HOME to expand "~": leave numba's choice
        return
    folder = os.path.join(base, "retinalib", "numba", kernel_sources_digest())
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return
    if os.access(folder, os.W_OK | os.X_OK):
        os.environ["NUMBA_CACHE_DIR"] = folder


#: Exit code after Ctrl-C (128 + SIGINT), as :mod:`retinalib.cli.common` states it; repeated here so that an
#: interrupt while the command's modules load needs none of them.
EXIT_INTERRUPTED = 130


def _load_command():
    """Import the command line (numpy, OpenCV, numba: about a second on a cold start) and return its runner."""
    from retinalib.cli.main import run as run_command

    return run_command


def run() -> None:
    """The ``retinalib`` command (see :func:`retinalib.cli.main.run`).

    Ctrl-C while the modules load (before the command's own handler is installed) ends with one line
    and exit code 130, like an interrupt later on, not with a traceback of the import.
    """
    use_user_numba_cache()
    try:
        run_command = _load_command()
    except KeyboardInterrupt:
        sys.stderr.write("\nretinalib: interrupted (Ctrl-C); no output written\n")
        raise SystemExit(EXIT_INTERRUPTED) from None
    run_command()
