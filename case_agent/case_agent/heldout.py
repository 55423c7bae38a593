"""Per-step accuracy on held-out expert states: a fixed sample of (pair, t) of the data's
*test* split (task lists never trained on), the figure behaviour cloning is limited by.
The same states for every run on the same data (a seed of their own)."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import numpy as np
import torch

from craft_sim.data.dataset import PairData, read_meta
from craft_sim.oneshot.split import TEST

from .checkpoint import training_test_fraction
from .model import FRAMES, CaseModel

HELDOUT_SEED = 20_261_215  # apart from training and evaluation seeds


def heldout_draw(data: PairData, n: int, k: int, seed: int = HELDOUT_SEED
                 ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The held-out states of a test split: (indices, batch) of PairData.sample_indices
    and PairData.batch, the same for every caller (training's heldout/*, the scripts that
    look into its errors)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    idx = data.sample_indices(rng, n, k)
    return idx, data.batch(idx)


def check_heldout_split(data_dir: str, payload: dict, path: str | Path) -> None:
    """Refuse (a ValueError naming both) to measure the model of checkpoint `path` (its
    loaded payload) on data_dir's test split where it was trained on a split of another
    test fraction, whose training lists may be among these "held-out" ones. Reads the
    data's meta.json only."""
    trained = training_test_fraction(payload)
    here = float(read_meta(Path(data_dir)).config["test_fraction"])
    if trained is not None and trained != here:
        raise ValueError(f"{path} was trained on a split of test fraction {trained}, "
                         f"{data_dir}'s is {here}: its test split may hold task lists "
                         f"the model was trained on")


class HeldOutStates:
    def __init__(self, data_dir: str, n: int, k: int, seed: int = HELDOUT_SEED,
                 chunk: int = 512) -> None:
        _, batch = heldout_draw(PairData(data_dir, TEST), n, k, seed)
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


@torch.no_grad()
def batch_logits(model: CaseModel, batch: dict[str, np.ndarray], chunk: int = 512
                 ) -> torch.Tensor:
    """The model's action logits for each state of a PairData.batch (numpy), `chunk`
    states at a time, as training's loss computes them."""
    out = []
    for lo in range(0, len(batch["action"]), chunk):
        part = {k: torch.from_numpy(batch[k][lo:lo + chunk]) for k in FRAMES}
        out.append(model.batch_logits(part))
    return torch.cat(out)


def argmax_actions(model: CaseModel, batch: dict[str, np.ndarray], chunk: int = 512
                   ) -> np.ndarray:
    """The model's argmax action for each state of a PairData.batch, scored as training's
    loss scores it."""
    return batch_logits(model, batch, chunk).argmax(1).numpy()
