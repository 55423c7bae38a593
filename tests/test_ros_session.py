"""The ROS-free logic behind the nodes: SimSession (sim_node), ReferenceStore
(reference_server) and the policy node's ExpertPolicy."""

from __future__ import annotations

import numpy as np
import pytest
from case_agent.expert_policy import ExpertPolicy
from craft_sim.oneshot.expert import solve
from craft_sim.world.render import render_observation
from craft_sim.world.rules import RULES
from craft_sim.oneshot.session import EpisodeSettings, ReferenceStore, Rejected, SimSession
from craft_sim.oneshot.split import split_of
from craft_sim.world.tasks import remaining_tasks
from craft_sim.oneshot.waypoint import waypoint_index
from craft_sim.world.world import World


def test_reset_is_seeded_and_goal_is_the_expert_final_frame():
    a, b = SimSession(EpisodeSettings()), SimSession(EpisodeSettings())
    s1, s2 = a.reset(seed=5), b.reset(seed=5)
    assert s1.tasks == s2.tasks and s1.expert_length == s2.expert_length
    np.testing.assert_array_equal(s1.obs, s2.obs)
    np.testing.assert_array_equal(s1.goal_image, s2.goal_image)
    # The goal is the last frame of an expert solution in the episode's own map.
    world = World.from_layout(a.env.layout())
    plan = solve(world, s1.tasks)
    assert len(plan.actions) == s1.expert_length
    np.testing.assert_array_equal(render_observation(plan.world), s1.goal_image)
    # Episode ids increase; seed -1 takes the next seeds.
    assert (s1.episode_id, a.reset().episode_id, a.reset().episode_id) == (1, 2, 3)
    assert a.next_seed == 2


def test_reset_split_tasks_and_refusals():
    s = SimSession(EpisodeSettings(min_tasks=2, max_tasks=4))
    start = s.reset(seed=0, split="test")
    assert start.split == "test" and split_of(start.tasks) == "test"
    assert 2 <= len(start.tasks) <= 4
    for kwargs, problem in [({"tasks": ["ChopTree", "Fly"]}, "unknown skill 'Fly'"),
                            ({"split": "dev"}, "split must be"),
                            ({"seed": -2}, "seed must be"),
                            ({"seed": 2**63}, r"seed must be at most 9223372036854775807"),
                            ({"seed": 0, "index": 2**32}, r"index must be in 0\.\.4294967295"),
                            ({"seed": 0, "index": -1}, "index must be in")]:
        with pytest.raises(ValueError, match=problem):
            s.reset(**kwargs)
    assert s.episode_id == 1 and s.active  # a refused reset changes nothing
    # The next seed (first_seed + resets with seed -1) must fit the messages' int64 too.
    edge = SimSession(EpisodeSettings(min_tasks=1, max_tasks=1), first_seed=2**63 - 1)
    assert edge.reset().seed == 2**63 - 1
    with pytest.raises(ValueError, match=r"the next seed"):
        edge.reset()
    # A split with no multiset of the drawn size is refused, not redrawn forever.
    small = SimSession(EpisodeSettings(min_tasks=1, max_tasks=1, test_fraction=0.95))
    with pytest.raises(ValueError, match="no training multisets of size 1"):
        small.reset(seed=0, split="train")
    train = ("ChopTree",) * 2 if split_of(("ChopTree",) * 2) == "train" else None
    if train:
        with pytest.raises(ValueError, match="belong to the 'train' split"):
            s.reset(tasks=train, split="test")


def test_step_checks_and_step_limit():
    s = SimSession(EpisodeSettings(max_steps=3))
    ep = s.reset(tasks=["EatBread"], seed=2).episode_id
    for args, kind in [((ep, 0, 6), "invalid_action"), ((ep + 1, 0, 4), "wrong_episode"),
                       ((ep, 1, 4), "future_step")]:
        with pytest.raises(Rejected) as r:
            s.check(*args)
        assert r.value.kind == kind
    assert s.check(ep, 0, 4) == 4
    out = s.step(4)
    assert (out.step, out.done) == (1, False)
    with pytest.raises(Rejected, match="stale action for step 0") as r:
        s.check(ep, 0, 4)
    assert r.value.kind == "stale_step"
    s.step(5)
    out = s.step(4)
    assert (out.done, out.reason, out.success) == (True, "step_limit", False)
    end = s.end(out.reason)
    assert (end.steps, end.reason) == (3, "step_limit")
    with pytest.raises(Rejected) as r:
        s.check(ep, 3, 4)
    assert r.value.kind == "no_episode"


