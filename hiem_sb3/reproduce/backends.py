"""Where the runs execute: :func:`run_methods` runs every (row, seed) after its stage, in this
process or ``jobs`` worker processes, or as Ray tasks (:func:`run_on_ray`)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch as th

from hiem_sb3.common.checkpoints import CHECKPOINTS
from hiem_sb3.common.evaluation import Episode
from hiem_sb3.reproduce.runner import method_folder, run_method, with_stages
from hiem_sb3.reproduce.settings import Settings, run_seeds

#: Where runs execute: ``local`` worker processes, or tasks on a Ray cluster (``pip install hiem[ray]``).
BACKENDS = ("local", "ray")
#: Times Ray runs a failed (row, seed) again, on a crashed worker or a raised error, before reporting it.
RAY_RETRIES = 2


def _run_method_job(kwargs: dict[str, Any]) -> dict[str, Any]:
    """:func:`run_method` in a worker process (or this one), with its keyword arguments."""
    import hiem_envs  # noqa: F401  (registers ObjectSearch-v0 in the worker)

    if kwargs["settings"].num_threads > 0:
        th.set_num_threads(kwargs["settings"].num_threads)
    return run_method(**kwargs)


def run_methods(
    keys: Sequence[str],
    settings: Settings,
    out: Path,
    episodes: list[Episode],
    figure_index: int,
    overwrite: bool,
    jobs: int = 1,
    backend: str = "local",
    address: str | None = None,
    resume: bool = False,
) -> list[dict[str, Any]]:
    """:func:`run_method` for each (row, seed), ``jobs`` at a time in worker processes (1: in this one).

    A run starts once the stage it starts from (same seed) has finished; the stages others
    depend on (proxy, h-DQN) are started first, the independent rows fill the other worker.

    :param keys: the rows (with the stages they start from: :func:`with_stages`)
    :param settings: the run's settings
    :param out: the output folder
    :param episodes: the fixed evaluation episodes
    :param figure_index: index in ``episodes`` of the Fig. 3 start
    :param overwrite: redo runs whose results exist
    :param jobs: runs at once (each process uses ``settings.num_threads`` torch threads); with
        ``backend="ray"`` and no ``address``, the CPUs of the local Ray cluster
    :param backend: ``"local"`` (worker processes of this machine) or ``"ray"`` (:func:`run_on_ray`)
    :param address: with ``backend="ray"``, the cluster to join (None: start a local one)
    :param resume: runs interrupted in training by an earlier command continue from their last
        checkpoint (else their checkpoints are removed first)
    """
    if jobs < 1:
        raise SystemExit(f"--jobs must be at least 1, got {jobs}")
    if backend not in BACKENDS:
        raise SystemExit(f"unknown --backend {backend!r}; valid: {', '.join(BACKENDS)}")
    keys = with_stages(keys, settings)
    tasks = [(k, s) for k in keys for s in run_seeds(settings, k)]
    depends = {(k, s): (settings.methods[k].init_from, s) for k, s in tasks if settings.methods[k].init_from}
    needed = {d for d in depends.values()}
    # stages others wait on first, then the HIEM family, then the rest; seeds in order
    priority = {t: (0 if t in needed else 1 if t in depends else 2, keys.index(t[0]), t[1]) for t in tasks}
    tasks.sort(key=priority.__getitem__)

    if not resume:  # runs start afresh: drop what earlier commands left, so that only this one's checkpoints count
        for key, seed in tasks:
            shutil.rmtree(method_folder(out, key, seed) / CHECKPOINTS, ignore_errors=True)

    def job(task: tuple[str, int]) -> dict[str, Any]:
        # every run resumes from a checkpoint of its own: a Ray retry of a crashed run goes on from there
        return {
            "key": task[0],
            "settings": settings,
            "out": out,
            "episodes": episodes,
            "figure_index": figure_index,
            "overwrite": overwrite,
            "seed": task[1],
            "resume": True,
        }

    if backend == "ray":
        return run_on_ray(tasks, depends, job, jobs, keys, address)
    if jobs == 1 or len(tasks) < 2:
        done: dict[tuple[str, int], dict[str, Any]] = {}
        for task in sorted(tasks, key=lambda t: (keys.index(t[0]), t[1])):  # stages precede their rows
            done[task] = _run_method_job(job(task))
        return [done[t] for t in sorted(done, key=lambda t: (keys.index(t[0]), t[1]))]
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from multiprocessing import get_context

    results: dict[tuple[str, int], dict[str, Any]] = {}
    waiting = list(tasks)
    running: dict[Future[dict[str, Any]], tuple[str, int]] = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        while waiting or running:
            for task in list(waiting):
                if len(running) >= jobs:
                    break
                dep = depends.get(task)
                if dep is None or dep in results:
                    waiting.remove(task)
                    running[pool.submit(_run_method_job, job(task))] = task
            if not running:  # cannot happen for the budgets' acyclic stages
                raise RuntimeError(f"runs {waiting} wait on stages that are not scheduled")
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                results[running.pop(future)] = future.result()  # a failed run stops the table
    return [results[t] for t in sorted(results, key=lambda t: (keys.index(t[0]), t[1]))]


def run_on_ray(
    tasks: Sequence[tuple[str, int]],
    depends: dict[tuple[str, int], tuple[str | None, int]],
    job: Any,
    jobs: int,
    keys: Sequence[str],
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Run each (row, seed) as a Ray task, each once the stage it starts from has finished.

    ``ray.init()`` starts a local cluster of ``jobs`` CPUs unless ``address`` names one to join
    (there ``--out`` must be a folder every node sees). A task takes one CPU; Ray retries a failed
    one :data:`RAY_RETRIES` times, from the run's last checkpoint. Runs that still fail, and the
    runs waiting on them, are reported together at the end; the results of the others are saved
    in their folders all the same.

    :param tasks: the (row, seed) runs
    :param depends: run -> the stage run it starts from
    :param job: run -> the keyword arguments of :func:`~hiem_sb3.reproduce.runner.run_method`
    :param jobs: CPUs of a local cluster
    :param keys: the rows, in table order
    :param address: Ray cluster address (None: a local cluster)
    """
    try:
        import ray
    except ImportError as err:
        raise SystemExit("--backend ray needs Ray: pip install 'hiem[ray]'") from err
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=jobs, include_dashboard=False)
    remote = ray.remote(num_cpus=1, max_retries=RAY_RETRIES, retry_exceptions=True)(_run_method_job)
    results: dict[tuple[str, int], dict[str, Any]] = {}
    failed: dict[tuple[str, int], str] = {}
    waiting = list(tasks)
    running: dict[Any, tuple[str, int]] = {}
    try:
        while waiting or running:
            for task in list(waiting):
                dep = depends.get(task)
                if dep in failed:
                    waiting.remove(task)
                    failed[task] = f"not run: its stage {dep[0]} (seed {dep[1]}) failed"
                elif dep is None or dep in results:
                    waiting.remove(task)
                    running[remote.remote(job(task))] = task
            if not running:
                break
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                task = running.pop(ref)
                try:
                    results[task] = ray.get(ref)
                except Exception as err:  # the task's error after its retries
                    failed[task] = f"failed after {RAY_RETRIES} retries: {type(err).__name__}: {err}"
                    print(f"{task[0]} (seed {task[1]}) {failed[task]}", flush=True)
    finally:
        if started:
            ray.shutdown()
    if failed:
        report = "; ".join(f"{k} seed {s}: {why}" for (k, s), why in sorted(failed.items()))
        raise SystemExit(f"{len(failed)} of {len(tasks)} runs did not finish on Ray: {report}")
    return [results[t] for t in sorted(results, key=lambda t: (keys.index(t[0]), t[1]))]
