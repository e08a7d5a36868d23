"""The documented parameters are the declared ones: README table, shipped YAML and descriptors agree."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from flat_ros.ros import parameters
from flat_ros.ros.parameters import SPECS, markdown_table

REPO = Path(__file__).resolve().parents[1]
START, END = "<!-- node-parameters:start -->", "<!-- node-parameters:end -->"


def test_readme_parameter_table_matches_the_descriptors() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert START in readme and END in readme, f"README.md lacks the {START} ... {END} section"
    section = readme.split(START, 1)[1].split(END, 1)[0]
    assert section.strip() == markdown_table().strip(), (
        "README parameter table is out of date; regenerate it with "
        "python -c 'from flat_ros.ros.parameters import markdown_table; print(markdown_table())'")


def test_shipped_yaml_sets_every_parameter_with_its_type_and_default() -> None:
    document = yaml.safe_load((REPO / "config" / "flat_node.yaml").read_text(encoding="utf-8"))
    assert list(document) == ["/**"], "parameters must sit in the /** wildcard section"
    values = document["/**"]["ros__parameters"]
    assert set(values) == {spec.name for spec in SPECS}
    for spec in SPECS:
        assert type(values[spec.name]) is type(spec.default), spec.name
        assert values[spec.name] == spec.default, spec.name
    assert parameters.structural_problems(values) == []


@pytest.mark.parametrize("spec", SPECS, ids=lambda spec: spec.name)
def test_descriptor_describes_and_bounds_each_parameter(spec: parameters.ParamSpec) -> None:
    descriptor = spec.descriptor()
    assert spec.description and descriptor.description.startswith(spec.description)
    assert descriptor.read_only == (not spec.live)
    if descriptor.floating_point_range:
        bounds = descriptor.floating_point_range[0]
        assert bounds.from_value <= spec.default <= bounds.to_value
    if descriptor.integer_range:
        bounds = descriptor.integer_range[0]
        assert bounds.from_value <= spec.default <= bounds.to_value
    if spec.choices:
        assert spec.default in spec.choices


def test_registrar_arguments_follow_the_parameters() -> None:
    values = {spec.name: spec.default for spec in SPECS}
    assert parameters.registrar_kwargs(values) == {"method": "flat", "preset": "indoor", "weights": None,
                                                   "device": "auto", "refine": None}   # None: the preset's
    assert parameters.registrar_kwargs({**values, "refinement": "kiss_icp"})["refine"] == "kiss_icp"
    tuned = {**values, "voxel_size": 0.3, "tau_c": 0.2, "range_crop_min": 1.0, "range_crop_max": 50.0,
             "estimator": "ransac", "heading_search_below_confidence": 0.0}
    assert parameters.registrar_kwargs(tuned)["overrides"] == {
        "preprocessing": {"voxel_size": 0.3, "range_crop": [1.0, 50.0]}, "coarse_matching": {"tau_c": 0.2},
        "estimation": {"method": "ransac"}, "heading_search": {"below_confidence": 0.0}}
    baseline = {**tuned, "method": "fpfh_ransac"}
    assert parameters.registrar_kwargs(baseline)["voxel_size"] == 0.3
    assert "overrides" not in parameters.registrar_kwargs(baseline)
    ignored = {"tau_c", "range_crop_max", "estimator", "heading_search_below_confidence"}
    assert set(parameters.flat_only_settings(baseline)) == ignored
