"""Packaging for flat_ros: an ament_python ROS 2 package that is also a plain pip-installable Python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "flat_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    package_data={PACKAGE: ["weights/*.safetensors", "weights/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch_scripts", glob("launch_scripts/*")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="flat_ros developers",
    maintainer_email="dev@flat-ros.invalid",
    description="Online point cloud registration with FLAT (fully-geometric cross-attention) for ROS 2",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "flat-ros = flat_ros.cli:main",
            "flat_registration_node = flat_ros.ros.node_main:main",
        ],
    },
)
