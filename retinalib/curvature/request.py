"""One curvature request: files + sidecar + options -> a result; the ``curvature`` commands and the batch call it.

:class:`CurvatureOptions` holds what a user chooses (method, camera, metric scale, prior weight); the two
entry points read the inputs, check the options against the data before any long work starts, and run
the route the method names:

- :func:`curvature_from_csv`: a correspondence CSV and its JSON sidecar (image size, focal length,
  aperture, metric scale), as ``retinalib curvature`` reads them;
- :func:`curvature_from_images`: 2-7 photographs of one eye, matched first (``curvature-images``).

Errors are :class:`~retinalib.errors.RetinalibError` naming the file or the option at fault (by its
keyword, or by its command-line flag when a command runs the request: :func:`retinalib.errors.argument`).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from retinalib.curvature.methods import DISTORTION_MODELS, Method, parse_method
from retinalib.errors import InputError, RetinalibError, argument
from retinalib.io.correspondences import read_correspondences, read_sidecar, validate_image_size
from retinalib.io.images import read_image

#: The method a request runs when none is chosen.
DEFAULT_METHOD = "persp-caba-ldu"
#: Distortion-model choices: none estimated, one of the five models of table I, or the lowest BIC.
DISTORTION_CHOICES = (None, *DISTORTION_MODELS, "auto")


@dataclass
class CurvatureOptions:
    """What a curvature request chooses; every field has the command's default (``None``: decided from the data).

    ``method``: one of :data:`~retinalib.curvature.methods.METHODS` (default
    :data:`DEFAULT_METHOD`); ``distortion_model``: one of :data:`DISTORTION_CHOICES`; ``calibration``:
    a calibration JSON path; ``focal_px``: focal length (principal point at the image centre);
    ``field_deg``: the field across the aperture, prior of an unknown focal length; ``baseline_mm``
    (+ ``baseline_images``, two image ids) or ``camera_distance_mm``: one metric length; ``rho``: weight
    of the sphere / ellipsoid prior; ``sphere_weight``: affine upgrade only; ``image_size``: (W, H) px
    when the sidecar has none. Checked once, on construction, for what a type cannot say.

    >>> CurvatureOptions(method="persp-caba").method
    'persp-caba'
    >>> CurvatureOptions(distortion_model=7)
    Traceback (most recent call last):
    ...
    retinalib.errors.InputError: distortion_model: expected one of None, 1, 2, 3, 4, 5, 'auto', got 7
    """

    method: str | None = None
    distortion_model: int | str | None = None
    calibration: str | None = None
    focal_px: float | None = None
    field_deg: float | None = None
    baseline_mm: float | None = None
    baseline_images: tuple[str, str] | None = None
    camera_distance_mm: float | None = None
    rho: float | None = None
    sphere_weight: float = 0.0
    image_size: tuple[int, int] | None = None
    #: Where a metric scale taken from a sidecar came from (its errors name the file, not a flag never given).
    metric_source: str | None = None
    #: "eye": the images came through an eye's optics, whose bias is named (retinalib.curvature.eye_optics);
    #: "pinhole": rendered without one (synth-fundus's default), nothing to name; None: the sidecar's, else "eye".
    optics: str | None = None

    def __post_init__(self):
        from retinalib.curvature.eye_optics import OPTICS_CHOICES

        if self.method is not None:
            parse_method(self.method)
        if self.optics is not None and self.optics not in OPTICS_CHOICES:
            raise InputError(f"optics: expected one of {', '.join(OPTICS_CHOICES)}, got {self.optics!r}")
        if self.distortion_model not in DISTORTION_CHOICES or isinstance(self.distortion_model, bool):
            raise InputError(f"distortion_model: expected one of {', '.join(map(repr, DISTORTION_CHOICES))}, "
                             f"got {self.distortion_model!r}")
        if self.baseline_images is not None:
            self.baseline_images = tuple(str(v) for v in self.baseline_images)

    @classmethod
    def from_namespace(cls, namespace) -> CurvatureOptions:
        """The options of a parsed ``curvature`` / ``curvature-images`` command line (other attributes ignored)."""
        return cls(**{f.name: getattr(namespace, f.name) for f in dataclasses.fields(cls)
                      if hasattr(namespace, f.name)})

    @property
    def chosen_method(self) -> str:
        return self.method or DEFAULT_METHOD

    @property
    def parsed_method(self) -> Method:
        """The chosen method, parsed (:class:`~retinalib.curvature.methods.Method`)."""
        return parse_method(self.chosen_method)


class _Silent:
    """The progress reporter of a request nobody watches."""

    @staticmethod
    def stage(text: str):
        return contextlib.nullcontext()


#: ``curvature-images`` takes this many images of one eye (two: one stereo pair; seven: the ETDRS fields).
MIN_IMAGES, MAX_IMAGES = 2, 7


def curvature_from_csv(correspondences, options: CurvatureOptions | None = None, progress=None):
    """Read, check and reconstruct ``correspondences`` as ``retinalib curvature`` does; return (result, table).

    ``correspondences``: the CSV path (its sidecar is the ``.json`` of the same name); ``options``: a
    :class:`CurvatureOptions` (default: the command's defaults). A metric scale not given by the options
    may come from the sidecar's ``baseline_mm`` (+ ``baseline_images``) or ``camera_distance_mm``.
    """
    options = dataclasses.replace(options or CurvatureOptions())  # a copy: the sidecar may fill it in
    progress = progress or _Silent()
    table = read_correspondences(correspondences)
    size = options.image_size
    where = argument("image_size")
    sidecar_path = Path(correspondences).with_suffix(".json")
    sidecar = read_sidecar(correspondences)
    _sidecar_metric(options, sidecar_path, sidecar)
    if size is not None and sidecar.get("image_size") is not None and tuple(size) != tuple(sidecar["image_size"]):
        raise RetinalibError(f"{argument('image_size', size[0], size[1])} contradicts {sidecar_path} "
                             f"({sidecar['image_size'][0]} x {sidecar['image_size'][1]})")
    if size is None:
        size = sidecar.get("image_size")
        where = str(sidecar_path)
        if size is None:
            raise RetinalibError(f"{correspondences}: image size unknown; pass {argument('image_size', 'W', 'H')} "
                                 "or put {'image_size': [W, H]} in a JSON sidecar of the same name")
    size = validate_image_size(tuple(size), where)
    table.require_inside(size)
    validate_options(options, size, table.image_ids, sidecar.get("focal_px"))
    with progress.stage(f"reconstructing with {options.chosen_method} ({table.n_points} points, "
                        f"{table.n_views} images)"):
        try:
            aperture = None if "aperture" not in sidecar else (*sidecar["aperture"], f"{sidecar_path}")
            if aperture is not None:
                _check_inside_aperture(table.observations_px, aperture)
            if options.optics is None:
                options.optics = sidecar.get("optics")
            result = _reconstruct(options, table, size, sidecar_focal_px=sidecar.get("focal_px"), aperture=aperture)
        except RetinalibError as exc:
            if str(correspondences) in str(exc):
                raise
            raise RetinalibError(f"{correspondences}: {exc}") from None
    return result, table


def _sidecar_metric(options, sidecar_path: Path, data: dict) -> None:
    """Take a persp method's metric scale from the sidecar ``data`` (:func:`read_sidecar`: ``baseline_mm``,
    ``baseline_images``, ``camera_distance_mm``) when no option gives one."""
    if not options.parsed_method.perspective or not data \
            or options.baseline_mm is not None or options.camera_distance_mm is not None:
        return
    for key in ("baseline_mm", "camera_distance_mm"):
        value = data.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise RetinalibError(f"{sidecar_path}: {key} must be a length in mm, got {value!r}")
    if data.get("baseline_mm") is not None and data.get("camera_distance_mm") is not None:
        raise RetinalibError(f"{sidecar_path}: give one metric scale, baseline_mm or camera_distance_mm, not both")
    images = data.get("baseline_images")
    if images is not None and not (isinstance(images, list) and len(images) == 2
                                   and all(isinstance(v, str) for v in images) and "baseline_mm" in data):
        raise RetinalibError(f"{sidecar_path}: baseline_images must be two image ids and needs baseline_mm, "
                             f"got {images!r}")
    options.baseline_mm, options.camera_distance_mm = data.get("baseline_mm"), data.get("camera_distance_mm")
    options.baseline_images = options.baseline_images or images
    options.metric_source = str(sidecar_path)  # errors in these values name the sidecar, not flags never given


def validate_options(options, size, image_ids, sidecar_focal_px=None) -> None:
    """Check the camera, metric and method options against the data before any long work starts."""
    if options.parsed_method.perspective:
        if options.sphere_weight:
            raise RetinalibError(f"{argument('sphere_weight')} applies to the affine methods only")
        _metric(options, image_ids)
        _intrinsics(options, size, sidecar_focal_px)
    elif options.field_deg is not None:
        raise RetinalibError(f"{argument('field_deg')} applies to the persp methods (the affine ones estimate no focal length)")
    elif options.focal_px is not None:
        _check_focal(options.focal_px, size)


def _metric(options, image_ids):
    """Return the MetricScale of the options ``baseline_mm`` (+ ``baseline_images``) or ``camera_distance_mm``, or None."""
    source = options.metric_source
    name = (lambda key: f"{source}: {key}") if source else argument  # sidecar keys, or the options
    if options.baseline_mm is not None and options.camera_distance_mm is not None:
        raise RetinalibError(f"give one metric scale: {argument('baseline_mm')} or {argument('camera_distance_mm')}, "
                             "not both")
    for flag, value in ((name("baseline_mm"), options.baseline_mm),
                        (name("camera_distance_mm"), options.camera_distance_mm)):
        if value is not None and not (np.isfinite(value) and 0.01 <= value <= 1000):
            raise RetinalibError(f"{flag} must be a length in mm between 0.01 and 1000, got {value!r}")
    if options.baseline_images is not None and options.baseline_mm is None:
        raise RetinalibError(f"{argument('baseline_images')} needs {argument('baseline_mm')}")
    views = ()  # none named: the stereo pair the reconstruction identifies
    if options.baseline_images and options.baseline_mm is not None:
        views, label = [], name("baseline_images")
        for image in options.baseline_images:
            if image not in image_ids:
                raise RetinalibError(f"{label}: no image {image!r} (images: {', '.join(image_ids)})")
            views.append(image_ids.index(image))
        if views[0] == views[1]:
            raise RetinalibError(f"{label}: give two different images")
    if options.baseline_mm is None and options.camera_distance_mm is None:
        return None
    from retinalib.curvature.result import MetricScale  # loads the solvers: after the checks

    if options.baseline_mm is not None:
        return MetricScale.baseline(options.baseline_mm, views)
    return MetricScale.camera_distance(options.camera_distance_mm, 0)


def _reconstruct(options, table, size, sidecar_focal_px=None, aperture=None):
    """Run the perspective (default) or affine pipeline chosen by ``options.method`` on a correspondence table; with
    ``options.optics`` "eye" the result names the bias of the eye's optics (:mod:`retinalib.curvature.eye_optics`)."""
    result = _reconstruct_pinhole(options, table, size, sidecar_focal_px, aperture)
    if (options.optics or "eye") != "eye":
        return result
    from retinalib.curvature.eye_optics import camera_field_deg, eye_optics_finding, eye_optics_report

    if options.parsed_method.perspective:
        field = camera_field_deg(result.adjustment.problem.intrinsics.focal_px, size[0])
        sigma = (result.curvature_info["sigma_deg"] or {}).get("largest_chord")
    else:  # an affine camera has no focal length: the one given (option or sidecar), else the field assumed
        field = camera_field_deg(options.focal_px, size[0]) if options.focal_px else ASSUMED_FIELD_OF_VIEW_DEG
        sigma = None
    report = eye_optics_report(result.curvature.largest_deg, sigma, field, options.chosen_method)
    return dataclasses.replace(result, findings=tuple(result.findings) + (eye_optics_finding(report),),
                               eye_optics=report)


