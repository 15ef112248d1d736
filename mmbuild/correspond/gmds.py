"""Generalised multidimensional scaling (GMDS): minimum-distortion correspondence.

Face2Face (Bronstein, Bronstein & Kimmel), section 3: samples ``x_i`` on a source surface X
are embedded into the target surface Y at points ``y_i`` that preserve their geodesic
distances,

    min_{y_1..y_N on Y}  sum_{i<j} w_ij ( d_Y(y_i, y_j) - d_X(x_i, x_j) )^2 ,

the stress of the embedding. For scans of one person in different expressions the face is
nearly isometric (skin stretches little), so the minimiser is the correspondence.

This implementation:

* geodesics by Dijkstra with 3-ring chords (:class:`mmbuild.geometry.geodesics.ChordGeodesics`,
  0.3 % mean error; the heat method's error grows with the distance from the source, 4-15 %
  across a face-sized sheet, too much for a distortion measure); ``d_X`` between the samples,
  and on Y the distance fields of the current points ``y_j`` (from their nearest vertices),
  recomputed each round;
* samples by farthest-point sampling (seeded with given vertices, e.g. the landmarks, so the
  landmarks come out of the embedding directly);
* the stress minimised by alternating local searches: each ``y_i`` moves to the vertex of its
  neighbourhood (radius shrinking over the rounds) with the least stress against the fields
  of the others, then to the minimum of a quadratic fitted to the stress around that vertex
  (a point inside the surface's triangles: ``(face, barycentric)``); coarse to fine in the
  number of samples (the points added at a finer level start where the coarse embedding
  carries them);
* the lip handling of the paper: pairs from above the mouth to below it whose geodesic on X
  runs through it (``d_X(i, j) >= m_i + m_j - tol`` with ``m`` the distance to the inner lips)
  get weight 0, since an open mouth lengthens those geodesics on Y;
* no symmetric flips: the embedding starts from a rigid alignment of X onto Y (or a given
  start) and moves each point only locally, so it cannot jump to the mirrored solution.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.errors import InputError
from mmbuild.geometry.geodesics import ChordGeodesics
from mmbuild.geometry.procrustes import Similarity, _umeyama
from mmbuild.mesh import SurfaceQuery, TexturedMesh, vertex_normals

__all__ = ["GMDSResult", "farthest_points", "mouth_weights", "rigid_start", "gmds", "gmds_landmarks"]

log = logging.getLogger(__name__)

#: the iBUG-68 inner-lip landmarks (0-based): the mouth of the lip handling (corners 60 and 64
#: with both lips)
UPPER_INNER_LIP = (60, 61, 62, 63, 64)
LOWER_INNER_LIP = (60, 64, 65, 66, 67)


@dataclass(frozen=True, eq=False)
class GMDSResult:
    """An embedding of samples of X into Y.

    Attributes
    ----------
    samples_x : (N,) int64
        Vertices of X.
    points_y : (N, 3) float64
        Their images on Y (on its surface).
    face_y : (N,) int64
    bary_y : (N, 3) float64
        ``points_y`` as barycentric points of Y's triangles.
    D_x : (N, N) float64
        Geodesic distances between the samples on X.
    weights : (N, N) float64
        Pair weights (0: dropped by the lip handling).
    stress : float
        Final weighted RMS distortion ``sqrt(sum w (d_Y - d_X)^2 / sum w)`` (mm).
    rounds : int
    """

    samples_x: np.ndarray
    points_y: np.ndarray
    face_y: np.ndarray
    bary_y: np.ndarray
    D_x: np.ndarray
    weights: np.ndarray
    stress: float
    rounds: int


def farthest_points(vertices: np.ndarray, n: int, *, seeds=None, allowed=None) -> np.ndarray:
    """Farthest-point sampling by Euclidean distance (on a face it spreads samples like the
    geodesic version, at a fraction of the cost).

    Parameters
    ----------
    vertices : (v, 3) float64
    n : int
        Samples wanted (seeds included).
    seeds : (s,) int64, optional
        Vertices taken first (default: the vertex nearest the centroid).
    allowed : (v,) bool, optional
        Where the other samples may lie (default: everywhere).

    Returns
    -------
    (n,) int64
    """
    v = np.asarray(vertices, dtype=np.float64)
    if seeds is None or len(seeds) == 0:
        chosen = [int(np.argmin(((v - v.mean(0)) ** 2).sum(1)))]
    else:
        chosen = list(dict.fromkeys(int(s) for s in seeds))
    d = np.full(len(v), np.inf)
    for s in chosen:
        d = np.minimum(d, ((v - v[s]) ** 2).sum(1))
    if allowed is not None:
        d[~np.asarray(allowed, bool)] = -1.0
    while len(chosen) < n and d.max() > 0:
        s = int(np.argmax(d))
        chosen.append(s)
        d = np.where(d < 0, d, np.minimum(d, ((v - v[s]) ** 2).sum(1)))
    return np.asarray(chosen[:max(n, 0)] if len(chosen) > n else chosen, dtype=np.int64)


def mouth_weights(D_x: np.ndarray, mouth_distance: np.ndarray, side=None, *, tol: float = 2.0) -> np.ndarray:
    """Pair weights that drop the geodesics running across the mouth.

    Parameters
    ----------
    D_x : (N, N) float64
        Geodesic distances between the samples on X.
    mouth_distance : (N,) float64
        Each sample's geodesic distance to the mouth (the inner lips) on X.
    side : (N,) int, optional
        +1 above the mouth (nearer the upper inner lip), -1 below. Given, only pairs on
        opposite sides are dropped: an open mouth lengthens the paths from the upper face to
        the lower one, not those that merely pass near the lips.
    tol : float
        A pair is dropped when ``D_x[i, j] >= m_i + m_j - tol`` (its geodesic passes within
        about ``tol / 2`` of the mouth).

    Returns
    -------
    (N, N) float64
        1 or 0, zero diagonal.
    """
    m = np.asarray(mouth_distance, dtype=np.float64)
    through = np.asarray(D_x) >= m[:, None] + m[None, :] - tol
    if side is not None:
        sd = np.asarray(side)
        through &= sd[:, None] != sd[None, :]
    W = (~through).astype(np.float64)
    np.fill_diagonal(W, 0.0)
    return W


def rigid_start(X: TexturedMesh, Y: TexturedMesh, *, iterations: int = 30, n_points: int = 4000) -> np.ndarray:
    """Rigid ICP of X onto Y (point-to-point, trimmed), from the landmarks when both have them,
    else from the centroids: X's vertices moved onto Y, ``(v_x, 3)``."""
    vx, vy = np.asarray(X.vertices, np.float64), np.asarray(Y.vertices, np.float64)
    if X.landmarks is not None and Y.landmarks is not None and len(X.landmarks) == len(Y.landmarks):
        T = _umeyama(np.asarray(X.landmarks), np.asarray(Y.landmarks), None, False)
    else:
        T = Similarity(np.eye(3), 1.0, vy.mean(0) - vx.mean(0))
    rng = np.random.default_rng(0)
    sub = rng.choice(len(vx), min(n_points, len(vx)), replace=False)
    tree = cKDTree(vy)
    P = T.apply(vx[sub])
    for _ in range(iterations):
        d, j = tree.query(P, workers=-1)
        keep = d <= np.quantile(d, 0.9)
        T2 = _umeyama(P[keep], vy[j[keep]], None, False)
        P = T2.apply(P)
        T = Similarity(T2.rotation @ T.rotation, 1.0, T2.rotation @ T.translation + T2.translation)
        if np.sqrt(np.mean(np.sum((T2.apply(P) - P) ** 2, 1))) < 1e-4:
            break
    return T.apply(vx)


