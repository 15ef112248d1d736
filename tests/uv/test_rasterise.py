import cv2
import numpy as np
import pytest

from meshes import capsule, cylinder, uv_sphere
from mmbuild.uv.layout import UVLayout, project, unwrap
from mmbuild.uv.rasterise import create_context, interpolate, load_shader, sample_texture
from oracles import rasterise_reference

SHADERS = [("uv_raster.vert", "uv_raster.frag")]


@pytest.mark.parametrize("vert,frag", SHADERS)
def test_every_shader_compiles(vert, frag):
    ctx = create_context()
    try:
        prog = ctx.program(vertex_shader=load_shader(vert), fragment_shader=load_shader(frag))
        assert "in_position" in prog
        prog.release()
    finally:
        ctx.release()


def test_shader_folder_has_only_tested_shaders():
    from pathlib import Path

    folder = Path(__file__).resolve().parents[2] / "shaders"
    files = {p.name for p in folder.iterdir() if p.suffix in (".vert", ".frag", ".geom", ".glsl")}
    from mmbuild.report import WEBGL_SHADERS  # compiled by the browser: tests/test_report.py

    assert files == {name for pair in SHADERS for name in pair} | set(WEBGL_SHADERS)


def test_missing_shader_is_a_clear_error():
    with pytest.raises(FileNotFoundError, match="nope.frag"):
        load_shader("nope.frag")


def test_gl_matches_numpy_reference(gl_rasteriser):
    v, f, _, _ = cylinder(n_theta=12, n_y=5)
    rng = np.random.default_rng(0)
    v = v + rng.normal(0, 0.8, v.shape)  # irregular triangles
    lay = UVLayout("cylindrical", (-np.pi, np.pi), (-65, 65))
    soup = unwrap(v, f, lay)
    gl = gl_rasteriser.rasterise(soup, (48, 64))
    ref = rasterise_reference(soup, (48, 64))
    both = gl.mask & ref.mask
    assert (gl.mask == ref.mask).mean() > 0.99
    same = gl.face_id[both] == ref.face_id[both]
    assert same.mean() > 0.99  # pixel centres on shared edges may go either way
    db = np.abs(gl.bary[both][same] - ref.bary[both][same]).max()
    assert db < 1e-5


def _sample(img, px):
    x = px[:, 0].astype(np.float32).reshape(-1, 1)
    y = px[:, 1].astype(np.float32).reshape(-1, 1)
    return cv2.remap(np.nan_to_num(img).astype(np.float32), x, y, cv2.INTER_LINEAR).reshape(len(px), -1)


@pytest.mark.parametrize("kind", ["cylindrical", "spherical", "capsule"])
def test_xyz_image_returns_vertices(gl_rasteriser, kind):
    if kind == "cylindrical":
        v, f, _, _ = cylinder(radius=50, height=120, n_theta=128, n_y=48)
        lay = UVLayout(kind, (-np.pi, np.pi), (-61, 61))
    elif kind == "capsule":
        v, f, _, h = capsule(radius=50, height=60, n_theta=128, n_s=64)
        lay = UVLayout(kind, (-np.pi, np.pi), (h.min() - 1, h.max() + 1), (0.0, 50.0))
    else:
        v, f, _, _ = uv_sphere(radius=50, n_phi=128, n_el=64)
        lay = UVLayout(kind, (-np.pi, np.pi), (-np.pi / 2, np.pi / 2))
    size = (512, 512)
    soup = unwrap(v, f, lay)
    r = gl_rasteriser.rasterise(soup, size)
    xyz = interpolate(r, f, v)
    assert np.isnan(xyz[~r.mask]).all() and np.isfinite(xyz[r.mask]).all()
    px = lay.uv_to_pixel(lay.to_uv(lay.project(v)), size)
    # bilinear sampling needs its 4 neighbour pixels covered: skip the seam and the open borders
    x0, y0 = np.floor(px[:, 0]).astype(int), np.floor(px[:, 1]).astype(int)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < size[1] - 1) & (y0 < size[0] - 1)
    inner = np.zeros(len(v), bool)
    xi, yi = x0[inside], y0[inside]
    inner[inside] = r.mask[yi, xi] & r.mask[yi + 1, xi] & r.mask[yi, xi + 1] & r.mask[yi + 1, xi + 1]
    assert inner.mean() > 0.9
    got = _sample(xyz, px[inner])
    err = np.linalg.norm(got - v[inner], axis=1)
    mesh_size = np.linalg.norm(np.ptp(v, axis=0))
    assert err.max() < 1e-3 * mesh_size, err.max()


