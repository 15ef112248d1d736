"""Candidate functions against known answers: curvature of spheres and cylinders, heat
geodesics against great-circle / Euclidean distance, HKS/WKS invariances, ICA unmixing."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay, cKDTree

from meshes import cylinder, grid_faces
from mmbuild.correspond.descriptors import (candidate_functions, eye_white_mask, hks, non_skin_mask, normalise_columns,
                                            texture_edges_distance, texture_ica, vertex_texture, wks)
from mmbuild.errors import InputError
from mmbuild.geometry.curvature import curvatures, log_abs, smoothed_mean_curvature
from mmbuild.geometry.geodesics import (HeatGeodesics, boundary_distance, heat_geodesic, landmark_distances,
                                        mask_distance)
from mmbuild.geometry.laplacian import eigenbasis
from mmbuild.geometry.topology import boundary_loops, nearest_vertices
from mmbuild.mesh import TexturedMesh


def icosphere(subdivisions=5, radius=1.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def fibonacci_sphere(n):
    """A second, unrelated triangulation of the unit sphere (convex hull of a spiral)."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    p = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    hull = trimesh.convex.convex_hull(p)
    return np.asarray(hull.vertices, dtype=np.float64), np.asarray(hull.faces, dtype=np.int64)


def bumpy(v):
    """Radial displacement by a smooth, asymmetric function (distinct eigenvalues).

    Strongly bumpy on purpose: on a near-sphere the high-energy WKS bands are almost
    constant (addition theorem of spherical harmonics), so their correlation between two
    meshes measures noise (it fell to 0.82 with half these amplitudes).
    """
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    x, y, z = u.T
    r = (1 + 0.35 * x * y + 0.3 * z ** 2 + 0.15 * x + 0.25 * np.exp(-((x - 0.6) ** 2 + (z - 0.5) ** 2) / 0.05)
         - 0.2 * np.exp(-((y + 0.7) ** 2 + x ** 2) / 0.08))
    return u * r[:, None]


def grid(n=80, size=1.0, jitter=0.3, seed=0):
    rng = np.random.default_rng(seed)
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g)
    p = np.c_[X.ravel(), Y.ravel()]
    inner = (p > 0).all(1) & (p < size).all(1)
    p[inner] += rng.uniform(-jitter, jitter, (inner.sum(), 2)) * (g[1] - g[0])
    tri = Delaunay(p).simplices.astype(np.int64)
    e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, ::-1]
    return np.c_[p, np.zeros(len(p))], tri


def annulus(r0=0.3, r1=1.0, n_rings=30):
    pts = []
    for i in range(n_rings + 1):
        r = r0 + (r1 - r0) * i / n_rings
        m = int(round(2 * np.pi * r * n_rings / (r1 - r0)))
        a = 2 * np.pi * (np.arange(m) + 0.5 * (i % 2)) / m
        pts.append(r * np.stack([np.cos(a), np.sin(a)], 1))
    p = np.concatenate(pts)
    tri = Delaunay(p).simplices.astype(np.int64)
    tri = tri[np.linalg.norm(p[tri].mean(1), axis=1) > r0 * 1.001]
    e1, e2 = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, ::-1]
    return np.c_[p, np.zeros(len(p))], tri


def rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


# --------------------------------------------------------------------------- curvature

@pytest.mark.parametrize("radius", [1.0, 40.0])
def test_sphere_curvature(radius):
    v, f = icosphere(4, radius)
    c = curvatures(v, f)
    assert np.mean(c.mean) == pytest.approx(1 / radius, rel=0.01)
    assert np.mean(c.gaussian) == pytest.approx(1 / radius ** 2, rel=0.01)
    assert np.abs(c.mean * radius - 1).max() < 0.03
    np.testing.assert_allclose(c.shape_index, 1.0, atol=1e-6)
    # inward-facing normals flip the sign of H and of the shape index, not K
    ci = curvatures(v, f[:, ::-1])
    assert np.mean(ci.mean) == pytest.approx(-1 / radius, rel=0.01)
    assert np.mean(ci.gaussian) == pytest.approx(1 / radius ** 2, rel=0.01)
    np.testing.assert_allclose(ci.shape_index, -1.0, atol=1e-6)


