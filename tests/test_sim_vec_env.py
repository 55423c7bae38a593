"""VecCraftEnv (B worlds as numpy arrays) against B single CraftEnvs seeded seed + i."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from craft_sim import CraftConfig, CraftEnv, VecConfig, VecCraftEnv, render_observation
from sim_helpers import EVENTS, random_crowded_layout

B = 12
# Short episodes of 1..2 skills, so that a few hundred steps cross many episode ends, by
# truncation and (sometimes) by success.
CFG = CraftConfig(min_tasks=1, max_tasks=2, max_steps=40)


def _singles(seed: int, n: int = B, config: CraftConfig = CFG,
             options: list[dict[str, Any] | None] | None = None
             ) -> tuple[list[CraftEnv], list[np.ndarray]]:
    envs = [CraftEnv(config) for _ in range(n)]
    obs = [env.reset(seed=seed + i, options=None if options is None else options[i])[0]
           for i, env in enumerate(envs)]
    return envs, obs


def _events(info: dict[str, Any]) -> list[int]:
    return [info["events"][e] for e in EVENTS]


def _check_world(vec: VecCraftEnv, i: int, env: CraftEnv) -> None:
    w = vec.world(i)
    assert w.cells == env.world.cells and w.agent == env.world.agent
    assert w.holding == env.world.holding and w.hunger == env.world.hunger
    assert w.events == env.world.events


@pytest.mark.parametrize("seed", [0, 77])
def test_batched_equals_single_without_autoreset(seed: int) -> None:
    vec = VecCraftEnv(VecConfig(num_envs=B, env=CFG, autoreset=False))
    vobs, _ = vec.reset(seed=seed)
    envs, obs = _singles(seed)
    for i in range(B):
        np.testing.assert_array_equal(vobs[i], obs[i])
        assert vec.tasks[i] == envs[i].tasks and vec.step_limit[i] == envs[i].step_limit
    rng = np.random.default_rng(seed)
    done = np.zeros(B, dtype=bool)
    last = list(obs)
    n_success = 0
    for t in range(60):
        actions = rng.integers(0, 6, size=B)
        vobs, vrew, vterm, vtrunc, vinfo = vec.step(actions)
        for i, env in enumerate(envs):
            if done[i]:
                # A finished world is frozen: its actions are ignored, nothing changes.
                np.testing.assert_array_equal(vobs[i], last[i])
                assert vrew[i] == 0 and not vterm[i] and not vtrunc[i]
                assert vinfo["done"][i]
                continue
            o, r, term, trunc, info = env.step(int(actions[i]))
            np.testing.assert_array_equal(vobs[i], o, err_msg=f"world {i} step {t}")
            assert (vrew[i], bool(vterm[i]), bool(vtrunc[i])) == (r, term, trunc)
            assert vinfo["events"][i].tolist() == _events(info)
            assert vinfo["steps"][i] == info["step"] and bool(vinfo["success"][i]) == term
            _check_world(vec, i, env)
            last[i] = o
            done[i] = term or trunc
            n_success += term
    assert done.all()  # the step limit of 40 ended every episode
    vobs, _ = vec.reset(seed=seed + 100, indices=[3, 5])
    for i, s in ((3, seed + 100), (5, seed + 101)):  # seed + k for the k-th reset world
        np.testing.assert_array_equal(vobs[i], CraftEnv(CFG).reset(seed=s)[0])
    assert vec.done.tolist() == [i not in (3, 5) for i in range(B)]


@pytest.mark.parametrize("seed", [0, 5])
def test_batched_equals_single_with_autoreset(seed: int) -> None:
    vec = VecCraftEnv(VecConfig(num_envs=B, env=CFG, autoreset=True))
    vobs, _ = vec.reset(seed=seed)
    envs, obs = _singles(seed)
    rng = np.random.default_rng(seed)
    ends = {"terminated": 0, "truncated": 0}
    for t in range(250):
        actions = rng.integers(0, 6, size=B)
        vobs, vrew, vterm, vtrunc, vinfo = vec.step(actions)
        finished = set()
        for i, env in enumerate(envs):
            o, r, term, trunc, info = env.step(int(actions[i]))
            assert (vrew[i], bool(vterm[i]), bool(vtrunc[i])) == (r, term, trunc), (i, t)
            if term or trunc:
                finished.add(i)
                ends["terminated" if term else "truncated"] += 1
                # The last observation and info of the finished episode ...
                np.testing.assert_array_equal(vinfo["final_obs"][i], o)
                final = vinfo["final_info"][i]
                assert final["events"] == info["events"] and final["tasks"] == info["tasks"]
                assert final["success"] == info["success"] and final["step"] == info["step"]
                # ... and the observation of the next one, from the continued generator.
                o, info = env.reset()
                assert list(vec.tasks[i]) == info["tasks"]
            np.testing.assert_array_equal(vobs[i], o, err_msg=f"world {i} step {t}")
            _check_world(vec, i, env)
        if finished:
            assert set(vinfo["final_obs"]) == finished
        else:
            assert "final_obs" not in vinfo
    assert ends["truncated"] > 20 and ends["terminated"] > 0, ends


def test_batched_equals_single_on_crowded_layouts() -> None:
    # Stacked objects, duplicate types, held tools, partial hunger: the cases random maps
    # hardly reach (several objects acting on one move, clipping, pickup choice).
    rng = np.random.default_rng(3)
    layouts = [random_crowded_layout(rng) for _ in range(B)]
    opts = [{"layout": layout, "tasks": ["EatBread"] * 8} for layout in layouts]
    config = CraftConfig(max_steps=1000)
    vec = VecCraftEnv(VecConfig(num_envs=B, env=config))
    vobs, _ = vec.reset(seed=0, options=opts)
    envs, obs = _singles(0, config=config, options=opts)
    for i in range(B):
        np.testing.assert_array_equal(vobs[i], obs[i])
    for t in range(150):
        # Keep the agents in the crowded corner most of the time.
        actions = rng.choice(6, size=B, p=[.2, .1, .1, .2, .2, .2])
        vobs, vrew, vterm, vtrunc, vinfo = vec.step(actions)
        for i, env in enumerate(envs):
            if vec.done[i] and not vterm[i] and not vtrunc[i]:
                continue
            o, r, term, trunc, info = env.step(int(actions[i]))
            np.testing.assert_array_equal(vobs[i], o, err_msg=f"world {i} step {t}")
            np.testing.assert_array_equal(vobs[i], render_observation(env.world))
            assert vinfo["events"][i].tolist() == _events(info)
            assert (vrew[i], bool(vterm[i]), bool(vtrunc[i])) == (r, term, trunc)
            _check_world(vec, i, env)


def test_reset_with_seed_list_and_options_per_world() -> None:
    vec = VecCraftEnv(num_envs=3, env=CFG)
    opts = [{"tasks": ["ChopTree"]}, None, {"tasks": ["EatBread", "EatBread"]}]
    vobs, _ = vec.reset(seed=[10, 20, 30], options=opts)
    for i, s in enumerate([10, 20, 30]):
        o, info = CraftEnv(CFG).reset(seed=s, options=opts[i])
        np.testing.assert_array_equal(vobs[i], o)
        assert list(vec.tasks[i]) == info["tasks"]


# --- validation ----------------------------------------------------------------------------
@pytest.mark.parametrize("actions, match", [
    (np.zeros(B - 1, dtype=np.int64), "shape"),
    (np.zeros((B, 1), dtype=np.int64), "shape"),
    (3, "shape"),
    (None, "shape"),
    (np.zeros(B, dtype=np.float64), "float64"),
    (np.full(B, "1"), "<U1"),
    (np.ones(B, dtype=bool), "bool"),
    (np.full(B, 6), "6"),
    (np.array([0] * (B - 1) + [-1]), r"actions\[11\] = -1"),
    ([0.5] * B, "float"),
])
def test_step_rejects_bad_actions(actions: Any, match: str) -> None:
    vec = VecCraftEnv(num_envs=B, env=CFG)
    vec.reset(seed=0)
    before = vec.obs.copy()
    with pytest.raises(ValueError, match=match):
        vec.step(actions)
    np.testing.assert_array_equal(vec.obs, before)
    assert not vec.steps.any()


def test_step_accepts_lists_and_int_arrays() -> None:
    vec = VecCraftEnv(num_envs=4, env=CFG)
    vec.reset(seed=0)
    vec.step([0, 1, 2, 3])
    vec.step(np.array([4, 5, 0, 1], dtype=np.uint8))
    assert vec.steps.tolist() == [2] * 4


@pytest.mark.parametrize("kwargs, match", [
    ({"seed": [1, 2]}, "seed"),
    ({"options": [None]}, "options"),
    ({"indices": [4]}, "indices"),
    ({"options": {"tasks": ["Fly"]}}, "Fly"),
])
def test_reset_rejects_bad_arguments(kwargs: dict[str, Any], match: str) -> None:
    vec = VecCraftEnv(num_envs=4, env=CFG)
    with pytest.raises(ValueError, match=match):
        vec.reset(**kwargs)


def test_num_envs_must_be_positive() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        VecConfig(num_envs=0)
