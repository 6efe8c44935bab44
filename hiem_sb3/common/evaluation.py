"""Judging policies on ObjectSearch-v0 the paper's way: a fixed, seeded list of episodes.

Every method must be judged on the same (target, start pose) pairs (the paper: 100 random
starts), so :func:`make_episodes` draws them once from a seed, :func:`save_episodes` /
:func:`load_episodes` keep them as JSON, and :func:`evaluate` replays them through
``reset(options={"target": ..., "start_pose": ...})`` for anything with an SB3-style
``predict`` (HIEM, SB3 models, :mod:`hiem_sb3.common.baselines`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from hiem_sb3.common.metrics import DEFAULT_GAMMA, METRIC_KEYS, EpisodeRecord, summarize

#: ``info`` keys :func:`evaluate` needs (ObjectSearch-v0 provides them).
REQUIRED_INFO_KEYS = ("pose", "target_name", "is_success", "start_shortest_path_length")

EPISODES_FORMAT_VERSION = 1

AnyEnv = gym.Env | VecEnv


#: how :class:`EvaluationResult`'s summary writes each metric
_SUMMARY_FORMATS = {"success_rate": ".2f", "avg_steps": ".1f", "avg_min_steps": ".1f", "spl": ".3f"}


class EvaluationResult(dict[str, Any]):
    """:func:`evaluate`'s result: a plain dict (keys, ``==``, JSON and pickling as before) that prints
    as a one-line summary, without its per-episode records (``result["episodes"]`` keeps them;
    ``dict(result)`` prints everything).
    """

    def __repr__(self) -> str:
        parts = [f"{k}={self[k]:{_SUMMARY_FORMATS.get(k, '.3f')}}" for k in METRIC_KEYS if k in self]
        if "n_episodes" in self:
            parts.append(f"n_episodes={self['n_episodes']}")
        if "per_target" in self:
            parts.append(f"per_target=[{', '.join(self['per_target'])}]")
        if "episodes" in self:
            parts.append(f"episodes=<{len(self['episodes'])} records>")
        return f"EvaluationResult({', '.join(parts)})"

    __str__ = __repr__


class PredictPolicy(Protocol):
    """Anything with SB3's ``predict`` signature."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[Any, Any]:
        """Actions for a batch of observations, and the next recurrent state.

        :param observation: a batch of observations
        :param state: the state the previous call returned (None at first)
        :param episode_start: per env, whether ``observation`` starts an episode
        :param deterministic: act greedily
        """
        ...


