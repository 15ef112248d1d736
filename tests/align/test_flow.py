"""Optical flow in UV space: recovery of known warps, holes, textureless patches, composition."""

import cv2
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from mmbuild.align.flow import _thin_plate_fit, compose_maps, estimate_flow, flow_to_map, map_to_flow, warp_by_flow
from mmbuild.align.tps import dense_map, fit_tps
from mmbuild.align.warps import identity_map, warp_image, warp_mask
from mmbuild.errors import InputError

N = 512  # image size
M = 24  # extra texture around the source crop, so every target pixel has real content


def make_texture(n, seed=0):
    """Deterministic detailed texture in [0, 1]: noise at five scales plus Gaussian blobs."""
    rng = np.random.default_rng(seed)
    img = np.zeros((n, n))
    for sigma, amp in ((1, 0.25), (2, 0.35), (4, 0.5), (8, 0.6), (16, 0.6)):
        z = cv2.GaussianBlur(rng.standard_normal((n, n)), (0, 0), sigma)
        img += amp * z / z.std()
    yy, xx = np.mgrid[:n, :n]
    for _ in range(60):
        cx, cy = rng.uniform(0, n, 2)
        r, amp = rng.uniform(2, 25), rng.uniform(-1.5, 1.5)
        img += amp * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
    return ((img - img.min()) / (img.max() - img.min())).astype(np.float32)


