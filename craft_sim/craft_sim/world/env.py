"""``CraftEnv``: the gymnasium API over one World (``CraftWorld-v0``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from .render import OBS_SHAPE, ObservationRenderer
from .rules import N_ACTIONS, RULES
from .reset import start_episode
from .tasks import is_success, parse_tasks, required_events
from .world import World


@dataclass(frozen=True)
class CraftConfig:
    """tasks: the list used when reset() names none (None: sample one of min..max skills).
    max_steps: a fixed step limit overriding the per-size limits of the rules."""

    tasks: tuple[str, ...] | None = None
    min_tasks: int = 2
    max_tasks: int = 8
    max_steps: int | None = None

    def __post_init__(self) -> None:
        if self.tasks is not None:
            object.__setattr__(self, "tasks", parse_tasks(self.tasks, "config.tasks"))
        for name in ("min_tasks", "max_tasks") + (("max_steps",) if self.max_steps is not None
                                                   else ()):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"config.{name} must be an integer, got {value!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"config.max_steps must be >= 1, got {self.max_steps}")
        if not (1 <= self.min_tasks <= self.max_tasks):
            raise ValueError(f"config: need 1 <= min_tasks <= max_tasks, got "
                             f"{self.min_tasks}, {self.max_tasks}")

    def step_limit(self, n_tasks: int) -> int:
        return self.max_steps if self.max_steps is not None else RULES.step_limit(n_tasks)


def check_action(action: Any) -> int:
    """An action as a plain int, or ValueError naming what is wrong with it."""
    if isinstance(action, np.ndarray) and action.shape == ():
        action = action.item()
    if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
        raise ValueError(f"action must be an integer in 0..{N_ACTIONS - 1}, got "
                         f"{action!r} of type {type(action).__name__}")
    if not 0 <= action < N_ACTIONS:
        raise ValueError(f"action must be in 0..{N_ACTIONS - 1}, got {int(action)}")
    return int(action)


class CraftEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, config: CraftConfig | None = None, render_mode: str | None = None,
                 **overrides: Any) -> None:
        if config is None:
            config = CraftConfig(**overrides)
        elif overrides:
            raise ValueError("pass either config or keyword overrides, not both")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or "
                             f"None, got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, OBS_SHAPE, dtype=np.uint8)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._renderer = ObservationRenderer()
        self.world: World | None = None
        self.tasks: tuple[str, ...] = ()
        self._required = np.zeros(len(RULES.events), dtype=np.int64)
        self.steps = 0
        self.step_limit = 0
        self.success = False

    # --- gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.world, tasks = start_episode(self.np_random, self.config, options)
        self.tasks = tasks
        self._required = required_events(tasks)
        self.steps = 0
        self.step_limit = self.config.step_limit(len(tasks))
        self.success = is_success(self.world.events, self._required)
        obs = self._renderer.reset(self.world).copy()
        return obs, self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.world is None:
            raise RuntimeError("CraftEnv.step() called before reset()")
        a = check_action(action)
        world = self.world
        before = world.agent
        touched = world.step(a)
        renderer = self._renderer
        renderer.update_cell(world, before)
        if touched >= 0 and touched != before:
            renderer.update_cell(world, touched)
        renderer.update_status(world)
        self.steps += 1
        reward = 0.0
        if not self.success and is_success(world.events, self._required):
            self.success = True
            reward = 1.0
        truncated = not self.success and self.steps >= self.step_limit
        return renderer.image.copy(), reward, self.success, truncated, self._info()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from .human_view import draw_world  # OpenCV is only needed for the human view

        if self.world is None:
            raise RuntimeError("CraftEnv.render() called before reset()")
        return draw_world(self.world, self.tasks, self.steps, self.success)

    # --- extras --------------------------------------------------------------------
    def layout(self) -> dict[str, Any]:
        """The current state in the layout JSON schema."""
        if self.world is None:
            raise RuntimeError("CraftEnv.layout() called before reset()")
        return self.world.to_layout()

    def _info(self) -> dict[str, Any]:
        return {
            "events": dict(zip(RULES.events, self.world.events)),
            "tasks": list(self.tasks),
            "success": self.success,
            "step": self.steps,
        }
