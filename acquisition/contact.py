"""Compliant contact between the probe face and the tissue surface, and the flange force/torque sensor.

Sample points on the probe face (one row across the elevation under each scan line, from
:meth:`acquisition.probe.ProbeParams.face_points_m`) are tested against the tissue skin mesh. Each point's
penetration ``delta_i`` is its depth below the surface, from the nearest surface point and its outward
normal (open3d ``RaycastingScene.compute_closest_points``, Embree). The nearest points are re-queried when
a face point has moved more than ``requery_distance_m`` along the surface since the last query; in
between, the penetration is measured against the tangent plane at the cached nearest point, and counts
only for a point lying along that point's normal (within 45 deg, plus the drift since the query; not off
to the side of an edge or corner) (exact on flat
facets and for motion along the normal; after a slide d on a surface of curvature radius r the error is
~ d^2 / (2 r) on a smooth surface and ~ d e / r on facets of size e: 0.04-0.1 mm at the default 2 mm on a
50-80 mm radius).

Far from the skin no query is made and the wrench is exactly zero: while every face point is provably
outside the tissue, either outside the skin's bounding box or closer to where it was last queried than
its distance to the skin then (for a point that query found above its nearest triangle's plane, hence
outside), no point can touch the skin. During the approach and the retract the probe therefore queries
only when it comes near (a query costs 1-6 ms there, the tangent-plane evaluation a few microseconds).

Force (per point, on the probe):

- normal: flat-punch indentation (Sneddon): a rigid flat punch of contact radius ``a`` pressed ``delta``
  into an elastic half-space of modulus E and Poisson ratio nu carries ``F = 2 a E/(1 - nu^2) delta``. The
  contact area is the face area times the (smoothly counted) fraction of points in contact, ``a`` the
  radius of the circle of that area, and the punch stiffness is shared evenly by the contacting points.
- Hunt-Crossley damping: ``f_i = k_i delta_i (1 + 3/2 alpha d(delta_i)/dt)``, never pulling.
- Coulomb friction (gel-lubricated skin), regularised below ``friction_velocity_m_per_s``.

The wrench acts on the probe body in MuJoCo: :class:`ContactStepper` runs a control period's physics
steps in one compiled loop, each evaluating the contact and applying its wrench before ``mj_step``, and
the wrench's joint-space image after the last (the loop lives here, next to the contact evaluation it
compiles in, because numba's cache does not notice changes to a jitted function in another file).
:func:`flange_wrench` reports the wrench as the force/torque sensor at the flange would.
:func:`scanline_indentation` reduces the per-point penetration to one indentation per scan line for the
ultrasound simulator.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import mujoco
import numba
import numpy as np
import open3d as o3d
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from acquisition.probe import ProbeParams
from pipeline.params import param


class ContactMeshError(ValueError):
    """The tissue surface cannot be used for contact (wrong shape or inward-facing triangles)."""


@dataclass(frozen=True)
class ContactParams:
    """Tissue elasticity and contact model. Defaults: a PVC-plastisol phantom / soft breast tissue."""

    elastic_modulus_pa: float = param(20e3, lo=100.0, hi=1e7,
                                      doc="Young's modulus of the tissue, Pa (breast fat 5-30 kPa, PVCP 10-60 kPa)")
    poisson_ratio: float = param(0.45, lo=0.0, hi=0.499, doc="Poisson ratio (soft tissue ~0.45-0.49)")
    hunt_crossley_alpha_s_per_m: float = param(0.5, lo=0.0, hi=10.0,
                                               doc="Hunt-Crossley damping alpha, s/m")
    friction_coefficient: float = param(0.1, lo=0.0, hi=2.0, doc="Coulomb friction on gel-covered skin")
    friction_velocity_m_per_s: float = param(1e-3, lo=1e-6, hi=0.1,
                                             doc="sliding speed below which friction is ramped to zero, m/s")
    elevation_points: int = param(3, lo=1, hi=16, doc="face sample points across the elevation per scan line")
    requery_distance_m: float = param(2e-3, lo=0.0, hi=0.01,
                                      doc="motion along the surface that triggers a new nearest-point query, "
                                          "m (0: query at every evaluation near the skin)")
    contact_ramp_m: float = param(2e-4, lo=1e-6, hi=0.005,
                                  doc="penetration over which a point counts fully into the contact area, m")

    @property
    def effective_modulus_pa(self) -> float:
        """E* = E / (1 - nu^2), Pa."""
        return self.elastic_modulus_pa / (1.0 - self.poisson_ratio ** 2)


@dataclass(frozen=True)
class ContactState:
    """Contact at one instant.

    penetration_m : (columns, elevation_points) depth of each face point below the skin, m (0 outside).
    force_phantom_n : (3,) total force on the probe, phantom frame, N.
    torque_phantom_nm : (3,) total moment on the probe about the probe origin, phantom frame, N m.
    """

    penetration_m: np.ndarray
    force_phantom_n: np.ndarray
    torque_phantom_nm: np.ndarray

    @property
    def normal_force_n(self) -> float:
        """Magnitude of the total contact force, N (np.linalg.norm's operations: sqrt of f.dot(f))."""
        return math.sqrt(self.force_phantom_n.dot(self.force_phantom_n))


def flat_punch_force(indentation_m: float, contact_area_m2: float, params: ContactParams) -> float:
    """Sneddon's flat-punch force (N) for a uniform indentation of a face of the given area (quasi-static)."""
    radius = np.sqrt(contact_area_m2 / np.pi)
    return 2.0 * radius * params.effective_modulus_pa * indentation_m


def scanline_indentation(state: ContactState) -> np.ndarray:
    """Indentation of the tissue under each scan line (m), the mean over the elevation points, (columns,)
    (np.mean's sum and division without its dispatch)."""
    return state.penetration_m.sum(axis=1) / state.penetration_m.shape[1]


def flange_wrench(base_T_flange: np.ndarray, base_T_phantom: np.ndarray, base_T_probe: np.ndarray,
                  state: ContactState) -> np.ndarray:
    """The force/torque sensor at the flange: the contact load on the probe as (f, m) in flange
    coordinates, moment about the flange origin (N, N m), shape (6,)."""
    R = base_T_phantom[:3, :3]
    force = R @ state.force_phantom_n
    # (probe origin - flange origin) x force, written out: np.cross's general path costs 15 us per call
    (x, y, z), (fx, fy, fz) = (base_T_probe[:3, 3] - base_T_flange[:3, 3]).tolist(), force.tolist()
    torque = R @ state.torque_phantom_nm + np.array([y * fz - z * fy, z * fx - x * fz, x * fy - y * fx])
    Rf = base_T_flange[:3, :3].T
    return np.concatenate([Rf @ force, Rf @ torque])


# A face point counts as clear of the skin only by more than this (m): float32 rounding of the queries.
_CLEARANCE_MARGIN_M = 1e-6


class ContactBuffers(NamedTuple):
    """What the contact evaluation reads and writes, N face points (see :func:`contact_wrench`).

    face_points : (N, 3) in the probe frame, m. nearest, normal : (N, 3) the cached nearest surface points
    and their triangles' outward normals, phantom frame; queried_at : (N, 3) where the face points were
    when queried; clearance : (N,) a point's distance to the skin then if the query found it outside, else
    -1, m; box : (2, 3) the skin's bounding box (min, max), m; coefficients : (7,) requery distance, point
    area, E*, Hunt-Crossley alpha, friction coefficient and velocity, contact ramp. Written: points (N, 3)
    the face points in the phantom frame, depth (N,) their penetration, m; wrench (6,) force, moment about
    the probe origin, base coordinates; tissue_rotation (3, 3) base_R_phantom of that evaluation.
    """

    face_points: np.ndarray
    nearest: np.ndarray
    normal: np.ndarray
    queried_at: np.ndarray
    clearance: np.ndarray
    box: np.ndarray
    coefficients: np.ndarray
    points: np.ndarray
    depth: np.ndarray
    wrench: np.ndarray
    tissue_rotation: np.ndarray


@numba.njit(cache=True, fastmath=True)
def contact_wrench(buffers, R_probe, p_probe, w_base, v_base, R_phantom, p_phantom):
    """One contact evaluation in a single pass over the face points (it runs every physics step).

    The probe pose (R_probe, p_probe) and velocity (w, v of its origin) are in the base frame, the tissue
    pose (R_phantom, p_phantom) too; ``buffers`` a :class:`ContactBuffers`. Fills the face points in the
    phantom frame, their penetration and the wrench. If every face point is clear of the skin (outside the
    skin's bounding box, or nearer to where it was queried than its clearance), depth and wrench are zero.
    Otherwise returns False if a face point has moved more than the requery distance along the surface
    from where its nearest surface point was queried (the caller then queries again and repeats). Every
    point force is proportional to the shared punch stiffness k, which is known only after the pass, so
    the sums are taken for k = 1 and scaled.
    """
    points, nearest, normal, queried_at = buffers.face_points, buffers.nearest, buffers.normal, buffers.queried_at
    clearance, box, coefficients = buffers.clearance, buffers.box, buffers.coefficients
    x, depth, wrench = buffers.points, buffers.depth, buffers.wrench
    requery, point_area, e_star, alpha, mu, v_slip, ramp = (coefficients[0], coefficients[1], coefficients[2],
                                                            coefficients[3], coefficients[4], coefficients[5],
                                                            coefficients[6])
    buffers.tissue_rotation[:, :] = R_phantom
    R = np.zeros((3, 3))                          # phantom_R_probe = R_phantom^T R_probe
    t = np.zeros(3)                               # the probe origin, the velocities: in the phantom frame
    v = np.zeros(3)
    w = np.zeros(3)
    for a in range(3):
        for b in range(3):
            t[a] += R_phantom[b, a] * (p_probe[b] - p_phantom[b])
            v[a] += R_phantom[b, a] * v_base[b]
            w[a] += R_phantom[b, a] * w_base[b]
            for c in range(3):
                R[a, b] += R_phantom[c, a] * R_probe[c, b]
    clear = True
    for i in range(points.shape[0]):
        for a in range(3):
            x[i, a] = R[a, 0] * points[i, 0] + R[a, 1] * points[i, 1] + R[a, 2] * points[i, 2] + t[a]
        if clear:
            outside_box = 0.0
            for a in range(3):
                outside_box = max(outside_box, box[0, a] - x[i, a], x[i, a] - box[1, a])
            if outside_box <= _CLEARANCE_MARGIN_M:
                sx, sy, sz = x[i, 0] - queried_at[i, 0], x[i, 1] - queried_at[i, 1], x[i, 2] - queried_at[i, 2]
                clear = np.sqrt(sx * sx + sy * sy + sz * sz) < clearance[i] - _CLEARANCE_MARGIN_M
    if clear:
        depth[:] = 0.0
        wrench[:] = 0.0
        return True
    moved = 0.0
    count = 0.0
    f0 = f1 = f2 = m0 = m1 = m2 = 0.0
    for i in range(points.shape[0]):
        nx, ny, nz = normal[i, 0], normal[i, 1], normal[i, 2]
        # motion along the surface since the query (motion along the normal keeps the tangent plane exact)
        sx, sy, sz = x[i, 0] - queried_at[i, 0], x[i, 1] - queried_at[i, 1], x[i, 2] - queried_at[i, 2]
        sn = sx * nx + sy * ny + sz * nz
        moved = max(moved, (sx - sn * nx) ** 2 + (sy - sn * ny) ** 2 + (sz - sn * nz) ** 2)
        ox, oy, oz = x[i, 0] - nearest[i, 0], x[i, 1] - nearest[i, 1], x[i, 2] - nearest[i, 2]
        d = -(ox * nx + oy * ny + oz * nz)
        # Below the tangent plane only counts as inside when the point lies (nearly) along the normal of its
        # nearest surface point: a point outside whose nearest point is on an edge or a corner can lie below
        # that triangle's plane far off to the side. Allowed: an offset within 45 deg of the normal (a point
        # inside whose nearest point is on an edge is off it by the small angle between the facets), plus
        # twice what it can have grown by since the query (``requery``).
        lateral = ox * ox + oy * oy + oz * oz - d * d
        if d <= 0.0 or lateral > 4.0 * requery * requery + d * d:
            depth[i] = 0.0
            continue
        depth[i] = d
        count += min(d / ramp, 1.0)
        rx, ry, rz = x[i, 0] - t[0], x[i, 1] - t[1], x[i, 2] - t[2]
        ux = v[0] + w[1] * rz - w[2] * ry          # velocity of the face point relative to the tissue
        uy = v[1] + w[2] * rx - w[0] * rz
        uz = v[2] + w[0] * ry - w[1] * rx
        un = ux * nx + uy * ny + uz * nz
        fn = d * (1.0 - 1.5 * alpha * un)          # Hunt-Crossley, per unit stiffness
        if fn <= 0.0:
            continue
        tx, ty, tz = ux - un * nx, uy - un * ny, uz - un * nz
        g = mu * fn / np.sqrt(tx * tx + ty * ty + tz * tz + v_slip * v_slip)
        fx, fy, fz = fn * nx - g * tx, fn * ny - g * ty, fn * nz - g * tz
        f0 += fx
        f1 += fy
        f2 += fz
        m0 += ry * fz - rz * fy
        m1 += rz * fx - rx * fz
        m2 += rx * fy - ry * fx
    if moved > requery * requery:
        return False
    k = 0.0
    if count > 0.0:
        k = 2.0 * e_star * np.sqrt(count * point_area / np.pi) / count   # flat punch shared by the points
    for a in range(3):
        wrench[a] = k * (R_phantom[a, 0] * f0 + R_phantom[a, 1] * f1 + R_phantom[a, 2] * f2)
        wrench[3 + a] = k * (R_phantom[a, 0] * m0 + R_phantom[a, 1] * m1 + R_phantom[a, 2] * m2)
    return True


def _mujoco_function(name: str) -> int:
    """Address of a C function of the MuJoCo library that ``import mujoco`` loaded."""
    libraries = sorted(Path(mujoco.__file__).parent.glob("libmujoco*.so*")) + \
        sorted(Path(mujoco.__file__).parent.glob("libmujoco*.dylib"))
    if not libraries:
        raise ImportError(f"no MuJoCo library (libmujoco*) next to {mujoco.__file__}; reinstall the mujoco package")
    return ctypes.cast(getattr(ctypes.CDLL(str(libraries[0])), name), ctypes.c_void_p).value


_MJ_STEP = _mujoco_function("mj_step")
_MJ_OBJECT_VELOCITY = _mujoco_function("mj_objectVelocity")
_MJ_APPLY_FT = _mujoco_function("mj_applyFT")


@intrinsic
def _mj_step(typingctx, address, model, data):
    """mj_step(model, data) through the function's address; model and data pointers as integers."""
    def codegen(context, builder, signature, args):
        i64 = ir.IntType(64)
        function = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [i64, i64]).as_pointer())
        builder.call(function, [args[1], args[2]])
        return context.get_dummy_value()
    return types.void(types.uintp, types.uintp, types.uintp), codegen


