"""A reference the server keeps refusing is asked for a few times, then the episode is given
up: the policy node (expert mode, `ros2 run`) once asked get_reference again forever, with
a warning each time.

The test process serves get_reference itself (a real ROS service that answers ok=False,
counting the requests) and publishes the simulator's side of one episode (its goal and its
first observation, built by the core's SimSession and craft_sim.ros.plumbing.convert).
"""

from __future__ import annotations

from case_msgs.srv import GetReference
from case_msgs.msg import EpisodeGoal, Observation
from craft_sim.oneshot.session import EpisodeSettings, SimSession
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import DEFAULT, LATCHED, SERVICE_QOS
from case_agent.ros.policy_node import REFERENCE_REFUSALS

from ros_helpers import node, probe_fixture, stopped_cleanly

NS = "/refused"
RETRY = 0.1  # s: the retries come after RETRY * 2, 4, ... s

probe = probe_fixture("reference_refused_probe")


def test_a_refused_reference_is_asked_for_a_few_times_then_the_episode_given_up(tmp_path,
                                                                               probe):
    requests: list[GetReference.Request] = []

    def refuse(request: GetReference.Request,
               response: GetReference.Response) -> GetReference.Response:
        requests.append(request)
        response.ok, response.message = False, "no reference for this list here"
        return response

    probe.node.create_service(GetReference, f"{NS}/craft/get_reference", refuse,
                              qos_profile=SERVICE_QOS)
    counters = probe.counters(f"{NS}/policy_node")
    procs = {}
    with stopped_cleanly(procs):
        procs["policy"] = node("policy_node", namespace=NS, mode="expert", service_timeout=1.0,
                               retry_period=RETRY).start(tmp_path, log_name="policy")
        goal = probe.publisher(EpisodeGoal, f"{NS}/craft/episode_goal", LATCHED)
        obs = probe.publisher(Observation, f"{NS}/craft/observation", DEFAULT)
        start = SimSession(EpisodeSettings(), first_seed=0).reset(("ChopTree", "EatBread"), 3)
        stamp = probe.node.get_clock().now().to_msg()
        goal.publish(convert.goal_msg(start.episode_id, start.tasks, start.goal_image,
                                      start.expert_length, stamp))
        obs.publish(convert.observation_msg(start.episode_id, 0, start.obs, False, stamp))
        given_up = (f"episode {start.episode_id}: no usable reference after "
                    f"{REFERENCE_REFUSALS} tries: this episode is not played")
        # The probe spins while it waits: it serves the refusals.
        probe.spin_until(lambda: given_up in procs["policy"].log(), 20, repr(given_up))
        probe.spin_until(lambda: counters().get("reference_refused") == REFERENCE_REFUSALS,
                         10, f"reference_refused {REFERENCE_REFUSALS}")
        # Long enough for many more tries at the last back-off (RETRY * 2**3 s), had it kept
        # asking.
        probe.spin_for(4 * RETRY * 2 ** REFERENCE_REFUSALS)
        assert len(requests) == REFERENCE_REFUSALS, len(requests)
        assert all(tuple(r.tasks) == start.tasks for r in requests)
        assert counters().get("reference_refused") == REFERENCE_REFUSALS, counters()
        assert procs["policy"].alive()
