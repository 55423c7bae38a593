"""What the ROS benches share: node processes started with ``ros2 run`` (their output in a
log file), the node's own pid and resident memory, a ROS_DOMAIN_ID of their own, and a
probe node spun in a background thread.

Run in the ROS 2 environment (``source scripts/ros_env.sh``).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

from craft_sim.ros.plumbing.processes import NodeProcess, ros2, rss_kib, wait_for  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]


def own_domain_id() -> int:
    """A ROS_DOMAIN_ID for this run (from the pid, 201..232: apart from the tests' 1..200),
    unless ROS_DOMAIN_ID is set; set in os.environ so that the nodes inherit it."""
    if not os.environ.get("ROS_DOMAIN_ID"):
        os.environ["ROS_DOMAIN_ID"] = str(201 + os.getpid() % 32)
    return int(os.environ["ROS_DOMAIN_ID"])


class SpinningNode:
    """An rclpy node of its own context, spun by a background thread until close()."""

    def __init__(self, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None
