"""Paired evidence for a claim that one method is below another: per matched trial, not pooled means.

Two methods run on the same scenes (same seed and noise level) give matched pairs. The claim
"A below B" is judged on the differences d = A - B: their mean and its standard error (the
trials are independent; the noise levels are pooled into one condition), and, beside them,
how many pairs have A below B (a sign count). The verdict has three values:

- ``agree``: the mean difference is below zero by more than 2 standard errors;
- ``disagree``: it is above zero by more than 2 standard errors;
- ``inconclusive``: within 2 standard errors of zero (the data cannot tell the two apart).

>>> c = PairedComparison.of([0.10, 0.20, 0.30, 0.40], [0.20, 0.30, 0.40, 0.50])
>>> c.verdict, c.n_lower, round(c.mean_difference, 6)
('agree', 4, -0.1)
>>> PairedComparison.of([0.1, 0.3], [0.2, 0.2]).verdict  # one above, one below: no evidence either way
'inconclusive'
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: A mean difference counts as evidence beyond this many standard errors.
EVIDENCE_SE = 2.0


@dataclass(frozen=True)
class PairedComparison:
    """The differences A - B over ``n`` matched pairs: mean, standard error, pairs with A below B."""

    n: int
    mean_difference: float
    standard_error: float
    n_lower: int

    @classmethod
    def of(cls, a, b) -> PairedComparison:
        """The comparison of matched values ``a`` and ``b`` (pairs with a non-finite value are left out)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        if a.shape != b.shape or a.ndim != 1:
            raise ValueError(f"paired values must be two 1-D arrays of one length, got shapes {a.shape} and {b.shape}")
        d = (a - b)[np.isfinite(a) & np.isfinite(b)]
        n = int(d.size)
        se = float(np.std(d, ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
        return cls(n, float(np.mean(d)) if n else float("nan"), se, int(np.sum(d < 0)))

    @property
    def verdict(self) -> str:
        """``agree`` / ``disagree`` / ``inconclusive`` for the claim "A below B" (see the module)."""
        if self.n < 2 or not math.isfinite(self.standard_error):
            return "inconclusive"
        if self.mean_difference + EVIDENCE_SE * self.standard_error < 0:
            return "agree"
        if self.mean_difference - EVIDENCE_SE * self.standard_error > 0:
            return "disagree"
        return "inconclusive"

    @property
    def sign_verdict(self) -> str:
        """The same verdicts from the sign count alone, for "A below B in most pairs": the share of pairs with
        A lower against one half, 2 binomial standard errors (sqrt(n) / 2 pairs) either side."""
        if self.n < 1:
            return "inconclusive"
        excess, se = self.n_lower - self.n / 2.0, math.sqrt(self.n) / 2.0
        return "agree" if excess > EVIDENCE_SE * se else "disagree" if excess < -EVIDENCE_SE * se else "inconclusive"

    def text(self, lower: str, higher: str, digits: int = 4) -> str:
        """E.g. ``CABA - ABA = -0.0010 ± 0.0018 (SE, n = 110; CABA lower in 61)``."""
        return (f"{lower} - {higher} = {self.mean_difference:+.{digits}f} ± {self.standard_error:.{digits}f} "
                f"(SE, n = {self.n}; {lower} lower in {self.n_lower})")

    def row(self) -> dict:
        return {"n": self.n, "mean_difference": self.mean_difference, "standard_error": self.standard_error,
                "n_lower": self.n_lower, "verdict": self.verdict}


def paired_table(rows, comparisons, key: str = "e1", condition=("family", "distorted"), level: str = "variance_px2",
                 trial: str = "seed", method: str = "method") -> list[dict]:
    """Paired comparisons of ``rows`` (one per run: condition, level, trial, method, ``key``).

    ``comparisons``: pairs ``(lower, higher)`` of method labels, the claim being "lower below
    higher". Per condition, one row over every level and trial (``level`` ``"all"``) and one per
    level; runs are matched on (level, trial). A run missing for one of the two methods is left out.
    """
    out = []
    conditions = list(dict.fromkeys(tuple(r[c] for c in condition) for r in rows))
    for cond in conditions:
        sel = [r for r in rows if tuple(r[c] for c in condition) == cond]
        levels = list(dict.fromkeys(r[level] for r in sel))
        for lower, higher in comparisons:
            value = {(r[method], r[level], r[trial]): r[key] for r in sel}
            for lv in ("all", *levels):
                keys = [(r[level], r[trial]) for r in sel if r[method] == lower and (lv == "all" or r[level] == lv)]
                keys = [k for k in keys if (higher, *k) in value]
                comp = PairedComparison.of([value[(lower, *k)] for k in keys], [value[(higher, *k)] for k in keys])
                out.append({**dict(zip(condition, cond)), "lower": lower, "higher": higher, level: lv, "key": key,
                            **comp.row()})
    return out


def comparison_of(row: dict, prefix: str = "") -> PairedComparison:
    """The :class:`PairedComparison` of one row of :func:`paired_table` (or of ``prefix``-named fields).

    A value saved as JSON ``null`` (a NaN: one pair has no standard error) reads as NaN.

    >>> comparison_of({"paired_n": 1, "paired_mean_difference": 0.5, "paired_standard_error": None,
    ...                "paired_n_lower": 0}, "paired_").verdict
    'inconclusive'
    """
    value = lambda key: float("nan") if row[prefix + key] is None else float(row[prefix + key])  # noqa: E731
    return PairedComparison(int(row[prefix + "n"]), value("mean_difference"), value("standard_error"),
                            int(row[prefix + "n_lower"]))
