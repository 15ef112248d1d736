"""Tests of mmbuild.io: exact round trips, real scans, and one test per bad input."""

from __future__ import annotations

import json
import logging
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from mmbuild.errors import InputError
from mmbuild.io import (find_landmarks, load_image, load_landmark_indices, load_landmarks, load_mesh, save_landmarks,
                        save_mesh_obj, save_mesh_ply, write_image)
from mmbuild.io.files import _atomic_write
from mmbuild.mesh import TexturedMesh

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
JAMES = DATA / "menpo3d-james"
LEE = DATA / "lee-perry-smith"
needs_james = pytest.mark.skipif(not (JAMES / "james.obj").is_file(),
                                 reason=f"real data not found at {JAMES}")
needs_lee = pytest.mark.skipif(not (LEE / "LeePerrySmith.glb").is_file(),
                               reason=f"real data not found at {LEE}")


def fails(path, problem):
    """pytest.raises(InputError) whose message names ``path`` and matches ``problem``."""
    return pytest.raises(InputError, match=re.escape(str(path)) + r": .*" + problem)


def sample(texture, uv):
    """Nearest-pixel texture lookup, uv origin bottom-left, row 0 = top. (k, 2) -> (k, C)."""
    h, w = texture.shape[:2]
    rows = np.rint((1.0 - uv[:, 1]) * (h - 1)).astype(int) % h
    cols = np.rint(uv[:, 0] * (w - 1)).astype(int) % w
    return texture[rows, cols]


def write_text(path, text):
    path.write_text(text)
    return path


def tetra():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


# --------------------------------------------------------------------------------------
# round trips
# --------------------------------------------------------------------------------------

def test_ply_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3)) * 37.3
    f = rng.integers(0, 50, size=(80, 3))
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    c8 = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    p = save_mesh_ply(tmp_path / "m.ply", v, f, colors=c8.astype(np.float64) / 255)
    m = load_mesh(p)
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(np.rint(m.vertex_colors * 255).astype(np.uint8), c8)
    assert m.vertex_colors.dtype == np.float32 and m.uv is None and m.name == "m"
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    m2 = load_mesh(save_mesh_ply(tmp_path / "n.ply", v, f))
    assert m2.vertex_colors is None
    np.testing.assert_array_equal(m2.vertices, v)


def test_obj_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    v, f = tetra()
    v = v * np.pi + rng.normal(size=v.shape) * 1e-3
    uv = rng.random((7, 2))
    fuv = np.array([[0, 1, 2], [3, 4, 5], [6, 0, 1], [2, 3, 4]])
    tex = (rng.integers(0, 256, size=(6, 5, 3)) / 255).astype(np.float32)
    colors = rng.random((4, 3)).astype(np.float32)
    lm = rng.normal(size=(3, 3))
    mesh = TexturedMesh(vertices=v, faces=f, uv=uv, faces_uv=fuv, texture=tex,
                        vertex_colors=colors, landmarks=lm, name="t")
    save_mesh_obj(tmp_path / "t.obj", mesh)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.ljson", "t.mtl", "t.obj", "t.png"]
    back = load_mesh(tmp_path / "t.obj")
    for field in ("vertices", "faces", "uv", "faces_uv", "texture", "vertex_colors", "landmarks"):
        np.testing.assert_array_equal(getattr(back, field), getattr(mesh, field), err_msg=field)
    plain = TexturedMesh(vertices=v, faces=f)
    save_mesh_obj(tmp_path / "p.obj", plain)
    back = load_mesh(tmp_path / "p.obj")
    np.testing.assert_array_equal(back.vertices, v)
    assert back.uv is None and back.texture is None and back.landmarks is None


def test_image_round_trips(tmp_path):
    rng = np.random.default_rng(2)
    k8 = rng.integers(0, 256, size=(7, 9, 3))
    back = load_image(write_image(tmp_path / "a.png", (k8 / 255).astype(np.float32)))
    assert back.shape == (7, 9, 3) and back.dtype == np.float32
    np.testing.assert_array_equal(np.rint(back * 255), k8)
    np.testing.assert_array_equal(np.rint(load_image(write_image(tmp_path / "b.png",
                                                                 k8.astype(np.uint8))) * 255), k8)
    k16 = rng.integers(0, 65536, size=(5, 4, 4))
    back = load_image(write_image(tmp_path / "c.png", k16 / 65535, bits=16))
    np.testing.assert_array_equal(np.rint(back.astype(np.float64) * 65535), k16)
    grey = load_image(write_image(tmp_path / "g.png", (k8[:, :, 0] / 255)))
    assert grey.shape == (7, 9, 1)
    x = rng.normal(size=(6, 5, 3)).astype(np.float32) * 1e3
    np.testing.assert_array_equal(load_image(write_image(tmp_path / "f.exr", x)), x)
    xh = x.astype(np.float16).astype(np.float32)
    np.testing.assert_array_equal(load_image(write_image(tmp_path / "h.exr", x, half=True)), xh)
    # EXR sorts channels by name; read them back in any order by name
    write_image(tmp_path / "n.exr", x, channels=("Z", "Y", "X"), compression="piz")
    np.testing.assert_array_equal(load_image(tmp_path / "n.exr", channels=("Z", "Y", "X")), x)
    np.testing.assert_array_equal(load_image(tmp_path / "n.exr"), x[:, :, ::-1])
    smooth = np.broadcast_to(np.linspace(0, 1, 32, dtype=np.float32)[None, :, None], (16, 32, 3))
    jpg = load_image(write_image(tmp_path / "j.jpg", smooth))
    assert np.abs(jpg - smooth).max() < 0.05
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["a.png", "b.png", "c.png", "g.png", "f.exr", "h.exr", "n.exr", "j.jpg"])  # no temp files


