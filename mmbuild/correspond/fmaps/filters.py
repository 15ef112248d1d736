"""Filters of feature matches by functional maps (equation 9 of Functional Faces) and 3-cycles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.neighbors import KDTree

from mmbuild.correspond.fmaps.pairwise import _evecs, _fmap, _indices, _weight
from mmbuild.errors import InputError

__all__ = ['DistanceTest', 'fmap_distance_test', 'fmap_region', 'CycleCheck', 'cycle_consistent']


# --------------------------------------------------------------------------- feature filtering

@dataclass(frozen=True, eq=False)
class DistanceTest:
    """Result of :func:`fmap_distance_test`.

    Attributes
    ----------
    keep : (p,) bool
        Matches that pass ``||C Phi_x - Phi_y|| < eps``.
    distance : (p,) float64
        ``||C_21 @ evecs_1[x] - evecs_2[y]||`` per match.
    eps : float
        Threshold used (absolute).
    """

    keep: np.ndarray
    distance: np.ndarray
    eps: float


def _embedding_scale(e2):
    """RMS norm of the rows of the eigenvector matrix (the typical embedded point)."""
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", e2, e2))))


def _threshold(eps, eps_rel, e2):
    if eps is None:
        return _weight("eps_rel", eps_rel) * _embedding_scale(e2)
    return _weight("eps", eps)


def fmap_distance_test(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray,
                       idx_1: np.ndarray, idx_2: np.ndarray, *, eps: float | None = None,
                       eps_rel: float = 0.5) -> DistanceTest:
    """Filter tentative feature matches with a functional map (equation 9, section 5).

    A match of vertex ``x = idx_1[i]`` on mesh 1 with ``y = idx_2[i]`` on mesh 2 is kept
    when ``||C_21 Phi_x - Phi_y|| < eps``, ``Phi_x = evecs_1[x]`` (the coefficients of
    the delta function at ``x``, transported by the map) and ``Phi_y = evecs_2[y]``.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    idx_1, idx_2 : (p,) int64
        The tentative matches.
    eps : float, optional
        Absolute threshold in the embedding space.
    eps_rel : float
        Used when ``eps`` is None: ``eps = eps_rel *`` the RMS norm of the rows of
        ``evecs_2[:, :k2]`` (two unrelated vertices are about ``sqrt(2)`` of that apart).
        On the 170 mm synthetic faces of the tests, with a 30-40 dimensional map, true
        matches lay below 0.2, matches displaced by 6 mm at about 0.4, by 10 mm at about
        0.6 and the mirror-image point above 1.1: the default 0.5 accepts matches within
        roughly 6-10 mm of where the map sends the feature.

    Returns
    -------
    DistanceTest
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    i1 = _indices("idx_1", idx_1, e1.shape[0])
    i2 = _indices("idx_2", idx_2, e2.shape[0])
    if i1.shape != i2.shape:
        raise InputError("idx_2", f"must have the shape of idx_1 {i1.shape}, got {i2.shape}")
    eps = _threshold(eps, eps_rel, e2)
    d = np.linalg.norm(e1[i1] @ C.T - e2[i2], axis=1)
    return DistanceTest(d < eps, d, float(eps))


