"""ICT-FaceKit samples as "scans" with known dense correspondence (test and benchmark helper).

Used by the tests, examples and benchmarks. Reads the ICT-FaceKit "Face Model Light" (USC ICT Vision and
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

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.datasets.ict_data import DATA_DIR, DEFAULT, GT_NAMES, IctData, load_ict, random_identity
from mmbuild.datasets.ict_mesh import (_atlas_uv, _clean_faces, _components, _crop, _fill_triangles, _near, _paint,
                                       _remesh, ict_colour, reference_triangles)
from mmbuild.datasets.metrics import correspondence_spread, similarity_directions
from mmbuild.datasets.synth.faces import resolve_pose
from mmbuild.mesh import TexturedMesh, vertex_normals

__all__ = ['DATA_DIR', 'DEFAULT', 'GT_NAMES', 'IctData', 'IctTruth', 'load_ict', 'random_identity', 'ict_colour', 'make_ict_scan', 'make_ict_database', 'ground_truth_points', 'correspondence_error', 'anatomical_points', 'reference_triangles', 'project_to_reference', 'true_identity_basis', 'learned_basis']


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
    from mmbuild.geometry.procrustes import procrustes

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
