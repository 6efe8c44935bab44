"""The Random row of the paper's Table I, as a policy with SB3-style ``predict``.

It ignores the observation (paper, section IV-B: "the robot ignores its observation and performs
the optimal action and a random action respectively"). It is not trainable and has no ``learn``;
use it with :func:`hiem_sb3.common.evaluation.evaluate`. The Oracle row reads privileged env
state, so it lives apart: :class:`hiem_sb3.privileged.OraclePolicy` (the old name
``hiem_sb3.common.baselines.OraclePolicy`` is served by :mod:`hiem_sb3._deprecated` for one release).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv


def batch_size(observation: Any) -> int | None:
    """Batch size of an ObjectSearch-v0 observation, None when it is a single one.

    :param observation: an ObjectSearch-v0 dict observation, single or batched
    """
    if isinstance(observation, dict):
        if "segmentation" in observation:
            seg = np.asarray(observation["segmentation"])
            return seg.shape[0] if seg.ndim == 3 else None
        target = np.asarray(observation.get("target", 0))
        return target.shape[0] if target.ndim == 1 else None
    raise TypeError(f"expected an ObjectSearch-v0 dict observation, got {type(observation).__name__}")


def shape_like(actions: np.ndarray, n: int | None) -> np.ndarray:
    """Actions shaped as SB3's ``predict`` returns them: 0-d for a single observation, ``(n,)`` for a batch.

    :param actions: one action per sub-env, ``(n or 1,)``
    :param n: the observation's :func:`batch_size`
    """
    return actions if n is not None else actions.reshape(())


class RandomPolicy:
    """Uniformly random actions: the Random row of Table I. Random even with ``deterministic=True``.

    :param env: an env (or VecEnv) with a ``Discrete`` action space
    :param seed: seed of the policy's own generator
    """

    privileged = False

    def __init__(self, env: gym.Env | VecEnv, seed: int | None = None) -> None:
        space = env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise TypeError(f"RandomPolicy needs a Discrete action space, got {space}")
        self.n_actions = int(space.n)
        self.rng = np.random.default_rng(seed)

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Random actions, one per observation of the batch.

        :param observation: an ObjectSearch-v0 observation, single or batched (only its batch size is used)
        :param state: passed back unchanged
        :param episode_start: unused
        :param deterministic: ignored: the Random baseline is random at test time too
        :return: actions, ``state``
        """
        n = batch_size(observation)
        return shape_like(self.rng.integers(self.n_actions, size=n or 1), n), state
