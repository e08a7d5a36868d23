"""The rclpy registration node: a thin adapter between ROS topics and the ROS-free core.

Inputs are converted and handed to :class:`flat_ros.pairing.PairingEngine` by a fast callback group; a separate
callback group runs the registrar on the jobs it produces (woken by a guard condition, so inference never blocks
parameter or service calls); results are judged by :func:`flat_ros.quality.assess` and published. Every anomaly is
counted in /diagnostics and logged once per kind (then at most every ``LOG_THROTTLE_S`` seconds).
"""
from __future__ import annotations

import functools
import gc
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (QoSDurabilityPolicy, QoSPolicyKind, QoSProfile, QoSReliabilityPolicy, qos_policy_name_from_kind,
                       qos_profile_sensor_data)
from rclpy.qos_overriding_options import QoSOverridingOptions
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from flat_ros import interface, pairing
from flat_ros.io.pointcloud2 import XYZ, point_dtype, read_xyz
from flat_ros.pairing import Job, PairingEngine, StampedCloud, admit_points
from flat_ros.quality import QualityReport, VerdictTally, assess, publishable_covariance
from flat_ros.registration.factory import build_registrar
from flat_ros.registration.result import Registrar, RegistrationResult
from flat_ros.ros import messages, parameters
from flat_ros.ros.input_health import InputHealth

LOG_THROTTLE_S = 10.0
HARDWARE_ID = "flat_ros"
OUT_OF_MEMORY = "out_of_memory"
NO_XYZ = "no_xyz"
INTERNAL_ERROR = "internal_error"
#: Drops decided inside the pairing engine (not at the input callback), logged from the diagnostics timer.
PAIRING_DROPS = (pairing.QUEUE_FULL, pairing.NO_PARTNER, pairing.NO_TARGET)
INPUT_QOS_POLICIES = (QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH, QoSPolicyKind.RELIABILITY,
                      QoSPolicyKind.DURABILITY)


def process_memory_mb() -> tuple[float, float]:
    """(resident, anonymous resident) memory of this process in MiB.

    The anonymous part (heap, arrays, tensors) is what grows with a leak; the rest of the resident set is mapped
    library code that the kernel drops and reloads under memory pressure. Outside Linux both are the peak RSS.
    """
    try:
        with open("/proc/self/status", "r", encoding="ascii") as handle:
            fields = dict(line.split(":", 1) for line in handle if ":" in line)
        return int(fields["VmRSS"].split()[0]) / 1024.0, int(fields["RssAnon"].split()[0]) / 1024.0
    except (OSError, KeyError, ValueError):
        import resource
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        return peak, peak


def describe_qos(profile: QoSProfile) -> str:
    """A one-line summary of the QoS policies that decide whether two endpoints talk."""
    return (f"reliability={profile.reliability.name.lower()} durability={profile.durability.name.lower()} "
            f"history={profile.history.name.lower()} depth={profile.depth}")


def is_out_of_memory(error: BaseException) -> bool:
    """MemoryError, torch's OutOfMemoryError, or a RuntimeError that says 'out of memory' (older CUDA paths)."""
    if isinstance(error, MemoryError) or type(error).__name__ == "OutOfMemoryError":
        return True
    return isinstance(error, RuntimeError) and "out of memory" in str(error).lower()


def release_memory() -> None:
    """Give freed memory back after an out-of-memory error (the CUDA cache too, if torch is loaded)."""
    gc.collect()
    torch = sys.modules.get("torch")
    if torch is not None and torch.cuda.is_available():
        torch.cuda.empty_cache()


def guarded(callback: Callable[..., None]) -> Callable[..., None]:
    """Wrap a node callback so that an unexpected exception is counted and logged instead of ending the spin.

    An exception escaping a callback stops rclpy's executor, which would silently end all processing.
    """
    @functools.wraps(callback)
    def wrapper(self: "RegistrationNode", *args: Any) -> None:
        try:
            callback(self, *args)
        except Exception as error:  # noqa: BLE001 - the node must keep running whatever a callback hits
            self.events.report(INTERNAL_ERROR, f"{callback.__name__} raised {type(error).__name__}: {error}")
    return wrapper


