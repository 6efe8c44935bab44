"""HindsightDQN: the flat DQN baseline with n-step returns, hindsight relabelling and observed-return bounds."""

from hiem_sb3.common.hindsight import hit_masks
from hiem_sb3.dqn.buffers import (
    HindsightReplayBuffer,
    HindsightSamples,
    nstep_window,
    relabel_targets,
    steps_to_first_hit,
)
from hiem_sb3.dqn.dqn import DQNState, HindsightDQN, td_targets
from hiem_sb3.dqn.policies import CnnPolicy, HindsightDQNPolicy, MlpPolicy, MultiInputPolicy, QNetwork

__all__ = [
    "CnnPolicy",
    "DQNState",
    "HindsightDQN",
    "HindsightDQNPolicy",
    "HindsightReplayBuffer",
    "HindsightSamples",
    "MlpPolicy",
    "MultiInputPolicy",
    "QNetwork",
    "hit_masks",
    "nstep_window",
    "relabel_targets",
    "steps_to_first_hit",
    "td_targets",
]
