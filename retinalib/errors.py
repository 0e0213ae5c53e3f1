"""Project exceptions: every bad input becomes one of these, with a clear message."""


class RetinalibError(ValueError):
    """Base class of retinalib errors; a ``ValueError`` so callers can catch either."""


class InputError(RetinalibError):
    """Input data are malformed (names the file, row, column or image at fault)."""


class UpgradeError(RetinalibError):
    """The Euclidean upgrade is ill-conditioned or collapsed the reconstruction."""
