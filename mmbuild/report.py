"""A build's report: ``OUT/report/index.html``, a page that works offline from the folder.

It holds the **model explorer** (the mean face in WebGL, a slider per leading shape and colour
component, reset and random-sample buttons; ``explorer.js`` and the model's arrays in
``model.js`` beside the page, the GLSL from ``shaders/explorer.webgl.*``), shaded renders of the
mean and of ±3σ along the first components, the model metrics when ``metrics.json`` exists
(``mmbuild evaluate``), a contact sheet of every registered scan (its UV texture before and after
alignment, and its registered mesh coloured by the distance to the model's reconstruction), the
scans that failed and why, the resolved configuration and the stage timings.
"""

from __future__ import annotations

import base64
import html
import json
import logging
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io import load_image, save_text, write_image
from mmbuild.io.files import atomic_path
from mmbuild.uv.rasterise import load_shader

__all__ = ["write_report", "metrics_png", "fit_renders", "write_fit_report", "WEBGL_SHADERS"]

log = logging.getLogger(__name__)

#: the WebGL shaders of the explorer (compiled by the browser; tests/test_report.py opens the page)
WEBGL_SHADERS = ("explorer.webgl.vert", "explorer.webgl.frag")


def _explorer_js() -> str:
    from importlib.resources import files

    return files("mmbuild.web").joinpath("explorer.js").read_text(encoding="utf-8")


def _model_js(model, n_components: int) -> str:
    """The model's leading components as base64 of little-endian arrays (a script, so the page
    works from ``file://``, where browsers refuse to fetch files)."""
    ks = min(n_components, model.n_shape_components)
    kc = min(n_components, model.n_color_components) if model.has_color else 0
    parts = [("faces", np.ascontiguousarray(model.faces, dtype="<u4")),
             ("mean_shape", np.ascontiguousarray(model.mean_shape, dtype="<f4")),
             ("shape_components", np.ascontiguousarray(model.shape_components[:ks], dtype="<f4"))]
    if kc or model.has_color:
        parts += [("mean_color", np.ascontiguousarray(model.mean_color, dtype="<f4")),
                  ("color_components", np.ascontiguousarray(model.color_components[:kc], dtype="<f4"))]
    offsets, blobs, at = {}, [], 0
    for name, a in parts:
        offsets[name] = at
        blobs.append(a.tobytes())
        at += a.nbytes
    header = {"n": model.n_vertices, "m": int(model.faces.shape[0]), "ks": ks, "kc": kc,
              "has_color": bool(model.has_color), "shape_std": [float(x) for x in model.shape_std[:ks]],
              "color_std": [float(x) for x in model.color_std[:kc]], "offsets": offsets}
    data = base64.b64encode(b"".join(blobs)).decode("ascii")
    return f"window.MMBUILD_MODEL = {{header: {json.dumps(header)}, data: \"{data}\"}};\n"


def _renders(model, folder: Path, rasteriser) -> list:
    from mmbuild.uv.render import render_mesh

    folder.mkdir(parents=True, exist_ok=True)
    out = []

    def shot(name, v, c, caption):
        write_image(folder / f"{name}.png", render_mesh(v, model.faces, c, size=384, rasteriser=rasteriser)[..., :3])
        out.append((f"renders/{name}.png", caption))

    v, c = model.instance()
    shot("mean", v, None if c is None else np.clip(c, 0, 1), "mean")
    for j in range(min(3, model.n_shape_components)):
        for sign, label in ((3.0, "plus"), (-3.0, "minus")):
            a = np.zeros(j + 1)
            a[j] = sign
            v, c = model.instance(a)
            shot(f"shape_pc{j + 1}_{label}3sd", v, None if c is None else np.clip(c, 0, 1),
                 f"shape {j + 1}, {sign:+.0f}σ")
    for j in range(min(2, model.n_color_components)):
        for sign, label in ((3.0, "plus"), (-3.0, "minus")):
            b = np.zeros(j + 1)
            b[j] = sign
            v, c = model.instance(None, b)
            shot(f"color_pc{j + 1}_{label}3sd", v, np.clip(c, 0, 1), f"colour {j + 1}, {sign:+.0f}σ")
    return out


