"""The one `main()` shape of the package's nodes (as demo_nodes_py's): init, build the node
(a refused parameter exits 2 with the reason), spin until Ctrl-C or shutdown, exit 0."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from .params import ConfigError


def spin_node(make: Callable[[], Node], name: str, args: list[str] | None = None) -> int:
    try:
        with rclpy.init(args=args):
            try:
                node = make()
            except ConfigError as e:
                print(f"{name}: refused: {e}", file=sys.stderr)
                return 2
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    return 0
