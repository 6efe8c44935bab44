"""The envs and models of the reproduction's rows: :func:`make_env`, :func:`make_vec` (with
:class:`VecHistory` and :class:`VecPredictedPerception`) and :func:`build_model`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.vector.utils import batch_space
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from hiem_envs.pooling import PooledObservation
from hiem_sb3.common.baselines import RandomPolicy
from hiem_sb3.common.extractors import INPUT_KEYS, HIEMTrunkExtractor, input_keys, wrap_history
from hiem_sb3.common.replay_ratio import replay_ratio_kwargs
from hiem_sb3.common.subgoals import HISTORY_LENGTH, default_subgoal_label_ids
from hiem_sb3.privileged import OraclePolicy
from hiem_sb3.reproduce.settings import MethodSpec, Settings, recipe_of

#: side of HIEM's and OC's downsampled maps, and of the env's per-pose pooled keys that spare them the downsampling
MAP_RESOLUTION = 10


def stacks_history(settings: Settings, kind: str) -> bool:
    """Whether a kind's env stacks the frame history: SB3's DQN and A2C need it done for them,
    HIEM, OC and HindsightDQN keep their own.

    :param settings: the run's settings (its recipe picks the DQN row's algorithm)
    :param kind: the method kind
    """
    return kind == "a2c" or (kind == "dqn" and recipe_of(settings).dqn == "sb3")


def reads_pooled_maps(settings: Settings, kind: str) -> bool:
    """Whether a kind reads the env's per-pose pooled maps: all that learn (HIEM, OC, HindsightDQN, and
    SB3's DQN and A2C through :class:`~hiem_sb3.HIEMTrunkExtractor`), the same inputs as the raw maps'.

    :param settings: the run's settings (unused: every recipe's learners read them)
    :param kind: the method kind
    """
    return kind in ("hiem", "oc", "dqn", "a2c")


def make_env(settings: Settings, kind: str, perception: bool = False) -> gym.Env:
    """One env for ``kind`` (figures, the untrained rows): SB3's DQN and A2C get HIEM's inputs with a
    4-frame history (the others stack themselves, :func:`stacks_history`) and the pooled maps of
    their training env (:class:`~hiem_envs.pooling.PooledObservation`), which SB3's policies need.

    :param settings: the run's settings
    :param kind: the method kind
    :param perception: segmentation and depth predicted from RGB instead of ground truth
    """
    env = gym.make(
        "ObjectSearch-v0",
        scene=settings.scene,
        resolution=settings.resolution,
        max_episode_steps=settings.max_episode_steps,
        cache="disk",  # every env after the first reads the rendered poses back instead of rendering them
    )
    if perception:
        from hiem_envs.perception import PredictedPerception

        env = PredictedPerception(env)
    if not stacks_history(settings, kind):
        return env
    if reads_pooled_maps(settings, kind) and not perception:
        env = PooledObservation(env, MAP_RESOLUTION)
    return wrap_history(env)


class VecHistory(VecEnvWrapper):
    """:func:`~hiem_sb3.wrap_history` for a VecEnv: HIEM's inputs (segmentation, depth, target, and the
    env's pooled maps where it has them), the last ``history`` observations stacked.

    The observation space is ``wrap_history``'s, so a model trained on it also runs on one
    wrapped env. As ``FrameStackObservation(padding_type="reset")`` does (and unlike SB3's
    ``VecFrameStack``, which pads with zeros and cannot stack the ``Discrete`` target), an
    episode's first observation fills the history; ``terminal_observation`` is stacked too.

    :param venv: an ``ObjectSearch-v0`` VecEnv
    :param history: stacked observations (4 in the paper)
    """

    def __init__(self, venv: VecEnv, history: int = HISTORY_LENGTH) -> None:
        space = venv.observation_space
        if not isinstance(space, spaces.Dict) or not all(k in space.spaces for k in INPUT_KEYS):
            raise ValueError(f"VecHistory needs an ObjectSearch-v0 Dict observation space, got {space}")
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f"history must be an int >= 1, got {history!r}")
        keys = input_keys(space)
        single = spaces.Dict({k: space[k] for k in keys})
        super().__init__(venv, observation_space=batch_space(single, history))
        self.history = history
        self._stack = {
            k: np.zeros((venv.num_envs, history, *(space[k].shape or ())), dtype=space[k].dtype) for k in keys
        }

    def _stacked(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._stack.items()}

    def get_state(self) -> dict[str, np.ndarray]:
        """The stacked histories (for checkpoints: :func:`~hiem_sb3.common.checkpoints.vec_env_state`)."""
        return self._stacked()

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`get_state`.

        :param state: from :meth:`get_state`
        """
        for k, stack in self._stack.items():
            stack[:] = state[k]

    def reset(self) -> VecEnvObs:
        """Reset the wrapped VecEnv; each history is its first observation, repeated."""
        obs = self.venv.reset()
        assert isinstance(obs, dict)
        for k, stack in self._stack.items():
            stack[:] = np.asarray(obs[k])[:, None]
        return self._stacked()

    def step_wait(self) -> VecEnvStepReturn:
        """Step, push the new observations; where an episode ended, stack its terminal observation
        and start the new episode's history from its reset observation."""
        obs, rewards, dones, infos = self.venv.step_wait()
        assert isinstance(obs, dict)
        for k, stack in self._stack.items():
            stack[:, :-1] = stack[:, 1:]
            stack[:, -1] = obs[k]
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                ended = {}
                for k, stack in self._stack.items():
                    ended[k] = stack[i].copy()
                    ended[k][-1] = terminal[k]
                infos[i]["terminal_observation"] = ended
            for k, stack in self._stack.items():
                stack[i] = np.asarray(obs[k])[i]
        return self._stacked(), rewards, dones, infos


