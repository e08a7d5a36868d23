"""FLAT behind the common Registrar interface: validation, preprocessing, the network, robust estimation and
optional ICP refinement (and, on answers the calibrated gate rejects, a search over further candidates), with
per-stage timings and a result that is never NaN.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from flat_ros.config import config_value, load_config, resolve_weights
from flat_ros.geometry.preprocess import cap_points, preprocess_cloud
from flat_ros.geometry.pyramid import Pyramid, build_pyramid
from flat_ros.geometry.surfaces import NORMAL_RADIUS_VOXELS, steep_surface_points
from flat_ros.geometry.transforms import rotation_error_deg
from flat_ros.model.checkpoint import load_weights
from flat_ros.model.flat import FLAT
from flat_ros.registration.bev_correlation import KEY as BEV_KEY
from flat_ros.registration.bev_correlation import support
from flat_ros.registration.calibration import (Evidence, checked_min_p_correct, distinct, gather_evidence,
                                               load_for_weights, success_protocol, tolerance_moves)
from flat_ros.registration.estimation import estimate_transform, sequential_estimates
from flat_ros.registration.factory import build_registrar
from flat_ros.registration.heading_search import (ROOM_AXIS_VIEW_MIN_TURN_DEG, Deadline, FitScorer, HeadingSearch,
                                                  SearchProgress, checked_time_budget, rotated_pyramid,
                                                  time_budget_from_config, yaw_rotation)
from flat_ros.registration.refine import refine, refinement_max_points, verification_settings
from flat_ros.registration.room_axes import KEY as ROOM_AXES_KEY
from flat_ros.registration.room_axes import AxisCandidate
from flat_ros.registration.result import COVARIANCE_CAP, Correspondences, RefinementInfo, RegistrationResult
from flat_ros.registration.validation import InvalidCloudError, clean_cloud, degeneracy
from flat_ros.utils.concurrency import PairRunner, intra_op_threads, usable_cores
from flat_ros.utils.timing import StageTimer

LOG = logging.getLogger(__name__)
UNTRAINED_WARNING = "model is UNTRAINED (no weights loaded): its transforms are meaningless"
REFINE_METHODS = ("none", "kiss_icp", "open3d")
#: Most superpoints (coarsest pyramid stage) per cloud. The transformer's memory grows with N x M: on the indoor
#: preset it added 1.3 GB at N = M = 1500, so 2000 stays inside the 3 GB target. ``max_points`` does not bound
#: this: a wide cloud (a LiDAR scan under the indoor preset: 7000 superpoints) would exhaust memory instead.
MAX_SUPERPOINTS = 2000


def select_device(device: str) -> torch.device:
    """'auto' picks CUDA when available; 'cuda' without a GPU is an error rather than a silent fallback."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA device is available")
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"unknown device '{device}' (auto, cpu, cuda)")
    return torch.device(device)


def _num_rows(points: Any) -> int:
    """Rows of an input cloud for a failure report (0 for scalars), whatever its shape."""
    shape = np.shape(points)
    return int(shape[0]) if shape else 0


def _check_superpoints(pyramid: Pyramid, name: str) -> None:
    """InvalidCloudError when the coarsest stage holds more than MAX_SUPERPOINTS points."""
    count = int(pyramid.points[-1].shape[0])
    if count > MAX_SUPERPOINTS:
        raise InvalidCloudError("too_large", f"{name} cloud spans {count} superpoints (coarsest pyramid stage), more "
                                f"than {MAX_SUPERPOINTS}: crop its range (preprocessing.range_crop) or use a preset "
                                "with a coarser voxel (outdoor for LiDAR scans)")


@dataclass
class _Estimate:
    """One heading's outcome inside ``register``: a failure reason, or the matches, the learned and final
    transforms, the refinement and the confidence (warnings collected on the way)."""

    heading_deg: float
    warnings: list[str]
    failure: str
    corr: Correspondences = field(default_factory=Correspondences.empty)
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    inlier_rmse: float = float("inf")
    T_learned: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_final: np.ndarray = field(default_factory=lambda: np.eye(4))
    refinement: RefinementInfo | None = None
    confidence: float = 0.0
    patch: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    hypothesis: int = 0   # 0: the best RANSAC consensus of its heading's matches, k: the (k+1)-th (sequential)
    scale: float = 1.0    # the scale both clouds were shown to the network at (heading search)
    predicted_overlap: float = 0.0   # the overlap head's mean score over the source superpoints of its view
    proposer: str = "flat"   # "flat", or the classical registration whose transform was refined (heading search)
    #: The calibration's evidence once computed, with the number of answers weighed when it was (answers only grow).
    evidence_cache: tuple[int, Evidence] | None = None
    #: The next RANSAC hypothesis of its matches (a rival of the evidence), once computed: it does not change when
    #: further answers are weighed, so the evidence computed again then does not run RANSAC again.
    next_hypotheses: list[np.ndarray] | None = None

    @classmethod
    def failed(cls, reason: str, heading_deg: float, warnings: list[str] | None = None) -> _Estimate:
        """A heading whose estimation (and refinement from the initial guess) failed."""
        return cls(heading_deg, list(warnings or []), reason)


