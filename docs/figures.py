"""Draw every picture that the README and the documentation show, from what the repository ships.

    python docs/figures.py                                  # all of them, into docs/
    python docs/figures.py --only apartment_map table1_trajectories --out /tmp/figures
    python docs/figures.py --list                           # the figures, their files and inputs

One registry (:data:`FIGURES`: name -> drawing function -> file) covers every image in ``docs/``. The
figures draw from committed inputs only: the scene presets, the shipped agents
(:func:`hiem_sb3.load_pretrained`) and the result files in ``docs/`` that the commands named in the
registry wrote. Nothing trains; all of them take about a minute on two cores.

A missing input stops the run before anything is drawn, naming the file and the command that writes it; a
figure whose input is optional (the paper-budget curves) is skipped with a message instead. Each file is
written under a temporary name and moved into place once complete, so a failure leaves the old picture.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
#: Where the figures' result files are read from (and, by default, where the pictures go).
DATA_DIR = ROOT / "docs"

#: The apartment's documented episode: the shortest path to the music player from reset(seed=0).
MAP_TARGET, MAP_SEED, MAP_RESOLUTION = "music_player", 0, 32
#: The shipped agent's documented episode: fixed episode 84 (hiem-reproduce's), agent seed 0, the authors' epsilon.
AGENT, AGENT_EPISODE, AGENT_SEED, AGENT_EPSILON = "hiem-apartment", 84, 0, 0.1


@dataclass(frozen=True)
class Input:
    """A committed file a figure reads.

    :param name: its file name in :data:`DATA_DIR`
    :param command: the command that writes it
    :param optional: without it the figure is skipped (with a message) instead of stopping the run
    """

    name: str
    command: str
    optional: bool = False

    @property
    def path(self) -> Path:
        return DATA_DIR / self.name


@dataclass(frozen=True)
class Figure:
    """One picture: ``draw(path)`` writes it to ``path``.

    :param name: the ``--only`` name
    :param output: the file's name in ``--out``
    :param draw: the drawing function
    :param about: what it shows, for ``--list``
    :param inputs: the committed files it reads
    """

    name: str
    output: str
    draw: Callable[[Path], None]
    about: str
    inputs: tuple[Input, ...] = ()


TABLE1 = Input(
    "table1_results.json",
    "hiem-reproduce --recipe paper --out runs/table1 && cp runs/table1/results.json docs/table1_results.json",
)
PAPER_BUDGET = Input(
    "table1_paper_budget.json",
    "hiem-reproduce --budget paper --recipe paper --out runs/paper_budget (bash examples/paper_budget.sh runs it), "
    "then bash examples/paper_budget.sh --publish",
    optional=True,
)


PAPER_BUDGET_CURVES = Input(
    "table1_paper_budget",
    "bash examples/paper_budget.sh --publish (the running paper-budget run's curve.jsonl files)",
    optional=True,
)


def _read_results(source: Input) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """A ``hiem-reproduce`` results.json: its rows' summaries, in order, and its settings."""
    summary = json.loads(source.path.read_text())
    return list(summary["results"].values()), summary["settings"]


def _apartment_start() -> tuple[Any, dict[str, Any], dict[str, Any]]:
    import gymnasium as gym

    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)

    env = gym.make("ObjectSearch-v0", scene="apartment", resolution=MAP_RESOLUTION)
    obs, info = env.reset(seed=MAP_SEED, options={"target": MAP_TARGET})
    return env, obs, info


def draw_apartment_map(path: Path) -> None:
    """The apartment from above, with the shortest path the Oracle walks to the music player.

    :param path: the PNG to write
    """
    from hiem_envs.viz import save_png

    env, _, info = _apartment_start()
    poses, done = [info["pose"]], False
    while not done:  # the privileged shortest path: always the first optimal action
        _, _, terminated, truncated, info = env.step(env.unwrapped.optimal_actions()[0])
        poses.append(info["pose"])
        done = terminated or truncated
    save_png(path, env.unwrapped.top_down_map(trajectory=poses, agent="Oracle (shortest path)"))
    env.close()


