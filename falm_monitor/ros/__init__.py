"""The ROS 2 side: the rclpy node beside a GNC stack (:mod:`.node`).

Only this package imports rclpy; it runs the core's streaming pipeline on the
messages it subscribes to and publishes the indicators and /diagnostics.
"""
