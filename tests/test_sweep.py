"""Sweeps: local processes and a local Dask cluster give the same table; failures are named."""

from __future__ import annotations

import os

import pytest

from pipeline.sweep import SINGLE_THREAD_ENV, Task, failures, run_sweep
from tests.sweep_tasks import square, thread_settings


def _tasks():
    return [Task(f"x={x}", square, {"x": x}) for x in (3, -1, 4)]


@pytest.mark.parametrize("workers", [1, 2])
def test_local_sweep_reports_failures_and_completes(workers):
    outcomes = run_sweep(_tasks(), workers=workers)
    assert [o.name for o in outcomes] == ["x=3", "x=-1", "x=4"]
    assert [o.result for o in outcomes if o.ok] == [9, 16]
    (bad,) = failures(outcomes)
    assert bad.name == "x=-1" and "negative input -1" in bad.error


def test_local_workers_run_single_threaded_libraries(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    outcomes = run_sweep([Task(f"t{i}", thread_settings, {"names": SINGLE_THREAD_ENV}) for i in range(2)], workers=2)
    assert all(o.result == {name: "1" for name in SINGLE_THREAD_ENV} for o in outcomes)
    assert os.environ["OPENBLAS_NUM_THREADS"] == "4" and "OMP_NUM_THREADS" not in os.environ   # parent restored


def test_sweep_on_a_local_dask_cluster():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        outcomes = run_sweep(_tasks(), scheduler=cluster.scheduler_address)
    assert [o.result for o in outcomes] == [9, None, 16]
    assert "negative input -1" in failures(outcomes)[0].error


def test_duplicate_names_and_unreachable_scheduler_are_refused():
    with pytest.raises(ValueError, match="unique"):
        run_sweep([Task("a", square, {"x": 1}), Task("a", square, {"x": 2})])
    with pytest.raises(ValueError, match="cannot reach the Dask scheduler"):
        run_sweep(_tasks(), scheduler="tcp://127.0.0.1:1", connect_timeout_s=1.0)
