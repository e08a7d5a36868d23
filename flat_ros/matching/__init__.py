"""Correspondence prediction: dustbin Sinkhorn, coarse superpoint matching, point-to-node patches, fine matching.

``config_value`` is the one place that reads a key of a preset section, so that a missing key is always reported
the same way (section and key named) by every module built from the configuration.
"""
from __future__ import annotations

from typing import Any


def config_value(cfg: dict[str, Any], section: str, key: str) -> Any:
    """``cfg[key]`` of the preset section ``section``, or a ValueError naming the missing key."""
    if not isinstance(cfg, dict):
        raise ValueError(f"configuration section '{section}' must be a mapping, got {type(cfg).__name__}")
    if key not in cfg:
        raise ValueError(f"configuration section '{section}' lacks the key '{key}'")
    return cfg[key]
