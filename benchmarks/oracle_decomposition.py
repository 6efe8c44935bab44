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
share of "random" choices, share of object options ended as no longer valid ("lost"); each the
mean over ``--seeds`` seeds of the oracles' random parts. With ``--model hdqn.zip`` (a trained
HIEM of any variant, in its own sub-goal space): oracle high over its learned proxy, its learned
high over the oracle low, and the model itself.

The authors' protocol: ``deterministic=False``, epsilon ``--epsilon`` (0.1) at every learned
level; the oracles are exact, their "random" sub-goal stays random (seeded).

Run:  python benchmarks/oracle_decomposition.py [--rows default,authors] [--seeds 3] [--model path.zip]
      [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_state

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3.common.evaluation import evaluate, make_episodes
from hiem_sb3.common.subgoals import (
    DOOR_FRAME_THRESHOLD,
    HISTORY_LENGTH,
    default_intrinsic_thresholds,
    default_subgoal_label_ids,
)
from hiem_sb3.privileged.oracles import DecomposedPolicy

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
    """Evaluate one policy: summary metrics and the policy's option statistics."""
    result = evaluate(policy, env, episodes=episodes, deterministic=False, exploration_rate=epsilon)
    stats = policy.stats() if hasattr(policy, "stats") else {}
    return {"success_rate": result["success_rate"], "spl": result["spl"], "avg_steps": result["avg_steps"], **stats}


def mean_row(name: str, runs: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """The mean of a row's runs over seeds, its SR and SPL ranges, printed on one line."""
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
    parser.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of: {', '.join(ROWS)}")
    parser.add_argument("--seeds", type=int, default=1, help="seeds of the oracles' random parts, averaged")
    parser.add_argument("--model", default=None, help="a saved HIEM (any variant) for the learned rows")
    parser.add_argument("--seed", type=int, default=0, help="the first seed")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    names = [r.strip() for r in args.rows.split(",") if r.strip()]
    unknown = [r for r in names if r not in ROWS]
    if unknown:
        parser.error(f"unknown rows {unknown}; valid rows: {', '.join(ROWS)}")
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    th.set_num_threads(1)

    env = gym.make(
        "ObjectSearch-v0",
        scene=args.scene,
        resolution=args.resolution,
        max_episode_steps=args.max_episode_steps,
        cache="disk",
    )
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
    if args.model:
        from hiem_sb3 import HIEM

        model = HIEM.load(args.model, env=env)
        for high, low in (("oracle", "proxy"), ("learned", "oracle"), ("oracle", "oracle")):
            start = time.perf_counter()
            policy = DecomposedPolicy(env, high=high, low=low, model=model, oracle_switch=False, seed=args.seed)
            run = evaluated(policy, env, episodes, args.epsilon)
            rows.append(mean_row(f"{high} high / {low} low, model's space", [run], time.perf_counter() - start))
        start = time.perf_counter()
        run = evaluated(model, env, episodes, args.epsilon)
        rows.append(mean_row("the model itself (learned high / learned low)", [run], time.perf_counter() - start))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "commit": git_state(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
