"""NRRD files written atomically and reproducibly: pynrrd's writer, without the time it stamps in the header.

pynrrd writes a comment line ``# on YYYY-MM-DD HH:MM:SS(GMT).`` into every header, so two runs with the
same config and seed would write different files. :func:`write_nrrd` writes through pynrrd into a
``.partial.nrrd`` file next to the target, drops that one line and moves the result into place: an
interrupted write leaves no half-written file under the final name.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np

_TIME_STAMP = re.compile(rb"# on \d{4}-\d\d-\d\d \d\d:\d\d:\d\d\(GMT\)\.\n")


def write_nrrd(path: str | Path, data: np.ndarray, header: dict) -> Path:
    """Write ``data`` (C index order) with the NRRD ``header`` fields to ``path``; returns the path."""
    import nrrd
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stamped, tmp = path.with_name(path.name + ".stamped.partial.nrrd"), path.with_name(path.name + ".partial.nrrd")
    nrrd.write(str(stamped), data, header, index_order="C")
    with open(stamped, "rb") as source, open(tmp, "wb") as target:
        lines = []
        while not lines or lines[-1] not in (b"\n", b""):   # the header ends at its first empty line
            lines.append(source.readline())
        target.write(b"".join(line for line in lines if not _TIME_STAMP.fullmatch(line)))
        shutil.copyfileobj(source, target)
    stamped.unlink()
    tmp.replace(path)
    return path
