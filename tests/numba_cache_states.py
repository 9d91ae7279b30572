"""A computation run in three processes on one numba cache folder, for tests that its bits do not depend
on whether numba compiled the kernels or loaded them from its cache."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np


def results_in_three_cache_states(tmp_path: Path, code: str, input_file: Path,
                                  recompiled: tuple[str, ...]) -> list[np.ndarray]:
    """Run ``code`` (Python reading ``sys.argv[1]``, saving one array to ``sys.argv[2]`` with np.save) on
    ``input_file`` in three processes sharing a new cache folder in ``tmp_path``: the first compiles every
    kernel, the second loads them all, the third compiles the kernels whose cache entries match the glob
    patterns ``recompiled`` anew against the others loaded. Returns the three arrays."""
    cache = tmp_path / "numba"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    root = Path(__file__).resolve().parents[1]
    results = []
    for run in range(3):
        if run == 2:
            for pattern in recompiled:
                for entry in cache.rglob(pattern):
                    entry.unlink()
        out = tmp_path / f"result{run}.npy"
        subprocess.run([sys.executable, "-c", code, str(input_file), str(out)], env=env, cwd=root, check=True)
        results.append(np.load(out))
    return results