def _offset_correction(fields: np.ndarray, src: np.ndarray, points: np.ndarray, vertices: np.ndarray, tree,
                       k: int = 10) -> np.ndarray:
    """First-order correction of distances measured from the points' nearest vertices.

    ``fields[:, a]`` holds distances from vertex ``src[a]``, not from the point itself. Moving
    the end of the geodesic from ``src[j]`` to ``points[j]`` changes its length by the
    gradient of the distance (from the other end, ``src[a]``) at ``src[j]``, dotted with the
    offset: the gradient by least squares over ``src[j]``'s ``k`` nearest vertices.

    Returns
    -------
    (A, A) float64
        ``corr[a, j]``: add to ``fields[., a]``-based distances towards point ``j``.
    """
    nb = tree.query(vertices[src], k=k)[1]  # (A, k)
    dX = vertices[nb] - vertices[src][:, None, :]  # (A, k, 3)
    pinv = np.linalg.pinv(dX)  # (A, 3, k)
    dF = fields[nb] - fields[src][:, None, :]  # (A_j, k, A_a)
    G = np.einsum("jdk,jka->jda", pinv, dF)  # gradient of field a at src[j]
    off = points - vertices[src]
    corr = np.einsum("jda,jd->aj", G, off)
    return np.where(np.isfinite(corr), corr, 0.0)


