"""Confidence-map visual servo (paper II.D): two probe degrees of freedom adjusted at the image rate.

Each frame the servo turns the features of the confidence map (:mod:`acquisition.servo_features`) into a
translation ``dz`` along the probe axis (into tissue when the mean confidence is below its set point)
and an in-plane rotation ``dtheta`` about the probe's y axis *about the end of the transducer that keeps
contact* (the end on the side of the barycentre). They accumulate as in eq. 1::

    adj_T_vs(i)  = H_dz · H_t · H_dtheta · H_t^-1        (H_t: translation of ±aperture/2 along x)
    ref_T_adj(i) = ref_T_adj(i-1) · adj_T_vs(i)           (limited to the configured deviation)
    base_T_vs(i) = base_T_ref(i) · ref_T_adj(i)

The paper's eq. 1 writes H_dz H_t H_dtheta; the trailing H_t^-1 returns to the probe origin so that the
rotation is *about* the transducer end rather than a rotation plus a shift of the frame by half a width.

Controllers (``ServoParams.controller``), both on the rates of the two adjustments:

- ``pd``: the paper's PD with third-order error scaling, per error e:
  ``rate = kp · (e + k3 · e^3) + kd · de/dt``; the increment is ``rate · dt``. Because increments
  accumulate, this acts on the pose like a PI controller on the error (the kp term integrates).
- ``pd_ff``: the same PD plus a feed-forward rate from the planned surface: how fast the surface under
  the reference moves along the probe axis and tilts in-plane as the reference advances
  (:mod:`acquisition.surface_feedforward`), so the PD only corrects what the model got wrong; and the
  angle gains scheduled on confidence, down to zero when the map shows no contact (the barycentre is
  then noise).

Both drop an increment that would widen the gap between the commanded and the measured probe pose
beyond ``windup_limit_m`` / ``windup_limit_rad`` (anti-windup, see :meth:`VisualServo.step`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from acquisition.probe import ProbeParams
from acquisition.servo_features import ServoFeatures
from pipeline import se3
from pipeline.params import param


@dataclass(frozen=True)
class ServoParams:
    """Visual-servo gains, set point, feature section and safety bounds."""

    enabled: bool = param(True, doc="adjust the reference with the confidence-map servo")
    controller: str = param("pd", choices=("pd", "pd_ff"), doc="the paper's PD, or PD + planned-surface feed-forward")
    c_set: float = param(0.9, lo=0.0, hi=1.0, doc="set point of the top section's mean confidence")
    top_section_depth_m: float = param(0.025, lo=0.001, hi=0.05, doc="depth of the top section P (skin, fat), m")
    kp_z: float = param(0.02, lo=0.0, hi=1.0, doc="z rate per unit confidence error, m/s")
    kd_z: float = param(0.0005, lo=0.0, hi=1.0, doc="z rate per unit confidence-error rate, m")
    k3_z: float = param(4.0, lo=0.0, hi=1e3, doc="third-order scaling of the confidence error (1/unit^2)")
    kp_theta: float = param(1.5, lo=0.0, hi=50.0, doc="rotation rate per rad of barycentre angle, 1/s")
    kd_theta: float = param(0.05, lo=0.0, hi=10.0, doc="rotation rate per rad/s of barycentre-angle rate")
    k3_theta: float = param(20.0, lo=0.0, hi=1e4, doc="third-order scaling of the angle error, 1/rad^2")
    derivative_filter_s: float = param(0.1, lo=0.0, hi=2.0, doc="time constant of the error-rate low-pass, s")
    max_rate_z_m_s: float = param(0.02, lo=1e-4, hi=0.2, doc="largest z adjustment rate, m/s")
    max_rate_theta_rad_s: float = param(0.5, lo=1e-3, hi=5.0, doc="largest rotation adjustment rate, rad/s")
    windup_limit_m: float = param(0.004, lo=1e-4, hi=0.1,
                                  doc="anti-windup: no further z increments while the probe trails by more, m")
    windup_limit_rad: float = param(0.05, lo=1e-3, hi=1.0,
                                    doc="anti-windup: no further rotation while the probe trails by more, rad")
    max_translation_m: float = param(0.025, lo=0.0, hi=0.1, doc="largest deviation from the reference, m")
    max_rotation_rad: float = param(0.35, lo=0.0, hi=1.5, doc="largest rotation away from the reference, rad")
    no_contact_confidence: float = param(0.5, lo=0.0, hi=1.0,
                                         doc="pd_ff: mean confidence of a probe in air (angle not trusted)")
    min_contact_confidence: float = param(0.7, lo=0.0, hi=1.0,
                                          doc="pd_ff: from this mean confidence on the angle is fully trusted")

    def validate(self) -> None:
        if not self.no_contact_confidence < self.min_contact_confidence:
            raise ValueError(f"no_contact_confidence {self.no_contact_confidence} must be below "
                             f"min_contact_confidence {self.min_contact_confidence}")


class ServoStep(NamedTuple):
    """One servo update: the increments, the pivot used and the accumulated adjustment."""

    dz_m: float
    dtheta_rad: float
    pivot_x_m: float
    ref_T_adj: np.ndarray
    limited: bool


def adjustment(dz_m: float, dtheta_rad: float, pivot_x_m: float) -> np.ndarray:
    """adj_T_vs = H_dz · H_t · H_dtheta · H_t^-1: a shift ``dz_m`` along probe z, then a rotation of
    ``dtheta_rad`` about the probe's y axis through the point (``pivot_x_m``, 0, 0). Shape (4, 4)."""
    H_dz = se3.make(translation=(0.0, 0.0, dz_m))
    H_t = se3.make(translation=(pivot_x_m, 0.0, 0.0))
    c, s = np.cos(dtheta_rad), np.sin(dtheta_rad)
    H_dtheta = se3.make(rotation=np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]))
    return H_dz @ H_t @ H_dtheta @ se3.inv(H_t)


