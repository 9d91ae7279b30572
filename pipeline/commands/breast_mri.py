"""``rbus breast-mri --out DIR``: write the synthetic prone breast MRI as NIfTI, with its labels.

The volume is the one a ``[tissue] kind = "breast_mri"`` run images; plan on it as a user would with
``rbus plan --surface DIR/breast_mri.nii.gz`` or open it in 3D Slicer (labels with their colour table).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from acquisition.breast_mri import write_breast_mri
from pipeline.config import load_config

HELP = "write the synthetic breast MRI (NIfTI image, labels, colour table, landmarks) into DIR"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--config", type=Path, default=None,
                        help="run config whose [tissue.breast_mri] and seed are used (default: built-in)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the random anatomy and noise "
                        "(default: the config's)")


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    seed = config.seed if args.seed is None else args.seed
    files = write_breast_mri(args.out, config.tissue.breast_mri, seed)
    for path in (files.image, files.labels, files.color_table, files.landmarks):
        print(path)
    return 0
