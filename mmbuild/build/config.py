"""The build configuration: one frozen section per stage, every option validated when read.

A configuration file (TOML) holds one table per section::

    [uv]
    size = 512
    [flow]
    rounds = 1
    [template]
    spacing = 2.0

In code, :meth:`BuildConfig.from_dict` takes the same nesting or dotted keys
(``{"uv.size": 512}``), and :meth:`BuildConfig.replace` changes options of a
configuration. An unknown section or option, or a value of the wrong type or out of range,
raises :class:`~mmbuild.errors.InputError` naming it and what is allowed, before any scan is
read.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import numpy as np

from mmbuild.errors import InputError

__all__ = ["InputOptions", "CorrespondOptions", "UVOptions", "AlignOptions", "FlowOptions", "SlideOptions", "TemplateOptions",
           "ModelOptions", "BuildConfig", "SECTIONS", "CACHE_VERSION"]

#: bump to invalidate every cached intermediate
CACHE_VERSION = "1"


def _opt(default, *rule):
    """A dataclass field with its validation rule: ("choice", values), ("int"/"float", lo, hi),
    ("bool",), ("str?",), ("int?", lo, hi), ("channels", values)."""
    return field(default=default, metadata={"rule": rule})


def _check(section: str, name: str, rule: tuple, value) -> None:
    """Refuse a value of the wrong type or out of range, naming ``section.name``."""
    kind = rule[0]
    key = f"{section}.{name}"

    def bad(what):
        raise InputError(key, f"must be {what}, got {value!r}")

    if kind == "choice":
        if not isinstance(value, str) or value not in rule[1]:
            bad("one of " + ", ".join(repr(v) for v in rule[1]))
    elif kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            bad("true or false")
    elif kind in ("int", "int?"):
        if value is None and kind == "int?":
            return
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            bad(f"an integer from {rule[1]} to {rule[2]}" + (" (or not set)" if kind == "int?" else ""))
        if not rule[1] <= value <= rule[2]:
            bad(f"an integer from {rule[1]} to {rule[2]}")
    elif kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not np.isfinite(value):
            bad(f"a number from {rule[1]:g} to {rule[2]:g}")
        if not rule[1] <= value <= rule[2]:
            bad(f"a number from {rule[1]:g} to {rule[2]:g}")
    elif kind == "str?":
        if value is not None and not isinstance(value, str):
            bad("a file path (a string)")
    elif kind == "channels":
        if not isinstance(value, tuple) or not value or not all(isinstance(v, str) and v in rule[1] for v in value):
            bad("a non-empty list of " + ", ".join(repr(v) for v in rule[1]))
    else:  # pragma: no cover - a rule table mistake
        raise AssertionError(f"unknown rule {rule} for {key}")


class _Section:
    """Validation shared by the sections (each names itself in ``_name``)."""

    _name = ""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.metadata["rule"][0] == "channels" and isinstance(value, list):
                value = tuple(value)
                object.__setattr__(self, f.name, value)
            _check(self._name, f.name, f.metadata["rule"], value)


@dataclass(frozen=True)
class InputOptions(_Section):
    """How scans are read and checked (``[input]``).

    Attributes
    ----------
    landmarks : int
        Landmarks each landmarked scan must have (68 iBUG points).
    units : {"mm", "auto"}
        ``"mm"``: every scan must be in millimetres (a scan whose landmarks are ~1000×
        too small is refused as "looks like metres"); ``"auto"``: such a scan is rescaled to
        millimetres with a warning. A ``units`` column in ``scans.csv`` states a scan's units.
    allow_outside_paths : bool
        Follow texture / material paths in scan files that leave the scan's folder.
    """

    _name = "input"
    landmarks: int = _opt(68, "int", 3, 10000)
    units: str = _opt("mm", "choice", ("mm", "auto"))
    allow_outside_paths: bool = _opt(False, "bool")


@dataclass(frozen=True)
class CorrespondOptions(_Section):
    """Landmarks for scans without any, by functional maps (``[correspond]``).

    Attributes
    ----------
    mode : {"register", "pairwise", "groupwise", "gmds", "off"}
        Scans without landmarks get the first landmarked scan's landmarks; with no landmarked
        scan, the landmarks of the reference face shipped with the package
        (:func:`mmbuild.correspond.transfer.shipped_reference`). ``"register"``: the reference
        is placed on each scan by a landmark-free rigid search and registered onto it
        (:func:`mmbuild.correspond.transfer.register_landmarks`); ``"pairwise"`` /
        ``"groupwise"``: through functional maps
        (:func:`mmbuild.correspond.transfer.transfer_landmarks`). ``"gmds"``: pairwise maps
        refined by GMDS, the minimum-distortion embedding of "Face2Face"
        (:func:`mmbuild.correspond.transfer.gmds_refined`; meant for scans of one person).
        ``"off"``: they fail instead. The map modes need a landmarked scan: the shipped face is
        always registered (maps from it put hard ICT-FaceKit scans' landmarks 35 mm off, against
        5 mm registered).
    k : int
        Functional map size (the map modes).
    orthonormal : bool
        Orthonormal groupwise maps.
    refine : bool
        ZoomOut refinement of the maps (used only without ``extrinsic``).
    extrinsic : bool
        Refine the transferred landmarks by registering the reference onto each scan
        (:func:`mmbuild.correspond.register.register_to_scan`).
    color_weight : float
        ``"register"``: millimetres per standard deviation of appearance in the closest-point
        search (0: geometry only, and the scans' colours are not sampled).
    shape_weight : float
        ``"register"`` from a landmarked scan (or the stepping stone): millimetres per 1/50 mm^-1
        of smoothed mean curvature in the closest-point search. Meant for scans from one source:
        set 0 when the landmarked scan comes from another scanner than the others (their
        curvature need not match). The shipped face never uses it.
    appearance : bool
        From a landmarked scan (or the stepping stone), in every mode: move the transferred
        landmarks where the scan's skin pattern (brows, eyes, lips) matches the reference's
        (:func:`mmbuild.correspond.appearance.refine_landmarks`; after the maps:
        :func:`mmbuild.correspond.transfer.refine_transfer`). The shipped face never does.
    """

    _name = "correspond"
    mode: str = _opt("register", "choice", ("register", "pairwise", "groupwise", "gmds", "off"))
    k: int = _opt(30, "int", 4, 500)
    orthonormal: bool = _opt(False, "bool")
    refine: bool = _opt(True, "bool")
    extrinsic: bool = _opt(False, "bool")
    color_weight: float = _opt(3.0, "float", 0.0, 100.0)
    shape_weight: float = _opt(60.0, "float", 0.0, 1000.0)
    appearance: bool = _opt(True, "bool")


@dataclass(frozen=True)
class UVOptions(_Section):
    """The UV images every scan is unwrapped into (``[uv]``).

    Attributes
    ----------
    projection : {"auto", "capsule", "cylindrical", "spherical"}
        ``"capsule"``: the cylinder above the mouth, a hemisphere below it, so the surface
        under the chin, which a cylinder sees end-on, gets its own pixels
        (:mod:`mmbuild.uv.layout`). On ICT-FaceKit scans of 20 people it reaches face area
        0.878 at 0.836 mm spread where the cylinder reaches 0.849 at 0.848 mm. ``"auto"``
        (default): the capsule when every scan has its own landmarks, else the cylinder —
        landmarks from a registration or functional maps do not anchor the flow, and under
        the chin, which only the capsule shows, it drifted: 11 synthetic faces, one
        landmarked, 0.926 mm (cylinder) against 1.155 (capsule); one synthetic person with
        functional-map landmarks and feature matches 0.472 against 0.681 mm.
    size : int
        UV image size in pixels (square).
    cache_compression : {"zip", "none"}
        Lossless compression of the cached UV images: ``"zip"`` stores them in ~0.3x the
        space for ~2x the read time (``examples/bench_cache.py``); the model is the same.
    """

    _name = "uv"
    projection: str = _opt("auto", "choice", ("auto", "capsule", "cylindrical", "spherical"))
    size: int = _opt(1024, "int", 32, 8192)
    cache_compression: str = _opt("zip", "choice", ("zip", "none"))


@dataclass(frozen=True)
class AlignOptions(_Section):
    """The landmark thin-plate spline and the alignment passes (``[align]``).

    Attributes
    ----------
    passes : int
        Alignment passes: after each, the functional-map landmarks are re-read from the
        aligned maps and the TPS + flow are redone from them.
    tps_regularisation : float
        TPS smoothing λ (0 = exact interpolation of the landmarks).
    tps_stride : int
        Coarse-grid step of the dense TPS evaluation.
    feature_matches : bool
        For scans whose landmarks came from functional maps: filtered SIFT matches in UV with
        the landmarked reference scan join the landmarks as TPS control points
        (:func:`mmbuild.align.groupwise.feature_control_points`); made for several scans of
        one person. Needs the functional maps of ``correspond.mode`` ``"pairwise"``,
        ``"groupwise"`` or ``"gmds"``.
    landmark_noise : {"auto", "off"}
        ``"auto"``: the landmark noise is estimated over the group
        (:func:`mmbuild.align.groupwise.estimate_landmark_noise`); the TPS smooths by it and
        the flow is anchored only as strongly as the landmarks deserve. ``"off"``: the TPS
        interpolates the landmarks and the flow keeps them exactly.
    landmark_noise_floor : float
        Part of the landmark layouts' roughness (mm per axis) not counted as noise.
    landmark_flow_error : float
        Error (mm per axis) assumed of a landmark read off the aligned maps.
    consensus_passes : int
        Passes that fuse each scan's landmarks with where the group's aligned maps put them,
        then redo TPS + flow (:func:`mmbuild.align.groupwise.consensus_landmarks`); each costs
        a second TPS + flow per scan.
    local_radius : float
        With a smoothing TPS, each landmark's residual is added back within about this
        radius in mm (:func:`mmbuild.align.groupwise.local_residual`); 0 = off.
    """

    _name = "align"
    passes: int = _opt(2, "int", 1, 10)
    tps_regularisation: float = _opt(0.0, "float", 0.0, 1e6)
    tps_stride: int = _opt(8, "int", 1, 64)
    feature_matches: bool = _opt(False, "bool")
    landmark_noise: str = _opt("auto", "choice", ("auto", "off"))
    landmark_noise_floor: float = _opt(0.0, "float", 0.0, 100.0)
    landmark_flow_error: float = _opt(1.0, "float", 1e-3, 100.0)
    consensus_passes: int = _opt(0, "int", 0, 10)
    local_radius: float = _opt(2.0, "float", 0.0, 1000.0)


@dataclass(frozen=True)
class FlowOptions(_Section):
    """The groupwise optical flow that refines the TPS alignment (``[flow]``).

    Attributes
    ----------
    enabled : bool
    rounds : int
        Reference re-estimations of the groupwise flow.
    scale : float
        Resolution of the flow relative to the UV size.
    method : {"dis", "farneback", "deepflow"}
        :func:`mmbuild.align.flow.estimate_flow` method.
    preset : {"ultrafast", "fast", "medium", "fine"}
        DIS preset.
    channels : tuple of {"texture", "normals", "curvature"}
        Image channels the flow matches (:func:`mmbuild.align.groupwise.flow_feature`).
    max : float
        Longest flow per round, as a fraction of the UV size (longer is an outlier).
    smooth : float
        Sigma of the confidence-weighted smoothing of the flow, as a fraction of the UV size.
    anchor : bool
        Keep every scan's landmarks fixed through the flow rounds.
    target : {"all", "landmarked"}
        The appearance every scan flows onto: the mean of all warped scans, or (when some
        scans got landmarks from functional maps) of the hand-landmarked ones for
        ``target_rounds`` rounds, then all.
    target_rounds : int
    skin_check : bool
        Run the flow only when the scans' skin detail agrees once aligned (scans of one
        person, :func:`mmbuild.align.skin.texture_agreement`).
    skin_threshold : float
        Median skin-detail correlation from which the flow runs.
    same_skin : bool
        Where the skin check stops the flow (different people), still flow within each group
        of scans whose skin agrees pairwise (one person's expressions:
        :func:`mmbuild.align.skin.pairwise_texture_agreement`), onto the group's mean.
    same_skin_threshold : float
        Pairwise skin-detail correlation that makes two scans one person's.
    same_skin_rounds : int
        Flow rounds within such a group.
    split_half : bool
        Where no hand-placed landmark anchors the flow (no scan has a landmark file, or
        ``anchor = false``): damp each scan's flow by how well two halves of the group agree
        on it (``split_half`` of :func:`mmbuild.align.groupwise.groupwise_flow`); false
        composes the rounds undamped.
    """

    _name = "flow"
    enabled: bool = _opt(True, "bool")
    rounds: int = _opt(3, "int", 0, 20)
    scale: float = _opt(0.25, "float", 1e-3, 1.0)
    method: str = _opt("dis", "choice", ("dis", "farneback", "deepflow"))
    preset: str = _opt("medium", "choice", ("ultrafast", "fast", "medium", "fine"))
    channels: tuple = _opt(("texture", "curvature"), "channels", ("texture", "normals", "curvature"))
    max: float = _opt(0.012, "float", 0.0, 1.0)
    smooth: float = _opt(0.02, "float", 0.0, 1.0)
    anchor: bool = _opt(True, "bool")
    target: str = _opt("landmarked", "choice", ("all", "landmarked"))
    target_rounds: int = _opt(1, "int", 0, 20)
    skin_check: bool = _opt(True, "bool")
    skin_threshold: float = _opt(0.25, "float", -1.0, 1.0)
    same_skin: bool = _opt(True, "bool")
    same_skin_threshold: float = _opt(0.15, "float", -1.0, 1.0)
    same_skin_rounds: int = _opt(2, "int", 1, 20)
    split_half: bool = _opt(True, "bool")


@dataclass(frozen=True)
class SlideOptions(_Section):
    """Groupwise sliding of the aligned maps along each scan's surface towards the group's
    mean shape (``[slide]``, :mod:`mmbuild.model.sliding`): where the landmark warp only
    interpolates or extrapolates (forehead, cheeks, the sides, under the chin) the surface
    geometry decides, as much as the warp's own uncertainty there allows. Skipped where the
    groupwise flow ran (one person's scans: the skin detail decided the whole map).

    Attributes
    ----------
    rounds : int
        Sliding steps (0 = off); the registered shapes are re-sampled after each.
    components : int
        Leading principal components of the group in the targets (0 = the Procrustes mean;
        on ICT-FaceKit scans 3 components measured worse: 0.90 against 0.84 mm).
    window : float
        Gaussian window (mm) over which each displacement is solved.
    step : float
        Longest surface movement (mm) of one step.
    prior : float
        Error (mm) of the landmark warp at a hand-placed landmark...
    prior_growth : float
        ...growing by this much per mm of distance from the nearest one (the spread of the
        landmark TPS across people on ICT-FaceKit: 0.25 mm near the landmarks, +0.035 mm
        per mm away). The slide of each point is shrunk towards the warp by
        ``prior² / (prior² + noise²)``, the noise measured within 3 mm of the landmarks
        (:func:`mmbuild.model.sliding.slide_step`).
    spacing : float
        Sampling grid step (mm).
    """

    _name = "slide"
    rounds: int = _opt(4, "int", 0, 50)
    components: int = _opt(0, "int", 0, 1000)
    window: float = _opt(10.0, "float", 0.1, 200.0)
    step: float = _opt(4.0, "float", 0.01, 100.0)
    prior: float = _opt(0.25, "float", 1e-3, 100.0)
    prior_growth: float = _opt(0.035, "float", 0.0, 10.0)
    spacing: float = _opt(2.0, "float", 0.1, 50.0)


@dataclass(frozen=True)
class TemplateOptions(_Section):
    """The template every scan is resampled onto (``[template]``).

    Attributes
    ----------
    spacing : float
        Template grid step in UV pixels.
    coverage : float
        A reference pixel joins the template region if at least this fraction of the scans
        covers it.
    region : {"all", "shared", "face"}
        ``"all"``: every reference pixel enough scans cover, except, beyond the landmark hull,
        surface the cylinder sees end-on (see ``end_on``); ``"shared"``: the same down to the
        jaw line (not under the chin); ``"face"``: the landmark hull extended up over the
        forehead.
    end_on : float
        Beyond the landmark hull, surface whose normal's component along the direction the
        UV image's ``v`` grows in (the cylinder's axis; the capsule's meridians below its
        pivot) averages more than this over the scans is left out (0.6: normals within 53°
        of it; with a cylinder, under the chin). There a UV pixel spans more surface and the
        landmark warp only extrapolates: on ICT-FaceKit scans, cylinder unwrap, the spread
        under the chin grew from 1.0 mm (``|n_y|`` < 0.3) to 2.0 (0.5–0.6), 3.2 (0.6–0.7) and
        8 mm (> 0.7). Not used by the spherical projection.
    below_jaw : float
        With ``region = "all"``: below the jaw line, the template keeps only surface within
        this distance (scan units, mm) of the nearest jaw landmark, measured on the group's
        mean shape (1000: as far as ``end_on`` allows). Under the chin nothing anchors the
        map and its spread grows with the distance from the jaw (capsule unwrap, ICT-FaceKit
        scans of 20 people: 0.5 mm within 10 mm of a jaw landmark, 1.1 at 10-20, 2.0 at
        20-30, 3.0 at 30-40 mm); 20 mm kept face area 0.878 at 0.836 mm (25: 0.903 at
        0.874, but the expressions set then rose over 1.3 mm).
    mesh : str or None
        A template mesh file with landmarks to use instead of the regular UV grid: it is
        placed and unwrapped like a scan and moved onto the reference landmarks by a TPS.
    """

    _name = "template"
    spacing: float = _opt(4.0, "float", 0.25, 256.0)
    coverage: float = _opt(0.9, "float", 1e-6, 1.0)
    region: str = _opt("all", "choice", ("all", "shared", "face"))
    end_on: float = _opt(0.6, "float", 0.0, 1.0)
    below_jaw: float = _opt(20.0, "float", 0.0, 1000.0)
    mesh: str | None = _opt(None, "str?")


@dataclass(frozen=True)
class ModelOptions(_Section):
    """Procrustes and PCA (``[model]``).

    Attributes
    ----------
    gpa : {"similarity", "rigid", "none"}
        Generalised Procrustes alignment of the registered shapes.
    variance_fraction : float
        Variance kept by the PCA (ignored when ``n_components`` is set).
    n_components : int or None
    pca : {"auto", "memory", "streamed"}
        ``"memory"``: the PCA holds the data matrix (:func:`mmbuild.model.pca.pca`);
        ``"streamed"``: blocks of scans on disk, a task per block
        (:func:`mmbuild.model.streamed.pca_streamed`: the same result to float tolerance, task
        memory independent of the number of scans); ``"auto"``: streamed on a cluster when the
        registered shapes take more than 1 GB (about 4,000 scans of 30k vertices), else in
        memory (in memory is 4x faster: 12 against 54 s for 100 scans).
    """

    _name = "model"
    gpa: str = _opt("similarity", "choice", ("similarity", "rigid", "none"))
    variance_fraction: float = _opt(0.99, "float", 1e-6, 1.0)
    n_components: int | None = _opt(None, "int?", 1, 100000)
    pca: str = _opt("auto", "choice", ("auto", "memory", "streamed"))


#: section name -> options class, in pipeline order
SECTIONS = {"input": InputOptions, "correspond": CorrespondOptions, "uv": UVOptions, "align": AlignOptions,
            "flow": FlowOptions, "slide": SlideOptions, "template": TemplateOptions, "model": ModelOptions}


def _section_field(name):
    return field(default_factory=SECTIONS[name])


#: the correspond modes that make functional maps (``align.feature_matches`` needs them)
_MAP_MODES = ("pairwise", "groupwise", "gmds")


@dataclass(frozen=True)
class BuildConfig:
    """Every option of a build, one section per stage.

    Attributes
    ----------
    input : InputOptions
    correspond : CorrespondOptions
    uv : UVOptions
    align : AlignOptions
    flow : FlowOptions
    slide : SlideOptions
    template : TemplateOptions
    model : ModelOptions

    Examples
    --------
    >>> cfg = BuildConfig.from_dict({"uv": {"size": 512}, "flow.rounds": 1})
    >>> cfg.uv.size, cfg.flow.rounds
    (512, 1)
    """

    input: InputOptions = _section_field("input")
    correspond: CorrespondOptions = _section_field("correspond")
    uv: UVOptions = _section_field("uv")
    align: AlignOptions = _section_field("align")
    flow: FlowOptions = _section_field("flow")
    slide: SlideOptions = _section_field("slide")
    template: TemplateOptions = _section_field("template")
    model: ModelOptions = _section_field("model")

    def __post_init__(self):
        for name, cls in SECTIONS.items():
            if not isinstance(getattr(self, name), cls):
                raise InputError(name, f"must be a {cls.__name__}, got {type(getattr(self, name)).__name__} "
                                       f"(use BuildConfig.from_dict for plain mappings)")
        if self.align.feature_matches and self.correspond.mode not in _MAP_MODES:
            raise InputError("align.feature_matches", f"needs functional maps: correspond.mode = "
                                                      f"{' or '.join(map(repr, _MAP_MODES))}, not "
                                                      f"{self.correspond.mode!r}")

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "configuration") -> "BuildConfig":
        """Build from a mapping of sections (e.g. parsed TOML) and/or dotted keys.

        Parameters
        ----------
        d : dict
            ``{"uv": {"size": 512}}`` and/or ``{"uv.size": 512}``.
        source : str
            Named in errors (e.g. the configuration file).

        Raises
        ------
        InputError
            An unknown section or option (naming ``source``, the key and the known ones) or
            a bad value (naming the option and the allowed values).
        """
        return cls().replace(d, source=source)

    def replace(self, changes: dict | None = None, *, source: str = "configuration", **dotted) -> "BuildConfig":
        """A copy with some options changed: ``cfg.replace({"flow.rounds": 1})`` or nested."""
        if not isinstance(changes or {}, dict):
            raise InputError(source, f"must be a table of sections, got {type(changes).__name__}")
        merged = {name: {} for name in SECTIONS}
        for key, value in list((changes or {}).items()) + list(dotted.items()):
            if isinstance(value, dict) and "." not in key:
                if key not in SECTIONS:
                    raise InputError(source, f"unknown section [{key}]; known: {list(SECTIONS)}")
                items = value.items()
                section = key
            else:
                section, _, option = key.partition(".")
                if section not in SECTIONS or not option:
                    raise InputError(source, f"unknown option {key!r}: options are 'section.option' with a "
                                             f"section of {list(SECTIONS)}{_moved_hint(key)}")
                items = [(option, value)]
            known = [f.name for f in dataclasses.fields(SECTIONS[section])]
            for option, v in items:
                if option not in known:
                    raise InputError(source, f"unknown option {option!r} in [{section}]; known: {known}")
                merged[section][option] = v
        return dataclasses.replace(self, **{s: dataclasses.replace(getattr(self, s), **kw)
                                            for s, kw in merged.items() if kw})

    def to_dict(self) -> dict:
        """``{section: {option: value}}`` (tuples as lists), as :meth:`from_dict` reads it."""
        out = {}
        for name in SECTIONS:
            d = dataclasses.asdict(getattr(self, name))
            out[name] = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
        return out

    def to_toml(self) -> str:
        """The configuration as a TOML file with one table per section (unset options commented)."""
        def val(v):
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, (int, float)):
                return repr(v)
            if isinstance(v, (list, tuple)):
                return "[" + ", ".join(val(x) for x in v) + "]"
            return json.dumps(str(v))
        lines = ["# mmbuild build configuration (resolved)"]
        for section, opts in self.to_dict().items():
            lines.append(f"\n[{section}]")
            for k, v in opts.items():
                lines.append(f"# {k} = (not set)" if v is None else f"{k} = {val(v)}")
        return "\n".join(lines) + "\n"

    def unwrap_key(self) -> dict:
        """What a scan's cached UV images depend on."""
        return {"projection": self.uv.projection, "size": self.uv.size, "v": CACHE_VERSION}

    def align_key(self) -> dict:
        """What the group's cached alignment maps depend on (beyond the scans)."""
        d = self.to_dict()
        return {"align": d["align"], "flow": d["flow"]}


