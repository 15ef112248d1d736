"""Benchmark — GMDS (Face2Face) on two 50k-vertex scans of one person: speed and landmark error.

Two synthetic scans of one identity (neutral, landmarked; a random expression, not), ~50k
vertices each, posed independently. Rows: GMDS alone from a rigid alignment
(:func:`mmbuild.correspond.gmds.gmds_landmarks`, 100 samples of which the 68 landmarks), the
functional-map transfer (:func:`mmbuild.correspond.transfer.transfer_landmarks`), and the maps
refined by GMDS (``correspond.mode = "gmds"``). Landmark error against the scan's true landmarks;
seconds, also as a ratio to an the np.sort baseline of `mmbuild bench` (2^20 floats) in the same process.

    python examples/bench_gmds.py [--vertices 50000] [--pairs 3]
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

from mmbuild.bench import baseline_seconds
from mmbuild.correspond.gmds import gmds_landmarks
from mmbuild.correspond.transfer import gmds_refined, transfer_landmarks
from mmbuild.datasets import synth


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=50000)
    ap.add_argument("--pairs", type=int, default=3)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = baseline_seconds()
    rows = {"GMDS alone (rigid start, 100 samples)": [], "functional maps": [], "functional maps + GMDS": []}
    for p in range(args.pairs):
        rng = np.random.default_rng(p)
        ident = rng.standard_normal(synth.N_IDENTITY)
        ref = synth.make_face(identity=ident, n_vertices=args.vertices, pose="random", seed=100 + p).mesh
        f = synth.make_face(identity=ident, expression=synth.random_expression(rng), n_vertices=args.vertices,
                            pose="random", seed=200 + p).mesh
        scan = f.replace(landmarks=None)
        t0 = time.perf_counter()
        lg = gmds_landmarks(ref, scan)
        t1 = time.perf_counter()
        tr = transfer_landmarks(ref, [scan])[0]
        t2 = time.perf_counter()
        refined = gmds_refined(ref, scan, tr)
        t3 = time.perf_counter()
        for key, lm, dt in (("GMDS alone (rigid start, 100 samples)", lg, t1 - t0),
                            ("functional maps", tr.landmarks, t2 - t1),
                            ("functional maps + GMDS", refined.landmarks, (t2 - t1) + (t3 - t2))):
            rows[key].append((np.linalg.norm(lm - f.landmarks, axis=1).mean(), dt))
    print(f"\n{args.pairs} pairs of synthetic scans of one person (neutral -> expression), "
          f"~{args.vertices} vertices each\n")
    print("| method | landmark error (mm) | s per scan | × baseline |")
    print("|---|---|---|---|")
    for key, r in rows.items():
        a = np.array(r).mean(0)
        print(f"| {key} | {a[0]:.2f} | {a[1]:.1f} | {a[1] / base:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
