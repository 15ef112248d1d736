"""Aligning scans' UV images onto one reference layout (TPS on landmarks, then groupwise flow).

For each scan the alignment is a *backward map* ``map_xy`` on the reference
image: ``map_xy[y, x]`` is the position in that scan's UV image that
corresponds to reference pixel ``(x, y)`` (:mod:`mmbuild.align.tps` conventions).

1. :func:`reference_landmarks` — the reference layout is the mean of the
   scans' landmark pixels (all scans share one :class:`~mmbuild.uv.layout.UVLayout`).
2. :func:`tps_map` — Bookstein TPS through the landmark pairs.
3. :func:`groupwise_flow` — the reference appearance is the (masked) mean of
   the warped scans, re-estimated after every round; each round estimates, for
   every scan, the optical flow between its currently warped image (source) and
   that mean (target) and composes it into the scan's map. Scans stream
   through (``load`` callbacks and a map store), so only one scan's images are
   in memory at a time. Where no landmark anchors the flow, ``split_half``
   damps each scan's flow by how well two halves of the group agree on it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import partial
from typing import Callable

import cv2
import numpy as np

from mmbuild.align.flow import compose_maps, estimate_flow
from mmbuild.align.tps import dense_map, fit_tps
from mmbuild.align.warps import identity_map, keep_where, warp_image, warp_mask
from mmbuild.engine import LocalEngine
from mmbuild.uv.layout import UVLayout

__all__ = ["landmark_pixels", "map_points", "reference_landmarks", "tps_map", "feature_control_points",
           "flow_feature", "FlowRound",
           "anchor_map", "groupwise_flow", "warp_with_map", "LandmarkNoise", "pixels_per_mm",
           "estimate_landmark_noise", "consensus_landmarks", "AlignResult", "TPSFailure", "align_scans",
           "local_residual"]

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
    c = layout.project(np.asarray(placed_landmarks, dtype=np.float64))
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


def tps_map(scan_pixels: np.ndarray, ref_pixels: np.ndarray, size, *, regularisation=0.0,
            stride: int = 8, extra: tuple | None = None, extra_regularisation: float = 4.0) -> np.ndarray:
    """Dense backward map (reference pixel -> scan pixel) of the landmark TPS.

    Parameters
    ----------
    scan_pixels, ref_pixels : (L, 2) float64
    size : (int, int)
    regularisation : float or (L,) float
        TPS smoothing λ (px²), one for all landmarks or one each.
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
        lam = np.broadcast_to(np.asarray(regularisation, np.float64), (len(src),))
        src = np.concatenate([src[far], e_ref])
        dst = np.concatenate([dst[far], e_scan])
        regularisation = np.concatenate([np.maximum(lam[far], extra_regularisation),
                                         np.full(len(e_ref), float(extra_regularisation))])
    try:
        tps = fit_tps(src, dst, regularisation=regularisation)
    except ValueError as exc:
        if "coincide" not in str(exc) or np.max(regularisation) > 0:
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
        (:class:`mmbuild.correspond.matches.FeatureMatches` ``pix_1``, ``pix_2``).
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
    reliability : float
        Split-half rounds only (:func:`groupwise_flow`'s ``split_half``): the mean over the
        scans of the gain their flows were shrunk by (1: the two halves agree; NaN otherwise).
    """

    round: int
    mean_flow_px: float
    residual: float
    reliability: float = float("nan")


def _resize_flow(flow: np.ndarray, size) -> np.ndarray:
    h, w = size
    sy, sx = h / flow.shape[0], w / flow.shape[1]
    up = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
    up[:, :, 0] *= sx
    up[:, :, 1] *= sy
    return up


def anchor_map(map_xy: np.ndarray, ref_pixels: np.ndarray, scan_pixels: np.ndarray, *,
               regularisation: float = 1.0, strength: float = 1.0) -> np.ndarray:
    """Correct a map so the reference landmarks land exactly on the scan's landmarks again.

    The residual ``map(ref_l) - scan_l`` at the landmarks is interpolated by a TPS over
    the reference image and subtracted: the flow keeps its detail between landmarks but
    cannot drag the landmarks (or slide the whole scan) away from where they were placed.

    Parameters
    ----------
    map_xy : (H, W, 2) float32
    ref_pixels, scan_pixels : (L, 2) float64
    regularisation : float
        TPS smoothing of the correction (px²).
    strength : float
        Fraction of the residual removed: 1 = the landmarks are kept exactly; less for
        landmarks no more reliable than the flow (see :func:`anchor_strength`).

    Returns
    -------
    (H, W, 2) float32
    """
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"strength must be in [0, 1], got {strength}")
    if strength == 0.0:
        return np.asarray(map_xy, np.float32).copy()
    h, w = map_xy.shape[:2]
    resid = map_points(map_xy, ref_pixels) - scan_pixels
    tps = fit_tps(ref_pixels, ref_pixels + resid, regularisation=regularisation)
    disp = dense_map(tps, (h, w)) - identity_map((h, w))
    return (map_xy - strength * disp).astype(np.float32)


def groupwise_flow(n_scans: int, load: Callable[[int], tuple], get_map: Callable[[int], np.ndarray],
                   put_map: Callable[[int, np.ndarray], None], *, rounds: int = 3,
                   min_coverage: float = 0.5, scale: float = 1.0, flow_kwargs: dict | None = None,
                   anchors: tuple | None = None, target_scans=None, target_rounds: int | None = None,
                   split_half: bool = False, progress: Callable | None = None, engine=None) -> list:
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
        Passed to :func:`mmbuild.align.flow.estimate_flow`.
    anchors : (ref_pixels (L, 2), scan_pixels (N, L, 2), trusted (N,) bool[, strength]), optional
        Landmarks the maps must keep (see :func:`anchor_map`), applied after every round
        to the scans whose landmarks are ``trusted`` (hand-placed; landmarks estimated by
        functional maps are left free for the flow to correct); ``strength`` (default 1):
        the fraction of the departure removed, for noisy landmarks.
    target_scans : (N,) bool, optional
        Scans whose warped images form the reference appearance (default: all). With
        hand-landmarked scans among functional-map-landmarked ones, the mean of the
        landmarked scans is a sharp, well-placed target where the mean of all is blurred
        by the less accurate landmarks.
    target_rounds : int, optional
        Use ``target_scans`` for the first this many rounds only, then all scans
        (default: every round).
    split_half : bool
        For flows that no landmark anchors: each scan flows onto the means of two halves of
        the *other* scans (split by index parity, the scan left out of its own half); it
        moves by the average of the two flows times ``w = max(0, P - D) / P``, ``P`` the
        mean power of that average and ``D`` of half the two flows' difference, less the
        part of it common to all scans (the halves' own offset; unbiased by ``n / (n - 1)``):
        the Wiener gain of the flow against the noise the halves disagree by. Content that
        does not correspond between the scans (different people's skin) flows differently
        onto the two halves and is damped, where composed rounds would add it up. Two flows
        per scan and round, and the round's flows at the flow's scale held until the gains
        are known; used with 4 or more scans and no ``target_scans``, else ignored.
    progress : callable, optional
        Wraps an iterable (e.g. a tqdm factory) for progress reporting.
    engine : mmbuild.engine.LocalEngine or DaskEngine, optional
        Where the per-scan work runs (default: here, in order); the mean is a sum of
        per-scan partial sums, the flow one task per scan. On a cluster ``load``,
        ``get_map`` and ``put_map`` run on the workers.

    Returns
    -------
    list of FlowRound
    """
    flow_kwargs = dict(flow_kwargs or {})
    eng = engine or LocalEngine(progress)
    history = []
    if target_scans is not None:
        target_scans = np.asarray(target_scans, dtype=bool)
        if target_scans.shape != (n_scans,) or not target_scans.any():
            raise ValueError(f"target_scans must be a (n_scans,) = ({n_scans},) bool array with at least one "
                             f"True, got shape {target_scans.shape}")
    # In this process (and below full resolution) the mean's warps are kept at the flow's
    # resolution for the flow of the same round, whose map is the same: one warp per scan and
    # round instead of two (about 1.4 MB per scan at 1024² and scale 0.25). On a cluster every
    # task warps its own.
    kept = {} if isinstance(eng, LocalEngine) and scale < 1.0 else None
    halves = split_half and target_scans is None and n_scans >= 4
    for r in range(rounds):
        if halves:
            history.append(_split_half_round(r, rounds, n_scans, load, get_map, put_map, min_coverage, scale,
                                             flow_kwargs, eng))
            continue
        # 1. the reference: masked mean of the currently warped scans (a sum of per-scan parts)
        use = (np.ones(n_scans, bool) if target_scans is None or (target_rounds is not None and r >= target_rounds)
               else target_scans)
        if kept is not None:
            kept.clear()
        acc, cnt = eng.total(partial(_warped_sum, load, get_map, scale, None if kept is None else kept.__setitem__),
                             [i for i in range(n_scans) if use[i]], desc=f"flow {r + 1}/{rounds}: mean")
        ref, ref_mask = _mean_of(acc, cnt, min_coverage * int(use.sum()))
        # 2. every scan's flow against the reference (a task per scan)
        total_flow, total_res, n_px, n_small = 0.0, 0.0, 0, 0
        step = partial(_flow_scan, load, get_map, put_map, _FlowTarget.of(ref, ref_mask, scale), flow_kwargs, anchors,
                       None if kept is None else kept.pop)
        for part in eng.map(step, range(n_scans), desc=f"flow {r + 1}/{rounds}: align"):
            if part is None:
                continue
            total_res += part[0]
            total_flow += part[1]
            n_px += part[2]
            n_small += part[3]
        stats = FlowRound(r, total_flow / max(n_px, 1), total_res / max(n_small, 1))
        log.info("flow round %d: mean flow %.3f px, residual %.4f", r, stats.mean_flow_px, stats.residual)
        history.append(stats)
    return history


def _split_half_round(r, rounds, n, load, get_map, put_map, min_coverage, scale, flow_kwargs, eng) -> FlowRound:
    """One round of :func:`groupwise_flow` with ``split_half``: the half means, every scan's two
    flows, their gains, then the maps."""
    odd = np.arange(n) % 2 == 1
    sums = tuple(eng.total(partial(_warped_sum, load, get_map, scale, None), [int(i) for i in np.flatnonzero(odd == h)],
                           desc=f"flow {r + 1}/{rounds}: half means") for h in (False, True))
    sizes = (int((~odd).sum()), int(odd.sum()))
    got = eng.map(partial(_split_half_flows, load, get_map, sums, sizes, min_coverage, scale, flow_kwargs), range(n),
                  desc=f"flow {r + 1}/{rounds}: flows")
    for i in range(n):
        if got[i] is None:
            log.warning("scan %d does not overlap the half means; its map is unchanged", i)
    done = [i for i in range(n) if got[i] is not None]
    if not done:
        return FlowRound(r, 0.0, 0.0, 0.0)
    # the halves' own offset is common to every scan's two flows (one half sits elsewhere than the
    # other, as a whole): not noise
    common = sum(np.where(got[i][2][..., None], got[i][1], 0) for i in done)
    common /= np.maximum(sum(got[i][2] for i in done), 1)[..., None]
    gains, moves, items = [], [], []
    unbias = len(done) / max(len(done) - 1, 1)  # the common part was estimated from these same scans
    for i in done:
        mean, diff, ok, _ = got[i]
        power, noise = float(np.square(mean)[ok].mean()), unbias * float(np.square(diff - common)[ok].mean())
        gains.append(max(0.0, power - noise) / power if power > 0 else 0.0)
        flow = (mean * gains[-1]).astype(np.float32)
        moves.append(float(np.hypot(flow[..., 0], flow[..., 1])[ok].mean()) / scale)
        items.append((i, flow))
    eng.map(partial(_compose_flow, get_map, put_map, scale), items, desc=f"flow {r + 1}/{rounds}: maps")
    px = np.array([got[i][2].sum() for i in done], float)
    stats = FlowRound(r, float(np.average(moves, weights=px)),
                      float(sum(got[i][3] for i in done) / px.sum()), float(np.mean(gains)))
    log.info("flow round %d (split halves): mean flow %.3f px, residual %.4f, reliability %.2f (least %.2f)", r,
             stats.mean_flow_px, stats.residual, stats.reliability, min(gains))
    return stats


def _mean_of(acc, cnt, least):
    """The masked mean image (float32) of sums ``acc`` over counts ``cnt``, and its mask."""
    valid = cnt >= max(1.0, least)
    return np.where(valid[..., None], acc / np.maximum(cnt, 1)[..., None], 0).astype(np.float32), valid


def _split_half_flows(load, get_map, sums, sizes, min_coverage, scale, flow_kwargs, i):
    """Scan ``i``'s flows onto the two half means, itself left out of its own (at the flow's scale).

    Returns
    -------
    (mean of the two flows, half their difference (even half minus odd), pixels both cover
    (bool), residual sum against the mean of the half means), or None when the scan misses them.
    """
    feat, mask = load(i)
    warped, wmask = warp_with_map(feat, mask, get_map(i))
    src = _FlowSource.of(warped, wmask, scale)
    flows, refs, ok = [], [], src.small_mask.copy()
    for h in (0, 1):
        acc, cnt, k = sums[h][0], sums[h][1], sizes[h]
        if h == i % 2:  # the scan itself left out
            acc, cnt, k = acc - keep_where(warped, wmask, 0.0), cnt - wmask, k - 1
        target = _FlowTarget.of(*_mean_of(acc, cnt, min_coverage * k), scale)
        flows.append(estimate_flow(target.image, src.image, mask=target.small_mask, source_mask=src.small_mask,
                                   **flow_kwargs))
        refs.append(target.image)
        ok &= target.small_mask
    if not ok.any():
        return None
    res = cv2.norm(src.image, 0.5 * (refs[0] + refs[1]), cv2.NORM_L1, mask=ok.view(np.uint8)) / src.image.shape[2]
    return 0.5 * (flows[0] + flows[1]), 0.5 * (flows[0] - flows[1]), ok, res


def _compose_flow(get_map, put_map, scale, item):
    """Composes the flow (at the flow's scale) of ``item = (i, flow)`` into scan ``i``'s map."""
    i, flow = item
    m = get_map(i)
    put_map(i, compose_maps(m, _resize_flow(flow, m.shape[:2]) if scale != 1.0 else flow))


def _warped_sum(load, get_map, scale, keep, i):
    """Scan ``i``'s part of the reference mean: its warped feature where valid (float64,
    0 elsewhere) and its warped mask; ``keep(i, _FlowSource)``, when given, keeps what the
    round's flow needs of the warp."""
    feat, mask = load(i)
    warped, wmask = warp_with_map(feat, mask, get_map(i))
    if keep is not None:
        keep(i, _FlowSource.of(warped, wmask, scale))
    acc = keep_where(warped, wmask, 0.0).astype(np.float64)
    return acc, wmask.astype(np.float64)


def _at_scale(a: np.ndarray, scale: float, nearest: bool = False) -> np.ndarray:
    """An image at ``scale`` of its size (area averaging; nearest for masks)."""
    h, w = a.shape[:2]
    sz = (max(8, int(round(w * scale))), max(8, int(round(h * scale))))
    out = cv2.resize(a, sz, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)
    return out[..., None] if a.ndim == 3 and out.ndim == 2 else out  # OpenCV drops a single channel


@dataclass(frozen=True)
class _FlowTarget:
    """The round's reference at full size (``mask``: (H, W) bool) and at the flow's scale."""

    mask: np.ndarray
    image: np.ndarray
    small_mask: np.ndarray
    scale: float

    @classmethod
    def of(cls, ref: np.ndarray, ref_mask: np.ndarray, scale: float) -> "_FlowTarget":
        if scale == 1.0:
            return cls(ref_mask, ref, ref_mask, scale)
        return cls(ref_mask, _at_scale(ref, scale), _at_scale(ref_mask.astype(np.uint8), scale, True) > 0, scale)


@dataclass(frozen=True)
class _FlowSource:
    """A scan's warped feature as the flow takes it: at the flow's scale (NaN-free below full
    size), its mask there, and its full-size mask packed into bits."""

    image: np.ndarray
    small_mask: np.ndarray
    mask_bits: np.ndarray
    shape: tuple

    @classmethod
    def of(cls, warped: np.ndarray, wmask: np.ndarray, scale: float) -> "_FlowSource":
        bits = np.packbits(wmask)
        if scale == 1.0:
            return cls(warped, wmask, bits, wmask.shape)
        return cls(_at_scale(np.nan_to_num(warped), scale), _at_scale(wmask.astype(np.uint8), scale, True) > 0,
                   bits, wmask.shape)

    def mask(self) -> np.ndarray:
        return np.unpackbits(self.mask_bits, count=int(np.prod(self.shape))).reshape(self.shape).astype(bool)


def _flow_scan(load, get_map, put_map, target: _FlowTarget, flow_kwargs, anchors, kept, i):
    """One scan's flow onto the reference, composed into its map (stored with ``put_map``);
    ``kept(i)`` returns its warp from the round's mean, when there is one.

    Returns
    -------
    (residual sum, flow length sum, pixels, pixels at the flow's scale) or None when the scan
    misses the reference. The residual is the mean absolute feature difference over the
    channels, summed over the pixels both cover at the flow's scale.
    """
    m = get_map(i)
    src = kept(i, None) if kept is not None else None
    if src is None:
        feat, mask = load(i)
        src = _FlowSource.of(*warp_with_map(feat, mask, m), target.scale)
    wmask = src.mask()
    both = wmask & target.mask
    if not both.any():
        log.warning("scan %d does not overlap the reference; its map is unchanged", i)
        return None
    n_both = int(both.sum())
    both_small = src.small_mask & target.small_mask
    res = cv2.norm(src.image, target.image, cv2.NORM_L1, mask=both_small.view(np.uint8)) / src.image.shape[2]
    flow = estimate_flow(target.image, src.image, mask=target.small_mask, source_mask=src.small_mask, **flow_kwargs)
    if target.scale != 1.0:
        flow = _resize_flow(flow, target.mask.shape)
    new = compose_maps(m, flow)
    if anchors is not None and anchors[2][i]:
        new = anchor_map(new, anchors[0], anchors[1][i], strength=float(anchors[3]) if len(anchors) > 3 else 1.0)
    put_map(i, new)
    mag = np.where(both, np.hypot(flow[..., 0], flow[..., 1]), 0.0)
    return res, float(mag.sum()), n_both, int(both_small.sum())


# --------------------------------------------------------------------------------------
# landmarks as noisy observations
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LandmarkNoise:
    """How far the landmarks are to be trusted (see :func:`estimate_landmark_noise`).

    Attributes
    ----------
    sigma_px : float
        Landmark noise, standard deviation per image axis (px), beyond ``floor_px``.
    tps_regularisation : float
        Smoothing λ (px²) of the landmark TPS.
    anchor_strength : float
        Fraction of the flow's departure from the landmarks removed after every flow
        round (:func:`anchor_map`): ``flow_var / (flow_var + sigma_px²)``.
    weights : (L,) float64 or None
        Per-landmark factor of the smoothing (0: the landmark moves with a structure
        of its own, e.g. lips in expressions, and is interpolated); None = all 1.
    """

    sigma_px: float
    tps_regularisation: float
    anchor_strength: float
    weights: np.ndarray | None = None

    def landmark_regularisation(self):
        """The TPS λ per landmark (px²): a float, or (L,) with :attr:`weights`."""
        return self.tps_regularisation if self.weights is None else self.tps_regularisation * self.weights


def pixels_per_mm(layout: UVLayout, size) -> float:
    """Scale of a UV image at the face: UV pixels per millimetre of the canonical face
    (RMS spread of :func:`mmbuild.landmarks.canonical_68` placed and projected, over its
    spread in the frontal plane)."""
    from mmbuild.landmarks import canonical_68
    from mmbuild.mesh import TexturedMesh
    from mmbuild.uv.placement import place

    lm = canonical_68()
    dummy = TexturedMesh(lm, np.array([[0, 1, 2]], dtype=np.int64), landmarks=lm)
    placed = place(dummy, projection=layout.projection).apply(lm)
    px = landmark_pixels(placed, layout, size)
    d_px = np.sqrt(((px - px.mean(0)) ** 2).sum(1).mean())
    d_mm = np.sqrt(((placed[:, :2] - placed[:, :2].mean(0)) ** 2).sum(1).mean())
    return float(d_px / d_mm)


def estimate_landmark_noise(ref_pixels: np.ndarray, scan_pixels: np.ndarray, *, floor_px: float,
                            flow_px: float, outlier: float | None = None) -> LandmarkNoise:
    """Landmark noise of a group of scans from the roughness of their landmark layouts.

    Differences between people (and expressions) move neighbouring landmarks together; a
    detector's or a clicker's errors are independent from landmark to landmark. A smoothing
    TPS from the reference layout to every scan's landmarks, its λ chosen by generalised
    cross-validation pooled over the scans (:func:`mmbuild.align.tps.gcv_regularisation`), leaves
    the independent part as residual. Clean landmarks of real faces leave some residual too
    (fine anatomy the spline does not follow): ``floor_px`` of it is not counted as noise.

    Parameters
    ----------
    ref_pixels : (L, 2) float64
    scan_pixels : (N, L, 2) float64
    floor_px : float
        Residual (per-axis standard deviation, px) expected of clean landmarks.
    flow_px : float
        Per-axis error (px) of a landmark position read off the aligned maps
        (:func:`consensus_landmarks`), against which the landmarks are weighed.
    outlier : float, optional
        A landmark whose mean squared residual over the scans exceeds this many times the
        median landmark's is taken to move with a structure of its own (lips, lids in
        expressions): it gets weight 0 (is interpolated) and GCV is redone on the others.
        Off by default: on ICT-FaceKit scans it flagged the inner lips of every set and,
        with 2 mm landmark noise, cut the smoothing 40-fold (spread 1.29 -> 1.75 mm).

    Returns
    -------
    LandmarkNoise
        ``tps_regularisation = 0`` and ``anchor_strength = 1`` for clean landmarks.
    """
    from mmbuild.align.tps import fit_tps, gcv_regularisation

    ref = np.asarray(ref_pixels, np.float64)
    Y = np.asarray(scan_pixels, np.float64)
    lam, s2 = gcv_regularisation(ref, Y)
    weights = None
    if outlier is not None and lam > 0 and len(Y) >= 2:
        # a landmark whose residual is far above the others' (typically: lips and eyelids
        # moving with an expression) carries a structure of its own, not noise
        r2 = np.stack([((fit_tps(ref, y, regularisation=lam)(ref) - y) ** 2).sum(1) for y in Y]).mean(0)
        own = r2 > outlier * np.median(r2)
        if own.any() and not own.all():
            weights = (~own).astype(np.float64)
            lam, s2 = gcv_regularisation(ref, Y, weights=weights)
    excess = max(0.0, s2 - floor_px ** 2)
    sigma = float(np.sqrt(excess))
    if excess == 0.0 or lam == 0.0:
        return LandmarkNoise(0.0, 0.0, 1.0)
    # the GCV λ is for the whole residual; only the excess is noise to be smoothed away
    lam = float(lam) * excess / s2
    return LandmarkNoise(sigma, lam, float(flow_px ** 2 / (flow_px ** 2 + excess)), weights)


def consensus_landmarks(map_xy: np.ndarray, ref_pixels: np.ndarray, scan_pixels: np.ndarray,
                        noise: LandmarkNoise, *, flow_px: float) -> np.ndarray:
    """A scan's landmarks re-estimated from the group: where its aligned map puts the reference
    landmarks, fused with the given landmarks by their variances.

    Parameters
    ----------
    map_xy : (H, W, 2) float32
        The scan's map after groupwise alignment with the landmarks only loosely anchored.
    ref_pixels, scan_pixels : (L, 2) float64
    noise : LandmarkNoise
    flow_px : float
        Per-axis error (px) of the map's landmark positions.

    Returns
    -------
    (L, 2) float64
        ``(f² l + s² c) / (f² + s²)`` with ``l`` the given landmarks, ``c`` the map's,
        ``s = noise.sigma_px`` and ``f = flow_px``.
    """
    c = map_points(map_xy, ref_pixels)
    s2, f2 = noise.sigma_px ** 2, flow_px ** 2
    if s2 == 0.0:
        return np.asarray(scan_pixels, np.float64).copy()
    return (f2 * np.asarray(scan_pixels, np.float64) + s2 * c) / (f2 + s2)


class TPSFailure(ValueError):
    """A scan's landmark TPS could not be fitted (:func:`align_scans`); ``index`` is the scan,
    ``error`` the cause."""

    def __init__(self, index: int, error: BaseException):
        super().__init__(str(error))
        self.index = int(index)
        self.error = error

    def __reduce__(self):  # picklable (raised on a cluster worker, re-raised here)
        return (TPSFailure, (self.index, self.error))


@dataclass(frozen=True, eq=False)
class AlignResult:
    """What :func:`align_scans` did.

    Attributes
    ----------
    history : list of FlowRound
    landmarks : (N, L, 2) float64
        The landmarks the final maps were anchored to (given, re-read from the maps for
        functional-map scans, or fused with the group's consensus for noisy ones).
    noise : LandmarkNoise
        The landmark noise assumed in the first pass.
    flowed : bool
        Whether the flow ran.
    """

    history: list
    landmarks: np.ndarray
    noise: LandmarkNoise
    flowed: bool = False


def _fused_noise(noise: LandmarkNoise, flow_px: float) -> LandmarkNoise:
    """The noise left after :func:`consensus_landmarks` (the variances combine as in a mean)."""
    s2, f2 = noise.sigma_px ** 2, flow_px ** 2
    if s2 == 0.0:
        return noise
    left = s2 * f2 / (s2 + f2)
    return LandmarkNoise(float(np.sqrt(left)), noise.tps_regularisation * left / s2, float(f2 / (f2 + left)),
                         noise.weights)


def align_scans(scan_pixels: np.ndarray, ref_pixels: np.ndarray, size, load: Callable[[int], tuple],
                get_map: Callable[[int], np.ndarray], put_map: Callable[[int, np.ndarray], None], *,
                trusted=None, noise: LandmarkNoise | None = None, flow_px: float = 1.0,
                consensus_passes: int = 1, passes: int = 1, tps_regularisation: float = 0.0,
                tps_stride: int = 8, extra: dict | None = None, flow: bool = True, flow_rounds: int = 3,
                flow_scale: float = 1.0, flow_kwargs: dict | None = None, anchor: bool = True,
                target_scans=None, target_rounds: int | None = None, flow_gate: Callable[[], bool] | None = None,
                same_skin: Callable[[], list] | None = None, same_skin_rounds: int | None = None,
                local_radius: float | None = None, split_half: bool = True,
                progress: Callable | None = None, engine=None) -> AlignResult:
    """Every scan's map onto the reference: landmark TPS, groupwise flow, landmark re-estimation.

    Pass after pass: a TPS through each scan's current landmarks (smoothing by
    ``noise.tps_regularisation`` where the landmarks are noisy), then
    :func:`groupwise_flow` anchored to the landmarks only as strongly as they deserve
    (``noise.anchor_strength``), or, where no trusted landmark anchors it, damped by its
    split-half reliability (``split_half``); between passes, landmarks that came from functional maps
    (not ``trusted``) are re-read from the maps and noisy trusted ones are fused with the
    group's consensus (:func:`consensus_landmarks`), which lowers their noise for the next
    pass.

    Parameters
    ----------
    scan_pixels : (N, L, 2) float64
        Every scan's landmark pixels.
    ref_pixels : (L, 2) float64
    size : (int, int)
    load, get_map, put_map : callables
        As for :func:`groupwise_flow`.
    trusted : (N,) bool, optional
        Hand-placed landmarks (default: all).
    noise : LandmarkNoise, optional
        Noise of the trusted landmarks (:func:`estimate_landmark_noise`); default: exact.
    flow_px : float
        Per-axis error (px) of landmarks read off the aligned maps.
    consensus_passes : int
        Extra passes for noisy landmarks (each one fusion with the consensus and one more
        TPS + flow); run only when ``noise.sigma_px > flow_px``.
    passes : int
        Passes when some scans' landmarks came from functional maps.
    tps_regularisation, tps_stride, extra : see :func:`tps_map`
        ``extra``: ``{scan index: (scan (q, 2), ref (q, 2))}`` further control points.
    flow, flow_rounds, flow_scale, flow_kwargs, target_scans, target_rounds : see :func:`groupwise_flow`
    anchor : bool
        Anchor the flow to the trusted landmarks at all.
    flow_gate : callable, optional
        Called once after the first TPS pass (the maps are in the store); False skips the
        flow (e.g. :func:`mmbuild.align.skin.texture_agreement` finds that the scans are of
        different people).
    same_skin : callable, optional
        Where ``flow_gate`` skips the flow: called then (the TPS maps in the store), it returns
        groups of scan indices that share a skin (one person's scans:
        :func:`mmbuild.align.skin.pairwise_texture_agreement`,
        :func:`mmbuild.align.skin.same_skin_groups`), and the flow runs within each group,
        anchored as above, onto the group's own mean.
    same_skin_rounds : int, optional
        Flow rounds within those groups (default ``flow_rounds``).
    local_radius : float, optional
        With a smoothing TPS: add back ``noise.anchor_strength`` of each landmark's residual
        through :func:`local_residual` of this radius (px), so landmarks as clean as the
        flow stay (nearly) exact while the map far from them keeps the smooth spline.
    split_half : bool
        :func:`groupwise_flow`'s ``split_half`` wherever no trusted landmark anchors the flow.
    progress : callable, optional
    engine : mmbuild.engine.LocalEngine or DaskEngine, optional
        Where the per-scan TPS and flow run (default: here, in order).

    Returns
    -------
    AlignResult

    Raises
    ------
    TPSFailure
        A scan's TPS failed (the caller may drop it and align the rest).
    """
    given = np.asarray(scan_pixels, np.float64)
    n = given.shape[0]
    trusted = np.ones(n, bool) if trusted is None else np.asarray(trusted, bool)
    if trusted.shape != (n,):
        raise ValueError(f"trusted must have shape ({n},), got {trusted.shape}")
    noise = noise or LandmarkNoise(0.0, 0.0, 1.0)
    extra = extra or {}
    eng = engine or LocalEngine(progress)
    use_flow = flow and flow_rounds > 0
    n_pass = 1
    if use_flow:
        # the consensus is worth a pass only when it is better than the landmarks
        n_pass = max(passes if not trusted.all() else 1,
                     1 + int(consensus_passes) if noise.sigma_px > flow_px and trusted.any() else 1)
    cur = given.copy()
    history = []
    first = noise
    for p in range(n_pass):
        step = partial(_tps_scan, put_map, cur, trusted, ref_pixels, size, noise, tps_regularisation, tps_stride,
                       extra, local_radius)
        eng.map(step, range(n), desc="tps" if n_pass == 1 else f"tps {p + 1}/{n_pass}")
        if not use_flow:
            break
        if p == 0 and flow_gate is not None and not flow_gate():
            log.info("flow skipped: the scans' skin detail does not agree (different people)")
            use_flow = False
            for g in (same_skin() if same_skin is not None else []):
                history += _flow_within(g, load, get_map, put_map, cur, trusted, ref_pixels, noise, anchor,
                                        same_skin_rounds or flow_rounds, flow_scale, flow_kwargs, split_half, eng)
            break
        anchors = None
        if anchor and trusted.any():
            anchors = (ref_pixels, cur, trusted, noise.anchor_strength)
        history += groupwise_flow(n, load, get_map, put_map, rounds=flow_rounds, scale=flow_scale,
                                  flow_kwargs=flow_kwargs, anchors=anchors, target_scans=target_scans,
                                  target_rounds=target_rounds, split_half=split_half and anchors is None,
                                  engine=eng)
        if p + 1 < n_pass:
            for j in range(n):
                if not trusted[j]:
                    cur[j] = map_points(get_map(j), ref_pixels)
                elif noise.sigma_px > 0:
                    cur[j] = consensus_landmarks(get_map(j), ref_pixels, given[j], noise, flow_px=flow_px)
            if trusted.any() and noise.sigma_px > 0:
                noise = _fused_noise(noise, flow_px)
    return AlignResult(history, cur, first, use_flow)


def _flow_within(group, load, get_map, put_map, cur, trusted, ref_pixels, noise, anchor, rounds, scale,
                 flow_kwargs, split_half, engine) -> list:
    """:func:`groupwise_flow` among the scans ``group`` only (one person's scans), onto their mean.

    (Onto the member whose landmarks lie closest to the reference layout instead, the least
    expressive: ICT-FaceKit across people, 10 x 2 expressions, 1.259 -> 1.287 mm and 1.238 ->
    1.264 mm on a second sample; the noisy 4 x 2 set 1.14 -> 1.12 and 1.40 -> 1.41 mm.)
    """
    g = [int(i) for i in group]
    log.info("flow within %d scans that share a skin (%s)", len(g), ", ".join(map(str, g)))
    anchors = (ref_pixels, cur[g], trusted[g], noise.anchor_strength) if anchor and trusted[g].any() else None
    return groupwise_flow(len(g), _Sub(load, g), _Sub(get_map, g), _SubPut(put_map, g), rounds=rounds,
                          scale=scale, flow_kwargs=flow_kwargs, anchors=anchors,
                          split_half=split_half and anchors is None, engine=engine)


class _Sub:
    """``f`` on a subset of the scans (picklable, for engines that ship tasks)."""

    def __init__(self, f, index):
        self.f, self.index = f, list(index)

    def __call__(self, k):
        return self.f(self.index[k])


class _SubPut(_Sub):
    def __call__(self, k, m):
        return self.f(self.index[k], m)


def _tps_scan(put_map, cur, trusted, ref_pixels, size, noise, tps_regularisation, tps_stride, extra, local_radius,
              j):
    """Scan ``j``'s landmark TPS map (stored with ``put_map``); raises :class:`TPSFailure`."""
    lam = tps_regularisation + (noise.landmark_regularisation() if trusted[j] else 0.0)
    try:
        m = tps_map(cur[j], ref_pixels, size, regularisation=lam, stride=tps_stride, extra=extra.get(j))
        if local_radius and trusted[j] and noise.tps_regularisation > 0 and extra.get(j) is None:
            resid = cur[j] - map_points(m, ref_pixels)
            m = m + noise.anchor_strength * local_residual(ref_pixels, resid, size, radius=local_radius)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise TPSFailure(j, exc) from None
    put_map(j, m)


def local_residual(ref_pixels: np.ndarray, residual: np.ndarray, size, *, radius: float,
                   stride: int | None = None, ridge: float = 1e-6) -> np.ndarray:
    """A displacement field that takes the value ``residual`` at the landmarks and fades to 0
    within a few ``radius`` of them (Gaussian radial basis interpolation).

    A smoothing TPS follows the landmarks' common, smooth motion and leaves each one a
    small residual; adding it back through this field makes the map exact at the landmarks
    without bending it far from them.

    Parameters
    ----------
    ref_pixels : (L, 2) float64
    residual : (L, 2) float64
        Wanted displacement at each landmark (px).
    size : (int, int)
    radius : float
        Gaussian sigma (px).
    stride : int, optional
        Evaluated on a coarse grid and upsampled bilinearly (as :func:`mmbuild.align.tps.dense_map`);
        default ``radius / 3`` (then within ~0.05 px of exact at the landmarks).
    ridge : float
        Relative Tikhonov term of the interpolation (coincident landmarks get their mean).

    Returns
    -------
    (H, W, 2) float32
    """
    from mmbuild.align.warps import coarse_axis, upsample_coarse

    c = np.asarray(ref_pixels, np.float64)
    r = np.asarray(residual, np.float64)
    if c.shape != r.shape or c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"ref_pixels and residual must both have shape (L, 2), got {c.shape} and {r.shape}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    h, w = size
    stride = max(1, int(radius // 3)) if stride is None else int(stride)
    d2 = ((c[:, None, :] - c[None, :, :]) ** 2).sum(-1)
    phi = np.exp(-d2 / (2 * radius ** 2))
    coef = np.linalg.solve(phi + ridge * np.eye(len(c)), r)
    xs, ys = coarse_axis(w, stride), coarse_axis(h, stride)
    out = np.zeros((ys.size, xs.size, 2))
    # each landmark's Gaussian added within 6 radii of it (beyond, it is below 1e-7)
    reach = 6.0 * radius
    for (cx, cy), k in zip(c, coef):
        i0, i1 = np.searchsorted(ys, [cy - reach, cy + reach])
        j0, j1 = np.searchsorted(xs, [cx - reach, cx + reach])
        if i0 >= i1 or j0 >= j1:
            continue
        g = np.exp(-((ys[i0:i1, None] - cy) ** 2 + (xs[None, j0:j1] - cx) ** 2) / (2 * radius ** 2))
        out[i0:i1, j0:j1] += g[:, :, None] * k
    return upsample_coarse(out, (h, w), stride).astype(np.float32)
