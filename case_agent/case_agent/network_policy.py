"""The trained CASE network behind the policy interface (case_agent.policy.Policy): acting
on a batch of episodes (evaluation) or on one (the ROS policy node), the same code, so both
give the same actions.

    policy = NetworkPolicy.from_checkpoint("case_agent/checkpoints/default.pt")
    policy.begin(episodes, first_obs)             # or prepare(...) then start(first_obs)
    actions, indices = policy.act(obs, t, rows)   # and the waypoint index I each used

Waypoint progress modes (how p in I = min(p + k, T) is found at test time):
  oracle     p = round(t * T / N) with N = the length of an expert solution of the
             episode's own map: PRIVILEGED (the agent is not given that solution);
  reference  the same with N = T (assumes the agent is as fast as the reference);
  latent     p = argmin_j || g(U_t, U_N) - g(R_j, R_T) ||: the reference frame whose
             "what is left" embedding matches the agent's; uses nothing privileged.

Lookahead (how far ahead of p the waypoint is):
  fixed      I = min(p + k, T), the paper's rule;
  latent     k chosen per step (the paper's open question): I = the first j > p with
             d_j >= d_p + delta, d_j = || g(U_t, U_N) - g(R_j, R_T) || and delta the mean
             distance of the reference's own k-step moves || g(R_j, R_T) - g(R_j+k, R_T) ||
             (T when there is none): a waypoint as far ahead in the embedding as k
             reference steps are on average, however fast the reference moves there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from craft_sim.world.affordance import noop_mask
from craft_sim.oneshot.waypoint import lookahead_index, progress_index

from .checkpoint import load_checkpoint, model_from_checkpoint, policy_defaults
from .model import CaseModel, cpv_todo, to_input, waypoint_embedding
from .policy import DEFAULT_CHECKPOINT, LOOKAHEADS, PROGRESS_MODES, Policy, State

# At most this many frames per act, the convolutions run without oneDNN (mkldnn): on a
# handful of 33x30 frames its per-call cost is more than its speed-up (one frame, the
# policy node's batch: 0.77 against 0.94 ms p50 per act; from 16 frames on oneDNN is 3x
# faster; docs/benchmarks.md, issue 11).
SMALL_BATCH = 4


class NetworkPolicy(Policy):
    needs_state = False  # it sees what the agent sees: the images

    def __init__(self, model: CaseModel, k: int, progress: str = "latent",
                 greedy: bool = False, seed: int = 0, plan_source: str | None = None,
                 mask_noop: bool = False, lookahead: str = "fixed",
                 temperature: float = 1.0) -> None:
        if lookahead not in LOOKAHEADS:
            raise ValueError(f"lookahead must be one of {LOOKAHEADS}, got {lookahead!r}")
        if progress not in PROGRESS_MODES:
            raise ValueError(f"progress must be one of {PROGRESS_MODES}, got {progress!r}")
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        if not (math.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be a finite number > 0, got {temperature}")
        self.model = model.eval()
        self.k = int(k)
        self.progress = progress
        self.lookahead = lookahead
        self.greedy = greedy
        # Sampled actions come from softmax(logits / temperature); 1 is the protocol's (CPV's)
        # plain softmax.
        self.temperature = float(temperature)
        self.mask_noop = mask_noop  # this project's option: see craft_sim.world.affordance
        self.cpv = model.config.is_cpv
        # CPV plans from the reference (cpv_full) or from the episode's own goal (cpv_goal).
        if plan_source is not None and not model.config.is_cpv:
            raise ValueError(f"plan_source is a CPV model's (its to-do from the reference or "
                             f"the goal); this model is {model.config.variant}")
        if plan_source is None:
            plan_source = "goal" if model.config.variant == "cpv_goal" else "reference"
        if plan_source not in ("reference", "goal"):
            raise ValueError(f"plan_source must be 'reference' or 'goal', got {plan_source!r}")
        self.plan_source = plan_source
        self.generator = torch.Generator().manual_seed(seed)
        self._prepared = self._started = False

    @classmethod
    def from_checkpoint(cls, path: str | Path = DEFAULT_CHECKPOINT, k: int | None = None,
                        progress: str | None = None, **kwargs: object) -> NetworkPolicy:
        """Load a checkpoint (ValueError naming the file if it is missing or bad). k and
        progress default to the policy it records (checkpoint.policy_defaults: the k the
        model was trained with; latent where it records no mode)."""
        payload = load_checkpoint(path)
        model = model_from_checkpoint(payload, path)
        recorded = policy_defaults(payload, path)
        return cls(model, k=recorded.k if k is None else k,
                   progress=recorded.progress if progress is None else progress, **kwargs)

    @torch.no_grad()
    def start(self, first_obs: np.ndarray) -> None:
        """The prepared episodes' first frames U_0 (after prepare)."""
        if not self._prepared:
            raise RuntimeError("NetworkPolicy: call prepare() (or begin()) first")
        if len(first_obs) != len(self.goal):
            raise ValueError(f"start: {len(first_obs)} frames for {len(self.goal)} "
                             "prepared episodes")
        self.u0 = to_input(torch.from_numpy(np.ascontiguousarray(first_obs)))
        if self.cpv and self.plan_source == "goal":
            self.whole = self.model.encode_pairs(self.u0, self.goal)
        self._prepared, self._started = False, True

    @torch.no_grad()
    def prepare(self, goals: np.ndarray, references: Sequence[np.ndarray],
                expert_lengths: np.ndarray | None = None,
                sample_seed: int | None = None) -> None:
        """The first half of begin, everything that needs no first frame (the reference
        embeddings: most of begin's time), so that a node can do it before the episode's
        first observation arrives; start completes it. The expert lengths N are
        PRIVILEGED: only the 'oracle' mode uses them. sample_seed: the sampler restarts
        from it (None: it goes on), so that an episode's sampled actions do not depend on
        the episodes played before it."""
        self._prepared = self._started = False
        g = self.model.encode_pairs
        b = len(goals)
        if len(references) != b:
            raise ValueError(f"prepare: {b} goals and {len(references)} references (one "
                             "each per episode)")
        if sample_seed is not None:
            self.generator.manual_seed(int(sample_seed))
        self.goal = to_input(torch.from_numpy(np.ascontiguousarray(goals)))
        self.T = np.array([len(r) - 1 for r in references], dtype=np.int64)
        if np.any(self.T < 1):
            raise ValueError("begin: every reference needs at least 2 frames")
        if self.progress == "oracle":
            if expert_lengths is None:
                raise ValueError("progress mode 'oracle' needs the expert lengths N")
            self.N = np.asarray(expert_lengths, dtype=np.int64)
        else:
            self.N = self.T.copy()
        if self.cpv:
            r0 = to_input(torch.from_numpy(np.stack([r[0] for r in references])))
            rt = to_input(torch.from_numpy(np.stack([r[-1] for r in references])))
            if self.plan_source == "reference":
                self.whole = g(r0, rt)  # "goal": from U_0, in start
            self._prepared = True
            return
        # g(R_j, R_T) for every frame j of every reference, padded to (B, Tmax + 1, D).
        frames = to_input(torch.from_numpy(np.concatenate(references)))
        ends = torch.from_numpy(np.repeat(np.cumsum(self.T + 1) - 1, self.T + 1))
        emb = torch.cat([g(frames[i:i + 4096], frames[ends[i:i + 4096]])
                         for i in range(0, len(frames), 4096)])
        t_max = int(self.T.max())
        self.ref_emb = torch.zeros(b, t_max + 1, emb.shape[1])
        self.ref_valid = torch.zeros(b, t_max + 1, dtype=torch.bool)
        start = 0
        for i, n in enumerate((self.T + 1).tolist()):
            self.ref_emb[i, :n] = emb[start:start + n]
            self.ref_valid[i, :n] = True
            start += n
        # The mean embedding distance of each reference's own k-step moves.
        ahead = torch.from_numpy(np.minimum(np.arange(t_max + 1)[None, :] + self.k,
                                            self.T[:, None]))
        moves = (self.ref_emb - self.ref_emb[torch.arange(b)[:, None], ahead]).norm(dim=2)
        inside = self.ref_valid & (torch.arange(t_max + 1)[None, :] < torch.from_numpy(
            self.T)[:, None])
        self.k_distance = (moves * inside).sum(1) / inside.sum(1).clamp(min=1)
        self._prepared = True

    @torch.no_grad()
    def _waypoints(self, x: torch.Tensor, g_current: torch.Tensor, t: np.ndarray,
                  rows: np.ndarray) -> np.ndarray:
        d = None
        if self.progress == "latent" or self.lookahead == "latent":
            d = torch.cdist(g_current[:, None, :], self.ref_emb[rows])[:, 0]
            d[~self.ref_valid[rows]] = float("inf")
        if self.progress == "latent":
            p = d.argmin(dim=1).numpy()
        else:
            p = np.asarray(progress_index(t, self.N[rows], self.T[rows]))
        if self.lookahead == "fixed":
            return np.asarray(lookahead_index(p, self.k, self.T[rows]))
        j = torch.arange(d.shape[1])[None, :]
        p_t = torch.from_numpy(np.asarray(p, dtype=np.int64))[:, None]
        d_p = d.gather(1, p_t)
        far = (j > p_t) & (d >= d_p + self.k_distance[rows][:, None]) & torch.isfinite(d)
        first = torch.where(far, j, d.shape[1]).min(dim=1).values.numpy()
        return np.minimum(first, self.T[rows])

    @torch.no_grad()
    def logits(self, obs: np.ndarray, t: np.ndarray | int, rows: np.ndarray | None = None
               ) -> tuple[torch.Tensor, np.ndarray | None]:
        """Logits for the episodes `rows` (default all) given their current frames
        obs (len(rows), 33, 30, 3) at steps t. Also returns the waypoint indices I."""
        if not self._started:
            raise RuntimeError("NetworkPolicy: call begin() (or prepare() and start()) first")
        if rows is None:
            rows = np.arange(len(self.goal))
        rows = np.asarray(rows)
        t = np.broadcast_to(np.asarray(t, dtype=np.int64), rows.shape)
        x = to_input(torch.from_numpy(np.ascontiguousarray(obs)))
        g = self.model.encode_pairs
        if self.cpv:
            return self.model.logits(cpv_todo(self.whole[rows], g(self.u0[rows], x)), x), None
        g_current = g(x, self.goal[rows])
        idx = self._waypoints(x, g_current, t, rows)
        w = waypoint_embedding(g_current, self.ref_emb[rows, torch.from_numpy(idx)])
        return self.model.logits(w, x), idx

    def act(self, obs: np.ndarray, t: np.ndarray | int, rows: np.ndarray | None = None,
            states: Sequence[State] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(actions, waypoint indices I) from one logits call: the I are the ones the
        actions came from (None for a CPV model, which uses no waypoint). `states` is
        not used: the network sees only the images."""
        onednn = torch.backends.mkldnn.enabled
        try:
            if len(obs) <= SMALL_BATCH:
                torch.backends.mkldnn.enabled = False
            with torch.inference_mode():  # no autograd bookkeeping on the per-step path
                logits, idx = self.logits(obs, t, rows)
                return self._choose(logits, obs), idx
        finally:
            torch.backends.mkldnn.enabled = onednn

    def n_estimate(self, row: int = 0) -> int:
        """The N of the waypoint rule: the PRIVILEGED expert length in 'oracle' mode, T in
        'reference' mode; 0 in 'latent' mode, which uses no N."""
        if self.progress == "latent":
            return 0
        return max(int(self.N[row]), 1)

    def problems(self) -> list[str]:
        return []  # the network always has an action

    def _choose(self, logits: torch.Tensor, obs: np.ndarray) -> np.ndarray:
        """Actions from logits: argmax or a sample of softmax(logits / temperature); with
        mask_noop, never an action that would leave the world unchanged (unless every
        action would)."""
        if self.mask_noop:
            mask = torch.from_numpy(noop_mask(obs))
            mask[mask.all(dim=1)] = False
            logits = logits.masked_fill(mask, float("-inf"))
        if self.greedy:
            return logits.argmax(dim=1).numpy()
        probs = torch.softmax(logits / self.temperature, dim=1)
        return torch.multinomial(probs, 1, generator=self.generator)[:, 0].numpy()


def ensemble_logits(logits: Sequence[torch.Tensor]) -> torch.Tensor:
    """The logits of several networks acting as one: the mean of their log-probabilities,
    whose softmax is the renormalized geometric mean of their action distributions."""
    return torch.stack([torch.log_softmax(x, dim=1) for x in logits]).mean(0)


class EnsemblePolicy(NetworkPolicy):
    """Several trained networks of one variant and k acting as one (a measurement: the
    ensemble's held-out accuracy is above each member's, docs/diagnostics.md). Each member
    keeps its own g, so its own waypoints; the action comes from `ensemble_logits` of their
    logits, sampled (or argmax) as NetworkPolicy does. The waypoint indices it reports are
    the first member's."""

    def __init__(self, models: Sequence[CaseModel], k: int, progress: str = "latent",
                 greedy: bool = False, seed: int = 0, plan_source: str | None = None,
                 mask_noop: bool = False, lookahead: str = "fixed",
                 temperature: float = 1.0) -> None:
        if len(models) < 2:
            raise ValueError(f"an ensemble needs at least 2 models, got {len(models)}")
        variants = {m.config.variant for m in models}
        if len(variants) > 1:
            raise ValueError(f"an ensemble's models must share one variant, got "
                             f"{sorted(variants)}")
        shared = dict(k=k, progress=progress, plan_source=plan_source, lookahead=lookahead)
        super().__init__(models[0], greedy=greedy, seed=seed, mask_noop=mask_noop,
                         temperature=temperature, **shared)
        # The members only give logits; sampling is the ensemble's own (its generator).
        self.members = [NetworkPolicy(m, **shared) for m in models]

    @classmethod
    def from_checkpoints(cls, paths: Sequence[str | Path], k: int | None = None,
                         progress: str | None = None, **kwargs: object) -> EnsemblePolicy:
        """Load the checkpoints (ValueError naming a missing or bad file). k and progress
        default to what the first records."""
        payloads = [load_checkpoint(p) for p in paths]
        recorded = policy_defaults(payloads[0], paths[0])
        models = [model_from_checkpoint(payload, p) for payload, p in zip(payloads, paths)]
        return cls(models, k=recorded.k if k is None else k,
                   progress=recorded.progress if progress is None else progress, **kwargs)

    def prepare(self, goals: np.ndarray, references: Sequence[np.ndarray],
                expert_lengths: np.ndarray | None = None,
                sample_seed: int | None = None) -> None:
        self._prepared = self._started = False
        for member in self.members:
            member.prepare(goals, references, expert_lengths)
        if sample_seed is not None:
            self.generator.manual_seed(int(sample_seed))
        self._prepared = True

    def start(self, first_obs: np.ndarray) -> None:
        if not self._prepared:
            raise RuntimeError("EnsemblePolicy: call prepare() (or begin()) first")
        for member in self.members:
            member.start(first_obs)
        self._prepared, self._started = False, True

    @torch.no_grad()
    def logits(self, obs: np.ndarray, t: np.ndarray | int, rows: np.ndarray | None = None
               ) -> tuple[torch.Tensor, np.ndarray | None]:
        if not self._started:
            raise RuntimeError("EnsemblePolicy: call begin() (or prepare() and start()) first")
        each = [member.logits(obs, t, rows) for member in self.members]
        return ensemble_logits([logits for logits, _ in each]), each[0][1]

    def n_estimate(self, row: int = 0) -> int:
        return self.members[0].n_estimate(row)
