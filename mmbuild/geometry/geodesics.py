"""Geodesic distances by the heat method (Crane et al. 2013) and the distance functions built on it."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import SPDSolver, as_vertices_faces, connected_components, cotangent_laplacian
from mmbuild.geometry.topology import boundary_loops, boundary_vertices, vertex_adjacency

__all__ = ['HeatGeodesics', 'heat_geodesic', 'ChordGeodesics', 'boundary_distance', 'mask_distance',
           'landmark_distances']


# --------------------------------------------------------------------------- heat method

class HeatGeodesics:
    """Geodesic distance by the heat method (Crane, Weischedel & Wardetzky 2013).

    Three steps per query: (1) one backward-Euler heat step ``(M + t L) u = delta``
    from the sources; (2) the unit vector field ``X = -grad u / |grad u|`` on faces;
    (3) the Poisson problem ``L phi = b`` with ``b_i = sum_f A_f grad(phi_i)|_f . X_f``
    (the weak divergence of ``X``), shifted so its minimum over the sources is ``0``.
    The matrices are factorised once in the constructor, so each query costs a few
    triangular solves; :meth:`distances` solves many source sets as one block.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    t : float, optional
        Heat time.  Default ``t_factor * h^2`` with ``h`` the mean edge length (Crane's
        choice), raised to ``(extent / 300)^2`` when that is larger so that heat
        (which decays like ``exp(-d / sqrt(t))``) does not underflow across a large
        mesh.
    t_factor : float
        Multiplier of ``h^2`` (larger = smoother distance, less accurate).
    boundary : {"neumann", "average", "dirichlet"}
        Boundary condition of the heat step on open meshes: natural (Neumann, zero
        normal derivative), Dirichlet (``u = 0`` on boundary vertices that are not
        sources) or the average of the two solutions, which Crane et al. suggest.
        Measured against exact distances (t = h^2, ~20-40k-vertex flat unit disk and an
        annulus with a hole, sources in the middle, near and on the boundary): mean
        relative error Neumann 0.6-1.4 %, average 1.2-1.7 %, Dirichlet 1.4-7.8 %, so
        Neumann is the default (it also needs one factorisation fewer).  Meshes
        without boundary use the one closed solve.  The Poisson step always has
        natural (Neumann) conditions.
    backend : {"auto", "superlu", "cholespy"}
        Sparse factorisation (see :class:`mmbuild.geometry.laplacian.SPDSolver`).
    cot_max : float
        See :func:`mmbuild.geometry.laplacian.cotangents`.

    Attributes
    ----------
    t : float
    mean_edge_length : float
    n_vertices : int
    vertices : (n, 3) float64
    faces : (m, 3) int64
    boundary_mask : (n,) bool
        Vertices on a boundary edge.
    referenced : (n,) bool
        Vertices some face uses (the others are at distance ``inf``).
    backend : str
        The factorisation used.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, t: float | None = None,
                 t_factor: float = 1.0, boundary: str = "neumann", backend: str = "auto",
                 cot_max: float = 1e3):
        v, f = as_vertices_faces(vertices, faces)
        if boundary not in ("average", "neumann", "dirichlet"):
            raise InputError("boundary", f'must be "average", "neumann" or "dirichlet", got {boundary!r}')
        n = v.shape[0]
        self.n_vertices = n
        self.faces = f
        self.vertices = v
        used = np.zeros(n, dtype=bool)
        used[f.ravel()] = True
        self._used = used
        self.referenced = used
        labels = connected_components(n, f)
        self._labels = labels
        # work on referenced vertices only
        idx = np.flatnonzero(used)
        self._idx = idx
        remap = np.full(n, -1, dtype=np.int64)
        remap[idx] = np.arange(idx.size)
        fr = remap[f]
        vr = v[idx]
        nr = idx.size
        L, M = cotangent_laplacian(vr, fr, mass="lumped", cot_max=cot_max)
        m = M.diagonal()
        e = np.concatenate([vr[fr[:, 1]] - vr[fr[:, 0]], vr[fr[:, 2]] - vr[fr[:, 1]],
                            vr[fr[:, 0]] - vr[fr[:, 2]]])
        h = float(np.linalg.norm(e, axis=1).mean())
        if t is None:
            extent = float(np.ptp(vr, axis=0).max())
            t = max(t_factor * h * h, (extent / 300.0) ** 2)
        if not t > 0:
            raise InputError("t", f"must be positive, got {t}")
        self.t = float(t)
        self.mean_edge_length = h
        # gradient operator: grad u on face = sum_c u_c (N x e_c) / (2 A), e_c opposite corner c
        p0, p1, p2 = vr[fr[:, 0]], vr[fr[:, 1]], vr[fr[:, 2]]
        cr = np.cross(p1 - p0, p2 - p0)
        a2 = np.linalg.norm(cr, axis=1)
        N = np.divide(cr, a2[:, None], out=np.zeros_like(cr), where=a2[:, None] > 0)
        inv2a = np.divide(1.0, a2, out=np.zeros_like(a2), where=a2 > 0)
        opp = [p2 - p1, p0 - p2, p1 - p0]
        mf = fr.shape[0]
        rows, cols, vals = [], [], []
        for c in range(3):
            g = np.cross(N, opp[c]) * inv2a[:, None]  # (mf, 3)
            for d in range(3):  # row d * mf + face: component-major for contiguous slices
                rows.append(d * mf + np.arange(mf))
                cols.append(fr[:, c])
                vals.append(g[:, d])
        self._G = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                shape=(3 * mf, nr))
        self._face_area = 0.5 * a2
        self._GtA = (self._G.T @ sp.diags(np.tile(self._face_area, 3))).tocsr()
        self._n_components = int(np.unique(labels[idx]).size)
        self._adj = vertex_adjacency(fr, nr)
        A_heat = (M + self.t * L).tocsc()
        self._heat_n = SPDSolver(A_heat, backend=backend)
        bd = boundary_vertices(fr, nr)
        self.boundary_mask = np.zeros(n, dtype=bool)
        self.boundary_mask[idx] = bd
        self._bd = bd
        self._mode = boundary if bd.any() else "neumann"
        if self._mode in ("average", "dirichlet"):
            inner = np.flatnonzero(~bd)
            self._inner = inner
            self._bidx = np.flatnonzero(bd)
            self._A_ib = A_heat[inner][:, self._bidx].tocsr()
            self._heat_d = SPDSolver(A_heat[inner][:, inner], backend=backend)
        area = float(m.sum())
        eps = 1e-8 * 4.0 * np.pi / area
        self._poisson = SPDSolver((L + eps * M).tocsc(), backend=backend)
        self.backend = self._heat_n.backend

    # ------------------------------------------------------------------ queries
    def _as_indicator(self, sources) -> np.ndarray:
        s = np.asarray(sources)
        n = self.n_vertices
        if s.dtype == bool:
            if s.shape != (n,):
                raise InputError("sources", f"a mask must have shape ({n},), got {s.shape}")
            ids = np.flatnonzero(s)
        else:
            if not np.issubdtype(s.dtype, np.integer):
                raise InputError("sources", f"must be vertex indices or a boolean mask, got dtype {s.dtype}")
            ids = np.unique(s.ravel().astype(np.int64))
            if ids.size and (ids[0] < 0 or ids[-1] >= n):
                raise InputError("sources", f"vertex indices must lie in 0..{n - 1}, got {ids[0]}..{ids[-1]}")
        ids = ids[self._used[ids]]
        if ids.size == 0:
            raise InputError("sources", "contains no vertex that a face references")
        return ids

    def distance(self, sources) -> np.ndarray:
        """Geodesic distance to the nearest of a set of source vertices.

        Parameters
        ----------
        sources : (s,) int64 vertex indices, or (n,) bool mask

        Returns
        -------
        (n,) float64
            ``0`` at (the closest) source, ``inf`` on pieces without a source and at
            unreferenced vertices.
        """
        return self.distances([sources])[:, 0]

    def distances(self, source_sets, *, block: int = 16) -> np.ndarray:
        """Geodesic distance for several source sets, solved in blocks.

        Parameters
        ----------
        source_sets : sequence of (s_j,) int64 arrays or (n,) bool masks
            One column per set (e.g. ``[[i] for i in landmark_ids]``).
        block : int
            Right-hand sides per solve (bounds memory at ``~ 6 m * block`` floats).

        Returns
        -------
        (n, p) float64
        """
        sets = [self._as_indicator(s) for s in source_sets]
        n = self.n_vertices
        remap = np.full(n, -1, dtype=np.int64)
        remap[self._idx] = np.arange(self._idx.size)
        out = np.full((n, len(sets)), np.inf)
        nr = self._idx.size
        for b0 in range(0, len(sets), block):
            chunk = [remap[s] for s in sets[b0:b0 + block]]
            # heat flows from the frontier of each source set (source vertices with a
            # neighbour outside the set); the set's interior is at distance 0
            fronts = []
            for ids in chunk:
                outside = np.ones(nr)
                outside[ids] = 0.0
                front = ids[(self._adj[ids] @ outside) > 0]
                fronts.append(front if front.size else ids)
            phi = self._solve_block(fronts)
            phi -= np.array([phi[fr, j].min() for j, fr in enumerate(fronts)])[None, :]
            for j, ids in enumerate(chunk):
                phi[ids, j] = 0.0
                if self._n_components > 1:  # pieces without a source stay at inf
                    reach = np.isin(self._labels[self._idx], np.unique(self._labels[self._idx[ids]]))
                    phi[~reach, j] = np.inf
            out[self._idx, b0:b0 + len(chunk)] = phi
        return out

    def _solve_block(self, local_sets) -> np.ndarray:
        nr = self._idx.size
        p = len(local_sets)
        delta = np.zeros((nr, p))
        for j, ids in enumerate(local_sets):
            delta[ids, j] = 1.0
        if self._mode in ("neumann", "average"):
            u = self._heat_n(delta)
        if self._mode in ("dirichlet", "average"):
            ud = delta.copy()
            rhs = delta[self._inner] - self._A_ib @ delta[self._bidx]
            ud[self._inner] = self._heat_d(rhs)
            u = ud if self._mode == "dirichlet" else 0.5 * (u + ud)
        mf = self.faces.shape[0]
        g = (self._G @ u).reshape(3, mf, p)
        nrm = np.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2])
        # far from the sources heat decays like exp(-d / sqrt(t)) (~1e-250 across a
        # large mesh) and the squares underflow: redo those with hypot (5x slower)
        tiny = nrm < 1e-140
        if tiny.any():
            nrm[tiny] = np.hypot(np.hypot(g[0][tiny], g[1][tiny]), g[2][tiny])
        np.divide(-1.0, nrm, out=nrm, where=nrm > 0)   # nrm := -1 / |grad u| (0 where flat)
        g *= nrm[None]
        b = self._GtA @ g.reshape(3 * mf, p)
        return self._poisson(b)


