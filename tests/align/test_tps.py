"""Thin-plate splines and dense warps: known answers (interpolation, affine maps, images)."""

import numpy as np
import pytest

from mmbuild.align.tps import TPS, dense_map, fit_tps, warp_to_reference
from mmbuild.align.warps import (coarse_axis, finite_pixels, identity_map, keep_where, upsample_coarse, warp_image,
                                 warp_mask)
from mmbuild.errors import InputError
from mmbuild.uv.layout import pixel_to_uv, uv_to_pixel

A = np.array([[0.93, 0.08], [-0.05, 1.06]])
B = np.array([11.5, -7.25])


def affine(p):
    return np.asarray(p, np.float64) @ A.T + B


def face_landmarks(n=68, size=1024, jitter=1.5, seed=0):
    """``n`` points, >= 0.6 * (region / sqrt(n)) apart, in the central 70 % of the image; their
    partners moved by a smooth face-scale field (mean ~17 px) plus iid jitter."""
    rng = np.random.default_rng(seed)
    lo, hi = 0.15 * size, 0.85 * size
    min_sep = 0.6 * (hi - lo) / np.sqrt(n)
    pts = []
    while len(pts) < n:
        c = rng.uniform(lo, hi, 2)
        if all(np.hypot(*(c - p)) >= min_sep for p in pts):
            pts.append(c)
    ref = np.array(pts)
    x, y = ref[:, 0] / size, ref[:, 1] / size
    d = np.stack([18 * np.sin(2.1 * np.pi * y + 0.3) + 8 * np.cos(1.3 * np.pi * x),
                  14 * np.cos(1.7 * np.pi * x - 0.5) + 6 * np.sin(2.5 * np.pi * y)], axis=1)
    return ref, ref + (size / 1024) * (d + rng.normal(0, jitter, (n, 2)))


# --- fit / evaluate ----------------------------------------------------------------------------


