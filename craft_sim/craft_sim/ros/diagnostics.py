"""Diagnostics counters of a node, published as case_msgs/Counters on ``~/counters``
(latched): what it served and what it rejected, and the last warning."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

from case_msgs.msg import Counters
from rclpy.node import Node

from . import convert
from .interface import COUNTERS, LATCHED


class CounterBoard:
    def __init__(self, node: Node, names: Iterable[str], period: float = 0.5) -> None:
        self.node = node
        self.values: Counter[str] = Counter({n: 0 for n in names})
        self.last_warning = ""
        self._pub = node.create_publisher(Counters, COUNTERS, LATCHED)
        self._dirty = True
        self._timer = node.create_timer(period, self.flush)
        self.flush()

    def inc(self, name: str, n: int = 1) -> None:
        self.values[name] += n
        self._dirty = True

    def warn(self, name: str, message: str) -> None:
        """Count a rejection or problem, log it, publish the counters now."""
        self.values[name] += 1
        self.last_warning = f"{name}: {message}"
        self.node.get_logger().warning(f"{name}: {message}")
        self._dirty = True
        self.flush()

    def flush(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        self._pub.publish(convert.counters_msg(
            self.node.get_fully_qualified_name(), self.values, self.last_warning,
            self.node.get_clock().now().to_msg()))
