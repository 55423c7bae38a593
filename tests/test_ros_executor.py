"""Each node's executor (craft_sim.ros.plumbing.spin): sim_node on rclpy's EventsExecutor by
default (spun with spin_once: its spin() answers no service), the others on the
SingleThreadedExecutor; CRAFT_ROS_EXECUTOR overrides it, and policy_node, whose callbacks
take the message info, refuses ``events`` (the EventsExecutor raises on them).

Real nodes started with `ros2 run`, episodes played through DDS by `run_episodes`.
"""

from __future__ import annotations

import os
import signal

from craft_sim.ros import sim_node
from craft_sim.ros.plumbing.spin import EXECUTOR_ENV

from ros_helpers import node, run_episodes, wait_for


def env_with(executor: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != EXECUTOR_ENV}
    if executor is not None:
        env[EXECUTOR_ENV] = executor
    return env


def test_sim_node_on_the_events_executor_plays_episodes_and_stops_cleanly(tmp_path):
    assert sim_node.EXECUTOR == "events"
    env = env_with(None)
    procs = {"ref": node("reference_server").start(tmp_path, env, log_name="ref"),
             "sim": node("sim_node").start(tmp_path, env, log_name="sim"),
             "policy": node("policy_node", mode="expert").start(tmp_path, env,
                                                                  log_name="policy")}
    codes = {}
    try:
        procs["sim"].wait_log("executor: events", 30)
        procs["policy"].wait_log("executor: single", 30)
        procs["ref"].wait_log("executor: single", 30)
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


def test_the_environment_picks_the_executor_and_policy_node_refuses_events(tmp_path):
    single = node("sim_node").start(tmp_path, env_with("single"), log_name="sim_single")
    try:
        single.wait_log("executor: single", 30)
    finally:
        assert single.stop() == 0
    refused = node("policy_node", mode="expert").start(tmp_path, env_with("events"),
                                                       log_name="policy_events")
    wait_for(lambda: not refused.alive(), 60, "policy_node to exit")
    assert refused.stop() == 2
    assert "refused: CRAFT_ROS_EXECUTOR=events" in refused.log(), refused.log()
    bad = node("sim_node").start(tmp_path, env_with("fast"), log_name="sim_bad")
    wait_for(lambda: not bad.alive(), 60, "sim_node to exit")
    assert bad.stop() == 2
    assert "must be one of ['single', 'multi', 'events', 'lean'], got 'fast'" in bad.log(), \
        bad.log()
