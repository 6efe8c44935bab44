"""``hiem-train``: train one of the project's algorithms from the command line, in the rl-zoo's style.

Example::

    hiem-train --algo hiem --env ObjectSearch-v0 --env-kwargs scene:studio --n-envs 4 \\
        --frames 2e5 --hyperparams my.yml --out runs/x --seed 0

- ``--algo``: ``hiem``, ``hiem-proxy``, ``hiem-low``, ``hiem-term``, ``h-dqn`` (:class:`~hiem_sb3.HIEM`
  and its variants), ``oc`` (:class:`~hiem_sb3.OptionCritic`), ``hindsight-dqn``
  (:class:`~hiem_sb3.HindsightDQN`, the efficient recipe's DQN), ``dqn`` and ``a2c`` (SB3's, on HIEM's
  inputs through :class:`~hiem_sb3.HIEMTrunkExtractor` and a ``frame_stack``-frame history).
- Hyperparameters come from a YAML file in the rl-zoo's format (one entry per env id;
  ``n_timesteps``, ``policy``, ``n_envs``, ``frame_stack``, ``policy_kwargs`` as a ``"dict(...)"``
  string or a mapping, ``lin_<x>`` linear schedules, every other key a constructor argument).
  The authors' settings ship in ``hiem_sb3/hyperparams/<algo>.yml`` (the variants read
  ``hiem.yml``) and are used without ``--hyperparams``; ``--params key:value`` overrides single keys.
- ``--out`` receives ``config.yml`` (everything the run depends on), ``episodes.json`` (the
  fixed evaluation episodes), ``eval/evaluations.json`` (:class:`~hiem_sb3.ObjectSearchEvalCallback`
  every ``--eval-freq`` frames), ``best_model.zip`` (best SPL), ``logs/`` (CSV, and TensorBoard when
  the ``tensorboard`` extra is installed), ``checkpoints/`` (every ``--save-freq`` frames and at
  the last frame), ``model.zip`` and ``result.json``. The final result is the evaluation at the
  last frame: the callback's own when it evaluated there, else one more on the same episodes.

**Resuming**: ``hiem-train --out runs/x --resume`` continues a killed run from its last
checkpoint: model and optimiser state, ``num_timesteps`` (so every schedule goes on where it
was), the random generators (Python, numpy, torch, the action space, each env's), the
evaluations so far, the episodes in progress (with ``--vec-env dummy``, the default for one env,
replayed from their start; with ``native`` restored as they were) with the hierarchy's options and
histories and, with ``--save-replay-buffer``, the replay buffer. With the replay buffer the resumed
run is the uninterrupted one, bit for bit (:mod:`hiem_sb3.common.checkpoints`); without it, the
buffer refills from the checkpoint on.
Checkpoints are taken at the start of a rollout, where nothing is half-collected, and at the
end. ``--resume`` on a finished run (``result.json`` written) says so and changes nothing.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import inspect
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from hiem_envs.memory import InsufficientMemoryError, check_memory
from hiem_sb3.common.buffers import per_env_capacity
from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.checkpoints import (
    CHECKPOINTS,
    LATEST,
    EpisodeRecorder,
    ResumableCheckpointCallback,
    latest_checkpoint,
    restore_checkpoint,
    rng_state,
    set_rng_state,
)
from hiem_sb3.common.evaluation import Episode, load_episodes, make_episodes, save_episodes
from hiem_sb3.common.extractors import HIEMTrunkExtractor, wrap_history
from hiem_sb3.common.metrics import METRIC_KEYS
from hiem_sb3.common.optim import FlatRMSprop

HYPERPARAMS_DIR = Path(__file__).with_name("hyperparams")
HIEM_VARIANTS = ("hiem", "hiem-proxy", "hiem-low", "hiem-term", "h-dqn")
ALGOS = (*HIEM_VARIANTS, "oc", "dqn", "hindsight-dqn", "a2c")
#: algorithms that act epsilon-greedily (evaluated with ``--eval-epsilon``); A2C samples its policy
EPSILON_GREEDY = (*HIEM_VARIANTS, "oc", "dqn", "hindsight-dqn")
VEC_ENVS = ("auto", "dummy", "native")
#: rl-zoo keys that are not constructor arguments
SPECIAL_KEYS = ("n_timesteps", "policy", "n_envs", "frame_stack")
UNSUPPORTED_KEYS = ("normalize", "env_wrapper", "vec_env_wrapper", "callback", "frame_skip")
#: constructor arguments that hiem-train sets itself
OWN_ARGUMENTS = ("policy", "env", "seed", "verbose", "tensorboard_log", "device", "_init_setup_model", "variant")
#: names a ``policy_kwargs`` string may use besides literals and ``dict(...)``
SAFE_NAMES: dict[str, Any] = {
    "dict": dict,
    "RMSprop": th.optim.RMSprop,
    "FlatRMSprop": FlatRMSprop,
    "Adam": th.optim.Adam,
    "AdamW": th.optim.AdamW,
    "SGD": th.optim.SGD,
    "ReLU": th.nn.ReLU,
    "Tanh": th.nn.Tanh,
    "ELU": th.nn.ELU,
    "HIEMTrunkExtractor": HIEMTrunkExtractor,
    "True": True,
    "False": False,
    "None": None,
}
SAFE_MODULES = {"th": th, "torch": th, "nn": th.nn}


class TrainError(ValueError):
    """A bad ``hiem-train`` argument or hyperparameter; the message names it."""


# ----------------------------------------------------------------------------- parsing
def parse_value(text: str) -> Any:
    """``"3"`` -> 3, ``"[1, 2]"`` -> [1, 2], ``"studio"`` -> "studio" (a Python literal, else the string).

    :param text: the value part of a ``key:value`` argument
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_key_values(items: Sequence[str] | None, option: str) -> dict[str, Any]:
    """``["scene:studio", "targets:['television']"]`` -> ``{"scene": "studio", "targets": ["television"]}``.

    :param items: the ``key:value`` words given to the option
    :param option: the option's name, for the message
    """
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key.strip():
            raise TrainError(f"{option}: {item!r} is not key:value (for example scene:studio)")
        out[key.strip()] = parse_value(value)
    return out


