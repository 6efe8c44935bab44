"""The default sub-goal space's rules (issue 18), on hand-made cases.

Door frames as default sub-goals (reached at a share of 0.25), the "random" option ending when a
sub-goal comes into view, the oracle low keeping its sub-goal in view, and the oracle's option
patience.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from hiem_sb3 import HIEM
from hiem_sb3.common.subgoals import (
    DOOR_FRAME_LABEL_ID,
    appeared_subgoals,
    default_intrinsic_thresholds,
    default_subgoal_label_ids,
)
from hiem_sb3.privileged.oracles import DecomposedPolicy, SubgoalMaps

N_LABELS = 41
SOFA, TV = 5, 6
WALL = 1
SUBGOALS = default_subgoal_label_ids(N_LABELS)


def visible(*frames: set[int]) -> np.ndarray:
    """A one-env visibility history ``(1, T, N_LABELS)`` from the labels seen in each frame."""
    out = np.zeros((1, len(frames), N_LABELS), dtype=bool)
    for t, labels in enumerate(frames):
        out[0, t, list(labels)] = True
    return out


def test_appeared_subgoals() -> None:
    assert appeared_subgoals(visible({WALL}, {WALL}, {WALL}, {WALL, SOFA}), SUBGOALS)[0]
    assert appeared_subgoals(visible({WALL}, {WALL}, {WALL}, {DOOR_FRAME_LABEL_ID}), SUBGOALS)[0]
    # in an earlier frame of the history: not new
    assert not appeared_subgoals(visible({SOFA}, {WALL}, {WALL}, {WALL, SOFA}), SUBGOALS)[0]
    # still in view, or leaving it: nothing appears
    assert not appeared_subgoals(visible({SOFA}, {SOFA}, {SOFA}, {SOFA}), SUBGOALS)[0]
    assert not appeared_subgoals(visible({SOFA}, {SOFA}, {SOFA}, {WALL}), SUBGOALS)[0]
    # a label that is no sub-goal (a wall), or a door frame outside the authors' space
    assert not appeared_subgoals(visible({2}, {2}, {2}, {2, WALL}), SUBGOALS)[0]
    objects = default_subgoal_label_ids(N_LABELS, door_frames=False)
    assert not appeared_subgoals(visible({WALL}, {WALL}, {WALL}, {DOOR_FRAME_LABEL_ID}), objects)[0]
    # one answer per env
    both = np.concatenate([visible({WALL}, {TV}), visible({TV}, {TV})])
    assert appeared_subgoals(both, SUBGOALS).tolist() == [True, False]


def test_default_intrinsic_thresholds() -> None:
    best = np.zeros(N_LABELS, dtype=np.float32)
    best[SOFA], best[TV] = 0.5, 0.02
    best[DOOR_FRAME_LABEL_ID] = 0.55
    out = default_intrinsic_thresholds(best)
    assert out[SOFA] == pytest.approx(0.05) and out[TV] == pytest.approx(0.012)  # objects: the env's rule
    assert out[DOOR_FRAME_LABEL_ID] == pytest.approx(0.25)  # in the doorway, not a metre before it
    assert out[7] == pytest.approx(0.05)  # never seen: the cap
    best[DOOR_FRAME_LABEL_ID] = 0.3  # a door frame that never fills a quarter of the view
    assert default_intrinsic_thresholds(best)[DOOR_FRAME_LABEL_ID] == pytest.approx(0.18)
    best[DOOR_FRAME_LABEL_ID] = 0.0
    assert default_intrinsic_thresholds(best, door_threshold=0.4)[DOOR_FRAME_LABEL_ID] == pytest.approx(0.4)
    with pytest.raises(ValueError, match="door_threshold"):
        default_intrinsic_thresholds(best, door_threshold=1.5)
    with pytest.raises(ValueError, match="one share per label"):
        default_intrinsic_thresholds(np.float32(0.5))


def test_hiem_default_space_and_random_option_end(studio_env: Any) -> None:
    model = HIEM("MultiInputPolicy", studio_env, policy_kwargs={"net_arch": 16}, seed=0)
    best = studio_env.unwrapped.label_best_shares
    assert model.subgoal_label_ids == SUBGOALS and model.random_option_end == "new_sight"
    assert np.allclose(model.intrinsic_threshold, default_intrinsic_thresholds(best))
    oracle = DecomposedPolicy(studio_env)  # the oracles measure the same space
    assert oracle.subgoal_label_ids == model.subgoal_label_ids
    assert np.allclose(oracle.thresholds, model.intrinsic_threshold)

    random = np.array([model.random_subgoal, model.random_subgoal])
    steps = np.array([3, 3])
    shares = np.zeros((2, N_LABELS), dtype=np.float32)
    shares[:, WALL] = 1.0
    history = np.concatenate([visible({WALL}, {WALL}, {WALL}, {WALL, SOFA}), visible({SOFA}, {WALL}, {WALL}, {SOFA})])
    _, _, ended = model._forced_end(shares, random, steps, history)
    assert ended.tolist() == [True, False]  # the sofa is new in env 0 only
    sofa = np.array([SUBGOALS.index(SOFA)] * 2)
    _, _, ended = model._forced_end(shares, sofa, steps, history)
    assert ended.tolist() == [False, False]  # an object option does not end on new sights
    model.random_option_end = "steps"  # the authors': max_option_steps only
    _, _, ended = model._forced_end(shares, random, steps, history)
    assert ended.tolist() == [False, False]
    _, _, ended = model._forced_end(shares, random, np.array([25, 3]), history)
    assert ended.tolist() == [True, False]
    with pytest.raises(ValueError, match="random_option_end.*valid choices"):
        HIEM("MultiInputPolicy", studio_env, random_option_end="never")


def corridor_maps() -> SubgoalMaps:
    """Two shortest routes of 5 steps from pose 0 to the reached pose 9: action 0 takes route
    a (poses 1-4, the sub-goal out of view all along), action 1 route b (poses 5-8, in view at 6)."""
    n, goal = 10, 9
    nxt = np.repeat(np.arange(n)[:, None], 6, axis=1)  # every other action stays
    nxt[0, 0], nxt[0, 1] = 1, 5
    for a, b in ((1, 2), (2, 3), (3, 4), (4, goal), (5, 6), (6, 7), (7, 8), (8, goal)):
        nxt[a, :2] = b
    dist = np.array([5, 4, 3, 2, 1, 4, 3, 2, 1, 0])
    seen = np.zeros(n, dtype=bool)
    seen[[0, 6, goal]] = True
    maps = SubgoalMaps.__new__(SubgoalMaps)
    maps.grid = SimpleNamespace(n_poses=n, next_pose=nxt)
    maps.env = SimpleNamespace(distances={7: dist.copy()})  # the target sits at the goal
    maps.subgoal_label_ids = (SOFA,)
    maps.distances = dist[None]
    maps._next = nxt
    maps._visible = seen[None]
    maps._tables, maps._view_tables = {}, {}
    return maps


def test_oracle_low_keeps_its_subgoal_in_view() -> None:
    maps = corridor_maps()
    assert maps.action(0, 0, 7) == 0  # any shortest path: route a, first by index
    arrival, action, feasible = maps.view_table(0, 7)
    assert action[0, 0] == 1 and feasible[0, 0] and arrival[0, 0] == 9  # route b keeps the sofa in the window
    assert maps.action(0, 0, 7, unseen=0) == 1
    # walk it: the out-of-view run never reaches the 4 frames that would end the option
    pose, run, steps = 0, 0, 0
    while (step := maps.action(pose, 0, 7, unseen=run)) is not None:
        pose = int(maps._next[pose, step])
        run = 0 if maps._visible[0, pose] else run + 1
        steps += 1
        assert run < 4
    assert pose == 9 and steps == 5
    # on route a two frames out of view: the third and fourth follow, no shortest path saves it
    assert not feasible[2, 2] and action[2, 2] == maps.action(2, 0, 7)
    assert feasible[2, 0]  # just seen: 3 frames out of view are allowed before the end
    # option_end="lost" (window 1): route b leaves the view at its first step too
    _, _, lost = maps.view_table(0, 7, window=1)
    assert not lost[0, 0]


def test_oracle_option_patience_and_random_end(studio_env: Any) -> None:
    u = studio_env.unwrapped
    target = u.targets[0]
    pose = int(np.flatnonzero(u.distances[target] > 3)[0])
    obs, _ = studio_env.reset(options={"target": target, "start_pose": u.grid.pose_of(pose)})
    res = obs["segmentation"].shape[0]
    walls = dict(obs, segmentation=np.full((res, res), WALL, dtype=np.uint8))
    with_target = dict(obs, segmentation=walls["segmentation"].copy())
    with_target["segmentation"][0, 0] = target  # in view (one pixel), far from reached

    for patience in (4, 6):
        policy = DecomposedPolicy(studio_env, oracle_switch=False, option_patience=patience, seed=0)
        policy.predict(with_target, episode_start=np.array([True]))
        assert policy.subgoal == policy.subgoal_label_ids.index(target)
        ends = []
        for _ in range(7):
            policy.predict(walls, episode_start=np.array([False]))
            ends.append(len(policy.option_lost))
        # out of view for `patience` frames in a row: the option ends there, as no longer valid
        assert ends.index(1) == patience - 1 and policy.option_lost == [True]

    for end, expected in (("new_sight", [1]), ("steps", [])):
        policy = DecomposedPolicy(studio_env, oracle_switch=False, random_option_end=end, seed=0)
        policy.predict(walls, episode_start=np.array([True]))
        assert policy.subgoal == policy.random_subgoal  # nothing in view
        policy.predict(with_target, episode_start=np.array([False]))
        assert policy.option_lengths == expected  # the target came into view
    with pytest.raises(ValueError, match="random_option_end.*valid choices"):
        DecomposedPolicy(studio_env, random_option_end="never")
    with pytest.raises(ValueError, match="option_patience"):
        DecomposedPolicy(studio_env, option_patience=0)
    with pytest.raises(ValueError, match="option_patience"):
        DecomposedPolicy(studio_env, option_end="lost", option_patience=6)


def test_a_model_saved_before_loads_with_its_space_and_random_option(studio_env: Any, tmp_path: Any) -> None:
    import zipfile

    from stable_baselines3.common.save_util import data_to_json, json_to_data

    objects = default_subgoal_label_ids(N_LABELS, door_frames=False)
    model = HIEM("MultiInputPolicy", studio_env, policy_kwargs={"net_arch": 16, "subgoal_label_ids": objects}, seed=0)
    model.save(tmp_path / "new.zip")
    assert HIEM.load(tmp_path / "new.zip", env=studio_env).random_option_end == "new_sight"
    # the same save as one written before issue 18: no random_option_end, the space only in the saved attribute
    with zipfile.ZipFile(tmp_path / "new.zip") as src, zipfile.ZipFile(tmp_path / "old.zip", "w") as dst:
        for item in src.infolist():
            payload = src.read(item.filename)
            if item.filename == "data":
                data = json_to_data(payload.decode())
                del data["random_option_end"]
                data["policy_kwargs"] = {"net_arch": 16}
                payload = data_to_json(data).encode()
            dst.writestr(item, payload)
    old = HIEM.load(tmp_path / "old.zip", env=studio_env)
    assert old.random_option_end == "steps" and old.subgoal_label_ids == objects  # not today's default space
    obs, _ = studio_env.reset(seed=0)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], old.predict(obs, deterministic=True)[0])
    again = HIEM.load(tmp_path / "old.zip", env=studio_env, random_option_end="new_sight")
    assert again.random_option_end == "new_sight"
