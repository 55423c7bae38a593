"""run_episodes notices a pair that has died (its simulator or policy left the ROS graph)
within GONE_AFTER s instead of at the per-episode timeout, gives the rest of the episodes
to the pairs left (or records them as not played), and refuses to start on a namespace
where two simulators publish observations. Real nodes, real DDS."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from case_agent.ros.run_episodes import GONE_AFTER

from ros_helpers import assert_no_episode_played, kill_with_children, node, ros2, stopped_cleanly

# Long lists (step limit 280): an episode nobody plays would wait 80 s for its result; more
# episodes than are played before the kill (the expert plays one in well under a second).
N = 200
EPISODES = ("--episodes", str(N), "--seed", "0", "--sizes", "8", "--split", "")


def runner(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    out, summary = tmp_path / "run.log", tmp_path / "summary.json"
    with open(out, "w") as f:
        proc = subprocess.Popen([ros2(), "run", "case_agent", "run_episodes", "--summary",
                                 str(summary), "--wait", "30", *args],
                                stdout=f, stderr=subprocess.STDOUT)
    return proc, out, summary


def test_a_pair_whose_simulator_dies_is_given_up_at_once(tmp_path: Path) -> None:
    ns = "/liveness_a"
    procs = {}
    with stopped_cleanly(procs):
        procs["ref"] = node("reference_server", namespace=ns).start(tmp_path, log_name="ref")
        procs["policy"] = node("policy_node", namespace=ns, mode="expert").start(
            tmp_path, log_name="policy")
        sim = node("sim_node", namespace=ns).start(tmp_path, log_name="sim")
        proc, out, summary = runner(tmp_path, *EPISODES, "--namespaces", ns)
        try:
            deadline = time.monotonic() + 60
            while f"episode 1/{N}" not in out.read_text():  # the first one is played
                assert proc.poll() is None and time.monotonic() < deadline, out.read_text()
                time.sleep(0.1)
            sim.kill_node()  # a crash: no goodbye
            killed = time.monotonic()
            assert proc.wait(timeout=40) == 1, out.read_text()
            took = time.monotonic() - killed
        finally:
            kill_with_children(proc)  # if still running
    # The killed participant leaves the graph when its lease (5 s, config/fastdds_localhost.xml)
    # runs out; then GONE_AFTER: well under the 80 s episode timeout.
    assert took < 5 + GONE_AFTER + 10, (took, out.read_text())
    episodes = json.loads(summary.read_text())["episodes"]
    assert len(episodes) == N and episodes[0]["ok"], episodes[:3]
    reasons = [e["reason"] for e in episodes if not e["ok"]]
    assert sum(r.startswith("simulator gone") for r in reasons) == 1, reasons[:3]
    assert all(r.startswith(("simulator gone", "not played")) for r in reasons), reasons[:3]
    assert reasons[-1].startswith("not played: no simulator and policy pair left")
    assert f"the simulator in {ns} has left the graph" in out.read_text()


def test_two_simulators_in_one_namespace_are_refused_before_the_first_episode(
        tmp_path: Path) -> None:
    ns = "/liveness_b"
    procs = {}
    with stopped_cleanly(procs):
        procs["sim"] = node("sim_node", namespace=ns).start(tmp_path, log_name="sim")
        procs["sim2"] = node("sim_node", name="sim_node_2", namespace=ns).start(
            tmp_path, log_name="sim2")
        procs["policy"] = node("policy_node", namespace=ns, mode="expert").start(
            tmp_path, log_name="policy")
        procs["sim2"].wait_log("ready", 30)
        procs["sim"].wait_log("ready", 30)
        proc, out, summary = runner(tmp_path, *EPISODES, "--namespaces", ns)
        assert proc.wait(timeout=60) == 1, out.read_text()
    text = out.read_text()
    assert f"2 nodes publish {ns}/craft/observation: a second simulator" in text, text
    assert_no_episode_played(json.loads(summary.read_text()),
                             f"2 nodes publish {ns}/craft/observation")


def test_two_policies_in_one_namespace_are_refused(tmp_path: Path) -> None:
    """A second publisher of a pair's actions (another policy, a forger) would act in its
    episodes: refused before the first one."""
    ns = "/liveness_c"
    procs = {}
    with stopped_cleanly(procs):
        procs["ref"] = node("reference_server", namespace=ns).start(tmp_path, log_name="ref")
        procs["sim"] = node("sim_node", namespace=ns).start(tmp_path, log_name="sim")
        for name in ("policy_node", "policy_node_2"):
            procs[name] = node("policy_node", name=name, namespace=ns, mode="expert").start(
                tmp_path, log_name=name)
        proc, out, summary = runner(tmp_path, *EPISODES, "--namespaces", ns)
        assert proc.wait(timeout=60) == 1, out.read_text()
    text = out.read_text()
    assert f"2 nodes publish {ns}/craft/action: a second policy" in text, text
    assert_no_episode_played(json.loads(summary.read_text()),
                             f"2 nodes publish {ns}/craft/action")


def test_a_result_the_simulator_does_not_confirm_is_not_taken(tmp_path: Path) -> None:
    """The probe plays a simulator that answers the reset and publishes a result, but never
    answers get_episode_result (a flooded or stuck server): the runner asks again, then
    records the episode as not verified (exit 1) instead of taking the message unchecked."""
    from case_msgs.msg import EpisodeResult, Observation
    from case_msgs.srv import GetEpisodeResult, ResetEpisode
    from craft_sim.ros.plumbing import convert
    from craft_sim.ros.plumbing.interface import LATCHED, RESULTS, SERVICE_QOS

    from ros_helpers import Probe

    ns = "/liveness_d"
    probe = Probe("liveness_fake_sim")
    try:
        resets = []

        def on_reset(request, response):
            resets.append(request)
            response.accepted, response.message = True, "ok"
            response.episode_id, response.step_limit = 7, 30
            return response

        # Registered (so the runner finds it) but never spun once the result is out.
        probe.node.create_service(GetEpisodeResult, f"{ns}/craft/get_episode_result",
                                  lambda req, res: res, qos_profile=SERVICE_QOS)
        probe.node.create_service(ResetEpisode, f"{ns}/craft/reset_episode", on_reset,
                                  qos_profile=SERVICE_QOS)
        probe.node.create_publisher(Observation, f"{ns}/craft/observation", LATCHED)
        results = probe.node.create_publisher(EpisodeResult, f"{ns}/craft/episode_result",
                                              RESULTS)
        proc, out, summary = runner(tmp_path, "--episodes", "1", "--seed", "0",
                                    "--no-wait-for-agent", "--namespaces", ns)
        try:
            probe.spin_until(lambda: resets, 60, "the runner's reset")
            probe.spin_for(0.5)
            results.publish(convert.result_msg(7, True, 1, ["EatBread"], "success",
                                               probe.node.get_clock().now().to_msg()))
            # Not spun from here on: get_episode_result is never answered.
            assert proc.wait(timeout=60) == 1, out.read_text()
        finally:
            kill_with_children(proc)  # if still running
    finally:
        probe.close()
    (ep,) = json.loads(summary.read_text())["episodes"]
    assert not ep["ok"] and not ep["success"], ep
    assert ep["reason"].startswith("result not verified"), ep
    assert "its result is not taken" in out.read_text()
