"""PLUS configuration XML: values and units, clear errors, and the transform graph (PLUS's repository rule)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.params import ConfigError, build
from reconstruction.frame_names import mm_to_m, split_name
from reconstruction.plus_config import HoleFillingElement, PlusConfigError, read_plus_config
from reconstruction.transform_graph import TransformPathError, compose

FULL = """<PlusConfiguration version="2.1">
  <CoordinateDefinitions>
    <Transform From="Image" To="Probe" Matrix="0.1 0 0 5  0 0.2 0 -3  0 0 1 0  0 0 0 1" />
  </CoordinateDefinitions>
  <VolumeReconstruction OutputSpacing="0.5 0.5 1.0" OutputOrigin="-10 0 5" OutputExtent="0 9 0 19 0 4"
    ClipRectangleOrigin="10 20" ClipRectangleSize="100 200" FanAnglesDeg="-30 30" FanOriginPixel="60 0"
    FanRadiusStartPixel="5" FanRadiusStopPixel="180" Interpolation="LINEAR" CompoundingMode="MAXIMUM"
    ReferenceCoordinateFrame="Tracker" FillHoles="ON" SkipInterval="2">
    <HoleFilling>
      <HoleFillingElement Type="GAUSSIAN" Size="5" Stdev="1.5" MinimumKnownVoxelsRatio="0.1" />
      <HoleFillingElement Type="STICK" StickLengthLimit="9" NumberOfSticksToUse="2" />
      <HoleFillingElement Type="DISTANCE_WEIGHT_INVERSE" Size="3" MinimumKnownVoxelsRatio="0" />
    </HoleFilling>
  </VolumeReconstruction>
