"""Build a registrar by name, so the node, the CLI and the evaluation tools choose methods the same way."""
from __future__ import annotations

from typing import Any

from flat_ros.registration.result import Registrar

METHODS = ("flat", "fpfh_ransac", "icp")


def build_registrar(method: str = "flat", preset: str = "indoor", weights: str | None = None,
                    device: str = "auto", refine: str | None = None, **options: Any) -> Registrar:
    """A registrar for ``method`` ('flat', 'fpfh_ransac' or 'icp' from identity), configured from ``preset``.

    ``fpfh_ransac`` takes its voxel size from ``options['voxel_size']``, else 5 cm indoor / 0.5 m outdoor; the
    classical baselines have no refinement stage, so ``refine`` other than 'none' is an error for them (None: FLAT
    takes the preset's ``refinement.method``).
    """
    if method != "flat" and refine not in (None, "none"):
        raise ValueError(f"refinement '{refine}' is only available with method 'flat' ('{method}' has none)")
    if method == "fpfh_ransac":
        from flat_ros.registration.baseline import FpfhRansacRegistrar
        voxel = options.pop("voxel_size", 0.05 if preset.startswith("indoor") else 0.5)
        return FpfhRansacRegistrar(voxel_size=voxel, **options)
    if method == "icp":
        from flat_ros.registration.icp_baseline import IcpRegistrar
        return IcpRegistrar(preset)
    if method == "flat":
        from flat_ros.registration.flat_registrar import FlatRegistrar
        return FlatRegistrar(preset=preset, weights=weights, device=device, refine=refine, **options)
    raise ValueError(f"unknown registration method '{method}'; choose one of {', '.join(METHODS)}")
