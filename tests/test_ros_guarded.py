"""guarded and guarded_service (craft_sim.ros.plumbing.diagnostics): what a node's callback
raises beyond the refusals it handles itself (a bug that some input reaches) is counted as
``callback_errors`` and logged, and the node carries on; a service still answers, with its
refusal fields at their defaults and the error in ``message``. Real ROS: a node with the
decorated callbacks, and a probe that publishes to it and calls it."""

from __future__ import annotations

import pytest
import rclpy
from case_msgs.srv import GetEpisodeResult
from std_msgs.msg import String

from craft_sim.ros.plumbing.diagnostics import (CALLBACK_ERRORS, CounterBoard, guarded,
                                                guarded_service)
from ros_helpers import Probe

TOPIC, SERVICE = "/guarded_test/in", "/guarded_test/get_episode_result"


class Fragile:
    """Callbacks with a bug that one input reaches (a message "boom", episode id 0)."""

    def __init__(self, node) -> None:
        self.context = node.context  # what a Node's own callbacks see as self.context
        self.counters = CounterBoard(node, (CALLBACK_ERRORS,), what="test")
        self.taken: list[str] = []
        node.create_subscription(String, TOPIC, self._on_text, 10)
        node.create_service(GetEpisodeResult, SERVICE, self._on_get)

    @guarded
    def _on_text(self, msg: String) -> None:
        if msg.data == "boom":
            raise KeyError("a key that is not there")
        if msg.data == "stop":  # a Ctrl-C inside a C call, as rclpy returns it
            raise SystemError("a call returned a result with an exception set") \
                from KeyboardInterrupt()
        self.taken.append(msg.data)

    @guarded_service
    def _on_get(self, request, response):
        response.found = True  # set before the bug: the answer must not keep it
        if request.episode_id == 98:
            raise SystemError("cut short") from KeyboardInterrupt()
        1 // int(request.episode_id)
        response.message = f"episode {request.episode_id}"
        return response


def test_a_raising_callback_is_counted_and_the_node_carries_on() -> None:
    host, client = Probe("guarded_host"), Probe("guarded_client")
    try:
        fragile = Fragile(host.node)
        pub = client.node.create_publisher(String, TOPIC, 10)
        cli = client.node.create_client(GetEpisodeResult, SERVICE)

        def spin_both(cond, what):
            def step():
                host.executor.spin_once(timeout_sec=0.02)
                return cond()
            return client.spin_until(step, 20, what)

        spin_both(lambda: pub.get_subscription_count() > 0 and cli.service_is_ready(),
                  "the fragile node")
        pub.publish(String(data="boom"))
        spin_both(lambda: fragile.counters.values[CALLBACK_ERRORS] == 1, "the error counted")
        pub.publish(String(data="after"))
        spin_both(lambda: fragile.taken == ["after"], "the next message taken")
        assert "_on_text: KeyError" in fragile.counters.last_warning

        def call(episode_id: int):
            future = cli.call_async(GetEpisodeResult.Request(episode_id=episode_id))
            spin_both(future.done, "the answer")
            return future.result()

        bad = call(0)
        assert not bad.found and bad.message.startswith(
            "internal error in _on_get: ZeroDivisionError"), bad
        assert fragile.counters.values[CALLBACK_ERRORS] == 2
        good = call(3)
        assert good.found and good.message == "episode 3"
        # A stop is not an error: raised on (spin_node judges it), not counted, no answer.
        with pytest.raises(SystemError):
            fragile._on_text(String(data="stop"))
        with pytest.raises(SystemError):
            fragile._on_get(GetEpisodeResult.Request(episode_id=98),
                            GetEpisodeResult.Response())
        assert fragile.counters.values[CALLBACK_ERRORS] == 2
    finally:
        client.close()
        host.close()
    assert rclpy.ok(context=host.context) is False
