"""Replay a bag through a running registration node over DDS, and evaluate what the node publishes.

bag-eval calls a registrar in-process; bag-play puts the deployed node in its place. :class:`NodeRegistrar` has the
:class:`~flat_ros.registration.result.Registrar` interface, but each ``register`` call publishes the pair's clouds
to the node (after a ``/clock`` tick at their bag stamp, for nodes with ``use_sim_time``) and waits for the node's
verdict (``~/quality``), correspondences and pose. So :func:`flat_ros.evaluation.bag_eval.evaluate_bag` and
:func:`flat_ros.evaluation.loop_closure.check_loops` give the node exactly the tables, summary and plots they give
an in-process registrar. :class:`NodeLink` is the rclpy side; it also records every output of the node into a bag.
rclpy is imported only when a link is opened, so this module imports without ROS.

How pairs are sent depends on the node's ``mode`` (read from its parameters):

- ``sequential``: scans go to ``~/source`` in order, with their bag stamps. The node registers each scan onto its
  keyframe, so every scan must be a keyframe (``keyframe_distance``, ``keyframe_angle_deg`` and ``keyframe_count``
  all 0) and each pair's target must be the previous pair's source (policies consecutive, every_k, keyframes).
- ``pair``: each pair is a request, as a loop-closure front end sends candidates: the target to ``~/target`` and the
  source to ``~/source``, both stamped with the source's bag stamp (1 ms after the previous request when that would
  not increase, e.g. a candidates file that lists a source twice), so the node pairs them within any tolerance.
- ``latest_target`` registers each source onto whichever target arrived last, an order that a replay cannot
  guarantee across two DDS topics; such a node is refused with that explanation.

The node is reset (``~/reset``) before the replay, so that stamps from an earlier run do not count as going back.
A pair counts as registered when the node ACCEPTED it (what a consumer of ``~/pose`` gets); a rejection carries the
node's reason and, like any failed registration, the identity transform.
"""
from __future__ import annotations

import importlib
import json
import queue
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from flat_ros.bags.ground_truth import pose_to_matrix
from flat_ros.bags.pair_policies import Pair
from flat_ros.bags.reader import POINTCLOUD2, CloudFrame, default_typestore, stamp_to_ns
from flat_ros.bags.writer import POSE_STAMPED, BagWriter
from flat_ros.evaluation.bag_eval import EvalInputs
from flat_ros.interface import (ACCUMULATED_POSE, CORRESPONDENCES, DIAGNOSTICS_TOPIC, NODE_NAME, POSE,
                                POSE_WITH_COVARIANCE, QUALITY, RESET, TRANSFORM)
from flat_ros.io.correspondence_cloud import read_correspondence_cloud
from flat_ros.io.pointcloud2 import create_xyz_cloud
from flat_ros.pairing import SOURCE, TARGET
from flat_ros.registration.result import Correspondences, RegistrationResult

SUPPORTED_MODES = ("pair", "sequential")
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
#: The node's outputs (private topic names) that are recorded, with their types.
NODE_OUTPUTS = {POSE: POSE_STAMPED, POSE_WITH_COVARIANCE: "geometry_msgs/msg/PoseWithCovarianceStamped",
                TRANSFORM: "geometry_msgs/msg/TransformStamped", CORRESPONDENCES: POINTCLOUD2,
                QUALITY: DIAGNOSTIC_ARRAY, ACCUMULATED_POSE: POSE_STAMPED}
#: Outputs a result is assembled from (the verdict, the matches, the pose when accepted).
REPLY_OUTPUTS = (QUALITY, CORRESPONDENCES, POSE)
#: Node parameters bag-play reads before it sends anything.
SETTING_NAMES = ("mode", "method", "preset", "use_sim_time", "keyframe_distance", "keyframe_angle_deg",
                 "keyframe_count")
#: Spacing of pair-mode requests whose source stamp would not increase.
REQUEST_STEP_NS = 1_000_000
#: How far a stamp parsed from the verdict's text may be from the expected one (the text has 9 decimals of a float).
STAMP_TEXT_TOLERANCE_NS = 10_000


