"""The version of the project's code, as a digest of its source files.

Whatever is derived from the code and kept on disk is keyed by it: numba's compiled kernels
(:mod:`pipeline.numba_cache`) and the stage manifests of ``rbus run`` (:mod:`pipeline.run`), so a
checkout of other code never reuses what the previous code made.
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("acquisition", "pipeline", "reconstruction", "registration")


def source_digest(root: Path = ROOT) -> str:
    """SHA-1 (hex, 16 characters) of the paths and contents of the packages' ``.py`` files under ``root``."""
    digest = hashlib.sha1()
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@functools.lru_cache(maxsize=1)
def this_source() -> str:
    """:func:`source_digest` of the running code (computed once per process)."""
    return source_digest(ROOT)
