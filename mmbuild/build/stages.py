"""The stages of a build, each a function of explicit inputs and outputs.

Every per-scan step (:func:`unwrap_one`, :func:`resample_one`) is a function of one scan
plus shared, read-only state (:class:`StageContext`), writing only that scan's cache
files; a stage loops over its scans and records the scans that fail in the
:class:`FaultLog`. The group steps (alignment, template, model) read the per-scan results
from the cache (:class:`~mmbuild.build.cache.BuildLayout`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from mmbuild.align.groupwise import (TPSFailure, align_scans, estimate_landmark_noise, flow_feature, pixels_per_mm,
                                     reference_landmarks)
from mmbuild.align.skin import pairwise_texture_agreement, same_skin_groups, texture_agreement
from mmbuild.align.warps import keep_where, warp_image, warp_mask
from mmbuild.build.cache import BuildLayout, hash_json, source_key
from mmbuild.build.config import CACHE_VERSION, BuildConfig
from mmbuild.build.template import face_region, jaw_distance, template_from_mesh
from mmbuild.engine import LocalEngine
from mmbuild.errors import SCAN_FAULTS, InputError, MmbuildError
from mmbuild.io import save_json, save_npy, save_npz, save_text, write_failed
from mmbuild.io.checks import check_scan
from mmbuild.io.scans import ScanSource, has_landmarks, load_source, source_label
from mmbuild.mesh import TexturedMesh
from mmbuild.uv.layout import UVLayout
from mmbuild.uv.resample import Template, bilinear, grid_template, resample
from mmbuild.uv.scan import load_uv_parts, unwrap_scan

__all__ = ["Scan", "FaultLog", "StageContext", "Alignment", "Resampled",
           "resolve_scans", "landmarked_scan", "correspond_stage", "align_stage", "template_stage",
           "slide_stage", "resample_one", "resample_stage", "scan_subjects", "model_stage", "export_stage"]

log = logging.getLogger(__name__)

#: with ``model.pca = "auto"`` on a cluster, the PCA runs over blocks on disk above this many
#: bytes of registered shapes
_STREAMED_BYTES = 1 << 30
#: a scan that covers less than this share of the template is refused
_MIN_TEMPLATE_SHARE = 0.05


# --------------------------------------------------------------------------------------
# shared state
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scan:
    """One input scan: its source (a path, a :class:`ScanSource` or a mesh), its unique name,
    and the per-vertex attributes to carry through the registration (or ``None``)."""

    source: object
    name: str
    attributes: dict | None = None

    @property
    def label(self) -> str:
        return source_label(self.source)


@dataclass
class FaultLog:
    """The scans a build skipped: ``{"scan", "stage", "error"}`` each, in ``failed.json``."""

    out: Path
    records: list = field(default_factory=list)

    def record(self, scan: Scan, stage: str, exc: BaseException) -> None:
        log.error("skipping %s: %s", scan.name, exc)
        self.records.append({"scan": scan.label, "stage": stage, "error": str(exc)})

    def write(self) -> None:
        write_failed(self.out, self.records)

    def need_two(self, n: int, what: str) -> None:
        """Stop the build (writing ``failed.json``) when fewer than two scans are left."""
        if n < 2:
            self.write()
            raise MmbuildError(f"only {n} scan(s) could be {what}; a model needs at least 2 "
                               f"(see {self.out / 'failed.json'} for why the others were skipped)")


@dataclass(frozen=True)
class TaskContext:
    """What a per-scan task needs (small and picklable: it travels to cluster workers)."""

    cfg: BuildConfig
    paths: BuildLayout
    layout: UVLayout

    @property
    def size(self) -> tuple[int, int]:
        return (self.cfg.uv.size, self.cfg.uv.size)


@dataclass(frozen=True)
class StageContext(TaskContext):
    """Read-only state every stage shares (the fault log only grows): the task context plus
    the fault log, the progress bar, an optional rasteriser (this process only) and the
    engine the per-scan work runs on."""

    faults: FaultLog = None
    bar: Callable = lambda it, **kw: it
    rasteriser: object = None
    engine: object = None

    def __post_init__(self):
        if self.engine is None:
            object.__setattr__(self, "engine", LocalEngine(self.bar))

    @property
    def task(self) -> TaskContext:
        return TaskContext(self.cfg, self.paths, self.layout)

    @property
    def in_process(self) -> bool:
        return isinstance(self.engine, LocalEngine)


def resolve_scans(scans, attributes=None) -> list[Scan]:
    """Name every scan once (file stem, mesh name or ``scan_0007``); names must be unique.

    Parameters
    ----------
    scans : list of path-like, ScanSource or TexturedMesh
    attributes : list of dict[str, (n_i,) array], optional
        One dict per scan.
    """
    scans = list(scans)
    if attributes is not None and len(attributes) != len(scans):
        raise InputError("attributes", f"needs one dict per scan ({len(scans)}), got {len(attributes)}")
    names = [_scan_name(s, i) for i, s in enumerate(scans)]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError("scans", f"scan names must be unique, repeated: {dup}")
    return [Scan(s, n, None if attributes is None else attributes[i]) for i, (s, n) in enumerate(zip(scans, names))]


def _scan_name(src, index: int) -> str:
    if isinstance(src, TexturedMesh):
        return src.name if src.name and src.name != "mesh" else f"scan_{index:04d}"
    return src.name if isinstance(src, ScanSource) else ScanSource(path=Path(src)).name


def _load_checked(scan: Scan, cfg: BuildConfig, *, landmarks=None) -> TexturedMesh:
    """Load a scan and run the scan checks (landmark count and placement, winding, units) of
    :func:`mmbuild.io.checks.check_scan`."""
    mesh = load_source(scan.source, landmarks=landmarks, allow_outside=cfg.input.allow_outside_paths)
    return check_scan(mesh, n_landmarks=cfg.input.landmarks, units=cfg.input.units)[0]


def landmarked_scan(scan: Scan, cfg: BuildConfig, transferred: np.ndarray | None) -> TexturedMesh:
    """A scan as it is unwrapped: its own landmarks or the ``(L, 3)`` transferred ones, checked."""
    mesh = load_source(scan.source, landmarks=False if transferred is not None else None,
                       allow_outside=cfg.input.allow_outside_paths)
    if transferred is not None:
        mesh = mesh.replace(landmarks=transferred)
    if mesh.landmarks is None:
        raise InputError(mesh.source, "has no landmarks, and none were transferred to it (give a landmark file "
                                      "beside it, see mmbuild.io.find_landmarks, or build it with at least one "
                                      "usable landmarked scan and correspond on)")
    return check_scan(mesh, n_landmarks=cfg.input.landmarks, units=cfg.input.units)[0]


# --------------------------------------------------------------------------------------
# stage 0: functional-map landmarks for scans without any
# --------------------------------------------------------------------------------------

def correspond_stage(ctx: StageContext, scans: list[Scan]) -> tuple[dict, set]:
    """Functional-map landmarks for the scans that have none (cached per scan).

    Returns
    -------
    landmarks : dict[str, (L, 3) float64]
        By scan name.
    failed : set of str
        Names of the scans that failed here (already recorded).
    """
    cfg = ctx.cfg
    bad = set()
    marked = {}
    for s in scans:
        try:
            marked[s.name] = has_landmarks(s.source)
        except SCAN_FAULTS as exc:
            ctx.faults.record(s, "correspond", exc)
            bad.add(s.name)
    need = [s for s in scans if s.name in marked and not marked[s.name]]
    if not need or cfg.correspond.mode == "off":
        return {}, bad
    from mmbuild.correspond.transfer import (CORRESPOND_VERSION, SHIPPED_REFERENCE_NAME, SPECTRAL_EVERY,
                                             STEPPING_STONE_MIN, shipped_reference)

    # the reference: the first landmarked scan that loads and passes the checks; with no
    # landmarked scan at all, the reference face shipped with the package
    ref_mesh, ref = None, None
    for s in (s for s in scans if marked.get(s.name)):
        try:
            ref_mesh, ref = _load_checked(s, cfg), s
            break
        except SCAN_FAULTS as exc:
            ctx.faults.record(s, "correspond", exc)
            bad.add(s.name)
    if ref_mesh is None:
        if any(marked.values()):
            log.error("no usable landmarked scan: functional maps need one landmarked reference; "
                      "the %d scan(s) without landmarks are skipped", len(need))
            return {}, bad
        ref_mesh = shipped_reference()
        log.info("no scan has landmarks: landmarks from the shipped reference %s (%s, %d vertices)",
                 SHIPPED_REFERENCE_NAME, ref_mesh.source, ref_mesh.n_vertices)
    ref_name = ref.name if ref is not None else SHIPPED_REFERENCE_NAME
    c = cfg.correspond
    mode = c.mode
    if ref is None and mode != "register":
        log.warning("no scan has landmarks: the shipped reference is registered onto the scans (correspond.mode = "
                    "%r needs a landmarked scan)", mode)
        mode = "register"
    refine = _refine(c)
    ckey = {"ref": source_key(ref.source) if ref is not None else ref_mesh.source, "mode": mode,
            "k": c.k, "ortho": c.orthonormal, "refine": refine, "v": CACHE_VERSION,
            "landmarks": "barycentric", "spectral_every": list(SPECTRAL_EVERY),
            "extrinsic": c.extrinsic, "cv": CORRESPOND_VERSION, "weights": [c.color_weight, c.shape_weight],
            "appearance": c.appearance}

    def fault(item, exc):
        ctx.faults.record(item[0], "correspond", exc)
        bad.add(item[0].name)

    result, got = {}, {}
    if ref is None and mode == "register" and len(need) >= STEPPING_STONE_MIN:
        stone, got = _stepping_stone(ctx, ref_mesh, ckey, need, fault)
        result.update(got)
        if stone is not None:
            s, ref_mesh = stone
            ckey = _stone_key(ckey, s, ref_mesh.landmarks)
            ref_name = f"{s.name} (its landmarks from {SHIPPED_REFERENCE_NAME})"
        need = [s for s in need if s.name not in result and s.name not in bad]
    done = _transfer_cached(ctx, ref_mesh, ckey, need, fault)
    result.update(done)
    how = {"gmds": "functional-map + GMDS", "register": "registered"}.get(mode, "functional-map")
    log.info("%s landmarks for %d scan(s) from reference %s%s", how, len(done), ref_name,
             f" (and {len(got)} while choosing the reference: {', '.join(got)})" if got else "")
    return result, bad


def _refine(c) -> bool:
    """ZoomOut refinement of the maps: as configured, never with the extrinsic registration."""
    return bool(c.refine and not c.extrinsic)


def _stone_key(ckey: dict, s: Scan, landmarks: np.ndarray) -> dict:
    """The transfer cache key of landmarks from the stepping stone ``s``."""
    from mmbuild.correspond.transfer import SHIPPED_REFERENCE_NAME

    return {**ckey, "ref": source_key(s.source), "via": SHIPPED_REFERENCE_NAME,
            "ref_landmarks": hash_json(np.round(landmarks, 6).tolist())}


def _stepping_stone(ctx: StageContext, shipped: TexturedMesh, ckey: dict, need: list, fault):
    """With no landmarked scan: the first scan, landmarked from the shipped face, as the
    reference for the others when it is nearer the second scan than the shipped face is
    (:func:`mmbuild.correspond.transfer.try_stepping_stone`; the choice is cached).

    Returns
    -------
    stone : (Scan, TexturedMesh) or None
        The scan and its mesh with the landmarks from the shipped face; ``None``: keep the
        shipped face.
    landmarks : dict[str, (L, 3) float64]
        The first scan's landmarks from the shipped face (empty when it failed) and, once the
        choice is made, the second scan's from the chosen reference (cached with its key).
    """
    from mmbuild.correspond.transfer import try_stepping_stone

    cfg, paths = ctx.cfg, ctx.paths
    a, b = need[0], need[1]
    try:
        mesh_a = _load_checked(a, cfg, landmarks=False)  # once: for its transfer and as the stone
    except SCAN_FAULTS as exc:
        fault((a,), exc)
        return None, {}
    got = _transfer_cached(ctx, shipped, ckey, [a], fault, loaded=mesh_a)
    if a.name not in got:
        return None, got
    mesh_a = mesh_a.replace(landmarks=got[a.name])
    f = paths.cache / "correspond" / "stepping-stone.json"
    key = hash_json({**ckey, "a": source_key(a.source), "b": source_key(b.source)})
    info = json.loads(f.read_text()) if f.exists() else {}
    if info.get("key") != key:
        st = try_stepping_stone(mesh_a, lambda: _load_checked(b, cfg, landmarks=False), b.name,
                                cache_dir=paths.eigenbasis, color_weight=cfg.correspond.color_weight,
                                shape_weight=cfg.correspond.shape_weight,
                                refine_appearance=None if cfg.correspond.appearance else False)
        if st is None:
            return None, got
        info = {"key": key, "stone": st.used, "departure_shipped": st.departure_shipped,
                "departure_stone": st.departure_stone}
        f.parent.mkdir(parents=True, exist_ok=True)
        save_json(f, info)
        # the second scan's registration from the chosen reference is its result
        bkey = _stone_key(ckey, a, mesh_a.landmarks) if st.used else ckey
        _save_transfer(paths, b, _transfer_key(bkey, b), st.second)
        got[b.name] = st.second.landmarks
    return ((a, mesh_a) if info["stone"] else None), got


def _transfer_cached(ctx: StageContext, ref_mesh: TexturedMesh, ckey: dict, need: list, fault, *,
                     loaded: TexturedMesh | None = None) -> dict:
    """Landmarks from ``ref_mesh`` for the scans ``need`` (read from the cache where its key
    matches, else transferred and cached); a scan that fails is passed to ``fault``. ``loaded``:
    the mesh of the one scan in ``need``, already loaded by the caller.

    Returns
    -------
    dict[str, (L, 3) float64]
        By scan name.
    """
    from mmbuild.correspond.transfer import transfer_to_each

    cfg, paths, c = ctx.cfg, ctx.paths, ctx.cfg.correspond
    mode = ckey["mode"]  # (the configured mode, or "register" from the shipped reference)
    result, todo = {}, []
    for s in need:
        f, kf = paths.transferred_landmarks(s.name), paths.transfer_key(s.name)
        key = _transfer_key(ckey, s)
        if f.exists() and kf.exists() and kf.read_text() == key:
            result[s.name] = np.load(f, allow_pickle=False)
        else:
            todo.append((s, key))
    if not todo:
        return result
    if mode == "groupwise":
        # the whole collection at once (a cached scan is recomputed with the others)
        todo = [(s, _transfer_key(ckey, s)) for s in need]
    if loaded is not None and len(need) != 1:
        raise ValueError("loaded: only for a single scan")

    def load(item):
        return loaded if loaded is not None else _load_checked(item[0], cfg, landmarks=False)

    done = transfer_to_each(ref_mesh, todo, load, k=c.k,
                            mode="pairwise" if mode == "gmds" else mode, orthonormal=c.orthonormal,
                            refine=_refine(c), extrinsic=c.extrinsic, gmds=mode == "gmds",
                            cache_dir=paths.eigenbasis, engine=ctx.engine, on_fault=fault, color_weight=c.color_weight,
                            shape_weight=c.shape_weight, refine_appearance=None if c.appearance else False)
    for (s, key), tr in done:
        _save_transfer(paths, s, key, tr)
        result[s.name] = tr.landmarks
    return result


def _transfer_key(ckey: dict, s: Scan) -> str:
    """The cache key of the landmarks transferred to scan ``s`` under the stage key ``ckey``."""
    return hash_json({**ckey, "src": source_key(s.source)})


def _save_transfer(paths, s: Scan, key: str, tr) -> None:
    """Cache one scan's transferred landmarks (and map) under ``key``."""
    f = paths.transferred_landmarks(s.name)
    f.parent.mkdir(parents=True, exist_ok=True)
    save_npy(f, tr.landmarks)
    if tr.C_rs is not None:
        save_npy(paths.transfer_map(s.name), tr.C_rs)
    else:
        paths.transfer_map(s.name).unlink(missing_ok=True)
    save_text(paths.transfer_key(s.name), key)


