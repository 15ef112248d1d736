import numpy as np
import pytest

from mmbuild.geometry.procrustes import procrustes
from mmbuild.mesh import TexturedMesh
from mmbuild.uv.placement import fit_circle, fit_sphere, heuristic_rotation, place


def random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@pytest.mark.parametrize("seed", range(5))
def test_coope_circle_exact(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1e3, 1e3, 2)
    r = rng.uniform(1, 500)
    # a partial arc, as face landmarks cover only the front of the head
    a = rng.uniform(-1.2, 1.2, 30)
    pts = c + r * np.stack([np.cos(a), np.sin(a)], 1)
    fit = fit_circle(pts)
    assert np.abs(fit.center - c).max() < 1e-9 * max(1, r)
    assert abs(fit.radius - r) < 1e-9 * max(1, r)
    assert fit.rms < 1e-9 * r


@pytest.mark.parametrize("seed", range(5))
def test_coope_sphere_exact(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1e3, 1e3, 3)
    r = rng.uniform(1, 500)
    d = rng.standard_normal((40, 3))
    d[:, 2] = np.abs(d[:, 2])  # one hemisphere only
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    fit = fit_sphere(c + r * d)
    assert np.abs(fit.center - c).max() < 1e-9 * max(1, r)
    assert abs(fit.radius - r) < 1e-9 * max(1, r)


def test_coope_degrades_gracefully_with_noise():
    """Centre error grows smoothly with the noise level (never jumps)."""
    rng = np.random.default_rng(0)
    c, r = np.array([10.0, -5.0, 3.0]), 90.0
    d = rng.standard_normal((68, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    errors = []
    for sigma in (0.0, 0.1, 0.5, 2.0):
        errs = []
        for trial in range(50):
            pts = c + r * d + sigma * rng.standard_normal(d.shape)
            fit = fit_sphere(pts)
            errs.append(np.linalg.norm(fit.center - c))
            assert abs(fit.radius - r) < 0.2 + 4 * sigma
        errors.append(np.mean(errs))
    assert errors[0] < 1e-9
    # error is of the order of sigma / sqrt(k) * a geometry factor: bounded and monotone
    assert errors[1] < errors[2] < errors[3]
    assert errors[3] < 2.0  # sigma = 2 mm on 68 points: centre within 2 mm on average


def test_coope_rejects_degenerate():
    with pytest.raises(ValueError, match="collinear"):
        fit_circle(np.stack([np.arange(5.0), 2 * np.arange(5.0)], 1))
    with pytest.raises(ValueError, match=r"shape \(k, 3\)"):
        fit_sphere(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="at least 4"):
        fit_sphere(np.eye(3))


def test_landmark_procrustes_exact():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((68, 3)) * 50
    R = random_rotation(rng)
    s, t = 1.7, rng.standard_normal(3) * 100
    b = s * a @ R.T + t
    R2, s2, t2 = procrustes(a, b)
    assert np.allclose(R2, R, atol=1e-10) and abs(s2 - s) < 1e-10 and np.allclose(t2, t, atol=1e-8)
    assert np.linalg.det(R2) > 0


def test_place_recovers_canonical_pose_from_landmarks():
    from mmbuild.landmarks import canonical_68

    rng = np.random.default_rng(7)
    canon = canonical_68()
    R = random_rotation(rng)
    t = rng.uniform(-200, 200, 3)
    lm = canon @ R.T + t
    verts = lm + 0.01 * rng.standard_normal(lm.shape)
    faces = np.array([[0, 1, 2], [2, 3, 4]], dtype=np.int64)
    mesh = TexturedMesh(verts, faces, landmarks=lm)
    pl = place(mesh, projection="cylindrical")
    assert np.allclose(pl.rotation, R.T, atol=1e-9)
    placed = pl.apply(lm)
    # the circle through the placed landmarks in the z-x plane is centred on the y axis
    fit = fit_circle(placed[:, [2, 0]])
    assert np.abs(fit.center).max() < 1e-8
    assert abs(placed[:, 1].mean()) < 1e-9
    assert np.allclose(pl.invert(placed), lm, atol=1e-9)
    sph = place(mesh, projection="spherical")
    assert np.abs(fit_sphere(sph.apply(lm)).center).max() < 1e-8


def test_place_without_landmarks_uses_area_centroid():
    # A closed cube surface offset from the origin: the area-weighted centroid is its centre.
    import trimesh

    box = trimesh.creation.box(extents=(2, 4, 6))
    v = np.asarray(box.vertices) + [5.0, -3.0, 2.0]
    mesh = TexturedMesh(v, np.asarray(box.faces, dtype=np.int64))
    pl = place(mesh)
    assert np.allclose(pl.translation, [-5.0, 3.0, -2.0], atol=1e-12)
    assert np.allclose(pl.rotation, np.eye(3)) and np.isnan(pl.radius)
    assert pl.method == "centroid+keep"


def test_pca_heuristic_orientation():
    """A face-like bump (elongated in y, wider on top, bulging towards +z) in a random pose is
    brought back to the canonical axes."""
    rng = np.random.default_rng(1)
    X, Y = np.meshgrid(np.linspace(-1, 1, 60), np.linspace(-1.4, 1.4, 80))
    keep = (X / (0.75 + 0.25 * (Y + 1.4) / 2.8)) ** 2 + (Y / 1.4) ** 2 <= 1
    x, y = 60 * X[keep], 60 * Y[keep]
    z = 30 * np.exp(-(X[keep] ** 2 + Y[keep] ** 2) * 4) - 10 * X[keep] ** 2
    pts = np.stack([x, y, z], 1)
    R = random_rotation(rng)
    est = heuristic_rotation(pts @ R.T, method="pca")
    assert np.allclose(est @ R, np.eye(3), atol=0.05)


def test_closest_points_on_a_mesh_match_brute_force():
    from meshes import cylinder
    from mmbuild.mesh import closest_points

    v, f, _, _ = cylinder(radius=30, n_theta=24, n_y=8, theta_range=(-1, 1))
    rng = np.random.default_rng(0)
    q = rng.uniform([-30, -70, 0], [30, 70, 40], (200, 3))
    c, fi, b = closest_points(v, f, q, candidates=len(f))
    # brute force over a dense sampling of every triangle
    s = rng.dirichlet([1, 1, 1], 300)
    samples = np.einsum("sk,fkd->fsd", s, v[f]).reshape(-1, 3)
    d_brute = np.sqrt(((q[:, None] - samples[None]) ** 2).sum(-1)).min(1)
    d = np.linalg.norm(c - q, axis=1)
    assert (d <= d_brute + 1e-9).all() and np.abs(d - d_brute).max() < 1.5
    assert np.allclose((b[:, :, None] * v[f[fi]]).sum(1), c)
    assert (b >= -1e-12).all() and np.allclose(b.sum(1), 1)
