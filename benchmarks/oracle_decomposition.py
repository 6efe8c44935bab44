"""Where does the hierarchy fail? Decomposed oracles on the apartment's fixed episodes (issues 11, 18).

**Privileged diagnostics**: the oracle parts read the true pose and map
(:mod:`hiem_sb3.privileged.oracles`); nothing here is used in training.

Each row is a sub-goal space and its option rules, measured by the ceiling of a hierarchy over
it: oracle high over oracle low, with the greedy oracle high (one option of look-ahead) and the
planning one (chains of options), each without and with switching (the oracle as termination
head), on the fixed episodes of ``hiem-reproduce`` (``make_episodes(env, 100, seed=2021)``):

- ``space``: the catalogue's objects (the authors') or objects and door frames, a door frame
  reached at a share of ``--door-threshold`` (in or right at its doorway);
- ``view``: the oracle low keeps its sub-goal in view where a shortest path allows (else any
  shortest path);
- ``random end``: the "random" option also ends when a sub-goal comes into view ("new_sight")
  or runs its 25 steps ("steps", the authors');
- ``patience``: frames out of view that end an object option (4: the authors' validity; more is
  a what-if, since a learned low level sees 4 frames).

Columns: SR, SPL, AS, mean option length, intrinsic success (share of options ending reached),
share of "random" choices, share of object options ended as no longer valid ("lost"), share of
object options reached (the imitation ceilings' column); each the mean over ``--seeds`` seeds of
the oracles' random parts. With ``--model hdqn.zip`` (a trained HIEM of any variant, in its own
sub-goal space and option rules): oracle high over oracle low, over its learned proxy and over its
learned Q_l^e (where it trained them), its learned high over the oracle low, and the model itself
(alpha 0 where its alpha is scheduled, as ``hiem-reproduce`` evaluates; with how its options
ended: length-1 share, head and cap ends, Q_l^e's object options reached, the head's mean beta
where the running sub-goal is best and where it is not); a model with a termination head also
with the head silenced (its options ending only reached, lost or capped): does the head help?

With ``--run-folder OUT`` (a ``hiem-reproduce --out`` folder, finished or still running) the same
for the trained parts of each stage in ``--methods`` (default ``proxy,h-dqn,hiem``), seed
``--run-seed``: its ``model.zip``, or the latest checkpoint's while the stage trains, in the run's
scene, image size and episode limit, on the first ``--episodes`` of its fixed episodes at its
evaluation epsilon; the oracle-only rows are left out unless ``--rows`` asks for them.

The authors' protocol: ``deterministic=False``, epsilon ``--epsilon`` (0.1) at every learned
level; the oracles are exact, their "random" sub-goal stays random (seeded).

Run:  python benchmarks/oracle_decomposition.py [--rows default,authors] [--seeds 3] [--model path.zip]
      [--json out.json]
      python benchmarks/oracle_decomposition.py --run-folder runs/paper [--methods proxy,h-dqn,hiem]
      [--run-seed 0] [--episodes 100] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_state

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3.common.checkpoints import latest_checkpoint
from hiem_sb3.common.evaluation import evaluate, load_episodes, make_episodes
from hiem_sb3.common.subgoals import (
    DOOR_FRAME_THRESHOLD,
    HISTORY_LENGTH,
    default_intrinsic_thresholds,
    default_subgoal_label_ids,
)
from hiem_sb3.privileged.oracles import DecomposedPolicy
from hiem_sb3.reproduce.runner import evaluation_alpha

#: row name -> (door frames, oracle low keeps view, random option end, option patience)
ROWS: dict[str, tuple[bool, bool, str, int]] = {
    "authors": (False, False, "steps", HISTORY_LENGTH),
    "door": (True, False, "steps", HISTORY_LENGTH),
    "view": (False, True, "steps", HISTORY_LENGTH),
    "new_sight": (False, False, "new_sight", HISTORY_LENGTH),
    "door+view": (True, True, "steps", HISTORY_LENGTH),
    "door+new_sight": (True, False, "new_sight", HISTORY_LENGTH),
    "default": (True, True, "new_sight", HISTORY_LENGTH),
    "default+patience8": (True, True, "new_sight", 8),
    "default+patience25": (True, True, "new_sight", 25),
}
#: oracle high variants per row: (planning, switching)
HIGHS = ((False, False), (False, True), (True, False), (True, True))


def evaluated(policy: Any, env: gym.Env, episodes: list[Any], epsilon: float) -> dict[str, Any]:
    """Evaluate one policy: summary metrics and the policy's option statistics.

    A :class:`DecomposedPolicy` gives its own (:meth:`DecomposedPolicy.stats`, and the share of its object
    options reached); a HIEM model those its ``predict`` counted (:func:`~hiem_sb3.hiem.acting.option_summary`),
    with alpha 0 where its alpha is scheduled.
    """
    counts = getattr(policy, "_eval_options", None)
    before = None if counts is None else counts.snapshot()
    with evaluation_alpha(policy):
        result = evaluate(policy, env, episodes=episodes, deterministic=False, exploration_rate=epsilon)
    stats = policy.stats() if hasattr(policy, "stats") else {}
    if isinstance(policy, DecomposedPolicy):
        objects = [r for k, r in zip(policy.choices, policy.option_reached, strict=False) if k != policy.random_subgoal]
        stats["object_reached"] = float(np.mean(objects)) if objects else float("nan")
    if counts is not None and before is not None:
        stats.update(model_option_stats(counts.summary(since=before)))
    return {"success_rate": result["success_rate"], "spl": result["spl"], "avg_steps": result["avg_steps"], **stats}


def model_option_stats(summary: dict[str, Any]) -> dict[str, float]:
    """A HIEM model's option summary in the columns of the decomposed rows, with its own beside them."""
    nan = float("nan")

    def number(value: Any) -> float:
        return nan if value is None else float(value)

    ends = summary.get("ends") or {}
    kinds = summary.get("kinds") or {}
    decisions = summary.get("head_decisions") or {}
    return {
        "option_length": number(summary.get("length_mean")),
        "intrinsic_success": number(summary.get("success_rate")),
        "random_share": number(kinds.get("random")),
        "object_reached": number(summary.get("object_success_rate")),
        "length1_share": number(summary.get("length1_share")),
        "head_share": number(ends.get("head")),
        "cap_share": number(ends.get("cap")),
        "extrinsic_reached": number(summary.get("extrinsic_success_rate")),
        "beta_keep": number(decisions.get("beta_keep")),
        "beta_switch": number(decisions.get("beta_switch")),
    }


