"""Validation during training: the registration metrics of the network on held-out pairs, through the same
estimator the registrar uses (so a validation recall is what users will get)."""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from flat_ros.evaluation.metrics import (feature_matching_recall, inlier_ratio, protocol_for_category,
                                         registration_rmse, rre_deg, rte)
from flat_ros.model.flat import FLAT
from flat_ros.registration.estimation import estimate_transform
from flat_ros.registration.result import Correspondences
from flat_ros.training.samples import to_device


@torch.no_grad()
def evaluate_sample(model: FLAT, cfg: dict[str, Any], sample: dict[str, Any]) -> dict[str, float]:
    """Inlier ratio, errors and success of one prepared sample (the model is put in eval mode)."""
    model.eval()
    out = model(sample["source"], sample["target"])
    T_gt = sample["T_target_source"].double().cpu().numpy()
    protocol = protocol_for_category(sample["category"])
    corr = Correspondences(out.corr_source.double().cpu().numpy(), out.corr_target.double().cpu().numpy(),
                           out.corr_scores.double().cpu().numpy())
    ratio = inlier_ratio(corr.source, corr.target, T_gt, protocol.inlier_threshold) if len(corr) else 0.0
    estimate = estimate_transform(corr, out.corr_patch.cpu().numpy(), cfg["estimation"])
    T_est = estimate[0] if estimate is not None else np.eye(4)
    source = sample["source"].points[0].double().cpu().numpy()
    errors = (rre_deg(T_est, T_gt), rte(T_est, T_gt), registration_rmse(T_est, T_gt, source))
    return {"inlier_ratio": ratio, "rre": errors[0], "rte": errors[1], "rmse": errors[2],
            "success": float(estimate is not None and protocol.success(*errors))}


def validate(model: FLAT, cfg: dict[str, Any], samples: Sequence[dict[str, Any]],
             device: torch.device) -> dict[str, float]:
    """Mean inlier ratio, feature-matching recall, registration recall and median errors over ``samples``."""
    was_training = model.training
    rows = [evaluate_sample(model, cfg, to_device(samples[i], device)) for i in range(len(samples))]
    model.train(was_training)
    return {"inlier_ratio": float(np.mean([r["inlier_ratio"] for r in rows])),
            "feature_matching_recall": feature_matching_recall([r["inlier_ratio"] for r in rows]),
            "registration_recall": float(np.mean([r["success"] for r in rows])),
            "median_rre": float(np.median([r["rre"] for r in rows])),
            "median_rte": float(np.median([r["rte"] for r in rows]))}
