"""Asynchronous service calls with a deadline, for nodes that must keep spinning.

The pattern of ros2/examples ``client_async_callback``: the client lives in a
ReentrantCallbackGroup, ``call_async`` returns a future and its done callback carries on;
here each call also gets a deadline, checked by ``check_deadlines`` (from a node timer),
after which the request is dropped and ``on_fail`` is told why. A server that is down,
killed or restarted thus shows up as a failure the caller can retry.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node

from .interface import SERVICE_QOS


class ServiceCaller:
    def __init__(self, node: Node, srv_type: type, name: str, timeout: float,
                 callback_group: CallbackGroup | None = None) -> None:
        self.node = node
        self.name = name
        self.timeout = timeout
        self.client = node.create_client(srv_type, name, callback_group=callback_group,
                                         qos_profile=SERVICE_QOS)
        self._pending: dict[int, tuple[Any, float, Callable, Callable]] = {}

    @property
    def busy(self) -> bool:
        return bool(self._pending)

    def ready(self) -> bool:
        return self.client.service_is_ready()

    def call(self, request: Any, on_done: Callable[[Any], None],
             on_fail: Callable[[str], None]) -> None:
        """Send `request`; later exactly one of on_done(response) / on_fail(reason)."""
        if not self.client.service_is_ready():
            on_fail(f"service {self.name} is not available")
            return
        future = self.client.call_async(request)
        key = id(future)
        self._pending[key] = (future, time.monotonic() + self.timeout, on_done, on_fail)
        future.add_done_callback(lambda f, key=key: self._done(key, f))

    def _done(self, key: int, future: Any) -> None:
        entry = self._pending.pop(key, None)
        if entry is None or future.cancelled():
            return  # timed out (or cancelled) before: on_fail was called then
        _, _, on_done, on_fail = entry
        exc = future.exception()
        if exc is not None:
            on_fail(f"{self.name} failed: {exc}")
        else:
            on_done(future.result())

    def check_deadlines(self) -> None:
        now = time.monotonic()
        for key, (future, deadline, _, on_fail) in list(self._pending.items()):
            if now >= deadline:
                del self._pending[key]
                self.client.remove_pending_request(future)
                future.cancel()
                on_fail(f"no answer from {self.name} within {self.timeout:g} s")
