"""The ``retinalib`` command: one module per command group (``main`` parses and dispatches, ``entry`` starts it)."""
