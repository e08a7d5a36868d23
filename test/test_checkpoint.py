"""Weights files (flat_ros.model.checkpoint): a save/load round trip reproduces the network's outputs exactly, and
every unusable file (missing, truncated, not ours, another version, another architecture, tensors that do not fit)
is a CheckpointError that names the file and the problem. Loading never unpickles: a pickle that would run code
when unpickled is refused without running it.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from flat_ros.config import load_config
from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.geometry.pyramid import Pyramid, build_pyramid
from flat_ros.model.checkpoint import FORMAT, CheckpointError, load_weights, read_metadata, save_weights
from flat_ros.model.flat import FLAT
from flat_ros.registration.flat_registrar import UNTRAINED_WARNING, FlatRegistrar
from synthetic_clouds import room

OVERRIDES = {"preprocessing": {"max_points": 600}, "weights": None}
PROVENANCE = {"run": "test_checkpoint", "steps": 0}


pytestmark = pytest.mark.usefixtures("single_torch_thread")


@pytest.fixture(scope="module")
def cfg() -> dict[str, Any]:
    return load_config("indoor", OVERRIDES)


def seeded_model(cfg: dict[str, Any], seed: int) -> FLAT:
    torch.manual_seed(seed)
    return FLAT(cfg).eval()


@pytest.fixture(scope="module")
def saved(tmp_path_factory, cfg) -> tuple[Path, FLAT]:
    """A weights file written from a seeded model, and that model."""
    model = seeded_model(cfg, 1)
    path = tmp_path_factory.mktemp("weights") / "flat.safetensors"
    save_weights(path, model, cfg, PROVENANCE)
    return path, model


def pyramid_of(points: np.ndarray, cfg: dict[str, Any]) -> Pyramid:
    pre = cfg["preprocessing"]
    cloud = preprocess_cloud(points, float(pre["voxel_size"]), int(pre["max_points"]), None, seed=0)
    return build_pyramid(cloud, float(pre["voxel_size"]), int(pre["num_stages"]), float(pre["radius_factor"]),
                         list(pre["neighbor_limits"]))


def outputs(model: FLAT, cfg: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The network's outputs on a fixed pair of small room clouds."""
    rng = np.random.default_rng(0)
    source, target = pyramid_of(room(rng, 3000), cfg), pyramid_of(room(rng, 3000) + 0.05, cfg)
    with torch.inference_mode():
        out = model(source, target)
    return {"coarse": out.coarse_log_assignment, "fine": out.fine_log_assignment, "corr_source": out.corr_source,
            "corr_target": out.corr_target, "corr_scores": out.corr_scores,
            "overlap": out.source.fine_overlap}


def test_round_trip_reproduces_the_outputs_exactly(saved, cfg):
    path, original = saved
    reloaded = seeded_model(cfg, 2)                       # different initial weights ...
    assert not torch.equal(reloaded.transformer.input_proj.weight, original.transformer.input_proj.weight)
    meta = load_weights(path, reloaded, cfg)              # ... replaced by the file's
    assert meta["provenance"] == PROVENANCE and meta["preset"] == "indoor"
    own, theirs = original.state_dict(), reloaded.state_dict()
    assert own.keys() == theirs.keys()
    for name in own:
        assert torch.equal(own[name], theirs[name]), name
    expected, got = outputs(original, cfg), outputs(reloaded, cfg)
    assert expected["corr_source"].shape[0] > 0
    for name in expected:
        assert torch.equal(expected[name], got[name]), name


def test_registrar_with_weights_is_trained_and_reproducible(saved):
    path, _ = saved
    rng = np.random.default_rng(4)
    source, target = room(rng, 3000), room(rng, 3000)
    results = []
    for seed in (5, 6):                                   # the global seed at construction must not matter
        torch.manual_seed(seed)
        registrar = FlatRegistrar("indoor", weights=path, device="cpu", overrides=OVERRIDES)
        assert registrar.trained and registrar.weights_metadata["provenance"] == PROVENANCE
        results.append(registrar.register(source, target))
    for result in results:
        assert UNTRAINED_WARNING not in result.warnings
    np.testing.assert_array_equal(results[0].T_learned, results[1].T_learned)
    # the preset's ICP refinement sums over open3d's threads, in whatever order they finish: equal to rounding
    np.testing.assert_allclose(results[0].T_target_source, results[1].T_target_source, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(results[0].correspondences.source, results[1].correspondences.source)
    np.testing.assert_array_equal(results[0].correspondences.scores, results[1].correspondences.scores)


def test_runtime_keys_may_differ_from_the_training_configuration(saved):
    path, _ = saved
    cfg = load_config("indoor", {"preprocessing": {"max_points": 900, "min_points": 50},
                                 "coarse_matching": {"tau_c": 0.3}, "weights": None})
    load_weights(path, FLAT(cfg), cfg)


def assert_refused(path: Path, cfg: dict[str, Any], *problem: str) -> None:
    """Loading ``path`` (directly and through FlatRegistrar) is a CheckpointError naming the file and ``problem``."""
    with pytest.raises(CheckpointError) as raised:
        load_weights(path, FLAT(cfg), cfg)
    message = str(raised.value)
    assert str(path) in message
    for words in problem:
        assert words in message, message
    with pytest.raises(CheckpointError, match="weights file"):
        FlatRegistrar("indoor", weights=path, device="cpu", overrides=OVERRIDES)


def test_missing_file(tmp_path, cfg):
    assert_refused(tmp_path / "absent.safetensors", cfg, "does not exist")


@pytest.mark.parametrize("keep", [0, 5, 100, 0.5, 0.999])
def test_truncated_file(saved, tmp_path, cfg, keep):
    path, _ = saved
    data = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[:keep if isinstance(keep, int) else int(len(data) * keep)])
    assert_refused(cut, cfg, "is truncated")


