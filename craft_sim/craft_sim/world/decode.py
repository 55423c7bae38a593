"""Observations back to state: the inverse of the 33x30x3 render, exactly.

The training data stores a frame as compact codes (craft_sim.oneshot.demos: 100 cell codes,
the agent's cell, the held code = held type + 1, the hunger byte). ``decode_observation``
turns one rendered observation back into those codes, and ``decode_frames`` a whole
episode. Every decoded frame is rendered again and compared with the input byte for byte,
so anything that is not an observation the env can produce raises ValueError (naming the
first problem found).

Why the render is invertible: each object type owns one pixel of a cell's 3x3 block
(rules.yaml, sprites), so a cell with one floor object shows exactly that object's
colour at that pixel. The agent's cell can show two objects, the floor object and the
held one; when both are pickupable types (e.g. standing on an axe while holding a
hammer) the image alone cannot say which one is held. ``decode_observation`` then needs
the held type as a hint and raises ``AmbiguousObservation`` without one; ``decode_frames``
supplies it from the previous frame, using the rules: the held object changes only by
pickup (holding nothing -> the picked type) or drop (-> nothing), so while the status row
says "holding" the held type is the one of the frame before.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from .render import AGENT_SPRITE, OBS_SHAPE, PX, SPRITES, render_frames
from .rules import NOTHING, RULES
from .world import BLOCKING, COLS, N_CELLS, N_TYPES, PICKUPABLE, ROWS, World

# The pixel (index in the 3x3 block, row-major) of each object type and of the agent.
_TYPE_PIXEL = np.array([RULES.sprite_pixel[name][0] * PX + RULES.sprite_pixel[name][1]
                        for name in RULES.objects])
_AGENT_PIXEL = RULES.sprite_pixel["agent"][0] * PX + RULES.sprite_pixel["agent"][1]
_PIXEL_TYPE = np.full(PX * PX, -1)
_PIXEL_TYPE[_TYPE_PIXEL] = np.arange(N_TYPES)
_UNIQUE = (len(set(_TYPE_PIXEL.tolist()) | {_AGENT_PIXEL}) == N_TYPES + 1
           and all(np.count_nonzero(SPRITES[t].any(axis=-1)) == 1 for t in range(N_TYPES)))
_COLOURS = SPRITES.reshape(N_TYPES, PX * PX, 3)[np.arange(N_TYPES), _TYPE_PIXEL]  # (types, 3)
# One object and two of the same type (held and on the floor) must look different.
_UNIQUE = _UNIQUE and bool((np.minimum(2 * _COLOURS, 255) != _COLOURS).any(axis=1).all())


class AmbiguousObservation(ValueError):
    """The agent's cell shows two pickupable objects: which one is held needs a hint."""


class Frame(NamedTuple):
    """One coded frame, as the data stores it (demos.Demo, one row)."""

    codes: np.ndarray  # (100,) uint8: 0 empty, 1 + type
    agent: int  # cell index r * 10 + c
    held_code: int  # 0 = nothing, 1 + type (World.holding + 1); the data's "holding"
    hunger_byte: int  # the status byte (render.hunger_byte), not World.hunger in [0, 1]


