"""The safety-aware, intrinsically passive (SAIP) impedance controller (Raiola et al., RA-L 2018; the
paper's section II.E, eqs. 4-14).

Per control period the controller takes the measured joint positions and the desired probe pose and
returns joint torques. It owns no simulation state, so the same object would drive the real robot
through FRI:

1. Joint velocity from the difference of consecutive measured positions (FRI measures positions only).
2. Impedance (eq. 5): a geometric spatial spring between the probe frame and the desired pose
   (:mod:`acquisition.spatial_spring`) mapped by the probe Jacobian, joint damping ``-B dq``, and
   compensation of Coriolis/centrifugal torques (and gravity, if ``compensate_gravity``; on the real
   robot the KUKA controller does that). Friction is not modelled (F^ = 0). A joint-limit spring acts
   only within ``joint_limit_margin_rad`` of a position limit (its torque also goes through the tanks).
   Beyond the paper's eq. 5 (which has no null-space term, so the 7-joint arm drifts freely in its
   redundant direction while the probe holds its pose): an optional null-space posture spring towards a
   reference posture ``q_ref`` (minimum-norm IK of the reference, :mod:`acquisition.posture`),
   ``tau_ns = (I - J^T J^{+T}) K_ns (q_ref - q) = K_ns e_n`` with ``e_n = (I - J^+ J)(q_ref - q)`` the
   error's null-space part (K_ns a scalar; the projector is symmetric), as KUKA's own Cartesian impedance
   mode has a null-space stiffness. Its energy ``V_ns = K_ns |e_n|^2 / 2`` is added to V (so the energy
   limit scales it with the spatial spring) and its torque goes through the power limit and the tanks
   like the spring's.
3. Energy limit (eqs. 6-8): ``E_tot = T + V``; above ``max_energy_j`` the spring stiffness is scaled by
   ``lambda = (Emax - T) / V`` clamped to [0, 1].
4. Power limit (eqs. 9-11): the motion power ``P_m = (J^T W - B dq)^T dq``; above ``max_power_w`` the
   damping is scaled by ``beta = (dq^T J^T W - Pmax) / (dq^T B dq)`` so that ``P_m = Pmax``.
5. Passivity (eqs. 12-14): one energy tank per joint, ``H_n = s_n^2 / 2``. The torque ``tau_c,n``
   (everything above except gravity compensation) reaches joint n through the transmission
   ``u_n = -tau_c,n / s_n`` (``tau_o,n = -u_n s_n = tau_c,n``) while ``H_n > epsilon``, and through
   ``u_n = -tau_c,n s_n / gamma^2`` with ``gamma = sqrt(2 epsilon)`` below it, i.e.
   ``tau_o,n = tau_c,n H_n / epsilon``: a small control action remains. The tank is charged or drained by
   exactly the energy its torque exchanged with the joint, ``-tau_o,n (q_n(k) - q_n(k-1))`` (the work of a
   torque held for one period), capped at ``tank_max_energy_j``. Because that exchange is only known after
   the period, each torque is also bounded by ``H_n / (v_n * period)`` with ``v_n`` the joint's velocity
   limit (or twice its current speed, if faster): one period cannot drain more than the tank holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np
import pinocchio as pin

from acquisition.robot_model import RobotModel
from acquisition.spatial_spring import SpatialSpring, co_stiffness, spring_between
from pipeline.params import param


@numba.njit(cache=True)
def _saip_law(J, W, V, T, dq, coriolis, gravity, M, q, damping, limit_lo, limit_hi, limit_k, tank, eps,
              dq_max, dt, tau_max, energy_limit, max_energy, power_limit, max_power, tanks, compensate_gravity,
              tau_ns):
    """Steps 2-5 of the module docstring for one period: torques (7,), their tank-routed part (7,),
    lambda, beta and the motion power P_m. J is the probe body Jacobian (6, 7), W the unscaled spring
    wrench (6,), tau_ns the unscaled null-space posture torque (7,) and V their energy, T the kinetic
    energy; of M only the diagonal is read."""
    n = dq.shape[0]
    lam = 1.0
    if energy_limit and T + V > max_energy and V > 0.0:                       # eq. 7
        lam = min(max((max_energy - T) / V, 0.0), 1.0)
    tau_spring = lam * tau_ns
    for j in range(n):
        for i in range(6):
            tau_spring[j] += J[i, j] * lam * W[i]
    damping_power = 0.0
    spring_power = 0.0
    for j in range(n):
        damping_power += damping[j] * dq[j] * dq[j]
        spring_power += tau_spring[j] * dq[j]
    beta = 1.0
    if power_limit and spring_power - damping_power > max_power and damping_power > 0.0:   # eq. 10
        beta = (spring_power - max_power) / damping_power
    tau = np.empty(n)
    tau_tank = np.empty(n)
    for j in range(n):
        excess = min(q[j] - limit_lo[j], 0.0) + max(q[j] - limit_hi[j], 0.0)
        tau_c = tau_spring[j] - beta * damping[j] * dq[j] + coriolis[j] - M[j, j] * limit_k * excess
        if tanks:                                                               # eqs. 13-14
            H = max(tank[j], 0.0)
            tau_o = tau_c if H > eps else tau_c * H / eps
            bound = H / (max(dq_max[j], 2.0 * abs(dq[j])) * dt)
            tau_o = min(max(tau_o, -bound), bound)
        else:
            tau_o = tau_c
        g = gravity[j] if compensate_gravity else 0.0
        tau[j] = min(max(tau_o + g, -tau_max[j]), tau_max[j])
        tau_tank[j] = tau[j] - g
    return tau, tau_tank, lam, beta, spring_power - beta * damping_power


@numba.njit(cache=True)
def _measured_velocity(q, q_prev, base_T_desired, dt):
    """(q - q_prev) / dt (7,) rad/s, and whether q and the desired pose are finite."""
    finite = np.isfinite(q).all() and np.isfinite(base_T_desired).all()
    return (q - q_prev) / dt, finite


@numba.njit(cache=True)
def _saip_step(q, dq, books, base_T_desired, base_T_probe, Go, Gt, Gc, nullspace, V_ns, tau_ns, J, M_upper, nle, Ag,
               joint, constants, energy_limit, power_limit, tanks, compensate_gravity):
    """One controller period from pinocchio's outputs (steps 1-5 of the module docstring), the spatial spring
    evaluated here (:meth:`acquisition.spatial_spring.SpatialSpring.between` of the desired and the probe pose
    (4, 4), co-stiffnesses Go, Gt, Gc (3, 3)).

    ``books`` (5, 7) holds q_prev, the torque held during the last period through the tanks, the tank
    energies, their cumulative outflow and inflow: the held torque's exchange is booked against the tanks,
    q_prev set to q, and the new tank-routed torque stored, all in place. From pinocchio: the upper triangle
    of M ``M_upper`` (7, 7), the nonlinear effects ``nle`` = C dq + g (7,) and the centroidal map ``Ag``
    (6, 7), with which g(q) = -Ag_linear^T g0, C dq = nle - g and T = 1/2 dq^T M dq are formed as
    :meth:`acquisition.robot_model.RobotModel.dynamics` forms them (the same operations, so the same bits);
    J the probe body Jacobian (6, 7); with ``nullspace`` the null-space spring's energy V_ns is added to the
    spatial spring's and its torque tau_ns (7,) acts. ``joint`` (5, 7) holds damping, the limit springs'
    lower and upper start, dq_max and tau_max; ``constants`` the period, epsilon, the limit stiffness per
    inertia, Emax, Pmax, the tank cap and the gravity field (3). Returns tau, T, lambda, beta, P_m, P_c, the
    springs' energy V (unscaled) and the scaled spatial-spring wrench lambda W (6,) in the probe frame."""
    V, W = spring_between(base_T_desired, base_T_probe, Go, Gt, Gc)
    if nullspace:
        V += V_ns
    n = q.shape[0]
    q_prev, tau_tank, tank, delivered, received = books[0], books[1], books[2], books[3], books[4]
    dt, eps, limit_k, max_energy, max_power, tank_max = (constants[0], constants[1], constants[2], constants[3],
                                                          constants[4], constants[5])
    gravity = np.empty(n)
    for j in range(n):
        gravity[j] = -(Ag[0, j] * constants[6] + Ag[1, j] * constants[7] + Ag[2, j] * constants[8])
    coriolis = nle - gravity
    kinetic = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += M_upper[min(i, j), max(i, j)] * dq[j]
        kinetic += dq[i] * row
    T = 0.5 * kinetic
    for j in range(n):
        exchanged = tau_tank[j] * (q[j] - q_prev[j])
        delivered[j] += max(exchanged, 0.0)
        received[j] += max(-exchanged, 0.0)
        tank[j] = min(tank[j] - exchanged, tank_max)
        q_prev[j] = q[j]
    tau, tau_tank_new, lam, beta, motion_power = _saip_law(
        J, W, V, T, dq, coriolis, gravity, M_upper, q, joint[0], joint[1], joint[2], limit_k, tank, eps, joint[3],
        dt, joint[4], energy_limit, max_energy, power_limit, max_power, tanks, compensate_gravity, tau_ns)
    tau_tank[:] = tau_tank_new
    gravity_power = 0.0
    for j in range(n):
        gravity_power += gravity[j] * dq[j]
    return tau, T, lam, beta, motion_power, motion_power + gravity_power, V, lam * W


