"""The ROS nodes as separate processes started with `ros2 run`: a full run through
run_episodes, and each node refusing bad input with a logged reason while it keeps serving.

The nodes are started once for the module: the policy node first (it must work when started
before the simulator), then sim_node and reference_server; a second sim_node in the
namespace /probe, with no policy, is driven by hand. The last test stops them all and checks
that SIGINT and SIGTERM (forwarded by `ros2 run`) end them cleanly.
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from case_msgs.msg import (Action, Counters, EpisodeGoal, EpisodeResult, Observation,
                           WorldState)
from case_msgs.srv import GetReference, GetWaypoint, ResetEpisode
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import DEFAULT, LATCHED, qos_of
from craft_sim.ros.sim_node import REJECTIONS
from craft_sim.world.rules import RULES
from craft_sim.oneshot.waypoint import waypoint_index
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from ros_helpers import (NodeProcess, kill_with_children, node, probe_fixture,
                         refused_at_start_up, ros2, run_episodes, stopped_cleanly, wait_for)

# The expert teacher (the policy node's default is the network), retrying fast.
EXPERT = node("policy_node", mode="expert", service_timeout=1.0, retry_period=0.2)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    return tmp_path_factory.mktemp("ros_logs")


probe = probe_fixture("test_probe")


@pytest.fixture(scope="module")
def stack(logs, probe):
    procs: dict[str, NodeProcess] = {}
    with stopped_cleanly(procs):  # every node exits 0 at the end, also when stopped before
        procs["policy"] = EXPERT.start(logs)
        probe.spin_until(lambda: "policy_node" in probe.node.get_node_names(), 30,
                         "policy_node in the graph")
        procs["sim"] = node("sim_node").start(logs)
        procs["ref"] = node("reference_server").start(logs)
        procs["probe_sim"] = node("sim_node", namespace="/probe", max_steps=30,
                                  publish_human_view=True, republish_period=1.0).start(
            logs, log_name="probe_sim")
        for name, srv in [("craft/reset_episode", ResetEpisode),
                          ("craft/get_reference", GetReference),
                          ("craft/get_waypoint", GetWaypoint),
                          ("/probe/craft/reset_episode", ResetEpisode)]:
            probe.client(srv, name, 30)
        yield procs


@pytest.fixture(scope="module")
def results(probe, stack):
    return probe.collect(EpisodeResult, "craft/episode_result", DEFAULT)


def run(tmp_path, *args: str) -> tuple[int, str, dict]:
    return run_episodes(tmp_path / "summary.json", "--wait", "30", *args, timeout=120)


def play_one(probe, results, tasks=("EatBread",), seed=1) -> dict:
    """Reset the main simulator; the policy plays; the episode's result."""
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=list(tasks), seed=seed))
    assert res.accepted, res.message
    eid = res.episode_id
    msg = probe.spin_until(lambda: next((r for r in results if r.episode_id == eid), None),
                           30, f"the result of episode {eid}")
    return convert.result_to_dict(msg)


def test_run_episodes_all_succeed_with_the_expert_policy(tmp_path, stack, probe):
    t0 = time.monotonic()
    rc, out, summary = run(tmp_path, "--episodes", "3", "--split", "test", "--seed", "0")
    assert rc == 0, out
    assert summary["n_episodes"] == 3 and summary["n_success"] == 3, summary
    assert all(e["reason"] == "success" and e["steps"] > 0 for e in summary["episodes"])
    assert summary["policy"]["mode"] == "expert" and summary["privileged"] is True
    assert "episode 3/3" in out and "success 3/3 (100.0%)" in out
    print(f"3 episodes, {summary['total_steps']} steps, {summary['steps_per_s']} steps/s "
          f"through ROS; run_episodes took {time.monotonic() - t0:.1f} s")


