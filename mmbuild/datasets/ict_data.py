"""The ICT-FaceKit data (University of Southern California Institute for Creative Technologies,
MIT licence): the light npz of ``../shared/data/ict-facekit`` loaded as :class:`IctData`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

__all__ = ['DATA_DIR', 'DEFAULT', 'GT_NAMES', 'IctData', 'load_ict', 'random_identity']

#: ``$MMBUILD_SHARED_DATA/ict-facekit`` when that variable is set, else the checkout's
#: ``../shared/data/ict-facekit`` (beside the repository root)
DATA_DIR = Path(os.environ.get("MMBUILD_SHARED_DATA") or Path(__file__).resolve().parents[3] / "shared" / "data") \
    / "ict-facekit"
DEFAULT = DATA_DIR / "ict_facekit_light.npz"
GT_NAMES = ("gt_x", "gt_y", "gt_z")
_CM = 10.0  # the npz is in centimetres


# ---------------------------------------------------------------------------------------
# the data
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class IctData:
    """ICT-FaceKit light, in millimetres (all arrays read-only).

    Attributes
    ----------
    neutral : (V, 3) float64
        The mean neutral head (V = 26719).
    identities : (100, V, 3) float32
        Absolute shapes ``neutral + 1 sigma * PC_i`` (weights ~ N(0, 1)).
    expressions : (53, V, 3) float32
        Absolute expression shapes (weights in [0, 1]).
    expression_names : tuple of str
    triangles : (F, 3) int64
    uv : (T, 2) float64
    triangles_uv : (F, 3) int64
    landmarks68 : (68,) int64
        Vertex ids of the iBUG 68 landmarks.
    n_face, n_narrow : int
        Vertices ``0 .. n_face - 1`` are the face, ``0 .. n_narrow - 1`` the narrow face crop.
    source : str
    """

    neutral: np.ndarray
    identities: np.ndarray
    expressions: np.ndarray
    expression_names: tuple
    triangles: np.ndarray
    uv: np.ndarray
    triangles_uv: np.ndarray
    landmarks68: np.ndarray
    n_face: int
    n_narrow: int
    source: str

    @property
    def n_identity(self) -> int:
        return int(self.identities.shape[0])

    @property
    def n_expression(self) -> int:
        return int(self.expressions.shape[0])

    @property
    def face_triangles(self) -> np.ndarray:
        """(f,) int64 ids of the triangles with every corner a face vertex."""
        return np.flatnonzero((self.triangles < self.n_face).all(1))

    def weights(self, identity=None, expression=None) -> tuple[np.ndarray, np.ndarray]:
        """Validated full-length weights: ``(n_identity,)`` and ``(n_expression,)`` float64.

        ``identity``: up to 100 weights (the rest 0), None = the mean face. ``expression``:
        up to 53 weights, or a dict ``{name: weight}``, None = neutral.
        """
        a = np.zeros(self.n_identity)
        if identity is not None:
            w = np.asarray(identity, dtype=np.float64).ravel()
            if w.size > self.n_identity or not np.isfinite(w).all():
                raise ValueError(f"identity must hold at most {self.n_identity} finite weights, got {w.size}")
            a[: w.size] = w
        b = np.zeros(self.n_expression)
        if isinstance(expression, dict):
            for name, w in expression.items():
                if name not in self.expression_names:
                    raise ValueError(f"unknown expression {name!r}; known: {list(self.expression_names)}")
                b[self.expression_names.index(name)] = float(w)
        elif expression is not None:
            w = np.asarray(expression, dtype=np.float64).ravel()
            if w.size > self.n_expression or not np.isfinite(w).all():
                raise ValueError(f"expression must hold at most {self.n_expression} finite weights, got {w.size}")
            b[: w.size] = w
        return a, b

    def shape(self, identity=None, expression=None, *, vertices=None) -> np.ndarray:
        """``neutral + sum a_i (identities[i] - neutral) + sum b_k (expressions[k] - neutral)``.

        Parameters
        ----------
        identity, expression : see :meth:`weights`
        vertices : (k,) int64, optional
            Evaluate only these vertices (default: all V).

        Returns
        -------
        (k, 3) float64, millimetres
        """
        a, b = self.weights(identity, expression)
        idx = np.arange(self.neutral.shape[0]) if vertices is None else np.asarray(vertices, dtype=np.int64)
        n = self.neutral[idx]
        out = n.copy()
        for w, stack in ((a, self.identities), (b, self.expressions)):
            nz = np.flatnonzero(w)
            if nz.size:
                out += np.tensordot(w[nz], stack[np.ix_(nz, idx)].astype(np.float64), axes=1) - w[nz].sum() * n
        return out

    def identity_directions(self, k: int | None = None, *, vertices=None) -> np.ndarray:
        """(k, n, 3) float64 identity deltas ``identities[i] - neutral`` (mm per unit weight)."""
        k = self.n_identity if k is None else int(k)
        idx = slice(None) if vertices is None else np.asarray(vertices, dtype=np.int64)
        return self.identities[:k][:, idx].astype(np.float64) - self.neutral[idx][None]


def _readonly(a):
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@lru_cache(maxsize=2)
def _load(path: str) -> IctData:
    with np.load(path, allow_pickle=False) as z:
        neutral = z["neutral"].astype(np.float64) * _CM
        ids = z["identities"].astype(np.float32) * np.float32(_CM)
        exps = z["expressions"].astype(np.float32) * np.float32(_CM)
        names = tuple(str(s) for s in z["expression_names"])
        tri = z["triangles"].astype(np.int64)
        uv = z["uv"].astype(np.float64)
        tuv = z["triangles_uv"].astype(np.int64)
        lm = z["landmarks68"].astype(np.int64)
        n_face = int(z["face_vertex_range"][1])
        n_narrow = int(z["narrow_face_vertex_range"][1])
    return IctData(_readonly(neutral), _readonly(ids), _readonly(exps), names, _readonly(tri), _readonly(uv),
                   _readonly(tuv), _readonly(lm), n_face, n_narrow, str(path))


def load_ict(path=DEFAULT) -> IctData:
    """Load ICT-FaceKit light (``np.load(allow_pickle=False)``), converted to millimetres.

    Loaded once per path and process (the arrays are read-only).

    Raises
    ------
    FileNotFoundError
        When the file is absent.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: ICT-FaceKit data not found (see ../shared/data/README.md)")
    return _load(str(path.resolve()))


def random_identity(rng, *, scale: float = 1.0, k: int = 100) -> np.ndarray:
    """(100,) identity weights: the first ``k`` ~ N(0, scale^2), the rest 0."""
    rng = np.random.default_rng(rng)
    a = np.zeros(100)
    a[:k] = scale * rng.standard_normal(k)
    return a
