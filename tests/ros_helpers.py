"""Helpers for the ROS tests: node processes started with `ros2 run`, and a probe node in
the test process that spins only while a test waits on it.

Run in the ROS 2 environment (`source scripts/ros_env.sh`; `make test` does). Nothing here
skips when ROS is missing: the tests then fail, as a broken setup should.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# For the tests:
from craft_sim.ros.plumbing.processes import (  # noqa: F401
    NodeProcess, kill_with_children, ros2, wait_for)
from case_agent.ros.run_episodes import DISCOVERY_SETTLE
from case_msgs.srv import ResetEpisode
from craft_sim.ros.plumbing import interface as ifc
from craft_sim.ros import system
from craft_sim.ros.system import node  # noqa: F401 (for the tests: the system's nodes)

REPO = Path(__file__).resolve().parent.parent
# A probe subscription that keeps every message of a test's run (reliable, deep history).
KEEP_ALL = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


class Probe:
    """A node in the test process (own context), spun only inside `spin_until`."""

    def __init__(self, name: str = "test_probe") -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)

    def spin_until(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            value = cond()
            if value:
                return value
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def collect(self, msg_type: type, topic: str, qos: Any) -> list:
        """Subscribe; the returned list fills as messages arrive."""
        box: list = []
        self.node.create_subscription(msg_type, topic, box.append, qos)
        return box

    def client(self, srv_type: type, name: str, timeout: float = 10.0, qos_profile: Any = None):
        """A client once its service is ready, and a moment more: ready means the client has
        matched the server, not yet the server the client's response reader, and an answer
        sent before that is dropped (tests/test_ros_service_burst.py). The moment is
        run_episodes' before its first reset."""
        cli = (self.node.create_client(srv_type, name) if qos_profile is None
               else self.node.create_client(srv_type, name, qos_profile=qos_profile))
        self.spin_until(cli.service_is_ready, timeout, f"service {name}")
        self.spin_for(DISCOVERY_SETTLE)
        return cli

    def call(self, client, request, timeout: float = 10.0):
        future = client.call_async(request)
        self.spin_until(future.done, timeout, f"an answer from {client.srv_name}")
        return future.result()

    def publisher(self, msg_type: type, topic: str, qos: Any, subscribers: int = 1,
                  timeout: float = 10.0):
        """A publisher, once `subscribers` subscriptions have matched it."""
        pub = self.node.create_publisher(msg_type, topic, qos)
        self.spin_until(lambda: pub.get_subscription_count() >= subscribers, timeout,
                        f"{subscribers} subscriber(s) of {topic}")
        return pub

    def counters(self, node_ns_name: str) -> Callable[[], dict[str, int]]:
        """A function returning the latest counters of a node (e.g. '/sim_node')."""
        from case_msgs.msg import Counters
        from craft_sim.ros.plumbing import convert
        from craft_sim.ros.plumbing.interface import DEFAULT

        box = self.collect(Counters, f"{node_ns_name}/counters", DEFAULT)
        return lambda: convert.counters_to_dict(box[-1]) if box else {}


def probe_fixture(name: str) -> Any:
    """A module-scoped `probe` fixture: one Probe node called `name` for the module's tests,
    closed after the last of them. In a test module: ``probe = probe_fixture("x_probe")``."""
    @pytest.fixture(scope="module")
    def probe() -> Iterator[Probe]:
        p = Probe(name)
        yield p
        p.close()
    return probe


@contextmanager
def stopped_cleanly(procs: Mapping[str, NodeProcess]) -> Iterator[Mapping[str, NodeProcess]]:
    """Yield the processes; afterwards SIGINT them all (the last started first) and check
    that every one exited 0 (a node that crashed or hung in a test fails it here)."""
    try:
        yield procs
    finally:
        codes = system.stop(procs)
    assert codes == {label: 0 for label in procs}, codes


def wait_pairs_ready(probe: Probe, n: int) -> None:
    """Until each of system.pairs(n)'s simulators serves resets and its policy publishes
    actions."""
    for i in range(n):
        ns = system.pair_namespace(i)
        probe.client(ResetEpisode, f"{ns}/{ifc.RESET_EPISODE}", 30)
        probe.spin_until(lambda ns=ns: probe.node.count_publishers(
            f"{ns}/{ifc.ACTION}") >= 1, 60, f"the policy of {ns}")


def run_episodes(summary: Path, *args: str, probe: Probe | None = None, timeout: float = 240,
                 env: Mapping[str, str] | None = None) -> tuple[int, str, dict]:
    """`ros2 run case_agent run_episodes --summary SUMMARY ARGS` to its end: its exit status,
    its output (stdout and stderr, also kept next to the summary as .log) and the summary it
    wrote ({} without one). With a probe, the probe spins meanwhile (its subscriptions keep
    collecting what the nodes send). Killed, and the test failed, after `timeout` s."""
    log = summary.with_suffix(".log")
    with open(log, "w") as f:  # a file, not a pipe: a full pipe would stall the runner
        proc = subprocess.Popen([ros2(), "run", "case_agent", "run_episodes", "--summary",
                                 str(summary), *args], stdout=f, stderr=subprocess.STDOUT,
                                cwd=REPO, env=None if env is None else dict(env))
    try:
        if probe is not None:
            probe.spin_until(lambda: proc.poll() is not None, timeout, f"run_episodes {args}")
        else:
            proc.wait(timeout=timeout)
    finally:
        kill_with_children(proc)  # if still running
    data = json.loads(summary.read_text()) if summary.exists() else {}
    return proc.returncode, log.read_text(), data


def assert_no_episode_played(summary: dict, problem: str) -> None:
    """A runner's summary that played no episode to a result because of `problem`: refused
    before the first one (the error and no episodes), or, when discovery showed the problem
    only after the first reset, every episode given up at once (at least one)."""
    episodes = summary["episodes"]
    if "error" in summary:
        assert problem in summary["error"] and episodes == [], summary
    else:
        assert episodes and all(not e["ok"] and "steps" not in e for e in episodes), \
            episodes[:3]


def refused_at_start_up(package: str, executable: str, *ros_args: str,
                        timeout: float = 60) -> str:
    """`ros2 run PACKAGE EXECUTABLE --ros-args ROS_ARGS`, which must refuse to start: exit
    status 2 (the node names the refused parameter). Its output (stdout and stderr). It runs
    in its own session, so that a node that (wrongly) keeps running is killed with its
    launcher after `timeout` s and the test fails."""
    proc = subprocess.Popen([ros2(), "run", package, executable, "--ros-args", *ros_args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
    assert proc.returncode == 2, out
    return out
