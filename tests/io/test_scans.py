"""Scan sources: folders with texture / landmark sidecars, and the scans.csv manifest."""

import os

import numpy as np
import pytest
from conftest import require_data

from mmbuild.datasets.synth.faces import make_face
from mmbuild.errors import InputError
from mmbuild.io import load_image, save_landmarks, save_mesh_obj, write_image
from mmbuild.io.scans import ScanSource, discover_scans, find_texture, load_source, read_manifest


@pytest.fixture(scope="module")
def face():
    return make_face(n_vertices=2000, seed=1).mesh


def _untextured_obj(folder, stem, mesh):
    """An OBJ with texture coordinates but no material library, and its texture as a sidecar PNG."""
    save_mesh_obj(folder / f"{stem}.obj", mesh.replace(name=stem))
    p = folder / f"{stem}.obj"
    p.write_text("\n".join(ln for ln in p.read_text().splitlines() if not ln.startswith(("mtllib", "usemtl"))) + "\n")
    (folder / f"{stem}.mtl").unlink()
    return p


def test_texture_sidecar_is_used_when_the_mesh_names_none(tmp_path, face):
    p = _untextured_obj(tmp_path, "a", face)
    assert find_texture(p) == tmp_path / "a.png"
    (src,) = discover_scans(tmp_path)
    assert src == ScanSource(path=p, texture=tmp_path / "a.png")
    m = load_source(src)
    np.testing.assert_array_equal(m.texture, load_image(tmp_path / "a.png"))
    np.testing.assert_array_equal(m.landmarks, face.landmarks)


def test_a_mesh_with_its_own_texture_ignores_a_sidecar(tmp_path, face):
    save_mesh_obj(tmp_path / "b.obj", face.replace(name="b"))
    own = load_image(tmp_path / "b.png")
    write_image(tmp_path / "b.jpg", np.zeros((8, 8, 3), np.float32))
    (src,) = discover_scans(tmp_path)
    assert src.texture == tmp_path / "b.png"  # the first sidecar suffix that exists
    os.remove(tmp_path / "b.png")
    (src,) = discover_scans(tmp_path)
    assert src.texture == tmp_path / "b.jpg"
    with pytest.raises(InputError, match="missing"):  # the OBJ's own texture is gone: no silent substitute
        load_source(src)
    write_image(tmp_path / "b.png", own)
    np.testing.assert_array_equal(load_source(discover_scans(tmp_path)[0]).texture, own)


def test_manifest_columns_units_and_extra_fields(tmp_path, face):
    scans = tmp_path / "scans"
    (scans / "meshes").mkdir(parents=True)
    cm = face.replace(vertices=face.vertices / 10, landmarks=face.landmarks / 10)
    _untextured_obj(scans / "meshes", "x", cm)
    os.rename(scans / "meshes" / "x.png", scans / "skin.png")
    save_landmarks(scans / "x_points.ljson", cm.landmarks)
    os.remove(scans / "meshes" / "x.ljson")
    (scans / "scans.csv").write_text("scan,texture,landmarks,units,subject,expression\n"
                                     "meshes/x.obj,skin.png,x_points.ljson,cm,p01,neutral\n")
    (src,) = discover_scans(scans)
    assert src.path == scans / "meshes" / "x.obj" and src.texture == scans / "skin.png"
    assert src.landmarks == scans / "x_points.ljson" and src.units == "cm"
    assert src.extra == {"subject": "p01", "expression": "neutral"}
    m = load_source(src)
    np.testing.assert_allclose(m.vertices, face.vertices, rtol=1e-12)  # centimetres -> millimetres
    np.testing.assert_allclose(m.landmarks, face.landmarks, rtol=1e-12)
    assert m.texture is not None


@pytest.mark.parametrize("text, words", [
    ("file,units\nx.obj,mm\n", "no 'scan' column"),
    ("scan,units\nx.obj,furlong\n", "units 'furlong'"),
    ("scan\nx.obj\nx.obj\n", "listed twice"),
    ("scan\nx.png\n", "not a mesh"),
    ("scan\n", "lists no scans"),
])
def test_bad_manifests_name_the_line_and_the_fault(tmp_path, text, words):
    (tmp_path / "scans.csv").write_text(text)
    with pytest.raises(InputError, match=words) as e:
        read_manifest(tmp_path / "scans.csv")
    assert "scans.csv" in str(e.value)


def test_lee_perry_smith_glb_with_a_texture_sidecar_needs_no_flag(tmp_path):
    lee = require_data("lee-perry-smith")
    os.symlink(lee / "LeePerrySmith.glb", tmp_path / "head.glb")
    os.symlink(lee / "Map-COL.jpg", tmp_path / "head.jpg")
    (src,) = discover_scans(tmp_path)
    assert src.texture == tmp_path / "head.jpg"
    m = load_source(src)
    # the face's texture v grows with height on the front of the head (upright, not mirrored)
    pos = m.vertices[m.faces].reshape(-1, 3)
    front = pos[:, 2] > np.quantile(pos[:, 2], 0.8)
    v = m.uv[m.faces_uv].reshape(-1, 2)[front, 1]
    assert np.corrcoef(pos[front, 1], v)[0, 1] > 0.7