def test_outermost_surface_wins(gl_rasteriser):
    vo, fo, _, _ = cylinder(radius=50, n_theta=20, n_y=6, theta_range=(-0.5, 0.5))
    vi, fi, _, _ = cylinder(radius=40, n_theta=10, n_y=6, theta_range=(-0.2, 0.2))
    for order in (0, 1):  # draw order must not matter
        parts = [(vo, fo), (vi, fi[:, ::-1])] if order == 0 else [(vi, fi[:, ::-1]), (vo, fo)]
        v = np.concatenate([p[0] for p in parts])
        f = np.concatenate([parts[0][1], parts[1][1] + len(parts[0][0])])
        soup = unwrap(v, f, UVLayout("cylindrical", (-0.6, 0.6), (-70, 70)))
        r = gl_rasteriser.rasterise(soup, 128)
        xyz = interpolate(r, f, v)
        radius = np.hypot(xyz[..., 0], xyz[..., 2])[r.mask]
        assert np.allclose(radius, 50, atol=0.1)


def test_texture_is_resampled_through_a_scrambled_atlas(gl_rasteriser):
    """The scan's own UV map is cut in two halves stored swapped in the atlas; the UV-space
    texture must still be the analytic function of the surface position."""
    v, f, th, y = cylinder(radius=50, n_theta=64, n_y=32, theta_range=(-1.0, 1.0))
    tw = 512
    xs = (np.arange(tw) + 0.5) / tw
    # atlas: left half of the surface (theta < 0) goes to the right half of the image and vice versa
    def colour(theta, yy):
        return np.stack([0.5 + 0.4 * np.sin(3 * theta), 0.5 + 0.4 * np.cos(yy / 15), 0.5 + 0 * theta], -1)
    U, V = np.meshgrid(xs, 1 - xs)  # pixel centres in uv, row 0 = top (v = 1)
    theta_of_u = np.where(U >= 0.5, (U - 0.5) * 2 - 1.0, U * 2)  # inverse of the scramble
    tex = colour(theta_of_u, V * 120 - 60).astype(np.float32)
    # per-corner uvs: vertices on the cut get two uv entries
    def scramble(theta):
        return np.where(theta < 0, 0.5 + (theta + 1.0) / 2, theta / 2)
    fth = th[f]
    left = (fth.mean(1) < 0)
    corner_theta = fth
    cu = np.where(left[:, None], 0.5 + (corner_theta + 1.0) / 2, corner_theta / 2)
    cv = (y[f] + 60) / 120
    uv = np.stack([cu.ravel(), cv.ravel()], 1)
    faces_uv = np.arange(uv.shape[0]).reshape(-1, 3)
    lay = UVLayout("cylindrical", (-1.0, 1.0), (-60, 60))
    soup = unwrap(v, f, lay)
    r = gl_rasteriser.rasterise(soup, 256)
    got = sample_texture(r, faces_uv, uv, tex)
    xyz = interpolate(r, f, v)
    c = project(xyz[r.mask].astype(np.float64), "cylindrical")
    want = colour(c[:, 0], c[:, 1])
    err = np.abs(got[r.mask] - want)
    assert np.percentile(err, 99) < 0.02


def test_rasteriser_survives_other_contexts(gl_rasteriser):
    """Creating and releasing another context must not redirect the rasteriser's GL calls."""
    v, f, _, _ = cylinder(n_theta=12, n_y=5)
    soup = unwrap(v, f, UVLayout("cylindrical", (-np.pi, np.pi), (-65, 65)))
    before = gl_rasteriser.rasterise(soup, (48, 64))
    other = create_context()
    other.release()
    after = gl_rasteriser.rasterise(soup, (48, 64))
    assert np.array_equal(before.face_id, after.face_id) and before.mask.mean() > 0.5