def test_write_image_refuses_bad_arguments(tmp_path):
    a = np.zeros((4, 4, 3), np.float32)
    with fails(tmp_path / "a.bmpx", "unsupported image format"):
        write_image(tmp_path / "a.bmpx", a)
    with pytest.raises(ValueError, match="bits"):
        write_image(tmp_path / "a.jpg", a, bits=16)
    with pytest.raises(ValueError, match="NaN"):
        write_image(tmp_path / "a.png", np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="channels"):
        write_image(tmp_path / "a.exr", a, channels=("R", "G"))
    with pytest.raises(InputError, match="does not exist"):
        write_image(tmp_path / "no" / "a.png", a)
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_leaves_old_file_and_no_temp_on_failure(tmp_path):
    target = tmp_path / "out.ply"
    target.write_bytes(b"old")

    def broken(tmp):
        tmp.write_bytes(b"half a fi")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        _atomic_write(target, broken)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.ply"]
    save_mesh_ply(target, *tetra())
    assert load_mesh(target).n_vertices == 4
    assert [p.name for p in tmp_path.iterdir()] == ["out.ply"]


@pytest.mark.parametrize("suffix", [".ljson", ".pts", ".txt", ".lm.txt", ".csv", ".npy"])
def test_landmark_round_trip_is_exact(tmp_path, suffix):
    lm = np.random.default_rng(3).normal(size=(68, 3)) * 50
    back = load_landmarks(save_landmarks(tmp_path / f"s{suffix}", lm), expected=68)
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, lm)


@pytest.mark.parametrize("suffix", [".txt", ".csv", ".npy"])
def test_landmark_indices_round_trip(tmp_path, suffix):
    v = np.random.default_rng(4).normal(size=(100, 3))
    idx = np.array([5, 0, 99, 42])
    p = save_landmarks(tmp_path / f"i{suffix}", idx)
    np.testing.assert_array_equal(load_landmark_indices(p, n_vertices=100), idx)
    np.testing.assert_array_equal(load_landmarks(p, vertices=v), v[idx])


# --------------------------------------------------------------------------------------
# formats
# --------------------------------------------------------------------------------------

QUAD_OBJ = """# a unit square as one quad and a triangle on top, relative indices
mtllib nothing-here.mtl
v 0 0 0
v 1 0 0
v 1 1 0   # trailing comment
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 1
f 1/1/1 2/2/1 3/3/1 4/4/1
v 0.5 2 0
vt 0.5 1
f -3/-3 -2/-2 -1/-1
"""


def test_obj_polygons_relative_indices_and_texture_override(tmp_path):
    p = write_text(tmp_path / "q.obj", QUAD_OBJ)
    tex = np.zeros((2, 3), np.uint8)
    m = load_mesh(p, texture=tex)  # the missing MTL does not matter when texture= is given
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [2, 3, 4]])
    np.testing.assert_array_equal(m.faces_uv, [[0, 1, 2], [0, 2, 3], [2, 3, 4]])
    np.testing.assert_array_equal(m.uv[4], [0.5, 1.0])
    assert m.texture.shape == (2, 3, 1) and m.texture.dtype == np.float32


def test_obj_mixed_corner_formats_and_vertex_colours(tmp_path):
    p = write_text(tmp_path / "c.obj", "v 0 0 0 1 0 0\nv 1 0 0 0 255 0\nv 0 1 0 0 0 1\n"
                                       "v 1 1 0 0 0 0\nf 1//1 2//1 3//1\nf 2 4 3\n")
    m = load_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [1, 3, 2]])
    assert m.uv is None
    np.testing.assert_allclose(m.vertex_colors[:2], [[1 / 255, 0, 0], [0, 1, 0]], rtol=1e-6)


