"""Cotangent Laplace-Beltrami operator and its low-frequency eigenbasis.

The functional-map machinery (Ovsjanikov et al. 2012; "Functional Faces", section 2)
represents functions on a mesh in the first ``k`` eigenfunctions of the
Laplace-Beltrami operator.  This module builds the discrete operator and solves the
generalised eigenproblem ``L phi = lambda M phi``.

Sign convention
---------------
``L`` is the cotangent **stiffness** matrix, the discretisation of ``-Delta``
(minus the Laplace-Beltrami operator), so it is symmetric positive semi-definite,
``L @ ones = 0`` and eigenvalues are ``>= 0``:

    (L u)_i = 1/2 * sum_j (cot a_ij + cot b_ij) (u_i - u_j),
    u^T L u = integral |grad u|^2 dA  (for the piecewise-linear interpolant of u).

On an open mesh the operator carries natural (Neumann, zero normal derivative)
boundary conditions.  On the unit sphere the eigenvalues approach ``l (l + 1)``.

Robustness
----------
* Cotangents are computed from edge lengths with the triangle area floored at
  ``(a^2 + b^2 + c^2) / (4 cot_max)``.  This bounds every cotangent by ``cot_max``
  (angles below ~``1 / cot_max`` radians) *and* keeps every element matrix positive
  semi-definite (clamping cotangents one by one does not), so slivers and
  zero-area faces cannot make ``L`` indefinite or produce inf/NaN.
* Vertices that no face references, or that touch only zero-area faces, get a tiny
  mass (``1e-8`` times the mean vertex mass) so ``M`` is positive definite and
  systems such as ``M + t L`` stay solvable.  :func:`eigenbasis` solves on the
  referenced vertices only and gives unreferenced vertices zero eigenvector entries.
* Each connected component contributes one zero eigenvalue (its constant function).
  Small disconnected pieces therefore use up basis functions; drop them first with
  :func:`largest_component` / :func:`submesh` when that matters.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.csgraph
import scipy.sparse.linalg as spla
from threadpoolctl import threadpool_limits

from mmbuild.errors import InputError

__all__ = [
    "as_vertices_faces",
    "cotangent_laplacian",
    "cotangents",
    "heat_smooth",
    "mixed_voronoi_areas",
    "connected_components",
    "largest_component",
    "submesh",
    "SPDSolver",
    "Eigenbasis",
    "eigenbasis",
    "cached_eigenbasis",
    "default_cache_dir",
    "DEFAULT_BLAS_THREADS",
]

log = logging.getLogger(__name__)

#: BLAS threads used around the ARPACK solve (measured on the 2-core development
#: machines: see :func:`eigenbasis`).  ``None`` leaves the process setting alone.
DEFAULT_BLAS_THREADS = 1

_CACHE_VERSION = "1"
_TINY_MASS = 1e-8


# --------------------------------------------------------------------------- validation

def as_vertices_faces(vertices, faces):
    """Validate a vertex / face pair and return contiguous float64 / int64 copies-or-views.

    Parameters
    ----------
    vertices : (n, 3) array-like
    faces : (m, 3) integer array-like

    Returns
    -------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Raises
    ------
    InputError
        Naming ``vertices`` or ``faces`` for a wrong shape, non-finite coordinates or
        out-of-range indices.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError("vertices", f"must have shape (n, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise InputError("vertices", "is empty")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError("faces", f"must have shape (m, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise InputError("faces", "is empty")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputError("faces", f"must be integer vertex indices, got dtype {f.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float64)
    f = np.ascontiguousarray(f, dtype=np.int64)
    if not np.isfinite(v).all():
        raise InputError("vertices", "contain NaN/inf coordinates")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= v.shape[0]:
        raise InputError("faces", f"index vertices {lo}..{hi} but vertices has shape {v.shape}")
    return v, f


# --------------------------------------------------------------------------- operators

def cotangents(vertices: np.ndarray, faces: np.ndarray, *, cot_max: float = 1e3):
    """Per-corner cotangents and triangle areas.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    cot_max : float
        Bound on ``|cot|``, applied by flooring the area used in the cotangent
        formula at ``(a^2 + b^2 + c^2) / (4 cot_max)`` (keeps each element PSD).

    Returns
    -------
    cot : (m, 3) float64
        ``cot[f, c]`` is the cotangent of the angle at corner ``c`` of face ``f``
        (the weight of the opposite edge).
    area : (m,) float64
        True triangle areas (not floored).
    """
    v, f = as_vertices_faces(vertices, faces)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # squared lengths of the edges opposite each corner
    l0 = np.einsum("ij,ij->i", p2 - p1, p2 - p1)
    l1 = np.einsum("ij,ij->i", p0 - p2, p0 - p2)
    l2 = np.einsum("ij,ij->i", p1 - p0, p1 - p0)
    area = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    s = l0 + l1 + l2
    a_floor = np.maximum(area, s / (4.0 * cot_max))
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(a_floor > 0, 1.0 / (4.0 * a_floor), 0.0)
    cot = np.stack([(l1 + l2 - l0) * inv, (l2 + l0 - l1) * inv, (l0 + l1 - l2) * inv], axis=1)
    return cot, area


def _tiny_mass_floor(mass: np.ndarray) -> np.ndarray:
    pos = mass > 0
    if not pos.any():
        raise InputError("faces", "every face has zero area")
    floor = _TINY_MASS * float(mass[pos].mean())
    return np.where(pos, mass, floor)


def mixed_voronoi_areas(vertices: np.ndarray, faces: np.ndarray, *, cot_max: float = 1e3) -> np.ndarray:
    """Mixed Voronoi vertex areas (Meyer, Desbrun, Schroeder & Barr 2003).

    Voronoi areas inside non-obtuse triangles; in an obtuse triangle the obtuse corner
    gets half the area and the other two a quarter each.  The areas sum to the
    surface area.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    cot_max : float
        See :func:`cotangents`.

    Returns
    -------
    (n,) float64
        Areas; unreferenced vertices get the tiny floor mass (see module docstring).
    """
    v, f = as_vertices_faces(vertices, faces)
    cot, area = cotangents(v, f, cot_max=cot_max)
    p = [v[f[:, c]] for c in range(3)]
    # squared length of the edge opposite corner c
    lsq = np.stack([np.einsum("ij,ij->i", p[(c + 2) % 3] - p[(c + 1) % 3], p[(c + 2) % 3] - p[(c + 1) % 3])
                    for c in range(3)], axis=1)
    # Voronoi part of corner c: 1/8 (|e_c+1|^2 cot_c+1 + |e_c+2|^2 cot_c+2) where e_j is
    # the edge opposite corner j (both edges meeting at c)
    wl = lsq * cot
    vor = np.stack([(wl[:, (c + 1) % 3] + wl[:, (c + 2) % 3]) / 8.0 for c in range(3)], axis=1)
    obtuse_corner = cot < 0                     # angle > 90 degrees
    obtuse_face = obtuse_corner.any(axis=1)
    mixed = np.where(obtuse_face[:, None], np.where(obtuse_corner, area[:, None] / 2, area[:, None] / 4), vor)
    n = v.shape[0]
    out = np.bincount(f.ravel(), mixed.ravel(), minlength=n)
    return _tiny_mass_floor(out)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray, *, mass: str = "lumped",
                        cot_max: float = 1e3):
    """Cotangent stiffness matrix and mass matrix.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Counter-clockwise triangles (orientation does not affect ``L`` or ``M``).
    mass : {"lumped", "voronoi", "fem"}
        ``"lumped"``: barycentric lumping, a diagonal with one third of each incident
        triangle's area; ``"voronoi"``: diagonal of mixed Voronoi areas
        (:func:`mixed_voronoi_areas`); ``"fem"``: the consistent piecewise-linear FEM
        mass matrix (``area / 12 * [[2,1,1],[1,2,1],[1,1,2]]`` per triangle).
    cot_max : float
        Bound on the cotangent weights (see :func:`cotangents`).

    Returns
    -------
    L : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric positive semi-definite stiffness (``L = -Delta``; ``L @ 1 = 0``).
    M : (n, n) scipy.sparse.csr_matrix, float64
        Symmetric positive definite mass matrix; rows of vertices without area get
        a tiny diagonal mass (``1e-8`` x the mean vertex mass).
    """
    v, f = as_vertices_faces(vertices, faces)
    n = v.shape[0]
    cot, area = cotangents(v, f, cot_max=cot_max)
    # edge (i, j) opposite corner c: i = f[:, c+1], j = f[:, c+2], weight cot_c / 2
    ii = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    jj = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    w = 0.5 * np.concatenate([cot[:, 0], cot[:, 1], cot[:, 2]])
    diag = np.bincount(ii, w, minlength=n) + np.bincount(jj, w, minlength=n)
    rows = np.concatenate([ii, jj, np.arange(n)])
    cols = np.concatenate([jj, ii, np.arange(n)])
    vals = np.concatenate([-w, -w, diag])
    L = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    L.sum_duplicates()
    if mass == "lumped":
        m = np.bincount(f.ravel(), np.repeat(area / 3.0, 3), minlength=n)
        M = sp.diags(_tiny_mass_floor(m), format="csr")
    elif mass == "voronoi":
        M = sp.diags(mixed_voronoi_areas(v, f, cot_max=cot_max), format="csr")
    elif mass == "fem":
        r = np.concatenate([f[:, a] for a in range(3) for b in range(3)])
        c = np.concatenate([f[:, b] for a in range(3) for b in range(3)])
        vals = np.concatenate([area * (2.0 if a == b else 1.0) / 12.0 for a in range(3) for b in range(3)])
        M = sp.csr_matrix((vals, (r, c)), shape=(n, n))
        M.sum_duplicates()
        d = M.diagonal()
        if (d <= 0).any():
            M = (M + sp.diags(_tiny_mass_floor(d) - d)).tocsr()
    else:
        raise InputError("mass", f'must be "lumped", "voronoi" or "fem", got {mass!r}')
    return L, M


def heat_smooth(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, *, sigma: float,
                rtol: float = 1e-4, laplacian=None) -> np.ndarray:
    """Smooth per-vertex values over the surface: one backward-Euler heat step.

    Solves ``(M + t L) u = M x`` with ``t = sigma**2 / 2`` (lumped mass, cotangent
    stiffness, Neumann boundary) by Jacobi-preconditioned conjugate gradients, so a
    mesh of 50k vertices takes about 0.1 s. The step has the second moment of a
    Gaussian of standard deviation ``sigma`` along each surface direction; on a plane
    it scales ``cos(w x)`` by ``1 / (1 + t w**2)`` and keeps constants.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    values : (n,) or (n, p) float64
    sigma : float
        Smoothing length in the units of ``vertices`` (> 0).
    rtol : float
        Relative residual at which the solver stops.
    laplacian : (L (n, n), M (n, n)) sparse, optional
        The mesh's ``cotangent_laplacian(vertices, faces, mass="lumped")``, when the caller
        has it already (else computed here).

    Returns
    -------
    (n,) or (n, p) float64
        The same shape as ``values``.
    """
    v, f = as_vertices_faces(vertices, faces)
    x = np.asarray(values, dtype=np.float64)
    if x.shape[:1] != (v.shape[0],) or x.ndim > 2:
        raise InputError("values", f"must be (n,) or (n, p) with n = {v.shape[0]} vertices, got {x.shape}")
    if not np.isfinite(x).all():
        raise InputError("values", "contains NaN or inf")
    if not sigma > 0:
        raise InputError("sigma", f"must be positive, got {sigma}")
    if laplacian is None:
        L, M = cotangent_laplacian(v, f, mass="lumped")
    else:
        L, M = laplacian
        if L.shape != (len(v), len(v)) or M.shape != (len(v), len(v)):
            raise InputError("laplacian", f"must be two ({len(v)}, {len(v)}) matrices, got {L.shape} and {M.shape}")
    from scipy.sparse.linalg import LinearOperator, cg

    A = (M + (0.5 * sigma ** 2) * L).tocsr()
    inv_d = 1.0 / A.diagonal()
    pre = LinearOperator(A.shape, matvec=lambda r: inv_d * r.ravel(), dtype=np.float64)
    cols = x.reshape(len(x), -1)
    out = np.empty_like(cols)
    for c in range(cols.shape[1]):
        b = M @ cols[:, c]
        u, info = cg(A, b, x0=cols[:, c], rtol=rtol, maxiter=1000, M=pre)
        if info != 0:
            log.warning("heat_smooth: conjugate gradients stopped before rtol=%g (info %d)", rtol, info)
        out[:, c] = u
    return out.reshape(x.shape)


# --------------------------------------------------------------------------- components

def connected_components(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Connected-component label of each vertex (edge connectivity).

    Parameters
    ----------
    n_vertices : int
    faces : (m, 3) int64

    Returns
    -------
    (n,) int64
        Labels ``0..c-1``; every unreferenced vertex is a component of its own.
    """
    f = np.asarray(faces, dtype=np.int64)
    r = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    c = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    A = sp.csr_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(n_vertices, n_vertices))
    _, labels = scipy.sparse.csgraph.connected_components(A, directed=False)
    return labels.astype(np.int64)


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of the vertices of the largest connected piece (by surface area).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (n_kept,) int64
        Sorted vertex indices; pass them to :func:`submesh`.
    """
    v, f = as_vertices_faces(vertices, faces)
    labels = connected_components(v.shape[0], f)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    comp_area = np.bincount(labels[f[:, 0]], area, minlength=labels.max() + 1)
    return np.flatnonzero(labels == int(np.argmax(comp_area))).astype(np.int64)


def submesh(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray):
    """Restrict a mesh to a vertex subset (faces with all corners kept).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    keep : (n_kept,) int64 vertex indices, or (n,) bool mask

    Returns
    -------
    vertices : (n_kept, 3) float64
    faces : (m_kept, 3) int64
        Re-indexed into the kept vertices (in the order of ``keep``).
    keep : (n_kept,) int64
        Original index of each kept vertex.
    """
    v, f = as_vertices_faces(vertices, faces)
    keep = np.asarray(keep)
    if keep.dtype == bool:
        if keep.shape != (v.shape[0],):
            raise InputError("keep", f"a mask must have shape ({v.shape[0]},), got {keep.shape}")
        keep = np.flatnonzero(keep)
    keep = keep.astype(np.int64)
    new = np.full(v.shape[0], -1, dtype=np.int64)
    new[keep] = np.arange(keep.size)
    fk = new[f]
    fk = fk[(fk >= 0).all(axis=1)]
    return v[keep], fk, keep


# --------------------------------------------------------------------------- linear solves

class SPDSolver:
    """Factorise a sparse symmetric positive definite matrix once, solve many times.

    Uses cholespy's sparse Cholesky (optional dependency) when it is installed and
    ``backend`` allows it, else SuperLU in symmetric mode with the ``MMD_AT_PLUS_A``
    ordering (half the fill of SuperLU's default COLAMD on cotangent matrices).
    Measured at 50k vertices, one thread: factorisation 0.6 s either way, one solve
    2.9 ms (cholespy) vs 11.5 ms (SuperLU), so k=60 eigenpairs take 1.3-2x less time
    and a block of 68 heat-method distances ~4x less.

    Parameters
    ----------
    A : (n, n) scipy.sparse matrix
        Symmetric positive definite.
    backend : {"auto", "superlu", "cholespy"}

    Notes
    -----
    Call the object: ``solver(b)`` with ``b`` of shape ``(n,)`` or ``(n, p)``
    returns ``A^{-1} b`` of the same shape (float64).
    """

    def __init__(self, A, *, backend: str = "auto"):
        A = sp.csc_matrix(A, dtype=np.float64)
        if A.shape[0] != A.shape[1]:
            raise InputError("A", f"must be square, got {A.shape}")
        self.n = A.shape[0]
        if backend not in ("auto", "superlu", "cholespy"):
            raise InputError("backend", f'must be "auto", "superlu" or "cholespy", got {backend!r}')
        self._chol = None
        if backend in ("auto", "cholespy"):
            try:
                from cholespy import CholeskySolverD, MatrixType
            except ImportError:
                if backend == "cholespy":
                    raise InputError("backend", "cholespy is not installed (pip install cholespy)") from None
            else:
                coo = A.tocoo()
                self._chol = CholeskySolverD(self.n, coo.row.astype(np.int32), coo.col.astype(np.int32),
                                             coo.data.astype(np.float64), MatrixType.COO)
        self.backend = "cholespy" if self._chol is not None else "superlu"
        if self._chol is None:
            self._lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})

    def __call__(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        if b.shape[0] != self.n or b.ndim not in (1, 2):
            raise InputError("b", f"must have shape ({self.n},) or ({self.n}, p), got {b.shape}")
        if self._chol is not None:
            x = np.empty_like(b)
            self._chol.solve(b, x)
            return x
        return self._lu.solve(b)

    def as_operator(self) -> spla.LinearOperator:
        """The inverse as a scipy ``LinearOperator`` (for ``eigsh(..., OPinv=)``)."""
        return spla.LinearOperator((self.n, self.n), matvec=self.__call__, matmat=self.__call__,
                                   dtype=np.float64)


# --------------------------------------------------------------------------- eigenbasis

@dataclass(frozen=True, eq=False)
class Eigenbasis:
    """The first ``k`` Laplace-Beltrami eigenpairs of a mesh.

    Attributes
    ----------
    evals : (k,) float64
        Eigenvalues of ``L phi = lambda M phi`` in ascending order (``>= 0``).
    evecs : (n, k) float64
        M-orthonormal eigenfunctions (``evecs.T @ mass @ evecs = I``), one column each.
    mass : (n, n) scipy.sparse matrix
        The mass matrix ``M`` used.
    stiffness : (n, n) scipy.sparse matrix
        The stiffness matrix ``L`` used (positive semi-definite).
    """

    evals: np.ndarray
    evecs: np.ndarray
    mass: sp.spmatrix
    stiffness: sp.spmatrix

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])

    @property
    def n_vertices(self) -> int:
        return int(self.evecs.shape[0])

    def project(self, f: np.ndarray) -> np.ndarray:
        """Spectral coefficients ``evecs.T @ M @ f``.

        Parameters
        ----------
        f : (n,) or (n, p) float64

        Returns
        -------
        (k,) or (k, p) float64
        """
        f = np.asarray(f, dtype=np.float64)
        if f.ndim not in (1, 2) or f.shape[0] != self.n_vertices:
            raise InputError("f", f"must have shape ({self.n_vertices},) or ({self.n_vertices}, p), "
                                  f"got {f.shape}")
        return self.evecs.T @ (self.mass @ f)

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """Function from spectral coefficients, ``evecs @ coeffs``.

        Parameters
        ----------
        coeffs : (k,) or (k, p) float64

        Returns
        -------
        (n,) or (n, p) float64
        """
        c = np.asarray(coeffs, dtype=np.float64)
        if c.ndim not in (1, 2) or c.shape[0] != self.k:
            raise InputError("coeffs", f"must have shape ({self.k},) or ({self.k}, p), got {c.shape}")
        return self.evecs @ c

    def truncated(self, k: int) -> "Eigenbasis":
        """The first ``k`` eigenpairs."""
        if not 1 <= k <= self.k:
            raise InputError("k", f"must be in 1..{self.k}, got {k}")
        return Eigenbasis(self.evals[:k].copy(), np.ascontiguousarray(self.evecs[:, :k]),
                          self.mass, self.stiffness)


