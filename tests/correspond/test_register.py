"""Decimated copies for the spectral work, and the extrinsic registration of the reference."""

import numpy as np
import pytest

from mmbuild.correspond.register import decimate, register_to_scan
from mmbuild.datasets import synth
from mmbuild.datasets.synth.faces import _rotation
from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import eigenbasis
from mmbuild.geometry.procrustes import procrustes
from mmbuild.mesh import closest_points


@pytest.fixture(scope="module")
def two_faces():
    ident = np.random.default_rng(2).standard_normal(6) * 0.5
    ref = synth.make_face(identity=ident, n_vertices=4000, seed=1, texture_size=256).mesh
    scan = synth.make_face(identity=ident, n_vertices=12000, seed=2, texture_size=256).mesh
    return ref, scan


def test_decimate_keeps_the_surface_and_labels_every_vertex(two_faces):
    _, scan = two_faces
    dec = decimate(scan, 3000)
    m = dec.mesh
    assert 0.8 * 3000 <= m.n_vertices <= 1.2 * 3000
    assert m.faces.min() >= 0 and m.faces.max() < m.n_vertices
    assert dec.labels.shape == (scan.n_vertices,) and dec.labels.max() < m.n_vertices
    assert m.vertex_colors is not None and m.vertex_colors.shape == (m.n_vertices, 3)
    assert m.landmarks is None and scan.landmarks is not None  # input untouched
    # every kept original vertex lies near the vertex it was merged into
    ok = dec.labels >= 0
    assert ok.mean() > 0.99
    d = np.linalg.norm(scan.vertices[ok] - m.vertices[dec.labels[ok]], axis=1)
    assert np.percentile(d, 99) < 4.0
    with pytest.raises(InputError, match="n_target"):
        decimate(scan, 10)


def test_the_registration_similarity_fit_recovers_a_transform():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((50, 3))
    R = _rotation(*np.deg2rad([20.0, -10.0, 5.0]))
    Y = 1.3 * X @ R.T + [1.0, 2.0, 3.0]
    R2, s, t = procrustes(X, Y)
    assert np.allclose(R2, R) and np.isclose(s, 1.3) and np.allclose(t, [1, 2, 3])
    _, s1, _ = procrustes(X, Y, scale=False)
    assert s1 == 1.0


def _moved_remesh(two_faces, dx):
    """The scan moved by 15° and 30 mm, the reference's 30 eigenfunctions and landmarks, and a
    poor initial map: the reference turned 6° and shifted ``dx`` mm before the same motion."""
    ref, scan = two_faces
    R = _rotation(*np.deg2rad([15.0, 5.0, -5.0]))
    t = np.array([10.0, -30.0, 12.0])
    basis = eigenbasis(ref.vertices, ref.faces, k=30)
    _, lm_face, lm_bary = closest_points(ref.vertices, ref.faces, ref.landmarks)
    init = (ref.vertices @ _rotation(*np.deg2rad([6.0, 0.0, 0.0])).T + [dx, 0.0, 0.0]) @ R.T + t
    return ref, scan.transformed(R, t), basis, lm_face, lm_bary, init


def test_registration_recovers_the_landmarks_of_a_moved_remesh(two_faces):
    """The same face remeshed and moved by 15° and 30 mm; the registration starts from a point
    map that is 8 mm and 6° off and carries the landmarks to about a millimetre."""
    ref, moved, basis, lm_face, lm_bary, init = _moved_remesh(two_faces, 8.0)
    reg = register_to_scan(ref.vertices, ref.faces, basis.evecs, lm_face, lm_bary, moved.vertices,
                           moved.faces, init, schedule=(3, 6, 10, 20, 30))
    err = np.linalg.norm(reg.landmarks - moved.landmarks, axis=1)
    print(f"\nregistration of a remeshed, moved face: landmark error mean {err.mean():.2f} mm, "
          f"max {err.max():.2f}; rms {reg.rms:.2f} mm")
    assert err.mean() < 1.5  # measured 1.05 mm (from 12.9 mm at the start)
    assert np.allclose(reg.rotation @ reg.rotation.T, np.eye(3), atol=1e-9) and reg.scale == 1.0
    assert reg.vertices.shape == ref.vertices.shape and not np.shares_memory(reg.vertices, ref.vertices)


