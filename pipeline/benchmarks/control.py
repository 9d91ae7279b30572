"""``rbus bench control``: real-time factor of the robot loop with contact (5 ms control, 1 ms physics).

A 20 s scan-like motion: the probe starts at the home pose 10 mm below the skin of a spherical phantom
(radius 0.3 m, 81,920 triangles, E = 20 kPa), is commanded 12 mm above its starting skin height (a
3-4 N press) and slides back and forth along base x (+-50 mm, up to 26 mm/s; the skin rises by up to
4 mm) and y (+-20 mm) while tilting +-5 deg about the array axis. The
SAIP controller runs on pinocchio every 5 ms behind the FRI-like interface; MuJoCo steps at 1 ms and the
probe-tissue contact (300 face points) is evaluated every physics step, from nearest surface points cached
per millimetre of motion (tangent planes between queries).

The obvious alternative is the same loop with the nearest surface points queried from the mesh (open3d,
Embree) at every physics step (``requery_distance_m = 0``). It is timed on the first 4 s (``quick``: 1 s);
``max_force_difference_n`` is the largest difference of the contact force between the two over that span.
``realtime_factor`` is simulated over wall-clock time, the median of the runs (the headline);
``best_realtime_factor`` the fastest run; ``realtime_factor_cpu`` uses the process's CPU time, which
depends less on other load on a shared machine.
"""

from __future__ import annotations

import time

import numpy as np
import trimesh

from acquisition.contact import ContactParams, TissueContact
from acquisition.fri import MujocoRobot
from acquisition.probe import ProbeParams
from acquisition.robot_model import HOME_Q, RobotModel
from acquisition.saip import SaipController, SaipParams
from acquisition.scene import Scene, SceneParams
from pipeline import se3
from pipeline.bench import note

PHANTOM_RADIUS_M = 0.3


def scan_reference(home: np.ndarray, skin_z: float, t: float) -> np.ndarray:
    """The scan-like desired probe pose (4, 4) at time t (s)."""
    a = np.radians(5) * np.sin(2 * np.pi * t / 7.0)
    c, s = np.cos(a), np.sin(a)
    T = home.copy()
    T[:3, :3] = home[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about probe x
    T[0, 3] += 0.05 * np.sin(2 * np.pi * t / 12.0)
    T[1, 3] += 0.02 * np.sin(2 * np.pi * t / 20.0)
    T[2, 3] = skin_z + 0.012
    return T


def simulate(seconds: float, contact_params: ContactParams) -> tuple[float, float, np.ndarray, int]:
    """Run the loop for ``seconds`` of simulated time; wall and CPU time (s), contact force per period (N),
    number of nearest-point queries."""
    model = RobotModel()
    home = model.base_T_probe(HOME_Q)
    skin_z = home[2, 3] + 0.010
    phantom = trimesh.creation.icosphere(subdivisions=6, radius=PHANTOM_RADIUS_M)
    base_T_phantom = se3.make(None, [home[0, 3], home[1, 3], skin_z + PHANTOM_RADIUS_M])
    scene = Scene(SceneParams(), phantom.vertices, phantom.faces, base_T_phantom)
    contact = TissueContact(phantom.vertices, phantom.faces, ProbeParams(), contact_params)
    params = SaipParams()
    robot = MujocoRobot(scene, params.control_period_s, contact)
    controller = SaipController(model, params)
    controller.reset(robot.read().q)
    periods = int(round(seconds / params.control_period_s))
    forces = np.zeros(periods)
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(periods):
        m = robot.read()
        robot.command(controller.step(m.q, scan_reference(home, skin_z, m.time_s), m.time_s))
        forces[k] = robot.contact.normal_force_n
    return time.perf_counter() - t0, time.process_time() - c0, forces, contact.queries


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (1 if quick else 3)
    seconds, baseline_seconds = (2.0, 1.0) if quick else (20.0, 4.0)
    simulate(0.1, ContactParams())  # warm-up (numba kernels, open3d)
    walls, cpus = [], []
    for i in range(repeat):
        wall, cpu, forces, queries = simulate(seconds, ContactParams())
        walls.append(wall)
        cpus.append(cpu)
        note(f"run {i + 1}/{repeat}: {seconds:g} s simulated in {wall:.2f} s ({seconds / wall:.1f}x), "
             f"{queries} nearest-point queries")
    wall, cpu = float(np.median(walls)), float(np.median(cpus))
    ours_short = int(round(baseline_seconds / 0.005))
    base_wall, base_cpu, base_forces, base_queries = simulate(baseline_seconds, ContactParams(requery_distance_m=0.0))
    note(f"baseline: {baseline_seconds:g} s simulated in {base_wall:.2f} s, {base_queries} queries")
    in_contact = forces[200:] > 0
    return {
        "realtime_factor": seconds / wall,
        "baseline_realtime_factor": baseline_seconds / base_wall,
        "speedup": (seconds / wall) / (baseline_seconds / base_wall),
        "best_realtime_factor": seconds / min(walls),
        "realtime_factor_cpu": seconds / cpu,
        "baseline_realtime_factor_cpu": baseline_seconds / base_cpu,
        "simulated_s": seconds,
        "wall_s": wall,
        "control_period_s": 0.005,
        "physics_dt_s": 0.001,
        "contact_points": 300,
        "nearest_point_queries": queries,
        "contact_fraction": float(in_contact.mean()),
        "mean_contact_force_n": float(forces[200:][in_contact].mean()),
        "max_force_difference_n": float(np.abs(forces[:ours_short] - base_forces).max()),
        "baseline": "same loop, nearest surface points queried from the mesh (open3d) every physics step",
    }
