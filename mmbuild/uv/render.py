"""Shaded pictures of meshes (model instances, registered scans, morphs), offscreen.

The mesh is seen orthographically along ``-z`` after an optional rotation (a placed face
looks down ``+z``, so the default view is frontal). The moderngl rasteriser of
:mod:`mmbuild.uv.rasterise` finds the nearest face under every pixel (face id + barycentrics,
the surface with the largest ``z`` kept), and the shading is done in numpy: per-vertex
normals and colours interpolated, Lambert light from the upper front plus ambient.
"""

from __future__ import annotations

import numpy as np

from mmbuild.errors import InputError
from mmbuild.mesh import vertex_normals
from mmbuild.uv.layout import UVTriangles
from mmbuild.uv.rasterise import UVRasteriser, interpolate

__all__ = ["render_mesh", "view_rotation"]

_LIGHT = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0])


def view_rotation(yaw_deg: float = 0.0, pitch_deg: float = 0.0) -> np.ndarray:
    """Rotation that turns the mesh by ``yaw`` about y, then ``pitch`` about x (degrees).

    Returns
    -------
    (3, 3) float64
    """
    a, b = np.radians(yaw_deg), np.radians(pitch_deg)
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return rx @ ry


def render_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None, *,
                size: int = 512, rotation: np.ndarray | None = None, margin: float = 0.05,
                background: float = 1.0, rasteriser: UVRasteriser | None = None) -> np.ndarray:
    """Render a mesh, shaded, seen along ``-z``.

    Parameters
    ----------
    vertices : (n, 3) float64
        NaN rows (missing vertices) and the faces that use them are left out.
    faces : (m, 3) int64
    colors : (n, 3) float, optional
        Per-vertex RGB in [0, 1]; grey when None.
    size : int
        Image side (pixels); the mesh is fitted inside with ``margin``.
    rotation : (3, 3) float64, optional
        Applied to the vertices first (see :func:`view_rotation`).
    margin : float
        Fraction of the image kept free around the mesh.
    background : float
        Grey level of uncovered pixels.
    rasteriser : UVRasteriser, optional

    Returns
    -------
    (size, size, 4) float32
        RGBA, row 0 at the top; alpha 1 on the mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError("vertices", f"must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise InputError("faces", f"must be (m, 3) indices into {len(v)} vertices, got shape {f.shape}")
    if colors is not None and np.shape(colors) != v.shape:
        raise InputError("colors", f"must have shape {v.shape}, got {np.shape(colors)}")
    ok = np.isfinite(v[:, 0]) & np.isfinite(v[:, 1]) & np.isfinite(v[:, 2])
    f = f[ok[f[:, 0]] & ok[f[:, 1]] & ok[f[:, 2]]]
    if not len(f):
        raise InputError("vertices", "no face has all its vertices")
    if rotation is not None:
        v = v @ np.asarray(rotation, dtype=np.float64).T
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    lo, hi = v[used].min(0), v[used].max(0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1])) / (1.0 - 2.0 * margin)
    centre = 0.5 * (lo + hi)
    v = np.nan_to_num(v)
    xy = (v[:, :2] - centre[:2]) / span + 0.5
    soup = UVTriangles(corners=np.take(xy, f, axis=0), depth=np.take(v[:, 2], f), face_ids=np.arange(len(f)),
                       vertex_uv=np.zeros((0, 3)), fold_fraction=0.0, dropped=0, layout=None)
    own = rasteriser is None
    rast = rasteriser or UVRasteriser()
    try:
        raster = rast.rasterise(soup, (size, size))
    finally:
        if own:
            rast.release()
    n = vertex_normals(v, f)
    nrm = interpolate(raster, f, n, fill=0.0)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=2, keepdims=True), 1e-12)
    shade = 0.25 + 0.75 * np.clip(nrm @ _LIGHT, 0.0, 1.0)
    col = (np.full((raster.size[0], raster.size[1], 3), 0.75, np.float32) if colors is None
           else interpolate(raster, f, np.clip(np.nan_to_num(np.asarray(colors, np.float64)), 0, 1), fill=0.0))
    out = np.full((size, size, 4), background, np.float32)
    m = raster.mask
    out[m, :3] = col[m] * shade[m, None]
    out[..., 3] = m
    return out
