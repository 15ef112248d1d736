"""Functional maps between face meshes: pairwise, groupwise (cycle-consistent), point-to-point.

Implements sections 2, 3, 5 and 6 of *Functional Faces: Groupwise Dense Correspondence
using Functional Maps* (equations 2, 5, 8, 9), with an orientation-preserving term
(Ren, Poulenard, Wonka & Ovsjanikov 2018) so that bilaterally symmetric faces are never
matched left-to-right, and ZoomOut refinement (Melzi et al. 2019).

Everything here takes arrays: Laplace-Beltrami eigenvalues ``evals (k,)``, M-orthonormal
eigenvectors ``evecs (n, k)`` and the mass matrix ``mass (n, n)`` (sparse) of each mesh
(see :mod:`mmbuild.laplacian`), descriptor values ``F (n, t)`` or their spectral
coefficients ``A (k, t)``.

Directions
----------
``C_21`` has shape ``(k2, k1)`` and maps functions on mesh 1 to functions on mesh 2:
if ``a`` holds the coefficients of ``f`` on mesh 1, ``C_21 @ a`` holds those of its image
on mesh 2 (the paper's ``C_{2<-1}``).  ``p2p_21`` has shape ``(n2,)``: ``p2p_21[i]`` is
the vertex of mesh 1 matched to vertex ``i`` of mesh 2.  A point map ``T: 2 -> 1``
transports functions the other way, ``f -> f o T`` (1 to 2), hence
``C_21 = evecs_2.T @ mass_2 @ evecs_1[p2p_21]`` (:func:`fmap_from_p2p`).  Conversely the
delta function at vertex ``x`` of mesh 1 has coefficients ``evecs_1[x]`` (lumped mass),
its image has coefficients ``C_21 @ evecs_1[x]``, and ``p2p_21[y]`` is the vertex ``x``
whose image is nearest to ``evecs_2[y]`` (:func:`p2p_from_fmap`; section 6).

Normalisation of the objectives
-------------------------------
So that the weights are unit-free and do not depend on the number of functions, all
objectives use

* descriptor coefficients of functions scaled to unit L2 norm on their own mesh
  (:func:`descriptor_coefficients`), the function term divided by the number ``t`` of
  functions;
* eigenvalues divided by one common scale, the largest eigenvalue in use over all the
  shapes (so that the commutativity mask lies in ``[0, 1]``; the meshes must share
  units);
* orientation operators divided, per function, by one common Frobenius norm over the
  two meshes, the term divided by the number of orientation functions.

Where this departs from the paper
---------------------------------
* Equation 8 prints the commutativity term as ``Q_j C_ij - C_ij Q_i``; for ``C_ij``
  mapping shape ``j`` to shape ``i`` the operator identity is ``Q_i C_ij = C_ij Q_j``,
  which is what is minimised.
* The unconstrained groupwise objective with ``C_ij = C_i1 C_j1^{-1}`` is not linear in
  the unknowns; :func:`groupwise_maps` solves its latent-space form
  ``||T_i A_i - T_j A_j||`` (equal to equation 2 for orthonormal maps) exactly by
  linear least squares.  The orthonormal variant minimises equation 8 itself.
* Added: the orientation-preserving term in :func:`pairwise_map` (the paper relies on
  landmark and texture functions to tell left from right), and ZoomOut refinement
  (:func:`zoomout`), which measured better than spectral ICP.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from sklearn.neighbors import KDTree
from threadpoolctl import threadpool_limits

from mmbuild.mesh import InputError

__all__ = [
    "descriptor_coefficients",
    "orientation_operators",
    "pairwise_map",
    "fmap_energy",
    "GroupwiseMaps",
    "groupwise_maps",
    "nearest_orthogonal",
    "p2p_from_fmap",
    "mutual_nearest",
    "fmap_from_p2p",
    "Refinement",
    "zoomout",
    "spectral_icp",
    "DistanceTest",
    "fmap_distance_test",
    "fmap_region",
    "CycleCheck",
    "cycle_consistent",
]

log = logging.getLogger(__name__)

#: BLAS threads used inside :func:`pairwise_map` and :func:`groupwise_maps` (many small
#: dense products and ~900-square solves).  On the 2-core development machines, with other
#: work sharing the cores, one thread made :func:`pairwise_map` at 50k vertices about twice
#: as fast as two (0.9-1.7 s against 2.2-3.3 s); ``None`` keeps the process setting.
DEFAULT_BLAS_THREADS = 1


class _NoLimit:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _blas(threads):
    return threadpool_limits(limits=threads) if threads is not None else _NoLimit()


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
        C = _pairwise(l1, e1, M1, f1, fc1, l2, e2, M2, f2, fc2, w_desc, w_comm, w_orient, n_orient,
                      normalize)
    log.debug("pairwise_map: k=(%d,%d), %d functions, orient=%s, %.3f s", k1, k2, f1.shape[1],
              w_orient > 0, time.perf_counter() - t0)
    return C


def _pairwise(l1, e1, M1, f1, fc1, l2, e2, M2, f2, fc2, w_desc, w_comm, w_orient, n_orient,
              normalize):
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


# --------------------------------------------------------------------------- groupwise maps

def nearest_orthogonal(X: np.ndarray) -> np.ndarray:
    """Closest orthogonal matrix in the Frobenius norm (polar factor ``U V^T`` of the SVD).

    Parameters
    ----------
    X : (k, k) or (s, k, k) float64

    Returns
    -------
    Same shape, orthogonal.
    """
    U, _, Vt = np.linalg.svd(np.asarray(X, dtype=np.float64))
    return U @ Vt


@dataclass(frozen=True, eq=False)
class GroupwiseMaps:
    """Cycle-consistent functional maps between ``s`` shapes.

    Every map is built from one latent map per shape (section 3, equations 5 and 8):
    ``T[i]`` takes functions on shape ``i`` to the latent space, which is the basis of
    the reference shape (``T[reference] = I``), and the map from shape ``j`` to shape
    ``i`` is ``C_ij = T_i^{-1} T_j`` (``= T_i^T T_j`` for orthonormal maps), i.e. the
    paper's ``C_ji = C_j1 C_1i = C_j1 C_i1^{-1}`` with ``C_i1 = T_i^{-1}``.  Hence every
    cycle ``C_ij C_jk C_ki`` is the identity by construction.

    Attributes
    ----------
    T : (s, k, k) float64
        Latent maps (shape ``i`` -> reference).
    T_inv : (s, k, k) float64
        Their inverses (reference -> shape ``i``).
    reference : int
    orthonormal : bool
    energy : float
        The groupwise objective of equation 8 (normalised as in the module notes,
        summed over ordered pairs ``i != j``) at the solution.
    history : tuple of float
        Objective per iteration (orthonormal variant: the manifold optimisation, starting
        from its initialisation; unconstrained variant: the single exact solution).
    n_iter : int
    grad_norm : float
        Norm of the Riemannian gradient at the end (0 for the unconstrained variant).
    converged : bool
    """

    T: np.ndarray
    T_inv: np.ndarray
    reference: int
    orthonormal: bool
    energy: float
    history: tuple
    n_iter: int
    grad_norm: float
    converged: bool

    @property
    def n_shapes(self) -> int:
        return int(self.T.shape[0])

    @property
    def k(self) -> int:
        return int(self.T.shape[1])

    def C(self, i: int, j: int) -> np.ndarray:
        """Map from shape ``j`` to shape ``i`` (functions on ``j`` -> functions on ``i``).

        Returns
        -------
        (k, k) float64
        """
        s = self.n_shapes
        for name, v in (("i", i), ("j", j)):
            if not isinstance(v, (int, np.integer)) or not 0 <= v < s:
                raise InputError(name, f"must be a shape index in 0..{s - 1}, got {v!r}")
        if i == j:
            return np.eye(self.k)
        return self.T_inv[i] @ self.T[j]


def _group_data(evals, coefs, k):
    if len(evals) != len(coefs):
        raise InputError("coefs", f"must have one entry per shape: {len(coefs)} vs {len(evals)} evals")
    s = len(evals)
    if s < 2:
        raise InputError("evals", f"groupwise maps need at least 2 shapes, got {s}")
    lam = np.stack([_evals(f"evals[{i}]", w, k) for i, w in enumerate(evals)])
    A = []
    for i, a in enumerate(coefs):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] < k:
            raise InputError(f"coefs[{i}]", f"must have shape (>= {k}, t), got {a.shape}")
        A.append(a[:k])
    t = A[0].shape[1]
    for i, a in enumerate(A):
        if a.shape[1] != t:
            raise InputError(f"coefs[{i}]", f"has {a.shape[1]} functions but coefs[0] has {t}")
        if not np.isfinite(a).all():
            raise InputError(f"coefs[{i}]", "contains NaN/inf")
    A = np.stack(A)                                                 # (s, k, t)
    scale = lam.max()
    if scale <= 0:
        raise InputError("evals", "all eigenvalues in use are zero")
    lam = lam / scale
    S = np.einsum("iat,jbt->ijab", A, A, optimize=True) / t         # S[i, j] = A_i A_j^T / t
    return s, lam, A, S


class _GroupObjective:
    """Equation 8 over ordered pairs i != j, C_ij = T_i^T T_j (orthonormal) or T_i^{-1} T_j.

    All ``s x s`` pairs are evaluated as one batch; the diagonal ``i == j`` carries zero
    weight.
    """

    def __init__(self, lam, S, alpha):
        self.s, self.k = lam.shape
        self.alpha = alpha
        off = ~np.eye(self.s, dtype=bool)
        self.off = off[:, :, None, None].astype(np.float64)
        diag = np.arange(self.s)
        self.Sjj = np.broadcast_to(S[diag, diag][None], S.shape)    # [i, j] -> A_j A_j^T / t
        self.Sij = S                                                # [i, j] -> A_i A_j^T / t
        self.trSii = np.einsum("iaa->i", S[diag, diag])
        # D2[i, j, r, c] = (l_i,r - l_j,c)^2, zero on the diagonal pairs
        self.D2 = (lam[:, None, :, None] - lam[None, :, None, :]) ** 2 * self.off

    @staticmethod
    def _t(X):
        return np.swapaxes(X, -1, -2)

    def pair_maps(self, T, T_inv=None):
        Ti = self._t(T) if T_inv is None else T_inv
        return Ti[:, None] @ T[None, :]                             # (s, s, k, k): C[i, j]

    def _terms(self, C):
        CS = C @ self.Sjj
        desc = (np.einsum("ijab,ijab->ij", CS, C) - 2 * np.einsum("ijab,ijab->ij", C, self.Sij)
                + self.trSii[:, None])
        comm = np.einsum("ijab,ijab->ij", self.D2, C * C)
        off = self.off[:, :, 0, 0]
        return float(((desc + self.alpha * comm) * off).sum()), CS

    def energy(self, T, T_inv=None):
        return self._terms(self.pair_maps(T, T_inv))[0]



class _OrthoObjective:
    """Equation 8 restricted to orthonormal latent maps, in O(s k^2 (k + t)) per evaluation.

    With ``C_ij = T_i^T T_j`` and every ``T_i`` orthogonal,
    ``||C_ij A_j - A_i||^2 = ||T_j A_j - T_i A_i||^2`` and
    ``||L_i C_ij - C_ij L_j||^2 = ||L_i||^2 + ||L_j||^2 - 2 <T_i L_i T_i^T, T_j L_j T_j^T>``, so
    the sum over ordered pairs ``i != j`` is::

        E = 2 s (sum ||A_i||^2 / t + alpha sum ||L_i||^2) - 2 ||B||^2 / t - 2 alpha ||W||^2,
        B = sum_i T_i A_i,   W = sum_i T_i L_i T_i^T.

    The right-hand side is the smooth extension whose Euclidean gradient and Hessian are
    used on the manifold (Riemannian quantities do not depend on the extension).
    """

    def __init__(self, lam, A, alpha):
        self.s, self.k = lam.shape
        self.t = A.shape[2]
        self.alpha = alpha
        self.lam = lam                                              # (s, k) (normalised)
        self.A_flat = A.reshape(self.s * self.k, self.t)            # rows: (shape i, coefficient a)
        self.const = 2 * self.s * (float(np.sum(A * A)) / self.t + alpha * float(np.sum(lam * lam)))

    def _BW(self, T):
        B = np.swapaxes(T, 0, 1).reshape(self.k, -1) @ self.A_flat       # sum_i T_i A_i: (k, t)
        TL = T * self.lam[:, None, :]                                   # T_i L_i
        W = (TL @ np.swapaxes(T, 1, 2)).sum(axis=0)                     # sum_i T_i L_i T_i^T
        return B, W, TL

    def _BAt(self, B):
        """(B A_i^T)_i as an (s, k, k) array."""
        return np.swapaxes((B @ self.A_flat.T).reshape(self.k, self.s, self.k), 0, 1)

    def energy(self, T):
        B, W, _ = self._BW(T)
        return self.const - 2 * float(np.sum(B * B)) / self.t - 2 * self.alpha * float(np.sum(W * W))

    def energy_grad(self, T):
        B, W, TL = self._BW(T)
        e = self.const - 2 * float(np.sum(B * B)) / self.t - 2 * self.alpha * float(np.sum(W * W))
        return e, -(4 / self.t) * self._BAt(B) - 8 * self.alpha * (W[None] @ TL)

    def hess_setup(self, T):
        return self._BW(T)

    def hess_vec(self, T, V, ctx=None):
        B, W, TL = self.hess_setup(T) if ctx is None else ctx
        dB = np.swapaxes(V, 0, 1).reshape(self.k, -1) @ self.A_flat
        VL = V * self.lam[:, None, :]
        VLT = VL @ np.swapaxes(T, 1, 2)
        dW = (VLT + np.swapaxes(VLT, 1, 2)).sum(axis=0)
        return -(4 / self.t) * self._BAt(dB) - 8 * self.alpha * (dW[None] @ TL + W[None] @ VL)


def _solve_latent(lam, S, alpha, ref, prior=0.0, R=None):
    """Exact linear least squares for the latent maps (T_ref = I), one SPD system per row.

    E_lin = sum_{i != j} ||T_i A_i - T_j A_j||^2 / t + alpha (s - 1) sum_j ||L_ref T_j - T_j L_j||^2
            + prior (s - 1) sum_j ||T_j - R_j||^2
    """
    s, k = lam.shape
    U = [i for i in range(s) if i != ref]
    nu = len(U)
    base = np.zeros((nu * k, nu * k))
    for a, i in enumerate(U):
        for b, j in enumerate(U):
            blk = 4 * (s - 1) * S[i, i] if a == b else -4 * S[i, j]
            base[a * k:(a + 1) * k, b * k:(b + 1) * k] = blk
    tiny = 1e-12 * max(np.trace(base) / base.shape[0], 1e-300)
    base[np.diag_indices_from(base)] += 2 * prior * (s - 1) + tiny
    T = np.empty((s, k, k))
    T[ref] = np.eye(k)
    for r in range(k):
        H = base.copy()
        H[np.diag_indices_from(H)] += np.concatenate([2 * alpha * (s - 1) * (lam[ref, r] - lam[i]) ** 2
                                                      for i in U])
        rhs = np.concatenate([4 * S[i, ref][:, r] for i in U])
        if prior > 0:
            rhs += 2 * prior * (s - 1) * np.concatenate([R[i][r] for i in U])
        x = scipy.linalg.solve(H, rhs, assume_a="pos")
        for a, i in enumerate(U):
            T[i, r] = x[a * k:(a + 1) * k]
    return T


def _solve_unconstrained(lam, S, alpha, ref, prior):
    T = _solve_latent(lam, S, alpha, ref)
    if prior > 0:
        T = _solve_latent(lam, S, alpha, ref, prior, nearest_orthogonal(T))
    return T


def _regauge(T, ref):
    """Same maps C_ij = T_i^T T_j expressed with T[ref] = I (orthonormal T)."""
    return np.transpose(T[ref])[None] @ T


class _Orthogonal:
    """Product of orthogonal groups O(k)^s embedded in R^(s k k), one factor held fixed."""

    def __init__(self, s, k, fixed):
        self.free = np.array([i for i in range(s) if i != fixed], dtype=np.int64)
        self.fixed = fixed
        self.dim = (s - 1) * k * (k - 1) // 2

    def proj(self, X, Z):
        """Tangent projection Z - X sym(X^T Z); zero on the fixed factor."""
        XtZ = np.transpose(X, (0, 2, 1)) @ Z
        out = Z - X @ (0.5 * (XtZ + np.transpose(XtZ, (0, 2, 1))))
        out[self.fixed] = 0.0
        return out

    def retract(self, X, V):
        """Polar retraction: the orthogonal factor of X + V."""
        out = X.copy()
        out[self.free] = nearest_orthogonal(X[self.free] + V[self.free])
        return out

    def rhess(self, obj, X, ctx, V):
        """Riemannian Hessian: P_X(ehess[V] - V sym(X^T egrad)); ctx from rhess_setup."""
        G, sym = ctx
        return self.proj(X, obj.hess_vec(X, V, G) - V @ sym)

    def rhess_setup(self, obj, X, egrad):
        XtG = np.transpose(X, (0, 2, 1)) @ egrad
        return obj.hess_setup(X), 0.5 * (XtG + np.transpose(XtG, (0, 2, 1)))


def _inner(a, b):
    return float(np.vdot(a, b))


def _rtr(obj, T0, ref, *, max_iter, gtol, ftol):
    """Riemannian trust region with truncated CG (Absil, Baker & Gallivan 2007), as Manopt's trustregions."""
    s, k = T0.shape[:2]
    man = _Orthogonal(s, k, ref)
    X = T0.copy()
    f, eg = obj.energy_grad(X)
    g = man.proj(X, eg)
    gnorm = g0 = np.sqrt(_inner(g, g))
    delta_bar = np.pi * np.sqrt((s - 1) * k)
    delta = delta_bar / 8
    history = [f]
    it = 0
    converged = gnorm <= gtol * max(g0, 1e-300) or gnorm == 0
    small = 0
    while not converged and it < max_iter:
        it += 1
        # truncated CG (Steihaug-Toint) on the model m(eta) = f + <g, eta> + <eta, H eta> / 2
        eta = np.zeros_like(X)
        Heta = np.zeros_like(X)
        r = g.copy()
        z = r
        d = -z
        rr = r0 = _inner(r, r)
        ee = ed = 0.0
        dd = rr
        tol_r = np.sqrt(r0) * min(np.sqrt(r0), 0.1)
        ctx = man.rhess_setup(obj, X, eg)
        for _ in range(man.dim):
            Hd = man.rhess(obj, X, ctx, d)
            dHd = _inner(d, Hd)
            alpha = rr / dHd if dHd > 0 else np.inf
            ee_new = ee + 2 * alpha * ed + alpha * alpha * dd
            if dHd <= 0 or ee_new >= delta * delta:
                # step to the trust-region boundary along d
                tau = (-ed + np.sqrt(max(ed * ed + dd * (delta * delta - ee), 0.0))) / dd
                eta = eta + tau * d
                Heta = Heta + tau * Hd
                break
            eta = eta + alpha * d
            Heta = Heta + alpha * Hd
            ee = ee_new
            r = r + alpha * Hd
            rr_new = _inner(r, r)
            if np.sqrt(rr_new) <= tol_r:
                break
            beta = rr_new / rr
            rr = rr_new
            ed = beta * (ed + alpha * dd)
            dd = rr + beta * beta * dd
            d = -r + beta * d
        model_dec = -(_inner(g, eta) + 0.5 * _inner(eta, Heta))
        if model_dec <= ftol * abs(f):                              # nothing left to gain
            it -= 1
            converged = True
            break
        Xn = man.retract(X, eta)
        fn = obj.energy(Xn)
        rho = (f - fn) / model_dec if model_dec > 0 else -np.inf
        eta_norm = np.sqrt(_inner(eta, eta))
        if rho < 0.25:
            delta = delta / 4
        elif rho > 0.75 and eta_norm >= 0.99 * delta:
            delta = min(2 * delta, delta_bar)
        if rho > 0.1 and fn <= f:
            rel = (f - fn) / max(abs(f), 1e-300)
            X = Xn
            f, eg = obj.energy_grad(X)
            g = man.proj(X, eg)
            gnorm = np.sqrt(_inner(g, g))
            small = small + 1 if rel < ftol else 0
        history.append(f)
        converged = gnorm <= gtol * max(g0, 1e-300) or small >= 3
        if delta < 1e-12 * delta_bar:
            break
    return X, history, it, float(gnorm), bool(converged)


