"""Tests of mmbuild.model.model: Procrustes, GPA, PCA with missing data, the Model type.

All answers are known by construction: shapes are exact similarity copies, data matrices
are generated from a known low-rank model.
"""

import numpy as np
import pytest
from scipy.linalg import subspace_angles
from scipy.spatial.transform import Rotation

from meshes import grid_faces
from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import Similarity, procrustes
from mmbuild.mesh import TexturedMesh, check_mesh
from mmbuild.model.model import Model, build_model
from mmbuild.model.pca import pca
from mmbuild.model.procrustes import generalised_procrustes


def _rotation(seed):
    return Rotation.random(random_state=seed).as_matrix()


def _grid_template(nx=15, ny=10):
    """A bumpy height-field patch (mm) with CCW faces seen from +z."""
    x, y = np.meshgrid(np.linspace(-60, 60, nx), np.linspace(-70, 70, ny))
    z = 30 * np.exp(-(x ** 2 + y ** 2) / 2500.0) + 0.002 * x * y
    verts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return verts, grid_faces(nx, ny)


def _low_rank(n_samples, dim, variances, *, seed, noise=0.0):
    """Data with exactly the given sample variances along known orthonormal directions.

    Returns ``X (N, D)``, ``V (D, k)`` orthonormal, ``mu (D,)``.
    """
    rng = np.random.default_rng(seed)
    variances = np.asarray(variances, dtype=np.float64)
    k = variances.size
    V, _ = np.linalg.qr(rng.standard_normal((dim, k)))
    # Scores: orthogonal, zero-mean columns with sum of squares (N - 1) * var.
    Z = rng.standard_normal((n_samples, k))
    Z -= Z.mean(axis=0)
    Q, _ = np.linalg.qr(Z)
    Z = Q * np.sqrt((n_samples - 1) * variances)
    mu = 10 * rng.standard_normal(dim)
    X = mu + Z @ V.T + noise * rng.standard_normal((n_samples, dim))
    return X, V, mu


# ---------------------------------------------------------------- Procrustes -----------

def test_procrustes_recovers_similarity_exactly():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((40, 3)) * [50, 40, 30]
    R, s, t = _rotation(1), 1.7, np.array([12.0, -30.0, 4.5])
    b = s * a @ R.T + t
    R_est, s_est, t_est = procrustes(a, b)
    assert np.abs(R_est - R).max() < 1e-10
    assert abs(s_est - s) < 1e-10
    assert np.abs(t_est - t).max() < 1e-10
    # rigid: scale fixed to 1
    b_rigid = a @ R.T + t
    T = procrustes(a, b_rigid, scale=False)
    assert T.scale == 1.0
    assert np.abs(T.apply(a) - b_rigid).max() < 1e-10
    assert np.abs(T.inverse().apply(b_rigid) - a).max() < 1e-10


def test_procrustes_with_missing_points_ignores_them():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((60, 3)) * 30
    R, s, t = _rotation(2), 0.6, np.array([1.0, 2.0, 3.0])
    b = s * a @ R.T + t
    present = rng.random(60) > 0.3
    a_holes = np.where(present[:, None], a, np.nan)
    b_holes = b.copy()
    b_holes[~present] = 1e6  # garbage where missing
    R_est, s_est, t_est = procrustes(a_holes, b_holes, weights=present)
    assert np.abs(R_est - R).max() < 1e-10
    assert abs(s_est - s) < 1e-10
    assert np.abs(t_est - t).max() < 1e-10


def test_procrustes_never_returns_a_reflection():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((30, 3))
    mirrored = a * [-1.0, 1.0, 1.0]
    R, s, t = procrustes(a, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_procrustes_rejects_degenerate_and_mismatched_input():
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="collinear"):
        procrustes(line, line + 1)
    with pytest.raises(InputError, match="points_b"):
        procrustes(np.zeros((5, 3)), np.zeros((6, 3)))
    with pytest.raises(InputError, match="weights"):
        procrustes(np.eye(3), np.eye(3), weights=[1.0, -1.0, 1.0])


# ----------------------------------------------------------------------- GPA -----------

