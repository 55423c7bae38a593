#!/usr/bin/env python3
"""Generate paired expert demonstrations (U, R) for training and unseen-task testing.

    python scripts/generate_data.py --out data/small                 # quick default
    python scripts/generate_data.py --out data/paper --n-train 150000 --n-test 15000

Chunks are written atomically as they finish; rerunning the same command resumes where an
interrupted run stopped (finished chunks are kept). Uses all cores.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import tyro
from tqdm import tqdm

from craft_sim.data.dataset import (FORMAT_VERSION, GenerationConfig, chunk_name, code_version,
                                    config_dict, generate_chunk, meta_dict, read_chunk, summarize,
                                    write_chunk)
from craft_sim.files import atomic_write_json


def _job(args: tuple[GenerationConfig, str, str, int, int]) -> tuple[str, int, float]:
    config, out, split, index, n_pairs = args
    t0 = time.perf_counter()
    arrays = generate_chunk(config, split, index, n_pairs)
    write_chunk(Path(out) / chunk_name(split, index), arrays)
    return chunk_name(split, index), n_pairs, time.perf_counter() - t0


@dataclass(frozen=True)
class GenerateCommand:
    """Generate paired expert demonstrations (U, R) for training and unseen-task testing."""

    out: Path = Path("data/small")  # the data folder (a rerun of the same command resumes)
    workers: int = os.cpu_count() or 1  # processes making chunks
    # What is generated (GenerationConfig's fields: --n-train, --n-test, --sizes, ...).
    generation: GenerationConfig = field(default_factory=GenerationConfig)

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")


def parse_args(argv: list[str] | None) -> tuple[GenerationConfig, GenerateCommand]:
    """The command line: GenerateCommand's fields, GenerationConfig's without a prefix. A
    bad flag or value: a message naming it, exit status 2."""
    command = tyro.cli(GenerateCommand, args=argv, prog="scripts/generate_data.py",
                       config=(tyro.conf.OmitArgPrefixes,))
    return command.generation, command


def main(argv: list[str] | None = None) -> int:
    config, args = parse_args(argv)
    out: Path = args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a file by that name, a folder not ours
        print(f"error: --out {out}: cannot make the folder: {e.strerror or e}",
              file=sys.stderr)
        return 2
    identity = {"format_version": FORMAT_VERSION, "code_version": code_version(),
                "config": config_dict(config)}
    ident_path = out / "config.json"
    if ident_path.exists():
        try:
            previous = json.loads(ident_path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            print(f"error: {ident_path}: cannot read the configuration this folder's data "
                  f"was made with ({type(e).__name__}: {e}); use another --out (or delete "
                  "that folder)", file=sys.stderr)
            return 2
        if previous != identity:
            print(f"error: {out} holds data made with another configuration or code version:\n"
                  f"  there: {previous}\n  now:   {identity}\n"
                  "Use another --out (or delete that folder).", file=sys.stderr)
            return 2
    else:
        atomic_write_json(ident_path, identity)

    todo = []
    done_pairs = 0
    for split, index, n_pairs in config.chunks():
        path = out / chunk_name(split, index)
        if path.exists():
            try:
                read_chunk(path)
                done_pairs += n_pairs
                continue
            except ValueError as e:
                print(f"warning: {e}; regenerating it", file=sys.stderr)
        todo.append((config, str(out), split, index, n_pairs))
    total = config.n_train + config.n_test
    if done_pairs:
        print(f"resuming: {done_pairs} of {total} pairs already in {out}")

    t0 = time.perf_counter()
    with tqdm(total=total, initial=done_pairs, unit="pair", desc="generating") as bar:
        if args.workers == 1 or len(todo) <= 1:
            for job in todo:
                bar.update(_job(job)[1])
        else:
            with get_context("fork").Pool(min(args.workers, len(todo))) as pool:
                for _, n, _ in pool.imap_unordered(_job, todo):
                    bar.update(n)
    elapsed = time.perf_counter() - t0

    meta = summarize(out, config)
    atomic_write_json(out / "meta.json", meta_dict(meta))
    size_mb = sum(p.stat().st_size for p in out.glob("[!.]*.npz")) / 1e6  # not temporaries
    print(f"wrote {out}: {config.n_train} train + {config.n_test} test pairs, "
          f"{size_mb:.1f} MB, {elapsed:.1f} s for {len(todo)} new chunks")
    for split, per_size in meta.counts.items():
        print(f"  {split}: " + ", ".join(f"size {s}: {n}" for s, n in sorted(
            per_size.items(), key=lambda kv: int(kv[0]))))
    print("  unsolvable maps detected and resampled, per size: "
          + ", ".join(f"{s}: {n}" for s, n in meta.unsolvable_maps.items()))
    if meta.perturbations:
        print(f"  DART noise {config.noise}: {meta.perturbations['perturbed_steps']} steps "
              f"perturbed, {meta.perturbations['refused_perturbations']} perturbations "
              "refused (they left the list unsolvable)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