# --------------------------------------------------------------------------------------
# stage 2: alignment (TPS + groupwise flow) of the whole group
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Alignment:
    """The aligned group: its scans, which have hand-placed landmarks, the reference landmark
    pixels ``(L, 2)``, the group key naming the cached maps, the flow history and whether
    the groupwise flow ran (it does where the scans' skin detail agrees)."""

    scans: list
    trusted: np.ndarray
    ref_lm: np.ndarray
    group: str
    history: list
    flowed: bool = False

    @property
    def names(self) -> list[str]:
        return [u.scan.name for u in self.scans]


class _ScanFault(Exception):
    """A scan of the group could not be aligned (``index`` into the group)."""

    def __init__(self, index: int, error: BaseException):
        super().__init__(str(error))
        self.index = index
        self.error = error


def align_stage(ctx: StageContext, unwrapped: list, transferred: dict) -> Alignment:
    """Align the group (``unwrapped``: :class:`mmbuild.build.unwrapping.Unwrapped`) into
    ``cache/<name>/map-<group>.npy`` (reused when all exist); a scan whose alignment fails is
    recorded and the group is aligned again without it."""
    group = list(unwrapped)
    while True:
        trusted = np.array([u.scan.name not in transferred for u in group])
        lm_px = np.stack([u.landmark_px for u in group])
        # the reference layout comes from hand-placed landmarks when there are any
        ref_lm = reference_landmarks(lm_px[trusted] if trusted.any() else lm_px)
        key = hash_json({"keys": [u.key for u in group], "cfg": ctx.cfg.align_key()})
        history = []
        info = ctx.paths.alignment_info(key)
        try:
            if not (info.exists() and all(ctx.paths.alignment_map(u.scan.name, key).exists() for u in group)):
                history, flowed = _align_group(ctx, group, trusted, lm_px, ref_lm, key, transferred)
                save_json(info, {"flow": bool(flowed)})
            flowed = bool(json.loads(info.read_text()).get("flow", False))
            return Alignment(group, trusted, ref_lm, key, history, flowed)
        except _ScanFault as fault:
            ctx.faults.record(group[fault.index].scan, "align", fault.error)
            del group[fault.index]
            ctx.faults.need_two(len(group), "aligned")


