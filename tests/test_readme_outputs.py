"""Every output the README shows is what its command prints today (#27, item 2).

The README's example inputs are made by the ``retinalib synth ... --out runs/...`` commands of its code blocks;
then every ``$ retinalib ...`` command it shows is run, in the README's order, in one empty folder, and the lines
it printed are compared with the lines shown under it. Stage lines (``retinalib: ...``, on stderr) are compared
when the README shows them, with their run time masked; a block whose output is abbreviated (``...``) or whose
inputs no README command makes is listed in :data:`NOT_RUN` with the reason.
"""

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # every README command run as a process: left out by -m "not slow"


README = Path(__file__).resolve().parents[1] / "README.md"
#: The docs pages whose shown commands are run too, after the README's (the README makes their inputs).
DOCS = [README.parent / "docs" / name for name in ("curvature.md", "stereo.md", "cli.md", "formats.md", "library.md",
                                                    "batch.md", "benchmarks.md", "troubleshooting.md", "methods.md",
                                                    "notebooks.md")]
#: Shown commands not run here, and why (each is a gap for #27 to close, not a pass).
NOT_RUN = {}
#: Shown outputs abbreviated with ``...``: the numbers shown are compared, at the digits shown, with the JSON printed.
ABBREVIATED_JSON = ("retinalib stereo-eval ",)
_PAIR = re.compile(r'"([\w.]+)": (-?[0-9.]+)')
_TIME = re.compile(r"done in [0-9.]+ s")


def _blocks(text: str) -> list[list[str]]:
    blocks, current = [], None
    for line in text.splitlines():
        if line.startswith("```"):
            if current is None:
                current = []
            else:
                blocks.append(current)
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def _logical(lines: list[str]) -> list[str]:
    """Join the lines continued by a trailing backslash."""
    out, pending = [], ""
    for line in lines:
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1].rstrip() + " "
        else:
            out.append((pending + line.strip()) if pending else line)
            pending = ""
    return out


def readme_examples():
    """(setup commands, [(shown command, shown output lines)]) from the README, then its docs pages."""
    setup, shown = [], []
    for block in [b for page in (README, *DOCS) for b in _blocks(page.read_text())]:
        lines = _logical(block)
        if any(line.startswith("$ ") for line in lines):
            for line in lines:
                if line.startswith("$ "):
                    shown.append((line[2:].strip(), []))
                elif shown:
                    shown[-1][1].append(line)
        else:
            for line in lines:
                cmd = line.split("#")[0].strip()
                if cmd.startswith(("retinalib synth", "retinalib example-")) and "--out runs/" in cmd:
                    setup.append(cmd)
    return setup, shown


def _run(cmd: str, cwd: Path) -> tuple[list[str], list[str]]:
    argv = shlex.split(cmd)
    assert argv[0] == "retinalib"
    done = subprocess.run([sys.executable, "-m", "retinalib.cli", *argv[1:]], cwd=cwd, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode in (0, 3), f"{cmd}: exit {done.returncode}\n{done.stderr}"
    return done.stdout.splitlines(), done.stderr.splitlines()


def _compare_abbreviated(cmd, shown, printed: dict) -> None:
    """Every ``"key": number`` shown equals the printed value rounded to the digits shown; a line that opens
    with ``"section": {`` looks its keys up in that section."""
    checked = 0
    for line in shown:
        section = re.match(r'\s*"(\w+)": \{', line)
        where = printed[section.group(1)] if section else printed
        for key, number in _PAIR.findall(line):
            digits = len(number.split(".")[1]) if "." in number else 0
            assert round(where[key], digits) == pytest.approx(float(number), abs=10 ** -digits / 2), (cmd, key)
            checked += 1
    assert checked >= 5, cmd


def test_every_shown_output_is_what_the_command_prints(tmp_path):
    setup, shown = readme_examples()
    assert len(setup) >= 2 and len(shown) >= 5
    for cmd in setup:
        _run(cmd, tmp_path)
    compared = 0
    for cmd, expected in shown:
        if any(cmd.startswith(prefix) for prefix in NOT_RUN):
            continue
        out, err = _run(cmd, tmp_path)
        if cmd.startswith(ABBREVIATED_JSON):
            _compare_abbreviated(cmd, expected, json.loads("\n".join(out)))
            compared += 1
            continue
        want_stage = [_TIME.sub("done in ? s", line) for line in expected if line.startswith("retinalib: ")]
        got_stage = [_TIME.sub("done in ? s", line) for line in err if line.startswith("retinalib: ")]
        assert [line for line in expected if not line.startswith("retinalib: ")] == out, cmd
        if want_stage:
            assert want_stage == got_stage, cmd
        compared += 1
    assert compared == len(shown) - len(NOT_RUN)


def test_every_docs_page_is_linked_from_the_readme_and_checked_here():
    pages = sorted(p.name for p in (README.parent / "docs").glob("*.md"))
    assert sorted([p.name for p in DOCS] + ["citing.md", "design.md", "notation.md"]) == pages
    readme = README.read_text()
    assert all(f"docs/{name}" in readme for name in pages), "a docs page the README does not lead to"
    assert readme.count("\n") < 350  # #27: a README that leads, the reference in docs/
