"""A ROS evaluation with seed S is the batch evaluation with seed S.

``run_episodes --pairs 2 --seed S --episodes 7`` over two simulator + policy pairs
(craft_sim.ros.system.pairs: the product's nodes, the shipped checkpoint, greedy) plays
the episodes of ``make_episodes(EvalConfig(seed=S, episodes=7))``: each episode's key
(S, i), its list, its map, its goal and its reference, as the nodes sent them. And each
ends as in ``scripts/evaluate.py`` with the same checkpoint, seed and episode count,
greedy: its success and its steps (the seven episodes have the sizes 2..8, one each, so
the script's per-size table is per episode; a failure ends at its step limit).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from case_agent.evaluate import EvalConfig, make_episodes
from case_msgs.msg import EpisodeGoal, ReferenceTrajectory, WorldState
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing import interface as ifc
from craft_sim.ros import system
from craft_sim.world.rules import RULES

from ros_helpers import (KEEP_ALL, NodeProcess, Probe, kill_with_children, probe_fixture,
                        run_episodes, stopped_cleanly, wait_pairs_ready)

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "case_agent" / "checkpoints" / "default.pt"
# The second evaluation seed (with EvalConfig's, 10000, st21 seed 1's greedy policy solved
# all 7, so the test could not see a failure): with default.pt (st12 seed 0, session 28),
# greedy: 6 successes, 1 failure (size 8).
SEED, EPISODES = 20_000, 7
NAMESPACES = [system.pair_namespace(i) for i in range(2)]


probe = probe_fixture("evaluation_probe")


@pytest.fixture(scope="module")
def pairs(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("evaluation_logs")
    procs = system.start(system.pairs(2, policy_node={"greedy": True}), logs)
    with stopped_cleanly(procs):
        wait_pairs_ready(probe, len(NAMESPACES))
        yield procs


def wire(probe: Probe) -> dict[str, dict]:
    """What the nodes send, by (namespace, episode id): goals, references, step-0 states."""
    got: dict[str, dict] = {"goal": {}, "reference": {}, "state": {}}
    for ns in NAMESPACES:
        probe.node.create_subscription(
            EpisodeGoal, f"{ns}/{ifc.EPISODE_GOAL}",
            lambda m, ns=ns: got["goal"].__setitem__((ns, int(m.episode_id)), m), KEEP_ALL)
        probe.node.create_subscription(
            ReferenceTrajectory, f"{ns}/{ifc.REFERENCE_TRAJECTORY}",
            lambda m, ns=ns: got["reference"].__setitem__((ns, int(m.episode_id)), m),
            KEEP_ALL)

        def on_state(msg: WorldState, ns: str = ns) -> None:
            state = convert.state_from_msg(msg)
            if state["step"] == 0:
                got["state"][(ns, state["episode_id"])] = state

        probe.node.create_subscription(WorldState, f"{ns}/{ifc.STATE}", on_state, KEEP_ALL)
    probe.spin_for(1.0)  # let the publishers match the probe
    return got


def run(probe: Probe, command: list[str], what: str) -> str:
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, cwd=ROOT)
    try:
        probe.spin_until(lambda: proc.poll() is not None, 300, what)
    finally:
        kill_with_children(proc)  # if still running
    out = proc.stdout.read()
    assert proc.returncode == 0, out
    return out


def test_a_ros_evaluation_plays_the_batch_evaluations_episodes_and_ends_them_alike(
        pairs, probe, tmp_path):
    sent = wire(probe)
    ros_path, batch_path = tmp_path / "ros.json", tmp_path / "batch.json"
    rc, out, _ = run_episodes(ros_path, "--pairs", "2", "--seed", str(SEED), "--episodes",
                              str(EPISODES), probe=probe, timeout=300)
    assert rc == 0, out
    probe.spin_for(0.5)  # the last messages on their way to the probe
    run(probe, [sys.executable, "scripts/evaluate.py", "--checkpoint", str(CHECKPOINT),
                "--seed", str(SEED), "--episodes", str(EPISODES), "--greedy", "--threads",
                "1", "--out", str(batch_path)], "scripts/evaluate.py")
    ros, batch = json.loads(ros_path.read_text()), json.loads(batch_path.read_text())
    # The same policy: the checkpoint's recorded k and progress mode on both sides.
    policy = ros["policy"]
    assert (policy["mode"], policy["greedy"]) == ("network", True), policy
    assert (policy["k"], policy["progress_mode"]) == (batch["k"],
                                                      batch["config"]["progress"]), policy
    assert ros["privileged"] is batch["privileged"] is False

    episodes = make_episodes(EvalConfig(seed=SEED, episodes=EPISODES))
    assert [len(e.tasks) for e in episodes] == list(range(2, 9))  # one episode per size
    assert {e["namespace"] for e in ros["episodes"]} == set(NAMESPACES)  # both pairs played
    for i, (played, e) in enumerate(zip(ros["episodes"], episodes)):
        where = f"episode {i} (tasks {list(e.tasks)}, on {played['namespace']})"
        key = (played["namespace"], played["episode_id"])
        # The episode: its key, list, map, goal and reference as the nodes sent them.
        assert (played["seed"], played["index"]) == (SEED, i), where
        assert tuple(played["tasks"]) == e.tasks, where
        goal = sent["goal"][key]
        assert (goal.seed, goal.index, goal.expert_length) == (SEED, i, e.expert_length), where
        np.testing.assert_array_equal(convert.image_to_obs(goal.goal_image), e.goal)
        assert sent["state"][key]["layout"] == e.layout, where
        ref = convert.reference_from_msg(sent["reference"][key])
        assert (ref.seed, ref.index, ref.tasks) == (SEED, i, e.tasks), where
        np.testing.assert_array_equal(ref.frames, e.reference)
        # Its end: that of the batch evaluation's episode of this size.
        row = batch["per_size"][str(len(e.tasks))]
        assert row["episodes"] == 1, row
        success = row["success"] == 1.0
        steps = row["mean_success_length"] if success else RULES.step_limit(len(e.tasks))
        assert (played["success"], played["steps"]) == (success, steps), (where, row, played)
        assert played["reason"] == ("success" if success else "step_limit"), where
    assert ros["success_rate"] == batch["success"]
    # The seed covers both endings (else pick another).
    assert 0 < ros["n_success"] < EPISODES, ros["n_success"]
