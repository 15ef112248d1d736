"""Pairwise functional maps (equations 5 and 8 of Functional Faces) with an orientation-preserving
term, and the descriptor projections they are solved from (conventions: :mod:`mmbuild.correspond.fmaps`).
"""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from typing import NamedTuple

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from mmbuild.errors import InputError

__all__ = ['descriptor_coefficients', 'orientation_operators', 'pairwise_map', 'fmap_energy']

log = logging.getLogger(__name__)

#: BLAS threads used inside :func:`pairwise_map` and :func:`groupwise_maps` (many small
#: dense products and ~900-square solves).  On the 2-core development machines, with other
#: work sharing the cores, one thread made :func:`pairwise_map` at 50k vertices about twice
#: as fast as two (0.9-1.7 s against 2.2-3.3 s); ``None`` keeps the process setting.
DEFAULT_BLAS_THREADS = 1


def _blas(threads):
    return threadpool_limits(limits=threads) if threads is not None else nullcontext()


# --------------------------------------------------------------------------- validation

def _evecs(name: str, evecs, k: int | None = None) -> np.ndarray:
    e = np.asarray(evecs)
    if e.ndim != 2 or e.shape[0] == 0 or e.shape[1] == 0:
        raise InputError(name, f"must have shape (n, k) with n, k >= 1, got {e.shape}")
    if k is not None:
        if k > e.shape[1]:
            raise InputError(name, f"has {e.shape[1]} columns (eigenfunctions) but k={k} are needed")
        e = e[:, :k]
    return np.ascontiguousarray(e, dtype=np.float64)


def _evals(name: str, evals, k: int) -> np.ndarray:
    w = np.asarray(evals, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] < k:
        raise InputError(name, f"must have shape (k,) with k >= {k}, got {w.shape}")
    if not np.isfinite(w[:k]).all():
        raise InputError(name, "contains NaN/inf")
    return w[:k].copy()


def _mass(name: str, mass, n: int):
    if mass is None:
        raise InputError(name, "is required")
    if sp.issparse(mass):
        if mass.shape != (n, n):
            raise InputError(name, f"must have shape ({n}, {n}), got {mass.shape}")
        return mass
    m = np.asarray(mass, dtype=np.float64)
    if m.shape == (n,):
        return sp.diags(m)
    if m.shape != (n, n):
        raise InputError(name, f"must be an (n, n) matrix or the (n,) diagonal with n={n}, got {m.shape}")
    return m


def _functions(name: str, F, n: int) -> np.ndarray:
    f = np.asarray(F, dtype=np.float64)
    if f.ndim == 1:
        f = f[:, None]
    if f.ndim != 2 or f.shape[0] != n or f.shape[1] == 0:
        raise InputError(name, f"must have shape ({n}, t) with t >= 1, got {np.shape(F)}")
    if not np.isfinite(f).all():
        raise InputError(name, "contains NaN/inf values")
    return f


