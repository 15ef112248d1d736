"""Morphable model construction: Procrustes alignment, PCA with missing data, the model type.

The input of this stage is a set of ``N`` registered meshes that share one template
topology (vertex ``j`` of every mesh is the same anatomical point), possibly with some
vertices missing (holes in a scan, regions the correspondence step could not reach),
plus optional per-vertex colours. The output is a linear statistical model in the
sense of Blanz & Vetter / the Basel Face Model / statismo::

    shape(alpha) = mean_shape + sum_j alpha_j * sqrt(shape_variances[j]) * shape_components[j]
    color(beta)  = mean_color + sum_j beta_j  * sqrt(color_variances[j]) * color_components[j]

with ``alpha, beta ~ N(0, I)`` and components orthonormal when flattened (xyz or rgb
interleaved, i.e. ``components.reshape(k, 3 * n)`` has orthonormal rows). As in statismo,
the model is a probabilistic PCA (Tipping & Bishop 1999): the covariance it describes is
``U diag(variances) U^T + noise_variance * I``.

Steps
-----
1. :func:`generalised_procrustes` removes pose (rotation, translation and, by default,
   scale) from the shapes, using only the vertices present in each shape.
2. :func:`pca` finds the principal subspace. With missing entries it uses iterative
   SVD imputation ("EM-PCA" / SVD-impute; Troyanskaya et al. 2001, Ilin & Raiko 2010):
   missing entries start at the column mean, a rank-``k`` PCA is fitted, missing entries
   are replaced by their rank-``k`` reconstruction, and this repeats until the imputed
   values stop changing. When the dimension ``D`` exceeds the number of samples ``N``
   (always, for face meshes) the eigenproblem is solved on the ``N x N`` Gram matrix.
3. :func:`build_model` runs both on shapes and colours and returns a :class:`Model`.

Units are those of the input (millimetres by convention); see
:func:`generalised_procrustes` for how the similarity mode keeps them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import solve_triangular

from mmbuild.mesh import InputError, TexturedMesh

__all__ = [
    "Similarity",
    "procrustes",
    "GPAResult",
    "generalised_procrustes",
    "PCAResult",
    "pca",
    "Projection",
    "Sample",
    "Model",
    "build_model",
]

log = logging.getLogger(__name__)

_ALIGNMENTS = ("similarity", "rigid", "none")


# --------------------------------------------------------------------------------------
# Procrustes
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# Generalised Procrustes analysis
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class GPAResult:
    """Result of :func:`generalised_procrustes`.

    Attributes
    ----------
    aligned : (N, n, 3) float64
        ``aligned[i] = scales[i] * shapes[i] @ rotations[i].T + translations[i]``. Missing
        vertices are transformed like the others (NaN stays NaN).
    rotations : (N, 3, 3) float64
    scales : (N,) float64
        All 1 in rigid mode; geometric mean 1 in similarity mode.
    translations : (N, 3) float64
    mean : (n, 3) float64
        Per-vertex average of the aligned shapes over the shapes where the vertex is present;
        centroid at the origin, oriented like the first shape.
    n_iter : int
    converged : bool
    """

    aligned: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    translations: np.ndarray
    mean: np.ndarray
    n_iter: int
    converged: bool

    def transform(self, i: int) -> Similarity:
        """The transform that maps ``shapes[i]`` to ``aligned[i]``."""
        return Similarity(self.rotations[i], float(self.scales[i]), self.translations[i])


def _check_shapes_and_mask(shapes, mask, name: str = "shapes"):
    X = np.asarray(shapes, dtype=np.float64)
    if X.ndim != 3 or X.shape[2] != 3:
        raise InputError(name, f"must have shape (N, n, 3), got {X.shape}")
    N, n, _ = X.shape
    if N == 0 or n == 0:
        raise InputError(name, f"is empty: shape {X.shape}")
    if mask is None:
        M = np.ones((N, n), dtype=bool)
    else:
        M = np.asarray(mask)
        if M.shape != (N, n):
            raise InputError("mask", f"must have shape (N, n) = ({N}, {n}) like {name}, got {M.shape}")
        if M.dtype != bool:
            raise InputError("mask", f"must be boolean (True = vertex present), got dtype {M.dtype}")
    bad = M & ~np.isfinite(X).all(axis=2)
    if bad.any():
        i = int(np.flatnonzero(bad.any(axis=1))[0])
        count = int(bad[i].sum())
        hint = "; pass mask= to mark missing vertices" if mask is None else ""
        raise InputError(f"{name}[{i}]", f"{count} vertices marked present have NaN/inf values "
                                         f"(first: vertex {int(np.flatnonzero(bad[i])[0])}){hint}")
    return X, M


def _masked_mean(aligned: np.ndarray, M: np.ndarray) -> np.ndarray:
    w = M.astype(np.float64)[..., None]
    total = np.where(M[..., None], aligned, 0.0).sum(axis=0)
    return total / w.sum(axis=0)


def generalised_procrustes(shapes: np.ndarray, *, mode: str = "similarity",
                           mask: np.ndarray | None = None, max_iter: int = 100,
                           tol: float = 1e-10) -> GPAResult:
    """Generalised Procrustes analysis with missing vertices.

    Alternates (a) aligning every shape to the current mean with :func:`procrustes` over
    the vertices present in that shape, and (b) recomputing the mean as the per-vertex
    average over the shapes where each vertex is present. The start is every shape aligned
    to ``shapes[0]`` over their common vertices.

    Normalisation (what makes the fixed point unique): the mean's centroid (over all
    ``n`` vertices) is at the origin; its orientation is the least-squares rotation onto
    ``shapes[0]``; in similarity mode the scale factors are normalised to geometric mean
    1, so the aligned shapes are on average as large as the inputs and the units
    (millimetres) are kept. Rigid mode keeps every scale at 1.

    Parameters
    ----------
    shapes : (N, n, 3) float64
        Shapes in dense correspondence. Values at missing vertices are ignored (may be NaN).
    mode : {"similarity", "rigid"}
    mask : (N, n) bool, optional
        True where a vertex is present. Default: all present.
    max_iter : int
        Maximum number of alternations.
    tol : float
        Stop when the RMS change of the mean is below ``tol`` times its RMS radius.

    Returns
    -------
    GPAResult

    Raises
    ------
    InputError
        On bad shapes or mask, a vertex missing from every shape, a shape with fewer than
        3 present vertices, or a shape sharing fewer than 3 vertices with ``shapes[0]``.
    """
    if mode not in ("similarity", "rigid"):
        raise InputError("mode", f"must be 'similarity' or 'rigid', got {mode!r}")
    X, M = _check_shapes_and_mask(shapes, mask)
    N, n, _ = X.shape
    with_scale = mode == "similarity"
    counts = M.sum(axis=0)
    if (counts == 0).any():
        idx = np.flatnonzero(counts == 0)
        raise InputError("mask", f"{idx.size} vertices are missing from every shape "
                                 f"(first: vertex {int(idx[0])}); drop them from the template")

    R = np.empty((N, 3, 3))
    s = np.ones(N)
    t = np.empty((N, 3))

    def fit_all(target):
        for i in range(N):
            p = M[i] if target is not None else M[i] & M[0]
            if p.sum() < 3:
                raise InputError(f"shapes[{i}]", f"has only {int(p.sum())} vertices present "
                                                 + ("" if target is not None else "in common with shapes[0] ")
                                                 + "(need >= 3 to align it)")
            ref = X[0] if target is None else target
            R[i], s[i], t[i] = _umeyama(X[i][p], ref[p], None, with_scale)

    def apply_all():
        return s[:, None, None] * np.einsum("nij,nvj->nvi", R, X) + t[:, None, :]

    def normalise():
        nonlocal aligned
        if with_scale:
            g = float(np.exp(np.mean(np.log(s))))
            s[:] /= g
            t[:] /= g
            aligned = aligned / g
        m = _masked_mean(aligned, M)
        c = m.mean(axis=0)
        t[:] -= c
        aligned = aligned - c
        return m - c

    fit_all(None)
    aligned = apply_all()
    mean = normalise()
    radius = float(np.sqrt(np.mean(np.sum(mean ** 2, axis=1)))) or 1.0
    converged = False
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        fit_all(mean)
        aligned = apply_all()
        new_mean = normalise()
        change = float(np.sqrt(np.mean(np.sum((new_mean - mean) ** 2, axis=1))))
        mean = new_mean
        if change <= tol * radius:
            converged = True
            break
    if not converged:
        log.warning("generalised_procrustes: no convergence after %d iterations", max_iter)

    # Orient the mean like shapes[0] (a rotation about the origin keeps the centroid there).
    Rstar = _umeyama(mean[M[0]], X[0][M[0]], None, False).rotation
    mean = mean @ Rstar.T
    aligned = aligned @ Rstar.T
    R = np.einsum("ij,njk->nik", Rstar, R)
    t = t @ Rstar.T
    log.debug("generalised_procrustes: %d shapes, %d vertices, %s, %d iterations",
              N, n, mode, n_iter)
    return GPAResult(aligned=aligned, rotations=R, scales=s.copy(), translations=t, mean=mean,
                     n_iter=n_iter, converged=converged)


# --------------------------------------------------------------------------------------
# PCA (with missing data)
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PCAResult:
    """Result of :func:`pca`.

    Attributes
    ----------
    mean : (D,) float64
    components : (k, D) float64
        Orthonormal rows (to machine precision), by decreasing variance; sign fixed so the
        entry of largest magnitude is positive.
    variances : (k,) float64
        PPCA variances ``eigenvalues - noise_variance`` (statismo's ``pcaVariance``).
    eigenvalues : (k,) float64
        Sample variances along the components (covariance eigenvalues, divisor ``N - 1``).
    noise_variance : float
        Maximum-likelihood isotropic noise of the PPCA model: the discarded variance
        divided by the ``D - k`` discarded dimensions.
    total_variance : float
        Trace of the sample covariance (of the imputed data when entries are missing).
    scores : (N, k) float64
        Projections of the (imputed) centred data on the components.
    n_iter : int
        Imputation iterations (0 without missing data).
    converged : bool
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    eigenvalues: np.ndarray
    noise_variance: float
    total_variance: float
    scores: np.ndarray
    n_iter: int
    converged: bool

    @property
    def n_components(self) -> int:
        return int(self.components.shape[0])

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        """(k,) fraction of the total variance along each component."""
        if self.total_variance <= 0:
            return np.zeros_like(self.eigenvalues)
        return self.eigenvalues / self.total_variance


_THREADS = None


def _single_blas_thread():
    """Context limiting BLAS to one thread: for the many small (N x N, k x k) LAPACK calls
    of the imputation loop, where thread start-up costs more than it saves (and an
    oversubscribed machine makes multi-threaded small calls 10-50x slower)."""
    global _THREADS
    if _THREADS is None:
        from threadpoolctl import ThreadpoolController
        _THREADS = ThreadpoolController()
    return _THREADS.limit(limits=1, user_api="blas")


def _eig_small(Xc: np.ndarray):
    """Eigen-decomposition of the smaller of ``Xc Xc^T`` (Gram) and ``Xc^T Xc``.

    Returns ``(lam, vecs, gram)`` with ``lam`` descending (clipped at 0): eigenvalues of
    ``Xc^T Xc`` (equal to those of the Gram matrix), ``vecs`` (N, r) left vectors if
    ``gram`` else (D, r) right vectors.
    """
    N, D = Xc.shape
    gram = D >= N
    C = Xc @ Xc.T if gram else Xc.T @ Xc
    if C.shape[0] <= 1000:
        with _single_blas_thread():
            lam, vecs = np.linalg.eigh(C)
    else:
        lam, vecs = np.linalg.eigh(C)
    # Descending order; contiguous copies (negative strides would keep matmul off BLAS).
    lam, vecs = np.ascontiguousarray(lam[::-1]), np.ascontiguousarray(vecs[:, ::-1])
    return np.clip(lam, 0.0, None), vecs, gram


def _choose_k(lam: np.ndarray, total: float, n_components, variance_fraction, k_max: int) -> int:
    if total <= 0 or lam.size == 0 or lam[0] <= 0:
        return 0
    positive = int(np.sum(lam > 1e-12 * lam[0]))
    limit = min(positive, k_max)
    if n_components is not None:
        return min(int(n_components), limit)
    frac = np.cumsum(lam) / total
    k = int(np.searchsorted(frac, variance_fraction * (1 - 1e-12))) + 1
    return min(k, limit)


def _solve_psd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimum-norm solution of ``A x = b`` for a symmetric positive semi-definite ``A``."""
    try:
        L = np.linalg.cholesky(A)
        if np.diag(L).min() > 1e-7 * np.diag(L).max():
            return solve_triangular(L.T, solve_triangular(L, b, lower=True), lower=False)
    except np.linalg.LinAlgError:
        pass
    w, Q = np.linalg.eigh(A)
    keep = w > 1e-12 * max(w.max(), 0.0)
    return Q[:, keep] @ ((Q[:, keep].T @ b) / w[keep])


def _impute_rows(Xc, V, VtV, B, rows) -> float:
    """Re-impute, in place, the missing entries of each row of ``Xc`` from coefficients
    fitted to its present entries; returns the sum of squared changes.

    ``V (D, k)`` spans the subspace, ``VtV = V^T V``, ``B = Xc V``; ``rows`` lists
    ``(i, missing column ids)``.
    """
    sq_change = 0.0
    for i, m in rows:
        Vm = V[m]
        xm = Xc[i, m]
        # min |V_p c - x_p|^2 over present entries p: (V^T V - V_m^T V_m) c = V^T x - V_m^T x_m
        c = _solve_psd(VtV - Vm.T @ Vm, B[i] - Vm.T @ xm)
        new = Vm @ c
        sq_change += float(np.sum((new - xm) ** 2))
        Xc[i, m] = new
    return sq_change


def pca(data: np.ndarray, *, mask: np.ndarray | None = None, n_components: int | None = None,
        variance_fraction: float = 0.99, impute_rank: int | None = None, max_iter: int = 200,
        tol: float = 1e-7) -> PCAResult:
    """Principal component analysis, with missing entries handled by iterative SVD imputation.

    Without missing entries this is plain PCA of ``data``. With a ``mask``, missing entries
    are estimated by iterative SVD imputation (EM-style "PCA with missing values", cf.
    Ilin & Raiko 2010): they start at the column mean (over present entries); then,
    repeatedly, (1) a rank-``r`` PCA of the completed matrix gives a subspace ``V``, (2) each
    sample's coefficients are fitted by least squares to its *present* entries only,
    ``c_i = argmin |V_p c - x_p|``, and (3) its missing entries are replaced by the
    reconstruction ``V_m c_i``; until the RMS change of the imputed entries falls below
    ``tol`` times the RMS of the centred data. Fitting the coefficients to present entries
    (rather than projecting the completed row) converges much faster when the gaps are
    contiguous holes. The final components come from the completed data.

    The imputation rank ``r`` is re-chosen each iteration like the kept components (by
    ``n_components`` or ``variance_fraction``) but capped at ``impute_rank``, by default
    ``(N - 1) // 4``: each loading in a gap is effectively a regression on ``r`` scores
    over the samples that observe it, and least-squares prediction error grows like
    ``1 + r / (N - r)``, so a rank near ``N`` over-fits the gaps. Measured on 40
    ICT-FaceKit faces (100 identity dimensions), each with a contiguous hole of 10 % of
    the vertices: imputed-vertex RMS error 5.46 mm with mean imputation, 2.66 mm with the
    default cap (rank 9), 2.65 mm at rank 10, 4.5-5.3 mm at ranks 20-30. For data known
    to be exactly low-rank, pass ``impute_rank`` equal to that rank (never above ``N - 2``:
    a rank ``N - 1`` fit reproduces any completion and never moves the imputed values).

    When ``D >= N`` the eigenproblem is solved on the ``N x N`` Gram matrix ``Xc Xc^T``
    (``eigh``), otherwise on the ``D x D`` scatter matrix; the retained subspace is then
    refined by one Rayleigh-Ritz step (CholeskyQR2, then an SVD of the ``N x k`` projected
    data), so the components are orthonormal to machine precision even for small
    eigenvalues.

    Parameters
    ----------
    data : (N, D) float64
    mask : (N, D) bool, optional
        True where an entry is present. Missing entries are ignored (may be NaN).
    n_components : int, optional
        Number of components to keep (capped at the rank). Overrides ``variance_fraction``.
    variance_fraction : float
        Keep the fewest components whose eigenvalues sum to at least this fraction of the
        total variance, in (0, 1].
    impute_rank : int, optional
        Upper bound on the imputation rank (default ``(N - 1) // 4``, at most ``N - 2``).
    max_iter : int
        Maximum imputation iterations (0: mean imputation only).
    tol : float
        Relative convergence threshold of the imputation.

    Returns
    -------
    PCAResult

    Raises
    ------
    InputError
        On bad shapes, a non-boolean mask, non-finite present entries, a column with no
        present entry, or knobs out of range.
    """
    X = np.asarray(data, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise InputError("data", f"must have shape (N, D) with N, D >= 1, got {X.shape}")
    N, D = X.shape
    if n_components is not None and (int(n_components) != n_components or n_components < 0):
        raise InputError("n_components", f"must be a non-negative integer, got {n_components!r}")
    if not 0.0 < variance_fraction <= 1.0:
        raise InputError("variance_fraction", f"must be in (0, 1], got {variance_fraction!r}")
    if mask is not None:
        M = np.asarray(mask)
        if M.shape != X.shape:
            raise InputError("mask", f"must have the shape of data {X.shape}, got {M.shape}")
        if M.dtype != bool:
            raise InputError("mask", f"must be boolean (True = present), got dtype {M.dtype}")
        if M.all():
            M = None
    else:
        M = None
    if M is None:
        if not np.isfinite(X).all():
            raise InputError("data", "contains NaN/inf; pass mask= to mark missing entries")
    else:
        if not np.isfinite(X[M]).all():
            raise InputError("data", "entries marked present contain NaN/inf")
        if (~M.any(axis=0)).any():
            j = int(np.flatnonzero(~M.any(axis=0))[0])
            raise InputError("mask", f"{int((~M.any(axis=0)).sum())} columns have no present entry "
                                     f"(first: column {j}); they cannot be estimated")
    k_max = min(N - 1, D)

    # Centred working copy (one buffer of N x D).
    if M is None:
        mean = X.mean(axis=0)
        Xc = X - mean
    else:
        Mf = M.astype(np.float64)
        mean = np.where(M, X, 0.0).sum(axis=0) / Mf.sum(axis=0)
        Xc = np.where(M, X - mean, 0.0)  # missing entries start at the column mean
    n_iter, converged = 0, True

    if M is not None:
        miss = ~M
        n_miss = int(miss.sum())
        rows = [(i, np.flatnonzero(miss[i])) for i in np.flatnonzero(miss.any(axis=1))]
        converged = False
        if impute_rank is None:
            k_imp_max = min(N - 2, max(1, (N - 1) // 4))
        else:
            k_imp_max = min(N - 2, int(impute_rank))
        if k_imp_max < 1 or max_iter == 0:
            if max_iter > 0:
                log.warning("pca: %d samples are too few to impute missing entries; "
                            "using column means", N)
            converged = max_iter == 0
        else:
            scale = float(np.sqrt(np.einsum("ij,ij->", Xc, Xc) / Xc.size)) or 1.0
            for n_iter in range(1, max_iter + 1):
                lam, vecs, gram = _eig_small(Xc)
                k = min(_choose_k(lam, float(lam.sum()), n_components, variance_fraction, k_max),
                        k_imp_max)
                if k == 0:
                    converged = True
                    break
                V = (Xc.T @ vecs[:, :k]) / np.sqrt(lam[:k]) if gram else vecs[:, :k]  # (D, k)
                VtV = V.T @ V
                B = Xc @ V  # (N, k): V^T x_i over all entries, present and imputed
                with _single_blas_thread():
                    sq_change = _impute_rows(Xc, V, VtV, B, rows)
                shift = Xc.mean(axis=0)  # keep the working copy centred
                Xc -= shift
                mean += shift
                change = float(np.sqrt(sq_change / n_miss))
                if change <= tol * scale:
                    converged = True
                    break
            if not converged:
                log.warning("pca: imputation did not converge in %d iterations", max_iter)
            log.debug("pca: imputed %d missing entries in %d iterations", n_miss, n_iter)

    lam, vecs, gram = _eig_small(Xc)
    total_ss = float(np.einsum("ij,ij->", Xc, Xc))
    k = _choose_k(lam, total_ss, n_components, variance_fraction, k_max)
    if n_components is not None and k < n_components:
        log.info("pca: %d components requested but the data have rank %d", n_components, k)
    denom = max(N - 1, 1)
    if k > 0:
        if gram:  # right singular vectors, orthonormal up to eps * lam_max / lam_j
            Q = (Xc.T @ vecs[:, :k]) / np.sqrt(lam[:k])
            for _ in range(2):  # CholeskyQR2: re-orthonormalise to machine precision
                L = np.linalg.cholesky(Q.T @ Q)
                Q = solve_triangular(L, Q.T, lower=True).T
        else:
            Q = vecs[:, :k]
        B = Xc @ Q
        Ub, S, Wt = np.linalg.svd(B, full_matrices=False)
        V = Q @ Wt.T  # (D, k)
        order = np.argsort(-S, kind="stable")
        V, S, Ub = V[:, order], S[order], Ub[:, order]
        flip = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(k)])
        flip[flip == 0] = 1.0
        V = V * flip
        components = np.ascontiguousarray(V.T)
        scores = Ub * (S * flip)
        eig = S ** 2 / denom
    else:
        components = np.zeros((0, D))
        scores = np.zeros((N, 0))
        eig = np.zeros(0)
    total_var = total_ss / denom
    noise = max(total_var - float(eig.sum()), 0.0) / (D - k) if D > k else 0.0
    variances = np.clip(eig - noise, 0.0, None)
    return PCAResult(mean=mean, components=components, variances=variances, eigenvalues=eig,
                     noise_variance=float(noise), total_variance=float(total_var), scores=scores,
                     n_iter=n_iter, converged=converged)


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------

class Projection(NamedTuple):
    """Result of :meth:`Model.project`.

    Attributes
    ----------
    alpha : (k_s,) float64
        Shape coefficients (standard deviations if ``normalized``).
    beta : (k_c,) float64 or None
        Colour coefficients, None when no colours were given.
    to_model : Similarity
        Maps the input vertices into the model frame (identity without alignment).
    shape_rms : float
        RMS distance, over the present vertices, between the aligned input and the
        model reconstruction (input units).
    """

    alpha: np.ndarray
    beta: np.ndarray | None
    to_model: Similarity
    shape_rms: float


class Sample(NamedTuple):
    """Result of :meth:`Model.sample`: ``vertices (n, 3)``, ``colors (n, 3) or None``,
    ``alpha (k_s,)``, ``beta (k_c,)`` (coefficients in standard deviations)."""

    vertices: np.ndarray
    colors: np.ndarray | None
    alpha: np.ndarray
    beta: np.ndarray


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True, eq=False, kw_only=True)
class Model:
    """A 3D morphable model: linear (PPCA) models of shape and per-vertex colour.

    Arrays are stored as read-only views (float64 / int64 inputs are not copied).
    Components are orthonormal when flattened:
    ``shape_components.reshape(k_s, 3 * n)`` has orthonormal rows, xyz interleaved per
    vertex (the statismo / Basel Face Model layout); the same for colour (rgb).

    Attributes
    ----------
    mean_shape : (n, 3) float64
        Mean vertex positions (input units, millimetres by convention).
    shape_components : (k_s, n, 3) float64
    shape_variances : (k_s,) float64
        Variance (mm^2) along each shape component, non-increasing.
    faces : (m, 3) int64
        Template triangles, counter-clockwise seen from outside.
    mean_color : (n, 3) float64 or None
        Mean per-vertex RGB in [0, 1]; None for a shape-only model.
    color_components : (k_c, n, 3) float64
        Empty (0, n, 3) for a shape-only model.
    color_variances : (k_c,) float64
    shape_noise_variance : float
        PPCA isotropic noise of the shape model (mm^2).
    color_noise_variance : float
    landmark_indices : (L,) int64 or None
        Template landmarks as vertex ids.
    alignment : {"similarity", "rigid", "none"}
        How training shapes were aligned; :meth:`project` aligns the same way.
    """

    mean_shape: np.ndarray
    shape_components: np.ndarray
    shape_variances: np.ndarray
    faces: np.ndarray
    mean_color: np.ndarray | None = None
    color_components: np.ndarray | None = None
    color_variances: np.ndarray | None = None
    shape_noise_variance: float = 0.0
    color_noise_variance: float = 0.0
    landmark_indices: np.ndarray | None = None
    alignment: str = "similarity"

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        mean = np.asarray(self.mean_shape, dtype=np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3 or mean.shape[0] == 0:
            raise InputError("mean_shape", f"must have shape (n, 3), got {mean.shape}")
        n = mean.shape[0]
        comps = np.asarray(self.shape_components, dtype=np.float64)
        if comps.ndim != 3 or comps.shape[1:] != (n, 3):
            raise InputError("shape_components", f"must have shape (k, {n}, 3), got {comps.shape}")
        var = np.asarray(self.shape_variances, dtype=np.float64)
        if var.shape != (comps.shape[0],):
            raise InputError("shape_variances", f"must have shape ({comps.shape[0]},), got {var.shape}")
        if not (np.isfinite(var).all() and (var >= 0).all()):
            raise InputError("shape_variances", "must be finite and non-negative")
        faces = np.asarray(self.faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise InputError("faces", f"must be integer with shape (m, 3), got {faces.shape} {faces.dtype}")
        faces = faces.astype(np.int64, copy=False)
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise InputError("faces", f"index vertices outside 0..{n - 1}")
        if self.mean_color is None:
            if self.color_components is not None and np.asarray(self.color_components).size:
                raise InputError("color_components", "given without mean_color")
            cmean = None
            ccomps = np.zeros((0, n, 3))
            cvar = np.zeros(0)
        else:
            cmean = np.asarray(self.mean_color, dtype=np.float64)
            if cmean.shape != (n, 3):
                raise InputError("mean_color", f"must have shape ({n}, 3), got {cmean.shape}")
            ccomps = (np.zeros((0, n, 3)) if self.color_components is None
                      else np.asarray(self.color_components, dtype=np.float64))
            if ccomps.ndim != 3 or ccomps.shape[1:] != (n, 3):
                raise InputError("color_components", f"must have shape (k, {n}, 3), got {ccomps.shape}")
            cvar = (np.zeros(0) if self.color_variances is None
                    else np.asarray(self.color_variances, dtype=np.float64))
            if cvar.shape != (ccomps.shape[0],):
                raise InputError("color_variances", f"must have shape ({ccomps.shape[0]},), got {cvar.shape}")
            if not (np.isfinite(cvar).all() and (cvar >= 0).all()):
                raise InputError("color_variances", "must be finite and non-negative")
        lm = self.landmark_indices
        if lm is not None:
            lm = np.asarray(lm)
            if lm.ndim != 1 or not np.issubdtype(lm.dtype, np.integer):
                raise InputError("landmark_indices",
                                 f"must be a 1-D integer array, got {lm.shape} {lm.dtype}")
            lm = lm.astype(np.int64, copy=False)
            if lm.size and (lm.min() < 0 or lm.max() >= n):
                raise InputError("landmark_indices", f"must be vertex ids in 0..{n - 1}")
        if self.alignment not in _ALIGNMENTS:
            raise InputError("alignment", f"must be one of {_ALIGNMENTS}, got {self.alignment!r}")
        for name, value in (("shape_noise_variance", self.shape_noise_variance),
                            ("color_noise_variance", self.color_noise_variance)):
            if not (np.isfinite(value) and value >= 0):
                raise InputError(name, f"must be finite and non-negative, got {value!r}")
            set_(name, float(value))
        set_("mean_shape", _readonly(mean))
        set_("shape_components", _readonly(comps))
        set_("shape_variances", _readonly(var))
        set_("faces", _readonly(faces))
        set_("mean_color", None if cmean is None else _readonly(cmean))
        set_("color_components", _readonly(ccomps))
        set_("color_variances", _readonly(cvar))
        set_("landmark_indices", None if lm is None else _readonly(lm))

    # ---- sizes ------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(self.mean_shape.shape[0])

    @property
    def n_shape_components(self) -> int:
        return int(self.shape_components.shape[0])

    @property
    def n_color_components(self) -> int:
        return int(self.color_components.shape[0])

    @property
    def has_color(self) -> bool:
        return self.mean_color is not None

    @property
    def shape_std(self) -> np.ndarray:
        """(k_s,) standard deviations of the shape components."""
        return np.sqrt(self.shape_variances)

    @property
    def color_std(self) -> np.ndarray:
        """(k_c,) standard deviations of the colour components."""
        return np.sqrt(self.color_variances)

    # ---- synthesis --------------------------------------------------------------------
    @staticmethod
    def _coefficients(c, k: int, std: np.ndarray, normalized: bool, name: str) -> np.ndarray:
        if c is None:
            return np.zeros(k)
        c = np.atleast_1d(np.asarray(c, dtype=np.float64))
        if c.ndim != 1 or c.shape[0] > k:
            raise InputError(name, f"must be a vector of at most {k} coefficients, got shape {c.shape}")
        if not np.isfinite(c).all():
            raise InputError(name, "contains NaN/inf")
        out = np.zeros(k)
        out[: c.shape[0]] = c
        return out * std if normalized else out

    def instance(self, alpha=None, beta=None, *, normalized: bool = True):
        """Synthesise a face.

        Parameters
        ----------
        alpha : (<= k_s,) float64, optional
            Shape coefficients; missing trailing ones are 0. Default: the mean.
        beta : (<= k_c,) float64, optional
            Colour coefficients.
        normalized : bool
            Coefficients are in standard deviations (True) or in input units along the
            unit-norm components (False).

        Returns
        -------
        vertices : (n, 3) float64
        colors : (n, 3) float64 or None
            Not clipped to [0, 1]; None for a shape-only model.
        """
        a = self._coefficients(alpha, self.n_shape_components, self.shape_std, normalized, "alpha")
        verts = self.mean_shape + np.tensordot(a, self.shape_components, axes=1)
        if not self.has_color:
            if beta is not None and np.asarray(beta).size:
                raise InputError("beta", "the model has no colour part")
            return verts, None
        b = self._coefficients(beta, self.n_color_components, self.color_std, normalized, "beta")
        colors = self.mean_color + np.tensordot(b, self.color_components, axes=1)
        return verts, colors

    def instance_mesh(self, alpha=None, beta=None, *, normalized: bool = True,
                      name: str = "instance") -> TexturedMesh:
        """:meth:`instance` as a :class:`TexturedMesh` (colours clipped to [0, 1], float32)."""
        v, c = self.instance(alpha, beta, normalized=normalized)
        vc = None if c is None else np.clip(c, 0.0, 1.0).astype(np.float32)
        lm = None if self.landmark_indices is None else v[self.landmark_indices]
        return TexturedMesh(vertices=v, faces=np.array(self.faces), vertex_colors=vc,
                            landmarks=lm, name=name, source="<model>")

    def sample(self, rng=None) -> Sample:
        """Draw a random face, ``alpha, beta ~ N(0, I)``.

        Parameters
        ----------
        rng : numpy.random.Generator or int or None

        Returns
        -------
        Sample
        """
        rng = np.random.default_rng(rng)
        alpha = rng.standard_normal(self.n_shape_components)
        beta = rng.standard_normal(self.n_color_components)
        v, c = self.instance(alpha, beta if self.has_color else None)
        return Sample(v, c, alpha, beta)

    # ---- analysis ---------------------------------------------------------------------
    @staticmethod
    def _solver(components: np.ndarray, variances: np.ndarray, present: np.ndarray, ridge: float):
        """Least-squares solver for coefficients (unnormalised) over present vertices."""
        k = components.shape[0]
        U = components[:, present, :].reshape(k, -1)  # (k, 3p)
        if k == 0:
            return lambda d: np.zeros(0)
        full = bool(present.all())
        if full and ridge == 0.0:
            return lambda d: U @ d.reshape(-1)
        A = U @ U.T
        if ridge > 0:
            with np.errstate(divide="ignore"):
                A = A + ridge * np.diag(np.where(variances > 0, 1.0 / variances, 1e300))
        w, Q = np.linalg.eigh(A)
        inv = np.where(w > 1e-12 * max(w.max(), 1e-300), 1.0 / np.where(w > 0, w, 1.0), 0.0)
        if (inv == 0).any():
            log.warning("project: %d model directions are not observed by the present vertices; "
                        "their coefficients are set to 0", int((inv == 0).sum()))
        P = (Q * inv) @ Q.T @ U
        return lambda d: P @ d.reshape(-1)

    def project(self, vertices: np.ndarray, *, mask: np.ndarray | None = None, align: bool = True,
                colors: np.ndarray | None = None, normalized: bool = True, ridge: float = 0.0,
                max_iter: int = 100, tol: float = 1e-12) -> Projection:
        """Model coefficients of a face in correspondence with the template.

        Solves ``min ||T(x)_p - mean_p - U_p c||^2 (+ ridge * sum_j c_j^2 / var_j)`` over the
        present vertices ``p``. With ``align`` the pose ``T`` (of the kind the model was
        built with, :attr:`alignment`) is estimated too, alternating Procrustes onto the
        current reconstruction (starting from the mean) with the linear solve, until the
        reconstruction changes by less than ``tol`` times the mean's RMS radius. With
        ``ridge = shape_noise_variance`` the solve is the PPCA posterior mean.

        Parameters
        ----------
        vertices : (n, 3) float64
        mask : (n,) bool, optional
            True where a vertex is present. Default: all.
        align : bool
            Estimate the pose; otherwise the vertices are taken to be in the model frame.
        colors : (n, 3) float64, optional
            Per-vertex RGB in [0, 1] to project on the colour model (same mask, no pose).
        normalized : bool
            Return coefficients in standard deviations (True) or input units (False).
        ridge : float
            Tikhonov weight (0: plain least squares).
        max_iter : int
            Maximum pose/shape alternations.
        tol : float

        Returns
        -------
        Projection
        """
        n = self.n_vertices
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (n, 3):
            raise InputError("vertices", f"must have shape ({n}, 3), got {v.shape}")
        p = np.ones(n, dtype=bool) if mask is None else np.asarray(mask)
        if p.shape != (n,) or p.dtype != bool:
            raise InputError("mask", f"must be boolean with shape ({n},), got {p.shape} {p.dtype}")
        if p.sum() < 3:
            raise InputError("mask", f"needs at least 3 present vertices, got {int(p.sum())}")
        if not np.isfinite(v[p]).all():
            raise InputError("vertices", "present vertices contain NaN/inf")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise InputError("ridge", f"must be finite and non-negative, got {ridge!r}")
        solve = self._solver(self.shape_components, self.shape_variances, p, ridge)
        mean_p = self.mean_shape[p]
        comps_p = self.shape_components[:, p, :]
        mode = self.alignment if align else "none"
        T = Similarity.identity()
        vp = v[p]
        if mode == "none":
            c = solve(vp - mean_p)
            recon = mean_p + np.tensordot(c, comps_p, axes=1)
        else:
            radius = float(np.sqrt(np.mean(np.sum((mean_p - mean_p.mean(0)) ** 2, axis=1)))) or 1.0
            recon = mean_p
            c = np.zeros(self.n_shape_components)
            for _ in range(max_iter):
                T = _umeyama(vp, recon, None, mode == "similarity")
                c = solve(T.apply(vp) - mean_p)
                new = mean_p + np.tensordot(c, comps_p, axes=1)
                change = float(np.sqrt(np.mean(np.sum((new - recon) ** 2, axis=1))))
                recon = new
                if change <= tol * radius:
                    break
            T = _umeyama(vp, recon, None, mode == "similarity")
        rms = float(np.sqrt(np.mean(np.sum((T.apply(vp) - recon) ** 2, axis=1))))
        alpha = c / np.where(self.shape_std > 0, self.shape_std, 1.0) if normalized else c
        beta = None
        if colors is not None:
            if not self.has_color:
                raise InputError("colors", "the model has no colour part")
            col = np.asarray(colors, dtype=np.float64)
            if col.shape != (n, 3):
                raise InputError("colors", f"must have shape ({n}, 3), got {col.shape}")
            if not np.isfinite(col[p]).all():
                raise InputError("colors", "present vertices contain NaN/inf")
            csolve = self._solver(self.color_components, self.color_variances, p, ridge)
            b = csolve(col[p] - self.mean_color[p])
            beta = b / np.where(self.color_std > 0, self.color_std, 1.0) if normalized else b
        return Projection(alpha, beta, T, rms)


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------

def build_model(shapes: np.ndarray, colors: np.ndarray | None, faces: np.ndarray, *,
                mask: np.ndarray | None = None, gpa: str | None = "similarity",
                variance_fraction: float = 0.99, n_components: int | None = None,
                color_variance_fraction: float | None = None,
                color_n_components: int | None = None,
                landmark_indices: np.ndarray | None = None, impute_rank: int | None = None,
                max_iter: int = 200, tol: float = 1e-7) -> Model:
    """Build a morphable model from registered meshes.

    Runs :func:`generalised_procrustes` on the shapes (unless ``gpa`` is None/"none"), then
    :func:`pca` on the aligned shapes and, if given, on the colours (not aligned), each
    flattened to ``(N, 3 n)`` xyz / rgb interleaved, with the vertex mask expanded to
    the three coordinates.

    Parameters
    ----------
    shapes : (N, n, 3) float64
        Vertex positions in correspondence with the template (millimetres).
    colors : (N, n, 3) float or None
        Per-vertex RGB in [0, 1]; None for a shape-only model.
    faces : (m, 3) int64
        Template triangles.
    mask : (N, n) bool, optional
        True where a vertex is present (applies to shape and colour). Missing values are
        ignored and may be NaN.
    gpa : {"similarity", "rigid", None}
        Alignment; None (or "none") when the shapes are already in a common frame.
    variance_fraction : float
        Fraction of the shape variance to keep (ignored if ``n_components`` is given).
    n_components : int, optional
        Number of shape components (and colour components unless ``color_n_components``).
    color_variance_fraction : float, optional
        Default: ``variance_fraction``.
    color_n_components : int, optional
        Default: ``n_components``.
    landmark_indices : (L,) int64, optional
        Template landmark vertex ids, stored in the model.
    impute_rank, max_iter, tol
        Imputation controls passed to :func:`pca`.

    Returns
    -------
    Model
    """
    X, M = _check_shapes_and_mask(shapes, mask)
    N, n, _ = X.shape
    if (~M.any(axis=0)).any():
        idx = np.flatnonzero(~M.any(axis=0))
        raise InputError("mask", f"{idx.size} vertices are missing from every shape "
                                 f"(first: vertex {int(idx[0])}); drop them from the template")
    mode = "none" if gpa is None else gpa
    if mode not in _ALIGNMENTS:
        raise InputError("gpa", f"must be 'similarity', 'rigid' or None, got {gpa!r}")
    faces_arr = np.asarray(faces)
    if faces_arr.ndim != 2 or faces_arr.shape[1] != 3 or not np.issubdtype(faces_arr.dtype, np.integer):
        raise InputError("faces", f"must be integer with shape (m, 3), "
                                  f"got {faces_arr.shape} {faces_arr.dtype}")
    if faces_arr.size and (faces_arr.min() < 0 or faces_arr.max() >= n):
        raise InputError("faces", f"index vertices outside 0..{n - 1} (shapes have {n} vertices)")
    C = None
    if colors is not None:
        C, _ = _check_shapes_and_mask(colors, M, name="colors")
        if C.shape != X.shape:
            raise InputError("colors", f"must have the shape of shapes {X.shape}, got {C.shape}")
        present = C[M]
        if present.size and (present.min() < -1e-3 or present.max() > 1 + 1e-3):
            log.warning("build_model: colours range over [%.3g, %.3g], expected [0, 1]",
                        float(present.min()), float(present.max()))

    if mode == "none":
        aligned = X
    else:
        aligned = generalised_procrustes(X, mode=mode, mask=M).aligned
    D_mask = None if M.all() else np.repeat(M, 3, axis=1)
    data = np.where(M[..., None], aligned, 0.0).reshape(N, 3 * n)
    shape_pca = pca(data, mask=D_mask, n_components=n_components,
                    variance_fraction=variance_fraction, impute_rank=impute_rank,
                    max_iter=max_iter, tol=tol)
    log.info("build_model: shape model with %d components (%.2f%% of variance) from %d shapes",
             shape_pca.n_components, 100 * float(shape_pca.explained_variance_ratio.sum()), N)
    kwargs = {}
    if C is not None:
        cdata = np.where(M[..., None], C, 0.0).reshape(N, 3 * n)
        color_pca = pca(cdata, mask=D_mask,
                        n_components=n_components if color_n_components is None else color_n_components,
                        variance_fraction=(variance_fraction if color_variance_fraction is None
                                           else color_variance_fraction),
                        impute_rank=impute_rank, max_iter=max_iter, tol=tol)
        log.info("build_model: colour model with %d components", color_pca.n_components)
        kwargs = dict(mean_color=color_pca.mean.reshape(n, 3),
                      color_components=color_pca.components.reshape(-1, n, 3),
                      color_variances=color_pca.variances,
                      color_noise_variance=color_pca.noise_variance)
    return Model(mean_shape=shape_pca.mean.reshape(n, 3),
                 shape_components=shape_pca.components.reshape(-1, n, 3),
                 shape_variances=shape_pca.variances,
                 shape_noise_variance=shape_pca.noise_variance,
                 faces=faces_arr.astype(np.int64),
                 landmark_indices=landmark_indices,
                 alignment=mode,
                 **kwargs)
