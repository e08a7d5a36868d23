"""Turn streams of stamped clouds into registration jobs, and account for every input on the way.

The node's front half, free of ROS so that it can be tested on its own: inputs are admitted (stamp, frame and
content checks), paired according to the mode (``pair``: approximate-time nearest stamps within a tolerance,
``latest_target``: the newest target, ``sequential``: the current keyframe of one stream), queued in bounded queues
that keep the newest, and handed out one job at a time. Each input ends in exactly one counted outcome: registered,
used as a keyframe, or dropped with a reason. ``received == accounted + pending`` holds at every moment, so nothing
is ever lost silently (the top complaint about existing registration nodes).
"""
from __future__ import annotations

import threading
from collections import Counter, deque
from dataclasses import dataclass, field
import numpy as np

MODES = ("pair", "latest_target", "sequential")
SOURCE = "source"
TARGET = "target"
ROLES = (SOURCE, TARGET)

# Outcomes of an input that was used.
REGISTERED = "registered"
KEYFRAME = "keyframe"
# Drop reasons.
QUEUE_FULL = "queue_full"
NO_PARTNER = "no_partner"
NO_TARGET = "no_target"
SUPERSEDED = "superseded"
STAMP_ZERO = "stamp_zero"
STAMP_NOT_INCREASING = "stamp_not_increasing"
FRAME_MISMATCH = "frame_mismatch"
EMPTY_CLOUD = "empty_cloud"
TOO_FEW_POINTS = "too_few_points"
MALFORMED = "malformed"
DISABLED = "disabled"
RESET = "reset"
USED_OUTCOMES = (REGISTERED, KEYFRAME)


@dataclass(frozen=True)
class StampedCloud:
    """One input cloud: its stamp (ns since the epoch of the ROS clock), frame and (N, 3) finite points."""

    stamp_ns: int
    frame_id: str
    points: np.ndarray
    role: str = SOURCE


@dataclass
class Job:
    """A registration to run: ``source`` onto ``target``.

    In sequential mode the target is bound to the current keyframe when the worker takes the job;
    ``world_T_keyframe`` is the accumulated pose of the keyframe (sequential mode only); ``initial_guess`` is the
    last accepted keyframe-relative motion, a hint for refinement.
    """

    source: StampedCloud
    target: StampedCloud
    mode: str
    world_T_keyframe: np.ndarray | None = None
    initial_guess: np.ndarray | None = None
    finished: bool = False
    _shared: "_SharedTarget | None" = field(default=None, repr=False)

    @property
    def stamp_gap_s(self) -> float:
        """Source stamp minus target stamp, in seconds (how far apart in time the two clouds are)."""
        return (self.source.stamp_ns - self.target.stamp_ns) * 1e-9


@dataclass
class Accounting:
    """A snapshot of where every input went, per role."""

    received: dict[str, int]
    outcomes: dict[str, dict[str, int]]
    pending: dict[str, int]

    def accounted(self, role: str) -> int:
        """Inputs of ``role`` with a final outcome."""
        return sum(self.outcomes.get(role, {}).values())

    def dropped(self, role: str | None = None) -> dict[str, int]:
        """Drop counts by reason, for one role or summed over both."""
        roles = ROLES if role is None else (role,)
        out: Counter[str] = Counter()
        for r in roles:
            out.update({k: v for k, v in self.outcomes.get(r, {}).items() if k not in USED_OUTCOMES})
        return dict(out)

    @property
    def balanced(self) -> bool:
        """True when every received input is either pending or has exactly one outcome."""
        return all(self.received.get(r, 0) == self.accounted(r) + self.pending.get(r, 0) for r in ROLES)


