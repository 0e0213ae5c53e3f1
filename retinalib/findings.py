"""The trust vocabulary shared by both systems: a check's :class:`Finding` and a result's :class:`Verdict`.

A check returns ``None`` (passed) or a finding: the check's id, a message for people and whether it
is critical (the result is flagged ``reliable: false`` and the command line exits with code 3) or
informational. A result keeps its findings; ``reliable`` and ``warnings`` are derived from them.
"""

from __future__ import annotations

from dataclasses import dataclass


def _remedies() -> dict:
    """What to try next, per check whose message does not say it already (:attr:`Finding.remedy`).

    Built when a finding is made, so that options are named as its caller names them: ``--focal-px`` in
    a command, ``focal_px`` in the library (:func:`retinalib.errors.argument`).
    """
    from retinalib.errors import argument as a

    camera = f"give the focal length ({a('focal_px')}) or a calibration ({a('calibration')})"
    poses = f"take the frames closer together (a smaller motion per frame), or give {a('poses')}"
    return {
        "convergence": f"check the correspondences for wrong matches, or try {a('method', 'persp-caba')} (no "
                       "distortion model to estimate)",
        "residual structure": f"{camera}, let the distortion model be chosen ({a('distortion_model', 'auto')}), "
                              "and check the images' order and the matches (overlay.png)",
        "curvature range": "check that every image shows the same eye and that the matches are right (overlay.png); "
                           f"with an affine method use a persp one and {a('focal_px')}",
        "interval width": f"add views or a wider field (more parallax), or {camera}; compare eyes only by more than "
                          "the interval",
        "competing minima": f"add views with more parallax, or {camera}: the images do not choose between the starts "
                            "(result.json's details list them)",
        "lens models": f"give the lens's distortion by a calibration ({a('calibration')}), or add views with more "
                       "parallax; result.json's model_selection lists each model's curvature",
        "start screen": "check the matches for a point far off the others (overlay.png), or add views with more "
                        "parallax",
        "surface side": "check the images' order (the two images of a stereo pair swapped?) and the matches",
        "upgrade conditioning": f"use a persp method ({a('method', 'persp-caba-ldu')}) with {a('focal_px')}",
        "eye size": f"check the length's value and the two images it is measured between ({a('baseline_images')})",
        "radius sigma": "give images taken from distinct camera positions (a stereo pair, two fields)",
        "focal profile": f"{camera}",
        "rectification": f"recalibrate the rig on chessboard pairs taken with it (calibrate-rig), or check that "
                         "left and right are not swapped",
        "left-right consistency": "check that both images show the same scene, and widen the disparity search "
                                  f"({a('min_disparity')} / {a('max_disparity')})",
        "sub-pixel matching": f"give two images of similar exposure and focus, or a larger {a('refine_window')}",
        "empty map": "check that the images show one textured scene, and the disparity search "
                     f"({a('min_disparity')} / {a('max_disparity')})",
        "sparse matches": "look at the preview before trusting the map, or give the rig's calibration",
        "innovation offset": f"check that frame's pose (frames.csv, poses.json), or {poses}",
        "innovation scatter": f"check that frame's pose and depth (frames.csv), or {poses}",
        "gated share": poses,
        "agreeing share": poses,
        "overlap": poses,
        "tracking residual": poses,
        "tracking agreement": poses,
        "tracking basin": poses,
        "tracking failure": poses,
        "sigma scale": f"check the rig's calibration and the poses ({a('poses')}, or the tracking in frames.csv)",
        "depth density": "check that the frame's right image belongs to its left one and shows texture",
        "rig": "recalibrate the rig (calibrate-rig) with more chessboard pairs, spread over the field",
    }


@dataclass(frozen=True)
class Finding:
    """One failed check: a short name, a message for people, whether it makes the result unreliable, and what to
    try next (``remedy``; by default the one :func:`_remedies` lists for the check, None where the message says)."""

    check: str
    message: str
    critical: bool = True
    remedy: str | None = None

    def __post_init__(self):
        if self.remedy is None:
            object.__setattr__(self, "remedy", _remedies().get(self.check))

    @property
    def text(self) -> str:
        """The message and what to try next, as the warnings print it."""
        return self.message if not self.remedy else f"{self.message}. What to try: {self.remedy}"

    def as_dict(self) -> dict:
        """``{"check", "critical", "message", "remedy"}``, as ``result.json`` and the stereo metadata list them."""
        return {"check": self.check, "critical": self.critical, "message": self.message, "remedy": self.remedy}


def summarise(findings) -> tuple[bool, list[str]]:
    """Return (reliable, warnings) from a list of findings and ``None`` (passed checks).

    >>> summarise([None, Finding("x", "note", critical=False)])
    (True, ['note'])
    """
    found = present(findings)
    return not any(f.critical for f in found), [f.text for f in found]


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
