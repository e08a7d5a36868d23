"""The values of a preset's small settings sections (``heading_search.bev_correlation``,
``heading_search.room_axes``): exactly the keys the section defines, integers that are integers and numbers that
are numbers, every error naming the key, so that a typo in a preset fails when it is loaded."""
from __future__ import annotations

from typing import Any


def _listed(keys: tuple[str, ...]) -> str:
    """'a, b and c'."""
    return keys[0] if len(keys) == 1 else f"{', '.join(keys[:-1])} and {keys[-1]}"


def section_values(section: Any, name: str, numbers: tuple[str, ...],
                   integers: tuple[str, ...] = ()) -> dict[str, float | int] | None:
    """None for a null section; else the values of exactly the keys ``numbers`` (as floats) and ``integers`` (as
    ints), or a ValueError that starts with ``name`` and says which key is wrong."""
    if section is None:
        return None
    keys = numbers + integers
    if not isinstance(section, dict) or set(section) != set(keys):
        raise ValueError(f"{name} must be null or a mapping of {_listed(keys)}, got {section!r}")
    values: dict[str, float | int] = {}
    for key in keys:
        value = section[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{name}.{key} must be a number, got {value!r}")
        if key in integers and not float(value).is_integer():
            raise ValueError(f"{name}.{key} must be an integer, got {value!r}")
        values[key] = int(value) if key in integers else float(value)
    return values
