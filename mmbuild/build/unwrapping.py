"""Stage 1 of a build: every scan placed, unwrapped and rasterised into its cache folder.

In this process the work of neighbouring scans overlaps: the next scan is loaded (file
reading, checks, curvature) and the previous one's images are written (EXR compression) on
two threads while this one is rasterised, on this thread, which holds the GL context. On a
cluster each task does one scan from start to end (each worker process keeps a rasteriser).
"""

from __future__ import annotations

import hashlib
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial

import numpy as np

from mmbuild.align.groupwise import landmark_pixels
from mmbuild.build.cache import hash_json, source_key
from mmbuild.build.stages import Scan, StageContext, TaskContext, landmarked_scan
from mmbuild.engine import Outcome
from mmbuild.errors import SCAN_FAULTS, InputError
from mmbuild.io import save_npy, save_text
from mmbuild.uv.scan import save_uv_images, unwrap_scan

__all__ = ["Unwrapped", "unwrap_one", "unwrap_stage"]

#: EXR compression of the cached UV images: ZIP at its fastest level (the same files within 2 %,
#: 0.8x the write and read time of the default level)
_CACHE_EXR = {"zip": "zip:1", "none": "none"}


@dataclass(frozen=True, eq=False)
class Unwrapped:
    """A scan's cached UV images: the cache key, its landmarks in reference pixels ``(L, 2)``,
    and whether this run (re)made them."""

    scan: Scan
    key: str
    landmark_px: np.ndarray
    recomputed: bool


def _cache_state(ctx: TaskContext, scan: Scan, transferred: np.ndarray | None) -> tuple[str, bool]:
    """The scan's unwrap cache key and whether its cache folder already holds it."""
    cfg, paths = ctx.cfg, ctx.paths
    key = hash_json({"src": source_key(scan.source), "cfg": cfg.unwrap_key(),
                     "lm": None if transferred is None else hashlib.sha256(transferred.tobytes()).hexdigest(),
                     "attrs": sorted((scan.attributes or {}).keys()),
                     "curv": "curvature" in cfg.flow.channels})
    key_file = paths.unwrap_key(scan.name)
    cached = (key_file.exists() and key_file.read_text() == key and paths.uv_images(scan.name).exists()
              and paths.landmark_pixels(scan.name).exists())
    return key, cached


def _load(ctx: TaskContext, scan: Scan, transferred: np.ndarray | None):
    """The checked mesh and its per-vertex attributes (no GL: any thread)."""
    mesh = landmarked_scan(scan, ctx.cfg, transferred)
    attrs = dict(scan.attributes or {})
    if "curvature" in ctx.cfg.flow.channels:
        from mmbuild.geometry.curvature import curvatures

        attrs["_mean_curvature"] = curvatures(mesh.vertices, mesh.faces).mean
    return mesh, attrs


def _render(ctx: TaskContext, mesh, attrs, rasteriser):
    """The scan's UV images (the thread of the rasteriser's context)."""
    images = unwrap_scan(mesh.replace(name="uv"), projection=ctx.cfg.uv.projection, size=ctx.size,
                         layout=ctx.layout, attributes=attrs, rasteriser=rasteriser())
    if images.texture is None:
        raise InputError(mesh.source, "has neither a texture nor vertex colours")
    return images


def _write(ctx: TaskContext, scan: Scan, key: str, mesh, images) -> None:
    """The scan's cache folder, its key file last (any thread)."""
    paths = ctx.paths
    folder = paths.scan(scan.name)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    save_uv_images(folder, images, compression=_CACHE_EXR[ctx.cfg.uv.cache_compression], preview=False)
    px = landmark_pixels(images.placement.apply(mesh.landmarks), ctx.layout, ctx.size)
    save_npy(paths.landmark_pixels(scan.name), px)
    save_text(paths.unwrap_key(scan.name), key)


def _unwrapped(ctx: TaskContext, scan: Scan, key: str, recomputed: bool) -> Unwrapped:
    px = np.load(ctx.paths.landmark_pixels(scan.name), allow_pickle=False)
    return Unwrapped(scan, key, px, recomputed)


