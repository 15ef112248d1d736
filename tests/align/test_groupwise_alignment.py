"""UV alignment pieces (mmbuild.align.groupwise): map sampling, TPS with feature control points,
groupwise flow onto the landmarked scans."""

import cv2
import numpy as np
import pytest

from mmbuild.align.groupwise import feature_control_points, groupwise_flow, map_points, tps_map
from mmbuild.align.warps import identity_map


def affine_map(size, A, t):
    """Backward map x -> A x + t on an (H, W) grid."""
    m = identity_map(size).astype(np.float64)
    return (m @ np.asarray(A).T + t).astype(np.float32)


def test_map_points_is_exact_on_affine_maps():
    A, t = np.array([[1.02, 0.05], [-0.03, 0.97]]), np.array([3.5, -2.25])
    m = affine_map((64, 80), A, t)
    pts = np.random.default_rng(0).uniform([0, 0], [79, 63], (50, 2))
    assert np.allclose(map_points(m, pts), pts @ A.T + t, atol=1e-3)
    with pytest.raises(ValueError, match=r"points must have shape \(p, 2\)"):
        map_points(m, pts[:, :1])
    with pytest.raises(ValueError, match=r"map_xy must have shape \(H, W, 2\)"):
        map_points(m[:, :, 0], pts)


def warp(p):
    """A smooth non-linear warp (px), the ground truth of the TPS tests."""
    x, y = p[:, 0], p[:, 1]
    return np.stack([x + 4.0 * np.sin(x / 25.0) * np.cos(y / 30.0), y + 3.0 * np.sin(y / 20.0 + x / 40.0)], 1)


def test_extra_control_points_refine_the_landmark_tps():
    size = (160, 160)
    rng = np.random.default_rng(1)
    ref_lm = rng.uniform(20, 140, (12, 2))
    feats = rng.uniform(10, 150, (300, 2))
    grid = np.stack(np.meshgrid(np.arange(15, 145, 5.0), np.arange(15, 145, 5.0)), -1).reshape(-1, 2)
    only_lm = map_points(tps_map(warp(ref_lm), ref_lm, size), grid)
    both = map_points(tps_map(warp(ref_lm), ref_lm, size, extra=(warp(feats), feats)), grid)
    e_lm = np.linalg.norm(only_lm - warp(grid), axis=1).mean()
    e_both = np.linalg.norm(both - warp(grid), axis=1).mean()
    assert e_both < 0.1 and e_both < 0.1 * e_lm
    # a wrong landmark next to correct feature points is outvoted (left out within 6 px)
    bad = warp(ref_lm)
    bad[0] += [15.0, 0.0]
    feats2 = np.concatenate([feats, ref_lm[:1] + [2.0, 1.0]])
    near = map_points(tps_map(bad, ref_lm, size, extra=(warp(feats2), feats2)), ref_lm[:1])
    assert np.linalg.norm(near - warp(ref_lm[:1])) < 0.5
    with pytest.raises(ValueError, match="extra must be two"):
        tps_map(warp(ref_lm), ref_lm, size, extra=(feats, feats[:, :1]))


def test_feature_control_points_carry_the_partner_into_the_reference():
    rng = np.random.default_rng(2)
    ref_lm = rng.uniform(20, 200, (20, 2))
    A, t = np.array([[0.95, 0.04], [-0.02, 1.03]]), np.array([-4.0, 6.0])
    partner_lm = ref_lm @ A.T + t                 # the partner's layout: an affine of the reference's
    ref_pts = rng.uniform(0, 220, (2000, 2))
    partner_px = ref_pts @ A.T + t
    scan_px = ref_pts + [1.5, -0.5]
    s, r = feature_control_points(scan_px, partner_px, partner_lm, ref_lm, cell=10.0)
    # one match per 10 px block, each carried exactly onto its reference position
    blocks = np.floor(r / 10.0).astype(int)
    assert len(np.unique(blocks, axis=0)) == len(r) and 0.8 * 22 * 22 < len(r) <= 23 * 23
    assert np.allclose(s - r, [1.5, -0.5], atol=1e-6)
    # a reference mask keeps only points inside it
    mask = np.zeros((230, 230), bool)
    mask[:, :100] = True
    _, rm = feature_control_points(scan_px, partner_px, partner_lm, ref_lm, cell=10.0, mask=mask)
    assert len(rm) > 0 and (rm[:, 0] < 100.5).all()
    with pytest.raises(ValueError, match="same shape"):
        feature_control_points(scan_px[:5], partner_px[:4], partner_lm, ref_lm)


