"""The ``rbus`` command line: one subcommand per module in ``pipeline/commands/``.

A command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int | None``;
its name is the module name with ``_`` as ``-`` (``import_plus.py`` is ``rbus import-plus``).
Errors a user can fix (bad config, bad file, bad transform) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

ONE_CORE_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def _command_modules():
    import pipeline.commands as package
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            yield info.name.replace("_", "-"), importlib.import_module(f"pipeline.commands.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rbus", description="Autonomous robotic breast ultrasound, simulated "
                                     "end to end: plan, scan, reconstruct, register, view.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in _command_modules():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        # Benchmarks run on one core: set before NumPy / numba / OpenMP start their thread pools.
        for var in ONE_CORE_ENV:
            os.environ[var] = "1"
    args = build_parser().parse_args(argv)
    from pipeline.errors import USER_ERRORS
    try:
        return int(args._run(args) or 0)
    except USER_ERRORS as exc:
        print(f"rbus {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rbus {args.command}: interrupted; results written so far are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