def _posed_copies(base, n_copies, *, seed, scale=True):
    rng = np.random.default_rng(seed)
    out, scales = [], []
    for i in range(n_copies):
        c = rng.uniform(0.5, 2.0) if scale else 1.0
        out.append(c * base @ _rotation(100 + i).T + rng.standard_normal(3) * 100)
        scales.append(c)
    return np.array(out), np.array(scales)


def test_gpa_of_posed_copies_gives_identical_shapes():
    base, _ = _grid_template()
    posed, c = _posed_copies(base, 7, seed=3)
    g = generalised_procrustes(posed, mode="similarity")
    assert g.converged
    assert np.abs(g.aligned - g.aligned[0]).max() < 1e-9
    assert np.abs(g.mean - g.aligned[0]).max() < 1e-9
    # normalisation: centroid at the origin, scales with geometric mean 1 (so the mean is
    # as large as the geometric mean of the inputs), oriented like the first shape
    assert np.abs(g.mean.mean(axis=0)).max() < 1e-9
    assert np.exp(np.log(g.scales).mean()) == pytest.approx(1.0, abs=1e-12)
    size = lambda x: np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())  # noqa: E731
    assert size(g.mean) == pytest.approx(np.exp(np.log(c).mean()) * size(base), rel=1e-10)
    assert np.abs(procrustes(g.mean, posed[0]).rotation - np.eye(3)).max() < 1e-9
    for i in range(len(posed)):
        assert np.abs(g.transform(i).apply(posed[i]) - g.aligned[i]).max() < 1e-9


def test_gpa_with_missing_vertices():
    base, _ = _grid_template()
    posed, _ = _posed_copies(base, 6, seed=4)
    rng = np.random.default_rng(5)
    mask = rng.random(posed.shape[:2]) > 0.2
    mask[0, :10] = False  # also holes in the reference shape
    holes = np.where(mask[..., None], posed, np.nan)
    g = generalised_procrustes(holes, mask=mask)
    full = generalised_procrustes(posed)
    present = np.where(mask[..., None], g.aligned - g.mean, 0.0)
    assert np.abs(present).max() < 1e-9
    assert np.abs(g.mean - full.mean).max() < 1e-9
    assert np.isnan(g.aligned[~mask]).all()  # NaN stays NaN, never leaks into the mean


def test_gpa_rigid_keeps_scale():
    base, _ = _grid_template()
    posed, _ = _posed_copies(base, 5, seed=6, scale=False)
    g = generalised_procrustes(posed, mode="rigid")
    assert np.array_equal(g.scales, np.ones(5))
    assert np.abs(g.aligned - g.aligned[0]).max() < 1e-9
    assert np.abs(g.mean - (base - base.mean(0)) @ _rotation(100).T).max() < 1e-9


def test_gpa_rejects_vertex_missing_everywhere():
    base, _ = _grid_template()
    posed, _ = _posed_copies(base, 3, seed=7)
    mask = np.ones(posed.shape[:2], dtype=bool)
    mask[:, 5] = False
    with pytest.raises(InputError, match="missing from every shape"):
        generalised_procrustes(posed, mask=mask)
    with pytest.raises(InputError, match="mask="):
        generalised_procrustes(np.where(mask[..., None], posed, np.nan))


# ----------------------------------------------------------------------- PCA -----------

VARIANCES = np.array([100.0, 50.0, 20.0, 10.0, 5.0])


def test_pca_recovers_known_low_rank_model():
    X, V, mu = _low_rank(40, 900, VARIANCES, seed=8, noise=1e-6)  # D >> N: Gram route
    r = pca(X, n_components=5)
    assert r.n_components == 5
    # noise-limited: angle ~ noise * sqrt(D / ((N - 1) * var_min)) = 2e-6
    assert subspace_angles(r.components.T, V).max() < 1e-5
    assert np.allclose(r.eigenvalues, VARIANCES, rtol=1e-6)
    assert np.allclose(r.variances, VARIANCES, rtol=1e-6)
    assert 0 < r.noise_variance < 1e-10
    assert np.abs(r.components @ r.components.T - np.eye(5)).max() < 1e-12
    assert np.abs(r.mean - X.mean(0)).max() < 1e-12
    # scores reproduce the data in the subspace
    assert np.abs(r.mean + r.scores @ r.components - X).max() < 1e-4
    # variance_fraction picks the fewest components: cumulative 100, 150, 170, 180, 185
    assert pca(X, variance_fraction=0.99).n_components == 5
    assert pca(X, variance_fraction=0.9).n_components == 3
    assert pca(X, variance_fraction=0.8).n_components == 2