def refused_and_still_serving(stack, probe, results, msg_type, topic: str, messages: list,
                              counter: str, logs: list[str]) -> None:
    """Publish bad messages to the policy node: each is counted under `counter` and named
    in its log, and the node then still plays an episode to success."""
    counters = probe.counters("/policy_node")
    before = counters().get(counter, 0)
    pub = probe.publisher(msg_type, topic, DEFAULT)
    try:
        for m in messages:
            pub.publish(m)
        probe.spin_until(lambda: counters().get(counter, 0) >= before + len(messages), 10,
                         f"{len(messages)} more {counter} counts")
    finally:
        probe.node.destroy_publisher(pub)
    for line in logs:
        stack["policy"].wait_log(line)
    assert play_one(probe, results)["success"]


def test_bad_observation_images_are_counted_and_the_policy_keeps_serving(stack, probe,
                                                                         results):
    bad_size = Observation(episode_id=0, step=0)
    bad_size.image = convert.numpy_to_image(np.zeros((10, 10, 3), np.uint8))
    bad_encoding = convert.observation_msg(0, 0, np.zeros((33, 30, 3), np.uint8))
    bad_encoding.image.encoding = "bgr8"
    refused_and_still_serving(stack, probe, results, Observation, "craft/observation",
                              [bad_size, bad_encoding], "bad_observation",
                              ["size must be 33x30 (height x width), got 10x10",
                               "encoding must be 'rgb8', got 'bgr8'"])


def test_bad_states_are_counted_and_the_policy_keeps_serving(stack, probe, results):
    """A bad WorldState on craft/state (the privileged state the expert mode plans from) is
    refused on arrival, named in the log, and never reaches the planner."""
    events = {name: 0 for name in RULES.events}
    good = convert.state_msg(999, 0, ["EatBread"], events, {"agent": [0, 0], "objects": []})
    bad_cell = convert.state_msg(999, 0, ["EatBread"], events, {"agent": [0, 0], "objects": []})
    bad_cell.agent_row = 40
    bad_task = convert.state_msg(999, 0, ["EatBread"], events, {"agent": [0, 0], "objects": []})
    bad_task.tasks = ["FlyToMoon"]
    bad_lengths = convert.state_msg(999, 0, ["EatBread"], events, {"agent": [0, 0],
                                                                  "objects": [["tree", 1, 1]]})
    bad_lengths.object_cols = []
    assert convert.state_from_msg(good)["episode_id"] == 999
    refused_and_still_serving(stack, probe, results, WorldState, "craft/state",
                              [bad_cell, bad_task, bad_lengths], "bad_state",
                              ["layout.agent", "unknown skill 'FlyToMoon'",
                               "must have equal lengths"])


def test_plain_publishers_with_default_qos_reach_the_nodes(stack, probe, results):
    """A publisher with rclpy's default QoS (RELIABLE, VOLATILE, depth 10: what `ros2 topic
    pub` offers) reaches the nodes' subscriptions, the latched goal's included: each message
    below is counted by the node it reached."""
    policy = probe.counters("/policy_node")
    sim_counters = probe.counters("/probe/sim_node")

    def sim() -> dict[str, int]:  # an action is rejected for one reason or another
        c = sim_counters()
        return {"rejected": sum(c.get(k, 0) for k in REJECTIONS)} if c else {}

    goal = convert.goal_msg(77, ["EatBread"], np.zeros((33, 30, 3), np.uint8), 3)
    goal.tasks = []  # refused as bad_goal: it shows that it arrived, and disturbs nothing
    bad_obs = convert.observation_msg(77, 0, np.zeros((33, 30, 3), np.uint8))
    bad_obs.image.encoding = "mono8"
    bad_state = convert.state_msg(77, 0, ["EatBread"], {e: 0 for e in RULES.events},
                                  {"agent": [0, 0], "objects": []})
    bad_state.agent_row = 50
    cases = [(policy, "bad_goal", EpisodeGoal, "craft/episode_goal", goal),
             (policy, "bad_observation", Observation, "craft/observation", bad_obs),
             (policy, "bad_state", WorldState, "craft/state", bad_state),
             (sim, "rejected", Action, "/probe/craft/action",
              Action(episode_id=0, step=0, action=9))]
    probe.spin_until(lambda: policy() and sim(), 10, "the counters")
    for counters, name, msg_type, topic, msg in cases:
        before = counters().get(name, 0)
        pub = probe.node.create_publisher(msg_type, topic, 10)  # the default QoS
        try:
            probe.spin_until(lambda pub=pub: pub.get_subscription_count() >= 1, 10,
                             f"a subscription of {topic} matching the default QoS")
            pub.publish(msg)
            probe.spin_until(lambda c=counters, n=name, b=before: c().get(n, 0) > b, 10,
                             f"one more {name} from a default-QoS publisher on {topic}")
        finally:
            probe.node.destroy_publisher(pub)
    assert play_one(probe, results)["success"]