def test_reference_store_caches_evicts_and_serves_waypoints():
    store = ReferenceStore(capacity=2, seed=0, first_id=10)
    r1, cached = store.get(["EatBread", "ChopTree"], 3)
    assert not cached and r1.reference_id == 10 and r1.tasks == ("ChopTree", "EatBread")
    assert r1.frames.shape == (r1.T + 1, 33, 30, 3) and len(r1.actions) == r1.T
    again, cached = store.get(["ChopTree", "EatBread"], 3)
    assert cached and again is r1
    i, ref = store.waypoint(10, 2, 5, 4)
    assert ref is r1 and i == waypoint_index(2, 5, r1.T, 4)
    r2, _ = store.get(["EatBread"], 3)
    store.get(["ChopTree", "EatBread"], 3)  # r1 used last: r2 goes first
    store.get(["ChopRock"], 1)
    assert 10 in store and r2.reference_id not in store and len(store) == 2
    with pytest.raises(KeyError, match=f"unknown reference_id {r2.reference_id}"):
        store.waypoint(r2.reference_id, 0, 5, 4)
    with pytest.raises(ValueError, match="n_estimate must be >= 1"):
        store.waypoint(10, 0, 0, 4)
    with pytest.raises(ValueError, match="unknown skill"):
        store.get(["Fly"], 0)
    # A smaller capacity drops the least recently used at once.
    r3, _ = store.get(["ChopRock"], 1)  # the most recently used
    store.resize(1)
    assert len(store) == 1 and r3.reference_id in store and 10 not in store
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        store.resize(0)
    # A reference's map differs from the episode map of the same seed.
    sim = SimSession(EpisodeSettings())
    sim.reset(tasks=["ChopTree", "EatBread"], seed=3)
    assert not np.array_equal(sim.current.obs, r1.frames[0])


def begun_expert(s: SimSession, k: int = 4) -> ExpertPolicy:
    """An expert begun on the session's episode (a batch of one, as in the policy node)."""
    expert = ExpertPolicy(k)
    expert.begin([s.current.episode], s.current.obs[None])
    return expert


def expert_action(expert: ExpertPolicy, s: SimSession) -> int:
    # The expert plans from the PRIVILEGED state; the image it is also given goes unused.
    actions, _ = expert.act(s.current.obs[None], s.env.steps, states=[s.state()])
    return int(actions[0])


def test_expert_policy_solves_from_the_published_state():
    s = SimSession(EpisodeSettings())
    start = s.reset(seed=11)
    expert = begun_expert(s)
    steps = 0
    while s.active:
        s.step(expert_action(expert, s))
        assert expert.problems() == []
        steps += 1
    assert s.env.success and steps == start.expert_length
    assert expert.plans == 1  # the plan was kept: the states were the predicted ones


def test_expert_policy_replans_after_a_divergence():
    s = SimSession(EpisodeSettings())
    s.reset(tasks=["ChopTree", "EatBread"], seed=4)
    expert = begun_expert(s)
    expert_action(expert, s)
    s.step(5)  # not what the expert said (a drop with empty hands does nothing)
    while s.active:
        s.step(expert_action(expert, s))
    assert s.env.success and expert.plans >= 2


def test_remaining_tasks():
    events = {"tree_chopped": 1, "rock_broken": 0, "house_built": 0, "bread_made": 0,
              "bread_eaten": 3}
    done = [events[name] for name in RULES.events]
    assert remaining_tasks(["ChopTree", "ChopTree", "EatBread", "ChopRock"], done) == (
        "ChopRock", "ChopTree")
