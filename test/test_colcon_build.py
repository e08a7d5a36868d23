"""A real ``colcon build`` of the package in a temporary workspace installs what ``ros2 run``/``launch`` need."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# What a user drops into ``<ws>/src/flat_ros``: the package files only (no venv, tests or build outputs).
PACKAGE_FILES = ("package.xml", "setup.py", "setup.cfg")
PACKAGE_DIRS = ("resource", "flat_ros", "config", "launch_scripts")
EXECUTABLES = ("flat_registration_node", "flat-ros")
pytestmark = pytest.mark.slow  # a real build in a subprocess: seconds, not milliseconds


def colcon_executable() -> Path:
    """The colcon of the interpreter running the tests (the project venv), or a skip when it is not installed."""
    colcon = Path(sys.executable).parent / "colcon"
    if not colcon.is_file():
        pytest.skip(f"colcon is not installed next to {sys.executable} (pip install colcon-common-extensions)")
    return colcon


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """Build the package with colcon once; return ``install/flat_ros``."""
    colcon = colcon_executable()
    workspace = tmp_path_factory.mktemp("colcon_ws")
    source = workspace / "src" / "flat_ros"
    source.mkdir(parents=True)
    for name in PACKAGE_FILES:
        shutil.copy2(REPO / name, source / name)
    for name in PACKAGE_DIRS:
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    env = dict(os.environ, COLCON_HOME=str(workspace / ".colcon"))  # no user defaults or mixins
    result = subprocess.run([str(colcon), "build", "--event-handlers", "console_direct-"], cwd=workspace, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"colcon build failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}"
    return workspace / "install" / "flat_ros"


def test_share_holds_package_xml_marker_config_and_launch_scripts(installed):
    share = installed / "share" / "flat_ros"
    assert (share / "package.xml").read_bytes() == (REPO / "package.xml").read_bytes()
    assert (installed / "share" / "ament_index" / "resource_index" / "packages" / "flat_ros").is_file()
    for folder, patterns in (("config", ("*.yaml", "*.xml")), ("launch_scripts", ("*",))):
        assert (share / folder).is_dir()
        expected = sorted(p.name for pattern in patterns for p in (REPO / folder).glob(pattern) if p.is_file())
        assert sorted(p.name for p in (share / folder).iterdir()) == expected
    assert (share / "config" / "indoor.yaml").is_file()
    assert (share / "config" / "fastdds.xml").is_file()  # the entry point's Fast DDS profile (docs/dds.md)


def test_executables_are_installed_in_lib_flat_ros(installed):
    for name in EXECUTABLES:
        script = installed / "lib" / "flat_ros" / name
        assert script.is_file() and os.access(script, os.X_OK), script
        interpreter = script.read_text().splitlines()[0].removeprefix("#!").split()[0]
        assert Path(interpreter).is_file(), f"{script} starts with a missing interpreter {interpreter}"


def test_install_space_provides_the_package(installed):
    site_packages = next((installed / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site_packages))
    result = subprocess.run([sys.executable, "-c", "import flat_ros.io as io; print(io.__file__)"], cwd=installed,
                            env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert Path(result.stdout.strip()).is_relative_to(site_packages)
