"""Read rosbag2 bags (sqlite3 or mcap) with the pure-Python ``rosbags`` library, without ROS installed.

Every message is visited in a deterministic order (bag time, then topic name, then the order within the topic), so
two runs over the same bag see the same sequence whichever storage plugin wrote it. A message that cannot be
decoded is counted and skipped with its reason instead of aborting a long evaluation.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from flat_ros.io.pointcloud2 import read_xyz

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def default_typestore() -> Any:
    """The ROS 2 Jazzy message definitions that rosbags ships (sensor_msgs, geometry_msgs, nav_msgs, tf2_msgs...)."""
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass
class BagMessage:
    """One decoded message: its topic, type, bag (receive) time in ns and the rosbags message object."""

    topic: str
    msgtype: str
    bag_time_ns: int
    message: Any


@dataclass
class SkippedMessage:
    """A message that was counted but not used, and why."""

    topic: str
    bag_time_ns: int
    reason: str


@dataclass
class CloudFrame:
    """A PointCloud2 reduced to what registration needs: finite xyz points (float32) with their stamp and frame."""

    index: int
    topic: str
    stamp_ns: int
    bag_time_ns: int
    frame_id: str
    points: np.ndarray


@dataclass
class CloudSequence:
    """The clouds of one topic in bag order, plus every message of that topic that had to be skipped."""

    topic: str
    frames: list[CloudFrame]
    skipped: list[SkippedMessage] = field(default_factory=list)

    @property
    def stamps_ns(self) -> np.ndarray:
        """Header stamps of the kept clouds (int64 ns)."""
        return np.array([f.stamp_ns for f in self.frames], dtype=np.int64)

    def skipped_by_reason(self) -> dict[str, int]:
        """How many messages were skipped for each reason."""
        counts: dict[str, int] = {}
        for item in self.skipped:
            counts[item.reason] = counts.get(item.reason, 0) + 1
        return counts


def stamp_to_ns(stamp: Any) -> int:
    """A builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class BagReader:
    """An open rosbag2 bag: its topics, and decoded messages in deterministic order.

    Use as a context manager. ``path`` is a bag directory (with metadata.yaml) or a single ``.db3`` / ``.mcap`` file.
    """

    def __init__(self, path: str | Path, typestore: Any | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"bag '{self.path}' does not exist")
        self.typestore = typestore or default_typestore()
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as error:  # rosbags, sqlite3 and the mcap parser each raise their own types
            raise ValueError(f"cannot read bag '{self.path}' ({type(error).__name__}): {error}") from error

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the underlying storage files."""
        if self._reader.is_open:
            self._reader.close()

    @property
    def storage(self) -> str:
        """'sqlite3' or 'mcap', from the files that hold the messages."""
        files = [self.path] if self.path.is_file() else sorted(self.path.iterdir())
        return "mcap" if any(p.suffix == ".mcap" for p in files) else "sqlite3"

    @property
    def topics(self) -> dict[str, str]:
        """Topic name -> message type, sorted by name."""
        return {name: info.msgtype or "" for name, info in sorted(self._reader.topics.items())}

    @property
    def message_count(self) -> int:
        """Number of messages in the bag (all topics)."""
        return int(self._reader.message_count)

    def cloud_topics(self) -> list[str]:
        """The topics that carry sensor_msgs/PointCloud2."""
        return [name for name, msgtype in self.topics.items() if msgtype == POINTCLOUD2]

    def require_topic(self, topic: str, msgtypes: Iterable[str] | None = None) -> str:
        """Check that ``topic`` exists (and has one of ``msgtypes``); return its type or raise ValueError."""
        topics = self.topics
        if topic not in topics:
            listing = ", ".join(f"{n} [{t}]" for n, t in topics.items()) or "none"
            raise ValueError(f"topic '{topic}' is not in bag '{self.path}'; its topics: {listing}")
        allowed = list(msgtypes or [])
        if allowed and topics[topic] not in allowed:
            raise ValueError(f"topic '{topic}' has type {topics[topic]}, expected one of {', '.join(allowed)}")
        return topics[topic]

    def select_cloud_topic(self, topic: str | None = None) -> str:
        """The PointCloud2 topic to evaluate: ``topic`` if given (checked), else the only cloud topic of the bag."""
        clouds = self.cloud_topics()
        if not clouds:
            raise ValueError(f"bag '{self.path}' has no sensor_msgs/msg/PointCloud2 topic "
                             f"(topics: {', '.join(self.topics) or 'none'})")
        if topic is not None:
            self.require_topic(topic, [POINTCLOUD2])
            return topic
        if len(clouds) > 1:
            raise ValueError(f"bag '{self.path}' has several PointCloud2 topics ({', '.join(clouds)}); choose one "
                             "with --topic")
        return clouds[0]

    def messages(self, topics: Iterable[str] | None, skipped: list[SkippedMessage]) -> Iterator[BagMessage]:
        """Decode the messages of ``topics`` (all when None) in deterministic order.

        Messages that fail to deserialise are not yielded but appended to ``skipped`` with the decoder's error, so
        that the caller can account for every message.
        """
        wanted = set(topics) if topics is not None else None
        connections = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if not connections:
            return
        for topic, msgtype, bag_time, raw in self._ordered_raw(connections):
            try:
                message = self.typestore.deserialize_cdr(raw, msgtype)
            except Exception as error:  # the CDR decoder raises assorted types on truncated or garbled data
                skipped.append(SkippedMessage(topic, bag_time, f"undecodable {msgtype}: {type(error).__name__}"))
                continue
            yield BagMessage(topic, msgtype, bag_time, message)

    def _ordered_raw(self, connections: list[Any]) -> Iterator[tuple[str, str, int, bytes]]:
        """Raw messages sorted by bag time; ties broken by topic name, then by storage order within the topic."""
        batch: list[tuple[str, int, str, bytes]] = []
        current = None
        for sequence, (conn, bag_time, raw) in enumerate(self._reader.messages(connections=connections)):
            if current is not None and bag_time != current:
                yield from self._flush(batch, current)
                batch = []
            current = bag_time
            batch.append((conn.topic, sequence, conn.msgtype, raw))
        if batch:
            yield from self._flush(batch, current)

    @staticmethod
    def _flush(batch: list[tuple[str, int, str, bytes]], bag_time: int | None) -> Iterator[tuple[str, str, int, bytes]]:
        for topic, _, msgtype, raw in sorted(batch, key=lambda item: (item[0], item[1])):
            yield topic, msgtype, int(bag_time or 0), raw

    def read_clouds(self, topic: str | None = None, min_points: int = 1) -> CloudSequence:
        """Every cloud of a PointCloud2 topic as xyz arrays, skipping (and counting) broken or empty messages."""
        topic = self.select_cloud_topic(topic)
        sequence = CloudSequence(topic, [])
        for item in self.messages([topic], skipped=sequence.skipped):
            try:
                points = np.asarray(read_xyz(item.message), dtype=np.float32)
            except ValueError as error:
                sequence.skipped.append(SkippedMessage(topic, item.bag_time_ns, f"malformed PointCloud2: {error}"))
                continue
            if points.shape[0] < min_points:
                sequence.skipped.append(SkippedMessage(topic, item.bag_time_ns,
                                                       f"fewer than {min_points} finite points"))
                continue
            header = item.message.header
            sequence.frames.append(CloudFrame(len(sequence.frames), topic, stamp_to_ns(header.stamp),
                                              item.bag_time_ns, str(header.frame_id), points))
        if not sequence.frames:
            reasons = sequence.skipped_by_reason()
            detail = f" ({len(sequence.skipped)} skipped: {reasons})" if reasons else ""
            raise ValueError(f"topic '{topic}' of bag '{self.path}' holds no usable clouds{detail}")
        return sequence
