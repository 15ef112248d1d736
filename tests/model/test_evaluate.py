"""Model metrics reproduce known answers on data with a known covariance."""

import numpy as np
import pytest

from mmbuild.errors import InputError
from mmbuild.model.evaluate import compactness, generalisation, metric_curves, specificity


def _known(n=30, n_vertices=50, sd=(5.0, 3.0, 2.0, 1.0), seed=0):
    """Shapes mean + U diag(s) V^T with centred orthonormal U (N x r) and orthonormal V (3n x r):
    the sample variances are exactly s^2 / (N - 1)."""
    rng = np.random.default_rng(seed)
    r = len(sd)
    U = np.linalg.qr(rng.standard_normal((n, r)) - 0.0)[0]
    U -= U.mean(0)
    U = np.linalg.qr(U)[0]  # still centred: the mean direction was removed before
    V = np.linalg.qr(rng.standard_normal((3 * n_vertices, r)))[0]
    s = np.asarray(sd) * np.sqrt(n - 1)
    mean = rng.standard_normal(3 * n_vertices) * 20
    X = mean + (U * s) @ V.T
    return X.reshape(n, n_vertices, 3), np.asarray(sd) ** 2


def test_compactness_is_exact():
    data, var = _known()
    ks = [1, 2, 3, 4, 6]
    want = np.cumsum(var) / var.sum()
    np.testing.assert_allclose(compactness(data, ks), [want[0], want[1], want[2], 1.0, 1.0], atol=1e-12)


def test_generalisation_falls_with_k_and_vanishes_at_full_rank():
    data, _ = _known()
    g = generalisation(data, [1, 2, 3, 4, 5])
    assert g[0] > g[1] > g[2] > g[3] and g[0] > 0.3
    assert g[3] < 1e-9 and g[4] < 1e-9  # four components span the data: left-out scans are exact
    with pytest.raises(InputError, match="N - 2"):
        generalisation(data, [29])


def test_specificity_of_a_dense_one_component_model_is_near_zero():
    # 400 scans along one direction: every model instance has a training scan close by
    data, var = _known(n=400, sd=(4.0,))
    spec = specificity(data, [1], n_samples=100)
    spread = np.sqrt(var[0]) * np.linalg.norm(np.ones(3)) / np.sqrt(3)
    assert spec[0] < 0.05 * spread
    # and a model instance far from the data (k components of noise-free data never leave it)
    far = specificity(_known(n=12, sd=(4.0, 3.0, 2.0))[0], [1, 3], n_samples=100)
    assert far[0] > spec[0]


def test_metric_curves_shapes_and_bounds():
    data, _ = _known(n=10)
    m = metric_curves(data, max_components=5, n_samples=20)
    assert m.k.tolist() == [1, 2, 3, 4, 5]
    assert np.all(np.diff(m.compactness) >= -1e-12) and m.compactness[-1] <= 1 + 1e-12
    assert m.to_dict("mm")["generalisation_mm"] == m.generalisation.tolist()


def test_gram_metrics_equal_the_direct_definitions():
    """Generalisation by one Gram matrix = an SVD per left-out scan; specificity's nearest-of-three
    = the nearest by mean distance over all scans (random data, no shared structure)."""
    rng = np.random.default_rng(5)
    data = rng.standard_normal((9, 40, 3)) * np.linspace(1.0, 3.0, 40)[None, :, None]
    X = data.reshape(9, -1)
    ks = [1, 3, 7]
    direct = np.zeros(len(ks))
    for i in range(9):
        O = np.delete(X, i, axis=0)
        m = O.mean(0)
        _, _, Vt = np.linalg.svd(O - m, full_matrices=False)
        for j, k in enumerate(ks):
            rec = m + (Vt[:k] @ (X[i] - m)) @ Vt[:k]
            direct[j] += np.linalg.norm((rec - X[i]).reshape(-1, 3), axis=1).mean() / 9
    np.testing.assert_allclose(generalisation(data, ks), direct, rtol=1e-9)
    # specificity: the same samples (the same components), nearest by mean distance over all scans
    from mmbuild.model.evaluate import _svd

    m, Vt, var = _svd(X)
    z = np.random.default_rng(0).standard_normal((50, len(var)))
    for k in (1, 4):
        S = m + (z[:, :k] * np.sqrt(var[:k])) @ Vt[:k]
        d = np.linalg.norm((S[:, None] - X[None]).reshape(50, 9, -1, 3), axis=3).mean(2)
        np.testing.assert_allclose(specificity(data, [k], n_samples=50, seed=0)[0], d.min(1).mean(), rtol=1e-6)  # float32


def test_texture_consistency_known_variances():
    from mmbuild.model.evaluate import texture_consistency

    rng = np.random.default_rng(2)
    base = rng.random((50, 3))
    a = np.stack([base + d for d in (-0.1, 0.1)])  # subject a: variance 0.01 everywhere
    b = np.stack([base, base, base])  # subject b: identical scans
    colors = np.concatenate([a, b, base[None]])
    present = np.ones((6, 50), bool)
    present[2, :10] = False  # the first 10 vertices are missing in one of b's scans
    out = texture_consistency(colors, present, np.array(["a", "a", "b", "b", "b", ""]))
    assert set(out) == {"a", "b"}  # the scan without a subject is left out
    np.testing.assert_allclose(out["a"][0], 0.01, rtol=1e-12)
    assert out["a"][1] == 50 and out["b"][1] == 40 and out["b"][0] < 1e-30
