"""Per-pose pooled features (the fast path) and the rule that no privileged quantity reaches a network."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from hiem_envs import N_LABELS
from hiem_envs.envs.vector import ObjectSearchVectorEnv
from hiem_envs.pooling import POOLED_KEYS
from hiem_sb3 import HIEM, make_vec_env
from hiem_sb3.common.frames import make_frame
from tests.conftest import tiny_spec

ENV_KWARGS: dict[str, Any] = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 40}
#: info keys the env computes from what the agent does not see (pose, map, goal poses)
PRIVILEGED_INFO = (
    "pose",
    "target_name",
    "is_success",
    "collided",
    "shortest_path_length",
    "start_shortest_path_length",
)


pytestmark = pytest.mark.usefixtures("one_thread")  # small nets: one torch thread (conftest)


def test_pooled_keys_are_the_frames_hiem_computes_from_the_images() -> None:
    env = gym.make_vec("ObjectSearch-v0", 3, pooled_resolution=10, scene=tiny_spec(), resolution=16)
    vec = env.unwrapped
    assert isinstance(vec, ObjectSearchVectorEnv)
    space = vec.single_observation_space
    assert isinstance(space, gym.spaces.Dict)
    # the single env's four keys plus the pooled ones; no key carries a pose, cell or distance
    assert set(space.spaces) == {"rgb", "segmentation", "depth", "target", *POOLED_KEYS}
    table = vec.env.table
    assert table.segmentation is not None and table.depth is not None
    images = {"segmentation": table.segmentation, "depth": table.depth, "target": np.zeros(len(table.depth))}
    max_depth = float(space["depth"].high.max())
    expected, shares = make_frame(images, N_LABELS, 10, max_depth)  # HIEM's own computation, every pose
    n = len(table.depth)
    pooled = vec._pooled
    assert np.array_equal(pooled["pooled_segmentation"].reshape(n, 10, 10, -1), expected.seg)
    assert np.array_equal(pooled["pooled_depth"].reshape(n, 10, 10), expected.depth)
    assert np.array_equal(pooled["label_shares"], shares)
    # and the keys of a step are the rows of the pose each sub-env sees
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([0, 4, 5]))
    assert obs["pooled_segmentation"].shape == (3, 10 * 10 * N_LABELS) and space.contains(
        {k: v[0] for k, v in obs.items()}
    )
    frame_from_keys, shares_from_keys = make_frame(obs, N_LABELS, 10, max_depth)
    frame_from_images, shares_from_images = make_frame(
        {k: obs[k] for k in ("segmentation", "depth", "target")}, N_LABELS, 10, max_depth
    )
    for a, b in zip(frame_from_keys, frame_from_images, strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(shares_from_keys, shares_from_images)
    with pytest.raises(ValueError, match="pooled_resolution"):
        gym.make_vec("ObjectSearch-v0", 2, pooled_resolution=20, scene=tiny_spec(), resolution=16)
    with pytest.raises(ValueError, match="cache"):
        gym.make_vec("ObjectSearch-v0", 2, pooled_resolution=10, scene=tiny_spec(), cache="none")
    env.close()


class ScrambledInfo(VecEnvWrapper):
    """Replaces every privileged info value with random garbage of the same type."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.rng = np.random.default_rng(123)

    def _scramble(self, info: dict[str, Any]) -> dict[str, Any]:
        out = dict(info)
        for key in PRIVILEGED_INFO:
            if key == "pose":
                out[key] = tuple(int(v) for v in self.rng.integers(-50, 50, size=3))
            elif key == "target_name":
                out[key] = str(self.rng.choice(["sofa", "bed", "nothing"]))
            elif key in ("is_success", "collided"):
                out[key] = bool(self.rng.integers(2))
            else:
                out[key] = int(self.rng.integers(-5, 500))
        return out

    def reset(self) -> Any:
        obs = self.venv.reset()
        self.reset_infos = [self._scramble(i) for i in self.venv.reset_infos]
        return obs

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, rewards, dones, [self._scramble(i) for i in infos]


def _train(pooled: bool, scramble: bool) -> HIEM:
    kwargs = {**ENV_KWARGS, **({"pooled_resolution": 10} if pooled else {})}
    env: VecEnv = make_vec_env("ObjectSearch-v0", n_envs=4, seed=0, env_kwargs=kwargs)
    if scramble:
        env = ScrambledInfo(env)
    model = HIEM(
        "CnnPolicy", env, learning_starts=40, train_freq=4, batch_size=16, policy_kwargs={"net_arch": 32}, seed=0
    )
    model.learn(320)
    env.close()
    return model


def test_training_sees_only_observations_pooled_or_not() -> None:
    """The pooled keys change nothing but speed, and scrambling every privileged info value changes
    nothing at all: the same transitions reach the buffer and the same weights come out."""
    plain, pooled, scrambled = _train(False, False), _train(True, False), _train(True, True)
    buffers = [m.replay_buffer for m in (plain, pooled, scrambled)]
    assert buffers[0].size() > 0 and buffers[0].rewards.sum() > 0  # episodes were solved in the run
    for name in ("frame_seg", "frame_depth", "actions", "subgoals", "rewards", "intrinsic_rewards", "dones"):
        reference = getattr(buffers[0], name)
        for other in buffers[1:]:
            assert np.array_equal(reference, getattr(other, name)), name
    for other in (pooled, scrambled):
        for a, b in zip(plain.policy.parameters(), other.policy.parameters(), strict=True):
            assert th.equal(a, b)
