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


def run_bench(*, quick: bool = False, sizes=None, vertices=None, repeats: int | None = None) -> str:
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

    Returns
    -------
    str
        The table (Markdown).
    """
    from mmbuild.io import load_mesh, save_mesh_obj, write_image
    from mmbuild.mesh import vertex_normals
    from mmbuild.placement import place
    from mmbuild.rasterise import UVRasteriser, create_context, interpolate, sample_texture
    from mmbuild.synth import make_face
    from mmbuild.unwrap import auto_layout, unwrap
    from mmbuild.uvmap import save_uv_images, unwrap_scan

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

    lines = [f"baseline (np.sort of 2^20 float64): {base * 1e3:.1f} ms; medians of {repeats} run(s)", "",
             "| stage | vertices | size | seconds | × baseline |", "|---|---|---|---|---|"]
    for stage, n, size, sec, ratio in rows:
        lines.append(f"| {stage} | {n} | {size} | {sec:.3f} | {ratio:.1f} |")
    return "\n".join(lines)
