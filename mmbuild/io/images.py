"""Texture and UV images through OpenImageIO: ``(H, W, C) float32``, row 0 at the top.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from mmbuild.errors import InputError
from mmbuild.io.files import _atomic_write, _existing_file

log = logging.getLogger(__name__)

_IMAGE_WRITE_SUFFIXES = (".exr", ".png", ".jpg", ".jpeg")


def _as_unit_float(array, what: str) -> np.ndarray:
    """Image-like array to float32, integer types scaled to [0, 1]."""
    a = np.asarray(array)
    if a.dtype == bool:
        raise ValueError(f"{what} must be numeric, got dtype bool")
    if np.issubdtype(a.dtype, np.integer):
        info = np.iinfo(a.dtype)
        if info.min < 0:
            raise ValueError(f"{what} of signed integer dtype {a.dtype} is ambiguous; "
                             "pass uint8, uint16 or float")
        return (a.astype(np.float64) / info.max).astype(np.float32)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{what} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float32, copy=False)





def load_image(path, *, channels=None) -> np.ndarray:
    """Read an image through OpenImageIO.

    Parameters
    ----------
    path : path-like
        Any format OpenImageIO reads (PNG, JPEG, TIFF, EXR, ...). Only the first
        subimage and its full-resolution level are read.
    channels : sequence of str, optional
        Channel names to return, in this order (e.g. ``("X", "Y", "Z")`` for an
        EXR written with those names; EXR stores channels alphabetically, so this
        is how to get a custom order back). Default: all channels in file order.

    Returns
    -------
    (H, W, C) float32
        Row 0 at the top. 8/16-bit integer data scaled to ``[0, 1]``; float data
        as stored; alpha as stored (PNG colour is not premultiplied on read).

    Raises
    ------
    InputError
        The file is missing, not an image OpenImageIO can read, truncated, or
        lacks a requested channel.
    """
    path = _existing_file(path)
    with _stderr_to_log(path):
        return _load_image(path, channels)


@contextlib.contextmanager
def _stderr_to_log(path):
    """Route what C libraries (libpng, libjpeg) write to the process's stderr during a read
    into the debug log: the reader's own error message says what went wrong."""
    fd = 2  # what C libraries write to, whatever Python's sys.stderr is
    try:
        saved = os.dup(fd)
    except OSError:  # no stderr at all
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            if sys.stderr is not None:
                sys.stderr.flush()
            os.dup2(tmp.fileno(), fd)
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace").strip()
            if text:
                log.debug("%s: library messages while reading: %s", path, text)


def _load_image(path: Path, channels) -> np.ndarray:
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # keep alpha as stored: no premultiplication
    inp = oiio.ImageInput.open(str(path), config)
    if inp is None:
        err = oiio.geterror() or "unknown format"
        raise InputError(path, f"cannot be read as an image ({err.strip()})")
    try:
        spec = inp.spec()
        names = list(spec.channelnames)
        # 8/16-bit data is read natively and scaled here, so a value k comes back as the
        # correctly rounded float32(k / 255) (OpenImageIO's own conversion is off by an ulp)
        native = next((t for t in (oiio.UINT8, oiio.UINT16) if spec.format == t), None)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, native or oiio.FLOAT)
        if native is not None and pixels is not None:
            top = 255 if native == oiio.UINT8 else 65535
            # k -> float32(k / top), correctly rounded, by table lookup (one gather, no float64 copy)
            lut = (np.arange(top + 1, dtype=np.float64) / top).astype(np.float32)
            pixels = lut[np.asarray(pixels)]
        err = inp.geterror() if inp.has_error else ""
        if pixels is None or err:
            raise InputError(path, f"image data could not be decoded (truncated or corrupt?): "
                                   f"{(err or oiio.geterror() or 'read failed').strip()}")
        orientation = spec.get_int_attribute("Orientation", 1)
    finally:
        inp.close()
    if orientation != 1:
        log.warning("%s: EXIF orientation %d ignored; pixels are used as stored", path, orientation)
    img = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if channels is not None:
        missing = [c for c in channels if c not in names]
        if missing:
            raise InputError(path, f"has no channel(s) {missing}; it has {names}")
        img = img[:, :, [names.index(c) for c in channels]]
    return np.ascontiguousarray(img)


def _default_channel_names(c: int) -> tuple[str, ...]:
    return {1: ("Y",), 2: ("R", "G"), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}[c]


