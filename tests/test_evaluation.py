"""evaluate(), the fixed episode lists and the Oracle / Random baselines."""

from __future__ import annotations

import json
import pickle
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from hiem_envs import LABELS
from hiem_sb3.common.baselines import RandomPolicy
from hiem_sb3.common.evaluation import Episode, evaluate, load_episodes, make_episodes, save_episodes
from hiem_sb3.privileged import OraclePolicy

from .conftest import tiny_spec


def _tiny(**kwargs: Any) -> gym.Env:
    return gym.make("ObjectSearch-v0", scene=tiny_spec(), resolution=16, **kwargs)


@pytest.fixture(scope="module")
def tiny() -> Any:
    env = _tiny()
    yield env
    env.close()


# -- episode lists --------------------------------------------------------------------------------
def test_make_episodes_seeded_and_valid(tiny: gym.Env) -> None:
    a, b, c = make_episodes(tiny, 30, seed=1), make_episodes(tiny, 30, seed=1), make_episodes(tiny, 30, seed=2)
    assert a == b and a != c and len(a) == 30
    assert {e.target for e in a} == {"television", "plant"}  # both targets drawn
    env = tiny.unwrapped
    for e in a:
        index = env.grid.index_of(*e.start_pose)
        assert index >= 0 and env.distances[LABELS.index(e.target)][index] > 0  # reachable, not a goal
    assert len({e.start_pose for e in a}) > 10  # spread over the start poses


def test_episodes_json_round_trip(tiny: gym.Env, tmp_path: Any) -> None:
    episodes = make_episodes(tiny, 12, seed=3)
    path = tmp_path / "sub" / "episodes.json"
    save_episodes(path, episodes)
    assert load_episodes(path) == episodes
    assert json.loads(path.read_text())["episodes"][0] == episodes[0].to_dict()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("not json", "not valid JSON"),
        ("[]", "'episodes' list"),
        ('{"version": 2, "episodes": []}', "version"),
        ('{"version": 1, "episodes": []}', "non-empty"),
        ('{"version": 1, "episodes": [{"target": "plant"}]}', "episode 0"),
        ('{"version": 1, "episodes": [{"target": "plant", "start_pose": [1, 2]}]}', "3 ints"),
        ('{"version": 1, "episodes": [{"target": 3, "start_pose": [1, 2, 0]}]}', "label name"),
    ],
)
def test_load_episodes_errors(tmp_path: Any, text: str, match: str) -> None:
    path = tmp_path / "e.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_episodes(path)


def test_same_episodes_for_two_policies(tiny: gym.Env, tmp_path: Any) -> None:
    path = tmp_path / "episodes.json"
    save_episodes(path, make_episodes(tiny, 10, seed=4))
    oracle = evaluate(OraclePolicy(tiny), tiny, episodes=load_episodes(path))
    random = evaluate(RandomPolicy(tiny, seed=0), tiny, episodes=load_episodes(path))
    key = [(e["target"], e["start_pose"], e["min_steps"]) for e in oracle["episodes"]]
    assert key == [(e["target"], e["start_pose"], e["min_steps"]) for e in random["episodes"]]
    assert [(e.target, list(e.start_pose)) for e in load_episodes(path)] == [k[:2] for k in key]


# -- evaluate on the baselines ----------------------------------------------------------------------
def test_oracle_on_studio_is_perfect(studio_env: gym.Env) -> None:
    out = evaluate(OraclePolicy(studio_env), studio_env, n_episodes=100, seed=0)
    assert out["success_rate"] == 1.0 and out["spl"] == 1.0
    assert out["avg_steps"] == out["avg_min_steps"] > 1
    assert all(e["steps"] == e["min_steps"] for e in out["episodes"]) and out["n_episodes"] == 100
    steps = np.array([e["steps"] for e in out["episodes"]])
    assert out["avg_discounted_return"] == pytest.approx(np.mean(0.99**steps))
    assert set(out["per_target"]) == {"bookshelf", "music_player", "television"}
    assert all(t["spl"] == 1.0 for t in out["per_target"].values())


def test_vec_env_gives_the_same_result(studio_env: gym.Env) -> None:
    venv = DummyVecEnv([lambda: gym.make("ObjectSearch-v0", scene="studio")])
    try:
        episodes = make_episodes(venv, 20, seed=5)
        assert episodes == make_episodes(studio_env, 20, seed=5)
        vec = evaluate(OraclePolicy(venv), venv, episodes=episodes)
        plain = evaluate(OraclePolicy(studio_env), studio_env, episodes=episodes)
        assert vec == plain and vec["spl"] == 1.0
    finally:
        venv.close()


