"""The CASE model's configuration (``case_agent.model``): torch-free, so that a command
line (scripts/train.py) parses and refuses its flags without importing torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

VARIANTS = ("case", "case_ci", "case_ci_l", "cpv_full", "cpv_goal")
CPV_CHANNELS = (16, 32, 64)
CPV_STRIDES = (2, 2)  # of the second and third convs: 11x10 cells -> 6x5 -> 3x3


@dataclass(frozen=True)
class ModelConfig:
    """The network; every field is also a flag of scripts/train.py (TrainConfig.model)."""

    variant: Literal[VARIANTS] = "case_ci_l"  # see case_agent.model's docstring
    embed_dim: int = 256  # the size of g's and f's embeddings
    hidden: int = 256  # the width of pi's two hidden layers
    margin: float = 1.0  # of the triplet losses L_H and L_P
    lambda_h: float = 1.0  # weight of L_H (variants with the assistive losses)
    lambda_p: float = 1.0  # weight of L_P (variants with the assistive losses)
    channels: tuple[int, int, int] = CPV_CHANNELS  # the three convs' widths (g and f)
    # The second and third convs' strides (g and f; the first conv is one output per cell):
    # 1 keeps that layer at the resolution of its input, at more arithmetic (1.84x for the
    # recipe's widths with the third unstrided: docs/diagnostics.md, "The sweep").
    strides: tuple[int, int] = CPV_STRIDES

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"model variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.embed_dim < 1 or self.hidden < 1:
            raise ValueError("embed_dim and hidden must be >= 1")
        for name in ("margin", "lambda_h", "lambda_p"):  # a triplet loss's margin, weights
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        channels = tuple(int(c) for c in self.channels)
        if len(channels) != 3 or min(channels) < 1:
            raise ValueError(f"channels must be three widths >= 1, got {self.channels!r}")
        object.__setattr__(self, "channels", channels)
        strides = tuple(int(c) for c in self.strides)
        if len(strides) != 2 or min(strides) < 1:
            raise ValueError(f"strides must be two strides >= 1 (the second and third "
                             f"convs'), got {self.strides!r}")
        object.__setattr__(self, "strides", strides)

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
        d = asdict(self)
        d["channels"] = list(self.channels)
        d["strides"] = list(self.strides)
        return d
