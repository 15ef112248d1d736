"""The whole build: scans -> UV images -> aligned maps -> registered meshes -> model -> files.

:func:`build` runs every stage with a per-scan cache in ``OUT/cache`` (a re-run
redoes only what changed), records scans that fail in ``OUT/failed.json`` and
skips them, and streams scans through the alignment so only one scan's images
are in memory at a time.

Output folder::

    OUT/build.toml                 the resolved configuration
    OUT/model.h5                   statismo / Basel-Face-Model compatible HDF5
    OUT/model.npz                  the same model as plain arrays
    OUT/model_meshes/*.ply         mean and mean ± 3σ of the first components
    OUT/correspondence/<stem>.ply  each scan registered to the template, scan frame
    OUT/correspondence/registered.npz   all registered shapes (NaN = missing), colours, masks
    OUT/template.npz               template faces, reference UV pixels, landmark ids
    OUT/failed.json                scans that were skipped, with the reason
    OUT/cache/<stem>/...           per-scan UV images, landmark pixels, alignment maps
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmbuild.io import MESH_SUFFIXES, save_npy, save_npz, save_text, write_failed
from mmbuild.align import (TPSFailure, align_scans, estimate_landmark_noise, flow_feature, landmark_pixels,
                           pixels_per_mm, reference_landmarks, texture_agreement)
from mmbuild.checks import check_scan
from mmbuild.mesh import InputError, MmbuildError, TexturedMesh
from mmbuild.placement import place
from mmbuild.progress import progress as progress_bars
from mmbuild.scans import ScanSource, discover_scans, has_landmarks, load_source, source_label
from mmbuild.resample import Template, grid_template, resample
from mmbuild.tps import warp_image, warp_mask
from mmbuild.unwrap import UVLayout, auto_layout
from mmbuild.uvmap import load_uv_images, save_uv_images, unwrap_scan

__all__ = ["MESH_SUFFIXES", "SCAN_FAULTS", "BuildConfig", "BuildResult", "ScanSource", "discover_scans",
           "reference_layout", "build"]

log = logging.getLogger(__name__)

_CACHE_VERSION = "1"
#: beyond the landmarks the shared template region keeps the surface facing the cylinder's
#: side more than its axis (|n_y| <= cos 45°)
_END_ON = float(np.sqrt(0.5))

#: what a bad scan raises (a programming error is none of these and still fails loudly)
SCAN_FAULTS = (MmbuildError, ValueError, OSError, np.linalg.LinAlgError)


@dataclass(frozen=True)
class BuildConfig:
    """Every option of a build (the CLI reads them from ``--config build.toml`` and flags).

    Attributes
    ----------
    projection : {"cylindrical", "spherical"}
    size : int
        UV image size in pixels (square).
    tps_regularisation : float
        TPS smoothing λ (0 = exact interpolation of the landmarks).
    tps_stride : int
        Coarse-grid step of the dense TPS evaluation (8: < 0.04 px max error).
    flow : bool
        Refine the TPS alignment with groupwise optical flow.
    flow_rounds : int
        Reference re-estimations of the groupwise flow.
    flow_scale : float
        Resolution of the flow relative to ``size``.
    flow_method : str
        :func:`mmbuild.flow.estimate_flow` method.
    flow_preset : str
        DIS preset (``"medium"``, ``"fine"``, ...).
    flow_channels : tuple of str
        ``"texture"`` and/or ``"normals"``.
    flow_max : float
        Longest flow per round, as a fraction of ``size`` (after the landmark TPS the
        residual misalignment is small; longer flow is treated as an outlier).
    flow_smooth : float
        Sigma of the confidence-weighted Gaussian smoothing of the flow, as a fraction of
        ``size`` (scans of different people share structure, not skin detail: the flow
        must be smooth).
    flow_anchor : bool
        Keep every scan's landmarks fixed through the flow rounds (the flow refines
        between landmarks but cannot drift away from them: without it the flow
        drifted by ~2 mm on ICT-FaceKit identities).
    flow_target : {"all", "landmarked"}
        The appearance every scan flows onto: the mean of all warped scans, or, when
        some scans got their landmarks from functional maps, the mean of the
        hand-landmarked ones (sharp and well placed) — for ``flow_target_rounds``
        rounds, then all.
    flow_target_rounds : int
    align_passes : int
        Alignment passes: after each pass the functional-map landmarks are re-read
        from the aligned maps (where the reference landmarks land in each scan) and
        the TPS + flow are redone from them.
    feature_matches : bool
        For scans whose landmarks came from functional maps: SIFT matches in UV
        with the landmarked reference scan, filtered by equation 9 of "Functional
        Faces" and a 3-cycle check through the next such scan, join the landmarks as
        TPS control points (:func:`mmbuild.align.feature_control_points`). Made for
        several scans of one person (expressions): different people share no skin
        detail and get few matches.
    landmark_noise : {"auto", "off"}
        ``"auto"``: the landmarks are noisy observations — their noise is estimated from
        the roughness of the scans' landmark layouts (a smoothing TPS whose λ is chosen by
        generalised cross-validation over the group,
        :func:`mmbuild.align.estimate_landmark_noise`); the landmark TPS smooths by that λ
        and the flow is anchored only as strongly as the landmarks deserve. ``"off"``: the
        TPS interpolates the landmarks and the flow keeps them exactly.
    landmark_noise_floor : float
        Part of that roughness (mm per axis) not counted as noise.
    landmark_flow_error : float
        Error (mm per axis) assumed of a landmark read off the aligned maps, against
        which the landmarks are weighed.
    landmark_consensus_passes : int
        When the landmarks are noisier than ``landmark_flow_error`` and the flow runs:
        passes that fuse each scan's landmarks with where the group's aligned maps put
        them, then redo TPS + flow (:func:`mmbuild.align.consensus_landmarks`). Off by
        default: each pass costs a second TPS + flow per scan (1.7x the previous align time
        for one person's expressions); 1 took 2 mm RMS landmark noise on one synthetic
        person from 1.52 to 0.63 mm.
    landmark_local_radius : float
        With a smoothing landmark TPS, each landmark's residual (the part of its position
        the smooth spline does not follow) is added back within about this radius (mm),
        weighted like the anchors: clean landmarks stay exact, the map far from them keeps
        the smooth spline (:func:`mmbuild.align.local_residual`); 0 = off.
    flow_skin_check : bool
        Run the flow only when the scans' skin detail agrees once aligned (scans of one
        person, :func:`mmbuild.align.texture_agreement`). Between different people the
        flow measured worse than the landmark TPS alone on every shape or texture channel.
    flow_skin_threshold : float
        Median skin-detail correlation from which the flow runs (different people ~0,
        one person ~0.5-0.8).
    template_spacing : float
        Template grid step in UV pixels.
    template_coverage : float
        A reference pixel joins the template region if at least this fraction
        of the scans covers it.
    template_region : {"shared", "all", "face"}
        ``"all"``: every reference pixel enough scans cover, except, beyond the landmark
        hull, surface the cylinder sees end-on (normals within 45° of its axis; the
        spherical projection has no such exception);
        ``"shared"``: the same down to the jaw line (forehead to the hairline, temples and
        sides where the scans reach them, not under the chin, where the landmark TPS only
        extrapolates); ``"face"``: only the landmark hull extended up over the forehead
        (brows to chin).
    template : str or None
        A template mesh file with landmarks (sidecar) to use instead of the
        regular UV grid: it is placed and unwrapped like a scan and moved onto the
        reference landmarks by a TPS, so its topology becomes the model's.
    gpa : {"similarity", "rigid", "none"}
    variance_fraction : float
        Variance kept by the PCA (ignored when ``n_components`` is set).
    n_components : int or None
    n_landmarks : int
        Landmarks each scan must have (68 iBUG points).
    correspond : {"pairwise", "groupwise", "off"}
        Scans without landmarks get the first landmarked scan's landmarks through
        functional maps (:mod:`mmbuild.correspond`); ``"off"``: they fail instead. When no
        scan has landmarks, the reference face shipped with the package is used
        (:func:`mmbuild.correspond.shipped_reference`, logged).
    correspond_k : int
        Functional map size.
    correspond_orthonormal : bool
        Orthonormal groupwise maps.
    correspond_refine : bool
        ZoomOut refinement of the maps; applies without ``correspond_extrinsic`` only (the
        registration starts from the raw maps: on hard ICT-FaceKit scans ZoomOut before it
        gave 3.24 against 3.07 mm landmark error, at 1.3x the time).
    correspond_extrinsic : bool
        Refine the transferred landmarks by registering the reference onto each scan
        (:func:`mmbuild.register.register_to_scan`): on 6 hard ICT-FaceKit scans 5.5 -> 3.1 mm
        landmark error before alignment, but off by default: in the 20-scan benchmark build
        some registrations failed and the spread grew (examples/bench_no_landmarks.py).
    units : {"mm", "auto"}
        ``"mm"``: every scan must be in millimetres (a scan whose landmarks are ~1000×
        too small is recorded in ``failed.json`` as "looks like metres"); ``"auto"``:
        such a scan is rescaled to millimetres with a warning. A ``units`` column in
        ``scans.csv`` states a scan's units outright.
    allow_outside_paths : bool
        Follow texture / material paths in scan files that leave the scan's folder.
    """

    projection: str = "cylindrical"
    size: int = 1024
    tps_regularisation: float = 0.0
    tps_stride: int = 8
    flow: bool = True
    flow_rounds: int = 3
    flow_scale: float = 0.25
    flow_method: str = "dis"
    flow_preset: str = "medium"
    flow_channels: tuple = ("texture", "curvature")
    flow_max: float = 0.012
    flow_smooth: float = 0.02
    flow_anchor: bool = True
    flow_target: str = "landmarked"
    flow_target_rounds: int = 1
    align_passes: int = 2
    feature_matches: bool = False
    landmark_noise: str = "auto"
    landmark_noise_floor: float = 0.0
    landmark_flow_error: float = 1.0
    landmark_consensus_passes: int = 0
    landmark_local_radius: float = 2.0
    flow_skin_check: bool = True
    flow_skin_threshold: float = 0.25
    template_spacing: float = 4.0
    template_coverage: float = 0.9
    template_region: str = "shared"
    template: str | None = None
    gpa: str = "similarity"
    variance_fraction: float = 0.99
    n_components: int | None = None
    n_landmarks: int = 68
    correspond: str = "pairwise"
    correspond_k: int = 30
    correspond_orthonormal: bool = False
    correspond_refine: bool = True
    correspond_extrinsic: bool = False
    units: str = "mm"
    allow_outside_paths: bool = False

    def __post_init__(self):
        if self.correspond_refine is None:  # older configurations: None meant on
            object.__setattr__(self, "correspond_refine", True)
        if isinstance(self.flow_channels, (list, tuple)):
            object.__setattr__(self, "flow_channels", tuple(self.flow_channels))
        for f in dataclasses.fields(self):
            _check_option(f.name, getattr(self, f.name))

    @classmethod
    def from_dict(cls, d: dict, *, source="configuration") -> "BuildConfig":
        """Build from a mapping (e.g. parsed TOML); unknown keys are an error naming ``source``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(source, f"unknown option(s) {unknown}; known: {sorted(names)}")
        return cls(**d)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["flow_channels"] = list(self.flow_channels)
        return d

    def unwrap_key(self) -> dict:
        return {"projection": self.projection, "size": self.size, "v": _CACHE_VERSION}

    def align_key(self) -> dict:
        keys = ("tps_regularisation", "tps_stride", "flow", "flow_rounds", "flow_scale", "flow_method",
                "flow_preset", "flow_channels", "flow_max", "flow_smooth", "flow_anchor", "flow_target",
                "flow_target_rounds", "align_passes", "feature_matches", "landmark_noise",
                "landmark_noise_floor", "landmark_flow_error", "landmark_consensus_passes", "landmark_local_radius", "flow_skin_check",
                "flow_skin_threshold")
        return {k: self.to_dict()[k] for k in keys}


