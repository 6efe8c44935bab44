"""The Oracle row of the paper's Table I: a policy with SB3-style ``predict`` that reads privileged env state.

It ignores the observation (paper, section IV-B: "the robot ignores its observation and performs
the optimal action"). It is not trainable and has no ``learn``; use it with
:func:`hiem_sb3.common.evaluation.evaluate`. The Random row is :class:`hiem_sb3.common.baselines.RandomPolicy`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from hiem_sb3.common.baselines import batch_size, shape_like


class OraclePolicy:
    """Follows a shortest path to the target: the Oracle row of Table I.

    **Privileged**: it reads the environment's true pose and BFS distances through
    ``env.unwrapped.optimal_actions()`` (``env_method`` for a VecEnv) and ignores the
    observation. It is an upper bound for SR/SPL, not a method. It acts on the env's *current*
    state, so call ``predict`` with the observation the same env just returned.

    :param env: the ObjectSearch-v0 env the policy acts in (wrapped or not) or a VecEnv of such envs
    :param seed: seed for breaking ties between equally short actions when ``deterministic=False``
    """

    #: This policy uses information the agent may not see (true pose, map, object positions).
    privileged = True

    def __init__(self, env: gym.Env | VecEnv, seed: int | None = None) -> None:
        if isinstance(env, VecEnv):
            env.env_method("optimal_actions", indices=[0])  # fail now, not mid-evaluation
        elif not hasattr(env.unwrapped, "optimal_actions"):
            raise TypeError("OraclePolicy needs an ObjectSearch-v0 env (its unwrapped env has no optimal_actions)")
        self.env = env
        self.rng = np.random.default_rng(seed)

    def _optimal(self) -> list[list[int]]:
        if isinstance(self.env, VecEnv):
            return list(self.env.env_method("optimal_actions"))
        return [self.env.unwrapped.optimal_actions()]  # type: ignore[attr-defined]

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """The first shortest-path action (or a random one of them when not deterministic).

        :param observation: an ObjectSearch-v0 observation, single or batched (only its batch size is used)
        :param state: passed back unchanged
        :param episode_start: unused
        :param deterministic: take the first optimal action instead of a random one
        :return: actions, ``state``
        """
        n = batch_size(observation)
        optimal = self._optimal()
        if len(optimal) != (n or 1):
            raise ValueError(f"observation batch of {n or 1} but the env has {len(optimal)} sub-envs")
        actions = []
        for acts in optimal:
            if not acts:  # only at a goal pose, where the episode has already ended
                acts = [0]
            actions.append(acts[0] if deterministic else acts[int(self.rng.integers(len(acts)))])
        return shape_like(np.array(actions, dtype=np.int64), n), state


__all__ = ["OraclePolicy"]
