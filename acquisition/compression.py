"""Tissue compression under the probe: a 1-D elastic layer column per scan line.

The tissue along a scan line, from the undeformed skin down to a support (the first bone, the far side
of the tissue, or ``support_depth_m``), is a stack of springs in series: layer i of thickness h_i and
Young's modulus E_i. Pressing the skin in by the indentation d gives one stress in every layer,

    sigma = d / sum_i(h_i / E_i),      strain_i = sigma / E_i,      sum_i(h_i * strain_i) = d,

so soft layers (fat) take most of the strain and stiff ones (skin, lesions) little. The same stress
times the contact area is the contact force, which is what ties this to a contact force model. A
material point at undeformed depth u below the skin ends at depth u - d * C(u) / C(H) below the face,
where C is the cumulative compliance: structures move up and thin.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def strain_profile(compliance_per_pa: np.ndarray, thickness_m: np.ndarray, n_support: int, indentation_m: float,
                   max_strain: float, strain: np.ndarray) -> float:
    """Fill ``strain`` (K,) for a column of K layers; returns the stress in Pa.

    Layer i has compliance ``compliance_per_pa[i]`` (1 / E) and thickness ``thickness_m[i]``; layers at
    and below ``n_support`` are the support and stay unstrained. Strain is capped at ``max_strain``
    (the cap, if reached, makes the column take less than the full indentation).
    """
    stress = 0.0
    if indentation_m > 0.0:   # else no stress, whatever the compliance
        total = 0.0
        for i in range(n_support):
            total += compliance_per_pa[i] * thickness_m[i]
        stress = indentation_m / total if total > 0.0 else 0.0
    for i in range(strain.shape[0]):
        strain[i] = min(stress * compliance_per_pa[i], max_strain) if i < n_support else 0.0
    return stress


def column_compression(youngs_modulus_pa: np.ndarray, du_m: float, indentation_m: float,
                       max_strain: float = 0.9) -> tuple[np.ndarray, float]:
    """Strain of each sample (K,) and the stress (Pa) of a column of moduli (K,) Pa sampled every ``du_m``."""
    modulus = np.asarray(youngs_modulus_pa, dtype=np.float64)
    if modulus.ndim != 1 or np.any(modulus <= 0):
        raise ValueError("youngs_modulus_pa must be a 1-D array of positive moduli (Pa)")
    if not du_m > 0:
        raise ValueError(f"column sample spacing {du_m} m must be > 0")
    strain = np.empty_like(modulus)
    stress = strain_profile(1.0 / modulus, np.full(len(modulus), float(du_m)), len(modulus), float(indentation_m),
                            float(max_strain), strain)
    return strain, float(stress)


def deformed_depth(strain: np.ndarray, du_m: float) -> np.ndarray:
    """Depth below the face (m) of each sample's top after compression, shape (K,): the cumulative
    compressed thickness of the samples above it."""
    thickness = (1.0 - np.asarray(strain, float)) * du_m
    return np.concatenate(([0.0], np.cumsum(thickness)[:-1]))