@dataclass(frozen=True)
class Episode:
    """One fixed evaluation episode.

    :param target: name of the target object (a ``hiem_envs.LABELS`` entry)
    :param start_pose: (cell x, cell y, heading) to start from
    """

    target: str
    start_pose: tuple[int, int, int]

    def options(self) -> dict[str, Any]:
        """The ``reset`` options that start this episode."""
        return {"target": self.target, "start_pose": self.start_pose}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-friendly dict."""
        return {"target": self.target, "start_pose": list(self.start_pose)}

    @classmethod
    def from_dict(cls, data: Any, where: str = "episode") -> Episode:
        """Build and validate an episode from ``{"target": str, "start_pose": [x, y, h]}``.

        :param data: the dict
        :param where: how error messages name it
        """
        if not isinstance(data, dict) or set(data) != {"target", "start_pose"}:
            raise ValueError(f"{where} must be a dict with exactly the keys 'target' and 'start_pose', got {data!r}")
        target, pose = data["target"], data["start_pose"]
        if not isinstance(target, str) or not target:
            raise ValueError(f"{where}: 'target' must be a label name (a non-empty string), got {target!r}")
        if (
            not isinstance(pose, list | tuple)
            or len(pose) != 3
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in pose)
        ):
            raise ValueError(f"{where}: 'start_pose' must be [cell x, cell y, heading] (3 ints), got {pose!r}")
        return cls(target, (pose[0], pose[1], pose[2]))


# -- access to the ObjectSearch env behind wrappers or a VecEnv ---------------------------------
def _check_vec_env(env: VecEnv) -> None:
    if env.num_envs != 1:
        raise ValueError(f"evaluation needs a VecEnv with exactly 1 env, got {env.num_envs}")


def _env_attr(env: AnyEnv, name: str) -> Any:
    """An attribute of the ObjectSearchEnv inside ``env`` (a gym env, wrapped or not, or a 1-env VecEnv)."""
    try:
        if isinstance(env, VecEnv):
            return env.get_attr(name, indices=[0])[0]
        return getattr(env.unwrapped, name)
    except AttributeError:
        raise TypeError(
            f"env has no attribute {name!r}: evaluation needs an ObjectSearch-v0 env "
            "(gym.make('ObjectSearch-v0', ...), wrapped or in a 1-env VecEnv)"
        ) from None


def make_episodes(env: AnyEnv, n_episodes: int, seed: int = 0) -> list[Episode]:
    """A seeded list of episodes: each target uniform over the env's targets, then its start
    pose uniform over the poses that can reach it and are not already goal poses.

    The same ``(scene, targets, seed, n_episodes)`` always gives the same list.

    :param env: an ObjectSearch-v0 env (wrapped or not) or a VecEnv of one
    :param n_episodes: how many episodes, > 0
    :param seed: seed of the draw
    """
    _check_n_episodes(n_episodes)
    if isinstance(env, VecEnv):
        _check_vec_env(env)
    from hiem_envs import LABELS

    targets: list[int] = list(_env_attr(env, "targets"))
    distances: dict[int, np.ndarray] = _env_attr(env, "distances")
    grid = _env_attr(env, "grid")
    # valid starts: reachable (distance >= 0) and not a goal (distance > 0), as reset() requires
    starts = {lab: np.flatnonzero(np.asarray(distances[lab]) > 0) for lab in targets}
    empty = [LABELS[lab] for lab, s in starts.items() if s.size == 0]
    if empty:
        raise ValueError(f"targets {empty} have no valid start pose (every reachable pose is a goal pose)")
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        lab = targets[int(rng.integers(len(targets)))]
        index = int(starts[lab][rng.integers(starts[lab].size)])
        x, y, h = grid.pose_of(index)
        episodes.append(Episode(LABELS[lab], (int(x), int(y), int(h))))
    return episodes


def save_episodes(path: str | os.PathLike[str], episodes: Sequence[Episode]) -> None:
    """Write episodes as JSON (``{"version": 1, "episodes": [{"target", "start_pose"}, ...]}``).

    :param path: the JSON file (its folder is created)
    :param episodes: the episodes
    """
    _check_episode_list(episodes)
    data = {"version": EPISODES_FORMAT_VERSION, "episodes": [e.to_dict() for e in episodes]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")


def load_episodes(path: str | os.PathLike[str]) -> list[Episode]:
    """Read episodes written by :func:`save_episodes`, validating every entry.

    :param path: the JSON file
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise ValueError(f"{path}: expected a JSON object with an 'episodes' list")
    if data.get("version") != EPISODES_FORMAT_VERSION:
        raise ValueError(f"{path}: unsupported episodes format version {data.get('version')!r}")
    items = data["episodes"]
    if not isinstance(items, list) or not items:
        raise ValueError(f"{path}: 'episodes' must be a non-empty list")
    return [Episode.from_dict(d, where=f"{path}: episode {i}") for i, d in enumerate(items)]


def _check_n_episodes(n_episodes: Any) -> None:
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer):
        raise TypeError(f"n_episodes must be an int, got {type(n_episodes).__name__}")
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be > 0, got {n_episodes}")


def _check_episode_list(episodes: Sequence[Episode]) -> None:
    if len(episodes) == 0:
        raise ValueError("episodes must not be empty")
    bad = [i for i, e in enumerate(episodes) if not isinstance(e, Episode)]
    if bad:
        raise TypeError(f"episodes must be Episode objects; entries {bad[:5]} are not (see load_episodes)")


# -- running episodes ----------------------------------------------------------------------------
def _check_info(info: dict[str, Any], where: str) -> None:
    missing = [k for k in REQUIRED_INFO_KEYS if k not in info]
    if missing:
        raise ValueError(
            f"{where}: info lacks {missing}; evaluation needs an ObjectSearch-v0 env whose info has "
            f"{list(REQUIRED_INFO_KEYS)}"
        )


def _check_start(info: dict[str, Any], episode: Episode, index: int) -> None:
    # guards against wrappers that drop reset options: the episode would silently differ
    if tuple(info["pose"]) != episode.start_pose or info["target_name"] != episode.target:
        raise RuntimeError(
            f"episode {index}: asked for {episode.target!r} from {episode.start_pose}, the env started "
            f"{info['target_name']!r} from {tuple(info['pose'])}: does a wrapper drop reset options?"
        )


def _batched(obs: Any) -> Any:
    """One observation as a batch of one, like a 1-env VecEnv would give it."""
    if isinstance(obs, dict):
        return {k: np.asarray(v)[None] for k, v in obs.items()}
    return np.asarray(obs)[None]


