"""GMDS (Face2Face section 3) and the chord geodesics it runs on: known isometries, known weights."""

import numpy as np
import pytest
from scipy.spatial import Delaunay

from mmbuild.correspond.gmds import farthest_points, gmds, gmds_landmarks, mouth_weights
from mmbuild.geometry.geodesics import ChordGeodesics
from mmbuild.mesh import TexturedMesh

W_, H_ = 160.0, 120.0
HOLES = (((-35.0, 20.0), 12.0), ((30.0, 25.0), 8.0), ((10.0, -30.0), 10.0))


def _sheet(n, seed, radius, holes=HOLES):
    """A jittered triangulation of a 160 x 120 mm rectangle with holes, rolled onto a cylinder
    of ``radius`` (an isometry: the flat coordinates are the ground truth): (mesh, flat uv)."""
    rng = np.random.default_rng(seed)
    h = np.sqrt(W_ * H_ / n)
    xs, ys = np.meshgrid(np.arange(0, W_ + 1e-9, h), np.arange(0, H_ + 1e-9, h * np.sqrt(3) / 2))
    xs = xs + (np.arange(xs.shape[0])[:, None] % 2) * h / 2
    uv = np.stack([xs.ravel(), ys.ravel()], 1)
    uv = uv[uv[:, 0] <= W_]
    uv = np.clip(uv + rng.uniform(-0.15, 0.15, uv.shape) * h, 0, [W_, H_]) - [W_ / 2, H_ / 2]
    F = Delaunay(uv).simplices
    a = uv[F]
    cross = ((a[:, 1, 0] - a[:, 0, 0]) * (a[:, 2, 1] - a[:, 0, 1])
             - (a[:, 1, 1] - a[:, 0, 1]) * (a[:, 2, 0] - a[:, 0, 0]))
    cen = a.mean(1)
    rim = (np.abs(cen[:, 0]) > W_ / 2 - h) | (np.abs(cen[:, 1]) > H_ / 2 - h)
    keep = ~rim | (np.abs(cross) > 0.1 * h * h)  # no slivers along the outline
    for c, r in holes:
        keep &= np.linalg.norm(cen - c, axis=1) > r
    F = F[keep]
    F[cross[keep] < 0] = F[cross[keep] < 0][:, ::-1]
    used = np.unique(F)
    remap = -np.ones(len(uv), np.int64)
    remap[used] = np.arange(len(used))
    uv, F = uv[used], remap[F]
    V = np.stack([radius * np.sin(uv[:, 0] / radius), uv[:, 1], radius * np.cos(uv[:, 0] / radius)], 1)
    return TexturedMesh(vertices=V, faces=F.astype(np.int64), name=f"sheet-{seed}"), uv


def _roll(uv, radius):
    return np.stack([radius * np.sin(uv[:, 0] / radius), uv[:, 1], radius * np.cos(uv[:, 0] / radius)], 1)


def test_chord_geodesics_on_a_rolled_sheet():
    mesh, uv = _sheet(15000, 0, 45.0, holes=())
    src = np.random.default_rng(1).choice(mesh.n_vertices, 12, replace=False)
    D = ChordGeodesics(mesh.vertices, mesh.faces, rings=3).distances(src)
    T = np.linalg.norm(uv[:, None] - uv[src][None], axis=2)  # a convex flat domain: straight lines
    far = T > 5
    rel = np.abs(D - T)[far] / T[far]
    assert rel.mean() < 0.006 and np.percentile(rel, 95) < 0.015
    edges_only = ChordGeodesics(mesh.vertices, mesh.faces, rings=1).distances(src)
    assert np.mean(np.abs(edges_only - T)[far] / T[far]) > 3 * rel.mean()  # why the chords


def test_gmds_recovers_a_known_isometry():
    """The sheet rolled to two radii, triangulated differently; GMDS started from a smooth 8 mm
    distortion of the truth recovers the map to < 1 % of the diameter."""
    X, uv_x = _sheet(12000, 0, 70.0)
    Y, uv_y = _sheet(15000, 1, 45.0)
    wrong = uv_x + 8.0 * np.stack([np.sin(uv_x[:, 1] / 40), np.cos(uv_x[:, 0] / 50)], 1)
    res = gmds(X, Y, n_samples=100, start=_roll(wrong, 45.0))
    found = (res.bary_y[:, :, None] * uv_y[Y.faces[res.face_y]]).sum(1)
    err = np.linalg.norm(found - uv_x[res.samples_x], axis=1)
    start_err = np.linalg.norm(wrong[res.samples_x] - uv_x[res.samples_x], axis=1)
    diameter = np.hypot(W_, H_)
    print(f"\nGMDS on a known isometry: {start_err.mean():.2f} mm at the start -> {err.mean():.2f} mm "
          f"({100 * err.mean() / diameter:.2f} % of the diameter), stress {res.stress:.2f} mm")
    assert err.mean() < 0.01 * diameter
    assert err.mean() < 0.3 * start_err.mean()
    assert len(res.samples_x) == 100 and res.D_x.shape == (100, 100)
    np.testing.assert_allclose(res.D_x, res.D_x.T)


