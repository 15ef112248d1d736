"""Dense optical flow between UV images, regularised for holes and textureless skin.

After the landmark TPS (:mod:`mmbuild.align.tps`) a scan's UV images are roughly on the reference
layout; optical flow between the warped scan image and the reference adds the detail between
landmarks ("Functional Faces", sec. 6). Blanz and Vetter's UV-space flow "required a flow
regularisation step to deal with drift artefacts" ("Optimal UV spaces", sec. 1): here that is
a confidence-weighted smoothing and a thin-plate fill of unreliable pixels.

Convention
----------
``flow_ts[y, x] = (dx, dy)`` takes **target** pixel ``p = (x, y)`` to the **source**: sampling
the source at ``p + flow_ts[p]`` reproduces the target at ``p`` (OpenCV's ``calc(I0=target,
I1=source)``). So ``identity + flow_ts`` is a backward map for :func:`mmbuild.align.warps.warp_image`
(:func:`flow_to_map`). To chain with a TPS map ``map_ts`` (reference -> scan): estimate the flow
with the reference as target and the TPS-warped scan as source; ``compose_maps(map_ts,
flow_ts)`` is then the refined reference -> scan map, and the original scan images are
resampled once through it::

    warped = warp_to_reference([texture], scan_px, ref_px, mask=scan_mask)
    flow_ts = estimate_flow(reference_texture, warped.images[0], mask=reference_mask,
                            source_mask=warped.mask)
    map_ts = compose_maps(warped.map_xy, flow_ts)
    texture_on_reference = warp_image(texture, map_ts, mask=scan_mask)

What :func:`estimate_flow` does
-------------------------------
1. Reduce each image to one 8-bit guidance channel: each channel is robustly standardised
   (median and inter-quartile range over both images' valid pixels), the channels are
   projected on their first principal component (common to both images; RGB gives roughly
   luminance), and each image is stretched between its own 0.5 and 99.5 % quantiles inside its
   mask (``normalise="each"``: exposure differences between scans cancel) or both by their
   joint quantiles (``"joint"``).
2. Replace pixels without data (mask False, or NaN) by a smooth thin-plate fill of the image's
   own valid content: a filled region carries no texture, so it cannot pull the flow (filling
   it with the other image's content instead would pull the flow there towards zero).
3. Estimate the flow: DIS (coarse-to-fine patch search, with its own variational refinement
   per scale), Farneback, or DeepFlow.
4. Regularise. Each pixel gets a confidence: texture reliability (the smaller eigenvalue of
   the structure tensor, in the target at ``p`` and in the source at ``p + flow``, relative to
   ``texture_threshold``), eroded by ``texture_margin`` because a textureless patch's garbage
   leaks about a patch size into its surroundings; zero unless the target is valid at ``p``
   and the source at ``p + flow`` (both masks eroded by ``mask_margin``); zero where
   ``|flow| > max_flow_px``. The flow is smoothed by a confidence-weighted, normalised Gaussian
   (``smooth``) and blended, by confidence, with a weighted thin-plate fit of itself (bilinear
   on a ~64-cell grid, bending length ``fill_scale``), so holes and constant patches take a
   smooth minimum-bending interpolation of their surroundings instead of garbage; outside the
   target mask the fit extends the flow smoothly, decaying to 0 over ~256 px (or
   ``outside="zero"``).
5. With ``refine``: OpenCV's variational refinement, started from the regularised field, and
   the regularisation again.

Measured at 1024 x 1024 on a texture of noise and blobs at five scales ("synthetic") and on a
photo crop of a face with hair, shirt and dark background (menpo3d ``james.jpg``, BSD-3), both
warped by a smooth field of mean 5.0 px / max 11.2 px: mean / 99th-percentile end-point error
(px) over pixels whose true source lies in the image, and single-thread CPU seconds of the whole
call (the shared 2-core machine was too busy for meaningful wall times; with 2 threads on a
quiet machine wall time is lower, e.g. raw DIS medium 0.06 s, + refinement 0.24 s):

============================================  ==========================  ==========================
``estimate_flow`` options                     synthetic                   james.jpg
============================================  ==========================  ==========================
``preset="ultrafast", refine=False``          0.18 s  0.227 / 0.77        0.18 s  0.657 / 3.92
``preset="fast", refine=False``               0.19 s  0.166 / 0.55        0.18 s  0.483 / 2.45
``preset="fast"``                             0.44 s  0.078 / 0.25        0.45 s  0.324 / 2.13
``preset="medium", refine=False``             0.30 s  0.056 / 0.17        0.27 s  0.137 / 0.88
``preset="medium"``                           0.66 s  0.032 / 0.09        0.55 s  0.092 / 0.61
``preset="fine"`` (default)                   1.13 s  0.024 / 0.07        0.98 s  0.046 / 0.37
``method="farneback"``                        0.75 s  0.036 / 0.12        0.82 s  2.28 / 10.7
``method="deepflow"``                         3.6 s   0.025 / 0.07        3.6 s   0.050 / 0.45
raw OpenCV DIS medium (no pre/post)           0.11 s  0.063 / 0.22        0.11 s  0.236 / 1.97
raw OpenCV DIS medium + refinement            0.27 s  0.042 / 0.14        0.27 s  0.191 / 1.92
============================================  ==========================  ==========================

The default (DIS ``fine``: medium down to full resolution, + refinement) is the most accurate
here, DeepFlow included, at a quarter of DeepFlow's cost; ``preset="medium"`` costs ~0.55x and
doubles the error on the photo. The regularisation is what makes the photo work: the raw
OpenCV flow's 99th percentile error is 5x larger (in the dark background and on the shirt).
Farneback fails on the photo. Iterating (warp, re-estimate, compose) measured worse than the
variational refinement, so it is not offered.
"""

