"""Where a build's scans come from: a folder of mesh files with sidecars, or a manifest.

A scan folder holds mesh files (``.obj``, ``.ply``, ``.glb``, ``.gltf``, ``.off``) with,
next to each, optional sidecars sharing its stem:

* landmarks: the first of ``scan.ljson``, ``scan.pts``, ``scan.lm.txt``, ``scan.txt``,
  ``scan.csv``, ``scan.npy`` (see :func:`mmbuild.io.find_landmarks`);
* a texture image: the first of ``scan.png``, ``scan.jpg``, ``scan.jpeg``, ``scan.exr``,
  ``scan.tif``, ``scan.tiff``, used when the mesh file carries no texture of its own
  (e.g. a GLB whose colour map ships separately).

An optional ``scans.csv`` manifest in the folder lists the scans explicitly, one row each,
with the columns ``scan`` (required: the mesh file, relative to the folder), ``texture``,
``landmarks``, ``units`` (``mm``, ``cm``, ``m`` or ``in``); any other column (e.g.
``subject``, ``expression``) is kept in :attr:`ScanSource.extra`. Empty cells mean "use
the sidecar convention".
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path

from mmbuild.errors import InputError
from mmbuild.io import MESH_SUFFIXES, find_landmarks, load_mesh
from mmbuild.io.meshes import UNITS_MM
from mmbuild.mesh import TexturedMesh

__all__ = ["MESH_SUFFIXES", "TEXTURE_SIDECAR_SUFFIXES", "UNITS_MM", "ScanSource", "discover_scans",
           "find_texture", "has_landmarks", "load_source", "read_manifest", "source_label"]

log = logging.getLogger(__name__)

TEXTURE_SIDECAR_SUFFIXES = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff")


MANIFEST = "scans.csv"


@dataclass(frozen=True)
class ScanSource:
    """One scan of a build, as files.

    Attributes
    ----------
    path : Path
        The mesh file.
    texture : Path or None
        A texture image to apply through the mesh's UVs (a sidecar or a manifest entry).
    landmarks : Path or None
        A landmark file (None: the sidecar convention of :func:`mmbuild.io.find_landmarks`).
    units : str or None
        ``"mm"``, ``"cm"``, ``"m"`` or ``"in"`` when the manifest says so.
    extra : dict[str, str]
        Further manifest columns (``subject``, ``expression``, ...).
    """

    path: Path
    texture: Path | None = None
    landmarks: Path | None = None
    units: str | None = None
    extra: dict = field(default_factory=dict, compare=False)

    @property
    def name(self) -> str:
        p = self.path
        return p.name[: -len(p.suffix)] if p.suffix else p.name

    def files(self) -> list[Path]:
        """The mesh file and every file it names explicitly (for cache keys)."""
        return [p for p in (self.path, self.texture, self.landmarks) if p is not None]


def find_texture(mesh_path) -> Path | None:
    """The texture sidecar of a mesh file (``scan.png`` next to ``scan.glb``...), or None."""
    p = Path(mesh_path)
    for suffix in TEXTURE_SIDECAR_SUFFIXES:
        for cand in (p.with_name(p.stem + suffix), p.with_name(p.stem + suffix.upper())):
            if cand.is_file():
                return cand
    return None


def source_label(src) -> str:
    """The file (or mesh name) a failure message names."""
    if isinstance(src, TexturedMesh):
        return str(src.source)
    if isinstance(src, ScanSource):
        return str(src.path)
    return str(src)


def read_manifest(path) -> list[ScanSource]:
    """Read a ``scans.csv`` manifest (see the module docstring).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    list of ScanSource
        In the manifest's order; paths relative to the manifest's folder.

    Raises
    ------
    InputError
        No ``scan`` column, an unknown unit, a repeated scan, a file that is not there.
    """
    path = Path(path)
    folder = path.parent
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(path, "is not a UTF-8 text file (a CSV manifest with a 'scan' column is expected)") \
            from None
    rows = list(csv.DictReader(text.splitlines()))
    if not rows:
        raise InputError(path, "lists no scans (a header line with a 'scan' column, then one row per scan)")
    if "scan" not in rows[0]:
        raise InputError(path, f"has no 'scan' column (columns: {list(rows[0])})")
    out, seen = [], set()
    for line_no, row in enumerate(rows, start=2):
        def cell(key):
            v = row.get(key)
            return v.strip() if isinstance(v, str) and v.strip() else None

        scan = cell("scan")
        if scan is None:
            raise InputError(path, f"line {line_no}: empty 'scan' cell")
        mesh = folder / scan
        if mesh.suffix.lower() not in MESH_SUFFIXES:
            raise InputError(path, f"line {line_no}: '{scan}' is not a mesh file ({', '.join(MESH_SUFFIXES)})")
        if mesh in seen:
            raise InputError(path, f"line {line_no}: scan '{scan}' is listed twice")
        seen.add(mesh)
        units = cell("units")
        if units is not None and units.lower() not in UNITS_MM:
            raise InputError(path, f"line {line_no}: units '{units}' unknown (one of {', '.join(UNITS_MM)})")
        tex, lm = cell("texture"), cell("landmarks")
        extra = {k: v for k, v in row.items() if k not in ("scan", "texture", "landmarks", "units")
                 and isinstance(k, str)}
        out.append(ScanSource(path=mesh, texture=folder / tex if tex else find_texture(mesh),
                              landmarks=folder / lm if lm else None,
                              units=None if units is None else units.lower(), extra=extra))
    return out


def discover_scans(folder) -> list[ScanSource]:
    """The scans of a folder: its ``scans.csv`` manifest, or else its mesh files (not
    recursive, sorted by name) with their sidecars.

    Parameters
    ----------
    folder : path-like

    Returns
    -------
    list of ScanSource

    Raises
    ------
    InputError
        Not a folder, no mesh files, a bad manifest.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "is not a folder")
    if (folder / MANIFEST).is_file():
        log.info("%s: scans listed by %s", folder, MANIFEST)
        return read_manifest(folder / MANIFEST)
    # every entry named like a mesh is a scan: one that is a folder, a broken link or a
    # device is then recorded as failed with the reason, never dropped silently
    meshes = [p for p in sorted(folder.iterdir()) if p.suffix.lower() in MESH_SUFFIXES]
    if not meshes:
        raise InputError(folder, f"holds no mesh files ({', '.join(MESH_SUFFIXES)})")
    return [ScanSource(path=p, texture=_safe(find_texture, p)) for p in meshes]


def _safe(fn, *args):
    try:
        return fn(*args)
    except OSError:
        return None


def load_source(src, *, landmarks=None, allow_outside: bool = False) -> TexturedMesh:
    """Load one scan source.

    Parameters
    ----------
    src : ScanSource, path-like or TexturedMesh
        A mesh is returned as it is (with ``landmarks=False`` its landmarks dropped).
    landmarks : None or False
        ``False``: load without landmarks.
    allow_outside : bool
        Follow texture / material paths that leave the scan's folder.

    Returns
    -------
    TexturedMesh
    """
    if isinstance(src, TexturedMesh):
        return src.replace(landmarks=None) if landmarks is False else src
    if not isinstance(src, ScanSource):
        src = ScanSource(path=Path(src))
    lm = False if landmarks is False else src.landmarks
    return load_mesh(src.path, fallback_texture=src.texture, landmarks=lm, allow_outside=allow_outside,
                     units=src.units)


def has_landmarks(src) -> bool:
    """Whether a scan source comes with landmarks (given, or a sidecar file)."""
    if isinstance(src, TexturedMesh):
        return src.landmarks is not None
    if isinstance(src, ScanSource):
        return src.landmarks is not None or find_landmarks(src.path) is not None
    return find_landmarks(src) is not None
