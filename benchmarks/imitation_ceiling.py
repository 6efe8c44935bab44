"""Imitation ceilings: DAgger into each learned part, with privileged teachers (issue 18).

How well can the agents' networks act on their own inputs (4 frames of 10 x 10 pooled maps) when
they are taught directly? Each part is trained by DAgger (:mod:`hiem_sb3.privileged.imitation`) with
a privileged teacher, inside the real model class, and then evaluated through
:func:`hiem_sb3.evaluate` on ``hiem-reproduce``'s fixed episodes (``make_episodes(env, 100,
2021)``), at the authors' protocol (epsilon 0.1, ``deterministic=False``) and greedy:

- ``flat``: the DQN row's network (``hiem_sb3.reproduce.build_model``'s SB3 DQN: HIEM's trunk and
  a linear head), taught by the Oracle; evaluated as the DQN itself (``DQN.predict``);
- ``high``: a HIEM model's high level Q_h^e (the h-DQN row's model), taught by the greedy oracle
  high; evaluated over the oracle low (``DecomposedPolicy(high="learned", low="oracle")``);
- ``proxy``: its proxy Q_l^i, taught to walk to the sub-goal; evaluated under the oracle high;
- ``low``: its extrinsic Q_l^e, taught the oracle low; evaluated under the oracle high.

The oracle high (no switching) over the oracle low is evaluated too, as the reference of the
hierarchical rows; with ``high`` and ``proxy`` (or ``low``) both trained, the HIEM model itself
(``HIEM.predict``, the agent's own hierarchy, no termination head) is evaluated as well.
Roll-in episodes are drawn with ``make_episodes`` from another seed, less the evaluation's.

**Privileged diagnostics**: the teachers read the true pose and map. Nothing here is used by
an RL row.

Run:  python benchmarks/imitation_ceiling.py --parts flat --states 240000 --out ceiling.json
      python benchmarks/imitation_ceiling.py --parts high,proxy,low --states 40000 --out ceiling_h.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import set_random_seed

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_state

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3.common.evaluation import Episode, evaluate, make_episodes
from hiem_sb3.privileged.imitation import HIERARCHY_LEVELS, FlatPart, HierarchyPart, check_parts, dagger
from hiem_sb3.privileged.oracles import DecomposedPolicy
from hiem_sb3.reproduce import LAPTOP, build_model, make_env

#: evaluation protocol name -> (deterministic, epsilon)
PROTOCOLS = {"authors": (False, 0.1), "greedy": (True, 0.0)}
#: the summary keys of evaluate() kept in the JSON
METRICS = ("success_rate", "spl", "avg_steps", "avg_min_steps", "avg_discounted_return", "n_episodes")


def parse_states(text: str, parts: tuple[str, ...]) -> dict[str, int]:
    """``"240000"`` (every part) or ``"flat:240000,high:40000"`` -> states per part.

    :param text: the option's value
    :param parts: the parts being run
    """
    out: dict[str, int] = {}
    try:
        if ":" not in text:
            return dict.fromkeys(parts, int(text))
        for item in text.split(","):
            name, value = item.split(":")
            out[name.strip()] = int(value)
    except ValueError:
        raise ValueError(
            f"--states must be an int or part:int pairs like flat:240000,high:40000, got {text!r}"
        ) from None
    missing = [p for p in parts if p not in out]
    if missing:
        raise ValueError(f"--states names no count for parts {missing}")
    return out


def evaluated(policy: Any, env: Any, episodes: list[Episode], seed: int) -> dict[str, Any]:
    """Every protocol of :data:`PROTOCOLS` on the fixed episodes.

    :param policy: anything with SB3's ``predict``
    :param env: the evaluation env
    :param episodes: the fixed episodes
    :param seed: seed of the global generators before each protocol (SB3's and HIEM's exploration)
    """
    out: dict[str, Any] = {}
    for name, (deterministic, epsilon) in PROTOCOLS.items():
        set_random_seed(seed)
        if hasattr(policy, "reset_stats"):
            policy.reset_stats()
        start = time.perf_counter()
        result = evaluate(policy, env, episodes=episodes, deterministic=deterministic, exploration_rate=epsilon)
        row = {k: result[k] for k in METRICS}
        if hasattr(policy, "stats"):
            row.update(policy.stats(), object_reached=object_reached(policy))
        row["seconds"] = time.perf_counter() - start
        out[name] = row
    return out


def object_reached(policy: DecomposedPolicy) -> float:
    """Share of the object options (not "random", which is never reached) that ended with their
    sub-goal reached, within ``max_option_steps``.

    :param policy: an evaluated DecomposedPolicy (options end in the order they were chosen)
    """
    ends = [
        r for choice, r in zip(policy.choices, policy.option_reached, strict=False) if choice != policy.random_subgoal
    ]
    return float(np.mean(ends)) if ends else float("nan")


def show(name: str, rows: dict[str, Any]) -> None:
    """Print a row's figures under every protocol."""
    parts = []
    for protocol, r in rows.items():
        extra = (
            f" options {r['option_length']:.1f} object options reached {r['object_reached']:.2f}"
            if "option_length" in r
            else ""
        )
        parts.append(f"{protocol}: SR {r['success_rate']:.2f} SPL {r['spl']:.3f}{extra}")
    print(f"{name:44s} " + " | ".join(parts), flush=True)


