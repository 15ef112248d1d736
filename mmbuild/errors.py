"""The errors mmbuild raises (:class:`MmbuildError` and its :class:`InputError`) and
:data:`SCAN_FAULTS`, what a bad scan can raise."""

from __future__ import annotations

import numpy as np

__all__ = ["MmbuildError", "InputError", "SCAN_FAULTS"]


class MmbuildError(Exception):
    """Base class of every error mmbuild raises on purpose."""


class InputError(MmbuildError, ValueError):
    """A user file or argument is unusable.

    Parameters
    ----------
    source : str or path-like
        The file (or argument name) at fault.
    problem : str
        What is wrong with it, in words a user can act on.
    """

    def __init__(self, source, problem: str):
        self.source = str(source)
        # one line: a library's multi-line message is joined
        self.problem = "; ".join(ln.strip() for ln in str(problem).splitlines() if ln.strip())
        super().__init__(f"{self.source}: {self.problem}")

    def __reduce__(self):  # picklable: a fault raised on a cluster worker is re-raised here
        return (type(self), (self.source, self.problem))


#: what a bad scan raises: a build records the scan and goes on (a programming error is none
#: of these and still fails loudly)
SCAN_FAULTS = (MmbuildError, ValueError, OSError, np.linalg.LinAlgError)
