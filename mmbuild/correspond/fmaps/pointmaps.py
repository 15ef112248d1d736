"""Point-to-point maps from functional maps and back (section 6 of Functional Faces): spectral
nearest neighbours, brute force or guided by the mesh graph.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp
from sklearn.neighbors import KDTree

from mmbuild.correspond.fmaps.pairwise import (DEFAULT_BLAS_THREADS, _blas, _evecs, _faces, _fmap, _indices, _mass,
                                               _mass_times)
from mmbuild.errors import InputError
from mmbuild.geometry.topology import vertex_adjacency

__all__ = ['p2p_from_fmap', 'mutual_nearest', 'fmap_from_p2p']


# --------------------------------------------------------------------------- point-to-point

#: Below this many (point, query) pairs nearest neighbours are found by brute force
#: (blocked matrix products): at 2k x 3k vertices in 30-60 dimensions that took 0.03-0.05 s
#: against 0.03-0.17 s for sklearn's KD-tree, whose pruning weakens with the dimension;
#: at 10k x 12k the KD-tree was already 3x faster, and at 50k x 50k ~0.9 s (30-D). But on the
#: ~8k-vertex decimated ICT-FaceKit copies that :mod:`mmbuild.correspond.transfer` now maps, ZoomOut's
#: 30-60-D queries took 3.6 s each in the KD-tree against 0.7 s by brute force (one BLAS
#: thread), so brute force is used up to 1.2e8 pairs (11k x 11k).
_BRUTE_PAIRS = 1.2e8

#: Above this many (point, query) pairs, and when both meshes' faces are given, nearest
#: neighbours are found by the mesh-guided search (:func:`_graph_nn`).  On two 50k-vertex
#: synthetic face scans in 30-D the KD-tree took 3.7-4.8 s (scipy's cKDTree 3.5-12 s,
#: blocked float32 brute force 14 s) and the guided search 0.9 s, 99.3 % of the matches
#: identical and the others 0.015 mm away on average.
_GRAPH_PAIRS = 4e8

#: One exactly matched query vertex per this many, seeding the guided search.
_GRAPH_STEP = 16


def _nn(points, queries):
    """Index of (and distance to) the nearest row of ``points`` for each row of ``queries``."""
    if points.shape[0] * queries.shape[0] <= _BRUTE_PAIRS:
        pn = np.einsum("ij,ij->i", points, points)
        idx = np.empty(queries.shape[0], dtype=np.int64)
        d2 = np.empty(queries.shape[0])
        step = max(1, int(4e6 // max(points.shape[0], 1)))
        for a in range(0, queries.shape[0], step):
            q = queries[a:a + step]
            d = pn[None, :] - 2.0 * (q @ points.T)
            i = np.argmin(d, axis=1)
            idx[a:a + step] = i
            d2[a:a + step] = d[np.arange(i.size), i] + np.einsum("ij,ij->i", q, q)
        return idx, np.sqrt(np.maximum(d2, 0.0))
    tree = KDTree(points)
    dist, idx = tree.query(queries, k=1)
    return idx[:, 0].astype(np.int64), dist[:, 0]


def _neighbour_table(A: sp.csr_matrix, max_degree: int = 32) -> np.ndarray:
    """(n, d) vertex neighbours, rows padded with the vertex itself; d = the largest degree,
    at most ``max_degree`` (a fan vertex of a filled hole keeps only its first neighbours,
    so the table cannot grow to n x n)."""
    n = A.shape[0]
    deg = np.diff(A.indptr)
    width = int(min(max(int(deg.max(initial=0)), 1), max_degree))
    table = np.repeat(np.arange(n, dtype=np.int64)[:, None], width, axis=1)
    rows = np.repeat(np.arange(n), deg)
    pos = np.arange(A.nnz) - np.repeat(A.indptr[:-1], deg)
    keep = pos < width
    table[rows[keep], pos[keep]] = A.indices[keep]
    return table


def _descend(points, queries, table, start, block=8192):
    """Greedy descent on the point mesh: from ``start``, move each query's match to the
    neighbouring vertex nearest the query until no neighbour is nearer."""
    cur = start.copy()
    diff = queries - points[cur]
    d = np.einsum("ij,ij->i", diff, diff)
    active = np.arange(queries.shape[0])
    while active.size:
        moved = []
        for a in range(0, active.size, block):
            q = active[a:a + block]
            cand = table[cur[q]]
            diff = queries[q, None, :] - points[cand]
            dc = np.einsum("ijk,ijk->ij", diff, diff)
            b = dc.argmin(axis=1)
            db = dc[np.arange(q.size), b]
            better = db < d[q]
            cur[q[better]] = cand[better, b[better]]
            d[q[better]] = db[better]
            moved.append(q[better])
        active = np.concatenate(moved)
    return cur, d


class _Guide:
    """What the mesh-guided search needs of one mesh, built on first use and reused by every
    point map between the same meshes (ZoomOut and spectral ICP iterate many)."""

    def __init__(self, faces: np.ndarray, n: int):
        self.faces, self.n = faces, n

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        return vertex_adjacency(self.faces, self.n)

    @cached_property
    def table(self) -> np.ndarray:
        return _neighbour_table(self.adjacency)

    @cached_property
    def seeding(self):
        """``(seeds, seed_of)``: every ``_GRAPH_STEP``-th vertex, and for each vertex the
        position in ``seeds`` of its graph-nearest seed (-1: a piece without one)."""
        from scipy.sparse.csgraph import dijkstra

        seeds = np.arange(0, self.n, _GRAPH_STEP)
        _, _, source = dijkstra(self.adjacency, indices=seeds, min_only=True, return_predecessors=True,
                                unweighted=True)
        where = np.full(self.n, -1, dtype=np.int64)
        where[seeds] = np.arange(seeds.size)
        return seeds, np.where(source >= 0, where[np.maximum(source, 0)], -1)


def _graph_nn(points, queries, guide_points: _Guide, guide_queries: _Guide):
    """Nearest rows of ``points`` for the rows of ``queries``, guided by the two meshes.

    Both point sets are vertex embeddings of meshes whose point map is continuous, so a
    query's match is found by greedy descent on the point mesh from the match of a
    nearby query (PatchMatch-like): every ``_GRAPH_STEP``-th query is matched exactly
    (KD-tree), each other query starts from the match of the graph-nearest exact one,
    descends, then tries its mesh neighbours' matches and descends again.  Approximate:
    a query whose nearest point lies in another basin of the embedding distance keeps a
    local minimum (0.7 % of the queries on 50k-vertex face scans, 0.015 mm mean shift).
    """
    n_q = queries.shape[0]
    points = np.ascontiguousarray(points)
    queries = np.ascontiguousarray(queries)
    seeds, seed_of = guide_queries.seeding
    seed_match, _ = _nn(points, queries[seeds])
    unreached = seed_of < 0  # a piece of the query mesh without a seed: match it exactly
    start = np.zeros(n_q, dtype=np.int64)
    start[~unreached] = seed_match[seed_of[~unreached]]
    if unreached.any():
        start[unreached] = _nn(points, queries[unreached])[0]
    cur, d = _descend(points, queries, guide_points.table, start)
    # one propagation sweep: a neighbour's match may sit in a better basin
    cand = cur[guide_queries.table]
    diff = queries[:, None, :] - points[cand]
    dc = np.einsum("ijk,ijk->ij", diff, diff)
    b = dc.argmin(axis=1)
    better = dc[np.arange(n_q), b] < d
    cur = np.where(better, cand[np.arange(n_q), b], cur)
    cur, d = _descend(points, queries, guide_points.table, cur)
    return cur, np.sqrt(d)


def _nearest(points, queries, guide_points=None, guide_queries=None):
    if (guide_points is not None and guide_queries is not None
            and points.shape[0] * queries.shape[0] > _GRAPH_PAIRS):
        return _graph_nn(points, queries, guide_points, guide_queries)
    return _nn(points, queries)


def _p2p(C, e1, e2, mutual=False, adjoint=False, guides=(None, None)):
    emb1, emb2 = (e1[:, :C.shape[1]], e2[:, :C.shape[0]] @ C) if adjoint else \
        (e1[:, :C.shape[1]] @ C.T, e2[:, :C.shape[0]])
    p2p_21, _ = _nearest(emb1, emb2, guides[0], guides[1])
    if mutual:
        p2p_12, _ = _nearest(emb2, emb1, guides[1], guides[0])
        p2p_21 = np.where(p2p_12[p2p_21] == np.arange(p2p_21.size), p2p_21, -1)
    return p2p_21


def _guides(faces_1, faces_2, n1, n2):
    """The two meshes' :class:`_Guide` (``(None, None)`` without faces)."""
    if (faces_1 is None) != (faces_2 is None):
        raise InputError("faces_1" if faces_1 is None else "faces_2",
                         "must be given together with the other mesh's faces (or neither)")
    if faces_1 is None:
        return None, None
    return _Guide(_faces("faces_1", faces_1, n1), n1), _Guide(_faces("faces_2", faces_2, n2), n2)