def fmap_region(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, idx_1: np.ndarray, *,
                eps: float | None = None, eps_rel: float = 0.5) -> list:
    """Vertices of mesh 2 allowed to match each given vertex of mesh 1 (equation 9 as a region).

    "Given a feature at a vertex in face mesh M, we find all vertices whose distance in
    the functional embedding space is under the threshold" (section 5): the search
    region for matching that feature on mesh 2.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    idx_1 : (p,) int64
        Feature vertices on mesh 1.
    eps, eps_rel : float
        As in :func:`fmap_distance_test`.

    Returns
    -------
    list of p arrays (int64)
        Vertices ``y`` of mesh 2 with ``||C_21 Phi_x - Phi_y|| < eps``, sorted.
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    i1 = _indices("idx_1", idx_1, e1.shape[0])
    eps = _threshold(eps, eps_rel, e2)
    found = KDTree(e2).query_radius(e1[i1] @ C.T, r=eps)
    return [np.sort(a).astype(np.int64) for a in found]


@dataclass(frozen=True, eq=False)
class CycleCheck:
    """Result of :func:`cycle_consistent`: which matches close a 3-cycle.

    Attributes
    ----------
    keep_12, keep_23, keep_13 : (p12,), (p23,), (p13,) bool
    """

    keep_12: np.ndarray
    keep_23: np.ndarray
    keep_13: np.ndarray


def _as_matches(name, m):
    if isinstance(m, np.ndarray) and m.ndim == 2 and m.shape[0] == 2 and m.shape[1] != 2:
        a, b = m[0], m[1]
    elif isinstance(m, np.ndarray) and m.ndim == 2 and m.shape[1] == 2:
        a, b = m[:, 0], m[:, 1]
    else:
        try:
            a, b = m
        except (TypeError, ValueError):
            raise InputError(name, "must be a pair (idx_a, idx_b) of index arrays or a (p, 2) "
                                   "array") from None
    a, b = np.asarray(a), np.asarray(b)
    if a.ndim != 1 or a.shape != b.shape:
        raise InputError(name, f"needs two 1-d index arrays of equal length, got {a.shape} and {b.shape}")
    if a.size and not (np.issubdtype(a.dtype, np.integer) and np.issubdtype(b.dtype, np.integer)):
        raise InputError(name, "must hold integer vertex indices")
    if a.size and (a.min() < 0 or b.min() < 0):
        raise InputError(name, "holds negative vertex indices")
    return a.astype(np.int64), b.astype(np.int64)


def cycle_consistent(matches_12, matches_23, matches_13, *, vertices_3: np.ndarray | None = None,
                     tol: float = 0.0) -> CycleCheck:
    """3-cycle check of feature matches between three meshes (section 5).

    A match ``(a, b)`` of ``matches_12`` is kept when some ``(b, c)`` in ``matches_23``
    and ``(a, c')`` in ``matches_13`` close the cycle: ``c' == c`` or, with
    ``vertices_3``, ``||vertices_3[c] - vertices_3[c']|| <= tol``.  Every match of the
    three sets that takes part in a closed cycle is kept.

    Parameters
    ----------
    matches_12 : pair of (p12,) int64 arrays ``(idx_1, idx_2)``, or a (p12, 2) array
    matches_23 : ``(idx_2, idx_3)``
    matches_13 : ``(idx_1, idx_3)``
    vertices_3 : (n3, 3) float64, optional
        Positions on mesh 3 for a tolerant closure.
    tol : float
        Closure tolerance in the units of ``vertices_3``.

    Returns
    -------
    CycleCheck
    """
    a12, b12 = _as_matches("matches_12", matches_12)
    b23, c23 = _as_matches("matches_23", matches_23)
    a13, c13 = _as_matches("matches_13", matches_13)
    tol = _weight("tol", tol)
    if vertices_3 is not None:
        v3 = np.asarray(vertices_3, dtype=np.float64)
        if v3.ndim != 2 or v3.shape[1] != 3:
            raise InputError("vertices_3", f"must have shape (n3, 3), got {v3.shape}")
        top = max(int(c23.max(initial=-1)), int(c13.max(initial=-1)))
        if top >= v3.shape[0]:
            raise InputError("vertices_3", f"has {v3.shape[0]} rows but the matches index vertex {top}")

    def expand(keys_left, keys_right):
        """All (i, j) with keys_left[i] == keys_right[j]."""
        order = np.argsort(keys_right, kind="stable")
        sk = keys_right[order]
        lo = np.searchsorted(sk, keys_left, side="left")
        hi = np.searchsorted(sk, keys_left, side="right")
        cnt = hi - lo
        i = np.repeat(np.arange(keys_left.size), cnt)
        start = np.repeat(lo - np.cumsum(np.concatenate([[0], cnt[:-1]])), cnt)
        j = order[start + np.arange(i.size)]
        return i, j

    # candidate cycles: 12 joined with 23 on mesh-2 vertex, with 13 on mesh-1 vertex
    i12, j23 = expand(b12, b23)
    i12b, j13 = expand(a12[i12], a13)
    i12, j23 = i12[i12b], j23[i12b]
    c_from_23, c_from_13 = c23[j23], c13[j13]
    if vertices_3 is None or tol == 0:
        ok = c_from_23 == c_from_13
    else:
        ok = np.linalg.norm(v3[c_from_23] - v3[c_from_13], axis=1) <= tol
    keep_12 = np.zeros(a12.size, dtype=bool)
    keep_23 = np.zeros(b23.size, dtype=bool)
    keep_13 = np.zeros(a13.size, dtype=bool)
    keep_12[i12[ok]] = True
    keep_23[j23[ok]] = True
    keep_13[j13[ok]] = True
    return CycleCheck(keep_12, keep_23, keep_13)
