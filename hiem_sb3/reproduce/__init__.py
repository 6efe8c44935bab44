"""Reproduce the paper's Table I (and Fig. 3) on ``ObjectSearch-v0``'s apartment preset.

``hiem-reproduce [--budget quick|laptop|paper] [--seeds 0,1,2] [--jobs 2]`` (or ``python
examples/reproduce_table1.py``) trains every row of Table I over several seeds, evaluates all of
them on the same fixed episodes and writes into ``--out``:

- ``episodes.json``: the fixed evaluation episodes (100 random starts by default);
- ``table.md``: Table I in the paper's columns (SR, AS / MS, SPL, AR) as mean ± std over seeds
  under the authors' evaluation protocol, with each row's frames, episodes and wall time; then
  SR / SPL under every protocol (:data:`PROTOCOLS`: the authors', greedy, epsilon 0.05) and
  HIEM's mean option length and intrinsic success rate per stage; also printed;
- ``results.json``: settings, every row's mean and std per protocol, its per-seed results
  (``per_seed``: metrics, per-target breakdown, learning curve, wall times, stage init), the
  mean learning curve and the Fig. 3 trajectory (first seed);
- ``learning_curves.png``: evaluation SPL (mean over seeds) against training frames and against
  training wall time, one line per learned row;
- ``trajectories.png``: like the paper's Fig. 3, the top-down trajectories of DQN, h-DQN,
  HIEM-low and HIEM from one start, HIEM-family segments coloured by the running sub-goal;
- ``methods/<row>/seed<k>/``: the run's checkpoint (``model.zip``), ``result.json``, the
  learning-curve files of :class:`hiem_sb3.ObjectSearchEvalCallback` and ``curve.jsonl`` (one JSON
  line per learning-curve point, appended as the run goes: frames, episodes, training wall time, SR, SPL).

**Staged training, as the authors trained.** A ``proxy`` stage (not a row) pretrains the proxy on
the approach task: h-DQN whose high level picks uniformly among the valid sub-goals
(``high_exploration_rate=1``), i.e. every visible label a target. The h-DQN row starts from its
proxy; HIEM and its ablations (and the predicted-perception row) start from that seed's h-DQN:
every h-DQN variable but the extrinsic low level and the termination head (:data:`HDQN_PARTS`),
with the proxy frozen. So the h-DQN row *is* the stage the HIEM rows start from. A run starts
once its stage (same seed) is done; ``--methods hiem`` brings its stages along.

**Budgets** (:data:`BUDGETS`). Learned rows train on :func:`hiem_sb3.make_vec_env` (64 envs) at
the authors' replay ratio 0.64; the stages keep the authors' proportions 1 : 2 : 3 and every
other learned row gets the HIEM stage's budget.

- ``paper``: the authors' settings: proxy 100,000, h-DQN 200,000, HIEM (and the other rows)
  300,000 episodes, training stopping on the episode count (frames capped at 500 per episode);
  their schedules (alpha and epsilon over 10,000 episodes), replay 10,000, learning rate 1e-4 and
  target copies every 100,000 frames; a learning-curve point on the 100 fixed episodes every
  10,000 episodes. :data:`PAPER`'s comment lists them, and where and why it departs from them.
- ``laptop`` (default): the whole table (every row, 3 seeds, ``--jobs 2``) in about 35 minutes
  on 2 cores: see :data:`LAPTOP` for the frames, episodes and the measured times.
- ``quick`` (``--quick``): the CI smoke test: the studio, 400 frames per row, 4 envs, one seed,
  the staged pipeline end to end.

**Evaluation.** The table's figures follow the authors' protocol: epsilon 0.1 at both levels
(``evaluate``'s ``exploration_rate`` sets HIEM's one evaluation epsilon) and alpha 0 for the
HIEM variants whose alpha is scheduled (:func:`evaluation_alpha`; h-DQN, HIEM-low and
HIEM-proxy keep their fixed alpha). The fixed episodes are played side by side, one per sub-env
(:func:`evaluate_batch`).

**Resuming**: a (row, seed) whose ``methods/<row>/seed<k>/result.json`` exists is not trained
again (its saved result is used), so re-running the same command after an interruption continues
with the remaining runs. A run in training writes a checkpoint every ``checkpoint_freq`` frames
(``methods/<row>/seed<k>/checkpoints/``, the last one only, removed once the run's result is
written); with ``--resume`` an interrupted run continues from it, without it the run starts again
from scratch. So ``--resume`` resumes the whole pipeline: finished stages are skipped and the
running one goes on from its checkpoint.

**Resumed runs are exact.** A checkpoint holds everything the rest of a run depends on: the
parameters, optimisers and target networks; the counters and schedules (``num_timesteps``, the
episode count behind alpha and epsilon, ``_n_updates``, the target-copy clock, ``learning_starts``
untouched); the replay buffer; every random generator (Python's, NumPy's global one, torch's, the
action space's, each training and each evaluation sub-env's); the episodes in progress with the
hierarchy's options and frame histories and the last observation; the learning curve and episode
count so far (:mod:`hiem_sb3.common.checkpoints`). A run killed at any moment and resumed ends as
the uninterrupted run does, bit for bit: the same metrics, the same learning curve (its wall times
aside) and the same parameters, on the same machine and software (``tests/test_resume.py``: cuts
at one and at several checkpoints, across stages). A resumed HIEM-class run starts from its
checkpoint, never from its stage's model again. That holds with ``--concurrent-learner`` too: the
acting process waits for each update period's request before it acts on the weights it brings, so
nothing depends on the learner's timing and the run is the serial run with the policy one update
period behind (checked by the same test). One difference: writing a checkpoint pulls the learner's
newest weights into the acting process, which then acts one period less behind until the next
update, so with the concurrent learner ``checkpoint_freq`` is part of a run's results (as it is of
the folder's settings). A checkpoint of a ``paper``-budget HIEM run takes about 95 MB (88 MB of it
the 10,000-transition replay), one of the ``laptop`` budget's 100,000 transitions about 860 MB.

Delete a run's folder to redo it, or pass ``--overwrite`` to redo all. The fixed episodes are read
back from ``episodes.json`` so that every run is judged on the same ones, and a folder written with other
settings (``settings.json``) is refused rather than mixed; rows added since (or a row whose spec
changed but has no saved result), and other seeds, just join it. The table and ``results.json``
cover every (row, seed) with a saved result in ``--out``, so runs of different ``--methods`` or
``--seeds`` add up to one table. ``--jobs 2`` trains two runs at once, one process each.

All settings are in :data:`LAPTOP`, :data:`PAPER` and :data:`QUICK` (``settings.py``). The package, one
concern a module: ``settings`` (rows, budgets, protocols), ``building`` (envs and models), ``runner``
(one (row, seed) run: training, resuming, evaluation), ``backends`` (local worker processes, Ray),
``report`` (the table and the figures) and ``cli`` (the command line).
"""