def groupwise_maps(evals: Sequence[np.ndarray], coefs: Sequence[np.ndarray], *, k: int = 30,
                   orthonormal: bool = False, alpha: float = 1.0, reference: int = 0,
                   init: str = "unconstrained", prior: float = 1e-2, max_iter: int = 200,
                   gtol: float = 1e-4, ftol: float = 1e-10, maps_prior=None, maps_weight: float = 0.1,
                   blas_threads: int | None = DEFAULT_BLAS_THREADS) -> GroupwiseMaps:
    """Cycle-consistent functional maps between all shapes of a collection (section 3).

    The unknowns are one latent map per shape, ``T_i`` (shape ``i`` -> reference), with
    ``T_reference = I``; every pairwise map is ``C_ij = T_i^{-1} T_j`` (equation 5), so
    inversion (3) and transitivity (4) hold exactly and every cycle is the identity.

    *Unconstrained* (``orthonormal=False``): the function-preservation term of equation
    2 for the pair ``(i, j)`` is written in the latent space, ``||T_i A_i - T_j A_j||``
    (the residual of ``C_ij A_j - A_i`` multiplied by ``T_i``: identical to it whenever
    ``T_i`` is orthogonal), and commutativity with the reference spectrum,
    ``||L_ref T_j - T_j L_j||``, summed over ordered pairs.  The objective is then
    quadratic in the ``T_i``: it is minimised exactly by linear least squares,
    separately for each row of the ``T_i`` (one ``((s-1) k)``-square SPD system per
    row, as the Laplacian term is diagonal), then once more with a pull (``prior``)
    towards the orthogonal factors of that solution, which keeps the ``T_i`` well
    conditioned where the descriptors say nothing.

    *Orthonormal* (``orthonormal=True``, section 3.2): minimises equation 8 exactly,
    ``sum_{i != j} ||C_ij A_j - A_i||^2 / t + alpha ||L_i C_ij - C_ij L_j||^2`` with
    ``C_ij = T_i^T T_j`` over the product of ``s - 1`` orthogonal groups by a Riemannian
    trust-region method (truncated conjugate gradients on the exact Riemannian Hessian,
    polar retraction: what Manopt's ``trustregions``, used in section 3.3, does).  The
    paper prints the commutativity term as ``Q_j C_ij - C_ij Q_i``; for a map from ``j``
    to ``i`` commutativity reads ``Q_i C_ij = C_ij Q_j``, which is used here.  On
    orthogonal maps the objective reduces to ``const - 2 ||sum_i T_i A_i||^2 / t
    - 2 alpha ||sum_i T_i L_i T_i^T||^2``, so each evaluation costs ``O(s k^2 (k + t))``
    instead of ``O(s^2 k^3)``.  Initialisation (section 3.3):

    * ``"unconstrained"``: the unconstrained solution, each ``T_i`` replaced by its
      nearest orthogonal matrix;
    * ``"identity"``: all ``T_i = I``;
    * ``"all_references"``: the unconstrained solution with every shape in turn as the
      reference, each refined; the lowest objective is kept (``s`` times the cost).

    Parameters
    ----------
    evals : sequence of s arrays, each (>= k,) float64
        Laplace-Beltrami eigenvalues of each shape (same units for all shapes).
    coefs : sequence of s arrays, each (>= k, t) float64
        Coefficients of the same ``t`` descriptor functions on every shape, normalised
        (:func:`descriptor_coefficients` with ``normalize=True``).
    k : int
        Size of every map (the paper uses 30).
    orthonormal : bool
    alpha : float
        Weight of commutativity against function preservation (the paper's 1).
    reference : int
        Shape whose basis is the latent space (the orthonormal objective does not
        depend on it; the unconstrained one does only through ``L_ref``).
    init : {"unconstrained", "identity", "all_references"}
        Orthonormal variant only.
    prior : float
        Unconstrained variant (and its use as initialisation): weight of a second,
        regularised solve that adds ``prior (s - 1) sum_j ||T_j - R_j||^2``, ``R_j`` the
        nearest orthogonal matrix to the first (unregularised) solution; still exact
        linear least squares.  Directions of the basis that no descriptor excites leave
        the plain solution near-singular, and its inverses (the maps *from* the
        reference) poor: on five synthetic faces the plain solution gave 4.7 mm mean
        point-map error (30 mm worst pair), ``prior = 1e-2`` 1.6 mm (2.7 mm worst), the
        orthonormal variant 1.5 mm (2.1 mm).  ``0`` solves the plain problem.
    max_iter : int
        Iteration limit of the manifold optimisation (outer trust-region steps).
    gtol : float
        Stop when the Riemannian gradient norm falls below ``gtol`` times its initial
        value (on the test faces, iterating on from 1e-4 changed the objective by less
        than 1e-9 relative, at several times the cost: the Hessian is very
        ill-conditioned in directions no descriptor excites).
    ftol : float
        ... or when the relative decrease of the objective stays below ``ftol`` for 3
        accepted steps.
    maps_prior : (s, k, k) float64, optional
        Maps each latent map should stay near, ``maps_prior[j]`` ~ ``C_ref,j`` (functions
        on ``j`` -> functions on the reference; ``maps_prior[reference]`` is ignored), e.g.
        orientation-aware pairwise maps (:func:`pairwise_map`): the groupwise objective
        has no orientation term, and on bilaterally symmetric faces its exact minimiser
        can mix left and right. Replaces the orthogonal pull of ``prior`` with
        ``maps_weight (s - 1) sum_j ||T_j - maps_prior[j]||^2``; the orthonormal variant
        starts from the nearest orthogonal matrices of that solution.
    maps_weight : float
        Weight of ``maps_prior``.
    blas_threads : int or None
        BLAS threads while solving (see :data:`DEFAULT_BLAS_THREADS`).

    Returns
    -------
    GroupwiseMaps
        ``.C(i, j)`` maps functions on shape ``j`` to functions on shape ``i``.
    """
    k = _check_k(k)
    s, lam, A, S = _group_data(evals, coefs, k)
    alpha = _weight("alpha", alpha)
    if not isinstance(reference, (int, np.integer)) or not 0 <= reference < s:
        raise InputError("reference", f"must be a shape index in 0..{s - 1}, got {reference!r}")
    if init not in ("unconstrained", "identity", "all_references"):
        raise InputError("init", f'must be "unconstrained", "identity" or "all_references", got {init!r}')
    prior = _weight("prior", prior)
    R = None
    if maps_prior is not None:
        R = np.asarray(maps_prior, dtype=np.float64)
        if R.shape[0] != s or R.ndim != 3 or R.shape[1] < k or R.shape[2] < k:
            raise InputError("maps_prior", f"must have shape ({s}, >= {k}, >= {k}), got {R.shape}")
        R = R[:, :k, :k]
        maps_weight = _weight("maps_weight", maps_weight)
    t0 = time.perf_counter()
    with _blas(blas_threads):
        out = _groupwise(lam, A, S, alpha, reference, orthonormal, init, prior, max_iter, gtol, ftol,
                         R, maps_weight)
    log.debug("groupwise_maps: %d shapes, k=%d, %s, %d iterations, %.3f s", s, k,
              "orthonormal" if orthonormal else "unconstrained", out.n_iter, time.perf_counter() - t0)
    return out