def training_episodes(env: Any, n: int, seed: int, exclude: list[Episode]) -> list[Episode]:
    """Roll-in episodes: ``make_episodes`` from ``seed``, without the evaluation's.

    :param env: the env
    :param n: episodes drawn (before the exclusion)
    :param seed: seed of the draw
    :param exclude: the evaluation's episodes
    """
    held_out = set(exclude)
    return [e for e in make_episodes(env, n, seed) if e not in held_out]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", default="flat", help=f"comma-separated, of {','.join(HIERARCHY_LEVELS)} and flat")
    parser.add_argument("--iterations", type=int, default=4, help="DAgger rounds (the first: the teacher rolls in)")
    parser.add_argument("--states", default="240000", help="labelled states per part in all: N or part:N,part:N")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="result JSON")
    parser.add_argument("--epochs", type=float, default=4.0, help="passes over the aggregate after each round")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--beta-decay", type=float, default=0.5)
    parser.add_argument("--epsilon", type=float, default=0.1, help="the learner's exploration in roll-ins")
    parser.add_argument("--n-envs", type=int, default=64, help="flat roll-ins played side by side")
    parser.add_argument("--scene", default=LAPTOP.scene)
    parser.add_argument("--resolution", type=int, default=LAPTOP.resolution)
    parser.add_argument("--episodes", type=int, default=LAPTOP.n_eval_episodes)
    parser.add_argument("--episodes-seed", type=int, default=LAPTOP.episodes_seed)
    parser.add_argument("--max-episode-steps", type=int, default=LAPTOP.max_episode_steps)
    args = parser.parse_args(argv)
    # every argument is checked before any env or model is built
    parts = check_parts([p.strip() for p in args.parts.split(",") if p.strip()])
    states = parse_states(args.states, parts)
    if args.iterations < 1:
        parser.error(f"--iterations must be >= 1, got {args.iterations}")
    bad = [p for p in parts if states[p] < args.iterations]
    if bad:
        parser.error(f"--states must be >= --iterations ({args.iterations}) for {bad}")
    th.set_num_threads(1)

    # the reproduction's settings, the paper's recipe (the DQN row: SB3 DQN on HIEM's trunk); small
    # replay buffers, which imitation never fills
    settings = replace(
        LAPTOP,
        recipe="paper",
        scene=args.scene,
        resolution=args.resolution,
        max_episode_steps=args.max_episode_steps,
        buffer_size=1_000,
        dqn_buffer_size=1_000,
    )
    started = time.perf_counter()
    env = make_env(settings, "hiem")
    episodes = make_episodes(env, args.episodes, args.episodes_seed)
    rollin = training_episodes(env, 20_000, args.seed + 1, episodes)
    print(
        f"{args.scene} at {args.resolution} px, {len(episodes)} fixed episodes (seed {args.episodes_seed}), "
        f"commit {git_state()}",
        flush=True,
    )
    result: dict[str, Any] = {"args": vars(args), "commit": git_state(), "parts": {}, "rows": {}}
    common = {
        "iterations": args.iterations,
        "beta_decay": args.beta_decay,
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "learning_rate": args.learning_rate,
        "seed": args.seed,
    }

    if "flat" in parts:
        flat_env = make_env(settings, "dqn")  # HIEM's inputs, 4 frames stacked: the DQN row's env
        model = build_model(settings.methods["dqn"], settings, flat_env, seed=args.seed)
        part: FlatPart | HierarchyPart = FlatPart(model, flat_env, rollin, n_envs=args.n_envs, epsilon=args.epsilon)
        start = time.perf_counter()
        _, rounds = dagger(part, states=states["flat"], **common)
        train_seconds = time.perf_counter() - start
        rows = evaluated(model, flat_env, episodes, args.seed)
        show("flat DQN network (DAgger, Oracle teacher)", rows)
        result["parts"]["flat"] = {"rounds": rounds, "wall_seconds": train_seconds}
        result["rows"]["flat"] = rows
        authors = rows["authors"]
        result["table_row"] = {
            "label": "DAgger (privileged teacher)",
            **{k: authors[k] for k in METRICS},
            "greedy_success_rate": rows["greedy"]["success_rate"],
            "greedy_spl": rows["greedy"]["spl"],
            "train_seconds": train_seconds,
        }

    hierarchy = [p for p in parts if p != "flat"]
    if hierarchy:
        model = build_model(settings.methods["h-dqn"], settings, env, seed=args.seed)
        reference = DecomposedPolicy(env, model=model, oracle_switch=False, seed=args.seed)
        rows = evaluated(reference, env, episodes, args.seed)
        show("oracle high / oracle low (reference)", rows)
        result["rows"]["oracle/oracle"] = rows
        for name in hierarchy:
            part = HierarchyPart(model, env, name, rollin, epsilon=args.epsilon, seed=args.seed, oracle_switch=False)
            start = time.perf_counter()
            _, rounds = dagger(part, states=states[name], **common)
            train_seconds = time.perf_counter() - start
            high, low = HIERARCHY_LEVELS[name]
            policy = DecomposedPolicy(env, high=high, low=low, model=model, oracle_switch=False, seed=args.seed)
            rows = evaluated(policy, env, episodes, args.seed)
            show(f"{high} high / {low} low (DAgger)", rows)
            result["parts"][name] = {"rounds": rounds, "wall_seconds": train_seconds}
            result["rows"][name] = rows
        # the agent's own hierarchy (HIEM.predict) on the imitated parts; no termination head
        for low_part, alpha in (("proxy", 1.0), ("low", 0.0)):
            if "high" in hierarchy and low_part in hierarchy:
                model.fixed_alpha = model.alpha = alpha
                rows = evaluated(model, env, episodes, args.seed)
                show(f"HIEM.predict: learned high / learned {low_part}", rows)
                result["rows"][f"hiem_high_{low_part}"] = rows

    result["wall_seconds"] = time.perf_counter() - started
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
