"""run_episodes against other processes in its namespace: a second server of
reset_episode or get_episode_result (rclpy takes the first of two answers) is refused, at
the start and during the run; a flood of forged results at new episode ids neither grows
the runner nor loses a real result; a result message that never came is taken from the
simulator's record; a policy parameter changed mid-run is in the summary. Real nodes, real
DDS; the adversary is a probe node in the test process."""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from case_msgs.msg import EpisodeResult, Observation
from case_msgs.srv import GetEpisodeResult, ResetEpisode
from craft_sim.ros.plumbing import convert
from craft_sim.ros.plumbing.interface import LATCHED, RESULTS, SERVICE_QOS
from rcl_interfaces.srv import SetParameters
from rclpy._rclpy_pybind11 import RCLError
from rclpy.parameter import Parameter

from ros_helpers import (Probe, assert_no_episode_played, kill_with_children, node,
                         probe_fixture, ros2, run_episodes, stopped_cleanly)

NS = "/runeps_adv"
probe = probe_fixture("runeps_adv_probe")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, probe: Probe) -> Iterator[None]:
    """sim_node, reference_server and an expert policy_node under NS."""
    logs = tmp_path_factory.mktemp("logs")
    procs: dict[str, Any] = {}
    with stopped_cleanly(procs):
        procs["ref"] = node("reference_server", namespace=NS).start(logs, log_name="ref")
        procs["sim"] = node("sim_node", namespace=NS).start(logs, log_name="sim")
        procs["policy"] = node("policy_node", namespace=NS, mode="expert").start(
            logs, log_name="policy")
        probe.client(ResetEpisode, f"{NS}/craft/reset_episode", 30)
        probe.spin_until(lambda: probe.node.count_publishers(f"{NS}/craft/action") >= 1, 60,
                         "the policy")
        yield


def start(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path, Path]:
    """run_episodes on NS in the background: the process, its log and its summary."""
    log, summary = tmp_path / "run.log", tmp_path / "summary.json"
    with open(log, "w") as f:
        proc = subprocess.Popen([ros2(), "run", "case_agent", "run_episodes", "--summary",
                                 str(summary), "--wait", "30", "--namespaces", NS, *args],
                                stdout=f, stderr=subprocess.STDOUT)
    return proc, log, summary


def invented_record(request: Any, response: Any) -> Any:
    """A second get_episode_result server: every episode a success in 1 step."""
    response.found, response.message = True, "invented"
    response.result = convert.result_msg(int(request.episode_id), True, 1, ["EatBread"],
                                         "success")
    return response


def refusing_reset(request: Any, response: Any) -> Any:
    """A second reset_episode server: every reset refused."""
    response.accepted, response.message = False, "refused by an impostor"
    return response


@pytest.mark.parametrize("srv_type, name, handler", [
    (GetEpisodeResult, "craft/get_episode_result", invented_record),
    (ResetEpisode, "craft/reset_episode", refusing_reset),
], ids=["get_episode_result", "reset_episode"])
def test_a_second_server_is_refused_before_the_first_episode(
        tmp_path: Path, stack: None, probe: Probe, srv_type: type, name: str,
        handler: Any) -> None:
    service = probe.node.create_service(srv_type, f"{NS}/{name}", handler,
                                        qos_profile=SERVICE_QOS)
    try:
        rc, text, data = run_episodes(tmp_path / "summary.json", "--wait", "30",
                                      "--namespaces", NS, "--episodes", "3", "--seed", "0",
                                      probe=probe, timeout=60)
    finally:
        probe.node.destroy_service(service)
    assert rc == 1, text
    assert f"2 servers of {NS}/{name}: a second server in {NS}" in text, text
    assert_no_episode_played(data, f"2 servers of {NS}/{name}")


def test_a_second_record_server_during_the_run_ends_the_pair(
        tmp_path: Path, stack: None, probe: Probe) -> None:
    n = 300  # more than are played before the impostor is seen (about 0.1 s each)
    proc, log, summary = start(tmp_path, "--episodes", str(n), "--seed", "0", "--sizes", "2")
    service = None
    try:
        probe.spin_until(lambda: f"episode 1/{n}" in log.read_text(), 60, "the first episode")
        service = probe.node.create_service(GetEpisodeResult,
                                            f"{NS}/craft/get_episode_result",
                                            invented_record, qos_profile=SERVICE_QOS)
        probe.spin_until(lambda: proc.poll() is not None, 60, "run_episodes to end")
    finally:
        if service is not None:
            probe.node.destroy_service(service)
        kill_with_children(proc)  # if still running
    text = log.read_text()
    assert proc.returncode == 1, text
    assert f"2 servers of {NS}/craft/get_episode_result" in text, text
    episodes = json.loads(summary.read_text())["episodes"]
    reasons = [e["reason"] for e in episodes if not e["ok"]]
    assert reasons[0] == f"2 servers of {NS}/craft/get_episode_result", reasons[:2]
    assert all(r.startswith("not played") for r in reasons[1:]), reasons[:3]
    # No invented result was taken: none of the played episodes is a 1-step success.
    assert not any(e.get("steps") == 1 for e in episodes), episodes


def rss_mb(launcher: subprocess.Popen) -> float | None:
    """The resident memory of `ros2 run`'s child (run_episodes itself), MB."""
    try:
        children = Path(f"/proc/{launcher.pid}/task/{launcher.pid}/children").read_text()
        (pid,) = children.split()
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        pass
    return None