def _align_group(ctx: StageContext, group, trusted, lm_px, ref_lm, key: str, transferred) -> list:
    """TPS + groupwise flow of the whole group; returns the flow history and whether the
    flow ran.

    Raises
    ------
    _ScanFault
        A scan's landmark TPS failed.
    """
    cfg, paths, size = ctx.cfg, ctx.paths, ctx.size
    names = [u.scan.name for u in group]
    n = len(group)
    extra = {}
    if cfg.align.feature_matches and trusted.any() and not trusted.all():  # with maps (BuildConfig checks)
        extra = _feature_control_points(ctx, group, trusted, lm_px, ref_lm, transferred)
    work = {j: paths.work_map(names[j]) for j in range(n)}
    # each round of the flow reads every scan twice: its flow image is made from the UV
    # images it needs once and kept beside them until the alignment is done
    feature = {j: paths.scan(names[j]) / "flow-feature.npz" for j in range(n)}
    for f in feature.values():  # never one left by an interrupted alignment
        f.unlink(missing_ok=True)

    def load(j):
        if not feature[j].exists():
            im = load_uv_parts(paths.uv_images(names[j]),
                               ("texture", "mask", "extras") + (("normal",) if "normals" in cfg.flow.channels else ()))
            f = flow_feature(im["texture"], im.get("normal"), channels=cfg.flow.channels,
                             curvature=im["extras"].get("_mean_curvature"))
            save_npz(feature[j], {"feature": f, "mask": im["mask"]})
            return f, im["mask"]
        with np.load(feature[j], allow_pickle=False) as z:
            return z["feature"], z["mask"]

    fl, al = cfg.flow, cfg.align
    flow_kwargs = {"method": fl.method, "preset": fl.preset, "max_flow_px": fl.max * cfg.uv.size * fl.scale,
                   "smooth": fl.smooth * cfg.uv.size * fl.scale}
    target = trusted if fl.target == "landmarked" and trusted.any() else None
    ppm = pixels_per_mm(ctx.layout, size)
    flow_px = al.landmark_flow_error * ppm
    noise = None
    if al.landmark_noise == "auto" and trusted.sum() >= 3:
        noise = estimate_landmark_noise(ref_lm, lm_px[trusted], floor_px=al.landmark_noise_floor * ppm,
                                        flow_px=flow_px)
        log.info("landmark noise %.2f mm per axis: TPS smoothing %.3g px², anchor strength %.2f",
                 noise.sigma_px / ppm, noise.tps_regularisation, noise.anchor_strength)

    near = []

    def near_landmarks():
        from scipy.spatial import cKDTree

        # brows, lash lines and lips near the landmarks are shared by everyone and left out
        if not near:
            yy, xx = np.mgrid[: size[0], : size[1]]
            d = cKDTree(ref_lm).query(np.stack([xx.ravel(), yy.ravel()], 1), distance_upper_bound=8.0 * ppm)[0]
            near.append(np.isfinite(d).reshape(size))
        return near[0]

    def skin_gate():
        # skin detail of one person agrees, of different people not (about 0)
        sel = np.unique(np.linspace(0, n - 1, min(n, 12)).round().astype(int))  # bounded memory
        agree = texture_agreement(len(sel), lambda k: _texture_and_mask(paths, names[sel[k]]),
                                  lambda k: np.load(work[sel[k]], allow_pickle=False), sigma=0.5 * ppm,
                                  exclude=near_landmarks())
        med = float(np.nanmedian(agree)) if np.isfinite(agree).any() else 0.0
        log.info("skin-detail agreement between the scans %.2f (flow from %.2f)", med, fl.skin_threshold)
        return med >= fl.skin_threshold

    def same_skin():
        agree = pairwise_texture_agreement(n, lambda j: _texture_and_mask(paths, names[j]),
                                           lambda j: np.load(work[j], allow_pickle=False), sigma=0.5 * ppm,
                                           exclude=near_landmarks())
        groups = same_skin_groups(agree, fl.same_skin_threshold)
        log.info("%d group(s) of scans share a skin (pairwise skin-detail agreement >= %.2f): %s", len(groups),
                 fl.same_skin_threshold, "; ".join(", ".join(names[j] for j in g) for g in groups) or "none")
        return groups

    gate = skin_gate if fl.skin_check and "texture" in fl.channels and n >= 2 else None
    try:
        ares = align_scans(lm_px, ref_lm, size, load, lambda j: np.load(work[j], allow_pickle=False),
                           lambda j, m: save_npy(work[j], m), trusted=trusted, noise=noise, flow_px=flow_px,
                           consensus_passes=al.consensus_passes, passes=al.passes,
                           tps_regularisation=al.tps_regularisation, tps_stride=al.tps_stride, extra=extra,
                           flow=fl.enabled, flow_rounds=fl.rounds, flow_scale=fl.scale,
                           flow_kwargs=flow_kwargs, anchor=fl.anchor, target_scans=target,
                           target_rounds=fl.target_rounds, flow_gate=gate,
                           same_skin=same_skin if gate is not None and fl.same_skin else None,
                           same_skin_rounds=fl.same_skin_rounds,
                           local_radius=al.local_radius * ppm if al.local_radius > 0 else None,
                           split_half=fl.split_half, engine=ctx.engine)
    except TPSFailure as exc:
        raise _ScanFault(exc.index, InputError(group[exc.index].scan.label,
                                               f"its landmark thin-plate spline failed ({exc.error})")) from None
    finally:
        for f in feature.values():
            f.unlink(missing_ok=True)
    for j in range(n):
        for old in paths.scan(names[j]).glob("map-*.npy"):
            if old != work[j]:
                old.unlink()
        os.replace(work[j], paths.alignment_map(names[j], key))
    return ares.history, ares.flowed


