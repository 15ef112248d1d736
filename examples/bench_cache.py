"""How compact can the per-scan cache be? Size, write and read time of a scan's UV images as
float32 / half-float and uncompressed / lossless-compressed EXR, and what half floats would do
to the registered shapes.

    python examples/bench_cache.py [--size 1024] [--vertices 50000]

One built-in synthetic scan is unwrapped at ``--size``; every layout of its channels is
written and read back ``--repeat`` times (median seconds). The effect of half-float shape
images on the model is measured where it enters: the registered vertices are the shape image
sampled at the template's pixels (:func:`mmbuild.uv.resample.resample`), so the difference of
sampling the float32 and the half image at a grid template's vertices is the difference a
half-float cache would make to every registered shape.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(fn, repeat):
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--vertices", type=int, default=50000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    from mmbuild.build import reference_layout
    from mmbuild.datasets.synth.faces import make_face
    from mmbuild.io import load_image, write_image
    from mmbuild.uv.resample import grid_template, resample
    from mmbuild.uv.scan import unwrap_scan

    size = (args.size, args.size)
    mesh = make_face(n_vertices=args.vertices, seed=3).mesh
    im = unwrap_scan(mesh, size=size, layout=reference_layout("cylindrical"),
                     attributes={"_mean_curvature": np.zeros(mesh.n_vertices)})
    channels = {"shape": (im.shape, ("X", "Y", "Z")), "normal": (im.normals, ("X", "Y", "Z")),
                "texture": (im.texture[:, :, :3], ("R", "G", "B")),
                "extra": (im.extras["_mean_curvature"][:, :, None], ("_mean_curvature",))}
    layouts = {
        "today (shape/extra float32, normal/texture half, no compression)":
            {"shape": False, "normal": True, "texture": True, "extra": False, "compression": "none"},
        "today + zip (lossless)": {"shape": False, "normal": True, "texture": True, "extra": False,
                                   "compression": "zip"},
        "today + piz (lossless)": {"shape": False, "normal": True, "texture": True, "extra": False,
                                   "compression": "piz"},
        "all float32, no compression": {"shape": False, "normal": False, "texture": False, "extra": False,
                                        "compression": "none"},
        "all half, no compression": {"shape": True, "normal": True, "texture": True, "extra": True,
                                     "compression": "none"},
        "all half + zip": {"shape": True, "normal": True, "texture": True, "extra": True, "compression": "zip"},
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = None
        for label, lay in layouts.items():
            folder = Path(tmp) / str(len(rows))
            folder.mkdir()

            def write(folder=folder, lay=lay):
                for k, (a, ch) in channels.items():
                    write_image(folder / f"{k}.exr", a, half=lay[k], channels=ch, compression=lay["compression"])

            def read(folder=folder):
                return [load_image(folder / f"{k}.exr") for k in channels]

            tw, _ = _timed(write, args.repeat)
            tr, _ = _timed(read, args.repeat)
            mb = sum((folder / f"{k}.exr").stat().st_size for k in channels) / 2 ** 20
            base = base or (mb, tw, tr)
            rows.append((label, mb, tw, tr))
    # the map cache (H, W, 2) float32 per scan and group, and the whole per-scan cache
    map_mb = args.size * args.size * 2 * 4 / 2 ** 20
    print(f"one synthetic scan, {mesh.n_vertices} vertices, {args.size}² UV images "
          f"(+ alignment map {map_mb:.1f} MB float32 .npy per scan)\n")
    print("| layout | MB per scan (images) | write s | read s | size / today | read / today |")
    print("|---|---|---|---|---|---|")
    for label, mb, tw, tr in rows:
        print(f"| {label} | {mb:.1f} | {tw:.3f} | {tr:.3f} | {mb / base[0]:.2f} | {tr / base[2]:.2f} |")

    # what half-float shape images would do to the registered vertices
    tpl = grid_template(im.mask, spacing=args.size / 256)
    ident = np.stack(np.meshgrid(np.arange(args.size, dtype=np.float32), np.arange(args.size, dtype=np.float32)),
                     axis=2)
    full = resample(ident, tpl, {"shape": im.shape}, mask=im.mask)[0]["shape"]
    half = resample(ident, tpl, {"shape": im.shape.astype(np.float16).astype(np.float32)}, mask=im.mask)[0]["shape"]
    d = np.linalg.norm(full - half, axis=1)
    d = d[np.isfinite(d)]
    print(f"\nhalf-float shape images move the {len(d)} registered template vertices by "
          f"{np.sqrt(np.mean(d ** 2)) * 1000:.1f} µm RMS, {d.max() * 1000:.1f} µm at most "
          f"(float32: exact; half has an 11-bit mantissa, 62.5 µm steps at 64-128 mm)")


if __name__ == "__main__":
    main()