def parse_frames(text: Any, option: str = "--frames") -> int:
    """``"2e5"`` -> 200000; a whole number of frames >= 1.

    :param text: the number (``2e5``, ``200000``, ``200_000``)
    :param option: the option or key's name, for the message
    """
    try:
        value = float(str(text).replace("_", ""))
    except ValueError:
        raise TrainError(f"{option} must be a number of frames like 2e5, got {text!r}") from None
    if not math.isfinite(value) or value != int(value):
        raise TrainError(f"{option} must be a whole number of frames, got {text!r}")
    if value < 1:
        raise TrainError(f"{option} must be >= 1, got {text!r}")
    return int(value)


def safe_eval(text: str, where: str) -> Any:
    """Evaluate a ``policy_kwargs`` string such as ``"dict(net_arch=[64], optimizer_class=RMSprop)"``.

    Only literals, ``dict(...)``, lists, tuples and the names of :data:`SAFE_NAMES` (and
    ``th.``/``nn.`` attributes) are allowed: the rl-zoo's ``eval`` would run any code in a YAML file.

    :param text: the expression
    :param where: what it came from, for the message
    """
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise TrainError(f"{where}: {text!r} is not a Python expression ({exc.msg})") from None

    def ev(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.List | ast.Tuple):
            items = [ev(e) for e in node.elts]
            return items if isinstance(node, ast.List) else tuple(items)
        if isinstance(node, ast.Dict):
            return {ev(k): ev(v) for k, v in zip(node.keys, node.values, strict=True) if k is not None}
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return -ev(node.operand)
        if isinstance(node, ast.Name) and node.id in SAFE_NAMES:
            return SAFE_NAMES[node.id]
        if isinstance(node, ast.Attribute):
            base = node
            parts = []
            while isinstance(base, ast.Attribute):
                parts.append(base.attr)
                base = base.value  # type: ignore[assignment]
            if isinstance(base, ast.Name) and base.id in SAFE_MODULES and not any(p.startswith("_") for p in parts):
                obj: Any = SAFE_MODULES[base.id]
                for part in reversed(parts):
                    obj = getattr(obj, part, None)
                if obj is not None:
                    return obj
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
            return {kw.arg: ev(kw.value) for kw in node.keywords if kw.arg is not None}
        raise TrainError(
            f"{where}: {ast.unparse(node)!r} is not allowed in {text!r}; use literals, dict(...), lists and "
            f"the names {', '.join(k for k in SAFE_NAMES if k[0].isupper() and k not in ('True', 'False', 'None'))}"
        )

    return ev(tree.body)


def hyperparams_file(algo: str) -> Path:
    """The shipped hyperparameter file of an algorithm (HIEM's variants share ``hiem.yml``).

    :param algo: one of :data:`ALGOS`
    """
    return HYPERPARAMS_DIR / f"{'hiem' if algo in HIEM_VARIANTS else algo}.yml"


