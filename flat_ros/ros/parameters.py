"""Every parameter of the registration node: one table that declares them, validates them and documents them.

Structural parameters (model, pairing mode, queue size, frames) are read-only once the node runs: changing them
would need a new registrar or would break the pairing state. Thresholds are live-tunable with ``ros2 param set``;
their ranges sit in the descriptors, so rclpy refuses out-of-range values before the node sees them. The README's
parameter table is generated from the same table (:func:`markdown_table`) and a test keeps the two equal.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

from flat_ros.pairing import MODES, KeyframePolicy
from flat_ros.quality import QualityThresholds
from flat_ros.registration.factory import GLOBAL_BASELINES, METHODS

Value = bool | int | float | str
REFINEMENTS = ("", "none", "kiss_icp", "open3d")
ESTIMATORS = ("", "lgr", "ransac", "seeded_ransac")
_DEVICE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


@dataclass(frozen=True)
class ParamSpec:
    """One node parameter: name, default (which fixes the type), what it does, and what values it takes."""

    name: str
    default: Value
    description: str
    group: str
    live: bool = False
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    @property
    def type_name(self) -> str:
        """The ROS parameter type, as the README shows it."""
        return {bool: "bool", int: "int", float: "double", str: "string"}[type(self.default)]

    def descriptor(self) -> ParameterDescriptor:
        """The rclpy descriptor: description, range, and read-only unless live-tunable."""
        extra = f" One of: {', '.join(repr(c) for c in self.choices)}." if self.choices else ""
        descriptor = ParameterDescriptor(description=self.description + extra, read_only=not self.live)
        if isinstance(self.default, float):
            descriptor.floating_point_range = [FloatingPointRange(from_value=float(self.low),
                                                                  to_value=float(self.high), step=0.0)]
        elif isinstance(self.default, int) and not isinstance(self.default, bool):
            descriptor.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high), step=1)]
        return descriptor

    def range_text(self) -> str:
        """Allowed values, as the README shows them."""
        if self.choices:
            return ", ".join(f"`{c}`" if c else "`''`" for c in self.choices)
        if self.low is None:
            return ""
        if isinstance(self.default, float):
            return f"[{self.low:g}, {self.high:g}]"
        return f"[{int(self.low)}, {int(self.high)}]"


def _spec(name: str, default: Value, group: str, description: str, **kw: Any) -> ParamSpec:
    return ParamSpec(name=name, default=default, description=description, group=group, **kw)


SPECS: tuple[ParamSpec, ...] = (
    # model
    _spec("method", "flat", "model", "Registration method.", choices=METHODS),
    _spec("preset", "indoor", "model", "Preset name (indoor, outdoor) or path to a preset YAML file."),
    _spec("weights", "", "model", "Weights file; empty: the preset's shipped weights."),
    _spec("device", "auto", "model", "Inference device: auto (CUDA when available), cpu, cuda or cuda:N."),
    _spec("refinement", "", "model", "ICP refinement after the learned estimate (flat); empty: the preset's.",
          choices=REFINEMENTS),
    # preprocessing
    _spec("voxel_size", 0.0, "preprocessing", "Input voxel size (m); 0: the preset's.", low=0.0, high=10.0),
    _spec("max_points", 0, "preprocessing", "Cap on points after voxelisation (flat); 0: the preset's.",
          low=0, high=10_000_000),
    _spec("range_crop_min", 0.0, "preprocessing", "Drop points closer than this to the sensor (m, flat; used "
          "when range_crop_max > 0).", low=0.0, high=1000.0),
    _spec("range_crop_max", 0.0, "preprocessing", "Drop points farther than this (m, flat); 0: the preset's crop.",
          low=0.0, high=1000.0),
    # matching and estimation
    _spec("tau_c", -1.0, "matching", "Coarse match score threshold (flat); -1: the preset's.", low=-1.0, high=1.0),
    _spec("max_correspondences", 0, "matching", "Cap on coarse correspondences (flat); 0: the preset's.",
          low=0, high=100_000),
    _spec("estimator", "", "estimation", "Transform estimator (flat); empty: the preset's.", choices=ESTIMATORS),
    _spec("heading_search_below_confidence", -1.0, "estimation", "Heading search switch (flat): when the default "
          "gate rejects the first estimate (without a calibration: when its confidence is below this), weigh "
          "the heading search's candidates (shipped presets 0.03); 0: off, -1: the preset's.",
          low=-1.0, high=1.0),
    _spec("time_budget_s", -1.0, "estimation", "Seconds per pair after which the heading search adds no candidate "
          "and returns the best answer so far (flat); 0: the first estimate, -1: the preset's.",
          low=-1.0, high=3600.0),
    # input admission
    _spec("min_points", 50, "input", "Clouds with fewer finite points are dropped (too_few_points).", live=True,
          low=1, high=1_000_000),
    _spec("max_input_points", 200_000, "input", "Larger clouds are randomly subsampled to this many points "
          "(counted as capped); 0: no cap.", live=True, low=0, high=100_000_000),
    _spec("input_silence_timeout", 10.0, "input", "Warn (/diagnostics, log once) when an input has a matched "
          "publisher but no sample for this long (s): large clouds lost in transport; 0: off.", live=True,
          low=0.0, high=3600.0),
    # pairing
    _spec("mode", "pair", "pairing", "How clouds are paired.", choices=MODES),
    _spec("sync_tolerance", 0.05, "pairing", "Largest source/target stamp difference of a pair (s, pair mode).",
          live=True, low=0.0, high=3600.0),
    _spec("queue_size", 5, "pairing", "Length of each waiting queue; when full the oldest entry is dropped.",
          low=1, high=1000),
    _spec("keyframe_distance", 1.0, "pairing", "New keyframe after this translation (m, sequential); 0: off.",
          live=True, low=0.0, high=10_000.0),
    _spec("keyframe_angle_deg", 10.0, "pairing", "New keyframe after this rotation (deg, sequential); 0: off.",
          live=True, low=0.0, high=180.0),
    _spec("keyframe_count", 10, "pairing", "New keyframe after this many scans (sequential); 0: off. All three "
          "off: every scan is a keyframe.", live=True, low=0, high=1_000_000),
    # acceptance
    _spec("min_p_correct", -1.0, "acceptance", "Default gate: publish as accepted only when the calibrated "
          "probability of being right is at least this (flat, with a calibration next to the weights); -1: the "
          "preset's (the calibration's choice), 0: off.", live=True, low=-1.0, high=1.0),
    _spec("min_inliers", 10, "acceptance", "Reject results with fewer inlier correspondences.", live=True,
          low=0, high=1_000_000),
    _spec("min_inlier_ratio", 0.0, "acceptance", "Reject results with a lower inlier ratio.", live=True,
          low=0.0, high=1.0),
    _spec("max_rmse", 0.0, "acceptance", "Reject results with a larger inlier RMSE (m); 0: off.", live=True,
          low=0.0, high=100.0),
    _spec("min_confidence", 0.0, "acceptance", "Reject results with a lower confidence.", live=True,
          low=0.0, high=1.0),
    _spec("min_fitness", 0.0, "acceptance", "Reject refined results with a lower ICP fitness.", live=True,
          low=0.0, high=1.0),
    _spec("max_icp_translation", 0.0, "acceptance", "Reject when ICP moved the learned estimate farther (m); 0: off.",
          live=True, low=0.0, high=1000.0),
    _spec("max_icp_rotation_deg", 0.0, "acceptance", "Reject when ICP turned the learned estimate more (deg); "
          "0: off.", live=True, low=0.0, high=180.0),
    _spec("reject_degenerate", True, "acceptance", "Reject results whose inliers are collinear or coincide.",
          live=True),
    # frames
    _spec("source_frame", "", "frames", "Expected frame of source clouds; empty: any (others are dropped)."),
    _spec("target_frame", "", "frames", "Expected frame of target clouds; empty: any (others are dropped)."),
    _spec("odom_frame", "odom", "frames", "Frame of the accumulated pose (sequential mode)."),
    _spec("publish_tf", False, "frames", "Also broadcast ~/transform on /tf (needs tf2_ros)."),
    # outputs
    _spec("publish_rejected", False, "outputs", "Publish poses of rejected results too (the verdict says so).",
          live=True),
    _spec("max_marker_lines", 500, "outputs", "Most correspondence lines drawn in ~/markers.", live=True,
          low=0, high=100_000),
    _spec("diagnostics_period", 1.0, "outputs", "Period of /diagnostics (s, ROS time).", low=0.05, high=3600.0),
)
SPEC_BY_NAME = {spec.name: spec for spec in SPECS}


def declare(node: Any) -> dict[str, Value]:
    """Declare every parameter on ``node``; return the values, or raise ValueError naming the bad ones."""
    values: dict[str, Value] = {}
    for spec in SPECS:
        try:
            values[spec.name] = node.declare_parameter(spec.name, spec.default, spec.descriptor()).value
        except (InvalidParameterValueException, InvalidParameterTypeException) as error:
            raise ValueError(f"parameter '{spec.name}' ({spec.type_name}, allowed {spec.range_text() or 'any'}): "
                             f"{error}") from None
    problems = structural_problems(values)
    if problems:
        raise ValueError("invalid node parameters: " + "; ".join(problems))
    return values


def structural_problems(values: dict[str, Value]) -> list[str]:
    """What is wrong with a full set of values (choices, device syntax, crop order), as readable sentences."""
    problems = []
    for spec in SPECS:
        value = values[spec.name]
        if spec.choices and value not in spec.choices:
            problems.append(f"{spec.name} is {value!r}, expected one of {', '.join(map(repr, spec.choices))}")
    if not _DEVICE.match(str(values["device"])):
        problems.append(f"device is {values['device']!r}, expected auto, cpu, cuda or cuda:N")
    if not values["preset"]:
        problems.append("preset must not be empty")
    if values["range_crop_max"] > 0 and values["range_crop_min"] >= values["range_crop_max"]:
        problems.append(f"range_crop_min {values['range_crop_min']} must be below range_crop_max "
                        f"{values['range_crop_max']}")
    return problems


def live_update_result(values: dict[str, Value], changes: dict[str, Value]) -> SetParametersResult:
    """Accept ``changes`` only when the thresholds and keyframe policy they produce are valid."""
    candidate = {**values, **changes}
    try:
        thresholds(candidate)
        keyframe_policy(candidate)
    except ValueError as error:
        return SetParametersResult(successful=False, reason=str(error))
    return SetParametersResult(successful=True)


def _off_if_zero(value: float) -> float:
    return float(value) if value > 0 else float("inf")


def thresholds(values: dict[str, Value]) -> QualityThresholds:
    """The acceptance thresholds the parameters describe (0 on a maximum switches it off)."""
    return QualityThresholds(min_inliers=int(values["min_inliers"]),
                             min_inlier_ratio=float(values["min_inlier_ratio"]),
                             max_rmse=_off_if_zero(values["max_rmse"]),
                             min_confidence=float(values["min_confidence"]),
                             min_fitness=float(values["min_fitness"]),
                             max_icp_translation=_off_if_zero(values["max_icp_translation"]),
                             max_icp_rotation_deg=_off_if_zero(values["max_icp_rotation_deg"]),
                             reject_degenerate=bool(values["reject_degenerate"]),
                             min_p_correct=None if values["min_p_correct"] < 0 else float(values["min_p_correct"]))


def keyframe_policy(values: dict[str, Value]) -> KeyframePolicy:
    """The sequential-mode keyframe policy the parameters describe."""
    return KeyframePolicy(distance=float(values["keyframe_distance"]),
                          angle_deg=float(values["keyframe_angle_deg"]), count=int(values["keyframe_count"]))


def registrar_kwargs(values: dict[str, Value]) -> dict[str, Any]:
    """Arguments of ``build_registrar`` for the parameters; a sentinel (0, -1, empty) keeps the preset's value."""
    kwargs: dict[str, Any] = {"method": values["method"], "preset": values["preset"],
                              "weights": values["weights"] or None, "device": values["device"],
                              "refine": values["refinement"] or None}
    if values["method"] != "flat":
        kwargs["refine"] = "none"  # the baselines have no refinement stage (flat_only_settings warns)
    if values["method"] in GLOBAL_BASELINES:
        if values["voxel_size"] > 0:
            kwargs["voxel_size"] = float(values["voxel_size"])
        return kwargs
    overrides: dict[str, dict[str, Any]] = {}

    def put(section: str, key: str, value: Any) -> None:
        overrides.setdefault(section, {})[key] = value

    if values["voxel_size"] > 0:
        put("preprocessing", "voxel_size", float(values["voxel_size"]))
    if values["max_points"] > 0:
        put("preprocessing", "max_points", int(values["max_points"]))
    if values["range_crop_max"] > 0:
        put("preprocessing", "range_crop", [float(values["range_crop_min"]), float(values["range_crop_max"])])
    if values["tau_c"] >= 0:
        put("coarse_matching", "tau_c", float(values["tau_c"]))
    if values["max_correspondences"] > 0:
        put("coarse_matching", "max_correspondences", int(values["max_correspondences"]))
    if values["estimator"]:
        put("estimation", "method", values["estimator"])
    if values["heading_search_below_confidence"] >= 0:
        put("heading_search", "below_confidence", float(values["heading_search_below_confidence"]))
    if values["time_budget_s"] >= 0:
        kwargs["time_budget_s"] = float(values["time_budget_s"])
    if overrides:
        kwargs["overrides"] = overrides
    return kwargs


def flat_only_settings(values: dict[str, Value]) -> list[str]:
    """Names of set flat-only parameters, which the baselines ignore (the node warns about them)."""
    if values["method"] == "flat":
        return []
    unset = {"max_points": 0, "range_crop_max": 0.0, "tau_c": -1.0, "max_correspondences": 0, "estimator": "",
             "heading_search_below_confidence": -1.0, "refinement": "", "weights": "", "time_budget_s": -1.0}
    return [name for name, default in unset.items() if values[name] != default]


def _yaml_text(value: Value) -> str:
    """A default as it is written in the YAML parameter file."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return f"'{value}'"
    return str(value)


def markdown_table() -> str:
    """The README's parameter table, generated from :data:`SPECS`."""
    lines = ["| Parameter | Group | Type | Default | Range / choices | Live | Description |",
             "|---|---|---|---|---|---|---|"]
    for spec in SPECS:
        lines.append(f"| `{spec.name}` | {spec.group} | {spec.type_name} | `{_yaml_text(spec.default)}` | "
                     f"{spec.range_text()} | "
                     f"{'yes' if spec.live else 'no'} | {spec.description} |")
    return "\n".join(lines) + "\n"
