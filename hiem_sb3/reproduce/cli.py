"""The ``hiem-reproduce`` command line: :func:`run` parses it, trains and evaluates the rows asked
for (:func:`~hiem_sb3.reproduce.backends.run_methods`) and writes the table, ``results.json`` and
the figures (see :mod:`hiem_sb3.reproduce`)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch as th

from hiem_sb3.common.evaluation import load_episodes, make_episodes, save_episodes
from hiem_sb3.reproduce.backends import BACKENDS, run_methods
from hiem_sb3.reproduce.building import make_env
from hiem_sb3.reproduce.report import make_table, plot_curves, plot_trajectories, summarize_row
from hiem_sb3.reproduce.runner import figure_episode, saved_runs, with_stages
from hiem_sb3.reproduce.settings import (
    BUDGETS,
    DEFAULT_RECIPE,
    FULL,
    PROTOCOLS,
    RECIPES,
    Settings,
    _clean,
    _rows,
    apply_recipe,
    settings_conflicts,
)

#: the command line's description
DESCRIPTION = "Reproduce the paper's Table I (and Fig. 3) on ``ObjectSearch-v0``'s apartment preset."


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line.

    :param argv: arguments (None: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(prog="hiem-reproduce", description=DESCRIPTION)
    parser.add_argument(
        "--budget",
        choices=list(BUDGETS),
        default=None,
        help="quick (CI smoke test), laptop (the table, 3 seeds, in ~35 min on 2 cores; default) or paper "
        "(the authors' episode counts)",
    )
    parser.add_argument("--quick", action="store_true", help="alias of --budget quick")
    parser.add_argument(
        "--recipe",
        choices=list(RECIPES),
        default=DEFAULT_RECIPE,
        help="how the learned rows learn: efficient (the remedies that make RL learn the apartment; default) or "
        "paper (the authors' rules)",
    )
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
        help="runs interrupted in training continue from their last checkpoint, ending exactly as if never "
        "interrupted (else they start afresh)",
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
    settings = replace(settings, recipe=args.recipe)
    if args.frames is not None:
        if args.frames < 3:
            raise SystemExit(f"--frames must be at least 3 (a third goes to the proxy stage), got {args.frames}")
        if settings.budget == "paper":
            raise SystemExit("--frames sets a frame budget; --budget paper counts episodes")
        settings = replace(settings, methods=_rows(args.frames), eval_freq=max(args.frames // 5, 1))
    return apply_recipe(settings)


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the reproduction and write the table, JSON and figures (see :mod:`hiem_sb3.reproduce`).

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
