"""What a mesh reader found, before validation, and the array helpers readers share.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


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
