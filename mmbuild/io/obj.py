"""Wavefront OBJ (+ MTL + ``map_Kd`` texture): reader and writer.
"""

from __future__ import annotations

import logging
import re
import warnings
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io._raw import _fan_corners, _Raw
from mmbuild.io.files import _decode_text, _inside, _write_bytes_atomic
from mmbuild.io.images import load_image, write_image
from mmbuild.io.landmarks import save_landmarks
from mmbuild.mesh import TexturedMesh, check_mesh

log = logging.getLogger(__name__)


def _obj_lines(data: bytes, keyword: str) -> list[bytes]:
    """Contents of the ``keyword`` lines of normalised OBJ bytes (comments stripped)."""
    lines = re.findall(rb"\n" + keyword.encode() + rb"[ \t]+([^\n]*)", data)
    if b"#" in b"".join(lines):
        lines = [s.split(b"#", 1)[0] for s in lines]
    return lines


def _obj_line_no(data: bytes, keyword: str, content: bytes) -> int:
    """1-based line number of the first ``keyword content`` line (``data`` starts with \\n)."""
    m = re.search(rb"\n" + keyword.encode() + rb"[ \t]+" + re.escape(content), data)
    return 0 if m is None else data.count(b"\n", 0, m.start() + 1)


def _token_counts(arr: np.ndarray) -> np.ndarray:
    """Whitespace-separated tokens per line of a ``\\n``-joined block (as uint8)."""
    sep = arr <= 32
    start = ~sep
    start[1:] &= sep[:-1]
    bounds = np.concatenate([[0], np.flatnonzero(arr == 10), [arr.size]])
    return np.diff(np.searchsorted(np.flatnonzero(start), bounds))


def _obj_floats(lines: list[bytes], data: bytes, path, keyword: str, ncols: int):
    """Parse ``keyword`` lines into an (N, k) float64 array, k >= ncols the fewest numbers
    on any line (extra numbers on some lines are dropped)."""
    block = b"\n".join(lines)
    counts = _token_counts(np.frombuffer(block, np.uint8))
    if counts.size and counts.min() < ncols:
        bad = lines[int(np.argmax(counts < ncols))]
        raise InputError(path, f"line {_obj_line_no(data, keyword, bad)}: "
                               f"'{keyword} {bad.decode(errors='replace').strip()}' needs at "
                               f"least {ncols} numbers")
    k = int(counts.min()) if counts.size else ncols
    if (counts == k).all():
        flat = _parse_floats(block)
        if flat is not None and flat.size == counts.size * k:
            return flat.reshape(-1, k)
    tokens = block.split() if (counts == k).all() else [x for s in lines for x in s.split()[:k]]
    try:
        flat = np.array(list(map(float, tokens)), dtype=np.float64)
    except ValueError:
        for s in lines:
            try:
                [float(x) for x in s.split()]
            except ValueError:
                raise InputError(path, f"line {_obj_line_no(data, keyword, s)}: cannot parse "
                                       f"'{keyword} {s.decode(errors='replace').strip()}' as "
                                       "numbers") from None
        raise
    return flat.reshape(-1, k)


_FACE_CHARS = np.zeros(256, dtype=bool)
_FACE_CHARS[list(b" \t\n0123456789-/")] = True


def _parse_floats(block: bytes) -> np.ndarray | None:
    """Whitespace-separated floats (numpy's C parser, correctly rounded as ``float()``, ~5x
    faster), or None if any token is not one (the caller then parses token by token)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            if hasattr(np, "fromstring"):
                return np.fromstring(block, dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            pass
    return None


def _parse_ints(block: bytes) -> np.ndarray | None:
    """Whitespace-separated integers, or None if any token is not one."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            if hasattr(np, "fromstring"):  # C parser, ~10x faster than int() per token
                return np.fromstring(block, dtype=np.int64, sep=" ")
            return np.array(list(map(int, block.split())), dtype=np.int64)
        except (ValueError, OverflowError, DeprecationWarning):
            return None


