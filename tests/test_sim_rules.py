"""The transition rules of shared/craft_world_spec.md, Part 1, one by one, on hand-built
layouts; plus events, success and truncation (Part 2)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from craft_sim import CraftConfig, CraftEnv
from sim_helpers import (
    DOWN, DROP, EVENTS, LEFT, OBJECTS, PICKUP, PICKUPABLE, RIGHT, UP, block, contents,
    env_from_layout, make_layout, type_counts,
)

A = (5, 5)          # the agent's start in most layouts
EAST = (5, 6)       # the cell a RIGHT move from A leads to
NO_EVENTS = dict.fromkeys(EVENTS, 0)
OBJ = {name: i for i, name in enumerate(OBJECTS)}


def events_with(**counts: int) -> dict[str, int]:
    return {**NO_EVENTS, **counts}


# --- moves -------------------------------------------------------------------------------
@pytest.mark.parametrize("action, expected", [(UP, (4, 5)), (RIGHT, (5, 6)), (DOWN, (6, 5)),
                                              (LEFT, (5, 4))])
def test_moves_change_row_and_col(action: int, expected: tuple[int, int]) -> None:
    env, _, _ = env_from_layout(make_layout(A))
    env.step(action)
    assert env.world.agent_pos == expected


OFF_GRID = (
    [((0, c), UP) for c in (0, 4, 9)] + [((9, c), DOWN) for c in (0, 4, 9)]
    + [((r, 0), LEFT) for r in (0, 4, 9)] + [((r, 9), RIGHT) for r in (0, 4, 9)]
)


@pytest.mark.parametrize("start, action", OFF_GRID)
@pytest.mark.parametrize("holding", [None, "axe"])
def test_move_off_the_grid_does_nothing(start: tuple[int, int], action: int,
                                        holding: str | None) -> None:
    # Objects next to the agent on the grid, so that a wrap-around would show.
    objects = [["bread", start[0], (start[1] + 9) % 10], ["bread", (start[0] + 9) % 10, start[1]]]
    env, obs0, _ = env_from_layout(make_layout(start, objects, holding))
    layout0 = env.layout()
    obs, reward, terminated, truncated, info = env.step(action)
    assert env.world.agent_pos == start
    assert env.layout() == layout0
    np.testing.assert_array_equal(obs, obs0)
    assert info["events"] == NO_EVENTS and info["step"] == 1
    assert (reward, terminated, truncated) == (0.0, False, False)


# --- blocking objects --------------------------------------------------------------------
@pytest.mark.parametrize("holding", [None, "hammer", "sticks"])
def test_tree_blocks_without_axe(holding: str | None) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [["tree", *EAST]], holding))
    obs, *_, info = env.step(RIGHT)
    assert env.world.agent_pos == A
    assert contents(env, *EAST) == Counter(tree=1)
    assert info["events"] == NO_EVENTS
    np.testing.assert_array_equal(obs, obs0)


def test_tree_with_axe_becomes_sticks_and_agent_enters() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["tree", *EAST]], "axe"))
    _, _, _, _, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter(sticks=1)
    assert env.world.holding == OBJ["axe"]
    assert info["events"] == events_with(tree_chopped=1)
    assert env.world.hunger == 1.0


@pytest.mark.parametrize("holding", [None, "axe", "sticks"])
def test_rock_blocks_without_hammer(holding: str | None) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [["rock", *EAST]], holding))
    obs, *_, info = env.step(RIGHT)
    assert env.world.agent_pos == A
    assert contents(env, *EAST) == Counter(rock=1)
    assert info["events"] == NO_EVENTS
    np.testing.assert_array_equal(obs, obs0)


def test_rock_with_hammer_is_removed_and_agent_enters() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["rock", *EAST]], "hammer"))
    _, _, _, _, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter()
    assert type_counts(env) == Counter(hammer=1)
    assert info["events"] == events_with(rock_broken=1)


def test_blocked_move_still_applies_the_other_objects_in_the_cell() -> None:
    # "Moving into a cell first applies each object in that cell": the bread is eaten even
    # though the tree beside it blocks the move.
    env, _, _ = env_from_layout(make_layout(A, [["tree", *EAST], ["bread", *EAST]]))
    _, _, _, _, info = env.step(RIGHT)
    assert env.world.agent_pos == A
    assert contents(env, *EAST) == Counter(tree=1)
    assert env.world.hunger == 0.0
    assert info["events"] == events_with(bread_eaten=1)


# --- food and buildings -------------------------------------------------------------------
@pytest.mark.parametrize("holding", [None, "hammer", "axe", "sticks"])
def test_bread_is_eaten_and_hunger_becomes_zero(holding: str | None) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [["bread", *EAST]], holding))
    assert block(obs0, 10, 0)[..., 2].min() == 255
    obs, *_, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter()
    assert env.world.hunger == 0.0
    assert info["events"] == events_with(bread_eaten=1)
    assert not block(obs, 10, 0).any()
    assert block(obs, *EAST)[1, 1].tolist() == [0, 0, 0]  # no bread sprite any more


@pytest.mark.parametrize("holding", [None, "hammer", "axe", "sticks"])
def test_house_sets_hunger_zero_and_stays(holding: str | None) -> None:
    env, _, _ = env_from_layout(make_layout(A, [["house", *EAST]], holding))
    _, _, _, _, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter(house=1)
    assert env.world.hunger == 0.0
    assert info["events"] == NO_EVENTS
    env.step(RIGHT)  # walk off again: the house is still there
    assert contents(env, *EAST) == Counter(house=1)


def test_sticks_with_hammer_become_a_house() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["sticks", *EAST]], "hammer"))
    obs, *_, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter(house=1)
    assert info["events"] == events_with(house_built=1)
    assert block(obs, *EAST)[2, 2].tolist() == [255, 52, 153]


def test_wheat_with_axe_becomes_bread_not_eaten_that_step() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["wheat", *EAST]], "axe"))
    obs, *_, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter(bread=1)
    assert env.world.hunger == 1.0
    assert info["events"] == events_with(bread_made=1)
    assert block(obs, *EAST)[1, 1].tolist() == [255, 215, 0]
    # Step off and back on: now it is eaten.
    env.step(LEFT)
    _, _, _, _, info = env.step(RIGHT)
    assert contents(env, *EAST) == Counter()
    assert env.world.hunger == 0.0
    assert info["events"] == events_with(bread_made=1, bread_eaten=1)


WALK_OVER = [
    (None, "hammer"), (None, "axe"), (None, "sticks"), (None, "wheat"),
    ("axe", "sticks"), ("axe", "hammer"), ("axe", "axe"),
    ("hammer", "wheat"), ("hammer", "axe"), ("hammer", "hammer"),
    ("sticks", "wheat"), ("sticks", "sticks"), ("sticks", "hammer"),
]


@pytest.mark.parametrize("holding, floor", WALK_OVER)
def test_walking_over_other_things_has_no_effect(holding: str | None, floor: str) -> None:
    env, _, _ = env_from_layout(make_layout(A, [[floor, *EAST]], holding))
    before = type_counts(env)
    _, _, _, _, info = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter({floor: 1})
    assert type_counts(env) == before
    assert env.world.hunger == 1.0
    assert info["events"] == NO_EVENTS
    env.step(RIGHT)  # and it stays behind when the agent walks on
    assert contents(env, *EAST) == Counter({floor: 1})


# --- pickup and drop ------------------------------------------------------------------------
@pytest.mark.parametrize("name", PICKUPABLE)
def test_pickup_takes_a_pickupable_object(name: str) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [[name, *A]]))
    assert not block(obs0, 10, 1).any()
    obs, *_ = env.step(PICKUP)
    assert env.world.holding == OBJ[name]
    assert contents(env, *A) == Counter()
    assert env.layout()["holding"] == name
    assert block(obs, 10, 1).min() == 255  # status: holding something
    np.testing.assert_array_equal(block(obs, *A), block(obs0, *A))  # sprite now held


@pytest.mark.parametrize("name", ["bread", "house", "wheat"])
def test_pickup_ignores_objects_that_cannot_be_picked_up(name: str) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [[name, *A]]))
    obs, *_ = env.step(PICKUP)
    assert env.world.holding == -1
    assert contents(env, *A) == Counter({name: 1})
    np.testing.assert_array_equal(obs, obs0)


def test_pickup_on_an_empty_cell_does_nothing() -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [["axe", *EAST]]))
    obs, *_ = env.step(PICKUP)
    assert env.world.holding == -1
    np.testing.assert_array_equal(obs, obs0)


@pytest.mark.parametrize("held, floor", [("axe", "hammer"), ("hammer", "axe"),
                                         ("sticks", "sticks"), ("axe", "axe")])
def test_pickup_while_holding_does_nothing(held: str, floor: str) -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [[floor, *A]], held))
    obs, *_ = env.step(PICKUP)
    assert env.world.holding == OBJ[held]
    assert contents(env, *A) == Counter({floor: 1})
    np.testing.assert_array_equal(obs, obs0)


def test_pickup_with_two_pickupables_takes_exactly_one() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["sticks", *A], ["axe", *A]]))
    env.step(PICKUP)
    held = OBJECTS[env.world.holding]
    assert held in ("sticks", "axe")
    assert contents(env, *A) == Counter({"sticks": 1, "axe": 1}) - Counter({held: 1})


@pytest.mark.parametrize("name", PICKUPABLE)
def test_drop_on_an_empty_cell(name: str) -> None:
    env, _, _ = env_from_layout(make_layout(A, [], name))
    obs, *_ = env.step(DROP)
    assert env.world.holding == -1
    assert contents(env, *A) == Counter({name: 1})
    assert not block(obs, 10, 1).any()
    env.step(UP)  # walk away: it stays where it was dropped
    assert contents(env, *A) == Counter({name: 1})
    assert type_counts(env) == Counter({name: 1})


@pytest.mark.parametrize("floor", ["hammer", "axe", "sticks", "bread", "house", "wheat"])
def test_drop_on_an_occupied_cell_does_nothing(floor: str) -> None:
    held = "sticks" if floor != "sticks" else "axe"
    env, obs0, _ = env_from_layout(make_layout(A, [[floor, *A]], held))
    obs, *_ = env.step(DROP)
    assert env.world.holding == OBJ[held]
    assert contents(env, *A) == Counter({floor: 1})
    np.testing.assert_array_equal(obs, obs0)


def test_drop_while_holding_nothing_does_nothing() -> None:
    env, obs0, _ = env_from_layout(make_layout(A, [["axe", *EAST]]))
    obs, *_ = env.step(DROP)
    assert env.world.holding == -1 and contents(env, *A) == Counter()
    np.testing.assert_array_equal(obs, obs0)


# --- carrying --------------------------------------------------------------------------------
def test_held_object_moves_with_the_agent() -> None:
    env, _, _ = env_from_layout(make_layout((2, 2), [], "hammer"))
    for step, action in enumerate([RIGHT, RIGHT, DOWN], start=1):
        obs, *_ = env.step(action)
        r, c = env.world.agent_pos
        layout = env.layout()
        assert layout["objects"] == [["hammer", r, c]]
        assert layout["holding"] == "hammer"
        hammer_cells = [(i, j) for i in range(10) for j in range(10)
                        if block(obs, i, j)[0, 2].tolist() == [0, 204, 204]]
        assert hammer_cells == [(r, c)], step
    assert env.world.agent_pos == (3, 4)


def test_held_object_shares_a_cell_with_a_floor_object() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["axe", *EAST]], "hammer"))
    obs, *_ = env.step(RIGHT)
    assert env.world.agent_pos == EAST
    assert contents(env, *EAST) == Counter(axe=1)
    assert sorted(map(tuple, env.layout()["objects"])) == [("axe", 5, 6), ("hammer", 5, 6)]
    b = block(obs, *EAST)
    assert b[0, 0].tolist() == [255, 0, 0]      # agent
    assert b[0, 2].tolist() == [0, 204, 204]    # held hammer
    assert b[2, 1].tolist() == [102, 102, 255]  # axe on the floor
    env.step(RIGHT)  # the hammer leaves with the agent, the axe stays
    assert contents(env, *EAST) == Counter(axe=1)
    assert type_counts(env) == Counter(axe=1, hammer=1)


# --- events and success ----------------------------------------------------------------------
# skill -> (floor objects, holding, actions); the last action completes the skill once.
SKILL_SETUPS = {
    "ChopTree": ([["axe", *A], ["tree", *EAST]], [PICKUP, RIGHT], "tree_chopped"),
    "ChopRock": ([["hammer", *A], ["rock", *EAST]], [PICKUP, RIGHT], "rock_broken"),
    "BuildHouse": ([["hammer", *A], ["sticks", *EAST]], [PICKUP, RIGHT], "house_built"),
    "MakeBread": ([["axe", *A], ["wheat", *EAST]], [PICKUP, RIGHT], "bread_made"),
    "EatBread": ([["bread", *EAST]], [RIGHT], "bread_eaten"),
}


@pytest.mark.parametrize("skill", sorted(SKILL_SETUPS))
def test_each_skill_alone_succeeds_with_reward_one(skill: str) -> None:
    objects, actions, event = SKILL_SETUPS[skill]
    env, _, info = env_from_layout(make_layout(A, objects), tasks=[skill])
    assert info["success"] is False and info["tasks"] == [skill]
    for a in actions[:-1]:
        _, reward, terminated, truncated, info = env.step(a)
        assert (reward, terminated, truncated, info["success"]) == (0.0, False, False, False)
    _, reward, terminated, truncated, info = env.step(actions[-1])
    assert (reward, terminated, truncated, info["success"]) == (1.0, True, False, True)
    assert info["events"] == events_with(**{event: 1})


@pytest.mark.parametrize("skill", sorted(SKILL_SETUPS))
def test_other_skills_events_do_not_count(skill: str) -> None:
    objects, actions, _ = SKILL_SETUPS[skill]
    other = next(s for s in sorted(SKILL_SETUPS) if SKILL_SETUPS[s][2] != SKILL_SETUPS[skill][2])
    env, _, _ = env_from_layout(make_layout(A, objects), tasks=[other])
    for a in actions:
        _, reward, terminated, truncated, info = env.step(a)
        assert (reward, terminated, info["success"]) == (0.0, False, False)


@pytest.mark.parametrize("skill", sorted(SKILL_SETUPS))
def test_repeated_skill_needs_as_many_events(skill: str) -> None:
    # Three copies of the skill's target in a row east of the agent, the tool in hand.
    objects, actions, event = SKILL_SETUPS[skill]
    target = objects[-1][0]
    tool = objects[0][0] if len(objects) == 2 else None
    layout = make_layout((5, 2), [[target, 5, c] for c in (3, 5, 7)], tool)
    env, _, _ = env_from_layout(layout, tasks=[skill] * 3)
    done_at = []
    for step in range(1, 7):
        _, reward, terminated, truncated, info = env.step(RIGHT)
        assert not truncated
        if terminated:
            done_at.append(step)
            assert reward == 1.0 and info["success"]
            break
        assert reward == 0.0 and not info["success"]
        assert info["events"][event] == (step + 1) // 2
    assert done_at == [5]
    assert info["events"][event] == 3


@pytest.mark.parametrize("first", ["EatBread", "ChopRock"])
def test_order_does_not_matter(first: str) -> None:
    # Bread east, rock west of the agent, hammer in hand: do either one first.
    layout = make_layout(A, [["bread", 5, 6], ["rock", 5, 4]], "hammer")
    env, _, _ = env_from_layout(layout, tasks=["ChopRock", "EatBread"])
    actions = [RIGHT, LEFT, LEFT] if first == "EatBread" else [LEFT, RIGHT, RIGHT]
    rewards, terms = [], []
    for a in actions:
        _, reward, terminated, _, info = env.step(a)
        rewards.append(reward)
        terms.append(terminated)
    # EatBread first: the 3rd move breaks the rock. ChopRock first: the 3rd move eats.
    assert rewards == [0.0, 0.0, 1.0] and terms == [False, False, True]
    assert info["events"] == events_with(rock_broken=1, bread_eaten=1)


def test_multiset_with_repeats_needs_every_count() -> None:
    # tasks: MakeBread, EatBread x2. Wheat then bread east of the agent, axe in hand.
    layout = make_layout(A, [["wheat", 5, 6], ["bread", 5, 8]], "axe")
    env, _, _ = env_from_layout(layout, tasks=["EatBread", "MakeBread", "EatBread"])
    seq = [
        (RIGHT, events_with(bread_made=1)),                  # wheat -> bread
        (RIGHT, events_with(bread_made=1)),
        (RIGHT, events_with(bread_made=1, bread_eaten=1)),   # eats the far bread
        (LEFT, events_with(bread_made=1, bread_eaten=1)),
        (LEFT, events_with(bread_made=1, bread_eaten=2)),    # eats the made bread
    ]
    for i, (action, events) in enumerate(seq):
        _, reward, terminated, truncated, info = env.step(action)
        assert info["events"] == events
        last = i == len(seq) - 1
        assert (reward, terminated, truncated) == ((1.0, True, False) if last
                                                   else (0.0, False, False))


def test_reward_is_given_once() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["bread", 5, 6], ["bread", 5, 7]]),
                                tasks=["EatBread"])
    rewards = [env.step(RIGHT)[1] for _ in range(3)]
    assert rewards == [1.0, 0.0, 0.0]


# --- truncation ------------------------------------------------------------------------------
@pytest.mark.parametrize("n_skills, limit", [(1, 90), (2, 90), (3, 160), (4, 160), (5, 280),
                                             (8, 280)])
def test_truncation_at_the_step_limit(n_skills: int, limit: int) -> None:
    # No objects: the task cannot be done; PICKUP on an empty cell changes nothing.
    env, _, _ = env_from_layout(make_layout(A), tasks=["EatBread"] * n_skills)
    for step in range(1, limit + 1):
        _, reward, terminated, truncated, info = env.step(PICKUP)
        assert reward == 0.0 and not terminated
        assert truncated == (step == limit), step
        assert info["step"] == step


def test_random_reset_uses_the_limit_of_its_task_list() -> None:
    env = CraftEnv()
    for seed in range(30):
        _, info = env.reset(seed=seed)
        n = len(info["tasks"])
        assert 2 <= n <= 8
        assert env.step_limit == (90 if n <= 2 else 160 if n <= 4 else 280)


@pytest.mark.parametrize("max_steps", [1, 7, 300])
def test_configurable_max_steps(max_steps: int) -> None:
    env, _, _ = env_from_layout(make_layout(A), tasks=["EatBread"], max_steps=max_steps)
    for step in range(1, max_steps + 1):
        _, _, terminated, truncated, _ = env.step(PICKUP)
        assert not terminated and truncated == (step == max_steps)


def test_success_on_the_last_allowed_step_is_not_truncation() -> None:
    env, _, _ = env_from_layout(make_layout(A, [["bread", 5, 8]]), tasks=["EatBread"],
                                max_steps=3)
    results = [env.step(RIGHT)[1:4] for _ in range(3)]
    assert results == [(0.0, False, False), (0.0, False, False), (1.0, True, False)]


@pytest.mark.parametrize("bad", [0, -5])
def test_max_steps_must_be_positive(bad: int) -> None:
    with pytest.raises(ValueError, match="max_steps"):
        CraftConfig(max_steps=bad)
