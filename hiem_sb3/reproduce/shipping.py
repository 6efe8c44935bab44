"""Ship a finished ``hiem-reproduce`` run as a pretrained agent, checked on episodes it was never judged on.

    python examples/ship_pretrained.py --out runs/paper_budget --method hiem --seed 0 --name hiem-apartment

:func:`ship_run` reads the run's ``result.json`` (its scores on the folder's fixed episodes under every
protocol), loads its ``model.zip`` on a plain ``gym.make("ObjectSearch-v0", scene=..., resolution=...)``
env, as a user of :func:`hiem_sb3.load_pretrained` will, plays it on fresh episodes (drawn by
:func:`~hiem_sb3.make_episodes` from another seed, the fixed ones left out) at the authors' protocol,
and writes ``NAME.zip`` and ``NAME.json`` with :func:`hiem_sb3.pretrained.save_pretrained`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from hiem_sb3.common.evaluation import Episode, evaluate, load_episodes, make_episodes
from hiem_sb3.common.metrics import METRIC_KEYS
from hiem_sb3.pretrained import PRETRAINED_DIR, _algorithms, save_pretrained
from hiem_sb3.reproduce.runner import evaluation_alpha, method_folder
from hiem_sb3.reproduce.settings import RECIPES

#: the seed of the unseen episodes' draw (the shipped agents' table in docs/training.md draws from it too; the
#: fixed episodes come from ``episodes_seed``, 2021)
UNSEEN_SEED = 77


def algorithm_name(kind: str, recipe: str) -> str:
    """The shippable class (:func:`hiem_sb3.pretrained.save_pretrained`) that trains a row of ``kind``.

    :param kind: the row's kind in the folder's ``settings.json`` ("hiem", "oc", "dqn", ...)
    :param recipe: the folder's recipe ("paper" or "efficient")
    """
    if kind == "hiem":
        return "HIEM"
    if kind == "oc":
        return "OptionCritic"
    if kind == "dqn" and RECIPES[recipe].dqn == "hindsight":
        return "HindsightDQN"
    raise ValueError(
        f"a {kind!r} row under the {recipe!r} recipe cannot ship; shippable: the HIEM-class rows, OC, "
        "and DQN under the efficient recipe (HindsightDQN)"
    )


def unseen_episodes(env: gym.Env, n: int, seed: int, fixed: list[Episode]) -> list[Episode]:
    """``n`` episodes of :func:`~hiem_sb3.make_episodes` from ``seed`` that are not among ``fixed``.

    :param env: the env
    :param n: how many, > 0
    :param seed: seed of the draw
    :param fixed: the episodes the run was judged on
    """
    held_out, drawn = set(fixed), 2 * n
    while True:
        episodes = [e for e in make_episodes(env, drawn, seed) if e not in held_out]
        if len(episodes) >= n:
            return episodes[:n]
        drawn *= 2  # a small scene repeats episodes: draw more (the list's head stays the same)


def finished_runs(out: Path) -> list[str]:
    """``key:seed`` of every run in the folder that has its ``result.json``.

    :param out: a ``hiem-reproduce --out`` folder
    """
    found = out.glob("methods/*/*/result.json")
    return sorted(f"{p.parent.parent.name}:{p.parent.name.removeprefix('seed')}" for p in found)


def _training_line(result: dict[str, Any], settings: dict[str, Any], recipe: str) -> str:
    init = result.get("init") or {}
    line = (
        f"hiem-reproduce --budget {settings['budget']} --recipe {recipe}, seed {result['seed']}: "
        f"{result['timesteps']:,} frames ({result['train_episodes']:,} episodes)"
    )
    if init.get("from"):
        frozen = f"; frozen: {', '.join(init['frozen'])}" if init.get("frozen") else ""
        line += f", started from the {init['from']} stage (parts {', '.join(init.get('parts', []))}{frozen})"
    return line + f"; {settings['n_envs']} envs, replay ratio {settings['replay_ratio']}"


def _check_greedy(replayed: dict[str, Any], recorded: dict[str, Any], folder: Path) -> None:
    """The loaded agent's greedy play on the fixed episodes must be the run's (one episode apart at most:
    a tie that another BLAS breaks)."""
    n = max(int(recorded.get("n_episodes", replayed["n_episodes"])), 1)
    for key in ("success_rate", "spl"):
        if abs(replayed[key] - recorded[key]) > 1.0 / n + 1e-9:
            raise ValueError(
                f"{folder / 'model.zip'} loaded on a plain env plays the fixed episodes greedily at {key} "
                f"{replayed[key]:.3f}, the run recorded {recorded[key]:.3f}: not the run's agent"
            )


def ship_run(
    out: str | Path,
    key: str,
    seed: int,
    name: str,
    n_unseen: int = 100,
    unseen_seed: int = UNSEEN_SEED,
    out_dir: str | Path = PRETRAINED_DIR,
) -> dict[str, Any]:
    """Write a finished run's model as the pretrained agent ``name``, with its manifest.

    The manifest's ``results`` hold the run's own figures on the folder's fixed episodes (every
    protocol of ``result.json``) and ``unseen``: the loaded agent's on ``n_unseen`` other episodes at
    the authors' protocol (stochastic, the folder's epsilon, alpha 0 where scheduled). The loaded
    agent also replays the fixed episodes greedily: unless that gives the run's greedy figures (one
    episode apart at most), nothing is written; ``greedy.max_success_steps`` records its longest success.

    :param out: the ``hiem-reproduce --out`` folder
    :param key: the row (``hiem``, ``h-dqn``, ...)
    :param seed: the run's seed
    :param name: the agent's name, e.g. ``"hiem-apartment"``
    :param n_unseen: unseen episodes to check it on, > 0
    :param unseen_seed: seed of their draw
    :param out_dir: where to write (default: the package's ``pretrained`` folder)
    :return: the manifest written
    """
    out = Path(out)
    if not (out / "settings.json").is_file():
        raise ValueError(f"{out} is not a hiem-reproduce folder (no settings.json)")
    if n_unseen <= 0:
        raise ValueError(f"n_unseen must be > 0, got {n_unseen}")
    folder = method_folder(out, key, seed)
    if not (folder / "result.json").is_file():
        raise ValueError(
            f"{key}, seed {seed} has not finished in {out} (no result.json); "
            f"finished: {', '.join(finished_runs(out)) or '(none)'}"
        )
    settings = json.loads((out / "settings.json").read_text())
    result = json.loads((folder / "result.json").read_text())
    recipe = settings.get("recipe", "paper")  # folders from before recipes were the paper's
    algo = algorithm_name(result["kind"], recipe)
    if not (folder / "model.zip").is_file():
        raise ValueError(f"{folder} has a result but no model.zip to ship")
    env_kwargs = {"scene": settings["scene"], "resolution": int(settings["resolution"])}
    env = gym.make("ObjectSearch-v0", **env_kwargs, max_episode_steps=int(settings["max_episode_steps"]))
    try:
        model = _algorithms()[algo].load(folder / "model.zip", device="cpu")
        fixed = load_episodes(out / "episodes.json")
        episodes = unseen_episodes(env, n_unseen, unseen_seed, fixed)
        np.random.seed(unseen_seed)
        model.set_random_seed(unseen_seed)
        with evaluation_alpha(model):
            unseen = evaluate(
                model, env, episodes=episodes, deterministic=False, exploration_rate=float(settings["eval_epsilon"])
            )
            greedy = evaluate(model, env, episodes=fixed, deterministic=True, exploration_rate=0.0)  # PROTOCOLS'
    finally:
        env.close()
    _check_greedy(greedy, result["protocols"]["greedy"], folder)
    scene, draw = settings["scene"], settings["episodes_seed"]
    fixed_line = f"{len(fixed)} fixed {scene} episodes (seed {draw}, as hiem-reproduce)"
    results: dict[str, Any] = {
        "episodes": fixed_line,
        **{p: {k: m[k] for k in METRIC_KEYS if k in m} for p, m in result["protocols"].items()},
        "unseen": {
            **{k: unseen[k] for k in METRIC_KEYS},
            "n_episodes": unseen["n_episodes"],
            "episodes": f"make_episodes(env, ..., seed {unseen_seed}) without the fixed ones, the authors' protocol",
        },
    }
    # the longest greedy success: a check of the figures may cut the episodes after it
    steps = [e["steps"] for e in greedy["episodes"] if e["success"]]
    results["greedy"]["max_success_steps"] = max(steps, default=0)
    manifest = {
        "description": (
            f"{key} of hiem-reproduce --budget {settings['budget']} (seed {seed}); evaluate with "
            f"deterministic=False, exploration_rate={settings['eval_epsilon']}"
        ),
        "training": _training_line(result, settings, recipe),
        "results": results,
    }
    save_pretrained(model, name, env_kwargs, out_dir=out_dir, **manifest)
    shipped: dict[str, Any] = json.loads((Path(out_dir) / f"{name}.json").read_text())
    return shipped
