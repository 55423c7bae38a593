"""The expert planner: every plan is replayed in CraftEnv and must end in success exactly at
its last action; unsolvable maps are named as such; clearing and side-effect avoidance."""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from craft_sim import CraftConfig, CraftEnv
from craft_sim.oneshot.expert import (ExpertFailure, Plan, Unsolvable, check_plan, solve,
                                      unsolvable_reason)
from craft_sim.world.tasks import SKILLS, sample_tasks
from craft_sim.world.world import World, sample_world

UP, RIGHT, DOWN, LEFT, PICKUP, DROP = range(6)
EVENTS = ("tree_chopped", "rock_broken", "house_built", "bread_made", "bread_eaten")
SKILL_EVENT = {"ChopTree": "tree_chopped", "ChopRock": "rock_broken",
               "BuildHouse": "house_built", "MakeBread": "bread_made",
               "EatBread": "bread_eaten"}
NO_LIMIT = 100_000


def layout(agent: Sequence[int], objects: Sequence[Sequence[Any]] = (),
           holding: str | None = None) -> dict[str, Any]:
    objs = [list(o) for o in objects]
    if holding is not None:
        objs.append([holding, agent[0], agent[1]])
    return {"agent": list(agent), "objects": objs, "holding": holding, "hunger": 1.0}


def env_at(world: World, tasks: Sequence[str]) -> CraftEnv:
    env = CraftEnv(CraftConfig(max_steps=NO_LIMIT))
    env.reset(seed=0, options={"layout": world.to_layout(), "tasks": list(tasks)})
    return env


def run_to_success(env: CraftEnv, actions: Sequence[int]) -> dict[str, Any]:
    """Step `actions`: success (terminated) must come at the last one and not before."""
    assert len(actions) > 0
    info: dict[str, Any] = {}
    for i, a in enumerate(actions):
        _, _, terminated, truncated, info = env.step(int(a))
        assert not truncated
        if i < len(actions) - 1:
            assert not terminated and not info["success"], (
                f"success at step {i + 1} of {len(actions)}: the plan has trailing actions")
        else:
            assert terminated and info["success"], (
                f"no success after all {len(actions)} actions: events {info['events']}")
    return info


def replay(world: World, tasks: Sequence[str], plan: Plan) -> dict[str, Any]:
    """Replay a plan made from a fresh world in a fresh env built from its layout."""
    assert check_plan(world, tasks, plan.actions)
    env = env_at(world, tasks)
    info = run_to_success(env, plan.actions)
    assert env.world == plan.world, "the plan's final world differs from the env's"
    return info


def solve_random(seed: int, tasks: Sequence[str], max_maps: int = 50) -> tuple[World, Plan, int]:
    """Solve `tasks` on random maps from `seed`, skipping unsolvable ones (counted)."""
    rng = np.random.default_rng(seed)
    for skipped in range(max_maps):
        world = sample_world(rng, tasks)
        try:
            return world, solve(world, tasks), skipped
        except Unsolvable:
            assert unsolvable_reason(world, tasks) is not None
    raise AssertionError(f"{max_maps} unsolvable maps in a row for {tasks}")


# --- random maps ---------------------------------------------------------------------------
@pytest.mark.parametrize("skill", SKILLS)
def test_every_skill_alone(skill: str) -> None:
    skipped = 0
    for seed in range(40):
        world, plan, bad = solve_random(1000 + seed, [skill])
        skipped += bad
        info = replay(world, [skill], plan)
        assert info["events"][SKILL_EVENT[skill]] >= 1
    assert skipped <= 4, f"{skipped} unsolvable maps for {skill} alone"


REPEATS = [
    ["EatBread"] * 3,
    ["BuildHouse", "BuildHouse", "ChopTree", "ChopTree"],
    ["ChopRock"] * 3,
    ["MakeBread", "MakeBread", "EatBread", "EatBread"],
    ["MakeBread", "EatBread", "EatBread", "EatBread"],
    ["ChopTree", "BuildHouse", "BuildHouse", "BuildHouse"],
    ["ChopTree"] * 8,
    ["EatBread"] * 8,
    ["ChopRock", "ChopRock", "ChopRock", "BuildHouse", "BuildHouse", "ChopTree", "MakeBread",
     "EatBread"],
]


