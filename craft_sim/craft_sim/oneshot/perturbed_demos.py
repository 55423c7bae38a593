"""Expert demonstrations with perturbed actions (DART, Laskey et al. 2017): recovery data
for behaviour cloning.

Now and then (probability ``noise`` per step) the expert executes a random action instead
of its own, then replans from wherever that led. Every recorded frame keeps the label the
expert would have given there, so the learner sees off-path states with their way back.
The two pitfalls of relabelling a learner's states are avoided by construction:
- a perturbation that would make the rest of the list unsolvable (or that the planner
  cannot recover from) is never executed: that state is dropped and counted, and the
  expert's own action is taken instead;
- the demonstration ends where the expert actually finishes, so the goal image taken from
  its last frame is the end state its labels lead to (no other tree, no other house cell).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .demos import Demo, record
from .expert import ExpertFailure, Unsolvable, solve
from ..world.rules import N_ACTIONS
from ..world.tasks import remaining_tasks
from ..world.world import World


@dataclass(frozen=True)
class PerturbedDemo:
    demo: Demo  # the frames of what was executed; demo.actions are the expert's labels
    executed: np.ndarray  # (T,) uint8: the actions actually taken
    perturbed: int  # steps where a random action was executed
    refused: int  # perturbations not executed because they left the list unsolvable


def events_since(start: World, now: World) -> list[int]:
    """Event counts of `now` since `start` (RULES.events order)."""
    return [n - s for n, s in zip(now.events, start.events)]


def plan_rest(start: World, now: World, tasks: Sequence[str]) -> np.ndarray | None:
    """The expert's plan from `now` for what is left of `tasks` (begun at `start`): an
    empty plan when nothing is left, None when the rest can no longer be done (or the
    planner cannot find it)."""
    left = remaining_tasks(tasks, events_since(start, now))
    if not left:
        return np.zeros(0, dtype=np.uint8)
    try:
        return np.asarray(solve(now, left).actions, dtype=np.uint8)
    except (Unsolvable, ExpertFailure):
        return None


def perturbed_demo(rng: np.random.Generator, world: World, tasks: Sequence[str],
                   noise: float, max_steps: int = 2000) -> PerturbedDemo:
    """A demonstration of `tasks` from `world` (not modified) in which each step executes a
    uniformly random action with probability `noise`. Raises Unsolvable / ExpertFailure
    only where the clean expert would (the start state itself)."""
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be a probability in [0, 1], got {noise}")
    w = world.copy()
    plan = solve(w, tasks).actions
    at = 0  # the next action of `plan`
    labels: list[int] = []
    executed: list[int] = []
    perturbed = refused = 0
    while at < len(plan):
        if len(labels) >= max_steps:
            raise ExpertFailure(f"perturbed demo of {list(tasks)} exceeded {max_steps} steps")
        label = int(plan[at])
        action = label
        # Draw both numbers every step so the stream does not depend on the planner.
        if rng.random() < noise:
            action = int(rng.integers(0, N_ACTIONS))
        else:
            rng.integers(0, N_ACTIONS)
        if action != label:
            trial = w.copy()
            trial.step(action)
            new_plan = plan_rest(world, trial, tasks)
            if new_plan is None:
                refused += 1
                action = label
            else:
                labels.append(label)
                executed.append(action)
                perturbed += 1
                w, plan, at = trial, new_plan, 0
                continue
        labels.append(label)
        executed.append(action)
        w.step(action)
        at += 1
    demo = record(world, tasks, executed)
    demo.actions = np.asarray(labels, dtype=np.uint8)
    return PerturbedDemo(demo, np.asarray(executed, dtype=np.uint8), perturbed, refused)
