"""Fitting a morphable model to a scan surface: robust ICP under the model prior.

The model instance ``X(theta) = s R (mean + B alpha) + t`` (``B``: the shape, and expression
when the model has one, components scaled by their standard deviations) is pulled onto the
scan surface by iteratively reweighted Gauss–Newton on

    sum_i w_i [ (n_i . (X_i - p_i))^2 + mu |X_i - p_i|^2 ] / sigma^2
        + sum_l |X_l - L_l|^2 / sigma_lm^2  +  lam |alpha|^2

where ``p_i`` is the scan vertex nearest to model vertex ``i`` and ``n_i`` its normal
(point-to-plane with a small point-to-point part ``mu`` against sliding), ``L_l`` the scan's
landmarks (when given) on the model's landmark vertices, and ``lam |alpha|^2`` the model's
Gaussian prior (``alpha ~ N(0, I)``: the PPCA posterior mode when ``sigma^2`` is the
robust residual variance). Matches are rejected where a model vertex has no surface to
correspond to: nearest scan vertex on a scan boundary (holes, the scan's edge, a partial
scan), normals more than ``max_normal_angle`` apart, or a residual far outside the robust
scale (Tukey's biweight on a MAD estimate). The fit is coarse to fine: rigid (similarity
for models built with scale removed) iterations first, then pose and coefficients together
with the prior relaxed from strong to its true weight.

After the model fit an optional dense non-rigid refinement moves each vertex onto the scan
beyond the model's span (a smooth displacement field: weighted closest-point data plus a
graph-Laplacian membrane), and the colour coefficients are the ridge solution on the scan
colours at the matched points.

All coordinates are in the scan's frame and units (millimetres by convention).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import SPDSolver
from mmbuild.geometry.procrustes import Similarity, _umeyama
from mmbuild.geometry.topology import boundary_vertices, vertex_adjacency
from mmbuild.mesh import SurfaceQuery, TexturedMesh, vertex_normals
from mmbuild.uv.resample import bilinear

__all__ = ["SurfaceFit", "fit_surface", "surface_colors"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class SurfaceFit:
    """A model fitted to a scan surface.

    Attributes
    ----------
    alpha : (k_s,) float64
        Shape coefficients in standard deviations.
    gamma : (k_e,) float64
        Expression coefficients in standard deviations (empty without an expression part).
    beta : (k_c,) float64 or None
        Colour coefficients in standard deviations (None: no colour fitted).
    pose : Similarity
        Model frame -> scan frame.
    vertices : (n, 3) float64
        The model instance in the scan frame.
    colors : (n, 3) float64 or None
        The colour instance (None without ``beta``).
    refined : (n, 3) float64 or None
        ``vertices`` plus the non-rigid refinement (None when not asked for).
    residual : (n,) float64
        Distance of each (refined, else model) vertex to the scan surface; NaN where there
        is no scan surface to match (holes, outside a partial scan, flipped normals).
    inliers : (n,) bool
        Vertices whose match the robust weights accepted (a finite ``residual`` outside the
        inliers is a misfit: what the model cannot express, or an outlier in the scan).
    rms : float
        RMS of ``residual`` over the inliers.
    landmark_rms : float or None
        RMS distance of the model's landmark vertices to the scan landmarks (when given).
    iterations : int
    """

    alpha: np.ndarray
    gamma: np.ndarray
    beta: np.ndarray | None
    pose: Similarity
    vertices: np.ndarray
    colors: np.ndarray | None
    refined: np.ndarray | None
    residual: np.ndarray
    inliers: np.ndarray
    rms: float
    landmark_rms: float | None
    iterations: int

    @property
    def coverage(self) -> float:
        """Fraction of the model's vertices with an accepted match."""
        return float(self.inliers.mean())

    @property
    def mean_distance(self) -> float:
        """Mean of ``residual`` over the inliers (scan units)."""
        return float(np.nanmean(self.residual[self.inliers])) if self.inliers.any() else float("nan")


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """The rotation matrix of a rotation vector ``w (3,)`` (axis times angle, radians)."""
    return Rotation.from_rotvec(w).as_matrix()


def _skew_rows(a: np.ndarray) -> np.ndarray:
    """(n, 3, 3) matrices ``-[a]_x`` so that ``(-[a]_x) w = w x a``."""
    z = np.zeros(len(a))
    return -np.stack([np.stack([z, -a[:, 2], a[:, 1]], 1),
                      np.stack([a[:, 2], z, -a[:, 0]], 1),
                      np.stack([-a[:, 1], a[:, 0], z], 1)], 1)


