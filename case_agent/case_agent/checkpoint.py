"""Checkpoints: weights plus the model config and a format version, written atomically,
loaded with ``torch.load(weights_only=True)``; a bad file gives a ValueError naming it.

A trained checkpoint also records how its policy acts unless told otherwise (``policy``:
the trained k and a progress mode), which scripts/evaluate.py and the policy node take as
their defaults (``policy_defaults``)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from craft_sim.files import atomic_path

from .model import CaseModel, ModelConfig
from .policy import PROGRESS_MODES

FORMAT_VERSION = 1
# The policy of a checkpoint that records no policy and no training k (one saved outside
# training): training's default k (the paper's), and latent, the mode that uses nothing
# privileged (the one every reported evaluation used).
LEGACY_K = 4
LEGACY_PROGRESS = "latent"


@dataclass(frozen=True)
class PolicyDefaults:
    """How a checkpoint's policy acts unless a flag or parameter says otherwise."""

    k: int  # waypoint lookahead, I = min(p + k, T): the k the model was trained with
    progress: str  # how the policy finds its progress p (case_agent.policy.PROGRESS_MODES)

    def __post_init__(self) -> None:
        if isinstance(self.k, bool) or not isinstance(self.k, int) or self.k < 0:
            raise ValueError(f"policy k must be an integer >= 0, got {self.k!r}")
        if self.progress not in PROGRESS_MODES:
            raise ValueError(f"policy progress must be one of {PROGRESS_MODES}, got "
                             f"{self.progress!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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


def policy_defaults(payload: dict[str, Any], path: str | Path = "<checkpoint>"
                    ) -> PolicyDefaults:
    """The recorded policy of a checkpoint (``policy``, written by training); one written
    before that: the k of its ``train_config`` (LEGACY_K without one) and LEGACY_PROGRESS.
    A bad record is a ValueError naming the file."""
    recorded = payload.get("policy")
    try:
        if recorded is None:
            return PolicyDefaults(k=int(payload.get("train_config", {}).get("k", LEGACY_K)),
                                  progress=LEGACY_PROGRESS)
        if not isinstance(recorded, dict):
            raise ValueError(f"expected a dict, got {type(recorded).__name__}")
        return PolicyDefaults(**recorded)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad policy record in checkpoint: {e}") from e


def load_model(path: str | Path) -> CaseModel:
    model = model_from_checkpoint(load_checkpoint(path), path)
    model.eval()
    return model


def training_test_fraction(payload: dict[str, Any]) -> float | None:
    """The test fraction of the split a checkpoint was trained on: recorded in it, or read
    from its training data's meta.json when that is at hand; None when neither is."""
    split = payload.get("data_split")
    if isinstance(split, dict) and "test_fraction" in split:
        return float(split["test_fraction"])
    data = payload.get("train_config", {}).get("data")
    meta = Path(data) / "meta.json" if data else None
    if meta is not None and meta.is_file():
        try:  # any data format's meta.json: only this one field is read
            return float(json.loads(meta.read_text())["config"]["test_fraction"])
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{meta} (the checkpoint's training data): cannot read its "
                             f"config.test_fraction ({type(e).__name__}: {e})") from e
    return None
