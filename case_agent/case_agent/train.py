"""Offline training: one readable loop (cleanrl style), resumable and deterministic.

Everything a run needs is in TrainConfig; the run folder ``runs/<name>/`` holds the
config, TensorBoard logs, ``checkpoint.pt`` (weights, optimizer, data RNG, step: the
resume point) and, at the end, ``model.pt`` (weights + model config only).

One process, or several started by ``torchrun`` (DDP over gloo): each of W processes takes
batch_size / W samples of every step from its own data stream, the gradients are averaged,
rank 0 logs and saves. A run is deterministic for a given world size and thread count
(``--threads``: torch's default depends on the machine), and resumes only with the world
size it was started with, on the data it was trained on (another thread count resumes, with
a warning: the same sums in another order).
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from craft_sim.data.dataset import PairData
from craft_sim.files import atomic_write_json, file_sha256

from .checkpoint import (PolicyDefaults, load_checkpoint, model_from_checkpoint,
                         policy_defaults, save_checkpoint, training_test_fraction)
from .heldout import HeldOutStates
from .model import FRAMES, CaseModel, seeded_model
from .model_config import CPV_CHANNELS, CPV_STRIDES, ModelConfig
from .network_policy import ensemble_logits
from .train_config import DISTILL_WEIGHT, LR_SCHEDULES, PRECISIONS, TrainConfig  # noqa: F401

# Keys of the record that may differ between a run and its resumption without changing its
# result. Settings that do not change what is computed (runs_dir: a run folder may be
# moved; the held-out measurement reads the weights only; progress is for acting later),
# and threads: the same sums in another order, to the last bits (a resume warns of it).
_RESUMABLE_DIFFERENCES = {"checkpoint_every", "log_every", "threads", "progress_bar",
                          "runs_dir", "heldout_every", "heldout_states", "snapshot_every",
                          "progress", "stop_after_minutes"}
# Keys added to the record after checkpoints were made: the value that reproduces what the
# code did before the key existed (hidden..lambda_p: ModelConfig's defaults, which
# TrainConfig did not set before it held a ModelConfig).
_BEFORE_THE_FIELD = {"channels": list(CPV_CHANNELS), "strides": list(CPV_STRIDES),
                     "steps_per_pair": 1,
                     "precision": "fp32", "heldout_every": 0, "heldout_states": 4096,
                     "snapshot_every": 0, "hidden": 256, "margin": 1.0, "lambda_h": 1.0,
                     "lambda_p": 1.0, "progress": "latent", "init_from": "",
                     "distill_from": [], "distill_weight": DISTILL_WEIGHT}


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 natively (oneDNN's own check)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def resolve_precision(precision: str) -> str:
    if precision == "auto":
        return "bf16" if bf16_supported() else "fp32"
    return precision


def to_torch(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    out = {k: torch.from_numpy(batch[k]) for k in FRAMES}
    out["action"] = torch.from_numpy(batch["action"])
    if "group" in batch:
        out["group"] = torch.from_numpy(batch["group"])
    return out


class _Loss(nn.Module):
    """The model's loss as a forward pass, the shape DistributedDataParallel wraps."""

    def __init__(self, model: CaseModel, distill_weight: float = 0.0) -> None:
        super().__init__()
        self.model = model
        self.distill_weight = distill_weight

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        return self.model.loss(batch, self.distill_weight)


@torch.no_grad()
def teacher_log_probs(teachers: list[CaseModel], batch: dict[str, torch.Tensor]
                      ) -> torch.Tensor:
    """The teachers' ensemble's normalized action log-probabilities on a training batch
    (in fp32: a target, not a step to speed up)."""
    return torch.log_softmax(ensemble_logits([t.batch_logits(batch) for t in teachers]), 1)


@dataclass(frozen=True)
class _World:
    size: int
    rank: int

    @property
    def leader(self) -> bool:
        return self.rank == 0


