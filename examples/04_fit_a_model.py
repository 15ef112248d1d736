"""04 — Fit a built morphable model to a new scan.

Builds a small model from synthetic faces, then fits it to a held-out face by robust ICP under the
model prior (:func:`mmbuild.model.icp.fit_surface`: pose, shape and colour coefficients, the
landmark term, holes and the scan's rim rejected), and compares it with the UV fit (the scan
registered like the training scans, then projected onto the model).

    python examples/04_fit_a_model.py --out out/04
"""

import argparse
from pathlib import Path

import numpy as np

from mmbuild.build import BuildConfig, build
from mmbuild.datasets import synth
from mmbuild.mesh import closest_points
from mmbuild.model.fit import fit_scan, load_reference
from mmbuild.model.icp import fit_surface


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/04"))
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    n, size, nv = (4, 256, 8000) if args.quick else (12, 1024, 30000)

    faces = synth.make_database(n, seed=3, n_vertices=nv, pose="random", atlas="shuffled")
    res = build([f.mesh.replace(name=f"face_{i:02d}") for i, f in enumerate(faces)], args.out,
                BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256}))

    rng = np.random.default_rng(1234)
    scan = synth.make_face(identity=rng.standard_normal(synth.N_IDENTITY), n_vertices=nv,
                           pose="random", seed=1234).mesh
    fit = fit_surface(res.model, scan)
    uv = fit_scan(res.model, load_reference(args.out), scan)
    print(f"fitted {res.model.n_shape_components} shape components to a held-out face: "
          f"alpha = {np.round(fit.alpha[:5], 2)}...")
    for label, v in (("robust ICP", fit.vertices), ("UV registration", uv.vertices[uv.present])):
        c, _, _ = closest_points(scan.vertices, scan.faces, v)
        d = np.linalg.norm(c - v, axis=1)
        print(f"{label}: distance of the fitted model to the scan surface: median {np.median(d):.2f} mm, "
              f"95th percentile {np.percentile(d, 95):.2f} mm")

if __name__ == "__main__":
    main()
