"""Robust ICP fitting under the model prior (mmbuild.model.icp).

The model is built from synthetic identities evaluated on one triangulation of the canonical
(s, t) domain, so a model instance is a known surface over (s, t): the scans below are that
surface re-triangulated from a different sampling, rigidly moved, noisy and holed, and the
error is measured per template vertex against the known instance (correspondence, not only
distance to the surface).
"""

import numpy as np
import pytest
from scipy.interpolate import LinearNDInterpolator

from mmbuild.datasets import synth
from mmbuild.errors import InputError
from mmbuild.mesh import TexturedMesh, vertex_normals
from mmbuild.model.icp import fit_surface
from mmbuild.model.model import build_model

# s is an angle (radians), t a height (mm): scale s to mm before triangulating in (s, t)
ST_SCALE = np.array([80.0, 1.0])


def _smooth_colors(st, rng):
    base = np.array([0.75, 0.55, 0.45])
    f = rng.normal(0, 0.05, (3, 3))
    return np.clip(base + f[0] * np.sin(st[:, :1] * 2) + f[1] * np.cos(st[:, 1:] / 40) + f[2] * st[:, :1] * st[:, 1:] / 60,
                   0, 1)


@pytest.fixture(scope="module")
def model_and_st():
    base = synth.make_face(n_vertices=4000, seed=0)
    st, faces = base.st, base.mesh.faces
    rng = np.random.default_rng(0)
    shapes = np.stack([synth.evaluate(st, identity=rng.standard_normal(synth.N_IDENTITY)) for _ in range(30)])
    colors = np.stack([_smooth_colors(st, rng) for _ in range(30)])
    lm = np.argmin(((st[None] * ST_SCALE - synth.LANDMARK_ST[:, None] * ST_SCALE) ** 2).sum(-1), axis=1)
    model = build_model(shapes, colors, faces, landmark_indices=lm)
    return model, st


def _rotation(rng, max_deg):
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    ang = np.deg2rad(rng.uniform(0.5, 1.0) * max_deg)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _scan_of(model, st, truth, colors, *, seed, n_vertices=6000, noise=0.1, hole_mm=12.0, max_deg=20.0,
             shift=40.0, keep=None):
    """``truth`` re-triangulated from a fresh sampling, moved, noisy, with a hole: (scan, R, t)."""
    rng = np.random.default_rng(seed)
    other = synth.make_face(n_vertices=n_vertices, seed=seed)
    P = LinearNDInterpolator(st * ST_SCALE, truth)(other.st * ST_SCALE)
    C = None if colors is None else LinearNDInterpolator(st * ST_SCALE, colors)(other.st * ST_SCALE)
    ok = np.isfinite(P).all(1)
    if keep is not None:
        ok &= keep(other.st)
    f = other.mesh.faces
    fk = ok[f].all(1)
    if hole_mm:
        centre = P[np.flatnonzero(ok)[rng.integers(ok.sum())]]
        fk &= np.linalg.norm(np.nan_to_num(P)[f].mean(1) - centre, axis=1) > hole_mm
    used = np.unique(f[fk])
    remap = -np.ones(len(P), np.int64)
    remap[used] = np.arange(len(used))
    V, F = P[used], remap[f[fk]]
    V = V + rng.normal(0, noise, len(V))[:, None] * vertex_normals(V, F)
    R, t = _rotation(rng, max_deg), rng.normal(0, shift / np.sqrt(3), 3)
    lm = truth[model.landmark_indices] @ R.T + t
    scan = TexturedMesh(vertices=V @ R.T + t, faces=F, landmarks=lm, name=f"instance-{seed}",
                        vertex_colors=None if C is None else C[used].astype(np.float32))
    return scan, R, t