def _join_world() -> _World:
    """The torchrun process group (gloo), or a world of one without torchrun."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return _World(1, 0)
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return _World(dist.get_world_size(), dist.get_rank())


def _gather(world: _World, value: Any) -> list[Any]:
    if world.size == 1:
        return [value]
    import torch.distributed as dist

    out: list[Any] = [None] * world.size
    dist.all_gather_object(out, value)
    return out


def _mean_parts(world: _World, parts: dict[str, float]) -> dict[str, float]:
    """The loss parts averaged over the processes (equal local batches)."""
    if world.size == 1:
        return parts
    import torch.distributed as dist

    keys = sorted(parts)
    t = torch.tensor([parts[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(t)
    return {k: float(v) / world.size for k, v in zip(keys, t.tolist())}


def _any_rank(world: _World, flag: bool) -> bool:
    """Whether the flag is set on any process: every rank stops at the same step."""
    if world.size == 1:
        return flag
    import torch.distributed as dist

    t = torch.tensor([int(flag)])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def data_seed(seed: int, world: _World) -> np.random.SeedSequence:
    """A world of one keeps the stream of the original single-process loop."""
    if world.size == 1:
        return np.random.SeedSequence(seed)
    return np.random.SeedSequence(seed, spawn_key=(world.rank,))


def train(config: TrainConfig,
          stop_requested: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Train (or resume) a run; returns a summary. Same config (and world size), same
    result.

    stop_requested (scripts/train.py: a signal arrived) is asked after every step; once it
    is true on any process, the sitting ends there after a checkpoint of that step, as
    --stop-after-minutes does (summary["stopped_at"], summary["stop"] == "requested"), and
    the same config resumes it exactly. Every process must pass one or none."""
    world = _join_world()
    if world.size == 1:
        return _train(config, world, stop_requested)
    import torch.distributed as dist

    try:
        summary = _train(config, world, stop_requested)
        # Every process waits for rank 0's last writes: no rank tears the group down while
        # another still uses it (one did abort at exit without this).
        dist.barrier()
        return summary
    finally:
        dist.destroy_process_group()


