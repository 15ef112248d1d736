"""Benchmark — functional-map correspondence against ground truth, synthetic faces and ICT-FaceKit.

Each dataset is one landmarked reference plus ``--n`` remeshed, posed, textured scans of
other people whose landmarks are withheld. For pairwise (equation 8 with the orientation
term), groupwise (equations 2/5, cycle-consistent) and orthonormal groupwise maps, all
refined by ZoomOut as :func:`mmbuild.correspond.transfer.transfer_landmarks` does by default, it
prints a Markdown table of

* landmark transfer error: transferred landmark to the scan's true landmark (mm);
* dense point-to-point error: for every reference vertex, the anatomical distance between
  it and the scan vertex it was matched to (mm), measured on one common surface (the
  synthetic mean face / the neutral ICT face);
* lateral landmarks put on the wrong side of the face (a left/right flip);
* seconds for the maps and point maps (spectra are computed once, before).

    python examples/bench_correspondence.py            # 10 scans per dataset
    python examples/bench_correspondence.py --n 4 --quick
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mmbuild.datasets import ict
from mmbuild.datasets import synth  # noqa: E402
from mmbuild.correspond.transfer import spectrum, transfer_landmarks  # noqa: E402

METHODS = {"pairwise": dict(mode="pairwise"), "groupwise": dict(mode="groupwise"),
           "orthonormal groupwise": dict(mode="groupwise", orthonormal=True)}


def synthetic(n, n_vertices):
    """Meshes, anatomical point per vertex, lateral-coordinate functions, valid vertices."""
    faces = synth.make_database(n + 1, seed=11, n_vertices=n_vertices, pose="random", atlas="shuffled")
    meshes = [f.mesh for f in faces]
    anat = [synth.evaluate(f.st) for f in faces]                       # anatomical point on the mean face
    lateral = [lambda x, f=f: f.to_canonical(x)[:, 0] for f in faces]  # + = the subject's left
    return meshes, anat, lateral, [np.ones(m.n_vertices, bool) for m in meshes]


def ict_faces(n, n_vertices, data):
    scans, truths = ict.make_ict_database(data, n + 1, seed=3, n_vertices=n_vertices, texture_size=1024)
    lateral = [lambda x, t=t: t.to_model_frame(x)[:, 0] for t in truths]
    return scans, [t.neutral for t in truths], lateral, [t.on_surface for t in truths]


def evaluate(meshes, anat, lateral, valid, spectra, method):
    ref, scans = meshes[0], [m.replace(landmarks=None) for m in meshes[1:]]
    t0 = time.perf_counter()
    res = transfer_landmarks(ref, scans, spectra=spectra, **METHODS[method])
    secs = time.perf_counter() - t0
    lm, dense, flips, n_lat = [], [], 0, 0
    for j, r in enumerate(res, start=1):
        lm.append(np.linalg.norm(r.landmarks - meshes[j].landmarks, axis=1))
        ok = valid[0] & valid[j][r.p2p_rs]
        dense.append(np.linalg.norm(anat[0][ok] - anat[j][r.p2p_rs[ok]], axis=1))
        x_true, x_est = lateral[j](meshes[j].landmarks), lateral[j](r.landmarks)
        side = np.abs(x_true) > 15.0
        flips += int(np.sum(np.sign(x_est[side]) != np.sign(x_true[side])))
        n_lat += int(side.sum())
    lm, dense = np.concatenate(lm), np.concatenate(dense)
    return dict(lm=lm, dense=dense, flips=flips, n_lat=n_lat, secs=secs)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=10, help="scans per dataset besides the reference")
    p.add_argument("--vertices", type=int, default=15000)
    p.add_argument("--quick", action="store_true", help="4 scans of 6000 vertices")
    p.add_argument("--data", type=Path, default=ict.DEFAULT, help="ict_facekit_light.npz")
    args = p.parse_args(argv)
    if args.quick:
        args.n, args.vertices = min(args.n, 4), 6000
    datasets = {"synthetic": lambda: synthetic(args.n, args.vertices)}
    if args.data.is_file():
        data = ict.load_ict(args.data)
        datasets["ICT-FaceKit"] = lambda: ict_faces(args.n, args.vertices, data)
    else:
        print(f"ICT-FaceKit data not found at {args.data} (see ../shared/data/README.md): synthetic only\n")
    rows = []
    for dname, make in datasets.items():
        meshes, anat, lateral, valid = make()
        t0 = time.perf_counter()
        spectra = [spectrum(m) for m in meshes]
        t_spec = (time.perf_counter() - t0) / len(meshes)
        for method in METHODS:
            r = evaluate(meshes, anat, lateral, valid, spectra, method)
            rows.append((dname, method, r, t_spec, int(np.mean([m.n_vertices for m in meshes]))))
    print(f"reference + {args.n} scans of other people per dataset, landmarks withheld; ZoomOut-refined maps\n")
    print("| data | maps | landmarks mean / p95 (mm) | dense p2p mean / p95 (mm) | wrong-side landmarks "
          "| maps + p2p (s) | spectrum per scan (s) | vertices |")
    print("|---|---|---|---|---|---|---|---|")
    for dname, method, r, t_spec, nv in rows:
        print(f"| {dname} | {method} | {r['lm'].mean():.2f} / {np.percentile(r['lm'], 95):.2f} "
              f"| {r['dense'].mean():.2f} / {np.percentile(r['dense'], 95):.2f} | {r['flips']} of {r['n_lat']} "
              f"| {r['secs']:.1f} | {t_spec:.1f} | {nv} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
