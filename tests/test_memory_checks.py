"""Size arguments are checked against what they would cost before anything is allocated."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_envs import memory
from hiem_envs.envs import object_search
from hiem_envs.envs.object_search import ObjectSearchEnv, observation_bytes
from hiem_envs.memory import InsufficientMemoryError, check_memory, format_bytes, largest_fitting, parse_bytes
from hiem_sb3 import HIEM, OptionCritic, make_vec_env, wrap_history
from hiem_sb3.common.buffers import HIEMReplayBuffer

from .conftest import tiny_spec


def _tiny_poses() -> int:
    env = ObjectSearchEnv(scene=tiny_spec(), resolution=8)
    try:
        return env.grid.n_poses
    finally:
        env.close()


def test_parse_and_format_bytes() -> None:
    assert parse_bytes("512MiB") == 512 * 2**20
    assert parse_bytes("2GB") == 2 * 10**9
    assert parse_bytes("1000") == 1000
    assert format_bytes(40 * 2**20) == "40.0 MiB"
    with pytest.raises(ValueError, match="not a memory size"):
        parse_bytes("lots")


def test_largest_fitting_is_the_boundary() -> None:
    assert largest_fitting(lambda v: 10 * v, 1, 10**9, 1234) == 123
    assert largest_fitting(lambda v: 10 * v, 200, 10**9, 1234) is None


def test_a_bad_limit_variable_names_itself(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(memory.MEMORY_LIMIT_VARIABLE, "plenty")
    with pytest.raises(ValueError, match=memory.MEMORY_LIMIT_VARIABLE):
        check_memory(lambda n: n, {"n": 1}, "a test")


def test_the_budget_is_a_share_of_the_available_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(memory.MEMORY_LIMIT_VARIABLE, raising=False)
    monkeypatch.setattr(memory, "available_memory", lambda: 1000)
    assert memory.memory_budget() == int(1000 * memory.MEMORY_FRACTION)
    with pytest.raises(InsufficientMemoryError, match="largest n that fits is 800"):
        check_memory(lambda n: n, {"n": 801}, "a test")


def test_resolution_too_large_for_memory_is_refused_before_any_work(monkeypatch: pytest.MonkeyPatch) -> None:
    built = []
    real = object_search.BulletScene
    monkeypatch.setattr(object_search, "BulletScene", lambda *a, **k: built.append(1) or real(*a, **k))
    with pytest.raises(InsufficientMemoryError) as err:
        gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=100_000)
    text = str(err.value)
    assert "resolution=100000" in text and "TiB" in text and "the largest resolution that fits is" in text
    assert isinstance(err.value, MemoryError) and isinstance(err.value, ValueError)
    assert not built, "a pybullet scene was built for a refused resolution"
    # the process goes on: the same scene at a sane size builds and steps
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16)
    env.reset(seed=0)
    env.step(0)
    env.close()
    assert built


def test_the_largest_resolution_named_is_the_one_that_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    n = _tiny_poses()
    monkeypatch.setenv(memory.MEMORY_LIMIT_VARIABLE, str(observation_bytes(n, 24)))
    with pytest.raises(InsufficientMemoryError, match="the largest resolution that fits is 24$"):
        ObjectSearchEnv(scene=tiny_spec(), resolution=25)
    ObjectSearchEnv(scene=tiny_spec(), resolution=24).close()
    # without a cache only one frame is held: much larger images fit the same budget
    ObjectSearchEnv(scene=tiny_spec(), resolution=64, cache="none").close()


def test_replay_buffer_size_is_checked(tiny_env, monkeypatch: pytest.MonkeyPatch) -> None:
    space, actions = tiny_env.observation_space, tiny_env.action_space
    n_labels = space["target"].n
    need = HIEMReplayBuffer.memory_needed(1000, 2, 10, 4, n_labels, n_labels)
    monkeypatch.setenv(memory.MEMORY_LIMIT_VARIABLE, str(need))
    buf = HIEMReplayBuffer(1000, space, actions, n_envs=2, n_subgoals=n_labels)
    assert buf.memory_bytes() == need  # the estimate is exact
    # buffer_size counts transitions in all: 1001 keeps 500 per env as 1000 does, 1002 keeps 501
    HIEMReplayBuffer(1001, space, actions, n_envs=2, n_subgoals=n_labels)
    with pytest.raises(InsufficientMemoryError, match=r"buffer_size=1002, .*largest buffer_size that fits is 1001 "):
        HIEMReplayBuffer(1002, space, actions, n_envs=2, n_subgoals=n_labels)


@pytest.mark.parametrize("algo", [HIEM, OptionCritic])
def test_algorithm_sizes_are_checked_before_the_networks(tiny_env, algo) -> None:
    with pytest.raises(InsufficientMemoryError, match=r"buffer_size=1000000000000.*largest buffer_size that fits"):
        algo("MultiInputPolicy", tiny_env, buffer_size=10**12)
    with pytest.raises(InsufficientMemoryError, match=r"history=100000000.*largest history that fits is \d+"):
        algo("MultiInputPolicy", tiny_env, buffer_size=100, policy_kwargs={"history": 10**8})
    # the env is untouched and the algorithm builds with sane sizes
    model = algo("MultiInputPolicy", tiny_env, buffer_size=100, learning_starts=10, policy_kwargs={"net_arch": 16})
    model.learn(20)
    assert model.num_timesteps >= 20


@pytest.fixture(scope="module")
def envs_256():
    env = make_vec_env("ObjectSearch-v0", n_envs=256, seed=0, env_kwargs={"scene": tiny_spec(), "resolution": 16})
    yield env
    env.close()


@pytest.mark.parametrize(
    ("algo", "policy"), [(HIEM, "CnnPolicy"), (HIEM, "MultiInputPolicy"), (OptionCritic, "CnnPolicy")]
)
def test_buffer_size_counts_the_transitions_of_all_envs(envs_256, monkeypatch, algo, policy) -> None:
    # the check refuses anything above 1 GiB (networks included); per env, 10,000 would take 21 GB
    monkeypatch.setenv(memory.MEMORY_LIMIT_VARIABLE, "1GiB")
    model = algo(policy, envs_256, buffer_size=10_000)
    buffer = model.replay_buffer
    assert (buffer.n_envs, buffer.buffer_size) == (256, 39)  # 10,000 // 256 each: 9,984 in all, as SB3's
    assert buffer.memory_bytes() < 2**30
    assert buffer.memory_bytes() == HIEMReplayBuffer.memory_needed(10_000, 256, 10, 4, 41, buffer.n_subgoals)


def test_frame_stack_history_is_checked(tiny_env) -> None:
    with pytest.raises(InsufficientMemoryError, match=r"history=1000000000000 .*largest history that fits"):
        wrap_history(tiny_env, 10**12)
    with pytest.raises(TypeError, match="history must be an int"):
        wrap_history(tiny_env, 4.0)  # type: ignore[arg-type]
    obs, _ = wrap_history(tiny_env, 3).reset(seed=0)
    assert np.asarray(obs["segmentation"]).shape[0] == 3
