"""Dense pixel maps and image warps shared by the TPS and flow alignment."""

from __future__ import annotations

import cv2
import numpy as np

from mmbuild.errors import InputError

__all__ = ['identity_map', 'warp_image', 'warp_mask', 'keep_where', 'finite_pixels', 'coarse_axis',
           'upsample_coarse']


def _as_points(points, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InputError(name, f"must have shape (n, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(name, "contains NaN or infinite coordinates")
    return arr


def _check_shape(shape, name: str = "shape") -> tuple[int, int]:
    try:
        H, W = (int(v) for v in tuple(shape)[:2])
    except (TypeError, ValueError):
        raise InputError(name, f"must be (H, W), got {shape!r}") from None
    if H < 1 or W < 1:
        raise InputError(name, f"must be positive, got {(H, W)}")
    return H, W


def identity_map(shape) -> np.ndarray:
    """The map that leaves an image unchanged.

    Parameters
    ----------
    shape : (H, W) or (H, W, ...)

    Returns
    -------
    (H, W, 2) float32
        ``map[y, x] = (x, y)``.
    """
    H, W = _check_shape(shape)
    m = np.empty((H, W, 2), np.float32)
    m[..., 0] = np.arange(W, dtype=np.float32)[None, :]
    m[..., 1] = np.arange(H, dtype=np.float32)[:, None]
    return m


def coarse_axis(n_px: int, stride: int) -> np.ndarray:
    """Coarse sample positions along one image axis, aligned so ``cv2.resize`` is exact.

    ``cv2.resize`` (``INTER_LINEAR``) by an integer factor ``s`` maps output index ``i`` to
    input index ``(i + 0.5) / s - 0.5``. With samples at ``x_j = j s + (s - 1) / 2 - s`` the
    upsampled index ``i`` then sits at pixel ``x = i - s`` exactly. The samples start one stride
    before pixel 0 and end past pixel ``n_px - 1``, so every pixel, the last row and column
    included, is interpolated between two samples (never clamped).

    Parameters
    ----------
    n_px : int
        Image size along the axis.
    stride : int
        Sample spacing ``s`` in pixels.

    Returns
    -------
    (n,) float64
        Sample positions in pixel coordinates, ``n = ceil((n_px + s - 0.5) / s + 0.5)``.
    """
    n = int(np.ceil((n_px + stride - 0.5) / stride + 0.5))
    return np.arange(n) * stride + (stride - 1) / 2.0 - stride


def upsample_coarse(values, shape, stride: int) -> np.ndarray:
    """Bilinear interpolation, at every pixel, of values sampled on the :func:`coarse_axis` grid.

    Parameters
    ----------
    values : (ny, nx) or (ny, nx, C) float
        Samples at ``(coarse_axis(W, stride)[j], coarse_axis(H, stride)[i])``, with ``ny, nx``
        the lengths of those axes.
    shape : (H, W) or (H, W, ...)
    stride : int

    Returns
    -------
    (H, W) or (H, W, C) float32
        Exactly the bilinear interpolant (an affine function of position is reproduced).
    """
    H, W = _check_shape(shape)
    v = np.ascontiguousarray(values, dtype=np.float32)
    ny, nx = coarse_axis(H, stride).size, coarse_axis(W, stride).size
    if v.shape[:2] != (ny, nx):
        raise InputError("values", f"must have shape ({ny}, {nx}[, C]) for an image of "
                                   f"{(H, W)} at stride {stride}, got {v.shape}")
    if v.ndim == 3 and v.shape[2] > 4:
        return np.concatenate([upsample_coarse(v[..., c:c + 4], (H, W), stride)
                               for c in range(0, v.shape[2], 4)], axis=2)
    up = cv2.resize(v, (nx * stride, ny * stride), interpolation=cv2.INTER_LINEAR)
    if v.ndim == 3 and up.ndim == 2:
        up = up[..., None]
    return np.ascontiguousarray(up[stride:stride + H, stride:stride + W])


_INTERP = {"linear": cv2.INTER_LINEAR, "bilinear": cv2.INTER_LINEAR,
           "nearest": cv2.INTER_NEAREST, "cubic": cv2.INTER_CUBIC}


def _check_map(map_xy) -> np.ndarray:
    m = np.asarray(map_xy)
    if m.ndim != 3 or m.shape[2] != 2:
        raise InputError("map_xy", f"must have shape (H, W, 2), got {m.shape}")
    return np.ascontiguousarray(m, dtype=np.float32)


def _check_interp(interpolation: str) -> int:
    if interpolation not in _INTERP:
        raise InputError("interpolation", f"must be one of {sorted(_INTERP)}, got "
                                          f"{interpolation!r}")
    return _INTERP[interpolation]


def _remap(img: np.ndarray, m: np.ndarray, flag: int, border_mode: int = cv2.BORDER_CONSTANT,
           ) -> np.ndarray:
    """``cv2.remap`` of an ``(H, W)`` or ``(H, W, C)`` float32 image, any ``C``.

    OpenCV 5.1 interpolates float32 images with exact bilinear weights only for 1, 3 or 4
    channels; 2 or more than 4 channels fall back to weights quantised to 1/32 pixel (errors of
    ~0.02 x the local contrast). So channels go 4 at a time, a 2-channel rest padded to 3.
    """
    if img.ndim == 2:
        return cv2.remap(img, m, None, flag, borderMode=border_mode, borderValue=0)
    C = img.shape[2]
    parts = []
    for s in range(0, C, 4):
        chunk = img[..., s:s + 4]
        k = chunk.shape[2]
        if k == 2:
            chunk = np.concatenate([chunk, np.zeros_like(chunk[..., :1])], axis=2)
        out = cv2.remap(np.ascontiguousarray(chunk), m, None, flag, borderMode=border_mode,
                        borderValue=0)
        parts.append(out.reshape(out.shape[0], out.shape[1], -1)[..., :k])
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=2)


def _weight_map(mask: np.ndarray | None, src_shape: tuple[int, int], m: np.ndarray,
                flag: int) -> np.ndarray:
    """Fraction of interpolation weight that lands on valid source pixels, per output pixel."""
    if mask is None:
        valid = np.ones(src_shape, np.float32)
    else:
        valid = mask.astype(np.float32)
    if flag == cv2.INTER_CUBIC:
        # The 4 x 4 cubic footprint is valid iff the 2 x 2 bilinear one is valid in the mask
        # eroded by 3 x 3.
        valid = cv2.erode(valid, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                          borderValue=0)
        flag = cv2.INTER_LINEAR
    return cv2.remap(valid, m, None, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _check_mask(mask, shape: tuple[int, int], name: str = "mask") -> np.ndarray | None:
    if mask is None:
        return None
    mk = np.asarray(mask)
    if mk.shape != shape:
        raise InputError(name, f"must have shape {shape} (the image's H, W), got {mk.shape}")
    return mk.astype(bool)


def warp_mask(mask, map_xy, *, threshold: float = 0.999, interpolation: str = "linear",
              ) -> np.ndarray:
    """Validity of a warped image.

    Parameters
    ----------
    mask : (Hs, Ws) bool
        Valid pixels of the source image.
    map_xy : (H, W, 2) float32
        Backward map (output pixel -> source position).
    threshold : float
        An output pixel is valid when at least this fraction of its interpolation weight falls
        on valid source pixels inside the image. The default 0.999 means "all bilinear
        neighbours with non-negligible weight are valid" (a neighbour with weight 0, i.e. a
        sample exactly on a pixel row or column, does not count).
    interpolation : {"linear", "nearest", "cubic"}
        The interpolation the data will be warped with (``"cubic"`` checks the 4 x 4
        footprint).

    Returns
    -------
    (H, W) bool
    """
    m = _check_map(map_xy)
    mk = np.asarray(mask)
    if mk.ndim != 2:
        raise InputError("mask", f"must have shape (H, W), got {mk.shape}")
    if not 0.0 < threshold <= 1.0:
        raise InputError("threshold", f"must be in (0, 1], got {threshold!r}")
    flag = _check_interp(interpolation)
    wm = _weight_map(mk.astype(bool), mk.shape, m, flag)
    return wm >= threshold - 1e-6


def warp_image(image, map_xy, *, interpolation: str = "linear", border: float = np.nan,
               mask=None, threshold: float = 0.999) -> np.ndarray:
    """Resample a source image through a backward map.

    ``out[y, x] = image(map_xy[y, x])`` with bilinear (default), nearest or bicubic
    interpolation (``cv2.remap``). Output pixels whose interpolation footprint leaves the image
    or (when ``mask`` is given) touches invalid source pixels are set to ``border``. With
    bilinear interpolation the remaining weight is renormalised, so invalid pixels (which may
    hold anything, NaN included) never leak into valid ones.

    Parameters
    ----------
    image : (Hs, Ws) or (Hs, Ws, C) array_like
        Source image, any number of channels (warped 4 at a time); computed in float32.
    map_xy : (H, W, 2) float32
        ``map_xy[y, x]`` = position ``(xs, ys)`` in ``image`` that output pixel ``(x, y)``
        takes its value from.
    interpolation : {"linear", "nearest", "cubic"}
    border : float
        Value of invalid output pixels (NaN by default; 0 is the other usual choice).
    mask : (Hs, Ws) bool, optional
        Valid source pixels (False = no data). Use :func:`warp_mask` with the same ``map_xy``
        and ``threshold`` for the validity of the result.
    threshold : float
        See :func:`warp_mask`.

    Returns
    -------
    (H, W) or (H, W, C) float32
    """
    m = _check_map(map_xy)
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[0] < 1 or img.shape[1] < 1 or \
            (img.ndim == 3 and img.shape[2] < 1):
        raise InputError("image", f"must have shape (H, W) or (H, W, C), got {img.shape}")
    flag = _check_interp(interpolation)
    if not 0.0 < threshold <= 1.0:
        raise InputError("threshold", f"must be in (0, 1], got {threshold!r}")
    mk = _check_mask(mask, img.shape[:2])
    src = np.ascontiguousarray(img, dtype=np.float32)
    good = finite_pixels(src)
    if mk is not None:
        good &= mk
    if not good.all():
        # a new array, zero where invalid (the caller's array is never touched)
        src = keep_where(src, good, 0.0)
        mk = good
    wm = _weight_map(mk, img.shape[:2], m, flag)
    out = _remap(src, m, flag)
    ok = wm >= threshold - 1e-6
    if flag == cv2.INTER_LINEAR:
        # Renormalise over the valid neighbours (zero-filled or outside ones contribute 0).
        partial = np.nonzero(ok & (wm < 1.0))
        if partial[0].size:
            out[partial] /= wm[partial] if out.ndim == 2 else wm[partial][:, None]
    return keep_where(out, ok, border)


def finite_pixels(img: np.ndarray) -> np.ndarray:
    """Pixels whose every channel is finite: ``np.isfinite(img).all(axis=2)`` as a loop over the
    channels (numpy's reduction over a short last axis is 3-4x slower).

    Parameters
    ----------
    img : (H, W) or (H, W, C) float

    Returns
    -------
    (H, W) bool
    """
    if img.ndim == 2:
        return np.isfinite(img)
    good = np.isfinite(img[..., 0])
    for c in range(1, img.shape[2]):
        good &= np.isfinite(img[..., c])
    return good


def keep_where(img: np.ndarray, where: np.ndarray, fill: float) -> np.ndarray:
    """``np.where(where[..., None], img, fill)`` as a new float32 array, 4–5× faster
    (``cv2.copyTo`` takes a one-channel mask for any number of channels).

    Parameters
    ----------
    img : (H, W) or (H, W, C) float32
    where : (H, W) bool
    fill : float

    Returns
    -------
    (H, W) or (H, W, C) float32
    """
    dst = np.full(img.shape, fill, np.float32)
    return cv2.copyTo(img, where.view(np.uint8), dst)
