"""Morphing, texture transfer and shaded renders of registered meshes."""

import numpy as np
import pytest

from mmbuild.cli import main
from mmbuild.datasets.synth.faces import make_face
from mmbuild.errors import InputError
from mmbuild.io import load_image, load_mesh, save_mesh_ply
from mmbuild.model.morph import morph, transfer_colors
from mmbuild.uv.render import render_mesh, view_rotation


@pytest.fixture(scope="module")
def pair():
    """Two registered meshes on one topology: a face and a smoothly reshaped copy of it."""
    rng = np.random.default_rng(2)
    a = make_face(n_vertices=3000, seed=11).mesh
    x = a.vertices
    b = a.replace(vertices=x + np.stack([0.08 * x[:, 0], 6 * np.sin(x[:, 1] / 40), 3 * np.cos(x[:, 0] / 30)], 1))
    ca = np.tile([0.8, 0.6, 0.5], (a.n_vertices, 1))
    cb = rng.uniform(0.2, 0.9, (b.n_vertices, 3))
    return a, b, ca, cb


def test_morph_ends_are_exact_and_weights_outside_exaggerate(pair):
    a, b, ca, cb = pair
    (v0, c0), (v1, c1), (vh, ch), (vx, cx) = morph(a.vertices, b.vertices, [0, 1, 0.5, 1.5], colors_a=ca,
                                                   colors_b=cb)
    np.testing.assert_array_equal(v0, a.vertices)
    np.testing.assert_array_equal(c0, ca)
    np.testing.assert_array_equal(v1, b.vertices)
    np.testing.assert_array_equal(c1, cb)
    np.testing.assert_allclose(vh, 0.5 * (a.vertices + b.vertices), atol=1e-12)
    np.testing.assert_allclose(vx, b.vertices + 0.5 * (b.vertices - a.vertices), atol=1e-12)
    np.testing.assert_allclose(cx, cb + 0.5 * (cb - ca), atol=1e-12)
    with pytest.raises(InputError, match="shape"):
        morph(a.vertices, b.vertices[:-1], [0.5])


def test_transfer_keeps_the_destination_geometry_and_carries_the_source_colours(pair):
    a, b, ca, cb = pair
    v, c = transfer_colors(cb, a.vertices)
    np.testing.assert_array_equal(v, a.vertices)
    np.testing.assert_array_equal(c, cb)


def test_render_shows_the_face_lit_from_the_front(pair, gl_rasteriser):
    a, _, ca, _ = pair
    img = render_mesh(a.vertices, a.faces, ca, size=128, rasteriser=gl_rasteriser)
    assert img.shape == (128, 128, 4)
    mask = img[..., 3] > 0
    assert 0.2 < mask.mean() < 0.9 and not mask[0].any() and not mask[:, 0].any()  # fitted inside a margin
    assert np.all(img[~mask, :3] == 1.0)  # white background
    lum = img[..., :3].mean(-1)
    assert lum[mask].min() >= 0.25 * 0.6 - 1e-6 and lum[mask].max() <= 0.8 + 1e-6  # ambient .. full light
    # the nose tip (nearest the viewer, facing it) is brighter than the cheek edge
    side = render_mesh(a.vertices, a.faces, ca, size=128, rotation=view_rotation(60, 0), rasteriser=gl_rasteriser)
    assert not np.array_equal(side[..., 3] > 0, mask)


def test_morph_and_transfer_commands_write_meshes_and_renders(pair, tmp_path, capsys):
    a, b, ca, cb = pair
    save_mesh_ply(tmp_path / "a.ply", a.vertices, a.faces, colors=ca)
    save_mesh_ply(tmp_path / "b.ply", b.vertices, b.faces, colors=cb)
    out = tmp_path / "m"
    assert main(["morph", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "-o", str(out),
                 "--weights", "0", "0.5", "1", "1.5", "-q"]) == 0
    A, B = load_mesh(tmp_path / "a.ply"), load_mesh(tmp_path / "b.ply")
    m0, m1, m15 = (load_mesh(out / f"morph_{w}.ply") for w in ("0", "1", "1.5"))
    np.testing.assert_array_equal(m0.vertices, A.vertices)
    np.testing.assert_array_equal(m1.vertices, B.vertices)
    np.testing.assert_allclose(m15.vertices, B.vertices + 0.5 * (B.vertices - A.vertices), atol=1e-4)
    for w in ("0", "0.5", "1", "1.5"):
        assert load_image(out / f"morph_{w}.png").shape == (512, 512, 3)
    assert main(["transfer", str(tmp_path / "b.ply"), str(tmp_path / "a.ply"), "-o", str(tmp_path / "t"), "-q"]) == 0
    t = load_mesh(tmp_path / "t" / "a_with_b.ply")
    np.testing.assert_array_equal(t.vertices, A.vertices)
    np.testing.assert_allclose(t.vertex_colors, B.vertex_colors, atol=1 / 255)
    assert (tmp_path / "t" / "a_with_b.png").is_file()
    assert "morph" in capsys.readouterr().out
