"""What the ROS benches share: node processes started with ``ros2 run`` (their output in a
log file), the node's own pid and resident memory, a ROS_DOMAIN_ID of their own, and a
probe node spun in a background thread.

Run in the ROS 2 environment (``source scripts/ros_env.sh``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def own_domain_id() -> int:
    """A ROS_DOMAIN_ID for this run (from the pid, 201..232: apart from the tests' 1..200),
    unless ROS_DOMAIN_ID is set; set in os.environ so that the nodes inherit it."""
    if not os.environ.get("ROS_DOMAIN_ID"):
        os.environ["ROS_DOMAIN_ID"] = str(201 + os.getpid() % 32)
    return int(os.environ["ROS_DOMAIN_ID"])


def ros2() -> str:
    path = shutil.which("ros2")
    if not path:
        raise SystemExit("no ros2 on PATH: run `make setup` and `source scripts/ros_env.sh`")
    return path


def wait_for(cond: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.05)


class NodeProcess:
    """``ros2 run PKG EXE ARGS`` in the background, its output in ``<log_dir>/<name>.log``."""

    def __init__(self, log_dir: Path, name: str, pkg: str, exe: str, *args: str) -> None:
        self.name = name
        self.log_path = Path(log_dir) / f"{name}.log"
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen([ros2(), "run", pkg, exe, *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, env=dict(os.environ))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def node_pid(self) -> int:
        """The node's own process: the child of the ``ros2 run`` stand-in (the stand-in
        itself when a real ros2, which execs, runs it)."""
        try:
            text = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text()
        except OSError:
            return self.proc.pid
        kids = [int(p) for p in text.split()]
        return kids[0] if kids else self.proc.pid

    def rss_kib(self) -> int:
        return rss_kib(self.node_pid())

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                for pid in {self.node_pid(), self.proc.pid}:
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                self.proc.wait(timeout=5)
        self._log.close()
        return self.proc.returncode


def rss_kib(pid: int) -> int:
    """VmRSS of a process, from /proc/<pid>/status, in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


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