def _obj_corners_fast(block: bytes):
    """Vectorised face-corner parser for files whose corners all look alike.

    Returns corners per face and, per corner, the raw ``v`` and ``vt`` index (0 = absent),
    or None when the corners are mixed or odd (the careful slow path then decides).
    """
    arr = np.frombuffer(block, np.uint8)
    if arr.size == 0 or not _FACE_CHARS[arr].all():
        return None
    sep = arr <= 32
    minus = np.flatnonzero(arr == 45)
    if minus.size:  # '-' only as the sign of a number
        nxt = arr[np.minimum(minus + 1, arr.size - 1)]
        prv = arr[np.maximum(minus - 1, 0)]
        if not ((minus + 1 < arr.size) & (nxt >= 48) & (nxt <= 57)
                & ((minus == 0) | (prv <= 32) | (prv == 47))).all():
            return None
    start = ~sep
    start[1:] &= sep[:-1]
    tok = np.flatnonzero(start)
    bounds = np.concatenate([[0], np.flatnonzero(arr == 10), [arr.size]])
    counts = np.diff(np.searchsorted(tok, bounds))
    slashes = np.flatnonzero(arr == 47)
    per_tok = np.bincount(np.searchsorted(tok, slashes, side="right") - 1, minlength=tok.size)
    k = int(per_tok[0])
    if k > 2 or (per_tok != k).any():
        return None
    doubles = block.count(b"//")
    if doubles not in (0, tok.size) or (doubles and k != 2):
        return None
    ncol = 1 if k == 0 else 2 if (k == 1 or doubles) else 3
    ints = _parse_ints(block.replace(b"//", b" ").replace(b"/", b" "))
    if ints is None or ints.size != tok.size * ncol:
        return None
    ints = ints.reshape(tok.size, ncol)
    ti = ints[:, 1] if ncol >= 2 and not doubles else np.zeros(tok.size, np.int64)
    return counts, ints[:, 0].copy(), ti.copy()


def _obj_corners(lines: list[bytes], data: bytes, path):
    """Parse face lines: corner counts, v and vt indices (raw, 1-based / negative, 0 = absent)."""
    block = b"\n".join(lines)
    fast = _obj_corners_fast(block)
    if fast is not None:
        counts = fast[0]
    else:
        counts = _token_counts(np.frombuffer(block, np.uint8))
    if counts.size and counts.min() < 3:
        bad = lines[int(np.argmax(counts < 3))]
        raise InputError(path, f"line {_obj_line_no(data, 'f', bad)}: face "
                               f"'f {bad.decode(errors='replace').strip()}' has fewer than "
                               "3 corners")
    if fast is not None:
        return fast
    # odd corners: the slow, careful way (and the error messages)
    vi = np.empty(int(counts.sum()), dtype=np.int64)
    ti = np.zeros(int(counts.sum()), dtype=np.int64)
    k = 0
    for s in lines:
        for c in s.split():
            parts = c.split(b"/")
            try:
                if len(parts) > 3 or not parts[0]:
                    raise ValueError
                vi[k] = int(parts[0])
                if len(parts) > 1 and parts[1]:
                    ti[k] = int(parts[1])
                if len(parts) > 2 and parts[2]:
                    int(parts[2])
            except (ValueError, OverflowError):
                raise InputError(path, f"line {_obj_line_no(data, 'f', s)}: cannot parse face "
                                       f"corner '{c.decode(errors='replace')}' in "
                                       f"'f {s.decode(errors='replace').strip()}'") from None
            k += 1
    return counts, vi, ti


def _resolve_obj_indices(idx, n_defined_before, path, what):
    """1-based or negative (relative) OBJ indices to 0-based; index 0 is an error."""
    if (idx == 0).any():
        raise InputError(path, f"a face uses {what} index 0; OBJ indices start at 1")
    return np.where(idx > 0, idx - 1, n_defined_before + idx)


def _decode_name(b: bytes) -> str:
    try:
        return b.decode("utf-8").strip()
    except UnicodeDecodeError:
        return b.decode("latin-1").strip()


def _parse_mtl(mtl: Path) -> dict[str, str]:
    """Material name -> raw ``map_Kd`` file name (materials without one are left out)."""
    text = _decode_text(mtl.read_bytes(), mtl, "MTL")
    out: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        key, _, rest = s.partition(" ")
        rest = rest.strip()
        if key == "newmtl":
            current = rest
        elif key.lower() == "map_kd" and current is not None:
            out[current] = _map_filename(rest)
    return out


_MAP_OPTION_ARGS = {"-blendu": 1, "-blendv": 1, "-cc": 1, "-clamp": 1, "-texres": 1,
                    "-bm": 1, "-boost": 1, "-imfchan": 1, "-type": 1, "-mm": 2,
                    "-o": 3, "-s": 3, "-t": 3}


