"""Progress bars for long stages (one per stage); the library logs, it never prints."""

from __future__ import annotations

__all__ = ["progress"]


def progress(enabled: bool = True):
    """A wrapper ``bar(iterable, desc=..., **kw)``: a tqdm bar per stage, or the iterable itself.

    Parameters
    ----------
    enabled : bool

    Returns
    -------
    callable
    """
    if not enabled:
        return lambda it, **kw: it
    from tqdm import tqdm

    return lambda it, **kw: tqdm(it, dynamic_ncols=True, unit="scan", **kw)
