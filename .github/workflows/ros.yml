# Builds and tests falm_monitor on a real ROS 2 Jazzy install (Ubuntu 24.04, Python
# 3.12, numpy 1.26, scipy 1.11): the same tests as `make test`, the node's included
# (FALM_REQUIRE_ROS=1: a ROS test that skips fails the job).
name: ros2-jazzy
on:
  push:
  pull_request:
jobs:
  colcon:
    runs-on: ubuntu-24.04
    container:
      image: ros:jazzy-ros-base
    defaults:
      run:
        shell: bash
    steps:
      - uses: actions/checkout@v4
        with:
          path: src/falm_monitor
      - name: Install dependencies (Ubuntu packages, rosbags from pip, then rosdep)
        run: |
          apt-get update
          apt-get install -y python3-pip python3-numpy python3-scipy python3-yaml \
            python3-matplotlib python3-tqdm python3-pytest python3-hypothesis \
            ros-jazzy-diagnostic-msgs ros-jazzy-launch-ros
          pip3 install --break-system-packages rosbags pyulog "dask[distributed]" pyarrow \
            colcon-core colcon-python-setup-py
          rosdep update
          rosdep install --from-paths src --ignore-src -y --rosdistro jazzy \
            --skip-keys python3-rosbags-pip
      - name: colcon build
        run: |
          source /opt/ros/jazzy/setup.bash
          colcon build --event-handlers console_direct+
      - name: colcon test
        run: |
          source /opt/ros/jazzy/setup.bash
          source install/setup.bash
          FALM_REQUIRE_ROS=1 colcon test --event-handlers console_direct+ \
            --pytest-args -q -p no:launch_testing -p no:launch_ros
          colcon test-result --verbose
      - name: Node smoke test (ros2 run, topics)
        run: |
          source /opt/ros/jazzy/setup.bash
          source install/setup.bash
          timeout 10 ros2 launch falm_monitor monitor.launch.py & sleep 5
          ros2 node list | grep falm_monitor
          ros2 topic list | grep /falm/alarm
          wait || true
