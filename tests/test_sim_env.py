"""CraftEnv as a gymnasium env: the checker, gymnasium.make, determinism, reset sampling
(spec Part 1, "Reset"), and input validation."""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Any

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import craft_sim
from craft_sim import CraftConfig, CraftEnv, sample_world
from craft_sim.world.tasks import minimum_counts
from sim_helpers import OBJECTS, PICKUP, type_counts


def test_gymnasium_env_checker_passes() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings too
        warnings.filterwarnings("ignore", message=".*alternative render modes.*")
        check_env(CraftEnv())
        check_env(CraftEnv(render_mode="rgb_array"))


def test_gymnasium_make_after_import() -> None:
    assert craft_sim.ENV_ID == "CraftWorld-v0"
    env = gymnasium.make("CraftWorld-v0", render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs, info = env.reset(seed=1)
        assert env.observation_space.contains(obs)
        assert set(info) >= {"events", "tasks", "success", "step"}
        for a in range(6):
            obs, reward, terminated, truncated, info = env.step(a)
            assert env.observation_space.contains(obs)
            assert isinstance(reward, float)
            assert isinstance(terminated, bool) and isinstance(truncated, bool)
        frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert isinstance(env.unwrapped, CraftEnv)
    # The wrapped env and a plain one with the same seed see the same episode.
    plain = CraftEnv()
    np.testing.assert_array_equal(env.reset(seed=9)[0], plain.reset(seed=9)[0])
    env.close()


def test_spaces() -> None:
    env = CraftEnv()
    assert env.action_space == gymnasium.spaces.Discrete(6)
    assert env.observation_space.shape == (33, 30, 3)
    assert env.observation_space.dtype == np.uint8


# --- determinism -----------------------------------------------------------------------
def _rollout(seed: int, n_steps: int = 300) -> list[Any]:
    env = CraftEnv(CraftConfig(min_tasks=1, max_tasks=2, max_steps=60))
    rng = np.random.default_rng(1000 + seed)  # the actions; the same for equal seeds
    obs, info = env.reset(seed=seed)
    trace: list[Any] = [(obs, info)]
    for _ in range(n_steps):
        out = env.step(int(rng.integers(6)))
        trace.append(out)
        if out[2] or out[3]:
            trace.append(env.reset())
    return trace


def _assert_same(a: Any, b: Any) -> None:
    if isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    else:
        assert a == b


@pytest.mark.parametrize("seed", [0, 1, 12345])
def test_same_seed_same_trajectory(seed: int) -> None:
    a, b = _rollout(seed), _rollout(seed)
    assert len(a) == len(b) > 300
    _assert_same(a, b)
    # The rollouts cross episode boundaries, so the re-seeded generator is covered too.
    assert sum(1 for x in a if len(x) == 2) > 2


def test_different_seeds_differ() -> None:
    obs = [CraftEnv().reset(seed=s)[0] for s in range(20)]
    assert len({o.tobytes() for o in obs}) == 20
    a, b = _rollout(0, 50), _rollout(1, 50)
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a, b))


def test_reset_without_seed_continues_the_generator() -> None:
    env = CraftEnv()
    first, _ = env.reset(seed=4)
    second, _ = env.reset()
    assert not np.array_equal(first, second)
    again = CraftEnv()
    again.reset(seed=4)
    np.testing.assert_array_equal(again.reset()[0], second)


# --- reset sampling ----------------------------------------------------------------------
def _check_reset_world(env: CraftEnv, tasks: list[str]) -> Counter:
    world = env.world
    counts = type_counts(env)
    n = sum(counts.values())
    mins = minimum_counts(tasks)
    assert 15 <= n <= 24
    for t, name in enumerate(OBJECTS):
        assert counts[name] >= max(1, int(mins[t])), (name, tasks)
    for name in ("hammer", "axe", "house"):
        assert counts[name] == 1, (name, tasks)
    occupied = [c for c, contents in enumerate(world.cells) if contents]
    assert all(len(world.cells[c]) == 1 for c in occupied)  # distinct cells
    assert world.agent not in occupied
    assert len(occupied) == n
    assert world.hunger == 1.0 and world.holding == -1
    assert world.events == [0] * 5
    return counts


