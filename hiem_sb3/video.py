"""Episode videos: play one episode with a policy and write what the robot saw beside the map of its path.

    hiem-video --agent hiem-apartment --episode 25 --out episode.mp4
    hiem-video --agent random --env-kwargs scene:studio --episode 0 --out random.gif

Each frame shows the robot's RGB and segmentation views (upscaled, nearest), the running sub-goal and the
next action, and the top-down map with the path so far (:func:`hiem_envs.viz.episode_frames`).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from hiem_envs.video import check_video_path, save_video
from hiem_envs.viz import env_picture, episode_frames, save_png
from hiem_sb3.common.evaluation import Episode, exploration, make_episodes

#: ``--agent`` choices besides the shipped agents' names and a model ``.zip``.
BASELINES: tuple[str, ...] = ("random", "oracle")
#: The fixed episodes ``--episode`` indexes: hiem-reproduce's (100 drawn with this seed).
EPISODES_SEED = 2021


class _Recorder(gym.Wrapper):
    """Keeps the observations and actions of the episode in progress (``reset`` starts afresh)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observations: list[dict[str, Any]] = []
        self.actions: list[int] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.observations, self.actions = [obs], []
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        out = self.env.step(action)
        self.actions.append(int(np.asarray(action).reshape(-1)[0]))
        self.observations.append(out[0])
        return out


