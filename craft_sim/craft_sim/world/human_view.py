"""A larger picture for people (``render_mode="rgb_array"``), drawn with OpenCV.

Not the network's observation (that is render.py); this one only has to be readable.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ..files import atomic_path
from .rules import NOTHING, RULES
from .world import COLS, ROWS, World

CELL = 36  # pixels per cell
PANEL = 3 * CELL  # status panel under the grid
BG = (236, 230, 205)
GRID_LINE = (200, 192, 160)


def _rgb(name: str) -> tuple[int, int, int]:
    return tuple(int(v) for v in RULES.sprite_rgb[name])


def _draw_object(img: np.ndarray, name: str, x: int, y: int, size: int) -> None:
    """Draw one object type in the square with top-left (x, y)."""
    s = size
    cx, cy = x + s // 2, y + s // 2
    if name == "tree":
        cv2.rectangle(img, (cx - s // 12, cy), (cx + s // 12, y + s - 3), (120, 70, 30), -1)
        pts = np.array([[cx, y + 3], [x + 4, cy + s // 6], [x + s - 4, cy + s // 6]], np.int32)
        cv2.fillPoly(img, [pts], _rgb("tree"))
    elif name == "rock":
        cv2.ellipse(img, (cx, cy + s // 8), (s // 2 - 4, s // 3 - 2), 0, 0, 360,
                    (150, 150, 150), -1)
        cv2.ellipse(img, (cx - s // 8, cy), (s // 6, s // 8), 0, 0, 360, _rgb("rock"), -1)
    elif name == "hammer":
        cv2.line(img, (x + 5, y + s - 5), (cx + 2, cy - 2), (120, 70, 30), max(2, s // 10))
        pts = np.array([[cx - 4, y + 4], [x + s - 4, cy - 6], [x + s - 8, cy + 2],
                        [cx - 8, y + 12]], np.int32)
        cv2.fillPoly(img, [pts], _rgb("hammer"))
    elif name == "axe":
        cv2.line(img, (x + 5, y + s - 5), (x + s - 8, y + 8), (120, 70, 30), max(2, s // 10))
        cv2.ellipse(img, (x + s - 10, y + 10), (s // 4, s // 6), 45, 90, 270, _rgb("axe"), -1)
    elif name == "bread":
        cv2.ellipse(img, (cx, cy), (s // 2 - 5, s // 4), 0, 0, 360, _rgb("bread"), -1)
        cv2.ellipse(img, (cx, cy), (s // 2 - 5, s // 4), 0, 0, 360, (160, 110, 20), 1)
    elif name == "wheat":
        for dx in (-s // 5, 0, s // 5):
            cv2.line(img, (cx + dx, y + s - 4), (cx + dx, y + 8), (150, 120, 20), 1)
            cv2.ellipse(img, (cx + dx, y + 10), (2, s // 6), 0, 0, 360, _rgb("wheat"), -1)
    elif name == "sticks":
        cv2.line(img, (x + 5, y + s - 8), (x + s - 5, y + 8), _rgb("sticks"), max(2, s // 8))
        cv2.line(img, (x + 5, y + 10), (x + s - 5, y + s - 6), _rgb("sticks"), max(2, s // 8))
    elif name == "house":
        pts = np.array([[cx, y + 3], [x + 3, cy], [x + s - 3, cy]], np.int32)
        cv2.fillPoly(img, [pts], (170, 40, 40))
        cv2.rectangle(img, (x + 7, cy), (x + s - 7, y + s - 3), _rgb("house"), -1)
        cv2.rectangle(img, (cx - 3, y + s - 12), (cx + 3, y + s - 3), (90, 50, 20), -1)
    else:  # pragma: no cover - every type in the rules has a drawing above
        cv2.circle(img, (cx, cy), s // 3, _rgb(name), -1)


def _draw_agent(img: np.ndarray, x: int, y: int, holding: int) -> None:
    s = CELL
    cx, cy = x + s // 2, y + s // 2
    cv2.circle(img, (cx, cy), s // 3, _rgb("agent"), -1)
    cv2.circle(img, (cx, cy), s // 3, (120, 0, 0), 1)
    for dx in (-s // 8, s // 8):
        cv2.circle(img, (cx + dx, cy - s // 10), 2, (255, 255, 255), -1)
    if holding != NOTHING:  # the held item, small, in the top-right corner
        half = s // 2
        cv2.rectangle(img, (x + half, y), (x + s - 1, y + half), (255, 255, 255), -1)
        _draw_object(img, RULES.objects[holding], x + half, y, half)


def draw_world(world: World, tasks: Sequence[str] = (), step: int = 0,
               success: bool = False) -> np.ndarray:
    """An RGB uint8 picture, (ROWS * CELL + PANEL) x (COLS * CELL)."""
    h, w = ROWS * CELL + PANEL, COLS * CELL
    img = np.full((h, w, 3), BG, dtype=np.uint8)
    for i in range(ROWS + 1):
        cv2.line(img, (0, i * CELL), (w, i * CELL), GRID_LINE, 1)
    for j in range(COLS + 1):
        cv2.line(img, (j * CELL, 0), (j * CELL, ROWS * CELL), GRID_LINE, 1)
    for cell, contents in enumerate(world.cells):
        r, c = divmod(cell, COLS)
        for t in contents:
            _draw_object(img, RULES.objects[t], c * CELL, r * CELL, CELL)
    ar, ac = world.agent_pos
    _draw_agent(img, ac * CELL, ar * CELL, world.holding)

    top = ROWS * CELL
    img[top:] = (40, 40, 48)
    font = cv2.FONT_HERSHEY_SIMPLEX
    bar_w = w // 3
    cv2.putText(img, "hunger", (6, top + 16), font, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
    cv2.rectangle(img, (62, top + 6), (62 + bar_w, top + 18), (90, 90, 90), -1)
    cv2.rectangle(img, (62, top + 6), (62 + int(bar_w * world.hunger), top + 18),
                  (80, 120, 255), -1)
    held = "nothing" if world.holding == NOTHING else RULES.objects[world.holding]
    cv2.putText(img, f"holding {held}", (74 + bar_w, top + 16), font, 0.42, (230, 230, 230), 1,
                cv2.LINE_AA)
    status = "SUCCESS" if success else f"step {step}"
    cv2.putText(img, status, (6, h - 10), font, 0.42,
                (120, 255, 120) if success else (230, 230, 230), 1, cv2.LINE_AA)
    line, y = "", top + 40
    for name in tasks:  # the task list, wrapped
        if len(line) + len(name) > 44:
            cv2.putText(img, line, (6, y), font, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
            line, y = "", y + 18
        line += name + " "
    cv2.putText(img, line, (6, y), font, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def save_gif(path: str | Path, frames: Sequence[np.ndarray], fps: float) -> int:
    """Write human-view frames as an endlessly looping GIF, atomically; returns the frame
    count. Refuses an empty sequence or a non-positive rate by name."""
    import imageio.v3 as iio  # only the scripts that save animations need it

    if len(frames) == 0:
        raise ValueError(f"{path}: no frames to write")
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return len(frames)