def test_cylinder_curvature_and_shape_index():
    R = 50.0
    v, f, _, y = cylinder(radius=R, height=200.0, n_theta=120, n_y=60)
    c = curvatures(v, f)
    inner = np.abs(y) < 80
    assert np.median(c.mean[inner]) == pytest.approx(1 / (2 * R), rel=0.02)
    assert np.abs(c.gaussian[inner]).max() < 1e-3 / R ** 2
    assert np.median(c.shape_index[inner]) == pytest.approx(0.5, abs=0.02)
    assert np.median(c.k1[inner]) == pytest.approx(1 / R, rel=0.03)
    # boundary rows are extrapolated from the interior (raw angle defect is ~1/h there)
    assert np.abs(c.gaussian).max() < 0.05 / R ** 2
    raw = curvatures(v, f, boundary="raw")
    assert np.abs(raw.gaussian[~inner]).max() > 10 / R ** 2


def test_smoothed_mean_curvature_known_answers():
    """A sphere keeps H = 1/R; the graph z = a cos(w x) (upward normals, small slope) has
    H = a w^2 cos(w x) / 2, which the smoothing scales by 1 / (1 + sigma^2 w^2 / 2)."""
    v, f = icosphere(4, 50.0)
    np.testing.assert_allclose(smoothed_mean_curvature(v, f, sigma=4.0), 1 / 50.0, rtol=0.03)
    xs = np.linspace(0.0, 100.0, 101)
    X, Y = np.meshgrid(xs, xs)
    a, w, sigma = 0.3, 2 * np.pi / 25.0, 4.0
    v = np.stack([X.ravel(), Y.ravel(), a * np.cos(w * X.ravel())], axis=1)
    f = grid_faces(101, 101)
    H = smoothed_mean_curvature(v, f, sigma=sigma)
    want = a * w ** 2 / 2 * np.cos(w * v[:, 0]) / (1 + 0.5 * sigma ** 2 * w ** 2)
    inner = (np.abs(v[:, 0] - 50) < 40) & (np.abs(v[:, 1] - 50) < 40)
    assert np.abs(H - want)[inner].max() < 0.02 * np.abs(want).max()
    with pytest.raises(InputError, match="winsorise"):
        smoothed_mean_curvature(v, f, winsorise=0.5)


def test_log_abs():
    x = np.array([0.0, -2.0, 3.0])
    np.testing.assert_allclose(log_abs(x, 1e-3), np.log(np.abs(x) + 1e-3))
    assert np.isfinite(log_abs(x)).all()
    with pytest.raises(InputError, match="eps"):
        log_abs(x, -1.0)


# --------------------------------------------------------------------------- heat geodesics

def test_heat_geodesic_sphere_great_circle():
    v, f = icosphere(5)
    heat = HeatGeodesics(v, f)
    for src in (0, 1234):
        d = heat.distance([src])
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        gc = np.arccos(np.clip(u @ u[src], -1, 1))
        m = gc > 0.05
        assert d[src] == 0
        assert np.mean(np.abs(d[m] - gc[m]) / gc[m]) < 0.03
    # one block solve = separate solves; several sources = distance to the nearest
    D = heat.distances([[0], [1234]])
    np.testing.assert_allclose(D[:, 0], heat.distance([0]), atol=1e-12)
    both = heat.distance([0, 1234])
    assert np.mean(np.abs(both - D.min(axis=1))) < 0.02


@pytest.mark.parametrize("mode", ["neumann", "average", "dirichlet"])
def test_heat_geodesic_plane_euclidean(mode):
    v, f = grid(90)
    src = int(np.argmin(np.linalg.norm(v[:, :2] - [0.35, 0.6], axis=1)))
    d = heat_geodesic(v, f, [src], boundary=mode)
    e = np.linalg.norm(v - v[src], axis=1)
    m = e > 0.05
    err = np.mean(np.abs(d[m] - e[m]) / e[m])
    assert err < {"neumann": 0.02, "average": 0.03, "dirichlet": 0.05}[mode], err


def test_heat_geodesic_backends_agree():
    v, f = grid(40)
    a = HeatGeodesics(v, f, backend="superlu").distances([[0], [700]])
    b = HeatGeodesics(v, f, backend="auto").distances([[0], [700]])
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_heat_geodesic_unreachable_and_validation():
    v1, f1 = icosphere(3)
    v = np.vstack([v1, v1 + [4.0, 0, 0], [[9.0, 9.0, 9.0]]])
    f = np.vstack([f1, f1 + len(v1)])
    heat = HeatGeodesics(v, f)
    d = heat.distance([0])
    assert np.isfinite(d[:len(v1)]).all() and np.isinf(d[len(v1):]).all()
    with pytest.raises(InputError, match="sources: vertex indices"):
        heat.distance([len(v) + 3])
    with pytest.raises(InputError, match="sources: contains no vertex"):
        heat.distance([len(v) - 1])
    with pytest.raises(InputError, match="boundary"):
        HeatGeodesics(v, f, boundary="robin")