</PlusConfiguration>"""


def write(tmp_path, text, name="c.xml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_full_config(tmp_path):
    config = read_plus_config(write(tmp_path, FULL))
    r = config.volume_reconstruction
    assert r.output_spacing_m == pytest.approx((5e-4, 5e-4, 1e-3))
    assert r.output_origin_m == pytest.approx((-0.01, 0.0, 0.005))
    assert r.output_extent == (0, 9, 0, 19, 0, 4)
    assert r.clip_rectangle_origin == (10, 20) and r.clip_rectangle_size == (100, 200)
    assert r.fan_angles_deg == (-30.0, 30.0) and r.fan_origin_pixel == (60.0, 0.0)
    assert (r.fan_radius_start_pixel, r.fan_radius_stop_pixel) == (5.0, 180.0)
    assert (r.interpolation, r.compounding, r.reference_frame, r.image_frame) == ("LINEAR", "MAXIMUM", "Tracker",
                                                                                  "Image")
    assert r.fill_holes and r.skip_interval == 2
    assert [e.type for e in r.hole_filling] == ["GAUSSIAN", "STICK", "DISTANCE_WEIGHT_INVERSE"]
    assert r.hole_filling[0].stdev == 1.5 and r.hole_filling[0].min_ratio == pytest.approx(0.1)
    assert r.hole_filling[1].sticks_to_use == 2
    image_to_probe = config.transforms["ImageToProbe"]
    assert image_to_probe[0, 0] == pytest.approx(1e-4) and image_to_probe[1, 3] == pytest.approx(-3e-3)


def test_reference_configs(plus_reference):
    for path in sorted(plus_reference.glob("Config_*.xml")):
        config = read_plus_config(path)
        assert config.volume_reconstruction.output_spacing_m == pytest.approx((5e-4,) * 3)
        assert {"ImageToProbe", "PhantomToReference"} <= set(config.transforms)
    lnmean = read_plus_config(plus_reference / "Config_VolumeReconstruction_SonixRP_TRUS_D70mm_LN_MEAN.xml")
    r = lnmean.volume_reconstruction
    assert r.fan_angles_deg == (-45.0, 45.0) and r.fan_radius_stop_pixel == 360.0
    assert r.hole_filling == (HoleFillingElement(type="STICK", stick_length_limit=9, sticks_to_use=1),)


@pytest.mark.parametrize("edit,message", [
    (('Interpolation="LINEAR"', 'Interpolation="CUBIC"'), "Interpolation='CUBIC' is not supported"),
    (('OutputSpacing="0.5 0.5 1.0"', 'OutputSpacing="0.5 x 1.0"'), "OutputSpacing='0.5 x 1.0' is not a list"),
    (('OutputSpacing="0.5 0.5 1.0"', 'OutputSpacing="0.5 0.5"'), "OutputSpacing has 2 values, expected 3"),
    (('OutputSpacing="0.5 0.5 1.0"', ''), "lacks the required OutputSpacing"),
    (('OutputExtent="0 9 0 19 0 4"', 'OutputExtent="0 9 0 19 0 4.5"'), "must hold integers"),
    (('Size="5" Stdev', 'Size="4" Stdev'), r"HoleFillingElement\[0\] \(GAUSSIAN\): Size=4 must be an odd"),
    (('StickLengthLimit="9" ', ''), "lacks the required attribute StickLengthLimit"),
    (('Type="GAUSSIAN"', 'Type="MEDIAN"'), "Type='MEDIAN' is not supported"),
    (('CompoundingMode="MAXIMUM"', 'CompoundingMode="IMPORTANCE_MASK"'), "IMPORTANCE_MASK"),
    (('Matrix="0.1 0 0 5  0 0.2 0 -3  0 0 1 0  0 0 0 1"', 'Matrix="1 0 0"'), "Matrix has 3 values"),
    (('FillHoles="ON"', 'FillHoles="MAYBE"'), "FillHoles='MAYBE'"),
])
def test_errors_name_the_attribute(tmp_path, edit, message):
    with pytest.raises(PlusConfigError, match=message):
        read_plus_config(write(tmp_path, FULL.replace(*edit)))


def test_structural_errors(tmp_path):
    with pytest.raises(PlusConfigError, match="not well-formed"):
        read_plus_config(write(tmp_path, "<PlusConfiguration><oops></PlusConfiguration>"))
    with pytest.raises(PlusConfigError, match="expected <PlusConfiguration>"):
        read_plus_config(write(tmp_path, "<Other/>"))
    no_holes = FULL[:FULL.index("<HoleFilling>")] + "</VolumeReconstruction></PlusConfiguration>"
    with pytest.raises(PlusConfigError, match="FillHoles=ON but"):
        read_plus_config(write(tmp_path, no_holes))
    with pytest.raises(PlusConfigError, match="does not exist"):
        read_plus_config(tmp_path / "none.xml")


def test_hole_filling_element_from_toml_is_validated():
    assert build(HoleFillingElement, {"type": "GAUSSIAN", "size": 5, "stdev": 2.0}).size == 5
    with pytest.raises(ConfigError, match="odd"):
        build(HoleFillingElement, {"type": "GAUSSIAN", "size": 4})
    with pytest.raises(ConfigError, match="not allowed"):
        build(HoleFillingElement, {"type": "BLUR"})


def test_transform_names_and_units():
    assert split_name("ReferenceToTrackerTransform") == ("Reference", "Tracker")
    with pytest.raises(ValueError, match="exactly one 'To'"):
        split_name("ProbeTrackerTransform")
    rigid = np.eye(4)
    rigid[:3, 3] = (10.0, 20.0, 30.0)
    assert mm_to_m(rigid, "Probe", "Tracker")[:3, 3] == pytest.approx([0.01, 0.02, 0.03])
    assert mm_to_m(rigid, "Probe", "Tracker")[:3, :3] == pytest.approx(np.eye(3))
    assert mm_to_m(rigid, "Image", "Probe")[0, 0] == pytest.approx(1e-3)


def test_compose_follows_plus_rule():
    rng = np.random.default_rng(0)
    n = 3

    def random_rigid():
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        T = np.eye(4)
        T[:3, :3] = q * np.sign(np.linalg.det(q))
        T[:3, 3] = rng.normal(size=3)
        return T

    probe_to_tracker = np.stack([random_rigid() for _ in range(n)])
    reference_to_tracker = np.stack([random_rigid() for _ in range(n)])
    image_to_probe = np.diag([0.1, 0.2, 1.0, 1.0])
    ok = {"ProbeToTracker": np.array([True, False, True]), "ReferenceToTracker": np.ones(n, bool)}
    result, valid = compose("Image", "Reference", {"ProbeToTracker": probe_to_tracker,
                                                    "ReferenceToTracker": reference_to_tracker}, ok,
                            {"ImageToProbe": image_to_probe}, n)
    expected = np.linalg.inv(reference_to_tracker) @ probe_to_tracker @ image_to_probe
    assert np.allclose(result[valid], expected[valid])
    assert valid.tolist() == [True, False, True]
    with pytest.raises(TransformPathError, match="no chain of transforms leads from Image to Stylus"):
        compose("Image", "Stylus", {}, {}, {"ImageToProbe": image_to_probe}, n)
