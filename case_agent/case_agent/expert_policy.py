"""The expert teacher behind the policy interface (case_agent.policy.Policy), without torch.

PRIVILEGED: ``ExpertPolicy`` does not look at the images. It plans with craft_sim.oneshot.expert
from the world state of each episode (``needs_state``: the simulator's ``craft/state`` in
the policy node, as the dict of ``craft_sim.ros.plumbing.convert.state_from_msg``; the vectorised
environment's worlds in batch evaluation), keeps its plan while the state is the one the
plan predicted and plans again when it is not; its waypoint (for recording) uses the
expert length N: I = waypoint_index(t, N, T, k).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from craft_sim.oneshot.expert import ExpertFailure, Unsolvable, solve
from craft_sim.world.rules import RULES
from craft_sim.world.tasks import remaining_tasks
from craft_sim.oneshot.waypoint import waypoint_index
from craft_sim.world.world import World

from .policy import Policy, State


class ExpertPolicy(Policy):
    needs_state = True
    FALLBACK_ACTION = 0  # when the state cannot be solved (only after a bad action)

    def __init__(self, k: int = 4) -> None:
        """k: the lookahead of the waypoint it reports (it plans without one)."""
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        self.k = int(k)
        self.plans = 0
        self.failures = 0
        self._problems: list[str] = []
        self._started = False
        self.N = self.T = np.zeros(0, dtype=np.int64)

    def prepare(self, goals: np.ndarray, references: Sequence[np.ndarray],
                expert_lengths: np.ndarray | None = None,
                sample_seed: int | None = None) -> None:
        """The episodes' reference lengths T and PRIVILEGED expert lengths N (for the
        waypoint it reports); it plans from the states in act. Nothing is sampled."""
        if expert_lengths is None or len(expert_lengths) != len(references):
            raise ValueError("the expert's waypoint needs the expert lengths N, one each")
        self.T = np.array([len(r) - 1 for r in references], dtype=np.int64)
        self.N = np.maximum(np.asarray(expert_lengths, dtype=np.int64), 1)
        self._plan: list[list[int]] = [[] for _ in references]
        self._expect: list[dict | None] = [None] * len(references)
        self._started = False

    def start(self, first_obs: np.ndarray) -> None:
        if len(first_obs) != len(self.T):
            raise ValueError(f"start: {len(first_obs)} frames for {len(self.T)} prepared "
                             "episodes")
        self._started = True

    def act(self, obs: np.ndarray, t: np.ndarray | int, rows: np.ndarray | None = None,
            states: Sequence[State] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The planned actions of the episodes `rows` from their PRIVILEGED `states` (one
        each: layout, tasks, events, step), and the waypoint index waypoint_index(t, N, T,
        k) of each."""
        if not self._started:
            raise RuntimeError("ExpertPolicy: call begin() (or prepare() and start()) first")
        rows = np.arange(len(self.T)) if rows is None else np.asarray(rows)
        if states is None or len(states) != len(rows):
            raise ValueError("the expert plans from the world state: give one per row")
        actions = np.array([self._act_one(int(r), s) for r, s in zip(rows, states)],
                           dtype=np.int64)
        t = np.broadcast_to(np.asarray(t, dtype=np.int64), rows.shape)
        return actions, np.asarray(waypoint_index(t, self.N[rows], self.T[rows], self.k),
                                   dtype=np.int64)

    def _act_one(self, row: int, state: Mapping) -> int:
        layout = state["layout"]
        plan = self._plan[row]
        if not (plan and self._expect[row] == layout):
            plan.clear()
            left = remaining_tasks(state["tasks"], [state["events"][e] for e in RULES.events])
            if left:
                try:
                    plan.extend(solve(World.from_layout(layout), left).actions)
                    self.plans += 1
                except (Unsolvable, ExpertFailure) as e:
                    self.failures += 1
                    self._problems.append(f"expert cannot solve {list(left)} from step "
                                          f"{state['step']}: {e}")
        action = plan.pop(0) if plan else self.FALLBACK_ACTION
        # The state this action should lead to: the plan is kept while the states match.
        world = World.from_layout(layout)
        world.step(action)
        self._expect[row] = world.to_layout() if plan else None
        return action

    def n_estimate(self, row: int = 0) -> int:
        return int(self.N[row])  # PRIVILEGED: the expert length

    def problems(self) -> list[str]:
        out, self._problems = self._problems, []
        return out