def draw_apartment_views(path: Path, scale: int = 6) -> None:
    """What the robot sees at the map's start: RGB, segmentation (label colours) and depth, captioned.

    :param path: the PNG to write
    :param scale: the views' upscaling (nearest)
    """
    import cv2
    import numpy as np

    from hiem_envs.viz import label_colors, save_png

    env, obs, _ = _apartment_start()
    max_depth = env.unwrapped.camera.max_depth
    env.close()
    depth = (255 * (1 - obs["depth"] / max_depth)).astype(np.uint8)
    views = {
        "RGB": obs["rgb"],
        "segmentation": label_colors()[obs["segmentation"]],
        "depth (lighter is nearer)": np.repeat(depth[..., None], 3, axis=2),
    }
    side, gap, caption = obs["rgb"].shape[0] * scale, 8, 26
    img = np.full((caption + side, len(views) * (side + gap) - gap, 3), 255, dtype=np.uint8)
    for i, (text, view) in enumerate(views.items()):
        x = i * (side + gap)
        img[caption:, x : x + side] = np.kron(view, np.ones((scale, scale, 1), dtype=np.uint8))
        cv2.putText(img, text, (x + 2, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    save_png(path, img)


def _curves_title(rows: Sequence[dict[str, Any]], settings: dict[str, Any]) -> str:
    seeds = max((len(r["seeds"]) for r in rows if r["curve"]), default=0)
    one = sorted({s for r in rows if r["curve"] for s in r["seeds"]})
    over = f"seed {one[0]}" if len(one) == 1 else f"mean of {seeds} seeds"
    return (
        f"{settings['budget']} budget: evaluation SPL, {over} ({settings['n_curve_episodes']} "
        f"episodes, epsilon {settings['eval_epsilon']:g})"
    )


def draw_table1_curves(path: Path, source: Input = TABLE1) -> None:
    """Evaluation SPL against training frames and wall time, one line per learned row of Table I.

    :param path: the PNG to write
    :param source: the ``hiem-reproduce`` results.json to draw
    """
    from hiem_sb3.reproduce.report import plot_curves

    rows, settings = _read_results(source)
    plot_curves(rows, path, _curves_title(rows, settings))


def draw_table1_trajectories(path: Path) -> None:
    """Fig. 3-like: the paths of DQN, h-DQN, HIEM-low and HIEM (seed 0) from one start, as Table I's run kept them.

    :param path: the PNG to write
    """
    from hiem_sb3.reproduce.report import plot_trajectories
    from hiem_sb3.reproduce.settings import Settings

    rows, settings = _read_results(TABLE1)
    # the panels need the run's env only: scene, resolution and episode limit
    env_settings = Settings(**{k: settings[k] for k in ("scene", "resolution", "max_episode_steps")})
    if not plot_trajectories(rows, env_settings, path):
        raise ValueError(f"{TABLE1.path} keeps no trajectory of DQN, h-DQN, HIEM-low or HIEM")


def draw_paper_budget_curves(path: Path) -> None:
    """The learning curves of Table I at the paper's budget (the authors' episode counts).

    :param path: the PNG to write
    """
    draw_table1_curves(path, PAPER_BUDGET)


def _curve_files(folder: Path) -> list[tuple[str, list[dict[str, Any]]]]:
    """``(name, points)`` of each published ``methods_<row>_seed<k>.jsonl`` of a folder, in name order."""
    curves = []
    for file in sorted(folder.glob("methods_*.jsonl")):
        points = [json.loads(line) for line in file.read_text().splitlines() if line.strip()]
        if points:
            curves.append((file.stem.removeprefix("methods_"), points))
    return curves


def _run_label(name: str, kind: str = "") -> str:
    """``h-dqn_seed0`` -> "h-dqn, seed 0"; with ``kind`` "superseded", ``h-dqn_seed0_paper_text`` ->
    "h-dqn, seed 0, superseded (paper text)"."""
    row, _, rest = name.partition("_seed")
    seed, _, tag = rest.partition("_")
    label = f"{row}, seed {seed}"
    if kind:
        label += f", {kind}" + (f" ({tag.replace('_', ' ')})" if tag else "")
    return label


def draw_paper_budget_progress(path: Path) -> None:
    """The paper-budget run as it grows: each run's evaluation SPL at every curve point so far
    (``docs/table1_paper_budget/*.jsonl``, the runs it replaced in ``superseded/`` too), against its
    training frames and wall time.

    :param path: the PNG to write
    """
    from hiem_sb3.reproduce.report import plot_curves

    folder = PAPER_BUDGET_CURVES.path
    rows = [{"label": _run_label(name), "curve": points} for name, points in _curve_files(folder)]
    rows += [{"label": _run_label(name, "superseded"), "curve": p} for name, p in _curve_files(folder / "superseded")]
    if not rows:
        raise ValueError(f"{folder} holds no curve (methods_<row>_seed<k>.jsonl)")
    plot_curves(rows, path, "evaluation SPL, paper budget (so far)")


def _train_options(key: str, *keys: str) -> Callable[[dict[str, Any]], float | None]:
    """A curve point's training-option statistic ``options.train[key][keys...]`` (None where absent)."""

    def value(point: dict[str, Any]) -> float | None:
        found: Any = (point.get("options") or {}).get("train") or {}
        for k in (key, *keys):
            found = found.get(k) if isinstance(found, dict) else None
        return None if found is None else float(found)

    return value


#: the options figure's panels: title, statistic, y axis end (None: from the values)
OPTION_PANELS = (
    ("share of options the termination head ends (training)", _train_options("ends", "head"), 1.0),
    ("mean option length in steps (training)", _train_options("length_mean"), None),
    ("Q_l^e's object options that reach their sub-goal (training)", _train_options("extrinsic_success_rate"), 1.0),
    (
        "mean beta where the running sub-goal is the best valid one (training)",
        _train_options("head_decisions", "beta_keep"),
        1.0,
    ),
    ("mean beta where another sub-goal is better (training)", _train_options("head_decisions", "beta_switch"), 1.0),
)


def draw_paper_budget_options(path: Path) -> None:
    """How the paper-budget run's options end as it grows: the share the termination head ends, their
    mean length, how often Q_l^e's options reach their sub-goal and the head's mean beta where the
    running sub-goal is best and where it is not, per curve point (the options played since the
    previous point), for each run that records them.

    :param path: the PNG to write
    """
    from hiem_envs.viz import save_png
    from hiem_sb3.reproduce.report import curve_image

    # every run with option statistics in every band, so that a run keeps its colour from band to band
    rows = [
        {"label": _run_label(name), "curve": points}
        for name, points in _curve_files(PAPER_BUDGET_CURVES.path)
        if any(value(p) is not None for p in points for _, value, _ in OPTION_PANELS)
    ]
    if not rows:
        raise ValueError(f"{PAPER_BUDGET_CURVES.path} holds no curve with option statistics")
    images = [curve_image(rows, title, value, top) for title, value, top in OPTION_PANELS]
    width = max(image.shape[1] for image in images)
    padded = [np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0)), constant_values=255) for im in images]
    save_png(path, np.vstack(padded))


