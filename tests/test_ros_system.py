"""craft_sim.ros.system: the one description of the system (nodes and parameters) that the
main job, the ROS tests and the ROS benches start their nodes from, and the command lines it
gives `ros2 run`. The tests that start nodes (test_ros_integration, test_ros_bags, ...)
run them through it; this checks the table and the command lines themselves."""

from __future__ import annotations

from pathlib import Path

import pytest
from craft_sim.ros.plumbing import interface
from craft_sim.ros import system
from rclpy.qos import HistoryPolicy


def test_the_system_is_the_four_nodes_with_their_defaults():
    assert [(n.name, n.package, n.executable) for n in system.SYSTEM] == [
        ("sim_node", "craft_sim", "sim_node"),
        ("reference_server", "craft_sim", "reference_server"),
        ("policy_node", "case_agent", "policy_node"),
        ("bag_recorder", "craft_sim", "bag_recorder")]
    # The policy node is started with no mode: its default, the network (the product).
    assert system.node("policy_node").command() == ["run", "case_agent", "policy_node"]
    # Every topic's publisher is a node of the system (or all of them).
    publishers = {t.publisher for t in interface.TOPICS.values()}
    assert publishers <= set(system.NODES) | {"every node"}, publishers
    assert {s[1] for s in interface.SERVICES.values()} <= set(system.NODES)


def test_command_lines_carry_parameters_names_namespaces_and_remappings():
    spec = system.node("bag_recorder", name="run_recorder", namespace="/pair1",
                       remap=["craft/action:=/other/action"], out_dir=Path("/tmp/b"),
                       per_episode=False, close_delay=0.5, topics=["craft/action"])
    assert spec.command() == [
        "run", "craft_sim", "bag_recorder", "--ros-args", "-r", "__node:=run_recorder",
        "-r", "__ns:=/pair1", "-r", "craft/action:=/other/action", "-p", "out_dir:=/tmp/b",
        "-p", "per_episode:=false", "-p", "close_delay:=0.5", "-p", "topics:=[craft/action]"]
    # A parameter set to None goes back to the node's default.
    assert "out_dir" not in spec.with_(out_dir=None).parameters
    both = system.system(policy_node={"mode": "expert"}, only=["sim_node", "policy_node"],
                         namespace="/x")
    assert [s.command() for s in both] == [
        ["run", "craft_sim", "sim_node", "--ros-args", "-r", "__ns:=/x"],
        ["run", "case_agent", "policy_node", "--ros-args", "-r", "__ns:=/x",
         "-p", "mode:=expert"]]


def test_unknown_nodes_and_values_are_refused_by_name():
    with pytest.raises(KeyError, match="no node 'planner' in the system"):
        system.node("planner")
    with pytest.raises(KeyError, match=r"no nodes \['planner'\]"):
        system.system(planner={"k": 1})
    with pytest.raises(TypeError, match="not a bool, number, string or list"):
        system.node("sim_node", seed={"a": 1}).ros_args()


def test_pairs_are_the_pair_nodes_under_their_namespaces_with_labels_apart(tmp_path):
    specs = system.pairs(2, policy_node={"mode": "expert"})
    assert [(s.namespace, s.name) for s in specs] == [
        (ns, n) for ns in ("/pair0", "/pair1")
        for n in ("sim_node", "reference_server", "policy_node")]
    assert [s.label for s in specs[:3]] == ["pair0_sim_node", "pair0_reference_server",
                                            "pair0_policy_node"]
    assert specs[5].command() == ["run", "case_agent", "policy_node", "--ros-args", "-r",
                                  "__ns:=/pair1", "-p", "mode:=expert"]
    assert system.node("sim_node").label == "sim_node"
    with pytest.raises(ValueError, match="n must be >= 1"):
        system.pairs(0)
    # Two nodes of one label would share a log and a key: refused before anything starts.
    with pytest.raises(ValueError, match="two nodes labelled 'pair0_sim_node'"):
        system.start([specs[0], specs[0]], tmp_path)


