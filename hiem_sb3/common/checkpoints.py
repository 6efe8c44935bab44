"""Resumable checkpoints of a training run: model, optimisers, random generators, running episodes.

:class:`ResumableCheckpointCallback` writes them, :func:`latest_checkpoint` finds the last
complete one and :func:`restore_checkpoint` puts a loaded model back where it was taken;
``hiem-train --resume`` and ``hiem-reproduce --resume`` are built on them.
"""

from __future__ import annotations

import copy
import json
import os
import pickle
import random
import shutil
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.vec_env import ObjectSearchVecEnv

#: a run's checkpoint folder, and the file in it naming the last complete checkpoint
CHECKPOINTS = "checkpoints"
LATEST = "latest.json"


class EpisodeRecorder(gym.Wrapper):
    """Records the running episode's start and actions, so that a resumed run can replay it.

    :meth:`get_state` is plain data; :meth:`set_state` resets the wrapped env to the same start
    (``options={"target", "start_pose"}``, which draws nothing from the env's generator), replays
    the actions through every wrapper below (time limit, frame stack, monitor) and restores the
    env's random generator.

    :param env: an ObjectSearch-v0 env (wrappers included)
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._start: dict[str, Any] | None = None
        self._actions: list[int] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:  # type: ignore[override]
        obs, info = self.env.reset(**kwargs)
        self._start = {"target": info["target_name"], "start_pose": tuple(int(v) for v in info["pose"])}
        self._actions = []
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:  # type: ignore[override]
        self._actions.append(int(action))
        return self.env.step(action)

    def get_state(self) -> dict[str, Any]:
        """The running episode (start and actions) and the env's generator state."""
        return {
            "start": self._start,
            "actions": list(self._actions),
            "np_random": self.env.unwrapped.np_random.bit_generator.state,
        }

    def set_state(self, state: dict[str, Any]) -> Any:
        """Replay a :meth:`get_state` into this env; returns the observation it ends on.

        :param state: from :meth:`get_state`
        """
        obs = None
        if state["start"] is not None:
            obs, _ = self.env.reset(options=state["start"])
            for action in state["actions"]:
                obs, *_ = self.env.step(action)
        self._start, self._actions = state["start"], list(state["actions"])
        self.env.unwrapped.np_random.bit_generator.state = state["np_random"]
        return obs


def _layers(venv: VecEnv) -> list[VecEnv]:
    """The layers of a VecEnv, its ``VecEnvWrapper`` layers (outermost first) down to the base VecEnv."""
    layers = [venv]
    while isinstance(layers[-1], VecEnvWrapper):
        layers.append(layers[-1].venv)
    return layers


def _pending(venv: VecEnv) -> dict[str, Any]:
    """A base VecEnv's seeds and options for its next ``reset`` (None after the reset that used them)."""
    return {"seeds": list(venv._seeds), "options": copy.deepcopy(venv._options)}


def _set_pending(venv: VecEnv, state: dict[str, Any]) -> None:
    venv._seeds, venv._options = list(state["seeds"]), copy.deepcopy(state["options"])


def _layer_state(layer: VecEnv) -> dict[str, Any] | None:
    """One layer's state, None when it cannot be saved (see :func:`vec_env_state`)."""
    if isinstance(layer, VecEnvWrapper):
        get_state = getattr(layer, "get_state", None)
        return None if get_state is None else {"wrapper": get_state()}
    if isinstance(layer, ObjectSearchVecEnv):
        return {
            **_pending(layer),
            "vector": layer.vector_env.get_state(),
            "returns": layer._returns.copy(),
            "lengths": layer._lengths.copy(),
            "reset_infos": copy.deepcopy(layer.reset_infos),
            "info_keys": list(layer._info_keys),
        }
    if isinstance(layer, DummyVecEnv) and all(isinstance(e, EpisodeRecorder) for e in layer.envs):
        return {**_pending(layer), "episodes": [e.get_state() for e in layer.envs]}  # type: ignore[attr-defined]
    return None


def _set_layer_state(layer: VecEnv, state: dict[str, Any]) -> None:
    if isinstance(layer, VecEnvWrapper):
        layer.set_state(state["wrapper"])  # type: ignore[attr-defined]
        return
    if isinstance(layer, ObjectSearchVecEnv):
        layer.vector_env.set_state(state["vector"])
        layer._returns[:], layer._lengths[:] = state["returns"], state["lengths"]
        layer.reset_infos, layer._info_keys = copy.deepcopy(state["reset_infos"]), list(state["info_keys"])
    else:
        for env, episode in zip(layer.envs, state["episodes"], strict=True):  # type: ignore[attr-defined]
            env.set_state(episode)
    _set_pending(layer, state)


