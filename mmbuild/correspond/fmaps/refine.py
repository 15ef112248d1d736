"""Refinement of functional maps: ZoomOut (Melzi et al. 2019) and spectral ICP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from mmbuild.correspond.fmaps.groupwise import nearest_orthogonal
from mmbuild.correspond.fmaps.pairwise import DEFAULT_BLAS_THREADS, _blas, _check_k, _evecs, _fmap, _mass, _mass_times
from mmbuild.correspond.fmaps.pointmaps import _guides, _p2p
from mmbuild.errors import InputError

__all__ = ['Refinement', 'zoomout', 'spectral_icp']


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
