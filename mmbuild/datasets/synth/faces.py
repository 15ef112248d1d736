"""Synthetic face meshes: triangulation, UV atlases, poses, databases."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import Delaunay, cKDTree

from mmbuild.datasets.synth.surface import (_DEG, _MOUTH_S, LANDMARK_ST, N_EXPRESSION, N_IDENTITY, S_LIMIT, T_RANGE,
                                            _evaluate, _lens_half, _mouth_line, _pad, s_limit, surface_normals)
from mmbuild.datasets.synth.texture import _identity_texture_seed, texture_color
from mmbuild.mesh import TexturedMesh, vertex_normals

__all__ = ['SynthFace', 'inner_lip_lines', 'resolve_pose', 'random_identity', 'random_expression', 'random_pose', 'make_face', 'make_database']

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------
# per-scan meshing: a nearly isometric layout, sampled by a rotated, jittered lattice
# ---------------------------------------------------------------------------------------

class _Layout:
    """A 2D layout ``Z = (x, y)`` of the parameter domain that is close to isometric.

    Rows of constant ``t`` are laid out by 3D arc length: ``x = (q - 1/2) L(t)``, ``q``
    the fraction of the row's length to the left of the point and ``L`` the row's
    length (smoothed along ``t`` so that the layout's outline is a smooth curve);
    ``y`` advances by the median spacing of the rows in 3D. A uniform lattice in ``Z``
    is then a nearly uniform, nearly isotropic sampling of the surface, except where a
    row is locally much steeper than its median (the nose's underside, the lip crease,
    the chin's underside, an open mouth), which gets coarser, taller triangles - as a
    scanner would give. Built on an ``(na x nt)`` grid of the domain in ``(a, t)``,
    ``a = s / s_max(t)`` in [-1, 1]; :meth:`to_st` and :meth:`to_layout` are exact
    inverses.
    """

    def __init__(self, a, e, *, na=240, nt=220):
        self.na, self.nt = na, nt
        self.a_nodes = np.linspace(-1.0, 1.0, na + 1)
        self.t_nodes = np.linspace(T_RANGE[0], T_RANGE[1], nt + 1)
        A, T = np.meshgrid(self.a_nodes, self.t_nodes)
        S = A * s_limit(T)
        P = _evaluate(S.ravel(), T.ravel(), a, e).reshape(nt + 1, na + 1, 3)
        seg = np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1)                     # (nt+1, na)
        C = np.zeros((nt + 1, na + 1))
        C[:, 1:] = np.cumsum(seg, axis=1)
        L = C[:, -1].copy()
        self.C = C / L[:, None]
        rows_per_mm = nt / (T_RANGE[1] - T_RANGE[0])
        self.L = gaussian_filter1d(L, 12.0 * rows_per_mm, mode="nearest")
        p00, p10, p01, p11 = P[:-1, :-1], P[:-1, 1:], P[1:, :-1], P[1:, 1:]
        area = 0.5 * (np.linalg.norm(np.cross(p10 - p00, p11 - p00), axis=-1)
                      + np.linalg.norm(np.cross(p11 - p00, p01 - p00), axis=-1))   # (nt, na)
        gap = np.median(area / (0.5 * (seg[:-1] + seg[1:])), axis=1)              # row spacing
        self.y_nodes = np.concatenate([[0.0], np.cumsum(gap)])
        # area of the layout (mm^2), about the surface's area
        self.area = float(np.sum(0.5 * (self.L[:-1] + self.L[1:]) * np.diff(self.y_nodes)))

    def _row(self, t):
        f = (t - T_RANGE[0]) / (self.t_nodes[1] - self.t_nodes[0])
        j = np.clip(np.floor(f).astype(np.int64), 0, self.nt - 1)
        return j, np.clip(f - j, 0.0, 1.0)

    def half_width(self, y):
        """Half the row length at layout height ``y`` (the outline is ``x = +-half``)."""
        t = np.interp(y, self.y_nodes, self.t_nodes)
        j, w = self._row(t)
        return 0.5 * ((1 - w) * self.L[j] + w * self.L[j + 1])

    def to_st(self, Z):
        """(k, 2) layout points -> (k, 2) canonical ``st``."""
        x, y = Z[:, 0], Z[:, 1]
        t = np.interp(y, self.y_nodes, self.t_nodes)
        j, w = self._row(t)
        Lt = (1 - w) * self.L[j] + w * self.L[j + 1]
        q = np.clip(x / Lt + 0.5, 0.0, 1.0)
        C = self.C

        def cdf(i):
            return (1 - w) * C[j, i] + w * C[j + 1, i]

        lo = np.zeros(x.size, dtype=np.int64)      # invariant: cdf(lo) <= q < cdf(hi)
        hi = np.full(x.size, self.na, dtype=np.int64)
        while np.any(hi - lo > 1):
            mid = (lo + hi) // 2
            le = cdf(mid) <= q
            lo = np.where(le, mid, lo)
            hi = np.where(le, hi, mid)
        c0, c1 = cdf(lo), cdf(lo + 1)
        frac = np.clip((q - c0) / np.maximum(c1 - c0, 1e-300), 0.0, 1.0)
        a = self.a_nodes[lo] + frac * (self.a_nodes[1] - self.a_nodes[0])
        return np.stack([a * s_limit(t), t], axis=1)

    def to_layout(self, st):
        """(k, 2) canonical ``st`` (inside the domain) -> (k, 2) layout points."""
        s, t = st[:, 0], st[:, 1]
        j, w = self._row(t)
        a = np.clip(s / s_limit(t), -1.0, 1.0)
        fa = (a + 1.0) / (self.a_nodes[1] - self.a_nodes[0])
        i = np.clip(np.floor(fa).astype(np.int64), 0, self.na - 1)
        fi = fa - i
        q0 = (1 - fi) * self.C[j, i] + fi * self.C[j, i + 1]
        q1 = (1 - fi) * self.C[j + 1, i] + fi * self.C[j + 1, i + 1]
        q = (1 - w) * q0 + w * q1
        Lt = (1 - w) * self.L[j] + w * self.L[j + 1]
        y = np.interp(t, self.t_nodes, self.y_nodes)
        return np.stack([(q - 0.5) * Lt, y], axis=1)

    def outline(self):
        """Closed outline polygon (m, 2) of the layout, counter-clockwise."""
        y = self.y_nodes
        hw = 0.5 * self.L
        right = np.stack([hw, y], 1)
        left = np.stack([-hw, y], 1)[::-1]
        return np.concatenate([right, left])


def _resample_polyline(P, spacing, *, closed, phase=0.0):
    """Points along a polyline at (about) equal arc-length spacing."""
    Q = np.concatenate([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if closed:
        n = max(int(round(total / spacing)), 3)
        d = (phase + np.arange(n)) * (total / n)
    else:
        n = max(int(round(total / spacing)), 1)
        d = np.linspace(0.0, total, n + 1)
    out = np.empty((d.size, 2))
    for c in range(2):
        out[:, c] = np.interp(d, cum, Q[:, c])
    return out


def _lens_curves(n=600):
    """Upper and lower inner-lip lines (st), each (n, 2), from the right to the left corner."""
    s = _MOUTH_S * np.sin(np.linspace(-np.pi / 2, np.pi / 2, n))   # denser at the corners
    tm = _mouth_line(s)
    g = _lens_half(s)
    return np.stack([s, tm + g], 1), np.stack([s, tm - g], 1)


def inner_lip_lines(s: np.ndarray):
    """Heights ``t`` of the upper and lower inner lip lines at ``s`` (the mouth opening,
    whose inside :func:`make_face` removes with ``mouth_hole=True``).

    Parameters
    ----------
    s : (k,) float64
        Angles with ``|s| <=`` the inner mouth corner (``abs(LANDMARK_ST[60, 0])``).

    Returns
    -------
    t_upper, t_lower : (k,) float64
        Equal at the inner mouth corners.
    """
    s = np.asarray(s, dtype=np.float64)
    tm, g = _mouth_line(s), _lens_half(s)
    return tm + g, tm - g


def _in_lens(st):
    s, t = st[:, 0], st[:, 1]
    return (np.abs(s) < _MOUTH_S) & (np.abs(t - _mouth_line(s)) < _lens_half(s))


def _edge_problem(tri, n):
    """None if ``tri`` is an oriented 2-manifold (every directed edge used at most once,
    every undirected edge by at most two triangles), else a description."""
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key = np.sort(e[:, 0] * n + e[:, 1])
    if np.any(key[1:] == key[:-1]):
        return "a directed edge is used twice"
    und = np.sort(np.minimum(e[:, 0], e[:, 1]) * n + np.maximum(e[:, 0], e[:, 1]))
    if np.any(und[2:] == und[:-2]):
        return "an edge is shared by more than two triangles"
    return None


def _clean(tri, Zp, stp, layout, h, mouth_hole):
    """Drop triangles outside the outline, inside the mouth or of (near) zero area, and
    orient the rest counter-clockwise in the layout (= outward normals)."""
    d1 = Zp[tri[:, 1]] - Zp[tri[:, 0]]
    d2 = Zp[tri[:, 2]] - Zp[tri[:, 0]]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    cz = Zp[tri].mean(axis=1)
    ok = (np.abs(cross) > 2e-3 * h * h) & (np.abs(cz[:, 0]) < layout.half_width(cz[:, 1]) - 0.02 * h)
    if mouth_hole:
        ok &= ~_in_lens(stp[tri].mean(axis=1))
    tri, cross = tri[ok], cross[ok]
    flip = cross < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return tri


def _triangulate(layout, n_target, rng, *, mouth_hole):
    """Sample the layout with a jittered lattice and triangulate.

    The lattice's own triangles are used away from the outline and the mouth (with the
    jitter bounded, they are exactly the Delaunay triangles there); a Delaunay
    triangulation of a strip of points along those boundaries closes the mesh.

    Returns
    -------
    st : (n, 2) float64
    faces : (m, 3) int64, counter-clockwise in ``st`` (outward normals)
    """
    h = float(np.sqrt(2.0 * layout.area / (np.sqrt(3.0) * n_target)))
    ymax = float(layout.y_nodes[-1])
    hwmax = float(0.5 * layout.L.max())
    # randomly rotated and shifted triangular lattice covering the layout's bounding box
    th = rng.uniform(0.0, np.pi / 3)
    e1 = h * np.array([np.cos(th), np.sin(th)])
    e2 = h * np.array([np.cos(th + np.pi / 3), np.sin(th + np.pi / 3)])
    B = np.stack([e1, e2], 1)
    corners = np.array([[-hwmax, 0.0], [hwmax, 0.0], [hwmax, ymax], [-hwmax, ymax]])
    ij = np.linalg.solve(B, corners.T).T
    lo = np.floor(ij.min(0)).astype(np.int64) - 1
    hi = np.ceil(ij.max(0)).astype(np.int64) + 1
    ni, nj = hi - lo + 1
    I, J = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    Zall = np.stack([I.ravel(), J.ravel()], 1) @ B.T + rng.uniform(0.0, 1.0, 2) @ B.T
    inside = (Zall[:, 1] > 0.5 * h) & (Zall[:, 1] < ymax - 0.5 * h)
    inside[inside] = np.abs(Zall[inside, 0]) < layout.half_width(Zall[inside, 1]) - 0.5 * h
    lat = np.flatnonzero(inside)                    # lattice cells that carry a point
    Z = Zall[lat]
    # jitter, bounded by 0.15 h so that no Delaunay edge of the lattice can flip
    r = 0.15 * h * np.sqrt(rng.uniform(0, 1, len(Z)))
    phi = rng.uniform(0, 2 * np.pi, len(Z))
    Z = Z + np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    st_lat = layout.to_st(Z)

    outline = layout.outline()
    ring = _resample_polyline(outline, h, closed=True, phase=rng.uniform())
    st_ring = layout.to_st(ring)
    dense = [_resample_polyline(outline, 0.2 * h, closed=True)]
    extra_Z, extra_st = [ring], [st_ring]
    keep = np.ones(len(Z), dtype=bool)
    if mouth_hole:
        up, low = _lens_curves()
        up_Z, low_Z = layout.to_layout(up), layout.to_layout(low)
        dense += [up_Z, low_Z]
        keep &= ~_in_lens(st_lat)
        pts_u = _resample_polyline(up_Z, 0.75 * h, closed=False)
        pts_l = _resample_polyline(low_Z, 0.75 * h, closed=False)[1:-1]
        lens_Z = np.concatenate([pts_u, pts_l])
        # put the points exactly on the inner-lip lines (their st), corners shared
        ls = np.clip(layout.to_st(lens_Z)[:, 0], -_MOUTH_S, _MOUTH_S)
        side = np.concatenate([np.ones(len(pts_u)), -np.ones(len(pts_l))])
        lens_st = np.stack([ls, _mouth_line(ls) + side * _lens_half(ls)], 1)
        lens_st[0] = (-_MOUTH_S, _mouth_line(-_MOUTH_S))
        lens_st[len(pts_u) - 1] = (_MOUTH_S, _mouth_line(_MOUTH_S))
        lens_Z = layout.to_layout(lens_st)
        extra_Z.append(lens_Z)
        extra_st.append(lens_st)
    dist = cKDTree(np.concatenate(dense)).query(Z, k=1, distance_upper_bound=3.3 * h)[0]
    keep &= dist > 0.6 * h
    core = keep & (dist > 1.6 * h)
    buffer = core & (dist < 3.2 * h)

    # global point list: kept lattice points, then the ring and lens points
    n_lat = int(keep.sum())
    gid = np.full(len(Z), -1, dtype=np.int64)
    gid[keep] = np.arange(n_lat)
    Zp = np.concatenate([Z[keep]] + extra_Z)
    stp = np.concatenate([st_lat[keep]] + extra_st)
    n_pts = len(Zp)
    is_core = np.zeros(n_pts, dtype=bool)
    is_core[gid[core]] = True

    # lattice triangles among core points
    cell = np.full(ni * nj, -1, dtype=np.int64)
    cell[lat] = np.where(core, gid, -1)
    cell = cell.reshape(ni, nj)
    a_, b_, c_, d_ = cell[:-1, :-1], cell[1:, :-1], cell[:-1, 1:], cell[1:, 1:]
    t1 = np.stack([a_, b_, c_], -1).reshape(-1, 3)
    t2 = np.stack([b_, d_, c_], -1).reshape(-1, 3)
    lat_tri = np.concatenate([t1, t2])
    lat_tri = lat_tri[(lat_tri >= 0).all(1)]

    # Delaunay of the boundary strip (plus a buffer of core points)
    sub = np.concatenate([np.flatnonzero(~is_core), gid[buffer]])
    strip_tri = sub[Delaunay(Zp[sub]).simplices.astype(np.int64)]
    strip_tri = strip_tri[~is_core[strip_tri].all(1)]
    tri = _clean(np.concatenate([lat_tri, strip_tri]), Zp, stp, layout, h, mouth_hole)
    problem = _edge_problem(tri, n_pts)
    if problem is not None:   # not expected with the bounded jitter; be safe anyway
        log.debug("lattice + strip triangulation failed (%s); using a full Delaunay", problem)
        tri = _clean(Delaunay(Zp).simplices.astype(np.int64), Zp, stp, layout, h, mouth_hole)
    used = np.zeros(n_pts, dtype=bool)
    used[tri.ravel()] = True
    remap = np.cumsum(used) - 1
    return stp[used], remap[tri]


# ---------------------------------------------------------------------------------------
# texture atlases
# ---------------------------------------------------------------------------------------

_ST_BOX = np.array([[-S_LIMIT, T_RANGE[0]], [S_LIMIT, T_RANGE[1]]])
_ATLAS_MARGIN = 0.01


def _contiguous_uv(st):
    """uv of the contiguous atlas: an affine image of the st bounding box."""
    lo, hi = _ST_BOX
    return _ATLAS_MARGIN + (1 - 2 * _ATLAS_MARGIN) * (st - lo) / (hi - lo)


def _pixel_uv(size):
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    return np.stack([(j + 0.5) / size, 1.0 - (i + 0.5) / size], -1).reshape(-1, 2)


def _paint_contiguous(size, colour):
    uv = _pixel_uv(size)
    lo, hi = _ST_BOX
    st = lo + (uv - _ATLAS_MARGIN) / (1 - 2 * _ATLAS_MARGIN) * (hi - lo)
    return colour(st).reshape(size, size, 3)


# the 8 symmetries of the unit square, as (swap, flip_a, flip_b) acting on local (a, b)
def _d4(ab, k):
    a, b = ab[:, 0], ab[:, 1]
    if k & 4:
        a, b = b, a
    if k & 1:
        a = 1.0 - a
    if k & 2:
        b = 1.0 - b
    return np.stack([a, b], 1)


def _d4_inv(ab, k):
    a, b = ab[:, 0], ab[:, 1]
    if k & 2:
        b = 1.0 - b
    if k & 1:
        a = 1.0 - a
    if k & 4:
        a, b = b, a
    return np.stack([a, b], 1)


class _ShuffledAtlas:
    """The st box cut into a grid of charts, each placed (with a gutter of its own
    surroundings) into a cell of the atlas under a random permutation, rotation and flip."""

    def __init__(self, rng, st, faces, size):
        nc, nr = [(2, 2), (3, 2), (2, 3), (4, 2)][rng.integers(4)]
        lo, hi = _ST_BOX
        cuts_s = np.linspace(lo[0], hi[0], nc + 1)
        cuts_t = np.linspace(lo[1], hi[1], nr + 1)
        cuts_s[1:-1] += rng.uniform(-0.15, 0.15, nc - 1) * (hi[0] - lo[0]) / nc
        cuts_t[1:-1] += rng.uniform(-0.15, 0.15, nr - 1) * (hi[1] - lo[1]) / nr
        self.cuts_s, self.cuts_t = cuts_s, cuts_t
        self.n = nc * nr
        # each triangle belongs to the chart holding its centroid
        cen = st[faces].mean(axis=1)
        ci = np.clip(np.searchsorted(cuts_s, cen[:, 0]) - 1, 0, nc - 1)
        cj = np.clip(np.searchsorted(cuts_t, cen[:, 1]) - 1, 0, nr - 1)
        self.face_chart = ci * nr + cj
        self.rect = np.array([[cuts_s[i], cuts_t[j], cuts_s[i + 1], cuts_t[j + 1]]
                              for i in range(nc) for j in range(nr)])
        # gutter: the farthest any corner of a chart's triangles reaches outside the chart
        corner = st[faces]                                   # (m, 3, 2)
        r = self.rect[self.face_chart]                       # (m, 4)
        over_s = np.maximum(r[:, None, 0] - corner[..., 0], corner[..., 0] - r[:, None, 2]).max()
        over_t = np.maximum(r[:, None, 1] - corner[..., 1], corner[..., 1] - r[:, None, 3]).max()
        self.gut = np.array([max(over_s, 0.0) * 1.1 + 0.01, max(over_t, 0.0) * 1.1 + 1.0])
        # cells of the atlas: a near-square grid, charts shuffled over them
        gc = int(np.ceil(np.sqrt(self.n)))
        gr = int(np.ceil(self.n / gc))
        self.grid = (gc, gr)
        self.cell_of = rng.permutation(gc * gr)[: self.n]
        self.sym = rng.integers(0, 8, self.n)
        self.pad = 2.0 / size                                # px of empty border per cell
        self.size = size

    def _cell_box(self, c):
        gc, gr = self.grid
        cx, cy = self.cell_of[c] % gc, self.cell_of[c] // gc
        w, hgt = 1.0 / gc, 1.0 / gr
        return np.array([cx * w + self.pad, cy * hgt + self.pad, (cx + 1) * w - self.pad,
                         (cy + 1) * hgt - self.pad])

    def _local(self, c, st):
        r = self.rect[c]
        lo = r[:2] - self.gut
        hi = r[2:] + self.gut
        return (st - lo) / (hi - lo)

    def uv(self, st, faces):
        """Per-corner texture coordinates; (uv (t, 2), faces_uv (m, 3))."""
        key = faces * self.n + self.face_chart[:, None]       # (vertex, chart) pairs
        uniq, inv = np.unique(key.ravel(), return_inverse=True)
        vert, chart = uniq // self.n, uniq % self.n
        uv = np.empty((len(uniq), 2))
        for c in range(self.n):
            sel = chart == c
            ab = _d4(self._local(c, st[vert[sel]]), self.sym[c])
            box = self._cell_box(c)
            uv[sel] = box[:2] + ab * (box[2:] - box[:2])
        return uv, inv.reshape(faces.shape).astype(np.int64)

    def paint(self, colour, background=(0.25, 0.25, 0.25)):
        size = self.size
        uv = _pixel_uv(size)
        img = np.empty((size * size, 3), dtype=np.float32)
        img[:] = background
        gc, gr = self.grid
        cell = (np.minimum((uv[:, 0] * gc).astype(int), gc - 1)
                + gc * np.minimum((uv[:, 1] * gr).astype(int), gr - 1))
        for c in range(self.n):
            sel = np.flatnonzero(cell == self.cell_of[c])
            box = self._cell_box(c)
            # the whole cell, its padding included, shows the chart (extended beyond its
            # gutter), so bilinear lookups near the chart's edge read the right colours
            ab = (uv[sel] - box[:2]) / (box[2:] - box[:2])
            loc = _d4_inv(ab, self.sym[c])
            r = self.rect[c]
            lo, hi = r[:2] - self.gut, r[2:] + self.gut
            img[sel] = colour(lo + loc * (hi - lo))
        return img.reshape(size, size, 3)


# ---------------------------------------------------------------------------------------
# faces and databases
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SynthFace:
    """A synthetic scan and its ground truth.

    Attributes
    ----------
    mesh : TexturedMesh
        The posed scan (vertices, faces, texture atlas, 68 landmarks), ``source="<synthetic>"``.
    st : (n, 2) float64
        Canonical coordinates of every scan vertex: the ground-truth correspondence
        (vertices of two scans with equal ``st`` are the same anatomical point).
    identity : (N_IDENTITY,) float64
    expression : (N_EXPRESSION,) float64
    rotation : (3, 3) float64
    translation : (3,) float64
        The pose: ``scan = rotation @ canonical + translation``.
    landmark_st : (68, 2) float64
        Canonical coordinates of the landmarks (:data:`LANDMARK_ST`).
    """

    mesh: TexturedMesh
    st: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    landmark_st: np.ndarray

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """Undo the pose: (k, 3) scan-frame points -> (k, 3) canonical frame."""
        p = np.asarray(points, dtype=np.float64)
        return (p - self.translation) @ self.rotation


def _rotation(yaw, pitch, roll):
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def random_pose(rng: np.random.Generator, *, max_yaw=30.0, max_pitch=15.0, max_roll=15.0,
                max_shift=100.0):
    """A random rigid pose: uniform yaw / pitch / roll (degrees) and a shift of uniform
    length up to ``max_shift`` mm in a uniform direction.

    Returns
    -------
    rotation : (3, 3) float64
    translation : (3,) float64
    """
    ang = rng.uniform(-1, 1, 3) * np.array([max_yaw, max_pitch, max_roll]) * _DEG
    d = rng.standard_normal(3)
    d /= np.linalg.norm(d)
    return _rotation(*ang), d * rng.uniform(0.0, max_shift)


def random_identity(rng: np.random.Generator, *, scale: float = 1.0) -> np.ndarray:
    """(N_IDENTITY,) identity coefficients ~ N(0, scale^2)."""
    return scale * rng.standard_normal(N_IDENTITY)


def random_expression(rng: np.random.Generator, *, p_active: float = 0.5) -> np.ndarray:
    """(N_EXPRESSION,) expression weights: each active with probability ``p_active``,
    with a uniform weight in [0, 1]."""
    return rng.uniform(0.0, 1.0, N_EXPRESSION) * (rng.uniform(size=N_EXPRESSION) < p_active)


def resolve_pose(pose, rng: np.random.Generator):
    """A pose argument as ``(rotation (3, 3), translation (3,))`` float64.

    ``None``: the identity; ``"random"``: :func:`random_pose` from ``rng``; a
    ``(rotation, translation)`` pair is checked (shapes, proper rotation).
    """
    if pose is None:
        return np.eye(3), np.zeros(3)
    if isinstance(pose, str):
        if pose != "random":
            raise ValueError(f"pose must be None, 'random' or a (rotation, translation) tuple, got {pose!r}")
        return random_pose(rng)
    try:
        R, t = pose
    except (TypeError, ValueError):
        raise ValueError("pose must be None, 'random' or a (rotation, translation) tuple") from None
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"pose rotation must have shape (3, 3) and translation (3,), got {R.shape} "
                         f"and {t.shape}")
    if not (np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
        raise ValueError("pose rotation must be a proper rotation matrix (orthonormal, det +1)")
    return R, t


def make_face(*, identity=None, expression=None, n_vertices: int = 30000, mouth_hole: bool = False,
              noise_mm: float = 0.0, pose=None, seed=None, texture_size: int = 1024,
              atlas: str = "contiguous", texture_seed: int | None = None,
              name: str = "synth") -> SynthFace:
    """Make one synthetic textured scan with known ground-truth correspondence.

    The surface is sampled afresh for every scan: a randomly rotated, shifted and
    jittered triangular lattice, laid out nearly isometrically over the (neutral) 3D
    surface and triangulated, so scans differ in topology and vertex placement. The
    density follows the neutral face: an expression stretches the mesh like skin (an
    open mouth without ``mouth_hole`` is spanned by a few large triangles).

    Parameters
    ----------
    identity : (<= N_IDENTITY,) float64, optional
        Identity coefficients (~ N(0, 1)); None = the mean face.
    expression : (<= N_EXPRESSION,) float64, optional
        Expression weights in [0, 1] (:data:`EXPRESSION_NAMES`); None = neutral.
    n_vertices : int
        Target vertex count (the result is within a few percent).
    mouth_hole : bool
        Cut the mouth open along the inner lip lines (a second boundary loop).
    noise_mm : float
        Standard deviation of Gaussian displacement along the vertex normals (also
        applied to the landmarks, along the surface normal).
    pose : None, "random" or (rotation (3, 3), translation (3,))
        Rigid motion applied to the scan: ``scan = R @ canonical + t``. "random": up to
        +-30 deg yaw, +-15 deg pitch and roll, up to 100 mm shift.
    seed : int or numpy Generator, optional
        Everything random about the scan. The sampling, pose, noise and atlas layout
        draw from independent streams, so e.g. the same seed with and without a pose
        gives the same mesh, moved.
    texture_size : int
        Side of the square texture atlas in pixels.
    atlas : "contiguous" or "shuffled"
        "contiguous": ``uv`` is an affine image of ``st``, one uv per vertex.
        "shuffled": the face is cut into 4-8 rectangular charts placed in the atlas
        shuffled, rotated and flipped (triangles on chart boundaries get their own
        uv entries), like a photographic texture atlas.
    texture_seed : int, optional
        Seed of the skin detail (see :func:`texture_color`); default from ``identity``.
    name : str
        ``mesh.name``.

    Returns
    -------
    SynthFace
    """
    if not isinstance(n_vertices, (int, np.integer)) or n_vertices < 500:
        raise ValueError(f"n_vertices must be an integer >= 500, got {n_vertices!r}")
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise ValueError(f"noise_mm must be >= 0, got {noise_mm!r}")
    if atlas not in ("contiguous", "shuffled"):
        raise ValueError(f"atlas must be 'contiguous' or 'shuffled', got {atlas!r}")
    if not isinstance(texture_size, (int, np.integer)) or not 16 <= texture_size <= 16384:
        raise ValueError(f"texture_size must be an integer in [16, 16384], got {texture_size!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    # independent streams: switching pose, noise or atlas on or off keeps the meshing
    rng_mesh, rng_pose, rng_noise, rng_atlas = rng.spawn(4)
    a = _pad(identity, N_IDENTITY, "identity")
    e = _pad(expression, N_EXPRESSION, "expression")
    if (e < 0).any() or (e > 1).any():
        raise ValueError(f"expression weights must lie in [0, 1], got {e.tolist()}")
    R, t = resolve_pose(pose, rng_pose)

    # the sampling density follows the neutral face: an open mouth or a smile stretches
    # the mesh like skin (the mouth's membrane gets few, large triangles)
    layout = _Layout(a, np.zeros(N_EXPRESSION))
    st, faces = _triangulate(layout, int(n_vertices), rng_mesh, mouth_hole=mouth_hole)
    # scans list vertices and triangles in no particular order
    perm = rng_mesh.permutation(len(st))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    st = st[perm]
    faces = inv[faces][rng_mesh.permutation(len(faces))]
    verts = _evaluate(st[:, 0], st[:, 1], a, e)
    lm = _evaluate(LANDMARK_ST[:, 0], LANDMARK_ST[:, 1], a, e)
    if noise_mm > 0:
        verts = verts + rng_noise.normal(0.0, noise_mm, len(verts))[:, None] * vertex_normals(verts, faces)
        lm_n = surface_normals(LANDMARK_ST, identity=a, expression=e)
        lm = lm + rng_noise.normal(0.0, noise_mm, 68)[:, None] * lm_n

    tex_seed = _identity_texture_seed(a) if texture_seed is None else int(texture_seed)
    colour = lambda q: texture_color(q, identity=a, texture_seed=tex_seed)  # noqa: E731
    if atlas == "contiguous":
        uv = _contiguous_uv(st)
        faces_uv = faces.copy()
        image = _paint_contiguous(texture_size, colour)
    else:
        sh = _ShuffledAtlas(rng_atlas, st, faces, texture_size)
        uv, faces_uv = sh.uv(st, faces)
        image = sh.paint(colour)

    mesh = TexturedMesh(vertices=verts @ R.T + t, faces=faces, uv=uv, faces_uv=faces_uv,
                        texture=image, landmarks=lm @ R.T + t, name=name, source="<synthetic>")
    log.debug("synthetic face %s: %d vertices, %d faces, atlas %s", name, len(verts), len(faces), atlas)
    return SynthFace(mesh=mesh, st=st, identity=a, expression=e, rotation=R, translation=t,
                     landmark_st=LANDMARK_ST.copy())


def make_database(n: int, *, seed=0, expressions: bool = False, identity_scale: float = 1.0,
                  **kw) -> list[SynthFace]:
    """``n`` synthetic scans of different random people, each remeshed independently.

    Parameters
    ----------
    n : int
    seed : int
        Seeds identities, expressions and every scan (reproducible).
    expressions : bool
        Give each face a random expression (:func:`random_expression`); else neutral.
    identity_scale : float
        Standard deviation of the identity coefficients.
    **kw
        Passed to :func:`make_face` (``n_vertices``, ``mouth_hole``, ``noise_mm``,
        ``pose``, ``atlas``, ``texture_size``...).

    Returns
    -------
    list of SynthFace
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    children = np.random.SeedSequence(seed).spawn(n)
    out = []
    for i, child in enumerate(children):
        rng = np.random.default_rng(child)
        ident = random_identity(rng, scale=identity_scale)
        expr = random_expression(rng) if expressions else None
        out.append(make_face(identity=ident, expression=expr, seed=rng, name=f"synth_{i:03d}", **kw))
    return out
