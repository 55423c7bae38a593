"""How an env episode starts: the one place that turns (rng, config, options) into a world
and a task list, shared by CraftEnv and VecCraftEnv so that both draw the same episodes.

A plain env reset (spec Part 1) takes any drawn map, solvable or not. The one-shot episode
(a solvable map, its goal image and a reference in another map) is built by
``craft_sim.oneshot.episode``, which hands its map to the env as the ``layout`` option."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .tasks import parse_tasks, sample_tasks
from .world import World, sample_world


def start_episode(rng: np.random.Generator, config: Any,
                  options: Mapping[str, Any] | None) -> tuple[World, tuple[str, ...]]:
    options = dict(options or {})
    unknown = set(options) - {"tasks", "layout"}
    if unknown:
        raise ValueError(f"reset options: unknown keys {sorted(unknown)}; "
                         "expected 'tasks' and/or 'layout'")
    if options.get("tasks") is not None:
        tasks = parse_tasks(options["tasks"], "options.tasks")
    elif config.tasks is not None:
        tasks = config.tasks
    else:
        size = int(rng.integers(config.min_tasks, config.max_tasks + 1))
        tasks = sample_tasks(rng, size)
    if options.get("layout") is not None:
        world = World.from_layout(options["layout"])
    else:
        world = sample_world(rng, tasks)
    return world, tasks
