"""The ROS 2 system of CASE on ROS 2, described once: which nodes (package, executable) with
which parameters. ``ros2 launch`` is not on PyPI; this table is what a launch file would say,
and the main job (scripts/main_job.py), the ROS tests and the ROS benches all start their
nodes from it (``NodeSpec.start``: ``ros2 run PKG EXE --ros-args ...`` through
``processes.NodeProcess``).

    SYSTEM                       # the whole system, the defaults of each node
    node("policy_node", mode="expert", k=4)           # one node, parameters changed
    system(policy_node={"mode": "expert"}, bag_recorder={"out_dir": "runs/x"})
    pairs(2)                     # evaluation at scale: 2 x (reference server, sim, policy)
                                 # under /pair0 and /pair1 (run_episodes --pairs 2)

Imports no rclpy (it only builds command lines); run it in the ROS 2 environment
(``source scripts/ros_env.sh``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .plumbing.processes import NodeProcess


@dataclass(frozen=True)
class NodeSpec:
    """One node: `name` (its node name, and the name of its log), `package`, `executable`,
    its parameters (name -> value; the others keep the node's defaults), an optional
    namespace (``__ns``) and remappings (``from:=to``)."""

    name: str
    package: str
    executable: str
    parameters: Mapping[str, Any] = field(default_factory=dict)
    namespace: str = ""
    remap: tuple[str, ...] = ()

    def with_(self, namespace: str | None = None, name: str | None = None,
              remap: Iterable[str] = (), **parameters: Any) -> NodeSpec:
        """This node with parameters changed (a value None removes one) and optionally
        another namespace or node name."""
        params = {**self.parameters, **parameters}
        return dataclasses.replace(
            self, name=name or self.name,
            namespace=self.namespace if namespace is None else namespace,
            remap=self.remap + tuple(remap),
            parameters={k: v for k, v in params.items() if v is not None})

    def ros_args(self) -> list[str]:
        """The arguments after the executable: ``--ros-args`` with the node name when it is
        not the executable's, the namespace, the remappings and ``-p name:=value`` each."""
        out: list[str] = []
        if self.name != self.executable:
            out += ["-r", f"__node:={self.name}"]
        if self.namespace:
            out += ["-r", f"__ns:={self.namespace}"]
        for r in self.remap:
            out += ["-r", r]
        for k, v in self.parameters.items():
            out += ["-p", f"{k}:={param_text(v)}"]
        return ["--ros-args", *out] if out else []

    @property
    def label(self) -> str:
        """Its name among the started processes and for its log: the node name, after the
        namespace when it has one (``pair0_sim_node``), so that pairs do not collide."""
        ns = self.namespace.strip("/").replace("/", "_")
        return f"{ns}_{self.name}" if ns else self.name

    def command(self) -> list[str]:
        """The ``ros2 run`` command line (without ``ros2``)."""
        return ["run", self.package, self.executable, *self.ros_args()]

    def start(self, log_dir: str | Path, env: dict[str, str] | None = None,
              log_name: str | None = None) -> NodeProcess:
        """``ros2 run`` this node in the background, its output in
        ``<log_dir>/<log_name or label>.log``."""
        return NodeProcess(log_dir, log_name or self.label, self.package, self.executable,
                           *self.ros_args(), env=env)


def param_text(value: Any) -> str:
    """A parameter value as ``-p name:=TEXT`` reads it (YAML): true/false, numbers, strings,
    lists as ``[a, b]``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (str, Path)):
        return str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(param_text(v) for v in value) + "]"
    raise TypeError(f"parameter value {value!r} ({type(value).__name__}): not a bool, number, "
                    "string or list")


# The system: the simulator, the reference server, the CASE policy (network mode, the
# shipped checkpoint: its defaults) and a bag recorder.
SYSTEM: tuple[NodeSpec, ...] = (
    NodeSpec("sim_node", "craft_sim", "sim_node"),
    NodeSpec("reference_server", "craft_sim", "reference_server"),
    NodeSpec("policy_node", "case_agent", "policy_node"),
    NodeSpec("bag_recorder", "craft_sim", "bag_recorder", {"out_dir": "runs/bags"}),
)
NODES = {n.name: n for n in SYSTEM}


def node(which: str, /, **changes: Any) -> NodeSpec:
    """The system's node `which` with `changes`: parameters, and optionally its namespace,
    node name or remappings (NodeSpec.with_)."""
    if which not in NODES:
        raise KeyError(f"no node {which!r} in the system; nodes: {list(NODES)}")
    return NODES[which].with_(**changes)


def system(only: Iterable[str] | None = None, namespace: str | None = None,
           **parameters: Mapping[str, Any]) -> list[NodeSpec]:
    """The system's nodes (`only` these, in the system's order), each with the parameters
    given for it by name (``policy_node={"mode": "expert"}``), optionally in a namespace."""
    unknown = sorted(set(parameters) - set(NODES))
    if unknown:
        raise KeyError(f"no nodes {unknown} in the system; nodes: {list(NODES)}")
    names = list(NODES) if only is None else list(only)
    for n in names:
        if n not in NODES:
            raise KeyError(f"no node {n!r} in the system; nodes: {list(NODES)}")
    return [NODES[n].with_(namespace=namespace, **parameters.get(n, {}))
            for n in NODES if n in names]


def pair_namespace(i: int) -> str:
    """The namespace of pair i (``/pair0``, ...): run_episodes --pairs finds them here."""
    if i < 0:
        raise ValueError(f"pair index must be >= 0, got {i}")
    return f"/pair{i}"


PAIR_NODES = ("reference_server", "sim_node", "policy_node")


def pairs(n: int, only: Iterable[str] = PAIR_NODES,
          **parameters: Mapping[str, Any]) -> list[NodeSpec]:
    """`n` copies of the system's nodes (`only`: by default a reference server, a simulator
    and a policy, no recorder), copy i under ``pair_namespace(i)``, each node with the
    parameters given for it by name: what ``run_episodes --pairs n`` plays on, one pair per
    core. Topics and services are relative, so nothing of one pair reaches another."""
    if n < 1:
        raise ValueError(f"pairs: n must be >= 1, got {n}")
    return [spec for i in range(n)
            for spec in system(only, namespace=pair_namespace(i), **parameters)]


def start(specs: Iterable[NodeSpec], log_dir: str | Path,
          env: dict[str, str] | None = None) -> dict[str, NodeProcess]:
    """Start each node (in order); label (its name, after its namespace) -> process. A
    start that fails stops the ones started before it."""
    procs: dict[str, NodeProcess] = {}
    try:
        for spec in specs:
            if spec.label in procs:
                raise ValueError(f"two nodes labelled {spec.label!r}: give one another "
                                 "name or namespace")
            procs[spec.label] = spec.start(log_dir, env)
    except BaseException:
        stop(procs)
        raise
    return procs


def stop(procs: Mapping[str, NodeProcess]) -> dict[str, int | None]:
    """SIGINT every process, the last started first; name -> exit status."""
    return {name: p.stop() for name, p in reversed(list(procs.items()))}
