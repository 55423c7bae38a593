"""Agent.prepare_episode + start_episode (what the policy node does: the reference's work
before the episode's first observation, the first frame when it comes) are begin_episode
in two halves, and a sample_seed makes an episode's sampled actions independent of the
episodes played before it (so that any simulator + policy pair plays an episode alike)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from case_agent.agent import Agent
from case_agent.model import CaseModel, ModelConfig
from craft_sim.session import EpisodeSettings, SimSession, make_reference


def play(agent: Agent, session: SimSession, seed: int, split: str = "",
         two_halves: bool = False, sample_seed: int | None = None) -> list[int]:
    start = session.reset(seed=seed, split=split)
    ref = make_reference(start.tasks, seed, 0)
    if two_halves:
        agent.prepare_episode(start.goal_image, ref.frames, start.expert_length, sample_seed)
        agent.start_episode(start.obs)
    else:
        agent.begin_episode(start.obs, start.goal_image, ref.frames, start.expert_length,
                            sample_seed=sample_seed)
    obs, t, actions = start.obs, 0, []
    while session.active:
        a = agent.act(obs, t)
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
    one = play(Agent(m, greedy=True), SimSession(settings()), 3)
    two = play(Agent(m, greedy=True), SimSession(settings()), 3, two_halves=True)
    assert one == two and len(one) == 25


def test_a_sample_seed_makes_an_episode_independent_of_the_ones_before(model) -> None:
    fresh = play(Agent(model), SimSession(settings()), 5, sample_seed=5)
    # The same episode after two others on the same agent (its sampler moved on).
    agent, session = Agent(model), SimSession(settings())
    play(agent, session, 6, sample_seed=6)
    play(agent, session, 7, sample_seed=7)
    again = play(agent, session, 5, two_halves=True, sample_seed=5)
    assert again == fresh
    # Without one, the sampler goes on: the actions differ (sampled, not argmax).
    agent = Agent(model)
    play(agent, SimSession(settings()), 6)
    assert play(agent, SimSession(settings()), 5) != fresh
    assert len(set(fresh)) > 1


def test_start_without_prepare_is_refused(model) -> None:
    agent = Agent(model)
    with pytest.raises(RuntimeError, match="prepare_episode"):
        agent.start_episode(np.zeros((33, 30, 3), dtype=np.uint8))