def pattern(size, seed):
    rng = np.random.default_rng(seed)
    p = cv2.GaussianBlur(rng.random(size).astype(np.float32), (0, 0), 3.0)
    p = (p - p.min()) / (p.max() - p.min())
    return p[..., None]


@pytest.mark.parametrize("target", ["landmarked", "all"])
def test_groupwise_flow_onto_the_landmarked_scans(target):
    """Scan 1 is scan 0's pattern moved by d. Flowing onto scan 0 alone (the landmarked one)
    leaves scan 0's map alone and moves scan 1's by d; onto the mean of both, they meet halfway."""
    size = (128, 128)
    base = pattern((160, 160), 0)
    d = np.array([3.0, -2.0])
    feats = [base[16:144, 16:144], np.roll(base, (int(d[1]), int(d[0])), axis=(0, 1))[16:144, 16:144]]
    maps = {0: identity_map(size), 1: identity_map(size)}
    mask = np.ones(size, bool)
    groupwise_flow(2, lambda i: (feats[i], mask), lambda i: maps[i], maps.__setitem__, rounds=3,
                   target_scans=np.array([True, False]) if target == "landmarked" else None)
    inner = (slice(20, 108), slice(20, 108))
    shift = [(maps[i] - identity_map(size))[inner].reshape(-1, 2).mean(0) for i in (0, 1)]
    if target == "landmarked":
        assert np.allclose(shift[0], 0, atol=0.1) and np.allclose(shift[1], d, atol=0.3)
    else:
        assert np.allclose(shift[1] - shift[0], d, atol=0.3) and np.linalg.norm(shift[0]) > 0.8


def test_groupwise_flow_at_a_quarter_of_the_size_recovers_the_shift():
    """The flow estimated at scale 0.25: a scan moved by d = (8, -6) px gets a map moved by d at
    full size (d / 4 at the flow's size)."""
    size = (256, 256)
    base = cv2.resize(pattern((80, 80), 3)[..., 0], (320, 320), interpolation=cv2.INTER_CUBIC)[..., None]
    d = np.array([8.0, -6.0])
    feats = [base[32:288, 32:288], np.roll(base, (int(d[1]), int(d[0])), axis=(0, 1))[32:288, 32:288]]
    maps = {0: identity_map(size), 1: identity_map(size)}
    mask = np.ones(size, bool)
    hist = groupwise_flow(2, lambda i: (feats[i], mask), lambda i: maps[i], maps.__setitem__, rounds=3,
                          scale=0.25, target_scans=np.array([True, False]))
    inner = (slice(40, 216), slice(40, 216))
    shift = [(maps[i] - identity_map(size))[inner].reshape(-1, 2).mean(0) for i in (0, 1)]
    assert np.allclose(shift[0], 0, atol=0.2) and np.allclose(shift[1], d, atol=0.6)
    assert maps[1].shape == size + (2,) and hist[-1].residual < hist[0].residual


def _six_scans_flowed(feats, *, split_half):
    size = feats[0].shape[:2]
    maps = {i: identity_map(size) for i in range(len(feats))}
    mask = np.ones(size, bool)
    hist = groupwise_flow(len(feats), lambda i: (feats[i], mask), lambda i: maps[i], maps.__setitem__, rounds=3,
                          split_half=split_half)
    inner = (slice(20, 108), slice(20, 108))
    moved = np.array([(maps[i] - identity_map(size))[inner].reshape(-1, 2) for i in range(len(feats))])
    return moved, hist


