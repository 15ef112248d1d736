"""Cotangent Laplacian and eigenbasis against closed-form spectra (sphere, Neumann disk)."""

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.spatial import Delaunay
from scipy.special import jnp_zeros

from meshes import grid_faces
from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import (Eigenbasis, SPDSolver, cached_eigenbasis, connected_components,
                                        cotangent_laplacian, cotangents, eigenbasis, heat_smooth, largest_component,
                                        mixed_voronoi_areas, submesh)


def icosphere(subdivisions=5, radius=1.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def disk(n_rings=50, radius=1.0):
    """Unit disk from concentric rings (ring i has ~2 pi i points), Delaunay triangulated."""
    pts = [np.zeros((1, 2))]
    for i in range(1, n_rings + 1):
        r = radius * i / n_rings
        m = int(round(2 * np.pi * i))
        a = 2 * np.pi * (np.arange(m) + 0.5 * (i % 2)) / m
        pts.append(r * np.stack([np.cos(a), np.sin(a)], 1))
    p = np.concatenate(pts)
    tri = Delaunay(p).simplices.astype(np.int64)
    # counter-clockwise seen from +z
    e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, ::-1]
    return np.c_[p, np.zeros(len(p))], tri


@pytest.fixture(scope="module")
def sphere_basis():
    v, f = icosphere(5)  # 10242 vertices
    return v, f, eigenbasis(v, f, k=36)


def test_sphere_spectrum_l_l_plus_1(sphere_basis):
    v, f, b = sphere_basis
    expected = np.concatenate([[l * (l + 1)] * (2 * l + 1) for l in range(6)]).astype(float)
    assert b.evals.shape == (36,) and b.evecs.shape == (v.shape[0], 36)
    assert abs(b.evals[0]) < 1e-9
    rel = np.abs(b.evals[1:] / expected[1:] - 1)
    assert rel.max() < 0.01, rel.max()
    # multiplicities: within each l the eigenvalues agree far better than across l
    for l in range(1, 6):
        block = b.evals[l * l:(l + 1) ** 2]
        assert np.ptp(block) < 0.01 * l * (l + 1)


def test_sphere_eigenvectors_m_orthonormal_and_deterministic(sphere_basis):
    v, f, b = sphere_basis
    G = b.evecs.T @ (b.mass @ b.evecs)
    assert np.abs(G - np.eye(b.k)).max() < 1e-8
    # the l = 1 eigenspace is spanned by the coordinate functions
    P = b.project(v)                       # (k, 3)
    assert np.linalg.norm(P[4:]) < 1e-3 * np.linalg.norm(P[1:4])
    again = eigenbasis(v, f, k=36)
    np.testing.assert_array_equal(again.evals, b.evals)
    np.testing.assert_array_equal(again.evecs, b.evecs)
    # sign rule: constant eigenfunction positive
    assert (b.evecs[:, 0] > 0).all()


def test_project_reconstruct_roundtrip(sphere_basis):
    v, f, b = sphere_basis
    c = np.random.default_rng(0).standard_normal((b.k, 4))
    np.testing.assert_allclose(b.project(b.reconstruct(c)), c, atol=1e-9)
    x = v[:, 2]  # a degree-1 harmonic lies in the span
    np.testing.assert_allclose(b.reconstruct(b.project(x)), x, atol=2e-3)
    assert b.project(x).shape == (b.k,)
    with pytest.raises(InputError, match="f: must have shape"):
        b.project(np.ones(5))
    t = b.truncated(10)
    assert t.k == 10 and t.evecs.shape == (v.shape[0], 10)


def test_neumann_disk_spectrum():
    v, f = disk(50)  # ~7.9k vertices
    b = eigenbasis(v, f, k=14)
    # Neumann eigenvalues j'_{n,k}^2 (zeros of J_n'), twice for n >= 1 (cos and sin modes)
    ex = [0.0] + sorted(z for n in range(7) for z in jnp_zeros(n, 3) ** 2 for _ in range(1 if n == 0 else 2))
    ex = np.array(ex[:14])
    assert ex[1] == pytest.approx(3.3900, abs=1e-3) and ex[3] == pytest.approx(9.3284, abs=1e-3)
    assert ex[5] == pytest.approx(14.682, abs=1e-3)
    assert abs(b.evals[0]) < 1e-9
    rel = np.abs(b.evals[1:] / ex[1:] - 1)
    assert rel.max() < 0.02, (b.evals, ex)


@pytest.mark.parametrize("mass", ["lumped", "voronoi", "fem"])
def test_operator_properties(mass):
    v, f = icosphere(3)
    v = v * np.array([1.0, 0.6, 1.4])            # an ellipsoid: obtuse triangles appear
    L, M = cotangent_laplacian(v, f, mass=mass)
    assert sp.isspmatrix_csr(L) and sp.isspmatrix_csr(M)
    n = v.shape[0]
    assert np.abs(L @ np.ones(n)).max() < 1e-12 * np.abs(L).max()
    assert abs(L - L.T).max() == 0 and abs(M - M.T).max() == 0
    w = np.linalg.eigvalsh(L.toarray())
    assert w.min() > -1e-10 * w.max()
    area = trimesh.Trimesh(v, f, process=False).area
    assert M.sum() == pytest.approx(area, rel=1e-12)
    if mass != "fem":
        assert M.nnz == n


