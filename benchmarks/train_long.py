"""A long HIEM run on the shared vector env, with one JSON line per evaluation (a learning curve).

HIEM learns through :func:`hiem_sb3.make_vec_env` (per-pose pooled keys on) at a replay ratio
(:func:`hiem_sb3.common.replay_ratio.replay_ratio_kwargs`); every ``--eval-every`` frames it is
evaluated with :func:`hiem_sb3.evaluate` on fixed episodes (epsilon ``--eval-epsilon`` at every
level, the authors' protocol), and one JSON line is printed and appended to ``--out``:
frames, wall seconds, frames/s so far, success rate, SPL, average steps.

    nohup python benchmarks/train_long.py --frames 5000000 --out /tmp/hiem_long.jsonl --plot /tmp/hiem_long.png &

``--concurrent`` trains with ``HIEM(concurrent_learner=True)`` (the gradient steps in a second process).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from hiem_sb3 import HIEM, evaluate, make_episodes, make_vec_env
from hiem_sb3.common.replay_ratio import replay_ratio_kwargs
from hiem_sb3.reproduce import plot_curves


class CurveCallback(BaseCallback):
    """Evaluate every ``every`` frames and write one JSON line.

    :param eval_env: a 1-env VecEnv of the same scene
    :param every: frames between evaluations
    :param episodes: the fixed evaluation episodes
    :param epsilon: evaluation exploration rate
    :param out: the JSON-lines file (None: print only)
    :param plot: a PNG redrawn after each evaluation: SPL against frames and training wall time (None: none)
    :param label: the curve's name in the plot
    """

    def __init__(
        self,
        eval_env: Any,
        every: int,
        episodes: list[Any],
        epsilon: float,
        out: str | None,
        plot: str | None = None,
        label: str = "HIEM",
    ) -> None:
        super().__init__()
        self.eval_env, self.every, self.episodes, self.epsilon, self.out = eval_env, every, episodes, epsilon, out
        self.plot, self.label = plot, label
        self.points: list[dict[str, Any]] = []
        self.next_eval = 0
        self.start = time.perf_counter()
        self.eval_seconds = 0.0

    def _evaluate(self) -> None:
        t0 = time.perf_counter()
        result = evaluate(
            self.model,  # type: ignore[arg-type]
            self.eval_env,
            episodes=self.episodes,
            deterministic=False,
            exploration_rate=self.epsilon,
        )
        self.eval_seconds += time.perf_counter() - t0
        wall = time.perf_counter() - self.start
        line = {
            "frames": int(self.num_timesteps),
            "wall_s": round(wall, 1),
            "train_frames_per_s": round(self.num_timesteps / max(wall - self.eval_seconds, 1e-9), 1),
            "success_rate": result["success_rate"],
            "spl": result["spl"],
            "avg_steps": result["avg_steps"],
            "alpha": getattr(self.model, "alpha", None),
            "epsilon": getattr(self.model, "exploration_rate", None),
        }
        print(json.dumps(line), flush=True)
        self.points.append({"timesteps": line["frames"], "wall_s": wall - self.eval_seconds, "spl": line["spl"]})
        if self.plot:
            title = f"evaluation SPL ({len(self.episodes)} episodes, epsilon {self.epsilon:g})"
            plot_curves([{"label": self.label, "curve": self.points}], Path(self.plot), title)
        if self.out:
            with open(self.out, "a") as f:
                f.write(json.dumps(line) + "\n")

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval:
            self._evaluate()
            self.next_eval += self.every
        return True

    def _on_training_end(self) -> None:
        if not self.points or self.points[-1]["timesteps"] != self.num_timesteps:
            self._evaluate()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=5_000_000)
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--replay-ratio", type=float, default=0.64)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--buffer-size", type=int, default=100_000, help="replay transitions in all")
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--eval-every", type=int, default=250_000)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--eval-epsilon", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="JSON-lines file of the curve")
    parser.add_argument("--plot", default=None, help="PNG of the curve, redrawn at each evaluation")
    parser.add_argument(
        "--concurrent", action="store_true", help="HIEM(concurrent_learner=True): the updates in a second process"
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    kwargs = {"scene": args.scene, "cache": "disk"}
    env = make_vec_env(
        "ObjectSearch-v0", n_envs=args.n_envs, seed=args.seed, env_kwargs={**kwargs, "pooled_resolution": 10}
    )
    eval_env = make_vec_env("ObjectSearch-v0", n_envs=1, env_kwargs={**kwargs, "pooled_resolution": 10})
    knobs = replay_ratio_kwargs(args.replay_ratio, args.n_envs, args.batch_size)
    model = HIEM(
        "CnnPolicy",
        env,
        policy_kwargs={"net_arch": args.hidden},
        buffer_size=args.buffer_size,  # in all
        seed=args.seed,
        concurrent_learner=args.concurrent,
        **knobs,
    )
    print(json.dumps({"start": vars(args), "knobs": knobs}), flush=True)
    episodes = make_episodes(eval_env, args.eval_episodes, seed=1000)
    learner = ", concurrent learner" if args.concurrent else ""
    label = f"HIEM, {args.n_envs} envs{learner}, replay ratio {args.replay_ratio:g}, seed {args.seed}"
    callback = CurveCallback(eval_env, args.eval_every, episodes, args.eval_epsilon, args.out, args.plot, label)
    start = time.perf_counter()
    model.learn(args.frames, callback=callback)
    print(json.dumps({"done_frames": int(model.num_timesteps), "wall_s": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