def test_reset_with_an_unknown_task_is_refused(stack, probe, results):
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=["ChopTree", "FlyToMoon"], seed=-1))
    assert not res.accepted and "unknown skill 'FlyToMoon'" in res.message
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=[], seed=-1, split="dev"))
    assert not res.accepted and "split must be" in res.message
    # A size past the rules' step limits, or not that of the given list: refused too.
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(seed=3, index=2, size=17))
    assert not res.accepted and "size must be in 1..16" in res.message
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=["ChopTree"], seed=3, size=2))
    assert not res.accepted and "size 2 given with the 1 tasks" in res.message
    stack["sim"].wait_log("resets_refused: unknown skill 'FlyToMoon'")
    # A list longer than any the rules know (once 100,000 names blocked sim_node ~60 s).
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=["ChopTree"] * 100_000, seed=3), 10)
    assert not res.accepted and res.message == (
        "ResetEpisode.tasks has 100000 skills: at most 16 (the largest task list the rules "
        "have a step limit for)"), res.message
    stack["sim"].wait_log("resets_refused: ResetEpisode.tasks has 100000 skills: at most 16")
    # A huge name is quoted truncated, in the answer and in the counters' last warning
    # (once a 20 MB name went out in every counters message, twice a second).
    counters = probe.collect(Counters, "sim_node/counters", DEFAULT)
    res = probe.call(probe.client(ResetEpisode, "craft/reset_episode"),
                     ResetEpisode.Request(tasks=["F" * 2_000_000], seed=3), 20)
    assert not res.accepted and len(res.message) < 400, len(res.message)
    assert "unknown skill 'FFFF" in res.message and "(2000000 characters)" in res.message
    probe.spin_until(lambda: any("(2000000 characters)" in c.last_warning for c in counters),
                     10, "the counters with the refusal")
    assert max(len(c.last_warning) for c in counters) < 400
    assert play_one(probe, results, ("ChopTree", "EatBread"), 3)["success"]


def test_waypoint_for_an_unknown_reference_is_refused(stack, probe):
    wp = probe.client(GetWaypoint, "craft/get_waypoint")
    res = probe.call(wp, GetWaypoint.Request(reference_id=0, t=0, n_estimate=5, k=4))
    assert not res.ok and "unknown reference_id 0" in res.message
    stack["ref"].wait_log("unknown_reference: unknown reference_id 0")
    bad = probe.call(probe.client(GetReference, "craft/get_reference"),
                     GetReference.Request(tasks=["Fly"], seed=1))
    assert not bad.ok and "unknown skill 'Fly'" in bad.message
    # Still serving.
    ref = probe.call(probe.client(GetReference, "craft/get_reference"),
                     GetReference.Request(tasks=["EatBread", "ChopTree"], seed=7))
    assert ref.ok, ref.message
    r = convert.reference_from_msg(ref.reference)
    assert r.tasks == ("ChopTree", "EatBread") and r.seed == 7
    res = probe.call(wp, GetWaypoint.Request(reference_id=r.reference_id, t=3, n_estimate=10,
                                             k=4))
    assert res.ok and res.index == waypoint_index(3, 10, r.T, 4)
    assert (convert.image_to_obs(res.waypoint) == r.frames[res.index]).all()
    assert (convert.image_to_obs(res.reference_goal) == r.frames[-1]).all()
    res = probe.call(wp, GetWaypoint.Request(reference_id=r.reference_id, t=3, n_estimate=0,
                                             k=4))
    assert not res.ok and "n_estimate must be >= 1" in res.message
    again = probe.call(probe.client(GetReference, "craft/get_reference"),
                       GetReference.Request(tasks=["ChopTree", "EatBread"], seed=7))
    assert again.ok and again.reference.reference_id == r.reference_id  # cached