@dataclass(frozen=True)
class SaipParams:
    """SAIP gains and limits. The reasoning behind the defaults:

    - Stiffness 1000 N/m, 50 N m/rad: a 10 N scanning force needs the reference 10 mm inside the skin,
      well resolved by the servo loop; slow (10 mm/s) free-space tracking stays below 1 mm / 0.5 deg.
    - Energy budget (the safety argument; the paper gives no value): with the energy limit active the
      spring force is at most sqrt(2 Kt Emax); a permissible transient contact force of 20 N on the breast
      gives Emax = 20^2 / (2 * 1000) = 0.2 J, the spring energy of a 20 N press (a scan needs 5-10 N, i.e.
      0.0125-0.05 J). Released into the tissue instead, Emax bounds the worst press by the tissue's own
      stiffness: the flat-punch stiffness of the 38 x 10 mm face on the 20 kPa phantom is 0.55 N/mm, so
      0.2 J is at most 15 N at 27 mm.
    - The budget also has to carry the kinetic energy of following the reference. About its face the
      probe's arm has up to ~1.5 kg m^2 of inertia in the scan postures (the face is 0.2 m from the
      flange), so a reference turning at w costs T ~ 0.75 w^2 J: at the paper phantom's planned turn rates
      at 10 mm/s (up to 0.95 rad/s) T alone exceeds Emax, lambda collapses, and the energy-limited spring
      (its force ~ 2 (Emax - T) / error falls as the error grows) lets the robot fall 30 mm / 26 deg behind.
      The trajectory therefore turns at most ``max_rotation_rate_rad_s`` = 0.25 rad/s
      (:func:`acquisition.trajectory.scan_timing`): T <= 0.047 J, under a quarter of Emax, and the rest
      holds a lag of 4.5 deg (Ko) or 17 mm (Kt) at full stiffness.
    - Power: 1 W is 10 N at 0.1 m/s, ten times a 10 N press sliding at 10 mm/s.
    - Damping B: light (the joint damping also drags slow motions: tracking lag ~ B dq / K), enough to
      settle a step within about a second, and B dt / I << 1 for the distal joints at the 5 ms period.
    - Tanks: 1 J each (four times Emax), topped at 2 J; epsilon 0.02 J, below which the torque of that
      joint is scaled down smoothly. A tank per joint books only its own joint's exchange, so a long scan
      moves energy between them: the spring's torques J^T W do work on the joints moving with them and
      take it from those moving against them, while the total changes only by what the tissue and the
      damping take. On the breast default job with triangle normals (4 radial diameters, 140 s) that
      moves 1.4 J out of A4's tank (into A1's and A2's; all seven together lose 0.29 J): from 1 J it ran
      dry at 72 s and stayed below epsilon for 7.7 s, A4's torque scaled down, the fourth pass 1.1 s longer. That job
      (data/configs/default.toml) starts them at 2 J, topped at 4 J (lowest then 0.59 J, highest 3.0 J;
      1.31 J lowest with its current smoothed normals and joint-space transits).
    """

    control_period_s: float = param(0.005, lo=0.001, hi=0.01, doc="FRI period, s (paper: 200 Hz)")
    translational_stiffness_n_per_m: tuple[float, float, float] = param(
        (1000.0, 1000.0, 1000.0), lo=0.0, hi=5000.0, doc="Kt along probe x, y, z, N/m")
    rotational_stiffness_nm_per_rad: tuple[float, float, float] = param(
        (50.0, 50.0, 50.0), lo=0.0, hi=300.0, doc="Ko about probe x, y, z, N m/rad")
    coupling_stiffness_n: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), lo=-100.0, hi=100.0, doc="Kc (diagonal) coupling co-stiffness, N")
    joint_damping_nms_per_rad: tuple[float, ...] = param(
        (4.0, 4.0, 3.0, 3.0, 2.0, 1.2, 0.8), lo=0.0, hi=100.0, doc="B per joint A1..A7, N m s/rad")
    energy_limit: bool = param(True, doc="scale the stiffness so that T + V <= Emax (eq. 7)")
    max_energy_j: float = param(0.2, lo=0.001, hi=50.0, doc="Emax, J")
    power_limit: bool = param(True, doc="scale the damping so that the motion power <= Pmax (eq. 10)")
    max_power_w: float = param(1.0, lo=0.001, hi=100.0, doc="Pmax, W")
    tanks: bool = param(True, doc="route the torque through per-joint energy tanks (eqs. 12-14)")
    tank_initial_energy_j: float = param(1.0, lo=0.0, hi=100.0, doc="initial energy of each tank, J")
    tank_max_energy_j: float = param(2.0, lo=0.001, hi=100.0, doc="tank energy cap, J")
    tank_threshold_j: float = param(0.02, lo=1e-6, hi=10.0, doc="epsilon: nearly empty tank, J")
    compensate_gravity: bool = param(True, doc="add g(q) (simulation); false on a KUKA in FRI torque mode")
    joint_limit_margin_rad: float = param(0.17, lo=0.0, hi=0.5,
                                          doc="distance from a position limit where the limit spring starts, rad")
    joint_limit_frequency_hz: float = param(8.0, lo=0.0, hi=20.0,
                                            doc="limit spring stiffness as M_nn (2 pi f)^2, Hz")
    nullspace_stiffness_nm_per_rad: float = param(
        0.0, lo=0.0, hi=50.0, doc="K_ns of the null-space posture spring towards the reference's IK posture, "
                                  "N m/rad (0: off, the paper's eq. 5)")

    def validate(self) -> None:
        if len(self.joint_damping_nms_per_rad) != 7:
            raise ValueError(f"joint_damping_nms_per_rad needs 7 values (A1..A7), got "
                             f"{len(self.joint_damping_nms_per_rad)}")
        if self.tank_initial_energy_j > self.tank_max_energy_j:
            raise ValueError(f"tank_initial_energy_j = {self.tank_initial_energy_j} exceeds "
                             f"tank_max_energy_j = {self.tank_max_energy_j}; raise the cap or lower the start")

    def spring(self) -> SpatialSpring:
        """The spatial spring of these gains."""
        return SpatialSpring.diagonal(self.rotational_stiffness_nm_per_rad, self.translational_stiffness_n_per_m,
                                      self.coupling_stiffness_n)