def test_reset_sampling_over_many_seeds() -> None:
    env = CraftEnv()
    sizes = Counter()
    for seed in range(600):
        _, info = env.reset(seed=seed)
        assert info["step"] == 0 and not info["success"]
        counts = _check_reset_world(env, info["tasks"])
        sizes[sum(counts.values())] += 1
    assert set(sizes) == set(range(15, 25))  # every size 15..24 occurs
    assert max(sizes.values()) < 3 * min(sizes.values())  # roughly uniform


@pytest.mark.parametrize("tasks, minimum", [
    (["ChopTree"] * 3, {"tree": 3, "axe": 1}),
    (["ChopRock"] * 8, {"rock": 8, "hammer": 1}),
    (["EatBread"] * 5, {"bread": 5}),
    (["BuildHouse"] * 4 + ["ChopRock"] * 4, {"sticks": 4, "rock": 4, "hammer": 1}),
    (["MakeBread", "MakeBread", "EatBread", "EatBread"], {"wheat": 2, "bread": 2}),
])
def test_reset_meets_task_minimums(tasks: list[str], minimum: dict[str, int]) -> None:
    env = CraftEnv()
    for seed in range(150):
        _, info = env.reset(seed=seed, options={"tasks": tasks})
        assert info["tasks"] == sorted(tasks)
        counts = _check_reset_world(env, tasks)
        for name, k in minimum.items():
            assert counts[name] >= k


def test_sixteen_skill_minimums_can_exceed_fifteen_objects() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        world = sample_world(rng, ["ChopTree"] * 16)
        counts = world.object_counts()
        assert counts[OBJECTS.index("tree")] >= 16
        assert 23 <= counts.sum() <= 24


def test_fill_follows_the_type_probabilities() -> None:
    # Over many maps, the extra objects (beyond one of each type) are rock .25, tree .25,
    # bread .1, sticks .2, wheat .2 and never hammer, axe or house.
    rng = np.random.default_rng(0)
    extra = Counter()
    for _ in range(2000):
        counts = sample_world(rng).object_counts()
        for t, name in enumerate(OBJECTS):
            extra[name] += int(counts[t]) - 1
    total = sum(extra.values())
    expected = {"rock": .25, "hammer": 0, "tree": .25, "axe": 0, "bread": .1, "sticks": .2,
                "house": 0, "wheat": .2}
    for name, p in expected.items():
        assert abs(extra[name] / total - p) < 0.02, name


def test_agent_start_is_uniform_enough() -> None:
    rng = np.random.default_rng(1)
    starts = Counter(sample_world(rng).agent for _ in range(3000))
    assert len(starts) == 100


# --- validation ----------------------------------------------------------------------------
@pytest.mark.parametrize("action, match", [
    (6, "6"), (-1, "-1"), (100, "100"), (1.0, "float"), (2.5, "float"), ("1", "str"),
    (True, "bool"), (False, "bool"), (None, "None"), ([1], "list"), (np.float32(1), "float32"),
    (np.array([1, 2]), "ndarray"),
])
def test_step_rejects_bad_actions(action: Any, match: str) -> None:
    env = CraftEnv()
    env.reset(seed=0)
    layout = env.layout()
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert env.layout() == layout and env.steps == 0  # nothing happened


@pytest.mark.parametrize("action", [0, 5, np.int64(3), np.uint8(4), np.array(2), np.int32(1)])
def test_step_accepts_integer_actions(action: Any) -> None:
    env = CraftEnv()
    env.reset(seed=0)
    env.step(action)
    assert env.steps == 1


def test_step_before_reset() -> None:
    with pytest.raises(RuntimeError, match="reset"):
        CraftEnv().step(PICKUP)


def test_unknown_skill_in_reset_options() -> None:
    env = CraftEnv()
    with pytest.raises(ValueError, match="ChopWood"):
        env.reset(seed=0, options={"tasks": ["ChopTree", "ChopWood"]})
    with pytest.raises(ValueError, match="options.tasks"):
        env.reset(seed=0, options={"tasks": "ChopTree"})  # a string, not a list