@pytest.mark.parametrize("dx", [8.0, 20.0])
def test_curvature_features_pull_a_remeshed_face_into_place(two_faces, dx):
    """The same face remeshed and moved, the start ``dx`` mm and 6° off, no colour: with its
    smoothed mean curvature as a closest-point feature (``shape_weight``) the landmarks come to
    a few tenths of a millimetre; position alone leaves them sliding (measured 0.27 / 0.39 mm
    against 1.05 / 2.22 mm for dx = 8 / 20)."""
    ref, moved, basis, lm_face, lm_bary, init = _moved_remesh(two_faces, dx)
    err = {}
    for w in (0.0, 20.0):
        reg = register_to_scan(ref.vertices, ref.faces, basis.evecs, lm_face, lm_bary, moved.vertices,
                               moved.faces, init, schedule=(3, 6, 10, 20, 30), color_weight=0.0, shape_weight=w)
        err[w] = np.linalg.norm(reg.landmarks - moved.landmarks, axis=1)
    print(f"\nremeshed face from {dx:.0f} mm off: landmark error {err[20.0].mean():.2f} mm with curvature, "
          f"{err[0.0].mean():.2f} mm without")
    assert err[20.0].mean() < 0.6 and err[20.0].max() < 1.5
    assert err[20.0].mean() < 0.5 * err[0.0].mean()


def test_the_similarity_solved_with_the_displacement_undoes_a_placement_too_small(two_faces):
    """The same face remeshed, moved and 1.15 times larger, started from a map of the reference
    at its own size (as the rigid search leaves two different faces, too small): with
    ``similarity`` the rotation and scale are solved with the displacement and the scale is
    found; without, the penalised displacement only partly stretches the face."""
    ref, moved, basis, lm_face, lm_bary, init = _moved_remesh(two_faces, 0.0)
    c = moved.vertices.mean(axis=0)
    big = moved.replace(vertices=c + 1.15 * (moved.vertices - c), landmarks=c + 1.15 * (moved.landmarks - c))
    err, scale = {}, {}
    for on in (False, True):
        reg = register_to_scan(ref.vertices, ref.faces, basis.evecs, lm_face, lm_bary, big.vertices, big.faces,
                               init, schedule=(3, 6, 10, 20, 30), scale=True, smooth=1e-2, similarity=on)
        err[on] = np.linalg.norm(reg.landmarks - big.landmarks, axis=1).mean()
        scale[on] = reg.scale
        assert np.allclose(reg.rotation @ reg.rotation.T, np.eye(3), atol=1e-9)
    print(f"\nface 1.15x larger than placed: landmark error {err[True]:.2f} mm (scale {scale[True]:.3f}) with the "
          f"similarity, {err[False]:.2f} mm (scale {scale[False]:.3f}) without")
    assert abs(scale[True] - 1.15) < 0.03 and abs(scale[False] - 1.0) < 0.03
    assert err[True] < 1.5 and err[True] < 0.6 * err[False]


@pytest.mark.parametrize("angles", [(0.0, 0.0, 0.0), (25.0, -40.0, 10.0), (90.0, 0.0, 60.0), (0.0, 180.0, 0.0),
                                    (150.0, 70.0, -120.0)])
def test_rigid_placement_finds_any_pose_without_landmarks(two_faces, angles):
    """The same face, remeshed, turned by any rotation and moved by 80 mm: the landmark-free
    search recovers the rotation to within 2° and the landmarks to within 1.5 mm."""
    from mmbuild.correspond.register import rigid_placement

    ref, scan = two_faces
    R = _rotation(*np.deg2rad(angles))
    t = np.array([40.0, -60.0, 30.0])
    moved = scan.transformed(R, t)
    pl = rigid_placement(ref.vertices, ref.faces, moved.vertices, moved.faces)
    truth = procrustes(ref.landmarks, moved.landmarks, scale=False)
    dR = pl.transform.rotation @ truth.rotation.T
    deg = np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    err = np.linalg.norm(pl.transform.apply(ref.landmarks) - moved.landmarks, axis=1)
    assert deg < 2.0 and err.mean() < 1.5, (deg, err.mean())
    assert abs(pl.transform.scale - 1.0) < 0.03 and pl.overlap > 0.9 and pl.hypotheses == 140
    assert pl.score < 1.0


