"""The replay ratio: sampled transitions per env frame, per network.

Off-policy training knobs (SB3's ``train_freq``, ``gradient_steps``, ``batch_size`` and the
number of envs) matter through one number, the replay ratio

    replay_ratio = batch_size * gradient_steps / (train_freq * n_envs)

(``train_freq`` counts VecEnv steps, each of ``n_envs`` frames). Every network of HIEM (the
high level with its termination head, Q_l^e and the proxy Q_l^i) is updated on each sampled
batch, so the ratio is per network. The authors of HIEM trained one batch of 64 every 100
frames: a ratio of 0.64. With 64 envs the same ratio is 16 batches of 64 every 25 steps.
"""

from __future__ import annotations

from fractions import Fraction
from typing import Any

#: The authors' replay ratio (one batch of 64 per 100 frames).
AUTHORS_REPLAY_RATIO = 0.64


def replay_ratio(batch_size: int, gradient_steps: int, train_freq: int, n_envs: int = 1) -> float:
    """Sampled transitions per env frame, per network.

    :param batch_size: transitions per gradient step
    :param gradient_steps: gradient steps per update
    :param train_freq: VecEnv steps between updates
    :param n_envs: envs stepped together
    """
    for name, value in (
        ("batch_size", batch_size),
        ("gradient_steps", gradient_steps),
        ("train_freq", train_freq),
        ("n_envs", n_envs),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    return batch_size * gradient_steps / (train_freq * n_envs)


def replay_ratio_kwargs(
    ratio: float, n_envs: int = 1, batch_size: int = 64, train_freq: int | None = None, max_train_freq: int = 1000
) -> dict[str, Any]:
    """``train_freq`` / ``gradient_steps`` / ``batch_size`` that give a replay ratio, for HIEM, OptionCritic or DQN.

    With ``train_freq=None`` the smallest ``train_freq`` (VecEnv steps) that gives the ratio
    exactly with whole gradient steps is chosen (up to ``max_train_freq``; else the closest).
    ``replay_ratio_kwargs(0.64)`` is the authors' one batch of 64 every 100 frames;
    ``replay_ratio_kwargs(0.64, n_envs=64)`` is 16 batches every 25 steps of 64 envs.

    :param ratio: sampled transitions per env frame, per network (> 0)
    :param n_envs: envs stepped together
    :param batch_size: transitions per gradient step
    :param train_freq: VecEnv steps between updates (None: chosen)
    :param max_train_freq: the largest ``train_freq`` tried when choosing it
    :return: ``{"train_freq", "gradient_steps", "batch_size"}``
    """
    if not ratio > 0:
        raise ValueError(f"replay ratio must be > 0, got {ratio!r}")
    replay_ratio(batch_size, 1, 1, n_envs)  # checks batch_size and n_envs
    # gradient_steps = ratio * train_freq * n_envs / batch_size
    per_step = Fraction(ratio).limit_denominator(10_000) * n_envs / batch_size
    if train_freq is None:
        exact = next((f for f in range(1, max_train_freq + 1) if (per_step * f).denominator == 1), None)
        if exact is None:
            exact = min(range(1, max_train_freq + 1), key=lambda f: abs(round(per_step * f) - per_step * f) / f)
        train_freq = exact
    gradient_steps = max(1, round(float(per_step * train_freq)))
    return {"train_freq": int(train_freq), "gradient_steps": int(gradient_steps), "batch_size": int(batch_size)}


__all__ = ["AUTHORS_REPLAY_RATIO", "replay_ratio", "replay_ratio_kwargs"]
