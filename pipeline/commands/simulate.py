"""``rbus simulate --out DIR``: the simulated scanner's contact picture set -> DIR/run.rrd and PNGs.

Images the paper phantom (the config's ``[tissue.phantom]``, placed by ``[placement]``, scanner
``[ultrasound]``) with full, partial and no contact, computes each frame's confidence map and writes
``DIR/gallery/<case>.png`` (B-mode | confidence), ``DIR/gallery/mosaic.png`` (all cases side by side)
and the same pictures under ``image/gallery/`` in ``DIR/run.rrd``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2

from acquisition.confidence import confidence_map
from acquisition.paper_phantom import build_paper_phantom
from acquisition.placement import true_base_T_phantom
from acquisition.probe import ProbeParams
from acquisition.ultrasound import UltrasoundSimulator
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.contact_gallery import contact_gallery, gallery_mosaic, log_contact_gallery, paper_phantom_cases
from pipeline.progress import say
from pipeline.recording import stage_recording

HELP = "image the paper phantom with full, partial and no contact, beside confidence maps -> DIR/run.rrd + PNGs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=PHANTOM_CONFIG,
                        help="run config TOML (default: data/configs/phantom.toml, the paper's phantom)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (gets gallery/*.png and run.rrd)")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    probe = ProbeParams()
    base_T_phantom = true_base_T_phantom(config.placement)
    say("building the paper phantom")
    simulator = UltrasoundSimulator(build_paper_phantom(config.tissue.phantom), probe, config.ultrasound,
                                    speckle_seed=config.seed)
    cases = contact_gallery(simulator, base_T_phantom,
                            paper_phantom_cases(base_T_phantom, config.tissue.phantom, probe.aperture_m),
                            confidence_map, seed=config.seed)
    folder = args.out / "gallery"
    folder.mkdir(parents=True, exist_ok=True)
    for case in cases:
        pair = gallery_mosaic([case])
        cv2.imwrite(str(folder / f"{case.name}.png"), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "mosaic.png"), cv2.cvtColor(gallery_mosaic(cases), cv2.COLOR_RGB2BGR))
    with stage_recording(args.out, "simulate") as rec:
        log_contact_gallery(rec, cases)
    summary = {case.name: {"coupled_fraction": round(case.coupled_fraction, 3),
                           "mean_confidence": round(case.mean_confidence, 4)} for case in cases}
    print(json.dumps(summary, indent=2))
    say(f"wrote {folder}/*.png and {args.out / 'run.rrd'}")
    return 0