def test_rigid_placement_of_a_face_on_a_larger_head_and_bad_input(two_faces):
    """The scan carries more than the reference (a cropped reference is placed on the whole
    face) and is scaled by 1.1: placed to within 2 mm, the scale found; bad arguments are named."""
    from mmbuild.correspond.register import rigid_placement

    ref, scan = two_faces
    keep = ref.vertices[:, 1] > ref.landmarks[33, 1] - 5.0  # the reference above the mouth only
    fk = ref.faces[keep[ref.faces].all(axis=1)]
    used = np.unique(fk)
    remap = np.full(ref.n_vertices, -1)
    remap[used] = np.arange(len(used))
    R = _rotation(*np.deg2rad([10.0, 30.0, -15.0]))
    moved = scan.transformed(R, [5.0, 10.0, -20.0])
    big = moved.vertices * 1.1
    pl = rigid_placement(ref.vertices[used], remap[fk], big, moved.faces)
    err = np.linalg.norm(pl.transform.apply(ref.landmarks) - moved.landmarks * 1.1, axis=1)
    assert err.mean() < 2.0 and abs(pl.transform.scale - 1.1) < 0.03, (err.mean(), pl.transform.scale)
    with pytest.raises(InputError, match="scan_vertices"):
        rigid_placement(ref.vertices, ref.faces, big[:, :2], moved.faces)
    with pytest.raises(InputError, match="scale_range"):
        rigid_placement(ref.vertices, ref.faces, big, moved.faces, scale_range=(1.1, 1.3))


def test_coarse_icp_of_many_starts_at_once_recovers_a_known_motion(two_faces):
    """The rigid search's batched coarse ICP: starts a few degrees or a millimetre from a known
    rotation + translation of the scan converge to it exactly; a start far from the scan finds
    nothing and keeps its pose, scored at ``cap`` for every point."""
    from scipy.spatial import cKDTree

    from mmbuild.correspond.register import _coarse_icp
    from mmbuild.mesh import vertex_normals

    _, scan = two_faces
    V0 = np.asarray(scan.vertices)
    R_true, t_true = _rotation(*np.deg2rad([10.0, -25.0, 5.0])), np.array([3.0, -4.0, 12.0])
    V = V0 @ R_true.T + t_true
    nV = vertex_normals(V, scan.faces)
    rng = np.random.default_rng(0)
    P_idx = rng.choice(len(V0), 400, replace=False)
    P, nP = V0[P_idx], vertex_normals(V0, scan.faces)[P_idx]
    T = np.arange(len(V))
    starts = [R_true @ _rotation(*np.deg2rad(a)) for a in ((0, -5.0, 3.0), (0, 0, 0))]
    R0 = np.array(starts + [R_true])
    t0 = np.array([t_true, t_true + [0, 1.0, 0], t_true + [500.0, 0, 0]])
    R, t, score, kept = _coarse_icp(P, nP, V, nV, (T, cKDTree(V)), R0, t0, cap=10.0, iterations=30)
    for h in range(2):
        assert np.abs(R[h] - R_true).max() < 1e-9 and np.abs(t[h] - t_true).max() < 1e-9 and score[h] < 1e-9
    assert np.array_equal(R[2], R0[2]) and np.array_equal(t[2], t0[2]) and score[2] == 10.0
    assert np.array_equal(kept, [0, 1, 2])
    # successive halving: after one iteration only the two best starts go on (the far one,
    # scored at cap, is dropped) and they reach the same pose as without pruning
    R2, t2, score2, kept2 = _coarse_icp(P, nP, V, nV, (T, cKDTree(V)), R0[::-1], t0[::-1], cap=10.0, iterations=30,
                                        survivors=2, prune_after=1)
    assert np.array_equal(kept2, [1, 2])
    np.testing.assert_allclose(R2, R[1::-1], atol=1e-9)
    np.testing.assert_allclose(t2, t[1::-1], atol=1e-9)
    assert (score2 < 1e-9).all()
