"""The content-keyed cache behind the registration's per-reference work."""

import threading

import numpy as np
import pytest

from mmbuild.memo import ContentCache, content_key


def test_content_key_sees_content_dtype_and_shape():
    a = np.arange(6, dtype=np.float64)
    assert content_key(a) == content_key(a.copy())
    assert content_key(a) != content_key(a.reshape(2, 3))
    assert content_key(a) != content_key(a.astype(np.float32))
    b = a.copy()
    b[3] += 1e-12
    assert content_key(a) != content_key(b)
    assert content_key(a, None) != content_key(a)
    assert content_key(a[::2]) == content_key(np.ascontiguousarray(a[::2]))


def test_threads_asking_at_once_compute_once_and_the_oldest_is_dropped():
    cache = ContentCache(2)
    calls = []
    inside = threading.Event()
    release = threading.Event()

    def slow():
        calls.append(1)
        inside.set()
        assert release.wait(60)
        return np.ones(3)

    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get("k", slow))) for _ in range(4)]
    threads[0].start()
    assert inside.wait(60)  # the first thread is computing; the others arrive meanwhile
    for t in threads[1:]:
        t.start()
    release.set()
    for t in threads:
        t.join(60)
    assert len(calls) == 1 and len(results) == 4
    assert all(r is results[0] for r in results)
    cache.get("b", lambda: 2)
    cache.get("c", lambda: 3)  # "k" was the oldest of three
    assert len(cache) == 2
    assert cache.get("k", lambda: "again") == "again"
    cache.clear()
    assert len(cache) == 0


def test_a_failed_computation_stores_nothing():
    cache = ContentCache(4)

    def fail():
        raise ValueError("bad mesh")

    with pytest.raises(ValueError, match="bad mesh"):
        cache.get("k", fail)
    assert len(cache) == 0 and cache.get("k", lambda: 5) == 5
    with pytest.raises(ValueError, match="size"):
        ContentCache(0)
