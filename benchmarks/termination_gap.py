"""Why HIEM's termination head ends options after one step: its inputs and outputs on the agent's own states.

The authors' termination loss (``hiem_sb3.hiem.losses.head_termination_loss``) takes, at s, f = Q_h(s, sg) -
max over valid sg' of Q_h(s, sg') + xi for the running option sg: it pushes beta down by f where f >= 0 and up by -f
where f < 0. Since Q_h(s, sg) <= the max, the push down is at most xi (0.005) a state, the push up as large as the
gap. This script plays a trained HIEM on the fixed episodes (epsilon 0.1, the authors' protocol) and prints, over
the states where an option runs on: the gap max - Q_h(s, sg) against xi, and beta(s, sg), overall and split by
whether the running option is still within xi of the best (where the head should let it run) or not; then how the
play's options ended (``options``: :func:`hiem_sb3.hiem.acting.option_summary`), with ``head_same_share``, the share
of the head's ends after which the high level chose the same sub-goal again.

    python benchmarks/termination_gap.py [--agent hiem-apartment | --model path/to/model.zip] [--episodes 30]
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.save_util import load_from_zip_file

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3 import HIEM, load_pretrained, make_episodes, pretrained_info
from hiem_sb3.hiem import fused
from hiem_sb3.pretrained import plain_observation_space


def spy_on_high_level(model: HIEM) -> dict[str, th.Tensor]:
    """Keep the high level's last Q values and terminations, whichever code path (by hand or modules) acts.

    :param model: the HIEM model whose acting is watched
    :return: the dict the last ``q`` and ``beta`` are written into
    """
    seen: dict[str, th.Tensor] = {}
    by_hand, module = fused.high_heads, model.policy.high.forward

    def heads(*args: Any, **kwargs: Any) -> tuple[th.Tensor, th.Tensor]:
        q, beta = by_hand(*args, **kwargs)
        seen["q"], seen["beta"] = q.clone(), beta.clone()
        return q, beta

    def forward(*args: Any, **kwargs: Any) -> tuple[th.Tensor, th.Tensor]:
        q, beta = module(*args, **kwargs)
        seen["q"], seen["beta"] = q.clone(), beta.clone()
        return q, beta

    fused.high_heads = heads
    model.policy.high.forward = forward  # type: ignore[method-assign]
    return seen


def gaps_and_betas(model: HIEM, env: gym.Env, n_episodes: int, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """The gap max_valid Q_h - Q_h(s, sg) and beta(s, sg) at each state where an option ran into s.

    :param model: a trained HIEM
    :param env: its env (one ``ObjectSearch-v0``)
    :param n_episodes: the first fixed episodes of ``hiem-reproduce`` (seed 2021) to play
    :param epsilon: the exploration rate of the play
    """
    seen = spy_on_high_level(model)
    model.exploration_rate = epsilon
    gaps, betas = [], []
    np.random.seed(0)
    for episode in make_episodes(env, n_episodes, 2021):
        obs, _ = env.reset(options={"target": episode.target, "start_pose": episode.start_pose})
        state, start = None, True
        while True:
            running: int | None = None if state is None else int(state.subgoal[0])
            seen.clear()
            action, state = model.predict(obs, state=state, episode_start=np.array([start]), deterministic=False)
            start = False
            valid = model._last_valid[0]
            if running is not None and running >= 0 and "q" in seen and valid[running]:
                q = seen["q"][0].numpy()
                gaps.append(float(q[valid].max() - q[running]))
                betas.append(float(seen["beta"][0, running]))
            obs, _, terminated, truncated, _ = env.step(int(np.asarray(action).reshape(-1)[0]))
            if terminated or truncated:
                break
    return np.asarray(gaps), np.asarray(betas)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agent", default="hiem-apartment", help="a shipped HIEM agent (hiem_sb3.list_pretrained())")
    parser.add_argument("--model", default=None, help="a saved HIEM model.zip instead (on the apartment, 32 px)")
    parser.add_argument("--episodes", type=int, default=30, help="fixed episodes to play (default 30)")
    parser.add_argument("--epsilon", type=float, default=0.1, help="exploration rate (default 0.1, the authors')")
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.model is None:
        env = gym.make("ObjectSearch-v0", **pretrained_info(args.agent)["env_kwargs"])
        model = load_pretrained(args.agent, env=env)
    else:
        env = gym.make("ObjectSearch-v0", scene="apartment", resolution=32)
        # a run's model was trained on the vector env's per-pose pooled keys, which only speed pooling
        # up (the same inputs, bit for bit): it plays the plain env, as a shipped agent does
        data = load_from_zip_file(args.model, device="cpu")[0]
        if data is None:
            raise SystemExit(f"{args.model} holds no model data")
        saved = data["observation_space"]
        plain = plain_observation_space(saved)
        model = HIEM.load(args.model, env=env, custom_objects={"observation_space": plain})
    if not isinstance(model, HIEM):
        raise SystemExit(f"{args.model or args.agent} is a {type(model).__name__}, not a HIEM model")
    before = model._eval_options.snapshot()
    gaps, betas = gaps_and_betas(model, env, args.episodes, args.epsilon)
    options = model._eval_options.summary(since=before)
    xi = float(model.termination_margin)
    within = gaps <= xi
    print(
        json.dumps(
            {
                "states": int(gaps.size),
                "xi": xi,
                "gap_mean": float(gaps.mean()),
                "gap_median": float(np.median(gaps)),
                "share_gap_over_xi": float(np.mean(~within)),
                "beta_mean": float(betas.mean()),
                "share_beta_over_half": float(np.mean(betas > 0.5)),
                "beta_mean_gap_within_xi": float(betas[within].mean()) if within.any() else None,
                "beta_mean_gap_over_xi": float(betas[~within].mean()) if (~within).any() else None,
                "push_down_per_state": float(np.where(within, xi - gaps, 0.0).mean()),
                "push_up_per_state": float(np.where(within, 0.0, gaps - xi).mean()),
                "options": options,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
