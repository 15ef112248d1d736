"""Benchmark — builds with all, one or no landmarked scans on hard held-out ICT-FaceKit scans.

The scans are as hard as issue 12 asks: ICT-FaceKit people (identity weights ~ N(0, 1.5²)),
each freshly remeshed to 8k–60k vertices (log-uniform), a random rigid pose of up to 20°
about a uniformly random axis plus up to 50 mm translation, 0.1–0.3 mm noise along the
normals, and a per-person painted skin (its own pores, spots, tone waves and brow / lip shading,
``make_ict_scan(texture_seed=...)``, then random per-channel gains, brightness and a tint), so
no skin detail corresponds between people.

Rows:

* **all landmarked** — every scan has its 68 landmarks;
* **one landmarked** — only the first scan keeps its landmarks, the others get them from
  functional maps (:mod:`mmbuild.correspond.transfer`);
* **none** — no scan has landmarks: the reference shipped with the package is used.

Columns: the model's correspondence spread (mean / 95th percentile over template vertices
of the mean distance of the scans' ground-truth anatomical points to their centroid, mm),
the landmark error after the build (the model's 68 landmark vertices registered to each
scan, against the scan's true landmarks, in the scan's own frame; over the scans that were
built without landmarks, all scans for the first row), and seconds of the correspondence
stage per scan that needed it.

``--person`` instead builds 8 expression scans of one person (only the neutral one
landmarked) with the default registration, with functional maps (``correspond.mode =
"pairwise"``), with maps + GMDS (``"gmds"``) and with maps + ``feature_matches``.
``--stage correspond`` measures the landmark transfer alone (no build: faster, for iterating;
``--method fmaps`` for the maps). ``--stage speed`` times issue 12's speed target: the whole
correspondence stage of a build (loading the OBJ files included) on scans of 48k-60k vertices,
with both cores and with one. Seconds are also given in units of a fixed workload timed in the
same process (``mmbuild.bench.baseline_seconds``, sorting 2^20 doubles: the unit of ``mmbuild
bench``), since a shared machine's speed varies by 1.5x from hour to hour.

    python examples/bench_no_landmarks.py                    # 20 people, 1024²
    python examples/bench_no_landmarks.py --quick            # 6 people, 512²
    python examples/bench_no_landmarks.py --quick --stage correspond
    python examples/bench_no_landmarks.py --person --quick
    python examples/bench_no_landmarks.py --stage speed --n 6
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from mmbuild.bench import baseline_seconds
from mmbuild.build import BuildConfig, build  # noqa: E402
from mmbuild.datasets import ict


def random_rigid(rng: np.random.Generator, *, max_deg: float = 20.0, max_shift: float = 50.0):
    """A rotation of up to ``max_deg`` about a uniformly random axis and a translation of up to
    ``max_shift`` mm in a uniformly random direction: ``(R (3, 3), t (3,))``."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0.0, max_deg))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
    d = rng.standard_normal(3)
    t = d / np.linalg.norm(d) * max_shift * rng.uniform() ** (1 / 3)
    return R, t


