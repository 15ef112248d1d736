"""glTF 2.0 (``.glb`` / ``.gltf``, through trimesh): reader.
"""

from __future__ import annotations

import json
import logging
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io._raw import _merged, _Raw
from mmbuild.io.files import _inside

log = logging.getLogger(__name__)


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
