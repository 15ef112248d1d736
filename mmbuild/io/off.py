"""Object File Format (OFF, COFF): reader.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io._raw import _fan_corners, _Raw
from mmbuild.io.files import _decode_text

log = logging.getLogger(__name__)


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
