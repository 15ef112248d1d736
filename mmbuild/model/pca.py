"""PCA of shape/texture vectors with missing entries."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular

from mmbuild.errors import InputError

__all__ = ['PCAResult', 'pca']

log = logging.getLogger(__name__)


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
        tol: float = 1e-7, center: bool = True) -> PCAResult:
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
    ``1 + r / (N - r)``, so a rank near ``N`` over-fits the gaps (measurements in
    ``docs/architecture.md``). For data known to be exactly low-rank, pass ``impute_rank``
    equal to that rank (never above ``N - 2``: a rank ``N - 1`` fit reproduces any
    completion and never moves the imputed values).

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
    center : bool
        Subtract the mean (PCA of the covariance). ``False``: the components of the second
        moment about zero (``mean`` is zero, divisor ``N``), for data whose natural origin is
        zero, such as expression offsets from a neutral face.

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
    k_max = min(N - 1, D) if center else min(N, D)

    # Centred working copy (one buffer of N x D).
    if not center:
        mean = np.zeros(D)
        Xc = X.copy() if M is None else np.where(M, X, 0.0)  # missing entries start at 0
    elif M is None:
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
                if center:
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
    denom = max(N - 1, 1) if center else N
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