from __future__ import annotations

import functools
import logging

import cv2
import numpy as np
import scipy.sparse as sp

from mmbuild.align.warps import coarse_axis, finite_pixels, identity_map, upsample_coarse, warp_image, warp_mask
from mmbuild.errors import InputError

__all__ = [
    "estimate_flow",
    "compose_maps",
    "flow_to_map",
    "map_to_flow",
    "warp_by_flow",
    "METHODS",
    "PRESETS",
]

log = logging.getLogger(__name__)

METHODS = ("dis", "farneback", "deepflow")
_DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
                "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
                "fine": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}
PRESETS = tuple(_DIS_PRESETS)

# Far from any confident pixel the thin-plate fill decays to zero over about this many pixels.
_FILL_DECAY_PX = 256.0


# --- maps and flows ------------------------------------------------------------------------------


def _check_field(field, name: str) -> np.ndarray:
    f = np.asarray(field)
    if f.ndim != 3 or f.shape[2] != 2:
        raise InputError(name, f"must have shape (H, W, 2), got {f.shape}")
    return np.ascontiguousarray(f, dtype=np.float32)


def flow_to_map(flow_ts) -> np.ndarray:
    """Backward map ``identity + flow_ts``.

    Parameters
    ----------
    flow_ts : (H, W, 2) float

    Returns
    -------
    (H, W, 2) float32
        ``map[y, x] = (x, y) + flow_ts[y, x]``: where each target pixel samples the source.
    """
    f = _check_field(flow_ts, "flow_ts")
    return identity_map(f.shape) + f


def map_to_flow(map_xy) -> np.ndarray:
    """Inverse of :func:`flow_to_map`.

    Parameters
    ----------
    map_xy : (H, W, 2) float

    Returns
    -------
    (H, W, 2) float32
        ``map_xy - identity``.
    """
    m = _check_field(map_xy, "map_xy")
    return m - identity_map(m.shape)


