"""Trained agents that ship with the package: list them, read what they were trained on, load one.

Each agent is a pair of files in ``hiem_sb3/pretrained/``: ``NAME.zip``, an ordinary SB3 save of the
model, and ``NAME.json``, its manifest: the algorithm class, the keyword arguments of the env it was
trained on (``gym.make("ObjectSearch-v0", **env_kwargs)``), how it was trained and what it scored.

>>> import gymnasium as gym
>>> from hiem_sb3 import evaluate, list_pretrained, load_pretrained, pretrained_info
>>> name = list_pretrained()[0]
>>> env = gym.make("ObjectSearch-v0", **pretrained_info(name)["env_kwargs"])
>>> model = load_pretrained(name, env=env)
>>> evaluate(model, env, n_episodes=10, deterministic=False, exploration_rate=0.05)  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm

from hiem_envs.pooling import POOLED_KEYS

PRETRAINED_DIR = Path(__file__).with_name("pretrained")


def plain_observation_space(space: spaces.Space) -> spaces.Space:
    """``space`` without the vector env's per-pose pooled keys, which only speed pooling up (the inputs
    are the same, bit for bit): the space of a plain ``gym.make("ObjectSearch-v0")`` env, on which a
    model trained with them also acts.

    :param space: a model's observation space
    """
    if not isinstance(space, spaces.Dict):
        return space
    return spaces.Dict({k: v for k, v in space.spaces.items() if k not in POOLED_KEYS})


def _algorithms() -> dict[str, type[BaseAlgorithm]]:
    # imported here: hiem_sb3/__init__ imports this module before it is fully set up
    from hiem_sb3.dqn import HindsightDQN
    from hiem_sb3.hiem import HIEM
    from hiem_sb3.option_critic import OptionCritic

    return {"HIEM": HIEM, "HindsightDQN": HindsightDQN, "OptionCritic": OptionCritic}


def list_pretrained() -> list[str]:
    """Names of the agents that ship with the package, sorted."""
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.json") if p.with_suffix(".zip").exists())


def pretrained_info(name: str) -> dict[str, Any]:
    """The manifest of a shipped agent: ``algo``, ``env_kwargs``, ``training``, ``results``, ...

    :param name: one of :func:`list_pretrained`
    """
    names = list_pretrained()
    if name not in names:
        raise ValueError(f"no pretrained agent {name!r}; valid names: {', '.join(names) or '(none shipped)'}")
    info: dict[str, Any] = json.loads((PRETRAINED_DIR / f"{name}.json").read_text())
    return info


def load_pretrained(name: str, env: Any = None, device: str = "auto", **kwargs: Any) -> BaseAlgorithm:
    """Load a shipped agent, ready for ``predict`` and :func:`hiem_sb3.evaluate`.

    :param name: one of :func:`list_pretrained`
    :param env: the env to attach (optional; build it from ``pretrained_info(name)["env_kwargs"]``)
    :param device: torch device
    :param kwargs: passed on to the algorithm's ``load``
    """
    info = pretrained_info(name)
    algos = _algorithms()
    if info.get("algo") not in algos:
        raise ValueError(f"{name}.json names algorithm {info.get('algo')!r}; valid: {', '.join(algos)}")
    return algos[info["algo"]].load(PRETRAINED_DIR / f"{name}.zip", env=env, device=device, **kwargs)


def save_pretrained(
    model: BaseAlgorithm,
    name: str,
    env_kwargs: dict[str, Any],
    out_dir: str | Path = PRETRAINED_DIR,
    **manifest: Any,
) -> Path:
    """Write ``NAME.zip`` (without the replay buffer or optimiser statistics) and ``NAME.json``.

    :param model: a trained HIEM, HindsightDQN or OptionCritic
    :param name: the agent's name, e.g. ``"hiem-apartment"``
    :param env_kwargs: keyword arguments of ``gym.make("ObjectSearch-v0", ...)`` it was trained on
    :param out_dir: where to write (default: the package's ``pretrained`` folder)
    :param manifest: more manifest entries (``training``, ``results``, ``description``, ...)
    """
    algo = type(model).__name__
    if algo not in _algorithms():
        raise ValueError(f"cannot ship a {algo}; valid algorithms: {', '.join(_algorithms())}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # a shipped agent is for acting and fine-tuning: its optimisers' running statistics would
    # double the file, so they are saved empty (and restored on `model` afterwards)
    optimizers = [v for v in vars(model.policy).values() if isinstance(v, th.optim.Optimizer)]
    states = [copy.deepcopy(opt.state_dict()) for opt in optimizers]
    # the per-pose pooled keys of the vector env only speed pooling up (the inputs are the same, bit
    # for bit), so the agent is saved with the plain env's space and loads on gym.make(...) too
    space = model.observation_space
    plain = plain_observation_space(space)
    try:
        for opt in optimizers:
            opt.state.clear()
        model.observation_space = plain
        model.save(out / f"{name}.zip")
    finally:
        model.observation_space = space
        for opt, state in zip(optimizers, states, strict=True):
            opt.load_state_dict(state)
    info = {"name": name, "algo": algo, "env_kwargs": env_kwargs, **manifest}
    (out / f"{name}.json").write_text(json.dumps(info, indent=1, sort_keys=True, default=str) + "\n")
    return out / f"{name}.zip"
