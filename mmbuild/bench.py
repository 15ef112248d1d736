"""``mmbuild bench``: a timing table of the pipeline stages.

Every figure is the median of a few repeats, in seconds and as a ratio to a
fixed numpy baseline (sorting 2^20 float64) timed in the same process, so
tables from different (or busy) machines can be compared.
"""

from __future__ import annotations

import logging
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def baseline_seconds(repeats: int = 7) -> float:
    """Median time of sorting 2^20 random float64 values (the table's unit)."""
    x = np.random.default_rng(0).standard_normal(1 << 20)
    return _median_time(lambda: np.sort(x), repeats)


def _row(rows, stage, n, size, seconds, base):
    rows.append((stage, n, size, seconds, seconds / base))


def _build_child(scans_dir, out, size, queue):
    """Run one build in a fresh process and report its stage timings and peak memory."""
    import resource

    from mmbuild.build import BuildConfig, build
    from mmbuild.io.scans import discover_scans

    t = time.perf_counter()
    res = build(discover_scans(scans_dir), out, BuildConfig.from_dict({"uv.size": size, "template.spacing": size / 256}))
    queue.put({"total": time.perf_counter() - t, "timings": res.timings,
               "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
               "n_vertices": res.template.n_vertices})


def _alignment_rows(rows, base, size, repeats):
    """Per-scan TPS, flow, warp and resampling on two synthetic faces' UV images."""
    from mmbuild.align.flow import compose_maps, estimate_flow
    from mmbuild.align.groupwise import flow_feature, landmark_pixels, tps_map, warp_with_map
    from mmbuild.build import BuildConfig, reference_layout
    from mmbuild.datasets.synth.faces import make_face
    from mmbuild.geometry.curvature import curvatures
    from mmbuild.uv.resample import grid_template, resample
    from mmbuild.uv.scan import unwrap_scan

    cfg = BuildConfig.from_dict({"uv.size": size})
    layout = reference_layout(cfg.uv.projection)
    ims, pxs = [], []
    for seed in (21, 22):
        f = make_face(identity=np.random.default_rng(seed).standard_normal(10), n_vertices=30000,
                      pose="random", seed=seed, atlas="shuffled")
        curv = curvatures(f.mesh.vertices, f.mesh.faces).mean
        im = unwrap_scan(f.mesh, size=size, layout=layout, attributes={"_mean_curvature": curv})
        ims.append(im)
        pxs.append(landmark_pixels(im.placement.apply(f.mesh.landmarks), layout, (size, size)))
    ref = pxs[0]
    _row(rows, "TPS fit + dense map (68 points, stride 8)", 30000, size,
         _median_time(lambda: tps_map(pxs[1], ref, (size, size)), repeats), base)
    m = tps_map(pxs[1], ref, (size, size))
    feats = [flow_feature(i.texture, i.normals, channels=cfg.flow.channels,
                          curvature=i.extras["_mean_curvature"]) for i in ims]
    w0, m0 = warp_with_map(feats[0], ims[0].mask, tps_map(pxs[0], ref, (size, size)))
    w1, m1 = warp_with_map(feats[1], ims[1].mask, m)
    _row(rows, "warp feature + mask through a map", 30000, size,
         _median_time(lambda: warp_with_map(feats[1], ims[1].mask, m), repeats), base)
    import cv2

    fs = max(16, int(size * cfg.flow.scale))
    small = lambda a: cv2.resize(np.nan_to_num(a), (fs, fs), interpolation=cv2.INTER_AREA)  # noqa: E731
    smask = lambda a: cv2.resize(a.astype(np.uint8), (fs, fs), interpolation=cv2.INTER_NEAREST) > 0  # noqa: E731
    kw = {"method": cfg.flow.method, "preset": cfg.flow.preset, "max_flow_px": cfg.flow.max * fs,
          "smooth": cfg.flow.smooth * fs}
    _row(rows, f"flow per scan per round (at {fs}x{fs})", 30000, size,
         _median_time(lambda: estimate_flow(small(w0), small(w1), mask=smask(m0), source_mask=smask(m1), **kw),
                      repeats), base)
    flow = np.zeros((size, size, 2), np.float32)
    _row(rows, "compose map with flow", 30000, size, _median_time(lambda: compose_maps(m, flow), repeats), base)
    region = np.zeros((size, size), bool)
    region[size // 5: 4 * size // 5, size // 5: 4 * size // 5] = True
    tmpl = grid_template(region, spacing=size / 256)
    imgs = {"shape": ims[1].shape, "texture": ims[1].texture}
    _row(rows, f"resample {tmpl.n_vertices}-vertex template", 30000, size,
         _median_time(lambda: resample(m, tmpl, imgs, mask=ims[1].mask), repeats), base)


def _correspond_rows(rows, base, n_vertices, repeats):
    """Functional-map stages on two synthetic faces (and pyFM's, when it is installed)."""
    from mmbuild.correspond.fmaps.groupwise import groupwise_maps
    from mmbuild.correspond.fmaps.pairwise import descriptor_coefficients, pairwise_map
    from mmbuild.correspond.fmaps.pointmaps import p2p_from_fmap
    from mmbuild.correspond.fmaps.refine import zoomout
    from mmbuild.correspond.transfer import register_landmarks, registration_basis, spectrum, transfer_landmarks
    from mmbuild.datasets.synth.faces import make_database

    faces = make_database(3, seed=5, n_vertices=n_vertices, pose="random", atlas="shuffled")
    meshes = [f.mesh for f in faces]
    n = meshes[0].n_vertices
    t = time.perf_counter()
    specs = [spectrum(m) for m in meshes[:2]]
    _row(rows, "LB basis k=60 + all candidate functions, per scan", n, "",
         (time.perf_counter() - t) / 2, base)
    (b1, F1), (b2, F2) = ((sp.basis, sp.F) for sp in specs)
    faces = {"faces_1": meshes[0].faces, "faces_2": meshes[1].faces}

    def pair():
        return pairwise_map(b1.evals, b1.evecs, b1.mass, F1, b2.evals, b2.evecs, b2.mass, F2, k=30, **faces)

    C = pair()
    _row(rows, "pairwise map 30x30 (equation 8 + orientation)", n, "", _median_time(pair, repeats), base)
    _row(rows, "point-to-point (mesh-guided nearest neighbours)", n, "",
         _median_time(lambda: p2p_from_fmap(C, b1.evecs, b2.evecs, **faces), repeats), base)
    _row(rows, "point-to-point (exact nearest neighbours, KD-tree)", n, "",
         _median_time(lambda: p2p_from_fmap(C, b1.evecs, b2.evecs), repeats), base)
    _row(rows, "ZoomOut 30 -> 60 (10k-vertex subsets)", n, "",
         _median_time(lambda: zoomout(C, b1.evecs, b2.evecs, b2.mass, step=5, n_samples=10000, **faces), 1),
         base)
    coefs = [descriptor_coefficients(b.evecs, b.mass, F, k=30) for b, F in ((b1, F1), (b2, F2))] * 5
    evals = [b1.evals, b2.evals] * 5
    _row(rows, "groupwise maps over 10 scans, orthonormal", n, "",
         _median_time(lambda: groupwise_maps(evals, coefs, k=30, orthonormal=True), 1), base)
    _row(rows, "landmark transfer to one scan (maps + ZoomOut + landmarks)", n, "", _median_time(
        lambda: transfer_landmarks(meshes[0], [meshes[1].replace(landmarks=None)], spectra=specs), 1), base)
    tmp = tempfile.TemporaryDirectory()
    ref_basis = registration_basis(meshes[0], cache_dir=tmp.name)
    _row(rows, "landmark transfer to one scan by registration (rigid search + registration)", n, "",
         _median_time(lambda: register_landmarks(meshes[0], meshes[1].replace(landmarks=None), basis=ref_basis), 1),
         base)
    # two scans in turn, then at once in two threads (the build's way on a 2-core machine)
    from mmbuild.correspond import register
    from mmbuild.correspond.transfer import transfer_to_each
    from mmbuild.engine import LocalEngine

    free = [m.replace(landmarks=None) for m in meshes[1:]]
    for threads in (1, 2):
        register.SHAPE_FEATURES.clear()  # each run computes the scans' curvature afresh
        t = time.perf_counter()
        transfer_to_each(meshes[0], free, lambda m: m, mode="register", cache_dir=tmp.name,
                         engine=LocalEngine(threads=threads))
        _row(rows, f"registration of 2 scans, {threads} thread(s), per scan", n, "",
             (time.perf_counter() - t) / len(free), base)
    tmp.cleanup()
    try:
        from pyFM.functional import FunctionalMapping
        from pyFM.mesh import TriMesh
    except ImportError:
        log.info("pyFM not installed (pip install pyfmaps): no pyFM rows")
        return
    m1, m2 = TriMesh(meshes[0].vertices, meshes[0].faces), TriMesh(meshes[1].vertices, meshes[1].faces)
    t = time.perf_counter()
    m1.process(k=60, intrinsic=False)
    m2.process(k=60, intrinsic=False)
    _row(rows, "  pyFM: LB basis k=60, per scan", n, "", (time.perf_counter() - t) / 2, base)
    model = FunctionalMapping(m1, m2)
    model.preprocess(n_descr=100, descr_type="WKS", k_process=60, k_descr=60)
    _row(rows, "  pyFM: pairwise map 30x30 (+ orientation)", n, "",
         _median_time(lambda: model.fit(K=(30, 30), w_orient=1.0), 1), base)
    _row(rows, "  pyFM: point-to-point", n, "", _median_time(model.get_p2p, repeats), base)


def run_bench(*, quick: bool = False, sizes=None, vertices=None, repeats: int | None = None,
              builds=None, correspond: bool = True) -> str:
    """Time load, place, unwrap, context creation, rasterise + read back,
    interpolation of all channels, EXR write and the whole per-scan unwrap.

    Parameters
    ----------
    quick : bool
        One small configuration (for a smoke run).
    sizes : list of int, optional
        UV image sizes (default 1024 and 2048).
    vertices : list of int, optional
        Scan sizes (default 50k and 200k).
    repeats : int, optional
    builds : list of int, optional
        Whole builds of this many synthetic 30k-vertex scans at 1024² (default 20 and 100),
        each in a fresh process (for its peak memory).
    correspond : bool
        Functional-map rows (basis + functions, maps, point maps, groupwise; pyFM's
        beside them when it is installed) at the first of ``vertices``.

    Returns
    -------
    str
        The table (Markdown).
    """
    from mmbuild.datasets.synth.faces import make_face
    from mmbuild.io import load_mesh, save_mesh_obj, write_image
    from mmbuild.mesh import vertex_normals
    from mmbuild.uv.layout import auto_layout, unwrap
    from mmbuild.uv.placement import place
    from mmbuild.uv.rasterise import UVRasteriser, create_context, interpolate, sample_texture
    from mmbuild.uv.scan import save_uv_images, unwrap_scan

    sizes = sizes or ([256] if quick else [1024, 2048])
    vertices = vertices or ([8000] if quick else [50000, 200000])
    repeats = repeats or (1 if quick else 3)
    base = baseline_seconds()
    rows = []
    t = time.perf_counter()
    ctx = create_context()
    ctx_first = time.perf_counter() - t
    ctx.release()
    _row(rows, "context creation (first in process)", "", "", ctx_first, base)
    _row(rows, "context creation", "", "",
         _median_time(lambda: create_context().release(), max(repeats, 3)), base)

    with tempfile.TemporaryDirectory() as tmp, UVRasteriser() as rast:
        tmp = Path(tmp)
        for n in vertices:
            face = make_face(n_vertices=n, pose="random", seed=1, atlas="shuffled", texture_size=2048)
            obj = tmp / f"scan{n}.obj"
            save_mesh_obj(obj, face.mesh.replace(name=f"scan{n}"))
            n_real = face.mesh.n_vertices
            _row(rows, "load OBJ + texture", n_real, "", _median_time(lambda: load_mesh(obj), repeats), base)
            mesh = load_mesh(obj)
            _row(rows, "place (Procrustes + Coope)", n_real, "",
                 _median_time(lambda: place(mesh), repeats), base)
            pl = place(mesh)
            placed = pl.apply_mesh(mesh)
            layout = auto_layout(placed.vertices, "cylindrical", landmarks=placed.landmarks)
            _row(rows, "unwrap (projection + seams)", n_real, "",
                 _median_time(lambda: unwrap(placed.vertices, placed.faces, layout), repeats), base)
            soup = unwrap(placed.vertices, placed.faces, layout)
            normals = vertex_normals(placed.vertices, placed.faces)
            for size in sizes:
                rast.rasterise(soup, size)  # warm-up (first draw at this size)
                _row(rows, "rasterise + read back", n_real, size,
                     _median_time(lambda: rast.rasterise(soup, size), repeats), base)
                r = rast.rasterise(soup, size)

                def channels():
                    interpolate(r, placed.faces, placed.vertices)
                    interpolate(r, placed.faces, normals)
                    sample_texture(r, mesh.faces_uv, mesh.uv, mesh.texture)

                _row(rows, "interpolate XYZ + normals + texture", n_real, size,
                     _median_time(channels, repeats), base)
                images = unwrap_scan(mesh, size=size, rasteriser=rast)
                _row(rows, "EXR + PNG write (all files)", n_real, size,
                     _median_time(lambda: save_uv_images(tmp / "uv", images), repeats), base)
                xyz = images.shape
                _row(rows, "  of which shape EXR float32", n_real, size,
                     _median_time(lambda: write_image(tmp / "x.exr", xyz), repeats), base)

                def whole():
                    m = load_mesh(obj)
                    save_uv_images(tmp / "uv", unwrap_scan(m, size=size, rasteriser=rast))

                _row(rows, "whole unwrap of one scan (load..write)", n_real, size,
                     _median_time(whole, repeats), base)

        for size in sizes:
            _alignment_rows(rows, base, size, repeats)

    if correspond:
        _correspond_rows(rows, base, vertices[0], repeats)

    builds = builds if builds is not None else ([3] if quick else [20, 100])
    if builds:
        import multiprocessing as mp

        from mmbuild.datasets.folders import write_synthetic

        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            bsize = 256 if quick else 1024
            nv = 8000 if quick else 30000
            write_synthetic(tmp / "scans", n=max(builds), n_vertices=nv, seed=7, quiet=True)
            scans = sorted((tmp / "scans").glob("*.obj"))
            ctx = mp.get_context("spawn")
            for nb in builds:
                sub = tmp / f"scans{nb}"
                sub.mkdir()
                for p in scans[:nb]:
                    for f in p.parent.glob(p.stem + ".*"):
                        (sub / f.name).symlink_to(f)
                q = ctx.Queue()
                proc = ctx.Process(target=_build_child, args=(sub, tmp / f"out{nb}", bsize, q))
                proc.start()
                r = q.get()
                proc.join()
                stages = ", ".join(f"{k} {v:.0f}s" for k, v in r["timings"].items())
                _row(rows, f"whole build of {nb} scans ({stages}; peak {r['peak_mb']:.0f} MB)",
                     nv, bsize, r["total"], base)
                _row(rows, f"  per scan ({nb}-scan build)", nv, bsize, r["total"] / nb, base)

    lines = [f"baseline (np.sort of 2^20 float64): {base * 1e3:.1f} ms; medians of {repeats} run(s)", "",
             "| stage | vertices | size | seconds | × baseline |", "|---|---|---|---|---|"]
    for stage, n, size, sec, ratio in rows:
        lines.append(f"| {stage} | {n} | {size} | {sec:.4g} | {ratio:.4g} |")
    return "\n".join(lines)
