"""The monitor's core rules, ROS-free: what a state and a reference become, and when.

The core layer is this package with :mod:`falm_monitor.estimator`,
:mod:`falm_monitor.measure`, :mod:`falm_monitor.config`,
:mod:`falm_monitor.adapters`, :mod:`falm_monitor.interfaces` and
:mod:`falm_monitor.errors`; it imports nothing above it (I/O, ROS, commands),
which ``test/test_layers.py`` checks on the import graph.

* :mod:`.conversion`: a message's fields, checked and expressed for comparison;
* :mod:`.association`: when a state is compared, with which reference;
* :mod:`.reference`: the reference buffer, interpolation and its limits;
* :mod:`.frames`, :mod:`.tf`, :mod:`.align`: frames, transforms, alignment;
* :mod:`.pipeline` and :mod:`.pipeline_batch`: the node's streaming path and the
  replay's vectorised twin;
* :mod:`.status`: the monitor's status levels (what /diagnostics says).
"""
