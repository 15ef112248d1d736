"""The ``mmbuild`` command line: one subcommand per stage.

    mmbuild unwrap SCAN... -o OUT [--projection cylindrical|spherical] [--size 1024]
    mmbuild synth -o OUT [-n 5] [--vertices 30000]   # write built-in synthetic scans
    mmbuild build SCANS_DIR -o OUT [--config build.toml]
    mmbuild correspond SCANS_DIR -o OUT              # functional-map landmarks
    mmbuild fit MODEL_DIR SCAN... -o OUT              # fit a built model to new scans
    mmbuild demo -o OUT                              # synthetic scans -> model
    mmbuild bench [--quick]                          # timing table of every stage
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("mmbuild.cli")


def _progress(iterable, desc: str, total=None, quiet=False):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, disable=quiet, unit="scan", dynamic_ncols=True)


def _write_failed(out: Path, failed: list) -> None:
    from mmbuild.io import save_json

    path = out / "failed.json"
    if failed:
        save_json(path, failed)
    elif path.exists():
        path.unlink()


def unwrap_files(paths, out, *, projection="cylindrical", size=1024, orientation="auto",
                 texture=None, flip_v=False, quiet=False) -> tuple[list, list]:
    """Unwrap scan files into ``out``; returns (written json paths, failures)."""
    from mmbuild.io import load_mesh
    from mmbuild.mesh import MmbuildError
    from mmbuild.rasterise import UVRasteriser
    from mmbuild.uvmap import save_uv_images, unwrap_scan

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done, failed = [], []
    with UVRasteriser() as rast:
        for p in _progress(paths, "unwrap", quiet=quiet):
            try:
                mesh = load_mesh(p, texture=texture, flip_v=flip_v)
                images = unwrap_scan(mesh, projection=projection, size=size, orientation=orientation,
                                     rasteriser=rast)
                files = save_uv_images(out, images)
                done.append(files["json"])
                log.info("%s: %.1f%% covered, %.2f%% folded", p, 100 * images.mask.mean(),
                         100 * images.fold_fraction)
            except (MmbuildError, ValueError, OSError) as exc:
                log.error("skipping %s: %s", p, exc)
                failed.append({"scan": str(p), "error": str(exc)})
    _write_failed(out, failed)
    return done, failed


def _cmd_unwrap(args) -> int:
    done, failed = unwrap_files(args.scans, args.output, projection=args.projection, size=args.size,
                                orientation=args.orientation, texture=args.texture, flip_v=args.flip_v,
                                quiet=args.quiet)
    print(f"unwrapped {len(done)} scan(s) into {args.output}" +
          (f"; {len(failed)} failed (see {Path(args.output) / 'failed.json'})" if failed else ""))
    return 0 if done or not failed else 1


def write_synthetic(out, *, n=5, n_vertices=30000, seed=0, mouth_hole=False, noise_mm=0.0,
                    atlas="shuffled", quiet=False) -> list:
    """Write ``n`` built-in synthetic scans (OBJ + MTL + PNG + landmarks + ground truth)."""
    import numpy as np

    from mmbuild.io import save_landmarks, save_mesh_obj
    from mmbuild.synth import make_face

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    paths = []
    for i in _progress(range(n), "synth", quiet=quiet):
        face = make_face(identity=rng.standard_normal(10) if i else None, n_vertices=n_vertices,
                         mouth_hole=mouth_hole, noise_mm=noise_mm, pose="random",
                         seed=int(rng.integers(2**31)), atlas=atlas)
        name = f"face_{i:03d}"
        mesh = face.mesh.replace(name=name)
        obj = out / f"{name}.obj"
        save_mesh_obj(obj, mesh)
        save_landmarks(out / f"{name}.ljson", mesh.landmarks)
        np.save(out / f"{name}.gt_st.npy", face.st)
        paths.append(obj)
    return paths


def _cmd_synth(args) -> int:
    paths = write_synthetic(args.output, n=args.n, n_vertices=args.vertices, seed=args.seed,
                            mouth_hole=args.mouth_hole, noise_mm=args.noise, quiet=args.quiet)
    print(f"wrote {len(paths)} synthetic scan(s) into {args.output}")
    return 0


def _cmd_demo(args) -> int:
    """Synthetic textured, landmarked scans on disk -> the whole build -> model files."""
    from mmbuild.pipeline import BuildConfig, build, discover_scans

    out = Path(args.output)
    t0 = time.perf_counter()
    write_synthetic(out / "scans", n=args.n, n_vertices=args.vertices, seed=args.seed, quiet=args.quiet)
    cfg = BuildConfig(size=args.size, template_spacing=args.size / 256)
    res = build(discover_scans(out / "scans"), out / "model", cfg, progress=not args.quiet)
    print(f"demo: {args.n} synthetic scans in {out / 'scans'} -> model in {out / 'model'} "
          f"({time.perf_counter() - t0:.1f} s)")
    _report_build(res, out / "model")
    return 0


def _build_config(args):
    """Resolve the build configuration: defaults < TOML file < command-line flags."""
    import tomllib

    from mmbuild.mesh import InputError
    from mmbuild.pipeline import BuildConfig

    opts = {}
    if args.config is not None:
        try:
            opts = tomllib.loads(Path(args.config).read_text())
        except FileNotFoundError:
            raise InputError(args.config, "configuration file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(args.config, f"is not valid TOML ({exc})") from None
        opts = opts.get("build", opts)
    for key in ("projection", "size", "flow_rounds", "template_spacing", "n_components", "variance_fraction",
                "template", "feature_matches"):
        val = getattr(args, key, None)
        if val is not None:
            opts[key] = val
    if args.no_flow:
        opts["flow"] = False
    return BuildConfig.from_dict(opts, source=args.config or "command line")


def _report_build(res, out: Path) -> None:
    m = res.model
    print(f"model: {len(res.names)} scans, template {res.template.n_vertices} vertices / "
          f"{len(res.template.faces)} faces, {m.shape_components.shape[0]} shape and "
          f"{m.color_components.shape[0]} colour components -> {out / 'model.h5'}")
    print("stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()) +
          f"; peak memory {res.peak_memory_mb:.0f} MB")
    if res.failed:
        print(f"{len(res.failed)} scan(s) failed and were skipped: see {out / 'failed.json'}")


def _cmd_build(args) -> int:
    from mmbuild.pipeline import build, discover_scans

    cfg = _build_config(args)
    res = build(discover_scans(args.scans_dir), args.output, cfg, progress=not args.quiet)
    _report_build(res, Path(args.output))
    return 0


def _cmd_correspond(args) -> int:
    """Functional maps from the first landmarked scan to every scan without landmarks."""
    from mmbuild.correspond import spectrum, transfer_landmarks
    from mmbuild.io import find_landmarks, load_mesh, save_landmarks
    from mmbuild.pipeline import discover_scans

    scans = discover_scans(args.scans_dir)
    refs = [p for p in scans if find_landmarks(p) is not None]
    if not refs:
        print(f"mmbuild: error: no scan in {args.scans_dir} has landmarks (one landmarked reference is needed)",
              file=sys.stderr)
        return 2
    ref_path = refs[0]
    todo = [p for p in scans if p not in refs] if not args.all else [p for p in scans if p != ref_path]
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    ref = load_mesh(ref_path)
    cache = out / "eigenbasis"
    meshes = [load_mesh(p, landmarks=False) for p in _progress(todo, "load", quiet=args.quiet)]
    specs = [spectrum(m, cache_dir=cache) for m in _progress([ref] + meshes, "spectra", quiet=args.quiet)]
    mode = "groupwise" if args.groupwise else "pairwise"
    if mode == "groupwise":
        res = transfer_landmarks(ref, meshes, k=args.k, mode=mode, orthonormal=args.orthonormal,
                                 refine=args.refine, spectra=specs)
    else:
        res = []
        for m, sp in _progress(list(zip(meshes, specs[1:])), "maps", quiet=args.quiet):
            res += transfer_landmarks(ref, [m], k=args.k, refine=args.refine, spectra=[specs[0], sp])
    from mmbuild.io import save_npy

    for p, r in zip(todo, res):
        save_landmarks(out / f"{p.stem}.ljson", r.landmarks)
        save_npy(out / f"{p.stem}.fmap.npy", r.C_rs)
        save_npy(out / f"{p.stem}.p2p.npy", r.p2p_rs)
    print(f"{mode} functional maps from {ref_path.name} to {len(todo)} scan(s): landmarks (.ljson), "
          f"maps C_rs (.fmap.npy) and point maps p2p_rs (.p2p.npy) in {out}")
    return 0


def _cmd_fit(args) -> int:
    """Fit a built model to new landmarked scans."""
    import numpy as np

    from mmbuild.export import load_statismo
    from mmbuild.fit import fit_scan, load_reference
    from mmbuild.io import load_mesh, save_mesh_ply
    from mmbuild.mesh import MmbuildError
    from mmbuild.rasterise import UVRasteriser
    from mmbuild.io import save_json

    model_dir = Path(args.model_dir)
    model = load_statismo(model_dir / "model.h5")
    ref = load_reference(model_dir)
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    failed = []
    with UVRasteriser() as rast:
        for p in _progress(args.scans, "fit", quiet=args.quiet):
            try:
                res = fit_scan(model, ref, load_mesh(p, texture=args.texture), rasteriser=rast)
            except (MmbuildError, ValueError, OSError) as exc:
                log.error("skipping %s: %s", p, exc)
                failed.append({"scan": str(p), "error": str(exc)})
                continue
            stem = Path(p).stem
            cols = None if res.colors is None else np.clip(res.colors, 0, 1)
            save_mesh_ply(out / f"{stem}.fit.ply", res.vertices, model.faces, colors=cols)
            save_json(out / f"{stem}.fit.json", {
                "scan": str(p), "rms": res.rms, "coverage": float(res.present.mean()),
                "alpha": res.alpha.tolist(), "beta": None if res.beta is None else res.beta.tolist()})
            print(f"{p}: rms {res.rms:.3f}, {100 * res.present.mean():.1f}% of the template covered")
    _write_failed(out, failed)
    return 0 if len(failed) < len(args.scans) else 1


def _cmd_bench(args) -> int:
    from mmbuild.bench import run_bench

    print(run_bench(quick=args.quick, sizes=args.sizes, vertices=args.vertices, builds=args.builds))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from mmbuild import __version__

    p = argparse.ArgumentParser(prog="mmbuild", description="Build 3D morphable models from textured "
                                "face scans by UV-space image warping.")
    p.add_argument("--version", action="version", version=f"mmbuild {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True)

    u = sub.add_parser("unwrap", help="scans -> contiguous UV shape/normal/mask/texture images")
    u.add_argument("scans", nargs="+", type=Path, help="mesh files (OBJ, PLY, GLB/glTF, OFF)")
    u.add_argument("-o", "--output", type=Path, required=True)
    u.add_argument("--projection", choices=("cylindrical", "spherical"), default="cylindrical")
    u.add_argument("--size", type=int, default=1024, help="UV image size in pixels (square)")
    u.add_argument("--orientation", choices=("auto", "procrustes", "keep", "pca"), default="auto",
                   help="auto: Procrustes onto the canonical 68 landmarks when present, else keep")
    u.add_argument("--texture", type=Path, default=None, help="texture image for scans without one")
    u.add_argument("--flip-v", action="store_true",
                   help="flip texture v (files whose UVs break their format's convention, e.g. "
                        "the LeePerrySmith GLB)")
    u.set_defaults(func=_cmd_unwrap)

    s = sub.add_parser("synth", help="write built-in synthetic textured faces with landmarks")
    s.add_argument("-o", "--output", type=Path, required=True)
    s.add_argument("-n", type=int, default=5)
    s.add_argument("--vertices", type=int, default=30000)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--mouth-hole", action="store_true")
    s.add_argument("--noise", type=float, default=0.0, help="normal noise in mm")
    s.set_defaults(func=_cmd_synth)

    d = sub.add_parser("demo", help="run the pipeline on built-in synthetic faces")
    d.add_argument("-o", "--output", type=Path, default=Path("demo_out"))
    d.add_argument("-n", type=int, default=10)
    d.add_argument("--vertices", type=int, default=20000)
    d.add_argument("--size", type=int, default=512)
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=_cmd_demo)

    bd = sub.add_parser("build", help="a folder of landmarked textured scans -> morphable model")
    bd.add_argument("scans_dir", type=Path)
    bd.add_argument("-o", "--output", type=Path, required=True)
    bd.add_argument("--config", type=Path, default=None, help="TOML file with any BuildConfig option")
    bd.add_argument("--projection", choices=("cylindrical", "spherical"), default=None)
    bd.add_argument("--size", type=int, default=None, help="UV image size (default 1024)")
    bd.add_argument("--flow-rounds", dest="flow_rounds", type=int, default=None)
    bd.add_argument("--no-flow", action="store_true", help="TPS alignment only")
    bd.add_argument("--template-spacing", dest="template_spacing", type=float, default=None,
                    help="template grid step in UV pixels")
    bd.add_argument("--template", type=str, default=None,
                    help="template mesh (with landmarks) whose topology the model takes")
    bd.add_argument("--feature-matches", dest="feature_matches", action="store_true", default=None,
                    help="SIFT feature matches with the landmarked reference as extra TPS control points "
                         "for scans landmarked by functional maps (several scans of one person)")
    bd.add_argument("--n-components", dest="n_components", type=int, default=None)
    bd.add_argument("--variance-fraction", dest="variance_fraction", type=float, default=None)
    bd.set_defaults(func=_cmd_build)

    co = sub.add_parser("correspond", help="functional-map landmarks for scans without landmarks")
    co.add_argument("scans_dir", type=Path)
    co.add_argument("-o", "--output", type=Path, required=True)
    g = co.add_mutually_exclusive_group()
    g.add_argument("--pairwise", action="store_true", help="each scan against the reference (default)")
    g.add_argument("--groupwise", action="store_true", help="cycle-consistent maps over all scans")
    co.add_argument("--orthonormal", action="store_true", help="orthonormal groupwise maps")
    co.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                    help="ZoomOut refinement (default: on)")
    co.add_argument("--k", type=int, default=30, help="functional map size")
    co.add_argument("--all", action="store_true", help="also map the other landmarked scans")
    co.set_defaults(func=_cmd_correspond)

    ft = sub.add_parser("fit", help="fit a built model to new landmarked scans")
    ft.add_argument("model_dir", type=Path, help="a build output folder (model.h5 + template.npz)")
    ft.add_argument("scans", nargs="+", type=Path)
    ft.add_argument("-o", "--output", type=Path, required=True)
    ft.add_argument("--texture", type=Path, default=None)
    ft.set_defaults(func=_cmd_fit)

    b = sub.add_parser("bench", help="print a timing table of the pipeline stages")
    b.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    b.add_argument("--sizes", type=int, nargs="+", default=None)
    b.add_argument("--vertices", type=int, nargs="+", default=None)
    b.add_argument("--builds", type=int, nargs="*", default=None,
                   help="whole builds of this many synthetic scans (default 20 100; none: skip)")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - a CLI reports, it does not trace back
        from mmbuild.mesh import MmbuildError

        if isinstance(exc, (MmbuildError, FileNotFoundError)) and not args.verbose:
            print(f"mmbuild: error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
