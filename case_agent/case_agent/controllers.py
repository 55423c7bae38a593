"""What the policy node (``case_agent/ros/policy_node.py``) asks for an action, without ROS.

``ExpertController`` (expert / teacher mode) plans with craft_sim.expert from the
PRIVILEGED state the simulator publishes on ``craft/state`` (as the dict of
``craft_sim.ros.convert.state_from_msg``); it keeps its plan while the
state is the one the plan predicted and plans again when it is not. ``NetworkController``
(network mode) wraps ``case_agent.agent.Agent``, imported only when that mode is used; it
computes its waypoint itself, from the reference frames it was given at the start of the
episode, and returns the index it used with the action.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from craft_sim.expert import ExpertFailure, Unsolvable, solve
from craft_sim.rules import RULES
from craft_sim.world import World


def remaining_tasks(tasks: Sequence[str], events: Mapping[str, int]) -> tuple[str, ...]:
    """The skills of `tasks` not yet proven by the episode's event counts."""
    left = []
    for name, mult in sorted(Counter(tasks).items()):
        done = int(events[RULES.events[RULES.skills[name].event]])
        left.extend([name] * max(mult - done, 0))
    return tuple(left)


class ExpertController:
    FALLBACK_ACTION = 0  # when the state cannot be solved (only after a bad action)

    def __init__(self) -> None:
        self.plans = 0
        self.failures = 0
        self.reset()

    def reset(self) -> None:
        self._plan: list[int] = []
        self._expect: dict[str, Any] | None = None

    def act(self, state: Mapping[str, Any]) -> tuple[int, str]:
        """(action, problem): problem is "" or why the fallback action was taken."""
        layout = state["layout"]
        problem = ""
        if not (self._plan and self._expect == layout):
            self._plan = []
            world = World.from_layout(layout)
            left = remaining_tasks(state["tasks"], state["events"])
            if left:
                try:
                    self._plan = list(solve(world, left).actions)
                    self.plans += 1
                except (Unsolvable, ExpertFailure) as e:
                    self.failures += 1
                    problem = f"expert cannot solve {list(left)} from step {state['step']}: {e}"
        action = self._plan.pop(0) if self._plan else self.FALLBACK_ACTION
        world = World.from_layout(layout)
        world.step(action)
        self._expect = world.to_layout() if self._plan else None
        return action, problem


class NetworkController:
    """The trained CASE agent (case_agent.agent.Agent) behind the policy node."""

    def __init__(self, checkpoint: str | Path, k: int | None, progress: str | None,
                 greedy: bool, threads: int = 1) -> None:
        """k, progress: None for the checkpoint's own (Agent.from_checkpoint). threads:
        torch intra-op threads (0: torch's default, one per core). One is the default: a
        batch of one gains nothing from more, and on a busy machine more threads make each
        step much slower (they wait for each other)."""
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(
                f"network mode needs a checkpoint, and {path} does not exist (train one with "
                "scripts/train.py, or pass -p checkpoint:=PATH, or use -p mode:=expert)")
        import torch  # torch and the model only in this mode

        from case_agent.agent import Agent

        if threads > 0:
            torch.set_num_threads(threads)
        self.agent = Agent.from_checkpoint(path, k=k, progress=progress, greedy=greedy)
        self.k = self.agent.k

    def begin(self, first_obs: np.ndarray, goal_image: np.ndarray,
              reference_frames: np.ndarray, expert_length: int,
              sample_seed: int | None = None) -> None:
        """prepare, then start."""
        self.prepare(goal_image, reference_frames, expert_length, sample_seed)
        self.start(first_obs)

    def prepare(self, goal_image: np.ndarray, reference_frames: np.ndarray,
                expert_length: int, sample_seed: int | None = None) -> None:
        """An episode's reference and goal, before its first observation (Agent's
        prepare_episode); sample_seed: the sampler restarts from it."""
        # expert_length is PRIVILEGED: the agent uses it only in its 'oracle' mode.
        self.agent.prepare_episode(goal_image, reference_frames, expert_length=expert_length,
                                   sample_seed=sample_seed)

    def start(self, first_obs: np.ndarray) -> None:
        """The prepared episode's first observation."""
        self.agent.start_episode(first_obs)

    @property
    def progress(self) -> str:
        return self.agent.progress

    def n_estimate(self, t: int) -> int:
        """The N of the waypoint rule p = round(t * T / N): the PRIVILEGED expert length in
        'oracle' mode, T in 'reference' mode; 0 in 'latent' mode, which uses no N."""
        if self.agent.progress == "latent":
            return 0
        return max(int(self.agent.n_estimate(t)), 1)

    def act(self, obs: np.ndarray, t: int) -> tuple[int, int | None]:
        """(action, waypoint index I it used; None for a CPV model, which has none)."""
        return self.agent.act_and_waypoint(obs, t)