# kind and allowed values of every BuildConfig field: ("choice", values), ("int"/"float", lo, hi),
# ("bool",), ("str?",) (a string or None), ("int?", lo, hi), ("channels", values)
_RULES = {
    "projection": ("choice", ("cylindrical", "spherical")),
    "size": ("int", 32, 8192),
    "tps_regularisation": ("float", 0.0, 1e6),
    "tps_stride": ("int", 1, 64),
    "flow": ("bool",),
    "flow_rounds": ("int", 0, 20),
    "flow_scale": ("float", 1e-3, 1.0),
    "flow_method": ("choice", ("dis", "farneback", "deepflow")),
    "flow_preset": ("choice", ("ultrafast", "fast", "medium", "fine")),
    "flow_channels": ("channels", ("texture", "normals", "curvature")),
    "flow_max": ("float", 0.0, 1.0),
    "flow_smooth": ("float", 0.0, 1.0),
    "flow_anchor": ("bool",),
    "flow_target": ("choice", ("all", "landmarked")),
    "flow_target_rounds": ("int", 0, 20),
    "align_passes": ("int", 1, 10),
    "feature_matches": ("bool",),
    "landmark_noise": ("choice", ("auto", "off")),
    "landmark_noise_floor": ("float", 0.0, 100.0),
    "landmark_flow_error": ("float", 1e-3, 100.0),
    "landmark_consensus_passes": ("int", 0, 10),
    "landmark_local_radius": ("float", 0.0, 1000.0),
    "flow_skin_check": ("bool",),
    "flow_skin_threshold": ("float", -1.0, 1.0),
    "template_spacing": ("float", 0.25, 256.0),
    "template_coverage": ("float", 1e-6, 1.0),
    "template_region": ("choice", ("shared", "all", "face")),
    "template": ("str?",),
    "gpa": ("choice", ("similarity", "rigid", "none")),
    "variance_fraction": ("float", 1e-6, 1.0),
    "n_components": ("int?", 1, 100000),
    "n_landmarks": ("int", 3, 10000),
    "correspond": ("choice", ("pairwise", "groupwise", "off")),
    "correspond_k": ("int", 4, 500),
    "correspond_orthonormal": ("bool",),
    "correspond_refine": ("bool",),
    "correspond_extrinsic": ("bool",),
    "units": ("choice", ("mm", "auto")),
    "allow_outside_paths": ("bool",),
}


