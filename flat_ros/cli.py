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


def _command_module_names(argv: list[str]) -> list[str]:
    """The sub-command modules the parser needs: only the one named by ``argv[0]`` when it names one (so a command
    imports its own dependencies, not every command's: torch, open3d and rclpy take seconds), else all of them
    (``--help``, a typo: the parser lists every command)."""
    names = sorted(info.name for info in pkgutil.iter_modules(commands.__path__))
    wanted = argv[0].replace("-", "_") if argv else ""
    return [wanted] if wanted in names else names


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """An argparse parser with the sub-command modules that ``argv`` needs (all of them when argv is None)."""
    parser = argparse.ArgumentParser(prog="flat-ros", description="FLAT point cloud registration tools")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _command_module_names([] if argv is None else argv):
        module = importlib.import_module(f"flat_ros.commands.{name}")
        command = sub.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.add_arguments(command)
        command.set_defaults(handler=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, dispatch, and turn expected errors into a one-line message and exit code 2."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as error:
        print(f"flat-ros {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
