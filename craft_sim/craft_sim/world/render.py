"""The 33x30x3 cell-sprite observation (spec Part 1): one renderer and its parts.

Each part of the image has one home here:

- ``hunger_byte``: the status row's hunger value (255 * hunger, truncated);
- ``cell_blocks``: the 3x3x3 blocks of cells from their contents (sprites added, clipped
  at 255): the only place sprites are composed;
- ``draw_status``: the status row (hunger block, holding block);
- ``render_frames``: *the* renderer, batched, from cell codes (0 = empty, 1 + type per
  cell; the agent's cell; the held code, 0 = nothing, 1 + type; the hunger byte): what
  the data stores and what every other path is tested equal to.

Two front doors lead to it: ``render_batch`` (per-cell type counts, as the batched world
keeps them) and ``render_observation`` (a World). Both go through ``render_frames`` and
redraw with ``cell_blocks`` only the cells a code cannot hold (two floor objects, which
hand-made layouts allow). ``ObservationRenderer`` is the incremental optimisation behind
it for one env (re-drawing only the cells a step touched), tested equal to it
(tests/test_render_incremental.py).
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


def hunger_byte(hunger: float | np.ndarray) -> np.uint8 | np.ndarray:
    """The status row's hunger value of one hunger or an array of them, as uint8."""
    # The reference scales a float image by 255 and casts to uint8: truncation.
    return (np.asarray(hunger, dtype=np.float64) * 255.0).astype(np.uint8)


# --- cell blocks -------------------------------------------------------------------------
# One matrix for everything a cell can show: floor types, the agent, the held type.
# float32 so that the product goes through BLAS; every value is a small exact integer.
_SPRITE_MATRIX = np.concatenate([SPRITES.reshape(N_TYPES, -1), AGENT_SPRITE.reshape(1, -1),
                                 SPRITES.reshape(N_TYPES, -1)]).astype(np.float32)