@pytest.mark.parametrize("tasks", REPEATS, ids=lambda t: "+".join(
    f"{n}x{k}" for k, n in sorted(Counter(t).items())))
def test_lists_with_repeats(tasks: list[str]) -> None:
    for seed in range(20):
        world, plan, _ = solve_random(2000 + seed, tasks)
        info = replay(world, tasks, plan)
        for skill, n in Counter(tasks).items():
            assert info["events"][SKILL_EVENT[skill]] >= n


def test_random_eight_skill_lists() -> None:
    rng = np.random.default_rng(3)
    for seed in range(60):
        tasks = sample_tasks(rng, 8)
        world, plan, _ = solve_random(3000 + seed, tasks)
        replay(world, tasks, plan)


def test_mid_episode_states() -> None:
    """Walk randomly in the env, then solve what is left of the list from env.world; the
    env (which counts events from the start of the episode) must succeed exactly at the
    plan's last action."""
    rng = np.random.default_rng(4)
    solved = unsolvable = 0
    for episode in range(80):
        size = int(rng.integers(1, 7))
        tasks = sample_tasks(rng, size)
        env = CraftEnv(CraftConfig(max_steps=NO_LIMIT))
        env.reset(seed=episode, options={"tasks": list(tasks)})
        info: dict[str, Any] = {"success": False}
        for _ in range(int(rng.integers(5, 60))):
            # Random moves with pickups and drops mixed in, so tools are held and moved.
            _, _, terminated, _, info = env.step(int(rng.choice(6, p=[.2, .2, .2, .2, .1, .1])))
            if terminated:
                break
        if info["success"]:
            continue
        events = info["events"]
        left = []
        for skill, n in Counter(tasks).items():
            left += [skill] * max(0, n - events[SKILL_EVENT[skill]])
        assert left
        world = env.world
        try:
            plan = solve(world, left)
        except Unsolvable:
            unsolvable += 1
            continue
        assert env.world is world and check_plan(world, left, plan.actions)
        run_to_success(env, plan.actions)
        solved += 1
    assert solved >= 50 and unsolvable <= 5, (solved, unsolvable)


def test_already_done_list_is_an_empty_plan() -> None:
    world = World.from_layout(layout([0, 0], [["bread", 0, 1]]))
    world.step(RIGHT)
    assert world.events[EVENTS.index("bread_eaten")] == 1
    # solve() counts from the world's current events: EatBread again needs a new bread.
    with pytest.raises(Unsolvable, match="EatBread"):
        solve(world, ["EatBread"])
    assert solve(world, []).actions == []


def test_demo_lengths_within_the_reference_means() -> None:
    """The reference expert averages 24 steps for 2 skills and 45 for 4 (spec)."""
    rng = np.random.default_rng(5)
    for size, bound in ((2, 24), (4, 45)):
        lengths = []
        while len(lengths) < 200:
            tasks = sample_tasks(rng, size)
            world = sample_world(rng, tasks)
            try:
                plan = solve(world, tasks)
            except Unsolvable:
                continue
            assert check_plan(world, tasks, plan.actions)
            lengths.append(len(plan.actions))
        assert np.mean(lengths) < bound, (size, np.mean(lengths))


def test_no_expert_failure_on_random_maps() -> None:
    rng = np.random.default_rng(6)
    unsolvable = 0
    for _ in range(150):
        tasks = sample_tasks(rng, int(rng.integers(1, 9)))
        world = sample_world(rng, tasks)
        try:
            plan = solve(world, tasks)
        except Unsolvable:
            unsolvable += 1
            continue
        except ExpertFailure as e:  # pragma: no cover - the failure itself is the report
            pytest.fail(f"expert failed on a solvable map: {e}; layout {world.to_layout()}")
        assert check_plan(world, tasks, plan.actions)
    assert unsolvable < 15


