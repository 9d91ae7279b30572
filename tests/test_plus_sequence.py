"""PLUS sequence files: round trips (.igs.mha, .mha uncompressed, .seq.nrrd), units, orientation, bad input."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from pipeline.se3 import rotation_about
from reconstruction.metaimage import MetaImageError, read_metaimage, write_metaimage
from reconstruction.plus_sequence import PlusSequence, SequenceError, read_sequence, write_sequence


def make_sequence(n=4, h=6, w=5) -> PlusSequence:
    rng = np.random.default_rng(0)
    probe = np.zeros((n, 4, 4))
    for i in range(n):
        probe[i, :3, :3] = rotation_about([0.3, 1, 0.2], 0.1 * i)
        probe[i, :3, 3] = (0.1, 0.02 * i, -0.05)
        probe[i, 3, 3] = 1
    image_to_probe = np.broadcast_to(np.diag([2e-4, 3e-4, 1e-4, 1.0]), (n, 4, 4)).copy()
    image_to_probe[:, :3, 3] = (-0.01, 0.0, 0.002)
    ok = np.array([True, False, True, True])[:n]
    return PlusSequence(images=rng.integers(0, 256, (n, h, w), dtype=np.uint8),
                        transforms={"ProbeToTracker": probe, "ImageToProbe": image_to_probe},
                        transform_ok={"ProbeToTracker": ok, "ImageToProbe": np.ones(n, bool)},
                        timestamps=10.0 + 0.04 * np.arange(n), image_ok=np.array([True, True, False, True])[:n],
                        fields={"FrameNumber": [str(i) for i in range(n)]})


@pytest.mark.parametrize("name,compress", [("s.igs.mha", True), ("s.mha", False), ("s.seq.nrrd", True)])
def test_round_trip(tmp_path, name, compress):
    seq = make_sequence()
    back = read_sequence(write_sequence(tmp_path / name, seq, compress=compress))
    assert np.array_equal(back.images, seq.images)
    assert set(back.transforms) == set(seq.transforms)
    for key in seq.transforms:
        assert np.allclose(back.transforms[key], seq.transforms[key], rtol=0, atol=1e-15)
        assert np.array_equal(back.transform_ok[key], seq.transform_ok[key])
    assert np.allclose(back.timestamps, seq.timestamps)
    assert np.array_equal(back.image_ok, seq.image_ok)
    assert back.fields == seq.fields


def test_millimetres_in_the_file(tmp_path):
    seq = make_sequence()
    header, _ = read_metaimage(write_sequence(tmp_path / "s.igs.mha", seq))
    probe = np.array(header["Seq_Frame0002_ProbeToTrackerTransform"].split(), float).reshape(4, 4)
    assert probe[:3, 3] == pytest.approx(seq.transforms["ProbeToTracker"][2, :3, 3] * 1e3)
    assert np.allclose(probe[:3, :3], seq.transforms["ProbeToTracker"][2, :3, :3])
    image_to_probe = np.array(header["Seq_Frame0000_ImageToProbeTransform"].split(), float).reshape(4, 4)
    assert image_to_probe[0, 0] == pytest.approx(0.2)     # 0.2 mm per pixel: the image frame is in pixels
    assert header["Seq_Frame0001_ProbeToTrackerTransformStatus"] == "INVALID"
    assert header["Kinds"] == "domain domain list" and header["UltrasoundImageOrientation"] == "MFA"


def test_reads_the_plus_reference_sequence(plus_reference):
    seq = read_sequence(plus_reference / "SpinePhantomFreehand.igs.mha")
    assert seq.images.shape == (21, 616, 820) and seq.images.dtype == np.uint8
    assert set(seq.transforms) == {"ProbeToTracker", "ReferenceToTracker", "StylusToTracker"}
    assert seq.transforms["ProbeToTracker"][0, :3, 3] == pytest.approx([0.172641, -0.0980022, -0.0220262])
    assert seq.timestamps[0] == pytest.approx(215.102186)
    assert seq.image_ok.all() and all(ok.all() for ok in seq.transform_ok.values())


def test_orientation_is_converted_to_mf(tmp_path):
    seq = make_sequence()
    path = write_sequence(tmp_path / "s.mha", seq, compress=False)
    header, data = read_metaimage(path)
    header["UltrasoundImageOrientation"] = "UN"
    write_metaimage(path, data, {k: v for k, v in header.items() if k.startswith(("Seq_", "Ultra", "Kinds"))},
                    compress=False)
    assert np.array_equal(read_sequence(path).images, seq.images[:, ::-1, ::-1])


def rewrite(path, replace_from: str, replace_to: str):
    raw = path.read_bytes()
    cut = raw.index(b"ElementDataFile")
    head = raw[:cut].decode().replace(replace_from, replace_to)
    path.write_bytes(head.encode() + raw[cut:])


@pytest.mark.parametrize("edit,message", [
    (("Seq_Frame0002_ProbeToTrackerTransform =", "Seq_Frame0002_ProbeToTrackerTransformX ="),
     "frame 2 lacks the field Seq_Frame0002_ProbeToTracker"),
    (("Seq_Frame0003_Timestamp =", "Seq_Frame0003_TimestampX ="), "frame 3 lacks the field Seq_Frame0003_Timestamp"),
    (("Seq_Frame0000_ProbeToTrackerTransform = ", "Seq_Frame0000_ProbeToTrackerTransform = nan "),
     "frame 0 field ProbeToTracker"),
    (("Seq_Frame0000_ProbeToTrackerTransform = ", "Seq_Frame0000_ProbeToTrackerTransform = 1 "),
     "frame 0 field ProbeToTrackerTransform has 17 values"),
    (("Seq_Frame0003_ImageStatus", "Seq_Frame0009_ImageStatus"), "frame 9"),
])
def test_bad_fields_name_the_frame(tmp_path, edit, message):
    path = write_sequence(tmp_path / "s.mha", make_sequence(), compress=False)
    rewrite(path, *edit)
    with pytest.raises(SequenceError, match=message):
        read_sequence(path)


def test_nan_in_an_invalid_transform_is_allowed(tmp_path):
    path = write_sequence(tmp_path / "s.mha", make_sequence(), compress=False)
    header, _ = read_metaimage(path)
    line = "Seq_Frame0001_ProbeToTrackerTransform = " + header["Seq_Frame0001_ProbeToTrackerTransform"]
    rewrite(path, line, "Seq_Frame0001_ProbeToTrackerTransform = " + " ".join(["nan"] * 16))
    seq = read_sequence(path)
    assert not seq.transform_ok["ProbeToTracker"][1]


def test_truncated_files(tmp_path):
    path = write_sequence(tmp_path / "s.igs.mha", make_sequence())
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 20])
    with pytest.raises(MetaImageError, match="truncated"):
        read_sequence(path)
    plain = write_sequence(tmp_path / "p.mha", make_sequence(), compress=False)
    plain.write_bytes(plain.read_bytes()[:-7])
    with pytest.raises(MetaImageError, match="truncated"):
        read_sequence(plain)
    head_only = tmp_path / "h.mha"
    head_only.write_bytes(b"ObjectType = Image\nNDims = 3\n")
    with pytest.raises(MetaImageError, match="ElementDataFile"):
        read_sequence(head_only)
    with pytest.raises(SequenceError, match="does not exist"):
        read_sequence(tmp_path / "missing.mha")


def test_metaimage_external_data_and_types(tmp_path):
    data = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    (tmp_path / "v.raw").write_bytes(zlib.compress(data.tobytes()))
    (tmp_path / "v.mhd").write_text("ObjectType = Image\nNDims = 3\nDimSize = 4 3 2\nElementType = MET_SHORT\n"
                                    "CompressedData = True\nElementDataFile = v.raw\n")
    header, back = read_metaimage(tmp_path / "v.mhd")
    assert np.array_equal(back, data) and header["ElementType"] == "MET_SHORT"
    (tmp_path / "bad.mha").write_text("NDims = 3\nDimSize = 4 3 2\nElementType = MET_LONG_LONG\n"
                                      "ElementDataFile = LOCAL\n")
    with pytest.raises(MetaImageError, match="ElementType"):
        read_metaimage(tmp_path / "bad.mha")


def test_an_unknown_suffix_is_refused(tmp_path):
    """`rbus export scan.h5 --out scan.txt` wrote a MetaImage named .txt, which no reader (rbus
    reconstruct, PLUS, Slicer) takes as a sequence; the suffix decides the format, so others are refused."""
    for name in ("s.txt", "s.igs", "s"):
        with pytest.raises(SequenceError, match="unknown sequence format .*name the file .igs.mha, .mha"):
            write_sequence(tmp_path / name, make_sequence())
        assert not (tmp_path / name).exists()
