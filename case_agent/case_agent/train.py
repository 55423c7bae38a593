"""Offline training: one readable loop (cleanrl style), resumable and deterministic.

Everything a run needs is in TrainConfig; the run folder ``runs/<name>/`` holds the
config, TensorBoard logs, ``checkpoint.pt`` (weights, optimizer, data RNG, step: the
resume point) and, at the end, ``model.pt`` (weights + model config only).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from craft_sim.dataset import PairData
from craft_sim.files import atomic_write_json

from .checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from .model import FRAMES, CaseModel, ModelConfig


@dataclass(frozen=True)
class TrainConfig:
    data: str = "data/small"
    variant: str = "case_ci_l"
    k: int = 4
    seed: int = 0
    samples: int = 200_000  # the sample budget: steps = ceil(samples / batch_size)
    batch_size: int = 256
    lr: float = 1e-3
    lr_schedule: str = "constant"  # or "cosine": decays to 0 over the budget
    embed_dim: int = 256
    name: str = ""  # default: <variant>_k<k>_s<seed>
    runs_dir: str = "runs"
    checkpoint_every: int = 100  # steps
    log_every: int = 20  # steps
    threads: int = 0  # torch intra-op threads; 0 = torch's default
    progress_bar: bool = True

    def __post_init__(self) -> None:
        ModelConfig(variant=self.variant, embed_dim=self.embed_dim)  # validates
        for name in ("samples", "batch_size", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.k < 0:
            raise ValueError(f"k must be >= 0, got {self.k}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got "
                             f"{self.lr_schedule!r}")
        if not self.name:
            object.__setattr__(self, "name", f"{self.variant}_k{self.k}_s{self.seed}")

    @property
    def steps(self) -> int:
        return math.ceil(self.samples / self.batch_size)

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / self.name

    def model_config(self) -> ModelConfig:
        return ModelConfig(variant=self.variant, embed_dim=self.embed_dim)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


# Fields that may differ between a run and its resumption without changing its result.
# Settings that do not change what is computed (runs_dir: a run folder may be moved).
_RESUMABLE_DIFFERENCES = {"checkpoint_every", "log_every", "threads", "progress_bar",
                          "runs_dir"}


def to_torch(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    out = {k: torch.from_numpy(batch[k]) for k in FRAMES}
    out["action"] = torch.from_numpy(batch["action"])
    return out


def train(config: TrainConfig) -> dict[str, Any]:
    """Train (or resume) a run; returns a summary. Same config, same result."""
    if config.threads:
        torch.set_num_threads(config.threads)
    data = PairData(config.data, "train")  # first: bad data leaves no empty run folder
    run_dir = config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)

    # Seeding: the model's initial weights from torch's generator (layers initialise from
    # the global one: seeded inside fork_rng, so the caller's random state is left as it
    # was), the data stream from a numpy Generator; both restored on resume.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = CaseModel(config.model_config())
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    rng = np.random.default_rng(np.random.SeedSequence(config.seed))
    start = 0
    last_saved: dict[str, float] = {}
    ckpt_path = run_dir / "checkpoint.pt"
    if ckpt_path.exists():
        payload = load_checkpoint(ckpt_path)
        # Fields added to TrainConfig after a checkpoint was made take their defaults.
        saved = {**{f.name: f.default for f in fields(TrainConfig)},
                 **payload.get("train_config", {})}
        changed = {k for k in set(saved) | set(asdict(config))
                   if saved.get(k) != asdict(config).get(k)} - _RESUMABLE_DIFFERENCES
        # A larger sample budget extends a constant-rate run: the data stream and the steps
        # are the same as a run made with that budget from the start.
        if ("samples" in changed and int(saved.get("samples", 0)) <= config.samples
                and config.lr_schedule == "constant"):
            changed.discard("samples")
        if changed:
            raise ValueError(f"{ckpt_path}: belongs to a run with another config "
                             f"(differs in {sorted(changed)}); use another --name")
        model = model_from_checkpoint(payload, ckpt_path)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
        optimizer.load_state_dict(payload["optimizer"])
        rng.bit_generator.state = json.loads(payload["data_rng"])
        start = int(payload["step"])
        last_saved = json.loads(payload.get("last_parts", "{}"))
        if start > config.steps:
            raise ValueError(f"{ckpt_path}: the run is at step {start}, beyond the "
                             f"{config.steps} steps of --samples {config.samples}")
    atomic_write_json(run_dir / "config.json", asdict(config))

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(run_dir))
    model.train()
    t0 = time.perf_counter()
    last: dict[str, float] = last_saved
    bar = tqdm(total=config.steps, initial=start, unit="step", desc=config.name,
               disable=not config.progress_bar)
    step = start
    try:
        for step in range(start, config.steps):
            if config.lr_schedule == "cosine":
                for group in optimizer.param_groups:
                    group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * step / config.steps))
            batch = to_torch(data.sample(rng, config.batch_size, config.k))
            loss, parts = model.loss(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            last = parts
            done = step + 1
            if done % config.log_every == 0 or done == config.steps:
                for key, value in parts.items():
                    writer.add_scalar(f"train/{key}", value, done * config.batch_size)
                elapsed = time.perf_counter() - t0
                writer.add_scalar("perf/samples_per_s",
                                  (done - start) * config.batch_size / max(elapsed, 1e-9),
                                  done * config.batch_size)
                bar.set_postfix(loss=f"{parts['loss']:.3f}", acc=f"{parts['accuracy']:.2f}")
            if done % config.checkpoint_every == 0 or done == config.steps:
                _save(ckpt_path, model, optimizer, rng, done, config, parts)
            bar.update(1)
    finally:
        bar.close()
        writer.close()
    elapsed = time.perf_counter() - t0
    # The split it was trained on, so that evaluation can check it tests unseen tasks.
    save_checkpoint(run_dir / "model.pt", model, train_config=asdict(config),
                    data_split={"test_fraction": float(data.meta.config["test_fraction"])})
    ran = config.steps - start
    summary = {"name": config.name, "steps": config.steps, "resumed_from": start,
               "samples_per_s": ran * config.batch_size / elapsed if ran else None,
               "final": last}
    atomic_write_json(run_dir / "train_summary.json", summary)
    return summary


def _save(path: Path, model: CaseModel, optimizer: torch.optim.Optimizer,
          rng: np.random.Generator, step: int, config: TrainConfig,
          parts: dict[str, float]) -> None:
    save_checkpoint(path, model, optimizer=optimizer.state_dict(), step=step,
                    data_rng=json.dumps(rng.bit_generator.state), train_config=asdict(config),
                    last_parts=json.dumps(parts))


def logged_scalars(run_dir: str | Path, tag: str) -> dict[int, float]:
    """A scalar train() logged to TensorBoard, by sample count (the files of every sitting
    of a resumed run merged; a step logged twice keeps its last value)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return {}
    return {e.step: e.value for e in acc.Scalars(tag)}
