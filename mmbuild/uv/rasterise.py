"""Offscreen UV rasterisation with moderngl, and per-pixel interpolation in numpy.

The GPU does one thing: for every pixel of the UV image it finds the
outermost triangle covering the pixel centre and writes its index and the
barycentric coordinates of the centre (``shaders/uv_raster.*``). Everything
else — XYZ position, normals, a texture sampled through the scan's own UVs,
any per-vertex scalar — is interpolated from that in numpy by
:func:`interpolate` and :func:`sample_texture`, so one render serves every
attribute.

Contexts come from :func:`create_context` (headless EGL first, e.g. Mesa
llvmpipe on a machine without GPU); a caller may pass its own context to
:class:`UVRasteriser`. GLSL files are found by :func:`load_shader`, which works
for installed, editable and source-tree use.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from mmbuild.uv.layout import UVTriangles, triangles_in_unit_square

__all__ = [
    "create_context",
    "load_shader",
    "Rasterisation",
    "UVRasteriser",
    "interpolate",
    "sample_texture",
]

log = logging.getLogger(__name__)

_MAX_IDS = 1 << 24  # soup triangle ids travel as float32: exact below 2^24


def create_context(*, backend: str | None = "egl"):
    """Create a standalone (headless) OpenGL 3.3+ context.

    Parameters
    ----------
    backend : str or None
        ``"egl"`` (default; needs libEGL, e.g. Mesa) — if that fails the
        platform default standalone context is tried. ``None``: platform default.

    Returns
    -------
    moderngl.Context
        The caller owns it: call ``ctx.release()`` when done.
    """
    import moderngl

    errors = []
    for b in ([backend] if backend else []) + [None]:
        try:
            ctx = moderngl.create_standalone_context(require=330, **({"backend": b} if b else {}))
            log.debug("OpenGL context: %s / %s", ctx.info.get("GL_RENDERER"), ctx.info.get("GL_VERSION"))
            return ctx
        except Exception as exc:  # noqa: BLE001 - report every attempt
            errors.append(f"{b or 'default'}: {exc}")
    raise RuntimeError("could not create a headless OpenGL 3.3 context (" + "; ".join(errors) +
                       "). On Debian/Ubuntu install libegl1 and libgl1-mesa-dri.")


def load_shader(name: str) -> str:
    """Return the source of ``shaders/<name>``.

    Parameters
    ----------
    name : str
        File name, e.g. ``"uv_raster.vert"``.
    """
    try:
        from importlib.resources import files

        res = files("mmbuild.shaders").joinpath(name)
        if res.is_file():
            return res.read_text(encoding="utf-8")
    except ModuleNotFoundError:
        pass
    path = Path(__file__).resolve().parents[2] / "shaders" / name
    if not path.is_file():
        raise FileNotFoundError(f"shader {name!r} not found in the mmbuild.shaders package or {path.parent}")
    return path.read_text(encoding="utf-8")


@dataclass(frozen=True)
class Rasterisation:
    """Which mesh face covers each pixel, and where.

    Attributes
    ----------
    face_id : (H, W) int64
        Mesh face index per pixel, ``-1`` where no face covers the pixel centre.
    bary : (H, W, 3) float32
        Barycentric coordinates of the pixel centre in that face (zeros where empty).
    """

    face_id: np.ndarray
    bary: np.ndarray

    @cached_property
    def mask(self) -> np.ndarray:
        """(H, W) bool: covered pixels."""
        return self.face_id >= 0

    @cached_property
    def covered(self):
        """``(pixels (p,) flat indices, face ids (p,), barycentrics (p, 3) float32)`` of the
        covered pixels, computed once and shared by every interpolation."""
        pix = np.flatnonzero(self.mask.ravel())
        return pix, np.take(self.face_id.ravel(), pix), np.take(self.bary.reshape(-1, 3), pix, axis=0)

    @property
    def size(self) -> tuple:
        """``(H, W)``."""
        return self.face_id.shape


def _check_soup(soup: UVTriangles):
    if soup.corners.ndim != 3 or soup.corners.shape[1:] != (3, 2):
        raise ValueError(f"soup.corners must have shape (T, 3, 2), got {soup.corners.shape}")
    if soup.depth.shape != soup.corners.shape[:2]:
        raise ValueError(f"soup.depth must have shape {soup.corners.shape[:2]}, got {soup.depth.shape}")


def _depth01(depth: np.ndarray) -> np.ndarray:
    """Radial distance -> [0.01, 0.99], outermost smallest (kept by GL_LESS)."""
    if depth.size == 0:
        return depth
    lo, hi = float(depth.min()), float(depth.max())
    span = hi - lo if hi > lo else 1.0
    return 0.01 + 0.98 * (hi - depth) / span


class UVRasteriser:
    """Renders :class:`~mmbuild.uv.layout.UVTriangles` into a :class:`Rasterisation`.

    Holds one shader program (and the context, if it made it); reuse it for a
    whole batch of scans, and call :meth:`release` (or use ``with``) at the end.

    Parameters
    ----------
    ctx : moderngl.Context, optional
        An existing context; by default one is made by :func:`create_context`
        and released with the rasteriser.
    """

    def __init__(self, ctx=None):
        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        with self.ctx:
            self.program = self.ctx.program(vertex_shader=load_shader("uv_raster.vert"),
                                            fragment_shader=load_shader("uv_raster.frag"))
        self._fbo = None
        self._fbo_size = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()

    def release(self) -> None:
        """Free the GL objects (and the context if this rasteriser created it)."""
        if self.ctx is None:
            return
        with self.ctx:
            self._free_fbo()
            if self.program is not None:
                self.program.release()
                self.program = None
        if self._own_ctx:
            self.ctx.release()
        self.ctx = None

    def _free_fbo(self):
        if self._fbo is not None:
            for obj in (self._fbo, *self._fbo_parts):
                obj.release()
        self._fbo = None
        self._fbo_size = None

    def _framebuffer(self, size):
        h, w = size
        if self._fbo_size != (h, w):
            self._free_fbo()
            color = self.ctx.texture((w, h), 4, dtype="f4")
            depth = self.ctx.depth_renderbuffer((w, h))
            self._fbo = self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
            self._fbo_parts = (color, depth)
            self._fbo_size = (h, w)
        return self._fbo

    def rasterise(self, soup: UVTriangles, size) -> Rasterisation:
        """Rasterise a UV triangle soup.

        Parameters
        ----------
        soup : UVTriangles
        size : int or (int, int)
            Image size, square ``S`` or ``(H, W)``.

        Returns
        -------
        Rasterisation
            Row 0 is the top of the UV image (``v = 1``).
        """
        if self.ctx is None:
            raise RuntimeError("this UVRasteriser has been released")
        _check_soup(soup)
        h, w = (size, size) if np.isscalar(size) else tuple(int(s) for s in size)
        if h < 1 or w < 1 or max(h, w) > 16384:
            raise ValueError(f"size must be between 1 and 16384 pixels, got {(h, w)}")
        vis = np.flatnonzero(triangles_in_unit_square(soup.corners))
        if vis.size >= _MAX_IDS:
            raise ValueError(f"{vis.size} visible triangles exceed the rasteriser's limit of {_MAX_IDS}")
        data = np.empty((vis.size, 3, 3), dtype=np.float32)
        data[:, :, :2] = soup.corners[vis]
        data[:, :, 2] = _depth01(soup.depth[vis])

        import moderngl

        # make this context current: another context created (or released) since would
        # otherwise receive these calls
        with self.ctx:
            fbo = self._framebuffer((h, w))
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            self.ctx.enable(moderngl.DEPTH_TEST)
            self.ctx.disable(moderngl.CULL_FACE)
            self.ctx.disable(moderngl.BLEND)
            if vis.size:
                vbo = self.ctx.buffer(data.tobytes())
                vao = self.ctx.vertex_array(self.program, [(vbo, "3f", "in_position")])
                try:
                    vao.render(moderngl.TRIANGLES, vertices=3 * vis.size)
                finally:
                    vao.release()
                    vbo.release()
            raw = np.frombuffer(fbo.read(components=4, dtype="f4"), dtype=np.float32).reshape(h, w, 4)
        raw = raw[::-1]  # GL row 0 is the bottom
        # alpha holds 1 + the index into ``vis`` (0: no triangle); one lookup gives the face id
        ids = np.rint(raw[:, :, 3]).astype(np.int64)
        face_id = np.take(np.concatenate([[-1], soup.face_ids[vis]]), ids)
        hit = ids >= 1
        bary = cv2.copyTo(np.ascontiguousarray(raw[:, :, :3]), hit.view(np.uint8), np.zeros((h, w, 3), np.float32))
        return Rasterisation(face_id=face_id, bary=bary)


def interpolate(raster: Rasterisation, faces: np.ndarray, values: np.ndarray, *,
                fill: float = np.nan) -> np.ndarray:
    """Interpolate a per-vertex (or per-corner-index) attribute into the UV image.

    Parameters
    ----------
    raster : Rasterisation
    faces : (m, 3) int64
        Indices into ``values`` per face corner (the mesh ``faces``, or
        ``faces_uv`` for texture coordinates).
    values : (n,) or (n, C) array
    fill : float
        Value of uncovered pixels.

    Returns
    -------
    (H, W, C) float32
        (``(H, W)`` when ``values`` is 1-D).
    """
    vals = np.asarray(values)
    one_d = vals.ndim == 1
    if one_d:
        vals = vals[:, None]
    if vals.ndim != 2:
        raise ValueError(f"values must have shape (n,) or (n, C), got {np.shape(values)}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {f.shape}")
    h, w = raster.size
    out = np.full((h * w, vals.shape[1]), fill, dtype=np.float32)
    pix, fid, b = raster.covered
    if fid.size:
        if fid.max() >= f.shape[0]:
            raise ValueError(f"the rasterisation refers to face {int(fid.max())} but faces has {f.shape[0]} rows")
        # np.take: 2-5x faster than fancy indexing for these row gathers, same values
        corners = np.take(f, fid, axis=0)  # (p, 3)
        v32 = vals.astype(np.float32, copy=False)  # the images are float32 anyway
        acc = b[:, 0:1] * np.take(v32, corners[:, 0], axis=0)
        acc += b[:, 1:2] * np.take(v32, corners[:, 1], axis=0)
        acc += b[:, 2:3] * np.take(v32, corners[:, 2], axis=0)
        out[pix] = acc
    out = out.reshape(h, w, vals.shape[1])
    return out[:, :, 0] if one_d else out


def sample_texture(raster: Rasterisation, faces_uv: np.ndarray, uv: np.ndarray, texture: np.ndarray, *,
                   fill: float = np.nan) -> np.ndarray:
    """Sample a scan's own texture into the UV image through its own UVs.

    Each pixel's texture coordinate is interpolated from the covering face's
    corner UVs, so atlases that are not contiguous (photo atlases, charts) are
    re-textured correctly; the texture is then sampled bilinearly.

    Parameters
    ----------
    raster : Rasterisation
    faces_uv : (m, 3) int64
    uv : (t, 2) float64
        Origin bottom-left, ``v`` up.
    texture : (Ht, Wt, C) float32
        Row 0 at the top.
    fill : float

    Returns
    -------
    (H, W, C) float32
    """
    tex = np.asarray(texture, dtype=np.float32)
    if tex.ndim == 2:
        tex = tex[:, :, None]
    if tex.ndim != 3:
        raise ValueError(f"texture must have shape (H, W, C), got {np.shape(texture)}")
    th, tw, c = tex.shape
    st = interpolate(raster, faces_uv, uv, fill=np.nan)  # (H, W, 2)
    mx = (st[:, :, 0] * tw - 0.5).astype(np.float32)
    my = ((1.0 - st[:, :, 1]) * th - 0.5).astype(np.float32)
    bad = ~raster.mask
    mx[bad] = -1e4
    my[bad] = -1e4
    chans = []
    # OpenCV 5 remaps float32 with exact bilinear weights only for 1, 3 or 4 channels
    bounds = [(c0, min(c0 + 4, c)) for c0 in range(0, c, 4)]
    bounds = [(a, a + 1) if b - a == 2 else (a, b) for a, b in bounds] + \
        [(a + 1, b) for a, b in bounds if b - a == 2]
    for c0, c1 in sorted(bounds):
        part = np.ascontiguousarray(tex[:, :, c0:c1])
        s = cv2.remap(part, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        chans.append(s.reshape(s.shape[0], s.shape[1], -1))
    out = np.concatenate(chans, axis=2)
    out[bad] = fill
    return out
