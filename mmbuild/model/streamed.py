"""PCA of more shapes than fit in memory: the data in blocks of scans on disk, every pass over
them a set of tasks (:mod:`mmbuild.engine`), the same algorithm as :func:`mmbuild.model.pca.pca`.

A :class:`RowStore` is a folder of row blocks (``r`` scans each): ``X_00000.npy`` ``(r, D)``
float64 data, ``M_00000.npy`` ``(r, D)`` bool mask (True = present) and the working copy
``W_00000.npy`` (centred, missing entries imputed) that the tasks rewrite. Each pass is a task
per block (or per pair of blocks for the Gram matrix), so a task holds at most two blocks
(``2 r D`` values) plus the ``(D, k)`` subspace: its memory does not grow with the number of
scans ``N``. The driver holds the ``(N, N)`` Gram matrix, the ``(D, k)`` components and the
``(N, k)`` scores: what any PCA of ``N`` scans returns.

The imputation is :func:`~mmbuild.model.pca.pca`'s: missing entries start at the column mean;
each iteration (1) eigen-decomposes the Gram matrix of the completed, centred data, (2) fits
each scan's coefficients to its present entries and (3) re-imputes its missing ones, then
re-centres, until the RMS change falls below ``tol`` times the RMS of the data.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular

from mmbuild.engine import LocalEngine
from mmbuild.errors import InputError
from mmbuild.io import save_npy
from mmbuild.model.pca import PCAResult, _choose_k, _solve_psd

__all__ = ["RowStore", "pca_streamed", "StreamedSolver"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RowStore:
    """A folder of row blocks of an ``(N, D)`` data matrix (see the module docstring)."""

    folder: Path
    rows: tuple  # rows per block

    @property
    def n_rows(self) -> int:
        return int(sum(self.rows))

    @property
    def n_blocks(self) -> int:
        return len(self.rows)

    @property
    def offsets(self) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(self.rows)]).astype(np.int64)

    def path(self, kind: str, block: int) -> Path:
        return Path(self.folder) / f"{kind}_{block:05d}.npy"

    def load(self, kind: str, block: int, mmap: bool = False) -> np.ndarray:
        return np.load(self.path(kind, block), mmap_mode="r" if mmap else None, allow_pickle=False)

    @classmethod
    def write(cls, folder, data: np.ndarray, mask: np.ndarray | None = None, *, rows_per_block: int = 64
              ) -> "RowStore":
        """Store an in-memory ``(N, D)`` matrix (and its mask) as blocks of ``rows_per_block`` rows."""
        X = np.asarray(data, dtype=np.float64)
        if X.ndim != 2 or X.shape[0] == 0:
            raise InputError("data", f"must have shape (N, D) with N >= 1, got {X.shape}")
        M = np.ones(X.shape, bool) if mask is None else np.asarray(mask)
        if M.shape != X.shape or M.dtype != bool:
            raise InputError("mask", f"must be boolean with the shape of data {X.shape}, got {M.shape} {M.dtype}")
        if int(rows_per_block) < 1:
            raise InputError("rows_per_block", f"must be at least 1, got {rows_per_block}")
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for b, i in enumerate(range(0, X.shape[0], int(rows_per_block))):
            sl = slice(i, i + int(rows_per_block))
            save_npy(folder / f"X_{b:05d}.npy", X[sl])
            save_npy(folder / f"M_{b:05d}.npy", M[sl])
            rows.append(X[sl].shape[0])
        return cls(folder, tuple(rows))


# ---- tasks (module level: they travel to cluster workers by reference) -------------------

def _column_sums(store: RowStore, b: int):
    X, M = store.load("X", b), store.load("M", b)
    return np.where(M, X, 0.0).sum(axis=0), M.sum(axis=0).astype(np.float64)


def _start(store: RowStore, mean: np.ndarray, b: int) -> float:
    X, M = store.load("X", b), store.load("M", b)
    if not np.isfinite(X[M]).all():
        raise InputError(store.path("X", b), "entries marked present contain NaN/inf")
    W = np.where(M, X - mean, 0.0)  # missing entries start at the column mean
    save_npy(store.path("W", b), W)
    return float(np.einsum("ij,ij->", W, W))


def _gram_block(store: RowStore, pair):
    i, j = pair
    Wi = store.load("W", i)
    Wj = Wi if i == j else store.load("W", j)
    return Wi @ Wj.T


def _project(store: RowStore, U: np.ndarray, b: int) -> np.ndarray:
    o = store.offsets
    return store.load("W", b).T @ U[o[b]:o[b + 1]]


def _impute(store: RowStore, V: np.ndarray, VtV: np.ndarray, b: int):
    """Re-impute block ``b``'s missing entries (as :func:`mmbuild.model.pca._impute_rows`);
    returns the sum of squared changes and the block's column sums."""
    W, M = store.load("W", b), store.load("M", b)
    B = W @ V
    sq = 0.0
    for i in np.flatnonzero((~M).any(axis=1)):
        m = np.flatnonzero(~M[i])
        Vm, xm = V[m], W[i, m]
        c = _solve_psd(VtV - Vm.T @ Vm, B[i] - Vm.T @ xm)
        new = Vm @ c
        sq += float(np.sum((new - xm) ** 2))
        W[i, m] = new
    save_npy(store.path("W", b), W)
    return sq, W.sum(axis=0)