def test_split_half_flow_aligns_copies_of_one_pattern():
    """Six scans of one pattern moved by known shifts: the split-half flow (no anchors) brings
    them together as the plain rounds do, relative shifts exact to 0.1 px; the halves agree
    (their own offset, common to all scans, is not counted as noise)."""
    base = pattern((160, 160), 0)
    ds = np.array([[0, 0], [3, -2], [-2, 1], [1, 3], [-3, -1], [2, 2]], float)
    feats = [np.roll(base, (int(d[1]), int(d[0])), axis=(0, 1))[16:144, 16:144] for d in ds]
    moved, hist = _six_scans_flowed(feats, split_half=True)
    shift = moved.mean(1)
    assert np.abs((shift - shift[0]) - (ds - ds[0])).max() < 0.1
    assert hist[0].reliability > 0.85 and len(hist) == 3


def test_split_half_flow_damps_content_that_does_not_correspond():
    """Six scans of unrelated patterns: nothing corresponds, so the right maps are the
    identity. Plain composed rounds chase the patterns (4-5 px); the split-half flow finds
    that its two halves disagree and moves the maps less than half as far."""
    feats = [pattern((128, 128), 10 + i) for i in range(6)]
    plain, h_plain = _six_scans_flowed(feats, split_half=False)
    split, h_split = _six_scans_flowed(feats, split_half=True)
    far_plain = np.hypot(plain[..., 0], plain[..., 1]).mean()
    far_split = np.hypot(split[..., 0], split[..., 1]).mean()
    assert far_plain > 2.0 and far_split < 0.5 * far_plain
    assert all(h.reliability < 0.5 for h in h_split) and np.isnan(h_plain[0].reliability)


def test_groupwise_flow_target_scans_are_checked():
    with pytest.raises(ValueError, match=r"target_scans must be a \(n_scans,\) = \(2,\) bool"):
        groupwise_flow(2, None, None, None, target_scans=np.array([False, False]))


# --- landmarks as noisy observations ---------------------------------------------------------------


def test_anchor_strength_removes_that_fraction_of_the_landmark_residual():
    from mmbuild.align.groupwise import anchor_map

    size = (96, 96)
    ref = np.random.default_rng(2).uniform(15, 80, (10, 2))
    m = affine_map(size, np.eye(2), np.array([2.0, -1.0]))  # every landmark 2.24 px off
    for strength in (0.0, 0.5, 1.0):
        out = anchor_map(m, ref, ref, strength=strength)
        assert np.allclose(map_points(out, ref) - ref, (1 - strength) * np.array([2.0, -1.0]), atol=1e-3)
    with pytest.raises(ValueError, match="strength"):
        anchor_map(m, ref, ref, strength=1.5)


def test_landmark_noise_is_estimated_from_the_layouts_roughness():
    from mmbuild.align.groupwise import estimate_landmark_noise

    rng = np.random.default_rng(5)
    ref = rng.uniform(100, 400, (68, 2))
    scans = np.stack([warp(ref * (1 + 0.03 * i)) for i in range(8)])  # smooth differences only
    clean = estimate_landmark_noise(ref, scans, floor_px=0.0, flow_px=1.0)
    assert clean.sigma_px < 0.3 and clean.anchor_strength > 0.9
    noisy = estimate_landmark_noise(ref, scans + rng.normal(0, 3.0, scans.shape), floor_px=0.0, flow_px=1.0)
    assert 2.0 < noisy.sigma_px < 4.0
    assert noisy.tps_regularisation > 0 and noisy.anchor_strength < 0.2
    # a floor larger than the noise: treated as exact
    assert estimate_landmark_noise(ref, scans, floor_px=5.0, flow_px=1.0).tps_regularisation == 0.0


def _one_person(n=5, size=256, seed=0):
    """UV images of scans of one synthetic person (same skin), and their true landmark pixels."""
    from mmbuild.align.groupwise import flow_feature, landmark_pixels
    from mmbuild.build import reference_layout
    from mmbuild.datasets import synth
    from mmbuild.uv.scan import unwrap_scan

    layout = reference_layout("cylindrical")
    rng = np.random.default_rng(seed)
    ident = rng.normal(0, 1.0, 8)
    feats, true_px = [], []
    for i in range(n):
        f = synth.make_face(identity=ident, expression=rng.uniform(0, 0.3, 3), n_vertices=8000, pose="random",
                            seed=100 + i, texture_size=256, texture_seed=7)
        im = unwrap_scan(f.mesh, projection="cylindrical", size=size, layout=layout)
        feats.append((flow_feature(im.texture, im.normals, channels=("texture",)), im.mask))
        true_px.append(landmark_pixels(im.placement.apply(f.mesh.landmarks), layout, (size, size)))
    return layout, feats, np.stack(true_px)


