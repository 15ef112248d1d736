"""Masked generalised Procrustes analysis of a set of shapes (the similarity fit of two
point sets is :func:`mmbuild.geometry.procrustes.procrustes`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import Similarity, _umeyama

__all__ = ['GPAResult', 'generalised_procrustes']

log = logging.getLogger(__name__)

_ALIGNMENTS = ("similarity", "rigid", "none")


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
