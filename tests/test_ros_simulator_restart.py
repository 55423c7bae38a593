"""A simulator killed in the middle of an episode and started again (a new process: a new
DDS participant, its episode ids from 1 again, new stamps) is followed by the policy node
that kept running, and its first episode's observation 0 is not held for the policy's
agent_ready (the reference of the new process's goal is fetched in advance). Real nodes
started with `ros2 run`: reference_server, policy_node (expert), sim_node twice.
"""

from __future__ import annotations

from case_msgs.msg import EpisodeResult
from case_msgs.srv import ResetEpisode
from craft_sim.ros.plumbing import interface as ifc

from ros_helpers import KEEP_ALL, node, probe_fixture, stopped_cleanly

NS = "/restart"

probe = probe_fixture("simulator_restart_probe")


def test_a_restarted_simulator_is_followed_with_its_reference_ready(tmp_path, probe):
    results = probe.collect(EpisodeResult, f"{NS}/{ifc.EPISODE_RESULT}", KEEP_ALL)
    policy = probe.counters(f"{NS}/policy_node")
    procs = {}
    with stopped_cleanly(procs):
        procs["ref"] = node("reference_server", namespace=NS).start(tmp_path, log_name="ref")
        procs["policy"] = node("policy_node", namespace=NS, mode="expert").start(
            tmp_path, log_name="policy")
        first = node("sim_node", namespace=NS).start(tmp_path, log_name="sim_1")
        reset = probe.client(ResetEpisode, f"{NS}/{ifc.RESET_EPISODE}", 30)
        probe.spin_until(lambda: probe.node.count_publishers(f"{NS}/{ifc.AGENT_READY}"), 30,
                         "the policy node")
        res = probe.call(reset, ResetEpisode.Request(tasks=["ChopTree"], seed=1))
        probe.spin_until(lambda: [r for r in results if r.episode_id == res.episode_id], 30,
                         "the first simulator's first result")
        res = probe.call(reset, ResetEpisode.Request(tasks=["BuildHouse", "EatBread"] * 3,
                                                     seed=2))
        first.kill_node()  # in the middle of its second episode: a crash
        procs["sim"] = node("sim_node", namespace=NS).start(tmp_path, log_name="sim_2")
        sim = probe.counters(f"{NS}/sim_node")
        # The dead one's service stays in the graph until its lease runs out: a call now
        # could reach no one. The new one is up once its counters come.
        probe.spin_until(sim, 30, "the restarted simulator")
        probe.spin_for(0.5)
        res = probe.call(reset, ResetEpisode.Request(tasks=["EatBread"], seed=3))
        assert res.accepted and res.episode_id == 1, res  # ids from 1 again
        end = probe.spin_until(lambda: next((r for r in results if r.episode_id == 1
                                             and list(r.tasks) == ["EatBread"]), None), 30,
                               "the restarted simulator's first result")
        assert (end.reason, end.success) == ("success", True), end
        probe.spin_for(0.6)  # the counters are published twice a second
        assert sim().get("ready_timeouts", -1) == 0, sim()
        assert policy().get("participant_switches", 0) == 1, policy()
