"""``sensor_msgs/PointCloud2`` <-> numpy, written once for every message flavour the project meets.

Decoding only reads the PointCloud2 attributes (``height``, ``width``, ``fields``, ``is_bigendian``,
``point_step``, ``row_step``, ``data``), so it works the same on rclpy messages, on the message objects of the
``rosbags`` library and on any object that mimics them; nothing here checks a class. Points are viewed through a
structured numpy dtype built from the fields, so a read costs no copy unless non-finite points must be removed or
the cloud's byte order is not the machine's. Every malformed message raises a ``ValueError`` that names the
problem before any byte is interpreted.

Encoding packs named numpy columns into a new message of the rclpy class (imported lazily, so this module
imports without rclpy) or of a ``rosbags`` typestore class.
"""
from __future__ import annotations

import array
import importlib
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

# PointField datatype constants (identical in ROS 1 and ROS 2) and the numpy scalar type each one stores.
POINT_FIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
_DATATYPE_OF_KIND_SIZE = {(dtype.kind, dtype.itemsize): code for code, dtype in POINT_FIELD_DTYPES.items()}
XYZ = ("x", "y", "z")
# Names drivers give the per-point time, in the order they are looked up (Ouster ``t``, Velodyne ``time``, ...).
TIME_FIELD_NAMES = ("t", "time", "time_stamp", "timestamp")
_MAX_POINT_STEP = 2**31 - 1  # numpy dtypes must fit a C int


# ----------------------------------------------------------------------------------------------------------- reading
def point_dtype(msg: Any) -> np.dtype:
    """Build the structured dtype of one point of ``msg`` (offsets, ``point_step`` padding and byte order honoured).

    Raises ``ValueError`` when a field has an unknown datatype, a zero count, a bad or duplicate name, an offset
    outside the point, or overlaps another field, or when ``point_step`` is smaller than the fields need.
    """
    fields = [_parse_field(field) for field in msg.fields]
    if not fields:
        raise ValueError("PointCloud2 has no fields")
    names = [field.name for field in fields]
    duplicated = sorted({name for name in names if names.count(name) > 1})
    if duplicated:
        raise ValueError(f"PointCloud2 field name(s) {duplicated} appear twice")
    point_step = _uint32(msg.point_step, "point_step")
    if point_step > _MAX_POINT_STEP:
        raise ValueError(f"PointCloud2 point_step {point_step} exceeds the {_MAX_POINT_STEP} bytes numpy can view")
    needed = sum(field.size for field in fields)
    if point_step < needed:
        raise ValueError(f"PointCloud2 point_step {point_step} is smaller than its fields ({needed} bytes together)")
    for field in fields:
        if field.offset + field.size > point_step:
            raise ValueError(f"PointCloud2 field {field.name!r} (offset {field.offset}, {field.size} bytes) lies "
                             f"outside the {point_step}-byte point")
    _reject_overlaps(fields)
    order = ">" if bool(msg.is_bigendian) else "<"
    return np.dtype({"names": names, "formats": [field.dtype(order) for field in fields],
                     "offsets": [field.offset for field in fields], "itemsize": point_step})


def read_points(msg: Any, field_names: list[str] | tuple[str, ...] | None = None,
                skip_nans: bool = True) -> dict[str, np.ndarray]:
    """Decode ``msg`` into one numpy column per field (all fields when ``field_names`` is None).

    A field with ``count`` 1 gives an ``(N,)`` column, one with ``count`` k > 1 an ``(N, k)`` column; organised
    clouds (``height`` > 1) are flattened row by row. Columns are zero-copy views of ``msg.data`` (read-only when
    the buffer is) when the byte order is the machine's and no point is dropped; otherwise they are copies in the
    machine's byte order. With ``skip_nans`` every point whose x, y or z is not finite is removed from every
    column by one shared mask, so x, y and z must exist (count 1); without it no field is required.
    """
    return _decode(msg, field_names, skip_nans, need_xyz=skip_nans)


def read_xyz(msg: Any, skip_nans: bool = True) -> np.ndarray:
    """Return the ``(N, 3)`` float64 coordinates of ``msg`` (x, y, z of any datatype; non-finite points dropped)."""
    columns = _decode(msg, XYZ, skip_nans, need_xyz=True)
    return np.stack([columns[name] for name in XYZ], axis=1).astype(np.float64, copy=False)


