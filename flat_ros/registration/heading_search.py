"""Heading search: when the learned estimate is doubtful, weigh other candidates - poses from the two scans' plans
seen from above, a classical global registration's answer, further RANSAC hypotheses of the network's matches, the
source presented to the network turned onto the target's room axes or about its z axis, and both clouds presented
at other scales - and keep the
one whose registration fits the clouds best.

Why: the outdoor network is trained as the paper trains on KITTI, with no rotation augmentation, so its KPConv
features depend on the heading a scan is seen at. Pairs taken across a 90-degree turn, or a loop closed driving the
other way, then get almost no right correspondences at the heading they come in, while the same pair with the source
turned by the right multiple of 90 degrees registers. And on a straight street the best RANSAC consensus can be a
slide along it while the truth is the next hypothesis: ``hypotheses`` estimates per heading, each from the matches
the ones before it leave (:func:`flat_ros.registration.estimation.sequential_estimates`). The search costs nothing
on trusted pairs: with a calibration (:mod:`flat_ros.registration.calibration`) it runs only when the first estimate
failed or the default gate (``min_p_correct``) rejects it, and it ends at the first candidate that wins and is
accepted; without one, when the confidence is below ``heading_search.below_confidence`` (0.03). It weighs, in this
order, the bird's-eye candidates (``bev_correlation``, the outdoor presets: the source's plan slid over the target's
at every yaw, :mod:`flat_ros.registration.bev_correlation`; about 0.2 s and an ICP each), the answer of a classical
global registration (``classical``: KISS-Matcher in the shipped presets, rotation invariant and about 0.3 s a real
scan pair; at ``classical_voxel_size``, null: the voxel of the preset's baseline), both first because they do not
depend on the network and a first estimate that spends most of the budget must not leave them out, then the further
RANSAC hypotheses of the first matches, then, where a preset sets ``room_axes`` (an indoor option, off in the
shipped presets), the network's view of the source turned by the best rotation laying its dominant surface
directions onto the target's (:mod:`flat_ros.registration.room_axes`; skipped when that rotation is within
``ROOM_AXIS_VIEW_MIN_TURN_DEG`` of the first estimate's: the network has seen that view), then each of
``angles_deg`` at each scale, and keeps the candidate that fits best, if its fit beats the first one's by
``min_fit_gain``. The outdoor presets try 90, 180 and 270 degrees (180 for loops closed driving the other way: the
first 48 pairs of the KITTI-protocol test set with the source turned by 180 degrees register none without the
search) and 3 hypotheses per heading, within the preset's time budget; see the outdoor model card for what each part
adds.

Scales: at a corner a wrong 90-degree estimate can fit almost as well as the truth, and the network's matches
change with the voxel grid it sees. ``scales`` runs every heading again on both clouds voxelised at the preset's
voxel over the scale and then scaled by it, so that the network sees its usual point spacing over a finer (scale
above 1) or coarser grid of the same scene; inside the range of the training's scale augmentation (outdoor 0.8-1.2,
the paper's) this is a view the network was trained on. The matches are scaled back before estimation.

Fit: the fraction of the preprocessed source points with a preprocessed target point within ``fit_radius`` under the
final transform. Confidence cannot choose here: a turned source's right estimate can rest on fewer consistent matches
than the straight source's wrong one (sim-outdoor-00600002: 12 against 25); the geometry decides, at a radius
below the voxel (outdoor 0.3 m of 0.6 m): at 1 m a straight street seen from its other end fits better flipped than
true (sim-outdoor-00600094: 0.735 of the source against the truth's 0.643; at 0.3 m 0.243 against 0.440).
With ``steep_surfaces`` (the outdoor presets) the fit, and the clouds the classical candidate sees, hold only the
points on steep surfaces (:mod:`flat_ros.geometry.surfaces`): a spinning LiDAR samples the ground in rings fixed to
the sensor, so on all points "no motion" fits about as well as the truth on a road lined by parallel structure.

The turn is about the source frame's z axis through its origin, so the search assumes a level sensor with z up
(REP 103: LiDAR on a ground vehicle); the correspondences of a turned source are mapped back into the source frame
before estimation, so every candidate is estimated and refined on the clouds as given.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from flat_ros.geometry.pyramid import Pyramid
from flat_ros.registration.bev_correlation import KEY as BEV_KEY
from flat_ros.registration.bev_correlation import BevCorrelation
from flat_ros.registration.room_axes import KEY as ROOM_AXES_KEY
from flat_ros.registration.room_axes import RoomAxes
from flat_ros.geometry.transforms import apply_transform
from flat_ros.utils.concurrency import usable_cores

SECTION = "heading_search"
#: The preset key of the latency budget per pair (seconds, search included).
BUDGET_KEY = "time_budget_s"
#: Most RANSAC hypotheses per heading (each costs a RANSAC and an ICP).
MAX_HYPOTHESES = 10
#: A room-axis rotation within this angle of the first estimate's is not shown to the network again (degrees): the
#: network saw the pair from about there already, and is trained to about 50 degrees.
ROOM_AXIS_VIEW_MIN_TURN_DEG = 30.0
#: Classical global registrations the search may weigh as one more candidate (None: none).
CLASSICAL = (None, "kiss_matcher")
#: Input scales allowed: beyond them the network would see a grid far from any it is trained on (the outdoor
#: training's scale augmentation, the paper's, spans 0.8-1.2).
MIN_SCALE, MAX_SCALE = 0.5, 2.0


def _integer(value: Any, key: str) -> int:
    """``value`` as an int when it is one (YAML may give 3 or 3.0), else a clear error."""
    if isinstance(value, bool) or not float(value).is_integer():
        raise ValueError(f"{SECTION}.{key} must be an integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class HeadingSearch:
    """The ``heading_search`` settings of a preset; ``below_confidence`` 0 (or no section) turns the search off."""

    below_confidence: float = 0.0
    angles_deg: tuple[float, ...] = ()
    min_fit_gain: float = 0.0
    fit_radius: float = 1.0
    hypotheses: int = 1
    scales: tuple[float, ...] = ()
    classical: str | None = None
    classical_voxel_size: float | None = None
    steep_surfaces: bool = False
    bev: BevCorrelation | None = None
    room_axes: RoomAxes | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.below_confidence <= 1.0:
            raise ValueError(f"{SECTION}.below_confidence must be in [0, 1], got {self.below_confidence}")
        if not all(math.isfinite(a) and 0.0 < a % 360.0 for a in self.angles_deg):
            raise ValueError(f"{SECTION}.angles_deg must be finite angles that are not multiples of 360, got "
                             f"{list(self.angles_deg)}")
        if not all(math.isfinite(s) and MIN_SCALE <= s <= MAX_SCALE and s != 1.0 for s in self.scales):
            raise ValueError(f"{SECTION}.scales must be input scales in [{MIN_SCALE}, {MAX_SCALE}] other than 1, got "
                             f"{list(self.scales)}")
        if self.classical not in CLASSICAL:
            raise ValueError(f"{SECTION}.classical must be one of {[c for c in CLASSICAL if c]} or null, got "
                             f"{self.classical!r}")
        if self.classical_voxel_size is not None and not (math.isfinite(self.classical_voxel_size)
                                                          and self.classical_voxel_size > 0.0):
            raise ValueError(f"{SECTION}.classical_voxel_size must be > 0 (m) or null, got {self.classical_voxel_size}")
        if self.below_confidence > 0.0 and not (self.angles_deg or self.scales or self.classical or self.bev
                                                or self.room_axes):
            raise ValueError(f"{SECTION}.below_confidence is {self.below_confidence} but angles_deg and scales are "
                             f"empty and classical, {BEV_KEY} and {ROOM_AXES_KEY} are null: give the turns or scales "
                             "to try (outdoor presets: angles_deg [90, 180, 270], scales [1.15]) or set "
                             "below_confidence to 0")
        if not 0.0 <= self.min_fit_gain < 1.0:
            raise ValueError(f"{SECTION}.min_fit_gain must be in [0, 1), got {self.min_fit_gain}")
        if not 1 <= self.hypotheses <= MAX_HYPOTHESES:
            raise ValueError(f"{SECTION}.hypotheses must be an integer in [1, {MAX_HYPOTHESES}], got {self.hypotheses}")
        if not (math.isfinite(self.fit_radius) and self.fit_radius > 0.0):
            raise ValueError(f"{SECTION}.fit_radius must be > 0 (m), got {self.fit_radius}")

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> "HeadingSearch":
        """The settings from a whole preset (its optional ``heading_search`` section); unknown keys are errors."""
        section = cfg.get(SECTION) or {}
        if not isinstance(section, dict):
            raise ValueError(f"{SECTION} must be a mapping, got {type(section).__name__}")
        known = {"below_confidence", "angles_deg", "min_fit_gain", "fit_radius", "hypotheses", "scales", "classical",
                 "classical_voxel_size", "steep_surfaces", BEV_KEY, ROOM_AXES_KEY}
        unknown = sorted(set(section) - known)
        if unknown:
            raise ValueError(f"{SECTION}: unknown keys {unknown} (known: {sorted(known)})")
        angles = section.get("angles_deg") or ()
        scales = section.get("scales") or ()
        for key, values in (("angles_deg", angles), ("scales", scales)):
            if not isinstance(values, (list, tuple)):
                raise ValueError(f"{SECTION}.{key} must be a list of numbers, got {values!r}")
        steep = section.get("steep_surfaces", False)
        classical_voxel = section.get("classical_voxel_size")
        if not isinstance(steep, bool):
            raise ValueError(f"{SECTION}.steep_surfaces must be true or false, got {steep!r}")
        try:
            return cls(below_confidence=float(section.get("below_confidence", 0.0)),
                       angles_deg=tuple(float(a) for a in angles),
                       scales=tuple(float(s) for s in scales),
                       min_fit_gain=float(section.get("min_fit_gain", 0.0)),
                       fit_radius=float(section.get("fit_radius", 1.0)),
                       hypotheses=_integer(section.get("hypotheses", 1), "hypotheses"),
                       classical=section.get("classical"),
                       classical_voxel_size=None if classical_voxel is None else float(classical_voxel),
                       steep_surfaces=steep,
                       bev=BevCorrelation.from_section(section.get(BEV_KEY)),
                       room_axes=RoomAxes.from_section(section.get(ROOM_AXES_KEY)))
        except (TypeError, ValueError) as error:
            if str(error).startswith(SECTION):
                raise
            raise ValueError(f"{SECTION}: values must be numbers ({error})") from None

    @property
    def enabled(self) -> bool:
        """True when a doubtful estimate triggers the search."""
        return self.below_confidence > 0.0

    def wanted(self, confidence: float | None) -> bool:
        """Whether an estimate of this confidence (None: the estimate failed) triggers the search."""
        return self.enabled and (confidence is None or confidence < self.below_confidence)

    @property
    def room_axis_views(self) -> int:
        """How many network views of the source turned by room-axis rotations the search may run."""
        return 0 if self.room_axes is None else self.room_axes.views

    def views(self) -> list[tuple[float, float]]:
        """The (input scale, heading in degrees) pairs the network is run at besides the first, (1, 0): the turns
        at scale 1 first, then every heading, 0 included, at each other scale."""
        headings = (0.0,) + self.angles_deg
        return [(1.0, a) for a in self.angles_deg] + [(s, a) for s in self.scales for a in headings]


def yaw_rotation(angle_deg: float) -> np.ndarray:
    """The 3x3 rotation by ``angle_deg`` about z."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotated_pyramid(pyramid: Pyramid, rotation: np.ndarray) -> Pyramid:
    """The pyramid of the rotated cloud: every stage's points rotated, the neighbour lists (distances do not change
    under a rotation) shared."""
    rotated = []
    for points in pyramid.points:
        R = torch.as_tensor(rotation, dtype=points.dtype, device=points.device)
        rotated.append(points @ R.T)
    return Pyramid(rotated, pyramid.neighbors, pyramid.subsampling, pyramid.upsampling)


