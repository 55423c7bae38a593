"""A burst of service calls from another process is answered in full.

sim_node (on its EventsExecutor) and reference_server (on the SingleThreadedExecutor) run
as `ros2 run` processes; the probe in the test process sends BURST asynchronous requests at
once to one service of each, from a client with the system's service QoS
(`interface.SERVICE_QOS`, as every node's client has), and counts the answers. With KEEP_LAST
100 at both ends, 118 of a burst of 300 were answered: the rest were overwritten in a
queue, silently.

Before the burst, one call is answered (retried if need be). A new client is ready
(`service_is_ready`) once *it* has matched the server's endpoints; the server may not yet
have matched the client's response reader, and rmw_fastrtps then waits the response writer's
max_blocking_time (100 ms by default) and drops the response with the warning "failed to
send response (timeout)" (ros2/ros2#1253, ros2/rmw_fastrtps#842). That discovery race cost
this test one of 300 answers once in CI. The system's callers meet it with deadlines and
retries (plumbing/calls.py), run_episodes with half a second of discovery before its first
reset; the burst here is about the queues. The last test measures what that wait costs a
server when the client's reader can never match (docs/ros.md, "What the nodes do not defend
against").
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from case_msgs.srv import GetEpisodeResult, GetWaypoint
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from craft_sim.ros.plumbing import interface as ifc

from ros_helpers import NodeProcess, node, probe_fixture, stopped_cleanly

NS = "/burst"
BURST = 300
WARM_UP_TRIES, WARM_UP_WAIT = 10, 2.0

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
    client = probe.client(srv, f"{NS}/{name}", 30, qos_profile=ifc.SERVICE_QOS)
    try:
        dropped = answered_once(probe, client, request_)
        print(f"{name}: warm-up answered after {dropped} dropped call(s)")
        t0 = time.monotonic()
        futures = [client.call_async(request_) for _ in range(BURST)]
        try:
            probe.spin_until(lambda: all(f.done() for f in futures), 15, "every answer")
        except AssertionError:
            pass  # counted below, so that the failure says how many came
        answered = sum(f.done() and f.result() is not None for f in futures)
        print(f"{name}: {answered}/{BURST} answered in {time.monotonic() - t0:.2f} s")
        unanswered = [i for i, f in enumerate(futures) if not f.done()]
        server = servers["sim" if name == ifc.GET_EPISODE_RESULT else "ref"]
        assert answered == BURST, (
            f"{answered} of {BURST} calls to {name} answered in 15 s; unanswered: "
            f"{unanswered[:20]}; the server's log ends:\n{server.log()[-3000:]}")
    finally:
        probe.node.destroy_client(client)


def answered_once(probe, client, request_) -> int:
    """Call until one answer comes; how many calls went unanswered before it."""
    for tries in range(WARM_UP_TRIES):
        future = client.call_async(request_)
        try:
            probe.spin_until(future.done, WARM_UP_WAIT, "an answer")
            return tries
        except AssertionError:
            client.remove_pending_request(future)
    raise AssertionError(f"no answer to {WARM_UP_TRIES} calls of {WARM_UP_WAIT:g} s each")


# A client whose response reader asks for more than the server's response writer offers
# (TRANSIENT_LOCAL against VOLATILE): its requests reach the server, its reader never matches.
DEAF = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                  durability=DurabilityPolicy.TRANSIENT_LOCAL)
DEAF_CALLS = 10


def test_a_client_that_cannot_hear_answers_holds_the_server_back_and_others_are_answered(
        servers, probe):
    name = f"{NS}/{ifc.GET_EPISODE_RESULT}"
    request_ = GetEpisodeResult.Request(episode_id=10**6)
    good = probe.client(GetEpisodeResult, name, 30, qos_profile=ifc.SERVICE_QOS)
    deaf = probe.node.create_client(GetEpisodeResult, name, qos_profile=DEAF)
    try:
        answered_once(probe, good, request_)
        probe.spin_for(2.0)  # the deaf client's request writer is matched by then
        assert not deaf.service_is_ready()  # its reader matched nothing: the premise
        t0 = time.monotonic()
        for _ in range(DEAF_CALLS):
            deaf.call_async(request_)
        future = good.call_async(request_)
        probe.spin_until(future.done, 30, "the well-formed call's answer")
        held = time.monotonic() - t0
        print(f"{DEAF_CALLS} calls from a deaf client held a well-formed answer back "
              f"{held:.2f} s")
        assert future.result() is not None
        # The server waited for each deaf call's reader in turn (100 ms each, nominally).
        assert held >= 0.05 * DEAF_CALLS, f"{held:.2f} s: the deaf calls held nothing back"
        # Python prints a warning once per process: this one, or an earlier drop's.
        servers["sim"].wait_log("failed to send response (timeout)", 10)
        assert servers["sim"].alive()
    finally:
        probe.node.destroy_client(deaf)
        probe.node.destroy_client(good)
