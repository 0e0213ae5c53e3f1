"""The trust vocabulary shared by both systems: a check's :class:`Finding` and a result's :class:`Verdict`.

A check returns ``None`` (passed) or a finding: the check's id, a message for people and whether it
is critical (the result is flagged ``reliable: false`` and the command line exits with code 3) or
informational. A result keeps its findings; ``reliable`` and ``warnings`` are derived from them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Finding:
    """One failed check: a short name, a message for people and whether it makes the result unreliable."""

    check: str
    message: str
    critical: bool = True

    def as_dict(self) -> dict:
        """``{"check", "critical", "message"}``, as ``result.json`` and the stereo metadata list them."""
        return {"check": self.check, "critical": self.critical, "message": self.message}


def summarise(findings) -> tuple[bool, list[str]]:
    """Return (reliable, warnings) from a list of findings and ``None`` (passed checks).

    >>> summarise([None, Finding("x", "note", critical=False)])
    (True, ['note'])
    """
    found = present(findings)
    return not any(f.critical for f in found), [f.message for f in found]


def present(findings) -> tuple:
    """Return the findings of a list of findings and ``None`` (passed checks), in order."""
    return tuple(f for f in findings if f is not None)


class Verdict:
    """Mixin of a result that keeps its checks' ``findings``: its ``reliable`` and ``warnings`` (see :func:`summarise`)."""

    @property
    def reliable(self) -> bool:
        return summarise(self.findings)[0]

    @property
    def warnings(self) -> list[str]:
        return summarise(self.findings)[1]