@pytest.mark.parametrize("corner", ["{v}", "{v}/{v}", "{v}//1", "{v}/{v}/1", "{v}/{v}/"])
def test_obj_corner_styles_agree(tmp_path, corner):
    vs = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 2 0\n" + "vt 0 0\n" * 5 + "vn 0 0 1\n"
    faces = [[1, 2, 3, 4], [3, 5, 4]]
    body = "".join("f " + " ".join(corner.format(v=i) for i in f) + "\n" for f in faces)
    m = load_mesh(write_text(tmp_path / "c.obj", vs + body))
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [2, 4, 3]])
    assert (m.faces_uv is None) == ("{v}/{v}" not in corner)
    if m.faces_uv is not None:
        np.testing.assert_array_equal(m.faces_uv, m.faces)


def test_obj_merge_duplicates_on_request(tmp_path):
    # a seam-split square as trimesh writes it: positions 0/3 and 2/4 repeated
    p = write_text(tmp_path / "s.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 0 0\nv 1 1 0\nv 0 1 0\n"
                                       "vt 0 0\nvt .5 0\nvt .5 1\nvt .6 0\nvt 1 1\nvt .6 1\n"
                                       "f 1/1 2/2 3/3\nf 4/4 5/5 6/6\n")
    assert load_mesh(p).n_vertices == 6
    write_text(tmp_path / "s.txt", "5\n")  # an index sidecar refers to the file's own order
    m = load_mesh(p, merge_duplicates=True)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.faces_uv, [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(m.landmarks, [[0, 1, 0]])


def test_obj_texture_from_mtl_relative_to_the_mtl(tmp_path):
    (tmp_path / "mat").mkdir()
    img = np.random.default_rng(5).integers(0, 256, size=(4, 6, 3)).astype(np.uint8)
    write_image(tmp_path / "mat" / "skin.png", img)
    write_text(tmp_path / "mat" / "s.mtl", "newmtl a\nKd 1 1 1\nmap_Kd -s 1 1 1 skin.png\n")
    p = write_text(tmp_path / "s.obj", "mtllib mat/s.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\n"
                                       "vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    m = load_mesh(p)
    np.testing.assert_array_equal(np.rint(m.texture * 255), img)
    assert m.has_texture


def test_ply_ascii_quads_per_face_texcoords_and_texture_file(tmp_path):
    write_image(tmp_path / "t.png", np.full((2, 2, 3), 0.5, np.float32))
    p = write_text(tmp_path / "a.ply", """ply
format ascii 1.0
comment TextureFile t.png
element vertex 5
property float x
property float y
property float z
property ushort red
property ushort green
property ushort blue
element face 2
property list uchar int vertex_indices
property list uchar float texcoord
end_header
0 0 0 65535 0 0
1 0 0 0 65535 0
1 1 0 0 0 65535
0 1 0 0 0 0
2 2 0 0 0 0
4 0 1 2 3 8 0 0 1 0 1 1 0 1
3 2 4 3 6 1 1 0.5 0.5 0 1
""")
    m = load_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [2, 4, 3]])
    np.testing.assert_array_equal(m.uv[m.faces_uv], [[[0, 0], [1, 0], [1, 1]],
                                                     [[0, 0], [1, 1], [0, 1]],
                                                     [[1, 1], [0.5, 0.5], [0, 1]]])
    assert m.uv.shape == (5, 2)  # shared corners' UVs are shared
    np.testing.assert_array_equal(m.vertex_colors[:3], np.eye(3))
    assert m.texture.shape == (2, 2, 3)


def ply_binary(path, endian, v, faces, extra_vertex=None):
    """Hand-written binary PLY; ``faces`` may be ragged (list of lists)."""
    e = "<" if endian == "little" else ">"
    names = ["x", "y", "z"] + ([] if extra_vertex is None else list(extra_vertex))
    head = ["ply", f"format binary_{endian}_endian 1.0", f"element vertex {len(v)}"]
    head += [f"property double {n}" for n in names]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    body = b""
    cols = [v[:, 0], v[:, 1], v[:, 2]] + ([] if extra_vertex is None
                                          else list(extra_vertex.values()))
    for row in zip(*cols):
        body += struct.pack(f"{e}{len(row)}d", *row)
    for f in faces:
        body += struct.pack(f"{e}B{len(f)}i", len(f), *f)
    path.write_bytes(("\n".join(head) + "\n").encode() + body)
    return path


@pytest.mark.parametrize("endian", ["little", "big"])
def test_ply_binary_mixed_polygons(tmp_path, endian):
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 2, 0.5]], float)
    m = load_mesh(ply_binary(tmp_path / "b.ply", endian, v, [[0, 1, 2, 3], [2, 4, 3]]))
    np.testing.assert_array_equal(m.vertices, v)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3], [2, 4, 3]])