# --- hand-made unsolvable maps ------------------------------------------------------------
# The axe walled in by rocks in corner (0, 0); the hammer walled in by trees in (9, 9).
TOOLS_WALLED = [["axe", 0, 0], ["rock", 0, 1], ["rock", 1, 0],
                ["hammer", 9, 9], ["tree", 8, 9], ["tree", 9, 8]]


def test_tools_walled_in_each_other_s_blockers() -> None:
    world = World.from_layout(layout([5, 5], TOOLS_WALLED + [
        ["tree", 3, 3], ["rock", 6, 2], ["wheat", 2, 7], ["sticks", 7, 4], ["bread", 4, 8]]))
    with pytest.raises(Unsolvable, match=r"ChopTree.*axe"):
        solve(world, ["ChopTree"])
    for skill, tool in (("ChopRock", "hammer"), ("BuildHouse", "hammer"),
                        ("MakeBread", "axe")):
        with pytest.raises(Unsolvable, match=rf"{skill}.*{tool}"):
            solve(world, [skill])
    # Only the unsolvable part is named; the reachable bread is not a problem.
    reason = unsolvable_reason(world, ["EatBread", "ChopTree"])
    assert reason is not None and "ChopTree" in reason and "EatBread" not in reason
    replay(world, ["EatBread"], solve(world, ["EatBread"]))


def test_target_walled_in_without_a_usable_tool() -> None:
    # The wheat is walled in by rocks; the axe is free but the hammer is walled in by rocks.
    objects = [["wheat", 0, 0], ["rock", 0, 1], ["rock", 1, 0], ["axe", 5, 0],
               ["hammer", 9, 9], ["rock", 8, 9], ["rock", 9, 8], ["tree", 4, 4]]
    world = World.from_layout(layout([5, 5], objects))
    with pytest.raises(Unsolvable, match=r"MakeBread.*wheat"):
        solve(world, ["MakeBread"])
    with pytest.raises(Unsolvable, match="ChopRock"):
        solve(world, ["ChopRock"])
    replay(world, ["ChopTree"], solve(world, ["ChopTree"]))
    # With no hammer at all, the same wall holds.
    no_hammer = World.from_layout(layout([5, 5], objects[:4] + [["tree", 4, 4]]))
    with pytest.raises(Unsolvable, match=r"MakeBread.*wheat"):
        solve(no_hammer, ["MakeBread"])


def test_not_enough_bread() -> None:
    objects = [["bread", 2, 2], ["bread", 7, 7], ["tree", 4, 4], ["rock", 5, 1]]
    world = World.from_layout(layout([0, 0], objects))
    with pytest.raises(Unsolvable, match=r"EatBread x3.*only 2"):
        solve(world, ["EatBread"] * 3)
    replay(world, ["EatBread"] * 2, solve(world, ["EatBread"] * 2))
    # A wheat without a reachable axe does not help ...
    walled_axe = objects + [["wheat", 6, 3], ["axe", 9, 0], ["rock", 8, 0], ["rock", 9, 1]]
    with pytest.raises(Unsolvable, match="EatBread"):
        solve(World.from_layout(layout([0, 0], walled_axe)), ["EatBread"] * 3)
    # ... but with a free axe it becomes the third bread.
    free_axe = World.from_layout(layout([0, 0], objects + [["wheat", 6, 3], ["axe", 9, 0]]))
    info = replay(free_axe, ["EatBread"] * 3, solve(free_axe, ["EatBread"] * 3))
    assert info["events"]["bread_made"] >= 1


# --- hand-made solvable maps that need clearing -----------------------------------------
def test_axe_walled_by_rocks_hammer_free() -> None:
    objects = [["axe", 0, 0], ["rock", 0, 1], ["rock", 1, 0], ["hammer", 6, 6],
               ["tree", 3, 8], ["wheat", 7, 2]]
    world = World.from_layout(layout([5, 5], objects))
    assert unsolvable_reason(world, ["ChopTree"]) is None
    plan = solve(world, ["ChopTree"])
    info = replay(world, ["ChopTree"], plan)
    assert info["events"]["rock_broken"] >= 1 and info["events"]["tree_chopped"] == 1
    replay(world, ["MakeBread"], solve(world, ["MakeBread"]))


