"""The native vector env against N single envs, bit for bit, and its input checks."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import hiem_envs  # noqa: F401
from hiem_envs.envs import object_search
from hiem_envs.envs.vector import ObjectSearchVectorEnv
from tests.conftest import tiny_spec

N = 4
KWARGS: dict[str, Any] = {"scene": tiny_spec(), "resolution": 16, "max_episode_steps": 6}


def assert_same(a: Any, b: Any, where: str = "") -> None:
    """Equal values, types and dtypes, recursively (dicts, object arrays, arrays, scalars)."""
    if isinstance(a, tuple) and any(isinstance(x, dict | np.ndarray) for x in a):  # step/reset results
        assert isinstance(b, tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), f"{where}: {type(b)}"
        assert a.dtype == b.dtype and a.shape == b.shape, f"{where}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
        if a.dtype == object:
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                assert_same(x, y, f"{where}[{i}]")
        else:
            assert np.array_equal(a, b), f"{where}: {a} != {b}"
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def step_both(native: Any, sync: Any, rng: np.random.Generator, n_steps: int, where: str) -> None:
    """The same random actions into both envs, ``n_steps`` times, with identical results each time."""
    for t in range(n_steps):
        actions = rng.integers(6, size=N)
        assert_same(native.step(actions), sync.step(actions), f"{where} {t}")


def make_pair(mode: str, **kwargs: Any) -> tuple[gym.vector.VectorEnv, gym.vector.VectorEnv]:
    args = {**KWARGS, **kwargs}
    native = gym.make_vec("ObjectSearch-v0", N, vectorization_mode="vector_entry_point", autoreset_mode=mode, **args)
    sync = gym.make_vec("ObjectSearch-v0", N, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **args)
    return native, sync


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_bit_identical_to_single_envs_across_episode_ends(mode: str) -> None:
    native, sync = make_pair(mode)
    assert isinstance(native.unwrapped, ObjectSearchVectorEnv)
    assert native.metadata["autoreset_mode"] == AutoresetMode(mode)
    assert native.observation_space == sync.observation_space
    assert native.action_space == sync.action_space
    assert_same(native.reset(seed=7), sync.reset(seed=7), "reset")
    rng = np.random.default_rng(0)
    ends = terminations = truncations = 0
    for t in range(80):
        actions = rng.integers(6, size=N)
        a, b = native.step(actions), sync.step(actions)
        assert_same(a, b, f"step {t}")
        ends += int(np.sum(a[2] | a[3]))
        terminations += int(np.sum(a[2]))
        truncations += int(np.sum(a[3] & ~a[2]))
    # the comparison saw many episode ends of both kinds
    assert terminations >= 10 and truncations >= 3, (terminations, truncations)
    # reseeding mid-run, and reset options shared by all sub-envs
    opts = {"target": "plant", "start_pose": (4, 1, 0)}
    assert_same(native.reset(seed=3, options=dict(opts)), sync.reset(seed=3, options=dict(opts)), "options")
    step_both(native, sync, rng, 10, "after options, step")
    native.close()
    sync.close()


def test_disabled_autoreset_with_reset_mask() -> None:
    native, sync = make_pair("Disabled")
    assert_same(native.reset(seed=11), sync.reset(seed=11))
    rng = np.random.default_rng(1)
    masked_resets = 0
    for t in range(40):
        actions = rng.integers(6, size=N)
        a, b = native.step(actions), sync.step(actions)
        assert_same(a, b, f"step {t}")
        ended = a[2] | a[3]
        if ended.any():
            masked_resets += 1
            assert_same(
                native.reset(options={"reset_mask": ended.copy()}),
                sync.reset(options={"reset_mask": ended.copy()}),
                f"masked reset {t}",
            )
    assert masked_resets >= 5
    native.close()
    sync.close()


def test_per_sub_env_options_match_single_envs() -> None:
    native = gym.make_vec("ObjectSearch-v0", N, **KWARGS)
    singles = [gym.make("ObjectSearch-v0", **KWARGS) for _ in range(N)]
    targets = ["plant", None, "television", "plant"]
    poses = [None, (5, 6, 2), (1, 5, 2), (4, 1, 0)]
    seeds = [5, 6, None, 8]
    obs, info = native.reset(seed=seeds, options={"target": targets, "start_pose": poses})
    for i, env in enumerate(singles):
        opts = {k: v for k, v in (("target", targets[i]), ("start_pose", poses[i])) if v is not None}
        o, inf = env.reset(seed=seeds[i] if seeds[i] is not None else 99, options=opts)
        assert np.array_equal(o["segmentation"], obs["segmentation"][i]) and o["target"] == obs["target"][i]
        assert inf["pose"] == info["pose"][i] and inf["target_name"] == info["target_name"][i]
    assert info["pose"][1] == (5, 6, 2) and info["target_name"][2] == "television"
    for env in singles:
        env.close()
    native.close()


def test_registration_and_defaults() -> None:
    env = gym.make_vec("ObjectSearch-v0", 2, scene=tiny_spec(), resolution=16)
    vec = env.unwrapped
    assert isinstance(vec, ObjectSearchVectorEnv)  # make_vec's default mode is the native env
    assert vec.max_episode_steps == 500  # the registration's TimeLimit
    assert vec.num_envs == 2 and vec.get_attr("targets") == (vec.env.targets, vec.env.targets)
    env.close()
    env.close()  # twice is fine


def test_bad_arguments_fail_before_the_scene_is_built(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_build(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the scene was built before the arguments were checked")

    monkeypatch.setattr(object_search.BulletScene, "__init__", no_build)
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        gym.make_vec("ObjectSearch-v0", 0, scene=tiny_spec())
    with pytest.raises(TypeError, match="num_envs must be an int"):
        ObjectSearchVectorEnv(num_envs=2.0, scene=tiny_spec())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"num_envs=1000000000 would need .* GiB .* the largest num_envs that fits is"):
        gym.make_vec("ObjectSearch-v0", 10**9, scene=tiny_spec())
    with pytest.raises(TypeError, match=r"unknown ObjectSearch-v0 arguments \['resolutoin'\].*valid arguments"):
        gym.make_vec("ObjectSearch-v0", 2, scene=tiny_spec(), resolutoin=16)
    with pytest.raises(ValueError, match="resolution 4 is too small"):
        gym.make_vec("ObjectSearch-v0", 2, scene=tiny_spec(), resolution=4)
    with pytest.raises(ValueError, match="valid modes"):
        gym.make_vec("ObjectSearch-v0", 2, scene=tiny_spec(), autoreset_mode="sometimes")
    with pytest.raises(ValueError, match="max_episode_steps"):
        gym.make_vec("ObjectSearch-v0", 2, scene=tiny_spec(), max_episode_steps=0)


def test_bad_actions_and_options_leave_the_env_usable() -> None:
    native, sync = make_pair("NextStep")
    assert_same(native.reset(seed=2), sync.reset(seed=2))
    vec = native.unwrapped
    assert isinstance(vec, ObjectSearchVectorEnv)
    with pytest.raises(ValueError, match="valid actions"):
        native.step(np.array([0, 1, 2, 6]))
    with pytest.raises(ValueError, match="valid actions"):
        native.step(np.array([0, 1, 2]))
    before = (vec.poses, [g.bit_generator.state for g in vec.np_random])
    with pytest.raises(ValueError, match="valid targets"):
        native.reset(options={"target": ["plant", None, "sofa", "plant"]})
    with pytest.raises(ValueError, match="one entry per sub-env"):
        native.reset(options={"target": ["plant"]})
    with pytest.raises(ValueError, match="valid options"):
        native.reset(options={"goal": 3})
    assert (vec.poses, [g.bit_generator.state for g in vec.np_random]) == before
    rng = np.random.default_rng(3)
    step_both(native, sync, rng, 20, "step")
    native.close()
    sync.close()


def test_step_before_reset_raises() -> None:
    env = ObjectSearchVectorEnv(num_envs=2, scene=tiny_spec(), resolution=16)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.int64))
    env.close()
