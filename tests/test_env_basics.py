"""Registration, spaces, checkers, determinism, actions, collisions, success."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import hiem_envs
from hiem_envs.envs.object_search import DEFAULT_RESOLUTION
from hiem_envs.grid import HEADINGS
from hiem_envs.scenes.catalogue import LABEL_IDS, LABELS, OBJECT_LABELS

from .conftest import tiny_spec


def test_registered_with_time_limit():
    spec = gym.spec("ObjectSearch-v0")
    assert spec.entry_point == "hiem_envs.envs.object_search:ObjectSearchEnv"
    assert spec.max_episode_steps == 500


def test_default_make_needs_no_argument():
    env = gym.make("ObjectSearch-v0")
    try:
        base = env.unwrapped
        assert base.spec_scene.name == "apartment"
        assert len(base.spec_scene.rooms) >= 3 and len(base.targets) >= 6
        obs, info = env.reset(seed=1)
        assert env.observation_space.contains(obs)
        assert info["target_name"] in [LABELS[t] for t in base.targets]
    finally:
        env.close()


def test_catalogue():
    assert len(OBJECT_LABELS) >= 30
    assert LABELS[0] == "nothing"
    # ids are part of the contract: they must not move between releases
    assert (LABEL_IDS["wall"], LABEL_IDS["sofa"], LABEL_IDS["television"], LABEL_IDS["fireplace"]) == (1, 5, 6, 40)
    assert set(hiem_envs.SUBGOAL_LABEL_IDS) == {LABEL_IDS[n] for n in OBJECT_LABELS}
    assert not set(hiem_envs.SUBGOAL_LABEL_IDS) & {LABEL_IDS[n] for n in hiem_envs.STRUCTURAL_LABELS}


def test_checkers_pass(studio_env):
    gym_check_env(studio_env.unwrapped, skip_render_check=True)
    with pytest.warns(UserWarning):  # SB3 warns that 2-D image keys need a custom extractor
        sb3_check_env(studio_env.unwrapped)


def test_observation_contents(studio_env):
    obs, _ = studio_env.reset(seed=3)
    assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (DEFAULT_RESOLUTION, DEFAULT_RESOLUTION, 3)
    assert obs["segmentation"].dtype == np.uint8 and obs["segmentation"].max() < hiem_envs.N_LABELS
    assert obs["depth"].dtype == np.float32
    assert 0.05 < obs["depth"].min() and obs["depth"].max() <= 10.0
    # the floor is in the lower half of every view, the labels say so
    assert (obs["segmentation"][-1] == LABEL_IDS["floor"]).mean() > 0.3 or obs["depth"][-1].mean() < 1.0
    # depth agrees with the segmentation: the floor's lowest row is closer than the view's centre
    assert obs["depth"][-1].mean() <= obs["depth"][16].max()


def _rollout(env, seed, n=60):
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    env.action_space.seed(seed)
    for _ in range(n):
        obs, _, term, trunc, _ = env.step(env.action_space.sample())
        frames.append(obs)
        if term or trunc:
            frames.append(env.reset()[0])
    return frames


def _digest(frames) -> str:
    import hashlib

    h = hashlib.sha256()
    for f in frames:
        for k in ("rgb", "segmentation", "depth"):
            h.update(np.ascontiguousarray(f[k]).tobytes())
        h.update(str(int(f["target"])).encode())
    return h.hexdigest()


def test_same_seed_same_observations(studio_env):
    a, b = _rollout(studio_env, 7), _rollout(studio_env, 7)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(_rollout(studio_env, 8))


def test_same_seed_same_observations_in_another_process(studio_env):
    code = (
        "import gymnasium as gym, hiem_envs, sys; sys.path.insert(0, '.');"
        "from tests.test_env_basics import _rollout, _digest;"
        "e = gym.make('ObjectSearch-v0', scene='studio'); print(_digest(_rollout(e, 7)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == _digest(_rollout(studio_env, 7))


def _free_pose_with_free_neighbours(base):
    grid = base.grid
    for x, y in grid.cells:
        if all(grid.index_of(x + dx, y + dy, 0) >= 0 for dx, dy in HEADINGS):
            for h in range(4):
                idx = grid.index_of(int(x), int(y), h)
                if all(base.distances[base.targets[0]][grid.next_pose[idx, a]] > 0 for a in range(6)):
                    if base.distances[base.targets[0]][idx] > 0:
                        return int(x), int(y), h
    raise AssertionError("no open pose")


@pytest.mark.parametrize("heading", [0, 1, 2, 3])
def test_action_geometry(studio_env, heading):
    base = studio_env.unwrapped
    x, y, _ = _free_pose_with_free_neighbours(base)
    start = (x, y, heading)
    if base.distances[base.targets[0]][base.grid.index_of(*start)] <= 0:
        pytest.skip("start is a goal pose at this heading")
    fx, fy = HEADINGS[heading]
    lx, ly = HEADINGS[(heading + 1) % 4]
    expected = [
        (x + fx, y + fy, heading),
        (x - fx, y - fy, heading),
        (x + lx, y + ly, heading),
        (x - lx, y - ly, heading),
        (x, y, (heading + 1) % 4),
        (x, y, (heading - 1) % 4),
    ]
    for action, want in enumerate(expected):
        studio_env.reset(options={"target": base.targets[0], "start_pose": start})
        _, _, _, _, info = studio_env.step(action)
        assert info["pose"] == want, (action, start)
        assert not info["collided"]


def test_blocked_move_keeps_pose_and_says_so(tiny_env):
    base = tiny_env.unwrapped
    grid = base.grid
    # the westmost free cell, facing west: forward runs into the wall
    x = int(grid.cells[:, 0].min())
    y = int(grid.cells[grid.cells[:, 0] == x][0, 1])
    tiny_env.reset(options={"target": "television", "start_pose": (x, y, 2)})
    _, reward, terminated, _, info = tiny_env.step(0)
    assert info["pose"] == (x, y, 2) and info["collided"] and reward == 0 and not terminated
    _, _, _, _, info = tiny_env.step(1)  # backward is free
    assert info["pose"] == (x + 1, y, 2) and not info["collided"]
    _, _, _, _, info = tiny_env.step(4)  # turns never collide
    assert not info["collided"]


def test_success_follows_the_threshold(studio_env):
    base = studio_env.unwrapped
    target = LABEL_IDS["television"]
    threshold = base.thresholds[target]
    obs, info = studio_env.reset(seed=0, options={"target": "television"})
    while True:  # walk the shortest path; check the goal test against the images themselves
        share = float((obs["segmentation"] == target).mean())
        assert info["is_success"] == (share >= threshold)
        if info["is_success"]:
            break
        obs, reward, terminated, truncated, info = studio_env.step(base.optimal_actions()[0])
        assert reward == (1.0 if terminated else 0.0)
    assert terminated and reward == 1.0 and info["shortest_path_length"] == 0


def test_explicit_threshold_without_goal_poses_is_refused():
    with pytest.raises(ValueError, match="television.*no goal pose"):
        gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, success_threshold=0.99)


def test_per_label_threshold_dict(tiny_env):
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, success_threshold={"television": 0.2})
    try:
        base = env.unwrapped
        tv = LABEL_IDS["television"]
        assert base.thresholds[tv] == pytest.approx(0.2)
        goals = base.goal_masks[tv]
        assert np.array_equal(goals, base.table.areas[:, tv] >= np.float32(0.2))
        assert goals.sum() < tiny_env.unwrapped.goal_masks[tv].sum()
    finally:
        env.close()


def test_render_rgb_array():
    env = gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
        frame = env.render()
        assert np.array_equal(frame, obs["rgb"])
    finally:
        env.close()


def test_info_survives_vecenv_autoreset():
    from stable_baselines3.common.env_util import make_vec_env

    vec = make_vec_env("ObjectSearch-v0", n_envs=1, env_kwargs={"scene": tiny_spec(), "resolution": 16})
    try:
        vec.reset()
        base = vec.envs[0].unwrapped
        for _ in range(500):
            act = base.optimal_actions()[0]
            _, _, dones, infos = vec.step(np.array([act]))
            if dones[0]:
                break
        assert dones[0] and infos[0]["is_success"] and "terminal_observation" in infos[0]
        assert infos[0]["start_shortest_path_length"] >= 1
    finally:
        vec.close()
