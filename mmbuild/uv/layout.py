"""Cylindrical, spherical and capsule unwrapping of placed meshes ("Optimal UV spaces", section 3).

Coordinates of a placed point ``(x, y, z)``:

* cylindrical: angle ``θ = atan2(x, z)`` (0 straight ahead, positive towards
  ``+x``, the viewer's right), height ``y``, radial distance ``ρ = sqrt(x² + z²)``;
* spherical: azimuth ``φ = atan2(x, z)``, elevation ``ε = π/2 - arccos(y / r)``
  (the paper's polar angle measured from the equator, positive up), radial
  distance ``r = |x|``;
* capsule: the cylinder above a pivot height ``y₀`` and a hemisphere below it. Angle
  ``θ``; height ``y`` for ``y ≥ y₀``, else ``y₀ − R·atan2(y₀ − y, ρ)`` (the meridian
  angle below the pivot, scaled by the radius ``R`` so the two parts join with matching
  slope near ``ρ = R``); radial distance ``ρ`` above, ``sqrt(ρ² + (y₀ − y)²)`` below.
  Under the chin, where a cylinder sees the surface end-on and its height barely
  changes along it (one height, many places), the meridian angle keeps growing from the
  chin to the throat.

The paper writes ``φ = atan(-x/z)``; mmbuild uses ``+x`` so that in both
projections ``u`` grows to the image's right for a face looking down ``+z``
(the image is then not mirrored). Both discontinuities (``θ = ±π`` and the
poles) lie at the back / top of the head.

A :class:`UVLayout` maps these to normalised texture coordinates
``(u, v) ∈ [0, 1]²`` (``v`` up; the image row 0 is ``v = 1``), and
:func:`unwrap` turns a mesh into a *triangle soup in UV* ready for the
rasteriser: triangles crossing the seam are split by duplication (one copy
shifted by ``+2π``, one by ``-2π``: the image border clips each), and
triangles that straddle a pole are dropped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError

__all__ = ["uv_to_pixel", "pixel_to_uv", "UVLayout", "UVTriangles", "project", "meridian_direction",
           "triangles_in_unit_square", "auto_layout", "unwrap"]

log = logging.getLogger(__name__)

PROJECTIONS = ("cylindrical", "spherical", "capsule")


def _check_projection(projection: str) -> None:
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {PROJECTIONS}, got {projection!r}")


def project(points: np.ndarray, projection: str, *, pivot: tuple | None = None) -> np.ndarray:
    """Cylindrical, spherical or capsule coordinates of placed points.

    Parameters
    ----------
    points : (k, 3) float64
        Placed points (axis / centre at the origin, y up, face towards +z).
    projection : {"cylindrical", "spherical", "capsule"}
    pivot : (float, float), optional
        Capsule only (required there): ``(y₀, R)``, the pivot height and the radius
        scaling the meridian angle (scan units).

    Returns
    -------
    (k, 3) float64
        Columns ``(angle [rad], height [mm] or elevation [rad], radial distance)``.
    """
    _check_projection(projection)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (k, 3), got {p.shape}")
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    angle = np.arctan2(x, z)
    if projection == "cylindrical":
        return np.stack([angle, y, np.hypot(x, z)], axis=1)
    if projection == "capsule":
        y0, R = _check_pivot(pivot)
        rho = np.hypot(x, z)
        below = y < y0
        dy = np.where(below, y0 - y, 0.0)
        h = np.where(below, y0 - R * np.arctan2(dy, rho), y)
        return np.stack([angle, h, np.hypot(rho, dy)], axis=1)
    r = np.linalg.norm(p, axis=1)
    elevation = np.pi / 2 - np.arccos(np.clip(np.divide(y, r, out=np.zeros_like(y), where=r > 0), -1, 1))
    return np.stack([angle, elevation, r], axis=1)


def _check_pivot(pivot) -> tuple[float, float]:
    try:
        y0, R = (float(v) for v in pivot)
    except (TypeError, ValueError):
        raise ValueError(f"the capsule projection needs pivot=(y0, R), got {pivot!r}") from None
    if not (np.isfinite(y0) and np.isfinite(R) and R > 0):
        raise ValueError(f"pivot must be a finite height and a positive radius, got {(y0, R)}")
    return y0, R


def meridian_direction(points: np.ndarray, projection: str, *, pivot: tuple | None = None) -> np.ndarray:
    """Unit 3D direction in which the projection's second coordinate (``v``) grows.

    The cylinder's axis ``+y`` everywhere for ``"cylindrical"``; for ``"capsule"`` the
    same above the pivot and, below it, the tangent of the meridian through the point
    (``sin φ ρ̂ + cos φ ŷ``, ``φ`` the angle below the pivot). A surface normal's
    component along it says how end-on the projection sees the surface.

    Parameters
    ----------
    points : (..., 3) float64
        Placed points.
    projection : {"cylindrical", "capsule"}
    pivot : (float, float), optional
        Capsule only.

    Returns
    -------
    (..., 3) float64
    """
    p = np.asarray(points, dtype=np.float64)
    out = np.zeros(p.shape, dtype=np.float64)
    out[..., 1] = 1.0
    if projection != "capsule":
        return out
    y0, _ = _check_pivot(pivot)
    rho = np.hypot(p[..., 0], p[..., 2])
    dy = np.maximum(y0 - p[..., 1], 0.0)
    phi = np.arctan2(dy, rho)
    rx = np.divide(p[..., 0], rho, out=np.zeros_like(rho), where=rho > 0)
    rz = np.divide(p[..., 2], rho, out=np.zeros_like(rho), where=rho > 0)
    s = np.sin(phi)
    return np.stack([s * rx, np.cos(phi), s * rz], axis=-1)


@dataclass(frozen=True)
class UVLayout:
    """The part of the projection's coordinate plane that fills the UV image.

    Attributes
    ----------
    projection : {"cylindrical", "spherical", "capsule"}
    u_range : (float, float)
        Angle range in radians, left to right.
    v_range : (float, float)
        Height range (cylindrical and capsule, scan units) or elevation range
        (spherical, radians), bottom to top.
    pivot : (float, float) or None
        Capsule only: ``(y₀, R)`` (see :func:`project`).
    """

    projection: str
    u_range: tuple
    v_range: tuple
    pivot: tuple | None = None

    def __post_init__(self):
        _check_projection(self.projection)
        if self.projection == "capsule":
            object.__setattr__(self, "pivot", _check_pivot(self.pivot))
        elif self.pivot is not None:
            raise ValueError(f"pivot is for the capsule projection only, not {self.projection!r}")
        for name in ("u_range", "v_range"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
                raise ValueError(f"{name} must be an increasing pair of finite numbers, got {(lo, hi)}")
            object.__setattr__(self, name, (float(lo), float(hi)))

    def project(self, points: np.ndarray) -> np.ndarray:
        """:func:`project` with this layout's projection (and pivot): ``(k, 3)`` -> ``(k, 3)``."""
        return project(points, self.projection, pivot=self.pivot)

    def meridian(self, points: np.ndarray) -> np.ndarray:
        """:func:`meridian_direction` at placed points ``(..., 3)`` -> ``(..., 3)``."""
        return meridian_direction(points, self.projection, pivot=self.pivot)

    def meridian_at_pixels(self, xy: np.ndarray, size) -> np.ndarray:
        """:meth:`meridian` of the surface seen at UV pixels, from the pixels alone.

        On the capsule below its pivot the height is ``y₀ − R φ``, so a pixel's row gives the
        angle ``φ`` below the pivot and its column the azimuth: the meridian's direction
        needs no surface point.

        Parameters
        ----------
        xy : (..., 2) float
            ``(x = column, y = row)`` pixel positions.
        size : (int, int)
            ``(H, W)``.

        Returns
        -------
        (..., 3) float64
        """
        p = np.asarray(xy, dtype=np.float64)
        flat = p.reshape(-1, 2)
        c = self.from_uv(self.pixel_to_uv(flat, size))
        out = np.zeros((len(flat), 3))
        out[:, 1] = 1.0
        if self.projection == "capsule":
            y0, R = self.pivot
            phi = np.clip((y0 - c[:, 1]) / R, 0.0, np.pi / 2)
            out = np.stack([np.sin(phi) * np.sin(c[:, 0]), np.cos(phi), np.sin(phi) * np.cos(c[:, 0])], 1)
        return out.reshape(p.shape[:-1] + (3,))

    def to_uv(self, coords: np.ndarray) -> np.ndarray:
        """Projection coordinates ``(k, ≥2)`` to normalised ``(u, v)`` ``(k, 2)``."""
        c = np.asarray(coords, dtype=np.float64)
        (u0, u1), (v0, v1) = self.u_range, self.v_range
        return np.stack([(c[:, 0] - u0) / (u1 - u0), (c[:, 1] - v0) / (v1 - v0)], axis=1)

    def from_uv(self, uv: np.ndarray) -> np.ndarray:
        """Normalised ``(u, v)`` ``(k, 2)`` back to projection coordinates ``(k, 2)``."""
        c = np.asarray(uv, dtype=np.float64)
        (u0, u1), (v0, v1) = self.u_range, self.v_range
        return np.stack([u0 + c[:, 0] * (u1 - u0), v0 + c[:, 1] * (v1 - v0)], axis=1)

    def uv_to_pixel(self, uv: np.ndarray, size) -> np.ndarray:
        """:func:`uv_to_pixel` (the same for every layout)."""
        return uv_to_pixel(uv, size)

    def pixel_to_uv(self, xy: np.ndarray, size) -> np.ndarray:
        """:func:`pixel_to_uv` (the same for every layout)."""
        return pixel_to_uv(xy, size)

    def to_dict(self) -> dict:
        d = {"projection": self.projection, "u_range": list(self.u_range), "v_range": list(self.v_range)}
        if self.pivot is not None:
            d["pivot"] = list(self.pivot)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "UVLayout":
        pivot = d.get("pivot")
        return cls(d["projection"], tuple(d["u_range"]), tuple(d["v_range"]),
                   None if pivot is None else tuple(pivot))