@contextlib.contextmanager
def _agent_episode() -> Iterator[tuple[Any, Any, Any]]:
    """The shipped agent, its env and its documented episode, the agent's draws seeded and at the authors' epsilon."""
    import gymnasium as gym

    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
    from hiem_sb3 import load_pretrained, make_episodes, pretrained_info
    from hiem_sb3.common.evaluation import exploration
    from hiem_sb3.video import EPISODES_SEED

    env = gym.make("ObjectSearch-v0", **pretrained_info(AGENT)["env_kwargs"])
    try:
        model = load_pretrained(AGENT, env=env, device="cpu")
        model.set_random_seed(AGENT_SEED)  # numpy's global generator too, which HIEM's epsilon draws use
        episode = make_episodes(env, AGENT_EPISODE + 1, EPISODES_SEED)[AGENT_EPISODE]
        with exploration(model, AGENT_EPSILON):
            yield model, env, episode
    finally:
        env.close()


def draw_agent_path(path: Path) -> None:
    """The shipped HIEM agent's path in one episode, coloured by the running sub-goal.

    :param path: the PNG to write
    """
    from hiem_envs.viz import env_picture, save_png
    from hiem_sb3.reproduce import rollout

    with _agent_episode() as (model, env, episode):
        result = rollout(model, env, episode)
        save_png(path, env_picture(env, result["poses"], result["subgoals"], agent=AGENT).image)


