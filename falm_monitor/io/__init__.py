"""Input and output: recorded logs in, result files out (no ROS install needed).

* :mod:`.logs`: reading logs (rosbag2 folders and files, split mcap, ROS 1 bags,
  PX4 ULog) behind one protocol, deciding the topics' roles, the adapter stage
  that reads the fields, and writing simulated bags;
* :mod:`.results`: a run's folder, indicators.csv, the output bag, summary.json,
  the terminal table, JUnit;
* :mod:`.procs`: the worker processes both use (they die with their parent).

It imports the core layer, never the node or the commands.
"""