def test_random_on_tiny_room(tiny: gym.Env) -> None:
    out = evaluate(RandomPolicy(tiny, seed=0), tiny, n_episodes=20, seed=0)
    assert out["success_rate"] == np.mean([e["success"] for e in out["episodes"]]) > 0.0
    assert out["spl"] < 1.0
    assert out["avg_steps"] > out["avg_min_steps"]
    again = evaluate(RandomPolicy(tiny, seed=0), tiny, n_episodes=20, seed=0)
    assert again["episodes"] == out["episodes"]  # seeded policy, fixed episodes: reproducible


def test_the_result_prints_as_a_summary_and_keeps_its_records(tiny: gym.Env, capsys) -> None:
    result = evaluate(RandomPolicy(tiny, seed=0), tiny, n_episodes=40, seed=0)
    print(result)
    printed = capsys.readouterr().out
    assert len(printed.strip().splitlines()) <= 5 and len(printed) < 300, printed
    assert f"spl={result['spl']:.3f}" in printed and "n_episodes=40" in printed and "40 records" in printed
    assert "start_pose" not in printed  # no per-episode record
    assert repr(result) == str(result) == printed.strip()
    # still a dict, with every record: indexing, equality, JSON and pickling as before
    assert isinstance(result, dict) and len(result["episodes"]) == 40
    assert set(result["per_target"]) == {"television", "plant"}
    plain = json.loads(json.dumps(result))
    assert type(plain) is dict and plain["episodes"] == result["episodes"] and plain == dict(result)
    assert pickle.loads(pickle.dumps(result)) == result


def test_truncated_episodes_are_failures() -> None:
    env = _tiny(max_episode_steps=1)
    try:
        # starts more than 1 action from the goal: no policy can succeed before truncation
        episodes = [e for e in make_episodes(env, 200, seed=0) if _start_distance(env, e) > 1][:5]
        assert episodes
        out = evaluate(OraclePolicy(env), env, episodes=episodes)
        assert all(not e["success"] and e["steps"] == 1 for e in out["episodes"])
        assert out["success_rate"] == 0.0 and out["spl"] == 0.0 and out["avg_discounted_return"] == 0.0
        assert [e["min_steps"] for e in out["episodes"]] == [_start_distance(env, e) for e in episodes]
    finally:
        env.close()


def _start_distance(env: gym.Env, episode: Episode) -> int:
    u = env.unwrapped
    return int(u.distances[LABELS.index(episode.target)][u.grid.index_of(*episode.start_pose)])


# -- state and episode_start threading ---------------------------------------------------------------
class CountingPolicy:
    """Acts like the Oracle; its state counts steps since episode_start, and every call is logged."""

    def __init__(self, env: gym.Env) -> None:
        self.oracle = OraclePolicy(env)
        self.calls: list[tuple[Any, bool, bool]] = []

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        assert np.asarray(observation["segmentation"]).ndim == 3  # always a batch of one
        start = bool(np.asarray(episode_start)[0])
        self.calls.append((None if state is None else int(state[0]), start, deterministic))
        count = np.zeros(1, dtype=np.int64) if state is None or start else state + 1
        return self.oracle.predict(observation, deterministic=True)[0], count


def test_state_and_episode_start_are_threaded(tiny: gym.Env) -> None:
    policy = CountingPolicy(tiny)
    episodes = make_episodes(tiny, 5, seed=6)
    out = evaluate(policy, tiny, episodes=episodes, deterministic=False)
    steps = [e["steps"] for e in out["episodes"]]
    assert len(policy.calls) == sum(steps)
    expected, previous = [], None
    for n in steps:
        for t in range(n):
            # the state a call gets is the count the previous call returned, across episodes too
            expected.append((previous, t == 0, False))
            previous = 0 if t == 0 else previous + 1  # type: ignore[operator]
    assert policy.calls == expected