def _check_option(name: str, value) -> None:
    """Refuse a BuildConfig value of the wrong type or out of range, naming the option."""
    rule = _RULES.get(name)
    if rule is None:
        return
    kind = rule[0]

    def bad(what):
        raise InputError(name, f"must be {what}, got {value!r}")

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


@dataclass(frozen=True, eq=False)
class BuildResult:
    """What :func:`build` made.

    Attributes
    ----------
    model : mmbuild.model.Model
    names : list of str
        Scans in the model, in order.
    shapes : (N, n, 3) float64
        Registered vertices in each scan's **placed** frame (NaN = missing).
    colors : (N, n, 3) float64 or None
    present : (N, n) bool
    template : Template
    extras : dict[str, (N, n) float64]
        Registered per-vertex attributes passed to :func:`build`.
    failed : list of dict
        ``{"scan", "stage", "error"}`` for every skipped scan.
    timings : dict[str, float]
        Seconds per stage.
    flow_history : list
        :class:`mmbuild.align.FlowRound` per round.
    peak_memory_mb : float
    recomputed : list of str
        Scans whose UV images were (re)computed in this run.
    """

    model: object
    names: list
    shapes: np.ndarray
    colors: np.ndarray | None
    present: np.ndarray
    template: Template
    extras: dict
    failed: list
    timings: dict
    flow_history: list
    peak_memory_mb: float
    recomputed: list = field(default_factory=list)


def reference_layout(projection: str) -> UVLayout:
    """The UV layout shared by every scan of a build: framed on the canonical 68 landmarks
    placed as a scan would be (see :func:`mmbuild.unwrap.auto_layout`)."""
    from mmbuild.landmarks import canonical_68

    lm = canonical_68()
    dummy = TexturedMesh(lm, np.array([[0, 1, 2]], dtype=np.int64), landmarks=lm)
    placed = place(dummy, projection=projection).apply(lm)
    return auto_layout(placed, projection, landmarks=placed, margin=0.2, forehead=0.5)


# --------------------------------------------------------------------------------------
# cache helpers
# --------------------------------------------------------------------------------------

