"""The reproduction's outputs: a row over its seeds (:func:`summarize_row`), Table I
(:func:`make_table`), the learning curves (:func:`plot_curves`) and Fig. 3 (:func:`plot_trajectories`)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hiem_sb3.common.metrics import METRIC_KEYS
from hiem_sb3.reproduce.building import make_env
from hiem_sb3.reproduce.settings import FIGURE_METHODS, Settings


def _fmt(value: Any, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _mean_std(values: Sequence[Any]) -> tuple[float | None, float | None]:
    """Mean and (population) std of the known values; std None for fewer than two."""
    known = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not known:
        return None, None
    return float(np.mean(known)), (float(np.std(known)) if len(known) > 1 else None)


def _mean_nested(values: Sequence[Any]) -> Any:
    """Mean over seeds of nested dicts of numbers (:func:`~hiem_sb3.hiem.acting.option_summary`'s),
    leaf by leaf over the seeds that have it; None where none has."""
    dicts = [v for v in values if isinstance(v, dict)]
    if not dicts:
        return _mean_std(values)[0]
    keys = list(dict.fromkeys(k for d in dicts for k in d))
    return {k: _mean_nested([d.get(k) for d in dicts]) for k in keys}


def _mean_curve(curves: Sequence[Sequence[dict[str, Any]]]) -> list[dict[str, Any]]:
    """Point-by-point mean over seeds (the points every seed has), option statistics included."""
    n = min((len(c) for c in curves), default=0)
    keys = ("timesteps", "episodes", "wall_s", "spl", "success_rate")
    points = []
    for i in range(n):
        point = {k: _mean_std([c[i].get(k) for c in curves])[0] for k in keys}
        if any("options" in c[i] for c in curves):
            point["options"] = _mean_nested([c[i].get("options") for c in curves])
        points.append(point)
    return points


def summarize_row(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One row over its seeds: mean and std of every metric of every protocol, the per-seed results,
    the mean learning curve, and the first seed's trajectory and episodes (Fig. 3).

    :param runs: the row's per-seed results, first seed first
    """
    first = runs[0]
    protocols = {}
    for name in first["protocols"]:
        stats: dict[str, Any] = {}
        for metric in METRIC_KEYS:
            mean, std = _mean_std([r["protocols"][name][metric] for r in runs])
            stats[metric], stats[f"{metric}_std"] = mean, std
        if any("options" in r["protocols"][name] for r in runs):
            stats["options"] = _mean_nested([r["protocols"][name].get("options") for r in runs])
        protocols[name] = stats
    hierarchy: dict[str, Any] = {}
    for metric in ("option_length_mean", "intrinsic_success_rate"):
        mean, std = _mean_std([r.get("hierarchy", {}).get(metric) for r in runs])
        if mean is not None:
            hierarchy[metric], hierarchy[f"{metric}_std"] = mean, std
    if any("options" in r.get("hierarchy", {}) for r in runs):
        hierarchy["options"] = _mean_nested([r.get("hierarchy", {}).get("options") for r in runs])
    table = protocols[next(iter(first["protocols"]))]
    return {
        "key": first["key"],
        "label": first["label"],
        "kind": first["kind"],
        "row": first.get("row", True),
        "perception": first["perception"],
        "seeds": [r["seed"] for r in runs],
        "timesteps": _mean_std([r["timesteps"] for r in runs])[0],
        "train_episodes": _mean_std([r.get("train_episodes", 0) for r in runs])[0],
        "train_wall_s": _mean_std([r["train_wall_s"] for r in runs])[0],
        "eval_wall_s": _mean_std([r["eval_wall_s"] for r in runs])[0],
        "metrics": table,
        "protocols": protocols,
        "hierarchy": hierarchy,
        "curve": _mean_curve([r["curve"] for r in runs]),
        "trajectory": first.get("trajectory"),
        "episodes": first["episodes"],
        "per_seed": {str(r["seed"]): {k: v for k, v in r.items() if k not in ("skipped", "episodes")} for r in runs},
    }


def _pm(stats: dict[str, Any], metric: str, digits: int = 2) -> str:
    mean, std = stats.get(metric), stats.get(f"{metric}_std")
    if mean is None:
        return "-"
    return _fmt(mean, digits) if std is None else f"{_fmt(mean, digits)} ± {_fmt(std, digits)}"


def make_table(rows: Sequence[dict[str, Any]]) -> str:
    """The paper's Table I in Markdown (mean ± std over seeds, the authors' evaluation protocol),
    then SR / SPL under the other protocols and HIEM's option statistics per stage.

    :param rows: the rows' summaries (:func:`summarize_row`), in order; stages are left out of Table I
    """
    lines = [
        "| Method | seeds | SR | AS / MS | SPL | AR | frames | episodes | train (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in rows:
        if not r.get("row", True):
            continue
        m = r["metrics"]
        lines.append(
            f"| {r['label']} | {len(r['seeds'])} | {_pm(m, 'success_rate')} | {_fmt(m['avg_steps'])} / "
            f"{_fmt(m['avg_min_steps'])} | {_pm(m, 'spl')} | {_pm(m, 'avg_discounted_return')} "
            f"| {r['timesteps']:,.0f} | {r['train_episodes']:,.0f} | {r['train_wall_s']:.0f} |"
        )
    names = list(rows[0]["protocols"]) if rows else []
    lines += [
        "",
        "SR / SPL under each evaluation protocol (authors': epsilon 0.1 at both levels, alpha 0), "
        "and HIEM's mean option length and intrinsic success rate at the end of each stage's training:",
        "",
        "| Method | " + " | ".join(f"SR {n} | SPL {n}" for n in names) + " | option length | intrinsic SR |",
        "| --- |" + " ---: |" * (2 * len(names) + 2),
    ]
    for r in rows:
        cells = [f"{_pm(r['protocols'][n], 'success_rate')} | {_pm(r['protocols'][n], 'spl')}" for n in names]
        h = r.get("hierarchy", {})
        lines.append(
            f"| {r['label']} | " + " | ".join(cells) + f" | {_pm(h, 'option_length_mean', 1)} "
            f"| {_pm(h, 'intrinsic_success_rate')} |"
        )
    return "\n".join(lines + _options_table(rows, names[0] if names else None)) + "\n"


def _options_cells(summary: dict[str, Any] | None) -> str:
    """Mean length, share of one-step options, share ended by the termination head (and of those,
    the share after which the same sub-goal was chosen again), by the cap, and Q_l^e's object
    options reached, of one :func:`~hiem_sb3.hiem.acting.option_summary`."""
    s = summary or {}
    ends = s.get("ends") or {}
    return " | ".join(
        (
            _fmt(s.get("length_mean"), 1),
            _fmt(s.get("length1_share")),
            _fmt(ends.get("head")),
            _fmt(s.get("head_same_share")),
            _fmt(ends.get("cap")),
            _fmt(s.get("extrinsic_success_rate")),
        )
    )


def _options_table(rows: Sequence[dict[str, Any]], protocol: str | None) -> list[str]:
    """How the HIEM-class rows' options ended over all their training and in the ``protocol``
    evaluation (none when no row has option statistics)."""
    with_options = [r for r in rows if "options" in r.get("hierarchy", {})]
    if not with_options or protocol is None:
        return []
    columns = ("length", "length 1", "head", "head: same again", "cap", "Q_l^e reached")
    header = [f"{when}: {column}" for when in ("training", "eval") for column in columns]
    lines = [
        "",
        "HIEM's options over all of training and in the evaluation (authors' protocol): mean length, share of "
        "one-step options, share ended by the termination head (and of those, the share after which the high "
        "level chose the same sub-goal again), share ended by the cap (max_option_steps), share of Q_l^e's "
        "object options reaching their sub-goal:",
        "",
        "| Method | " + " | ".join(header) + " |",
        "| --- |" + " ---: |" * len(header),
    ]
    for r in with_options:
        evaluation = r["protocols"].get(protocol, {}).get("options")
        lines.append(f"| {r['label']} | {_options_cells(r['hierarchy']['options'])} | {_options_cells(evaluation)} |")
    return lines


_COLORS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]


def _nice_max(value: float) -> float:
    """The axis end: ``value`` rounded up to 1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 times a power of ten."""
    if value <= 0:
        return 1.0
    power = 10 ** math.floor(math.log10(value))
    return next(m * power for m in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10) if m * power >= value)


