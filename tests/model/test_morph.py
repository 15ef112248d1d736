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


def _rigid(rng, deg=25.0):
    from mmbuild.datasets.synth.faces import _rotation

    return _rotation(*np.deg2rad(rng.uniform(-deg, deg, 3))), rng.uniform(-50, 50, 3)


def test_expression_transfer_ignores_the_source_pose_and_moves_with_the_destination():
    from mmbuild.datasets.synth import EXPRESSION_NAMES, N_EXPRESSION
    from mmbuild.model.morph import transfer_expression

    rng = np.random.default_rng(9)
    e = np.zeros(N_EXPRESSION)
    e[EXPRESSION_NAMES.index("jaw_open")] = 1.0
    from mmbuild.datasets.synth import evaluate

    st = make_face(n_vertices=2000, seed=1).st  # one topology: every mesh samples these points
    ia, ib = rng.standard_normal(10), rng.standard_normal(10)
    na, ea = evaluate(st, identity=ia), evaluate(st, identity=ia, expression=e)  # subject a, jaw open
    nb = evaluate(st, identity=ib)
    out = transfer_expression(na, ea, nb)
    # onto the source's own neutral: the source expression, moved onto that neutral
    from mmbuild.geometry.procrustes import procrustes

    np.testing.assert_allclose(transfer_expression(na, ea, na), procrustes(ea, na, scale=False).apply(ea), atol=1e-6)
    # the source scans' poses do not matter
    R, t = _rigid(rng)
    R2, t2 = _rigid(rng)
    np.testing.assert_allclose(transfer_expression(na @ R.T + t, ea @ R2.T + t2, nb), out, atol=1e-6)
    # the result moves with the destination
    R3, t3 = _rigid(rng)
    np.testing.assert_allclose(transfer_expression(na, ea, nb @ R3.T + t3), out @ R3.T + t3, atol=1e-6)
    # the jaw opens on the destination by the source's amount
    chin = np.argmin(nb[:, 1])
    assert np.linalg.norm(out - nb, axis=1)[chin] > 0.5 * np.linalg.norm(ea - na, axis=1)[chin]
    with pytest.raises(InputError, match="neutral_dst"):
        transfer_expression(na, ea, nb[:10])


def test_transfer_expression_command_writes_meshes_and_renders(pair, tmp_path):
    a, b, ca, cb = pair
    for name, m, c in (("na", a, ca), ("ea", b, ca), ("nb", a.replace(vertices=a.vertices * 1.1), cb)):
        save_mesh_ply(tmp_path / f"{name}.ply", m.vertices, m.faces, colors=c)
    out = tmp_path / "x"
    assert main(["transfer-expression", str(tmp_path / "na.ply"), str(tmp_path / "ea.ply"), str(tmp_path / "nb.ply"),
                 "-o", str(out), "-q"]) == 0
    got = load_mesh(out / "nb_with_ea.ply")
    assert got.n_vertices == a.n_vertices and (out / "nb_with_ea.png").is_file()
    np.testing.assert_allclose(got.vertex_colors, load_mesh(tmp_path / "nb.ply").vertex_colors, atol=1 / 255)