def vec_env_state(venv: VecEnv) -> list[dict[str, Any]] | None:
    """Everything a VecEnv's next steps depend on, layer by layer (outermost first); None where a
    layer's state cannot be saved.

    A layer can be saved when it is an :class:`~hiem_sb3.common.vec_env.ObjectSearchVecEnv` (its
    sub-envs' episodes and generators), a ``DummyVecEnv`` of :class:`EpisodeRecorder` (their
    episodes are replayed) or a ``VecEnvWrapper`` with ``get_state()`` / ``set_state(state)``
    (:class:`~hiem_sb3.reproduce.building.VecHistory`'s frame stacks; ``{}`` for a stateless one).
    The seeds and options a base VecEnv keeps for its next ``reset`` are part of it.

    :param venv: the VecEnv
    """
    states = [_layer_state(layer) for layer in _layers(venv)]
    return None if any(s is None for s in states) else states  # type: ignore[return-value]


def set_vec_env_state(venv: VecEnv, state: list[dict[str, Any]]) -> None:
    """Restore a :func:`vec_env_state` into a VecEnv built as the saved one was.

    :param venv: the VecEnv
    :param state: from :func:`vec_env_state`
    """
    layers = _layers(venv)
    if len(layers) != len(state):
        raise ValueError(f"the saved VecEnv had {len(state)} layers, this one has {len(layers)}")
    for layer, layer_state in zip(layers, state, strict=True):
        _set_layer_state(layer, layer_state)


#: model attributes of the rollout in progress that SB3's save leaves out or that ``load`` resets:
#: the last observation, episode starts, the hierarchy's state (options, histories) and the
#: transitions OptionCritic collects for its next update
ROLLOUT_ATTRIBUTES = (
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "_episode_starts",
    "_train_state",
    "_fresh",
)


def rollout_state(model: BaseAlgorithm) -> dict[str, Any]:
    """The :data:`ROLLOUT_ATTRIBUTES` the model has, copied.

    :param model: the model being trained
    """
    return {k: copy.deepcopy(getattr(model, k)) for k in ROLLOUT_ATTRIBUTES if hasattr(model, k)}


