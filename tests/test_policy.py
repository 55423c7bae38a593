"""case_agent.network_policy.NetworkPolicy at test time, with a known additive encoder
g(a, b) = phi(b) - phi(a): the plan fed to the policy is W = g(U_t, U_N) - g(R_I, R_T) for
CASE, CPV's to-do from the reference or from the own goal, and the latent progress p is
the reference frame that matches the agent's state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from case_agent.model import CaseModel, ModelConfig, to_input
from case_agent.network_policy import NetworkPolicy
from craft_sim import OBS_SHAPE

EMBED = 8
pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


def frames(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, *OBS_SHAPE), dtype=np.uint8)


class Additive:
    """phi: a fixed random linear map of a frame; g(a, b) = phi(b) - phi(a)."""

    def __init__(self) -> None:
        gen = torch.Generator().manual_seed(0)
        self.proj = torch.randn(3 * OBS_SHAPE[0] * OBS_SHAPE[1], EMBED, generator=gen)

    def phi(self, uint8_frames: np.ndarray) -> torch.Tensor:
        return to_input(torch.from_numpy(uint8_frames)).flatten(1) @ self.proj

    def __call__(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        return second.flatten(1) @ self.proj - first.flatten(1) @ self.proj


def policy_with_plans(variant: str, **kwargs: object) -> tuple[NetworkPolicy, Additive, list]:
    torch.manual_seed(0)
    model = CaseModel(ModelConfig(variant=variant, embed_dim=EMBED, hidden=16))
    enc = Additive()
    model.encode_pairs = enc
    plans: list[torch.Tensor] = []
    real = model.logits
    model.logits = lambda plan, current: plans.append(plan.clone()) or real(plan, current)
    return NetworkPolicy(model, **kwargs), enc, plans


@pytest.mark.parametrize("progress", ("reference", "latent"))
def test_case_plan_is_w_with_the_waypoint_of_the_rule(progress: str) -> None:
    ref = frames(12, 1)  # R_0..R_T, T = 11
    u0, obs, goal = frames(1, 2), frames(1, 3), frames(1, 4)
    policy, enc, plans = policy_with_plans("case_ci", k=3, progress=progress)
    policy.prepare(goal, [ref])
    policy.start(u0)
    t = 4
    _, idx = policy.logits(obs, t)
    if progress == "reference":  # N = T: p = t, I = t + k
        assert idx.tolist() == [t + 3]
    i = int(idx[0])
    want = (enc.phi(goal) - enc.phi(obs)) - (enc.phi(ref[-1:]) - enc.phi(ref[i:i + 1]))
    torch.testing.assert_close(plans[-1], want, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("k", (0, 2, 5))
def test_latent_progress_finds_the_matching_reference_frame(k: int) -> None:
    """With the reference being the agent's own trajectory and U_N = R_T, g(U_t, U_N) is
    closest to g(R_t, R_T): p = t, so I = min(t + k, T)."""
    ref = frames(10, 5)
    policy, _, _ = policy_with_plans("case", k=k, progress="latent")
    policy.prepare(ref[-1:], [ref])
    policy.start(ref[:1])
    for t in range(len(ref)):
        _, idx = policy.logits(ref[t:t + 1], 0)  # the step count is ignored in latent mode
        assert idx.tolist() == [min(t + k, 9)], t


@pytest.mark.parametrize("plan_source", ("reference", "goal"))
def test_cpv_plans_from_the_reference_or_from_the_own_goal(plan_source: str) -> None:
    ref = frames(7, 6)
    u0, obs, goal = frames(1, 7), frames(1, 8), frames(1, 9)
    policy, enc, plans = policy_with_plans("cpv_full", k=4, plan_source=plan_source)
    policy.prepare(goal, [ref])
    policy.start(u0)
    policy.logits(obs, 2)
    whole = (enc.phi(ref[-1:]) - enc.phi(ref[:1]) if plan_source == "reference"
             else enc.phi(goal) - enc.phi(u0))
    want = whole - (enc.phi(obs) - enc.phi(u0))  # what is left = whole - done
    torch.testing.assert_close(plans[-1], want, rtol=1e-4, atol=1e-3)


def test_cpv_goal_variant_defaults_to_the_goal() -> None:
    policy, _, _ = policy_with_plans("cpv_goal", k=4)
    assert policy.plan_source == "goal"
    policy, _, _ = policy_with_plans("cpv_full", k=4)
    assert policy.plan_source == "reference"


def test_latent_lookahead_skips_reference_frames_where_nothing_moves() -> None:
    """A reference that stands still for its first 4 frames: the fixed rule's waypoint
    (k = 2) is a frame the agent is already at (W = 0); the latent lookahead takes the first
    frame whose embedding has moved as far as the reference's k-step moves do on average."""
    distinct = frames(6, 11)
    ref = np.concatenate([np.repeat(distinct[:1], 4, axis=0), distinct[1:]])  # A A A A B ..
    fixed, _, _ = policy_with_plans("case", k=2, progress="latent")
    latent, _, _ = policy_with_plans("case", k=2, progress="latent", lookahead="latent")
    for policy in (fixed, latent):
        policy.prepare(ref[-1:], [ref])
        policy.start(ref[:1])
    assert fixed.logits(ref[:1], 0)[1].tolist() == [2]
    assert latent.logits(ref[:1], 0)[1].tolist() == [4]
    # Where every frame differs, it stays ahead of p and within the reference.
    for t in range(4, len(ref)):
        i = int(latent.logits(ref[t:t + 1], 0)[1][0])
        assert t < i <= len(ref) - 1 or i == t == len(ref) - 1, (t, i)
    with pytest.raises(ValueError, match="lookahead"):
        policy_with_plans("case", k=2, lookahead="adaptive")
