"""The set-up script a user sources by hand must leave their interactive shell as it was."""

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_sourcing_env_sh_changes_no_shell_options():
    script = f'set +euo pipefail; source "{ROOT}/scripts/env.sh" >/dev/null 2>&1; rc=$?; echo "$rc $-"; false; echo alive'
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=600)
    first, second = proc.stdout.splitlines()[:2]
    rc, flags = first.split()
    assert rc == "0" and "e" not in flags and "u" not in flags
    assert second == "alive"  # a failing command after sourcing does not end the shell


def test_reports_only_names_the_notebooks_when_nothing_matches(capsys):
    import pytest

    from retinalib.apps.reports import main

    with pytest.raises(SystemExit) as exc:
        main(["--only", "99", "--out", "unused"])
    assert exc.value.code == 2 and "01_synthetic_sphere" in capsys.readouterr().err


def test_the_main_job_pairs_only_the_one_core_notebooks():
    """#25/#28: 03 with 08 and 03b with 04 run side by side; the notebooks that use both cores or time themselves
    (02's sweep, 05 and 06's stereo, 07's batch) run alone, and every notebook runs once, in its group's order."""
    from retinalib.apps import reports

    sources = reports.notebook_sources()
    groups = reports.notebook_groups(sources)
    stems = [[s.stem[:3] for s in g] for g in groups]
    assert sorted(s for g in groups for s in g) == sorted(sources)
    for alone in ("01_", "02_", "05_", "06_", "07_"):
        assert [alone] in stems
    assert ["03_", "08_"] in stems and ["03b", "04_"] in stems
    # with --only one of a pair, it runs alone
    only = [s for s in sources if s.stem.startswith("04")]
    assert reports.notebook_groups(only) == [only]