def test_pca_gram_and_covariance_routes_agree_with_svd():
    rng = np.random.default_rng(9)
    for shape in [(20, 300), (300, 20)]:
        X = rng.standard_normal(shape) * np.linspace(3, 1, shape[1])
        r = pca(X, variance_fraction=1.0)
        Xc = X - X.mean(0)
        _, S, Vt = np.linalg.svd(Xc, full_matrices=False)
        k = min(shape[0] - 1, shape[1])
        assert r.n_components == k
        assert np.allclose(r.eigenvalues, S[:k] ** 2 / (shape[0] - 1), rtol=1e-10)
        # same components up to sign
        assert np.allclose(np.abs(np.sum(r.components * Vt[:k], axis=1)), 1.0, atol=1e-8)
        assert np.abs(r.components @ r.components.T - np.eye(k)).max() < 1e-12


def test_pca_missing_entries_beats_mean_imputation():
    # 60 samples, D = 300, rank 5, 10% of the entries missing at random.
    # Measured: largest principal angle 2.6e-5 rad with iterative SVD imputation
    # (27 iterations) vs 0.44 rad with mean imputation alone; complete data: 2.4e-5 rad.
    rng = np.random.default_rng(0)
    N, D = 60, 300
    V, _ = np.linalg.qr(rng.standard_normal((D, 5)))
    Z = rng.standard_normal((N, 5)) * np.sqrt([25.0, 16.0, 9.0, 4.0, 1.0])
    X = 10 * rng.standard_normal(D) + Z @ V.T + 1e-5 * rng.standard_normal((N, D))
    mask = rng.random((N, D)) > 0.10
    holes = np.where(mask, X, np.nan)

    complete = pca(X, n_components=5)
    em = pca(holes, mask=mask)  # rank chosen by variance_fraction=0.99
    mean_only = pca(holes, mask=mask, n_components=5, max_iter=0)
    angle = lambda r: subspace_angles(r.components[:5].T, V).max()  # noqa: E731
    assert em.converged and em.n_components == 5
    assert angle(complete) < 1e-4
    assert angle(em) < 1e-4
    assert angle(mean_only) > 0.2
    assert np.allclose(em.eigenvalues, complete.eigenvalues, rtol=1e-4)
    assert np.allclose(pca(holes, mask=mask, n_components=5).eigenvalues, complete.eigenvalues,
                       rtol=1e-4)


def test_pca_input_errors():
    X = np.random.default_rng(10).standard_normal((5, 12))
    X[1, 3] = np.nan
    with pytest.raises(InputError, match="mask="):
        pca(X)
    mask = np.isfinite(X)
    mask[:, 7] = False
    with pytest.raises(InputError, match="column 7"):
        pca(X, mask=mask)
    with pytest.raises(InputError, match="variance_fraction"):
        pca(np.nan_to_num(X), variance_fraction=0.0)


# --------------------------------------------------------------------- Model -----------

@pytest.fixture(scope="module")
def training_set():
    """30 shapes + colours from a known rank-4 / rank-3 model on a grid template, posed."""
    verts, faces = _grid_template()
    n = verts.shape[0]
    rng = np.random.default_rng(11)
    S, _ = np.linalg.qr(rng.standard_normal((3 * n, 4)))
    shape_std = np.array([6.0, 4.0, 2.0, 1.0])  # mm
    C, _ = np.linalg.qr(rng.standard_normal((3 * n, 3)))
    color_std = np.array([0.3, 0.2, 0.1])
    N = 30
    a = rng.standard_normal((N, 4)) * shape_std
    shapes = verts + (a @ S.T).reshape(N, n, 3)
    colors = 0.5 + (rng.standard_normal((N, 3)) * color_std @ C.T).reshape(N, n, 3)
    posed = np.array([rng.uniform(0.9, 1.1) * x @ _rotation(200 + i).T + rng.standard_normal(3) * 20
                      for i, x in enumerate(shapes)])
    return dict(shapes=shapes, posed=posed, colors=colors, faces=faces, S=S, C=C)