def test_boundary_loops_and_distance_on_annulus():
    r0, r1 = 0.3, 1.0
    v, f = annulus(r0, r1)
    loops = boundary_loops(f)
    assert len(loops) == 2
    r = np.linalg.norm(v[:, :2], axis=1)
    np.testing.assert_allclose(r[loops[0]], r1, atol=1e-9)   # longest first: the rim
    np.testing.assert_allclose(r[loops[1]], r0, atol=1e-9)
    # surface on the left: the rim runs counter-clockwise, the hole clockwise
    for loop, sign in ((loops[0], 1), (loops[1], -1)):
        p = v[loop, :2]
        area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        assert np.sign(area) == sign
    assert boundary_loops(icosphere(2)[1]) == []
    heat = HeatGeodesics(v, f)
    d = boundary_distance(heat)
    exact = np.minimum(r - r0, r1 - r)
    m = exact > 0.05
    assert np.mean(np.abs(d[m] - exact[m]) / exact[m]) < 0.03
    per = boundary_distance(heat, per_loop=True)
    assert per.shape == (len(v), 2)
    inner = r < 0.9
    assert np.mean(np.abs(per[inner, 1] - (r[inner] - r0))) < 0.02
    with pytest.raises(InputError, match="closed"):
        boundary_distance(HeatGeodesics(*icosphere(2)))


def test_landmark_and_mask_distances():
    v, f = grid(60)
    heat = HeatGeodesics(v, f)
    ids = nearest_vertices(v, np.array([[0.2, 0.2, 0.0], [0.8, 0.5, 0.0]]))
    D = landmark_distances(heat, ids)
    assert D.shape == (len(v), 2)
    assert D[ids[0], 0] == 0 and D[ids[1], 1] == 0
    e = np.linalg.norm(v - v[ids[1]], axis=1)
    assert np.mean(np.abs(D[:, 1] - e)) < 0.01
    mask = v[:, 0] < 0.1
    dm = mask_distance(heat, mask)
    far = v[:, 0] > 0.2
    assert np.mean(np.abs(dm[far] - (v[far, 0] - 0.1))) < 0.02      # about one edge length
    assert (dm[mask] == 0).all()


# --------------------------------------------------------------------------- HKS / WKS

@pytest.fixture(scope="module")
def bumpy_pair():
    va, fa = icosphere(5)           # 10242 vertices
    vb, fb = fibonacci_sphere(9000)
    va, vb = bumpy(va), bumpy(vb)
    return (va, fa, eigenbasis(va, fa, k=60)), (vb, fb, eigenbasis(vb, fb, k=60))


def test_hks_wks_rigid_motion_invariant(bumpy_pair):
    (va, fa, ba), _ = bumpy_pair
    R = rotation(3)
    moved = va @ R.T + np.array([10.0, -3.0, 7.0])
    bm = eigenbasis(moved, fa, k=60)
    np.testing.assert_allclose(bm.evals, ba.evals, rtol=1e-9, atol=1e-12)
    for fn in (hks, wks):
        A, B = fn(ba), fn(bm)
        assert np.abs(A - B).max() < 1e-8 * np.abs(A).max()


def test_hks_wks_shapes_and_normalisation(bumpy_pair):
    (va, fa, ba), _ = bumpy_pair
    H = hks(ba)
    W = wks(ba)
    assert H.shape == (len(va), 30) and W.shape == (len(va), 100)
    one = ba.mass @ np.ones(len(va))
    np.testing.assert_allclose(one @ H, 1.0, rtol=1e-9)      # each time integrates to 1
    np.testing.assert_allclose(one @ W, 1.0, rtol=1e-9)
    assert (H > 0).all() and (W >= 0).all()
    H5 = hks(ba, times=[0.1, 1.0], scaled=False)
    direct = (ba.evecs ** 2) @ np.exp(-np.outer(ba.evals, [0.1, 1.0]))
    np.testing.assert_allclose(H5, direct, rtol=1e-12)


