"""NetworkPolicy.act on at most SMALL_BATCH frames runs its convolutions without oneDNN
(faster on a batch of one, the policy node's), and leaves torch's oneDNN setting as it was;
the actions are those of the same frames in a larger batch (with oneDNN)."""

from __future__ import annotations

import numpy as np
import torch

from case_agent.evaluate import EvalConfig, make_episodes
from case_agent.model import CaseModel, ModelConfig
from case_agent.network_policy import SMALL_BATCH, NetworkPolicy


def test_small_batches_act_without_onednn_and_as_a_large_batch_does() -> None:
    torch.manual_seed(0)
    policy = NetworkPolicy(CaseModel(ModelConfig()), k=4, greedy=True)
    eps = make_episodes(EvalConfig(seed=3, episodes=12))
    goals = np.stack([e.goal for e in eps])
    first = np.stack([e.reference[0] for e in eps])
    policy.begin(eps, first)
    seen: list[bool] = []
    conv = policy.model.g.convs[0]
    hook = conv.register_forward_hook(lambda *_: seen.append(torch.backends.mkldnn.enabled))
    try:
        for t in range(3):
            obs = np.stack([e.reference[min(t, e.T)] for e in eps])
            big, big_idx = policy.act(obs, t)
            assert seen.pop() is True  # 12 frames: with oneDNN
            for i in range(len(eps)):
                one, one_idx = policy.act(obs[i:i + 1], t, rows=np.array([i]))
                assert seen.pop() is False  # one frame: without
                assert one[0] == big[i] and one_idx[0] == big_idx[i]
            assert torch.backends.mkldnn.enabled is True  # restored
    finally:
        hook.remove()
    assert SMALL_BATCH >= 1 and goals.shape[0] > SMALL_BATCH
