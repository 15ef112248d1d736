"""Benchmark — fitting a model to scans: robust ICP under the prior against the UV (TPS) fit.

Two parts (issue 13):

1. **Own instances.** A shape + colour model from 40 synthetic identities (a 20k-vertex
   template); random instances re-triangulated from a fresh sampling to ~50k vertices, moved
   by up to 20° and 40 mm, 0.1 mm noise along the normals, a 12 mm hole. The error is the
   per-vertex distance to the known instance (correspondence, not just surface distance);
   seconds per fit, also as a ratio to the np.sort baseline of ``mmbuild bench`` timed in the same process.
2. **Held-out ICT-FaceKit scans** (``../shared/data/ict-facekit``; skipped without it): a model
   built by mmbuild from ICT scans (remeshed 8k–60k vertices, 20° pose, 0.1–0.3 mm noise,
   per-person skin, 0–3 rings of head/neck, 30 % open mouths), fitted to other people's scans
   of the same kind: with landmarks, with landmarks off by 2 mm RMS, without landmarks, and
   with the dense refinement; against the UV fit (the build's registration + projection).
   Columns: distance of the fit to the scan (median / mean, mm), correspondence error (each
   fitted template vertex's ground-truth ICT point against the template vertex's anatomical
   point, mean mm), share of the template matched, seconds per fit.

    python examples/bench_fit.py            # 5 instances; ICT: 16 people built, 8 fitted, 512 px
    python examples/bench_fit.py --quick    # 3 instances; ICT: 8 built, 4 fitted
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import LinearNDInterpolator

from mmbuild.bench import baseline_seconds
from mmbuild.datasets import synth
from mmbuild.mesh import TexturedMesh, closest_points, vertex_normals
from mmbuild.model.icp import fit_surface
from mmbuild.model.model import build_model

ST_SCALE = np.array([80.0, 1.0])  # s is an angle: in mm before triangulating (s, t)


def _rotation(rng, max_deg):
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    ang = np.deg2rad(rng.uniform(0.5, 1.0) * max_deg)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def own_instances(n_fits: int, base_sort: float) -> None:
    base = synth.make_face(n_vertices=20000, seed=0)
    st, faces = base.st, base.mesh.faces
    rng = np.random.default_rng(0)
    shapes = np.stack([synth.evaluate(st, identity=rng.standard_normal(synth.N_IDENTITY)) for _ in range(40)])
    model = build_model(shapes, None, faces)
    rows = []
    for i in range(n_fits):
        r = np.random.default_rng(100 + i)
        sample = model.sample(r)
        other = synth.make_face(n_vertices=50000, seed=200 + i)
        P = LinearNDInterpolator(st * ST_SCALE, sample.vertices)(other.st * ST_SCALE)
        ok = np.isfinite(P).all(1)
        f = other.mesh.faces
        fk = ok[f].all(1)
        centre = P[np.flatnonzero(ok)[r.integers(ok.sum())]]
        fk &= np.linalg.norm(np.nan_to_num(P)[f].mean(1) - centre, axis=1) > 12.0
        used = np.unique(f[fk])
        remap = -np.ones(len(P), np.int64)
        remap[used] = np.arange(len(used))
        V, F = P[used], remap[f[fk]]
        V = V + r.normal(0, 0.1, len(V))[:, None] * vertex_normals(V, F)
        R, t = _rotation(r, 20.0), r.normal(0, 40.0 / np.sqrt(3), 3)
        scan = TexturedMesh(vertices=V @ R.T + t, faces=F, name=f"instance-{i}")
        t0 = time.perf_counter()
        fit = fit_surface(model, scan)
        dt = time.perf_counter() - t0
        err = np.linalg.norm(fit.vertices - (sample.vertices @ R.T + t), axis=1)
        rows.append((len(V), err.mean(), np.percentile(err, 95), fit.rms, dt))
    a = np.array(rows)
    print(f"\n### Own instances ({n_fits}; model: {model.n_vertices} vertices, {model.n_shape_components} "
          "components; scans ~50k vertices, 20°, 40 mm, 0.1 mm noise, 12 mm hole; no landmarks)\n")
    print("| scan vertices | per-vertex error mean / p95 (mm) | surface RMS (mm) | s per fit | × baseline |")
    print("|---|---|---|---|---|")
    for nv, m, p, rms, dt in rows:
        print(f"| {nv} | {m:.3f} / {p:.3f} | {rms:.3f} | {dt:.2f} | {dt / base_sort:.1f} |")
    print(f"| **mean** | **{a[:, 1].mean():.3f}** / {a[:, 2].mean():.3f} | {a[:, 3].mean():.3f} | "
          f"**{a[:, 4].mean():.2f}** | {a[:, 4].mean() / base_sort:.1f} |")


def ict_part(n_build: int, n_fit: int, size: int) -> None:
    from mmbuild.build import BuildConfig, build
    from mmbuild.datasets import ict
    from mmbuild.datasets.ict_data import DEFAULT, load_ict
    from mmbuild.model.fit import fit_scan, load_reference

    if not Path(DEFAULT).exists():
        print(f"\n(ICT part skipped: {DEFAULT} not found)")
        return
    data = load_ict()
    rng = np.random.default_rng(11)

    def scan(p, lm_noise=0.0):
        nv = int(np.exp(rng.uniform(np.log(8000), np.log(60000))))
        return ict.make_ict_scan(data, identity=ict.random_identity(rng, scale=1.0), n_vertices=nv,
                                 noise_mm=float(rng.uniform(0.1, 0.3)), pose=None, seed=int(rng.integers(1 << 30)),
                                 rings=int(rng.integers(0, 4)), fill_holes=bool(rng.uniform() >= 0.3),
                                 texture_size=512, texture_seed=p, name=f"ict_{p:02d}")

    def posed(m, t, r):
        ax = r.standard_normal(3)
        ax /= np.linalg.norm(ax)
        R = _rotation(r, 20.0)
        tr = r.normal(0, 50.0 / np.sqrt(3), 3)
        return m.transformed(R, tr), (R, tr)

    train = [scan(p) for p in range(n_build)]
    r = np.random.default_rng(5)
    trained = []
    for m, t in train:
        mp, _ = posed(m, t, r)
        trained.append((mp, t))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256})
        t0 = time.perf_counter()
        res = build([m for m, _ in trained], tmp, cfg, attributes=[t.attributes() for _, t in trained])
        t_build = time.perf_counter() - t0
        corners, bary, anat = ict.anatomical_points(data, res)
        ref = load_reference(tmp)
        model = res.model
        tests = []
        for p in range(n_fit):
            m, t = scan(1000 + p)
            mp, (R, tr) = posed(m, t, r)
            tests.append((mp, t, R, tr))
        methods = ["uv (TPS)", "icp, landmarks", "icp, landmarks off 2 mm", "icp, no landmarks",
                   "icp + refinement"]
        table = {k: [] for k in methods}
        for mp, t, R, tr in tests:
            lm_noisy = mp.landmarks + np.random.default_rng(3).normal(0, 2.0 / np.sqrt(3), mp.landmarks.shape)
            runs = {
                "uv (TPS)": lambda: fit_scan(model, ref, mp),
                "icp, landmarks": lambda: fit_surface(model, mp),
                "icp, landmarks off 2 mm": lambda: fit_surface(model, mp.replace(landmarks=lm_noisy)),
                "icp, no landmarks": lambda: fit_surface(model, mp.replace(landmarks=None)),
                "icp + refinement": lambda: fit_surface(model, mp, refine=True),
            }
            for k, run in runs.items():
                t0 = time.perf_counter()
                try:
                    fit = run()
                except Exception as exc:  # noqa: BLE001 - a benchmark row records the refusal
                    logging.warning("%s on %s: %s", k, mp.name, exc)
                    continue
                dt = time.perf_counter() - t0
                V = getattr(fit, "refined", None)
                V = fit.vertices if V is None else V
                c, f, b = closest_points(mp.vertices, mp.faces, V)
                d = np.linalg.norm(c - V, axis=1)
                gt = (b[:, :, None] * t.neutral[mp.faces[f]]).sum(1)  # ICT point under each fitted vertex
                matched = getattr(fit, "inliers", None)
                matched = fit.present if matched is None else matched
                e = np.linalg.norm(gt - anat, axis=1)[matched]
                table[k].append((np.median(d[matched]), d[matched].mean(), e.mean(), matched.mean(), dt))
    print(f"\n### Held-out ICT-FaceKit scans (model built from {n_build} people at {size} px in {t_build:.0f} s: "
          f"{model.n_vertices} vertices, {model.n_shape_components} components; {n_fit} other people fitted)\n")
    print("| fit | distance to scan median / mean (mm) | correspondence error (mm) | matched | s per fit |")
    print("|---|---|---|---|---|")
    for k in methods:
        if not table[k]:
            print(f"| {k} | refused | | | |")
            continue
        a = np.array(table[k]).mean(0)
        print(f"| {k} | {a[0]:.2f} / {a[1]:.2f} | {a[2]:.2f} | {100 * a[3]:.0f}% | {a[4]:.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-ict", dest="ict", action="store_false")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    base = baseline_seconds()
    own_instances(3 if args.quick else 5, base)
    if args.ict:
        ict_part(8 if args.quick else 16, 4 if args.quick else 8, 512)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
