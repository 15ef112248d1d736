"""Groupwise, cycle-consistent functional maps of a collection (equations 2 and 8 of Functional
Faces): the latent-space least squares and the orthonormal Riemannian trust region.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.linalg

from mmbuild.correspond.fmaps.pairwise import DEFAULT_BLAS_THREADS, _blas, _check_k, _evals, _weight
from mmbuild.errors import InputError

__all__ = ['GroupwiseMaps', 'groupwise_maps', 'nearest_orthogonal']

log = logging.getLogger(__name__)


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
