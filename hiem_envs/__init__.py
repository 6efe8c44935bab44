"""hiem_envs: Gymnasium environments for robotic object search.

``import hiem_envs`` registers ``ObjectSearch-v0``.
"""

from gymnasium.envs.registration import register

__version__ = "0.1.0"

from hiem_envs.grid import ACTIONS, CELL_SIZE, N_ACTIONS
from hiem_envs.scenes import (
    LABEL_IDS,
    LABELS,
    N_LABELS,
    OBJECT_LABEL_IDS,
    OBJECT_LABELS,
    PRESETS,
    STRUCTURAL_LABELS,
    SUBGOAL_LABEL_IDS,
    SceneSpec,
    generate_scene,
    label_id,
)

register(
    id="ObjectSearch-v0",
    entry_point="hiem_envs.envs.object_search:ObjectSearchEnv",
    vector_entry_point="hiem_envs.envs.vector:ObjectSearchVectorEnv",
    max_episode_steps=500,
)

__all__ = [
    "ACTIONS",
    "CELL_SIZE",
    "LABELS",
    "LABEL_IDS",
    "N_ACTIONS",
    "N_LABELS",
    "OBJECT_LABELS",
    "OBJECT_LABEL_IDS",
    "PRESETS",
    "STRUCTURAL_LABELS",
    "SUBGOAL_LABEL_IDS",
    "SceneSpec",
    "generate_scene",
    "label_id",
    "__version__",
]
