"""Shipped agents: listing, manifests, loading, and the save/load round trip behind them."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import hiem_sb3.pretrained as pretrained
from hiem_sb3 import HIEM, make_episodes, make_vec_env
from hiem_sb3.reproduce import evaluate_batch

from .conftest import tiny_spec


def test_unknown_name_names_the_valid_ones(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    with pytest.raises(ValueError, match=r"no pretrained agent 'nope'; valid names: \(none shipped\)"):
        pretrained.load_pretrained("nope")


def test_save_list_and_load_round_trip(monkeypatch, tmp_path):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    model = HIEM("CnnPolicy", env, learning_starts=20, buffer_size=200, policy_kwargs={"net_arch": 16}, seed=0)
    model.learn(60)
    optimizers = [v for v in vars(model.policy).values() if isinstance(v, torch.optim.Optimizer)]
    before = [len(o.state) for o in optimizers]
    assert any(before)  # trained: the optimisers hold running statistics
    pretrained.save_pretrained(model, "tiny-hiem", {"scene": "tiny"}, out_dir=tmp_path, results={"spl": 0.5})
    assert [len(o.state) for o in optimizers] == before  # shipped without them, but the model keeps its own
    (tmp_path / "orphan.json").write_text("{}")  # a manifest without its model is not listed
    assert pretrained.list_pretrained() == ["tiny-hiem"]
    info = pretrained.pretrained_info("tiny-hiem")
    assert info["algo"] == "HIEM" and info["env_kwargs"] == {"scene": "tiny"} and info["results"] == {"spl": 0.5}
    loaded = pretrained.load_pretrained("tiny-hiem", env=env)
    assert isinstance(loaded, HIEM)
    for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    obs, _ = env.reset(seed=3)
    act_a, _ = model.predict(obs, deterministic=True)
    act_b, _ = loaded.predict(obs, deterministic=True)
    assert np.array_equal(act_a, act_b)
    env.close()


@pytest.fixture(scope="module")
def greedy_setting():
    """``(env_kwargs, max_steps)`` -> (a 20-env VecEnv of episodes cut at ``max_steps``, the manifests' 100 fixed
    episodes), built once."""
    built = {}

    def get(env_kwargs, max_steps):
        key = json.dumps([env_kwargs, max_steps], sort_keys=True)
        if key not in built:
            with gym.make("ObjectSearch-v0", **env_kwargs) as env:
                episodes = make_episodes(env, 100, seed=2021)
            venv = make_vec_env("ObjectSearch-v0", n_envs=20, env_kwargs={**env_kwargs, "max_episode_steps": max_steps})
            built[key] = (venv, episodes)
        return built[key]

    yield get
    for venv, _ in built.values():
        venv.close()


@pytest.mark.parametrize("name", pretrained.list_pretrained())
def test_every_shipped_agent_loads_and_runs(name, greedy_setting):
    info = pretrained.pretrained_info(name)
    assert (pretrained.PRETRAINED_DIR / f"{name}.zip").stat().st_size <= 5 * 2**20
    # the manifest's greedy figures are on hiem-reproduce's 100 fixed episodes (seed 2021), which greedy play
    # on this deterministic env replays exactly. Episodes cut after the longest greedy success (the manifest's,
    # else 68 steps, the longest of the agents shipped before it was recorded) keep the same successes at a
    # fraction of the cost
    assert "seed 2021" in info["results"]["episodes"]
    longest = info["results"]["greedy"].get("max_success_steps", 68)
    venv, episodes = greedy_setting(info["env_kwargs"], longest + 12)
    model = pretrained.load_pretrained(name, env=venv)
    res = evaluate_batch(model, venv, episodes, deterministic=True, exploration_rate=None)
    greedy = info["results"]["greedy"]  # at most one episode of 100 apart (a tie another BLAS may break)
    assert res["success_rate"] == pytest.approx(greedy["success_rate"], abs=0.011)
    assert res["spl"] == pytest.approx(greedy["spl"], abs=0.011)
