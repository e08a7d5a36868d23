"""Malformed PointCloud2 messages: each defect gives a ValueError naming it, and random corruption never crashes."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flat_ros.io.pointcloud2 import create_cloud, read_points, read_xyz

rosbags_typesys = pytest.importorskip("rosbags.typesys")
TYPESTORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)
CLOUD = TYPESTORE.types["sensor_msgs/msg/PointCloud2"]
FIELD = TYPESTORE.types["sensor_msgs/msg/PointField"]


def valid_cloud(n: int = 4):
    """A valid rosbags cloud: x y z float32, intensity float32 (16-byte points)."""
    columns = {name: np.arange(n, dtype=np.float32) + k for k, name in enumerate(("x", "y", "z", "intensity"))}
    return create_cloud(columns, frame_id="lidar", message_class=CLOUD)


def with_fields(*fields: tuple[str, int, int, int], point_step: int = 16, n: int = 4):
    """A valid cloud whose fields are replaced by ``(name, offset, datatype, count)`` tuples."""
    cloud = valid_cloud(n)
    cloud.fields = [FIELD(name=name, offset=offset, datatype=datatype, count=count)
                    for name, offset, datatype, count in fields]
    cloud.point_step, cloud.row_step = point_step, point_step * n
    cloud.data = np.zeros(point_step * n, dtype=np.uint8)
    return cloud


XYZ = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


def test_data_shorter_or_longer_than_the_header_says():
    for size in (63, 65, 0):
        cloud = valid_cloud()
        cloud.data = np.zeros(size, dtype=np.uint8)
        with pytest.raises(ValueError, match=f"data has {size} bytes.*= 64"):
            read_points(cloud)


def test_organised_cloud_with_data_for_one_row_only():
    cloud = valid_cloud(4)
    cloud.height, cloud.width, cloud.row_step = 2, 4, 64
    with pytest.raises(ValueError, match="height 2 \\* width 4"):
        read_points(cloud)


def test_row_step_that_does_not_match_width_times_point_step():
    cloud = valid_cloud()
    cloud.row_step = 60
    with pytest.raises(ValueError, match="row_step 60 != width 4 \\* point_step 16"):
        read_points(cloud)


def test_point_step_smaller_than_the_fields():
    with pytest.raises(ValueError, match="point_step 8 is smaller than its fields \\(12 bytes"):
        read_points(with_fields(*XYZ, point_step=8))


def test_field_offset_outside_the_point():
    with pytest.raises(ValueError, match="field 'intensity' \\(offset 16, 4 bytes\\) lies outside the 16-byte point"):
        read_points(with_fields(*XYZ, ("intensity", 16, 7, 1)))


def test_count_that_runs_past_the_point():
    with pytest.raises(ValueError, match="field 'normal' \\(offset 16, 12 bytes\\) lies outside the 24-byte"):
        read_points(with_fields(*XYZ, ("normal", 16, 7, 3), point_step=24))


@pytest.mark.parametrize("datatype", [0, 9, 255])
def test_unknown_datatype(datatype):
    with pytest.raises(ValueError, match=f"field 'intensity' has unknown datatype {datatype}"):
        read_points(with_fields(*XYZ, ("intensity", 12, datatype, 1)))


def test_zero_count():
    with pytest.raises(ValueError, match="field 'intensity' has count 0"):
        read_points(with_fields(*XYZ, ("intensity", 12, 7, 0)))


@pytest.mark.parametrize("missing", ["x", "y", "z"])
def test_missing_coordinate(missing):
    cloud = with_fields(*[f for f in XYZ if f[0] != missing], ("intensity", 12, 7, 1))
    with pytest.raises(ValueError, match=f"lacks coordinate field\\(s\\) \\['{missing}'\\]"):
        read_points(cloud)
    with pytest.raises(ValueError, match="lacks coordinate"):
        read_xyz(cloud)
    assert set(read_points(cloud, skip_nans=False)) == {"intensity"} | {"x", "y", "z"} - {missing}


def test_overlapping_and_duplicate_fields():
    with pytest.raises(ValueError, match="fields 'y' and 'intensity' overlap"):
        read_points(with_fields(*XYZ, ("intensity", 6, 7, 1)))
    with pytest.raises(ValueError, match="\\['x'\\] appear twice"):
        read_points(with_fields(*XYZ, ("x", 12, 7, 1)))


def test_no_fields_bad_names_and_bad_numbers():
    with pytest.raises(ValueError, match="has no fields"):
        read_points(with_fields())
    with pytest.raises(ValueError, match="non-empty string"):
        read_points(with_fields(*XYZ, ("", 12, 7, 1)))
    with pytest.raises(ValueError, match="offset must be a uint32 .* got -4"):
        read_points(with_fields(*XYZ, ("intensity", -4, 7, 1)))
    for attribute, value in (("width", 2.5), ("height", None), ("point_step", -16), ("row_step", True)):
        cloud = valid_cloud()
        setattr(cloud, attribute, value)
        with pytest.raises(ValueError, match=f"{attribute} must be a uint32"):
            read_points(cloud)


def test_data_that_is_not_a_byte_buffer():
    cloud = valid_cloud()
    cloud.data = list(range(64))
    with pytest.raises(ValueError, match="data is not a contiguous byte buffer"):
        read_points(cloud)


def test_coordinates_with_several_values_and_unknown_requested_fields():
    with pytest.raises(ValueError, match="'x' must have count 1, not 2"):
        read_xyz(with_fields(("x", 0, 7, 2), ("y", 8, 7, 1), ("z", 12, 7, 1)))
    with pytest.raises(ValueError, match="no field\\(s\\) \\['rgb'\\]"):
        read_points(valid_cloud(), ["x", "rgb"])


@pytest.mark.parametrize("columns, message", [
    ({}, "at least one field"),
    ({"x": np.zeros(3, np.int64)}, "dtype int64, which PointField cannot store"),
    ({"x": np.zeros(3, np.float16)}, "dtype float16"),
    ({"x": np.zeros((3, 0), np.float32)}, "shape \\(N,\\) or \\(N, count >= 1\\)"),
    ({"x": np.zeros((3, 1, 1), np.float32)}, "shape \\(N,\\) or"),
    ({"x": np.zeros(3, np.float32), "y": np.zeros(2, np.float32)}, "same number of points"),
])
def test_create_cloud_rejects_what_pointcloud2_cannot_hold(columns, message):
    with pytest.raises(ValueError, match=message):
        create_cloud(columns, frame_id="f", message_class=CLOUD)


def test_create_cloud_rejects_bad_header_arguments():
    xyz = {"x": np.zeros(1), "y": np.zeros(1), "z": np.zeros(1)}
    with pytest.raises(ValueError, match="either header or frame_id"):
        create_cloud(xyz, header=valid_cloud().header, frame_id="f", message_class=CLOUD)
    with pytest.raises(ValueError, match="does not fit builtin_interfaces/Time"):
        create_cloud(xyz, frame_id="f", stamp=2**31 * 10**9, message_class=CLOUD)
    with pytest.raises(ValueError, match="stamp must be a Time message"):
        create_cloud(xyz, frame_id="f", stamp=1.5, message_class=CLOUD)
    with pytest.raises(ValueError, match="message_class must be"):
        create_cloud(xyz, frame_id="f", message_class=dict)


@st.composite
def corrupted_clouds(draw):
    """A valid cloud with random header numbers, field entries and data length."""
    cloud = valid_cloud(draw(st.integers(0, 5)))
    numbers = st.one_of(st.integers(-3, 70), st.integers(2**31 - 2, 2**33), st.integers(2**60, 2**70))
    for attribute in draw(st.sets(st.sampled_from(("height", "width", "point_step", "row_step")))):
        setattr(cloud, attribute, draw(numbers))
    fields = list(cloud.fields)
    for index in draw(st.lists(st.integers(0, len(fields) - 1), max_size=3)):
        fields[index] = FIELD(name=draw(st.sampled_from(("x", "y", "z", "intensity", "t", ""))),
                              offset=draw(numbers), datatype=draw(st.integers(-1, 10)), count=draw(st.integers(-1, 5)))
    cloud.fields = draw(st.permutations(fields))[:draw(st.integers(0, len(fields)))]
    cloud.data = np.zeros(draw(st.integers(0, 200)), dtype=np.uint8)
    cloud.is_bigendian = draw(st.booleans())
    return cloud


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cloud=corrupted_clouds(), skip_nans=st.booleans())
def test_random_corruption_gives_a_value_error_or_consistent_columns(cloud, skip_nans):
    try:
        columns = read_points(cloud, skip_nans=skip_nans)
    except ValueError:
        return
    n = cloud.height * cloud.width
    assert len(cloud.data) == n * cloud.point_step
    for column in columns.values():
        assert column.shape[0] <= n
