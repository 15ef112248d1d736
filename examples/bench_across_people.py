"""Benchmark — correspondence across people on ICT-FaceKit scans, by set, config and region.

Mirrors the conditions of issue 11: ICT-FaceKit light samples (USC ICT Vision and Graphics
Lab, MIT licence, read from ``../shared/data/ict-facekit``) turned into scans by
``mmbuild/datasets/ict.py``: remeshed to 8k-60k vertices, a random rigid pose (up to 20° about a random
axis, up to 50 mm translation), normal noise 0.1-0.3 mm, a painted texture of the person's
own, 0-3 rings of head / neck beyond the narrow face crop, open eyes and mouth on ~30 % of
the scans (``fill_holes=False``), and in the ``noisy`` set 2 mm RMS landmark noise snapped
onto the surface. Every scan has 68 landmarks. Sets:

======== =========================================================================
neutral  20 people, neutral
expr     10 people x 2 expressions, 30 % open mouths
noisy    4 people x 2 expressions, open mouths, 20° pose, 0.3 mm noise, ~8k
         vertices, landmarks off by 2 mm RMS
person   1 person x 8 expressions
======== =========================================================================

Each set is built with TPS only, the defaults before issue 11, those of its first round, those
of its third (``cylinder``: the cylinder unwrap) and the current defaults (groupwise sliding, the
capsule unwrap, the template under the chin to 20 mm from the jaw), and scored
as the correspondence spread on the ICT neutral face (per template vertex, the mean
distance of its ground-truth points over the scans from their mean; mean and 95th
percentile), the coverage (share of template vertices present over the scans), the share of
the ICT narrow face crop's area the template reaches (its surface within 2 mm of a template
vertex's anatomical point), the spread by distance to the nearest ICT landmark and by
region, and the align + slide + resample seconds per scan. Prints Markdown tables.

    python examples/bench_across_people.py                        # every set, 1024 px
    python examples/bench_across_people.py --quick                # small sets at 512 px
    python examples/bench_across_people.py --set noisy --size 512 --configs new
"""

from __future__ import annotations

import argparse
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.datasets import ict
from mmbuild.build import BuildConfig, build  # noqa: E402

# (people, expressions per person, open-mouth share, vertices range, max pose deg, noise range,
#  landmark noise RMS mm)
SETS = {
    "neutral": dict(people=20, expr=0, open=0.3, verts=(8000, 60000), pose=20.0, noise=(0.1, 0.3), lm=0.0),
    "expr": dict(people=10, expr=2, open=0.3, verts=(8000, 60000), pose=20.0, noise=(0.1, 0.3), lm=0.0),
    "noisy": dict(people=4, expr=2, open=1.0, verts=(8000, 8000), pose=20.0, noise=(0.3, 0.3), lm=2.0),
    "person": dict(people=1, expr=8, open=0.3, verts=(8000, 60000), pose=20.0, noise=(0.1, 0.3), lm=0.0),
}
QUICK = {"neutral": 8, "expr": 4, "noisy": 4, "person": 1}  # people per set with --quick
#: the defaults of the third issue-11 round: the cylinder unwrap, under the chin as far as the
#: cylinder does not see the surface end-on
CYLINDER = {"uv.projection": "cylindrical", "template.below_jaw": 1000.0}
#: the alignment defaults before issue 11 (TPS interpolating the landmarks, flow on texture +
#: mean curvature anchored at the landmarks, the landmark-hull template)
PREVIOUS = {"align.landmark_noise": "off", "flow.skin_check": False, "flow.channels": ("texture", "curvature"),
            "template.region": "face", "slide.rounds": 0, **CYLINDER}
#: the defaults of the first issue-11 round (noisy-landmark TPS, flow only within a person,
#: the template down to the jaw line, no sliding)
ROUND1 = {"template.region": "shared", "slide.rounds": 0, **CYLINDER}
CONFIGS = {"tps": dict(PREVIOUS, **{"flow.enabled": False}), "previous": PREVIOUS, "round1": ROUND1,
           "cylinder": CYLINDER, "new": {}, "new-shared": {"template.region": "shared"}}
DIST_BINS = (0.0, 3.0, 8.0, 15.0, 25.0, 40.0, np.inf)
REGIONS = ("forehead", "eyes", "nose", "mouth/chin", "cheeks", "sides")


def random_pose(rng, max_deg: float, max_shift: float = 50.0):
    """Rotation by up to ``max_deg`` about a uniformly random axis, shift up to ``max_shift`` mm."""
    from scipy.spatial.transform import Rotation

    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * np.radians(rng.uniform(0, max_deg))).as_matrix()
    d = rng.standard_normal(3)
    t = d / np.linalg.norm(d) * max_shift * rng.uniform() ** (1 / 3)
    return R, t


