"""The one renderer (render.render_frames, batched, from cell codes) against the spec, and
every other path to the image against it: the World and counts front doors, and the two
incremental renderers (CraftEnv's ObservationRenderer, VecCraftEnv's step) on random
worlds, crowded hand-made layouts included."""

from __future__ import annotations

import numpy as np
import pytest

from craft_sim import CraftConfig, CraftEnv, VecConfig, VecCraftEnv, World
from craft_sim.world.render import (OBS_SHAPE, draw_status, hunger_byte, render_batch,
                                    render_frames, render_observation, world_counts)
from sim_helpers import OBJECTS, SPRITE, expected_block, random_crowded_layout

def spec_image(world: World) -> np.ndarray:
    """The observation of a World, pixel by pixel as the spec words it (slow on purpose)."""
    acc = np.zeros(OBS_SHAPE, dtype=np.int64)
    for cell, contents in enumerate(world.cells):
        r, c = divmod(cell, 10)
        things = [OBJECTS[t] for t in contents]
        if cell == world.agent:
            things.append("agent")
            if world.holding >= 0:
                things.append(OBJECTS[world.holding])
        for name in things:
            (pr, pc), rgb = SPRITE[name]
            acc[3 * r + pr, 3 * c + pc] += rgb
    img = np.minimum(acc, 255).astype(np.uint8)
    img[30:, 0:3, 2] = int(world.hunger * 255.0)
    img[30:, 3:6] = 255 if world.holding >= 0 else 0
    return img


def coded(world: World) -> tuple[np.ndarray, int, int, int]:
    """The data's codes of a World whose cells hold at most one floor object."""
    codes = np.array([c[0] + 1 if c else 0 for c in world.cells], dtype=np.uint8)
    assert all(len(c) <= 1 for c in world.cells)
    return codes, world.agent, world.holding + 1, int(hunger_byte(world.hunger))


def random_worlds(seed: int, n: int) -> list[World]:
    """States of random episodes (tools held, things eaten and built) and of crowded
    layouts (several floor objects in a cell, hunger 0.3 and 0.5), after random actions."""
    rng = np.random.default_rng(seed)
    env = CraftEnv(CraftConfig(min_tasks=1, max_tasks=8))
    worlds = []
    for i in range(n):
        if i % 3 == 2:
            env.reset(seed=0, options={"layout": random_crowded_layout(rng)})
        else:
            env.reset(seed=seed * 1000 + i)
        for _ in range(int(rng.integers(0, 80))):
            env.step(int(rng.choice(6, p=[.2, .2, .2, .2, .1, .1])))
        worlds.append(env.world.copy())
    return worlds


def test_render_frames_is_the_spec() -> None:
    worlds = [w for w in random_worlds(1, 90) if all(len(c) <= 1 for c in w.cells)]
    assert len(worlds) >= 50 and any(w.holding >= 0 for w in worlds)
    codes, agent, held, hunger = (np.array(x) for x in zip(*map(coded, worlds)))
    images = render_frames(codes, agent, held, hunger)
    assert images.shape == (len(worlds),) + OBS_SHAPE and images.dtype == np.uint8
    for i, w in enumerate(worlds):
        np.testing.assert_array_equal(images[i], spec_image(w), err_msg=f"world {i}")


def test_every_code_and_held_code_at_the_agent_cell() -> None:
    """All 9 x 9 (floor code, held code) pairs under the agent: sums clip per channel."""
    codes = np.zeros((81, 100), dtype=np.uint8)
    floor, held = np.divmod(np.arange(81), 9)
    codes[:, 44] = floor
    images = render_frames(codes, np.full(81, 44), held, np.full(81, 255))
    for i in range(81):
        things = ["agent"] + [OBJECTS[t - 1] for t in (floor[i], held[i]) if t]
        np.testing.assert_array_equal(images[i, 12:15, 12:15], expected_block(*things))
        assert (images[i, 30:, 3:6] == (255 if held[i] else 0)).all()


def test_world_and_counts_front_doors_equal_the_renderer() -> None:
    worlds = random_worlds(2, 60)
    assert any(len(c) > 1 for w in worlds for c in w.cells), "no crowded cell drawn"
    batch = render_batch(np.stack([world_counts(w) for w in worlds]),
                         np.array([w.agent for w in worlds]),
                         np.array([w.holding for w in worlds]),
                         np.array([w.hunger for w in worlds]))
    for i, w in enumerate(worlds):
        np.testing.assert_array_equal(batch[i], spec_image(w), err_msg=f"world {i}")
        np.testing.assert_array_equal(render_observation(w), batch[i])
        if all(len(c) <= 1 for c in w.cells):
            codes, agent, held, hunger = coded(w)
            np.testing.assert_array_equal(
                render_frames(codes[None], np.array([agent]), np.array([held]),
                              np.array([hunger]))[0], batch[i])


