"""Paired-demonstration data: generation of chunks, storage, and a training-sample reader.

A pair (U, R) is one task multiset solved by the expert on two independent random maps.
On disk: ``<dir>/meta.json`` plus chunk files ``<split>-<index>.npz``, each holding the
frames of its demos as compact codes (see craft_sim.oneshot.demos), written atomically.
Everything here is plain numpy: the torch side (case_agent) wraps ``PairData``.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..oneshot.demos import Demo, record
from ..files import atomic_path
from ..oneshot.episode import solvable_pair
from ..oneshot.perturbed_demos import perturbed_demo
from ..world.render import render_frames
from ..world.rules import RULES_PATH
from ..oneshot.split import TEST, TRAIN, sample_split_tasks, split_of
from ..world.tasks import MAX_LIST_SIZE, SKILLS
from ..oneshot.waypoint import waypoint_index

FORMAT_VERSION = 1
CHUNK_KEYS = ("codes", "agent", "holding", "hunger", "actions", "demo_start", "demo_length",
              "pair_tasks", "pair_size", "unsolvable")
# Written only by a generation with DART noise (GenerationConfig.noise > 0): per chunk, the
# steps where a random action was executed and the perturbations refused as unsolvable.
NOISE_KEYS = ("perturbed_steps", "refused_perturbations")
NO_ACTION = 255  # the action slot of a demo's last frame


def code_version() -> str:
    """Changes whenever the rules (and so the demos they produce) change."""
    from .. import __version__

    digest = hashlib.sha256(RULES_PATH.read_bytes()).hexdigest()[:12]
    return f"{__version__}+rules.{digest}"


@dataclass(frozen=True)
class GenerationConfig:
    n_train: int = 2000
    n_test: int = 400
    sizes: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
    test_fraction: float = 0.2
    seed: int = 0
    chunk_pairs: int = 1000
    # DART noise (craft_sim.oneshot.perturbed_demos): the probability that the expert of a
    # training pair's own-map demo U executes a random action at a step (its label kept).
    # The reference demos R, the maps and the test split stay as with noise 0.
    noise: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise < 1.0:
            raise ValueError(f"noise must be a probability in [0, 1), got {self.noise}")
        if self.n_train < 0 or self.n_test < 0:
            raise ValueError("n_train and n_test must be >= 0")
        if not self.sizes or any(not 1 <= s <= MAX_LIST_SIZE for s in self.sizes):
            raise ValueError(f"sizes must be a non-empty list of 1..{MAX_LIST_SIZE}, got "
                             f"{self.sizes}")
        if self.chunk_pairs < 1:
            raise ValueError(f"chunk_pairs must be >= 1, got {self.chunk_pairs}")
        if not 0.0 < self.test_fraction < 1.0:  # both splits must hold task lists
            raise ValueError(f"test_fraction must be in (0, 1), got {self.test_fraction}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        object.__setattr__(self, "sizes", tuple(int(s) for s in self.sizes))

    def chunks(self) -> list[tuple[str, int, int]]:
        """(split, index, n_pairs) of every chunk."""
        out = []
        for split, total in ((TRAIN, self.n_train), (TEST, self.n_test)):
            for i, start in enumerate(range(0, total, self.chunk_pairs)):
                out.append((split, i, min(self.chunk_pairs, total - start)))
        return out


def chunk_name(split: str, index: int) -> str:
    return f"{split}-{index:05d}.npz"


def generate_chunk(config: GenerationConfig, split: str, index: int,
                   n_pairs: int) -> dict[str, np.ndarray]:
    """The pairs of one chunk. Seeded by (seed, split, index) only, so a chunk is the same
    whichever worker makes it and whenever."""
    split_id = 0 if split == TRAIN else 1
    rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(split_id, index)))
    demos: list[Demo] = []
    tasks_counts = np.zeros((n_pairs, len(SKILLS)), dtype=np.uint8)
    sizes = np.zeros(n_pairs, dtype=np.uint8)
    unsolvable = np.zeros(17, dtype=np.int64)  # per size
    noisy = config.noise > 0 and split == TRAIN
    # The noise has a stream of its own, so the maps and lists are those of noise 0.
    noise_rng = np.random.default_rng(np.random.SeedSequence(
        config.seed, spawn_key=(split_id, index, 1)))
    perturbed = refused = 0
    for p in range(n_pairs):
        size = int(config.sizes[rng.integers(0, len(config.sizes))])
        tasks = sample_split_tasks(rng, size, split, config.test_fraction)
        for j, solved in enumerate(solvable_pair(rng, tasks)):  # U then R: one episode's maps
            unsolvable[size] += solved.unsolvable
            if noisy and j == 0:
                demo = perturbed_demo(noise_rng, solved.world, tasks, config.noise)
                perturbed += demo.perturbed
                refused += demo.refused
                demos.append(demo.demo)
            else:
                demos.append(record(solved.world, tasks, solved.plan.actions))
        sizes[p] = size
        for name in tasks:
            tasks_counts[p, SKILLS.index(name)] += 1
    arrays = _pack(demos, tasks_counts, sizes, unsolvable)
    if noisy:
        arrays.update(perturbed_steps=np.int64(perturbed),
                      refused_perturbations=np.int64(refused))
    return arrays


def _pack(demos: Sequence[Demo], tasks_counts: np.ndarray, sizes: np.ndarray,
          unsolvable: np.ndarray) -> dict[str, np.ndarray]:
    lengths = np.array([d.length for d in demos], dtype=np.int32)
    starts = np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]).astype(np.int64)
    actions = []
    for d in demos:
        actions.append(np.append(d.actions, NO_ACTION).astype(np.uint8))
    return {
        "codes": np.concatenate([d.codes for d in demos]),
        "agent": np.concatenate([d.agent for d in demos]),
        "holding": np.concatenate([d.holding for d in demos]),
        "hunger": np.concatenate([d.hunger for d in demos]),
        "actions": np.concatenate(actions),
        "demo_start": starts,
        "demo_length": lengths,
        "pair_tasks": tasks_counts,
        "pair_size": sizes,
        "unsolvable": unsolvable,
    }


# --- files -------------------------------------------------------------------------------
def write_chunk(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **arrays)


def read_chunk(path: Path) -> dict[str, np.ndarray]:
    """Load and check one chunk; any problem raises ValueError naming the file."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: chunk file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in CHUNK_KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: chunk is missing arrays {missing}")
            arrays = {k: z[k] for k in CHUNK_KEYS}
            arrays.update({k: z[k] for k in NOISE_KEYS if k in z.files})
    except ValueError as e:
        if str(path) in str(e):
            raise
        raise ValueError(f"{path}: corrupt chunk ({e})") from e
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, KeyError) as e:
        raise ValueError(f"{path}: truncated or corrupt chunk ({type(e).__name__}: {e})") from e
    _check_chunk(path, arrays)
    return arrays


