"""Imitation ceilings (issue 18): the learner's inputs are the agents', the teachers stay out of the
RL rows, and a tiny DAgger run learns, on the studio."""

from __future__ import annotations

import subprocess
import sys
import types
from collections import deque
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.preprocessing import preprocess_obs

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3 import HIEM, RandomPolicy, evaluate, make_episodes, wrap_history
from hiem_sb3.privileged import imitation
from hiem_sb3.privileged.imitation import (
    DAggerHierarchy,
    FlatPart,
    FrameTable,
    HierarchyPart,
    LabelledStates,
    check_parts,
    dagger,
    push_history,
    teacher_nll,
)
from hiem_sb3.reproduce import QUICK, base_vec_env, build_model, make_vec

#: the paper's recipe: the DQN row is SB3's DQN on HIEM's trunk, the network the flat part trains
SETTINGS = replace(QUICK, recipe="paper", resolution=32, max_episode_steps=60, buffer_size=200, dqn_buffer_size=200)
#: the rows of the table that learn from reward, under each recipe (they differ in the DQN row)
RL_ROWS = ("a2c", "dqn", "oc", "proxy", "h-dqn", "hiem-proxy", "hiem-low", "hiem-term", "hiem")
RECIPE_ROWS = [("paper", key) for key in RL_ROWS] + [("efficient", "dqn")]


def studio(history: bool = False) -> gym.Env:
    env = gym.make("ObjectSearch-v0", scene="studio", resolution=32, max_episode_steps=60)
    return wrap_history(env) if history else env


def pose_index(env: gym.Env, info: dict[str, Any]) -> int:
    return int(env.unwrapped.grid.index_of(*info["pose"]))  # type: ignore[attr-defined]


def trajectory(env: gym.Env, n_steps: int = 14, seed: int = 0) -> Iterator[tuple[Any, int, bool]]:
    """Observations, pose indices and episode starts along random actions, with a second episode
    from step 6 on (a reset mid-way: its first frame must fill the history)."""
    rng = np.random.default_rng(seed)
    episodes = make_episodes(env, 2, seed)
    obs, info = env.reset(options=episodes[0].options())
    yield obs, pose_index(env, info), True
    for step in range(1, n_steps):
        if step == 6:
            obs, info = env.reset(options=episodes[1].options())
            yield obs, pose_index(env, info), True
            continue
        obs, _, terminated, truncated, info = env.step(int(rng.integers(6)))
        if terminated or truncated:
            return
        yield obs, pose_index(env, info), False


# ----------------------------------------------------------------------------- (1) the agents' inputs
def test_learner_inputs_are_what_the_dqn_extractor_computes(one_thread: None) -> None:
    env = studio(history=True)
    model = build_model(SETTINGS.methods["dqn"], SETTINGS, env, seed=0)
    part = FlatPart(model, env, make_episodes(env, 4, 1))
    extractor = model.policy.q_net.features_extractor
    history = np.zeros((1, 4), dtype=np.int64)
    checked = 0
    for obs, pose, start in trajectory(env):
        history = push_history(history, np.array([pose]), np.array([start]))
        tensors, _ = model.policy.obs_to_tensor(obs)
        seg, depth, target = extractor.preprocess(preprocess_obs(tensors, model.policy.observation_space))
        mine_seg, mine_depth = part.table.tensors(history)
        assert th.equal(seg, mine_seg) and th.equal(depth, mine_depth)
        assert int(target[0]) == int(np.asarray(obs["target"])[-1])
        with th.no_grad():  # the learner's forward is the DQN's, on the same inputs
            assert th.equal(model.policy.q_net(tensors), part.q_values(history, target.numpy()))
        checked += 1
    assert checked >= 10
    env.close()


def test_learner_inputs_are_what_hiem_holds(one_thread: None) -> None:
    env = studio()
    model = build_model(SETTINGS.methods["h-dqn"], SETTINGS, env, seed=0)
    assert isinstance(model, HIEM)
    parts = {name: HierarchyPart(model, env, name, make_episodes(env, 4, 1)) for name in ("high", "proxy", "low")}
    table = parts["high"].table
    history, state, checked = np.zeros((1, 4), dtype=np.int64), None, 0
    for obs, pose, start in trajectory(env):
        history = push_history(history, np.array([pose]), np.array([start]))
        _, state = model.predict(obs, state=state, episode_start=np.array([start]))
        # the frames HIEM keeps in its state (and stores in its replay buffer)
        seg, depth = model._as_tensors(state.seg, state.depth)
        mine_seg, mine_depth = table.tensors(history)
        assert th.equal(seg, mine_seg) and th.equal(depth, mine_depth)
        target = th.as_tensor([int(obs["target"])])
        subgoal = int(np.flatnonzero(model._last_valid[0])[0])
        data = LabelledStates(
            history.astype(np.int32),
            target.numpy(),
            np.ones((1, model.n_subgoals), dtype=bool),
            np.ones((1, model.n_subgoals), dtype=bool),
            np.array([subgoal]),
        )
        channel = model.policy.subgoal_channel(seg, th.as_tensor([subgoal]))
        with th.no_grad():
            expected = {
                "high": model.policy.high(seg, depth, target)[0],
                "proxy": model.policy.proxy(channel, depth),
                "low": model.policy.low(channel, depth, target),
            }
            for name, part in parts.items():
                assert th.equal(part.logits(data, np.array([0])), expected[name]), name
        checked += 1
    assert checked >= 10
    env.close()


