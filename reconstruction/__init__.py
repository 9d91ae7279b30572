"""rbus reconstruction. pipeline is imported first: it keys numba's cache folder to this source
(:mod:`pipeline.numba_cache`) before this package's kernels compile."""

import pipeline  # noqa: F401
