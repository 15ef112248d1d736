"""How good is a model: compactness, generalisation and specificity (Davies / Styner et al.).

For ``k = 1 ... K`` components of a model learned from ``N`` registered training scans:

* **compactness** — the fraction of the training data's total variance the first ``k``
  components hold (cumulative, 1 at full rank);
* **generalisation** — leave one scan out, learn the model from the others, reconstruct the
  left-out scan with ``k`` components (least squares); the mean per-vertex distance of the
  reconstruction, averaged over the scans (mm for shape, RGB units for colour);
* **specificity** — random instances of the ``k``-component model (coefficients
  ``~ N(0, λ_j)``), each compared with its nearest training scan; the mean per-vertex
  distance, averaged over the samples.

Shapes are compared after generalised Procrustes alignment (as the model was built);
only the vertices every training scan covers take part (their share is reported).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError

__all__ = ["MetricCurves", "ModelMetrics", "compactness", "evaluate_build", "generalisation", "specificity",
           "metric_curves"]

log = logging.getLogger(__name__)


def _points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 3:
        raise InputError(name, f"must have shape (N >= 3, n, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(name, "must be finite (drop the vertices some scan misses first)")
    return a


def _svd(X: np.ndarray):
    """Mean, orthonormal components (rows) and variances of the rows of ``X`` (N, d)."""
    mean = X.mean(0)
    U, s, Vt = np.linalg.svd(X - mean, full_matrices=False)
    return mean, Vt, s ** 2 / max(len(X) - 1, 1)


def compactness(data: np.ndarray, ks) -> np.ndarray:
    """Cumulative fraction of the total variance held by the first ``k`` components.

    Parameters
    ----------
    data : (N, n, 3) float64
        Training shapes (aligned) or colours.
    ks : sequence of int

    Returns
    -------
    (len(ks),) float64
    """
    X = _points(data, "data").reshape(len(data), -1)
    _, _, var = _svd(X)
    cum = np.cumsum(var) / max(var.sum(), 1e-300)
    return np.array([cum[min(k, len(cum)) - 1] for k in ks])


def _mean_distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm((a - b).reshape(-1, 3), axis=1).mean())


def generalisation(data: np.ndarray, ks) -> np.ndarray:
    """Leave-one-out reconstruction error with ``k`` components (mean per-vertex distance).

    Parameters
    ----------
    data : (N, n, 3) float64
    ks : sequence of int
        Each at most ``N - 2`` (a model of ``N - 1`` scans has ``N - 2`` components).

    Returns
    -------
    (len(ks),) float64
    """
    P = _points(data, "data")
    N = len(P)
    X = P.reshape(N, -1)
    ks = [int(k) for k in ks]
    if max(ks) > N - 2:
        raise InputError("ks", f"at most N - 2 = {N - 2} components for {N} scans, got {max(ks)}")
    err = np.zeros((N, len(ks)))
    for i in range(N):
        mean, V, _ = _svd(np.delete(X, i, axis=0))
        c = V[: max(ks)] @ (X[i] - mean)
        for j, k in enumerate(ks):
            rec = mean + c[:k] @ V[:k]
            err[i, j] = _mean_distance(rec, X[i])
    return err.mean(0)


def specificity(data: np.ndarray, ks, *, n_samples: int = 200, seed: int = 0) -> np.ndarray:
    """Mean distance of random model instances to their nearest training scan.

    Parameters
    ----------
    data : (N, n, 3) float64
        The training data the model is learned from (all of it).
    ks : sequence of int
    n_samples : int
    seed : int

    Returns
    -------
    (len(ks),) float64
    """
    P = _points(data, "data")
    X = P.reshape(len(P), -1)
    mean, V, var = _svd(X)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((int(n_samples), len(var)))
    out = []
    for k in ks:
        k = min(int(k), len(var))
        S = mean + (z[:, :k] * np.sqrt(var[:k])) @ V[:k]
        best = np.full(len(S), np.inf)
        step = max(1, int(2e7 // X.size))  # samples per block: bounded memory
        for a in range(0, len(S), step):
            d = np.linalg.norm((S[a:a + step, None, :] - X[None, :, :]).reshape(-1, len(X), X.shape[1] // 3, 3),
                               axis=3).mean(2)
            best[a:a + step] = d.min(1)
        out.append(best.mean())
    return np.array(out)


@dataclass(frozen=True)
class MetricCurves:
    """Compactness, generalisation and specificity for ``k`` components.

    Attributes
    ----------
    k : (K,) int64
    compactness : (K,) float64
    generalisation : (K,) float64
    specificity : (K,) float64
    """

    k: np.ndarray
    compactness: np.ndarray
    generalisation: np.ndarray
    specificity: np.ndarray

    def to_dict(self, unit: str) -> dict:
        return {"k": self.k.tolist(), "compactness": self.compactness.tolist(),
                f"generalisation_{unit}": self.generalisation.tolist(),
                f"specificity_{unit}": self.specificity.tolist()}


def metric_curves(data: np.ndarray, *, max_components: int | None = None, n_samples: int = 200,
                  seed: int = 0) -> MetricCurves:
    """All three metrics for ``k = 1 ... K`` (``K = min(max_components, N - 2)``).

    Parameters
    ----------
    data : (N, n, 3) float64
    max_components : int, optional
    n_samples : int
    seed : int

    Returns
    -------
    MetricCurves
    """
    N = len(data)
    K = N - 2 if max_components is None else min(int(max_components), N - 2)
    if K < 1:
        raise InputError("data", f"metrics need at least 3 training scans, got {N}")
    ks = np.arange(1, K + 1)
    return MetricCurves(k=ks, compactness=compactness(data, ks), generalisation=generalisation(data, ks),
                        specificity=specificity(data, ks, n_samples=n_samples, seed=seed))


@dataclass(frozen=True)
class ModelMetrics:
    """The metrics of a built model (see :func:`evaluate_build`).

    Attributes
    ----------
    shape : MetricCurves
        In millimetres.
    color : MetricCurves or None
        In RGB units ([0, 1] per channel).
    n_scans : int
    vertex_share : float
        Fraction of the template's vertices every scan covers (the ones evaluated).
    """

    shape: MetricCurves
    color: MetricCurves | None
    n_scans: int
    vertex_share: float

    def to_dict(self) -> dict:
        d = {"n_scans": self.n_scans, "vertex_share": self.vertex_share, "shape": self.shape.to_dict("mm")}
        if self.color is not None:
            d["color"] = self.color.to_dict("rgb")
        return d


def evaluate_build(build_dir, *, max_components: int | None = 20, n_samples: int = 200,
                   seed: int = 0) -> ModelMetrics:
    """Metrics of the model in a build folder, from its registered training scans.

    Parameters
    ----------
    build_dir : path-like
        A :func:`mmbuild.build.pipeline.build` output folder (``correspondence/registered.npz``,
        ``build.toml``).
    max_components : int, optional
    n_samples : int
        Random instances for the specificity.
    seed : int

    Returns
    -------
    ModelMetrics
    """
    from mmbuild.model.procrustes import generalised_procrustes

    path = Path(build_dir) / "correspondence" / "registered.npz"
    if not path.is_file():
        raise InputError(build_dir, "is not a build output folder (no correspondence/registered.npz)")
    with np.load(path, allow_pickle=False) as z:
        shapes, colors, present = z["shapes_scan_frame"], z["colors"], z["present"].astype(bool)
    full = present.all(0)
    if full.sum() < 3:
        raise InputError(path, "fewer than 3 template vertices are covered by every scan")
    log.info("%s: metrics over the %d of %d template vertices every scan covers", build_dir, int(full.sum()),
             full.size)
    S = shapes[:, full]
    mode = "similarity"
    toml = Path(build_dir) / "build.toml"
    if toml.is_file():
        import tomllib

        mode = tomllib.loads(toml.read_text()).get("model", {}).get("gpa", mode)
    if mode != "none":
        S = generalised_procrustes(S, mode=mode).aligned
    shape = metric_curves(S, max_components=max_components, n_samples=n_samples, seed=seed)
    color = None
    C = colors[:, full]
    if np.isfinite(C).all():
        color = metric_curves(C, max_components=max_components, n_samples=n_samples, seed=seed)
    return ModelMetrics(shape=shape, color=color, n_scans=len(S), vertex_share=float(full.mean()))