def skin_tone(texture: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A per-person recolouring of the procedural albedo (a new array)."""
    gains = rng.uniform(0.55, 1.2) * rng.uniform(0.85, 1.15, 3)
    tint = rng.uniform(-0.04, 0.04, 3)
    return np.clip(texture * gains + tint, 0.0, 1.0).astype(np.float32)


def hard_scans(data, n: int, *, seed: int = 12, texture_size: int = 1024, v_range=(8000, 60000),
               same_person: bool = False):
    """``n`` hard scans (see the module docstring): list of (mesh, truth)."""
    rng = np.random.default_rng(seed)
    ident = ict.random_identity(rng, scale=1.5)
    out = []
    for i in range(n):
        if not same_person:
            ident = ict.random_identity(rng, scale=1.5)
        expr = None
        if same_person and i > 0:
            expr = rng.uniform(0, 0.8, data.n_expression) * (rng.uniform(size=data.n_expression) < 0.15)
        nv = int(np.exp(rng.uniform(np.log(v_range[0]), np.log(v_range[1]))))
        pose = random_rigid(rng)
        m, t = ict.make_ict_scan(data, identity=ident, expression=expr, n_vertices=nv,
                                 noise_mm=rng.uniform(0.1, 0.3), pose=pose, seed=seed * 1000 + i,
                                 texture_size=texture_size, name=f"p{i:02d}",
                                 texture_seed=seed * 1000 + (0 if same_person else i))
        tone = np.random.default_rng(seed * 7919 + (0 if same_person else i))
        m = m.replace(texture=skin_tone(m.texture, tone))
        out.append((m, t))
    return out


def landmark_error_after_build(out: Path, res, truths_lm: dict) -> np.ndarray:
    """(scans, 68) distance in the scan frame between the model's landmark vertices registered
    to each scan and the scan's true landmarks (NaN where not seen)."""
    reg = np.load(out / "correspondence" / "registered.npz")
    tm = np.load(out / "template.npz")
    li = tm["landmark_indices"]
    src = tm["source_index"]
    pos = {int(s): k for k, s in enumerate(src)}
    cols = [pos.get(int(i), -1) for i in li] if len(li) else []
    names = [str(x) for x in reg["names"]]
    errs = []
    for nm, lm in truths_lm.items():
        if nm not in names:
            continue
        j = names.index(nm)
        P = reg["shapes_scan_frame"][j]
        got = np.array([P[c] if c >= 0 else [np.nan] * 3 for c in cols])
        errs.append(np.linalg.norm(got - lm, axis=1))
    return np.array(errs)


def run_build(scans, truths, root: Path, cfg: BuildConfig, keep: set):
    """Build with the landmarks of the scans in ``keep`` only; returns the numbers of one row."""
    sc = [m.replace(landmarks=m.landmarks if i in keep else None) for i, m in enumerate(scans)]
    attrs = [t.attributes() for t in truths]
    b0 = baseline_seconds()
    t0 = time.perf_counter()
    res = build(sc, root, cfg, attributes=attrs)
    wall = time.perf_counter() - t0
    base = (b0 + baseline_seconds()) / 2
    e = ict.correspondence_error(res)
    free = {m.name: m.landmarks for i, m in enumerate(scans) if i not in keep} or \
        {m.name: m.landmarks for m in scans}
    le = landmark_error_after_build(root, res, free)
    n_free = sum(i not in keep for i in range(len(scans)))
    return {"spread_mean": e.mean, "spread_p95": e.p95, "lm_mean": float(np.nanmean(le)),
            "lm_p95": float(np.nanpercentile(le, 95)),
            "s_per_scan": res.timings["correspond"] / n_free if n_free else 0.0, "wall": wall,
            "n_free": n_free, "baseline": base}


def correspond_only(scans, args):
    """Landmark transfer error (before any build) of the scans 1.. from scan 0, and from the
    shipped reference; seconds per scan."""
    from mmbuild.correspond import transfer as correspond

    ref = scans[0]
    rows = {}
    for label, r in (("one landmarked", ref), ("none (shipped reference)", None)):
        if r is None and not hasattr(correspond, "shipped_reference"):
            continue
        rr = correspond.shipped_reference() if r is None else r
        targets = [m.replace(landmarks=None) for m in (scans[1:] if r is not None else scans)]
        truth = [m.landmarks for m in (scans[1:] if r is not None else scans)]
        t0 = time.perf_counter()
        if args.method == "register":
            res = [correspond.register_landmarks(rr, m, **json.loads(args.kw)) for m in targets]
        else:  # as a build runs them (pairwise unless the keywords say otherwise; refined by appearance)
            kw = {"mode": "pairwise", **json.loads(args.kw)}
            res = [tr for _, tr in correspond.transfer_to_each(rr, targets, lambda m: m, **kw)]
        secs = (time.perf_counter() - t0) / len(targets)
        E = np.stack([np.linalg.norm(x.landmarks - t, axis=1) for x, t in zip(res, truth)])
        rows[label] = (E, secs)
    print(f"\nlandmark transfer alone ({args.method}), {len(scans)} scans, kw={args.kw}")
    print("| reference | landmark error mean / p95 (mm) | per-scan means | s per scan |")
    print("|---|---|---|---|")
    for label, (E, secs) in rows.items():
        per = " ".join(f"{x:.1f}" for x in E.mean(1))
        print(f"| {label} | {E.mean():.2f} / {np.percentile(E, 95):.2f} | {per} | {secs:.1f} |")


def speed(data, args):
    """Issue 12's speed target: the correspondence stage of a build without landmarks (one
    landmarked reference, the others loaded from OBJ files and registered) per 48k-60k-vertex scan."""
    from mmbuild.correspond import transfer as correspond
    from mmbuild.engine import LocalEngine
    from mmbuild.io.meshes import load_mesh
    from mmbuild.io.obj import save_mesh_obj

    n = args.n or 6
    made = hard_scans(data, n + 1, seed=args.seed, texture_size=1024, v_range=(48000, 60000))
    ref, scans = made[0][0], [m.replace(landmarks=None) for m, _ in made[1:]]
    correspond.registration_basis(ref)  # the reference's eigenpairs, once (a build's first step)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = [save_mesh_obj(Path(tmp) / f"{m.name}.obj", m) for m in scans]
        for threads, appearance in ((2, True), (2, False), (1, True)):
            b0 = baseline_seconds()
            t0 = time.perf_counter()
            correspond.transfer_to_each(ref, paths, load_mesh, mode="register", engine=LocalEngine(threads=threads),
                                        refine_appearance=None if appearance else False)
            secs = (time.perf_counter() - t0) / n
            base = (b0 + baseline_seconds()) / 2
            rows.append((threads, appearance, secs, base))
    print(f"\ncorrespondence stage per scan, {n} scans of {', '.join(str(m.n_vertices) for m in scans)} vertices "
          f"(loading included), reference of {ref.n_vertices} vertices")
    print("| threads | appearance refinement | s per scan | in baselines (sorting 2^20 doubles: ms) |")
    print("|---|---|---|---|")
    for threads, appearance, secs, base in rows:
        print(f"| {threads} | {'on' if appearance else 'off'} | {secs:.2f} | {secs / base:.0f} ({1000 * base:.0f} ms) |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=None, help="scans (default 20, quick 6)")
    ap.add_argument("--size", type=int, default=None, help="UV size (default 1024, quick 512)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--person", action="store_true", help="8 expressions of one person instead")
    ap.add_argument("--stage", choices=("build", "correspond", "speed"), default="build")
    ap.add_argument("--rows", default="all,one,none")
    ap.add_argument("--method", choices=("register", "fmaps"), default="register",
                    help="--stage correspond: register_landmarks or transfer_to_each (functional maps, "
                         "mode pairwise unless --kw says otherwise)")
    ap.add_argument("--kw", default="{}", help="JSON keyword arguments of that function (--stage correspond)")
    ap.add_argument("--config", default="{}", help="JSON BuildConfig options, e.g. {\"flow.rounds\": 1}")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("-v", action="store_true", help="log the library's info messages")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.v else logging.WARNING, format="%(name)s: %(message)s")
    if not ict.DEFAULT.is_file():
        print(f"ICT-FaceKit data not found at {ict.DEFAULT} (see ../shared/data/README.md); skipped")
        return
    if args.stage == "speed":
        return speed(ict.load_ict(ict.DEFAULT), args)
    n = args.n or (8 if args.person else (6 if args.quick else 20))
    size = args.size or (512 if args.quick else 1024)
    data = ict.load_ict(ict.DEFAULT)
    t0 = time.perf_counter()
    made = hard_scans(data, n, seed=args.seed, texture_size=min(2 * size, 2048), same_person=args.person)
    scans, truths = [m for m, _ in made], [t for _, t in made]
    print(f"{n} scans made in {time.perf_counter() - t0:.0f} s: vertices "
          f"{', '.join(str(m.n_vertices) for m in scans)}")
    if args.stage == "correspond":
        return correspond_only(scans, args)
    cfg = BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256, **json.loads(args.config)})
    rows = [r.strip() for r in args.rows.split(",")]
    plan = {"all": ("all landmarked", set(range(n))), "one": ("one landmarked", {0}), "none": ("none", set())}
    if args.person:
        plan = {"all": ("all landmarked", set(range(n))), "one": ("neutral landmarked (registration)", {0}),
                "maps": ("neutral landmarked, functional maps", {0}),
                "fm": ("neutral landmarked, maps + feature_matches", {0}),
                "gmds": ("neutral landmarked, maps + GMDS", {0}), "none": ("none (the shipped reference)", set())}
        rows = ["all", "one", "maps", "gmds", "fm"] if args.rows == "all,one,none" else rows
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for r in rows:
            label, keep = plan[r]
            c = (cfg.replace({"align.feature_matches": True, "correspond.mode": "pairwise"}) if r == "fm"
                 else cfg.replace({"correspond.mode": "gmds"}) if r == "gmds"
                 else cfg.replace({"correspond.mode": "pairwise"}) if r == "maps" else cfg)
            try:
                results[label] = run_build(scans, truths, root / r, c, keep)
            except Exception as exc:  # a row that cannot be built is reported, not fatal
                print(f"{label}: failed ({type(exc).__name__}: {exc})")
    what = "8 expressions of one ICT person" if args.person else f"{n} ICT-FaceKit people"
    print(f"\n{what}, 8k-60k vertices, ≤20° any axis + ≤50 mm, 0.1-0.3 mm noise, per-person tone, {size}²")
    print("| landmarks | spread mean / p95 (mm) | landmark error after build mean / p95 (mm) | "
          "correspondence s per scan (in baselines of sorting 2^20 doubles) |")
    print("|---|---|---|---|")
    base = results.get("all landmarked")
    for label, r in results.items():
        ratio = f" ({r['spread_mean'] / base['spread_mean']:.2f}×)" if base and r is not base else ""
        print(f"| {label} | {r['spread_mean']:.2f} / {r['spread_p95']:.2f}{ratio} | {r['lm_mean']:.2f} / "
              f"{r['lm_p95']:.2f} | {r['s_per_scan']:.1f} ({r['n_free']} scans; "
              f"{r['s_per_scan'] / r['baseline']:.0f} × {1000 * r['baseline']:.0f} ms) |")


if __name__ == "__main__":
    main()
