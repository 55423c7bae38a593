"""Layouts: the round trip env.layout() -> reset(options={"layout": L}), and every bad
layout raising a ValueError that names what is wrong."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from craft_sim import CraftEnv, World
from sim_helpers import PICKUP, make_layout, random_crowded_layout


@pytest.mark.parametrize("seed", range(5))
def test_layout_round_trip_through_random_play(seed: int) -> None:
    env, copy = CraftEnv(), CraftEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    held_seen = False
    for t in range(200):
        obs, *_ = env.step(int(rng.integers(6)))
        if t % 10:
            continue
        layout = json.loads(json.dumps(env.layout()))  # plain JSON survives
        obs2, info2 = copy.reset(seed=123, options={"layout": layout, "tasks": env.tasks})
        np.testing.assert_array_equal(obs2, obs)
        assert copy.layout() == layout
        assert copy.world.cells == env.world.cells
        assert info2["tasks"] == list(env.tasks)
        if layout["holding"] is not None:
            held_seen = True
            assert [layout["holding"], *layout["agent"]] in layout["objects"]
    if not held_seen:  # make sure the held case is covered for every seed
        env.reset(seed=seed, options={"layout": make_layout((1, 1), [["axe", 1, 1]])})
        env.step(PICKUP)
        layout = env.layout()
        assert layout["holding"] == "axe" and ["axe", 1, 1] in layout["objects"]
        np.testing.assert_array_equal(copy.reset(options={"layout": layout})[0],
                                      env.step(PICKUP)[0])


def test_layout_round_trip_on_crowded_layouts() -> None:
    rng = np.random.default_rng(8)
    env = CraftEnv()
    for _ in range(30):
        layout = random_crowded_layout(rng)
        obs, _ = env.reset(seed=0, options={"layout": layout})
        out = env.layout()
        assert sorted(map(tuple, out["objects"])) == sorted(map(tuple, layout["objects"]))
        assert out["agent"] == layout["agent"] and out["holding"] == layout["holding"]
        assert out["hunger"] == layout["hunger"]
        np.testing.assert_array_equal(env.reset(seed=1, options={"layout": out})[0], obs)


def test_layout_schema() -> None:
    env = CraftEnv()
    env.reset(seed=0, options={"layout": make_layout((3, 4), [["tree", 0, 0], ["sticks", 9, 9]],
                                                      "hammer", 0.5)})
    assert env.layout() == {
        "agent": [3, 4],
        "objects": [["tree", 0, 0], ["sticks", 9, 9], ["hammer", 3, 4]],
        "holding": "hammer",
        "hunger": 0.5,
    }


def test_layout_defaults() -> None:
    env = CraftEnv()
    env.reset(seed=0, options={"layout": {"agent": [0, 0], "objects": []}})
    assert env.world.holding == -1 and env.world.hunger == 1.0
    assert env.layout()["holding"] is None


def test_layout_reset_ignores_the_seeded_map_but_keeps_tasks_sampling() -> None:
    env = CraftEnv()
    layout = make_layout((2, 2), [["bread", 2, 3]])
    a, info_a = env.reset(seed=1, options={"layout": layout})
    b, info_b = env.reset(seed=2, options={"layout": layout})
    np.testing.assert_array_equal(a, b)
    assert 2 <= len(info_a["tasks"]) <= 8 and 2 <= len(info_b["tasks"]) <= 8


GOOD = make_layout((5, 5), [["tree", 0, 0], ["axe", 5, 5]])


def _with(**changes: Any) -> dict[str, Any]:
    layout = json.loads(json.dumps(GOOD))
    layout.update(changes)
    return layout


BAD_LAYOUTS = [
    (_with(objects=[["unicorn", 1, 1]]), "unicorn"),
    (_with(objects=[["Tree", 1, 1]]), "Tree"),
    (_with(objects=[[3, 1, 1]]), r"objects\[0\]"),
    (_with(objects=[["tree", 10, 1]]), r"\[10, 1\]"),
    (_with(objects=[["rock", 1, -1]]), r"\[1, -1\]"),
    (_with(objects=[["tree", 0, 0], ["rock", 0, 0]]), "two blocking"),
    (_with(objects=[["tree", 2, 2], ["tree", 2, 2]]), r"\[2, 2\]"),
    (_with(objects=[["tree", 1, 1, 1]]), r"objects\[0\]"),
    (_with(objects=[["tree", 1.0, 1]]), r"objects\[0\]"),
    (_with(objects="tree"), "objects"),
    (_with(agent=[10, 0], objects=[]), "agent"),
    (_with(agent=[0, 10], objects=[]), r"\[0, 10\]"),
    (_with(agent=[0], objects=[]), "agent"),
    (_with(agent=[True, 0], objects=[]), "agent"),
    (_with(agent=[0, 0], objects=[["rock", 0, 0]], holding=None), "rock"),
    (_with(objects=[["tree", 5, 5]], holding="tree"), "'tree' cannot be picked up"),
    (_with(objects=[["bread", 5, 5]], holding="bread"), "cannot be picked up"),
    (_with(objects=[["house", 5, 5]], holding="house"), "house"),
    (_with(holding="shovel"), "shovel"),
    (_with(holding=3), "holding"),
    (_with(objects=[["axe", 1, 1]], holding="axe"), "agent's cell"),
    (_with(hunger=1.5), "hunger"),
    (_with(hunger=-0.1), "hunger"),
    (_with(hunger="full"), "hunger"),
    (_with(hunger=True), "hunger"),
    (_with(colour="red"), "colour"),
    ({"objects": []}, "agent"),
    ({"agent": [0, 0]}, "objects"),
    ([["agent", 0, 0]], "mapping"),
]


@pytest.mark.parametrize("layout, match", BAD_LAYOUTS)
def test_bad_layouts_raise_value_error_naming_the_problem(layout: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        World.from_layout(layout)
    with pytest.raises(ValueError, match=match):
        CraftEnv().reset(seed=0, options={"layout": layout})


def test_the_good_layout_is_good() -> None:
    # The bad layouts above are each one change away from this one.
    env = CraftEnv()
    env.reset(seed=0, options={"layout": GOOD})
    assert env.layout()["holding"] is None
    env.reset(seed=0, options={"layout": _with(holding="axe")})
    assert env.layout()["holding"] == "axe"