def _local_frame(normal: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(normal, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1)])


def decimate(mesh: TexturedMesh, n_vertices: int) -> TexturedMesh:
    """A copy of ``mesh`` simplified to about ``n_vertices`` vertices (quadric edge collapses,
    fast-simplification); the mesh itself when it is no larger."""
    if mesh.n_vertices <= n_vertices:
        return mesh
    import fast_simplification

    v, f = fast_simplification.simplify(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32),
                                        target_reduction=1.0 - n_vertices / mesh.n_vertices)
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return TexturedMesh(vertices=v[used].astype(np.float64), faces=remap[f].astype(np.int64),
                        landmarks=mesh.landmarks, name=mesh.name, source=mesh.source)


def gmds(X: TexturedMesh, Y: TexturedMesh, *, n_samples: int = 100, seeds=None, start=None,
         levels=(0.25, 0.5, 1.0), rounds: int = 4, radius: float | None = None, mouth=None,
         mouth_tol: float = 2.0, rings: int = 2, decimate_to: int | None = 8000, region=None) -> GMDSResult:
    """Embed ``n_samples`` farthest-point samples of X into Y with the least geodesic distortion.

    Parameters
    ----------
    X, Y : TexturedMesh
        Source and target (millimetres).
    n_samples : int
        Samples at the finest level (the ``seeds`` included).
    seeds : (s,) int64, optional
        Vertices of X sampled first (e.g. its landmark vertices).
    start : (v_x, 3) float64, optional
        X's vertices placed near Y (a first correspondence: each sample starts at the closest
        point of Y). Default :func:`rigid_start`.
    levels : sequence of float
        Fractions of ``n_samples`` per level, coarse to fine.
    rounds : int
        Alternations per level (the search radius halves each round).
    radius : float, optional
        First search radius (mm); default 8 % of X's bounding-box diagonal.
    mouth : ((u,) int64, (l,) int64), optional
        Vertices of X's upper and lower inner lip (e.g. their landmark vertices): the pairs
        from above the mouth to below it whose geodesic runs through it are dropped.
    mouth_tol : float
        See :func:`mouth_weights`.
    rings : int
        Chord neighbourhood of the geodesics (:class:`mmbuild.geometry.geodesics.ChordGeodesics`).
    region : (v_x,) bool, optional
        Vertices of X where samples may lie (the part of X that Y is expected to contain: for
        faces, the face itself rather than a neck or hair one scan has and the other lacks).
    decimate_to : int or None
        The embedding runs on copies of X and Y simplified to about this many vertices
        (:func:`decimate`; the samples and seeds are their nearest vertices there); the result
        is on the full meshes: samples as X's vertices, points on Y's surface.

    Returns
    -------
    GMDSResult
    """
    if n_samples < 4:
        raise InputError("n_samples", f"must be at least 4, got {n_samples}")
    X_full, Y_full = X, Y
    start_full = rigid_start(X, Y) if start is None else np.asarray(start, np.float64)
    if start_full.shape != X.vertices.shape:
        raise InputError("start", f"must have shape {X.vertices.shape}, got {start_full.shape}")
    if decimate_to is not None:
        X, Y = decimate(X, int(decimate_to)), decimate(Y, int(decimate_to))
    vx, vy = np.asarray(X.vertices, np.float64), np.asarray(Y.vertices, np.float64)
    tree_x_full = cKDTree(X_full.vertices)
    # X's vertices (the decimated ones) moved as the start moves the full mesh's nearest vertices
    near_full = tree_x_full.query(vx)[1]  # each (decimated) vertex's nearest vertex of the full X
    placed = start_full[near_full] + (vx - X_full.vertices[near_full])
    if X is not X_full:  # vertex ids of the full X -> the decimated copy's nearest vertices
        tree_x = cKDTree(vx)
        if seeds is not None and len(seeds):
            seeds = tree_x.query(np.asarray(X_full.vertices)[np.asarray(seeds, np.int64)])[1]
        if mouth is not None:
            mouth = tuple(np.unique(tree_x.query(np.asarray(X_full.vertices)[np.asarray(part, np.int64)])[1])
                          for part in mouth)
    hx = ChordGeodesics(vx, X.faces, rings=rings)
    hy = ChordGeodesics(vy, Y.faces, rings=rings)
    allowed = None
    if region is not None:
        region = np.asarray(region, bool)
        if region.shape != (X_full.n_vertices,):
            raise InputError("region",
                             f"must be a boolean mask of X's {X_full.n_vertices} vertices, got {region.shape}")
        allowed = region[near_full]
    samples = farthest_points(vx, int(n_samples), seeds=seeds, allowed=allowed)
    N = len(samples)
    Fx = hx.distances(samples)  # (v_x, N)
    D_x = Fx[samples]
    D_x = 0.5 * (D_x + D_x.T)
    np.fill_diagonal(D_x, 0.0)
    if mouth is not None:
        upper, lower = (np.asarray(part, np.int64) for part in mouth)
        du, dl = hx.distance_to(upper)[samples], hx.distance_to(lower)[samples]
        W = mouth_weights(D_x, np.minimum(du, dl), np.where(du <= dl, 1, -1), tol=mouth_tol)
        log.info("gmds: the lip handling drops %.0f%% of the pairs", 100 * (1 - W.sum() / (N * (N - 1))))
    else:
        W = np.ones((N, N))
        np.fill_diagonal(W, 0.0)
    surf = SurfaceQuery(vy, Y.faces)
    tree = cKDTree(vy)
    ny = vertex_normals(vy, Y.faces)
    P = surf.closest(placed[samples], candidates=8)[0]  # (N, 3) current points on Y
    r0 = 0.08 * float(np.linalg.norm(vx.max(0) - vx.min(0))) if radius is None else float(radius)
    edge = float(np.mean(np.linalg.norm(vy[Y.faces[:, 0]] - vy[Y.faces[:, 1]], axis=1)))
    n_fit = 19  # a vertex and about two rings: the quadratic's support
    r_min = 2.5 * edge  # a neighbourhood keeps a ring of vertices to fit
    total = 0
    fields = None
    for li, frac in enumerate(levels):
        act = np.arange(max(4, int(round(frac * N)))) if frac < 1 else np.arange(N)
        r = max(r0 / (2 ** li), r_min)
        for _ in range(rounds):
            total += 1
            src = tree.query(P[act], workers=-1)[1]
            fields = hy.distances(src)  # (v_y, A)
            corr = _offset_correction(fields, src, P[act], vy, tree)
            newP = P.copy()
            # a point far worse than the others (stuck behind a hole, on the wrong side of a
            # fold) searches the first radius again
            Wa = W[np.ix_(act, act)]
            Dy = fields[src] + corr + corr.T
            e = np.sqrt((Wa * (Dy - D_x[np.ix_(act, act)]) ** 2).sum(1) / np.maximum(Wa.sum(1), 1))
            lost = e > 3.0 * np.median(e)
            for a, i in enumerate(act):
                cand = np.asarray(tree.query_ball_point(P[i], r0 if lost[a] else r), dtype=np.int64)
                if cand.size == 0:
                    continue
                w = W[i, act].copy()
                w[a] = 0.0
                target = D_x[i, act] - corr[a]  # the others' distances, at their true points
                resid = fields[cand] - target[None, :]
                s = (resid ** 2 * w[None, :]).sum(1)
                best = int(np.argmin(s))
                v = cand[best]
                # sub-vertex: a quadratic in the tangent plane through the stress at the
                # vertices nearest v, minimised within their reach
                near = tree.query(vy[v], k=min(n_fit, len(vy)))[1]
                sn = ((fields[near] - target[None, :]) ** 2 * w[None, :]).sum(1)
                E = _local_frame(ny[v])
                uv = (vy[near] - vy[v]) @ E.T
                A = np.stack([np.ones(len(uv)), uv[:, 0], uv[:, 1], uv[:, 0] ** 2, uv[:, 0] * uv[:, 1],
                              uv[:, 1] ** 2], 1)
                coef = np.linalg.lstsq(A, sn, rcond=None)[0]
                H = np.array([[2 * coef[3], coef[4]], [coef[4], 2 * coef[5]]])
                q = vy[v]
                if np.all(np.linalg.eigvalsh(H) > 0):
                    step = -np.linalg.solve(H, coef[1:3])
                    reach = np.max(np.linalg.norm(uv, axis=1))
                    if np.linalg.norm(step) <= reach:
                        q = vy[v] + step @ E
                newP[i] = q
            P[act] = surf.closest(newP[act], candidates=8)[0]
            r = max(r * 0.5, r_min)
        # points of the next level start where the coarse embedding carries them: the
        # coarse points' displacements from their starts, interpolated by inverse distance
        if frac < 1 and li + 1 < len(levels):
            nxt = np.arange(max(4, int(round(levels[li + 1] * N)))) if levels[li + 1] < 1 else np.arange(N)
            new = np.setdiff1d(nxt, act)
            if new.size:
                start0 = surf.closest(placed[samples[act]], candidates=8)[0]
                disp = P[act] - start0
                d = np.linalg.norm(placed[samples[new]][:, None] - placed[samples[act]][None], axis=2) + 1e-6
                wgt = 1.0 / d ** 2
                P[new] = surf.closest(surf.closest(placed[samples[new]], candidates=8)[0]
                                      + (wgt @ disp) / wgt.sum(1, keepdims=True), candidates=8)[0]
    src = tree.query(P, workers=-1)[1]
    fields = hy.distances(src)
    corr = _offset_correction(fields, src, P, vy, tree)
    D_y = fields[src] + corr + corr.T
    D_y = 0.5 * (D_y + D_y.T)
    stress = float(np.sqrt(np.sum(W * (D_y - D_x) ** 2) / max(W.sum(), 1)))
    # back on the full meshes: the samples' nearest vertices of X, the points' closest points on Y
    samples_full = tree_x_full.query(vx[samples])[1].astype(np.int64)
    P, face, bary = SurfaceQuery(Y_full.vertices, Y_full.faces).closest(P, candidates=8)
    log.info("gmds: %d samples, %d rounds, stress %.3f mm (on %d / %d vertices)", N, total, stress, len(vx), len(vy))
    return GMDSResult(samples_x=samples_full, points_y=P, face_y=face, bary_y=bary, D_x=D_x, weights=W,
                      stress=stress, rounds=total)