def record_episode(
    model: Any,
    env: gym.Env,
    episode: Episode,
    path: str | os.PathLike[str],
    agent: str | None = None,
    fps: float = 4.0,
    hold_s: float = 1.0,
    scale: float = 50,
    view_size: int = 128,
    picture: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Play ``episode`` with ``model`` (as ``hiem_sb3.reproduce.rollout`` does: ``deterministic=False``, the
    model's own ``exploration_rate``) and write its video.

    :param model: a policy with SB3-style ``predict`` (HIEM, OptionCritic, an SB3 algorithm, RandomPolicy,
        OraclePolicy); the running sub-goal is shown for those with ``subgoal_labels``
    :param env: an ObjectSearch-v0 env (the one the oracle was built on)
    :param episode: the start
    :param path: the ``.mp4`` or ``.gif`` to write
    :param agent: who acts, first in the title
    :param fps: frames (steps) per second
    :param hold_s: seconds the last frame stays on
    :param scale: the map's pixels per metre
    :param view_size: the views' size in pixels
    :param picture: also write the map of the whole episode here (PNG)
    :return: ``rollout``'s ``poses``, ``subgoals``, ``success``, ``steps``, and ``frames`` (in the file)
    """
    check_video_path(path)  # before the episode is played
    from hiem_sb3.reproduce import rollout

    recorder = _Recorder(env)
    result = rollout(model, recorder, episode)
    frames = episode_frames(
        env,
        result["poses"],
        recorder.observations,
        result["subgoals"],
        recorder.actions,
        agent=agent,
        scale=scale,
        view_size=view_size,
    )
    n = save_video(path, frames, fps=fps, hold_s=hold_s)
    if picture is not None:
        save_png(picture, env_picture(env, result["poses"], result["subgoals"], agent=agent).image)
    return {**result, "frames": n}


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    from hiem_sb3.pretrained import list_pretrained

    parser = argparse.ArgumentParser(
        prog="hiem-video",
        description="Write an MP4 or GIF of one ObjectSearch-v0 episode: the robot's view beside the map.",
    )
    choices = [*list_pretrained(), *BASELINES]
    parser.add_argument("--agent", default="hiem-apartment", help=f"{', '.join(choices)} or a HIEM model .zip")
    parser.add_argument("--env-kwargs", nargs="*", default=None, metavar="KEY:VALUE", help="gym.make arguments")
    parser.add_argument(
        "--episode", type=int, default=0, help=f"index into the fixed episodes (make_episodes(env, n, {EPISODES_SEED}))"
    )
    parser.add_argument("--target", default=None, help="with --start: this episode instead of --episode")
    parser.add_argument("--start", default=None, metavar="X,Y,H", help="the start pose, with --target")
    parser.add_argument(
        "--epsilon", type=float, default=0.1, help="exploration rate of learned agents (default 0.1, the authors')"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the agent's random draws")
    parser.add_argument("--out", default="episode.mp4", help="the .mp4 or .gif to write (default episode.mp4)")
    parser.add_argument("--picture", default=None, help="also write the map of the whole episode as this PNG")
    parser.add_argument("--fps", type=float, default=4.0, help="steps per second (default 4)")
    parser.add_argument("--scale", type=float, default=50, help="the map's pixels per metre (default 50)")
    args = parser.parse_args(argv)
    known = set(choices)
    if args.agent not in known and not args.agent.endswith(".zip"):
        parser.error(f"--agent {args.agent!r}: valid are {', '.join(choices)} or a path to a model .zip")
    if (args.target is None) != (args.start is None):
        parser.error("--target and --start go together")
    if args.episode < 0:
        parser.error(f"--episode must be >= 0, got {args.episode}")
    if not 0.0 <= args.epsilon <= 1.0:
        parser.error(f"--epsilon must be in [0, 1], got {args.epsilon}")
    if not args.fps > 0:
        parser.error(f"--fps must be > 0, got {args.fps}")
    try:
        check_video_path(args.out)
    except ValueError as exc:
        parser.error(f"--out: {exc}")
    return args


def _start(text: str) -> tuple[int, int, int]:
    parts = text.split(",")
    if len(parts) != 3 or not all(p.strip().lstrip("-").isdigit() for p in parts):
        raise SystemExit(f"hiem-video: --start {text!r} is not X,Y,H (three integers, for example 12,5,0)")
    x, y, h = (int(p) for p in parts)
    return x, y, h


def main(argv: Sequence[str] | None = None) -> None:
    """``hiem-video``: play one episode and write its video.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
    from hiem_sb3.common.baselines import RandomPolicy
    from hiem_sb3.hiem import HIEM
    from hiem_sb3.pretrained import list_pretrained, load_pretrained, pretrained_info
    from hiem_sb3.privileged import OraclePolicy
    from hiem_sb3.train import parse_key_values

    args = _parse_args(argv)
    start = _start(args.start) if args.start else None
    env_kwargs: dict[str, Any] = {}
    if args.agent in list_pretrained():
        env_kwargs.update(pretrained_info(args.agent)["env_kwargs"])
    env_kwargs.update(parse_key_values(args.env_kwargs, "--env-kwargs"))
    env = gym.make("ObjectSearch-v0", **env_kwargs)
    try:
        model: Any
        if args.agent == "random":
            model, name = RandomPolicy(env, seed=args.seed), "Random"
        elif args.agent == "oracle":
            model, name = OraclePolicy(env, seed=args.seed), "Oracle (privileged)"
        elif args.agent in list_pretrained():
            model, name = load_pretrained(args.agent, env=env, device="cpu"), args.agent
        else:
            model, name = HIEM.load(args.agent, env=env, device="cpu"), Path(args.agent).stem
        if hasattr(model, "set_random_seed"):
            model.set_random_seed(args.seed)  # numpy's global generator too, which HIEM's epsilon draws use
        if start is not None:
            episode = Episode(args.target, start)
        else:
            episode = make_episodes(env, args.episode + 1, EPISODES_SEED)[args.episode]
        with exploration(model, args.epsilon):
            result = record_episode(
                model, env, episode, args.out, agent=name, fps=args.fps, scale=args.scale, picture=args.picture
            )
    finally:
        env.close()
    outcome = "success" if result["success"] else "failure"
    print(f"wrote {args.out}: {name}, {episode.target}, {result['steps']} steps, {outcome}, {result['frames']} frames")
    if args.picture:
        print(f"wrote {args.picture}")


__all__ = ["BASELINES", "EPISODES_SEED", "main", "record_episode"]


if __name__ == "__main__":
    main()
