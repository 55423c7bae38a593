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

from ros_helpers import node, ros2, stopped_cleanly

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
            if proc.poll() is None:
                proc.kill()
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
    # Refused before the first episode, or (when discovery showed the second simulator only
    # after the first reset) given up at once: no episode is played to a result.
    episodes = json.loads(summary.read_text())["episodes"]
    assert all(not e["ok"] and "steps" not in e for e in episodes), episodes[:3]