def draw_agent_episode(path: Path) -> None:
    """The same episode as a GIF: the robot's views beside the map with the path so far (``hiem-video``'s frames).

    :param path: the GIF to write
    """
    from hiem_sb3.video import record_episode

    with _agent_episode() as (model, env, episode):
        record_episode(model, env, episode, path, agent=AGENT)


FIGURES: dict[str, Figure] = {
    f.name: f
    for f in (
        Figure("apartment_map", "apartment_map.png", draw_apartment_map, "the apartment, the Oracle's path"),
        Figure("apartment_views", "apartment_views.png", draw_apartment_views, "the robot's views at that start"),
        Figure(
            "table1_learning_curves",
            "table1_learning_curves.png",
            draw_table1_curves,
            "Table I's learning curves (laptop budget)",
            (TABLE1,),
        ),
        Figure(
            "table1_trajectories",
            "table1_trajectories.png",
            draw_table1_trajectories,
            "Fig. 3-like paths of Table I's run",
            (TABLE1,),
        ),
        Figure(
            "table1_paper_budget_curves",
            "table1_paper_budget_curves.png",
            draw_paper_budget_curves,
            "Table I's learning curves at the paper's budget",
            (PAPER_BUDGET,),
        ),
        Figure(
            "table1_paper_budget_progress",
            "table1_paper_budget_progress.png",
            draw_paper_budget_progress,
            "the paper-budget run's curves as they grow",
            (PAPER_BUDGET_CURVES,),
        ),
        Figure(
            "table1_paper_budget_options",
            "table1_paper_budget_options.png",
            draw_paper_budget_options,
            "how the paper-budget run's options end as it grows",
            (PAPER_BUDGET_CURVES,),
        ),
        Figure("hiem_apartment_path", "hiem_apartment_path.png", draw_agent_path, "hiem-apartment's path"),
        Figure("hiem_apartment_episode", "hiem_apartment_episode.gif", draw_agent_episode, "that episode as a GIF"),
    )
}


@contextlib.contextmanager
def _written(path: Path) -> Iterator[Path]:
    """A temporary file beside ``path`` (same suffix) that replaces ``path`` once the block ends without error."""
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        yield partial
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python docs/figures.py", description="Draw the README's and the documentation's pictures."
    )
    parser.add_argument(
        "--only", nargs="+", choices=list(FIGURES), metavar="NAME", help=f"draw these only: {', '.join(FIGURES)}"
    )
    parser.add_argument("--out", type=Path, default=DATA_DIR, help="folder to write the pictures to (default docs/)")
    parser.add_argument("--list", action="store_true", help="list the figures, their files and inputs, and exit")
    args = parser.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file, not a folder")
    return args


def _missing(figures: Sequence[Figure]) -> tuple[list[Figure], list[str]]:
    """The figures that can be drawn, and what stops the others: a skip message (optional input) or an error."""
    ready, errors = [], []
    for figure in figures:
        absent = [i for i in figure.inputs if not i.path.exists()]
        if not absent:
            ready.append(figure)
        for source in absent:
            what = f"{figure.name} needs {source.path}, which does not exist; write it with: {source.command}"
            if source.optional:
                print(f"skipped {what}", flush=True)
            else:
                errors.append(what)
    return ready, errors


def main(argv: Sequence[str] | None = None) -> list[Path]:
    """Draw the chosen figures (all by default) into ``--out``.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    :return: the files written
    """
    args = _parse_args(argv)
    chosen = [FIGURES[name] for name in dict.fromkeys(args.only or FIGURES)]
    if args.list:
        for f in chosen:
            inputs = ", ".join(i.name + (" (optional)" if i.optional else "") for i in f.inputs)
            print(f"{f.name:28} {f.output:32} {f.about}" + (f"; reads {inputs}" if inputs else ""))
        return []
    ready, errors = _missing(chosen)
    if errors:  # before anything is drawn
        raise SystemExit("figures.py: " + "\n".join(errors))
    args.out.mkdir(parents=True, exist_ok=True)
    written = []
    for figure in ready:
        path = args.out / figure.output
        with _written(path) as partial:
            figure.draw(partial)
        print(f"wrote {path} ({path.stat().st_size / 1024:.0f} kB)", flush=True)
        written.append(path)
    return written


if __name__ == "__main__":
    main(sys.argv[1:])
