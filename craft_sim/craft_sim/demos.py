"""Expert demonstrations as compact per-frame codes, and rendering them back.

A frame is stored as 100 cell codes (0 = empty, 1 + type = one floor object), the
agent's cell, the held type + 1 (0 = nothing) and the hunger byte of the status row
(255 * hunger, truncated as the observation does). That is 103 bytes instead of the
2,970 of an observation; ``render_frames`` turns codes back into observations that equal
the env's (tests/test_demos.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .expert import ExpertFailure, Unsolvable, solve
from .render import AGENT_SPRITE, OBS_SHAPE, PX, SPRITES
from .world import COLS, N_CELLS, ROWS, World, sample_world

MAX_MAP_TRIES = 1000


@dataclass
class Demo:
    tasks: tuple[str, ...]
    codes: np.ndarray  # (T+1, cells) uint8
    agent: np.ndarray  # (T+1,) uint8
    holding: np.ndarray  # (T+1,) uint8, held type + 1
    hunger: np.ndarray  # (T+1,) uint8
    actions: np.ndarray  # (T,) uint8

    @property
    def length(self) -> int:
        return len(self.actions)


def cell_codes(world: World) -> np.ndarray:
    codes = np.zeros(N_CELLS, dtype=np.uint8)
    for cell, contents in enumerate(world.cells):
        if len(contents) > 1:
            raise ValueError(f"cell {divmod(cell, 10)} holds {len(contents)} floor objects; "
                             "the compact code stores at most one")
        if contents:
            codes[cell] = contents[0] + 1
    return codes


def _hunger_byte(hunger: float) -> int:
    return int(np.float64(hunger) * 255.0)


def record(world: World, tasks: Sequence[str], actions: Sequence[int]) -> Demo:
    """Replay `actions` from `world` (not modified) and record every frame."""
    w = world.copy()
    n = len(actions)
    codes = np.empty((n + 1, N_CELLS), dtype=np.uint8)
    agent = np.empty(n + 1, dtype=np.uint8)
    holding = np.empty(n + 1, dtype=np.uint8)
    hunger = np.empty(n + 1, dtype=np.uint8)
    current = cell_codes(w)
    for i in range(n + 1):
        codes[i] = current
        agent[i] = w.agent
        holding[i] = w.holding + 1
        hunger[i] = _hunger_byte(w.hunger)
        if i == n:
            break
        before = w.agent
        touched = w.step(int(actions[i]))
        for cell in (before, touched):  # only these two cells can change
            if cell >= 0:
                contents = w.cells[cell]
                if len(contents) > 1:
                    raise ValueError(f"step {i}: cell {divmod(cell, 10)} holds "
                                     f"{len(contents)} floor objects")
                current[cell] = contents[0] + 1 if contents else 0
    return Demo(tuple(sorted(tasks)), codes, agent, holding, hunger,
                np.asarray(actions, dtype=np.uint8))


def expert_demo(rng: np.random.Generator, tasks: Sequence[str]) -> tuple[Demo, int]:
    """A demo of `tasks` on a fresh random map; unsolvable maps are resampled.
    Returns the demo and the number of unsolvable maps seen first."""
    unsolvable = 0
    for _ in range(MAX_MAP_TRIES):
        world = sample_world(rng, tasks)
        try:
            plan = solve(world, tasks)
        except Unsolvable:
            unsolvable += 1
            continue
        return record(world, tasks, plan.actions), unsolvable
    raise ExpertFailure(f"no solvable map for {list(tasks)} in {MAX_MAP_TRIES} tries")


# Code -> 3x3x3 block of a cell without the agent (a code is at most one object).
_CODE_BLOCKS = np.concatenate([np.zeros((1, PX, PX, 3), np.int32), SPRITES]).astype(np.uint8)


def render_frames(codes: np.ndarray, agent: np.ndarray, holding: np.ndarray,
                  hunger: np.ndarray) -> np.ndarray:
    """Observations (n, 33, 30, 3) of n coded frames (equal to render_batch's; a lookup
    per cell, then the agent's cell drawn on top)."""
    n = len(codes)
    agent = agent.astype(np.int64)
    blocks = _CODE_BLOCKS[codes]  # (n, cells, 3, 3, 3)
    rows = np.arange(n)
    held = holding.astype(np.int64) - 1
    here = _CODE_BLOCKS[codes[rows, agent]].astype(np.int32) + AGENT_SPRITE
    carry = held >= 0
    here[carry] += SPRITES[held[carry]]
    blocks[rows, agent] = np.minimum(here, 255).astype(np.uint8)
    img = np.zeros((n,) + OBS_SHAPE, dtype=np.uint8)
    grid = blocks.reshape(n, ROWS, COLS, PX, PX, 3).transpose(0, 1, 3, 2, 4, 5)
    img[:, :ROWS * PX] = grid.reshape(n, ROWS * PX, COLS * PX, 3)
    top = ROWS * PX
    img[:, top:, 0:PX, 2] = hunger.astype(np.uint8)[:, None, None]
    img[:, top:, PX:2 * PX] = np.where(carry, 255, 0).astype(np.uint8)[:, None, None, None]
    return img
