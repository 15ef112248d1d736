"""Stanford PLY (ASCII and binary): reader and writer.
"""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io._raw import _dedupe_rows, _fan_corners, _merged, _Raw
from mmbuild.io.files import _inside, _write_bytes_atomic
from mmbuild.io.images import load_image

log = logging.getLogger(__name__)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


@dataclass
class _PlyProp:
    name: str
    dtype: str          # item type code, e.g. 'f4'
    count: str | None   # list length type code, None for a scalar property


@dataclass
class _PlyElement:
    name: str
    length: int
    props: list


def _ply_header(data: bytes, path):
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise InputError(path, "is not a PLY file (it does not start with a 'ply' line)")
    m = re.search(rb"end_header[ \t]*\r?\n", data)
    if m is None:
        raise InputError(path, "PLY header has no 'end_header' line (truncated or corrupt)")
    header = data[:m.start()].decode("ascii", errors="replace")
    fmt, texture_file = None, None
    elements: list[_PlyElement] = []
    for line in header.splitlines()[1:]:
        t = line.split()
        if not t:
            continue
        if t[0] == "format":
            if len(t) < 2 or t[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(path, f"unknown PLY format line '{line.strip()}'")
            fmt = t[1]
        elif t[0] in ("comment", "obj_info"):
            mt = re.match(r"\s*(?:comment|obj_info)\s+texturefile\s+(.+?)\s*$", line, re.I)
            if mt:
                texture_file = mt.group(1)
        elif t[0] == "element":
            if len(t) != 3 or not (t[2].isascii() and t[2].isdigit()):
                raise InputError(path, f"bad PLY element line '{line.strip()}'")
            if int(t[2]) > len(data):  # every element takes at least one byte
                raise InputError(path, f"PLY header declares {int(t[2])} {t[1]} elements but the file has "
                                       f"only {len(data)} bytes (truncated or corrupt)")
            elements.append(_PlyElement(t[1], int(t[2]), []))
        elif t[0] == "property":
            if not elements:
                raise InputError(path, "PLY property declared before any element")
            if len(t) == 5 and t[1] == "list" and t[2] in _PLY_TYPES and t[3] in _PLY_TYPES:
                if _PLY_TYPES[t[2]][0] not in "iu":
                    raise InputError(path, f"PLY list count type must be an integer type: '{line.strip()}'")
                elements[-1].props.append(_PlyProp(t[4], _PLY_TYPES[t[3]], _PLY_TYPES[t[2]]))
            elif len(t) == 3 and t[1] in _PLY_TYPES:
                elements[-1].props.append(_PlyProp(t[2], _PLY_TYPES[t[1]], None))
            else:
                raise InputError(path, f"bad PLY property line '{line.strip()}'")
            if [q.name for q in elements[-1].props].count(elements[-1].props[-1].name) > 1:
                raise InputError(path, f"PLY element '{elements[-1].name}' declares property "
                                       f"'{elements[-1].props[-1].name}' twice")
    if fmt is None:
        raise InputError(path, "PLY header has no 'format' line")
    return fmt, elements, texture_file, m.end()


def _ply_ascii_element(el: _PlyElement, lines: list[str], path) -> dict:
    """Columns of one ASCII element: scalar -> (N,), list -> (N, k) or (flat, counts)."""
    if not lines:
        return {p.name: np.zeros(0) for p in el.props}
    toks = [s.split() for s in lines]
    counts = np.fromiter(map(len, toks), dtype=np.int64, count=len(toks))
    try:
        if (counts == counts[0]).all():
            table = np.array(list(map(float, (x for t in toks for x in t)))).reshape(len(toks), -1)
            out, col = {}, 0
            for p in el.props:
                if p.count is None:
                    out[p.name] = table[:, col]
                    col += 1
                else:
                    n = table[:, col]
                    k = int(n[0])
                    if (n != k).any():
                        break
                    out[p.name] = table[:, col + 1: col + 1 + k]
                    col += 1 + k
            else:
                if col == table.shape[1]:
                    return out
        # ragged rows: walk each line
        cols = {p.name: [] for p in el.props}
        lens = {p.name: [] for p in el.props}
        for s, t in zip(lines, toks):
            i = 0
            for p in el.props:
                if p.count is None:
                    cols[p.name].append(float(t[i]))
                    i += 1
                else:
                    k = int(t[i])
                    cols[p.name].extend(map(float, t[i + 1: i + 1 + k]))
                    lens[p.name].append(k)
                    i += 1 + k
            if i != len(t):
                raise IndexError
    except (ValueError, IndexError):
        raise InputError(path, f"cannot parse the ASCII '{el.name}' element (corrupt data or "
                               "a header that does not match it)") from None
    return {p.name: (np.array(cols[p.name]) if p.count is None
                     else (np.array(cols[p.name]), np.array(lens[p.name], dtype=np.int64)))
            for p in el.props}


def _ply_binary_element(el: _PlyElement, data: bytes, offset: int, endian: str, path):
    """Columns of one binary element and the offset after it."""
    def truncated(need):
        return InputError(path, f"binary PLY is truncated: element '{el.name}' needs {need} "
                                f"bytes from offset {offset}, the file has {len(data) - offset}")
    if el.length == 0:
        return {p.name: np.zeros(0) for p in el.props}, offset
    # fast path: every list as long as in the first record
    fields, pos, uniform = [], offset, True
    for p in el.props:
        if p.count is None:
            fields.append((p.name, endian + p.dtype))
            pos += np.dtype(p.dtype).itemsize
        else:
            cdt = np.dtype(endian + p.count)
            if pos + cdt.itemsize > len(data):
                raise truncated(pos + cdt.itemsize - offset)
            k = int(np.frombuffer(data, cdt, 1, pos)[0])
            fields += [(p.name + "\0n", cdt), (p.name, endian + p.dtype, (k,))]
            pos += cdt.itemsize + k * np.dtype(p.dtype).itemsize
    dt = np.dtype(fields)
    need = el.length * dt.itemsize
    if offset + need <= len(data):
        rec = np.frombuffer(data, dt, el.length, offset)
        for p in el.props:
            if p.count is not None:
                n = rec[p.name + "\0n"]
                if (n != n[0]).any():
                    uniform = False
        if uniform:
            out = {p.name: np.asarray(rec[p.name]) for p in el.props}
            return out, offset + need
    elif not any(p.count for p in el.props):
        raise truncated(need)
    # ragged lists: walk the records
    cols = {p.name: [] for p in el.props}
    lens = {p.name: [] for p in el.props}
    codes = {p.name: (struct.Struct(endian + np.dtype(p.dtype).char),
                      None if p.count is None else struct.Struct(endian + np.dtype(p.count).char))
             for p in el.props}
    pos = offset
    try:
        for _ in range(el.length):
            for p in el.props:
                item, cnt = codes[p.name]
                if cnt is None:
                    cols[p.name].append(item.unpack_from(data, pos)[0])
                    pos += item.size
                else:
                    k = cnt.unpack_from(data, pos)[0]
                    pos += cnt.size
                    vals = struct.unpack_from(f"{endian}{k}{item.format[-1]}", data, pos)
                    cols[p.name].extend(vals)
                    lens[p.name].append(k)
                    pos += k * item.size
    except struct.error:
        raise InputError(path, f"binary PLY is truncated: element '{el.name}' ends past the end "
                               f"of the file ({len(data)} bytes)") from None
    out = {p.name: (np.array(cols[p.name]) if p.count is None
                    else (np.array(cols[p.name]), np.array(lens[p.name], dtype=np.int64)))
           for p in el.props}
    return out, pos


def _as_flat_lists(col):
    """A list property as (flat values, counts)."""
    if isinstance(col, tuple):
        return col
    col = np.asarray(col)
    return col.reshape(-1), np.full(col.shape[0], col.shape[1], dtype=np.int64)


def _color_scale(dtype) -> float:
    dtype = np.dtype(dtype)
    return float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0


def _read_ply(path: Path, *, want_texture: bool, allow_outside: bool = False) -> _Raw:
    data = path.read_bytes()
    fmt, elements, texture_file, body = _ply_header(data, path)
    values = {}
    if fmt == "ascii":
        text = data[body:].decode("ascii", errors="replace")
        lines = [s for s in (ln.strip() for ln in text.splitlines()) if s and not
                 s.startswith("comment")]
        pos = 0
        for el in elements:
            chunk = lines[pos: pos + el.length]
            if len(chunk) < el.length:
                raise InputError(path, f"ASCII PLY is truncated: element '{el.name}' declares "
                                       f"{el.length} lines, {len(chunk)} found")
            values[el.name] = _ply_ascii_element(el, chunk, path)
            pos += el.length
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        pos = body
        for el in elements:
            values[el.name], pos = _ply_binary_element(el, data, pos, endian, path)
            if el.name in ("vertex", "face") and all(k in values for k in ("vertex", "face")):
                break  # later elements (edges, materials) are not needed
    vert = values.get("vertex")
    if vert is None or not all(k in vert for k in "xyz"):
        raise InputError(path, "has no 'vertex' element with x, y, z properties")
    if isinstance(vert["x"], tuple):
        raise InputError(path, "vertex x, y, z must be scalar properties")
    vtypes = {p.name: p.dtype for el in elements if el.name == "vertex" for p in el.props}
    vertices = np.stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"], axis=1)
    colors = None
    for names in (("red", "green", "blue"), ("r", "g", "b"),
                  ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(k in vert for k in names):
            colors = np.stack([np.asarray(vert[k], np.float64) / _color_scale(vtypes[k])
                               for k in names], axis=1).astype(np.float32)
            break
    vertex_uv = None
    for names in (("texture_u", "texture_v"), ("texture_s", "texture_t"), ("s", "t"), ("u", "v")):
        if all(k in vert for k in names):
            vertex_uv = np.stack([np.asarray(vert[k], np.float64) for k in names], axis=1)
            break
    face = values.get("face", {})
    key = next((k for k in ("vertex_indices", "vertex_index") if k in face), None)
    if key is None:
        faces, corner_uv = np.zeros((0, 3), np.int64), None
    else:
        flat, counts = _as_flat_lists(face[key])
        if counts.size and counts.min() < 3:
            raise InputError(path, f"face {int(np.argmax(counts < 3))} has fewer than 3 corners")
        tri = _fan_corners(counts)
        faces = flat.astype(np.int64)[tri]
        corner_uv = None
        if "texcoord" in face:
            tflat, tcounts = _as_flat_lists(face["texcoord"])
            if np.array_equal(tcounts, 2 * counts):
                corner_uv = tflat.reshape(-1, 2)[tri].reshape(-1, 2)
            else:
                log.warning("%s: face texcoord lists do not match the corner counts; ignoring UVs",
                            path)
    texture = None
    if want_texture and texture_file:
        image = _inside(path, path.parent / texture_file.replace("\\", "/"), "texture", allow_outside)
        if not image.is_file():
            raise InputError(path, f"texture '{texture_file}' named by the TextureFile comment is "
                                   f"missing (looked for {image})")
        texture = load_image(image)
    if corner_uv is not None:
        uv, inv, _ = _dedupe_rows(corner_uv)
        return _Raw(vertices=vertices, faces=faces, uv=uv, faces_uv=inv.reshape(-1, 3),
                    texture=texture, vertex_colors=colors)
    if vertex_uv is not None:
        return replace(_merged(path, vertices, faces, vertex_uv, colors), texture=texture)
    return _Raw(vertices=vertices, faces=faces, texture=texture, vertex_colors=colors)




def save_mesh_ply(path, vertices, faces, *, colors=None) -> Path:
    """Write a triangle mesh as binary little-endian PLY, atomically.

    Parameters
    ----------
    path : path-like
    vertices : (n, 3) float
        Stored as ``double`` so they read back bit-exact.
    faces : (m, 3) int
        Stored as ``int`` (int32) lists.
    colors : (n, 3) float in [0, 1] or uint8, optional
        Stored as ``uchar red, green, blue`` (``round(c * 255)``).

    Returns
    -------
    Path
        ``path``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer with shape (m, 3), got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"faces index vertices {int(f.min())}..{int(f.max())} but there are "
                         f"{v.shape[0]} vertices")
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != v.shape:
            raise ValueError(f"colors must have shape {v.shape}, got {c.shape}")
        if c.dtype != np.uint8:
            c = np.asarray(c, dtype=np.float64)
            if not np.isfinite(c).all():
                raise ValueError("colors contain NaN/inf")
            c = np.rint(np.clip(c, 0.0, 1.0) * 255).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vrec = np.empty(v.shape[0], dtype=fields)
    vrec["x"], vrec["y"], vrec["z"] = v[:, 0], v[:, 1], v[:, 2]
    if colors is not None:
        vrec["red"], vrec["green"], vrec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    frec = np.empty(f.shape[0], dtype=[("n", "u1"), ("i", "<i4", (3,))])
    frec["n"] = 3
    frec["i"] = f
    header = ["ply", "format binary_little_endian 1.0", "comment written by mmbuild",
              f"element vertex {v.shape[0]}", "property double x", "property double y",
              "property double z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header += [f"element face {f.shape[0]}", "property list uchar int vertex_indices",
               "end_header"]
    blob = ("\n".join(header) + "\n").encode("ascii") + vrec.tobytes() + frec.tobytes()
    return _write_bytes_atomic(path, blob)