class EventLog:
    """Counts anomalies by kind and logs each kind once, then at most every ``throttle_s`` seconds with a tally."""

    def __init__(self, log: Callable[[str], None], throttle_s: float = LOG_THROTTLE_S) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._log = log
        self._throttle_s = throttle_s
        self._last: dict[str, float] = {}
        self._unlogged: Counter[str] = Counter()

    def report(self, kind: str, message: str, count: int = 1) -> None:
        """Count ``count`` occurrences of ``kind`` and log ``message`` unless this kind was logged recently."""
        with self._lock:
            self._counts[kind] += count
            now = time.monotonic()
            if kind in self._last and now - self._last[kind] < self._throttle_s:
                self._unlogged[kind] += count
                return
            suppressed = self._unlogged.pop(kind, 0)
            total = self._counts[kind]
            self._last[kind] = now
        tally = f" ({suppressed} more since the last report)" if suppressed else ""
        self._log(f"[{kind}] {message}{tally}; total {total}")

    def counts(self) -> dict[str, int]:
        """A copy of the counts by kind."""
        with self._lock:
            return dict(self._counts)


@dataclass
class LastResult:
    """The newest result's verdict and figures, as /diagnostics shows them."""

    level: bytes = DiagnosticStatus.STALE
    message: str = "no result yet"
    figures: dict[str, Any] = field(default_factory=dict)


