"""Built-in synthetic faces: exact ground truth, reproducibility, topology, atlases.

Everything here has a known answer: the scan vertices are images of their canonical
coordinates ``st`` under the closed-form face map, so positions, landmarks and texture
colours can be checked exactly against :func:`mmbuild.datasets.synth.surface.evaluate` and
:func:`mmbuild.datasets.synth.texture.texture_color`.
"""

import numpy as np
import pytest

from mmbuild.datasets import synth
from mmbuild.landmarks import INNER_LIP, JAW, LEFT_EYE, MIRROR_68, NOSE_TIP, OUTER_LIP, RIGHT_EYE, canonical_68
from mmbuild.mesh import check_mesh, face_normals, vertex_normals

SMALL = dict(n_vertices=6000, texture_size=128)


def _boundary_loops(faces):
    """Boundary loops (lists of vertex ids) of an oriented triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = int(faces.max()) + 1
    und = np.sort(e, axis=1)
    _, inv, cnt = np.unique(und[:, 0] * n + und[:, 1], return_inverse=True, return_counts=True)
    b = e[cnt[inv] == 1]
    nxt = {}
    for u, v in b:
        assert u not in nxt, "non-manifold boundary vertex"
        nxt[int(u)] = int(v)
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        assert v == start, "boundary edges do not close into loops"
        loops.append(loop)
    return loops


def _euler(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    n_e = len(np.unique(e[:, 0] * (faces.max() + 1) + e[:, 1]))
    return len(np.unique(faces)) - n_e + len(faces)


def _bilinear(img, uv):
    """Sample an (H, W, 3) image (row 0 = top) at uv (origin bottom-left)."""
    H, W, _ = img.shape
    x = uv[:, 0] * W - 0.5
    y = (1.0 - uv[:, 1]) * H - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, W - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, H - 2)
    fx = np.clip(x - x0, 0, 1)[:, None]
    fy = np.clip(y - y0, 0, 1)[:, None]
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x0 + 1] * fx * (1 - fy)
            + img[y0 + 1, x0] * (1 - fx) * fy + img[y0 + 1, x0 + 1] * fx * fy)


def _area_weights(v, f):
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    w = np.bincount(f.ravel(), np.repeat(a, 3), len(v))
    return w / w.sum()


def test_same_seed_same_scan():
    kw = dict(SMALL, identity=np.linspace(-1, 1, 12), expression=[0.3, 0.2, 0, 0], mouth_hole=True,
              noise_mm=0.2, pose="random", atlas="shuffled")
    a, b = synth.make_face(seed=7, **kw), synth.make_face(seed=7, **kw)
    for name in ("vertices", "faces", "uv", "faces_uv", "texture", "landmarks"):
        np.testing.assert_array_equal(getattr(a.mesh, name), getattr(b.mesh, name), err_msg=name)
    np.testing.assert_array_equal(a.st, b.st)
    np.testing.assert_array_equal(a.rotation, b.rotation)


def test_different_seeds_give_different_meshing():
    a, b = synth.make_face(seed=1, **SMALL), synth.make_face(seed=2, **SMALL)
    # no vertex of one scan sits at (or within 0.01 mm of) a vertex of the other ...
    from scipy.spatial import cKDTree
    d, _ = cKDTree(a.mesh.vertices).query(b.mesh.vertices)
    assert np.mean(d < 0.01) < 0.01
    # ... though both sample the same surface at the same density
    v, f = a.mesh.vertices, a.mesh.faces
    edge = np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1).mean()
    assert np.median(d) < 0.6 * edge
    assert not (a.mesh.n_faces == b.mesh.n_faces and np.array_equal(a.mesh.faces, b.mesh.faces))


def test_vertices_are_the_surface_at_their_st():
    ident, expr = np.random.default_rng(3).standard_normal(synth.N_IDENTITY), [0.5, 0.4, 0.3, 0.2]
    face = synth.make_face(identity=ident, expression=expr, seed=4, **SMALL)
    # unposed and noise-free: bit-for-bit the closed-form surface
    np.testing.assert_array_equal(face.mesh.vertices, synth.evaluate(face.st, identity=ident, expression=expr))
    posed = synth.make_face(identity=ident, expression=expr, seed=4, pose="random", **SMALL)
    np.testing.assert_array_equal(posed.st, face.st)          # the pose does not change the meshing
    R, t = posed.rotation, posed.translation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(posed.mesh.vertices,
                               synth.evaluate(posed.st, identity=ident, expression=expr) @ R.T + t, atol=1e-9)
    np.testing.assert_allclose(posed.to_canonical(posed.mesh.vertices), face.mesh.vertices, atol=1e-9)
    assert synth.in_domain(face.st).all()


def test_landmarks_are_the_posed_surface_at_landmark_st():
    ident = np.random.default_rng(5).standard_normal(8)
    face = synth.make_face(identity=ident, expression=[0.6, 0, 0, 0], pose="random", seed=11, **SMALL)
    expect = synth.evaluate(synth.LANDMARK_ST, identity=ident, expression=[0.6, 0, 0, 0])
    np.testing.assert_allclose(face.mesh.landmarks, expect @ face.rotation.T + face.translation, atol=1e-9)
    np.testing.assert_array_equal(face.landmark_st, synth.LANDMARK_ST)
    assert face.mesh.landmarks.shape == (68, 3)


def test_pose_is_within_the_stated_range_and_explicit_pose_is_used():
    for seed in range(6):
        f = synth.make_face(seed=seed, pose="random", n_vertices=1500, texture_size=16)
        assert np.linalg.norm(f.translation) <= 100.0 + 1e-9
        # the face's forward axis stays within about 30 deg yaw / 15 deg pitch of +z
        fwd = f.rotation @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(fwd[2])) < 36.0
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    f = synth.make_face(seed=0, pose=(R, [1.0, 2.0, 3.0]), n_vertices=1500, texture_size=16)
    np.testing.assert_array_equal(f.rotation, R)
    np.testing.assert_allclose(f.mesh.landmarks, synth.evaluate(synth.LANDMARK_ST) @ R.T + [1, 2, 3], atol=1e-9)


def test_mesh_is_a_valid_outward_disc_and_mouth_hole_adds_one_loop():
    closed = synth.make_face(seed=8, **SMALL)
    check_mesh(closed.mesh)
    assert len(_boundary_loops(closed.mesh.faces)) == 1
    assert _euler(closed.mesh.faces) == 1                      # a topological disc
    v, f = closed.mesh.vertices, closed.mesh.faces
    n = face_normals(v, f)
    radial = v[f].mean(axis=1) * [1.0, 0.0, 1.0]             # away from the vertical axis
    assert np.mean(np.einsum("ij,ij->i", n, radial) > 0) > 0.97

    for expr in (None, [1.0, 0, 0, 0]):
        holed = synth.make_face(seed=8, mouth_hole=True, expression=expr, **SMALL)
        loops = _boundary_loops(holed.mesh.faces)
        assert len(loops) == 2
        assert _euler(holed.mesh.faces) == 0                   # an annulus
        inner = min(loops, key=len)
        st = holed.st[inner]
        # the inner loop runs exactly along the inner lip lines, between the inner mouth corners
        assert np.abs(st[:, 0]).max() <= abs(synth.LANDMARK_ST[60, 0]) + 1e-12
        up, low = synth.inner_lip_lines(st[:, 0])
        assert np.minimum(np.abs(st[:, 1] - up), np.abs(st[:, 1] - low)).max() < 1e-9
        assert (np.abs(st[:, 1] - up) < 1e-9).sum() > 8 and (np.abs(st[:, 1] - low) < 1e-9).sum() > 8
        for i in INNER_LIP:                                     # the inner-lip landmarks lie on it
            assert np.min(np.abs(synth.LANDMARK_ST[i, 1] - np.array(synth.inner_lip_lines(
                synth.LANDMARK_ST[i:i + 1, 0])))) < 1e-9
    # an open jaw opens the hole: the inner lips are far apart
    lm = holed.mesh.landmarks
    assert np.linalg.norm(lm[62] - lm[66]) > 15.0


def test_mean_face_is_mirror_symmetric():
    lm = synth.evaluate(synth.LANDMARK_ST)
    np.testing.assert_allclose(lm[MIRROR_68] * [-1, 1, 1], lm, atol=1e-6)
    np.testing.assert_array_equal(synth.LANDMARK_ST[MIRROR_68] * [-1, 1], synth.LANDMARK_ST)
    st = np.random.default_rng(0).uniform([-1.9, -90], [1.9, 110], (2000, 2))
    np.testing.assert_allclose(synth.evaluate(st * [-1, 1]), synth.evaluate(st) * [-1, 1, 1], atol=1e-9)
    # subject's right is -x
    assert lm[36, 0] < 0 < lm[45, 0] and lm[0, 0] < 0 < lm[16, 0]


def test_identity_variation_is_a_few_millimetres():
    face = synth.make_face(seed=0, n_vertices=8000, texture_size=16)
    st = face.st
    mean = synth.evaluate(st)
    w = _area_weights(mean, face.mesh.faces)
    rng = np.random.default_rng(12)
    rms, peak = [], []
    for _ in range(12):
        d = np.linalg.norm(synth.evaluate(st, identity=synth.random_identity(rng)) - mean, axis=1)
        rms.append(np.sqrt(np.sum(w * d ** 2)))
        peak.append(d.max())
    # stated range: a random identity moves the face 2-5 mm RMS on average, at most ~20 mm
    assert 2.0 < np.mean(rms) < 5.0
    assert min(rms) > 0.5 and max(peak) < 20.0
    # the appearance components change colour only
    a = np.zeros(synth.N_IDENTITY)
    a[-3:] = 2.0
    np.testing.assert_array_equal(synth.evaluate(st, identity=a), mean)
    assert np.abs(synth.texture_color(st[:500], identity=a, texture_seed=1)
                  - synth.texture_color(st[:500], texture_seed=1)).mean() > 0.02


def test_expressions_move_the_right_features():
    base = synth.evaluate(synth.LANDMARK_ST)

    def lm(k, w=1.0):
        e = np.zeros(synth.N_EXPRESSION)
        e[k] = w
        return synth.evaluate(synth.LANDMARK_ST, expression=e)

    jaw, smile, brow, pucker = (lm(synth.EXPRESSION_NAMES.index(n)) for n in synth.EXPRESSION_NAMES)
    assert base[57, 1] - jaw[57, 1] > 10.0 and base[8, 1] - jaw[8, 1] > 10.0   # chin, lower lip drop
    assert np.abs(jaw[list(RIGHT_EYE) + list(LEFT_EYE)] - base[list(RIGHT_EYE) + list(LEFT_EYE)]).max() < 1e-6
    assert (smile[[48, 54], 1] - base[[48, 54], 1] > 2.5).all()                   # mouth corners up
    assert smile[54, 0] - base[54, 0] > 1.5 and base[48, 0] - smile[48, 0] > 1.5   # ... and out
    assert (brow[[19, 24], 1] - base[[19, 24], 1] > 4.0).all()                     # brows up
    assert (pucker[[51, 57], 2] - base[[51, 57], 2] > 3.0).all()                   # lips forward
    assert (np.abs(pucker[[48, 54], 0]) < np.abs(base[[48, 54], 0]) - 1.0).all()   # ... and together
    for e in (jaw, smile, brow, pucker):
        np.testing.assert_allclose(e[MIRROR_68] * [-1, 1, 1], e, atol=1e-6)    # all symmetric


def test_nose_tip_is_the_most_forward_point():
    face = synth.make_face(seed=3, n_vertices=20000, texture_size=16)
    v = face.mesh.vertices
    tip = face.mesh.landmarks[NOSE_TIP]
    assert v[:, 2].max() <= tip[2] + 1e-6
    assert np.linalg.norm(v[np.argmax(v[:, 2])] - tip) < 2.0
    assert np.argmax(canonical_68()[:, 2]) == NOSE_TIP


def test_shuffled_atlas_shows_the_same_colours_as_the_contiguous_one():
    a = synth.make_face(seed=5, n_vertices=6000, texture_size=512, atlas="contiguous")
    b = synth.make_face(seed=5, n_vertices=6000, texture_size=512, atlas="shuffled")
    np.testing.assert_array_equal(a.st, b.st)                  # same scan, different atlas
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.mesh.faces_uv, a.mesh.faces)
    assert check_mesh(b.mesh).has_texture
    # the shuffled atlas is cut: triangles on chart boundaries have their own uv entries
    assert b.mesh.uv.shape[0] > b.mesh.n_vertices
    assert b.mesh.faces_uv.max() == b.mesh.uv.shape[0] - 1
    corners = a.mesh.faces.ravel()
    ca = _bilinear(a.mesh.texture, a.mesh.uv[a.mesh.faces_uv.ravel()])
    cb = _bilinear(b.mesh.texture, b.mesh.uv[b.mesh.faces_uv.ravel()])
    d = np.abs(ca - cb).max(axis=1)
    assert d.mean() < 0.015 and np.percentile(d, 99) < 0.1
    truth = synth.texture_color(a.st[corners], identity=a.identity)
    assert np.abs(cb - truth).max(axis=1).mean() < 0.02
    # the charts really are moved around: uv of the two atlases are not related affinely
    X = np.c_[a.mesh.uv[a.mesh.faces_uv.ravel()], np.ones(corners.size)]
    Y = b.mesh.uv[b.mesh.faces_uv.ravel()]
    resid = Y - X @ np.linalg.lstsq(X, Y, rcond=None)[0]
    assert np.abs(resid).mean() > 0.05


def test_texture_has_features_and_detail():
    st = synth.LANDMARK_ST
    c = synth.texture_color(st, texture_seed=3)
    skin = synth.texture_color(np.array([[0.6, 10.0]]), texture_seed=3)[0]     # the cheek
    iris_st = np.array([[(st[37, 0] + st[40, 0]) / 2, (st[37, 1] + st[40, 1]) / 2]])
    assert synth.texture_color(iris_st, texture_seed=3)[0].mean() < 0.6 * skin.mean()
    mid_lips = np.array([(st[51] + st[62]) / 2, (st[57] + st[66]) / 2])     # inside the vermilion
    lips = synth.texture_color(mid_lips, texture_seed=3).mean(axis=0)
    assert lips[0] / lips[1] > skin[0] / skin[1] * 1.1                          # lips are redder
    assert c[list(OUTER_LIP)].shape == (12, 3)
    # fine detail for optical flow: the skin varies at the millimetre scale
    s = np.linspace(0.5, 0.7, 400)
    row = synth.texture_color(np.c_[s, np.full_like(s, 5.0)], texture_seed=3).mean(axis=1)
    assert np.std(np.diff(row)) > 1e-3
    # the detail pattern follows texture_seed (by default the identity)
    assert np.abs(synth.texture_color(st, texture_seed=4) - c).max() > 0.02


def test_canonical_68_is_the_mean_face_landmarks():
    c = canonical_68()
    assert c.shape == (68, 3) and c.dtype == np.float64
    np.testing.assert_allclose(c, synth.evaluate(synth.LANDMARK_ST), atol=0.01)
    np.testing.assert_array_equal(c[MIRROR_68] * [-1, 1, 1], c)
    c[0] = 0.0                                                   # a copy: the canonical set is unchanged
    assert canonical_68()[0, 0] < -60
    assert 80.0 < canonical_68()[NOSE_TIP, 2] < 95.0              # origin ~85 mm behind the nose tip
    jaw = canonical_68()[list(JAW)]
    assert (np.diff(jaw[:9, 1]) < 0).all()                       # the contour runs down to the chin


@pytest.mark.parametrize("n", [8000, 30000, 250000])
def test_vertex_count_is_as_requested(n):
    face = synth.make_face(n_vertices=n, seed=n, texture_size=16, mouth_hole=(n == 250000))
    assert abs(face.mesh.n_vertices - n) <= 0.15 * n
    assert face.st.shape == (face.mesh.n_vertices, 2)
    # no unused vertices, no degenerate triangles
    assert np.unique(face.mesh.faces).size == face.mesh.n_vertices
    assert check_mesh(face.mesh).n_faces == face.mesh.n_faces


def test_noise_moves_vertices_along_the_normals():
    clean = synth.make_face(seed=9, **SMALL)
    noisy = synth.make_face(seed=9, noise_mm=0.5, **SMALL)
    np.testing.assert_array_equal(clean.st, noisy.st)
    d = noisy.mesh.vertices - clean.mesh.vertices
    n = vertex_normals(clean.mesh.vertices, clean.mesh.faces)
    along = np.einsum("ij,ij->i", d, n)
    assert 0.45 < along.std() < 0.55
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.abs(along), atol=1e-9)
    assert 0.2 < np.linalg.norm(noisy.mesh.landmarks - clean.mesh.landmarks, axis=1).mean() < 0.8


def test_database_is_reproducible_and_varied():
    a = synth.make_database(3, seed=4, n_vertices=2000, texture_size=16, expressions=True)
    b = synth.make_database(3, seed=4, n_vertices=2000, texture_size=16, expressions=True)
    assert [f.mesh.name for f in a] == ["synth_000", "synth_001", "synth_002"]
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.mesh.vertices, fb.mesh.vertices)
        np.testing.assert_array_equal(fa.identity, fb.identity)
    assert not np.allclose(a[0].identity, a[1].identity)
    assert len({f.mesh.n_vertices for f in a}) > 1 or not np.array_equal(a[0].mesh.faces, a[1].mesh.faces)
    assert all(((f.expression >= 0) & (f.expression <= 1)).all() for f in a)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="identity"):
        synth.evaluate(np.zeros((1, 2)), identity=np.zeros(synth.N_IDENTITY + 1))
    with pytest.raises(ValueError, match=r"st must have shape \(k, 2\)"):
        synth.evaluate(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="atlas"):
        synth.make_face(atlas="photo", n_vertices=1000)
    with pytest.raises(ValueError, match="expression"):
        synth.make_face(expression=[2.0], n_vertices=1000)
    with pytest.raises(ValueError, match="rotation"):
        synth.make_face(pose=(np.ones((3, 3)), np.zeros(3)), n_vertices=1000)
    with pytest.raises(ValueError, match="n_vertices"):
        synth.make_face(n_vertices=10)