def p2p_from_fmap(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, *,
                  mutual: bool = False, adjoint: bool = False, faces_1: np.ndarray | None = None,
                  faces_2: np.ndarray | None = None,
                  blas_threads: int | None = DEFAULT_BLAS_THREADS) -> np.ndarray:
    """Point-to-point map from a functional map by nearest neighbours (section 6).

    ``p2p_21[y]`` is the vertex ``x`` of mesh 1 whose transported delta function
    ``C_21 @ evecs_1[x]`` is nearest to ``evecs_2[y]``: rows of ``evecs_1 @ C_21.T``
    against rows of ``evecs_2`` in ``k2`` dimensions (exact nearest neighbours: blocked
    brute force on small meshes, sklearn's KD-tree on large ones).  With
    ``adjoint=True`` rows of ``evecs_1`` are matched against rows of
    ``evecs_2 @ C_21`` instead (Ezuz & Ben-Chen 2017: the pull-back of a point map
    satisfies ``evecs_1[p2p_21] ~ evecs_2 @ C_21``); both agree for orthogonal maps.

    With both meshes' faces on large meshes (over 4e8 vertex pairs, e.g. 20k x 20k), the
    search is guided by the meshes instead: a point map between two surfaces is
    continuous, so every 16th vertex is matched exactly and the others by greedy descent
    on mesh 1 from a nearby vertex's match, then one sweep over the mesh neighbours'
    matches.  On two 50k-vertex face scans (30-D) it took 0.9 s against 3.7-4.8 s for the
    KD-tree; 99.3 % of the matches were identical, the rest 0.015 mm off on average.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    mutual : bool
        Set to ``-1`` the vertices of mesh 2 whose match is not a mutual nearest
        neighbour (see :func:`mutual_nearest`).
    adjoint : bool
    faces_1 : (m1, 3) int64, optional
    faces_2 : (m2, 3) int64, optional
        The meshes' triangles, for the mesh-guided search on large meshes (give both).
    blas_threads : int or None
        BLAS threads (see :data:`DEFAULT_BLAS_THREADS`).

    Returns
    -------
    p2p_21 : (n2,) int64
        ``p2p_21[i]`` = vertex of mesh 1 matched to vertex ``i`` of mesh 2 (``-1``:
        not mutual, only with ``mutual=True``).
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    guides = _guides(faces_1, faces_2, e1.shape[0], e2.shape[0])
    with _blas(blas_threads):
        return _p2p(C, e1, e2, mutual, adjoint, guides)


def mutual_nearest(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, *,
                   adjoint: bool = False, faces_1: np.ndarray | None = None, faces_2: np.ndarray | None = None,
                   blas_threads: int | None = DEFAULT_BLAS_THREADS):
    """Mutually nearest vertex pairs in the spectral embedding (the reliable matches).

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    adjoint : bool
        See :func:`p2p_from_fmap`.
    faces_1, faces_2 : (m, 3) int64, optional
        See :func:`p2p_from_fmap` (mesh-guided search on large meshes).
    blas_threads : int or None

    Returns
    -------
    idx_1 : (p,) int64
    idx_2 : (p,) int64
        ``idx_1[i]`` on mesh 1 and ``idx_2[i]`` on mesh 2 are each other's nearest
        neighbour; sorted by ``idx_2``.
    """
    p = p2p_from_fmap(C_21, evecs_1, evecs_2, mutual=True, adjoint=adjoint, faces_1=faces_1, faces_2=faces_2,
                      blas_threads=blas_threads)
    idx_2 = np.flatnonzero(p >= 0).astype(np.int64)
    return p[idx_2], idx_2


def fmap_from_p2p(p2p_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, mass_2, *,
                  k: int | tuple[int, int] | None = None) -> np.ndarray:
    """Functional map induced by a point map (the pull-back ``f -> f o T``).

    ``C_21 = evecs_2.T @ mass_2 @ evecs_1[p2p_21]``: the image of the function with
    coefficients ``a`` on mesh 1 is ``(evecs_1 @ a)[p2p_21]`` on mesh 2, projected.

    Parameters
    ----------
    p2p_21 : (n2,) int64
        ``p2p_21[i]`` = vertex of mesh 1 matched to vertex ``i`` of mesh 2.
    evecs_1 : (n1, K1) float64
    evecs_2 : (n2, K2) float64
        M-orthonormal with respect to ``mass_2``.
    mass_2 : (n2, n2) sparse matrix or (n2,) diagonal
    k : int or (k1, k2), optional
        Size of the map (default all columns).

    Returns
    -------
    C_21 : (k2, k1) float64
    """
    if k is None:
        k1 = k2 = None
    else:
        k1, k2 = (k, k) if np.isscalar(k) else tuple(k)
    e1, e2 = _evecs("evecs_1", evecs_1, k1), _evecs("evecs_2", evecs_2, k2)
    p = _indices("p2p_21", p2p_21, e1.shape[0])
    if p.shape[0] != e2.shape[0]:
        raise InputError("p2p_21", f"must have one entry per vertex of mesh 2 ({e2.shape[0]}), "
                                   f"got {p.shape[0]}")
    M2 = _mass("mass_2", mass_2, e2.shape[0])
    return e2.T @ _mass_times(M2, e1[p])