@dataclass(frozen=True)
class NodeAddress:
    """Where the node lives: its namespace ('' or '/robot') and name; its topics are ``<namespace>/<name>/<topic>``."""

    namespace: str = ""
    name: str = NODE_NAME

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"a node name is one non-empty word without '/', got {self.name!r}")
        namespace = self.namespace.strip()
        if namespace and not namespace.startswith("/"):
            namespace = "/" + namespace
        object.__setattr__(self, "namespace", namespace.rstrip("/"))

    @property
    def full_name(self) -> str:
        """The fully qualified node name, e.g. /robot/flat_registration_node."""
        return f"{self.namespace}/{self.name}"

    def topic(self, private: str) -> str:
        """The absolute name of the node's private topic ``~/<private>``."""
        return f"{self.full_name}/{private}"


@dataclass(frozen=True)
class NodeSettings:
    """The node parameters that decide how a replay must be sent and evaluated."""

    mode: str
    method: str
    preset: str
    use_sim_time: bool
    keyframe_distance: float
    keyframe_angle_deg: float
    keyframe_count: int

    def check(self) -> None:
        """Raise ValueError when a replay cannot drive a node with these settings, saying what to change."""
        if self.mode == "latest_target":
            raise ValueError("the node runs in latest_target mode, which registers each source onto whichever target "
                             "arrived last; a replay cannot order two DDS topics, so run the node with mode:=pair "
                             "(or sequential) for bag-play")
        if self.mode not in SUPPORTED_MODES:
            raise ValueError(f"the node reports mode '{self.mode}'; bag-play drives {' and '.join(SUPPORTED_MODES)}")
        if self.mode == "sequential" and (self.keyframe_distance or self.keyframe_angle_deg or self.keyframe_count):
            raise ValueError(f"the sequential node registers scans onto keyframes (keyframe_distance "
                             f"{self.keyframe_distance}, keyframe_angle_deg {self.keyframe_angle_deg}, keyframe_count "
                             f"{self.keyframe_count}); bag-play evaluates given pairs, so every scan must be a "
                             "keyframe: set all three to 0 (they are live: ros2 param set)")

    @property
    def roles(self) -> tuple[str, ...]:
        """The inputs the node reads in this mode."""
        return (SOURCE,) if self.mode == "sequential" else (TARGET, SOURCE)


def check_pairs(pairs: Sequence[Pair], mode: str, single_topic: bool) -> None:
    """Raise ValueError unless a node in ``mode`` registers exactly ``pairs`` when they are sent in order."""
    if not pairs:
        raise ValueError("no pairs to replay; check the policy options against the bag")
    if mode != "sequential":
        return
    if not single_topic:
        raise ValueError("a sequential node reads one topic; replay a two-topic bag into a node with mode:=pair")
    for number, (previous, pair) in enumerate(zip(pairs, pairs[1:]), start=1):
        if pair.target != previous.source:
            raise ValueError(f"a sequential node registers each scan onto the previous one, but pair {number} "
                             f"registers scan {pair.source} onto {pair.target}, not onto {previous.source}; use "
                             "--policy consecutive, every_k or keyframes, or a node with mode:=pair")


@dataclass
class NodeReply:
    """What the node published for one registration: its verdict values, correspondences and (if accepted) pose."""

    stamp_ns: int
    verdict: dict[str, str]
    correspondences: Any | None
    pose: Any | None

    @property
    def accepted(self) -> bool:
        """The node's verdict."""
        return self.verdict.get("accepted") == "True"

    @property
    def target_stamp_ns(self) -> int:
        """Stamp of the target the node registered onto (parsed from the verdict's decimal seconds)."""
        seconds, _, fraction = self.verdict["target_stamp"].partition(".")
        return int(seconds) * 1_000_000_000 + int((fraction + "000000000")[:9])

    def number(self, key: str) -> float:
        """A numeric verdict value (NaN when the node did not report it)."""
        try:
            return float(self.verdict[key])
        except (KeyError, ValueError):
            return float("nan")


