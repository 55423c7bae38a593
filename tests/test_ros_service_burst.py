"""A burst of service calls from another process is answered in full.

sim_node (on its EventsExecutor) and reference_server (on the SingleThreadedExecutor) run
as `ros2 run` processes; the probe in the test process sends BURST asynchronous requests at
once to one service of each, from a client with the system's service QoS
(`interface.SERVICE_QOS`, as every node's client has), and counts the answers. With KEEP_LAST
100 at both ends, 118 of a burst of 300 were answered: the rest were overwritten in a
queue, silently.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from case_msgs.srv import GetEpisodeResult, GetWaypoint
from craft_sim.ros.plumbing import interface as ifc

from ros_helpers import NodeProcess, node, probe_fixture, stopped_cleanly

NS = "/burst"
BURST = 300

probe = probe_fixture("service_burst_probe")


@pytest.fixture(scope="module")
def servers(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("service_burst_logs")
    procs: dict[str, NodeProcess] = {}
    with stopped_cleanly(procs):
        procs["sim"] = node("sim_node", namespace=NS).start(logs, log_name="burst_sim")
        procs["ref"] = node("reference_server", namespace=NS).start(logs,
                                                                   log_name="burst_ref")
        yield procs


@pytest.mark.parametrize("srv, name, request_", [
    (GetEpisodeResult, ifc.GET_EPISODE_RESULT, GetEpisodeResult.Request(episode_id=10**6)),
    (GetWaypoint, ifc.GET_WAYPOINT,
     GetWaypoint.Request(reference_id=10**6, t=0, n_estimate=1, k=1))],
    ids=["sim_node", "reference_server"])
def test_a_burst_of_300_calls_from_another_process_is_answered_in_full(servers, probe, srv,
                                                                       name, request_):
    client = probe.node.create_client(srv, f"{NS}/{name}", qos_profile=ifc.SERVICE_QOS)
    try:
        probe.spin_until(client.service_is_ready, 30, f"service {NS}/{name}")
        t0 = time.monotonic()
        futures = [client.call_async(request_) for _ in range(BURST)]
        try:
            probe.spin_until(lambda: all(f.done() for f in futures), 15, "every answer")
        except AssertionError:
            pass  # counted below, so that the failure says how many came
        answered = sum(f.done() and f.result() is not None for f in futures)
        print(f"{name}: {answered}/{BURST} answered in {time.monotonic() - t0:.2f} s")
        assert answered == BURST, f"{answered} of {BURST} calls to {name} answered in 15 s"
    finally:
        probe.node.destroy_client(client)
