"""falm_monitor: finite-amplitude logarithmic-measure transient-stability monitor.

The ROS-free core (configuration, estimator, theory, message adapters, pipeline,
replay) imports without ROS 2; only :mod:`falm_monitor.ros.node` needs ``rclpy``.
"""

__version__ = "0.1.0"
