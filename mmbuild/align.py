"""Aligning scans' UV images onto one reference layout (TPS on landmarks, then groupwise flow).

For each scan the alignment is a *backward map* ``map_xy`` on the reference
image: ``map_xy[y, x]`` is the position in that scan's UV image that
corresponds to reference pixel ``(x, y)`` (:mod:`mmbuild.tps` conventions).

1. :func:`reference_landmarks` — the reference layout is the mean of the
   scans' landmark pixels (all scans share one :class:`~mmbuild.unwrap.UVLayout`).
2. :func:`tps_map` — Bookstein TPS through the landmark pairs.
3. :func:`groupwise_flow` — the reference appearance is the (masked) mean of
   the warped scans, re-estimated after every round; each round estimates, for
   every scan, the optical flow between its currently warped image (source) and
   that mean (target) and composes it into the scan's map. Scans stream
   through (``load`` callbacks and a map store), so only one scan's images are
   in memory at a time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from mmbuild.flow import compose_maps, estimate_flow
from mmbuild.tps import dense_map, fit_tps, identity_map, warp_image, warp_mask
from mmbuild.unwrap import UVLayout, project

__all__ = ["landmark_pixels", "map_points", "reference_landmarks", "tps_map", "feature_control_points",
           "flow_feature", "FlowRound",
           "anchor_map", "groupwise_flow", "warp_with_map"]

log = logging.getLogger(__name__)


def landmark_pixels(placed_landmarks: np.ndarray, layout: UVLayout, size) -> np.ndarray:
    """Pixel positions of placed landmarks in a UV image.

    Parameters
    ----------
    placed_landmarks : (L, 3) float64
    layout : UVLayout
    size : (int, int)
        ``(H, W)``.

    Returns
    -------
    (L, 2) float64
        ``(x = column, y = row)``.
    """
    c = project(np.asarray(placed_landmarks, dtype=np.float64), layout.projection)
    return layout.uv_to_pixel(layout.to_uv(c), size)


def map_points(map_xy: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Where reference pixels land in a scan: ``map_xy`` sampled (bilinearly) at ``points``.

    Parameters
    ----------
    map_xy : (H, W, 2) float32
        Backward map, reference pixel -> scan pixel.
    points : (p, 2) float64
        ``(x, y)`` reference pixels.

    Returns
    -------
    (p, 2) float64
        ``(x, y)`` scan pixels.
    """
    from scipy.ndimage import map_coordinates

    m = np.asarray(map_xy)
    p = np.asarray(points, dtype=np.float64)
    if m.ndim != 3 or m.shape[2] != 2:
        raise ValueError(f"map_xy must have shape (H, W, 2), got {m.shape}")
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (p, 2), got {p.shape}")
    rc = np.stack([p[:, 1], p[:, 0]])
    return np.stack([map_coordinates(m[:, :, c].astype(np.float64), rc, order=1, mode="nearest")
                     for c in (0, 1)], axis=1)