def read_point_times(fields: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Per-point times in float64 seconds since the earliest point of the cloud, or None without a time field.

    ``fields`` is what :func:`read_points` returned. The first of ``t``, ``time``, ``time_stamp``, ``timestamp``
    present is used. The rule: an integer field holds nanoseconds (Ouster's UINT32 ``t``), a floating field holds
    seconds (Velodyne's FLOAT32 ``time``, Hesai's FLOAT64 ``timestamp``); drivers differ in the origin (scan start,
    scan end, epoch), so the earliest point is taken as zero, which makes every convention comparable.
    """
    name = next((candidate for candidate in TIME_FIELD_NAMES if candidate in fields), None)
    if name is None:
        return None
    raw = np.asarray(fields[name])
    if raw.ndim != 1:
        raise ValueError(f"time field {name!r} must have one value per point, got shape {raw.shape}")
    if raw.dtype.kind in "iu":
        seconds = raw.astype(np.float64) * 1e-9
    elif raw.dtype.kind == "f":
        seconds = raw.astype(np.float64)
        if not np.isfinite(seconds).all():
            raise ValueError(f"time field {name!r} holds non-finite values")
    else:
        raise ValueError(f"time field {name!r} has non-numeric dtype {raw.dtype}")
    if seconds.size == 0:
        return seconds
    return seconds - seconds.min()


@dataclass(frozen=True)
class _Field:
    """One validated PointField: name, byte offset, scalar type and number of values."""

    name: str
    offset: int
    scalar: np.dtype
    count: int

    @property
    def size(self) -> int:
        """Bytes the field occupies in a point."""
        return self.scalar.itemsize * self.count

    def dtype(self, order: str) -> np.dtype:
        """Build the field's numpy dtype in byte order ``order`` ('<' or '>'), a sub-array when ``count`` > 1."""
        scalar = self.scalar.newbyteorder(order)
        return scalar if self.count == 1 else np.dtype((scalar, (self.count,)))


def _parse_field(field: Any) -> _Field:
    """Validate one PointField (name, datatype, count, offset) without building any numpy type yet."""
    name = field.name
    if not isinstance(name, str) or not name:
        raise ValueError(f"PointCloud2 field name must be a non-empty string, got {name!r}")
    datatype = field.datatype
    if datatype not in POINT_FIELD_DTYPES:
        raise ValueError(f"PointCloud2 field {name!r} has unknown datatype {datatype!r} "
                         f"(PointField knows 1..8: INT8 .. FLOAT64)")
    count = _uint32(field.count, f"field {name!r} count")
    if count == 0:
        raise ValueError(f"PointCloud2 field {name!r} has count 0")
    return _Field(name, _uint32(field.offset, f"field {name!r} offset"), POINT_FIELD_DTYPES[datatype], count)


def _reject_overlaps(fields: list[_Field]) -> None:
    """Raise when two fields share bytes: their values would be garbage reinterpretations of each other."""
    spans = sorted((field.offset, field.offset + field.size, field.name) for field in fields)
    for (_, end, name), (start, _, next_name) in zip(spans, spans[1:]):
        if start < end:
            raise ValueError(f"PointCloud2 fields {name!r} and {next_name!r} overlap (byte {start} < {end})")


def _decode(msg: Any, field_names: list[str] | tuple[str, ...] | None, skip_nans: bool,
            need_xyz: bool) -> dict[str, np.ndarray]:
    """Validate ``msg``, view its points, and return the requested columns (see :func:`read_points`)."""
    dtype = point_dtype(msg)
    if need_xyz:
        _check_coordinates(dtype)
    wanted = list(dtype.names) if field_names is None else list(field_names)
    missing = [name for name in wanted if name not in dtype.names]
    if missing:
        raise ValueError(f"PointCloud2 has no field(s) {missing}; it has {list(dtype.names)}")
    points = _point_records(msg, dtype)
    keep = _finite_xyz_mask(points) if skip_nans else None
    columns = {}
    for name in wanted:
        column = points[name] if keep is None else points[name][keep]
        columns[name] = column.astype(column.dtype.newbyteorder("="), copy=False)
    return columns


def _check_coordinates(dtype: np.dtype) -> None:
    """Raise unless the points have x, y and z with one value each."""
    absent = [name for name in XYZ if name not in dtype.names]
    if absent:
        raise ValueError(f"PointCloud2 lacks coordinate field(s) {absent}; it has {list(dtype.names)}")
    for name in XYZ:
        shape = dtype.fields[name][0].shape
        if shape:
            raise ValueError(f"PointCloud2 coordinate field {name!r} must have count 1, not {shape[0]}")


def _point_records(msg: Any, dtype: np.dtype) -> np.ndarray:
    """View ``msg.data`` as a flat array of ``dtype`` records after checking sizes against the header."""
    height = _uint32(msg.height, "height")
    width = _uint32(msg.width, "width")
    row_step = _uint32(msg.row_step, "row_step")
    if row_step != width * dtype.itemsize:
        raise ValueError(f"PointCloud2 row_step {row_step} != width {width} * point_step {dtype.itemsize}")
    try:
        data = np.frombuffer(msg.data, dtype=np.uint8)
    except (TypeError, ValueError) as error:
        raise ValueError(f"PointCloud2 data is not a contiguous byte buffer: {error}") from None
    expected = height * row_step
    if data.size != expected:
        raise ValueError(f"PointCloud2 data has {data.size} bytes, but height {height} * width {width} * "
                         f"point_step {dtype.itemsize} = {expected}")
    return np.frombuffer(data, dtype=dtype, count=height * width)


def _finite_xyz_mask(points: np.ndarray) -> np.ndarray | None:
    """Boolean mask of points with finite x, y and z, or None when every point is finite (nothing to drop)."""
    keep = None
    for name in XYZ:
        column = points[name]
        if column.dtype.kind == "f":
            finite = np.isfinite(column)
            keep = finite if keep is None else keep & finite
    if keep is None or keep.all():
        return None
    return keep


def _uint32(value: Any, what: str) -> int:
    """``value`` as an int, or a ValueError naming ``what`` when it is not a uint32 (its type in the message)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not 0 <= value < 2**32:
        raise ValueError(f"PointCloud2 {what} must be a uint32 (integer in 0 .. {2**32 - 1}), got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------------------- writing
@dataclass(frozen=True)
class _MessageTypes:
    """The classes that make up one PointCloud2 flavour, and how that flavour stores ``data``."""

    cloud: type
    field: type
    header: type
    time: type
    wrap_data: Callable[[np.ndarray], Any]


def _rclpy_data(packed: np.ndarray) -> array.array:
    """Wrap packed points the rclpy way: ``array.array('B')``, filled from the packed buffer by one memcpy."""
    data = array.array("B")
    data.frombytes(packed.view(np.uint8))
    return data


def _rosbags_data(packed: np.ndarray) -> np.ndarray:
    """Wrap packed points the rosbags way: a 1-D uint8 numpy array."""
    return packed.view(np.uint8).reshape(-1)


def _message_types(message_class: type | None) -> _MessageTypes:
    """Resolve the Header, PointField and Time classes that belong with ``message_class``."""
    if message_class is None:
        message_class = importlib.import_module("sensor_msgs.msg").PointCloud2
    if getattr(message_class, "__msgtype__", None) == "sensor_msgs/msg/PointCloud2":
        # rosbags: a typestore's classes live together in one module, named like its annotations.
        module = sys.modules[message_class.__module__]
        return _MessageTypes(message_class, module.sensor_msgs__msg__PointField, module.std_msgs__msg__Header,
                             module.builtin_interfaces__msg__Time, _rosbags_data)
    if message_class.__module__.startswith("sensor_msgs.msg") and message_class.__name__ == "PointCloud2":
        return _MessageTypes(message_class, importlib.import_module("sensor_msgs.msg").PointField,
                             importlib.import_module("std_msgs.msg").Header,
                             importlib.import_module("builtin_interfaces.msg").Time, _rclpy_data)
    raise ValueError(f"message_class must be rclpy's sensor_msgs.msg.PointCloud2 or a rosbags PointCloud2 class, "
                     f"got {message_class!r}")


def _stamp_parts(stamp: Any) -> tuple[int, int]:
    """``(sec, nanosec)`` of a Time-like object (``sec``/``nanosec``) or of integer nanoseconds.

    The result must fit ``builtin_interfaces/Time``: int32 seconds and nanoseconds in [0, 1e9).
    """
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, (bool, np.bool_)):
        sec, nanosec = divmod(int(stamp), 1_000_000_000)
    elif hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    else:
        raise ValueError(f"stamp must be a Time message (sec, nanosec) or integer nanoseconds, got {stamp!r}")
    if not (-2**31 <= sec < 2**31 and 0 <= nanosec < 1_000_000_000):
        raise ValueError(f"stamp {sec} s {nanosec} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return sec, nanosec


def _columns(fields: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], int]:
    """Validate the columns to write; return them as arrays (bool as uint8) and the common point count."""
    if not fields:
        raise ValueError("create_cloud needs at least one field")
    columns: dict[str, np.ndarray] = {}
    for name, values in fields.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"field names must be non-empty strings, got {name!r}")
        column = np.asarray(values)
        if column.dtype == np.bool_:
            column = column.astype(np.uint8)
        if (column.dtype.kind, column.dtype.itemsize) not in _DATATYPE_OF_KIND_SIZE:
            raise ValueError(f"field {name!r} has dtype {column.dtype}, which PointField cannot store "
                             f"(int8..int32, uint8..uint32, float32, float64, bool)")
        if column.ndim not in (1, 2) or (column.ndim == 2 and column.shape[1] == 0):
            raise ValueError(f"field {name!r} must have shape (N,) or (N, count >= 1), got {column.shape}")
        columns[name] = column
    counts = {name: column.shape[0] for name, column in columns.items()}
    if len(set(counts.values())) != 1:
        raise ValueError(f"all fields need the same number of points, got {counts}")
    return columns, next(iter(counts.values()))


def create_cloud(fields: Mapping[str, np.ndarray], *, header: Any = None, frame_id: str | None = None,
                 stamp: Any = None, message_class: type | None = None) -> Any:
    """Build a valid, unorganised (height 1) PointCloud2 holding ``fields``, packed in order, machine byte order.

    ``fields`` maps each name to an ``(N,)`` or ``(N, count)`` array of int8..int32, uint8..uint32, float32,
    float64 or bool (stored as UINT8). Give either ``header`` (any object with ``frame_id`` and
    ``stamp.sec``/``stamp.nanosec``; copied into the output flavour, so a rosbags header can stamp an rclpy cloud)
    or ``frame_id`` and ``stamp`` (a Time-like object or integer nanoseconds; default 0). ``message_class`` is
    rclpy's ``sensor_msgs.msg.PointCloud2`` (the default) or a rosbags typestore's PointCloud2 class.
    ``is_dense`` is True when no floating value is non-finite.
    """
    if header is not None and (frame_id is not None or stamp is not None):
        raise ValueError("give either header or frame_id/stamp, not both")
    if header is not None:
        frame_id, stamp = header.frame_id, header.stamp
    if frame_id is None:
        frame_id = ""
    if not isinstance(frame_id, str):
        raise ValueError(f"frame_id must be a string, got {frame_id!r}")
    sec, nanosec = _stamp_parts(0 if stamp is None else stamp)
    types = _message_types(message_class)
    columns, count = _columns(fields)
    order = ">" if sys.byteorder == "big" else "<"
    dtype = np.dtype([(name, column.dtype.newbyteorder(order), column.shape[1:]) for name, column in columns.items()])
    packed = np.empty(count, dtype=dtype)
    for name, column in columns.items():
        packed[name] = column
    point_fields = [types.field(name=name, offset=dtype.fields[name][1],
                                datatype=_DATATYPE_OF_KIND_SIZE[(column.dtype.kind, column.dtype.itemsize)],
                                count=1 if column.ndim == 1 else column.shape[1])
                    for name, column in columns.items()]
    dense = all(np.isfinite(column).all() for column in columns.values() if column.dtype.kind == "f")
    return types.cloud(header=types.header(stamp=types.time(sec=sec, nanosec=nanosec), frame_id=frame_id),
                       height=1, width=count, fields=point_fields, is_bigendian=sys.byteorder == "big",
                       point_step=dtype.itemsize, row_step=dtype.itemsize * count,
                       data=types.wrap_data(packed), is_dense=bool(dense))


def create_xyz_cloud(points: np.ndarray, frame_id: str, stamp: Any = None,
                     message_class: type | None = None) -> Any:
    """Build a PointCloud2 of float32 x, y, z (what drivers and RViz expect) from an ``(N, 3)`` array."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "iuf":
        raise ValueError(f"points must be a numeric (N, 3) array, got shape {points.shape} dtype {points.dtype}")
    xyz = points.astype(np.float32)
    return create_cloud({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, frame_id=frame_id, stamp=stamp,
                        message_class=message_class)