def test_a_flood_of_forged_results_neither_grows_the_runner_nor_loses_a_result(
        tmp_path: Path, stack: None, probe: Probe) -> None:
    n = 30
    flood = probe.node.create_publisher(EpisodeResult, f"{NS}/craft/episode_result", RESULTS)
    # 200 KB each: a list of 8 long names (dropped for its id), or of 200 (a list longer
    # than any simulator's: dropped for that).
    big = [convert.result_msg(0, True, 1, ["ChopTree" + "x" * 24992] * 8, "success"),
           convert.result_msg(0, True, 1, ["ChopTree" + "x" * 992] * 200, "success")]
    proc, log, summary = start(tmp_path, "--episodes", str(n), "--seed", "0", "--sizes", "2")
    sent, rss = 0, []
    try:
        probe.spin_until(lambda: "episode 1/" in log.read_text(), 60, "the first episode")
        while proc.poll() is None:  # ever new ids, far from the real ones
            for _ in range(20):
                sent += 1
                msg = big[sent % 2]
                msg.episode_id = 1_000_000 + sent
                try:
                    flood.publish(msg)
                except RCLError:  # the writer's queue full for its blocking time: on
                    pass
            probe.spin_for(0.01)
            if sent % 200 == 0 and (mb := rss_mb(proc)) is not None:
                rss.append(mb)
            assert sent < 200_000, log.read_text()
    finally:
        probe.node.destroy_publisher(flood)
        kill_with_children(proc)  # if still running
    # Kept, every message would be 200 KB more (the old runner grew by hundreds of MB).
    assert len(rss) >= 3 and max(rss) - rss[0] < 60, (rss, sent)
    text = log.read_text()
    assert proc.returncode == 0, text
    data = json.loads(summary.read_text())
    assert all(e["ok"] and e["steps"] > 1 for e in data["episodes"]), data["episodes"]
    assert data["forged_results"] == 0 and data["stray_results"] > 0, data


def test_a_result_message_that_never_came_is_taken_from_the_record(tmp_path: Path,
                                                                    probe: Probe) -> None:
    """The probe plays a simulator whose result message is lost (never published): its
    record has the result after a moment; the runner asks it before any timeout."""
    ns = "/runeps_lost"
    resets: list[float] = []

    def on_reset(request: Any, response: Any) -> Any:
        resets.append(time.monotonic())
        response.accepted, response.message = True, "ok"
        response.episode_id, response.step_limit = 9, 30
        return response

    def on_record(request: Any, response: Any) -> Any:
        # Still running for the first second, then finished in 12 steps.
        if int(request.episode_id) == 9 and resets and time.monotonic() - resets[0] > 1.0:
            response.found, response.message = True, "episode 9: success"
            response.result = convert.result_msg(9, True, 12, ["EatBread"], "success")
        else:
            response.found, response.message = False, "episode 9 is running"
        return response

    made = [probe.node.create_service(GetEpisodeResult, f"{ns}/craft/get_episode_result",
                                      on_record, qos_profile=SERVICE_QOS),
            probe.node.create_service(ResetEpisode, f"{ns}/craft/reset_episode", on_reset,
                                      qos_profile=SERVICE_QOS)]
    pubs = [probe.node.create_publisher(Observation, f"{ns}/craft/observation", LATCHED),
            probe.node.create_publisher(EpisodeResult, f"{ns}/craft/episode_result",
                                        RESULTS)]
    try:
        rc, text, data = run_episodes(tmp_path / "summary.json", "--wait", "30",
                                      "--namespaces", ns, "--episodes", "1", "--seed", "0",
                                      "--no-wait-for-agent", "--timeout", "8", probe=probe,
                                      timeout=60)
    finally:
        for service in made:
            probe.node.destroy_service(service)
        for pub in pubs:
            probe.node.destroy_publisher(pub)
    assert rc == 0, text
    (ep,) = data["episodes"]
    assert (ep["ok"], ep["success"], ep["steps"], ep["reason"]) == (True, True, 12,
                                                                    "success"), ep
    assert data["forged_results"] == 0, data


def test_a_policy_parameter_changed_during_the_run_is_in_the_summary(
        tmp_path: Path, stack: None, probe: Probe) -> None:
    n = 60
    proc, log, summary = start(tmp_path, "--episodes", str(n), "--seed", "0", "--sizes", "2")
    client = probe.client(SetParameters, f"{NS}/policy_node/set_parameters")

    def set_seed(value: int) -> None:
        request = SetParameters.Request(
            parameters=[Parameter("reference_seed", value=value).to_parameter_msg()])
        assert all(r.successful for r in probe.call(client, request).results)

    try:
        probe.spin_until(lambda: "episode 1/" in log.read_text(), 60, "the first episode")
        set_seed(7)
        assert f"episode {n}/{n}" not in log.read_text(), "the run ended before the change"
        probe.spin_until(lambda: proc.poll() is not None, 60, "run_episodes to end")
    finally:
        set_seed(0)  # the module's policy, as it was
        kill_with_children(proc)  # if still running
    text = log.read_text()
    assert proc.returncode == 0, text
    assert (f"warning: the policy's parameters in {NS} changed during the run "
            "(reference_seed 0 -> 7") in text, text
    data = json.loads(summary.read_text())
    assert data["policy"]["reference_seed"] == 0, data["policy"]
    (changed,) = data["policy_changed"]
    assert changed["namespace"] == NS, changed
    assert (changed["before"]["reference_seed"], changed["after"]["reference_seed"]) == (0, 7)
    assert changed["changes"] == [{"name": "reference_seed", "value": 7}], changed
