#!/usr/bin/env python3
"""What the held-out per-step accuracy depends on, on the very states of TensorBoard's
heldout/accuracy (case_agent.heldout):

- the reference's order: the states where the subtask the reference is on at the agent's
  progress p (the next event of R at or after p, p / T = t / N) is the one the agent's own
  expert is on (the next event of U at or after t), against the states where it is not.
  If accuracy is about the same on both, the reference's order of subtasks is not what
  limits the imitation;
- the seed: with several checkpoints, the states that all of them get wrong (1 minus that
  is the accuracy of an oracle that picks, per state, a model that is right: the most that
  choosing among their answers can give) and the accuracy of their ensemble (the argmax of
  the mean of their log-probabilities, which may also be right where all are wrong);
- the waypoint (`--lookaheads`): each model's accuracy on the same (pair, t) with the
  reference waypoint R_I at other lookaheads, I = min(p + k, T), and that of the mean of
  its log-probabilities over those k (a per-state average over the waypoint choice, the
  cheapest ensemble one model has). If accuracy hardly moves with k, the waypoint's
  position is not what limits the imitation;
- fit against generalization (`--train-data`): each model's accuracy on as many states,
  drawn the same way, of the *training* split of each given data folder: the model's own
  training data (how well it fits what it learned from) or a folder made with another
  seed (new maps of training lists). If these figures and the held-out one are close, the
  model is not short of data or of generalization but of fit: capacity or optimization.

    python scripts/heldout_breakdown.py --checkpoints case_agent/checkpoints/default.pt \
        runs/agent/case_ci_w128_dart10_s0/model.pt
    python scripts/heldout_breakdown.py --checkpoints case_agent/checkpoints/default.pt \
        --lookaheads 1 2 3 4 5 6 7 8
    python scripts/heldout_breakdown.py --checkpoints case_agent/checkpoints/default.pt \
        --train-data data/paper data/fresh_s7
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from case_agent.heldout import (argmax_actions, batch_logits, check_heldout_split,
                                heldout_draw)
from case_agent.network_policy import ensemble_logits
from case_agent.train_config import MAX_HELDOUT_STATES
from craft_sim.data.dataset import PairData
from craft_sim.data.replay import demo_events, next_event
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.split import TEST, TRAIN
from craft_sim.oneshot.waypoint import progress_index


@dataclass(frozen=True)
class HeldOutBreakdownCommand:
    """What the held-out per-step accuracy depends on (scripts/heldout_breakdown.py)"""

    checkpoints: tuple[Path, ...]  # one or more models trained with the same k
    data: str = "data/paper"  # their data (the test split's expert states)
    states: int = 4096  # as train.py's --heldout-states
    threads: int = 1
    out: Path | None = None  # also write the figures as JSON here
    # also score each model with the waypoints at these lookaheads k (0..1024)
    lookaheads: tuple[int, ...] = ()
    # also score each model on states of these data folders' training splits
    train_data: tuple[str, ...] = ()


MAX_LOOKAHEAD = 1024  # far past any demo's length (I is clipped to T); in --help above


def same_subtask(data: PairData, idx: dict[str, np.ndarray]) -> np.ndarray:
    """Per held-out state: is the reference's next subtask at p the agent's expert's at t?"""
    cache: dict[int, np.ndarray] = {}

    def events(demo: int) -> np.ndarray:
        if demo not in cache:
            cache[demo] = demo_events(data, demo)
        return cache[demo]

    out = np.zeros(len(idx["t"]), dtype=bool)
    for i, (pair, t) in enumerate(zip(idx["pair"].tolist(), idx["t"].tolist())):
        mine, ref = events(2 * pair), events(2 * pair + 1)
        p = int(progress_index(t, len(mine), len(ref)))
        out[i] = next_event(mine, t) == next_event(ref, p)
    return out


def lookahead_scores(model: torch.nn.Module, at_k: dict[int, dict[str, np.ndarray]],
                     label: torch.Tensor) -> dict:
    """One model's accuracy on the held-out batches of several lookaheads k (the same
    states, other waypoints), and that of the mean of its log-probabilities over them."""
    logits = {j: batch_logits(model, b) for j, b in at_k.items()}
    mean = ensemble_logits(list(logits.values()))
    return {"accuracy_by_lookahead": {j: float((x.argmax(1) == label).float().mean())
                                      for j, x in logits.items()},
            "accuracy_over_lookaheads": float((mean.argmax(1) == label).float().mean())}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.4f}"