class VecPredictedPerception(VecEnvWrapper):
    """Segmentation and depth predicted from ``rgb`` (as :class:`~hiem_envs.perception.PredictedPerception`,
    whose memoised predictions it shares) on every observation of a VecEnv, terminal ones included.

    :param venv: an ``ObjectSearch-v0`` VecEnv (without the pooled keys, which are ground truth)
    :param perception: the single-env wrapper whose ``predict`` is used
    """

    def __init__(self, venv: VecEnv, perception: Any) -> None:
        super().__init__(venv)
        self.perception = perception

    def get_state(self) -> dict[str, Any]:
        """Nothing: the predictions are functions of the observations (for checkpoints)."""
        return {}

    def set_state(self, state: dict[str, Any]) -> None:
        """Nothing to restore (:meth:`get_state`).

        :param state: from :meth:`get_state`
        """

    def _predicted(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(obs)
        seg, depth = zip(*(self.perception.predict(np.asarray(rgb)) for rgb in np.asarray(obs["rgb"])), strict=True)
        out["segmentation"], out["depth"] = np.stack(seg), np.stack(depth)
        return out

    def reset(self) -> VecEnvObs:
        """Reset, with predicted perception."""
        obs = self.venv.reset()
        assert isinstance(obs, dict)
        return self._predicted(obs)

    def step_wait(self) -> VecEnvStepReturn:
        """Step, with predicted perception (terminal observations included)."""
        obs, rewards, dones, infos = self.venv.step_wait()
        assert isinstance(obs, dict)
        for i in np.flatnonzero(dones):
            terminal = infos[i].get("terminal_observation")
            if terminal is not None:
                single = {k: np.asarray(v)[None] for k, v in terminal.items()}
                infos[i]["terminal_observation"] = {k: v[0] for k, v in self._predicted(single).items()}
        return self._predicted(obs), rewards, dones, infos


def base_vec_env(venv: VecEnv) -> VecEnv:
    """The innermost VecEnv under SB3 ``VecEnvWrapper`` layers (where ``set_options`` takes effect)."""
    while isinstance(venv, VecEnvWrapper):
        venv = venv.venv
    return venv


def make_vec(settings: Settings, spec: MethodSpec, n_envs: int, seed: int, perception: Any = None) -> VecEnv:
    """The VecEnv of a row (:func:`hiem_sb3.make_vec_env`): HIEM and OC read the env's per-pose pooled
    maps, DQN and A2C get :class:`VecHistory`, the perception row :class:`VecPredictedPerception`.

    :param settings: the run's settings
    :param spec: the row
    :param n_envs: sub-envs
    :param seed: seed of the first reset
    :param perception: for ``spec.perception``: a :class:`~hiem_envs.perception.PredictedPerception` env
    """
    from hiem_sb3 import make_vec_env

    kwargs: dict[str, Any] = {
        "scene": settings.scene,
        "resolution": settings.resolution,
        "max_episode_steps": settings.max_episode_steps,
        "cache": "disk",
    }
    if reads_pooled_maps(settings, spec.kind) and not spec.perception:  # pooled maps are ground truth
        kwargs["pooled_resolution"] = MAP_RESOLUTION
    venv = make_vec_env("ObjectSearch-v0", n_envs=n_envs, seed=seed, env_kwargs=kwargs)
    if spec.perception:
        if perception is None:
            raise ValueError(f"row {spec.label!r} needs a PredictedPerception env (perception=)")
        venv = VecPredictedPerception(venv, perception)
    return VecHistory(venv) if stacks_history(settings, spec.kind) else venv


def build_model(spec: MethodSpec, settings: Settings, env: Any, seed: int = 0) -> Any:
    """The (untrained) policy of a row, on its training VecEnv (the evaluation env for the untrained rows).

    The off-policy rows update at ``settings.replay_ratio`` (:func:`replay_ratio_kwargs` for the
    env's ``num_envs``); their replay holds ``settings.buffer_size`` transitions in all.

    :param spec: the row
    :param settings: the run's settings
    :param env: its training env
    :param seed: the run's seed
    """
    s = settings
    if spec.kind == "oracle":
        return OraclePolicy(env)
    if spec.kind == "random":
        return RandomPolicy(env, seed=seed)
    n_envs = int(getattr(env, "num_envs", 1))
    knobs = replay_ratio_kwargs(s.replay_ratio, n_envs, s.batch_size)
    off_policy: dict[str, Any] = {
        "learning_rate": s.learning_rate,
        "learning_starts": s.learning_starts,
        "target_update_interval": s.target_update_interval,
        "seed": seed,
        **knobs,
    }
    trunk = {
        "features_extractor_class": HIEMTrunkExtractor,
        "features_extractor_kwargs": {"hidden": s.hidden},
        "net_arch": [],
    }
    recipe = recipe_of(s)
    if spec.kind == "dqn" and recipe.dqn == "hindsight":
        from hiem_sb3 import HindsightDQN

        ratio = s.replay_ratio if recipe.dqn_replay_ratio is None else recipe.dqn_replay_ratio
        # HindsightDQN's own defaults (learning rate, target period, exploration) are the recipe's
        knobs = replay_ratio_kwargs(ratio, n_envs, s.batch_size)
        kwargs = {"seed": seed, "learning_starts": s.learning_starts, **knobs}
        return HindsightDQN(
            "MultiInputPolicy",
            env,
            buffer_size=recipe.dqn_buffer_size or s.dqn_buffer_size,
            policy_kwargs={"net_arch": s.hidden, "resolution": MAP_RESOLUTION},
            **{**kwargs, **recipe.dqn_kwargs, **spec.kwargs},
        )
    if spec.kind == "dqn":
        return DQN(
            "MultiInputPolicy",
            env,
            policy_kwargs={**trunk, "optimizer_class": th.optim.RMSprop},
            max_grad_norm=40.0,
            buffer_size=s.dqn_buffer_size,
            exploration_fraction=s.exploration_fraction,
            **off_policy,
            **spec.kwargs,
        )
    if spec.kind == "a2c":  # A3C's asynchronous workers, synchronised; A2C uses RMSProp already
        return A2C(
            "MultiInputPolicy",
            env,
            learning_rate=s.learning_rate,
            n_steps=s.a2c_n_steps,
            max_grad_norm=40.0,
            policy_kwargs=trunk,
            seed=seed,
            **spec.kwargs,
        )
    from hiem_sb3 import HIEM, OptionCritic

    policy_kwargs: dict[str, Any] = {"net_arch": s.hidden, "resolution": MAP_RESOLUTION}
    if spec.kind == "oc":
        return OptionCritic(
            "MultiInputPolicy",
            env,
            buffer_size=s.buffer_size,
            exploration_fraction=s.exploration_fraction,
            policy_kwargs=policy_kwargs,
            **off_policy,
            **spec.kwargs,
        )
    if spec.kind != "hiem":
        raise ValueError(f"unknown method kind {spec.kind!r}")
    if not recipe.door_frames:
        n_labels = int(env.observation_space["target"].n)
        policy_kwargs["subgoal_label_ids"] = default_subgoal_label_ids(n_labels, door_frames=False)
    return HIEM(
        "MultiInputPolicy",
        env,
        buffer_size=s.buffer_size,
        concurrent_learner=s.concurrent_learner,
        alpha_warmup_episodes=s.alpha_warmup_episodes,
        alpha_decay_episodes=s.decay_episodes,
        exploration_decay_episodes=s.decay_episodes,
        policy_kwargs=policy_kwargs,
        **off_policy,
        **{**recipe.hiem_kwargs, **spec.kwargs},
    )
