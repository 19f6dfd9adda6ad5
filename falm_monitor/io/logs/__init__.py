"""Logs in: each format behind the :class:`~.source.LogSource` protocol.

* :mod:`.source` (the protocol and the records the stages share), :mod:`.formats`
  (magic bytes), :mod:`.reading` (the format -> opener table, ``--list``, two passes);
* backends: :mod:`.bags` with :mod:`.bagread` (rosbag2 sqlite3 and mcap, split mcap),
  :mod:`.ros1bag` (ROS 1), :mod:`.salvage` and :mod:`.recover` (damaged storages),
  :mod:`.ulog` (PX4 ULog);
* consumers' rules: :mod:`.resolve` (which topics play which role), :mod:`.pairing`
  (the likely pair when none is named), :mod:`.extract` (the adapter stage: fields
  from what the log stores), :mod:`.probe` (the start and end, before a replay);
* :mod:`.simbags`: writing Odometry bags (the simulator's, the tests').

No reader takes the monitor's configuration (``test/test_layers.py``).
"""
