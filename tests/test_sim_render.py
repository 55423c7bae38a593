"""The 33x30x3 observation (spec Part 1): sprites, addition and clipping, the status row,
and the env's incremental image agreeing with the batched renderer (more of that in
test_render_incremental.py); the human view."""

from __future__ import annotations

import numpy as np
import pytest

from craft_sim import CraftConfig, CraftEnv, render_batch, render_observation
from craft_sim.world.human_view import CELL
from craft_sim.world.render import world_counts
from craft_sim.world.world import World
from sim_helpers import (OBJECTS, PICKUP, RIGHT, block, env_from_layout, expected_block,
                         make_layout, random_crowded_layout)

def test_shape_and_dtype() -> None:
    obs, _ = CraftEnv().reset(seed=3)
    assert obs.shape == (33, 30, 3) and obs.dtype == np.uint8


@pytest.mark.parametrize("name", OBJECTS)
def test_each_object_sprite(name: str) -> None:
    _, obs, _ = env_from_layout(make_layout((7, 7), [[name, 2, 3]]))
    np.testing.assert_array_equal(block(obs, 2, 3), expected_block(name))
    np.testing.assert_array_equal(block(obs, 7, 7), expected_block("agent"))
    # Everything else on the grid is black.
    grid = obs[:30].copy()
    grid[6:9, 9:12] = 0
    grid[21:24, 21:24] = 0
    assert not grid.any()


def test_agent_held_and_floor_sprites_add() -> None:
    _, obs, _ = env_from_layout(make_layout((4, 4), [["axe", 4, 4], ["wheat", 4, 4]], "hammer"))
    np.testing.assert_array_equal(block(obs, 4, 4),
                                  expected_block("agent", "hammer", "axe", "wheat"))


@pytest.mark.parametrize("objects, holding, pixel, rgb", [
    # held hammer + a hammer on the floor: (0, 408, 408) -> (0, 255, 255)
    ([["hammer", 4, 4]], "hammer", (0, 2), (0, 255, 255)),
    # two sticks: (320, 164, 90) -> (255, 164, 90): only the red channel clips
    ([["sticks", 4, 4], ["sticks", 4, 4]], None, (2, 0), (255, 164, 90)),
    # two breads: (510, 430, 0) -> (255, 255, 0)
    ([["bread", 4, 4], ["bread", 4, 4]], None, (1, 1), (255, 255, 0)),
    # three wheats: (300, 645, 30) -> (255, 255, 30)
    ([["wheat", 4, 4]] * 3, None, (1, 2), (255, 255, 30)),
    # two houses: (510, 104, 306) -> (255, 104, 255)
    ([["house", 4, 4]] * 2, None, (2, 2), (255, 104, 255)),
    # held axe + two axes on the floor
    ([["axe", 4, 4]] * 2, "axe", (2, 1), (255, 255, 255)),
])
def test_sprites_clip_at_255(objects: list, holding: str | None, pixel: tuple[int, int],
                             rgb: tuple[int, int, int]) -> None:
    env, obs, _ = env_from_layout(make_layout((4, 4), objects, holding))
    assert tuple(block(obs, 4, 4)[pixel].tolist()) == rgb
    assert block(obs, 4, 4)[0, 0].tolist() == [255, 0, 0]
    np.testing.assert_array_equal(obs, render_observation(env.world))


@pytest.mark.parametrize("hunger, blue", [(1.0, 255), (0.0, 0), (0.5, 127), (0.3, 76),
                                          (0.999, 254), (0.002, 0), (0.01, 2)])
def test_status_row_hunger_is_truncated(hunger: float, blue: int) -> None:
    _, obs, _ = env_from_layout(make_layout((0, 0), hunger=hunger))
    status = block(obs, 10, 0)
    assert (status[..., 2] == blue).all()
    assert not status[..., :2].any()


@pytest.mark.parametrize("holding", [None, "hammer", "axe", "sticks"])
def test_status_row_holding_block(holding: str | None) -> None:
    _, obs, _ = env_from_layout(make_layout((0, 0), holding=holding, hunger=0.0))
    assert (block(obs, 10, 1) == (255 if holding else 0)).all()
    assert not obs[30:, 6:].any()  # the rest of the status row stays black
    assert not block(obs, 10, 0).any()


def test_status_blocks_are_set_not_added() -> None:
    # Hunger drops 255 -> 0 and the holding block goes white -> black: set, not accumulated.
    env, obs, _ = env_from_layout(make_layout((5, 5), [["bread", 5, 6]], "axe"))
    assert (block(obs, 10, 0)[..., 2] == 255).all() and (block(obs, 10, 1) == 255).all()
    obs, *_ = env.step(RIGHT)
    assert not block(obs, 10, 0).any()
    obs, *_ = env.step(5)  # drop on the now-empty cell
    assert not block(obs, 10, 1).any()
    obs, *_ = env.step(PICKUP)
    assert (block(obs, 10, 1) == 255).all()