def test_sign_convention_dirichlet_energy():
    # u^T L u = integral |grad u|^2: for u = x on a flat unit square it equals the area
    g = np.linspace(0, 1, 21)
    X, Y = np.meshgrid(g, g)
    p = np.c_[X.ravel(), Y.ravel()]
    f = Delaunay(p).simplices
    v = np.c_[p, np.zeros(len(p))]
    L, _ = cotangent_laplacian(v, f)
    x = v[:, 0]
    assert x @ (L @ x) == pytest.approx(1.0, rel=1e-12)


def test_degenerate_and_unreferenced_vertices_are_safe():
    v, f = icosphere(3)
    n = v.shape[0]
    # an unreferenced vertex, a zero-area face (collinear), a sliver and a repeated-vertex face
    extra = np.array([[5.0, 5.0, 5.0], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [0.0, 0.0, 4.0],
                      [1e-9, 0.0, 3.0]])
    v2 = np.vstack([v, extra])
    a, b, c, d, e = range(n, n + 5)
    f2 = np.vstack([f, [[b, c, d], [b, d, e], [b, b, c]]])
    L, M = cotangent_laplacian(v2, f2)
    assert np.isfinite(L.data).all() and np.isfinite(M.data).all()
    assert (M.diagonal() > 0).all()
    assert M.diagonal()[a] < 1e-6 * M.diagonal()[:n].mean()
    w = np.linalg.eigvalsh(L.toarray())
    assert w.min() > -1e-9 * w.max()
    cot, _ = cotangents(v2, f2)
    assert np.abs(cot).max() <= 1e3 * (1 + 1e-12)
    basis = eigenbasis(v2, f2, k=8)
    assert np.isfinite(basis.evecs).all()
    assert (basis.evecs[a] == 0).all()
    G = basis.evecs.T @ (basis.mass @ basis.evecs)
    assert np.abs(G - np.eye(8)).max() < 1e-8


def test_sliver_cap_triangle_stays_psd():
    # angles (eps, eps, pi - 2 eps): clamping cotangents one by one would make it indefinite
    eps = 1e-6
    v = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, np.tan(eps), 0.0]])
    L, _ = cotangent_laplacian(v, np.array([[0, 1, 2]]))
    assert np.linalg.eigvalsh(L.toarray()).min() > -1e-12


def test_components_each_add_a_zero_eigenvalue():
    v1, f1 = icosphere(3, radius=1.0)
    v2, f2 = icosphere(2, radius=0.3)
    v = np.vstack([v1, v2 + [5.0, 0, 0]])
    f = np.vstack([f1, f2 + len(v1)])
    lab = connected_components(len(v), f)
    assert lab.max() == 1
    b = eigenbasis(v, f, k=6)
    assert np.all(np.abs(b.evals[:2]) < 1e-8) and b.evals[2] > 1.0
    keep = largest_component(v, f)
    np.testing.assert_array_equal(keep, np.arange(len(v1)))
    vk, fk, idx = submesh(v, f, keep)
    np.testing.assert_array_equal(vk, v1)
    np.testing.assert_array_equal(fk, f1)


def test_solvers_and_dense_path_agree():
    v, f = icosphere(4)
    v = v * np.array([1.0, 0.8, 1.2])
    ref = eigenbasis(v, f, k=20, solver="superlu", tol=0)
    for kw in (dict(solver="arpack"), dict(solver="auto"), dict(blas_threads=None)):
        b = eigenbasis(v, f, k=20, **kw)
        np.testing.assert_allclose(b.evals, ref.evals, rtol=1e-9, atol=1e-9)
        # distinct eigenvalues on an ellipsoid: vectors agree up to the (fixed) sign
        np.testing.assert_allclose(np.abs(b.evecs.T @ (b.mass @ ref.evecs)).diagonal()[:8], 1, atol=1e-6)
    vs, fs = icosphere(2)
    dense = eigenbasis(vs, fs, k=12)            # 162 vertices: dense path
    sparse = eigenbasis(vs, fs, k=12, dense_below=0)
    np.testing.assert_allclose(dense.evals, sparse.evals, rtol=1e-9, atol=1e-10)


def test_spd_solver_multiple_rhs():
    v, f = icosphere(3)
    L, M = cotangent_laplacian(v, f)
    A = (M + 0.1 * L).tocsc()
    B = np.random.default_rng(1).standard_normal((v.shape[0], 3))
    for backend in ("superlu", "auto"):
        s = SPDSolver(A, backend=backend)
        X = s(B)
        assert np.abs(A @ X - B).max() < 1e-10
        np.testing.assert_allclose(s(B[:, 0]), X[:, 0], atol=1e-12)


