"""The flat DQN's remedy ladder on the apartment (issue 18): each rung adds one remedy to the one before.

Every (rung, seed) trains :class:`hiem_sb3.HindsightDQN` from scratch on 64 shared envs at the same
budget of frames and gradient steps, then plays hiem-reproduce's 100 fixed apartment episodes (32 px)
under the authors' protocol (epsilon 0.1) and greedily. One JSON line per run goes to ``--out``;
``--table`` prints the Markdown table of mean +- std over seeds. Rungs already in ``--out`` are skipped,
so an interrupted ladder continues where it stopped.

The budget is fixed in frames and gradient steps rather than in wall-clock seconds, so that runs on a
shared machine stay comparable; each line records its wall time.

    python benchmarks/dqn_ladder.py --out ladder.jsonl --seeds 0,1,2 --jobs 2
    python benchmarks/dqn_ladder.py --out ladder.jsonl --table
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np

#: the rungs, in order; each is the previous one plus the keys it names (None: the paper's DQN row,
#: SB3's DQN with HIEM's trunk as hiem-reproduce trains it, reported from its own results)
RUNGS: dict[str, dict[str, Any]] = {
    "1-step double DQN, Adam, ratio 4, target copy every 10k frames": {
        "n_steps": 1,
        "hindsight_fraction": 0.0,
        "return_lower_bound": False,
        "gamma": 0.99,
    },
    "+ 5-step returns": {"n_steps": 5},
    "+ hindsight relabelling over the scene's targets": {"hindsight_fraction": 0.5},
    "+ observed-return lower bound": {"return_lower_bound": True},
    "+ gamma 0.95 (larger action gaps)": {"gamma": 0.95},
    "+ dueling heads": {"policy_kwargs": {"dueling": True}},
    "+ prioritised replay": {"prioritized": True},
}


def rung_kwargs(name: str) -> dict[str, Any]:
    """The HindsightDQN arguments of a rung: every rung's keys up to and including it.

    :param name: a key of :data:`RUNGS`
    """
    if name not in RUNGS:
        raise ValueError(f"unknown rung {name!r}; valid: {list(RUNGS)}")
    kwargs: dict[str, Any] = {}
    for key, extra in RUNGS.items():
        kwargs.update(extra)
        if key == name:
            return kwargs
    raise AssertionError("unreachable")


def env_kwargs() -> dict[str, Any]:
    """hiem-reproduce's apartment at 32 px, with the pooled keys HindsightDQN reads."""
    return {"scene": "apartment", "resolution": 32, "pooled_resolution": 10, "max_episode_steps": 500, "cache": "disk"}


def run_one(rung: str, seed: int, frames: int, extra: dict[str, Any]) -> dict[str, Any]:
    """Train one rung with one seed and evaluate it on the fixed episodes.

    :param rung: a key of :data:`RUNGS`
    :param seed: the run's seed
    :param frames: training frames
    :param extra: HindsightDQN arguments over the rung's
    """
    import gymnasium as gym

    import hiem_envs  # noqa: F401
    from hiem_sb3 import HindsightDQN, make_episodes, make_vec_env
    from hiem_sb3.reproduce.runner import evaluate_batch

    kwargs = {**rung_kwargs(rung), **extra}
    env = make_vec_env("ObjectSearch-v0", n_envs=64, seed=seed, env_kwargs=env_kwargs())
    model = HindsightDQN("CnnPolicy", env, seed=seed, **kwargs)
    start = time.perf_counter()
    model.learn(frames)
    wall = time.perf_counter() - start
    single = gym.make("ObjectSearch-v0", **{k: v for k, v in env_kwargs().items() if k != "pooled_resolution"})
    episodes = make_episodes(single, 100, 2021)
    single.close()
    ev = make_vec_env("ObjectSearch-v0", n_envs=100, seed=0, env_kwargs=env_kwargs())
    authors = evaluate_batch(model, ev, episodes, deterministic=False, exploration_rate=0.1)
    greedy = evaluate_batch(model, ev, episodes, deterministic=True, exploration_rate=None)
    env.close()
    ev.close()
    return {
        "rung": rung,
        "seed": seed,
        "frames": int(model.num_timesteps),
        "gradient_steps": int(model._n_updates),
        "train_s": round(wall, 1),
        "sr": authors["success_rate"],
        "spl": round(float(authors["spl"]), 4),
        "greedy_sr": greedy["success_rate"],
        "greedy_spl": round(float(greedy["spl"]), 4),
        "kwargs": kwargs,
    }


def _job(args: tuple[str, int, int, dict[str, Any]]) -> dict[str, Any]:
    import torch as th

    th.set_num_threads(1)
    return run_one(*args)


def read_runs(path: Path) -> list[dict[str, Any]]:
    """The runs recorded in a ladder file (none if it does not exist).

    :param path: the JSON-lines file
    """
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def table(runs: list[dict[str, Any]]) -> str:
    """Markdown table: per rung, mean +- std over its seeds.

    :param runs: the recorded runs
    """

    def pm(values: list[float], digits: int = 2) -> str:
        mean = f"{np.mean(values):.{digits}f}"
        return mean if len(values) == 1 else f"{mean} ± {np.std(values):.{digits}f}"

    lines = [
        "| rung | seeds | SR | SPL | greedy SR | greedy SPL | gradient steps | train (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for rung in RUNGS:
        rows = [r for r in runs if r["rung"] == rung]
        if not rows:
            continue
        lines.append(
            f"| {rung} | {len(rows)} | {pm([r['sr'] for r in rows])} | {pm([r['spl'] for r in rows], 3)} | "
            f"{pm([r['greedy_sr'] for r in rows])} | {pm([r['greedy_spl'] for r in rows], 3)} | "
            f"{int(np.mean([r['gradient_steps'] for r in rows])):,} | {np.mean([r['train_s'] for r in rows]):.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("dqn_ladder.jsonl"))
    parser.add_argument("--rungs", default="all", help="comma-separated rung numbers (1-based) or 'all'")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--frames", type=int, default=300_000)
    parser.add_argument("--params", default="{}", help="JSON dict of HindsightDQN arguments over every rung's")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--table", action="store_true", help="print the table of --out and stop")
    args = parser.parse_args(argv)
    if args.table:
        print(table(read_runs(args.out)))
        return
    names = list(RUNGS)
    chosen = names if args.rungs == "all" else [names[int(i) - 1] for i in args.rungs.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    done = {(r["rung"], r["seed"]) for r in read_runs(args.out)}
    todo = [(r, s, args.frames, json.loads(args.params)) for r in chosen for s in seeds if (r, s) not in done]
    print(f"{len(todo)} runs to go ({len(done)} already in {args.out})", flush=True)
    with mp.get_context("fork").Pool(args.jobs) as pool:
        for result in pool.imap_unordered(_job, todo):
            with args.out.open("a") as f:
                f.write(json.dumps(result) + "\n")
            print(json.dumps(result), flush=True)
    print(table(read_runs(args.out)))


if __name__ == "__main__":
    main()