def compose_maps(map_a, flow) -> np.ndarray:
    """Chain a backward map with a flow defined on its output, without resampling twice.

    ``combined[p] = map_a(p + flow[p])``, ``map_a`` interpolated bilinearly (its displacement
    ``map_a - identity`` is what gets interpolated, so an affine ``map_a`` composes exactly).
    Typical use: ``map_a`` a TPS dense map (reference -> scan) and ``flow`` the ``flow_ts``
    estimated with the reference as target and the TPS-warped scan as source; the result maps
    reference pixels straight to positions in the original scan.

    Parameters
    ----------
    map_a : (Ha, Wa, 2) float
        Backward map: ``map_a[y, x]`` = source position of intermediate pixel ``(x, y)``.
    flow : (H, W, 2) float
        Flow from output pixels into the intermediate image (``flow_ts`` convention), usually
        with ``H, W = Ha, Wa``. Positions outside the intermediate image take the displacement
        of its nearest edge pixel (they are usually invalid in the source anyway, which
        :func:`mmbuild.align.warps.warp_mask` of the result reports).

    Returns
    -------
    (H, W, 2) float32
        ``combined[y, x]`` = position in the original source.
    """
    a = _check_field(map_a, "map_a")
    f = _check_field(flow, "flow")
    q = identity_map(f.shape) + f
    disp = a - identity_map(a.shape)
    # One channel at a time: OpenCV's 2-channel float remap quantises positions to 1/32 px.
    d_q = [cv2.remap(np.ascontiguousarray(disp[..., c]), q, None, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE) for c in range(2)]
    return q + np.stack(d_q, axis=2)


def warp_by_flow(source, flow_ts, *, mask=None, interpolation: str = "linear",
                 border: float = np.nan) -> np.ndarray:
    """Resample ``source`` onto the target's pixel grid: ``out[p] = source(p + flow_ts[p])``.

    Parameters
    ----------
    source : (H, W) or (H, W, C) float
    flow_ts : (H, W, 2) float
    mask, interpolation, border
        As in :func:`mmbuild.align.warps.warp_image`.

    Returns
    -------
    (H, W) or (H, W, C) float32
    """
    return warp_image(source, flow_to_map(flow_ts), mask=mask, interpolation=interpolation,
                      border=border)


# --- thin-plate fit on a coarse grid -------------------------------------------------------------


def _fill_stride(shape) -> int:
    """Power-of-two stride (>= 4 px) giving ~64 cells across the larger side: enough for a
    smooth fill, and the sparse factorisation stays at a few thousand unknowns."""
    return 1 << max(2, int(np.ceil(np.log2(max(shape[:2]) / 64.0))))


