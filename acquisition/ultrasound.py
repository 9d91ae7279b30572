"""The simulated linear-array B-mode scanner: tissue model + probe pose -> a 145 x 100 uint8 frame.

Per scan line (one per image column, along the probe's z axis from its face point):

1. Coupling: the line is coupled when its face point is inside the tissue or within ``gel_gap_m`` of the
   skin (the gap is filled with gel), and the labels hold tissue within ``gel_gap_m`` plus a voxel of
   that skin point (a contact model's surface and the voxels may disagree slightly, not more). An
   uncoupled element shows only its in-air reverberation. Without a contact model, the indentation
   comes from geometry: the 0.5 level of the tissue indicator smoothed over a voxel.
2. Compression: the tissue column under a pressed-in face point is shortened by the indentation, the
   strain shared over the layers by their Young's moduli (:mod:`acquisition.compression`).
3. Sampling: the material column is sampled in the phantom frame (nearest-voxel labels) and mapped to
   display depth through the strain and each tissue's speed of sound (the scanner assumes
   ``assumed_speed_m_s``, as a real one does).
4. Echoes: diffuse scatter from the tissue-fixed scatterer field (:mod:`acquisition.speckle`) times each
   tissue's scattering strength; specular echoes at label changes with the amplitude reflection
   coefficient (Z2 - Z1) / (Z2 + Z1); each interface passes 1 - R^2 of the round-trip amplitude, and
   attenuation (dB/cm/MHz, round trip) accumulates along the line, so bone and air shadow.
5. Lens reverberation: the pulse rings between the lens face and the matching layers; its echoes sit
   every ``lens_thickness_m * c0 / lens_speed_m_s`` and fall by R_front * ``lens_back_reflection`` per
   bounce, R_front being the lens/medium reflection (~1 against air, small against gel or skin).
6. Point-spread function: the complex reflectivity is convolved with an analytic Gaussian pulse at the
   centre frequency along the line and a Gaussian beam across lines; the envelope is its magnitude.
7. Scanner display: area-resampled to the output rows, electronic noise (power-added, drawn from the
   passed Generator each frame), time-gain compensation, log compression to ``dynamic_range_db``.

Everything that depends only on the tissue model is prepared once in :class:`UltrasoundSimulator`;
per frame the work is three compiled passes: the reflectivity line by line, the PSF and envelope, and
the display (after NumPy's noise draw).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic
from scipy.ndimage import gaussian_filter

from acquisition.compression import strain_profile
from acquisition.probe import ProbeParams
from acquisition.speckle import CELL_INDEX_LIMIT, amplitude_gain, occupancy, scatterer
from acquisition.tissue import LABEL, TISSUE_NAMES, TissueModel
from acquisition.tissue_properties import TissueProperties, default_tissue_properties, label_table
from pipeline import se3
from pipeline.params import param

AIR, GEL, BONE = LABEL["air"], LABEL["gel"], LABEL["bone"]
SKIN_SMOOTHING_VOXELS = 0.8  # Gaussian sigma of the smoothed skin indicator, voxels
OCCUPANCY_PAD = int(math.ceil(3.0 * SKIN_SMOOTHING_VOXELS))   # air voxels around the smoothed indicator
_SMOOTHED: dict[int, tuple[weakref.ref, np.ndarray]] = {}     # id(labels) -> (labels, its smoothed indicator)
_LN2, _INV_LN10, _SQRT2 = (np.float32(v) for v in (math.log(2.0), 1.0 / math.log(10.0), math.sqrt(2.0)))
_THIRD, _FIFTH, _SEVENTH, _NINTH = (np.float32(1.0 / k) for k in (3, 5, 7, 9))
_MANTISSA_STEP = np.float32(2.0 ** -23)   # float32 mantissa unit


class UltrasoundError(ValueError):
    """An input the simulator cannot image (wrong shape, non-finite pose); the message says which."""


@dataclass(frozen=True)
class UltrasoundParams:
    """The simulated scanner: coupling, beam, scatterers, display. Defaults: a VF13-5-like probe on an
    X300-like display (60 dB dynamic range, TGC matched to ~0.5 dB/cm/MHz)."""

    gel_gap_m: float = param(0.5e-3, lo=0.0, hi=0.01, doc="largest face-skin gap that gel still couples, m")
    oversampling: int = param(4, lo=1, hi=32, doc="internal axial samples per output row")
    axial_psf_sigma_m: float = param(0.12e-3, lo=1e-5, hi=2e-3, doc="axial pulse envelope sigma, m")
    lateral_psf_sigma_m: float = param(0.25e-3, lo=1e-5, hi=5e-3, doc="lateral beam profile sigma, m")
    scatterer_cell_m: float = param(50e-6, lo=5e-6, hi=1e-3, doc="scatterer grid cell side (phantom frame), m")
    backscatter_db: float = param(-36.0, lo=-100.0, hi=0.0,
                                  doc="diffuse scatter of strength-1 tissue per sample, dB re a perfect reflector")
    noise_db: float = param(-85.0, lo=-200.0, hi=0.0,
                            doc="electronic noise power before TGC, dB re a perfect reflector")
    gain_db: float = param(0.0, lo=-60.0, hi=60.0, doc="overall receive gain, dB")
    tgc_db_cm_mhz: float = param(0.5, lo=0.0, hi=5.0, doc="TGC slope as one-way attenuation it undoes, dB/cm/MHz")
    dynamic_range_db: float = param(60.0, lo=10.0, hi=120.0, doc="display dynamic range mapped to 0..255, dB")
    assumed_speed_m_s: float = param(1540.0, lo=1000.0, hi=2000.0, doc="speed of sound the scanner assumes, m/s")
    lens_thickness_m: float = param(1.0e-3, lo=1e-4, hi=5e-3, doc="acoustic lens thickness, m")
    lens_speed_m_s: float = param(1000.0, lo=500.0, hi=3000.0, doc="speed of sound in the silicone lens, m/s")
    lens_impedance_mrayl: float = param(1.4, lo=0.5, hi=5.0, doc="lens acoustic impedance, MRayl")
    lens_back_reflection: float = param(0.45, lo=0.0, hi=0.99,
                                        doc="amplitude returned by the matching layers per lens round trip")
    support_depth_m: float = param(0.04, lo=0.001, hi=0.3, doc="deepest support of the compressed column, m")
    max_strain: float = param(0.8, lo=0.0, hi=0.95, doc="largest compressive strain of a layer")


@dataclass(frozen=True)
class SimulatedFrame:
    """One B-mode frame and the per-line contact state it was made with."""

    image: np.ndarray           # (rows, columns) uint8
    coupled: np.ndarray         # (columns,) bool: the line's element couples into tissue
    indentation_m: np.ndarray   # (columns,) face point depth below the undeformed skin (< 0: gap), m
    stress_pa: np.ndarray       # (columns,) compressive stress of each line's tissue column, Pa (times the
                                # line's face area: the contact force the compression implies)


def smoothed_occupancy(labels: np.ndarray) -> np.ndarray:
    """The skin for geometric indentation: the tissue indicator of ``labels`` (Z, Y, X) smoothed over
    about a voxel, uint8 (255 = tissue), so its 0.5 level is a smooth surface instead of the voxel
    staircase (exact for a plane). Padded with ``OCCUPANCY_PAD`` voxels of air on every side, so that
    tissue touching the volume's border is smoothed against air too. Computed once per labels array
    (0.3 s; the scans of an experiment share their tissue model) and read-only."""
    cached = _SMOOTHED.get(id(labels))
    if cached is not None and cached[0]() is labels:
        return cached[1]
    tissue_indicator = gaussian_filter(np.pad((np.asarray(labels) != AIR).astype(np.float32), OCCUPANCY_PAD),
                                       SKIN_SMOOTHING_VOXELS, mode="constant")
    volume = np.rint(tissue_indicator * 255.0).astype(np.uint8)
    volume.flags.writeable = False
    _SMOOTHED.clear()   # one tissue at a time
    _SMOOTHED[id(labels)] = (weakref.ref(labels), volume)
    return volume


@numba.njit(cache=True, inline="always", error_model="numpy")
def _voxel(volume, i, j, k):
    """Value of voxel (i, j, k) (x, y, z indices) of a (Z, Y, X) volume; 0 (air) outside it."""
    if i < 0 or j < 0 or k < 0 or k >= volume.shape[0] or j >= volume.shape[1] or i >= volume.shape[2]:
        return AIR
    return volume[k, j, i]


@numba.njit(cache=True, error_model="numpy")
def _occupied(occupancy_volume, origin, inv_spacing, x, y, z):
    """Trilinear interpolation of the smoothed tissue indicator (uint8, 255 = tissue) at a phantom point,
    in [0, 1]; 0 outside the volume."""
    fx = (x - origin[0]) * inv_spacing[0]
    fy = (y - origin[1]) * inv_spacing[1]
    fz = (z - origin[2]) * inv_spacing[2]
    i0, j0, k0 = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
    wx, wy, wz = fx - i0, fy - j0, fz - k0
    total = 0.0
    for dk in range(2):
        for dj in range(2):
            for di in range(2):
                total += (_voxel(occupancy_volume, i0 + di, j0 + dj, k0 + dk)
                          * (wx if di else 1.0 - wx) * (wy if dj else 1.0 - wy) * (wz if dk else 1.0 - wz))
    return total / 255.0


@numba.njit(cache=True, error_model="numpy")
def _indentation(occupancy_volume, origin, inv_spacing, step_m, points, direction, max_indentation_m, max_gap_m,
                 out):
    """Signed depth of each face point below the skin along ``direction`` (< 0: a gap; -inf: none)."""
    for c in range(points.shape[0]):
        p = points[c]
        inside = _occupied(occupancy_volume, origin, inv_spacing, p[0], p[1], p[2]) >= 0.5
        sign = -1.0 if inside else 1.0
        limit = max_indentation_m if inside else max_gap_m
        out[c] = max_indentation_m if inside else -np.inf
        prev_t, prev_v = 0.0, _occupied(occupancy_volume, origin, inv_spacing, p[0], p[1], p[2]) - 0.5
        t = 0.0
        while t < limit:
            t = min(t + step_m, limit)
            s = sign * t
            v = _occupied(occupancy_volume, origin, inv_spacing, p[0] + s * direction[0],
                          p[1] + s * direction[1], p[2] + s * direction[2]) - 0.5
            if (v >= 0.0) != (prev_v >= 0.0):
                crossing = prev_t + (t - prev_t) * prev_v / (prev_v - v)
                out[c] = crossing if inside else -crossing
                break
            prev_t, prev_v = t, v


@numba.njit(cache=True, inline="always", error_model="numpy")
def _add_echo(rf, n, c, amplitude, z, two_k0):
    if 0 <= n < rf.shape[0]:
        rf[n, c, 0] += amplitude * math.cos(two_k0 * z)
        rf[n, c, 1] -= amplitude * math.sin(two_k0 * z)


@numba.njit(cache=True, error_model="numpy")
def _lens_reverberation(r_front, r_back, spacing_m, dz, two_k0, n_display, rows, echo_re, echo_im):
    """The lens ringing of a line with the front reflection coefficient ``r_front``: echo e at display
    sample rows[e] adds (echo_re[e], -echo_im[e]) to the reflectivity."""
    amplitude = r_front
    z = spacing_m
    depth = n_display * dz
    e = 0
    while z < depth and amplitude > 1e-7:
        rows[e] = int(z / dz)
        echo_re[e] = amplitude * math.cos(two_k0 * z)
        echo_im[e] = amplitude * math.sin(two_k0 * z)
        e += 1
        amplitude *= r_front * r_back
        z += spacing_m


def lens_reverberations(impedance: np.ndarray, lens_impedance_mrayl: float, r_back: float, spacing_m: float,
                        dz: float, two_k0: float, n_display: int) -> tuple[np.ndarray, np.ndarray]:
    """The lens ringing of a line by the label in front of the face: the front reflection |Z - Z_lens| /
    (Z + Z_lens), each echo ``spacing_m`` deeper and ``r_front * r_back`` weaker, down to 1e-7. Per label:
    the echoes' display samples (L, E) int64 (-1 past the last) and their (re, -im) parts (L, E, 2)."""
    n_max = int(n_display * dz / spacing_m) + 2
    rows = np.full((len(impedance), n_max), -1, np.int64)
    echo = np.zeros((len(impedance), n_max, 2))
    for lab, z in enumerate(impedance):
        _lens_reverberation(abs(z - lens_impedance_mrayl) / (z + lens_impedance_mrayl), r_back, spacing_m, dz,
                            two_k0, n_display, rows[lab], echo[lab, :, 0], echo[lab, :, 1])
    return rows, echo