def test_run_episodes_arguments_for_several_pairs():
    from case_agent.ros.run_episodes import namespaces, parse_args

    assert namespaces(parse_args([])) == [""]  # the runner's own namespace
    assert namespaces(parse_args(["--pairs", "3", "--seed", "0"])) == ["/pair0", "/pair1",
                                                                      "/pair2"]
    assert namespaces(parse_args(["--namespaces", "/a", "/b/c", "--seed", "5"])) == [
        "/a", "/b/c"]
    for bad in (["--pairs", "0"], ["--pairs", "2"],  # several pairs need --seed >= 0
                ["--namespaces", "a", "--seed", "0"], ["--namespaces", "/a", "/a"],
                ["--pairs", "2", "--namespaces", "/a", "--seed", "0"]):
        with pytest.raises(SystemExit) as exit_:
            parse_args(bad)
        assert exit_.value.code == 2, bad


def test_run_episodes_refuses_a_summary_it_could_not_write_before_playing(tmp_path, capsys):
    from case_agent.ros.run_episodes import parse_args

    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as exit_:
        parse_args(["--summary", str(tmp_path / "file" / "summary.json")])
    assert exit_.value.code == 2
    assert f"--summary {tmp_path / 'file' / 'summary.json'}: cannot write it: " \
        f"{tmp_path / 'file'} is a file, not a folder" in capsys.readouterr().err
    assert parse_args(["--summary", str(tmp_path / "new" / "summary.json")]).summary
    assert not (tmp_path / "new").exists()  # asked, and nothing left behind


def _qos_label(qos) -> str:
    for label, known in (("default", interface.DEFAULT), ("latched", interface.LATCHED),
                         ("results", interface.RESULTS)):
        if qos == known:
            return label
    if qos.history == HistoryPolicy.KEEP_ALL:
        return f"{qos.durability.name}, KEEP_ALL"
    return f"{qos.durability.name}, depth {qos.depth}"


def _type_name(t: type) -> str:
    return f"{t.__module__.split('.')[0]}/{t.__name__}"


def test_the_docs_table_of_topics_and_services_is_the_interface_table():
    text = (Path(__file__).resolve().parent.parent / "docs" / "ros.md").read_text()
    section = text.split("## Topics and services", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = tuple(cells[1:5])
    expect = {}
    for name, t in interface.TOPICS.items():
        if name.endswith("/counters"):  # one row for every node's private ~/counters
            name, t = "<node>/counters", t._replace(publisher="every node")
        expect[name] = ("topic", _type_name(t.type), _qos_label(t.qos), t.publisher)
    for name, (srv, server, _) in interface.SERVICES.items():
        expect[name] = ("service", _type_name(srv),
                        f"services ({_qos_label(interface.SERVICE_QOS)})", server)
    assert rows == expect


def test_run_episodes_asks_for_the_episodes_of_batch_evaluation():
    """Episode i of run_episodes --seed S is reset with key (S, i), batch evaluation's size
    sizes[i % len(sizes)] and split (EvalConfig's defaults unless given)."""
    from case_agent.ros.run_episodes import episode_request, parse_args

    def asked(*argv: str, n: int = 9) -> list[tuple]:
        a = parse_args(list(argv))
        return [(r.seed, r.index, r.size, r.split, list(r.tasks))
                for r in (episode_request(a, i) for i in range(n))]

    assert asked("--seed", "7") == [(7, i, 2 + i % 7, "test", []) for i in range(9)]
    assert asked("--seed", "7", "--sizes", "3", "0", "--split", "train", n=3) == [
        (7, 0, 3, "train", []), (7, 1, 0, "train", []), (7, 2, 3, "train", [])]
    # A given list: its key, no size, any split unless told; --seed -1: the simulator's
    # next seed, index 0.
    assert asked("--seed", "7", "--tasks", "EatBread", n=2) == [
        (7, 0, 0, "", ["EatBread"]), (7, 1, 0, "", ["EatBread"])]
    assert asked("--tasks", "ChopTree", "--split", "test", n=1) == [
        (-1, 0, 0, "test", ["ChopTree"])]
    assert asked(n=2) == [(-1, 0, 2, "test", []), (-1, 0, 3, "test", [])]
    for bad in (["--sizes", "17"], ["--sizes", "-1"], ["--sizes"]):
        with pytest.raises(SystemExit) as exit_:
            parse_args(bad)
        assert exit_.value.code == 2, bad
