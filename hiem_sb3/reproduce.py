"""Reproduce the paper's Table I (and Fig. 3) on ``ObjectSearch-v0``'s apartment preset.

``hiem-reproduce`` (or ``python examples/reproduce_table1.py``) trains every row of Table I,
evaluates all of them on the same fixed episodes and writes into ``--out``:

- ``episodes.json``: the fixed evaluation episodes (100 random starts by default);
- ``table.md``: the table in the paper's columns (SR, AS / MS, SPL, AR), also printed, plus
  the steps and wall time of each method;
- ``results.json``: settings, every method's metrics, per-target breakdown, learning curve,
  wall times and the Fig. 3 trajectory;
- ``learning_curves.png``: evaluation SPL against training steps, one line per method;
- ``trajectories.png``: like the paper's Fig. 3, the top-down trajectories of DQN, h-DQN,
  HIEM-low and HIEM from one start, HIEM-family segments coloured by the running sub-goal;
- ``methods/<method>/``: per-method checkpoint (``model.zip``), ``result.json`` and the
  learning-curve files of :class:`hiem_sb3.ObjectSearchEvalCallback`.

**Resuming**: a method whose ``methods/<method>/result.json`` exists is not trained again (its
saved result is used), so re-running the same command after an interruption continues with the
remaining methods (a method interrupted mid-training starts again from scratch). Delete a
method's folder to redo it, or pass ``--overwrite`` to redo all. The fixed episodes are read
back from ``episodes.json`` so that every method is judged on the same ones, and a folder
written with other settings (``settings.json``) is refused rather than mixed; rows added since
(or a row whose spec changed but has no saved result) just join it. The table and
``results.json`` cover every method with a saved result in ``--out``, so runs of different
``--methods`` add up to one table. ``--jobs 2`` trains two methods at once, one process each
(on 2 cores this about halves the wall time).

All settings are in :data:`FULL` (and :data:`QUICK`, for smoke tests) at the top of this file.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import A2C, DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import DummyVecEnv

from hiem_sb3.common.baselines import OraclePolicy, RandomPolicy
from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.evaluation import (
    Episode,
    evaluate,
    exploration,
    load_episodes,
    make_episodes,
    save_episodes,
)
from hiem_sb3.common.extractors import HIEMTrunkExtractor, wrap_history
from hiem_sb3.common.metrics import METRIC_KEYS


# ----------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class MethodSpec:
    """One row of Table I.

    :param label: the row's name in the table
    :param kind: "oracle", "random", "a2c", "dqn", "oc" or "hiem"
    :param timesteps: training budget in environment steps (0 for the untrained rows)
    :param kwargs: extra constructor arguments of the algorithm
    :param perception: train and evaluate on segmentation and depth predicted from RGB by the
        packaged perception network (:class:`hiem_envs.perception.PredictedPerception`)
    """

    label: str
    kind: str
    timesteps: int = 0
    kwargs: dict[str, Any] = field(default_factory=dict)
    perception: bool = False


@dataclass(frozen=True)
class Settings:
    """Everything the reproduction depends on.

    :param scene: ``ObjectSearch-v0`` scene preset
    :param resolution: image side (32: the published table's, and the packaged perception model's)
    :param seed: seed of every algorithm (and of the Random baseline)
    :param episodes_seed: seed of the fixed evaluation episodes
    :param n_eval_episodes: number of fixed evaluation episodes (the paper: 100)
    :param n_curve_episodes: episodes of each learning-curve evaluation (the first ones of the fixed list)
    :param eval_freq: environment steps between learning-curve evaluations
    :param eval_epsilon: every evaluation acts with ``deterministic=False`` and this epsilon for
        the epsilon-greedy methods (DQN, OC, HIEM family: the DQN paper's 0.05); greedy acting
        in a deterministic env loops forever on aliased views. A2C samples its policy
    :param max_episode_steps: episode limit in atomic actions (the paper: 500)
    :param hidden: units of every fully connected layer, for all learned methods
    :param learning_rate: learning rate of all learned methods (RMSProp)
    :param learning_starts: random steps before the first update (off-policy methods)
    :param buffer_size: replay capacity (off-policy methods)
    :param train_freq: environment steps between updates (off-policy methods)
    :param target_update_interval: steps between target-network copies (off-policy methods)
    :param exploration_fraction: share of training over which epsilon decays 1 -> 0.1
    :param a2c_n_envs: parallel envs of A2C (A3C's asynchronous workers, synchronised)
    :param a2c_n_steps: steps unrolled per A2C update (the paper: 10)
    :param num_threads: ``torch.set_num_threads`` (1 is fastest for these small nets on shared cores)
    :param figure_quantile: the Fig. 3 start is the fixed episode whose shortest path is at this
        quantile of all of theirs (the paper's start was 39 steps away, against a 25.6 mean)
    :param progress_freq: environment steps between progress lines
    :param methods: the rows, in the paper's order
    """

    scene: str = "apartment"
    resolution: int = 32
    seed: int = 0
    episodes_seed: int = 2021
    n_eval_episodes: int = 100
    n_curve_episodes: int = 20
    eval_freq: int = 15_000
    eval_epsilon: float = 0.05
    max_episode_steps: int = 500
    hidden: int = 128
    learning_rate: float = 1e-3
    learning_starts: int = 1_000
    buffer_size: int = 10_000
    train_freq: int = 2
    target_update_interval: int = 2_000
    exploration_fraction: float = 0.1
    a2c_n_envs: int = 4
    a2c_n_steps: int = 10
    num_threads: int = 1
    figure_quantile: float = 0.8
    progress_freq: int = 5_000
    methods: dict[str, MethodSpec] = field(default_factory=dict)


def _rows(learned_steps: int) -> dict[str, MethodSpec]:
    return {
        "oracle": MethodSpec("Oracle", "oracle"),
        "random": MethodSpec("Random", "random"),
        "a2c": MethodSpec("A3C (SB3 A2C)", "a2c", learned_steps, {"ent_coef": 0.01}),
        "dqn": MethodSpec("DQN", "dqn", learned_steps),
        "oc": MethodSpec("OC", "oc", learned_steps, {"n_options": 4}),
        "h-dqn": MethodSpec("h-DQN", "hiem", learned_steps, {"variant": "h-dqn"}),
        "hiem-proxy": MethodSpec("HIEM-proxy", "hiem", learned_steps, {"variant": "hiem-proxy"}),
        "hiem-low": MethodSpec("HIEM-low", "hiem", learned_steps, {"variant": "hiem-low"}),
        "hiem-term": MethodSpec("HIEM-term", "hiem", learned_steps, {"variant": "hiem-term"}),
        "hiem": MethodSpec("HIEM", "hiem", learned_steps, {"variant": "hiem"}),
        # not in the paper's table: HIEM on predicted instead of ground-truth perception
        "hiem-perception": MethodSpec(
            "HIEM, predicted perception", "hiem", learned_steps, {"variant": "hiem"}, perception=True
        ),
    }


#: The full run: every learned row gets the same budget of 100k environment steps. With
#: ``--jobs 2`` on 2 CPU cores (one torch thread per process: HIEM ~90-110 steps/s, DQN ~120,
#: OC ~150, A2C with 4 envs ~1000) that is about 65 minutes of training plus ~10 of evaluations.
FULL = Settings(methods=_rows(100_000))

#: Smoke test: the one-room studio, tiny budgets, few and short episodes (a minute or two).
QUICK = replace(
    FULL,
    scene="studio",
    n_eval_episodes=6,
    n_curve_episodes=3,
    eval_freq=200,
    max_episode_steps=60,
    hidden=32,
    learning_starts=100,
    buffer_size=2_000,
    target_update_interval=200,
    progress_freq=200,
    methods=_rows(400),
)

FIGURE_METHODS = ("dqn", "h-dqn", "hiem-low", "hiem")


# ----------------------------------------------------------------------------- envs and models
def make_env(settings: Settings, kind: str, perception: bool = False) -> gym.Env:
    """An env for ``kind``: DQN and A2C get HIEM's inputs with a 4-frame history (the others stack themselves).

    :param settings: the run's settings
    :param kind: the method kind
    :param perception: segmentation and depth predicted from RGB instead of ground truth
    """
    env = gym.make(
        "ObjectSearch-v0",
        scene=settings.scene,
        resolution=settings.resolution,
        max_episode_steps=settings.max_episode_steps,
    )
    if perception:
        from hiem_envs.perception import PredictedPerception

        env = PredictedPerception(env)
    return wrap_history(env) if kind in ("dqn", "a2c") else env


def build_model(spec: MethodSpec, settings: Settings, env: gym.Env) -> Any:
    """The (untrained) policy of a row.

    :param spec: the row
    :param settings: the run's settings
    :param env: its training env (the evaluation env for the untrained rows)
    """
    s = settings
    off_policy: dict[str, Any] = {
        "learning_rate": s.learning_rate,
        "learning_starts": s.learning_starts,
        "buffer_size": s.buffer_size,
        "train_freq": s.train_freq,
        "target_update_interval": s.target_update_interval,
        "exploration_fraction": s.exploration_fraction,
        "seed": s.seed,
    }
    trunk = {
        "features_extractor_class": HIEMTrunkExtractor,
        "features_extractor_kwargs": {"hidden": s.hidden},
        "net_arch": [],
        "optimizer_class": th.optim.RMSprop,
    }
    if spec.kind == "oracle":
        return OraclePolicy(env)
    if spec.kind == "random":
        return RandomPolicy(env, seed=s.seed)
    if spec.kind == "dqn":
        return DQN("MultiInputPolicy", env, policy_kwargs=trunk, max_grad_norm=40.0, **off_policy, **spec.kwargs)
    if spec.kind == "a2c":
        venv = DummyVecEnv([lambda: make_env(s, "a2c") for _ in range(s.a2c_n_envs)])
        a2c_trunk = {k: v for k, v in trunk.items() if k != "optimizer_class"}  # A2C uses RMSProp already
        return A2C(
            "MultiInputPolicy",
            venv,
            learning_rate=s.learning_rate,
            n_steps=s.a2c_n_steps,
            max_grad_norm=40.0,
            policy_kwargs=a2c_trunk,
            seed=s.seed,
            **spec.kwargs,
        )
    from hiem_sb3 import HIEM, OptionCritic

    algo: type[BaseAlgorithm] = OptionCritic if spec.kind == "oc" else HIEM
    if spec.kind not in ("oc", "hiem"):
        raise ValueError(f"unknown method kind {spec.kind!r}")
    return algo("MultiInputPolicy", env, policy_kwargs={"net_arch": s.hidden}, **off_policy, **spec.kwargs)  # type: ignore[arg-type]


class ProgressCallback(BaseCallback):
    """Prints steps, elapsed time and the latest evaluation SPL every ``freq`` steps.

    :param name: the method
    :param total: its step budget
    :param freq: steps between lines
    :param eval_callback: where the latest evaluation is read
    """

    def __init__(self, name: str, total: int, freq: int, eval_callback: ObjectSearchEvalCallback) -> None:
        super().__init__()
        self.name, self.total, self.freq, self.eval_callback = name, total, freq, eval_callback
        self.start = time.perf_counter()
        self._last = 0

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.freq:
            self._last = self.num_timesteps
            spl = self.eval_callback.last_metrics.get("spl")
            shown = "-" if spl is None else f"{spl:.3f}"
            elapsed = time.perf_counter() - self.start
            print(
                f"  [{self.name}] {self.num_timesteps}/{self.total} steps, {elapsed:.0f} s, eval SPL {shown}",
                flush=True,
            )
        return True


def rollout(model: Any, env: gym.Env, episode: Episode) -> dict[str, Any]:
    """Play one episode (as evaluations do: ``deterministic=False``) and record the poses and (for
    HIEM-family models) the running sub-goal label.

    :param model: a policy with SB3-style ``predict``
    :param env: its evaluation env
    :param episode: the start
    :return: ``poses``, ``subgoals`` (label id per pose, or None), ``success``, ``steps``
    """
    obs, info = env.reset(options=episode.options())
    poses = [tuple(int(v) for v in info["pose"])]
    subgoals: list[int] | None = [] if hasattr(model, "subgoal_labels") else None
    state: Any = None
    first, done = True, False
    while not done:
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        action, state = model.predict(batch, state=state, episode_start=np.array([first]), deterministic=False)
        if subgoals is not None:
            subgoals.append(int(model.subgoal_labels(state)[0]))
        obs, _, terminated, truncated, info = env.step(int(np.asarray(action).reshape(-1)[0]))
        poses.append(tuple(int(v) for v in info["pose"]))
        first, done = False, terminated or truncated
    if subgoals is not None:
        subgoals.append(subgoals[-1] if subgoals else -1)
    success = bool(info["is_success"])
    return {"poses": poses, "subgoals": subgoals, "success": success, "steps": len(poses) - 1}


def _clean(value: Any) -> Any:
    """JSON-safe copy (NaN -> None, tuples -> lists, numpy scalars -> Python)."""
    return json.loads(
        json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else str(o)), parse_constant=lambda _: None
    )


def settings_conflicts(previous: dict[str, Any], current: dict[str, Any], out: Path) -> list[str]:
    """The settings that differ from a folder's saved run in a way that would mix results.

    Every shared setting counts; of the rows, only those with a saved result whose spec changed
    (a row added to or dropped from :data:`FULL` can join the folder's table).

    :param previous: the folder's ``settings.json``
    :param current: this run's settings, JSON-safe
    :param out: the folder
    """
    # a setting added since the folder was written had its default value then
    defaults = {k: v for k, v in _clean(asdict(Settings())).items() if k != "methods"}
    changed = sorted(
        k
        for k in set(previous) | set(current)
        if k != "methods" and previous.get(k, defaults.get(k)) != current.get(k, defaults.get(k))
    )
    before, now = previous.get("methods", {}), current.get("methods", {})
    for key in sorted(set(before) & set(now)):
        if before[key] != now[key] and (out / "methods" / key / "result.json").exists():
            changed.append(f"methods.{key}")
    return changed


def figure_episode(settings: Settings, episodes: Sequence[Episode]) -> int:
    """Index of the Fig. 3 start: shortest path at ``settings.figure_quantile`` of the fixed episodes'.

    :param settings: the run's settings
    :param episodes: the fixed evaluation episodes
    """
    env = make_env(settings, "hiem")
    lengths = np.array([env.reset(options=e.options())[1]["start_shortest_path_length"] for e in episodes])
    env.close()
    wanted = np.quantile(lengths, settings.figure_quantile)
    return int(np.argmin(np.abs(lengths - wanted)))


def run_method(
    key: str,
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int = 0,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Train (if learned), checkpoint and evaluate one row; skip it when its result already exists.

    :param key: the row's key in ``settings.methods``
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo the method even if its result exists
    :return: the row's result (also written to ``methods/<key>/result.json``)
    """
    spec = settings.methods[key]
    folder = out / "methods" / key
    result_path = folder / "result.json"
    if result_path.exists() and not overwrite:
        print(f"{spec.label}: result exists ({result_path}), skipped", flush=True)
        return dict(json.loads(result_path.read_text()), skipped=True)
    folder.mkdir(parents=True, exist_ok=True)
    print(
        f"{spec.label}: training {spec.timesteps} steps" if spec.timesteps else f"{spec.label}: evaluating", flush=True
    )
    eval_env = make_env(settings, spec.kind, spec.perception)
    train_env = eval_env if spec.kind in ("oracle", "random") else make_env(settings, spec.kind, spec.perception)
    model = build_model(spec, settings, train_env)
    curve: list[dict[str, Any]] = []
    train_wall = 0.0
    if spec.timesteps > 0:
        eval_cb = ObjectSearchEvalCallback(
            make_env(settings, spec.kind, spec.perception),
            eval_freq=settings.eval_freq,
            episodes=episodes[: settings.n_curve_episodes],
            log_path=folder,
            deterministic=False,
            exploration_rate=settings.eval_epsilon,
            verbose=0,
        )
        progress = ProgressCallback(spec.label, spec.timesteps, settings.progress_freq, eval_cb)
        start = time.perf_counter()
        model.learn(spec.timesteps, callback=CallbackList([eval_cb, progress]))
        train_wall = time.perf_counter() - start
        model.save(folder / "model")
        curve = [
            {"timesteps": e["timesteps"], "spl": e["spl"], "success_rate": e["success_rate"]}
            for e in eval_cb.evaluations
        ]
    start = time.perf_counter()
    np.random.seed(settings.seed)  # SB3's and HIEM's epsilon-greedy draw from numpy's global generator
    metrics = evaluate(model, eval_env, episodes=episodes, deterministic=False, exploration_rate=settings.eval_epsilon)
    eval_wall = time.perf_counter() - start
    trajectory = None
    if key in FIGURE_METHODS or spec.kind == "oracle":
        with exploration(model, settings.eval_epsilon):
            trajectory = dict(rollout(model, eval_env, episodes[figure_index]), episode=figure_index)
    result = _clean(
        {
            "key": key,
            "label": spec.label,
            "kind": spec.kind,
            "perception": "predicted" if spec.perception else "ground truth",
            "timesteps": spec.timesteps,
            "train_wall_s": train_wall,
            "eval_wall_s": eval_wall,
            "metrics": {k: metrics[k] for k in (*METRIC_KEYS, "n_episodes", "per_target")},
            "episodes": metrics["episodes"],
            "curve": curve,
            "trajectory": trajectory,
        }
    )
    result_path.write_text(json.dumps(result, indent=1) + "\n")
    m = result["metrics"]
    print(
        f"{spec.label}: SR {m['success_rate']:.2f}, SPL {m['spl']:.3f}, train {train_wall:.0f} s, "
        f"eval {eval_wall:.0f} s",
        flush=True,
    )
    for env in {id(eval_env): eval_env, id(train_env): train_env}.values():
        env.close()
    return result


def _run_method_job(args: tuple[Any, ...]) -> dict[str, Any]:
    key, settings, out, episodes, figure_index, overwrite = args
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0 in the worker)

    if settings.num_threads > 0:
        th.set_num_threads(settings.num_threads)
    return run_method(key, settings, out, episodes, figure_index, overwrite)


def run_methods(
    keys: Sequence[str],
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int,
    overwrite: bool,
    jobs: int = 1,
) -> list[dict[str, Any]]:
    """:func:`run_method` for each row, ``jobs`` at a time in worker processes (1: in this one).

    :param keys: the rows
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo rows whose results exist
    :param jobs: rows trained at once (each process uses ``settings.num_threads`` torch threads)
    """
    if jobs < 1:
        raise SystemExit(f"--jobs must be at least 1, got {jobs}")
    tasks = [(k, settings, out, episodes, figure_index, overwrite) for k in keys]
    if jobs == 1 or len(keys) < 2:
        return [_run_method_job(t) for t in tasks]
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        return list(pool.map(_run_method_job, tasks))


# ----------------------------------------------------------------------------- outputs
def _fmt(value: Any, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def make_table(results: Sequence[dict[str, Any]]) -> str:
    """The paper's Table I in Markdown, with each method's steps and wall time.

    :param results: the rows' results, in order
    """
    lines = [
        "| Method | SR | AS / MS | SPL | AR | steps | train (s) | eval (s) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        m = r["metrics"]
        lines.append(
            f"| {r['label']} | {_fmt(m['success_rate'])} | {_fmt(m['avg_steps'])} / {_fmt(m['avg_min_steps'])} "
            f"| {_fmt(m['spl'])} | {_fmt(m['avg_discounted_return'])} | {r['timesteps']} "
            f"| {r['train_wall_s']:.0f} | {r['eval_wall_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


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


def plot_curves(results: Sequence[dict[str, Any]], path: Path) -> None:
    """Evaluation SPL against training steps, one line per learned method (cv2 drawing, RGB PNG).

    :param results: the rows' results
    :param path: the PNG to write
    """
    from hiem_envs.viz import save_png

    font = cv2.FONT_HERSHEY_SIMPLEX
    learned = [r for r in results if r["curve"]]
    label_width = max([cv2.getTextSize(r["label"], font, 0.45, 1)[0][0] for r in learned] + [100])
    width, height, left, right, top, bottom = 700 + label_width + 70, 520, 70, label_width + 70, 40, 60
    img = np.full((height, width, 3), 255, dtype=np.uint8)
    x0, x1, y0, y1 = left, width - right, height - bottom, top
    max_steps = max([c["timesteps"] for r in learned for c in r["curve"]] + [1])
    # the SPL axis ends at the next 0.1 above the best point (SPL 1 would squash low curves flat)
    top_spl = min(1.0, max(0.2, math.ceil(10 * max([c["spl"] or 0.0 for r in learned for c in r["curve"]] + [0])) / 10))

    def px(steps: float, spl: float) -> tuple[int, int]:
        return int(x0 + (x1 - x0) * steps / max_steps), int(y0 + (y1 - y0) * spl / top_spl)

    cv2.rectangle(img, (x0, y1), (x1, y0), (0, 0, 0), 1)
    for i in range(6):
        spl = top_spl * i / 5
        cv2.line(img, px(0, spl), px(max_steps, spl), (225, 225, 225), 1)
        cv2.putText(img, f"{spl:.2f}", (x0 - 45, px(0, spl)[1] + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        steps = max_steps * i / 5
        cv2.putText(img, f"{steps:,.0f}", (px(steps, 0)[0] - 20, y0 + 20), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "environment steps", ((x0 + x1) // 2 - 70, height - 15), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "evaluation SPL", (10, 25), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for i, r in enumerate(learned):
        color = _COLORS[i % len(_COLORS)]
        points = [px(c["timesteps"], c["spl"] or 0.0) for c in r["curve"]]
        for a, b in itertools.pairwise(points):
            cv2.line(img, a, b, color, 2, cv2.LINE_AA)
        for p in points:
            cv2.circle(img, p, 3, color, -1, cv2.LINE_AA)
        y = top + 10 + 22 * i
        cv2.line(img, (x1 + 15, y), (x1 + 40, y), color, 3)
        cv2.putText(img, r["label"], (x1 + 48, y + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    save_png(path, img)


def plot_trajectories(results: Sequence[dict[str, Any]], settings: Settings, path: Path) -> bool:
    """Fig. 3: top-down trajectories of DQN, h-DQN, HIEM-low and HIEM from one start, tiled 2 x 2.

    :param results: the rows' results (those with a ``trajectory``)
    :param settings: the run's settings (for the scene)
    :param path: the PNG to write
    :return: False when none of the four methods was run
    """
    from hiem_envs.viz import save_png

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
        panel = env.unwrapped.top_down_map(trajectory=poses, subgoals=traj["subgoals"])  # type: ignore[attr-defined]
        caption = np.full((40, panel.shape[1], 3), 255, dtype=np.uint8)
        outcome = "success" if traj["success"] else "failure"
        label, shortest = by_key[key]["label"], first["min_steps"]
        text = f"{label}: {first['target']}, {traj['steps']} steps, {outcome} (shortest {shortest})"
        cv2.putText(caption, text, (10, 27), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        panels.append(np.concatenate([caption, panel], axis=0))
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


# ----------------------------------------------------------------------------- main
def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line.

    :param argv: arguments (None: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(prog="hiem-reproduce", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny budgets on the studio: a smoke test")
    parser.add_argument("--methods", default=None, help=f"comma-separated rows (default all): {','.join(FULL.methods)}")
    parser.add_argument("--out", default="reproduce_out", help="output folder (default reproduce_out)")
    parser.add_argument("--seed", type=int, default=None, help="seed of every algorithm (default 0)")
    parser.add_argument("--episodes", type=int, default=None, help="number of fixed evaluation episodes")
    parser.add_argument("--overwrite", action="store_true", help="redo methods whose results exist")
    parser.add_argument("--jobs", type=int, default=1, help="methods trained at once, one process each (default 1)")
    return parser.parse_args(argv)


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the reproduction and write the table, JSON and figures (see the module docstring).

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    :return: the content of ``results.json``
    """
    args = parse_args(argv)
    settings = QUICK if args.quick else FULL
    if args.seed is not None:
        settings = replace(settings, seed=args.seed)
    if args.episodes is not None:
        settings = replace(settings, n_eval_episodes=args.episodes)
    keys = list(settings.methods) if args.methods is None else [k.strip() for k in args.methods.split(",") if k]
    unknown = [k for k in keys if k not in settings.methods]
    if unknown:
        raise SystemExit(f"unknown methods {unknown}; valid: {', '.join(settings.methods)}")
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)

    if settings.num_threads > 0:
        th.set_num_threads(settings.num_threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings_path, episodes_path = out / "settings.json", out / "episodes.json"
    current = _clean(asdict(settings))
    saved = current
    if settings_path.exists() and not args.overwrite:
        previous = json.loads(settings_path.read_text())
        # rows of the folder that this run does not know keep their recorded spec
        saved = {**current, "methods": {**previous.get("methods", {}), **current["methods"]}}
        changed = settings_conflicts(previous, current, out)
        if changed:
            raise SystemExit(
                f"{out} holds a run with other settings ({', '.join(changed)} differ): resuming would mix "
                "them; use another --out, or --overwrite to redo every method"
            )
    settings_path.write_text(json.dumps(saved, indent=1) + "\n")
    if episodes_path.exists() and not args.overwrite:
        episodes = load_episodes(episodes_path)
    else:
        env = make_env(settings, "hiem")
        episodes = make_episodes(env, settings.n_eval_episodes, settings.episodes_seed)
        env.close()
        save_episodes(episodes_path, episodes)
    print(f"hiem-reproduce: {settings.scene}, {len(episodes)} fixed episodes, methods {', '.join(keys)}", flush=True)
    start = time.perf_counter()
    figure_index = figure_episode(settings, episodes)
    results = run_methods(keys, settings, out, episodes, figure_index, args.overwrite, args.jobs)
    # the table covers every row with a saved result, so runs of different --methods add up
    ran = {r["key"] for r in results}
    for key in settings.methods:
        path = out / "methods" / key / "result.json"
        if key not in ran and path.exists():
            results.append(dict(json.loads(path.read_text()), skipped=True))
    order = list(settings.methods)
    results.sort(key=lambda r: order.index(r["key"]))
    table = make_table(results)
    print("\n" + table, flush=True)
    (out / "table.md").write_text(table)
    plot_curves(results, out / "learning_curves.png")
    plot_trajectories(results, settings, out / "trajectories.png")
    summary = _clean(
        {
            "settings": asdict(settings),
            "wall_s": time.perf_counter() - start,
            "python": sys.version.split()[0],
            "results": {r["key"]: {k: v for k, v in r.items() if k != "skipped"} for r in results},
        }
    )
    (out / "results.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out}/table.md, results.json, learning_curves.png, trajectories.png", flush=True)
    return summary


def main(argv: Sequence[str] | None = None) -> None:
    """The ``hiem-reproduce`` console script: :func:`run`, returning nothing (exit status 0).

    :param argv: command-line arguments (None: ``sys.argv[1:]``)
    """
    run(argv)


if __name__ == "__main__":  # pragma: no cover
    main()
