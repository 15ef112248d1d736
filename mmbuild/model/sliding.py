"""Groupwise sliding: each scan's correspondence moved along its own surface towards the group's model.

The landmark warp fixes the correspondence at the landmarks and interpolates it between
them; far from every landmark (the forehead, the cheeks, under the chin) that interpolation
is where the spread across people comes from. Sliding lets the geometry decide there, as the
sliding semi-landmarks of geometric morphometrics and the model-based refinements of LSFM
and the Basel pipeline do: the registered shapes are aligned by generalised Procrustes, each
one is compared with its reconstruction by the group's first principal components (the
variation the group shares), and the part of the difference that lies *along* the scan's
surface is removed by moving the sample points along it — a correspondence that makes the
group's shapes more compact (a first-order step on the variance beyond the leading
components, the objective of Kotcheff & Taylor and Davies et al.'s minimum description
length models). The part across the surface cannot be changed by moving points on it and is
left alone.

The step is solved like Lucas–Kanade optical flow: a displacement ``d`` (pixels of the
sampling grid) per point minimises ``Σ w ‖J d − r‖²`` over a Gaussian window, ``J`` the
``(3, 2)`` derivative of the registered surface with respect to the grid position and ``r``
the residual to the target; the window makes it smooth, and solves it where one direction
alone is constrained (along a ridge) by the other's regularisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mmbuild.model.procrustes import generalised_procrustes

__all__ = ["SlideStep", "model_targets", "surface_gradients", "slide_step"]


@dataclass(frozen=True)
class SlideStep:
    """One sliding step (:func:`slide_step`).

    Attributes
    ----------
    displacement : (N, h, w, 2) float32
        Per scan, where each grid point should sample next, as ``(dx, dy)`` grid pixels
        (0 outside the region or where a scan has no surface).
    residual_mm : float
        RMS distance (mm) of the aligned shapes from their model targets before the step.
    tangential_mm : float
        RMS length (mm) of the surface movement the model asks for (before the prior and the
        step limit: the part of the residual that sliding can remove).
    noise_mm : float
        That movement's RMS at the ``calibrate`` points (NaN without a prior).
    """

    displacement: np.ndarray
    residual_mm: float
    tangential_mm: float
    noise_mm: float = float("nan")


def model_targets(aligned: np.ndarray, present: np.ndarray, *, n_components: int) -> np.ndarray:
    """Each shape's reconstruction by the group's mean and leading principal components.

    Parameters
    ----------
    aligned : (N, n, 3) float64
        Procrustes-aligned shapes (values at missing points ignored).
    present : (N, n) bool
    n_components : int
        Leading components kept (0 = the mean shape for everyone); at most ``N - 1``.

    Returns
    -------
    (N, n, 3) float64
        The targets (the mean where a shape's point is missing).
    """
    A = np.asarray(aligned, np.float64)
    M = np.asarray(present, bool)
    if A.ndim != 3 or A.shape[2] != 3 or M.shape != A.shape[:2]:
        raise ValueError(f"aligned must have shape (N, n, 3) and present (N, n), got {A.shape} and {M.shape}")
    N = A.shape[0]
    cnt = M.sum(0)
    mean = np.where(M[:, :, None], A, 0.0).sum(0) / np.maximum(cnt, 1)[:, None]
    Y = np.where(M[:, :, None], A - mean, 0.0).reshape(N, -1)
    k = int(np.clip(n_components, 0, N - 1))
    if k == 0:
        return np.broadcast_to(mean, A.shape).copy()
    lam, U = np.linalg.eigh(Y @ Y.T)
    Uk = U[:, np.argsort(lam)[::-1][:k]]
    return mean + (Uk @ (Uk.T @ Y)).reshape(A.shape)


def surface_gradients(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Derivatives of a gridded surface along the grid's x (columns) and y (rows).

    Central differences where both neighbours are valid, one-sided where one is.

    Parameters
    ----------
    points : (h, w, 3) float64
    valid : (h, w) bool

    Returns
    -------
    gx, gy : (h, w, 3) float64
        Millimetres per grid pixel (0 where undefined).
    ok : (h, w) bool
        Both derivatives defined.
    """
    P = np.where(valid[:, :, None], points, 0.0)

    def along(axis):
        fwd = np.zeros_like(P)
        okf = np.zeros(valid.shape, bool)
        sl_a = [slice(None)] * 2
        sl_b = [slice(None)] * 2
        sl_a[axis], sl_b[axis] = slice(0, -1), slice(1, None)
        fwd[tuple(sl_a)] = P[tuple(sl_b)] - P[tuple(sl_a)]
        okf[tuple(sl_a)] = valid[tuple(sl_a)] & valid[tuple(sl_b)]
        bwd = np.zeros_like(P)
        okb = np.zeros(valid.shape, bool)
        bwd[tuple(sl_b)] = fwd[tuple(sl_a)]
        okb[tuple(sl_b)] = okf[tuple(sl_a)]
        n = okf.astype(np.float64) + okb
        g = (np.where(okf[:, :, None], fwd, 0.0) + np.where(okb[:, :, None], bwd, 0.0)) / np.maximum(n, 1)[:, :, None]
        return g, n > 0

    gx, okx = along(1)
    gy, oky = along(0)
    ok = okx & oky & valid
    return np.where(ok[:, :, None], gx, 0.0), np.where(ok[:, :, None], gy, 0.0), ok


def slide_step(points: np.ndarray, valid: np.ndarray, region: np.ndarray, *, n_components: int,
               sigma_px: float, max_step_mm: float, current: np.ndarray | None = None,
               prior_px: np.ndarray | None = None, calibrate: np.ndarray | None = None,
               mode: str = "similarity") -> SlideStep:
    """The displacement of every scan's sample grid that slides it towards the group's model.

    Parameters
    ----------
    points : (N, h, w, 3) float64
        Each scan's registered surface on a regular grid in the reference UV layout (mm, the
        scan's placed frame).
    valid : (N, h, w) bool
        Where each scan has surface.
    region : (h, w) bool
        Grid points that count (the template's region).
    n_components : int
        Principal components of the group kept in the targets (see :func:`model_targets`).
    sigma_px : float
        Gaussian window (grid pixels) over which each displacement is solved.
    max_step_mm : float
        Longest surface movement of one step.
    current : (N, h, w, 2) float, optional
        The displacement (grid pixels) already taken from the start (the landmark warp);
        default 0.
    prior_px : (h, w) or (N, h, w) float, optional
        Standard deviation (grid pixels) of the start's correspondence error at each point
        (small at trusted landmarks, growing away from them); it becomes millimetres by the
        surface's own scale there, so it is wide where the layout sees the surface end-on.
        With it, the total displacement is the Gauss–Newton one shrunk towards the start
        by ``prior² / (prior² + noise²)``; without it, the whole Gauss–Newton step is taken.
    calibrate : (h, w) or (N, h, w) bool, optional
        Points whose correspondence is known to be right (around trusted landmarks): the
        surface movement the model asks for there is what it asks of a correct
        correspondence, its RMS the ``noise`` above. Needed with ``prior_px``.
    mode : {"similarity", "rigid"}
        Procrustes alignment of the shapes before the comparison.

    Returns
    -------
    SlideStep
    """
    X = np.asarray(points, np.float64)
    V = np.asarray(valid, bool)
    R = np.asarray(region, bool)
    if X.ndim != 4 or X.shape[3] != 3 or V.shape != X.shape[:3] or R.shape != X.shape[1:3]:
        raise ValueError(f"points must have shape (N, h, w, 3), valid (N, h, w) and region (h, w); got "
                         f"{X.shape}, {V.shape} and {R.shape}")
    N, h, w, _ = X.shape
    if N < 2:
        raise ValueError(f"sliding needs at least 2 shapes, got {N}")
    grads = [surface_gradients(X[i], V[i]) for i in range(N)]
    use = np.stack([g[2] for g in grads]) & R[None]
    # points of the region some scan has surface at (where two or more do, they compare)
    idx = np.flatnonzero(R.ravel() & (use.reshape(N, -1).sum(0) >= 2))
    if idx.size < 3:
        raise ValueError("sliding needs 3 or more region points that two scans share")
    use = use & np.isin(np.arange(h * w), idx).reshape(h, w)[None]
    pts = X.reshape(N, -1, 3)[:, idx]
    pres = use.reshape(N, -1)[:, idx]
    gpa = generalised_procrustes(np.where(pres[:, :, None], pts, np.nan), mode=mode, mask=pres)
    aligned = gpa.aligned
    target = model_targets(aligned, pres, n_components=n_components)
    resid_al = np.where(pres[:, :, None], target - aligned, 0.0)
    residual_mm = float(np.sqrt((resid_al[pres] ** 2).sum(1).mean()))
    cur = np.zeros((N, h, w, 2)) if current is None else np.asarray(current, np.float64)
    full = np.zeros((N, h, w, 2))
    scale2 = np.zeros((N, h, w))  # (mm per grid pixel)², from the windowed metric
    tang = []
    for i in range(N):
        # the residual back in the scan's frame: aligned = s x R^T + t, so dx = da R / s
        r = np.zeros((h * w, 3))
        r[idx] = resid_al[i] @ gpa.rotations[i] / gpa.scales[i]
        r = r.reshape(h, w, 3)
        gx, gy, _ = grads[i]
        m = use[i].astype(np.float32)
        comps = [(gx * gx).sum(2), (gx * gy).sum(2), (gy * gy).sum(2), (gx * r).sum(2), (gy * r).sum(2)]
        blurred = [cv2.GaussianBlur((c * m).astype(np.float32), (0, 0), sigma_px) for c in comps]
        wsum = np.maximum(cv2.GaussianBlur(m, (0, 0), sigma_px), 1e-6)
        axx, axy, ayy, bx, by = (b / wsum for b in blurred)
        eps = 1e-2 * 0.5 * float(np.median((axx + ayy)[use[i]])) if use[i].any() else 1.0
        axx, ayy = axx + eps, ayy + eps
        det = axx * ayy - axy * axy
        dx = (ayy * bx - axy * by) / det
        dy = (axx * by - axy * bx) / det
        full[i, :, :, 0] = np.where(use[i], dx, 0.0)
        full[i, :, :, 1] = np.where(use[i], dy, 0.0)
        scale2[i] = 0.5 * (axx + ayy)
        tang.append(np.linalg.norm(gx * dx[..., None] + gy * dy[..., None], axis=2))
    tang = np.stack(tang)
    noise_mm = float("nan")
    if prior_px is not None:
        cal = np.broadcast_to(np.asarray(calibrate, bool), (N, h, w)) & use if calibrate is not None else None
        if cal is None or not cal.any():
            raise ValueError("prior_px needs calibrate: points whose correspondence is known")
        noise_mm = float(np.sqrt((tang[cal] ** 2).mean()))
        p2 = np.broadcast_to(np.asarray(prior_px, np.float64), (N, h, w)) ** 2 * scale2
        shrink = p2 / (p2 + noise_mm ** 2)
        step = shrink[..., None] * (cur + full) - cur
    else:
        step = full
    # the surface movement of the step (by each point's own derivative), limited to max_step_mm
    GX = np.stack([g[0] for g in grads])
    GY = np.stack([g[1] for g in grads])
    move = np.linalg.norm(GX * step[..., :1] + GY * step[..., 1:], axis=-1)
    f = np.minimum(1.0, max_step_mm / np.maximum(move, 1e-12)) * use
    t = tang[use]
    return SlideStep((step * f[..., None]).astype(np.float32), residual_mm,
                     float(np.sqrt((t ** 2).mean())) if t.size else 0.0, noise_mm)
