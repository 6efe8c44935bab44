"""The replay-ratio helpers: the knobs that give a ratio, and the ratio of given knobs."""

from __future__ import annotations

import pytest

from hiem_sb3.common.replay_ratio import AUTHORS_REPLAY_RATIO, replay_ratio, replay_ratio_kwargs


def test_authors_settings_and_their_vector_equivalents() -> None:
    assert replay_ratio(64, 1, 100) == pytest.approx(AUTHORS_REPLAY_RATIO)
    assert replay_ratio_kwargs(0.64) == {"train_freq": 100, "gradient_steps": 1, "batch_size": 64}
    assert replay_ratio_kwargs(0.64, n_envs=64) == {"train_freq": 25, "gradient_steps": 16, "batch_size": 64}
    for ratio in (0.64, 1.0, 2.0, 0.1):
        for n_envs in (1, 16, 64, 256):
            knobs = replay_ratio_kwargs(ratio, n_envs)
            got = replay_ratio(knobs["batch_size"], knobs["gradient_steps"], knobs["train_freq"], n_envs)
            assert got == pytest.approx(ratio), (ratio, n_envs, knobs)
    # a fixed train_freq: the gradient steps follow
    assert replay_ratio_kwargs(2.0, n_envs=64, train_freq=4) == {"train_freq": 4, "gradient_steps": 8, "batch_size": 64}


def test_bad_knobs() -> None:
    with pytest.raises(ValueError, match="replay ratio must be > 0"):
        replay_ratio_kwargs(0.0)
    with pytest.raises(ValueError, match="n_envs must be an int >= 1"):
        replay_ratio_kwargs(1.0, n_envs=0)
    with pytest.raises(ValueError, match="train_freq must be an int >= 1"):
        replay_ratio(64, 1, 0)
