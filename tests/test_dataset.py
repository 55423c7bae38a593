"""The data engine: recorded demos, the unseen-task split, generate_data.py (resume,
config checks), the PairData reader and its waypoints, and bad input files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_helpers import load_script

from craft_sim import CraftConfig, CraftEnv
from craft_sim.data.dataset import (CHUNK_KEYS, FORMAT_VERSION, NO_ACTION, PairData, read_chunk,
                                    read_meta)
from craft_sim.oneshot.demos import record
from craft_sim.world.render import render_frames
from craft_sim.oneshot.episode import expert_demo, solvable_map
from craft_sim.oneshot.split import (TEST, TRAIN, multisets, sample_split_tasks, split_of,
                                     stable_hash)
from craft_sim.oneshot.split import test_multisets as held_out  # not collected as a test
from craft_sim.world.tasks import sample_tasks
from craft_sim.oneshot.waypoint import progress_index, waypoint_index

ROOT = Path(__file__).resolve().parents[1]
GENERATE = ROOT / "scripts" / "generate_data.py"
OBJECTS = ("rock", "hammer", "tree", "axe", "bread", "sticks", "house", "wheat")
OBS_KEYS = ("U0", "Ut", "UN", "R0", "RI", "RT")
NO_LIMIT = 100_000


def generate(out: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(GENERATE), "--out", str(out), *args],
                          capture_output=True, text=True, timeout=120)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def assert_same_data(a: Path, b: Path) -> None:
    """Same chunk files with identical arrays (values, dtypes, shapes) and the same meta."""
    names = sorted(p.name for p in a.glob("[!.]*.npz"))
    assert names == sorted(p.name for p in b.glob("[!.]*.npz")) and names
    for name in names:
        x, y = load_arrays(a / name), load_arrays(b / name)
        assert sorted(x) == sorted(y) == sorted(CHUNK_KEYS)
        for k in x:
            assert x[k].dtype == y[k].dtype and x[k].shape == y[k].shape, (name, k)
            assert x[k].tobytes() == y[k].tobytes(), (name, k)
    assert read_meta(a) == read_meta(b)


def frame_layout(codes: np.ndarray, agent: int, holding: int, hunger: int) -> dict[str, Any]:
    """A coded frame as a layout (the held object listed at the agent's cell)."""
    objects = [[OBJECTS[int(c) - 1], cell // 10, cell % 10]
               for cell, c in enumerate(codes.tolist()) if c]
    held = OBJECTS[holding - 1] if holding else None
    if held is not None:
        objects.append([held, agent // 10, agent % 10])
    return {"agent": [agent // 10, agent % 10], "objects": objects, "holding": held,
            "hunger": hunger / 255.0}


def replay_env(layout: dict[str, Any], tasks: tuple[str, ...],
               actions: np.ndarray) -> list[np.ndarray]:
    """Observations of `actions` from `layout`; success must come at the last action."""
    env = CraftEnv(CraftConfig(max_steps=NO_LIMIT))
    obs, _ = env.reset(seed=0, options={"layout": layout, "tasks": list(tasks)})
    out = [obs]
    for i, a in enumerate(actions.tolist()):
        obs, _, terminated, truncated, info = env.step(a)
        out.append(obs)
        assert not truncated
        assert terminated == info["success"] == (i == len(actions) - 1), (
            f"success {info['success']} at step {i + 1} of {len(actions)}")
    return out


# --- demos ---------------------------------------------------------------------------------
def test_recorded_frames_equal_env_observations() -> None:
    rng = np.random.default_rng(0)
    seen_hunger = seen_holding = 0
    for i in range(40):
        tasks = sample_tasks(rng, int(rng.integers(1, 9)))
        solved = solvable_map(rng, tasks)
        world, plan = solved.world, solved.plan
        demo = record(world, tasks, plan.actions)
        assert demo.length == len(plan.actions) and demo.tasks == tuple(sorted(tasks))
        frames = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
        assert frames.shape == (demo.length + 1, 33, 30, 3) and frames.dtype == np.uint8
        observed = replay_env(world.to_layout(), demo.tasks, demo.actions)
        for t, (f, o) in enumerate(zip(frames, observed)):
            assert np.array_equal(f, o), f"map {i}: frame {t} differs from the env's"
        seen_hunger += int(demo.hunger[-1] == 0)
        seen_holding += int(demo.holding.any())
    assert seen_hunger and seen_holding  # both status blocks were exercised


def test_expert_demo_starts_from_a_reset_map() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        tasks = sample_tasks(rng, 4)
        demo, _ = expert_demo(rng, tasks)
        assert demo.hunger[0] == 255 and demo.holding[0] == 0
        assert 15 <= int((demo.codes[0] > 0).sum()) <= 24 + len(tasks)
        layout = frame_layout(demo.codes[0], int(demo.agent[0]), 0, 255)
        frames = render_frames(demo.codes, demo.agent, demo.holding, demo.hunger)
        observed = replay_env(layout, demo.tasks, demo.actions)
        assert np.array_equal(frames, np.stack(observed))


# --- split -----------------------------------------------------------------------------
SPLIT_SCRIPT = ("import json; from craft_sim.oneshot.split import test_multisets; "
                "print(json.dumps({s: sorted(test_multisets(s)) for s in range(1, 9)}))")


def test_split_is_deterministic_across_calls_and_processes() -> None:
    first = {s: sorted(held_out(s)) for s in range(1, 9)}
    held_out.cache_clear()
    assert first == {s: sorted(held_out(s)) for s in range(1, 9)}
    assert stable_hash(["EatBread", "ChopTree"]) == stable_hash(["ChopTree", "EatBread"])
    for hash_seed in ("0", "12345"):
        env = {**os.environ, "PYTHONHASHSEED": hash_seed}
        out = subprocess.run([sys.executable, "-c", SPLIT_SCRIPT], capture_output=True,
                             text=True, env=env, timeout=60, check=True).stdout
        theirs = {int(s): sorted(tuple(m) for m in ms) for s, ms in json.loads(out).items()}
        assert theirs == first


@pytest.mark.parametrize("fraction", [0.2, 0.1, 0.5])
def test_split_is_a_partition(fraction: float) -> None:
    for size in range(1, 9):
        every = multisets(size)
        assert len(set(every)) == len(every)
        held = held_out(size, fraction)
        assert held <= set(every)
        assert len(held) == max(1, round(fraction * len(every)))
        train = [m for m in every if split_of(m, fraction) == TRAIN]
        test = [m for m in every if split_of(m, fraction) == TEST]
        assert set(test) == held and not set(train) & set(test)
        assert len(train) + len(test) == len(every)
        # Any order of the same skills is the same multiset.
        for m in every[:20]:
            assert split_of(tuple(reversed(m)), fraction) == split_of(m, fraction)


def test_sampled_tasks_stay_in_their_split() -> None:
    rng = np.random.default_rng(2)
    for size in (2, 5, 8):
        held = held_out(size)
        for _ in range(100):
            assert sample_split_tasks(rng, size, TEST) in held
            assert sample_split_tasks(rng, size, TRAIN) not in held
    with pytest.raises(ValueError, match="split"):
        sample_split_tasks(rng, 2, "val")
    # A split side with nothing in it is refused instead of redrawn forever: at 0.95 all 5
    # one-skill lists are held out (round(4.75) = 5), at 0 none is.
    with pytest.raises(ValueError, match="no training multisets of size 1"):
        sample_split_tasks(rng, 1, TRAIN, 0.95)
    with pytest.raises(ValueError, match="no test multisets of size 1"):
        sample_split_tasks(rng, 1, TEST, 0.0)


# --- waypoints ---------------------------------------------------------------------------
def exact_waypoint(t: int, n: int, T: int, k: int) -> int:
    p = min(int(Fraction(t * T, n) + Fraction(1, 2)), T)  # floor(x + 1/2): halves up
    return min(p + k, T)


def test_waypoint_rule_exhaustive_small() -> None:
    t, n, T = np.meshgrid(np.arange(0, 41), np.arange(1, 41), np.arange(1, 41), indexing="ij")
    mask = t <= n
    t, n, T = t[mask], n[mask], T[mask]
    for k in (0, 1, 4):
        got = waypoint_index(t, n, T, k)
        want = np.array([exact_waypoint(a, b, c, k) for a, b, c in
                         zip(t.tolist(), n.tolist(), T.tolist())])
        assert np.array_equal(got, want), k
        # The scalar form agrees with the array form.
        for i in range(0, len(t), 997):
            assert waypoint_index(int(t[i]), int(n[i]), int(T[i]), k) == want[i]


def test_waypoint_rounding_and_ends() -> None:
    assert progress_index(1, 2, 1) == 1  # 0.5 rounds up (banker's rounding gives 0)
    assert progress_index(1, 4, 10) == 3  # 2.5 -> 3 (not 2)
    assert progress_index(1, 4, 6) == 2  # 1.5 -> 2
    assert progress_index(1, 3, 10) == 3  # 3.33 -> 3
    assert progress_index(2, 3, 10) == 7  # 6.67 -> 7
    for n, T in ((7, 30), (30, 7), (1, 1), (50, 50)):
        for k in (0, 4):
            assert waypoint_index(0, n, T, k) == min(k, T)
            assert waypoint_index(n, n, T, k) == T
            assert T - waypoint_index(n - 1, n, T, k) <= max(0, T / n + 0.5 - k)
    assert waypoint_index(99, 10, 20, 0) == 20  # t beyond N is clamped
    with pytest.raises(ValueError, match="N must be"):
        waypoint_index(0, 0, 5, 1)
    with pytest.raises(ValueError, match="k must be"):
        waypoint_index(0, 5, 5, -1)


# --- a tiny generated dataset -----------------------------------------------------------
TINY = ("--n-train", "40", "--n-test", "10", "--chunk-pairs", "10", "--workers", "2")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny")
    proc = generate(out, *TINY)
    assert "wrote" in proc.stdout
    return out


def test_tiny_dataset_counts_and_split(tiny: Path) -> None:
    meta = read_meta(tiny)
    assert meta.format_version == FORMAT_VERSION
    assert len(meta.chunks[TRAIN]) == 4 and len(meta.chunks[TEST]) == 1
    train, test = PairData(tiny, TRAIN), PairData(tiny, TEST)
    assert len(train) == 40 and len(test) == 10
    for data, split in ((train, TRAIN), (test, TEST)):
        assert sum(meta.counts[split].values()) == len(data)
        sizes = {str(s): int((data.pair_size == s).sum()) for s in set(data.pair_size.tolist())}
        assert sizes == meta.counts[split]
        assert set(data.pair_size.tolist()) <= set(range(2, 9))
    for size in range(2, 9):
        held = {tuple(m) for m in meta.test_multisets[str(size)]}
        assert held == set(held_out(size, 0.2))
    for i in range(len(train)):
        tasks = train.tasks(i)
        assert len(tasks) == train.pair_size[i] and tasks not in held_out(len(tasks))
    for i in range(len(test)):
        assert test.tasks(i) in held_out(len(test.tasks(i)))


def test_tiny_dataset_demos_solve_their_multiset(tiny: Path) -> None:
    for split in (TRAIN, TEST):
        data = PairData(tiny, split)
        for pair in range(len(data)):
            tasks = data.tasks(pair)
            for demo in (2 * pair, 2 * pair + 1):
                s = int(data.demo_start[demo])
                assert data.hunger[s] == 255 and data.holding[s] == 0
                layout = frame_layout(data.codes[s], int(data.agent[s]), 0, 255)
                actions = data.demo_actions(demo)
                assert len(actions) == data.demo_length[demo] > 0
                assert actions.max() < 6 and data.actions[s + len(actions)] == NO_ACTION
                observed = replay_env(layout, tasks, actions)
                if pair < 5:
                    assert np.array_equal(data.frames(demo), np.stack(observed))
            # U and R are independent maps.
            u, r = int(data.demo_start[2 * pair]), int(data.demo_start[2 * pair + 1])
            assert not np.array_equal(data.codes[u], data.codes[r])


def test_sample_shapes_and_contents(tiny: Path) -> None:
    data = PairData(tiny, TRAIN)
    k = 4
    batch = data.sample(np.random.default_rng(3), 64, k)
    for key in OBS_KEYS:
        assert batch[key].shape == (64, 33, 30, 3) and batch[key].dtype == np.uint8
    for key in ("action", "t", "N", "T", "I"):
        assert batch[key].shape == (64,) and np.issubdtype(batch[key].dtype, np.integer)
    assert batch["action"].dtype == np.int64
    assert ((0 <= batch["t"]) & (batch["t"] < batch["N"])).all()
    assert np.array_equal(batch["I"], waypoint_index(batch["t"], batch["N"], batch["T"], k))
    rng = np.random.default_rng(4)
    idx = data.sample_indices(rng, 64, k)
    got = data.batch(idx)
    for j in range(64):
        pair, t, n, T, i = (int(idx[x][j]) for x in ("pair", "t", "N", "T", "I"))
        assert n == data.demo_length[2 * pair] and T == data.demo_length[2 * pair + 1]
        assert got["action"][j] == data.demo_actions(2 * pair)[t]
        u, r = data.frames(2 * pair), data.frames(2 * pair + 1)
        want = {"U0": u[0], "Ut": u[t], "UN": u[n], "R0": r[0], "RI": r[i], "RT": r[T]}
        for key, frame in want.items():
            assert np.array_equal(got[key][j], frame), (key, j)


def test_grouped_samples_share_their_pairs_frames(tiny: Path) -> None:
    """steps_per_pair m: batch / m pairs, m steps each; the per-pair frames once per pair,
    each sample's frames the same as when sampled one by one; m = 1 is the old stream."""
    data = PairData(tiny, TRAIN)
    k, m = 4, 4
    idx = data.sample_indices(np.random.default_rng(6), 64, k, steps_per_pair=m)
    assert len(idx["pairs"]) == 16 and np.array_equal(idx["group"], np.repeat(np.arange(16), m))
    assert np.array_equal(idx["pair"], idx["pairs"][idx["group"]])
    assert ((0 <= idx["t"]) & (idx["t"] < idx["N"])).all()
    got = data.batch(idx)
    for key in ("U0", "UN", "R0", "RT"):
        assert got[key].shape == (16, 33, 30, 3)
    for key in ("Ut", "RI", "action"):
        assert len(got[key]) == 64
    plain = data.batch({key: idx[key] for key in ("pair", "t", "N", "T", "I")})
    for key in OBS_KEYS:
        frames = got[key] if key in ("Ut", "RI") else got[key][got["group"]]
        assert np.array_equal(frames, plain[key]), key
    assert np.array_equal(got["action"], plain["action"])
    one = data.sample_indices(np.random.default_rng(7), 64, k, steps_per_pair=1)
    rng = np.random.default_rng(7)
    pair = rng.integers(0, len(data), size=64)
    assert "group" not in one and np.array_equal(one["pair"], pair)
    assert np.array_equal(one["t"], np.floor(rng.random(64) * data.demo_length[2 * pair]))
    # Every step of a pair is drawn: the marginal of t is uniform over 0..N-1 as before.
    big = data.sample_indices(np.random.default_rng(8), 4000 * m, k, steps_per_pair=m)
    frac = big["t"] / big["N"]
    assert abs(float(frac.mean()) - 0.5) < 0.03
    with pytest.raises(ValueError, match="steps_per_pair"):
        data.sample_indices(np.random.default_rng(0), 64, k, steps_per_pair=3)


def test_reader_waypoints_at_start_middle_end(tiny: Path) -> None:
    data = PairData(tiny, TRAIN)
    k = 4
    pair = np.arange(len(data))
    n = data.demo_length[2 * pair]
    T = data.demo_length[2 * pair + 1]
    for t in (np.zeros_like(n), n // 2, n - 1):
        idx = {"pair": pair, "t": t, "N": n, "T": T, "I": waypoint_index(t, n, T, k)}
        got = data.batch(idx)
        want_i = [exact_waypoint(a, b, c, k) for a, b, c in zip(t.tolist(), n.tolist(),
                                                                T.tolist())]
        assert got["I"].tolist() == want_i
        for j in range(0, len(data), 7):
            assert np.array_equal(got["RI"][j], data.frames(2 * j + 1)[want_i[j]])
    assert np.array_equal(waypoint_index(np.zeros_like(n), n, T, k), np.minimum(k, T))
    end = waypoint_index(n - 1, n, T, k)
    assert (T - end <= np.maximum(0, T / n + 0.5 - k)).all()
    assert np.array_equal(waypoint_index(n, n, T, k), T)
    # Sampled indices follow the same rule, t = 0 included.
    idx = data.sample_indices(np.random.default_rng(5), 2000, k)
    zero = idx["t"] == 0
    assert zero.any() and np.array_equal(idx["I"][zero], np.minimum(k, idx["T"][zero]))


# --- generate_data.py: resume and config checks -------------------------------------------
RESUME = ("--n-train", "600", "--n-test", "40", "--chunk-pairs", "20", "--workers", "2",
          "--seed", "7")


def test_resume_after_kill_equals_a_clean_run(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, str(GENERATE), "--out", str(out), *RESUME],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not list(out.glob("train-*.npz")) and proc.poll() is None:
            assert time.monotonic() < deadline, "no chunk file appeared"
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)  # the pool's workers too
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it was killed"
    finished = list(out.glob("[!.]*.npz"))  # chunk files, not a killed write's temporary
    assert 1 <= len(finished) < 32 and not (out / "meta.json").exists()

    again = generate(out, *RESUME)
    assert f"resuming: {20 * len(finished)} of 640 pairs" in again.stdout
    clean = tmp_path / "clean"
    generate(clean, *RESUME)
    assert_same_data(out, clean)
    assert len(PairData(out, TRAIN)) == 600 and len(PairData(out, TEST)) == 40


def test_rerun_regenerates_a_damaged_chunk(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy"
    shutil.copytree(tiny, out)
    victim = out / "train-00002.npz"
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    proc = generate(out, *TINY)
    assert "train-00002.npz" in proc.stderr and "regenerating" in proc.stderr
    assert "resuming: 40 of 50 pairs" in proc.stdout
    assert_same_data(out, tiny)


def test_rerun_with_another_config_is_refused(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "copy"
    shutil.copytree(tiny, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for change in (("--seed", "1"), ("--chunk-pairs", "5"), ("--sizes", "2", "3")):
        args = list(TINY) + list(change)
        proc = generate(out, *args, check=False)
        assert proc.returncode != 0
        assert "another configuration" in proc.stderr and str(out) in proc.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_an_out_that_is_a_file_or_holds_a_bad_config_is_refused_by_name(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    proc = generate(tmp_path / "file", *TINY, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"--out {tmp_path / 'file'}: cannot make the folder" in proc.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text("{not json")
    proc = generate(tmp_path / "bad", *TINY, check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"{tmp_path / 'bad' / 'config.json'}: cannot read the configuration" in proc.stderr
    assert [p.name for p in (tmp_path / "bad").iterdir()] == ["config.json"]  # left as it was


# --- bad input files -------------------------------------------------------------------
@pytest.fixture()
def damaged(tiny: Path, tmp_path: Path) -> Path:
    out = tmp_path / "damaged"
    shutil.copytree(tiny, out)
    return out


def expect_error(fn: Any, *words: str) -> None:
    with pytest.raises(ValueError) as info:
        fn()
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_truncated_chunk(damaged: Path) -> None:
    path = damaged / "train-00001.npz"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    expect_error(lambda: read_chunk(path), str(path), "truncated or corrupt")
    expect_error(lambda: PairData(damaged, TRAIN), str(path), "truncated or corrupt")
    PairData(damaged, TEST)  # the other split is unaffected


@pytest.mark.parametrize("where", ["whole", "middle"])
def test_corrupt_chunk(damaged: Path, where: str) -> None:
    path = damaged / "train-00003.npz"
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(6)
    if where == "whole":
        data = bytearray(rng.bytes(len(data)))
    else:  # inside the compressed arrays, keeping the zip's directory intact
        data[100:1100] = rng.bytes(1000)
    path.write_bytes(bytes(data))
    expect_error(lambda: read_chunk(path), str(path), "corrupt")
    expect_error(lambda: PairData(damaged, TRAIN), str(path), "corrupt")


def test_chunk_with_missing_or_inconsistent_arrays(damaged: Path) -> None:
    path = damaged / "train-00000.npz"
    arrays = load_arrays(path)
    np.savez(path, **{k: v for k, v in arrays.items() if k != "hunger"})
    expect_error(lambda: read_chunk(path), str(path), "missing arrays", "hunger")
    np.savez(path, **{**arrays, "agent": arrays["agent"][:-1]})
    expect_error(lambda: read_chunk(path), str(path), "corrupt chunk", "agent")
    path.unlink()
    expect_error(lambda: PairData(damaged, TRAIN), str(path), "missing")


def test_missing_meta(damaged: Path) -> None:
    (damaged / "meta.json").unlink()
    meta = str(damaged / "meta.json")
    expect_error(lambda: read_meta(damaged), meta, "missing")
    expect_error(lambda: PairData(damaged, TRAIN), meta, "missing")


def test_meta_format_version_mismatch(damaged: Path) -> None:
    path = damaged / "meta.json"
    raw = json.loads(path.read_text())
    raw["format_version"] = FORMAT_VERSION + 1
    path.write_text(json.dumps(raw))
    expect_error(lambda: read_meta(damaged), str(path), "format version")
    expect_error(lambda: PairData(damaged, TEST), str(path), "format version")
    path.write_text("{not json")
    expect_error(lambda: read_meta(damaged), str(path), "JSON")
    path.write_text("[1]")  # JSON, not an object
    expect_error(lambda: read_meta(damaged), str(path), "expected a JSON object, got list")
    path.write_text(json.dumps({**raw, "format_version": FORMAT_VERSION, "config": [1]}))
    expect_error(lambda: PairData(damaged, TEST), str(path), "must be JSON objects")
    path.unlink()
    path.mkdir()  # a folder by that name
    expect_error(lambda: read_meta(damaged), str(path), "cannot be read")


def test_unknown_split(tiny: Path) -> None:
    expect_error(lambda: PairData(tiny, "validation"), str(tiny), "validation")



@pytest.mark.parametrize("flags,message", [
    (("--test-fraction", "2"), "test_fraction must be in (0, 1), got 2.0"),
    (("--test-fraction", "0"), "test_fraction must be in (0, 1), got 0.0"),
    (("--seed", "-1"), "seed must be >= 0, got -1"),
])
def test_generate_data_refuses_a_bad_config_before_writing(
        flags: tuple[str, ...], message: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    # Refused while parsing: the folder is not made, so the corrected command runs in it.
    out = tmp_path / "data"
    with pytest.raises(SystemExit) as exit_info:
        load_script("generate_data").main(["--out", str(out), *flags])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