class RegistrationNode(Node):
    """Registers PointCloud2 pairs with a :class:`Registrar` and publishes poses, correspondences and diagnostics.

    ``registrar`` replaces the one the parameters would build (for embedding the node in tests or tools).
    """

    def __init__(self, node_name: str = interface.NODE_NAME, *, registrar: Registrar | None = None,
                 **node_kwargs: Any) -> None:
        super().__init__(node_name, **node_kwargs)
        self._values = parameters.declare(self)
        self._thresholds = parameters.thresholds(self._values)
        self._registrar_kwargs = parameters.registrar_kwargs(self._values)
        self._registrar = registrar if registrar is not None else self._build_registrar(self._registrar_kwargs)
        self._cpu_registrar: Registrar | None = None
        ignored = parameters.flat_only_settings(self._values)
        if ignored:
            self.get_logger().warning(f"parameters {ignored} apply to method 'flat' only; "
                                      f"{self._values['method']} ignores them")
        mode = str(self._values["mode"])
        self.engine = PairingEngine(mode, float(self._values["sync_tolerance"]), int(self._values["queue_size"]),
                                    parameters.keyframe_policy(self._values),
                                    {pairing.SOURCE: str(self._values["source_frame"]),
                                     pairing.TARGET: str(self._values["target_frame"])})
        self.events = EventLog(self.get_logger().warning)
        self._results_lock = threading.Lock()
        self._tally = VerdictTally()
        self._last = LastResult()
        self.enabled = True
        self._rng = np.random.default_rng(0)
        self._memory_start_mb = process_memory_mb()
        self._input_delay_s: dict[str, float] = {}
        self._logged_drops: Counter[str] = Counter()
        self._known_publishers: set[tuple[str, bytes]] = set()
        self._input_group = MutuallyExclusiveCallbackGroup()
        self._inference_group = MutuallyExclusiveCallbackGroup()
        self._control_group = MutuallyExclusiveCallbackGroup()
        self.input_health = InputHealth(float(self._values["input_silence_timeout"]))
        self._make_inputs()
        self._make_outputs(mode)
        self._wake = self.create_guard_condition(self._work, callback_group=self._inference_group)
        self.create_service(SetBool, "~/enable", self._on_enable, callback_group=self._control_group)
        self.create_service(Trigger, f"~/{interface.RESET}", self._on_reset, callback_group=self._control_group)
        self._diag_timer = self.create_timer(float(self._values["diagnostics_period"]), self._publish_diagnostics,
                                             callback_group=self._control_group)
        self.add_on_set_parameters_callback(self._check_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._tf_broadcaster = self._make_tf_broadcaster()
        self._log_start()

    # ---- construction ---------------------------------------------------------------------------------------
    @staticmethod
    def _build_registrar(kwargs: dict[str, Any]) -> Registrar:
        try:
            return build_registrar(**kwargs)
        except (ValueError, FileNotFoundError, KeyError, ImportError, RuntimeError) as error:
            raise ValueError(f"cannot build the '{kwargs['method']}' registrar: {error}") from error

    def _make_inputs(self) -> None:
        self.subscriptions_by_role = {}
        for role in self.engine.roles():
            topic = f"~/{role}"
            qos = QoSProfile(**{k: getattr(qos_profile_sensor_data, k)
                                for k in ("history", "depth", "reliability", "durability")})
            events = SubscriptionEventCallbacks(incompatible_qos=functools.partial(self._on_incompatible_qos, role),
                                                message_lost=functools.partial(self._on_message_lost, role))
            self.subscriptions_by_role[role] = self.create_subscription(
                PointCloud2, topic, functools.partial(self._on_cloud, role), qos,
                callback_group=self._input_group, event_callbacks=events,
                qos_overriding_options=QoSOverridingOptions(INPUT_QOS_POLICIES))
            self.input_health.watch(role, self.subscriptions_by_role[role].topic_name)

    def _make_outputs(self, mode: str) -> None:
        def publisher(msg_type: type, topic: str) -> Any:
            events = PublisherEventCallbacks(incompatible_qos=functools.partial(self._on_incompatible_qos, topic))
            return self.create_publisher(msg_type, topic, 10, event_callbacks=events,
                                         qos_overriding_options=QoSOverridingOptions.with_default_policies())

        self.pub_pose = publisher(PoseStamped, f"~/{interface.POSE}")
        self.pub_pose_cov = publisher(PoseWithCovarianceStamped, f"~/{interface.POSE_WITH_COVARIANCE}")
        self.pub_transform = publisher(TransformStamped, f"~/{interface.TRANSFORM}")
        self.pub_correspondences = publisher(PointCloud2, f"~/{interface.CORRESPONDENCES}")
        self.pub_aligned = publisher(PointCloud2, f"~/{interface.ALIGNED}")
        self.pub_markers = publisher(MarkerArray, f"~/{interface.MARKERS}")
        self.pub_quality = publisher(DiagnosticArray, f"~/{interface.QUALITY}")
        self.pub_accumulated = (publisher(PoseStamped, f"~/{interface.ACCUMULATED_POSE}") if mode == "sequential"
                                else None)
        self.pub_diagnostics = publisher(DiagnosticArray, interface.DIAGNOSTICS_TOPIC)

    def _make_tf_broadcaster(self) -> Any:
        if not self._values["publish_tf"]:
            return None
        try:
            from tf2_ros import TransformBroadcaster
        except ImportError:
            self.get_logger().warning("publish_tf is true but tf2_ros is not installed: ~/transform only")
            return None
        return TransformBroadcaster(self)

    def _log_start(self) -> None:
        log = self.get_logger()
        log.info(f"mode={self.engine.mode} method={self._registrar.name} device={self._registrar.device} "
                 f"refinement={getattr(self._registrar, 'refine_method', 'none')} "
                 f"queue_size={self._values['queue_size']} "
                 f"sync_tolerance={self._values['sync_tolerance']}s use_sim_time="
                 f"{self.get_parameter('use_sim_time').value}")
        if getattr(self._registrar, "trained", True) is False:
            log.warning("the FLAT model has no weights (untrained): its poses are meaningless until weights are "
                        "given (parameter 'weights') or shipped with the preset")
        for sub in self.subscriptions_by_role.values():
            log.info(f"subscribing {sub.topic_name} requesting QoS {describe_qos(sub.qos_profile)}")
        for pub in (self.pub_pose, self.pub_correspondences, self.pub_diagnostics):
            log.info(f"publishing {pub.topic_name} offering QoS {describe_qos(pub.qos_profile)}")
        self._log_new_publishers()

    # ---- inputs ---------------------------------------------------------------------------------------------
    @guarded
    def _on_cloud(self, role: str, msg: PointCloud2) -> None:
        self.input_health.record_arrival(role, time.monotonic())
        if not self.enabled:
            self.engine.drop_input(role, pairing.DISABLED)
            return
        try:
            cloud = self._admit(role, msg)
        except Exception as error:  # noqa: BLE001 - count the input even when conversion hits a bug
            self._refuse(role, INTERNAL_ERROR, f"reading a {role} cloud raised {type(error).__name__}: {error}")
            return
        if cloud is None:
            return
        reason = self.engine.submit(cloud)
        if reason:
            self.events.report(reason, f"{role} cloud stamped {cloud.stamp_ns * 1e-9:.3f} s in frame "
                                       f"'{cloud.frame_id}' dropped: {reason.replace('_', ' ')}")
            return
        self._input_delay_s[role] = (self.get_clock().now().nanoseconds - cloud.stamp_ns) * 1e-9
        self._wake.trigger()

    def _admit(self, role: str, msg: PointCloud2) -> StampedCloud | None:
        """Convert and check one input; None (counted and logged) when its content is unusable."""
        stamp_ns = messages.to_ns(msg.header.stamp)
        try:
            names = point_dtype(msg).names
            missing = [axis for axis in XYZ if axis not in names]
            if missing:
                self._refuse(role, NO_XYZ, f"{role} cloud has no field(s) {missing} (fields: {list(names)})")
                return None
            points, reason, capped = admit_points(read_xyz(msg), int(self._values["min_points"]),
                                                  int(self._values["max_input_points"]), self._rng)
        except ValueError as error:
            self._refuse(role, pairing.MALFORMED, f"{role} cloud is malformed: {error}")
            return None
        except MemoryError:
            release_memory()
            self._refuse(role, OUT_OF_MEMORY, f"out of memory while reading a {role} cloud of "
                                              f"{msg.width * msg.height} points")
            return None
        if points is None:
            self._refuse(role, reason, f"{role} cloud stamped {stamp_ns * 1e-9:.3f} s: {reason.replace('_', ' ')}")
            return None
        if capped:
            self.events.report("capped", f"{role} cloud of {msg.width * msg.height} points subsampled to "
                                         f"max_input_points={self._values['max_input_points']}")
        return StampedCloud(stamp_ns, msg.header.frame_id, points, role)

    def _refuse(self, role: str, reason: str, message: str) -> None:
        self.engine.drop_input(role, reason)
        self.events.report(reason, message)

    def _on_incompatible_qos(self, endpoint: str, event: Any) -> None:
        policy = qos_policy_name_from_kind(event.last_policy_kind)
        self.events.report(f"incompatible_qos_{endpoint.strip('~/')}",
                           f"an endpoint on {endpoint} has incompatible QoS (policy {policy}): they exchange nothing; "
                           f"align them with the qos_overrides parameters", count=max(1, event.total_count_change))

    def _on_message_lost(self, role: str, event: Any) -> None:
        """The middleware lost samples of a best-effort input in transport: count them, warn with the fix."""
        count = max(1, event.total_count_change)
        self.events.report(f"lost_{role}", self.input_health.record_loss(role, count, time.monotonic()), count=count)

    def _check_input_silence(self) -> None:
        """Track matched publishers per input; log once when one has been silent past input_silence_timeout."""
        now = time.monotonic()
        for role, sub in self.subscriptions_by_role.items():
            warning = self.input_health.update_publishers(role, sub.get_publisher_count(), now)
            if warning:
                self.get_logger().warning(warning)

    def _log_new_publishers(self) -> None:
        """Log the offered QoS of each newly discovered publisher on an input topic, flagging mismatches."""
        for role, sub in self.subscriptions_by_role.items():
            wanted = sub.qos_profile
            for info in self.get_publishers_info_by_topic(sub.topic_name):
                key = (role, bytes(info.endpoint_gid))
                if key in self._known_publishers:
                    continue
                self._known_publishers.add(key)
                offered = info.qos_profile
                problem = ""
                if (wanted.reliability == QoSReliabilityPolicy.RELIABLE
                        and offered.reliability == QoSReliabilityPolicy.BEST_EFFORT):
                    problem = " INCOMPATIBLE: best-effort publisher, reliable subscription"
                elif (wanted.durability == QoSDurabilityPolicy.TRANSIENT_LOCAL
                      and offered.durability == QoSDurabilityPolicy.VOLATILE):
                    problem = " INCOMPATIBLE: volatile publisher, transient-local subscription"
                text = (f"publisher {info.node_namespace.rstrip('/')}/{info.node_name} on {sub.topic_name} offers "
                        f"QoS {describe_qos(offered)}; this node requests {describe_qos(wanted)}{problem}")
                if problem:
                    self.get_logger().error(text)
                else:
                    self.get_logger().info(text)

    # ---- inference ------------------------------------------------------------------------------------------
    @guarded
    def _work(self) -> None:
        while self.context.ok():
            job = self.engine.next_job()
            if job is None:
                return
            try:
                self._process(job)
            except Exception as error:  # noqa: BLE001 - a bug in one job must not stall the queue
                if not job.finished:
                    self.engine.finish(job, np.eye(4), accepted=False)
                self.events.report(INTERNAL_ERROR, f"processing the cloud stamped {job.source.stamp_ns * 1e-9:.3f} s "
                                                   f"raised {type(error).__name__}: {error}")

    def _process(self, job: Job) -> None:
        started = time.perf_counter()
        result = self._register(job)
        report = assess(result, self._thresholds)
        if not result.success:
            self.events.report("registration_failed", f"registration of the cloud stamped "
                                                      f"{job.source.stamp_ns * 1e-9:.3f} s failed: {result.reason}")
        accumulated = self.engine.finish(job, result.T_target_source, report.accepted)
        self._publish_result(job, result, report, accumulated)
        latency_s = (self.get_clock().now().nanoseconds - job.source.stamp_ns) * 1e-9
        figures: dict[str, Any] = {"stamp": f"{job.source.stamp_ns * 1e-9:.9f}", **report.as_dict(),
                                   "stamp_gap_s": job.stamp_gap_s, "latency_s": latency_s,
                                   "processing_s": time.perf_counter() - started,
                                   "source_points": len(job.source.points), "target_points": len(job.target.points),
                                   **{f"time_{k}_s": v for k, v in result.timings.items()}}
        level = DiagnosticStatus.OK if report.accepted else (
            DiagnosticStatus.WARN if result.success else DiagnosticStatus.ERROR)
        with self._results_lock:
            self._tally.record(report)
            self._last = LastResult(level, report.reason, figures)

    def _register(self, job: Job) -> RegistrationResult:
        """Run the registrar; on out-of-memory retry once with half the points (on CPU when it ran on CUDA)."""
        source, target = job.source.points, job.target.points
        try:
            return self._registrar.register(source, target, job.initial_guess)
        except Exception as error:  # the node must survive any registrar failure
            if not is_out_of_memory(error):
                return self._registration_error(error)
            oom = error
        release_memory()
        half_source, half_target = source[::2], target[::2]
        registrar = self._fallback_registrar()
        self.events.report(OUT_OF_MEMORY, f"out of memory registering {len(source)} onto {len(target)} points "
                                          f"({oom}); retrying with half the points on {registrar.device}")
        try:
            result = registrar.register(half_source, half_target, job.initial_guess)
        except Exception as error:  # the retry may fail the same way
            release_memory()
            if is_out_of_memory(error):
                return RegistrationResult.failed(f"out of memory even with {len(half_source)} points",
                                                 self._registrar.name, registrar.device)
            return self._registration_error(error)
        result.warnings.append(f"registered on half the points after running out of memory ({oom})")
        return result

    def _fallback_registrar(self) -> Registrar:
        if not str(self._registrar.device).startswith("cuda"):
            return self._registrar
        if self._cpu_registrar is None:
            self._cpu_registrar = self._build_registrar({**self._registrar_kwargs, "device": "cpu"})
        return self._cpu_registrar

    def _registration_error(self, error: Exception) -> RegistrationResult:
        self.events.report("registration_error", f"the registrar raised {type(error).__name__}: {error}")
        return RegistrationResult.failed(f"registrar raised {type(error).__name__}: {error}", self._registrar.name,
                                         self._registrar.device)

    # ---- outputs --------------------------------------------------------------------------------------------
    def _publish_result(self, job: Job, result: RegistrationResult, report: QualityReport,
                        accumulated: np.ndarray | None) -> None:
        stamp = job.source.stamp_ns
        frame = job.target.frame_id
        T = result.T_target_source
        self.pub_quality.publish(messages.diagnostic_array(stamp, [self._quality_status(job, report)], frame))
        self.pub_correspondences.publish(messages.correspondence_cloud(result, stamp, frame))
        if not (report.accepted or self._values["publish_rejected"]):
            return
        self.pub_pose.publish(messages.pose_stamped(T, stamp, frame))
        covariance = publishable_covariance(result.covariance, report.accepted)
        self.pub_pose_cov.publish(messages.pose_with_covariance(T, covariance, stamp, frame))
        if self.engine.mode == "sequential":
            if accumulated is not None and self.pub_accumulated is not None:
                odom = str(self._values["odom_frame"])
                self.pub_accumulated.publish(messages.pose_stamped(accumulated, stamp, odom))
                self._publish_transform(messages.transform_stamped(accumulated, stamp, odom, job.source.frame_id))
        else:
            self._publish_transform(messages.transform_stamped(T, stamp, frame, job.source.frame_id))
        if self.pub_aligned.get_subscription_count() > 0:
            self.pub_aligned.publish(messages.aligned_cloud(job.source.points, T, stamp, frame))
        if self.pub_markers.get_subscription_count() > 0:
            self.pub_markers.publish(messages.correspondence_markers(result, T, stamp, frame,
                                                                     int(self._values["max_marker_lines"])))

    def _publish_transform(self, msg: TransformStamped) -> None:
        self.pub_transform.publish(msg)
        if self._tf_broadcaster is not None:
            self._tf_broadcaster.sendTransform(msg)

    def _quality_status(self, job: Job, report: QualityReport) -> DiagnosticStatus:
        level = DiagnosticStatus.OK if report.accepted else DiagnosticStatus.WARN
        values = {"source_stamp": f"{job.source.stamp_ns * 1e-9:.9f}", "source_frame": job.source.frame_id,
                  "target_stamp": f"{job.target.stamp_ns * 1e-9:.9f}", "target_frame": job.target.frame_id,
                  **report.as_dict()}
        return messages.diagnostic_status(f"{self.get_name()}: quality", HARDWARE_ID, level,
                                          "accepted" if report.accepted else f"rejected: {report.reason}", values)

    # ---- diagnostics ----------------------------------------------------------------------------------------
    @guarded
    def _publish_diagnostics(self) -> None:
        self._log_new_publishers()
        self._check_input_silence()
        counts = self.engine.accounting()
        self._log_pairing_drops(counts.dropped())
        now_ns = self.get_clock().now().nanoseconds
        self.pub_diagnostics.publish(messages.diagnostic_array(now_ns, self.diagnostic_statuses(counts)))

    def _log_pairing_drops(self, dropped: dict[str, int]) -> None:
        for reason in PAIRING_DROPS:
            new = dropped.get(reason, 0) - self._logged_drops[reason]
            if new > 0:
                self._logged_drops[reason] += new
                self.events.report(reason, f"inputs dropped: {reason.replace('_', ' ')} "
                                           f"(queue_size={self._values['queue_size']}, "
                                           f"sync_tolerance={self._values['sync_tolerance']} s)", count=new)

    def diagnostic_statuses(self, counts: pairing.Accounting) -> list[DiagnosticStatus]:
        """The node's /diagnostics statuses: pipeline accounting, last result, errors, resources."""
        name = self.get_name()
        pipeline: dict[str, Any] = {"enabled": self.enabled, "mode": self.engine.mode, "balanced": counts.balanced,
                                    "queued_jobs": self.engine.queued_jobs}
        for role in self.engine.roles():
            pipeline[f"{role}_received"] = counts.received.get(role, 0)
            pipeline[f"{role}_pending"] = counts.pending.get(role, 0)
            if role in self._input_delay_s:
                pipeline[f"{role}_input_delay_s"] = self._input_delay_s[role]
            for outcome, n in sorted(counts.outcomes.get(role, {}).items()):
                key = outcome if outcome in pairing.USED_OUTCOMES else f"dropped_{outcome}"
                pipeline[f"{role}_{key}"] = n
            pipeline.update(self.input_health.values(role, time.monotonic()))
        dropped = sum(counts.dropped().values())
        pipeline["dropped_total"] = dropped
        pipeline["capped_inputs"] = self.events.counts().get("capped", 0)
        input_problems = self.input_health.problems(time.monotonic())
        pipe_level = DiagnosticStatus.OK if self.enabled and not input_problems else DiagnosticStatus.WARN
        pipe_message = "; ".join(input_problems) or (f"{dropped} dropped" if dropped else "ok")
        with self._results_lock:
            result_values = {**self._tally.as_dict(), **self._last.figures}
            last = self._last
        errors = dict(sorted(self.events.counts().items()))
        rss, anon = process_memory_mb()
        resources = {"method": self._registrar.name, "device": self._registrar.device,
                     "trained": getattr(self._registrar, "trained", True), "rss_mb": rss, "rss_anon_mb": anon,
                     "rss_start_mb": self._memory_start_mb[0], "rss_anon_start_mb": self._memory_start_mb[1]}
        return [
            messages.diagnostic_status(f"{name}: pipeline", HARDWARE_ID, pipe_level,
                                       pipe_message, pipeline),
            messages.diagnostic_status(f"{name}: last result", HARDWARE_ID, last.level, last.message, result_values),
            messages.diagnostic_status(f"{name}: events", HARDWARE_ID,
                                       DiagnosticStatus.WARN if errors else DiagnosticStatus.OK,
                                       ", ".join(f"{k}={v}" for k, v in errors.items()) or "none", errors),
            messages.diagnostic_status(f"{name}: resources", HARDWARE_ID, DiagnosticStatus.OK,
                                       f"{resources['rss_mb']:.0f} MiB resident", resources),
        ]

    # ---- services and parameters ----------------------------------------------------------------------------
    def _on_enable(self, request: SetBool.Request, response: SetBool.Response) -> SetBool.Response:
        self.enabled = bool(request.data)
        response.success = True
        response.message = "enabled" if self.enabled else "disabled: inputs are counted as dropped (disabled)"
        self.get_logger().info(response.message)
        return response

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        settled = self.engine.reset()
        response.success = True
        response.message = f"reset: {settled} waiting input(s) settled, stamps and odometry restarted"
        self.get_logger().info(response.message)
        return response

    def _check_parameters(self, changes: list[Parameter]) -> SetParametersResult:
        ours = {p.name: p.value for p in changes if p.name in parameters.SPEC_BY_NAME}
        if not ours:
            return SetParametersResult(successful=True)
        return parameters.live_update_result(self._values, ours)

    def _apply_parameters(self, changes: list[Parameter]) -> None:
        ours = {p.name: p.value for p in changes if p.name in parameters.SPEC_BY_NAME}
        if not ours:
            return
        self._values = {**self._values, **ours}
        self._thresholds = parameters.thresholds(self._values)
        self.engine.tolerance_s = float(self._values["sync_tolerance"])
        self.input_health.timeout_s = float(self._values["input_silence_timeout"])
        self.engine.keyframe_policy = parameters.keyframe_policy(self._values)
        self.get_logger().info(f"parameters updated: {ours}")