def _reconstruct_pinhole(options, table, size, sidecar_focal_px=None, aperture=None):
    """The perspective (default) or affine pipeline chosen by ``options.method`` on a correspondence table."""
    # the solvers (scipy, numba) load in each branch after its checks: a bad input is refused at once
    method = options.chosen_method
    if options.parsed_method.perspective:  # validate_options refused a sphere weight
        intrinsics, source, assumptions, prior = _intrinsics(options, size, sidecar_focal_px, aperture)
        from retinalib.curvature.focal import reconstruct_curvature_focal_unknown
        from retinalib.curvature.perspective_route import PERSPECTIVE_DEFAULT_RHO, reconstruct_curvature_perspective

        model = options.distortion_model if options.distortion_model is not None else "auto"
        route_options = dict(method=method, distortion_model=model,
                             rho=PERSPECTIVE_DEFAULT_RHO if options.rho is None else options.rho,
                             metric=_metric(options, table.image_ids), view_names=table.image_ids)
        if prior is not None:
            return reconstruct_curvature_focal_unknown(table.observations_px, prior, size, **route_options)
        return reconstruct_curvature_perspective(table.observations_px, intrinsics, focal_source=source,
                                                 assumptions=assumptions, **route_options)
    if options.field_deg is not None:
        raise RetinalibError(f"{argument('field_deg')} applies to the persp methods (the affine ones estimate no focal length)")
    if options.calibration:
        raise RetinalibError(f"{argument('calibration')} applies to the persp methods; affine methods take "
                             f"{argument('focal_px')}")
    if options.baseline_mm is not None or options.camera_distance_mm is not None:
        raise RetinalibError(f"an affine reconstruction has no metric scale: {argument('baseline_mm')} and "
                             f"{argument('camera_distance_mm')} need a persp method")
    if options.focal_px is None and sidecar_focal_px is not None:
        _check_focal(sidecar_focal_px, size, "the sidecar's focal_px")
        options.focal_px = sidecar_focal_px
    if options.focal_px is not None:
        _check_focal(options.focal_px, size)
    table.require_complete()
    from retinalib.curvature.affine.bundle import DEFAULT_RHO
    from retinalib.curvature.affine_route import reconstruct_curvature

    return reconstruct_curvature(table.observations_px, size, method=method,
                                 distortion_model=options.distortion_model or 2,
                                 rho=DEFAULT_RHO if options.rho is None else options.rho,
                                 distortion_scale_px=options.focal_px, sphere_weight=options.sphere_weight, strict=False)


