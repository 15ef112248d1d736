import numpy as np
import pytest

from mmbuild.align.warps import identity_map
from mmbuild.uv.resample import bilinear, grid_template, resample


def linear_image(h, w, c=3):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([x, y, 2 * x - 3 * y + 7][:c], axis=2)


def test_bilinear_is_exact_on_linear_images():
    img = linear_image(40, 50)
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [49, 39], (500, 2))
    v, ok = bilinear(img, xy)
    assert ok.all()
    assert np.allclose(v, np.stack([xy[:, 0], xy[:, 1], 2 * xy[:, 0] - 3 * xy[:, 1] + 7], 1), atol=1e-9)
    # exactly on the last row / column
    v, ok = bilinear(img, np.array([[49.0, 39.0]]))
    assert ok.all() and np.allclose(v, [[49, 39, 2 * 49 - 3 * 39 + 7]])


def test_bilinear_reports_invalid_footprints():
    img = linear_image(20, 20)
    mask = np.ones((20, 20), bool)
    mask[10, 10] = False
    xy = np.array([[9.5, 9.5], [10.5, 10.5], [11.5, 11.5], [-0.5, 3], [19.5, 3]])
    v, ok = bilinear(img, xy, mask=mask)
    assert ok.tolist() == [False, False, True, False, False]
    assert np.isnan(v[~ok]).all() and np.isfinite(v[ok]).all()


def test_grid_template_orientation_and_landmarks():
    h = w = 128
    yy, xx = np.mgrid[0:h, 0:w]
    region = (xx - 64) ** 2 + (yy - 64) ** 2 < 50 ** 2
    lm = np.array([[64.3, 64.7], [40.1, 70.2], [90.0, 50.5]])
    t = grid_template(region, spacing=4, landmarks=lm)
    assert np.allclose(t.pixels[t.landmark_indices], lm)
    # counter-clockwise in (u, v) = (x, -y)
    p = t.pixels[t.faces]
    u, v = p[..., 0], -p[..., 1]
    signed = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (v[:, 1] - v[:, 0]) * (u[:, 2] - u[:, 0])
    assert (signed > 0).all()
    # the triangulation covers the disk: total area close to the region's
    assert abs(0.5 * signed.sum() - region.sum()) < 0.12 * region.sum()
    assert set(np.unique(t.faces)) == set(range(t.n_vertices))


def test_resample_identity_and_missing():
    h, w = 64, 64
    img = linear_image(h, w)
    mask = np.ones((h, w), bool)
    mask[20:30, 20:30] = False
    region = np.zeros((h, w), bool)
    region[5:60, 5:60] = True
    t = grid_template(region, spacing=3)
    vals, present, src = resample(identity_map((h, w)), t, {"xyz": img}, mask=mask)
    assert np.allclose(src, t.pixels)
    hole = (t.pixels[:, 0] > 18.5) & (t.pixels[:, 0] < 30.5) & (t.pixels[:, 1] > 18.5) & (t.pixels[:, 1] < 30.5)
    far = (t.pixels[:, 0] < 18) | (t.pixels[:, 0] > 31) | (t.pixels[:, 1] < 18) | (t.pixels[:, 1] > 31)
    assert not present[hole & ~far].any() and present[far].all()
    exp = np.stack([t.pixels[:, 0], t.pixels[:, 1], 2 * t.pixels[:, 0] - 3 * t.pixels[:, 1] + 7], 1)
    assert np.allclose(vals["xyz"][present], exp[present], atol=1e-6)
    assert np.isnan(vals["xyz"][~present]).all()


def test_template_subset_reindexes():
    region = np.ones((32, 32), bool)
    t = grid_template(region, spacing=4, landmarks=np.array([[16.2, 16.1]]))
    keep = t.pixels[:, 0] < 20
    keep[t.landmark_indices] = True
    s, idx = t.subset(keep)
    assert np.allclose(s.pixels, t.pixels[idx])
    assert s.faces.max() < s.n_vertices
    assert np.allclose(s.pixels[s.landmark_indices], [[16.2, 16.1]])
    with pytest.raises(ValueError, match="landmark"):
        t.subset(np.zeros(t.n_vertices, bool))


def test_coincident_and_off_region_landmarks():
    """Closed-mouth inner-lip landmarks coincide, and rim landmarks can sit just off the region:
    both still become template vertices."""
    from mmbuild.align.groupwise import tps_map

    h = w = 96
    yy, xx = np.mgrid[0:h, 0:w]
    region = ((xx - 48) ** 2 + (yy - 48) ** 2 < 40 ** 2) & ~((xx - 48) ** 2 + (yy - 60) ** 2 < 6 ** 2)
    lm = np.array([[30.0, 30.0], [30.0, 30.0], [48.0, 60.0], [66.0, 40.0]])  # a duplicate; one in the hole
    t = grid_template(region, spacing=4, landmarks=lm)
    assert t.landmark_indices[0] == t.landmark_indices[1]
    snapped = t.pixels[t.landmark_indices[2]]
    assert 5.0 <= np.hypot(snapped[0] - 48, snapped[1] - 60) <= 8.0  # moved onto the hole's rim
    assert set(t.landmark_indices) <= set(np.unique(t.faces))
    # a TPS through coincident reference landmarks falls back to a smoothing spline
    m = tps_map(lm + [[1, 0], [3, 0], [0, 1], [0, 0]], lm, (h, w))
    assert np.isfinite(m).all()


def test_landmark_across_an_open_mouth_keeps_a_triangle():
    """A landmark in the middle of a hole wider than the longest allowed edge (inner lips
    of an open mouth) stays a template vertex, joined by its shortest triangle."""
    h = w = 128
    yy, xx = np.mgrid[:h, :w]
    r = np.hypot(xx - 64, yy - 64)
    region = (r < 60) & (r > 14)  # a 28 px hole, spacing 4: edges longer than 12 px are dropped
    region |= r < 1.5  # the landmark's own pixels (a sliver of lip across the opening)
    lm = np.array([[64.0, 64.0], [30.0, 64.0], [98.0, 64.0], [64.0, 30.0]])
    t = grid_template(region, spacing=4.0, landmarks=lm)
    assert np.allclose(t.pixels[t.landmark_indices], lm)
    used = np.zeros(t.n_vertices, bool)
    used[t.faces.ravel()] = True
    assert used[t.landmark_indices].all()
    # only one long triangle is added for it
    e = np.linalg.norm(t.pixels[t.faces] - t.pixels[np.roll(t.faces, 1, axis=1)], axis=2).max(1)
    assert (e >= 12.0).sum() == 1
