"""hiem_sb3.make_vec_env: SB3's VecEnv over the shared vector env, against SB3's own make_vec_env."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env

from hiem_sb3 import (
    HIEM,
    HIEMTrunkExtractor,
    ObjectSearchVecEnv,
    OptionCritic,
    OraclePolicy,
    evaluate,
    make_vec_env,
)
from tests.conftest import tiny_spec
from tests.test_vector_env import assert_same

ENV_KWARGS: dict[str, Any] = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 6}


pytestmark = pytest.mark.usefixtures("one_thread")  # small nets: one torch thread (conftest)


def _strip_time(infos: list[dict[str, Any]]) -> list[dict[str, Any]]:
    # the Monitor's wall-clock "t" is the only field that may differ
    out = []
    for info in infos:
        info = dict(info)
        if "episode" in info:
            info["episode"] = {k: v for k, v in info["episode"].items() if k != "t"}
        out.append(info)
    return out


def _same_infos(a: list[dict[str, Any]], b: list[dict[str, Any]], where: str) -> None:
    a, b = _strip_time(a), _strip_time(b)
    assert len(a) == len(b)
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        assert set(x) == set(y), f"{where}[{i}]: {sorted(x)} != {sorted(y)}"
        for k in x:
            if k == "terminal_observation":
                assert_same(x[k], y[k], f"{where}[{i}].{k}")
            else:
                assert x[k] == y[k] and type(x[k]) is type(y[k]), f"{where}[{i}].{k}: {x[k]!r} != {y[k]!r}"


def test_same_as_sb3_make_vec_env() -> None:
    ours = make_vec_env("ObjectSearch-v0", n_envs=3, seed=5, env_kwargs=ENV_KWARGS)
    theirs = sb3_make_vec_env("ObjectSearch-v0", n_envs=3, seed=5, env_kwargs=ENV_KWARGS)
    assert ours.observation_space == theirs.observation_space and ours.action_space == theirs.action_space
    assert_same(ours.reset(), theirs.reset(), "reset")
    _same_infos(ours.reset_infos, theirs.reset_infos, "reset_infos")
    rng = np.random.default_rng(0)
    dones_seen = 0
    for t in range(60):
        actions = rng.integers(6, size=3)
        obs_a, rew_a, done_a, info_a = ours.step(actions)
        obs_b, rew_b, done_b, info_b = theirs.step(actions)
        assert_same((obs_a, rew_a, done_a), (obs_b, rew_b, done_b), f"step {t}")
        _same_infos(info_a, info_b, f"step {t} infos")
        _same_infos(ours.reset_infos, theirs.reset_infos, f"step {t} reset_infos")
        dones_seen += int(done_a.sum())
    assert dones_seen >= 10
    assert any(info.get("TimeLimit.truncated") for info in info_a) or dones_seen
    # per-sub-env options through set_options, as SB3's DummyVecEnv takes them
    options = [{"target": "plant", "start_pose": (4, 1, 0)}, {}, {"target": "television"}]
    ours.set_options(options)
    theirs.set_options(options)
    ours.seed(9)
    theirs.seed(9)
    assert_same(ours.reset(), theirs.reset(), "reset with options")
    _same_infos(ours.reset_infos, theirs.reset_infos, "reset_infos with options")
    assert ours.reset_infos[0]["pose"] == (4, 1, 0)
    assert ours.get_attr("pose") == theirs.get_attr("pose")
    assert ours.env_method("optimal_actions") == theirs.env_method("optimal_actions")
    ours.close()
    theirs.close()


def test_sb3_algorithms_hiem_and_option_critic_learn_on_it() -> None:
    env = make_vec_env("ObjectSearch-v0", n_envs=4, seed=0, env_kwargs={"scene": tiny_spec(), "resolution": 16})
    trunk = {
        "features_extractor_class": HIEMTrunkExtractor,
        "features_extractor_kwargs": {"hidden": 32},
        "net_arch": [],
    }
    ppo = PPO("MultiInputPolicy", env, n_steps=32, batch_size=64, n_epochs=1, policy_kwargs=trunk, seed=0)
    ppo.learn(256)
    dqn = DQN("MultiInputPolicy", env, learning_starts=64, buffer_size=1000, batch_size=16, policy_kwargs=trunk, seed=0)
    dqn.learn(256)
    hiem = HIEM(
        "CnnPolicy", env, learning_starts=64, train_freq=4, batch_size=16, policy_kwargs={"net_arch": 32}, seed=0
    )
    hiem.learn(400)
    oc = OptionCritic(
        "CnnPolicy", env, learning_starts=64, train_freq=4, batch_size=16, policy_kwargs={"net_arch": 32}, seed=0
    )
    oc.learn(256)
    for model in (ppo, dqn, hiem, oc):
        assert model.num_timesteps >= 256
        assert len(model.ep_info_buffer) > 0  # the VecMonitor's episodes reached SB3's logger
    assert hiem.replay_buffer.n_envs == 4 and hiem.replay_buffer.size() > 0
    env.close()


def test_evaluate_on_it_matches_a_single_env() -> None:
    kwargs = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 30}
    vec = make_vec_env("ObjectSearch-v0", n_envs=1, env_kwargs=kwargs)
    single = gym.make("ObjectSearch-v0", **kwargs)
    model = HIEM("CnnPolicy", vec, policy_kwargs={"net_arch": 16}, seed=1)
    a = evaluate(model, vec, n_episodes=8, seed=3)
    b = evaluate(model, single, n_episodes=8, seed=3)
    assert a["episodes"] == b["episodes"] and 0 < a["success_rate"] < 1  # ended both ways
    oracle = evaluate(OraclePolicy(vec), vec, n_episodes=8, seed=3)
    assert oracle["success_rate"] == 1.0 and oracle["spl"] == pytest.approx(1.0)
    vec.close()
    single.close()


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="ObjectSearch-v0"):
        make_vec_env("CartPole-v1", n_envs=2)
    with pytest.raises(ValueError, match="wrapper_class"):
        make_vec_env("ObjectSearch-v0", n_envs=2, wrapper_class=gym.wrappers.RecordEpisodeStatistics)
    with pytest.raises(ValueError, match="vec_env_cls"):
        make_vec_env("ObjectSearch-v0", n_envs=2, vec_env_cls=object)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make_vec_env("ObjectSearch-v0", n_envs=0)
    with pytest.raises(TypeError, match="unknown ObjectSearch-v0 arguments"):
        make_vec_env("ObjectSearch-v0", n_envs=2, env_kwargs={"scene": tiny_spec(), "colour": "red"})
    vec = make_vec_env("ObjectSearch-v0", n_envs=2, env_kwargs={"scene": tiny_spec(), "resolution": 16})
    assert isinstance(vec.unwrapped, ObjectSearchVecEnv)
    with pytest.raises(ValueError, match="indices=None"):
        vec.set_attr("renderer", "tiny", indices=[0])
    vec.close()


def test_hiem_on_it_stores_what_hiem_on_one_single_env_stores() -> None:
    """One env: the shared vector env and SB3's own wrapping of a single env give HIEM the same
    transitions, bit for bit (with more envs the random streams are shared, so only statistics match)."""
    kwargs = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 40}
    hiem_kwargs: dict[str, Any] = {
        "learning_starts": 40,
        "train_freq": 8,
        "batch_size": 16,
        "policy_kwargs": {"net_arch": 16},
        "seed": 0,
    }
    models = []
    for env in (make_vec_env("ObjectSearch-v0", n_envs=1, env_kwargs=kwargs), gym.make("ObjectSearch-v0", **kwargs)):
        model = HIEM("CnnPolicy", env, **hiem_kwargs)
        model.learn(200)
        models.append(model)
        env.close()
    a, b = (m.replay_buffer for m in models)
    assert a.size() == b.size() == 200 and a.rewards.sum() > 0
    for name in ("frame_seg", "frame_depth", "obs_frames", "actions", "subgoals", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
