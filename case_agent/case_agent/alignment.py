"""How close a model's embedding of the agent's own task, g(U_0, U_N), is to its embedding
of the reference's, g(R_0, R_T), on held-out expert states (case_agent.heldout): the
figure that decides whether CPV's "goal guidance" (the reference replaced by the episode's
own goal at test time, paper section 4) can change what the policy does. L_P (paper, Eq. 4)
trains exactly this closeness; a model trained without it may or may not learn it.

Distances are Euclidean, between the embeddings of one state's pair (same task list, two
maps: "same pair"), of two pairs with the same multiset ("same list") and of pairs with
different multisets ("other lists"). "Nearest reference is of the same list" is the share
of states whose g(U_0, U_N) is closest to a g(R_0, R_T) of its own multiset among all the
sample's references. For CPV models, the per-step accuracy (argmax = the expert's action)
with each plan source and how often the two argmax actions agree."""

from __future__ import annotations

import numpy as np
import torch

from .heldout import argmax_actions
from .model import CaseModel, to_input


@torch.no_grad()
def pair_embeddings(model: CaseModel, first: np.ndarray, second: np.ndarray,
                    chunk: int = 512) -> torch.Tensor:
    """g over pairs of uint8 frames (B, 33, 30, 3), fp32 (B, embed)."""
    out = [model.encode_pairs(to_input(torch.from_numpy(first[lo:lo + chunk])),
                              to_input(torch.from_numpy(second[lo:lo + chunk]))).float()
           for lo in range(0, len(first), chunk)]
    return torch.cat(out)


def _median(x: torch.Tensor) -> float:
    """NaN when there is nothing to take it of (e.g. a sample of one task list)."""
    return float(x.median()) if x.numel() else float("nan")


def plan_alignment(model: CaseModel, batch: dict[str, np.ndarray], pairs: np.ndarray,
                   lists: np.ndarray) -> dict[str, float]:
    """The figures of this module's docstring over the states of `batch` (PairData.batch,
    one entry per state): state i is of pair `pairs[i]`, whose multiset is `lists[i]`
    (equal ids, equal multisets)."""
    pairs, lists = np.asarray(pairs), np.asarray(lists)
    if not len(pairs) == len(lists) == len(batch["action"]):
        raise ValueError(f"{len(pairs)} pair ids and {len(lists)} list ids for "
                         f"{len(batch['action'])} states")
    goal = pair_embeddings(model, batch["U0"], batch["UN"])
    ref = pair_embeddings(model, batch["R0"], batch["RT"])
    # d[i, j] = |g(U_0, U_N)_i - g(R_0, R_T)_j|, computed directly: cdist's matrix-product
    # shortcut loses the small distances this is about
    d = torch.cdist(goal, ref, compute_mode="donot_use_mm_for_euclid_dist")
    ids = torch.from_numpy(lists)
    same_list = ids[:, None] == ids[None, :]
    pair_ids = torch.from_numpy(pairs)
    same_pair = pair_ids[:, None] == pair_ids[None, :]
    own = d.diagonal()
    nearest = d.argmin(1)
    figures = {
        "states": len(lists),
        "goal_norm_median": _median(goal.norm(dim=1)),
        "distance_same_pair_median": _median(own),
        "distance_same_list_median": _median(d[same_list & ~same_pair]),
        "distance_other_lists_median": _median(d[~same_list]),
        "nearest_reference_same_list": float(same_list[torch.arange(len(lists)), nearest]
                                             .float().mean()),
    }
    other = figures["distance_other_lists_median"]
    figures["same_pair_over_other_lists"] = (figures["distance_same_pair_median"] / other
                                             if other > 0 else float("nan"))
    if model.config.is_cpv:
        labels = batch["action"]
        with_reference = argmax_actions(model, batch)
        with_goal = argmax_actions(model, {**batch, "R0": batch["U0"], "RT": batch["UN"]})
        figures.update(accuracy_reference=float((with_reference == labels).mean()),
                       accuracy_goal=float((with_goal == labels).mean()),
                       argmax_agreement=float((with_reference == with_goal).mean()))
    return figures
