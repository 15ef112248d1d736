import numpy as np
import pytest

from meshes import cylinder, uv_sphere
from mmbuild.uv.layout import UVLayout, auto_layout, project, unwrap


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