def _fix_signs(evecs: np.ndarray, mass_diag: np.ndarray) -> np.ndarray:
    """Deterministic signs: M-weighted third moment positive, else largest entry positive."""
    third = (mass_diag[:, None] * evecs ** 3).sum(axis=0)
    scale = (mass_diag[:, None] * np.abs(evecs) ** 3).sum(axis=0)
    big = evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])]
    s = np.where(np.abs(third) > 1e-6 * scale, np.sign(third), np.sign(big))
    s[s == 0] = 1.0
    return evecs * s


def _rayleigh_ritz(L, M, X):
    """Refine a near-invariant subspace: exact M-orthonormality and Ritz values."""
    A = X.T @ (L @ X)
    B = X.T @ (M @ X)
    A = 0.5 * (A + A.T)
    B = 0.5 * (B + B.T)
    w, Q = scipy.linalg.eigh(A, B)
    return w, X @ Q


def eigenbasis(vertices: np.ndarray, faces: np.ndarray, *, k: int = 60, mass: str = "lumped",
               sigma: float | None = None, tol: float = 1e-6, solver: str = "auto",
               blas_threads: int | None = DEFAULT_BLAS_THREADS, cot_max: float = 1e3,
               extra: int | None = None, dense_below: int = 1500) -> Eigenbasis:
    """First ``k`` eigenpairs of ``L phi = lambda M phi`` by shift-invert Lanczos.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    k : int
        Number of eigenpairs (including the zero eigenvalue of each component).
    mass : {"lumped", "voronoi", "fem"}
        See :func:`cotangent_laplacian`.
    sigma : float, optional
        Shift (must lie below 0, the smallest eigenvalue).  Default
        ``-1e-6 * 4 pi / area``: a millionth of the Weyl estimate of the first non-zero
        eigenvalue, which makes the default independent of the mesh units.
    tol : float
        ARPACK relative tolerance (``0`` = machine precision).  ``1e-6`` saves 25-30 %
        at k <= 60 (shared/notes/building-blocks.md) with eigenvalues still agreeing to
        ~1e-12 (on the icosphere tests to 1e-13); a Rayleigh-Ritz step afterwards makes
        the vectors M-orthonormal to rounding and the eigenvalues their Ritz values.
    solver : {"auto", "superlu", "cholespy", "arpack"}
        How ``(L - sigma M)^{-1}`` is applied: ``"superlu"`` (SuperLU, symmetric mode,
        MMD_AT_PLUS_A ordering), ``"cholespy"`` (sparse Cholesky, needs the optional
        cholespy package), ``"auto"`` (cholespy when installed, else superlu) or
        ``"arpack"`` (scipy's own default factorisation inside ``eigsh``).  Medians at
        k=60, one BLAS thread, shared 2-core machine: 10k vertices superlu 0.6-1.1 s,
        cholespy 0.5-0.9 s, arpack 0.6-1.1 s; 50k vertices superlu 3.8-7.5 s, cholespy
        3.0-4.1 s, arpack 6.2-6.4 s.  All agree to 1e-9 in the eigenvalues.
    blas_threads : int or None
        BLAS threads during the solve (threadpoolctl).  Default 1, by measurement on
        the 2-core development machines while other sessions shared them (load 3-6):
        k=60 took 0.6-1.1 s at 10k vertices and 3.0-7.5 s at 50k with one thread, but
        3.3-9.4 s and 11-32 s with two (the Lanczos orthogonalisation is BLAS-2 and
        OpenBLAS threads spin against the other work).  ``None`` keeps the process
        setting (worth trying on a quiet many-core machine).
    cot_max : float
        See :func:`cotangents`.
    extra : int, optional
        Eigenpairs computed beyond ``k`` and discarded (default ``max(5, k // 10)``).
        Lanczos can stop before it has found every copy of a repeated eigenvalue
        that straddles the ``k``-th place (measured on icospheres: at ``k`` = 9, 16,
        30, 36, 49 one copy was missed and replaced by a larger eigenvalue); the
        margin absorbs this at ~10 % extra cost.
    dense_below : int
        Meshes with fewer referenced vertices use a dense generalised ``eigh``.

    Returns
    -------
    Eigenbasis
        ``evecs`` has zero rows for vertices no face references.
    """
    v, f = as_vertices_faces(vertices, faces)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError("k", f"must be a positive integer, got {k!r}")
    if solver not in ("auto", "superlu", "cholespy", "arpack"):
        raise InputError("solver", f'must be "auto", "superlu", "cholespy" or "arpack", got {solver!r}')
    t0 = time.perf_counter()
    L, M = cotangent_laplacian(v, f, mass=mass, cot_max=cot_max)
    n = v.shape[0]
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    idx = np.flatnonzero(used)
    nr = idx.size
    if k > nr:
        raise InputError("k", f"asks for {k} eigenpairs but the mesh has only {nr} referenced vertices")
    Lr = L[idx][:, idx].tocsc() if nr < n else L.tocsc()
    Mr = M[idx][:, idx].tocsc() if nr < n else M.tocsc()
    area = float(Mr.diagonal().sum()) if mass != "fem" else float(Mr.sum())
    if sigma is None:
        sigma = -1e-6 * 4.0 * np.pi / area
    if sigma >= 0:
        raise InputError("sigma", f"must be negative (below the zero eigenvalue), got {sigma}")
    limits = threadpool_limits(limits=blas_threads) if blas_threads is not None else nullcontext()
    with limits:
        if nr < dense_below or k >= nr - 1:
            w, X = scipy.linalg.eigh(Lr.toarray(), Mr.toarray(), subset_by_index=(0, k - 1))
        else:
            kk = min(k + (max(5, k // 10) if extra is None else int(extra)), nr - 2)
            v0 = np.random.default_rng(0).standard_normal(nr)
            kw = dict(k=kk, M=Mr, sigma=sigma, which="LM", tol=tol, v0=v0)
            if solver != "arpack":
                op = SPDSolver(Lr - sigma * Mr, backend="auto" if solver == "auto" else solver)
                kw["OPinv"] = op.as_operator()
            _, X = spla.eigsh(Lr, **kw)
            w, X = _rayleigh_ritz(Lr, Mr, X)
    order = np.argsort(w)[:k]
    w = np.maximum(w[order], 0.0)
    X = X[:, order]
    X = _fix_signs(X, Mr.diagonal())
    evecs = np.zeros((n, k))
    evecs[idx] = X
    log.debug("eigenbasis: %d vertices, k=%d, %.3f s", n, k, time.perf_counter() - t0)
    return Eigenbasis(w.astype(np.float64), evecs, M, L)


# --------------------------------------------------------------------------- cache

def _cache_key(v: np.ndarray, f: np.ndarray, params: dict) -> str:
    h = hashlib.sha256()
    h.update(_CACHE_VERSION.encode())
    h.update(str(v.shape).encode())
    h.update(v.tobytes())
    h.update(str(f.shape).encode())
    h.update(f.tobytes())
    h.update(repr(sorted(params.items())).encode())
    return h.hexdigest()[:32]


def default_cache_dir() -> Path:
    """``$MMBUILD_CACHE_DIR``, else ``$XDG_CACHE_HOME/mmbuild/eigenbasis`` (``~/.cache``)."""
    env = os.environ.get("MMBUILD_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mmbuild" / "eigenbasis"


def cached_eigenbasis(vertices: np.ndarray, faces: np.ndarray, *, k: int = 60, cache_dir=None,
                      mass: str = "lumped", sigma: float | None = None, tol: float = 1e-6,
                      cot_max: float = 1e3, **solve_kw) -> Eigenbasis:
    """:func:`eigenbasis` with an on-disk cache.

    Files are ``<cache_dir>/<key>_k<K>.npz`` where ``key`` hashes the vertex and face
    arrays and every parameter that changes the result (``mass``, ``sigma``, ``tol``,
    ``cot_max``); a cached basis with ``K >= k`` is truncated to ``k``.  Only ``evals``
    and ``evecs`` are stored (``L`` and ``M`` are rebuilt, which is cheap).  Files are
    written to a temporary name and renamed; they are loaded with
    ``allow_pickle=False``.  A corrupt cache file is ignored and rewritten.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    k : int
    cache_dir : path-like, optional
        Default :func:`default_cache_dir`.
    mass, sigma, tol, cot_max, **solve_kw
        Passed to :func:`eigenbasis` (``solve_kw``: solver, blas_threads, dense_below;
        these do not change the answer beyond the tolerance and are not hashed).

    Returns
    -------
    Eigenbasis
    """
    v, f = as_vertices_faces(vertices, faces)
    d = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = _cache_key(v, f, dict(mass=mass, sigma=sigma, tol=tol, cot_max=cot_max))
    if d.is_dir():
        found = []
        for p in d.glob(f"{key}_k*.npz"):
            try:
                found.append((int(p.stem.rsplit("_k", 1)[1]), p))
            except ValueError:
                continue
        for kk, p in sorted(found):
            if kk < k:
                continue
            try:
                with np.load(p, allow_pickle=False) as z:
                    evals, evecs = z["evals"], z["evecs"]
                if evecs.shape != (v.shape[0], kk) or evals.shape != (kk,):
                    raise ValueError("shape mismatch")
            except Exception as exc:  # corrupt or foreign file: recompute
                log.warning("ignoring unreadable eigenbasis cache %s (%s)", p, exc)
                continue
            L, M = cotangent_laplacian(v, f, mass=mass, cot_max=cot_max)
            log.debug("eigenbasis cache hit %s", p)
            return Eigenbasis(evals[:k].copy(), np.ascontiguousarray(evecs[:, :k]), M, L)
    basis = eigenbasis(v, f, k=k, mass=mass, sigma=sigma, tol=tol, cot_max=cot_max, **solve_kw)
    try:
        d.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}_", suffix=".npz.tmp", dir=d)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, evals=basis.evals, evecs=basis.evecs)
            os.replace(tmp, d / f"{key}_k{k}.npz")
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:
        log.warning("could not write eigenbasis cache in %s (%s)", d, exc)
    return basis