@dataclass(frozen=True)
class KeyframePolicy:
    """When a registered scan becomes the new keyframe in sequential mode.

    A scan becomes a keyframe when it moved at least ``distance`` metres or ``angle_deg`` degrees from the current
    keyframe, or ``count`` scans were registered against the current keyframe; a zero disables that criterion.
    With all three disabled every scan becomes a keyframe (frame-to-frame odometry).
    """

    distance: float = 1.0
    angle_deg: float = 10.0
    count: int = 10

    def __post_init__(self) -> None:
        if self.distance < 0 or self.angle_deg < 0 or self.count < 0:
            raise ValueError(f"keyframe thresholds must be >= 0, got distance={self.distance}, "
                             f"angle_deg={self.angle_deg}, count={self.count}")

    def is_new_keyframe(self, keyframe_T_scan: np.ndarray, scans_since_keyframe: int) -> bool:
        """Decide from the scan's pose relative to the keyframe and how many scans used this keyframe."""
        if self.distance == 0 and self.angle_deg == 0 and self.count == 0:
            return True
        moved = float(np.linalg.norm(keyframe_T_scan[:3, 3]))
        cos = np.clip((np.trace(keyframe_T_scan[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        turned = float(np.degrees(np.arccos(cos)))
        return ((self.distance > 0 and moved >= self.distance) or (self.angle_deg > 0 and turned >= self.angle_deg)
                or (self.count > 0 and scans_since_keyframe >= self.count))


class Ledger:
    """Counts inputs received and their final outcomes, per role."""

    def __init__(self) -> None:
        self.received: Counter[str] = Counter()
        self.outcomes: dict[str, Counter[str]] = {role: Counter() for role in ROLES}

    def receive(self, role: str) -> None:
        """Count one input of ``role``."""
        self.received[role] += 1

    def settle(self, role: str, outcome: str, count: int = 1) -> None:
        """Record the final outcome of ``count`` inputs of ``role``."""
        if count:
            self.outcomes[role][outcome] += count

    def total_settled(self) -> int:
        """Inputs with a final outcome, over both roles."""
        return sum(sum(c.values()) for c in self.outcomes.values())

    def snapshot(self, pending: dict[str, int]) -> Accounting:
        """Copy the counters together with the engine's pending counts."""
        return Accounting(dict(self.received), {r: dict(c) for r, c in self.outcomes.items()}, dict(pending))


def admit_points(points: np.ndarray, min_points: int, max_points: int,
                 rng: np.random.Generator) -> tuple[np.ndarray | None, str, bool]:
    """Check an (N, 3) cloud's content before it enters pairing.

    Returns ``(points, reason, capped)``: the finite points (a random subset of ``max_points`` when there are more,
    ``capped`` True then; ``max_points`` 0 means no cap), or ``None`` with the drop reason (``empty_cloud``,
    ``too_few_points``).
    """
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"a cloud must be an (N, 3) array, got shape {arr.shape}")
    arr = arr[np.isfinite(arr).all(axis=1)]
    if arr.shape[0] == 0:
        return None, EMPTY_CLOUD, False
    if arr.shape[0] < min_points:
        return None, TOO_FEW_POINTS, False
    if max_points and arr.shape[0] > max_points:
        keep = np.sort(rng.choice(arr.shape[0], size=max_points, replace=False))
        return arr[keep], "", True
    return arr, "", False


Pair = tuple[StampedCloud, StampedCloud]
Drop = tuple[StampedCloud, str]


class ApproximateTimePairer:
    """Pair each source with the nearest waiting target within a tolerance, one to one, as soon as one exists.

    Stamps of each stream must increase (the engine drops the rest before they get here). A source with no target
    within tolerance waits until a target at or after its stamp arrives (no later target can be nearer; it is then
    dropped, ``no_partner``); targets older than a matched one, or too old for any waiting or future source, are
    dropped the same way. Waiting clouds sit in bounded queues; when one is full its oldest cloud is dropped
    (``queue_full``).
    """

    def __init__(self, tolerance_s: float, queue_size: int) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.tolerance_s = tolerance_s
        self.queues: dict[str, deque[StampedCloud]] = {SOURCE: deque(), TARGET: deque()}
        self.queue_size = queue_size
        self.latest: dict[str, int | None] = {SOURCE: None, TARGET: None}

    @property
    def tolerance_s(self) -> float:
        """Largest stamp difference (seconds) of a valid pair."""
        return self._tolerance_ns * 1e-9

    @tolerance_s.setter
    def tolerance_s(self, value: float) -> None:
        if value < 0:
            raise ValueError(f"sync tolerance must be >= 0 s, got {value}")
        self._tolerance_ns = int(round(value * 1e9))

    def add(self, cloud: StampedCloud) -> tuple[list[Pair], list[Drop]]:
        """Queue one cloud; return the pairs it completed and the clouds dropped (with reasons) on the way."""
        drops: list[Drop] = []
        queue = self.queues[cloud.role]
        if len(queue) >= self.queue_size:
            drops.append((queue.popleft(), QUEUE_FULL))
        queue.append(cloud)
        self.latest[cloud.role] = cloud.stamp_ns
        pairs = self._match(drops)
        self._prune_targets(drops)
        return pairs, drops

    def _match(self, drops: list[Drop]) -> list[Pair]:
        sources, targets = self.queues[SOURCE], self.queues[TARGET]
        pairs = []
        while sources:
            src = sources[0]
            if targets:
                gaps = [abs(t.stamp_ns - src.stamp_ns) for t in targets]
                best = int(np.argmin(gaps))
                if gaps[best] <= self._tolerance_ns:
                    sources.popleft()
                    for _ in range(best):
                        drops.append((targets.popleft(), NO_PARTNER))
                    pairs.append((src, targets.popleft()))
                    continue
                decided = targets[-1].stamp_ns >= src.stamp_ns
            else:
                newest = self.latest[TARGET]
                decided = newest is not None and newest > src.stamp_ns + self._tolerance_ns
            if not decided:
                break  # a target within tolerance may still come
            drops.append((sources.popleft(), NO_PARTNER))
        return pairs

    def _prune_targets(self, drops: list[Drop]) -> None:
        """Drop targets too old for every waiting and every future source."""
        sources, targets = self.queues[SOURCE], self.queues[TARGET]
        horizon = sources[0].stamp_ns if sources else self.latest[SOURCE]
        if horizon is None:
            return
        while targets and targets[0].stamp_ns + self._tolerance_ns < horizon:
            drops.append((targets.popleft(), NO_PARTNER))

    def pending(self) -> dict[str, int]:
        """Clouds waiting for a partner, per role."""
        return {role: len(q) for role, q in self.queues.items()}

    def clear(self) -> list[StampedCloud]:
        """Empty the queues and forget the stream positions; return the clouds that were waiting."""
        waiting = list(self.queues[SOURCE]) + list(self.queues[TARGET])
        for queue in self.queues.values():
            queue.clear()
        self.latest = {SOURCE: None, TARGET: None}
        return waiting


@dataclass
class _SharedTarget:
    """The latest target of ``latest_target`` mode and how many jobs still use it."""

    cloud: StampedCloud
    live_jobs: int = 0
    used: bool = False
    retired: bool = False


@dataclass
class _Sequential:
    """Odometry state of ``sequential`` mode."""

    keyframe: StampedCloud | None = None
    world_T_keyframe: np.ndarray = field(default_factory=lambda: np.eye(4))
    scans_since_keyframe: int = 0
    last_motion: np.ndarray | None = None
    frame_id: str | None = None


class PairingEngine:
    """Admission, pairing, the bounded job queue and the accounting, for one of the three modes.

    Thread-safe: input callbacks call :meth:`submit` / :meth:`drop_input` while a worker calls :meth:`next_job`
    and :meth:`finish`. Jobs are meant to be processed one at a time, in order (sequential mode depends on it).
    """

    def __init__(self, mode: str, tolerance_s: float = 0.05, queue_size: int = 5,
                 keyframe_policy: KeyframePolicy | None = None, expected_frames: dict[str, str] | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown pairing mode '{mode}'; choose one of {', '.join(MODES)}")
        self.mode = mode
        self.queue_size = queue_size
        self.keyframe_policy = keyframe_policy or KeyframePolicy()
        self.expected_frames = {role: (expected_frames or {}).get(role, "") for role in ROLES}
        self._lock = threading.Lock()
        self._ledger = Ledger()
        self._pairer = ApproximateTimePairer(tolerance_s, queue_size)
        self._jobs: deque[Job] = deque()
        self._in_flight = 0
        self._last_stamp: dict[str, int] = {}
        self._shared: _SharedTarget | None = None
        self._retired_in_use: list[_SharedTarget] = []
        self._seq = _Sequential()

    @property
    def tolerance_s(self) -> float:
        """Approximate-time tolerance of ``pair`` mode (seconds); live-tunable."""
        return self._pairer.tolerance_s

    @tolerance_s.setter
    def tolerance_s(self, value: float) -> None:
        with self._lock:
            self._pairer.tolerance_s = value

    def roles(self) -> tuple[str, ...]:
        """The input roles this mode consumes (sequential reads the source stream only)."""
        return (SOURCE,) if self.mode == "sequential" else ROLES

    # ---- inputs ---------------------------------------------------------------------------------------------
    def drop_input(self, role: str, reason: str) -> None:
        """Count an input that was refused before it became a cloud (malformed message, disabled node...)."""
        if role not in self.roles():
            raise ValueError(f"mode '{self.mode}' consumes {' and '.join(self.roles())} clouds, got a {role}")
        with self._lock:
            self._ledger.receive(role)
            self._ledger.settle(role, reason)

    def submit(self, cloud: StampedCloud) -> str:
        """Admit a cloud and pair it; return '' when it entered the pipeline, else the reason it was dropped."""
        if cloud.role not in self.roles():
            raise ValueError(f"mode '{self.mode}' consumes {' and '.join(self.roles())} clouds, got a {cloud.role}")
        with self._lock:
            self._ledger.receive(cloud.role)
            reason = self._admission(cloud)
            if reason:
                self._ledger.settle(cloud.role, reason)
                return reason
            self._last_stamp[cloud.role] = cloud.stamp_ns
            if self.mode == "pair":
                self._submit_pair(cloud)
            elif self.mode == "latest_target":
                self._submit_latest(cloud)
            else:
                self._enqueue(Job(cloud, cloud, self.mode))
            return ""

    def _admission(self, cloud: StampedCloud) -> str:
        if cloud.stamp_ns <= 0:
            return STAMP_ZERO
        last = self._last_stamp.get(cloud.role)
        if last is not None and cloud.stamp_ns <= last:
            return STAMP_NOT_INCREASING
        expected = self.expected_frames[cloud.role]
        if not cloud.frame_id or (expected and cloud.frame_id != expected):
            return FRAME_MISMATCH
        if self.mode == "sequential":
            if self._seq.frame_id is None:
                self._seq.frame_id = cloud.frame_id
            elif cloud.frame_id != self._seq.frame_id:
                return FRAME_MISMATCH
        return ""

    def _submit_pair(self, cloud: StampedCloud) -> None:
        pairs, drops = self._pairer.add(cloud)
        for dropped, reason in drops:
            self._ledger.settle(dropped.role, reason)
        for source, target in pairs:
            self._enqueue(Job(source, target, self.mode))

    def _submit_latest(self, cloud: StampedCloud) -> None:
        if cloud.role == TARGET:
            self._retire_shared()
            self._shared = _SharedTarget(cloud)
            return
        if self._shared is None:
            self._ledger.settle(SOURCE, NO_TARGET)
            return
        self._shared.live_jobs += 1
        self._enqueue(Job(cloud, self._shared.cloud, self.mode, _shared=self._shared))

    def _retire_shared(self) -> None:
        """Replace the latest target: settle it now, or once the last job that uses it is done."""
        if self._shared is None:
            return
        self._shared.retired = True
        self._retired_in_use.append(self._shared)
        self._settle_shared(self._shared)
        self._shared = None

    def _release_shared(self, shared: _SharedTarget, used: bool) -> None:
        """One job that used ``shared`` is done (processed when ``used``, else discarded)."""
        shared.live_jobs -= 1
        shared.used = shared.used or used
        self._settle_shared(shared)

    def _settle_shared(self, shared: _SharedTarget) -> None:
        """Give a retired latest target its outcome once no queued job refers to it any more."""
        if shared.retired and shared.live_jobs == 0:
            self._ledger.settle(TARGET, REGISTERED if shared.used else SUPERSEDED)
            self._retired_in_use.remove(shared)

    def _enqueue(self, job: Job) -> None:
        if len(self._jobs) >= self.queue_size:
            self._discard(self._jobs.popleft(), QUEUE_FULL)
        self._jobs.append(job)

    def _discard(self, job: Job, reason: str) -> None:
        """Settle a job that will never run: its source, and its target where the target belongs to it alone."""
        self._ledger.settle(SOURCE, reason)
        if self.mode == "pair":
            self._ledger.settle(TARGET, reason)
        elif job._shared is not None:
            self._release_shared(job._shared, used=False)

    # ---- the worker's side ----------------------------------------------------------------------------------
    def next_job(self) -> Job | None:
        """The oldest queued job, or None; in sequential mode the first scan becomes the keyframe (counted)."""
        with self._lock:
            while self._jobs:
                job = self._jobs.popleft()
                if self.mode == "sequential":
                    if self._seq.keyframe is None:
                        self._seq.keyframe = job.source
                        self._ledger.settle(SOURCE, KEYFRAME)
                        continue
                    job.target = self._seq.keyframe
                    job.world_T_keyframe = self._seq.world_T_keyframe.copy()
                    job.initial_guess = None if self._seq.last_motion is None else self._seq.last_motion.copy()
                self._in_flight += 1
                return job
            return None

    def finish(self, job: Job, T_target_source: np.ndarray, accepted: bool) -> np.ndarray | None:
        """Record a processed job; in sequential mode return the scan's accumulated pose when it was accepted."""
        with self._lock:
            if job.finished:
                raise ValueError("this job was already finished")
            job.finished = True
            self._in_flight -= 1
            self._ledger.settle(SOURCE, REGISTERED)
            if self.mode == "pair":
                self._ledger.settle(TARGET, REGISTERED)
            elif job._shared is not None:
                self._release_shared(job._shared, used=True)
            # A reset while the job ran replaced the keyframe: the result no longer extends the odometry.
            if self.mode != "sequential" or not accepted or job.target is not self._seq.keyframe:
                return None
            return self._advance(job, np.asarray(T_target_source, dtype=float))

    def _advance(self, job: Job, keyframe_T_scan: np.ndarray) -> np.ndarray:
        seq = self._seq
        world_T_scan = seq.world_T_keyframe @ keyframe_T_scan
        seq.scans_since_keyframe += 1
        seq.last_motion = keyframe_T_scan
        if self.keyframe_policy.is_new_keyframe(keyframe_T_scan, seq.scans_since_keyframe):
            seq.keyframe = job.source
            seq.world_T_keyframe = world_T_scan
            seq.scans_since_keyframe = 0
            seq.last_motion = None
        return world_T_scan

    def reset(self) -> int:
        """Drop everything waiting (reason ``reset``) and restart the streams and the odometry.

        Returns how many inputs the reset settled (the dropped ones and a latest target it retired).
        """
        with self._lock:
            before = self._ledger.total_settled()
            for cloud in self._pairer.clear():
                self._ledger.settle(cloud.role, RESET)
            while self._jobs:
                self._discard(self._jobs.popleft(), RESET)
            self._retire_shared()
            self._last_stamp.clear()
            self._seq = _Sequential()
            return self._ledger.total_settled() - before

    # ---- reporting ------------------------------------------------------------------------------------------
    def _pending(self) -> dict[str, int]:
        waiting = self._pairer.pending()
        sources = waiting[SOURCE] + len(self._jobs) + self._in_flight
        targets = waiting[TARGET]
        if self.mode == "pair":
            targets += len(self._jobs) + self._in_flight
        else:
            targets += len(self._retired_in_use) + (self._shared is not None)
        return {SOURCE: sources, TARGET: targets}

    def accounting(self) -> Accounting:
        """Where every input went so far (consistent snapshot)."""
        with self._lock:
            return self._ledger.snapshot(self._pending())

    @property
    def queued_jobs(self) -> int:
        """Jobs waiting for the worker."""
        with self._lock:
            return len(self._jobs)

    def has_keyframe(self) -> bool:
        """Whether sequential mode holds a keyframe (False in the other modes)."""
        with self._lock:
            return self._seq.keyframe is not None
