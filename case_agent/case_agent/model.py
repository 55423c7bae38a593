"""The CASE model and its baselines (pure PyTorch).

g (PairEncoder): a 4-layer CNN over two 33x30x3 frames stacked on channels, shared by the
current and the reference trajectory (CPV's sizes: conv 3x3/3 -> 16, conv 5x5/2 -> 32,
conv 3x3/2 -> 64, linear 576 -> embed). f (FrameEncoder): the same CNN over one frame,
the "current image" branch. pi: an MLP over [f(U_t), plan] (or plan alone) -> 6 logits.

Variants (``ModelConfig.variant``):
  case       plan = W = g(U_t, U_N) - g(R_I, R_T); no f; loss L_a
  case_ci    as case, with f(U_t)
  case_ci_l  as case_ci, plus L_H and L_P
  cpv_full   CPV's to-do = g(R_0, R_T) - g(U_0, U_t), with f(U_t); L_a + L_H + L_P
  cpv_goal   CPV trained as cpv_full; at test time the reference is replaced by the
             episode's own goal: to-do = g(U_0, U_N) - g(U_0, U_t)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from craft_sim import N_ACTIONS, OBS_SHAPE

VARIANTS = ("case", "case_ci", "case_ci_l", "cpv_full", "cpv_goal")
FRAMES = ("U0", "Ut", "UN", "R0", "RI", "RT")


@dataclass(frozen=True)
class ModelConfig:
    variant: str = "case_ci_l"
    embed_dim: int = 256
    hidden: int = 256
    margin: float = 1.0
    lambda_h: float = 1.0
    lambda_p: float = 1.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"model variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.embed_dim < 1 or self.hidden < 1:
            raise ValueError("embed_dim and hidden must be >= 1")

    @property
    def uses_current_image(self) -> bool:
        return self.variant != "case"

    @property
    def uses_assistive_losses(self) -> bool:
        return self.variant in ("case_ci_l", "cpv_full", "cpv_goal")

    @property
    def is_cpv(self) -> bool:
        return self.variant in ("cpv_full", "cpv_goal")

    def to_dict(self) -> dict:
        return asdict(self)


class FrameCNN(nn.Module):
    """CPV's encoder: one output per cell, then two strided convs and a linear layer."""

    def __init__(self, in_frames: int, embed_dim: int) -> None:
        super().__init__()
        h, w, c = OBS_SHAPE
        self.convs = nn.Sequential(
            nn.Conv2d(c * in_frames, 16, kernel_size=3, stride=3), nn.ReLU(),
            nn.Conv2d(16, 32, kernel_size=5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 64, kernel_size=3, stride=2, padding=1), nn.ReLU(),
        )
        with torch.no_grad():
            n_flat = self.convs(torch.zeros(1, c * in_frames, h, w)).numel()
        self.fc = nn.Linear(n_flat, embed_dim)  # 576 for 33x30 inputs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(x).flatten(1))


def to_input(frames: torch.Tensor) -> torch.Tensor:
    """(B, 33, 30, 3) uint8 -> (B, 3, 33, 30) float in [0, 1]."""
    return frames.permute(0, 3, 1, 2).float().div_(255.0)


class CaseModel(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.g = FrameCNN(2, config.embed_dim)
        self.f = FrameCNN(1, config.embed_dim) if config.uses_current_image else None
        n_in = config.embed_dim * (2 if config.uses_current_image else 1)
        self.policy = nn.Sequential(
            nn.Linear(n_in, config.hidden), nn.ReLU(),
            nn.Linear(config.hidden, config.hidden), nn.ReLU(),
            nn.Linear(config.hidden, N_ACTIONS),
        )

    # --- pieces ------------------------------------------------------------------------
    def encode_pairs(self, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """g over pairs of frames given as (B, 3, 33, 30) floats."""
        return self.g(torch.cat([first, second], dim=1))

    def logits(self, plan: torch.Tensor, current: torch.Tensor | None) -> torch.Tensor:
        if self.f is not None:
            if current is None:
                raise ValueError(f"variant {self.config.variant} needs the current image")
            return self.policy(torch.cat([self.f(current), plan], dim=1))
        return self.policy(plan)

    # --- training ----------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Total loss and its parts for a batch of uint8 frames (FRAMES) and `action`."""
        x = {k: to_input(batch[k]) for k in FRAMES if k in batch}
        cfg = self.config
        # Every g this variant needs, in one forward pass.
        pairs: list[tuple[str, str]] = []
        if cfg.is_cpv:
            pairs += [("R0", "RT"), ("U0", "Ut")]
        else:
            pairs += [("Ut", "UN"), ("RI", "RT")]
        if cfg.uses_assistive_losses:
            for p in (("U0", "Ut"), ("Ut", "UN"), ("U0", "UN"), ("R0", "RT")):
                if p not in pairs:
                    pairs.append(p)
        b = batch["action"].shape[0]
        emb = self.encode_pairs(torch.cat([x[a] for a, _ in pairs]),
                                torch.cat([x[c] for _, c in pairs]))
        g = {p: emb[i * b:(i + 1) * b] for i, p in enumerate(pairs)}
        if cfg.is_cpv:
            plan = cpv_todo(g[("R0", "RT")], g[("U0", "Ut")])
        else:
            plan = waypoint_embedding(g[("Ut", "UN")], g[("RI", "RT")])
        logits = self.logits(plan, x.get("Ut"))
        loss_a = F.cross_entropy(logits, batch["action"])
        parts = {"loss_a": float(loss_a.detach()),
                 "accuracy": float((logits.argmax(1) == batch["action"]).float().mean())}
        total = loss_a
        if cfg.uses_assistive_losses:
            whole_u = g[("U0", "UN")]
            whole_r = g[("R0", "RT")]
            # Negatives: another sample of the batch (a roll by one).
            loss_h = F.triplet_margin_loss(g[("U0", "Ut")] + g[("Ut", "UN")], whole_u,
                                           whole_u.roll(1, 0), margin=cfg.margin)
            loss_p = F.triplet_margin_loss(whole_u, whole_r, whole_r.roll(1, 0),
                                           margin=cfg.margin)
            total = total + cfg.lambda_h * loss_h + cfg.lambda_p * loss_p
            parts.update(loss_h=float(loss_h.detach()), loss_p=float(loss_p.detach()))
        parts["loss"] = float(total.detach())
        return total, parts


def waypoint_embedding(g_current_goal: torch.Tensor, g_waypoint_ref_goal: torch.Tensor
                       ) -> torch.Tensor:
    """W = g(U_t, U_N) - g(R_I, R_T) (paper, Eq. 1)."""
    return g_current_goal - g_waypoint_ref_goal


def cpv_todo(g_whole: torch.Tensor, g_done: torch.Tensor) -> torch.Tensor:
    """CPV's plan arithmetic: what is left = the whole task's embedding - what is done."""
    return g_whole - g_done
