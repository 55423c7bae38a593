"""The bag recorder's health on /diagnostics (diagnostic_msgs/DiagnosticArray) and its
counters on ~/counters, through real ROS: OK with every counter while all is well; WARN
naming the problem after a message that does not deserialize (published raw, truncated),
which is counted and kept out of the bags."""

from __future__ import annotations

import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from case_msgs.msg import Counters, Observation
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from craft_sim.ros.plumbing.convert import counters_to_dict
from craft_sim.ros.plumbing.interface import DEFAULT, DIAGNOSTICS, qos_of
from craft_sim.ros.recorder import Recorder


def _spin_until(executor, cond, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        executor.spin_once(timeout_sec=0.05)
    return cond()


def test_the_recorder_reports_its_health_on_diagnostics(tmp_path):
    context = rclpy.Context()
    rclpy.init(context=context)
    rec = probe = None
    try:
        rec = Recorder(context=context, parameter_overrides=[
            Parameter("out_dir", value=str(tmp_path / "bags"))])
        probe = rclpy.create_node("health_probe", context=context)
        got: list[DiagnosticArray] = []
        probe.create_subscription(DiagnosticArray, DIAGNOSTICS, got.append, 10)
        counters: list[Counters] = []  # its ~/counters, as every node's
        probe.create_subscription(Counters, "/bag_recorder/counters", counters.append,
                                  qos_of(DIAGNOSTICS))
        pub = probe.create_publisher(Observation, "craft/observation", DEFAULT)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(rec)
        executor.add_node(probe)

        def status() -> DiagnosticStatus | None:
            return got[-1].status[0] if got else None

        _spin_until(executor, lambda: got, 5, "a DiagnosticArray")
        s = status()
        assert s.name == "bag_recorder: bags" and s.level == DiagnosticStatus.OK, s
        values = {kv.key: kv.value for kv in s.values}
        assert values["unreadable"] == "0" and values["open_bags"] == "0"
        assert values["out_dir"] == str(tmp_path / "bags")

        _spin_until(executor, lambda: pub.get_subscription_count() >= 1, 5, "the recorder")
        stamp = Time(sec=1, nanosec=2)
        image = Image(header=Header(stamp=stamp), height=33, width=30, encoding="rgb8",
                      step=90, data=np.zeros(2970, np.uint8).tobytes())
        data = serialize_message(Observation(header=Header(stamp=stamp), episode_id=1, step=0,
                                             image=image))
        pub.publish(data[:-500])  # raw bytes: one truncated message
        _spin_until(executor, lambda: status().level == DiagnosticStatus.WARN, 5,
                    "a WARN status")
        s = status()
        assert "unreadable 1" in s.message, s.message
        assert {kv.key: kv.value for kv in s.values}["unreadable"] == "1"
        assert rec.bags.counts["unreadable"] == 1 and rec.bags.counts["messages"] == 0
        _spin_until(executor, lambda: counters and counters_to_dict(counters[-1]).get(
            "unreadable") == 1, 5, "the counters with the unreadable message")
        assert counters[-1].node == "/bag_recorder" and "unreadable 1" in counters[-1].last_warning
    finally:
        for n in (rec, probe):
            if n is not None:
                if n is rec:
                    n.finish()
                n.destroy_node()
        rclpy.shutdown(context=context)


def test_the_nodes_report_their_health_on_diagnostics():
    """sim_node, reference_server and policy_node (the same helper as the recorder's): one
    status each, OK with every counter; WARN with the reason after a rejection."""
    from case_agent.ros.policy_node import PolicyNode
    from case_msgs.msg import Action
    from craft_sim.ros.reference_server import ReferenceServer
    from craft_sim.ros.sim_node import SimNode

    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    try:
        nodes += [SimNode(context=context), ReferenceServer(context=context),
                  PolicyNode(context=context, parameter_overrides=[
                      Parameter("mode", value="expert")])]
        probe = rclpy.create_node("health_probe", context=context)
        nodes.append(probe)
        latest: dict[str, DiagnosticStatus] = {}
        probe.create_subscription(DiagnosticArray, DIAGNOSTICS, lambda m: latest.update(
            {s.name: s for s in m.status}), 10)
        executor = SingleThreadedExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        names = {"sim_node: simulator", "reference_server: references",
                 "policy_node: policy (expert)"}
        _spin_until(executor, lambda: names <= set(latest), 5, f"statuses {names}")
        for name in names:
            assert latest[name].level == DiagnosticStatus.OK, latest[name]
        values = {kv.key: kv.value for kv in latest["sim_node: simulator"].values}
        assert values["actions"] == "0" and values["no_episode"] == "0", values
        pub = probe.create_publisher(Action, "craft/action", DEFAULT)
        _spin_until(executor, lambda: pub.get_subscription_count() >= 1, 5, "the simulator")
        pub.publish(Action(episode_id=3, step=0, action=1))  # no episode is running
        _spin_until(executor, lambda: latest["sim_node: simulator"].level
                    == DiagnosticStatus.WARN, 5, "a WARN status")
        s = latest["sim_node: simulator"]
        assert s.message.startswith("no_episode: rejected action 1"), s.message
        assert {kv.key: kv.value for kv in s.values}["no_episode"] == "1"
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.shutdown(context=context)
