"""``rbus register-montecarlo``: success rate of the registration over random initial calibration errors.

On a scan with simulation truth (``--scan``, with ``--mri`` or its plan, and ``--landmarks``), or on the
synthetic breast scan (``--synthetic mri``: the synthetic breast MRI's segmented skin; ``ellipsoid``: a
faster ellipsoidal breast). Writes ``montecarlo.json`` and ``montecarlo.png`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from acquisition.surface_io import UNIT_SCALE, load_surface
from pipeline.commands.register import read_landmarks
from pipeline.config import load_config
from pipeline.errors import InputError
from pipeline.params import with_command_line
from pipeline.progress import say
from pipeline.store.plan import read_plan
from pipeline.store.scan import read_scan
from registration.montecarlo import montecarlo_figure, run_montecarlo
from registration.register import scan_contacts
from registration.skin_target import SkinTarget
from registration.synthetic_scan import default_case

HELP = "registration success rate over random initial calibration errors (Monte Carlo) -> JSON + PNG"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scan", type=Path, default=None, help="scan.h5 with /ground_truth/base_T_phantom")
    parser.add_argument("--mri", type=Path, default=None, help="MRI skin mesh (default: the plan's surface)")
    parser.add_argument("--units", choices=tuple(UNIT_SCALE), default="mm", help="length unit of --mri (default mm)")
    parser.add_argument("--plan", type=Path, default=None, help="plan.h5 (default: next to --scan)")
    parser.add_argument("--landmarks", type=Path, default=None, help="landmarks for TRE (JSON mm or tissue .h5)")
    parser.add_argument("--synthetic", choices=("mri", "ellipsoid"), default=None,
                        help="use the synthetic breast scan instead of --scan (default when --scan is absent: mri)")
    parser.add_argument("--trials", type=int, default=None, help="random initial errors (default: the config's, 100)")
    parser.add_argument("--max-translation-mm", type=float, default=None, help="largest initial translation error")
    parser.add_argument("--max-rotation-deg", type=float, default=None, help="largest initial rotation error")
    parser.add_argument("--config", type=Path, default=None, help="run config TOML ([register] section, seed)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    overrides = {"montecarlo_trials": args.trials,
                 "montecarlo_translation_m": None if args.max_translation_mm is None else args.max_translation_mm * 1e-3,
                 "montecarlo_rotation_deg": args.max_rotation_deg}
    config = with_command_line(config, "register", overrides)
    params = config.register
    rng = np.random.default_rng(config.seed)
    if args.scan is None:
        case = default_case(rng, args.synthetic or "mri")
        scan, surface, landmarks, source = case.scan, (case.vertices_m, case.faces), case.landmarks_m, f"synthetic {case.surface_name}"
    else:
        scan = read_scan(args.scan, with_ground_truth=True)
        plan_path = args.plan or args.scan.parent / "plan.h5"
        if args.mri is not None:
            surface = load_surface(args.mri, args.units)
        elif plan_path.is_file():
            plan = read_plan(plan_path)
            surface = (plan.surface_vertices_m, plan.surface_faces)
        else:
            raise InputError(f"no MRI skin: pass --mri FILE or --plan plan.h5 ({plan_path} does not exist)")
        landmarks = read_landmarks(args.landmarks) if args.landmarks is not None else None
        source = str(args.scan)
    truth = scan.ground_truth.get("base_T_phantom")
    if truth is None:
        raise InputError(f"{source}: no /ground_truth/base_T_phantom; the Monte Carlo needs simulation truth")
    target = SkinTarget(*surface, spacing_m=params.target_spacing_m, seed=config.seed)
    contacts = scan_contacts(scan, params)
    result = run_montecarlo(contacts, target, truth, landmarks, rng, params.montecarlo_trials,
                            params.montecarlo_translation_m, params.montecarlo_rotation_deg, params)
    result["source"] = source
    result["seed"] = config.seed
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "montecarlo.json").write_text(json.dumps(result, indent=2) + "\n")
    montecarlo_figure(args.out / "montecarlo.png", result)
    say(f"montecarlo: success {100 * result['success_rate']:.0f}% and converged {100 * result['converged_rate']:.0f}% "
        f"of {result['trials']} trials up to {result['max_initial_translation_mm']:.1f} mm / "
        f"{result['max_initial_rotation_deg']:.1f} deg -> {args.out / 'montecarlo.json'}")
    return 0
