"""Benchmark — the report and the metrics of a large build (issue 13's speed targets).

Builds ``--n`` built-in synthetic scans (default 100, 30k vertices, 1024², the defaults), then
times in this process: ``evaluate_build`` (compactness, generalisation, specificity of shape and
colour, k = 1…20, 200 samples) and ``write_report`` (explorer data, renders, metric plots, the
contact sheet of every scan). Prints a Markdown table; × = ratio to an the np.sort baseline of `mmbuild bench` (2^20 floats) timed
in the same process.

    python examples/bench_report.py                # 100 scans at 1024²
    python examples/bench_report.py --n 20 --size 512 --vertices 10000
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

from mmbuild.bench import baseline_seconds
from mmbuild.build import BuildConfig, build
from mmbuild.datasets.folders import write_synthetic
from mmbuild.io import save_json
from mmbuild.io.scans import discover_scans
from mmbuild.model.evaluate import evaluate_build
from mmbuild.report import write_report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--vertices", type=int, default=30000)
    ap.add_argument("--keep", type=Path, default=None, help="build here (and keep it) instead of a temp folder")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = baseline_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        scans = root / "scans"
        write_synthetic(scans, n=args.n, n_vertices=args.vertices, seed=1, quiet=True)
        cfg = BuildConfig.from_dict({"uv.size": args.size, "template.spacing": args.size / 256})
        t0 = time.perf_counter()
        res = build(discover_scans(scans), root / "model", cfg)
        t_build = time.perf_counter() - t0
        t0 = time.perf_counter()
        m = evaluate_build(root / "model", max_components=20, n_samples=200)
        save_json(root / "model" / "metrics.json", m.to_dict())
        t_metrics = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_report(root / "model")
        t_report = time.perf_counter() - t0
    print(f"\n{args.n} synthetic scans, {args.vertices} vertices, {args.size}²: template "
          f"{res.model.n_vertices} vertices, {res.model.n_shape_components} shape / "
          f"{res.model.n_color_components} colour components\n")
    print("| step | seconds | × baseline |")
    print("|---|---|---|")
    for label, s in (("whole build (incl. its report)", t_build), ("all metrics (shape + colour, k = 1…20)", t_metrics),
                     ("report (explorer, renders, plots, contact sheet)", t_report)):
        print(f"| {label} | {s:.1f} | {s / base:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