def test_ply_per_vertex_uv_seam_is_merged(tmp_path):
    # a square split along a UV seam: positions 0/3 and 2/4 duplicated with other UVs
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    uv = {"s": np.array([0, .5, .5, .6, 1, .6]), "t": np.array([0, 0, 1, 0, 1, 1.])}
    m = load_mesh(ply_binary(tmp_path / "s.ply", "little", v, [[0, 1, 2], [3, 4, 5]], uv))
    np.testing.assert_array_equal(m.vertices, v[[0, 1, 2, 5]])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.uv[m.faces_uv].reshape(-1, 2), np.stack([uv["s"], uv["t"]], 1))


def test_off_with_quads_and_colours(tmp_path):
    p = write_text(tmp_path / "c.off", "COFF\n# comment\n4 1 0\n0 0 0 255 0 0 255\n"
                                       "1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n0 1 0 0 0 0 255\n"
                                       "4 0 1 2 3\n")
    m = load_mesh(p)
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(m.vertex_colors[:3], np.eye(3))


def make_glb(path, positions, raw_uv, indices, png_bytes, translation=(0.0, 0.0, 0.0)):
    """A minimal spec-conforming GLB (glTF 2.0 binary), written by hand.

    ``raw_uv`` is in glTF's own convention: origin at the *top*-left of the image.
    """
    pos = np.asarray(positions, "<f4").tobytes()
    uvb = np.asarray(raw_uv, "<f4").tobytes()
    idx = np.asarray(indices, "<u4").tobytes()
    views, blob = [], b""
    for chunk in (pos, uvb, idx, png_bytes):
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(chunk)})
        blob += chunk + b"\0" * (-len(chunk) % 4)
    p = np.asarray(positions, np.float32)
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": list(translation)}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1},
                                    "indices": 2, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}], "images": [{"bufferView": 3, "mimeType": "image/png"}],
        "buffers": [{"byteLength": len(blob)}], "bufferViews": views,
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(p), "type": "VEC3",
             "min": p.min(0).tolist(), "max": p.max(0).tolist()},
            {"bufferView": 1, "componentType": 5126, "count": len(p), "type": "VEC2"},
            {"bufferView": 2, "componentType": 5125, "count": int(np.size(indices)),
             "type": "SCALAR"}],
    }
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    out = struct.pack("<I", len(js)) + b"JSON" + js + struct.pack("<I", len(blob)) + b"BIN\0" + blob
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(out)) + out)
    return path


def test_glb_uv_convention_seam_merge_and_node_transform(tmp_path):
    # texture: top-left red, top-right green, bottom-left blue, bottom-right white
    img = np.array([[[1, 0, 0], [0, 1, 0]], [[0, 0, 1], [1, 1, 1]]], np.uint8) * 255
    png = write_image(tmp_path / "tex.png", img).read_bytes()
    # unit square in the xy plane, split along its diagonal (duplicated corners 0/3 and 2/4);
    # a conforming glTF gives the point (x, y) the texture coordinate (x, 1 - y)
    xy = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], float)
    positions = np.column_stack([xy, np.zeros(6)])
    raw_uv = np.column_stack([xy[:, 0], 1 - xy[:, 1]])
    p = make_glb(tmp_path / "sq.glb", positions, raw_uv, [0, 1, 2, 3, 4, 5], png,
                 translation=(10.0, 0.0, 0.0))
    m = load_mesh(p)
    assert m.n_vertices == 4 and m.n_faces == 2
    np.testing.assert_array_equal(m.vertices, positions[[0, 1, 2, 5]] + [10, 0, 0])
    np.testing.assert_array_equal(m.faces, [[0, 1, 2], [0, 2, 3]])
    # bottom-left origin: uv equals the position's (x, y) ...
    np.testing.assert_allclose(m.uv[m.faces_uv].reshape(-1, 2), xy, atol=1e-7)
    # ... and samples the image the way a glTF viewer would
    np.testing.assert_array_equal(sample(m.texture, np.array([[0, 1], [1, 1], [0, 0], [1, 0.]])),
                                  img.reshape(-1, 3) / 255)
    assert m.texture.dtype == np.float32


def test_sidecar_landmarks_order_and_opt_out(tmp_path):
    v, f = tetra()
    p = save_mesh_ply(tmp_path / "s.ply", v, f)
    assert find_landmarks(p) is None
    assert load_mesh(p).landmarks is None
    write_text(tmp_path / "s.txt", "3\n1\n")  # vertex indices
    np.testing.assert_array_equal(load_mesh(p).landmarks, v[[3, 1]])
    save_landmarks(tmp_path / "s.lm.txt", v[:3] + 5)
    save_landmarks(tmp_path / "s.pts", v[:2] * 2)
    assert find_landmarks(p) == tmp_path / "s.pts"
    np.testing.assert_array_equal(load_mesh(p).landmarks, v[:2] * 2)
    (tmp_path / "s.pts").unlink()
    assert find_landmarks(p) == tmp_path / "s.lm.txt"
    assert load_mesh(p, landmarks=False).landmarks is None
    np.testing.assert_array_equal(load_mesh(p, landmarks=tmp_path / "s.txt").landmarks, v[[3, 1]])


