#!/usr/bin/env python3
"""What sets the training rate: the arithmetic of one training step against what one core
can do. For each model it counts the floating-point operations of a training step (loss
forward + backward, torch.utils.flop_counter) and times the step (forward, backward, Adam)
on one thread; the same run times a large matrix product on one thread, the core's
practical peak, in fp32 and in bf16. The ratio achieved / peak says how much faster any
loop could make the same arithmetic on this core; samples/s x 2 cores is the ceiling of
a 2-process run. Random frames: the cost does not depend on what the frames show.

    python bench/bench_flops.py --out runs/bench_flops.json
    python bench/bench_flops.py --profile     # where a bf16 step of the first model goes
    python bench/bench_flops.py --compile     # fp32 steps: eager against torch.compile

Timings alternate between the settings over the repeats (machine noise hits all alike);
each figure is the median of the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "craft_sim"))
sys.path.insert(0, str(ROOT / "case_agent"))
from case_agent.model import FRAMES, CaseModel, ModelConfig, seeded_model  # noqa: E402
from craft_sim import N_ACTIONS, OBS_SHAPE  # noqa: E402
from bench_output import emit  # noqa: E402

MODELS = {  # name -> ModelConfig
    "CASE+CI+L 16/32/64 (bench_train.py's)": ModelConfig(variant="case_ci_l",
                                                         channels=(16, 32, 64)),
    "CASE+CI 32/64/128 (the shipped recipe's)": ModelConfig(variant="case_ci",
                                                            channels=(32, 64, 128)),
    "CASE+CI 32/64/128, strides 2 1 (the sweep's st21)": ModelConfig(
        variant="case_ci", channels=(32, 64, 128), strides=(2, 1)),
    "CASE+CI 32/64/128, strides 1 2 (the sweep's st12)": ModelConfig(
        variant="case_ci", channels=(32, 64, 128), strides=(1, 2)),
}
PRECISIONS = ("fp32", "bf16")


def random_batch(n: int, seed: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    batch = {k: torch.randint(0, 256, (n, *OBS_SHAPE), dtype=torch.uint8, generator=gen)
             for k in FRAMES}
    batch["action"] = torch.randint(0, N_ACTIONS, (n,), generator=gen)
    return batch


def autocast(precision: str):
    return torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else nullcontext()


def step_flops(model: CaseModel, batch: dict[str, torch.Tensor]) -> int:
    """Floating-point operations of loss forward + backward (a multiply-add counts 2)."""
    counter = FlopCounterMode(display=False)
    with counter:
        loss, _ = model.loss(batch)
        loss.backward()
    model.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def time_steps(model: CaseModel, optimizer: torch.optim.Optimizer,
               batch: dict[str, torch.Tensor], precision: str, steps: int) -> float:
    """Seconds per training step (forward, backward, Adam), after one warm-up step."""
    def one() -> None:
        with autocast(precision):
            loss, _ = model.loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    one()
    t0 = time.perf_counter()
    for _ in range(steps):
        one()
    return (time.perf_counter() - t0) / steps


def time_matmul(precision: str, n: int = 1024, reps: int = 20) -> float:
    """GFLOP/s of an n x n matrix product on this thread."""
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    rng = torch.Generator().manual_seed(0)  # the same operands every run
    a = torch.randn(n, n, generator=rng).to(dtype)
    b = torch.randn(n, n, generator=rng).to(dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9


def compare_compile(batch: dict[str, torch.Tensor], steps: int, repeats: int,
                    out: Path | None) -> int:
    """fp32 training steps of each model, eager against torch.compile of the whole loss
    (CaseModel.loss_tensors: forward, frame gathers, losses in one graph), alternated over
    the repeats; the same initial weights and batch, so the first losses must agree."""
    rows = []
    print("| model | eager samples/s | compiled samples/s | ratio | compile s | "
          "first loss eager / compiled |", file=sys.stderr)
    print("|---|---:|---:|---:|---:|---|", file=sys.stderr)
    for name, cfg in MODELS.items():
        rates: dict[str, list[float]] = {"eager": [], "compiled": []}
        first: dict[str, float] = {}
        compile_s = 0.0
        for _ in range(repeats):
            for mode in rates:
                model = seeded_model(cfg, 0)
                optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
                loss_fn = (torch.compile(model.loss_tensors) if mode == "compiled"
                           else model.loss_tensors)

                def one() -> float:
                    loss, _ = loss_fn(batch)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    return float(loss.detach())

                t0 = time.perf_counter()
                first[mode] = one()  # compiles, in the compiled mode
                if mode == "compiled":
                    compile_s = max(compile_s, time.perf_counter() - t0)
                for _ in range(2):
                    one()
                t0 = time.perf_counter()
                for _ in range(steps):
                    one()
                rates[mode].append(len(batch["action"]) * steps / (time.perf_counter() - t0))
        eager, compiled = (statistics.median(rates[m]) for m in ("eager", "compiled"))
        rows.append({"model": name, "config": cfg.to_dict(), "eager_samples_per_s": eager,
                     "compiled_samples_per_s": compiled, "ratio": compiled / eager,
                     "compile_s": compile_s, "first_loss": first, "repeats": rates})
        print(f"| {name} | {eager:,.0f} | {compiled:,.0f} | {compiled / eager:.2f} | "
              f"{compile_s:.1f} | {first['eager']:.5f} / {first['compiled']:.5f} |",
              file=sys.stderr)
    emit({"compile": rows}, out)
    return 0


def profile(models: dict[str, CaseModel], optimizers: dict[str, torch.optim.Optimizer],
            batch: dict[str, torch.Tensor]) -> int:
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    name = next(iter(models))
    time_steps(models[name], optimizers[name], batch, "bf16", 2)  # warm up
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        time_steps(models[name], optimizers[name], batch, "bf16", 5)
    print(f"{name}, bf16, batch {len(batch['action'])}, one thread:", file=sys.stderr)
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12),
          file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--profile", action="store_true",
                        help="print torch.profiler's table of 5 bf16 steps of the first model "
                             "(by self CPU time) and exit")
    parser.add_argument("--compile", action="store_true",
                        help="time fp32 steps eager against torch.compile, then exit")
    args = parser.parse_args(argv)
    if args.batch_size < 2 or args.steps < 1 or args.repeats < 1:
        parser.error("--batch-size must be >= 2, --steps and --repeats >= 1")
    torch.set_num_threads(1)
    batch = random_batch(args.batch_size, seed=0)
    if args.compile:
        return compare_compile(batch, args.steps, args.repeats, args.out)
    models = {name: seeded_model(cfg, i) for i, (name, cfg) in enumerate(MODELS.items())}
    optimizers = {name: torch.optim.Adam(m.parameters(), lr=1e-3) for name, m in models.items()}
    if args.profile:
        return profile(models, optimizers, batch)
    flops = {name: step_flops(m, batch) for name, m in models.items()}
    seconds: dict[tuple[str, str], list[float]] = {}
    peaks: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    for _ in range(args.repeats):
        for precision in PRECISIONS:
            peaks[precision].append(time_matmul(precision))
            for name, model in models.items():
                seconds.setdefault((name, precision), []).append(
                    time_steps(model, optimizers[name], batch, precision, args.steps))
    peak = {p: statistics.median(v) for p, v in peaks.items()}
    rows = []
    print(f"one thread; peak (1024^2 matmul): fp32 {peak['fp32']:.1f} GFLOP/s, "
          f"bf16 {peak['bf16']:.1f} GFLOP/s", file=sys.stderr)
    print("| model | precision | GFLOP per sample | samples/s (1 thread) | GFLOP/s | "
          "of the fp32 peak | of this precision's peak |", file=sys.stderr)
    print("|---|---|---:|---:|---:|---:|---:|", file=sys.stderr)
    for (name, precision), times in seconds.items():
        s = statistics.median(times)
        rate = flops[name] / s / 1e9
        row = {"model": name, "precision": precision, "config": MODELS[name].to_dict(),
               "flops_per_step": flops[name], "batch_size": args.batch_size,
               "seconds_per_step": s, "samples_per_s": args.batch_size / s,
               "gflops_per_s": rate, "of_fp32_peak": rate / peak["fp32"],
               "of_own_peak": rate / peak[precision], "repeats_s": times}
        rows.append(row)
        print(f"| {name} | {precision} | {flops[name] / args.batch_size / 1e9:.4f} | "
              f"{row['samples_per_s']:,.0f} | {rate:.1f} | {row['of_fp32_peak']:.2f} | "
              f"{row['of_own_peak']:.2f} |", file=sys.stderr)
    emit({"peak_gflops": peak, "peak_repeats": peaks, "rows": rows}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
