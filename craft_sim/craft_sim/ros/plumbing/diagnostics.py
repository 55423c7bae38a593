"""Diagnostics of a node: its counters (what it served, what it rejected, the last
warning) as case_msgs/Counters on ``~/counters``, and its health on the standard
``/diagnostics`` (diagnostic_msgs/DiagnosticArray: one DiagnosticStatus named
``<node>: <what>``, level OK, or WARN for ``HEALTH_HOLD`` s after a warning, with every
counter as a KeyValue), both at least every ``period`` s and at once after a logged warning.
``health_status`` builds one status (the bag recorder's too).

Warnings are counted every time but logged throttled, per counter name: at most
``burst`` lines per ``period`` seconds, then one line saying how many were left out, so that
a flood of bad input cannot flood the log (the counters still count every one)."""

from __future__ import annotations

import functools
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from case_msgs.msg import Counters
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import Header

from craft_sim.text import clipped
from . import convert
from .interface import COUNTERS, DIAGNOSTICS, qos_of
from .spin import is_stop

OK, WARN, ERROR = 0, 1, 2  # DiagnosticStatus levels
HEALTH_HOLD = 10.0  # s a WARN or ERROR stays after the problem that raised it
DIAGNOSTICS_PERIOD = 1.0  # s between two health messages


def health_status(name: str, counts: Mapping[str, int], level: int, message: str,
                  extra: Iterable[tuple[str, str]] = ()) -> DiagnosticStatus:
    """One DiagnosticStatus: `level` OK, WARN or ERROR; every counter as a KeyValue, then
    the `extra` (key, value) pairs."""
    if level not in (OK, WARN, ERROR):
        raise ValueError(f"diagnostic level must be 0 (OK), 1 (WARN) or 2 (ERROR), got {level}")
    values = [KeyValue(key=k, value=str(int(v))) for k, v in sorted(counts.items())]
    values += [KeyValue(key=k, value=v) for k, v in extra]
    return DiagnosticStatus(level=bytes([level]), name=name, message=message,
                            hardware_id="", values=values)


def diagnostics_publisher(node: Node) -> Any:
    return node.create_publisher(DiagnosticArray, DIAGNOSTICS, qos_of(DIAGNOSTICS))


def counters_publisher(node: Node) -> Any:
    """The node's ``~/counters`` (case_msgs/Counters)."""
    return node.create_publisher(Counters, COUNTERS, qos_of(DIAGNOSTICS))


def publish_counters(node: Node, pub: Any, values: Mapping[str, int],
                     last_warning: str = "") -> None:
    pub.publish(convert.counters_msg(node.get_fully_qualified_name(), values, last_warning,
                                     node.get_clock().now().to_msg()))


def publish_health(node: Node, pub: Any, statuses: list[DiagnosticStatus]) -> None:
    header = Header(stamp=node.get_clock().now().to_msg(), frame_id="")
    pub.publish(DiagnosticArray(header=header, status=statuses))


class CounterBoard:
    """A node's counters, logged warnings and health. `what`: the second part of the
    DiagnosticStatus name (``<node>: <what>``)."""

    def __init__(self, node: Node, names: Iterable[str], period: float = 0.5,
                 log_burst: int = 5, log_period: float = 2.0, what: str = "node") -> None:
        self.node = node
        self.values: Counter[str] = Counter({n: 0 for n in names})
        self.last_warning = ""
        self.log_burst, self.log_period = log_burst, log_period
        # name -> [window start, lines logged in it, lines left out of it]
        self._windows: dict[str, list[float]] = {}
        self.what = what
        self._pub = counters_publisher(node)
        self._health_pub = diagnostics_publisher(node)
        self._warned_at = -HEALTH_HOLD
        self._health_at = 0.0
        self._timer = node.create_timer(period, self.flush)
        self.flush()

    def inc(self, name: str, n: int = 1) -> None:
        self.values[name] += n

    def warn(self, name: str, message: str) -> None:
        """Count a rejection or problem, log it (throttled per name) and publish the counters
        (now when it was logged, else with the next periodic flush)."""
        self.values[name] += 1
        message = clipped(message)  # whatever it quotes: a log line, re-sent in counters
        self.last_warning = f"{name}: {message}"
        now = self._warned_at = time.monotonic()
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
            self.flush(health=True)
        else:
            w[2] += 1

    def health(self) -> tuple[int, str]:
        """(level, message): WARN for HEALTH_HOLD s after a warning, else OK."""
        if time.monotonic() - self._warned_at < HEALTH_HOLD:
            return WARN, self.last_warning
        return OK, "running"

    def flush(self, health: bool = False) -> None:
        """Publish the counters (every `period` s: a subscriber that comes late gets them
        within one period) and, at most every DIAGNOSTICS_PERIOD s or when a warning is
        logged (`health`), the health."""
        publish_counters(self.node, self._pub, self.values, self.last_warning)
        now = time.monotonic()
        if health or now - self._health_at >= DIAGNOSTICS_PERIOD:
            self._health_at = now
            level, message = self.health()
            publish_health(self.node, self._health_pub, [health_status(
                f"{self.node.get_name()}: {self.what}", self.values, level, message)])


CALLBACK_ERRORS = "callback_errors"  # the counter of what a guarded callback raised


def guarded(method: Callable[..., None]) -> Callable[..., None]:
    """A node's subscription or timer callback that no input can end: an exception is
    counted (``callback_errors`` of the node's ``counters``, a CounterBoard) and logged
    (throttled), and the node carries on; one of a stop (`spin.is_stop`) is raised on."""
    @functools.wraps(method)
    def run(self: Any, *args: Any) -> None:
        try:
            method(self, *args)
        except Exception as e:  # noqa: BLE001 - a node logs and carries on
            if is_stop(e, self.context):
                raise  # the node is stopping: spin_node's to judge, not an error
            self.counters.warn(CALLBACK_ERRORS, f"{method.__name__}: {type(e).__name__}: {e}")
    return run


def guarded_service(method: Callable[[Any, Any, Any], Any]) -> Callable[[Any, Any, Any], Any]:
    """A service callback that no request can end: as `guarded`, and the client still gets
    an answer, a fresh response (its refusal fields at their defaults: accepted, ok, found
    false) whose ``message`` names the error."""
    @functools.wraps(method)
    def run(self: Any, request: Any, response: Any) -> Any:
        try:
            return method(self, request, response)
        except Exception as e:  # noqa: BLE001 - a node logs and carries on
            if is_stop(e, self.context):
                raise  # a request cut short by the stop gets no answer, not a blank one
            what = f"{method.__name__}: {type(e).__name__}: {e}"
            self.counters.warn(CALLBACK_ERRORS, what)
            answer = type(response)()
            if hasattr(answer, "message"):
                answer.message = clipped(f"internal error in {what}")
            return answer
    return run