def test_menpo_face_labelling_is_reordered_to_ibug(tmp_path):
    pts = np.arange(68 * 3, dtype=float).reshape(68, 3)
    groups, start = [], 0
    for name, n in [("chin", 17), ("leye", 6), ("reye", 6), ("leyebrow", 5), ("nose", 9),
                    ("reyebrow", 5), ("mouth", 20)]:
        groups.append({"label": name, "mask": list(range(start, start + n))})
        start += n
    doc = {"version": 2, "labels": groups, "landmarks": {"points": pts.tolist()}}
    got = load_landmarks(write_text(tmp_path / "m.ljson", json.dumps(doc)))
    np.testing.assert_array_equal(got[17:22], pts[29:34])  # right brow
    np.testing.assert_array_equal(got[36:42], pts[17:23])  # right eye
    np.testing.assert_array_equal(np.sort(got[:, 0]), pts[:, 0])  # a permutation
    doc["labels"] = [{"label": "all", "mask": list(range(68))}]  # other labellings: as stored
    np.testing.assert_array_equal(load_landmarks(write_text(tmp_path / "o.ljson", json.dumps(doc))),
                                  pts)


def test_landmark_formats(tmp_path):
    pts = np.arange(12, dtype=float).reshape(4, 3) / 7
    v1 = {"version": 1, "groups": [{"label": "a", "landmarks": [{"point": p} for p in
                                                                pts[:2].tolist()]},
                                   {"label": "b", "landmarks": [{"point": p} for p in
                                                                pts[2:].tolist()]}]}
    v2 = {"version": 2, "labels": [], "landmarks": {"points": pts.tolist(), "connectivity": []}}
    v3 = {"version": 3, "groups": {"g": {"landmarks": {"points": pts.tolist()}, "labels": []}}}
    for i, doc in enumerate((v1, v2, v3)):
        p = write_text(tmp_path / f"v{i}.ljson", json.dumps(doc))
        np.testing.assert_array_equal(load_landmarks(p), pts)
    csv = write_text(tmp_path / "h.csv", "x, y, z\n" + "\n".join(",".join(map(repr, r))
                                                                 for r in pts.tolist()))
    np.testing.assert_array_equal(load_landmarks(csv), pts)
    txt = write_text(tmp_path / "w.txt", "# comment\n\n" + "\n".join(
        "\t".join(map(repr, r)) for r in pts.tolist()))
    np.testing.assert_array_equal(load_landmarks(txt), pts)
    pts_file = write_text(tmp_path / "a.pts", "version: 1\nn_points: 4\n{\n" + "\n".join(
        " ".join(map(repr, r)) for r in pts.tolist()) + "\n}\n")
    np.testing.assert_array_equal(load_landmarks(pts_file, expected=4), pts)


# --------------------------------------------------------------------------------------
# real scans
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def james():
    if not (JAMES / "james.obj").is_file():
        pytest.skip(f"real data not found at {JAMES}")
    return load_mesh(JAMES / "james.obj")


@needs_james
def test_james_loads_unsplit_with_texture_and_sidecar_landmarks(james):
    assert james.vertices.shape == (6393, 3) and james.faces.shape == (12228, 3)
    assert james.uv.shape == (6680, 2) and james.faces_uv.shape == (12228, 3)
    assert james.texture.shape == (1600, 2400, 3)
    assert james.landmarks.shape == (68, 3)
    # the file uses menpo's older labelling (chin, leye, reye, leyebrow, nose, reyebrow, mouth);
    # the loader puts the points in iBUG 68 order
    group = json.loads((JAMES / "james.ljson").read_text())["groups"]["LJSON"]
    assert [lab["label"] for lab in group["labels"]] == [
        "chin", "leye", "reye", "leyebrow", "nose", "reyebrow", "mouth"]
    in_file = np.array(group["landmarks"]["points"])
    ibug_from_file = np.r_[0:17, 29:34, 43:48, 34:43, 17:29, 48:68]
    np.testing.assert_array_equal(james.landmarks, in_file[ibug_from_file])
    lm = james.landmarks  # iBUG anatomy, y up, x to the viewer's right (the subject's left)
    assert lm[17:22, 0].mean() < 0 < lm[22:27, 0].mean()  # right brow, left brow
    assert lm[36:42, 0].mean() < 0 < lm[42:48, 0].mean()  # right eye, left eye
    assert lm[17:27, 1].mean() > lm[36:48, 1].mean() > lm[30, 1] > lm[48:68, 1].mean() > lm[8, 1]
    assert lm[30, 2] == lm[27:36, 2].max()  # the nose tip is the frontmost nose point
    # iBUG left/right pairs are mirror images: their midpoints lie on one plane (within
    # 1.4 mm here; 16 mm in the file's own order)
    mirror = np.r_[16:-1:-1, 26:16:-1, 27:31, 35:30:-1, 45:41:-1, 47, 46, 39:35:-1, 41, 40,
                   54:47:-1, 59:54:-1, 64:59:-1, 67:64:-1]
    mid, diff = (lm + lm[mirror]) / 2, lm - lm[mirror]
    normal = np.linalg.svd(diff)[2][0]
    assert np.sqrt(np.mean(((mid - mid.mean(0)) @ normal) ** 2)) < 3.0
    assert james.name == "james" and james.source == str(JAMES / "james.obj")