def random_expression(data, rng) -> np.ndarray:
    """3-6 random blendshapes at weights 0.3-0.9."""
    w = np.zeros(data.n_expression)
    k = rng.choice(data.n_expression, size=int(rng.integers(3, 7)), replace=False)
    w[k] = rng.uniform(0.3, 0.9, len(k))
    return w


def make_set(data, name: str, *, people: int | None = None, seed: int = 0, texture_size: int = 1024):
    """The scans and truths of one set (deterministic in ``seed``)."""
    spec = SETS[name]
    n_people = spec["people"] if people is None else people
    rng = np.random.default_rng(np.random.SeedSequence([seed, list(SETS).index(name)]))
    scans, truths = [], []
    for p in range(n_people):
        ident = ict.random_identity(rng, scale=1.0)
        for e in range(max(1, spec["expr"])):
            expr = random_expression(data, rng) if spec["expr"] else None
            lo, hi = spec["verts"]
            nv = int(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if hi > lo else lo
            m, t = ict.make_ict_scan(
                data, identity=ident, expression=expr, n_vertices=nv,
                noise_mm=float(rng.uniform(*spec["noise"])),
                landmark_noise_mm=spec["lm"] / np.sqrt(2.0), landmark_snap=spec["lm"] > 0,
                pose=random_pose(rng, spec["pose"]), seed=int(rng.integers(1 << 30)),
                rings=int(rng.integers(0, 4)), fill_holes=bool(rng.uniform() >= spec["open"]),
                texture_size=texture_size, texture_seed=p + 1000 * seed, name=f"{name}_{p:02d}_{e}")
            scans.append(m)
            truths.append(t)
    return scans, truths


def _regions(data, points: np.ndarray) -> np.ndarray:
    """Region label (index into REGIONS) of points on the neutral ICT face (mm, y up, +z front)."""
    lm = data.neutral[data.landmarks68]
    q = np.asarray(points, np.float64)
    lab = np.full(len(q), REGIONS.index("cheeks"))
    brow_y = lm[17:27, 1].max()
    jaw_x = np.abs(lm[[0, 1, 2, 14, 15, 16], 0]).min()
    lab[np.abs(q[:, 0]) > jaw_x] = REGIONS.index("sides")
    lab[(q[:, 1] > brow_y) & (np.abs(q[:, 0]) <= jaw_x)] = REGIONS.index("forehead")
    mouth = (q[:, 1] < lm[33, 1]) & (np.abs(q[:, 0]) < np.abs(lm[[48, 54], 0]).max() + 10.0)
    lab[mouth] = REGIONS.index("mouth/chin")
    nose = cKDTree(lm[27:36]).query(q)[0] < 10.0
    lab[nose & ~mouth] = REGIONS.index("nose")
    eyes = cKDTree(lm[36:48]).query(q)[0] < 12.0
    lab[eyes] = REGIONS.index("eyes")
    return lab


def evaluate(data, res) -> dict:
    """Spread, coverage, face-area share and the spread by landmark distance and region."""
    err = ict.correspondence_error(res)
    _, _, anat = ict.anatomical_points(data, res)
    lm = data.neutral[data.landmarks68]
    dist = cKDTree(lm).query(anat)[0]
    s = err.per_vertex
    ok = np.isfinite(s)
    by_dist = []
    for a, b in zip(DIST_BINS[:-1], DIST_BINS[1:]):
        m = ok & (dist >= a) & (dist < b)
        by_dist.append((float(s[m].mean()) if m.any() else np.nan, int(m.sum())))
    lab = _regions(data, anat)
    by_region = []
    for k in range(len(REGIONS)):
        m = ok & (lab == k)
        by_region.append((float(s[m].mean()) if m.any() else np.nan, int(m.sum())))
    # face area reached: the narrow crop's ICT surface within 2 mm of a template vertex
    F = data.triangles[data.face_triangles]
    F = F[(F < data.n_narrow).all(1)]
    P = data.neutral
    area = 0.5 * np.linalg.norm(np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]), axis=1)
    reached = cKDTree(anat[ok]).query(P[F].mean(1))[0] <= 2.0
    return dict(mean=err.mean, p95=err.p95, coverage=float(res.present.mean()),
                area=float(area[reached].sum() / area.sum()), by_dist=by_dist, by_region=by_region,
                n_vertices=int(res.template.n_vertices))


