"""Faults injected into a simulated scan, to test that the loop recovers or stops safely.

Times are seconds after the start of the SCAN phase. A fault with zero duration (or zero shift) is off.

- image dropout: the image source delivers frozen frames (the last good one repeated) or black frames;
- tracking dropout: the tracked probe pose is unavailable (frames are flagged, the pose held);
- phantom shift: the tissue moves suddenly by ``phantom_shift_m`` (robot base frame), as a patient
  would; a shift of a few millimetres tests recovery, a large shift away from the probe loses contact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline import se3
from pipeline.params import param


@dataclass(frozen=True)
class FaultParams:
    """Fault injection (all off by default)."""

    image_dropout: str = param("none", choices=("none", "frozen", "black"), doc="kind of image dropout")
    image_dropout_start_s: float = param(1.0, lo=0.0, hi=1e4, doc="image dropout start after scan start, s")
    image_dropout_duration_s: float = param(0.0, lo=0.0, hi=1e4, doc="image dropout length, s (0: off)")
    tracking_dropout_start_s: float = param(1.0, lo=0.0, hi=1e4, doc="tracking dropout start after scan start, s")
    tracking_dropout_duration_s: float = param(0.0, lo=0.0, hi=1e4, doc="tracking dropout length, s (0: off)")
    phantom_shift_m: tuple[float, float, float] = param((0.0, 0.0, 0.0), lo=-0.2, hi=0.2,
                                                        doc="sudden phantom displacement in the base frame, m")
    phantom_shift_at_s: float = param(1.0, lo=0.0, hi=1e4, doc="time of the phantom shift after scan start, s")


class FaultSchedule:
    """When each fault is active, given the scan phase's start time (s of simulation time)."""

    def __init__(self, params: FaultParams, scan_start_s: float):
        self.params = params
        self.scan_start_s = scan_start_s
        self._shift_on = bool(np.any(params.phantom_shift_m))

    def _within(self, t_s: float, start_s: float, duration_s: float) -> bool:
        u = t_s - self.scan_start_s - start_s
        return duration_s > 0 and 0.0 <= u < duration_s

    def image_dropout(self, t_s: float) -> str:
        """"none", "frozen" or "black" at ``t_s``."""
        p = self.params
        active = self._within(t_s, p.image_dropout_start_s, p.image_dropout_duration_s)
        return p.image_dropout if active else "none"

    def tracking_lost(self, t_s: float) -> bool:
        p = self.params
        return self._within(t_s, p.tracking_dropout_start_s, p.tracking_dropout_duration_s)

    def phantom_shifted(self, t_s: float) -> bool:
        """The phantom has shifted by ``t_s`` (and stays shifted)."""
        return self._shift_on and t_s - self.scan_start_s >= self.params.phantom_shift_at_s

    def phantom_offset(self, t_s: float) -> np.ndarray:
        """base-frame transform applied to the true phantom pose at ``t_s`` (identity before the shift)."""
        if self.phantom_shifted(t_s):
            return se3.make(translation=self.params.phantom_shift_m)
        return np.eye(4)