def _shift(store: RowStore, shift: np.ndarray, b: int) -> None:
    save_npy(store.path("W", b), store.load("W", b) - shift)


def _square_sum(store: RowStore, b: int) -> float:
    W = store.load("W", b)
    return float(np.einsum("ij,ij->", W, W))


def _times(store: RowStore, Q: np.ndarray, b: int) -> np.ndarray:
    return store.load("W", b) @ Q


# ---- the driver --------------------------------------------------------------------------

def _gram(store: RowStore, eng) -> np.ndarray:
    o = store.offsets
    pairs = [(i, j) for i in range(store.n_blocks) for j in range(i, store.n_blocks)]
    G = np.empty((store.n_rows, store.n_rows))
    for (i, j), g in zip(pairs, eng.map(lambda p, s=store: _gram_block(s, p), pairs, desc="pca: Gram")):
        G[o[i]:o[i + 1], o[j]:o[j + 1]] = g
        G[o[j]:o[j + 1], o[i]:o[i + 1]] = g.T
    return G


def _eig(G: np.ndarray):
    lam, vecs = np.linalg.eigh(G)
    lam, vecs = np.ascontiguousarray(lam[::-1]), np.ascontiguousarray(vecs[:, ::-1])
    return np.clip(lam, 0.0, None), vecs


