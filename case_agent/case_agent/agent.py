"""One episode at a time, for the ROS policy node: the BatchPolicy of evaluation with a
batch of one, so that both give the same actions for the same inputs.

    agent = Agent.from_checkpoint("case_agent/checkpoints/default.pt", progress="latent")
    agent.begin_episode(first_obs, goal_image, reference_frames)   # R_0..R_T
    i = agent.waypoint_index(t, obs)        # I, from the agent's own progress estimate
    a = agent.act(obs, t)                   # uses g(R_I, R_T) from the reference frames
    a, i = agent.act_and_waypoint(obs, t)   # the action and the I it used (None for CPV)
    a = agent.act_with_waypoint(obs, r_i, r_t)   # or with frames served from elsewhere
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from .model import CaseModel, to_input, waypoint_embedding
from .policy import BatchPolicy

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "default.pt"
_ROW = np.zeros(1, dtype=np.int64)


class Agent:
    def __init__(self, model: CaseModel, k: int = 4, progress: str = "latent",
                 greedy: bool = False, seed: int = 0, plan_source: str | None = None,
                 mask_noop: bool = False) -> None:
        self.policy = BatchPolicy(model, k=k, progress=progress, greedy=greedy, seed=seed,
                                  plan_source=plan_source, mask_noop=mask_noop)
        self.started = False
        self.prepared = False  # prepare_episode done, start_episode not yet

    @classmethod
    def from_checkpoint(cls, path: str | Path = DEFAULT_CHECKPOINT, k: int | None = None,
                        progress: str | None = None, **kwargs: object) -> Agent:
        """Load a checkpoint (ValueError naming the file if it is missing or bad). k and
        progress default to the policy it records (checkpoint.policy_defaults: the k the
        model was trained with; latent where it records no mode)."""
        payload = load_checkpoint(path)
        model = model_from_checkpoint(payload, path)
        recorded = policy_defaults(payload, path)
        return cls(model, k=recorded.k if k is None else k,
                   progress=recorded.progress if progress is None else progress, **kwargs)

    @property
    def k(self) -> int:
        return self.policy.k

    @property
    def progress(self) -> str:
        return self.policy.progress

    def begin_episode(self, first_obs: np.ndarray, goal_image: np.ndarray,
                      reference_frames: np.ndarray, expert_length: int | None = None,
                      sample_seed: int | None = None) -> None:
        """prepare_episode, then start_episode."""
        self.prepare_episode(goal_image, reference_frames, expert_length, sample_seed)
        self.start_episode(first_obs)

    def prepare_episode(self, goal_image: np.ndarray, reference_frames: np.ndarray,
                        expert_length: int | None = None,
                        sample_seed: int | None = None) -> None:
        """What needs no first frame (most of the work: the reference's embeddings), so a
        node can do it before the episode's first observation; start_episode completes it.
        sample_seed: restart the sampler from this seed (None: it goes on), so that an
        episode's sampled actions do not depend on the episodes played before it."""
        self.started = False
        self.policy.prepare(goal_image[None], [reference_frames],
                            None if expert_length is None else np.array([expert_length]))
        if sample_seed is not None:
            self.policy.generator.manual_seed(int(sample_seed))
        self.reference_length = len(reference_frames) - 1
        self.prepared = True

    def start_episode(self, first_obs: np.ndarray) -> None:
        """The episode's first frame U_0, after prepare_episode."""
        if not self.prepared:
            raise RuntimeError("Agent: call prepare_episode() (or begin_episode()) first")
        self.policy.first_frames(first_obs[None])
        self.prepared = False
        self.started = True

    def _check(self) -> None:
        if not self.started:
            raise RuntimeError("Agent: call begin_episode() first")

    def n_estimate(self, t: int) -> int:
        """N for the waypoint rule p = round(t * T / N): the expert length in 'oracle'
        mode, T in 'reference' mode; 'latent' mode does not use N (T is returned)."""
        self._check()
        return int(self.policy.N[0])

    def waypoint_index(self, t: int, obs: np.ndarray) -> int:
        self._check()
        p = self.policy
        if p.cpv:
            raise ValueError("CPV models do not use waypoints")
        with torch.no_grad():
            x = to_input(torch.from_numpy(np.ascontiguousarray(obs[None])))
            g_current = p.model.encode_pairs(x, p.goal)
            return int(p.waypoints(x, g_current, np.array([t]), _ROW)[0])

    def act(self, obs: np.ndarray, t: int) -> int:
        self._check()
        with torch.inference_mode():
            return int(self.policy.act(obs[None], t, _ROW)[0])

    def act_and_waypoint(self, obs: np.ndarray, t: int) -> tuple[int, int | None]:
        """(action, I): the action of `act` and the waypoint index it used (from the same
        BatchPolicy.logits call, so it is the one the action came from); None for a CPV
        model, which uses no waypoint."""
        self._check()
        p = self.policy
        with torch.inference_mode():  # no autograd bookkeeping on the single-step path
            logits, idx = p.logits(obs[None], t, _ROW)
            action = int(p.choose(logits, obs[None])[0])
        return action, None if idx is None else int(idx[0])

    @torch.no_grad()
    def act_with_waypoint(self, obs: np.ndarray, r_i: np.ndarray, r_t: np.ndarray) -> int:
        """The action given the waypoint frames R_I, R_T (as a waypoint server sends)."""
        self._check()
        p = self.policy
        if p.cpv:
            return self.act(obs, 0)
        g = p.model.encode_pairs
        x = to_input(torch.from_numpy(np.ascontiguousarray(obs[None])))
        w = waypoint_embedding(g(x, p.goal), g(to_input(torch.from_numpy(r_i[None].copy())),
                                               to_input(torch.from_numpy(r_t[None].copy()))))
        return int(p.choose(p.model.logits(w, x), obs[None])[0])
