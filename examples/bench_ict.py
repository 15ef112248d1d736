"""Benchmark — a model from remeshed ICT-FaceKit identities, against their ground truth.

Samples N people from the ICT-FaceKit light model (USC ICT Vision and Graphics Lab, MIT
licence, read from ``../shared/data/ict-facekit``), turns each into a scan with its own
topology, texture atlas and pose (``mmbuild/datasets/ict.py``), builds a model with TPS only and with
TPS + groupwise flow, and prints a Markdown table: correspondence error (the spread of the
neutral-mesh points each template vertex landed on, mm), how far the template landmarks
land from the scans' landmarks, principal angles between the learned shape space and the
ICT identity space, seconds per stage and peak memory.

    python examples/bench_ict.py                 # 10 scans at 1024 px
    python examples/bench_ict.py --n 20 --size 512
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mmbuild.datasets import ict
from mmbuild.datasets.metrics import principal_angles  # noqa: E402
from mmbuild.build import BuildConfig, build  # noqa: E402


def _fmt(a, n=5):
    return " / ".join(f"{x:.1f}" for x in np.asarray(a)[:n])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10, help="number of scans (people)")
    p.add_argument("--size", type=int, default=1024, help="UV image size (px)")
    p.add_argument("--vertices", type=int, default=15000, help="vertices per scan")
    p.add_argument("--identity-scale", type=float, default=1.5,
                   help="identity weights ~ N(0, scale^2) (1.0: ~3.3 mm RMS between people)")
    p.add_argument("--noise", type=float, default=0.0, help="normal noise of the scans (mm)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--data", type=Path, default=ict.DEFAULT, help="ict_facekit_light.npz")
    p.add_argument("--out", type=Path, default=None, help="keep the builds here (default: a temp folder)")
    args = p.parse_args(argv)
    if not args.data.is_file():
        print(f"bench_ict: ICT-FaceKit data not found at {args.data} (see ../shared/data/README.md); skipped")
        return 0

    data = ict.load_ict(args.data)
    t0 = time.perf_counter()
    scans, truths = ict.make_ict_database(data, args.n, seed=args.seed, identity_scale=args.identity_scale,
                                          n_vertices=args.vertices, noise_mm=args.noise,
                                          texture_size=min(args.size, 2048))
    t_gen = time.perf_counter() - t0
    weights = np.stack([t.identity for t in truths])
    attrs = [t.attributes() for t in truths]
    nv = int(np.mean([s.n_vertices for s in scans]))
    print(f"{args.n} ICT-FaceKit scans (~{nv} vertices each, identity weights ~N(0, {args.identity_scale}²), "
          f"noise {args.noise} mm), generated in {t_gen:.1f} s; UV size {args.size}, "
          f"template spacing {args.size / 256:g} px\n")

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for flow in (False, True):
            cfg = BuildConfig.from_dict({"uv.size": args.size, "template.spacing": args.size / 256, "flow.enabled": flow})
            t0 = time.perf_counter()
            res = build(scans, root / ("tps_flow" if flow else "tps"), cfg, attributes=attrs)
            wall = time.perf_counter() - t0
            err = ict.correspondence_error(res)
            pts, _ = ict.ground_truth_points(res)
            lm_err = np.linalg.norm(pts[:, res.template.landmark_indices] - data.neutral[data.landmarks68], axis=2)
            m = res.model
            learned = ict.learned_basis(m)
            ang = np.degrees(principal_angles(learned, ict.true_identity_basis(data, res, m)))
            own = np.degrees(principal_angles(learned, ict.true_identity_basis(data, res, m, weights=weights)))
            rows["TPS + flow" if flow else "TPS only"] = dict(
                err=err, lm=float(np.median(lm_err)), ang=ang, own=own, timings=dict(res.timings), wall=wall,
                peak=res.peak_memory_mb, nv=res.template.n_vertices, k=m.shape_components.shape[0])

    names = list(rows)
    table = [("correspondence error mean (mm)", lambda r: f"{r['err'].mean:.2f}"),
             ("correspondence error median (mm)", lambda r: f"{r['err'].median:.2f}"),
             ("correspondence error p95 (mm)", lambda r: f"{r['err'].p95:.2f}"),
             ("template landmarks off the scan landmarks, median (mm)", lambda r: f"{r['lm']:.2f}"),
             ("principal angles vs ICT identity space, first 5 (deg)", lambda r: _fmt(r["ang"])),
             ("principal angles vs span of these people, first 5 (deg)", lambda r: _fmt(r["own"])),
             ("template vertices / shape components", lambda r: f"{r['nv']} / {r['k']}")]
    stages = list(dict.fromkeys(k for r in rows.values() for k in r["timings"]))
    table += [(f"time: {s} (s)", lambda r, s=s: f"{r['timings'].get(s, 0.0):.1f}") for s in stages]
    table += [("time: whole build (s)", lambda r: f"{r['wall']:.1f}"),
              ("peak memory, process so far (MB)", lambda r: f"{r['peak']:.0f}")]
    print("| | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for label, f in table:
        print(f"| {label} | " + " | ".join(f(rows[n]) for n in names) + " |")
    print("\nData: ICT-FaceKit light (USC ICT Vision and Graphics Lab, MIT licence).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
