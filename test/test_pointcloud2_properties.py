"""Property tests of the PointCloud2 codec against an independent per-value ``struct`` encoder.

Random layouts (field order, datatypes, counts, gaps, trailing padding, byte order, organised shapes) and random
values (non-finite coordinates included) are packed value by value with ``struct``; decoding must give back exactly
the values of the points whose x, y and z are finite, in row-major order. Writing is checked by decoding what
``create_cloud`` made, also after a real serialisation by rclpy and by rosbags.
"""
from __future__ import annotations

import array
import struct
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flat_ros.io.pointcloud2 import (POINT_FIELD_DTYPES, create_cloud, create_xyz_cloud, read_point_times,
                                     read_points, read_xyz)

rosbags_typesys = pytest.importorskip("rosbags.typesys")
TYPESTORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)
ROSBAGS_CLOUD = TYPESTORE.types["sensor_msgs/msg/PointCloud2"]
STRUCT_CODES = {1: "b", 2: "B", 3: "h", 4: "H", 5: "i", 6: "I", 7: "f", 8: "d"}
EXTRA_NAMES = ("intensity", "ring", "t", "rgb", "normal", "label")
NATIVE_BIG = sys.byteorder == "big"
SETTINGS = settings(max_examples=60, deadline=None)


def _rclpy_classes():
    """rclpy's message classes, or a skip when rclpy is not installed."""
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")
    std_msgs = pytest.importorskip("std_msgs.msg")
    return sensor_msgs, std_msgs


