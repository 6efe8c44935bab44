"""HIEMTrunkExtractor: HIEM's high-level trunk as the features extractor of SB3's DQN and A2C."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.vec_env import DummyVecEnv

from hiem_envs.pooling import PooledObservation
from hiem_sb3 import evaluate, make_vec_env
from hiem_sb3.common.extractors import HIEMTrunkExtractor, wrap_history
from hiem_sb3.common.subgoals import downsample_depth, downsample_segmentation, quantize_shares
from hiem_sb3.reproduce import VecHistory
from tests.conftest import tiny_spec

POLICY_KWARGS = {
    "features_extractor_class": HIEMTrunkExtractor,
    "features_extractor_kwargs": {"hidden": 32},
    "net_arch": [],
}


@pytest.fixture(autouse=True, scope="module")
def one_thread():  # small networks on shared cores: many torch threads make DQN ~10x slower
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)


def tiny(history: int = 4, max_episode_steps: int = 500) -> gym.Env:
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, max_episode_steps=max_episode_steps)
    return wrap_history(env, history)


def batch_of(env: gym.Env, n: int = 3) -> dict[str, th.Tensor]:
    obs = [env.reset(seed=i)[0] for i in range(n)]
    raw = {k: th.as_tensor(np.stack([o[k] for o in obs])) for k in obs[0]}
    return preprocess_obs(raw, env.observation_space)  # type: ignore[return-value]


@pytest.mark.parametrize("history", [1, 4])
def test_output_shape_and_inputs(history: int) -> None:
    env = tiny(history)
    extractor = HIEMTrunkExtractor(env.observation_space, hidden=32)  # type: ignore[arg-type]
    assert extractor.history == history and extractor.features_dim == 32
    obs = batch_of(env)
    assert extractor(obs).shape == (3, 32)
    seg, depth, target = extractor.preprocess(obs)
    n_labels = extractor.n_labels
    assert seg.shape == (3, history, 10, 10, n_labels) and depth.shape == (3, history, 10, 10)
    assert 0.0 <= float(seg.min()) and float(seg.max()) <= 1.0 and float(depth.max()) <= 1.0
    # the same downsampling as HIEM (subgoals.py), and the target id back from SB3's one-hot
    raw_seg = env.reset(seed=0)[0]["segmentation"].reshape(-1, 16, 16)
    expected = quantize_shares(downsample_segmentation(raw_seg, n_labels, 10, channels_last=True)) / 255.0
    np.testing.assert_allclose(seg[0].numpy(), expected.reshape(history, 10, 10, n_labels), atol=1e-6)
    assert downsample_depth(np.zeros((1, 16, 16))).shape == (1, 10, 10)
    assert int(target[0]) == int(np.asarray(env.reset(seed=0)[0]["target"]).reshape(-1)[-1])
    env.close()


def test_gradients_flow() -> None:
    env = tiny()
    extractor = HIEMTrunkExtractor(env.observation_space, hidden=32)  # type: ignore[arg-type]
    extractor(batch_of(env)).sum().backward()
    trunk = extractor.trunk
    for module in (trunk.reduce, trunk.seg_fc, trunk.depth_fc, trunk.target_fc, trunk.fusion):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None and th.isfinite(g).all() for g in grads)
        assert any(float(g.abs().sum()) > 0 for g in grads if g is not None)
    env.close()


def test_rejects_other_spaces() -> None:
    with pytest.raises(ValueError, match="segmentation"):
        HIEMTrunkExtractor(gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (8, 8, 3), np.uint8)}))
    with pytest.raises(ValueError, match="history"):
        wrap_history(gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16), 0)


@pytest.mark.parametrize("algo", ["dqn", "a2c"])
def test_sb3_runs_on_tiny_room(algo: str) -> None:
    venv = DummyVecEnv([tiny])
    if algo == "dqn":
        model: DQN | A2C = DQN(
            "MultiInputPolicy",
            venv,
            learning_starts=50,
            buffer_size=500,
            batch_size=16,
            train_freq=2,
            target_update_interval=100,
            policy_kwargs=POLICY_KWARGS,
            seed=0,
        )
    else:
        model = A2C("MultiInputPolicy", venv, n_steps=10, policy_kwargs=POLICY_KWARGS, seed=0)
    extractor = model.q_net.features_extractor if isinstance(model, DQN) else model.policy.features_extractor
    assert isinstance(extractor, HIEMTrunkExtractor)
    before = [p.detach().clone() for p in extractor.parameters()]
    model.learn(300)
    after = list(extractor.parameters())
    assert any(not th.equal(b, a) for b, a in zip(before, after, strict=True))  # the trunk trained
    eval_env = tiny(max_episode_steps=60)
    result = evaluate(model, eval_env, n_episodes=2, seed=0)
    episodes = result["episodes"]
    assert result["n_episodes"] == len(episodes) == 2
    assert all(e["success"] or e["steps"] == 60 for e in episodes)  # each ran to success or to the limit
    assert result["spl"] == pytest.approx(np.mean([e["success"] * e["min_steps"] / e["steps"] for e in episodes]))
    eval_env.close()
    venv.close()


def _vec(pooled: bool, seed: int = 0) -> VecHistory:
    kwargs = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 30}
    if pooled:
        kwargs["pooled_resolution"] = 10
    return VecHistory(make_vec_env("ObjectSearch-v0", n_envs=2, seed=seed, env_kwargs=kwargs))


def test_pooled_maps_give_the_raw_maps_features() -> None:
    """With the env's pooled maps the extractor reads them instead of pooling: the same inputs, bit for bit,
    and the same parameters, so a model trained on either acts on the other."""
    raw_env, pooled_env = _vec(False), _vec(True)
    raw = HIEMTrunkExtractor(raw_env.observation_space, hidden=32)  # type: ignore[arg-type]
    pooled = HIEMTrunkExtractor(pooled_env.observation_space, hidden=32)  # type: ignore[arg-type]
    assert pooled.pooled and not raw.pooled
    pooled.load_state_dict(raw.state_dict())
    rng = np.random.default_rng(0)
    obs_raw, obs_pooled = raw_env.reset(), pooled_env.reset()
    for _ in range(12):
        a = preprocess_obs({k: th.as_tensor(v) for k, v in obs_raw.items()}, raw_env.observation_space)
        b = preprocess_obs({k: th.as_tensor(v) for k, v in obs_pooled.items()}, pooled_env.observation_space)
        for x, y in zip(raw.preprocess(a), pooled.preprocess(b), strict=True):  # type: ignore[arg-type]
            assert x.dtype == y.dtype and th.equal(x, y)
        assert th.equal(raw(a), pooled(b))
        actions = rng.integers(6, size=2)
        obs_raw, obs_pooled = raw_env.step(actions)[0], pooled_env.step(actions)[0]
    # a pooled space of another resolution is not read (the raw maps are pooled instead)
    assert not HIEMTrunkExtractor(pooled_env.observation_space, hidden=32, resolution=8).pooled  # type: ignore[arg-type]
    raw_env.close()
    pooled_env.close()


def _dqn(pooled: bool) -> DQN:
    env = _vec(pooled)
    kwargs = {"learning_starts": 40, "buffer_size": 400, "batch_size": 16, "target_update_interval": 50}
    model = DQN("MultiInputPolicy", env, train_freq=2, policy_kwargs=POLICY_KWARGS, seed=0, **kwargs)
    model.learn(300)
    env.close()
    return model


def test_sb3_dqn_on_pooled_maps_trains_the_same_weights() -> None:
    raw, pooled = _dqn(False), _dqn(True)
    assert pooled.q_net.features_extractor.pooled  # type: ignore[attr-defined]
    for a, b in zip(raw.policy.parameters(), pooled.policy.parameters(), strict=True):
        assert th.equal(a, b)
    # and the pooled model acts on a single env through PooledObservation and wrap_history
    single = wrap_history(PooledObservation(gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16), 10))
    assert single.observation_space == pooled.observation_space
    result = evaluate(pooled, single, n_episodes=1, seed=0)
    assert result["n_episodes"] == 1
    single.close()


def test_pooled_observation_rejects_bad_input() -> None:
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    with pytest.raises(ValueError, match="larger than the image"):
        PooledObservation(env, 20)
    with pytest.raises(ValueError, match="int >= 1"):
        PooledObservation(env, 0)
    with pytest.raises(ValueError, match="'segmentation' and 'depth'"):
        PooledObservation(gym.make("CartPole-v1"), 10)
    assert env.reset(seed=0)[0]["segmentation"].shape == (16, 16)  # the env still works
    env.close()