@pytest.fixture(scope="module")
def probe_episode(stack, probe):
    """Drive the /probe simulator by hand: (reset, act, observations, results, counters)."""
    obs = probe.collect(Observation, "/probe/craft/observation", DEFAULT)
    res = probe.collect(EpisodeResult, "/probe/craft/episode_result", DEFAULT)
    goals = probe.collect(EpisodeGoal, "/probe/craft/episode_goal", LATCHED)
    counters = probe.counters("/probe/sim_node")
    action = probe.publisher(Action, "/probe/craft/action", DEFAULT)
    reset_client = probe.client(ResetEpisode, "/probe/craft/reset_episode")

    def reset(tasks=("EatBread",), seed=5) -> int:
        r = probe.call(reset_client, ResetEpisode.Request(tasks=list(tasks), seed=seed))
        assert r.accepted, r.message
        probe.spin_until(lambda: any(o.episode_id == r.episode_id for o in obs), 10,
                         "the first observation")
        return r.episode_id

    def act(episode_id, step, a, expect_step=None) -> None:
        action.publish(Action(episode_id=episode_id, step=step, action=a))
        if expect_step is not None:
            probe.spin_until(lambda: any(o.episode_id == episode_id and o.step == expect_step
                                         for o in obs), 10, f"observation step {expect_step}")

    return reset, act, obs, res, goals, counters


def test_bad_actions_are_rejected_and_the_simulator_keeps_serving(stack, probe, probe_episode):
    reset, act, obs, _, _, counters = probe_episode
    eid = reset()
    act(eid, 0, 4, expect_step=1)  # pickup on an empty cell: nothing happens
    for args, kind in [((eid, 1, 9), "invalid_action"), ((eid + 7, 1, 4), "wrong_episode"),
                       ((eid, 0, 4), "stale_step"), ((eid, 5, 4), "future_step")]:
        before = counters().get(kind, 0)
        act(*args)
        probe.spin_until(lambda kind=kind, before=before: counters().get(kind, 0) > before, 10,
                         f"a {kind} count")
    log = stack["probe_sim"]
    log.wait_log("invalid_action: rejected action 9: action must be in 0..5, got 9")
    log.wait_log(f"wrong_episode: rejected action 4: action for episode {eid + 7}, but "
                 f"episode {eid} is running")
    log.wait_log(f"stale_step: rejected action 4: stale action for step 0 of episode {eid}")
    log.wait_log("future_step")
    act(eid, 1, 5, expect_step=2)  # still serving, at the right step
    assert [o.step for o in obs if o.episode_id == eid] == [0, 1, 2]


def test_reset_during_an_episode_ends_it_as_reset(stack, probe, probe_episode):
    reset, act, obs, res, goals, _ = probe_episode
    first = reset(seed=8)
    act(first, 0, 4, expect_step=1)
    second = reset(seed=9)
    assert second > first
    end = probe.spin_until(lambda: next((r for r in res if r.episode_id == first), None), 10,
                           "the result of the reset episode")
    assert (end.reason, end.success, end.steps) == ("reset", False, 1)
    probe.spin_until(lambda: goals and goals[-1].episode_id == second, 10, "the new goal")



def test_human_view_is_published_when_asked(stack, probe, probe_episode):
    views = probe.collect(Image, "/probe/craft/human_view", qos_of("craft/human_view"))
    plain = probe.collect(Image, "/probe/craft/observation_image", DEFAULT)
    probe.spin_for(0.3)  # let the new subscriptions match
    reset, *_ = probe_episode
    reset(seed=12)
    probe.spin_until(lambda: views and plain, 10, "human_view and observation_image")
    big = convert.image_to_numpy(views[-1])
    assert big.shape[0] > 100 and big.shape[1] > 100 and views[-1].encoding == "rgb8"
    assert convert.image_to_obs(plain[-1]).shape == (33, 30, 3)