def _heat(values: np.ndarray, vmax: float) -> np.ndarray:
    """Blue (0) to red (``vmax``) colours of per-vertex values (NaN: grey)."""
    t = np.clip(np.nan_to_num(values / max(vmax, 1e-12), nan=0.0), 0.0, 1.0)[:, None]
    c = (1 - t) * np.array([0.2, 0.35, 0.85]) + t * np.array([0.9, 0.15, 0.1])
    c[~np.isfinite(values)] = 0.6
    return c


def _thumb(img: np.ndarray, size: int = 160) -> np.ndarray:
    import cv2

    img = np.nan_to_num(np.asarray(img, np.float32)[..., :3])
    h, w = img.shape[:2]
    s = size / max(h, w)
    return np.clip(cv2.resize(img, (max(1, int(w * s)), max(1, int(h * s))), interpolation=cv2.INTER_AREA), 0, 1)


def _warped_thumb(img: np.ndarray, map_xy: np.ndarray, size: int = 160) -> np.ndarray:
    """:func:`_thumb` of ``img`` warped by ``map_xy`` (reference -> image pixels), warped at the
    thumbnail's size."""
    import cv2

    small = _thumb(img, size)
    h, w = map_xy.shape[:2]
    fy, fx = small.shape[0] / img.shape[0], small.shape[1] / img.shape[1]
    m = cv2.resize(np.ascontiguousarray(map_xy, np.float32), (max(1, int(w * size / max(h, w))),
                                                              max(1, int(h * size / max(h, w)))),
                   interpolation=cv2.INTER_AREA)
    mx = (m[..., 0] + 0.5) * fx - 0.5
    my = (m[..., 1] + 0.5) * fy - 0.5
    out = cv2.remap(small, mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.clip(out, 0, 1)


def _contact_sheet(build_dir: Path, model, folder: Path, rasteriser) -> list:
    """Per registered scan: UV texture before / after alignment (when the cache holds them) and
    the registered mesh coloured by its distance to the model's reconstruction."""
    from mmbuild.uv.render import render_mesh

    reg = build_dir / "correspondence" / "registered.npz"
    if not reg.is_file():
        return []
    with np.load(reg, allow_pickle=False) as z:
        names, shapes, present = [str(x) for x in z["names"]], z["shapes_scan_frame"], z["present"].astype(bool)
    if shapes.shape[1] != model.n_vertices:
        return []
    folder.mkdir(parents=True, exist_ok=True)
    group = None  # the maps the build resampled through (cache/alignment.json)
    try:
        group = json.loads((build_dir / "cache" / "alignment.json").read_text())["group"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    rows = []
    for j, name in enumerate(names):
        row = {"name": name, "before": None, "after": None, "residual": None, "rms": None}
        cache = build_dir / "cache" / name
        tex = sorted(cache.glob("*.texture.exr"))
        if tex:
            try:
                t = load_image(tex[0])
                write_image(folder / f"{name}.uv.png", _thumb(t))
                row["before"] = f"scans/{name}.uv.png"
                maps = [cache / f"map-{group}.npy"] if group else sorted(cache.glob("map-*.npy"))
                if maps and maps[0].is_file():
                    m = np.load(maps[0], allow_pickle=False)
                    write_image(folder / f"{name}.aligned.png", _warped_thumb(t[..., :3], m))
                    row["after"] = f"scans/{name}.aligned.png"
            except (OSError, ValueError, InputError) as exc:
                log.warning("report: no UV thumbnails for %s (%s)", name, exc)
        p = present[j]
        proj = model.project(np.nan_to_num(shapes[j]), mask=p, align=True, tol=1e-6, max_iter=20)
        rec = proj.to_model.inverse().apply(model.instance(proj.alpha)[0])
        d = np.where(p, np.linalg.norm(rec - shapes[j], axis=1), np.nan)
        row["rms"] = float(np.sqrt(np.nanmean(d ** 2)))
        v = np.where(p[:, None], shapes[j], rec)
        write_image(folder / f"{name}.residual.png",
                    render_mesh(v, model.faces, _heat(d, 3.0), size=160, rasteriser=rasteriser)[..., :3])
        row["residual"] = f"scans/{name}.residual.png"
        rows.append(row)
    return rows


def metrics_png(metrics: dict, path) -> Path | None:
    """Plot the metrics of :func:`mmbuild.model.evaluate.evaluate_build` (its ``to_dict()``) as a
    PNG with matplotlib: compactness, generalisation and specificity against the number of
    components, shape and (when present) colour in one row each.

    Parameters
    ----------
    metrics : dict
    path : path-like
        The PNG (written atomically).

    Returns
    -------
    pathlib.Path or None
        None when ``metrics`` holds no curves.
    """
    import matplotlib

    matplotlib.use("Agg", force=True)
    from matplotlib.figure import Figure

    parts = [(name, unit, metrics.get(name)) for name, unit in (("shape", "mm"), ("color", "rgb"))]
    parts = [(n, u, d) for n, u, d in parts if d and d.get("k")]
    if not parts:
        return None
    fig = Figure(figsize=(10.5, 3.0 * len(parts)), dpi=100, layout="constrained")
    axes = fig.subplots(len(parts), 3, squeeze=False)
    for row, (name, unit, d) in enumerate(parts):
        k = np.asarray(d["k"])
        for col, (key, label) in enumerate((("compactness", "compactness"),
                                            (f"generalisation_{unit}", f"generalisation ({unit})"),
                                            (f"specificity_{unit}", f"specificity ({unit})"))):
            ax = axes[row, col]
            ax.plot(k, d.get(key) or np.full(len(k), np.nan), "o-", color="#b33", ms=3)
            ax.set_xlabel("components k")
            ax.set_title(f"{name}: {label}", fontsize=10)
            ax.grid(alpha=0.3)
            if key == "compactness":
                ax.set_ylim(0, 1.02)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


_STYLE = """
body { font: 14px system-ui, sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.6em; }
#explorer-box { display: flex; gap: 1.5em; align-items: flex-start; flex-wrap: wrap; }
#explorer { border: 1px solid #ccc; cursor: grab; }
.slider { display: flex; align-items: center; gap: .5em; margin: 2px 0; }
.slider span { width: 5.5em; }
figure { display: inline-block; margin: 0 10px 10px 0; text-align: center; }
figcaption { font-size: 12px; color: #555; }
table { border-collapse: collapse; } td, th { border: 1px solid #ddd; padding: 3px 8px; text-align: left; }
pre { background: #f6f6f6; padding: .8em; overflow: auto; max-height: 24em; }
"""


def write_report(build_dir, *, out=None, n_components: int = 8, rasteriser=None) -> Path:
    """Write the report of a build output folder.

    Parameters
    ----------
    build_dir : path-like
        A build's output folder (``model.npz``; ``build.toml``, ``failed.json``,
        ``timings.json``, ``metrics.json``, ``correspondence/``, ``cache/`` when present).
    out : path-like, optional
        Default: ``build_dir/report``.
    n_components : int
        Sliders per part (shape, colour) in the explorer.
    rasteriser : mmbuild.uv.rasterise.UVRasteriser, optional
        For the renders (one is made and released when not given).

    Returns
    -------
    pathlib.Path
        ``index.html``.
    """
    from mmbuild.model.export import load_model_npz
    from mmbuild.uv.rasterise import UVRasteriser

    build_dir = Path(build_dir)
    if not (build_dir / "model.npz").is_file():
        raise InputError(build_dir, "is not a build output folder (no model.npz)")
    out = Path(out) if out is not None else build_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    model = load_model_npz(build_dir / "model.npz")
    save_text(out / "model.js", _model_js(model, int(n_components)))
    save_text(out / "explorer.js", _explorer_js())
    rast = rasteriser or UVRasteriser()
    try:
        renders = _renders(model, out / "renders", rast)
        sheet = _contact_sheet(build_dir, model, out / "scans", rast)
    finally:
        if rasteriser is None:
            rast.release()

    def read_json(name):
        p = build_dir / name
        try:
            return json.loads(p.read_text()) if p.is_file() else None
        except (OSError, ValueError):
            return None

    failed = read_json("failed.json") or []
    timings = read_json("timings.json") or {}
    metrics = read_json("metrics.json")
    config = (build_dir / "build.toml").read_text() if (build_dir / "build.toml").is_file() else ""
    e = html.escape
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>mmbuild report: {e(build_dir.name)}"
             f"</title><style>{_STYLE}</style></head><body>",
             f"<h1>Morphable model: {model.n_vertices} vertices, {model.n_shape_components} shape, "
             f"{model.n_color_components} colour"
             + (f", {model.n_expression_components} expression" if model.has_expression else "")
             + " components</h1>",
             "<h2>Explorer</h2><div id=explorer-box><canvas id=explorer width=560 height=560></canvas><div>"
             "<p><button id=reset>reset</button> <button id=random>random sample</button></p>"
             "<div id=shape-sliders></div><div id=color-sliders></div>"
             "<p id=explorer-status>loading…</p><p>drag to orbit, wheel to zoom</p></div></div>",
             "<h2>Mean and main modes</h2>"]
    parts += [f'<figure><img src="{e(src)}" width=192 alt="{e(cap)}"><figcaption>{e(cap)}</figcaption></figure>'
              for src, cap in renders]
    if metrics and metrics_png(metrics, out / "metrics.png") is not None:
        tc = metrics.get("texture_consistency")
        parts.append('<h2>Metrics</h2><img src="metrics.png" alt="model metrics" width=840>'
                     + (f"<p>texture consistency (mean colour variance over each subject's scans, "
                        f"\"Functional Faces\" Table 1): {tc['mean']:.2e}</p>" if tc else ""))
    if sheet:
        parts.append(f"<h2>Scans ({len(sheet)})</h2><table><tr><th>scan</th><th>UV texture</th><th>aligned</th>"
                     "<th>distance to the model's reconstruction (0–3 mm)</th><th>RMS (mm)</th></tr>")
        for r in sheet:
            cells = [f'<img src="{e(r[k])}" alt="{e(r["name"])} {k}">' if r[k] else "–"
                     for k in ("before", "after", "residual")]
            parts.append(f"<tr><td>{e(r['name'])}</td><td>{cells[0]}</td><td>{cells[1]}</td><td>{cells[2]}</td>"
                         f"<td>{r['rms']:.2f}</td></tr>")
        parts.append("</table>")
    parts.append(f"<h2>Failed scans ({len(failed)})</h2>")
    if failed:
        parts.append("<table><tr><th>scan</th><th>stage</th><th>why</th></tr>" + "".join(
            f"<tr><td>{e(str(f.get('scan')))}</td><td>{e(str(f.get('stage', '')))}</td>"
            f"<td>{e(str(f.get('error')))}</td></tr>" for f in failed) + "</table>")
    else:
        parts.append("<p>none</p>")
    if timings:
        parts.append("<h2>Stage timings</h2><table>" + "".join(
            f"<tr><td>{e(k)}</td><td>{v:.1f} s</td></tr>" for k, v in timings.items()) + "</table>")
    if config:
        parts.append(f"<h2>Configuration</h2><pre>{e(config)}</pre>")
    parts.append(f'<script type="x-shader/x-vertex" id="explorer-vert">{load_shader(WEBGL_SHADERS[0])}</script>'
                 f'<script type="x-shader/x-fragment" id="explorer-frag">{load_shader(WEBGL_SHADERS[1])}</script>'
                 '<script src="model.js"></script><script src="explorer.js"></script></body></html>')
    page = out / "index.html"
    save_text(page, "\n".join(parts) + "\n")
    log.info("report: %s", page)
    return page


def fit_renders(model, mesh, fit, folder, *, rasteriser=None, size: int = 256) -> dict:
    """Renders of one fit (:func:`mmbuild.model.icp.fit_surface`), in the model's frame.

    Writes ``NAME.fit.png``: the scan, the fitted model (with its colours) and the fit coloured
    by its distance to the scan surface (blue 0 to red 3 mm; grey: no surface to match).

    Parameters
    ----------
    model : mmbuild.model.model.Model
    mesh : mmbuild.mesh.TexturedMesh
        The scan that was fitted.
    fit : mmbuild.model.icp.SurfaceFit
    folder : path-like
    rasteriser : mmbuild.uv.rasterise.UVRasteriser, optional
    size : int
        Side of each of the three panels (pixels).

    Returns
    -------
    dict
        ``{"name", "image", "rms_mm", "mean_mm", "coverage", "landmark_rms_mm", "max_abs_alpha"}``
        (the image path relative to ``folder``'s parent).
    """
    from mmbuild.uv.render import render_mesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    to_model = fit.pose.inverse()
    v = fit.refined if fit.refined is not None else fit.vertices
    panels = [render_mesh(to_model.apply(mesh.vertices), mesh.faces, mesh.vertex_colors, size=size,
                          rasteriser=rasteriser),
              render_mesh(to_model.apply(v), model.faces, None if fit.colors is None else np.clip(fit.colors, 0, 1),
                          size=size, rasteriser=rasteriser),
              render_mesh(to_model.apply(v), model.faces, _heat(fit.residual, 3.0), size=size, rasteriser=rasteriser)]
    img = np.concatenate([p[..., :3] for p in panels], axis=1)
    write_image(folder / f"{mesh.name}.fit.png", img)
    a = np.abs(fit.alpha)
    return {"name": mesh.name, "image": f"{folder.name}/{mesh.name}.fit.png", "rms_mm": fit.rms,
            "mean_mm": fit.mean_distance, "coverage": fit.coverage, "landmark_rms_mm": fit.landmark_rms,
            "max_abs_alpha": float(a.max()) if a.size else 0.0}


def write_fit_report(out, rows: list, failed: list) -> Path:
    """``OUT/index.html`` for a batch of fits: each scan's renders and numbers, and the refusals.

    Parameters
    ----------
    out : path-like
    rows : list of dict
        From :func:`fit_renders`.
    failed : list of dict
        ``{"scan", "error"}`` per scan that was not fitted.

    Returns
    -------
    pathlib.Path
    """
    out = Path(out)
    e = html.escape
    parts = [f"<!doctype html><html lang=en><head><meta charset=utf-8><title>mmbuild fits ({len(rows)})</title>"
             f"<style>{_STYLE}</style></head><body><h1>Fits of the model to {len(rows)} scan(s)</h1>",
             "<p>Each row: the scan, the fitted model, and the fit coloured by its distance to the scan "
             "(blue 0 – red 3 mm; grey: no scan surface there).</p><table><tr><th>scan</th><th>renders</th>"
             "<th>RMS (mm)</th><th>mean (mm)</th><th>matched</th><th>landmarks (mm)</th><th>max |α| (σ)</th></tr>"]
    for r in rows:
        lm = "–" if r["landmark_rms_mm"] is None else f"{r['landmark_rms_mm']:.2f}"
        parts.append(f'<tr><td>{e(r["name"])}</td><td><img src="{e(r["image"])}" alt="{e(r["name"])} fit"></td>'
                     f"<td>{r['rms_mm']:.2f}</td><td>{r['mean_mm']:.2f}</td><td>{100 * r['coverage']:.0f}%</td>"
                     f"<td>{lm}</td><td>{r['max_abs_alpha']:.1f}</td></tr>")
    parts.append(f"</table><h2>Not fitted ({len(failed)})</h2>")
    parts.append("<table><tr><th>scan</th><th>why</th></tr>" + "".join(
        f"<tr><td>{e(str(f.get('scan')))}</td><td>{e(str(f.get('error')))}</td></tr>" for f in failed) + "</table>"
        if failed else "<p>none</p>")
    parts.append("</body></html>")
    page = out / "index.html"
    save_text(page, "\n".join(parts) + "\n")
    return page