def test_mouth_weights_drop_the_geodesics_through_the_mouth():
    # three samples on a line: 0 and 2 on either side of the mouth (at 1), 3 beside 0
    D = np.array([[0, 10, 20, 3], [10, 0, 10, 11], [20, 10, 0, 21], [3, 11, 21, 0]], float)
    m = np.array([10.0, 0.0, 10.0, 11.0])
    W = mouth_weights(D, m, tol=1.0)
    assert W[0, 2] == 0 and W[2, 3] == 0  # through the mouth
    assert W[0, 3] == 1  # beside it
    assert (np.diag(W) == 0).all() and (W == W.T).all()
    # with sides (0 and 3 above, 1 at the lip, counted above, 2 below): only 0-2 and 3-2 cross
    W = mouth_weights(D, m, np.array([1, 1, -1, 1]), tol=1.0)
    assert W[0, 2] == 0 and W[2, 3] == 0 and W[0, 1] == 1 and W[1, 3] == 1


def test_farthest_points_seeds_and_region():
    v = np.random.default_rng(0).random((500, 3))
    idx = farthest_points(v, 20, seeds=[5, 7, 5])
    assert list(idx[:2]) == [5, 7] and len(set(idx.tolist())) == 20
    allowed = v[:, 0] < 0.5
    idx = farthest_points(v, 30, seeds=[int(np.flatnonzero(~allowed)[0])], allowed=allowed)
    assert allowed[idx[1:]].all()


def test_gmds_landmarks_follow_an_isometry():
    """Landmark transfer: the landmarks of the rolled sheet land where the isometry puts them."""
    X, uv_x = _sheet(12000, 2, 70.0)
    Y, uv_y = _sheet(12000, 3, 40.0)
    rng = np.random.default_rng(4)
    marks_uv = rng.uniform([-70, -50], [70, 50], (12, 2))
    marks_uv = marks_uv[[all(np.linalg.norm(p - c) > r + 4 for c, r in HOLES) for p in marks_uv]]
    Xl = X.replace(landmarks=_roll(marks_uv, 70.0))
    wrong = uv_x + 6.0 * np.stack([np.cos(uv_x[:, 1] / 35), np.sin(uv_x[:, 0] / 45)], 1)
    lm = gmds_landmarks(Xl, Y, n_samples=80, margin=1e3, start=_roll(wrong, 40.0))
    err = np.linalg.norm(lm - _roll(marks_uv, 40.0), axis=1)
    # where the start alone puts them: the start's displacement at the landmarks
    shift = 6.0 * np.stack([np.cos(marks_uv[:, 1] / 35), np.sin(marks_uv[:, 0] / 45)], 1)
    start_err = np.linalg.norm(_roll(marks_uv + shift, 40.0) - _roll(marks_uv, 40.0), axis=1)
    assert err.mean() < 0.015 * np.hypot(W_, H_) and err.mean() < 0.5 * start_err.mean(), (err, start_err)


def test_gmds_on_decimated_copies_maps_vertex_ids():
    """Seeds and the mouth are vertex ids of the full meshes, also when GMDS runs on decimated
    copies; the result is on the full meshes."""
    X, uv_x = _sheet(12000, 5, 70.0, holes=())
    near = np.linalg.norm(uv_x, axis=1) < 6
    mouth = (np.flatnonzero(near & (uv_x[:, 1] >= 0)), np.flatnonzero(near & (uv_x[:, 1] < 0)))
    seeds = np.array([int(np.argmin(np.linalg.norm(uv_x - c, axis=1))) for c in ([-60, 40], [60, -40])])
    assert max(mouth[0].max(), mouth[1].max(), seeds.max()) > 6000
    res = gmds(X, X, n_samples=30, seeds=seeds, mouth=mouth, decimate_to=3000, rounds=1, start=X.vertices)
    assert res.samples_x.max() < X.n_vertices and res.weights.sum() < 30 * 29  # some pairs dropped
    np.testing.assert_allclose(X.vertices[res.samples_x[:2]], X.vertices[seeds], atol=4.0)


@pytest.mark.parametrize("bad", ["few", "start"])
def test_gmds_validates(bad):
    X, _ = _sheet(3000, 0, 70.0, holes=())
    from mmbuild.errors import InputError

    with pytest.raises(InputError, match="n_samples" if bad == "few" else "start"):
        gmds(X, X, n_samples=2) if bad == "few" else gmds(X, X, start=np.zeros((3, 3)))
