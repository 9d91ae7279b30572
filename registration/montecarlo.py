"""Where does the registration's basin of convergence end? A Monte Carlo over random initial calibration errors.

Each trial starts from the true pose perturbed by a rigid error (in the phantom frame) whose translation
and rotation magnitudes are drawn uniformly up to the maxima, in uniformly random directions, and
registers the same contact points. A trial *succeeds* when the evaluation's success holds (registered,
pose error and lesion TRE within tolerance) and *converges* when it lands on the same optimum as a start
from the true pose (within 0.05 mm / 0.05 deg): a failure that converged is the data's accuracy limit,
one that did not is the basin's edge.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pipeline import se3  # noqa: E402
from pipeline.progress import progress  # noqa: E402
from registration.contact_points import ContactPoints  # noqa: E402
from registration.register import RegisterParams, evaluate, register_contacts  # noqa: E402
from registration.skin_target import SkinTarget  # noqa: E402

CONVERGED_M, CONVERGED_RAD = 5e-5, np.deg2rad(0.05)


def initial_error(rng: np.random.Generator, max_translation_m: float, max_rotation_rad: float) -> tuple[np.ndarray, float, float]:
    """A random rigid error: translation and rotation magnitudes uniform in [0, max], uniform directions.
    Returns (phantom_T_perturbed (4, 4), translation m, rotation rad)."""
    t = rng.uniform(0.0, max_translation_m)
    r = rng.uniform(0.0, max_rotation_rad)
    return se3.random_perturbation(rng, t, r), t, r


def run_montecarlo(contacts: ContactPoints, target: SkinTarget, true_base_T_phantom: np.ndarray,
                   landmarks_m: dict[str, np.ndarray] | None, rng: np.random.Generator, trials: int,
                   max_translation_m: float, max_rotation_deg: float,
                   params: RegisterParams = RegisterParams()) -> dict:
    """Register ``contacts`` from ``trials`` random initial errors; JSON-ready result (mm, deg)."""
    reference = register_contacts(contacts, target, se3.inv(true_base_T_phantom), params).mri_T_base
    rows = []
    for _ in progress(range(trials), "montecarlo"):
        error, t, r = initial_error(rng, max_translation_m, np.deg2rad(max_rotation_deg))
        reg = register_contacts(contacts, target, se3.inv(true_base_T_phantom @ error), params)
        ev = evaluate(reg, target, true_base_T_phantom, landmarks_m, params)
        dt, dr = se3.distance(se3.inv(reference), se3.inv(reg.mri_T_base))
        lesion = [v["tre_mm"] for v in ev.get("tre_mm", {}).values() if v["kind"] == "lesion"]
        rows.append({"initial_translation_mm": 1e3 * t, "initial_rotation_deg": float(np.rad2deg(r)),
                     "translation_error_mm": ev["pose_error"]["translation_mm"],
                     "rotation_error_deg": ev["pose_error"]["rotation_deg"],
                     "lesion_tre_max_mm": max(lesion) if lesion else None, "status": ev["status"],
                     "success": ev["success"], "converged": bool(dt <= CONVERGED_M and dr <= CONVERGED_RAD)})
    failed = [row for row in rows if not row["converged"]]
    return {"trials": trials, "max_initial_translation_mm": 1e3 * max_translation_m,
            "max_initial_rotation_deg": max_rotation_deg,
            "success_rate": float(np.mean([row["success"] for row in rows])),
            "converged_rate": float(np.mean([row["converged"] for row in rows])),
            "tolerances": {"translation_mm": 1e3 * params.success_translation_m,
                           "rotation_deg": params.success_rotation_deg, "lesion_tre_mm": 1e3 * params.success_tre_m},
            "basin": {"smallest_non_converged_translation_mm": min((r["initial_translation_mm"] for r in failed), default=None),
                      "smallest_non_converged_rotation_deg": min((r["initial_rotation_deg"] for r in failed), default=None),
                      "note": "all trials converged within the sampled range" if not failed else
                      "non-converged trials mark the basin's edge"},
            "results": rows}


def montecarlo_figure(path: str | Path, result: dict) -> Path:
    """Success against initial translation and rotation error: the trials as a scatter, and the
    success rate in bins of each magnitude."""
    rows = result["results"]
    t = np.array([r["initial_translation_mm"] for r in rows])
    a = np.array([r["initial_rotation_deg"] for r in rows])
    ok = np.array([r["success"] for r in rows])
    conv = np.array([r["converged"] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    ax = axes[0]
    for mask, style, label in ((ok, dict(c="tab:green", marker="o"), "success"),
                               (~ok & conv, dict(c="tab:orange", marker="s"), "converged, outside tolerance"),
                               (~conv, dict(c="tab:red", marker="x"), "not converged")):
        ax.scatter(t[mask], a[mask], s=18, label=f"{label} ({mask.sum()})", **style)
    ax.set_xlabel("initial translation error (mm)")
    ax.set_ylabel("initial rotation error (deg)")
    ax.set_title(f"{len(rows)} trials: success {100 * result['success_rate']:.0f}%")
    ax.legend(fontsize=8)
    for ax, values, name, top in ((axes[1], t, "initial translation error (mm)", result["max_initial_translation_mm"]),
                                  (axes[2], a, "initial rotation error (deg)", result["max_initial_rotation_deg"])):
        edges = np.linspace(0.0, top, 6) if top > 0 else np.array([0.0, 1.0])
        idx = np.clip(np.digitize(values, edges) - 1, 0, len(edges) - 2)
        rate = [ok[idx == k].mean() if (idx == k).any() else np.nan for k in range(len(edges) - 1)]
        ax.bar(edges[:-1], rate, width=np.diff(edges), align="edge", edgecolor="k", alpha=0.7)
        ax.set_ylim(0, 1.05)
        ax.set_xlabel(name)
        ax.set_ylabel("success rate")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
