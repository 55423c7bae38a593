"""Which actions would change nothing, from the observation alone.

A move into a wall or off the grid, a pickup with nothing to pick up, a drop where
nothing can be dropped: the world stays exactly as it is, and so does the next
observation. A policy without memory that picks such an action once picks it again
forever; masking these actions is this project's addition (an option, off by default,
named in every result that uses it). It needs no privileged information: the observation
is decoded exactly (craft_sim.world.decode) and the rules say what each action does.
"""

from __future__ import annotations

import numpy as np

from .decode import decode_observation, frame_world
from .rules import N_ACTIONS
from .world import World


def noop_actions(world: World) -> np.ndarray:
    """(N_ACTIONS,) bool: True where World.step would leave the world unchanged."""
    out = np.zeros(N_ACTIONS, dtype=bool)
    for a in range(N_ACTIONS):
        w = world.copy()
        w.step(a)
        out[a] = (w.agent == world.agent and w.holding == world.holding
                  and w.hunger == world.hunger and w.events == world.events
                  and w.cells == world.cells)
    return out


def noop_mask(images: np.ndarray) -> np.ndarray:
    """(B, N_ACTIONS) bool for B observations; a row is all False (nothing masked) where
    the image cannot be decoded on its own (the agent on one pickupable object while
    holding another shows the same image either way)."""
    images = np.asarray(images)
    mask = np.zeros((len(images), N_ACTIONS), dtype=bool)
    for i, image in enumerate(images):
        try:
            f = decode_observation(image, None)
        except ValueError:  # AmbiguousObservation included
            continue
        mask[i] = noop_actions(frame_world(f.codes, f.agent, f.held_code, f.hunger_byte))
    return mask