#: Smaller images cannot show the vessel bifurcations the matcher needs.
MIN_FUNDUS_SIDE_PX = 64


def curvature_from_images(image_paths, options: CurvatureOptions | None = None, progress=None):
    """Match and reconstruct the 2-7 ``image_paths`` as ``retinalib curvature-images`` does.

    Returns (result, correspondences, images, image ids, file names); ``options`` is the subcommand's namespace.
    """
    from retinalib.curvature.roles import named_fields
    from retinalib.io.correspondences import CorrespondenceTable

    options = dataclasses.replace(options or CurvatureOptions())
    progress = progress or _Silent()
    names = [str(p) for p in image_paths]
    if not MIN_IMAGES <= len(names) <= MAX_IMAGES:
        raise RetinalibError(f"curvature-images takes {MIN_IMAGES} to {MAX_IMAGES} images of one eye, got {len(names)}")
    images = [read_image(p) for p in names]
    for name, image in zip(names, images, strict=True):
        if min(image.shape[:2]) < MIN_FUNDUS_SIDE_PX:
            raise RetinalibError(f"{name}: image is {image.shape[1]} x {image.shape[0]} px; a fundus photograph "
                                 f"needs at least {MIN_FUNDUS_SIDE_PX} px per side to show vessel bifurcations")
        if image.shape[:2] != images[0].shape[:2]:
            raise RetinalibError(f"{name}: image is {image.shape[1]} x {image.shape[0]} px, {names[0]} is "
                                 f"{images[0].shape[1]} x {images[0].shape[0]}: the images differ in size (the four views must have one)")
    for a in range(len(images)):
        for b in range(a + 1, len(images)):
            if images[a].shape == images[b].shape and np.array_equal(images[a], images[b]):
                raise RetinalibError(f"{names[a]} and {names[b]} are the same image: {len(names)} different views "
                                     "are needed")
    size = (images[0].shape[1], images[0].shape[0])
    stems = [Path(n).stem.upper() for n in names]
    if named_fields(stems) is not None:  # the file names carry the roles
        twice = next((s for s in stems if stems.count(s) > 1), None)
        if twice is not None:
            raise RetinalibError(f"{', '.join(n for n, s in zip(names, stems) if s == twice)}: two images are named "
                                 f"for role {twice}; one image per role")
        # matching takes the first image as its reference: in the roles' order any order gives one answer
        order = sorted(range(len(names)), key=lambda k: (named_fields([stems[k]])[stems[k]], stems[k]))
        names, images, stems = [names[k] for k in order], [images[k] for k in order], [stems[k] for k in order]
        ids = stems
    elif len(names) == 4:
        ids = ["F1A", "F1B", "F2A", "F2B"]  # the documented order
    else:
        ids = [f"image{k + 1}" for k in range(len(names))]
    validate_options(options, size, ids)
    count = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven"}[len(names)]
    from retinalib.curvature.imaging.correspondences import find_correspondences  # the matcher: after the checks

    with progress.stage(f"matching vessel bifurcations across the {count} images"):
        try:
            corr = find_correspondences(images, names=names)
        except RetinalibError as exc:
            raise RetinalibError(f"{', '.join(names)}: {exc}") from None
    table = CorrespondenceTable([str(j) for j in range(corr.points_px.shape[1])], ids, corr.points_px, "images")
    with progress.stage(f"reconstructing with {options.chosen_method} ({table.n_points} points)"):
        result = _reconstruct(options, table, size, aperture=_images_aperture(images, names, options))
    return result, corr, images, ids, names