def _landmark_spread_mm(est, truth, ppm):
    """Per-landmark inconsistency across scans (a common offset is no error), mm."""
    e = est - truth
    return float(np.linalg.norm(e - e.mean(0), axis=2).mean() / ppm)


def test_consensus_re_estimation_reduces_injected_landmark_noise_on_one_person():
    """Scans of one synthetic person with 2 mm RMS landmark noise: fusing the landmarks with
    where the group's aligned maps put them (texture flow) removes much of the noise."""
    from mmbuild.align.groupwise import align_scans, estimate_landmark_noise, pixels_per_mm

    size = 256
    layout, feats, truth = _one_person(size=size)
    ppm = pixels_per_mm(layout, (size, size))
    rng = np.random.default_rng(1)
    noisy = truth + rng.normal(0, np.sqrt(2.0) * ppm, truth.shape)  # 2 mm RMS in the image plane
    ref = noisy.mean(0)
    flow_px = 0.7 * ppm
    noise = estimate_landmark_noise(ref, noisy, floor_px=0.0, flow_px=flow_px)
    assert noise.sigma_px > flow_px  # noisy enough for a consensus pass
    maps = {}
    res = align_scans(noisy, ref, (size, size), lambda i: feats[i], maps.__getitem__, maps.__setitem__,
                      noise=noise, flow_px=flow_px, consensus_passes=1, flow_rounds=2, flow_scale=1.0,
                      flow_kwargs={"preset": "medium", "smooth": 0.02 * size, "max_flow_px": 0.03 * size})
    before = _landmark_spread_mm(noisy, truth, ppm)
    after = _landmark_spread_mm(res.landmarks, truth, ppm)
    assert res.flowed and before > 1.3
    assert after < 0.7 * before and after < 1.1


def test_local_residual_is_exact_at_the_landmarks_and_fades_away_from_them():
    from mmbuild.align.groupwise import local_residual

    rng = np.random.default_rng(6)
    c = rng.uniform(60, 140, (30, 2))
    r = rng.normal(0, 1.0, (30, 2))
    d = local_residual(c, r, (200, 200), radius=6.0)
    at = map_points(identity_map((200, 200)) + d, c) - c
    assert np.abs(at - r).max() < 0.15
    assert np.abs(d[:20]).max() < 1e-3 and np.abs(d[:, -20:]).max() < 1e-3  # > 3 radii away


def test_smoothing_tps_with_local_residual_keeps_clean_landmarks():
    """Clean landmarks through the smoothing TPS + local residual (anchor strength ~1) land
    (nearly) where they were placed; noisy ones are smoothed."""
    from mmbuild.align.groupwise import LandmarkNoise, align_scans

    rng = np.random.default_rng(7)
    ref = rng.uniform(30, 130, (20, 2))
    scan = warp(ref) + rng.normal(0, 0.5, ref.shape)  # fine structure the spline smooths
    maps = {}
    noise = LandmarkNoise(0.1, 200.0, 0.99)
    align_scans(scan[None], ref, (160, 160), None, maps.__getitem__, maps.__setitem__, noise=noise,
                flow=False, local_radius=6.0)
    assert np.abs(map_points(maps[0], ref) - scan).max() < 0.1
    align_scans(scan[None], ref, (160, 160), None, maps.__getitem__, maps.__setitem__, noise=noise, flow=False)
    assert np.abs(map_points(maps[0], ref) - scan).mean() > 0.15  # the smoothing alone does not


# --- one person's scans among other people's ------------------------------------------------------