def _texture_and_mask(paths: BuildLayout, name: str):
    p = load_uv_parts(paths.uv_images(name), ("texture", "mask"))
    return p["texture"], p["mask"]


def _feature_control_points(ctx: StageContext, group, trusted, lm_px, ref_lm, transferred) -> dict:
    """SIFT matches of each functional-map-landmarked scan with the landmarked reference scan
    as TPS control points (see ``AlignOptions.feature_matches``).

    Returns
    -------
    dict[int, (scan (q, 2), ref (q, 2))]
        Keyed by position in ``group``.
    """
    from mmbuild.align.groupwise import feature_control_points
    from mmbuild.correspond.matches import reliable_matches, three_cycle_filter
    from mmbuild.correspond.transfer import lifted_evecs
    from mmbuild.uv.rasterise import UVRasteriser

    cfg, paths = ctx.cfg, ctx.paths
    names = [u.scan.name for u in group]
    r = int(np.flatnonzero(trusted)[0])
    free = [j for j in range(len(group)) if not trusted[j]]
    rast = ctx.rasteriser or UVRasteriser()

    def scan(j):
        mesh = landmarked_scan(group[j].scan, cfg, transferred.get(names[j]))
        images = unwrap_scan(mesh.replace(name=names[j]), projection=cfg.uv.projection, size=ctx.size,
                             layout=ctx.layout, rasteriser=rast)
        return mesh.replace(name=names[j]), images, lifted_evecs(mesh, cache_dir=paths.eigenbasis)

    def c_rs(j):
        return np.load(paths.transfer_map(names[j]), allow_pickle=False)

    result, to_ref = {}, {}
    try:
        try:
            ref = scan(r)
        except (MmbuildError, ValueError, OSError) as exc:
            log.warning("reference %s cannot be loaded for feature matches (%s); landmarks only", names[r], exc)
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

        for pos, j in enumerate(ctx.bar(free, desc="feature matches")):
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
                log.info("%s: %d feature matches with %s (3-cycle checked) -> %d control points", names[j],
                         len(m_sr), names[r], len(pts[0]))
                if len(pts[0]) >= 3:
                    result[j] = pts
            except SCAN_FAULTS as exc:
                log.warning("%s: no feature matches (%s); landmarks only", names[j], exc)
    finally:
        if ctx.rasteriser is None:
            rast.release()
    return result