def test_step_limit_parameter_and_a_bad_value_refused_at_run_time(stack, probe, probe_episode):
    reset, act, obs, res, _, _ = probe_episode
    set_params = probe.client(SetParameters, "/probe/sim_node/set_parameters")

    def set_param(name, value):
        msg = ParameterMsg(name=name, value=Parameter(name, value=value).get_parameter_value())
        return probe.call(set_params, SetParameters.Request(parameters=[msg])).results[0]

    bad = set_param("max_steps", -1)
    assert not bad.successful
    assert "parameter max_steps must be >= 0 (0 = the per-size limits of the rules), got -1" \
        in bad.reason
    stack["probe_sim"].wait_log("refused parameter change: parameter max_steps must be >= 0")
    assert not set_param("max_steps", 2.5).successful  # wrong type
    # A start-up-only parameter is read-only: refused, not accepted and ignored.
    seed = set_param("seed", 5)
    assert not seed.successful and "read-only" in seed.reason.lower(), seed.reason
    assert set_param("max_steps", 4).successful
    eid = reset(seed=10)
    for t in range(4):
        act(eid, t, 4 + t % 2, expect_step=t + 1)
    end = probe.spin_until(lambda: next((r for r in res if r.episode_id == eid), None), 10,
                           "the result")
    assert (end.reason, end.steps, end.success) == ("step_limit", 4, False)
    done = [o for o in obs if o.episode_id == eid and o.done]
    assert [o.step for o in done] == [4]
    assert set_param("max_steps", 30).successful


def set_probe_params(probe, *params: tuple[str, object]) -> list:
    """SetParameters on the /probe simulator; the results."""
    client = probe.client(SetParameters, "/probe/sim_node/set_parameters")
    msgs = [ParameterMsg(name=n, value=Parameter(n, value=v).get_parameter_value())
            for n, v in params]
    return probe.call(client, SetParameters.Request(parameters=msgs)).results


