"""Reading and writing scans, texture images and landmarks.

Every reader returns the house types (:class:`~mmbuild.mesh.TexturedMesh`,
``float32`` images, ``float64`` landmark arrays) and raises
:class:`~mmbuild.errors.InputError` -- whose message starts with the offending file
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

from mmbuild.io.files import save_json, save_npy, save_npz, save_text, write_failed
from mmbuild.io.images import load_image, write_image
from mmbuild.io.landmarks import (LANDMARK_SIDECAR_SUFFIXES, find_landmarks, load_landmark_indices, load_landmarks,
                                  save_landmarks)
from mmbuild.io.meshes import MESH_SUFFIXES, load_mesh
from mmbuild.io.obj import save_mesh_obj
from mmbuild.io.ply import save_mesh_ply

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
    "save_text",
    "save_json",
    "save_npy",
    "save_npz",
    "write_failed",
]
