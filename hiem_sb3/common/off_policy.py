"""What HIEM and OptionCritic share: an SB3 off-policy algorithm on ObjectSearch-v0's dict inputs."""

from __future__ import annotations

import inspect
import io
import json
import math
import os
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv, VecTransposeImage

from hiem_envs.memory import check_memory
from hiem_sb3.common.buffers import HIEMFrame, HIEMReplayBuffer, unit_float
from hiem_sb3.common.frames import configure_threads, make_frame, max_depth_of
from hiem_sb3.common.staged import check_parts, copy_optimizer_state, copy_parts, load_source, set_frozen
from hiem_sb3.common.subgoals import HISTORY_LENGTH
from hiem_sb3.common.vec_env import ShallowVecTransposeImage

StateT = TypeVar("StateT", bound=tuple[Any, ...])
SelfAlgo = TypeVar("SelfAlgo", bound="ObjectSearchOffPolicyAlgorithm")

#: what a saved model's ``buffer_size`` counts. Saves without this key are from before 0.1.0's
#: change, when it counted transitions per env: :meth:`ObjectSearchOffPolicyAlgorithm.load` converts them
BUFFER_SIZE_COUNTS = "total"


def _is_integer(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


def check_range(
    owner: str,
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    integer: bool = False,
    low_open: bool = False,
    or_none: bool = False,
    also: str = "",
) -> None:
    """Raise a ``ValueError`` naming ``name``, ``value`` and the valid range unless ``value`` lies in it.

    :param owner: the class whose argument it is, for the message
    :param name: the argument
    :param value: its value
    :param low: the lower bound (None: none)
    :param high: the upper bound, always included (None: none)
    :param integer: the value must be an integer (bools are not)
    :param low_open: the lower bound is excluded
    :param or_none: None is valid too
    :param also: other valid values, as the message should add them (``"or -1"``)
    """
    if value is None and or_none:
        return
    kind = "an integer" if integer else "a number"
    if low is not None and high is not None:
        valid = f"{kind} in {'(' if low_open else '['}{low:g}, {high:g}]"
    elif low is not None:
        valid = f"{kind} {'>' if low_open else '>='} {low:g}"
    else:
        valid = kind
    valid += "".join(f" {extra}" for extra in (also, "or None" if or_none else "") if extra)
    ok = (_is_integer(value) if integer else _is_number(value)) and not math.isnan(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        raise ValueError(f"{owner}: {name} must be {valid}, got {value!r}")


def check_learning_rate(owner: str, learning_rate: Any) -> None:
    """A learning rate is a finite number > 0, or a schedule whose rates at both ends are finite and >= 0.

    :param owner: the class whose argument it is, for the message
    :param learning_rate: the constant or the schedule (progress_remaining -> rate)
    """
    if not callable(learning_rate):
        check_range(owner, "learning_rate", learning_rate, 0, low_open=True, also="or a schedule")
        if not math.isfinite(learning_rate):
            raise ValueError(f"{owner}: learning_rate must be a finite number > 0 or a schedule, got {learning_rate!r}")
        return
    for progress in (1.0, 0.0):
        rate = learning_rate(progress)
        if not _is_number(rate) or not math.isfinite(rate) or rate < 0:
            raise ValueError(
                f"{owner}: learning_rate must be a number > 0 or a schedule of rates >= 0; the schedule "
                f"gives {rate!r} at progress_remaining={progress}"
            )


def check_train_freq(owner: str, train_freq: Any) -> None:
    """``train_freq`` is an integer >= 1 or ``(n >= 1, "step" | "episode")``, as SB3 reads it.

    :param owner: the class whose argument it is, for the message
    :param train_freq: the value
    """
    units = [unit.value for unit in TrainFrequencyUnit]
    also = f"or (n, unit) with n an integer >= 1 and unit one of {units}"
    if not isinstance(train_freq, tuple | list):
        check_range(owner, "train_freq", train_freq, 1, integer=True, also=also)
        return
    n, unit = train_freq if len(train_freq) == 2 else (0, None)
    if not (_is_integer(n) and n >= 1 and getattr(unit, "value", unit) in units):
        raise ValueError(f"{owner}: train_freq must be an integer >= 1 {also}, got {train_freq!r}")


def base_arguments(arguments: Mapping[str, Any]) -> dict[str, Any]:
    """The keyword arguments of :class:`ObjectSearchOffPolicyAlgorithm` among an algorithm's own.

    :param arguments: the algorithm's constructor arguments by name (its ``locals()`` before it
        assigns any of them); those the base does not take are left out, and the base's defaults
        fill in those it lacks
    :return: the ones to pass to the base, by keyword
    """
    return {name: arguments[name] for name in _BASE_ARGUMENTS if name in arguments}


def _saved_data(path: str | Path | io.BufferedIOBase) -> dict[str, Any] | None:
    """The JSON ``data`` of a saved model (as SB3's ``load`` finds the file), None where it cannot be read."""
    try:
        if not isinstance(path, str | os.PathLike):
            source: Any = path
        else:
            source = Path(path)
            if not source.exists() and source.suffix != ".zip":
                source = Path(f"{path}.zip")
        with zipfile.ZipFile(source) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None  # SB3's load reports what is wrong with the file
    return data if isinstance(data, dict) else None


class ObjectSearchOffPolicyAlgorithm(OffPolicyAlgorithm):
    """Base of :class:`~hiem_sb3.HIEM`, :class:`~hiem_sb3.OptionCritic` and :class:`~hiem_sb3.HindsightDQN`.

    Each reads the ``segmentation``, ``depth`` and ``target`` observations, downsamples them to
    per-label maps (:func:`~hiem_sb3.common.frames.make_frame`), keeps a frame history in the
    ``state`` that ``predict`` returns, and stores frames once in its replay buffer (a
    :class:`HIEMReplayBuffer`; HindsightDQN's ``HindsightReplayBuffer``).
    Subclasses build their policy in ``_setup_model`` and then call :meth:`_setup_replay`. Each
    takes these arguments in its own signature, with its own defaults, and hands them on with
    ``super().__init__(policy, env, **base_arguments(locals()))`` (:func:`base_arguments`).

    :param policy: policy class or alias (resolved here: SB3 refuses "CnnPolicy" for Dict spaces)
    :param env: the env (or VecEnv, or its registered id)
    :param learning_rate: learning rate, constant or schedule
    :param buffer_size: replay capacity in transitions, all envs together (as SB3's): each env keeps
        ``max(buffer_size // n_envs, 1)``
    :param learning_starts: env steps before the first update
    :param batch_size: minibatch size
    :param tau: soft update coefficient of the target networks (1 = hard copy)
    :param gamma: discount factor
    :param train_freq: update every ``train_freq`` steps or ``(n, "episode")``
    :param gradient_steps: gradient steps per update
    :param replay_buffer_class: replay buffer class (default :class:`HIEMReplayBuffer`)
    :param replay_buffer_kwargs: extra replay buffer arguments
    :param num_threads: ``torch.set_num_threads`` at construction (see
        :func:`~hiem_sb3.common.frames.configure_threads`)
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: log directory for TensorBoard
    :param policy_kwargs: policy arguments
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device
    """

    replay_buffer: HIEMReplayBuffer  # type: ignore[assignment]
    #: policy parts that ``learn`` leaves as they are (:meth:`init_from`); saved with the model
    frozen_parts: tuple[str, ...] = ()
    #: attribute -> the behaviour before it existed, which a model saved without it loads with
    attributes_before: ClassVar[dict[str, Any]] = {}
    resolution: int
    history: int
    n_labels: int
    max_depth: float

    def __init__(
        self,
        policy: str | type[BasePolicy],
        env: GymEnv | str,
        *,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 10_000,
        learning_starts: int = 1_000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        num_threads: int | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
    ) -> None:
        # SB3 checks none of these, and some fail only deep inside learn(): refuse them before anything is built
        owner = type(self).__name__
        check_learning_rate(owner, learning_rate)
        check_train_freq(owner, train_freq)
        ranges: tuple[tuple[str, Any, float | None, float | None, dict[str, Any]], ...] = (
            ("buffer_size", buffer_size, 1, None, {"integer": True}),
            ("learning_starts", learning_starts, 0, None, {"integer": True}),
            ("batch_size", batch_size, 1, None, {"integer": True}),
            ("tau", tau, 0, 1, {"low_open": True}),
            ("gamma", gamma, 0, 1, {}),
            ("stats_window_size", stats_window_size, 1, None, {"integer": True}),
            ("num_threads", num_threads, 0, None, {"integer": True, "or_none": True}),
        )
        for name, number, low, high, options in ranges:
            check_range(owner, name, number, low, high, **options)
        if gradient_steps != -1:
            check_range(owner, "gradient_steps", gradient_steps, 1, integer=True, also="or -1 (one per env step)")
        configure_threads(num_threads)
        if isinstance(policy, str):
            policy = self._get_policy_from_name(policy)
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            tuple(train_freq) if isinstance(train_freq, list) else train_freq,  # a YAML list
            gradient_steps,
            action_noise=None,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
            supported_action_spaces=(spaces.Discrete,),
        )
        self.buffer_size_counts = BUFFER_SIZE_COUNTS  # saved with the model (see load)
        self._train_state: Any = None  # the training loop's hierarchy (a predict state)
        self._step_cache: dict[str, Any] = {}  # what _sample_action hands to _store_transition
        self._check_memory()

    #: fully connected layers whose input is a whole frame stack (HIEM: 3 networks x 2 inputs x
    #: online and target), each with weights, gradients and optimiser state: the networks' share
    #: of memory that grows with ``history`` x ``resolution``^2
    _STACK_LAYERS = 12

    def _check_memory(self) -> None:
        """Refuse a ``buffer_size`` or ``history`` whose replay buffer and networks would not fit,
        before either is built (:func:`hiem_envs.memory.check_memory`)."""
        space = getattr(self, "observation_space", None)  # absent in load(), which checks nothing new
        if not isinstance(space, spaces.Dict) or not isinstance(space.spaces.get("target"), spaces.Discrete):
            return  # the subclass refuses the space itself
        kwargs = self.policy_kwargs
        res = int(kwargs.get("resolution", 10))
        hidden = kwargs.get("net_arch", 256)
        hidden = int(hidden) if isinstance(hidden, int | np.integer) else 256
        n_labels = int(space["target"].n)  # type: ignore[attr-defined]
        n_envs = self.n_envs

        def need(buffer_size: int, history: int) -> int:
            nets = self._STACK_LAYERS * 3 * 4 * history * res * res * hidden
            return nets + HIEMReplayBuffer.memory_needed(buffer_size, n_envs, res, history, n_labels, n_labels + 1)

        check_memory(
            need,
            {"buffer_size": int(self.buffer_size), "history": int(kwargs.get("history", HISTORY_LENGTH))},
            f"{type(self).__name__}'s replay buffer and networks ({n_envs} envs, {res} x {res} maps)",
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfAlgo],
        path: str | Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfAlgo:
        """SB3's ``load``. A model saved when ``buffer_size`` counted transitions per env (before
        0.1.0, as the shipped agents were) keeps that many per env: its number is multiplied by the
        envs it is loaded with. A save without an attribute of :attr:`attributes_before` gets that
        attribute's value from before it existed.

        :param path: the saved model
        :param env: the env to attach (its ``num_envs`` becomes the model's)
        :param device: torch device
        :param custom_objects: saved attributes to replace, as SB3's
        :param print_system_info: print the saving and the current system's versions
        :param force_reset: reset the env before training
        :param kwargs: attributes to set on the loaded model
        """
        data = _saved_data(path)
        for name, value in cls.attributes_before.items():
            if data is not None and name not in data and name not in kwargs:
                kwargs[name] = value
        if "buffer_size" not in kwargs:
            if data is not None and "buffer_size_counts" not in data and _is_integer(data.get("buffer_size")):
                if env is None:
                    n_envs = int(data.get("n_envs", 1))
                else:
                    n_envs = env.num_envs if isinstance(env, VecEnv) else 1
                kwargs["buffer_size"] = int(data["buffer_size"]) * n_envs
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)

    # ------------------------------------------------------------------ staged training
    def init_from(
        self: SelfAlgo,
        source: str | os.PathLike[str] | BaseAlgorithm,
        parts: Sequence[str],
        freeze: Sequence[str] = (),
        optimizer_state: bool = False,
    ) -> SelfAlgo:
        """Start from parts of a saved model, and freeze some: the authors' staged training.

        For example the HIEM stage of the paper, from an h-DQN with its proxy frozen:
        ``HIEM("CnnPolicy", env).init_from("hdqn.zip", parts=("high", "proxy"), freeze=("proxy",))``.
        Parts are dotted module paths of the policy (HIEM: ``"high"``, ``"low"``, ``"proxy"``, or a
        piece such as ``"high.term_head"``); each one's target network is copied too. Frozen parts
        get no gradient in ``learn`` and stay frozen through ``save`` / ``load``.

        :param source: a model of the same class and sizes, or the path of its saved ``.zip``
        :param parts: parts to copy
        :param freeze: parts to freeze (copied or not)
        :param optimizer_state: also copy the copied parameters' optimiser state (RMSprop's running
            averages), as the authors' restore of every variable did; False: it starts afresh
        :return: this model, so that the call chains
        """
        parts, frozen = check_parts(self.policy, parts), check_parts(self.policy, freeze)
        src = load_source(source, type(self))
        copy_parts(self.policy, src.policy, parts)
        if optimizer_state:
            copy_optimizer_state(self, src, parts)
        self.frozen_parts = tuple(dict.fromkeys((*self.frozen_parts, *frozen)))
        set_frozen(self.policy, self.frozen_parts)
        return self

    def set_parameters(
        self,
        load_path_or_dict: str | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``; then the frozen parts are frozen again (``load`` calls this).

        :param load_path_or_dict: saved model or dict of parameters
        :param exact_match: require every parameter
        :param device: torch device
        """
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        self.frozen_parts = tuple(self.frozen_parts)  # SB3's JSON save turns tuples into lists
        set_frozen(self.policy, self.frozen_parts)

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """SB3's, with :class:`~hiem_sb3.common.vec_env.ShallowVecTransposeImage` where SB3 puts its
        ``VecTransposeImage`` (for the ``rgb`` key, which these algorithms never read): the same
        observations and spaces, without a deep copy of every observation at every step.

        :param env: the env
        :param verbose: 1 prints the wrappers used
        :param monitor_wrapper: wrap a single env in a ``Monitor``
        """
        wrapped = OffPolicyAlgorithm._wrap_env(env, verbose, monitor_wrapper)
        if type(wrapped) is VecTransposeImage:
            return ShallowVecTransposeImage(wrapped.venv)
        return wrapped

    # ------------------------------------------------------------------ set-up
    def _setup_replay(self, n_subgoals: int) -> None:
        """Read the input sizes off the built policy and make the replay buffer.

        :param n_subgoals: values of the buffer's sub-goal column (HIEM's sub-goals, OC's options)
        """
        self.resolution = int(self.policy.resolution)  # type: ignore[arg-type]
        self.history = int(self.policy.history)  # type: ignore[arg-type]
        self.n_labels = int(self.policy.n_labels)  # type: ignore[arg-type]
        self.max_depth = max_depth_of(self.observation_space)
        if self.replay_buffer_class is None:
            self.replay_buffer_class = HIEMReplayBuffer
        if self.replay_buffer is None:
            buffer_kwargs: dict[str, Any] = {
                "resolution": self.resolution,
                "history": self.history,
                "n_subgoals": n_subgoals,
            }
            if issubclass(self.replay_buffer_class, HIEMReplayBuffer):
                buffer_kwargs["gamma"] = self.gamma  # of the observed returns
            buffer_kwargs.update(self.replay_buffer_kwargs)
            self.replay_buffer = self.replay_buffer_class(  # type: ignore[assignment]
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                **buffer_kwargs,
            )
        self._convert_train_freq()

    def initial_state(self, n_envs: int = 1) -> Any:
        """An empty ``predict`` state for ``n_envs`` envs (``predict`` makes one when ``state=None``).

        :param n_envs: number of envs
        """
        raise NotImplementedError

    def _reset_training_state(self) -> None:
        """Start the training loop's hierarchy afresh (on ``learn(reset_num_timesteps=True)``)."""
        self._train_state = self.initial_state(self.n_envs)
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self.replay_buffer._episode_start[:] = True

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if reset_num_timesteps or self._train_state is None:
            self._reset_training_state()
        return result

    # --------------------------------------------------------------- observations
    def _frame(self, obs: dict[str, np.ndarray]) -> tuple[HIEMFrame, np.ndarray]:
        """Downsampled uint8 frame of a batched raw observation, and full-resolution label shares."""
        return make_frame(obs, self.n_labels, self.resolution, self.max_depth)

    def _as_tensors(self, seg: np.ndarray, depth: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        """uint8 frame histories as float tensors in [0, 1]."""
        return unit_float(seg, self.device), unit_float(depth, self.device)

    def _predict_inputs(
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None,
        episode_start: np.ndarray | None,
        state_class: type[StateT],
    ) -> tuple[dict[str, np.ndarray], StateT, np.ndarray, bool]:
        """``predict``'s inputs as a batch: observations, a copied state, episode starts, whether batched.

        :param observation: one raw ObjectSearch-v0 observation or a VecEnv batch
        :param state: the state ``predict`` returned last (None at the start)
        :param episode_start: per env, whether ``observation`` starts an episode
        :param state_class: the algorithm's state tuple
        """
        if not isinstance(observation, dict) or "segmentation" not in observation:
            raise ValueError(f"{type(self).__name__}.predict needs the ObjectSearch-v0 dict observation")
        vectorized = np.asarray(observation["segmentation"]).ndim == 3
        obs = observation if vectorized else {k: np.asarray(v)[None] for k, v in observation.items()}
        n = np.asarray(obs["segmentation"]).shape[0]
        if state is None:
            return obs, self.initial_state(n), np.ones(n, dtype=bool), vectorized
        copied = state_class(*(np.array(s, copy=True) for s in state))
        starts = np.zeros(n, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        return obs, copied, starts, vectorized

    @staticmethod
    def _next_observations(
        new_obs: dict[str, np.ndarray], dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> dict[str, np.ndarray]:
        """The observations that followed each action: a VecEnv's terminal observation where an episode ended.

        :param new_obs: the VecEnv's observations (reset ones where ``dones``)
        :param dones: per env, whether its episode ended
        :param infos: the VecEnv's infos
        """
        ended = [i for i in np.flatnonzero(dones) if infos[i].get("terminal_observation") is not None]
        if not ended:
            return new_obs  # read only: no copy needed
        next_obs = {key: np.array(value, copy=True) for key, value in new_obs.items()}
        for i in ended:
            for key in next_obs:
                next_obs[key][i] = infos[i]["terminal_observation"][key]
        return next_obs

    @staticmethod
    def _terminated(dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
        """Per env, whether the episode really ended (time-outs excluded)."""
        truncated = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=bool)
        return np.asarray(dones, dtype=bool) & ~truncated

    # --------------------------------------------------------------- save / load
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_train_state", "_step_cache"]


#: the base's keyword-only arguments (all but ``policy`` and ``env``), which :func:`base_arguments` hands on
_BASE_ARGUMENTS = tuple(
    name
    for name, parameter in inspect.signature(ObjectSearchOffPolicyAlgorithm.__init__).parameters.items()
    if parameter.kind is inspect.Parameter.KEYWORD_ONLY
)