def _check_chunk(path: Path, a: dict[str, np.ndarray]) -> None:
    n_frames = len(a["codes"])
    n_demos = len(a["demo_start"])
    problems = []
    if a["codes"].ndim != 2 or a["codes"].shape[1] != 100:
        problems.append(f"codes has shape {a['codes'].shape}")
    for k in ("agent", "holding", "hunger", "actions"):
        if a[k].shape != (n_frames,):
            problems.append(f"{k} has shape {a[k].shape}, expected ({n_frames},)")
    if len(a["demo_length"]) != n_demos or n_demos != 2 * len(a["pair_size"]):
        problems.append("demo and pair counts disagree")
    elif n_demos and int(a["demo_start"][-1] + a["demo_length"][-1] + 1) != n_frames:
        problems.append("demo offsets do not cover the frames")
    if problems:
        raise ValueError(f"{path}: corrupt chunk: " + "; ".join(problems))


# --- metadata ------------------------------------------------------------------------
@dataclass
class Meta:
    format_version: int
    code_version: str
    config: dict[str, Any]
    counts: dict[str, dict[str, int]] = field(default_factory=dict)  # split -> size -> n
    unsolvable_maps: dict[str, int] = field(default_factory=dict)  # size -> n resampled
    chunks: dict[str, list[str]] = field(default_factory=dict)
    test_multisets: dict[str, list[list[str]]] = field(default_factory=dict)
    # DART noise only: NOISE_KEYS summed over the training chunks.
    perturbations: dict[str, int] = field(default_factory=dict)


def meta_dict(meta: Meta) -> dict[str, Any]:
    """meta.json's content. A clean data set's has no perturbations entry, as before the
    field existed."""
    d = asdict(meta)
    if not d["perturbations"]:
        del d["perturbations"]
    return d