def test_unknown_skill_in_config() -> None:
    with pytest.raises(ValueError, match="BakeCake"):
        CraftConfig(tasks=("EatBread", "BakeCake"))
    with pytest.raises(ValueError, match="BakeCake"):
        CraftEnv(tasks=("BakeCake",))


def test_config_tasks_are_used() -> None:
    env = CraftEnv(CraftConfig(tasks=("EatBread", "ChopTree")))
    for seed in range(5):
        _, info = env.reset(seed=seed)
        assert info["tasks"] == ["ChopTree", "EatBread"]
    # reset options override the config
    _, info = env.reset(seed=0, options={"tasks": ["MakeBread"]})
    assert info["tasks"] == ["MakeBread"]


@pytest.mark.parametrize("lo, hi", [(0, 2), (3, 2)])
def test_config_rejects_bad_task_sizes(lo: int, hi: int) -> None:
    with pytest.raises(ValueError, match="min_tasks"):
        CraftConfig(min_tasks=lo, max_tasks=hi)


def test_config_task_sizes_are_used() -> None:
    env = CraftEnv(CraftConfig(min_tasks=3, max_tasks=4))
    sizes = {len(env.reset(seed=s)[1]["tasks"]) for s in range(60)}
    assert sizes == {3, 4}


def test_unknown_reset_option() -> None:
    with pytest.raises(ValueError, match="mapp"):
        CraftEnv().reset(seed=0, options={"mapp": {}})


def test_config_and_overrides_are_exclusive() -> None:
    with pytest.raises(ValueError, match="config"):
        CraftEnv(CraftConfig(), max_steps=3)


@pytest.mark.parametrize("field,value", [("max_steps", 2.5), ("max_steps", True),
                                         ("min_tasks", "2"), ("max_tasks", 3.0)])
def test_config_integers_must_be_integers(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"config.{field} must be an integer"):
        CraftConfig(**{field: value})


def test_a_task_list_longer_than_the_rules_know_is_refused_before_its_names_are_read():
    """No size limit once: a reset, get_reference or goal with 100,000 skill names blocked
    a node for about a minute."""
    from collections.abc import Sequence

    from craft_sim.world.tasks import MAX_LIST_SIZE, parse_tasks

    class Untouchable(Sequence):
        """A list from outside of n names, none of which may be read (too long: refused
        before any name is looked at, however long it is)."""

        def __init__(self, n: int) -> None:
            self.n = n

        def __len__(self) -> int:
            return self.n

        def __getitem__(self, i: int) -> str:
            raise AssertionError(f"name {i} of a list too long was read")

    assert MAX_LIST_SIZE == 16  # the largest size with a step limit in the rules
    assert len(parse_tasks(["ChopTree"] * 16)) == 16
    for n in (17, 100_000):
        with pytest.raises(ValueError, match=rf"^EpisodeGoal.tasks has {n} skills: at most "
                                             r"16 \(the largest task list the rules have a "
                                             r"step limit for\)$"):
            parse_tasks(Untouchable(n), "EpisodeGoal.tasks")
        with pytest.raises(ValueError, match=f"has {n} skills"):
            parse_tasks(["ChopTree"] * (n - 1) + ["Fly"], "EpisodeGoal.tasks")
    with pytest.raises(ValueError, match="at most 16"):
        CraftEnv(CraftConfig(tasks=("ChopTree",) * 17))


def test_a_refusal_quotes_a_huge_input_string_truncated():
    """A 20 MB skill name was quoted whole in the refusal, which a node then re-sent as its
    last warning twice a second (it grew by 200 MiB)."""
    from craft_sim.world.rules import RULES
    from craft_sim.world.tasks import parse_tasks

    name = "F" * 20_000_000
    for refuse in (lambda: parse_tasks([name]), lambda: parse_tasks(name),
                   lambda: RULES.type_index(name)):
        with pytest.raises(ValueError) as e:
            refuse()
        assert len(str(e.value)) < 400, len(str(e.value))
        assert "'FFFFFFFF" in str(e.value) and "(20000000 characters)" in str(e.value)
    with pytest.raises(ValueError, match=r"unknown skill 'Fly' in tasks"):
        parse_tasks(["Fly"])  # a short one whole