def _fmap(name: str, C) -> np.ndarray:
    c = np.asarray(C, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] == 0 or c.shape[1] == 0:
        raise InputError(name, f"must be a (k2, k1) matrix, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise InputError(name, "contains NaN/inf")
    return c


def _indices(name: str, idx, n: int) -> np.ndarray:
    a = np.asarray(idx)
    if a.ndim != 1:
        raise InputError(name, f"must be a 1-d array of vertex indices, got shape {a.shape}")
    if a.size and not np.issubdtype(a.dtype, np.integer):
        raise InputError(name, f"must hold integer vertex indices, got dtype {a.dtype}")
    a = a.astype(np.int64, copy=False)
    if a.size and (a.min() < 0 or a.max() >= n):
        raise InputError(name, f"indexes vertices {a.min()}..{a.max()} but the mesh has {n} vertices")
    return a


def _faces(name: str, faces, n: int) -> np.ndarray:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InputError(name, f"must have shape (m, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputError(name, f"must hold integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= n:
        raise InputError(name, f"indexes vertices {f.min()}..{f.max()} but the eigenvectors have {n} rows")
    return f


def _check_k(k) -> int:
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError("k", f"must be a positive integer, got {k!r}")
    return int(k)


def _weight(name: str, w) -> float:
    w = float(w)
    if not np.isfinite(w) or w < 0:
        raise InputError(name, f"must be a finite non-negative number, got {w}")
    return w


# --------------------------------------------------------------------------- functions

def descriptor_coefficients(evecs: np.ndarray, mass, F: np.ndarray, *, k: int | None = None,
                            normalize: bool = True) -> np.ndarray:
    """Spectral coefficients ``evecs.T @ mass @ F`` of descriptor functions.

    Parameters
    ----------
    evecs : (n, K) float64
        M-orthonormal eigenfunctions.
    mass : (n, n) sparse matrix or (n,) diagonal
    F : (n, t) or (n,) float64
        Descriptor values, one function per column.
    k : int, optional
        Use the first ``k`` eigenfunctions (default all ``K``).
    normalize : bool
        Scale each function to unit L2 norm ``sqrt(f^T M f)`` on this mesh first
        (a constant-zero function is left as is).

    Returns
    -------
    (k, t) float64
    """
    e = _evecs("evecs", evecs, k)
    n = e.shape[0]
    M = _mass("mass", mass, n)
    f = _functions("F", F, n)
    return _project(e, M, f, normalize)[1]


def orientation_operators(evecs: np.ndarray, faces: np.ndarray, G: np.ndarray) -> np.ndarray:
    """Reduced orientation operators ``O_g[i, j] = integral phi_i (dg ^ dphi_j)``.

    For a function ``g`` the operator ``X -> <n x grad g, grad X>`` (Ren et al. 2018)
    in the basis: ``O_g = evecs.T @ M @ (that operator) @ evecs``.  With piecewise-linear
    functions ``<n x grad g, grad h> = n . (grad g x grad h)`` is constant on each
    triangle and equals ``sum_b (g[c_{b-1}] - g[c_{b+1}]) h[c_b] / (2 area)`` over its
    counter-clockwise corners ``c_0, c_1, c_2``; the area cancels against the integral
    of ``phi_i``, so the operator depends only on the triangles' winding (not on the
    vertex positions).  A reflection changes its sign, which is what the
    orientation-preserving term ``||C O1 - O2 C||`` uses.

    Parameters
    ----------
    evecs : (n, k) float64
    faces : (m, 3) int64
        Counter-clockwise seen from outside (consistent winding on both meshes).
    G : (n, q) float64
        The functions ``g``.

    Returns
    -------
    (q, k, k) float64
    """
    e = _evecs("evecs", evecs)
    n, k = e.shape
    f = _faces("faces", faces, n)
    g = _functions("G", G, n)
    q = g.shape[1]
    V = [e[f[:, b]] for b in range(3)]                              # (m, k): phi at corner b
    U = V[0] + V[1] + V[2]                                          # 3 x mean of phi over the face
    # per face t, sum_b (g[c_{b-1}] - g[c_{b+1}]) / 6 phi(c_b) is area_t / 3 times
    # <n x grad g, grad phi>_t, so O_g = U^T Z_g (one dense product per g)
    gf = g[f]                                                       # (m, 3, q)
    out = np.empty((q, k, k))
    for j in range(q):
        Z = sum(((gf[:, (b - 1) % 3, j] - gf[:, (b + 1) % 3, j]) / 6.0)[:, None] * V[b] for b in range(3))
        out[j] = U.T @ Z
    return out


def _orientation_functions(F1n, F2n, A1, A2, n_orient):
    """The ``n_orient`` leading common combinations of the descriptors (same weights on both)."""
    stacked = np.vstack([A1, A2])
    _, s, Vt = np.linalg.svd(stacked, full_matrices=False)
    q = int(min(n_orient, int((s > 1e-9 * s[0]).sum()) if s.size and s[0] > 0 else 0))
    V = Vt[:q].T
    return F1n @ V, F2n @ V


def _mass_times(M, F):
    """``M @ F``; a diagonal sparse ``M`` (lumped mass) as a row scaling."""
    if sp.issparse(M):
        M = M.tocsr()
        n = M.shape[0]
        if M.nnz == n and np.array_equal(M.indptr, np.arange(n + 1)) and np.array_equal(M.indices, np.arange(n)):
            return M.data[:, None] * F
    return M @ F


def _project(e, M, F, normalize):
    """``(F', e^T M F')`` with ``F'`` = ``F`` scaled to unit ``M``-norm columns if ``normalize``."""
    MF = _mass_times(M, F)
    if normalize:
        norm = np.sqrt(np.maximum(np.einsum("ij,ij->j", F, MF), 0.0))
        scale = np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
        F, MF = F * scale, MF * scale
    return F, e.T @ MF


# --------------------------------------------------------------------------- pairwise map

def _lap_mask(evals_1, evals_2, scale):
    l1 = evals_1 / scale
    l2 = evals_2 / scale
    return (l2[:, None] - l1[None, :]) ** 2                         # (k2, k1)


def _solve_rowwise(A1, A2, mask, w_desc, w_comm):
    """Exact minimiser of w_desc ||C A1 - A2||^2 + w_comm sum mask * C^2, row by row."""
    S11 = A1 @ A1.T
    B = A2 @ A1.T                                                   # (k2, k1)
    k2, k1 = mask.shape
    C = np.empty((k2, k1))
    ridge = 1e-12 * max(np.trace(S11) / k1, 1e-300)
    for r in range(k2):
        H = w_desc * S11 + np.diag(w_comm * mask[r] + ridge * w_desc)
        C[r] = scipy.linalg.solve(H, w_desc * B[r], assume_a="pos")
    return C


def _solve_full(A1, A2, mask, O1, O2, w_desc, w_comm, w_orient):
    """Exact minimiser with the orientation term: one (k2 k1)-square SPD system.

    vec is row-major (``C.ravel()``): vec(X C Y) = (X kron Y^T) vec C.
    """
    k2, k1 = mask.shape
    S11 = A1 @ A1.T
    H = w_desc * np.kron(np.eye(k2), S11)
    H[np.diag_indices_from(H)] += w_comm * mask.ravel()
    b = w_desc * (A2 @ A1.T).ravel()
    if O1.shape[0]:
        # sum_f ||(I kron O1^T - O2 kron I) x||^2
        #   = x^T [I kron sum O1 O1^T + sum O2^T O2 kron I - sum (O2 kron O1) - sum (O2^T kron O1^T)] x
        P11 = np.einsum("fab,fcb->ac", O1, O1)
        P22 = np.einsum("fba,fbc->ac", O2, O2)
        K = np.tensordot(O2, O1, axes=([0], [0]))                  # (k2, k2, k1, k1): O2[a,b] O1[c,d]
        K = K.transpose(0, 2, 1, 3).reshape(k2 * k1, k2 * k1)      # (a c),(b d) = O2 kron O1
        H += w_orient * (np.kron(np.eye(k2), P11) + np.kron(P22, np.eye(k1)) - K - K.T)
    H[np.diag_indices_from(H)] += 1e-12 * max(np.trace(H) / H.shape[0], 1e-300)
    x = scipy.linalg.solve(H, b, assume_a="pos")
    return x.reshape(k2, k1)


def fmap_energy(C_21: np.ndarray, A_1: np.ndarray, A_2: np.ndarray, evals_1: np.ndarray,
                evals_2: np.ndarray, *, w_desc: float = 1.0, w_comm: float = 0.1,
                w_orient: float = 0.0, O_1: np.ndarray | None = None,
                O_2: np.ndarray | None = None) -> dict:
    """The terms of the pairwise objective minimised by :func:`pairwise_map`.

    ``E = w_desc / t ||C A1 - A2||^2 + w_comm sum (l2_r - l1_c)^2 C_rc^2
    + w_orient / q sum_g ||C O1_g - O2_g C||^2`` with eigenvalues divided by the largest
    of the two spectra (equation 8 of the paper, plus the orientation term).

    Parameters
    ----------
    C_21 : (k2, k1) float64
    A_1, A_2 : (k1, t), (k2, t) float64
        Descriptor coefficients (already normalised, see :func:`descriptor_coefficients`).
    evals_1, evals_2 : (>= k1,), (>= k2,) float64
    w_desc, w_comm, w_orient : float
    O_1, O_2 : (q, k1, k1), (q, k2, k2) float64, optional
        Orientation operators, already normalised as in :func:`pairwise_map`.

    Returns
    -------
    dict
        ``{"desc", "comm", "orient", "total"}`` (weighted terms, floats).
    """
    C = _fmap("C_21", C_21)
    k2, k1 = C.shape
    l1, l2 = _evals("evals_1", evals_1, k1), _evals("evals_2", evals_2, k2)
    scale = max(l1.max(), l2.max(), 1e-300)
    mask = _lap_mask(l1, l2, scale)
    t = A_1.shape[1]
    e_desc = w_desc / t * float(np.sum((C @ A_1 - A_2) ** 2))
    e_comm = w_comm * float(np.sum(mask * C ** 2))
    e_or = 0.0
    if O_1 is not None and len(O_1):
        e_or = w_orient / len(O_1) * float(sum(np.sum((C @ a - b @ C) ** 2) for a, b in zip(O_1, O_2)))
    return {"desc": e_desc, "comm": e_comm, "orient": e_or, "total": e_desc + e_comm + e_or}


def pairwise_map(evals_1: np.ndarray, evecs_1: np.ndarray, mass_1, F_1: np.ndarray,
                 evals_2: np.ndarray, evecs_2: np.ndarray, mass_2, F_2: np.ndarray, *,
                 k: int | tuple[int, int] = 30, w_desc: float = 1.0, w_comm: float = 0.1,
                 w_orient: float | None = None, faces_1: np.ndarray | None = None,
                 faces_2: np.ndarray | None = None, n_orient: int = 4, normalize: bool = True,
                 blas_threads: int | None = DEFAULT_BLAS_THREADS) -> np.ndarray:
    """Functional map from mesh 1 to mesh 2 by the exact minimiser of equation 8.

    Minimises (see :func:`fmap_energy` and the module notes on normalisation)::

        w_desc / t  ||C A1 - A2||^2                      function preservation
      + w_comm      ||C L1 - L2 C||^2                    commutativity with the Laplacian
      + w_orient / q sum_g ||C O1_g - O2_g C||^2         orientation preservation

    Without the orientation term the problem separates by rows of ``C`` (the Laplacian
    term is diagonal): each row is a ``k1 x k1`` ridge regression, solved exactly.  With
    it, the exact minimiser of the full quadratic is found from one ``(k1 k2)``-square
    SPD system (900 unknowns at k = 30).

    The orientation term (Ren et al. 2018, "Continuous and orientation-preserving
    correspondences via functional maps") makes the map commute with the operators
    ``X -> <n x grad g, grad X>`` for ``n_orient`` functions ``g``: the leading principal
    combinations of the descriptors, taken with the same weights on both meshes.  Those
    operators change sign under a reflection, so a left-right flip of a symmetric face
    is penalised even when every descriptor is itself symmetric (heat or wave kernel
    signatures).  It needs the faces of both meshes, consistently wound
    (counter-clockwise seen from outside).

    Parameters
    ----------
    evals_1 : (>= k1,) float64
    evecs_1 : (n1, >= k1) float64
        M-orthonormal eigenfunctions of mesh 1.
    mass_1 : (n1, n1) sparse matrix or (n1,) diagonal
    F_1 : (n1, t) float64
        Descriptor functions on mesh 1 (``t`` functions, in the same order as ``F_2``).
    evals_2, evecs_2, mass_2, F_2
        The same for mesh 2 (``n2`` vertices, ``F_2`` of shape ``(n2, t)``).
    k : int or (k1, k2)
        Size of the map (the paper uses 30).
    w_desc, w_comm : float
        Weights of the function-preservation and Laplacian-commutativity terms
        (``w_comm = 0.1`` measured best against 0.01 and 1 on remeshed synthetic faces;
        ``w_comm = 1`` is the paper's ``alpha = 1`` in this normalisation).
    w_orient : float, optional
        Weight of the orientation term.  Default: ``1.0`` when ``faces_1`` and
        ``faces_2`` are given, else ``0`` (no orientation term).
    faces_1, faces_2 : (m1, 3), (m2, 3) int64, optional
        Triangles of the meshes, needed for the orientation term.
    n_orient : int
        Number of descriptor combinations used by the orientation term (4 was as good as
        8 or 16 on symmetric synthetic faces, at half the cost).
    normalize : bool
        Scale every descriptor to unit L2 norm on its mesh (recommended).
    blas_threads : int or None
        BLAS threads while solving (see :data:`DEFAULT_BLAS_THREADS`).

    Returns
    -------
    C_21 : (k2, k1) float64
        ``C_21 @ a1`` are the coefficients on mesh 2 of the function with coefficients
        ``a1`` on mesh 1.
    """
    k1, k2 = (k, k) if np.isscalar(k) else tuple(k)
    k1, k2 = _check_k(k1), _check_k(k2)
    e1, e2 = _evecs("evecs_1", evecs_1, k1), _evecs("evecs_2", evecs_2, k2)
    l1, l2 = _evals("evals_1", evals_1, k1), _evals("evals_2", evals_2, k2)
    M1, M2 = _mass("mass_1", mass_1, e1.shape[0]), _mass("mass_2", mass_2, e2.shape[0])
    f1, f2 = _functions("F_1", F_1, e1.shape[0]), _functions("F_2", F_2, e2.shape[0])
    if f1.shape[1] != f2.shape[1]:
        raise InputError("F_2", f"must have as many functions (columns) as F_1: "
                                f"{f1.shape[1]} vs {f2.shape[1]}")
    w_desc, w_comm = _weight("w_desc", w_desc), _weight("w_comm", w_comm)
    have_faces = faces_1 is not None and faces_2 is not None
    if w_orient is None:
        w_orient = 1.0 if have_faces else 0.0
    w_orient = _weight("w_orient", w_orient)
    if w_orient > 0 and not have_faces:
        raise InputError("w_orient", "the orientation term needs faces_1 and faces_2 (or set w_orient=0)")
    if max(l1.max(), l2.max()) <= 0:
        raise InputError("evals_1", "all eigenvalues in use are zero: k must exceed the number of "
                                    "connected components")
    orient = w_orient > 0 and n_orient > 0
    fc1 = _faces("faces_1", faces_1, e1.shape[0]) if orient else None
    fc2 = _faces("faces_2", faces_2, e2.shape[0]) if orient else None
    t0 = time.perf_counter()
    with _blas(blas_threads):
        C = _pairwise(_Side(l1, e1, M1, f1, fc1), _Side(l2, e2, M2, f2, fc2), w_desc=w_desc, w_comm=w_comm,
                      w_orient=w_orient, n_orient=n_orient, normalize=normalize)
    log.debug("pairwise_map: k=(%d,%d), %d functions, orient=%s, %.3f s", k1, k2, f1.shape[1],
              w_orient > 0, time.perf_counter() - t0)
    return C


class _Side(NamedTuple):
    """One mesh of a pairwise map: eigenvalues (k,), eigenvectors (n, k), mass (n, n), functions
    (n, t) and faces (m, 3) (``None``: no orientation term)."""

    evals: np.ndarray
    evecs: np.ndarray
    mass: object
    functions: np.ndarray
    faces: np.ndarray | None


def _pairwise(side_1: _Side, side_2: _Side, *, w_desc, w_comm, w_orient, n_orient, normalize):
    l1, e1, M1, f1, fc1 = side_1
    l2, e2, M2, f2, fc2 = side_2
    (f1, A1), (f2, A2) = _project(e1, M1, f1, normalize), _project(e2, M2, f2, normalize)
    t = A1.shape[1]
    mask = _lap_mask(l1, l2, max(l1.max(), l2.max()))
    if fc1 is not None:
        G1, G2 = _orientation_functions(f1, f2, A1, A2, n_orient)
        O1 = orientation_operators(e1, fc1, G1)
        O2 = orientation_operators(e2, fc2, G2)
        norm = np.sqrt(0.5 * (np.sum(O1 ** 2, axis=(1, 2)) + np.sum(O2 ** 2, axis=(1, 2))))
        keep = norm > 0
        O1 = O1[keep] / norm[keep, None, None]
        O2 = O2[keep] / norm[keep, None, None]
        return _solve_full(A1, A2, mask, O1, O2, w_desc / t, w_comm, w_orient / max(O1.shape[0], 1))
    return _solve_rowwise(A1, A2, mask, w_desc / t, w_comm)
