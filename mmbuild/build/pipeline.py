"""The whole build: scans -> UV images -> aligned maps -> registered meshes -> model -> files.

:func:`build` runs the stages of :mod:`mmbuild.build.stages` in order with a per-scan cache
in ``OUT/cache`` (a re-run redoes only what changed; the layout is in
:mod:`mmbuild.build.cache`), records scans that fail in ``OUT/failed.json`` and skips them,
and streams scans through the alignment so only one scan's images are in memory at a time.
"""

from __future__ import annotations

import dataclasses
import logging
import resource
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmbuild.build.cache import BuildLayout, remove_stale_temporaries
from mmbuild.build.config import BuildConfig
from mmbuild.build.stages import (FaultLog, StageContext, align_stage, correspond_stage, export_stage, model_stage,
                                  resample_stage, resolve_scans, slide_stage, template_stage)
from mmbuild.build.unwrapping import unwrap_stage
from mmbuild.errors import MmbuildError
from mmbuild.io import save_json, save_text
from mmbuild.mesh import TexturedMesh
from mmbuild.progress import progress as progress_bars
from mmbuild.uv.layout import UVLayout, auto_layout
from mmbuild.uv.placement import place
from mmbuild.uv.resample import Template

__all__ = ["BuildResult", "reference_layout", "build"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class BuildResult:
    """What :func:`build` made.

    Attributes
    ----------
    model : mmbuild.model.model.Model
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
        :class:`mmbuild.align.groupwise.FlowRound` per round.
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


def resolve_projection(projection: str, *, all_landmarked: bool) -> str:
    """The projection a build unwraps with: ``"auto"`` is the capsule when every scan has its
    own landmarks, else the cylinder (see ``UVOptions.projection``); others stay."""
    if projection != "auto":
        return projection
    return "capsule" if all_landmarked else "cylindrical"


def reference_layout(projection: str) -> UVLayout:
    """The UV layout shared by every scan of a build: framed on the canonical 68 landmarks
    placed as a scan would be (see :func:`mmbuild.uv.layout.auto_layout`); ``"auto"`` gives
    the capsule's (the projection of a build whose scans all have landmarks)."""
    projection = resolve_projection(projection, all_landmarked=True)
    from mmbuild.landmarks import canonical_68

    lm = canonical_68()
    dummy = TexturedMesh(lm, np.array([[0, 1, 2]], dtype=np.int64), landmarks=lm)
    placed = place(dummy, projection=projection).apply(lm)
    return auto_layout(placed, projection, landmarks=placed, margin=0.2, forehead=0.5)


def _report(out: Path, rasteriser) -> None:
    """The build's report (``OUT/report/index.html``); a report that cannot be written is logged,
    the model is not lost for it."""
    from mmbuild.report import write_report

    try:
        write_report(out, rasteriser=rasteriser)
    except (MmbuildError, OSError, ValueError) as exc:
        log.error("the report could not be written: %s", exc)


@contextmanager
def _stage(name: str, timings: dict):
    """Log the start of a stage (``stage NAME``, which tests watch for) and time it."""
    log.info("stage %s", name)
    t0 = time.perf_counter()
    yield
    timings[name] = time.perf_counter() - t0


def build(scans, out, config: BuildConfig | None = None, *, attributes=None, progress: bool = False,
          rasteriser=None, engine=None) -> BuildResult:
    """Build a morphable model from textured scans (landmarked, or given landmarks by
    functional maps).

    Parameters
    ----------
    scans : list of path-like, ScanSource or TexturedMesh
        Mesh files (landmarks found by the sidecar convention of
        :func:`mmbuild.io.find_landmarks`), sources from :func:`mmbuild.io.scans.discover_scans`,
        or meshes.
    out : path-like
        Output folder (layout in :mod:`mmbuild.build.cache`); created if missing.
    config : BuildConfig, optional
    attributes : list of dict[str, (n_i,) array], optional
        Per-scan vertex attributes to carry through the registration (e.g. ground-truth
        coordinates of synthetic scans); one dict per scan.
    progress : bool
        Show a progress bar per stage.
    rasteriser : mmbuild.uv.rasterise.UVRasteriser, optional
        Used in this process (a cluster's workers make their own).
    engine : mmbuild.engine.LocalEngine or DaskEngine, optional
        Where the per-scan work runs (:func:`mmbuild.engine.start_engine`, which takes the
        progress bar for the tasks); default: here. On a cluster the workers must see the
        scans and ``out``.

    Returns
    -------
    BuildResult
    """
    cfg = config or BuildConfig()
    paths = BuildLayout(Path(out))
    scan_list = resolve_scans(scans, attributes)
    paths.cache.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(paths.out)
    save_text(paths.config_file, cfg.to_toml())
    bar = progress_bars(progress)
    ctx = StageContext(cfg=cfg, paths=paths, layout=reference_layout(cfg.uv.projection), faults=FaultLog(paths.out),
                       bar=bar, rasteriser=rasteriser, engine=engine)
    timings = {}
    with _stage("correspond", timings):
        transferred, skip = correspond_stage(ctx, scan_list)
    if cfg.uv.projection == "auto":
        cfg = cfg.replace({"uv.projection": resolve_projection("auto", all_landmarked=not transferred)})
        log.info("unwrap projection: %s (uv.projection = \"auto\": %s)", cfg.uv.projection,
                 "every scan has its own landmarks" if not transferred else "some scans' landmarks are transferred")
        ctx = dataclasses.replace(ctx, cfg=cfg, layout=reference_layout(cfg.uv.projection))
    with _stage("unwrap", timings):
        unwrapped = unwrap_stage(ctx, scan_list, transferred, skip)
    with _stage("align", timings):
        alignment = align_stage(ctx, unwrapped, transferred)
    with _stage("template", timings):
        template = template_stage(ctx, alignment)
    with _stage("slide", timings):
        alignment = slide_stage(ctx, alignment, template)
    save_json(paths.cache / "alignment.json", {"group": alignment.group})  # the maps resampled through
    with _stage("resample", timings):
        registered = resample_stage(ctx, alignment, template)
    with _stage("model", timings):
        model, registered = model_stage(ctx, registered, scan_list)
    with _stage("export", timings):
        export_stage(ctx, model, registered, scan_list)
    ctx.faults.write()
    save_json(paths.out / "timings.json", timings)
    with _stage("report", timings):
        _report(paths.out, rasteriser)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    log.info("built a model from %d scans (%d failed): %s", len(registered.names), len(ctx.faults.records),
             ", ".join(f"{k} {v:.1f}s" for k, v in timings.items()))
    return BuildResult(model=model, names=registered.names, shapes=registered.shapes, colors=registered.colors,
                       present=registered.present, template=registered.template, extras=registered.extras,
                       failed=ctx.faults.records, timings=timings, flow_history=alignment.history,
                       peak_memory_mb=peak, recomputed=[u.scan.name for u in unwrapped if u.recomputed])
