"""Principal curvatures of a triangle mesh and the signed log scale."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import as_vertices_faces, cotangent_laplacian, heat_smooth, mixed_voronoi_areas
from mmbuild.geometry.topology import boundary_vertices, vertex_adjacency
from mmbuild.mesh import vertex_normals

__all__ = ['Curvatures', 'curvatures', 'smoothed_mean_curvature', 'log_abs']


# --------------------------------------------------------------------------- curvature

@dataclass(frozen=True, eq=False)
class Curvatures:
    """Discrete curvatures per vertex (see the module docstring for signs).

    Attributes
    ----------
    mean : (n,) float64
        Mean curvature ``H = (k1 + k2) / 2`` (``1/R`` on a sphere of radius ``R``).
    gaussian : (n,) float64
        Gaussian curvature ``K = k1 k2`` (``1/R^2`` on a sphere).
    shape_index : (n,) float64
        In ``[-1, 1]``; ``+1`` convex cap, ``+0.5`` ridge, ``0`` saddle/plane.
    k1, k2 : (n,) float64
        Principal curvatures, ``k1 >= k2``.
    """

    mean: np.ndarray
    gaussian: np.ndarray
    shape_index: np.ndarray
    k1: np.ndarray
    k2: np.ndarray


def curvatures(vertices: np.ndarray, faces: np.ndarray, *, boundary: str = "extrapolate",
               cot_max: float = 1e3) -> Curvatures:
    """Mean, Gaussian and principal curvature and shape index (Meyer et al. 2003).

    ``H``: half the normal component of the mean-curvature normal
    ``(L x)_i / A_i = 2 H n_i`` (cotangent stiffness ``L`` applied to the positions,
    ``A_i`` the mixed Voronoi area, ``n_i`` the area-weighted outward normal).
    ``K``: the angle defect ``(2 pi - sum of corner angles) / A_i``.
    ``k1,2 = H +- sqrt(max(H^2 - K, 0))``.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Counter-clockwise seen from outside (the sign of ``H`` depends on it).
    boundary : {"extrapolate", "raw"}
        On boundary vertices the one-ring is incomplete, so neither formula measures
        curvature there (the angle defect becomes the boundary's geodesic curvature).
        ``"extrapolate"`` (default) replaces ``H`` and ``K`` at boundary vertices by the
        mean over neighbouring interior vertices (repeated inwards-out for vertices
        with no interior neighbour); ``"raw"`` keeps the formulas' values.
    cot_max : float
        See :func:`mmbuild.geometry.laplacian.cotangents`.

    Returns
    -------
    Curvatures
    """
    v, f = as_vertices_faces(vertices, faces)
    if boundary not in ("extrapolate", "raw"):
        raise InputError("boundary", f'must be "extrapolate" or "raw", got {boundary!r}')
    L, _ = cotangent_laplacian(v, f, mass="lumped", cot_max=cot_max)
    return _curvatures(v, f, L, boundary, cot_max)


def _curvatures(v: np.ndarray, f: np.ndarray, L, boundary: str, cot_max: float) -> Curvatures:
    # :func:`curvatures`, given the mesh's cotangent stiffness ``L``
    n = v.shape[0]
    area = mixed_voronoi_areas(v, f, cot_max=cot_max)
    hn = (L @ v) / area[:, None]
    normals = vertex_normals(v, f)
    H = 0.5 * np.einsum("ij,ij->i", hn, normals)
    # corner angles
    p = [v[f[:, c]] for c in range(3)]
    ang = np.empty(f.shape)
    for c in range(3):
        a = p[(c + 1) % 3] - p[c]
        b = p[(c + 2) % 3] - p[c]
        ang[:, c] = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))
    angle_sum = np.bincount(f.ravel(), ang.ravel(), minlength=n)
    K = (2.0 * np.pi - angle_sum) / area
    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    H[~used] = 0.0
    K[~used] = 0.0
    if boundary == "extrapolate":
        bd = boundary_vertices(f, n)
        if bd.any():
            A = vertex_adjacency(f, n)
            known = used & ~bd
            todo = bd.copy()
            for _ in range(8):
                if not todo.any():
                    break
                w = A @ known.astype(np.float64)
                can = todo & (w > 0)
                if not can.any():
                    break
                H[can] = (A @ (H * known))[can] / w[can]
                K[can] = (A @ (K * known))[can] / w[can]
                known = known | can
                todo = todo & ~can
    disc = np.sqrt(np.maximum(H * H - K, 0.0))
    k1, k2 = H + disc, H - disc
    S = (2.0 / np.pi) * np.arctan2(k1 + k2, k1 - k2)
    return Curvatures(mean=H, gaussian=K, shape_index=S, k1=k1, k2=k2)


def smoothed_mean_curvature(vertices: np.ndarray, faces: np.ndarray, *, sigma: float = 4.0,
                            winsorise: float = 0.01) -> np.ndarray:
    """Mean curvature at the scale of facial features, robust to scan noise.

    :func:`curvatures`' ``H``, clipped at its ``winsorise`` and ``1 - winsorise``
    quantiles (sub-millimetre noise makes the raw values heavy-tailed), then smoothed
    over the surface with :func:`mmbuild.geometry.laplacian.heat_smooth` at length
    ``sigma``. Independent of pose and, for ``sigma`` well above the edge length, of the
    mesh's density.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Counter-clockwise seen from outside (convex bumps positive).
    sigma : float
        Smoothing length in the units of ``vertices`` (4 mm: the eye corners, nose
        wings and lip lines stay apart).
    winsorise : float
        Quantile clipped at either end, in ``[0, 0.5)``.

    Returns
    -------
    (n,) float64
        In inverse units of ``vertices``.
    """
    if not 0.0 <= winsorise < 0.5:
        raise InputError("winsorise", f"must be in [0, 0.5), got {winsorise}")
    v, f = as_vertices_faces(vertices, faces)
    if not sigma > 0:
        raise InputError("sigma", f"must be positive, got {sigma}")
    # one cotangent matrix for the curvature and its smoothing (heat_smooth's)
    L, M = cotangent_laplacian(v, f, mass="lumped")
    H = _curvatures(v, f, L, "extrapolate", 1e3).mean
    if not np.isfinite(H).all():
        raise InputError("values", "contains NaN or inf")
    lo, hi = np.quantile(H, [winsorise, 1.0 - winsorise])
    return heat_smooth(v, f, np.clip(H, lo, hi), sigma=sigma, rtol=1e-4, laplacian=(L, M))


def log_abs(x: np.ndarray, eps: float | None = None) -> np.ndarray:
    """``log(|x| + eps)``, the log-magnitude of a curvature (Ovsjanikov/Crane style).

    Parameters
    ----------
    x : (n,) float64
    eps : float, optional
        Offset that keeps zeros finite; default ``1e-2 * median(|x|)`` (scale-free;
        falls back to ``1e-12`` when ``x`` is all zero).

    Returns
    -------
    (n,) float64
    """
    a = np.abs(np.asarray(x, dtype=np.float64))
    if eps is None:
        med = float(np.median(a)) if a.size else 0.0
        eps = 1e-2 * med if med > 0 else 1e-12
    if eps <= 0:
        raise InputError("eps", f"must be positive, got {eps}")
    return np.log(a + eps)