class EpsilonPolicy(RandomPolicy):
    """A random policy that records the exploration rate it acts with."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        super().__init__(env, seed=seed)
        self.exploration_rate = 0.7
        self.seen: set[float] = set()

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        self.seen.add(self.exploration_rate)
        return super().predict(observation, state, episode_start, deterministic)


def test_evaluation_exploration_rate_is_set_then_restored(tiny: gym.Env) -> None:
    policy = EpsilonPolicy(tiny, seed=0)
    evaluate(policy, tiny, n_episodes=3, deterministic=False, exploration_rate=0.05)
    assert policy.seen == {0.05}
    assert policy.exploration_rate == 0.7
    with pytest.raises(ValueError, match="exploration_rate"):
        evaluate(policy, tiny, n_episodes=1, exploration_rate=1.5)
    assert policy.exploration_rate == 0.7
    evaluate(RandomPolicy(tiny, seed=0), tiny, n_episodes=1, exploration_rate=0.05)  # no such attribute: left alone


# -- bad input -------------------------------------------------------------------------------------------
def test_bad_input(tiny: gym.Env) -> None:
    policy = RandomPolicy(tiny, seed=0)
    for n in (0, -3):
        with pytest.raises(ValueError, match="n_episodes must be > 0"):
            evaluate(policy, tiny, n_episodes=n)
    with pytest.raises(TypeError, match="n_episodes must be an int"):
        evaluate(policy, tiny, n_episodes=2.5)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="predict"):
        evaluate(object(), tiny)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="episode 0.*not a target"):
        evaluate(policy, tiny, episodes=[Episode("sofa", (1, 1, 0))])
    with pytest.raises(ValueError, match="episode 0.*start_pose"):
        evaluate(policy, tiny, episodes=[Episode("plant", (99, 99, 0))])
    with pytest.raises(ValueError, match="not be empty"):
        evaluate(policy, tiny, episodes=[])


def test_env_without_object_search_info() -> None:
    env = gym.make("CartPole-v1")
    policy = RandomPolicy(env, seed=0)
    with pytest.raises(TypeError, match="ObjectSearch-v0"):
        evaluate(policy, env, n_episodes=2)
    with pytest.raises(ValueError, match="info lacks"):
        evaluate(policy, env, episodes=[Episode("plant", (1, 1, 0))])


def test_wrapper_dropping_options_is_caught(tiny: gym.Env) -> None:
    class DropOptions(gym.Wrapper):
        def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
            return self.env.reset(seed=seed)

    episodes = make_episodes(tiny, 20, seed=0)
    with pytest.raises(RuntimeError, match="drop reset options"):
        evaluate(RandomPolicy(tiny), DropOptions(tiny), episodes=episodes)


def test_vec_env_of_two_is_refused() -> None:
    venv = DummyVecEnv([_tiny, _tiny])
    try:
        with pytest.raises(ValueError, match="exactly 1 env"):
            evaluate(RandomPolicy(venv), venv, n_episodes=2)
    finally:
        venv.close()


# -- the baselines themselves ------------------------------------------------------------------------
def test_oracle_is_marked_privileged_and_acts_optimally(tiny: gym.Env) -> None:
    assert OraclePolicy.privileged is True and RandomPolicy.privileged is False
    assert "privileged" in (OraclePolicy.__doc__ or "").lower()
    obs, _ = tiny.reset(seed=0)
    action, state = OraclePolicy(tiny).predict(obs, state="kept", deterministic=True)
    assert np.asarray(action).shape == () and state == "kept"
    assert int(action) in tiny.unwrapped.optimal_actions()
    with pytest.raises(TypeError, match="ObjectSearch-v0"):
        OraclePolicy(gym.make("CartPole-v1"))


def test_baselines_with_a_two_env_vec_env() -> None:
    venv = DummyVecEnv([_tiny, _tiny])
    try:
        venv.seed(0)
        obs = venv.reset()
        actions, _ = OraclePolicy(venv).predict(obs, deterministic=True)
        assert actions.shape == (2,)
        for i, a in enumerate(actions):
            assert a in venv.env_method("optimal_actions", indices=[i])[0]
        assert RandomPolicy(venv, seed=1).predict(obs)[0].shape == (2,)
    finally:
        venv.close()


def test_random_policy_is_uniform_and_seeded(tiny: gym.Env) -> None:
    obs, _ = tiny.reset(seed=0)
    batch = {k: np.stack([np.asarray(v)] * 600) for k, v in obs.items()}
    a, _ = RandomPolicy(tiny, seed=7).predict(batch, deterministic=True)
    b, _ = RandomPolicy(tiny, seed=7).predict(batch)
    assert a.shape == (600,) and np.array_equal(a, b)
    counts = np.bincount(a, minlength=6)
    assert counts.size == 6 and counts.min() > 60  # about 100 each
    single, _ = RandomPolicy(tiny, seed=7).predict(obs)
    assert np.asarray(single).shape == ()
