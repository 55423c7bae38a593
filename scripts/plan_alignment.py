#!/usr/bin/env python3
"""How close a model's g(U_0, U_N) is to its g(R_0, R_T) on the held-out expert states
(the very states of TensorBoard's heldout/accuracy), and for CPV models what replacing the
reference by the episode's own goal ("goal guidance") changes in the argmax action
(case_agent.alignment).

    python scripts/plan_alignment.py --checkpoint runs/report_9m/cpv_full_k4_s0/model.pt \
        --out runs/report_9m/cpv_full_k4_s0/alignment.json
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from case_agent.alignment import plan_alignment
from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from case_agent.heldout import check_heldout_split, heldout_draw
from case_agent.train_config import MAX_HELDOUT_STATES, TrainConfig
from craft_sim.data.dataset import PairData
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.split import TEST


@dataclass(frozen=True)
class PlanAlignmentCommand:
    """How close g(U_0, U_N) is to g(R_0, R_T) (scripts/plan_alignment.py)"""

    checkpoint: Path  # the model
    data: str = "data/paper"  # its data (the test split's expert states)
    states: int | None = None  # held-out states (None: the run's --heldout-states)
    threads: int = 1
    out: Path | None = None  # also write the figures as JSON here


def main(argv: list[str] | None = None) -> int:
    cmd = tyro.cli(PlanAlignmentCommand, args=argv, prog="scripts/plan_alignment.py",
                   description=__doc__.splitlines()[0])
    if cmd.threads < 1 or (cmd.states is not None
                           and not 2 <= cmd.states <= MAX_HELDOUT_STATES):
        # (at least 2: its figures are distances between states)
        states = "the run's" if cmd.states is None else cmd.states
        print(f"error: --threads must be >= 1 and --states in 2..{MAX_HELDOUT_STATES}, got "
              f"{cmd.threads} and {states}", file=sys.stderr)
        return 2
    if (why := why_unwritable(cmd.out)) is not None:  # before the work, not after it
        print(f"error: --out {why}", file=sys.stderr)
        return 2
    torch.set_num_threads(cmd.threads)
    try:
        payload = load_checkpoint(cmd.checkpoint)
        model = model_from_checkpoint(payload, cmd.checkpoint).eval()
        check_heldout_split(cmd.data, payload, cmd.checkpoint)
        data = PairData(cmd.data, TEST)
        k = policy_defaults(payload, cmd.checkpoint).k
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    train_config = payload.get("train_config", {})
    states = cmd.states if cmd.states is not None else int(
        train_config.get("heldout_states", TrainConfig.heldout_states))
    if states < 2:  # the run's own, from a run of --heldout-states 1
        print(f"error: --states must be at least 2 (distances between states), got {states}",
              file=sys.stderr)
        return 2
    idx, batch = heldout_draw(data, states, k)
    pairs = idx["pair"]
    lists = np.unique(data.pair_tasks[pairs], axis=0, return_inverse=True)[1].reshape(-1)
    figures = {"checkpoint": str(cmd.checkpoint), "variant": model.config.variant,
               **plan_alignment(model, batch, pairs, lists)}
    # JSON has no NaN: a figure with nothing to take it of is null
    figures = {k: None if isinstance(v, float) and math.isnan(v) else v
               for k, v in figures.items()}
    for key, value in figures.items():
        print(f"{key}: {value:.4f}" if isinstance(value, float) else f"{key}: {value}")
    if cmd.out is not None:
        atomic_write_json(cmd.out, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