def model_rows(model: Any, env: gym.Env, episodes: list[Any], epsilon: float, seed: int, name: str) -> list[dict]:
    """The decomposition of a trained HIEM: oracle high over oracle low and over each low level it
    trained, its learned high over the oracle low, and the model itself, in its sub-goal space and
    option rules.

    :param model: the trained HIEM (any variant)
    :param env: its evaluation env
    :param episodes: the fixed episodes
    :param epsilon: the learned levels' epsilon
    :param seed: seed of the oracles' random parts
    :param name: the rows' prefix
    """
    rules = {
        "option_end": model.option_end,
        "max_option_steps": int(model.max_option_steps),
        "exclude_reached": bool(model.exclude_reached),
    }
    trained_proxy = model.trains_proxy or "proxy" in getattr(model, "frozen_parts", ())
    pairs = [("oracle", "oracle")]
    pairs += [("oracle", "proxy")] if trained_proxy else []
    pairs += [("oracle", "extrinsic")] if model.trains_low else []
    pairs += [("learned", "oracle")]
    rows = []
    for high, low in pairs:
        start = time.perf_counter()
        policy = DecomposedPolicy(env, high=high, low=low, model=model, oracle_switch=False, seed=seed, **rules)
        run = evaluated(policy, env, episodes, epsilon)
        rows.append(mean_row(f"{name}: {high} high / {low} low", [run], time.perf_counter() - start))
    start = time.perf_counter()
    run = evaluated(model, env, episodes, epsilon)
    rows.append(mean_row(f"{name}: the model itself", [run], time.perf_counter() - start))
    if model.use_termination:
        # does the trained head help? the same model with its options ending only on their own
        start = time.perf_counter()
        with head_silenced(model):
            run = evaluated(model, env, episodes, epsilon)
        rows.append(mean_row(f"{name}: the model, head silenced", [run], time.perf_counter() - start))
    return rows


@contextlib.contextmanager
def head_silenced(model: Any) -> Iterator[None]:
    """``model`` acting without its termination head (options end reached, lost or capped), then restored.

    :param model: a HIEM with a termination head
    """
    used, model.use_termination = model.use_termination, False
    try:
        yield
    finally:
        model.use_termination = used


def stage_model(folder: Path, key: str, seed: int) -> Path | None:
    """A ``hiem-reproduce`` stage's saved model: its ``model.zip``, else its latest checkpoint's.

    :param folder: the run folder (``--out`` of ``hiem-reproduce``)
    :param key: the stage's or row's key (``proxy``, ``h-dqn``, ``hiem``, ...)
    :param seed: the run's seed
    """
    run = folder / "methods" / key / f"seed{seed}"
    if (run / "model.zip").is_file():
        return run / "model.zip"
    checkpoint = latest_checkpoint(run)
    return None if checkpoint is None else checkpoint / "model.zip"