def rng_state(model: BaseAlgorithm) -> dict[str, Any]:
    """Every random generator a training step draws from (Python, numpy, torch and CUDA, the action space).

    :param model: the model whose action space's generator is saved too
    """
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state(),
        "cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None,
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def set_rng_state(model: BaseAlgorithm, state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`.

    :param model: the algorithm
    :param state: from :func:`rng_state`
    """
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    th.set_rng_state(state["torch"])
    if state.get("cuda") is not None and th.cuda.is_available():
        th.cuda.set_rng_state_all(state["cuda"])
    model.action_space.np_random.bit_generator.state = state["action_space"]


class ResumableCheckpointCallback(BaseCallback):
    """Every ``save_freq`` env steps, at the start of a rollout, write a resumable checkpoint.

    A checkpoint is a folder ``checkpoints/ckpt_<steps>``: ``model.zip`` (SB3's save: parameters,
    optimisers, target networks, counters and schedules), ``replay_buffer.pkl`` when asked, and
    ``state.pkl``: the random generators (:func:`rng_state`), the rollout in progress
    (:func:`rollout_state`: last observation, the hierarchy's options and histories), the training
    VecEnv's state (:func:`vec_env_state`: the running episodes and each sub-env's generator), the
    evaluations so far with the evaluation VecEnv's state, and the caller's ``extra_state``. With the
    replay buffer and a VecEnv whose state can be saved, a run resumed from it goes on exactly as the
    uninterrupted run does. It is written under a temporary name and renamed, then
    ``checkpoints/latest.json`` is replaced: a kill at any moment leaves the previous one usable.

    :param folder: the ``checkpoints`` folder
    :param save_freq: env steps between checkpoints
    :param venv: the training VecEnv
    :param eval_callback: the evaluation callback whose history is saved too
    :param save_replay_buffer: include the replay buffer
    :param keep: checkpoints kept
    :param start: env steps of the checkpoint this run resumed from (0: a new run)
    :param extra_state: called at each save; what it returns is kept as ``state.pkl``'s
        ``"extra"`` (the caller's own bookkeeping, e.g. ``hiem-reproduce``'s learning curve)
    """

    def __init__(
        self,
        folder: Path,
        save_freq: int,
        venv: VecEnv,
        eval_callback: ObjectSearchEvalCallback | None,
        save_replay_buffer: bool = False,
        keep: int = 2,
        start: int = 0,
        extra_state: Callable[[], dict[str, Any]] | None = None,
    ) -> None:
        super().__init__()
        self.folder, self.save_freq, self.venv = folder, save_freq, venv
        self.eval_callback, self.save_replay_buffer, self.keep = eval_callback, save_replay_buffer, keep
        self.last_save = start
        self.extra_state = extra_state

    def _on_rollout_start(self) -> None:
        if self.save_freq > 0 and self.num_timesteps - self.last_save >= self.save_freq:
            self.save()

    def _on_step(self) -> bool:
        return True

    def save(self) -> Path:
        """Write a checkpoint of the current state; returns its folder."""
        steps = self.num_timesteps
        final = self.folder / f"ckpt_{steps:012d}"
        tmp = self.folder / f".tmp_{steps:012d}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.model.save(tmp / "model.zip")
        replay = self.save_replay_buffer and getattr(self.model, "replay_buffer", None) is not None
        if replay:
            self.model.save_replay_buffer(tmp / "replay_buffer.pkl")  # type: ignore[attr-defined]
        ev = self.eval_callback
        state = {
            "num_timesteps": steps,
            "rng": rng_state(self.model),
            "rollout": rollout_state(self.model),
            "venv": vec_env_state(self.venv),
            "eval": None
            if ev is None
            else {
                "evaluations": ev.evaluations,
                "best_spl": ev.best_spl,
                "last_metrics": ev.last_metrics,
                "last_eval_step": ev._last_eval_step,
                "env": vec_env_state(ev.eval_env) if isinstance(ev.eval_env, VecEnv) else None,
            },
            "replay_buffer": replay,
            "extra": None if self.extra_state is None else self.extra_state(),
        }
        with open(tmp / "state.pkl", "wb") as f:
            pickle.dump(state, f)
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        pointer = self.folder / (LATEST + ".tmp")
        pointer.write_text(json.dumps({"checkpoint": final.name, "num_timesteps": steps}) + "\n")
        os.replace(pointer, self.folder / LATEST)
        self.last_save = steps
        old = sorted(p for p in self.folder.glob("ckpt_*") if p.is_dir() and p != final)
        for p in old[: max(len(old) - (self.keep - 1), 0)]:
            shutil.rmtree(p, ignore_errors=True)
        return final


def latest_checkpoint(out: Path) -> Path | None:
    """The folder of a run's last complete checkpoint, None if it has none.

    :param out: the run's ``--out``
    """
    pointer = out / CHECKPOINTS / LATEST
    if not pointer.is_file():
        return None
    try:
        name = json.loads(pointer.read_text())["checkpoint"]
    except (ValueError, KeyError, TypeError):
        return None
    folder = out / CHECKPOINTS / str(name)
    return folder if (folder / "model.zip").is_file() and (folder / "state.pkl").is_file() else None


def checkpoint_extra(checkpoint: Path) -> dict[str, Any]:
    """The ``extra_state`` a checkpoint was saved with (``{}`` if none).

    :param checkpoint: the checkpoint's folder
    """
    with open(checkpoint / "state.pkl", "rb") as f:
        extra: dict[str, Any] | None = pickle.load(f).get("extra")
    return extra or {}


def restore_checkpoint(
    model: BaseAlgorithm,
    venv: VecEnv,
    eval_cb: ObjectSearchEvalCallback | None,
    checkpoint: Path,
    who: str = "hiem-train",
) -> int:
    """Put a loaded model, its envs and the evaluation history back where the checkpoint was taken.

    :param model: the checkpoint's ``model.zip``, loaded with ``venv`` as its env
    :param venv: the training VecEnv, built as the saved one was (its running episodes come back
        when :func:`vec_env_state` could save it; otherwise they start afresh)
    :param eval_cb: the evaluation callback whose history (and evaluation VecEnv) comes back (None: none)
    :param checkpoint: the checkpoint's folder (:func:`latest_checkpoint`)
    :param who: the command named in the message about restarted episodes
    :return: the env steps at which the checkpoint was taken
    """
    with open(checkpoint / "state.pkl", "rb") as f:
        state = pickle.load(f)
    # load() runs _setup_model after restoring the saved attributes, and some algorithms reset
    # counters there (HIEM's and OptionCritic's _n_calls, option statistics): put the saved ones back
    data, _, _ = load_from_zip_file(checkpoint / "model.zip", device=model.device)
    data = data or {}
    data.pop("buffer_size", None)  # left as load() made it: it converts the per-env number of older saves
    for key, value in data.items():
        if isinstance(value, bool | int | float | np.ndarray | deque | list) and hasattr(model, key):
            setattr(model, key, value)
    if state.get("replay_buffer") and (checkpoint / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(checkpoint / "replay_buffer.pkl")  # type: ignore[attr-defined]
    saved_venv = state.get("venv")  # None: not savable, or a checkpoint of an older version
    if saved_venv is not None and vec_env_state(venv) is not None:
        set_vec_env_state(venv, saved_venv)
        for key, value in state["rollout"].items():
            setattr(model, key, value)
    else:
        print(f"{who}: the episodes in progress restart (this vector env is not replayable)", flush=True)
        model._last_obs = None  # type: ignore[assignment]
        if hasattr(model, "_train_state"):
            model._train_state = None  # the hierarchy starts afresh with the episodes
    if state["eval"] is not None and eval_cb is not None:
        eval_cb.evaluations = list(state["eval"]["evaluations"])
        eval_cb.best_spl = state["eval"]["best_spl"]
        eval_cb.last_metrics = state["eval"]["last_metrics"]
        eval_cb._last_eval_step = state["eval"]["last_eval_step"]
        saved_eval_env = state["eval"].get("env")
        if saved_eval_env is not None and isinstance(eval_cb.eval_env, VecEnv):
            set_vec_env_state(eval_cb.eval_env, saved_eval_env)
    set_rng_state(model, state["rng"])
    return int(state["num_timesteps"])
