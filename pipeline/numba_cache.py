"""Where numba keeps its compiled kernels: a folder per version of the project's source.

numba's own cache (``cache=True``, next to each module) is keyed by the module's file only: a kernel that
calls a kernel of another module keeps the callee it was compiled with after that module changes, so a
checkout of newer code could run stale machine code (seen here: different scans after a pull). Keying
the cache folder by the digest of every source file of the project (:mod:`pipeline.source_version`)
rules that out; a new version compiles once. The folder is ``$XDG_CACHE_HOME/rbus/numba/<digest>``
(``~/.cache`` by default); a user's own ``NUMBA_CACHE_DIR`` wins. Importing :mod:`pipeline` sets it, and
the packages with kernels (acquisition, reconstruction) import pipeline first, so every entry point (the
CLI, the tests, a user's script) compiles into the folder of the code it runs.

Each version leaves a folder (~2 MB); configuring marks the current one used (its modification time),
and folders of versions unused for :data:`KEEP_UNUSED_DAYS` are deleted, so updates do not pile up.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path

from pipeline.source_version import this_source

KEEP_UNUSED_DAYS = 14.0


def configure() -> Path:
    """Set ``NUMBA_CACHE_DIR`` unless the user has (re-reading numba's config if numba is already
    loaded, so kernels compiled from now on use it); returns the folder."""
    if "NUMBA_CACHE_DIR" not in os.environ:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        folder = base / "rbus" / "numba" / this_source()
        os.environ["NUMBA_CACHE_DIR"] = str(folder)
        if "numba" in sys.modules:
            sys.modules["numba"].core.config.reload_config()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            os.utime(folder)
            prune(folder.parent, KEEP_UNUSED_DAYS)
        except OSError:  # a read-only or shared cache: numba itself falls back or warns
            pass
    return Path(os.environ["NUMBA_CACHE_DIR"])


def prune(versions: Path, keep_unused_days: float) -> None:
    """Delete the version folders in ``versions`` last used (modified) more than ``keep_unused_days`` ago."""
    cutoff = time.time() - keep_unused_days * 86400.0
    for folder in versions.iterdir():
        if folder.is_dir() and folder.stat().st_mtime < cutoff:
            shutil.rmtree(folder, ignore_errors=True)
