"""Whose actions sim_node takes, with the real policy: a forger's AgentReady pins nobody, and
an action the simulator refused (lost) is sent again when the step is republished.

sim_node, policy_node (expert mode) and, where a test starts it, reference_server run as
`ros2 run` processes in /ap. The forger is a second rclpy context in the test process (its
own DDS participant, as another process would be), spun in a thread of its own so that it
answers as fast as a process would.

- A forger answering every goal with a well-formed AgentReady (the goal's id and stamp)
  used to be pinned as the episode's agent: the policy's actions were refused
  (`foreign_action`) and every episode stalled (the policy counted each republished step 0
  as already answered). Now the episodes play to success and nothing is refused.
- A forger's accepted action for step 0 pins it (the rule: the first accepted action);
  the policy's action for the next step is refused. The republished step clears the pin
  and the policy sends the same action again: the episode plays to success. Before, the
  policy counted the copy as stale and the episode stalled for good.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
from case_msgs.msg import Action, AgentReady, EpisodeGoal, EpisodeResult, Observation
from case_msgs.srv import GetReference, ResetEpisode
from craft_sim.ros.plumbing import interface as ifc

from ros_helpers import KEEP_ALL, NodeProcess, Probe, node, probe_fixture, stopped_cleanly

NS = "/ap"
# Above a reference_server's start (about 1.5 s here) with room to spare (the lost-action
# test starts one while the forger holds the pin), and short enough for a test.
REPUBLISH = 4.0
FORGER = "forger"  # the frame_id of the forger's actions (the policy's: craft_world)

probe = probe_fixture("agent_pin_probe")


class Forger:
    """Another participant: it answers every goal with an AgentReady and, once asked
    (`take_next`), the next episode's step 0 with an action, and then every republished
    step of that episode until told to stop (`repin` None); spun in its own thread."""

    def __init__(self) -> None:
        self.probe = Probe("agent_pin_forger")
        self.ready = self.probe.publisher(AgentReady, f"{NS}/{ifc.AGENT_READY}", ifc.LATCHED)
        self.action = self.probe.publisher(Action, f"{NS}/{ifc.ACTION}", ifc.DEFAULT)
        self.readies: list[int] = []  # the episodes it sent a ready for
        self.acted: list[tuple[int, int]] = []  # (episode, step) it answered
        self.take_next = False  # answer the next episode's step 0
        self.repin: int | None = None  # the episode whose republished steps it answers
        self._seen: set[tuple[int, int, int, int]] = set()
        self.probe.node.create_subscription(EpisodeGoal, f"{NS}/{ifc.EPISODE_GOAL}",
                                            self._on_goal, ifc.LATCHED)
        self.probe.node.create_subscription(Observation, f"{NS}/{ifc.OBSERVATION}",
                                            self._on_obs, KEEP_ALL)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.probe.executor.spin_once(timeout_sec=0.02)

    def _on_goal(self, goal: EpisodeGoal) -> None:
        self.ready.publish(AgentReady(episode_id=goal.episode_id,
                                      goal_stamp=goal.header.stamp))
        self.readies.append(int(goal.episode_id))

    def _on_obs(self, obs: Observation) -> None:
        key = (int(obs.episode_id), int(obs.step))
        stamped = (*key, obs.header.stamp.sec, obs.header.stamp.nanosec)
        copy = stamped in self._seen
        self._seen.add(stamped)
        first = self.take_next and key[1] == 0 and not copy
        if first:
            self.take_next, self.repin = False, key[0]
        # A republished copy clears sim_node's pin: answering it pins the forger again.
        if first or (copy and key[0] == self.repin and not obs.done):
            msg = Action(episode_id=key[0], step=key[1], action=4)
            msg.header.frame_id = FORGER
            msg.header.stamp = self.probe.node.get_clock().now().to_msg()
            self.action.publish(msg)
            self.acted.append(key)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.probe.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory, probe) -> Iterator[dict]:
    logs = tmp_path_factory.mktemp("agent_pin_logs")
    procs: dict[str, NodeProcess] = {
        "sim": node("sim_node", namespace=NS, republish_period=REPUBLISH).start(
            logs, log_name="ap_sim_node"),
        "policy": node("policy_node", namespace=NS, mode="expert", service_timeout=1.0,
                       retry_period=0.2).start(logs, log_name="ap_policy_node")}
    with stopped_cleanly(procs):
        reset = probe.client(ResetEpisode, f"{NS}/{ifc.RESET_EPISODE}", 30)
        # The policy's publishers, before the forger's: so these counts are the policy's.
        for topic in (ifc.ACTION, ifc.AGENT_READY):
            probe.spin_until(lambda t=topic: probe.node.count_publishers(f"{NS}/{t}") >= 1,
                             60, f"the policy's {topic} publisher")
        box = {"procs": procs, "logs": logs, "reset": reset,
               "goals": probe.collect(EpisodeGoal, f"{NS}/{ifc.EPISODE_GOAL}", KEEP_ALL),
               "obs": probe.collect(Observation, f"{NS}/{ifc.OBSERVATION}", KEEP_ALL),
               "actions": probe.collect(Action, f"{NS}/{ifc.ACTION}", KEEP_ALL),
               "results": probe.collect(EpisodeResult, f"{NS}/{ifc.EPISODE_RESULT}",
                                        ifc.RESULTS),
               "sim_counters": probe.counters(f"{NS}/sim_node"),
               "policy_counters": probe.counters(f"{NS}/policy_node")}
        forger = Forger()
        box["forger"] = forger
        try:
            probe.spin_for(0.5)  # sim_node and the policy match the forger's topics
            yield box
        finally:
            forger.close()
    for p in procs.values():
        assert "Traceback" not in p.log(), p.log()


def reference_server(probe: Probe, stack: dict) -> None:
    """Start the reference server (once) and wait for its service."""
    if "ref" not in stack["procs"]:
        stack["procs"]["ref"] = node("reference_server", namespace=NS).start(
            stack["logs"], log_name="ap_reference_server")
    probe.client(GetReference, f"{NS}/{ifc.GET_REFERENCE}", 30)


def reset(probe: Probe, stack: dict, seed: int) -> int:
    r = probe.call(stack["reset"], ResetEpisode.Request(tasks=["ChopTree", "EatBread"],
                                                        seed=seed))
    assert r.accepted, r.message
    return int(r.episode_id)


def result_of(probe: Probe, stack: dict, eid: int, timeout: float = 15.0) -> EpisodeResult:
    return probe.spin_until(lambda: next((r for r in stack["results"] if r.episode_id == eid),
                                         None), timeout, f"the result of episode {eid}")


def count(stack: dict, node_name: str, name: str) -> int:
    return stack[f"{node_name}_counters"]().get(name, 0)


def test_lost_action_is_sent_again_when_the_step_is_republished(probe, stack):
    """No reference server yet, so the policy cannot answer step 0: the forger does, and
    its accepted action pins it. Then the reference server starts; the policy answers the
    latest step, and that action is refused (foreign_action). The republished step
    (REPUBLISH s later) clears the pin, and the policy sends the same Action message again:
    taken, and the real policy plays the episode to success."""
    if "ref" in stack["procs"]:  # the policy must not get the next reference yet
        assert stack["procs"].pop("ref").stop() == 0
    forger = stack["forger"]
    foreign = count(stack, "sim", "foreign_action")
    resent = count(stack, "policy", "resent_actions")
    forger.take_next = True
    eid = reset(probe, stack, seed=31)
    probe.spin_until(lambda: any(o.episode_id == eid and o.step == 1 for o in stack["obs"]),
                     10, "step 1, after the forger's action")
    assert forger.acted[-1] == (eid, 0)
    reference_server(probe, stack)
    probe.spin_until(lambda: count(stack, "sim", "foreign_action") > foreign, 15,
                     "the policy's action refused (the forger holds the pin)")
    forger.repin = None
    result = result_of(probe, stack, eid, timeout=REPUBLISH + 15)
    assert result.success and result.reason == "success", result
    probe.spin_until(lambda: count(stack, "policy", "resent_actions") > resent, 5,
                     "the resent_actions count")
    by_step: dict[int, list[Action]] = {}
    for a in stack["actions"]:
        if a.episode_id == eid and a.header.frame_id != FORGER:
            by_step.setdefault(int(a.step), []).append(a)
    twice = [s for s, acts in by_step.items() if len(acts) >= 2]
    assert twice, "no action of the policy was sent again"
    for s in twice:  # the same message: not a new draw
        assert len({(a.action, a.header.stamp.sec, a.header.stamp.nanosec)
                    for a in by_step[s]}) == 1, s
    stack["procs"]["sim"].wait_log(f"episode {eid} from another participant than the "
                                   "episode's agent (pinned by its first accepted action)")


def test_a_forged_agent_ready_for_every_goal_stalls_no_episode(probe, stack):
    """The forger answers every goal with an AgentReady before the policy can (it needs
    the reference first). That ready pinned the forger as the episode's agent: the
    policy's step-0 action was refused, every republished step 0 counted as already
    answered, and each episode stalled. Now a ready pins nobody: the policy's first action
    is taken and each episode is played to its end by the policy."""
    reference_server(probe, stack)
    forger = stack["forger"]
    foreign = count(stack, "sim", "foreign_action")
    readies, acted = len(forger.readies), len(forger.acted)
    for seed in (41, 42, 43):
        eid = reset(probe, stack, seed=seed)
        result = result_of(probe, stack, eid)
        assert result.success and result.reason == "success", result
        assert eid in forger.readies, "the forger sent no ready for this episode"
    assert len(forger.readies) >= readies + 3
    assert len(forger.acted) == acted, "the forger played"
    probe.spin_for(0.6)  # the counters are published twice a second
    assert count(stack, "sim", "foreign_action") == foreign, stack["sim_counters"]()
