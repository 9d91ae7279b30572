"""numba's cache folder is keyed by the project's source: changed code never runs stale kernels."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from pipeline import numba_cache, source_version


def test_the_digest_follows_every_source_file(tmp_path):
    for package in source_version.PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "a.py").write_text("x = 1\n")
    before = source_version.source_digest(tmp_path)
    assert source_version.source_digest(tmp_path) == before
    (tmp_path / "registration" / "a.py").write_text("x = 2\n")
    changed = source_version.source_digest(tmp_path)
    shutil.move(tmp_path / "registration" / "a.py", tmp_path / "registration" / "b.py")
    assert len({before, changed, source_version.source_digest(tmp_path)}) == 3   # contents and names count


def test_numba_compiles_into_the_folder_of_this_source(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    expected = tmp_path / "rbus" / "numba" / source_version.this_source()
    # importing a package with kernels is enough, even after the user's script loaded numba itself
    for first in ("", "import numba\n"):
        code = (first + "import numpy as np\n"
                "from acquisition.confidence import confidence_map\n"
                "confidence_map(np.arange(60.0).reshape(6, 10))\n"
                "import numba; print(numba.config.CACHE_DIR)")
        out = subprocess.run([sys.executable, "-c", code], env=env, cwd=source_version.ROOT, capture_output=True,
                             text=True, check=True).stdout
        assert Path(out.strip()) == expected
        assert any(expected.rglob("*.nbi"))                # the kernels were cached there
        shutil.rmtree(expected)
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    out = subprocess.run([sys.executable, "-c", "from pipeline import numba_cache; print(numba_cache.configure())"],
                         env=env, cwd=source_version.ROOT, capture_output=True, text=True, check=True).stdout
    assert Path(out.strip()) == tmp_path / "mine"        # the user's own setting wins


def test_folders_of_versions_unused_for_two_weeks_are_deleted(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    versions = tmp_path / "rbus" / "numba"
    old, recent = versions / "0ld", versions / "recent"
    for folder, age_days in ((old, numba_cache.KEEP_UNUSED_DAYS + 1), (recent, numba_cache.KEEP_UNUSED_DAYS - 1)):
        folder.mkdir(parents=True)
        (folder / "kernel.nbi").write_bytes(b"x")
        stamp = time.time() - age_days * 86400.0
        os.utime(folder, (stamp, stamp))
    subprocess.run([sys.executable, "-c", "import pipeline"], env=env, cwd=source_version.ROOT, check=True)
    assert not old.exists()
    assert (recent / "kernel.nbi").exists()
    current = versions / source_version.this_source()
    assert current.is_dir() and time.time() - current.stat().st_mtime < 600   # marked as used now