# ----------------------------------------------------------------------------- (2) no teacher in an RL row
def _privileged_ids(venv: Any) -> set[int]:
    """ids of the env's privileged tables: BFS distances, goal masks, the pose graph."""
    vector_env = base_vec_env(venv).vector_env  # type: ignore[attr-defined]
    env = vector_env.env
    objects: list[Any] = [env.distances, env.goal_masks, env.grid, env.grid.next_pose, env._dist_lists]
    objects += [*env.distances.values(), *env.goal_masks.values(), *env._dist_lists.values(), vector_env._dist]
    return {id(o) for o in objects}


def _is_teacher(obj: Any) -> bool:
    cls = type(obj)
    return bool(getattr(cls, "privileged", False)) or cls.__module__.startswith("hiem_sb3.privileged.")


def privileged_references(model: Any, privileged: set[int]) -> list[str]:
    """Paths from ``model`` (its training env left out: it owns its tables) to a privileged table or a teacher."""
    skip = {id(model.env)}
    seen: set[int] = set()
    found: list[str] = []
    todo: deque[tuple[Any, str]] = deque([(model, "model")])
    leaves = (str, bytes, int, float, bool, complex, type(None), np.ndarray, th.Tensor, np.generic)
    while todo:
        obj, path = todo.popleft()
        if id(obj) in privileged or _is_teacher(obj):
            found.append(path)
            continue
        if id(obj) in seen or id(obj) in skip:
            continue
        seen.add(id(obj))
        if isinstance(obj, (*leaves, type, types.ModuleType, types.BuiltinFunctionType)):
            continue
        if isinstance(obj, dict):
            todo.extend((v, f"{path}[{k!r}]") for k, v in obj.items())
        elif isinstance(obj, list | tuple | set | frozenset | deque):
            todo.extend((v, f"{path}[{i}]") for i, v in enumerate(obj))
        elif isinstance(obj, types.FunctionType):  # schedules: what their closures hold
            todo.extend((c.cell_contents, f"{path}.<closure>") for c in obj.__closure__ or ())
        elif isinstance(obj, types.MethodType):
            todo.append((obj.__self__, f"{path}.__self__"))
        elif hasattr(obj, "__dict__"):
            todo.extend((v, f"{path}.{k}") for k, v in vars(obj).items())
    return found


@pytest.fixture(scope="module")
def rl_models() -> Iterator[list[tuple[str, Any, set[int]]]]:
    th.set_num_threads(1)
    models = []
    for recipe, key in RECIPE_ROWS:
        settings = replace(SETTINGS, recipe=recipe)
        spec = settings.methods[key]
        venv = make_vec(settings, spec, n_envs=2, seed=0)
        models.append((f"{recipe} {key}", build_model(spec, settings, venv, seed=0), _privileged_ids(venv)))
    yield models
    for _, model, _ in models:
        model.env.close()


def test_rl_rows_hold_no_privileged_table_nor_teacher(rl_models: list[tuple[str, Any, set[int]]]) -> None:
    for key, model, privileged in rl_models:
        assert len(privileged) > 4
        assert privileged_references(model, privileged) == [], key


def test_the_reference_check_finds_a_leak(rl_models: list[tuple[str, Any, set[int]]]) -> None:
    # the check above would fail if a table or a teacher reached a model: plant each and look
    key, model, privileged = rl_models[1]
    env = base_vec_env(model.env).vector_env.env
    for leak in (env.goal_masks[env.targets[0]], env.distances, FlatPart.__new__(FlatPart)):
        model.policy.leak = {"hidden": [leak]}
        try:
            assert privileged_references(model, privileged) == ["model.policy.leak['hidden'][0]"], key
        finally:
            del model.policy.leak


