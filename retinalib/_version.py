"""The package version (one place; the package, its outputs and setuptools read it here)."""

__version__ = "0.1.0"
