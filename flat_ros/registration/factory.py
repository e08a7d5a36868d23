"""Build a registrar by name, so the node, the CLI and the evaluation tools choose methods the same way."""
from __future__ import annotations

from typing import Any

from flat_ros.config import load_config
from flat_ros.registration.result import Registrar

METHODS = ("flat", "fpfh_ransac", "kiss_matcher", "icp")
#: The classical global baselines, scored beside FLAT by ``flat-ros benchmark --baselines``.
GLOBAL_BASELINES = ("fpfh_ransac", "kiss_matcher")
#: Voxel sizes (indoor, outdoor) of the global baselines for presets without a ``baselines`` section.
_FALLBACK_VOXELS = {"fpfh_ransac": (0.05, 0.5), "kiss_matcher": (0.05, 0.3)}


def baseline_voxel_size(method: str, preset: str) -> float:
    """The voxel size of a global baseline: the preset's ``baselines.<method>.voxel_size``, else 5 cm for presets
    named indoor* and the outdoor value of ``_FALLBACK_VOXELS`` for the others."""
    settings = load_config(preset).get("baselines", {}).get(method, {})
    if "voxel_size" in settings:
        return float(settings["voxel_size"])
    indoor, outdoor = _FALLBACK_VOXELS[method]
    return indoor if preset.startswith("indoor") else outdoor


def build_registrar(method: str = "flat", preset: str = "indoor", weights: str | None = None,
                    device: str = "auto", refine: str | None = None, **options: Any) -> Registrar:
    """A registrar for ``method`` ('flat', 'fpfh_ransac', 'kiss_matcher' or 'icp' from identity), configured from
    ``preset``.

    ``fpfh_ransac`` and ``kiss_matcher`` take their voxel size from ``options['voxel_size']``, else from
    :func:`baseline_voxel_size`; the classical baselines have no refinement stage, so ``refine`` other than 'none'
    is an error for them (None: FLAT takes the preset's ``refinement.method``).
    """
    if method != "flat" and refine not in (None, "none"):
        raise ValueError(f"refinement '{refine}' is only available with method 'flat' ('{method}' has none)")
    if method in GLOBAL_BASELINES:
        voxel = options.pop("voxel_size") if "voxel_size" in options else baseline_voxel_size(method, preset)
        if method == "kiss_matcher":
            from flat_ros.registration.kiss_matcher import KissMatcherRegistrar
            return KissMatcherRegistrar(voxel_size=voxel, **options)
        from flat_ros.registration.baseline import FpfhRansacRegistrar
        return FpfhRansacRegistrar(voxel_size=voxel, **options)
    if method == "icp":
        from flat_ros.registration.icp_baseline import IcpRegistrar
        return IcpRegistrar(preset)
    if method == "flat":
        from flat_ros.registration.flat_registrar import FlatRegistrar
        return FlatRegistrar(preset=preset, weights=weights, device=device, refine=refine, **options)
    raise ValueError(f"unknown registration method '{method}'; choose one of {', '.join(METHODS)}")