def auto_layout(vertices: np.ndarray, projection: str, *, landmarks: np.ndarray | None = None,
                margin: float = 0.12, forehead: float = 0.45, pivot: tuple | None = None) -> UVLayout:
    """Choose UV ranges so the face fills the image.

    With landmarks, the ranges cover the landmarks' angular and vertical extent,
    padded by ``margin`` of that extent on each side and by ``forehead`` of the
    vertical extent above (landmarks stop at the brows), then widened to equal
    surface extent in both directions (square pixels at the landmarks' mean
    radius). Without landmarks the full angular range ``[-π, π]`` and the whole
    height (cylindrical, capsule) or ``[-π/2, π/2]`` (spherical) are used.

    Parameters
    ----------
    vertices : (n, 3) float64
        Placed vertices.
    projection : {"cylindrical", "spherical", "capsule"}
    landmarks : (L, 3) float64, optional
        Placed landmarks.
    margin, forehead : float
        Padding fractions (see above).
    pivot : (float, float), optional
        Capsule only: ``(y₀, R)``. Default: with 68 landmarks, the height of the mouth
        (the mean of landmarks 48-67) and the landmarks' median distance from the axis;
        with others, their 30th height percentile; without landmarks, the vertices'.

    Returns
    -------
    UVLayout
    """
    _check_projection(projection)
    if projection == "capsule" and pivot is None:
        pts = np.asarray(vertices if landmarks is None else landmarks, dtype=np.float64)
        rho = np.hypot(pts[:, 0], pts[:, 2])
        y0 = pts[48:68, 1].mean() if len(pts) == 68 else np.percentile(pts[:, 1], 30)
        pivot = (float(y0), float(np.median(rho)))
    if projection != "capsule":
        pivot = None
    if landmarks is None:
        if projection == "spherical":
            return UVLayout(projection, (-np.pi, np.pi), (-np.pi / 2, np.pi / 2))
        y = project(np.asarray(vertices), projection, pivot=pivot)[:, 1]
        pad = 0.01 * (y.max() - y.min())
        return UVLayout(projection, (-np.pi, np.pi), (y.min() - pad, y.max() + pad), pivot)
    c = project(landmarks, projection, pivot=pivot)
    a0, a1 = c[:, 0].min(), c[:, 0].max()
    h0, h1 = c[:, 1].min(), c[:, 1].max()
    da, dh = a1 - a0, h1 - h0
    a0, a1 = a0 - margin * da, a1 + margin * da
    h0, h1 = h0 - margin * dh, h1 + (margin + forehead) * dh
    # Square pixels: equal surface extent along u and v.
    metric = projection != "spherical"  # heights in scan units, angles times the radius
    r = float(np.median(c[:, 2]))
    su = (a1 - a0) * (r if metric else 1.0)
    sv = h1 - h0
    if su < sv:
        grow = (sv / (r if metric else 1.0) - (a1 - a0)) / 2
        a0, a1 = a0 - grow, a1 + grow
    else:
        grow = (su - sv) / 2
        h0, h1 = h0 - grow, h1 + grow
    a0, a1 = max(a0, -np.pi), min(a1, np.pi)
    if projection == "spherical":
        h0, h1 = max(h0, -np.pi / 2), min(h1, np.pi / 2)
    return UVLayout(projection, (a0, a1), (h0, h1), pivot)


