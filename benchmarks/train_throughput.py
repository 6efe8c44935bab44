"""Training throughput on ObjectSearch-v0: the shared vector env and batched HIEM (issue 10's bars).

Everything is measured in this one run, on the same machine, as ratios against baselines
measured alongside (the machine may be shared: only the ratios are meaningful):

``env`` part
  - building ``gym.make_vec("ObjectSearch-v0", 256)`` against one ``gym.make`` env: wall time
    and resident memory, each in a fresh process, with a warm disk cache (bar: <= 1.5x both);
  - stepping the native vector env of 64 with random actions against a ``SyncVectorEnv`` of 64
    single envs sharing the warm disk cache (bar: >= 5x).

``train`` part (hidden 128, batch 64, at replay ratios 0.64, 1 and 2; see
:mod:`hiem_sb3.common.replay_ratio`)
  - HIEM with one env at the authors' settings (a batch of 64 every 100 frames, ratio 0.64);
  - HIEM through :func:`hiem_sb3.make_vec_env` (with the per-pose pooled keys) at each ``--n-envs``
    (ratio 0.64), then at the best N at every ratio;
  - SB3's DQN with :class:`hiem_sb3.HIEMTrunkExtractor` (one frame, no history) on the same vector
    env, same N and replay ratio;
  - HIEM at the best N with ``concurrent_learner=True`` (the gradient steps in a second process,
    :mod:`hiem_sb3.common.concurrent`), at every ratio.

Frames/s are env frames per second of one ``learn`` call, from the end of its warm-up
(``learning_starts`` plus two update periods) to its return; each row is the median of
``--repeats`` runs of a fresh model (3; every run is in the JSON). The best N is that of the
fastest HIEM row at ratio 0.64. Bars at ratio 0.64: HIEM (best N) >= 10x one-env HIEM, >= 1.0x DQN.

``paper`` part (issue 22): the reproduction's own models (``hiem-reproduce --budget paper --recipe
paper``: 64 envs, replay 10,000, a batch of 64 per network every 100 frames) for each stage of
``--stages`` (the proxy stage and h-DQN train the high level and the proxy; the HIEM stage the high
level with its termination head and Q_l^e, the proxy frozen), serially and with the concurrent
learner, by today's code (:data:`hiem_sb3.hiem.fused.ENABLED`: the hand-written gradient step and
acting) and, with ``--before``, by the code before it (``ENABLED = False``: autograd on
``compute_losses``, the networks called as modules). Each model first fills its replay ring, then
the models run ``--chunks`` chunks of ``--periods`` update periods each in turn, so that a change of
the machine's load falls on all of them alike. Each row gives the frames/s of the wall clock, the
CPU time of the acting process per 64-env step and, with the concurrent learner, of the learner
per update, the frames/s that two free cores would give (the slower of the two processes), and the
hours of the authors' budget at that rate (100k proxy + 200k h-DQN + 300k HIEM episodes of
``--episode-frames`` frames, 400 by default; the runs' mean episode length is printed beside).

``dqn`` part (issue 22): the paper budget's DQN row (SB3's DQN on :class:`hiem_sb3.HIEMTrunkExtractor`,
a 4-frame history, the authors' replay) on the env's per-pose pooled maps, as the reproduction
trains it, against the same model pooling the raw maps in every forward (before): warm-up chunks
untimed, then ``--chunks`` chunks of ``--frames`` frames each, the two interleaved.

``update`` part: one gradient step of the HIEM stage on the same batches, by hand and by autograd
(the two interleaved batch by batch), and the optimiser's clip and step; then the step's matrix
products alone, back to back: their CPU time, GFLOP/s and the frames/s they bound the learner to
on this machine (one update per 100 frames at the authors' ratio). The bound depends on the CPU's
vector units far more than on the code: see benchmarks/README.md.

    python benchmarks/train_throughput.py [--part all|env|train|paper|dqn|update] [--frames 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

import hiem_envs  # noqa: F401  (registers ObjectSearch-v0)
from hiem_sb3 import HIEM, HIEMTrunkExtractor, make_vec_env
from hiem_sb3.common.replay_ratio import AUTHORS_REPLAY_RATIO, replay_ratio, replay_ratio_kwargs


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _build_child(n_envs: int, scene: str, resolution: int | None) -> None:
    """(In a fresh process) build one env or a vector env and print seconds and memory as JSON."""
    kwargs: dict[str, Any] = {"scene": scene, "cache": "disk"}
    if resolution is not None:
        kwargs["resolution"] = resolution
    before = _rss_mib()
    start = time.perf_counter()
    if n_envs == 0:
        env: Any = gym.make("ObjectSearch-v0", **kwargs)
        env.reset(seed=0)
    else:
        env = gym.make_vec("ObjectSearch-v0", n_envs, vectorization_mode="vector_entry_point", **kwargs)
        env.reset(seed=0)
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"seconds": seconds, "memory_mib": peak - before, "rss_mib": _rss_mib() - before}))
    env.close()


def build_cost(n_envs: int, args: argparse.Namespace) -> dict[str, float]:
    """Build time and memory of one env (``n_envs=0``) or a vector env, in a fresh process."""
    cmd = [sys.executable, __file__, "--_build", str(n_envs), "--scene", args.scene]
    if args.resolution is not None:
        cmd += ["--resolution", str(args.resolution)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def env_kwargs(args: argparse.Namespace, **extra: Any) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"scene": args.scene, "cache": "disk", **extra}
    if args.resolution is not None:
        kwargs["resolution"] = args.resolution
    return kwargs


def step_rate(env: gym.vector.VectorEnv, steps: int) -> float:
    """Env frames per second of random actions."""
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(6, size=(steps, env.num_envs))
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps * env.num_envs / (time.perf_counter() - start)


def env_part(args: argparse.Namespace, results: dict[str, Any]) -> None:
    build_cost(0, args)  # warms the disk cache
    one, many = build_cost(0, args), build_cost(256, args)
    results["build"] = {"one_env": one, "vector_256": many}
    print(
        f"build: one env {one['seconds']:.2f} s, {one['memory_mib']:.0f} MiB; vector env of 256 "
        f"{many['seconds']:.2f} s, {many['memory_mib']:.0f} MiB -> time x{many['seconds'] / one['seconds']:.2f}, "
        f"memory x{many['memory_mib'] / one['memory_mib']:.2f} (bar <= 1.5 both)",
        flush=True,
    )
    n = args.sync_envs
    native = gym.make_vec("ObjectSearch-v0", n, vectorization_mode="vector_entry_point", **env_kwargs(args))
    start = time.perf_counter()
    sync = gym.make_vec("ObjectSearch-v0", n, vectorization_mode="sync", **env_kwargs(args))
    sync_build = time.perf_counter() - start
    native_fps, sync_fps = step_rate(native, args.env_steps), step_rate(sync, max(args.env_steps // 10, 20))
    results["step"] = {"n_envs": n, "native_fps": native_fps, "sync_fps": sync_fps, "sync_build_s": sync_build}
    print(
        f"step, {n} envs: native {native_fps:,.0f} frames/s, SyncVectorEnv {sync_fps:,.0f} frames/s "
        f"-> x{native_fps / sync_fps:.1f} (bar >= 5); the SyncVectorEnv took {sync_build:.0f} s to build",
        flush=True,
    )
    native.close()
    sync.close()


def trunk_kwargs(hidden: int) -> dict[str, Any]:
    return {
        "features_extractor_class": HIEMTrunkExtractor,
        "features_extractor_kwargs": {"hidden": hidden},
        "net_arch": [],
    }


class Stopwatch(BaseCallback):
    """Notes the time and the frame count at the first step at or past ``warmup`` frames.

    :param warmup: frames before the timing starts
    """

    def __init__(self, warmup: int) -> None:
        super().__init__()
        self.warmup = warmup
        self.start: tuple[float, int] | None = None

    def _on_step(self) -> bool:
        if self.start is None and self.num_timesteps >= self.warmup:
            self.start = (time.perf_counter(), self.num_timesteps)
        return True


def learn_rate(model: BaseAlgorithm, frames: int) -> float:
    """Env frames per second of one ``learn`` call from the end of its warm-up (``learning_starts``
    plus two update periods) to its return (a concurrent learner's last updates included)."""
    warmup = model.learning_starts + 2 * model.n_envs * model.train_freq.frequency  # type: ignore[attr-defined]
    watch = Stopwatch(warmup)
    model.learn(warmup + frames, callback=watch)
    end = time.perf_counter()
    assert watch.start is not None
    start, start_frames = watch.start
    return (model.num_timesteps - start_frames) / (end - start)


def train_part(args: argparse.Namespace, results: dict[str, Any]) -> None:
    hidden, batch = args.hidden, args.batch_size
    common = {"learning_starts": args.learning_starts, "seed": 0}

    def hiem(env: Any, n_envs: int, knobs: dict[str, Any], concurrent: bool = False) -> HIEM:
        buffer = args.buffer_size  # in all, as DQN's (SB3's): the same total replay
        return HIEM(
            "CnnPolicy",
            env,
            policy_kwargs={"net_arch": hidden},
            buffer_size=buffer,
            concurrent_learner=concurrent,
            **knobs,
            **common,
        )

    rows: list[dict[str, Any]] = []

    def record(name: str, n_envs: int, ratio: float, make: Any, knobs: dict[str, Any], frames: int) -> float:
        """Time ``args.repeats`` fresh models from ``make()``; record and return the median frames/s."""
        rates = []
        for _ in range(args.repeats):
            model = make()
            rates.append(learn_rate(model, frames))
            del model
        fps = float(np.median(rates))
        row = {"method": name, "n_envs": n_envs, "replay_ratio": ratio, "frames_per_s": fps, "runs": rates, **knobs}
        rows.append(row)
        print(json.dumps(row), flush=True)
        return fps

    # one env, the authors' settings: a batch of 64 every 100 frames
    knobs = replay_ratio_kwargs(AUTHORS_REPLAY_RATIO, 1, batch)
    single = gym.make("ObjectSearch-v0", **env_kwargs(args))
    record("HIEM, one env", 1, AUTHORS_REPLAY_RATIO, partial(hiem, single, 1, knobs), knobs, args.single_frames)
    single.close()

    methods = [("HIEM, make_vec_env", False)] + ([("HIEM, make_vec_env, concurrent learner", True)] * args.concurrent)
    envs: dict[int, Any] = {}
    best_n, best_fps = 0, 0.0
    for n in args.n_envs:
        envs[n] = make_vec_env("ObjectSearch-v0", n_envs=n, seed=0, env_kwargs=env_kwargs(args, pooled_resolution=10))
        knobs = replay_ratio_kwargs(AUTHORS_REPLAY_RATIO, n, batch)
        for name, concurrent in methods:
            make = partial(hiem, envs[n], n, knobs, concurrent)
            fps = record(name, n, AUTHORS_REPLAY_RATIO, make, knobs, args.frames)
            if fps > best_fps:
                best_n, best_fps = n, fps
    env = envs[best_n]
    for n in list(envs):
        if n != best_n:
            envs.pop(n).close()
    # one update cadence for every ratio (the one that gives 0.64 exactly): only the gradient steps change
    cadence = replay_ratio_kwargs(AUTHORS_REPLAY_RATIO, best_n, batch)["train_freq"]
    for ratio in args.ratios:
        knobs = replay_ratio_kwargs(ratio, best_n, batch, train_freq=cadence)
        assert abs(replay_ratio(batch, knobs["gradient_steps"], knobs["train_freq"], best_n) - ratio) < 1e-9
        if ratio != AUTHORS_REPLAY_RATIO:
            for name, concurrent in methods:
                record(name, best_n, ratio, partial(hiem, env, best_n, knobs, concurrent), knobs, args.frames)
        dqn = partial(
            DQN,
            "MultiInputPolicy",
            env,
            policy_kwargs=trunk_kwargs(hidden),
            buffer_size=args.buffer_size,
            **knobs,
            **common,
        )
        record("DQN + HIEM trunk", best_n, ratio, dqn, knobs, args.frames)
    env.close()
    results["train"] = rows

    one = rows[0]["frames_per_s"]
    print("\n| method | N | replay ratio | frames/s | x one-env HIEM | x DQN |")
    print("| --- | --- | --- | --- | --- | --- |")
    for row in rows:
        same = [r for r in rows if r["replay_ratio"] == row["replay_ratio"] and r["n_envs"] == row["n_envs"]]
        dqn_rows = [r for r in same if r["method"].startswith("DQN")]
        vs_dqn = f"{row['frames_per_s'] / dqn_rows[0]['frames_per_s']:.2f}" if dqn_rows else ""
        print(
            f"| {row['method']} | {row['n_envs']} | {row['replay_ratio']:g} | {row['frames_per_s']:,.0f} | "
            f"{row['frames_per_s'] / one:.1f} | {vs_dqn} |"
        )


#: the paper budget's stages: row of hiem_sb3.reproduce.settings.PAPER -> its episodes (the authors')
PAPER_STAGES = {"proxy": 100_000, "h-dqn": 200_000, "hiem": 300_000}


def paper_model(stage: str, learner: str, env: Any) -> Any:
    """The reproduction's model of a stage (``--budget paper --recipe paper``), untrained; the
    HIEM stage's proxy frozen as it is when the stage starts from h-DQN."""
    from dataclasses import replace

    from hiem_sb3.reproduce.building import build_model
    from hiem_sb3.reproduce.settings import PAPER, apply_recipe

    settings = apply_recipe(replace(PAPER, recipe="paper", concurrent_learner=learner == "concurrent"))
    spec = settings.methods[stage]
    model = build_model(spec, settings, env, seed=0)
    if spec.freeze:
        model.init_from(model, parts=(), freeze=spec.freeze)
    return model


def paper_env(stage: str) -> Any:
    from hiem_sb3.reproduce.building import make_vec
    from hiem_sb3.reproduce.settings import PAPER

    return make_vec(PAPER, PAPER.methods[stage], PAPER.n_envs, seed=0)


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LearnerClock(BaseCallback):
    """At the end of ``learn``, before its learner process ends: that process's CPU seconds (the
    last request, sent at the last update period's end, is hardly begun then: it is not counted)."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        learner = getattr(self.model, "_learner", None)
        process = getattr(learner, "_process", None)
        if process is not None and process.pid is not None:
            self.seconds += _cpu_seconds(process.pid)


class PaperRun:
    """One (stage, path, learner) model and its timed chunks."""

    def __init__(self, stage: str, by_hand: bool, learner: str) -> None:
        from hiem_sb3.hiem import fused

        # "concurrent:acting" / "concurrent:learner": the maps always scaled there (else: as measured)
        self.learner, _, self.scale_maps = learner.partition(":")
        if self.learner not in ("serial", "concurrent") or self.scale_maps not in ("", "auto", "acting", "learner"):
            raise SystemExit(f"unknown learner {learner!r}; valid: serial, concurrent[:auto|:acting|:learner]")
        self.stage, self.by_hand, self.name = stage, by_hand, learner
        fused.ENABLED = by_hand
        self.env = paper_env(stage)
        self.model = paper_model(stage, self.learner, self.env)
        self.period = self.model.n_envs * self.model.train_freq.frequency  # type: ignore[attr-defined]
        # past learning_starts and once round the replay ring (its pages touched, as in a long run)
        ring = 2 * self.model.replay_buffer.buffer_size * self.model.n_envs
        warmup = self.model.learning_starts + ring
        self.model.learn(warmup + (-warmup) % self.period)
        self.wall = self.cpu = self.learner_cpu = 0.0
        self.frames = self.updates = self.learner_updates = 0

    def chunk(self, periods: int) -> None:
        from hiem_sb3.common import concurrent
        from hiem_sb3.hiem import fused

        fused.ENABLED = self.by_hand
        concurrent.SCALE_MAPS = self.scale_maps or "auto"
        clock = LearnerClock()
        updates = self.model._n_updates
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        self.model.learn(periods * self.period, callback=clock, reset_num_timesteps=False)
        self.wall += time.perf_counter() - start_wall
        self.cpu += time.process_time() - start_cpu
        self.learner_cpu += clock.seconds
        self.frames += periods * self.period
        self.updates += self.model._n_updates - updates
        if self.learner == "concurrent":  # the learner's clock stopped before the last request
            self.learner_updates += self.model._n_updates - updates - self.model.gradient_steps

    def row(self, episode_frames: float) -> dict[str, Any]:
        steps = self.frames / self.model.n_envs
        fps = self.frames / self.wall
        acting_ms = self.cpu / steps * 1e3
        row: dict[str, Any] = {
            "stage": self.stage,
            "path": "by hand" if self.by_hand else "before",
            "learner": self.name,
            "frames_per_s": fps,
            "acting_ms_per_step": acting_ms,
        }
        updates_per_step = self.updates / steps
        if self.learner == "concurrent":
            update_ms = self.learner_cpu / max(self.learner_updates, 1) * 1e3
            row["learner_ms_per_update"] = update_ms
            row["two_core_frames_per_s"] = self.model.n_envs / max(acting_ms, update_ms * updates_per_step) * 1e3
        else:
            row["two_core_frames_per_s"] = self.model.n_envs / acting_ms * 1e3
        lengths = [info["l"] for info in self.model.ep_info_buffer or ()]
        row["mean_episode_frames"] = float(np.mean(lengths)) if lengths else None
        row["stage_hours"] = PAPER_STAGES[self.stage] * episode_frames / fps / 3600
        return row

    def close(self) -> None:
        self.env.close()


def paper_part(args: argparse.Namespace, results: dict[str, Any]) -> None:
    unknown = set(args.stages) - set(PAPER_STAGES)
    if unknown:
        raise SystemExit(f"unknown --stages {sorted(unknown)}; valid: {', '.join(PAPER_STAGES)}")
    paths = [True, False] if args.before else [True]
    rows = []
    for stage in args.stages:
        runs = [PaperRun(stage, by_hand, learner) for by_hand in paths for learner in args.learners]
        for k in range(args.chunks):
            for run in runs if k % 2 == 0 else runs[::-1]:
                run.chunk(args.periods)
        for run in runs:
            rows.append(run.row(args.episode_frames))
            print(json.dumps(rows[-1]), flush=True)
            run.close()
    results["paper"] = {"rows": rows, "load": os.getloadavg(), "episode_frames": args.episode_frames}
    print(f"\nload average {', '.join(f'{v:.2f}' for v in os.getloadavg())} (2 cores; other jobs count)")
    print(
        "| stage | code | learner | frames/s | acting ms CPU / 64-env step | learner ms CPU / update "
        "| 2 free cores: frames/s | stage hours at the frames/s | mean episode |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for row in rows:
        update = f"{row['learner_ms_per_update']:.2f}" if "learner_ms_per_update" in row else ""
        mean = f"{row['mean_episode_frames']:.0f}" if row["mean_episode_frames"] else ""
        print(
            f"| {row['stage']} | {row['path']} | {row['learner']} | {row['frames_per_s']:,.0f} | "
            f"{row['acting_ms_per_step']:.2f} | {update} | {row['two_core_frames_per_s']:,.0f} | "
            f"{row['stage_hours']:.1f} | {mean} |"
        )
    budget_frames = {stage: episodes * args.episode_frames for stage, episodes in PAPER_STAGES.items()}
    for path in ("by hand", "before"):
        for learner in args.learners:
            rates = {r["stage"]: r["frames_per_s"] for r in rows if r["path"] == path and r["learner"] == learner}
            if not rates:
                continue
            fallback = rates.get("hiem", next(iter(rates.values())))
            hours = sum(frames / rates.get(stage, fallback) for stage, frames in budget_frames.items()) / 3600
            measured = ", ".join(sorted(rates))
            print(
                f"authors' budget ({sum(PAPER_STAGES.values()):,} episodes x {args.episode_frames:.0f} frames), "
                f"{path}, {learner}: {hours:.0f} hours of training at the measured rates ({measured}; "
                "the HIEM stage's for the others)"
            )


def update_products(model: Any, batch: Any) -> tuple[list[tuple[int, int, int]], float]:
    """The matrix products of one hand-written gradient step: the ``(n, k, m)`` of each
    :func:`~hiem_sb3.hiem.fused.linear` call, and the multiply-adds of the three label-map
    reductions (the online and target 1x1 convolutions and the former's gradient).

    :param model: the HIEM stage's model
    :param batch: one of its replay batches
    """
    from hiem_sb3.hiem import fused

    shapes: list[tuple[int, int, int]] = []
    original = fused.linear

    def counting(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None = None, relu: bool = False) -> th.Tensor:
        shapes.append((x.shape[0], x.shape[1], weight.shape[0]))
        return original(x, weight, bias, relu)

    fused.linear = counting  # type: ignore[assignment]
    try:
        model._gradient_steps(iter([batch]))
    finally:
        fused.linear = original  # type: ignore[assignment]
    seg = batch.seg
    reductions = 3.0 * seg.shape[0] * (seg.shape[1] + 1) * seg[0, 0].numel()
    return shapes, reductions


def products_floor_ms(shapes: list[tuple[int, int, int]], repeats: int) -> float:
    """CPU ms of the products alone, each shape timed back to back through ``fused.linear`` (its
    dispatch: oneDNN or ``addmm``), the fastest of ``repeats`` rounds: what a step with no other cost would take.

    :param shapes: ``(n, k, m)`` of each product of one step
    :param repeats: rounds
    """
    from hiem_sb3.hiem import fused

    generator = th.Generator().manual_seed(0)
    operands = [
        (th.rand(n, k, generator=generator), th.rand(m, k, generator=generator), th.rand(m)) for n, k, m in shapes
    ]
    best = float("inf")
    for _ in range(repeats):
        start = time.process_time()
        for _ in range(10):
            for x, w, b in operands:
                fused.linear(x, w, b)
        best = min(best, (time.process_time() - start) / 10 * 1e3)
    return best


def update_part(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """One gradient step of the HIEM stage by hand and by autograd on the same batches, interleaved;
    then its products alone, which bound the learner's rate on this machine."""
    from hiem_sb3.hiem import fused

    env = paper_env("hiem")
    model = paper_model("hiem", "serial", env)
    model.learn(model.learning_starts + 2 * model.n_envs * model.train_freq.frequency)  # type: ignore[attr-defined]
    np.random.seed(0)
    raws = [model.replay_buffer.raw_sample(model.batch_size) for _ in range(16)]
    times: dict[bool, list[float]] = {True: [], False: []}
    for k in range(args.repeats * 4):
        for hand in (True, False) if k % 2 == 0 else (False, True):
            fused.ENABLED = hand
            total = 0.0
            for raw in raws:
                batch = model.replay_buffer.samples_from_raw(raw)
                start = time.process_time()
                model._gradient_steps(iter([batch]))
                total += time.process_time() - start
            times[hand].append(total / len(raws) * 1e3)
    fused.ENABLED = True
    by_hand, before = float(np.median(times[True])), float(np.median(times[False]))
    shapes, reductions = update_products(model, model.replay_buffer.samples_from_raw(raws[0]))
    floor = products_floor_ms(shapes, args.repeats * 4)
    flops = 2.0 * (sum(n * k * m for n, k, m in shapes) + reductions)
    # at the authors' ratio one update (a batch of 64 for each learning network) comes every 100 frames
    frames_per_update = model.batch_size / AUTHORS_REPLAY_RATIO
    results["update"] = {
        "by_hand_ms": by_hand,
        "autograd_ms": before,
        "products": len(shapes),
        "mflop": flops / 1e6,
        "products_ms": floor,
        "gflops_products": flops / floor / 1e6,
        "learner_bound_fps": frames_per_update / floor * 1e3,
        "load": os.getloadavg(),
    }
    print(
        f"HIEM stage update (gradient step, clip, RMSprop; batch {model.batch_size}): by hand {by_hand:.2f} ms CPU, "
        f"autograd {before:.2f} ms CPU -> x{before / by_hand:.2f}; load {os.getloadavg()[0]:.2f}"
    )
    print(
        f"  its {len(shapes)} products, {flops / 1e6:.0f} MFLOP: {floor:.2f} ms CPU alone ({flops / floor / 1e6:.0f} "
        f"GFLOP/s), {100 * floor / by_hand:.0f}% of the step; a learner doing nothing else bounds training at "
        f"{frames_per_update / floor * 1e3:,.0f} frames/s (one update per {frames_per_update:.0f} frames)"
    )
    env.close()


def dqn_part(args: argparse.Namespace, results: dict[str, Any]) -> None:
    from dataclasses import replace

    from hiem_sb3.reproduce.building import MAP_RESOLUTION, VecHistory, build_model
    from hiem_sb3.reproduce.settings import PAPER, apply_recipe

    settings = apply_recipe(replace(PAPER, recipe="paper"))
    spec = settings.methods["dqn"]
    kwargs = {"scene": settings.scene, "resolution": settings.resolution, "cache": "disk"}
    models = {}
    for name, extra in (("raw maps (before)", {}), ("pooled maps", {"pooled_resolution": MAP_RESOLUTION})):
        venv = VecHistory(
            make_vec_env("ObjectSearch-v0", n_envs=settings.n_envs, seed=0, env_kwargs={**kwargs, **extra})
        )
        model = build_model(spec, settings, venv, seed=0)
        model.learn(model.learning_starts + 2 * args.frames // 10)  # replay filled past learning_starts
        models[name] = model
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.chunks):
        for name, model in models.items():
            start, frames = time.perf_counter(), model.num_timesteps
            model.learn(args.frames, reset_num_timesteps=False)
            rates[name].append((model.num_timesteps - frames) / (time.perf_counter() - start))
    before = float(np.median(rates["raw maps (before)"]))
    rows = [{"input": name, "frames_per_s": float(np.median(r)), "runs": r} for name, r in rates.items()]
    results["dqn"] = rows
    print("\n| DQN row (paper budget) | frames/s (median) | x before |")
    print("| --- | ---: | ---: |")
    for row in rows:
        print(f"| {row['input']} | {row['frames_per_s']:,.0f} | {row['frames_per_s'] / before:.2f} |")
    for model in models.values():
        model.get_env().close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=("all", "env", "train", "paper", "dqn", "update"), default="all")
    parser.add_argument("--scene", default="apartment")
    parser.add_argument("--resolution", type=int, default=None, help="image side (default: the env's)")
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument(
        "--buffer-size", type=int, default=10_000, help="replay transitions in all (the authors' 10,000)"
    )
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--frames", type=int, default=20_000, help="timed frames per vector-env run")
    parser.add_argument("--single-frames", type=int, default=2_000, help="timed frames of the one-env run")
    parser.add_argument("--n-envs", type=lambda s: [int(v) for v in s.split(",")], default=[16, 64, 256])
    parser.add_argument("--ratios", type=lambda s: [float(v) for v in s.split(",")], default=[0.64, 1.0, 2.0])
    parser.add_argument("--sync-envs", type=int, default=64, help="N of the step comparison")
    parser.add_argument("--env-steps", type=int, default=2_000, help="vector steps of the native env")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per row (the table gives the median)")
    parser.add_argument(
        "--no-concurrent",
        dest="concurrent",
        action="store_false",
        help="leave out HIEM with concurrent_learner=True (the learner in a second process)",
    )
    parser.add_argument(
        "--stages",
        type=lambda v: v.split(","),
        default=["hiem"],
        help="paper part: stages, of " + ",".join(PAPER_STAGES),
    )
    parser.add_argument(
        "--learners",
        type=lambda v: v.split(","),
        default=["serial", "concurrent"],
        help="paper part: serial, concurrent (maps scaled where measured best), concurrent:acting, concurrent:learner",
    )
    parser.add_argument("--before", action="store_true", help="paper part: also the code before issue 22's")
    parser.add_argument("--chunks", type=int, default=6, help="paper part: timed chunks per model")
    parser.add_argument("--periods", type=int, default=12, help="paper part: update periods per chunk")
    parser.add_argument(
        "--episode-frames", type=float, default=400.0, help="paper part: frames per episode of the projection"
    )
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    parser.add_argument("--_build", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._build is not None:
        _build_child(args._build, args.scene, args.resolution)
        return
    th.set_num_threads(args.threads)
    results: dict[str, Any] = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "torch_threads": th.get_num_threads(),
        "args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
    }
    print(f"machine: {results['machine']}, torch threads {th.get_num_threads()}, load {os.getloadavg()[0]:.1f}")
    if args.part in ("all", "env"):
        env_part(args, results)
    if args.part in ("all", "train"):
        train_part(args, results)
    if args.part in ("all", "paper"):
        paper_part(args, results)
    if args.part in ("all", "dqn"):
        dqn_part(args, results)
    if args.part in ("all", "update"):
        update_part(args, results)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
