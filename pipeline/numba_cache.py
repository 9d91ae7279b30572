"""Where numba keeps its compiled kernels: a folder per version of the project's source.

numba's own cache (``cache=True``, next to each module) is keyed by the module's file only: a kernel that
calls a kernel of another module keeps the callee it was compiled with after that module changes, so a
checkout of newer code could run stale machine code (seen here: different scans after a pull). Keying
the cache folder by the digest of every source file of the project (:mod:`pipeline.source_version`)
rules that out; a new version compiles once. The folder is ``$XDG_CACHE_HOME/rbus/numba/<digest>`` (``~/.cache`` by default); a user's own
``NUMBA_CACHE_DIR`` wins.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.source_version import this_source


def configure() -> Path:
    """Set ``NUMBA_CACHE_DIR`` (before numba is imported) unless the user has; returns the folder."""
    if "NUMBA_CACHE_DIR" not in os.environ:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        os.environ["NUMBA_CACHE_DIR"] = str(base / "rbus" / "numba" / this_source())
    return Path(os.environ["NUMBA_CACHE_DIR"])