class FitScorer:
    """Scores transforms by how much of the source they lay onto the target (one KD-tree of the target, built once
    for all the candidates of a pair)."""

    def __init__(self, source: np.ndarray, target: np.ndarray, radius: float) -> None:
        self.source = np.asarray(source, dtype=np.float64)
        self.tree = cKDTree(np.asarray(target, dtype=np.float64))
        self.radius = float(radius)

    def fit(self, T: np.ndarray, radius: float | None = None) -> float:
        """Fraction of source points with a target point closer than ``radius`` (default: the scorer's) under ``T``."""
        if not len(self.source):
            return 0.0
        radius = self.radius if radius is None else float(radius)
        distance, _ = self.tree.query(apply_transform(T, self.source), k=1, distance_upper_bound=radius,
                                      workers=usable_cores())
        return float(np.mean(distance < radius))


def time_budget_from_config(cfg: dict[str, Any]) -> float | None:
    """The preset's ``time_budget_s`` (seconds per pair, search included; None or absent: no limit), checked."""
    return checked_time_budget(cfg.get(BUDGET_KEY))


def checked_time_budget(value: Any) -> float | None:
    """``value`` as a budget in seconds (None: no limit), or a ValueError naming the problem."""
    if value is None:
        return None
    try:
        budget = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{BUDGET_KEY} must be a number of seconds or null, got {value!r}") from None
    if isinstance(value, bool) or not (math.isfinite(budget) and budget >= 0.0):
        raise ValueError(f"{BUDGET_KEY} must be a finite number of seconds >= 0 (null: no limit), got {value!r}")
    return budget


