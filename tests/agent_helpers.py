"""Helpers for the agent's tests: a tiny model trained for real on a tiny data set."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from case_agent.train import TrainConfig, train


def tiny_model(data: Path, runs_dir: Path, name: str, **config: Any) -> Path:
    """Train a tiny model (4-channel convs, 16-d embeddings, one thread) on `data` and
    return its model.pt; `config` overrides TrainConfig fields (variant, samples, seed...)."""
    settings = dict(data=str(data), variant="case_ci", samples=256, batch_size=64,
                    channels=(4, 4, 4), embed_dim=16, runs_dir=str(runs_dir), name=name,
                    threads=1, progress_bar=False)
    train(TrainConfig.from_dict({**settings, **config}))
    return runs_dir / name / "model.pt"