#: Observations may lie this far outside an aperture (a share of its radius: the edge is blurred) ...
APERTURE_EDGE_SHARE = 0.03


#: ... and this share of them anywhere outside it.
APERTURE_OUTSIDE_SHARE = 0.01


def _check_inside_aperture(observations_px, aperture) -> None:
    """Refuse a sidecar's aperture that the points do not lie in (it sets the camera's prior)."""
    (cx, cy), diameter, where = aperture
    obs = observations_px[np.isfinite(observations_px).all(axis=2)]
    outside = np.hypot(obs[:, 0] - cx, obs[:, 1] - cy) > 0.5 * diameter * (1 + APERTURE_EDGE_SHARE)
    if outside.mean() > APERTURE_OUTSIDE_SHARE:
        raise RetinalibError(f"{where}: {int(outside.sum())} of {len(obs)} observations lie outside the aperture "
                             f"(centre ({cx:g}, {cy:g}), diameter {diameter:g} px): is it the aperture of these images?")


def _images_aperture(images, names, options):
    """Return (centre, diameter px, where) of the images' circular field, or None (then the width is used).

    Only needed without a focal length. The median over the images; each image's own circle is found
    by :func:`retinalib.curvature.imaging.aperture.find_aperture`, and an image without one is skipped.
    """
    from retinalib.curvature.imaging.aperture import find_aperture
    from retinalib.errors import InputError

    if options.calibration or options.focal_px is not None:
        return None
    found = []
    for name, image in zip(names, images, strict=True):
        try:
            found.append(find_aperture(image, name))
        except InputError:
            continue
    if not found:
        return None
    centre = tuple(float(np.median([a.center_px[i] for a in found])) for i in (0, 1))
    diameter = float(np.median([a.diameter_px for a in found]))
    return centre, diameter, f"found in {len(found)} of {len(images)} images"


