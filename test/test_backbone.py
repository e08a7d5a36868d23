"""KPConv layers and the KPConv-FPN: shapes under both presets, the influence formula, padding, gradients."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from flat_ros.config import load_config
from flat_ros.geometry.preprocess import preprocess_cloud
from flat_ros.geometry.pyramid import Pyramid, build_pyramid
from flat_ros.model.backbone import KPConvFPN
from flat_ros.model.kpconv import KPConv, KernelGeometry, kernel_influence, kernel_points, max_pool

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def room_cloud(extent: float, count: int, seed: int = 0) -> np.ndarray:
    """A floor, two walls and a box of side ``extent`` (points on surfaces, like a sensor sees them)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, extent, size=(count, 2))
    planes = rng.integers(0, 4, size=count)
    points = np.zeros((count, 3))
    for axis in range(3):
        rows = planes == axis
        free = [a for a in range(3) if a != axis]
        points[np.ix_(rows, free)] = u[rows]
    box = planes == 3
    points[box] = 0.3 * extent + 0.3 * extent * rng.uniform(size=(box.sum(), 3))
    return points


def preset_pyramid(cfg: dict, extent: float, count: int, seed: int = 0) -> Pyramid:
    pre = cfg["preprocessing"]
    cloud = preprocess_cloud(room_cloud(extent, count, seed), pre["voxel_size"], pre["max_points"])
    return build_pyramid(cloud, pre["voxel_size"], pre["num_stages"], pre["radius_factor"], pre["neighbor_limits"])


@pytest.fixture(scope="module")
def indoor() -> tuple[dict, Pyramid]:
    cfg = load_config("indoor")
    return cfg, preset_pyramid(cfg, extent=1.2, count=2500)


def build(cfg: dict, decoder_input_dim: int) -> KPConvFPN:
    torch.manual_seed(0)
    return KPConvFPN(cfg["backbone"], cfg["preprocessing"], decoder_input_dim)


@pytest.mark.parametrize("preset, extent, count", [("indoor", 1.2, 2500), ("outdoor", 30.0, 1500),
                                                   ("indoor_paper", 1.2, 2500), ("outdoor_paper", 30.0, 1500)])
def test_shapes_for_presets(preset: str, extent: float, count: int) -> None:
    cfg = load_config(preset)
    pyramid = preset_pyramid(cfg, extent, count)
    hidden = cfg["transformer"]["hidden_dim"]
    model = build(cfg, hidden + 1).eval()
    stages = cfg["preprocessing"]["num_stages"]
    init, coarse = cfg["backbone"]["init_dim"], cfg["backbone"]["coarse_dim"]
    with torch.inference_mode():
        encoded = model.encode(torch.ones(len(pyramid.points[0]), cfg["backbone"]["input_dim"]), pyramid)
        superpoints = len(pyramid.points[-1])
        assert superpoints > 3
        feats, scores = model.decode(torch.randn(superpoints, hidden + 1), encoded, pyramid)
    expected = [(len(pyramid.points[s]), init * 2 ** (s + 1)) for s in range(stages - 1)]
    assert [tuple(f.shape) for f in encoded] == expected + [(superpoints, coarse)]
    fine = len(pyramid.points[cfg["backbone"]["fine_stage"]])
    assert feats.shape == (fine, cfg["backbone"]["fine_dim"]) and scores.shape == (fine,)
    assert torch.isfinite(feats).all() and ((scores >= 0) & (scores <= 1)).all()
    assert feats.std() > 0 and all(f.std() > 0 for f in encoded)


def test_kernel_layout() -> None:
    kernel = kernel_points(15, 0.3)
    assert kernel.shape == (15, 3)
    torch.testing.assert_close(kernel[0], torch.zeros(3))
    torch.testing.assert_close(kernel[1:].norm(dim=1), torch.full((14,), 0.2))
    spacing = torch.cdist(kernel[1:], kernel[1:]) + torch.eye(14)
    assert spacing.min() > 0.4 * 0.2     # evenly spread: no two shell points bunched together
    assert torch.equal(kernel, kernel_points(15, 0.3))
    with pytest.raises(ValueError, match="kernel_size"):
        kernel_points(1, 0.3)


