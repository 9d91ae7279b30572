"""Progress on stderr for long work: ``for x in progress(items, "scan"):`` prints a line every few percent."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], label: str, total: int | None = None, every_s: float = 2.0) -> Iterator[T]:
    """Yield ``items``, printing ``label: k/total (pct) elapsed`` to stderr at most every ``every_s`` s."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    start = last = time.monotonic()
    k = 0
    for k, item in enumerate(items, 1):
        yield item
        now = time.monotonic()
        if now - last >= every_s:
            last = now
            frac = f" ({100 * k / total:.0f}%)" if total else ""
            print(f"{label}: {k}/{total or '?'}{frac} {now - start:.0f}s", file=sys.stderr, flush=True)
    print(f"{label}: done, {k} in {time.monotonic() - start:.1f}s", file=sys.stderr, flush=True)


def say(message: str) -> None:
    """One status line on stderr."""
    print(message, file=sys.stderr, flush=True)