def _train(config: TrainConfig, world: _World,
           stop_requested: Callable[[], bool] | None) -> dict[str, Any]:
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.batch_size % (world.size * config.steps_per_pair):
        raise ValueError(f"batch_size {config.batch_size} must be a multiple of the world "
                         f"size ({world.size}) times steps_per_pair ({config.steps_per_pair})")
    local_batch = config.batch_size // world.size
    precision = resolve_precision(config.precision)
    if precision == "bf16" and not bf16_supported() and world.leader:
        # Run as asked (the same recipe on every CPU), but say what it costs here.
        warnings.warn("precision 'bf16' on a CPU without native bfloat16 (oneDNN says this "
                      "one has none): emulated, several times slower than fp32 (about 9x "
                      "on an AVX2-only CPU, docs/benchmarks.md); 'auto' picks fp32 here",
                      RuntimeWarning, stacklevel=2)
    data = PairData(config.data, "train")  # first: bad data leaves no empty run folder
    test_fraction = float(data.meta.config["test_fraction"])
    # The split it is trained on, in every file of its weights, so that evaluation (and
    # --init-from) can check that it tests unseen tasks.
    data_split = {"test_fraction": test_fraction}
    # What the data folder holds (the generator's code and config set its content): a run
    # resumes only on the same data, not on a folder of that name generated anew.
    data_record = json.loads(json.dumps({"code_version": data.meta.code_version,
                                         "config": data.meta.config}))
    # A run resumed has its weights in its checkpoint (and init_sha256 in its record).
    init = (_initial_weights(config, test_fraction)
            if config.init_from and not (config.run_dir / "checkpoint.pt").exists() else None)
    # Before the run folder: a teacher that cannot be used leaves none.
    teachers, teacher_sha = _teachers(config, test_fraction)
    heldout = None
    if world.leader and config.heldout_every:
        heldout = HeldOutStates(config.data, config.heldout_states, config.k)
    run_dir = config.run_dir
    if world.leader:
        run_dir.mkdir(parents=True, exist_ok=True)

    # Seeding: the model's initial weights from the run's seed (the same in every process),
    # each process's data stream from its own numpy Generator; all restored on resume.
    model = seeded_model(config.model, config.seed)
    if init is not None:
        model.load_state_dict(init[0])
    rng = np.random.default_rng(data_seed(config.seed, world))
    start = 0
    seconds_before = 0.0  # training time of the earlier sittings of a resumed run
    last_saved: dict[str, float] = {}
    ckpt_path = run_dir / "checkpoint.pt"
    resumed = None
    if ckpt_path.exists():
        payload = load_checkpoint(ckpt_path)
        _check_resumable(payload, config, world, precision, ckpt_path, data_record)
        saved_record = payload.get("train_config", {})
        saved_sha = saved_record.get("distill_sha256", [])
        if teacher_sha != saved_sha and sorted(teacher_sha) == sorted(saved_sha):
            raise ValueError(f"{ckpt_path}: its run was distilled from the same teachers in "
                             f"another order (the ensemble's sums would differ in the last "
                             f"bits): give --distill-from in the recorded order, "
                             f"{saved_record.get('distill_from')}")
        if teacher_sha != saved_sha:
            raise ValueError(f"{ckpt_path}: its run was distilled from teachers of other "
                             f"contents (sha256 {saved_sha}, now {teacher_sha}); use "
                             f"another --name")
        model = model_from_checkpoint(payload, ckpt_path)
        resumed = payload
        start = int(payload["step"])
        seconds_before = float(payload.get("train_seconds", 0.0))
        last_saved = json.loads(payload.get("last_parts", "{}"))
        states = json.loads(payload["data_rng"])
        rng.bit_generator.state = states if world.size == 1 else states[world.rank]
        if start > config.steps:
            raise ValueError(f"{ckpt_path}: the run is at step {start}, beyond the "
                             f"{config.steps} steps of --samples {config.samples}")
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    if resumed is not None:
        optimizer.load_state_dict(resumed["optimizer"])
    step_module: nn.Module = _Loss(model, config.distill_weight if teachers else 0.0)
    if world.size > 1:
        from torch.nn.parallel import DistributedDataParallel

        step_module = DistributedDataParallel(step_module)
    record = {**config.to_dict(), "world_size": world.size, "precision_used": precision,
              "threads_used": torch.get_num_threads()}
    if teachers:
        record["distill_sha256"] = teacher_sha
    if config.init_from:
        record["init_sha256"] = (init[1] if init is not None
                                 else resumed["train_config"].get("init_sha256"))
    # How the trained policy acts by default (scripts/evaluate.py, the policy node).
    policy = PolicyDefaults(k=config.k, progress=config.progress).to_dict()
    if world.leader:
        atomic_write_json(run_dir / "config.json", record)

    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    writer = SummaryWriter(str(run_dir)) if world.leader else None
    autocast = (torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16"
                else nullcontext())
    model.train()
    t0 = time.perf_counter()
    last: dict[str, float] = last_saved
    bar = tqdm(total=config.steps, initial=start, unit="step", desc=config.name,
               disable=not (config.progress_bar and world.leader))
    step = start
    heldout_last: dict[str, float] = {}
    stop_seconds = None if config.stop_after_minutes is None else 60 * config.stop_after_minutes
    stopped_at, stopped_seconds, stop_reason = None, 0.0, ""

    def measure_heldout(done: int) -> None:
        nonlocal heldout_last
        if heldout is None or writer is None:
            return
        heldout_last = heldout.evaluate(model, autocast)
        for key, value in heldout_last.items():
            writer.add_scalar(f"heldout/{key}", value, done * config.batch_size)

    try:
        for step in range(start, config.steps):
            if config.lr_schedule == "cosine":
                for group in optimizer.param_groups:
                    group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * step / config.steps))
            batch = to_torch(data.sample(rng, local_batch, config.k, config.steps_per_pair))
            if teachers:
                batch["teacher_logp"] = teacher_log_probs(teachers, batch)
            with autocast:
                loss, parts = step_module(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            last = parts
            done = step + 1
            if done % config.log_every == 0 or done == config.steps:
                parts = _mean_parts(world, parts)
                last = parts
                if writer is not None:
                    for key, value in parts.items():
                        writer.add_scalar(f"train/{key}", value, done * config.batch_size)
                    elapsed = time.perf_counter() - t0
                    writer.add_scalar("perf/samples_per_s",
                                      (done - start) * config.batch_size / max(elapsed, 1e-9),
                                      done * config.batch_size)
                bar.set_postfix(loss=f"{parts['loss']:.3f}", acc=f"{parts['accuracy']:.2f}")
            if config.heldout_every and done % config.heldout_every == 0 and done < config.steps:
                measure_heldout(done)
            seconds = seconds_before + time.perf_counter() - t0
            if done % config.checkpoint_every == 0 or done == config.steps:
                _save(ckpt_path, model, optimizer, rng, done, record, policy, parts, world,
                      seconds, data_split, data_record)
                if (stop_seconds is not None and done < config.steps
                        and _any_rank(world, time.perf_counter() - t0 > stop_seconds)):
                    # right after its checkpoint: resumes exactly here, at this time
                    stopped_at, stopped_seconds, stop_reason = done, seconds, "time"
            if config.snapshot_every and done % config.snapshot_every == 0 and world.leader:
                save_checkpoint(run_dir / "snapshots" / f"model_{done * config.batch_size}.pt",
                                model, train_config=record, policy=policy, step=done,
                                train_seconds=seconds, data_split=data_split)
            # Asked on every process at every step (one tiny all_reduce under DDP, next to
            # the gradients' own), so that all stop at this step, with its checkpoint.
            if (stopped_at is None and stop_requested is not None and done < config.steps
                    and _any_rank(world, stop_requested())):
                if done % config.checkpoint_every:
                    _save(ckpt_path, model, optimizer, rng, done, record, policy, parts,
                          world, seconds, data_split, data_record)
                stopped_at, stopped_seconds, stop_reason = done, seconds, "requested"
            bar.update(1)
            if stopped_at is not None:
                break
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    ran = (config.steps if stopped_at is None else stopped_at) - start
    summary = {"name": config.name, "steps": config.steps, "resumed_from": start,
               "world_size": world.size, "precision": precision,
               "samples_per_s": ran * config.batch_size / elapsed if ran else None,
               "train_seconds": seconds_before + elapsed, "final": last}
    if stopped_at is not None:  # the time its checkpoint holds, where the next sitting starts
        summary.update(stopped_at=stopped_at, stop=stop_reason, train_seconds=stopped_seconds)
        if writer is not None:
            writer.close()
        return summary
    if world.leader:
        measure_heldout(config.steps)
        if writer is not None:
            writer.close()
        if heldout_last:
            summary["heldout"] = heldout_last
        save_checkpoint(run_dir / "model.pt", model, train_config=record, policy=policy,
                        train_seconds=seconds_before + elapsed, data_split=data_split)
        atomic_write_json(run_dir / "train_summary.json", summary)
    return summary


_LOSS_WEIGHTS = ("margin", "lambda_h", "lambda_p")  # ModelConfig fields outside the network


def _initial_weights(config: TrainConfig, test_fraction: float
                     ) -> tuple[dict[str, torch.Tensor], str]:
    """The weights of config.init_from and its sha256, once they are known to fit the run:
    the same network, trained on the same split (else its training may have seen this
    run's unseen task lists)."""
    path = Path(config.init_from)
    try:
        payload = load_checkpoint(path)
        model = model_from_checkpoint(payload, path)
    except ValueError as e:
        raise ValueError(f"--init-from {e}") from e
    ours, theirs = config.model.to_dict(), model.config.to_dict()
    # The loss weights may change from one run to the next; the network may not.
    differ = sorted(k for k in ours if ours[k] != theirs.get(k) and k not in _LOSS_WEIGHTS)
    if differ:
        raise ValueError(f"--init-from {path}: its network differs from this run's in "
                         + ", ".join(f"{k} ({theirs.get(k)!r}, here {ours[k]!r})"
                                     for k in differ))
    _check_trained_split(payload, f"--init-from {path}", test_fraction)
    return model.state_dict(), file_sha256(path)


def _check_trained_split(payload: dict[str, Any], what: str, test_fraction: float) -> None:
    """Refuse a model file (`what` names it) whose training may have seen this run's
    unseen task lists: one trained on another split, or recording none."""
    trained = training_test_fraction(payload)
    if trained is None:
        raise ValueError(f"{what}: records no data split (and its training data is not at "
                         f"hand): its training may have seen this run's unseen task lists")
    if trained != test_fraction:
        raise ValueError(f"{what}: trained on a split of test fraction {trained}, this "
                         f"data's is {test_fraction}: its training may have seen this run's "
                         f"unseen task lists")


def _teachers(config: TrainConfig, test_fraction: float
              ) -> tuple[list[CaseModel], list[str]]:
    """The models of config.distill_from, in eval mode, and their files' sha256, once each
    is known to fit: trained on this data's split (else what it learnt of this run's
    unseen task lists would be distilled into it) and with this run's k (its waypoints are
    the samples')."""
    teachers, shas = [], []
    for name in config.distill_from:
        path = Path(name)
        try:
            payload = load_checkpoint(path)
            model = model_from_checkpoint(payload, path)
            k = policy_defaults(payload, path).k
        except ValueError as e:
            raise ValueError(f"--distill-from {e}") from e
        _check_trained_split(payload, f"--distill-from {path}", test_fraction)
        if k != config.k:
            raise ValueError(f"--distill-from {path}: trained with k = {k}, this run has "
                             f"k = {config.k}")
        model.eval().requires_grad_(False)
        teachers.append(model)
        shas.append(file_sha256(path))
    return teachers, shas


def _check_resumable(payload: dict[str, Any], config: TrainConfig, world: _World,
                     precision: str, path: Path, data_record: dict[str, Any]) -> None:
    # Every key of the flat record, with its field's default; keys added to the record
    # after a checkpoint was made take the value that reproduces the old code.
    defaults = {**{f.name: f.default for f in fields(TrainConfig) if f.name != "model"},
                **ModelConfig().to_dict()}
    saved = {**defaults, **_BEFORE_THE_FIELD, **payload.get("train_config", {})}
    now = config.to_dict()
    changed = {k for k in set(defaults) if saved.get(k) != now.get(k)}
    changed -= _RESUMABLE_DIFFERENCES
    # The same data folder named another way (data/paper, /work/main/data/paper).
    if "data" in changed and os.path.realpath(str(saved["data"])) == os.path.realpath(
            config.data):
        changed.discard("data")
    # Teachers named another way or moved: their contents are checked by their sha256.
    if ("distill_from" in changed and len(saved["distill_from"]) == len(now["distill_from"])
            and all(Path(p).is_file() for p in now["distill_from"])):
        changed.discard("distill_from")
    # The same init file, named another way or moved: the same bytes (its weights are in
    # the checkpoint anyway).
    if ("init_from" in changed and saved["init_from"] and now["init_from"]
            and Path(now["init_from"]).is_file()
            and file_sha256(now["init_from"]) == saved.get("init_sha256")):
        changed.discard("init_from")
    # A larger sample budget extends a constant-rate run: the data stream and the steps
    # are the same as a run made with that budget from the start.
    if ("samples" in changed and int(saved.get("samples", 0)) <= config.samples
            and config.lr_schedule == "constant"):
        changed.discard("samples")
    if changed:
        raise ValueError(f"{path}: belongs to a run with another config "
                         f"(differs in {sorted(changed)}); use another --name")
    _check_same_data(payload, config, path, data_record)
    saved_threads = payload.get("train_config", {}).get("threads_used")
    if saved_threads is not None and saved_threads != torch.get_num_threads() and world.leader:
        # Allowed (a run may move to another machine), but sums are then made in another
        # order: the weights differ in the last bits from an unbroken run's.
        warnings.warn(f"{path}: the run computed with {saved_threads} thread(s) per process, "
                      f"this sitting with {torch.get_num_threads()}: it resumes, but not "
                      f"bit-exactly (--threads {saved_threads} would)", RuntimeWarning,
                      stacklevel=2)
    saved_world = int(payload.get("train_config", {}).get("world_size", 1))
    if saved_world != world.size:
        raise ValueError(f"{path}: the run was made by {saved_world} process(es), this is "
                         f"{world.size}: resume it with the same torchrun --nproc-per-node")
    saved_precision = payload.get("train_config", {}).get("precision_used", "fp32")
    if saved_precision != precision:
        raise ValueError(f"{path}: the run computed in {saved_precision}, this machine "
                         f"would use {precision}; resume it where {saved_precision} is used")


def _check_same_data(payload: dict[str, Any], config: TrainConfig, path: Path,
                     data_record: dict[str, Any]) -> None:
    """A run resumes on the data it was trained on: a folder generated anew under the same
    name (another split would put its training task lists among the unseen ones) is
    refused. A checkpoint of before data_record: its split at least."""
    saved = payload.get("data_record")
    if saved is None:
        trained = training_test_fraction(payload)
        now = data_record["config"].get("test_fraction")
        if trained is not None and trained != now:
            raise ValueError(f"{path}: the run was trained on a split of test fraction "
                             f"{trained}, {config.data} now has {now}: its training has "
                             f"seen task lists that are unseen ones here; use another --name")
        return
    if saved != data_record:
        keys = sorted(set(saved["config"]) | set(data_record["config"]))
        differ = [f"{k} {saved['config'].get(k)!r}, now {data_record['config'].get(k)!r}"
                  for k in keys if saved["config"].get(k) != data_record["config"].get(k)]
        if saved["code_version"] != data_record["code_version"]:
            differ.append(f"code_version {saved['code_version']!r}, now "
                          f"{data_record['code_version']!r}")
        raise ValueError(f"{path}: the run was trained on other data than {config.data} "
                         f"holds now (generated anew: {'; '.join(differ)}); use another "
                         f"--name, or the data it was trained on")


def _save(path: Path, model: CaseModel, optimizer: torch.optim.Optimizer,
          rng: np.random.Generator, step: int, record: dict[str, Any],
          policy: dict[str, Any], parts: dict[str, float], world: _World,
          seconds: float, data_split: dict[str, float], data_record: dict[str, Any]
          ) -> None:
    states = _gather(world, rng.bit_generator.state)
    if not world.leader:
        return
    data_rng = json.dumps(states[0] if world.size == 1 else states)
    save_checkpoint(path, model, optimizer=optimizer.state_dict(), step=step,
                    data_rng=data_rng, train_config=record, policy=policy,
                    last_parts=json.dumps(parts), train_seconds=seconds,
                    data_split=data_split, data_record=data_record)


def logged_scalars(run_dir: str | Path, tag: str) -> dict[int, float]:
    """A scalar train() logged to TensorBoard, by sample count (the files of every sitting
    of a resumed run merged; a step logged twice keeps its last value)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return {}
    return {e.step: e.value for e in acc.Scalars(tag)}
