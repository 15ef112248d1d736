"""A corpus of malformed and hostile scans, generated here (no binary fixtures).

For each case: ``mmbuild unwrap`` exits non-zero with one log line that names the file and
the fault, no traceback, and no output file for it; a build of a folder holding every
case beside good scans (landmarked and unlandmarked) builds the model and lists exactly
the bad scans in ``failed.json``, each with its reason.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from mmbuild.cli import main
from mmbuild.datasets.synth.faces import make_face
from mmbuild.io import save_landmarks, save_mesh_obj

N_VERTICES = 2500


@pytest.fixture(scope="module")
def good_meshes():
    """Three landmarked synthetic people (TexturedMesh, mm)."""
    rng = np.random.default_rng(3)
    return [make_face(identity=rng.standard_normal(10) if i else None, n_vertices=N_VERTICES, pose="random",
                      seed=40 + i).mesh for i in range(4)]


# every case: (kind, writer(folder, stem, good_mesh) -> None, words the error must contain)
def _write_good(folder: Path, stem: str, mesh, *, landmarks=True):
    save_mesh_obj(folder / f"{stem}.obj", mesh.replace(name=stem), landmarks=landmarks)


def _replace_obj(folder, stem, mesh, fn):
    _write_good(folder, stem, mesh)
    p = folder / f"{stem}.obj"
    p.write_text(fn(p.read_text()))


def _with_landmarks(folder, stem, mesh, lm):
    _write_good(folder, stem, mesh, landmarks=False)
    save_landmarks(folder / f"{stem}.ljson", lm)


def _ljson_text(folder, stem, mesh, text):
    _write_good(folder, stem, mesh, landmarks=False)
    (folder / f"{stem}.ljson").write_text(text)


def _ply_header(n_vertices, n_faces, fmt="binary_little_endian"):
    return (f"ply\nformat {fmt} 1.0\nelement vertex {n_vertices}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
            ).encode()


def _set_vertex(text, i, value):
    lines = text.splitlines()
    vi = [k for k, ln in enumerate(lines) if ln.startswith("v ")]
    lines[vi[i]] = "v " + value
    return "\n".join(lines) + "\n"


def _bad_face(text, face):
    return text + f"f {face}\n"


def _mtl(folder, stem, content: str):
    (folder / f"{stem}.mtl").write_text(content)


def case_list():
    C = []

    def case(kind, words):
        def deco(fn):
            C.append((kind, fn, words))
            return fn
        return deco

    @case("empty_file", ["empty"])
    def _(f, s, m):
        (f / f"{s}.obj").write_bytes(b"")

    @case("binary_garbage", ["binary"])
    def _(f, s, m):
        (f / f"{s}.obj").write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())

    @case("truncated_in_vertices", ["no faces"])
    def _(f, s, m):
        _write_good(f, s, m)
        p = f / f"{s}.obj"
        text = p.read_text()
        p.write_text(text[: text.index("\nvt ") if "\nvt " in text else len(text) // 3])

    @case("nan_vertex", ["nan"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _set_vertex(t, 5, "nan 0 0"))

    @case("inf_vertex", ["inf"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _set_vertex(t, 7, "1 inf 0"))

    @case("face_index_out_of_range", ["vertex", "range"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _bad_face(t, "1/1 2/2 999999/3"))

    @case("face_index_zero", ["index 0"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _bad_face(t, "0 1 2"))

    @case("two_vertex_face", ["face"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _bad_face(t, "1 2"))

    @case("zero_area_mesh", ["degenerate"])
    def _(f, s, m):
        (f / f"{s}.obj").write_text("v 0 0 0\nv 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2 3\nf 2 3 4\n")

    @case("non_numeric_vertex", ["v"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: _set_vertex(t, 3, "a b c"))

    @case("missing_material_library", ["mtllib", "not found"])
    def _(f, s, m):
        _write_good(f, s, m)
        (f / f"{s}.mtl").unlink()

    @case("missing_texture", ["missing"])
    def _(f, s, m):
        _write_good(f, s, m)
        _mtl(f, s, f"newmtl material_0\nmap_Kd {s}_nothere.png\n")

    @case("texture_is_a_folder", ["folder"])
    def _(f, s, m):
        _write_good(f, s, m)
        (f / f"{s}_dir.png").mkdir()
        _mtl(f, s, f"newmtl material_0\nmap_Kd {s}_dir.png\n")

    @case("truncated_texture", ["decoded"])
    def _(f, s, m):
        _write_good(f, s, m)
        png = f / f"{s}.png"
        png.write_bytes(png.read_bytes()[:400])

    @case("texture_claims_60000_squared", ["image"])
    def _(f, s, m):
        _write_good(f, s, m)
        import zlib

        def chunk(kind, data):
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        (f / f"{s}.png").write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 60000, 60000,
                                                                                     8, 2, 0, 0, 0))
                                     + chunk(b"IDAT", zlib.compress(b"\x00" * 100)) + chunk(b"IEND", b""))

    @case("texture_path_leaves_the_folder", ["outside"])
    def _(f, s, m):
        _write_good(f, s, m)
        _mtl(f, s, "newmtl material_0\nmap_Kd ../../../../../../etc/passwd\n")

    @case("material_library_leaves_the_folder", ["outside"])
    def _(f, s, m):
        _replace_obj(f, s, m, lambda t: t.replace(f"mtllib {s}.mtl", "mtllib ../../../../../../etc/x.mtl"))

    @case("several_textures", ["texture"])
    def _(f, s, m):
        _write_good(f, s, m)
        (f / f"{s}_b.png").write_bytes((f / f"{s}.png").read_bytes())
        _mtl(f, s, f"newmtl material_0\nmap_Kd {s}.png\nnewmtl other\nmap_Kd {s}_b.png\n")

        def two(t):
            lines = t.splitlines()
            k = next(i for i, ln in enumerate(lines) if ln.startswith("f "))
            half = k + (len(lines) - k) // 2
            return "\n".join(lines[:half] + ["usemtl other"] + lines[half:]) + "\n"
        p = f / f"{s}.obj"
        p.write_text(two(p.read_text()))

    @case("ten_landmarks", ["10 landmarks"])
    def _(f, s, m):
        _with_landmarks(f, s, m, m.landmarks[:10])

    @case("sixty_nine_landmarks", ["69 landmarks"])
    def _(f, s, m):
        _with_landmarks(f, s, m, np.vstack([m.landmarks, m.landmarks[:1] + 1.0]))

    @case("landmark_far_away", ["landmark 30", "surface"])
    def _(f, s, m):
        lm = m.landmarks.copy()
        lm[30] += [1e9, 0, 0]
        _with_landmarks(f, s, m, lm)

    @case("collapsed_landmarks", ["distinct point"])
    def _(f, s, m):
        _with_landmarks(f, s, m, np.repeat(m.landmarks[30:31], 68, axis=0))

    @case("null_landmark", ["landmark 4"])
    def _(f, s, m):
        pts = m.landmarks.tolist()
        pts[4] = [None, None, None]
        _ljson_text(f, s, m, json.dumps({"version": 2, "landmarks": {"points": pts}}))

    @case("string_landmark", ["landmark 2", "not a number"])
    def _(f, s, m):
        pts = m.landmarks.tolist()
        pts[2] = ["x", "y", "z"]
        _ljson_text(f, s, m, json.dumps({"version": 2, "landmarks": {"points": pts}}))

    @case("json_nested_100000_deep", ["nested"])
    def _(f, s, m):
        _ljson_text(f, s, m, "[" * 100000 + "]" * 100000)

    @case("landmarks_not_json", ["JSON"])
    def _(f, s, m):
        _ljson_text(f, s, m, "{ this is not json")

    @case("two_d_landmarks", ["2D"])
    def _(f, s, m):
        _write_good(f, s, m, landmarks=False)
        rows = "\n".join(f"{x} {y}" for x, y in m.landmarks[:, :2])
        (f / f"{s}.pts").write_text(f"version: 1\nn_points: 68\n{{\n{rows}\n}}\n")

    @case("landmark_index_out_of_range", ["out of range"])
    def _(f, s, m):
        _write_good(f, s, m, landmarks=False)
        (f / f"{s}.txt").write_text("\n".join(str(i) for i in range(10**6, 10**6 + 68)) + "\n")

    @case("negative_landmark_index", ["negative"])
    def _(f, s, m):
        _write_good(f, s, m, landmarks=False)
        (f / f"{s}.txt").write_text("\n".join(str(i - 5) for i in range(68)) + "\n")

    @case("pickled_npy_landmarks", [".npy"])
    def _(f, s, m):
        _write_good(f, s, m, landmarks=False)
        np.save(f / f"{s}.npy", np.array([{"a": 1}] * 68, dtype=object), allow_pickle=True)

    @case("binary_pts_landmarks", ["binary"])
    def _(f, s, m):
        _write_good(f, s, m, landmarks=False)
        (f / f"{s}.pts").write_bytes(b"version: 1\x00\x01\x02" * 50)

    @case("symlink_loop", ["link"])
    def _(f, s, m):
        os.symlink(f"{s}.obj", f / f"{s}.obj")

    @case("broken_symlink", ["broken"])
    def _(f, s, m):
        os.symlink(f / "nowhere" / "x.obj", f / f"{s}.obj")

    @case("folder_named_like_a_mesh", ["folder"])
    def _(f, s, m):
        (f / f"{s}.obj").mkdir()

    @case("character_device", ["device"])
    def _(f, s, m):
        os.symlink("/dev/zero", f / f"{s}.obj")

    @case("ply_claims_4e9_vertices", ["vertex"])
    def _(f, s, m):
        (f / f"{s}.ply").write_bytes(_ply_header(4_000_000_000, 1) + b"\x00" * 64)

    @case("truncated_binary_ply", ["truncated"])
    def _(f, s, m):
        v = m.vertices.astype("<f4")
        body = v.tobytes() + b"".join(struct.pack("<Biii", 3, *fc) for fc in m.faces[:10])
        (f / f"{s}.ply").write_bytes(_ply_header(len(v), len(m.faces)) + body)

    @case("off_bad_counts", ["OFF"])
    def _(f, s, m):
        (f / f"{s}.off").write_text("OFF\n3 1\n0 0 0\n")

    @case("glb_garbage", ["glTF"])
    def _(f, s, m):
        (f / f"{s}.glb").write_bytes(b"glTF\x02\x00\x00\x00" + b"\xff" * 200)

    @case("gltf_missing_texture_image", ["missing"])
    def _(f, s, m):
        import base64

        v = m.vertices.astype("<f4")
        idx = m.faces.astype("<u4")
        blob = v.tobytes() + idx.tobytes()
        doc = {"asset": {"version": "2.0"}, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
               "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0}]}],
               "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
               "textures": [{"source": 0}], "images": [{"uri": "gone.png"}],
               "buffers": [{"byteLength": len(blob),
                            "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
               "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": v.nbytes},
                               {"buffer": 0, "byteOffset": v.nbytes, "byteLength": idx.nbytes}],
               "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(v), "type": "VEC3",
                              "min": v.min(0).tolist(), "max": v.max(0).tolist()},
                             {"bufferView": 1, "componentType": 5125, "count": idx.size, "type": "SCALAR"}]}
        (f / f"{s}.gltf").write_text(json.dumps(doc))

    @case("only_texture_coordinates", ["no vertices"])
    def _(f, s, m):
        (f / f"{s}.obj").write_text("vt 0 0\nvt 1 0\nvt 0 1\n")

    @case("all_faces_degenerate", ["degenerate"])
    def _(f, s, m):
        (f / f"{s}.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 1 2\nf 2 2 3\n")

    return C


CASES = case_list()


def test_the_corpus_is_large_and_varied():
    kinds = {k for k, _, _ in CASES}
    assert len(CASES) >= 40 and len(kinds) >= 25 and len(kinds) == len(CASES)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, good_meshes):
    """Every bad case in its own folder (for unwrap) and all together beside good scans (for a build)."""
    root = tmp_path_factory.mktemp("corpus")
    single = {}
    for i, (kind, write, words) in enumerate(CASES):
        folder = root / "single" / kind
        folder.mkdir(parents=True)
        write(folder, kind, good_meshes[i % 3])
        single[kind] = next(p for p in folder.iterdir() if p.name.startswith(kind + ".") and
                            p.suffix in (".obj", ".ply", ".off", ".glb", ".gltf"))
    return root, single


@pytest.mark.parametrize("kind", [k for k, _, _ in CASES])
def test_unwrap_refuses_each_bad_scan_in_one_line(corpus, kind, tmp_path, capfd):
    _, single = corpus
    words = dict((k, w) for k, _, w in CASES)[kind]
    path = single[kind]
    out = tmp_path / "out"
    rc = main(["unwrap", str(path), "-o", str(out), "--size", "64", "-q"])
    err = capfd.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc != 0
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("ERROR") and path.name in lines[0], lines[0]
    for w in words:
        assert w.lower() in lines[0].lower(), (w, lines[0])
    # nothing written for it but the failure list; no temporary left behind
    assert sorted(p.name for p in out.iterdir()) == ["failed.json"]
    failed = json.loads((out / "failed.json").read_text())
    assert len(failed) == 1 and failed[0]["scan"] == str(path)


def test_unwrap_skips_sidecars_matched_by_a_glob(tmp_path, good_meshes, capfd):
    folder = tmp_path / "scans"
    folder.mkdir()
    _write_good(folder, "a", good_meshes[0])
    files = sorted(folder.iterdir())  # a.obj a.mtl a.png a.ljson, as `mmbuild unwrap scans/*` passes them
    assert len(files) == 4
    rc = main(["unwrap", *map(str, files), "-o", str(tmp_path / "out"), "--size", "64", "-q"])
    assert rc == 0 and not (tmp_path / "out" / "failed.json").exists()
    assert (tmp_path / "out" / "a.json").exists()


def test_a_build_skips_exactly_the_bad_scans(corpus, good_meshes, tmp_path, capfd):
    """Every bad case in one folder beside 3 landmarked scans and 1 without landmarks (built
    through functional maps), plus scans in metres and ×1000 (units)."""
    from mmbuild.build import BuildConfig, build
    from mmbuild.io.scans import discover_scans

    folder = tmp_path / "scans"
    folder.mkdir()
    for i in range(3):
        _write_good(folder, f"good_{i}", good_meshes[i])
    _write_good(folder, "good_unlandmarked", good_meshes[3], landmarks=False)
    for i, (kind, write, _) in enumerate(CASES):
        write(folder, f"bad_{kind}", good_meshes[i % 3])
    metres = good_meshes[1].replace(vertices=good_meshes[1].vertices / 1000, landmarks=good_meshes[1].landmarks / 1000)
    _write_good(folder, "bad_units_metres", metres)
    big = good_meshes[2].replace(vertices=good_meshes[2].vertices * 1000, landmarks=good_meshes[2].landmarks * 1000)
    _write_good(folder, "bad_units_x1000", big)
    res = build(discover_scans(folder), tmp_path / "out",
                BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "flow.rounds": 1, "align.passes": 1}))
    assert sorted(res.names) == ["good_0", "good_1", "good_2", "good_unlandmarked"]
    failed = json.loads((tmp_path / "out" / "failed.json").read_text())
    names = sorted(Path(f["scan"]).name.split(".")[0] for f in failed)
    assert names == sorted([f"bad_{k}" for k, _, _ in CASES] + ["bad_units_metres", "bad_units_x1000"])
    by = {Path(f["scan"]).name.split(".")[0]: f for f in failed}
    assert "looks like metres" in by["bad_units_metres"]["error"]
    assert "looks like" in by["bad_units_x1000"]["error"]
    for kind, _, words in CASES:
        err = by[f"bad_{kind}"]["error"]
        assert f"bad_{kind}" in err, err
        for w in words:
            assert w.lower() in err.lower(), (kind, w, err)
    assert (tmp_path / "out" / "model.h5").exists()
    assert not list((tmp_path / "out").rglob(".*.tmp*"))


def test_units_auto_rescales_a_scan_in_metres(tmp_path, good_meshes):
    from mmbuild.build import BuildConfig, build

    metres = good_meshes[1].replace(vertices=good_meshes[1].vertices / 1000,
                                    landmarks=good_meshes[1].landmarks / 1000, name="metres")
    cfg = BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "flow.enabled": False})
    scans = [good_meshes[0].replace(name="a"), metres, good_meshes[2].replace(name="c")]
    res = build(scans, tmp_path / "auto", cfg.replace({"input.units": "auto"}))
    ref = build([good_meshes[0].replace(name="a"), good_meshes[1].replace(name="metres"),
                 good_meshes[2].replace(name="c")], tmp_path / "mm", cfg)
    assert res.names == ["a", "metres", "c"] and not res.failed
    # the rescaled scan registers like the same scan in millimetres (to rounding of the /1000)
    np.testing.assert_allclose(res.shapes, ref.shapes, atol=1e-6)


def test_reversed_winding_is_detected_and_fixed(tmp_path, good_meshes, caplog):
    from mmbuild.io.checks import check_scan, signed_volume

    m = good_meshes[0]
    rev = m.replace(faces=m.faces[:, ::-1].copy(), faces_uv=m.faces_uv[:, ::-1].copy())
    assert signed_volume(rev.vertices, rev.faces) < 0 < signed_volume(m.vertices, m.faces)
    fixed, report = check_scan(rev)
    assert report.flipped and "wound clockwise" in caplog.text
    np.testing.assert_array_equal(fixed.faces, m.faces)
    np.testing.assert_array_equal(fixed.faces_uv, m.faces_uv)
    assert not check_scan(m)[1].flipped


def test_bad_configuration_is_refused_before_any_scan_is_read(tmp_path, capfd):
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "a.obj").write_text("garbage")
    for text, key in (('[uv]\nsize = "big"', "uv.size"), ('[flow]\npreset = "superfast"', "flow.preset"),
                      ("[flow]\nenabled = 3", "flow.enabled"), ("[uv]\ncolour = 1", "'colour' in [uv]"),
                      ("[sound]\nlevel = 1", "[sound]"), ('[flow]\nchannels = ["sound"]', "flow.channels"),
                      ("[template]\ncoverage = 1.5", "template.coverage"),
                      ("[model]\nn_components = 0", "model.n_components"),
                      ("[correspond]\nshape_weight = -1", "correspond.shape_weight"),
                      ("flow_rounds = 1", "'flow_rounds' is now 'flow.rounds'"),
                      ('[align]\nfeature_matches = true\n[correspond]\nmode = "register"',
                       "align.feature_matches: needs functional maps")):
        (tmp_path / "c.toml").write_text(text + "\n")
        rc = main(["build", str(scans), "-o", str(tmp_path / "out"), "--config", str(tmp_path / "c.toml"), "-q"])
        err = capfd.readouterr().err
        assert rc == 2 and "Traceback" not in err and key in err, (text, err)
        assert not (tmp_path / "out").exists()  # refused before anything was written


def test_output_that_is_a_file_and_bad_numbers_are_one_line_errors(tmp_path, capfd):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["synth", "-o", str(f), "-n", "1", "--vertices", "2000", "-q"]) == 2
    err = capfd.readouterr().err
    assert "not a folder" in err and "Traceback" not in err
    with pytest.raises(SystemExit) as e:
        main(["synth", "-o", str(tmp_path / "s"), "--vertices", "10"])
    assert e.value.code == 2 and "--vertices" in capfd.readouterr().err


def test_correspond_command_skips_a_bad_scan(tmp_path, good_meshes, capfd):
    folder = tmp_path / "scans"
    folder.mkdir()
    _write_good(folder, "ref", good_meshes[0])
    _write_good(folder, "other", good_meshes[1], landmarks=False)
    (folder / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    (folder / "unreadable.obj").mkdir()
    rc = main(["correspond", str(folder), "-o", str(tmp_path / "out"), "-q"])
    err = capfd.readouterr().err
    assert rc == 0 and "Traceback" not in err
    assert (tmp_path / "out" / "other.ljson").exists()
    failed = json.loads((tmp_path / "out" / "failed.json").read_text())
    assert sorted(Path(f["scan"]).name for f in failed) == ["broken.obj", "unreadable.obj"]