@intrinsic
def _mj_body_velocity(typingctx, address, model, data, body, result):
    """mj_objectVelocity(model, data, mjOBJ_BODY, body, result, 0) through the function's address: the
    body origin's (w, v) in world axes written to the (6,) float64 buffer at address ``result``."""
    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        function = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [i64, i64, i32, i32, i64, i32])
                                    .as_pointer())
        builder.call(function, [args[1], args[2], ir.Constant(i32, int(mujoco.mjtObj.mjOBJ_BODY)),
                                builder.trunc(args[3], i32), args[4], ir.Constant(i32, 0)])
        return context.get_dummy_value()
    return types.void(types.uintp, types.uintp, types.uintp, types.intp, types.uintp), codegen


@intrinsic
def _mj_apply_ft(typingctx, address, model, data, wrench, point, body, target):
    """mj_applyFT(model, data, wrench, wrench + 3, point, body, target) through the function's address: the
    joint-space image of the force (wrench[:3]) and torque (wrench[3:]) at ``point`` on ``body`` added to
    ``target``; the arrays as addresses of float64 buffers."""
    def codegen(context, builder, signature, args):
        i32, i64 = ir.IntType(32), ir.IntType(64)
        function = builder.inttoptr(args[0], ir.FunctionType(ir.VoidType(), [i64, i64, i64, i64, i64, i32, i64])
                                    .as_pointer())
        builder.call(function, [args[1], args[2], args[3], builder.add(args[3], ir.Constant(i64, 24)), args[4],
                                builder.trunc(args[5], i32), args[6]])
        return context.get_dummy_value()
    return types.void(types.uintp, types.uintp, types.uintp, types.uintp, types.uintp, types.intp, types.uintp), \
        codegen


