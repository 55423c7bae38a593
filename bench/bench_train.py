#!/usr/bin/env python3
"""Training throughput: the whole loop (sampling + on-the-fly rendering + step) against the
bare model step (forward, backward, Adam on random tensors of the same shapes), measured
in the same process, alternating, so that machine noise hits both alike.

    python bench/bench_train.py --data data/paper --variant case_ci_l --batch-size 256
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from case_agent.model import FRAMES, CaseModel, ModelConfig
from case_agent.train import to_torch
from craft_sim import N_ACTIONS, OBS_SHAPE
from craft_sim.dataset import PairData
from craft_sim.files import atomic_write_bytes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/paper")
    p.add_argument("--variant", default="case_ci_l")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--steps", type=int, default=15, help="steps per timed block")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--k", type=int, default=4)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    data = PairData(a.data, "train")
    with torch.random.fork_rng(devices=[]):  # seeded weights, the global state untouched
        torch.manual_seed(0)
        model = CaseModel(ModelConfig(variant=a.variant))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    b = a.batch_size
    gen = torch.Generator().manual_seed(0)
    fake = {k: torch.randint(0, 256, (b, *OBS_SHAPE), dtype=torch.uint8, generator=gen)
            for k in FRAMES}
    fake["action"] = torch.randint(0, N_ACTIONS, (b,), generator=gen)

    def step(batch: dict[str, torch.Tensor]) -> None:
        loss, _ = model.loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def bare() -> float:
        t0 = time.perf_counter()
        for _ in range(a.steps):
            step(fake)
        return a.steps * b / (time.perf_counter() - t0)

    def loop() -> float:
        t0 = time.perf_counter()
        for _ in range(a.steps):
            step(to_torch(data.sample(rng, b, a.k)))
        return a.steps * b / (time.perf_counter() - t0)

    bare(), loop()  # warm-up
    bares, loops = [], []
    for _ in range(a.repeats):
        bares.append(bare())
        loops.append(loop())
    t0 = time.perf_counter()
    for _ in range(a.steps):
        data.sample(rng, b, a.k)
    sampling = a.steps * b / (time.perf_counter() - t0)
    result = {"variant": a.variant, "batch_size": b, "threads": torch.get_num_threads(),
              "bare_samples_per_s": statistics.median(bares),
              "loop_samples_per_s": statistics.median(loops),
              "ratio_loop_to_bare": statistics.median(loops) / statistics.median(bares),
              "sampling_only_samples_per_s": sampling}
    print(json.dumps(result, indent=2))
    if a.out:
        atomic_write_bytes(a.out, (json.dumps(result, indent=2) + "\n").encode())


if __name__ == "__main__":
    main()
