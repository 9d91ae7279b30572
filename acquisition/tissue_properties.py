"""Acoustic and elastic properties of each tissue label, from the data table ``data/tissues.toml``.

Every label of :data:`acquisition.tissue.TISSUE_NAMES` has one :class:`TissueProperties` (speed of sound,
density, attenuation slope, scatterer density, scattering strength, Young's modulus, Poisson ratio),
each number with its source noted in the table. :func:`load_tissue_properties` validates the table when
loading it; :func:`label_table` turns it into arrays indexed by label value for the simulator's kernels.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from acquisition.tissue import TISSUE_NAMES

TISSUE_TABLE = Path(__file__).resolve().parent.parent / "data" / "tissues.toml"

# Field -> (lower bound, upper bound) accepted when loading; values outside are typos, not tissue.
_RANGES = {
    "speed_m_s": (100.0, 6000.0),
    "density_kg_m3": (0.5, 3000.0),
    "attenuation_db_cm_mhz": (0.0, 100.0),
    "scatterer_density_per_mm3": (0.0, 1e6),
    "scattering_strength": (0.0, 100.0),
    "youngs_modulus_pa": (1.0, 1e12),
    "poisson_ratio": (0.0, 0.5),
}


class TissueTableError(ValueError):
    """The tissue property table is malformed; the message names the tissue, the key and the fix."""


@dataclass(frozen=True)
class TissueProperties:
    """Properties of one tissue (SI units except attenuation in dB/cm/MHz and density per mm^3)."""

    name: str
    speed_m_s: float
    density_kg_m3: float
    attenuation_db_cm_mhz: float
    scatterer_density_per_mm3: float
    scattering_strength: float
    youngs_modulus_pa: float
    poisson_ratio: float
    sources: dict[str, str]

    @property
    def impedance_mrayl(self) -> float:
        """Characteristic acoustic impedance Z = rho c, MRayl (1e6 kg m^-2 s^-1)."""
        return self.density_kg_m3 * self.speed_m_s / 1e6

    def attenuation_np_per_m(self, frequency_hz: float) -> float:
        """One-way amplitude attenuation coefficient at ``frequency_hz``, Np/m (linear in frequency)."""
        return self.attenuation_db_cm_mhz * (frequency_hz / 1e6) * 100.0 / (20.0 / math.log(10.0))


def _parse(name: str, table: object, source: str) -> TissueProperties:
    if not isinstance(table, dict):
        raise TissueTableError(f"{source}: [{name}] must be a table of properties")
    numbers = {}
    for key, (lo, hi) in _RANGES.items():
        if key not in table:
            raise TissueTableError(f"{source}: [{name}] lacks {key}; add it with its source in [{name}.sources]")
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TissueTableError(f"{source}: {name}.{key} = {value!r} must be a finite number")
        if not lo <= value <= hi:
            raise TissueTableError(f"{source}: {name}.{key} = {value} is outside [{lo}, {hi}]; check its units")
        numbers[key] = float(value)
    sources = table.get("sources", {})
    missing = [key for key in _RANGES if not str(sources.get(key, "")).strip()]
    if missing:
        raise TissueTableError(f"{source}: [{name}.sources] lacks a source for {', '.join(missing)}; "
                               f"note where each number comes from")
    unknown = sorted(set(table) - set(_RANGES) - {"sources"})
    if unknown:
        raise TissueTableError(f"{source}: unknown key {name}.{unknown[0]}; known: {', '.join(_RANGES)}")
    return TissueProperties(name=name, sources=dict(sources), **numbers)


def load_tissue_properties(path: str | Path = TISSUE_TABLE) -> dict[str, TissueProperties]:
    """Read and validate a tissue table: one entry per name in ``TISSUE_NAMES``, in that order."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError as exc:
        raise TissueTableError(f"tissue table {path} does not exist; pass data/tissues.toml or a copy") from exc
    except tomllib.TOMLDecodeError as exc:
        raise TissueTableError(f"{path}: not valid TOML ({exc})") from exc
    missing = [n for n in TISSUE_NAMES if n not in raw]
    if missing:
        raise TissueTableError(f"{path}: no entry for tissue {', '.join(missing)}; every label in "
                               f"acquisition.tissue.TISSUE_NAMES needs one")
    unknown = sorted(set(raw) - set(TISSUE_NAMES))
    if unknown:
        raise TissueTableError(f"{path}: [{unknown[0]}] is not a tissue label; known: {', '.join(TISSUE_NAMES)}")
    return {name: _parse(name, raw[name], str(path)) for name in TISSUE_NAMES}


@lru_cache(maxsize=4)
def default_tissue_properties() -> dict[str, TissueProperties]:
    """The validated built-in table ``data/tissues.toml`` (loaded once)."""
    return load_tissue_properties(TISSUE_TABLE)


def label_table(properties: dict[str, TissueProperties], field: str) -> np.ndarray:
    """One property per label value, shape (len(TISSUE_NAMES),) float64; ``field`` is a
    :class:`TissueProperties` field or property name (e.g. ``"impedance_mrayl"``)."""
    known = {f.name for f in dataclasses.fields(TissueProperties)} | {"impedance_mrayl"}
    if field not in known - {"name", "sources"}:
        raise TissueTableError(f"unknown tissue property {field!r}; known: {', '.join(sorted(known))}")
    return np.array([float(getattr(properties[name], field)) for name in TISSUE_NAMES])
