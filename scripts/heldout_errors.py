#!/usr/bin/env python3
"""What the held-out per-step errors are: for each expert state of the held-out sample
(case_agent.heldout, the states TensorBoard's heldout/accuracy is measured on) where the
model's argmax action differs from the expert's, replan with the expert after each of the
two actions and compare how many steps the rest of the list then takes.

An error is *as good* when the model's action leaves no longer a plan than the expert's
own (the expert's label is one of several equally short ways on: a tie that the expert's
fixed search order breaks, not anything a person sees in the image), *worse by n* when
the rest takes n more steps, *fatal* when the list can no longer be done. So "accuracy
counting ties" is the figure a perfect imitator of the expert's choices among equals
would not need to reach.

Before that, every held-out state's label is checked against the expert replanned from
that state alone (its world and the tasks left): where the two agree on (nearly) every
state, the labels are a function of the world and the tasks left (the most a policy that
knew both could reach is that share; the network must also infer the tasks left from its
images); where they disagree, the demo's earlier plan shows through and caps the accuracy.

    python scripts/heldout_errors.py --checkpoint case_agent/checkpoints/default.pt
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

from case_agent.checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from case_agent.heldout import argmax_actions, check_heldout_split, heldout_draw
from case_agent.train_config import MAX_HELDOUT_STATES
from craft_sim.data.dataset import PairData
from craft_sim.data.replay import demo_world
from craft_sim.files import atomic_write_json, why_unwritable
from craft_sim.oneshot.perturbed_demos import plan_rest
from craft_sim.world.rules import RULES
from craft_sim.oneshot.split import TEST
from craft_sim.world.world import World


@dataclass(frozen=True)
class HeldOutErrorsCommand:
    """What the held-out per-step errors are (scripts/heldout_errors.py)"""

    checkpoint: Path  # the model
    data: str = "data/paper"  # its data (the test split's expert states)
    states: int = 4096  # as train.py's --heldout-states
    threads: int = 1
    out: Path | None = None  # also write the figures as JSON here


def rest_length(start: World, now: World, tasks: tuple[str, ...], action: int) -> float:
    """Steps the expert needs for the rest of the list after `action` (inf: not doable)."""
    w = now.copy()
    w.step(action)
    plan = plan_rest(start, w, tasks)
    return float("inf") if plan is None else float(len(plan))


def replanned_action(start: World, now: World, tasks: tuple[str, ...]) -> int | None:
    """The first action of the expert replanned from `now` for the tasks left (None when
    nothing is left or it cannot plan: never so at a recorded expert state)."""
    plan = plan_rest(start, now, tasks)
    return None if plan is None or len(plan) == 0 else int(plan[0])


def main(argv: list[str] | None = None) -> int:
    cmd = tyro.cli(HeldOutErrorsCommand, args=argv, prog="scripts/heldout_errors.py",
                   description=__doc__.splitlines()[0])
    if cmd.threads < 1 or not 1 <= cmd.states <= MAX_HELDOUT_STATES:
        print(f"error: --threads must be >= 1 and --states in 1..{MAX_HELDOUT_STATES}, got "
              f"{cmd.threads} and {cmd.states}", file=sys.stderr)
        return 2
    if (why := why_unwritable(cmd.out)) is not None:  # before the work, not after it
        print(f"error: --out {why}", file=sys.stderr)
        return 2
    torch.set_num_threads(cmd.threads)
    try:
        payload = load_checkpoint(cmd.checkpoint)
        model = model_from_checkpoint(payload, cmd.checkpoint).eval()
        k = policy_defaults(payload, cmd.checkpoint).k
        check_heldout_split(cmd.data, payload, cmd.checkpoint)
        data = PairData(cmd.data, TEST)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    idx, batch = heldout_draw(data, cmd.states, k)  # the very states of HeldOutStates
    predicted = argmax_actions(model, batch)
    wrong = np.flatnonzero(predicted != batch["action"])
    replanned_same = 0
    kinds: Counter = Counter()
    confusions: Counter = Counter()
    for i in range(len(batch["action"])):  # each state's demo replayed once for both checks
        pair, t = int(idx["pair"][i]), int(idx["t"][i])
        tasks = data.tasks(pair)
        start, now = demo_world(data, 2 * pair, t)
        label, mine = int(batch["action"][i]), int(predicted[i])
        replanned_same += replanned_action(start, now, tasks) == label
        if mine == label:
            continue
        want = rest_length(start, now, tasks, label)
        got = rest_length(start, now, tasks, mine)
        if got == float("inf"):
            kinds["fatal"] += 1
        elif got <= want:
            kinds["as good"] += 1
        else:
            kinds[f"worse by {min(int(got - want), 4)}{'+' if got - want >= 4 else ''}"] += 1
        confusions[(RULES.actions[label], RULES.actions[mine])] += 1
    n = cmd.states
    accuracy = 1 - len(wrong) / n
    figures = {
        "checkpoint": str(cmd.checkpoint), "states": n, "accuracy": accuracy,
        "errors": len(wrong), "kinds": dict(kinds),
        "accuracy_counting_ties": accuracy + kinds["as good"] / n,
        "labels_replanned_same": replanned_same / n,
        "confusions": {f"{a}->{b}": c for (a, b), c in confusions.most_common(8)},
    }
    print(f"held-out states: {n}; the expert replanned from the state itself gives the "
          f"label in {replanned_same} of them ({replanned_same / n:.4f})")
    print(f"argmax accuracy {accuracy:.4f} ({len(wrong)} errors)")
    for kind, count in sorted(kinds.items()):
        print(f"  {kind}: {count} ({count / n:.4f} of all states)")
    print(f"accuracy counting ties: {figures['accuracy_counting_ties']:.4f}")
    print("most common (expert -> model): " + ", ".join(
        f"{k}: {v}" for k, v in figures["confusions"].items()))
    if cmd.out is not None:
        atomic_write_json(cmd.out, figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
