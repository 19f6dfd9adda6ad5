"""Running a monitor node: the executor and Jazzy's shutdown pattern."""

from __future__ import annotations

import contextlib
import gc
import signal
import sys

import rclpy
from rclpy.executors import ExternalShutdownException

from ..config import NODE_NAME, ConfigError
from ..config.files import check_params_file, params_file_arguments
from ..errors import short
from ..interfaces import ExecutorKind


def make_executor(kind: str, context=None):
    """Return ``(executor, name)`` for the ``executor`` parameter.

    ``events``: rclpy.experimental.EventsExecutor (rclpy >= 7.1.4), far cheaper per
    message than the SingleThreadedExecutor's wait sets; ``auto`` takes it where
    rclpy has it.
    """
    if kind in (ExecutorKind.AUTO, ExecutorKind.EVENTS):
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            if kind == ExecutorKind.EVENTS:
                raise ConfigError("parameter 'executor' = 'events': this rclpy has no "
                                  "rclpy.experimental.EventsExecutor (rclpy >= 7.1.4 has); "
                                  "use auto or single_threaded") from None
        else:
            return EventsExecutor(context=context), "events"
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor(context=context), "single_threaded"


def spin(make, args=None) -> None:
    """Jazzy's shutdown pattern: SIGINT and SIGTERM end the spin without a traceback.

    The signals only set a flag (rclpy's own handler is off): the loop ends at its
    next turn, then the node leaves the executor, which gets one turn to let go of
    its callbacks, before anything is destroyed; in another order the
    EventsExecutor aborts the process (it refuses to be destroyed with callbacks
    registered). The loop of ``spin_once`` with a timeout, not ``spin()``: with no
    traffic the EventsExecutor's ``spin()`` holds a core, its ``spin_once`` loop
    idles at 0 %.
    """
    from rclpy.signals import SignalHandlerOptions

    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    argv = list(sys.argv if args is None else args)
    try:  # what rcl would refuse in a traceback, refused first in one line
        for path in params_file_arguments(argv):
            check_params_file(path)
    except ConfigError as err:
        raise SystemExit(f"{NODE_NAME}: {err}") from None
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except RuntimeError as err:  # rclpy's RCLError: rcl refused the arguments
        text = " ".join(str(err).split()).split(", at /")[0]
        raise SystemExit(f"{NODE_NAME}: rcl cannot start: {short(text, 150)}; check the "
                         "--ros-args") from None
    node = executor = None
    try:
        node = make(argv=sys.argv if args is None else args)
        executor, name = make_executor(node.get_parameter("executor").value)
        node.executed_by(name)
        node.get_logger().info(f"executor: {name}")
        executor.add_node(node)
        # everything made so far (rclpy, numpy, scipy, the node: ~60 000 objects) lives
        # as long as the process: out of the collector's reach, a full collection scans
        # only what came after, instead of holding the executor ~90 ms (a latency spike
        # on every input at once)
        gc.collect()
        gc.freeze()
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.5)
    except ConfigError as err:
        raise SystemExit(f"{NODE_NAME}: {err}") from None
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):  # a second one must not interrupt this
            signal.signal(sig, signal.SIG_IGN)
        if executor is not None and node is not None:
            executor.remove_node(node)
            with contextlib.suppress(Exception):  # a context already shut down: nothing to do
                executor.spin_once(timeout_sec=0.0)
        if node is not None:
            node.destroy_node()
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
        del executor


__all__ = ["make_executor", "spin"]