def _check_focal(focal_px, size, where: str | None = None) -> None:
    where = where or argument("focal_px")
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise RetinalibError(f"{where} must be a positive finite number of pixels, got {focal_px!r}")
    from retinalib.curvature.perspective.adjustment import Intrinsics  # its own checks of the focal length

    try:
        Intrinsics.centred(focal_px, size)
    except InputError as exc:
        raise RetinalibError(f"{where}: {exc}") from None


def _intrinsics(options, size, sidecar_focal_px=None, aperture=None):
    """Return (intrinsics, where the focal length came from, assumptions to report, focal prior or None).

    Without a focal length the prior is the field (``field_deg``, 30 degrees) over ``aperture``'s
    diameter with the principal point at its centre (``aperture``: (centre (x, y), diameter px,
    where it came from)), else over the image width; the adjustment then estimates f.
    """
    if options.calibration and options.focal_px is not None:
        raise RetinalibError(f"give either {argument('calibration')} or {argument('focal_px')}, not both")
    field = options.field_deg
    if field is not None and (options.calibration or options.focal_px is not None or sidecar_focal_px is not None):
        given = argument("calibration") if options.calibration else argument("focal_px") \
            if options.focal_px is not None else "the sidecar's focal_px"
        raise RetinalibError(f"{argument('field_deg')} sets the prior of a focal length nobody gave: not with "
                             f"{argument('focal_px')} or {argument('calibration')} (here {given} gives it)")
    if field is not None and not (np.isfinite(field) and MIN_FIELD_DEG <= field <= MAX_FIELD_DEG):
        raise RetinalibError(f"{argument('field_deg')} must be between {MIN_FIELD_DEG:g} and {MAX_FIELD_DEG:g} degrees, got "
                             f"{field:g}")
    if not options.calibration and options.focal_px is not None:
        _check_focal(options.focal_px, size)
    elif not options.calibration and sidecar_focal_px is not None:
        _check_focal(sidecar_focal_px, size, "the sidecar's focal_px")
    # the camera model loads the solvers (numba, scipy.optimize): after the checks above
    from retinalib.curvature.focal import FocalPrior
    from retinalib.curvature.perspective.adjustment import Intrinsics

    if options.calibration:
        return Intrinsics.from_json(options.calibration, size), "calibration", (), None
    if options.focal_px is not None:
        return Intrinsics.centred(options.focal_px, size), "focal_px option", (), None
    if sidecar_focal_px is not None:
        return Intrinsics.centred(sidecar_focal_px, size), "sidecar focal_px", (), None
    field = ASSUMED_FIELD_OF_VIEW_DEG if field is None else field
    if aperture is not None:
        (cx, cy), diameter, where = aperture
        prior = FocalPrior.from_field(field, diameter, (cx, cy), f"assuming a {field:g}-degree field over the "
                                      f"aperture's diameter {diameter:.0f} px ({where}), principal point at its "
                                      f"centre ({cx:.0f}, {cy:.0f})")
    else:
        w, h = size
        prior = FocalPrior.from_field(field, w, ((w - 1) / 2.0, (h - 1) / 2.0),
                                      f"assuming a {field:g}-degree field over the image width {w} px (no aperture "
                                      "known), principal point at the image centre")
    return Intrinsics(prior.focal_px, prior.principal_px, size), "estimated", (), prior


ASSUMED_FIELD_OF_VIEW_DEG = 30.0


#: The fields of view ``field_deg`` accepts (fundus cameras: 20-60 degrees; wide-field ones up to ~200 are
#: not pinhole cameras).
MIN_FIELD_DEG, MAX_FIELD_DEG = 1.0, 170.0
