"""Evaluation at scale through ROS: two simulator + policy pairs (craft_sim.ros.system.pairs,
under /pair0 and /pair1) driven by one run_episodes give every episode exactly the result,
and the actions, of one pair playing them all; and nothing of one pair reaches the other.

The policies are the product's default: the network with the shipped checkpoint, sampled
actions (the sampler restarts from a seed of each episode's key), reference of the
episode's key.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import pytest
from case_msgs.msg import Action
from craft_sim.ros.plumbing import interface as ifc
from craft_sim.ros import system
from craft_sim.ros.sim_node import REJECTIONS

from ros_helpers import (KEEP_ALL, NodeProcess, Probe, probe_fixture,
                        run_episodes, stopped_cleanly, wait_pairs_ready)

EPISODES, SEED = 5, 40
SIM = {"min_tasks": 1, "max_tasks": 2}  # limit 90 steps
SIZES = ("--sizes", "1", "2", "--split", "")  # short lists of any split: limit 90 steps
NAMESPACES = [system.pair_namespace(i) for i in range(2)]


probe = probe_fixture("pairs_probe")


@pytest.fixture(scope="module")
def pairs(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("pairs_logs")
    procs = system.start(system.pairs(2, sim_node=SIM, policy_node={"torch_threads": 1}),
                         logs)
    with stopped_cleanly(procs):
        wait_pairs_ready(probe, len(NAMESPACES))
        yield procs


@pytest.fixture(scope="module")
def actions(probe, pairs) -> dict[tuple[str, int], list[tuple[int, int]]]:
    """(namespace, episode id) -> [(step, action)] as published by that pair's policy."""
    got: dict[tuple[str, int], list[tuple[int, int]]] = defaultdict(list)
    for ns in NAMESPACES:
        probe.node.create_subscription(
            Action, f"{ns}/{ifc.ACTION}",
            lambda m, ns=ns: got[(ns, int(m.episode_id))].append((int(m.step),
                                                                  int(m.action))),
            KEEP_ALL)
    probe.spin_for(1.0)  # let the publishers match the probe
    return got


def run(probe: Probe, tmp_path: Path, name: str, *where: str) -> dict:
    rc, out, summary = run_episodes(tmp_path / f"{name}.json", "--episodes", str(EPISODES),
                                    "--seed", str(SEED), *SIZES, *where, probe=probe)
    assert rc == 0, out
    probe.spin_for(0.5)  # the last actions on their way to the probe
    return summary


def played(ep: dict, ns: str, actions: dict) -> list[int]:
    steps = sorted(actions[(ns, ep["episode_id"])])
    assert [t for t, _ in steps] == list(range(ep["steps"])), (ns, ep)
    return [a for _, a in steps]


def test_two_pairs_give_the_results_of_one_pair_and_stay_apart(pairs, probe, actions,
                                                                tmp_path):
    one = run(probe, tmp_path, "one", "--namespaces", NAMESPACES[0])
    two = run(probe, tmp_path, "two", "--pairs", "2")
    assert two["namespaces"] == NAMESPACES and two["n_episodes"] == EPISODES
    # Episode i is the one of key (SEED, i) (batch evaluation's episode i of seed SEED).
    assert [(e["seed"], e["index"]) for e in two["episodes"]] == [
        (SEED, i) for i in range(EPISODES)]
    assert [len(e["tasks"]) for e in two["episodes"]] == [1, 2, 1, 2, 1]
    # Both pairs played: episodes with other ids than on one pair (each simulator counts its
    # own), the same episodes.
    assert {e["namespace"] for e in two["episodes"]} == set(NAMESPACES)
    for a, b in zip(one["episodes"], two["episodes"]):
        where = f"episode {a['index']} (seed {a['seed']}, tasks {a['tasks']})"
        same = ("seed", "index", "tasks", "success", "steps", "reason")
        assert {k: a[k] for k in same} == {k: b[k] for k in same}, (where, a, b)
        assert played(a, NAMESPACES[0], actions) == played(b, b["namespace"], actions), where
    # Sampled actions, so the test says something about the sampler: more than one action.
    assert len({x for key in actions for _, x in actions[key]}) >= 3

    # Apart: every node on one pair's topics is that pair's (or the probe), and no
    # simulator refused an action or policy ignored a message of another episode.
    for ns in NAMESPACES:
        for topic in (ifc.OBSERVATION, ifc.ACTION, ifc.EPISODE_GOAL, ifc.AGENT_READY):
            name = f"{ns}/{topic}"
            infos = (probe.node.get_publishers_info_by_topic(name)
                     + probe.node.get_subscriptions_info_by_topic(name))
            others = {(i.node_namespace, i.node_name) for i in infos
                      if i.node_namespace != ns and i.node_name != "pairs_probe"}
            assert not others, (name, others)
        sim = probe.counters(f"{ns}/sim_node")
        policy = probe.counters(f"{ns}/policy_node")
        probe.spin_until(lambda: sim() and policy(), 10, f"the counters of {ns}")
        assert {k: sim()[k] for k in (*REJECTIONS, "ready_timeouts")} == dict.fromkeys(
            (*REJECTIONS, "ready_timeouts"), 0), (ns, sim())
        assert (policy()["other_episode"], policy()["ignored_goals"]) == (0, 0), policy()