def mean_row(name: str, runs: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """The mean of a row's runs over seeds, its SR and SPL ranges, printed on one line.

    :param name: the row's name
    :param runs: the row's results, one per seed
    :param seconds: the wall time the row took
    """
    keys = [k for k in runs[0] if k != "n_choices"]
    out: dict[str, Any] = {"row": name, **{k: float(np.mean([r[k] for r in runs])) for k in keys}}
    for key in ("spl", "success_rate"):
        out[f"{key}_range"] = [float(min(r[key] for r in runs)), float(max(r[key] for r in runs))]
    out["seconds"], out["runs"] = seconds, runs
    extra = "".join(f"  {k} {out[k]:.3f}" for k in keys if k not in ("success_rate", "spl", "avg_steps"))
    print(
        f"{name:44s} SR {out['success_rate']:.3f}  SPL {out['spl']:.3f} [{out['spl_range'][0]:.3f}-"
        f"{out['spl_range'][1]:.3f}]  AS {out['avg_steps']:.1f}{extra}  ({seconds:.0f} s)",
        flush=True,
    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--resolution", type=int, default=32, help="image side (32: hiem-reproduce's)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--episodes-seed", type=int, default=2021)
    parser.add_argument("--max-episode-steps", type=int, default=500)
    parser.add_argument("--door-threshold", type=float, default=DOOR_FRAME_THRESHOLD)
    parser.add_argument("--epsilon", type=float, default=0.1)
    parser.add_argument(
        "--rows", default=None, help=f"comma-separated, of: {', '.join(ROWS)} (default: all; none with --run-folder)"
    )
    parser.add_argument("--seeds", type=int, default=1, help="seeds of the oracles' random parts, averaged")
    parser.add_argument("--model", default=None, help="a saved HIEM (any variant) for the learned rows")
    parser.add_argument("--run-folder", default=None, help="a hiem-reproduce --out folder: its stages' trained parts")
    parser.add_argument("--methods", default="proxy,h-dqn,hiem", help="with --run-folder: the stages, comma-separated")
    parser.add_argument("--run-seed", type=int, default=0, help="with --run-folder: the run's seed")
    parser.add_argument("--seed", type=int, default=0, help="the first seed")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.rows is None:
        args.rows = "" if args.run_folder else ",".join(ROWS)
    names = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in names if r not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; valid rows: {', '.join(ROWS)}")
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    th.set_num_threads(1)
    run_folder = None if args.run_folder is None else Path(args.run_folder)
    if run_folder is not None:  # the run's scene, images, episode limit, fixed episodes and epsilon
        if not (run_folder / "settings.json").is_file():
            parser.error(f"{run_folder} is not a hiem-reproduce folder (no settings.json)")
        settings = json.loads((run_folder / "settings.json").read_text())
        args.scene, args.resolution = settings["scene"], int(settings["resolution"])
        args.max_episode_steps, args.epsilon = int(settings["max_episode_steps"]), float(settings["eval_epsilon"])

    env = gym.make(
        "ObjectSearch-v0",
        scene=args.scene,
        resolution=args.resolution,
        max_episode_steps=args.max_episode_steps,
        cache="disk",
    )
    if run_folder is not None:
        episodes = load_episodes(run_folder / "episodes.json")[: args.episodes]
    else:
        episodes = make_episodes(env, args.episodes, args.episodes_seed)
    best = np.asarray(env.unwrapped.label_best_shares)  # type: ignore[attr-defined]
    thresholds = default_intrinsic_thresholds(best, door_threshold=args.door_threshold)
    n_labels = len(best)
    print(
        f"{args.scene} at {args.resolution} px, {len(episodes)} fixed episodes (seed {args.episodes_seed}), "
        f"epsilon {args.epsilon}, {args.seeds} seed(s), commit {git_state()}"
    )
    seeds = range(args.seed, args.seed + args.seeds)
    rows = []
    for name in names:
        door, view, random_end, patience = ROWS[name]
        for plan, switch in HIGHS:
            start = time.perf_counter()
            runs = [
                evaluated(
                    DecomposedPolicy(
                        env,
                        subgoal_label_ids=default_subgoal_label_ids(n_labels, door_frames=door),
                        intrinsic_threshold=thresholds,
                        low_keeps_view=view,
                        random_option_end=random_end,
                        option_patience=patience,
                        oracle_plan=plan,
                        oracle_switch=switch,
                        seed=seed,
                    ),
                    env,
                    episodes,
                    args.epsilon,
                )
                for seed in seeds
            ]
            label = f"{name}, {'plan' if plan else 'greedy'}{', switch' if switch else ''}"
            rows.append(mean_row(label, runs, time.perf_counter() - start))
    from hiem_sb3 import HIEM

    if args.model:
        rows += model_rows(HIEM.load(args.model, device="cpu"), env, episodes, args.epsilon, args.seed, "model")
    if run_folder is not None:
        for key in [k.strip() for k in args.methods.split(",") if k.strip()]:
            path = stage_model(run_folder, key, args.run_seed)
            if path is None:
                print(f"{key}, seed {args.run_seed}: no model.zip nor checkpoint yet, skipped", flush=True)
                continue
            print(f"{key}, seed {args.run_seed}: {path}", flush=True)
            model = HIEM.load(path, device="cpu")
            rows += model_rows(model, env, episodes, args.epsilon, args.seed, f"{key} ({model.num_timesteps} frames)")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "commit": git_state(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
