"""Skin-detail agreement between aligned scans: whether the scans' fine texture (pores, spots,
freckles) corresponds once aligned, which it does between one person's scans and not between
different people's; the alignment stage runs the groupwise flow only where it does.

The detail is a band-pass of the luminance (difference of masked Gaussians at ``sigma`` and
``4 sigma`` px), warped by each scan's current map.
"""

from __future__ import annotations

from typing import Callable

import cv2
import numpy as np

from mmbuild.align.groupwise import warp_with_map

__all__ = ["texture_agreement", "pairwise_texture_agreement", "same_skin_groups"]


def _masked_blur(img: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    v = valid.astype(np.float32)
    num = cv2.GaussianBlur(np.where(valid, img, 0).astype(np.float32), (0, 0), sigma)
    den = cv2.GaussianBlur(v, (0, 0), sigma)
    return num / np.maximum(den, 1e-6)


def _detail(lum: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """Band-pass of a luminance image (difference of masked Gaussians at sigma and 4 sigma)."""
    fine = _masked_blur(lum, valid, sigma)
    coarse = _masked_blur(lum, valid, 4.0 * sigma)
    return np.where(valid, fine - coarse, 0.0).astype(np.float32)


def _warped_details(n_scans: int, load, get_map, sigma: float, stride: int = 1):
    """Every scan's luminance detail (:func:`_detail`) warped by its map, and where it is valid
    (every ``stride``-th reference pixel)."""
    details, masks = [], []
    for i in range(n_scans):
        tex, mask = load(i)
        t = tex[:, :, :3]
        lum = (t[:, :, 0] * 0.299 + t[:, :, 1] * 0.587 + t[:, :, 2] * 0.114) if t.shape[2] == 3 else t[:, :, 0]
        w, wm = warp_with_map(lum.astype(np.float32), mask, get_map(i))
        details.append(_detail(np.nan_to_num(w), wm, sigma)[::stride, ::stride])
        masks.append(wm[::stride, ::stride])
    return details, masks


def pairwise_texture_agreement(n_scans: int, load: Callable[[int], tuple], get_map: Callable[[int], np.ndarray], *,
                               sigma: float = 1.0, stride: int = 2, exclude: np.ndarray | None = None,
                               min_pixels: int = 2000, max_values: int = 20_000_000) -> np.ndarray:
    """Skin-detail agreement of every pair of scans once aligned (are they one person?).

    As :func:`texture_agreement`, but scan against scan: the normalised correlation of the two
    scans' band-pass luminance detail over the reference pixels both cover. Between two scans
    of one person (other expressions, other remeshing) it is clearly positive even where their
    maps are still a few pixels apart, between different people about 0.

    Parameters
    ----------
    n_scans : int
    load : callable ``i -> (texture (Hs, Ws, C) float32, mask (Hs, Ws) bool)``
    get_map : callable ``i -> (H, W, 2) float32``
    sigma : float
        Detail scale (px): the difference of Gaussians at ``sigma`` and ``4 sigma``.
    stride : int
        Every ``stride``-th reference pixel is compared (at least; see ``max_values``).
    exclude : (H, W) bool, optional
        Reference pixels left out (structure every person shares: brows, lash lines, lips).
    min_pixels : int
        Pairs sharing fewer compared pixels get NaN.
    max_values : int
        Bound on scans x compared pixels (memory: a few float32 arrays of this size): the
        stride grows with the number of scans.

    Returns
    -------
    (N, N) float64
        Symmetric; the diagonal is 1.
    """
    h, w = np.asarray(get_map(0)).shape[:2]
    stride = max(int(stride), int(np.ceil(np.sqrt(n_scans * h * w / max(int(max_values), 1)))))
    details, masks = _warped_details(n_scans, load, get_map, sigma, stride)
    keep = np.ones_like(masks[0]) if exclude is None else ~np.asarray(exclude, bool)[::stride, ::stride]
    M = np.stack([m & keep for m in masks]).reshape(n_scans, -1).astype(np.float32)
    D = np.stack(details).reshape(n_scans, -1).astype(np.float32) * M
    D2 = D * D
    num = (D @ D.T).astype(np.float64)
    den = np.sqrt((D2 @ M.T).astype(np.float64) * (M @ D2.T))
    shared = (M @ M.T).astype(np.float64)
    out = np.where((den > 0) & (shared >= min_pixels), num / np.where(den > 0, den, 1.0), np.nan)
    np.fill_diagonal(out, 1.0)
    return out


def same_skin_groups(agreement: np.ndarray, threshold: float) -> list:
    """Groups of scans of one person: the connected components of the pairs whose skin-detail
    agreement (:func:`pairwise_texture_agreement`) reaches ``threshold``; only groups of two or
    more, each sorted.

    Parameters
    ----------
    agreement : (N, N) float64
    threshold : float

    Returns
    -------
    list of list of int
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    A = np.asarray(agreement, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"agreement must be square (N, N), got {A.shape}")
    link = np.nan_to_num(A, nan=-1.0) >= threshold
    np.fill_diagonal(link, False)
    _, label = connected_components(sp.csr_matrix(link | link.T), directed=False)
    groups = [sorted(np.flatnonzero(label == c).tolist()) for c in np.unique(label)]
    return [g for g in groups if len(g) >= 2]


def texture_agreement(n_scans: int, load: Callable[[int], tuple], get_map: Callable[[int], np.ndarray], *,
                      sigma: float = 1.0, erode: int = 4, exclude: np.ndarray | None = None) -> np.ndarray:
    """How well each scan's skin detail matches the others' once aligned (is it one person?).

    Skin detail (pores, spots, moles) corresponds between scans of one person and not at
    all between people, so optical flow on texture helps the one and misleads the other.
    For every scan, the normalised correlation of its texture's band-pass detail (difference
    of Gaussians at ``sigma`` and ``4 sigma`` px), warped by its current map, with the mean
    detail of all *other* scans, over the pixels every scan covers: about 0 between
    different people's skins, clearly positive within one person.

    Parameters
    ----------
    n_scans : int
    load : callable ``i -> (texture (Hs, Ws, C) float32, mask (Hs, Ws) bool)``
    get_map : callable ``i -> (H, W, 2) float32``
    sigma : float
    erode : int
        Pixels trimmed from the common region's border.
    exclude : (H, W) bool, optional
        Reference pixels left out, e.g. around the landmarks, where brows, lash lines and
        lips are structure every person shares.

    Returns
    -------
    (N,) float64
        Correlations in [-1, 1] (NaN for a scan with too little common area).
    """
    details, masks = _warped_details(n_scans, load, get_map, sigma)
    common = np.logical_and.reduce(masks)
    if erode:
        common = cv2.erode(common.astype(np.uint8), np.ones((2 * erode + 1, 2 * erode + 1), np.uint8)) > 0
    if exclude is not None:
        common &= ~np.asarray(exclude, bool)
    out = np.full(n_scans, np.nan)
    if common.sum() < 256 or n_scans < 2:
        return out
    D = np.stack([d[common] for d in details]).astype(np.float64)
    D -= D.mean(1, keepdims=True)
    total = D.sum(0)
    for i in range(n_scans):
        other = (total - D[i]) / (n_scans - 1)
        den = np.linalg.norm(D[i]) * np.linalg.norm(other)
        out[i] = float(D[i] @ other / den) if den > 0 else np.nan
    return out
