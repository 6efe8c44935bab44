"""Reproduce the paper's Table I (and Fig. 3) on ``ObjectSearch-v0``'s apartment preset.

``hiem-reproduce [--budget quick|laptop|paper] [--seeds 0,1,2] [--jobs 2]`` (or ``python
examples/reproduce_table1.py``) trains every row of Table I over several seeds, evaluates all of
them on the same fixed episodes and writes into ``--out``:

- ``episodes.json``: the fixed evaluation episodes (100 random starts by default);
- ``table.md``: Table I in the paper's columns (SR, AS / MS, SPL, AR) as mean ± std over seeds
  under the authors' evaluation protocol, with each row's frames, episodes and wall time; then
  SR / SPL under every protocol (:data:`PROTOCOLS`: the authors', greedy, epsilon 0.05) and
  HIEM's mean option length and intrinsic success rate per stage; also printed;
- ``results.json``: settings, every row's mean and std per protocol, its per-seed results
  (``per_seed``: metrics, per-target breakdown, learning curve, wall times, stage init), the
  mean learning curve and the Fig. 3 trajectory (first seed);
- ``learning_curves.png``: evaluation SPL (mean over seeds) against training frames and against
  training wall time, one line per learned row;
- ``trajectories.png``: like the paper's Fig. 3, the top-down trajectories of DQN, h-DQN,
  HIEM-low and HIEM from one start, HIEM-family segments coloured by the running sub-goal;
- ``methods/<row>/seed<k>/``: the run's checkpoint (``model.zip``), ``result.json`` and the
  learning-curve files of :class:`hiem_sb3.ObjectSearchEvalCallback`.

**Staged training, as the authors trained.** A ``proxy`` stage (not a row) pretrains the proxy on
the approach task: h-DQN whose high level picks uniformly among the valid sub-goals
(``high_exploration_rate=1``), i.e. every visible label a target. The h-DQN row starts from its
proxy; HIEM and its ablations (and the predicted-perception row) start from that seed's h-DQN:
every h-DQN variable but the extrinsic low level and the termination head (:data:`HDQN_PARTS`),
with the proxy frozen. So the h-DQN row *is* the stage the HIEM rows start from. A run starts
once its stage (same seed) is done; ``--methods hiem`` brings its stages along.

**Budgets** (:data:`BUDGETS`). Learned rows train on :func:`hiem_sb3.make_vec_env` (64 envs) at
the authors' replay ratio 0.64; the stages keep the authors' proportions 1 : 2 : 3 and every
other learned row gets the HIEM stage's budget.

- ``paper``: the authors' episode counts: proxy 100,000, h-DQN 200,000, HIEM (and the other
  rows) 300,000 episodes; training stops on the episode count (frames capped at 500 per episode),
  with their schedules (alpha and epsilon over 10,000 episodes), learning rate 1e-4 and target
  copies every 100,000 frames.
- ``laptop`` (default): the whole table (every row, 3 seeds, ``--jobs 2``) in about 35 minutes
  on 2 cores: see :data:`LAPTOP` for the frames, episodes and the measured times.
- ``quick`` (``--quick``): the CI smoke test: the studio, 400 frames per row, 4 envs, one seed,
  the staged pipeline end to end.

**Evaluation.** The table's figures follow the authors' protocol: epsilon 0.1 at both levels
(``evaluate``'s ``exploration_rate`` sets HIEM's one evaluation epsilon) and alpha 0 for the
HIEM variants whose alpha is scheduled (:func:`evaluation_alpha`; h-DQN, HIEM-low and
HIEM-proxy keep their fixed alpha). The fixed episodes are played side by side, one per sub-env
(:func:`evaluate_batch`).

**Resuming**: a (row, seed) whose ``methods/<row>/seed<k>/result.json`` exists is not trained
again (its saved result is used), so re-running the same command after an interruption continues
with the remaining runs. A run in training writes a checkpoint every ``checkpoint_freq`` frames
(``methods/<row>/seed<k>/checkpoints/``: model, optimisers, schedules, random generators, its
learning curve so far; the replay buffer is left out, it would be hundreds of MB a run); with
``--resume`` an interrupted run continues from its last checkpoint (the episodes that were in
progress start afresh and the replay buffer refills for ``learning_starts`` frames before the
updates go on, so the result is not bit-identical to an uninterrupted run's), without it the run
starts again from scratch. Delete a run's
folder to redo it, or pass ``--overwrite`` to redo all. The fixed episodes are read back from
``episodes.json`` so that every run is judged on the same ones, and a folder written with other
settings (``settings.json``) is refused rather than mixed; rows added since (or a row whose spec
changed but has no saved result), and other seeds, just join it. The table and ``results.json``
cover every (row, seed) with a saved result in ``--out``, so runs of different ``--methods`` or
``--seeds`` add up to one table. ``--jobs 2`` trains two runs at once, one process each.

All settings are in :data:`LAPTOP`, :data:`PAPER` and :data:`QUICK` at the top of this file.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.vector.utils import batch_space
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from hiem_sb3.common.baselines import OraclePolicy, RandomPolicy
from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.checkpoints import (
    CHECKPOINTS,
    ResumableCheckpointCallback,
    checkpoint_extra,
    latest_checkpoint,
    restore_checkpoint,
)
from hiem_sb3.common.evaluation import (
    Episode,
    evaluate,
    exploration,
    load_episodes,
    make_episodes,
    save_episodes,
)
from hiem_sb3.common.extractors import INPUT_KEYS, HIEMTrunkExtractor, wrap_history
from hiem_sb3.common.metrics import METRIC_KEYS, EpisodeRecord, summarize
from hiem_sb3.common.replay_ratio import AUTHORS_REPLAY_RATIO, replay_ratio_kwargs
from hiem_sb3.common.subgoals import HISTORY_LENGTH


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class MethodSpec:
    """One row of Table I, or a training stage other rows start from.

    :param label: the row's name in the table
    :param kind: "oracle", "random", "a2c", "dqn", "oc" or "hiem"
    :param timesteps: training budget in env frames (0 for the untrained rows); with ``episodes``
        it is only a cap
    :param kwargs: extra constructor arguments of the algorithm
    :param perception: train and evaluate on segmentation and depth predicted from RGB by the
        packaged perception network (:class:`hiem_envs.perception.PredictedPerception`)
    :param episodes: stop training after this many finished episodes (all envs together; 0: train
        for ``timesteps`` frames)
    :param init_from: the stage (another key) whose model, of the same seed, this one starts from
    :param init_parts: the policy parts copied from it (:meth:`HIEM.init_from`)
    :param freeze: the parts kept frozen during training
    :param row: a row of the table (False: a stage only, e.g. the proxy pretraining)
    """

    label: str
    kind: str
    timesteps: int = 0
    kwargs: dict[str, Any] = field(default_factory=dict)
    perception: bool = False
    episodes: int = 0
    init_from: str | None = None
    init_parts: tuple[str, ...] = ()
    freeze: tuple[str, ...] = ()
    row: bool = True


@dataclass(frozen=True)
class Settings:
    """Everything the reproduction depends on.

    :param budget: the budget's name ("quick", "laptop" or "paper")
    :param scene: ``ObjectSearch-v0`` scene preset
    :param resolution: image side (32: the published table's, and the packaged perception model's)
    :param seeds: seeds of the learned rows (each (row, seed) its own run; the Random baseline
        and the Oracle are evaluated once, with the first seed)
    :param episodes_seed: seed of the fixed evaluation episodes
    :param n_eval_episodes: number of fixed evaluation episodes (the paper: 100)
    :param n_curve_episodes: episodes of each learning-curve evaluation (the first ones of the fixed list)
    :param eval_freq: env frames between learning-curve evaluations
    :param eval_epsilon: the table's evaluation (the authors' protocol): ``deterministic=False``
        with this epsilon at both levels (0.1) and alpha 0 for the HIEM variants whose alpha is
        scheduled; :data:`PROTOCOLS` adds greedy and epsilon 0.05 beside it. A2C samples its policy
    :param max_episode_steps: episode limit in atomic actions (the paper: 500)
    :param n_envs: sub-envs of the training env (:func:`hiem_sb3.make_vec_env`)
    :param replay_ratio: sampled transitions per env frame, per network (the authors': 0.64),
        turned into ``train_freq`` / ``gradient_steps`` by :func:`replay_ratio_kwargs`
    :param batch_size: minibatch size of the off-policy updates
    :param hidden: units of every fully connected layer, for all learned methods
    :param learning_rate: learning rate of all learned methods (RMSProp)
    :param learning_starts: random frames before the first update (off-policy methods)
    :param buffer_size: replay capacity in transitions, all envs together (HIEM and OC)
    :param dqn_buffer_size: DQN's replay capacity (SB3's Dict buffer keeps the raw stacked
        32 x 32 observations twice, about 40 KB a transition)
    :param target_update_interval: env frames between target-network copies (off-policy methods)
    :param exploration_fraction: DQN and OC: share of training over which epsilon decays 1 -> 0.1
    :param alpha_warmup_episodes: HIEM: episodes at alpha 1 before alpha decays (the authors': 100)
    :param decay_episodes: HIEM: episodes over which alpha falls to 0 and the extrinsic low
        level's epsilon to 0.1 (the authors': 10,000 of 300,000)
    :param a2c_n_steps: steps unrolled per A2C update (the paper: 10)
    :param num_threads: ``torch.set_num_threads`` (1 is fastest for these small nets on shared cores)
    :param figure_quantile: the Fig. 3 start is the fixed episode whose shortest path is at this
        quantile of all of theirs (the paper's start was 39 steps away, against a 25.6 mean)
    :param progress_freq: env frames between progress lines
    :param checkpoint_freq: env frames between a training run's checkpoints (``--resume``); 0: none
    :param concurrent_learner: HIEM-class runs (proxy stage, h-DQN, the HIEM rows) do their gradient
        steps in a second process (``HIEM(concurrent_learner=True)``; for ``--jobs 1``)
    :param methods: the rows and stages, in the paper's order (a stage before the rows that start from it)
    """

    budget: str = "laptop"
    scene: str = "apartment"
    resolution: int = 32
    seeds: tuple[int, ...] = (0, 1, 2)
    episodes_seed: int = 2021
    n_eval_episodes: int = 100
    n_curve_episodes: int = 50
    eval_freq: int = 90_000
    eval_epsilon: float = 0.1
    max_episode_steps: int = 500
    n_envs: int = 64
    replay_ratio: float = AUTHORS_REPLAY_RATIO
    batch_size: int = 64
    hidden: int = 128
    learning_rate: float = 5e-4
    learning_starts: int = 5_000
    buffer_size: int = 100_000
    dqn_buffer_size: int = 20_000
    target_update_interval: int = 20_000
    exploration_fraction: float = 0.1
    alpha_warmup_episodes: int = 100
    decay_episodes: int = 500
    a2c_n_steps: int = 10
    num_threads: int = 1
    figure_quantile: float = 0.8
    progress_freq: int = 50_000
    checkpoint_freq: int = 100_000
    concurrent_learner: bool = False
    methods: dict[str, MethodSpec] = field(default_factory=dict)


#: h-DQN variables the HIEM rows start from: all but the extrinsic low level and the
#: termination head (the authors' HIEM stage), with the proxy
HDQN_PARTS = ("high.reduce", "high.seg_fc", "high.depth_fc", "high.target_fc", "high.fusion", "high.q_head", "proxy")


def _rows(frames: int, episodes: int = 0) -> dict[str, MethodSpec]:
    """The table's rows and the proxy stage; the HIEM stage's budget for every learned row.

    The stages keep the authors' proportions (proxy 100k, h-DQN 200k, HIEM 300k episodes):
    the proxy gets 1/3 of the HIEM stage's budget and h-DQN 2/3.

    :param frames: the HIEM stage's frame budget (a cap when ``episodes`` is set)
    :param episodes: the HIEM stage's episode budget (0: frames only)
    """
    third, two_thirds = (frames // 3, 2 * frames // 3) if not episodes else (frames, frames)

    def hiem(label: str, variant: str, **extra: Any) -> MethodSpec:
        return MethodSpec(
            label,
            "hiem",
            frames,
            {"variant": variant},
            episodes=episodes,
            init_from="h-dqn",
            init_parts=HDQN_PARTS,
            freeze=("proxy",),
            **extra,
        )

    return {
        "oracle": MethodSpec("Oracle", "oracle"),
        "random": MethodSpec("Random", "random"),
        "a2c": MethodSpec("A3C (SB3 A2C)", "a2c", frames, {"ent_coef": 0.01}, episodes=episodes),
        "dqn": MethodSpec("DQN", "dqn", frames, episodes=episodes),
        "oc": MethodSpec("OC", "oc", frames, {"n_options": 4}, episodes=episodes),
        # not a row: the proxy pretrained on the approach task, every visible label a sub-goal
        # (the high level picks uniformly among the valid ones)
        "proxy": MethodSpec(
            "proxy (stage)",
            "hiem",
            third,
            {"variant": "h-dqn", "high_exploration_rate": 1.0},
            episodes=episodes // 3,
            row=False,
        ),
        "h-dqn": MethodSpec(
            "h-DQN",
            "hiem",
            two_thirds,
            {"variant": "h-dqn"},
            episodes=2 * episodes // 3,
            init_from="proxy",
            init_parts=("proxy",),
        ),
        "hiem-proxy": hiem("HIEM-proxy", "hiem-proxy"),
        "hiem-low": hiem("HIEM-low", "hiem-low"),
        "hiem-term": hiem("HIEM-term", "hiem-term"),
        "hiem": hiem("HIEM", "hiem"),
        # not in the paper's table: HIEM on predicted instead of ground-truth perception
        "hiem-perception": hiem("HIEM, predicted perception", "hiem", perception=True),
    }


#: The laptop budget: the whole table (every row, 3 seeds) in well under 2 hours on 2 cores with
#: ``--jobs 2``. The HIEM stage and every other learned row get 450,000 frames, h-DQN 300,000
#: and the proxy stage 150,000: 26 x 450k = 11.7M frames over 3 seeds. An apartment episode
#: lasts ~400 frames while SR is low (500 on a failure), so that is ~1,100 episodes per row
#: (h-DQN ~750, proxy ~375), and alpha and epsilon decay over 500 episodes after 100 at alpha 1.
#: Measured: every row but the predicted-perception one took 33 minutes of wall time (2-core VM,
#: also running other jobs); per run, 65-120 s of training for the HIEM family, 180-250 s for
#: DQN, OC and A2C. The budget was sized by an estimate from slower code (HIEM at ~1,650 frames/s;
#: it now trains at 4-7k): the 2 hours would now hold about 3 times the frames.
LAPTOP = Settings(budget="laptop", methods=_rows(450_000))

#: The paper's budget: the authors' episode counts (proxy 100k, h-DQN 200k, HIEM 300k episodes;
#: every other learned row the HIEM stage's 300k), training stopping on the episode count (frames
#: capped at 500 per episode), and their schedules (alpha and epsilon over 10,000 episodes),
#: learning rate 1e-4 and target copies every 100,000 frames. At ~400 frames per episode that is
#: ~1.2e8 frames for the HIEM stage alone: about 5 hours per run at HIEM's 7k frames/s on one
#: core, so the whole table (26 runs, the slower A2C among them) takes several days on 2 cores.
PAPER = replace(
    LAPTOP,
    budget="paper",
    learning_rate=1e-4,
    target_update_interval=100_000,
    decay_episodes=10_000,
    eval_freq=2_000_000,
    progress_freq=1_000_000,
    methods=_rows(300_000 * 500, episodes=300_000),
)

#: Smoke test (CI): the one-room studio, tiny budgets, 4 envs, 1 seed, few and short episodes; it
#: runs the staged pipeline (proxy -> h-DQN -> HIEM family) end to end.
QUICK = replace(
    LAPTOP,
    budget="quick",
    scene="studio",
    seeds=(0,),
    n_eval_episodes=6,
    n_curve_episodes=3,
    eval_freq=200,
    max_episode_steps=60,
    n_envs=4,
    batch_size=32,
    hidden=32,
    learning_rate=1e-3,
    learning_starts=100,
    buffer_size=2_000,
    dqn_buffer_size=2_000,
    target_update_interval=200,
    decay_episodes=5,
    alpha_warmup_episodes=1,
    progress_freq=200,
    checkpoint_freq=200,
    methods=_rows(400),
)

BUDGETS: dict[str, Settings] = {"quick": QUICK, "laptop": LAPTOP, "paper": PAPER}
#: the default budget (``hiem-reproduce`` without ``--budget``)
FULL = LAPTOP

#: Evaluation protocols: name -> (deterministic, epsilon, or None for ``Settings.eval_epsilon``).
#: The first, the authors' (epsilon 0.1 at both levels, alpha 0), gives the table's figures.
PROTOCOLS: dict[str, tuple[bool, float | None]] = {
    "authors": (False, None),
    "greedy": (True, 0.0),
    "epsilon_0.05": (False, 0.05),
}

FIGURE_METHODS = ("dqn", "h-dqn", "hiem-low", "hiem")


# ----------------------------------------------------------------------------- envs and models
#: side of HIEM's and OC's downsampled maps, and of the env's per-pose pooled keys that spare them the downsampling
MAP_RESOLUTION = 10


def make_env(settings: Settings, kind: str, perception: bool = False) -> gym.Env:
    """One env for ``kind`` (figures, the untrained rows): DQN and A2C get HIEM's inputs with a
    4-frame history (the others stack themselves).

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
    return wrap_history(env) if kind in ("dqn", "a2c") else env


class VecHistory(VecEnvWrapper):
    """:func:`~hiem_sb3.wrap_history` for a VecEnv: HIEM's inputs (segmentation, depth, target),
    the last ``history`` observations stacked.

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
        single = spaces.Dict({k: space[k] for k in INPUT_KEYS})
        super().__init__(venv, observation_space=batch_space(single, history))
        self.history = history
        self._stack = {
            k: np.zeros((venv.num_envs, history, *(space[k].shape or ())), dtype=space[k].dtype) for k in INPUT_KEYS
        }

    def _stacked(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._stack.items()}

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
    if spec.kind in ("hiem", "oc") and not spec.perception:  # pooled maps are ground truth
        kwargs["pooled_resolution"] = MAP_RESOLUTION
    venv = make_vec_env("ObjectSearch-v0", n_envs=n_envs, seed=seed, env_kwargs=kwargs)
    if spec.perception:
        if perception is None:
            raise ValueError(f"row {spec.label!r} needs a PredictedPerception env (perception=)")
        venv = VecPredictedPerception(venv, perception)
    return VecHistory(venv) if spec.kind in ("dqn", "a2c") else venv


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

    buffer = max(s.buffer_size // n_envs, 1)  # HIEM's and OC's buffer_size counts transitions per env
    policy_kwargs = {"net_arch": s.hidden, "resolution": MAP_RESOLUTION}
    if spec.kind == "oc":
        return OptionCritic(
            "MultiInputPolicy",
            env,
            buffer_size=buffer,
            exploration_fraction=s.exploration_fraction,
            policy_kwargs=policy_kwargs,
            **off_policy,
            **spec.kwargs,
        )
    if spec.kind != "hiem":
        raise ValueError(f"unknown method kind {spec.kind!r}")
    return HIEM(
        "MultiInputPolicy",
        env,
        buffer_size=buffer,
        concurrent_learner=s.concurrent_learner,
        alpha_warmup_episodes=s.alpha_warmup_episodes,
        alpha_decay_episodes=s.decay_episodes,
        exploration_decay_episodes=s.decay_episodes,
        policy_kwargs=policy_kwargs,
        **off_policy,
        **spec.kwargs,
    )


def part_fingerprint(model: Any, part: str) -> str:
    """SHA-256 of a policy part's weights (its ``state_dict``, in key order): equal iff the weights are.

    :param model: a model with a ``policy``
    :param part: dotted module path, e.g. ``"proxy"``
    """
    module: Any = model.policy
    for name in part.split("."):
        module = getattr(module, name)
    digest = hashlib.sha256()
    for key, tensor in module.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


@contextmanager
def evaluation_alpha(model: Any) -> Iterator[None]:
    """alpha 0 inside the block (the authors' evaluation) for a HIEM model whose alpha is scheduled;
    fixed alphas (h-DQN, HIEM-low, HIEM-proxy) and other models are left alone.

    :param model: the model
    """
    if not hasattr(model, "alpha") or getattr(model, "fixed_alpha", 1.0) is not None:
        yield
        return
    previous = model.alpha
    model.alpha = 0.0
    try:
        yield
    finally:
        model.alpha = previous


def evaluate_batch(
    model: Any, venv: VecEnv, episodes: Sequence[Episode], deterministic: bool, exploration_rate: float | None
) -> dict[str, Any]:
    """:func:`hiem_sb3.evaluate` on fixed episodes played side by side, one per sub-env of ``venv``.

    Each sub-env starts one episode (``set_options``) and its first end is recorded; the rest of
    the batch plays on until every episode has ended. The metrics are :func:`evaluate`'s. One
    caveat: SB3's DQN draws its epsilon coin once per batch, so its random steps coincide across
    the episodes played together (each episode's own steps are as in :func:`evaluate`).

    :param model: a model with SB3's ``predict``
    :param venv: a VecEnv of the model's inputs (chunks of ``num_envs`` episodes)
    :param episodes: the fixed episodes
    :param deterministic: passed to ``predict``
    :param exploration_rate: epsilon of the epsilon-greedy models (None: left alone)
    :return: :func:`evaluate`'s dict
    """
    base, n = base_vec_env(venv), venv.num_envs
    records: list[EpisodeRecord] = []
    with exploration(model, exploration_rate), evaluation_alpha(model):
        for lo in range(0, len(episodes), n):
            chunk = list(episodes[lo : lo + n])
            base.set_options([e.options() for e in chunk + [chunk[-1]] * (n - len(chunk))])
            obs = venv.reset()
            for i, episode in enumerate(chunk):
                got = base.reset_infos[i]
                if got["target_name"] != episode.target or tuple(got["pose"]) != tuple(episode.start_pose):
                    raise ValueError(f"episode {lo + i} did not start as asked: {got['target_name']} at {got['pose']}")
            ended: list[EpisodeRecord | None] = [None] * len(chunk)
            steps = np.zeros(n, dtype=np.int64)
            starts, state = np.ones(n, dtype=bool), None
            while any(r is None for r in ended):
                actions, state = model.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
                obs, _, dones, infos = venv.step(np.asarray(actions).reshape(n))
                steps += 1
                for i in np.flatnonzero(dones[: len(chunk)]).tolist():
                    if ended[i] is None:
                        info = infos[i]
                        ended[i] = EpisodeRecord(
                            target=str(info["target_name"]),
                            success=bool(info["is_success"]),
                            steps=int(steps[i]),
                            min_steps=int(info["start_shortest_path_length"]),
                            start_pose=chunk[i].start_pose,
                        )
                starts = np.asarray(dones, dtype=bool)
            records.extend(r for r in ended if r is not None)
    return summarize(records)


class ProgressCallback(BaseCallback):
    """Prints frames, episodes, elapsed time and the latest evaluation SPL every ``freq`` frames.

    :param name: the method
    :param total: its frame budget
    :param freq: frames between lines
    :param eval_callback: where the latest evaluation and the episode count are read
    """

    def __init__(self, name: str, total: int, freq: int, eval_callback: CurveCallback) -> None:
        super().__init__()
        self.name, self.total, self.freq, self.eval_callback = name, total, freq, eval_callback
        self.start = time.perf_counter()
        self._last = 0

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.freq:
            self._last = self.num_timesteps
            spl = self.eval_callback.last_metrics.get("spl")
            shown = "-" if spl is None else f"{spl:.3f}"
            elapsed = time.perf_counter() - self.start
            print(
                f"  [{self.name}] {self.num_timesteps}/{self.total} frames, {self.eval_callback.n_episodes} "
                f"episodes, {elapsed:.0f} s, eval SPL {shown}",
                flush=True,
            )
        return True


class CurveCallback(ObjectSearchEvalCallback):
    """:class:`ObjectSearchEvalCallback` evaluating with :func:`evaluate_batch`, counting the training
    episodes, recording frames, episodes and training wall time (evaluations left out) per point,
    and stopping training after ``max_episodes`` episodes (0: never).

    :param eval_env: a VecEnv of ``len(episodes)`` sub-envs (or fewer: played in chunks)
    :param eval_freq: frames between evaluations
    :param episodes: the fixed curve episodes
    :param exploration_rate: evaluation epsilon (alpha 0, :func:`evaluation_alpha`)
    :param log_path: folder of ``evaluations.json``
    :param max_episodes: training episode budget (0: none)
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_freq: int,
        episodes: list[Episode],
        exploration_rate: float,
        log_path: Path,
        max_episodes: int = 0,
    ) -> None:
        super().__init__(
            eval_env,
            eval_freq=eval_freq,
            episodes=episodes,
            log_path=log_path,
            deterministic=False,
            exploration_rate=exploration_rate,
            verbose=0,
        )
        self.max_episodes = int(max_episodes)
        self.n_episodes = 0
        self.start = time.perf_counter()
        self.eval_wall = 0.0
        self.curve: list[dict[str, Any]] = []

    def train_wall(self) -> float:
        """Seconds of training so far, evaluations left out."""
        return time.perf_counter() - self.start - self.eval_wall

    def out_of_episodes(self) -> bool:
        """Whether the training episode budget is spent."""
        return bool(self.max_episodes and self.n_episodes >= self.max_episodes)

    def extra_state(self, init: dict[str, Any] | None) -> dict[str, Any]:
        """What a checkpoint keeps of this callback beyond the evaluations (and the run's ``init``).

        :param init: the run's stage init record (kept with the checkpoint, for the result)
        """
        return {"curve": self.curve, "n_episodes": self.n_episodes, "train_wall": self.train_wall(), "init": init}

    def set_extra_state(self, state: dict[str, Any]) -> dict[str, Any] | None:
        """Restore :meth:`extra_state`; returns the run's ``init`` record.

        :param state: from :meth:`extra_state`
        """
        self.curve = list(state["curve"])
        self.n_episodes = int(state["n_episodes"])
        self.start, self.eval_wall = time.perf_counter() - float(state["train_wall"]), 0.0
        init: dict[str, Any] | None = state["init"]
        return init

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None:
            self.n_episodes += int(np.sum(dones))
        keep_going = super()._on_step()
        return keep_going and not self.out_of_episodes()

    def _evaluate(self) -> dict[str, Any]:
        wall = self.train_wall()
        start = time.perf_counter()
        assert self.episodes is not None
        metrics = evaluate_batch(self.model, self.eval_env, self.episodes, False, self.exploration_rate)  # type: ignore[arg-type]
        self.eval_wall += time.perf_counter() - start
        self.curve.append(
            {
                "timesteps": int(self.num_timesteps),
                "episodes": self.n_episodes,
                "wall_s": wall,
                "spl": metrics["spl"],
                "success_rate": metrics["success_rate"],
            }
        )
        return metrics


def rollout(model: Any, env: gym.Env, episode: Episode) -> dict[str, Any]:
    """Play one episode (as evaluations do: ``deterministic=False``) and record the poses and (for
    HIEM-family models) the running sub-goal label.

    :param model: a policy with SB3-style ``predict``
    :param env: its evaluation env
    :param episode: the start
    :return: ``poses``, ``subgoals`` (label id per pose, or None), ``success``, ``steps``
    """
    obs, info = env.reset(options=episode.options())
    poses = [tuple(int(v) for v in info["pose"])]
    subgoals: list[int] | None = [] if hasattr(model, "subgoal_labels") else None
    state: Any = None
    first, done = True, False
    while not done:
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        action, state = model.predict(batch, state=state, episode_start=np.array([first]), deterministic=False)
        if subgoals is not None:
            subgoals.append(int(model.subgoal_labels(state)[0]))
        obs, _, terminated, truncated, info = env.step(int(np.asarray(action).reshape(-1)[0]))
        poses.append(tuple(int(v) for v in info["pose"]))
        first, done = False, terminated or truncated
    if subgoals is not None:
        subgoals.append(subgoals[-1] if subgoals else -1)
    success = bool(info["is_success"])
    return {"poses": poses, "subgoals": subgoals, "success": success, "steps": len(poses) - 1}


def _clean(value: Any) -> Any:
    """JSON-safe copy (NaN -> None, tuples -> lists, numpy scalars -> Python)."""
    return json.loads(
        json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else str(o)), parse_constant=lambda _: None
    )


def settings_conflicts(previous: dict[str, Any], current: dict[str, Any], out: Path) -> list[str]:
    """The settings that differ from a folder's saved run in a way that would mix results.

    Every shared setting counts but the seeds (runs of other seeds add up); of the rows, only
    those with a saved result (of any seed) whose spec changed (a row added to or dropped from
    the budget can join the folder's table).

    :param previous: the folder's ``settings.json``
    :param current: this run's settings, JSON-safe
    :param out: the folder
    """
    # a setting added since the folder was written had its default value then
    defaults = {k: v for k, v in _clean(asdict(Settings())).items() if k not in ("methods", "seeds")}
    changed = sorted(
        k
        for k in set(previous) | set(current)
        if k not in ("methods", "seeds") and previous.get(k, defaults.get(k)) != current.get(k, defaults.get(k))
    )
    before, now = previous.get("methods", {}), current.get("methods", {})
    for key in sorted(set(before) & set(now)):
        folder = out / "methods" / key
        saved = (folder / "result.json").exists() or any(folder.glob("seed*/result.json"))
        if before[key] != now[key] and saved:
            changed.append(f"methods.{key}")
    return changed


def figure_episode(settings: Settings, episodes: Sequence[Episode]) -> int:
    """Index of the Fig. 3 start: shortest path at ``settings.figure_quantile`` of the fixed episodes'.

    :param settings: the run's settings
    :param episodes: the fixed evaluation episodes
    """
    env = make_env(settings, "hiem")
    lengths = np.array([env.reset(options=e.options())[1]["start_shortest_path_length"] for e in episodes])
    env.close()
    wanted = np.quantile(lengths, settings.figure_quantile)
    return int(np.argmin(np.abs(lengths - wanted)))


def method_folder(out: Path, key: str, seed: int) -> Path:
    """Where a (row, seed) run keeps ``model.zip`` and ``result.json``.

    :param out: the output folder
    :param key: the row
    :param seed: the seed
    """
    return out / "methods" / key / f"seed{seed}"


def run_seeds(settings: Settings, key: str) -> tuple[int, ...]:
    """The seeds a row runs with: all of them for learned rows, the first for Oracle and Random.

    :param settings: the run's settings
    :param key: the row
    """
    return settings.seeds if settings.methods[key].timesteps else settings.seeds[:1]


def _hierarchy_stats(model: Any) -> dict[str, Any]:
    """Mean option length and intrinsic success rate of HIEM's last (up to 1,000) training options."""
    lengths, successes = getattr(model, "_option_lengths", None), getattr(model, "_option_successes", None)
    if not lengths:
        return {}
    return {
        "option_length_mean": float(np.mean(lengths)),
        "intrinsic_success_rate": float(np.mean(successes)) if successes else None,
        "n_options": len(lengths),
    }


def _init_from_stage(model: Any, spec: MethodSpec, out: Path, seed: int) -> dict[str, Any]:
    """Copy ``spec.init_parts`` of the stage ``spec.init_from`` (same seed) into ``model``.

    :param model: the row's new model
    :param spec: the row
    :param out: the output folder
    :param seed: the seed (the stage's run of the same seed)
    :return: the stage, the parts, the frozen ones and the parts' fingerprints in the source and
        right after the copy (the result's ``init``)
    """
    assert spec.init_from is not None
    source = method_folder(out, spec.init_from, seed) / "model.zip"
    if not source.exists():
        raise FileNotFoundError(f"{spec.label} starts from {spec.init_from!r}, seed {seed}: no {source}")
    model.init_from(source, parts=spec.init_parts, freeze=spec.freeze)
    src = type(model).load(source, device="cpu")
    return {
        "from": spec.init_from,
        "parts": list(spec.init_parts),
        "frozen": list(model.frozen_parts),
        "source": {p: part_fingerprint(src, p) for p in spec.init_parts},
        "start": {p: part_fingerprint(model, p) for p in spec.init_parts},
    }


def run_method(
    key: str,
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int = 0,
    overwrite: bool = False,
    seed: int | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Train (if learned), checkpoint and evaluate one (row, seed); skip it when its result exists.

    A row with ``init_from`` starts from that stage's ``model.zip`` of the same seed
    (``init_parts`` copied, ``freeze`` frozen); the fingerprints of the copied parts, in the
    source and right after the copy, go into the result (``init``).

    :param key: the row's key in ``settings.methods``
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo the run even if its result exists
    :param seed: the seed (None: the first of ``settings.seeds``)
    :param resume: continue from the run's last checkpoint, if it has one (else it starts afresh)
    :return: the run's result (also written to ``methods/<key>/seed<seed>/result.json``)
    """
    spec = settings.methods[key]
    seed = settings.seeds[0] if seed is None else int(seed)
    folder = method_folder(out, key, seed)
    result_path = folder / "result.json"
    if result_path.exists() and not overwrite:
        print(f"{spec.label}, seed {seed}: result exists ({result_path}), skipped", flush=True)
        return dict(json.loads(result_path.read_text()), skipped=True)
    folder.mkdir(parents=True, exist_ok=True)
    if spec.timesteps:
        budget = (
            f"{spec.episodes} episodes (at most {spec.timesteps} frames)"
            if spec.episodes
            else f"{spec.timesteps} frames"
        )
        print(f"{spec.label}, seed {seed}: training {budget}", flush=True)
    else:
        print(f"{spec.label}: evaluating", flush=True)
    np.random.seed(seed)  # SB3's and HIEM's epsilon-greedy draw from numpy's global generator
    perception = make_env(settings, "hiem", True) if spec.perception else None
    figure = (key in FIGURE_METHODS or spec.kind == "oracle") and seed == settings.seeds[0]
    # one env for the untrained rows (they read its pose) and the Fig. 3 rollout
    single = perception
    if single is None and (figure or not spec.timesteps):
        single = make_env(settings, spec.kind)
    closing: list[Any] = [single] if single is not None else []
    curve: list[dict[str, Any]] = []
    train_wall, n_train_episodes, init, stats = 0.0, 0, None, {}
    if not spec.timesteps:
        model = build_model(spec, settings, single, seed)
        evaluator = None
    else:
        train_env = make_vec(settings, spec, settings.n_envs, seed, perception)
        closing.append(train_env)
        model = build_model(spec, settings, train_env, seed)
        checkpoint = latest_checkpoint(folder) if resume else None
        if checkpoint is None:
            shutil.rmtree(folder / CHECKPOINTS, ignore_errors=True)  # a fresh run's checkpoints only
        if checkpoint is None and spec.init_from is not None:
            init = _init_from_stage(model, spec, out, seed)
        # the curves' and the final evaluations (the latter in chunks of n_curve_episodes)
        evaluator = make_vec(settings, spec, min(settings.n_curve_episodes, len(episodes)), seed + 10_000, perception)
        closing.append(evaluator)
        eval_cb = CurveCallback(
            evaluator,
            settings.eval_freq,
            episodes[: settings.n_curve_episodes],
            settings.eval_epsilon,
            folder,
            max_episodes=spec.episodes,
        )
        start_frames = 0
        if checkpoint is not None:
            model = type(model).load(checkpoint / "model.zip", env=train_env, device=model.device)
            start_frames = restore_checkpoint(model, train_env, eval_cb, checkpoint, who="hiem-reproduce")
            init = eval_cb.set_extra_state(checkpoint_extra(checkpoint))
            # the replay buffer is not checkpointed: it refills before the updates go on (counted from
            # the settings, not the loaded model, whose value an earlier resume has already moved)
            if hasattr(model, "learning_starts"):
                model.learning_starts = start_frames + settings.learning_starts
            print(f"{spec.label}, seed {seed}: resumed at {start_frames} frames ({checkpoint})", flush=True)
        progress = ProgressCallback(f"{spec.label}, seed {seed}", spec.timesteps, settings.progress_freq, eval_cb)
        callbacks: list[BaseCallback] = [eval_cb, progress]
        if settings.checkpoint_freq > 0:
            callbacks.append(
                ResumableCheckpointCallback(
                    folder / CHECKPOINTS,
                    settings.checkpoint_freq,
                    train_env,
                    eval_cb,
                    start=start_frames,
                    extra_state=lambda: eval_cb.extra_state(init),
                )
            )
        if spec.timesteps > start_frames and not eval_cb.out_of_episodes():
            model.learn(
                spec.timesteps - start_frames,
                callback=CallbackList(callbacks),
                reset_num_timesteps=start_frames == 0,
            )
        train_wall, n_train_episodes, curve = eval_cb.train_wall(), eval_cb.n_episodes, eval_cb.curve
        stats = _hierarchy_stats(model)
        model.save(folder / "model")
    start = time.perf_counter()
    protocols: dict[str, Any] = {}
    for name, (deterministic, epsilon) in PROTOCOLS.items():
        eps = settings.eval_epsilon if epsilon is None else epsilon
        np.random.seed(seed)
        if evaluator is None:  # Oracle, Random: one env (they read its pose)
            assert single is not None
            metrics = evaluate(model, single, episodes=episodes, deterministic=deterministic, exploration_rate=eps)
        else:
            metrics = evaluate_batch(model, evaluator, episodes, deterministic, eps)
        protocols[name] = metrics
    eval_wall = time.perf_counter() - start
    trajectory = None
    if figure:
        assert single is not None
        with exploration(model, settings.eval_epsilon), evaluation_alpha(model):
            trajectory = dict(rollout(model, single, episodes[figure_index]), episode=figure_index)
    table = protocols[next(iter(PROTOCOLS))]
    result = _clean(
        {
            "key": key,
            "label": spec.label,
            "kind": spec.kind,
            "seed": seed,
            "row": spec.row,
            "perception": "predicted" if spec.perception else "ground truth",
            "timesteps": int(getattr(model, "num_timesteps", 0)) if spec.timesteps else 0,
            "train_episodes": n_train_episodes,
            "train_wall_s": train_wall,
            "eval_wall_s": eval_wall,
            "metrics": {k: table[k] for k in (*METRIC_KEYS, "n_episodes", "per_target")},
            "protocols": {n: {k: m[k] for k in (*METRIC_KEYS, "n_episodes")} for n, m in protocols.items()},
            "hierarchy": stats,
            "init": init,
            "episodes": table["episodes"],
            "curve": curve,
            "trajectory": trajectory,
        }
    )
    result_path.write_text(json.dumps(result, indent=1) + "\n")
    m = result["metrics"]
    print(
        f"{spec.label}, seed {seed}: SR {m['success_rate']:.2f}, SPL {m['spl']:.3f}, train {train_wall:.0f} s, "
        f"eval {eval_wall:.0f} s",
        flush=True,
    )
    for env in closing:
        env.close()
    return result


def _run_method_job(args: tuple[Any, ...]) -> dict[str, Any]:
    key, settings, out, episodes, figure_index, overwrite, seed, resume = args
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0 in the worker)

    if settings.num_threads > 0:
        th.set_num_threads(settings.num_threads)
    return run_method(key, settings, out, episodes, figure_index, overwrite, seed, resume)


def with_stages(keys: Sequence[str], settings: Settings) -> list[str]:
    """``keys`` with the stages they start from (``init_from``, recursively), in the settings' order.

    :param keys: the rows asked for
    :param settings: the run's settings
    """
    wanted: set[str] = set()
    for key in keys:
        while key is not None and key not in wanted:
            wanted.add(key)
            key = settings.methods[key].init_from  # type: ignore[assignment]
    return [k for k in settings.methods if k in wanted]


def run_methods(
    keys: Sequence[str],
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int,
    overwrite: bool,
    jobs: int = 1,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> list[dict[str, Any]]:
    """:func:`run_method` for each (row, seed), ``jobs`` at a time in worker processes (1: in this one).

    A run starts once the stage it starts from (same seed) has finished; the stages others
    depend on (proxy, h-DQN) are started first, the independent rows fill the other worker.

    :param keys: the rows (with the stages they start from: :func:`with_stages`)
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo runs whose results exist
    :param jobs: runs at once (each process uses ``settings.num_threads`` torch threads); with
        ``backend="ray"`` and no ``address``, the CPUs of the local Ray cluster
    :param backend: ``"local"`` (worker processes of this machine) or ``"ray"`` (:func:`run_on_ray`)
    :param address: with ``backend="ray"``, the cluster to join (None: start a local one)
    :param resume: runs interrupted in training by an earlier command continue from their last
        checkpoint (else their checkpoints are removed first)
    """
    if jobs < 1:
        raise SystemExit(f"--jobs must be at least 1, got {jobs}")
    if backend not in BACKENDS:
        raise SystemExit(f"unknown --backend {backend!r}; valid: {', '.join(BACKENDS)}")
    keys = with_stages(keys, settings)
    tasks = [(k, s) for k in keys for s in run_seeds(settings, k)]
    depends = {(k, s): (settings.methods[k].init_from, s) for k, s in tasks if settings.methods[k].init_from}
    needed = {d for d in depends.values()}
    # stages others wait on first, then the HIEM family, then the rest; seeds in order
    priority = {t: (0 if t in needed else 1 if t in depends else 2, keys.index(t[0]), t[1]) for t in tasks}
    tasks.sort(key=priority.__getitem__)

    if not resume:  # runs start afresh: drop what earlier commands left, so that only this one's checkpoints count
        for key, seed in tasks:
            shutil.rmtree(method_folder(out, key, seed) / CHECKPOINTS, ignore_errors=True)

    def job(task: tuple[str, int]) -> tuple[Any, ...]:
        # every run resumes from a checkpoint of its own: a Ray retry of a crashed run goes on from there
        return (task[0], settings, out, episodes, figure_index, overwrite, task[1], True)

    if backend == "ray":
        return run_on_ray(tasks, depends, job, jobs, keys, address)
    if jobs == 1 or len(tasks) < 2:
        done: dict[tuple[str, int], dict[str, Any]] = {}
        for task in sorted(tasks, key=lambda t: (keys.index(t[0]), t[1])):  # stages precede their rows
            done[task] = _run_method_job(job(task))
        return [done[t] for t in sorted(done, key=lambda t: (keys.index(t[0]), t[1]))]
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from multiprocessing import get_context

    results: dict[tuple[str, int], dict[str, Any]] = {}
    waiting = list(tasks)
    running: dict[Future[dict[str, Any]], tuple[str, int]] = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        while waiting or running:
            for task in list(waiting):
                if len(running) >= jobs:
                    break
                dep = depends.get(task)
                if dep is None or dep in results:
                    waiting.remove(task)
                    running[pool.submit(_run_method_job, job(task))] = task
            if not running:  # cannot happen for the budgets' acyclic stages
                raise RuntimeError(f"runs {waiting} wait on stages that are not scheduled")
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                results[running.pop(future)] = future.result()  # a failed run stops the table
    return [results[t] for t in sorted(results, key=lambda t: (keys.index(t[0]), t[1]))]


#: Where runs execute: ``local`` worker processes, or tasks on a Ray cluster (``pip install hiem[ray]``).
BACKENDS = ("local", "ray")
#: Times Ray runs a failed (row, seed) again, on a crashed worker or a raised error, before reporting it.
RAY_RETRIES = 2


def run_on_ray(
    tasks: Sequence[tuple[str, int]],
    depends: dict[tuple[str, int], tuple[str | None, int]],
    job: Any,
    jobs: int,
    keys: Sequence[str],
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run each (row, seed) as a Ray task, each once the stage it starts from has finished.

    ``ray.init()`` starts a local cluster of ``jobs`` CPUs unless ``address`` names one to join
    (there ``--out`` must be a folder every node sees). A task takes one CPU; Ray retries a failed
    one :data:`RAY_RETRIES` times, from the run's last checkpoint. Runs that still fail, and the
    runs waiting on them, are reported together at the end; the results of the others are saved
    in their folders all the same.

    :param tasks: the (row, seed) runs
    :param depends: run -> the stage run it starts from
    :param job: run -> the arguments of :func:`_run_method_job`
    :param jobs: CPUs of a local cluster
    :param keys: the rows, in table order
    :param address: Ray cluster address (None: a local cluster)
    """
    try:
        import ray
    except ImportError as err:
        raise SystemExit("--backend ray needs Ray: pip install 'hiem[ray]'") from err
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=jobs, include_dashboard=False)
    remote = ray.remote(num_cpus=1, max_retries=RAY_RETRIES, retry_exceptions=True)(_run_method_job)
    results: dict[tuple[str, int], dict[str, Any]] = {}
    failed: dict[tuple[str, int], str] = {}
    waiting = list(tasks)
    running: dict[Any, tuple[str, int]] = {}
    try:
        while waiting or running:
            for task in list(waiting):
                dep = depends.get(task)
                if dep in failed:
                    waiting.remove(task)
                    failed[task] = f"not run: its stage {dep[0]} (seed {dep[1]}) failed"
                elif dep is None or dep in results:
                    waiting.remove(task)
                    running[remote.remote(job(task))] = task
            if not running:
                break
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                task = running.pop(ref)
                try:
                    results[task] = ray.get(ref)
                except Exception as err:  # the task's error after its retries
                    failed[task] = f"failed after {RAY_RETRIES} retries: {type(err).__name__}: {err}"
                    print(f"{task[0]} (seed {task[1]}) {failed[task]}", flush=True)
    finally:
        if started:
            ray.shutdown()
    if failed:
        report = "; ".join(f"{k} seed {s}: {why}" for (k, s), why in sorted(failed.items()))
        raise SystemExit(f"{len(failed)} of {len(tasks)} runs did not finish on Ray: {report}")
    return [results[t] for t in sorted(results, key=lambda t: (keys.index(t[0]), t[1]))]


# ----------------------------------------------------------------------------- outputs
def _fmt(value: Any, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _mean_std(values: Sequence[Any]) -> tuple[float | None, float | None]:
    """Mean and (population) std of the known values; std None for fewer than two."""
    known = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not known:
        return None, None
    return float(np.mean(known)), (float(np.std(known)) if len(known) > 1 else None)


def _mean_curve(curves: Sequence[Sequence[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Point-by-point mean over seeds (the points every seed has)."""
    n = min((len(c) for c in curves), default=0)
    keys = ("timesteps", "episodes", "wall_s", "spl", "success_rate")
    return [{k: _mean_std([c[i].get(k) for c in curves])[0] for k in keys} for i in range(n)]


def summarize_row(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One row over its seeds: mean and std of every metric of every protocol, the per-seed results,
    the mean learning curve, and the first seed's trajectory and episodes (Fig. 3).

    :param runs: the row's per-seed results, first seed first
    """
    first = runs[0]
    protocols = {}
    for name in first["protocols"]:
        stats: dict[str, Any] = {}
        for metric in METRIC_KEYS:
            mean, std = _mean_std([r["protocols"][name][metric] for r in runs])
            stats[metric], stats[f"{metric}_std"] = mean, std
        protocols[name] = stats
    hierarchy: dict[str, Any] = {}
    for metric in ("option_length_mean", "intrinsic_success_rate"):
        mean, std = _mean_std([r.get("hierarchy", {}).get(metric) for r in runs])
        if mean is not None:
            hierarchy[metric], hierarchy[f"{metric}_std"] = mean, std
    table = protocols[next(iter(first["protocols"]))]
    return {
        "key": first["key"],
        "label": first["label"],
        "kind": first["kind"],
        "row": first.get("row", True),
        "perception": first["perception"],
        "seeds": [r["seed"] for r in runs],
        "timesteps": _mean_std([r["timesteps"] for r in runs])[0],
        "train_episodes": _mean_std([r.get("train_episodes", 0) for r in runs])[0],
        "train_wall_s": _mean_std([r["train_wall_s"] for r in runs])[0],
        "eval_wall_s": _mean_std([r["eval_wall_s"] for r in runs])[0],
        "metrics": table,
        "protocols": protocols,
        "hierarchy": hierarchy,
        "curve": _mean_curve([r["curve"] for r in runs]),
        "trajectory": first.get("trajectory"),
        "episodes": first["episodes"],
        "per_seed": {str(r["seed"]): {k: v for k, v in r.items() if k not in ("skipped", "episodes")} for r in runs},
    }


def _pm(stats: dict[str, Any], metric: str, digits: int = 2) -> str:
    mean, std = stats.get(metric), stats.get(f"{metric}_std")
    if mean is None:
        return "-"
    return _fmt(mean, digits) if std is None else f"{_fmt(mean, digits)} ± {_fmt(std, digits)}"


def make_table(rows: Sequence[dict[str, Any]]) -> str:
    """The paper's Table I in Markdown (mean ± std over seeds, the authors' evaluation protocol),
    then SR / SPL under the other protocols and HIEM's option statistics per stage.

    :param rows: the rows' summaries (:func:`summarize_row`), in order; stages are left out of Table I
    """
    lines = [
        "| Method | seeds | SR | AS / MS | SPL | AR | frames | episodes | train (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        if not r.get("row", True):
            continue
        m = r["metrics"]
        lines.append(
            f"| {r['label']} | {len(r['seeds'])} | {_pm(m, 'success_rate')} | {_fmt(m['avg_steps'])} / "
            f"{_fmt(m['avg_min_steps'])} | {_pm(m, 'spl')} | {_pm(m, 'avg_discounted_return')} "
            f"| {r['timesteps']:,.0f} | {r['train_episodes']:,.0f} | {r['train_wall_s']:.0f} |"
        )
    names = list(rows[0]["protocols"]) if rows else []
    lines += [
        "",
        "SR / SPL under each evaluation protocol (authors': epsilon 0.1 at both levels, alpha 0), "
        "and HIEM's mean option length and intrinsic success rate at the end of each stage's training:",
        "",
        "| Method | " + " | ".join(f"SR {n} | SPL {n}" for n in names) + " | option length | intrinsic SR |",
        "| --- |" + " ---: |" * (2 * len(names) + 2),
    ]
    for r in rows:
        cells = [f"{_pm(r['protocols'][n], 'success_rate')} | {_pm(r['protocols'][n], 'spl')}" for n in names]
        h = r.get("hierarchy", {})
        lines.append(
            f"| {r['label']} | " + " | ".join(cells) + f" | {_pm(h, 'option_length_mean', 1)} "
            f"| {_pm(h, 'intrinsic_success_rate')} |"
        )
    return "\n".join(lines) + "\n"


_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def _nice_max(value: float) -> float:
    """The axis end: ``value`` rounded up to 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 times a power of ten."""
    if value <= 0:
        return 1.0
    power = 10 ** math.floor(math.log10(value))
    return next(m * power for m in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10) if m * power >= value)


def _axis_label(value: float) -> str:
    for unit, size in (("M", 1e6), ("k", 1e3)):
        if value >= size:
            return f"{value / size:g}{unit}"
    return f"{value:g}"


def plot_curves(results: Sequence[dict[str, Any]], path: Path, title: str = "evaluation SPL (mean over seeds)") -> None:
    """Evaluation SPL (mean over seeds) against training frames and against training wall time,
    side by side, one line per learned row (cv2 drawing, RGB PNG).

    :param results: the rows' summaries (:func:`summarize_row`), with their ``curve``
    :param path: the PNG to write
    :param title: the y axis' title
    """
    from hiem_envs.viz import save_png

    font = cv2.FONT_HERSHEY_SIMPLEX
    learned = [r for r in results if r["curve"]]
    label_width = max([cv2.getTextSize(r["label"], font, 0.5, 1)[0][0] for r in learned] + [100])
    panel_w, height, left, top, bottom = 560, 520, 70, 50, 60
    width = 2 * (left + panel_w) + 40 + 33 + label_width + 20  # the legend right of the panels
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    # the SPL axis ends at the next 0.1 above the best point (SPL 1 would squash low curves flat)
    best = max([c["spl"] or 0.0 for r in learned for c in r["curve"]] + [0])
    top_spl = min(1.0, max(0.2, math.ceil(10 * best) / 10))
    max_wall = max([c["wall_s"] or 0.0 for r in learned for c in r["curve"]] + [1.0])
    wall_in_min = max_wall >= 600
    scale = 60.0 if wall_in_min else 1.0
    panels = (
        ("timesteps", "training frames", 1.0, [c["timesteps"] for r in learned for c in r["curve"]]),
        ("wall_s", "training wall time (" + ("min" if wall_in_min else "s") + ")", scale, [max_wall]),
    )
    for p, (x_key, x_title, x_scale, xs) in enumerate(panels):
        x_max = _nice_max(max([x / x_scale for x in xs] + [1e-9]))
        x0 = left + p * (left + panel_w)
        x1, y0, y1 = x0 + panel_w, height - bottom, top

        def px(x: float, spl: float, x0: int = x0, x1: int = x1, x_max: float = x_max) -> tuple[int, int]:
            return int(x0 + (x1 - x0) * x / x_max), int(height - bottom + (top - height + bottom) * spl / top_spl)

        cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        for i in range(6):
            spl = top_spl * i / 5
            cv2.line(img, px(0, spl), px(x_max, spl), (225, 225, 225), 1)
            cv2.putText(img, f"{spl:.2f}", (x0 - 45, px(0, spl)[1] + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            x = x_max * i / 5
            text = _axis_label(x)
            tw = cv2.getTextSize(text, font, 0.45, 1)[0][0]
            cv2.putText(img, text, (px(x, 0)[0] - tw // 2, y0 + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tw = cv2.getTextSize(x_title, font, 0.55, 1)[0][0]
        cv2.putText(img, x_title, ((x0 + x1 - tw) // 2, height - 15), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, title, (x0 - 45, 30), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for i, r in enumerate(learned):
            color = _COLORS[i % len(_COLORS)]
            points = [px((c[x_key] or 0.0) / x_scale, c["spl"] or 0.0) for c in r["curve"]]
            for a, b in itertools.pairwise(points):
                cv2.line(img, a, b, color, 2, cv2.LINE_AA)
            for q in points:
                cv2.circle(img, q, 3, color, -1, cv2.LINE_AA)
    legend_x = 2 * (left + panel_w) + 40
    for i, r in enumerate(learned):
        color = _COLORS[i % len(_COLORS)]
        y = top + 10 + 24 * i
        cv2.line(img, (legend_x, y), (legend_x + 25, y), color, 3)
        cv2.putText(img, r["label"], (legend_x + 33, y + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    save_png(path, img)


def plot_trajectories(results: Sequence[dict[str, Any]], settings: Settings, path: Path) -> bool:
    """Fig. 3: top-down trajectories of DQN, h-DQN, HIEM-low and HIEM from one start, tiled 2 x 2.

    :param results: the rows' results (those with a ``trajectory``)
    :param settings: the run's settings (for the scene)
    :param path: the PNG to write
    :return: False when none of the four methods was run
    """
    from hiem_envs.viz import save_png

    by_key = {r["key"]: r for r in results if r.get("trajectory")}
    keys = [k for k in FIGURE_METHODS if k in by_key]
    if not keys:
        return False
    env = make_env(settings, "hiem")
    panels = []
    for key in keys:
        traj = by_key[key]["trajectory"]
        first = by_key[key]["episodes"][traj["episode"]]
        env.reset(options={"target": first["target"], "start_pose": tuple(traj["poses"][0])})
        poses = [tuple(p) for p in traj["poses"]]
        panel = env.unwrapped.top_down_map(trajectory=poses, subgoals=traj["subgoals"])  # type: ignore[attr-defined]
        caption = np.full((40, panel.shape[1], 3), 255, dtype=np.uint8)
        outcome = "success" if traj["success"] else "failure"
        label, shortest = by_key[key]["label"], first["min_steps"]
        text = f"{label}: {first['target']}, {traj['steps']} steps, {outcome} (shortest {shortest})"
        cv2.putText(caption, text, (10, 27), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(np.concatenate([caption, panel], axis=0))
    env.close()
    height = max(p.shape[0] for p in panels)
    width = max(p.shape[1] for p in panels)
    panels = [
        np.pad(p, ((0, height - p.shape[0]), (0, width - p.shape[1]), (0, 0)), constant_values=255) for p in panels
    ]
    while len(panels) % 2:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.concatenate(panels[i : i + 2], axis=1) for i in range(0, len(panels), 2)]
    save_png(path, np.concatenate(rows, axis=0))
    return True


# ----------------------------------------------------------------------------- main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line.

    :param argv: arguments (None: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(prog="hiem-reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--budget",
        choices=list(BUDGETS),
        default=None,
        help="quick (CI smoke test), laptop (the table, 3 seeds, in ~35 min on 2 cores; default) or paper "
        "(the authors' episode counts)",
    )
    parser.add_argument("--quick", action="store_true", help="alias of --budget quick")
    parser.add_argument("--methods", default=None, help=f"comma-separated rows (default all): {','.join(FULL.methods)}")
    parser.add_argument("--out", default="reproduce_out", help="output folder (default reproduce_out)")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2; quick: 0)")
    parser.add_argument("--seed", type=int, default=None, help="one seed (as --seeds N)")
    parser.add_argument("--episodes", type=int, default=None, help="number of fixed evaluation episodes")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="the HIEM stage's frame budget, and every other learned row's (the proxy stage gets 1/3 of it, h-DQN "
        "2/3; learning-curve points every 1/5 of it); default: the budget's",
    )
    parser.add_argument("--overwrite", action="store_true", help="redo methods whose results exist")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="runs interrupted in training continue from their last checkpoint (else they start afresh)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at once, one process each (default 1)")
    parser.add_argument(
        "--concurrent-learner",
        action="store_true",
        help="HIEM-class runs update in a second process beside the acting one (use with --jobs 1)",
    )
    parser.add_argument(
        "--backend", choices=BACKENDS, default="local", help="local worker processes (default) or Ray tasks"
    )
    parser.add_argument(
        "--address", default=None, help="with --backend ray: the cluster to join (default: start a local one)"
    )
    return parser.parse_args(argv)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0,1,2"`` -> ``(0, 1, 2)``; refuses empty lists, repeats and non-integers.

    :param text: comma-separated seeds
    """
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise SystemExit(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise SystemExit(f"--seeds must be distinct integers >= 0, got {text!r}")
    return seeds


def choose_settings(args: argparse.Namespace) -> Settings:
    """The budget's settings with the command line's seeds and episode count.

    :param args: :func:`parse_args`'s result
    """
    if args.resume and args.overwrite:
        raise SystemExit("pass --resume (continue interrupted runs) or --overwrite (redo every run), not both")
    if args.quick and args.budget not in (None, "quick"):
        raise SystemExit(f"--quick is --budget quick; it contradicts --budget {args.budget}")
    settings = BUDGETS["quick" if args.quick else args.budget or "laptop"]
    if args.seeds is not None and args.seed is not None:
        raise SystemExit("pass --seeds or --seed, not both")
    if args.seeds is not None:
        settings = replace(settings, seeds=parse_seeds(args.seeds))
    elif args.seed is not None:
        settings = replace(settings, seeds=parse_seeds(str(args.seed)))
    if args.episodes is not None:
        settings = replace(settings, n_eval_episodes=args.episodes)
    if args.concurrent_learner:
        settings = replace(settings, concurrent_learner=True)
    if args.frames is not None:
        if args.frames < 3:
            raise SystemExit(f"--frames must be at least 3 (a third goes to the proxy stage), got {args.frames}")
        if settings.budget == "paper":
            raise SystemExit("--frames sets a frame budget; --budget paper counts episodes")
        settings = replace(settings, methods=_rows(args.frames), eval_freq=max(args.frames // 5, 1))
    return settings


def saved_runs(out: Path, key: str) -> list[dict[str, Any]]:
    """Every saved (row, seed) result of ``key`` in ``out``, any seed, ordered by seed.

    :param out: the output folder
    :param key: the row
    """
    folder = out / "methods" / key
    found = [json.loads(p.read_text()) for p in folder.glob("seed*/result.json")] if folder.exists() else []
    return sorted(found, key=lambda r: r["seed"])


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the reproduction and write the table, JSON and figures (see the module docstring).

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    :return: the content of ``results.json``
    """
    args = parse_args(argv)
    settings = choose_settings(args)
    keys = list(settings.methods) if args.methods is None else [k.strip() for k in args.methods.split(",") if k]
    unknown = [k for k in keys if k not in settings.methods]
    if unknown:
        raise SystemExit(f"unknown methods {unknown}; valid: {', '.join(settings.methods)}")
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)

    if settings.num_threads > 0:
        th.set_num_threads(settings.num_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings_path, episodes_path = out / "settings.json", out / "episodes.json"
    current = _clean(asdict(settings))
    saved = current
    if settings_path.exists() and not args.overwrite:
        previous = json.loads(settings_path.read_text())
        # rows of the folder that this run does not know keep their recorded spec; seeds add up
        seeds = sorted({*previous.get("seeds", []), *current["seeds"]})
        saved = {**current, "seeds": seeds, "methods": {**previous.get("methods", {}), **current["methods"]}}
        changed = settings_conflicts(previous, current, out)
        if changed:
            raise SystemExit(
                f"{out} holds a run with other settings ({', '.join(changed)} differ): resuming would mix "
                "them; use another --out, or --overwrite to redo every method"
            )
    settings_path.write_text(json.dumps(saved, indent=1) + "\n")
    if episodes_path.exists() and not args.overwrite:
        episodes = load_episodes(episodes_path)
    else:
        env = make_env(settings, "hiem")
        episodes = make_episodes(env, settings.n_eval_episodes, settings.episodes_seed)
        env.close()
        save_episodes(episodes_path, episodes)
    print(
        f"hiem-reproduce: budget {settings.budget}, {settings.scene}, {len(episodes)} fixed episodes, "
        f"seeds {','.join(map(str, settings.seeds))}, methods {', '.join(with_stages(keys, settings))}",
        flush=True,
    )
    start = time.perf_counter()
    figure_index = figure_episode(settings, episodes)
    run_methods(
        keys, settings, out, episodes, figure_index, args.overwrite, args.jobs, args.backend, args.address, args.resume
    )
    # the table covers every (row, seed) with a saved result, so runs of different --methods / --seeds add up
    rows = [summarize_row(runs) for key in settings.methods if (runs := saved_runs(out, key))]
    table = make_table(rows)
    print("\n" + table, flush=True)
    (out / "table.md").write_text(table)
    plot_curves(rows, out / "learning_curves.png")
    plot_trajectories(rows, settings, out / "trajectories.png")
    summary = _clean(
        {
            "settings": asdict(settings),
            "wall_s": time.perf_counter() - start,
            "python": sys.version.split()[0],
            "protocols": {
                n: {"deterministic": d, "epsilon": settings.eval_epsilon if e is None else e}
                for n, (d, e) in PROTOCOLS.items()
            },
            "results": {r["key"]: r for r in rows},
        }
    )
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out}/table.md, results.json, learning_curves.png, trajectories.png", flush=True)
    return summary


def main(argv: Sequence[str] | None = None) -> None:
    """The ``hiem-reproduce`` console script: :func:`run`, returning nothing (exit status 0).

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    """
    run(argv)


if __name__ == "__main__":  # pragma: no cover
    main()
