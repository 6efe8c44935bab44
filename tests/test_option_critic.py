"""OptionCritic baseline: losses on hand-made tensors, acting, save/load, VecEnv, logging, learning."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import KVWriter, Logger

from hiem_sb3.option_critic import OptionCritic, OptionCriticPolicy, OptionCriticState
from hiem_sb3.option_critic.option_critic import critic_target, intra_option_policy_loss, termination_loss

from .conftest import tiny_spec


def tiny(max_episode_steps: int = 500) -> gym.Env:
    return gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, max_episode_steps=max_episode_steps)


def small_model(env: Any = None, **kwargs: Any) -> OptionCritic:
    settings: dict[str, Any] = {
        "learning_starts": 50,
        "batch_size": 16,
        "train_freq": 4,
        "target_update_interval": 100,
        "policy_kwargs": {"net_arch": 32},
        "seed": 0,
    }
    settings.update(kwargs)
    return OptionCritic("CnnPolicy", env if env is not None else tiny(20), **settings)


# ---------------------------------------------------------------- hand-made tensors
def test_critic_target_for_beta_zero_and_one() -> None:
    q_next = th.tensor([[1.0, 5.0, 2.0], [3.0, 0.0, -1.0]])
    options = th.tensor([0, 2])
    rewards = th.tensor([0.5, 1.0])
    dones = th.tensor([0.0, 0.0])
    # beta' = 0: bootstrap on the running option, Q'(s', w)
    kept = critic_target(q_next, th.zeros(2, 3), options, rewards, dones, gamma=0.9)
    assert th.allclose(kept, th.tensor([0.5 + 0.9 * 1.0, 1.0 + 0.9 * -1.0]))
    # beta' = 1: bootstrap on the best option, max Q'(s', .)
    switched = critic_target(q_next, th.ones(2, 3), options, rewards, dones, gamma=0.9)
    assert th.allclose(switched, th.tensor([0.5 + 0.9 * 5.0, 1.0 + 0.9 * 3.0]))
    # in between: the mixture; terminal transitions: the reward only
    half = critic_target(q_next, th.full((2, 3), 0.5), options, rewards, th.tensor([0.0, 1.0]), gamma=0.9)
    assert th.allclose(half, th.tensor([0.5 + 0.9 * 3.0, 1.0]))


def test_termination_gradient_sign() -> None:
    logits = th.zeros(2, 2, requires_grad=True)
    q_next = th.tensor([[2.0, 1.0], [2.0, 1.0]])
    options = th.tensor([0, 1])  # row 0 runs the best option, row 1 one worth 1 less than V
    loss = termination_loss(th.sigmoid(logits), q_next, options, th.zeros(2), xi=0.01)
    loss.backward()
    assert logits.grad is not None
    assert logits.grad[0, 0] > 0  # descent lowers beta: keep the best option
    assert logits.grad[1, 1] < 0  # descent raises beta: leave the worse option
    assert logits.grad[0, 1] == 0 and logits.grad[1, 0] == 0  # only the running option's beta
    # value: mean of beta * (Q(s', w) - V(s') + xi) = mean(0.5 * 0.01, 0.5 * -0.99)
    assert math.isclose(loss.item(), (0.5 * 0.01 + 0.5 * -0.99) / 2, rel_tol=1e-5)
    # no gradient through Q, none where the episode ended
    q_grad = q_next.clone().requires_grad_(True)
    termination_loss(th.sigmoid(logits), q_grad, options, th.zeros(2), xi=0.01).backward()
    assert q_grad.grad is None
    assert termination_loss(th.sigmoid(logits), q_next, options, th.ones(2), xi=0.01).item() == 0.0


def test_entropy_term() -> None:
    options, actions, zero_adv = th.tensor([1]), th.tensor([0]), th.zeros(1)
    uniform = th.zeros(1, 2, 6)
    loss, entropy = intra_option_policy_loss(uniform, options, actions, zero_adv, entropy_coef=0.01)
    assert math.isclose(float(entropy), math.log(6), rel_tol=1e-6)
    assert math.isclose(float(loss), -0.01 * math.log(6), rel_tol=1e-6)
    # with zero advantage a descent step on a peaked policy raises its entropy
    peaked = th.tensor([[[0.0] * 6, [4.0, 0, 0, 0, 0, 0]]], requires_grad=True)
    loss, before = intra_option_policy_loss(peaked, options, actions, zero_adv, entropy_coef=0.01)
    loss.backward()
    assert peaked.grad is not None and th.all(peaked.grad[0, 0] == 0)  # other options untouched
    stepped = (peaked - 10.0 * peaked.grad).detach()
    _, after = intra_option_policy_loss(stepped, options, actions, zero_adv, entropy_coef=0.01)
    assert after > before
    # policy-gradient part: positive advantage raises log pi(a | s, w)
    logits = th.zeros(1, 2, 6, requires_grad=True)
    loss, _ = intra_option_policy_loss(logits, options, actions, th.ones(1), entropy_coef=0.0)
    loss.backward()
    assert logits.grad is not None and logits.grad[0, 1, 0] < 0 and th.all(logits.grad[0, 1, 1:] > 0)


# ---------------------------------------------------------------------- acting
def _set_heads(model: OptionCritic, beta_bias: float, best_option: int) -> None:
    net = model.policy.net
    with th.no_grad():
        net.body.term_head.weight.zero_()
        net.body.term_head.bias.fill_(beta_bias)
        net.q_head.weight.zero_()
        net.q_head.bias.fill_(0.0)
        net.q_head.bias[best_option] = 1.0


def test_option_persists_until_it_terminates() -> None:
    env = tiny()
    model = small_model(env, exploration_initial_eps=1.0)  # any new choice would be random
    _set_heads(model, beta_bias=-50.0, best_option=2)  # beta ~ 0
    obs, _ = env.reset(seed=3)
    state = model.initial_state(1)._replace(option=np.array([0]))
    for _ in range(15):
        action, state = model.predict(obs, state, episode_start=np.array([False]), deterministic=False)
        assert state.option[0] == 0
        obs, _, terminated, truncated, _ = env.step(int(action))
        if terminated or truncated:
            obs, _ = env.reset(seed=4)
            state = state._replace(option=np.array([0]))
    assert state.option_steps[0] > 1
    # beta ~ 1: the option ends at once and the greedy one (2) is picked
    _set_heads(model, beta_bias=50.0, best_option=2)
    _, state = model.predict(obs, state, episode_start=np.array([False]), deterministic=True)
    assert state.option[0] == 2 and state.option_steps[0] == 1
    # an episode start drops the running option
    _set_heads(model, beta_bias=-50.0, best_option=3)
    _, state = model.predict(obs, state, episode_start=np.array([True]), deterministic=True)
    assert state.option[0] == 3


def test_bad_arguments() -> None:
    env = tiny()
    with pytest.raises(ValueError, match="n_options"):
        OptionCritic("CnnPolicy", env, n_options=0)
    with pytest.raises(ValueError, match="exploration_final_eps"):
        OptionCritic("CnnPolicy", env, exploration_final_eps=1.5)
    with pytest.raises(ValueError, match="segmentation"):
        OptionCritic("CnnPolicy", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="dict observation"):
        small_model(env).predict(np.zeros(4))  # type: ignore[arg-type]


def test_save_load_identical(tmp_path: Path) -> None:
    env = tiny(20)
    model = small_model(env, n_options=3)
    model.learn(300)
    path = tmp_path / "oc.zip"
    model.save(path)
    loaded = OptionCritic.load(path, env=env)
    assert isinstance(loaded.policy, OptionCriticPolicy) and loaded.n_options == 3
    for (key, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), key  # online and target nets
    assert any(k.startswith("net_target.") for k in loaded.policy.state_dict())
    saved_opt, loaded_opt = model.policy.optimizer.state_dict(), loaded.policy.optimizer.state_dict()
    assert saved_opt["state"] and saved_opt["state"].keys() == loaded_opt["state"].keys()
    for k, v in saved_opt["state"].items():
        assert th.equal(v["square_avg"], loaded_opt["state"][k]["square_avg"])
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        s1: OptionCriticState | None = None
        s2: OptionCriticState | None = None
        for _ in range(6):
            a1, s1 = model.predict(obs, s1, deterministic=True)
            a2, s2 = loaded.predict(obs, s2, deterministic=True)
            assert a1 == a2 and s1.option[0] == s2.option[0]
            obs, _, terminated, truncated, _ = env.step(int(a1))
            if terminated or truncated:
                break
    loaded.learn(100, reset_num_timesteps=False)  # keeps training


def test_vec_env_two_envs() -> None:
    vec_env = make_vec_env(lambda: tiny(20), n_envs=2, seed=0)
    model = small_model(vec_env)
    model.learn(200)
    assert model.replay_buffer.pos > 0 and model.num_timesteps >= 200
    obs = vec_env.reset()
    actions, state = model.predict(obs, deterministic=False)  # type: ignore[arg-type]
    assert actions.shape == (2,) and state.option.shape == (2,) and np.all(state.option >= 0)
    np.random.seed(0)  # the options' epsilon-greedy draws from numpy's global generator
    rewards, lengths = evaluate_policy(
        model,  # type: ignore[arg-type]
        vec_env,
        n_eval_episodes=4,
        deterministic=False,
        return_episode_rewards=True,
    )
    # reward 1 on success, which ends the episode; a failure runs to the 20-step limit (measured: 3 of 4 found)
    assert len(rewards) == 4 and set(rewards) <= {0.0, 1.0} and sum(rewards) >= 1  # type: ignore[arg-type]
    assert all(r == 1.0 or n == 20 for r, n in zip(rewards, lengths, strict=True))  # type: ignore[arg-type]


class CapturingWriter(KVWriter):
    def __init__(self) -> None:
        self.records: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.records.update(key_values)


def test_logging() -> None:
    model = small_model()
    writer = CapturingWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    model.learn(300, log_interval=1)
    for key in (
        "train/critic_loss",
        "train/termination_loss",
        "train/policy_loss",
        "train/entropy",
        "rollout/exploration_rate",
        "rollout/option_length_mean",
    ):
        assert key in writer.records, key
    freqs = [v for k, v in writer.records.items() if k.startswith("options/")]
    assert len(freqs) == 4 and math.isclose(sum(freqs), 1.0, rel_tol=1e-6)
    assert writer.records["rollout/option_length_mean"] >= 1.0


# -------------------------------------------------------------------- learning
EVAL_STEPS = 3  # every start of the tiny room is at most 3 actions from a goal pose


def success_rate(act: Any, seeds: range = range(1000, 1100)) -> float:
    env = tiny(EVAL_STEPS)
    successes = 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        state, start = None, True
        while True:
            action, state = act(obs, state, np.array([start]))
            start = False
            obs, _, terminated, truncated, _ = env.step(int(action))
            if terminated or truncated:
                successes += int(terminated)
                break
    return successes / len(seeds)


def test_learns_on_tiny_room() -> None:
    rng = np.random.default_rng(0)
    random_rate = success_rate(lambda obs, state, start: (rng.integers(6), None))
    model = OptionCritic(
        "CnnPolicy",
        tiny(6),
        learning_starts=500,
        target_update_interval=500,
        exploration_fraction=0.3,
        learning_rate=1e-3,
        gamma=0.9,
        policy_kwargs={"net_arch": 64},
        seed=0,
    )
    model.learn(4000)
    rate = success_rate(lambda obs, state, start: model.predict(obs, state, start, deterministic=True))
    print(f"success within {EVAL_STEPS} steps: random {random_rate:.2f}, OptionCritic {rate:.2f}")
    assert random_rate < 0.5
    assert rate >= 0.7 and rate >= random_rate + 0.3
