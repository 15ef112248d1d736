"""ICT-FaceKit samples as "scans" with known dense correspondence (test and benchmark helper).

Not part of the library. Reads the ICT-FaceKit "Face Model Light" (USC ICT Vision and
Graphics Lab, MIT licence; ``../shared/data/ict-facekit``) and turns model samples into
scans a builder has never seen the topology of:

1. **crop**: the ICT narrow face crop (forehead to under the chin, sideburn to sideburn)
   grown by 0-2 rings of the surrounding face mesh, per seed; the eye and mouth openings of
   the ICT mesh are closed by fixed triangles spanning their rims (a scanner sees eyeballs
   and closed lips; ``fill_holes=False`` leaves them open);
2. **flatten**: a least-squares conformal map (LSCM, Lévy et al. 2002) of the closed crop,
   computed once per crop (the artist UVs of ICT are far from conformal in the nostrils,
   inner lips and eyelids, which would make slivers);
3. **remesh**: a Poisson-disk sample of the *neutral* surface (dart throwing among uniform
   area samples, radius set by the requested vertex count) plus points resampled along
   every boundary loop, Delaunay-triangulated in the flat domain; triangles outside the
   domain or bridging a fold (long in 3D, short in the flat domain) are dropped. Every new
   vertex is ``(ICT triangle, barycentrics)``, so any identity / expression is evaluated
   exactly (on the Phong tessellation of the ICT mesh, so the scan has no facet creases)
   and the vertex's anatomical point is known;
4. **scan**: positions of the requested identity and expression (mm), optional holes,
   Gaussian noise along the normals and a random rigid pose; 68 landmarks = the posed ICT
   ``landmarks68`` vertices (each is sampled as a scan vertex, so the landmarks lie on the
   scan and share its noise), optionally with detector noise along the surface;
5. **texture**: a procedural albedo that is a function of the point on the *neutral* mesh
   (:func:`ict_colour`: skin with smooth tone variation, redder cheeks and nose, dark
   brows, pink lips, eyeballs, lash lines and shadow around the eyes, small fixed spots and
   fine pores), painted into an atlas laid out by the scan's own flattening under a random
   rotation / mirror.

The ground truth of a scan (:class:`IctTruth`) maps each scan vertex to its anatomical
point: ``neutral`` (n, 3), the point on the neutral ICT surface, passed to
:func:`mmbuild.build.pipeline.build` as the attributes ``gt_x, gt_y, gt_z``.
:func:`correspondence_error` and :func:`true_identity_basis` evaluate a build against it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve
from scipy.spatial import Delaunay, cKDTree

from mmbuild.geometry.topology import boundary_loops
from mmbuild.mesh import TexturedMesh, vertex_normals
from mmbuild.datasets.metrics import correspondence_spread, similarity_directions
from mmbuild.datasets.synth.faces import resolve_pose

__all__ = [
    "DATA_DIR",
    "DEFAULT",
    "GT_NAMES",
    "IctData",
    "IctTruth",
    "load_ict",
    "random_identity",
    "ict_colour",
    "make_ict_scan",
    "make_ict_database",
    "ground_truth_points",
    "correspondence_error",
    "anatomical_points",
    "reference_triangles",
    "project_to_reference",
    "true_identity_basis",
    "learned_basis",
]

#: ``$MMBUILD_SHARED_DATA/ict-facekit`` when that variable is set, else the checkout's
#: ``../shared/data/ict-facekit`` (beside the repository root)
DATA_DIR = Path(os.environ.get("MMBUILD_SHARED_DATA") or Path(__file__).resolve().parents[3] / "shared" / "data") \
    / "ict-facekit"
DEFAULT = DATA_DIR / "ict_facekit_light.npz"
GT_NAMES = ("gt_x", "gt_y", "gt_z")
_CM = 10.0  # the npz is in centimetres


# ---------------------------------------------------------------------------------------
# the data
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class IctData:
    """ICT-FaceKit light, in millimetres (all arrays read-only).

    Attributes
    ----------
    neutral : (V, 3) float64
        The mean neutral head (V = 26719).
    identities : (100, V, 3) float32
        Absolute shapes ``neutral + 1 sigma * PC_i`` (weights ~ N(0, 1)).
    expressions : (53, V, 3) float32
        Absolute expression shapes (weights in [0, 1]).
    expression_names : tuple of str
    triangles : (F, 3) int64
    uv : (T, 2) float64
    triangles_uv : (F, 3) int64
    landmarks68 : (68,) int64
        Vertex ids of the iBUG 68 landmarks.
    n_face, n_narrow : int
        Vertices ``0 .. n_face - 1`` are the face, ``0 .. n_narrow - 1`` the narrow face crop.
    source : str
    """

    neutral: np.ndarray
    identities: np.ndarray
    expressions: np.ndarray
    expression_names: tuple
    triangles: np.ndarray
    uv: np.ndarray
    triangles_uv: np.ndarray
    landmarks68: np.ndarray
    n_face: int
    n_narrow: int
    source: str

    @property
    def n_identity(self) -> int:
        return int(self.identities.shape[0])

    @property
    def n_expression(self) -> int:
        return int(self.expressions.shape[0])

    @property
    def face_triangles(self) -> np.ndarray:
        """(f,) int64 ids of the triangles with every corner a face vertex."""
        return np.flatnonzero((self.triangles < self.n_face).all(1))

    def weights(self, identity=None, expression=None) -> tuple[np.ndarray, np.ndarray]:
        """Validated full-length weights: ``(n_identity,)`` and ``(n_expression,)`` float64.

        ``identity``: up to 100 weights (the rest 0), None = the mean face. ``expression``:
        up to 53 weights, or a dict ``{name: weight}``, None = neutral.
        """
        a = np.zeros(self.n_identity)
        if identity is not None:
            w = np.asarray(identity, dtype=np.float64).ravel()
            if w.size > self.n_identity or not np.isfinite(w).all():
                raise ValueError(f"identity must hold at most {self.n_identity} finite weights, got {w.size}")
            a[: w.size] = w
        b = np.zeros(self.n_expression)
        if isinstance(expression, dict):
            for name, w in expression.items():
                if name not in self.expression_names:
                    raise ValueError(f"unknown expression {name!r}; known: {list(self.expression_names)}")
                b[self.expression_names.index(name)] = float(w)
        elif expression is not None:
            w = np.asarray(expression, dtype=np.float64).ravel()
            if w.size > self.n_expression or not np.isfinite(w).all():
                raise ValueError(f"expression must hold at most {self.n_expression} finite weights, got {w.size}")
            b[: w.size] = w
        return a, b

    def shape(self, identity=None, expression=None, *, vertices=None) -> np.ndarray:
        """``neutral + sum a_i (identities[i] - neutral) + sum b_k (expressions[k] - neutral)``.

        Parameters
        ----------
        identity, expression : see :meth:`weights`
        vertices : (k,) int64, optional
            Evaluate only these vertices (default: all V).

        Returns
        -------
        (k, 3) float64, millimetres
        """
        a, b = self.weights(identity, expression)
        idx = np.arange(self.neutral.shape[0]) if vertices is None else np.asarray(vertices, dtype=np.int64)
        n = self.neutral[idx]
        out = n.copy()
        for w, stack in ((a, self.identities), (b, self.expressions)):
            nz = np.flatnonzero(w)
            if nz.size:
                out += np.tensordot(w[nz], stack[np.ix_(nz, idx)].astype(np.float64), axes=1) - w[nz].sum() * n
        return out

    def identity_directions(self, k: int | None = None, *, vertices=None) -> np.ndarray:
        """(k, n, 3) float64 identity deltas ``identities[i] - neutral`` (mm per unit weight)."""
        k = self.n_identity if k is None else int(k)
        idx = slice(None) if vertices is None else np.asarray(vertices, dtype=np.int64)
        return self.identities[:k][:, idx].astype(np.float64) - self.neutral[idx][None]


def _readonly(a):
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@lru_cache(maxsize=2)
def _load(path: str) -> IctData:
    with np.load(path, allow_pickle=False) as z:
        neutral = z["neutral"].astype(np.float64) * _CM
        ids = z["identities"].astype(np.float32) * np.float32(_CM)
        exps = z["expressions"].astype(np.float32) * np.float32(_CM)
        names = tuple(str(s) for s in z["expression_names"])
        tri = z["triangles"].astype(np.int64)
        uv = z["uv"].astype(np.float64)
        tuv = z["triangles_uv"].astype(np.int64)
        lm = z["landmarks68"].astype(np.int64)
        n_face = int(z["face_vertex_range"][1])
        n_narrow = int(z["narrow_face_vertex_range"][1])
    return IctData(_readonly(neutral), _readonly(ids), _readonly(exps), names, _readonly(tri), _readonly(uv),
                   _readonly(tuv), _readonly(lm), n_face, n_narrow, str(path))


def load_ict(path=DEFAULT) -> IctData:
    """Load ICT-FaceKit light (``np.load(allow_pickle=False)``), converted to millimetres.

    Loaded once per path and process (the arrays are read-only).

    Raises
    ------
    FileNotFoundError
        When the file is absent.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ICT-FaceKit data not found (see ../shared/data/README.md)")
    return _load(str(path.resolve()))


