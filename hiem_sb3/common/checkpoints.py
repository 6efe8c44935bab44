"""Resumable checkpoints of a training run: model, optimisers, random generators, running episodes.

:class:`ResumableCheckpointCallback` writes them, :func:`latest_checkpoint` finds the last
complete one and :func:`restore_checkpoint` puts a loaded model back where it was taken;
``hiem-train --resume`` and ``hiem-reproduce --resume`` are built on them.
"""

from __future__ import annotations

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
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from hiem_sb3.common.callbacks import ObjectSearchEvalCallback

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


def _recorders(venv: VecEnv) -> list[EpisodeRecorder] | None:
    while not isinstance(venv, DummyVecEnv) and hasattr(venv, "venv"):
        venv = venv.venv
    if isinstance(venv, DummyVecEnv) and all(isinstance(e, EpisodeRecorder) for e in venv.envs):
        return list(venv.envs)  # type: ignore[arg-type]
    return None


def rng_state(model: BaseAlgorithm) -> dict[str, Any]:
    """Every random generator a training step draws from (Python, numpy, torch, the action space)."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state(),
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
    model.action_space.np_random.bit_generator.state = state["action_space"]


class ResumableCheckpointCallback(BaseCallback):
    """Every ``save_freq`` env steps, at the start of a rollout, write a resumable checkpoint.

    A checkpoint is a folder ``checkpoints/ckpt_<steps>``: ``model.zip`` (SB3's save: parameters,
    optimisers, ``num_timesteps``, the last observation), ``replay_buffer.pkl`` when asked, and
    ``state.pkl`` (random generators, the training loop's hierarchy state, the running episodes,
    the evaluations so far). It is written under a temporary name and renamed, then
    ``checkpoints/latest.json`` is replaced: a kill at any moment leaves the previous one usable.

    :param folder: the ``checkpoints`` folder
    :param save_freq: env steps between checkpoints
    :param venv: the training VecEnv (its episodes are recorded when it is a DummyVecEnv of recorders)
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
        recorders = _recorders(self.venv)
        ev = self.eval_callback
        state = {
            "num_timesteps": steps,
            "rng": rng_state(self.model),
            "train_state": getattr(self.model, "_train_state", None),
            "envs": None if recorders is None else [r.get_state() for r in recorders],
            "eval": None
            if ev is None
            else {
                "evaluations": ev.evaluations,
                "best_spl": ev.best_spl,
                "last_metrics": ev.last_metrics,
                "last_eval_step": ev._last_eval_step,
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
    :param venv: the training VecEnv (its episodes are replayed when it is a DummyVecEnv of
        :class:`EpisodeRecorder`; otherwise the episodes in progress start afresh)
    :param eval_cb: the evaluation callback whose history comes back (None: none)
    :param checkpoint: the checkpoint's folder (:func:`latest_checkpoint`)
    :param who: the command named in the message about restarted episodes
    :return: the env steps at which the checkpoint was taken
    """
    with open(checkpoint / "state.pkl", "rb") as f:
        state = pickle.load(f)
    # load() runs _setup_model after restoring the saved attributes, and some algorithms reset
    # counters there (OptionCritic's _n_calls, option statistics): put the saved ones back
    data, _, _ = load_from_zip_file(checkpoint / "model.zip", device=model.device)
    data = data or {}
    data.pop("buffer_size", None)  # left as load() made it: it converts the per-env number of older saves
    for key, value in data.items():
        if isinstance(value, bool | int | float | np.ndarray | deque | list) and hasattr(model, key):
            setattr(model, key, value)
    if state.get("replay_buffer") and (checkpoint / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(checkpoint / "replay_buffer.pkl")  # type: ignore[attr-defined]
    recorders = _recorders(venv)
    if recorders is not None and state["envs"] is not None:
        base = venv
        while hasattr(base, "venv"):
            base = base.venv
        base._reset_seeds()  # loading re-seeded the envs for a reset that will not come
        for rec, env_state in zip(recorders, state["envs"], strict=True):
            rec.set_state(env_state)
        if state["train_state"] is not None:
            model._train_state = state["train_state"]  # type: ignore[attr-defined]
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
    set_rng_state(model, state["rng"])
    return int(state["num_timesteps"])