@pytest.mark.parametrize("corner", [True, False], ids=["corner", "middle"])
def test_tree_walled_by_rocks(corner: bool) -> None:
    if corner:
        walls = [["tree", 0, 0], ["rock", 0, 1], ["rock", 1, 0]]
    else:
        walls = [["tree", 4, 4], ["rock", 3, 4], ["rock", 5, 4], ["rock", 4, 3], ["rock", 4, 5]]
    objects = walls + [["axe", 8, 1], ["hammer", 1, 8]]
    world = World.from_layout(layout([9, 9], objects))
    assert unsolvable_reason(world, ["ChopTree"]) is None
    info = replay(world, ["ChopTree"], solve(world, ["ChopTree"]))
    assert info["events"]["rock_broken"] >= 1
    # Holding the axe at the start changes nothing: the hammer is still needed first.
    held = World.from_layout(layout([9, 9], walls + [["hammer", 1, 8]], holding="axe"))
    info = replay(held, ["ChopTree"], solve(held, ["ChopTree"]))
    assert info["events"]["rock_broken"] >= 1


def test_hammer_walled_by_trees_axe_free() -> None:
    objects = [["hammer", 9, 9], ["tree", 8, 9], ["tree", 9, 8], ["axe", 2, 2],
               ["rock", 4, 6], ["sticks", 0, 7]]
    world = World.from_layout(layout([5, 0], objects))
    for tasks in (["ChopRock"], ["BuildHouse", "BuildHouse"]):
        info = replay(world, tasks, solve(world, tasks))
        assert info["events"]["tree_chopped"] >= 1


# --- side effects ----------------------------------------------------------------------------
# The agent at (5, 0) holding a tool; the target at (5, 4); a side-effect object at (5, 2).
# The straight path takes 4 steps; the detour through row 4 or 6 takes 6.
SIDE_EFFECT_CASES = [
    ("axe", "bread", "tree", "ChopTree"),
    ("axe", "wheat", "tree", "ChopTree"),
    ("axe", "house", "wheat", "MakeBread"),
    ("hammer", "sticks", "rock", "ChopRock"),
    ("hammer", "bread", "sticks", "BuildHouse"),
    ("hammer", "house", "rock", "ChopRock"),
]


@pytest.mark.parametrize("held,obstacle,target,skill", SIDE_EFFECT_CASES)
def test_detour_around_side_effects(held: str, obstacle: str, target: str, skill: str) -> None:
    world = World.from_layout(layout([5, 0], [[obstacle, 5, 2], [target, 5, 4]], holding=held))
    plan = solve(world, [skill])
    info = replay(world, [skill], plan)
    assert len(plan.actions) == 6, plan.actions
    assert info["events"] == {e: int(e == SKILL_EVENT[skill]) for e in EVENTS}
    assert plan.world.hunger == 1.0
    assert plan.world.cells[52] == world.cells[52], "the obstacle was disturbed"


def test_side_effect_only_when_unavoidable() -> None:
    """A bread in a corridor of rocks is eaten when there is no other way."""
    walls = [["rock", 4, c] for c in range(10)] + [["rock", 6, c] for c in range(10)]
    world = World.from_layout(layout([5, 0], walls + [["bread", 5, 2], ["tree", 5, 4]],
                                     holding="axe"))
    plan = solve(world, ["ChopTree"])
    info = replay(world, ["ChopTree"], plan)
    assert len(plan.actions) == 4 and info["events"]["bread_eaten"] == 1


def test_pickup_path_avoids_bread() -> None:
    """Empty-handed, fetching the axe also goes around the bread."""
    world = World.from_layout(layout([5, 0], [["bread", 5, 1], ["axe", 5, 2], ["tree", 9, 2]]))
    plan = solve(world, ["ChopTree"])
    info = replay(world, ["ChopTree"], plan)
    assert info["events"]["bread_eaten"] == 0
    assert plan.world.hunger == 1.0