def _hash_json(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _source_key(src) -> str:
    h = hashlib.sha256()
    if isinstance(src, TexturedMesh):
        for a in (src.vertices, src.faces, src.uv, src.faces_uv, src.texture, src.vertex_colors, src.landmarks):
            h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:20]
    src = src if isinstance(src, ScanSource) else ScanSource(path=Path(src))
    path = src.path
    stem = src.name
    files = [p for p in sorted(path.parent.iterdir()) if p.name == path.name or p.name.startswith(stem + ".")]
    for p in files + [p for p in src.files() if p not in files]:
        try:
            if not p.is_file():
                continue
            h.update(p.name.encode("utf-8", "surrogateescape"))
            with open(p, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
        except OSError:  # unreadable: the load will say why
            h.update(b"?")
    h.update(repr((src.units, str(src.texture), str(src.landmarks))).encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:20]


def _toml(d: dict) -> str:
    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return json.dumps(str(v))
    lines = ["# mmbuild build configuration (resolved)"]
    for k, v in d.items():
        lines.append(f"# {k} = (not set)" if v is None else f"{k} = {val(v)}")
    return "\n".join(lines) + "\n"


def _scan_name(src, index: int) -> str:
    if isinstance(src, TexturedMesh):
        return src.name if src.name and src.name != "mesh" else f"scan_{index:04d}"
    return src.name if isinstance(src, ScanSource) else ScanSource(path=Path(src)).name


def _load_checked(src, cfg: BuildConfig, *, landmarks=None) -> TexturedMesh:
    """Load a scan source and run the scan checks (landmark count and placement, winding,
    units) of :func:`mmbuild.checks.check_scan`."""
    mesh = load_source(src, landmarks=landmarks, allow_outside=cfg.allow_outside_paths)
    return check_scan(mesh, n_landmarks=cfg.n_landmarks, units=cfg.units)[0]


def _landmarked_scan(src, cfg: BuildConfig, transferred: np.ndarray | None) -> TexturedMesh:
    """A scan as it is unwrapped: its own landmarks or the ``(L, 3)`` transferred ones, checked."""
    mesh = load_source(src, landmarks=False if transferred is not None else None,
                       allow_outside=cfg.allow_outside_paths)
    if transferred is not None:
        mesh = mesh.replace(landmarks=transferred)
    if mesh.landmarks is None:
        raise InputError(mesh.source, "has no landmarks, and none were transferred to it (give a landmark file "
                                      "beside it, see mmbuild.io.find_landmarks, or build it with at least one "
                                      "usable landmarked scan and correspond on)")
    return check_scan(mesh, n_landmarks=cfg.n_landmarks, units=cfg.units)[0]


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files a killed build left behind (a finished write renames its temporary)."""
    for p in out.rglob(".*.tmp*"):
        try:
            if p.is_file():
                p.unlink()
        except OSError:
            pass


def _fault(failed: list, src, stage: str, exc: BaseException, name: str) -> None:
    """Record a scan that is skipped."""
    log.error("skipping %s: %s", name, exc)
    failed.append({"scan": source_label(src), "stage": stage, "error": str(exc)})


# --------------------------------------------------------------------------------------
# the build
# --------------------------------------------------------------------------------------

def build(scans, out, config: BuildConfig | None = None, *, attributes=None, progress: bool = False,
          rasteriser=None) -> BuildResult:
    """Build a morphable model from landmarked textured scans.

    Parameters
    ----------
    scans : list of path-like or TexturedMesh
        Mesh files (landmarks found by the sidecar convention of
        :func:`mmbuild.io.find_landmarks`) or meshes with ``landmarks``.
    out : path-like
        Output folder (see the module docstring); created if missing.
    config : BuildConfig, optional
    attributes : list of dict[str, (n_i,) array], optional
        Per-scan vertex attributes to carry through the registration (e.g.
        ground-truth coordinates of synthetic scans); one dict per scan.
    progress : bool
        Show a progress bar per stage.
    rasteriser : mmbuild.rasterise.UVRasteriser, optional

    Returns
    -------
    BuildResult
    """
    from mmbuild.export import save_component_meshes, save_statismo
    from mmbuild.export import save_npz as save_model_npz
    from mmbuild.io import save_mesh_ply
    from mmbuild.model import build_model
    from mmbuild.rasterise import UVRasteriser

    cfg = config or BuildConfig()
    out = Path(out)
    (out / "cache").mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(out)
    bar = progress_bars(progress)
    timings = {}
    failed = []
    scans = list(scans)
    if attributes is not None and len(attributes) != len(scans):
        raise InputError("attributes", f"needs one dict per scan ({len(scans)}), got {len(attributes)}")
    names = [_scan_name(s, i) for i, s in enumerate(scans)]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError("scans", f"scan names must be unique, repeated: {dup}")
    save_text(out / "build.toml", _toml(cfg.to_dict()))
    layout = reference_layout(cfg.projection)
    size = (cfg.size, cfg.size)

    # ---- stage 0: functional-map landmarks for scans without any ------------------------
    log.info("stage correspond")
    t0 = time.perf_counter()
    transferred, skip = _correspond_stage(scans, names, out, cfg, bar, failed)
    timings["correspond"] = time.perf_counter() - t0

    # ---- stage 1: unwrap (cached per scan) --------------------------------------------
    log.info("stage unwrap")
    t0 = time.perf_counter()
    ok_idx, keys, lm_px_list, recomputed = [], [], [], []
    rast = rasteriser  # created on first use when not given (a fully cached re-run needs none)
    try:
        for i in bar(range(len(scans)), desc="unwrap"):
            src, name = scans[i], names[i]
            if i in skip:
                continue  # already recorded by the correspondence stage
            folder = out / "cache" / name
            try:
                lm_extra = transferred.get(name)
                key = _hash_json({"src": _source_key(src), "cfg": cfg.unwrap_key(),
                                  "lm": None if lm_extra is None else hashlib.sha256(lm_extra.tobytes()).hexdigest(),
                                  "attrs": sorted((attributes[i] if attributes else {}).keys()),
                                  "curv": "curvature" in cfg.flow_channels})
                key_file = folder / "unwrap.key"
                if not (key_file.exists() and key_file.read_text() == key and (folder / "uv.json").exists()
                        and (folder / "landmarks_px.npy").exists()):
                    mesh = _landmarked_scan(src, cfg, lm_extra)
                    if rast is None:
                        rast = UVRasteriser()
                    attrs = dict(attributes[i]) if attributes else {}
                    if "curvature" in cfg.flow_channels:
                        from mmbuild.functions import curvatures

                        attrs["_mean_curvature"] = curvatures(mesh.vertices, mesh.faces).mean
                    images = unwrap_scan(mesh.replace(name="uv"), projection=cfg.projection, size=size,
                                         layout=layout, attributes=attrs, rasteriser=rast)
                    if images.texture is None:
                        raise InputError(mesh.source, "has neither a texture nor vertex colours")
                    if folder.exists():
                        shutil.rmtree(folder)
                    folder.mkdir(parents=True)
                    save_uv_images(folder, images, compression="none", preview=False)
                    px = landmark_pixels(images.placement.apply(mesh.landmarks), layout, size)
                    save_npy(folder / "landmarks_px.npy", px)
                    save_text(key_file, key)
                    recomputed.append(name)
                px = np.load(folder / "landmarks_px.npy", allow_pickle=False)
                ok_idx.append(i)
                keys.append(key)
                lm_px_list.append(px)
            except SCAN_FAULTS as exc:
                _fault(failed, src, "unwrap", exc, name)
    finally:
        if rast is not None and rasteriser is None:
            rast.release()
    timings["unwrap"] = time.perf_counter() - t0
    _need_two(ok_idx, out, failed, "unwrapped")

    # ---- stage 2: alignment (TPS + groupwise flow), cached for the whole group ---------
    log.info("stage align")
    # a scan whose alignment fails is recorded and the group is aligned again without it
    t0 = time.perf_counter()
    uv_cache = {}

    def uv(j):
        name = good[j]
        if name not in uv_cache:
            uv_cache.clear()  # one scan in memory at a time
            uv_cache[name] = load_uv_images(out / "cache" / name / "uv.json")
        return uv_cache[name]

    while True:
        good = [names[i] for i in ok_idx]
        trusted = np.array([names[i] not in transferred for i in ok_idx])
        lm_px = np.stack(lm_px_list)
        # the reference layout comes from hand-placed landmarks when there are any
        ref_lm = reference_landmarks(lm_px[trusted] if trusted.any() else lm_px)
        n = len(good)
        group = _hash_json({"keys": keys, "cfg": cfg.align_key()})
        map_file = lambda name, group=group: out / "cache" / name / f"map-{group}.npy"  # noqa: E731
        history = []
        try:
            if not all(map_file(nm).exists() for nm in good):
                history = _align(good, trusted, lm_px, ref_lm, map_file, uv, scans, ok_idx, transferred, layout,
                                 out, cfg, bar, rasteriser)
            break
        except _ScanFault as fault:
            j = fault.index
            uv_cache.clear()
            _fault(failed, scans[ok_idx[j]], "align", fault.error, good[j])
            del ok_idx[j], keys[j], lm_px_list[j]
            _need_two(ok_idx, out, failed, "aligned")
    timings["align"] = time.perf_counter() - t0

    # ---- stage 3: template over the reference face region ------------------------------
    log.info("stage template")
    t0 = time.perf_counter()
    coverage = np.zeros(size, np.float64)
    axial = np.zeros(size, np.float64)
    for j in bar(range(n), desc="template"):
        m_j = np.load(map_file(good[j]), allow_pickle=False)
        wm = warp_mask(uv(j).mask, m_j)
        coverage += wm
        if cfg.template_region != "face" and cfg.projection == "cylindrical":
            nrm = warp_image(uv(j).normals, m_j, mask=uv(j).mask)
            axial += np.where(wm, np.abs(np.nan_to_num(nrm[:, :, 1])), 0.0)
    covered = coverage >= cfg.template_coverage * n
    # beyond the landmarks, where the cylinder sees the surface end-on (under the chin, the
    # top of the head) a UV pixel spans millimetres of surface and nothing anchors the map
    facing = (axial / np.maximum(coverage, 1) <= _END_ON
              if cfg.template_region != "face" and cfg.projection == "cylindrical" else None)
    region = _face_region(covered, ref_lm, cfg.template_region, facing=facing)
    if cfg.template:
        template = template_from_mesh(cfg.template, layout, ref_lm, size)
    else:
        template = grid_template(region, spacing=cfg.template_spacing, landmarks=ref_lm)
    template_ids = np.arange(template.n_vertices)
    timings["template"] = time.perf_counter() - t0

    # ---- stage 4: resampling ------------------------------------------------------------
    log.info("stage resample")
    t0 = time.perf_counter()
    min_template_share = 0.05  # a scan that covers less than this of the template is refused
    nv = template.n_vertices
    shapes = np.full((n, nv, 3), np.nan)
    colors = np.full((n, nv, 3), np.nan)
    present = np.zeros((n, nv), bool)
    extra_names = sorted(attributes[ok_idx[0]].keys()) if attributes else []
    extras = {k: np.full((n, nv), np.nan) for k in extra_names}
    placements, ok = [], np.ones(n, bool)
    for j in bar(range(n), desc="resample"):
        try:
            im = uv(j)
            imgs = {"shape": im.shape, "texture": im.texture[:, :, :3]}
            for k in extra_names:
                imgs[k] = im.extras[k]
            vals, pres, _ = resample(np.load(map_file(good[j]), allow_pickle=False), template, imgs, mask=im.mask)
            if pres.mean() < min_template_share:
                raise InputError(source_label(scans[ok_idx[j]]),
                                 f"covers only {100 * pres.mean():.1f}% of the template (the other scans: "
                                 f"{100 * cfg.template_coverage:.0f}% or more of it); wrong landmarks or units?")
        except SCAN_FAULTS as exc:
            _fault(failed, scans[ok_idx[j]], "resample", exc, good[j])
            ok[j] = False
            placements.append(None)
            continue
        shapes[j], colors[j], present[j] = vals["shape"], vals["texture"], pres
        for k in extra_names:
            extras[k][j] = vals[k][:, 0] if vals[k].ndim == 2 else vals[k]
        placements.append(im.placement)
    uv_cache.clear()
    if not ok.all():
        good = [g for g, k in zip(good, ok) if k]
        placements = [pl for pl, k in zip(placements, ok) if k]
        shapes, colors, present = shapes[ok], colors[ok], present[ok]
        extras = {k: v[ok] for k, v in extras.items()}
        n = len(good)
        _need_two(good, out, failed, "resampled")
    timings["resample"] = time.perf_counter() - t0

    # ---- stage 5: model + export --------------------------------------------------------
    log.info("stage model")
    t0 = time.perf_counter()
    keep = present.any(axis=0)  # template vertices seen by no scan cannot be modelled
    if not keep.all():
        log.warning("dropping %d template vertices missing in every scan", int((~keep).sum()))
        if cfg.template:
            log.warning("the user template loses %d vertices no scan covers; template.npz "
                        "'source_index' maps the model's vertices to the template's", int((~keep).sum()))
        template, idx = template.subset(keep)
        template_ids = template_ids[idx]
        shapes, colors, present = shapes[:, idx], colors[:, idx], present[:, idx]
        extras = {k: v[:, idx] for k, v in extras.items()}
    model = build_model(shapes, colors, template.faces, mask=present, gpa=cfg.gpa,
                        variance_fraction=cfg.variance_fraction, n_components=cfg.n_components,
                        landmark_indices=template.landmark_indices)
    save_statismo(out / "model.h5", model, metadata={"builder": "mmbuild", "config": json.dumps(cfg.to_dict()),
                                                     "scans": json.dumps(good)})
    save_model_npz(out / "model.npz", model)
    save_component_meshes(out / "model_meshes", model)
    corr = out / "correspondence"
    corr.mkdir(exist_ok=True)
    for j in range(n):
        v = shapes[j].copy()
        miss = ~present[j]
        if miss.any():
            v[miss] = _complete(model, shapes[j], present[j])[miss]
        save_mesh_ply(corr / f"{good[j]}.ply", placements[j].invert(v), template.faces,
                      colors=np.nan_to_num(np.where(miss[:, None], model.mean_color, colors[j])))
    reg = {"names": np.array(good), "shapes_scan_frame": np.stack([placements[j].invert(shapes[j]) for j in range(n)]),
           "colors": colors, "present": present, "faces": template.faces}
    save_npz(corr / "registered.npz", reg)
    save_npz(out / "template.npz", {"pixels": template.pixels, "faces": template.faces,
                                       "source_index": template_ids,
                                       "landmark_indices": template.landmark_indices
                                       if template.landmark_indices is not None else np.zeros(0, np.int64),
                                       "size": np.array(template.size), "layout": np.array(json.dumps(layout.to_dict()))})
    timings["model+export"] = time.perf_counter() - t0
    write_failed(out, failed)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    log.info("built a model from %d scans (%d failed): %s", n, len(failed),
             ", ".join(f"{k} {v:.1f}s" for k, v in timings.items()))
    return BuildResult(model=model, names=good, shapes=shapes, colors=colors, present=present,
                       template=template, extras=extras, failed=failed, timings=timings,
                       flow_history=history, peak_memory_mb=peak, recomputed=recomputed)


class _ScanFault(Exception):
    """A scan of the group could not be aligned (``index`` into the group)."""

    def __init__(self, index: int, error: BaseException):
        super().__init__(str(error))
        self.index = index
        self.error = error


def _need_two(ok_idx, out: Path, failed: list, what: str) -> None:
    if len(ok_idx) < 2:
        write_failed(out, failed)
        raise MmbuildError(f"only {len(ok_idx)} scan(s) could be {what}; a model needs at least 2 "
                           f"(see {out / 'failed.json'} for why the others were skipped)")


def _align(good, trusted, lm_px, ref_lm, map_file, uv, scans, ok_idx, transferred, layout, out: Path,
           cfg: BuildConfig, bar, rasteriser) -> list:
    """TPS + groupwise flow of the whole group into ``map_file(name)``; returns the flow history.

    Raises
    ------
    _ScanFault
        A scan's landmark TPS failed.
    """
    n = len(good)
    size = (cfg.size, cfg.size)
    extra = {}
    if cfg.feature_matches and trusted.any() and not trusted.all():
        extra = _feature_control_points(scans, ok_idx, good, trusted, lm_px, ref_lm,
                                        transferred, layout, size, out, cfg, bar, rasteriser)
    work = {j: out / "cache" / good[j] / "map-work.npy" for j in range(n)}

    def load(j):
        im = uv(j)
        return flow_feature(im.texture, im.normals, channels=cfg.flow_channels,
                            curvature=im.extras.get("_mean_curvature")), im.mask

    flow_kwargs = {"method": cfg.flow_method, "preset": cfg.flow_preset,
                   "max_flow_px": cfg.flow_max * cfg.size * cfg.flow_scale,
                   "smooth": cfg.flow_smooth * cfg.size * cfg.flow_scale}
    target = trusted if cfg.flow_target == "landmarked" and trusted.any() else None
    ppm = pixels_per_mm(layout, size)
    flow_px = cfg.landmark_flow_error * ppm
    noise = None
    if cfg.landmark_noise == "auto" and trusted.sum() >= 3:
        noise = estimate_landmark_noise(ref_lm, lm_px[trusted], floor_px=cfg.landmark_noise_floor * ppm,
                                        flow_px=flow_px)
        log.info("landmark noise %.2f mm per axis: TPS smoothing %.3g px², anchor strength %.2f",
                 noise.sigma_px / ppm, noise.tps_regularisation, noise.anchor_strength)

    def skin_gate():
        from scipy.spatial import cKDTree

        # skin detail of one person agrees, of different people not (about 0); brows,
        # lash lines and lips near the landmarks are shared by everyone and left out
        yy, xx = np.mgrid[: size[0], : size[1]]
        near = cKDTree(ref_lm).query(np.stack([xx.ravel(), yy.ravel()], 1), distance_upper_bound=8.0 * ppm)[0]
        sel = np.unique(np.linspace(0, n - 1, min(n, 12)).round().astype(int))  # bounded memory
        agree = texture_agreement(len(sel), lambda k: (uv(sel[k]).texture, uv(sel[k]).mask),
                                  lambda k: np.load(work[sel[k]], allow_pickle=False), sigma=0.5 * ppm,
                                  exclude=np.isfinite(near).reshape(size))
        med = float(np.nanmedian(agree)) if np.isfinite(agree).any() else 0.0
        log.info("skin-detail agreement between the scans %.2f (flow from %.2f)", med, cfg.flow_skin_threshold)
        return med >= cfg.flow_skin_threshold

    gate = skin_gate if cfg.flow_skin_check and "texture" in cfg.flow_channels and n >= 2 else None
    try:
        ares = align_scans(lm_px, ref_lm, size, load, lambda j: np.load(work[j], allow_pickle=False),
                           lambda j, m: save_npy(work[j], m), trusted=trusted, noise=noise, flow_px=flow_px,
                           consensus_passes=cfg.landmark_consensus_passes, passes=cfg.align_passes,
                           tps_regularisation=cfg.tps_regularisation, tps_stride=cfg.tps_stride, extra=extra,
                           flow=cfg.flow, flow_rounds=cfg.flow_rounds, flow_scale=cfg.flow_scale,
                           flow_kwargs=flow_kwargs, anchor=cfg.flow_anchor, target_scans=target,
                           target_rounds=cfg.flow_target_rounds, flow_gate=gate,
                           local_radius=cfg.landmark_local_radius * ppm if cfg.landmark_local_radius > 0 else None,
                           progress=bar)
    except TPSFailure as exc:
        raise _ScanFault(exc.index, InputError(source_label(scans[ok_idx[exc.index]]),
                                               f"its landmark thin-plate spline failed ({exc.error})")) from None
    history = ares.history
    for j in range(n):
        for old in (out / "cache" / good[j]).glob("map-*.npy"):
            if old != work[j]:
                old.unlink()
        os.replace(work[j], map_file(good[j]))
    return history


def _correspond_stage(scans, names, out: Path, cfg: BuildConfig, bar, failed: list) -> dict:
    """Functional-map landmarks for the scans that have none (cached per scan).

    Returns
    -------
    landmarks : dict[str, (L, 3) float64]
    failed : set of int
        Scans that failed here (already recorded in ``failed``).
    """
    bad = set()
    marked = {}
    for i, src in enumerate(scans):
        try:
            marked[i] = has_landmarks(src)
        except SCAN_FAULTS as exc:
            _fault(failed, src, "correspond", exc, names[i])
            bad.add(i)
    need = [i for i in marked if not marked[i]]
    if not need or cfg.correspond == "off":
        return {}, bad
    from mmbuild.correspond import (CORRESPOND_VERSION, SHIPPED_REFERENCE_NAME, SPECTRAL_EVERY, shipped_reference,
                                    spectrum, transfer_landmarks)

    # the reference: the first landmarked scan that loads and passes the checks; with no
    # landmarked scan at all, the reference face shipped with the package
    ref_mesh, r = None, None
    for i in (i for i in marked if marked[i]):
        try:
            ref_mesh, r = _load_checked(scans[i], cfg), i
            break
        except SCAN_FAULTS as exc:
            _fault(failed, scans[i], "correspond", exc, names[i])
            bad.add(i)
    if ref_mesh is None:
        if any(marked.values()):
            log.error("no usable landmarked scan: functional maps need one landmarked reference; "
                      "the %d scan(s) without landmarks are skipped", len(need))
            return {}, bad
        ref_mesh = shipped_reference()
        log.info("no scan has landmarks: functional maps from the shipped reference %s (%s, %d vertices)",
                 SHIPPED_REFERENCE_NAME, ref_mesh.source, ref_mesh.n_vertices)
    ref_name = names[r] if r is not None else SHIPPED_REFERENCE_NAME
    refine = cfg.correspond_refine and not cfg.correspond_extrinsic
    ckey = {"ref": _source_key(scans[r]) if r is not None else ref_mesh.source, "mode": cfg.correspond,
            "k": cfg.correspond_k, "ortho": cfg.correspond_orthonormal, "refine": refine, "v": _CACHE_VERSION,
            "landmarks": "barycentric", "spectral_every": list(SPECTRAL_EVERY),
            "extrinsic": cfg.correspond_extrinsic, "cv": CORRESPOND_VERSION}
    result, todo = {}, []
    for i in need:
        f = out / "cache" / "correspond" / f"{names[i]}.landmarks.npy"
        key = _hash_json({**ckey, "src": _source_key(scans[i])})
        kf = f.with_suffix(".key")
        if f.exists() and kf.exists() and kf.read_text() == key:
            result[names[i]] = np.load(f, allow_pickle=False)
        else:
            todo.append((i, f, kf, key))
    if not todo:
        return result, bad
    if cfg.correspond == "groupwise":
        # the whole collection at once (a cached scan is recomputed with the others)
        todo = [(i, out / "cache" / "correspond" / f"{names[i]}.landmarks.npy", None, None) for i in need]
        todo = [(i, f, f.with_suffix(".key"), _hash_json({**ckey, "src": _source_key(scans[i])}))
                for i, f, _, _ in todo]
    cache_dir = out / "cache" / "eigenbasis"
    ref_spec = spectrum(ref_mesh, cache_dir=cache_dir)
    meshes, specs, ok = [], [], []
    for i, f, kf, key in bar(todo, desc="correspond: spectra"):
        try:
            m = _load_checked(scans[i], cfg, landmarks=False)
            specs.append(spectrum(m, cache_dir=cache_dir))
            meshes.append(m)
            ok.append((i, f, kf, key))
        except SCAN_FAULTS as exc:
            _fault(failed, scans[i], "correspond", exc, names[i])
            bad.add(i)
    if not ok:
        return result, bad
    if cfg.correspond == "groupwise":
        transfers = transfer_landmarks(ref_mesh, meshes, k=cfg.correspond_k, mode="groupwise",
                                       orthonormal=cfg.correspond_orthonormal, refine=refine,
                                       extrinsic=cfg.correspond_extrinsic, spectra=[ref_spec] + specs)
    else:
        transfers, done = [], []
        for (i, *rest), m, sp in bar(list(zip(ok, meshes, specs)), desc="correspond: maps"):
            try:
                transfers += transfer_landmarks(ref_mesh, [m], k=cfg.correspond_k, refine=refine,
                                                extrinsic=cfg.correspond_extrinsic, spectra=[ref_spec, sp])
                done.append((i, *rest))
            except SCAN_FAULTS as exc:
                _fault(failed, scans[i], "correspond", exc, names[i])
                bad.add(i)
        ok = done
    for (i, f, kf, key), tr in zip(ok, transfers):
        f.parent.mkdir(parents=True, exist_ok=True)
        save_npy(f, tr.landmarks)
        save_npy(f.with_name(f"{names[i]}.C_rs.npy"), tr.C_rs)
        save_text(kf, key)
        result[names[i]] = tr.landmarks
    log.info("functional-map landmarks for %d scan(s) from reference %s", len(ok), ref_name)
    return result, bad


def _feature_control_points(scans, idx, good, trusted, lm_px, ref_lm, transferred, layout, size, out: Path,
                            cfg: BuildConfig, bar, rasteriser) -> dict:
    """SIFT matches of each functional-map-landmarked scan with the landmarked reference scan
    as TPS control points (see ``BuildConfig.feature_matches``).

    Returns
    -------
    dict[int, (scan (q, 2), ref (q, 2))]
        Keyed by position in ``good``.
    """
    from mmbuild.align import feature_control_points
    from mmbuild.correspond import lifted_evecs
    from mmbuild.matches import reliable_matches, three_cycle_filter
    from mmbuild.rasterise import UVRasteriser

    r = int(np.flatnonzero(trusted)[0])
    free = [j for j in range(len(good)) if not trusted[j]]
    rast = rasteriser or UVRasteriser()
    cache_dir = out / "cache" / "eigenbasis"

    def scan(j):
        mesh = _landmarked_scan(scans[idx[j]], cfg, transferred.get(good[j]))
        images = unwrap_scan(mesh.replace(name=good[j]), projection=cfg.projection, size=size, layout=layout,
                             rasteriser=rast)
        return mesh.replace(name=good[j]), images, lifted_evecs(mesh, cache_dir=cache_dir)

    def c_rs(j):
        return np.load(out / "cache" / "correspond" / f"{good[j]}.C_rs.npy", allow_pickle=False)

    result, to_ref = {}, {}
    try:
        try:
            ref = scan(r)
        except (MmbuildError, ValueError, OSError) as exc:
            log.warning("reference %s cannot be loaded for feature matches (%s); landmarks only", good[r], exc)
            return result
        loaded = {}

        def get(j):
            # the last two scans stay loaded: scan t of one 3-cycle is scan s of the next
            if j not in loaded:
                if len(loaded) >= 2:
                    del loaded[next(iter(loaded))]
                loaded[j] = scan(j)
            return loaded[j]

        def matches_to_ref(j):
            if j not in to_ref:
                to_ref[j] = reliable_matches(*get(j), *ref, c_rs(j))
            return to_ref[j]

        for pos, j in enumerate(bar(free, desc="feature matches")):
            try:
                m_sr = matches_to_ref(j)
                if len(free) > 1:
                    # 3-cycle through the next functional-map scan t: s -> t, t -> r, s -> r
                    t = free[(pos + 1) % len(free)]
                    C_ts = np.linalg.lstsq(c_rs(t), c_rs(j), rcond=None)[0]
                    s_imgs = get(j)
                    m_tr = matches_to_ref(t)
                    m_st = reliable_matches(*s_imgs, *get(t), C_ts)
                    keep = three_cycle_filter(m_st, m_tr, m_sr, vertices_3=ref[0].vertices, tol=2.0).keep_13
                    m_sr = m_sr.select(keep)
                pts = feature_control_points(m_sr.pix_1, m_sr.pix_2, lm_px[r], ref_lm)
                log.info("%s: %d feature matches with %s (3-cycle checked) -> %d control points", good[j],
                         len(m_sr), good[r], len(pts[0]))
                if len(pts[0]) >= 3:
                    result[j] = pts
            except (MmbuildError, ValueError, OSError, np.linalg.LinAlgError) as exc:
                log.warning("%s: no feature matches (%s); landmarks only", good[j], exc)
    finally:
        if rasteriser is None:
            rast.release()
    return result


def template_from_mesh(path, layout: UVLayout, ref_lm: np.ndarray, size) -> Template:
    """A user-given template mesh as a :class:`Template` in the reference UV image.

    Parameters
    ----------
    path : path-like
        Mesh file with landmarks (the sidecar convention of :func:`mmbuild.io.find_landmarks`).
    layout : UVLayout
    ref_lm : (L, 2) float64
        Reference landmark pixels.
    size : (int, int)

    Returns
    -------
    Template
        Landmark indices are the template vertices nearest to its landmarks.
    """
    from scipy.spatial import cKDTree

    from mmbuild.io import load_mesh
    from mmbuild.tps import fit_tps
    from mmbuild.unwrap import project

    mesh = load_mesh(path)
    if mesh.landmarks is None or mesh.landmarks.shape[0] != ref_lm.shape[0]:
        has = "none" if mesh.landmarks is None else mesh.landmarks.shape[0]
        raise InputError(path, f"a template needs {ref_lm.shape[0]} landmarks (a sidecar landmark file), it has {has}")
    pl = place(mesh, projection=layout.projection)
    to_px = lambda x: layout.uv_to_pixel(layout.to_uv(project(pl.apply(x), layout.projection)), size)  # noqa: E731
    warp = fit_tps(to_px(mesh.landmarks), ref_lm)
    pixels = warp(to_px(mesh.vertices))
    _, lm_idx = cKDTree(mesh.vertices).query(mesh.landmarks)
    return Template(pixels=pixels, faces=mesh.faces, landmark_indices=np.asarray(lm_idx, np.int64),
                    size=tuple(size))


def _face_region(covered: np.ndarray, ref_lm: np.ndarray, crop: str = "face", *,
                 facing: np.ndarray | None = None) -> np.ndarray:
    """The template region: reference pixels covered by enough scans, cropped by ``crop``
    (see ``BuildConfig.template_region``; ``facing``: pixels whose surface faces the
    cylinder's side), the largest connected piece with its holes filled where covered."""
    from scipy import ndimage
    from scipy.spatial import ConvexHull
    from skimage.draw import polygon

    h, w = covered.shape
    lm = np.asarray(ref_lm, dtype=np.float64)
    height = lm[:, 1].max() - lm[:, 1].min()
    brows = lm[17:27] if lm.shape[0] == 68 else lm[lm[:, 1] < np.percentile(lm[:, 1], 20)]
    forehead = brows - [0.0, 0.45 * height]
    pts = np.concatenate([lm, forehead])
    c = pts.mean(0)
    pts = c + 1.06 * (pts - c)
    hull = ConvexHull(pts)
    rr, cc = polygon(pts[hull.vertices, 1], pts[hull.vertices, 0], (h, w))
    inside = np.zeros((h, w), bool)
    inside[rr, cc] = True
    region = covered & inside
    if crop != "face":
        # beyond the landmark hull: only surface facing the cylinder's side more than its
        # axis (a UV pixel end-on spans millimetres and nothing anchors the map there)
        region = covered & (inside | (True if facing is None else facing))
    if crop == "shared":
        # and not under the chin: below the jaw line the landmark TPS only extrapolates
        # (there the spread measured 3-7 mm on ICT-FaceKit scans)
        jaw = lm[:17] if lm.shape[0] == 68 else lm[lm[:, 1] > np.percentile(lm[:, 1], 80)]
        jaw = jaw[np.argsort(jaw[:, 0])]
        below_jaw = np.interp(np.arange(w), jaw[:, 0], jaw[:, 1]) + 0.04 * height
        region &= np.arange(h)[:, None] <= below_jaw[None, :]
    lab, k = ndimage.label(region)
    if k == 0:
        raise MmbuildError("no reference pixel is covered by enough scans to form a template "
                           "(lower template_coverage)")
    sizes = np.bincount(lab.ravel())[1:]
    region = lab == (np.argmax(sizes) + 1)
    return ndimage.binary_fill_holes(region) & covered


def _complete(model, shape: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Fill missing vertices with the model's reconstruction (placed frame)."""
    proj = model.project(np.nan_to_num(shape), mask=present, align=True)
    rec = model.instance(proj.alpha)[0]
    return proj.to_model.inverse().apply(rec)
