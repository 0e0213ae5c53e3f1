"""What every command shares: exit codes, option types, progress on stderr, the summary or JSON on stdout."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import threading
import time
from pathlib import Path

import numpy as np

from retinalib.errors import RetinalibError
from retinalib.io.files import (
    to_jsonable,
    write_files,
)

EXIT_INTERNAL = 1


EXIT_INPUT = 2


EXIT_UNRELIABLE = 3


EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for Ctrl-C


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line and exit 2."""

    def error(self, message):
        self.exit(EXIT_INPUT, f"retinalib: error: {message} (see {self.prog} --help)\n")


def _plain_float(text):
    """A plain decimal number (no '1_000', ' 1e3', '0x10', 'nan'); finiteness is checked by each option."""
    from retinalib.io.correspondences import NUMBER_PATTERN

    if not NUMBER_PATTERN.fullmatch(text) and text.lower() not in ("inf", "+inf", "-inf", "nan"):
        raise argparse.ArgumentTypeError(f"expected a plain decimal number, got {text!r}")
    return float(text)


def _plain_int(text):
    if not re.fullmatch(r"[+-]?[0-9]+", text):
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(text)


def _positive_float(text):
    value = _plain_float(text)
    if not np.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def _rho(text):
    value = _positive_float(text)
    if value > 1e6:
        raise argparse.ArgumentTypeError(f"expected a weight between 0 and 1e6, got {text!r}")
    return value


def _distortion_model(text):
    if text == "auto":
        return text
    if text in {"1", "2", "3", "4", "5"}:
        return int(text)
    raise argparse.ArgumentTypeError(f"expected 1..5 or auto, got {text!r}")


EXIT_CODES_HELP = """exit codes:
  0  result written and reliable
  2  bad input (one line on stderr, nothing written)
  3  result written but flagged unreliable ("reliable": false; each warning on stderr)
  1  internal error (a bug: please report it)
  130  interrupted (Ctrl-C): nothing written, or the whole set if the interrupt came while writing"""


def _plain_positive_int(text):
    value = _plain_int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a whole number > 0, got {text!r}")
    return value


def _plain_non_negative_int(text):
    value = _plain_int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _finite_float(text):
    value = _plain_float(text)
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _strictly_positive_float(text):
    value = _plain_float(text)
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def _square_size(text):
    value = _strictly_positive_float(text)
    if value > MAX_SQUARE_SIZE:
        raise argparse.ArgumentTypeError(f"expected a square side up to {MAX_SQUARE_SIZE:g} (in mm, a 10 m square), "
                                         f"got {text!r}")
    return value


#: Larger chessboard squares are a unit mistake (and make OpenCV's calibration ill-conditioned).
MAX_SQUARE_SIZE = 1e4


def _length_unit(text):
    if not (0 < len(text) <= 20 and text.isprintable() and text.strip() == text):
        raise argparse.ArgumentTypeError(f"expected a short unit name such as mm, got {text!r}")
    return text


def _output_options(p, overwrite: bool = True) -> None:
    """Add --json, --quiet (and --overwrite) to a subcommand."""
    p.add_argument("--json", action="store_true",
                   help="print the full JSON result on stdout instead of the short summary")
    p.add_argument("--quiet", action="store_true",
                   help="no progress messages on stderr (warnings and errors are still printed)")
    if overwrite:
        p.add_argument("--overwrite", action="store_true",
                       help="replace the results of an earlier run at --out (refused otherwise)")


def _preview_option(p, what: str) -> None:
    """Add --no-preview: the picture of the result (``retinalib.viz.previews``) is written unless it is given."""
    p.add_argument("--no-preview", action="store_true",
                   help=f"do not write {what}, the picture of the result (PNG; matplotlib adds ~0.5 s)")


#: Progress is reported for a stage still running after this many seconds.
PROGRESS_DELAY_S = 2.0


def _progress_delay_s() -> float:
    """:data:`PROGRESS_DELAY_S`, or ``$RETINALIB_PROGRESS_DELAY_S`` (the interrupt tests announce stages sooner)."""
    try:
        return max(0.0, float(os.environ.get("RETINALIB_PROGRESS_DELAY_S", PROGRESS_DELAY_S)))
    except ValueError:
        return PROGRESS_DELAY_S


class _Progress:
    """Stage messages on stderr for work that takes longer than :data:`PROGRESS_DELAY_S` (none with ``--quiet``).

    A stage that ends sooner prints nothing, so quick commands (and quick failures) keep stderr to
    the one line that matters.
    """

    def __init__(self, quiet: bool):
        self.quiet = quiet

    @contextlib.contextmanager
    def stage(self, text: str):
        if self.quiet:
            yield
            return
        t0 = time.perf_counter()
        shown = threading.Event()

        def announce():
            shown.set()
            sys.stderr.write(f"retinalib: {text} ...\n")
            sys.stderr.flush()

        timer = threading.Timer(_progress_delay_s(), announce)
        timer.daemon = True
        timer.start()
        try:
            yield
        finally:
            timer.cancel()
        if shown.is_set():
            sys.stderr.write(f"retinalib: {text}: done in {time.perf_counter() - t0:.1f} s\n")
            sys.stderr.flush()


def _say(args, summary: str, payload) -> None:
    """Print the human summary, or with --json the full JSON (``payload``: a dict or JSON text)."""
    if getattr(args, "json", False):
        sys.stdout.write(payload if isinstance(payload, str) else _json_text(payload))
    else:
        sys.stdout.write(summary.rstrip("\n") + "\n")


def _json_text(value) -> str:
    """Indented, strictly valid JSON (NaN and inf become null)."""
    return json.dumps(to_jsonable(value), indent=2, allow_nan=False) + "\n"


def _verdict_exit(reliable: bool, warnings_, flagged: str, written: str) -> int:
    """Print each warning on stderr; when not ``reliable`` say so (``flagged``; ``written``) and return 3, else 0."""
    for message in warnings_:
        sys.stderr.write(f"retinalib: warning: {message}\n")
    if not reliable:
        sys.stderr.write(f"retinalib: {flagged} (\"reliable\": false); {written}\n")
        return EXIT_UNRELIABLE
    return 0


def _refuse_inputs_as_outputs(outputs, inputs) -> None:
    """Refuse an output path that names one of the command's input files (it would be destroyed)."""
    sources = {Path(os.path.abspath(p)): str(p) for p in inputs if p}
    for path in outputs:
        key = Path(os.path.abspath(path))
        if key in sources:
            raise RetinalibError(f"--out: writing {path} would replace the input {sources[key]}; choose another "
                                 "output folder or file name")


def _refuse_existing(args, paths: dict) -> None:
    """Refuse to replace existing output files (``{flag: path}``) unless --overwrite was given."""
    for flag, path in paths.items():
        if path is not None and (path.exists() or path.is_symlink()) and not args.overwrite:
            raise RetinalibError(f"{flag} {path}: already exists; pass --overwrite to replace it or choose another "
                                 "name")


def _write_set(files: dict) -> None:
    """Create the folders and write ``{path: text or bytes}`` as one set."""
    for path in files:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_files(files)
