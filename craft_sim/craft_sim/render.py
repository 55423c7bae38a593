"""The 33x30x3 cell-sprite observation (spec Part 1), in three equivalent forms:

- ``render_observation``: straightforward, from a World (the reference for tests);
- ``ObservationRenderer``: incremental, re-drawing only the cells a step touched;
- ``render_batch``: vectorized over many states given as per-cell type counts, used by
  the batched world and by the data reader (render on the fly from compact codes).
"""

from __future__ import annotations

import numpy as np

from .rules import NOTHING, RULES
from .world import COLS, N_CELLS, N_TYPES, ROWS, World

PX = RULES.cell_pixels
OBS_SHAPE = ((ROWS + 1) * PX, COLS * PX, 3)
STATUS_ROW = ROWS


def _sprite(name: str) -> np.ndarray:
    s = np.zeros((PX, PX, 3), dtype=np.int32)
    r, c = RULES.sprite_pixel[name]
    s[r, c] = RULES.sprite_rgb[name]
    return s


# SPRITES[t] for object types; AGENT_SPRITE for the agent.
SPRITES = np.stack([_sprite(name) for name in RULES.objects])
AGENT_SPRITE = _sprite("agent")


def cell_block(contents: tuple[int, ...], agent_here: bool, holding: int) -> np.ndarray:
    """The 3x3x3 uint8 block of one cell: sprites added, clipped at 255."""
    acc = np.zeros((PX, PX, 3), dtype=np.int32)
    for t in contents:
        acc += SPRITES[t]
    if agent_here:
        acc += AGENT_SPRITE
        if holding != NOTHING:
            acc += SPRITES[holding]
    return np.minimum(acc, 255).astype(np.uint8)


def _hunger_value(hunger: float) -> int:
    # The reference scales a float image by 255 and casts to uint8: truncation.
    return int(np.float64(hunger) * 255.0)


def draw_status(img: np.ndarray, hunger: float, holding: int) -> None:
    top = STATUS_ROW * PX
    img[top:top + PX, 0:PX] = 0
    img[top:top + PX, 0:PX, 2] = _hunger_value(hunger)
    img[top:top + PX, PX:2 * PX] = 255 if holding != NOTHING else 0


def render_observation(world: World) -> np.ndarray:
    img = np.zeros(OBS_SHAPE, dtype=np.uint8)
    for cell in range(N_CELLS):
        r, c = divmod(cell, COLS)
        img[r * PX:(r + 1) * PX, c * PX:(c + 1) * PX] = cell_block(
            world.cells[cell], cell == world.agent, world.holding)
    draw_status(img, world.hunger, world.holding)
    return img


class ObservationRenderer:
    """Keeps one observation up to date; blocks are cached per distinct cell content."""

    def __init__(self) -> None:
        self.image = np.zeros(OBS_SHAPE, dtype=np.uint8)
        self._cache: dict[tuple, np.ndarray] = {}
        self._status: tuple[float, int] | None = None

    def reset(self, world: World) -> np.ndarray:
        self.image[:] = 0
        for cell in range(N_CELLS):
            self.update_cell(world, cell)
        self._status = None
        self.update_status(world)
        return self.image

    def update_cell(self, world: World, cell: int) -> None:
        here = cell == world.agent
        key = (world.cells[cell], here, world.holding if here else NOTHING)
        block = self._cache.get(key)
        if block is None:
            block = self._cache[key] = cell_block(*key)
        r, c = divmod(cell, COLS)
        self.image[r * PX:(r + 1) * PX, c * PX:(c + 1) * PX] = block

    def update_status(self, world: World) -> None:
        status = (world.hunger, world.holding)
        if status != self._status:
            draw_status(self.image, world.hunger, world.holding)
            self._status = status


# One matrix for everything a cell can show: floor types, the agent, the held type.
# float32 so that the product goes through BLAS; every value is a small exact integer.
_SPRITE_MATRIX = np.concatenate([SPRITES.reshape(N_TYPES, -1), AGENT_SPRITE.reshape(1, -1),
                                 SPRITES.reshape(N_TYPES, -1)]).astype(np.float32)


def render_blocks(counts: np.ndarray, agent_here: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """Vectorized cell blocks. counts: (..., types) floor counts; agent_here: (...) bool;
    holding: (...) held type or NOTHING. Returns (..., 3, 3, 3) uint8."""
    lead = counts.shape[:-1]
    n = int(np.prod(lead))
    x = np.zeros((n, 2 * N_TYPES + 1), dtype=np.float32)
    x[:, :N_TYPES] = counts.reshape(n, N_TYPES)
    here = agent_here.reshape(n)
    x[:, N_TYPES] = here
    held = holding.reshape(n)
    carry = np.flatnonzero(here & (held != NOTHING))
    x[carry, N_TYPES + 1 + held[carry]] = 1.0
    acc = x @ _SPRITE_MATRIX
    np.minimum(acc, 255.0, out=acc)
    return acc.astype(np.uint8).reshape(*lead, PX, PX, 3)


def render_batch(counts: np.ndarray, agent: np.ndarray, holding: np.ndarray,
                 hunger: np.ndarray) -> np.ndarray:
    """Observations of B states: counts (B, cells, types), agent (B,) cell index,
    holding (B,), hunger (B,) in [0, 1]. Returns (B, 33, 30, 3) uint8."""
    hunger_px = (np.asarray(hunger, dtype=np.float64) * 255.0).astype(np.uint8)
    return render_batch_status(counts, agent, holding, hunger_px)


def render_batch_status(counts: np.ndarray, agent: np.ndarray, holding: np.ndarray,
                        hunger_px: np.ndarray) -> np.ndarray:
    """As render_batch, with hunger given as the status byte (255 * hunger, truncated)."""
    b = counts.shape[0]
    holding = np.asarray(holding)
    agent_here = np.arange(N_CELLS)[None, :] == np.asarray(agent)[:, None]
    held = np.broadcast_to(holding[:, None], (b, N_CELLS))
    blocks = render_blocks(counts, agent_here, held)  # (B, cells, 3, 3, 3)
    img = np.zeros((b,) + OBS_SHAPE, dtype=np.uint8)
    grid = blocks.reshape(b, ROWS, COLS, PX, PX, 3).transpose(0, 1, 3, 2, 4, 5)
    img[:, :ROWS * PX] = grid.reshape(b, ROWS * PX, COLS * PX, 3)
    top = STATUS_ROW * PX
    img[:, top:, 0:PX, 2] = np.asarray(hunger_px, dtype=np.uint8)[:, None, None]
    img[:, top:, PX:2 * PX] = np.where(holding != NOTHING, 255, 0).astype(
        np.uint8)[:, None, None, None]
    return img


def world_counts(world: World) -> np.ndarray:
    """(cells, types) floor counts of a World, for render_batch and the batched world."""
    counts = np.zeros((N_CELLS, N_TYPES), dtype=np.uint8)
    for cell, contents in enumerate(world.cells):
        for t in contents:
            counts[cell, t] += 1
    return counts