class SaipState(NamedTuple):
    """What the controller computed in one period (logged at control rate).

    kinetic_energy_j T, spring_energy_j lambda V, total_energy_j E_tot = T + lambda V,
    motion_power_w P_m, controller_power_w P_c = P_m + g^T dq (eq. 9), energy_scale lambda, damping_scale
    beta, tank_energy_j (7,), torque_nm commanded (7,), velocity (7,) estimated dq,
    base_T_probe (4, 4) and the spring wrench (6,) in the probe frame.
    """

    time_s: float
    kinetic_energy_j: float
    spring_energy_j: float
    total_energy_j: float
    motion_power_w: float
    controller_power_w: float
    energy_scale: float
    damping_scale: float
    tank_energy_j: np.ndarray
    torque_nm: np.ndarray
    velocity: np.ndarray
    base_T_probe: np.ndarray
    spring_wrench: np.ndarray


class SaipController:
    """SAIP torque controller for the LBR Med 7 (see the module docstring).

    Call :meth:`reset` with the first measured configuration, then :meth:`step` once per period.
    """

    def __init__(self, model: RobotModel, params: SaipParams = SaipParams()):
        self.model = model
        self.params = params
        self.spring = params.spring()
        self._co_stiffness = tuple(co_stiffness(K) for K in (self.spring.rotational, self.spring.translational,
                                                            self.spring.coupling))   # Go, Gt, Gc of the step kernel
        self.damping = np.asarray(params.joint_damping_nms_per_rad, float)
        # joint-limit springs of stiffness M_nn (2 pi f)^2: every joint's limit mode has the frequency f,
        # well below the control rate, whatever the joint's inertia
        limit_stiffness_per_inertia = (2 * np.pi * params.joint_limit_frequency_hz) ** 2
        self._joint = np.stack([self.damping, model.q_min + params.joint_limit_margin_rad,
                                model.q_max - params.joint_limit_margin_rad, model.dq_max, model.tau_max])
        self._constants = np.concatenate([[params.control_period_s, params.tank_threshold_j,
                                           limit_stiffness_per_inertia, params.max_energy_j, params.max_power_w,
                                           params.tank_max_energy_j], model.model.gravity.linear])
        self._switches = (params.energy_limit, params.power_limit, params.tanks, params.compensate_gravity)
        self._zero = np.zeros(7)
        # looked up once: the frame placements, and M and Ag as views of the data (crba rewrites them in place)
        self._pinocchio = (model.model, model.data, model.probe_frame, model.data.oMf, model.data.M, model.data.Ag)
        self.state: SaipState | None = None
        # q_prev, the torque held through the tanks, the tank energies, their cumulative outflow to the joints
        # and inflow (before the cap), J: the step's kernel books them in place
        self._books = np.zeros((5, 7))
        self._q_prev, self._tau_tank, self.tank_energy, self.energy_delivered, self.energy_received = self._books
        self.tank_energy[:] = params.tank_initial_energy_j
        self._started = False

    def reset(self, q: np.ndarray) -> None:
        """Start from rest at measured configuration q (7,), tanks at their initial energy."""
        self._books[:] = 0.0
        self._q_prev[:] = self.model.check_configuration(q)
        self.tank_energy[:] = self.params.tank_initial_energy_j
        self._started = True

    def step(self, q: np.ndarray, base_T_desired: np.ndarray, time_s: float = 0.0,
             q_posture: np.ndarray | None = None) -> np.ndarray:
        """Joint torques (7,) N m to hold for the next period, from measured q (7,) rad and the desired
        probe pose (4, 4); ``q_posture`` (7,) rad the null-space spring's reference posture (None: no
        null-space spring). The dynamics are pinocchio's passes of :meth:`RobotModel.dynamics`, called here
        and handed to one compiled kernel with the springs (a third of the step's time went to building
        the intermediate objects)."""
        if not self._started:
            raise RuntimeError("SaipController.step before reset(q): call reset with the first measurement")
        p = self.params
        q = np.asarray(q, float)
        base_T_desired = np.asarray(base_T_desired, float)
        dq, finite = _measured_velocity(q, self._q_prev, base_T_desired, p.control_period_s)
        if not finite:
            raise ValueError("SaipController.step: the measured q or the desired pose contains NaN or inf; "
                             "check the measurement and the reference trajectory")
        m, d, frame, placements, M_upper, Ag = self._pinocchio
        pin.crba(m, d, q, pin.Convention.WORLD)      # M (upper triangle), joint Jacobians, Ag
        nle = pin.rnea(m, d, q, dq, self._zero)      # C(q, dq) dq + g(q)
        pin.updateFramePlacement(m, d, frame)
        base_T_probe = placements[frame].homogeneous
        J = pin.getFrameJacobian(m, d, frame, pin.LOCAL)
        nullspace = q_posture is not None and p.nullspace_stiffness_nm_per_rad > 0.0
        tau_ns, V_ns = self._zero, 0.0
        if nullspace:
            e = np.asarray(q_posture, float) - q
            e_n = e - np.linalg.pinv(J) @ (J @ e)
            tau_ns = p.nullspace_stiffness_nm_per_rad * e_n
            V_ns = 0.5 * p.nullspace_stiffness_nm_per_rad * float(e_n @ e_n)
        tau, T, lam, beta, motion_power, controller_power, V, wrench = _saip_step(
            q, dq, self._books, base_T_desired, base_T_probe, *self._co_stiffness, nullspace, V_ns, tau_ns, J,
            M_upper, nle, Ag, self._joint, self._constants, *self._switches)
        self.state = SaipState(time_s, T, lam * V, T + lam * V, motion_power, controller_power, lam, beta,
                               self.tank_energy.copy(), tau, dq, base_T_probe, wrench)
        return tau
