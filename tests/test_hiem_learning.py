"""Learning tests on the real ObjectSearch-v0 "studio" preset (small, each about a minute on 2 cores)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from hiem_sb3 import HIEM, RandomPolicy, evaluate, make_episodes
from hiem_sb3 import make_vec_env as hiem_make_vec_env
from hiem_sb3.common.subgoals import label_shares

hiem_envs = pytest.importorskip("hiem_envs")
# the quickstart's task (examples/quickstart.py)
MUSIC_PLAYER: dict[str, Any] = {"scene": "studio", "targets": ["music_player"], "max_episode_steps": 200}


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


def proxy_model(seed: int) -> HIEM:
    """HIEM-low on the studio, set up so that its proxy learns to approach objects in 16k frames.

    :param seed: the seed of the envs and the model
    """
    return HIEM(
        "CnnPolicy",
        hiem_make_vec_env("ObjectSearch-v0", n_envs=8, seed=seed, env_kwargs={"scene": "studio"}),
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
        seed=seed,
    )


def test_proxy_learns_to_approach_visible_objects() -> None:
    # 8 shared envs at a replay ratio of 16. Measured over seeds 0, 1, 2, 3: approach rate 0.62, 0.53,
    # 0.68, 0.52 against random's 0.47 (one env at train_freq=2 and a learning rate of 1e-3 gave
    # 0.41-0.58). One seed's rate moves by +-0.08 with any change in float rounding (a hand-written
    # gradient step moved seed 0 from 0.58 to 0.55), so the test takes the mean of two seeds.
    rates, random_rate = [], 0.0
    for seed in (0, 1):
        model = proxy_model(seed)
        random_rate = approach_rate(model, use_proxy=False)  # the same starts for every seed
        model.learn(16_000)
        rates.append(approach_rate(model, use_proxy=True))
    print(f"approach rate in 25 steps: random {random_rate:.2f}, proxy {rates}")
    assert min(rates) > random_rate
    assert np.mean(rates) >= random_rate + 0.08


def studio_search(seed: int) -> dict[str, dict[str, Any]]:
    """The quickstart's run (examples/quickstart.py): HIEM trained for the studio's music player on 8 envs of
    200-step episodes, then random, greedy HIEM and HIEM at epsilon 0.05 on the same 30 fixed episodes.

    :param seed: training seed (the episodes are the quickstart's of seed 0)
    """
    env = hiem_make_vec_env("ObjectSearch-v0", n_envs=8, seed=seed, env_kwargs=MUSIC_PLAYER)
    model = HIEM(
        "CnnPolicy",
        env,
        learning_starts=500,
        train_freq=1,  # one batch of 64 per step of the 8 envs: replay ratio 8
        target_update_interval=1000,
        exploration_fraction=0.3,
        alpha_fraction=0.5,
        buffer_size=20_000,  # in all: 2,500 per env
        learning_rate=5e-4,
        gamma=0.9,  # the quickstart's settings for so short a run: README "What the quickstart does"
        option_end="lost",
        proxy_terminal="reached_or_lost",
        return_lower_bound=True,
        policy_kwargs={"net_arch": 128},
        seed=seed,
    )
    model.learn(32_000)
    env.close()
    assert model.alpha == 0.0  # acting with the extrinsic low level at the end
    eval_env = gym.make("ObjectSearch-v0", **MUSIC_PLAYER)
    episodes = make_episodes(eval_env, 30, seed=1)
    np.random.seed(seed)  # HIEM's epsilon-greedy draws from numpy's global generator
    results = {
        "random": evaluate(RandomPolicy(eval_env, seed=0), eval_env, episodes=episodes),
        "greedy": evaluate(model, eval_env, episodes=episodes, deterministic=True),
        # the DQN evaluation protocol (Mnih et al. 2015): epsilon 0.05 at both levels
        "epsilon 0.05": evaluate(model, eval_env, episodes=episodes, deterministic=False, exploration_rate=0.05),
    }
    eval_env.close()
    return results


def assert_finds_the_music_player(results: dict[str, dict[str, Any]]) -> None:
    """HIEM finds the music player clearly more often, and by shorter paths, than random on the same episodes."""
    random, greedy, epsilon = results["random"], results["greedy"], results["epsilon 0.05"]
    # on these episodes random scores SR 0.37, SPL 0.09; HIEM over training seeds 0, 1, 2 (and seed 0 again after
    # the by-hand gradient step changed the rounding): greedy SR 0.83, 0.67, 0.63 (0.60), SPL 0.55, 0.51, 0.31
    # (0.40); at epsilon 0.05 SR 0.97, 0.90, 0.90 (0.90)
    assert epsilon["success_rate"] >= max(0.8, random["success_rate"] + 0.4)
    assert greedy["success_rate"] >= random["success_rate"] + 0.15
    assert greedy["spl"] >= random["spl"] + 0.15


def test_hiem_finds_one_studio_target() -> None:
    # the studio's music player in 200-step episodes, the quickstart's task: random finds the television
    # from almost anywhere (SR 0.83 on 30 episodes), the music player in about a third of them
    results = studio_search(seed=0)
    print({name: {k: round(r[k], 2) for k in ("success_rate", "spl", "avg_steps")} for name, r in results.items()})
    assert_finds_the_music_player(results)
