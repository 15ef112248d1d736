import numpy as np
import pytest

from meshes import capsule, cylinder, uv_sphere
from mmbuild.uv.layout import UVLayout, auto_layout, meridian_direction, project, triangles_in_unit_square, unwrap


def test_cylindrical_projection_is_analytic():
    v, f, th, y = cylinder(radius=47.0)
    c = project(v, "cylindrical")
    assert np.allclose(c[:, 0], th, atol=1e-12)
    assert np.allclose(c[:, 1], y, atol=1e-12)
    assert np.allclose(c[:, 2], 47.0, atol=1e-12)
    lay = UVLayout("cylindrical", (-np.pi, np.pi), (-60, 60))
    uv = lay.to_uv(c)
    assert np.allclose(uv[:, 0], (th + np.pi) / (2 * np.pi), atol=1e-12)
    assert np.allclose(uv[:, 1], (y + 60) / 120, atol=1e-12)
    assert np.allclose(lay.from_uv(uv), c[:, :2], atol=1e-12)


def test_spherical_projection_is_analytic():
    v, f, ph, el = uv_sphere(radius=30.0)
    c = project(v, "spherical")
    assert np.allclose(c[:, 0], ph, atol=1e-12)
    assert np.allclose(c[:, 1], el, atol=1e-12)
    assert np.allclose(c[:, 2], 30.0, atol=1e-12)


def test_capsule_projection_is_analytic():
    v, f, th, h = capsule(radius=40.0, height=50.0)
    c = project(v, "capsule", pivot=(0.0, 40.0))
    assert np.allclose(c[:, 0], th, atol=1e-12)
    assert np.allclose(c[:, 1], h, atol=1e-9)
    assert np.allclose(c[:, 2], 40.0, atol=1e-9)  # distance from the axis above, the pivot below
    # above the pivot it is the cylinder
    up = v[:, 1] >= 0
    assert np.allclose(c[up], project(v[up], "cylindrical"), atol=1e-12)
    # one point worked by hand: 10 below a pivot at height 5 with R = 20, 10 from the axis
    p = np.array([[10.0, -5.0, 0.0]])
    got = project(p, "capsule", pivot=(5.0, 20.0))[0]
    assert np.allclose(got, [np.pi / 2, 5.0 - 20.0 * np.pi / 4, np.hypot(10.0, 10.0)], atol=1e-12)
    # a flat disc under the pivot (under a chin): one cylinder height, spread capsule heights
    r = np.linspace(5.0, 60.0, 12)
    disc = np.stack([np.zeros_like(r), np.full_like(r, -30.0), r], 1)
    assert np.ptp(project(disc, "cylindrical")[:, 1]) == 0.0
    hc = project(disc, "capsule", pivot=(0.0, 50.0))[:, 1]
    assert (np.diff(hc) > 0).all() and np.ptp(hc) > 30.0
    # continuous across the pivot height
    eps = np.array([[0.0, 1e-9, 50.0], [0.0, -1e-9, 50.0]])
    assert abs(np.diff(project(eps, "capsule", pivot=(0.0, 50.0))[:, 1])[0]) < 1e-8


def test_meridian_direction_is_where_the_height_grows():
    rng = np.random.default_rng(3)
    p = np.stack([rng.uniform(-50, 50, 200), rng.uniform(-80, 60, 200), rng.uniform(-50, 50, 200)], 1)
    pivot = (10.0, 45.0)
    d = meridian_direction(p, "capsule", pivot=pivot)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    eps = 1e-5
    c0, c1 = project(p, "capsule", pivot=pivot), project(p + eps * d, "capsule", pivot=pivot)
    assert np.allclose(c1[:, 0], c0[:, 0], atol=1e-8)  # the angle stays
    assert np.allclose(c1[:, 2], c0[:, 2], atol=1e-8)  # on the cylinder / sphere through the point
    assert ((c1[:, 1] - c0[:, 1]) > 0).all()
    assert np.allclose(meridian_direction(p, "cylindrical"), [0.0, 1.0, 0.0])
    # a pixel alone gives it (its row is the angle below the pivot)
    lay = UVLayout("capsule", (-np.pi, np.pi), (-150.0, 80.0), pivot)
    px = lay.uv_to_pixel(lay.to_uv(lay.project(p)), (300, 400))
    assert np.allclose(lay.meridian_at_pixels(px.reshape(10, 20, 2), (300, 400)).reshape(-1, 3), d, atol=1e-12)


def test_capsule_layout_carries_its_pivot():
    lay = UVLayout("capsule", (-1, 1), (-100, 80), (-20.0, 60.0))
    assert UVLayout.from_dict(lay.to_dict()) == lay
    assert "pivot" not in UVLayout("cylindrical", (-1, 1), (0, 1)).to_dict()
    with pytest.raises(ValueError, match="pivot"):
        UVLayout("capsule", (-1, 1), (0, 1))
    with pytest.raises(ValueError, match="pivot"):
        UVLayout("cylindrical", (-1, 1), (0, 1), (0.0, 1.0))
    with pytest.raises(ValueError, match="positive radius"):
        UVLayout("capsule", (-1, 1), (0, 1), (0.0, -1.0))
    # framed on 68 landmarks: the pivot at the mouth's height, R their median axis distance
    rng = np.random.default_rng(0)
    th = rng.uniform(-1.0, 1.0, 68)
    y = rng.uniform(-60, 40, 68)
    lm = np.stack([90.0 * np.sin(th), y, 90.0 * np.cos(th)], 1)
    auto = auto_layout(lm, "capsule", landmarks=lm)
    assert np.allclose(auto.pivot, (y[48:68].mean(), 90.0))
    uv = auto.to_uv(auto.project(lm))
    assert (uv > 0.02).all() and (uv < 0.98).all()


