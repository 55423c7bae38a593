"""Shared helpers for the simulator tests: hand-built layouts and small probes."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from craft_sim import CraftConfig, CraftEnv

GENERATE_DATA = Path(__file__).resolve().parent.parent / "scripts" / "generate_data.py"


def run_generate_data(out: Path, *flags: str, n_train: int = 60, n_test: int = 10,
                      chunk_pairs: int = 30) -> subprocess.CompletedProcess:
    """scripts/generate_data.py on one worker into `out` (tiny by default)."""
    return subprocess.run([sys.executable, str(GENERATE_DATA), "--out", str(out),
                           "--n-train", str(n_train), "--n-test", str(n_test),
                           "--chunk-pairs", str(chunk_pairs), "--workers", "1", *flags],
                          capture_output=True, text=True, timeout=120)


def tiny_data(out: Path, *flags: str, **sizes: int) -> Path:
    """A tiny data set made by scripts/generate_data.py (the test fails if it cannot be)."""
    proc = run_generate_data(out, *flags, **sizes)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


UP, RIGHT, DOWN, LEFT, PICKUP, DROP = range(6)
OBJECTS = ("rock", "hammer", "tree", "axe", "bread", "sticks", "house", "wheat")
PICKUPABLE = ("hammer", "axe", "sticks")
BLOCKING = ("rock", "tree")
EVENTS = ("tree_chopped", "rock_broken", "house_built", "bread_made", "bread_eaten")
# The spec's sprite table (shared/craft_world_spec.md): pixel in the block, RGB; written out
# here, not read from rules.yaml, so that the data is checked too.
SPRITE = {
    "agent": ((0, 0), (255, 0, 0)),
    "rock": ((0, 1), (211, 211, 211)),
    "hammer": ((0, 2), (0, 204, 204)),
    "tree": ((1, 0), (34, 133, 34)),
    "bread": ((1, 1), (255, 215, 0)),
    "wheat": ((1, 2), (100, 215, 10)),
    "sticks": ((2, 0), (160, 82, 45)),
    "axe": ((2, 1), (102, 102, 255)),
    "house": ((2, 2), (255, 52, 153)),
}


def expected_block(*names: str) -> np.ndarray:
    """The 3x3x3 block the spec gives a cell showing these things (sprites added, clipped)."""
    acc = np.zeros((3, 3, 3), dtype=np.int64)
    for name in names:
        (r, c), rgb = SPRITE[name]
        acc[r, c] += rgb
    return np.minimum(acc, 255).astype(np.uint8)


def make_layout(agent: Sequence[int], objects: Sequence[Sequence[Any]] = (),
                holding: str | None = None, hunger: float = 1.0) -> dict[str, Any]:
    """A layout dict; a held object is added at the agent's cell automatically."""
    objs = [list(o) for o in objects]
    if holding is not None:
        objs.append([holding, agent[0], agent[1]])
    return {"agent": list(agent), "objects": objs, "holding": holding, "hunger": hunger}


def env_from_layout(layout: dict[str, Any], tasks: Sequence[str] = ("EatBread",),
                    **config: Any) -> tuple[CraftEnv, np.ndarray, dict[str, Any]]:
    env = CraftEnv(CraftConfig(**config))
    obs, info = env.reset(seed=0, options={"layout": layout, "tasks": list(tasks)})
    return env, obs, info


def block(obs: np.ndarray, r: int, c: int) -> np.ndarray:
    """The 3x3x3 pixel block of cell (r, c) (r = 10 is the status row)."""
    return obs[3 * r:3 * r + 3, 3 * c:3 * c + 3]


def contents(env: CraftEnv, r: int, c: int) -> Counter:
    """Floor objects of a cell (the held object excluded), by name."""
    return Counter(OBJECTS[t] for t in env.world.cells[r * 10 + c])


def type_counts(env: CraftEnv) -> Counter:
    """All objects in the world by name, the held one included."""
    return Counter({OBJECTS[t]: int(n) for t, n in enumerate(env.world.object_counts()) if n})


def random_crowded_layout(rng: np.random.Generator, region: int = 4) -> dict[str, Any]:
    """A layout that packs many objects (duplicates included) into a small corner, with at
    most one blocking object per cell and none under the agent, and a random held tool."""
    agent = [int(rng.integers(region)), int(rng.integers(region))]
    objects: list[list[Any]] = []
    blocked: set[tuple[int, int]] = set()
    for _ in range(int(rng.integers(10, 40))):
        name = OBJECTS[int(rng.integers(len(OBJECTS)))]
        r, c = int(rng.integers(region)), int(rng.integers(region))
        if name in BLOCKING:
            if (r, c) in blocked or [r, c] == agent:
                continue
            blocked.add((r, c))
        objects.append([name, r, c])
    choice = int(rng.integers(len(PICKUPABLE) + 1))
    holding = None if choice == len(PICKUPABLE) else PICKUPABLE[choice]
    hunger = float(rng.choice([0.0, 0.3, 0.5, 1.0]))
    return make_layout(agent, objects, holding, hunger)


def load_script(name: str) -> Any:
    """scripts/<name>.py as a module (the scripts are not a package), registered in
    sys.modules under its own name: its dataclasses look their module up there."""
    path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def script_status(name: str, args: Sequence[str]) -> int:
    """scripts/<name>.py run in this process, as `python scripts/<name>.py ARGS` would exit:
    main()'s status, or that of a SystemExit (tyro's refusals of a command line). A test
    calls this instead of a subprocess, which would import torch again (2-3 s each); the
    thread count a script sets is put back."""
    import torch  # here: the simulator's tests need no torch

    threads = torch.get_num_threads()
    try:
        return load_script(name).main(list(args))
    except SystemExit as e:
        return e.code
    finally:
        torch.set_num_threads(threads)
