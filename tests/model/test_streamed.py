"""PCA over row blocks on disk equals the in-memory PCA, with and without missing entries."""

import numpy as np
import pytest

from mmbuild.errors import InputError
from mmbuild.model.pca import pca
from mmbuild.model.streamed import RowStore, pca_streamed


def _data(rng, n=30, d=300, rank=5, holes=True):
    X = rng.standard_normal((n, rank)) @ rng.standard_normal((rank, d)) * 3 + rng.standard_normal(d) * 10
    X += 0.05 * rng.standard_normal((n, d))
    M = np.ones((n, d), bool)
    if holes:
        for i in range(0, n, 2):  # contiguous holes, as a scan's missing region
            s = rng.integers(0, d - 40)
            M[i, s:s + 40] = False
        X[~M] = np.nan
    return X, M


def _assert_same(a, b):
    assert a.n_components == b.n_components
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-8)
    np.testing.assert_allclose(a.eigenvalues, b.eigenvalues, rtol=1e-8)
    np.testing.assert_allclose(np.abs(np.sum(a.components * b.components, axis=1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(a.total_variance, b.total_variance, rtol=1e-10)
    np.testing.assert_allclose(a.noise_variance, b.noise_variance, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(np.abs(a.scores), np.abs(b.scores), atol=1e-7)


@pytest.mark.parametrize("holes", [False, True])
def test_streamed_pca_equals_the_in_memory_pca(tmp_path, holes):
    rng = np.random.default_rng(3)
    X, M = _data(rng, holes=holes)
    ref = pca(X, mask=M if holes else None, variance_fraction=0.999)
    store = RowStore.write(tmp_path / "rows", X, M, rows_per_block=7)
    assert store.n_blocks == 5 and store.n_rows == 30
    got = pca_streamed(store, variance_fraction=0.999)
    _assert_same(got, ref)
    assert got.converged and (got.n_iter > 0) == holes


def test_streamed_pca_refuses_tall_data_and_empty_columns(tmp_path):
    rng = np.random.default_rng(0)
    with pytest.raises(InputError, match="more rows"):
        pca_streamed(RowStore.write(tmp_path / "tall", rng.standard_normal((20, 5))))
    X = rng.standard_normal((4, 10))
    M = np.ones_like(X, bool)
    M[:, 3] = False
    with pytest.raises(InputError, match="no present entry"):
        pca_streamed(RowStore.write(tmp_path / "empty", X, M, rows_per_block=2))
