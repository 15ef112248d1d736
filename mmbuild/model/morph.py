"""Applications on registered meshes (Face2Face section 4, "Functional Faces" figures 3-6):
shape and texture morphing / exaggeration, texture transfer ("virtual make-up") and
expression transfer.

Registered meshes share the template's topology, so vertex ``i`` of one is vertex ``i`` of
the other: a morph is a per-vertex blend and a texture transfer a swap of colours.
"""

from __future__ import annotations

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import procrustes

__all__ = ["morph", "transfer_colors", "transfer_expression"]


def _pair(a, b, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise InputError(name_b, f"must have the shape of {name_a} ({a.shape}): registered meshes of one "
                                 f"template, got {b.shape}")
    return a, b


def morph(vertices_a: np.ndarray, vertices_b: np.ndarray, weights, *, colors_a: np.ndarray | None = None,
          colors_b: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """Blend two registered meshes: ``X(w) = A + w (B - A)`` for each weight.

    ``w = 0`` gives A, ``w = 1`` gives B, weights between interpolate and weights outside
    ``[0, 1]`` exaggerate (Face2Face equation 4): ``w = 1.5`` is ``B + 0.5 (B - A)``.

    Parameters
    ----------
    vertices_a, vertices_b : (n, 3) float64
        Registered meshes (the same template), in one frame.
    weights : sequence of float
    colors_a, colors_b : (n, 3) float, optional
        Per-vertex RGB; blended by the same weight (not clipped).

    Returns
    -------
    list of (vertices (n, 3) float64, colors (n, 3) float64 or None)
        One per weight.
    """
    A, B = _pair(vertices_a, vertices_b, "vertices_a", "vertices_b")
    ca = cb = None
    if (colors_a is None) != (colors_b is None):
        raise InputError("colors_b" if colors_b is None else "colors_a", "give colours for both meshes or neither")
    if colors_a is not None:
        ca, cb = _pair(colors_a, colors_b, "colors_a", "colors_b")
        if ca.shape != A.shape:
            raise InputError("colors_a", f"must have shape {A.shape}, got {ca.shape}")
    out = []
    for w in np.asarray(weights, dtype=np.float64).ravel():
        if not np.isfinite(w):
            raise InputError("weights", f"must be finite, got {w}")
        # exact at the ends: w = 0 is A and w = 1 is B bit for bit
        v = A.copy() if w == 0 else B.copy() if w == 1 else A + w * (B - A)
        c = None if ca is None else (ca.copy() if w == 0 else cb.copy() if w == 1 else ca + w * (cb - ca))
        out.append((v, c))
    return out


def transfer_colors(colors_src: np.ndarray, vertices_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texture transfer: the destination's geometry with the source's colours.

    Parameters
    ----------
    colors_src : (n, 3) float
        Per-vertex RGB of the source registered mesh.
    vertices_dst : (n, 3) float64
        The destination registered mesh (same template).

    Returns
    -------
    vertices : (n, 3) float64
        ``vertices_dst`` (a copy).
    colors : (n, 3) float64
    """
    v, c = _pair(vertices_dst, colors_src, "vertices_dst", "colors_src")
    return v.copy(), c.copy()


def transfer_expression(neutral_src: np.ndarray, expression_src: np.ndarray, neutral_dst: np.ndarray) -> np.ndarray:
    """One subject's expression on another subject's neutral face (registered meshes).

    The source expression scan is moved onto its neutral by rigid Procrustes; its offset
    from the neutral, rotated into the destination's frame (the rigid fit of the source
    neutral onto the destination neutral), is added to the destination neutral:
    ``dst + R (T(expression) - neutral)``. The result does not depend on where either source
    scan lies, and moves with the destination.

    Parameters
    ----------
    neutral_src, expression_src : (n, 3) float64
        The source subject's neutral and expression scans, registered (one template).
    neutral_dst : (n, 3) float64
        The destination subject's neutral scan (same template).

    Returns
    -------
    (n, 3) float64
        The destination with the source's expression.
    """
    a, e = _pair(neutral_src, expression_src, "neutral_src", "expression_src")
    _, b = _pair(neutral_src, neutral_dst, "neutral_src", "neutral_dst")
    ok = np.isfinite(a).all(1) & np.isfinite(e).all(1) & np.isfinite(b).all(1)
    if ok.sum() < 3:
        raise InputError("neutral_src", "fewer than 3 vertices are present in all three meshes")
    offset = procrustes(e, a, scale=False, weights=ok).apply(e) - a
    R = procrustes(a, b, scale=False, weights=ok).rotation
    return b + np.nan_to_num(offset) @ R.T