def surface_colors(mesh: TexturedMesh, faces: np.ndarray, bary: np.ndarray) -> np.ndarray | None:
    """Colours of a scan at surface points given by (face, barycentric) pairs.

    Parameters
    ----------
    mesh : TexturedMesh
        With a texture (sampled bilinearly through its UVs) or vertex colours.
    faces : (p,) int64
    bary : (p, 3) float64

    Returns
    -------
    (p, 3) float64 or None
        RGB in [0, 1]; None when the scan has neither texture nor vertex colours. NaN
        where the texture lookup fails.
    """
    f = np.asarray(faces, dtype=np.int64)
    b = np.asarray(bary, dtype=np.float64)
    if mesh.has_texture:
        uv = (b[:, :, None] * mesh.uv[mesh.faces_uv[f]]).sum(1)
        tex = np.asarray(mesh.texture, dtype=np.float32)
        if tex.ndim == 2:
            tex = tex[:, :, None]
        th, tw = tex.shape[:2]
        xy = np.stack([uv[:, 0] * tw - 0.5, (1.0 - uv[:, 1]) * th - 0.5], 1)
        xy = np.clip(xy, 0.0, [tw - 1, th - 1])
        vals, _ = bilinear(tex, xy)
        vals = vals[:, :3] if vals.shape[1] >= 3 else np.repeat(vals[:, :1], 3, axis=1)
        return vals.astype(np.float64)
    if mesh.vertex_colors is not None:
        vc = np.asarray(mesh.vertex_colors, dtype=np.float64)[:, :3]
        return (b[:, :, None] * vc[mesh.faces[f]]).sum(1)
    return None


class _Scan:
    """What every iteration asks of the scan: nearest vertices, their normals, boundary."""

    def __init__(self, mesh: TexturedMesh):
        v = np.asarray(mesh.vertices, dtype=np.float64)
        self.vertices = v
        self.normals = vertex_normals(v, mesh.faces)
        # one ring around every boundary vertex: a nearest vertex there has no surface
        # beyond it, so the match may be a projection onto the rim
        bd = boundary_vertices(mesh.faces, len(v))
        if bd.any():
            A = vertex_adjacency(mesh.faces, len(v))
            bd = bd | (A @ bd.astype(np.float64) > 0)
        self.boundary = bd
        self.tree = cKDTree(v)
        self.surface = SurfaceQuery(v, mesh.faces)
        self.diameter = float(np.linalg.norm(v.max(0) - v.min(0)))


def _robust_weights(r: np.ndarray, ok: np.ndarray, floor: float, c: float = 4.685) -> tuple[np.ndarray, float]:
    """Tukey biweights of residuals ``r`` on a MAD scale (only ``ok`` entries count)."""
    if ok.sum() < 10:
        return np.zeros_like(r), float("nan")
    sigma = max(1.4826 * float(np.median(np.abs(r[ok]))), floor)
    u = r / (c * sigma)
    w = np.where(ok & (np.abs(u) < 1), (1 - u ** 2) ** 2, 0.0)
    return w, sigma


