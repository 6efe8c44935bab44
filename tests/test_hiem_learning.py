"""Learning tests on the real ObjectSearch-v0 "studio" preset (small, each about a minute on 2 cores)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from hiem_sb3 import HIEM
from hiem_sb3 import make_vec_env as hiem_make_vec_env
from hiem_sb3.common.subgoals import label_shares

hiem_envs = pytest.importorskip("hiem_envs")
TARGET = "television"


def studio(**kwargs: Any) -> gym.Env:
    return gym.make("ObjectSearch-v0", scene="studio", **kwargs)


def approach_rate(model: HIEM, use_proxy: bool, n_starts: int = 150, seed: int = 100) -> float:
    """Share of starts where acting on a visible (not yet reached) object reaches it in 25 steps.

    The sub-goal is the largest visible object; the proxy acts greedily (or uniformly at random
    for the baseline), with the same frame history as in training.
    """
    env = studio()
    rng = np.random.default_rng(seed)
    hits, tried = 0, 0
    threshold = np.broadcast_to(np.asarray(model.intrinsic_threshold, dtype=np.float32), (model.n_labels,))
    for episode in range(n_starts):
        obs, _ = env.reset(seed=seed + episode)
        shares = label_shares(obs["segmentation"][None], model.n_labels)[0]
        candidates = [k for k, label in enumerate(model.subgoal_label_ids) if 0 < shares[label] < threshold[label]]
        if not candidates:
            continue
        subgoal = max(candidates, key=lambda k: shares[model.subgoal_label_ids[k]])
        label = model.subgoal_label_ids[subgoal]
        tried += 1
        state, start = model.initial_state(1), np.array([True])
        for _ in range(model.max_option_steps):
            frame, frame_shares = model._frame({k: np.asarray(v)[None] for k, v in obs.items()})
            state = model._push(state, frame, frame_shares > 0, start)
            start = np.array([False])
            if use_proxy:
                seg, depth = model._as_tensors(state.seg, state.depth)
                channel = model.policy.subgoal_channel(seg, th.tensor([subgoal]))
                with th.no_grad():
                    action = int(model.policy.proxy(channel, depth).argmax())
            else:
                action = int(rng.integers(6))
            obs, _, terminated, truncated, _ = env.step(action)
            if label_shares(obs["segmentation"][None], model.n_labels)[0, label] >= threshold[label]:
                hits += 1
                break
            if terminated or truncated:
                break
    assert tried >= 30, "too few starts with a visible object"
    return hits / tried


def test_proxy_learns_to_approach_visible_objects() -> None:
    # 8 shared envs at a replay ratio of 16. Measured over seeds 0, 1, 2: approach rate 0.58, 0.64,
    # 0.69 against random's 0.47 (one env at train_freq=2 and a learning rate of 1e-3 gave 0.41-0.58)
    model = HIEM(
        "CnnPolicy",
        hiem_make_vec_env("ObjectSearch-v0", n_envs=8, seed=0, env_kwargs={"scene": "studio"}),
        variant="hiem-low",  # the proxy acts all the time
        # the earlier option ends and proxy exploration (issue 11): with the authors' defaults
        # (options end on 4-frame invalidity, the proxy terminal only on reach, epsilon 0.1 for the
        # proxy) the proxy approached in 0.49 of the starts after 10k steps against random's 0.47
        option_end="lost",
        proxy_terminal="reached_or_lost",
        high_exploration_rate=None,
        proxy_exploration_rate=None,
        learning_starts=500,
        train_freq=1,
        gradient_steps=2,
        batch_size=64,
        target_update_interval=1000,
        exploration_fraction=0.3,
        buffer_size=10_000,  # in all: 1,250 per env
        learning_rate=5e-4,
        policy_kwargs={"net_arch": 64},
        seed=0,
    )
    random_rate = approach_rate(model, use_proxy=False)
    model.learn(16_000)
    proxy_rate = approach_rate(model, use_proxy=True)
    print(f"approach rate in 25 steps: random {random_rate:.2f}, proxy {proxy_rate:.2f}")
    assert proxy_rate >= random_rate + 0.1


def test_hiem_finds_one_studio_target() -> None:
    # 8 envs of the shared vector env, acted for in one batch, at a replay ratio of 16 (2 batches
    # of 64 per step of 8 envs): half the updates of one env at train_freq=2, and half the time.
    # Measured over seeds 0, 1, 2 (on 30 episodes of another evaluation env): SR 0.97, 0.93, 1.00 at
    # epsilon 0.05, mean length 34, 61, 51; greedy 0.87, 0.73, 0.77 (at a learning rate of 1e-3 the
    # seeds spread from 0.73 to 1.00)
    env = hiem_make_vec_env("ObjectSearch-v0", n_envs=8, seed=0, env_kwargs={"scene": "studio", "targets": [TARGET]})
    eval_env = make_vec_env(studio, n_envs=1, seed=500, env_kwargs={"targets": [TARGET]})
    rng = np.random.default_rng(0)
    random_lengths = []
    for _ in range(30):  # the uniformly random policy, for comparison
        eval_env.reset()
        done, length = np.array([False]), 0
        while not done[0]:
            _, _, done, _ = eval_env.step(rng.integers(6, size=1))
            length += 1
        random_lengths.append(length)
    model = HIEM(
        "CnnPolicy",
        env,
        learning_starts=500,
        train_freq=1,
        gradient_steps=2,
        batch_size=64,
        target_update_interval=1000,
        exploration_fraction=0.3,
        alpha_fraction=0.5,
        buffer_size=20_000,  # in all: 2,500 per env
        learning_rate=5e-4,
        policy_kwargs={"net_arch": 128},
        seed=0,
    )
    model.learn(16_000)
    assert model.alpha == 0.0  # acting with the extrinsic low level at the end
    # Evaluation protocol: epsilon-greedy with epsilon 0.05 at both levels (termination sampled
    # from beta), the evaluation protocol of the DQN paper (Mnih et al. 2015) that HIEM's learning
    # builds on. Fully greedy HIEM can loop on this deterministic env: a greedy policy over a
    # 4-frame, 10x10 input maps aliased states to the same action forever (measured 0.93 greedy
    # vs 1.00 at epsilon 0.05 on one run, 0.80 vs 1.00 on another, 0.57-0.70 greedy earlier), so greedy is
    # printed and held to a lower bar, and the 0.9 bar is asserted under epsilon 0.05.
    greedy_rewards, greedy_lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=30, deterministic=True, return_episode_rewards=True
    )
    greedy_rate = float(np.mean(np.asarray(greedy_rewards) > 0))
    model.exploration_rate = 0.05
    rewards, lengths = evaluate_policy(
        model, eval_env, n_eval_episodes=30, deterministic=False, return_episode_rewards=True
    )
    success_rate = float(np.mean(np.asarray(rewards) > 0))
    print(
        f"HIEM success rate {success_rate:.2f} at epsilon 0.05, mean length {np.mean(lengths):.1f}; "
        f"greedy {greedy_rate:.2f}, mean length {np.mean(greedy_lengths):.1f} "
        f"(random policy: {np.mean(random_lengths):.1f})"
    )
    assert success_rate >= 0.9
    assert np.mean(lengths) < 0.75 * np.mean(random_lengths)
    assert greedy_rate >= 0.5
