"""The ``mmbuild`` command line: one subcommand per stage.

    mmbuild unwrap SCAN... -o OUT [--projection capsule|cylindrical|spherical] [--size 1024]
    mmbuild synth -o OUT [-n 5] [--vertices 30000]   # write built-in synthetic scans
    mmbuild build SCANS_DIR -o OUT [--config build.toml]
    mmbuild correspond SCANS_DIR -o OUT              # landmarks for unlandmarked scans
    mmbuild fit MODEL_DIR SCAN... -o OUT              # fit a built model to new scans (robust ICP)
    mmbuild demo -o OUT                              # synthetic scans -> model
    mmbuild bench [--quick]                          # timing table of every stage
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from mmbuild.errors import InputError
from mmbuild.io.files import write_failed

log = logging.getLogger("mmbuild.cli")


def _progress(iterable, desc: str, quiet=False):
    from mmbuild.progress import progress

    return progress(not quiet)(iterable, desc=desc)


def output_folder(path) -> Path:
    """Create (if needed) and return a writable output folder, or raise an InputError naming it."""
    import os

    from mmbuild.errors import InputError

    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError(out, "exists and is not a folder (-o/--output must name a folder)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot be created ({exc.strerror or exc})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(out, "is not writable")
    return out


def mesh_paths(paths) -> list:
    """The mesh files among ``paths`` (a shell glob also matches sidecars: those are skipped)."""
    from mmbuild.io import LANDMARK_SIDECAR_SUFFIXES, MESH_SUFFIXES

    keep = []
    for p in map(Path, paths):
        if p.suffix.lower() in MESH_SUFFIXES or p.is_dir():
            keep.append(p)
        elif p.name.lower().endswith(LANDMARK_SIDECAR_SUFFIXES + (".mtl", ".png", ".jpg", ".jpeg", ".exr", ".tif",
                                                                   ".tiff", ".json", ".csv", ".toml", ".npz")):
            log.info("%s: not a mesh file; skipped", p)
        else:
            keep.append(p)  # an unknown suffix: the loader says what is wrong with it
    return keep


def unwrap_files(paths, out, *, projection="cylindrical", size=1024, orientation="auto",
                 texture=None, flip_v=None, allow_outside=False, quiet=False) -> tuple[list, list]:
    """Unwrap scan files into ``out``; returns (written json paths, failures)."""
    from mmbuild.errors import SCAN_FAULTS
    from mmbuild.io import load_mesh
    from mmbuild.io.checks import check_scan
    from mmbuild.io.scans import find_texture
    from mmbuild.uv.rasterise import UVRasteriser
    from mmbuild.uv.scan import save_uv_images, unwrap_scan

    out = output_folder(out)
    done, failed = [], []
    with UVRasteriser() as rast:
        for p in _progress(paths, "unwrap", quiet=quiet):
            try:
                mesh = load_mesh(p, texture=texture, flip_v=flip_v, allow_outside=allow_outside,
                                 fallback_texture=None if texture is not None else find_texture(p))
                mesh = check_scan(mesh, n_landmarks=68, units=None)[0]
                images = unwrap_scan(mesh, projection=projection, size=size, orientation=orientation,
                                     rasteriser=rast)
                if not images.mask.any():
                    raise InputError(p, "covers no pixel of the UV image (landmarks or placement wrong?)")
                files = save_uv_images(out, images)
                done.append(files["json"])
                log.info("%s: %.1f%% covered, %.2f%% folded", p, 100 * images.mask.mean(),
                         100 * images.fold_fraction)
            except SCAN_FAULTS as exc:
                log.error("skipping %s", exc if str(p) in str(exc) else f"{p}: {exc}")
                failed.append({"scan": str(p), "error": str(exc)})
    write_failed(out, failed)
    return done, failed


def _cmd_unwrap(args) -> int:
    from mmbuild.errors import InputError

    paths = mesh_paths(args.scans)
    if not paths:
        raise InputError(args.scans[0], "no mesh files among the arguments (OBJ, PLY, GLB/glTF, OFF)")
    done, failed = unwrap_files(paths, args.output, projection=args.projection, size=args.size,
                                orientation=args.orientation, texture=args.texture, flip_v=args.flip_v,
                                allow_outside=args.allow_outside_paths, quiet=args.quiet)
    print(f"unwrapped {len(done)} scan(s) into {args.output}" +
          (f"; {len(failed)} failed (see {Path(args.output) / 'failed.json'})" if failed else ""))
    return 0 if not failed else 1


def _cmd_synth(args) -> int:
    from mmbuild.datasets.folders import write_synthetic

    output_folder(args.output)
    paths = write_synthetic(args.output, n=args.n, n_vertices=args.vertices, seed=args.seed,
                            mouth_hole=args.mouth_hole, noise_mm=args.noise, quiet=args.quiet)
    print(f"wrote {len(paths)} synthetic scan(s) into {args.output}")
    return 0


def _cmd_demo(args) -> int:
    """Synthetic textured, landmarked scans on disk -> the whole build -> model files."""
    from mmbuild.build import BuildConfig, build
    from mmbuild.datasets.folders import write_synthetic
    from mmbuild.io.scans import discover_scans

    out = output_folder(args.output)
    t0 = time.perf_counter()
    write_synthetic(out / "scans", n=args.n, n_vertices=args.vertices, seed=args.seed, quiet=args.quiet)
    cfg = BuildConfig.from_dict({"uv.size": args.size, "template.spacing": args.size / 256})
    res = build(discover_scans(out / "scans"), out / "model", cfg, progress=not args.quiet)
    print(f"demo: {args.n} synthetic scans in {out / 'scans'} -> model in {out / 'model'} "
          f"({time.perf_counter() - t0:.1f} s)")
    _report_build(res, out / "model")
    return 0


def _build_config(args):
    """Resolve the build configuration: defaults < TOML file < command-line flags."""
    import tomllib

    from mmbuild.build import BuildConfig

    opts = {}
    if args.config is not None:
        try:
            opts = tomllib.loads(Path(args.config).read_bytes().decode("utf-8"))
        except FileNotFoundError:
            raise InputError(args.config, "configuration file not found") from None
        except IsADirectoryError:
            raise InputError(args.config, "is a folder, not a TOML file") from None
        except UnicodeDecodeError:
            raise InputError(args.config, "is not a UTF-8 text file") from None
        except tomllib.TOMLDecodeError as exc:
            raise InputError(args.config, f"is not valid TOML ({exc})") from None
    flags = {"projection": "uv.projection", "size": "uv.size", "flow_rounds": "flow.rounds",
             "template_spacing": "template.spacing", "n_components": "model.n_components",
             "variance_fraction": "model.variance_fraction", "template": "template.mesh",
             "feature_matches": "align.feature_matches", "units": "input.units",
             "allow_outside_paths": "input.allow_outside_paths", "correspond": "correspond.mode"}
    for flag, key in flags.items():
        val = getattr(args, flag, None)
        if val is not None:
            opts[key] = val
    if args.no_flow:
        opts["flow.enabled"] = False
    return BuildConfig.from_dict(opts, source=args.config or "command line")


def _report_build(res, out: Path) -> None:
    m = res.model
    print(f"model: {len(res.names)} scans, template {res.template.n_vertices} vertices / "
          f"{len(res.template.faces)} faces, {m.shape_components.shape[0]} shape and "
          f"{m.color_components.shape[0]} colour components"
          + (f", {m.n_expression_components} expression components" if m.has_expression else "")
          + f" -> {out / 'model.h5'}")
    print("stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in res.timings.items()) +
          f"; peak memory {res.peak_memory_mb:.0f} MB")
    if res.failed:
        print(f"{len(res.failed)} scan(s) failed and were skipped: see {out / 'failed.json'}")
    if (out / "report" / "index.html").is_file():
        print(f"report (model explorer, renders, scans): {out / 'report' / 'index.html'}")


def _cmd_build(args) -> int:
    from mmbuild.build import build
    from mmbuild.engine import start_engine
    from mmbuild.io.scans import discover_scans
    from mmbuild.progress import progress

    cfg = _build_config(args)  # a bad option is refused before any scan is read
    out = output_folder(args.output)
    scans = discover_scans(args.scans_dir)
    engine = start_engine(workers=args.workers, scheduler=args.scheduler, progress=progress(not args.quiet))
    try:
        if getattr(engine, "dashboard_link", None):
            print(f"Dask: {engine.workers} worker(s), dashboard {engine.dashboard_link}", flush=True)
        res = build(scans, out, cfg, progress=not args.quiet, engine=engine)
    finally:
        engine.close()
    _report_build(res, Path(args.output))
    return 0


def _cmd_correspond(args) -> int:
    """Landmarks from the first landmarked scan (or the shipped reference) to every scan without."""
    from mmbuild.correspond.transfer import (SHIPPED_REFERENCE_NAME, STEPPING_STONE_MIN, shipped_reference,
                                             transfer_to_each)
    from mmbuild.errors import SCAN_FAULTS
    from mmbuild.io import save_landmarks, save_npy
    from mmbuild.io.checks import check_scan
    from mmbuild.io.scans import discover_scans, has_landmarks, load_source
    from mmbuild.progress import progress

    scans = discover_scans(args.scans_dir)
    out = output_folder(args.output)
    failed = []

    def skip(src, exc):
        log.error("skipping %s: %s", src.path, exc)
        failed.append({"scan": str(src.path), "error": str(exc)})

    marked = {}
    for src in scans:
        try:
            marked[src.path] = has_landmarks(src)
        except SCAN_FAULTS as exc:
            skip(src, exc)
    ref = ref_src = None
    for src in (s for s in scans if marked.get(s.path)):
        try:
            ref = check_scan(load_source(src), n_landmarks=68, units=None)[0]
            ref_src = src
            break
        except SCAN_FAULTS as exc:
            skip(src, exc)
    method = args.method
    if method != "fmaps" and (args.groupwise or args.orthonormal):
        raise InputError("--method", f"{method} works scan by scan: --groupwise / --orthonormal need --method fmaps")
    if ref is None:
        if any(marked.values()):
            write_failed(out, failed)
            raise InputError(args.scans_dir, "no landmarked scan in it is usable (one landmarked reference is needed)")
        ref = shipped_reference()
        log.info("no scan has landmarks: landmarks from the shipped reference %s", SHIPPED_REFERENCE_NAME)
        if method != "register":
            log.warning("the shipped reference is registered onto the scans (--method %s needs a landmarked scan)",
                        method)
            method = "register"
    ref_label = ref_src.path.name if ref_src is not None else f"the shipped reference {SHIPPED_REFERENCE_NAME}"
    todo = [s for s in scans if s.path in marked and s is not ref_src and (args.all or not marked[s.path])]

    def load(src):
        return check_scan(load_source(src, landmarks=False), n_landmarks=None, units=None)[0]

    first = []
    if ref_src is None and method == "register" and len(todo) >= STEPPING_STONE_MIN:
        ref, first, todo, via = _cli_stepping_stone(todo, load, out / "eigenbasis", skip,
                                                    color_weight=args.color_weight, shape_weight=args.shape_weight,
                                                    refine_appearance=None if args.appearance else False)
        if via is not None:
            ref_label = f"{via} (its landmarks from {ref_label})"
    done = first + transfer_to_each(ref, todo, load, k=args.k, mode="register" if method == "register" else
                            "groupwise" if args.groupwise else "pairwise",
                            orthonormal=args.orthonormal, refine=args.refine, gmds=method == "gmds",
                            cache_dir=out / "eigenbasis", progress=progress(not args.quiet), on_fault=skip,
                            color_weight=args.color_weight, shape_weight=args.shape_weight,
                            refine_appearance=None if args.appearance else False)
    mode = ("pairwise functional maps + GMDS" if method == "gmds" else "registration" if method == "register"
            else f"{'groupwise' if args.groupwise else 'pairwise'} functional maps")
    for src, r in done:
        save_landmarks(out / f"{src.name}.ljson", r.landmarks)
        if r.C_rs is not None:
            save_npy(out / f"{src.name}.fmap.npy", r.C_rs)
        save_npy(out / f"{src.name}.p2p.npy", r.p2p_rs)
    write_failed(out, failed)
    maps = "" if method == "register" else "maps C_rs (.fmap.npy) and "
    print(f"{mode} from {ref_label} to {len(done)} scan(s): landmarks (.ljson), "
          f"{maps}point maps p2p_rs (.p2p.npy) in {out}" +
          (f"; {len(failed)} failed (see {out / 'failed.json'})" if failed else ""))
    return 0 if done or not todo else 1


def _cli_stepping_stone(todo: list, load, cache_dir, skip, *, color_weight: float, shape_weight: float,
                        refine_appearance: bool | None):
    """The build's stepping stone (:func:`mmbuild.correspond.transfer.try_stepping_stone`) for
    ``mmbuild correspond``: returns (reference, [(src, transfer)] done, scans left, the stone's
    name or ``None``)."""
    from mmbuild.correspond.transfer import shipped_reference, transfer_to_each, try_stepping_stone

    shipped = shipped_reference()
    a, b = todo[0], todo[1]
    first = transfer_to_each(shipped, [a], load, mode="register", cache_dir=cache_dir, on_fault=skip,
                             color_weight=color_weight)
    if not first:
        return shipped, [], todo[1:], None
    st = try_stepping_stone(load(a).replace(landmarks=first[0][1].landmarks), lambda: load(b), b.name,
                            cache_dir=cache_dir, color_weight=color_weight, shape_weight=shape_weight,
                            refine_appearance=refine_appearance)
    if st is None:
        return shipped, first, todo[1:], None
    return st.reference, first + [(b, st.second)], todo[2:], (a.path.name if st.used else None)


def _cmd_fit(args) -> int:
    """Fit a built model to new scans (robust ICP under the model prior)."""
    import numpy as np

    from mmbuild.errors import SCAN_FAULTS
    from mmbuild.io import load_mesh, save_json, save_mesh_ply
    from mmbuild.io.checks import check_scan
    from mmbuild.model.export import load_statismo
    from mmbuild.model.fit import load_reference
    from mmbuild.model.icp import fit_surface
    from mmbuild.report import fit_renders, write_fit_report
    from mmbuild.uv.rasterise import UVRasteriser

    model_dir = Path(args.model_dir)
    if not model_dir.is_dir():
        raise InputError(model_dir, "is not a build output folder")
    model = load_statismo(model_dir / "model.h5")
    lm_idx = model.landmark_indices
    if lm_idx is None and (model_dir / "template.npz").is_file():
        lm_idx = load_reference(model_dir).template.landmark_indices
    out = output_folder(args.output)
    failed, rows = [], []
    scans = mesh_paths(args.scans)
    with UVRasteriser() as rast:
        for p in _progress(scans, "fit", quiet=args.quiet):
            try:
                mesh = check_scan(load_mesh(p, texture=args.texture), n_landmarks=68, units=args.units)[0]
                if args.ignore_landmarks:
                    mesh = mesh.replace(landmarks=None)
                res = fit_surface(model, mesh, landmark_indices=lm_idx, refine=args.refine,
                                  landmark_sigma=args.landmark_sigma, min_coverage=args.min_coverage)
            except SCAN_FAULTS as exc:
                log.error("skipping %s", exc if str(p) in str(exc) else f"{p}: {exc}")
                failed.append({"scan": str(p), "error": str(exc)})
                continue
            stem = Path(p).stem
            cols = None if res.colors is None else np.clip(res.colors, 0, 1)
            save_mesh_ply(out / f"{stem}.fit.ply", res.vertices, model.faces, colors=cols)
            if res.refined is not None:
                save_mesh_ply(out / f"{stem}.refined.ply", res.refined, model.faces, colors=cols)
            rows.append(fit_renders(model, mesh.replace(name=stem), res, out / "renders", rasteriser=rast))
            save_json(out / f"{stem}.fit.json", {
                "scan": str(p), "rms_mm": res.rms, "mean_distance_mm": res.mean_distance,
                "coverage": res.coverage, "landmark_rms_mm": res.landmark_rms, "iterations": res.iterations,
                "rotation": res.pose.rotation.tolist(), "scale": res.pose.scale,
                "translation": res.pose.translation.tolist(), "alpha": res.alpha.tolist(),
                "gamma": res.gamma.tolist(), "beta": None if res.beta is None else res.beta.tolist()})
            print(f"{p}: rms {res.rms:.3f} mm to the scan surface, {100 * res.coverage:.1f}% of the model "
                  "matched" + ("" if res.landmark_rms is None else f", landmarks {res.landmark_rms:.2f} mm"))
    write_failed(out, failed)
    page = write_fit_report(out, rows, failed)
    print(f"fits of {len(rows)} scan(s): {page}")
    return 0 if not failed else 1


def _cmd_evaluate(args) -> int:
    """Compactness, generalisation and specificity of a built model -> metrics.json."""
    from mmbuild.io import save_json
    from mmbuild.model.evaluate import evaluate_build
    from mmbuild.report import metrics_png

    m = evaluate_build(args.model_dir, max_components=args.max_components, n_samples=args.samples)
    out = output_folder(args.output or args.model_dir)
    save_json(out / "metrics.json", m.to_dict())
    metrics_png(m.to_dict(), out / "metrics.png")
    s = m.shape
    print(f"{m.n_scans} scans, {100 * m.vertex_share:.0f}% of the template in every scan; shape, k = 1..{s.k[-1]}:")
    for k in sorted({1, min(5, int(s.k[-1])), int(s.k[-1])}):
        i = k - 1
        print(f"  k={k}: compactness {s.compactness[i]:.3f}, generalisation {s.generalisation[i]:.3f} mm, "
              f"specificity {s.specificity[i]:.3f} mm")
    if m.texture_consistency:
        print(f"  texture consistency (colour variance within a subject): {m.texture_consistency['mean']:.2e}")
    print(f"-> {out / 'metrics.json'}, {out / 'metrics.png'}")
    return 0


def _load_registered(path):
    """A registered mesh (PLY of a build's ``correspondence/``): vertices, faces, colours."""
    from mmbuild.io import load_mesh

    m = load_mesh(path, landmarks=False)
    if m.vertex_colors is None:
        raise InputError(path, "has no vertex colours (registered meshes of a build carry them)")
    return m


def _write_result(out: Path, stem: str, vertices, faces, colors, rast) -> None:
    import numpy as np

    from mmbuild.io import save_mesh_ply, write_image
    from mmbuild.uv.render import render_mesh

    cols = None if colors is None else np.clip(colors, 0.0, 1.0)
    save_mesh_ply(out / f"{stem}.ply", vertices, faces, colors=cols)
    write_image(out / f"{stem}.png", render_mesh(vertices, faces, cols, size=512, rasteriser=rast)[..., :3])


def _cmd_morph(args) -> int:
    """Shape + texture interpolation (and exaggeration) between two registered meshes."""
    from mmbuild.model.morph import morph
    from mmbuild.uv.rasterise import UVRasteriser

    a, b = _load_registered(args.a), _load_registered(args.b)
    if a.n_vertices != b.n_vertices:
        raise InputError(args.b, f"has {b.n_vertices} vertices, {args.a} has {a.n_vertices}: registered meshes "
                                 "of one build are needed")
    out = output_folder(args.output)
    results = morph(a.vertices, b.vertices, args.weights, colors_a=a.vertex_colors, colors_b=b.vertex_colors)
    with UVRasteriser() as rast:
        for w, (v, c) in zip(args.weights, results):
            _write_result(out, f"morph_{w:g}", v, a.faces, c, rast)
    weights = " ".join(f"{w:g}" for w in args.weights)
    print(f"{len(results)} morph(s) between {args.a.name} and {args.b.name} (weights {weights})"
          f" -> {out} (.ply + shaded .png)")
    return 0


def _cmd_transfer(args) -> int:
    """Texture transfer: each destination's geometry with the source's colours."""
    from mmbuild.model.morph import transfer_colors
    from mmbuild.uv.rasterise import UVRasteriser

    src = _load_registered(args.src)
    out = output_folder(args.output)
    with UVRasteriser() as rast:
        for p in args.dst:
            dst = _load_registered(p)
            v, c = transfer_colors(src.vertex_colors, dst.vertices)
            _write_result(out, f"{Path(p).stem}_with_{Path(args.src).stem}", v, dst.faces, c, rast)
    print(f"colours of {args.src.name} on {len(args.dst)} mesh(es) -> {out} (.ply + shaded .png)")
    return 0


def _cmd_transfer_expression(args) -> int:
    """Expression transfer: the source subject's expression on each destination neutral."""
    from mmbuild.model.morph import transfer_expression
    from mmbuild.uv.rasterise import UVRasteriser

    neutral, expr = _load_registered(args.neutral), _load_registered(args.expression)
    out = output_folder(args.output)
    with UVRasteriser() as rast:
        for p in args.dst:
            dst = _load_registered(p)
            if dst.n_vertices != neutral.n_vertices or expr.n_vertices != neutral.n_vertices:
                raise InputError(p, "registered meshes of one build are needed (vertex counts differ)")
            v = transfer_expression(neutral.vertices, expr.vertices, dst.vertices)
            _write_result(out, f"{Path(p).stem}_with_{Path(args.expression).stem}", v, dst.faces,
                          dst.vertex_colors, rast)
    print(f"expression of {args.expression.name} (neutral {args.neutral.name}) on {len(args.dst)} mesh(es) -> {out} "
          f"(.ply + shaded .png)")
    return 0


def _cmd_report(args) -> int:
    """Write a build's HTML report."""
    from mmbuild.report import write_report

    page = write_report(args.model_dir, out=args.output)
    print(f"report -> {page} (open it in a browser; it works offline)")
    return 0


def _cmd_export(args) -> int:
    """A built model in another format."""
    import numpy as np

    from mmbuild.model.export import load_statismo, save_component_meshes, save_eos, save_model_npz, save_statismo

    model_dir = Path(args.model_dir)
    model = load_statismo(model_dir / "model.h5")
    out = output_folder(args.output)
    if args.format == "eos":
        uv = None
        tpl = model_dir / "template.npz"
        if tpl.is_file():
            with np.load(tpl, allow_pickle=False) as t:
                (h, w), px = t["size"], t["pixels"]
            if len(px) == model.n_vertices:  # reference-UV position of each vertex, origin top-left
                uv = np.stack([(px[:, 0] + 0.5) / w, (px[:, 1] + 0.5) / h], 1)
        files = save_eos(out, model, texture_coordinates=uv)
        print(f"eos model -> {files['model']} (landmark mapping {files['mapping'].name}; "
              f"load with eos.morphablemodel.load_model)")
    elif args.format == "statismo":
        print(f"statismo model -> {save_statismo(out / 'model.h5', model)}")
    elif args.format == "npz":
        print(f"npz model -> {save_model_npz(out / 'model.npz', model)}")
    else:
        save_component_meshes(out, model)
        print(f"mean and ±3σ meshes -> {out}")
    return 0


def _cmd_bench(args) -> int:
    from mmbuild.bench import run_bench

    print(run_bench(quick=args.quick, sizes=args.sizes, vertices=args.vertices, builds=args.builds))
    return 0


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Every option shows its default."""


def _ranged(cast, lo, hi, what: str):
    """An argparse type: ``cast(text)`` within ``[lo, hi]``."""
    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not lo <= v <= hi:
            fmt = "d" if cast is int else "g"
            raise argparse.ArgumentTypeError(f"must be between {lo:{fmt}} and {hi:{fmt}}, got {v:{fmt}}")
        return v
    return parse


def _positive_int(lo: int, hi: int):
    return _ranged(int, lo, hi, "an integer")


def _number(lo: float, hi: float):
    return _ranged(float, lo, hi, "a number")


def build_parser() -> argparse.ArgumentParser:
    from mmbuild import __version__

    p = argparse.ArgumentParser(prog="mmbuild", formatter_class=_Help, description="Build 3D morphable models "
                                "from textured face scans by UV-space image warping.")
    p.add_argument("--version", action="version", version=f"mmbuild {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more log output (-v: info, -vv: debug and tracebacks)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name, help_text):
        c = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_Help)
        # also accepted after the command (``mmbuild build DIR -o OUT -q``)
        c.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more log output (-v: info, -vv: debug and tracebacks)")
        c.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars")
        return c

    size = _positive_int(32, 8192)
    u = command("unwrap", "scans -> contiguous UV shape/normal/mask/texture images")
    u.add_argument("scans", nargs="+", type=Path,
                   help="mesh files (OBJ, PLY, GLB/glTF, OFF); sidecar files matched by a glob are skipped")
    u.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    u.add_argument("--projection", choices=("capsule", "cylindrical", "spherical"), default="capsule",
                   help="unwrapping projection")
    u.add_argument("--size", type=size, default=1024, help="UV image size in pixels (square)")
    u.add_argument("--orientation", choices=("auto", "procrustes", "keep", "pca"), default="auto",
                   help="auto: Procrustes onto the canonical 68 landmarks when present, else keep")
    u.add_argument("--texture", type=Path, default=None,
                   help="texture image for scans without one (default: the file's own, else a "
                        "scan.png/scan.jpg beside the scan)")
    u.add_argument("--flip-v", dest="flip_v", action=argparse.BooleanOptionalAction, default=None,
                   help="flip texture v (default: only for a glTF mesh given a separate texture, read the "
                        "three.js way, e.g. LeePerrySmith.glb + Map-COL.jpg)")
    u.add_argument("--allow-outside-paths", dest="allow_outside_paths", action="store_true",
                   help="follow texture/material paths that leave the scan's folder")
    u.set_defaults(func=_cmd_unwrap)

    s = command("synth", "write built-in synthetic textured faces with landmarks and ground truth")
    s.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    s.add_argument("-n", type=_positive_int(1, 100000), default=5, help="number of scans")
    s.add_argument("--vertices", type=_positive_int(1000, 5_000_000), default=30000, help="vertices per scan")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--mouth-hole", action="store_true", help="open mouths (a hole between the lips)")
    s.add_argument("--noise", type=_number(0, 10), default=0.0, help="normal noise in mm")
    s.set_defaults(func=_cmd_synth)

    d = command("demo", "run the whole pipeline on built-in synthetic faces")
    d.add_argument("-o", "--output", type=Path, default=Path("demo_out"), help="output folder")
    d.add_argument("-n", type=_positive_int(2, 1000), default=10, help="number of scans")
    d.add_argument("--vertices", type=_positive_int(1000, 5_000_000), default=20000, help="vertices per scan")
    d.add_argument("--size", type=size, default=512, help="UV image size in pixels")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    d.set_defaults(func=_cmd_demo)

    bd = command("build", "a folder of textured scans (landmarked or not) -> morphable model")
    bd.add_argument("scans_dir", type=Path, help="folder of scans with sidecars, or with a scans.csv manifest")
    bd.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    bd.add_argument("--config", type=Path, default=None, help="TOML file of BuildConfig sections ([uv], [flow], ...)")
    bd.add_argument("--projection", choices=("auto", "capsule", "cylindrical", "spherical"), default=None,
                    help="unwrapping projection (default: auto = the capsule when every scan has landmarks, "
                         "else the cylinder)")
    bd.add_argument("--size", type=size, default=None, help="UV image size (default: 1024)")
    bd.add_argument("--flow-rounds", dest="flow_rounds", type=_positive_int(0, 20), default=None,
                    help="groupwise flow rounds (default: 3)")
    bd.add_argument("--no-flow", action="store_true", help="TPS alignment only")
    bd.add_argument("--template-spacing", dest="template_spacing", type=_number(0.25, 256), default=None,
                    help="template grid step in UV pixels (default: 4)")
    bd.add_argument("--template", type=str, default=None,
                    help="template mesh (with landmarks) whose topology the model takes")
    bd.add_argument("--correspond", choices=("register", "pairwise", "groupwise", "gmds", "off"), default=None,
                    help="how scans without landmarks get them (default: register; pairwise / groupwise: "
                         "functional maps; gmds: maps + GMDS)")
    bd.add_argument("--feature-matches", dest="feature_matches", action="store_true", default=None,
                    help="SIFT feature matches with the landmarked reference as extra TPS control points "
                         "for scans landmarked by functional maps (with --correspond pairwise / groupwise / gmds; "
                         "several scans of one person)")
    bd.add_argument("--n-components", dest="n_components", type=_positive_int(1, 100000), default=None,
                    help="number of PCA components (default: by --variance-fraction)")
    bd.add_argument("--variance-fraction", dest="variance_fraction", type=_number(1e-6, 1), default=None,
                    help="variance kept by the PCA (default: 0.99)")
    bd.add_argument("--units", choices=("mm", "auto"), default=None,
                    help="mm: a scan not in millimetres is skipped ('looks like metres'); auto: rescaled "
                         "(default: mm)")
    bd.add_argument("--allow-outside-paths", dest="allow_outside_paths", action="store_true", default=None,
                    help="follow texture/material paths that leave a scan's folder")
    bd.add_argument("--workers", type=_positive_int(1, 4096), default=None,
                    help="single-threaded worker processes of a local Dask cluster (default: the machine's cores, "
                         "or this process on 2 cores or fewer; "
                         "1: in this process)")
    bd.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                    help="run on an existing Dask cluster (its workers must see the scans and OUT)")
    bd.set_defaults(func=_cmd_build)

    co = command("correspond", "landmarks for scans without landmarks (registration or functional maps)")
    co.add_argument("scans_dir", type=Path, help="folder of scans (none landmarked: the shipped reference is used)")
    co.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    g = co.add_mutually_exclusive_group()
    g.add_argument("--pairwise", action="store_true", help="with --method fmaps: each scan against the reference")
    g.add_argument("--groupwise", action="store_true", help="with --method fmaps: cycle-consistent maps over all scans")
    co.add_argument("--method", choices=("register", "fmaps", "gmds"), default="register",
                    help="register (default): landmark-free rigid search + non-rigid registration of the reference; "
                         "fmaps: functional maps; gmds: pairwise maps refined by GMDS (scans of one person)")
    co.add_argument("--orthonormal", action="store_true", help="orthonormal groupwise maps")
    co.add_argument("--refine", action=argparse.BooleanOptionalAction, default=True, help="ZoomOut refinement")
    co.add_argument("--k", type=_positive_int(4, 500), default=30, help="functional map size")
    co.add_argument("--all", action="store_true", help="also map the other landmarked scans")
    co.add_argument("--color-weight", dest="color_weight", type=_number(0, 100), default=3.0,
                    help="register: mm per standard deviation of colour in the closest points (0: geometry only)")
    co.add_argument("--shape-weight", dest="shape_weight", type=_number(0, 1000), default=60.0,
                    help="register from a landmarked scan: mm per 1/50 mm^-1 of mean curvature (0: none; for a "
                         "reference from another scanner)")
    co.add_argument("--appearance", action=argparse.BooleanOptionalAction, default=True,
                    help="from a landmarked scan (every method): move the landmarks where the scan's skin pattern "
                         "(brows, eyes, lips) matches the reference's")
    co.set_defaults(func=_cmd_correspond)

    ft = command("fit", "fit a built model to new scans (robust ICP under the model prior)")
    ft.add_argument("model_dir", type=Path, help="a build output folder (model.h5 + template.npz)")
    ft.add_argument("scans", nargs="+", type=Path, help="scan files (their landmarks are used when present)")
    ft.add_argument("--refine", action="store_true", help="dense non-rigid refinement beyond the model's span")
    ft.add_argument("--landmark-sigma", dest="landmark_sigma", type=_number(0.01, 100), default=2.0,
                    help="expected landmark error (mm): weight of the landmark term")
    ft.add_argument("--ignore-landmarks", dest="ignore_landmarks", action="store_true",
                    help="fit by the surface alone")
    ft.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    ft.add_argument("--texture", type=Path, default=None, help="texture image for scans without one")
    ft.add_argument("--units", choices=("mm", "auto"), default="mm",
                    help="mm: refuse a scan not in millimetres; auto: rescale it")
    ft.add_argument("--min-coverage", dest="min_coverage", type=_number(0, 1), default=0.3,
                    help="smallest fraction of the model that must find the scan surface")
    ft.set_defaults(func=_cmd_fit)

    ev = command("evaluate", "compactness, generalisation and specificity of a built model")
    ev.add_argument("model_dir", type=Path, help="a build output folder")
    ev.add_argument("-o", "--output", type=Path, default=None, help="where metrics.json goes (default: MODEL_DIR)")
    ev.add_argument("--max-components", dest="max_components", type=_positive_int(1, 10000), default=20,
                    help="largest k (at most the number of scans - 2)")
    ev.add_argument("--samples", type=_positive_int(1, 100000), default=200,
                    help="random model instances for the specificity")
    ev.set_defaults(func=_cmd_evaluate)

    mo = command("morph", "shape and texture interpolation between two registered meshes (weights outside "
                          "[0, 1] exaggerate)")
    mo.add_argument("a", type=Path, help="registered mesh A (a build's correspondence/<scan>.ply)")
    mo.add_argument("b", type=Path, help="registered mesh B (same build)")
    mo.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    mo.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.25, 0.5, 0.75, 1.0],
                    help="0 = A, 1 = B; 1.5 = B + 0.5 (B - A)")
    mo.set_defaults(func=_cmd_morph)

    tr = command("transfer", "texture transfer: DST's geometry with SRC's colours (registered meshes)")
    tr.add_argument("src", type=Path, help="registered mesh whose colours are carried")
    tr.add_argument("dst", type=Path, nargs="+", help="registered meshes that get them")
    tr.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    tr.set_defaults(func=_cmd_transfer)

    te = command("transfer-expression", "expression transfer: SRC's expression (EXPRESSION - NEUTRAL) on DST")
    te.add_argument("neutral", type=Path, help="the source subject's neutral (registered mesh)")
    te.add_argument("expression", type=Path, help="the source subject's expression (same build)")
    te.add_argument("dst", type=Path, nargs="+", help="destination neutrals (same build)")
    te.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    te.set_defaults(func=_cmd_transfer_expression)

    rp = command("report", "the build's HTML report (model explorer, renders, metrics, scans) in MODEL_DIR/report")
    rp.add_argument("model_dir", type=Path, help="a build output folder")
    rp.add_argument("-o", "--output", type=Path, default=None, help="report folder (default: MODEL_DIR/report)")
    rp.set_defaults(func=_cmd_report)

    ex = command("export", "write a built model in another format (eos for eos-py's fitting)")
    ex.add_argument("model_dir", type=Path, help="a build output folder (model.h5, template.npz)")
    ex.add_argument("--format", choices=("eos", "statismo", "npz", "ply"), default="eos", help="output format")
    ex.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    ex.set_defaults(func=_cmd_export)

    b = command("bench", "print a timing table of the pipeline stages")
    b.add_argument("--quick", action="store_true", help="small sizes only (a smoke run)")
    b.add_argument("--sizes", type=size, nargs="+", default=None, help="UV sizes (default: 512 1024)")
    b.add_argument("--vertices", type=_positive_int(1000, 5_000_000), nargs="+", default=None,
                   help="scan vertex counts (default: 50000 200000)")
    b.add_argument("--builds", type=_positive_int(2, 100000), nargs="*", default=None,
                   help="whole builds of this many synthetic scans (default: 20 100; none: skip)")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    import warnings

    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    # the command's own handler on the package's logger (and on Python's warnings, so numpy's
    # RuntimeWarnings are log lines shown with -v, not raw stderr), removed when it returns
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    loggers = [(logging.getLogger("mmbuild"), level), (logging.getLogger("py.warnings"),
                                                       logging.INFO if args.verbose else logging.ERROR)]
    saved = [(lg, lg.level) for lg, _ in loggers]
    for lg, lv in loggers:
        lg.addHandler(handler)
        lg.setLevel(lv)
    try:
        from tqdm.contrib.logging import logging_redirect_tqdm

        logging.captureWarnings(True)
        with warnings.catch_warnings(), logging_redirect_tqdm([lg for lg, _ in loggers]):
            warnings.simplefilter("default")
            return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # noqa: BLE001 - a CLI reports, it does not trace back
        from mmbuild.errors import MmbuildError

        if args.verbose >= 2:
            raise
        if isinstance(exc, (MmbuildError, OSError)):
            print(f"mmbuild: error: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, MemoryError):
            print("mmbuild: error: out of memory (a smaller --size, or fewer/smaller scans)", file=sys.stderr)
            return 2
        print(f"mmbuild: internal error (a bug; please report it with the output of -vv): "
              f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 70
    finally:
        logging.captureWarnings(False)
        for lg, lv in saved:
            lg.removeHandler(handler)
            lg.setLevel(lv)


if __name__ == "__main__":
    sys.exit(main())