def result_from_reply(reply: NodeReply, method: str, source: CloudFrame, target: CloudFrame,
                      seconds: float) -> RegistrationResult:
    """The node's outputs for one pair as a RegistrationResult: successful only when the node accepted it."""
    timings = {"node_round_trip": seconds}
    points = {"num_source_points": len(source.points), "num_target_points": len(target.points)}
    if not reply.accepted:
        return RegistrationResult.failed(f"rejected by the node: {reply.verdict.get('reason', 'no reason given')}",
                                         method, "node", timings, **points)
    if reply.pose is None:
        return RegistrationResult.failed("the node accepted the pair but its ~/pose did not arrive in time", method,
                                         "node", timings, **points)
    warnings = []
    if reply.pose.header.frame_id != target.frame_id:
        warnings.append(f"pose is in frame '{reply.pose.header.frame_id}', the target cloud in '{target.frame_id}'")
    if reply.correspondences is not None:
        matches, inliers = read_correspondence_cloud(reply.correspondences)
    else:
        matches, inliers = Correspondences.empty(), np.zeros(0, dtype=bool)
        warnings.append("the node's ~/correspondences did not arrive in time")
    rmse = reply.number("rmse")
    p_correct = reply.number("p_correct")   # -1: the node's registrar has no calibration; NaN: not reported
    return RegistrationResult(T_target_source=pose_to_matrix(reply.pose.pose), correspondences=matches,
                              inlier_mask=inliers, inlier_rmse=rmse if rmse >= 0 else float("inf"), timings=timings,
                              device="node", method=method, confidence=reply.number("confidence"),
                              warnings=warnings, p_correct=p_correct if p_correct >= 0 else None,
                              accepted=reply.accepted, **points)


class Recorder:
    """Writes messages into a new bag from a thread of its own: sqlite3 connections must stay in the thread that
    opened them, and the DDS callbacks that receive the messages must not wait on the disk."""

    def __init__(self, path: Path, storage: str, typestore: Any, custom_data: dict[str, str]) -> None:
        self._queue: queue.Queue[tuple[str, str, int, Any] | None] = queue.Queue()
        self._opened = threading.Event()
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._run, args=(path, storage, typestore, custom_data),
                                        name="bag-play-recorder", daemon=True)
        self._thread.start()
        self._opened.wait()
        if self._error is not None:
            raise self._error

    def _run(self, path: Path, storage: str, typestore: Any, custom_data: dict[str, str]) -> None:
        try:
            bag = BagWriter(path, storage, typestore)
        except Exception as error:  # handed to the constructor's thread, which raises it
            self._error = error
            self._opened.set()
            return
        self._opened.set()
        try:
            with bag:
                for key, value in custom_data.items():
                    bag.set_custom_data(key, value)
                while (item := self._queue.get()) is not None:
                    bag.write(*item)
        except Exception as error:  # reported by close(), in the caller's thread
            self._error = error

    def write(self, topic: str, msgtype: str, stamp_ns: int, message: Any) -> None:
        """Queue one message for the bag."""
        self._queue.put((topic, msgtype, stamp_ns, message))

    def close(self) -> None:
        """Write what is queued and finish the bag; raise RuntimeError when a write failed (the bag is dropped)."""
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            raise RuntimeError(f"recording the node's outputs failed: {self._error}") from self._error