def planar_parameters(ref_T_adj: np.ndarray) -> tuple[float, float, float]:
    """(x, z, theta) of an adjustment in the probe's x-z plane (rotation about y by theta)."""
    return float(ref_T_adj[0, 3]), float(ref_T_adj[2, 3]), float(np.arctan2(ref_T_adj[0, 2], ref_T_adj[0, 0]))


def limit_deviation(ref_T_adj: np.ndarray, max_translation_m: float, max_rotation_rad: float
                    ) -> tuple[np.ndarray, bool]:
    """Clamp an in-plane adjustment to |theta| <= max_rotation_rad and |translation| <= max_translation_m.

    Returns the (possibly) clamped adjustment and whether it was clamped.
    """
    x, z, theta = planar_parameters(ref_T_adj)
    t = np.array([x, z])
    norm = float(np.hypot(x, z))
    limited = False
    if abs(theta) > max_rotation_rad:
        theta = float(np.clip(theta, -max_rotation_rad, max_rotation_rad))
        limited = True
    if norm > max_translation_m:
        t = t * (max_translation_m / norm)
        limited = True
    if not limited:
        return ref_T_adj, False
    c, s = np.cos(theta), np.sin(theta)
    return se3.make(np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]), (t[0], 0.0, t[1])), True


def _clip(x: float, lo: float, hi: float) -> float:
    """np.clip of one float (its choices: NaN kept, max(x, lo) is lo unless x > lo, then min likewise, so
    -0.0 clipped at 0.0 gives 0.0) without its array round trip (5 us)."""
    if x != x:
        return x
    x = x if x > lo else lo
    return x if x < hi else hi


class VisualServo:
    """The servo state: the accumulated adjustment ref_T_adj and the filtered error rates.

    Parameters
    ----------
    params : gains, set point and bounds.
    probe : the probe (its aperture sets the pivot H_t).
    """

    def __init__(self, params: ServoParams, probe: ProbeParams):
        self.params = params
        self.half_width_m = probe.aperture_m / 2
        self.reset()

    def reset(self, ref_T_adj: np.ndarray | None = None) -> None:
        """Start again from ``ref_T_adj`` (default identity) with no error history."""
        self.ref_T_adj = np.eye(4) if ref_T_adj is None else np.asarray(ref_T_adj, float).copy()
        self._previous: tuple[float, float] | None = None   # (e_c, e_theta) of the last frame
        self._rate = (0.0, 0.0)                              # their filtered rates

    def step(self, features: ServoFeatures, dt_s: float, feedforward_rate: tuple[float, float] = (0.0, 0.0),
             tracking_lag: tuple[float, float] = (0.0, 0.0)) -> ServoStep:
        """Update from one frame's features, ``dt_s`` after the previous frame.

        ``feedforward_rate`` is (dz/dt m/s, dtheta/dt rad/s) of the planned surface under the reference;
        only the ``pd_ff`` controller uses it. ``tracking_lag`` is how far the measured probe trails the
        last commanded pose along its z axis (m) and about its y axis (rad), commanded minus measured:
        while it exceeds ``windup_limit_m`` / ``windup_limit_rad``, increments that would widen it are
        dropped (anti-windup: the robot, held back by contact or the SAIP energy limit, is not following,
        and pushing the reference further would only store a larger press for later).
        """
        p = self.params
        e_c, e_theta = float(features.e_c), float(features.e_theta_rad)
        if self._previous is not None and dt_s > 0:
            alpha = dt_s / (p.derivative_filter_s + dt_s)
            (e_c_previous, e_theta_previous), (de_c, de_theta) = self._previous, self._rate
            self._rate = (de_c + alpha * ((e_c - e_c_previous) / dt_s - de_c),
                          de_theta + alpha * ((e_theta - e_theta_previous) / dt_s - de_theta))
        self._previous = (e_c, e_theta)
        de_c, de_theta = self._rate
        kd_theta = p.kd_theta
        rate_z = p.kp_z * (e_c + p.k3_z * e_c**3) + p.kd_z * de_c
        rate_theta = p.kp_theta * (e_theta + p.k3_theta * e_theta**3)
        if p.controller == "pd_ff":
            # Without contact the barycentre carries no orientation information: hold the angle.
            trust = _clip((features.c_mean - p.no_contact_confidence)
                          / (p.min_contact_confidence - p.no_contact_confidence), 0.0, 1.0)
            rate_theta *= trust
            kd_theta *= trust
            rate_z += feedforward_rate[0]
            rate_theta += feedforward_rate[1]
        rate_theta += kd_theta * de_theta
        rate_z = _clip(rate_z, -p.max_rate_z_m_s, p.max_rate_z_m_s)
        rate_theta = _clip(rate_theta, -p.max_rate_theta_rad_s, p.max_rate_theta_rad_s)
        dz, dtheta = rate_z * dt_s, rate_theta * dt_s
        lag_z, lag_theta = tracking_lag
        if abs(lag_z) > p.windup_limit_m and dz * lag_z > 0:
            dz = 0.0
        if abs(lag_theta) > p.windup_limit_rad and dtheta * lag_theta > 0:
            dtheta = 0.0
        pivot = self.half_width_m if e_theta >= 0 else -self.half_width_m
        candidate = self.ref_T_adj @ adjustment(dz, dtheta, pivot)
        self.ref_T_adj, limited = limit_deviation(candidate, p.max_translation_m, p.max_rotation_rad)
        return ServoStep(dz_m=dz, dtheta_rad=dtheta, pivot_x_m=pivot, ref_T_adj=self.ref_T_adj.copy(),
                         limited=limited)
