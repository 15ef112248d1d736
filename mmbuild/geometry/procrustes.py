"""Similarity and rigid Procrustes of corresponding 3-D points (Umeyama 1991), weighted or not."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mmbuild.errors import InputError

__all__ = ["Similarity", "procrustes"]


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
