"""craft_sim: the Craft World simulator (plain Python + numpy; ROS adapters live in ros/)."""

__version__ = "0.1.0"

import gymnasium as _gym

from .world.env import CraftConfig, CraftEnv, check_action
from .world.render import OBS_SHAPE, render_batch, render_frames, render_observation
from .world.rules import N_ACTIONS, NOTHING, RULES
from .world.tasks import SKILLS, parse_tasks, sample_tasks
from .world.vec_env import VecConfig, VecCraftEnv
from .world.world import World, sample_world

ENV_ID = "CraftWorld-v0"
if ENV_ID not in _gym.registry:
    _gym.register(id=ENV_ID, entry_point="craft_sim.world.env:CraftEnv")

__all__ = [
    "CraftConfig", "CraftEnv", "ENV_ID", "N_ACTIONS", "NOTHING", "OBS_SHAPE", "RULES", "SKILLS",
    "VecConfig", "VecCraftEnv", "World", "check_action", "parse_tasks", "render_batch",
    "render_frames", "render_observation", "sample_tasks", "sample_world",
]
