"""Write the top-down map of the apartment, with a BFS-optimal episode drawn on it.

python examples/apartment_map.py --out apartment_map.png
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_envs.viz import save_png


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--target", default="music_player")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resolution", type=int, default=40, help="the camera's pixels (docs/apartment_views.png: 32)")
    parser.add_argument("--out", default="apartment_map.png")
    parser.add_argument("--views", default=None, help="also write the start view (rgb | segmentation | depth) here")
    args = parser.parse_args()

    env = gym.make("ObjectSearch-v0", scene=args.scene, resolution=args.resolution)
    obs, info = env.reset(seed=args.seed, options={"target": args.target})
    start_obs = obs
    base = env.unwrapped
    trajectory = [info["pose"]]
    done = False
    while not done:  # the privileged shortest path, as the Oracle follows it
        action = base.optimal_actions()[0]
        obs, _, terminated, truncated, info = env.step(action)
        trajectory.append(info["pose"])
        done = terminated or truncated
    shortest = info["start_shortest_path_length"]
    print(f"{args.target}: {len(trajectory) - 1} actions from {trajectory[0]} (shortest: {shortest})")
    save_png(args.out, base.top_down_map(trajectory=trajectory, agent="Oracle (shortest path)"))
    print(f"wrote {args.out}")
    if args.views:
        save_png(args.views, _views(start_obs, base.camera.max_depth))
        print(f"wrote {args.views}")
    env.close()


def _views(obs: dict, max_depth: float, scale: int = 6) -> np.ndarray:
    from hiem_envs.viz import label_colors

    seg = label_colors()[obs["segmentation"]]
    depth = (255 * (1 - obs["depth"] / max_depth)).astype(np.uint8)
    row = np.concatenate([obs["rgb"], seg, np.repeat(depth[..., None], 3, axis=2)], axis=1)
    return np.kron(row, np.ones((scale, scale, 1), dtype=np.uint8))


if __name__ == "__main__":
    main()