# MuJoCo's warnings of a bad state (NaN, inf or |x| > 1e10 in qpos, qvel, qacc or ctrl): mj_step has then reset
# the data to the model's initial state (for ctrl: zeroed it) and carried on, printing only to stdout.
BAD_STATE_WARNINGS = np.array([int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL)])


@numba.njit(cache=True)
def new_bad_state_warning(counts, before):
    """The bad-state warning (a :data:`BAD_STATE_WARNINGS` value) whose count in ``counts``
    (``data.warning.number``) differs from ``before`` (a copy of it from earlier), or -1."""
    for warning in BAD_STATE_WARNINGS:
        if counts[warning] != before[warning]:
            return warning
    return -1


@numba.njit(cache=True)
def _step_with_contact(steps, tau, base_R_phantom, base_p_phantom, tau_ext, velocity, mj_step, mj_object_velocity,
                       mj_apply_ft, model, data, body, ctrl, xmat, xpos, xfrc_applied, warning_counts, face_points,
                       nearest, normal, queried_at, clearance, box, coefficients, points, depth, wrench,
                       tissue_rotation):
    """The loop of :class:`ContactStepper`: MuJoCo's ctrl, xmat, xpos, xfrc_applied and warning counts as
    numpy views, the :class:`ContactBuffers` arrays one by one (unboxing the tuple costs a microsecond
    more). Returns the steps made and the bad-state warning the last one raised (-1: none)."""
    buffers = ContactBuffers(face_points, nearest, normal, queried_at, clearance, box, coefficients, points, depth,
                             wrench, tissue_rotation)
    ctrl[:] = tau
    R = xmat[body].reshape((3, 3))
    p = xpos[body]
    before = warning_counts.copy()
    for k in range(steps):
        _mj_body_velocity(mj_object_velocity, model, data, body, velocity.ctypes.data)
        if not contact_wrench(buffers, R, p, velocity[:3], velocity[3:], base_R_phantom, base_p_phantom):
            return k, -1
        xfrc_applied[body] = buffers.wrench
        _mj_step(mj_step, model, data)
        warning = new_bad_state_warning(warning_counts, before)
        if warning >= 0:
            return k + 1, warning
    tau_ext[:] = 0.0
    _mj_apply_ft(mj_apply_ft, model, data, xfrc_applied[body].ctypes.data, p.ctypes.data, body, tau_ext.ctypes.data)
    return steps, -1