def _groupwise(lam, A, S, alpha, reference, orthonormal, init, prior, max_iter, gtol, ftol, R=None, w_R=0.0):
    s, k = lam.shape
    obj = _GroupObjective(lam, S, alpha)
    if R is not None:
        R = R.copy()
        R[reference] = np.eye(k)

    def unconstrained(ref):
        if R is None:
            return _solve_unconstrained(lam, S, alpha, ref, prior)
        # the prior in the gauge of reference ``ref``: C_ref,j = C_ref,0 C_0,j
        return _solve_latent(lam, S, alpha, ref, w_R, np.linalg.inv(R[ref])[None] @ R)

    if not orthonormal:
        T = unconstrained(reference)
        T_inv = np.linalg.inv(T)
        e = obj.energy(T, T_inv)
        return GroupwiseMaps(T, T_inv, int(reference), False, e, (e,), 0, 0.0, True)
    fast = _OrthoObjective(lam, A, alpha)
    refs = range(s) if init == "all_references" else [reference]
    best = None
    for r in refs:
        if init == "identity":
            T0 = np.broadcast_to(np.eye(k), (s, k, k)).copy()
        else:
            T0 = nearest_orthogonal(unconstrained(r))
        T0 = _regauge(T0, reference)
        T, hist, it, gn, conv = _rtr(fast, T0, reference, max_iter=max_iter, gtol=gtol, ftol=ftol)
        log.debug("groupwise_maps: init ref %d: %.6g -> %.6g in %d iterations", r, hist[0], hist[-1], it)
        if best is None or hist[-1] < best[1][-1]:
            best = (T, hist, it, gn, conv)
    T, hist, it, gn, conv = best
    T = _regauge(nearest_orthogonal(T), reference)
    T[reference] = np.eye(k)
    return GroupwiseMaps(T, np.transpose(T, (0, 2, 1)).copy(), int(reference), True, obj.energy(T),
                         tuple(hist), it, gn, conv)


