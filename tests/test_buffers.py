"""HIEMReplayBuffer: history reconstruction from single stored frames, and memory."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import torch
from gymnasium import spaces

from hiem_sb3.common.buffers import HIEMFrame, HIEMReplayBuffer, sample_ahead

N_LABELS, RES, N_SUBGOALS = 41, 10, 37


def object_search_space(size: int = 64) -> spaces.Dict:
    return spaces.Dict(
        {
            "rgb": spaces.Box(0, 255, (size, size, 3), np.uint8),
            "segmentation": spaces.Box(0, N_LABELS - 1, (size, size), np.uint8),
            "depth": spaces.Box(0.0, 10.0, (size, size), np.float32),
            "target": spaces.Discrete(N_LABELS),
        }
    )


def frame(codes: np.ndarray) -> HIEMFrame:
    """A frame per env whose depth encodes ``codes`` (so histories can be read back)."""
    n = len(codes)
    depth = np.broadcast_to(np.asarray(codes, np.uint8)[:, None, None], (n, RES, RES)).copy()
    return HIEMFrame(np.zeros((n, RES, RES, N_LABELS), np.uint8), depth, np.full(n, 5))


def add_step(
    buffer: HIEMReplayBuffer,
    codes: list[int],
    next_codes: list[int],
    actions: list[int],
    rewards: list[float],
    done: bool,
) -> None:
    """One step of both envs (sub-goals 3 and 4), with frames encoding ``codes`` and ``next_codes``."""
    buffer.add(
        frame(np.array(codes)),
        frame(np.array(next_codes)),
        np.array(actions),
        np.array(rewards),
        np.array([done, done]),
        [{}, {}],
        subgoal=np.array([3, 4]),
        intrinsic_reward=np.zeros(2),
        forced_end=np.zeros(2, bool),
        proxy_done=np.zeros(2, bool),
        valid=np.ones((2, N_SUBGOALS), bool),
        next_valid=np.ones((2, N_SUBGOALS), bool),
    )


def fill(buffer: HIEMReplayBuffer, episode_lengths: list[int]) -> list[tuple[list[int], list[int]]]:
    """Add episodes to env 0 (env 1 mirrors with code + 100); return expected histories."""
    expected = []
    code = 1
    for length in episode_lengths:
        first = code
        history = [first] * 4
        for t in range(length):
            code += 1
            done = t == length - 1
            previous = first if t == 0 else code - 1
            add_step(buffer, [previous, 100 + previous], [code, 100 + code], [t % 6, 0], [float(done), 0.0], done)
            next_history = [*history[1:], code]
            expected.append((history, next_history))
            history = next_history
        code += 1  # the next episode's first frame
    return expected


def decode(buffer: HIEMReplayBuffer, rows: np.ndarray, env: int, key: str) -> np.ndarray:
    frames = getattr(buffer, key)[rows, env]
    return buffer.frame_depth[frames, env][..., 0, 0].astype(int)


def test_histories_are_reconstructed() -> None:
    buffer = HIEMReplayBuffer(100, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS)
    expected = fill(buffer, [2, 6, 1])
    rows = np.arange(len(expected))
    for env, offset in ((0, 0), (1, 100)):
        np.testing.assert_array_equal(decode(buffer, rows, env, "obs_frames"), [np.add(e[0], offset) for e in expected])
        np.testing.assert_array_equal(
            decode(buffer, rows, env, "next_obs_frames"), [np.add(e[1], offset) for e in expected]
        )
    batch = buffer.sample(32)
    assert batch.seg.shape == (32, 4, RES, RES, N_LABELS)
    assert batch.depth.shape == (32, 4, RES, RES) and batch.next_depth.shape == (32, 4, RES, RES)
    # the successor's history is the history shifted by one frame
    np.testing.assert_allclose(batch.next_depth[:, :3].numpy(), batch.depth[:, 1:].numpy())
    assert batch.valid.shape == (32, N_SUBGOALS) and batch.valid.dtype.is_floating_point is False


def test_buffer_size_counts_transitions_in_all() -> None:
    # as SB3's ReplayBuffer: each env keeps max(buffer_size // n_envs, 1)
    for total, n_envs, per_env in ((100, 2, 50), (101, 4, 25), (3, 8, 1)):
        buffer = HIEMReplayBuffer(total, object_search_space(), spaces.Discrete(6), n_envs=n_envs)
        assert buffer.buffer_size == per_env and buffer.rewards.shape == (per_env, n_envs)


def test_wraparound_keeps_histories_consistent() -> None:
    buffer = HIEMReplayBuffer(14, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS)
    expected = fill(buffer, [1, 1, 3, 1, 9, 2, 1, 1, 5])  # many 1-step episodes: 2 frames per step
    assert buffer.full
    rows = np.arange(7)
    newest = expected[-7:]
    order = [(buffer.pos + k) % 7 for k in range(7)]  # oldest -> newest row
    got = decode(buffer, rows, 0, "obs_frames")
    np.testing.assert_array_equal(got[order] % 256, [np.asarray(e[0]) % 256 for e in newest])


def test_memory_of_100k_transitions_under_1gb() -> None:
    buffer = HIEMReplayBuffer(100_000, object_search_space(), spaces.Discrete(6), n_subgoals=N_SUBGOALS)
    size = buffer.memory_bytes()
    print(f"HIEMReplayBuffer, 100,000 transitions, 41 labels at 10x10: {size / 1e6:.0f} MB")
    assert size <= 1_000_000_000


def test_observed_returns_are_written_when_an_episode_ends() -> None:
    buffer = HIEMReplayBuffer(
        100, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS, gamma=0.9
    )
    fill(buffer, [2, 6])  # env 0 is rewarded 1 at each episode's last step, env 1 never
    expected = [0.9, 1.0] + [0.9**k for k in range(5, -1, -1)]
    np.testing.assert_allclose(buffer.returns[:8, 0], expected, rtol=1e-6)
    np.testing.assert_array_equal(buffer.returns[:8, 1], 0.0)
    # an episode still running has no return yet (0: a lower bound for non-negative rewards)
    for t in range(3):
        add_step(buffer, [50 + t, 150 + t], [51 + t, 151 + t], [0, 0], [0.0, 0.0], False)
    np.testing.assert_array_equal(buffer.returns[8:11], 0.0)
    batch = buffer.sample(64)
    assert batch.returns.shape == (64,)
    assert set(np.round(batch.returns.numpy(), 5)) <= set(np.round(buffer.returns[:11].ravel(), 5))  # stored ones


def test_sample_ahead_draws_the_batches_of_a_loop() -> None:
    buffer = HIEMReplayBuffer(100, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS)
    fill(buffer, [2, 6, 1, 9])
    for n_batches in (0, 1, 5):
        np.random.seed(3)
        looped = [buffer.sample(8) for _ in range(n_batches)]
        after_loop = np.random.rand()
        np.random.seed(3)
        ahead = list(sample_ahead(buffer, n_batches, 8))
        # no batch is drawn past the last one: the generator ends where the loop's did
        assert np.random.rand() == after_loop
        assert len(ahead) == n_batches
        for a, b in zip(looped, ahead, strict=True):
            for key, value in a._asdict().items():
                assert torch.equal(value, getattr(b, key)), key


def _sample_in_child(queue: mp.Queue) -> None:  # type: ignore[type-arg]
    buffer = HIEMReplayBuffer(50, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS)
    fill(buffer, [3, 4])
    queue.put(len(list(sample_ahead(buffer, 3, 4))))


def test_sample_ahead_works_in_a_forked_child_after_the_parent_used_it() -> None:
    buffer = HIEMReplayBuffer(50, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS)
    fill(buffer, [3, 4])
    assert len(list(sample_ahead(buffer, 3, 4))) == 3  # the parent's sampling thread exists now
    context = mp.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_sample_in_child, args=(queue,))
    child.start()
    child.join(timeout=60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive, "sample_ahead hung in a forked child (the parent's thread is not there)"
    assert queue.get(timeout=5) == 3


def test_a_buffer_pickled_before_subgoal_channels_loads_and_samples() -> None:
    import pickle

    ids = tuple(range(1, N_SUBGOALS))
    buffer = HIEMReplayBuffer(
        100, object_search_space(), spaces.Discrete(6), n_envs=2, n_subgoals=N_SUBGOALS, subgoal_label_ids=ids
    )
    fill(buffer, [3, 5])
    assert buffer._channels
    state = dict(buffer.__dict__)
    del state["_channels"], state["subgoal_labels"]  # what an older save holds
    old = HIEMReplayBuffer.__new__(HIEMReplayBuffer)
    old.__setstate__(pickle.loads(pickle.dumps(state)))
    assert old._channels is False
    batch = old.sample(8)  # the nets gather the sub-goal channels from the frames themselves
    assert batch.seg.shape == (8, 4, RES, RES, N_LABELS) and batch.channel.shape[1] == 0