def unwrap_one(ctx: TaskContext, scan: Scan, transferred: np.ndarray | None, rasteriser) -> Unwrapped:
    """Place, unwrap and rasterise one scan into its cache folder (skipped when the cache is
    valid). ``transferred``: its ``(L, 3)`` functional-map landmarks, or ``None``;
    ``rasteriser()`` returns the rasteriser to use."""
    key, cached = _cache_state(ctx, scan, transferred)
    if not cached:
        mesh, attrs = _load(ctx, scan, transferred)
        _write(ctx, scan, key, mesh, _render(ctx, mesh, attrs, rasteriser))
    return _unwrapped(ctx, scan, key, not cached)


def unwrap_stage(ctx: StageContext, scans: list[Scan], transferred: dict, skip: set) -> list[Unwrapped]:
    """:func:`unwrap_one` for every scan not in ``skip`` (a task per scan on a cluster;
    overlapped in this process, see the module docstring). In this process a rasteriser is
    made on first use when the context has none (a fully cached re-run needs none)."""
    from mmbuild.uv.rasterise import UVRasteriser

    made = []

    def rasteriser():
        if ctx.rasteriser is not None:
            return ctx.rasteriser
        if not made:
            made.append(UVRasteriser())
        return made[0]

    todo = [(s, transferred.get(s.name)) for s in scans if s.name not in skip]  # skipped: already recorded
    try:
        if ctx.in_process:
            outcomes = _overlapped(ctx, todo, rasteriser)
        else:
            outcomes = ctx.engine.try_map(partial(_unwrap_task, ctx.task, _process_rasteriser), todo, desc="unwrap")
    finally:
        for r in made:
            r.release()
    done = []
    for (s, _), out in zip(todo, outcomes):
        if out.ok:
            done.append(out.value)
        else:
            ctx.faults.record(s, "unwrap", out.error)
    ctx.faults.need_two(len(done), "unwrapped")
    return done


def _overlapped(ctx: StageContext, todo: list, rasteriser) -> list[Outcome]:
    """:func:`unwrap_one` of every item, scan ``k + 1`` loaded and scan ``k - 1`` written on
    threads while scan ``k`` is rasterised here (at most one scan waits in each)."""
    task = ctx.task
    out: list = [None] * len(todo)

    def load(k):
        s, tr = todo[k]
        key, cached = _cache_state(task, s, tr)
        return key, cached, None if cached else _load(task, s, tr)

    def settle(job):
        k, key, fut = job
        try:
            fut.result()
            out[k] = Outcome(_unwrapped(task, todo[k][0], key, True))
        except SCAN_FAULTS as exc:
            out[k] = Outcome(error=exc)

    with ThreadPoolExecutor(1, thread_name_prefix="mmbuild-load") as loader, \
            ThreadPoolExecutor(1, thread_name_prefix="mmbuild-write") as writer:
        nxt = loader.submit(load, 0) if todo else None
        writing = None
        for k in ctx.engine.bar(list(range(len(todo))), desc="unwrap"):
            fut, nxt = nxt, loader.submit(load, k + 1) if k + 1 < len(todo) else None
            s = todo[k][0]
            try:
                key, cached, loaded = fut.result()
                if cached:
                    out[k] = Outcome(_unwrapped(task, s, key, False))
                    continue
                images = _render(task, *loaded, rasteriser)
            except SCAN_FAULTS as exc:
                out[k] = Outcome(error=exc)
                continue
            if writing is not None:
                settle(writing)  # one scan's images in memory while the next is rendered
            writing = (k, key, writer.submit(_write, task, s, key, loaded[0], images))
        if writing is not None:
            settle(writing)
    return out


def _unwrap_task(ctx: TaskContext, rasteriser, item) -> Unwrapped:
    return unwrap_one(ctx, item[0], item[1], rasteriser)


_PROCESS_RASTERISER = []


def _process_rasteriser():
    """The rasteriser of this (worker) process, made on first use and released at exit."""
    if not _PROCESS_RASTERISER:
        import atexit

        from mmbuild.uv.rasterise import UVRasteriser

        r = UVRasteriser()
        atexit.register(r.release)
        _PROCESS_RASTERISER.append(r)
    return _PROCESS_RASTERISER[0]