def pca_streamed(store: RowStore, *, n_components: int | None = None, variance_fraction: float = 0.99,
                 impute_rank: int | None = None, max_iter: int = 200, tol: float = 1e-7,
                 engine=None) -> PCAResult:
    """:func:`mmbuild.model.pca.pca` of the matrix in ``store``, a pass over its blocks at a time.

    Parameters
    ----------
    store : RowStore
        ``N`` rows of dimension ``D >= N`` (the Gram-matrix case, shapes of many vertices).
    n_components, variance_fraction, impute_rank, max_iter, tol
        As :func:`mmbuild.model.pca.pca`.
    engine : mmbuild.engine.LocalEngine or DaskEngine, optional
        Where the block tasks run (the store must be on a file system the workers share).

    Returns
    -------
    PCAResult
        Equal to :func:`~mmbuild.model.pca.pca`'s to floating-point tolerance.
    """
    from functools import partial

    eng = engine or LocalEngine()
    N = store.n_rows
    blocks = list(range(store.n_blocks))
    D = int(store.load("X", 0, mmap=True).shape[1])
    if D < N:
        raise InputError("store", f"has more rows ({N}) than columns ({D}): use mmbuild.model.pca.pca")
    if n_components is not None and (int(n_components) != n_components or n_components < 0):
        raise InputError("n_components", f"must be a non-negative integer, got {n_components!r}")
    if not 0.0 < variance_fraction <= 1.0:
        raise InputError("variance_fraction", f"must be in (0, 1], got {variance_fraction!r}")
    k_max = min(N - 1, D)
    sums, counts = eng.total(partial(_column_sums, store), blocks, desc="pca: mean")
    if (counts == 0).any():
        j = int(np.flatnonzero(counts == 0)[0])
        raise InputError("mask", f"{int((counts == 0).sum())} columns have no present entry "
                                 f"(first: column {j}); they cannot be estimated")
    mean = sums / counts
    total0 = eng.total(partial(_start, store, mean), blocks, desc="pca: centre")
    n_miss = int(N * D - counts.sum())
    n_iter, converged = 0, True
    if n_miss:
        converged = False
        k_imp_max = min(N - 2, max(1, (N - 1) // 4)) if impute_rank is None else min(N - 2, int(impute_rank))
        if k_imp_max < 1 or max_iter == 0:
            if max_iter > 0:
                log.warning("pca_streamed: %d samples are too few to impute missing entries; using column means", N)
            converged = max_iter == 0
        else:
            scale = float(np.sqrt(total0 / (N * D))) or 1.0
            for n_iter in range(1, max_iter + 1):
                lam, vecs = _eig(_gram(store, eng))
                k = min(_choose_k(lam, float(lam.sum()), n_components, variance_fraction, k_max), k_imp_max)
                if k == 0:
                    converged = True
                    break
                U = vecs[:, :k] / np.sqrt(lam[:k])
                V = eng.total(partial(_project, store, U), blocks, desc="pca: subspace")  # (D, k)
                sq, colsum = eng.total(partial(_impute, store, V, V.T @ V), blocks, desc="pca: impute")
                shift = colsum / N  # keep the working copy centred
                eng.map(partial(_shift, store, shift), blocks, desc="pca: re-centre")
                mean += shift
                if float(np.sqrt(sq / n_miss)) <= tol * scale:
                    converged = True
                    break
            if not converged:
                log.warning("pca_streamed: imputation did not converge in %d iterations", max_iter)
    G = _gram(store, eng)
    lam, vecs = _eig(G)
    total_ss = float(np.trace(G))
    k = _choose_k(lam, total_ss, n_components, variance_fraction, k_max)
    denom = max(N - 1, 1)
    if k > 0:
        Q = eng.total(partial(_project, store, vecs[:, :k] / np.sqrt(lam[:k])), blocks, desc="pca: components")
        for _ in range(2):  # CholeskyQR2
            L = np.linalg.cholesky(Q.T @ Q)
            Q = solve_triangular(L, Q.T, lower=True).T
        B = np.concatenate(eng.map(partial(_times, store, Q), blocks, desc="pca: scores"))
        Ub, S, Wt = np.linalg.svd(B, full_matrices=False)
        V = Q @ Wt.T
        order = np.argsort(-S, kind="stable")
        V, S, Ub = V[:, order], S[order], Ub[:, order]
        flip = np.sign(V[np.argmax(np.abs(V), axis=0), np.arange(k)])
        flip[flip == 0] = 1.0
        V = V * flip
        components, scores, eig = np.ascontiguousarray(V.T), Ub * (S * flip), S ** 2 / denom
    else:
        components, scores, eig = np.zeros((0, D)), np.zeros((N, 0)), np.zeros(0)
    total_var = total_ss / denom
    noise = max(total_var - float(eig.sum()), 0.0) / (D - k) if D > k else 0.0
    return PCAResult(mean=mean, components=components, variances=np.clip(eig - noise, 0.0, None),
                     eigenvalues=eig, noise_variance=float(noise), total_variance=float(total_var),
                     scores=scores, n_iter=n_iter, converged=converged)


@dataclass(frozen=True)
class StreamedSolver:
    """A drop-in for :func:`mmbuild.model.pca.pca` (``build_model(..., solver=...)``) that
    stores the data as row blocks under ``folder`` and runs :func:`pca_streamed` on
    ``engine``; data with more rows than columns go to the in-memory :func:`pca`."""

    folder: Path
    engine: object = None
    rows_per_block: int = 32

    def __call__(self, data, *, mask=None, **kwargs) -> PCAResult:
        import shutil

        from mmbuild.model.pca import pca

        X = np.asarray(data)
        if X.ndim != 2 or X.shape[1] < X.shape[0]:
            return pca(data, mask=mask, **kwargs)
        folder = Path(self.folder)
        if folder.exists():
            shutil.rmtree(folder)
        try:
            store = RowStore.write(folder, X, mask, rows_per_block=self.rows_per_block)
            return pca_streamed(store, engine=self.engine, **kwargs)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
