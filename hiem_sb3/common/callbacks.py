"""SB3 callback that evaluates on fixed ObjectSearch-v0 episodes during training."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, EventCallback
from stable_baselines3.common.vec_env import VecEnv

from hiem_sb3.common.evaluation import Episode, evaluate, make_episodes
from hiem_sb3.common.metrics import METRIC_KEYS


class ObjectSearchEvalCallback(EventCallback):
    """Every ``eval_freq`` environment steps, evaluate the model on the same fixed episodes with
    the paper's metrics, log them as ``eval/<metric>``, keep the best model by SPL and
    optionally write learning curves.

    Each step is a small method to override: :meth:`_should_evaluate`, :meth:`_evaluate`,
    :meth:`_log`, :meth:`_record`, :meth:`_is_new_best`, :meth:`_maybe_save_best`.

    Works for any SB3 algorithm (DQN, A2C, HIEM, ...) and any training env, VecEnvs included:
    ``eval_freq`` counts environment steps (``model.num_timesteps``), so with ``n_envs`` training
    envs it does not fire ``n_envs`` times less often than asked.

    :param eval_env: the ObjectSearch-v0 env to evaluate in (a gym env or a 1-env VecEnv); keep it
        separate from the training env
    :param eval_freq: evaluate every this many environment steps (<= 0: never)
    :param n_eval_episodes: size of the fixed episode list drawn from ``seed`` (when ``episodes`` is None)
    :param seed: seed of that list
    :param best_model_save_path: folder for ``best_model.zip`` (highest SPL so far), None: do not save
    :param log_path: folder for ``evaluations.npz`` and ``evaluations.json`` (steps and metrics,
        for learning curves), None: do not write
    :param deterministic: evaluate with deterministic actions
    :param verbose: 0 silent, 1 one line per evaluation
    :param episodes: a fixed episode list (e.g. the one every method of a comparison shares)
    :param callback_on_new_best: a callback triggered when a new best SPL is reached
    :param exploration_rate: epsilon of epsilon-greedy models during evaluations (with
        ``deterministic=False``; 0.05 is the DQN paper's), None: the model's current one
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        eval_freq: int = 10_000,
        n_eval_episodes: int = 20,
        seed: int = 0,
        best_model_save_path: str | os.PathLike[str] | None = None,
        log_path: str | os.PathLike[str] | None = None,
        deterministic: bool = True,
        verbose: int = 1,
        episodes: list[Episode] | None = None,
        callback_on_new_best: BaseCallback | None = None,
        exploration_rate: float | None = None,
    ) -> None:
        super().__init__(callback_on_new_best, verbose=verbose)
        self.eval_env = eval_env
        self.eval_freq = int(eval_freq)
        self.n_eval_episodes = n_eval_episodes
        self.seed = seed
        self.best_model_save_path = None if best_model_save_path is None else Path(best_model_save_path)
        self.log_path = None if log_path is None else Path(log_path)
        self.deterministic = deterministic
        self.exploration_rate = exploration_rate
        # drawn once (in _init_callback, when None) so every evaluation uses the same episodes
        self.episodes: list[Episode] | None = episodes
        self.best_spl = -math.inf
        self.last_metrics: dict[str, Any] = {}
        self.evaluations: list[dict[str, Any]] = []  # one entry per evaluation, with "timesteps"
        self._last_eval_step = 0

    def _init_callback(self) -> None:
        if self.episodes is None:
            self.episodes = make_episodes(self.eval_env, self.n_eval_episodes, self.seed)
        for folder in (self.best_model_save_path, self.log_path):
            if folder is not None:
                folder.mkdir(parents=True, exist_ok=True)

    def _on_step(self) -> bool:
        if not self._should_evaluate():
            return True
        self._last_eval_step = self.num_timesteps - self.num_timesteps % max(self.eval_freq, 1)
        metrics = self._evaluate()
        self.last_metrics = metrics
        self._log(metrics)
        self._record(metrics)
        if self._is_new_best(metrics):
            self.best_spl = float(metrics["spl"])
            self._maybe_save_best(metrics)
            return self._on_event()  # runs callback_on_new_best, which may stop training
        return True

    def _should_evaluate(self) -> bool:
        """Whether ``eval_freq`` environment steps have passed since the last evaluation."""
        return self.eval_freq > 0 and self.num_timesteps - self._last_eval_step >= self.eval_freq

    def _evaluate(self) -> dict[str, Any]:
        """Run the model on the fixed episodes; returns :func:`~hiem_sb3.common.evaluation.evaluate`'s dict."""
        return evaluate(
            self.model,
            self.eval_env,
            episodes=self.episodes,
            deterministic=self.deterministic,
            exploration_rate=self.exploration_rate,
        )

    def _log(self, metrics: dict[str, Any]) -> None:
        """Record ``eval/<metric>`` for each metric and write them out at the current step.

        :param metrics: the result of :meth:`_evaluate`
        """
        for key in METRIC_KEYS:
            self.logger.record(f"eval/{key}", float(metrics[key]))
        if self.verbose >= 1:
            print(
                f"Eval at {self.num_timesteps} steps: SR {metrics['success_rate']:.2f}, "
                f"AS/MS {metrics['avg_steps']:.1f}/{metrics['avg_min_steps']:.1f}, SPL {metrics['spl']:.3f}, "
                f"AR {metrics['avg_discounted_return']:.3f}"
            )
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

    def _record(self, metrics: dict[str, Any]) -> None:
        """Append the evaluation to :attr:`evaluations` and to the files under ``log_path``.

        :param metrics: the result of :meth:`_evaluate`
        """
        entry = {"timesteps": self.num_timesteps, **{k: metrics[k] for k in METRIC_KEYS}}
        entry["per_target"] = metrics["per_target"]
        self.evaluations.append(entry)
        if self.log_path is None:
            return
        arrays: dict[str, Any] = {k: np.array([e[k] for e in self.evaluations], dtype=np.float64) for k in METRIC_KEYS}
        arrays["timesteps"] = np.array([e["timesteps"] for e in self.evaluations], dtype=np.int64)
        np.savez(self.log_path / "evaluations.npz", **arrays)
        # NaN (no success yet) is not JSON: write null
        clean = json.loads(json.dumps(self.evaluations), parse_constant=lambda _: None)
        (self.log_path / "evaluations.json").write_text(json.dumps(clean, indent=1) + "\n")

    def _is_new_best(self, metrics: dict[str, Any]) -> bool:
        """Whether this evaluation's SPL beats every earlier one.

        :param metrics: the result of :meth:`_evaluate`
        """
        return float(metrics["spl"]) > self.best_spl

    def _maybe_save_best(self, metrics: dict[str, Any]) -> None:
        """Save the model as ``best_model`` when a folder was given.

        :param metrics: the result of :meth:`_evaluate` (a new best)
        """
        if self.verbose >= 1:
            print(f"New best SPL {metrics['spl']:.3f}")
        if self.best_model_save_path is not None:
            self.model.save(self.best_model_save_path / "best_model")

    def update_child_locals(self, locals_: dict[str, Any]) -> None:
        """Pass the training loop's locals to ``callback_on_new_best``.

        :param locals_: the local variables of the rollout collection
        """
        if self.callback is not None:
            self.callback.update_locals(locals_)
