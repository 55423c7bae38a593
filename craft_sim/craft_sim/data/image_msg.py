"""An rgb8 image message as an array, checked: the fields of sensor_msgs/Image (height,
width, encoding, step, data), from an rclpy message (the nodes) or a rosbags one (bags read
back without ROS). ROS-free: it reads the fields, never the message type."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..text import quoted

ENCODING = "rgb8"


def image_array(msg: Any, shape: tuple[int, int] | None = None,
                what: str = "image") -> np.ndarray:
    """An rgb8 image as an (H, W, 3) uint8 array (a copy); ValueError naming what is wrong.
    `shape`: the (height, width) it must have."""
    if msg.encoding != ENCODING:
        raise ValueError(f"{what}: encoding must be {ENCODING!r}, got {quoted(msg.encoding)}")
    h, w = int(msg.height), int(msg.width)
    if shape is not None and (h, w) != tuple(shape):
        raise ValueError(f"{what}: size must be {shape[0]}x{shape[1]} (height x width), "
                         f"got {h}x{w}")
    if h == 0 or w == 0:
        raise ValueError(f"{what}: empty image ({h}x{w})")
    if int(msg.step) != 3 * w:
        raise ValueError(f"{what}: step must be 3 * width = {3 * w} bytes, got {msg.step}")
    data = np.frombuffer(msg.data, dtype=np.uint8)  # bytes, array('B') or a numpy array
    if data.size != 3 * w * h:
        raise ValueError(f"{what}: data must hold step * height = {3 * w * h} bytes, got "
                         f"{data.size}")
    return data.reshape(h, w, 3).copy()
