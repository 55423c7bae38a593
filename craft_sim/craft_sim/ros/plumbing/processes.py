"""Node processes started with ``ros2 run`` (the main job, the ROS tests and the ROS
benches all start and stop nodes this one way): output in a log file, SIGINT to stop
(SIGKILL after a timeout), the node's own pid and resident memory.

Imports no rclpy: it only runs processes. Use it in the ROS 2 environment
(``source scripts/ros_env.sh``).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any


def ros2() -> str:
    path = shutil.which("ros2")
    if not path:
        raise RuntimeError("no ros2 on PATH: run `make setup` and `source scripts/ros_env.sh`")
    return path


def wait_for(cond: Callable[[], Any], timeout: float, what: str,
             interval: float = 0.05) -> Any:
    """Poll `cond` until it returns something true (returned) or `timeout` passes
    (TimeoutError naming `what`)."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(interval)


def rss_kib(pid: int) -> int:
    """VmRSS of a process, from /proc/<pid>/status, in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS in /proc/{pid}/status")


def child_pids(pid: int) -> list[int]:
    """The pids of a process's children ([] once it is gone): under the ``ros2 run``
    stand-in, the node."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def kill_with_children(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """SIGKILL a launched process and its children, then reap it; nothing if it has ended
    (its pid may be another process's by now). SIGKILL to the stand-in alone would leave
    the node running (it forwards only the signals it can catch)."""
    if proc.poll() is not None:
        return
    for pid in child_pids(proc.pid):  # still its children: it has not reaped them
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.kill()
    proc.wait(timeout=timeout)


class NodeProcess:
    """``ros2 run PKG EXE ARGS`` in the background, its output in ``<log_dir>/<name>.log``."""

    def __init__(self, log_dir: str | Path, name: str, pkg: str, exe: str, *args: str,
                 env: dict[str, str] | None = None) -> None:
        self.name = name
        self.log_path = Path(log_dir) / f"{name}.log"
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        command = [ros2(), "run", pkg, exe, *args]  # first: it raises when there is no ros2
        self._log = open(self.log_path, "ab")
        self._log_start = self.log_path.stat().st_size  # an earlier process's lines before
        try:
            self.proc = subprocess.Popen(command, stdout=self._log, stderr=subprocess.STDOUT,
                                         env=dict(os.environ) if env is None else env)
        except BaseException:
            self._log.close()
            raise

    def log(self) -> str:
        """What this process has written to its log (not an earlier one's, in the same file)."""
        with open(self.log_path, "rb") as f:
            f.seek(self._log_start)
            return f.read().decode(errors="replace")

    def wait_log(self, text: str, timeout: float = 10.0) -> None:
        wait_for(lambda: text in self.log(), timeout, f"{text!r} in the log of {self.name}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def children(self) -> list[int]:
        """The pids of the launcher's children: the node (under the ros2 stand-in)."""
        return child_pids(self.proc.pid)

    def node_pid(self) -> int:
        """The node's own process: the child of the ``ros2 run`` stand-in (the launched
        process itself when a real ros2, which execs, runs it)."""
        kids = self.children()
        return kids[0] if kids else self.proc.pid

    def rss_kib(self) -> int:
        return rss_kib(self.node_pid())

    def kill_node(self) -> None:
        """SIGKILL the node itself (as a crash would): no clean shutdown at all."""
        for pid in self.children() or [self.proc.pid]:
            os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        self._log.close()

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int | None:
        """Signal the launcher (which forwards it to the node) and wait; SIGKILL both
        after `timeout`. Returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                kill_with_children(self.proc)
        self._log.close()
        return self.proc.returncode