def read_meta(directory: Path) -> Meta:
    path = Path(directory) / "meta.json"
    if not path.exists():
        raise ValueError(f"{path}: metadata file is missing (was generate_data.py run "
                         "to the end?)")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    except (OSError, UnicodeDecodeError) as e:  # a folder by that name, unreadable bytes
        raise ValueError(f"{path}: cannot be read ({e})") from e
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(raw).__name__}")
    if raw.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format version {raw.get('format_version')!r}, this code "
                         f"reads version {FORMAT_VERSION}; regenerate the data")
    try:
        meta = Meta(**raw)
    except TypeError as e:
        raise ValueError(f"{path}: unexpected metadata fields ({e})") from e
    if not isinstance(meta.config, dict) or not isinstance(meta.chunks, dict):
        raise ValueError(f"{path}: its config and chunks must be JSON objects")
    return meta


def summarize(directory: Path, config: GenerationConfig) -> Meta:
    from ..oneshot.split import test_multisets

    directory = Path(directory)
    counts: dict[str, dict[str, int]] = {TRAIN: {}, TEST: {}}
    unsolvable = np.zeros(17, dtype=np.int64)
    chunks: dict[str, list[str]] = {TRAIN: [], TEST: []}
    perturbations = {k: 0 for k in NOISE_KEYS} if config.noise > 0 else {}
    for split, index, _ in config.chunks():
        name = chunk_name(split, index)
        arrays = read_chunk(directory / name)
        chunks[split].append(name)
        for k in perturbations:
            perturbations[k] += int(arrays.get(k, 0))
        for s in arrays["pair_size"].tolist():
            counts[split][str(s)] = counts[split].get(str(s), 0) + 1
        unsolvable += arrays["unsolvable"]
    held = {str(s): sorted(list(m) for m in test_multisets(s, config.test_fraction))
            for s in config.sizes}
    return Meta(FORMAT_VERSION, code_version(), config_dict(config), counts,
                {str(s): int(unsolvable[s]) for s in config.sizes}, chunks, held,
                perturbations)


def config_dict(config: GenerationConfig) -> dict[str, Any]:
    """The configuration as data sets record it (config.json, meta.json). Noise 0 is left
    out, so clean data made before the field existed keeps its identity."""
    d = asdict(config)
    d["sizes"] = list(config.sizes)
    if d["noise"] == 0.0:
        del d["noise"]
    return d


