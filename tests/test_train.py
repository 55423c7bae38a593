"""Offline training (case_agent.train) and checkpoints (case_agent.checkpoint): a tiny run
lowers the loss, save/load round trips, resume after a kill gives the very same weights,
same seed same run, refused resumes, bad checkpoint files, and scripts/train.py's errors."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from sim_helpers import load_script, tiny_data

import case_agent.train as train_mod
from case_agent.checkpoint import (FORMAT_VERSION, PolicyDefaults, load_checkpoint,
                                   load_model, model_from_checkpoint, policy_defaults,
                                   save_checkpoint)
from case_agent.model import CaseModel, ModelConfig
from case_agent.train import TrainConfig, logged_scalars, train

ROOT = Path(__file__).resolve().parents[1]
BATCH = 16


pytestmark = pytest.mark.usefixtures("one_thread")  # see tests/conftest.py


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_data(tmp_path_factory.mktemp("train_data") / "tiny")


def config(data_dir: Path, runs: Path, name: str, steps: int, **kw: Any) -> TrainConfig:
    """A tiny run's config; kw in the flat record's keys (model fields among them)."""
    base = dict(data=str(data_dir), variant="case_ci_l", k=4, seed=0, samples=steps * BATCH,
                batch_size=BATCH, lr=1e-3, embed_dim=16, name=name, runs_dir=str(runs),
                checkpoint_every=1000, log_every=1000, threads=1, progress_bar=False)
    base.update(kw)
    return TrainConfig.from_dict(base)


def changed(cfg: TrainConfig, **kw: Any) -> TrainConfig:
    """cfg with some flat record keys changed (model fields too)."""
    return TrainConfig.from_dict({**cfg.to_dict(), **kw})


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path)["model"]


def assert_same_tensors(a: Any, b: Any, where: str = "") -> None:
    """Recursively equal: dicts/lists of tensors compared with torch.equal."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype, where
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a, key=str) == sorted(b, key=str), where
        for k in a:
            assert_same_tensors(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_tensors(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def differs(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return any(not torch.equal(a[k], b[k]) for k in a)


class Stop(Exception):
    """Stands in for a kill in the middle of a run."""


def stop_after(monkeypatch: pytest.MonkeyPatch, n_batches: int) -> None:
    """The run dies when it asks for batch n_batches + 1."""
    calls = [0]
    real = train_mod.to_torch

    def to_torch(batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        calls[0] += 1
        if calls[0] > n_batches:
            raise Stop
        return real(batch)
    monkeypatch.setattr(train_mod, "to_torch", to_torch)


def killed_after(cfg: TrainConfig, monkeypatch: pytest.MonkeyPatch, n_batches: int) -> None:
    """Run cfg until it dies asking for batch n_batches + 1 (its checkpoints stay)."""
    stop_after(monkeypatch, n_batches)
    with pytest.raises(Stop):
        train(cfg)
    monkeypatch.undo()


class Clock:
    """train()'s clock (its time.perf_counter) for a test: each reading `tick` s on."""

    def __init__(self, tick: float) -> None:
        self.now, self.tick = 0.0, tick

    def perf_counter(self) -> float:
        self.now += self.tick
        return self.now


def use_clock(monkeypatch: pytest.MonkeyPatch, tick: float) -> None:
    monkeypatch.setattr(train_mod, "time", Clock(tick))


# --- config ----------------------------------------------------------------------------
def test_train_config_checks() -> None:
    assert TrainConfig(samples=1000, batch_size=256).steps == 4
    assert TrainConfig(model=ModelConfig(variant="case"), k=2, seed=3).name == "case_k2_s3"
    for bad, message in (({"variant": "nope"}, "variant"), ({"samples": 0}, "samples"),
                         ({"batch_size": 0}, "batch_size"), ({"k": -1}, "k must"),
                         ({"lr": 0.0}, "lr must"), ({"checkpoint_every": 0}, "checkpoint"),
                         ({"log_every": 0}, "log_every"), ({"embed_dim": 0}, "embed_dim"),
                         ({"channels": (8, 8)}, "channels"), ({"channels": (8, 0, 8)},
                                                               "channels"),
                         ({"steps_per_pair": 3}, "divide"), ({"steps_per_pair": 0}, ">= 1"),
                         ({"precision": "fp16"}, "precision"),
                         ({"lr_schedule": "linear"}, "lr_schedule"),
                         ({"progress": "psychic"}, "progress must"),
                         ({"heldout_every": -1}, "heldout_every"),
                         ({"stop_after_minutes": 0.0}, "stop_after_minutes must be finite"),
                         ({"stop_after_minutes": float("inf")}, "finite and > 0, got inf"),
                         ({"distill_weight": 0.0, "distill_from": ["t.pt"]},
                          r"distill_weight must be in \(0, 1\]"),
                         ({"distill_weight": 1.5}, "distill_weight must be in"),
                         ({"distill_weight": float("nan")}, "distill_weight must be in"),
                         ({"distill_weight": 0.2}, r"it needs distill_from \(no teacher"),
                         ({"distill_from": "t.pt"}, "a list of model files, got the single "
                                                    "str 't.pt'"),
                         ({"no_such_key": 1}, "unknown training config keys.*no_such_key")):
        with pytest.raises(ValueError, match=message):
            TrainConfig.from_dict(bad)
    with pytest.raises(ValueError, match="model must be a ModelConfig"):
        TrainConfig(model={"variant": "case"})
    wide = TrainConfig.from_dict({"channels": [32, 64, 128]})
    assert wide.model.channels == (32, 64, 128)
    assert wide.to_dict()["channels"] == [32, 64, 128]


def test_the_record_is_flat_and_reads_back() -> None:
    """config.json and checkpoints keep one flat record (model fields among the others, as
    the runs made before TrainConfig held a ModelConfig); from_dict reads it back, also
    from a run's config.json with its world_size and precision_used."""
    cfg = TrainConfig(model=ModelConfig(variant="cpv_full", hidden=64, margin=0.5,
                                        lambda_h=2.0, lambda_p=0.0, channels=(8, 16, 32)),
                      k=2, progress="reference", name="x")
    record = cfg.to_dict()
    assert "model" not in record
    assert {k: record[k] for k in ("variant", "hidden", "margin", "lambda_h", "lambda_p",
                                   "channels", "k", "progress")} == {
        "variant": "cpv_full", "hidden": 64, "margin": 0.5, "lambda_h": 2.0, "lambda_p": 0.0,
        "channels": [8, 16, 32], "k": 2, "progress": "reference"}
    assert TrainConfig.from_dict(record) == cfg
    assert TrainConfig.from_dict(json.loads(json.dumps(
        {**record, "world_size": 2, "precision_used": "bf16"}))) == cfg


# --- a tiny run ------------------------------------------------------------------------
def test_tiny_run_lowers_the_loss(data_dir: Path, tmp_path: Path,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[dict[str, float]] = []
    real = CaseModel.loss

    def loss(self: CaseModel, batch: dict[str, torch.Tensor], *args: Any) -> Any:
        total, parts = real(self, batch, *args)
        seen.append(parts)
        return total, parts
    monkeypatch.setattr(CaseModel, "loss", loss)
    cfg = config(data_dir, tmp_path, "tiny", steps=100, batch_size=32, samples=3200, lr=3e-3,
                 log_every=10, checkpoint_every=40)
    global_state = torch.random.get_rng_state()
    summary = train(cfg)
    assert torch.equal(torch.random.get_rng_state(), global_state)  # seeds its own
    assert len(seen) == cfg.steps == 100
    first, last = seen[:10], seen[-10:]
    mean = lambda parts, key: float(np.mean([p[key] for p in parts]))  # noqa: E731
    assert mean(last, "loss") < mean(first, "loss") - 0.5
    assert mean(last, "loss_a") < mean(first, "loss_a")
    assert mean(last, "loss_h") < mean(first, "loss_h")
    assert summary["steps"] == 100 and summary["resumed_from"] == 0
    assert summary["final"] == seen[-1]
    # The run folder: config, summary, resume point and final model (same weights).
    run = tmp_path / "tiny"
    assert json.loads((run / "config.json").read_text())["lr"] == 3e-3
    assert json.loads((run / "train_summary.json").read_text())["steps"] == 100
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 100 and ckpt["train_config"]["name"] == "tiny"
    assert ckpt["policy"] == {"k": 4, "progress": "latent"}  # how it acts by default
    final = load_model(run / "model.pt")
    assert not final.training and final.config == cfg.model
    assert_same_tensors(final.state_dict(), ckpt["model"])
    test_fraction = json.loads((data_dir / "meta.json").read_text())["config"]["test_fraction"]
    assert load_checkpoint(run / "model.pt")["data_split"] == {"test_fraction": test_fraction}
    assert load_checkpoint(run / "model.pt")["policy"] == ckpt["policy"]
    assert not list(run.glob(".*.tmp"))  # no temporary files left behind
    # TensorBoard logs, every log_every steps, on a samples axis.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run))
    events.Reload()
    tags = events.Tags()["scalars"]
    for tag in ("train/loss", "train/loss_a", "train/loss_h", "train/loss_p",
                "train/accuracy", "perf/samples_per_s"):
        assert tag in tags, tags
    logged = events.Scalars("train/loss")
    assert [e.step for e in logged] == [32 * s for s in range(10, 101, 10)]
    assert logged[-1].value == pytest.approx(seen[-1]["loss"])
    assert logged_scalars(run, "train/loss") == {e.step: e.value for e in logged}
    # scripts/train_curve.py: window means of the logged accuracy (5 logs per window).
    acc = [p["accuracy"] for p in seen[9::10]]
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "train_curve.py"), str(run),
                           "--window", "1600"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    row = next(line for line in proc.stdout.splitlines() if line.startswith("| `tiny`"))
    cells = [float(c) for c in row.split("|")[2:-1]]
    assert cells == pytest.approx([np.mean(acc[:5]), np.mean(acc[5:])], abs=6e-4)


# --- checkpoints -----------------------------------------------------------------------
class NotAllowed:
    """A pickled object of an arbitrary class: weights_only=True must refuse it."""


def test_checkpoint_roundtrip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = CaseModel(ModelConfig(variant="cpv_full", embed_dim=8, hidden=12, margin=0.5))
    path = tmp_path / "sub" / "m.pt"
    save_checkpoint(path, model, step=7, note="hello")
    assert [p.name for p in path.parent.iterdir()] == ["m.pt"]
    raw = torch.load(path, map_location="cpu", weights_only=True)  # safe loading works
    assert raw["format_version"] == FORMAT_VERSION and raw["step"] == 7
    payload = load_checkpoint(path)
    assert payload["note"] == "hello" and payload["model_config"] == model.config.to_dict()
    loaded = load_model(path)
    assert loaded.config == model.config and not loaded.training
    assert_same_tensors(loaded.state_dict(), model.state_dict())
    # Overwriting is atomic in the sense that the file is always a whole checkpoint.
    save_checkpoint(path, loaded, step=8)
    assert load_checkpoint(path)["step"] == 8


def test_checkpoint_is_loaded_with_weights_only(tmp_path: Path) -> None:
    model = CaseModel(ModelConfig(variant="case", embed_dim=8, hidden=8))
    path = tmp_path / "evil.pt"
    torch.save({"format_version": FORMAT_VERSION, "model_config": model.config.to_dict(),
                "model": model.state_dict(), "extra": NotAllowed()}, path)
    assert isinstance(torch.load(path, weights_only=False)["extra"], NotAllowed)
    with pytest.raises(ValueError, match="evil.pt"):
        load_checkpoint(path)


def test_bad_checkpoint_files(tmp_path: Path) -> None:
    model = CaseModel(ModelConfig(variant="case_ci", embed_dim=8, hidden=8))
    good = tmp_path / "good.pt"
    save_checkpoint(good, model)
    data = good.read_bytes()
    cases = {
        "random.pt": np.random.default_rng(0).bytes(len(data)),
        "truncated.pt": data[:len(data) // 2],
        "empty.pt": b"",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=name):
            load_checkpoint(tmp_path / name)
        with pytest.raises(ValueError, match=name):
            load_model(tmp_path / name)
    with pytest.raises(ValueError, match="missing.pt.*not found"):
        load_checkpoint(tmp_path / "missing.pt")
    payload = load_checkpoint(good)

    def write(name: str, obj: Any) -> Path:
        torch.save(obj, tmp_path / name)
        return tmp_path / name
    with pytest.raises(ValueError, match=r"version.pt.*version 99"):
        load_checkpoint(write("version.pt", {**payload, "format_version": 99}))
    with pytest.raises(ValueError, match=r"nover.pt.*format_version"):
        load_checkpoint(write("nover.pt", {k: v for k, v in payload.items()
                                           if k != "format_version"}))
    with pytest.raises(ValueError, match=r"tensor.pt"):
        load_checkpoint(write("tensor.pt", torch.zeros(3)))
    with pytest.raises(ValueError, match=r"noweights.pt.*'model'"):
        load_checkpoint(write("noweights.pt", {k: v for k, v in payload.items()
                                               if k != "model"}))
    # A readable file whose config or weights do not make a model.
    bad_cfg = write("badcfg.pt", {**payload, "model_config": {"variant": "nope"}})
    with pytest.raises(ValueError, match=r"badcfg.pt.*model config"):
        load_model(bad_cfg)
    for bad in ({"hidden": 0}, {"no_such_field": 1}):
        with pytest.raises(ValueError, match=r"somewhere.pt: bad model config"):
            model_from_checkpoint({**payload, "model_config": bad}, "somewhere.pt")
    other = CaseModel(ModelConfig(variant="case_ci", embed_dim=4, hidden=8))
    misfit = write("misfit.pt", {**payload, "model": other.state_dict()})
    with pytest.raises(ValueError, match=r"misfit.pt.*do not fit"):
        load_model(misfit)


def test_a_checkpoint_records_its_policy_and_older_ones_default(tmp_path: Path) -> None:
    model = CaseModel(ModelConfig(variant="case", embed_dim=8, hidden=8))
    cases = [({"policy": {"k": 2, "progress": "oracle"}, "train_config": {"k": 6}},
              PolicyDefaults(2, "oracle")),
             ({"train_config": {"k": 6}}, PolicyDefaults(6, "latent")),  # before the record
             ({}, PolicyDefaults(4, "latent"))]  # before train_config.k
    for extra, expect in cases:
        save_checkpoint(tmp_path / "m.pt", model, **extra)
        assert policy_defaults(load_checkpoint(tmp_path / "m.pt"), "m.pt") == expect
    for bad in ({"k": -1, "progress": "latent"}, {"k": 2, "progress": "psychic"},
                {"k": 2}, {"k": "4", "progress": "latent"}, [4, "latent"]):
        with pytest.raises(ValueError, match="there.pt: bad policy record"):
            policy_defaults({"policy": bad}, "there.pt")


# --- resume and determinism -----------------------------------------------------------
@pytest.mark.parametrize("fast", ({}, {"steps_per_pair": 4, "precision": "bf16"}),
                         ids=("plain", "grouped_bf16"))
def test_resume_after_a_kill_gives_identical_weights(data_dir: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     fast: dict[str, Any]) -> None:
    steps = 8
    whole = config(data_dir, tmp_path, "whole", steps, checkpoint_every=3, **fast)
    train(whole)
    # Killed during step 6: the last checkpoint is at step 3, steps 4-5 are lost.
    broken = replace(whole, name="broken")
    stop_after(monkeypatch, 5)
    with pytest.raises(Stop):
        train(broken)
    run = tmp_path / "broken"
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 3
    assert not (run / "model.pt").exists()
    monkeypatch.undo()
    # Resumed (with other checkpoint/log intervals, which do not change the result).
    summary = train(replace(broken, checkpoint_every=2, log_every=1))
    assert summary["resumed_from"] == 3 and summary["steps"] == steps
    a, b = load_checkpoint(tmp_path / "whole" / "checkpoint.pt"), load_checkpoint(
        run / "checkpoint.pt")
    assert a["step"] == b["step"] == steps
    assert_same_tensors(a["model"], b["model"], "model")
    assert_same_tensors(a["optimizer"], b["optimizer"], "optimizer")
    assert a["data_rng"] == b["data_rng"]
    assert_same_tensors(weights(tmp_path / "whole" / "model.pt"), weights(run / "model.pt"))
    # Running a finished run again trains nothing and keeps its weights.
    again = train(broken)
    assert again["resumed_from"] == steps
    assert_same_tensors(weights(run / "model.pt"), a["model"])


def test_a_sitting_stopped_on_time_resumes_to_the_same_weights(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--stop-after-minutes ends the sitting at the first checkpoint past the time (here at
    once: the first one, step 3), leaving no model; the run then resumes from it to the
    weights of a run made in one go."""
    steps = 7
    whole = config(data_dir, tmp_path, "whole", steps, checkpoint_every=3)
    train(whole)
    cut = replace(whole, name="cut", stop_after_minutes=1e-9)
    use_clock(monkeypatch, 100.0)  # a slow first sitting ...
    summary = train(cut)
    run = tmp_path / "cut"
    assert summary["stopped_at"] == 3 and summary["steps"] == steps
    assert summary["train_seconds"] >= 100
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 3
    assert not (run / "model.pt").exists() and not (run / "train_summary.json").exists()
    use_clock(monkeypatch, 1e-6)  # ... and a fast second one: its time adds to the first's
    again = train(cut)  # the same command: one more sitting, stopped at the next checkpoint
    assert again["resumed_from"] == 3 and again["stopped_at"] == 6
    assert summary["train_seconds"] < again["train_seconds"] < summary["train_seconds"] + 1
    monkeypatch.undo()
    last = train(replace(cut, stop_after_minutes=60.0))  # time enough to finish
    assert last["resumed_from"] == 6 and "stopped_at" not in last
    assert_same_tensors(weights(tmp_path / "whole" / "model.pt"), weights(run / "model.pt"))
    # The script: exit status 0 (what was asked), and how to resume.
    proc = run_script("--data", str(data_dir), "--runs-dir", str(tmp_path), "--name", "cli",
                      "--samples", str(steps * BATCH), "--batch-size", str(BATCH),
                      "--embed-dim", "16", "--checkpoint-every", "2", "--threads", "1",
                      "--no-progress-bar", "--stop-after-minutes", "1e-9")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "stopped at step 2 of 7" in proc.stderr and "resumes it" in proc.stderr
    assert not (tmp_path / "cli" / "model.pt").exists()
    # A setting of the sitting, not of the run: in no record.
    assert "stop_after_minutes" not in json.loads((run / "config.json").read_text())
    assert "stop_after_minutes" not in load_checkpoint(run / "model.pt")["train_config"]


def test_a_requested_stop_saves_its_step_and_resumes_to_the_same_weights(
        data_dir: Path, tmp_path: Path) -> None:
    """stop_requested (a signal, in scripts/train.py) ends the sitting after the step in
    progress, with a checkpoint of that step though it is none of the periodic ones; the
    run resumes from it to the weights of a run made in one go."""
    steps = 7
    whole = config(data_dir, tmp_path, "whole", steps, checkpoint_every=3)
    train(whole)
    asked = [0]

    def after_five() -> bool:
        asked[0] += 1
        return asked[0] >= 5

    cut = replace(whole, name="cut")
    summary = train(cut, stop_requested=after_five)
    run = tmp_path / "cut"
    assert summary["stopped_at"] == 5 and summary["stop"] == "requested"
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 5
    assert not (run / "model.pt").exists()
    last = train(cut, stop_requested=lambda: False)
    assert last["resumed_from"] == 5 and "stopped_at" not in last
    assert_same_tensors(weights(tmp_path / "whole" / "model.pt"), weights(run / "model.pt"))
    # Asked at the last step, there is nothing left to stop: the run ends with its model.
    late = replace(whole, name="late")
    assert train(late, stop_requested=lambda: True)["stopped_at"] == 1
    for step in range(2, steps):
        assert train(late, stop_requested=lambda: True)["stopped_at"] == step
    done = train(late, stop_requested=lambda: True)
    assert "stopped_at" not in done and done["resumed_from"] == steps - 1
    assert_same_tensors(weights(tmp_path / "whole" / "model.pt"),
                        weights(late.run_dir / "model.pt"))


def start_long_run(args: list[str], run: Path) -> subprocess.Popen:
    """A run far longer than a test, started, and waited for until it trains (its
    config.json is written after scripts/train.py installs its signal handlers)."""
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (run / "config.json").exists():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "the run never started"
        time.sleep(0.05)
    time.sleep(0.5)  # some steps in
    return proc


def test_a_signal_stops_the_script_after_a_checkpoint_of_its_step(
        data_dir: Path, tmp_path: Path) -> None:
    """SIGTERM, twice at once (a process and its group signalled): one stop, after a
    checkpoint of its step; exit 143. (SIGINT: through torchrun, below.)"""
    signum = signal.SIGTERM
    proc = start_long_run(
        [sys.executable, str(ROOT / "scripts" / "train.py"), "--data", str(data_dir),
         "--runs-dir", str(tmp_path), "--name", "long", "--samples", "10000000",
         "--batch-size", str(BATCH), "--embed-dim", "8", "--checkpoint-every", "100000",
         "--threads", "1", "--no-progress-bar"], tmp_path / "long")
    proc.send_signal(signum)
    time.sleep(0.05)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err[-3000:]
    found = re.search(rf"{signal.Signals(signum).name}: stopped at step (\d+) of 625000 "
                      r"after its checkpoint; the same command resumes it", err)
    assert found, err[-3000:]
    step = int(found.group(1))
    assert 0 < step < 100000 and "Traceback" not in err
    assert load_checkpoint(tmp_path / "long" / "checkpoint.pt")["step"] == step
    assert not (tmp_path / "long" / "model.pt").exists()


def test_init_from_starts_from_a_models_weights_and_resumes(data_dir: Path,
                                                             tmp_path: Path) -> None:
    """--init-from: the weights of a model file (a fresh optimizer), recorded with the
    file's sha256; resumed in sittings to the weights of one go."""
    base = config(data_dir, tmp_path, "base", 4)
    train(base)
    source = tmp_path / "base" / "model.pt"
    # At a rate too small to move fp32 weights, training keeps exactly the initial ones.
    still = train(changed(base, name="still", init_from=str(source), lr=1e-30, samples=2 * BATCH))
    assert "stopped_at" not in still
    assert_same_tensors(weights(source), weights(tmp_path / "still" / "model.pt"))
    tuned = changed(base, name="tuned", init_from=str(source), samples=5 * BATCH, seed=7)
    train(tuned)
    record = load_checkpoint(tmp_path / "tuned" / "model.pt")["train_config"]
    assert record["init_from"] == str(source)
    assert record["init_sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    assert differs(weights(tmp_path / "tuned" / "model.pt"),
                   weights(train_scratch(changed(tuned, name="scratch", init_from=""))))
    cut = replace(tuned, name="cut")
    assert train(cut, stop_requested=lambda: True)["stopped_at"] == 1
    # Another init file is another run; the same one moved (the same bytes) is this one.
    with pytest.raises(ValueError, match=r"checkpoint.pt.*'init_from'"):
        train(replace(cut, init_from=str(tmp_path / "still" / "model.pt")))
    moved = tmp_path / "moved.pt"
    shutil.copy(source, moved)
    train(replace(cut, init_from=str(moved)))
    assert_same_tensors(weights(tmp_path / "tuned" / "model.pt"),
                        weights(tmp_path / "cut" / "model.pt"))
    assert load_checkpoint(tmp_path / "cut" / "model.pt")["train_config"]["init_sha256"] \
        == record["init_sha256"]


def train_scratch(cfg: TrainConfig) -> Path:
    train(cfg)
    return cfg.run_dir / "model.pt"


def test_init_from_refuses_another_network_or_split(data_dir: Path, tmp_path: Path) -> None:
    base = config(data_dir, tmp_path, "base", 2)
    train(base)
    source = tmp_path / "base" / "model.pt"
    with pytest.raises(ValueError, match=r"differs from this run's in embed_dim \(16, here 8\)"):
        train(changed(base, name="wide", init_from=str(source), embed_dim=8))
    other = tmp_path / "other_split.pt"
    save_checkpoint(other, load_model(source), data_split={"test_fraction": 0.5})
    with pytest.raises(ValueError, match="test fraction 0.5, this data's is .*unseen task"):
        train(changed(base, name="leak", init_from=str(other)))
    with pytest.raises(ValueError, match="--init-from .*gone.pt: checkpoint file not found"):
        train(changed(base, name="gone", init_from=str(tmp_path / "gone.pt")))
    assert not any((tmp_path / n).exists() for n in ("wide", "leak", "gone"))


def test_distillation_targets_the_teachers_and_resumes(data_dir: Path,
                                                      tmp_path: Path) -> None:
    """--distill-from: the action loss is (1 - w) CE + w KL(teachers || model), the
    teachers' ensemble as target; recorded with their sha256, resumed exactly, refused when
    a teacher changed."""
    base = config(data_dir, tmp_path, "base", 4, variant="case_ci")
    train(base)
    other = changed(base, name="other", seed=3)
    train(other)
    teachers = [tmp_path / "base" / "model.pt", tmp_path / "other" / "model.pt"]
    # The target: the ensemble's renormalized geometric mean; the model as its own
    # teacher adds no loss; another target is the KL to it, weighed by w.
    model = load_model(teachers[0])
    batch = train_mod.to_torch(train_mod.PairData(str(data_dir), "train").sample(
        np.random.default_rng(0), BATCH, 4))
    ensemble = [load_model(p) for p in teachers]
    mean = sum(torch.log_softmax(t.batch_logits(batch), 1) for t in ensemble) / 2
    target = train_mod.teacher_log_probs(ensemble, batch)
    assert torch.allclose(target, mean - torch.logsumexp(mean, 1, keepdim=True), atol=1e-6)
    assert torch.allclose(target.exp().sum(1), torch.ones(BATCH))
    with torch.no_grad():
        ce = model.loss(batch)[1]["loss_a"]
        batch["teacher_logp"] = train_mod.teacher_log_probs([model], batch)
        total, parts = model.loss(batch, 0.5)
        assert parts["loss_distill"] == pytest.approx(0.0, abs=1e-6)
        assert float(total) == pytest.approx(0.5 * ce, rel=1e-5)
        far = torch.log_softmax(3 * torch.randn(BATCH, target.shape[1],
                                                generator=torch.Generator().manual_seed(0)), 1)
        batch["teacher_logp"] = far
        own = torch.log_softmax(model.batch_logits(batch), 1)
        kl = float((far.exp() * (far - own)).sum(1).mean())
        total, parts = model.loss(batch, 0.25)
    assert kl > 0.1 and parts["loss_distill"] == pytest.approx(kl, rel=1e-5)
    assert float(total) == pytest.approx(0.75 * ce + 0.25 * kl, rel=1e-5)
    assert "loss_distill" not in model.loss(batch)[1]  # no weight: plain behaviour cloning
    # A run: recorded, another run than plain training, resumed to the same weights.
    student = changed(base, name="student", seed=5, samples=5 * BATCH,
                      distill_from=[str(p) for p in teachers], distill_weight=0.5)
    train(student)
    record = load_checkpoint(tmp_path / "student" / "model.pt")["train_config"]
    assert record["distill_from"] == [str(p) for p in teachers]
    assert record["distill_sha256"] == [hashlib.sha256(p.read_bytes()).hexdigest()
                                        for p in teachers]
    assert differs(weights(tmp_path / "student" / "model.pt"),
                   weights(train_scratch(changed(student, name="plain", distill_from=[]))))
    cut = replace(student, name="cut")
    assert train(cut, stop_requested=lambda: True)["stopped_at"] == 1
    moved = [tmp_path / "t0.pt", tmp_path / "t1.pt"]
    for a, b in zip(teachers, moved):
        shutil.copy(a, b)
    train(replace(cut, distill_from=tuple(str(p) for p in moved)))  # the same bytes, moved
    assert_same_tensors(weights(tmp_path / "student" / "model.pt"),
                        weights(tmp_path / "cut" / "model.pt"))
    cut2 = replace(student, name="cut2")
    train(cut2, stop_requested=lambda: True)
    with pytest.raises(ValueError, match="the same teachers in another order"):
        train(replace(cut2, distill_from=tuple(str(p) for p in reversed(teachers))))
    with pytest.raises(ValueError, match=r"differs in \['distill_from'\]"):
        train(replace(cut2, distill_from=()))
    shutil.copy(teachers[0], moved[1])  # a teacher file now holds another model
    with pytest.raises(ValueError, match="distilled from teachers of other contents"):
        train(replace(cut2, distill_from=tuple(str(p) for p in moved)))


def test_distillation_refuses_a_teacher_it_cannot_use(data_dir: Path, tmp_path: Path) -> None:
    base = config(data_dir, tmp_path, "base", 2, variant="case_ci")
    train(base)
    source = tmp_path / "base" / "model.pt"
    leak = tmp_path / "other_split.pt"
    save_checkpoint(leak, load_model(source), data_split={"test_fraction": 0.5})
    unknown = tmp_path / "no_split.pt"
    save_checkpoint(unknown, load_model(source), train_config={"k": 4})
    for name, teacher, kw, message in (
            ("leak", leak, {}, "test fraction 0.5, this data's is .*unseen task lists"),
            ("unknown", unknown, {}, "no_split.pt: records no data split"),
            ("k2", source, {"k": 2}, "trained with k = 4, this run has k = 2"),
            ("gone", tmp_path / "gone.pt", {}, "--distill-from .*gone.pt: checkpoint file")):
        with pytest.raises(ValueError, match=message):
            train(changed(base, name=name, distill_from=[str(teacher)], **kw))
        assert not (tmp_path / name).exists()


def test_same_seed_same_run(data_dir: Path, tmp_path: Path) -> None:
    for variant in ("case", "cpv_full"):
        runs = [config(data_dir, tmp_path, f"{variant}_{i}", 4, variant=variant, seed=seed,
                       steps_per_pair=2, precision="bf16")
                for i, seed in enumerate((5, 5, 6))]
        out = []
        for run in runs:
            train(run)
            out.append(weights(tmp_path / run.name / "model.pt"))
        assert_same_tensors(out[0], out[1], variant)
        assert differs(out[0], out[2]), variant


def test_resume_with_another_config_is_refused(data_dir: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = config(data_dir, tmp_path, "run", 4, checkpoint_every=1)
    killed_after(cfg, monkeypatch, 2)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    before = ckpt.read_bytes()
    for change, field in (({"lr": 3e-3}, "lr"), ({"seed": 1}, "seed"), ({"k": 2}, "k"),
                          ({"variant": "case"}, "variant"), ({"batch_size": 8}, "batch_size"),
                          ({"embed_dim": 8}, "embed_dim"), ({"channels": (8, 8, 8)}, "channels"),
                          ({"steps_per_pair": 2}, "steps_per_pair"),
                          ({"precision": "bf16"}, "precision")):
        with pytest.raises(ValueError, match=rf"checkpoint.pt.*'{field}'"):
            train(changed(cfg, **change))
    other = shutil.copytree(cfg.data, tmp_path / "other_data")
    with pytest.raises(ValueError, match=r"checkpoint.pt.*'data'"):
        train(changed(cfg, data=str(other)))  # another folder
    assert ckpt.read_bytes() == before  # a refused resume leaves the run as it was
    # The same folder by another name (relative from its parent) resumes.
    monkeypatch.chdir(Path(cfg.data).resolve().parent)
    assert train(changed(cfg, data=Path(cfg.data).resolve().name))["resumed_from"] == 2


def test_resume_on_data_generated_anew_is_refused(data_dir: Path, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # The same folder name, other content: resuming would train on other pairs (and, with
    # another split, on task lists that are unseen ones there).
    data = shutil.copytree(data_dir, tmp_path / "data")
    cfg = config(data, tmp_path / "runs", "run", 4, checkpoint_every=1)
    killed_after(cfg, monkeypatch, 2)
    ckpt = cfg.run_dir / "checkpoint.pt"
    meta_path = data / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "config": {**meta["config"], "seed": 99}}))
    with pytest.raises(ValueError, match=re.escape(f"{ckpt}: the run was trained on other "
                                                   f"data than {data} holds now "
                                                   f"(generated anew: seed 0, now 99)")):
        train(cfg)
    meta_path.write_text(json.dumps(meta))  # the data it was trained on: resumes
    assert train(cfg)["resumed_from"] == 2


def test_a_checkpoint_of_before_the_data_record_is_checked_by_its_split(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = config(data_dir, tmp_path, "run", 4, checkpoint_every=1)
    killed_after(cfg, monkeypatch, 2)
    ckpt = cfg.run_dir / "checkpoint.pt"
    payload = load_checkpoint(ckpt)
    del payload["data_record"]  # as checkpoints were written before it
    torch.save({**payload, "data_split": {"test_fraction": 0.3}}, ckpt)
    with pytest.raises(ValueError, match=re.escape(
            f"{ckpt}: the run was trained on a split of test fraction 0.3, {data_dir} now "
            f"has 0.2")):
        train(cfg)
    torch.save(payload, ckpt)  # its own split: resumes
    assert train(cfg)["resumed_from"] == 2


def test_resume_on_another_thread_count_warns_that_it_is_not_bit_exact(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = config(data_dir, tmp_path, "run", 6, checkpoint_every=1)
    killed_after(cfg, monkeypatch, 2)
    stop_after(monkeypatch, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same thread count: no warning
        with pytest.raises(Stop):
            train(cfg)
    monkeypatch.undo()
    assert load_checkpoint(cfg.run_dir / "checkpoint.pt")["step"] == 4
    try:
        with pytest.warns(RuntimeWarning, match=r"computed with 1 thread\(s\) per process, "
                          r"this sitting with 2: it resumes, but not bit-exactly"):
            assert train(changed(cfg, threads=2))["resumed_from"] == 4
    finally:
        torch.set_num_threads(1)  # the module's setting (train() set 2)


@pytest.mark.parametrize("damage", ("random", "truncated"))
def test_resume_from_a_bad_checkpoint_names_the_file(data_dir: Path, tmp_path: Path,
                                                     damage: str) -> None:
    cfg = config(data_dir, tmp_path, "run", 2)
    train(cfg)
    ckpt = tmp_path / "run" / "checkpoint.pt"
    data = ckpt.read_bytes()
    ckpt.write_bytes(np.random.default_rng(1).bytes(len(data)) if damage == "random"
                     else data[:len(data) // 2])
    with pytest.raises(ValueError, match=re.escape(str(ckpt))):
        train(cfg)


# --- scripts/train.py ------------------------------------------------------------------
def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *args],
                          capture_output=True, text=True, timeout=180)


@pytest.mark.parametrize("args,message", [
    (("--variant", "nope"), "invalid choice 'nope' for argument '--variant'"),
    (("--samples", "0"), "samples must be >= 1, got 0"),
    (("--seed", "-1"), "seed must be >= 0, got -1"),
    (("--threads", "-2"), "threads must be >= 0, got -2"),
    (("--heldout-states", "200000"), "heldout_states must be at most 131072, got 200000"),
    (("--lr", "abc"), "Error parsing --lr"),
    (("--channels", "8", "8"), "Expected 3 values"),
    (("--no-such-flag",), "Unrecognized options: --no-such-flag"),
])
def test_train_script_bad_args(args: tuple[str, ...], message: str, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    # In this process (a subprocess importing torch per case cost 5-6 s each); the
    # subprocess test below shows the same refusal from the script as a user runs it.
    with pytest.raises(SystemExit) as exit_info:
        load_script("train").main([*args, "--runs-dir", str(tmp_path)])
    assert exit_info.value.code != 0
    stderr = capsys.readouterr().err
    assert message in stderr, stderr
    assert not any(tmp_path.iterdir())  # nothing was started


def test_train_script_names_a_runs_dir_it_cannot_write(data_dir: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    assert load_script("train").main(["--data", str(data_dir), "--runs-dir", "/proc/x",
                                      "--samples", "16", "--batch-size", "16", "--threads",
                                      "1", "--no-progress-bar"]) == 1
    assert "error: [Errno 2] No such file or directory: '/proc/x'" in capsys.readouterr().err


def test_train_script_bad_args_from_the_command_line(tmp_path: Path) -> None:
    proc = run_script("--variant", "nope", "--runs-dir", str(tmp_path))
    assert proc.returncode == 2
    assert "invalid choice 'nope' for argument '--variant'" in proc.stderr, proc.stderr
    assert not any(tmp_path.iterdir())


def test_train_script_parses_and_refuses_without_torch(tmp_path: Path) -> None:
    # A fresh interpreter (this one has torch): the flags are parsed, and a bad one refused,
    # before torch is imported (it costs about 5 s); train() imports it only after that.
    code = (
        "import sys\n"
        f"sys.path.insert(0, {str(ROOT / 'tests')!r})\n"
        "from sim_helpers import load_script\n"
        "script = load_script('train')\n"
        "config = script.parse_args(['--channels', '32', '64', '128', '--variant', 'cpv_full'])\n"
        "print(config.model.channels, config.model.variant, 'torch' in sys.modules)\n"
        "try:\n"
        "    script.main(['--samples', '0', '--runs-dir', sys.argv[1]])\n"
        "except SystemExit as e:\n"
        "    print('exit', e.code, 'torch' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.splitlines() == ["(32, 64, 128) cpv_full False", "exit 2 False"]
    assert "samples must be >= 1, got 0" in proc.stderr
    assert not any(tmp_path.iterdir())



# The command the recipe's seed 0 (default.pt in session 13) was trained with
# (docs/results.md, "This project's agent") and the record that the argparse command line
# of before tyro made of it: its config.json.
SHIPPED_COMMAND = ("--data data/paper --variant case_ci --channels 32 64 128 --k 4 --seed 0 "
                   "--samples 10000000 --lr-schedule cosine --precision bf16 --threads 1 "
                   "--heldout-every 1000 --checkpoint-every 500 --snapshot-every 4000 "
                   "--runs-dir runs/agent --name case_ci_w128_s0 --no-progress-bar")
SHIPPED_RECORD = {
    "data": "data/paper", "variant": "case_ci", "k": 4, "seed": 0, "samples": 10000000,
    "batch_size": 256, "lr": 0.001, "lr_schedule": "cosine", "embed_dim": 256,
    "channels": [32, 64, 128], "steps_per_pair": 1, "precision": "bf16",
    "name": "case_ci_w128_s0", "runs_dir": "runs/agent", "checkpoint_every": 500,
    "log_every": 20, "heldout_every": 1000, "heldout_states": 4096, "snapshot_every": 4000,
    "threads": 1, "progress_bar": False}


def test_the_cited_train_command_parses_as_before() -> None:
    script = load_script("train")
    cfg = script.parse_args(SHIPPED_COMMAND.split())
    record = cfg.to_dict()
    assert {k: record[k] for k in SHIPPED_RECORD} == SHIPPED_RECORD
    # The keys that command line did not have: the values the code of then used.
    assert {k: record[k] for k in set(record) - set(SHIPPED_RECORD)} == {
        "hidden": 256, "margin": 1.0, "lambda_h": 1.0, "lambda_p": 1.0, "progress": "latent",
        "strides": [2, 2], "init_from": "", "distill_from": [], "distill_weight": 0.5}
    assert cfg == TrainConfig.from_dict(SHIPPED_RECORD)
    # Every model field is a flag of its own; the boolean has both spellings.
    more = script.parse_args(["--hidden", "64", "--margin", "0.5", "--lambda-h", "2",
                              "--lambda-p", "0", "--embed-dim", "32", "--variant", "cpv_full",
                              "--progress", "reference", "--progress-bar"])
    assert more.model == ModelConfig(variant="cpv_full", embed_dim=32, hidden=64, margin=0.5,
                                     lambda_h=2.0, lambda_p=0.0)
    assert more.progress == "reference" and more.progress_bar
    assert more.name == "cpv_full_k4_s0"


def test_a_run_recorded_in_the_format_of_before_resumes_to_the_same_weights(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run folder as the code before TrainConfig held a ModelConfig wrote it (config.json
    and checkpoint.pt with SHIPPED_RECORD's keys, no policy record) resumes under this code
    to the weights of an uninterrupted run, and is refused with another model field."""
    whole = config(data_dir, tmp_path, "whole", 6, checkpoint_every=2, variant="case_ci",
                   channels=(8, 16, 16))
    train(whole)
    broken = changed(whole, name="broken")
    stop_after(monkeypatch, 3)
    with pytest.raises(Stop):
        train(broken)
    monkeypatch.undo()
    run = tmp_path / "broken"
    payload = load_checkpoint(run / "checkpoint.pt")
    assert payload["step"] == 2
    old = {k: v for k, v in payload["train_config"].items()
           if k in SHIPPED_RECORD or k in ("world_size", "precision_used")}
    assert sorted(old) == sorted([*SHIPPED_RECORD, "world_size", "precision_used"])
    del payload["policy"]
    torch.save({**payload, "train_config": old}, run / "checkpoint.pt")
    (run / "config.json").write_text(json.dumps(old, indent=2))
    before = (run / "checkpoint.pt").read_bytes()
    with pytest.raises(ValueError, match="'hidden'"):
        train(changed(broken, hidden=128))
    assert (run / "checkpoint.pt").read_bytes() == before
    summary = train(broken)
    assert summary["resumed_from"] == 2
    assert_same_tensors(weights(tmp_path / "whole" / "model.pt"), weights(run / "model.pt"))
    assert json.loads((run / "config.json").read_text()) == {
        **whole.to_dict(), "name": "broken", "world_size": 1, "precision_used": "fp32",
        "threads_used": 1}


def test_train_script_runs_and_reports_bad_data(data_dir: Path, tmp_path: Path) -> None:
    common = ("--runs-dir", str(tmp_path), "--samples", "32", "--batch-size", "16",
              "--embed-dim", "8", "--threads", "1", "--no-progress-bar")
    proc = run_script("--data", str(data_dir), "--name", "ok", *common)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert str(tmp_path / "ok" / "model.pt") in proc.stdout
    assert load_model(tmp_path / "ok" / "model.pt").config.embed_dim == 8
    proc = run_script("--data", str(tmp_path / "nowhere"), "--name", "bad", *common)
    assert proc.returncode == 2
    assert "error:" in proc.stderr and str(tmp_path / "nowhere") in proc.stderr
    # The checkpoint of the good run, corrupted: the rerun names it.
    ckpt = tmp_path / "ok" / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    proc = run_script("--data", str(data_dir), "--name", "ok", *common)
    assert proc.returncode == 2 and str(ckpt) in proc.stderr, proc.stderr


def test_a_larger_budget_extends_a_run_to_the_same_weights(data_dir: Path,
                                                          tmp_path: Path) -> None:
    """Training 4 steps, then rerunning with a budget of 8, equals training 8 directly;
    a budget below what a run has done is refused."""
    direct = config(data_dir, tmp_path, "direct", 8)
    train(direct)
    short = config(data_dir, tmp_path, "grown", 4)
    train(short)
    moved = tmp_path / "elsewhere"  # a copy of the 4-step run in another runs dir
    shutil.copytree(tmp_path / "grown", moved / "grown")
    train(replace(short, samples=8 * BATCH))
    assert_same_tensors(weights(tmp_path / "direct" / "model.pt"),
                        weights(tmp_path / "grown" / "model.pt"))
    with pytest.raises(ValueError, match="samples"):
        train(replace(short, samples=2 * BATCH))
    # A run folder moved to another runs dir resumes there, to the same weights.
    train(replace(short, samples=8 * BATCH, runs_dir=str(moved)))
    assert_same_tensors(weights(tmp_path / "direct" / "model.pt"),
                        weights(moved / "grown" / "model.pt"))


def test_train_script_names_the_run_after_its_config(data_dir: Path, tmp_path: Path) -> None:
    """Without --name, the run folder is <variant>_k<k>_s<seed> of the given flags."""
    proc = run_script("--data", str(data_dir), "--variant", "case", "--k", "2", "--seed", "3",
                      "--samples", str(BATCH), "--batch-size", str(BATCH), "--embed-dim", "8",
                      "--threads", "1", "--runs-dir", str(tmp_path), "--no-progress-bar")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "case_k2_s3" / "model.pt").exists()


# --- the fast loop: grouped samples, bf16, held-out accuracy, DDP -----------------------
def test_a_checkpoint_of_before_the_new_fields_resumes_as_the_old_loop(
        data_dir: Path, tmp_path: Path) -> None:
    """A resume point written before channels / strides / steps_per_pair / precision
    existed resumes as the loop of then (CPV sizes and strides, one step per pair, fp32),
    and is refused otherwise."""
    cfg = config(data_dir, tmp_path, "old", 2)
    train(cfg)
    ckpt = tmp_path / "old" / "checkpoint.pt"
    payload = load_checkpoint(ckpt)
    for key in ("channels", "strides", "steps_per_pair", "precision", "heldout_every",
                "heldout_states", "world_size", "precision_used"):
        del payload["train_config"][key]
    del payload["model_config"]["strides"]
    torch.save(payload, ckpt)
    assert train(replace(cfg, samples=4 * BATCH))["resumed_from"] == 2
    for change, field in (({"precision": "bf16"}, "precision"), ({"strides": (2, 1)},
                                                                 "strides")):
        torch.save(payload, ckpt)
        with pytest.raises(ValueError, match=rf"checkpoint.pt.*'{field}'"):
            train(changed(cfg, samples=4 * BATCH, **change))


def test_heldout_accuracy_is_logged_and_matches_the_model(data_dir: Path,
                                                          tmp_path: Path) -> None:
    from case_agent.heldout import HeldOutStates

    cfg = config(data_dir, tmp_path, "held", 6, heldout_every=3, heldout_states=64,
                 log_every=1)
    summary = train(cfg)
    logged = logged_scalars(tmp_path / "held", "heldout/accuracy")
    assert sorted(logged) == [3 * BATCH, 6 * BATCH]
    # The last figure is the final model's accuracy on those states, recomputed here.
    again = HeldOutStates(str(data_dir), 64, cfg.k).evaluate(load_model(tmp_path / "held" /
                                                                        "model.pt"))
    assert summary["heldout"]["accuracy"] == pytest.approx(again["accuracy"])
    assert logged[6 * BATCH] == pytest.approx(again["accuracy"])
    # The states are of the test split only, the same ones each time.
    a, b = HeldOutStates(str(data_dir), 64, 4), HeldOutStates(str(data_dir), 64, 4)
    assert_same_tensors(a.batch, b.batch)
    # Measuring it does not change the run.
    train(replace(cfg, name="quiet", heldout_every=0))
    assert_same_tensors(weights(tmp_path / "held" / "model.pt"),
                        weights(tmp_path / "quiet" / "model.pt"))
    assert logged_scalars(tmp_path / "quiet", "heldout/accuracy") == {}


def test_bf16_loss_agrees_with_fp32(data_dir: Path) -> None:
    from craft_sim.data.dataset import PairData

    data = PairData(data_dir, "train")
    batch = train_mod.to_torch(data.sample(np.random.default_rng(0), 64, 4, 4))
    torch.manual_seed(0)
    model = CaseModel(ModelConfig(variant="case_ci_l", embed_dim=32))
    _, fp32 = model.loss(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, bf16 = model.loss(batch)
    assert total.dtype == torch.float32
    for key in ("loss_a", "loss_h", "loss_p", "loss"):
        assert bf16[key] == pytest.approx(fp32[key], rel=0.03, abs=0.01), key
    assert fp32["loss_a"] != bf16["loss_a"]  # it did compute in bf16


def test_auto_precision_follows_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(train_mod, "bf16_supported", lambda: False)
    assert train_mod.resolve_precision("auto") == "fp32"
    assert train_mod.resolve_precision("bf16") == "bf16"
    monkeypatch.setattr(train_mod, "bf16_supported", lambda: True)
    assert train_mod.resolve_precision("auto") == "bf16"
    assert train_mod.resolve_precision("fp32") == "fp32"


def test_bf16_on_a_cpu_without_it_runs_emulated_and_says_so(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(train_mod, "bf16_supported", lambda: False)
    with pytest.warns(RuntimeWarning, match="without native bfloat16.*'auto' picks fp32"):
        train(config(data_dir, tmp_path, "emulated", 2, precision="bf16"))
    record = json.loads((tmp_path / "emulated" / "config.json").read_text())
    assert record["precision_used"] == "bf16"


def run_torchrun(nproc: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           f"--nproc-per-node={nproc}", str(ROOT / "scripts" / "train.py"),
                           *args], capture_output=True, text=True, timeout=300)


def test_ddp_two_processes_deterministic_and_resumable(data_dir: Path,
                                                       tmp_path: Path) -> None:
    """torchrun with 2 processes: a run extended to a larger budget, in sittings, ends with
    the very weights of one made with it at once (so runs are deterministic too: a second
    identical run would add a launch and nothing a test can see), and the world size is part
    of a run's identity."""
    common = ("--data", str(data_dir), "--runs-dir", str(tmp_path), "--batch-size", "16",
              "--embed-dim", "8", "--threads", "1", "--no-progress-bar",
              "--steps-per-pair", "2", "--precision", "bf16", "--checkpoint-every", "2")
    for name, samples in (("a", 96), ("c", 48)):
        proc = run_torchrun(2, *common, "--name", name, "--samples", str(samples))
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count('"world_size": 2') == 1  # one report, from rank 0
    # Extended, in two sittings: one stopped on time (both ranks at the same checkpoint).
    proc = run_torchrun(2, *common, "--name", "c", "--samples", "96",
                        "--stop-after-minutes", "1e-9")
    assert proc.returncode == 0 and "stopped at step 4 of 6" in proc.stderr, \
        proc.stderr[-3000:]
    assert load_checkpoint(tmp_path / "c" / "checkpoint.pt")["step"] == 4
    proc = run_torchrun(2, *common, "--name", "c", "--samples", "96")
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, c = (weights(tmp_path / n / "model.pt") for n in "ac")
    assert_same_tensors(a, c)
    ckpt = load_checkpoint(tmp_path / "a" / "checkpoint.pt")
    assert ckpt["train_config"]["world_size"] == 2 and len(json.loads(ckpt["data_rng"])) == 2
    # The same config in one process is another run (another data stream per process).
    proc = run_script(*common, "--name", "single", "--samples", "96")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert differs(a, weights(tmp_path / "single" / "model.pt"))
    # ... and may not resume a 2-process run.
    proc = run_script(*common, "--name", "a", "--samples", "128")
    assert proc.returncode == 2 and "nproc-per-node" in proc.stderr, proc.stderr[-2000:]


def test_a_signal_to_torchrun_stops_both_ranks_at_one_checkpointed_step(
        data_dir: Path, tmp_path: Path) -> None:
    """SIGINT to the torchrun process (what `pkill -INT torchrun` or Ctrl-C sends): torchrun
    passes it on, both workers stop at one step, rank 0 saves it, and the run resumes from
    there with 2 processes."""
    common = ["--data", str(data_dir), "--runs-dir", str(tmp_path), "--name", "long",
              "--batch-size", "16", "--embed-dim", "8", "--threads", "1",
              "--no-progress-bar", "--samples", "10000000"]
    proc = start_long_run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
         str(ROOT / "scripts" / "train.py"), *common, "--checkpoint-every", "100000"],
        tmp_path / "long")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    found = re.findall(r"SIGINT: stopped at step (\d+) of 625000 after its checkpoint", err)
    assert len(found) == 1, err[-3000:]  # one report, from rank 0
    ckpt = load_checkpoint(tmp_path / "long" / "checkpoint.pt")
    assert ckpt["step"] == int(found[0]) > 0 and len(json.loads(ckpt["data_rng"])) == 2
    # Resumed there (and stopped on time at its next checkpoint, 2 steps on).
    proc = run_torchrun(2, *common, "--checkpoint-every", "2", "--stop-after-minutes", "1e-9")
    assert proc.returncode == 0, proc.stderr[-3000:]
    step = int(found[0])
    assert f"stopped at step {step + 2 - step % 2} of 625000" in proc.stderr, \
        proc.stderr[-3000:]


def test_ranks_stop_together_when_one_of_them_is_past_its_time(tmp_path: Path) -> None:
    """_any_rank, the stop decision of --stop-after-minutes under torchrun: a flag set on one
    rank alone is set on every rank (else the others would wait in the next all_reduce)."""
    script = tmp_path / "agree.py"
    # Each rank writes its own file: two processes' prints to one stdout interleave.
    script.write_text(
        "import sys\n"
        "import torch.distributed as dist\n"
        "from case_agent.train import _any_rank, _join_world\n"
        "world = _join_world()\n"
        "with open(f'{sys.argv[1]}/rank{world.rank}', 'w') as f:\n"
        "    f.write(f'{_any_rank(world, world.rank == 1)} {_any_rank(world, False)}')\n"
        "dist.destroy_process_group()\n")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc-per-node=2", str(script), str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert [(tmp_path / f"rank{r}").read_text() for r in (0, 1)] == ["True False"] * 2


def test_snapshots_keep_the_weights_and_the_training_time(
        data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = config(data_dir, tmp_path, "snap", 6, snapshot_every=3, checkpoint_every=3)
    use_clock(monkeypatch, 10.0)
    summary = train(cfg)
    snaps = sorted((tmp_path / "snap" / "snapshots").glob("model_*.pt"))
    assert [p.name for p in snaps] == [f"model_{3 * BATCH}.pt", f"model_{6 * BATCH}.pt"]
    first, last = (load_checkpoint(p) for p in snaps)
    assert first["step"] == 3 and last["step"] == 6
    assert 0 < first["train_seconds"] < last["train_seconds"] <= summary["train_seconds"]
    assert_same_tensors(last["model"], weights(tmp_path / "snap" / "model.pt"))
    assert differs(first["model"], last["model"])
    assert load_model(snaps[0]).config == cfg.model  # evaluable as a model
    # A resumed run counts the time of its earlier sittings.
    # ... from its checkpoint's time (the final held-out measurement and save are after it)
    before = load_checkpoint(tmp_path / "snap" / "checkpoint.pt")["train_seconds"]
    assert before == last["train_seconds"] < summary["train_seconds"]
    use_clock(monkeypatch, 1e-6)  # a fast second sitting
    grown = train(replace(cfg, samples=9 * BATCH))
    assert before < grown["train_seconds"] < before + 1
    assert load_checkpoint(tmp_path / "snap" / "checkpoint.pt")["train_seconds"] == \
        pytest.approx(grown["train_seconds"], abs=1e-3)


def test_success_curve_evaluates_every_snapshot_once(data_dir: Path, tmp_path: Path) -> None:
    train(config(data_dir, tmp_path, "curve", 4, snapshot_every=2))
    script = ROOT / "scripts" / "success_curve.py"
    plot = tmp_path / "curve.png"
    args = [sys.executable, str(script), str(tmp_path / "curve"), "--episodes", "7",
            "--plot", str(plot), "--known", "old recipe (docs): 0.5:0.4"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [line for line in proc.stdout.splitlines() if line.startswith("| `")]
    assert [row.split("|")[2].strip() for row in rows] == [f"{2 * BATCH}", f"{4 * BATCH}"]
    evals = sorted((tmp_path / "curve" / "snapshots").glob("eval_*_7.json"))
    assert len(evals) == 2 and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    first = json.loads(evals[0].read_text())
    assert first["episodes"] == 7 and first["samples"] in (2 * BATCH, 4 * BATCH)
    # A rerun reads the kept evaluations instead of evaluating again.
    stamps = [p.stat().st_mtime_ns for p in evals]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and [p.stat().st_mtime_ns for p in evals] == stamps
    # Another seed: other episodes, kept apart (the default seed's are left as they were).
    proc = subprocess.run([*args, "--seed", "5"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    other = sorted((tmp_path / "curve" / "snapshots").glob("eval_*_7_seed5.json"))
    assert len(other) == 2 and [p.stat().st_mtime_ns for p in evals] == stamps
    assert json.loads(other[0].read_text())["config"]["seed"] == 5
    # A kept evaluation of other episodes under the name (a file from before the seed was
    # in it, of another seed) is not taken for these: evaluated again.
    stale = json.loads(other[0].read_text())
    evals[0].write_text(json.dumps({**stale, "success": -1.0}))
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(evals[0].read_text()) == first
    proc = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "no snapshots" in proc.stderr
    proc = subprocess.run([*args, "--known", "no-hours"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "LABEL:HOURS:SUCCESS" in proc.stderr
