"""A scan's contiguous UV-space images: placement + unwrap + rasterise in one call.

:func:`unwrap_scan` gives a :class:`UVImages`: XYZ shape image (placed frame),
unit normals, validity mask, the scan's texture re-sampled into the
contiguous UV space, and any per-vertex scalars as extra channels.
:func:`save_uv_images` / :func:`load_uv_images` store them as EXR files
(OpenImageIO) plus PNG previews and a JSON sidecar with the layout and
placement.

Files written for a scan ``NAME`` into a folder::

    NAME.shape.exr     float32 X, Y, Z (placed frame; NaN outside the mask)
    NAME.normal.exr    half    NX, NY, NZ
    NAME.texture.exr   half    R, G, B (linear copy of the input texture values)
    NAME.extra.exr     float32 one channel per extra scalar (if any)
    NAME.mask.png      8-bit   255 = covered
    NAME.preview.png   8-bit   texture (or shading) left, normal map right (at most 1024 wide)
    NAME.json          layout, placement, fold fraction, image size
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.mesh import TexturedMesh, vertex_normals
from mmbuild.uv.layout import UVLayout, auto_layout, unwrap
from mmbuild.uv.placement import Placement, place
from mmbuild.uv.rasterise import Rasterisation, UVRasteriser, interpolate, sample_texture

__all__ = ["UVImages", "unwrap_scan", "save_uv_images", "load_uv_images", "load_uv_parts", "preview_image"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class UVImages:
    """UV-space images of one scan.

    Attributes
    ----------
    shape : (H, W, 3) float32
        Placed XYZ per pixel, NaN outside ``mask``.
    normals : (H, W, 3) float32
        Unit normals (placed frame), NaN outside ``mask``.
    mask : (H, W) bool
    texture : (H, W, C) float32 or None
        The scan's texture (or vertex colours) in the contiguous UV space.
    extras : dict[str, (H, W) float32]
        Interpolated per-vertex scalars.
    layout : UVLayout
    placement : Placement
    fold_fraction : float
        Fraction of in-image faces whose UV orientation flips (folds).
    raster : Rasterisation or None
        The face id / barycentric images (not stored on disk).
    name : str
    """

    shape: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    texture: np.ndarray | None
    layout: UVLayout
    placement: Placement
    fold_fraction: float
    extras: dict = field(default_factory=dict)
    raster: Rasterisation | None = None
    name: str = "scan"

    @property
    def size(self) -> tuple:
        return self.mask.shape


def unwrap_scan(mesh: TexturedMesh, *, projection: str | None = None, size=1024,
                layout: UVLayout | None = None, placement: Placement | None = None,
                orientation: str = "auto", attributes: dict | None = None,
                rasteriser: UVRasteriser | None = None) -> UVImages:
    """Place, unwrap and rasterise a scan into its UV images.

    Parameters
    ----------
    mesh : TexturedMesh
    projection : {"cylindrical", "spherical", "capsule"}, optional
        Default: the ``layout``'s, else the placement's, else ``"cylindrical"``.
    size : int or (int, int)
        Output image size ``S`` or ``(H, W)``.
    layout : UVLayout, optional
        UV ranges; default :func:`~mmbuild.uv.layout.auto_layout` on the placed
        landmarks (face fills the image) or the full range without landmarks.
    placement : Placement, optional
        Default :func:`~mmbuild.uv.placement.place` (Coope on landmarks, else centre of mass).
    orientation : str
        Passed to :func:`~mmbuild.uv.placement.place`.
    attributes : dict[str, (n,) array], optional
        Per-vertex scalars to interpolate as extra channels.
    rasteriser : UVRasteriser, optional
        Reuse one across scans; by default a temporary one is created and released.

    Returns
    -------
    UVImages
    """
    if projection is None:
        projection = layout.projection if layout is not None else \
            placement.projection if placement is not None else "cylindrical"
    if placement is None:
        placement = place(mesh, projection=projection, orientation=orientation)
    elif placement.projection != projection:
        raise ValueError(f"placement was made for {placement.projection!r}, not {projection!r}")
    placed = placement.apply_mesh(mesh)
    if layout is None:
        layout = auto_layout(placed.vertices, projection, landmarks=placed.landmarks)
    elif layout.projection != projection:
        raise ValueError(f"layout is {layout.projection!r} but projection is {projection!r}")
    attrs = {}
    for key, val in (attributes or {}).items():
        a = np.asarray(val, dtype=np.float64)
        if a.shape != (mesh.n_vertices,):
            raise ValueError(f"attributes[{key!r}] must have shape ({mesh.n_vertices},), got {a.shape}")
        attrs[key] = a

    soup = unwrap(placed.vertices, placed.faces, layout)
    own = rasteriser is None
    r = UVRasteriser() if own else rasteriser
    try:
        raster = r.rasterise(soup, size)
    finally:
        if own:
            r.release()

    f = placed.faces
    # one gather for every per-vertex attribute: xyz, normals, colours, extras
    cols = [placed.vertices, vertex_normals(placed.vertices, f)]
    use_colors = not mesh.has_texture and mesh.vertex_colors is not None
    if use_colors:
        cols.append(mesh.vertex_colors)
    cols += [a[:, None] for a in attrs.values()]
    stack = interpolate(raster, f, np.hstack([np.asarray(c, dtype=np.float32) for c in cols]))
    shape, nrm = stack[:, :, 0:3], stack[:, :, 3:6]
    length = np.sqrt(nrm[..., 0] * nrm[..., 0] + nrm[..., 1] * nrm[..., 1] + nrm[..., 2] * nrm[..., 2])[..., None]
    nrm = np.divide(nrm, length, out=np.full_like(nrm, np.nan), where=length > 0)
    if mesh.has_texture:
        texture = sample_texture(raster, mesh.faces_uv, mesh.uv, mesh.texture)
    elif use_colors:
        texture = stack[:, :, 6:9]
    else:
        texture = None
    first = 9 if use_colors else 6
    extras = {k: stack[:, :, first + j] for j, k in enumerate(attrs)}
    log.info("%s: %s unwrap %dx%d, %.1f%% covered, %.2f%% faces folded", mesh.name, projection,
             raster.size[1], raster.size[0], 100 * raster.mask.mean(), 100 * soup.fold_fraction)
    return UVImages(shape=shape, normals=nrm, mask=raster.mask, texture=texture, layout=layout,
                    placement=placement, fold_fraction=soup.fold_fraction, extras=extras,
                    raster=raster, name=mesh.name)


def preview_image(images: UVImages, *, max_width: int = 1024) -> np.ndarray:
    """An 8-bit RGB preview: texture (or Lambert shading) left, normal map right.

    Parameters
    ----------
    images : UVImages
    max_width : int
        The preview is subsampled by an integer step so it is at most this wide.

    Returns
    -------
    (H', 2W', 3) uint8
    """
    step = max(1, -(-2 * images.mask.shape[1] // max_width))
    m = images.mask[::step, ::step]
    normals = images.normals[::step, ::step]
    h, w = m.shape
    out = np.zeros((h, 2 * w, 3), np.float32)
    if images.texture is not None:
        tex = images.texture[::step, ::step, :3]
        out[:, :w][m] = tex[m] if tex.shape[2] == 3 else np.repeat(tex[m], 3, axis=1)
    else:
        light = np.array([0.3, 0.4, 0.866], np.float32)
        out[:, :w][m] = np.clip(normals[m] @ light, 0, 1)[:, None]
    out[:, w:][m] = 0.5 * (normals[m] + 1.0)
    return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)


def save_uv_images(folder, images: UVImages, *, half_texture: bool = True,
                   compression: str | None = "zip", preview: bool = True) -> dict:
    """Write a scan's UV images (see the module docstring for the files).

    Parameters
    ----------
    folder : path-like
        Created if missing.
    images : UVImages
    half_texture : bool
        Store texture and normals as half floats (float32 otherwise).
    compression : str or None
        EXR compression (``"zip"`` default; ``"none"`` writes ~15x faster, for caches).
    preview : bool
        Also write the PNG preview.

    Returns
    -------
    dict[str, Path]
        The files written, by kind.
    """
    from mmbuild.io import save_json, write_image

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    name = images.name
    files = {}

    def out(kind, suffix):
        files[kind] = folder / f"{name}.{kind}{suffix}"
        return files[kind]

    write_image(out("shape", ".exr"), images.shape, channels=("X", "Y", "Z"), compression=compression)
    write_image(out("normal", ".exr"), images.normals, half=half_texture, channels=("X", "Y", "Z"),
                compression=compression)
    if images.texture is not None:
        ch = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(images.texture.shape[2])
        write_image(out("texture", ".exr"), images.texture, half=half_texture, channels=ch,
                    compression=compression)
    if images.extras:
        keys = sorted(images.extras)
        write_image(out("extra", ".exr"), np.stack([images.extras[k] for k in keys], axis=2),
                    channels=tuple(keys), compression=compression)
    write_image(out("mask", ".png"), (images.mask * 255).astype(np.uint8))
    if preview:
        write_image(out("preview", ".png"), preview_image(images))
    meta = {
        "name": name,
        "size": list(images.size),
        "layout": images.layout.to_dict(),
        "placement": {
            "rotation": images.placement.rotation.tolist(),
            "translation": images.placement.translation.tolist(),
            "radius": None if not np.isfinite(images.placement.radius) else images.placement.radius,
            "method": images.placement.method,
            "projection": images.placement.projection,
        },
        "fold_fraction": images.fold_fraction,
        "coverage": float(images.mask.mean()),
        "extras": sorted(images.extras),
        "files": {k: p.name for k, p in files.items()},
    }
    files["json"] = folder / f"{name}.json"
    save_json(files["json"], meta)
    return files


def load_uv_images(json_path) -> UVImages:
    """Read images written by :func:`save_uv_images`.

    Parameters
    ----------
    json_path : path-like
        The ``NAME.json`` sidecar.

    Returns
    -------
    UVImages
        ``raster`` is None (not stored).
    """
    from mmbuild.io import load_image

    json_path, meta = _read_sidecar(json_path)
    folder = json_path.parent
    placement = _placement(json_path, meta)
    try:
        files = meta["files"]
        layout = UVLayout.from_dict(meta["layout"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(json_path, f"missing or malformed field ({exc})") from None
    mask = load_image(folder / files["mask"])[:, :, 0] > 0.5
    shape = load_image(folder / files["shape"])
    normals = load_image(folder / files["normal"])
    texture = load_image(folder / files["texture"]) if "texture" in files else None
    extras = {}
    if "extra" in files:
        ex = load_image(folder / files["extra"])
        extras = {k: ex[:, :, i] for i, k in enumerate(meta["extras"])}
    return UVImages(shape=shape, normals=normals, mask=mask, texture=texture, layout=layout,
                    placement=placement, fold_fraction=float(meta["fold_fraction"]), extras=extras,
                    raster=None, name=meta["name"])


def _read_sidecar(json_path) -> tuple[Path, dict]:
    json_path = Path(json_path)
    try:
        return json_path, json.loads(json_path.read_text())
    except FileNotFoundError:
        raise InputError(json_path, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(json_path, f"not a valid UV image sidecar ({exc})") from None


def _placement(json_path, meta: dict) -> Placement:
    try:
        pl = meta["placement"]
        return Placement(np.array(pl["rotation"]), np.array(pl["translation"]),
                         float("nan") if pl["radius"] is None else pl["radius"], pl["method"], pl["projection"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(json_path, f"missing or malformed field ({exc})") from None


def load_uv_parts(json_path, parts=("shape", "mask")) -> dict:
    """Some of the images of :func:`load_uv_images` (fewer files read).

    Parameters
    ----------
    json_path : path-like
        The ``NAME.json`` sidecar.
    parts : sequence of {"shape", "normal", "texture", "mask", "extras", "placement"}

    Returns
    -------
    dict
        ``"shape"``, ``"normal"`` ``(H, W, 3)``, ``"texture"`` ``(H, W, C)`` float32 and
        ``"mask"`` ``(H, W)`` bool, those asked for; ``"extras"``: ``{name: (H, W) float32}``
        (empty when the scan has none); ``"placement"``: the scan's
        :class:`~mmbuild.uv.placement.Placement` (no image read).
    """
    from mmbuild.io import load_image

    json_path, meta = _read_sidecar(json_path)
    out = {}
    for part in parts:
        if part not in ("shape", "normal", "texture", "mask", "extras", "placement"):
            raise ValueError(f"unknown UV image part {part!r}")
        if part == "placement":
            out[part] = _placement(json_path, meta)
            continue
        try:
            if part == "extras":
                names = meta.get("extras", []) if "extra" in meta["files"] else []
                name = meta["files"]["extra"] if names else None
            else:
                name = meta["files"][part]
        except (KeyError, TypeError, AttributeError) as exc:
            raise InputError(json_path, f"missing or malformed field ({exc})") from None
        if part == "extras":
            ex = load_image(json_path.parent / name) if name else None
            out[part] = {k: ex[:, :, i] for i, k in enumerate(names)} if name else {}
            continue
        img = load_image(json_path.parent / name)
        out[part] = img[:, :, 0] > 0.5 if part == "mask" else img
    return out
