"""NetworkPolicy.prepare + start on a batch of one (what the policy node does: the
reference's work before the episode's first observation, the first frame when it comes)
are begin in two halves, and a sample_seed makes an episode's sampled actions independent of the
episodes played before it (so that any simulator + policy pair plays an episode alike)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from case_agent.model import CaseModel, ModelConfig
from case_agent.network_policy import NetworkPolicy
from craft_sim.oneshot.session import EpisodeSettings, SimSession, make_reference


def play(policy: NetworkPolicy, session: SimSession, seed: int, split: str = "",
         two_halves: bool = False, sample_seed: int | None = None) -> list[int]:
    start = session.reset(seed=seed, split=split)
    ref = make_reference(start.tasks, seed, 0)
    if two_halves:
        policy.prepare(start.goal_image[None], [ref.frames], np.array([start.expert_length]),
                       sample_seed)
        policy.start(start.obs[None])
    else:
        # The one-shot episode the simulator started, with the served reference.
        episode = replace(start.episode, reference=ref.frames, reference_actions=ref.actions)
        policy.begin([episode], start.obs[None], sample_seed=sample_seed)
    obs, t, actions = start.obs, 0, []
    while session.active:
        a = int(policy.act(obs[None], t)[0][0])
        actions.append(a)
        out = session.step(a)
        obs, t = out.obs, t + 1
        if out.done:
            session.end(out.reason)
    return actions


@pytest.fixture(scope="module")
def model() -> CaseModel:
    torch.manual_seed(0)
    return CaseModel(ModelConfig(variant="case_ci_l", embed_dim=16, hidden=16)).eval()


def settings() -> EpisodeSettings:
    return EpisodeSettings(min_tasks=1, max_tasks=1, max_steps=25)


@pytest.mark.parametrize("variant", ["case_ci_l", "cpv_goal"])
def test_prepare_then_start_is_begin(variant: str) -> None:
    torch.manual_seed(1)
    m = CaseModel(ModelConfig(variant=variant, embed_dim=16, hidden=16)).eval()
    one = play(NetworkPolicy(m, k=4, greedy=True), SimSession(settings()), 3)
    two = play(NetworkPolicy(m, k=4, greedy=True), SimSession(settings()), 3, two_halves=True)
    assert one == two and len(one) == 25


def test_a_sample_seed_makes_an_episode_independent_of_the_ones_before(model) -> None:
    fresh = play(NetworkPolicy(model, k=4), SimSession(settings()), 5, sample_seed=5)
    # The same episode after two others on the same agent (its sampler moved on).
    agent, session = NetworkPolicy(model, k=4), SimSession(settings())
    play(agent, session, 6, sample_seed=6)
    play(agent, session, 7, sample_seed=7)
    again = play(agent, session, 5, two_halves=True, sample_seed=5)
    assert again == fresh
    # Without one, the sampler goes on: the actions differ (sampled, not argmax).
    agent = NetworkPolicy(model, k=4)
    play(agent, SimSession(settings()), 6)
    assert play(agent, SimSession(settings()), 5) != fresh
    assert len(set(fresh)) > 1


def test_start_without_prepare_is_refused(model) -> None:
    policy = NetworkPolicy(model, k=4)
    with pytest.raises(RuntimeError, match="prepare"):
        policy.start(np.zeros((1, 33, 30, 3), dtype=np.uint8))
