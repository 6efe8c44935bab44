"""ObjectSearchEvalCallback with plain SB3 algorithms, VecEnvs and overridden steps."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.metrics import METRIC_KEYS

from .conftest import tiny_spec

EVAL_KEYS = {f"eval/{k}" for k in METRIC_KEYS}


def _env(max_episode_steps: int = 40) -> gym.Env:
    # no rgb: SB3's CombinedExtractor would put a NatureCNN (too big for 16 px) on it
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, max_episode_steps=max_episode_steps)
    return gym.wrappers.FilterObservation(env, ["segmentation", "depth", "target"])


class Capture(KVWriter):
    """Keeps every dump of the SB3 logger."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, dict[str, Any]]] = []

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.rows.append((step, dict(key_values)))


def _capture(model: Any) -> Capture:
    capture = Capture()
    model.set_logger(Logger(folder=None, output_formats=[capture]))
    return capture


def _dqn(env: Any) -> DQN:
    return DQN(
        "MultiInputPolicy",
        env,
        learning_starts=50,
        buffer_size=500,
        batch_size=16,
        train_freq=4,
        policy_kwargs={"net_arch": [16]},
        seed=0,
        device="cpu",
    )


def test_dqn_with_two_training_envs(tmp_path: Any) -> None:
    train_env = DummyVecEnv([_env, _env])
    eval_env = _env()
    model = _dqn(train_env)
    capture = _capture(model)
    # at epsilon 0.5 the evaluations find the TV now and then (greedy, so early, never): SR and SPL differ
    callback = ObjectSearchEvalCallback(
        eval_env, eval_freq=100, n_eval_episodes=4, best_model_save_path=tmp_path / "best", log_path=tmp_path / "log",
        deterministic=False, exploration_rate=0.5,
    )  # fmt: skip
    np.random.seed(0)  # SB3's epsilon-greedy draws from numpy's global generator
    model.learn(300, callback=callback)

    # eval_freq counts environment steps, so 2 envs still evaluate at 100, 200, 300
    assert [e["timesteps"] for e in callback.evaluations] == [100, 200, 300]
    evals = [(step, row) for step, row in capture.rows if EVAL_KEYS <= set(row)]
    assert [step for step, _ in evals] == [100, 200, 300]
    for (_, row), entry in zip(evals, callback.evaluations, strict=True):
        assert row["eval/spl"] == pytest.approx(entry["spl"])
        assert row["eval/success_rate"] == pytest.approx(entry["success_rate"]) != entry["spl"]
    assert callback.best_spl == max(e["spl"] for e in callback.evaluations)
    assert callback.episodes is not None and len(callback.episodes) == 4

    best = DQN.load(tmp_path / "best" / "best_model.zip", device="cpu")
    assert best.observation_space.keys() == model.observation_space.keys()
    log = np.load(tmp_path / "log" / "evaluations.npz")
    assert list(log["timesteps"]) == [100, 200, 300]
    assert np.allclose(log["spl"], [e["spl"] for e in callback.evaluations])
    assert set(METRIC_KEYS) <= set(log.files)
    assert (tmp_path / "log" / "evaluations.json").exists()
    train_env.close()
    eval_env.close()


def test_a2c_with_a_vec_eval_env() -> None:
    train_env = DummyVecEnv([_env])
    eval_env = DummyVecEnv([_env])
    model = A2C("MultiInputPolicy", train_env, n_steps=5, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    capture = _capture(model)
    callback = ObjectSearchEvalCallback(eval_env, eval_freq=50, n_eval_episodes=3, verbose=0)
    model.learn(100, callback=callback)
    assert [e["timesteps"] for e in callback.evaluations] == [50, 100]
    assert sum(EVAL_KEYS <= set(row) for _, row in capture.rows) == 2
    train_env.close()
    eval_env.close()


class Scripted(ObjectSearchEvalCallback):
    """Replaces the evaluation by a fixed SPL sequence and counts saves."""

    def __init__(self, eval_env: Any, spls: list[float], **kwargs: Any) -> None:
        super().__init__(eval_env, **kwargs)
        self.spls = list(spls)
        self.saved: list[float] = []

    def _evaluate(self) -> dict[str, Any]:
        spl = self.spls.pop(0)
        return {**dict.fromkeys(METRIC_KEYS, spl), "per_target": {}}

    def _maybe_save_best(self, metrics: dict[str, Any]) -> None:
        self.saved.append(metrics["spl"])


class StopAfter(BaseCallback):
    def __init__(self, calls: int) -> None:
        super().__init__()
        self.calls = calls

    def _on_step(self) -> bool:
        self.calls -= 1
        return self.calls > 0


def test_best_by_spl_and_overridable_steps() -> None:
    env = _env()
    model = _dqn(env)
    _capture(model)
    callback = Scripted(env, [0.2, 0.5, 0.3, 0.5, 0.9], eval_freq=50, n_eval_episodes=2, verbose=0)
    model.learn(250, callback=callback)
    assert [e["timesteps"] for e in callback.evaluations] == [50, 100, 150, 200, 250]
    assert callback.saved == [0.2, 0.5, 0.9]  # only strict improvements
    assert callback.best_spl == 0.9

    # callback_on_new_best fires on each new best and can stop training
    stop = Scripted(
        env, [0.1, 0.2, 0.3, 0.4], eval_freq=50, n_eval_episodes=2, verbose=0, callback_on_new_best=StopAfter(2)
    )
    model.learn(400, callback=stop, reset_num_timesteps=True)
    assert [e["timesteps"] for e in stop.evaluations] == [50, 100]
    env.close()


def test_eval_freq_zero_never_evaluates() -> None:
    env = _env()
    model = _dqn(env)
    callback = ObjectSearchEvalCallback(env, eval_freq=0, n_eval_episodes=2, verbose=0)
    model.learn(60, callback=callback)
    assert callback.evaluations == []
    env.close()


def test_hiem_with_the_callback(tmp_path: Any) -> None:
    hiem = pytest.importorskip("hiem_sb3.hiem")
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, max_episode_steps=40)
    model = hiem.HIEM("CnnPolicy", env, learning_starts=20, seed=0, device="cpu")
    capture = _capture(model)
    callback = ObjectSearchEvalCallback(env, eval_freq=100, n_eval_episodes=3, best_model_save_path=tmp_path, verbose=0)
    model.learn(200, callback=callback)
    assert [e["timesteps"] for e in callback.evaluations] == [100, 200]
    assert sum(EVAL_KEYS <= set(row) for _, row in capture.rows) == 2
    assert (tmp_path / "best_model.zip").exists()
    env.close()
