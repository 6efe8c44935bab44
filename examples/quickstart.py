"""Quick start, the project's main job: the environment, the baselines and HIEM, end to end.

1. builds the default apartment and runs the shortest-path oracle and a random policy on it;
2. trains HIEM on the studio preset for one target (15k steps, a few minutes on 2 cores) and
   evaluates it against the oracle and random on the same fixed episodes (the paper's metrics);
3. draws both scenes from above, HIEM's trajectory coloured by its sub-goals.

    python examples/quickstart.py [--hiem-steps 15000] [--out-dir .]
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path

import gymnasium as gym

import hiem_envs  # registers ObjectSearch-v0
from hiem_envs.viz import save_png
from hiem_sb3 import HIEM, OraclePolicy, RandomPolicy, evaluate, make_episodes
from hiem_sb3.common.evaluation import exploration
from hiem_sb3.reproduce import rollout


def _row(name: str, r: dict) -> str:
    return (
        f"| {name} | {r['success_rate']:.2f} | {r['avg_steps']:.1f} / {r['avg_min_steps']:.1f} "
        f"| {r['spl']:.2f} | {r['avg_discounted_return']:.2f} |"
    )


def apartment(out_dir: Path, episodes: int, seed: int) -> None:
    start = time.perf_counter()
    env = gym.make("ObjectSearch-v0")
    base = env.unwrapped
    print(
        f"apartment built in {time.perf_counter() - start:.1f} s: {len(base.spec_scene.rooms)} rooms, "
        f"{base.grid.n_poses} poses, targets {[hiem_envs.LABELS[t] for t in base.targets]}"
    )
    fixed = make_episodes(env, episodes, seed)
    print("\n| apartment | SR | AS / MS | SPL | AR |\n| --- | --- | --- | --- | --- |")
    for name, policy in (("Oracle (privileged)", OraclePolicy(env)), ("Random", RandomPolicy(env, seed=seed))):
        print(_row(name, evaluate(policy, env, episodes=fixed)))
    env.reset(seed=seed)
    save_png(out_dir / "apartment_map.png", base.top_down_map())
    env.close()


def studio_hiem(out_dir: Path, steps: int, episodes: int, seed: int) -> None:
    make = lambda: gym.make("ObjectSearch-v0", scene="studio", targets=["television"])  # noqa: E731
    env = make()
    model = HIEM(
        "CnnPolicy",
        env,
        learning_starts=500,
        train_freq=2,
        target_update_interval=1000,
        exploration_fraction=0.3,
        alpha_fraction=0.5,
        buffer_size=20_000,
        learning_rate=1e-3,
        policy_kwargs={"net_arch": 128},
        seed=seed,
    )
    start = time.perf_counter()
    # SB3's progress bar needs tqdm and rich (pip install "stable-baselines3[extra]"): show it where they are
    progress = importlib.util.find_spec("tqdm") is not None and importlib.util.find_spec("rich") is not None
    model.learn(steps, progress_bar=progress)
    print(f"\ntrained HIEM on the studio (television) for {steps} steps in {time.perf_counter() - start:.0f} s")
    eval_env = make()
    fixed = make_episodes(eval_env, episodes, seed + 1)
    print("\n| studio, television | SR | AS / MS | SPL | AR |\n| --- | --- | --- | --- | --- |")
    print(_row("Oracle (privileged)", evaluate(OraclePolicy(eval_env), eval_env, episodes=fixed)))
    print(_row("Random", evaluate(RandomPolicy(eval_env, seed=seed), eval_env, episodes=fixed)))
    print(_row("HIEM, greedy", evaluate(model, eval_env, episodes=fixed, deterministic=True)))
    # the DQN evaluation protocol: epsilon 0.05 at both levels
    with exploration(model, 0.05):
        print(_row("HIEM, epsilon 0.05", evaluate(model, eval_env, episodes=fixed, deterministic=False)))
        _draw_trajectory(model, eval_env, fixed[0], out_dir / "studio_hiem_trajectory.png")


def _draw_trajectory(model: HIEM, env: gym.Env, episode, path: Path) -> None:  # type: ignore[no-untyped-def]
    played = rollout(model, env, episode)  # the poses and the running sub-goal of one episode
    picture = env.unwrapped.top_down_map(  # type: ignore[attr-defined]
        trajectory=played["poses"], subgoals=played["subgoals"], agent="HIEM, epsilon 0.05"
    )
    save_png(path, picture)
    names = [hiem_envs.LABELS[s] if s >= 0 else "random" for s in dict.fromkeys(played["subgoals"])]
    print(f"\nwrote {path}: {played['steps']} steps, sub-goals {names}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hiem-steps", type=int, default=15_000, help="HIEM training steps (0: skip)")
    parser.add_argument("--episodes", type=int, default=30, help="fixed evaluation episodes per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out-dir", type=Path, default=Path("."))
    args = parser.parse_args()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    apartment(args.out_dir, args.episodes, args.seed)
    if args.hiem_steps > 0:
        studio_hiem(args.out_dir, args.hiem_steps, args.episodes, args.seed)
    print(f"\nwrote {args.out_dir / 'apartment_map.png'}")


if __name__ == "__main__":
    main()