@pytest.mark.parametrize("seed", range(4))
def test_craft_env_incremental_equals_batched(seed: int) -> None:
    """CraftEnv redraws only the cells a step touched: after every step (and reset, crowded
    layouts included) its observation equals the batched render of its world."""
    rng = np.random.default_rng(seed)
    env = CraftEnv(CraftConfig(min_tasks=1, max_tasks=8))
    steps = 0
    for episode in range(12):
        options = {"layout": random_crowded_layout(rng)} if episode % 3 == 2 else None
        obs, _ = env.reset(seed=seed * 100 + episode, options=options)
        np.testing.assert_array_equal(obs, spec_image(env.world))
        for _ in range(120):
            obs, _, terminated, truncated, _ = env.step(
                int(rng.choice(6, p=[.2, .2, .2, .2, .1, .1])))
            steps += 1
            np.testing.assert_array_equal(obs, render_observation(env.world),
                                          err_msg=f"episode {episode}, step {steps}")
            if terminated or truncated:
                break
    assert steps > 500


def test_vec_env_incremental_equals_batched() -> None:
    """VecCraftEnv redraws two cells and the status row per step: after every step (with
    autoreset, and on crowded layouts) each world's image equals render_batch of its state."""
    rng = np.random.default_rng(7)
    vec = VecCraftEnv(VecConfig(num_envs=24, autoreset=True,
                                env=CraftConfig(min_tasks=1, max_tasks=4)))
    layouts = [{"layout": random_crowded_layout(rng)} if i % 4 == 0 else None
               for i in range(24)]
    obs, _ = vec.reset(seed=5, options=layouts)
    resets = 0
    for _ in range(250):
        np.testing.assert_array_equal(
            obs, render_batch(vec.counts, vec.agent, vec.holding, vec.hunger))
        obs, _, _, _, info = vec.step(rng.choice(6, size=24, p=[.2, .2, .2, .2, .1, .1]))
        resets += len(info.get("final_obs", {}))
    assert resets > 10
    for i in range(24):
        np.testing.assert_array_equal(obs[i], spec_image(vec.world(i)))


def test_hunger_byte_truncates_as_the_reference() -> None:
    values = np.concatenate([np.linspace(0.0, 1.0, 1001), [0.3, 0.999, 0.002, 0.01, 1 / 3]])
    expected = [int(np.float64(v) * 255.0) for v in values]
    assert hunger_byte(values).tolist() == expected
    assert [int(hunger_byte(float(v))) for v in values] == expected
    assert hunger_byte(values).dtype == np.uint8


def test_draw_status_sets_one_image_or_a_batch() -> None:
    batch = np.full((2, *OBS_SHAPE), 77, dtype=np.uint8)
    draw_status(batch, hunger_byte(np.array([1.0, 0.3])), np.array([True, False]))
    one = np.full(OBS_SHAPE, 77, dtype=np.uint8)
    draw_status(one, hunger_byte(0.3), False)
    np.testing.assert_array_equal(one, batch[1])
    for img, blue, white in ((batch[0], 255, 255), (batch[1], 76, 0)):
        assert (img[30:, 0:3, :2] == 0).all() and (img[30:, 0:3, 2] == blue).all()
        assert (img[30:, 3:6] == white).all()
        assert (img[:30] == 77).all() and (img[30:, 6:] == 77).all()  # nothing else touched


def test_decode_gives_back_the_held_code_and_the_hunger_byte() -> None:
    """decode.Frame names the data's conventions: held_code = World.holding + 1 (0 =
    nothing) and hunger_byte = the status byte, not the held type or the hunger in [0, 1]."""
    from craft_sim.world.decode import decode_observation, frame_world

    worlds = [w for w in random_worlds(3, 120) if all(len(c) <= 1 for c in w.cells)]
    held = 0
    for w in worlds:
        frame = decode_observation(render_observation(w), w.holding)
        codes, agent, held_code, byte = coded(w)
        np.testing.assert_array_equal(frame.codes, codes)
        assert (frame.agent, frame.held_code, frame.hunger_byte) == (agent, held_code, byte)
        back = frame_world(*frame)
        assert (back.cells, back.agent, back.holding) == (w.cells, w.agent, w.holding)
        held += w.holding >= 0
    assert held >= 3 and len(worlds) >= 60
