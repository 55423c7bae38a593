"""The CASE model and its baselines (pure PyTorch).

g (pair encoder): a 4-layer CNN over two 33x30x3 frames stacked on channels, shared by the
current and the reference trajectory (by default CPV's sizes: conv 3x3/3 -> 16, conv 5x5/2
-> 32, conv 3x3/2 -> 64, linear 576 -> embed; ``ModelConfig.channels`` sets the widths,
``ModelConfig.strides`` the second and third convs' strides, i.e. the resolution).
f (frame encoder): the same CNN over one frame, the "current image" branch. pi: an MLP
over [f(U_t), plan] (or plan alone) -> 6 logits.

A training batch may share its per-pair frames (U_0, U_N, R_0, R_T) between several steps
t of one pair (``group``); each pair of frames that g needs is encoded once.

Variants (``ModelConfig.variant``):
  case       plan = W = g(U_t, U_N) - g(R_I, R_T); no f; loss L_a
  case_ci    as case, with f(U_t)
  case_ci_l  as case_ci, plus L_H and L_P
  cpv_full   CPV's to-do = g(R_0, R_T) - g(U_0, U_t), with f(U_t); L_a + L_H + L_P
  cpv_goal   CPV trained as cpv_full; at test time the reference is replaced by the
             episode's own goal: to-do = g(U_0, U_N) - g(U_0, U_t)
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from craft_sim import N_ACTIONS, OBS_SHAPE

from .model_config import CPV_CHANNELS, CPV_STRIDES, VARIANTS, ModelConfig  # noqa: F401

FRAMES = ("U0", "Ut", "UN", "R0", "RI", "RT")
STEP_FRAMES = ("Ut", "RI")  # one per sample; the others are one per pair of demos


class FrameCNN(nn.Module):
    """CPV's encoder: one output per cell, then two strided convs and a linear layer."""

    def __init__(self, in_frames: int, embed_dim: int,
                 channels: tuple[int, int, int] = CPV_CHANNELS,
                 strides: tuple[int, int] = CPV_STRIDES) -> None:
        super().__init__()
        h, w, c = OBS_SHAPE
        c1, c2, c3 = channels
        s2, s3 = strides
        self.in_frames = in_frames
        self.convs = nn.Sequential(
            nn.Conv2d(c * in_frames, c1, kernel_size=3, stride=3), nn.ReLU(),
            nn.Conv2d(c1, c2, kernel_size=5, stride=s2, padding=2), nn.ReLU(),
            nn.Conv2d(c2, c3, kernel_size=3, stride=s3, padding=1), nn.ReLU(),
        )
        with torch.no_grad():
            n_flat = self.convs(torch.zeros(1, c * in_frames, h, w)).numel()
        self.fc = nn.Linear(n_flat, embed_dim)  # 576 for 33x30 inputs and CPV's sizes

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(x).flatten(1))


def to_input(frames: torch.Tensor) -> torch.Tensor:
    """(B, 33, 30, 3) uint8 -> (B, 3, 33, 30) float in [0, 1]."""
    return frames.permute(0, 3, 1, 2).float().div_(255.0)