@pytest.fixture(scope="module")
def model(training_set):
    ts = training_set
    return build_model(ts["posed"], ts["colors"], ts["faces"], variance_fraction=0.999,
                       landmark_indices=np.array([0, 7, 60]))


def test_model_components_orthonormal_and_mean(model, training_set):
    k = model.n_shape_components
    U = model.shape_components.reshape(k, -1)
    assert np.abs(U @ U.T - np.eye(k)).max() < 1e-6
    Uc = model.color_components.reshape(model.n_color_components, -1)
    assert np.abs(Uc @ Uc.T - np.eye(model.n_color_components)).max() < 1e-6
    assert np.all(np.diff(model.shape_variances) <= 0)
    assert model.n_color_components == 3  # the colours are exactly rank 3
    assert np.abs(model.mean_color - training_set["colors"].mean(0)).max() < 1e-12
    v, c = model.instance(0)
    assert np.array_equal(v, model.mean_shape) and np.array_equal(c, model.mean_color)
    v, c = model.instance()
    assert np.array_equal(v, model.mean_shape)
    with pytest.raises(ValueError):
        model.mean_shape[0, 0] = 1.0  # read-only


def test_project_recovers_coefficients(model):
    rng = np.random.default_rng(12)
    alpha = rng.standard_normal(model.n_shape_components)
    beta = rng.standard_normal(model.n_color_components)
    v, c = model.instance(alpha, beta)
    for align in (False, True):
        p = model.project(v, colors=c, align=align)
        assert np.abs(p.alpha - alpha).max() < 1e-8
        assert np.abs(p.beta - beta).max() < 1e-8
        assert p.shape_rms < 1e-8
    # unnormalised coefficients are mm along unit components
    p = model.project(v, align=False, normalized=False)
    assert np.allclose(p.alpha, alpha * model.shape_std, atol=1e-8)


def test_project_with_pose_and_missing_vertices(model):
    rng = np.random.default_rng(13)
    alpha = rng.standard_normal(model.n_shape_components)
    beta = rng.standard_normal(model.n_color_components)
    v, c = model.instance(alpha, beta)
    pose = Similarity(_rotation(14), 1.3, np.array([100.0, -50.0, 20.0]))
    posed = pose.apply(v)
    mask = rng.random(model.n_vertices) > 0.4
    posed_holes = np.where(mask[:, None], posed, np.nan)
    p = model.project(posed_holes, mask=mask, colors=np.where(mask[:, None], c, np.nan))
    assert np.abs(p.alpha - alpha).max() < 1e-6
    assert np.abs(p.beta - beta).max() < 1e-8
    assert np.abs(p.to_model.apply(posed) - v).max() < 1e-6
    assert p.shape_rms < 1e-6


def test_model_is_pose_invariant(training_set, model):
    # Re-posing every training shape rigidly changes nothing but the frame of the mean.
    ts = training_set
    reposed = np.array([x @ _rotation(300 + i).T + 50.0 for i, x in enumerate(ts["posed"])])
    other = build_model(reposed, ts["colors"], ts["faces"], variance_fraction=0.999)
    assert other.n_shape_components == model.n_shape_components
    assert np.allclose(other.shape_variances, model.shape_variances, rtol=1e-8)
    T = procrustes(model.mean_shape, other.mean_shape, scale=False)
    assert np.abs(T.apply(model.mean_shape) - other.mean_shape).max() < 1e-8


