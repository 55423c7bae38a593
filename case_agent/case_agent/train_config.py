"""The training run's configuration (``case_agent.train``): torch-free, so that
scripts/train.py parses and refuses its flags without importing torch."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from .model_config import ModelConfig
from .policy import PROGRESS_MODES

PRECISIONS = ("fp32", "bf16", "auto")
LR_SCHEDULES = ("constant", "cosine")


# The held-out sample's largest size: each state holds six 33x30 RGB frames (18 KB), so this
# is 2.3 GB in memory, and an accuracy near 0.96 is then known to a standard error of 0.0005.
MAX_HELDOUT_STATES = 1 << 17
DISTILL_WEIGHT = 0.5  # TrainConfig.distill_weight's default


@dataclass(frozen=True)
class TrainConfig:
    """One training run. On the command line (scripts/train.py) every field is a flag, the
    model's fields too: ``--variant``, ``--channels 32 64 128``, ``--hidden``..."""

    data: str = "data/small"  # a folder of scripts/generate_data.py
    # The network trained (its fields are flags of their own, not --model.*).
    model: ModelConfig = field(default_factory=ModelConfig)
    # Waypoint lookahead of the training samples, I = min(p + k, T) (craft_sim.oneshot.waypoint);
    # the trained policy's k too (recorded in its checkpoints).
    k: int = 4
    seed: int = 0  # the initial weights and the data stream
    samples: int = 200_000  # the sample budget: steps = ceil(samples / batch_size)
    batch_size: int = 256
    lr: float = 1e-3
    lr_schedule: Literal[LR_SCHEDULES] = "constant"  # cosine: decays to 0
    # Samples of a batch that share one pair of demos (and its U_0, U_N, R_0, R_T frames,
    # encoded once): batch_size / steps_per_pair pairs, steps_per_pair steps t of each.
    steps_per_pair: int = 1
    # "bf16": autocast to bfloat16 (fast on a CPU with native bf16, e.g. AMX / AVX512-BF16;
    # elsewhere emulated, slower, with a warning); "auto": bf16 where the CPU has it, else
    # fp32. The run records what it used.
    precision: Literal[PRECISIONS] = "fp32"
    name: str = ""  # the run folder's name; default: <variant>_k<k>_s<seed>
    runs_dir: str = "runs"  # the run folder is <runs_dir>/<name>
    checkpoint_every: int = 100  # steps
    log_every: int = 20  # steps
    # Accuracy on a fixed sample of expert states of the *test* split (unseen task lists),
    # logged as heldout/* every heldout_every steps and at the end (0: never).
    heldout_every: int = 0
    heldout_states: int = 4096  # the size of that sample
    # Keep the weights every snapshot_every steps (0: never) as snapshots/model_<samples>.pt,
    # with the training time so far: success against training time (scripts/success_curve.py).
    snapshot_every: int = 0
    # End this sitting at the first checkpoint after this many minutes of training (None:
    # train to the budget): the run is left to resume from there, writing neither model.pt
    # nor train_summary.json, e.g. to use a session's last minutes. A setting of the sitting,
    # not of the run: not recorded.
    stop_after_minutes: float | None = None
    threads: int = 0  # torch intra-op threads per process; 0 = torch's default
    progress_bar: bool = True  # a tqdm bar on stderr (rank 0)
    # The progress mode the trained policy acts with unless told otherwise (recorded in its
    # checkpoints with k; scripts/evaluate.py --progress and the policy node's progress_mode
    # override it). Training does not use it.
    progress: Literal[PROGRESS_MODES] = "latent"
    # Start from the weights of this model file (a run's model.pt, a snapshot, default.pt)
    # instead of the seed's: its network must be this run's, trained on this data's split;
    # a fresh optimizer and schedule (fine-tuning, e.g. a second cosine cycle). The seed
    # still sets the data stream. Recorded with the file's sha256 (init_sha256).
    init_from: str = ""
    # Knowledge distillation: the model files of one or more teachers (any network, trained
    # on this data's split with this k). Their ensemble's action distribution (the
    # renormalized geometric mean, network_policy.ensemble_logits) is a soft target beside
    # the expert's action: the action loss is (1 - w) CE(expert action) + w KL(teachers ||
    # model), w = distill_weight (loss_a stays the CE, loss_distill is the KL). Recorded
    # with the files' sha256 (distill_sha256).
    distill_from: tuple[str, ...] = ()
    # w of distill_from: the teachers' share of the action loss, in (0, 1]
    distill_weight: float = DISTILL_WEIGHT

    def __post_init__(self) -> None:
        if not isinstance(self.model, ModelConfig):
            raise ValueError(f"model must be a ModelConfig, got {type(self.model).__name__}")
        for name in ("samples", "batch_size", "checkpoint_every", "log_every",
                     "steps_per_pair", "heldout_states"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.heldout_states > MAX_HELDOUT_STATES:
            raise ValueError(f"heldout_states must be at most {MAX_HELDOUT_STATES}, got "
                             f"{self.heldout_states}")
        if self.batch_size % self.steps_per_pair:
            raise ValueError(f"steps_per_pair ({self.steps_per_pair}) must divide "
                             f"batch_size ({self.batch_size})")
        for name in ("heldout_every", "snapshot_every", "k", "seed", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.stop_after_minutes is not None and not (
                math.isfinite(self.stop_after_minutes) and self.stop_after_minutes > 0):
            raise ValueError(f"stop_after_minutes must be finite and > 0, got "
                             f"{self.stop_after_minutes}")
        if isinstance(self.distill_from, (str, Path)):  # tuple() would split it
            raise ValueError(f"distill_from must be a list of model files, got the single "
                             f"{type(self.distill_from).__name__} {str(self.distill_from)!r}")
        object.__setattr__(self, "distill_from", tuple(str(p) for p in self.distill_from))
        if not (math.isfinite(self.distill_weight) and 0 < self.distill_weight <= 1):
            raise ValueError(f"distill_weight must be in (0, 1], got {self.distill_weight}")
        if not self.distill_from and self.distill_weight != DISTILL_WEIGHT:
            raise ValueError(f"distill_weight ({self.distill_weight}) is the teachers' share "
                             f"of the loss: it needs distill_from (no teacher was given)")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got "
                             f"{self.lr_schedule!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got "
                             f"{self.precision!r}")
        if self.progress not in PROGRESS_MODES:
            raise ValueError(f"progress must be one of {PROGRESS_MODES}, got "
                             f"{self.progress!r}")
        if not self.name:
            object.__setattr__(self, "name", f"{self.model.variant}_k{self.k}_s{self.seed}")

    @property
    def steps(self) -> int:
        return math.ceil(self.samples / self.batch_size)

    @property
    def run_dir(self) -> Path:
        return Path(self.runs_dir) / self.name

    def to_dict(self) -> dict[str, Any]:
        """The flat record written to config.json and checkpoints: the model's fields among
        the others (tuples as lists), as runs have always recorded them."""
        d = {f.name: getattr(self, f.name) for f in fields(self)
             if f.name not in ("model", "stop_after_minutes")}
        d["distill_from"] = list(self.distill_from)
        d.update(self.model.to_dict())
        return d

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> TrainConfig:
        """The config of a flat record (to_dict's, or a run's config.json: the keys that
        only describe the run, world_size and precision_used, are left out). A missing key
        takes the field's default; an unknown one is a ValueError naming it."""
        model_keys = {f.name for f in fields(ModelConfig)}
        own_keys = set(cls.field_names()) - {"model"}
        unknown = set(record) - model_keys - own_keys - set(RECORD_ONLY)
        if unknown:
            raise ValueError(f"unknown training config keys: {sorted(unknown)}")
        model = ModelConfig(**{k: v for k, v in record.items() if k in model_keys})
        return cls(model=model, **{k: v for k, v in record.items() if k in own_keys})

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


# Keys of a run's record that describe the run rather than configure it.
RECORD_ONLY = ("world_size", "precision_used", "threads_used", "init_sha256",
               "distill_sha256")