@numba.njit(cache=True, inline="always", error_model="numpy")
def _add_reverberation(rf, c, rows, echo):
    """Add one label's lens ringing (``lens_reverberations`` rows (E,), echo (E, 2)) to line c."""
    for e in range(rows.shape[0]):
        n = rows[e]
        if n < 0:
            break
        if n < rf.shape[0]:
            rf[n, c, 0] += echo[e, 0]
            rf[n, c, 1] -= echo[e, 1]


@numba.njit(cache=True, error_model="numpy")
def _column_labels(labels, origin, inv_spacing, p, direction, t_skin, sample_depth, n, out, flat):
    """Nearest-voxel labels (air outside the volume) of the material samples k < n below the skin point
    (sample k at depth ``sample_depth[k]`` = (k + 1/2) du below it), into ``out``: all n are looked up
    before the column logic uses them. The voxel indices are computed in a loop of their own (``flat``,
    (n,) int32 scratch: the flat index, -1 outside), then the labels gathered: 3x faster than both at once.
    The indices stay floats until the flat one (exact: below 2**53), which converts to int32 (the volume
    has fewer than 2**31 voxels): AVX2 converts doubles to int32 lanes, not to int64 (3.3x faster again)."""
    nz, ny, nx = labels.shape
    px, py, pz = p[0], p[1], p[2]
    dx, dy, dw = direction[0], direction[1], direction[2]
    ox, oy, oz = origin[0], origin[1], origin[2]
    sx, sy, sz = inv_spacing[0], inv_spacing[1], inv_spacing[2]
    fnx, fny, fnz = float(nx), float(ny), float(nz)
    for k in range(n):
        t = t_skin + sample_depth[k]
        i = np.floor((px + t * dx - ox) * sx + 0.5)
        j = np.floor((py + t * dy - oy) * sy + 0.5)
        m = np.floor((pz + t * dw - oz) * sz + 0.5)
        inside = (i >= 0.0) & (j >= 0.0) & (m >= 0.0) & (i < fnx) & (j < fny) & (m < fnz)
        flat[k] = np.int32((m * fny + j) * fnx + i if inside else -1.0)
    voxels = labels.reshape(-1)
    for k in range(n):
        out[k] = voxels[flat[k]] if flat[k] >= 0 else AIR