def make_message(flavour: str, fields: list[tuple[str, int, int, int]], height: int, width: int,
                 point_step: int, big: bool, data: bytes):
    """A raw PointCloud2 of the given flavour ('rclpy', 'rosbags', 'plain'); fields are (name, offset, type, count)."""
    common = dict(height=height, width=width, is_bigendian=big, point_step=point_step, row_step=point_step * width,
                  is_dense=False)
    if flavour == "rclpy":
        sensor_msgs, std_msgs = _rclpy_classes()
        return sensor_msgs.PointCloud2(
            header=std_msgs.Header(frame_id="f"), data=array.array("B", data),
            fields=[sensor_msgs.PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields], **common)
    if flavour == "rosbags":
        field_class = TYPESTORE.types["sensor_msgs/msg/PointField"]
        header = TYPESTORE.types["std_msgs/msg/Header"](
            stamp=TYPESTORE.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="f")
        return ROSBAGS_CLOUD(header=header, data=np.frombuffer(data, dtype=np.uint8),
                             fields=[field_class(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
                             **common)
    return SimpleNamespace(fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
                           data=data, **common)


def values_for(datatype: int, shape: tuple[int, ...], allow_nonfinite: bool):
    """A strategy of arrays of one PointField datatype."""
    dtype = POINT_FIELD_DTYPES[datatype]
    if dtype.kind == "f":
        elements = st.floats(width=8 * dtype.itemsize, allow_nan=allow_nonfinite, allow_infinity=allow_nonfinite)
        return hnp.arrays(dtype, shape, elements=elements)
    return hnp.arrays(dtype, shape)


@st.composite
def raw_clouds(draw, coordinate_types=(7, 8)):
    """A random layout with values, packed by ``struct``: (fields, values, height, width, point_step, big, data)."""
    height = draw(st.integers(1, 3))
    width = draw(st.integers(0, 6))
    n = height * width
    extras = draw(st.lists(st.sampled_from(EXTRA_NAMES), max_size=3, unique=True))
    specs = [(name, draw(st.sampled_from(coordinate_types)), 1) for name in "xyz"]
    specs += [(name, draw(st.integers(1, 8)), draw(st.integers(1, 3))) for name in extras]
    specs = draw(st.permutations(specs))
    fields, offset = [], 0
    for name, datatype, count in specs:
        offset += draw(st.integers(0, 5))
        fields.append((name, offset, datatype, count))
        offset += POINT_FIELD_DTYPES[datatype].itemsize * count
    point_step = offset + draw(st.integers(0, 7))
    values = {name: draw(values_for(datatype, (n, count), allow_nonfinite=True))
              for name, _, datatype, count in fields}
    big = draw(st.booleans())
    data = bytearray(b"\xa5" * (n * point_step))  # padding bytes stay non-zero garbage
    order = ">" if big else "<"
    for name, field_offset, datatype, count in fields:
        size = POINT_FIELD_DTYPES[datatype].itemsize
        for i in range(n):
            for c in range(count):
                struct.pack_into(order + STRUCT_CODES[datatype], data, i * point_step + field_offset + c * size,
                                 values[name][i, c].item())
    return fields, values, height, width, point_step, big, bytes(data)


def expected_columns(fields, values, skip_nans: bool) -> dict[str, np.ndarray]:
    """What decoding must return: the finite-xyz points of every field, count-1 fields as 1-D columns."""
    n = values["x"].shape[0]
    keep = np.ones(n, dtype=bool)
    if skip_nans:
        for name in "xyz":
            keep &= np.isfinite(values[name][:, 0])
    return {name: values[name][keep, 0] if count == 1 else values[name][keep] for name, _, _, count in fields}


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags", "plain"])
@pytest.mark.parametrize("skip_nans", [True, False])
@SETTINGS
@given(cloud=raw_clouds())
def test_decoding_returns_exactly_the_packed_values(flavour, skip_nans, cloud):
    fields, values, height, width, point_step, big, data = cloud
    msg = make_message(flavour, fields, height, width, point_step, big, data)
    decoded = read_points(msg, skip_nans=skip_nans)
    expected = expected_columns(fields, values, skip_nans)
    assert list(decoded) == [name for name, *_ in fields]
    for name, column in expected.items():
        assert decoded[name].dtype == column.dtype.newbyteorder("=")
        assert decoded[name].shape == column.shape
        np.testing.assert_array_equal(decoded[name], column)


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
@SETTINGS
@given(cloud=raw_clouds())
def test_native_order_all_finite_reads_are_zero_copy(flavour, cloud):
    fields, values, height, width, point_step, _, data = cloud
    msg = make_message(flavour, fields, height, width, point_step, NATIVE_BIG, data)
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    decoded = read_points(msg, skip_nans=False)
    for name, column in decoded.items():
        if column.size:
            assert np.shares_memory(column, buffer), name


@SETTINGS
@given(cloud=raw_clouds(coordinate_types=tuple(range(1, 9))))
def test_read_xyz_is_float64_of_the_finite_coordinates(cloud):
    fields, values, height, width, point_step, big, data = cloud
    msg = make_message("rosbags", fields, height, width, point_step, big, data)
    expected = expected_columns(fields, values, skip_nans=True)
    xyz = read_xyz(msg)
    assert xyz.dtype == np.float64 and xyz.shape == (expected["x"].shape[0], 3)
    assert np.isfinite(xyz).all()
    for axis, name in enumerate("xyz"):
        np.testing.assert_array_equal(xyz[:, axis], expected[name].astype(np.float64))


@st.composite
def named_columns(draw):
    """Random columns for create_cloud: x, y, z plus extras of every storable dtype (bool included), N in 0..20."""
    n = draw(st.integers(0, 20))
    columns = {name: draw(values_for(draw(st.sampled_from((7, 8))), (n,), allow_nonfinite=True)) for name in "xyz"}
    for name in draw(st.lists(st.sampled_from(EXTRA_NAMES), max_size=3, unique=True)):
        count = draw(st.integers(1, 3))
        shape = (n,) if count == 1 else (n, count)
        if draw(st.booleans()):
            columns[name] = draw(values_for(draw(st.integers(1, 8)), shape, allow_nonfinite=True))
        else:
            columns[name] = draw(hnp.arrays(np.bool_, shape))
    return columns


def _rclpy_wire(msg):
    """Serialise and deserialise an rclpy message as DDS would carry it."""
    serialization = pytest.importorskip("rclpy.serialization")
    sensor_msgs, _ = _rclpy_classes()
    return serialization.deserialize_message(serialization.serialize_message(msg), sensor_msgs.PointCloud2)


def _rosbags_wire(msg):
    """Serialise and deserialise a rosbags message as a bag stores it (CDR)."""
    return TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(msg, ROSBAGS_CLOUD.__msgtype__), ROSBAGS_CLOUD.__msgtype__)


@pytest.mark.parametrize("flavour", ["rclpy", "rosbags"])
@SETTINGS
@given(columns=named_columns(), stamp=st.integers(0, 2**31 * 10**9 - 1),
       frame=st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=8))