# --------------------------------------------------------------------------- point-to-point

#: Below this many (point, query) pairs nearest neighbours are found by brute force
#: (blocked matrix products): at 2k x 3k vertices in 30-60 dimensions that took 0.03-0.05 s
#: against 0.03-0.17 s for sklearn's KD-tree, whose pruning weakens with the dimension;
#: at 10k x 12k the KD-tree was already 3x faster, and at 50k x 50k ~0.9 s (30-D). But on the
#: ~8k-vertex decimated ICT-FaceKit copies that :mod:`mmbuild.correspond` now maps, ZoomOut's
#: 30-60-D queries took 3.6 s each in the KD-tree against 0.7 s by brute force (one BLAS
#: thread), so brute force is used up to 1.2e8 pairs (11k x 11k).
_BRUTE_PAIRS = 1.2e8

#: Above this many (point, query) pairs, and when both meshes' faces are given, nearest
#: neighbours are found by the mesh-guided search (:func:`_graph_nn`).  On two 50k-vertex
#: synthetic face scans in 30-D the KD-tree took 3.7-4.8 s (scipy's cKDTree 3.5-12 s,
#: blocked float32 brute force 14 s) and the guided search 0.9 s, 99.3 % of the matches
#: identical and the others 0.015 mm away on average.
_GRAPH_PAIRS = 4e8