def test_mixed_voronoi_areas_sum_to_area():
    v, f = icosphere(3)
    v = v * np.array([1.0, 0.5, 2.0])
    a = mixed_voronoi_areas(v, f)
    assert a.sum() == pytest.approx(trimesh.Trimesh(v, f, process=False).area, rel=1e-12)


def test_cached_eigenbasis(tmp_path):
    v, f = icosphere(3)
    b1 = cached_eigenbasis(v, f, k=12, cache_dir=tmp_path)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and files[0].name.endswith("_k12.npz")
    assert not list(tmp_path.glob("*.tmp"))
    b2 = cached_eigenbasis(v, f, k=12, cache_dir=tmp_path)
    np.testing.assert_array_equal(b1.evecs, b2.evecs)
    b3 = cached_eigenbasis(v, f, k=6, cache_dir=tmp_path)     # truncated from the k=12 file
    np.testing.assert_array_equal(b3.evecs, b1.evecs[:, :6])
    assert isinstance(b3, Eigenbasis) and b3.mass.shape == (len(v), len(v))
    # another mesh or parameter: another key
    cached_eigenbasis(v * 2, f, k=6, cache_dir=tmp_path)
    cached_eigenbasis(v, f, k=6, mass="fem", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 3
    # a corrupt file is ignored and replaced
    files[0].write_bytes(b"not an npz")
    b4 = cached_eigenbasis(v, f, k=12, cache_dir=tmp_path)
    np.testing.assert_allclose(b4.evals, b1.evals)
    with np.load(files[0], allow_pickle=False) as z:
        assert z["evecs"].shape == (len(v), 12)


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("MMBUILD_CACHE_DIR", str(tmp_path / "c"))
    v, f = icosphere(2)
    cached_eigenbasis(v, f, k=5)
    assert len(list((tmp_path / "c").glob("*_k5.npz"))) == 1


def test_input_validation():
    v, f = icosphere(2)
    with pytest.raises(InputError, match=r"vertices: must have shape \(n, 3\)"):
        cotangent_laplacian(v[:, :2], f)
    with pytest.raises(InputError, match="faces: index vertices"):
        cotangent_laplacian(v, f + 1000)
    with pytest.raises(InputError, match="mass: must be"):
        cotangent_laplacian(v, f, mass="nope")
    with pytest.raises(InputError, match="k: asks for 500"):
        eigenbasis(v, f, k=500)
    with pytest.raises(InputError, match="sigma: must be negative"):
        eigenbasis(v, f, k=5, sigma=1.0)


def test_heat_smooth_attenuates_a_plane_wave_as_backward_euler():
    """On a 100 x 100 mm plane (1 mm grid), cos(w x) with zero slope at both edges is a Neumann
    eigenfunction: one step of time t = sigma^2 / 2 scales it by 1 / (1 + t w^2); constants stay."""
    xs = np.linspace(0.0, 100.0, 101)
    X, Y = np.meshgrid(xs, xs)
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    f = grid_faces(101, 101)
    w = 2 * np.pi / 25.0
    wave = np.cos(w * v[:, 0])
    sigma = 4.0
    out = heat_smooth(v, f, np.stack([wave, np.full(len(v), 3.0)], axis=1), sigma=sigma)
    assert out.shape == (len(v), 2)
    gain = 1.0 / (1.0 + 0.5 * sigma ** 2 * w ** 2)
    np.testing.assert_allclose(out[:, 0], gain * wave, atol=0.01)
    np.testing.assert_allclose(out[:, 1], 3.0, rtol=1e-4)
    one = heat_smooth(v, f, wave, sigma=sigma)
    assert one.shape == wave.shape
    np.testing.assert_allclose(one, out[:, 0], atol=1e-6)
    # rotating and moving the plane changes nothing (the operator is intrinsic)
    c, s_ = np.cos(0.7), np.sin(0.7)
    R = np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    np.testing.assert_allclose(heat_smooth(v @ R.T + 5.0, f, wave, sigma=sigma), one, atol=1e-6)
    # the caller's own cotangent matrices give the same step
    np.testing.assert_array_equal(heat_smooth(v, f, wave, sigma=sigma,
                                              laplacian=cotangent_laplacian(v, f, mass="lumped")), one)


def test_heat_smooth_validation():
    v, f = icosphere(2)
    with pytest.raises(InputError, match=r"values: must be \(n,\) or \(n, p\)"):
        heat_smooth(v, f, np.ones(len(v) + 1), sigma=1.0)
    with pytest.raises(InputError, match="values: contains NaN"):
        heat_smooth(v, f, np.full(len(v), np.nan), sigma=1.0)
    with pytest.raises(InputError, match="sigma: must be positive"):
        heat_smooth(v, f, np.ones(len(v)), sigma=0.0)
    L, M = cotangent_laplacian(v, f, mass="lumped")
    with pytest.raises(InputError, match=r"laplacian: must be two \(162, 162\) matrices, got \(161, 161\)"):
        heat_smooth(v, f, np.ones(len(v)), sigma=1.0, laplacian=(L[:-1, :-1], M[:-1, :-1]))
