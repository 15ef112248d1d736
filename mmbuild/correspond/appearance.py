"""Transferred landmarks refined by local appearance (template matching on the scan's surface).

A registration of a reference onto a scan (:func:`mmbuild.correspond.register.register_to_scan`)
is smooth: it follows a face's shape but cannot follow the few millimetres by which one person's
eye corners, brows or lip corners sit apart from another's. Where the skin around a landmark
carries a pattern (the brows, the lash lines and eyes, the lips), that pattern says where the
landmark lies on the scan to about a millimetre. :func:`refine_landmarks` takes the reference's
appearance around each landmark (the reference vertices within ``radius`` mm), carried onto the
scan by the registration, and slides it in the scan's tangent plane (up to ``reach`` mm, coarse
to fine) to where it correlates best with the scan's appearance (zero-mean normalised
cross-correlation per channel, so skin tone, lighting and the two meshes' texture contrast do
not matter), against a quadratic prior on the shift. A landmark whose reference patch is plain
(every channel's standard deviation there below ``contrast`` of the whole reference's: the jaw
line, the nose) is not matched: there the correlation follows noise.

The matched shifts are then smoothed (each the Gaussian-weighted mean of the matched shifts
within about ``smooth`` mm: the other corners of one eye, the rest of one brow) and carried to the
unmatched landmarks (Gaussian weights over ``carry`` mm), because the registration's error is a
smooth field: one landmark matched well beside its neighbours left alone would bend a warp
through all of them (a TPS through the landmarks, as the build makes), and the match's own
noise (about 2 mm) would make the scans' correspondence less consistent than before.

Measured (hard ICT-FaceKit samples of ``examples/bench_no_landmarks.py``, seeds 12-15, each
scan 0 registered onto six others): landmark error before the build 3.52 -> 2.92 mm (jaw 5.56 ->
5.39, brows 3.52 -> 2.14, nose 1.88 -> 1.81, eyes 3.29 -> 2.30, mouth 2.67 -> 2.07 mm); the dense
correspondence of a 3D TPS through the landmarks, within 40 mm of them, spread across the scans
3.07 -> 2.91 mm and error against the reference's own anatomy 4.47 -> 4.05 mm. Unsmoothed and
not carried: 3.02, 3.22 (worse than the registration's) and 4.31 mm; smoothing over 5 or 15 mm
instead of 10: 2.91 / 3.01, 3.00 / 2.91, 4.12 / 4.09 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from mmbuild.correspond.register import appearance_features
from mmbuild.errors import InputError
from mmbuild.mesh import SurfaceQuery, vertex_normals

__all__ = ["AppearanceRefinement", "refine_landmarks", "REFINE_CONTRAST"]

#: The least appearance contrast around a reference landmark for :func:`refine_landmarks` to move
#: it: the largest per-channel standard deviation of the reference's standardised appearance
#: features within ``radius`` mm (units: that feature's standard deviation over the whole
#: reference). On hard ICT-FaceKit samples the patches of the jaw line and the nose measure about
#: 0.3, those of the mouth 0.6-1.4 and of the brows and eyes 1.9-2.7; at 0.5 the nose and jaw
#: points that pass moved the wrong way (3.55 -> 3.42 mm against 2.96 mm at 0.7).
REFINE_CONTRAST = 0.7

#: Channel weights of the correlation: luminance, red-green, blue-yellow.
_CHANNEL_WEIGHTS = np.array([1.0, 0.5, 0.5])


@dataclass(frozen=True, eq=False)
class AppearanceRefinement:
    """The result of :func:`refine_landmarks`.

    Attributes
    ----------
    landmarks : (L, 3) float64
        The landmarks on the scan's surface (scan frame).
    moved : (L,) bool
        The landmarks that were matched (their reference patch had the contrast); the others
        moved with their matched neighbours (``carry``), or not at all when none was matched.
    shift : (L,) float64
        How far each landmark moved (mm).
    correlation : (L,) float64
        The weighted normalised cross-correlation at each matched landmark's best shift (NaN
        where not matched).
    """

    landmarks: np.ndarray
    moved: np.ndarray
    shift: np.ndarray
    correlation: np.ndarray


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents orthogonal to the unit normal ``n (3,)``."""
    a = np.cross(n, [1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.cross(n, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return a, np.cross(n, a)


def _grid(reach: float, step: float) -> np.ndarray:
    g = np.arange(-reach, reach + 1e-9, step)
    return np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)


def _check(a, name: str, shape: tuple) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and d != s for d, s in zip(a.shape, shape)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise InputError(name, f"must have shape {want}, got {a.shape}")
    return a


def refine_landmarks(ref_vertices: np.ndarray, ref_colors: np.ndarray, ref_landmarks: np.ndarray,
                     deformed: np.ndarray, scan_vertices: np.ndarray, scan_faces: np.ndarray,
                     scan_colors: np.ndarray, landmarks: np.ndarray, *, radius: float = 8.0,
                     reach: float = 6.0, contrast: float = REFINE_CONTRAST, prior: float = 0.002,
                     smooth: float = 10.0, carry: float = 30.0, pixel: float = 0.75,
                     neighbours: int = 3) -> AppearanceRefinement:
    """Move registered landmarks to where the scan's appearance matches the reference's.

    Parameters
    ----------
    ref_vertices : (n_r, 3) float64
        The reference (its own frame).
    ref_colors : (n_r, 3) float
        Its vertex colours (RGB).
    ref_landmarks : (L, 3) float64
        Its landmarks (own frame).
    deformed : (n_r, 3) float64
        The reference registered onto the scan (scan frame): where each reference vertex went.
    scan_vertices : (n_s, 3) float64
    scan_faces : (m_s, 3) int64
    scan_colors : (n_s, 3) float
        The scan's vertex colours (RGB).
    landmarks : (L, 3) float64
        The registered landmarks on the scan (scan frame), the starting points.
    radius : float
        Reference vertices within this many mm of a landmark form its patch.
    reach : float
        The largest shift tried along each tangent axis (mm): steps of 2 mm, then 1 and 0.5 mm
        around the best.
    contrast : float
        Patches with less appearance contrast are not matched (``REFINE_CONTRAST``).
    prior : float
        Cost per mm^2 of shift, against 1 - correlation (0.002: a 6 mm shift must gain 0.07 in
        correlation).
    smooth : float
        Gaussian length (mm) over which the matched landmarks' shifts are averaged (0: each keeps
        its own).
    carry : float
        Gaussian length (mm) over which the unmatched landmarks take the matched ones' shifts (0:
        they stay).
    pixel : float
        Spacing (mm) of the tangent-plane image the scan's appearance is resampled into.
    neighbours : int
        Scan vertices whose features are blended (inverse distance) at each image node.

    Returns
    -------
    AppearanceRefinement
    """
    X = _check(ref_vertices, "ref_vertices", (None, 3))
    L0 = _check(ref_landmarks, "ref_landmarks", (None, 3))
    Y = _check(deformed, "deformed", (len(X), 3))
    V = _check(scan_vertices, "scan_vertices", (None, 3))
    lm = _check(landmarks, "landmarks", (len(L0), 3))
    cR = _check(ref_colors, "ref_colors", (len(X), None))
    cS = _check(scan_colors, "scan_colors", (len(V), None))
    if cR.shape[1] < 3 or cS.shape[1] < 3:
        raise InputError("ref_colors / scan_colors", f"need 3 colour channels, got {cR.shape} and {cS.shape}")
    for name, val in (("radius", radius), ("reach", reach), ("pixel", pixel)):
        if not np.isfinite(val) or val <= 0:
            raise InputError(name, f"must be a positive number of millimetres, got {val}")
    for name, val in (("smooth", smooth), ("carry", carry)):
        if not np.isfinite(val) or val < 0:
            raise InputError(name, f"must be a number of millimetres >= 0, got {val}")
    fR, fS = appearance_features(cR), appearance_features(cS)
    nV = vertex_normals(V, np.asarray(scan_faces, dtype=np.int64))
    tree, ref_tree = cKDTree(V), cKDTree(X)
    k = max(1, min(int(neighbours), len(V)))
    out = lm.copy()
    moved = np.zeros(len(lm), dtype=bool)
    shift = np.zeros(len(lm))
    corr = np.full(len(lm), np.nan)
    levels = [(reach, 2.0), (2.0, 1.0), (1.0, 0.5)]
    for i in range(len(lm)):
        P = np.asarray(ref_tree.query_ball_point(L0[i], radius), dtype=np.int64)
        if len(P) < 10:
            continue
        r0 = fR[P] - fR[P].mean(axis=0)
        spread = np.linalg.norm(r0, axis=0) / np.sqrt(len(P))
        if spread.max() < contrast:
            continue
        w = np.where(spread > 0.1, _CHANNEL_WEIGHTS, 0.0)
        r0 /= np.maximum(np.linalg.norm(r0, axis=0), 1e-12)
        e = lm[i]
        a, b = _frame(nV[tree.query(e)[1]])
        uv = np.stack([(Y[P] - e) @ a, (Y[P] - e) @ b], axis=1)          # the patch in the tangent plane
        inside = np.abs(uv).max(axis=1) < 3.0 * radius                     # (a torn registration's strays dropped)
        if inside.sum() < 10:
            continue
        uv, rp = uv[inside], r0[inside]
        half = np.abs(uv).max() + reach + pixel
        g = np.arange(-half, half + 1e-9, pixel)
        nodes = e + g[:, None, None] * a + g[None, :, None] * b
        d, j = tree.query(nodes.reshape(-1, 3), k=k)
        d, j = d.reshape(len(d), -1), j.reshape(len(j), -1)
        wt = 1.0 / np.maximum(d, 1e-3)
        img = np.einsum("qk,qkc->qc", wt / wt.sum(axis=1, keepdims=True), fS[j]).reshape(len(g), len(g), -1)
        centre = np.zeros(2)
        best = -np.inf
        for r, h in levels:
            dd = centre + _grid(r, h)
            q = ((uv[None] + dd[:, None]) + half) / pixel                    # (shifts, p, 2) image coordinates
            c = np.stack([map_coordinates(img[..., ch], [q[..., 0].ravel(), q[..., 1].ravel()], order=1,
                                          mode="nearest").reshape(len(dd), len(uv)) for ch in range(3)], axis=-1)
            c = c - c.mean(axis=1, keepdims=True)
            c /= np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-12)
            ncc = ((c * rp[None]).sum(axis=1) * w).sum(axis=1) / w.sum()
            cost = 1.0 - ncc + prior * (dd ** 2).sum(axis=1)
            pick = int(np.argmin(cost))
            centre, best = dd[pick], float(ncc[pick])
        out[i] = e + centre[0] * a + centre[1] * b
        moved[i], corr[i] = True, best
    if not moved.any():
        return AppearanceRefinement(landmarks=out, moved=moved, shift=shift, correlation=corr)
    surface = SurfaceQuery(V, scan_faces)                                  # (built once for both projections)
    S = surface.closest(out[moved])[0] - lm[moved]                         # the matched shifts, on the surface
    P = lm[moved]
    if smooth > 0:
        W = np.exp(-((P[:, None] - P[None]) ** 2).sum(axis=-1) / (2.0 * smooth ** 2))
        S = W @ S / W.sum(axis=1, keepdims=True)
    D = np.zeros_like(lm)
    D[moved] = S
    if carry > 0 and not moved.all():
        Q = lm[~moved]
        W = np.exp(-((Q[:, None] - P[None]) ** 2).sum(axis=-1) / (2.0 * carry ** 2))
        D[~moved] = W @ S / np.maximum(W.sum(axis=1, keepdims=True), 1e-300)
    change = np.linalg.norm(D, axis=1) > 0
    out = lm.copy()
    if change.any():
        out[change] = surface.closest(lm[change] + D[change])[0]
    shift = np.linalg.norm(out - lm, axis=1)
    return AppearanceRefinement(landmarks=out, moved=moved, shift=shift, correlation=corr)
