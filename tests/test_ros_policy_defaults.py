"""The policy node's k and progress mode: by default the policy its checkpoint records (the
trained k and progress mode; a checkpoint that records none: its train_config's k, latent),
an explicit parameter wins; expert mode, which has no checkpoint, uses k 4 and latent. The
parameters say what the node uses (run_episodes records them, and flags oracle mode)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from rcl_interfaces.srv import GetParameters
from rclpy.parameter import parameter_value_to_python

from case_agent.checkpoint import save_checkpoint
from case_agent.model import CaseModel, ModelConfig
from ros_helpers import Probe, node, probe_fixture

NS = "/pdefaults"


def checkpoint(path: Path, **extra: object) -> Path:
    torch.manual_seed(0)
    save_checkpoint(path, CaseModel(ModelConfig(variant="case", embed_dim=8, hidden=8)),
                    **extra)
    return path


probe = probe_fixture("defaults_probe")


def started(probe: Probe, tmp_path: Path, name: str, expect: str,
            **params: object) -> tuple[int, str]:
    """Start a policy node with `params`, wait for its ready line, read its k and
    progress_mode parameters, stop it (exit 0)."""
    proc = node("policy_node", namespace=f"{NS}/{name}", **params).start(
        tmp_path, log_name=f"defaults_{name}")
    try:
        proc.wait_log(expect, 60)
        service = f"{NS}/{name}/policy_node/get_parameters"
        res = probe.call(probe.client(GetParameters, service, 30),
                         GetParameters.Request(names=["k", "progress_mode"]))
        k, progress = (parameter_value_to_python(v) for v in res.values)
    finally:
        code = proc.stop()
    assert code == 0, proc.log()
    return k, progress


def test_the_policy_node_takes_k_and_progress_from_the_checkpoint(probe: Probe,
                                                                   tmp_path: Path) -> None:
    recorded = checkpoint(tmp_path / "recorded.pt", train_config={"k": 1},
                          policy={"k": 3, "progress": "oracle"})
    assert started(probe, tmp_path, "recorded", "ready: mode network, k 3, progress oracle, "
                   f"checkpoint {recorded}", checkpoint=str(recorded)) == (3, "oracle")
    # Parameters given: they win.
    assert started(probe, tmp_path, "given", "ready: mode network, k 0, progress reference, "
                   f"checkpoint {recorded}", checkpoint=str(recorded), k=0,
                   progress_mode="reference") == (0, "reference")
    # A checkpoint from before the policy record: its trained k, latent.
    old = checkpoint(tmp_path / "old.pt", train_config={"k": 2})
    assert started(probe, tmp_path, "old", "ready: mode network, k 2, progress latent, "
                   f"checkpoint {old}", checkpoint=str(old)) == (2, "latent")
    assert started(probe, tmp_path, "expert", "ready: mode expert, k 4",
                   mode="expert") == (4, "latent")


def test_declare_config_takes_a_nodes_defaults_and_the_command_line_wins() -> None:
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from case_agent.ros.policy_node import PolicyNodeConfig
    from craft_sim.ros.plumbing.params import declare_config, given_value

    context = rclpy.Context()
    rclpy.init(context=context)
    nodes = []
    try:
        given = Node("defaults_given", context=context,
                     parameter_overrides=[Parameter("k", value=7)])
        nodes.append(given)
        assert given_value(given, "k") == 7 and given_value(given, "mode") is None
        config = declare_config(given, PolicyNodeConfig, {"k": 2, "progress_mode": "oracle"})
        assert (config.k, config.progress_mode) == (7, "oracle")
        assert given.get_parameter("progress_mode").value == "oracle"
        other = Node("defaults_other", context=context)
        nodes.append(other)
        with pytest.raises(TypeError, match=r"defaults for no field: \['nope'\]"):
            declare_config(other, PolicyNodeConfig, {"nope": 1})
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.shutdown(context=context)