def write_image(path, array, *, half: bool = False, bits: int = 8, channels=None,
                compression: str | None = None) -> Path:
    """Write an image through OpenImageIO, atomically.

    Parameters
    ----------
    path : path-like
        ``.exr`` (float32, or half with ``half=True``), ``.png`` (8- or 16-bit) or
        ``.jpg`` / ``.jpeg`` (8-bit, 1 or 3 channels).
    array : (H, W) or (H, W, C) array, C in 1..4
        Row 0 at the top. Float data is written to PNG/JPEG as
        ``round(clip(x, 0, 1) * (2**bits - 1))``; uint8/uint16 input is first
        scaled to ``[0, 1]`` by its type's maximum (so uint8 data written as 8-bit
        comes back bit-exact). A fourth channel is alpha; colour is written as
        given (not un-premultiplied).
    half : bool
        EXR only: store 16-bit half floats instead of float32.
    bits : {8, 16}
        PNG only: bit depth (JPEG is always 8).
    channels : sequence of str, optional
        Channel names, one per channel (default ``Y`` / ``RG`` / ``RGB`` / ``RGBA``).
        Meaningful for EXR; see :func:`load_image` for reading them back by name.
    compression : str, optional
        EXR compression (``"none"``, ``"zip"``, ``"piz"``, ``"dwaa"``, ...);
        default OpenImageIO's (zip).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _IMAGE_WRITE_SUFFIXES:
        raise InputError(path, f"unsupported image format '{suffix}' for writing "
                               f"(use one of {', '.join(_IMAGE_WRITE_SUFFIXES)})")
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or not 1 <= a.shape[2] <= 4 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"array must have shape (H, W) or (H, W, C) with C in 1..4, "
                         f"got {np.shape(array)}")
    h, w, c = a.shape
    names = tuple(channels) if channels is not None else _default_channel_names(c)
    if len(names) != c:
        raise ValueError(f"channels names {len(names)} channel(s) {names} but array has {c}")
    f = _as_unit_float(a, "array")
    if suffix == ".exr":
        if bits != 8:
            raise ValueError("bits applies to PNG only; use half=True for 16-bit EXR")
        data, fmt = np.ascontiguousarray(f, dtype=np.float32), (oiio.HALF if half else oiio.FLOAT)
    else:
        if half:
            raise ValueError(f"half=True needs an .exr path, got '{suffix}'")
        if bits not in (8, 16) or (bits == 16 and suffix != ".png"):
            raise ValueError(f"bits must be 8 (or 16 for PNG), got {bits} for '{suffix}'")
        if suffix != ".png" and c not in (1, 3):
            raise ValueError(f"JPEG stores 1 or 3 channels, got {c}")
        if not np.isfinite(f).all():
            raise ValueError("array contains NaN/inf, which an integer image cannot store")
        top = 255 if bits == 8 else 65535
        dtype = np.uint8 if bits == 8 else np.uint16
        data = np.rint(np.clip(f.astype(np.float64), 0.0, 1.0) * top).astype(dtype)
        fmt = oiio.UINT8 if bits == 8 else oiio.UINT16
    spec = oiio.ImageSpec(w, h, c, fmt)
    spec.channelnames = names
    spec.attribute("oiio:UnassociatedAlpha", 1)  # colour is not premultiplied by alpha
    if suffix == ".exr" and compression is not None:
        spec.attribute("compression", str(compression))
    if suffix == ".png":
        spec.attribute("png:compressionLevel", 1)  # ~3x faster than the default 6, ~10% larger

    def write(tmp):
        out = oiio.ImageOutput.create(str(tmp))
        if out is None:
            raise OSError(f"{path}: OpenImageIO has no writer: {oiio.geterror()}")
        try:
            if not out.open(str(tmp), spec):
                raise OSError(f"{path}: cannot open for writing: {out.geterror()}")
            if not out.write_image(data):
                raise OSError(f"{path}: writing failed: {out.geterror()}")
        finally:
            out.close()

    return _atomic_write(path, write)


def _texture_argument(texture) -> np.ndarray:
    """A ``texture=`` argument (path or array) as (H, W, C) float32."""
    if isinstance(texture, (str, os.PathLike)):
        return load_image(texture)
    t = _as_unit_float(texture, "texture")
    if t.ndim == 2:
        t = t[:, :, None]
    if t.ndim != 3 or t.shape[2] not in (1, 2, 3, 4):
        raise InputError("texture", f"must have shape (H, W) or (H, W, C) with C in 1..4, "
                                    f"got {np.shape(texture)}")
    return t
