"""Thin-plate splines in 2-D and dense image warps built from them.

This is the landmark-driven step of UV-space correspondence ("Optimal UV spaces", Booth &
Zafeiriou, sec. 3; "Functional Faces", sec. 6): a Bookstein thin-plate spline (TPS) through
landmark pairs lines each scan's UV images (shape XYZ, texture) up with a reference layout.
:mod:`mmbuild.align.flow` then refines the result with optical flow.

Coordinates
-----------
Every point here is in **pixel coordinates** of an image: ``x`` = column, ``y`` = row, pixel
centres at integers, so pixel ``(row i, col j)`` is the point ``(x=j, y=i)`` and an ``H x W``
image covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``. :func:`mmbuild.uv.layout.uv_to_pixel` converts texture
coordinates (origin bottom-left, ``v`` up, pixel centres at ``(j + 0.5) / W`` as an OpenGL
rasteriser samples them).

Direction of a warp
-------------------
A warp is stored as a *backward* map: ``map_xy[y, x] = (xs, ys)`` is the position in the
**source** image from which output pixel ``(x, y)`` takes its value (what ``cv2.remap``
expects). A TPS handed to :func:`dense_map` must therefore map **output (reference)
coordinates -> source (scan) coordinates**. To bring a scan onto the reference layout fit::

    tps = fit_tps(reference_landmarks_px, scan_landmarks_px)   # reference -> scan
    map_xy = dense_map(tps, reference_shape)
    warped = warp_image(scan_image, map_xy, mask=scan_mask)

(:func:`warp_to_reference` does exactly this.) Swapping the two point sets gives the inverse
warp's *forward* map, which is wrong by the full landmark displacement (tens of pixels).

Accuracy and cost of :func:`dense_map`
--------------------------------------
The TPS is evaluated exactly on a coarse grid; the *displacement* ``f(p) - p`` is upsampled
bilinearly and the identity added. An affine TPS is reproduced exactly (to float32 rounding,
< 1e-4 px). The error of a curved one is the bilinear error of the displacement, largest
where the spline bends most: near control points, and more so the closer and the more
independently displaced they are. Measured at 1024 x 1024 against exact evaluation at every
pixel; control points in the central 70 % of the image at least ``0.6 * 717 / sqrt(p)`` px
apart (~52 px for 68, ~19 px for 500), displaced by a smooth face-scale field (mean 17 px, max
34 px) plus iid Gaussian jitter of 1.5 px (4 px in brackets); mean / max error in px:

======  ===========================  ===========================  ===========================
points  stride 4                     stride 8 (default)           stride 16
======  ===========================  ===========================  ===========================
68      0.0010 / 0.035 (0.002/0.09)  0.0041 / 0.110 (0.009/0.29)  0.016 / 0.32 (0.035/0.82)
500     0.0069 / 0.23 (0.018/0.62)   0.027 / 0.62 (0.071/1.65)    0.10 / 1.7 (0.27/4.6)
======  ===========================  ===========================  ===========================

Use stride 4 for hundreds of points. Cost, single-thread CPU seconds (``fit_tps`` +
``dense_map``; the shared 2-core machine was too busy for meaningful wall times): 68 points
7 / 19 / 98 ms at stride 16 / 8 / 4 (solve 0.4 ms), 500 points 47 / 140 / 530 ms (solve 7 ms);
exact evaluation of every pixel 1.3 s and 11 s. :func:`warp_image` (``cv2.remap``) costs 15 /
35 / 76 ms for 1 / 3 / 6 channels at 1024 x 1024.

Pitfall: OpenCV 5.1's float32 bilinear ``remap`` uses exact weights only for 1, 3 or 4
channels; with 2 or more than 4 it quantises sample positions to 1/32 pixel (errors ~0.02 x
the local contrast), so images are remapped in groups of 1, 3 or 4 channels.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.align.warps import (_as_points, _check_mask, _check_shape, coarse_axis, identity_map, upsample_coarse,
                                 warp_image, warp_mask)
from mmbuild.errors import InputError

__all__ = ['TPS', 'fit_tps', 'tps_smoother', 'gcv_regularisation', 'dense_map', 'warp_to_reference', 'ReferenceWarp']

log = logging.getLogger(__name__)

# Points evaluated per chunk times control points: bounds the (k, p) kernel block to ~32 MB.
_EVAL_BLOCK = 4_000_000


def _kernel(r2: np.ndarray) -> np.ndarray:
    """Bookstein's ``U(r) = r^2 log r`` written in terms of ``r^2`` (``U(0) = 0``)."""
    # r2 = 0 gives 0 * log(tiny) = 0 exactly, without a masked (slow) assignment.
    return 0.5 * r2 * np.log(np.maximum(r2, 1e-300))


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distances ``(len(a), len(b))`` between 2-D point sets, computed per axis."""
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    return dx * dx + dy * dy


@dataclass(frozen=True, eq=False)
class TPS:
    """A 2-D thin-plate spline ``f(p) = A^T [1, x, y] + sum_i w_i U(|p - c_i|)``.

    Attributes
    ----------
    control_points : (p, 2) float64
        The centres ``c_i`` (the ``src`` points it was fitted from).
    weights : (p, 2) float64
        Kernel weights ``w_i`` per output coordinate; their columns sum to zero and are
        orthogonal to the control points' coordinates (no affine part).
    affine : (3, 2) float64
        Rows: constant, ``x`` and ``y`` coefficients, so the affine part is
        ``[1, x, y] @ affine``.
    regularisation : float
        The smoothing ``lambda`` it was fitted with (0 = interpolating).
    """

    control_points: np.ndarray
    weights: np.ndarray
    affine: np.ndarray
    regularisation: float = 0.0

    @property
    def n_points(self) -> int:
        return int(self.control_points.shape[0])

    def __call__(self, points) -> np.ndarray:
        """Evaluate the spline exactly.

        Parameters
        ----------
        points : (k, 2) array_like
            Positions to evaluate at (same coordinates as the control points).

        Returns
        -------
        (k, 2) float64
        """
        pts = _as_points(points, "points")
        out = np.empty_like(pts)
        chunk = max(1, _EVAL_BLOCK // max(1, self.n_points))
        for s in range(0, pts.shape[0], chunk):
            q = pts[s:s + chunk]
            out[s:s + chunk] = (self.affine[0] + q @ self.affine[1:]
                                + _kernel(_sq_dists(q, self.control_points)) @ self.weights)
        return out

    def bending_energy(self) -> float:
        """Bending energy ``sum over both coordinates of w^T K w`` (0 for an affine map)."""
        K = _kernel(_sq_dists(self.control_points, self.control_points))
        return float(np.einsum("ij,ik,kj->", self.weights, K, self.weights))


def _regularisation_vector(regularisation, p: int) -> np.ndarray:
    lam = np.asarray(regularisation, dtype=np.float64)
    if lam.ndim == 0:
        lam = np.full(p, float(lam))
    if lam.shape != (p,) or not np.all(np.isfinite(lam)) or np.any(lam < 0):
        raise InputError("regularisation", f"must be a finite number >= 0 or ({p},) of them, "
                                           f"got {np.asarray(regularisation)!r}")
    return lam


def fit_tps(src, dst, *, regularisation=0.0) -> TPS:
    """Fit the thin-plate spline taking ``src[i]`` to ``dst[i]``.

    Solves Bookstein's bordered system in float64::

        [ K + lambda I   P ] [ w ]   [ dst ]
        [ P^T            0 ] [ A ] = [  0  ]

    with ``K_ij = U(|src_i - src_j|)``, ``U(r) = r^2 log r`` and ``P = [1, x, y]``. The solve
    runs on centred, unit-scaled points (same spline, far better conditioned) and the result is
    expressed back in the caller's coordinates.

    Parameters
    ----------
    src : (p, 2) array_like
        Control points (where the spline is anchored), ``p >= 3``, not all on one line.
    dst : (p, 2) array_like
        Their images.
    regularisation : float or (p,) float
        ``lambda >= 0``. 0 interpolates exactly; ``lambda > 0`` gives the smoothing spline that
        minimises ``sum |dst_i - f(src_i)|^2 + lambda * w^T K w`` and tends to the
        least-squares affine map as ``lambda -> inf``. ``lambda`` is in the units of ``K``
        (coordinate units squared): scaling all coordinates by ``s`` needs ``lambda * s^2``
        for the same fit. Duplicate control points are allowed only when ``lambda > 0``.
        A vector gives every control point its own ``lambda_i`` (the spline minimises
        ``sum |dst_i - f(src_i)|^2 / lambda_i + w^T K w``: ``lambda_i`` proportional to the
        variance of point ``i``'s noise, 0 = interpolated exactly).

    Returns
    -------
    TPS

    Raises
    ------
    InputError
        (a ``ValueError``) for wrong shapes, non-finite values, fewer than 3 points,
        collinear or (with ``lambda = 0``) duplicate control points, or a singular system.
    """
    src = _as_points(src, "src")
    dst = _as_points(dst, "dst")
    if src.shape != dst.shape:
        raise InputError("dst", f"must have the same shape as src {src.shape}, got {dst.shape}")
    p = src.shape[0]
    if p < 3:
        raise InputError("src", f"a thin-plate spline needs at least 3 points, got {p}")
    lam_v = _regularisation_vector(regularisation, p)
    lam = float(lam_v.max())

    centre = src.mean(axis=0)
    scale = float(np.sqrt(((src - centre) ** 2).sum(axis=1).mean()))
    if scale == 0.0:
        raise InputError("src", "all control points coincide")
    c = (src - centre) / scale
    sv = np.linalg.svd(c, compute_uv=False)
    if sv[1] < 1e-9 * sv[0]:
        raise InputError("src", "control points are collinear: a thin-plate spline needs "
                                "points spanning both directions")
    if lam_v.min() == 0.0:
        d, idx = cKDTree(c).query(c, k=2)
        dup = np.flatnonzero((d[:, 1] < 1e-9) & (lam_v == 0.0) & (lam_v[idx[:, 1]] == 0.0))
        if dup.size:
            i = int(dup[0])
            raise InputError("src", f"control points {i} and {int(idx[i, 1])} coincide "
                                    f"({src[i].tolist()}); remove duplicates or use "
                                    "regularisation > 0")

    # Same spline in normalised coordinates c = (x - centre) / scale: K = scale^2 K' on the
    # constrained subspace, so lambda' = lambda / scale^2 and w = w' / scale^2.
    K = _kernel(_sq_dists(c, c))
    K[np.diag_indices(p)] += lam_v / scale**2
    P = np.hstack([np.ones((p, 1)), c])
    L = np.zeros((p + 3, p + 3))
    L[:p, :p] = K
    L[:p, p:] = P
    L[p:, :p] = P.T
    rhs = np.zeros((p + 3, 2))
    rhs[:p] = dst
    try:
        sol = np.linalg.solve(L, rhs)
    except np.linalg.LinAlgError as exc:
        raise InputError("src", f"the thin-plate system is singular ({exc}); check for "
                                "duplicate or degenerate control points") from None
    resid = np.abs(L @ sol - rhs).max()
    if not np.all(np.isfinite(sol)) or resid > 1e-6 * max(1.0, np.abs(dst).max()):
        raise InputError("src", f"the thin-plate system is numerically singular (residual "
                                f"{resid:.3g}); check for near-duplicate control points")
    w_n, a_n = sol[:p], sol[p:]
    # Back to caller coordinates: U(r/s) = U(r)/s^2 - (log s / s^2) r^2, and the r^2 terms sum
    # to the constant sum_i w_i |c_i|^2 because sum w = 0 and sum w c = 0.
    weights = w_n / scale**2
    lin = a_n[1:] / scale
    const = (a_n[0] - centre @ lin
             - (np.log(scale) / scale**2) * (w_n.T @ (src ** 2).sum(axis=1)))
    affine = np.vstack([const, lin])
    log.debug("fit_tps: %d points, lambda=%g, residual %.2e", p, lam, resid)
    return TPS(control_points=src.copy(), weights=weights, affine=affine,
               regularisation=lam if np.all(lam_v == lam) else float(lam_v.mean()))


def tps_smoother(src, regularisation) -> np.ndarray:
    """The influence ("hat") matrix of the smoothing TPS on fixed control points.

    For ``f = fit_tps(src, dst, regularisation=lam)``, ``f(src) = A @ dst`` for any ``dst``.

    Parameters
    ----------
    src : (p, 2) array_like
    regularisation : float or (p,) float
        As in :func:`fit_tps`.

    Returns
    -------
    A : (p, p) float64
        Symmetric for a scalar ``lambda``; ``trace(A)`` is the spline's degrees of freedom
        (``p`` when interpolating, 3 in the affine limit).
    """
    src = _as_points(src, "src")
    p = src.shape[0]
    if p < 3:
        raise InputError("src", f"a thin-plate spline needs at least 3 points, got {p}")
    lam_v = _regularisation_vector(regularisation, p)
    centre = src.mean(axis=0)
    scale = float(np.sqrt(((src - centre) ** 2).sum(axis=1).mean()))
    if scale == 0.0:
        raise InputError("src", "all control points coincide")
    c = (src - centre) / scale
    K = _kernel(_sq_dists(c, c))
    L = np.zeros((p + 3, p + 3))
    L[:p, :p] = K + np.diag(lam_v / scale**2)
    L[:p, p:] = np.hstack([np.ones((p, 1)), c])
    L[p:, :p] = L[:p, p:].T
    try:
        M = np.linalg.inv(L)[:p, :p]
    except np.linalg.LinAlgError as exc:
        raise InputError("src", f"the thin-plate system is singular ({exc})") from None
    # fitted = K w + P a = dst - Lambda w, and w = M dst
    return np.eye(p) - (lam_v / scale**2)[:, None] * M


def gcv_regularisation(src, dst, *, candidates=None, weights=None) -> tuple[float, float]:
    """Smoothing ``lambda`` of a TPS chosen by generalised cross-validation, pooled over sets.

    The noise of landmarks is independent from point to point, the shape differences they
    measure are smooth: GCV (Craven & Wahba 1979) picks the ``lambda`` minimising
    ``(RSS / (n p)) / (1 - tr(A) / p)^2`` summed over all point sets, so clean landmarks get
    a nearly interpolating spline and noisy ones a smoothing one; the residual then
    estimates the noise variance.

    Parameters
    ----------
    src : (p, 2) array_like
        Control points shared by every set (e.g. the reference landmarks).
    dst : (N, p, 2) array_like
        The sets' point positions (e.g. every scan's landmarks).
    candidates : (k,) float, optional
        ``lambda`` values to try (default: 0 and 40 values log-spaced over 1e-4 .. 1e3 times
        the mean squared distance of ``src`` to its centroid).
    weights : (p,) float, optional
        Relative noise variance per point (``lambda_i = lambda * weights_i``); default 1.

    Returns
    -------
    lam : float
        The chosen ``lambda`` (in ``src`` units squared, as :func:`fit_tps` takes it).
    sigma2 : float
        Noise variance per coordinate estimated at it, ``RSS / (2 N (p - tr A))``.
    """
    src = _as_points(src, "src")
    Y = np.asarray(dst, dtype=np.float64)
    if Y.ndim == 2:
        Y = Y[None]
    p = src.shape[0]
    if Y.ndim != 3 or Y.shape[1:] != (p, 2) or not np.all(np.isfinite(Y)):
        raise InputError("dst", f"must have shape (N, {p}, 2) and be finite, got {Y.shape}")
    w = np.ones(p) if weights is None else _regularisation_vector(weights, p)
    s2 = float(((src - src.mean(0)) ** 2).sum(1).mean())
    lams = (np.concatenate([[0.0], s2 * np.logspace(-4, 3, 40)]) if candidates is None
            else np.asarray(candidates, dtype=np.float64).ravel())
    best = (np.inf, 0.0, 0.0)
    for lam in lams:
        A = tps_smoother(src, lam * w) if lam > 0 else np.eye(p)
        dof = p - float(np.trace(A))
        if dof < 1e-6:
            continue
        rss = float(((Y - np.einsum("ij,njc->nic", A, Y)) ** 2).sum())
        score = (rss / (Y.shape[0] * p)) / (dof / p) ** 2
        if score < best[0]:
            best = (score, float(lam), rss / (2 * Y.shape[0] * dof))
    if not np.isfinite(best[0]):
        return 0.0, 0.0
    return best[1], best[2]


def dense_map(tps: TPS, shape, *, stride: int = 8) -> np.ndarray:
    """Evaluate a TPS at every pixel of an image, approximately but fast.

    The spline is evaluated exactly on a grid every ``stride`` pixels (covering the image and
    one stride beyond), its displacement ``f(p) - p`` is upsampled with bilinear interpolation
    and the identity grid added. Affine maps are reproduced exactly; see the module docstring
    for the measured error of curved ones (stride 8: ~0.001 px mean, < 0.1 px max).

    Parameters
    ----------
    tps : TPS
        Maps output pixel coordinates to source pixel coordinates (see the module docstring).
    shape : (H, W) or (H, W, ...)
        Output image size.
    stride : int
        Coarse grid spacing in pixels, ``>= 1`` (1 = exact evaluation at every pixel).

    Returns
    -------
    (H, W, 2) float32
        ``map_xy[y, x]`` = source position ``(xs, ys)`` for output pixel ``(x, y)``.
    """
    if not isinstance(tps, TPS):
        raise InputError("tps", f"must be a TPS from fit_tps, got {type(tps).__name__}")
    H, W = _check_shape(shape)
    if int(stride) != stride or stride < 1:
        raise InputError("stride", f"must be a positive integer, got {stride!r}")
    stride = int(stride)
    if stride == 1:
        ident = identity_map((H, W))
        pts = ident.reshape(-1, 2).astype(np.float64)
        return tps(pts).reshape(H, W, 2).astype(np.float32)
    xs, ys = coarse_axis(W, stride), coarse_axis(H, stride)
    if xs.size * ys.size * tps.n_points <= _EVAL_BLOCK:  # one block of tps(grid): kept per point set
        grid, kernel = _grid_kernel(tps.control_points.tobytes(), tps.n_points, H, W, stride)
        f = tps.affine[0] + grid @ tps.affine[1:] + kernel @ tps.weights
    else:
        gx, gy = np.meshgrid(xs, ys)
        grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
        f = tps(grid)
    disp = (f - grid).reshape(ys.size, xs.size, 2)
    out = upsample_coarse(disp, (H, W), stride)
    out += identity_map((H, W))
    return out


@functools.lru_cache(maxsize=2)
def _grid_kernel(points: bytes, n: int, H: int, W: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """The coarse grid of :func:`dense_map` ``(g, 2)`` and its kernel block ``(g, n)`` against
    the control points (read-only; at most ``_EVAL_BLOCK`` entries). Kept for the last two
    control-point sets: splines fitted again and again to the same points (the landmark TPS
    and the flow's anchoring: the reference's landmarks, every scan and round) then cost a
    matrix product each."""
    xs, ys = coarse_axis(W, stride), coarse_axis(H, stride)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    kernel = _kernel(_sq_dists(grid, np.frombuffer(points, np.float64).reshape(n, 2)))
    grid.flags.writeable = False
    kernel.flags.writeable = False
    return grid, kernel


@dataclass(frozen=True, eq=False)
class ReferenceWarp:
    """A scan's images brought onto the reference layout by a TPS.

    Attributes
    ----------
    tps : TPS
        Reference pixel coordinates -> scan pixel coordinates.
    map_xy : (H, W, 2) float32
        Its dense backward map for the reference image size.
    images : tuple of (H, W[, C]) float32
        The warped images, in the order given.
    mask : (H, W) bool
        Where the warped images hold data.
    """

    tps: TPS
    map_xy: np.ndarray
    images: tuple
    mask: np.ndarray


def warp_to_reference(images: Sequence[np.ndarray], scan_points, reference_points, *,
                      shape=None, mask=None, regularisation: float = 0.0, stride: int = 8,
                      interpolation: str = "linear", border: float = np.nan) -> ReferenceWarp:
    """Warp a scan's UV images so its landmarks land on the reference landmarks.

    Parameters
    ----------
    images : sequence of (Hs, Ws) or (Hs, Ws, C) arrays
        The scan's UV images (e.g. shape XYZ and texture), all the same ``Hs x Ws``.
    scan_points : (p, 2) array_like
        Landmarks in the scan images, pixel coordinates (``x`` = column, ``y`` = row).
    reference_points : (p, 2) array_like
        The same landmarks in the reference layout, pixel coordinates.
    shape : (H, W), optional
        Reference image size; defaults to the scan images' size.
    mask : (Hs, Ws) bool, optional
        Where the scan images hold data.
    regularisation, stride, interpolation, border
        Passed to :func:`fit_tps`, :func:`dense_map` and :func:`warp_image`.

    Returns
    -------
    ReferenceWarp
    """
    if isinstance(images, np.ndarray):
        images = [images]
    imgs = [np.asarray(im) for im in images]
    if not imgs:
        raise InputError("images", "needs at least one image")
    hw = imgs[0].shape[:2]
    for k, im in enumerate(imgs):
        if im.ndim not in (2, 3) or im.shape[:2] != hw:
            raise InputError("images", f"image {k} has shape {im.shape}; all must be "
                                       f"(H, W[, C]) with H, W = {hw}")
    mk = _check_mask(mask, hw)
    out_shape = hw if shape is None else _check_shape(shape)
    tps = fit_tps(reference_points, scan_points, regularisation=regularisation)
    m = dense_map(tps, out_shape, stride=stride)
    warped = tuple(warp_image(im, m, interpolation=interpolation, border=border, mask=mk)
                   for im in imgs)
    valid = warp_mask(np.ones(hw, bool) if mk is None else mk, m, interpolation=interpolation)
    return ReferenceWarp(tps=tps, map_xy=m, images=warped, mask=valid)
