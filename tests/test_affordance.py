"""craft_sim.world.affordance: the no-op mask from an observation equals what stepping the true
world does, and is never all-True."""

from __future__ import annotations

import numpy as np

from craft_sim import CraftEnv, World
from craft_sim.world.affordance import noop_actions, noop_mask
from craft_sim.world.rules import DOWN, DROP, LEFT, PICKUP, RIGHT, UP


def test_mask_from_images_matches_the_true_world_on_random_rollouts() -> None:
    env = CraftEnv()
    rng = np.random.default_rng(0)
    checked = skipped = 0
    for episode in range(6):
        obs, _ = env.reset(seed=episode)
        for _ in range(150):
            truth = noop_actions(env.world)
            got = noop_mask(obs[None])[0]
            if got.any() or truth.any():
                if not got.any():
                    skipped += 1  # an ambiguous image: nothing masked
                else:
                    assert np.array_equal(got, truth)
                    checked += 1
            assert not truth.all()
            obs, _, term, trunc, _ = env.step(int(rng.integers(6)))
            if term or trunc:
                break
    assert checked > 200 and skipped < checked // 10


def test_known_cases() -> None:
    # Agent in the top-left corner, a rock to its right, nothing held, an empty cell below.
    w = World.from_layout({"agent": [0, 0], "objects": [["rock", 0, 1]], "holding": None,
                           "hunger": 1.0})
    m = noop_actions(w)
    assert m[UP] and m[LEFT] and m[RIGHT] and not m[DOWN]
    assert m[PICKUP] and m[DROP]  # nothing to pick up, nothing to drop
    # Holding the hammer, the rock can be broken: not a no-op; drop is possible here.
    w = World.from_layout({"agent": [0, 0], "objects": [["rock", 0, 1], ["hammer", 0, 0]],
                           "holding": "hammer", "hunger": 1.0})
    m = noop_actions(w)
    assert not m[RIGHT] and not m[DROP] and m[PICKUP]


def test_a_policy_with_mask_noop_never_picks_a_noop() -> None:
    import torch

    from case_agent.model import CaseModel, ModelConfig
    from case_agent.network_policy import NetworkPolicy

    torch.manual_seed(0)
    model = CaseModel(ModelConfig(variant="case_ci", embed_dim=8, hidden=8))
    with torch.no_grad():  # make the untrained policy insist on one action: "left"
        model.policy[-1].bias.copy_(torch.tensor([0.0, 0.0, 0.0, 50.0, 0.0, 0.0]))
    env = CraftEnv()
    obs, _ = env.reset(options={"layout": {"agent": [3, 0], "objects": [], "holding": None,
                                           "hunger": 1.0}, "tasks": ["EatBread"]})
    frames = np.stack([obs, obs])
    for greedy in (True, False):
        plain = NetworkPolicy(model, k=1, progress="reference", greedy=greedy)
        masked = NetworkPolicy(model, k=1, progress="reference", greedy=greedy, mask_noop=True)
        for p in (plain, masked):
            p.prepare(obs[None], [frames])
            p.start(obs[None])
        assert plain.act(obs[None], 0)[0][0] == LEFT  # off the grid: changes nothing
        assert masked.act(obs[None], 0)[0][0] not in (LEFT, PICKUP, DROP)