from hiem_sb3.reproduce.backends import BACKENDS, RAY_RETRIES, run_methods, run_on_ray
from hiem_sb3.reproduce.building import (
    MAP_RESOLUTION,
    VecHistory,
    VecPredictedPerception,
    base_vec_env,
    build_model,
    make_env,
    make_vec,
)
from hiem_sb3.reproduce.cli import choose_settings, main, parse_args, parse_seeds, run
from hiem_sb3.reproduce.report import make_table, plot_curves, plot_trajectories, summarize_row
from hiem_sb3.reproduce.runner import (
    CurveCallback,
    ProgressCallback,
    evaluate_batch,
    evaluation_alpha,
    figure_episode,
    method_folder,
    part_fingerprint,
    rollout,
    rollout_frames,
    run_method,
    saved_runs,
    trained_frames,
    with_stages,
)
from hiem_sb3.reproduce.settings import (
    BUDGETS,
    DEFAULT_RECIPE,
    FIGURE_METHODS,
    FULL,
    HDQN_PARTS,
    LAPTOP,
    PAPER,
    PROTOCOLS,
    QUICK,
    RECIPES,
    MethodSpec,
    Recipe,
    Settings,
    apply_recipe,
    recipe_of,
    run_seeds,
    settings_conflicts,
)

__all__ = [
    "BACKENDS",
    "BUDGETS",
    "DEFAULT_RECIPE",
    "FIGURE_METHODS",
    "FULL",
    "HDQN_PARTS",
    "LAPTOP",
    "MAP_RESOLUTION",
    "PAPER",
    "PROTOCOLS",
    "QUICK",
    "RECIPES",
    "Recipe",
    "RAY_RETRIES",
    "CurveCallback",
    "MethodSpec",
    "ProgressCallback",
    "Settings",
    "apply_recipe",
    "recipe_of",
    "VecHistory",
    "VecPredictedPerception",
    "base_vec_env",
    "build_model",
    "choose_settings",
    "evaluate_batch",
    "evaluation_alpha",
    "figure_episode",
    "main",
    "make_env",
    "make_table",
    "make_vec",
    "method_folder",
    "parse_args",
    "parse_seeds",
    "part_fingerprint",
    "plot_curves",
    "plot_trajectories",
    "rollout",
    "rollout_frames",
    "run",
    "run_method",
    "run_methods",
    "run_on_ray",
    "run_seeds",
    "saved_runs",
    "settings_conflicts",
    "summarize_row",
    "trained_frames",
    "with_stages",
]