@numba.njit(cache=True, error_model="numpy")
def _add_scatter(rf, c, p, direction, rows, t_m, weight, occupancy_, gain, m, inv_cell, seed, s_re, s_im):
    """Diffuse scatter of the first ``m`` recorded samples of line c: sample j lies t_m[j] along the beam
    from the face point p and adds weight[j] times its scatterer (cell occupancy occupancy_[j], amplitude
    gain gain[j]) to rf[rows[j], c]. The scatterers are drawn in a loop of their own (the compiler
    vectorises the hash), then added in order."""
    px, py, pz = p[0], p[1], p[2]
    dx, dy, dw = direction[0], direction[1], direction[2]
    for j in range(m):
        t = t_m[j]
        s_re[j], s_im[j] = scatterer(px + t * dx, py + t * dy, pz + t * dw, inv_cell, seed, occupancy_[j], gain[j])
    for j in range(m):
        n = rows[j]
        rf[n, c, 0] += weight[j] * s_re[j]
        rf[n, c, 1] += weight[j] * s_im[j]


@numba.njit(cache=True, error_model="numpy")
def _layers(column, n_u, first_tissue, support_limit, du, compliance, change, label, start, thickness,
            layer_compliance):
    """Cut the column's first ``n_u`` samples into layers: runs of one label, the support starting a layer
    of its own. The support starts at the first air or bone sample from ``first_tissue`` on, at sample
    ``support_limit`` (<= n_u) at the latest. Fills each layer's label, first sample (``start`` has one
    entry more: the end), thickness (m) and compliance; returns (layers, layers above the support).

    The runs come from a byte mask of label changes (``change``: uint8 scratch, a multiple of 8 long,
    at least n_u), computed in one loop the compiler vectorises and read 8 bytes at a time, most of
    which hold no change; the support is then looked for run by run."""
    change[0] = 1
    for m in range(n_u - 1):
        change[m + 1] = column[m + 1] != column[m]
    for k in range(n_u, 8 * ((n_u + 7) // 8)):
        change[k] = 0
    words = change.view(np.uint64)
    n_layers = 0
    for w in range((n_u + 7) // 8):
        if words[w] != 0:
            for k in range(8 * w, 8 * w + 8):
                if change[k]:
                    label[n_layers] = column[k]
                    start[n_layers] = k
                    n_layers += 1
    start[n_layers] = n_u
    n_support = support_limit
    for i in range(n_layers):
        if start[i + 1] <= first_tissue:
            continue
        top = max(start[i], first_tissue)
        if top >= support_limit:
            break
        if label[i] == AIR or label[i] == BONE:
            n_support = top
            break
    above_support = n_layers
    for i in range(n_layers):
        if start[i] == n_support:
            above_support = i
            break
        if start[i + 1] > n_support:   # the support starts inside layer i: split it there
            for j in range(n_layers, i, -1):
                start[j + 1] = start[j]
                label[j] = label[j - 1]
            start[i + 1] = n_support
            n_layers += 1
            above_support = i + 1
            break
    for i in range(n_layers):
        thickness[i] = (start[i + 1] - start[i]) * du
        layer_compliance[i] = compliance[label[i]]
    return n_layers, above_support


@numba.njit(cache=True, error_model="numpy")
def _reflectivity(labels, origin, inv_spacing, sample_depth, speed, impedance, attenuation_step, amplitude,
                  occupancy_, scatter_gain, compliance, points, direction, indentation, gel_gap_m, tolerance_m, dz,
                  n_material, support_depth_m, max_strain, inv_cell, seed, c0, two_k0, lens_rows, lens_echo,
                  rf, coupled, stress, column, flat, change, label, start, thickness, layer_compliance, strain, zd,
                  rows, t_m, weight, occupied, gain_m, s_re, s_im):
    """Complex reflectivity (rf: (N, C, 2) real and imaginary parts) of every scan line, before the PSF;
    rf, coupled (C,) and stress (C,) are zero on entry.

    The material column and the display are sampled at the same step ``dz`` (m); ``sample_depth``
    (n_material,) is (k + 1/2) dz, material sample k's centre below the skin. ``lens_rows``,
    ``lens_echo``: each front label's lens ringing (:func:`lens_reverberations`). The remaining arguments
    are scratch buffers: column, flat (n_material,); change (n_material rounded up to a multiple of 8);
    label, start, thickness, layer_compliance, strain, zd (n_material + 1,) per layer; rows, t_m, weight,
    occupied, gain_m, s_re, s_im (N,) per display sample.
    """
    du = dz
    n_display = rf.shape[0]
    z_last = (n_display - 0.5) * dz   # the deepest display sample
    for c in range(points.shape[0]):
        ind = indentation[c]
        p = points[c]
        if not ind >= -gel_gap_m:  # also NaN and -inf: no skin within a gel gap
            _add_reverberation(rf, c, lens_rows[AIR], lens_echo[AIR])
            continue
        gap = max(-ind, 0.0)
        delta = max(ind, 0.0)
        t_skin = -ind
        n_u = min(n_material, int((max(support_depth_m, 1.15 * n_display * dz) + delta) / du) + 2)
        # The material column below the undeformed skin point (sample k: the segment [k du, (k + 1) du)
        # below it).
        _column_labels(labels, origin, inv_spacing, p, direction, t_skin, sample_depth, n_u, column, flat)
        first_tissue = 0
        while first_tissue < n_u and column[first_tissue] == AIR:
            first_tissue += 1
        if first_tissue == n_u or first_tissue * du > tolerance_m:
            # No tissue near the skin point (the contact model's surface and the labels disagree): air.
            _add_reverberation(rf, c, lens_rows[AIR], lens_echo[AIR])
            continue
        coupled[c] = True
        # A thin gap between the face and the voxelised skin is gel; pressed in, the voxelised skin starts
        # at the face, not below it.
        lead = column[first_tissue] if delta > 0.0 else GEL
        for k in range(first_tissue):
            column[k] = lead
        # The support: where the beam leaves the tissue or meets bone, at most support_depth_m deep.
        support_limit = min(int(support_depth_m / du) + 1, n_u)
        n_layers, above_support = _layers(column, n_u, first_tissue, support_limit, du, compliance, change, label,
                                          start, thickness, layer_compliance)
        stress[c] = strain_profile(layer_compliance[:n_layers], thickness[:n_layers], above_support, delta,
                                   max_strain, strain[:n_layers])
        # Display depth (what the scanner assumes from the echo time) of each layer's top, down to the
        # first one below the deepest display sample.
        zd[0] = gap * c0 / speed[GEL]
        for i in range(n_layers):
            zd[i + 1] = zd[i] + (1.0 - strain[i]) * thickness[i] * c0 / speed[label[i]]
            if zd[i + 1] > z_last:
                n_layers = i + 1
                break
        front = GEL if gap > 0.0 else column[0]
        _add_reverberation(rf, c, lens_rows[front], lens_echo[front])
        prev = front
        gain = 1.0
        i = -1   # the layer of the display samples; -1: the gel gap above the first
        lab = GEL
        top = 0.0    # display depth of the layer's top, m
        u0 = 0.0     # material depth below the skin of the layer's top, m
        scale = 0.0  # material depth per display depth in the layer (0 in the gap: the skin point)
        m = 0  # samples that scatter, added after the pass
        n = 0
        while n < n_display:   # layer by layer: display samples n <= sample < end
            z = sample_depth[n]
            while i < n_layers and zd[i + 1] <= z:
                i += 1
                if i < n_layers:
                    lab = label[i]
                    top = zd[i]
                    u0 = start[i] * du
                    scale = thickness[i] / (zd[i + 1] - zd[i])
            if i == n_layers:
                break  # beyond the sampled column
            # The layer's samples end at the first one at or below its bottom: estimated, then exact.
            bottom = zd[i + 1]
            end = max(n + 1, int(min(bottom / dz, n_display)))
            while end > n + 1 and sample_depth[end - 1] >= bottom:
                end -= 1
            while end < n_display and sample_depth[end] < bottom:
                end += 1
            if lab != prev:
                r = (impedance[lab] - impedance[prev]) / (impedance[lab] + impedance[prev])
                _add_echo(rf, n, c, gain * r, z, two_k0)
                gain *= 1.0 - r * r
                prev = lab
            # The round trip's gain before each sample of the layer, down to -140 dB (below any display).
            a, att = amplitude[lab], attenuation_step[lab]
            faded = False
            for k in range(n, end):
                weight[m + k - n] = gain * a
                gain *= att
                if gain < 1e-7:
                    end, faded = k + 1, True
                    break
            if a > 0.0:   # the layer's samples scatter: recorded for _add_scatter
                occ, g = occupancy_[lab], scatter_gain[lab]
                for k in range(n, end):
                    rows[m] = k
                    t_m[m] = t_skin + (u0 + (sample_depth[k] - top) * scale)
                    occupied[m] = occ
                    gain_m[m] = g
                    m += 1
            if faded:
                break
            n = end
        _add_scatter(rf, c, p, direction, rows, t_m, weight, occupied, gain_m, m, inv_cell, seed, s_re, s_im)


@intrinsic
def _fma32(typingctx, a, b, c):
    """a * b + c in float32 with one rounding (LLVM's fma; one instruction on FMA3 CPUs)."""
    if not a == b == c == types.float32:
        return None

    def codegen(context, builder, signature, args):
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.FloatType(), [ir.FloatType()] * 3),
                                             "llvm.fma.f32")
        return builder.call(fma, args)

    return types.float32(types.float32, types.float32, types.float32), codegen


@numba.njit(cache=True, inline="always", error_model="numpy")
def _beam_at(x, j, lateral):
    """The beam pass (:func:`_psf_envelope`) at float j of an interleaved (re, im) row x, zero outside it."""
    def at(i):
        return x[i] if 0 <= i < x.shape[0] else np.float32(0.0)

    total = _fma32(at(j), lateral[0], (at(j - 2) + at(j + 2)) * lateral[1])
    for t in range(2, len(lateral)):
        total = _fma32(at(j + 2 * t) + at(j - 2 * t), lateral[t], total)
    return total


@numba.njit(cache=True, error_model="numpy")
def _psf_envelope(rf, lateral, axial_re, axial_im, beam, by_re, by_im, out):
    """Envelope of the reflectivity rf (N, C, 2) float32 through the separable PSF into ``out`` (R, C)
    float32: the Gaussian beam across lines, then the analytic pulse along them (zero outside the
    image), the magnitude of the analytic signal (rf * h_re - i rf * h_im's parts recombined), averaged
    over each N / R rows (the rows summed in order from 0, times 1 / factor, float32).

    The taps are tuples from the centre out (the beam and the real pulse are even, the imaginary pulse
    odd; its centre tap unused), so the tap loops unroll. The arithmetic is that of OpenCV's sepFilter2D
    on AVX2 with FMA3, which this replaces (bit-identical for beams of 3 or 5 taps, the default 5; for
    more, OpenCV's generic row filter sums in another order): across lines
    fma(x[+2] + x[-2], k2, fma(x, k0, (x[-1] + x[+1]) * k1)) (further taps likewise outside), along them
    fma(x[+k] + x[-k], h_k, ...) from fma(x, h_0, 0) for the even pulse and fma(x[+k] - x[-k], h_k, ...)
    from 0 for the odd one, k = 1, 2, ... Scratch: beam (N + 2 H, 2 C) for the beam pass with H zero
    rows above and below (H = len(axial_re) - 1), by_re and by_im (2 C,) for one row through each pulse."""
    n_rf, columns = rf.shape[0], rf.shape[1]
    width = 2 * columns                 # (re, im) interleaved along the row
    lines = rf.reshape(n_rf, width)
    reach = 2 * (len(lateral) - 1)      # the beam's last tap, in floats along the row
    half = len(axial_re) - 1
    zero = np.float32(0.0)
    beam[:half] = zero
    beam[half + n_rf:] = zero
    for n in range(n_rf):
        x, row = lines[n], beam[half + n]
        for m in range(width - 2 * reach):   # float j = m + reach: indices from m stay non-negative
            total = _fma32(x[m + reach], lateral[0], (x[m + reach - 2] + x[m + reach + 2]) * lateral[1])
            for t in range(2, len(lateral)):
                total = _fma32(x[m + reach + 2 * t] + x[m + reach - 2 * t], lateral[t], total)
            row[m + reach] = total
        for j in range(min(reach, width)):   # the edge lines: their neighbours past the edge are zero
            row[j] = _beam_at(x, j, lateral)
            row[width - 1 - j] = _beam_at(x, width - 1 - j, lateral)
    factor = n_rf // out.shape[0]
    scale = np.float32(1.0) / np.float32(factor)
    for i in range(out.shape[0]):
        out[i] = zero
        for n in range(i * factor, (i + 1) * factor):
            centre = half + n
            for j in range(width):      # the compiler vectorises it, the taps unrolled
                even = _fma32(beam[centre, j], axial_re[0], zero)
                odd = zero
                for k in range(1, half + 1):
                    up, down = beam[centre + k, j], beam[centre - k, j]
                    even = _fma32(up + down, axial_re[k], even)
                    odd = _fma32(up - down, axial_im[k], odd)
                by_re[j] = even
                by_im[j] = odd
            for c in range(columns):
                re = by_re[2 * c] - by_im[2 * c + 1]
                im = by_im[2 * c] + by_re[2 * c + 1]
                out[i, c] += np.sqrt(re * re + im * im)
        for c in range(columns):
            out[i, c] *= scale


@numba.njit(cache=True, inline="always", error_model="numpy")
def _log10_near(bits):
    """log10 of the positive normal float32 with bit pattern ``bits`` (int32), in float32 (within 4.9e-6 of
    the exact value for x in [1e-30, 1e6], 1.4e-6 in [1e-10, 1.1]): the exponent and the mantissa m
    apart (m in [sqrt(1/2), sqrt(2)), exact), ln m by the atanh series 2 s (1 + s^2/3 + ... + s^8/9),
    s = (m - 1) / (m + 1), |s| < 0.172. Integer and float32 arithmetic only: the compiler vectorises it
    eight lanes wide (log10f, a library call, it cannot)."""
    exponent = np.float32(((bits >> 23) & 0xFF) - 127)
    m = np.float32(1.0) + np.float32(bits & 0x7FFFFF) * _MANTISSA_STEP
    if m > _SQRT2:
        m *= np.float32(0.5)
        exponent += np.float32(1.0)
    one = np.float32(1.0)
    s = (m - one) / (m + one)
    s2 = s * s
    ln_m = np.float32(2.0) * s * (one + s2 * (_THIRD + s2 * (_FIFTH + s2 * (_SEVENTH + s2 * _NINTH))))
    return (exponent * _LN2 + ln_m) * _INV_LN10


@numba.njit(cache=True, error_model="numpy")
def _log_compress(envelope, noise, noise_power, tgc_db, dynamic_range_db, level, out):
    """The display's grey levels (R, C) uint8 into ``out``: power = noise * noise_power + envelope^2
    (float32, at least 1e-30), dB = 10 log10(power) + tgc_db (R, 1), grey = (dB + dynamic_range_db) * 255 /
    dynamic_range_db clipped to [0, 255] and truncated, every step in float32 as NumPy does it with
    log10f. The logarithm comes from :func:`_log10_near` instead, and log10f is called only for the
    pixels whose grey level from it lies within 1e-3 of an integer: log10f differs from it by at most
    5.7e-6 (every float32 power in [1e-30, 1e6] checked; 1.4e-6 in [1e-10, 1.1], where the default
    display is not saturated), which with both ways' float32 roundings moves a grey level by less than
    5e-4 (2.1e-4 there), so every other pixel truncates to the same integer. ``level`` (R, C) float32
    scratch."""
    rows, columns = envelope.shape
    ten, tiny, one, margin = np.float32(10.0), np.float32(1e-30), np.float32(1.0), np.float32(1e-3)
    range_db, scale = np.float32(dynamic_range_db), np.float32(255.0 / dynamic_range_db)
    bits = level.view(np.int32)
    for r in range(rows):
        for c in range(columns):
            power = np.float32(noise[r, c] * noise_power + envelope[r, c] * envelope[r, c])
            level[r, c] = tiny if power < tiny else power
        tgc = tgc_db[r, 0]
        near = False
        for c in range(columns):   # the compiler vectorises this loop
            grey = ((_log10_near(bits[r, c]) * ten + tgc) + range_db) * scale
            whole = np.floor(grey)
            near |= (grey - whole < margin) | (whole + one - grey < margin)
            out[r, c] = np.uint8(min(max(whole, np.float32(0.0)), np.float32(255.0)))
        if near:
            for c in range(columns):
                grey = ((_log10_near(bits[r, c]) * ten + tgc) + range_db) * scale
                whole = np.floor(grey)
                if grey - whole < margin or whole + one - grey < margin:
                    exact = ((np.log10(level[r, c]) * ten + tgc) + range_db) * scale
                    out[r, c] = np.uint8(min(max(exact, np.float32(0.0)), np.float32(255.0)))


class UltrasoundSimulator:
    """B-mode frames of one tissue model through one probe.

    Parameters
    ----------
    tissue : the labelled tissue in the phantom frame.
    probe : image geometry and centre frequency.
    params : the scanner model.
    speckle_seed : seed of the tissue-fixed scatterer field (the same seed: the same tissue speckle).
    properties : tissue properties by name (default: ``data/tissues.toml``).

    One simulator makes one frame at a time (it reuses scratch buffers); use one per thread.
    """

    def __init__(self, tissue: TissueModel, probe: ProbeParams | None = None,
                 params: UltrasoundParams | None = None, speckle_seed: int = 0,
                 properties: dict[str, TissueProperties] | None = None) -> None:
        self.tissue = tissue
        self.probe = probe or ProbeParams()
        self.params = params or UltrasoundParams()
        p, f0 = self.params, self.probe.center_frequency_hz
        props = properties or default_tissue_properties()
        missing = [name for name in TISSUE_NAMES if name not in props]
        if missing:
            raise UltrasoundError(f"tissue properties lack {', '.join(missing)}; load a complete table with "
                                  f"acquisition.tissue_properties.load_tissue_properties")
        if not 0 <= speckle_seed < 2**64:
            raise UltrasoundError(f"speckle_seed {speckle_seed} must be an integer in [0, 2**64)")
        self.labels = np.ascontiguousarray(tissue.labels)
        self.origin = np.asarray(tissue.origin_m, np.float64)
        self.inv_spacing = 1.0 / np.asarray(tissue.spacing_m, np.float64)
        self.occupancy_volume = smoothed_occupancy(tissue.labels)
        self.occupancy_origin = self.origin - OCCUPANCY_PAD * np.asarray(tissue.spacing_m, np.float64)
        # How far below a contact model's skin point the voxelised tissue may start and still couple.
        self.surface_tolerance_m = p.gel_gap_m + float(np.max(tissue.spacing_m))
        self.surface_step_m = 0.5 * float(np.min(tissue.spacing_m))
        self.line_x_m = self.probe.line_x_m()
        _, dz_row = self.probe.pixel_spacing_m
        self.dz = dz_row / p.oversampling
        self.n_display = self.probe.rows * p.oversampling
        c0 = p.assumed_speed_m_s
        self.speed = label_table(props, "speed_m_s")
        self.impedance = label_table(props, "impedance_mrayl")
        alpha = np.array([props[name].attenuation_np_per_m(f0) for name in TISSUE_NAMES])
        # Round-trip amplitude factor per display sample: the physical path of one sample is dz c / c0.
        self.attenuation_step = np.exp(-2.0 * alpha * self.dz * self.speed / c0)
        self.amplitude = label_table(props, "scattering_strength") * 10.0 ** (p.backscatter_db / 20.0)
        self.occupancy = occupancy(label_table(props, "scatterer_density_per_mm3"), p.scatterer_cell_m)
        self.amplitude[self.occupancy <= 0.0] = 0.0
        with np.errstate(divide="ignore"):   # no scatterers: no amplitude either
            self.scatter_gain = amplitude_gain(self.occupancy)
        self.compliance = 1.0 / label_table(props, "youngs_modulus_pa")
        self.two_k0 = 2.0 * 2.0 * math.pi * f0 / c0
        self.lens_spacing_m = p.lens_thickness_m * c0 / p.lens_speed_m_s
        # Longest material column: the deeper of support and imaged depth (15 % for fast tissue), plus the
        # largest indentation (capped at the support depth).
        longest_m = max(p.support_depth_m, 1.15 * self.probe.depth_m) + p.support_depth_m
        self.n_material = int(longest_m / self.dz) + 2
        self.sample_depth_m = (np.arange(self.n_material) + 0.5) * self.dz   # material sample k's centre, m
        # Every point a line scatters from lies within a material column of the tissue volume's box.
        box_m = np.abs([self.origin, self.origin + np.asarray(self.labels.shape[::-1]) * tissue.spacing_m])
        reach_m = float(box_m.max()) + self.n_material * self.dz + self.surface_tolerance_m
        if not reach_m / p.scatterer_cell_m < CELL_INDEX_LIMIT - 1:
            raise UltrasoundError(f"the tissue lies {reach_m:.3g} m from the phantom origin, beyond the scatterer "
                                  f"field's {CELL_INDEX_LIMIT - 1} cells of {p.scatterer_cell_m} m; give the tissue "
                                  f"model an origin near the tissue")
        self.axial_re, self.axial_im = self._axial_pulse()
        self.lateral = self._lateral_beam()
        # Each kernel from its centre out (the beam and the real pulse even, the imaginary pulse odd).
        beam_half, pulse_half = self.lateral.shape[1] // 2, self.axial_re.shape[0] // 2
        self._psf_taps = (tuple(self.lateral[0, beam_half:]), tuple(self.axial_re[pulse_half:, 0]),
                          tuple(self.axial_im[pulse_half:, 0]))
        self._psf_scratch = (np.zeros((self.n_display + 2 * pulse_half, 2 * self.probe.columns), np.float32),
                             np.zeros(2 * self.probe.columns, np.float32), np.zeros(2 * self.probe.columns, np.float32))
        rows_z = self.probe.row_z_m()
        self.tgc_db = (2.0 * p.tgc_db_cm_mhz * f0 / 1e6 * rows_z * 100.0 + p.gain_db).astype(np.float32)[:, None]
        self.noise_power = np.float32(10.0 ** (p.noise_db / 10.0))
        self.speckle_seed = np.uint64(speckle_seed)
        n_display, n_material = self.n_display, self.n_material
        self.lens_rows, self.lens_echo = lens_reverberations(self.impedance, p.lens_impedance_mrayl,
                                                             p.lens_back_reflection, self.lens_spacing_m, self.dz,
                                                             self.two_k0, n_display)
        layer = n_material + 1
        self._scratch = (np.zeros(n_material, np.uint8), np.zeros(n_material, np.int32),
                         np.zeros(8 * ((n_material + 7) // 8), np.uint8),
                         np.zeros(layer, np.uint8), np.zeros(layer, np.int64), np.zeros(layer), np.zeros(layer),
                         np.zeros(layer), np.zeros(layer + 1),
                         np.zeros(n_display, np.int64), np.zeros(n_display), np.zeros(n_display), np.zeros(n_display),
                         np.zeros(n_display), np.zeros(n_display), np.zeros(n_display))

    def _axial_pulse(self) -> tuple[np.ndarray, np.ndarray]:
        """Analytic Gaussian pulse sampled at the internal step: real and imaginary taps (T, 1) float32."""
        sigma = self.params.axial_psf_sigma_m
        half = int(math.ceil(3.0 * sigma / self.dz))
        z = np.arange(-half, half + 1) * self.dz
        envelope = np.exp(-0.5 * (z / sigma) ** 2)
        return ((envelope * np.cos(self.two_k0 * z)).astype(np.float32)[:, None],
                (envelope * np.sin(self.two_k0 * z)).astype(np.float32)[:, None])

    def _lateral_beam(self) -> np.ndarray:
        """Gaussian beam profile across lines, normalised to unit sum, (1, T) float32."""
        dx, _ = self.probe.pixel_spacing_m
        sigma = self.params.lateral_psf_sigma_m / dx
        half = max(1, int(math.ceil(3.0 * sigma)))
        w = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
        return (w / w.sum()).astype(np.float32)[None, :]

    def _lines(self, base_T_phantom: np.ndarray, base_T_probe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Face points of the scan lines (C, 3) and the beam direction (3,), phantom frame."""
        base_T_phantom, base_T_probe = np.asarray(base_T_phantom, float), np.asarray(base_T_probe, float)
        for name, T in (("base_T_phantom", base_T_phantom), ("base_T_probe", base_T_probe)):
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise UltrasoundError(f"{name} must be a finite 4x4 pose, got shape {T.shape}")
        phantom_T_probe = se3.inv(base_T_phantom) @ base_T_probe
        points = phantom_T_probe[:3, 3] + np.outer(self.line_x_m, phantom_T_probe[:3, 0])
        return points, np.ascontiguousarray(phantom_T_probe[:3, 2])

    def indentation(self, base_T_phantom: np.ndarray, base_T_probe: np.ndarray,
                    max_gap_m: float = 0.005) -> np.ndarray:
        """Depth (m) of each scan line's face point below the undeformed skin along the beam, (C,).

        From geometry alone (the tissue's label boundary, trilinear to sub-voxel precision): positive
        when pressed in (capped at ``support_depth_m``), negative for a gap, -inf when no skin lies within
        ``max_gap_m`` ahead of the face.
        """
        points, direction = self._lines(base_T_phantom, base_T_probe)
        out = np.empty(len(points))
        _indentation(self.occupancy_volume, self.occupancy_origin, self.inv_spacing, self.surface_step_m, points,
                     direction, self.params.support_depth_m, float(max_gap_m), out)
        return out

    def frame(self, base_T_phantom: np.ndarray, base_T_probe: np.ndarray, rng: np.random.Generator,
              indentation_m: np.ndarray | None = None) -> SimulatedFrame:
        """Simulate one frame.

        Parameters
        ----------
        base_T_phantom : (4, 4) the TRUE phantom pose in the base frame.
        base_T_probe : (4, 4) the probe pose in the base frame.
        rng : the Generator of this frame's electronic noise.
        indentation_m : (columns,) face depth below the undeformed skin per line, m (< 0: gap, -inf: no
            skin); from the contact model. ``None``: from geometry alone, as :meth:`indentation` with the
            search ahead limited to about two gel gaps (farther skin is -inf: uncoupled either way).
        """
        points, direction = self._lines(base_T_phantom, base_T_probe)
        columns = self.probe.columns
        if indentation_m is None:
            indentation_m = np.empty(columns)
            search_m = 2.0 * self.params.gel_gap_m + self.surface_step_m
            _indentation(self.occupancy_volume, self.occupancy_origin, self.inv_spacing, self.surface_step_m,
                         points, direction, self.params.support_depth_m, search_m, indentation_m)
        else:
            indentation_m = np.asarray(indentation_m, np.float64)
            if indentation_m.shape != (columns,) or np.any(np.isnan(indentation_m)):
                raise UltrasoundError(f"indentation_m must be ({columns},) per-line depths in m (no NaN), "
                                      f"got shape {indentation_m.shape}")
            indentation_m = np.minimum(indentation_m, self.params.support_depth_m)
        p = self.params
        rf = np.zeros((self.n_display, columns, 2), np.float32)
        coupled = np.zeros(columns, np.bool_)
        stress = np.zeros(columns)
        _reflectivity(self.labels, self.origin, self.inv_spacing, self.sample_depth_m, self.speed,
                      self.impedance, self.attenuation_step, self.amplitude, self.occupancy, self.scatter_gain,
                      self.compliance, points, direction, indentation_m, p.gel_gap_m, self.surface_tolerance_m,
                      self.dz, self.n_material, p.support_depth_m, p.max_strain, 1.0 / p.scatterer_cell_m,
                      self.speckle_seed, p.assumed_speed_m_s, self.two_k0, self.lens_rows, self.lens_echo, rf,
                      coupled, stress, *self._scratch)
        image = self.display(self.envelope(rf), rng)
        return SimulatedFrame(image=image, coupled=coupled, indentation_m=indentation_m, stress_pa=stress)

    def envelope(self, rf: np.ndarray) -> np.ndarray:
        """Envelope of the reflectivity (N, C, 2) float32 through the PSF, resampled to (rows, columns)
        float32 (one compiled pass, :func:`_psf_envelope`)."""
        envelope = np.empty((self.probe.rows, self.probe.columns), np.float32)
        _psf_envelope(np.ascontiguousarray(rf, np.float32), self._psf_taps[0], self._psf_taps[1],
                      self._psf_taps[2], *self._psf_scratch, envelope)
        return envelope

    def display(self, envelope: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Scanner display of an envelope (rows, columns): electronic noise, TGC, log compression -> uint8."""
        noise = rng.standard_exponential(envelope.shape, dtype=np.float32)
        image = np.empty(envelope.shape, np.uint8)
        _log_compress(envelope, noise, self.noise_power, self.tgc_db, self.params.dynamic_range_db,
                      np.empty(envelope.shape, np.float32), image)   # power floor 1e-30: -300 dB, black
        return image
