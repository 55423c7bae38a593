"""Per-step accuracy on held-out expert states: a fixed sample of (pair, t) of the data's
*test* split (task lists never trained on), the figure behaviour cloning is limited by.
The same states for every run on the same data (a seed of their own)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch

from craft_sim.data.dataset import PairData
from craft_sim.oneshot.split import TEST

from .model import FRAMES, CaseModel

HELDOUT_SEED = 20_261_215  # apart from training and evaluation seeds


class HeldOutStates:
    def __init__(self, data_dir: str, n: int, k: int, seed: int = HELDOUT_SEED,
                 chunk: int = 512) -> None:
        data = PairData(data_dir, TEST)
        rng = np.random.default_rng(np.random.SeedSequence(seed))
        batch = data.sample(rng, n, k)
        self.batch = {name: torch.from_numpy(batch[name]) for name in (*FRAMES, "action")}
        self.n, self.chunk = n, chunk

    @torch.no_grad()
    def evaluate(self, model: CaseModel,
                 autocast: AbstractContextManager | None = None) -> dict[str, float]:
        """Mean loss parts (accuracy: argmax action == the expert's) over the states."""
        sums: dict[str, float] = {}
        for lo in range(0, self.n, self.chunk):
            part = {k: v[lo:lo + self.chunk] for k, v in self.batch.items()}
            with autocast if autocast is not None else nullcontext():
                _, parts = model.loss(part)
            m = len(part["action"])
            for key, value in parts.items():
                sums[key] = sums.get(key, 0.0) + value * m
        return {key: value / self.n for key, value in sums.items()}
