"""Stock SB3 and sb3-contrib algorithms on the default ``gym.make("ObjectSearch-v0")``, no extra arguments.

SB3's ``MultiInputPolicy`` puts NatureCNN on the ``rgb`` image, which needs at least 36 x 36
pixels: the default resolution (40) must let every algorithm build and learn as it is.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import A2C, DQN, PPO
from stable_baselines3.common.torch_layers import CombinedExtractor, NatureCNN
from stable_baselines3.common.vec_env import VecEnv

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_envs.envs.object_search import DEFAULT_RESOLUTION

sb3_contrib = pytest.importorskip("sb3_contrib", reason="sb3-contrib is in the tests extra")
from sb3_contrib import QRDQN, RecurrentPPO  # noqa: E402

STEPS = 200
# small rollouts and buffers keep each run to a few seconds; nothing else is changed
ALGOS: dict[str, tuple[type, str, dict[str, Any]]] = {
    "PPO": (PPO, "MultiInputPolicy", {"n_steps": 50, "batch_size": 50, "n_epochs": 1}),
    "A2C": (A2C, "MultiInputPolicy", {"n_steps": 10}),
    "DQN": (DQN, "MultiInputPolicy", {"buffer_size": 500, "learning_starts": 100, "train_freq": 10}),
    "QRDQN": (QRDQN, "MultiInputPolicy", {"buffer_size": 500, "learning_starts": 100, "train_freq": 10}),
    # sb3-contrib names its recurrent dict policy MultiInputLstmPolicy; a smaller LSTM, because torch's
    # CPU LSTM backward over the ~3.5k flattened input features takes seconds per batch at 256 units
    "RecurrentPPO": (
        RecurrentPPO,
        "MultiInputLstmPolicy",
        {"n_steps": 50, "batch_size": 50, "n_epochs": 1, "policy_kwargs": {"lstm_hidden_size": 32}},
    ),
}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # small nets on shared cores: more threads only contend (as HIEM's num_threads default)
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def default_env():
    env = gym.make("ObjectSearch-v0")
    yield env
    env.close()


@pytest.fixture(scope="module")
def default_vec_env():
    make_vec_env = pytest.importorskip("hiem_sb3.common.vec_env").make_vec_env
    # the default image size is tested above; the studio builds faster than the apartment
    venv = make_vec_env("ObjectSearch-v0", n_envs=2, seed=0, env_kwargs={"scene": "studio"})
    yield venv
    venv.close()


def _params(model: Any) -> np.ndarray:
    return th.cat([p.detach().flatten() for p in model.policy.parameters()]).numpy().copy()


def _learn_and_check(name: str, env: gym.Env | VecEnv) -> None:
    cls, policy, kwargs = ALGOS[name]
    model = cls(policy, env, seed=0, **kwargs)
    # the rgb key gets SB3's image extractor (the point of the default resolution), the others flatten
    extractors = [m for m in model.policy.modules() if isinstance(m, CombinedExtractor)]
    assert extractors and all(isinstance(e.extractors["rgb"], NatureCNN) for e in extractors)
    before = _params(model)
    model.learn(STEPS)
    assert model.num_timesteps >= STEPS
    assert not np.array_equal(before, _params(model)), f"{name} made no gradient step"


def test_default_resolution_fits_nature_cnn(default_env) -> None:
    assert default_env.observation_space["rgb"].shape == (DEFAULT_RESOLUTION, DEFAULT_RESOLUTION, 3)
    assert DEFAULT_RESOLUTION >= 36  # NatureCNN's smallest input
    assert DEFAULT_RESOLUTION % 8 == 0  # the perception network's strides


@pytest.mark.parametrize("name", list(ALGOS))
def test_stock_algorithm_on_the_default_env(default_env, name: str) -> None:
    _learn_and_check(name, default_env)


@pytest.mark.parametrize("name", list(ALGOS))
def test_stock_algorithm_on_make_vec_env(default_vec_env, name: str) -> None:
    _learn_and_check(name, default_vec_env)
