"""SB3's ``VecEnv`` over ObjectSearch-v0's native vector env, and ``make_vec_env`` to build it.

:func:`make_vec_env` has the signature of SB3's own
:func:`stable_baselines3.common.env_util.make_vec_env`, but where SB3 builds ``n_envs``
separate envs in a ``DummyVecEnv`` (each its own scene build, render pass and observation
cache), it builds one :class:`~hiem_envs.envs.vector.ObjectSearchVectorEnv` that all sub-envs
share, and wraps it in :class:`ObjectSearchVecEnv` (SB3's ``VecEnv`` API, with ``Monitor``'s
``info["episode"]`` at episode ends).

Step for step it returns what SB3's ``make_vec_env("ObjectSearch-v0", ...)`` returns with the
same seed and actions: the reset observation where an episode ended, the last one in
``info["terminal_observation"]``, ``info["TimeLimit.truncated"]``, and the ended episode's info
in ``infos`` with the new episode's in ``reset_infos``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env import VecEnv, VecTransposeImage
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from hiem_envs.envs.vector import ObjectSearchVectorEnv

ENV_ID = "ObjectSearch-v0"


def _info_dicts(info: dict[str, Any], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Gymnasium's vector info (arrays) -> one dict per sub-env, with Python scalars as a single env gives."""
    columns = [info[k].tolist() for k in keys]
    return [dict(zip(keys, row, strict=True)) for row in zip(*columns, strict=True)]


