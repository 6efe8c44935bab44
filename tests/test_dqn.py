"""HindsightDQN: n-step windows, relabelling, lower bounds and priorities on hand-made data; the buffer
against the acting history; the algorithm on the studio."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

import hiem_envs  # noqa: F401
from hiem_sb3 import make_vec_env
from hiem_sb3.common.buffers import HIEMFrame
from hiem_sb3.dqn import (
    HindsightDQN,
    HindsightReplayBuffer,
    HindsightSamples,
    hit_masks,
    nstep_window,
    relabel_targets,
    steps_to_first_hit,
    td_targets,
)
from hiem_sb3.dqn.buffers import NOT_REACHED

GAMMA = 0.9


def test_nstep_window_stops_at_the_target_at_an_episode_end_and_before_missing_steps() -> None:
    f, t = False, True
    hit = np.array([[f, f, t, f], [f, f, f, f], [f, f, f, f], [t, f, f, f], [f, f, f, f]])
    ended = np.array([[f, f, t, f], [f, t, f, f], [f, f, f, f], [t, f, f, f], [f, f, f, f]])
    available = np.array([[t, t, t, t], [t, t, t, t], [t, t, t, t], [t, t, t, t], [t, t, f, f]])
    returns, boot, last = nstep_window(hit, ended, available, GAMMA)
    # row 0: the target at step 2 -> reward gamma^2, no bootstrap
    # row 1: the episode ended at step 1 for another reason -> bootstrap its terminal frame, gamma^2
    # row 2: the full window -> bootstrap after 4 steps
    # row 3: reached at once -> reward 1
    # row 4: only 2 steps stored -> bootstrap after 2
    np.testing.assert_allclose(returns, [GAMMA**2, 0, 0, 1, 0])
    np.testing.assert_allclose(boot, [0, GAMMA**2, GAMMA**4, 0, GAMMA**2])
    np.testing.assert_array_equal(last, [2, 1, 3, 0, 1])


def test_nstep_window_of_one_step_is_one_step_td() -> None:
    returns, boot, last = nstep_window(np.array([[True], [False]]), np.array([[True], [False]]), np.ones((2, 1)), 0.99)
    np.testing.assert_allclose(returns, [1.0, 0.0])
    np.testing.assert_allclose(boot, [0.0, 0.99])
    np.testing.assert_array_equal(last, [0, 0])


def test_nstep_window_refuses_a_window_without_its_first_step() -> None:
    with pytest.raises(ValueError, match="first step"):
        nstep_window(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[False, True]]), 0.9)


def test_steps_to_first_hit_counts_down_to_each_targets_next_success() -> None:
    # 5 steps, 3 targets: target 0 reached at step 1 and 4, target 2 at step 3, target 1 never
    hits = np.array([0, 0b001, 0, 0b100, 0b001])
    out = steps_to_first_hit(hits, 3)
    np.testing.assert_array_equal(out[:, 0], [1, 0, 2, 1, 0])
    np.testing.assert_array_equal(out[:, 1], [NOT_REACHED] * 5)
    np.testing.assert_array_equal(out[:, 2], [3, 2, 1, 0, NOT_REACHED])


def test_relabel_targets_keeps_the_rest_and_picks_reached_targets_for_future() -> None:
    rng = np.random.default_rng(0)
    targets = np.zeros(4000, dtype=np.int64)
    reached = np.zeros((4000, 5), dtype=bool)
    reached[:, 3] = True  # only target 3 was reached later
    out = relabel_targets(targets, reached, fraction=0.5, future_fraction=1.0, rng=rng)
    changed = out != 0
    assert 0.45 < changed.mean() < 0.55
    assert set(out[changed].tolist()) == {3}
    assert relabel_targets(targets, reached, 0.0, 1.0, rng).tolist() == targets.tolist()
    uniform = relabel_targets(targets, np.zeros_like(reached), fraction=1.0, future_fraction=1.0, rng=rng)
    assert set(uniform.tolist()) == {0, 1, 2, 3, 4}  # nothing reached: any target


def test_hit_masks_apply_each_targets_threshold() -> None:
    shares = np.zeros((2, 6), dtype=np.float32)
    shares[0, 2], shares[0, 5] = 0.06, 0.01
    shares[1, 5] = 0.2
    masks = hit_masks(shares, np.array([2, 5]), np.array([0.05, 0.1]))
    assert masks.tolist() == [0b01, 0b10]


def _samples(returns: list[float], boot: list[float], lower: list[float]) -> HindsightSamples:
    b = len(returns)
    z = th.zeros(b, 1)
    return HindsightSamples(
        z, z, th.zeros(b, dtype=th.long), th.zeros(b, dtype=th.long), z, z,
        th.tensor(returns), th.tensor(boot), th.tensor(lower), th.ones(b), np.arange(b),
    )  # fmt: skip


def test_td_targets_are_double_dqn_and_raised_to_the_observed_return() -> None:
    samples = _samples([0.0, 1.0, 0.0], [0.81, 0.0, 0.9], [0.5, 1.0, 0.0])
    online = th.tensor([[0.1, 0.9], [0.3, 0.2], [0.7, 0.1]])
    target = th.tensor([[0.4, 0.2], [5.0, 5.0], [0.3, 0.6]])
    # double DQN: the online argmax (1, 0, 0) valued by the target net
    plain = td_targets(samples, online, target, lower_bound=False)
    np.testing.assert_allclose(plain.numpy(), [0.81 * 0.2, 1.0, 0.9 * 0.3], rtol=1e-6)
    bounded = td_targets(samples, online, target, lower_bound=True)
    np.testing.assert_allclose(bounded.numpy(), [0.5, 1.0, 0.9 * 0.3], rtol=1e-6)


# --------------------------------------------------------------------------- the buffer
R, L = 2, 3  # tiny frames: 2 x 2 cells, 3 labels


def _space() -> gym.spaces.Dict:
    return gym.spaces.Dict(
        {
            "segmentation": gym.spaces.Box(0, L - 1, (4, 4), np.uint8),
            "depth": gym.spaces.Box(0, 10, (4, 4), np.float32),
            "target": gym.spaces.Discrete(L),
        }
    )


def _frame(values: list[int], target: int = 1) -> HIEMFrame:
    n = len(values)
    seg = np.array(values, dtype=np.uint8)[:, None, None, None] * np.ones((n, R, R, L), np.uint8)
    return HIEMFrame(seg, seg[..., 0].copy(), np.full(n, target))


def _buffer(**kwargs: object) -> HindsightReplayBuffer:
    return HindsightReplayBuffer(
        100, _space(), gym.spaces.Discrete(6), "cpu", n_envs=1, resolution=R, history=3, target_ids=(1, 2),
        gamma=GAMMA, seed=0, **kwargs,  # type: ignore[arg-type]
    )  # fmt: skip


def test_buffer_stacks_clip_at_the_episode_start_and_bootstrap_from_the_terminal_frame() -> None:
    buf = _buffer(n_steps=3)
    # one episode of 4 steps with frames 10, 11, 12, 13 and terminal frame 14; target 1 (slot 0) at the end
    for t in range(4):
        done = t == 3
        buf.add(_frame([10 + t]), _frame([14 if done else 11 + t]), np.array([t]), np.zeros(1), np.array([done]),
                [{}], hits=np.array([0b01 if done else 0]))  # fmt: skip
    seg, _ = buf.stacks(np.array([0, 1, 3]), np.zeros(3, dtype=np.int64), buf.offsets[[0, 1, 3], 0])
    assert seg[:, :, 0].tolist() == [[10, 10, 10], [10, 10, 11], [11, 12, 13]]
    np.testing.assert_array_equal(buf.to_hit[:4, 0, 0], [3, 2, 1, 0])
    np.testing.assert_array_equal(buf.to_hit[:4, 0, 1], [NOT_REACHED] * 4)
    buf.hindsight_fraction = 0.0
    buf.rng = np.random.default_rng(1)
    s = buf.sample(64)
    rows = s.indices
    # every row's window reaches the target within 3 steps except row 0 (4 steps away)
    expected_return = np.where(rows == 0, 0.0, GAMMA ** (3 - rows))
    np.testing.assert_allclose(s.returns.numpy(), expected_return, rtol=1e-6)
    np.testing.assert_allclose(s.boot_discounts.numpy(), np.where(rows == 0, GAMMA**3, 0.0), rtol=1e-6)
    np.testing.assert_allclose(s.lower_bounds.numpy(), GAMMA ** (3 - rows), rtol=1e-6)
    # row 0 bootstraps from the stack ending at frame 13 (after 3 steps)
    boot = s.boot_seg.numpy()[rows == 0][0, :, 0, 0, 0] * 255
    np.testing.assert_allclose(boot, [11, 12, 13], atol=1e-3)


def test_buffer_relabels_to_the_target_the_episode_reached() -> None:
    buf = _buffer(n_steps=1, hindsight_fraction=1.0, future_fraction=1.0)
    # the episode looks for label 1 (slot 0) and ends by time-out; label 2 (slot 1) is seen at step 1
    for t in range(3):
        done = t == 2
        buf.add(_frame([t]), _frame([t + 1]), np.array([0]), np.zeros(1), np.array([done]), [{}],
                hits=np.array([0b10 if t == 1 else 0]))  # fmt: skip
    s = buf.sample(200)
    rows = s.indices
    early = rows < 2  # rows 0 and 1 reach label 2 later: relabelled to it
    assert set(s.target.numpy()[early].tolist()) == {2}
    np.testing.assert_allclose(s.returns.numpy()[rows == 1], 1.0)
    np.testing.assert_allclose(s.lower_bounds.numpy()[rows == 0], GAMMA)


def test_buffer_never_samples_the_newest_step_before_its_next_frame_is_known() -> None:
    buf = _buffer(n_steps=4)
    for t in range(3):
        buf.add(_frame([t]), _frame([t + 1]), np.array([0]), np.zeros(1), np.array([False]), [{}], hits=np.zeros(1))
    s = buf.sample(300)
    assert set(s.indices.tolist()) == {0, 1}
    # row 1's window holds only itself (row 2 is the newest, its next frame unknown)
    np.testing.assert_allclose(s.boot_discounts.numpy()[s.indices == 1], GAMMA)
    np.testing.assert_allclose(s.boot_discounts.numpy()[s.indices == 0], GAMMA**2)


def test_prioritised_replay_favours_large_errors_and_weights_them_down() -> None:
    buf = _buffer(n_steps=1, prioritized=True, priority_alpha=1.0, priority_beta=1.0)
    for t in range(5):
        buf.add(_frame([t]), _frame([t + 1]), np.array([0]), np.zeros(1), np.array([t == 4]), [{}], hits=np.zeros(1))
    # TD error 4 on row 0, 1 elsewhere: row 0 has priority 4.001 of 8.005 (the 1e-3 floor added), half the
    # draws against a fifth when uniform, so every batch also holds the other rows
    buf.update_priorities(np.arange(5), np.array([4.0, 1.0, 1.0, 1.0, 1.0]))
    s = buf.sample(1000)
    first = s.indices == 0
    assert 0.44 < first.mean() < 0.56
    assert set(s.indices[~first].tolist()) == {1, 2, 3, 4}
    # importance weights (N P(i))^-beta over their maximum: priority 1.001 / 4.001 on row 0, 1 elsewhere
    w = s.weights.numpy()
    np.testing.assert_allclose(w[first], 1.001 / 4.001, rtol=1e-5)
    np.testing.assert_allclose(w[~first], 1.0, rtol=1e-5)


# --------------------------------------------------------------------------- the algorithm
def _studio_env(n_envs: int = 4) -> object:
    return make_vec_env(
        "ObjectSearch-v0", n_envs=n_envs, seed=0,
        env_kwargs={"scene": "studio", "resolution": 32, "pooled_resolution": 10, "max_episode_steps": 60},
    )  # fmt: skip


def test_the_hit_mask_of_the_episode_target_is_the_env_reward() -> None:
    env = _studio_env()
    model = HindsightDQN("CnnPolicy", env, learning_starts=10**6, buffer_size=4000, seed=0)
    buf = model.replay_buffer
    # the buffer keeps no rewards (the hit bits carry them): record the env's reward of every stored row
    rewards = np.full((buf.buffer_size, buf.n_envs), np.nan)
    add = buf.add

    def recording_add(*args: object, **kwargs: object) -> None:
        rewards[buf.pos] = np.asarray(args[3]).reshape(buf.n_envs)
        add(*args, **kwargs)  # type: ignore[arg-type]

    buf.add = recording_add  # type: ignore[method-assign]
    model.learn(2000)
    n = buf.size()
    assert not buf.full and not np.isnan(rewards[:n]).any()
    own = (buf.hits[:n] >> buf.target_slots[:n]) & 1
    # row by row, the hit bit of the episode's own target is the env's reward
    np.testing.assert_array_equal(own.astype(np.float64), rewards[:n])
    assert own.sum() > 0
    assert not ((own == 1) & ~buf.dones[:n]).any()  # and a hit ends the episode


def test_hindsight_relabelling_refuses_an_env_without_target_labels() -> None:
    class NoTargets(gym.Wrapper):
        @property
        def targets(self) -> tuple[int, ...]:
            return ()

    env = NoTargets(gym.make("ObjectSearch-v0", scene="studio", resolution=32))
    with pytest.raises(ValueError, match="target labels"):
        HindsightDQN("CnnPolicy", env)
    env.reset(seed=0)  # the env still works
    env.step(0)


@pytest.mark.parametrize("kwargs", [{"n_steps": 0}, {"hindsight_fraction": 1.5}, {"loss": "l1"}, {"batch_size": 0}])
def test_bad_arguments_are_refused_before_any_work(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        HindsightDQN("CnnPolicy", _studio_env(1), **kwargs)  # type: ignore[arg-type]


def test_save_load_predict_round_trip(tmp_path: object) -> None:
    env = _studio_env(2)
    model = HindsightDQN("CnnPolicy", env, learning_starts=100, buffer_size=2000, gradient_steps=1, seed=0)
    model.learn(400)
    path = f"{tmp_path}/dqn.zip"
    model.save(path)
    loaded = HindsightDQN.load(path, env=env)
    saved, restored = model.policy.state_dict(), loaded.policy.state_dict()
    assert saved.keys() == restored.keys()
    for key, tensor in saved.items():
        assert th.equal(tensor, restored[key]), key
    # 100 steps of random play: both models see the same frame histories and give the same values
    rng = np.random.default_rng(0)
    obs, starts = env.reset(), np.ones(2, dtype=bool)
    state_a = state_b = None
    q_a, q_b, acts_a, acts_b = [], [], [], []
    for _ in range(100):
        a, state_a = model.predict(obs, state_a, starts, deterministic=True)
        b, state_b = loaded.predict(obs, state_b, starts, deterministic=True)
        acts_a.append(a)
        acts_b.append(b)
        target = th.as_tensor(obs["target"])
        with th.no_grad():
            q_a.append(model.policy.q_net(*model._as_tensors(state_a.seg, state_a.depth), target))
            q_b.append(loaded.policy.q_net(*loaded._as_tensors(state_b.seg, state_b.depth), target))
        obs, _, starts, _ = env.step(rng.integers(6, size=2))
    assert state_a.seg.shape == (2, 4, 10, 10, loaded.n_labels)
    np.testing.assert_array_equal(np.concatenate(acts_a), np.concatenate(acts_b))
    q_a_all, q_b_all = th.cat(q_a).numpy(), th.cat(q_b).numpy()
    np.testing.assert_array_equal(q_a_all, q_b_all)
    assert np.ptp(q_a_all, axis=0).min() > 0  # the values depend on the observation
