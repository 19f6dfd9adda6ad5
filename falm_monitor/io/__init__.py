"""Input and output: recorded logs in, result files out (no ROS install needed).

* :mod:`.bags` (rosbag2 folders and files, split mcap, ROS 1 bags), :mod:`.salvage`
  (the readable prefix of a truncated mcap), :mod:`.ulog` (PX4 ULog), :mod:`.reading`
  (a log's messages as field arrays, chunk by chunk);
* :mod:`.outputs` (a run's folder, indicators.csv, the output bag), :mod:`.summary`
  (summary.json, the terminal table, JUnit);
* :mod:`.simbags`: writing Odometry bags (the simulator's, the tests').

It imports the core layer, never the node or the commands.
"""