@dataclass
class Deadline:
    """The latency budget of one registration, started when the registration starts: the heading search adds no
    candidate (network pass, RANSAC hypothesis or refinement) once it is spent, so a pair takes at most the budget
    plus the one stage that was running when it ran out (a network view, or the classical answer, which is refined
    and scored once paid for). The classical answer is also computed when the first estimate alone spent the budget
    (unless the budget is 0): a first estimate slower than the budget, on a slow machine or a large cloud, must
    not leave a turned input without its rotation-invariant candidate."""

    budget_s: float | None
    start: float = field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        """Seconds since the registration started."""
        return time.perf_counter() - self.start

    def spent(self) -> bool:
        """True once the budget is used up (never without a budget)."""
        return self.budget_s is not None and self.elapsed() >= self.budget_s


@dataclass
class SearchProgress:
    """How far the heading search got: the network views run of those planned, the candidates refined and scored,
    those left unrefined because even their loosest fit could not win or because they repeat an answer already
    weighed, whether the time budget stopped it and whether it ended early because a winning candidate was trusted
    (accepted by the calibrated gate)."""

    views_total: int
    views_run: int = 0
    candidates_scored: int = 0
    candidates_pruned: int = 0
    candidates_repeated: int = 0
    stopped_by_budget: bool = False
    stopped_when_trusted: bool = False
    #: The answer kept: "first" (the first estimate), "network" (another hypothesis or view of the network's),
    #: "bev_correlation" (a bird's-eye candidate), "room_axes" (a room-axis pose, or the network's view of the
    #: source turned by one) or the classical registration's name.
    chosen: str = "first"

    def as_dict(self) -> dict[str, int | bool | str]:
        """Plain values, for the result's JSON."""
        return asdict(self)
