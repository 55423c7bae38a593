"""The node tests/test_ros_lean_executor.py runs in a second process, in the `spin_node`
shape (craft_sim.ros.plumbing.spin) with the executor CRAFT_ROS_EXECUTOR names: one of
each kind of entity, each reporting on ``lean/out`` what it did.

- ``lean/in`` (std_msgs/String, callback with message info): answers ``gid <data> <hex of
  the publisher's gid>``; data ``call N``: calls ``lean/ask`` (the test's service, through
  plumbing/calls.py's ServiceCaller: a future and its done callback), answers ``answer
  <its message>``; ``guard``: another thread triggers a guard condition, whose callback
  answers ``guard``;
- ``lean/srv`` (GetEpisodeResult): ``served N``;
- a timer (20 Hz, its callback takes TimerInfo) publishes on ``lean/tick``;
- data ``grow`` on ``lean/in``: a one-shot timer (0.05 s) adds ``lean/late`` (a
  subscription) and ``lean/late_srv`` (a service), says ``late ready`` and destroys itself;
  data ``second``: a second node ``lean_second`` with a subscription ``lean/second``
  (answers ``second <data>``) is added to the executor (nothing else changes), ``second
  ready``;
- parameter ``answer`` (int, 1): the parameter services.
"""

import sys
import threading

import rclpy
from rclpy.node import Node
from rclpy.timer import TimerInfo
from std_msgs.msg import String

from case_msgs.srv import GetEpisodeResult
from craft_sim.ros.plumbing.calls import ServiceCaller
from craft_sim.ros.plumbing.spin import spin_node

RELIABLE_DEPTH = 100


def make() -> Node:
    node = rclpy.create_node("lean_node")
    node.declare_parameter("answer", 1)
    out = node.create_publisher(String, "lean/out", RELIABLE_DEPTH)
    ticks = node.create_publisher(String, "lean/tick", RELIABLE_DEPTH)
    caller = ServiceCaller(node, GetEpisodeResult, "lean/ask", timeout=5.0)

    def say(text: str) -> None:
        out.publish(String(data=text))

    guard = node.create_guard_condition(lambda: say("guard"))

    def on_in(msg: String, info: dict) -> None:
        gid = bytes(info["publisher_gid"]["data"])
        say(f"gid {msg.data} {gid.hex()}")
        if msg.data.startswith("call "):
            caller.call(GetEpisodeResult.Request(episode_id=int(msg.data.split()[1])),
                        lambda resp: say(f"answer {resp.message}"),
                        lambda why: say(f"failed {why}"))
        elif msg.data == "guard":
            threading.Timer(0.05, guard.trigger).start()
        elif msg.data == "grow":
            once.append(node.create_timer(0.05, grow))
        elif msg.data == "second":
            second = rclpy.create_node("lean_second")
            second.create_subscription(String, "lean/second",
                                       lambda m: say(f"second {m.data}"), RELIABLE_DEPTH)
            node.executor.add_node(second)
            say("second ready")

    node.create_subscription(String, "lean/in", on_in, RELIABLE_DEPTH)

    def serve(req: GetEpisodeResult.Request, resp: GetEpisodeResult.Response
              ) -> GetEpisodeResult.Response:
        resp.found, resp.message = True, f"served {req.episode_id}"
        return resp

    node.create_service(GetEpisodeResult, "lean/srv", serve)
    count = [0]

    def tick(info: TimerInfo) -> None:  # rclpy passes TimerInfo by this annotation
        count[0] += 1
        ticks.publish(String(data=f"{count[0]} {type(info).__name__}"))
        caller.check_deadlines()

    node.create_timer(0.05, tick)

    once: list = []  # the one-shot timer of "grow"

    def grow() -> None:
        node.destroy_timer(once.pop())
        node.create_subscription(
            String, "lean/late",
            lambda m, i: say(f"late {m.data} {bytes(i['publisher_gid']['data']).hex()}"),
            RELIABLE_DEPTH)
        node.create_service(GetEpisodeResult, "lean/late_srv",
                            lambda req, resp: setattr(resp, "message",
                                                      f"late {req.episode_id}") or resp)
        say("late ready")

    return node


if __name__ == "__main__":
    sys.exit(spin_node(make, "lean_node"))