def _map_filename(rest: str) -> str:
    """File name of an MTL map statement, skipping options like ``-s 1 1 1``."""
    toks = rest.split()
    i = 0
    while i < len(toks) and toks[i] in _MAP_OPTION_ARGS:
        n = _MAP_OPTION_ARGS[toks[i]]
        i += 1
        if n == 3:  # -o/-s/-t take 1 to 3 numbers
            j = 0
            while j < 3 and i < len(toks) - 1 and re.fullmatch(r"[-+]?[\d.eE+-]+", toks[i]):
                i += 1
                j += 1
        else:
            i += n
    return " ".join(toks[i:]).replace("\\", "/")


def _obj_texture(path: Path, data: bytes, allow_outside: bool = False) -> np.ndarray | None:
    """The single texture image the OBJ's used materials refer to (None if none)."""
    libs = [_decode_name(b) for b in _obj_lines(data, "mtllib")]
    if not libs:
        return None
    materials: dict[str, tuple[str, Path]] = {}
    for lib in libs:
        whole = path.parent / lib.replace("\\", "/")
        # 'mtllib a.mtl b.mtl' lists several files; a single name may contain spaces
        names = [lib] if whole.is_file() or " " not in lib else lib.split()
        for name in names:
            mtl = path.parent / name.replace("\\", "/")
            _inside(path, mtl, "material library", allow_outside)
            if not mtl.is_file():
                raise InputError(path, f"material library '{name}' (mtllib) not found at {mtl}; "
                                       "pass texture= to load the mesh without it")
            for mat, tex in _parse_mtl(mtl).items():
                materials.setdefault(mat, (tex, mtl))
    used = {_decode_name(b) for b in _obj_lines(data, "usemtl")} or set(materials)
    textures = {materials[m] for m in used if m in materials}
    if not textures:
        return None
    if len({t[0] for t in textures}) > 1:
        names = sorted({t[0] for t in textures})
        raise InputError(path, f"its materials use {len(names)} texture images "
                               f"({', '.join(names)}); mmbuild needs one texture atlas per scan: "
                               "pass texture= to pick one")
    name, mtl = textures.pop()
    image = _inside(path, mtl.parent / name, "texture", allow_outside)
    if image.is_dir():
        raise InputError(path, f"texture '{name}' referenced by map_Kd in {mtl.name} is a folder, not an image")
    if not image.is_file():
        raise InputError(path, f"texture '{name}' referenced by map_Kd in {mtl.name} is missing "
                               f"(looked for {image})")
    return load_image(image)


def _read_obj(path: Path, *, want_texture: bool, allow_outside: bool = False) -> _Raw:
    data = path.read_bytes()
    if b"\x00" in data:
        raise InputError(path, "contains binary data; it is not a text OBJ file (corrupt?)")
    data = b"\n" + data  # every line now starts after a newline: fast literal-prefix searches
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if re.search(rb"\n[ \t]+\S", data):
        data = re.sub(rb"\n[ \t]+", b"\n", data)
    v_lines = _obj_lines(data, "v")
    if not v_lines:
        raise InputError(path, "contains no vertices ('v' lines): empty, or not an OBJ file")
    vt_lines = _obj_lines(data, "vt")
    f_lines = _obj_lines(data, "f")
    v = _obj_floats(v_lines, data, path, "v", 3)
    colors = None
    if v.shape[1] >= 6:  # 'v x y z r g b' (MeshLab / ZBrush extension)
        colors = v[:, 3:6]
        colors = (colors / 255.0 if colors.max() > 1.0 else colors).astype(np.float32)
    vertices = np.ascontiguousarray(v[:, :3])
    uv_all = _obj_floats(vt_lines, data, path, "vt", 2)[:, :2] if vt_lines else None
    if not f_lines:
        return _Raw(vertices=vertices, faces=np.zeros((0, 3), np.int64), vertex_colors=colors)
    counts, vi, ti = _obj_corners(f_lines, data, path)
    if (vi < 0).any() or (ti < 0).any():  # relative indices: count v/vt lines before each face
        def starts(kw):
            return np.array([m.start() for m in re.finditer(rb"\n" + kw + rb"[ \t]", data)],
                            dtype=np.int64)
        f_starts = starts(b"f")
        per_corner = np.repeat(np.arange(counts.size), counts)
        nv = np.searchsorted(starts(b"v"), f_starts)[per_corner]
        nt = np.searchsorted(starts(b"vt"), f_starts)[per_corner]
    else:
        nv = nt = 0
    vi = _resolve_obj_indices(vi, nv, path, "vertex")
    tri = _fan_corners(counts)
    faces = vi[tri]
    uv = faces_uv = None
    has_t = ti != 0
    if has_t.any():
        if not has_t.all():
            log.warning("%s: %d of %d face corners have no texture coordinate; ignoring UVs",
                        path, int((~has_t).sum()), has_t.size)
        elif uv_all is None:
            raise InputError(path, "faces refer to texture coordinates but the file has no 'vt' "
                                   "lines")
        else:
            ti = _resolve_obj_indices(ti, nt, path, "texture coordinate")
            if ti.max() >= uv_all.shape[0] or ti.min() < 0:
                bad = int(ti.max() if ti.max() >= uv_all.shape[0] else ti.min())
                raise InputError(path, f"a face refers to texture coordinate {bad + 1} but the "
                                       f"file has {uv_all.shape[0]} 'vt' lines")
            uv, faces_uv = np.ascontiguousarray(uv_all), ti[tri]
    texture = _obj_texture(path, data, allow_outside) if want_texture else None
    return _Raw(vertices=vertices, faces=faces, uv=uv, faces_uv=faces_uv, texture=texture,
                vertex_colors=colors)





