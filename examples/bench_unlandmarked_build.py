"""Where an unlandmarked build loses accuracy: 1 landmarked + 10 functional-map scans against
11 landmarked scans, on built-in synthetic faces with ground-truth correspondence (or, with
``--ict``, on remeshed ICT-FaceKit identities: table 1 only).

Prints three tables:

1. the model's correspondence error (mean / 95th percentile, mm) of both builds;
2. that error by distance (UV pixels) from the template vertex to the nearest landmark;
3. the functional-map landmark error split into its part common to all scans (the mean error
   vector of each landmark over the 10 scans: a bias of the one reference) and the rest.

Usage: python examples/bench_unlandmarked_build.py [--size 512] [--vertices 8000] [--ict] [--out DIR]
"""

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.datasets import synth
from mmbuild.correspond.transfer import transfer_landmarks
from mmbuild.datasets.metrics import synth_correspondence_error
from mmbuild.build import BuildConfig, build


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--vertices", type=int, default=8000)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--ict", action="store_true", help="ICT-FaceKit identities instead (15k vertices)")
    ap.add_argument("--out", type=Path, default=None, help="build folder (default: a temporary one)")
    args = ap.parse_args()
    if args.ict:
        return ict_builds(args)
    faces = synth.make_database(11, seed=args.seed, n_vertices=args.vertices, pose="random", atlas="shuffled")
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    cfg = BuildConfig.from_dict({"uv.size": args.size, "template.spacing": args.size / 256})
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        errs, near = {}, {}
        for unl in (False, True):
            scans = [f.mesh.replace(name=f"f{i}", landmarks=f.mesh.landmarks if (i == 0 or not unl) else None)
                     for i, f in enumerate(faces)]
            t = time.perf_counter()
            res = build(scans, root / ("unlandmarked" if unl else "landmarked"), cfg, attributes=truth)
            e = synth_correspondence_error(res.extras, res.present)
            errs[unl] = (e, time.perf_counter() - t)
            tm = np.load(root / ("unlandmarked" if unl else "landmarked") / "template.npz")
            px = tm["pixels"]                       # (n, 2): the model's vertices in the reference UV image
            near[unl] = (cKDTree(px[tm["landmark_indices"]]).query(px)[0], e.per_vertex)
    (e0, t0), (e1, t1) = errs[False], errs[True]
    print(f"\n1. model correspondence error, {len(faces)} scans, {args.vertices} vertices, {args.size}²")
    print(f"   11 landmarked:                 {e0.mean:.3f} / {e0.p95:.3f} mm  ({t0:.0f} s)")
    print(f"   1 landmarked + 10 fmap scans:  {e1.mean:.3f} / {e1.p95:.3f} mm  ({t1:.0f} s)"
          f"   ratio {e1.mean / e0.mean:.2f}")
    scale = args.size / 512
    bins = [0, 3, 8, 15, 25, 40, 80, np.inf]
    print("\n2. error by distance to the nearest landmark (UV px at 512², scaled to this size)")
    print("   distance      vertices   landmarked   unlandmarked")
    for a, b in zip(bins[:-1], bins[1:]):
        cells = []
        for unl in (False, True):
            d, s = near[unl]
            m = (d >= a * scale) & (d < b * scale) & np.isfinite(s)
            cells.append((int(m.sum()), float(np.nanmean(s[m])) if m.any() else np.nan))
        print(f"   [{a:>3}, {b:>4})   {cells[0][0]:>8}   {cells[0][1]:>10.3f}   {cells[1][1]:>12.3f}")
    res = transfer_landmarks(faces[0].mesh, [f.mesh.replace(landmarks=None) for f in faces[1:]])
    E = np.stack([f.to_canonical(r.landmarks) - f.to_canonical(f.mesh.landmarks) for r, f in zip(res, faces[1:])])
    bias = E.mean(axis=0)
    print("\n3. functional-map landmark error (mm, canonical frame, 10 scans x 68 landmarks)")
    print(f"   mean |error| {np.linalg.norm(E, axis=2).mean():.2f};  common to all scans (|mean error vector| per "
          f"landmark) {np.linalg.norm(bias, axis=1).mean():.2f};  the rest {np.linalg.norm(E - bias, axis=2).mean():.2f}")


def ict_builds(args):
    from mmbuild.datasets import ict

    if not ict.DEFAULT.is_file():
        print(f"ICT-FaceKit data not found at {ict.DEFAULT} (see ../shared/data/README.md); skipped")
        return
    data = ict.load_ict(ict.DEFAULT)
    scans, truths = ict.make_ict_database(data, 11, seed=args.seed, identity_scale=1.5, n_vertices=15000,
                                          texture_size=min(args.size, 2048))
    attrs = [t.attributes() for t in truths]
    cfg = BuildConfig.from_dict({"uv.size": args.size, "template.spacing": args.size / 256})
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for unl in (False, True):
            sc = [s.replace(name=f"s{i}", landmarks=s.landmarks if (i == 0 or not unl) else None)
                  for i, s in enumerate(scans)]
            t = time.perf_counter()
            res = build(sc, root / ("unlandmarked" if unl else "landmarked"), cfg, attributes=attrs)
            out[unl] = (ict.correspondence_error(res), time.perf_counter() - t)
    (e0, t0), (e1, t1) = out[False], out[True]
    print(f"\nmodel correspondence error, 11 ICT-FaceKit identities, ~15k vertices, {args.size}²")
    print(f"   11 landmarked:                 {e0.mean:.3f} / {e0.p95:.3f} mm  ({t0:.0f} s)")
    print(f"   1 landmarked + 10 fmap scans:  {e1.mean:.3f} / {e1.p95:.3f} mm  ({t1:.0f} s)"
          f"   ratio {e1.mean / e0.mean:.2f}")


if __name__ == "__main__":
    main()