def random_identity(rng, *, scale: float = 1.0, k: int = 100) -> np.ndarray:
    """(100,) identity weights: the first ``k`` ~ N(0, scale^2), the rest 0."""
    rng = np.random.default_rng(rng)
    a = np.zeros(100)
    a[:k] = scale * rng.standard_normal(k)
    return a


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


# ---------------------------------------------------------------------------------------
# scans
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class IctTruth:
    """Ground truth of an ICT scan.

    Attributes
    ----------
    corners : (n, 3) int64
        ICT vertex ids of the triangle holding each scan vertex (an ICT triangle, or one
        of the triangles closing the eyes and mouth: :func:`reference_triangles`).
    bary : (n, 3) float64
        Barycentric coordinates of the vertex there (with ``corners``: the vertex's
        anatomical label, the same in every shape).
    neutral : (n, 3) float64
        The vertex's anatomical point: its position on the (Phong-tessellated) neutral ICT
        surface (mm).
    on_surface : (n,) bool
        False for vertices of the eye / mouth fill (not on the ICT surface).
    identity : (100,) float64
    expression : (53,) float64
    rotation : (3, 3) float64
    translation : (3,) float64
        The pose: ``scan = rotation @ model + translation``.
    """

    corners: np.ndarray
    bary: np.ndarray
    neutral: np.ndarray
    on_surface: np.ndarray
    identity: np.ndarray
    expression: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray

    def attributes(self) -> dict:
        """``{"gt_x", "gt_y", "gt_z"}``: the neutral-mesh point of every vertex, for build()."""
        return {k: self.neutral[:, c].copy() for c, k in enumerate(GT_NAMES)}

    def to_model_frame(self, points: np.ndarray) -> np.ndarray:
        """Undo the pose: (k, 3) scan-frame points -> ICT model frame (mm)."""
        return (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation


def _phong(bary: np.ndarray, corners: np.ndarray, S: np.ndarray, N: np.ndarray, *,
           alpha: float = 0.75, mask: np.ndarray | None = None) -> np.ndarray:
    """Phong tessellation (Boubekeur & Alexa 2008) of a triangle mesh at barycentric points:
    the linear point blended with the barycentric mean of its projections onto the corners'
    tangent planes, so a scan of the piecewise-flat ICT mesh has no facet creases.

    Parameters
    ----------
    bary : (n, 3) float64
    corners : (n, 3) int64
        Vertex ids (into ``S`` and ``N``) of the triangle holding each point.
    S : (k, 3) float64
        Mesh vertex positions.
    N : (k, 3) float64
        Unit vertex normals.

    alpha : float
        Blend weight (3/4 as recommended by the authors).
    mask : (n,) bool, optional
        Points to tessellate; the others stay on the flat triangle.

    Returns
    -------
    (n, 3) float64
        Equal to the vertex itself at a corner (bary one-hot).
    """
    C, Nc = S[corners], N[corners]                                 # (n, 3, 3)
    p = np.einsum("nj,njc->nc", bary, C)
    proj = p[:, None, :] - ((p[:, None, :] - C) * Nc).sum(-1, keepdims=True) * Nc
    q = (1.0 - alpha) * p + alpha * np.einsum("nj,njc->nc", bary, proj)
    return q if mask is None else np.where(np.asarray(mask, bool)[:, None], q, p)


def make_ict_scan(data: IctData, *, identity=None, expression=None, n_vertices: int = 15000,
                  noise_mm: float = 0.0, landmark_noise_mm: float = 0.0, pose="random", seed=None,
                  rings: int | None = None, fill_holes: bool = True, n_holes: int = 0,
                  texture_size: int = 1024, texture_seed: int | None = None, landmark_snap: bool = False,
                  name: str = "ict") -> tuple[TexturedMesh, IctTruth]:
    """A textured, landmarked "scan" of an ICT-FaceKit sample, freshly remeshed.

    Parameters
    ----------
    data : IctData
    identity : (<= 100,) float64, optional
        Identity weights (~ N(0, 1) per person); None = the mean face.
    expression : (<= 53,) float64 or dict {name: weight}, optional
        Expression weights in [0, 1]; None = neutral.
    n_vertices : int
        Target vertex count (within about 5 %).
    noise_mm : float
        Standard deviation of Gaussian displacement along the vertex normals.
    landmark_noise_mm : float
        Standard deviation of an in-surface displacement of each landmark (a landmark
        detector's error), per tangent axis (the RMS length of the displacement is
        ``sqrt(2)`` times this); without it the landmarks are exactly the scan vertices
        sampled at the ICT ``landmarks68`` vertices.
    landmark_snap : bool
        Move the displaced landmarks onto the scan surface (their closest points), as a
        detector's landmarks picked on the mesh are.
    pose : None, "random" or (rotation (3, 3), translation (3,))
        ``scan = R @ model + t``; "random": up to ±30° yaw, ±15° pitch and roll, up to 100 mm
        shift (:func:`mmbuild.datasets.synth.faces.random_pose`).
    seed : int, optional
        Everything random about the scan; sampling, pose, noise, holes and atlas draw from
        independent streams (the same seed with another pose gives the same mesh, moved).
    rings : int, optional
        Rings of the ICT face mesh grown around the narrow crop (default: 0-2, from the seed).
    fill_holes : bool
        Close the eye and mouth openings of the ICT mesh with triangles spanning their rims
        (a scanner sees eyeballs and closed lips). False leaves them open: the eyelid and
        inner-lip landmarks then lie on hole boundaries.
    n_holes : int
        Holes of 2.5-6 mm radius punched at random away from the landmarks.
    texture_size : int
        Side of the square texture atlas.
    texture_seed : int, optional
        Paint the person's own skin (:func:`ict_colour` ``variant``): scans of different
        people then share no skin detail; None = the one fixed albedo.
    name : str

    Returns
    -------
    mesh : TexturedMesh
        Vertices (mm), faces (counter-clockwise seen from outside), atlas ``uv`` /
        ``faces_uv`` / ``texture``, 68 ``landmarks``; ``source = "<ict-facekit>"``.
    truth : IctTruth
    """
    a, b = data.weights(identity, expression)
    s_mesh, s_pose, s_noise, s_holes, s_atlas = (np.random.default_rng(s)
                                                 for s in np.random.SeedSequence(seed).spawn(5))
    rings = int(s_mesh.integers(0, 3)) if rings is None else int(rings)
    crop = _crop(data, rings)
    lm_local = np.searchsorted(crop.verts, data.landmarks68)
    lface, bary, faces, lm_idx = _remesh(crop, int(n_vertices), s_mesh, lm_local, bool(fill_holes))
    corners = crop.faces[lface]                                   # local crop vertex ids
    curved = ~crop.is_fill[lface]                                 # the fill stays flat
    neutral = _phong(bary, corners, crop.P, vertex_normals(crop.P, crop.faces), mask=curved)
    shape = data.shape(a, b, vertices=crop.verts)                 # (k, 3) crop vertices
    X = _phong(bary, corners, shape, vertex_normals(shape, crop.faces), mask=curved)
    if n_holes:
        lm_n = data.neutral[data.landmarks68]
        far = cKDTree(lm_n).query(neutral)[0]
        drop = np.zeros(len(X), bool)
        for _ in range(int(n_holes)):
            rad = s_holes.uniform(2.5, 6.0)
            cand = np.flatnonzero(far > rad + 4.0)
            c = neutral[s_holes.choice(cand)]
            drop |= np.linalg.norm(neutral - c, axis=1) < rad
        faces = _clean_faces(faces[~drop[faces].any(1)], len(X))
        used, inv = np.unique(faces, return_inverse=True)
        faces, lface, bary, neutral, X = inv.reshape(-1, 3), lface[used], bary[used], neutral[used], X[used]
        lm_idx = np.where(lm_idx >= 0, np.searchsorted(used, lm_idx), -1)  # holes avoid landmarks
    flat = np.einsum("nj,njc->nc", bary, crop.flat[crop.faces[lface]])
    nv = vertex_normals(X, faces)
    if noise_mm > 0:
        X = X + s_noise.normal(0.0, noise_mm, len(X))[:, None] * nv
    lm = X[lm_idx].copy()                        # landmarks are scan vertices, noise included
    lost = lm_idx < 0
    if lost.any():  # dropped by the clean-up (a rare sliver): the closest point of the scan
        from mmbuild.mesh import closest_points

        lm[lost] = closest_points(X, faces, shape[lm_local[lost]])[0]
    if landmark_noise_mm > 0:
        nl = vertex_normals(X, faces)[np.where(lost, 0, lm_idx)]
        t1 = np.cross(nl, [0.0, 1.0, 0.0])
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        t2 = np.cross(nl, t1)
        g = s_noise.normal(0.0, landmark_noise_mm, (len(lm), 2))
        lm += g[:, :1] * t1 + g[:, 1:] * t2
        if landmark_snap:
            from mmbuild.mesh import closest_points

            lm = closest_points(X, faces, lm)[0]
    R, t = resolve_pose(pose, s_pose)
    uv = _atlas_uv(flat, s_atlas, int(texture_size))
    texture = _paint(data, uv, faces, neutral, int(texture_size), texture_seed)
    mesh = TexturedMesh(vertices=X @ R.T + t, faces=faces, uv=uv, faces_uv=faces.copy(), texture=texture,
                        landmarks=lm @ R.T + t, name=name, source="<ict-facekit>")
    truth = IctTruth(crop.corners[lface], bary, neutral, ~crop.is_fill[lface], a, b, R, t)
    return mesh, truth


def make_ict_database(data: IctData, n: int, *, seed: int = 0, identity_scale: float = 1.5,
                      expression_scale: float = 0.0, **kw) -> tuple[list, list]:
    """``n`` scans of random people (identity weights ~ N(0, identity_scale^2)), named
    ``ict_00, ict_01, ...``; ``expression_scale > 0`` adds uniform random expression
    weights in ``[0, expression_scale]`` on a random fifth of the expressions.

    Returns
    -------
    scans : list of TexturedMesh
    truths : list of IctTruth
    """
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    scans, truths = [], []
    for i in range(n):
        ident = random_identity(rng, scale=identity_scale)
        expr = None
        if expression_scale > 0:
            expr = rng.uniform(0, expression_scale, data.n_expression) * (rng.uniform(size=data.n_expression) < 0.2)
        m, t = make_ict_scan(data, identity=ident, expression=expr, seed=(seed, i), name=f"ict_{i:02d}", **kw)
        scans.append(m)
        truths.append(t)
    return scans, truths


# ---------------------------------------------------------------------------------------
# evaluation of a build
# ---------------------------------------------------------------------------------------

def ground_truth_points(res) -> tuple[np.ndarray, np.ndarray]:
    """Neutral-mesh points each template vertex landed on in each scan.

    Parameters
    ----------
    res : mmbuild.build.pipeline.BuildResult
        Built with the :meth:`IctTruth.attributes` of every scan.

    Returns
    -------
    points : (N, n, 3) float64 (NaN where missing)
    ok : (N, n) bool
    """
    pts = np.stack([res.extras[k] for k in GT_NAMES], axis=-1)
    ok = res.present & np.isfinite(pts).all(-1)
    pts = np.where(ok[..., None], pts, np.nan)
    return pts, ok


def correspondence_error(res):
    """:func:`mmbuild.datasets.metrics.correspondence_spread` of the ground-truth neutral points (mm)."""
    pts, ok = ground_truth_points(res)
    return correspondence_spread(pts, ok)


def anatomical_points(data: IctData, res) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each template vertex's anatomical point: the mean of its ground-truth neutral points
    over the scans, projected onto the neutral reference surface (:func:`reference_triangles`).

    Returns
    -------
    corners : (n, 3) int64
        ICT vertex ids of the reference triangle holding each point.
    bary : (n, 3) float64
    points : (n, 3) float64
        On the neutral reference surface (mm).
    """
    pts, _ = ground_truth_points(res)
    return project_to_reference(data, np.nanmean(pts, axis=0))


def project_to_reference(data: IctData, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points on the neutral reference surface (:func:`reference_triangles`).

    The few, long fill triangles are searched exhaustively (the nearest-centroid candidates
    of :func:`mmbuild.mesh.closest_points` miss them near their ends).

    Parameters
    ----------
    points : (p, 3) float64

    Returns
    -------
    corners : (p, 3) int64
        ICT vertex ids of the reference triangle holding each closest point.
    bary : (p, 3) float64
    closest : (p, 3) float64
    """
    from mmbuild.mesh import closest_points

    q = np.asarray(points, dtype=np.float64)
    F = data.triangles[data.face_triangles]
    c, f, b = closest_points(data.neutral, F, q)
    corners = F[f]
    fill = _fill_triangles(data)
    near = np.zeros(len(q), bool)
    if len(fill):  # points near an opening (its box + 5 mm) also try the fill exhaustively
        lab = _components(fill, data.neutral.shape[0])
        for k in np.unique(lab):
            near |= _near(q, data.neutral[fill[lab == k].ravel()], 5.0)
    if near.any():
        sel = np.flatnonzero(near)
        c2, f2, b2 = closest_points(data.neutral, fill, q[sel], candidates=len(fill))
        closer = np.linalg.norm(c2 - q[sel], axis=1) < np.linalg.norm(c[sel] - q[sel], axis=1)
        s2 = sel[closer]
        c[s2], b[s2], corners[s2] = c2[closer], b2[closer], fill[f2[closer]]
    return corners, b, c


def learned_basis(model) -> np.ndarray:
    """(3n, k) shape components of a model as columns."""
    k = model.shape_components.shape[0]
    return model.shape_components.reshape(k, -1).T


def true_identity_basis(data: IctData, res, model, *, k: int | None = None, weights=None) -> np.ndarray:
    """The true identity subspace at the template's anatomical points, in the model frame.

    Columns: the ICT identity directions ``identities[i] - neutral`` (the first ``k``) or,
    with ``weights``, each scan's own identity displacement ``sum_i a_i (identities[i] -
    neutral)`` minus their mean (the subspace the scans actually span), rotated into the
    model frame (Procrustes of the neutral at the anatomical points onto the model mean);
    then the 7 similarity motions of the model mean (translations, rotations, scale), which
    the Procrustes alignment of the build removes.

    Parameters
    ----------
    data : IctData
    res : mmbuild.build.pipeline.BuildResult
    model : mmbuild.model.model.Model
    k : int, optional
        Number of ICT identity directions (default all 100).
    weights : (N, 100) float64, optional
        Identity weights of the scans (:attr:`IctTruth.identity`).

    Returns
    -------
    (3n, c) float64
    """
    from mmbuild.model.procrustes import procrustes

    corners, bary, base = anatomical_points(data, res)
    uniq, inv = np.unique(corners, return_inverse=True)
    D = data.identity_directions(k, vertices=uniq)[:, inv.reshape(corners.shape)]  # (k, n, 3, 3)
    dirs = np.einsum("nj,knjc->knc", bary, D)
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64)
        w = w[:, : dirs.shape[0]]
        dirs = np.einsum("sk,knc->snc", w - w.mean(0), dirs)
    R = procrustes(base, model.mean_shape).rotation
    return np.column_stack([(d @ R.T).ravel() for d in dirs] + [similarity_directions(model.mean_shape)])
