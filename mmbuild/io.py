"""Reading and writing scans, texture images and landmarks.

Every reader returns the house types (:class:`~mmbuild.mesh.TexturedMesh`,
``float32`` images, ``float64`` landmark arrays) and raises
:class:`~mmbuild.mesh.InputError` -- whose message starts with the offending file
-- for anything a user could have got wrong: a missing or unreadable file, an
unknown format, a texture the material refers to but that is not there, broken
geometry, a landmark file of the wrong size or dimension.

Meshes
    ``.obj`` (+ ``.mtl`` + the ``map_Kd`` texture), ``.ply`` (ASCII and binary),
    ``.glb`` / ``.gltf`` and ``.off``. Positions are never split at texture
    seams: ``vertices`` holds one row per surface point and ``faces_uv`` indexes
    ``uv`` per triangle corner. Formats that store one UV per vertex (glTF, PLY
    with per-vertex ``u, v``) split positions at seams on disk; those duplicates
    are merged on load (exactly equal positions only). Polygons are
    fan-triangulated. Texture coordinates have their origin at the bottom-left
    (``v`` up) whatever the format's own convention (``flip_v=True`` corrects a
    file that breaks its format's convention, such as ``LeePerrySmith.glb``).
Images
    Through OpenImageIO: any format it reads; 8- and 16-bit integer images are
    scaled to ``[0, 1]``; always ``(H, W, C) float32`` with row 0 at the top.
Landmarks
    menpo ``.ljson`` (versions 1-3), iBUG ``.pts`` (3D), plain ``.txt`` /
    ``.csv`` tables and ``.npy`` arrays, holding either ``x y z`` rows or one
    column of vertex indices; always returned in the file's order, except that
    menpo's older 68-point labelling is put in iBUG 68 order. See
    :func:`find_landmarks` for the sidecar naming convention that
    :func:`load_mesh` follows.

Every writer writes to a temporary name in the destination folder and renames
it into place, so a failed write never leaves a partial file behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import secrets
import struct
import sys
import tempfile
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from mmbuild.mesh import InputError, TexturedMesh, check_mesh

__all__ = [
    "MESH_SUFFIXES",
    "LANDMARK_SIDECAR_SUFFIXES",
    "load_mesh",
    "save_mesh_ply",
    "save_mesh_obj",
    "load_image",
    "write_image",
    "load_landmarks",
    "load_landmark_indices",
    "save_landmarks",
    "find_landmarks",
]

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off")

#: millimetres per unit
_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
"""File suffixes :func:`load_mesh` understands (case-insensitive)."""

LANDMARK_SIDECAR_SUFFIXES = (".ljson", ".pts", ".lm.txt", ".txt", ".csv", ".npy")
"""Sidecar suffixes :func:`find_landmarks` tries, in this order."""

_IMAGE_WRITE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg")


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------

def _existing_file(path) -> Path:
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        if p.is_symlink():
            raise InputError(p, "is a broken symbolic link (its target does not exist)") from None
        raise InputError(p, "file does not exist") from None
    except OSError as exc:  # ELOOP, EACCES, ENAMETOOLONG...
        raise InputError(p, f"cannot be opened ({exc.strerror or exc})") from None
    import stat

    if stat.S_ISDIR(st.st_mode):
        raise InputError(p, "is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a character device" if stat.S_ISCHR(st.st_mode) else "a block device" if stat.S_ISBLK(st.st_mode)
                else "a named pipe" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "not a regular file")
        raise InputError(p, f"is {kind}, not a regular file")
    if not os.access(p, os.R_OK):
        raise InputError(p, "cannot be read (permission denied)")
    return p


def _inside(path: Path, target: Path, what: str, allow: bool) -> Path:
    """Refuse a file a scan refers to (texture, material library) outside the scan's folder tree."""
    if allow:
        return target
    # lexically (``..`` and absolute paths), so a folder of symbolic links the user made still works
    base = os.path.normpath(os.path.abspath(path.parent))
    ok = os.path.normpath(os.path.abspath(target)).startswith(base + os.sep)
    if not ok:
        raise InputError(path, f"{what} '{target}' lies outside the scan's folder {path.parent}; refused "
                               "(allow_outside=True / --allow-outside-paths follows it)")
    return target


