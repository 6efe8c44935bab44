"""Quick start, the project's main job: the environment, the baselines and HIEM, end to end.

1. builds the default apartment and runs the shortest-path oracle and a random policy on it;
2. trains HIEM on the studio preset to find the music player (32k frames on 8 envs, a few
   minutes on 2 cores) and evaluates it against the oracle and random on the same fixed
   episodes (the paper's metrics), greedy and at epsilon 0.05;
3. draws both scenes from above, HIEM's trajectory coloured by its sub-goals.

    python examples/quickstart.py [--hiem-steps 32000] [--seed 0] [--out-dir .]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
from stable_baselines3.common.callbacks import BaseCallback

import hiem_envs  # registers ObjectSearch-v0
from hiem_envs.viz import save_png
from hiem_sb3 import HIEM, OraclePolicy, RandomPolicy, evaluate, make_episodes, make_vec_env
from hiem_sb3.common.evaluation import Episode, exploration
from hiem_sb3.reproduce import rollout

# The studio's music player, not its television: random finds the television from almost anywhere
# by chance (SR 0.87), the music player (mean shortest path 9.1 actions against 3.9) far less often.
STUDIO: dict[str, Any] = {"scene": "studio", "targets": ["music_player"]}
# The paper's 500-step limit scaled to the studio: about 20 times its mean shortest path, as 500 is for
# the paper's houses (25.6). At 500 steps random stumbles on the music player in 2/3 of the episodes.
STUDIO_MAX_STEPS = 200


def _row(name: str, r: dict) -> str:
    return (
        f"| {name} | {r['success_rate']:.2f} | {r['avg_steps']:.1f} / {r['avg_min_steps']:.1f} "
        f"| {r['spl']:.2f} | {r['avg_discounted_return']:.2f} |"
    )


def _evaluate(name: str, policy: Any, env: gym.Env, episodes: Sequence[Episode], **kwargs: Any) -> dict:
    print(f"  evaluating {name} on {len(episodes)} episodes...", flush=True)
    return evaluate(policy, env, episodes=episodes, **kwargs)


class ProgressLines(BaseCallback):
    """A progress line every ``every`` seconds, for a log file (SB3's rich bar draws there only at the end).

    :param total: frames of the ``learn`` call
    :param every: seconds between lines
    """

    def __init__(self, total: int, every: float = 5.0) -> None:
        super().__init__()
        self.total, self.every = total, every

    def _on_training_start(self) -> None:
        self._began = self._last = time.perf_counter()

    def _on_step(self) -> bool:
        now = time.perf_counter()
        if now - self._last >= self.every:
            self._last = now
            rate = self.num_timesteps / (now - self._began)
            left = (self.total - self.num_timesteps) / max(rate, 1e-9)
            print(
                f"  {self.num_timesteps:,} / {self.total:,} frames, {rate:,.0f} frames/s, {left:.0f} s left", flush=True
            )
        return True


def apartment(out_dir: Path, episodes: int, seed: int) -> None:
    print("building the apartment (rendering every pose, shortest-path tables)...", flush=True)
    start = time.perf_counter()
    env = gym.make("ObjectSearch-v0")
    base: Any = env.unwrapped  # the privileged helpers, for the printout and the map
    print(
        f"apartment built in {time.perf_counter() - start:.1f} s: {len(base.spec_scene.rooms)} rooms, "
        f"{base.grid.n_poses} poses, targets {[hiem_envs.LABELS[t] for t in base.targets]}"
    )
    fixed = make_episodes(env, episodes, seed)
    results = {
        "Oracle (privileged)": _evaluate("the oracle", OraclePolicy(env), env, fixed),
        "Random": _evaluate("random", RandomPolicy(env, seed=seed), env, fixed),
    }
    print("\n| apartment | SR | AS / MS | SPL | AR |\n| --- | --- | --- | --- | --- |")
    print(*(_row(name, r) for name, r in results.items()), sep="\n")
    env.reset(seed=seed)
    save_png(out_dir / "apartment_map.png", base.top_down_map())
    env.close()


def studio_hiem(out_dir: Path, steps: int, episodes: int, seed: int) -> None:
    print(f"\nbuilding the studio for HIEM (8 envs, episodes of at most {STUDIO_MAX_STEPS} steps)...", flush=True)
    env = make_vec_env(
        "ObjectSearch-v0", n_envs=8, seed=seed, env_kwargs={**STUDIO, "max_episode_steps": STUDIO_MAX_STEPS}
    )
    model = HIEM(
        "CnnPolicy",
        env,
        learning_starts=500,
        train_freq=1,  # one batch of 64 per step of the 8 envs: replay ratio 8
        target_update_interval=1000,
        exploration_fraction=0.3,
        alpha_fraction=0.5,
        buffer_size=20_000,
        learning_rate=5e-4,
        # gamma 0.9: a greedy step into a wall (a repeated frame) must cost clearly more than the
        # 1% of 0.99, or greedy HIEM keeps walking into it (seed 1: greedy SR 0.23 at 0.99, 0.70 at 0.9)
        gamma=0.9,
        # the options end as soon as their object leaves the view, and the extrinsic targets are bounded
        # by the returns seen (seed 1 without these: greedy SR 0.40, SPL 0.30; with them 0.70, 0.47)
        option_end="lost",
        proxy_terminal="reached_or_lost",
        return_lower_bound=True,
        policy_kwargs={"net_arch": 128},
        seed=seed,
    )
    print(f"training HIEM on the studio (music player) for {steps:,} frames...", flush=True)
    start = time.perf_counter()
    # SB3's rich progress bar on a terminal; lines in a log file, where the bar draws only at the end
    terminal = sys.stdout.isatty()
    model.learn(steps, callback=None if terminal else ProgressLines(steps), progress_bar=terminal)
    print(f"trained HIEM in {time.perf_counter() - start:.0f} s")
    env.close()
    eval_env = gym.make("ObjectSearch-v0", max_episode_steps=STUDIO_MAX_STEPS, **STUDIO)
    fixed = make_episodes(eval_env, episodes, seed + 1)
    results = {
        "Oracle (privileged)": _evaluate("the oracle", OraclePolicy(eval_env), eval_env, fixed),
        "Random": _evaluate("random", RandomPolicy(eval_env, seed=seed), eval_env, fixed),
        "HIEM, greedy": _evaluate("HIEM, greedy", model, eval_env, fixed, deterministic=True),
        # the DQN evaluation protocol: epsilon 0.05 at both levels
        "HIEM, epsilon 0.05": _evaluate(
            "HIEM at epsilon 0.05", model, eval_env, fixed, deterministic=False, exploration_rate=0.05
        ),
    }
    print("\n| studio, music player | SR | AS / MS | SPL | AR |\n| --- | --- | --- | --- | --- |")
    print(*(_row(name, r) for name, r in results.items()), sep="\n")
    # the picture: the fixed episode whose start is furthest from the music player
    farthest = max(range(len(fixed)), key=lambda i: results["Oracle (privileged)"]["episodes"][i]["min_steps"])
    with exploration(model, 0.05):
        _draw_trajectory(model, eval_env, fixed[farthest], out_dir / "studio_hiem_trajectory.png")


def _draw_trajectory(model: HIEM, env: gym.Env, episode: Episode, path: Path) -> None:
    played = rollout(model, env, episode)  # the poses and the running sub-goal of one episode
    picture = env.unwrapped.top_down_map(  # type: ignore[attr-defined]
        trajectory=played["poses"], subgoals=played["subgoals"], agent="HIEM, epsilon 0.05"
    )
    save_png(path, picture)
    names = [hiem_envs.LABELS[s] if s >= 0 else "random" for s in dict.fromkeys(played["subgoals"])]
    print(f"\nwrote {path}: {played['steps']} steps, sub-goals {names}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hiem-steps", type=int, default=32_000, help="HIEM training frames, all envs (0: skip)")
    parser.add_argument("--episodes", type=int, default=30, help="fixed evaluation episodes per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=Path("."))
    args = parser.parse_args()
    if args.hiem_steps < 0 or args.episodes < 1:
        parser.error(f"--hiem-steps must be >= 0 and --episodes >= 1, got {args.hiem_steps} and {args.episodes}")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    apartment(args.out_dir, args.episodes, args.seed)
    if args.hiem_steps > 0:
        studio_hiem(args.out_dir, args.hiem_steps, args.episodes, args.seed)
    print(f"\nwrote {args.out_dir / 'apartment_map.png'}")


if __name__ == "__main__":
    main()