def test_influence_matches_hand_computation() -> None:
    kernel = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])
    query = torch.tensor([[0.0, 0.0, 0.01]])                 # near the origin, where the padding row's zeros lie
    support = torch.tensor([[0.03, 0.0, 0.01], [0.0, -0.08, 0.05], [0.2, 0.2, 0.21]])
    neighbors = torch.tensor([[0, 1, 2, 3]])                 # 3 = padding
    sigma = 0.08
    influence = kernel_influence(query, support, neighbors, kernel, sigma)
    assert influence.shape == (1, 3, 4)
    expected = torch.zeros(3, 4)
    for k in range(3):
        for h in range(3):
            distance = float(torch.linalg.norm(support[h] - query[0] - kernel[k]))
            expected[k, h] = max(0.0, 1.0 - distance / sigma)
    torch.testing.assert_close(influence[0], expected)
    assert expected[0, 0] == pytest.approx(1 - 0.03 / 0.08, abs=1e-5)
    assert expected[1, 0] == pytest.approx(1 - 0.07 / 0.08, abs=1e-5)
    assert (expected[:, 2] == 0).all() and (influence[0, :, 3] == 0).all()


def test_kpconv_output_matches_formula() -> None:
    torch.manual_seed(1)
    kernel = kernel_points(15, 0.1)
    support = torch.rand(6, 3) * 0.1
    query = support[:2]
    neighbors = torch.tensor([[0, 1, 2, 3, 6], [1, 4, 5, 6, 6]])
    feats = torch.randn(6, 4)
    conv = KPConv(4, 5, 15)
    out = conv(feats, KernelGeometry.build(query, support, neighbors, kernel, 0.08))
    for q in range(2):
        real = [h for h in neighbors[q].tolist() if h < 6]
        total = torch.zeros(5)
        for k in range(15):
            for h in real:
                weight = max(0.0, 1.0 - float(torch.linalg.norm(support[h] - query[q] - kernel[k])) / 0.08)
                total += weight * feats[h] @ conv.weight[k]
        torch.testing.assert_close(out[q], total / len(real), atol=1e-5, rtol=1e-4)


def test_max_pool_ignores_padding_even_for_negative_features() -> None:
    feats = -torch.rand(5, 3) - 1.0
    neighbors = torch.tensor([[0, 2, 5, 5], [4, 5, 5, 5]])
    pooled = max_pool(feats, neighbors)
    torch.testing.assert_close(pooled, torch.stack([feats[[0, 2]].max(0).values, feats[4]]))
    assert torch.equal(max_pool(feats, torch.tensor([[5, 5]])), torch.zeros(1, 3))


def with_extra_padding(pyramid: Pyramid, extra: int, seed: int) -> Pyramid:
    """The same pyramid with ``extra`` padding columns per list and the columns of every row shuffled."""
    generator = torch.Generator().manual_seed(seed)

    def pad(index: torch.Tensor, size: int) -> torch.Tensor:
        wide = torch.cat([index, torch.full((index.shape[0], extra), size)], dim=1)
        order = torch.argsort(torch.rand(wide.shape, generator=generator), dim=1)
        return torch.gather(wide, 1, order)

    sizes = [len(p) for p in pyramid.points]
    return Pyramid(points=pyramid.points,
                   neighbors=[pad(n, sizes[s]) for s, n in enumerate(pyramid.neighbors)],
                   subsampling=[pad(n, sizes[s]) for s, n in enumerate(pyramid.subsampling)],
                   upsampling=pyramid.upsampling)


