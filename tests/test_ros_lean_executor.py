"""The lean executor (craft_sim.ros.plumbing.lean_executor.CachedWaitSetExecutor,
``CRAFT_ROS_EXECUTOR=lean``) on the whole node surface, with real nodes in two processes:
tests/lean_node.py spun by ``spin_node`` in a child process, this test's probe node in
another. Message-info callbacks (the publisher's gid), a service, an async client call's
future, timers (with TimerInfo), a guard condition triggered from another thread, the
parameter services, entities and a node added after the first spin, SIGINT and SIGTERM; then the
real system (sim_node, reference_server, policy_node in expert mode) all on ``lean``; and in
this process: a callback's exception raised from spin_once (and the executor carrying on), a
coroutine callback awaiting a future, spin_until_future_complete, a subscription destroyed
in its own callback.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
from std_msgs.msg import String

from case_msgs.srv import GetEpisodeResult
from craft_sim.ros.plumbing.participant import PARTICIPANT_BYTES
from craft_sim.ros.plumbing.spin import EXECUTOR_ENV

from ros_helpers import Probe, node, ros2, stopped_cleanly, wait_for

LEAN_NODE = Path(__file__).resolve().parent / "lean_node.py"
DEPTH = 100


def lean_env() -> dict[str, str]:
    return {**os.environ, EXECUTOR_ENV: "lean"}


class Child:
    """tests/lean_node.py in its own process, its output in a log file."""

    def __init__(self, log: Path, env: dict[str, str]) -> None:
        self.log_path = log
        self._log = open(log, "wb")
        self.proc = subprocess.Popen([sys.executable, str(LEAN_NODE)], stdout=self._log,
                                     stderr=subprocess.STDOUT, env=env)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return -9  # hung: fails the test's exit-status assertion
        finally:
            self._log.close()


@pytest.fixture
def probe():
    p = Probe("lean_probe")
    yield p
    p.close()


def said(out: list, prefix: str) -> list[str]:
    return [m.data for m in out if m.data.startswith(prefix)]


def test_a_lean_node_serves_every_kind_of_entity(tmp_path, probe):
    out = probe.collect(String, "lean/out", DEPTH)
    ticks = probe.collect(String, "lean/tick", DEPTH)
    answers: list[int] = []

    def ask(req, resp):
        answers.append(req.episode_id)
        resp.found, resp.message = True, f"probe {req.episode_id}"
        return resp

    probe.node.create_service(GetEpisodeResult, "lean/ask", ask)
    child = Child(tmp_path / "lean_node.log", lean_env())
    try:
        wait_for(lambda: "executor: lean" in child.log(), 30, "executor: lean in the log")
        pub = probe.publisher(String, "lean/in", DEPTH)
        other = probe.node.create_publisher(String, "lean/in", DEPTH)
        probe.spin_until(lambda: other.get_subscription_count() >= 1, 10, "other matched")

        # Message info: the gid of the publisher that sent each message.
        pub.publish(String(data="a"))
        other.publish(String(data="b"))
        probe.spin_until(lambda: len(said(out, "gid ")) >= 2, 10, "two gids")
        gids = {m.split()[1]: bytes.fromhex(m.split()[2]) for m in said(out, "gid ")}
        assert len(gids["a"]) >= PARTICIPANT_BYTES and gids["a"] != gids["b"], gids
        # One process, one participant: both gids start with its GUID prefix.
        assert gids["a"][:PARTICIPANT_BYTES] == gids["b"][:PARTICIPANT_BYTES], gids

        # A service, answered.
        srv = probe.client(GetEpisodeResult, "lean/srv")
        resp = probe.call(srv, GetEpisodeResult.Request(episode_id=7))
        assert resp.found and resp.message == "served 7"

        # An async client call of the child: its future completes, the done callback runs.
        # (Asked again while the child's client has not discovered lean/ask yet: it then
        # says "failed ... not available" and sends nothing; or when the answer to its new
        # client was dropped before the probe matched its reader, the discovery race of
        # test_ros_service_burst.py: "failed no answer ... within 5 s".)
        for _ in range(20):
            pub.publish(String(data="call 11"))
            probe.spin_until(lambda: said(out, "answer ") or said(out, "failed "), 10,
                             "the child's answer")
            if said(out, "answer "):
                break
            assert all("not available" in m or "no answer from lean/ask" in m
                       for m in said(out, "failed ")), out
            out[:] = [m for m in out if not m.data.startswith("failed ")]
            probe.spin_for(0.5)
        assert set(answers) == {11} and said(out, "answer ") == ["answer probe 11"]

        # A guard condition triggered from another thread of the child wakes its wait.
        pub.publish(String(data="guard"))
        probe.spin_until(lambda: said(out, "guard"), 10, "the guard's callback")

        # Timers fire, with TimerInfo where the callback asks for it.
        probe.spin_until(lambda: len(ticks) >= 5, 10, "5 ticks")
        first = [int(m.data.split()[0]) for m in ticks]
        assert first == sorted(first) and {m.data.split()[1] for m in ticks} == {"TimerInfo"}

        # The parameter services.
        setp = probe.client(SetParameters, "lean_node/set_parameters")
        value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=5)
        res = probe.call(setp, SetParameters.Request(
            parameters=[Parameter(name="answer", value=value)]))
        assert [r.successful for r in res.results] == [True]
        getp = probe.client(GetParameters, "lean_node/get_parameters")
        got = probe.call(getp, GetParameters.Request(names=["answer"]))
        assert [v.integer_value for v in got.values] == [5]

        # Entities created in a callback after spinning began: served too.
        pub.publish(String(data="grow"))
        probe.spin_until(lambda: said(out, "late ready"), 10, "the late entities")
        late = probe.publisher(String, "lean/late", DEPTH)
        late.publish(String(data="x"))
        probe.spin_until(lambda: said(out, "late x"), 10, "the late subscription")
        # its message info came with it: the probe's gid (the same participant as a's and b's)
        late_gid = bytes.fromhex(said(out, "late x")[0].split()[2])
        assert late_gid[:PARTICIPANT_BYTES] == gids["a"][:PARTICIPANT_BYTES], late_gid
        assert late_gid not in gids.values(), (late_gid, gids)
        late_srv = probe.client(GetEpisodeResult, "lean/late_srv")
        assert probe.call(late_srv, GetEpisodeResult.Request(episode_id=3)).message == \
            "late 3"
        # ... and a node added to the executor then (add_node alone).
        pub.publish(String(data="second"))
        probe.spin_until(lambda: said(out, "second ready"), 10, "the second node")
        second = probe.publisher(String, "lean/second", DEPTH)
        second.publish(String(data="y"))
        probe.spin_until(lambda: said(out, "second y"), 10, "the second node's callback")
        assert child.proc.poll() is None, child.log()
    finally:
        code = child.stop(signal.SIGINT)
    assert code == 0, child.log()
    assert "Traceback" not in child.log(), child.log()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_lean_node_stops_on_a_signal(tmp_path, probe, sig):
    child = Child(tmp_path / "lean_node.log", lean_env())
    try:
        wait_for(lambda: "executor: lean" in child.log(), 30, "executor: lean in the log")
        srv = probe.client(GetEpisodeResult, "lean/srv")  # spinning: it answers
        assert probe.call(srv, GetEpisodeResult.Request(episode_id=1)).found
    finally:
        start = time.monotonic()
        code = child.stop(sig)
    assert code == 0, child.log()
    assert time.monotonic() - start < 5, "it took long to stop"
    assert "Traceback" not in child.log(), child.log()


def test_the_system_on_the_lean_executor_plays_episodes(tmp_path):
    env = lean_env()
    procs = {"ref": node("reference_server").start(tmp_path, env, log_name="ref"),
             "sim": node("sim_node").start(tmp_path, env, log_name="sim"),
             "policy": node("policy_node", mode="expert").start(tmp_path, env,
                                                                  log_name="policy")}
    with stopped_cleanly(procs):
        for p in procs.values():  # policy_node (message-info callbacks) accepts lean
            p.wait_log("executor: lean", 30)
        summary = tmp_path / "summary.json"
        run = subprocess.run([ros2(), "run", "case_agent", "run_episodes", "--episodes", "3",
                              "--seed", "0", "--split", "test", "--summary", str(summary)],
                             capture_output=True, text=True, timeout=180, env=env)
        assert run.returncode == 0, run.stdout + run.stderr
        result = json.loads(summary.read_text())
        # Resets (a service), goals, the reference (the policy's client), the step-0
        # handshake (a timer created and destroyed in callbacks), steps and results.
        assert result["n_episodes"] == 3 and result["n_success"] == 3, result
        assert result["total_steps"] > 3


@pytest.fixture
def lean_in_process():
    """A node on the lean executor in this process, in its own context."""
    import rclpy

    from craft_sim.ros.plumbing.lean_executor import CachedWaitSetExecutor

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = rclpy.create_node("lean_in_process", context=ctx)
    ex = CachedWaitSetExecutor(context=ctx)
    ex.add_node(n)
    yield n, ex
    ex.shutdown()
    n.destroy_node()
    rclpy.shutdown(context=ctx)


def spin_n(ex, n: int, timeout: float = 0.05) -> None:
    for _ in range(n):
        ex.spin_once(timeout_sec=timeout)


def matched(ex, pub):
    """The publisher, once its subscription has matched (else the first message is lost)."""
    deadline = time.monotonic() + 10
    while pub.get_subscription_count() < 1:
        assert time.monotonic() < deadline, f"no subscription matched {pub.topic_name}"
        ex.spin_once(timeout_sec=0.05)
    return pub


def test_in_process_exceptions_coroutines_futures_and_destroyed_entities(lean_in_process):
    from rclpy.task import Future

    n, ex = lean_in_process
    got: list[str] = []

    def boom(m: String) -> None:
        got.append(m.data)
        if m.data == "boom":
            raise ValueError("boom")

    n.create_subscription(String, "boom", boom, 10)
    pub = matched(ex, n.create_publisher(String, "boom", 10))
    pub.publish(String(data="boom"))
    with pytest.raises(ValueError, match="boom"):  # as SingleThreadedExecutor: raised
        spin_n(ex, 40)
    pub.publish(String(data="after"))  # ... and the executor carries on
    deadline = time.monotonic() + 5
    while "after" not in got and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)
    assert got == ["boom", "after"]

    # A coroutine callback suspended on a future resumes when it is done.
    fut: Future = Future()
    results: list[int] = []

    async def wait_for_it(_m: String) -> None:
        results.append(await fut)

    n.create_subscription(String, "co", wait_for_it, 10)
    co = matched(ex, n.create_publisher(String, "co", 10))
    co.publish(String(data="go"))
    spin_n(ex, 10)
    assert results == []
    fut.set_result(42)
    spin_n(ex, 3)
    assert results == [42]

    # spin_until_future_complete: done by a timer, or back after its timeout.
    done: Future = Future(executor=ex)
    n.create_timer(0.1, lambda: done.done() or done.set_result("t"))
    ex.spin_until_future_complete(done, timeout_sec=5.0)
    assert done.result() == "t"
    never: Future = Future()
    start = time.monotonic()
    ex.spin_until_future_complete(never, timeout_sec=0.3)
    assert not never.done() and 0.25 < time.monotonic() - start < 2.0

    # A subscription destroyed in its own callback is not called again.
    subs: list = []
    calls: list[int] = []

    def once(_m: String) -> None:
        calls.append(1)
        n.destroy_subscription(subs[0])

    subs.append(n.create_subscription(String, "once", once, 10))
    pub_once = matched(ex, n.create_publisher(String, "once", 10))
    for _ in range(3):
        pub_once.publish(String(data="x"))
    spin_n(ex, 20)
    assert calls == [1]
