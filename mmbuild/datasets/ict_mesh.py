"""Scan-like meshes from ICT-FaceKit samples: the face crop, its conformal flattening and
remeshing at any density, and a procedural per-person skin colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay, cKDTree

from mmbuild.datasets.ict_data import IctData
from mmbuild.geometry.topology import boundary_loops

__all__ = ['ict_colour', 'reference_triangles']


# ---------------------------------------------------------------------------------------
# crop and its conformal flattening
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Crop:
    faces: np.ndarray      # (m, 3) local vertex ids (ICT triangles, then the hole fill)
    is_fill: np.ndarray    # (m,) bool: a triangle of the eye / mouth fill
    verts: np.ndarray      # (k,) ICT vertex ids of the local vertices
    flat: np.ndarray       # (k, 2) LSCM coordinates (about mm)
    rims: dict             # fill (bool) -> (boundary loops (local ids), {boundary edge
                           #   (a, b), a < b: its face}) of the filled / the open crop
    area: np.ndarray       # (m,) neutral triangle areas (mm^2)
    P: np.ndarray          # (k, 3) neutral positions of the local vertices (mm)

    @property
    def corners(self) -> np.ndarray:
        """(m, 3) ICT vertex ids of every crop triangle."""
        return self.verts[self.faces]


def _lscm(P: np.ndarray, F: np.ndarray, pins: tuple[int, int]) -> np.ndarray:
    """Least-squares conformal map of a triangulated surface with two pinned vertices.

    Parameters
    ----------
    P : (k, 3) float64
    F : (m, 3) int64
    pins : two vertex ids, pinned at ``(0, 0)`` and ``(|P_a - P_b|, 0)``.

    Returns
    -------
    (k, 2) float64, counter-clockwise where ``F`` is counter-clockwise seen from outside.
    """
    k = P.shape[0]
    a, b, c = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    e1 = b - a
    l1 = np.linalg.norm(e1, axis=1)
    x1 = e1 / l1[:, None]
    nrm = np.cross(e1, c - a)
    area2 = np.linalg.norm(nrm, axis=1)
    y1 = np.cross(nrm / area2[:, None], x1)
    xs = np.stack([np.zeros(len(F)), l1, ((c - a) * x1).sum(1)], 1)
    ys = np.stack([np.zeros(len(F)), np.zeros(len(F)), ((c - a) * y1).sum(1)], 1)
    # W_j = (x_{j+2} - x_{j+1}) + i (y_{j+2} - y_{j+1}), residual sum_j W_j U_j / sqrt(2A)
    wr = (np.roll(xs, -2, 1) - np.roll(xs, -1, 1)) / np.sqrt(area2)[:, None]
    wi = (np.roll(ys, -2, 1) - np.roll(ys, -1, 1)) / np.sqrt(area2)[:, None]
    rows = np.arange(len(F))
    r_re = np.repeat(rows, 3)
    r_im = r_re + len(F)
    cols = F.ravel()
    # real: wr u - wi v ; imaginary: wi u + wr v   (unknowns [u; v])
    R = np.concatenate([r_re, r_re, r_im, r_im])
    C = np.concatenate([cols, cols + k, cols, cols + k])
    V = np.concatenate([wr.ravel(), -wi.ravel(), wi.ravel(), wr.ravel()])
    A = sp.csr_matrix((V, (R, C)), shape=(2 * len(F), 2 * k))
    pa, pb = pins
    fixed = np.array([pa, pb, pa + k, pb + k])
    vals = np.array([0.0, np.linalg.norm(P[pa] - P[pb]), 0.0, 0.0])
    free = np.setdiff1d(np.arange(2 * k), fixed)
    Af, Ap = A[:, free], A[:, fixed]
    x = spsolve((Af.T @ Af).tocsc(), -(Af.T @ (Ap @ vals)))
    sol = np.empty(2 * k)
    sol[free], sol[fixed] = x, vals
    uv = np.stack([sol[:k], sol[k:]], 1)
    if _signed_area(uv, F).sum() < 0:
        uv[:, 1] *= -1
    return uv


def _signed_area(uv, F):
    d1 = uv[F[:, 1]] - uv[F[:, 0]]
    d2 = uv[F[:, 2]] - uv[F[:, 0]]
    return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])


def _components(faces: np.ndarray, n: int) -> np.ndarray:
    """Connected component label of every face (through shared vertices)."""
    from scipy.sparse.csgraph import connected_components

    m = len(faces)
    A = sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), faces.ravel())), shape=(m, n))
    _, lab = connected_components(A @ A.T, directed=False)
    return lab


def _polygon_area(xy: np.ndarray) -> float:
    return 0.5 * float(np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1]))


def _ear_clip(xy: np.ndarray) -> np.ndarray:
    """Triangulate a simple polygon (counter-clockwise, (l, 2)) by ear clipping, the ear
    with the largest smallest angle first. Returns (l - 2, 3) counter-clockwise index triples."""
    idx = list(range(len(xy)))
    out = []

    def min_angle(a, b, c):
        ang = []
        for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
            u, v = q - p, r - p
            ang.append(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v) + 1e-300), -1, 1)))
        return min(ang)

    while len(idx) > 3:
        best, best_score = None, -1.0
        n = len(idx)
        rest = xy[idx]
        for p in range(n):
            i, j, k = idx[p - 1], idx[p], idx[(p + 1) % n]
            a, b, c = xy[i], xy[j], xy[k]
            cr = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            if cr <= 0:
                continue  # reflex (or flat) corner
            # no other polygon vertex inside the candidate ear
            d1 = (b[0] - a[0]) * (rest[:, 1] - a[1]) - (b[1] - a[1]) * (rest[:, 0] - a[0])
            d2 = (c[0] - b[0]) * (rest[:, 1] - b[1]) - (c[1] - b[1]) * (rest[:, 0] - b[0])
            d3 = (a[0] - c[0]) * (rest[:, 1] - c[1]) - (a[1] - c[1]) * (rest[:, 0] - c[0])
            inside = (d1 > 0) & (d2 > 0) & (d3 > 0)
            inside[[(p - 1) % n, p, (p + 1) % n]] = False
            if inside.any():
                continue
            score = min_angle(a, b, c)
            if score > best_score:
                best, best_score = p, score
        if best is None:  # numerically degenerate polygon: clip any corner
            best = 0
        out.append((idx[best - 1], idx[best], idx[(best + 1) % len(idx)]))
        idx.pop(best)
    out.append(tuple(idx))
    return np.asarray(out, np.int64)


def _grow(data: IctData, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """The narrow face crop grown by ``rings`` rings of face triangles, its largest piece:
    (verts (k,) ICT vertex ids, faces (m, 3) local ids)."""
    F = data.triangles[data.face_triangles]
    inside = np.zeros(data.n_face, bool)
    inside[: data.n_narrow] = True
    for _ in range(rings):
        inside[F[inside[F].any(1)].ravel()] = True
    Fg = F[inside[F].all(1)]
    verts, local = np.unique(Fg, return_inverse=True)
    lab = _components(local.reshape(-1, 3), len(verts))
    Fg = Fg[lab == np.bincount(lab).argmax()]
    verts, local = np.unique(Fg, return_inverse=True)
    return verts, local.reshape(-1, 3)


def _pins(P: np.ndarray, outer: np.ndarray) -> tuple[int, int]:
    po = P[outer]
    return int(outer[np.argmin(po[:, 0])]), int(outer[np.argmax(po[:, 0])])


@lru_cache(maxsize=2)
def _fill_triangles(data: IctData) -> np.ndarray:
    """(f, 3) ICT vertex ids of triangles closing the eye and mouth openings: each opening's
    rim ear-clipped in the conformal flattening of the narrow crop (one triangulation shared
    by every crop, so a point of the fill is the same anatomical point in every scan)."""
    verts, faces = _grow(data, 0)
    P = data.neutral[verts]
    loops = boundary_loops(faces)
    flat = _lscm(P, faces, _pins(P, loops[0]))
    areas = [abs(_polygon_area(flat[lp])) for lp in loops]
    outer = int(np.argmax(areas))
    out = []
    for i, lp in enumerate(loops):
        if i != outer:
            ccw = lp[::-1]  # holes run clockwise (surface on the left)
            out.append(verts[ccw[_ear_clip(flat[ccw])]])
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _rims(faces: np.ndarray, keep: np.ndarray) -> tuple[list, dict]:
    """Boundary loops of ``faces[keep]`` and the face (index into ``faces``) of each
    boundary edge."""
    sub = np.flatnonzero(keep)
    loops = boundary_loops(faces[sub])
    edge_face = {}
    for fi, f in zip(sub.tolist(), faces[sub].tolist()):
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edge_face.setdefault((min(a, b), max(a, b)), []).append(fi)
    return loops, {e: fs[0] for e, fs in edge_face.items() if len(fs) == 1}


@lru_cache(maxsize=8)
def _crop(data: IctData, rings: int) -> _Crop:
    """The narrow face crop grown by ``rings`` rings, its eye and mouth openings closed
    (:func:`_fill_triangles`), with the conformal flattening of the closed crop (robust: a
    disk); open scans sample only the surface triangles."""
    verts, faces = _grow(data, rings)
    extra = np.searchsorted(verts, _fill_triangles(data))
    is_fill = np.concatenate([np.zeros(len(faces), bool), np.ones(len(extra), bool)])
    faces = np.concatenate([faces, extra])
    P = data.neutral[verts]
    rims = {True: _rims(faces, np.ones(len(faces), bool)), False: _rims(faces, ~is_fill)}
    flat = _lscm(P, faces, _pins(P, rims[True][0][0]))
    area = 0.5 * np.linalg.norm(np.cross(P[faces[:, 1]] - P[faces[:, 0]], P[faces[:, 2]] - P[faces[:, 0]]), axis=1)
    return _Crop(faces, is_fill, verts, flat, rims, area, P)


def reference_triangles(data: IctData, *, fill: bool = True) -> np.ndarray:
    """(f, 3) ICT vertex ids of the reference surface of the ground truth: the face
    triangles, plus (``fill``) the triangles closing the eyes and mouth of filled scans."""
    F = data.triangles[data.face_triangles]
    return np.concatenate([F, _fill_triangles(data)]) if fill else F


# ---------------------------------------------------------------------------------------
# remeshing
# ---------------------------------------------------------------------------------------

def _boundary_samples(crop: _Crop, fill: bool, spacing: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Points every ~``spacing`` mm along each boundary loop: (face (b,), bary (b, 3))."""
    P = crop.P
    loops, edge_face = crop.rims[fill]
    faces, bary = [], []
    for loop in loops:
        a, b = loop, np.roll(loop, -1)
        seg = np.linalg.norm(P[b] - P[a], axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(3, int(round(cum[-1] / spacing)))
        s = (rng.uniform() + np.arange(n)) * cum[-1] / n
        e = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
        t = np.clip((s - cum[e]) / np.maximum(seg[e], 1e-12), 0.0, 1.0)
        for ei, ti in zip(e.tolist(), t.tolist()):
            va, vb = int(a[ei]), int(b[ei])
            fi = edge_face[(min(va, vb), max(va, vb))]
            w = np.zeros(3)
            corners = crop.faces[fi]
            w[np.flatnonzero(corners == va)[0]] += 1.0 - ti
            w[np.flatnonzero(corners == vb)[0]] += ti
            faces.append(fi)
            bary.append(w)
    return np.asarray(faces, np.int64), np.asarray(bary)


def _poisson_disk(points: np.ndarray, radius: float, n_forced: int) -> np.ndarray:
    """Greedy dart throwing in index order: the first ``n_forced`` points are always kept;
    a later point is kept if no kept point lies within ``radius``. Returns kept indices."""
    tree = cKDTree(points)
    pairs = tree.query_pairs(radius, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(len(points))
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    nb = sp.csr_matrix((np.ones(i.size, bool), (i, j)), shape=(len(points),) * 2)
    indptr, indices = nb.indptr, nb.indices
    blocked = np.zeros(len(points), bool)
    for s in range(n_forced):
        blocked[indices[indptr[s]:indptr[s + 1]]] = True
    kept = list(range(n_forced))
    for s in range(n_forced, len(points)):
        if not blocked[s]:
            kept.append(s)
            blocked[indices[indptr[s]:indptr[s + 1]]] = True
    return np.asarray(kept, np.int64)


def _inside_domain(q: np.ndarray, polys: list) -> np.ndarray:
    """Even-odd point-in-polygon test of (p, 2) points against all boundary loops."""
    inside = np.zeros(len(q), bool)
    for poly in polys:
        a, b = poly, np.roll(poly, -1, axis=0)
        for (ax, ay), (bx, by) in zip(a, b):
            cond = (ay > q[:, 1]) != (by > q[:, 1])
            with np.errstate(divide="ignore", invalid="ignore"):
                xc = ax + (q[:, 1] - ay) * (bx - ax) / (by - ay)
            inside ^= cond & (q[:, 0] < xc)
    return inside


def _clean_faces(faces: np.ndarray, n: int) -> np.ndarray:
    """Drop faces at non-manifold (bow-tie) vertices until there are none, then keep the
    largest connected piece."""
    from mmbuild.geometry.topology import boundary_edges

    for _ in range(10):
        be = boundary_edges(faces)
        deg = np.bincount(be[:, 0], minlength=n)
        bad = deg > 1  # two boundary arcs leave this vertex: a bow tie
        if not bad.any():
            break
        faces = faces[~bad[faces].any(1)]
    lab = _components(faces, n)
    return faces[lab == np.bincount(lab).argmax()]


#: Poisson-disk radius constant: dart throwing among 6x candidates keeps about
#: about 0.53 A / r^2 points on an area A (measured).
_PACKING = 0.53


def _in_triangles(q: np.ndarray, xy: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Mask of (p, 2) points inside any of the (t, 3) triangles over (k, 2) positions."""
    out = np.zeros(len(q), bool)
    for a, b, c in xy[tris]:
        d1 = (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])
        d2 = (c[0] - b[0]) * (q[:, 1] - b[1]) - (c[1] - b[1]) * (q[:, 0] - b[0])
        d3 = (a[0] - c[0]) * (q[:, 1] - c[1]) - (a[1] - c[1]) * (q[:, 0] - c[0])
        out |= ((d1 >= 0) & (d2 >= 0) & (d3 >= 0)) | ((d1 <= 0) & (d2 <= 0) & (d3 <= 0))
    return out


def _remesh(crop: _Crop, n_vertices: int, rng, keep_vertices: np.ndarray, fill: bool
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A fresh triangulation of the crop.

    Parameters
    ----------
    crop : _Crop
    n_vertices : int
        Target vertex count.
    rng : numpy Generator
    keep_vertices : (L,) int64
        Crop vertices that become scan vertices (the landmarks).
    fill : bool
        Sample the eye / mouth fill too (else leave the openings open).

    Returns
    -------
    face : (n,) int64
        Crop face holding each new vertex.
    bary : (n, 3) float64
        Its barycentric coordinates there.
    faces : (m, 3) int64
        The new triangles, counter-clockwise seen from outside.
    kept : (L,) int64
        The new vertex at each of ``keep_vertices`` (-1 should cleaning have dropped it).
    """
    P, F = crop.P, crop.faces
    w = crop.area if fill else np.where(crop.is_fill, 0.0, crop.area)
    r = float(np.sqrt(_PACKING * w.sum() / n_vertices))
    # forced points: the kept vertices (one-hot in a surface triangle using them), the rims
    surf = np.flatnonzero(~crop.is_fill)
    lf = np.empty(len(keep_vertices), np.int64)
    lb = np.zeros((len(keep_vertices), 3))
    for i, v in enumerate(keep_vertices.tolist()):
        fi = surf[np.flatnonzero((F[surf] == v).any(1))[0]]
        lf[i] = fi
        lb[i, np.flatnonzero(F[fi] == v)[0]] = 1.0
    bf, bb = _boundary_samples(crop, fill, r, rng)
    m = int(6 * n_vertices)
    cf = rng.choice(len(F), size=m, p=w / w.sum())
    su, v = np.sqrt(rng.uniform(size=m)), rng.uniform(size=m)
    cb = np.stack([1.0 - su, su * (1.0 - v), su * v], 1)
    face = np.concatenate([lf, bf, cf])
    bary = np.concatenate([lb, bb, cb])
    X = np.einsum("nj,njc->nc", bary, P[F[face]])
    kept = _poisson_disk(X, r, len(lf) + len(bf))
    face, bary, X = face[kept], bary[kept], X[kept]
    flat = np.einsum("nj,njc->nc", bary, crop.flat[F[face]])
    tri = Delaunay(flat).simplices.astype(np.int64)
    neg = _signed_area(flat, tri) < 0
    tri[neg] = tri[neg][:, [0, 2, 1]]
    cen = flat[tri].mean(1)
    ok = _inside_domain(cen, [crop.flat[loop] for loop in crop.rims[True][0]])
    if not fill:
        ok &= ~_in_triangles(cen, crop.flat, F[crop.is_fill])
    # an edge bridging a slit (lips, eye corners) is short in the flat domain but long on
    # the surface: compare its 3D length with its flat length times the local scale
    scale = np.sqrt(crop.area / np.maximum(_signed_area(crop.flat, F), 1e-12))[face]
    for j in range(3):
        a, b = tri[:, j], tri[:, (j + 1) % 3]
        l3 = np.linalg.norm(X[a] - X[b], axis=1)
        l2 = np.linalg.norm(flat[a] - flat[b], axis=1) * 0.5 * (scale[a] + scale[b])
        ok &= (l3 < 2.0 * l2 + 0.5 * r) & (l3 < 5.0 * r)
    faces = _clean_faces(tri[ok], len(X))
    used, faces = np.unique(faces, return_inverse=True)
    lm = np.arange(len(lf))                        # the forced landmark points come first
    pos = np.searchsorted(used, lm)
    lost = (pos >= len(used)) | (used[np.minimum(pos, len(used) - 1)] != lm)
    pos[lost] = -1
    return face[used], bary[used], faces.reshape(-1, 3), pos


# ---------------------------------------------------------------------------------------
# procedural albedo, a function of the point on the neutral mesh
# ---------------------------------------------------------------------------------------

def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _polyline_distance(q: np.ndarray, line: np.ndarray, *, closed: bool = False):
    """Distance of (p, d) points to a polyline (l, d), and the arclength fraction (0..1)
    of the closest point."""
    a = line if closed else line[:-1]
    b = np.roll(line, -1, axis=0) if closed else line[1:]
    seg = b - a
    L = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(L)])
    best = np.full(len(q), np.inf)
    frac = np.zeros(len(q))
    for k in range(len(a)):
        t = np.clip(((q - a[k]) @ seg[k]) / max(L[k] ** 2, 1e-12), 0.0, 1.0)
        d = np.linalg.norm(q - (a[k] + t[:, None] * seg[k]), axis=1)
        better = d < best
        best[better] = d[better]
        frac[better] = (cum[k] + t[better] * L[k]) / cum[-1]
    return best, frac


def _near(q: np.ndarray, line: np.ndarray, margin: float) -> np.ndarray:
    """Mask of points inside the bounding box of ``line`` grown by ``margin``."""
    lo, hi = line.min(0) - margin, line.max(0) + margin
    return ((q >= lo) & (q <= hi)).all(1)


def _in_polygon(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    return _inside_domain(q, [poly])


@dataclass(frozen=True, eq=False)
class _Palette:
    lm: np.ndarray            # (68, 3) neutral landmarks
    cheeks: np.ndarray        # (2, 3)
    waves: np.ndarray         # (w, 3) wave vectors (rad / mm)
    phases: np.ndarray        # (w,)
    amps: np.ndarray          # (w,)
    spots: np.ndarray         # (s, 3)
    spot_r: np.ndarray        # (s,)
    spot_dark: np.ndarray     # (s,)
    spot_tree: cKDTree
    tone: np.ndarray          # (3,) base skin colour
    brow: np.ndarray          # (3,) brow colour
    lips: float               # lip colour factor


@lru_cache(maxsize=64)
def _palette(data: IctData, variant: int | None = None) -> _Palette:
    # variant None: fixed (the texture is part of the anatomy); an int: one person's own skin
    # (tone, tone waves, pores, spots and brow / lip shading differ; eyes, brows and lips stay
    # on the same anatomy)
    rng = np.random.default_rng(68_2024 if variant is None else (68_2024, 1 + int(variant)))
    lm = data.neutral[data.landmarks68]
    cheeks = np.stack([(lm[2] + lm[31] + lm[41]) / 3.0, (lm[14] + lm[35] + lm[46]) / 3.0])
    dirs = rng.standard_normal((6, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    wavelengths = np.array([75.0, 45.0, 30.0, 4.7, 3.4, 2.5])   # tone variation, then pores
    amps = np.array([0.035, 0.025, 0.015, 0.014, 0.012, 0.01])
    if variant is not None:
        wavelengths = wavelengths * rng.uniform(0.8, 1.25, 6)
        amps = amps * rng.uniform(0.6, 1.5, 6)
    waves = dirs * (2 * np.pi / wavelengths)[:, None]
    # spots: uniform over the face surface
    F = data.triangles[data.face_triangles]
    P = data.neutral
    area = 0.5 * np.linalg.norm(np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]), axis=1)
    s = 700
    fi = rng.choice(len(F), size=s, p=area / area.sum())
    su, v = np.sqrt(rng.uniform(size=s)), rng.uniform(size=s)
    b = np.stack([1.0 - su, su * (1.0 - v), su * v], 1)
    spots = np.einsum("nj,njc->nc", b, P[F[fi]])
    phases = rng.uniform(0, 2 * np.pi, len(waves))
    spot_r, spot_dark = rng.uniform(0.6, 2.0, s), rng.uniform(0.12, 0.4, s)
    if variant is None:
        tone, brow, lips = np.array([0.80, 0.60, 0.49]), np.array([0.27, 0.18, 0.13]), 1.0
    else:
        tone = np.array([0.80, 0.60, 0.49]) * rng.uniform(0.75, 1.12) + rng.uniform(-0.04, 0.04, 3)
        brow = np.array([0.27, 0.18, 0.13]) * rng.uniform(0.5, 1.6)
        lips = rng.uniform(0.85, 1.1)
    return _Palette(lm, cheeks, waves, phases, amps, spots, spot_r, spot_dark, cKDTree(spots),
                    np.clip(tone, 0.3, 0.95), np.clip(brow, 0.05, 0.6), float(lips))


def ict_colour(data: IctData, points: np.ndarray, *, variant: int | None = None) -> np.ndarray:
    """Procedural albedo at points on (or within a fraction of a mm of) the neutral ICT face.

    Skin tone with smooth low-frequency variation and fine pores, redder cheeks and nose
    tip, dark brows along the brow landmarks, pink lips inside the outer lip contour, an
    eyeball (sclera, iris, pupil) inside each eye contour, a dark lash line on the eye
    contours with shadow around them, and 700 small fixed spots. Deterministic: the same
    anatomical point gets the same colour in every scan.

    Parameters
    ----------
    data : IctData
    points : (p, 3) float64
        Points on the neutral mesh, mm.
    variant : int, optional
        A person's own skin (:func:`make_ict_scan` ``texture_seed``): other tone, tone
        waves, pores and spots, darker or lighter brows and lips; None = the fixed albedo.

    Returns
    -------
    (p, 3) float32 RGB in [0, 1]
    """
    q = np.asarray(points, dtype=np.float64)
    pal = _palette(data, None if variant is None else int(variant))
    lm = pal.lm
    col = np.tile(pal.tone, (len(q), 1))
    wave = pal.amps * np.sin(q @ pal.waves.T + pal.phases)
    col *= (1.0 + wave.sum(1))[:, None]
    col[:, 0] += 0.8 * wave[:, 1] - 0.5 * wave[:, 2]  # the tone drifts redder / yellower too
    for c, rad, add in ((pal.cheeks[0], 18.0, 0.06), (pal.cheeks[1], 18.0, 0.06), (lm[30], 8.0, 0.05)):
        g = np.exp(-((q - c) ** 2).sum(1) / (2 * rad ** 2))
        col += g[:, None] * np.array([add, -0.3 * add, -0.25 * add])
    # eyes: shadow around, the eyeball (sclera, iris, pupil) inside the lid contour seen
    # from the front, a lash line on the contour
    for eye in (lm[36:42], lm[42:48]):
        sel = np.flatnonzero(_near(q, eye, 20.0))
        d, _ = _polyline_distance(q[sel], eye, closed=True)
        c = col[sel] * (1.0 - 0.14 * np.exp(-(d / 7.0) ** 2))[:, None]
        inner = _in_polygon(q[sel, :2], eye[:, :2]) & (q[sel, 2] < eye[:, 2].max() + 1.0)
        rho = np.linalg.norm(q[sel, :2] - eye[:, :2].mean(0), axis=1)
        ball = np.where((rho < 5.2)[:, None], np.where((rho < 2.0)[:, None], [0.05, 0.04, 0.04],
                                                        [0.36, 0.25, 0.16]), [0.90, 0.87, 0.84])
        c[inner] = ball[inner]
        w = _sigmoid((0.9 - d) / 0.25)[:, None]
        col[sel] = (1 - w) * c + w * np.array([0.13, 0.09, 0.08])
    # brows: a tube around the brow landmarks (1 mm up), thinning towards the temples
    for brow in (lm[17:22][::-1], lm[22:27]):  # inner end first
        line = brow + [0.0, 1.0, 0.0]
        sel = _near(q, line, 6.0)
        d, t = _polyline_distance(q[sel], line)
        hw = 3.8 - 1.8 * t
        w = 0.85 * _sigmoid((hw - d) / 0.45)[:, None]
        col[sel] = (1 - w) * col[sel] + w * pal.brow
    # lips: inside the outer contour in the frontal plane, in front of the teeth
    front = q[:, 2] > lm[48:68, 2].min() - 12.0
    for poly, rgb, soft in ((lm[48:60], (0.72, 0.37, 0.39), 0.6), (lm[60:68], (0.58, 0.27, 0.30), 0.4)):
        sel = np.flatnonzero(front & _near(q[:, :2], poly[:, :2], 4.0))
        xy = q[sel, :2]
        d, _ = _polyline_distance(xy, poly[:, :2], closed=True)
        sd = np.where(_in_polygon(xy, poly[:, :2]), d, -d)
        w = _sigmoid(sd / soft)[:, None]
        col[sel] = (1 - w) * col[sel] + w * np.clip(pal.lips * np.array(rgb), 0.0, 1.0)
    # spots
    d, j = pal.spot_tree.query(q, k=3, distance_upper_bound=2.0)
    shade = np.ones(len(q))
    for c in range(3):
        hit = np.isfinite(d[:, c])
        jj = j[hit, c]
        prof = np.clip(1.0 - (d[hit, c] / pal.spot_r[jj]) ** 2, 0.0, 1.0) ** 2
        shade[hit] *= 1.0 - pal.spot_dark[jj] * prof
    col *= shade[:, None]
    col[:, 2] *= 1.0 - 0.3 * (1.0 - shade)  # spots are brownish
    return np.clip(col, 0.0, 1.0).astype(np.float32)


def _rasterise(xy: np.ndarray, faces: np.ndarray, values: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of per-vertex values over triangles at integer pixel centres.

    Parameters
    ----------
    xy : (n, 2) float64
        Vertex positions in pixels (x = column, y = row; pixel centres at integers).
    faces : (m, 3) int64
    values : (n, c) float64
    shape : (H, W)

    Returns
    -------
    image : (H, W, c) float64 (NaN outside)
    mask : (H, W) bool
    """
    H, W = shape
    T = xy[faces]
    lo = np.ceil(T.min(1)).astype(np.int64)
    hi = np.floor(T.max(1)).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [W - 1, H - 1])
    w = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    h = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    cnt = w * h
    rep = np.repeat(np.arange(len(faces)), cnt)
    k = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    px = lo[rep, 0] + k % w[rep]
    py = lo[rep, 1] + k // w[rep]
    a, b, c = T[rep, 0], T[rep, 1], T[rep, 2]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    p = np.stack([px, py], 1).astype(np.float64)
    den = cross(b - a, c - a)
    good = np.abs(den) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = cross(p - a, c - a) / den
        l2 = cross(b - a, p - a) / den
        l0 = 1.0 - l1 - l2
    ins = good & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    f = faces[rep[ins]]
    val = (l0[ins, None] * values[f[:, 0]] + l1[ins, None] * values[f[:, 1]] + l2[ins, None] * values[f[:, 2]])
    img = np.full((H, W, values.shape[1]), np.nan)
    img[py[ins], px[ins]] = val
    mask = np.zeros((H, W), bool)
    mask[py[ins], px[ins]] = True
    return img, mask


def _atlas_uv(flat: np.ndarray, rng, size: int) -> np.ndarray:
    """The scan's flattening under a random rotation and mirror, fitted into the unit square
    (4 texels of margin), aspect kept."""
    th = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    uv = flat @ R.T
    if rng.uniform() < 0.5:
        uv[:, 0] *= -1
    lo, hi = uv.min(0), uv.max(0)
    pad = 4.0 / size
    s = (1.0 - 2 * pad) / (hi - lo).max()
    uv = (uv - lo) * s + pad
    return uv + (1.0 - 2 * pad - (hi - lo) * s) / 2  # centred


def _paint(data: IctData, uv: np.ndarray, faces: np.ndarray, neutral: np.ndarray, size: int,
           variant: int | None = None) -> np.ndarray:
    """(size, size, 3) float32 atlas: the albedo of the neutral point under each texel, with
    the nearest painted texel's colour outside the chart (a gutter for bilinear lookups)."""
    from scipy import ndimage

    xy = np.stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5], 1)
    pts, mask = _rasterise(xy, faces, neutral, (size, size))
    img = np.zeros((size, size, 3), np.float32)
    img[mask] = ict_colour(data, pts[mask], variant=variant)
    _, (ri, ci) = ndimage.distance_transform_edt(~mask, return_indices=True)
    return img[ri, ci]
