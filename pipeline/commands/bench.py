"""``rbus bench NAME``: time the project's code against the obvious alternative; JSON on stdout."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

HELP = "run a benchmark (one core) and print one JSON object; --list names them"


def _benchmarks() -> dict:
    import pipeline.benchmarks as package
    return {m.name: m.name for m in pkgutil.iter_modules(package.__path__) if not m.name.startswith("_")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", nargs="?", help="benchmark name (see --list)")
    parser.add_argument("--list", action="store_true", help="print the benchmark names and exit")
    parser.add_argument("--repeat", type=int, default=None, help="timed repetitions (default: per benchmark)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions and smaller inputs (smoke run)")


def run(args: argparse.Namespace) -> int:
    names = _benchmarks()
    if args.list or not args.name:
        print("\n".join(sorted(names)))
        return 0
    if args.name not in names:
        print(f"rbus bench: unknown benchmark {args.name!r}; known: {', '.join(sorted(names))}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"pipeline.benchmarks.{args.name}")
    result = module.run(repeat=args.repeat, quick=args.quick)
    print(json.dumps(result, indent=2))
    return 0
