"""Similarity Procrustes (Umeyama 1991) and masked generalised Procrustes."""

from __future__ import annotations

import logging
import numpy as np

from dataclasses import dataclass
from typing import NamedTuple
from mmbuild.errors import InputError

__all__ = ['Similarity', 'procrustes', 'GPAResult', 'generalised_procrustes']

log = logging.getLogger(__name__)

_ALIGNMENTS = ("similarity", "rigid", "none")


# --------------------------------------------------------------------------------------
# Procrustes
# --------------------------------------------------------------------------------------

class Similarity(NamedTuple):
    """A similarity transform ``x -> scale * rotation @ x + translation``.

    Unpacks as ``R, s, t = procrustes(a, b)``.

    Attributes
    ----------
    rotation : (3, 3) float64
        A proper rotation (``det = +1``).
    scale : float
    translation : (3,) float64
    """

    rotation: np.ndarray
    scale: float
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points.

        Parameters
        ----------
        points : (..., 3) float64

        Returns
        -------
        (..., 3) float64
        """
        return self.scale * (np.asarray(points, dtype=np.float64) @ self.rotation.T) + self.translation

    def inverse(self) -> "Similarity":
        """The inverse transform (``y -> R^T (y - t) / s``)."""
        Rt = self.rotation.T
        return Similarity(Rt, 1.0 / self.scale, -(Rt @ self.translation) / self.scale)

    @staticmethod
    def identity() -> "Similarity":
        return Similarity(np.eye(3), 1.0, np.zeros(3))


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(name, f"must have shape (n, 3), got {a.shape}")
    return a


def _umeyama(a: np.ndarray, b: np.ndarray, w: np.ndarray | None, with_scale: bool) -> Similarity:
    """Weighted Umeyama on already-validated, finite ``(p, 3)`` arrays (``w`` sums to 1)."""
    if w is None:
        mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
        ac, bc = a - mu_a, b - mu_b
        cov = bc.T @ ac / a.shape[0]
        var_a = float(np.einsum("ij,ij->", ac, ac)) / a.shape[0]
    else:
        mu_a, mu_b = w @ a, w @ b
        ac, bc = a - mu_a, b - mu_b
        cov = (bc * w[:, None]).T @ ac
        var_a = float(np.einsum("i,ij,ij->", w, ac, ac))
    U, d, Vt = np.linalg.svd(cov)
    # Degenerate configurations: the rotation is unique only if the source points span
    # at least a plane (two non-zero singular values of their scatter).
    sa = np.linalg.svd(ac if w is None else ac * np.sqrt(w)[:, None], compute_uv=False)
    if sa[0] == 0.0 or sa[1] <= 1e-12 * sa[0]:
        raise InputError("points_a", "the points are coincident or collinear, so the rotation "
                                     "is not determined (need >= 3 non-collinear points)")
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # reflection guard
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float(d @ S) / var_a if with_scale else 1.0
    t = mu_b - s * (R @ mu_a)
    return Similarity(R, s, t)


def procrustes(points_a: np.ndarray, points_b: np.ndarray, *, scale: bool = True,
               weights: np.ndarray | None = None) -> Similarity:
    """Least-squares similarity (or rigid) transform mapping ``points_a`` onto ``points_b``.

    Minimises ``sum_i w_i |s R a_i + t - b_i|^2`` over rotations ``R`` (``det R = +1``:
    reflections are excluded), ``s > 0`` (fixed to 1 when ``scale=False``) and ``t``,
    in closed form (Umeyama 1991).

    Parameters
    ----------
    points_a : (n, 3) float64
        Source points.
    points_b : (n, 3) float64
        Target points, row ``i`` corresponding to ``points_a[i]``.
    scale : bool
        Estimate the scale factor (similarity); otherwise rigid.
    weights : (n,) float64 or bool, optional
        Non-negative per-point weights (a boolean mask of present points works). Points
        with zero weight are ignored entirely and may hold NaN.

    Returns
    -------
    Similarity
        ``(R (3, 3), s, t (3,))`` with ``points_b ~= s * points_a @ R.T + t``.

    Raises
    ------
    InputError
        On mismatched shapes, negative or non-finite weights, non-finite used points,
        or fewer than 3 non-collinear points with positive weight.
    """
    a = _as_points(points_a, "points_a")
    b = _as_points(points_b, "points_b")
    if a.shape != b.shape:
        raise InputError("points_b", f"must have the shape of points_a {a.shape}, got {b.shape}")
    w = None
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (a.shape[0],):
            raise InputError("weights", f"must have shape ({a.shape[0]},), got {w.shape}")
        if not np.isfinite(w).all() or (w < 0).any():
            raise InputError("weights", "must be finite and non-negative")
        keep = w > 0
        a, b, w = a[keep], b[keep], w[keep]
        w = w / w.sum() if w.size else w
    if a.shape[0] < 3:
        raise InputError("points_a", f"need at least 3 points with positive weight, got {a.shape[0]}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise InputError("points_a", "the points used (positive weight) contain NaN/inf")
    return _umeyama(a, b, w, scale)


# --------------------------------------------------------------------------------------
# Generalised Procrustes analysis
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class GPAResult:
    """Result of :func:`generalised_procrustes`.

    Attributes
    ----------
    aligned : (N, n, 3) float64
        ``aligned[i] = scales[i] * shapes[i] @ rotations[i].T + translations[i]``. Missing
        vertices are transformed like the others (NaN stays NaN).
    rotations : (N, 3, 3) float64
    scales : (N,) float64
        All 1 in rigid mode; geometric mean 1 in similarity mode.
    translations : (N, 3) float64
    mean : (n, 3) float64
        Per-vertex average of the aligned shapes over the shapes where the vertex is present;
        centroid at the origin, oriented like the first shape.
    n_iter : int
    converged : bool
    """

    aligned: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    translations: np.ndarray
    mean: np.ndarray
    n_iter: int
    converged: bool

    def transform(self, i: int) -> Similarity:
        """The transform that maps ``shapes[i]`` to ``aligned[i]``."""
        return Similarity(self.rotations[i], float(self.scales[i]), self.translations[i])


def _check_shapes_and_mask(shapes, mask, name: str = "shapes"):
    X = np.asarray(shapes, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise InputError(name, f"must have shape (N, n, 3), got {X.shape}")
    N, n, _ = X.shape
    if N == 0 or n == 0:
        raise InputError(name, f"is empty: shape {X.shape}")
    if mask is None:
        M = np.ones((N, n), dtype=bool)
    else:
        M = np.asarray(mask)
        if M.shape != (N, n):
            raise InputError("mask", f"must have shape (N, n) = ({N}, {n}) like {name}, got {M.shape}")
        if M.dtype != bool:
            raise InputError("mask", f"must be boolean (True = vertex present), got dtype {M.dtype}")
    bad = M & ~np.isfinite(X).all(axis=2)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        count = int(bad[i].sum())
        hint = "; pass mask= to mark missing vertices" if mask is None else ""
        raise InputError(f"{name}[{i}]", f"{count} vertices marked present have NaN/inf values "
                                         f"(first: vertex {int(np.flatnonzero(bad[i])[0])}){hint}")
    return X, M


def _masked_mean(aligned: np.ndarray, M: np.ndarray) -> np.ndarray:
    w = M.astype(np.float64)[..., None]
    total = np.where(M[..., None], aligned, 0.0).sum(axis=0)
    return total / w.sum(axis=0)


def generalised_procrustes(shapes: np.ndarray, *, mode: str = "similarity",
                           mask: np.ndarray | None = None, max_iter: int = 100,
                           tol: float = 1e-10) -> GPAResult:
    """Generalised Procrustes analysis with missing vertices.

    Alternates (a) aligning every shape to the current mean with :func:`procrustes` over
    the vertices present in that shape, and (b) recomputing the mean as the per-vertex
    average over the shapes where each vertex is present. The start is every shape aligned
    to ``shapes[0]`` over their common vertices.

    Normalisation (what makes the fixed point unique): the mean's centroid (over all
    ``n`` vertices) is at the origin; its orientation is the least-squares rotation onto
    ``shapes[0]``; in similarity mode the scale factors are normalised to geometric mean
    1, so the aligned shapes are on average as large as the inputs and the units
    (millimetres) are kept. Rigid mode keeps every scale at 1.

    Parameters
    ----------
    shapes : (N, n, 3) float64
        Shapes in dense correspondence. Values at missing vertices are ignored (may be NaN).
    mode : {"similarity", "rigid"}
    mask : (N, n) bool, optional
        True where a vertex is present. Default: all present.
    max_iter : int
        Maximum number of alternations.
    tol : float
        Stop when the RMS change of the mean is below ``tol`` times its RMS radius.

    Returns
    -------
    GPAResult

    Raises
    ------
    InputError
        On bad shapes or mask, a vertex missing from every shape, a shape with fewer than
        3 present vertices, or a shape sharing fewer than 3 vertices with ``shapes[0]``.
    """
    if mode not in ("similarity", "rigid"):
        raise InputError("mode", f"must be 'similarity' or 'rigid', got {mode!r}")
    X, M = _check_shapes_and_mask(shapes, mask)
    N, n, _ = X.shape
    with_scale = mode == "similarity"
    counts = M.sum(axis=0)
    if (counts == 0).any():
        idx = np.flatnonzero(counts == 0)
        raise InputError("mask", f"{idx.size} vertices are missing from every shape "
                                 f"(first: vertex {int(idx[0])}); drop them from the template")

    R = np.empty((N, 3, 3))
    s = np.ones(N)
    t = np.empty((N, 3))

    def fit_all(target):
        for i in range(N):
            p = M[i] if target is not None else M[i] & M[0]
            if p.sum() < 3:
                raise InputError(f"shapes[{i}]", f"has only {int(p.sum())} vertices present "
                                                 + ("" if target is not None else "in common with shapes[0] ")
                                                 + "(need >= 3 to align it)")
            ref = X[0] if target is None else target
            R[i], s[i], t[i] = _umeyama(X[i][p], ref[p], None, with_scale)

    def apply_all():
        return s[:, None, None] * np.einsum("nij,nvj->nvi", R, X) + t[:, None, :]

    def normalise():
        nonlocal aligned
        if with_scale:
            g = float(np.exp(np.mean(np.log(s))))
            s[:] /= g
            t[:] /= g
            aligned = aligned / g
        m = _masked_mean(aligned, M)
        c = m.mean(axis=0)
        t[:] -= c
        aligned = aligned - c
        return m - c

    fit_all(None)
    aligned = apply_all()
    mean = normalise()
    radius = float(np.sqrt(np.mean(np.sum(mean ** 2, axis=1)))) or 1.0
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        fit_all(mean)
        aligned = apply_all()
        new_mean = normalise()
        change = float(np.sqrt(np.mean(np.sum((new_mean - mean) ** 2, axis=1))))
        mean = new_mean
        if change <= tol * radius:
            converged = True
            break
    if not converged:
        log.warning("generalised_procrustes: no convergence after %d iterations", max_iter)

    # Orient the mean like shapes[0] (a rotation about the origin keeps the centroid there).
    Rstar = _umeyama(mean[M[0]], X[0][M[0]], None, False).rotation
    mean = mean @ Rstar.T
    aligned = aligned @ Rstar.T
    R = np.einsum("ij,njk->nik", Rstar, R)
    t = t @ Rstar.T
    log.debug("generalised_procrustes: %d shapes, %d vertices, %s, %d iterations",
              N, n, mode, n_iter)
    return GPAResult(aligned=aligned, rotations=R, scales=s.copy(), translations=t, mean=mean,
                     n_iter=n_iter, converged=converged)