def _check_shape(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.shape != OBS_SHAPE:
        raise ValueError(f"not an observation: shape {image.shape}, expected {OBS_SHAPE}")
    if image.dtype != np.uint8:
        raise ValueError(f"not an observation: dtype {image.dtype}, expected uint8")
    if not _UNIQUE:
        raise ValueError("the sprites of rules.yaml do not give every type its own pixel: "
                         "observations cannot be decoded")
    return image


def _cell_pixels(image: np.ndarray) -> np.ndarray:
    """(cells, 9, 3) pixels of the grid's blocks, row-major inside each block."""
    grid = image[:ROWS * PX].reshape(ROWS, PX, COLS, PX, 3).transpose(0, 2, 1, 3, 4)
    return grid.reshape(N_CELLS, PX * PX, 3)


def _count_at(pixel: np.ndarray, t: int) -> int | None:
    """How many objects of type t make this pixel colour (0, 1 or 2), None if none do."""
    for n in (0, 1, 2):
        if (pixel == np.minimum(n * _COLOURS[t], 255)).all():
            return n
    return None


def decode_observation(image: np.ndarray, holding: int | None = None) -> Frame:
    """The codes of one observation (33, 30, 3) uint8. `holding`: the held type (or
    NOTHING) if known, to resolve the one ambiguous case (see the module doc); a hint that
    contradicts the image is ignored. ValueError if the image is not a valid observation;
    AmbiguousObservation (a ValueError) if it is ambiguous and no hint is given."""
    image = _check_shape(image)
    px = _cell_pixels(image)
    lit = px.any(axis=-1)  # (cells, 9)
    agents = np.flatnonzero(lit[:, _AGENT_PIXEL])
    if len(agents) != 1:
        raise ValueError(f"not an observation: {len(agents)} cells show the agent, "
                         "expected 1")
    agent = int(agents[0])
    codes = np.zeros(N_CELLS, dtype=np.uint8)
    n_lit = lit.sum(axis=1)
    others = np.arange(N_CELLS) != agent
    crowded = np.flatnonzero(others & (n_lit > 1))
    if len(crowded):
        r, c = divmod(int(crowded[0]), COLS)
        raise ValueError(f"not an observation that codes can hold: cell ({r}, {c}) shows "
                         f"{int(n_lit[crowded[0]])} objects")
    single = np.flatnonzero(others & (n_lit == 1))
    types = _PIXEL_TYPE[lit[single].argmax(axis=1)]
    if (types < 0).any():
        r, c = divmod(int(single[np.argmax(types < 0)]), COLS)
        raise ValueError(f"not an observation: cell ({r}, {c}) has a lit pixel that no "
                         "object type owns")
    codes[single] = types + 1

    status = image[ROWS * PX:]
    hunger = int(status[0, 0, 2])
    carrying = bool(status[:, PX:2 * PX].any())
    floor, held = _agent_cell(px[agent], carrying, holding, agent)
    codes[agent] = floor + 1
    frame = Frame(codes, agent, held + 1, hunger)
    again = render_frames(codes[None], np.array([agent]), np.array([held + 1]),
                          np.array([hunger]))[0]
    if not np.array_equal(again, image):
        rows, cols, _ = np.nonzero(again != image)
        raise ValueError(f"not an observation: pixel ({int(rows[0])}, {int(cols[0])}) is "
                         f"{image[rows[0], cols[0]].tolist()}; the decoded state renders "
                         f"{again[rows[0], cols[0]].tolist()}")
    return frame


def _agent_cell(pixels: np.ndarray, carrying: bool, hint: int | None,
                agent: int) -> tuple[int, int]:
    """(floor type or NOTHING, held type or NOTHING) of the agent's cell."""
    where = f"the agent's cell {divmod(agent, COLS)}"
    if not (pixels[_AGENT_PIXEL] == AGENT_SPRITE.reshape(-1, 3)[_AGENT_PIXEL]).all():
        raise ValueError(f"not an observation: {where} has the agent pixel "
                         f"{pixels[_AGENT_PIXEL].tolist()}")
    shown: list[int] = []  # each object the cell shows (a type twice: two of it)
    for t in range(N_TYPES):
        n = _count_at(pixels[_TYPE_PIXEL[t]], t)
        if n is None:
            raise ValueError(f"not an observation: {where} shows "
                             f"{pixels[_TYPE_PIXEL[t]].tolist()} at the pixel of "
                             f"{RULES.objects[t]}")
        shown.extend([t] * n)
    if len(shown) > 1 + carrying:
        raise ValueError(f"not an observation that codes can hold: {where} shows "
                         f"{[RULES.objects[t] for t in shown]}"
                         + ("" if carrying else " and nothing is held"))
    if not carrying:
        floor = shown[0] if shown else NOTHING
        return _check_floor(floor, where), NOTHING
    if not shown:
        raise ValueError(f"not an observation: something is held but {where} shows no "
                         "object")
    if len(shown) == 1:
        candidates = [(NOTHING, shown[0])]
    else:
        a, b = shown
        candidates = sorted({(a, b), (b, a)})
    candidates = [(f, h) for f, h in candidates
                  if PICKUPABLE[h] and (f == NOTHING or not BLOCKING[f])]
    if not candidates:
        raise ValueError(f"not an observation: {where} shows "
                         f"{[RULES.objects[t] for t in shown]}, none of which can be held "
                         "there")
    if len(candidates) > 1 and hint is not None:
        hinted = [c for c in candidates if c[1] == hint]
        candidates = hinted or candidates
    if len(candidates) > 1:
        names = [RULES.objects[t] for t in shown]
        raise AmbiguousObservation(f"{where} shows {names} and something is held: either "
                                   "can be the held one; pass the held type as a hint")
    return candidates[0]


def _check_floor(floor: int, where: str) -> int:
    if floor != NOTHING and BLOCKING[floor]:
        raise ValueError(f"not an observation: the agent stands on a {RULES.objects[floor]} "
                         f"({where})")
    return floor


def decode_frames(images: np.ndarray | Sequence[np.ndarray],
                  holding: int | None = NOTHING) -> dict[str, np.ndarray]:
    """The codes of consecutive observations of one episode, as the chunk arrays of
    demos.Demo: codes (n, 100), agent, holding (held type + 1), hunger (n,) uint8.
    `holding`: the held type at the first frame (NOTHING: an episode starts empty-handed;
    None: unknown). ValueError (with the frame index) on an invalid image."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[1:] != OBS_SHAPE:
        raise ValueError(f"frames must have shape (n, *{OBS_SHAPE}), got {images.shape}")
    n = len(images)
    out = {"codes": np.zeros((n, N_CELLS), np.uint8), "agent": np.zeros(n, np.uint8),
           "holding": np.zeros(n, np.uint8), "hunger": np.zeros(n, np.uint8)}
    hint = holding
    for i in range(n):
        try:
            f = decode_observation(images[i], hint)
        except ValueError as e:
            raise type(e)(f"frame {i}: {e}") from None
        out["codes"][i], out["agent"][i] = f.codes, f.agent
        out["holding"][i], out["hunger"][i] = f.held_code, f.hunger_byte
        hint = f.held_code - 1
    return out


def frame_world(codes: np.ndarray, agent: int, held_code: int, hunger_byte: int) -> World:
    """The World of one coded frame (events are not in a frame: all zero). Hunger is the
    status byte / 255: exact for the values the rules set (1.0 and 0.0)."""
    cells = [(int(c) - 1,) if c else () for c in np.asarray(codes).tolist()]
    return World(cells, int(agent), int(held_code) - 1, float(hunger_byte) / 255.0)