def start_runner(tmp_path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    """run_episodes on the /probe simulator (no policy there: the test acts)."""
    out, summary = tmp_path / "run.log", tmp_path / "summary.json"
    with open(out, "w") as f:
        runner = subprocess.Popen([ros2(), "run", "case_agent", "run_episodes",
                                   "--no-wait-for-agent", "--summary", str(summary), *args,
                                   "--ros-args", "-r", "__ns:=/probe"],
                                  stdout=f, stderr=subprocess.STDOUT)
    return runner, out, summary


def test_run_episodes_ignores_a_forged_result_and_takes_the_simulators(tmp_path, stack, probe,
                                                                        probe_episode):
    _, act, obs, res, goals, _ = probe_episode
    assert all(r.successful for r in set_probe_params(probe, ("max_steps", 3)))
    seen = len(goals)
    runner, out, summary = start_runner(tmp_path, "--episodes", "1", "--tasks", "EatBread",
                                        "--seed", "21")
    forger = probe.node.create_publisher(EpisodeResult, "/probe/craft/episode_result", DEFAULT)
    try:
        goal = probe.spin_until(lambda: goals[-1] if len(goals) > seen else None, 30,
                                "the runner's episode")
        eid = int(goal.episode_id)
        probe.spin_until(lambda: forger.get_subscription_count() >= 2, 10,
                         "the runner's episode_result subscription")
        forger.publish(convert.result_msg(eid, True, 1, ["EatBread"], "success"))
        probe.spin_until(lambda: "ignored an episode_result" in out.read_text(), 10,
                         "the runner to check the forged result")
        probe.spin_until(lambda: any(o.episode_id == eid for o in obs), 10, "observation 0")
        for t in range(3):
            act(eid, t, 4, expect_step=t + 1)  # pickup on nothing: the step limit ends it
        probe.spin_until(lambda: runner.poll() is not None, 30, "run_episodes to finish")
    finally:
        probe.node.destroy_publisher(forger)
        kill_with_children(runner)  # if still running
        set_probe_params(probe, ("max_steps", 30))
    text = out.read_text()
    assert runner.returncode == 0, text
    data = json.loads(summary.read_text())
    (ep,) = data["episodes"]
    assert (ep["success"], ep["reason"], ep["steps"]) == (False, "step_limit", 3), ep
    assert data["n_success"] == 0 and data["forged_results"] == 1, data
    assert (f"ignored an episode_result for episode {eid} (SUCCESS (success) in 1 steps, "
            "tasks ['EatBread']) that the simulator did not send") in text, text
    assert "failure (step_limit) in 3 steps" in text, text


def test_run_episodes_waits_about_as_long_as_the_step_limit_takes(tmp_path, stack, probe):
    """Nobody plays the /probe simulator: the runner gives up after base + per step x the
    step limit the reset answered (30 here), not after a fixed 300 s."""
    from case_agent.ros.run_episodes import episode_timeout, parse_args

    assert episode_timeout(parse_args([]), 90) == 10.0 + 0.25 * 90
    assert episode_timeout(parse_args([]), 550) == 10.0 + 0.25 * 550
    assert episode_timeout(parse_args(["--timeout", "7"]), 550) == 7.0
    # A key the messages cannot carry (int64 seed, uint32 index) is refused up front.
    for bad in (["--seed", str(2**63)], ["--episodes", str(2**32 + 1), "--seed", "0"]):
        with pytest.raises(SystemExit) as refused:
            parse_args(bad)
        assert refused.value.code == 2, bad
    t0 = time.monotonic()
    runner, out, summary = start_runner(tmp_path, "--episodes", "1", "--seed", "22",
                                        "--base-timeout", "0.5", "--step-timeout", "0.05")
    try:
        assert runner.wait(timeout=60) == 1, out.read_text()
    finally:
        kill_with_children(runner)  # if still running
    (ep,) = json.loads(summary.read_text())["episodes"]
    assert ep["reason"] == "no result within 2 s", ep  # 0.5 + 0.05 x 30
    assert time.monotonic() - t0 < 30


def test_a_policy_started_in_the_middle_of_an_episode_gets_the_step_and_plays_it(
        stack, probe, probe_episode, logs):
    """Per-step topics are not latched: the simulator publishes the waiting step again
    (the same messages) after republish_period (1 s on /probe) without an action, so a
    policy that starts after the step was published still plays the episode."""
    reset, act, obs, res, _, counters = probe_episode
    eid = reset(tasks=("ChopTree",), seed=7)
    act(eid, 0, 4, expect_step=1)  # the episode is under way: step 1 waits for an action
    copies = probe.spin_until(
        lambda: [o for o in obs if o.episode_id == eid and o.step == 1][1:] and
        [o for o in obs if o.episode_id == eid and o.step == 1], 10,
        "the waiting step published again")
    assert len({convert.stamp_of(o) for o in copies}) == 1  # the same message
    probe.spin_until(lambda: counters().get("republished_steps", 0) >= 1, 10, "the count")
    late = node("policy_node", namespace="/probe", mode="expert",
                remap=["craft/get_reference:=/craft/get_reference"]).start(
        logs, log_name="late_policy")
    try:
        end = probe.spin_until(lambda: next((r for r in res if r.episode_id == eid), None),
                               60, f"the result of episode {eid}")
        assert (end.reason, end.success) == ("success", True), end
    finally:
        assert late.stop() == 0, late.log()


def test_bad_startup_parameters_are_refused_with_a_clear_message(stack):
    runs = {
        "max_steps": (["craft_sim", "sim_node", "-p", "max_steps:=-1"],
                      "parameter max_steps must be >= 0"),
        "type": (["craft_sim", "sim_node", "-p", "test_fraction:=1"],
                 "parameter test_fraction"),
        "checkpoint": (["case_agent", "policy_node", "-p", "mode:=network",
                        "-p", "checkpoint:=/nonexistent/model.pt"],
                       "network mode needs a checkpoint, and /nonexistent/model.pt does not "
                       "exist"),
    }
    for k, (cmd, message) in runs.items():
        out = refused_at_start_up(*cmd)
        assert message in out and "refused" in out, (k, out)



def test_network_mode_runs_episodes_with_a_checkpoint(tmp_path, logs, stack):
    # A randomly initialised model: the point is the plumbing (load the checkpoint, begin
    # the NetworkPolicy on each episode, act), not success. Its own simulator in /net;
    # the reference server of the root namespace.
    import torch
    from case_agent.checkpoint import save_checkpoint
    from case_agent.model import CaseModel, ModelConfig

    torch.manual_seed(0)
    ckpt = tmp_path / "random.pt"
    save_checkpoint(ckpt, CaseModel(ModelConfig()))
    ns = ("-r", "__ns:=/net", "-r", "craft/get_reference:=/craft/get_reference",
          "-r", "craft/get_waypoint:=/craft/get_waypoint")
    procs = [NodeProcess(logs, "net_sim", "craft_sim", "sim_node", "--ros-args", *ns,
                         "-p", "max_steps:=12"),
             # No mode: the network is the policy node's default.
             NodeProcess(logs, "net_policy", "case_agent", "policy_node", "--ros-args", *ns,
                         "-p", f"checkpoint:={ckpt}", "-p", "progress_mode:=oracle")]
    try:
        rc, out, summary = run(tmp_path, "--episodes", "2", "--seed", "0",
                               "--ros-args", "-r", "__ns:=/net")
        assert rc == 0, out
        assert [e["reason"] for e in summary["episodes"]] in (
            ["step_limit", "step_limit"], ["success", "step_limit"], ["step_limit", "success"],
            ["success", "success"])
        assert all(e["steps"] <= 12 for e in summary["episodes"])
        assert summary["policy"]["mode"] == "network" and summary["privileged"] is True
    finally:
        codes = [p.stop() for p in procs]
    assert codes == [0, 0], [p.log() for p in procs]


def test_run_goes_on_when_the_reference_server_is_killed_and_restarted(tmp_path, logs, stack,
                                                                      probe):
    counters = probe.counters("/policy_node")
    out = tmp_path / "run.log"
    summary = tmp_path / "summary.json"
    with open(out, "w") as f:
        runner = subprocess.Popen([ros2(), "run", "case_agent", "run_episodes", "--episodes",
                                   "25", "--seed", "100", "--summary", str(summary)],
                                  stdout=f, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "episode 2/25" in out.read_text(), 60, "two episodes")
        stack["ref"].kill_node()
        time.sleep(1.5)  # the policy waits, retries and logs
        assert runner.poll() is None, "the run ended before the server came back"
        stack["ref"] = node("reference_server").start(logs, log_name="reference_server_2")
        assert runner.wait(timeout=120) == 0, out.read_text()
    finally:
        kill_with_children(runner)  # if still running
    data = json.loads(summary.read_text())
    assert data["n_success"] == 25, data
    probe.spin_for(0.6)  # the counters are published twice a second
    c = counters()
    assert c["reference_failures"] >= 1, c
    stack["policy"].wait_log("retrying every 0.2 s")
    stack["ref"].wait_log("reference ")


def test_a_burst_of_service_calls_is_answered_in_full(stack, probe):
    """60 requests sent at once to each service (more than rclpy's default queue of 10 at
    either end), from a client with the system's service QoS: every one gets its answer."""
    from case_msgs.srv import GetEpisodeResult
    from craft_sim.ros.plumbing.interface import SERVICE_QOS

    burst = 60
    for srv, name, request in (
            (GetEpisodeResult, "craft/get_episode_result",
             GetEpisodeResult.Request(episode_id=10**6)),
            (GetWaypoint, "craft/get_waypoint",
             GetWaypoint.Request(reference_id=10**6, t=0, n_estimate=1, k=1))):
        client = probe.client(srv, name, qos_profile=SERVICE_QOS)
        futures = [client.call_async(request) for _ in range(burst)]
        probe.spin_until(lambda: all(f.done() for f in futures), 20,
                         f"{burst} answers from {name} "
                         f"({sum(f.done() for f in futures)} so far)")
        assert all(f.result() is not None for f in futures)


def test_nodes_stop_cleanly_on_sigint_and_sigterm(stack):
    # ros2 run forwards the signal to the node; the node shuts down and exits 0.
    codes = {name: p.stop(signal.SIGTERM if name == "ref" else signal.SIGINT)
             for name, p in stack.items()}
    assert codes == {name: 0 for name in stack}, codes
    for name, p in stack.items():
        assert "Traceback" not in p.log(), (name, p.log())