def _message_class(msgtype: str) -> type:
    """The rclpy class of a ROS type name such as 'sensor_msgs/msg/PointCloud2'."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class NodeLink:
    """Our side of the DDS conversation with one node: input and /clock publishers, output recorders.

    Opens an rclpy context of its own on ``domain_id`` (None: $ROS_DOMAIN_ID) and spins a private node on a
    background thread. Use as a context manager.
    """

    def __init__(self, address: NodeAddress, *, domain_id: int | None = None, publish_clock: bool = True) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.address = address
        self.context = context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain_id)
        self._typestore = default_typestore()
        self._lock = threading.Condition()
        self._inbox: dict[tuple[str, int], Any] = {}
        self._recorder: Recorder | None = None
        self.pipeline: dict[str, str] = {}
        self.node = rclpy.create_node(f"bag_play_{address.name}", namespace=address.namespace or "/",
                                      context=context)
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        cloud_class = _message_class(POINTCLOUD2)
        self._inputs = {role: self.node.create_publisher(cloud_class, address.topic(role), reliable)
                        for role in (SOURCE, TARGET)}
        self._clock = (self.node.create_publisher(_message_class("rosgraph_msgs/msg/Clock"), "/clock",
                                                  QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
                       if publish_clock else None)
        listen = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self._outputs = {}
        for name, msgtype in {**NODE_OUTPUTS, DIAGNOSTICS_TOPIC: DIAGNOSTIC_ARRAY}.items():
            topic = name if name.startswith("/") else address.topic(name)
            self._outputs[name] = self.node.create_subscription(
                _message_class(msgtype), topic, self._listener(name, topic, msgtype), listen, raw=True)
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, name="bag-play-link", daemon=True)
        self._thread.start()

    def __enter__(self) -> "NodeLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- connection -----------------------------------------------------------------------------------------
    def connect(self, timeout_s: float, alive: Callable[[], None] | None = None) -> NodeSettings:
        """Read and check the node's settings, reset it, and wait until its inputs and outputs are matched.

        ``alive`` is called while waiting (e.g. to raise when a node process died). Raises RuntimeError when the
        node does not answer within ``timeout_s``, ValueError when its settings rule a replay out.
        """
        deadline = time.monotonic() + timeout_s
        settings = self._read_settings(deadline, alive)
        settings.check()
        self._call_reset(deadline, alive)
        roles = settings.roles

        def matched() -> bool:
            return (all(self._inputs[role].get_subscription_count() > 0 for role in roles)
                    and all(self._outputs[name].get_publisher_count() > 0 for name in REPLY_OUTPUTS))

        self._wait(matched, deadline, alive, f"the node's topics ({', '.join(self.address.topic(r) for r in roles)}, "
                                             f"{self.address.topic(QUALITY)}, ...) never matched")
        return settings

    def best_effort_inputs(self, roles: Sequence[str]) -> list[str]:
        """The node's input topics it subscribes best effort (its sensor-data default), which can lose large clouds:
        a replay waits for every result, so each loss costs a timeout."""
        from rclpy.qos import ReliabilityPolicy

        topics = [self.address.topic(role) for role in roles]
        return [topic for topic in topics for info in self.node.get_subscriptions_info_by_topic(topic)
                if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT]

    def _wait(self, predicate: Callable[[], bool], deadline: float, alive: Callable[[], None] | None,
              what: str) -> None:
        while not predicate():
            if alive is not None:
                alive()
            if time.monotonic() > deadline:
                raise self._not_answering(what)
            time.sleep(0.05)

    def _not_answering(self, what: str) -> RuntimeError:
        """The error for a node that did not do ``what`` in time, with the usual reasons."""
        return RuntimeError(f"{what}: is {self.address.full_name} running, on ROS_DOMAIN_ID "
                            f"{self.context.get_domain_id()}? (node name and namespace as given?)")

    def _call(self, service_type: Any, service: str, request: Any, deadline: float,
              alive: Callable[[], None] | None, what: str) -> Any:
        """The response of ``service`` to ``request``, sent again while none comes
        (:func:`flat_ros.ros.services.call_until_answered`: both services called here are idempotent)."""
        from flat_ros.ros.services import call_until_answered

        client = self.node.create_client(service_type, service)
        try:
            self._wait(client.service_is_ready, deadline, alive, f"the service {service} did not appear")
            future = call_until_answered(client, request, deadline, alive)
        finally:
            self.node.destroy_client(client)
        if future is None:
            raise self._not_answering(f"no answer to {what}")
        if future.exception() is not None:
            raise RuntimeError(f"{what} failed: {future.exception()}")
        return future.result()

    def _read_settings(self, deadline: float, alive: Callable[[], None] | None) -> NodeSettings:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        response = self._call(GetParameters, f"{self.address.full_name}/get_parameters",
                              GetParameters.Request(names=list(SETTING_NAMES)), deadline, alive,
                              "the parameter request")
        values = dict(zip(SETTING_NAMES, (parameter_value_to_python(v) for v in response.values)))
        unset = [name for name, value in values.items() if value is None]
        if unset:
            raise ValueError(f"{self.address.full_name} has no parameter(s) {unset}: is it a flat_registration_node?")
        return NodeSettings(str(values["mode"]), str(values["method"]), str(values["preset"]),
                            bool(values["use_sim_time"]), float(values["keyframe_distance"]),
                            float(values["keyframe_angle_deg"]), int(values["keyframe_count"]))

    def _call_reset(self, deadline: float, alive: Callable[[], None] | None) -> None:
        from std_srvs.srv import Trigger

        response = self._call(Trigger, self.address.topic(RESET), Trigger.Request(), deadline, alive, "~/reset")
        if not response.success:
            raise RuntimeError(f"{self.address.full_name} refused ~/reset: {response.message}")

    # ---- traffic --------------------------------------------------------------------------------------------
    def start_recording(self, path: Path, storage: str) -> None:
        """Record every output of the node (and /diagnostics) into a new bag at ``path``, at the header stamps."""
        self._recorder = Recorder(path, storage, self._typestore, {"flat_ros.bag_play.node": self.address.full_name})

    def send(self, role: str, frame: CloudFrame, stamp_ns: int) -> None:
        """Tick /clock to ``stamp_ns`` (when enabled) and publish ``frame``'s points on the node's ``role`` input."""
        if self._clock is not None:
            clock = self._clock.msg_type()
            clock.clock.sec, clock.clock.nanosec = divmod(int(stamp_ns), 1_000_000_000)
            self._clock.publish(clock)
        self._inputs[role].publish(create_xyz_cloud(frame.points, frame.frame_id, int(stamp_ns)))

    def _listener(self, name: str, topic: str, msgtype: str) -> Callable[[bytes], None]:
        def receive(raw: bytes) -> None:
            message = self._typestore.deserialize_cdr(raw, msgtype)
            stamp = stamp_to_ns(message.header.stamp)
            if self._recorder is not None:
                self._recorder.write(topic, msgtype, stamp, message)
            with self._lock:
                if name == DIAGNOSTICS_TOPIC:
                    self._keep_pipeline(message)
                elif name in REPLY_OUTPUTS:
                    self._inbox[(name, stamp)] = message
                    self._lock.notify_all()
        return receive

    def _keep_pipeline(self, message: Any) -> None:
        for status in message.status:
            if status.name == f"{self.address.name}: pipeline":
                self.pipeline = {kv.key: kv.value for kv in status.values}

    def wait_reply(self, stamp_ns: int, timeout_s: float) -> NodeReply | None:
        """The node's outputs stamped ``stamp_ns``, or None when its verdict did not come within ``timeout_s``.

        Waits for the verdict and the correspondences, and for the pose too when the verdict is 'accepted'.
        Anything older that is still waiting (late outputs of a timed-out request) is discarded.
        """
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not self._complete(stamp_ns):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._lock.wait(remaining)
            found = {name: self._inbox.pop((name, stamp_ns), None) for name in REPLY_OUTPUTS}
            for key in [key for key in self._inbox if key[1] < stamp_ns]:
                del self._inbox[key]
        if found[QUALITY] is None:
            return None
        verdict = {kv.key: kv.value for kv in found[QUALITY].status[0].values}
        return NodeReply(stamp_ns, verdict, found[CORRESPONDENCES], found[POSE])

    def _complete(self, stamp_ns: int) -> bool:
        quality = self._inbox.get((QUALITY, stamp_ns))
        if quality is None or (CORRESPONDENCES, stamp_ns) not in self._inbox:
            return False
        accepted = any(kv.key == "accepted" and kv.value == "True" for kv in quality.status[0].values)
        return not accepted or (POSE, stamp_ns) in self._inbox

    def close(self) -> None:
        """Stop spinning, destroy our node, shut our context down and finish the recording."""
        self._executor.shutdown(timeout_sec=5.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        self.context.try_shutdown()
        if self._recorder is not None:
            self._recorder.close()


class NodeRegistrar:
    """A Registrar whose registrations run in a live node (see the module docstring for how pairs are sent).

    ``frames`` are the clouds the pairs refer to (a bag's source and target sequences): ``register`` is called with
    their point arrays and finds their stamps and frames by identity. ``rate`` > 0 paces the requests at that
    multiple of bag time (never faster than the node answers). ``stamp_offset_ns`` is added to every stamp sent
    (the node drops clouds stamped 0, an unset stamp, which simulated bags start with). ``on_result`` sees every
    pair as it completes.
    """

    def __init__(self, link: NodeLink, settings: NodeSettings, frames: Sequence[CloudFrame], timeout_s: float = 60.0,
                 rate: float = 0.0, stamp_offset_ns: int = 0,
                 on_result: Callable[[CloudFrame, CloudFrame, RegistrationResult], None] | None = None) -> None:
        settings.check()
        if not timeout_s > 0 or rate < 0:
            raise ValueError(f"need a positive timeout and a rate >= 0, got {timeout_s} and {rate}")
        self.link, self.settings = link, settings
        self.stamp_offset_ns = int(stamp_offset_ns)
        self.name = f"{settings.method} (node {link.address.full_name}, {settings.mode} mode)"
        self.device = "node"
        self.timeout_s, self.rate, self.on_result = timeout_s, rate, on_result
        self._frames = {id(frame.points): frame for frame in frames}
        self._previous_source: CloudFrame | None = None
        self._last_request_ns = 0
        self._pace_origin: tuple[float, int] | None = None
        self.requests = 0
        self.timeouts = 0

    def register(self, source: np.ndarray, target: np.ndarray,
                 initial_guess: np.ndarray | None = None) -> RegistrationResult:
        """Send the pair to the node and turn its outputs into a result (``initial_guess`` is the node's business)."""
        src, tgt = self._frame(source), self._frame(target)
        sends, stamp, target_stamp = self._plan(src, tgt)
        self._pace(stamp)
        start = time.perf_counter()
        for role, frame, at in sends:
            self.link.send(role, frame, at)
        reply = self.link.wait_reply(stamp, self.timeout_s)
        seconds = time.perf_counter() - start
        self.requests += 1
        if reply is None:
            self.timeouts += 1
            result = RegistrationResult.failed(
                f"no result from the node within {self.timeout_s:g} s (its /diagnostics counts drops by reason; a "
                "best-effort input loses large clouds: set its qos_overrides to reliable)", self.name, "node",
                {"node_round_trip": seconds}, len(src.points), len(tgt.points))
        else:
            if abs(reply.target_stamp_ns - target_stamp) > STAMP_TEXT_TOLERANCE_NS:
                raise RuntimeError(f"the node registered the cloud stamped {stamp} ns onto the target stamped "
                                   f"{reply.target_stamp_ns} ns, not {target_stamp} ns: did its keyframe parameters "
                                   "change, or does another publisher feed it?")
            result = result_from_reply(reply, self.name, src, tgt, seconds)
        if self.on_result is not None:
            self.on_result(src, tgt, result)
        return result

    def _frame(self, points: np.ndarray) -> CloudFrame:
        frame = self._frames.get(id(points))
        if frame is None:
            raise ValueError("NodeRegistrar replays the clouds of its bag only (got an array that is not one of them)")
        return frame

    def _plan(self, src: CloudFrame, tgt: CloudFrame) -> tuple[list[tuple[str, CloudFrame, int]], int, int]:
        """What to publish for one pair, the stamp the node's outputs will carry, and the target stamp expected."""
        if self.settings.mode == "sequential":
            if self._previous_source is None:
                sends = [(SOURCE, tgt, self._stamp(tgt)), (SOURCE, src, self._stamp(src))]
            elif tgt is self._previous_source:
                sends = [(SOURCE, src, self._stamp(src))]
            else:
                raise ValueError(f"a sequential node registers scan {src.index} onto the previous scan sent "
                                 f"({self._previous_source.index}), not onto {tgt.index}")
            self._previous_source = src
            return sends, self._stamp(src), self._stamp(tgt)
        stamp = self._stamp(src)
        if stamp <= self._last_request_ns:
            stamp = self._last_request_ns + REQUEST_STEP_NS
        self._last_request_ns = stamp
        return [(TARGET, tgt, stamp), (SOURCE, src, stamp)], stamp, stamp

    def _stamp(self, frame: CloudFrame) -> int:
        stamp = frame.stamp_ns + self.stamp_offset_ns
        if stamp <= 0:
            raise ValueError(f"cloud {frame.index} would be sent stamped {stamp} ns; the node drops clouds stamped 0 "
                             "or less (an unset stamp): replay with --stamp-offset SECONDS")
        return stamp

    def _pace(self, stamp_ns: int) -> None:
        if self.rate <= 0:
            return
        if self._pace_origin is None:
            self._pace_origin = (time.monotonic(), stamp_ns)
        wall, first = self._pace_origin
        delay = wall + (stamp_ns - first) * 1e-9 / self.rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)


@dataclass
class PlayOptions:
    """How to reach the node and how patient to be with it."""

    address: NodeAddress
    domain_id: int | None = None
    timeout_s: float = 60.0
    discovery_timeout_s: float = 20.0
    rate: float = 0.0
    stamp_offset_ns: int = 0
    publish_clock: bool = True
    storage: str = "sqlite3"


def play(inputs: EvalInputs, pairs: Sequence[Pair], options: PlayOptions, out_dir: str | Path,
         evaluate: Callable[[NodeRegistrar], dict[str, Any]], alive: Callable[[], None] | None = None,
         on_result: Callable[[CloudFrame, CloudFrame, RegistrationResult], None] | None = None
         ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Replay ``pairs`` through the node and evaluate them with ``evaluate`` (given the node as a registrar).

    Writes the node's outputs to ``out_dir/node_bag`` and a report of the replay to ``out_dir/node.json`` (settings,
    requests, results that never came, the node's last pipeline diagnostics); returns (summary, report).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = list(inputs.source.frames) + ([] if inputs.single_topic else list(inputs.target.frames))
    with NodeLink(options.address, domain_id=options.domain_id, publish_clock=options.publish_clock) as link:
        settings = link.connect(options.discovery_timeout_s, alive)
        check_pairs(pairs, settings.mode, inputs.single_topic)
        best_effort = link.best_effort_inputs(settings.roles)
        if best_effort:
            print(f"note: the node subscribes {', '.join(best_effort)} best effort; large clouds can be lost (each "
                  "loss waits out --timeout): set its qos_overrides.<topic>.subscription.reliability to reliable")
        link.start_recording(out_dir / "node_bag", options.storage)
        registrar = NodeRegistrar(link, settings, frames, options.timeout_s, options.rate,
                                  options.stamp_offset_ns, on_result)
        summary = evaluate(registrar)
        time.sleep(0.2)  # let trailing outputs (e.g. ~/transform) reach the recording
        report = {"node": options.address.full_name, "domain_id": link.context.get_domain_id(),
                  "settings": asdict(settings), "clock": options.publish_clock,
                  "stamp_offset_ns": options.stamp_offset_ns, "best_effort_inputs": best_effort,
                  "requests": registrar.requests,
                  "without_result": registrar.timeouts, "output_bag": str(out_dir / "node_bag"),
                  "pipeline": dict(link.pipeline)}
    (out_dir / "node.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
    return summary, report
