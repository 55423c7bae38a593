"""The one `main()` shape of the package's nodes (as demo_nodes_py's): init, build the node
(a refused parameter exits 2 with the reason), spin until Ctrl-C or shutdown, exit 0.

The executor: ``CRAFT_ROS_EXECUTOR`` = ``single`` (rclpy's SingleThreadedExecutor, what
``rclpy.spin`` uses; the default) or ``multi`` (MultiThreadedExecutor, 2 threads);
``bench/profile_ros_step.py --executors`` compares them. (rclpy.experimental's
EventsExecutor of these wheels never ran a service callback here: a reset was not answered.)
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import (Executor, ExternalShutdownException, MultiThreadedExecutor,
                             SingleThreadedExecutor)
from rclpy.node import Node

from .params import ConfigError

EXECUTOR_ENV = "CRAFT_ROS_EXECUTOR"
EXECUTORS = ("single", "multi")
DEFAULT_EXECUTOR = "single"


def make_executor(kind: str) -> Executor:
    if kind == "single":
        return SingleThreadedExecutor()
    if kind == "multi":
        return MultiThreadedExecutor(num_threads=2)
    raise ValueError(f"{EXECUTOR_ENV} must be one of {list(EXECUTORS)}, got {kind!r}")


def spin_node(make: Callable[[], Node], name: str, args: list[str] | None = None) -> int:
    kind = os.environ.get(EXECUTOR_ENV) or DEFAULT_EXECUTOR
    if kind not in EXECUTORS:
        print(f"{name}: refused: {EXECUTOR_ENV} must be one of {list(EXECUTORS)}, got "
              f"{kind!r}", file=sys.stderr)
        return 2
    try:
        with rclpy.init(args=args):
            context = rclpy.utilities.get_default_context()
            try:
                node = make()
            except ConfigError as e:
                print(f"{name}: refused: {e}", file=sys.stderr)
                return 2
            executor = make_executor(kind)
            executor.add_node(node)
            try:
                executor.spin()
            except Exception:
                # Ctrl-C between two waits: rclpy's signal handler shut the context down
                # and the next wait fails with "context is not valid" (an RCLError), not
                # ExternalShutdownException. A shutdown, not a failure.
                if context.ok():
                    raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0