def test_interpolates_control_points_exactly():
    src, dst = face_landmarks(68)
    tps = fit_tps(src, dst)
    assert isinstance(tps, TPS) and tps.weights.shape == (68, 2) and tps.affine.shape == (3, 2)
    np.testing.assert_allclose(tps(src), dst, atol=1e-9, rtol=0)
    # Side conditions: no affine part in the kernel weights.
    np.testing.assert_allclose(tps.weights.sum(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(src.T @ tps.weights, 0, atol=1e-9)


def test_evaluation_is_chunked_consistently(monkeypatch):
    import mmbuild.align.tps as tps_mod

    src, dst = face_landmarks(30)
    tps = fit_tps(src, dst)
    q = np.random.default_rng(1).uniform(0, 1024, (1000, 2))
    whole = tps(q)
    monkeypatch.setattr(tps_mod, "_EVAL_BLOCK", 7 * 30)  # 7 points per chunk
    np.testing.assert_allclose(tps(q), whole, atol=1e-9, rtol=0)


def test_affine_map_is_reproduced_exactly():
    src = np.random.default_rng(2).uniform(50, 450, (25, 2))
    tps = fit_tps(src, affine(src))
    assert np.abs(tps.weights).max() < 1e-12
    np.testing.assert_allclose(tps.affine, np.vstack([B, A.T]), atol=1e-10)
    assert tps.bending_energy() < 1e-20
    # Dense map at stride 8, odd image size (last row / column not on the stride): every pixel.
    H, W = 389, 517
    m = dense_map(tps, (H, W), stride=8)
    assert m.shape == (H, W, 2) and m.dtype == np.float32
    exact = affine(identity_map((H, W)).reshape(-1, 2)).reshape(H, W, 2)
    assert np.abs(m - exact).max() < 1e-4


def test_coarse_grid_upsampling_is_exact_bilinear():
    H, W, s = 37, 53, 8
    xs, ys = coarse_axis(W, s), coarse_axis(H, s)
    assert xs[0] < 0 and xs[-1] > W - 1 and ys[0] < 0 and ys[-1] > H - 1
    np.testing.assert_allclose(np.diff(xs), s)
    gx, gy = np.meshgrid(xs, ys)
    vals = np.stack([3 + 0.25 * gx - 0.5 * gy, gx * 0 + 2.0], axis=2)
    up = upsample_coarse(vals, (H, W), s)
    yy, xx = np.mgrid[:H, :W]
    np.testing.assert_allclose(up[..., 0], 3 + 0.25 * xx - 0.5 * yy, atol=2e-5)
    np.testing.assert_allclose(up[..., 1], 2.0, atol=1e-6)
    with pytest.raises(InputError, match="values"):
        upsample_coarse(vals[:-1], (H, W), s)


@pytest.mark.parametrize("stride, mean_bound, max_bound", [(4, 0.003, 0.06), (8, 0.01, 0.15),
                                                           (16, 0.03, 0.45)])
def test_dense_map_matches_exact_evaluation_within_documented_bound(stride, mean_bound,
                                                                    max_bound):
    # 68 face-like landmarks at 1024^2 (the module docstring's setting). Exact evaluation on
    # every 3rd row and column (~116k pixels) plus all pixels within 12 px of a landmark,
    # where the kernel's curvature (and so the interpolation error) peaks.
    ref, scan = face_landmarks(68)
    tps = fit_tps(ref, scan)
    m = dense_map(tps, (1024, 1024), stride=stride).astype(np.float64)
    yy, xx = np.mgrid[:1024:3, :1024:3]
    near = np.concatenate([np.round(ref + np.array([dx, dy])) for dx in range(-12, 13, 2)
                           for dy in range(-12, 13, 2)]).astype(int)
    pts = np.concatenate([np.stack([xx.ravel(), yy.ravel()], 1), near])
    err = np.linalg.norm(m[pts[:, 1], pts[:, 0]] - tps(pts.astype(float)), axis=1)
    assert err.mean() < mean_bound
    assert err.max() < max_bound


def test_dense_map_refits_on_the_same_points_equal_a_fresh_evaluation():
    # the coarse grid's kernel block is kept per control-point set: refits with new targets on
    # the same points (the flow's anchoring) must give what evaluating the spline gives
    ref, _ = face_landmarks(68)
    ref = ref * 0.25
    rng = np.random.default_rng(1)
    xs, ys = coarse_axis(260, 8), coarse_axis(300, 8)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    for k in range(3):
        tps = fit_tps(ref, ref + rng.normal(scale=3.0, size=ref.shape), regularisation=0.5 * k)
        disp = (tps(grid) - grid).reshape(ys.size, xs.size, 2)
        expect = upsample_coarse(disp, (300, 260), 8) + identity_map((300, 260))
        np.testing.assert_array_equal(dense_map(tps, (300, 260), stride=8), expect)


def test_regularisation_smooths_towards_the_affine_least_squares_fit():
    src, dst = face_landmarks(40, size=512, jitter=4.0, seed=3)
    exact = fit_tps(src, dst)
    energies, residuals = [], []
    for lam in (0.0, 1e2, 1e4, 1e6):
        t = fit_tps(src, dst, regularisation=lam)
        energies.append(t.bending_energy())
        residuals.append(np.abs(t(src) - dst).max())
        assert t.regularisation == lam
    assert residuals[0] < 1e-9 and all(r > 1e-3 for r in residuals[1:])
    assert all(a > b for a, b in zip(energies, energies[1:]))  # smoother and smoother
    assert energies[0] == pytest.approx(exact.bending_energy())
    # lambda -> inf: the least-squares affine map through the pairs.
    huge = fit_tps(src, dst, regularisation=1e14)
    P = np.hstack([np.ones((len(src), 1)), src])
    lsq = np.linalg.lstsq(P, dst, rcond=None)[0]
    q = np.random.default_rng(4).uniform(0, 512, (200, 2))
    np.testing.assert_allclose(huge(q), np.hstack([np.ones((200, 1)), q]) @ lsq, atol=1e-3)


def test_regularisation_is_scale_consistent():
    # lambda is in squared coordinate units: scaling coordinates by s needs lambda * s^2.
    src, dst = face_landmarks(20, size=512, jitter=3.0, seed=5)
    a = fit_tps(src, dst, regularisation=50.0)
    b = fit_tps(3 * src, 3 * dst, regularisation=50.0 * 9)
    q = np.random.default_rng(6).uniform(0, 512, (50, 2))
    np.testing.assert_allclose(3 * a(q), b(3 * q), atol=1e-6)


def test_duplicates_allowed_only_with_regularisation():
    src = np.array([[0, 0], [10, 0], [0, 10], [10, 10], [10, 10]], float)
    dst = src + np.array([[0, 0], [1, 0], [0, 1], [1, 1], [1.2, 0.8]])
    with pytest.raises(InputError, match="coincide"):
        fit_tps(src, dst)
    t = fit_tps(src, dst, regularisation=1.0)
    assert np.all(np.isfinite(t(src)))


@pytest.mark.parametrize("src, dst, match", [
    (np.zeros((2, 2)), np.zeros((2, 2)), "at least 3"),
    (np.zeros((4, 3)), np.zeros((4, 3)), r"shape \(n, 2\)"),
    (np.eye(3, 2), np.zeros((4, 2)), "same shape"),
    (np.array([[0, 0], [1, np.nan], [2, 0]]), np.zeros((3, 2)), "NaN"),
    (np.array([[0, 0], [1, 0], [2, 1]]), np.array([[0, 0], [1, np.inf], [2, 1]]), "NaN"),
    (np.array([[0, 0], [1, 1], [2, 2], [3, 3]], float), np.zeros((4, 2)), "collinear"),
    (np.ones((4, 2)), np.zeros((4, 2)), "coincide"),
])
def test_bad_input_is_rejected(src, dst, match):
    with pytest.raises(InputError, match=match) as info:
        fit_tps(src, dst)
    assert isinstance(info.value, ValueError)


def test_bad_arguments_are_rejected():
    tps = fit_tps(*face_landmarks(10, size=256))
    with pytest.raises(InputError, match="regularisation"):
        fit_tps(*face_landmarks(10, size=256), regularisation=-1)
    with pytest.raises(InputError, match="stride"):
        dense_map(tps, (64, 64), stride=0)
    with pytest.raises(InputError, match="tps"):
        dense_map("not a tps", (64, 64))
    with pytest.raises(InputError, match="points"):
        tps(np.zeros((5, 3)))
    with pytest.raises(InputError, match="map_xy"):
        warp_image(np.zeros((8, 8)), np.zeros((8, 8, 3), np.float32))
    with pytest.raises(InputError, match="mask"):
        warp_image(np.zeros((8, 8)), identity_map((8, 8)), mask=np.ones((7, 8), bool))
    with pytest.raises(InputError, match="interpolation"):
        warp_image(np.zeros((8, 8)), identity_map((8, 8)), interpolation="lanczos")


# --- warping images ----------------------------------------------------------------------------


def pattern(x, y):
    """A smooth analytic image, 3 channels."""
    return np.stack([np.sin(2 * np.pi * x / 40) * np.cos(2 * np.pi * y / 55),
                     0.5 + 0.3 * np.sin(2 * np.pi * (x + y) / 70),
                     0.002 * x - 0.001 * y], axis=-1)


# Bilinear interpolation error bound for pattern(): (|f_xx| + |f_yy|) / 8 per unit cell.
BILINEAR_BOUND = ((2 * np.pi / 40) ** 2 + (2 * np.pi / 55) ** 2) / 8 + 1e-5


def test_warp_image_by_affine_tps_matches_analytic_image():
    H, W = 300, 340
    yy, xx = np.mgrid[:H, :W].astype(float)
    src_img = pattern(xx, yy).astype(np.float32)
    pts = np.random.default_rng(7).uniform(40, 260, (12, 2))
    tps = fit_tps(pts, affine(pts))  # output (x, y) -> source A (x, y) + B
    m = dense_map(tps, (H, W))
    out = warp_image(src_img, m)
    sx, sy = m[..., 0].astype(float), m[..., 1].astype(float)
    inside = (sx >= 0) & (sx <= W - 1) & (sy >= 0) & (sy <= H - 1)
    expect = pattern(sx, sy)
    assert np.abs(out[inside] - expect[inside]).max() < BILINEAR_BOUND
    # The affine part carries the exact coordinates: the linear channel is exact.
    assert np.abs(out[inside][:, 2] - expect[inside][:, 2]).max() < 1e-5
    # Clearly outside the source (beyond the 0.001 weight tolerance): NaN by default, or the
    # given border value.
    e = 2e-3
    outside = (sx < -e) | (sx > W - 1 + e) | (sy < -e) | (sy > H - 1 + e)
    assert outside.sum() > 1000
    assert np.all(np.isnan(out[outside]))
    assert np.all(warp_image(src_img, m, border=0.0)[outside] == 0.0)
    valid = warp_mask(np.ones((H, W), bool), m)
    assert valid[inside].all() and not valid[outside].any()


@pytest.mark.parametrize("channels", [1, 2, 3, 4, 5, 6])
def test_bilinear_warp_is_exact_for_any_channel_count(channels):
    # OpenCV 5.1 quantises positions to 1/32 px for 2 or > 4 float channels: must not show.
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(12)
    img = rng.random((32, 40, channels)).astype(np.float32)
    m = rng.uniform(0, 30, (25, 20, 2)).astype(np.float32)
    out = warp_image(img, m)
    for c in range(channels):
        exact = map_coordinates(img[..., c].astype(np.float64), [m[..., 1], m[..., 0]], order=1)
        np.testing.assert_allclose(out[..., c], exact, atol=1e-5)


def test_warp_many_channels_equals_per_channel_warp():
    rng = np.random.default_rng(8)
    img = rng.random((40, 50, 7)).astype(np.float32)
    m = identity_map((30, 45)) + rng.uniform(-3, 3, (30, 45, 2)).astype(np.float32)
    many = warp_image(img, m)
    assert many.shape == (30, 45, 7)
    for c in range(7):
        np.testing.assert_array_equal(np.isnan(many[..., c]), np.isnan(warp_image(img[..., c], m)))
        np.testing.assert_allclose(many[..., c], warp_image(img[..., c], m), equal_nan=True)
    # Identity map: unchanged (the last row / column included).
    np.testing.assert_array_equal(warp_image(img, identity_map((40, 50))), img)


def test_warp_mask_requires_every_bilinear_neighbour():
    rng = np.random.default_rng(9)
    mask = rng.random((20, 20)) > 0.2
    m = rng.uniform(-1, 20, (15, 15, 2)).astype(np.float32)
    m[0, 0] = (3.0, 4.0)  # exactly on a pixel: only that pixel matters
    m[0, 1] = (5.5, 19.0)  # on the last row: the (missing) row below has weight 0
    mask[4, 3] = True
    mask[19, 5:7] = True
    got = warp_mask(mask, m)
    expect = np.zeros((15, 15), bool)
    for i in range(15):
        for j in range(15):
            x, y = (float(v) for v in m[i, j])
            x0, y0 = int(np.floor(x)), int(np.floor(y))
            valid_weight = 0.0
            for yi, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
                for xi, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
                    if 0 <= xi < 20 and 0 <= yi < 20 and mask[yi, xi]:
                        valid_weight += wx * wy
            expect[i, j] = valid_weight >= 0.999 - 1e-6
    assert got[0, 0] and got[0, 1]
    np.testing.assert_array_equal(got, expect)


def test_masked_pixels_never_leak_into_valid_output():
    H, W = 64, 80
    yy, xx = np.mgrid[:H, :W].astype(float)
    img = pattern(xx, yy)[..., :2].astype(np.float32)
    mask = np.hypot(xx - 40, yy - 30) > 10
    dirty = img.copy()
    dirty[~mask] = np.nan
    dirty[5, 5] = 1e6
    mask[5, 5] = False
    m = identity_map((H, W)) + np.float32(0.37)
    before = dirty.copy()
    out = warp_image(dirty, m, mask=mask)
    np.testing.assert_array_equal(dirty, before)  # inputs are never mutated
    valid = warp_mask(mask, m)
    assert np.all(np.isfinite(out[valid])) and np.all(np.isnan(out[~valid]))
    expect = pattern(m[..., 0].astype(float), m[..., 1].astype(float))[..., :2]
    assert np.abs(out[valid] - expect[valid]).max() < BILINEAR_BOUND
    # Non-finite pixels count as no data even without a mask.
    assert np.all(np.isfinite(warp_image(dirty, m)[valid & (np.abs(yy - 5) > 1)]))


@pytest.mark.parametrize("shape", [(7, 9), (7, 9, 1), (7, 9, 2), (7, 9, 5), (1, 1, 3)])
def test_keep_where_and_finite_pixels_equal_their_numpy_definitions(shape):
    rng = np.random.default_rng(3)
    img = rng.normal(size=shape).astype(np.float32)
    img.reshape(-1)[rng.choice(img.size, img.size // 4)] = np.nan
    img.reshape(-1)[:1] = np.inf
    where = rng.random(shape[:2]) > 0.4
    before = img.copy()
    for fill in (0.0, np.nan, -2.5):
        got = keep_where(img, where, fill)
        expect = np.where(where[..., None] if img.ndim == 3 else where, img, np.float32(fill))
        assert got.dtype == np.float32 and got.shape == img.shape
        np.testing.assert_array_equal(got, expect)
    np.testing.assert_array_equal(img, before)  # a new array; the input is untouched
    expect = np.isfinite(img).all(axis=2) if img.ndim == 3 else np.isfinite(img)
    np.testing.assert_array_equal(finite_pixels(img), expect)


def test_nearest_and_cubic_interpolation():
    H, W = 50, 60
    yy, xx = np.mgrid[:H, :W].astype(float)
    img = pattern(xx, yy).astype(np.float32)
    m = identity_map((H, W)) + np.float32(2.0)  # integer shift: all methods exact
    for interp in ("nearest", "linear", "cubic"):
        out = warp_image(img, m, interpolation=interp)
        valid = warp_mask(np.ones((H, W), bool), m, interpolation=interp)
        np.testing.assert_allclose(out[valid], img[2:, 2:][valid[:-2, :-2]], atol=1e-5)
        assert np.all(np.isnan(out[~valid]))
    # The cubic footprint is wider: one more invalid column / row at the edge.
    assert warp_mask(np.ones((H, W), bool), m, interpolation="cubic").sum() < \
        warp_mask(np.ones((H, W), bool), m).sum()


# --- direction convention ------------------------------------------------------------------------


def test_warp_to_reference_moves_scan_landmarks_onto_reference_landmarks():
    size = 256
    ref, scan = face_landmarks(12, size=size, jitter=2.0, seed=11)
    yy, xx = np.mgrid[:size, :size].astype(float)
    # Scan image: a Gaussian dot at each scan landmark (sigma 2 px); mask: everything.
    dots = sum(np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / 8.0) for x, y in scan)
    texture = np.dstack([dots, 1 - dots, dots]).astype(np.float32)
    res = warp_to_reference([dots.astype(np.float32), texture], scan, ref)
    assert res.map_xy.shape == (size, size, 2) and res.mask.shape == (size, size)
    np.testing.assert_allclose(res.tps(ref), scan, atol=1e-9)  # reference -> scan
    warped = res.images[0]
    assert res.images[1].shape == (size, size, 3)
    for x, y in ref:
        i, j = int(round(y)), int(round(x))
        win = warped[i - 4:i + 5, j - 4:j + 5]
        pi, pj = np.unravel_index(np.nanargmax(win), win.shape)
        assert abs(pi - 4) <= 1 and abs(pj - 4) <= 1  # the dot is now at the reference point
        assert win[4, 4] > 0.8


def test_uv_pixel_conversion():
    shape = (100, 200)
    uv = np.array([[0.5 / 200, 1 - 0.5 / 100], [0.5, 0.5], [1.0, 0.0]])
    px = uv_to_pixel(uv, shape)
    np.testing.assert_allclose(px, [[0, 0], [99.5, 49.5], [199.5, 99.5]], atol=1e-12)
    np.testing.assert_allclose(pixel_to_uv(px, shape), uv, atol=1e-12)


# --- landmarks as noisy observations: per-point smoothing and GCV ---------------------------------


def _smooth_warp(p):
    """An analytic face-scale warp (px): affine plus smooth bending."""
    x, y = p[:, 0], p[:, 1]
    return np.stack([1.03 * x + 0.04 * y + 5.0 + 6.0 * np.sin(x / 60.0) * np.cos(y / 70.0),
                     -0.02 * x + 0.98 * y - 3.0 + 5.0 * np.sin(y / 50.0 + x / 90.0)], 1)


def test_gcv_smoothing_tps_recovers_an_analytic_warp_from_noisy_points_better_than_exact():
    from mmbuild.align.tps import gcv_regularisation

    rng = np.random.default_rng(3)
    src = rng.uniform(60, 450, (68, 2))
    grid = np.stack(np.meshgrid(np.arange(60, 450, 10.0), np.arange(60, 450, 10.0)), -1).reshape(-1, 2)
    truth = _smooth_warp(grid)
    sigma = 3.0
    dst = _smooth_warp(src)[None] + rng.normal(0, sigma, (6, 68, 2))
    lam, s2 = gcv_regularisation(src, dst)
    assert lam > 0
    assert 0.6 * sigma < np.sqrt(s2) < 1.4 * sigma  # the residual estimates the noise
    err_exact = np.mean([np.linalg.norm(fit_tps(src, d)(grid) - truth, axis=1).mean() for d in dst])
    err_gcv = np.mean([np.linalg.norm(fit_tps(src, d, regularisation=lam)(grid) - truth, axis=1).mean()
                       for d in dst])
    assert err_gcv < 0.6 * err_exact
    assert err_gcv < 0.7 * sigma * np.sqrt(2)  # better than the points themselves
    # clean points: GCV's noise estimate is ~0 and the fit stays close to interpolation
    lam0, s20 = gcv_regularisation(src, _smooth_warp(src)[None])
    assert np.sqrt(s20) < 0.1
    clean = _smooth_warp(src)
    e0 = np.linalg.norm(fit_tps(src, clean)(grid) - truth, axis=1).mean()
    assert np.linalg.norm(fit_tps(src, clean, regularisation=lam0)(grid) - truth, axis=1).mean() < 1.2 * e0 + 0.05


def test_per_point_regularisation_trusts_the_confident_points():
    from mmbuild.align.tps import tps_smoother

    rng = np.random.default_rng(4)
    src = rng.uniform(0, 200, (30, 2))
    dst = _smooth_warp(src)
    bad = np.zeros(30, bool)
    bad[:6] = True
    noisy = dst.copy()
    noisy[bad] += rng.normal(0, 8.0, (6, 2))
    lam = np.where(bad, 2e4, 0.0)  # exact at the good points, smoothing at the bad ones
    t = fit_tps(src, noisy, regularisation=lam)
    assert np.abs(t(src[~bad]) - noisy[~bad]).max() < 1e-6
    assert np.linalg.norm(t(src[bad]) - dst[bad], axis=1).mean() < 0.5 * np.linalg.norm(
        noisy[bad] - dst[bad], axis=1).mean()
    # the hat matrix reproduces the fit, for scalar and per-point smoothing
    for reg in (50.0, lam):
        A = tps_smoother(src, reg)
        assert np.allclose(A @ noisy, fit_tps(src, noisy, regularisation=reg)(src), atol=1e-6)
    assert np.isclose(np.trace(tps_smoother(src, 1e12)), 3.0, atol=1e-3)  # affine limit
    with pytest.raises(ValueError, match="regularisation"):
        fit_tps(src, noisy, regularisation=-np.ones(30))
    with pytest.raises(ValueError, match="regularisation"):
        fit_tps(src, noisy, regularisation=np.ones(5))
