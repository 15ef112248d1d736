"""Property-based fuzzing of the OBJ, PLY and landmark readers: any input gives a parsed
mesh (or landmark array) or an :class:`~mmbuild.errors.InputError`, never another exception.

Bounded: a fixed number of examples per reader, no deadline (CI machines are shared)."""

from __future__ import annotations

import json
import string
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mmbuild.errors import InputError
from mmbuild.io import load_landmarks, load_mesh
from mmbuild.mesh import TexturedMesh

FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

numbers = st.one_of(st.integers(-5, 12).map(str), st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.sampled_from(["nan", "-inf", "1e309", "0x10", "", "--1", "1,5", "e", "१"]))
index = st.one_of(st.integers(-6, 12).map(str), st.sampled_from(["", "a", "1.5", "99999999999999999999"]))
corner = st.one_of(index, st.builds(lambda a, b: f"{a}/{b}", index, index),
                   st.builds(lambda a, b, c: f"{a}/{b}/{c}", index, index, index),
                   st.builds(lambda a, c: f"{a}//{c}", index, index))
obj_line = st.one_of(
    st.builds(lambda xs: "v " + " ".join(xs), st.lists(numbers, min_size=0, max_size=7)),
    st.builds(lambda xs: "vt " + " ".join(xs), st.lists(numbers, min_size=0, max_size=4)),
    st.builds(lambda xs: "f " + " ".join(xs), st.lists(corner, min_size=0, max_size=6)),
    st.sampled_from(["", "# comment", "o x", "g", "s off", "usemtl m", "mtllib nothere.mtl", "vn 0 0 1",
                     "l 1 2", "\t v 1 2 3", "v 1 2 3 # c", "f 1 2 3 \\"]),
    st.text(string.printable, max_size=30),
)


def _check_mesh_result(fn):
    try:
        m = fn()
    except InputError:
        return
    assert isinstance(m, TexturedMesh)
    assert m.vertices.ndim == 2 and m.vertices.shape[1] == 3 and np.isfinite(m.vertices).all()
    assert m.faces.ndim == 2 and m.faces.shape[1] == 3 and m.faces.dtype == np.int64
    assert len(m.faces) and m.faces.min() >= 0 and m.faces.max() < len(m.vertices)


_DIR = tempfile.TemporaryDirectory(prefix="mmbuild-fuzz-")  # removed at exit


def _write(suffix: str, data: bytes) -> Path:
    """One file per example, overwritten by the next (sidecar-free: no landmark file beside it)."""
    p = Path(_DIR.name) / f"scan{suffix}"
    p.write_bytes(data)
    return p


@FUZZ
@given(lines=st.lists(obj_line, max_size=40), eol=st.sampled_from(["\n", "\r\n", "\r"]))
def test_obj_reader_never_raises_anything_but_input_errors(lines, eol):
    p = _write(".obj", eol.join(lines).encode("utf-8", "surrogatepass"))
    _check_mesh_result(lambda: load_mesh(p))


@FUZZ
@given(data=st.binary(max_size=400))
def test_obj_reader_on_raw_bytes(data):
    p = _write(".obj", data)
    _check_mesh_result(lambda: load_mesh(p))


ply_type = st.sampled_from(["float", "double", "uchar", "int", "int8", "uint16", "short", "bogus"])
ply_count = st.one_of(st.integers(-2, 20), st.just(4_000_000_000), st.just(2**70))


@st.composite
def ply_files(draw):
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian", "binary_middle"]))
    nv, nf = draw(ply_count), draw(ply_count)
    props = draw(st.lists(st.sampled_from(["x", "y", "z", "red", "s", "t", "nx"]), max_size=6))
    head = ["ply", f"format {fmt} 1.0", draw(st.sampled_from(["", "comment TextureFile nothere.png"])),
            f"element vertex {nv}"]
    head += [f"property {draw(ply_type)} {p}" for p in props]
    head += [f"element face {nf}", f"property list {draw(ply_type)} {draw(ply_type)} vertex_indices", "end_header"]
    header = "\n".join(h for h in head if h) + "\n"
    if fmt == "ascii":
        body = "\n".join(" ".join(draw(st.lists(numbers, max_size=6))) for _ in range(draw(st.integers(0, 12))))
        return header.encode() + body.encode()
    return header.encode() + draw(st.binary(max_size=300))


@FUZZ
@given(data=ply_files())
def test_ply_reader_never_raises_anything_but_input_errors(data):
    p = _write(".ply", data)
    _check_mesh_result(lambda: load_mesh(p))


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.floats(), st.integers(), st.text(max_size=5)),
                           lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                   st.dictionaries(st.sampled_from(
                                                       ["version", "landmarks", "points", "groups", "labels",
                                                        "mask", "label", "point"]), inner, max_size=4)),
                           max_leaves=30)
ljson_docs = st.one_of(
    json_values,
    st.builds(lambda pts, v: {"version": v, "landmarks": {"points": pts}},
              st.lists(st.lists(st.one_of(st.floats(), st.none(), st.text(max_size=2)), max_size=4), max_size=70),
              st.sampled_from([1, 2, 3, None, "2"])),
    st.builds(lambda groups: {"version": 3, "groups": groups}, st.dictionaries(st.text(max_size=3), json_values,
                                                                                max_size=3)),
)


def _check_landmarks_result(fn):
    try:
        a = fn()
    except InputError:
        return
    assert a.ndim == 2 and a.shape[1] == 3 and a.dtype == np.float64 and np.isfinite(a).all()


@FUZZ
@given(doc=ljson_docs)
def test_ljson_reader_never_raises_anything_but_input_errors(doc):
    p = _write(".ljson", json.dumps(doc).encode())
    _check_landmarks_result(lambda: load_landmarks(p, vertices=np.zeros((10, 3))))


@FUZZ
@given(rows=st.lists(st.lists(numbers, max_size=5), max_size=70), suffix=st.sampled_from([".txt", ".csv", ".pts"]),
       sep=st.sampled_from([" ", ",", ";", "\t"]), header=st.sampled_from(["", "x y z\n", "version: 1\n{\n"]),
       footer=st.sampled_from(["", "}\n"]))
def test_table_and_pts_readers_never_raise_anything_but_input_errors(rows, suffix, sep, header, footer):
    text = header + "\n".join(sep.join(r) for r in rows) + "\n" + footer
    p = _write(suffix, text.encode("utf-8", "surrogatepass"))
    _check_landmarks_result(lambda: load_landmarks(p, vertices=np.zeros((10, 3))))


@FUZZ
@given(data=st.binary(max_size=300), suffix=st.sampled_from([".ljson", ".pts", ".txt", ".npy"]))
def test_landmark_readers_on_raw_bytes(data, suffix):
    p = _write(suffix, data)
    _check_landmarks_result(lambda: load_landmarks(p, vertices=np.zeros((10, 3))))