def test_hks_wks_stable_under_remeshing(bumpy_pair):
    (va, fa, ba), (vb, fb, bb) = bumpy_pair
    np.testing.assert_allclose(bb.evals[1:20], ba.evals[1:20], rtol=0.02)
    _, j = cKDTree(va).query(vb)            # nearest vertex of A for each vertex of B
    for fn, name in ((hks, "HKS"), (wks, "WKS")):
        A, B = fn(ba)[j], fn(bb)
        corr = np.array([np.corrcoef(A[:, i], B[:, i])[0, 1] for i in range(A.shape[1])])
        print(f"{name} correlation under remeshing: min {corr.min():.3f}, median {np.median(corr):.3f}, "
              f"fraction > 0.95: {np.mean(corr > 0.95):.2f}")
        assert np.mean(corr > 0.95) >= 0.95
        assert np.median(corr) > 0.98


# --------------------------------------------------------------------------- texture

def test_ica_unmixes_two_chromophores():
    rng = np.random.default_rng(0)
    n = 20000
    melanin = rng.uniform(0, 1, n)                       # non-Gaussian sources
    haem = rng.exponential(0.5, n)
    a_mel = np.array([0.25, 0.45, 0.7])                  # rises towards blue
    a_hb = np.array([0.2, 0.8, 0.45])                    # green peak
    od = 0.1 + np.outer(melanin, a_mel) + np.outer(haem, a_hb)
    rgb = np.exp(-od)
    res = texture_ica(rgb, seed=0)
    assert res.channels.shape == (n, 2) and res.error.shape == (n,)
    c_mel = np.corrcoef(res.channels[:, 0], melanin)[0, 1]
    c_hb = np.corrcoef(res.channels[:, 1], haem)[0, 1]
    assert c_mel > 0.95 and c_hb > 0.95, (c_mel, c_hb)      # order and sign recovered too
    assert res.error.max() < 1e-6                            # a two-chromophore mix is exact
    # off-model colours (a blue-grey "eyebrow") have a large reconstruction error
    odd = np.vstack([rgb, np.tile([0.2, 0.2, 0.35], (50, 1))])
    res2 = texture_ica(odd, seed=0, mask=np.r_[np.ones(n, bool), np.zeros(50, bool)])
    mask = non_skin_mask(res2.error)
    assert mask[n:].all() and mask[:n].mean() < 0.01


def test_eye_white_mask():
    rgb = np.array([[0.9, 0.88, 0.86], [0.8, 0.5, 0.4], [0.2, 0.2, 0.2], [0.95, 0.6, 0.6]])
    np.testing.assert_array_equal(eye_white_mask(rgb), [True, False, False, False])


def textured_grid(n=60, tex_size=256):
    v, f = grid(n)
    uv = v[:, :2].copy()                                  # the square is its own UV chart
    H = W = tex_size
    xs = (np.arange(W) + 0.5) / W
    tex = np.zeros((H, W, 3), np.float32)
    tex[:, :, 0] = xs[None, :]                            # red ramp in u
    tex[:, :, 1] = (1 - (np.arange(H) + 0.5) / H)[:, None]  # green ramp in v (row 0 = top = v 1)
    tex[:, :, 2] = 0.5
    return TexturedMesh(vertices=v, faces=f, uv=uv, faces_uv=f.copy(), texture=tex)


def test_vertex_texture_samples_through_uv():
    mesh = textured_grid()
    rgb = vertex_texture(mesh)
    u, vv = mesh.uv[:, 0], mesh.uv[:, 1]
    inside = (u > 1 / 256) & (u < 1 - 1 / 256) & (vv > 1 / 256) & (vv < 1 - 1 / 256)
    np.testing.assert_allclose(rgb[inside, 0], u[inside], atol=1e-5)
    np.testing.assert_allclose(rgb[inside, 1], vv[inside], atol=1e-5)
    np.testing.assert_allclose(rgb[:, 2], 0.5, atol=1e-6)
    vc = np.random.default_rng(0).uniform(0, 1, (mesh.n_vertices, 3)).astype(np.float32)
    coloured = TexturedMesh(mesh.vertices, mesh.faces, vertex_colors=vc)
    np.testing.assert_array_equal(vertex_texture(coloured), vc)
    with pytest.raises(InputError, match="neither a texture"):
        vertex_texture(TexturedMesh(mesh.vertices, mesh.faces))


