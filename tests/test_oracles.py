"""The decomposed oracles (privileged diagnostics of issue 11) on the studio."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hiem_sb3 import HIEM
from hiem_sb3.common.baselines import RandomPolicy
from hiem_sb3.common.evaluation import evaluate, make_episodes
from hiem_sb3.common.subgoals import DOOR_FRAME_LABEL_ID, default_subgoal_label_ids, door_frame_subgoals
from hiem_sb3.privileged.oracles import DecomposedPolicy, SubgoalMaps

N_LABELS = 41


@pytest.fixture(scope="module")
def maps(studio_env: Any) -> SubgoalMaps:
    ids = default_subgoal_label_ids(N_LABELS)
    return SubgoalMaps(studio_env, ids, np.asarray(studio_env.unwrapped.label_thresholds))


def test_oracle_low_walks_a_shortest_path_to_the_reached_poses(maps: SubgoalMaps, studio_env: Any) -> None:
    u = studio_env.unwrapped
    target = u.targets[0]
    rng = np.random.default_rng(0)
    present = [k for k in range(len(maps.subgoal_label_ids)) if (maps.distances[k] > 0).any()]
    assert present
    for k in rng.choice(present, size=min(5, len(present)), replace=False):
        arrival, _ = maps._table(int(k), target)
        pose = int(rng.choice(np.flatnonzero(maps.distances[k] > 0)))
        start, steps = pose, 0
        while (action := maps.action(pose, int(k), target)) is not None:
            nxt = int(u.grid.next_pose[pose, action])
            assert maps.distances[k, nxt] == maps.distances[k, pose] - 1  # every step is on a shortest path
            pose, steps = nxt, steps + 1
        assert maps.reached[k, pose] and steps == maps.distances[k, start]
        assert pose == arrival[start]  # where the high level's costs said it would arrive


def test_arrival_is_the_reached_pose_closest_to_the_target(maps: SubgoalMaps, studio_env: Any) -> None:
    u = studio_env.unwrapped
    target = u.targets[1]
    d_target = maps.target_distances(target)
    k = int(np.argmax((maps.distances > 0).sum(axis=1)))
    arrival, _ = maps._table(k, target)
    for pose in np.flatnonzero(maps.distances[k] > 0)[:40]:
        # brute force: every reached pose at BFS distance d_k(pose) from pose
        single = u.grid.distances_to(np.eye(u.grid.n_poses, dtype=bool)[pose])
        nearest = np.flatnonzero(maps.reached[k] & (single == maps.distances[k, pose]))
        assert d_target[arrival[pose]] == d_target[nearest].min()


def test_target_costs_and_plan_values(maps: SubgoalMaps, studio_env: Any) -> None:
    u = studio_env.unwrapped
    target = u.targets[0]
    d_target = maps.target_distances(target)
    k = maps.subgoal_label_ids.index(target)
    values = maps.plan_values(target)
    assert np.all(values[d_target == 0] == 0)
    assert np.all(values >= d_target)  # no chain of options beats the shortest path
    seen = np.flatnonzero(maps.visible()[k] & (d_target > 0))
    assert seen.size
    for pose in seen[:20]:
        cost, after = maps.costs(int(pose), target)
        assert cost[k] == d_target[pose] and after[k] == 0  # the target sub-goal is the shortest path
        assert maps.plan_costs(int(pose), target)[k] == d_target[pose]
        assert values[pose] == d_target[pose]


def test_oracle_over_oracle_succeeds_on_the_studio(studio_env: Any) -> None:
    episodes = make_episodes(studio_env, 8, seed=3)
    random_spl = evaluate(RandomPolicy(studio_env, seed=0), studio_env, episodes=episodes)["spl"]
    for plan in (False, True):
        policy = DecomposedPolicy(studio_env, oracle_plan=plan, seed=0)
        result = evaluate(policy, studio_env, episodes=episodes, deterministic=False)
        assert result["success_rate"] == 1.0
        assert result["spl"] > 2 * random_spl
        stats = policy.stats()
        assert stats["n_choices"] > 0 and 0.0 <= stats["random_share"] < 1.0
        assert stats["option_length"] >= 1.0


def test_oracle_high_picks_the_visible_target(studio_env: Any) -> None:
    u = studio_env.unwrapped
    target = u.targets[0]
    policy = DecomposedPolicy(studio_env, seed=0)
    k = policy.subgoal_label_ids.index(target)
    pose = int(np.flatnonzero((u.table.areas[:, target] > 0) & (u.distances[target] > 3))[0])
    obs, _ = studio_env.reset(options={"target": target, "start_pose": u.grid.pose_of(pose)})
    action, _ = policy.predict(obs, episode_start=np.array([True]))
    assert policy.subgoal == k
    assert u.distances[target][u.grid.next_pose[pose, int(action)]] == u.distances[target][pose] - 1


def test_learned_parts_run_and_choose_valid_subgoals(studio_env: Any) -> None:
    model = HIEM("MultiInputPolicy", studio_env, policy_kwargs={"net_arch": 16}, learning_starts=0, seed=0)
    for high, low in (("learned", "oracle"), ("oracle", "proxy"), ("learned", "extrinsic")):
        policy = DecomposedPolicy(studio_env, high=high, low=low, model=model, exploration_rate=0.5, seed=0)
        obs, _ = studio_env.reset(seed=1)
        first, n_choices = True, 0
        for _ in range(40):
            before = len(policy.choices)
            action, _ = policy.predict(obs, episode_start=np.array([first]))
            if len(policy.choices) > before:
                n_choices += 1
                assert policy._last_valid[policy.choices[-1]]  # a valid sub-goal
            assert policy.subgoal >= 0 and 0 <= int(action) < 6
            obs, _, terminated, truncated, _ = studio_env.step(int(action))
            first = terminated or truncated
        assert n_choices > 0


def test_bad_arguments(studio_env: Any) -> None:
    with pytest.raises(ValueError, match="valid choices"):
        DecomposedPolicy(studio_env, high="perfect")
    with pytest.raises(ValueError, match="valid choices"):
        DecomposedPolicy(studio_env, low="bfs")
    with pytest.raises(ValueError, match="valid choices"):
        DecomposedPolicy(studio_env, option_end="never")
    with pytest.raises(ValueError, match="needs a trained HIEM"):
        DecomposedPolicy(studio_env, low="proxy")
    with pytest.raises(ValueError, match="max_option_steps"):
        DecomposedPolicy(studio_env, max_option_steps=0)


def test_door_frame_subgoals() -> None:
    from hiem_envs.scenes.catalogue import LABELS

    assert LABELS[DOOR_FRAME_LABEL_ID] == "door_frame"
    thresholds = np.full(N_LABELS, 0.05, dtype=np.float32)
    ids, out = door_frame_subgoals(thresholds, door_threshold=0.3)
    assert ids == default_subgoal_label_ids(N_LABELS)  # the default space: door frames first, then the objects
    assert out[DOOR_FRAME_LABEL_ID] == pytest.approx(0.3) and thresholds[DOOR_FRAME_LABEL_ID] == pytest.approx(0.05)
    assert np.all(np.delete(out, DOOR_FRAME_LABEL_ID) == 0.05)
    with pytest.raises(ValueError, match="door_threshold"):
        door_frame_subgoals(thresholds, door_threshold=0.0)
    with pytest.raises(ValueError, match="one share per label"):
        door_frame_subgoals(np.float32(0.05))