def smooth_field(n, mean_mag=5.0, seed=1):
    """Sum of three low-frequency sinusoids per component; mean |f| = 5 px, max ~11 px."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:n, :n] / n
    f = np.zeros((n, n, 2))
    for c in range(2):
        for _ in range(3):
            fx, fy = rng.uniform(0.5, 2.0, 2)
            phase = rng.uniform(0, 2 * np.pi)
            f[..., c] += rng.uniform(0.5, 1) * np.sin(2 * np.pi * (fx * xx + fy * yy) + phase)
    return f * (mean_mag / np.linalg.norm(f, axis=2).mean())


def sample(base, x, y):
    """Cubic-spline samples of ``base`` at pixel positions (x, y) (exact ground truth)."""
    return map_coordinates(base.astype(np.float64), [y, x], order=3, mode="mirror").astype(
        np.float32)


def make_pair(base, flow):
    """source = centre crop of base; target(p) = source(p + flow(p)), using the texture around
    the crop where p + flow leaves it."""
    yy, xx = np.mgrid[:N, :N].astype(float)
    target = sample(base, xx + M + flow[..., 0], yy + M + flow[..., 1])
    return target, base[M:M + N, M:M + N].copy()


def lands_inside(flow):
    yy, xx = np.mgrid[:N, :N]
    qx, qy = xx + flow[..., 0], yy + flow[..., 1]
    return (qx >= 0) & (qx <= N - 1) & (qy >= 0) & (qy <= N - 1)


def epe(a, b):
    return np.linalg.norm(np.asarray(a, float) - b, axis=2)


@pytest.fixture(scope="module")
def base():
    return make_texture(N + 2 * M)


@pytest.fixture(scope="module")
def truth():
    f = smooth_field(N)
    mag = np.linalg.norm(f, axis=2)
    assert 4.9 < mag.mean() < 5.1 and 10 < mag.max() < 13
    return f


@pytest.fixture(scope="module")
def pair(base, truth):
    return make_pair(base, truth)


def test_recovers_known_smooth_warp(pair, truth):
    target, source = pair
    flow = estimate_flow(target, source)
    assert flow.shape == (N, N, 2) and flow.dtype == np.float32
    e = epe(flow, truth)[lands_inside(truth)]
    assert e.mean() < 0.3  # measured 0.036
    assert np.percentile(e, 99) < 0.5  # measured 0.13
    # The convention: sampling the source at p + flow reproduces the target.
    back = warp_by_flow(source, flow)
    ok = np.isfinite(back) & lands_inside(truth)
    assert np.abs(back - target)[ok].mean() < 0.01 * (target.max() - target.min())


def test_identical_images_give_zero_flow(pair):
    _, source = pair
    flow = estimate_flow(source, source)
    assert epe(flow, 0).max() < 0.05


def test_multichannel_and_any_scale_input(base, pair, truth):
    # A colour-like texture plus a "shape" channel in millimetres: same flow.
    target, source = pair
    t3 = np.dstack([target, 0.5 + 0.5 * target ** 2, 1 - target, 80 + 30 * target])
    s3 = np.dstack([source, 0.5 + 0.5 * source ** 2, 1 - source, 80 + 30 * source])
    flow = estimate_flow(t3, s3)
    assert epe(flow, truth)[lands_inside(truth)].mean() < 0.3


def test_masked_holes_do_not_wreck_the_flow(pair, truth):
    target, source = pair
    yy, xx = np.mgrid[:N, :N]
    d_t = np.hypot(xx - 200, yy - 150)
    d_s = np.hypot(xx - 300, yy - 330)
    mt, ms = d_t > 40, d_s > 45  # a black disk hole in each image, at different places
    T = np.where(mt, target, 0).astype(np.float32)
    S = np.where(ms, source, 0).astype(np.float32)
    flow, conf = estimate_flow(T, S, mask=mt, source_mask=ms, return_confidence=True)
    e = epe(flow, truth)
    # Pixels whose true source lies in the source hole.
    q_hole = np.hypot(xx + truth[..., 0] - 300, yy + truth[..., 1] - 330)
    far = (d_t > 52) & (q_hole > 57) & lands_inside(truth)
    ring = mt & (q_hole > 45) & ~far & lands_inside(truth)
    assert e[far].mean() < 0.15  # measured 0.037, as without holes
    assert e[ring].mean() < 0.3  # measured 0.053 within 12 px of a hole
    # Inside the holes the flow is interpolated, not garbage (measured 0.23 / 0.16 px).
    assert e[~mt].mean() < 0.6 and e[~mt].max() < 1.5
    assert e[mt & (q_hole <= 45)].mean() < 0.6
    assert conf.shape == (N, N) and conf.min() >= 0 and conf.max() <= 1
    assert np.all(conf[~mt] == 0)
    # NaN marks missing data as well as a mask does.
    T_nan = np.where(mt, target, np.nan).astype(np.float32)
    S_nan = np.where(ms, source, np.nan).astype(np.float32)
    np.testing.assert_allclose(estimate_flow(T_nan, S_nan), flow, atol=1e-4)


def test_textureless_patch_takes_flow_from_neighbours(base, truth):
    flat = base.copy()
    flat[M + 200:M + 300, M + 180:M + 300] = 0.5  # 100 x 120 px constant patch
    target, source = make_pair(flat, truth)
    flow, conf = estimate_flow(target, source, return_confidence=True)
    yy, xx = np.mgrid[:N, :N]
    qx, qy = xx + truth[..., 0], yy + truth[..., 1]
    patch = (qy >= 200) & (qy < 300) & (qx >= 180) & (qx < 300)
    e = epe(flow, truth)
    assert conf[patch].mean() < 0.1
    assert e[patch].mean() < 1.5 and e[patch].max() < 3.0  # measured 0.63 / 1.37; |flow| ~ 5
    assert e[~patch & lands_inside(truth)].mean() < 0.15


def test_outside_zero_and_max_flow(pair, truth):
    target, source = pair
    mask = np.ones((N, N), bool)
    mask[:, :100] = False
    flow = estimate_flow(target, source, mask=mask, outside="zero", max_flow_px=6.0)
    assert np.all(flow[~mask] == 0)
    assert np.linalg.norm(flow, axis=2).max() <= 6.0 + 1e-4
    filled = estimate_flow(target, source, mask=mask)
    # The smooth extension stays finite and near the true flow next to the mask edge.
    assert np.all(np.isfinite(filled))
    assert epe(filled, truth)[:, 90:100].mean() < 1.0


def test_other_methods_run(pair, truth):
    target, source = pair
    inside = lands_inside(truth)
    for kw in (dict(preset="medium"), dict(preset="fast"), dict(method="farneback")):
        assert epe(estimate_flow(target, source, **kw), truth)[inside].mean() < 0.3, kw


def test_compose_maps_equals_analytic_composition():
    H, W = 120, 150
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[:H, :W].astype(float)
    flow = np.stack([3 * np.sin(xx / 17.0) + 1.5, 2 * np.cos(yy / 13.0) - 0.5], axis=2)
    # Affine map_a (a TPS through affinely related points): bilinear is exact.
    pts = rng.uniform(10, 110, (10, 2))
    A, b = np.array([[1.02, 0.05], [-0.03, 0.97]]), np.array([4.0, -2.5])
    map_a = dense_map(fit_tps(pts, pts @ A.T + b), (H, W))
    q = np.stack([xx, yy], axis=2) + flow
    combined = compose_maps(map_a, flow)
    assert combined.shape == (H, W, 2) and combined.dtype == np.float32
    interior = (q[..., 0] >= 0) & (q[..., 0] <= W - 1) & (q[..., 1] >= 0) & (q[..., 1] <= H - 1)
    assert interior.mean() > 0.8
    assert np.abs(combined - (q @ A.T + b))[interior].max() < 1e-3
    # Smooth non-affine map_a: within the bilinear error of its displacement (|d''| / 8).
    disp = np.stack([5 * np.sin(xx / 20.0), 4 * np.cos((xx + yy) / 25.0)], axis=2)
    map_b = (np.stack([xx, yy], axis=2) + disp).astype(np.float32)
    exact = q + np.stack([5 * np.sin(q[..., 0] / 20.0),
                          4 * np.cos((q[..., 0] + q[..., 1]) / 25.0)], axis=2)
    bound = max(5 / 20.0**2, 4 * 2 / 25.0**2) / 8 * 2 + 1e-4
    assert np.abs(compose_maps(map_b, flow) - exact)[interior].max() < bound
    # Zero flow leaves the map unchanged; identity map turns the flow into a map.
    np.testing.assert_allclose(compose_maps(map_b, np.zeros((H, W, 2))), map_b, atol=1e-4)
    np.testing.assert_allclose(compose_maps(identity_map((H, W)), flow), q, atol=1e-4)
    np.testing.assert_allclose(map_to_flow(flow_to_map(flow)), flow, atol=1e-4)


def test_tps_then_flow_recovers_a_known_correspondence(base):
    # Ground truth: reference pixel p shows scan pixel g(p) = p + affine-ish + wiggle.
    yy, xx = np.mgrid[:N, :N].astype(float)
    wiggle = smooth_field(N, mean_mag=3.0, seed=7)
    gx = 1.03 * xx + 0.02 * yy - 8 + 3 * np.sin(2 * np.pi * yy / N) + wiggle[..., 0]
    gy = -0.01 * xx + 0.98 * yy + 6 + wiggle[..., 1]
    scan = base[M:M + N, M:M + N]
    reference = sample(base, gx + M, gy + M)  # reference(p) = scan(g(p))
    ref_pts = np.random.default_rng(8).uniform(60, N - 60, (20, 2))
    ij = np.round(ref_pts).astype(int)
    scan_pts = np.stack([gx[ij[:, 1], ij[:, 0]], gy[ij[:, 1], ij[:, 0]]], axis=1)
    ref_pts = ij.astype(float)
    map_tps = dense_map(fit_tps(ref_pts, scan_pts), (N, N))
    warped = warp_image(scan, map_tps)
    valid = warp_mask(np.ones((N, N), bool), map_tps)
    flow = estimate_flow(reference, warped, source_mask=valid)
    combined = compose_maps(map_tps, flow)
    truth = np.stack([gx, gy], axis=2)
    inside = (gx >= 0) & (gx <= N - 1) & (gy >= 0) & (gy <= N - 1)
    assert epe(map_tps, truth)[inside].mean() > 1.0  # the TPS alone is not enough here
    assert epe(combined, truth)[inside].mean() < 0.3


def test_thin_plate_fill_is_exact_for_affine_and_smooth_in_holes():
    H, W = 150, 170
    yy, xx = np.mgrid[:H, :W].astype(np.float32)
    w = np.ones((H, W), np.float32)
    hole = (np.abs(yy - 70) < 30) & (np.abs(xx - 90) < 35)
    w[hole] = 0
    affine = np.stack([0.3 * xx - 0.2 * yy + 5, 0.01 * xx + 2], axis=2)
    out = _thin_plate_fit(affine, w, stride=8, length=4.0, decay=1e9)
    assert np.abs(out - affine).max() < 1e-3
    smooth = np.stack([4 * np.sin(xx / 40.0) * np.cos(yy / 50.0), 3 * np.cos(xx / 30.0)], axis=2)
    out = _thin_plate_fit(smooth.astype(np.float32), w, stride=8, length=4.0)
    assert epe(out, smooth)[hole].max() < 0.3  # |smooth| up to 4-5 px across a 60 x 70 hole


def test_bad_input_is_rejected(pair):
    target, source = pair
    with pytest.raises(InputError, match="source"):
        estimate_flow(target, source[:-1])
    with pytest.raises(InputError, match="method"):
        estimate_flow(target, source, method="tvl1")
    with pytest.raises(InputError, match="preset"):
        estimate_flow(target, source, preset="slow")
    with pytest.raises(InputError, match="mask"):
        estimate_flow(target, source, mask=np.ones((5, 5), bool))
    with pytest.raises(InputError, match="source_mask"):
        estimate_flow(target, source, source_mask=np.zeros((N, N), bool))
    with pytest.raises(InputError, match="target"):
        estimate_flow(np.zeros((4, 4)), np.zeros((4, 4)))
    with pytest.raises(InputError, match="smooth"):
        estimate_flow(target, source, smooth=-1)
    with pytest.raises(InputError, match="max_flow_px"):
        estimate_flow(target, source, max_flow_px=0)
    with pytest.raises(InputError, match="flow"):
        compose_maps(identity_map((8, 8)), np.zeros((8, 8, 3)))


def test_recovers_known_warp_of_real_skin_texture(truth):
    # A real face photo (menpo3d's james.jpg, BSD-3): pores, stubble, eyebrows, and smooth
    # skin that a textured synthetic image does not have.
    from conftest import require_data

    path = require_data("menpo3d-james", "james.jpg")
    photo = cv2.imread(str(path))[450:1150, 220:920, ::-1]  # the left view's face, RGB
    base = cv2.resize(photo, (N + 2 * M, N + 2 * M), interpolation=cv2.INTER_AREA)
    base = base.astype(np.float32) / 255
    target = np.dstack([make_pair(base[..., c], truth)[0] for c in range(3)])
    source = base[M:M + N, M:M + N]
    e = epe(estimate_flow(target, source), truth)[lands_inside(truth)]
    assert e.mean() < 0.3  # measured 0.051 (0.082 with preset="medium")
    assert np.percentile(e, 99) < 1.0  # measured 0.27