class ContactStepper:
    """MuJoCo steps of ``model`` / ``data``, each after applying the contact wrench of ``buffers`` (a
    :class:`TissueContact`'s) to the probe ``body`` at its origin (its centre of mass, so ``xfrc_applied`` is
    the wrench there), in one compiled loop; MuJoCo's addresses and the data's arrays looked up once.

    MuJoCo's C functions are called through their addresses in the library the ``mujoco`` package loaded:
    the same steps as the Python calls, bit for bit, without the Python overhead around a ~4 us ``mj_step``
    (3.9 us on AMD Zen 3).

    A MuJoCo *error* (``mju_error``, e.g. its arena overflowing) inside the loop is no Python exception:
    the Python bindings catch one only around their own calls, so here MuJoCo's default handler prints it
    and ends the process (exit status 1; frames written so far stay readable). The scene's mj_step does not
    raise one: its contacts are off, so with every joint at a limit it uses 7 kB of its 13.6 MB arena.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, body: int, buffers: ContactBuffers):
        self.model, self.data = model, data
        self.velocity = np.zeros(6)   # the probe's (w, v) at the last step
        self._fixed = (self.velocity, _MJ_STEP, _MJ_OBJECT_VELOCITY, _MJ_APPLY_FT, model._address, data._address,
                       body, data.ctrl, data.xmat, data.xpos, data.xfrc_applied, data.warning.number) + tuple(buffers)

    def __call__(self, steps: int, tau: np.ndarray, base_R_phantom: np.ndarray, base_p_phantom: np.ndarray,
                 tau_ext: np.ndarray) -> int:
        """Up to ``steps`` steps holding joint torques ``tau`` (7,) as ctrl, the tissue at (base_R_phantom
        (3, 3), base_p_phantom (3,)), C-contiguous float64. Returns the number of steps made: fewer than
        ``steps`` when the contact needs a nearest-point query (:meth:`TissueContact.requery`) before the
        next one. After the last of ``steps``, ``tau_ext`` (nv,) holds the joint-space image of the wrench
        applied in it (``mj_applyFT`` at the probe origin). Raises :class:`SimulationUnstableError` right
        after a step in which MuJoCo met a bad state (:data:`BAD_STATE_WARNINGS`)."""
        start_s = self.data.time
        made, warning = _step_with_contact(steps, tau, base_R_phantom, base_p_phantom, tau_ext, *self._fixed)
        if warning >= 0:
            raise SimulationUnstableError.of(self.data, warning, start_s + (made - 1) * self.model.opt.timestep)
        return made


class SimulationUnstableError(ValueError):
    """MuJoCo met NaN, inf or a huge value (|x| > 1e10) in the robot's state or commanded torques and reset the
    simulation (or zeroed the torque): what it computes next is no longer the robot."""

    @classmethod
    def of(cls, data: mujoco.MjData, warning: int, time_s: float) -> "SimulationUnstableError":
        """The error for the bad-state ``warning`` (a :data:`BAD_STATE_WARNINGS` value) MuJoCo issued in the
        physics step that began at ``time_s`` (s)."""
        quantity = mujoco.mjtWarning(warning).name.removeprefix("mjWARN_BAD").lower()
        joint = f"A{int(data.warning[warning].lastinfo) + 1}"
        effect = (f"MuJoCo zeroed the torque of joint {joint}" if quantity == "ctrl" else
                  "MuJoCo reset the simulation to the model's initial pose")
        return cls(f"physics unstable at t = {time_s:.3f} s: NaN, inf or |x| > 1e10 in {quantity} of joint {joint}; "
                   f"{effect}, so the scan stops there. Check that the commanded torques are finite; a contact "
                   f"too stiff for the physics step diverges: lower scene.physics_dt_s, contact.elastic_modulus_pa "
                   f"or contact.hunt_crossley_alpha_s_per_m")


class TissueContact:
    """Contact model of one probe against one tissue surface (phantom frame, metres).

    Parameters
    ----------
    vertices_m, faces : the skin mesh (V, 3) / (F, 3), watertight and outward-oriented.
    probe : probe face geometry.
    params : elasticity and contact parameters.
    """

    def __init__(self, vertices_m: np.ndarray, faces: np.ndarray, probe: ProbeParams = ProbeParams(),
                 params: ContactParams = ContactParams()):
        vertices_m = np.asarray(vertices_m, np.float32)
        faces = np.asarray(faces)
        if vertices_m.ndim != 2 or vertices_m.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 \
                or len(faces) == 0:
            raise ContactMeshError(f"tissue surface must be vertices (V, 3) and triangles (F, 3), got "
                             f"{vertices_m.shape} and {faces.shape}")
        v = vertices_m.astype(float)[faces]
        signed_volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0
        if signed_volume <= 0.0:
            raise ContactMeshError(f"tissue surface encloses a signed volume of {signed_volume:.3g} m^3: its "
                                   f"triangles face inwards (or it is open); reverse the vertex order of every "
                                   f"face so the normals point out of the tissue")
        self.params = params
        self.probe = probe
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(vertices_m), o3d.core.Tensor(faces.astype(np.uint32)))
        used = vertices_m[np.unique(faces)].astype(float)
        self.face_points_shape = probe.face_points_m(params.elevation_points).shape[:2]
        self.face_points_m = probe.face_points_m(params.elevation_points).reshape(-1, 3)
        self.point_area_m2 = probe.aperture_m * probe.elevation_m / len(self.face_points_m)
        n = len(self.face_points_m)
        self.buffers = ContactBuffers(
            face_points=self.face_points_m, nearest=np.zeros((n, 3)), normal=np.zeros((n, 3)),
            queried_at=np.full((n, 3), 1e9),   # far away: the first evaluation near the skin queries (finite: fastmath)
            clearance=np.full(n, -1.0), box=np.stack([used.min(axis=0), used.max(axis=0)]),
            coefficients=np.array([params.requery_distance_m, self.point_area_m2, params.effective_modulus_pa,
                                   params.hunt_crossley_alpha_s_per_m, params.friction_coefficient,
                                   params.friction_velocity_m_per_s, params.contact_ramp_m]),
            points=np.zeros((n, 3)), depth=np.zeros(n), wrench=np.zeros(6), tissue_rotation=np.eye(3))
        self.queries = 0

    def requery(self) -> None:
        """Nearest surface points and their triangle normals for the face points of the last evaluation
        (which asked for them by returning False)."""
        b = self.buffers
        result = self._scene.compute_closest_points(o3d.core.Tensor(b.points.astype(np.float32)))
        b.nearest[:] = result["points"].numpy()
        b.normal[:] = result["primitive_normals"].numpy()
        b.queried_at[:] = b.points
        offset = b.queried_at - b.nearest
        above = np.einsum("ij,ij->i", offset, b.normal) > 0.0   # above its triangle's plane: outside
        b.clearance[:] = np.where(above, np.linalg.norm(offset, axis=1), -1.0)
        self.queries += 1

    def wrench_in_base(self, base_R_probe: np.ndarray, base_p_probe: np.ndarray, omega: np.ndarray,
                       velocity: np.ndarray, base_R_phantom: np.ndarray, base_p_phantom: np.ndarray) -> np.ndarray:
        """Contact wrench (force, moment about the probe origin) in base coordinates (6,) for the probe at
        (base_R_probe (3, 3), base_p_probe (3,)) moving with angular velocity ``omega`` and origin velocity
        ``velocity`` (base frame, the tissue at rest) against the tissue at (base_R_phantom (3, 3),
        base_p_phantom (3,)); all C-contiguous float64. The returned array is overwritten by the next call;
        the per-point penetration is kept for :meth:`last_state`."""
        while not contact_wrench(self.buffers, base_R_probe, base_p_probe, omega, velocity, base_R_phantom,
                                 base_p_phantom):
            self.requery()
        return self.buffers.wrench

    def last_state(self) -> ContactState:
        """The contact of the last evaluation, in the phantom frame."""
        b = self.buffers
        R = b.tissue_rotation.T
        return ContactState(b.depth.reshape(self.face_points_shape).copy(), R @ b.wrench[:3], R @ b.wrench[3:])

    def evaluate(self, phantom_T_probe: np.ndarray, velocity_phantom: np.ndarray = np.zeros(6)) -> ContactState:
        """Contact at probe pose ``phantom_T_probe`` (4, 4) moving with ``velocity_phantom`` = (v, w) of the
        probe origin relative to the tissue, phantom coordinates (m/s, rad/s)."""
        T = np.asarray(phantom_T_probe, float)
        velocity_phantom = np.asarray(velocity_phantom, float)
        self.wrench_in_base(np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                            velocity_phantom[3:].copy(), velocity_phantom[:3].copy(), np.eye(3), np.zeros(3))
        return self.last_state()