def gmds_landmarks(reference: TexturedMesh, scan: TexturedMesh, *, n_samples: int = 100, margin: float = 20.0,
                   **kw) -> np.ndarray:
    """The reference's landmarks carried onto a scan by GMDS (landmark vertices as seeds).

    Parameters
    ----------
    reference : TexturedMesh
        With 68 (or any number of) landmarks.
    scan : TexturedMesh
    n_samples : int
        GMDS samples (at least the landmark count + 4).
    margin : float
        Samples lie within this distance (mm) of the reference's landmarks.
    **kw
        Passed to :func:`gmds`.

    Returns
    -------
    (L, 3) float64
        Landmarks on the scan's surface.
    """
    if reference.landmarks is None:
        raise InputError(reference.source, "the GMDS reference needs landmarks")
    lm = np.asarray(reference.landmarks, np.float64)
    ids = cKDTree(reference.vertices).query(lm)[1]
    mouth = (ids[list(UPPER_INNER_LIP)], ids[list(LOWER_INNER_LIP)]) if len(lm) == 68 else None
    start = kw.pop("start", None)
    start = rigid_start(reference, scan) if start is None else start
    if "region" not in kw:  # the face: within `margin` of the landmarks (scans share it, not their necks)
        kw["region"] = cKDTree(lm).query(reference.vertices)[0] <= margin
    res = gmds(reference, scan, n_samples=max(int(n_samples), len(np.unique(ids)) + 4), seeds=ids, mouth=mouth,
               start=start, **kw)
    # the seeds are the first samples (coinciding landmarks share one); each landmark's small
    # offset from its sample vertex is carried along by the start's rigid motion
    k = len(np.unique(ids))
    sx = res.samples_x[:k]
    at = cKDTree(reference.vertices[sx]).query(reference.vertices[ids])[1]
    T = _umeyama(reference.vertices, start, None, False)
    offset = (lm - reference.vertices[sx[at]]) @ T.rotation.T
    out = res.points_y[at] + offset
    return SurfaceQuery(scan.vertices, scan.faces).closest(out, candidates=8)[0]
