"""Where a build writes: the output folder and its per-scan cache, and the keys that decide
whether a cached intermediate is still valid.

Layout of ``OUT``::

    build.toml                       the resolved configuration
    failed.json                      scans that were skipped, with the stage and the reason
    model.h5 / model.npz             the model (statismo HDF5 / plain arrays)
    model_meshes/*.ply               mean and mean ± 3σ of the first components
    template.npz                     template faces, reference UV pixels, landmark ids
    correspondence/<name>.ply        each scan registered to the template, scan frame
    correspondence/registered.npz    all registered shapes (NaN = missing), colours, masks
    cache/<name>/uv.json + *.exr     the scan's UV images (:func:`mmbuild.uv.scan.save_uv_images`)
    cache/<name>/landmarks_px.npy    its landmarks in reference pixels
    cache/<name>/unwrap.key          what the UV images were made from
    cache/<name>/map-<group>.npy     its alignment map for the group of scans ``group``
    cache/<name>/map-work.npy        the map while the group is being aligned
    cache/correspond/<name>.*        transferred landmarks, their key and the map C_rs
    cache/eigenbasis/                Laplacian eigenbases of the unlandmarked scans
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmbuild.io.scans import ScanSource
from mmbuild.mesh import TexturedMesh

__all__ = ["BuildLayout", "hash_json", "source_key", "remove_stale_temporaries"]


@dataclass(frozen=True)
class BuildLayout:
    """Paths of one build output folder (nothing is created by asking for a path)."""

    out: Path

    @property
    def cache(self) -> Path:
        return self.out / "cache"

    @property
    def config_file(self) -> Path:
        return self.out / "build.toml"

    @property
    def model_h5(self) -> Path:
        return self.out / "model.h5"

    @property
    def model_npz(self) -> Path:
        return self.out / "model.npz"

    @property
    def component_meshes(self) -> Path:
        return self.out / "model_meshes"

    @property
    def correspondence(self) -> Path:
        return self.out / "correspondence"

    @property
    def template_file(self) -> Path:
        return self.out / "template.npz"

    @property
    def eigenbasis(self) -> Path:
        return self.cache / "eigenbasis"

    def scan(self, name: str) -> Path:
        """The cache folder of scan ``name``."""
        return self.cache / name

    def unwrap_key(self, name: str) -> Path:
        return self.scan(name) / "unwrap.key"

    def uv_images(self, name: str) -> Path:
        return self.scan(name) / "uv.json"

    def landmark_pixels(self, name: str) -> Path:
        return self.scan(name) / "landmarks_px.npy"

    def alignment_map(self, name: str, group: str) -> Path:
        return self.scan(name) / f"map-{group}.npy"

    def alignment_info(self, group: str) -> Path:
        """What the alignment of group ``group`` did (``{"flow": bool}``)."""
        return self.cache / f"align-{group}.json"

    def work_map(self, name: str) -> Path:
        return self.scan(name) / "map-work.npy"

    def transferred_landmarks(self, name: str) -> Path:
        return self.cache / "correspond" / f"{name}.landmarks.npy"

    def transfer_key(self, name: str) -> Path:
        return self.cache / "correspond" / f"{name}.landmarks.key"

    def transfer_map(self, name: str) -> Path:
        return self.cache / "correspond" / f"{name}.C_rs.npy"


def hash_json(obj) -> str:
    """A short stable hash of a JSON-able object (keys sorted)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def source_key(src) -> str:
    """Hash of everything a scan is read from: its arrays, or its files and their sidecars."""
    h = hashlib.sha256()
    if isinstance(src, TexturedMesh):
        for a in (src.vertices, src.faces, src.uv, src.faces_uv, src.texture, src.vertex_colors, src.landmarks):
            h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:20]
    src = src if isinstance(src, ScanSource) else ScanSource(path=Path(src))
    path = src.path
    stem = src.name
    files = [p for p in sorted(path.parent.iterdir()) if p.name == path.name or p.name.startswith(stem + ".")]
    for p in files + [p for p in src.files() if p not in files]:
        try:
            if not p.is_file():
                continue
            h.update(p.name.encode("utf-8", "surrogateescape"))
            with open(p, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
        except OSError:  # unreadable: the load will say why
            h.update(b"?")
    h.update(repr((src.units, str(src.texture), str(src.landmarks))).encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:20]


def remove_stale_temporaries(out: Path) -> None:
    """Temporary files a killed build left behind (a finished write renames its temporary)."""
    for p in Path(out).rglob(".*.tmp*"):
        try:
            if p.is_file():
                p.unlink()
        except OSError:
            pass