def test_pixel_uv_round_trip_and_orientation():
    lay = UVLayout("cylindrical", (-1, 1), (0, 10))
    uv = np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]])
    px = lay.uv_to_pixel(uv, (100, 200))
    # v = 1 is the top row edge, u = 0 the left column edge
    assert np.allclose(px, [[-0.5, -0.5], [199.5, 99.5], [99.5, 49.5]])
    assert np.allclose(lay.pixel_to_uv(px, (100, 200)), uv)


def test_seam_triangles_are_split_not_smeared():
    v, f, th, y = cylinder(n_theta=32, n_y=5)
    lay = UVLayout("cylindrical", (-np.pi, np.pi), (-60, 60))
    soup = unwrap(v, f, lay)
    n_seam = 2 * 4  # one column of quads crosses theta = ±pi
    assert soup.corners.shape[0] == f.shape[0] + n_seam
    # no soup triangle spans more than a couple of columns in u
    span = soup.corners[:, :, 0].max(1) - soup.corners[:, :, 0].min(1)
    assert span.max() < 1.5 / 32
    seam_ids = np.flatnonzero(np.bincount(soup.face_ids) == 2)
    assert seam_ids.size == n_seam
    # the two copies of a seam face sit at either image edge
    for fid in seam_ids:
        cu = soup.corners[soup.face_ids == fid][:, :, 0]
        assert np.isclose(abs(cu[0].mean() - cu[1].mean()), 1.0)
    assert soup.fold_fraction == 0.0 and soup.dropped == 0


def test_pole_triangles_are_dropped():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    soup = unwrap(np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64),
                  UVLayout("spherical", (-np.pi, np.pi), (-np.pi / 2, np.pi / 2)))
    assert soup.dropped > 0
    assert soup.dropped < 0.01 * len(m.faces)


def test_fold_fraction_counts_reversed_triangles():
    """An outer patch plus an inner patch folded back under it (reversed winding)."""
    vo, fo, _, _ = cylinder(radius=50, n_theta=20, n_y=6, theta_range=(-0.5, 0.5))
    vi, fi, _, _ = cylinder(radius=40, n_theta=10, n_y=6, theta_range=(-0.2, 0.2))
    v = np.concatenate([vo, vi])
    f = np.concatenate([fo, fi[:, ::-1] + len(vo)])
    soup = unwrap(v, f, UVLayout("cylindrical", (-1, 1), (-70, 70)))
    assert np.isclose(soup.fold_fraction, len(fi) / (len(fo) + len(fi)))


def test_auto_layout_frames_landmarks_with_square_pixels():
    rng = np.random.default_rng(0)
    th = rng.uniform(-1.0, 1.0, 68)
    y = rng.uniform(-60, 40, 68)
    r = 90.0
    lm = np.stack([r * np.sin(th), y, r * np.cos(th)], 1)
    lay = auto_layout(lm, "cylindrical", landmarks=lm)
    uv = lay.to_uv(project(lm, "cylindrical"))
    assert (uv > 0.02).all() and (uv < 0.98).all()
    su = (lay.u_range[1] - lay.u_range[0]) * r
    sv = lay.v_range[1] - lay.v_range[0]
    assert np.isclose(su, sv, rtol=1e-9)


def test_layout_validates():
    with pytest.raises(ValueError, match="u_range"):
        UVLayout("cylindrical", (1, 0), (0, 1))
    with pytest.raises(ValueError, match="projection"):
        UVLayout("conical", (0, 1), (0, 1))


def test_triangles_in_unit_square_are_those_whose_box_meets_it():
    tris = np.array([
        [[0.2, 0.2], [0.4, 0.2], [0.3, 0.5]],     # inside
        [[-0.5, 0.5], [-0.1, 0.5], [-0.3, 0.8]],  # left of it
        [[0.5, 1.2], [0.6, 1.5], [0.7, 1.1]],     # above it
        [[-0.2, -0.2], [0.1, -0.2], [0.0, 0.1]],  # across a corner
        [[1.0, 0.3], [1.4, 0.3], [1.2, 0.6]],     # touching the right edge
        [[0.3, -0.4], [0.6, -0.4], [0.5, -1e-9]],  # just below
    ])
    np.testing.assert_array_equal(triangles_in_unit_square(tris), [True, False, False, True, True, False])
    rng = np.random.default_rng(0)
    many = rng.uniform(-1, 2, size=(500, 3, 2))
    expect = (many.max(axis=1) >= 0).all(axis=1) & (many.min(axis=1) <= 1).all(axis=1)
    np.testing.assert_array_equal(triangles_in_unit_square(many), expect)
