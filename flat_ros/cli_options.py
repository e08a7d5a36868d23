"""Command-line options that several sub-commands share, declared once so that they read and default alike (outside
``flat_ros.commands``, whose every module is a sub-command)."""
from __future__ import annotations

import argparse

#: ICP refinements FLAT can run after its estimate (the registrar's REFINE_METHODS; kept here so that parsing the
#: command line does not import torch).
REFINEMENTS = ("none", "kiss_icp", "open3d")


def add_refine_argument(parser: argparse.ArgumentParser) -> None:
    """``--refine``: FLAT's ICP refinement; left out, the preset's ``refinement.method``."""
    parser.add_argument("--refine", default=None, choices=REFINEMENTS,
                        help="ICP refinement of FLAT's estimate (default: the preset's refinement.method)")
