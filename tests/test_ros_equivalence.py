"""The ROS loop and the in-process evaluation play the same episodes the same way.

Two `ros2 run` processes per progress mode (sim_node and policy_node in its default
network mode, greedy, in their own namespace; one reference_server for all) play three
episodes driven by run_episodes with a fixed seed (the keys (494, 0), (494, 1), (494, 2)),
in each progress mode (oracle, reference, latent). The test process records what went over
the wire (the goals, the first observation and state of each episode, the references the
policy got, every action and waypoint, the results) and replays the same episodes
in-process, twice: a CraftEnv
with case_agent.network_policy.NetworkPolicy on a batch of one (one episode at a time, as the
node does), and case_agent.evaluate.run_episodes with the same policy class (the evaluation
harness, all three episodes in one batch). The action sequences and the success of every
episode must be identical, and the waypoint the node published at each step must be the
one the policy used there (its index, and R_I, R_T from the reference the node got), with
no get_waypoint call to the server. It also checks that the core's SimSession and
make_reference reproduce the simulator's seeded episodes and the served references.

The checkpoint is a fixed-seed random model whose policy layers are rescaled on a few
expert frames (each unit centred and of unit spread there), so that its greedy actions
depend on the input instead of being one action everywhere.
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from case_agent.checkpoint import load_model, save_checkpoint
from case_agent.evaluate import Episode, run_episodes
from case_agent.model import CaseModel, ModelConfig, to_input
from case_agent.network_policy import NetworkPolicy
from case_msgs.msg import (Action, EpisodeGoal, EpisodeResult, Observation, ReferenceTrajectory,
                           Waypoint, WorldState)
from craft_sim.world.env import CraftConfig, CraftEnv
from craft_sim.oneshot.expert import solve
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import SERVICES
from craft_sim.oneshot.session import EpisodeSettings, SimSession, make_reference
from craft_sim.world.world import World

from ros_helpers import (KEEP_ALL, NodeProcess, Probe, kill_with_children, node, probe_fixture,
                         ros2, stopped_cleanly)

MODES = ("latent", "reference", "oracle")
K = 4
SEED, EPISODES = 494, 3  # with this checkpoint: one success (index 0, 6 steps), two failures
RUN_SIZES = (1, 2)  # lists of 1, 2, 1 skills (run_episodes --sizes), limit 90 steps
REFERENCE_SEED = 1  # episode (s, i) gets the reference of key (1 + s, i)
SIM_PARAMS = {"min_tasks": 1, "max_tasks": 2}
TO_ROOT = tuple(f"{name}:=/{name}" for name in ("craft/get_reference", "craft/get_waypoint"))
# The probe keeps everything: a deep volatile history, compatible with every publisher.


def varied_random_model(seed: int = 0, gain: float = 10.0) -> CaseModel:
    torch.manual_seed(seed)
    model = CaseModel(ModelConfig(variant="case_ci_l", embed_dim=16, hidden=16)).eval()
    lists = [("ChopTree",), ("EatBread", "MakeBread"), ("BuildHouse", "ChopRock")]
    frames = np.concatenate([make_reference(t, 100 + i, 0).frames for i, t in enumerate(lists)])
    with torch.no_grad():
        x = to_input(torch.from_numpy(frames))
        goal = x[-1:].expand_as(x)
        plan = model.encode_pairs(x, goal) - model.encode_pairs(x.roll(3, 0), goal)
        h = torch.cat([model.f(x), plan], 1)
        layers = [m for m in model.policy if isinstance(m, torch.nn.Linear)]
        for i, layer in enumerate(layers):
            layer.weight.div_((h @ layer.weight.T).std(0)[:, None] + 1e-8)
            layer.bias.copy_(-(h @ layer.weight.T).mean(0))
            if i == len(layers) - 1:
                layer.weight.mul_(gain)
                layer.bias.mul_(gain)
            h = layer(h)
            if i < len(layers) - 1:
                h = torch.relu(h)
    return model


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("equivalence") / "varied.pt"
    save_checkpoint(path, varied_random_model(), train_config={"k": K})
    return path


probe = probe_fixture("equivalence_probe")


@pytest.fixture(scope="module")
def stacks(tmp_path_factory, checkpoint, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("equivalence_logs")
    procs: dict[str, NodeProcess] = {}
    with stopped_cleanly(procs):
        procs["ref"] = node("reference_server").start(logs, log_name="eq_reference_server")
        for mode in MODES:
            ns = f"/eq_{mode}"
            procs[f"sim_{mode}"] = node("sim_node", namespace=ns, remap=TO_ROOT,
                                        **SIM_PARAMS).start(logs, log_name=f"eq_sim_{mode}")
            # The network is the policy node's default mode.
            procs[f"policy_{mode}"] = node(
                "policy_node", namespace=ns, remap=TO_ROOT, checkpoint=checkpoint,
                progress_mode=mode, greedy=True, k=K, reference_seed=REFERENCE_SEED,
                torch_threads=1).start(logs, log_name=f"eq_policy_{mode}")
        for name in ("craft/get_reference", "craft/get_waypoint"):
            probe.client(SERVICES[name][0], name, 30)
        yield procs



def record_ros_run(probe: Probe, mode: str, tmp_path: Path) -> tuple[dict, dict[int, dict]]:
    """Run the episodes through ROS; (summary, {episode_id: what went over the wire})."""
    ns = f"/eq_{mode}"
    goals = probe.collect(EpisodeGoal, f"{ns}/craft/episode_goal", KEEP_ALL)
    results = probe.collect(EpisodeResult, f"{ns}/craft/episode_result", KEEP_ALL)
    refs = probe.collect(ReferenceTrajectory, f"{ns}/craft/reference_trajectory", KEEP_ALL)
    actions = probe.collect(Action, f"{ns}/craft/action", KEEP_ALL)
    waypoints = probe.collect(Waypoint, f"{ns}/craft/waypoint", KEEP_ALL)
    first_obs: list[Observation] = []
    first_state: list[dict] = []
    probe.node.create_subscription(
        Observation, f"{ns}/craft/observation",
        lambda m: first_obs.append(m) if m.step == 0 else None, KEEP_ALL)

    def on_state(msg: WorldState) -> None:
        state = convert.state_from_msg(msg)
        if state["step"] == 0:
            first_state.append(state)

    probe.node.create_subscription(WorldState, f"{ns}/craft/state", on_state, KEEP_ALL)

    def matched() -> bool:
        """Every probe subscription of this stack matched to its publisher: seen in the
        graph is not enough (a loaded CI machine once lost a 6-step episode's actions)."""
        subs = [s for s in probe.node.subscriptions if s.topic_name.startswith(f"{ns}/")]
        return len(subs) == 7 and all(s.get_publisher_count() >= 1 for s in subs)

    probe.spin_until(matched, 30, f"the probe's subscriptions in {ns} matched")
    probe.spin_for(0.5)  # and the publishers' side of the match
    summary_path = tmp_path / "summary.json"
    log = tmp_path / "run_episodes.log"
    with open(log, "w") as out:
        runner = subprocess.Popen(
            [ros2(), "run", "case_agent", "run_episodes", "--episodes", str(EPISODES),
             "--seed", str(SEED), "--sizes", *map(str, RUN_SIZES), "--split", "",
             "--summary", str(summary_path), "--timeout", "60",
             "--ros-args", "-r", f"__ns:={ns}"], stdout=out, stderr=subprocess.STDOUT)
    try:
        probe.spin_until(lambda: runner.poll() is not None, 120, "run_episodes to finish")
    finally:
        kill_with_children(runner)  # if still running
    assert runner.returncode == 0, log.read_text()
    summary = json.loads(summary_path.read_text())
    probe.spin_until(lambda: len(results) >= EPISODES, 10, "every episode_result")
    probe.spin_for(0.2)

    by_episode = {int(r.episode_id): convert.reference_from_msg(r) for r in refs}
    episodes = {}
    for goal in goals:
        eid, tasks, goal_image, n = convert.goal_from_msg(goal)
        seed, index = int(goal.seed), int(goal.index)
        obs = [m for m in first_obs if m.episode_id == eid]
        state = [s for s in first_state if s["episode_id"] == eid]
        assert len(obs) == 1 and len(state) == 1, (eid, len(obs), len(state))
        acts = sorted((int(a.step), int(a.action)) for a in actions if a.episode_id == eid)
        wps = sorted((w for w in waypoints if w.episode_id == eid), key=lambda w: w.t)
        (result,) = [convert.result_to_dict(r) for r in results if r.episode_id == eid]
        assert [t for t, _ in acts] == list(range(result["steps"])), (
            f"episode {eid}: the probe got actions for steps {[t for t, _ in acts]}, the "
            f"episode took {result['steps']}")
        episodes[eid] = {"tasks": tasks, "goal": goal_image, "expert_length": n,
                         "first_obs": convert.image_to_obs(obs[0].image),
                         "layout": state[0]["layout"], "tasks_state": state[0]["tasks"],
                         "reference": by_episode[eid], "seed": seed, "index": index,
                         "actions": [a for _, a in acts], "result": result,
                         "waypoints": wps}
    return summary, episodes


def rollout_agent(checkpoint: Path, mode: str, ep: dict
                  ) -> tuple[list[int], bool, int, list[int]]:
    """One episode in-process: CraftEnv from the sim's layout, the node's policy on a batch
    of one; the actions, success, steps and the waypoint index used at each step."""
    env = CraftEnv(CraftConfig())
    obs, _ = env.reset(options={"tasks": list(ep["tasks"]), "layout": ep["layout"]})
    np.testing.assert_array_equal(obs, ep["first_obs"])
    policy = NetworkPolicy.from_checkpoint(checkpoint, k=K, progress=mode, greedy=True)
    policy.prepare(ep["goal"][None], [ep["reference"].frames], np.array([ep["expert_length"]]))
    policy.start(obs[None])
    actions, indices, done, t = [], [], False, 0
    while not done:
        taken, used = policy.act(obs[None], t)
        a = int(taken[0])
        indices.append(int(used[0]))
        actions.append(a)
        obs, _, terminated, truncated, _ = env.step(a)
        done, t = terminated or truncated, t + 1
    return actions, bool(env.success), env.steps, indices


def rollout_evaluation(checkpoint: Path, mode: str, eps: list[dict]
                       ) -> tuple[list[list[int]], dict[str, np.ndarray]]:
    """The same episodes through case_agent.evaluate (one batch)."""
    episodes = [Episode(ep["tasks"], ep["layout"], ep["goal"],
                        np.asarray(solve(World.from_layout(ep["layout"]), ep["tasks"]).actions,
                                   dtype=np.int64),
                        ep["reference"].frames, ep["reference"].actions.astype(np.int64))
                for ep in eps]
    policy = NetworkPolicy(load_model(checkpoint), k=K, progress=mode, greedy=True)
    result = run_episodes(episodes, policy, batch=len(episodes))
    taken = [a.tolist() for a in result["actions"]]
    return taken, result


@pytest.mark.parametrize("mode", MODES)
def test_ros_and_in_process_give_the_same_episodes(mode, stacks, probe, checkpoint,
                                                   tmp_path, one_thread):
    summary, episodes = record_ros_run(probe, mode, tmp_path)
    assert summary["policy"]["mode"] == "network"
    assert summary["policy"]["progress_mode"] == mode and summary["policy"]["greedy"] is True
    assert summary["privileged"] is (mode == "oracle")
    assert [(e["seed"], e["index"]) for e in summary["episodes"]] == [
        (SEED, i) for i in range(EPISODES)]
    assert sorted(episodes) == [e["episode_id"] for e in summary["episodes"]]

    # The core reproduces the simulator's seeded episodes and the served references.
    session = SimSession(EpisodeSettings(min_tasks=1, max_tasks=2))
    for i, (eid, ep) in enumerate(sorted(episodes.items())):
        start = session.reset(seed=SEED, index=i, size=RUN_SIZES[i % len(RUN_SIZES)])
        assert start.tasks == ep["tasks"] == ep["tasks_state"]
        assert start.expert_length == ep["expert_length"]
        assert session.env.layout() == ep["layout"]
        np.testing.assert_array_equal(start.goal_image, ep["goal"])
        assert (ep["seed"], ep["index"]) == (SEED, i)  # the goal says the episode's key
        served = ep["reference"]
        assert (served.seed, served.index) == (REFERENCE_SEED + SEED, i)
        again = make_reference(ep["tasks"], REFERENCE_SEED + SEED, 0, index=i)
        np.testing.assert_array_equal(again.frames, served.frames)
        np.testing.assert_array_equal(again.actions, served.actions)

    eps = [ep for _, ep in sorted(episodes.items())]
    batch_actions, batch = rollout_evaluation(checkpoint, mode, eps)
    for i, ep in enumerate(eps):
        ros = ep["result"]
        actions, success, steps, indices = rollout_agent(checkpoint, mode, ep)
        where = f"{mode}, key ({SEED}, {i}), tasks {list(ep['tasks'])}"
        assert ep["actions"] == actions, f"{where}: ROS {ep['actions']} vs agent {actions}"
        # The waypoint published is the one used, from the reference the node holds.
        wps, ref = ep["waypoints"], ep["reference"]
        assert [w.t for w in wps] == list(range(steps)), where
        assert [int(w.index) for w in wps] == indices, (
            f"{where}: published {[int(w.index) for w in wps]} vs used {indices}")
        n = {"oracle": ep["expert_length"], "reference": ref.T, "latent": 0}[mode]
        for w in wps:
            assert (w.reference_id, w.n_estimate, w.k) == (ref.reference_id, n, K), where
            np.testing.assert_array_equal(convert.image_to_obs(w.waypoint),
                                          ref.frames[w.index])
            np.testing.assert_array_equal(convert.image_to_obs(w.reference_goal),
                                          ref.frames[-1])
        assert batch_actions[i] == actions, f"{where}: evaluation {batch_actions[i]}"
        assert (ros["success"], ros["steps"]) == (success, steps), where
        assert (bool(batch["success"][i]), int(batch["steps"][i])) == (success, steps), where
        assert summary["episodes"][i]["success"] == success, where
        assert ros["reason"] == ("success" if success else "step_limit"), where
    # The seeds cover both endings and more than one action (else pick other seeds).
    outcomes = [ep["result"]["success"] for ep in eps]
    assert True in outcomes and False in outcomes, outcomes
    # The policy asked the server for references only, never for a waypoint.
    server = probe.counters("/reference_server")
    probe.spin_until(lambda: server().get("references_created", 0) >= 1, 10,
                     "the reference server's counters")
    assert server().get("waypoints", -1) == 0, server()
    assert len({a for ep in eps for a in ep["actions"]}) >= 3
