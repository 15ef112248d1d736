"""Files a scan refers to, and atomic writes: a temporary name in the destination folder, then
a rename, so a failed or killed write never leaves a partial file behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError

log = logging.getLogger(__name__)


def _existing_file(path) -> Path:
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        if p.is_symlink():
            raise InputError(p, "is a broken symbolic link (its target does not exist)") from None
        raise InputError(p, "file does not exist") from None
    except OSError as exc:  # ELOOP, EACCES, ENAMETOOLONG...
        raise InputError(p, f"cannot be opened ({exc.strerror or exc})") from None
    import stat

    if stat.S_ISDIR(st.st_mode):
        raise InputError(p, "is a folder, not a file")
    if not stat.S_ISREG(st.st_mode):
        kind = ("a character device" if stat.S_ISCHR(st.st_mode) else "a block device" if stat.S_ISBLK(st.st_mode)
                else "a named pipe" if stat.S_ISFIFO(st.st_mode) else "a socket" if stat.S_ISSOCK(st.st_mode)
                else "not a regular file")
        raise InputError(p, f"is {kind}, not a regular file")
    if not os.access(p, os.R_OK):
        raise InputError(p, "cannot be read (permission denied)")
    return p


def _inside(path: Path, target: Path, what: str, allow: bool) -> Path:
    """Refuse a file a scan refers to (texture, material library) outside the scan's folder tree."""
    if allow:
        return target
    # lexically (``..`` and absolute paths), so a folder of symbolic links the user made still works
    base = os.path.normpath(os.path.abspath(path.parent))
    ok = os.path.normpath(os.path.abspath(target)).startswith(base + os.sep)
    if not ok:
        raise InputError(path, f"{what} '{target}' lies outside the scan's folder {path.parent}; refused "
                               "(allow_outside=True / --allow-outside-paths follows it)")
    return target


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path next to ``path`` that is renamed onto ``path`` when the block ends
    without error, and removed when it raises (or was never written).

    The temporary file lives in the destination folder (so the rename is atomic) and keeps
    the destination's suffix (OpenImageIO and h5py take the format from it); its name starts
    with a dot and holds ``.tmp`` (a killed build's leftovers are removed on its next run).

    Raises
    ------
    InputError
        The destination folder does not exist, or the rename fails.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise InputError(path, f"cannot write: the folder {folder} does not exist")
    tmp = folder / f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}.tmp{path.suffix}"
    try:
        yield tmp
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise InputError(path, f"cannot write: {exc.strerror or exc}") from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _atomic_write(path, write) -> Path:
    """Call ``write(tmp_path)`` under :func:`atomic_path`; returns ``path``."""
    with atomic_path(path) as tmp:
        write(tmp)
    return Path(path)


def _write_bytes_atomic(path, data: bytes) -> Path:
    def write(tmp):
        with open(tmp, "xb") as fh:
            fh.write(data)
    return _atomic_write(path, write)


def save_text(path, text: str) -> Path:
    """Write a text file atomically."""
    return _write_bytes_atomic(path, text.encode("utf-8"))


def save_json(path, obj) -> Path:
    """Write a JSON file atomically."""
    return save_text(path, json.dumps(obj, indent=2))


def save_npy(path, array) -> Path:
    """Write one array as ``.npy`` atomically (read it back with ``allow_pickle=False``)."""
    a = np.asarray(array)
    if a.dtype == object:
        raise ValueError(f"{path}: object arrays are not written (they would need pickle)")
    return _atomic_write(path, lambda tmp: np.save(tmp, a, allow_pickle=False))


def save_npz(path, arrays: dict) -> Path:
    """Write several arrays as ``.npz`` atomically."""
    return _atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def _decode_text(data: bytes, path, what: str) -> str:
    if b"\x00" in data:
        raise InputError(path, f"contains binary data; it is not a text {what} file (corrupt?)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def write_failed(folder, failed: list) -> None:
    """Write ``folder/failed.json`` (the scans a command skipped, with the reason), or remove a
    stale one when nothing failed."""
    path = Path(folder) / "failed.json"
    if failed:
        save_json(path, failed)
    elif path.exists():
        path.unlink()