@dataclass(frozen=True)
class UVTriangles:
    """A mesh unwrapped into UV: a triangle soup for the rasteriser.

    Attributes
    ----------
    corners : (T, 3, 2) float64
        Normalised ``(u, v)`` of each soup triangle's corners (may leave ``[0, 1]``:
        the rasteriser clips).
    depth : (T, 3) float64
        Radial distance at each corner (the rasteriser keeps the largest: the
        outermost surface).
    face_ids : (T,) int64
        Index of the mesh face each soup triangle comes from (seam-split faces
        appear twice).
    vertex_uv : (n, 3) float64
        Projection coordinates ``(angle, height/elevation, radius)`` per vertex
        (before seam handling) — use ``layout.to_uv`` for normalised UVs.
    fold_fraction : float
        Fraction of the faces inside the layout whose UV orientation is reversed
        (the projection folds there: nostrils, ears, eye sockets, under the chin).
    dropped : int
        Faces dropped because they straddle a pole or have a corner on the axis.
    layout : UVLayout
    """

    corners: np.ndarray
    depth: np.ndarray
    face_ids: np.ndarray
    vertex_uv: np.ndarray
    fold_fraction: float
    dropped: int
    layout: UVLayout


def _corner_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=1)`` of ``(m, 3, ...)`` per-corner values (three elementwise maxima: numpy's
    reduction over a short axis is 3-4x slower)."""
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def _corner_min(a: np.ndarray) -> np.ndarray:
    """``a.min(axis=1)`` of ``(m, 3, ...)`` per-corner values."""
    return np.minimum(np.minimum(a[:, 0], a[:, 1]), a[:, 2])


def triangles_in_unit_square(corners: np.ndarray) -> np.ndarray:
    """Triangles whose bounding box meets the unit square.

    Parameters
    ----------
    corners : (T, 3, 2) float
        UV corners.

    Returns
    -------
    (T,) bool
    """
    hi, lo = _corner_max(corners), _corner_min(corners)
    return (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= 1) & (lo[:, 1] <= 1)


def unwrap(vertices: np.ndarray, faces: np.ndarray, layout: UVLayout) -> UVTriangles:
    """Unwrap placed vertices into a UV triangle soup.

    Parameters
    ----------
    vertices : (n, 3) float64
        Placed vertices (see :mod:`mmbuild.uv.placement`).
    faces : (m, 3) int64
    layout : UVLayout

    Returns
    -------
    UVTriangles
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {f.shape}")
    coords = layout.project(v)
    tri = coords[f]  # (m, 3, 3)
    ang = tri[:, :, 0]
    rad = tri[:, :, 2]
    on_axis = _corner_max(rad <= 1e-12 * max(1.0, float(rad.max())))
    span = _corner_max(ang) - _corner_min(ang)
    crosses = span > np.pi
    # A seam triangle becomes continuous when its negative angles are lifted by 2π;
    # if that still spans more than π it winds around a pole: drop it.
    lifted = np.where(ang < 0, ang + 2 * np.pi, ang)
    pole = crosses & ((_corner_max(lifted) - _corner_min(lifted)) > np.pi)
    keep_plain = ~crosses & ~on_axis
    seam = crosses & ~pole & ~on_axis

    plain_ang = ang[keep_plain]
    seam_hi = lifted[seam]                # copy near +π
    seam_lo = seam_hi - 2 * np.pi         # copy near -π
    soup_ang = np.concatenate([plain_ang, seam_hi, seam_lo])
    soup_h = np.concatenate([tri[keep_plain, :, 1], tri[seam, :, 1], tri[seam, :, 1]])
    soup_r = np.concatenate([rad[keep_plain], rad[seam], rad[seam]])
    ids = np.concatenate([np.flatnonzero(keep_plain), np.flatnonzero(seam), np.flatnonzero(seam)])

    (u0, u1), (v0, v1) = layout.u_range, layout.v_range
    corners = np.stack([(soup_ang - u0) / (u1 - u0), (soup_h - v0) / (v1 - v0)], axis=2)

    # Fold detection on the faces that land in the image.
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    inside = triangles_in_unit_square(corners)
    n_in = int(np.count_nonzero(inside))
    fold = float(np.count_nonzero(inside & (signed < 0)) / n_in) if n_in else 0.0
    dropped = int(np.count_nonzero(pole | on_axis))
    if dropped:
        log.debug("unwrap dropped %d faces at the poles / on the axis", dropped)
    return UVTriangles(corners=corners, depth=soup_r, face_ids=ids, vertex_uv=coords,
                       fold_fraction=fold, dropped=dropped, layout=layout)