def main(argv: list[str] | None = None) -> int:
    cmd = tyro.cli(HeldOutBreakdownCommand, args=argv, prog="scripts/heldout_breakdown.py",
                   description=__doc__.splitlines()[0])
    if not cmd.checkpoints or cmd.threads < 1 or not 1 <= cmd.states <= MAX_HELDOUT_STATES:
        print(f"error: give one checkpoint or more, --threads >= 1 and --states in "
              f"1..{MAX_HELDOUT_STATES} (got {len(cmd.checkpoints)} checkpoints, {cmd.threads} "
              f"and {cmd.states})", file=sys.stderr)
        return 2
    if bad := [k for k in cmd.lookaheads if not 0 <= k <= MAX_LOOKAHEAD]:
        print(f"error: --lookaheads must be in 0..{MAX_LOOKAHEAD}, got {bad}", file=sys.stderr)
        return 2
    if (why := why_unwritable(cmd.out)) is not None:  # before the work, not after it
        print(f"error: --out {why}", file=sys.stderr)
        return 2
    torch.set_num_threads(cmd.threads)
    try:
        payloads = [load_checkpoint(path) for path in cmd.checkpoints]
        ks = {policy_defaults(p, path).k for p, path in zip(payloads, cmd.checkpoints)}
        if len(ks) != 1:
            raise ValueError(f"the checkpoints were trained with different k ({sorted(ks)}); "
                             "their held-out states differ")
        for payload, path in zip(payloads, cmd.checkpoints):
            check_heldout_split(cmd.data, payload, path)
        data = PairData(cmd.data, TEST)
        fit = {}  # each folder once, however it is spelled
        for folder in cmd.train_data:
            if any(Path(folder).resolve() == Path(f).resolve() for f in fit):
                continue
            for payload, path in zip(payloads, cmd.checkpoints):
                try:
                    check_heldout_split(folder, payload, path)
                except ValueError as e:  # here its training split may hold held-out lists
                    raise ValueError(f"--train-data {folder}: its split is not the model's, "
                                     f"so its training lists may be ones the model never "
                                     f"trained on ({e})") from None
            fit[folder] = PairData(folder, TRAIN)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    k = ks.pop()
    idx, batch = heldout_draw(data, cmd.states, k)
    # The same (pair, t) at other lookaheads: the draw does not depend on k.
    at_k = {j: heldout_draw(data, cmd.states, j)[1] for j in dict.fromkeys(cmd.lookaheads)}
    label = torch.from_numpy(batch["action"])
    at_fit = {folder: heldout_draw(d, cmd.states, k)[1] for folder, d in fit.items()}
    same = same_subtask(data, idx)
    figures: dict = {"states": cmd.states, "same_subtask_share": float(same.mean()),
                     "models": []}
    print(f"held-out states: {cmd.states}; the reference is on the agent's expert's subtask "
          f"in {same.mean():.3f} of them")
    all_lp, wrong_by_all = [], np.ones(cmd.states, dtype=bool)
    for path, payload in zip(cmd.checkpoints, payloads):
        model = model_from_checkpoint(payload, path).eval()
        lp = torch.log_softmax(batch_logits(model, batch), dim=1)
        right = (lp.argmax(1) == label).numpy()
        all_lp.append(lp)
        wrong_by_all &= ~right
        row = {"checkpoint": str(path), "accuracy": float(right.mean()),
               "accuracy_same_subtask": float(right[same].mean()) if same.any() else None,
               "accuracy_other_subtask": float(right[~same].mean()) if (~same).any() else None}
        figures["models"].append(row)
        print(f"{path}: accuracy {row['accuracy']:.4f}; the reference on the same subtask "
              f"{_fmt(row['accuracy_same_subtask'])}, on another "
              f"{_fmt(row['accuracy_other_subtask'])}")
        if at_k:
            row.update(lookahead_scores(model, at_k, label))
            print(f"  its trained k = {k}; with the waypoint at k = "
                  + ", ".join(f"{j}: {a:.4f}" for j, a in row["accuracy_by_lookahead"].items())
                  + f"; the mean of its log-probabilities over them: "
                  f"{row['accuracy_over_lookaheads']:.4f}")
        if at_fit:
            row["accuracy_train_split"] = {
                folder: float((argmax_actions(model, b) == b["action"]).mean())
                for folder, b in at_fit.items()}
            print("  on training-split states of " + ", ".join(
                f"{folder}: {a:.4f}" for folder, a in row["accuracy_train_split"].items()))
    if len(all_lp) > 1:
        ensemble = (ensemble_logits(all_lp).argmax(1) == label).numpy()
        figures.update(ensemble_accuracy=float(ensemble.mean()),
                       wrong_by_all=float(wrong_by_all.mean()))
        print(f"ensemble of the {len(all_lp)} (mean log-probability): accuracy "
              f"{ensemble.mean():.4f}; all of them wrong on {wrong_by_all.mean():.4f} of the "
              f"states (an oracle picking a right one where there is one: "
              f"{1 - wrong_by_all.mean():.4f})")
    if cmd.out is not None:
        atomic_write_json(cmd.out, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