def test_safetensors_file_that_is_not_flat_ros(tmp_path, cfg):
    path = tmp_path / "other.safetensors"
    save_file({"weight": torch.zeros(3, 3)}, str(path), metadata={"format": "pt"})
    assert_refused(path, cfg, "is not a flat_ros weights file", "'pt'")


def test_other_version(tmp_path, cfg):
    path = tmp_path / "future.safetensors"
    save_file({"weight": torch.zeros(1)}, str(path), metadata={"format": FORMAT, "version": "99"})
    assert_refused(path, cfg, "version 99")


@pytest.mark.parametrize("architecture,problem", [(None, "no architecture metadata"),
                                                  ("{not json", "not valid JSON"), ("[1, 2]", "not a JSON object")])
def test_flat_ros_file_with_broken_metadata(tmp_path, cfg, architecture, problem):
    path = tmp_path / "broken.safetensors"
    metadata = {"format": FORMAT, "version": "1", **({} if architecture is None else {"architecture": architecture})}
    save_file({"weight": torch.zeros(1)}, str(path), metadata=metadata)
    assert_refused(path, cfg, problem)


def test_file_from_a_different_architecture(tmp_path, cfg):
    other_cfg = load_config("indoor", {**OVERRIDES, "transformer": {"hidden_dim": 64}})
    path = tmp_path / "narrow.safetensors"
    save_weights(path, seeded_model(other_cfg, 0), other_cfg)
    assert read_metadata(path)["architecture"]["transformer"]["hidden_dim"] == 64
    assert_refused(path, cfg, "different configuration", "transformer.hidden_dim: file 64 != preset 128")


def test_file_written_before_angle_neighbors_existed(tmp_path, cfg):
    # Such files were trained with the cross angles over all num_neighbors: they load where the preset says so.
    path = tmp_path / "older.safetensors"
    model = seeded_model(cfg, 0)
    save_weights(path, model, cfg)
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata()
    arch = json.loads(metadata["architecture"])
    del arch["cross_geometry"]["angle_neighbors"]
    tensors = load_file(str(path))
    save_file(tensors, str(path), metadata={**metadata, "architecture": json.dumps(arch)})
    k = cfg["cross_geometry"]["num_neighbors"]
    assert read_metadata(path)["architecture"]["cross_geometry"]["angle_neighbors"] == k
    all_neighbours = load_config("indoor", {**OVERRIDES, "cross_geometry": {"angle_neighbors": k}})
    load_weights(path, FLAT(all_neighbours), all_neighbours)
    fewer = load_config("indoor", {**OVERRIDES, "cross_geometry": {"angle_neighbors": 2}})
    with pytest.raises(CheckpointError, match=f"cross_geometry.angle_neighbors: file {k} != preset 2"):
        load_weights(path, FLAT(fewer), fewer)


def test_tensors_that_do_not_fit_the_model(tmp_path, cfg):
    # Metadata claims the preset's architecture, but the tensors come from a narrower network.
    other_cfg = load_config("indoor", {**OVERRIDES, "backbone": {"fine_dim": 16}})
    path = tmp_path / "mislabelled.safetensors"
    save_weights(path, seeded_model(other_cfg, 0), cfg)
    assert_refused(path, cfg, "does not match the model", "shapes")


class _RunsWhenUnpickled:
    """Unpickling this object creates the file ``marker``: proof that a loader unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return open, (str(self.marker), "w")


def test_loading_never_unpickles(tmp_path, cfg):
    marker = tmp_path / "unpickled"
    bomb = tmp_path / "pickled.pt"              # a torch.save file under any name
    torch.save({"transformer.log_alpha": _RunsWhenUnpickled(marker)}, bomb)
    assert_refused(bomb, cfg, "not a readable safetensors file")
    assert not marker.exists()
    # The file is live: an unpickling loader would have run it (this is the failure the test guards against).
    torch.load(bomb, weights_only=False)
    assert marker.exists()


def test_saved_metadata_is_plain_json(saved):
    path, _ = saved
    meta = read_metadata(path)
    assert set(meta) == {"preset", "architecture", "provenance"}
    json.dumps(meta)
    assert "max_points" not in meta["architecture"]["preprocessing"]   # runtime keys are not part of it
