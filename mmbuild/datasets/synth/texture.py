"""Skin texture of the synthetic faces: albedo, detail, hairline, eyes."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
from scipy.spatial import cKDTree

from mmbuild.datasets.synth.surface import (_CORNER_S, _DEG, _DETAIL_CACHE, _EYE_IN, _EYE_OUT, _EYE_R, _IRIS_S, _IRIS_T,
                                            _MOUTH_S, _MOUTH_T, _R_ARC, N_IDENTITY, S_LIMIT, T_RANGE, _brow_curve,
                                            _check_st, _eye_frame, _g, _g2, _lens_half, _lower_border, _mouth_line,
                                            _pad, _Profile, _smoothstep, _sym, _upper_border)

__all__ = ['texture_color']
#: ``LANDMARK_ST`` is (68, 2) float64: canonical coordinates of the 68 iBUG landmarks.


# ---------------------------------------------------------------------------------------
# procedural texture
# ---------------------------------------------------------------------------------------

_X_BOX = (-S_LIMIT * _R_ARC - 10.0, S_LIMIT * _R_ARC + 10.0)
_T_BOX = (T_RANGE[0] - 10.0, T_RANGE[1] + 10.0)


class _Noise:
    """Smooth value noise on the (X, t) plane (mm): unit-variance Gaussian lattice values
    at spacing ``cell = (along X, along t)`` mm, interpolated bicubically."""

    def __init__(self, rng, cell):
        cx, cy = (cell, cell) if np.isscalar(cell) else cell
        self.cx, self.cy = float(cx), float(cy)
        nx = int(np.ceil((_X_BOX[1] - _X_BOX[0]) / cx)) + 4
        ny = int(np.ceil((_T_BOX[1] - _T_BOX[0]) / cy)) + 4
        g = rng.standard_normal((ny, nx)).astype(np.float32)
        self.grid = g / 0.65   # bicubic interpolation of white noise has std ~0.65

    def __call__(self, X, t):
        gx = (X - _X_BOX[0]) / self.cx + 1.0
        gy = (t - _T_BOX[0]) / self.cy + 1.0
        k = gx.size
        w = 4096
        rows = -(-k // w)
        pad = rows * w - k
        mx = np.pad(gx.astype(np.float32), (0, pad)).reshape(rows, w)
        my = np.pad(gy.astype(np.float32), (0, pad)).reshape(rows, w)
        out = cv2.remap(self.grid, mx, my, interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
        return out.reshape(-1)[:k].astype(np.float64)


_SPOT_CELL = 3.0   # mm; spots reach at most ~1.5 x 2.2 mm


class _TextureDetail:
    """Everything random about a face's skin: noise fields and the freckles / moles."""

    def __init__(self, seed):
        rng = np.random.default_rng(seed)
        self.n_large = _Noise(rng, 14.0)
        self.n_mid = _Noise(rng, 4.0)
        self.n_small = _Noise(rng, 1.3)
        self.n_pore = _Noise(rng, 0.55)
        self.n_brow = _Noise(rng, (0.28, 2.2))     # hair strands, roughly vertical
        self.n_hair = _Noise(rng, (0.35, 3.5))
        # freckles (small, faint) and a few moles (larger, darker), placed on the face
        n_fr, n_mole = 160, 6
        k = n_fr + n_mole
        cx = rng.uniform(-80, 80, k * 3) * _DEG * _R_ARC
        ct = rng.uniform(-80, 95, k * 3)
        keep = ~_near_eye_or_mouth(cx / _R_ARC, ct)
        cx, ct = cx[keep][:k], ct[keep][:k]
        self.spot_xy = np.stack([cx, ct], 1)
        rad = np.exp(rng.uniform(np.log(0.35), np.log(1.1), cx.size))
        dark = rng.uniform(0.12, 0.35, cx.size)
        rad[-n_mole:] = rng.uniform(1.2, 2.2, n_mole)
        dark[-n_mole:] = rng.uniform(0.45, 0.65, n_mole)
        self.spot_r = rad
        self.spot_dark = dark
        self.tree = cKDTree(self.spot_xy)
        # coarse occupancy grid: cells within reach of some spot
        nx = int(np.ceil((_X_BOX[1] - _X_BOX[0]) / _SPOT_CELL)) + 1
        ny = int(np.ceil((_T_BOX[1] - _T_BOX[0]) / _SPOT_CELL)) + 1
        occ = np.zeros((ny, nx), dtype=bool)
        gx = ((cx - _X_BOX[0]) / _SPOT_CELL).astype(int)
        gy = ((ct - _T_BOX[0]) / _SPOT_CELL).astype(int)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                occ[np.clip(gy + dy, 0, ny - 1), np.clip(gx + dx, 0, nx - 1)] = True
        self.spot_cells = occ


