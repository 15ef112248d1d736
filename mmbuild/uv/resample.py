"""The template topology in the reference UV layout, and resampling scans onto it.

A :class:`Template` is a triangulated set of points in the *reference* UV
image (pixel coordinates): by default a regular grid over the reference face
region, plus the reference landmarks as vertices of their own (so template
landmarks are exact vertices). Every registered scan is the template sampled
through that scan's alignment map, so all outputs share its faces.

Sampling is bilinear and **mask-aware**: a template vertex whose four
neighbouring pixels are not all valid in the scan is reported missing, never
invented.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

__all__ = ["Template", "bilinear", "grid_template", "resample"]

log = logging.getLogger(__name__)


def bilinear(image: np.ndarray, xy: np.ndarray, *, mask: np.ndarray | None = None):
    """Bilinear sample of an image at pixel positions, with validity.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
    xy : (k, 2) float64
        ``(x = column, y = row)`` pixel coordinates (pixel centres at integers).
    mask : (H, W) bool, optional
        Valid pixels; default: pixels whose values are all finite.

    Returns
    -------
    values : (k, C) float64  (``(k,)`` for a 2-D image)
        NaN where invalid.
    valid : (k,) bool
        All four neighbours inside the image and valid.
    """
    img = np.asarray(image)
    flat = img.ndim == 2
    if flat:
        img = img[:, :, None]
    if img.ndim != 3:
        raise ValueError(f"image must have shape (H, W) or (H, W, C), got {np.shape(image)}")
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must have shape (k, 2), got {xy.shape}")
    h, w, c = img.shape
    if mask is None:
        mask = np.isfinite(img).all(axis=2)
    elif mask.shape != (h, w):
        raise ValueError(f"mask must have shape {(h, w)}, got {mask.shape}")
    x, y = xy[:, 0], xy[:, 1]
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= w - 1) & (y <= h - 1)
    if w < 2 or h < 2:
        raise ValueError(f"image must be at least 2x2 pixels for bilinear sampling, got {(h, w)}")
    # the last row / column is reached with weight 1 from the cell before it
    x0 = np.clip(np.floor(np.where(inside, x, 0)), 0, w - 2).astype(np.int64)
    y0 = np.clip(np.floor(np.where(inside, y, 0)), 0, h - 2).astype(np.int64)
    xi, yi = np.where(inside, x0, 0), np.where(inside, y0, 0)
    valid = inside & mask[yi, xi] & mask[yi, xi + 1] & mask[yi + 1, xi] & mask[yi + 1, xi + 1]
    fx = (x - xi)[:, None]
    fy = (y - yi)[:, None]
    out = ((1 - fx) * (1 - fy) * img[yi, xi] + fx * (1 - fy) * img[yi, xi + 1]
           + (1 - fx) * fy * img[yi + 1, xi] + fx * fy * img[yi + 1, xi + 1])
    out = out.astype(np.float64)
    out[~valid] = np.nan
    return (out[:, 0] if flat else out), valid


@dataclass(frozen=True)
class Template:
    """The shared topology of every registered scan.

    Attributes
    ----------
    pixels : (n, 2) float64
        Vertex positions in the reference UV image, ``(x = column, y = row)``.
    faces : (m, 3) int64
        Counter-clockwise in ``(u, v)`` (= seen from outside on the face).
    landmark_indices : (L,) int64 or None
        Template vertices that are the reference landmarks.
    size : (int, int)
        ``(H, W)`` of the reference image.
    """

    pixels: np.ndarray
    faces: np.ndarray
    landmark_indices: np.ndarray | None
    size: tuple

    @property
    def n_vertices(self) -> int:
        return int(self.pixels.shape[0])

    def subset(self, keep: np.ndarray) -> tuple["Template", np.ndarray]:
        """Drop vertices (and the faces using them).

        Parameters
        ----------
        keep : (n,) bool

        Returns
        -------
        Template
        index : (n_kept,) int64
            Old vertex index of each kept vertex.
        """
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_vertices,):
            raise ValueError(f"keep must have shape ({self.n_vertices},), got {keep.shape}")
        if self.landmark_indices is not None and not keep[self.landmark_indices].all():
            raise ValueError("cannot drop template landmark vertices")
        remap = np.cumsum(keep) - 1
        faces = self.faces[keep[self.faces].all(axis=1)]
        lm = None if self.landmark_indices is None else remap[self.landmark_indices]
        return (Template(self.pixels[keep], remap[faces], lm, self.size), np.flatnonzero(keep))


def _orient_ccw_uv(pixels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    # pixel y grows downwards, v upwards: counter-clockwise in (u, v) is clockwise in (x, y)
    p = pixels[faces]
    cross = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0])
    out = faces.copy()
    flip = cross > 0
    out[flip] = out[flip][:, [0, 2, 1]]
    return out


def grid_template(region: np.ndarray, *, spacing: float = 4.0, landmarks: np.ndarray | None = None,
                  min_landmark_gap: float = 0.5) -> Template:
    """A regular triangulated grid over a region of the reference UV image.

    Parameters
    ----------
    region : (H, W) bool
        Reference face region (pixels where the template may have vertices).
    spacing : float
        Grid step in pixels (the template resolution).
    landmarks : (L, 2) float64, optional
        Reference landmark pixels, inserted as vertices (grid points closer than
        ``min_landmark_gap * spacing`` to a landmark are removed).
    min_landmark_gap : float

    Returns
    -------
    Template
    """
    region = np.asarray(region, dtype=bool)
    if region.ndim != 2 or not region.any():
        raise ValueError(f"region must be a non-empty (H, W) bool mask, got shape {region.shape}")
    if spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    h, w = region.shape
    xs = np.arange(spacing / 2, w - 1, spacing)
    ys = np.arange(spacing / 2, h - 1, spacing)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    # keep a grid point only if its whole bilinear footprint lies in the region
    _, inside = bilinear(region.astype(np.float32), pts, mask=region)
    pts = pts[inside]
    lm_idx = None
    if landmarks is not None:
        lm = np.asarray(landmarks, dtype=np.float64).copy()
        if lm.ndim != 2 or lm.shape[1] != 2:
            raise ValueError(f"landmarks must have shape (L, 2), got {lm.shape}")
        # landmarks on the rim of a hole (open mouth, eye openings) can fall just outside the
        # region: snap them to the nearest pixel whose bilinear footprint is inside
        core = region.copy()
        core[:-1, :] &= region[1:, :]
        core[:, :-1] &= core[:, 1:]
        _, ok = bilinear(region.astype(np.float32), lm, mask=region)
        if not ok.all() and core.any():
            from scipy import ndimage

            _, (iy, ix) = ndimage.distance_transform_edt(~core, return_indices=True)
            for j in np.flatnonzero(~ok):
                y = int(np.clip(np.rint(lm[j, 1]), 0, h - 1))
                x = int(np.clip(np.rint(lm[j, 0]), 0, w - 1))
                lm[j] = [ix[y, x] + 0.5, iy[y, x] + 0.5]
            log.warning("%d template landmarks snapped onto the template region (%.1f px at most)",
                        int((~ok).sum()), float(np.abs(lm - np.asarray(landmarks)).max()))
        d = np.sqrt(((pts[:, None, :] - lm[None]) ** 2).sum(-1)).min(1) if len(pts) else np.zeros(0)
        pts = pts[d >= min_landmark_gap * spacing]
        # coincident landmarks (closed-mouth inner lips, snapped rim points) share a vertex
        uniq, inverse = np.unique(np.round(lm, 6), axis=0, return_inverse=True)
        lm_idx = len(pts) + inverse.reshape(-1).astype(np.int64)
        pts = np.concatenate([pts, uniq])
    tri = Delaunay(pts)
    faces = tri.simplices.astype(np.int64)
    # drop triangles leaving the region (concave borders) or spanning holes
    cent = pts[faces].mean(1)
    _, cent_in = bilinear(region.astype(np.float32), cent, mask=region)
    edge = np.linalg.norm(pts[faces] - pts[np.roll(faces, 1, axis=1)], axis=2).max(1)
    keep = cent_in
    if lm_idx is not None:  # a landmark on a concave rim keeps the triangles that reach it
        keep = keep | np.isin(faces, lm_idx).any(axis=1)
    short = edge < 3.0 * spacing
    if lm_idx is not None:
        # a landmark whose every triangle is long (inner lips across an open mouth) keeps its
        # shortest one: a landmark vertex is never dropped
        lm_face = np.isin(faces, lm_idx)
        kept = np.zeros(len(pts), bool)
        kept[faces[keep & short].ravel()] = True
        for v in np.unique(lm_idx[~kept[lm_idx]]):
            cand = np.flatnonzero(lm_face.any(1) & (faces == v).any(1))
            if len(cand):
                short[cand[np.argmin(edge[cand])]] = True
                keep[cand[np.argmin(edge[cand])]] = True
    faces = faces[keep & short]
    faces = _orient_ccw_uv(pts, faces)
    used = np.zeros(len(pts), bool)
    used[faces.ravel()] = True
    if lm_idx is not None and not used[lm_idx].all():
        raise ValueError(f"{int((~used[lm_idx]).sum())} landmarks lie outside the template region")
    # compact: drop unused grid points
    remap = np.cumsum(used) - 1
    pts, faces = pts[used], remap[faces]
    if lm_idx is not None:
        lm_idx = remap[lm_idx]
    log.info("template: %d vertices, %d faces (spacing %.1f px)", len(pts), len(faces), spacing)
    return Template(pixels=pts, faces=faces, landmark_indices=lm_idx, size=(h, w))


def resample(map_xy: np.ndarray, template: Template, images: dict, *, mask: np.ndarray):
    """Sample a scan's UV images at the template vertices through its alignment map.

    Parameters
    ----------
    map_xy : (H, W, 2) float32
        For each reference pixel, the scan pixel it corresponds to (see
        :func:`mmbuild.align.tps.dense_map`).
    template : Template
    images : dict[str, (Hs, Ws, C) array]
        The scan's UV images (e.g. ``{"shape": xyz, "texture": rgb}``).
    mask : (Hs, Ws) bool
        The scan's validity mask.

    Returns
    -------
    values : dict[str, (n, C) float64]
        NaN at missing vertices.
    present : (n,) bool
        Vertices whose sample lies fully inside the scan's mask.
    scan_pixels : (n, 2) float64
        Where each template vertex landed in the scan's UV image.
    """
    if map_xy.shape[:2] != tuple(template.size) or map_xy.shape[2] != 2:
        raise ValueError(f"map_xy must have shape {tuple(template.size) + (2,)}, got {map_xy.shape}")
    src, ok = bilinear(map_xy, template.pixels, mask=np.isfinite(map_xy).all(2))
    present = ok.copy()
    values = {}
    for key, img in images.items():
        v, valid = bilinear(img, src, mask=mask)
        present &= valid
        values[key] = v
    for key in values:
        values[key][~present] = np.nan
    return values, present, src
