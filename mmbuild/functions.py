"""Face-specific candidate functions for functional maps ("Functional Faces", section 4).

Every function here is a scalar (or a stack of scalars) per mesh vertex, meant to be
approximately preserved between faces: curvature and shape index, geodesic distance
to boundaries (mouth, eyes, the outer rim), heat- and wave-kernel signatures, texture
channels, their ICA decomposition into melanin / haemoglobin (Tsumura et al. 2003), the
ICA reconstruction error as a non-skin score, eye-white and texture-edge masks turned
into geodesic distance maps, and geodesic distance to landmarks.
:func:`candidate_functions` assembles them into the matrix ``F (n, p)`` that
:mod:`mmbuild.fmaps` consumes.

Conventions
-----------
* Curvature signs assume outward normals (counter-clockwise faces seen from outside):
  a sphere of radius ``R`` has mean curvature ``H = +1/R`` and Gaussian curvature
  ``K = 1/R^2``; principal curvatures ``k1 >= k2``.
* Shape index ``S = (2/pi) arctan((k1 + k2) / (k1 - k2))`` in ``[-1, 1]``:
  ``+1`` convex cap (nose tip, a sphere seen from outside), ``+0.5`` ridge (cylinder),
  ``0`` saddle, ``-0.5`` rut, ``-1`` cup.  (Koenderink's original has the opposite
  sign; ours makes convex features positive, like ``H``.)  Planar points (``k1 = k2 = 0``)
  get ``0``.
* Geodesic distances are in mesh units (mm); vertices not connected to any source get
  ``inf``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from mmbuild.laplacian import (Eigenbasis, SPDSolver, as_vertices_faces, connected_components,
                               cotangent_laplacian, mixed_voronoi_areas)
from mmbuild.mesh import InputError, TexturedMesh, vertex_normals

__all__ = [
    "Curvatures",
    "curvatures",
    "log_abs",
    "boundary_edges",
    "boundary_loops",
    "boundary_vertices",
    "HeatGeodesics",
    "heat_geodesic",
    "boundary_distance",
    "mask_distance",
    "landmark_distances",
    "nearest_vertices",
    "hks_times",
    "hks",
    "wks",
    "vertex_texture",
    "corner_pixel_coords",
    "TextureICA",
    "texture_ica",
    "non_skin_mask",
    "eye_white_mask",
    "texture_edge_vertices",
    "texture_edges_distance",
    "normalise_columns",
    "candidate_functions",
]

log = logging.getLogger(__name__)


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


def _adjacency(n: int, faces: np.ndarray) -> sp.csr_matrix:
    f = faces
    r = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    c = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    A.data[:] = 1.0
    return A


# --------------------------------------------------------------------------- curvature

@dataclass(frozen=True, eq=False)
class Curvatures:
    """Discrete curvatures per vertex (see the module docstring for signs).

    Attributes
    ----------
    mean : (n,) float64
        Mean curvature ``H = (k1 + k2) / 2`` (``1/R`` on a sphere of radius ``R``).
    gaussian : (n,) float64
        Gaussian curvature ``K = k1 k2`` (``1/R^2`` on a sphere).
    shape_index : (n,) float64
        In ``[-1, 1]``; ``+1`` convex cap, ``+0.5`` ridge, ``0`` saddle/plane.
    k1, k2 : (n,) float64
        Principal curvatures, ``k1 >= k2``.
    """

    mean: np.ndarray
    gaussian: np.ndarray
    shape_index: np.ndarray
    k1: np.ndarray
    k2: np.ndarray


def curvatures(vertices: np.ndarray, faces: np.ndarray, *, boundary: str = "extrapolate",
               cot_max: float = 1e3) -> Curvatures:
    """Mean, Gaussian and principal curvature and shape index (Meyer et al. 2003).

    ``H``: half the normal component of the mean-curvature normal
    ``(L x)_i / A_i = 2 H n_i`` (cotangent stiffness ``L`` applied to the positions,
    ``A_i`` the mixed Voronoi area, ``n_i`` the area-weighted outward normal).
    ``K``: the angle defect ``(2 pi - sum of corner angles) / A_i``.
    ``k1,2 = H +- sqrt(max(H^2 - K, 0))``.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Counter-clockwise seen from outside (the sign of ``H`` depends on it).
    boundary : {"extrapolate", "raw"}
        On boundary vertices the one-ring is incomplete, so neither formula measures
        curvature there (the angle defect becomes the boundary's geodesic curvature).
        ``"extrapolate"`` (default) replaces ``H`` and ``K`` at boundary vertices by the
        mean over neighbouring interior vertices (repeated inwards-out for vertices
        with no interior neighbour); ``"raw"`` keeps the formulas' values.
    cot_max : float
        See :func:`mmbuild.laplacian.cotangents`.

    Returns
    -------
    Curvatures
    """
    v, f = as_vertices_faces(vertices, faces)
    if boundary not in ("extrapolate", "raw"):
        raise InputError("boundary", f'must be "extrapolate" or "raw", got {boundary!r}')
    n = v.shape[0]
    L, _ = cotangent_laplacian(v, f, mass="lumped", cot_max=cot_max)
    area = mixed_voronoi_areas(v, f, cot_max=cot_max)
    hn = (L @ v) / area[:, None]
    normals = vertex_normals(v, f)
    H = 0.5 * np.einsum("ij,ij->i", hn, normals)
    # corner angles
    p = [v[f[:, c]] for c in range(3)]
    ang = np.empty(f.shape)
    for c in range(3):
        a = p[(c + 1) % 3] - p[c]
        b = p[(c + 2) % 3] - p[c]
        ang[:, c] = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    angle_sum = np.bincount(f.ravel(), ang.ravel(), minlength=n)
    K = (2.0 * np.pi - angle_sum) / area
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    H[~used] = 0.0
    K[~used] = 0.0
    if boundary == "extrapolate":
        bd = boundary_vertices(f, n)
        if bd.any():
            A = _adjacency(n, f)
            known = used & ~bd
            todo = bd.copy()
            for _ in range(8):
                if not todo.any():
                    break
                w = A @ known.astype(np.float64)
                can = todo & (w > 0)
                if not can.any():
                    break
                H[can] = (A @ (H * known))[can] / w[can]
                K[can] = (A @ (K * known))[can] / w[can]
                known = known | can
                todo = todo & ~can
    disc = np.sqrt(np.maximum(H * H - K, 0.0))
    k1, k2 = H + disc, H - disc
    S = (2.0 / np.pi) * np.arctan2(k1 + k2, k1 - k2)
    return Curvatures(mean=H, gaussian=K, shape_index=S, k1=k1, k2=k2)


def log_abs(x: np.ndarray, eps: float | None = None) -> np.ndarray:
    """``log(|x| + eps)``, the log-magnitude of a curvature (Ovsjanikov/Crane style).

    Parameters
    ----------
    x : (n,) float64
    eps : float, optional
        Offset that keeps zeros finite; default ``1e-2 * median(|x|)`` (scale-free;
        falls back to ``1e-12`` when ``x`` is all zero).

    Returns
    -------
    (n,) float64
    """
    a = np.abs(np.asarray(x, dtype=np.float64))
    if eps is None:
        med = float(np.median(a)) if a.size else 0.0
        eps = 1e-2 * med if med > 0 else 1e-12
    if eps <= 0:
        raise InputError("eps", f"must be positive, got {eps}")
    return np.log(a + eps)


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
        Sparse factorisation (see :class:`mmbuild.laplacian.SPDSolver`).
    cot_max : float
        See :func:`mmbuild.laplacian.cotangents`.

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
        self._adj = _adjacency(nr, fr)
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


# --------------------------------------------------------------------------- spectral signatures

def _nonzero_evals(evals: np.ndarray) -> np.ndarray:
    lam = np.maximum(np.asarray(evals, dtype=np.float64), 0.0)
    if lam.size < 2 or lam[-1] <= 0:
        raise InputError("basis", "needs at least one non-zero eigenvalue")
    return lam > 1e-8 * lam[-1]


def hks_times(evals: np.ndarray, n_times: int = 30) -> np.ndarray:
    """Standard HKS times (Sun, Ovsjanikov & Guibas 2009).

    Log-spaced from ``4 ln 10 / lambda_max`` to ``4 ln 10 / lambda_1`` (``lambda_1`` the
    first non-zero eigenvalue): the range over which the truncated spectrum resolves
    the heat kernel.

    Parameters
    ----------
    evals : (k,) float64
    n_times : int

    Returns
    -------
    (n_times,) float64
    """
    lam = np.maximum(np.asarray(evals, dtype=np.float64), 0.0)
    nz = _nonzero_evals(lam)
    lo, hi = 4 * np.log(10) / lam[-1], 4 * np.log(10) / lam[nz][0]
    return np.geomspace(lo, hi, int(n_times))


def hks(basis: Eigenbasis, *, n_times: int = 30, times=None, scaled: bool = True) -> np.ndarray:
    """Heat kernel signature ``sum_i exp(-lambda_i t) phi_i(x)^2``.

    Parameters
    ----------
    basis : Eigenbasis
    n_times : int
        Number of standard times (:func:`hks_times`), ignored when ``times`` is given.
    times : (T,) float64, optional
    scaled : bool
        Divide each time by the heat trace ``sum_i exp(-lambda_i t)`` (the
        M-weighted integral of the HKS), so every column integrates to ``1`` over the
        surface: independent of mesh density and comparable across meshes.

    Returns
    -------
    (n, T) float64
    """
    lam = np.maximum(basis.evals, 0.0)
    t = hks_times(lam, n_times) if times is None else np.asarray(times, dtype=np.float64).ravel()
    E = np.exp(-np.outer(lam, t))              # (k, T)
    out = (basis.evecs ** 2) @ E
    if scaled:
        out /= E.sum(axis=0)[None, :]
    return out


def wks(basis: Eigenbasis, *, n_energies: int = 100, sigma_factor: float = 7.0, energies=None,
        sigma: float | None = None) -> np.ndarray:
    """Wave kernel signature (Aubry, Schlickewei & Cremers 2011).

    ``WKS(x, e) = sum_i phi_i(x)^2 g_i(e) / sum_i g_i(e)``, ``g_i(e) =
    exp(-(e - log lambda_i)^2 / (2 sigma^2))`` over the non-zero eigenvalues.  Default
    energies: ``n_energies`` values evenly spaced in ``[log lambda_1 + 2 sigma,
    log lambda_max - 2 sigma]`` with ``sigma = sigma_factor * (log lambda_max -
    log lambda_1) / n_energies``.  The normalisation by ``sum_i g_i(e)`` makes every
    column integrate to ``1``.

    Parameters
    ----------
    basis : Eigenbasis
    n_energies : int
    sigma_factor : float
    energies : (E,) float64, optional
        Log-eigenvalue centres (overrides the default).
    sigma : float, optional
        Band width in log-eigenvalue (overrides ``sigma_factor``).

    Returns
    -------
    (n, E) float64
    """
    lam = np.maximum(basis.evals, 0.0)
    nz = _nonzero_evals(lam)
    loglam = np.log(lam[nz])
    phi2 = basis.evecs[:, nz] ** 2
    e_min, e_max = loglam[0], loglam[-1]
    if sigma is None:
        sigma = sigma_factor * (e_max - e_min) / max(int(n_energies), 1)
    if energies is None:
        energies = np.linspace(e_min + 2 * sigma, e_max - 2 * sigma, int(n_energies)) \
            if e_max - e_min > 4 * sigma else np.linspace(e_min, e_max, int(n_energies))
    e = np.asarray(energies, dtype=np.float64).ravel()
    if not sigma > 0:
        raise InputError("sigma", f"must be positive, got {sigma}")
    G = np.exp(-((e[None, :] - loglam[:, None]) ** 2) / (2 * sigma * sigma))  # (k', E)
    norm = G.sum(axis=0)
    return (phi2 @ G) / np.where(norm > 0, norm, 1.0)[None, :]


# --------------------------------------------------------------------------- texture

def corner_pixel_coords(mesh: TexturedMesh) -> np.ndarray:
    """Pixel coordinates of every face corner in the mesh's texture image.

    ``x = u W - 0.5`` (column), ``y = (1 - v) H - 0.5`` (row): pixel centres at integers,
    row 0 at the top, texture coordinates with origin bottom-left (the house convention).

    Parameters
    ----------
    mesh : TexturedMesh
        With ``uv``, ``faces_uv`` and ``texture``.

    Returns
    -------
    (m, 3, 2) float64
        ``[f, c] = (x, y)`` of corner ``c`` of face ``f``.
    """
    if not mesh.has_texture:
        raise InputError(mesh.source, "has no texture image with uv / faces_uv")
    H, W = mesh.texture.shape[:2]
    uv = np.asarray(mesh.uv, dtype=np.float64)[np.asarray(mesh.faces_uv)]
    return np.stack([uv[..., 0] * W - 0.5, (1.0 - uv[..., 1]) * H - 0.5], axis=-1)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img (H, W, C)`` at pixel coordinates (clamped to the border)."""
    H, W = img.shape[:2]
    x = np.clip(x, 0.0, W - 1.0)
    y = np.clip(y, 0.0, H - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2) if W > 1 else np.zeros(x.shape, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2) if H > 1 else np.zeros(y.shape, np.int64)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    im = img.astype(np.float64, copy=False)
    return ((im[y0, x0] * (1 - fx) + im[y0, x1] * fx) * (1 - fy)
            + (im[y1, x0] * (1 - fx) + im[y1, x1] * fx) * fy)


def vertex_texture(mesh: TexturedMesh) -> np.ndarray:
    """Per-vertex RGB colour.

    With a texture image: bilinear samples at every face corner's texture coordinate,
    averaged over the corners of each vertex (so vertices on an atlas seam get the
    mean of their charts' colours).  Coordinates outside ``[0, 1]`` clamp to the image
    border.  Grey textures are replicated to three channels and alpha is dropped.
    Otherwise ``mesh.vertex_colors``.

    Parameters
    ----------
    mesh : TexturedMesh

    Returns
    -------
    (n, 3) float64
        In ``[0, 1]``; vertices no face references get the mean colour.
    """
    n = mesh.n_vertices
    if mesh.has_texture:
        tex = np.asarray(mesh.texture)
        if tex.ndim == 2:
            tex = tex[:, :, None]
        tex = tex[:, :, :3]
        if tex.shape[2] == 1:
            tex = np.repeat(tex, 3, axis=2)
        elif tex.shape[2] == 2:
            tex = np.repeat(tex[:, :, :1], 3, axis=2)
        xy = corner_pixel_coords(mesh).reshape(-1, 2)
        col = _bilinear(tex, xy[:, 0], xy[:, 1])
        vid = np.asarray(mesh.faces, dtype=np.int64).ravel()
        cnt = np.bincount(vid, minlength=n).astype(np.float64)
        rgb = np.stack([np.bincount(vid, col[:, c], minlength=n) for c in range(3)], axis=1)
        have = cnt > 0
        rgb[have] /= cnt[have, None]
        rgb[~have] = rgb[have].mean(axis=0) if have.any() else 0.0
        return rgb
    if mesh.vertex_colors is not None:
        vc = np.asarray(mesh.vertex_colors, dtype=np.float64)
        if vc.shape != (n, 3):
            raise InputError(mesh.source, f"vertex_colors must have shape ({n}, 3), got {vc.shape}")
        return vc.copy()
    raise InputError(mesh.source, "has neither a texture (uv, faces_uv, texture) nor vertex colours")


@dataclass(frozen=True, eq=False)
class TextureICA:
    """ICA of skin colour in optical density (Tsumura et al. 2003).

    Attributes
    ----------
    channels : (n, c) float64
        Independent components, unit variance.  For ``c = 2`` the channel whose density
        vector has the smaller green-minus-blue share comes first (melanin-like: its
        absorption rises towards blue) and the other second (haemoglobin-like: green
        absorption peak).  This is a heuristic: on textures with baked-in shading one
        channel is often the grey shading direction instead (seen on the menpo3d
        "james" photo texture), so treat the names as hints.  Signs make each density
        vector sum positive (larger value = more pigment).
    mixing : (3, c) float64
        Density vector of each channel (optical density per unit of the channel).
    mean : (3,) float64
        Mean optical density.
    error : (n,) float64
        Relative reconstruction error ``|rgb - rgb_hat| / |rgb|`` from the ``c``
        channels: large where colour is not explained by the two skin chromophores
        (eyebrows, eyes, hair), the non-skin score of the paper.
    """

    channels: np.ndarray
    mixing: np.ndarray
    mean: np.ndarray
    error: np.ndarray


def _check_rgb(rgb, name="rgb") -> np.ndarray:
    c = np.asarray(rgb, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InputError(name, f"must have shape (n, 3), got {c.shape}")
    if not np.isfinite(c).all():
        raise InputError(name, "contains NaN/inf")
    return c


def texture_ica(rgb: np.ndarray, *, n_components: int = 2, seed: int = 0, eps: float = 1.0 / 255.0,
                mask: np.ndarray | None = None, max_samples: int = 50_000) -> TextureICA:
    """FastICA on optical density ``-log(rgb)``: melanin and haemoglobin channels.

    Skin colour in optical density is close to a mean plus non-negative amounts of two
    chromophore density vectors (Tsumura et al. 2003); FastICA recovers them up to order
    and scale.  (Tsumura additionally removes shading, which adds along the grey
    direction; scans with diffuse albedo do not need it.)

    Parameters
    ----------
    rgb : (n, 3) float64 in [0, 1]
    n_components : int
        1 or 2 (a third would reconstruct every colour exactly).
    seed : int
        FastICA random state (the result is deterministic for a given seed).
    eps : float
        Colours are clipped to ``[eps, 1]`` before the logarithm.
    mask : (n,) bool, optional
        Vertices used to fit the ICA (e.g. skin); all vertices are transformed.
    max_samples : int
        Fit on at most this many (evenly strided) samples.

    Returns
    -------
    TextureICA
    """
    from sklearn.decomposition import FastICA

    c = _check_rgb(rgb)
    if n_components not in (1, 2):
        raise InputError("n_components", f"must be 1 or 2, got {n_components}")
    od = -np.log(np.clip(c, eps, 1.0))
    fit = od if mask is None else od[np.asarray(mask, dtype=bool)]
    if fit.shape[0] < 10:
        raise InputError("rgb", f"needs at least 10 samples to fit the ICA, got {fit.shape[0]}")
    if fit.shape[0] > max_samples:
        fit = fit[:: int(np.ceil(fit.shape[0] / max_samples))]
    ica = FastICA(n_components=n_components, whiten="unit-variance", random_state=seed, max_iter=500,
                  tol=1e-5)
    ica.fit(fit)
    mean = ica.mean_.copy()
    A = ica.mixing_.copy()              # (3, c)
    S = (od - mean) @ ica.components_.T  # (n, c)
    sgn = np.sign(A.sum(axis=0))
    sgn[sgn == 0] = 1.0
    A *= sgn
    S *= sgn
    if n_components == 2:
        share = (A[1] - A[2]) / np.maximum(np.abs(A).sum(axis=0), 1e-30)  # green minus blue
        order = np.argsort(share)  # melanin-like (blue-heavy) first
        A, S = A[:, order], S[:, order]
    od_hat = S @ A.T + mean
    rgb_hat = np.exp(-od_hat)
    err = np.linalg.norm(c - rgb_hat, axis=1) / np.maximum(np.linalg.norm(c, axis=1), eps)
    return TextureICA(channels=S, mixing=A, mean=mean, error=err)


def non_skin_mask(error: np.ndarray, *, threshold: float | None = None, n_mad: float = 3.0,
                  min_threshold: float = 0.01) -> np.ndarray:
    """Threshold the ICA reconstruction error: ``True`` = not skin (brows, eyes, hair).

    Parameters
    ----------
    error : (n,) float64
        :attr:`TextureICA.error`.
    threshold : float, optional
        Default: ``max(median + n_mad * 1.4826 * MAD, min_threshold)`` (a robust
        "3 sigma" above typical skin, but never below a 1 % colour error, so an almost
        perfectly explained texture does not flag its rounding noise).
    n_mad : float
    min_threshold : float

    Returns
    -------
    (n,) bool
    """
    e = np.asarray(error, dtype=np.float64)
    if e.ndim != 1:
        raise InputError("error", f"must have shape (n,), got {e.shape}")
    if threshold is None:
        med = float(np.median(e))
        mad = float(np.median(np.abs(e - med)))
        threshold = max(med + n_mad * 1.4826 * mad, min_threshold)
    return e > threshold


def eye_white_mask(rgb: np.ndarray, *, max_saturation: float = 0.2, min_value: float = 0.55) -> np.ndarray:
    """Low-saturation, bright vertices: the whites of the eyes (paper fig. 1 (t)).

    HSV saturation ``(max - min) / max`` and value ``max`` of the RGB channels.

    Parameters
    ----------
    rgb : (n, 3) float64 in [0, 1]
    max_saturation, min_value : float
        Thresholds (heuristic defaults for albedo textures; tune per data set).

    Returns
    -------
    (n,) bool
    """
    c = _check_rgb(rgb)
    mx = c.max(axis=1)
    mn = c.min(axis=1)
    sat = np.divide(mx - mn, mx, out=np.zeros_like(mx), where=mx > 0)
    return (sat <= max_saturation) & (mx >= min_value)


def texture_edge_vertices(image: np.ndarray, pixel_xy: np.ndarray, vertex_ids: np.ndarray | None = None, *,
                          n_vertices: int | None = None, sigma: float = 2.0, low_threshold=None,
                          high_threshold=None, radius: float = 1.0) -> np.ndarray:
    """Vertices that lie on a Canny edge of a (UV texture) image.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float
        Row 0 at the top; colour is converted to luminance (Rec. 601 weights).
    pixel_xy : (q, 2) float64
        Pixel coordinates ``(x = column, y = row)`` of sample points, e.g. every face
        corner (:func:`corner_pixel_coords` reshaped to ``(3 m, 2)``).
    vertex_ids : (q,) int64, optional
        Vertex of each sample point (default ``arange(q)``: one point per vertex).
    n_vertices : int, optional
        Length of the returned mask (default ``vertex_ids.max() + 1``).
    sigma, low_threshold, high_threshold : float
        ``skimage.feature.canny`` parameters.
    radius : float
        Edge pixels are dilated by this radius (pixels) before sampling, so vertices
        spaced further apart than an edge is thick still register it.

    Returns
    -------
    (n,) bool
    """
    import cv2
    from skimage.feature import canny

    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:
        if img.shape[2] >= 3:
            img = img[:, :, :3] @ np.array([0.299, 0.587, 0.114])
        else:
            img = img[:, :, 0]
    if img.ndim != 2:
        raise InputError("image", f"must have shape (H, W) or (H, W, C), got {np.shape(image)}")
    xy = np.asarray(pixel_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError("pixel_xy", f"must have shape (q, 2), got {xy.shape}")
    vid = np.arange(xy.shape[0]) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64).ravel()
    if vid.shape[0] != xy.shape[0]:
        raise InputError("vertex_ids", f"must have one entry per pixel_xy row ({xy.shape[0]}), "
                                       f"got {vid.shape}")
    n = int(vid.max()) + 1 if n_vertices is None else int(n_vertices)
    edges = canny(img, sigma=sigma, low_threshold=low_threshold, high_threshold=high_threshold)
    r = int(np.ceil(radius))
    if r > 0:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        edges = cv2.dilate(edges.astype(np.uint8), ker) > 0
    H, W = edges.shape
    xi = np.rint(xy[:, 0]).astype(np.int64)
    yi = np.rint(xy[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H) & np.isfinite(xy).all(axis=1)
    hit = np.zeros(xy.shape[0], dtype=bool)
    hit[inside] = edges[yi[inside], xi[inside]]
    out = np.zeros(n, dtype=bool)
    out[vid[hit]] = True
    return out


def texture_edges_distance(heat: HeatGeodesics, image: np.ndarray, pixel_xy: np.ndarray,
                           vertex_ids: np.ndarray | None = None, *, sigma: float = 2.0,
                           low_threshold=None, high_threshold=None,
                           radius: float | None = None) -> np.ndarray:
    """Geodesic distance to the nearest texture-edge vertex (paper fig. 1 (a), (o)).

    Parameters
    ----------
    heat : HeatGeodesics
    image : (H, W) or (H, W, C) float
        The texture image (row 0 at the top).
    pixel_xy : (q, 2) float64
        Pixel coordinates of the sample points (see :func:`texture_edge_vertices`).
    vertex_ids : (q,) int64, optional
        Vertex of each sample point (default: one per vertex).
    sigma, low_threshold, high_threshold : float
        Canny parameters.
    radius : float, optional
        Edge dilation in pixels; default half the median mesh-edge length in pixels
        (measured over the mesh edges whose endpoints are both sampled, ignoring atlas
        seams), at least 1.

    Returns
    -------
    (n,) float64

    Raises
    ------
    InputError
        When no vertex lies on an edge.
    """
    n = heat.n_vertices
    xy = np.asarray(pixel_xy, dtype=np.float64)
    vid = np.arange(xy.shape[0]) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64).ravel()
    if radius is None:
        radius = 1.0
        if vid.shape[0] == 3 * heat.faces.shape[0] and vertex_ids is not None:
            c = xy.reshape(-1, 3, 2)
            d = np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).ravel()
        elif vid.shape[0] == n:
            f = heat.faces
            d = np.linalg.norm(xy[f] - xy[np.roll(f, -1, axis=1)], axis=2).ravel()
        else:
            d = np.array([])
        d = d[np.isfinite(d)]
        if d.size:
            med = float(np.median(d))
            radius = max(1.0, 0.5 * float(np.median(d[d <= 10 * med])))
    mask = texture_edge_vertices(image, xy, vid, n_vertices=n, sigma=sigma, low_threshold=low_threshold,
                                 high_threshold=high_threshold, radius=radius)
    if not mask.any():
        raise InputError("image", "no texture edge falls on any vertex")
    return heat.distance(mask)


# --------------------------------------------------------------------------- assembly

def normalise_columns(F: np.ndarray, mass) -> np.ndarray:
    """Zero M-weighted mean and unit M-norm per column.

    Parameters
    ----------
    F : (n, p) float64
    mass : (n, n) sparse matrix

    Returns
    -------
    (n, p) float64
        Constant columns become zero.
    """
    F = np.asarray(F, dtype=np.float64)
    one = np.ones(F.shape[0])
    m1 = mass @ one
    mean = (m1 @ F) / m1.sum()
    G = F - mean[None, :]
    nrm = np.sqrt(np.einsum("ij,ij->j", G, mass @ G))
    scale = np.abs(F).max(axis=0) if F.size else np.zeros(F.shape[1])
    ok = nrm > 1e-12 * np.maximum(scale, 1e-300) * np.sqrt(m1.sum())
    G[:, ok] /= nrm[ok]
    G[:, ~ok] = 0.0
    return G


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        good = x[~bad]
        fill = float(good.max()) if good.size else 0.0
        x[bad] = fill
    return x


def _winsorise(x: np.ndarray, q: float) -> np.ndarray:
    if q <= 0:
        return x
    lo, hi = np.quantile(x, [q, 1 - q])
    return np.clip(x, lo, hi)


def candidate_functions(mesh: TexturedMesh, basis: Eigenbasis, *, landmarks=None, use_texture: bool = True,
                        heat: HeatGeodesics | None = None, n_hks: int = 30, n_wks: int = 100,
                        per_loop_boundaries: bool = False, texture_edges: bool = True,
                        winsorise: float = 0.005, seed: int = 0, normalise: bool = True):
    """All candidate functions of section 4 as the columns of one matrix.

    Columns (names in the returned list):

    * ``mean_curvature``, ``gaussian_curvature``, ``log_abs_mean_curvature``,
      ``log_abs_gaussian_curvature``, ``shape_index`` (paper fig. 1 (g)-(k));
      raw curvatures are winsorised at the ``winsorise`` / ``1 - winsorise``
      quantiles first (single spiky vertices would otherwise dominate the norm);
    * ``boundary_distance`` (n) when the mesh is open, plus ``boundary_distance_<i>``
      per loop (longest first) with ``per_loop_boundaries``;
    * ``hks_<i>`` (``n_hks`` columns, (m)) and ``wks_<i>`` (``n_wks``, (l));
    * with ``use_texture`` and a texture or vertex colours: ``red``, ``green``,
      ``blue`` ((p)-(r)), ``ica_0``, ``ica_1`` (melanin- and haemoglobin-like,
      (b), (c): see :class:`TextureICA` for the order),
      ``ica_error``, ``non_skin_distance`` ((s) as a distance), ``eye_white_distance``
      ((t)), and with a texture image and ``texture_edges`` ``texture_edge_distance``
      ((o)); masks that come out empty (or cover everything) are skipped;
    * ``landmark_<j>`` geodesic distance per landmark ((v)).

    Infinite distances (pieces without a source) are replaced by the largest finite
    value.  With ``normalise`` every column has zero M-weighted mean and unit M-norm
    (:func:`normalise_columns`); constant columns are dropped.

    Parameters
    ----------
    mesh : TexturedMesh
    basis : Eigenbasis
        Of ``mesh.vertices`` / ``mesh.faces`` (its mass matrix weights the normalisation).
    landmarks : (L,) int64 vertex ids, or (L, 3) float64 positions, optional
        Default: ``mesh.landmarks`` mapped to the nearest vertices, if present.
    use_texture : bool
    heat : HeatGeodesics, optional
        Reuse pre-factorised heat-method operators of this mesh.
    n_hks, n_wks : int
    per_loop_boundaries : bool
    texture_edges : bool
    winsorise : float
    seed : int
        FastICA seed.
    normalise : bool

    Returns
    -------
    names : list of str, length p
    F : (n, p) float64
    """
    v, f = as_vertices_faces(mesh.vertices, mesh.faces)
    n = v.shape[0]
    if basis.n_vertices != n:
        raise InputError("basis", f"has {basis.n_vertices} vertices but the mesh has {n}")
    if heat is None:
        heat = HeatGeodesics(v, f)
    elif heat.n_vertices != n:
        raise InputError("heat", f"has {heat.n_vertices} vertices but the mesh has {n}")
    names: list[str] = []
    cols: list[np.ndarray] = []

    def add(name, x):
        names.append(name)
        cols.append(_finite(x))

    cv = curvatures(v, f)
    add("mean_curvature", _winsorise(cv.mean, winsorise))
    add("gaussian_curvature", _winsorise(cv.gaussian, winsorise))
    add("log_abs_mean_curvature", log_abs(cv.mean))
    add("log_abs_gaussian_curvature", log_abs(cv.gaussian))
    add("shape_index", cv.shape_index)

    if heat.boundary_mask.any():
        add("boundary_distance", boundary_distance(heat))
        if per_loop_boundaries:
            per = boundary_distance(heat, per_loop=True)
            for i in range(per.shape[1]):
                add(f"boundary_distance_{i}", per[:, i])

    if n_hks > 0:
        H = hks(basis, n_times=n_hks)
        for i in range(H.shape[1]):
            add(f"hks_{i:02d}", H[:, i])
    if n_wks > 0:
        W = wks(basis, n_energies=n_wks)
        for i in range(W.shape[1]):
            add(f"wks_{i:03d}", W[:, i])

    if use_texture and (mesh.has_texture or mesh.vertex_colors is not None):
        rgb = vertex_texture(mesh)
        for c, nm in enumerate(("red", "green", "blue")):
            add(nm, rgb[:, c])
        try:
            ica = texture_ica(rgb, seed=seed)
        except Exception as exc:  # degenerate colours (e.g. a constant texture)
            log.warning("%s: texture ICA skipped (%s)", mesh.name, exc)
            ica = None
        if ica is not None:
            add("ica_0", ica.channels[:, 0])
            add("ica_1", ica.channels[:, 1])
            add("ica_error", ica.error)
            for nm, mask in (("non_skin_distance", non_skin_mask(ica.error)),
                             ("eye_white_distance", eye_white_mask(rgb))):
                mask = mask & heat.referenced
                if mask.any() and not mask[heat.referenced].all():
                    add(nm, heat.distance(mask))
                else:
                    log.info("%s: %s skipped (empty or full mask)", mesh.name, nm)
        if texture_edges and mesh.has_texture:
            xy = corner_pixel_coords(mesh).reshape(-1, 2)
            try:
                add("texture_edge_distance",
                    texture_edges_distance(heat, mesh.texture, xy, np.asarray(mesh.faces).ravel()))
            except InputError as exc:
                log.info("%s: texture_edge_distance skipped (%s)", mesh.name, exc)

    if landmarks is None and mesh.landmarks is not None:
        landmarks = mesh.landmarks
    if landmarks is not None:
        lm = np.asarray(landmarks)
        if lm.ndim == 2 and lm.shape[1] == 3 and np.issubdtype(lm.dtype, np.floating):
            ids = nearest_vertices(v, lm, faces=f)
        elif lm.ndim == 1 and np.issubdtype(lm.dtype, np.integer):
            ids = lm.astype(np.int64)
        else:
            raise InputError("landmarks", f"must be (L,) vertex ids or (L, 3) positions, "
                                          f"got {lm.dtype} {lm.shape}")
        D = landmark_distances(heat, ids)
        for j in range(D.shape[1]):
            add(f"landmark_{j:02d}", D[:, j])

    F = np.stack(cols, axis=1)
    if normalise:
        F = normalise_columns(F, basis.mass)
        keep = np.abs(F).max(axis=0) > 0
        if not keep.all():
            log.info("%s: dropped constant candidate functions %s", mesh.name,
                     [nm for nm, k in zip(names, keep) if not k])
        F = F[:, keep]
        names = [nm for nm, k in zip(names, keep) if k]
    return names, F