def _axis_cells(n_px: int, stride: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Along one axis: fraction of each pixel within its coarse cell, cell starts, node count."""
    nodes = coarse_axis(n_px, stride)
    g = (np.arange(n_px) - nodes[0]) / stride
    j = np.minimum(np.floor(g).astype(np.int64), nodes.size - 2)
    starts = np.flatnonzero(np.r_[True, j[1:] != j[:-1]])
    return g - j, starts, nodes.size


def _thin_plate_fit(values: np.ndarray, weights: np.ndarray, *, stride: int, length: float,
                    decay: float = _FILL_DECAY_PX) -> np.ndarray:
    """Smooth field fitted to weighted samples with a thin-plate (bending) penalty.

    Minimises ``sum_p w_p |u(p) - v_p|^2 + length^4 * integral(u_xx^2 + 2 u_xy^2 + u_yy^2)
    + (length / decay)^4 * sum_p |u(p)|^2`` over ``u`` bilinear on the
    :func:`mmbuild.align.warps.coarse_axis` grid. Where the weights vanish ``u`` is the minimum-bending
    interpolation of its surroundings (exact for affine fields, close for smooth ones); far
    from any data it decays to 0 over about ``decay`` pixels.

    Parameters
    ----------
    values : (H, W, C) float32
    weights : (H, W) float32, >= 0
    stride : int
        Grid spacing in pixels.
    length : float
        Bending length in pixels (larger = stiffer).
    decay : float

    Returns
    -------
    (H, W, C) float32
    """
    H, W, C = values.shape
    tx, sx, nx = _axis_cells(W, stride)
    ty, sy, ny = _axis_cells(H, stride)
    ncx, ncy = sx.size, sy.size
    w = weights.astype(np.float32)
    wv = w[..., None] * values.astype(np.float32)
    txf = tx.astype(np.float32)[None, :]
    tyf = ty[:, None]

    def cells_x(a: np.ndarray) -> np.ndarray:
        return np.add.reduceat(a, sx, axis=1).astype(np.float64)

    def cells_y(a: np.ndarray) -> np.ndarray:
        return np.add.reduceat(a, sy, axis=0)

    # Normal equations of the data term per cell: sums of w phi_i phi_j for the tent weights
    # (1 - t, t) along each axis, from the moments sum w, sum w t, sum w t^2 (separable: along
    # x at full size, then along y on the reduced arrays).
    wt = w * txf
    mx = (cells_x(w), cells_x(wt), cells_x(wt * txf))
    px = {(0, 0): mx[0] - 2 * mx[1] + mx[2], (0, 1): mx[1] - mx[2], (1, 1): mx[2]}
    S = {}
    for bb, a in px.items():
        m0, m1, m2 = cells_y(a), cells_y(tyf * a), cells_y(tyf * tyf * a)
        S[(0, 0), bb] = m0 - 2 * m1 + m2
        S[(0, 1), bb] = m1 - m2
        S[(1, 1), bb] = m2
    r_all = cells_x(wv)
    r1 = cells_x(wv * txf[..., None])
    B = np.zeros((ny, nx, C))
    for b, rb in ((0, r_all - r1), (1, r1)):
        c_all = cells_y(rb)
        c1 = cells_y(tyf[..., None] * rb)
        B[0:ncy, b:b + ncx] += c_all - c1
        B[1:1 + ncy, b:b + ncx] += c1
    # The system in LAPACK's upper banded form: ab[u - d, j] = A[j - d, j] for the offsets
    # 0 <= d <= u (u = two grid rows, the reach of the bending's second differences).
    u, bend = _bending_band(nx, ny, stride)
    n = nx * ny
    ab = bend * float(length) ** 4  # a new array
    ab[u] += (float(length) / float(decay)) ** 4 * stride**2  # the ridge
    cy, cx = np.meshgrid(np.arange(ncy), np.arange(ncx), indexing="ij")
    for a in (0, 1):
        for b in (0, 1):
            for a2 in (0, 1):
                for b2 in (0, 1):
                    off = (a2 - a) * nx + (b2 - b)
                    if off >= 0:  # cells are distinct, so no index repeats within one term
                        i = ((cy + a) * nx + cx + b).ravel()
                        ab[u - off, i + off] += S[(min(a, a2), max(a, a2)), (min(b, b2), max(b, b2))].ravel()
    U = _solve_spd_banded(ab, B.reshape(n, C))
    return upsample_coarse(U.reshape(ny, nx, C), (H, W), stride)


@functools.lru_cache(maxsize=16)
def _bending_band(nx: int, ny: int, stride: int) -> tuple[int, np.ndarray]:
    """The thin-plate bending matrix of an ``ny x nx`` node grid in upper banded form
    ``(u + 1, nx ny)``, computed once per grid (read-only)."""
    def second(m: int):
        return sp.diags([np.ones(m - 2), -2 * np.ones(m - 2), np.ones(m - 2)], [0, 1, 2],
                        shape=(m - 2, m))

    def first(m: int):
        return sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m))

    # Bending energy on the grid: sum of squared second differences / stride^2 (the integral
    # of squared second derivatives in pixel units).
    dxx = sp.kron(sp.identity(ny), second(nx))
    dyy = sp.kron(second(ny), sp.identity(nx))
    dxy = sp.kron(first(ny), first(nx))
    R = sp.dia_matrix((dxx.T @ dxx + 2.0 * (dxy.T @ dxy) + dyy.T @ dyy) / stride**2)
    upper = R.offsets >= 0
    u = max(nx + 1, int(R.offsets[upper].max()) if upper.any() else 0)
    band = np.zeros((u + 1, nx * ny))
    for off, row in zip(R.offsets[upper], R.data[upper]):
        band[u - off] += row  # scipy's DIA row k holds R[j - offset_k, j] at column j
    band.setflags(write=False)
    return u, band


def _solve_spd_banded(ab: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A⁻¹ B`` for a symmetric positive-definite ``A`` given in upper banded form ``ab``:
    banded Cholesky (faster here than a sparse LU of the same grid); banded LU where rounding
    leaves ``A`` not quite positive definite."""
    import scipy.linalg as sla

    try:
        return sla.solveh_banded(ab, B, check_finite=False)
    except np.linalg.LinAlgError:
        u, n = ab.shape[0] - 1, ab.shape[1]
        full = np.zeros((2 * u + 1, n))
        full[:u + 1] = ab
        for d in range(1, u + 1):
            full[u + d, :n - d] = ab[u - d, d:]
        return sla.solve_banded((u, u), full, B, check_finite=False)


# --- estimation ----------------------------------------------------------------------------------


def _check_image(img, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[0] < 16 or a.shape[1] < 16 or a.shape[2] < 1:
        raise InputError(name, f"must have shape (H, W) or (H, W, C) with H, W >= 16, "
                               f"got {np.shape(img)}")
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise InputError(name, f"must be a real-valued image, got dtype {a.dtype}")
    return a.astype(np.float32, copy=False)


def _valid_pixels(mask, hw, name: str, img: np.ndarray) -> np.ndarray:
    finite = finite_pixels(img)
    if mask is None:
        return finite
    m = np.asarray(mask)
    if m.shape != hw:
        raise InputError(name, f"must have shape {hw} (the images' H, W), got {m.shape}")
    return m.astype(bool) & finite


def _guidance(target: np.ndarray, source: np.ndarray, mt: np.ndarray, ms: np.ndarray, *,
              normalise: str) -> tuple[np.ndarray, np.ndarray]:
    """Grey guidance images in [0, 255] (module docstring, steps 1-2)."""
    C = target.shape[2]
    # Statistics from a regular subsample (<= ~2 x 250k pixels): robust and cheap.
    step = max(1, int(np.sqrt(mt.size / 250_000)))

    def sample(a: np.ndarray, m: np.ndarray) -> np.ndarray:
        s = a[::step, ::step][m[::step, ::step]]
        return s if s.shape[0] >= 16 else a[m]

    both = np.concatenate([sample(target, mt), sample(source, ms)]).astype(np.float64)
    med = np.median(both, axis=0)
    q1, q3 = np.percentile(both, [25, 75], axis=0)
    spread = q3 - q1
    spread = np.where(spread > 0, spread, np.maximum(both.std(axis=0), 1e-12))
    if C == 1:
        axis = np.ones(1)
    else:
        z = (both - med) / spread
        _, _, vh = np.linalg.svd(z - z.mean(axis=0), full_matrices=False)
        axis = vh[0] * (1.0 if vh[0].sum() >= 0 else -1.0)
    med32, spread32, axis32 = (v.astype(np.float32) for v in (med, spread, axis))
    coef = axis32 / spread32  # grey = sum_c (img_c - med_c) / spread_c * axis_c
    offset = np.float32(med32 @ coef)
    greys = [(img.reshape(-1, C) @ coef).reshape(img.shape[:2]) - offset
             for img in (target, source)]
    if normalise == "joint":
        bounds = [np.percentile(np.concatenate([sample(greys[0], mt), sample(greys[1], ms)]),
                                [0.5, 99.5])] * 2
    else:
        bounds = [np.percentile(sample(g, m), [0.5, 99.5]) for g, m in zip(greys, (mt, ms))]
    out = []
    for g, m, (lo, hi) in zip(greys, (mt, ms), bounds):
        g = np.clip((g - lo) * (255.0 / max(hi - lo, 1e-12)), 0.0, 255.0)
        g = np.where(m, g, 0.0).astype(np.float32)
        if not m.all():
            fill = _thin_plate_fit(g[..., None], m.astype(np.float32), stride=_fill_stride(g.shape),
                                   length=4.0)[..., 0]
            g = np.where(m, g, np.clip(fill, 0.0, 255.0)).astype(np.float32)
        out.append(g)
    return out[0], out[1]


def _min_eig(grey: np.ndarray, sigma: float) -> np.ndarray:
    """Smaller eigenvalue of the structure tensor (grey levels^2 per pixel^2)."""
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma)
    return np.maximum(0.5 * (jxx + jyy) - np.sqrt(0.25 * (jxx - jyy) ** 2 + jxy * jxy), 0.0)


def _raw_flow(T8: np.ndarray, S8: np.ndarray, method: str, preset: str) -> np.ndarray:
    """The estimator itself on 8-bit guidance images (``calc(I0=target, I1=source)``)."""
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        if preset == "fine":
            dis.setFinestScale(0)
        flow = dis.calc(T8, S8, None)
    elif method == "farneback":
        flow = cv2.calcOpticalFlowFarneback(T8, S8, None, 0.5, 5, 15, 5, 7, 1.5, 0)
    else:
        flow = cv2.optflow.createOptFlow_DeepFlow().calc(T8, S8, None)
    return np.ascontiguousarray(flow, dtype=np.float32)


def _regularise(flow: np.ndarray, conf: np.ndarray, *, smooth: float, fill_scale: float,
                ) -> np.ndarray:
    """Confidence-weighted smoothing, blended by confidence with a thin-plate fit."""
    if smooth > 0:
        num = cv2.GaussianBlur(flow * conf[..., None], (0, 0), smooth)
        den = cv2.GaussianBlur(conf, (0, 0), smooth)
        np.maximum(den, 1e-6, out=den)  # where den is ~0, num is too (and conf is 0)
        flow = num / den[..., None]
    else:
        flow = flow.copy()
    fill = _thin_plate_fit(flow, conf, stride=_fill_stride(flow.shape), length=fill_scale)
    # conf * flow + (1 - conf) * fill
    flow -= fill
    flow *= conf[..., None]
    flow += fill
    return flow


def _erode(mask: np.ndarray, radius: int, border: int = cv2.BORDER_CONSTANT) -> np.ndarray:
    if radius <= 0:
        return mask
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    src = mask.astype(np.uint8) if mask.dtype == bool else mask
    out = cv2.erode(src, k, borderType=border, borderValue=0)
    return out.astype(bool) if mask.dtype == bool else out


def estimate_flow(target, source, *, method: str = "dis", mask=None, source_mask=None,
                  preset: str = "fine", refine: bool = True, normalise: str = "each",
                  smooth: float = 1.0, texture_threshold: float = 4.0, texture_margin: int = 4,
                  mask_margin: int = 2, fill_scale: float = 4.0,
                  max_flow_px: float | None = None, outside: str = "fill",
                  return_confidence: bool = False):
    """Dense flow taking target pixels to where their content is in the source.

    See the module docstring for the steps and measured accuracy.

    Parameters
    ----------
    target : (H, W) or (H, W, C) float
        The image on whose pixel grid the flow lives (e.g. the reference UV texture): colour in
        ``[0, 1]`` or channels of any scale (e.g. shape-derived); NaN = no data. H, W >= 16.
    source : (H, W) or (H, W, C) float
        Same shape (e.g. the TPS-warped scan image).
    method : {"dis", "farneback", "deepflow"}
    mask : (H, W) bool, optional
        Where the target has data (False = hole, outside the scan). Also used for the source
        unless ``source_mask`` is given. Non-finite pixels never count as data.
    source_mask : (H, W) bool, optional
        Where the source has data.
    preset : {"ultrafast", "fast", "medium", "fine"}
        DIS preset (``"fine"`` = medium down to full resolution, the most accurate; ``"medium"``
        is ~2x faster, see the module docstring); only for ``method="dis"``.
    refine : bool
        Finish with OpenCV's variational refinement (DIS, Farneback; DeepFlow has its own).
    normalise : {"each", "joint"}
        Contrast-stretch each image by its own quantiles, or both by their joint quantiles.
    smooth : float
        Sigma (px) of the confidence-weighted Gaussian applied to the flow; 0 = none.
    texture_threshold : float
        Smaller structure-tensor eigenvalue (8-bit grey levels^2 / px^2, integration sigma
        3 px) at which texture is fully trusted; the confidence falls linearly to 0 below it.
    texture_margin : int
        Radius (px) by which low texture confidence is grown (the estimate at a pixel depends
        on its neighbourhood).
    mask_margin : int
        Radius (px) by which the masks (and the image edges) are eroded for the confidence.
    fill_scale : float
        Bending length (px) of the thin-plate fit that fills unreliable pixels.
    max_flow_px : float, optional
        Longer flow is an outlier (confidence 0, re-interpolated), and the result is clamped to
        this length.
    outside : {"fill", "zero"}
        Flow where the target has no data: the smooth extension, or 0.
    return_confidence : bool
        Also return the final confidence map.

    Returns
    -------
    flow_ts : (H, W, 2) float32
        ``source(p + flow_ts[p]) ~= target(p)``.
    confidence : (H, W) float32
        Only with ``return_confidence``: per-pixel confidence in ``[0, 1]`` of the estimate
        before regularisation (0 = the flow there is interpolated).

    Raises
    ------
    InputError
        For mismatched shapes, unknown options, or images with (almost) no valid pixels.
    """
    tgt = _check_image(target, "target")
    src = _check_image(source, "source")
    if src.shape != tgt.shape:
        raise InputError("source", f"must have the target's shape {np.shape(target)}, "
                                   f"got {np.shape(source)}")
    for name, value, allowed in (("method", method, METHODS), ("preset", preset, PRESETS),
                                 ("normalise", normalise, ("each", "joint")),
                                 ("outside", outside, ("fill", "zero"))):
        if value not in allowed:
            raise InputError(name, f"must be one of {allowed}, got {value!r}")
    if not (np.isfinite(smooth) and smooth >= 0):
        raise InputError("smooth", f"must be a finite number >= 0, got {smooth!r}")
    for name, value in (("texture_threshold", texture_threshold), ("fill_scale", fill_scale)):
        if not (np.isfinite(value) and value > 0):
            raise InputError(name, f"must be a finite number > 0, got {value!r}")
    for name, value in (("texture_margin", texture_margin), ("mask_margin", mask_margin)):
        if int(value) != value or value < 0:
            raise InputError(name, f"must be an integer >= 0, got {value!r}")
    if max_flow_px is not None and not (np.isfinite(max_flow_px) and max_flow_px > 0):
        raise InputError("max_flow_px", f"must be a number > 0 or None, got {max_flow_px!r}")
    H, W = tgt.shape[:2]
    mt = _valid_pixels(mask, (H, W), "mask", tgt)
    ms = _valid_pixels(mask if source_mask is None else source_mask, (H, W),
                       "mask" if source_mask is None else "source_mask", src)
    if mt.sum() < 64 or ms.sum() < 64:
        raise InputError("mask" if mt.sum() < 64 else "source_mask",
                         "the target or the source has (almost) no valid pixels")

    T, S = _guidance(tgt, src, mt, ms, normalise=normalise)
    T8 = np.round(T).astype(np.uint8)
    S8 = np.round(S).astype(np.uint8)
    mt_e = _erode(mt, int(mask_margin))
    ms_e = _erode(ms, int(mask_margin))
    lam_t = _min_eig(T, 3.0)
    lam_s = _min_eig(S, 3.0)

    def confidence(flow: np.ndarray) -> np.ndarray:
        fmap = identity_map((H, W)) + flow
        lam = np.minimum(lam_t, cv2.remap(lam_s, fmap, None, cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_REPLICATE))
        conf = np.clip(lam / texture_threshold, 0.0, 1.0).astype(np.float32)
        conf[~(mt_e & warp_mask(ms_e, fmap))] = 0.0
        conf = _erode(conf, int(texture_margin), cv2.BORDER_REPLICATE)
        if max_flow_px is not None:
            conf[np.hypot(flow[..., 0], flow[..., 1]) > max_flow_px] = 0.0
        return conf

    flow = _raw_flow(T8, S8, method, preset)
    conf = confidence(flow)
    if not np.any(conf > 0):
        log.warning("estimate_flow: no pixel has reliable texture; returning zero flow")
        out = np.zeros((H, W, 2), np.float32)
        return (out, conf) if return_confidence else out
    flow = _regularise(flow, conf, smooth=smooth, fill_scale=fill_scale)
    if refine and method != "deepflow":
        # Started from the regularised field, so textureless areas begin with their
        # interpolated flow instead of dragging garbage into their borders.
        flow = cv2.VariationalRefinement_create().calc(T8, S8, flow)
        conf = confidence(flow)
        flow = _regularise(flow, conf, smooth=smooth, fill_scale=fill_scale)
    if outside == "zero":
        flow[~mt] = 0.0
    if max_flow_px is not None:
        mag = np.hypot(flow[..., 0], flow[..., 1])
        over = mag > max_flow_px
        flow[over] *= (max_flow_px / mag[over])[:, None]
    log.debug("estimate_flow: %s/%s, mean |flow| %.3f px, mean confidence %.3f", method,
              preset, float(np.hypot(flow[..., 0], flow[..., 1]).mean()), float(conf.mean()))
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    return (flow, conf) if return_confidence else flow
