"""Sweeps: many independent tasks over local processes, or over a Dask cluster with ``scheduler=ADDRESS``.

A sweep is a list of named :class:`Task`\\ s; :func:`run_sweep` runs them and returns one
:class:`Outcome` per task, in the tasks' order, whether it succeeded or not: a failed task is reported by
name with its error and the rest of the sweep still completes.

Local worker processes are started fresh (``spawn``) with one thread per numerical library
(:data:`SINGLE_THREAD_ENV`): the parallelism is the processes. Forked workers would inherit the
parent's BLAS thread pool, and a multithreaded OpenBLAS turned a closed-loop scan's small LAPACK
calls into 6x the CPU time (spinning threads) and 6x the wall time on this two-core machine.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

from pipeline.progress import say


# Thread-count variables of the numerical libraries, set to 1 in local worker processes.
SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                     "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass(frozen=True)
class Task:
    """One unit of a sweep: ``fn(**kwargs)`` under a unique ``name``. ``fn`` must be importable (picklable)."""

    name: str
    fn: Callable[..., Any]
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Outcome:
    """The result of a task, or the error that stopped it."""

    name: str
    result: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def _call(task: Task) -> Any:
    return task.fn(**task.kwargs)


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}\n" + "".join(traceback.format_exception(exc)[-3:])


def run_sweep(tasks: list[Task], workers: int | None = None, scheduler: str | None = None,
              label: str = "sweep", connect_timeout_s: float = 10.0) -> list[Outcome]:
    """Run ``tasks`` and return their outcomes in order.

    Parameters
    ----------
    workers : local worker processes (default: the machine's cores); 1 runs in this process.
    scheduler : a dask.distributed scheduler address (``tcp://host:8786``) to run on a cluster instead.
    label : shown in the progress lines.
    connect_timeout_s : how long to wait for the Dask scheduler.
    """
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"{label}: task names must be unique, got duplicates in {names}")
    if scheduler:
        return _run_dask(tasks, scheduler, label, connect_timeout_s)
    workers = workers or os.cpu_count() or 1
    outcomes: dict[str, Outcome] = {}
    if workers == 1:
        for task in tasks:
            outcomes[task.name] = _run_here(task)
            _report(label, outcomes[task.name], len(outcomes), len(tasks))
    else:
        with _single_threaded_environment(), cf.ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_call, t): t.name for t in tasks}
            for future in cf.as_completed(futures):
                name = futures[future]
                try:
                    outcomes[name] = Outcome(name, result=future.result())
                except Exception as exc:  # noqa: BLE001 - a failed task is reported, not fatal
                    outcomes[name] = Outcome(name, error=_describe(exc))
                _report(label, outcomes[name], len(outcomes), len(tasks))
    return [outcomes[n] for n in names]


@contextlib.contextmanager
def _single_threaded_environment():
    """The process environment with :data:`SINGLE_THREAD_ENV` at 1 while inside (spawned workers inherit
    it), restored afterwards."""
    saved = {name: os.environ.get(name) for name in SINGLE_THREAD_ENV}
    os.environ.update({name: "1" for name in SINGLE_THREAD_ENV})
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _run_here(task: Task) -> Outcome:
    try:
        return Outcome(task.name, result=_call(task))
    except Exception as exc:  # noqa: BLE001
        return Outcome(task.name, error=_describe(exc))


def _run_dask(tasks: list[Task], scheduler: str, label: str, timeout_s: float) -> list[Outcome]:
    from dask.distributed import Client, as_completed

    try:
        client = Client(scheduler, timeout=f"{timeout_s}s")
    except OSError as exc:
        raise ValueError(f"{label}: cannot reach the Dask scheduler at {scheduler} ({exc}); start one with "
                         f"`dask scheduler` and workers with `dask worker {scheduler}`") from exc
    with client:
        futures = {client.submit(_call, t, key=f"{label}-{t.name}", pure=False): t.name for t in tasks}
        outcomes: dict[str, Outcome] = {}
        for future in as_completed(futures):
            name = futures[future]
            try:
                outcomes[name] = Outcome(name, result=future.result())
            except Exception as exc:  # noqa: BLE001
                outcomes[name] = Outcome(name, error=_describe(exc))
            _report(label, outcomes[name], len(outcomes), len(tasks))
    return [outcomes[t.name] for t in tasks]


def _report(label: str, outcome: Outcome, done: int, total: int) -> None:
    status = "ok" if outcome.ok else "FAILED: " + outcome.error.splitlines()[0]
    say(f"{label}: {done}/{total} {outcome.name} {status}")


def failures(outcomes: list[Outcome]) -> list[Outcome]:
    """The outcomes that failed."""
    return [o for o in outcomes if not o.ok]