# --------------------------------------------------------------------------------------
# stage 3: template over the reference face region
# --------------------------------------------------------------------------------------

def template_stage(ctx: StageContext, alignment: Alignment) -> Template:
    """The template: a regular grid over the region enough aligned scans cover (or the
    user's template mesh moved onto the reference landmarks)."""
    cfg, size = ctx.cfg, ctx.size
    end_on = cfg.template.region != "face" and cfg.uv.projection in ("cylindrical", "capsule")
    coverage, axial = ctx.engine.total(partial(_coverage_part, ctx.task, alignment.group, end_on), alignment.names,
                                       desc="template")
    covered = coverage >= cfg.template.coverage * len(alignment.scans)
    # beyond the landmarks, where the cylinder sees the surface end-on (under the chin, the
    # top of the head) a UV pixel spans millimetres of surface and nothing anchors the map
    facing = axial / np.maximum(coverage, 1) <= cfg.template.end_on if end_on else None
    jaw_mm = None
    if cfg.template.region == "all" and cfg.template.below_jaw < 1000 and not cfg.template.mesh:
        # the group's mean shape from a few scans (its jaw distances need millimetres, not more)
        xyz, n = ctx.engine.total(partial(_shape_part, ctx.task, alignment.group), alignment.names[:_SHAPE_SCANS],
                                  desc="template: mean shape")
        jaw_mm = jaw_distance(xyz / np.maximum(n, 1)[..., None], n > 0, alignment.ref_lm)
    region = face_region(covered, alignment.ref_lm, cfg.template.region, facing=facing, jaw_mm=jaw_mm,
                         below_jaw=cfg.template.below_jaw)
    if cfg.template.mesh:
        return template_from_mesh(cfg.template.mesh, ctx.layout, alignment.ref_lm, size)
    return grid_template(region, spacing=cfg.template.spacing, landmarks=alignment.ref_lm)


#: scans whose warped shapes make the mean shape the template's jaw distances are measured on
_SHAPE_SCANS = 8