class ChordGeodesics:
    """Geodesic distances by Dijkstra on the mesh graph with chords to the k-ring neighbours.

    Every vertex is joined to the vertices within ``rings`` edges of it by straight chords, so
    shortest paths are no longer forced along edges (the metrication error of plain edge
    Dijkstra, ~7 % on a jittered triangulation). Measured against exact distances on a 58k-vertex
    jittered sheet, flat and rolled to a 45 mm cylinder (sources anywhere, distances > 5 mm):
    mean relative error 6.7 % (1 ring), 1.2 % (2 rings), 0.32 % (3 rings); 100 sources take
    0.8 / 1.7 / 2.7 s here (scipy's Dijkstra). Chords join only topological neighbours, so paths
    never jump across holes (an open mouth); on strongly curved spots a chord is a little
    shorter than the surface path (a 3 mm chord on a 10 mm radius: 0.4 %).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    rings : int
        Chord neighbourhood (1 = the edges).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, rings: int = 3):
        v, f = as_vertices_faces(vertices, faces)
        if not isinstance(rings, (int, np.integer)) or not 1 <= rings <= 6:
            raise InputError("rings", f"must be an integer in 1..6, got {rings!r}")
        n = v.shape[0]
        A = vertex_adjacency(f, n).tocsr().astype(bool).astype(np.float64)
        K, P = A.copy(), A.copy()
        for _ in range(int(rings) - 1):
            P = (P @ A).astype(bool).astype(np.float64)
            K = K + P
        K = K.tocoo()
        keep = K.row != K.col
        r, c = K.row[keep], K.col[keep]
        self.graph = sp.csr_matrix((np.linalg.norm(v[r] - v[c], axis=1), (r, c)), shape=(n, n))
        self.n_vertices = n
        self.rings = int(rings)

    def distances(self, sources) -> np.ndarray:
        """Distances from each source vertex.

        Parameters
        ----------
        sources : (s,) int64

        Returns
        -------
        (n, s) float64
            ``inf`` where a vertex is not connected to the source.
        """
        from scipy.sparse.csgraph import dijkstra

        s = np.asarray(sources, dtype=np.int64).ravel()
        if s.size and (s.min() < 0 or s.max() >= self.n_vertices):
            raise InputError("sources", f"vertex indices must lie in 0..{self.n_vertices - 1}")
        return dijkstra(self.graph, directed=False, indices=s).T

    def distance_to(self, sources) -> np.ndarray:
        """Distance to the nearest of a set of vertices, ``(n,)``."""
        from scipy.sparse.csgraph import dijkstra

        s = np.asarray(sources, dtype=np.int64).ravel()
        return dijkstra(self.graph, directed=False, indices=s, min_only=True)


def heat_geodesic(vertices: np.ndarray, faces: np.ndarray, sources, **kw) -> np.ndarray:
    """One-off heat-method geodesic distance (builds a :class:`HeatGeodesics`).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    sources : (s,) int64 or (n,) bool
    **kw
        Passed to :class:`HeatGeodesics` (``t``, ``t_factor``, ``boundary``, ``backend``).

    Returns
    -------
    (n,) float64
    """
    return HeatGeodesics(vertices, faces, **kw).distance(sources)


def boundary_distance(heat: HeatGeodesics, *, per_loop: bool = False, loops=None,
                      min_loop: int = 3) -> np.ndarray:
    """Geodesic distance to the mesh boundary (rim and holes).

    Parameters
    ----------
    heat : HeatGeodesics
    per_loop : bool
        ``False``: one column, distance to the nearest boundary vertex.  ``True``: one
        column per loop (longest first, as :func:`boundary_loops`).
    loops : list of (l_i,) int64, optional
        Boundary loops to use (default ``boundary_loops(heat.faces)``).
    min_loop : int
        Loops with fewer vertices are ignored.

    Returns
    -------
    (n,) float64 or (n, n_loops) float64

    Raises
    ------
    InputError
        When the mesh has no boundary loop.
    """
    lp = boundary_loops(heat.faces) if loops is None else [np.asarray(x, dtype=np.int64) for x in loops]
    lp = [x for x in lp if x.size >= min_loop]
    if not lp:
        raise InputError("mesh", "has no boundary loop (it is closed)")
    if per_loop:
        return heat.distances(lp)
    return heat.distance(np.concatenate(lp))


def mask_distance(heat: HeatGeodesics, mask: np.ndarray) -> np.ndarray:
    """Geodesic distance to a vertex set (a segmentation turned into a smooth function).

    Parameters
    ----------
    heat : HeatGeodesics
    mask : (n,) bool

    Returns
    -------
    (n,) float64
    """
    mask = np.asarray(mask)
    if mask.dtype != bool or mask.shape != (heat.n_vertices,):
        raise InputError("mask", f"must be a boolean array of shape ({heat.n_vertices},), "
                                 f"got {mask.dtype} {mask.shape}")
    return heat.distance(mask)


def landmark_distances(heat: HeatGeodesics, landmark_vertex_ids) -> np.ndarray:
    """Geodesic distance from each landmark vertex.

    Parameters
    ----------
    heat : HeatGeodesics
    landmark_vertex_ids : (L,) int64

    Returns
    -------
    (n, L) float64
        Column ``j`` is the distance to landmark ``j``.
    """
    ids = np.asarray(landmark_vertex_ids)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise InputError("landmark_vertex_ids", f"must be a 1-D integer array, got {ids.dtype} {ids.shape}")
    return heat.distances([[int(i)] for i in ids])
