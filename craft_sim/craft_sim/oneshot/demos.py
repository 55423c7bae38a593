"""Expert demonstrations as compact per-frame codes.

A frame is stored as 100 cell codes (0 = empty, 1 + type = one floor object), the
agent's cell, the held code (0 = nothing, 1 + type) and the hunger byte of the status row
(``render.hunger_byte``). That is 103 bytes instead of the 2,970 of an observation;
``craft_sim.world.render.render_frames`` (the renderer) turns codes back into observations
that equal the env's (tests/test_dataset.py, test_sim_render.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..world.render import hunger_byte
from ..world.world import N_CELLS, World

__all__ = ["Demo", "cell_codes", "record"]


@dataclass
class Demo:
    tasks: tuple[str, ...]
    codes: np.ndarray  # (T+1, cells) uint8
    agent: np.ndarray  # (T+1,) uint8
    # (T+1,) uint8: the held code, 0 = nothing or 1 + type (World.holding + 1); the name is
    # the chunk key of the data format.
    holding: np.ndarray
    hunger: np.ndarray  # (T+1,) uint8: the hunger byte (render.hunger_byte)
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
        hunger[i] = hunger_byte(w.hunger)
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