def test_build_model_with_missing_vertices_recovers_subspace(training_set):
    ts = training_set
    N, n, _ = ts["shapes"].shape
    rng = np.random.default_rng(15)
    mask = np.ones((N, n), dtype=bool)
    for i in range(N):  # a hole of ~10% of the vertices per shape
        centre = rng.integers(n)
        mask[i, np.argsort(np.abs(np.arange(n) - centre))[: n // 10]] = False
    shapes = np.where(mask[..., None], ts["shapes"], np.nan)
    colors = np.where(mask[..., None], ts["colors"], np.nan)
    m = build_model(shapes, colors, ts["faces"], mask=mask, gpa=None, n_components=4,
                    color_n_components=3)
    assert subspace_angles(m.shape_components.reshape(4, -1).T, ts["S"]).max() < 1e-6
    assert subspace_angles(m.color_components.reshape(3, -1).T, ts["C"]).max() < 1e-6
    assert np.abs(m.mean_shape - ts["shapes"].mean(0)).max() < 1e-6
    assert m.alignment == "none"


def test_sample_and_instance_mesh(model):
    s1, s2 = model.sample(7), model.sample(7)
    assert np.array_equal(s1.vertices, s2.vertices)
    v, c = model.instance(s1.alpha, s1.beta)
    assert np.allclose(v, s1.vertices) and np.allclose(c, s1.colors)
    mesh = model.instance_mesh(s1.alpha, s1.beta)
    assert isinstance(mesh, TexturedMesh)
    mesh = check_mesh(mesh)
    assert mesh.vertex_colors.dtype == np.float32
    assert mesh.vertex_colors.min() >= 0 and mesh.vertex_colors.max() <= 1
    assert np.array_equal(mesh.landmarks, v[[0, 7, 60]])


def test_shape_only_model(training_set):
    ts = training_set
    m = build_model(ts["posed"], None, ts["faces"], gpa="rigid", n_components=3)
    assert not m.has_color and m.mean_color is None and m.n_color_components == 0
    v, c = m.instance([1.0, -1.0])
    assert c is None and v.shape == (m.n_vertices, 3)
    with pytest.raises(InputError, match="colour"):
        m.instance(beta=[1.0])


def test_build_model_input_errors(training_set):
    ts = training_set
    holes = ts["posed"].copy()
    holes[2, 5] = np.nan
    with pytest.raises(InputError, match=r"shapes\[2\].*mask="):
        build_model(holes, None, ts["faces"])
    with pytest.raises(InputError, match="faces"):
        build_model(ts["posed"], None, ts["faces"] + 1000)
    with pytest.raises(InputError, match="colors"):
        build_model(ts["posed"], ts["colors"][:, :10], ts["faces"])
    with pytest.raises(InputError, match="gpa"):
        build_model(ts["posed"], None, ts["faces"], gpa="affine")
    with pytest.raises(InputError, match="alpha"):
        Model(mean_shape=np.zeros((3, 3)), shape_components=np.zeros((1, 3, 3)),
              shape_variances=np.ones(1), faces=np.array([[0, 1, 2]])).instance([1.0, 2.0])


# ---------------------------------------------------------------- real data ------------

def test_missing_data_pca_on_ict_faces():
    # 25 random ICT-FaceKit identities (narrow face crop, 6706 vertices, mm), each with a
    # contiguous hole of 10% of the vertices. Measured: imputed-vertex RMS error 3.77 mm
    # with mean imputation, 2.40 mm with iterative imputation (default rank cap 6).
    from conftest import require_data

    d = np.load(require_data("ict-facekit", "ict_facekit_light.npz"), allow_pickle=False)
    nf = int(d["narrow_face_vertex_range"][1])
    neutral = d["neutral"][:nf].astype(np.float64) * 10  # cm -> mm
    deltas = d["identities"][:, :nf].astype(np.float64) * 10 - neutral
    rng = np.random.default_rng(0)
    N = 25
    shapes = neutral + np.einsum("nk,kvc->nvc", rng.standard_normal((N, deltas.shape[0])), deltas)
    mask = np.ones((N, nf), dtype=bool)
    for i in range(N):
        dist = np.linalg.norm(shapes[i] - shapes[i][rng.integers(nf)], axis=1)
        mask[i, np.argsort(dist)[: nf // 10]] = False
    X = np.where(mask[..., None], shapes, np.nan).reshape(N, -1)
    M = np.repeat(mask, 3, axis=1)
    truth = shapes.reshape(N, -1)

    def imputation_error(**kw):
        r = pca(X, mask=M, variance_fraction=1.0, **kw)  # all components: the completed data
        completed = r.mean + r.scores @ r.components
        assert np.abs(completed - truth)[M].max() < 1e-6  # present entries are kept
        return np.sqrt(3 * np.mean((completed - truth)[~M] ** 2))

    mean_only = imputation_error(max_iter=0)
    iterative = imputation_error()
    assert mean_only > 3.0
    assert iterative < 0.7 * mean_only