def test_texture_edges_distance():
    mesh = textured_grid(70)
    img = np.zeros((256, 256), np.float32)
    img[:, 128:] = 1.0                                     # a vertical edge at u = 0.5
    heat = HeatGeodesics(mesh.vertices, mesh.faces)
    xy = np.stack([mesh.uv[:, 0] * 256 - 0.5, (1 - mesh.uv[:, 1]) * 256 - 0.5], 1)
    d = texture_edges_distance(heat, img, xy)
    exact = np.abs(mesh.vertices[:, 0] - 0.5)
    assert np.mean(np.abs(d - exact)) < 0.02
    with pytest.raises(InputError, match="no texture edge"):
        texture_edges_distance(heat, np.zeros((256, 256)), xy)


def test_candidate_functions_assembly():
    mesh = textured_grid(50)
    v, f = mesh.vertices, mesh.faces
    v = v + np.c_[np.zeros((len(v), 2)), 0.1 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1])]
    tex = mesh.texture.copy()
    tex[100:140, 60:200] = [0.9, 0.9, 0.9]                # an "eye white" band
    mesh = mesh.replace(vertices=v, texture=tex, landmarks=v[[10, 500, 1200]])
    basis = eigenbasis(v, f, k=30)
    names, F = candidate_functions(mesh, basis, n_hks=10, n_wks=20)
    assert F.shape == (len(v), len(names)) and len(set(names)) == len(names)
    assert np.isfinite(F).all()
    for want in ("mean_curvature", "shape_index", "boundary_distance", "hks_00", "wks_019", "red",
                 "ica_1", "eye_white_distance", "texture_edge_distance", "landmark_02"):
        assert want in names, want
    one = basis.mass @ np.ones(len(v))
    np.testing.assert_allclose(one @ F, 0, atol=1e-9)
    np.testing.assert_allclose(np.einsum("ij,ij->j", F, basis.mass @ F), 1, rtol=1e-9)
    names2, F2 = candidate_functions(mesh, basis, use_texture=False, landmarks=np.array([3, 4]),
                                     n_hks=0, n_wks=0)
    assert names2 == ["mean_curvature", "gaussian_curvature", "log_abs_mean_curvature",
                      "log_abs_gaussian_curvature", "shape_index", "boundary_distance",
                      "landmark_00", "landmark_01"]
    G = normalise_columns(np.c_[np.ones(len(v)), v[:, 0]], basis.mass)
    assert (G[:, 0] == 0).all()


def test_real_face_ict_facekit():
    from conftest import require_data

    from mmbuild.geometry.laplacian import submesh

    z = np.load(require_data("ict-facekit", "ict_facekit_light.npz"), allow_pickle=False)
    nf = int(z["face_vertex_range"][1])
    tri = z["triangles"].astype(np.int64)
    v, f, _ = submesh(z["neutral"].astype(np.float64) * 10.0, tri[(tri < nf).all(1)], np.arange(nf))  # mm
    loops = boundary_loops(f)
    assert len(loops) == 4                                   # rim, mouth, two eyes
    centres = np.array([v[lp].mean(0) for lp in loops[2:]])
    assert abs(centres[0, 0] + centres[1, 0]) < 2.0 and abs(centres[0, 1] - centres[1, 1]) < 2.0
    lm = z["landmarks68"].astype(np.int64)
    c = curvatures(v, f)
    nose_tip = lm[30]
    assert c.shape_index[nose_tip] > 0.8 and 1 / 30 < c.mean[nose_tip] < 1 / 5   # a convex cap, R 5-30 mm
    basis = eigenbasis(v, f, k=30)
    names, F = candidate_functions(TexturedMesh(v, f), basis, landmarks=lm[[30, 36, 45]], n_hks=5, n_wks=5)
    assert np.isfinite(F).all() and "boundary_distance" in names and "landmark_02" in names
    # per-loop distances: eye corners lie within a few mm of an eye hole; the mouth hole
    # (second longest loop, deep in the mouth) is nearer the inner lips than the nose tip
    D = boundary_distance(HeatGeodesics(v, f), per_loop=True)
    eye = D[:, 2:].min(axis=1)
    assert (eye[lm[[36, 39, 42, 45]]] < 6.0).all() and eye[nose_tip] > 30.0
    assert (D[lm[[62, 66]], 1] < D[nose_tip, 1] / 3).all()