@dataclass
class _Matches:
    """One network pass: the correspondences and their patch indices, the target's encoder stages (reusable for
    another view of the source at the same scale) and the overlap head's mean score over the source superpoints."""

    corr: Correspondences
    patch: np.ndarray
    target_encoding: list[torch.Tensor] | None
    predicted_overlap: float


@dataclass
class _Hypothesis:
    """A RANSAC estimate the heading search may refine: the pass it came from, the estimate (transform, inlier
    mask, RMSE), the view (heading, scale) and its rank among that view's hypotheses."""

    matches: _Matches
    estimate: tuple[np.ndarray, np.ndarray, float]
    heading_deg: float
    index: int
    scale: float
    #: Who proposed the transform: "flat" (the network's matches), the bird's-eye correlation, the room axes (the
    #: network's view of the source turned by one of their rotations) or a classical registration (by its name).
    proposer: str = "flat"


class FlatRegistrar:
    """Register clouds with FLAT. Build from a preset name (``indoor``, ``outdoor``) or a YAML path."""

    name = "flat"

    def __init__(self, preset: str = "indoor", weights: str | Path | None = None, device: str = "auto",
                 refine: str | None = None, overrides: dict[str, Any] | None = None, seed: int = 0,
                 parallel_clouds: bool | None = None, time_budget_s: float | None | str = "preset",
                 use_calibration: bool = True) -> None:
        """``refine``: the ICP refinement (None = the preset's ``refinement.method``). ``parallel_clouds``: process
        the two clouds side by side on two CPU threads, PyTorch's intra-op threads set to one meanwhile (same
        results; None = on a CPU device with at least two usable cores). ``time_budget_s``: seconds per pair after
        which the heading search adds no candidate ("preset": the preset's ``time_budget_s``; None: no limit).
        ``use_calibration``: load the calibration stored next to the weights (False: p_correct is not computed and
        the search follows the confidence alone, as ``flat-ros calibrate`` needs to fit a new one)."""
        self.cfg = load_config(preset, overrides)
        self.time_budget_s = (time_budget_from_config(self.cfg) if time_budget_s == "preset"
                              else checked_time_budget(time_budget_s))
        preset_refine = str(config_value(self.cfg["refinement"], "refinement", "method"))
        if refine is None:
            refine = preset_refine
        if refine not in REFINE_METHODS:
            raise ValueError(f"unknown refinement '{refine}'; choose one of {', '.join(REFINE_METHODS)}")
        self.refine_method = refine
        if refine != "none":   # a preset from before verification existed fails here, not on the first pair
            verification_settings(self.cfg["refinement"])
        self.heading_search = HeadingSearch.from_config(self.cfg)
        self.classical = None
        if self.heading_search.enabled and self.heading_search.classical is not None:
            try:
                voxel = self.heading_search.classical_voxel_size
                self.classical = build_registrar(self.heading_search.classical, preset,
                                                 **({} if voxel is None else {"voxel_size": voxel}))
            except ImportError as error:   # an optional dependency: the network's candidates still run
                LOG.warning("flat_ros: heading_search.classical %s is not installed (%s): the search goes on "
                            "without it", self.heading_search.classical, error)
        self.seed = seed
        self.torch_device = select_device(device)
        self.device = str(self.torch_device)
        if parallel_clouds is None:
            parallel_clouds = self.torch_device.type == "cpu" and usable_cores() >= 2
        self.runner = PairRunner(parallel=parallel_clouds)
        self.model = FLAT(self.cfg)
        path = resolve_weights(self.cfg, weights)
        self.weights_path = path
        self.weights_metadata: dict[str, Any] = {}
        if path is not None:
            self.weights_metadata = load_weights(path, self.model, self.cfg)
        else:
            LOG.warning("flat_ros: %s (preset %s)", UNTRAINED_WARNING, self.cfg["preset"])
        self.model.to(self.torch_device).eval()
        self.tolerance_moves = tolerance_moves(success_protocol(self.cfg))
        self.calibration, loaded_warning = load_for_weights(path) if use_calibration else (None, "")
        calibration_notes = [loaded_warning] if loaded_warning else []
        if self.calibration is not None and self.calibration.steep_surfaces != self.heading_search.steep_surfaces:
            counted = {True: "steep-surface points", False: "all points"}
            calibration_notes.append(
                f"the calibration's fits counted {counted[self.calibration.steep_surfaces]}, this preset's count "
                f"{counted[self.heading_search.steep_surfaces]} (heading_search.steep_surfaces): p_correct may be "
                "off; refit with flat-ros calibrate")
        if self.calibration is not None and refine != preset_refine:
            calibration_notes.append(
                f"the calibration was fitted on answers refined by the preset's '{preset_refine}', these are refined "
                f"by '{refine}': p_correct is not calibrated for them and the gate may reject right answers")
        self.calibration_warning = "; ".join(calibration_notes)
        if self.calibration_warning:
            LOG.warning("flat_ros: %s", self.calibration_warning)
        preset_gate = checked_min_p_correct(self.cfg.get("min_p_correct"))
        self.min_p_correct = (preset_gate if preset_gate is not None or self.calibration is None
                              else self.calibration.min_p_correct)

    @property
    def trained(self) -> bool:
        """True when weights were loaded."""
        return self.weights_path is not None

    @property
    def voxel_size(self) -> float:
        """The preset's input voxel (m): the unit of the search's and the calibration's distances."""
        return float(self.cfg["preprocessing"]["voxel_size"])

    def _pyramid(self, points: np.ndarray) -> Pyramid:
        pre = self.cfg["preprocessing"]
        pyramid = build_pyramid(points, self.voxel_size, int(pre["num_stages"]),
                                float(pre["radius_factor"]), list(pre["neighbor_limits"]))
        return pyramid.to(self.torch_device)

    def _prepare(self, points: np.ndarray, name: str, warnings: list[str], scale: float = 1.0) -> np.ndarray:
        """The cloud cropped and voxelised at the preset's voxel divided by ``scale`` (the heading search's scaled
        views), capped, and checked for enough points."""
        pre = self.cfg["preprocessing"]
        crop = pre.get("range_crop")
        cloud = preprocess_cloud(points, self.voxel_size / scale, None, tuple(crop) if crop else None,
                                 seed=self.seed)
        cap = pre.get("max_points")
        if cap and cloud.shape[0] > int(cap):
            warnings.append(f"{name} cloud has {cloud.shape[0]} points after voxelisation; capped at {cap}")
            cloud = cap_points(cloud, int(cap), seed=self.seed)
        if cloud.shape[0] < int(pre["min_points"]):
            raise InvalidCloudError("too_few_points", f"{name} cloud has {cloud.shape[0]} points after "
                                    f"voxelisation at {pre['voxel_size']} m, at least {pre['min_points']} needed")
        return cloud

    def cloud_pyramid(self, points: np.ndarray, name: str, warnings: list[str]) -> tuple[np.ndarray, Pyramid]:
        """One input cloud validated, voxelised and turned into its pyramid, exactly as ``register`` prepares it:
        (cleaned cloud, pyramid on the registrar's device); notes such as a point cap go to ``warnings``."""
        cloud = clean_cloud(points, name, int(self.cfg["preprocessing"]["min_points"]))
        rows = _num_rows(points)
        if len(cloud) < rows:
            warnings.append(f"{name} cloud: {rows - len(cloud)} of its {rows} points are not finite (NaN or "
                            "infinite) and were dropped")
        kind = degeneracy(cloud)
        if kind:
            raise InvalidCloudError("degenerate", f"{name} cloud is degenerate ({kind}): the relative pose is not "
                                    "observable")
        return cloud, self.scaled_pyramid(cloud, name, warnings)

    def scaled_pyramid(self, cloud: np.ndarray, name: str, warnings: list[str], scale: float = 1.0) -> Pyramid:
        """The pyramid of a cleaned cloud as the network sees it scaled by ``scale``: voxelised at the preset's
        voxel over ``scale``, then scaled, so that its points lie a voxel apart as at scale 1 (InvalidCloudError
        when too few points or too many superpoints remain)."""
        prepared = self._prepare(cloud, name, warnings, scale)
        pyramid = self._pyramid(prepared if scale == 1.0 else prepared * np.float32(scale))
        _check_superpoints(pyramid, name)
        return pyramid

    def _failure(self, reason: str, timer: StageTimer, warnings: list[str], num_source_points: int,
                 num_target_points: int) -> RegistrationResult:
        """A failed result with the reason, the stage timings so far and the warnings collected."""
        result = RegistrationResult.failed(reason, self.name, self.device, timer.seconds, num_source_points,
                                           num_target_points)
        result.warnings = warnings
        return result

    def _matches(self, pyr_src: Pyramid, pyr_tgt: Pyramid, timer: StageTimer, heading_deg: float = 0.0,
                 scale: float = 1.0, target_encoding: list[torch.Tensor] | None = None,
                 rotation: np.ndarray | None = None) -> _Matches:
        """The network's correspondences and their patch indices, the source seen turned by ``heading_deg`` about
        z (or by the 3x3 ``rotation``), of pyramids scaled by ``scale``; the matches mapped back into the frames and
        units as given. ``target_encoding``: the target's encoder stages from an earlier pass on ``pyr_tgt`` (not
        recomputed)."""
        source_pyramid = pyr_src
        if heading_deg:
            rotation = yaw_rotation(heading_deg)
        if rotation is not None:
            source_pyramid = rotated_pyramid(pyr_src, rotation)
        with torch.inference_mode(), intra_op_threads(1 if self.runner.parallel else None):
            output = self.model(source_pyramid, pyr_tgt, timer=timer, runner=self.runner,
                                target_encoding=target_encoding)
        matched_source = output.corr_source.double().cpu().numpy()
        if rotation is not None:
            matched_source = matched_source @ rotation   # row vectors: turned = p R^T, so p = turned R
        corr = Correspondences(matched_source / scale, output.corr_target.double().cpu().numpy() / scale,
                               output.corr_scores.double().cpu().numpy())
        overlap = float(output.source.superpoint_overlap.mean()) if len(output.source.superpoint_overlap) else 0.0
        return _Matches(corr, output.corr_patch.cpu().numpy(), output.target_encoding, overlap)

    def _estimate(self, src: np.ndarray, tgt: np.ndarray, pyr_src: Pyramid, pyr_tgt: Pyramid,
                  initial_guess: np.ndarray | None, timer: StageTimer) -> tuple[_Estimate, _Matches]:
        """The network, robust estimation and refinement of the pair as given, and the network's matches (the
        heading search draws further hypotheses from them and reuses the target's encoding)."""
        matches = self._matches(pyr_src, pyr_tgt, timer)
        with timer.stage("estimation"):
            estimate = estimate_transform(matches.corr, matches.patch, self.cfg["estimation"], seed=self.seed)
        return self._finish(src, tgt, matches, estimate, initial_guess, timer), matches

    def _finish(self, src: np.ndarray, tgt: np.ndarray, matches: _Matches,
                estimate: tuple[np.ndarray, np.ndarray, float] | None, initial_guess: np.ndarray | None,
                timer: StageTimer, heading_deg: float = 0.0, hypothesis: int = 0, scale: float = 1.0,
                proposer: str = "flat") -> _Estimate:
        """One estimate refined (or, when it failed, ICP from the initial guess) and scored."""
        corr, patch = matches.corr, matches.patch
        if estimate is None and (initial_guess is None or self.refine_method == "none"):
            return _Estimate.failed(f"estimation failed: {len(corr)} correspondences, too few consistent",
                                    heading_deg)
        warnings: list[str] = []
        if estimate is None:
            warnings.append("learned estimate failed; refined from the initial guess")
            T_learned = np.asarray(initial_guess, dtype=float)
            inlier_mask = np.zeros(len(corr), dtype=bool)
            inlier_rmse = float("inf")
        else:
            T_learned, inlier_mask, inlier_rmse = estimate
        T_final = T_learned
        refinement = None
        if self.refine_method != "none":
            with timer.stage("refinement"):
                try:
                    pairs = None if estimate is None else (corr.source, corr.target)
                    refinement = refine(src, tgt, T_learned, self.refine_method, self.cfg["refinement"], pairs)
                except ValueError as error:   # a failed ICP must not cost the learned estimate
                    warnings.append(f"refinement failed, the learned estimate is kept: {error}")
            if refinement is not None:
                T_final = refinement.T_after
                if refinement.kept_initial:
                    warnings.append(f"{self.refine_method} refinement not kept, the learned estimate is: "
                                    f"{refinement.rejection}")
        if estimate is None and refinement is None:
            return _Estimate.failed(f"estimation failed ({len(corr)} correspondences, too few consistent) and so "
                                    "did the refinement from the initial guess", heading_deg, warnings)
        inliers = int(inlier_mask.sum())
        confidence = float(inliers / max(len(corr), 1)) * min(1.0, inliers / 50.0)
        return _Estimate(heading_deg, warnings, "", corr, inlier_mask, inlier_rmse, T_learned, T_final, refinement,
                         confidence, patch, hypothesis, scale, matches.predicted_overlap, proposer)

    def _hypotheses(self, first: _Estimate, first_matches: _Matches, src: np.ndarray, tgt: np.ndarray,
                    pyr_src: Pyramid, pyr_tgt: Pyramid, scorer: FitScorer, timer: StageTimer, notes: list[str],
                    deadline: Deadline, progress: SearchProgress) -> Iterator[_Hypothesis]:
        """What the heading search weighs against the first estimate, lazily: the bird's-eye candidates, the
        classical registration's answer (with its own matches as the correspondences; both first, because they do
        not depend on the network and a first estimate that spends most of the budget must not leave them out),
        the further RANSAC hypotheses of the first estimate's matches, then up to ``hypotheses`` of each other
        view's (the source turned by room-axis rotations, turned about z, scaled clouds); no bird's-eye candidates,
        network pass or RANSAC once ``deadline`` has passed (``progress`` says so). The classical answer is the
        exception: unless the budget is 0 it is computed even when the first estimate alone spent the budget. The
        target's encoding at each scale is computed once and shared by every turn of the source. None starts from
        the initial guess: the first estimate already did when its learned estimate failed. A scale whose clouds
        cannot be prepared (too many superpoints) is skipped, and ``notes`` says so."""
        count = self.heading_search.hypotheses
        cfg = self.cfg["estimation"]
        if self.heading_search.bev is not None:
            if deadline.spent():
                progress.stopped_by_budget = True
            else:
                yield from self._bev_hypotheses(scorer, first_matches, timer)
        if deadline.budget_s == 0.0:   # a budget of 0 asks for the first estimate alone
            progress.stopped_by_budget = True
            return
        if self.classical is not None:
            # weighed even when the first estimate spent the budget: one registration and one ICP on capped clouds
            # cost less than a network pass, and without it a turned fragment has no candidate on a slow machine
            with timer.stage("classical"):
                try:   # on clouds capped as the refinement's, so that a huge input cannot make it run for minutes
                    proposal = self.classical.register(*(self._classical_view(cloud) for cloud in (src, tgt)))
                except (RuntimeError, ValueError) as error:   # its failure must not cost the network's answers
                    proposal = RegistrationResult.failed(f"{self.classical.name} raised {error}", self.classical.name)
            if proposal.success:
                yield self._proposed(proposal.T_target_source, proposal.correspondences, first_matches,
                                     self.classical.name)
            else:
                notes.append(f"heading search: the {self.classical.name} candidate failed: {proposal.reason}")
        if not first.failure and first.inlier_mask.any() and count > 1:
            if deadline.spent():
                progress.stopped_by_budget = True
                return
            with timer.stage("estimation"):
                further = sequential_estimates(first.corr, first.patch, cfg, count - 1, [first.T_learned], self.seed)
            for k, estimate in enumerate(further, start=1):
                yield _Hypothesis(first_matches, estimate, 0.0, k, 1.0)
        if self.heading_search.room_axes is not None:
            yield from self._room_axis_hypotheses(first, first_matches, pyr_src, pyr_tgt, scorer, timer, deadline,
                                                  progress)
        pyramids = {1.0: (pyr_src, pyr_tgt)}
        encodings = {1.0: first_matches.target_encoding}
        for scale, angle in self.heading_search.views():
            if deadline.spent():
                progress.stopped_by_budget = True
                return
            if scale not in pyramids:
                try:
                    with timer.stage("heading_search"):
                        pyramids[scale] = self.runner.both(self.scaled_pyramid, (src, "source", [], scale),
                                                           (tgt, "target", [], scale))
                except InvalidCloudError as error:
                    pyramids[scale] = None
                    notes.append(f"heading search: scale {scale:g} skipped: {error}")
            if pyramids[scale] is None:
                continue
            matches = self._matches(*pyramids[scale], timer, angle, scale, encodings.get(scale))
            encodings[scale] = matches.target_encoding
            progress.views_run += 1
            if deadline.spent():
                progress.stopped_by_budget = True
                return
            with timer.stage("estimation"):
                estimates = sequential_estimates(matches.corr, matches.patch, cfg, count, seed=self.seed)
            for k, estimate in enumerate(estimates):
                yield _Hypothesis(matches, estimate, angle, k, scale)

    def _bev_hypotheses(self, scorer: FitScorer, first_matches: _Matches, timer: StageTimer) -> Iterator[_Hypothesis]:
        """The bird's-eye correlation's candidates (:mod:`flat_ros.registration.bev_correlation`) over the points
        the fit counts, best first, each with its support as matches, counted at the network's RANSAC distance."""
        settings = self.heading_search.bev
        source, target = scorer.source, np.asarray(scorer.tree.data)
        with timer.stage("bev_correlation"):
            candidates = settings.candidates_of(source, target)
        for candidate in candidates:
            T = candidate.T_target_source
            with timer.stage("bev_correlation"):
                hypothesis = self._proposed(T, support(source, scorer.tree, T, settings.cell), first_matches, BEV_KEY)
            yield hypothesis

    def _room_axis_hypotheses(self, first: _Estimate, first_matches: _Matches, pyr_src: Pyramid, pyr_tgt: Pyramid,
                              scorer: FitScorer, timer: StageTimer, deadline: Deadline,
                              progress: SearchProgress) -> Iterator[_Hypothesis]:
        """The RANSAC hypotheses of the network's views of the source turned by the best room-axis rotations
        (:mod:`flat_ros.registration.room_axes`, over the points the fit counts), sharing the first pass's target
        encoding. No view starts once ``deadline`` has passed; one that has run is estimated and weighed even
        past it (it is paid for, as the classical answer is)."""
        if deadline.spent():
            progress.stopped_by_budget = True
            return
        with timer.stage(ROOM_AXES_KEY):
            candidates = self.heading_search.room_axes.candidates_of(
                scorer.source, np.asarray(scorer.tree.data),
                NORMAL_RADIUS_VOXELS * self.voxel_size)
        for turn in self._room_axis_turns(first, candidates):
            if deadline.spent():
                progress.stopped_by_budget = True
                return
            matches = self._matches(pyr_src, pyr_tgt, timer, target_encoding=first_matches.target_encoding,
                                    rotation=turn)
            progress.views_run += 1
            with timer.stage("estimation"):
                estimates = sequential_estimates(matches.corr, matches.patch, self.cfg["estimation"],
                                                 self.heading_search.hypotheses, seed=self.seed)
            for k, estimate in enumerate(estimates):
                yield _Hypothesis(matches, estimate, 0.0, k, 1.0, ROOM_AXES_KEY)

    def _room_axis_turns(self, first: _Estimate, candidates: list[AxisCandidate]) -> list[np.ndarray]:
        """The rotations of the ``room_axes.views`` best room-axis candidates to show the network, best first, but
        for those within ROOM_AXIS_VIEW_MIN_TURN_DEG of the first estimate's rotation (the network saw them)."""
        best = [candidate.T_target_source[:3, :3] for candidate in candidates[:self.heading_search.room_axis_views]]
        return [R for R in best
                if first.failure or rotation_error_deg(R, first.T_final[:3, :3]) > ROOM_AXIS_VIEW_MIN_TURN_DEG]

    def _proposed(self, T: np.ndarray, corr: Correspondences, first_matches: _Matches,
                  proposer: str) -> _Hypothesis:
        """A transform proposed outside the network, as a hypothesis resting on its own matches (their consensus
        counted at the network's RANSAC distance; the overlap head's score is the first view's)."""
        inliers, rmse = corr.consensus(T, float(self.cfg["estimation"]["ransac_distance"]))
        matches = _Matches(corr, np.arange(len(corr)), None, first_matches.predicted_overlap)
        return _Hypothesis(matches, (T, inliers, rmse), 0.0, 0, 1.0, proposer)

    def _classical_view(self, cloud: np.ndarray) -> np.ndarray:
        """``cloud`` as the classical candidate sees it: at most ``refinement.max_points`` points (a seeded
        subset; all of them without that key), and with ``steep_surfaces`` only those on steep surfaces."""
        cap = refinement_max_points(self.cfg["refinement"])
        capped = cap_points(cloud, cap, seed=self.seed) if cap is not None and len(cloud) > cap else cloud
        return self._fit_points(capped)

    def _fit_points(self, cloud: np.ndarray) -> np.ndarray:
        """The points of ``cloud`` a fit counts: with ``heading_search.steep_surfaces`` those on steep surfaces
        (:mod:`flat_ros.geometry.surfaces`: the ground rings of a LiDAR fit a zero motion), else all."""
        if not self.heading_search.steep_surfaces:
            return cloud
        return steep_surface_points(cloud, NORMAL_RADIUS_VOXELS * self.voxel_size)

    def _search_headings(self, first: _Estimate, first_matches: _Matches, src: np.ndarray, tgt: np.ndarray,
                         pyr_src: Pyramid, pyr_tgt: Pyramid, scorer: FitScorer, timer: StageTimer,
                         deadline: Deadline) -> tuple[_Estimate, SearchProgress, list[np.ndarray]]:
        """The first estimate, or the candidate that fits the clouds best when it beats the first by the preset's
        ``min_fit_gain`` (any that succeeds when the first failed), and how far the search got; see
        :mod:`heading_search`. A hypothesis is refined only if it could win: its fit at ICP's correspondence
        distance (the farthest ICP looks) must beat the fit to beat, and it must not repeat an answer already
        weighed (within the calibration's ``distinct`` tolerance: its refinement would end in the same pose). Once
        ``deadline`` has passed no candidate is added and the best so far is kept; with a calibration, the search
        also ends at the first winning candidate the default gate accepts. The third value lists the final
        transforms of every answer weighed (the first estimate's included), from which the calibration's runner-up
        is drawn."""
        search = self.heading_search
        progress = SearchProgress(views_total=1 + search.room_axis_views + len(search.views()), views_run=1)
        with timer.stage("heading_search"):
            first_fit = None if first.failure else scorer.fit(first.T_final, search.fit_radius)
        reach = (float(self.cfg["refinement"]["max_correspondence_distance"]) if self.refine_method != "none"
                 else search.fit_radius)
        voxel = self.voxel_size
        best, best_fit = None, -1.0
        notes: list[str] = []
        answers = [] if first.failure else [first.T_final]
        paid_for = {ROOM_AXES_KEY} | ({self.classical.name} if self.classical is not None else set())
        for hypothesis in self._hypotheses(first, first_matches, src, tgt, pyr_src, pyr_tgt, scorer, timer, notes,
                                           deadline, progress):
            # the classical answer and a room-axis view are paid for once computed: refined and scored even past
            # the budget
            if deadline.spent() and hypothesis.proposer not in paid_for:
                progress.stopped_by_budget = True
                break
            if any(not distinct(hypothesis.estimate[0], T, voxel) for T in answers):
                progress.candidates_repeated += 1   # ICP from it would end where that answer's did
                continue
            to_beat = max(best_fit, -1.0 if first_fit is None else first_fit + search.min_fit_gain)
            with timer.stage("heading_search"):
                loosest_fit = scorer.fit(hypothesis.estimate[0], max(reach, search.fit_radius))
            if loosest_fit <= to_beat:
                progress.candidates_pruned += 1
                continue
            candidate = self._finish(src, tgt, hypothesis.matches, hypothesis.estimate, None, timer,
                                     hypothesis.heading_deg, hypothesis.index, hypothesis.scale, hypothesis.proposer)
            if candidate.failure:
                continue
            progress.candidates_scored += 1
            answers.append(candidate.T_final)
            with timer.stage("heading_search"):
                fit = scorer.fit(candidate.T_final, search.fit_radius)
            if fit > best_fit:
                best, best_fit = candidate, fit
                wins = first_fit is None or fit > first_fit + search.min_fit_gain
                if wins and self._trusted(self._evidence(candidate, answers, scorer, timer)):
                    progress.stopped_when_trusted = True
                    break
        if progress.stopped_by_budget:
            notes.append(f"time budget of {deadline.budget_s:g} s spent ({deadline.elapsed():.2f} s): the heading "
                         f"search stopped after {progress.views_run} of {progress.views_total} network views and "
                         "returns the best answer found so far")
        if best is None or (first_fit is not None and best_fit <= first_fit + search.min_fit_gain):
            first.warnings += notes
            return first, progress, answers
        straight = "failed" if first_fit is None else (f"confidence {first.confidence:.4f}, fit {first_fit:.3f}")
        if best.proposer == ROOM_AXES_KEY:
            which = (f"RANSAC hypothesis {best.hypothesis + 1} with the source turned to lay its room axes onto the "
                     "target's")
        elif best.proposer != "flat":
            which = f"the {best.proposer} estimate, refined,"
        else:
            which = (f"RANSAC hypothesis {best.hypothesis + 1} with the source turned {best.heading_deg:g} deg about z"
                     if best.heading_deg else f"RANSAC hypothesis {best.hypothesis + 1} with the source at its own "
                     "heading")
            if best.scale != 1.0:
                which += f", both clouds scaled by {best.scale:g}"
        progress.chosen = "network" if best.proposer == "flat" else best.proposer
        counted = "steep-surface points" if search.steep_surfaces else "points"
        best.warnings.insert(0, f"heading search: {which} fits {best_fit:.3f} of the source's {counted} within "
                                f"{search.fit_radius:g} m; the first estimate ({straight}) is replaced")
        best.warnings += notes
        return best, progress, answers

    def _evidence(self, chosen: _Estimate, answers: list[np.ndarray], scorer: FitScorer,
                  timer: StageTimer) -> Evidence:
        """The calibration's evidence for an answer (:mod:`flat_ros.registration.calibration`): its fit at half the
        input voxel, the runner-up's among the other answers weighed and the next RANSAC hypothesis of its matches
        (one more RANSAC, no refinement, run once per answer), and the best fit of the answer moved by the success
        tolerance, all by the pair's ``scorer`` (its radius: half the input voxel). Computed once per answer and
        number of answers weighed."""
        if chosen.evidence_cache is not None and chosen.evidence_cache[0] == len(answers):
            return chosen.evidence_cache[1]
        voxel = self.voxel_size
        with timer.stage("calibration"):
            if chosen.next_hypotheses is None:
                further = (sequential_estimates(chosen.corr, chosen.patch, self.cfg["estimation"], 1,
                                                [chosen.T_learned], self.seed) if chosen.inlier_mask.any() else [])
                chosen.next_hypotheses = [estimate[0] for estimate in further]
            rivals = [T for T in answers + chosen.next_hypotheses if distinct(T, chosen.T_final, voxel)]
            fit = scorer.fit(chosen.T_final)
            runner_up = max((scorer.fit(T) for T in rivals), default=0.0)
            slid = max(scorer.fit(move @ chosen.T_final) for move in self.tolerance_moves)
            refinement = chosen.refinement
            inliers = int(chosen.inlier_mask.sum())
            evidence = gather_evidence(
                inliers, inliers / len(chosen.corr) if len(chosen.corr) else 0.0, fit, runner_up,
                0.0 if refinement is None else refinement.translation_change,
                0.0 if refinement is None else refinement.rotation_change_deg, chosen.predicted_overlap,
                np.eye(6) * COVARIANCE_CAP if refinement is None else refinement.covariance, voxel, slid)
        chosen.evidence_cache = (len(answers), evidence)
        return evidence

    def _trusted(self, evidence: Evidence) -> bool:
        """Whether the default gate accepts an answer with this evidence (never without a calibration or a gate)."""
        return (self.calibration is not None and self.min_p_correct is not None
                and self.calibration.p_correct(evidence) >= self.min_p_correct)

    def _search_wanted(self, first: _Estimate, scorer: FitScorer, timer: StageTimer) -> bool:
        """Whether the heading search runs: when the first estimate failed, or, with a calibration, when the
        default gate would reject it; without one, when its confidence is below ``below_confidence``."""
        if not self.heading_search.enabled or first.failure:
            return self.heading_search.enabled
        if self.calibration is not None and self.min_p_correct is not None:
            return not self._trusted(self._evidence(first, [first.T_final], scorer, timer))
        return self.heading_search.wanted(first.confidence)

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate T_target_source.

        FLAT is global and ignores ``initial_guess`` unless the learned estimate fails and a refinement is
        configured: ICP then starts from the guess (and the result says so in ``warnings``). With the preset's
        search, a failed estimate or one the default gate rejects is weighed against further candidates (the
        classical registration's answer, outdoors the source turned about z and a finer view;
        :mod:`flat_ros.registration.heading_search`), within the time budget (``time_budget_s``;
        ``result.heading_search`` says how far the search got and which answer it kept).
        """
        deadline = Deadline(self.time_budget_s)
        timer = StageTimer(self.torch_device)
        warnings = [] if self.trained else [UNTRAINED_WARNING]
        source_warnings: list[str] = []
        target_warnings: list[str] = []
        try:
            with timer.stage("preprocessing"):
                (src, pyr_src), (tgt, pyr_tgt) = self.runner.both(
                    self.cloud_pyramid, (source, "source", source_warnings), (target, "target", target_warnings))
        except InvalidCloudError as error:
            return self._failure(str(error), timer, warnings + source_warnings + target_warnings,
                                 _num_rows(source), _num_rows(target))
        warnings += source_warnings + target_warnings
        first, first_matches = self._estimate(src, tgt, pyr_src, pyr_tgt, initial_guess, timer)
        chosen, progress, answers = first, None, []
        with timer.stage("calibration"):   # the fits of the search and the evidence share the target's KD-tree
            scorer = FitScorer(self._fit_points(pyr_src.points[0].cpu().numpy()),
                               self._fit_points(pyr_tgt.points[0].cpu().numpy()),
                               0.5 * self.voxel_size)
        if self._search_wanted(first, scorer, timer):
            chosen, progress, answers = self._search_headings(first, first_matches, src, tgt, pyr_src, pyr_tgt,
                                                              scorer, timer, deadline)
        warnings += chosen.warnings
        if chosen.failure:
            result = self._failure(chosen.failure, timer, warnings, len(src), len(tgt))
        else:
            result = RegistrationResult(
                T_target_source=chosen.T_final, correspondences=chosen.corr, inlier_mask=chosen.inlier_mask,
                inlier_rmse=chosen.inlier_rmse, timings=dict(timer.seconds), device=self.device, method=self.name,
                success=True, confidence=chosen.confidence, T_learned=chosen.T_learned, refinement=chosen.refinement,
                num_source_points=len(src), num_target_points=len(tgt), warnings=warnings,
                source_heading_deg=chosen.heading_deg, input_scale=chosen.scale)
            if chosen.refinement is not None:
                result.covariance = chosen.refinement.covariance
            evidence = self._evidence(chosen, answers or [chosen.T_final], scorer, timer)
            result.timings = dict(timer.seconds)
            result.evidence = evidence.as_dict()
            if self.calibration is not None:
                result.p_correct = self.calibration.p_correct(evidence)
            if self.calibration_warning:
                result.warnings.append(self.calibration_warning)
        result.min_p_correct = self.min_p_correct
        # never an untrained network's answer; without a calibration or a gate, any success
        result.trained = self.trained
        result.accepted = result.success and self.trained and (result.p_correct is None or self.min_p_correct is None
                                                               or result.p_correct >= self.min_p_correct)
        result.time_budget_s = self.time_budget_s
        result.heading_search = None if progress is None else progress.as_dict()
        return result