@needs_james
def test_james_agrees_with_trimesh_corner_by_corner(james):
    trimesh = pytest.importorskip("trimesh")
    tm = trimesh.load(JAMES / "james.obj", process=False)  # splits positions at seams
    assert len(tm.vertices) == 6680
    np.testing.assert_array_equal(james.vertices[james.faces], tm.vertices[tm.faces])
    np.testing.assert_array_equal(james.uv[james.faces_uv], tm.visual.uv[tm.faces])
    # trimesh samples its (PIL-decoded) texture; ours must give the same colours
    theirs = tm.visual.to_color().vertex_colors[tm.faces.ravel(), :3] / 255.0
    ours = sample(james.texture, james.uv[james.faces_uv].reshape(-1, 2))
    diff = np.abs(ours - theirs)
    assert diff.mean() < 1 / 255 and np.quantile(diff, 0.99) < 4 / 255


@needs_james
def test_james_landmarks_sample_skin(james):
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(james.vertices).query(james.landmarks)
    corner = np.array([np.argwhere(james.faces == i)[0] for i in nearest])
    uv = james.uv[james.faces_uv[corner[:, 0], corner[:, 1]]]
    rgb = sample(james.texture, uv)
    background = np.median(james.texture[:100, :100].reshape(-1, 3), axis=0)  # dark blue
    assert background[2] > background[0] and background.max() < 0.25
    # skin, not background: reddish and bright
    assert np.median(rgb[:, 0]) > 0.35
    assert np.mean(rgb[:, 0] > rgb[:, 2]) > 0.9
    # the photos are upright: in the image, brows (17-26) lie above the nose tip (30), which
    # lies above the mouth (48-67), which lies above the chin (8); a flipped v reverses this
    row = (1 - uv[:, 1]) * (james.texture.shape[0] - 1)
    assert row[17:27].mean() < row[30] < row[48:68].mean() < row[8]


@needs_lee
def test_lee_perry_smith_glb_with_external_texture():
    m = load_mesh(LEE / "LeePerrySmith.glb", texture=LEE / "Map-COL.jpg")
    assert m.texture.shape == (1024, 1024, 3)
    assert m.n_faces == 17684 and m.uv.shape == (9279, 2) and m.faces_uv.shape == (17684, 3)
    assert m.n_vertices <= 9279
    assert len(np.unique(m.vertices, axis=0)) == m.n_vertices  # seams merged
    assert (m.uv >= 0).all() and (m.uv <= 1).all()
    assert m.landmarks is None
    # a texture given separately for a glTF mesh is applied the way three.js applies a separately
    # loaded texture (OpenGL-style v), which is what this three.js example asset needs: by default,
    # with no flag, texture v grows with height y on the front of the face; flip_v=False keeps
    # glTF's own top-left reading, which turns the face upside down
    spec = load_mesh(LEE / "LeePerrySmith.glb", texture=LEE / "Map-COL.jpg", flip_v=False)
    np.testing.assert_array_equal(spec.uv[:, 1], 1 - m.uv[:, 1])
    pos = m.vertices[m.faces].reshape(-1, 3)
    front = pos[:, 2] > np.quantile(pos[:, 2], 0.8)
    corr = [np.corrcoef(pos[front, 1], mm.uv[mm.faces_uv].reshape(-1, 2)[front, 1])[0, 1]
            for mm in (m, spec)]
    assert corr[0] > 0.7 and corr[1] < -0.7
    assert load_mesh(LEE / "LeePerrySmith.glb").texture is None  # none embedded


# --------------------------------------------------------------------------------------
# bad input: every message names the file and the fault
# --------------------------------------------------------------------------------------

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