def test_rl_code_does_not_import_the_teachers() -> None:
    # a fresh interpreter imports the training code and builds every RL row: the teachers' modules stay
    # unloaded (only the Oracle row's policy, which hiem_sb3 re-exports, is; the static boundary is test_privileged)
    code = f"""
import sys
from dataclasses import replace
import hiem_sb3, hiem_sb3.train
from hiem_sb3.reproduce import QUICK, build_model, make_vec
for recipe, key in {RECIPE_ROWS!r}:
    s = replace(QUICK, recipe=recipe, resolution=32, buffer_size=200, dqn_buffer_size=200)
    spec = s.methods[key]
    build_model(spec, s, make_vec(s, spec, n_envs=2, seed=0), seed=0)
teachers = [m for m in sys.modules if m.startswith("hiem_sb3.privileged.") and m != hiem_sb3.OraclePolicy.__module__]
print("hiem_sb3.privileged.oracle_policy" in sys.modules, sorted(teachers))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "True []"


# ----------------------------------------------------------------------------- (3) a tiny run learns
def test_tiny_dagger_learns_on_the_studio(one_thread: None) -> None:
    env = studio(history=True)
    model = build_model(SETTINGS.methods["dqn"], SETTINGS, env, seed=0)
    episodes = make_episodes(env, 20, 2021)
    rollin = [e for e in make_episodes(env, 500, 7) if e not in set(episodes)]
    random = evaluate(RandomPolicy(env, seed=0), env, episodes=episodes)
    part = FlatPart(model, env, rollin, n_envs=16)
    data, rounds = dagger(part, iterations=3, states=4_000, epochs=4, batch_size=64, seed=0, verbose=0)
    assert len(data) >= 4_000 and [r["beta"] for r in rounds] == [1.0, 0.5, 0.25]
    assert rounds[-1]["fit_accuracy"] > rounds[0]["fit_accuracy"]
    # the teacher's labels are the Oracle's actions
    u = env.unwrapped
    for i in np.random.default_rng(0).choice(len(data), 20, replace=False):
        pose, target = int(data.poses[i, -1]), int(data.targets[i])
        expected = u.optimal_actions(pose=u.grid.pose_of(pose), target=target)  # type: ignore[attr-defined]
        assert np.flatnonzero(data.labels[i]).tolist() == expected
    np.random.seed(0)
    learned = evaluate(model, env, episodes=episodes, deterministic=False, exploration_rate=0.1)
    # measured: SR 0.85 / SPL 0.64 against random's 0.50 / 0.16 (seed 1 of the run: 0.85 / 0.55)
    assert learned["success_rate"] >= random["success_rate"] + 0.25
    assert learned["spl"] >= 3 * random["spl"]
    # the weights went into the model's own networks, its target network included
    for a, b in zip(model.policy.q_net.parameters(), model.policy.q_net_target.parameters(), strict=True):
        assert th.equal(a, b)
    env.close()


def test_hierarchy_labels_are_the_teachers(one_thread: None) -> None:
    env = studio()
    model = build_model(SETTINGS.methods["h-dqn"], SETTINGS, env, seed=0)
    part = HierarchyPart(model, env, "proxy", make_episodes(env, 50, 3), oracle_switch=False)
    data, stats = part.collect(300, 0.5, np.random.default_rng(0))
    assert len(data) >= 300 and stats["rollin_episodes"] > 0
    successes = stats["rollin_success_rate"] * stats["rollin_episodes"]  # a count of whole episodes
    assert successes == pytest.approx(round(successes))
    maps, nxt = part.roller.maps, env.unwrapped.grid.next_pose  # type: ignore[attr-defined]
    for i in range(0, len(data), 7):
        pose, k = int(data.poses[i, -1]), int(data.subgoals[i])
        steps_down = maps.distances[k, nxt[pose]] == maps.distances[k, pose] - 1
        assert data.labels[i].any() and np.array_equal(data.labels[i], steps_down)
    env.close()


def test_bad_input() -> None:
    env = studio()
    with pytest.raises(ValueError, match="valid parts: flat, high, proxy, low"):
        check_parts(["flat", "middle"])
    with pytest.raises(ValueError, match="valid parts: high, proxy, low"):
        DAggerHierarchy(env, "flat", model=None)
    with pytest.raises(ValueError, match="iterations"):
        dagger(imitation.ImitationPart(), iterations=0)
    with pytest.raises(TypeError, match="HIEMTrunkExtractor"):
        FlatPart(object(), env, [])
    env.close()


def test_teacher_nll_is_minus_log_of_the_teachers_share() -> None:
    logits = th.tensor([[0.0, 1.0, 2.0], [3.0, 0.0, 0.0]])
    labels = th.tensor([[False, True, True], [True, False, False]])
    valid = th.tensor([[True, True, True], [True, False, True]])
    p0 = (np.exp(1) + np.exp(2)) / (1 + np.exp(1) + np.exp(2))
    p1 = np.exp(3) / (np.exp(3) + 1)
    assert float(teacher_nll(logits, labels, valid)) == pytest.approx(-(np.log(p0) + np.log(p1)) / 2, rel=1e-5)


def test_frame_table_needs_the_observation_cache() -> None:
    env = gym.make("ObjectSearch-v0", scene="studio", resolution=32, cache="none")
    with pytest.raises(TypeError, match="cache='memory' or 'disk'"):
        FrameTable(env)
    env.close()
