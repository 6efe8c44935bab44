"""The reproduction's settings: the rows of Table I (:class:`MethodSpec`), everything a run depends on
(:class:`Settings`), the budgets (:data:`QUICK`, :data:`LAPTOP`, :data:`PAPER`) and the evaluation
protocols (:data:`PROTOCOLS`)."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from hiem_sb3.common.replay_ratio import AUTHORS_REPLAY_RATIO


@dataclass(frozen=True)
class MethodSpec:
    """One row of Table I, or a training stage other rows start from.

    :param label: the row's name in the table
    :param kind: "oracle", "random", "a2c", "dqn", "oc" or "hiem"
    :param timesteps: training budget in env frames (0 for the untrained rows); with ``episodes``
        it is only a cap. A run trains it rounded up to whole rollouts
        (:func:`~hiem_sb3.reproduce.runner.trained_frames`), and its progress lines say so
    :param kwargs: extra constructor arguments of the algorithm
    :param perception: train and evaluate on segmentation and depth predicted from RGB by the
        packaged perception network (:class:`hiem_envs.perception.PredictedPerception`)
    :param episodes: stop training after this many finished episodes (all envs together; 0: train
        for ``timesteps`` frames)
    :param init_from: the stage (another key) whose model, of the same seed, this one starts from
    :param init_parts: the policy parts copied from it (:meth:`HIEM.init_from`)
    :param freeze: the parts kept frozen during training
    :param init_optimizer: also copy the copied parts' optimiser state (the authors' restore of every
        variable, RMSProp's slots included); False: their optimiser starts afresh
    :param row: a row of the table (False: a stage only, e.g. the proxy pretraining)
    """

    label: str
    kind: str
    timesteps: int = 0
    kwargs: dict[str, Any] = field(default_factory=dict)
    perception: bool = False
    episodes: int = 0
    init_from: str | None = None
    init_parts: tuple[str, ...] = ()
    freeze: tuple[str, ...] = ()
    init_optimizer: bool = False
    row: bool = True


@dataclass(frozen=True)
class Recipe:
    """How the learned rows learn: the paper's rules, or the remedies under which RL learns the apartment.

    :param name: "paper" or "efficient"
    :param dqn: the DQN row's algorithm: "sb3" (SB3's one-step DQN with HIEM's trunk and RMSProp, the
        paper's) or "hindsight" (:class:`~hiem_sb3.HindsightDQN`, same network and inputs)
    :param dqn_replay_ratio: the DQN row's sampled transitions per env frame (None: ``Settings.replay_ratio``)
    :param dqn_kwargs: the DQN row's extra constructor arguments
    :param dqn_buffer_size: the DQN row's replay capacity in transitions (None: ``Settings.dqn_buffer_size``)
    :param hiem_kwargs: extra constructor arguments of every HIEM-class run (proxy stage, h-DQN, the HIEM rows)
    :param door_frames: door frames are sub-goals of the HIEM-class runs (HIEM's default space); False: the
        catalogue's objects only, the authors' space
    :param methods: per row (a key of ``Settings.methods``), :class:`MethodSpec` fields this recipe
        sets for it (``kwargs`` are merged into the row's); :func:`apply_recipe` applies them
    """

    name: str
    dqn: str = "sb3"
    dqn_replay_ratio: float | None = None
    dqn_kwargs: dict[str, Any] = field(default_factory=dict)
    dqn_buffer_size: int | None = None
    hiem_kwargs: dict[str, Any] = field(default_factory=dict)
    door_frames: bool = True
    methods: dict[str, dict[str, Any]] = field(default_factory=dict)


#: The authors' h-DQN and HIEM-term code (Xin-Ye-1/HIEM, h-DQN/worker.py and HIEM-term/worker.py), where
#: it departs from the paper's "termination fixed to 0": every target takes beta' = 1 (U is the best valid
#: sub-goal's value at s', their ``next_terminations = 1``) and an option ends only reached or after 25
#: steps (their termination test ends in ``and False``: a sub-goal out of sight does not end it)
AUTHORS_NO_TERMINATION = {"fixed_termination": 1.0, "option_end": "never"}


#: The recipes (``hiem-reproduce --recipe``). "efficient" is HindsightDQN's defaults (n-step returns,
#: hindsight relabelling over the scene's targets, observed-return lower bounds, gamma 0.95, Adam) at
#: replay ratio 4, the ladder's best rung (``benchmarks/dqn_ladder.py``, docs/reproducing.md, "A recipe under
#: which RL learns"); the HIEM-class runs add hindsight relabelling of the extrinsic target and observed-return
#: lower bounds to the paper's rules, in HIEM's default sub-goal space (door frames are sub-goals, the "random"
#: option ends when a sub-goal comes into view: docs/reproducing.md, "Where the hierarchy fails").
RECIPES: dict[str, Recipe] = {
    # the authors' sub-goal space and 25-step "random" options
    "paper": Recipe(
        "paper",
        hiem_kwargs={"random_option_end": "steps"},
        door_frames=False,
        methods={
            # the h-DQN stage also keeps the proxy stage's proxy frozen (its training call is commented out there)
            "h-dqn": {"kwargs": AUTHORS_NO_TERMINATION, "freeze": ("proxy",)},
            # the HIEM rows start with h-DQN's RMSProp state, as the authors' restore of every variable did,
            # and those with a head force beta' to 1 only where the sub-goal is gone, as their HIEM code does
            "hiem-term": {"kwargs": AUTHORS_NO_TERMINATION, "init_optimizer": True},
            **{
                key: {"init_optimizer": True, "kwargs": {"beta_forced": "invalid"}}
                for key in ("hiem", "hiem-low", "hiem-proxy", "hiem-perception")
            },
        },
    ),
    "efficient": Recipe(
        "efficient",
        dqn="hindsight",
        dqn_replay_ratio=4.0,
        dqn_buffer_size=200_000,
        hiem_kwargs={"return_lower_bound": True, "hindsight_fraction": 0.5},
    ),
}
#: the default recipe (``hiem-reproduce`` without ``--recipe``)
DEFAULT_RECIPE = "efficient"


def apply_recipe(settings: Settings) -> Settings:
    """``settings`` with its recipe's per-row changes (:attr:`Recipe.methods`) made to its rows;
    applying it twice changes nothing more.

    :param settings: the run's settings
    """
    changes = recipe_of(settings).methods
    methods = dict(settings.methods)
    for key, fields in changes.items():
        if key in methods:
            spec = methods[key]
            extra = {k: v for k, v in fields.items() if k != "kwargs"}
            methods[key] = replace(spec, kwargs={**spec.kwargs, **fields.get("kwargs", {})}, **extra)
    return replace(settings, methods=methods)


def recipe_of(settings: Settings) -> Recipe:
    """The :class:`Recipe` a run's settings name, with a clear error for an unknown name.

    :param settings: the run's settings
    """
    if settings.recipe not in RECIPES:
        raise ValueError(f"unknown recipe {settings.recipe!r}; valid: {sorted(RECIPES)}")
    return RECIPES[settings.recipe]


@dataclass(frozen=True)
class Settings:
    """Everything the reproduction depends on.

    :param budget: the budget's name ("quick", "laptop" or "paper")
    :param scene: ``ObjectSearch-v0`` scene preset
    :param resolution: image side (32: the published table's, and the packaged perception model's)
    :param seeds: seeds of the learned rows (each (row, seed) its own run; the Random baseline
        and the Oracle are evaluated once, with the first seed)
    :param episodes_seed: seed of the fixed evaluation episodes
    :param n_eval_episodes: number of fixed evaluation episodes (the paper: 100)
    :param n_curve_episodes: episodes of each learning-curve evaluation (the first ones of the fixed list)
    :param eval_freq: env frames between learning-curve evaluations (unless ``eval_freq_episodes``)
    :param eval_freq_episodes: finished training episodes (all envs together) between learning-curve
        evaluations instead, as the authors counted (0: every ``eval_freq`` frames)
    :param eval_epsilon: the table's evaluation (the authors' protocol): ``deterministic=False``
        with this epsilon at both levels (0.1) and alpha 0 for the HIEM variants whose alpha is
        scheduled; :data:`PROTOCOLS` adds greedy and epsilon 0.05 beside it. A2C samples its policy
    :param max_episode_steps: episode limit in atomic actions (the paper: 500)
    :param n_envs: sub-envs of the training env (:func:`hiem_sb3.make_vec_env`)
    :param replay_ratio: sampled transitions per env frame, per network (the authors': 0.64),
        turned into ``train_freq`` / ``gradient_steps`` by :func:`replay_ratio_kwargs`
    :param batch_size: minibatch size of the off-policy updates
    :param hidden: units of every fully connected layer, for all learned methods
    :param learning_rate: learning rate of all learned methods (RMSProp)
    :param learning_starts: random frames before the first update (off-policy methods)
    :param buffer_size: replay capacity in transitions, all envs together (HIEM and OC)
    :param dqn_buffer_size: DQN's replay capacity (SB3's Dict buffer keeps the stacked observations
        twice, raw 32 x 32 maps and their pooled 10 x 10 ones: about 74 KB a transition)
    :param target_update_interval: env frames between target-network copies (off-policy methods)
    :param exploration_fraction: DQN and OC: share of training over which epsilon decays 1 -> 0.1
    :param alpha_warmup_episodes: HIEM: episodes at alpha 1 before alpha decays (the authors': 100)
    :param decay_episodes: HIEM: episodes over which alpha falls to 0 and the extrinsic low
        level's epsilon to 0.1 (the authors': 10,000 of 300,000)
    :param a2c_n_steps: steps unrolled per A2C update (the paper: 10)
    :param num_threads: ``torch.set_num_threads`` (1 is fastest for these small nets on shared cores)
    :param figure_quantile: the Fig. 3 start is the fixed episode whose shortest path is at this
        quantile of all of theirs (the paper's start was 39 steps away, against a 25.6 mean)
    :param progress_freq: env frames between progress lines
    :param checkpoint_freq: env frames between a training run's checkpoints (``--resume``); 0: none
    :param concurrent_learner: HIEM-class runs (proxy stage, h-DQN, the HIEM rows) do their gradient
        steps in a second process (``HIEM(concurrent_learner=True)``; for ``--jobs 1``)
    :param recipe: how the learned rows learn, a key of :data:`RECIPES` ("efficient" or "paper")
    :param methods: the rows and stages, in the paper's order (a stage before the rows that start from it)
    """

    budget: str = "laptop"
    scene: str = "apartment"
    resolution: int = 32
    seeds: tuple[int, ...] = (0, 1, 2)
    episodes_seed: int = 2021
    n_eval_episodes: int = 100
    n_curve_episodes: int = 50
    eval_freq: int = 90_000
    eval_freq_episodes: int = 0
    eval_epsilon: float = 0.1
    max_episode_steps: int = 500
    n_envs: int = 64
    replay_ratio: float = AUTHORS_REPLAY_RATIO
    batch_size: int = 64
    hidden: int = 128
    learning_rate: float = 5e-4
    learning_starts: int = 5_000
    buffer_size: int = 100_000
    dqn_buffer_size: int = 20_000
    target_update_interval: int = 20_000
    exploration_fraction: float = 0.1
    alpha_warmup_episodes: int = 100
    decay_episodes: int = 500
    a2c_n_steps: int = 10
    num_threads: int = 1
    figure_quantile: float = 0.8
    progress_freq: int = 50_000
    checkpoint_freq: int = 100_000
    concurrent_learner: bool = False
    recipe: str = DEFAULT_RECIPE
    methods: dict[str, MethodSpec] = field(default_factory=dict)


#: h-DQN variables the HIEM rows start from: all but the extrinsic low level and the
#: termination head (the authors' HIEM stage), with the proxy
HDQN_PARTS = ("high.reduce", "high.seg_fc", "high.depth_fc", "high.target_fc", "high.fusion", "high.q_head", "proxy")


def _rows(frames: int, episodes: int = 0) -> dict[str, MethodSpec]:
    """The table's rows and the proxy stage; the HIEM stage's budget for every learned row.

    The stages keep the authors' proportions (proxy 100k, h-DQN 200k, HIEM 300k episodes):
    the proxy gets 1/3 of the HIEM stage's budget and h-DQN 2/3.

    :param frames: the HIEM stage's frame budget (a cap when ``episodes`` is set)
    :param episodes: the HIEM stage's episode budget (0: frames only)
    """
    third, two_thirds = (frames // 3, 2 * frames // 3) if not episodes else (frames, frames)

    def hiem(label: str, variant: str, **extra: Any) -> MethodSpec:
        return MethodSpec(
            label,
            "hiem",
            frames,
            {"variant": variant},
            episodes=episodes,
            init_from="h-dqn",
            init_parts=HDQN_PARTS,
            freeze=("proxy",),
            **extra,
        )

    return {
        "oracle": MethodSpec("Oracle", "oracle"),
        "random": MethodSpec("Random", "random"),
        "a2c": MethodSpec("A3C (SB3 A2C)", "a2c", frames, {"ent_coef": 0.01}, episodes=episodes),
        "dqn": MethodSpec("DQN", "dqn", frames, episodes=episodes),
        "oc": MethodSpec("OC", "oc", frames, {"n_options": 4}, episodes=episodes),
        # not a row: the proxy pretrained on the approach task, every visible label a sub-goal
        # (the high level picks uniformly among the valid ones)
        "proxy": MethodSpec(
            "proxy (stage)",
            "hiem",
            third,
            {"variant": "h-dqn", "high_exploration_rate": 1.0},
            episodes=episodes // 3,
            row=False,
        ),
        "h-dqn": MethodSpec(
            "h-DQN",
            "hiem",
            two_thirds,
            {"variant": "h-dqn"},
            episodes=2 * episodes // 3,
            init_from="proxy",
            init_parts=("proxy",),
        ),
        "hiem-proxy": hiem("HIEM-proxy", "hiem-proxy"),
        "hiem-low": hiem("HIEM-low", "hiem-low"),
        "hiem-term": hiem("HIEM-term", "hiem-term"),
        "hiem": hiem("HIEM", "hiem"),
        # not in the paper's table: HIEM on predicted instead of ground-truth perception
        "hiem-perception": hiem("HIEM, predicted perception", "hiem", perception=True),
    }


#: The laptop budget: the whole table (every row, 3 seeds) in well under 2 hours on 2 cores with
#: ``--jobs 2``. The HIEM stage and every other learned row get 450,000 frames, h-DQN 300,000
#: and the proxy stage 150,000: 26 x 450k = 11.7M frames over 3 seeds. An apartment episode
#: lasts ~400 frames while SR is low (500 on a failure), so that is ~1,100 episodes per row
#: (h-DQN ~750, proxy ~375), and alpha and epsilon decay over 500 episodes after 100 at alpha 1.
#: Measured: every row but the predicted-perception one took 33 minutes of wall time (2-core VM,
#: also running other jobs); per run, 65-120 s of training for the HIEM family, 180-250 s for
#: DQN, OC and A2C. The budget was sized by an estimate from slower code (HIEM at ~1,650 frames/s;
#: it now trains at 4-7k): the 2 hours would now hold about 3 times the frames.
LAPTOP = Settings(budget="laptop", methods=_rows(450_000))

#: The paper's budget, the authors' settings (as their public code, Xin-Ye-1/HIEM, has them): proxy
#: 100,000, h-DQN 200,000 and HIEM 300,000 episodes (every other learned row the HIEM stage's 300,000),
#: training stopping on the episode count (frames only a cap, 500 per episode); episodes of 500 steps;
#: the h-DQN stage (and HIEM-term) as the authors' code runs it rather than as the paper describes it
#: (:data:`AUTHORS_NO_TERMINATION`, the proxy frozen there too); in the HIEM rows, beta' forced to 1
#: only where the sub-goal is no longer valid (``beta_forced="invalid"``) and h-DQN's RMSProp state;
#: replay 10,000 transitions (the efficient recipe's DQN keeps its 200,000); batch 64; RMSProp at
#: 1e-4; the replay ratio 0.64 (one batch of 64 per network every 100 frames); target copies every
#: 100,000 frames; gamma 0.99; gradient norm clipped at 40; options of at most 25 steps; epsilon
#: 1 -> 0.1 over 10,000 episodes for the extrinsic low level, a constant 0.1 for the high level and
#: the proxy; alpha 1 for 100 episodes, then down to 0 over 10,000; the HIEM rows start from every
#: h-DQN variable but the extrinsic low level and the termination head, proxy frozen
#: (:data:`HDQN_PARTS`); evaluation at epsilon 0.1 at both levels and alpha 0 on 100 fixed starts,
#: and a learning-curve point (SR, SPL, frames, episodes, training wall time) on the same 100 every
#: 10,000 episodes. With ``--recipe paper`` the learned rows follow the
#: authors' rules too (the default recipe, ``efficient``, adds its remedies).
#:
#: Departures from the authors, and why:
#:
#: - the scene: ``ObjectSearch-v0``'s procedural apartment, one house of 6 targets and 41 labels, not
#:   4 House3D houses x 6 targets and 78 labels: SUNCG's scenes are gone since 2019;
#: - perception: ground-truth segmentation and depth rendered at 32 x 32 and pooled to the authors'
#:   10 x 10 maps (theirs: 600 x 450 images downsampled to 10 x 10), ``resolution`` 32 being the
#:   packaged perception model's;
#: - 64 envs stepped together (``n_envs``) for throughput: the replay ratio is the authors', but the
#:   updates come as 16 batches per network every 25 steps (1,600 frames) instead of one every 100
#:   frames, a target copy every 1,562 steps (99,968 frames), the replay a ring of 156 transitions per
#:   env (9,984 in all), and the episode-counted schedules count the episodes of all envs together;
#: - 128 units per layer (``hidden``; the authors' 256): the updates are ~70% of a frame's time and
#:   the cost of their first layers grows with the width, so 256 would make a run of several days
#:   about 1.7 times as long (an estimate);
#: - the first ``learning_starts`` = 5,000 frames act at random at every level, to fill the replay
#:   before the first update (the authors' warm-up is not known);
#: - RMSProp is torch's (``alpha`` 0.99, ``eps`` 1e-8 added to the root, running averages starting at 0);
#:   the authors' was TensorFlow 1's with only the learning rate passed, so its defaults: decay 0.9,
#:   epsilon 1e-10 inside the root, averages starting at 1 (the HIEM rows do start with h-DQN's
#:   averages, as the authors' restore did: ``init_optimizer``);
#: - the h-DQN stage's high level starts fresh: the authors' started from a checkpoint of theirs
#:   (``result1_mt_for_pretrain``) whose training is not published; their h-DQN also trained a
#:   termination head and Q_l^e that the HIEM stage throws away, which ours leaves out;
#: - the proxy stage approximates the authors' approach task ("every label a target") by an h-DQN
#:   whose high level picks uniformly among the valid sub-goals, without their optional curriculum;
#: - DQN and OC decay epsilon 1 -> 0.1 over the first 10% of their frames (``exploration_fraction``)
#:   and A3C is SB3's synchronous A2C: the authors' code gives the settings of the HIEM stages only.
#:
#: At ~400 frames per episode the HIEM stage alone is ~1.2e8 frames: about 5 hours per run at HIEM's
#: 7k frames/s on one core, so the whole table (26 runs, the slower A2C among them) takes several days
#: on 2 cores. A checkpoint (every 1,000,000 frames, ``--resume``) takes about 95 MB.
PAPER = replace(
    LAPTOP,
    budget="paper",
    learning_rate=1e-4,
    buffer_size=10_000,
    dqn_buffer_size=10_000,
    target_update_interval=100_000,
    decay_episodes=10_000,
    eval_freq=0,
    eval_freq_episodes=10_000,
    n_curve_episodes=100,
    progress_freq=1_000_000,
    checkpoint_freq=1_000_000,
    methods=_rows(300_000 * 500, episodes=300_000),
)

#: Smoke test (CI): the one-room studio, tiny budgets, 4 envs, 1 seed, few and short episodes; it
#: runs the staged pipeline (proxy -> h-DQN -> HIEM family) end to end.
QUICK = replace(
    LAPTOP,
    budget="quick",
    scene="studio",
    seeds=(0,),
    n_eval_episodes=6,
    n_curve_episodes=3,
    eval_freq=200,
    max_episode_steps=60,
    n_envs=4,
    batch_size=32,
    hidden=32,
    learning_rate=1e-3,
    learning_starts=100,
    buffer_size=2_000,
    dqn_buffer_size=2_000,
    target_update_interval=200,
    decay_episodes=5,
    alpha_warmup_episodes=1,
    progress_freq=200,
    checkpoint_freq=200,
    methods=_rows(400),
)

BUDGETS: dict[str, Settings] = {"quick": QUICK, "laptop": LAPTOP, "paper": PAPER}
#: the default budget (``hiem-reproduce`` without ``--budget``)
FULL = LAPTOP

#: Evaluation protocols: name -> (deterministic, epsilon, or None for ``Settings.eval_epsilon``).
#: The first, the authors' (epsilon 0.1 at both levels, alpha 0), gives the table's figures.
PROTOCOLS: dict[str, tuple[bool, float | None]] = {
    "authors": (False, None),
    "greedy": (True, 0.0),
    "epsilon_0.05": (False, 0.05),
}

FIGURE_METHODS = ("dqn", "h-dqn", "hiem-low", "hiem")


def _clean(value: Any) -> Any:
    """JSON-safe copy (NaN -> None, tuples -> lists, numpy scalars -> Python)."""
    return json.loads(
        json.dumps(value, default=lambda o: o.item() if hasattr(o, "item") else str(o)), parse_constant=lambda _: None
    )


def settings_conflicts(previous: dict[str, Any], current: dict[str, Any], out: Path) -> list[str]:
    """The settings that differ from a folder's saved run in a way that would mix results.

    Every shared setting counts but the seeds (runs of other seeds add up); of the rows, only
    those with a saved result (of any seed) whose spec changed (a row added to or dropped from
    the budget can join the folder's table).

    :param previous: the folder's ``settings.json``
    :param current: this run's settings, JSON-safe
    :param out: the folder
    """
    # a setting added since the folder was written had its default value then; a folder from
    # before recipes existed was trained by the paper's rules
    defaults = {k: v for k, v in _clean(asdict(Settings())).items() if k not in ("methods", "seeds")}
    defaults["recipe"] = "paper"
    changed = sorted(
        k
        for k in set(previous) | set(current)
        if k not in ("methods", "seeds") and previous.get(k, defaults.get(k)) != current.get(k, defaults.get(k))
    )
    before, now = previous.get("methods", {}), current.get("methods", {})
    # a row field added since the folder was written had its default value then
    spec_defaults = _clean(asdict(MethodSpec("", "")))
    for key in sorted(set(before) & set(now)):
        folder = out / "methods" / key
        saved = (folder / "result.json").exists() or any(folder.glob("seed*/result.json"))
        if {**spec_defaults, **before[key]} != {**spec_defaults, **now[key]} and saved:
            changed.append(f"methods.{key}")
    return changed


def run_seeds(settings: Settings, key: str) -> tuple[int, ...]:
    """The seeds a row runs with: all of them for learned rows, the first for Oracle and Random.

    :param settings: the run's settings
    :param key: the row
    """
    return settings.seeds if settings.methods[key].timesteps else settings.seeds[:1]
