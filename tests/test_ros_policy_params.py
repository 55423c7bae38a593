"""Parameters as a ROS 2 user sets them (`ros2 run` processes, the standard parameter
services): an integer for a float parameter, a bad progress_mode in expert mode, and the
semantics of SetParameters (one at a time, in order) vs SetParametersAtomically (all or
none), documented in docs/ros.md and craft_sim/ros/plumbing/params.py; start-up-only
parameters read-only in their descriptors (every node's); the policy node with no
parameters is the product (the network with the shipped checkpoint)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import (DescribeParameters, GetParameters, SetParameters,
                                SetParametersAtomically)
from rclpy.parameter import Parameter, parameter_value_to_python

from ros_helpers import (REPO, NodeProcess, Probe, node, probe_fixture, refused_at_start_up,
                         stopped_cleanly)

NS = "/pparams"


probe = probe_fixture("params_probe")


@pytest.fixture(scope="module")
def nodes(tmp_path_factory, probe) -> Iterator[dict[str, NodeProcess]]:
    logs = tmp_path_factory.mktemp("params_logs")
    procs: dict[str, NodeProcess] = {}
    with stopped_cleanly(procs):
        # An integer for the double service_timeout, as `-p service_timeout:=3` gives.
        procs["policy"] = node("policy_node", namespace=NS, mode="expert", service_timeout=3,
                               retry_period=1).start(logs, log_name="params_policy")
        procs["sim"] = node("sim_node", namespace=NS).start(logs, log_name="params_sim")
        procs["ref"] = node("reference_server", namespace=NS).start(logs, log_name="params_ref")
        procs["recorder"] = node("bag_recorder", namespace=NS,
                                 out_dir=str(logs / "bags")).start(logs,
                                                                   log_name="params_recorder")
        # No parameters at all: the product.
        procs["product"] = node("policy_node", namespace=f"{NS}/product").start(
            logs, log_name="params_product_policy")
        for name in ("policy_node", "sim_node", "product/policy_node", "reference_server",
                     "bag_recorder"):
            probe.client(GetParameters, f"{NS}/{name}/get_parameters", 60)
        yield procs


def get(probe: Probe, node: str, *names: str) -> dict[str, tuple[int, object]]:
    """name -> (ParameterType, value)."""
    res = probe.call(probe.client(GetParameters, f"{NS}/{node}/get_parameters"),
                     GetParameters.Request(names=list(names)))
    return {n: (v.type, parameter_value_to_python(v)) for n, v in zip(names, res.values)}


def msgs(*params: tuple[str, object]) -> list[ParameterMsg]:
    return [ParameterMsg(name=n, value=Parameter(n, value=v).get_parameter_value())
            for n, v in params]


def set_each(probe: Probe, node: str, *params: tuple[str, object]) -> list:
    return probe.call(probe.client(SetParameters, f"{NS}/{node}/set_parameters"),
                      SetParameters.Request(parameters=msgs(*params))).results


def set_all(probe: Probe, node: str, *params: tuple[str, object]):
    return probe.call(
        probe.client(SetParametersAtomically, f"{NS}/{node}/set_parameters_atomically"),
        SetParametersAtomically.Request(parameters=msgs(*params))).result


def test_an_integer_for_a_float_parameter_is_taken_as_that_float(nodes, probe):
    assert get(probe, "policy_node", "service_timeout", "retry_period") == {
        "service_timeout": (ParameterType.PARAMETER_DOUBLE, 3.0),
        "retry_period": (ParameterType.PARAMETER_DOUBLE, 1.0)}
    # At run time too (`ros2 param set /policy_node service_timeout 2` sends an integer).
    (r,) = set_each(probe, "policy_node", ("service_timeout", 2))
    assert r.successful, r.reason
    assert get(probe, "policy_node", "service_timeout") == {
        "service_timeout": (ParameterType.PARAMETER_DOUBLE, 2.0)}
    # Still checked as the float it is; a string is still the wrong type.
    (r,) = set_each(probe, "policy_node", ("service_timeout", 0))
    assert not r.successful and "parameter service_timeout must be > 0" in r.reason, r.reason
    (r,) = set_each(probe, "policy_node", ("service_timeout", "fast"))
    assert not r.successful and "type" in r.reason.lower(), r.reason
    assert get(probe, "policy_node", "service_timeout")["service_timeout"][1] == 2.0


def test_a_bad_progress_mode_is_refused_in_expert_mode_too():
    out = refused_at_start_up("case_agent", "policy_node", "-p", "mode:=expert",
                              "-p", "progress_mode:=bogus")
    assert ("policy_node: refused: parameter progress_mode must be one of ['oracle', "
            "'reference', 'latent'], got 'bogus'") in out, out


def test_the_node_builds_the_policy_of_its_mode_and_expert_mode_never_loads_torch():
    """One policy interface for both modes (case_agent.policy is torch-free): expert mode
    gets the ExpertPolicy without importing torch, network mode the NetworkPolicy of the
    shipped checkpoint."""
    code = ("import sys\n"
            "from case_agent.ros.policy_node import PolicyNodeConfig, make_policy\n"
            "expert = make_policy(PolicyNodeConfig(mode='expert', k=3))\n"
            "print(type(expert).__name__, expert.k, expert.needs_state, 'torch' in sys.modules)\n"
            "net = make_policy(PolicyNodeConfig())\n"
            "print(type(net).__name__, net.needs_state, 'torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["ExpertPolicy 3 True False",
                                          "NetworkPolicy False True"]


def test_set_parameters_is_one_at_a_time_and_atomically_is_all_or_none(nodes, probe):
    sim = "sim_node"
    assert get(probe, sim, "min_tasks", "max_tasks")["max_tasks"][1] == 8
    # SetParameters (ROS 2 semantics): each in order, against what the ones before left.
    first, second = set_each(probe, sim, ("min_tasks", 10), ("max_tasks", 12))
    assert not first.successful and "1 <= min_tasks <= max_tasks <= 16" in first.reason
    assert second.successful, second.reason
    assert {k: v for k, (_, v) in get(probe, sim, "min_tasks", "max_tasks").items()} == {
        "min_tasks": 2, "max_tasks": 12}
    # SetParametersAtomically: checked together, so values valid only together are taken...
    r = set_all(probe, sim, ("min_tasks", 13), ("max_tasks", 14))
    assert r.successful, r.reason
    assert {k: v for k, (_, v) in get(probe, sim, "min_tasks", "max_tasks").items()} == {
        "min_tasks": 13, "max_tasks": 14}
    # ...and one refused value leaves every other one of the call unset.
    r = set_all(probe, sim, ("max_steps", 5), ("seed", 3))
    assert not r.successful and "read-only parameter: seed" in r.reason, r.reason
    r = set_all(probe, sim, ("max_steps", 5), ("min_tasks", 15))
    assert not r.successful and "min_tasks" in r.reason
    assert {k: v for k, (_, v) in get(probe, sim, "max_steps", "min_tasks", "seed").items()} \
        == {"max_steps": 0, "min_tasks": 13, "seed": 0}
    r = set_all(probe, sim, ("min_tasks", 2), ("max_tasks", 8))
    assert r.successful, r.reason


def test_the_policy_node_with_no_parameters_runs_the_network_with_the_shipped_checkpoint(
        nodes, probe):
    got = get(probe, "product/policy_node", "mode", "checkpoint", "progress_mode")
    assert got["mode"][1] == "network" and got["progress_mode"][1] == "latent"
    assert got["checkpoint"][1] == str(REPO / "case_agent" / "checkpoints" / "default.pt")
    nodes["product"].wait_log("ready: mode network, k 4, progress latent, checkpoint "
                              f"{REPO / 'case_agent' / 'checkpoints' / 'default.pt'}", 60)


def test_start_up_only_parameters_are_read_only_in_their_descriptors(nodes, probe):
    expect = {"policy_node": {"mode", "checkpoint", "k", "progress_mode", "greedy",
                              "torch_threads"},
              "sim_node": {"seed", "auto_reset"},
              "reference_server": {"seed"},
              # The recorder makes its bags and subscriptions at start-up: all of them.
              "bag_recorder": None}
    for name, read_only in expect.items():
        names = sorted(get_names(probe, name))
        if read_only is None:
            assert {"out_dir", "storage", "topics"} <= set(names), names
            read_only = set(names)
        res = probe.call(probe.client(DescribeParameters,
                                      f"{NS}/{name}/describe_parameters"),
                         DescribeParameters.Request(names=names))
        got = {d.name for d in res.descriptors if d.read_only}
        assert got == read_only, (name, got)
        assert all(d.description.endswith("(start-up only)") == d.read_only
                   for d in res.descriptors if d.name in names and d.description), name
    # rclpy refuses a change of one (the node is not asked): SetParameters says why.
    (r,) = set_each(probe, "policy_node", ("k", 7))
    assert not r.successful and "read-only parameter: k" in r.reason, r.reason
    assert get(probe, "policy_node", "k")["k"][1] == 4


def get_names(probe: Probe, node_name: str) -> list[str]:
    """The parameters a node declared (without rclpy's own use_sim_time...)."""
    from rcl_interfaces.srv import ListParameters

    res = probe.call(probe.client(ListParameters, f"{NS}/{node_name}/list_parameters"),
                     ListParameters.Request())
    return [n for n in res.result.names
            if n not in ("use_sim_time", "start_type_description_service")]


def test_an_infinite_huge_or_out_of_range_value_is_refused_at_run_time(nodes, probe):
    """Accepted once, these killed sim_node at its next reset (a timer of inf or 1e10 s
    overflows int64 nanoseconds) or wrapped in a uint32 message field (max_steps in the
    step_limit of ResetEpisode)."""
    cases = {"sim_node": [("agent_ready_timeout", float("inf")),
                          ("agent_ready_timeout", 1e10), ("republish_period", float("nan")),
                          ("max_steps", 5_000_000_000)],
             "policy_node": [("retry_period", float("inf")), ("service_timeout", float("inf")),
                             ("service_timeout", 1e10)]}
    for name, params in cases.items():
        before = get(probe, name, *{n for n, _ in params})
        for n, v in params:
            (r,) = set_each(probe, name, (n, v))
            assert not r.successful, (name, n, v)
            assert r.reason.startswith(f"parameter {n} must be "), r.reason
        assert get(probe, name, *{n for n, _ in params}) == before
    nodes["sim"].wait_log("refused parameter change: parameter agent_ready_timeout must be "
                          "finite and within +-86400 (seconds or a fraction), got inf")
    nodes["sim"].wait_log("refused parameter change: parameter max_steps must be in [0, "
                          "4294967295]")
    assert nodes["sim"].alive() and nodes["policy"].alive()


def test_a_huge_string_is_refused_without_being_echoed_back(nodes, probe):
    """A 1 MB string: refused (frame_id, a valid kind of value, is bounded too), and the
    reason quotes it in a few dozen characters, not in full."""
    for name, param in (("sim_node", "default_split"), ("sim_node", "frame_id"),
                        ("policy_node", "frame_id")):
        before = get(probe, name, param)
        (r,) = set_each(probe, name, (param, "x" * 1_000_000))
        assert not r.successful, (name, param)
        assert r.reason.startswith(f"parameter {param} must be ") and len(r.reason) < 300, (
            r.reason[:300])
        assert "(1000000 characters)" in r.reason, r.reason[:300]
        assert get(probe, name, param) == before
    assert nodes["sim"].alive() and nodes["policy"].alive()


@pytest.mark.parametrize("package,name,value,message", [
    ("craft_sim", "sim_node", "agent_ready_timeout:=1e10",
     "parameter agent_ready_timeout must be finite and within +-86400"),
    ("craft_sim", "sim_node", "max_steps:=5000000000",
     "parameter max_steps must be in [0, 4294967295]"),
    ("case_agent", "policy_node", "retry_period:=.inf",
     "parameter retry_period must be finite and within +-86400")])
def test_an_out_of_range_value_is_refused_at_start_up(package, name, value, message):
    mode = ("-p", "mode:=expert") if name == "policy_node" else ()
    out = refused_at_start_up(package, name, *mode, "-p", value)
    assert f"{name}: refused: {message}" in out, out