def _float_lines(prefix: str, a: np.ndarray) -> list[str]:
    """``prefix x y ...`` lines with shortest round-trip float text."""
    toks = list(map(repr, np.asarray(a, dtype=np.float64).ravel().tolist()))
    k = a.shape[1]
    return [prefix + " " + " ".join(toks[i: i + k]) for i in range(0, len(toks), k)]


def save_mesh_obj(path, mesh: TexturedMesh, *, landmarks: bool = True) -> Path:
    """Write a :class:`TexturedMesh` as OBJ (+ MTL + PNG texture), atomically per file.

    Files written next to ``path`` (stem ``s``): ``s.obj``; if the mesh has a
    texture, ``s.mtl`` (one material, ``map_Kd s.png``) and ``s.png`` (8-bit);
    if it has landmarks and ``landmarks`` is true, ``s.ljson`` (the sidecar
    :func:`load_mesh` picks up). Vertex colours go on the ``v`` lines
    (``v x y z r g b``). Coordinates are written with shortest round-trip
    precision, so :func:`load_mesh` returns them bit-exact. The OBJ is written
    last, so it never refers to files that are not there yet.

    Parameters
    ----------
    path : path-like
        Must end in ``.obj``.
    mesh : TexturedMesh
    landmarks : bool
        Write the ``.ljson`` sidecar when the mesh has landmarks.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    if path.suffix.lower() != ".obj":
        raise ValueError(f"path must end in .obj, got {path}")
    mesh = check_mesh(mesh)
    stem = path.stem
    lines = ["# written by mmbuild", f"# {mesh.n_vertices} vertices, {mesh.n_faces} faces"]
    if mesh.texture is not None:
        tex_name, mtl_name = f"{stem}.png", f"{stem}.mtl"
        write_image(path.with_name(tex_name), mesh.texture)
        mtl = (f"# written by mmbuild\nnewmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
               f"illum 1\nmap_Kd {tex_name}\n")
        _write_bytes_atomic(path.with_name(mtl_name), mtl.encode("utf-8"))
        lines += [f"mtllib {mtl_name}", "usemtl material_0"]
    if mesh.landmarks is not None and landmarks:
        save_landmarks(path.with_name(f"{stem}.ljson"), mesh.landmarks)
    if mesh.vertex_colors is not None:
        lines += _float_lines("v", np.concatenate([mesh.vertices,
                                                   mesh.vertex_colors.astype(np.float64)], axis=1))
    else:
        lines += _float_lines("v", mesh.vertices)
    f1 = mesh.faces + 1
    if mesh.uv is not None:
        lines += _float_lines("vt", mesh.uv)
        t1 = mesh.faces_uv + 1
        lines += [f"f {a}/{d} {b}/{e} {c}/{g}"
                  for (a, b, c), (d, e, g) in zip(f1.tolist(), t1.tolist())]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in f1.tolist()]
    return _write_bytes_atomic(path, ("\n".join(lines) + "\n").encode("utf-8"))
