"""The build on 1 and 2 Dask workers, and what 10,000 scans would take.

    python examples/bench_dask.py [--scans 200] [--vertices 5000] [--size 256] [--workers 1 2]

Part 1 builds ``--scans`` small built-in synthetic scans in a fresh process per row (so the
peak memory of each is its own): in this process (``--workers 1``) and on a local cluster of
single-threaded worker processes, reporting wall time, the speed-up, and the peak memory of
the driver and of each worker.

Part 2 projects a 10,000-scan build at 1024²: the per-scan cost of an in-process build of
``--proj-scans`` 30k-vertex scans, the cache per scan (measured), and the PCA's time and
memory for N = 250 ... 1000 registered shapes of the real dimension (28,463 template
vertices), extrapolated to N = 10,000 by the Gram-matrix solver's O(N² D) time and O(N D)
memory.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def one_build(scans: str, out: str, size: int, workers: int) -> dict:
    """One build (run in a fresh process by :func:`main`)."""
    from mmbuild.build import BuildConfig, build
    from mmbuild.engine import start_engine
    from mmbuild.io.scans import discover_scans

    cfg = BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256})
    engine = start_engine(workers=workers)
    try:
        t = time.perf_counter()
        res = build(discover_scans(scans), out, cfg, engine=engine)
        wall = time.perf_counter() - t
        worker_mb = []
        if workers > 1:
            worker_mb = sorted(engine.client.run(_rss_mb).values())
    finally:
        engine.close()
    cache = sum(p.stat().st_size for p in Path(out, "cache").rglob("*") if p.is_file())
    return {"wall": wall, "driver_mb": _rss_mb(), "worker_mb": worker_mb, "n": len(res.names),
            "timings": res.timings, "cache_mb_per_scan": cache / 2 ** 20 / max(len(res.names), 1)}


def _run(args: list) -> dict:
    out = subprocess.run([sys.executable, __file__, "--_one", *map(str, args)], capture_output=True, text=True)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _pca_data(n_rows: int, dim: int):
    """Rank-60 data of the real dimension, a quarter of the scans with a hole of 10 % of it."""
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((60, dim))
    data = rng.standard_normal((n_rows, 60)) @ basis + 0.01 * rng.standard_normal((n_rows, dim))
    mask = np.ones(data.shape, bool)
    mask[::4, : dim // 10] = False
    return data, mask


def pca_cost(n_rows: int, dim: int) -> tuple[float, float]:
    """Seconds and peak extra MB of :func:`mmbuild.model.pca.pca` on ``(n_rows, dim)`` data
    with holes."""
    from mmbuild.model.pca import pca

    data, mask = _pca_data(n_rows, dim)
    before = _rss_mb()
    t = time.perf_counter()
    pca(data, mask=mask, variance_fraction=0.99)
    return time.perf_counter() - t, max(_rss_mb() - before, 0.0) + data.nbytes / 2 ** 20


def streamed_cost(n_rows: int, dim: int, rows_per_block: int = 50) -> tuple[float, float]:
    """Seconds of :func:`mmbuild.model.streamed.pca_streamed` (in process) on ``(n_rows, dim)``
    data with holes, and the memory bound of one of its tasks (two blocks + the subspace), MB."""
    from mmbuild.model.streamed import RowStore, pca_streamed

    data, mask = _pca_data(n_rows, dim)
    with tempfile.TemporaryDirectory() as tmp:
        store = RowStore.write(tmp, data, mask, rows_per_block=rows_per_block)
        del data
        t = time.perf_counter()
        res = pca_streamed(store, variance_fraction=0.99)
        sec = time.perf_counter() - t
    return sec, (2 * rows_per_block * dim + dim * res.n_components) * 8 / 2 ** 20


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=200)
    ap.add_argument("--vertices", type=int, default=5000)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--proj-scans", type=int, default=6)
    ap.add_argument("--pca-n", type=int, nargs="+", default=[250, 500, 1000])
    ap.add_argument("--skip-projection", action="store_true")
    ap.add_argument("--_one", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._one:
        scans, out, size, workers = args._one
        print(json.dumps(one_build(scans, out, int(size), int(workers))))
        return

    from mmbuild.datasets.folders import write_synthetic

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t = time.perf_counter()
        write_synthetic(tmp / "scans", n=args.scans, n_vertices=args.vertices, seed=0, quiet=True)
        print(f"{args.scans} synthetic scans of {args.vertices} vertices written in {time.perf_counter() - t:.0f} s; "
              f"UV images {args.size}²\n")
        rows = {w: _run([tmp / "scans", tmp / f"out{w}", args.size, w]) for w in args.workers}
        base = rows[args.workers[0]]["wall"]
        print("| workers | wall (s) | speed-up | s per scan | driver peak (MB) | worker peak (MB) |")
        print("|---|---|---|---|---|---|")
        for w, r in rows.items():
            wk = ", ".join(f"{m:.0f}" for m in r["worker_mb"]) or "–"
            print(f"| {w} | {r['wall']:.1f} | {base / r['wall']:.2f} | {r['wall'] / r['n']:.3f} | "
                  f"{r['driver_mb']:.0f} | {wk} |")
        if args.skip_projection:
            return
        # ---- projection for 10,000 scans at 1024² ------------------------------------
        write_synthetic(tmp / "big", n=args.proj_scans, n_vertices=30000, seed=1, quiet=True)
        big = _run([tmp / "big", tmp / "outbig", 1024, 1])
        per_scan = big["wall"] / big["n"]
        print(f"\nin-process build of {big['n']} 30k-vertex scans at 1024²: {per_scan:.2f} s per scan, "
              f"cache {big['cache_mb_per_scan']:.1f} MB per scan")
        dim = 3 * 28463
        costs = [(n, *pca_cost(n, dim)) for n in args.pca_n]
        streamed = [(n, *streamed_cost(n, dim)) for n in args.pca_n]
        print("\n| N (holes in 1/4 of the scans) | in-memory PCA s | in-memory PCA MB | streamed PCA s (1 process) | "
              "streamed: MB per task |")
        print("|---|---|---|---|---|")
        n0, t0, m0 = costs[-1]
        for (n, t, m), (_, ts, ms) in zip(costs, streamed):
            print(f"| {n} | {t:.1f} | {m:.0f} | {ts:.1f} | {ms:.0f} |")
        for n in (2000, 5000, 10000):
            print(f"| {n} | ~{t0 * (n / n0) ** 2:.0f} (projected) | ~{m0 * n / n0:.0f} (projected) | | "
                  f"{streamed[-1][2]:.0f} (independent of N) |")
        for w in args.workers:
            speed = base / rows[w]["wall"]
            hours = 10000 * per_scan / speed / 3600
            print(f"\n10,000 scans on {w} worker(s) of this machine: ~{hours:.1f} h of per-scan work, cache "
                  f"~{10000 * big['cache_mb_per_scan'] / 1024:.0f} GB")


if __name__ == "__main__":
    main()