# --- the plans themselves, pinned ----------------------------------------------------------
# sha256 of every plan (or unsolvable reason) below, recorded from the expert before its rule
# facts moved into rules.yaml: a refactor of the expert must not change a single action.
PINNED_PLANS_SHA256 = "1d1271a9b59bc4af0dfdf78baeb74649a5be9164206fd4d33c8426ce968dfbca"
PINNED_UNSOLVABLE = 48


def _walled_world(rng: np.random.Generator) -> World:
    """A map crowded with rocks and trees, so that tools and targets are often walled in."""
    types = rng.choice(8, size=int(rng.integers(30, 60)),
                       p=[.35, .03, .35, .03, .06, .06, .02, .1])
    positions = rng.permutation(100)[: len(types) + 1]
    cells: list[tuple[int, ...]] = [()] * 100
    for t, cell in zip(types.tolist(), positions[1:].tolist()):
        cells[cell] = (t,)
    return World(cells, int(positions[0]))


def test_plans_for_seeded_maps_are_pinned() -> None:
    """300 seeded states (random resets, crowded maps, each after up to 30 random actions,
    so tools are sometimes held): the hash of every plan and every unsolvable reason."""
    digest = hashlib.sha256()
    rng = np.random.default_rng(20240610)
    unsolvable = 0
    for i in range(300):
        tasks = sample_tasks(rng, int(rng.integers(1, 9)))
        world = _walled_world(rng) if i % 3 == 2 else sample_world(rng, tasks)
        for _ in range(int(rng.integers(0, 30))):
            world.step(int(rng.choice(6, p=[.2, .2, .2, .2, .1, .1])))
        try:
            actions = solve(world, tasks).actions
        except Unsolvable as e:
            unsolvable += 1
            digest.update(f"unsolvable {e}\n".encode())
            continue
        digest.update((",".join(map(str, actions)) + "\n").encode())
    assert unsolvable == PINNED_UNSOLVABLE
    assert digest.hexdigest() == PINNED_PLANS_SHA256


def test_rule_facts_the_expert_reads_come_from_the_tables() -> None:
    """What the expert knows beyond BFS (tools, undoing a move, what a tool clears, what a
    tool makes) is derived from rules.yaml; here it is checked against the spec."""
    from craft_sim.world.rules import RULES

    obj = RULES.type_index
    assert RULES.tools == (obj("axe"), obj("hammer"))
    assert [RULES.reverse_move(a) for a in (UP, RIGHT, DOWN, LEFT)] == [DOWN, LEFT, UP, RIGHT]
    assert RULES.cleared_by(obj("axe")) == (obj("tree"),)
    assert RULES.cleared_by(obj("hammer")) == (obj("rock"),)
    # Bread from wheat with the axe, a house from sticks with the hammer; a chopped tree's
    # sticks are not "made" (the tree is a blocker: clearing it is a step of its own).
    made = {RULES.objects[t]: [(RULES.objects[s], RULES.objects[k]) for s, k in
                                RULES.made_from(t)] for t in range(RULES.n_types)}
    assert made == {"rock": [], "hammer": [], "tree": [], "axe": [],
                    "bread": [("wheat", "axe")], "sticks": [], "house": [("sticks", "hammer")],
                    "wheat": []}


def test_expert_names_no_skill_object_or_move() -> None:
    """expert.py takes every rule fact from the tables: no skill or object name appears
    in it as a string, and no rules constant (AXE, HAMMER, ...) is imported."""
    import ast
    import inspect

    from craft_sim.oneshot import expert
    from craft_sim.world.rules import RULES

    tree = ast.parse(inspect.getsource(expert))
    names = set(RULES.objects) | set(RULES.skills) | set(RULES.actions)
    strings = {n.value for n in ast.walk(tree)
               if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    assert not names & strings
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                for a in n.names}
    assert not imported & {"ROCK", "HAMMER", "TREE", "AXE", "BREAD", "STICKS", "HOUSE", "WHEAT"}
