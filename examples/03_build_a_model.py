"""03 — Build a morphable model from a database of scans and measure its correspondence.

Synthetic faces with known ground truth (each remeshed, posed and textured through a shuffled
atlas) go through the whole pipeline: UV unwrap, TPS + groupwise optical-flow alignment,
resampling onto one template, Procrustes + PCA. Each scan carries its ground-truth surface
coordinates as an extra channel, so the correspondence error of every template vertex (the
spread of the anatomical points it landed on, in mm) can be reported.

    python examples/03_build_a_model.py --out out/03
"""

import argparse
from pathlib import Path


from mmbuild.datasets import synth
from mmbuild.datasets.metrics import synth_correspondence_error
from mmbuild.build import BuildConfig, build


def ground_truth_error(res):
    return synth_correspondence_error(res.extras, res.present)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/03"))
    p.add_argument("-n", type=int, default=10)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
    n = 4 if args.quick else args.n
    size = 256 if args.quick else 1024
    faces = synth.make_database(n, seed=1, n_vertices=8000 if args.quick else 30000, pose="random",
                                atlas="shuffled")
    scans = [f.mesh.replace(name=f"face_{i:02d}") for i, f in enumerate(faces)]
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    cfg = BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256})
    res = build(scans, args.out, cfg, attributes=truth)
    err = ground_truth_error(res)
    m = res.model
    print(f"model from {len(res.names)} scans: {m.shape_components.shape[0]} shape components, "
          f"template {res.template.n_vertices} vertices -> {args.out / 'model.h5'}")
    print(f"correspondence error: mean {err.mean:.2f} mm, median {err.median:.2f} mm, 95th pct {err.p95:.2f} mm")
    print("stages: " + ", ".join(f"{k} {v:.1f}s" for k, v in res.timings.items()))


if __name__ == "__main__":
    main()