def test_missing_files(tmp_path):
    for fn in (load_mesh, load_image, load_landmarks):
        with fails(tmp_path / "nope.obj", "does not exist"):
            fn(tmp_path / "nope.obj")


def test_unknown_mesh_format(tmp_path):
    p = write_text(tmp_path / "m.stl", "solid x\n")
    with fails(p, "unknown mesh format '.stl'"):
        load_mesh(p)


def test_missing_texture_and_material_library(tmp_path):
    write_text(tmp_path / "m.mtl", "newmtl a\nmap_Kd gone.jpg\n")
    p = write_text(tmp_path / "m.obj", "mtllib m.mtl\nusemtl a\n" + TRI + "vt 0 0\nf 1/1 2/1 3/1\n")
    with fails(p, r"texture 'gone.jpg' referenced by map_Kd in m.mtl is missing"):
        load_mesh(p)
    q = write_text(tmp_path / "n.obj", "mtllib absent.mtl\n" + TRI + "f 1 2 3\n")
    with fails(q, r"material library 'absent.mtl' \(mtllib\) not found"):
        load_mesh(q)
    r = write_text(tmp_path / "r.ply", "ply\nformat ascii 1.0\ncomment TextureFile tx.png\n"
                                       "element vertex 3\nproperty float x\nproperty float y\n"
                                       "property float z\nelement face 1\n"
                                       "property list uchar int vertex_indices\nend_header\n"
                                       "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with fails(r, "texture 'tx.png' named by the TextureFile comment is missing"):
        load_mesh(r)
    g = write_text(tmp_path / "g.gltf", json.dumps({"asset": {"version": "2.0"},
                                                    "images": [{"uri": "gone%20away.png"}]}))
    with fails(g, "texture image 'gone%20away.png' it refers to is missing"):
        load_mesh(g)
    with fails(g, "contains no triangle mesh"):
        load_mesh(g, texture=np.zeros((2, 2, 3)))


def test_several_textures_are_refused(tmp_path):
    write_text(tmp_path / "m.mtl", "newmtl a\nmap_Kd a.png\nnewmtl b\nmap_Kd b.png\n")
    p = write_text(tmp_path / "m.obj", "mtllib m.mtl\n" + TRI + "vt 0 0\nusemtl a\nf 1/1 2/1 3/1\n"
                                       "usemtl b\nf 3/1 2/1 1/1\n")
    with fails(p, r"its materials use 2 texture images \(a.png, b.png\)"):
        load_mesh(p)
    assert load_mesh(p, texture=np.ones((2, 2, 3))).n_faces == 2


def test_non_finite_coordinates(tmp_path):
    p = write_text(tmp_path / "n.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with fails(p, "NaN/inf"):
        load_mesh(p)


def test_out_of_range_faces(tmp_path):
    p = write_text(tmp_path / "o.obj", TRI + "f 1 2 7\n")
    with fails(p, "face 0 indexes vertex .* but the mesh has 3 vertices"):
        load_mesh(p)
    q = write_text(tmp_path / "z.obj", TRI + "f 0 1 2\n")
    with fails(q, "index 0; OBJ indices start at 1"):
        load_mesh(q)
    bad = ply_binary(tmp_path / "b.ply", "little", tetra()[0], [[0, 1, 9]])
    with fails(bad, "face 0 indexes vertex"):
        load_mesh(bad)


def test_degenerate_faces(tmp_path, caplog):
    p = write_text(tmp_path / "d.obj", TRI + "f 1 1 2\n")
    with fails(p, "all 1 faces are degenerate"):
        load_mesh(p)
    q = write_text(tmp_path / "e.obj", TRI + "v 2 0 0\nf 1 2 3\nf 1 2 4\n")  # 1, 2, 4 collinear
    with caplog.at_level(logging.WARNING, logger="mmbuild.io"):
        m = load_mesh(q)
    assert m.n_faces == 1
    assert any(str(q) in r.getMessage() and "dropped 1 degenerate" in r.getMessage()
               for r in caplog.records)


def test_empty_meshes(tmp_path):
    p = write_text(tmp_path / "e.obj", "")
    with fails(p, "contains no vertices"):
        load_mesh(p)
    q = write_text(tmp_path / "v.obj", TRI)
    with fails(q, "empty .no faces."):
        load_mesh(q)
    r = write_text(tmp_path / "e.ply", "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                       "property float y\nproperty float z\nend_header\n")
    with fails(r, "empty"):
        load_mesh(r)


def test_corrupt_files(tmp_path):
    good = save_mesh_ply(tmp_path / "g.ply", *tetra())
    data = good.read_bytes()
    cut = tmp_path / "cut.ply"
    cut.write_bytes(data[:-7])
    with fails(cut, "binary PLY is truncated"):
        load_mesh(cut)
    nohead = tmp_path / "h.ply"
    nohead.write_bytes(data[:30])
    with fails(nohead, "no 'end_header'"):
        load_mesh(nohead)
    ascii_cut = write_text(tmp_path / "a.ply", "ply\nformat ascii 1.0\nelement vertex 3\n"
                                               "property float x\nproperty float y\n"
                                               "property float z\nend_header\n0 0 0\n")
    with fails(ascii_cut, "ASCII PLY is truncated"):
        load_mesh(ascii_cut)
    junk = write_text(tmp_path / "j.ply", "hello, I am not a mesh\n")
    with fails(junk, "is not a PLY file"):
        load_mesh(junk)
    text = write_text(tmp_path / "t.obj", TRI + "v 1 2 abc\nf 1 2 3\n")
    with fails(text, "line 4: cannot parse 'v 1 2 abc'"):
        load_mesh(text)
    corner = write_text(tmp_path / "c.obj", TRI + "f 1 2 x/3\n")
    with fails(corner, "line 4: cannot parse face corner 'x/3'"):
        load_mesh(corner)
    binary = tmp_path / "b.obj"
    binary.write_bytes(bytes(range(256)) * 4)
    with fails(binary, "binary data"):
        load_mesh(binary)
    glb = tmp_path / "g.glb"
    glb.write_bytes(b"glTF\x02\x00\x00\x00garbage" * 3)
    with fails(glb, "cannot be read as glTF"):
        load_mesh(glb)
    off = write_text(tmp_path / "o.off", "OFF\n4 2 0\n0 0 0\n")
    with fails(off, "OFF file is truncated"):
        load_mesh(off)


def test_bad_landmark_files(tmp_path):
    lm = np.zeros((5, 3))
    p = save_landmarks(tmp_path / "five.ljson", lm)
    with fails(p, "holds 5 landmarks, expected 68"):
        load_landmarks(p, expected=68)
    two = write_text(tmp_path / "two.pts", "version: 1\nn_points: 2\n{\n1 2\n3 4\n}\n")
    with fails(two, "2D landmarks .2 x 2.; mmbuild needs 3D"):
        load_landmarks(two)
    count = write_text(tmp_path / "n.pts", "version: 1\nn_points: 68\n{\n1 2 3\n}\n")
    with fails(count, "declares n_points: 68 but holds 1"):
        load_landmarks(count)
    bad = write_text(tmp_path / "bad.txt", "x y z\n1 2 3\n4 five 6\n")
    with fails(bad, "line 3: cannot parse '4 five 6'"):
        load_landmarks(bad)
    ragged = write_text(tmp_path / "r.csv", "1,2,3\n4,5\n")
    with fails(ragged, "line 2 has 2 values"):
        load_landmarks(ragged)
    idx = write_text(tmp_path / "i.txt", "0\n7\n")
    with fails(idx, "pass vertices="):
        load_landmarks(idx)
    with fails(idx, "vertex index 7 is out of range for a mesh with 4 vertices"):
        load_landmarks(idx, vertices=tetra()[0])
    frac = write_text(tmp_path / "f.txt", "0.5\n1.5\n")
    with fails(frac, "one column of non-integer"):
        load_landmarks(frac)
    obj = tmp_path / "o.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with fails(obj, "cannot be read as a .npy"):
        load_landmarks(obj)
    js = write_text(tmp_path / "j.ljson", "{not json")
    with fails(js, "is not valid JSON"):
        load_landmarks(js)
    nulls = write_text(tmp_path / "null.ljson", json.dumps(
        {"version": 2, "landmarks": {"points": [[1, 2, 3], [None, None, None]]}}))
    with fails(nulls, r"landmark 1 has missing \(null\)"):
        load_landmarks(nulls)
    with fails(tmp_path / "x.yaml", "unknown landmark format"):
        load_landmarks(write_text(tmp_path / "x.yaml", "1 2 3\n"))
    # a broken sidecar is reported when the mesh is loaded
    mesh = save_mesh_ply(tmp_path / "two.ply", *tetra())
    with fails(two, "2D landmarks .* landmark sidecar of two.ply; pass landmarks=False"):
        load_mesh(mesh)
    assert load_mesh(mesh, landmarks=False).landmarks is None


def test_unreadable_images(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all" * 10)
    with fails(junk, "cannot be read as an image"):
        load_image(junk)
    full = write_image(tmp_path / "full.jpg", np.random.default_rng(6).random((128, 128, 3)))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 2 // 3])
    with fails(cut, "could not be decoded"):
        load_image(cut)
    with fails(junk, "cannot be read as an image"):
        load_mesh(write_text(tmp_path / "m.obj", TRI + "f 1 2 3\n"), texture=junk)
    with fails(tmp_path / "full.jpg", r"no channel\(s\) \['Z'\]"):
        load_image(full, channels=("Z",))