def _atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` then rename the temporary file to ``path``.

    The temporary file lives in the destination folder (so the rename is atomic) and
    keeps the destination's suffix (OpenImageIO picks its writer from it). It is
    removed if ``write`` raises.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise FileNotFoundError(f"{path}: cannot write, folder {folder} does not exist")
    tmp = folder / f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}"
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    return path


def _write_bytes_atomic(path, data: bytes) -> Path:
    def write(tmp):
        with open(tmp, "xb") as fh:
            fh.write(data)
    return _atomic_write(path, write)


def atomic_write(path, write) -> Path:
    """Write a file through ``write(tmp_path)`` under a temporary name, then rename it to
    ``path`` (no partial file is ever left at ``path``). Returns ``path``."""
    return _atomic_write(path, write)


def save_text(path, text: str) -> Path:
    """Write a text file atomically."""
    return _write_bytes_atomic(path, text.encode("utf-8"))


def save_json(path, obj) -> Path:
    """Write a JSON file atomically."""
    import json

    return save_text(path, json.dumps(obj, indent=2))


def save_npy(path, array) -> Path:
    """Write one array as ``.npy`` atomically (read it back with ``allow_pickle=False``)."""
    a = np.asarray(array)
    if a.dtype == object:
        raise ValueError(f"{path}: object arrays are not written (they would need pickle)")
    return _atomic_write(path, lambda tmp: np.save(tmp, a, allow_pickle=False))


def save_npz(path, arrays: dict) -> Path:
    """Write several arrays as ``.npz`` atomically."""
    return _atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def _decode_text(data: bytes, path, what: str) -> str:
    if b"\x00" in data:
        raise InputError(path, f"contains binary data; it is not a text {what} file (corrupt?)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _fan_corners(counts: np.ndarray) -> np.ndarray:
    """Corner indices of the fan triangulation of polygons given their corner counts.

    Parameters
    ----------
    counts : (P,) int64
        Number of corners of each polygon (all >= 3), polygons stored back to back.

    Returns
    -------
    (T, 3) int64
        Indices into the flat corner array, ``T = sum(counts - 2)``; polygon
        ``(c0, c1, ..., ck)`` becomes ``(c0, c1, c2), (c0, c2, c3), ...``.
    """
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = counts - 2
    if counts.size and (counts == 3).all():
        return starts[:, None] + np.arange(3)
    poly = np.repeat(np.arange(counts.size), ntri)
    first_tri = np.cumsum(ntri) - ntri
    i = np.arange(poly.size) - first_tri[poly] + 1
    s = starts[poly]
    return np.stack([s, s + i, s + i + 1], axis=1)


def _dedupe_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique rows in first-occurrence order.

    Returns the unique rows ``u``, each input row's index into them (``a == u[inverse]``)
    and the input row of each unique row's first occurrence (``u == a[first]``).
    ``-0.0`` and ``0.0`` count as equal.
    """
    key = np.ascontiguousarray(a + 0.0)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    first = first[order]
    return a[first], rank[inverse.ravel()], first


def _as_unit_float(array, what: str) -> np.ndarray:
    """Image-like array to float32, integer types scaled to [0, 1]."""
    a = np.asarray(array)
    if a.dtype == bool:
        raise ValueError(f"{what} must be numeric, got dtype bool")
    if np.issubdtype(a.dtype, np.integer):
        info = np.iinfo(a.dtype)
        if info.min < 0:
            raise ValueError(f"{what} of signed integer dtype {a.dtype} is ambiguous; "
                             "pass uint8, uint16 or float")
        return (a.astype(np.float64) / info.max).astype(np.float32)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------
# images
# --------------------------------------------------------------------------------------

def load_image(path, *, channels=None) -> np.ndarray:
    """Read an image through OpenImageIO.

    Parameters
    ----------
    path : path-like
        Any format OpenImageIO reads (PNG, JPEG, TIFF, EXR, ...). Only the first
        subimage and its full-resolution level are read.
    channels : sequence of str, optional
        Channel names to return, in this order (e.g. ``("X", "Y", "Z")`` for an
        EXR written with those names; EXR stores channels alphabetically, so this
        is how to get a custom order back). Default: all channels in file order.

    Returns
    -------
    (H, W, C) float32
        Row 0 at the top. 8/16-bit integer data scaled to ``[0, 1]``; float data
        as stored; alpha as stored (PNG colour is not premultiplied on read).

    Raises
    ------
    InputError
        The file is missing, not an image OpenImageIO can read, truncated, or
        lacks a requested channel.
    """
    path = _existing_file(path)
    with _stderr_to_log(path):
        return _load_image(path, channels)


@contextlib.contextmanager
def _stderr_to_log(path):
    """Route what C libraries (libpng, libjpeg) write to the process's stderr during a read
    into the debug log: the reader's own error message says what went wrong."""
    fd = 2  # what C libraries write to, whatever Python's sys.stderr is
    try:
        saved = os.dup(fd)
    except OSError:  # no stderr at all
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            if sys.stderr is not None:
                sys.stderr.flush()
            os.dup2(tmp.fileno(), fd)
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace").strip()
            if text:
                log.debug("%s: library messages while reading: %s", path, text)


def _load_image(path: Path, channels) -> np.ndarray:
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # keep alpha as stored: no premultiplication
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        err = oiio.geterror() or "unknown format"
        raise InputError(path, f"cannot be read as an image ({err.strip()})")
    try:
        spec = inp.spec()
        names = list(spec.channelnames)
        # 8/16-bit data is read natively and scaled here, so a value k comes back as the
        # correctly rounded float32(k / 255) (OpenImageIO's own conversion is off by an ulp)
        native = next((t for t in (oiio.UINT8, oiio.UINT16) if spec.format == t), None)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, native or oiio.FLOAT)
        if native is not None and pixels is not None:
            top = 255 if native == oiio.UINT8 else 65535
            # k -> float32(k / top), correctly rounded, by table lookup (one gather, no float64 copy)
            lut = (np.arange(top + 1, dtype=np.float64) / top).astype(np.float32)
            pixels = lut[np.asarray(pixels)]
        err = inp.geterror() if inp.has_error else ""
        if pixels is None or err:
            raise InputError(path, f"image data could not be decoded (truncated or corrupt?): "
                                   f"{(err or oiio.geterror() or 'read failed').strip()}")
        orientation = spec.get_int_attribute("Orientation", 1)
    finally:
        inp.close()
    if orientation != 1:
        log.warning("%s: EXIF orientation %d ignored; pixels are used as stored", path, orientation)
    img = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if channels is not None:
        missing = [c for c in channels if c not in names]
        if missing:
            raise InputError(path, f"has no channel(s) {missing}; it has {names}")
        img = img[:, :, [names.index(c) for c in channels]]
    return np.ascontiguousarray(img)


def _default_channel_names(c: int) -> tuple[str, ...]:
    return {1: ("Y",), 2: ("R", "G"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}[c]


def write_image(path, array, *, half: bool = False, bits: int = 8, channels=None,
                compression: str | None = None) -> Path:
    """Write an image through OpenImageIO, atomically.

    Parameters
    ----------
    path : path-like
        ``.exr`` (float32, or half with ``half=True``), ``.png`` (8- or 16-bit) or
        ``.jpg`` / ``.jpeg`` (8-bit, 1 or 3 channels).
    array : (H, W) or (H, W, C) array, C in 1..4
        Row 0 at the top. Float data is written to PNG/JPEG as
        ``round(clip(x, 0, 1) * (2**bits - 1))``; uint8/uint16 input is first
        scaled to ``[0, 1]`` by its type's maximum (so uint8 data written as 8-bit
        comes back bit-exact). A fourth channel is alpha; colour is written as
        given (not un-premultiplied).
    half : bool
        EXR only: store 16-bit half floats instead of float32.
    bits : {8, 16}
        PNG only: bit depth (JPEG is always 8).
    channels : sequence of str, optional
        Channel names, one per channel (default ``Y`` / ``RG`` / ``RGB`` / ``RGBA``).
        Meaningful for EXR; see :func:`load_image` for reading them back by name.
    compression : str, optional
        EXR compression (``"none"``, ``"zip"``, ``"piz"``, ``"dwaa"``, ...);
        default OpenImageIO's (zip).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _IMAGE_WRITE_SUFFIXES:
        raise InputError(path, f"unsupported image format '{suffix}' for writing "
                               f"(use one of {', '.join(_IMAGE_WRITE_SUFFIXES)})")
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or not 1 <= a.shape[2] <= 4 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"array must have shape (H, W) or (H, W, C) with C in 1..4, "
                         f"got {np.shape(array)}")
    h, w, c = a.shape
    names = tuple(channels) if channels is not None else _default_channel_names(c)
    if len(names) != c:
        raise ValueError(f"channels names {len(names)} channel(s) {names} but array has {c}")
    f = _as_unit_float(a, "array")
    if suffix == ".exr":
        if bits != 8:
            raise ValueError("bits applies to PNG only; use half=True for 16-bit EXR")
        data, fmt = np.ascontiguousarray(f, dtype=np.float32), (oiio.HALF if half else oiio.FLOAT)
    else:
        if half:
            raise ValueError(f"half=True needs an .exr path, got '{suffix}'")
        if bits not in (8, 16) or (bits == 16 and suffix != ".png"):
            raise ValueError(f"bits must be 8 (or 16 for PNG), got {bits} for '{suffix}'")
        if suffix != ".png" and c not in (1, 3):
            raise ValueError(f"JPEG stores 1 or 3 channels, got {c}")
        if not np.isfinite(f).all():
            raise ValueError("array contains NaN/inf, which an integer image cannot store")
        top = 255 if bits == 8 else 65535
        dtype = np.uint8 if bits == 8 else np.uint16
        data = np.rint(np.clip(f.astype(np.float64), 0.0, 1.0) * top).astype(dtype)
        fmt = oiio.UINT8 if bits == 8 else oiio.UINT16
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.channelnames = names
    spec.attribute("oiio:UnassociatedAlpha", 1)  # colour is not premultiplied by alpha
    if suffix == ".exr" and compression is not None:
        spec.attribute("compression", str(compression))
    if suffix == ".png":
        spec.attribute("png:compressionLevel", 1)  # ~3x faster than the default 6, ~10% larger

    def write(tmp):
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"{path}: OpenImageIO has no writer: {oiio.geterror()}")
        try:
            if not out.open(str(tmp), spec):
                raise OSError(f"{path}: cannot open for writing: {out.geterror()}")
            if not out.write_image(data):
                raise OSError(f"{path}: writing failed: {out.geterror()}")
        finally:
            out.close()

    return _atomic_write(path, write)


def _texture_argument(texture) -> np.ndarray:
    """A ``texture=`` argument (path or array) as (H, W, C) float32."""
    if isinstance(texture, (str, os.PathLike)):
        return load_image(texture)
    t = _as_unit_float(texture, "texture")
    if t.ndim == 2:
        t = t[:, :, None]
    if t.ndim != 3 or t.shape[2] not in (1, 2, 3, 4):
        raise InputError("texture", f"must have shape (H, W) or (H, W, C) with C in 1..4, "
                                    f"got {np.shape(texture)}")
    return t


# --------------------------------------------------------------------------------------
# meshes: common
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Raw:
    """What a format reader found, before validation."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    faces_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    file_vertices: np.ndarray | None = None  # vertices in file order (before merging)


def _merged(path, vertices, faces, uv, colors) -> _Raw:
    """Merge exactly duplicated positions; per-vertex UVs become per-corner ``faces_uv``."""
    merged, new_index, first = _dedupe_rows(vertices)
    if merged.shape[0] < vertices.shape[0]:
        log.debug("%s: merged %d duplicated positions", path, vertices.shape[0] - merged.shape[0])
    mcol = None if colors is None else colors[first]  # first occurrence wins
    return _Raw(vertices=merged, faces=new_index[faces], uv=uv,
                faces_uv=None if uv is None else faces.copy(), vertex_colors=mcol,
                file_vertices=vertices)


def load_mesh(path, *, texture=None, landmarks=None, flip_v: bool | None = None,
              merge_duplicates: bool = False, fallback_texture=None, allow_outside: bool = False,
              units: str | None = None) -> TexturedMesh:
    """Load a scan as a validated :class:`TexturedMesh`.

    Parameters
    ----------
    path : path-like
        ``.obj``, ``.ply``, ``.glb``, ``.gltf`` or ``.off`` (see the module
        docstring for what each reader keeps).
    texture : path-like or (H, W[, C]) array, optional
        Texture image to use instead of (or for want of) the one the file refers
        to; uint8/uint16 arrays are scaled to ``[0, 1]``. When given, the file's
        own texture is not read at all (so a missing one is no error).
    landmarks : None, False, path-like or (L, 3) array
        ``None`` (default): use the sidecar file found by :func:`find_landmarks`,
        if any. ``False``: none. A path: load it with :func:`load_landmarks`
        (vertex-index files resolve against the file's own vertex order). An
        array: used as is.
    flip_v : bool or None
        Mirror the texture coordinates vertically (``v -> 1 - v``) after reading.
        Every reader converts to the bottom-left origin its format specifies
        (glTF's is top-left) for the texture the file itself holds. ``None``
        (default): ``True`` for a glTF mesh textured by a separate image
        (``texture=`` or ``fallback_texture=``), whose UVs are then read the way
        three.js applies a separately loaded texture (OpenGL-style, as in
        ``LeePerrySmith.glb`` + ``Map-COL.jpg``), else ``False``.
    fallback_texture : path-like, optional
        A texture used only when the file refers to none of its own (a sidecar
        image next to the mesh).
    allow_outside : bool
        Follow material-library and texture paths that leave the mesh file's
        folder (``../../etc/passwd``); by default such a path is refused.
    units : {"mm", "cm", "m", "in"}, optional
        The file's units: vertices and landmarks are scaled to millimetres.
    merge_duplicates : bool
        Also merge exactly duplicated positions in OBJ / OFF / PLY files whose
        ``faces_uv`` already handles seams but whose writer split them anyway
        (trimesh's OBJ export does). glTF and PLY with per-vertex UVs are always
        merged; by default OBJ ``vertices`` are exactly the file's ``v`` lines.

    Returns
    -------
    TexturedMesh
        ``name`` = the file stem, ``source`` = the path. Degenerate faces are
        dropped (with a logged warning).

    Raises
    ------
    InputError
        Missing or unreadable file, unknown suffix, missing material library or
        texture, NaN/inf coordinates, out-of-range or only degenerate faces, an
        empty mesh, a bad landmark file.
    """
    path = _existing_file(path)
    suffix = path.suffix.lower()
    reader = _MESH_READERS.get(suffix)
    if reader is None:
        raise InputError(path, f"unknown mesh format '{path.suffix}' "
                               f"(supported: {', '.join(MESH_SUFFIXES)})")
    scale = 1.0
    if units is not None:
        if units not in _UNITS_MM:
            raise InputError("units", f"must be one of {', '.join(_UNITS_MM)}, got {units!r}")
        scale = _UNITS_MM[units]
    raw = reader(path, want_texture=texture is None, allow_outside=allow_outside)
    external = texture is not None
    if texture is None and raw.texture is None and fallback_texture is not None:
        texture, external = fallback_texture, True
        log.info("%s: texture from %s", path, Path(fallback_texture).name)
    if flip_v is None:
        flip_v = external and suffix in (".glb", ".gltf")
        if flip_v:
            log.info("%s: separate texture on a glTF mesh: v read OpenGL-style (three.js convention; "
                     "flip_v=False to keep glTF's)", path)
    if merge_duplicates and raw.file_vertices is None and np.ndim(raw.faces) == 2:
        merged, new_index, first = _dedupe_rows(raw.vertices)
        if merged.shape[0] < raw.vertices.shape[0]:
            log.info("%s: merged %d duplicated positions", path,
                     raw.vertices.shape[0] - merged.shape[0])
            raw = replace(raw, vertices=merged, faces=new_index[raw.faces],
                          vertex_colors=None if raw.vertex_colors is None
                          else raw.vertex_colors[first], file_vertices=raw.vertices)
    tex = raw.texture if texture is None else _texture_argument(texture)
    uv = raw.uv
    if flip_v and uv is not None:
        uv = np.column_stack([uv[:, 0], 1.0 - uv[:, 1]])
    mesh = TexturedMesh(vertices=raw.vertices * scale if scale != 1.0 else raw.vertices, faces=raw.faces, uv=uv,
                        faces_uv=raw.faces_uv,
                        texture=tex, vertex_colors=raw.vertex_colors, name=path.stem,
                        source=str(path))
    n_faces = int(np.shape(raw.faces)[0]) if np.ndim(raw.faces) == 2 else 0
    mesh = check_mesh(mesh)
    if tex is not None and raw.uv is None:
        log.warning("%s: a texture is given but the mesh has no texture coordinates", path)
    if mesh.n_faces < n_faces:
        log.warning("%s: dropped %d degenerate faces (zero area or repeated vertices) of %d",
                    path, n_faces - mesh.n_faces, n_faces)
    index_vertices = raw.file_vertices if raw.file_vertices is not None else mesh.vertices
    lm = None
    if landmarks is None:
        side = find_landmarks(path)
        if side is not None:
            log.info("%s: landmarks from sidecar %s", path, side.name)
            try:
                lm = load_landmarks(side, vertices=index_vertices)
            except InputError as exc:
                raise InputError(exc.source, f"{exc.problem} (read as the landmark sidecar of "
                                             f"{path.name}; pass landmarks=False to skip "
                                             "it)") from None
    elif landmarks is False:
        lm = None
    elif isinstance(landmarks, (str, os.PathLike)):
        lm = load_landmarks(landmarks, vertices=index_vertices)
    else:
        lm = np.asarray(landmarks, dtype=np.float64)
    if lm is not None:
        mesh = check_mesh(mesh.replace(landmarks=lm * scale if scale != 1.0 else lm))
    return mesh


# --------------------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# OFF
# --------------------------------------------------------------------------------------

def _read_off(path: Path, *, want_texture: bool, allow_outside: bool = False) -> _Raw:
    text = _decode_text(path.read_bytes(), path, "OFF")
    lines = [s for s in (ln.split("#", 1)[0].strip() for ln in text.splitlines()) if s]
    if not lines or not re.fullmatch(r"(ST)?C?N?4?n?OFF(\s.*)?", lines[0]):
        raise InputError(path, "is not an OFF file (the first line must be 'OFF' or 'COFF')")
    head = lines[0].split()
    if "BINARY" in head[1:]:
        raise InputError(path, "binary OFF is not supported; convert it to ASCII OFF or PLY")
    if head[0] not in ("OFF", "COFF", "NOFF", "CNOFF"):
        raise InputError(path, f"OFF variant '{head[0]}' is not supported (OFF, COFF, NOFF only)")
    rest = head[1:] if len(head) > 1 else (lines[1].split() if len(lines) > 1 else [])
    body = lines[1:] if len(head) > 1 else lines[2:]
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (IndexError, ValueError):
        raise InputError(path, "OFF counts line ('n_vertices n_faces n_edges') is missing or "
                               "not integers") from None
    if len(body) < nv + nf:
        raise InputError(path, f"OFF file is truncated: it declares {nv} vertices and {nf} faces "
                               f"but has {len(body)} data lines")
    try:
        vt = [s.split() for s in body[:nv]]
        ncol = min(map(len, vt)) if vt else 3
        table = np.array([[float(x) for x in t[:ncol]] for t in vt]).reshape(nv, ncol)
        ft = [s.split() for s in body[nv: nv + nf]]
        counts = np.array([int(t[0]) for t in ft], dtype=np.int64)
        flat = np.array([int(x) for t, k in zip(ft, counts) for x in t[1: 1 + k]], dtype=np.int64)
    except ValueError as exc:
        raise InputError(path, f"cannot parse OFF data ({exc})") from None
    if ncol < 3:
        raise InputError(path, "OFF vertex lines need x y z")
    if flat.size != counts.sum():
        raise InputError(path, "an OFF face line has fewer indices than its corner count")
    if counts.size and counts.min() < 3:
        raise InputError(path, f"face {int(np.argmax(counts < 3))} has fewer than 3 corners")
    colors = None
    ccol = 6 if head[0].startswith("CN") or head[0] == "NOFF" else 3  # normals come before colours
    if "C" in head[0] and ncol >= ccol + 3:
        c = table[:, ccol: ccol + 3]
        colors = (c / 255.0 if c.max() > 1.0 else c).astype(np.float32)
    faces = flat[_fan_corners(counts)] if counts.size else np.zeros((0, 3), np.int64)
    return _Raw(vertices=np.ascontiguousarray(table[:, :3]), faces=faces, vertex_colors=colors)


# --------------------------------------------------------------------------------------
# glTF
# --------------------------------------------------------------------------------------

def _material_image(material):
    """The base colour image of a trimesh material as (H, W, C) float32, or None."""
    img = getattr(material, "baseColorTexture", None)
    if img is None:
        img = getattr(material, "image", None)
    if img is None:
        return None
    mode = "RGBA" if ("A" in img.mode or "transparency" in img.info) else "RGB"
    return np.asarray(img.convert(mode), dtype=np.float32) / 255.0


def _check_gltf_images(path: Path, allow_outside: bool = False) -> None:
    """Raise if a glTF refers to an external image file that is not there.

    (trimesh would only log a warning and return the mesh untextured.)
    """
    data = path.read_bytes()
    try:
        if data[:4] == b"glTF":
            length, kind = struct.unpack_from("<I4s", data, 12)
            if kind != b"JSON":
                return
            doc = json.loads(data[20: 20 + length])
        else:
            doc = json.loads(data)
    except (struct.error, ValueError):
        return  # not parseable: trimesh will say so
    for image in doc.get("images", []) if isinstance(doc, dict) else []:
        uri = image.get("uri") if isinstance(image, dict) else None
        if uri and not uri.startswith("data:"):
            from urllib.parse import unquote

            target = _inside(path, path.parent / unquote(uri), "texture image", allow_outside)
            if not target.is_file():
                raise InputError(path, f"texture image '{uri}' it refers to is missing (looked "
                                       f"for {target}); pass texture= to load without it")


def _read_gltf(path: Path, *, want_texture: bool, allow_outside: bool = False) -> _Raw:
    import trimesh  # imported here: it is slow to import and only glTF needs it

    if want_texture:
        _check_gltf_images(path, allow_outside)

    try:
        scene = trimesh.load_scene(str(path), process=False)
    except Exception as exc:  # trimesh raises many types on corrupt input
        raise InputError(path, f"cannot be read as glTF ({type(exc).__name__}: {exc})") from None
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        parts.append((np.asarray(transform, dtype=np.float64), geom))
    if not parts:
        raise InputError(path, "contains no triangle mesh")
    verts, faces, uvs, colors, images = [], [], [], [], []
    offset = 0
    for T, g in parts:
        v = np.asarray(g.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        f = np.asarray(g.faces, dtype=np.int64)
        if np.linalg.det(T[:3, :3]) < 0:  # mirroring node: keep faces counter-clockwise
            f = f[:, ::-1]
        visual = g.visual
        uv = getattr(visual, "uv", None)
        # trimesh's glTF reader already flips v (glTF's origin is top-left): uv is bottom-left
        uvs.append(None if uv is None or len(uv) != len(v) else np.asarray(uv, np.float64))
        col = None
        if getattr(visual, "kind", None) == "vertex":
            col = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        colors.append(col)
        if want_texture and hasattr(visual, "material"):
            images.append(_material_image(visual.material))
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    vertices = np.concatenate(verts)
    faces = np.concatenate(faces)
    uv = None
    if all(u is not None for u in uvs):
        uv = np.concatenate(uvs)
    elif any(u is not None for u in uvs):
        log.warning("%s: only some meshes have texture coordinates; ignoring UVs", path)
    col = np.concatenate(colors) if all(c is not None for c in colors) else None
    texture = None
    distinct: list[np.ndarray] = []
    for im in images:
        if im is not None and not any(im.shape == d.shape and np.array_equal(im, d)
                                      for d in distinct):
            distinct.append(im)
    if len(distinct) > 1:
        raise InputError(path, f"its meshes use {len(distinct)} different textures; mmbuild needs "
                               "one texture atlas per scan: pass texture= to pick one")
    if distinct:
        texture = distinct[0]
    return replace(_merged(path, vertices, faces, uv, col), texture=texture)


_MESH_READERS = {".obj": _read_obj, ".ply": _read_ply, ".off": _read_off,
                 ".glb": _read_gltf, ".gltf": _read_gltf}


# --------------------------------------------------------------------------------------
# mesh writers
# --------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------
# landmarks
# --------------------------------------------------------------------------------------

def find_landmarks(mesh_path) -> Path | None:
    """Find the landmark sidecar of a mesh file.

    Convention: a file next to the mesh with the same stem and one of the
    suffixes ``.ljson``, ``.pts``, ``.lm.txt``, ``.txt``, ``.csv``, ``.npy``; the
    first that exists in that order wins. For ``scans/ann.obj`` these are
    ``scans/ann.ljson``, ``scans/ann.pts``, ``scans/ann.lm.txt``,
    ``scans/ann.txt``, ``scans/ann.csv``, ``scans/ann.npy``.

    Parameters
    ----------
    mesh_path : path-like

    Returns
    -------
    Path or None
    """
    p = Path(mesh_path)
    for suffix in LANDMARK_SIDECAR_SUFFIXES:
        cand = p.with_name(p.stem + suffix)
        if cand.is_file():
            return cand
    return None


# menpo's older 68-point face labelling, met in the wild (e.g. menpo3d's james.ljson):
# label groups in this order, with consecutive masks; and the permutation that puts its
# points in the standard iBUG / Multi-PIE 68 order (jaw, brows, nose, eyes, mouth).
_MENPO_FACE_LABELS = (("chin", 17), ("leye", 6), ("reye", 6), ("leyebrow", 5), ("nose", 9),
                      ("reyebrow", 5), ("mouth", 20))
_IBUG_FROM_MENPO_FACE = np.r_[0:17, 29:34, 43:48, 34:43, 17:29, 48:68]


def _is_menpo_face_labelling(labels) -> bool:
    try:
        got = [(lab["label"], list(lab["mask"])) for lab in labels]
    except (KeyError, TypeError):
        return False
    want, start = [], 0
    for name, n in _MENPO_FACE_LABELS:
        want.append((name, list(range(start, start + n))))
        start += n
    return got == want


def _ljson_points(doc, path, expected):
    """Points (L, D) and labels from a menpo LJSON document (versions 1, 2 and 3)."""
    def points_of(lms):
        return [[np.nan if x is None else x for x in p] for p in lms["points"]]
    version = doc.get("version")
    try:
        groups = doc.get("groups")
        if isinstance(groups, dict):  # version 3: {"groups": {name: {"landmarks": {...}}}}
            named = {k: (points_of(g["landmarks"]), g.get("labels")) for k, g in groups.items()}
            if not named:
                raise InputError(path, "LJSON file has no landmark groups")
            pick = next(iter(named))
            if len(named) > 1:
                pick = next((k for k, (p, _) in named.items() if len(p) == expected), pick)
                log.warning("%s: %d landmark groups (%s); using '%s'", path, len(named),
                            ", ".join(f"{k}: {len(p)}" for k, (p, _) in named.items()), pick)
            return named[pick]
        if isinstance(groups, list):  # version 1: [{"label", "landmarks": [{"point": [...]}]}]
            return [[np.nan if x is None else x for x in lm["point"]]
                    for g in groups for lm in g["landmarks"]], None
        if "landmarks" in doc:  # version 2: {"landmarks": {"points": [...]}, "labels": [...]}
            return points_of(doc["landmarks"]), doc.get("labels")
    except (KeyError, TypeError, AttributeError):
        pass
    raise InputError(path, f"is not a menpo LJSON landmark file (version {version!r}; expected "
                           "'landmarks.points' or 'groups')")


def _read_pts(path, text):
    lines = [s.strip() for s in text.splitlines()]
    try:
        start = lines.index("{")
        end = lines.index("}", start)
    except ValueError:
        raise InputError(path, "is not an iBUG .pts file (no '{' ... '}' block)") from None
    n_declared = None
    for s in lines[:start]:
        m = re.match(r"n_points\s*:\s*(\d+)", s)
        if m:
            n_declared = int(m.group(1))
    rows = []
    for i, s in enumerate(lines[start + 1: end], start=start + 2):
        if not s:
            continue
        try:
            rows.append([float(x) for x in s.split()])
        except ValueError:
            raise InputError(path, f"line {i}: cannot parse '{s}' as numbers") from None
    if n_declared is not None and n_declared != len(rows):
        raise InputError(path, f"declares n_points: {n_declared} but holds {len(rows)} points")
    return rows


def _read_table(path, text):
    """Rows of numbers from a .txt/.csv file; the first line may be a header.

    Returns rows and whether every value is written as an integer.
    """
    rows, integral = [], True
    seen_data = False
    for i, line in enumerate(text.splitlines(), start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        toks = [t for t in re.split(r"[,;\s]+", s) if t]
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            if not seen_data and not rows:
                seen_data = True  # a header line
                continue
            raise InputError(path, f"line {i}: cannot parse '{s}' as numbers") from None
        seen_data = True
        if rows and len(vals) != len(rows[0]):
            raise InputError(path, f"line {i} has {len(vals)} values, the lines before have "
                                   f"{len(rows[0])}")
        integral = integral and all(re.fullmatch(r"[+-]?\d+", t) for t in toks)
        rows.append(vals)
    return rows, integral


def _read_landmark_file(path, expected):
    """('points', (L, D) float64) or ('indices', (L,) int64) from any landmark file."""
    path = _existing_file(path)
    name = path.name.lower()
    if name.endswith(".npy"):
        try:
            a = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(path, f"cannot be read as a .npy array ({exc})") from None
        column = a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1)
        if np.issubdtype(a.dtype, np.integer) and column:
            return "indices", a.reshape(-1).astype(np.int64)
        if not np.issubdtype(a.dtype, np.number) or a.ndim != 2:
            raise InputError(path, f"holds a {a.dtype} array of shape {a.shape}; expected (L, 3) "
                                   "float positions or (L,) integer vertex indices")
        return "points", a.astype(np.float64)
    if not name.endswith((".ljson", ".json", ".pts", ".txt", ".csv")):
        raise InputError(path, f"unknown landmark format '{path.suffix}' (supported: .ljson, "
                               ".pts, .txt, .csv, .npy)")
    text = _decode_text(path.read_bytes(), path, "landmark")
    if name.endswith((".ljson", ".json")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"is not valid JSON ({exc})") from None
        except RecursionError:
            raise InputError(path, "is JSON nested too deeply to be a landmark file") from None
        if not isinstance(doc, dict):
            raise InputError(path, "is not a menpo LJSON landmark file (not a JSON object)")
        rows, labels = _ljson_points(doc, path, expected)
        if len(rows) == 68 and _is_menpo_face_labelling(labels):
            log.info("%s: menpo chin/leye/reye/leyebrow/nose/reyebrow/mouth labelling; points "
                     "reordered to the iBUG 68 order", path)
            rows = [rows[i] for i in _IBUG_FROM_MENPO_FACE]
    elif name.endswith(".pts"):
        rows = _read_pts(path, text)
    else:
        rows, integral = _read_table(path, text)
        if rows and len(rows[0]) == 1:
            if not integral:
                raise InputError(path, "holds one column of non-integer numbers; a single column "
                                       "must be vertex indices (integers)")
            return "indices", np.array(rows, dtype=np.int64).reshape(-1)
    if not rows:
        raise InputError(path, "holds no landmarks")
    try:
        lengths = {len(r) for r in rows}
    except TypeError:
        raise InputError(path, "landmark points must be lists of coordinates") from None
    if len(lengths) != 1:
        raise InputError(path, f"landmarks have differing dimensions {sorted(lengths)}")
    try:
        return "points", np.array(rows, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        bad = next((i for i, r in enumerate(rows)
                    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r)), 0)
        raise InputError(path, f"landmark {bad} has a coordinate that is not a number "
                               f"({rows[bad]!r:.60})") from None


def _check_count(path, n, expected):
    if expected is not None and n != expected:
        raise InputError(path, f"holds {n} landmarks, expected {expected}")


def load_landmarks(path, *, vertices=None, n_vertices=None, expected=None) -> np.ndarray:
    """Load 3D landmarks.

    Parameters
    ----------
    path : path-like
        ``.ljson`` (menpo, versions 1-3; ``null`` coordinates are an error; a
        68-point file labelled with menpo's older ``chin, leye, reye, leyebrow,
        nose, reyebrow, mouth`` groups -- as menpo3d's ``james.ljson`` -- is
        reordered to the standard iBUG 68 order: jaw 0-16, brows 17-26, nose
        27-35, eyes 36-47, mouth 48-67),
        ``.pts`` (iBUG ``version: 1`` / ``n_points: N`` / ``{ x y z ... }``),
        ``.txt`` / ``.csv`` (whitespace-, comma- or semicolon-separated ``x y z``
        rows, ``#`` comments, optional header line) or ``.npy`` (``(L, 3)``).
        A file holding one integer column (or an integer ``.npy`` of shape
        ``(L,)``) is a list of vertex indices (0-based).
    vertices : (n, 3) float64, optional
        Mesh vertices that vertex indices refer to; required for index files.
    n_vertices : int, optional
        Expected number of mesh vertices (checked against ``vertices`` if both
        are given).
    expected : int, optional
        Required number of landmarks (e.g. 68).

    Returns
    -------
    (L, 3) float64

    Raises
    ------
    InputError
        Missing/unparsable file, 2D landmarks, wrong count, vertex indices without
        ``vertices`` or out of range, NaN/null coordinates.
    """
    kind, a = _read_landmark_file(path, expected)
    if kind == "indices":
        if vertices is None:
            _check_indices(path, a, n_vertices)
            raise InputError(path, f"holds {a.size} vertex indices; pass vertices= to turn them "
                                   "into positions")
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
        if n_vertices is not None and n_vertices != v.shape[0]:
            raise ValueError(f"n_vertices={n_vertices} but vertices has {v.shape[0]} rows")
        _check_indices(path, a, v.shape[0])
        _check_count(path, a.size, expected)
        return v[a].copy()
    if a.ndim != 2 or a.shape[1] != 3:
        dim = a.shape[1] if a.ndim == 2 else a.ndim
        if dim == 2:
            raise InputError(path, f"holds 2D landmarks ({a.shape[0]} x 2); mmbuild needs 3D "
                                   "landmarks in the mesh frame (x y z per point) or vertex "
                                   "indices")
        raise InputError(path, f"landmarks must have 3 coordinates (x y z), got shape {a.shape}")
    _check_count(path, a.shape[0], expected)
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise InputError(path, f"landmark {bad} has missing (null) or NaN/inf coordinates")
    return a


def _check_indices(path, idx, n):
    if idx.size and idx.min() < 0:
        raise InputError(path, f"vertex index {int(idx.min())} is negative")
    if n is not None and idx.size and idx.max() >= n:
        raise InputError(path, f"vertex index {int(idx.max())} is out of range for a mesh with "
                               f"{n} vertices")


def load_landmark_indices(path, *, n_vertices=None, expected=None) -> np.ndarray:
    """Load landmarks stored as vertex indices (e.g. a template's 68 landmark vertices).

    Parameters
    ----------
    path : path-like
        ``.txt`` / ``.csv`` with one integer column, or an integer ``.npy`` of shape ``(L,)``.
    n_vertices : int, optional
        Size of the mesh the indices refer to (range check).
    expected : int, optional
        Required number of landmarks.

    Returns
    -------
    (L,) int64
        0-based vertex indices.
    """
    kind, a = _read_landmark_file(path, expected)
    if kind != "indices":
        raise InputError(path, "holds landmark positions, not vertex indices")
    _check_indices(path, a, n_vertices)
    _check_count(path, a.size, expected)
    return a


def save_landmarks(path, landmarks) -> Path:
    """Write landmarks, atomically, in the format the suffix names.

    Parameters
    ----------
    path : path-like
        ``.ljson`` (menpo version 2), ``.pts`` (iBUG layout, 3 columns),
        ``.txt`` / ``.lm.txt`` (``x y z`` rows), ``.csv`` (``x,y,z`` with header)
        or ``.npy``. Text formats use shortest round-trip precision.
    landmarks : (L, 3) float
        Positions, or ``(L,)`` int vertex indices (``.txt``/``.csv``/``.npy`` only).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    a = np.asarray(landmarks)
    name = path.name.lower()
    if a.ndim == 1 and np.issubdtype(a.dtype, np.integer):
        if name.endswith(".npy"):
            return _atomic_write(path, lambda tmp: np.save(tmp, a.astype(np.int64)))
        if name.endswith((".txt", ".csv")):
            return _write_bytes_atomic(path, "".join(f"{i}\n" for i in a.tolist()).encode())
        raise ValueError(f"vertex indices can be saved as .txt, .csv or .npy, not {path.name}")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"landmarks must have shape (L, 3) or be (L,) integers, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("landmarks contain NaN/inf")
    if name.endswith(".npy"):
        return _atomic_write(path, lambda tmp: np.save(tmp, a))
    if name.endswith(".ljson"):
        doc = {"version": 2, "labels": [], "landmarks": {"points": a.tolist(), "connectivity": []}}
        return _write_bytes_atomic(path, json.dumps(doc, indent=1).encode())
    rows = [" ".join(map(repr, r)) for r in a.tolist()]
    if name.endswith(".pts"):
        text = f"version: 1\nn_points: {a.shape[0]}\n{{\n" + "\n".join(rows) + "\n}\n"
    elif name.endswith(".csv"):
        text = "x,y,z\n" + "\n".join(",".join(map(repr, r)) for r in a.tolist()) + "\n"
    elif name.endswith(".txt"):
        text = "\n".join(rows) + "\n"
    else:
        raise ValueError(f"unknown landmark format for {path.name} (use .ljson, .pts, .txt, "
                         ".csv or .npy)")
    return _write_bytes_atomic(path, text.encode())