def reference_landmarks(landmark_pixels_all: np.ndarray) -> np.ndarray:
    """The reference layout's landmarks: the mean over scans.

    Parameters
    ----------
    landmark_pixels_all : (N, L, 2) float64

    Returns
    -------
    (L, 2) float64
    """
    a = np.asarray(landmark_pixels_all, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 2 or a.shape[0] < 1:
        raise ValueError(f"landmark_pixels_all must have shape (N, L, 2), got {a.shape}")
    return a.mean(axis=0)


def tps_map(scan_pixels: np.ndarray, ref_pixels: np.ndarray, size, *, regularisation: float = 0.0,
            stride: int = 8, extra: tuple | None = None, extra_regularisation: float = 4.0) -> np.ndarray:
    """Dense backward map (reference pixel -> scan pixel) of the landmark TPS.

    Parameters
    ----------
    scan_pixels, ref_pixels : (L, 2) float64
    size : (int, int)
    regularisation : float
    stride : int
    extra : (scan (q, 2), ref (q, 2)) float64, optional
        Further control points, e.g. texture feature matches
        (:func:`feature_control_points`). Landmarks closer than 6 px to one of them
        (in the reference image) are left out: the matches are the finer evidence.
    extra_regularisation : float
        TPS smoothing λ (px²) used when ``extra`` is given, so a few wrong matches
        bend the spline instead of folding it.

    Returns
    -------
    (H, W, 2) float32
    """
    src, dst = np.asarray(ref_pixels, np.float64), np.asarray(scan_pixels, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        raise ValueError(f"scan_pixels and ref_pixels must both have shape (L, 2), got {dst.shape} and {src.shape}")
    if extra is not None and len(extra[0]):
        e_scan, e_ref = (np.asarray(a, np.float64) for a in extra)
        if e_scan.shape != e_ref.shape or e_scan.ndim != 2 or e_scan.shape[1] != 2:
            raise ValueError(f"extra must be two (q, 2) arrays, got {e_scan.shape} and {e_ref.shape}")
        from scipy.spatial import cKDTree

        far = cKDTree(e_ref).query(src)[0] > 6.0
        src = np.concatenate([src[far], e_ref])
        dst = np.concatenate([dst[far], e_scan])
        regularisation = max(regularisation, extra_regularisation)
    try:
        tps = fit_tps(src, dst, regularisation=regularisation)
    except ValueError as exc:
        if "coincide" not in str(exc) or regularisation > 0:
            raise
        # coincident reference landmarks (e.g. closed-mouth inner lips): a slightly smoothing
        # spline averages the scan's points there instead of failing the build
        log.warning("coincident reference landmarks: TPS with regularisation 1e-3 (%s)", exc)
        tps = fit_tps(src, dst, regularisation=1e-3)
    return dense_map(tps, size, stride=stride)


def feature_control_points(scan_pixels: np.ndarray, partner_pixels: np.ndarray, partner_landmarks: np.ndarray,
                           ref_pixels: np.ndarray, *, cell: float = 8.0, mask: np.ndarray | None = None):
    """Feature matches with a landmarked partner scan as TPS control points in the reference image.

    The partner's end of each match is carried into the reference image by the
    partner's own landmark TPS (partner pixel -> reference pixel), then the matches
    are thinned to the one nearest the centre of each ``cell`` x ``cell`` block of
    the reference image (thousands of SIFT matches would make the TPS solve slow
    and add nothing a block apart).

    Parameters
    ----------
    scan_pixels, partner_pixels : (p, 2) float64
        Matched ``(x, y)`` positions in the scan's and the partner's UV images
        (:class:`mmbuild.matches.FeatureMatches` ``pix_1``, ``pix_2``).
    partner_landmarks : (L, 2) float64
        The partner's landmark pixels.
    ref_pixels : (L, 2) float64
        The reference layout's landmark pixels.
    cell : float
        Thinning block size (px).
    mask : (H, W) bool, optional
        Reference pixels where control points may lie.

    Returns
    -------
    scan : (q, 2) float64
    ref : (q, 2) float64
    """
    a = np.asarray(scan_pixels, np.float64).reshape(-1, 2)
    b = np.asarray(partner_pixels, np.float64).reshape(-1, 2)
    if a.shape != b.shape:
        raise ValueError(f"scan_pixels and partner_pixels must have the same shape, got {a.shape} and {b.shape}")
    if len(a) == 0:
        return a.copy(), b.copy()
    to_ref = fit_tps(np.asarray(partner_landmarks, np.float64), np.asarray(ref_pixels, np.float64))
    r = to_ref(b)
    if mask is not None:
        h, w = mask.shape
        ij = np.round(r).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w) & (ij[:, 1] < h)
        inside[inside] = mask[ij[inside, 1], ij[inside, 0]]
        a, r = a[inside], r[inside]
    cells = np.floor(r / cell).astype(np.int64)
    off = np.linalg.norm(r - (cells + 0.5) * cell, axis=1)
    order = np.lexsort((off, cells[:, 1], cells[:, 0]))
    c = cells[order]
    first = np.ones(len(order), bool)
    first[1:] = np.any(c[1:] != c[:-1], axis=1)
    keep = order[first]
    return a[keep], r[keep]


def flow_feature(texture: np.ndarray | None, normals: np.ndarray | None, *,
                 channels=("texture",), curvature: np.ndarray | None = None) -> np.ndarray:
    """The image optical flow is estimated on.

    Parameters
    ----------
    texture : (H, W, C) float32 or None
    normals : (H, W, 3) float32 or None
    channels : tuple of {"texture", "normals", "curvature"}
        ``"texture"``: luminance; ``"normals"``: the normal's x and y components;
        ``"curvature"``: ``tanh(15 mm · H)`` of the mean curvature ``H`` — shape
        detail where texture has none, and unlike normals invariant to the
        residual head rotation between scans.
    curvature : (H, W) float32, optional
        Mean curvature image (1/mm), needed for ``"curvature"``.

    Returns
    -------
    (H, W, K) float32
        NaN where the scan has no data.
    """
    parts = []
    for ch in channels:
        if ch == "texture":
            if texture is None:
                raise ValueError("flow channel 'texture' needs a texture")
            t = texture[:, :, :3]
            lum = t[:, :, 0] * 0.299 + t[:, :, 1] * 0.587 + t[:, :, 2] * 0.114 if t.shape[2] == 3 else t[:, :, 0]
            parts.append(lum)
        elif ch == "normals":
            if normals is None:
                raise ValueError("flow channel 'normals' needs normals")
            parts.extend([0.5 + 0.5 * normals[:, :, 0], 0.5 + 0.5 * normals[:, :, 1]])
        elif ch == "curvature":
            if curvature is None:
                raise ValueError("flow channel 'curvature' needs a mean-curvature image")
            parts.append(0.5 + 0.5 * np.tanh(15.0 * curvature))
        else:
            raise ValueError(f"unknown flow channel {ch!r} (use 'texture', 'normals' or 'curvature')")
    return np.stack(parts, axis=2).astype(np.float32)


def warp_with_map(image: np.ndarray, mask: np.ndarray, map_xy: np.ndarray):
    """Warp a scan image (and its mask) onto the reference through ``map_xy``.

    Returns
    -------
    warped : (H, W[, C]) float32 (NaN outside the mask)
    warped_mask : (H, W) bool
    """
    return (warp_image(image, map_xy, mask=mask),
            warp_mask(mask, map_xy))


@dataclass(frozen=True)
class FlowRound:
    """Statistics of one groupwise flow round.

    Attributes
    ----------
    round : int
    mean_flow_px : float
        Mean flow magnitude over scans and valid pixels (how much the maps moved).
    residual : float
        Mean absolute difference between the warped scans and the reference
        before this round's flow.
    """

    round: int
    mean_flow_px: float
    residual: float


def _resize_flow(flow: np.ndarray, size) -> np.ndarray:
    h, w = size
    sy, sx = h / flow.shape[0], w / flow.shape[1]
    up = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
    up[:, :, 0] *= sx
    up[:, :, 1] *= sy
    return up


def anchor_map(map_xy: np.ndarray, ref_pixels: np.ndarray, scan_pixels: np.ndarray, *,
               regularisation: float = 1.0) -> np.ndarray:
    """Correct a map so the reference landmarks land exactly on the scan's landmarks again.

    The residual ``map(ref_l) - scan_l`` at the landmarks is interpolated by a TPS over
    the reference image and subtracted: the flow keeps its detail between landmarks but
    cannot drag the landmarks (or slide the whole scan) away from where they were placed.

    Parameters
    ----------
    map_xy : (H, W, 2) float32
    ref_pixels, scan_pixels : (L, 2) float64

    Returns
    -------
    (H, W, 2) float32
    """
    h, w = map_xy.shape[:2]
    resid = map_points(map_xy, ref_pixels) - scan_pixels
    tps = fit_tps(ref_pixels, ref_pixels + resid, regularisation=regularisation)
    disp = dense_map(tps, (h, w)) - identity_map((h, w))
    return (map_xy - disp).astype(np.float32)


def groupwise_flow(n_scans: int, load: Callable[[int], tuple], get_map: Callable[[int], np.ndarray],
                   put_map: Callable[[int, np.ndarray], None], *, rounds: int = 3,
                   min_coverage: float = 0.5, scale: float = 1.0, flow_kwargs: dict | None = None,
                   anchors: tuple | None = None, target_scans=None, target_rounds: int | None = None,
                   progress: Callable | None = None) -> list:
    """Groupwise optical-flow refinement of every scan's map.

    Parameters
    ----------
    n_scans : int
    load : callable ``i -> (feature (Hs, Ws, K) float32, mask (Hs, Ws) bool)``
        The scan's flow feature image (see :func:`flow_feature`) and mask.
    get_map, put_map : callables
        Read / replace scan ``i``'s current map ``(H, W, 2) float32``.
    rounds : int
        Reference re-estimations (each costs one flow per scan).
    min_coverage : float
        Reference pixels valid in fewer than this fraction of scans are masked out.
    scale : float
        Estimate flow at this fraction of the reference resolution (then upsample).
    flow_kwargs : dict, optional
        Passed to :func:`mmbuild.flow.estimate_flow`.
    anchors : (ref_pixels (L, 2), scan_pixels (N, L, 2), trusted (N,) bool), optional
        Landmarks the maps must keep (see :func:`anchor_map`), applied after every round
        to the scans whose landmarks are ``trusted`` (hand-placed; landmarks estimated by
        functional maps are left free for the flow to correct).
    target_scans : (N,) bool, optional
        Scans whose warped images form the reference appearance (default: all). With
        hand-landmarked scans among functional-map-landmarked ones, the mean of the
        landmarked scans is a sharp, well-placed target where the mean of all is blurred
        by the less accurate landmarks.
    target_rounds : int, optional
        Use ``target_scans`` for the first this many rounds only, then all scans
        (default: every round).
    progress : callable, optional
        Wraps an iterable (e.g. a tqdm factory) for progress reporting.

    Returns
    -------
    list of FlowRound
    """
    flow_kwargs = dict(flow_kwargs or {})
    wrap = progress or (lambda it, **_: it)
    history = []
    if target_scans is not None:
        target_scans = np.asarray(target_scans, dtype=bool)
        if target_scans.shape != (n_scans,) or not target_scans.any():
            raise ValueError(f"target_scans must be a (n_scans,) = ({n_scans},) bool array with at least one "
                             f"True, got shape {target_scans.shape}")
    for r in range(rounds):
        # 1. the reference: masked mean of the currently warped scans (streamed)
        acc = cnt = None
        use = (np.ones(n_scans, bool) if target_scans is None or (target_rounds is not None and r >= target_rounds)
               else target_scans)
        for i in wrap([i for i in range(n_scans) if use[i]], desc=f"flow {r + 1}/{rounds}: mean"):
            feat, mask = load(i)
            warped, wmask = warp_with_map(feat, mask, get_map(i))
            if acc is None:
                acc = np.zeros(warped.shape, np.float64)
                cnt = np.zeros(wmask.shape, np.float64)
            acc[wmask] += warped[wmask]
            cnt += wmask
        ref_mask = cnt >= max(1.0, min_coverage * int(use.sum()))
        ref = np.where(ref_mask[..., None], acc / np.maximum(cnt, 1)[..., None], 0).astype(np.float32)
        # 2. every scan's flow against the reference
        total_flow, total_res, n_px = 0.0, 0.0, 0
        for i in wrap(range(n_scans), desc=f"flow {r + 1}/{rounds}: align"):
            feat, mask = load(i)
            m = get_map(i)
            warped, wmask = warp_with_map(feat, mask, m)
            both = wmask & ref_mask
            if not both.any():
                log.warning("scan %d does not overlap the reference; its map is unchanged", i)
                continue
            total_res += float(np.abs(warped[both] - ref[both]).mean()) * both.sum()
            flow = _flow_at_scale(ref, warped, ref_mask, wmask, scale, flow_kwargs)
            new = compose_maps(m, flow)
            if anchors is not None and anchors[2][i]:
                new = anchor_map(new, anchors[0], anchors[1][i])
            put_map(i, new)
            mag = np.linalg.norm(flow, axis=2)[both]
            total_flow += float(mag.sum())
            n_px += int(both.sum())
        stats = FlowRound(r, total_flow / max(n_px, 1), total_res / max(n_px, 1))
        log.info("flow round %d: mean flow %.3f px, residual %.4f", r, stats.mean_flow_px, stats.residual)
        history.append(stats)
    return history


def _flow_at_scale(ref, src, ref_mask, src_mask, scale, flow_kwargs):
    """:func:`estimate_flow` of ``src`` onto ``ref``, estimated at ``scale`` of the resolution."""
    if scale == 1.0:
        return estimate_flow(ref, src, mask=ref_mask, source_mask=src_mask, **flow_kwargs)
    h, w = ref.shape[:2]
    sz = (max(8, int(round(w * scale))), max(8, int(round(h * scale))))

    def small(a, nearest=False):
        return cv2.resize(a, sz, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)

    flow = estimate_flow(small(ref), small(np.nan_to_num(src)), mask=small(ref_mask.astype(np.uint8), True) > 0,
                         source_mask=small(src_mask.astype(np.uint8), True) > 0, **flow_kwargs)
    return _resize_flow(flow, ref.shape[:2])
