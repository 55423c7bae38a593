"""Each node's executor (craft_sim.ros.plumbing.spin): sim_node on rclpy's EventsExecutor by
default (spun with spin_once: its spin() answers no service), policy_node and
reference_server on the lean executor (plumbing/lean_executor.py); CRAFT_ROS_EXECUTOR
overrides it for every node, and every node plays on every kind: policy_node's and
sim_node's callbacks take the message info, wrapped by spin.takes_info for the
EventsExecutor (which passes it as one tuple).

Real nodes started with `ros2 run`, episodes played through DDS by `run_episodes`."""

from __future__ import annotations

import os
import signal

import pytest

from craft_sim.ros import sim_node
from craft_sim.ros.plumbing.spin import EXECUTOR_ENV

from ros_helpers import node, run_episodes, wait_for


def env_with(executor: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != EXECUTOR_ENV}
    if executor is not None:
        env[EXECUTOR_ENV] = executor
    return env


@pytest.mark.parametrize("executor", [None, "events"])
def test_the_nodes_on_their_executors_play_episodes_and_stop_cleanly(tmp_path, executor):
    """None: each node's default; "events": every node on the EventsExecutor, the policy's
    message-info callbacks (its defences) through takes_info."""
    assert sim_node.EXECUTOR == "events"
    env = env_with(executor)
    procs = {"ref": node("reference_server").start(tmp_path, env, log_name="ref"),
             "sim": node("sim_node").start(tmp_path, env, log_name="sim"),
             "policy": node("policy_node", mode="expert").start(tmp_path, env,
                                                                  log_name="policy")}
    codes = {}
    try:
        procs["sim"].wait_log("executor: events", 30)
        procs["policy"].wait_log(f"executor: {executor or 'lean'}", 30)
        procs["ref"].wait_log(f"executor: {executor or 'lean'}", 30)
        rc, out, result = run_episodes(tmp_path / "summary.json", "--episodes", "3", "--seed",
                                       "0", "--split", "test", timeout=180, env=env)
        assert rc == 0, out
        # The expert solves every episode: resets (a service), goals, the step-0 handshake
        # (a timer created and destroyed in callbacks), steps and results all went through.
        assert result["n_episodes"] == 3 and result["n_success"] == 3, result
        assert result["total_steps"] > 3
    finally:
        # SIGTERM to the EventsExecutor's node: it stops as on SIGINT, with status 0.
        codes["sim"] = procs["sim"].stop(signal.SIGTERM)
        codes.update({k: p.stop() for k, p in procs.items() if k != "sim"})
    assert codes == {"sim": 0, "ref": 0, "policy": 0}, codes
    assert "Traceback" not in procs["policy"].log() + procs["sim"].log()


def test_the_environment_picks_the_executor_and_an_unknown_one_is_refused(tmp_path):
    single = node("sim_node").start(tmp_path, env_with("single"), log_name="sim_single")
    try:
        single.wait_log("executor: single", 30)
    finally:
        assert single.stop() == 0
    bad = node("sim_node").start(tmp_path, env_with("fast"), log_name="sim_bad")
    wait_for(lambda: not bad.alive(), 60, "sim_node to exit")
    assert bad.stop() == 2
    assert "must be one of ['single', 'multi', 'events', 'lean'], got 'fast'" in bad.log(), \
        bad.log()
