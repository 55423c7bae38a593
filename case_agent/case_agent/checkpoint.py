"""Checkpoints: weights plus the model config and a format version, written atomically,
loaded with ``torch.load(weights_only=True)``; a bad file gives a ValueError naming it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from craft_sim.files import atomic_path

from .model import CaseModel, ModelConfig

FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, model: CaseModel, **extra: Any) -> None:
    payload = {"format_version": FORMAT_VERSION, "model_config": model.config.to_dict(),
               "model": model.state_dict(), **extra}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: checkpoint file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated/corrupt files
        raise ValueError(f"{path}: not a readable checkpoint (truncated or corrupt?): "
                         f"{type(e).__name__}: {e}") from e
    if not isinstance(payload, dict) or "format_version" not in payload:
        raise ValueError(f"{path}: not a CASE checkpoint (no format_version)")
    if payload["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format version {payload['format_version']}, "
                         f"this code reads version {FORMAT_VERSION}")
    for key in ("model_config", "model"):
        if key not in payload:
            raise ValueError(f"{path}: checkpoint has no {key!r}")
    return payload


def model_from_checkpoint(payload: dict[str, Any], path: str | Path = "<checkpoint>"
                          ) -> CaseModel:
    try:
        config = ModelConfig(**payload["model_config"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad model config in checkpoint: {e}") from e
    model = CaseModel(config)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit the model config: {e}") from e
    return model


def load_model(path: str | Path) -> CaseModel:
    model = model_from_checkpoint(load_checkpoint(path), path)
    model.eval()
    return model
