"""``python -m retinalib.cli``: the ``retinalib`` command."""

from retinalib.cli.entry import run

run()
