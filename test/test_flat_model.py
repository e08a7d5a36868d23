"""Integration tests of the assembled FLAT network with its training objective (paper losses L_C + L_F plus the
overlap term): every learnable parameter is reached by the loss, and the model can fit one synthetic pair, the
proof that network, targets and losses together can learn.

The component modules (backbone, transformer, matching, estimation) have their own unit tests; these run the whole
model on tiny simulator clouds (``preprocessing.max_points`` capped) on one CPU thread.
"""
from __future__ import annotations

import statistics
from typing import Any

import pytest
import torch

from flat_ros.config import load_config
from flat_ros.model.flat import FLAT
from flat_ros.training.objective import TrainingObjective
from flat_ros.training.samples import PreparedPairs, _simulator

#: The training section for the objective: few fine patch pairs keep a CPU step short.
TRAINING = {"num_fine_pairs": 16, "min_pair_overlap": 0.1}
#: The simulator pair both tests use (seed and overlap range as in the lead's overfitting runs).
PAIR_SEED, OVERLAP_RANGE = 5, (0.5, 0.9)
#: Overfitting run: Adam steps and learning rate. Measured (300 points, 1 thread): the matching loss L_C + L_F fell
#: from 18.0 to 1.3 (14x) and L_C alone from 5.1 to 1.0 (5x) by step 40; the live inlier ratio rose from 0 to ~0.5.
OVERFIT_STEPS, OVERFIT_LR = 50, 1e-3


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def prepared_sample(max_points: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """The indoor preset capped at ``max_points`` and one prepared (pyramids + ground truth) simulator pair."""
    cfg = load_config("indoor", {"preprocessing": {"max_points": max_points}, "weights": None})
    pairs = PreparedPairs(_simulator("indoor", PAIR_SEED, OVERLAP_RANGE), 1, cfg, "indoor", augment=False, seed=0)
    return cfg, pairs[0]


def objective_for(cfg: dict[str, Any]) -> TrainingObjective:
    """A freshly initialised (seeded) FLAT inside its training objective."""
    torch.manual_seed(0)
    return TrainingObjective(FLAT(cfg), cfg, TRAINING)


def test_every_learnable_parameter_receives_a_gradient():
    cfg, sample = prepared_sample(600)
    objective = objective_for(cfg)
    terms = objective(sample)
    assert torch.isfinite(terms["loss"])
    terms["loss"].backward()

    named = dict(objective.named_parameters())
    learnable = {name: p for name, p in named.items() if p.requires_grad}
    without = [name for name, p in learnable.items()
               if p.grad is None or not torch.isfinite(p.grad).all() or not p.grad.abs().sum() > 0]
    assert not without, f"parameters without a nonzero finite gradient: {without}"

    # The learnable scalars of the paper and of the losses are among them (looked up by attribute, so a renamed or
    # dropped parameter fails here rather than silently leaving the list).
    model = objective.model
    scalars = {"alpha": model.transformer.log_alpha,
               "sigma_rho": model.transformer.cross_embedding.log_sigma_rho,
               "sigma_theta": model.transformer.cross_embedding.log_sigma_theta,
               "circle scale omega": objective.loss.circle_scale.rho,
               "coarse temperature": model.coarse_matcher.log_temperature,
               "coarse dustbin": model.coarse_matcher.sinkhorn.dustbin}
    for label, parameter in scalars.items():
        assert parameter.requires_grad, label
        assert parameter.grad is not None and float(parameter.grad.abs()) > 0, label

    # The fine-matching dustbin is frozen on purpose (no loss term looks at the fine assignment), and it is the
    # only parameter that is.
    dustbin = model.fine_matcher.sinkhorn.dustbin
    assert not dustbin.requires_grad and dustbin.grad is None
    frozen = [name for name, p in named.items() if not p.requires_grad]
    assert frozen == ["model.fine_matcher.sinkhorn.dustbin"]


def test_model_overfits_one_synthetic_pair():
    cfg, sample = prepared_sample(300)
    objective = objective_for(cfg)
    optimizer = torch.optim.Adam([p for p in objective.parameters() if p.requires_grad], lr=OVERFIT_LR)
    coarse, matching, inlier_ratio = [], [], []
    for _ in range(OVERFIT_STEPS):
        terms = objective(sample)
        optimizer.zero_grad()
        terms["loss"].backward()
        optimizer.step()
        coarse.append(terms["coarse"].item())
        matching.append((terms["coarse"] + terms["fine"]).item())
        inlier_ratio.append(terms["inlier_ratio"].item())

    # Mean of the last five steps, so one noisy step neither passes nor fails the test.
    final_matching = statistics.mean(matching[-5:])
    final_coarse = statistics.mean(coarse[-5:])
    assert final_matching < matching[0] / 5.0, f"L_C + L_F fell only from {matching[0]:.3f} to {final_matching:.3f}"
    assert final_coarse < coarse[0] / 2.5, f"L_C fell only from {coarse[0]:.3f} to {final_coarse:.3f}"
    # The network's own predicted correspondences (no ground truth in the selection) become mostly right.
    assert inlier_ratio[0] < 0.1
    assert statistics.mean(inlier_ratio[-10:]) > 0.25, inlier_ratio[-10:]
