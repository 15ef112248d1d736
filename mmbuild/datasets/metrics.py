"""Correspondence-quality metrics against ground truth.

For scans with known correspondence (the built-in synthetic faces, ICT-FaceKit
samples) every registered template vertex carries the ground-truth surface
location it landed on in each scan. A perfect registration puts template
vertex ``j`` on the *same* anatomical point in every scan, so the spread of
those ground-truth locations, measured on one common reference surface, is the
correspondence error (millimetres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CorrespondenceError", "correspondence_spread", "similarity_directions", "principal_angles",
           "synth_correspondence_error"]


@dataclass(frozen=True)
class CorrespondenceError:
    """Per-vertex spread of ground-truth locations across scans.

    Attributes
    ----------
    per_vertex : (n,) float64
        Mean distance (mm) of the scans' ground-truth points for vertex ``j`` to
        their centroid; NaN where fewer than two scans have the vertex.
    mean, median, p95 : float
    """

    per_vertex: np.ndarray
    mean: float
    median: float
    p95: float


def correspondence_spread(points: np.ndarray, present: np.ndarray | None = None) -> CorrespondenceError:
    """Spread of corresponding ground-truth points across scans.

    Parameters
    ----------
    points : (N, n, 3) float64
        For scan ``i`` and template vertex ``j``, the ground-truth location on a
        common reference surface (NaN = missing).
    present : (N, n) bool, optional

    Returns
    -------
    CorrespondenceError
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must have shape (N, n, 3), got {p.shape}")
    ok = np.isfinite(p).all(2) if present is None else (np.asarray(present, bool) & np.isfinite(p).all(2))
    cnt = ok.sum(0)
    q = np.where(ok[..., None], p, 0.0)
    centroid = q.sum(0) / np.maximum(cnt, 1)[:, None]
    d = np.linalg.norm(p - centroid[None], axis=2)
    spread = np.where(ok, d, 0.0).sum(0) / np.maximum(cnt, 1)
    spread = np.where(cnt >= 2, spread, np.nan)
    v = spread[np.isfinite(spread)]
    return CorrespondenceError(spread, float(v.mean()), float(np.median(v)), float(np.percentile(v, 95)))


def similarity_directions(mean_shape: np.ndarray) -> np.ndarray:
    """The 7 infinitesimal similarity motions of a shape, as columns: 3 translations,
    3 rotations (about the centroid) and the scale.

    Generalised Procrustes removes these from every registered shape, so a true subspace
    compared with a learned one (:func:`principal_angles`) gets them added.

    Parameters
    ----------
    mean_shape : (n, 3) float64

    Returns
    -------
    (3n, 7) float64
    """
    mu = np.asarray(mean_shape, dtype=np.float64)
    if mu.ndim != 2 or mu.shape[1] != 3:
        raise ValueError(f"mean_shape must have shape (n, 3), got {mu.shape}")
    mu = mu - mu.mean(0)
    cols = []
    for ax in range(3):
        t = np.zeros_like(mu)
        t[:, ax] = 1.0
        cols.append(t.ravel())
        e = np.zeros(3)
        e[ax] = 1.0
        cols.append(np.cross(e, mu).ravel())
    cols.append(mu.ravel())
    return np.stack(cols, 1)


def principal_angles(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Principal angles (radians, ascending) between the column spaces of A and B.

    Parameters
    ----------
    A : (D, p) float64
    B : (D, q) float64

    Returns
    -------
    (min(p, q),) float64
    """
    qa, _ = np.linalg.qr(np.asarray(A, dtype=np.float64))
    qb, _ = np.linalg.qr(np.asarray(B, dtype=np.float64))
    s = np.linalg.svd(qa.T @ qb, compute_uv=False)
    return np.arccos(np.clip(s, -1.0, 1.0))


def synth_correspondence_error(extras: dict, present: np.ndarray, *, s_key: str = "gt_s",
                               t_key: str = "gt_t") -> CorrespondenceError:
    """Correspondence error of a build of built-in synthetic faces (:mod:`mmbuild.datasets.synth`).

    Each scan must have carried its ground-truth surface coordinates ``st`` as the
    attributes ``s_key`` / ``t_key`` (see :func:`mmbuild.build.pipeline.build`'s
    ``attributes``); the registered ``st`` of every template vertex is evaluated on the
    mean face and the spread across scans is returned.

    Parameters
    ----------
    extras : dict[str, (N, n) float64]
        ``BuildResult.extras``.
    present : (N, n) bool

    Returns
    -------
    CorrespondenceError
    """
    from mmbuild.datasets.synth.surface import evaluate

    st = np.stack([extras[s_key], extras[t_key]], axis=-1)
    ok = np.asarray(present, bool) & np.isfinite(st).all(-1)
    pts = evaluate(np.nan_to_num(st.reshape(-1, 2))).reshape(st.shape[:2] + (3,))
    pts[~ok] = np.nan
    return correspondence_spread(pts, ok)
