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
