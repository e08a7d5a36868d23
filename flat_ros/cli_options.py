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


def time_budget(text: str) -> float | str | None:
    """A ``--time-budget`` value: seconds >= 0, 'none' for no limit, or 'preset' (the preset's, the default)."""
    if text.strip().lower() in ("none", "preset"):
        return None if text.strip().lower() == "none" else "preset"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 or 'none', got {text!r}") from None
    if not (value >= 0.0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected seconds >= 0 or 'none', got {text!r}")
    return value


def add_time_budget_argument(parser: argparse.ArgumentParser) -> None:
    """``--time-budget``: FLAT's latency budget per pair; left out, the preset's ``time_budget_s``."""
    parser.add_argument("--time-budget", type=time_budget, default="preset", metavar="SECONDS",
                        help="FLAT: seconds per pair after which the heading search adds no candidate and the best "
                             "answer so far is returned (0: the first estimate; 'none': no limit; default: the "
                             "preset's time_budget_s)")
