"""Image roles from the geometry: which images are stereo pairs, which show one field.

An ETDRS set is fields (F1, F2, ...) each photographed as a stereo pair: the two images of a pair
look at the same retinal spot from pupil positions a few millimetres apart, and different fields
look at spots a field separation apart (15-20 degrees of the globe). The camera's own viewing
directions do not tell them apart (a pair's axes converge on its spot by as much as neighbouring
fields differ), but where each image's principal ray meets the reconstructed globe does: the two
images of a pair meet it at one spot, other fields a field separation away. Roles are never
taken from the order or the names of the images.
"""

from __future__ import annotations

import numpy as np

#: Two images are a stereo pair when their principal rays meet the globe this close (degrees at the
#: globe's centre; measured: 0.0-0.1 for the pairs of the independent generator, field separations 10-21)
STEREO_MAX_DEG = 3.0
#: ... and each is at most this share of either image's distance to any third image.
STEREO_MAX_SHARE = 0.3


def principal_spots_deg(rotations, centers, sphere_center, sphere_radius) -> np.ndarray:
    """Return the angles (v, v), degrees at the globe's centre, between where the images' principal rays
    meet the sphere (the far intersection: the camera's nodal point lies inside the globe; NaN for
    a ray that misses it)."""
    from retinalib.curvature.texture import ray_sphere_far

    rotations = np.asarray(rotations, float)
    spots = ray_sphere_far(centers, rotations[:, 2, :], sphere_center, sphere_radius) - np.asarray(sphere_center)
    spots /= np.linalg.norm(spots, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(spots @ spots.T, -1.0, 1.0)))


def identify_roles(rotations, centers, sphere_center, sphere_radius, names) -> dict:
    """Return the stereo pairs and fields of a reconstruction, by where the principal rays meet the globe.

    Pairs are mutual nearest images whose spots lie within ``STEREO_MAX_DEG`` of each other and
    within ``STEREO_MAX_SHARE`` of either one's distance to any other image; fields are the pairs
    and the remaining single images. Returns {"stereo_pairs": [[a, b], ...] (names), "fields":
    [[...], ...], "pair_views": [(i, j), ...], "spot_angle_deg": the (v, v) matrix}.
    """
    ang = principal_spots_deg(rotations, centers, sphere_center, sphere_radius)
    v = len(ang)
    masked = ang + np.diag(np.full(v, np.inf))
    nearest = np.argmin(masked, axis=1)
    pairs = []
    for i in range(v):
        j = int(nearest[i])
        if j <= i or nearest[j] != i or ang[i, j] > STEREO_MAX_DEG:
            continue
        others = [k for k in range(v) if k not in (i, j)]
        if others and ang[i, j] > STEREO_MAX_SHARE * min(masked[i, others].min(), masked[j, others].min()):
            continue
        pairs.append((i, j))
    paired = {i for p in pairs for i in p}
    fields = [list(p) for p in pairs] + [[i] for i in range(v) if i not in paired]
    fields.sort(key=min)
    return {"stereo_pairs": [[names[i], names[j]] for i, j in pairs],
            "fields": [[names[i] for i in f] for f in fields],
            "pair_views": pairs,
            "spot_angle_deg": np.round(ang, 3).tolist()}


def named_fields(names) -> dict | None:
    """Return {name: field} when every name carries an ETDRS role (``F1A``, ``F2R``, ``f3``...), else None."""
    import re

    fields = {}
    for name in names:
        match = re.fullmatch(r"[Ff](\d+)[ABLRablr]?", str(name))
        if match is None:
            return None
        fields[str(name)] = int(match.group(1))
    return fields


def check_named_roles(roles: dict, names) -> str | None:
    """Return a warning when the images' names (F1A, F1B, ...) pair them otherwise than the geometry does."""
    fields = named_fields(names)
    if fields is None:
        return None
    named = {tuple(sorted(p)) for p in ([a, b] for a in fields for b in fields if a < b and fields[a] == fields[b])}
    found = {tuple(sorted(p)) for p in roles["stereo_pairs"]}
    if named == found:
        return None
    text = (lambda pairs: "; ".join(" and ".join(p) for p in sorted(pairs)) or "none")
    return (f"the image names pair {text(named)} as stereo pairs, the geometry pairs {text(found)} (where the "
            "principal rays meet the globe): are the images in the right order, or named after the right fields?")
