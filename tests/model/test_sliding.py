"""Groupwise sliding (mmbuild.model.sliding): known answers on analytic surfaces."""

import numpy as np
import pytest

from mmbuild.model.sliding import model_targets, slide_step, surface_gradients


def _surface(xy):
    """An analytic face-sized surface (mm) over grid positions ``xy`` (..., 2): a dome with a
    nose-like ridge and two bumps, so that sliding along it in any direction changes its shape."""
    x, y = xy[..., 0], xy[..., 1]
    z = 40.0 - 0.01 * ((x - 30) ** 2 + 0.5 * (y - 30) ** 2) \
        + 12.0 * np.exp(-((x - 30) ** 2) / 18.0 - ((y - 32) ** 2) / 200.0) \
        + 5.0 * np.exp(-((x - 18) ** 2 + (y - 22) ** 2) / 30.0) + 4.0 * np.exp(-((x - 42) ** 2 + (y - 40) ** 2) / 40.0)
    return np.stack([x, y, z], -1)


def _misregistration(h, w, n, rng, amp=1.5):
    """Smooth local offsets of each scan's sample grid (grid pixels): two Gaussian blobs per
    scan pushing the samples along the surface (no rigid part for Procrustes to take)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    u = np.zeros((n, h, w, 2))
    for i in range(n):
        for _ in range(2):
            c = rng.uniform(0.3, 0.7, 2) * [w, h]
            v = rng.normal(size=2)
            u[i] += amp * v / np.linalg.norm(v) * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / (2 * (0.12 * w) ** 2))[..., None]
    return u


def test_model_targets_mean_and_full_rank():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 40, 3))
    present = np.ones((5, 40), bool)
    np.testing.assert_allclose(model_targets(A, present, n_components=0), np.broadcast_to(A.mean(0), A.shape))
    np.testing.assert_allclose(model_targets(A, present, n_components=4), A, atol=1e-10)
    # one component: the best rank-1 approximation of the centred data (Eckart-Young)
    Y = (A - A.mean(0)).reshape(5, -1)
    U, s, Vt = np.linalg.svd(Y, full_matrices=False)
    np.testing.assert_allclose(model_targets(A, present, n_components=1),
                               A.mean(0) + (s[0] * np.outer(U[:, 0], Vt[0])).reshape(A.shape), atol=1e-10)


def test_model_targets_ignore_missing_points():
    A = np.zeros((3, 4, 3))
    A[:, :, 0] = [[1, 1, 1, 1], [3, 3, 3, 3], [100, 5, 5, 5]]
    present = np.ones((3, 4), bool)
    present[2, 0] = False
    t = model_targets(A, present, n_components=0)
    assert t[0, 0, 0] == pytest.approx(2.0)  # (1 + 3) / 2: the missing 100 is not counted
    assert t[0, 1, 0] == pytest.approx(3.0)


def test_surface_gradients_exact_on_a_plane():
    yy, xx = np.mgrid[:7, :9].astype(np.float64)
    P = np.stack([2.0 * xx + 0.5 * yy, -xx + 3.0 * yy, 0.25 * xx + 1.0], -1)
    valid = np.ones((7, 9), bool)
    valid[3, 4] = False  # a hole: its neighbours use one-sided differences
    gx, gy, ok = surface_gradients(P, valid)
    assert not ok[3, 4] and ok[3, 3] and ok[0, 0] and ok[-1, -1]
    np.testing.assert_allclose(gx[ok], np.broadcast_to([2.0, -1.0, 0.25], (ok.sum(), 3)))
    np.testing.assert_allclose(gy[ok], np.broadcast_to([0.5, 3.0, 0.0], (ok.sum(), 3)))


def test_sliding_undoes_a_known_misregistration():
    """Six scans of one surface, each sampled on a grid pushed by its own smooth offset:
    sliding towards the group's mean finds the common parametrisation again."""
    rng = np.random.default_rng(3)
    h = w = 60
    n = 6
    grid = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1)
    u = _misregistration(h, w, n, rng, amp=3.0)
    region = np.zeros((h, w), bool)
    region[6:-6, 6:-6] = True
    valid = np.ones((n, h, w), bool)
    shift = np.zeros((n, h, w, 2))
    # the group can only agree on a common parametrisation: errors are counted from the
    # scans' mean offset (the one they start from, since sliding moves each towards the mean)
    before = np.linalg.norm((u - u.mean(0))[:, region], axis=-1).mean()
    for _ in range(10):
        pts = _surface(grid[None] + u + shift)
        st = slide_step(pts, valid, region, n_components=0, sigma_px=2.0, max_step_mm=1.0, mode="rigid")
        shift += st.displacement
    e = (u + shift)[:, region]
    after = np.linalg.norm(e - e.mean(0), axis=-1).mean()
    assert before > 0.5
    # what is left is mostly a rigid slide of a scan along the dome, which the Procrustes
    # alignment takes for a rotation (the test counts it, the model does not see it)
    assert after < 0.45 * before, (before, after)
    assert st.tangential_mm < 0.05


