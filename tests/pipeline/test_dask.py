"""The build on real Dask clusters: a LocalCluster of 2 worker processes, a scheduler and two
workers started from the command line, and a cluster that loses a worker mid-build. Each must
build the model the in-process build makes."""

import json
import logging
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.datasets.folders import write_synthetic
from mmbuild.engine import DaskEngine, LocalEngine, start_engine
from mmbuild.io.scans import discover_scans

distributed = pytest.importorskip("distributed")

CFG = BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "flow.rounds": 1})


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dask") / "scans"
    write_synthetic(folder, n=5, n_vertices=3000, seed=4, quiet=True)
    return folder


@pytest.fixture(scope="module")
def in_process(scans, tmp_path_factory):
    """The in-process build and its output folder."""
    out = tmp_path_factory.mktemp("one") / "out"
    return build(discover_scans(scans), out, CFG), out


def _assert_same_model(a, b):
    assert a.names == b.names
    np.testing.assert_array_equal(a.present, b.present)
    np.testing.assert_allclose(a.shapes, b.shapes, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(a.colors, b.colors, atol=1e-6, equal_nan=True)
    ca, cb = a.model.shape_components, b.model.shape_components
    assert ca.shape == cb.shape
    for x, y in zip(ca, cb):  # the same components up to sign
        cos = abs(float(np.sum(x * y))) / (np.linalg.norm(x) * np.linalg.norm(y))
        assert cos > 1 - 1e-6
    np.testing.assert_allclose(a.model.shape_variances, b.model.shape_variances, rtol=1e-6)


def _model_arrays(folder):
    with np.load(folder / "model.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_engine_sums_as_a_tree_and_keeps_item_order():
    eng = start_engine(workers=2)
    try:
        assert isinstance(eng, DaskEngine) and eng.workers == 2
        parts = eng.total(lambda i: (np.full(3, float(i)), i), range(7))
        np.testing.assert_array_equal(parts[0], np.full(3, 21.0))
        assert parts[1] == 21
        assert eng.map(lambda i: i * i, range(6)) == [0, 1, 4, 9, 16, 25]
        def fails_at_two(i):  # a local function travels by value to the workers
            if i == 2:
                raise ValueError("two")
            return i

        out = eng.try_map(fails_at_two, range(4))
        assert [o.ok for o in out] == [True, True, False, True]
        assert str(out[2].error) == "two"
    finally:
        eng.close()
    assert isinstance(start_engine(workers=1), LocalEngine)


def test_a_threaded_map_runs_items_at_once_in_order_with_blas_on_one_thread():
    """``try_map(threaded=True)``: two items meet at a barrier (only possible when they run at
    the same time), BLAS runs on one thread inside, results keep the item order, a scan's fault
    is an outcome, any other error is raised, and the bar is told the total."""
    import threading

    from threadpoolctl import threadpool_info

    from mmbuild.errors import InputError

    meet = threading.Barrier(2, timeout=120)
    bars = []

    def bar(it, **kw):
        bars.append(kw)
        return it

    def task(i):
        if i == 3:
            raise InputError(f"scan{i}", "unreadable")
        if i < 2:
            meet.wait()
        return i * i, max((p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"), default=1)

    eng = LocalEngine(bar, threads=2)
    out = eng.try_map(task, range(5), desc="x", threaded=True)
    assert [o.ok for o in out] == [True, True, True, False, True]
    assert [o.value[0] for o in out if o.ok] == [0, 1, 4, 16]
    assert all(o.value[1] == 1 for o in out if o.ok)
    assert "scan3" in str(out[3].error) and bars == [{"desc": "x", "total": 5}]
    with pytest.raises(ZeroDivisionError):
        eng.try_map(lambda i: 1 / i, [1, 0], threaded=True)
    assert [o.value for o in LocalEngine(threads=1).try_map(lambda i: -i, range(3), threaded=True)] == [0, -1, -2]
    with pytest.raises(InputError, match="threads"):
        LocalEngine(threads=0)


def test_the_default_engine_is_this_process_on_two_cores(monkeypatch):
    import os

    from mmbuild.engine import IN_PROCESS_CORES

    monkeypatch.setattr(os, "cpu_count", lambda: IN_PROCESS_CORES)
    assert isinstance(start_engine(), LocalEngine)


def test_a_local_cluster_builds_the_model_of_one_process(scans, in_process, tmp_path):
    eng = start_engine(workers=2)
    try:
        # and the PCA over blocks of scans on disk, its tasks on the cluster
        res = build(discover_scans(scans), tmp_path / "out", CFG.replace({"model.pca": "streamed"}), engine=eng)
    finally:
        eng.close()
    _assert_same_model(in_process[0], res)
    assert not res.failed and not (tmp_path / "out" / "cache" / "pca").exists()


def test_a_build_through_a_scheduler_started_from_the_command_line(scans, in_process, tmp_path):
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--scheduler-file",
                               str(sched_file), "--port", "0", "--dashboard-address", ":0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]
    try:
        for _ in range(600):
            if sched_file.exists() and sched_file.stat().st_size > 0:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                           "--nthreads", "1", "--nworkers", "1", "--no-dashboard"],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
        with distributed.Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=120)
        config = tmp_path / "build.toml"
        config.write_text("[uv]\nsize = 128\n[template]\nspacing = 2.0\n[flow]\nrounds = 1\n")
        run = subprocess.run([sys.executable, "-m", "mmbuild", "build", str(scans), "-o", str(tmp_path / "out"),
                              "--config", str(config), "--scheduler", address, "-q"],
                             capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, run.stderr
        assert "dashboard" in run.stdout
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    ours, ref = _model_arrays(tmp_path / "out"), _model_arrays(in_process[1])
    np.testing.assert_allclose(ours["mean_shape"], ref["mean_shape"], atol=1e-6)
    np.testing.assert_allclose(np.abs(np.einsum("kvd,kvd->k", ours["shape_components"], ref["shape_components"])),
                               1.0, atol=1e-6)


class _KillAtStage(logging.Handler):
    """Kills one worker process (SIGKILL) when the build logs the start of ``stage``."""

    def __init__(self, stage, pid):
        super().__init__(logging.INFO)
        self.stage, self.pid, self.killed = stage, pid, False

    def emit(self, record):
        if not self.killed and record.getMessage() == f"stage {self.stage}":
            os.kill(self.pid, signal.SIGKILL)
            self.killed = True


def test_a_worker_lost_mid_build_changes_nothing(scans, in_process, tmp_path):
    eng = start_engine(workers=2)
    log = logging.getLogger("mmbuild.build")
    try:
        pids = sorted(eng.client.run(os.getpid).values())
        handler = _KillAtStage("align", pids[0])
        log.addHandler(handler)
        old = log.level
        log.setLevel(logging.INFO)
        try:
            res = build(discover_scans(scans), tmp_path / "out", CFG, engine=eng)
        finally:
            log.removeHandler(handler)
            log.setLevel(old)
        assert handler.killed
    finally:
        eng.close()
    _assert_same_model(in_process[0], res)


def test_streamed_pca_on_a_cluster_equals_the_in_memory_pca(tmp_path):
    from mmbuild.model.pca import pca
    from mmbuild.model.streamed import RowStore, pca_streamed

    rng = np.random.default_rng(2)
    X = rng.standard_normal((24, 4)) @ rng.standard_normal((4, 240)) + 0.01 * rng.standard_normal((24, 240))
    M = np.ones(X.shape, bool)
    M[::3, 50:90] = False
    ref = pca(X, mask=M, variance_fraction=0.999)
    eng = start_engine(workers=2)
    try:
        got = pca_streamed(RowStore.write(tmp_path / "rows", X, M, rows_per_block=8), variance_fraction=0.999,
                           engine=eng)
    finally:
        eng.close()
    assert got.n_components == ref.n_components
    np.testing.assert_allclose(got.eigenvalues, ref.eigenvalues, rtol=1e-8)
    np.testing.assert_allclose(np.abs(np.sum(got.components * ref.components, axis=1)), 1.0, atol=1e-9)


def test_split_half_flow_on_a_cluster_moves_the_maps_as_this_process_does(tmp_path):
    """The unanchored split-half flow rounds on a LocalCluster (half means summed on the
    workers, flows and maps there, the gains here): the maps equal this process's."""
    import cv2

    from mmbuild.align.groupwise import groupwise_flow
    from mmbuild.align.warps import identity_map

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.random((112, 112)).astype(np.float32), (0, 0), 2.5)[..., None]
    feats = [np.roll(base, (k % 3 - 1, 2 - k), axis=(0, 1))[8:104, 8:104] for k in range(5)]
    mask = np.ones((96, 96), bool)

    def run(engine, folder):
        folder.mkdir()
        for i in range(5):
            np.save(folder / f"{i}.npy", identity_map((96, 96)))
        hist = groupwise_flow(5, lambda i: (feats[i], mask), lambda i: np.load(folder / f"{i}.npy"),
                              lambda i, m: np.save(folder / f"{i}.npy", m), rounds=2, scale=0.5, split_half=True,
                              engine=engine)
        return np.stack([np.load(folder / f"{i}.npy") for i in range(5)]), hist

    here, h_here = run(None, tmp_path / "here")
    eng = start_engine(workers=2)
    try:
        there, h_there = run(eng, tmp_path / "there")
    finally:
        eng.close()
    assert not np.allclose(here, identity_map((96, 96))[None], atol=0.5)  # the maps moved
    np.testing.assert_allclose(there, here, atol=1e-4)
    assert [h.reliability for h in h_there] == pytest.approx([h.reliability for h in h_here], abs=1e-6)