def _coverage_part(ctx: TaskContext, group: str, end_on: bool, name: str):
    """One scan's part of the template coverage: its warped mask ``(H, W)`` and, with
    ``end_on``, how much its warped normals face along the projection's ``v`` direction (the
    cylinder's axis; the capsule's meridians below its pivot), else 0."""
    m = np.load(ctx.paths.alignment_map(name, group), allow_pickle=False)
    im = load_uv_parts(ctx.paths.uv_images(name), ("mask", "normal") if end_on else ("mask",))
    wm = warp_mask(im["mask"], m)
    axial = 0.0
    if end_on:
        # at each of the scan's own pixels (the direction depends on the pixel alone), then warped
        nrm, mer = im["normal"], _meridian_image(ctx.layout, ctx.size)
        along = np.abs(nrm[..., 0] * mer[..., 0] + nrm[..., 1] * mer[..., 1] + nrm[..., 2] * mer[..., 2])
        axial = np.where(wm, np.nan_to_num(warp_image(along, m, mask=im["mask"])), 0.0)
    return wm.astype(np.float64), axial


@functools.lru_cache(maxsize=4)
def _meridian_image(layout, size) -> np.ndarray:
    """:meth:`UVLayout.meridian_at_pixels` at every pixel of a UV image ``(H, W, 3)`` float32
    (read-only; computed once per layout)."""
    yy, xx = np.mgrid[: size[0], : size[1]].astype(np.float64)
    out = layout.meridian_at_pixels(np.stack([xx, yy], -1), size).astype(np.float32)
    out.setflags(write=False)
    return out


def _shape_part(ctx: TaskContext, group: str, name: str):
    """One scan's part of the group's mean shape: its warped placed surface points
    ``(H, W, 3)`` (0 where it has none) and its warped mask ``(H, W)``."""
    m = np.load(ctx.paths.alignment_map(name, group), allow_pickle=False)
    im = load_uv_parts(ctx.paths.uv_images(name), ("mask", "shape"))
    wm = warp_mask(im["mask"], m)
    xyz = np.nan_to_num(keep_where(warp_image(im["shape"], m, mask=im["mask"]), wm, 0.0), copy=False)
    return xyz.astype(np.float64), wm.astype(np.float64)


# --------------------------------------------------------------------------------------
# stage 3b: groupwise sliding of the maps along the surfaces
# --------------------------------------------------------------------------------------

def slide_stage(ctx: StageContext, alignment: Alignment, template: Template) -> Alignment:
    """Slide every aligned map along its scan's surface towards the group's model
    (``[slide]``, :func:`mmbuild.model.sliding.slide_step`); the slid maps are cached
    under a group key of their own. With ``slide.rounds = 0`` the alignment is returned
    unchanged."""
    from scipy.spatial import cKDTree

    from mmbuild.align.groupwise import pixels_per_mm
    from mmbuild.align.warps import coarse_axis
    from mmbuild.model.sliding import slide_step

    cfg, paths, size = ctx.cfg, ctx.paths, ctx.size
    sl = cfg.slide
    if sl.rounds == 0 or len(alignment.scans) < 2 or alignment.flowed:
        # where the flow ran (one person's scans) it already decided the whole map
        return alignment
    d = cfg.to_dict()
    key = hash_json({"group": alignment.group, "slide": d["slide"], "template": d["template"]})
    names = alignment.names
    if all(paths.alignment_map(nm, key).exists() for nm in names):
        return dataclasses.replace(alignment, group=key)
    ppm = pixels_per_mm(ctx.layout, size)
    stride = max(1, int(round(sl.spacing * ppm)))
    ys, xs = coarse_axis(size[0], stride), coarse_axis(size[1], stride)
    grid = np.stack(np.meshgrid(xs, ys), -1)  # (h, w, 2) reference pixels
    h, w = grid.shape[:2]
    near = cKDTree(template.pixels).query(grid.reshape(-1, 2))[0]
    region = (near <= max(cfg.template.spacing, stride)).reshape(h, w)
    n = len(names)
    d_mm = cKDTree(alignment.ref_lm).query(grid.reshape(-1, 2))[0].reshape(h, w) / ppm
    prior_px = (sl.prior + sl.prior_growth * d_mm) * ppm / stride
    trusted = alignment.trusted if alignment.trusted.any() else np.ones(n, bool)
    calibrate = trusted[:, None, None] & (d_mm < 3.0)[None]
    shift = np.zeros((n, h, w, 2))  # grid pixels moved from the aligned maps' sample points
    for nm in names:  # never one left by an interrupted slide
        _slide_surface_file(ctx.task, nm).unlink(missing_ok=True)
    sample = partial(_slide_sample, ctx.task, alignment.group)
    for r in range(sl.rounds):
        where = grid[None] + shift * stride
        out = ctx.engine.map(sample, list(zip(names, where)), desc=f"slide {r + 1}/{sl.rounds}")
        step = slide_step(np.stack([o[0] for o in out]), np.stack([o[1] for o in out]), region,
                          n_components=sl.components, sigma_px=sl.window * ppm / stride, max_step_mm=sl.step,
                          current=shift, prior_px=prior_px, calibrate=calibrate,
                          mode="rigid" if cfg.model.gpa == "rigid" else "similarity")
        shift = shift + step.displacement
        log.info("slide %d/%d: %.3f mm from the group's model, %.3f mm of it along the surfaces (%.3f mm at the "
                 "landmarks)", r + 1, sl.rounds, step.residual_mm, step.tangential_mm, step.noise_mm)
    ctx.engine.map(partial(_slide_write, ctx.task, alignment.group, key, stride), list(zip(names, shift * stride)),
                   desc="slide maps")
    return dataclasses.replace(alignment, group=key)


def _slide_sample(ctx: TaskContext, group: str, item):
    """A scan's registered surface ``(h, w, 3)`` and its validity at reference pixels ``where``."""
    name, where = item
    m = np.load(ctx.paths.alignment_map(name, group), allow_pickle=False)
    cached = _slide_surface_file(ctx, name)
    if cached.exists():
        with np.load(cached, allow_pickle=False) as z:
            shape, mask = z["shape"], z["mask"]
    else:  # the EXR files once; plain arrays for the later rounds (removed by _slide_write)
        im = load_uv_parts(ctx.paths.uv_images(name), ("shape", "mask"))
        shape, mask = im["shape"], im["mask"]
        save_npz(cached, {"shape": shape, "mask": mask})
    src, ok = bilinear(m, where.reshape(-1, 2), mask=np.isfinite(m).all(2))
    pts, valid = bilinear(shape, src, mask=mask)
    valid &= ok
    return np.nan_to_num(pts).reshape(where.shape[:2] + (3,)), valid.reshape(where.shape[:2])