def _image_shape(shape) -> tuple[int, int]:
    try:
        H, W = (int(v) for v in tuple(shape)[:2])
    except (TypeError, ValueError):
        raise InputError("shape", f"must be (H, W), got {shape!r}") from None
    if H < 1 or W < 1:
        raise InputError("shape", f"must be positive, got {(H, W)}")
    return H, W


def _points_2d(points, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(name, f"must have shape (n, 2), got {arr.shape}")
    return arr


def uv_to_pixel(uv, shape) -> np.ndarray:
    """Texture coordinates -> pixel coordinates of an ``H x W`` UV image.

    ``u`` runs left to right, ``v`` bottom to top, and pixel ``(row i, col j)`` has its centre at
    ``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H`` (how OpenGL rasterises a UV image), so
    ``x = u W - 0.5`` and ``y = (1 - v) H - 0.5``.

    Parameters
    ----------
    uv : (k, 2) array_like
    shape : (H, W) or (H, W, ...)

    Returns
    -------
    (k, 2) float64
        ``(x, y)`` per point.
    """
    H, W = _image_shape(shape)
    uv = _points_2d(uv, "uv")
    return np.stack([uv[:, 0] * W - 0.5, (1.0 - uv[:, 1]) * H - 0.5], axis=1)


def pixel_to_uv(points, shape) -> np.ndarray:
    """Inverse of :func:`uv_to_pixel`.

    Parameters
    ----------
    points : (k, 2) array_like
        ``(x, y)`` pixel coordinates.
    shape : (H, W) or (H, W, ...)

    Returns
    -------
    (k, 2) float64
        ``(u, v)`` per point.
    """
    H, W = _image_shape(shape)
    p = _points_2d(points, "points")
    return np.stack([(p[:, 0] + 0.5) / W, 1.0 - (p[:, 1] + 0.5) / H], axis=1)
