"""Preset configuration: find, load and validate the YAML files that hold every hyper-parameter of the model."""
from __future__ import annotations

import copy
import os
import sys
from pathlib import Path
from typing import Any

import yaml

PACKAGE_DIR = Path(__file__).resolve().parent
WEIGHTS_DIR = PACKAGE_DIR / "weights"
REQUIRED_SECTIONS = ("preprocessing", "backbone", "transformer", "cross_geometry", "coarse_matching", "patches",
                     "fine_matching", "estimation", "refinement", "loss")


def config_dirs() -> list[Path]:
    """Where presets are looked up, in order: $FLAT_ROS_CONFIG_DIR, the source checkout, the share dirs of the
    ament prefixes (a colcon install), the interpreter prefix's share dir (a pip install)."""
    dirs = []
    if os.environ.get("FLAT_ROS_CONFIG_DIR"):
        dirs.append(Path(os.environ["FLAT_ROS_CONFIG_DIR"]))
    dirs.append(PACKAGE_DIR.parent / "config")
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    dirs.extend(Path(prefix) / "share" / "flat_ros" / "config" for prefix in prefixes)
    return dirs


def find_config_file(name: str) -> Path:
    """Resolve a preset name (``indoor``) or a path to a YAML file; raise FileNotFoundError listing where it looked."""
    candidate = Path(name)
    if candidate.suffix in (".yaml", ".yml"):
        if candidate.is_file():
            return candidate
        raise FileNotFoundError(f"preset file {name} not found")
    if candidate.is_file():
        raise ValueError(f"preset {name} is not a .yaml or .yml file")
    looked: list[str] = []
    directories = config_dirs()
    for directory in directories:
        path = directory / f"{name}.yaml"
        if path.is_file():
            return path
        if str(path) not in looked:
            looked.append(str(path))
    known = sorted({path.stem for directory in directories if directory.is_dir()   # not the training recipes
                    for path in directory.glob("*.yaml") if not path.stem.startswith(("train_", "flat_node"))})
    raise FileNotFoundError(f"preset '{name}' not found (presets: {', '.join(known)}; or a path to a .yaml file); "
                            f"looked in: {', '.join(looked)}")


def load_config(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Load a preset (name or path), apply nested ``overrides`` and check that every section is present."""
    path = find_config_file(name)
    with open(path, "r", encoding="utf-8") as handle:
        try:
            cfg = yaml.safe_load(handle)
        except yaml.YAMLError as error:
            mark = getattr(error, "problem_mark", None)
            where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
            raise ValueError(f"{path}: not valid YAML{where}: {getattr(error, 'problem', None) or error}") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: a preset must be a YAML mapping")
    missing = [s for s in REQUIRED_SECTIONS if s not in cfg]
    if missing:
        raise ValueError(f"{path}: missing sections {missing}")
    cfg = merge(cfg, overrides or {})
    cfg["_source"] = str(path)
    return cfg


def merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge ``overrides`` into a copy of ``base``; unknown keys are errors so that typos never pass silently."""
    out = copy.deepcopy(base)
    for key, value in overrides.items():
        if key not in out:
            raise KeyError(f"unknown configuration key '{key}'")
        if isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def config_value(cfg: dict[str, Any], section: str, key: str) -> Any:
    """``cfg[key]`` of the preset section ``section``, or a ValueError naming the missing key.

    The one place that reads a key of a preset section, so that a missing key is reported the same way (section
    and key named) by every module built from the configuration.
    """
    if not isinstance(cfg, dict):
        raise ValueError(f"configuration section '{section}' must be a mapping, got {type(cfg).__name__}")
    if key not in cfg:
        raise ValueError(f"configuration section '{section}' lacks the key '{key}'")
    return cfg[key]


def resolve_weights(cfg: dict[str, Any], weights: str | os.PathLike | None) -> Path | None:
    """The weights file to load: the explicit argument, else the preset's default inside the package, else None."""
    if weights is not None:
        return Path(weights)
    default = cfg.get("weights")
    if not default:
        return None
    path = Path(default)
    if not path.is_absolute():
        path = WEIGHTS_DIR / path
    return path if path.is_file() else None