def load_hyperparams(path: Path, env_id: str, option: str = "--hyperparams") -> dict[str, Any]:
    """The entry of ``env_id`` in an rl-zoo style YAML file.

    :param path: the YAML file
    :param env_id: the env id whose entry is wanted
    :param option: the option that named the file, for messages
    """
    import yaml  # type: ignore[import-untyped]

    if not path.is_file():
        raise TrainError(f"{option}: no such file {str(path)!r}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
        raise TrainError(f"{option}: {str(path)!r} is not valid YAML{where}: {problem}") from None
    if not isinstance(data, dict):
        raise TrainError(f"{option}: {str(path)!r} must map env ids to hyperparameters, got {type(data).__name__}")
    if env_id not in data:
        raise TrainError(
            f"{option}: {str(path)!r} has no entry for {env_id!r} (entries: {', '.join(map(str, data)) or 'none'})"
        )
    entry = data[env_id]
    if entry is None:
        return {}
    if not isinstance(entry, dict):
        raise TrainError(f"{option}: the entry {env_id!r} of {str(path)!r} must be a mapping, got {entry!r}")
    return dict(entry)


# ----------------------------------------------------------------------------- configuration
@dataclass
class TrainConfig:
    """Everything a ``hiem-train`` run depends on (written to ``config.yml``).

    :param algo: one of :data:`ALGOS`
    :param env: the env id
    :param env_kwargs: ``gym.make`` arguments
    :param n_envs: training envs
    :param frames: training budget in env steps (all envs together)
    :param hyperparams: the YAML entry with the ``--params`` overrides (plain data)
    :param hyperparams_file: where the entry came from
    :param out: the output folder
    :param seed: seed of the algorithm and of the training envs
    :param eval_freq: env steps between evaluations (0: none during training)
    :param eval_episodes: fixed evaluation episodes
    :param eval_epsilon: epsilon of epsilon-greedy algorithms in evaluations
    :param eval_seed: seed of the fixed evaluation episodes
    :param save_freq: env steps between checkpoints (0: none)
    :param save_replay_buffer: checkpoints include the replay buffer (off-policy algorithms)
    :param keep_checkpoints: checkpoints kept (the newest)
    :param vec_env: ``"dummy"`` (one env object per env), ``"native"`` (hiem_sb3.make_vec_env's
        shared vector env) or ``"auto"`` (native for HIEM/OC with several envs when it exists)
    :param device: torch device
    :param num_threads: ``torch.set_num_threads`` (0: leave torch alone)
    """

    algo: str
    env: str = "ObjectSearch-v0"
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    n_envs: int = 1
    frames: int = 0
    hyperparams: dict[str, Any] = field(default_factory=dict)
    hyperparams_file: str = ""
    out: str = ""
    seed: int = 0
    eval_freq: int = 0
    eval_episodes: int = 20
    eval_epsilon: float = 0.05
    eval_seed: int = 0
    save_freq: int = 0
    save_replay_buffer: bool = False
    keep_checkpoints: int = 2
    vec_env: str = "auto"
    device: str = "cpu"
    num_threads: int = 1


class _Parser(argparse.ArgumentParser):
    """argparse, with one error line (the usage of this many options would bury it)."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``hiem-train``."""
    p = _Parser(prog="hiem-train", description=__doc__.split("\n\n")[0])
    # defaults are None so that --resume can tell what the command repeats from what it changes
    p.add_argument("--algo", choices=ALGOS, default=None, help="algorithm")
    p.add_argument("--env", default=None, help="env id (default ObjectSearch-v0)")
    p.add_argument("--env-kwargs", nargs="*", default=None, metavar="KEY:VALUE", help="gym.make arguments")
    p.add_argument("--n-envs", type=int, default=None, help="training envs (default: the YAML's n_envs, else 1)")
    p.add_argument("--frames", default=None, help="training env steps, e.g. 2e5 (default: the YAML's n_timesteps)")
    p.add_argument("--hyperparams", default=None, metavar="FILE", help="rl-zoo style YAML (default: the shipped one)")
    p.add_argument("-p", "--params", nargs="*", default=None, metavar="KEY:VALUE", help="hyperparameter overrides")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    p.add_argument("--eval-freq", type=int, default=None, help="env steps between evaluations (default frames/10)")
    p.add_argument("--eval-episodes", type=int, default=None, help="fixed evaluation episodes (default 20)")
    p.add_argument("--eval-epsilon", type=float, default=None, help="evaluation epsilon (default 0.05)")
    p.add_argument("--eval-seed", type=int, default=None, help="seed of the evaluation episodes (default 0)")
    p.add_argument("--save-freq", type=int, default=None, help="env steps between checkpoints (default frames/10)")
    p.add_argument("--save-replay-buffer", action="store_true", default=None, help="checkpoints keep the replay")
    p.add_argument("--keep-checkpoints", type=int, default=None, help="checkpoints kept (default 2)")
    p.add_argument("--vec-env", choices=VEC_ENVS, default=None, help="vector env (default auto)")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--num-threads", type=int, default=None, help="torch threads (default 1; 0: torch's choice)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (or lines, in a log file)")
    p.add_argument("--tensorboard", choices=("auto", "on", "off"), default="auto", help="TensorBoard logging")
    p.add_argument("-v", "--verbose", type=int, default=0, help="SB3 verbosity (0, 1, 2)")
    return p


def _check_range(name: str, value: Any, low: float, high: float | None = None, integer: bool = True) -> None:
    if integer and (isinstance(value, bool) or not isinstance(value, int | np.integer)):
        raise TrainError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise TrainError(f"{name} must be {bound}, got {value!r}")


def _check_env(env_id: str, env_kwargs: dict[str, Any]) -> None:
    """The env id is registered and the kwargs are arguments of its entry point."""
    if env_id not in gym.registry:
        similar = sorted(k for k in gym.registry if "ObjectSearch" in k) or ["ObjectSearch-v0"]
        raise TrainError(f"--env {env_id!r} is not a registered env; ObjectSearch envs: {', '.join(similar)}")
    entry = gym.registry[env_id].entry_point
    if isinstance(entry, str):
        module, _, name = entry.partition(":")
        try:
            entry = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            return
    try:
        params = inspect.signature(entry).parameters  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return
    valid = [*params, "max_episode_steps"]
    unknown = [k for k in env_kwargs if k not in valid]
    if unknown:
        raise TrainError(f"--env-kwargs: unknown arguments {unknown} of {env_id}; valid: {', '.join(valid)}")


def resolve_config(args: argparse.Namespace, saved: dict[str, Any] | None = None) -> TrainConfig:
    """Check every argument and build the run's :class:`TrainConfig` (no env or model is built).

    :param args: the parsed command line
    :param saved: the ``config.yml`` of the run being resumed (its values are the defaults)
    """
    saved = saved or {}
    algo = args.algo or saved.get("algo")
    if algo is None:
        raise TrainError("--algo is required (choose from " + ", ".join(ALGOS) + ")")
    env_id = args.env or saved.get("env") or "ObjectSearch-v0"
    env_kwargs = (
        parse_key_values(args.env_kwargs, "--env-kwargs")
        if args.env_kwargs is not None
        else dict(saved.get("env_kwargs", {}))
    )
    _check_env(env_id, env_kwargs)
    if args.hyperparams is not None:
        hp_file = Path(args.hyperparams)
        hyperparams = load_hyperparams(hp_file, env_id)
    elif saved:
        hp_file = Path(saved.get("hyperparams_file", ""))
        hyperparams = dict(saved.get("hyperparams", {}))
    else:
        hp_file = hyperparams_file(algo)
        hyperparams = load_hyperparams(hp_file, env_id, option=f"the shipped hyperparameters of {algo}")
    hyperparams.update(parse_key_values(args.params, "--params"))
    frames_source = args.frames if args.frames is not None else saved.get("frames", hyperparams.get("n_timesteps"))
    if frames_source is None:
        raise TrainError("--frames is required (or n_timesteps in the hyperparameters)")
    frames = parse_frames(frames_source, "--frames" if args.frames is not None else "n_timesteps")
    n_envs = args.n_envs if args.n_envs is not None else saved.get("n_envs", hyperparams.get("n_envs", 1))
    _check_range("--n-envs", n_envs, 1)

    def pick(name: str, default: Any) -> Any:
        value = getattr(args, name)
        return value if value is not None else saved.get(name, default)

    config = TrainConfig(
        algo=algo,
        env=env_id,
        env_kwargs=env_kwargs,
        n_envs=int(n_envs),
        frames=frames,
        hyperparams=hyperparams,
        hyperparams_file=str(hp_file),
        out=str(args.out),
        seed=pick("seed", 0),
        eval_freq=pick("eval_freq", max(frames // 10, 1)),
        eval_episodes=pick("eval_episodes", 20),
        eval_epsilon=pick("eval_epsilon", 0.05),
        eval_seed=pick("eval_seed", 0),
        save_freq=pick("save_freq", max(frames // 10, 1)),
        save_replay_buffer=bool(pick("save_replay_buffer", False)),
        keep_checkpoints=pick("keep_checkpoints", 2),
        vec_env=pick("vec_env", "auto"),
        device=pick("device", "cpu"),
        num_threads=pick("num_threads", 1),
    )
    _check_range("--seed", config.seed, 0)
    _check_range("--eval-freq", config.eval_freq, 0)
    _check_range("--eval-episodes", config.eval_episodes, 1)
    _check_range("--eval-epsilon", config.eval_epsilon, 0.0, 1.0, integer=False)
    _check_range("--eval-seed", config.eval_seed, 0)
    _check_range("--save-freq", config.save_freq, 0)
    _check_range("--keep-checkpoints", config.keep_checkpoints, 1)
    _check_range("--num-threads", config.num_threads, 0)
    try:
        th.device(config.device)
    except (RuntimeError, TypeError):
        raise TrainError(f"--device {config.device!r} is not a torch device (cpu, cuda, cuda:0, mps, auto)") from None
    algo_kwargs(config)  # checks the hyperparameters
    return config


def _schedule(value: Any, key: str) -> Any:
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            start = float(value[4:])
        except ValueError:
            raise TrainError(f"hyperparameter {key}: {value!r} is not lin_<number> (e.g. lin_1e-3)") from None
        return LinearSchedule(start, 0.0, 1.0)  # progress_remaining 1 -> start, 0 -> 0 (the rl-zoo's)
    return value


def algorithm_class(algo: str) -> type[BaseAlgorithm]:
    """The class ``--algo`` trains.

    :param algo: one of :data:`ALGOS`
    """
    from hiem_sb3 import HIEM, HindsightDQN, OptionCritic

    classes: dict[str, type[BaseAlgorithm]] = {
        "oc": OptionCritic,
        "dqn": DQN,
        "hindsight-dqn": HindsightDQN,
        "a2c": A2C,
    }
    return classes.get(algo, HIEM)


def algo_kwargs(config: TrainConfig) -> tuple[str, dict[str, Any], int]:
    """(policy, constructor arguments, frame_stack) of a config; unknown hyperparameters are refused.

    :param config: the run's config
    """
    hp = dict(config.hyperparams)
    bad = [k for k in UNSUPPORTED_KEYS if k in hp]
    if bad:
        raise TrainError(f"hyperparameters {bad} are rl-zoo features hiem-train does not support")
    policy = hp.pop("policy", "MultiInputPolicy")
    if not isinstance(policy, str):
        raise TrainError(f"hyperparameter policy must be a policy name such as MultiInputPolicy, got {policy!r}")
    hp.pop("n_timesteps", None)
    hp.pop("n_envs", None)
    frame_stack = hp.pop("frame_stack", 4)
    if config.algo not in ("dqn", "a2c") and "frame_stack" in config.hyperparams:
        raise TrainError(
            f"hyperparameter frame_stack is for dqn and a2c; {config.algo} stacks its own frames: "
            "set policy_kwargs history instead"
        )
    _check_range("hyperparameter frame_stack", frame_stack, 1)
    if "variant" in hp:
        raise TrainError(f"hyperparameter variant is set by --algo ({', '.join(HIEM_VARIANTS)}); remove it")
    kwargs: dict[str, Any] = {}
    for key, value in hp.items():
        if key == "policy_kwargs":
            value = safe_eval(value, "hyperparameter policy_kwargs") if isinstance(value, str) else value
            if not isinstance(value, dict):
                raise TrainError(f"hyperparameter policy_kwargs must be a mapping or a dict(...) string, got {value!r}")
        kwargs[key] = _schedule(value, key)
    cls = algorithm_class(config.algo)
    params = inspect.signature(cls.__init__).parameters
    valid = sorted(k for k in params if k not in ("self", *OWN_ARGUMENTS))
    unknown = [k for k in kwargs if k not in valid]
    if unknown:
        raise TrainError(
            f"unknown hyperparameters {unknown} for {config.algo} ({cls.__name__}); valid: {', '.join(valid)}"
        )
    if config.algo in ("dqn", "a2c"):
        # HIEM's inputs and trunk, SB3's heads on top (the paper's fairness rule)
        trunk: dict[str, Any] = {"features_extractor_class": HIEMTrunkExtractor, "net_arch": []}
        if config.algo == "dqn":
            trunk["optimizer_class"] = th.optim.RMSprop
        kwargs["policy_kwargs"] = {**trunk, **kwargs.get("policy_kwargs", {})}
    if config.algo in HIEM_VARIANTS:
        kwargs["variant"] = config.algo
    if config.algo not in ("dqn", "a2c"):
        kwargs.setdefault("num_threads", 0)  # hiem-train sets the threads itself
    return policy, kwargs, int(frame_stack)


# ----------------------------------------------------------------------------- envs
def _use_native(config: TrainConfig) -> bool:
    if config.algo in ("dqn", "a2c") or config.vec_env == "dummy":
        return False  # the baselines need a per-env frame stack
    native = importlib.util.find_spec("hiem_sb3.common.vec_env") is not None and config.env == "ObjectSearch-v0"
    if config.vec_env == "native" and not native:
        raise TrainError("--vec-env native needs hiem_sb3.make_vec_env and --env ObjectSearch-v0")
    return native and (config.vec_env == "native" or config.n_envs > 1)


def make_train_env(config: TrainConfig, frame_stack: int) -> VecEnv:
    """The training VecEnv; ``--n-envs`` is checked against memory after the first env is built.

    :param config: the run's config
    :param frame_stack: history of the dqn/a2c frame stack
    """
    if _use_native(config):
        from hiem_sb3.common.vec_env import make_vec_env

        try:
            return make_vec_env(config.env, n_envs=config.n_envs, seed=config.seed, env_kwargs=config.env_kwargs)
        except InsufficientMemoryError as exc:
            raise TrainError(f"--n-envs {config.n_envs}: {exc}") from exc

    def one() -> gym.Env:
        env = gym.make(config.env, **config.env_kwargs)
        if config.algo in ("dqn", "a2c"):
            env = wrap_history(env, frame_stack)
        return EpisodeRecorder(Monitor(env))

    first = one()
    table = getattr(first.unwrapped, "table", None)
    per_env = int(getattr(table, "nbytes", 0)) + 2 * sum(
        int(np.prod(s.shape or (1,))) * np.dtype(s.dtype or np.int64).itemsize
        for s in getattr(first.observation_space, "spaces", {}).values()
    ) * max(frame_stack, 1)
    try:
        check_memory(
            lambda **n: n["--n-envs"] * per_env,
            {"--n-envs": config.n_envs},
            f"{config.n_envs} separate {config.env} envs",
        )
    except ValueError:
        first.close()
        raise
    envs = [first]
    return DummyVecEnv([lambda e=e: e for e in envs] + [one for _ in range(config.n_envs - 1)])


def make_eval_env(config: TrainConfig, frame_stack: int) -> gym.Env:
    """The evaluation env: the training env's arguments (and frame stack), one env.

    :param config: the run's config
    :param frame_stack: history of the dqn/a2c frame stack
    """
    env = gym.make(config.env, **config.env_kwargs)
    return wrap_history(env, frame_stack) if config.algo in ("dqn", "a2c") else env


# ----------------------------------------------------------------------------- the run
def _read_config(out: Path) -> dict[str, Any] | None:
    import yaml  # type: ignore[import-untyped]

    path = out / "config.yml"
    if not path.is_file():
        return None
    data = yaml.safe_load(path.read_text())
    return data if isinstance(data, dict) else None


def _given(args: argparse.Namespace) -> dict[str, Any]:
    """The options this command set explicitly, as config fields."""
    names = {
        "algo": "algo",
        "env": "env",
        "n_envs": "n_envs",
        "seed": "seed",
        "eval_freq": "eval_freq",
        "eval_episodes": "eval_episodes",
        "eval_epsilon": "eval_epsilon",
        "eval_seed": "eval_seed",
        "save_freq": "save_freq",
        "save_replay_buffer": "save_replay_buffer",
        "vec_env": "vec_env",
    }
    return {field_: getattr(args, attr) for attr, field_ in names.items() if getattr(args, attr) is not None}


def _plain(value: Any) -> Any:
    """YAML/JSON-safe copy of a config value."""
    return json.loads(json.dumps(value, default=str))


def _progress_bar_available() -> bool:
    return importlib.util.find_spec("tqdm") is not None and importlib.util.find_spec("rich") is not None


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train (or resume) a run and evaluate it; see the module docstring.

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    :return: the content of ``result.json``
    """
    import yaml  # type: ignore[import-untyped]

    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)

    parser = build_parser()
    args = parser.parse_args(argv)
    out = Path(args.out)
    saved = _read_config(out)
    checkpoint = latest_checkpoint(out) if args.resume else None
    if args.resume:
        if saved is None or (checkpoint is None and not (out / "result.json").is_file()):
            raise TrainError(f"--resume: {str(out)!r} has no checkpoint to resume ({CHECKPOINTS}/{LATEST})")
        changed = [
            f"--{k.replace('_', '-')} {v!r} (the run has {saved.get(k)!r})"
            for k, v in _given(args).items()
            if saved.get(k) != v
        ]
        if args.frames is not None and parse_frames(args.frames) != saved.get("frames"):
            changed.append(f"--frames {args.frames} (the run has {saved.get('frames')})")
        if args.env_kwargs is not None and parse_key_values(args.env_kwargs, "--env-kwargs") != saved.get("env_kwargs"):
            changed.append("--env-kwargs")
        if args.hyperparams is not None or args.params is not None:
            changed.append("--hyperparams/--params (resuming keeps the run's)")
        if changed:
            raise TrainError(f"--resume: this command changes the run in {str(out)!r}: {'; '.join(changed)}")
        finished = _finished_result(out, saved)
        if finished is not None:
            print(
                f"hiem-train: the run in {out} is finished ({finished['num_timesteps']} of {saved.get('frames')} "
                "frames, result.json written): nothing to resume, nothing changed",
                flush=True,
            )
            return finished
    elif saved is not None or (out / CHECKPOINTS).exists():
        raise TrainError(f"--out {str(out)!r} already holds a run: pass --resume to continue it, or another --out")
    config = resolve_config(args, saved if args.resume else None)
    tensorboard = importlib.util.find_spec("tensorboard") is not None
    if args.tensorboard == "on" and not tensorboard:
        raise TrainError("--tensorboard on needs the tensorboard package: pip install 'hiem[tensorboard]'")
    tensorboard = tensorboard and args.tensorboard != "off"
    # SB3's rich bar on a terminal; in a log file it draws only once, at the end: lines there instead
    progress_bar = not args.no_progress and sys.stdout.isatty() and _progress_bar_available()
    log_progress = not args.no_progress and not progress_bar

    if config.num_threads > 0:
        th.set_num_threads(config.num_threads)
    policy, kwargs, frame_stack = algo_kwargs(config)
    cls = algorithm_class(config.algo)
    # build everything before --out is touched: an error leaves no half-made run folder
    try:
        venv = make_train_env(config, frame_stack)
    except (ValueError, TypeError) as exc:
        raise TrainError(f"--env {config.env} with --env-kwargs {config.env_kwargs}: {exc}") from exc
    eval_env: gym.Env | None = None
    try:
        eval_env = make_eval_env(config, frame_stack)
        if config.algo == "dqn":
            _check_dqn_buffer(venv, kwargs)
        if checkpoint is None:
            model = cls(policy, venv, seed=config.seed, device=config.device, verbose=args.verbose, **kwargs)
        else:
            model = cls.load(checkpoint / "model.zip", env=venv, device=config.device, force_reset=False)
    except Exception as exc:
        venv.close()
        if eval_env is not None:
            eval_env.close()
        if isinstance(exc, ValueError | TypeError) and not isinstance(exc, TrainError):
            raise TrainError(f"{config.algo} refused the hyperparameters ({config.hyperparams_file}): {exc}") from exc
        raise
    assert eval_env is not None
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yml").write_text(yaml.safe_dump(_plain(asdict(config)), sort_keys=False))
    episodes_path = out / "episodes.json"
    episodes: list[Episode] = (
        load_episodes(episodes_path)
        if episodes_path.exists()
        else make_episodes(eval_env, config.eval_episodes, config.eval_seed)
    )
    save_episodes(episodes_path, episodes)
    epsilon = config.eval_epsilon if config.algo in EPSILON_GREEDY else None
    eval_cb = FinalEvalCallback(
        eval_env,
        eval_freq=config.eval_freq,
        episodes=episodes,
        best_model_save_path=out,
        log_path=out / "eval",
        deterministic=False,
        exploration_rate=epsilon,
        verbose=1,
    )
    start = 0
    if checkpoint is not None:
        start = restore_checkpoint(model, venv, eval_cb, checkpoint)
    ckpt_cb = ResumableCheckpointCallback(
        out / CHECKPOINTS, config.save_freq, venv, eval_cb, config.save_replay_buffer, config.keep_checkpoints, start
    )
    formats = ["csv", *(["tensorboard"] if tensorboard else []), *(["stdout"] if args.verbose else [])]
    model.set_logger(configure(str(out / "logs" / f"from_{start}"), formats))
    remaining = config.frames - model.num_timesteps
    print(
        f"hiem-train: {config.algo} on {config.env} {config.env_kwargs or ''}, {config.n_envs} env(s), "
        f"{'resuming at ' + str(start) + ' of ' if start else ''}{config.frames} frames -> {out}",
        flush=True,
    )
    began = time.perf_counter()
    if remaining > 0:
        callbacks: list[BaseCallback] = [eval_cb, ckpt_cb]
        if log_progress:
            callbacks.append(ProgressLinesCallback(config.frames))
        model.learn(
            remaining,
            callback=CallbackList(callbacks),
            reset_num_timesteps=checkpoint is None,
            progress_bar=progress_bar,
        )
    wall = time.perf_counter() - began
    # the final result is the evaluation at the last frame, the callback's own when it ran there
    metrics = eval_cb.final_metrics(model)
    if config.save_freq > 0 and ckpt_cb.last_save != model.num_timesteps:  # (learn ran: the callback has the model)
        ckpt_cb.num_timesteps = model.num_timesteps
        ckpt_cb.save()  # the last frame's checkpoint, with the final evaluation in its history
    model.save(out / "model.zip")
    result = _plain(
        {
            "algo": config.algo,
            "num_timesteps": int(model.num_timesteps),
            "train_wall_s": wall,
            "resumed_from": start,
            "metrics": {k: metrics[k] for k in (*METRIC_KEYS, "n_episodes")},
            "evaluations": eval_cb.evaluations,
        }
    )
    (out / "result.json").write_text(json.dumps(result, indent=1) + "\n")
    m = result["metrics"]
    print(
        f"hiem-train: final result, the evaluation at {model.num_timesteps} frames on {len(episodes)} episodes: "
        f"SR {m['success_rate']:.2f}, SPL {m['spl']:.3f}; wrote {out}/model.zip, result.json",
        flush=True,
    )
    venv.close()
    eval_env.close()
    return result


class ProgressLinesCallback(BaseCallback):
    """Training progress as a line at each tenth of the frames, with the speed and the time left
    (for a log file, where SB3's rich progress bar shows only at the end).

    :param frames: the run's frame budget (``num_timesteps`` counts towards it, a resumed run's too)
    :param parts: lines per run
    """

    def __init__(self, frames: int, parts: int = 10) -> None:
        super().__init__()
        self.frames, self.parts = frames, parts

    def _on_training_start(self) -> None:
        self._began, self._start = time.perf_counter(), self.num_timesteps
        self._next = self._following(self.num_timesteps)

    def _following(self, steps: int) -> int:
        """The first line's frame after ``steps``."""
        part = max(self.frames // self.parts, 1)
        return (steps // part + 1) * part

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            rate = (self.num_timesteps - self._start) / max(time.perf_counter() - self._began, 1e-9)
            left = max(self.frames - self.num_timesteps, 0) / max(rate, 1e-9)
            print(
                f"hiem-train: {self.num_timesteps:,} / {self.frames:,} frames "
                f"({100 * self.num_timesteps / self.frames:.0f}%), {rate:,.0f} frames/s, {left / 60:.1f} min left",
                flush=True,
            )
            self._next = self._following(self.num_timesteps)
        return True


class FinalEvalCallback(ObjectSearchEvalCallback):
    """hiem-train's evaluation callback: its evaluation at the last frame is the run's final result."""

    _forced = False

    def _should_evaluate(self) -> bool:
        return self._forced or super()._should_evaluate()

    def final_metrics(self, model: BaseAlgorithm) -> dict[str, Any]:
        """The evaluation at ``model``'s last frame: the one this callback ran there, else one run now,
        logged, printed and recorded like every other (same episodes, same protocol).

        :param model: the trained model
        """
        if getattr(self, "model", None) is None:
            self.init_callback(model)  # learn() never ran (nothing was left to train)
        self.num_timesteps = model.num_timesteps
        if not self.evaluations or self.evaluations[-1]["timesteps"] != self.num_timesteps:
            self._forced = True
            try:
                self._on_step()
            finally:
                self._forced = False
        return self.last_metrics


def _finished_result(out: Path, saved: dict[str, Any]) -> dict[str, Any] | None:
    """The ``result.json`` of a run that trained all its frames, None if it has not finished."""
    path = out / "result.json"
    if not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except ValueError:
        return None
    done = isinstance(result, dict) and int(result.get("num_timesteps", 0)) >= int(saved.get("frames", 0))
    return result if done else None


def _check_dqn_buffer(venv: VecEnv, kwargs: dict[str, Any]) -> None:
    """SB3's ReplayBuffer stores observations and next observations: refuse a buffer_size that cannot fit.

    Its ``buffer_size`` counts transitions in all: each of the ``n`` envs keeps ``max(buffer_size // n, 1)``.
    """
    per_obs = sum(
        int(np.prod(s.shape or (1,))) * np.dtype(s.dtype or np.int64).itemsize
        for s in getattr(venv.observation_space, "spaces", {}).values()
    )
    size = int(kwargs.get("buffer_size", 1_000_000))
    n = venv.num_envs
    check_memory(
        lambda buffer_size: per_env_capacity(buffer_size, n) * n * (2 * per_obs + 32),
        {"buffer_size": size},
        f"DQN's replay buffer ({n} envs)",
    )


def main(argv: Sequence[str] | None = None) -> None:
    """The ``hiem-train`` console script: a bad argument prints one error line and exits with status 2.

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    """
    try:
        run(argv)
    except TrainError as exc:
        # set-up errors (arguments, hyperparameters, env arguments, memory): nothing was written
        print(f"hiem-train: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


__all__ = [
    "ALGOS",
    "HYPERPARAMS_DIR",
    "EpisodeRecorder",
    "ResumableCheckpointCallback",
    "TrainConfig",
    "TrainError",
    "hyperparams_file",
    "latest_checkpoint",
    "load_hyperparams",
    "main",
    "parse_frames",
    "parse_key_values",
    "resolve_config",
    "rng_state",
    "run",
    "safe_eval",
    "set_rng_state",
]

if __name__ == "__main__":  # pragma: no cover
    main()