def _axis_label(value: float) -> str:
    for unit, size in (("M", 1e6), ("k", 1e3)):
        if value >= size:
            return f"{value / size:g}{unit}"
    return f"{value:g}"


def plot_curves(results: Sequence[dict[str, Any]], path: Path, title: str = "evaluation SPL (mean over seeds)") -> None:
    """Evaluation SPL (mean over seeds) against training frames and against training wall time,
    side by side, one line per learned row (cv2 drawing, RGB PNG).

    :param results: the rows' summaries (:func:`summarize_row`), with their ``curve``
    :param path: the PNG to write
    :param title: the y axis' title
    """
    from hiem_envs.viz import save_png

    save_png(path, curve_image(results, title))


def _point_value(point: dict[str, Any], value: str | Callable[[dict[str, Any]], float | None]) -> float | None:
    return point.get(value) if isinstance(value, str) else value(point)


def curve_image(
    results: Sequence[dict[str, Any]],
    title: str,
    value: str | Callable[[dict[str, Any]], float | None] = "spl",
    top: float | None = None,
) -> np.ndarray:
    """One statistic of each row's learning curve against training frames and against training
    wall time, side by side, one line per row with a curve (an RGB image; :func:`plot_curves` saves SPL's).

    :param results: the rows (``label`` and ``curve``: points with ``timesteps`` and ``wall_s``)
    :param title: the y axis' title
    :param value: the statistic: a key of the points, or a function of a point (None: no value there)
    :param top: the y axis' end (None: SPL's rule for "spl", the next round number above the largest value else)
    """
    font = cv2.FONT_HERSHEY_SIMPLEX
    learned = [r for r in results if r["curve"]]
    label_width = max([cv2.getTextSize(r["label"], font, 0.5, 1)[0][0] for r in learned] + [100])
    panel_w, height, left, top_px, bottom = 560, 520, 70, 50, 60
    width = 2 * (left + panel_w) + 40 + 33 + label_width + 20  # the legend right of the panels
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    values = [v for r in learned for c in r["curve"] if (v := _point_value(c, value)) is not None]
    if top is None and value == "spl":
        # the SPL axis ends at the next 0.1 above the best point (SPL 1 would squash low curves flat)
        top = min(1.0, max(0.2, math.ceil(10 * max([*values, 0])) / 10))
    y_top = top if top is not None else _nice_max(max([*values, 0]))
    max_wall = max([c["wall_s"] or 0.0 for r in learned for c in r["curve"]] + [1.0])
    # seconds up to 10 minutes, minutes up to 3 hours, then hours (a paper-budget run takes days)
    unit, scale = ("h", 3600.0) if max_wall >= 3 * 3600 else ("min", 60.0) if max_wall >= 600 else ("s", 1.0)
    panels = (
        ("timesteps", "training frames", 1.0, [c["timesteps"] for r in learned for c in r["curve"]]),
        ("wall_s", f"training wall time ({unit})", scale, [max_wall]),
    )
    for p, (x_key, x_title, x_scale, xs) in enumerate(panels):
        x_max = _nice_max(max([x / x_scale for x in xs] + [1e-9]))
        x0 = left + p * (left + panel_w)
        x1, y0, y1 = x0 + panel_w, height - bottom, top_px

        def px(x: float, y: float, x0: int = x0, x1: int = x1, x_max: float = x_max) -> tuple[int, int]:
            return int(x0 + (x1 - x0) * x / x_max), int(height - bottom + (top_px - height + bottom) * y / y_top)

        cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
        for i in range(6):
            y = y_top * i / 5
            cv2.line(img, px(0, y), px(x_max, y), (225, 225, 225), 1)
            tick = f"{y:.2f}" if y_top <= 5 else f"{y:g}"
            cv2.putText(img, tick, (x0 - 45, px(0, y)[1] + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            x = x_max * i / 5
            text = _axis_label(x)
            tw = cv2.getTextSize(text, font, 0.45, 1)[0][0]
            cv2.putText(img, text, (px(x, 0)[0] - tw // 2, y0 + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tw = cv2.getTextSize(x_title, font, 0.55, 1)[0][0]
        cv2.putText(img, x_title, ((x0 + x1 - tw) // 2, height - 15), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, title, (x0 - 45, 30), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for i, r in enumerate(learned):
            color = _COLORS[i % len(_COLORS)]
            points = [
                px((c[x_key] or 0.0) / x_scale, v) for c in r["curve"] if (v := _point_value(c, value)) is not None
            ]
            for a, b in itertools.pairwise(points):
                cv2.line(img, a, b, color, 2, cv2.LINE_AA)
            for q in points:
                cv2.circle(img, q, 3, color, -1, cv2.LINE_AA)
    legend_x = 2 * (left + panel_w) + 40
    for i, r in enumerate(learned):
        color = _COLORS[i % len(_COLORS)]
        y_px = top_px + 10 + 24 * i
        cv2.line(img, (legend_x, y_px), (legend_x + 25, y_px), color, 3)
        cv2.putText(img, r["label"], (legend_x + 33, y_px + 5), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def plot_trajectories(results: Sequence[dict[str, Any]], settings: Settings, path: Path) -> bool:
    """Fig. 3: top-down trajectories of DQN, h-DQN, HIEM-low and HIEM from one start, tiled 2 x 2.

    :param results: the rows' results (those with a ``trajectory``)
    :param settings: the run's settings (for the scene)
    :param path: the PNG to write
    :return: False when none of the four methods was run
    """
    from hiem_envs.viz import env_picture, save_png

    by_key = {r["key"]: r for r in results if r.get("trajectory")}
    keys = [k for k in FIGURE_METHODS if k in by_key]
    if not keys:
        return False
    env = make_env(settings, "hiem")
    panels = []
    for key in keys:
        traj = by_key[key]["trajectory"]
        first = by_key[key]["episodes"][traj["episode"]]
        env.reset(options={"target": first["target"], "start_pose": tuple(traj["poses"][0])})
        poses = [tuple(p) for p in traj["poses"]]
        # the map's own title names the agent, target, steps, shortest path and outcome; the legends list
        # the target and the path's sub-goals, not the 36 objects again in every panel
        picture = env_picture(env, poses, traj["subgoals"], agent=by_key[key]["label"], legend_objects=False)
        panels.append(picture.image)
    env.close()
    height = max(p.shape[0] for p in panels)
    width = max(p.shape[1] for p in panels)
    panels = [
        np.pad(p, ((0, height - p.shape[0]), (0, width - p.shape[1]), (0, 0)), constant_values=255) for p in panels
    ]
    while len(panels) % 2:
        panels.append(np.full_like(panels[0], 255))
    rows = [np.concatenate(panels[i : i + 2], axis=1) for i in range(0, len(panels), 2)]
    save_png(path, np.concatenate(rows, axis=0))
    return True
