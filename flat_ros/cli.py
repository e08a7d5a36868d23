"""The ``flat-ros`` command line: one sub-command per module in ``flat_ros.commands``."""
from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from flat_ros import commands

# OpenMP threads that spin while waiting make torch several times slower when the cores are shared (other
# processes, the ROS executor); set before torch is first imported by a sub-command (the package
# ``flat_ros.commands`` itself imports nothing). Users may override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def build_parser() -> argparse.ArgumentParser:
    """Collect every sub-command module into one argparse parser."""
    parser = argparse.ArgumentParser(prog="flat-ros", description="FLAT point cloud registration tools")
    sub = parser.add_subparsers(dest="command", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"flat_ros.commands.{info.name}")
        command = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(command)
        command.set_defaults(handler=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, dispatch, and turn expected errors into a one-line message and exit code 2."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as error:
        print(f"flat-ros {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