def _near_eye_or_mouth(s, t):
    u, h, up, lo = _eye_frame(s, t)
    eye = (u > -0.15) & (u < 1.15) & (h > lo - 3) & (h < up + 3)
    mouth = (np.abs(s) < _CORNER_S * 1.1) & (t > _lower_border(np.clip(s, -_CORNER_S, _CORNER_S)) - 2) \
        & (t < _upper_border(np.clip(s, -_CORNER_S, _CORNER_S)) + 2)
    return eye | mouth


def _detail(seed):
    d = _DETAIL_CACHE.get(seed)
    if d is None:
        if len(_DETAIL_CACHE) > 8:
            _DETAIL_CACHE.clear()
        d = _DETAIL_CACHE[seed] = _TextureDetail(seed)
    return d


def _identity_texture_seed(a):
    digest = hashlib.blake2b(np.round(a, 9).astype("<f8").tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


_HAIRLINE = _Profile([(0, 101.0), (20, 100.0), (38, 96.0), (52, 91.0), (64, 86.0), (72, 76.0),
                     (79, 58.0), (85, 36.0), (90, 20.0), (96, 10.0), (104, 6.0), (115, 6.0)])


def _blend(col, idx, target, w):
    """In place: ``col[idx] += w * (target - col[idx])`` (target (3,) or (len(idx), 3))."""
    c = col[idx]
    c += (np.asarray(target, dtype=np.float32) - c) * np.asarray(w, dtype=np.float32)[:, None]
    col[idx] = c


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def texture_color(st: np.ndarray, *, identity=None, texture_seed: int | None = None) -> np.ndarray:
    """Albedo of the synthetic face at canonical coordinates (the ground-truth texture).

    Skin (tone from the identity's appearance components) with mottling, pores, freckles
    and a few moles, cheek and nose redness, eyebrows, eyes (sclera, iris, pupil, lashes,
    caruncle), lips with a dark mouth line, nostrils and a hairline with sideburns.

    Parameters
    ----------
    st : (k, 2) float64
        Canonical coordinates (see :func:`evaluate`).
    identity : (<= N_IDENTITY,) float64, optional
        Uses components ``skin_tone``, ``skin_redness`` and ``iris_hair_colour``.
    texture_seed : int, optional
        Seed of the random skin detail (noise, freckles, moles). Default: derived from
        ``identity``, so one person always has the same freckles. Pass the same value
        for several faces to give them identical detail.

    Returns
    -------
    (k, 3) float32
        RGB in [0, 1].
    """
    st = _check_st(st)
    a = _pad(identity, N_IDENTITY, "identity")
    seed = _identity_texture_seed(a) if texture_seed is None else int(texture_seed)
    det = _detail(seed)
    s, t = st[:, 0], st[:, 1]
    sa = np.abs(s)
    X = s * _R_ARC

    # ---- skin: tone and redness from the identity, mottling and pores
    tone = float(_sigmoid(1.4 * a[17]))
    light = np.array([0.93, 0.76, 0.65])
    medium = np.array([0.80, 0.58, 0.46])
    dark = np.array([0.46, 0.31, 0.23])
    w_t = 2.0 * tone
    base = light * max(0.0, 1.0 - w_t) + medium * min(w_t, 2.0 - w_t) + dark * max(0.0, w_t - 1.0)
    base = base * np.array([1.0 + 0.04 * a[18], 1.0 - 0.015 * a[18], 1.0 - 0.03 * a[18]])
    pores = det.n_pore(X, t)
    shade = (1.0 + 0.022 * det.n_large(X, t) + 0.018 * det.n_mid(X, t) + 0.022 * det.n_small(X, t)
             - 0.06 * np.maximum(pores - 1.0, 0.0) + 0.01 * pores)
    col = (shade[:, None] * base[None, :]).astype(np.float32)
    # redness of cheeks and nose; a slightly yellower forehead
    blush = 0.55 * _sym(X, t, 40 * _DEG * _R_ARC, 2.0, 16.0, 13.0) + 0.5 * _g2(X, t, 0.0, 0.0, 10.0, 9.0)
    col *= (1.0 - np.clip(blush, 0, 1)[:, None] * np.array([-0.06, 0.16, 0.16])).astype(np.float32)
    fh = _smoothstep((t - 55.0) / 30.0)
    col *= (1.0 - fh[:, None] * np.array([0.03, 0.05, 0.10])).astype(np.float32)
    # freckles and moles (only points in coarse cells near a spot are looked up)
    cx = np.floor((X - _X_BOX[0]) / _SPOT_CELL).astype(np.int64)
    cy = np.floor((t - _T_BOX[0]) / _SPOT_CELL).astype(np.int64)
    ok = (cx >= 0) & (cy >= 0) & (cx < det.spot_cells.shape[1]) & (cy < det.spot_cells.shape[0])
    near = np.flatnonzero(ok)
    near = near[det.spot_cells[cy[near], cx[near]]]
    if near.size:
        d, ii = det.tree.query(np.stack([X[near], t[near]], 1), k=1)
        dark_w = np.exp(-(d / det.spot_r[ii]) ** 4) * det.spot_dark[ii]
        _blend(col, near, col[near] * np.array([0.62, 0.46, 0.36], dtype=np.float32), dark_w)

    # ---- hair colour (eyebrows and scalp)
    hair_w = float(_sigmoid(1.2 * a[19] - 0.8))
    hair = (1 - hair_w) * np.array([0.13, 0.09, 0.07]) + hair_w * np.array([0.52, 0.40, 0.25])
    hair = hair * (0.75 + 0.25 * (1 - tone))

    # ---- eyebrows
    idx = np.flatnonzero((sa > 4 * _DEG) & (sa < 66 * _DEG) & (t > 42) & (t < 70))
    if idx.size:
        si, ti = sa[idx], t[idx]
        brow_c = _brow_curve(si)
        along = np.clip((si / _DEG - 9.0) / 48.0, 0.0, 1.0)
        half = 4.0 - 2.4 * along
        inside = _smoothstep((si / _DEG - 7.0) / 5.0) * _smoothstep((58.0 - si / _DEG) / 6.0)
        m = _smoothstep((half - np.abs(ti - brow_c + 0.8 * (1 - along))) / 2.2 + 0.3) * inside
        dens = np.clip(0.55 + 0.45 * det.n_brow(X[idx], ti), 0.0, 1.0)
        _blend(col, idx, hair, m * (0.3 + 0.65 * dens))

    # ---- scalp hair and sideburns
    th = _HAIRLINE(sa / _DEG)
    idx = np.flatnonzero(t > th - 12.0)
    if idx.size:
        hm = _smoothstep((t[idx] - th[idx] + 2.0 * det.n_large(X[idx], t[idx])
                          + 0.5 * det.n_mid(X[idx], t[idx])) / 5.0 + 0.5)
        hs = np.clip(0.5 + 0.5 * det.n_hair(X[idx], t[idx]), 0, 1)
        hair_col = hair[None, :] * (0.75 + 0.35 * hs)[:, None]
        _blend(col, idx, hair_col, hm)

    # ---- lips and mouth line
    idx = np.flatnonzero((sa < _CORNER_S + 4 / _R_ARC) & (t > _MOUTH_T - 16) & (t < _MOUTH_T + 12))
    if idx.size:
        si, ti = s[idx], t[idx]
        sc = np.clip(si, -_CORNER_S, _CORNER_S)
        tm, tu, tl = _mouth_line(sc), _upper_border(sc), _lower_border(sc)
        lat = _smoothstep((_CORNER_S - np.abs(si)) / (1.2 / _R_ARC) + 0.5)
        lip = _smoothstep((tu - ti) / 0.7 + 0.5) * _smoothstep((ti - tl) / 0.9 + 0.5) * lat
        _blend(col, idx, col[idx] * np.array([0.90, 0.66, 0.66], dtype=np.float32), 0.85 * lip)
        gl = _lens_half(si)
        gap = _g(np.maximum(np.abs(ti - tm) - gl, 0.0), 0.0, 0.7) * _smoothstep(
            (_MOUTH_S + 1.5 / _R_ARC - np.abs(si)) / (1.5 / _R_ARC))
        _blend(col, idx, col[idx] * np.array([0.35, 0.22, 0.22], dtype=np.float32), 0.9 * gap)

    # ---- nostrils
    idx = np.flatnonzero((np.abs(X) < 12) & (t > -15) & (t < -5))
    if idx.size:
        nos = _sym(X[idx], t[idx], 5.8, -9.6, 2.3, 1.1)
        _blend(col, idx, np.array([0.10, 0.05, 0.04]), np.clip(1.4 * nos, 0, 0.95))

    # ---- eyes
    idx = np.flatnonzero((sa > _EYE_IN[0] - 3 * _DEG) & (sa < _EYE_OUT[0] + 3 * _DEG) & (t > 26) & (t < 46))
    if idx.size:
        si, ti = s[idx], t[idx]
        u, h, up, lo = _eye_frame(si, ti)
        inside_u = _smoothstep(u / 0.025) * _smoothstep((1.0 - u) / 0.025)
        open_ = inside_u * _smoothstep((up - h) / 0.35 + 0.5) * _smoothstep((h - lo) / 0.35 + 0.5)
        ex = (np.abs(si) - _IRIS_S) * _EYE_R
        ey = ti - _IRIS_T
        d = np.hypot(ex, ey)
        edge = np.minimum(up - h, h - lo)
        sclera = np.array([0.86, 0.83, 0.79]) * (
            (1.0 - 0.04 * det.n_small(X[idx], ti)) * (0.72 + 0.28 * _smoothstep(edge / 2.0)))[:, None]
        pink = _smoothstep((0.09 - u) / 0.05)[:, None]
        sclera = sclera * (1 - pink) + np.array([0.85, 0.55, 0.52]) * pink
        iris_w = float(_sigmoid(1.3 * a[19]))
        iris_c = (1 - iris_w) * np.array([0.33, 0.19, 0.09]) + iris_w * np.array([0.30, 0.46, 0.58])
        streak = det.n_pore(np.arctan2(ey, ex) * 40.0, d * 0.3)
        iris_b = (0.8 + 0.25 * streak + 0.25 * _smoothstep((d - 2.0) / 3.0)) \
            * (1.0 - 0.6 * _smoothstep((d - 5.1) / 0.8))                       # limbal ring
        w_iris = _smoothstep((5.9 - d) / 0.35 + 0.5)[:, None]
        eye = sclera * (1 - w_iris) + (iris_c[None, :] * iris_b[:, None]) * w_iris
        w_pup = _smoothstep((2.1 - d) / 0.3 + 0.5)[:, None]
        eye = eye * (1 - w_pup) + np.array([0.03, 0.03, 0.035]) * w_pup
        w_hl = _smoothstep((0.6 - np.hypot(ex - 1.3, ey - 1.4)) / 0.3 + 0.5)[:, None]
        eye = eye * (1 - w_hl) + 0.97 * w_hl
        _blend(col, idx, eye, open_)
        # lashes on the upper lid margin, a darker lower lid margin
        env = np.sin(np.pi * np.clip(u, 0, 1)) ** 0.5 * (u > 0) * (u < 1)
        lash = _smoothstep((up + 1.0 - h) / 0.5 + 0.5) * _smoothstep((h - up + 0.2) / 0.4 + 0.5) * env
        _blend(col, idx, np.array([0.07, 0.05, 0.05]), 0.9 * lash)
        low = _smoothstep((h - lo + 0.5) / 0.4 + 0.5) * _smoothstep((lo + 0.1 - h) / 0.4 + 0.5) * env
        _blend(col, idx, col[idx] * np.float32(0.55), low)
    return np.clip(col, 0.0, 1.0, out=col)
