"""Hindsight relabelling of HIEM's extrinsic target in HIEMReplayBuffer, and HIEM's hit masks."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from hiem_sb3 import HIEM, make_vec_env
from hiem_sb3.common.buffers import HIEMFrame, HIEMReplayBuffer
from hiem_sb3.common.hindsight import NOT_REACHED

N_LABELS, RES, N_SUBGOALS, GAMMA = 41, 10, 37, 0.9


def _space() -> spaces.Dict:
    return spaces.Dict(
        {
            "segmentation": spaces.Box(0, N_LABELS - 1, (16, 16), np.uint8),
            "depth": spaces.Box(0.0, 10.0, (16, 16), np.float32),
            "target": spaces.Discrete(N_LABELS),
        }
    )


def _frame(code: int, target: int) -> HIEMFrame:
    depth = np.full((1, RES, RES), code, np.uint8)
    return HIEMFrame(np.zeros((1, RES, RES, N_LABELS), np.uint8), depth, np.array([target]))


def _episode(buffer: HIEMReplayBuffer, hits: list[int], target: int = 7, success: bool = False) -> None:
    for t, hit in enumerate(hits):
        done = t == len(hits) - 1
        buffer.add(
            _frame(t, target), _frame(t + 1, target), np.array([t % 6]), np.array([float(done and success)]),
            np.array([done]), [{"TimeLimit.truncated": done and not success}], subgoal=np.array([3]),
            intrinsic_reward=np.zeros(1), forced_end=np.zeros(1, bool), proxy_done=np.zeros(1, bool),
            valid=np.ones((1, N_SUBGOALS), bool), next_valid=np.ones((1, N_SUBGOALS), bool), hits=np.array([hit]),
        )  # fmt: skip


def _buffer(fraction: float) -> HIEMReplayBuffer:
    return HIEMReplayBuffer(
        100, _space(), spaces.Discrete(6), n_subgoals=N_SUBGOALS, gamma=GAMMA, target_ids=(7, 9),
        hindsight_fraction=fraction, future_fraction=1.0,
    )  # fmt: skip


def test_relabelled_rows_get_the_new_targets_reward_termination_and_return() -> None:
    buffer = _buffer(1.0)
    # the episode searches label 7 (slot 0) and times out; label 9 (slot 1) is in view at threshold after step 2
    _episode(buffer, [0, 0, 0b10, 0])
    np.testing.assert_array_equal(buffer.to_hit[:4, 0, 1], [2, 1, 0, NOT_REACHED])
    np.random.seed(0)
    batch = buffer.sample(400)
    depth_code = np.rint(batch.depth[:, -1, 0, 0].numpy() * 255).astype(int)  # the row's step t
    early = depth_code <= 2  # steps 0-2 reach label 9 later: relabelled to it
    assert set(batch.target.numpy()[early].tolist()) == {9}
    # nothing is reached after step 3: its rows take any target, uniformly, with no reward or return
    assert set(batch.target.numpy()[~early].tolist()) == {7, 9}
    np.testing.assert_allclose(batch.returns.numpy()[~early], 0.0)
    at_hit = depth_code == 2
    np.testing.assert_allclose(batch.extrinsic_rewards.numpy()[at_hit], 1.0)
    np.testing.assert_allclose(batch.dones.numpy()[at_hit], 1.0)  # terminal for label 9
    np.testing.assert_allclose(batch.returns.numpy()[early], GAMMA ** (2 - depth_code[early]), rtol=1e-6)
    np.testing.assert_allclose(batch.dones.numpy()[depth_code == 3], 0.0)  # the time-out stays non-terminal


def test_without_relabelling_the_rows_are_the_papers() -> None:
    buffer = _buffer(0.0)
    _episode(buffer, [0, 0b10, 0b01], success=True)
    np.random.seed(0)
    batch = buffer.sample(100)
    assert set(batch.target.numpy().tolist()) == {7}
    last = np.rint(batch.depth[:, -1, 0, 0].numpy() * 255).astype(int) == 2
    np.testing.assert_allclose(batch.extrinsic_rewards.numpy()[last], 1.0)
    np.testing.assert_allclose(batch.extrinsic_rewards.numpy()[~last], 0.0)


def test_relabelling_needs_the_scenes_targets() -> None:
    with pytest.raises(ValueError, match="target label ids"):
        HIEMReplayBuffer(100, _space(), spaces.Discrete(6), n_subgoals=N_SUBGOALS, hindsight_fraction=0.5)


def test_hiem_records_hits_that_match_the_env_reward() -> None:
    env = make_vec_env(
        "ObjectSearch-v0", n_envs=4, seed=0,
        env_kwargs={"scene": "studio", "resolution": 32, "pooled_resolution": 10, "max_episode_steps": 60},
    )  # fmt: skip
    model = HIEM("CnnPolicy", env, learning_starts=10**6, buffer_size=4000, hindsight_fraction=0.5, seed=0)
    model.learn(1500)
    buf = model.replay_buffer
    n = buf.pos
    own = (buf.hits[:n] >> buf.slot_of[buf.targets[:n].astype(np.int64)]) & 1
    np.testing.assert_array_equal(own.astype(np.float32), buf.rewards[:n])
    assert own.sum() > 0