@pytest.mark.parametrize("seed", range(6))
def test_incremental_observation_equals_full_render(seed: int) -> None:
    env = CraftEnv(CraftConfig(min_tasks=1, max_tasks=3))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    np.testing.assert_array_equal(obs, render_observation(env.world))
    for t in range(400):
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(6)))
        np.testing.assert_array_equal(obs, render_observation(env.world), err_msg=f"step {t}")
        if terminated or truncated:
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs, render_observation(env.world))


def test_incremental_observation_on_crowded_layouts() -> None:
    rng = np.random.default_rng(11)
    env = CraftEnv()
    for _ in range(20):
        obs, _ = env.reset(seed=0, options={"layout": random_crowded_layout(rng)})
        np.testing.assert_array_equal(obs, render_observation(env.world))
        for _ in range(40):
            obs, *_ = env.step(int(rng.integers(6)))
            np.testing.assert_array_equal(obs, render_observation(env.world))


def test_returned_observation_is_a_copy() -> None:
    env = CraftEnv()
    obs0, _ = env.reset(seed=0)
    keep = obs0.copy()
    obs0[:] = 7
    obs1, *_ = env.step(PICKUP)
    np.testing.assert_array_equal(obs1, keep)


def _random_worlds(n: int) -> list[World]:
    rng = np.random.default_rng(5)
    env = CraftEnv()
    worlds = []
    for i in range(n):
        if i % 2:
            env.reset(seed=0, options={"layout": random_crowded_layout(rng)})
        else:
            env.reset(seed=i)
        for _ in range(int(rng.integers(0, 60))):
            env.step(int(rng.integers(6)))
        worlds.append(env.world.copy())
    return worlds


def test_render_batch_equals_render_observation() -> None:
    worlds = _random_worlds(40)
    counts = np.stack([world_counts(w) for w in worlds])
    agent = np.array([w.agent for w in worlds])
    holding = np.array([w.holding for w in worlds])
    hunger = np.array([w.hunger for w in worlds])
    assert (holding >= 0).any() and (holding < 0).any()
    assert len(set(hunger.tolist())) > 1
    batch = render_batch(counts, agent, holding, hunger)
    assert batch.shape == (40, 33, 30, 3) and batch.dtype == np.uint8
    for i, w in enumerate(worlds):
        np.testing.assert_array_equal(batch[i], render_observation(w), err_msg=f"world {i}")


# --- the human view --------------------------------------------------------------------
def test_rgb_array_render_is_a_large_rgb_image_that_follows_the_agent() -> None:
    env = CraftEnv(render_mode="rgb_array")
    env.reset(seed=0, options={"layout": make_layout((5, 5), [["tree", 2, 2]])})
    frame0 = env.render()
    assert isinstance(frame0, np.ndarray) and frame0.dtype == np.uint8
    assert frame0.ndim == 3 and frame0.shape[2] == 3
    assert frame0.shape[0] >= 330 and frame0.shape[1] >= 300
    assert len(np.unique(frame0.reshape(-1, 3), axis=0)) > 4  # not a flat image
    env.step(RIGHT)
    frame1 = env.render()
    assert frame1.shape == frame0.shape
    assert (frame1 != frame0).any()
    env.step(3)  # back left: the picture of the first state again (the step counter aside)
    diff = np.any(env.render() != frame0, axis=2)
    rows = np.flatnonzero(diff.any(axis=1))
    assert rows.size == 0 or rows.min() >= 10 * CELL  # only the text panel under the grid differs


def test_render_without_mode_returns_none() -> None:
    env = CraftEnv()
    env.reset(seed=0)
    assert env.render() is None


def test_bad_render_mode() -> None:
    with pytest.raises(ValueError, match="human"):
        CraftEnv(render_mode="human")


def test_save_gif_writes_every_frame_and_refuses_nothing_to_write(tmp_path) -> None:
    import imageio.v3 as iio

    from craft_sim.world.human_view import save_gif

    env = CraftEnv(render_mode="rgb_array")
    env.reset(seed=3)
    frames = [env.render()]
    for action in (RIGHT, PICKUP, RIGHT):
        env.step(action)
        frames.append(env.render())
    path = tmp_path / "episode.gif"
    assert save_gif(path, frames, fps=5.0) == 4
    back = iio.imread(path, index=None)
    assert back.shape[0] == 4 and back.shape[1:3] == frames[0].shape[:2]
    with pytest.raises(ValueError, match="no frames"):
        save_gif(tmp_path / "empty.gif", [], fps=5.0)
    with pytest.raises(ValueError, match="fps must be positive"):
        save_gif(tmp_path / "slow.gif", frames, fps=0.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.gif"]  # nothing half-written