class ObjectSearchVecEnv(VecEnv):
    """SB3 ``VecEnv`` API over an :class:`ObjectSearchVectorEnv` in same-step autoreset mode.

    ``get_attr`` / ``env_method`` reach the shared ``ObjectSearchEnv`` as each sub-env sees it
    (its pose and target: :meth:`ObjectSearchVectorEnv.sub_env`), so :func:`hiem_sb3.evaluate`
    and the Oracle work on it. ``set_attr`` sets an attribute of the shared env, so only for all
    sub-envs at once.

    It is its own ``Monitor`` (``info["episode"] = {"r", "l", "t"}`` at each episode end, and a
    CSV file with ``filename``), so that ``reset_infos``, which SB3's ``VecEnvWrapper`` classes do not
    pass on, stay readable.

    :param vector_env: the native vector env (``autoreset_mode="SameStep"``)
    :param filename: the monitor CSV file (as ``Monitor``'s; None: no file)
    :param info_keywords: info keys also written to ``info["episode"]`` and the file
    """

    def __init__(
        self, vector_env: ObjectSearchVectorEnv, filename: str | None = None, info_keywords: tuple[str, ...] = ()
    ) -> None:
        if not isinstance(vector_env, ObjectSearchVectorEnv):
            raise TypeError(f"vector_env must be an ObjectSearchVectorEnv, got {type(vector_env).__name__}")
        if vector_env.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"ObjectSearchVecEnv needs autoreset_mode='SameStep' (SB3's semantics), "
                f"got {vector_env.autoreset_mode.value!r}"
            )
        self.vector_env = vector_env
        self.render_mode = vector_env.render_mode
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)
        self._actions: np.ndarray | None = None
        self._info_keys: list[str] = []
        self.info_keywords = tuple(info_keywords)
        self.t_start = time.time()
        self.results_writer = (
            ResultsWriter(filename, header={"t_start": self.t_start, "env_id": ENV_ID}, extra_keys=self.info_keywords)
            if filename is not None
            else None
        )
        self._returns = np.zeros(self.num_envs, dtype=np.float64)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    def reset(self) -> VecEnvObs:
        """Reset every sub-env with the seeds of :meth:`seed` and the options of :meth:`set_options` (once)."""
        options: dict[str, Any] = {}
        for key in ("target", "start_pose"):
            values = [(opts or {}).get(key) for opts in self._options]
            if any(v is not None for v in values):
                options[key] = values
        extra = {k for opts in self._options for k in (opts or {})} - {"target", "start_pose"}
        if extra:
            raise ValueError(f"unknown reset options {sorted(extra)}; valid options: 'target', 'start_pose'")
        obs, info = self.vector_env.reset(seed=list(self._seeds), options=options)
        self._info_keys = [k for k in info if not k.startswith("_")]
        self.reset_infos = _info_dicts(info, self._info_keys)
        self._returns[:], self._lengths[:] = 0.0, 0
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions of the next :meth:`step_wait`.

        :param actions: ``(num_envs,)`` integer actions
        """
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every sub-env; ended ones are reset at once (SB3's ``terminal_observation`` semantics)."""
        if self._actions is None:
            raise RuntimeError("step_async() must be called before step_wait()")
        actions, self._actions = self._actions.reshape(self.num_envs), None
        obs, rewards, terminated, truncated, info = self.vector_env.step(actions)
        dones = terminated | truncated
        keys = self._info_keys
        infos = _info_dicts(info, keys)
        timeouts = (truncated & ~terminated).tolist()
        for i in np.flatnonzero(~dones).tolist():
            infos[i]["TimeLimit.truncated"] = timeouts[i]
        self._returns += rewards
        self._lengths += 1
        if "final_info" in info:
            final, final_obs = info["final_info"], info["final_obs"]
            now = round(time.time() - self.t_start, 6)
            for i in np.flatnonzero(dones).tolist():
                self.reset_infos[i] = infos[i]
                ended = {k: final[k][i].item() if isinstance(final[k][i], np.generic) else final[k][i] for k in keys}
                episode = {"r": round(float(self._returns[i]), 6), "l": int(self._lengths[i]), "t": now}
                for key in self.info_keywords:
                    episode[key] = ended[key]
                if self.results_writer is not None:
                    self.results_writer.write_row(episode)
                ended["episode"] = episode
                ended["TimeLimit.truncated"] = timeouts[i]
                ended["terminal_observation"] = final_obs[i]
                infos[i] = ended
            self._returns[dones], self._lengths[dones] = 0.0, 0
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        """Close the shared env and the monitor file (twice is fine)."""
        self.vector_env.close()
        if self.results_writer is not None:
            self.results_writer.close()
            self.results_writer = None

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The RGB view of every sub-env."""
        frames = self.vector_env.render()
        return [None] * self.num_envs if frames is None else list(frames)

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        return list(self._get_indices(indices))

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of the env as each sub-env in ``indices`` sees it.

        :param attr_name: attribute name
        :param indices: sub-envs (default all)
        """
        if attr_name == "render_mode":
            return [self.render_mode for _ in self._indices(indices)]
        if attr_name in ("np_random", "np_random_seed"):
            values = self.vector_env.get_attr(attr_name)
            return [values[i] for i in self._indices(indices)]
        out = []
        for i in self._indices(indices):
            with self.vector_env.sub_env(i) as env:
                out.append(getattr(env, attr_name))
        return out

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the shared env: all sub-envs at once (``indices`` None or all of them).

        :param attr_name: attribute name
        :param value: its new value
        :param indices: must cover every sub-env
        """
        if sorted(self._indices(indices)) != list(range(self.num_envs)):
            raise ValueError(
                "set_attr on ObjectSearchVecEnv sets an attribute of the env that all sub-envs share: "
                "pass indices=None (all sub-envs)"
            )
        setattr(self.vector_env.env, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """Call a method of the env as each sub-env in ``indices`` sees it.

        :param method_name: method name
        :param method_args: positional arguments
        :param indices: sub-envs (default all)
        :param method_kwargs: keyword arguments
        """
        out = []
        for i in self._indices(indices):
            with self.vector_env.sub_env(i) as env:
                out.append(getattr(env, method_name)(*method_args, **method_kwargs))
        return out

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """True only for ``Monitor``, whose ``info["episode"]`` this VecEnv provides (the sub-envs are
        not ``gym.Env`` objects, so they have no wrappers).

        :param wrapper_class: the wrapper asked about
        :param indices: sub-envs (default all)
        """
        return [issubclass(wrapper_class, Monitor) for _ in self._indices(indices)]


class ShallowVecTransposeImage(VecTransposeImage):
    """SB3's ``VecTransposeImage`` without its deep copy of each Dict observation.

    SB3's copies the whole dict (every key's array) before it swaps the image keys for transposed
    views, at every step; this one makes a new dict with the same arrays and the transposed views:
    the same observations and spaces, and nothing changed in place either way. (ObjectSearch-v0's
    observations are fresh arrays at each step, so no one else holds them.)
    """

    def transpose_observations(self, observations: np.ndarray | dict) -> np.ndarray | dict:
        """The observations with the image keys transposed to channels first.

        :param observations: a batch, Dict or not
        """
        if self.skip or not isinstance(observations, dict):
            return super().transpose_observations(observations)
        out = dict(observations)
        for key in self.image_space_keys:
            out[key] = self.transpose_image(out[key])
        return out


def make_vec_env(
    env_id: str | Callable[..., gym.Env],
    n_envs: int = 1,
    seed: int | None = None,
    start_index: int = 0,
    monitor_dir: str | None = None,
    wrapper_class: Callable[[gym.Env], gym.Env] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    vec_env_cls: type[VecEnv] | None = None,
    vec_env_kwargs: dict[str, Any] | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    wrapper_kwargs: dict[str, Any] | None = None,
) -> VecEnv:
    """SB3's ``make_vec_env`` for ObjectSearch-v0, over one shared native vector env.

    ``ObjectSearchVecEnv(gym.make_vec("ObjectSearch-v0", n_envs, autoreset_mode="SameStep", **env_kwargs))``:
    one scene build and one observation table for all ``n_envs``. Seeding is
    SB3's: the first ``reset`` seeds sub-env ``i`` with ``seed + i``.

    :param env_id: ``"ObjectSearch-v0"`` (another id or a callable: use SB3's ``make_vec_env``)
    :param n_envs: number of sub-envs, >= 1
    :param seed: seed of the first reset (sub-env ``i`` gets ``seed + i``); None: random
    :param start_index: rank of the first sub-env (names the monitor file, as SB3's)
    :param monitor_dir: folder of the monitor CSV file (None: no file, still ``info["episode"]``)
    :param wrapper_class: not supported (the sub-envs are not ``gym.Env`` objects): must be None
    :param env_kwargs: ``ObjectSearchEnv`` arguments, and ``max_episode_steps``
    :param vec_env_cls: None or :class:`ObjectSearchVecEnv`
    :param vec_env_kwargs: must be empty
    :param monitor_kwargs: ``Monitor`` arguments (``info_keywords`` only)
    :param wrapper_kwargs: must be empty (see ``wrapper_class``)
    :return: the ``VecEnv``
    """
    if env_id != ENV_ID:
        raise ValueError(
            f"hiem_sb3.make_vec_env builds {ENV_ID!r} only, got {env_id!r}; for other envs use "
            "stable_baselines3.common.env_util.make_vec_env"
        )
    if wrapper_class is not None or wrapper_kwargs:
        raise ValueError(
            "wrapper_class is not supported: the sub-envs of the shared vector env are not gym.Env objects; "
            "wrap the returned VecEnv (an SB3 VecEnvWrapper) or use stable_baselines3's make_vec_env"
        )
    if vec_env_cls not in (None, ObjectSearchVecEnv):
        raise ValueError(f"vec_env_cls must be None or ObjectSearchVecEnv, got {vec_env_cls!r}")
    if vec_env_kwargs:
        raise ValueError(f"vec_env_kwargs are not supported, got {sorted(vec_env_kwargs)}")
    monitor_kwargs = dict(monitor_kwargs or {})
    unknown = set(monitor_kwargs) - {"info_keywords"}
    if unknown:
        raise ValueError(f"unknown monitor_kwargs {sorted(unknown)}; valid: 'info_keywords'")
    kwargs = dict(env_kwargs or {})
    if "num_envs" in kwargs or "autoreset_mode" in kwargs:
        raise ValueError("env_kwargs must not set num_envs or autoreset_mode: use n_envs (SB3 autoresets same-step)")
    kwargs.setdefault("render_mode", "rgb_array")  # as SB3's make_vec_env
    vector_env = gym.make_vec(
        ENV_ID, n_envs, vectorization_mode="vector_entry_point", autoreset_mode="SameStep", **kwargs
    )
    assert isinstance(vector_env, ObjectSearchVectorEnv)
    filename = None
    if monitor_dir is not None:
        os.makedirs(monitor_dir, exist_ok=True)
        filename = os.path.join(monitor_dir, str(start_index))
    vec_env = ObjectSearchVecEnv(vector_env, filename=filename, **monitor_kwargs)
    vec_env.seed(seed)
    return vec_env


__all__ = ["ObjectSearchVecEnv", "ShallowVecTransposeImage", "make_vec_env"]
