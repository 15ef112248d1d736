"""Placing a scan before it is unwrapped ("Optimal UV spaces", section 3.1).

* :func:`fit_circle` / :func:`fit_sphere` — Coope's linear least-squares fit
  (I. D. Coope, *Circle fitting by linear and nonlinear least squares*, 1993):
  ``|x - c|^2 = r^2`` is linear in ``(2c, r^2 - |c|^2)``.
* :func:`place` — orientation (landmarks onto :func:`mmbuild.landmarks.canonical_68`
  by similarity Procrustes, or a documented heuristic without them) followed by
  the translation that puts the cylinder axis / sphere centre at the origin
  (Coope on the landmarks, or the centre of mass without them).

The result is a :class:`Placement`: ``x_placed = R @ x + t`` (no scale is
applied, so placed meshes stay in the scan's units).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import procrustes
from mmbuild.mesh import TexturedMesh

__all__ = [
    "CircleFit",
    "SphereFit",
    "Placement",
    "fit_circle",
    "fit_sphere",
    "canonical_rotation",
    "heuristic_rotation",
    "place",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CircleFit:
    """A least-squares circle.

    Attributes
    ----------
    center : (2,) float64
    radius : float
    rms : float
        Root-mean-square of ``|x - center| - radius`` over the points.
    """

    center: np.ndarray
    radius: float
    rms: float


@dataclass(frozen=True)
class SphereFit:
    """A least-squares sphere (same fields as :class:`CircleFit`, ``center`` is (3,))."""

    center: np.ndarray
    radius: float
    rms: float


def _coope(points: np.ndarray, name: str, dim: int):
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != dim:
        raise ValueError(f"{name} must have shape (k, {dim}), got {p.shape}")
    if p.shape[0] < dim + 1:
        raise ValueError(f"{name} needs at least {dim + 1} points for a fit, got {p.shape[0]}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name} contains NaN/inf")
    # Centre the data first: the linear system is then well conditioned whatever the offset.
    mu = p.mean(axis=0)
    q = p - mu
    scale = np.sqrt((q ** 2).sum(axis=1).mean()) or 1.0
    q = q / scale
    A = np.hstack([q, np.ones((q.shape[0], 1))])
    b = (q ** 2).sum(axis=1)
    sol, _, rank, sv = np.linalg.lstsq(A, b, rcond=None)
    if rank < dim + 1 or sv[-1] < 1e-10 * sv[0]:
        raise ValueError(f"{name} are degenerate (collinear/coplanar): no unique "
                         f"{'circle' if dim == 2 else 'sphere'} fits them")
    c = sol[:dim] / 2.0
    r2 = sol[dim] + c @ c
    r = np.sqrt(max(r2, 0.0))
    center = c * scale + mu
    radius = float(r * scale)
    resid = np.linalg.norm(p - center, axis=1) - radius
    return center, radius, float(np.sqrt(np.mean(resid ** 2)))


def fit_circle(points: np.ndarray) -> CircleFit:
    """Coope's linear least-squares circle fit.

    Parameters
    ----------
    points : (k, 2) float64
        At least three points, not collinear.

    Returns
    -------
    CircleFit
    """
    c, r, rms = _coope(points, "points", 2)
    return CircleFit(c, r, rms)


def fit_sphere(points: np.ndarray) -> SphereFit:
    """Coope's linear least-squares sphere fit.

    Parameters
    ----------
    points : (k, 3) float64
        At least four points, not coplanar.

    Returns
    -------
    SphereFit
    """
    c, r, rms = _coope(points, "points", 3)
    return SphereFit(c, r, rms)


def canonical_rotation(landmarks: np.ndarray) -> np.ndarray:
    """Rotation taking 68 iBUG landmarks to the canonical orientation (y up, facing +z).

    Parameters
    ----------
    landmarks : (68, 3) float64

    Returns
    -------
    (3, 3) float64
    """
    from mmbuild.landmarks import canonical_68

    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.shape != (68, 3):
        raise ValueError(f"landmarks must have shape (68, 3) for canonical orientation, got {lm.shape}")
    R = procrustes(lm, canonical_68()).rotation
    return R


def heuristic_rotation(vertices: np.ndarray, *, method: str = "keep") -> np.ndarray:
    """Orientation used when a scan has no landmarks.

    Parameters
    ----------
    vertices : (n, 3) float64
    method : {"keep", "pca"}
        ``"keep"`` (default): the scan's own axes are trusted (scanners, glTF and
        most face data sets store y up, +z facing). ``"pca"``: for face-only scans:
        the axis of least vertex variance becomes z, signed so that the
        surface bulges towards +z (the third moment along z is positive: the
        nose is the most protruding part); the axis of largest variance becomes
        y, signed so that the wider half (forehead) is up; x completes a
        right-handed frame.

    Returns
    -------
    (3, 3) float64
    """
    if method == "keep":
        return np.eye(3)
    if method != "pca":
        raise ValueError(f"method must be 'keep' or 'pca', got {method!r}")
    v = np.asarray(vertices, dtype=np.float64)
    q = v - v.mean(0)
    w, V = np.linalg.eigh(q.T @ q)
    z, x_axis, y = V[:, 0], V[:, 1], V[:, 2]
    if np.mean((q @ z) ** 3) < 0:
        z = -z
    # The upper half of a face (forehead, eyes) is wider than the lower half (chin).
    h = q @ y
    width = np.abs(q @ x_axis)
    upper, lower = width[h > 0], width[h < 0]
    if upper.size and lower.size and upper.mean() < lower.mean():
        y = -y
    x = np.cross(y, z)
    return np.stack([x, y, z])


@dataclass(frozen=True)
class Placement:
    """A rigid placement ``x_placed = rotation @ x + translation``.

    Attributes
    ----------
    rotation : (3, 3) float64
    translation : (3,) float64
    radius : float
        Radius of the fitted cylinder/sphere (NaN when placed by centre of mass).
    method : str
        ``"coope"`` or ``"centroid"``; orientation ``"procrustes"``, ``"keep"`` or ``"pca"``
        after a ``+``.
    projection : str
        ``"cylindrical"`` or ``"spherical"``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    radius: float
    method: str
    projection: str

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Place points: ``(k, 3) -> (k, 3)``."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def invert(self, points: np.ndarray) -> np.ndarray:
        """Undo the placement: placed ``(k, 3)`` back to the scan frame ``(k, 3)``."""
        return (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation

    def apply_mesh(self, mesh: TexturedMesh) -> TexturedMesh:
        """Return the placed copy of ``mesh`` (vertices and landmarks moved)."""
        return mesh.transformed(self.rotation, self.translation)


def place(mesh: TexturedMesh, *, projection: str = "cylindrical", landmarks: np.ndarray | None = None,
          orientation: str = "auto") -> Placement:
    """Find the placement of a scan for unwrapping.

    With landmarks (68 iBUG points: ``landmarks`` or ``mesh.landmarks``) the scan is
    rotated onto the canonical 68-point configuration by similarity Procrustes
    (rotation only is applied), then translated so that Coope's least-squares
    circle through the landmarks in the z–x plane (cylindrical) or sphere
    (spherical) is centred at the origin; for the cylinder, ``y`` is shifted so
    the landmarks' mean height is 0. Without landmarks the centre of mass (mean
    vertex, weighted by area) goes to the origin.

    Parameters
    ----------
    mesh : TexturedMesh
    projection : {"cylindrical", "spherical", "capsule"}
    landmarks : (L, 3) float64, optional
        Overrides ``mesh.landmarks``. Fewer than 68 points skip the Procrustes step.
    orientation : {"auto", "procrustes", "keep", "pca"}
        ``"auto"``: Procrustes with 68 landmarks, else ``"keep"``
        (see :func:`heuristic_rotation`).

    Returns
    -------
    Placement
    """
    if projection not in ("cylindrical", "spherical", "capsule"):
        raise ValueError(f"projection must be 'cylindrical', 'spherical' or 'capsule', got {projection!r}")
    lm = mesh.landmarks if landmarks is None else np.asarray(landmarks, dtype=np.float64)
    if lm is not None and (lm.ndim != 2 or lm.shape[1] != 3):
        raise InputError(mesh.source, f"landmarks must have shape (L, 3), got {lm.shape}")
    if orientation == "auto":
        orientation = "procrustes" if lm is not None and lm.shape[0] == 68 else "keep"
    if orientation == "procrustes":
        if lm is None or lm.shape[0] != 68:
            raise InputError(mesh.source, "orientation='procrustes' needs 68 iBUG landmarks")
        R = canonical_rotation(lm)
    else:
        R = heuristic_rotation(mesh.vertices, method=orientation)

    if lm is not None and lm.shape[0] >= 4:
        p = lm @ R.T
        if projection != "spherical":  # the capsule's axis is its cylinder's
            fit = fit_circle(p[:, [2, 0]])  # the z–x plane
            cz, cx = fit.center
            t = -np.array([cx, p[:, 1].mean(), cz])
        else:
            fit = fit_sphere(p)
            t = -fit.center
        placement = Placement(R, t, fit.radius, f"coope+{orientation}", projection)
        log.debug("%s: Coope %s fit radius %.3f rms %.3f", mesh.name, projection, fit.radius, fit.rms)
        return placement

    v = mesh.vertices @ R.T
    f = mesh.faces
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    centroids = v[f].mean(axis=1)
    com = (area[:, None] * centroids).sum(0) / area.sum() if area.sum() > 0 else v.mean(0)
    return Placement(R, -com, float("nan"), f"centroid+{orientation}", projection)
