"""Loading a scan: the reader per format, one registry, validation and landmarks.
"""

from __future__ import annotations

import logging
import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io._raw import _dedupe_rows
from mmbuild.io.files import _existing_file
from mmbuild.io.gltf import _read_gltf
from mmbuild.io.images import _texture_argument
from mmbuild.io.landmarks import find_landmarks, load_landmarks
from mmbuild.io.obj import _read_obj
from mmbuild.io.off import _read_off
from mmbuild.io.ply import _read_ply
from mmbuild.mesh import TexturedMesh, check_mesh

log = logging.getLogger(__name__)


MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off")
"""File suffixes :func:`load_mesh` understands (case-insensitive)."""

#: millimetres per unit
UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}

_MESH_READERS = {".obj": _read_obj, ".ply": _read_ply, ".off": _read_off,
                 ".glb": _read_gltf, ".gltf": _read_gltf}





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
        if units not in UNITS_MM:
            raise InputError("units", f"must be one of {', '.join(UNITS_MM)}, got {units!r}")
        scale = UNITS_MM[units]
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