class CaseModel(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.g = FrameCNN(2, config.embed_dim, config.channels, config.strides)
        self.f = (FrameCNN(1, config.embed_dim, config.channels, config.strides)
                  if config.uses_current_image else None)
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

    # --- batches of uint8 frames (training, held-out states) ------------------------
    def batch_logits(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-sample action logits (fp32) for a batch of uint8 frames laid out as for
        `loss` (no `action` needed): what `loss` scores, for callers that only score.
        Only the pairs the plan needs are encoded (not the assistive losses' ones)."""
        return self._forward(batch, assistive=False)[0]

    def _forward(self, batch: dict[str, torch.Tensor], assistive: bool = True
                 ) -> tuple[torch.Tensor, Callable[[tuple[str, str]], torch.Tensor],
                            Callable[[tuple[str, str]], torch.Tensor], torch.Tensor]:
        """Logits, g(pair) per sample, g(pair) per pair of demos, and `group`; with
        `assistive` (and a variant that has them) also the assistive losses' pairs."""
        cfg = self.config
        n_step = batch["Ut"].shape[0]
        group = batch.get("group")
        if group is None:
            group = torch.arange(n_step)
        n_pair = batch["U0"].shape[0]
        # Every distinct frame once, in one tensor; `at[kind]` its rows.
        kinds = [k for k in FRAMES if k in batch]
        x = to_input(torch.cat([batch[k] for k in kinds]))
        at, start = {}, 0
        for k in kinds:
            n = batch[k].shape[0]
            at[k] = torch.arange(start, start + n)
            start += n

        def rows(kind: str, per_step: bool) -> torch.Tensor:
            """Rows of `kind` for each sample (per_step) or for each pair."""
            if kind in STEP_FRAMES:
                return at[kind]
            return at[kind][group] if per_step else at[kind]

        # Every g this variant needs, in one forward pass. A pair of two per-pair frames is
        # encoded once per pair, any other once per sample.
        pairs: list[tuple[str, str]] = []
        if cfg.is_cpv:
            pairs += [("R0", "RT"), ("U0", "Ut")]
        else:
            pairs += [("Ut", "UN"), ("RI", "RT")]
        if cfg.uses_assistive_losses and assistive:
            for p in (("U0", "Ut"), ("Ut", "UN"), ("U0", "UN"), ("R0", "RT")):
                if p not in pairs:
                    pairs.append(p)
        firsts, seconds, spans = [], [], {}
        start = 0
        for a, c in pairs:
            per_step = a in STEP_FRAMES or c in STEP_FRAMES
            firsts.append(rows(a, per_step))
            seconds.append(rows(c, per_step))
            n = n_step if per_step else n_pair
            spans[(a, c)] = (start, start + n, per_step)
            start += n
        emb = self.encode_pairs(x[torch.cat(firsts)], x[torch.cat(seconds)]).float()

        def per_pair(pair: tuple[str, str]) -> torch.Tensor:
            """The pair's embedding as encoded (one row per sample or per pair of demos)."""
            lo, hi, _ = spans[pair]
            return emb[lo:hi]

        def g(pair: tuple[str, str]) -> torch.Tensor:
            """The pair's embedding for each sample."""
            return per_pair(pair) if spans[pair][2] else per_pair(pair)[group]

        if cfg.is_cpv:
            plan = cpv_todo(g(("R0", "RT")), g(("U0", "Ut")))
        else:
            plan = waypoint_embedding(g(("Ut", "UN")), g(("RI", "RT")))
        logits = self.logits(plan, x[at["Ut"]] if "Ut" in at else None).float()
        return logits, g, per_pair, group

    # --- training ----------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor], distill_weight: float = 0.0
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Total loss and its parts for a batch of uint8 frames (FRAMES) and `action`.

        Ut, RI and action have one entry per sample (B); U0, UN, R0, RT one per pair of
        demos (P), sample i belonging to pair ``group[i]``. Without ``group`` every frame
        has one entry per sample (P = B). The assistive losses are means over pairs
        (each pair weighs the same as when its samples are listed one by one), with the
        next pair of the batch (a roll by one) as negative.

        With ``teacher_logp`` in the batch (B, actions: a teacher's normalized
        log-probabilities) and distill_weight w > 0, the action loss is (1 - w) CE + w
        KL(teacher || model) (``loss_distill``: the KL; ``loss_a`` stays the CE)."""
        total, parts = self.loss_tensors(batch, distill_weight)
        return total, {key: float(value.detach()) for key, value in parts.items()}

    def loss_tensors(self, batch: dict[str, torch.Tensor], distill_weight: float = 0.0
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """`loss` with its parts as 0-d tensors, read out by nobody on the way: what
        torch.compile takes (bench/bench_flops.py --compile). One graph for the variants
        without the assistive losses; L_H's mean over the pairs present (a boolean mask)
        breaks it in two."""
        cfg = self.config
        logits, g, per_pair, group = self._forward(batch)
        n_step, n_pair = batch["action"].shape[0], batch["U0"].shape[0]
        loss_a = F.cross_entropy(logits, batch["action"])
        parts = {"loss_a": loss_a,
                 "accuracy": (logits.argmax(1) == batch["action"]).float().mean()}
        total = loss_a
        if distill_weight > 0 and "teacher_logp" in batch:
            loss_d = F.kl_div(torch.log_softmax(logits, 1), batch["teacher_logp"],
                              reduction="batchmean", log_target=True)
            total = (1 - distill_weight) * loss_a + distill_weight * loss_d
            parts["loss_distill"] = loss_d
        if cfg.uses_assistive_losses:
            whole_u, whole_r = per_pair(("U0", "UN")), per_pair(("R0", "RT"))
            # Negatives: another pair of the batch (a roll by one).
            negative_u = whole_u.roll(1, 0)[group]
            loss_h = F.triplet_margin_loss(g(("U0", "Ut")) + g(("Ut", "UN")), whole_u[group],
                                           negative_u, margin=cfg.margin, reduction="none")
            # The mean over pairs of each pair's mean over its samples.
            sums = torch.zeros(n_pair).index_add_(0, group, loss_h)
            count = torch.zeros(n_pair).index_add_(0, group, torch.ones(n_step))
            loss_h = (sums[count > 0] / count[count > 0]).mean()
            loss_p = F.triplet_margin_loss(whole_u, whole_r, whole_r.roll(1, 0),
                                           margin=cfg.margin)
            total = total + cfg.lambda_h * loss_h + cfg.lambda_p * loss_p
            parts.update(loss_h=loss_h, loss_p=loss_p)
        parts["loss"] = total
        return total, parts


def seeded_model(config: ModelConfig, seed: int) -> CaseModel:
    """A CaseModel whose initial weights come from `seed` alone (torch's layers initialise
    from its global generator: seeded inside fork_rng, so the caller's random state is
    left as it was; every process makes the same weights)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return CaseModel(config)


def waypoint_embedding(g_current_goal: torch.Tensor, g_waypoint_ref_goal: torch.Tensor
                       ) -> torch.Tensor:
    """W = g(U_t, U_N) - g(R_I, R_T) (paper, Eq. 1)."""
    return g_current_goal - g_waypoint_ref_goal


def cpv_todo(g_whole: torch.Tensor, g_done: torch.Tensor) -> torch.Tensor:
    """CPV's plan arithmetic: what is left = the whole task's embedding - what is done."""
    return g_whole - g_done