@pytest.mark.parametrize("with_landmarks", [True, False])
def test_fit_recovers_own_instances(model_and_st, with_landmarks):
    model, st = model_and_st
    errors = []
    for seed in (11, 12, 13):
        sample = model.sample(np.random.default_rng(seed))
        scan, R, t = _scan_of(model, st, sample.vertices, sample.colors, seed=seed)
        if not with_landmarks:
            scan = scan.replace(landmarks=None)
        fit = fit_surface(model, scan)
        truth = sample.vertices @ R.T + t
        err = np.linalg.norm(fit.vertices - truth, axis=1)
        errors.append(err.mean())
        assert fit.coverage > 0.8
        assert fit.rms < 0.3  # 0.1 mm noise
        np.testing.assert_allclose(fit.pose.rotation, R, atol=0.01)
        assert np.abs(fit.alpha - sample.alpha).max() < 0.5
        # colours recovered from the scan's vertex colours
        assert np.abs(fit.colors - sample.colors).mean() < 0.01
        if with_landmarks:
            assert fit.landmark_rms < 0.5
        # the hole: vertices over it have no match
        assert not fit.inliers.all()
    assert max(errors) < 0.5, errors


def test_partial_scan_and_refinement(model_and_st):
    model, st = model_and_st
    sample = model.sample(np.random.default_rng(21))
    # the right half of the face only, and a bump the model cannot express
    truth = sample.vertices.copy()
    bump_c = truth[np.argmin(np.abs(st[:, 0] - 0.5) + np.abs(st[:, 1] - 10) / 80)]
    bump = 3.0 * np.exp(-np.sum((truth - bump_c) ** 2, axis=1) / (2 * 8.0 ** 2))
    bumped = truth + bump[:, None] * vertex_normals(truth, model.faces)
    scan, R, t = _scan_of(model, st, bumped, None, seed=22, hole_mm=0, keep=lambda q: q[:, 0] > -0.2)
    plain = fit_surface(model, scan)
    refined = fit_surface(model, scan, refine=True)
    assert 0.3 < plain.coverage < 0.8
    # the left half found no surface: it is not matched, and the fit still recovers the shape
    left = st[:, 0] < -0.5
    assert not plain.inliers[left].any()
    moved = truth @ R.T + t
    assert np.linalg.norm(plain.vertices - moved, axis=1)[~left].mean() < 1.0
    # the refinement goes beyond the span: onto the bump
    near = (bump > 1.5) & np.isfinite(plain.residual)
    assert np.nanmean(refined.residual[near]) < 0.5 * np.nanmean(plain.residual[near])
    assert refined.rms < plain.rms


def test_refuses_scans_not_at_the_models_scale(model_and_st):
    model, st = model_and_st
    sample = model.sample(np.random.default_rng(31))
    scan, _, _ = _scan_of(model, st, sample.vertices, None, seed=31, hole_mm=0)
    # centimetres instead of millimetres
    with pytest.raises(InputError, match="scale"):
        fit_surface(model, scan.transformed(scale=0.1))
    # a patch of a few square centimetres is not a face
    patch, _, _ = _scan_of(model, st, sample.vertices, None, seed=32, hole_mm=0,
                           keep=lambda q: (np.abs(q[:, 0] - 0.6) < 0.15) & (np.abs(q[:, 1]) < 15))
    with pytest.raises(InputError, match="instance-32"):
        fit_surface(model, patch.replace(landmarks=None))
    # landmarks at another scale than the surface
    with pytest.raises(InputError, match="landmarks"):
        fit_surface(model, scan.replace(landmarks=scan.landmarks * 2.0))


def test_fit_does_not_mutate_inputs(model_and_st):
    model, st = model_and_st
    sample = model.sample(np.random.default_rng(41))
    scan, _, _ = _scan_of(model, st, sample.vertices, None, seed=41)
    before = scan.vertices.copy(), model.mean_shape.copy()
    fit_surface(model, scan)
    np.testing.assert_array_equal(scan.vertices, before[0])
    np.testing.assert_array_equal(model.mean_shape, before[1])
