"""The textured mesh type shared by every stage, and the errors raised on bad input.

Conventions (see the README table): vertices are ``(n, 3) float64`` in millimetres
(or the scan's own units), ``y`` up, ``+z`` towards the viewer; faces are
``(m, 3) int64`` counter-clockwise seen from outside; texture coordinates have
their origin at the bottom-left of the texture image with ``v`` pointing up
(OBJ / OpenGL convention); texture images are ``(H, W, C) float32`` in
``[0, 1]`` with row 0 at the top.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from mmbuild.errors import InputError

__all__ = ['TexturedMesh', 'check_mesh', 'vertex_normals', 'face_normals', 'SurfaceQuery', 'closest_points']


@dataclass(frozen=True, eq=False)
class TexturedMesh:
    """A triangle mesh with optional texture, vertex colours and landmarks.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions, one per distinct surface point (seams are *not* split).
    faces : (m, 3) int64
        Vertex indices per triangle, counter-clockwise seen from outside.
    uv : (t, 2) float64 or None
        Texture coordinates, origin bottom-left, ``v`` up.
    faces_uv : (m, 3) int64 or None
        Index into ``uv`` per triangle corner (so a seam in the texture atlas
        needs no split of ``vertices``).
    texture : (H, W, C) float32 or None
        Texture image in ``[0, 1]``, row 0 at the top, C in {1, 3, 4}.
    vertex_colors : (n, 3) float32 or None
        Per-vertex RGB in ``[0, 1]``.
    landmarks : (L, 3) float64 or None
        Landmark positions in the mesh frame (68 iBUG points by convention).
    name : str
        A label for messages and output names (usually the file stem).
    source : str
        Where the mesh came from (a path, or ``"<synthetic>"``).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    faces_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    landmarks: np.ndarray | None = None
    name: str = "mesh"
    source: str = field(default="<memory>")

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def has_texture(self) -> bool:
        return self.texture is not None and self.uv is not None and self.faces_uv is not None

    def replace(self, **changes) -> "TexturedMesh":
        """Return a copy with the given fields replaced (inputs are never mutated)."""
        return dataclasses.replace(self, **changes)

    def transformed(self, rotation: np.ndarray | None = None, translation: np.ndarray | None = None,
                    scale: float = 1.0) -> "TexturedMesh":
        """Apply ``x -> scale * R @ x + t`` to vertices and landmarks.

        Parameters
        ----------
        rotation : (3, 3) float64, optional
        translation : (3,) float64, optional
        scale : float
        """
        R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise ValueError(f"translation must have shape (3,), got {t.shape}")
        v = scale * self.vertices @ R.T + t
        lm = None if self.landmarks is None else scale * self.landmarks @ R.T + t
        return self.replace(vertices=v, landmarks=lm)


