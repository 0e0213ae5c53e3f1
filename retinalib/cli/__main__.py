"""``python -m retinalib.cli``: the ``retinalib`` command."""

from retinalib.cli.main import run

run()
