"""Where does the hierarchy fail? Decomposed oracles on the apartment's fixed episodes (issue 11).

**Privileged diagnostics**: the oracle parts read the true pose and map
(:mod:`hiem_sb3.common.oracles`); nothing here is used in training.

Rows (SR, SPL, AS, mean option length, intrinsic success = share of options ending reached,
share of "random" choices), each over the same fixed episodes as ``hiem-reproduce``
(``make_episodes(env, 100, seed=2021)``):

- the ceiling of each sub-goal space: oracle high over oracle low, with the greedy oracle
  (one option of look-ahead: the brief's) and the planning one (chains of options, value
  iteration over the option graph), with and without switching (the oracle as termination head);
- sub-goal spaces: the catalogue's objects (today's default) and objects plus door frames, whose
  "reached" threshold ``--door-threshold`` (share of the image) is met only in or right at a
  doorway (a share of 0.05 is met in front of it);
- with ``--model hdqn.zip`` (a trained HIEM of any variant, in the default sub-goal space):
  oracle high over its learned proxy, its learned high over the oracle low, and the model itself.

Learned parts act with epsilon ``--epsilon`` (0.05, ``deterministic=False``); the oracles are
exact, their "random" sub-goal stays random (seeded).

Run:  python benchmarks/oracle_decomposition.py [--model path.zip] [--episodes 100] [--json out.json]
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
from hiem_envs.scenes.catalogue import SUBGOAL_LABEL_IDS
from hiem_sb3.common.evaluation import evaluate, make_episodes
from hiem_sb3.common.oracles import DecomposedPolicy
from hiem_sb3.common.subgoals import door_frame_subgoals


def row(name: str, policy: Any, env: gym.Env, episodes: list[Any], epsilon: float) -> dict[str, Any]:
    """Evaluate one row and print it."""
    start = time.perf_counter()
    result = evaluate(policy, env, episodes=episodes, deterministic=False, exploration_rate=epsilon)
    stats = policy.stats() if hasattr(policy, "stats") else {}
    out = {
        "row": name,
        "success_rate": result["success_rate"],
        "spl": result["spl"],
        "avg_steps": result["avg_steps"],
        **stats,
        "seconds": time.perf_counter() - start,
    }
    extra = "".join(f"  {k} {v:.3f}" for k, v in stats.items() if k != "n_choices")
    print(
        f"{name:58s} SR {out['success_rate']:.2f}  SPL {out['spl']:.3f}  AS {out['avg_steps']:.1f}{extra}", flush=True
    )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--episodes-seed", type=int, default=2021)
    parser.add_argument("--max-episode-steps", type=int, default=500)
    parser.add_argument("--door-threshold", type=float, default=0.25)
    parser.add_argument("--epsilon", type=float, default=0.05)
    parser.add_argument("--model", default=None, help="a saved HIEM (any variant) for the learned rows")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    th.set_num_threads(1)

    env = gym.make("ObjectSearch-v0", scene=args.scene, max_episode_steps=args.max_episode_steps)
    episodes = make_episodes(env, args.episodes, args.episodes_seed)
    base = np.asarray(env.unwrapped.label_thresholds).copy()  # type: ignore[attr-defined]
    spaces = {
        "objects": (tuple(SUBGOAL_LABEL_IDS), base),
        f"objects + door frames (door reached at {args.door_threshold})": door_frame_subgoals(
            base, door_threshold=args.door_threshold
        ),
    }
    print(f"{args.scene}, {len(episodes)} fixed episodes (seed {args.episodes_seed}), commit {git_state()}")
    rows = []
    for space, (ids, thresholds) in spaces.items():
        for plan in (False, True):
            for switch in (False, True):
                name = f"oracle/oracle, {space}, {'plan' if plan else 'greedy'}{', switch' if switch else ''}"
                policy = DecomposedPolicy(
                    env,
                    subgoal_label_ids=ids,
                    intrinsic_threshold=thresholds,
                    oracle_plan=plan,
                    oracle_switch=switch,
                    seed=args.seed,
                )
                rows.append(row(name, policy, env, episodes, args.epsilon))
    if args.model:
        from hiem_sb3 import HIEM

        model = HIEM.load(args.model, env=env)
        for high, low in (("oracle", "proxy"), ("learned", "oracle"), ("oracle", "oracle")):
            policy = DecomposedPolicy(env, high=high, low=low, model=model, oracle_switch=False, seed=args.seed)
            rows.append(row(f"{high} high / {low} low, model's space", policy, env, episodes, args.epsilon))
        rows.append(row("the model itself (learned high / learned low)", model, env, episodes, args.epsilon))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "commit": git_state(), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
