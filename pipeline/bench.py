"""Timing helpers for ``rbus bench``: medians over repeated runs after a warm-up.

A benchmark module in ``pipeline/benchmarks/NAME.py`` defines ``run(repeat, quick) -> dict`` that times
the project's code and the obvious alternative in the same process and returns the JSON fields.
Progress goes to stderr via :func:`note`.
"""

from __future__ import annotations

import statistics
import sys
import time
from typing import Callable


def median_seconds(fn: Callable[[], object], repeat: int = 7, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeat`` runs after ``warmup`` untimed runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def note(message: str) -> None:
    """A progress line on stderr (stdout carries only the JSON)."""
    print(f"[bench] {message}", file=sys.stderr, flush=True)
