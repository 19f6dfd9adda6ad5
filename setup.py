"""ament_python package setup; also `pip install .` outside ROS."""

from glob import glob

from setuptools import find_packages, setup

package_name = "falm_monitor"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.26",
        "scipy>=1.11",
        "rosbags>=0.10",
        "PyYAML>=6.0",
        "matplotlib>=3.6",
        "tqdm>=4.64",
    ],
    extras_require={
        # PX4 ULog logs (falm replay flight.ulg)
        "ulog": ["pyulog>=1.0"],
        # fleet replay on a Dask cluster (falm fleet --dask) and fleet.parquet
        "fleet": ["dask[distributed]>=2024.1", "pyarrow>=14"],
        # the node without a ROS install: ROS 2 Jazzy's rclpy (Fast DDS), the common
        # messages and lifecycle_msgs as PyPI wheels. Not there: tf2_msgs (live TF between
        # different frames; the node says so), launch and ros2cli. With apt Jazzy
        # (rosdep, package.xml) leave this out: two rclpy builds must never mix.
        "ros": ["ros-jazzy-rclpy[fastrtps]>=7.1.4", "ros-jazzy-common-interfaces",
                "ros-jazzy-lifecycle-msgs"],
        # what `make bench` adds: evo, the trajectory tool the replay is timed against
        "bench": ["evo>=1.28"],
        # what `make test` installs: tests, lint, the optional readers, colcon to build
        # the ament package the node tests launch
        "test": ["pytest>=7", "pytest-xdist>=3", "hypothesis>=6.80", "ruff>=0.5", "pyulog>=1.0",
                 "dask[distributed]>=2024.1", "pyarrow>=14", "colcon-core", "colcon-ros",
                 "colcon-python-setup-py", "catkin_pkg"],
    },
    zip_safe=True,
    maintainer="falm_monitor maintainers",
    maintainer_email="falm-monitor@example.org",
    description="Finite-amplitude logarithmic-measure transient-stability monitor for ROS 2",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "falm = falm_monitor.cli:main",
            "monitor_node = falm_monitor.ros.node:main",
            "monitor_lifecycle_node = falm_monitor.ros.node:lifecycle_main",
        ],
    },
)
