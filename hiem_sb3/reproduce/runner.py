"""One (row, seed) run of the reproduction: :func:`run_method` trains it (from its stage, or from its
last checkpoint with ``resume``), evaluates it on the fixed episodes under every protocol
(:func:`evaluate_batch`) and records its Fig. 3 trajectory (:func:`rollout`)."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecEnv

from hiem_sb3.common.callbacks import ObjectSearchEvalCallback
from hiem_sb3.common.checkpoints import (
    CHECKPOINTS,
    ResumableCheckpointCallback,
    checkpoint_extra,
    latest_checkpoint,
    restore_checkpoint,
)
from hiem_sb3.common.evaluation import Episode, evaluate, exploration
from hiem_sb3.common.metrics import METRIC_KEYS, EpisodeRecord, summarize
from hiem_sb3.hiem.acting import OptionCounts, upgrade_ends
from hiem_sb3.reproduce.building import base_vec_env, build_model, make_env, make_vec
from hiem_sb3.reproduce.settings import FIGURE_METHODS, PROTOCOLS, MethodSpec, Settings, _clean, apply_recipe

#: a run's learning curve, one JSON line per evaluation, appended as the run goes
CURVE_FILE = "curve.jsonl"


def part_fingerprint(model: Any, part: str) -> str:
    """SHA-256 of a policy part's weights (its ``state_dict``, in key order): equal iff the weights are.

    :param model: a model with a ``policy``
    :param part: dotted module path, e.g. ``"proxy"``
    """
    module: Any = model.policy
    for name in part.split("."):
        module = getattr(module, name)
    digest = hashlib.sha256()
    for key, tensor in module.state_dict().items():
        digest.update(key.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


@contextmanager
def evaluation_alpha(model: Any) -> Iterator[None]:
    """alpha 0 inside the block (the authors' evaluation) for a HIEM model whose alpha is scheduled;
    fixed alphas (h-DQN, HIEM-low, HIEM-proxy) and other models are left alone.

    :param model: the model
    """
    if not hasattr(model, "alpha") or getattr(model, "fixed_alpha", 1.0) is not None:
        yield
        return
    previous = model.alpha
    model.alpha = 0.0
    try:
        yield
    finally:
        model.alpha = previous


def evaluate_batch(
    model: Any, venv: VecEnv, episodes: Sequence[Episode], deterministic: bool, exploration_rate: float | None
) -> dict[str, Any]:
    """:func:`hiem_sb3.evaluate` on fixed episodes played side by side, one per sub-env of ``venv``.

    Each sub-env starts one episode (``set_options``) and its first end is recorded; the rest of
    the batch plays on until every episode has ended. The metrics are :func:`evaluate`'s. One
    caveat: SB3's DQN draws its epsilon coin once per batch, so its random steps coincide across
    the episodes played together (each episode's own steps are as in :func:`evaluate`).

    :param model: a model with SB3's ``predict``
    :param venv: a VecEnv of the model's inputs (chunks of ``num_envs`` episodes)
    :param episodes: the fixed episodes
    :param deterministic: passed to ``predict``
    :param exploration_rate: epsilon of the epsilon-greedy models (None: left alone)
    :return: :func:`evaluate`'s dict; for HIEM-class models also ``"options"``, the
        :func:`~hiem_sb3.hiem.acting.option_summary` of the recorded episodes' options
    """
    base, n = base_vec_env(venv), venv.num_envs
    records: list[EpisodeRecord] = []
    counts: OptionCounts | None = getattr(model, "_eval_options", None)  # where HIEM's predict counts options
    counted = None if counts is None else counts.snapshot()
    with exploration(model, exploration_rate), evaluation_alpha(model):
        for lo in range(0, len(episodes), n):
            chunk = list(episodes[lo : lo + n])
            base.set_options([e.options() for e in chunk + [chunk[-1]] * (n - len(chunk))])
            obs = venv.reset()
            for i, episode in enumerate(chunk):
                got = base.reset_infos[i]
                if got["target_name"] != episode.target or tuple(got["pose"]) != tuple(episode.start_pose):
                    raise ValueError(f"episode {lo + i} did not start as asked: {got['target_name']} at {got['pose']}")
            ended: list[EpisodeRecord | None] = [None] * len(chunk)
            steps = np.zeros(n, dtype=np.int64)
            starts, state = np.ones(n, dtype=bool), None
            playing = np.arange(n) < len(chunk)  # envs whose recorded episode ran in the last step
            while any(r is None for r in ended):
                if counts is not None:
                    counts.fit(n)
                    counts.active = playing  # the options of the episodes played on are not counted
                actions, state = model.predict(obs, state=state, episode_start=starts, deterministic=deterministic)
                obs, _, dones, infos = venv.step(np.asarray(actions).reshape(n))
                steps += 1
                playing = np.array([r is None for r in ended] + [False] * (n - len(chunk)))
                for i in np.flatnonzero(dones[: len(chunk)]).tolist():
                    if ended[i] is None:
                        info = infos[i]
                        ended[i] = EpisodeRecord(
                            target=str(info["target_name"]),
                            success=bool(info["is_success"]),
                            steps=int(steps[i]),
                            min_steps=int(info["start_shortest_path_length"]),
                            start_pose=chunk[i].start_pose,
                        )
                starts = np.asarray(dones, dtype=bool)
            if counts is not None and state is not None:  # no step follows the episodes that ended last
                counts.end_episodes(state, playing, model.random_subgoal)
                counts.active = None
            records.extend(r for r in ended if r is not None)
    metrics = summarize(records)
    if counts is not None and counted is not None:
        metrics["options"] = counts.summary(since=counted)
    return metrics


class ProgressCallback(BaseCallback):
    """Prints frames, episodes, training time and the latest evaluation SPL every ``freq`` frames.

    The time is the learning curve's training wall time (evaluations left out), which a resumed run
    carries on from its checkpoint.

    :param name: the method
    :param total: its frame budget
    :param freq: frames between lines
    :param eval_callback: where the latest evaluation, the episode count and the training time are read
    :param start: the frames trained already (a resumed run's checkpoint): the next line is ``freq`` on
    """

    def __init__(self, name: str, total: int, freq: int, eval_callback: CurveCallback, start: int = 0) -> None:
        super().__init__()
        self.name, self.total, self.freq, self.eval_callback = name, total, freq, eval_callback
        self._last = start

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.freq:
            self._last = self.num_timesteps
            spl = self.eval_callback.last_metrics.get("spl")
            shown = "-" if spl is None else f"{spl:.3f}"
            print(
                f"  [{self.name}] {self.num_timesteps}/{self.total} frames, {self.eval_callback.n_episodes} "
                f"episodes, {self.eval_callback.train_wall():.0f} s, eval SPL {shown}",
                flush=True,
            )
        return True


class CurveCallback(ObjectSearchEvalCallback):
    """:class:`ObjectSearchEvalCallback` evaluating with :func:`evaluate_batch`, counting the training
    episodes, recording frames, episodes and training wall time (evaluations left out) per point,
    and stopping training after ``max_episodes`` episodes (0: never).

    Each point is also appended, as one JSON line, to ``curve.jsonl`` in ``log_path`` as soon as it
    is measured, so that a long run's curve can be read (or committed) while it grows; the file is
    started afresh with the callback, and rewritten with the restored points on a resume.

    For HIEM-class models a point also has ``"options"``: how the options ended, their lengths and
    how often they reached their sub-goal (:func:`~hiem_sb3.hiem.acting.option_summary`), ``"eval"``
    in the point's evaluation episodes and ``"train"`` in training since the previous point.

    :param eval_env: a VecEnv of ``len(episodes)`` sub-envs (or fewer: played in chunks)
    :param eval_freq: frames between evaluations (unless ``eval_freq_episodes``)
    :param episodes: the fixed curve episodes
    :param exploration_rate: evaluation epsilon (alpha 0, :func:`evaluation_alpha`)
    :param log_path: folder of ``evaluations.json`` and ``curve.jsonl``
    :param max_episodes: training episode budget (0: none)
    :param eval_freq_episodes: evaluate every this many finished training episodes instead (0: every
        ``eval_freq`` frames)
    """

    def __init__(
        self,
        eval_env: VecEnv,
        eval_freq: int,
        episodes: list[Episode],
        exploration_rate: float,
        log_path: Path,
        max_episodes: int = 0,
        eval_freq_episodes: int = 0,
    ) -> None:
        super().__init__(
            eval_env,
            eval_freq=eval_freq,
            episodes=episodes,
            log_path=log_path,
            deterministic=False,
            exploration_rate=exploration_rate,
            verbose=0,
        )
        self.max_episodes = int(max_episodes)
        self.eval_freq_episodes = int(eval_freq_episodes)
        self.n_episodes = 0
        self._last_eval_episodes = 0
        self.start = time.perf_counter()
        self.eval_wall = 0.0
        self.curve: list[dict[str, Any]] = []
        self.curve_path = Path(log_path) / CURVE_FILE
        # the training options' counts at the last point (OptionCounts.snapshot)
        self._train_options: tuple[np.ndarray, np.ndarray] | None = None
        self._write_curve_file()

    def _write_curve_file(self) -> None:
        """``curve.jsonl`` with the points so far (none at the start)."""
        self.curve_path.parent.mkdir(parents=True, exist_ok=True)
        self.curve_path.write_text("".join(json.dumps(_clean(point)) + "\n" for point in self.curve))

    def train_wall(self) -> float:
        """Seconds of training so far, evaluations left out."""
        return time.perf_counter() - self.start - self.eval_wall

    def out_of_episodes(self) -> bool:
        """Whether the training episode budget is spent."""
        return bool(self.max_episodes and self.n_episodes >= self.max_episodes)

    def extra_state(self, init: dict[str, Any] | None) -> dict[str, Any]:
        """What a checkpoint keeps of this callback beyond the evaluations (and the run's ``init``).

        :param init: the run's stage init record (kept with the checkpoint, for the result)
        """
        counts = _option_counts(self.model)
        options = None
        if counts is not None:
            last = self._train_options
            options = {
                "counts": counts.state(),
                "at_last_point": None if last is None else last[0].copy(),
                "head_at_last_point": None if last is None else last[1].copy(),
            }
        return {
            "curve": self.curve,
            "n_episodes": self.n_episodes,
            "last_eval_episodes": self._last_eval_episodes,
            "train_wall": self.train_wall(),
            "init": init,
            "options": options,
        }

    def set_extra_state(self, state: dict[str, Any], model: Any = None) -> dict[str, Any] | None:
        """Restore :meth:`extra_state` (and ``curve.jsonl``, to its points); returns the run's ``init`` record.

        :param state: from :meth:`extra_state`
        :param model: the checkpoint's model, whose option counts come back too (None: left alone)
        """
        self.curve = list(state["curve"])
        self.n_episodes = int(state["n_episodes"])
        self._last_eval_episodes = int(state.get("last_eval_episodes", 0))
        self.start, self.eval_wall = time.perf_counter() - float(state["train_wall"]), 0.0
        options, counts = state.get("options"), _option_counts(model)  # (an older checkpoint has no options)
        if options is not None and counts is not None:
            counts.set_state(options["counts"])
            at_last_point = options["at_last_point"]
            # a checkpoint from before the head's counts (OptionCounts.head) has none: they start at zero
            head = options.get("head_at_last_point")
            head = np.zeros((2, 2)) if head is None else np.asarray(head, dtype=np.float64)
            self._train_options = None if at_last_point is None else (upgrade_ends(at_last_point), head)
        self._write_curve_file()
        init: dict[str, Any] | None = state["init"]
        return init

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        if dones is not None:
            self.n_episodes += int(np.sum(dones))
        keep_going = super()._on_step()
        return keep_going and not self.out_of_episodes()

    def _should_evaluate(self) -> bool:
        if self.eval_freq_episodes > 0:
            return self.n_episodes - self._last_eval_episodes >= self.eval_freq_episodes
        return super()._should_evaluate()

    def _evaluate(self) -> dict[str, Any]:
        if self.eval_freq_episodes > 0:
            self._last_eval_episodes = self.n_episodes - self.n_episodes % self.eval_freq_episodes
        wall = self.train_wall()
        start = time.perf_counter()
        assert self.episodes is not None
        metrics = evaluate_batch(self.model, self.eval_env, self.episodes, False, self.exploration_rate)  # type: ignore[arg-type]
        self.eval_wall += time.perf_counter() - start
        point = {
            "timesteps": int(self.num_timesteps),
            "episodes": self.n_episodes,
            "wall_s": wall,
            "spl": metrics["spl"],
            "success_rate": metrics["success_rate"],
        }
        counts = _option_counts(self.model)
        if counts is not None:
            point["options"] = {"eval": metrics.get("options"), "train": counts.summary(since=self._train_options)}
            self._train_options = counts.snapshot()
        self.curve.append(point)
        with open(self.curve_path, "a") as f:
            f.write(json.dumps(_clean(point)) + "\n")
        return metrics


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


def method_folder(out: Path, key: str, seed: int) -> Path:
    """Where a (row, seed) run keeps ``model.zip`` and ``result.json``.

    :param out: the output folder
    :param key: the row
    :param seed: the seed
    """
    return out / "methods" / key / f"seed{seed}"


def rollout_frames(model: Any) -> int:
    """Env frames of one of the model's rollouts (all envs together): SB3 collects whole rollouts
    before it checks the frame budget, so a run trains a multiple of them.

    Off-policy models roll out ``train_freq`` steps (one step when ``train_freq`` counts episodes,
    whose rollouts have no fixed length), A2C ``n_steps``.

    :param model: an SB3-style model with its training env
    """
    train_freq = getattr(model, "train_freq", None)
    if train_freq is None:
        steps = int(getattr(model, "n_steps", 1))
    else:
        steps = train_freq.frequency if train_freq.unit == TrainFrequencyUnit.STEP else 1
    return int(model.n_envs) * steps


def trained_frames(model: Any, budget: int, start: int = 0) -> int:
    """The frames a run of ``budget`` frames ends at: from ``start``, whole rollouts until the budget
    is reached (:func:`rollout_frames`); ``start`` when it is past the budget already.

    :param model: the run's model
    :param budget: the frame budget
    :param start: the frames trained already (a resumed run's checkpoint)
    """
    rollout = rollout_frames(model)
    return start + max(0, -(-(budget - start) // rollout)) * rollout


def _rounded(budget: int, target: int) -> str:
    """The progress line's note on a budget rounded up to whole rollouts."""
    return "" if target == budget else f" (the budget {budget} rounded up to whole rollouts)"


def _option_counts(model: Any) -> OptionCounts | None:
    """Where a HIEM-class model counts its training options (None: another model)."""
    counts = getattr(model, "_options", None)
    return counts if isinstance(counts, OptionCounts) else None


def _hierarchy_stats(model: Any) -> dict[str, Any]:
    """Mean option length and intrinsic success rate of HIEM's last (up to 1,000) training options,
    and ``"options"``: the :func:`~hiem_sb3.hiem.acting.option_summary` of all its training options."""
    lengths, successes = getattr(model, "_option_lengths", None), getattr(model, "_option_successes", None)
    if not lengths:
        return {}
    counts = _option_counts(model)
    return {
        "option_length_mean": float(np.mean(lengths)),
        "intrinsic_success_rate": float(np.mean(successes)) if successes else None,
        "n_options": len(lengths),
        **({} if counts is None else {"options": counts.summary()}),
    }


def _init_from_stage(model: Any, spec: MethodSpec, out: Path, seed: int) -> dict[str, Any]:
    """Copy ``spec.init_parts`` of the stage ``spec.init_from`` (same seed) into ``model``.

    :param model: the row's new model
    :param spec: the row
    :param out: the output folder
    :param seed: the seed (the stage's run of the same seed)
    :return: the stage, the parts, the frozen ones and the parts' fingerprints in the source and
        right after the copy (the result's ``init``)
    """
    assert spec.init_from is not None
    source = method_folder(out, spec.init_from, seed) / "model.zip"
    if not source.exists():
        raise FileNotFoundError(f"{spec.label} starts from {spec.init_from!r}, seed {seed}: no {source}")
    model.init_from(source, parts=spec.init_parts, freeze=spec.freeze, optimizer_state=spec.init_optimizer)
    src = type(model).load(source, device="cpu")
    return {
        "from": spec.init_from,
        "parts": list(spec.init_parts),
        "optimizer_state": spec.init_optimizer,
        "frozen": list(model.frozen_parts),
        "source": {p: part_fingerprint(src, p) for p in spec.init_parts},
        "start": {p: part_fingerprint(model, p) for p in spec.init_parts},
    }


def run_method(
    key: str,
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int = 0,
    overwrite: bool = False,
    seed: int | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Train (if learned), checkpoint and evaluate one (row, seed); skip it when its result exists.

    A row with ``init_from`` starts from that stage's ``model.zip`` of the same seed
    (``init_parts`` copied, ``freeze`` frozen); the fingerprints of the copied parts, in the
    source and right after the copy, go into the result (``init``).

    :param key: the row's key in ``settings.methods``
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo the run even if its result exists
    :param seed: the seed (None: the first of ``settings.seeds``)
    :param resume: continue from the run's last checkpoint, if it has one (else it starts afresh)
    :return: the run's result (also written to ``methods/<key>/seed<seed>/result.json``)
    """
    spec = apply_recipe(settings).methods[key]  # (the command line applied it already: a no-op then)
    seed = settings.seeds[0] if seed is None else int(seed)
    folder = method_folder(out, key, seed)
    result_path = folder / "result.json"
    if result_path.exists() and not overwrite:
        print(f"{spec.label}, seed {seed}: result exists ({result_path}), skipped", flush=True)
        return dict(json.loads(result_path.read_text()), skipped=True)
    folder.mkdir(parents=True, exist_ok=True)
    if not spec.timesteps:
        print(f"{spec.label}: evaluating", flush=True)
    np.random.seed(seed)  # SB3's and HIEM's epsilon-greedy draw from numpy's global generator
    perception = make_env(settings, "hiem", True) if spec.perception else None
    figure = (key in FIGURE_METHODS or spec.kind == "oracle") and seed == settings.seeds[0]
    # one env for the untrained rows (they read its pose) and the Fig. 3 rollout
    single = perception
    if single is None and (figure or not spec.timesteps):
        single = make_env(settings, spec.kind)
    closing: list[Any] = [single] if single is not None else []
    curve: list[dict[str, Any]] = []
    train_wall, n_train_episodes, init, stats = 0.0, 0, None, {}
    if not spec.timesteps:
        model = build_model(spec, settings, single, seed)
        evaluator = None
    else:
        train_env = make_vec(settings, spec, settings.n_envs, seed, perception)
        closing.append(train_env)
        model = build_model(spec, settings, train_env, seed)
        checkpoint = latest_checkpoint(folder) if resume else None
        if checkpoint is None:
            shutil.rmtree(folder / CHECKPOINTS, ignore_errors=True)  # a fresh run's checkpoints only
        if checkpoint is None and spec.init_from is not None:
            init = _init_from_stage(model, spec, out, seed)
        # the curves' and the final evaluations (the latter in chunks of n_curve_episodes)
        evaluator = make_vec(settings, spec, min(settings.n_curve_episodes, len(episodes)), seed + 10_000, perception)
        closing.append(evaluator)
        eval_cb = CurveCallback(
            evaluator,
            settings.eval_freq,
            episodes[: settings.n_curve_episodes],
            settings.eval_epsilon,
            folder,
            max_episodes=spec.episodes,
            eval_freq_episodes=settings.eval_freq_episodes,
        )
        start_frames = 0
        if checkpoint is not None:
            # the checkpoint's model replaces the one built (its stage init included): free that one first
            cls, device = type(model), model.device
            del model
            model = cls.load(checkpoint / "model.zip", env=train_env, device=device)
            start_frames = restore_checkpoint(model, train_env, eval_cb, checkpoint, who="hiem-reproduce")
            init = eval_cb.set_extra_state(checkpoint_extra(checkpoint), model)
            print(f"{spec.label}, seed {seed}: resumed at {start_frames} frames ({checkpoint})", flush=True)
        target = trained_frames(model, spec.timesteps, start_frames)
        budget = f"{spec.episodes} episodes (at most {target} frames)" if spec.episodes else f"{target} frames"
        print(f"{spec.label}, seed {seed}: training {budget}{_rounded(spec.timesteps, target)}", flush=True)
        progress = ProgressCallback(f"{spec.label}, seed {seed}", target, settings.progress_freq, eval_cb, start_frames)
        callbacks: list[BaseCallback] = [eval_cb, progress]
        if settings.checkpoint_freq > 0:
            callbacks.append(
                ResumableCheckpointCallback(
                    folder / CHECKPOINTS,
                    settings.checkpoint_freq,
                    train_env,
                    eval_cb,
                    save_replay_buffer=True,
                    keep=1,  # latest.json moves only once the new one is complete
                    start=start_frames,
                    extra_state=lambda: eval_cb.extra_state(init),
                )
            )
        if target > start_frames and not eval_cb.out_of_episodes():
            model.learn(
                target - start_frames,
                callback=CallbackList(callbacks),
                reset_num_timesteps=start_frames == 0,
            )
        train_wall, n_train_episodes, curve = eval_cb.train_wall(), eval_cb.n_episodes, eval_cb.curve
        stats = _hierarchy_stats(model)
        model.save(folder / "model")
    start = time.perf_counter()
    protocols: dict[str, Any] = {}
    for name, (deterministic, epsilon) in PROTOCOLS.items():
        eps = settings.eval_epsilon if epsilon is None else epsilon
        np.random.seed(seed)
        if evaluator is None:  # Oracle, Random: one env (they read its pose)
            assert single is not None
            metrics: dict[str, Any] = evaluate(
                model, single, episodes=episodes, deterministic=deterministic, exploration_rate=eps
            )
        else:
            metrics = evaluate_batch(model, evaluator, episodes, deterministic, eps)
        protocols[name] = metrics
    eval_wall = time.perf_counter() - start
    trajectory = None
    if figure:
        assert single is not None
        with exploration(model, settings.eval_epsilon), evaluation_alpha(model):
            trajectory = dict(rollout(model, single, episodes[figure_index]), episode=figure_index)
    table = protocols[next(iter(PROTOCOLS))]
    result = _clean(
        {
            "key": key,
            "label": spec.label,
            "kind": spec.kind,
            "seed": seed,
            "row": spec.row,
            "perception": "predicted" if spec.perception else "ground truth",
            "timesteps": int(getattr(model, "num_timesteps", 0)) if spec.timesteps else 0,
            "train_episodes": n_train_episodes,
            "train_wall_s": train_wall,
            "eval_wall_s": eval_wall,
            "metrics": {k: table[k] for k in (*METRIC_KEYS, "n_episodes", "per_target")},
            "protocols": {
                n: {k: m[k] for k in (*METRIC_KEYS, "n_episodes", "options") if k in m} for n, m in protocols.items()
            },
            "hierarchy": stats,
            "init": init,
            "episodes": table["episodes"],
            "curve": curve,
            "trajectory": trajectory,
        }
    )
    result_path.write_text(json.dumps(result, indent=1) + "\n")
    shutil.rmtree(folder / CHECKPOINTS, ignore_errors=True)  # a finished run is not resumed: free the disk
    m = result["metrics"]
    print(
        f"{spec.label}, seed {seed}: SR {m['success_rate']:.2f}, SPL {m['spl']:.3f}, train {train_wall:.0f} s, "
        f"eval {eval_wall:.0f} s",
        flush=True,
    )
    for env in closing:
        env.close()
    return result


def with_stages(keys: Sequence[str], settings: Settings) -> list[str]:
    """``keys`` with the stages they start from (``init_from``, recursively), in the settings' order.

    :param keys: the rows asked for
    :param settings: the run's settings
    """
    wanted: set[str] = set()
    for key in keys:
        while key is not None and key not in wanted:
            wanted.add(key)
            key = settings.methods[key].init_from  # type: ignore[assignment]
    return [k for k in settings.methods if k in wanted]


def saved_runs(out: Path, key: str) -> list[dict[str, Any]]:
    """Every saved (row, seed) result of ``key`` in ``out``, any seed, ordered by seed.

    :param out: the output folder
    :param key: the row
    """
    folder = out / "methods" / key
    found = [json.loads(p.read_text()) for p in folder.glob("seed*/result.json")] if folder.exists() else []
    return sorted(found, key=lambda r: r["seed"])