# --- reading samples -------------------------------------------------------------------
class PairData:
    """All pairs of one split in memory, as coded frames; renders samples on the fly."""

    def __init__(self, directory: str | Path, split: str = TRAIN) -> None:
        self.directory = Path(directory)
        self.meta = read_meta(self.directory)
        if split not in self.meta.chunks:
            raise ValueError(f"{self.directory}: no split {split!r} in the metadata")
        self.split = split
        fraction = float(self.meta.config["test_fraction"])
        parts = [read_chunk(self.directory / name) for name in self.meta.chunks[split]]
        if not parts:
            raise ValueError(f"{self.directory}: split {split!r} has no chunks")
        offset = 0
        starts = []
        for part in parts:
            starts.append(part["demo_start"] + offset)
            offset += len(part["codes"])
        self.codes = np.concatenate([p["codes"] for p in parts])
        self.agent = np.concatenate([p["agent"] for p in parts])
        self.holding = np.concatenate([p["holding"] for p in parts])
        self.hunger = np.concatenate([p["hunger"] for p in parts])
        self.actions = np.concatenate([p["actions"] for p in parts])
        self.demo_start = np.concatenate(starts)
        self.demo_length = np.concatenate([p["demo_length"] for p in parts]).astype(np.int64)
        self.pair_tasks = np.concatenate([p["pair_tasks"] for p in parts])
        self.pair_size = np.concatenate([p["pair_size"] for p in parts])
        # No test multiset may be read as training data (and the reverse).
        for i in range(len(self.pair_size)):
            tasks = self.tasks(i)
            if split_of(tasks, fraction) != split:
                raise ValueError(f"{self.directory}: pair {i} of split {split!r} has the "
                                 f"{split_of(tasks, fraction)} multiset {list(tasks)}")

    def __len__(self) -> int:
        return len(self.pair_size)

    def tasks(self, pair: int) -> tuple[str, ...]:
        """The pair's multiset in its canonical form (a sorted tuple, as in
        craft_sim.oneshot.split)."""
        counts = self.pair_tasks[pair]
        return tuple(sorted(name for name, c in zip(SKILLS, counts.tolist())
                            for _ in range(c)))

    def frames(self, demo: int) -> np.ndarray:
        """All observations of one demo (2 * pair = U, 2 * pair + 1 = R)."""
        s, n = int(self.demo_start[demo]), int(self.demo_length[demo])
        sl = slice(s, s + n + 1)
        return render_frames(self.codes[sl], self.agent[sl], self.holding[sl], self.hunger[sl])

    def demo_actions(self, demo: int) -> np.ndarray:
        s, n = int(self.demo_start[demo]), int(self.demo_length[demo])
        return self.actions[s:s + n]

    def render(self, frame_index: np.ndarray) -> np.ndarray:
        f = np.asarray(frame_index)
        flat = f.reshape(-1)
        obs = render_frames(self.codes[flat], self.agent[flat], self.holding[flat],
                            self.hunger[flat])
        return obs.reshape(*f.shape, *obs.shape[1:])

    def sample_indices(self, rng: np.random.Generator, batch: int, k: int,
                       steps_per_pair: int = 1) -> dict[str, np.ndarray]:
        """Random (pair, t) and the waypoint indices: pairs uniform, t uniform in 0..N-1.

        With steps_per_pair m > 1, batch / m pairs are drawn and m steps t (independent,
        with replacement) of each: every sample has the same distribution as with m = 1,
        but the m samples of a pair share its U_0, U_N, R_0, R_T (``group``: the pair's
        slot among the batch's ``pairs``). m = 1 draws exactly the stream it always has."""
        if steps_per_pair < 1 or batch % steps_per_pair:
            raise ValueError(f"steps_per_pair must be >= 1 and divide the batch size "
                             f"{batch}, got {steps_per_pair}")
        pairs = rng.integers(0, len(self), size=batch // steps_per_pair)
        group = np.repeat(np.arange(len(pairs)), steps_per_pair)
        pair = pairs[group]
        n = self.demo_length[2 * pair]
        T = self.demo_length[2 * pair + 1]
        t = np.floor(rng.random(batch) * n).astype(np.int64)
        out = {"pair": pair, "t": t, "N": n, "T": T, "I": waypoint_index(t, n, T, k)}
        if steps_per_pair > 1:
            out.update(pairs=pairs, group=group)
        return out

    def batch(self, idx: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The training sample of each (pair, t): observations U_0, U_t, U_N, R_0, R_I,
        R_T (B, 33, 30, 3) uint8, the expert action a_t and t, N, T, I. When ``idx`` groups
        the samples by pair (sample_indices with steps_per_pair > 1), U_0, U_N, R_0, R_T
        are given once per pair (P, 33, 30, 3) and ``group`` (B,) maps samples to them."""
        pair, t, n, T, i = idx["pair"], idx["t"], idx["N"], idx["T"], idx["I"]
        u0 = self.demo_start[2 * pair]
        r0 = self.demo_start[2 * pair + 1]
        out: dict[str, np.ndarray] = {}
        if "group" in idx:
            pairs = idx["pairs"]
            pu0, pr0 = self.demo_start[2 * pairs], self.demo_start[2 * pairs + 1]
            per_pair = np.stack([pu0, pu0 + self.demo_length[2 * pairs], pr0,
                                 pr0 + self.demo_length[2 * pairs + 1]])
            per_step = np.stack([u0 + t, r0 + i])
            obs = self.render(np.concatenate([per_pair.reshape(-1), per_step.reshape(-1)]))
            p, b = len(pairs), len(pair)
            for j, name in enumerate(("U0", "UN", "R0", "RT")):
                out[name] = obs[j * p:(j + 1) * p]
            for j, name in enumerate(("Ut", "RI")):
                out[name] = obs[4 * p + j * b:4 * p + (j + 1) * b]
            out["group"] = idx["group"]
        else:
            frames = np.stack([u0, u0 + t, u0 + n, r0, r0 + i, r0 + T])  # (6, B)
            obs = self.render(frames)  # (6, B, ...): each frame kind is contiguous
            out.update({name: obs[j] for j, name in enumerate(("U0", "Ut", "UN", "R0", "RI",
                                                                 "RT"))})
        out.update(action=self.actions[u0 + t].astype(np.int64), t=t, N=n, T=T, I=i)
        return out

    def sample(self, rng: np.random.Generator, batch: int, k: int,
               steps_per_pair: int = 1) -> dict[str, np.ndarray]:
        return self.batch(self.sample_indices(rng, batch, k, steps_per_pair))
