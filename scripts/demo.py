#!/usr/bin/env python3
"""Run a few Craft World episodes and save pictures of one of them.

The actor is the expert planner (craft_sim.oneshot.expert) by default, or random actions
(--actor random). Writes, under
--out: ``episode_<k>.gif`` (the human view of episode k, animated) and
``episode_<k>_first_last.png`` (its first and last frames side by side), and prints each
episode's outcome.

    python scripts/demo.py [--episodes 3] [--seed 0] [--out runs/demo] [--gif-episode 0]
                           [--actor expert|random]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from craft_sim import CraftEnv
from craft_sim.oneshot.expert import Unsolvable, solve
from craft_sim.files import atomic_path
from craft_sim.world.human_view import save_gif


@dataclass
class EpisodeResult:
    index: int
    seed: int
    tasks: list[str]
    steps: int
    success: bool
    events: dict[str, int]
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def outcome(self) -> str:
        return "success" if self.success else "step limit"


def run_episode(index: int, seed: int, keep_frames: bool, actor: str = "expert"
                ) -> EpisodeResult:
    """One episode; `seed` seeds the map (and the random actions). The expert plans once
    from the start state; on an unsolvable map it says so and acts randomly."""
    env = CraftEnv(render_mode="rgb_array")
    rng = np.random.default_rng(seed)
    _, info = env.reset(seed=seed)
    plan: list[int] = []
    if actor == "expert":
        try:
            plan = list(solve(env.world, env.tasks).actions)
        except Unsolvable as e:
            print(f"episode {index}: unsolvable map ({e}); acting randomly")
    frames = [env.render()] if keep_frames else []
    terminated = truncated = False
    while not (terminated or truncated):
        action = plan.pop(0) if plan else int(rng.integers(env.action_space.n))
        _, _, terminated, truncated, info = env.step(action)
        if keep_frames:
            frames.append(env.render())
    env.close()
    return EpisodeResult(index, seed, list(info["tasks"]), info["step"], bool(info["success"]),
                         dict(info["events"]), frames)


def save_first_last(path: str, frames: list[np.ndarray]) -> None:
    first, last = frames[0], frames[-1]
    gap = np.full((first.shape[0], 8, 3), 255, dtype=np.uint8)
    side_by_side = np.concatenate([first, gap, last], axis=1)
    bgr = cv2.cvtColor(side_by_side, cv2.COLOR_RGB2BGR)

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), bgr):
            raise OSError(f"cv2.imwrite could not write {tmp}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Run Craft World episodes (the expert acting) and save a GIF and a PNG.")
    parser.add_argument("--actor", choices=("expert", "random"), default="expert",
                        help="who acts (default: the expert planner)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes to run (>= 1)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the first episode; episode k uses seed + k (>= 0)")
    parser.add_argument("--out", default=os.path.join("runs", "demo"),
                        help="output folder (created if missing)")
    parser.add_argument("--gif-episode", type=int, default=0,
                        help="which episode (0-based) to save as GIF and PNG")
    parser.add_argument("--fps", type=float, default=8.0, help="GIF frames per second")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    if not 0 <= args.gif_episode < args.episodes:
        parser.error(f"--gif-episode must be in 0..{args.episodes - 1}, got {args.gif_episode}")
    if not args.fps > 0:
        parser.error(f"--fps must be > 0, got {args.fps}")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"--out {args.out!r} exists and is not a folder")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        os.makedirs(args.out, exist_ok=True)
    except OSError as e:
        print(f"demo.py: cannot create the output folder {args.out!r}: {e}", file=sys.stderr)
        return 1
    start = time.perf_counter()
    results = []
    for k in range(args.episodes):
        r = run_episode(k, args.seed + k, keep_frames=k == args.gif_episode, actor=args.actor)
        results.append(r)
        done = {e: n for e, n in r.events.items() if n}
        print(f"episode {k} (seed {r.seed}): {r.outcome} after {r.steps} steps; "
              f"tasks {r.tasks}; events {done or 'none'}")

    shown = results[args.gif_episode]
    gif = os.path.join(args.out, f"episode_{shown.index}.gif")
    png = os.path.join(args.out, f"episode_{shown.index}_first_last.png")
    save_gif(gif, shown.frames, args.fps)
    save_first_last(png, shown.frames)
    n_success = sum(r.success for r in results)
    print(f"{n_success}/{len(results)} episodes succeeded ({args.actor} actor) "
          f"in {time.perf_counter() - start:.1f} s")
    print(f"GIF of episode {shown.index} ({len(shown.frames)} frames): {gif}")
    print(f"first and last frames of episode {shown.index}: {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