def fit_surface(model, mesh: TexturedMesh, *, landmark_indices=None, landmark_sigma: float = 1.0,
                prior_weight: float = 1.0, rigid_iterations: int = 10, iterations: int = 30,
                max_normal_angle: float = 60.0, tangential: float = 0.1, refine: bool = False,
                refine_stiffness: float = 30.0, refine_reach: float = 5.0, fit_color: bool = True, min_coverage: float = 0.3,
                effective_points: float = 100.0, max_points: int = 6000, tol: float = 1e-3) -> SurfaceFit:
    """Fit a morphable model to a scan by robust ICP under the model's prior.

    Parameters
    ----------
    model : mmbuild.model.model.Model
    mesh : TexturedMesh
        The scan, in millimetres (the model's units). Its ``landmarks`` are used when
        ``landmark_indices`` is given (initial pose and a landmark term).
    landmark_indices : (L,) int64, optional
        The model vertices of the scan's landmarks; default the model's own.
        Without landmarks the initial pose is the identity rotation (scans in the
        conventions' orientation: y up, +z towards the viewer) with the centroids aligned,
        refined from a few trial rotations.
    landmark_sigma : float
        Expected landmark error (mm): the landmark term's standard deviation.
    prior_weight : float
        Multiplies the prior ``|alpha|^2`` (1: the posterior mode).
    rigid_iterations, iterations : int
        Pose-only iterations, then pose + coefficient iterations (at most).
    max_normal_angle : float
        Matches whose normals differ by more (degrees) are rejected.
    tangential : float
        Weight of the point-to-point part relative to point-to-plane.
    refine : bool
        Add a dense non-rigid refinement beyond the model's span (``refined``).
    refine_stiffness : float
        Membrane weight of that refinement (larger: smoother).
    refine_reach : float
        The refinement follows matches up to this far (mm) from the model fit.
    fit_color : bool
        Fit the colour coefficients when model and scan both have colour.
    min_coverage : float
        Smallest fraction of the model's vertices that must find the scan surface; below
        it the fit is refused (a partial scan, or not a face at the model's scale).
    effective_points : float
        How many independent observations the whole surface counts as (neighbouring
        closest-point residuals share their errors); sets the balance of the surface
        against the landmarks and the prior.
    max_points : int
        Model vertices used by the iterations (an even random subset; the final matches,
        residuals and refinement use all of them).
    tol : float
        Stop when the instance moves less than this (mm RMS) in an iteration.

    Returns
    -------
    SurfaceFit

    Raises
    ------
    InputError
        Landmarks that do not match ``landmark_indices``, a scan far from the model's
        scale, or too little of the model matched.
    """
    n = model.n_vertices
    name = mesh.source if mesh.source not in ("<memory>", "<synthetic>") else mesh.name
    if not (np.isfinite(prior_weight) and prior_weight >= 0):
        raise InputError("prior_weight", f"must be finite and >= 0, got {prior_weight!r}")
    if not 0 <= min_coverage <= 1:
        raise InputError("min_coverage", f"must lie in [0, 1], got {min_coverage!r}")
    scan = _Scan(mesh)
    mean = model.mean_shape + (model.expression_mean if model.has_expression else 0.0)
    blocks = [model.shape_components * model.shape_std[:, None, None]]
    if model.has_expression:
        blocks.append(model.expression_components * model.expression_std[:, None, None])
    B = np.concatenate(blocks, axis=0).transpose(1, 2, 0)  # (n, 3, K)
    K = B.shape[2]
    k_s = model.n_shape_components
    with_scale = model.alignment == "similarity"
    model_diam = float(np.linalg.norm(mean.max(0) - mean.min(0)))
    ratio = scan.diameter / max(model_diam, 1e-12)
    if not 0.2 <= ratio <= 5.0:
        raise InputError(name, f"is {scan.diameter:.1f} units across and the model {model_diam:.1f} mm: "
                               "not a face at the model's scale (is the scan in millimetres?)")

    lm_idx = None
    lm = None
    if landmark_indices is None:
        landmark_indices = model.landmark_indices
    if landmark_indices is not None and mesh.landmarks is not None:
        lm_idx = np.asarray(landmark_indices, dtype=np.int64)
        lm = np.asarray(mesh.landmarks, dtype=np.float64)
        if lm.shape != (len(lm_idx), 3):
            raise InputError(name, f"has {lm.shape[0]} landmarks but the model has {len(lm_idx)}")
        if lm_idx.min() < 0 or lm_idx.max() >= n:
            raise InputError("landmark_indices", f"must index the model's {n} vertices")

    # ---- initial pose
    if lm is not None:
        T = _umeyama(mean[lm_idx], lm, None, True)
        if not 0.7 <= T.scale <= 1.4:
            raise InputError(name, f"its landmarks span {T.scale:.2f}x the model's: not a face at the model's "
                                   "scale (is the scan in millimetres?) or the landmarks are wrong")
        if not with_scale:
            T = _umeyama(mean[lm_idx], lm, None, False)
        starts = [T]
    else:
        c_scan = scan.vertices.mean(0)
        starts = []
        for yaw, pitch in ((0, 0), (25, 0), (-25, 0), (0, 20), (0, -20)):
            Rs = _rodrigues(np.deg2rad(pitch) * np.array([1.0, 0, 0])) @ _rodrigues(np.deg2rad(yaw) * np.array([0, 1.0, 0]))
            starts.append(Similarity(Rs, 1.0, c_scan - Rs @ mean.mean(0)))

    floor = 1e-3 * model_diam
    cos_max = float(np.cos(np.deg2rad(max_normal_angle)))
    model_faces = model.faces

    # the iterations use an even subset of the model's vertices (the final matches use all)
    sub = np.arange(n) if n <= max_points else np.sort(np.random.default_rng(0).choice(n, max_points, replace=False))

    def matches(X, trim: float | None, rows=None):
        """Nearest scan vertex per model vertex (of ``rows``), point-to-plane residual, rejections."""
        nm = vertex_normals(X, model_faces)
        if rows is not None:
            X, nm = X[rows], nm[rows]
        d, j = scan.tree.query(X, workers=-1)
        ns = scan.normals[j]
        ok = ~scan.boundary[j] & ((nm * ns).sum(1) > cos_max)
        if trim is not None and ok.any():
            ok &= d <= np.quantile(d[ok], trim)
        r = ((X - scan.vertices[j]) * ns).sum(1)
        return j, ns, r, d, ok

    def cost_of(X, trim):
        j, ns, r, d, ok = matches(X, trim, sub)
        w, _ = _robust_weights(r, ok, floor)
        return float(np.sum(w * r ** 2) / max(w.sum(), 1e-12)), w.sum() / sub.size

    def pose_iterations(T, alpha, n_iter, with_coeffs, lam_schedule, trim):
        R, s, t = T.rotation.copy(), float(T.scale), T.translation.copy()
        a = alpha.copy()
        it = 0
        X = s * (mean + B @ a) @ R.T + t
        for it in range(1, n_iter + 1):
            lam = lam_schedule(it)
            j, ns, r, d, ok = matches(X, trim, sub)
            w, sigma = _robust_weights(r, ok, floor)
            keep = np.flatnonzero(w > 0)
            if keep.size < 10:
                break
            sel = sub[keep]
            j, ns, r, ws = j[keep], ns[keep], r[keep], w[keep]
            c = X[sel].mean(0)
            A = X[sel] - c
            n_p = 7 if with_scale else 6
            P = n_p + (K if with_coeffs else 0)
            # point-to-plane rows
            Jpl = np.zeros((sel.size, P))
            Jpl[:, 0:3] = np.cross(A, ns)
            Jpl[:, 3:6] = ns
            if with_scale:
                Jpl[:, 6] = (ns * A).sum(1)
            # point-to-point rows
            Jpp = np.zeros((sel.size, 3, P))
            Jpp[:, :, 0:3] = _skew_rows(A)
            Jpp[:, :, 3:6] = np.eye(3)
            if with_scale:
                Jpp[:, :, 6] = A
            rpp = X[sel] - scan.vertices[j]
            if with_coeffs:
                SRB = s * np.einsum("ij,njk->nik", R, B[sel])
                Jpl[:, n_p:] = np.einsum("ni,nik->nk", ns, SRB)
                Jpp[:, :, n_p:] = SRB
            Jpp = Jpp.reshape(-1, P)
            wpp = np.repeat(ws, 3) * tangential
            H = (Jpl * ws[:, None]).T @ Jpl + (Jpp * wpp[:, None]).T @ Jpp
            g = (Jpl * ws[:, None]).T @ r + (Jpp * wpp[:, None]).T @ rpp.reshape(-1)
            # neighbouring residuals are not independent observations: the surface counts as
            # at most `effective_points` of them (the landmarks and the prior keep their weight)
            var = (sigma ** 2 + (model.shape_noise_variance if with_coeffs else 0.0)) \
                * max(1.0, ws.sum() / effective_points)
            H /= var
            g /= var
            if lm is not None:
                Xl = X[lm_idx]
                Al = Xl - c
                Jl = np.zeros((len(lm_idx), 3, P))
                Jl[:, :, 0:3] = _skew_rows(Al)
                Jl[:, :, 3:6] = np.eye(3)
                if with_scale:
                    Jl[:, :, 6] = Al
                if with_coeffs:
                    Jl[:, :, n_p:] = s * np.einsum("ij,njk->nik", R, B[lm_idx])
                Jl = Jl.reshape(-1, P)
                H += Jl.T @ Jl / landmark_sigma ** 2
                g += Jl.T @ (Xl - lm).reshape(-1) / landmark_sigma ** 2
            H[:n_p, :n_p] += 1e-9 * np.trace(H[:n_p, :n_p]) * np.eye(n_p)
            if with_coeffs:
                H[n_p:, n_p:] += lam * np.eye(K)
                g[n_p:] += lam * a
            try:
                delta = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                delta = -np.linalg.lstsq(H, g, rcond=None)[0]
            Rw = _rodrigues(delta[0:3])
            es = float(np.exp(delta[6])) if with_scale else 1.0
            R = Rw @ R
            s = s * es
            t = es * (Rw @ (t - c)) + c + delta[3:6]
            if with_coeffs:
                a = a + delta[n_p:]
            Xn = s * (mean + B @ a) @ R.T + t
            move = float(np.sqrt(np.mean(np.sum((Xn - X) ** 2, axis=1))))
            X = Xn
            log.debug("icp %s it %d: sigma %.3f, %d matched, move %.4f, lam %.3g", "coeffs" if with_coeffs else "pose",
                      it, sigma, sel.size, move, lam)
            if move < tol and it > 2:
                break
        return Similarity(R, s, t), a, X, it

    zeros = np.zeros(K)
    if len(starts) > 1:
        trials = []
        for T0 in starts:
            T1, _, X1, _ = pose_iterations(T0, zeros, 4, False, lambda i: 0.0, 0.8)
            trials.append((cost_of(X1, 0.8), T1))
        # most matched surface first, then the tighter fit
        T = max(trials, key=lambda c: (round(c[0][1], 2), -c[0][0]))[1]
    else:
        T = starts[0]
    T, _, X, it_r = pose_iterations(T, zeros, rigid_iterations, False, lambda i: 0.0, 0.9)
    lam_final = prior_weight
    schedule = lambda i: lam_final * max(1.0, 100.0 * 0.5 ** (i - 1))  # noqa: E731
    T, a, X, it_c = pose_iterations(T, zeros, iterations, True, schedule, None)

    if with_scale and not 0.75 <= T.scale <= 1.33:
        raise InputError(name, f"fits the model only at {T.scale:.2f}x its size: not a face at the model's scale")

    # ---- final matches, exact closest points, refinement
    j, ns, r, d, ok = matches(X, None)
    w, sigma = _robust_weights(r, ok, floor)
    inliers = w > 0
    if inliers.mean() < min_coverage:
        raise InputError(name, f"only {100 * inliers.mean():.1f}% of the model's surface found the scan "
                               f"({100 * min_coverage:.0f}% needed): a partial scan, or not a face at the "
                               "model's scale")
    refined = None
    V = X
    if refine:
        A_model = vertex_adjacency(model.faces, n)
        L = sp.eye(n) - sp.diags(1.0 / np.maximum(np.asarray(A_model.sum(1)).ravel(), 1)) @ A_model
        LtL = (L.T @ L).tocsc()
        D = np.zeros_like(X)
        for _ in range(4):
            Y = X + D
            cp, _, _ = scan.surface.closest(Y, candidates=8)
            _, _, rr, dd, okk = matches(Y, None)
            # what the model could not express is the point here: accept any match within
            # refine_reach (or the robust scale), rejecting only rims, flipped normals
            _, sig = _robust_weights(rr, okk, floor)
            ww = (okk & (dd <= max(refine_reach, 4.685 * sig))).astype(np.float64)
            solver = SPDSolver(sp.diags(ww + 1e-6) + refine_stiffness * LtL)
            D = solver(ww[:, None] * (cp - X))
        refined = X + D
        V = refined
        j, ns, r, d, ok = matches(V, None)
        w, sigma = _robust_weights(r, ok, floor)
        inliers = w > 0
    cp, fidx, bary = scan.surface.closest(V, candidates=8)
    residual = np.linalg.norm(cp - V, axis=1)
    residual[~ok] = np.nan
    rms = float(np.sqrt(np.mean(residual[inliers] ** 2))) if inliers.any() else float("nan")

    alpha = a[:k_s].copy()
    gamma = a[k_s:].copy()
    beta = None
    colors = None
    if fit_color and model.has_color:
        sc = surface_colors(mesh, fidx, bary)
        if sc is not None:
            good = inliers & np.isfinite(sc).all(1)
            if good.sum() >= 3:
                beta = model.project_colors(np.nan_to_num(sc), mask=good, ridge=model.color_noise_variance)
                _, colors = model.instance(alpha, beta, gamma if model.has_expression else None)
    lm_rms = None
    if lm is not None:
        lm_rms = float(np.sqrt(np.mean(np.sum((V[lm_idx] - lm) ** 2, axis=1))))
    log.info("%s: fitted %d components by robust ICP (%d + %d iterations): rms %.3f mm, %.0f%% matched%s",
             mesh.name, K, it_r, it_c, rms, 100 * inliers.mean(),
             "" if lm_rms is None else f", landmarks {lm_rms:.2f} mm")
    return SurfaceFit(alpha=alpha, gamma=gamma, beta=beta, pose=T, vertices=X, colors=colors, refined=refined,
                      residual=residual, inliers=inliers, rms=rms, landmark_rms=lm_rms,
                      iterations=it_r + it_c)
