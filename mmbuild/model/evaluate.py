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
           "metric_curves", "texture_consistency"]

log = logging.getLogger(__name__)


def _points(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 3:
        raise InputError(name, f"must have shape (N >= 3, n, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(name, "must be finite (drop the vertices some scan misses first)")
    return a


def _svd(X: np.ndarray):
    """Mean, orthonormal components (rows) and variances of the rows of ``X`` (N, d), from the
    N x N Gram matrix (N << d for registered meshes: N^2 d work instead of an SVD of X)."""
    N = len(X)
    mean = X.mean(0)
    A = X - mean
    w, U = np.linalg.eigh(A @ A.T)
    order = np.argsort(w)[::-1]
    w, U = w[order], U[:, order]
    keep = w > 1e-12 * max(w[0], 1e-300)
    w, U = w[keep], U[:, keep]
    Vt = (U.T @ A) / np.sqrt(w)[:, None]
    return mean, Vt, w / max(N - 1, 1)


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
    A = X - X.mean(0)
    var = np.clip(np.linalg.eigvalsh(A @ A.T)[::-1], 0.0, None)
    cum = np.cumsum(var) / max(var.sum(), 1e-300)
    return np.array([cum[min(k, len(cum)) - 1] for k in ks])


def _row_distances(D: np.ndarray) -> np.ndarray:
    """Mean per-vertex length of each row of ``D`` (r, 3 n), xyz interleaved."""
    sq = np.square(D).reshape(len(D), -1, 3)
    return np.sqrt(sq.sum(2)).mean(1, dtype=np.float64)


def generalisation(data: np.ndarray, ks) -> np.ndarray:
    """Leave-one-out reconstruction error with ``k`` components (mean per-vertex distance).

    Each left-out scan is reconstructed by the PCA of the other ``N - 1``; every PCA comes from
    the one Gram matrix of all scans (centred on the others' mean), and the reconstructions for
    all ``k`` at once as one product with the data.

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
    K = max(ks)
    G = X @ X.T
    total = X.sum(0)
    err = np.zeros((N, len(ks)))
    M = N - 1
    for i in range(N):
        o = np.delete(np.arange(N), i)
        Go = G[np.ix_(o, o)]
        J = np.eye(M) - 1.0 / M
        w, U = np.linalg.eigh(J @ Go @ J)  # Gram of the others, centred
        order = np.argsort(w)[::-1][:K]
        w, U = np.clip(w[order], 1e-300, None), U[:, order]
        # A (x_i - m) for the centred others A = O - m, from G alone
        b = J @ (G[o, i] - Go.mean(1))
        c = (U.T @ b) / w  # coefficient of x_i on component j, divided by its singular value
        # residual_k = (x_i - m) - A^T sum_{j<=k} u_j c_j: all k as rows of one product with X
        Wk = np.cumsum((U * c[None, :]).T, axis=0)  # (K, M): row k-1 = sum_{j<=k} c_j u_j
        Wk = Wk[[k - 1 for k in ks]]
        Wf = np.zeros((len(ks), N))
        Wf[:, o] = Wk - Wk.mean(1, keepdims=True)  # A^T w = O^T (J w)
        m = (total - X[i]) / M
        R = (X[i] - m)[None, :] - Wf @ X
        err[i] = _row_distances(R)
    return err.mean(0)


def specificity(data: np.ndarray, ks, *, n_samples: int = 200, seed: int = 0) -> np.ndarray:
    """Mean distance of random model instances to their nearest training scan.

    The nearest training scans are found by Euclidean distance in the model's coordinates
    (exact: the training scans lie in the span of the full model); the mean per-vertex
    distance is then taken to the nearest of the closest three (the mean-distance and the
    Euclidean orders agree on nearly every sample).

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
    T = (X - mean) @ V.T  # training scans in model coordinates (N, r)
    X32 = X.astype(np.float32)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((int(n_samples), len(var)))
    n_cand = min(3, len(X))
    out = []
    for k in ks:
        k = min(int(k), len(var))
        Z = np.zeros_like(z)
        Z[:, :k] = z[:, :k] * np.sqrt(var[:k])
        d2 = ((Z[:, None, :] - T[None, :, :]) ** 2).sum(2)  # (S, N)
        cand = np.argsort(d2, axis=1)[:, :n_cand]
        best = np.full(len(Z), np.inf)
        for a in range(0, len(Z), 16):  # blocks of samples: bounded memory, float32 distances
            S = (mean + Z[a:a + 16, :k] @ V[:k]).astype(np.float32)
            for c in range(n_cand):
                best[a:a + 16] = np.minimum(best[a:a + 16], _row_distances(S - X32[cand[a:a + 16, c]]))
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
    texture_consistency : dict or None
        With subjects in ``scans.csv`` (several scans of one person):
        ``{"mean": float, "subjects": {subject: float}, "n_vertices": {subject: int}}``, see
        :func:`texture_consistency`.
    """

    shape: MetricCurves
    color: MetricCurves | None
    n_scans: int
    vertex_share: float
    texture_consistency: dict | None = None

    def to_dict(self) -> dict:
        d = {"n_scans": self.n_scans, "vertex_share": self.vertex_share, "shape": self.shape.to_dict("mm")}
        if self.color is not None:
            d["color"] = self.color.to_dict("rgb")
        if self.texture_consistency is not None:
            d["texture_consistency"] = self.texture_consistency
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
        subjects = z["subjects"] if "subjects" in z.files and z["subjects"].size else None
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
    tc = None
    if subjects is not None and np.isfinite(colors[present]).all():
        per = texture_consistency(colors, present, subjects)
        if per:
            tc = {"mean": float(np.mean([v for v, _ in per.values()])),
                  "subjects": {k: v for k, (v, _) in per.items()},
                  "n_vertices": {k: c for k, (_, c) in per.items()}}
    return ModelMetrics(shape=shape, color=color, n_scans=len(S), vertex_share=float(full.mean()),
                        texture_consistency=tc)


def texture_consistency(colors: np.ndarray, present: np.ndarray, subjects) -> dict:
    """Texture consistency of "Functional Faces" (Table 1): within each subject, the variance of
    each registered vertex's colour over the subject's scans, averaged over the colour channels
    and the vertices every one of those scans covers. Skin albedo does not change with
    expression, so 0 means perfect correspondence.

    Parameters
    ----------
    colors : (N, n, 3) float64
        Registered colours (RGB in [0, 1]).
    present : (N, n) bool
    subjects : (N,) str
        Subject of each scan ("" = none: left out).

    Returns
    -------
    dict
        ``{subject: (variance, vertices used)}`` for the subjects with at least two scans.
    """
    C = np.asarray(colors, dtype=np.float64)
    P = np.asarray(present, dtype=bool)
    subj = np.asarray(subjects).astype(str)
    if C.ndim != 3 or C.shape[2] != 3 or P.shape != C.shape[:2] or subj.shape != (C.shape[0],):
        raise InputError("colors", f"must be (N, n, 3) with present (N, n) and subjects (N,), got {C.shape}, "
                                   f"{P.shape}, {subj.shape}")
    out = {}
    for s in sorted(set(subj) - {""}):
        rows = np.flatnonzero(subj == s)
        if len(rows) < 2:
            continue
        common = P[rows].all(0) & np.isfinite(C[rows]).all((0, 2))
        if not common.any():
            continue
        out[s] = (float(C[rows][:, common].var(axis=0, ddof=0).mean()), int(common.sum()))
    return out
