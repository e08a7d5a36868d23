"""The shipped Fast DDS profiles and how the entry point chooses one (the environment it leaves to rclpy)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from flat_ros.ros import dds

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


@pytest.mark.parametrize("name", [dds.SHIPPED_PROFILE, dds.LOCALHOST_PROFILE])
def test_profiles_are_udp_only_with_the_announced_receive_buffer(name):
    root = ET.parse(dds.find_profile(name)).getroot()
    assert [t.text for t in root.iterfind(".//f:transport_descriptor/f:type", NS)] == ["UDPv4"]
    assert int(root.find(".//f:receiveBufferSize", NS).text) == dds.RECEIVE_BUFFER_BYTES
    assert root.find(".//f:participant", NS).get("is_default_profile") == "true"
    assert root.find(".//f:useBuiltinTransports", NS).text == "false"


def test_shipped_profile_is_applied_to_a_clean_environment(tmp_path: Path):
    environ = {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp"}
    setup = dds.apply_shipped_profile(environ, cwd=tmp_path, rmem_max=dds.RECEIVE_BUFFER_BYTES)
    assert setup.profile == dds.find_profile(dds.SHIPPED_PROFILE)
    assert all(environ[v] == str(setup.profile) for v in dds.PROFILE_VARIABLES)
    assert setup.warnings == ()


def test_localhost_discovery_gets_the_localhost_profile_and_system_default_range(tmp_path: Path):
    environ = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    setup = dds.apply_shipped_profile(environ, cwd=tmp_path, rmem_max=dds.RECEIVE_BUFFER_BYTES)
    assert setup.profile == dds.find_profile(dds.LOCALHOST_PROFILE)
    assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"


@pytest.mark.parametrize("environ", [{"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/my.xml"},
                                     {"FASTDDS_DEFAULT_PROFILES_FILE": ""},
                                     {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}])
def test_a_users_profile_or_another_middleware_is_left_alone(tmp_path: Path, environ):
    before = dict(environ)
    setup = dds.apply_shipped_profile(environ, cwd=tmp_path, rmem_max=0)
    assert setup.profile is None and environ == before and setup.warnings == ()
    assert setup.notes  # says why


def test_a_default_profile_file_in_the_working_directory_counts_as_the_users(tmp_path: Path):
    (tmp_path / "DEFAULT_FASTRTPS_PROFILES.xml").write_text("<dds/>")
    assert dds.apply_shipped_profile({}, cwd=tmp_path, rmem_max=0).profile is None


def test_a_low_rmem_max_is_named_with_the_root_command(tmp_path: Path):
    setup = dds.apply_shipped_profile({}, cwd=tmp_path, rmem_max=212_992)
    assert len(setup.warnings) == 1
    assert "net.core.rmem_max is 212992 bytes" in setup.warnings[0]
    assert f"sudo sysctl -w net.core.rmem_max={dds.RECEIVE_BUFFER_BYTES}" in setup.warnings[0]


def test_static_peers_keep_localhost_discovery_and_say_why(tmp_path: Path):
    environ = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": "192.168.1.2"}
    setup = dds.apply_shipped_profile(environ, cwd=tmp_path, rmem_max=dds.RECEIVE_BUFFER_BYTES)
    assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert setup.profile == dds.find_profile(dds.SHIPPED_PROFILE)
    assert any("ROS_STATIC_PEERS" in w for w in setup.warnings)
