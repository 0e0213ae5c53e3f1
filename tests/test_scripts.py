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