def test_create_cloud_round_trips_through_serialisation(flavour, columns, stamp, frame):
    message_class = ROSBAGS_CLOUD if flavour == "rosbags" else _rclpy_classes()[0].PointCloud2
    msg = create_cloud(columns, frame_id=frame, stamp=stamp, message_class=message_class)
    received = _rosbags_wire(msg) if flavour == "rosbags" else _rclpy_wire(msg)
    assert received.header.frame_id == frame
    assert received.header.stamp.sec * 10**9 + received.header.stamp.nanosec == stamp
    assert received.height == 1 and received.width == columns["x"].shape[0]
    floats = [c for c in columns.values() if c.dtype.kind == "f"]
    assert received.is_dense == all(np.isfinite(c).all() for c in floats)
    decoded = read_points(received, skip_nans=False)
    assert list(decoded) == list(columns)
    for name, column in columns.items():
        expected = column.astype(np.uint8) if column.dtype == np.bool_ else column
        assert decoded[name].dtype == expected.dtype
        np.testing.assert_array_equal(decoded[name], expected)


def test_a_rosbags_header_stamps_an_rclpy_cloud():
    sensor_msgs, _ = _rclpy_classes()
    source = create_xyz_cloud(np.ones((2, 3)), "lidar", 3 * 10**9 + 7, message_class=ROSBAGS_CLOUD)
    cloud = create_cloud({"x": np.zeros(1), "y": np.zeros(1), "z": np.zeros(1)}, header=source.header)
    assert isinstance(cloud, sensor_msgs.PointCloud2)
    assert (cloud.header.frame_id, cloud.header.stamp.sec, cloud.header.stamp.nanosec) == ("lidar", 3, 7)


def test_organised_cloud_is_flattened_row_major_and_masked_once():
    x = np.array([[0.0, np.nan, 2.0], [3.0, 4.0, np.inf]], dtype=np.float32)
    fields = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("t", 12, 6, 1)]
    times = np.arange(6, dtype=np.uint32) * 1000 + 5000
    records = np.zeros(6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")])
    records["x"], records["y"], records["z"], records["t"] = x.ravel(), 1.0, 2.0, times
    msg = make_message("rosbags", fields, 2, 3, 16, False, records.tobytes())
    decoded = read_points(msg)
    np.testing.assert_array_equal(decoded["x"], [0.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(decoded["t"], [5000, 7000, 8000, 9000])
    np.testing.assert_allclose(read_point_times(decoded), [0.0, 2e-6, 3e-6, 4e-6], rtol=0, atol=1e-15)


@given(start=st.integers(0, 2**31 - 1), offsets=st.lists(st.integers(0, 2**31), min_size=1, max_size=20))
def test_integer_times_are_nanoseconds_from_the_earliest_point(start, offsets):
    raw = np.array([start + o for o in offsets], dtype=np.uint32)
    seconds = read_point_times({"x": np.zeros(raw.size), "t": raw})
    np.testing.assert_allclose(seconds, (raw.astype(np.int64) - int(raw.min())) * 1e-9, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["time", "time_stamp", "timestamp"])
def test_float_times_are_seconds_from_the_earliest_point(name):
    absolute = 1.7e9 + np.array([0.05, 0.0, 0.1])
    np.testing.assert_allclose(read_point_times({name: absolute}), [0.05, 0.0, 0.1], rtol=0, atol=1e-6)


def test_time_field_lookup_order_and_absence():
    assert read_point_times({"x": np.zeros(2), "intensity": np.ones(2)}) is None
    both = {"timestamp": np.array([5.0, 6.0]), "t": np.array([0, 2_000_000_000], dtype=np.uint32)}
    np.testing.assert_array_equal(read_point_times(both), [0.0, 2.0])
    assert read_point_times({"t": np.zeros(0, dtype=np.uint32)}).shape == (0,)


@pytest.mark.parametrize("bad", [{"time": np.array([0.0, np.nan])}, {"t": np.zeros((2, 2), np.uint32)},
                                 {"t": np.array(["a", "b"])}])
def test_unusable_time_fields_are_rejected(bad):
    with pytest.raises(ValueError, match="time field"):
        read_point_times(bad)
