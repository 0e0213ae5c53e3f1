"""The README's findings and the benchmark figures of its docs pages are the committed reports', not typed (issues #15,
#25)."""

import json

import pytest

from retinalib.apps import reports


def _block(name):
    readme = reports.block_page(name).read_text()
    start, end = reports.readme_markers(name)
    return readme[readme.index(start) + len(start):readme.index(end)].strip()


@pytest.mark.parametrize("name", sorted(reports.README_BLOCKS))
def test_readme_block_is_the_committed_benchmark(name):
    path = reports.REPORTS / "benchmarks" / f"{name}.json"
    if not path.exists():
        pytest.skip(f"{path} is written by the main job")
    assert _block(name) == reports.README_BLOCKS[name](json.loads(path.read_text()))


def test_stereo_targets_have_their_verdict():
    result = json.loads((reports.REPORTS / "benchmarks" / "stereo.json").read_text())
    block = _block("stereo")
    for key, target in reports.STEREO_SPEED_TARGETS.items():
        ratio = result["matchers"][key]["ratio_to_sgbm"]
        assert f"<= {target:g}x: {'met' if ratio <= target else 'not met'}" in block


def test_update_readme_block_rewrites_only_between_its_markers(tmp_path):
    start, end = reports.readme_markers("stereo")
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{start}\nold table\n{end}\nafter\n")
    assert reports.update_readme_block(readme, "stereo", "new table")
    assert readme.read_text() == f"# title\n\nbefore\n{start}\nnew table\n{end}\nafter\n"
    assert not reports.update_readme_block(readme, "stereo", "new table")  # unchanged: not rewritten


@pytest.mark.parametrize("name", sorted(reports.README_TABLE_BLOCKS))
def test_readme_findings_are_the_committed_tables(name):
    """The README's findings are written from the tables (issue #25), so a regenerated table cannot leave them stale."""
    assert _block(name) == reports.README_TABLE_BLOCKS[name](reports.REPORTS / "tables").strip()


def test_findings_leave_out_what_has_no_table(tmp_path):
    from retinalib.evaluation.readme_findings import findings_markdown

    assert findings_markdown(tmp_path) == ""  # no tables: no finding, not a stale one


def test_every_block_has_its_page():
    for name in (*reports.README_BLOCKS, *reports.README_TABLE_BLOCKS):
        start, end = reports.readme_markers(name)
        text = reports.block_page(name).read_text()
        assert text.count(start) == 1 and text.count(end) == 1, name
