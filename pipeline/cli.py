"""The ``rbus`` command line: one subcommand per module in ``pipeline/commands/``.

A command module defines ``HELP`` (a one-line string literal), ``add_arguments(parser)`` and
``run(args) -> int | None``; its name is the module name with ``_`` as ``-`` (``import_plus.py`` is
``rbus import-plus``). Only the chosen command's module is imported: the command list is read from the
modules' source, so ``rbus --help`` is quick and a command module that fails to import breaks only itself.
Errors a user can fix (bad config, bad file, bad transform, an output path the file system refuses) print one
line and exit with status 2.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import os
import pkgutil
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

COMMANDS_PACKAGE = "pipeline.commands"
ONE_CORE_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
# Every command runs BLAS/LAPACK single-threaded unless the user sets these: the closed loop makes
# thousands of small LAPACK calls per second (confidence maps), where a threaded OpenBLAS spins more than
# it computes (the golden scan: 5.0 s -> 3.7 s on 2 cores). OpenMP and numba threads are left alone.
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


@dataclass(frozen=True)
class Command:
    """A subcommand: its name on the command line, its module and its one-line help."""
    name: str
    module: str
    help: str


def _help_line(path: Path) -> str:
    """The module's ``HELP = "..."`` string, read from its source without importing it."""
    for node in ast.parse(path.read_text(encoding="utf-8"), filename=str(path)).body:
        if (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "HELP" for t in node.targets)
                and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)):
            return node.value.value
    return f"({path.name} defines no HELP string literal)"


def commands() -> list[Command]:
    """Every command in ``COMMANDS_PACKAGE``, sorted by name."""
    package = importlib.import_module(COMMANDS_PACKAGE)
    found = []
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if not info.name.startswith("_"):
            path = Path(info.module_finder.path) / f"{info.name}.py"
            found.append(Command(info.name.replace("_", "-"), f"{COMMANDS_PACKAGE}.{info.name}", _help_line(path)))
    return found


class CommandImportError(RuntimeError):
    """A command module failed to import; the message names the module and the cause."""


def _load(command: Command):
    try:
        return importlib.import_module(command.module)
    except Exception as exc:
        raise CommandImportError(
            f"{command.module} failed to import ({type(exc).__name__}: {exc}); the other commands are not "
            f"affected. Fix the module, or reinstall with `make setup` if a dependency is missing.\n"
            + "".join(traceback.format_exception(exc)[-3:])) from exc


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The parser with every command listed; only ``selected``'s module is imported and given its arguments."""
    parser = argparse.ArgumentParser(prog="rbus", description="Autonomous robotic breast ultrasound, simulated "
                                     "end to end: plan, scan, reconstruct, register, view.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for command in commands():
        p = sub.add_parser(command.name, help=command.help, description=command.help)
        if command.name == selected:
            module = _load(command)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    selected = next((a for a in argv if not a.startswith("-")), None)
    # before NumPy / numba / OpenMP start their thread pools: benchmarks on one core, BLAS single-threaded
    for var in BLAS_ENV:
        os.environ.setdefault(var, "1")
    if selected == "bench":
        for var in ONE_CORE_ENV:
            os.environ[var] = "1"
    try:
        parser = build_parser(selected)
    except CommandImportError as exc:
        print(f"rbus {selected}: error: {exc}", file=sys.stderr)
        return 1
    args = parser.parse_args(argv)
    from pipeline.errors import USER_ERRORS
    try:
        return int(args._run(args) or 0)
    except USER_ERRORS as exc:
        print(f"rbus {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except PATH_ERRORS as exc:
        print(f"rbus {args.command}: error: {path_error_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rbus {args.command}: interrupted; results written so far are kept", file=sys.stderr)
        return 130


# A path the user gave that the file system refuses (raised from deep inside pathlib / h5py / the writers):
# the exception type names what is in the way, the message what to do about it.
PATH_ERRORS: tuple[type[OSError], ...] = (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError)
_PATH_FIXES = {
    FileExistsError: "a file is in the way of a folder this command creates; pass another --out or move the file",
    NotADirectoryError: "a part of the path is a file, not a folder; pass another --out or move the file",
    IsADirectoryError: "a folder is where a file is expected; pass a file name or remove the folder",
    PermissionError: "no permission to use it; choose a path you can write to or change its permissions",
}


def path_error_message(exc: OSError) -> str:
    """One line naming the refused path, what is wrong with it and the fix."""
    paths = " -> ".join(str(p) for p in (exc.filename, exc.filename2) if p is not None) or "a path"
    fix = next(text for kind, text in _PATH_FIXES.items() if isinstance(exc, kind))
    return f"{paths}: {exc.strerror or exc}; {fix}"


if __name__ == "__main__":
    sys.exit(main())
