"""Mesh topology: boundary edges, vertices and loops, vertex adjacency, nearest vertices."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from mmbuild.errors import InputError

__all__ = ['boundary_edges', 'boundary_loops', 'vertex_adjacency', 'boundary_vertices', 'nearest_vertices']


# --------------------------------------------------------------------------- topology

def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Directed boundary half-edges (those whose twin no face has).

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    (b, 2) int64
        ``(a, b)`` oriented as in their face, so walking them keeps the surface on the
        left (sorted by ``a``, not along the loops: see :func:`boundary_loops`).
    """
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError("faces", f"must have shape (m, 3), got {f.shape}")
    n = int(f.max()) + 1
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    C = sp.csr_matrix((np.ones(a.size), (a, b)), shape=(n, n))  # duplicates summed
    D = (C - C.T).tocoo()
    keep = D.data > 0  # more (a, b) than (b, a) half-edges
    return np.stack([D.row[keep], D.col[keep]], axis=1).astype(np.int64)


def boundary_vertices(faces: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """Mask of vertices on a boundary edge.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int, optional
        Length of the mask (default ``faces.max() + 1``).

    Returns
    -------
    (n,) bool
    """
    f = np.asarray(faces, dtype=np.int64)
    n = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    out = np.zeros(n, dtype=bool)
    out[boundary_edges(f).ravel()] = True
    return out


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered boundary loops (outer rim, mouth, eye and nostril holes).

    Parameters
    ----------
    faces : (m, 3) int64

    Returns
    -------
    list of (l_i,) int64
        Vertex indices along each loop in half-edge order (surface on the left, i.e.
        the outer rim of a disk runs counter-clockwise seen from outside and holes run
        clockwise), longest loop first.  At a non-manifold boundary vertex (two holes
        touching at one vertex) the walk splits the loops there, so every boundary
        half-edge belongs to exactly one loop.
    """
    be = boundary_edges(faces)
    if be.shape[0] == 0:
        return []
    nxt: dict[int, list[int]] = {}
    for a, b in be.tolist():
        nxt.setdefault(a, []).append(b)
    loops = []
    for start in list(nxt):
        while nxt.get(start):
            loop = [start]
            cur = nxt[start].pop()
            while cur != start:
                loop.append(cur)
                out = nxt.get(cur)
                if not out:  # open chain (should not happen on a valid mesh): stop here
                    break
                cur = out.pop()
            loops.append(np.asarray(loop, dtype=np.int64))
    loops.sort(key=lambda x: -x.size)
    return loops


def vertex_adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Vertex adjacency of a triangle mesh.

    Parameters
    ----------
    faces : (m, 3) int64
    n : int
        Number of vertices.

    Returns
    -------
    (n, n) scipy.sparse.csr_matrix of float64
        1 where two vertices share an edge (symmetric, sorted indices), else 0.
    """
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return ((A + A.T) > 0).astype(np.float64).tocsr()


def nearest_vertices(vertices: np.ndarray, points: np.ndarray, *,
                     faces: np.ndarray | None = None) -> np.ndarray:
    """Index of the vertex nearest to each point (e.g. 3-D landmarks to vertex ids).

    Parameters
    ----------
    vertices : (n, 3) float64
    points : (L, 3) float64
    faces : (m, 3) int64, optional
        When given, only vertices referenced by a face are candidates.

    Returns
    -------
    (L,) int64
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    q = np.asarray(points, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3:
        raise InputError("points", f"must have shape (L, 3), got {q.shape}")
    cand = np.arange(v.shape[0]) if faces is None else np.unique(np.asarray(faces).ravel())
    _, j = cKDTree(v[cand]).query(q)
    return cand[j].astype(np.int64)