def check_mesh(mesh: TexturedMesh, *, source=None) -> TexturedMesh:
    """Validate a mesh and return it with canonical dtypes.

    Raises :class:`InputError` naming ``source`` (default ``mesh.source``) for an
    empty mesh, non-finite coordinates, out-of-range or degenerate faces, or
    texture/UV arrays of the wrong shape.

    Parameters
    ----------
    mesh : TexturedMesh
    source : str, optional
        Name to use in error messages.

    Returns
    -------
    TexturedMesh
        ``vertices`` float64 ``(n, 3)``, ``faces`` int64 ``(m, 3)``, ``uv``
        float64, ``faces_uv`` int64, ``texture`` float32 ``(H, W, C)``.
    """
    src = mesh.source if source is None else str(source)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(src, f"vertices must have shape (n, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise InputError(src, "the mesh is empty (no vertices)")
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError(src, f"faces must have shape (m, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise InputError(src, "the mesh is empty (no faces)")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputError(src, f"faces must be integer indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise InputError(src, f"{idx.size} vertices have NaN/inf coordinates (first: vertex {idx[0]})")
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= v.shape[0]:
        row = int(np.flatnonzero((f < 0).any(1) | (f >= v.shape[0]).any(1))[0])
        raise InputError(src, f"face {row} indexes vertex {f[row].tolist()} but the mesh has "
                              f"{v.shape[0]} vertices (valid range 0..{v.shape[0] - 1})")
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    scale = float(np.ptp(v, axis=0).max()) or 1.0
    degenerate = repeated | (area2 <= (1e-12 * scale) ** 2)
    if degenerate.all():
        raise InputError(src, f"all {f.shape[0]} faces are degenerate (zero area or repeated vertices)")
    if degenerate.any():
        f_keep = f[~degenerate]
    else:
        f_keep = f
    uv, fuv = mesh.uv, mesh.faces_uv
    if (uv is None) != (fuv is None):
        raise InputError(src, "uv and faces_uv must be given together")
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        fuv = np.asarray(fuv)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise InputError(src, f"uv must have shape (t, 2), got {uv.shape}")
        if fuv.shape != f.shape:
            raise InputError(src, f"faces_uv must have the shape of faces {f.shape}, got {fuv.shape}")
        fuv = fuv.astype(np.int64, copy=False)
        if fuv.min() < 0 or fuv.max() >= uv.shape[0]:
            raise InputError(src, f"faces_uv indexes texture coordinate {int(fuv.max())} but only "
                                  f"{uv.shape[0]} exist")
        if not np.isfinite(uv).all():
            raise InputError(src, "texture coordinates contain NaN/inf")
        if degenerate.any():
            fuv = fuv[~degenerate]
    tex = mesh.texture
    if tex is not None:
        tex = np.asarray(tex)
        if tex.ndim == 2:
            tex = tex[:, :, None]
        if tex.ndim != 3 or tex.shape[2] not in (1, 2, 3, 4) or tex.shape[0] == 0 or tex.shape[1] == 0:
            raise InputError(src, f"texture must have shape (H, W, C) with C in 1..4, got {tex.shape}")
        tex = tex.astype(np.float32, copy=False)
    vc = mesh.vertex_colors
    if vc is not None:
        vc = np.asarray(vc, dtype=np.float32)
        if vc.shape != (v.shape[0], 3):
            raise InputError(src, f"vertex_colors must have shape ({v.shape[0]}, 3), got {vc.shape}")
    lm = mesh.landmarks
    if lm is not None:
        lm = np.asarray(lm, dtype=np.float64)
        if lm.ndim != 2 or lm.shape[1] != 3:
            raise InputError(src, f"landmarks must have shape (L, 3), got {lm.shape}")
        if not np.isfinite(lm).all():
            raise InputError(src, "landmarks contain NaN/inf")
    return mesh.replace(vertices=v, faces=f_keep, uv=uv, faces_uv=fuv, texture=tex,
                        vertex_colors=vc, landmarks=lm, source=src)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (m, 3) float64
        Unit normals (zero for degenerate faces), right-handed from the corner order.
    """
    v = vertices
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    (n, 3) float64
        Unit normals; zero for vertices used by no face.
    """
    v = vertices
    v0, v1, v2 = (np.take(v, faces[:, k], axis=0) for k in range(3))  # np.take: faster than v[idx]
    fn = np.cross(v1 - v0, v2 - v0)  # 2*area weighted
    n = v.shape[0]
    out = np.stack([sum(np.bincount(faces[:, k], fn[:, c], minlength=n) for k in range(3))
                    for c in range(3)], axis=1)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.zeros_like(out), where=length > 0)



def _closest_on_triangles(p, a, b, c):
    """Closest points on triangles (a, b, c) to points p, all (k, 3): returns barycentrics (k, 3).

    Ericson, *Real-Time Collision Detection*, 5.1.5, vectorised.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        bary = np.stack([1 - v - w, v, w], 1)
        # edge and vertex regions, most specific last
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    region_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    region_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    region_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    bary[region_ab] = np.stack([1 - t_ab, t_ab, 0 * t_ab], 1)[region_ab]
    bary[region_ac] = np.stack([1 - t_ac, 0 * t_ac, t_ac], 1)[region_ac]
    bary[region_bc] = np.stack([0 * t_bc, 1 - t_bc, t_bc], 1)[region_bc]
    va_, vb_, vc_ = (d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (d6 >= 0) & (d5 <= d6)
    bary[va_] = [1, 0, 0]
    bary[vb_] = [0, 1, 0]
    bary[vc_] = [0, 0, 1]
    return np.nan_to_num(bary, nan=1 / 3)


class SurfaceQuery:
    """Closest points on one triangle mesh, for many queries (the search tree is built once).

    Candidate faces are those whose centroids are nearest to each query (``candidates``
    of them); exact on reasonably uniform meshes, where the nearest face is always among
    the nearest centroids.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from scipy.spatial import cKDTree

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self._tree = cKDTree(self.vertices[self.faces].mean(1))

    def closest(self, points: np.ndarray, *, candidates: int = 24):
        """Closest surface points.

        Parameters
        ----------
        points : (p, 3) float64
        candidates : int

        Returns
        -------
        closest : (p, 3) float64
        face : (p,) int64
        bary : (p, 3) float64
            Barycentric coordinates of ``closest`` in ``face``.
        """
        v, f = self.vertices, self.faces
        q = np.asarray(points, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"points must have shape (p, 3), got {q.shape}")
        k = int(min(candidates, len(f)))
        _, cand = self._tree.query(q, k=k)
        cand = cand.reshape(len(q), k)
        best_d = np.full(len(q), np.inf)
        best_f = np.zeros(len(q), np.int64)
        best_b = np.zeros((len(q), 3))
        for j in range(k):
            fi = cand[:, j]
            tri = v[f[fi]]
            b = _closest_on_triangles(q, tri[:, 0], tri[:, 1], tri[:, 2])
            x = (b[:, :, None] * tri).sum(1)
            d = ((x - q) ** 2).sum(1)
            better = d < best_d
            best_d[better], best_f[better], best_b[better] = d[better], fi[better], b[better]
        closest = (best_b[:, :, None] * v[f[best_f]]).sum(1)
        return closest, best_f, best_b


def closest_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, *, candidates: int = 24):
    """Closest points on a triangle mesh surface, for one batch of ``points (p, 3)``:
    :meth:`SurfaceQuery.closest` of ``vertices (n, 3)``, ``faces (m, 3)`` (same returns)."""
    return SurfaceQuery(vertices, faces).closest(points, candidates=candidates)