class _EpisodeRunner:
    """Steps one env through fixed episodes, threading the policy's recurrent state across them
    (``episode_start`` True at each first step, as SB3's ``evaluate_policy`` does)."""

    def __init__(self, policy: PredictPolicy, env: AnyEnv, deterministic: bool) -> None:
        self.policy = policy
        self.env = env
        self.deterministic = deterministic
        self.state: Any = None

    def _act(self, obs: Any, first: bool) -> np.ndarray:
        actions, self.state = self.policy.predict(
            obs, state=self.state, episode_start=np.array([first]), deterministic=self.deterministic
        )
        return np.asarray(actions).reshape(-1)[:1]

    def _reset(self, episode: Episode, index: int) -> Any:
        try:
            if isinstance(self.env, VecEnv):
                self.env.set_options([episode.options()])
                obs = self.env.reset()
                info = self.env.reset_infos[0]
            else:
                obs, info = self.env.reset(options=episode.options())
        except ValueError as e:
            raise ValueError(f"episode {index} ({episode.target!r} from {episode.start_pose}): {e}") from e
        _check_info(info, f"episode {index}, after reset")
        _check_start(info, episode, index)
        return obs

    def _step(self, action: np.ndarray) -> tuple[Any, bool, dict[str, Any]]:
        if isinstance(self.env, VecEnv):
            obs, _, dones, infos = self.env.step(action)
            # at done the VecEnv has auto-reset; infos[0] still describes the finished episode
            return obs, bool(dones[0]), infos[0]
        obs, _, terminated, truncated, info = self.env.step(action[0])
        return _batched(obs), bool(terminated or truncated), info

    def run(self, episode: Episode, index: int) -> EpisodeRecord:
        """Play one episode to its end (success or truncation) and record it.

        :param episode: the episode
        :param index: its position, for error messages
        """
        obs = self._reset(episode, index)
        if not isinstance(self.env, VecEnv):
            obs = _batched(obs)
        steps, done, first = 0, False, True
        info: dict[str, Any] = {}
        while not done:
            obs, done, info = self._step(self._act(obs, first))
            steps, first = steps + 1, False
        _check_info(info, f"episode {index}, at its end")
        return EpisodeRecord(
            target=str(info["target_name"]),
            success=bool(info["is_success"]),
            steps=steps,
            min_steps=int(info["start_shortest_path_length"]),
            start_pose=episode.start_pose,
        )


def evaluate(
    policy: PredictPolicy,
    env: AnyEnv,
    n_episodes: int = 100,
    seed: int = 0,
    episodes: Sequence[Episode] | None = None,
    deterministic: bool = True,
    gamma: float = DEFAULT_GAMMA,
    exploration_rate: float | None = None,
) -> EvaluationResult:
    """Evaluate ``policy`` on fixed episodes of an ObjectSearch-v0 env, with the paper's metrics.

    The policy always gets a batch of one observation (as from a 1-env VecEnv) and its recurrent
    ``state`` back, with ``episode_start`` True on each episode's first step. An episode ends on
    success or truncation (``max_episode_steps``, 500 by default).

    :param policy: anything with SB3-style ``predict(observation, state, episode_start, deterministic)``
    :param env: ``gym.make("ObjectSearch-v0", ...)`` (wrappers are fine if they pass reset options
        and info through) or a VecEnv of exactly one such env (uses ``set_options``)
    :param n_episodes: episodes drawn by :func:`make_episodes` when ``episodes`` is None
    :param seed: seed of that draw
    :param episodes: a fixed episode list (e.g. from :func:`load_episodes`); overrides ``n_episodes``/``seed``
    :param deterministic: passed to ``predict``
    :param gamma: discount factor of AR
    :param exploration_rate: epsilon of epsilon-greedy policies (those with an ``exploration_rate``:
        DQN, HIEM, OptionCritic) for this evaluation, restored afterwards; use it with
        ``deterministic=False`` (0.05 is the DQN paper's evaluation epsilon). None: leave it
    :return: an :class:`EvaluationResult` (a dict that prints as one line): ``success_rate``,
        ``avg_steps``, ``avg_min_steps``, ``spl``, ``avg_discounted_return``, ``n_episodes``,
        ``per_target`` (target name -> the same metrics) and ``episodes`` (one dict per episode:
        target, success, steps, min_steps, start_pose). AS/MS are NaN without successes.
    """
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must have an SB3-style predict(), got {type(policy).__name__}")
    if not isinstance(env, gym.Env | VecEnv):
        raise TypeError(f"env must be a gymnasium Env or an SB3 VecEnv, got {type(env).__name__}")
    if isinstance(env, VecEnv):
        _check_vec_env(env)
    if episodes is None:
        episodes = make_episodes(env, n_episodes, seed)
    _check_episode_list(episodes)
    runner = _EpisodeRunner(policy, env, deterministic)
    with exploration(policy, exploration_rate):
        records = [runner.run(episode, i) for i, episode in enumerate(episodes)]
    return EvaluationResult(summarize(records, gamma))


@contextmanager
def exploration(policy: Any, epsilon: float | None) -> Iterator[None]:
    """Set ``policy.exploration_rate`` to ``epsilon`` inside the block, then restore it.

    Policies without an ``exploration_rate`` (A2C, the baselines) and ``epsilon=None`` are left alone.

    :param policy: the policy
    :param epsilon: the exploration rate inside the block
    """
    if epsilon is None or not hasattr(policy, "exploration_rate"):
        yield
        return
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"exploration_rate must be in [0, 1], got {epsilon}")
    previous = policy.exploration_rate
    policy.exploration_rate = float(epsilon)
    try:
        yield
    finally:
        policy.exploration_rate = previous
