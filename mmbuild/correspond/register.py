"""Extrinsic helpers for the functional-map correspondence: decimated copies of scans for the
spectral work, and a non-rigid registration of the reference onto a scan that refines the
landmarks the maps carried over.

* :func:`decimate` — vertex clustering on a cubic grid sized for a target vertex count; the
  copy keeps per-vertex colours (the mean colour of each cluster) and a label per original
  vertex, so anything found on the copy goes back to the scan by position.
* :func:`register_to_scan` — similarity alignment from the map's correspondences (trimmed
  Procrustes), point-to-plane rigid ICP, then a smooth displacement of the reference in its own
  low-frequency Laplace–Beltrami eigenfunctions (coarse to fine), fitted by symmetric
  closest points with boundary and normal rejection. Its landmarks are the reference's,
  carried on the deformed reference and projected onto the scan.

Why: the maps alone put ICT-FaceKit landmarks 5 mm off (they are intrinsic, blind to where
on a flat cheek a point lies, and the point map snaps to noisy spectral neighbours); once the
face is rigidly in place, the shape itself pins the nose, lips, eyes and chin.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import Similarity, procrustes
from mmbuild.memo import ContentCache, content_key
from mmbuild.mesh import TexturedMesh, closest_points, vertex_normals

__all__ = ["Decimation", "decimate", "RigidPlacement", "rigid_placement", "Registration", "register_to_scan",
           "appearance_features"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Decimation:
    """A decimated copy of a mesh.

    Attributes
    ----------
    mesh : TexturedMesh
        The copy (``vertex_colors`` from the original's texture or colours, no texture, no
        landmarks), its largest connected piece.
    labels : (n,) int64
        Vertex of the copy each original vertex was merged into (-1: dropped with a small
        piece).
    """

    mesh: TexturedMesh
    labels: np.ndarray


def decimate(mesh: TexturedMesh, n_target: int) -> Decimation:
    """Vertex-clustering decimation to about ``n_target`` vertices.

    Parameters
    ----------
    mesh : TexturedMesh
    n_target : int
        Wanted vertex count (the copy lands within about 20 % of it).

    Returns
    -------
    Decimation
    """
    from mmbuild.correspond.descriptors import vertex_texture
    from mmbuild.geometry.laplacian import largest_component

    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    n_target = int(n_target)
    if n_target < 100:
        raise InputError("n_target", f"must be at least 100, got {n_target}")
    col = vertex_texture(mesh) if (mesh.has_texture or mesh.vertex_colors is not None) else None
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    h = np.sqrt(area / n_target)
    lo = v.min(axis=0)
    for _ in range(6):  # a few bisection steps on the cell size
        key = np.floor((v - lo) / h).astype(np.int64)
        _, lab = np.unique(key, axis=0, return_inverse=True)
        lab = lab.ravel()
        m = int(lab.max()) + 1
        if 0.85 * n_target <= m <= 1.15 * n_target:
            break
        h *= np.sqrt(m / n_target)
    cnt = np.bincount(lab, minlength=m).astype(np.float64)
    P = np.stack([np.bincount(lab, weights=v[:, c], minlength=m) for c in range(3)], 1) / cnt[:, None]
    F = lab[f]
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F = F[ok]
    _, first = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
    F = F[np.sort(first)]
    keep = largest_component(P, F)
    new = np.full(m, -1, np.int64)
    new[keep] = np.arange(len(keep))
    F = new[F]
    F = F[(F >= 0).all(axis=1)]
    C = None
    if col is not None:
        C = (np.stack([np.bincount(lab, weights=col[:, c], minlength=m) for c in range(3)], 1)
             / cnt[:, None])[keep].astype(np.float32)
    copy = TexturedMesh(vertices=P[keep], faces=F, vertex_colors=C, name=mesh.name, source=mesh.source)
    return Decimation(mesh=copy, labels=new[lab])


#: Starts of :func:`rigid_placement`'s coarse pass (of 140) that go on after its first
#: ``PLACEMENT_PRUNE_AFTER`` iterations: the rest are dropped (see :func:`_coarse_icp`).
PLACEMENT_SURVIVORS = 20

#: Iterations of :func:`rigid_placement`'s coarse pass that all its starts take (after one, a
#: reference cropped above the mouth lost its true start on a larger head, 134 mm off).
PLACEMENT_PRUNE_AFTER = 2


@dataclass(frozen=True, eq=False)
class RigidPlacement:
    """Where a landmark-free search puts the reference on a scan.

    Attributes
    ----------
    transform : Similarity
        Reference frame -> scan frame (``transform.apply(ref_vertices)``).
    score : float
        Mean of ``min(d, cap)`` over area-uniform reference samples, ``d`` the distance to the
        nearest scan point (``cap`` where the normals disagree), mm: lower is better.
    overlap : float
        Fraction of those samples within 3 mm of the scan with agreeing normals.
    hypotheses : int
        Starts tried (orientations x positions).
    """

    transform: Similarity
    score: float
    overlap: float
    hypotheses: int


def _cube_rotations() -> list:
    # the 24 proper rotations that map the coordinate axes onto signed coordinate axes
    out = []
    for perm in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)):
        for signs in np.ndindex(2, 2, 2):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = 1.0 - 2.0 * np.array(signs)
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def _area_samples(v: np.ndarray, f: np.ndarray, n: int, rng) -> np.ndarray:
    """``n`` vertex indices drawn with probability proportional to their area (so a dense and a
    sparse remeshing of one surface give the same sample distribution)."""
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    w = np.bincount(f.ravel(), weights=np.repeat(a, 3), minlength=len(v))
    if not w.sum() > 0:
        w = np.ones(len(v))
    return rng.choice(len(v), size=min(int(n), int((w > 0).sum())), replace=False, p=w / w.sum())


def _coarse_icp(P: np.ndarray, nP: np.ndarray, V: np.ndarray, nV: np.ndarray, target, R: np.ndarray,
                t: np.ndarray, *, cap: float, iterations: int, survivors: int | None = None, prune_after: int = 2):
    """Trimmed rigid point-to-point ICP of the points ``P`` (normals ``nP``) from ``H`` starts at
    once (one closest-point query for all starts per iteration; the same steps as
    :func:`rigid_placement`'s ``icp`` and ``score`` for each start).

    With ``survivors``, only that many starts go on after ``prune_after`` iterations: those
    whose score (below) is lowest at that point (successive halving: most starts are far
    from any fit, and the closest-point queries of all of them are most of the search's cost).

    Parameters
    ----------
    P, nP : (p, 3) float64
    V, nV : (n_s, 3) float64
        Scan vertices and normals.
    target : (T (q,) int64, cKDTree of V[T])
    R : (H, 3, 3) float64
    t : (H, 3) float64
    survivors : int, optional
    prune_after : int

    Returns
    -------
    R : (h, 3, 3) float64
    t : (h, 3) float64
    score : (h,) float64
        Mean of ``min(d, cap)`` (``cap`` where the normals disagree) at the end.
    kept : (h,) int64
        The starts these are (``h = H`` without ``survivors``, in order).
    """
    T, tree = target
    R, t = R.copy(), t.copy()
    H, p = len(R), len(P)
    active = np.ones(H, bool)
    kept = np.arange(H)

    def closest(R, t):
        Y = np.einsum("hij,pj->hpi", R, P) + t[:, None, :]
        d, j = tree.query(Y.reshape(-1, 3), distance_upper_bound=4.0 * cap)
        d, j = d.reshape(H, p), j.reshape(H, p)
        hit = np.isfinite(d)
        j = T[np.where(hit, j, 0)]
        agree = hit & (np.einsum("hij,pj,hpi->hp", R, nP, nV[j]) > 0.3)
        return d, j, agree

    def score(d, agree):
        return np.where(agree, np.minimum(d, cap), cap).mean(axis=1)

    for it in range(iterations):
        d, j, agree = closest(R, t)
        if survivors is not None and it == prune_after and survivors < H:
            best = np.sort(np.argsort(score(d, agree), kind="stable")[:survivors])
            R, t, active, kept, d, j, agree = R[best], t[best], active[best], kept[best], d[best], j[best], agree[best]
            H = len(best)
        any_ = agree.any(axis=1)
        med = np.nanmedian(np.where(agree, d, np.nan), axis=1, keepdims=True) if any_.all() else \
            np.array([[np.median(d[h][agree[h]]) if any_[h] else cap] for h in range(H)])
        ok = agree & (d < np.maximum(2.5 * med, 2.0))
        n = ok.sum(axis=1)
        active &= n >= 10
        if not active.any():
            break
        w = ok / np.maximum(n, 1)[:, None]
        Q = V[j]
        mu_a = w @ P
        mu_b = np.einsum("hp,hpi->hi", w, Q)
        ac = P[None] - mu_a[:, None, :]
        cov = np.einsum("hp,hpi,hpj->hij", w, Q - mu_b[:, None, :], ac)
        scatter = np.einsum("hp,hpi,hpj->hij", w, ac, ac)
        ev = np.linalg.eigvalsh(scatter[active])
        if ((ev[:, 2] == 0.0) | (ev[:, 1] <= 1e-24 * ev[:, 2])).any():
            raise InputError("points_a", "the points are coincident or collinear, so the rotation "
                                         "is not determined (need >= 3 non-collinear points)")
        U, _, Vt = np.linalg.svd(cov)
        S = np.ones((H, 3))
        S[np.linalg.det(U) * np.linalg.det(Vt) < 0, 2] = -1.0
        Rn = (U * S[:, None, :]) @ Vt
        tn = mu_b - np.einsum("hij,hj->hi", Rn, mu_a)
        R[active], t[active] = Rn[active], tn[active]
    d, _, agree = closest(R, t)
    return R, t, score(d, agree), kept


def rigid_placement(ref_vertices: np.ndarray, ref_faces: np.ndarray, scan_vertices: np.ndarray,
                    scan_faces: np.ndarray, *, samples: int = 1500, scale_range=(0.8, 1.25), cap: float = 10.0,
                    keep: int = 6, seed: int = 0) -> RigidPlacement:
    """Place the reference face on a scan without landmarks or any correspondence.

    A trimmed ICP (closest points with normal agreement, pairs beyond 2.5x the median
    distance dropped) is started from 28 orientations — the 24 rotations of the cube group
    and the 4 proper alignments of the two point clouds' principal axes — at 5 positions
    each (the centroids matched, or the reference moved half the scan's standard deviation
    along either of its two main axes). The ``keep`` best distinct poses after a coarse
    point-to-point pass on a quarter of the samples (all starts at once, the best
    ``PLACEMENT_SURVIVORS`` going on after ``PLACEMENT_PRUNE_AFTER`` (two) iterations:
    :func:`_coarse_icp`) are refined (point-to-point, then point-to-plane with the scale), and
    the one whose reference surface lies closest to the scan wins. (The pruning and the
    deduplication left the landmark error of 40 ICT registrations within 0.01 mm and cut the
    search's cost about in half.) The scan may be in any orientation and carry more (head,
    neck, shoulders) or less (a cropped forehead) than the reference; both are in millimetres,
    so the scale is searched only within ``scale_range``.

    Parameters
    ----------
    ref_vertices : (n_r, 3) float64
    ref_faces : (m_r, 3) int64
        Counter-clockwise seen from outside, like the scan's.
    scan_vertices : (n_s, 3) float64
    scan_faces : (m_s, 3) int64
    samples : int
        Area-uniform reference samples in the refinement (a quarter of them in the coarse pass).
    scale_range : (float, float)
        Bounds of the scale (reference to scan).
    cap : float
        Distance (mm) beyond which a sample counts as missing in the score.
    keep : int
        Hypotheses refined after the coarse pass.
    seed : int

    Returns
    -------
    RigidPlacement
    """
    X = np.asarray(ref_vertices, dtype=np.float64)
    V = np.asarray(scan_vertices, dtype=np.float64)
    fX, fV = np.asarray(ref_faces, dtype=np.int64), np.asarray(scan_faces, dtype=np.int64)
    for name, a in (("ref_vertices", X), ("scan_vertices", V)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) < 10:
            raise InputError(name, f"must have shape (n >= 10, 3), got {a.shape}")
    lo, hi = float(scale_range[0]), float(scale_range[1])
    if not 0 < lo <= 1.0 <= hi:
        raise InputError("scale_range", f"must satisfy 0 < low <= 1 <= high, got {scale_range}")
    rng = np.random.default_rng(seed)
    nX, nV = vertex_normals(X, fX), vertex_normals(V, fV)
    # scan targets: 20000 area-uniform vertices, the first 4000 of them for the coarse pass
    T = _area_samples(V, fV, 20000, rng)
    scan_fine, scan_coarse = (T, cKDTree(V[T])), (T[:4000], cKDTree(V[T[:4000]]))
    fine = _area_samples(X, fX, samples, rng)
    coarse = fine[: max(len(fine) // 4, 50)]

    def closest(R, s, t, S, target):
        T, tree = target
        Y = s * X[S] @ R.T + t
        d, j = tree.query(Y, distance_upper_bound=4.0 * cap)
        hit = np.isfinite(d)
        j = T[np.where(hit, j, 0)]
        agree = hit & ((nX[S] @ R.T * nV[j]).sum(1) > 0.3)
        return Y, d, j, agree

    def icp(R, s, t, S, target, iterations, with_scale):
        for _ in range(iterations):
            Y, d, j, agree = closest(R, s, t, S, target)
            ok = agree & (d < max(2.5 * np.median(d[agree]) if agree.any() else cap, 2.0))
            if ok.sum() < 10:
                break
            R, s, t = procrustes(X[S[ok]], V[j[ok]], scale=with_scale)
            if not lo <= s <= hi:
                s_c = float(np.clip(s, lo, hi))
                t = V[j[ok]].mean(0) - s_c * (X[S[ok]].mean(0) @ R.T)
                s = s_c
        return R, float(s), t

    def plane_icp(R, s, t, S, target, iterations):
        # point-to-plane steps on the scan's tangent planes (rotation, translation and scale
        # linearised): they slide along smooth surfaces in a few steps where point-to-point
        # steps creep
        for _ in range(iterations):
            Y, d, j, agree = closest(R, s, t, S, target)
            ok = agree & (d < max(2.5 * np.median(d[agree]) if agree.any() else cap, 2.0))
            if ok.sum() < 10:
                break
            p, q, nq = Y[ok], V[j[ok]], nV[j[ok]]
            c = p.mean(axis=0)
            A = np.column_stack([np.cross(p - c, nq), nq, ((p - c) * nq).sum(1)])
            b = ((q - p) * nq).sum(1)
            H = A.T @ A
            x = np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(7), A.T @ b)
            w_, tau, sig = x[:3], x[3:6], float(np.clip(x[6], -0.05, 0.05))
            th = np.linalg.norm(w_)
            dR = _rotation_step(w_)
            f = float(np.clip(s * (1.0 + sig), lo, hi)) / s
            R, s, t = dR @ R, s * f, f * (dR @ (t - c)) + c + tau
            if th < 1e-5 and np.linalg.norm(tau) < 1e-3 and abs(f - 1.0) < 1e-6:
                break
        return R, float(s), t

    def score(R, s, t, S, target):
        _, d, _, agree = closest(R, s, t, S, target)
        d = np.where(agree, np.minimum(d, cap), cap)
        return float(d.mean()), float(np.mean(d < 3.0))

    # starting orientations: the cube group, and principal axes matched (4 proper sign
    # choices); starting positions: the centroids matched, and the reference's centroid moved
    # half a standard deviation of the scan along its two main axes (a face on a larger head)
    cX, cV = X[fine].mean(0), V[T].mean(0)
    starts = _cube_rotations()
    _, _, Ux = np.linalg.svd(X[fine] - cX, full_matrices=False)
    _, sv, Uv = np.linalg.svd(V[T] - cV, full_matrices=False)
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        D = np.diag([sx, sy, sx * sy * np.linalg.det(Uv.T @ Ux)])
        starts.append(Uv.T @ D @ Ux)
    sd = sv / np.sqrt(len(T))
    shifts = [np.zeros(3)] + [sign * 0.5 * sd[a] * Uv[a] for a in (0, 1) for sign in (1.0, -1.0)]
    R0 = np.array([R for R in starts for _ in shifts])
    t0 = np.array([cV + dt - R @ cX for R in starts for dt in shifts])
    Rc, tc, sc_c, _ = _coarse_icp(X[coarse], nX[coarse], V, nV, scan_coarse, R0, t0, cap=cap, iterations=8,
                                  survivors=PLACEMENT_SURVIVORS, prune_after=PLACEMENT_PRUNE_AFTER)
    # the ``keep`` best distinct poses (starts that converged to one pose are refined once)
    found = []
    for h in np.argsort(sc_c, kind="stable"):
        c_h = Rc[h] @ cX + tc[h]
        if not any(np.linalg.norm(c_h - c) < 2.0 and np.trace(R.T @ Rc[h]) > 1.0 + 2.0 * np.cos(np.deg2rad(2.0))
                   for R, c in found):
            found.append((Rc[h], c_h))
            if len(found) == keep:
                break
    best = None
    for R, c in found:
        s, t = 1.0, c - R @ cX
        fit = plane_icp(*icp(R, s, t, fine, scan_fine, 5, False), fine, scan_fine, 15)
        sc, ov = score(*fit, fine, scan_fine)
        if best is None or sc < best[0]:
            best = (sc, ov, fit)
    sc, ov, (R, s, t) = best
    return RigidPlacement(transform=Similarity(R, s, t), score=sc, overlap=ov, hypotheses=len(starts) * len(shifts))


@dataclass(frozen=True, eq=False)
class Registration:
    """The reference registered onto a scan (scan frame).

    Attributes
    ----------
    vertices : (n_r, 3) float64
        The deformed reference.
    landmarks : (L, 3) float64
        The reference landmarks carried on the deformed reference, on the scan's surface.
    rms : float
        Root-mean-square point-to-plane distance of the kept pairs at the end (mm).
    kept : float
        Fraction of reference samples kept by the rejection tests at the end.
    rotation : (3, 3) float64
    scale : float
        The similarity part of the registration (``vertices`` ≈ ``scale * rotation @ x``
        + translation + a smooth displacement).
    """

    vertices: np.ndarray
    landmarks: np.ndarray
    rms: float
    kept: float
    rotation: np.ndarray
    scale: float


def _rotation_step(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of the rotation vector ``w`` (3,) (axis times angle, radians; Rodrigues),
    the update of the linearised ICP steps."""
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / (th or 1.0)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _boundary(faces: np.ndarray, n: int, rings: int = 0) -> np.ndarray:
    import scipy.sparse as sp

    from mmbuild.geometry.topology import boundary_vertices

    b = boundary_vertices(faces, n)
    if rings > 0:
        f = np.asarray(faces, dtype=np.int64)
        i = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
        j = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
        A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
        A = A + A.T
        for _ in range(rings):
            b = b | (A @ b.astype(np.float64) > 0)
    return b


def appearance_features(colors) -> np.ndarray:
    """Standardised appearance features of vertex colours: luminance and two chroma axes
    (red-green, blue-yellow), each shifted to mean 0 and scaled to standard deviation 1 over the
    mesh, so skin tone, lighting and texture contrast do not matter.

    Parameters
    ----------
    colors : (n, >= 3) float
        RGB (further channels ignored).

    Returns
    -------
    (n, 3) float64
    """
    c = np.asarray(colors, dtype=np.float64)[:, :3]
    lum = c @ np.array([0.299, 0.587, 0.114])
    feat = np.stack([lum, c[:, 0] - c[:, 1], c[:, 2] - 0.5 * (c[:, 0] + c[:, 1])], axis=1)
    sd = feat.std(axis=0)
    return (feat - feat.mean(axis=0)) / np.where(sd > 1e-9, sd, 1.0)


#: The last few meshes' curvature features (:func:`register_to_scan`'s ``shape_weight``; a
#: reference is registered onto every scan of a build): ``SHAPE_FEATURES.clear()`` forgets them.
SHAPE_FEATURES = ContentCache(4)


#: Mean curvature (1/mm) that :func:`register_to_scan`'s ``shape_weight`` is given per: that of a
#: 50 mm sphere, about the spread of a face's curvature at 4 mm (robust standard deviation
#: 0.019-0.024 on ICT-FaceKit scans, 0.009 on the smoother synthetic faces).
SHAPE_UNIT = 1.0 / 50.0


def _shape_feature(vertices: np.ndarray, faces: np.ndarray, sigma: float) -> np.ndarray:
    """(n, 1) smoothed mean curvature in units of ``SHAPE_UNIT``, clipped at 5 (a 10 mm
    sphere): physical units, so that the reference and the scan compare whatever their crops.
    Kept in ``SHAPE_FEATURES``."""
    from mmbuild.geometry.curvature import smoothed_mean_curvature

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)

    def compute():
        out = np.clip(smoothed_mean_curvature(v, f, sigma=sigma) / SHAPE_UNIT, -5.0, 5.0)[:, None]
        out.setflags(write=False)
        return out

    return SHAPE_FEATURES.get((content_key(v, f), float(sigma)), compute)


def register_to_scan(ref_vertices: np.ndarray, ref_faces: np.ndarray, ref_evecs: np.ndarray,
                     lm_face: np.ndarray, lm_bary: np.ndarray, scan_vertices: np.ndarray,
                     scan_faces: np.ndarray, init_points: np.ndarray, *, schedule=(3, 6, 10, 16, 24, 32),
                     iterations: int = 4, samples: int = 3000, rigid_iterations: int = 6, seed: int = 0,
                     smooth: float = 1e-3, scale: bool = False, margin: int = 2, ref_colors=None,
                     scan_colors=None, color_weight: float = 3.0, scan_points: int = 15000,
                     tangential: float = 0.1, shape_weight: float = 0.0, shape_sigma: float = 4.0,
                     similarity: bool = False) -> Registration:
    """Non-rigid registration of the reference onto a scan, started from a point map.

    Parameters
    ----------
    ref_vertices : (n_r, 3) float64
    ref_faces : (m_r, 3) int64
    ref_evecs : (n_r, K) float64
        The reference's Laplace–Beltrami eigenfunctions (displacement basis).
    lm_face : (L,) int64
    lm_bary : (L, 3) float64
        The reference landmarks as barycentric points of reference faces.
    scan_vertices : (n_s, 3) float64
    scan_faces : (m_s, 3) int64
    init_points : (n_r, 3) float64
        Where the point map puts each reference vertex on the scan (scan frame); NaN rows
        are ignored.
    schedule : sequence of int
        Eigenfunctions of the displacement in successive stages (coarse to fine); capped at K.
    iterations : int
        Closest-point iterations per stage.
    samples : int
        Reference and scan vertices sampled for the closest-point terms.
    rigid_iterations : int
        Rigid point-to-plane ICP iterations before the non-rigid stages.
    seed : int
    smooth : float
        Tikhonov weight on the displacement coefficients, times their eigenvalue rank.
    scale : bool
        Fit a scale in the rigid stages (else rigid; the displacement takes up size).
    margin : int
        Rings of vertices along either mesh's boundary that take no closest-point pairs
        (where the crops of two faces differ, points there would pull the face inwards).
    ref_colors : (n_r, 3) float, optional
    scan_colors : (n_s, 3) float, optional
        Vertex colours: with both, closest points are sought in position and appearance
        (each mesh's luminance and two chroma axes standardised over the mesh, so skin tone
        and lighting do not matter; brows, lashes, eyes and lips do).
    color_weight : float
        Millimetres per standard deviation of the appearance features.
    scan_points : int
        Scan vertices (a random subset of denser scans) the reference samples are matched to.
    tangential : float
        Weight of the point-to-point term beside the point-to-plane one (which alone lets
        the surfaces slide along each other).
    shape_weight : float
        Millimetres per ``SHAPE_UNIT`` (1/50 per mm) of each mesh's mean curvature, smoothed
        at ``shape_sigma`` mm (:func:`mmbuild.geometry.curvature.smoothed_mean_curvature`), as
        a further closest-point feature (0: none): points are matched to points of like
        curvature, so the eye corners, nose wings, lip lines and chin pull the reference
        along the scan where position alone lets it slide. For meshes from one source: the
        curvature of one scanner's meshes need not match another's (measured in
        :func:`mmbuild.correspond.transfer.register_landmarks`).
    shape_sigma : float
        Smoothing length of that curvature (mm).
    similarity : bool
        Solve a rotation and scale with the displacement at every non-rigid iteration,
        unpenalised (a per-iteration scale step of at most 5 %), so that a reference placed too
        small or tilted is turned and scaled rather than bent: the displacement's penalty
        otherwise keeps the rigid stage's scale, and point-to-plane rigid fits of two different
        faces shrink the reference (ICT-FaceKit placements 0.82-0.86 of the landmarks'
        similarity scale). Else the similarity stays that of the rigid stage.

    Returns
    -------
    Registration
    """
    X = np.asarray(ref_vertices, dtype=np.float64)
    V = np.asarray(scan_vertices, dtype=np.float64)
    Phi = np.asarray(ref_evecs, dtype=np.float64)
    n_r = len(X)
    rng = np.random.default_rng(seed)
    S = np.sort(rng.choice(n_r, size=min(samples, n_r), replace=False))
    Q = np.sort(rng.choice(len(V), size=min(samples, len(V)), replace=False))
    S2 = np.sort(rng.choice(n_r, size=min(2 * samples, n_r), replace=False))  # reverse targets
    use_col = ref_colors is not None and scan_colors is not None and color_weight > 0
    cX = appearance_features(ref_colors) * color_weight if use_col else np.zeros((n_r, 0))
    cV = appearance_features(scan_colors) * color_weight if use_col else np.zeros((len(V), 0))
    if shape_weight > 0:
        cX = np.hstack([cX, shape_weight * _shape_feature(X, ref_faces, shape_sigma)])
        cV = np.hstack([cV, shape_weight * _shape_feature(V, scan_faces, shape_sigma)])
    # closest points are sought among at most ``scan_points`` scan vertices (a random
    # subset of a dense scan: the displacement is smooth, the landmarks are projected onto
    # the full surface at the end)
    T = np.sort(rng.choice(len(V), size=min(scan_points, len(V)), replace=False))
    tree = cKDTree(np.hstack([V[T], cV[T]]))
    nV = vertex_normals(V, scan_faces)
    bV = _boundary(scan_faces, len(V), margin)
    bX = _boundary(ref_faces, n_r, margin)

    # 1. starts: a trimmed similarity from the map's dense correspondences, and a rigid fit of
    #    the reference landmarks to where the map puts them (the better after ICP is kept)
    init = np.asarray(init_points, dtype=np.float64)
    ok = np.isfinite(init).all(axis=1)
    idx = np.flatnonzero(ok)
    w = np.ones(len(idx))
    for _ in range(4):
        R, s, t = procrustes(X[idx], init[idx], weights=w, scale=scale)
        r = np.linalg.norm(s * X[idx] @ R.T + t - init[idx], axis=1)
        w = (r < max(2.5 * np.median(r), 1e-9)).astype(np.float64)
    starts = [(R, s, t)]
    corners = np.asarray(ref_faces)[lm_face]
    lm_ref = np.einsum("lc,lcd->ld", np.asarray(lm_bary, dtype=np.float64), X[corners])
    init_ok = np.where(ok[:, None], init, np.nan)
    lm_map = np.einsum("lc,lcd->ld", np.asarray(lm_bary, dtype=np.float64), init_ok[corners])
    good = np.isfinite(lm_map).all(axis=1)
    if good.sum() >= 4:
        R2, s2, t2 = procrustes(lm_ref[good], lm_map[good], scale=scale)
        # (where the map is itself a similarity of the reference, the two starts are one)
        if np.abs(s2 * lm_ref @ R2.T + t2 - (s * lm_ref @ R.T + t)).max() > 0.1:
            starts.append((R2, s2, t2))
    def pairs(Y, nY):
        # forward: reference samples -> scan; reverse: scan samples -> reference
        d, j = tree.query(np.hstack([Y[S], cX[S]]))
        j = T[j]
        keep = ~bV[j] & ((nY[S] * nV[j]).sum(1) > 0.5)
        rtree = cKDTree(np.hstack([Y[S2], cX[S2]]))
        d2, i2 = rtree.query(np.hstack([V[Q], cV[Q]]))
        i2 = S2[i2]
        keep2 = ~bX[i2] & ((nY[i2] * nV[Q]).sum(1) > 0.5)
        med = np.median(np.concatenate([d[keep], d2[keep2]])) if (keep.any() or keep2.any()) else 1.0
        lim = max(3.0 * med, 1.0)
        keep &= d < lim
        keep2 &= d2 < lim
        rows = np.concatenate([S[keep], i2[keep2]])
        tgt = np.concatenate([V[j[keep]], V[Q[keep2]]])
        nrm = np.concatenate([nV[j[keep]], nV[Q[keep2]]])  # the scan's tangent planes
        gap = np.einsum("ij,ij->i", tgt - Y[rows], nrm)
        return rows, tgt, nrm, keep.mean(), float(np.sqrt(np.mean(gap ** 2))) if gap.size else 0.0

    # 2. rigid ICP, point-to-plane (linearised rotation) with point-to-point rows (weight 1
    #    for the first half of the iterations: a wider basin, then ``tangential``)
    def rigid(R, s, t):
        Y = s * X @ R.T + t
        R_all = R
        for it in range(rigid_iterations):
            rows, tgt, nrm, frac, rms = pairs(Y, vertex_normals(Y, ref_faces))
            w_pp = 1.0 if it < rigid_iterations // 2 else tangential
            p = Y[rows]
            c = p.mean(axis=0)
            A = np.hstack([np.cross(p - c, nrm), nrm])                    # (q, 6): rotation, translation
            b = np.einsum("ij,ij->i", tgt - p, nrm)
            # point-to-point rows: omega x (p - c) + tau = tgt - p, i.e. [-(p - c)x, I]
            q_ = p - c
            P3 = np.zeros((len(p), 3, 6))
            P3[:, 0, 1], P3[:, 0, 2] = q_[:, 2], -q_[:, 1]
            P3[:, 1, 0], P3[:, 1, 2] = -q_[:, 2], q_[:, 0]
            P3[:, 2, 0], P3[:, 2, 1] = q_[:, 1], -q_[:, 0]
            P3[:, :, 3:] = np.eye(3)
            P3 = P3.reshape(-1, 6)
            H = A.T @ A + w_pp * P3.T @ P3
            H += 1e-9 * np.trace(H) * np.eye(6)
            x = np.linalg.solve(H, A.T @ b + w_pp * P3.T @ (tgt - p).ravel())
            w_, tau = x[:3], x[3:]
            dR = _rotation_step(w_)
            Y = (Y - c) @ dR.T + c + tau
            R_all = dR @ R_all
        rows, tgt, nrm, frac, rms = pairs(Y, vertex_normals(Y, ref_faces))
        d_pp = np.linalg.norm(tgt - Y[rows], axis=1)
        score = float(np.sqrt(np.mean(d_pp ** 2))) / max(frac, 1e-3)  # closer and more overlap is better
        return score, Y, R_all, s

    tried = [rigid(*st) for st in starts]
    _, Y, R_all, s_all = min(tried, key=lambda x: x[0])
    # 3. smooth non-rigid displacement in the reference's eigenfunctions, coarse to fine:
    #    point-to-plane on the scan's tangent planes plus ``tangential`` point-to-point
    base = Y
    K_ = Phi.shape[1]
    D = np.zeros((0, 3))
    for k in schedule:
        k = min(int(k), K_)
        D = np.vstack([D, np.zeros((k - len(D), 3))])[:k]
        for _ in range(iterations):
            Y = base + Phi[:, :k] @ D
            rows, tgt, nrm, frac, rms = pairs(Y, vertex_normals(Y, ref_faces))
            A = Phi[rows, :k]
            r = tgt - base[rows]
            # unknowns vec(D) ordered (x coefficients, y coefficients, z coefficients)
            An = np.hstack([A * nrm[:, :1], A * nrm[:, 1:2], A * nrm[:, 2:]])      # (q, 3k)
            bn = np.einsum("ij,ij->i", r, nrm)
            G = An.T @ An
            G0 = A.T @ A
            G[:k, :k] += tangential * G0
            G[k:2 * k, k:2 * k] += tangential * G0
            G[2 * k:, 2 * k:] += tangential * G0
            rhs = An.T @ bn + tangential * (A.T @ r).T.ravel()
            reg = smooth * np.trace(G) / (3 * k) * np.tile(np.arange(k, dtype=np.float64), 3)
            if not similarity:
                D = np.linalg.solve(G + np.diag(reg), rhs).reshape(3, k).T
                continue
            # the similarity's rotation omega and scale sigma (about c) solved with the displacement,
            # unpenalised, then moved into ``base``: a face placed too small or tilted is not left to
            # the penalised displacement to correct (the constant eigenfunction carries translation)
            c = base[rows].mean(axis=0)
            q_ = base[rows] - c
            Bn = np.column_stack([np.cross(q_, nrm), (q_ * nrm).sum(1)])                 # (q, 4)
            zero = np.zeros(len(q_))
            Cs = [np.column_stack([zero, q_[:, 2], -q_[:, 1], q_[:, 0]]),                # point-to-point rows
                  np.column_stack([-q_[:, 2], zero, q_[:, 0], q_[:, 1]]),                # of omega x q + sigma q
                  np.column_stack([q_[:, 1], -q_[:, 0], zero, q_[:, 2]])]
            GB = An.T @ Bn + tangential * np.vstack([A.T @ Ca for Ca in Cs])
            BB = Bn.T @ Bn + tangential * sum(Ca.T @ Ca for Ca in Cs)
            full = np.block([[G + np.diag(reg), GB], [GB.T, BB + 1e-9 * np.trace(BB) * np.eye(4)]])
            u = np.linalg.solve(full, np.concatenate([rhs, Bn.T @ bn + tangential * sum(
                Ca.T @ r[:, a] for a, Ca in enumerate(Cs))]))
            D = u[:3 * k].reshape(3, k).T
            w_, sig = u[3 * k:3 * k + 3], float(np.clip(u[-1], -0.05, 0.05))
            dR = _rotation_step(w_)
            base = c + (1.0 + sig) * (base - c) @ dR.T
            R_all, s_all = dR @ R_all, s_all * (1.0 + sig)
    Y = base + Phi[:, :len(D)] @ D
    rows, tgt, nrm, frac, rms = pairs(Y, vertex_normals(Y, ref_faces))
    lm = np.einsum("lc,lcd->ld", np.asarray(lm_bary, dtype=np.float64), Y[np.asarray(ref_faces)[lm_face]])
    on_surface = closest_points(V, scan_faces, lm)[0]
    return Registration(vertices=Y, landmarks=on_surface, rms=float(rms), kept=float(frac), rotation=R_all,
                        scale=float(s_all))
