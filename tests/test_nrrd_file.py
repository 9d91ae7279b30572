"""NRRD files: pynrrd's header without its time stamp, so the same data give the same bytes at any time."""

import datetime

import nrrd
import numpy as np
import pytest

from reconstruction.nrrd_file import write_nrrd


class _Clock(datetime.datetime):
    """A datetime whose utcnow() is a given moment (pynrrd stamps its headers with utcnow())."""
    moment = datetime.datetime(2000, 1, 1)

    @classmethod
    def utcnow(cls):
        return cls.moment


@pytest.mark.parametrize("encoding", ["gzip", "raw"])
def test_same_data_same_bytes_at_another_time_and_read_back(tmp_path, monkeypatch, encoding):
    data = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    header = {"type": "float32", "dimension": 3, "sizes": [4, 3, 2], "encoding": encoding,
              "space": "left-posterior-superior", "space origin": [1.0, 2.0, 3.0]}
    monkeypatch.setattr(nrrd.writer, "datetime", _Clock)
    files = []
    for i, moment in enumerate((datetime.datetime(2001, 2, 3, 4, 5, 6), datetime.datetime(2030, 7, 8, 9, 10, 11))):
        _Clock.moment = moment
        files.append(write_nrrd(tmp_path / f"v{i}.nrrd", data, header))
    assert files[0].read_bytes() == files[1].read_bytes()
    assert b"(GMT)" not in files[0].read_bytes()
    back, read_header = nrrd.read(str(files[0]), index_order="C")
    assert np.array_equal(back, data) and list(read_header["space origin"]) == [1.0, 2.0, 3.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v0.nrrd", "v1.nrrd"]   # no partial files left
