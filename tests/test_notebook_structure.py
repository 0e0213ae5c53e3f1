"""Every notebook is teaching material: its question, its equations, intuition, thin cells, exercises.

Checked on the jupytext sources, without running them (the runs are in test_notebooks.py).
"""

import ast
import re

import jupytext
import pytest

from retinalib.apps.reports import notebook_sources

MAX_FUNCTION_LINES = 10
SOURCES = notebook_sources()


def _cells(source):
    return jupytext.read(source).cells


def _markdown(source):
    return [c.source for c in _cells(source) if c.cell_type == "markdown"]


def _parameters(source) -> set[str]:
    cell = next(c for c in _cells(source) if "parameters" in c.metadata.get("tags", []))
    return {t.id for node in ast.parse(cell.source).body if isinstance(node, ast.Assign) for t in node.targets}


def test_there_are_notebooks():
    assert len(SOURCES) >= 6


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_opens_with_its_question_and_equations(source):
    md = _markdown(source)
    assert "**Question.**" in md[0], f"{source.name}: the first cell states the notebook's question"
    equations = [m for m in md if m.lstrip().startswith("## The equations")]
    assert equations, f"{source.name}: a '## The equations' cell"
    assert "$$" in equations[0] and "\\" in equations[0], f"{source.name}: equations in LaTeX display math"
    assert re.search(r"eq\. ?\d", equations[0]), f"{source.name}: equations cited by the paper's number"


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_explains_each_method_with_intuition(source):
    assert any("**Intuition" in m for m in _markdown(source)), f"{source.name}: an intuition paragraph"


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_ends_with_exercises_that_name_parameters(source):
    last = _cells(source)[-1]
    assert last.cell_type == "markdown" and last.source.lstrip().startswith("## Try it yourself"), \
        f"{source.name}: the last cell is '## Try it yourself'"
    exercises = re.findall(r"^\d+\. (.*(?:\n(?!\d+\. ).*)*)", last.source, flags=re.M)
    assert 2 <= len(exercises) <= 3, f"{source.name}: 2-3 numbered exercises, found {len(exercises)}"
    params = _parameters(source)
    for text in exercises:
        named = set(re.findall(r"`([A-Z][A-Z0-9_]*)", text))
        assert named & params, f"{source.name}: exercise names no parameter of the parameters cell: {text[:80]!r}"


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_code_cells_stay_thin(source):
    for cell in _cells(source):
        if cell.cell_type != "code":
            continue
        code = "\n".join(line for line in cell.source.splitlines() if not line.lstrip().startswith(("%", "!")))
        for node in ast.walk(ast.parse(code)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                length = node.end_lineno - node.lineno + 1
                assert length <= MAX_FUNCTION_LINES, (f"{source.name}: {node.name} is {length} lines in a cell; "
                                                      f"move it into the library")


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_every_number_is_computed_here(source):
    text = source.read_text().lower()
    for phrase in ("measured while developing", "not recomputed", "measured in development"):
        assert phrase not in text, f"{source.name}: '{phrase}': compute it in the notebook or remove it"