def test_prior_holds_the_start_where_it_is_sure():
    rng = np.random.default_rng(4)
    h = w = 40
    n = 4
    grid = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1)
    u = _misregistration(h, w, n, rng)
    pts = _surface(grid[None] + u)
    valid = np.ones((n, h, w), bool)
    region = np.ones((h, w), bool)
    calibrate = np.zeros((h, w), bool)
    calibrate[18:22, 18:22] = True
    free = slide_step(pts, valid, region, n_components=0, sigma_px=2.0, max_step_mm=10.0, mode="rigid")
    sure = slide_step(pts, valid, region, n_components=0, sigma_px=2.0, max_step_mm=10.0, mode="rigid",
                      prior_px=np.full((h, w), 1e-3), calibrate=calibrate)
    unsure = slide_step(pts, valid, region, n_components=0, sigma_px=2.0, max_step_mm=10.0, mode="rigid",
                        prior_px=np.full((h, w), 1e3), calibrate=calibrate)
    assert np.abs(sure.displacement).max() < 1e-3 * np.abs(free.displacement).max()
    np.testing.assert_allclose(unsure.displacement, free.displacement, atol=1e-4 * np.abs(free.displacement).max())
    assert sure.noise_mm > 0
    with pytest.raises(ValueError, match="calibrate"):
        slide_step(pts, valid, region, n_components=0, sigma_px=2.0, max_step_mm=1.0, prior_px=np.ones((h, w)))


def test_step_is_limited():
    rng = np.random.default_rng(5)
    h = w = 40
    grid = np.stack(np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float)), -1)
    u = _misregistration(h, w, 4, rng, amp=4.0)
    st = slide_step(_surface(grid[None] + u), np.ones((4, h, w), bool), np.ones((h, w), bool), n_components=0,
                    sigma_px=2.0, max_step_mm=0.5, mode="rigid")
    # the surface movement of the step (J d, J the derivative of each scan's surface along the
    # grid) is within the limit
    pts = _surface(grid[None] + u)
    move = []
    for i in range(4):
        gx, gy, _ = surface_gradients(pts[i], np.ones((h, w), bool))
        d = st.displacement[i].astype(np.float64)
        move.append(np.linalg.norm(gx * d[..., :1] + gy * d[..., 1:], axis=-1))
    assert 0.45 < np.max(move) <= 0.5 + 1e-5


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="points must have shape"):
        slide_step(np.zeros((2, 5, 5)), np.ones((2, 5, 5), bool), np.ones((5, 5), bool), n_components=0,
                   sigma_px=1.0, max_step_mm=1.0)
    with pytest.raises(ValueError, match="at least 2"):
        slide_step(np.zeros((1, 5, 5, 3)), np.ones((1, 5, 5), bool), np.ones((5, 5), bool), n_components=0,
                   sigma_px=1.0, max_step_mm=1.0)