def _slide_surface_file(ctx: TaskContext, name: str):
    return ctx.paths.scan(name) / "slide-surface.npz"


def _slide_write(ctx: TaskContext, group: str, key: str, stride: int, item) -> None:
    """A scan's map composed with its slide ``(h, w, 2)`` (reference pixels, on the coarse grid)."""
    import cv2

    from mmbuild.align.warps import identity_map, upsample_coarse

    name, shift = item
    m = np.load(ctx.paths.alignment_map(name, group), allow_pickle=False)
    at = identity_map(m.shape) + upsample_coarse(shift, m.shape, stride)
    new = cv2.remap(np.ascontiguousarray(m, np.float32), at[..., 0], at[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    for old in ctx.paths.scan(name).glob("map-*.npy"):
        if old.name not in (f"map-{group}.npy", f"map-{key}.npy", "map-work.npy"):
            old.unlink()
    save_npy(ctx.paths.alignment_map(name, key), new)
    _slide_surface_file(ctx, name).unlink(missing_ok=True)


# --------------------------------------------------------------------------------------
# stage 4: resampling onto the template
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Resampled:
    """The registered group on the template: ``shapes``/``colors`` ``(N, n, 3)`` in each scan's
    placed frame (NaN = missing), ``present`` ``(N, n)``, ``extras`` ``{name: (N, n)}``, the
    placements and the template vertex ids ``(n,)`` of the original template."""

    names: list
    placements: list
    shapes: np.ndarray
    colors: np.ndarray
    present: np.ndarray
    extras: dict
    template: Template
    template_ids: np.ndarray


def resample_one(ctx: TaskContext, group: str, template: Template, extra_names, u):
    """One scan's aligned UV images (``u``, an :class:`mmbuild.build.unwrapping.Unwrapped`; its
    map of the aligned group ``group``) sampled at the template vertices.

    Returns
    -------
    values : dict[str, (n, c) float64]
        ``"shape"``, ``"texture"`` and the extra attributes.
    present : (n,) bool
    placement : mmbuild.uv.placement.Placement
    """
    im = load_uv_parts(ctx.paths.uv_images(u.scan.name),
                       ("shape", "texture", "mask", "placement") + (("extras",) if extra_names else ()))
    imgs = {"shape": im["shape"], "texture": im["texture"][:, :, :3]}
    for k in extra_names:
        imgs[k] = im["extras"][k]
    m = np.load(ctx.paths.alignment_map(u.scan.name, group), allow_pickle=False)
    vals, pres, _ = resample(m, template, imgs, mask=im["mask"])
    if pres.mean() < _MIN_TEMPLATE_SHARE:
        raise InputError(u.scan.label, f"covers only {100 * pres.mean():.1f}% of the template (the other scans: "
                                       f"{100 * ctx.cfg.template.coverage:.0f}% or more of it); wrong landmarks "
                                       f"or units?")
    return vals, pres, im["placement"]


def resample_stage(ctx: StageContext, alignment: Alignment, template: Template) -> Resampled:
    """:func:`resample_one` for every aligned scan (a task per scan); a scan that fails is
    recorded and dropped."""
    group = alignment.scans
    n, nv = len(group), template.n_vertices
    shapes = np.full((n, nv, 3), np.nan)
    colors = np.full((n, nv, 3), np.nan)
    present = np.zeros((n, nv), bool)
    extra_names = sorted(group[0].scan.attributes.keys()) if group[0].scan.attributes is not None else []
    extras = {k: np.full((n, nv), np.nan) for k in extra_names}
    placements, ok = [], np.ones(n, bool)
    outcomes = ctx.engine.try_map(partial(resample_one, ctx.task, alignment.group, template, extra_names), group,
                                  desc="resample")
    for j, out in enumerate(outcomes):
        if not out.ok:
            ctx.faults.record(group[j].scan, "resample", out.error)
            ok[j] = False
            continue
        vals, pres, placement = out.value
        shapes[j], colors[j], present[j] = vals["shape"], vals["texture"], pres
        for k in extra_names:
            extras[k][j] = vals[k][:, 0] if vals[k].ndim == 2 else vals[k]
        placements.append(placement)
    ctx.faults.need_two(int(ok.sum()), "resampled")
    return Resampled([u.scan.name for u, k in zip(group, ok) if k], placements, shapes[ok], colors[ok],
                     present[ok], {k: v[ok] for k, v in extras.items()}, template,
                     np.arange(template.n_vertices))


# --------------------------------------------------------------------------------------
# stage 5: model and export
# --------------------------------------------------------------------------------------

def scan_subjects(names: list, scans: list[Scan]) -> list[tuple[str, str]]:
    """``(subject, expression)`` of each named scan from the ``subject`` and ``expression``
    columns of ``scans.csv`` (empty strings where a scan has none; the expression lower-case)."""
    by_name = {s.name: s for s in scans}
    info = []
    for name in names:
        src = by_name[name].source if name in by_name else None
        extra = getattr(src, "extra", None) or {}
        info.append(((extra.get("subject") or "").strip(), (extra.get("expression") or "").strip().lower()))
    return info


def subjects_and_expressions(names: list, scans: list[Scan]):
    """Which registered scans are neutral, and each expression scan's neutral, from the
    ``subject`` and ``expression`` columns of ``scans.csv`` (``neutral`` marks a subject's
    neutral scan).

    Returns
    -------
    identity : (N,) bool
        The scans the identity model is built from (every scan without subject columns).
    neutral_of : (N,) int64
        The index of each expression scan's neutral scan, -1 for the others.
    """
    info = scan_subjects(names, scans)
    n = len(names)
    if not any(subj for subj, _ in info):
        return np.ones(n, bool), np.full(n, -1, np.int64)
    neutral = {}
    for i, (subj, expr) in enumerate(info):
        if subj and expr == "neutral":
            if subj in neutral:
                log.warning("subject %s has more than one neutral scan; using %s", subj, names[neutral[subj]])
            else:
                neutral[subj] = i
    identity = np.array([expr == "neutral" or not subj for subj, expr in info])
    neutral_of = np.array([neutral.get(subj, -1) if subj and expr != "neutral" else -1 for subj, expr in info],
                          np.int64)
    return identity, neutral_of


def model_stage(ctx: StageContext, res: Resampled, scans: list[Scan] = ()):
    """Drop template vertices no scan sees, then Procrustes + PCA; with subjects and
    expressions in ``scans.csv``, the identity model from the neutral scans and an expression
    model from the expression scans' offsets to their subject's neutral.

    Returns
    -------
    model : mmbuild.model.model.Model
    res : Resampled
        The registered group on the kept template vertices.
    """
    from mmbuild.model.model import add_expression_model, build_model

    cfg = ctx.cfg
    identity, neutral_of = (subjects_and_expressions(res.names, list(scans)) if scans
                            else (np.ones(len(res.names), bool), np.full(len(res.names), -1, np.int64)))
    if identity.sum() < 2:
        log.warning("only %d neutral scan(s): the identity model is built from every scan", int(identity.sum()))
        identity = np.ones(len(res.names), bool)
    keep = res.present[identity].any(axis=0)  # template vertices seen by no scan cannot be modelled
    if not keep.all():
        log.warning("dropping %d template vertices missing in every scan", int((~keep).sum()))
        if cfg.template.mesh:
            log.warning("the user template loses %d vertices no scan covers; template.npz "
                        "'source_index' maps the model's vertices to the template's", int((~keep).sum()))
        template, idx = res.template.subset(keep)
        res = Resampled(res.names, res.placements, res.shapes[:, idx], res.colors[:, idx], res.present[:, idx],
                        {k: v[:, idx] for k, v in res.extras.items()}, template, res.template_ids[idx])
    ids = np.flatnonzero(identity)
    solver = None
    big = len(ids) * res.shapes.shape[1] * 3 * 8 > _STREAMED_BYTES
    if cfg.model.pca == "streamed" or (cfg.model.pca == "auto" and not ctx.in_process and big):
        from mmbuild.model.streamed import StreamedSolver

        solver = StreamedSolver(ctx.paths.cache / "pca", engine=ctx.engine)
        log.info("PCA over blocks of scans on disk (%s)", solver.folder)
    model = build_model(res.shapes[ids], res.colors[ids], res.template.faces, mask=res.present[ids],
                        gpa=cfg.model.gpa, variance_fraction=cfg.model.variance_fraction,
                        n_components=cfg.model.n_components, landmark_indices=res.template.landmark_indices,
                        solver=solver)
    if (neutral_of >= 0).any():
        model = add_expression_model(model, res.shapes, neutral_of, mask=res.present,
                                     variance_fraction=cfg.model.variance_fraction)
    return model, res


def export_stage(ctx: StageContext, model, res: Resampled, scans: list[Scan] = ()) -> None:
    """Write the model files, the registered scans (with their ``scans.csv`` subjects and
    expressions) and the template (see :mod:`mmbuild.build.cache` for the layout)."""
    from mmbuild.io import save_mesh_ply
    from mmbuild.model.export import save_component_meshes, save_model_npz, save_statismo

    paths, template = ctx.paths, res.template
    save_statismo(paths.model_h5, model, metadata={"builder": "mmbuild", "config": json.dumps(ctx.cfg.to_dict()),
                                                   "scans": json.dumps(res.names)})
    save_model_npz(paths.model_npz, model)
    save_component_meshes(paths.component_meshes, model)
    corr = paths.correspondence
    corr.mkdir(exist_ok=True)
    for j, name in enumerate(res.names):
        v = res.shapes[j].copy()
        miss = ~res.present[j]
        if miss.any():
            v[miss] = _complete(model, res.shapes[j], res.present[j])[miss]
        save_mesh_ply(corr / f"{name}.ply", res.placements[j].invert(v), template.faces,
                      colors=np.nan_to_num(np.where(miss[:, None], model.mean_color, res.colors[j])))
    reg = {"names": np.array(res.names),
           "shapes_scan_frame": np.stack([res.placements[j].invert(res.shapes[j]) for j in range(len(res.names))]),
           "colors": res.colors, "present": res.present, "faces": template.faces}
    info = scan_subjects(res.names, list(scans))
    reg["subjects"] = np.array([subj for subj, _ in info], dtype=str)
    reg["expressions"] = np.array([expr for _, expr in info], dtype=str)
    save_npz(corr / "registered.npz", reg)
    save_npz(paths.template_file, {"pixels": template.pixels, "faces": template.faces,
                                   "source_index": res.template_ids,
                                   "landmark_indices": template.landmark_indices
                                   if template.landmark_indices is not None else np.zeros(0, np.int64),
                                   "size": np.array(template.size),
                                   "layout": np.array(json.dumps(ctx.layout.to_dict()))})


def _complete(model, shape: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Fill missing vertices with the model's reconstruction (placed frame)."""
    # the pose / shape alternation to 1e-6 of the face's size (20 rounds at most; the
    # default 1e-12 takes up to 100): far below a vertex's noise
    proj = model.project(np.nan_to_num(shape), mask=present, align=True, tol=1e-6, max_iter=20)
    rec = model.instance(proj.alpha)[0]
    return proj.to_model.inverse().apply(rec)
