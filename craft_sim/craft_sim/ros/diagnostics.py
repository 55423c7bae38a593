"""Diagnostics counters of a node, published as case_msgs/Counters on ``~/counters``
(latched): what it served and what it rejected, and the last warning.

Warnings are counted every time but logged throttled, per counter name: at most
``burst`` lines per ``period`` seconds, then one line saying how many were left out, so that
a flood of bad input cannot flood the log (the counters still count every one)."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable

from case_msgs.msg import Counters
from rclpy.node import Node

from . import convert
from .interface import COUNTERS, LATCHED


class CounterBoard:
    def __init__(self, node: Node, names: Iterable[str], period: float = 0.5,
                 log_burst: int = 5, log_period: float = 2.0) -> None:
        self.node = node
        self.values: Counter[str] = Counter({n: 0 for n in names})
        self.last_warning = ""
        self.log_burst, self.log_period = log_burst, log_period
        # name -> [window start, lines logged in it, lines left out of it]
        self._windows: dict[str, list[float]] = {}
        self._pub = node.create_publisher(Counters, COUNTERS, LATCHED)
        self._dirty = True
        self._timer = node.create_timer(period, self.flush)
        self.flush()

    def inc(self, name: str, n: int = 1) -> None:
        self.values[name] += n
        self._dirty = True

    def warn(self, name: str, message: str) -> None:
        """Count a rejection or problem, log it (throttled per name) and publish the counters
        (now when it was logged, else with the next periodic flush)."""
        self.values[name] += 1
        self.last_warning = f"{name}: {message}"
        self._dirty = True
        now = time.monotonic()
        w = self._windows.get(name)
        if w is None or now - w[0] >= self.log_period:
            if w is not None and w[2]:
                self.node.get_logger().warning(
                    f"{name}: {int(w[2])} more not logged in {self.log_period:g} s (the "
                    f"counter has them all: {self.values[name] - 1})")
            w = self._windows[name] = [now, 0, 0]
        if w[1] < self.log_burst:
            w[1] += 1
            self.node.get_logger().warning(f"{name}: {message}")
            self.flush()
        else:
            w[2] += 1

    def flush(self) -> None:
        if not self._dirty:
            return
        self._dirty = False
        self._pub.publish(convert.counters_msg(
            self.node.get_fully_qualified_name(), self.values, self.last_warning,
            self.node.get_clock().now().to_msg()))
