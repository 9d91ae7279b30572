"""The tissue property table: complete, sourced, validated, and in line with published values."""

from __future__ import annotations

import numpy as np
import pytest

from acquisition.compression import column_compression, deformed_depth
from acquisition.tissue import TISSUE_NAMES
from acquisition.tissue_properties import (TISSUE_TABLE, TissueTableError, default_tissue_properties,
                                           label_table, load_tissue_properties)


def test_every_label_has_sourced_properties():
    props = default_tissue_properties()
    assert tuple(props) == TISSUE_NAMES
    for p in props.values():
        assert set(p.sources) >= {"speed_m_s", "density_kg_m3", "attenuation_db_cm_mhz", "youngs_modulus_pa"}


def test_impedances_match_published_values():
    # Characteristic impedances (MRayl) tabulated by Szabo 2004 app. B / Duck 1990, not derived here.
    published = {"fat": (1.30, 1.40), "muscle": (1.65, 1.75), "skin": (1.70, 1.85), "bone": (6.0, 7.8),
                 "air": (0.0003, 0.0005), "gel": (1.48, 1.60)}
    props = default_tissue_properties()
    for name, (lo, hi) in published.items():
        assert lo <= props[name].impedance_mrayl <= hi, name
    # Intensity reflection soft tissue / bone ~ 0.3-0.45; soft tissue / air ~ 1 (Szabo 2004 table 3.2).
    z = label_table(props, "impedance_mrayl")
    muscle, bone, air = (z[TISSUE_NAMES.index(n)] for n in ("muscle", "bone", "air"))
    assert 0.3 < ((bone - muscle) / (bone + muscle)) ** 2 < 0.45
    assert ((air - muscle) / (air + muscle)) ** 2 > 0.99


def test_attenuation_units():
    fat = default_tissue_properties()["fat"]
    # 0.6 dB/cm/MHz at 7.5 MHz: 4.5 dB/cm = 450 dB/m = 51.8 Np/m.
    assert fat.attenuation_np_per_m(7.5e6) == pytest.approx(450.0 / 8.685889638, rel=1e-9)


def test_breast_stiffness_order_follows_krouskop():
    props = default_tissue_properties()
    modulus = {name: props[name].youngs_modulus_pa for name in ("fat", "fibroglandular", "lesion")}
    assert modulus["fat"] < modulus["fibroglandular"] < modulus["lesion"]


def _table_without(tmp_path, drop: str, replace: tuple[str, str] | None = None):
    text = TISSUE_TABLE.read_text()
    if replace:
        assert replace[0] in text
        text = text.replace(replace[0], replace[1], 1)
    lines = [line for line in text.splitlines() if not (drop and line.startswith(drop))]
    path = tmp_path / "tissues.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_bad_tables_name_the_problem(tmp_path):
    with pytest.raises(TissueTableError, match="fat.speed_m_s = 14500.0 is outside"):
        load_tissue_properties(_table_without(tmp_path, "", ("speed_m_s = 1450.0", "speed_m_s = 14500.0")))
    with pytest.raises(TissueTableError, match=r"\[air.sources\] lacks a source for speed_m_s"):
        load_tissue_properties(_table_without(tmp_path, 'speed_m_s = "Duck 1990 (20 C, dry air)"'))
    with pytest.raises(TissueTableError, match="lacks youngs_modulus_pa"):
        load_tissue_properties(_table_without(tmp_path, "youngs_modulus_pa = 1.41e5"))
    with pytest.raises(TissueTableError, match="does not exist"):
        load_tissue_properties(tmp_path / "missing.toml")
    with pytest.raises(TissueTableError, match="unknown tissue property"):
        label_table(default_tissue_properties(), "colour")


def test_series_column_shares_strain_by_stiffness():
    # Two layers, 10 mm at 20 kPa over 10 mm at 80 kPa, pressed 2 mm: sigma = d / sum(h / E).
    modulus = np.r_[np.full(100, 20e3), np.full(100, 80e3)]
    strain, stress = column_compression(modulus, 1e-4, 0.002)
    assert stress == pytest.approx(0.002 / (0.01 / 20e3 + 0.01 / 80e3))
    assert strain[0] / strain[-1] == pytest.approx(4.0)
    assert np.sum(strain) * 1e-4 == pytest.approx(0.002)
    assert deformed_depth(strain, 1e-4)[100] == pytest.approx(0.01 - 0.002 * 0.8)
