"""The policy: one interface for the trained network (``network_policy.NetworkPolicy``) and
the expert teacher (``expert_policy.ExpertPolicy``), used alike by batch evaluation
(``evaluate.run_episodes``), the ROS policy node and the scripts.

A policy plays B episodes at once (B = 1 in the node):

    policy.begin(episodes, first_obs)        # oneshot.episode.Episode each, their frames U_0
    actions, indices = policy.act(obs, t, rows)   # the episodes `rows` at step t

``begin`` is ``prepare`` (everything that needs no first frame: the reference's
embeddings, most of the work, so that the node can do it when the goal arrives, before the
step-0 handshake) then ``start`` (the first frames). ``act`` returns the actions and the
waypoint index I each used (None for a policy without waypoints: a CPV model).

Torch-free, so that the node's expert mode never loads torch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from craft_sim.oneshot.episode import Episode

PROGRESS_MODES = ("oracle", "reference", "latent")
LOOKAHEADS = ("fixed", "latent")
PRIVILEGED_MODES = ("oracle",)
# The shipped checkpoint: the policy node's default (network mode).
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "default.pt"

State = dict[str, Any]  # the PRIVILEGED world state (craft_sim.oneshot.session.SimSession.state)


class Policy(Protocol):
    # act needs the PRIVILEGED world state of each episode (`states`): the expert does.
    needs_state: bool

    def prepare(self, goals: np.ndarray, references: Sequence[np.ndarray],
                expert_lengths: np.ndarray | None = None,
                sample_seed: int | None = None) -> None:
        """B episodes' goal images U_N (B, 33, 30, 3), reference frames R_0..R_T (one
        array each) and PRIVILEGED expert lengths N (a policy that uses them says so).
        sample_seed: a sampling policy restarts its sampler from it (None: it goes on)."""
        ...

    def start(self, first_obs: np.ndarray) -> None:
        """The prepared episodes' first frames U_0 (B, 33, 30, 3)."""
        ...

    def act(self, obs: np.ndarray, t: np.ndarray | int, rows: np.ndarray | None = None,
            states: Sequence[State] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The actions (len(rows),) of the episodes `rows` (default all) given their
        current frames obs at steps t, and the waypoint indices I they used (None: the
        policy uses no waypoint)."""
        ...

    def n_estimate(self, row: int = 0) -> int:
        """The N of the waypoint rule p = round(t * T / N) that episode `row` uses (0 when
        its progress does not come from N)."""
        ...

    def problems(self) -> list[str]:
        """Why a fallback action was taken, since the last call (then forgotten)."""
        ...

    def begin(self, episodes: Sequence[Episode], first_obs: np.ndarray,
              sample_seed: int | None = None) -> None:
        """prepare, then start, for one-shot episodes."""
        self.prepare(np.stack([e.goal for e in episodes]), [e.reference for e in episodes],
                     np.array([e.expert_length for e in episodes]), sample_seed)
        self.start(first_obs)
