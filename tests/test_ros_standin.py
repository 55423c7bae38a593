"""The `ros2` stand-in (scripts/ros2, installed as .venv/bin/ros2 by make setup): `ros2 run`
behaves as ros2run does, `ros2 bag info` reads bags through rosbags, and a real ros2 later
on PATH wins."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from ros_helpers import REPO, kill_with_children, ros2, wait_for


def run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([ros2(), *args], capture_output=True, text=True, timeout=60,
                          env=env or dict(os.environ))


def test_the_stand_in_is_the_ros2_on_path():
    text = Path(ros2()).read_text()
    assert "ros2-standin" in text and str(REPO / "scripts" / "ros2") in text


def test_ros2_run_errors_as_ros2run():
    r = run("run", "no_such_package", "x")
    assert r.returncode == 1 and r.stderr.strip() == "Package 'no_such_package' not found"
    r = run("run", "craft_sim", "no_such_executable")
    assert r.returncode == 1 and r.stderr.strip() == "No executable found"


def test_ros2_run_passes_arguments_and_the_exit_code():
    r = run("run", "case_agent", "run_episodes", "--episodes", "0")
    assert r.returncode == 2 and "--episodes must be >= 1" in r.stderr
    r = run("run", "case_agent", "run_episodes", "--help")
    assert r.returncode == 0 and "--summary" in r.stdout


def test_ros2_bag_info(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    String = store.types["std_msgs/msg/String"]
    bag = tmp_path / "bag"
    with Writer(bag, version=9) as w:
        a = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        b = w.add_connection("/other", "std_msgs/msg/String", typestore=store)
        for i, conn in enumerate([a, a, a, b]):
            w.write(conn, 1_000_000_000 + i * 250_000_000,
                    store.serialize_cdr(String(data=f"m{i}"), "std_msgs/msg/String"))
    r = run("bag", "info", str(bag))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "Messages:          4" in out
    assert "Duration:          0.750000000s" in out
    assert "Topic: /chatter | Type: std_msgs/msg/String | Count: 3" in out
    assert "Topic: /other | Type: std_msgs/msg/String | Count: 1" in out
    r = run("bag", "info", str(tmp_path / "missing"))
    assert r.returncode == 1 and "does not exist" in r.stderr


def test_a_real_ros2_later_on_path_wins(tmp_path):
    fake = tmp_path / "ros2"
    fake.write_text('#!/bin/sh\necho "real ros2 $*"\n')
    fake.chmod(0o755)
    env = dict(os.environ)
    venv_bin = str(Path(ros2()).parent)
    env["PATH"] = os.pathsep.join([venv_bin, str(tmp_path), env.get("PATH", "")])
    r = run("run", "pkg", "exe", "--ros-args", "-p", "a:=1", env=env)
    assert r.returncode == 0 and r.stdout.strip() == "real ros2 run pkg exe --ros-args -p a:=1"


def test_a_burst_of_ctrl_c_leaves_ros2_run_with_the_nodes_status(tmp_path):
    """Ctrl-C, then more of them once the node has finished (a terminal's burst): the node
    and the stand-in exit 0. Before, both put their old handlers back on the way out and a
    late SIGINT killed one of them (-2) in 3 of 38 bursts of an adversarial round."""
    import signal
    import time

    # a domain of its own, outside conftest's 1..200 of the test workers (Fast DDS: <= 232)
    env = {**os.environ, "ROS_DOMAIN_ID": str(201 + os.getpid() % 32)}
    for _ in range(2):
        proc = subprocess.Popen([ros2(), "run", "craft_sim", "bag_recorder", "--ros-args",
                                 "-p", f"out_dir:={tmp_path / 'bags'}"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=env)
        lines: list[str] = []
        try:
            for want in ("recording", "finished"):
                while not lines or want not in lines[-1]:
                    line = proc.stdout.readline()
                    assert line, "".join(lines)
                    lines.append(line)
                if want == "recording":
                    proc.send_signal(signal.SIGINT)
            for _ in range(10):  # the rest of the burst, to the stand-in
                if proc.poll() is not None:
                    break
                proc.send_signal(signal.SIGINT)
                time.sleep(0.02)
            out = "".join(lines) + proc.communicate(timeout=30)[0]
        finally:
            kill_with_children(proc)
        assert proc.returncode == 0, out
        assert "Traceback" not in out, out



def _running(pid: int) -> bool:
    """Alive and not a zombie (a killed orphan waits for init to reap it)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_kill_with_children_kills_the_node_under_the_stand_in(tmp_path):
    """A test's clean-up after a failure: the stand-in and the node it runs, not the stand-in
    alone (an orphaned node would go on in the worker's ROS domain)."""
    import signal

    from craft_sim.ros.plumbing.processes import child_pids

    proc = subprocess.Popen([ros2(), "run", "craft_sim", "bag_recorder", "--ros-args",
                             "-p", f"out_dir:={tmp_path / 'bags'}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while "recording" not in (line := proc.stdout.readline()):
            assert line, "bag_recorder ended before recording"
        (node,) = child_pids(proc.pid)
        assert _running(node)
    finally:
        kill_with_children(proc)
    assert proc.returncode == -signal.SIGKILL
    wait_for(lambda: not _running(node), 5, f"the node {node} to be gone")
    kill_with_children(proc)  # ended: nothing to do, and no error