def _skin(seed, size=(128, 128)):
    """A skin: band-limited random detail on a smooth tone (H, W, 3) float32."""
    rng = np.random.default_rng(seed)
    d = cv2.GaussianBlur(rng.standard_normal(size).astype(np.float32), (0, 0), 1.5)
    tone = cv2.GaussianBlur(rng.random(size).astype(np.float32), (0, 0), 20.0)
    lum = np.clip(0.5 + 0.5 * (tone - tone.mean()) + 0.15 * d / d.std(), 0, 1)
    return np.repeat(lum[..., None], 3, axis=2)


def test_pairwise_texture_agreement_finds_the_scans_of_one_person():
    """Scans 0 and 2 share one skin (2 carries it 1.5 px off), 1 and 3 another, 4 its own:
    the pairs of one skin correlate clearly, the others about 0, and the groups are exactly
    {0, 2} and {1, 3}."""
    from mmbuild.align.skin import pairwise_texture_agreement, same_skin_groups

    size = (128, 128)
    skins = [_skin(0), _skin(1), _skin(0), _skin(1), _skin(2)]
    skins[2] = np.roll(skins[2], 1, axis=1)  # 1 px of misalignment left by the landmarks ...
    maps = [identity_map(size) for _ in skins]
    maps[2] = maps[2] + np.float32([0.5, 0.0])  # ... and half a pixel more in the map
    masks = [np.ones(size, bool) for _ in skins]
    masks[3][:, :40] = False  # a scan that sees less
    A = pairwise_texture_agreement(5, lambda i: (skins[i], masks[i]), lambda i: maps[i], sigma=1.0, stride=1)
    assert A.shape == (5, 5) and np.allclose(A, A.T, equal_nan=True) and np.allclose(np.diag(A), 1.0)
    same = {(0, 2), (1, 3)}
    for i in range(5):
        for j in range(i + 1, 5):
            if (i, j) in same:
                assert A[i, j] > 0.3, (i, j, A[i, j])
            else:
                assert abs(A[i, j]) < 0.1, (i, j, A[i, j])
    assert same_skin_groups(A, 0.15) == [[0, 2], [1, 3]]
    assert same_skin_groups(np.eye(3), 0.15) == []
    with pytest.raises(ValueError, match="square"):
        same_skin_groups(np.ones((2, 3)), 0.15)


def test_flow_within_the_scans_that_share_a_skin():
    """Three people's skins, the first twice with a 3 px shift the landmarks do not see: with
    the groupwise flow gated off (different people), the flow still runs within the pair and
    brings its two maps together (shift 3 -> < 0.4 px); the other scans keep their TPS maps."""
    from mmbuild.align.groupwise import align_scans

    size = (128, 128)
    big = [_skin(s, (160, 160)) for s in (0, 1, 2)]
    d = 3
    tex = [big[0][16:144, 16:144], np.roll(big[0], d, axis=1)[16:144, 16:144], big[1][16:144, 16:144],
           big[2][16:144, 16:144]]
    mask = np.ones(size, bool)
    lm = np.array([[30.0, 30.0], [98.0, 30.0], [30.0, 98.0], [98.0, 98.0], [64.0, 64.0]])
    scan_px = np.stack([lm] * 4)
    maps, called = {}, []

    def groups():
        called.append(True)
        return [[0, 1]]

    res = align_scans(scan_px, lm, size, lambda i: (tex[i][:, :, :1], mask), maps.__getitem__, maps.__setitem__,
                      flow_rounds=3, flow_gate=lambda: False, same_skin=groups, same_skin_rounds=3, anchor=False,
                      flow_kwargs={"preset": "medium", "smooth": 2.0, "max_flow_px": 8.0})
    inner = (slice(24, 104), slice(24, 104))
    dx = [float((maps[i] - identity_map(size))[inner][..., 0].mean()) for i in range(4)]
    assert called and not res.flowed and len(res.history) == 3
    assert abs((dx[1] - dx[0]) - d) < 0.4, dx  # scan 1's pixel x shows scan 0's pixel x - d
    assert abs(dx[0] + dx[1]) < 0.4 * d, dx  # onto the pair's mean: they meet about halfway
    assert abs(dx[2]) < 1e-3 and abs(dx[3]) < 1e-3  # TPS through exact landmarks: the identity