def test_padding_never_contributes(indoor: tuple[dict, Pyramid]) -> None:
    cfg, pyramid = indoor
    model = build(cfg, 9).eval()
    ones = torch.ones(len(pyramid.points[0]), 1)
    coarse = torch.randn(len(pyramid.points[-1]), 9)
    with torch.inference_mode():
        reference = model.encode(ones, pyramid)
        padded = with_extra_padding(pyramid, extra=7, seed=3)
        changed = model.encode(ones, padded)
        for left, right in zip(reference, changed):
            torch.testing.assert_close(left, right, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(model.decode(coarse, reference, pyramid)[0],
                                   model.decode(coarse, changed, padded)[0], atol=1e-4, rtol=1e-4)
        # a real neighbour turned into padding does change the result: the test can see padding mistakes
        cut = Pyramid(pyramid.points, [n.clone() for n in pyramid.neighbors], pyramid.subsampling,
                      pyramid.upsampling)
        cut.neighbors[0][:, 1:] = len(pyramid.points[0])
        assert not torch.allclose(model.encode(ones, cut)[0], reference[0], atol=1e-3)


def test_gradients_reach_every_parameter(indoor: tuple[dict, Pyramid]) -> None:
    cfg, pyramid = indoor
    coarse_dim = cfg["backbone"]["coarse_dim"]
    model = build(cfg, coarse_dim + 1).train()
    encoded = model.encode(torch.ones(len(pyramid.points[0]), 1), pyramid)
    superpoints = encoded[-1]
    coarse = torch.cat([superpoints, torch.ones(len(superpoints), 1)], dim=1)
    feats, scores = model.decode(coarse, encoded, pyramid)
    generator = torch.Generator().manual_seed(0)
    loss = ((feats * torch.randn(feats.shape, generator=generator)).sum()
            + (scores * torch.randn(scores.shape, generator=generator)).sum())
    loss.backward()
    silent = [name for name, p in model.named_parameters() if p.grad is None or not (p.grad.abs() > 0).any()]
    assert not silent, f"no gradient reaches {silent}"


def test_single_point_cloud_gives_finite_output(indoor: tuple[dict, Pyramid]) -> None:
    cfg, _ = indoor
    pre = cfg["preprocessing"]
    pyramid = build_pyramid(np.array([[0.5, 0.5, 0.5]]), pre["voxel_size"], pre["num_stages"],
                            pre["radius_factor"], pre["neighbor_limits"])
    model = build(cfg, 9).eval()
    with torch.inference_mode():
        encoded = model.encode(torch.ones(1, 1), pyramid)
        feats, scores = model.decode(torch.randn(1, 9), encoded, pyramid)
    assert feats.shape == (1, cfg["backbone"]["fine_dim"]) and scores.shape == (1,)
    assert all(torch.isfinite(f).all() for f in encoded) and torch.isfinite(feats).all()
    assert 0 <= float(scores) <= 1


def test_bad_configuration_and_inputs(indoor: tuple[dict, Pyramid]) -> None:
    cfg, pyramid = indoor
    with pytest.raises(ValueError, match="group_norm"):
        KPConvFPN(cfg["backbone"] | {"group_norm": 7}, cfg["preprocessing"], 9)
    stages = cfg["preprocessing"]["num_stages"]
    with pytest.raises(ValueError, match="fine_stage"):
        KPConvFPN(cfg["backbone"] | {"fine_stage": stages - 1}, cfg["preprocessing"], 9)
    model = build(cfg, 9)
    with pytest.raises(ValueError, match="encoder input"):
        model.encode(torch.ones(len(pyramid.points[0]), 2), pyramid)
    short = Pyramid(pyramid.points[:-1], pyramid.neighbors[:-1], pyramid.subsampling[:-1], pyramid.upsampling[:-1])
    with pytest.raises(ValueError, match=f"{stages}-stage pyramid"):
        model.encode(torch.ones(len(pyramid.points[0]), 1), short)
    with torch.inference_mode():
        encoded = model.encode(torch.ones(len(pyramid.points[0]), 1), pyramid)
        with pytest.raises(ValueError, match="decoder input"):
            model.decode(torch.ones(len(pyramid.points[-1]), 8), encoded, pyramid)