def cell_blocks(counts: np.ndarray, agent_here: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """Blocks of cells. counts: (..., types) floor counts; agent_here: (...) bool;
    holding: (...) held type or NOTHING (drawn only where the agent is). Returns
    (..., 3, 3, 3) uint8: the sprites of everything in the cell added, clipped at 255."""
    lead = counts.shape[:-1]
    n = int(np.prod(lead))
    x = np.zeros((n, 2 * N_TYPES + 1), dtype=np.float32)
    x[:, :N_TYPES] = counts.reshape(n, N_TYPES)
    here = np.asarray(agent_here, dtype=bool).reshape(n)
    x[:, N_TYPES] = here
    held = np.asarray(holding).reshape(n)
    carry = np.flatnonzero(here & (held != NOTHING))
    x[carry, N_TYPES + 1 + held[carry]] = 1.0
    acc = x @ _SPRITE_MATRIX
    np.minimum(acc, 255.0, out=acc)
    return acc.astype(np.uint8).reshape(*lead, PX, PX, 3)


def cell_block(contents: tuple[int, ...], agent_here: bool, holding: int) -> np.ndarray:
    """The (3, 3, 3) block of one cell given its floor types (a World cell)."""
    counts = np.bincount(np.asarray(contents, dtype=np.int64), minlength=N_TYPES)
    return cell_blocks(counts, np.asarray(agent_here), np.asarray(holding))


def _code_counts(codes: np.ndarray) -> np.ndarray:
    """(..., types) floor counts of cell codes."""
    return (np.asarray(codes)[..., None] == np.arange(1, N_TYPES + 1)).astype(np.int64)


# Every block a coded frame can show, from cell_blocks once: FLOOR_BLOCK[code] without the
# agent, AGENT_BLOCK[code, held code] with it. Rendering a coded frame is then two lookups.
_CODES = np.arange(N_TYPES + 1)
FLOOR_BLOCK = cell_blocks(_code_counts(_CODES), np.zeros(N_TYPES + 1, bool),
                          np.full(N_TYPES + 1, NOTHING))
AGENT_BLOCK = cell_blocks(_code_counts(np.repeat(_CODES[:, None], N_TYPES + 1, axis=1)),
                          np.ones((N_TYPES + 1, N_TYPES + 1), bool),
                          np.broadcast_to(_CODES[None, :] - 1, (N_TYPES + 1, N_TYPES + 1)))


# --- the image ---------------------------------------------------------------------------
def block_view(images: np.ndarray) -> np.ndarray:
    """A writable (..., rows + 1, PX, cols, PX, 3) view of images: the block of cell
    (r, c) is view[..., r, :, c, :, :] (r = 10 is the status row)."""
    return images.reshape(*images.shape[:-3], ROWS + 1, PX, COLS, PX, 3)


def draw_status(images: np.ndarray, hunger: np.ndarray | int, carrying: np.ndarray | bool
                ) -> None:
    """Set the status row of one image (33, 30, 3) or a batch (..., 33, 30, 3) in place:
    block (10, 0) blue = the hunger byte (red, green 0), block (10, 1) white when carrying,
    else black. hunger: the byte(s) (``hunger_byte``); carrying: bool(s)."""
    hunger = np.asarray(hunger, dtype=np.uint8)
    # One row of the two blocks per image, broadcast down the block's PX rows: one write.
    status = np.zeros(hunger.shape + (1, 2 * PX, 3), dtype=np.uint8)
    status[..., :PX, 2] = hunger[..., None, None]
    status[..., PX:, :] = np.where(carrying, 255, 0).astype(np.uint8)[..., None, None, None]
    images[..., STATUS_ROW * PX:, 0:2 * PX, :] = status


def render_frames(codes: np.ndarray, agent: np.ndarray, held_code: np.ndarray,
                  hunger: np.ndarray) -> np.ndarray:
    """The observations (n, 33, 30, 3) uint8 of n coded frames: codes (n, cells) 0 = empty
    or 1 + type, agent (n,) cell index, held_code (n,) 0 = nothing or 1 + type, hunger (n,)
    the status byte. The one renderer: every other path is tested equal to it."""
    codes = np.asarray(codes)
    n = len(codes)
    rows = np.arange(n)
    agent = np.asarray(agent).astype(np.int64)
    held_code = np.asarray(held_code).astype(np.int64)
    blocks = FLOOR_BLOCK[codes]  # (n, cells, 3, 3, 3)
    blocks[rows, agent] = AGENT_BLOCK[codes[rows, agent], held_code]
    img = np.zeros((n,) + OBS_SHAPE, dtype=np.uint8)
    grid = blocks.reshape(n, ROWS, COLS, PX, PX, 3).transpose(0, 1, 3, 2, 4, 5)
    img[:, :ROWS * PX] = grid.reshape(n, ROWS * PX, COLS * PX, 3)
    draw_status(img, hunger, held_code > 0)
    return img


def render_batch(counts: np.ndarray, agent: np.ndarray, holding: np.ndarray,
                 hunger: np.ndarray) -> np.ndarray:
    """Observations of B states: counts (B, cells, types) floor counts, agent (B,) cell
    index, holding (B,) held type or NOTHING, hunger (B,) in [0, 1]. (B, 33, 30, 3) uint8."""
    counts = np.asarray(counts)
    agent = np.asarray(agent).astype(np.int64)
    holding = np.asarray(holding).astype(np.int64)
    total = counts.sum(axis=-1)
    codes = np.where(total == 1, counts.argmax(axis=-1) + 1, 0).astype(np.uint8)
    img = render_frames(codes, agent, holding + 1, hunger_byte(hunger))
    b, cell = np.nonzero(total > 1)  # what a code cannot hold: drawn from the counts
    if b.size:
        r, c = np.divmod(cell, COLS)
        block_view(img)[b, r, :, c] = cell_blocks(counts[b, cell], cell == agent[b], holding[b])
    return img


def world_counts(world: World) -> np.ndarray:
    """(cells, types) floor counts of a World, for render_batch and the batched world."""
    counts = np.zeros((N_CELLS, N_TYPES), dtype=np.uint8)
    for cell, contents in enumerate(world.cells):
        for t in contents:
            counts[cell, t] += 1
    return counts


def render_observation(world: World) -> np.ndarray:
    """The observation (33, 30, 3) uint8 of one World."""
    return render_batch(world_counts(world)[None], np.array([world.agent]),
                        np.array([world.holding]), np.array([world.hunger]))[0]


class ObservationRenderer:
    """Keeps one env's observation up to date: ``reset`` renders it with
    ``render_observation``; after a step ``update_cell`` re-draws a touched cell (blocks
    cached per distinct cell content) and ``update_status`` the status row when it changed.
    An optimisation only: tested equal to ``render_observation`` after every step."""

    def __init__(self) -> None:
        self.image = np.zeros(OBS_SHAPE, dtype=np.uint8)
        self._cells = block_view(self.image)
        self._cache: dict[tuple, np.ndarray] = {}
        self._status: tuple[float, int] | None = None

    def reset(self, world: World) -> np.ndarray:
        self.image[:] = render_observation(world)
        self._status = (world.hunger, world.holding)
        return self.image

    def update_cell(self, world: World, cell: int) -> None:
        here = cell == world.agent
        key = (world.cells[cell], here, world.holding if here else NOTHING)
        block = self._cache.get(key)
        if block is None:
            block = self._cache[key] = cell_block(*key)
        r, c = divmod(cell, COLS)
        self._cells[r, :, c] = block

    def update_status(self, world: World) -> None:
        status = (world.hunger, world.holding)
        if status != self._status:
            draw_status(self.image, hunger_byte(world.hunger), world.holding != NOTHING)
            self._status = status
