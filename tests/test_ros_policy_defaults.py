"""The policy node's k and progress mode: by default the policy its checkpoint records (the
trained k and progress mode; a checkpoint that records none: its train_config's k, latent),
an explicit parameter wins; expert mode, which has no checkpoint, uses k 4."""

from __future__ import annotations

from pathlib import Path

import torch

from case_agent.checkpoint import save_checkpoint
from case_agent.model import CaseModel, ModelConfig
from ros_helpers import node

NS = "/pdefaults"


def checkpoint(path: Path, **extra: object) -> Path:
    torch.manual_seed(0)
    save_checkpoint(path, CaseModel(ModelConfig(variant="case", embed_dim=8, hidden=8)),
                    **extra)
    return path


def ready_line(tmp_path: Path, name: str, expect: str, **params: object) -> None:
    """Start a policy node with `params`, wait for its ready line, stop it (exit 0)."""
    proc = node("policy_node", namespace=f"{NS}/{name}", **params).start(
        tmp_path, log_name=f"defaults_{name}")
    try:
        proc.wait_log(expect, 60)
    finally:
        code = proc.stop()
    assert code == 0, proc.log()


def test_the_policy_node_takes_k_and_progress_from_the_checkpoint(tmp_path: Path) -> None:
    recorded = checkpoint(tmp_path / "recorded.pt", train_config={"k": 1},
                          policy={"k": 3, "progress": "reference"})
    ready_line(tmp_path, "recorded", "ready: mode network, k 3, progress reference, "
               f"checkpoint {recorded}", checkpoint=str(recorded))
    # Parameters given: they win.
    ready_line(tmp_path, "given", "ready: mode network, k 0, progress oracle, "
               f"checkpoint {recorded}", checkpoint=str(recorded), k=0,
               progress_mode="oracle")
    # A checkpoint from before the policy record: its trained k, latent.
    old = checkpoint(tmp_path / "old.pt", train_config={"k": 2})
    ready_line(tmp_path, "old", f"ready: mode network, k 2, progress latent, checkpoint {old}",
               checkpoint=str(old))
    ready_line(tmp_path, "expert", "ready: mode expert, k 4", mode="expert")
