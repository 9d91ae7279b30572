"""rbus's stages, stores, CLI and benchmarks. Importing it keys numba's cache folder to this version of
the source (:mod:`pipeline.numba_cache`) before any kernel compiles."""

from pipeline import numba_cache as _numba_cache

_numba_cache.configure()