#: One exactly matched query vertex per this many, seeding the guided search.
_GRAPH_STEP = 16


def _nn(points, queries):
    """Index of (and distance to) the nearest row of ``points`` for each row of ``queries``."""
    if points.shape[0] * queries.shape[0] <= _BRUTE_PAIRS:
        pn = np.einsum("ij,ij->i", points, points)
        idx = np.empty(queries.shape[0], dtype=np.int64)
        d2 = np.empty(queries.shape[0])
        step = max(1, int(4e6 // max(points.shape[0], 1)))
        for a in range(0, queries.shape[0], step):
            q = queries[a:a + step]
            d = pn[None, :] - 2.0 * (q @ points.T)
            i = np.argmin(d, axis=1)
            idx[a:a + step] = i
            d2[a:a + step] = d[np.arange(i.size), i] + np.einsum("ij,ij->i", q, q)
        return idx, np.sqrt(np.maximum(d2, 0.0))
    tree = KDTree(points)
    dist, idx = tree.query(queries, k=1)
    return idx[:, 0].astype(np.int64), dist[:, 0]


def _adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return ((A + A.T) > 0).astype(np.float64).tocsr()


def _neighbour_table(A: sp.csr_matrix, max_degree: int = 32) -> np.ndarray:
    """(n, d) vertex neighbours, rows padded with the vertex itself; d = the largest degree,
    at most ``max_degree`` (a fan vertex of a filled hole keeps only its first neighbours,
    so the table cannot grow to n x n)."""
    n = A.shape[0]
    deg = np.diff(A.indptr)
    width = int(min(max(int(deg.max(initial=0)), 1), max_degree))
    table = np.repeat(np.arange(n, dtype=np.int64)[:, None], width, axis=1)
    rows = np.repeat(np.arange(n), deg)
    pos = np.arange(A.nnz) - np.repeat(A.indptr[:-1], deg)
    keep = pos < width
    table[rows[keep], pos[keep]] = A.indices[keep]
    return table


def _descend(points, queries, table, start, block=8192):
    """Greedy descent on the point mesh: from ``start``, move each query's match to the
    neighbouring vertex nearest the query until no neighbour is nearer."""
    cur = start.copy()
    diff = queries - points[cur]
    d = np.einsum("ij,ij->i", diff, diff)
    active = np.arange(queries.shape[0])
    while active.size:
        moved = []
        for a in range(0, active.size, block):
            q = active[a:a + block]
            cand = table[cur[q]]
            diff = queries[q, None, :] - points[cand]
            dc = np.einsum("ijk,ijk->ij", diff, diff)
            b = dc.argmin(axis=1)
            db = dc[np.arange(q.size), b]
            better = db < d[q]
            cur[q[better]] = cand[better, b[better]]
            d[q[better]] = db[better]
            moved.append(q[better])
        active = np.concatenate(moved)
    return cur, d


class _Guide:
    """What the mesh-guided search needs of one mesh, built on first use and reused by every
    point map between the same meshes (ZoomOut and spectral ICP iterate many)."""

    def __init__(self, faces: np.ndarray, n: int):
        self.faces, self.n = faces, n

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        return _adjacency(self.faces, self.n)

    @cached_property
    def table(self) -> np.ndarray:
        return _neighbour_table(self.adjacency)

    @cached_property
    def seeding(self):
        """``(seeds, seed_of)``: every ``_GRAPH_STEP``-th vertex, and for each vertex the
        position in ``seeds`` of its graph-nearest seed (-1: a piece without one)."""
        from scipy.sparse.csgraph import dijkstra

        seeds = np.arange(0, self.n, _GRAPH_STEP)
        _, _, source = dijkstra(self.adjacency, indices=seeds, min_only=True, return_predecessors=True,
                                unweighted=True)
        where = np.full(self.n, -1, dtype=np.int64)
        where[seeds] = np.arange(seeds.size)
        return seeds, np.where(source >= 0, where[np.maximum(source, 0)], -1)


def _graph_nn(points, queries, guide_points: _Guide, guide_queries: _Guide):
    """Nearest rows of ``points`` for the rows of ``queries``, guided by the two meshes.

    Both point sets are vertex embeddings of meshes whose point map is continuous, so a
    query's match is found by greedy descent on the point mesh from the match of a
    nearby query (PatchMatch-like): every ``_GRAPH_STEP``-th query is matched exactly
    (KD-tree), each other query starts from the match of the graph-nearest exact one,
    descends, then tries its mesh neighbours' matches and descends again.  Approximate:
    a query whose nearest point lies in another basin of the embedding distance keeps a
    local minimum (0.7 % of the queries on 50k-vertex face scans, 0.015 mm mean shift).
    """
    n_q = queries.shape[0]
    points = np.ascontiguousarray(points)
    queries = np.ascontiguousarray(queries)
    seeds, seed_of = guide_queries.seeding
    seed_match, _ = _nn(points, queries[seeds])
    unreached = seed_of < 0  # a piece of the query mesh without a seed: match it exactly
    start = np.zeros(n_q, dtype=np.int64)
    start[~unreached] = seed_match[seed_of[~unreached]]
    if unreached.any():
        start[unreached] = _nn(points, queries[unreached])[0]
    cur, d = _descend(points, queries, guide_points.table, start)
    # one propagation sweep: a neighbour's match may sit in a better basin
    cand = cur[guide_queries.table]
    diff = queries[:, None, :] - points[cand]
    dc = np.einsum("ijk,ijk->ij", diff, diff)
    b = dc.argmin(axis=1)
    better = dc[np.arange(n_q), b] < d
    cur = np.where(better, cand[np.arange(n_q), b], cur)
    cur, d = _descend(points, queries, guide_points.table, cur)
    return cur, np.sqrt(d)


def _nearest(points, queries, guide_points=None, guide_queries=None):
    if (guide_points is not None and guide_queries is not None
            and points.shape[0] * queries.shape[0] > _GRAPH_PAIRS):
        return _graph_nn(points, queries, guide_points, guide_queries)
    return _nn(points, queries)


def _p2p(C, e1, e2, mutual=False, adjoint=False, guides=(None, None)):
    emb1, emb2 = (e1[:, :C.shape[1]], e2[:, :C.shape[0]] @ C) if adjoint else \
        (e1[:, :C.shape[1]] @ C.T, e2[:, :C.shape[0]])
    p2p_21, _ = _nearest(emb1, emb2, guides[0], guides[1])
    if mutual:
        p2p_12, _ = _nearest(emb2, emb1, guides[1], guides[0])
        p2p_21 = np.where(p2p_12[p2p_21] == np.arange(p2p_21.size), p2p_21, -1)
    return p2p_21


def _guides(faces_1, faces_2, n1, n2):
    """The two meshes' :class:`_Guide` (``(None, None)`` without faces)."""
    if (faces_1 is None) != (faces_2 is None):
        raise InputError("faces_1" if faces_1 is None else "faces_2",
                         "must be given together with the other mesh's faces (or neither)")
    if faces_1 is None:
        return None, None
    return _Guide(_faces("faces_1", faces_1, n1), n1), _Guide(_faces("faces_2", faces_2, n2), n2)


def p2p_from_fmap(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, *,
                  mutual: bool = False, adjoint: bool = False, faces_1: np.ndarray | None = None,
                  faces_2: np.ndarray | None = None,
                  blas_threads: int | None = DEFAULT_BLAS_THREADS) -> np.ndarray:
    """Point-to-point map from a functional map by nearest neighbours (section 6).

    ``p2p_21[y]`` is the vertex ``x`` of mesh 1 whose transported delta function
    ``C_21 @ evecs_1[x]`` is nearest to ``evecs_2[y]``: rows of ``evecs_1 @ C_21.T``
    against rows of ``evecs_2`` in ``k2`` dimensions (exact nearest neighbours: blocked
    brute force on small meshes, sklearn's KD-tree on large ones).  With
    ``adjoint=True`` rows of ``evecs_1`` are matched against rows of
    ``evecs_2 @ C_21`` instead (Ezuz & Ben-Chen 2017: the pull-back of a point map
    satisfies ``evecs_1[p2p_21] ~ evecs_2 @ C_21``); both agree for orthogonal maps.

    With both meshes' faces on large meshes (over 4e8 vertex pairs, e.g. 20k x 20k), the
    search is guided by the meshes instead: a point map between two surfaces is
    continuous, so every 16th vertex is matched exactly and the others by greedy descent
    on mesh 1 from a nearby vertex's match, then one sweep over the mesh neighbours'
    matches.  On two 50k-vertex face scans (30-D) it took 0.9 s against 3.7-4.8 s for the
    KD-tree; 99.3 % of the matches were identical, the rest 0.015 mm off on average.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    mutual : bool
        Set to ``-1`` the vertices of mesh 2 whose match is not a mutual nearest
        neighbour (see :func:`mutual_nearest`).
    adjoint : bool
    faces_1 : (m1, 3) int64, optional
    faces_2 : (m2, 3) int64, optional
        The meshes' triangles, for the mesh-guided search on large meshes (give both).
    blas_threads : int or None
        BLAS threads (see :data:`DEFAULT_BLAS_THREADS`).

    Returns
    -------
    p2p_21 : (n2,) int64
        ``p2p_21[i]`` = vertex of mesh 1 matched to vertex ``i`` of mesh 2 (``-1``:
        not mutual, only with ``mutual=True``).
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    guides = _guides(faces_1, faces_2, e1.shape[0], e2.shape[0])
    with _blas(blas_threads):
        return _p2p(C, e1, e2, mutual, adjoint, guides)


def mutual_nearest(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, *,
                   adjoint: bool = False, faces_1: np.ndarray | None = None, faces_2: np.ndarray | None = None,
                   blas_threads: int | None = DEFAULT_BLAS_THREADS):
    """Mutually nearest vertex pairs in the spectral embedding (the reliable matches).

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    adjoint : bool
        See :func:`p2p_from_fmap`.
    faces_1, faces_2 : (m, 3) int64, optional
        See :func:`p2p_from_fmap` (mesh-guided search on large meshes).
    blas_threads : int or None

    Returns
    -------
    idx_1 : (p,) int64
    idx_2 : (p,) int64
        ``idx_1[i]`` on mesh 1 and ``idx_2[i]`` on mesh 2 are each other's nearest
        neighbour; sorted by ``idx_2``.
    """
    p = p2p_from_fmap(C_21, evecs_1, evecs_2, mutual=True, adjoint=adjoint, faces_1=faces_1, faces_2=faces_2,
                      blas_threads=blas_threads)
    idx_2 = np.flatnonzero(p >= 0).astype(np.int64)
    return p[idx_2], idx_2


def fmap_from_p2p(p2p_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, mass_2, *,
                  k: int | tuple[int, int] | None = None) -> np.ndarray:
    """Functional map induced by a point map (the pull-back ``f -> f o T``).

    ``C_21 = evecs_2.T @ mass_2 @ evecs_1[p2p_21]``: the image of the function with
    coefficients ``a`` on mesh 1 is ``(evecs_1 @ a)[p2p_21]`` on mesh 2, projected.

    Parameters
    ----------
    p2p_21 : (n2,) int64
        ``p2p_21[i]`` = vertex of mesh 1 matched to vertex ``i`` of mesh 2.
    evecs_1 : (n1, K1) float64
    evecs_2 : (n2, K2) float64
        M-orthonormal with respect to ``mass_2``.
    mass_2 : (n2, n2) sparse matrix or (n2,) diagonal
    k : int or (k1, k2), optional
        Size of the map (default all columns).

    Returns
    -------
    C_21 : (k2, k1) float64
    """
    if k is None:
        k1 = k2 = None
    else:
        k1, k2 = (k, k) if np.isscalar(k) else tuple(k)
    e1, e2 = _evecs("evecs_1", evecs_1, k1), _evecs("evecs_2", evecs_2, k2)
    p = _indices("p2p_21", p2p_21, e1.shape[0])
    if p.shape[0] != e2.shape[0]:
        raise InputError("p2p_21", f"must have one entry per vertex of mesh 2 ({e2.shape[0]}), "
                                   f"got {p.shape[0]}")
    M2 = _mass("mass_2", mass_2, e2.shape[0])
    return e2.T @ _mass_times(M2, e1[p])


@dataclass(frozen=True, eq=False)
class Refinement:
    """Result of :func:`zoomout` or :func:`spectral_icp`.

    Attributes
    ----------
    C_21 : (k2, k1) float64
        Refined functional map (ZoomOut: of the final size).
    p2p_21 : (n2,) int64
        Dense point map from the refined functional map.
    n_iter : int
    """

    C_21: np.ndarray
    p2p_21: np.ndarray
    n_iter: int


def zoomout(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, mass_2, *,
            k_final: int | None = None, step: int = 1, n_samples: int | None = None,
            seed: int = 0, faces_1: np.ndarray | None = None, faces_2: np.ndarray | None = None,
            blas_threads: int | None = DEFAULT_BLAS_THREADS) -> Refinement:
    """ZoomOut refinement (Melzi et al. 2019): alternate point and functional maps, growing k.

    From ``C_21`` of size ``k``: the point map (:func:`p2p_from_fmap`), then the
    functional map of size ``k + step`` it induces (:func:`fmap_from_p2p`), until
    ``k_final``; then the dense point map of the final map.  On the synthetic faces of
    the tests it improved every initial map (3.1 -> 1.4 mm mean error on two different
    faces) and did as well as or better than :func:`spectral_icp`: use it as the
    refinement.

    Parameters
    ----------
    C_21 : (k2, k1) float64
        Initial map.
    evecs_1 : (n1, >= k_final) float64
    evecs_2 : (n2, >= k_final) float64
    mass_2 : (n2, n2) sparse matrix or (n2,) diagonal
    k_final : int, optional
        Final size (default: the number of eigenvectors available on both meshes).
    step : int
        Growth per iteration (1 in the paper; larger steps cost fewer iterations).
    n_samples : int, optional
        Run the iterations on a random subset of this many vertices of each mesh (the
        map then fitted by mass-weighted least squares on the subset of mesh 2); the
        final point map is dense.  ``None`` uses every vertex.
    seed : int
        Seed of the vertex subsets.
    faces_1, faces_2 : (m, 3) int64, optional
        The meshes' triangles: dense point maps on large meshes by the mesh-guided
        search (see :func:`p2p_from_fmap`).
    blas_threads : int or None

    Returns
    -------
    Refinement
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1), _evecs("evecs_2", evecs_2)
    guides = _guides(faces_1, faces_2, e1.shape[0], e2.shape[0])
    if k_final is None:
        k_final = min(e1.shape[1], e2.shape[1])
    k_final = _check_k(k_final)
    if k_final > min(e1.shape[1], e2.shape[1]):
        raise InputError("k_final", f"is {k_final} but only {e1.shape[1]} / {e2.shape[1]} eigenvectors "
                                    "are given")
    if k_final < max(C.shape):
        raise InputError("k_final", f"must be at least the size of C_21 {C.shape}, got {k_final}")
    step = _check_k(step)
    M2 = _mass("mass_2", mass_2, e2.shape[0])
    sub = None
    if n_samples is not None and n_samples < min(e1.shape[0], e2.shape[0]):
        rng = np.random.default_rng(seed)
        s1 = np.sort(rng.choice(e1.shape[0], int(n_samples), replace=False))
        s2 = np.sort(rng.choice(e2.shape[0], int(n_samples), replace=False))
        m2 = np.asarray(M2.diagonal() if sp.issparse(M2) else np.diag(M2))[s2]
        sub = (e1[s1], e2[s2], np.sqrt(m2)[:, None])
    it = 0
    with _blas(blas_threads):
        while True:
            kn2, kn1 = min(C.shape[0] + step, k_final), min(C.shape[1] + step, k_final)
            if sub is None:
                p = _p2p(C, e1, e2, guides=guides)
                C = e2[:, :kn2].T @ _mass_times(M2, e1[p, :kn1])
            else:
                sub1, sub2, w = sub
                p = _p2p(C, sub1, sub2)
                # the fit fmap_from_p2p makes, on the subset: min sum_y m_y ||sub2_y C - sub1_p(y)||^2
                C = np.linalg.lstsq(w * sub2[:, :kn2], w * sub1[p, :kn1], rcond=None)[0]
            it += 1
            if C.shape == (k_final, k_final):
                break
        p2p = _p2p(C, e1, e2, guides=guides)
    return Refinement(C, p2p, it)


def spectral_icp(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, mass_2, *,
                 n_iter: int = 10, orthogonal: bool = True, faces_1: np.ndarray | None = None,
                 faces_2: np.ndarray | None = None, blas_threads: int | None = DEFAULT_BLAS_THREADS) -> Refinement:
    """Spectral ICP (Ovsjanikov et al. 2012): alternate point map and (orthogonal) map at fixed k.

    Measured as accurate as or slightly less accurate than :func:`zoomout` on the synthetic
    faces of the tests (1.40 against 1.38 mm mean error on two different faces).

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    mass_2 : (n2, n2) sparse matrix or (n2,) diagonal
    n_iter : int
        Iteration limit (stops early when the point map stops changing).
    orthogonal : bool
        Project each map to the nearest orthogonal matrix (needs ``k1 == k2``).
    faces_1, faces_2 : (m, 3) int64, optional
        See :func:`p2p_from_fmap` (mesh-guided search on large meshes).
    blas_threads : int or None

    Returns
    -------
    Refinement
    """
    C = _fmap("C_21", C_21)
    k2, k1 = C.shape
    if orthogonal and k1 != k2:
        raise InputError("C_21", f"must be square for orthogonal ICP, got {C.shape}")
    e1, e2 = _evecs("evecs_1", evecs_1, k1), _evecs("evecs_2", evecs_2, k2)
    M2 = _mass("mass_2", mass_2, e2.shape[0])
    guides = _guides(faces_1, faces_2, e1.shape[0], e2.shape[0])
    it = 0
    with _blas(blas_threads):
        p = _p2p(C, e1, e2, guides=guides)
        for it in range(1, int(n_iter) + 1):
            C = e2.T @ _mass_times(M2, e1[p])
            if orthogonal:
                C = nearest_orthogonal(C)
            p_new = _p2p(C, e1, e2, guides=guides)
            done = np.array_equal(p_new, p)
            p = p_new
            if done:
                break
    return Refinement(C, p, it)


# --------------------------------------------------------------------------- feature filtering

@dataclass(frozen=True, eq=False)
class DistanceTest:
    """Result of :func:`fmap_distance_test`.

    Attributes
    ----------
    keep : (p,) bool
        Matches that pass ``||C Phi_x - Phi_y|| < eps``.
    distance : (p,) float64
        ``||C_21 @ evecs_1[x] - evecs_2[y]||`` per match.
    eps : float
        Threshold used (absolute).
    """

    keep: np.ndarray
    distance: np.ndarray
    eps: float


def _embedding_scale(e2):
    """RMS norm of the rows of the eigenvector matrix (the typical embedded point)."""
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", e2, e2))))


def _threshold(eps, eps_rel, e2):
    if eps is None:
        return _weight("eps_rel", eps_rel) * _embedding_scale(e2)
    return _weight("eps", eps)


def fmap_distance_test(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray,
                       idx_1: np.ndarray, idx_2: np.ndarray, *, eps: float | None = None,
                       eps_rel: float = 0.5) -> DistanceTest:
    """Filter tentative feature matches with a functional map (equation 9, section 5).

    A match of vertex ``x = idx_1[i]`` on mesh 1 with ``y = idx_2[i]`` on mesh 2 is kept
    when ``||C_21 Phi_x - Phi_y|| < eps``, ``Phi_x = evecs_1[x]`` (the coefficients of
    the delta function at ``x``, transported by the map) and ``Phi_y = evecs_2[y]``.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    idx_1, idx_2 : (p,) int64
        The tentative matches.
    eps : float, optional
        Absolute threshold in the embedding space.
    eps_rel : float
        Used when ``eps`` is None: ``eps = eps_rel *`` the RMS norm of the rows of
        ``evecs_2[:, :k2]`` (two unrelated vertices are about ``sqrt(2)`` of that apart).
        On the 170 mm synthetic faces of the tests, with a 30-40 dimensional map, true
        matches lay below 0.2, matches displaced by 6 mm at about 0.4, by 10 mm at about
        0.6 and the mirror-image point above 1.1: the default 0.5 accepts matches within
        roughly 6-10 mm of where the map sends the feature.

    Returns
    -------
    DistanceTest
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    i1 = _indices("idx_1", idx_1, e1.shape[0])
    i2 = _indices("idx_2", idx_2, e2.shape[0])
    if i1.shape != i2.shape:
        raise InputError("idx_2", f"must have the shape of idx_1 {i1.shape}, got {i2.shape}")
    eps = _threshold(eps, eps_rel, e2)
    d = np.linalg.norm(e1[i1] @ C.T - e2[i2], axis=1)
    return DistanceTest(d < eps, d, float(eps))


def fmap_region(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, idx_1: np.ndarray, *,
                eps: float | None = None, eps_rel: float = 0.5) -> list:
    """Vertices of mesh 2 allowed to match each given vertex of mesh 1 (equation 9 as a region).

    "Given a feature at a vertex in face mesh M, we find all vertices whose distance in
    the functional embedding space is under the threshold" (section 5): the search
    region for matching that feature on mesh 2.

    Parameters
    ----------
    C_21 : (k2, k1) float64
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    idx_1 : (p,) int64
        Feature vertices on mesh 1.
    eps, eps_rel : float
        As in :func:`fmap_distance_test`.

    Returns
    -------
    list of p arrays (int64)
        Vertices ``y`` of mesh 2 with ``||C_21 Phi_x - Phi_y|| < eps``, sorted.
    """
    C = _fmap("C_21", C_21)
    e1, e2 = _evecs("evecs_1", evecs_1, C.shape[1]), _evecs("evecs_2", evecs_2, C.shape[0])
    i1 = _indices("idx_1", idx_1, e1.shape[0])
    eps = _threshold(eps, eps_rel, e2)
    found = KDTree(e2).query_radius(e1[i1] @ C.T, r=eps)
    return [np.sort(a).astype(np.int64) for a in found]


@dataclass(frozen=True, eq=False)
class CycleCheck:
    """Result of :func:`cycle_consistent`: which matches close a 3-cycle.

    Attributes
    ----------
    keep_12, keep_23, keep_13 : (p12,), (p23,), (p13,) bool
    """

    keep_12: np.ndarray
    keep_23: np.ndarray
    keep_13: np.ndarray


def _as_matches(name, m):
    if isinstance(m, np.ndarray) and m.ndim == 2 and m.shape[0] == 2 and m.shape[1] != 2:
        a, b = m[0], m[1]
    elif isinstance(m, np.ndarray) and m.ndim == 2 and m.shape[1] == 2:
        a, b = m[:, 0], m[:, 1]
    else:
        try:
            a, b = m
        except (TypeError, ValueError):
            raise InputError(name, "must be a pair (idx_a, idx_b) of index arrays or a (p, 2) "
                                   "array") from None
    a, b = np.asarray(a), np.asarray(b)
    if a.ndim != 1 or a.shape != b.shape:
        raise InputError(name, f"needs two 1-d index arrays of equal length, got {a.shape} and {b.shape}")
    if a.size and not (np.issubdtype(a.dtype, np.integer) and np.issubdtype(b.dtype, np.integer)):
        raise InputError(name, "must hold integer vertex indices")
    if a.size and (a.min() < 0 or b.min() < 0):
        raise InputError(name, "holds negative vertex indices")
    return a.astype(np.int64), b.astype(np.int64)


def cycle_consistent(matches_12, matches_23, matches_13, *, vertices_3: np.ndarray | None = None,
                     tol: float = 0.0) -> CycleCheck:
    """3-cycle check of feature matches between three meshes (section 5).

    A match ``(a, b)`` of ``matches_12`` is kept when some ``(b, c)`` in ``matches_23``
    and ``(a, c')`` in ``matches_13`` close the cycle: ``c' == c`` or, with
    ``vertices_3``, ``||vertices_3[c] - vertices_3[c']|| <= tol``.  Every match of the
    three sets that takes part in a closed cycle is kept.

    Parameters
    ----------
    matches_12 : pair of (p12,) int64 arrays ``(idx_1, idx_2)``, or a (p12, 2) array
    matches_23 : ``(idx_2, idx_3)``
    matches_13 : ``(idx_1, idx_3)``
    vertices_3 : (n3, 3) float64, optional
        Positions on mesh 3 for a tolerant closure.
    tol : float
        Closure tolerance in the units of ``vertices_3``.

    Returns
    -------
    CycleCheck
    """
    a12, b12 = _as_matches("matches_12", matches_12)
    b23, c23 = _as_matches("matches_23", matches_23)
    a13, c13 = _as_matches("matches_13", matches_13)
    tol = _weight("tol", tol)
    if vertices_3 is not None:
        v3 = np.asarray(vertices_3, dtype=np.float64)
        if v3.ndim != 2 or v3.shape[1] != 3:
            raise InputError("vertices_3", f"must have shape (n3, 3), got {v3.shape}")
        top = max(int(c23.max(initial=-1)), int(c13.max(initial=-1)))
        if top >= v3.shape[0]:
            raise InputError("vertices_3", f"has {v3.shape[0]} rows but the matches index vertex {top}")

    def expand(keys_left, keys_right):
        """All (i, j) with keys_left[i] == keys_right[j]."""
        order = np.argsort(keys_right, kind="stable")
        sk = keys_right[order]
        lo = np.searchsorted(sk, keys_left, side="left")
        hi = np.searchsorted(sk, keys_left, side="right")
        cnt = hi - lo
        i = np.repeat(np.arange(keys_left.size), cnt)
        start = np.repeat(lo - np.cumsum(np.concatenate([[0], cnt[:-1]])), cnt)
        j = order[start + np.arange(i.size)]
        return i, j

    # candidate cycles: 12 joined with 23 on mesh-2 vertex, with 13 on mesh-1 vertex
    i12, j23 = expand(b12, b23)
    i12b, j13 = expand(a12[i12], a13)
    i12, j23 = i12[i12b], j23[i12b]
    c_from_23, c_from_13 = c23[j23], c13[j13]
    if vertices_3 is None or tol == 0:
        ok = c_from_23 == c_from_13
    else:
        ok = np.linalg.norm(v3[c_from_23] - v3[c_from_13], axis=1) <= tol
    keep_12 = np.zeros(a12.size, dtype=bool)
    keep_23 = np.zeros(b23.size, dtype=bool)
    keep_13 = np.zeros(a13.size, dtype=bool)
    keep_12[i12[ok]] = True
    keep_23[j23[ok]] = True
    keep_13[j13[ok]] = True
    return CycleCheck(keep_12, keep_23, keep_13)