def _cached_set(data, name, people, seed, texture_size, cache: Path | None):
    if cache is not None:
        f = cache / f"{name}-{people}-{seed}-{texture_size}.pkl"
        if f.exists():
            with open(f, "rb") as fh:
                return pickle.load(fh)
    t0 = time.perf_counter()
    out = make_set(data, name, people=people, seed=seed, texture_size=texture_size)
    print(f"  {name}: {len(out[0])} scans generated in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
        with open(f, "wb") as fh:
            pickle.dump(out, fh)
    return out


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", action="append", choices=list(SETS), help="sets to run (default: all)")
    ap.add_argument("--configs", nargs="+", default=["tps", "previous", "round1", "cylinder", "new"],
                    choices=list(CONFIGS),
                    help="tps / previous: TPS only and the flow defaults before issue 11; round1: the defaults "
                         "of the first issue-11 round (no sliding, template down to the jaw line); cylinder: "
                         "today's defaults with the cylinder unwrap of the third round; new: the current "
                         "defaults (capsule unwrap, under the chin 20 mm from the jaw); new-shared: with "
                         "template.region='shared'")
    ap.add_argument("--size", type=int, default=1024, help="UV image size (px)")
    ap.add_argument("--quick", action="store_true", help="fewer people per set, 512 px unless --size is given")
    ap.add_argument("--people", type=int, default=None, help="people per set (overrides the set)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=None, help="keep generated scans here (pickles)")
    ap.add_argument("--data", type=Path, default=ict.DEFAULT, help="ict_facekit_light.npz")
    ap.add_argument("--out", type=Path, default=None, help="keep the builds here (default: a temp folder)")
    ap.add_argument("--set-option", action="append", default=[], metavar="KEY=VALUE",
                    help="BuildConfig option for the 'new' config (Python literal), e.g. flow_rounds=4")
    args = ap.parse_args(argv)
    if not args.data.is_file():
        print(f"bench_across_people: ICT-FaceKit data not found at {args.data} (see ../shared/data/README.md); "
              "skipped")
        return 0
    import ast

    size = 512 if args.quick and "--size" not in " ".join(argv or sys.argv) else args.size
    extra = {}
    for kv in args.set_option:
        k, v = kv.split("=", 1)
        try:
            extra[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            extra[k] = v
    data = ict.load_ict(args.data)
    sets = args.set or list(SETS)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for name in sets:
            people = args.people or (QUICK[name] if args.quick else None)
            scans, truths = _cached_set(data, name, people, args.seed, min(size, 1024), args.cache)
            attrs = [t.attributes() for t in truths]
            for cname in args.configs:
                opts = dict(CONFIGS[cname], **(extra if cname.startswith("new") else {}))
                cfg = BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256, **opts})
                t0 = time.perf_counter()
                # one folder per set: the configurations share the unwrapped UV images
                res = build(scans, root / name, cfg, attributes=attrs)
                wall = time.perf_counter() - t0
                r = evaluate(data, res)
                r["per_scan_s"] = sum(res.timings.get(k, 0.0) for k in ("align", "slide", "resample")) / len(scans)
                r["wall"] = wall
                r["n_scans"] = len(scans)
                results[(name, cname)] = r
                stages = ", ".join(f"{k} {res.timings.get(k, 0.0):.1f}" for k in ("align", "slide", "resample"))
                print(f"  {name} / {cname}: {r['mean']:.3f} / {r['p95']:.3f} mm, area {r['area']:.3f}, "
                      f"{wall:.0f} s ({stages} s)", file=sys.stderr)
    print(f"\nICT-FaceKit across people, UV {size}², seed {args.seed} (spread mm: mean / p95)\n")
    print(_row(["set", "config", "scans", "spread mean / p95", "coverage", "face area", "template vertices",
                "align+slide+resample s/scan"]))
    print(_row(["---"] * 8))
    for (name, cname), r in results.items():
        print(_row([name, cname, r["n_scans"], f"{r['mean']:.2f} / {r['p95']:.2f}", f"{r['coverage']:.2f}",
                    f"{r['area']:.2f}", r["n_vertices"], f"{r['per_scan_s']:.2f}"]))
    bins = [f"≤{int(DIST_BINS[1])}"] + [f"{int(a)}–{int(b)}" for a, b in zip(DIST_BINS[1:-2], DIST_BINS[2:-1])] \
        + [f">{int(DIST_BINS[-2])}"]
    print("\nSpread by distance to the nearest ICT landmark (mm)\n")
    print(_row(["set", "config"] + bins))
    print(_row(["---"] * (2 + len(bins))))
    for (name, cname), r in results.items():
        print(_row([name, cname] + [f"{m:.2f}" if np.isfinite(m) else "–" for m, _ in r["by_dist"]]))
    print("\nSpread by region (mm)\n")
    print(_row(["set", "config"] + list(REGIONS)))
    print(_row(["---"] * (2 + len(REGIONS))))
    for (name, cname), r in results.items():
        print(_row([name, cname] + [f"{m:.2f}" if np.isfinite(m) else "–" for m, _ in r["by_region"]]))
    print("\nData: ICT-FaceKit light (USC ICT Vision and Graphics Lab, MIT licence).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
