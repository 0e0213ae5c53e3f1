"""The README's benchmark figures are the committed benchmark's, not typed (issue #15)."""

import json

from retinalib import reports


def test_readme_stereo_table_is_the_committed_benchmark():
    result = json.loads((reports.REPORTS / "benchmarks" / "stereo.json").read_text())
    readme = (reports.ROOT / "README.md").read_text()
    start, end = reports.README_BLOCK
    block = readme[readme.index(start) + len(start):readme.index(end)].strip()
    assert block == reports.stereo_benchmark_markdown(result)
    # every speed target has its verdict, computed from the ratio
    for key, target in reports.STEREO_SPEED_TARGETS.items():
        ratio = result["matchers"][key]["ratio_to_sgbm"]
        assert f"<= {target:g}x: {'met' if ratio <= target else 'not met'}" in block


def test_update_readme_block_rewrites_only_between_its_markers(tmp_path):
    start, end = reports.README_BLOCK
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{start}\nold table\n{end}\nafter\n")
    assert reports.update_readme_block(readme, "new table")
    assert readme.read_text() == f"# title\n\nbefore\n{start}\nnew table\n{end}\nafter\n"
    assert not reports.update_readme_block(readme, "new table")  # unchanged: not rewritten