# the flat option names of mmbuild 0.1 and where they live now (named in the error for an old file)
_MOVED = {
    "projection": "uv.projection", "size": "uv.size", "tps_regularisation": "align.tps_regularisation",
    "tps_stride": "align.tps_stride", "flow": "flow.enabled", "flow_rounds": "flow.rounds",
    "flow_scale": "flow.scale", "flow_method": "flow.method", "flow_preset": "flow.preset",
    "flow_channels": "flow.channels", "flow_max": "flow.max", "flow_smooth": "flow.smooth",
    "flow_anchor": "flow.anchor", "flow_target": "flow.target", "flow_target_rounds": "flow.target_rounds",
    "align_passes": "align.passes", "feature_matches": "align.feature_matches",
    "landmark_noise": "align.landmark_noise", "landmark_noise_floor": "align.landmark_noise_floor",
    "landmark_flow_error": "align.landmark_flow_error", "landmark_consensus_passes": "align.consensus_passes",
    "landmark_local_radius": "align.local_radius", "flow_skin_check": "flow.skin_check",
    "flow_skin_threshold": "flow.skin_threshold", "template_spacing": "template.spacing",
    "template_coverage": "template.coverage", "template_region": "template.region", "template": "template.mesh",
    "gpa": "model.gpa", "variance_fraction": "model.variance_fraction", "n_components": "model.n_components",
    "n_landmarks": "input.landmarks", "correspond": "correspond.mode", "correspond_k": "correspond.k",
    "correspond_orthonormal": "correspond.orthonormal", "correspond_refine": "correspond.refine",
    "correspond_extrinsic": "correspond.extrinsic", "units": "input.units",
    "allow_outside_paths": "input.allow_outside_paths",
}


def _moved_hint(key: str) -> str:
    new = _MOVED.get(key)
    return f" ({key!r} is now {new!r}: [{new.split('.')[0]}] {new.split('.')[1]})" if new else ""
