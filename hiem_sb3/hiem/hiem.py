"""HIEM: hierarchical policy with intrinsic-extrinsic modelling, as an SB3 off-policy algorithm."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, NamedTuple, Self

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, get_device, polyak_update
from torch.nn import functional as F

from hiem_sb3.common.buffers import HIEMFrame, HIEMReplayBuffer, sample_ahead, shared_history
from hiem_sb3.common.concurrent import ConcurrentLearner, check_concurrent_learner
from hiem_sb3.common.hindsight import hit_masks, scene_task
from hiem_sb3.common.off_policy import ObjectSearchOffPolicyAlgorithm, base_arguments, check_range
from hiem_sb3.common.optim import FlatRMSprop, clip_grad_norm_
from hiem_sb3.common.subgoals import (
    HISTORY_LENGTH,
    RANDOM_OPTION_ENDS,
    default_intrinsic_thresholds,
    intrinsic_reward,
)
from hiem_sb3.hiem import acting, fused
from hiem_sb3.hiem.acting import HIEMState, OptionHierarchy, OptionRecord
from hiem_sb3.hiem.losses import (
    batch_target,
    chosen,
    head_termination_loss,
    high_level_target,
    intrinsic_target,
    termination_loss,
    termination_weights,
    weighted_mse,
)
from hiem_sb3.hiem.policies import HIEMPolicy, check_object_search_space

TERMINATION_VALUES = ("greedy", "behaviour")
#: option_end choices: not valid in the last 4 frames (the authors' HIEM), not in the current frame (ours
#: before), never (only reached or capped: the authors' h-DQN and HIEM-term code)
OPTION_ENDS = ("invalid", "lost", "never")
#: proxy_terminal choices: reached only (the authors'), reached or lost (ours before)
PROXY_TERMINALS = ("reached", "reached_or_lost")
#: termination_update choices: the head only, loss at s (the authors'), the whole net at s' (ours before)
TERMINATION_UPDATES = ("head", "trunk")
#: beta_next_from choices: the target network (the authors'), the online network (ours before)
BETA_SOURCES = ("target", "online")
#: beta_forced choices: beta' = 1 in U wherever the option ended on its own (ours), only where the sub-goal
#: is no longer valid (the authors' HIEM code)
BETA_FORCED = ("ends", "invalid")


def _as_threshold(value: Any) -> float | np.ndarray:
    """A validated intrinsic threshold: a float, or float32 per label id (NaN: not known yet)."""
    if value is None:
        return float("nan")
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim > 1 or not np.all((arr > 0) & (arr <= 1)):
        raise ValueError(f"intrinsic_threshold must be a share in (0, 1] or one per label, got {value!r}")
    return float(arr) if arr.ndim == 0 else arr.astype(np.float32)


#: variant name -> (use_termination, fixed alpha or None for the linear schedule)
VARIANTS: dict[str, tuple[bool, float | None]] = {
    "hiem": (True, None),
    "hiem-proxy": (True, 0.0),
    "hiem-low": (True, 1.0),
    "hiem-term": (False, None),
    "h-dqn": (False, 1.0),
}


class _BatchValues(NamedTuple):
    """The networks' values on a batch of ``B`` rows that more than one loss reads."""

    features: th.Tensor  # (2B, F) the online high level's features at s, then at s'
    q: th.Tensor  # (B, G) online Q_h^e(s, .)
    q_next: th.Tensor  # (B, G) online Q_h^e(s', .)
    beta_next: th.Tensor  # (B, G) online termination at s', with gradient (zeros without termination)
    q_next_target: th.Tensor  # (B, G) target Q_h^e(s', .)
    beta_next_target: th.Tensor  # (B, G) target termination at s'
    channel: th.Tensor  # the running sub-goal's channel of s
    next_channel: th.Tensor  # of s'


class HIEM(ObjectSearchOffPolicyAlgorithm):
    """Hierarchical policy with Intrinsic-Extrinsic Modelling for object search.

    Paper: Ye & Yang, "Efficient Robotic Object Search via HIEM: Hierarchical Policy Learning
    with Intrinsic-Extrinsic Modeling", RA-L 2021, https://arxiv.org/abs/2010.08596

    A high level picks a sub-goal "approach object X" among the objects visible in the last
    4 frames (plus a backup "random" sub-goal); a low level acts until the option ends
    (sub-goal reached, lost from view, the termination head fires, or ``max_option_steps``).
    The low level acts with the proxy Q_l^i (trained on intrinsic reward) with probability
    alpha and with the extrinsic Q_l^e otherwise; alpha decays from 1 to 0.

    **Fidelity choices** (issue 11). Where the paper is silent or differs from the authors' code
    (``Xin-Ye-1/HIEM``, see REFERENCE.md "How the authors trained"), the default is the authors'
    behaviour; each older behaviour of ours stays selectable:

    - *When an option ends on its own* (``option_end``). Paper: when the sub-goal is reached or
      "no longer valid". Authors: valid = visible in any of the last 4 frames. Default
      ``"invalid"`` (theirs); ``"lost"``: as soon as it leaves the current frame (ours before);
      ``"never"``: only reached or after ``max_option_steps``, as their h-DQN and HIEM-term code
      has it (a sub-goal out of sight does not end the option there).
      The "random" option (``random_option_end``). Authors: ``max_option_steps`` random actions.
      Default ``"new_sight"``: it also ends as soon as a sub-goal comes into view (issue 18, the
      oracle ceiling in docs/reproducing.md, "Where the hierarchy fails"); ``"steps"``: theirs.
    - *Sub-goal space*. Authors: objects. Default (issue 18): objects and door frames, a door
      frame reached only in or at its doorway (:func:`~hiem_sb3.common.subgoals.default_subgoal_label_ids`,
      :func:`~hiem_sb3.common.subgoals.default_intrinsic_thresholds`); theirs:
      ``policy_kwargs={"subgoal_label_ids": default_subgoal_label_ids(n_labels, door_frames=False)}``.
    - *Proxy terminal* (``proxy_terminal``). Paper: not stated. Authors: terminal only where the
      sub-goal is reached. Default ``"reached"``; ``"reached_or_lost"``: losing the sub-goal (as
      ``option_end`` defines it) is terminal with reward 0 too (ours before). An episode's real
      end is terminal in both.
    - *Termination update* (``termination_update``). Paper: equation 5 at s'. Authors: only the
      termination layer learns (no gradient into the shared trunk), its gradient clipped on its
      own, loss at s over the sub-goals valid at s: beta f where f >= 0, else (1 - beta)(-f), with
      f = Q_h(s, sg) - max_valid Q_h(s, .) + xi (:func:`head_termination_loss`). Default
      ``"head"``; ``"trunk"``: equation 5 at s' through the whole high-level net (ours before).
    - *beta' in U* (``beta_next_from``). Paper: not stated. Authors: the target network's.
      Default ``"target"``; ``"online"`` (ours before).
    - *Where beta' is forced to 1 in U* (``beta_forced``). Paper: not stated. Authors: only where the
      sub-goal is no longer valid in s' (``"invalid"``), so the target of a step that reached its
      sub-goal or hit the cap still reads the head's beta'. Default ``"ends"`` (ours): wherever the
      option ended on its own (reached, lost, capped), as it does in acting.
    - *beta' without a termination head* (``fixed_termination``, the variants "h-dqn" and
      "hiem-term"). Paper: term = 0, the option's own value Q'_h(s', sg) is bootstrapped. Authors'
      h-DQN and HIEM-term code: beta' = 1 in every target (their ``next_terminations = 1``), so U is
      the best valid sub-goal's value at s' at every step. Default 0 (the paper's); 1: theirs.
    - *"random" rows in Q_l^e* (``low_random_rows``). Paper: not stated. Authors: left out (the
      random sub-goal never uses Q_l^e). Default False; True keeps them (ours before).
    - *Schedules* (``alpha_fraction`` / ``exploration_fraction``). Paper: alpha "decays"; no
      unit. Authors: over episodes, alpha 1 for ``alpha_warmup_episodes`` (100), then linear to
      ``alpha_final`` over ``alpha_decay_episodes`` (10,000); epsilon 1 -> 0.1 over
      ``exploration_decay_episodes`` (10,000). Default: theirs (fractions None). A float fraction
      selects a linear decay over that fraction of ``learn``'s steps (ours before).
    - *Exploration per level* (``high_exploration_rate``, ``proxy_exploration_rate``). Paper: one
      epsilon. Authors: the scheduled epsilon only for the extrinsic low level; the high level and
      the proxy explore at a constant 0.1. Default theirs; None makes a level follow the
      schedule (ours before). ``predict`` (evaluation) uses ``exploration_rate`` at every level,
      so ``evaluate(exploration_rate=...)`` sets one epsilon for all, as the authors evaluated.
    - *Sub-goals already reached* (``exclude_reached``). Paper and authors: valid. Default False;
      True: not valid (ours, optional: such a choice teaches nothing and costs a decision).
    - Not reproduced: the authors' proxy has an extra 20-unit layer (ours is as wide as the others).

    :param policy: policy class or alias ("CnnPolicy", "MlpPolicy", "MultiInputPolicy": all
        :class:`HIEMPolicy`)
    :param env: an ``ObjectSearch-v0`` env (or VecEnv, or its registered id)
    :param learning_rate: RMSProp learning rate (1e-4 in the paper), constant or schedule
    :param buffer_size: replay capacity in transitions, all envs together, as SB3's (10,000 in the
        authors' code): each env keeps ``max(buffer_size // n_envs, 1)``
    :param learning_starts: steps of uniformly random acting before the first update
    :param batch_size: minibatch size of every update (64)
    :param tau: soft update coefficient of the target networks (1 = hard copy)
    :param gamma: discount factor (0.99)
    :param train_freq: update every ``train_freq`` steps (100 in the authors' code) or
        ``(n, "episode")``
    :param gradient_steps: gradient steps per update (-1: as many as env steps collected)
    :param replay_buffer_class: replay buffer class (default :class:`HIEMReplayBuffer`)
    :param replay_buffer_kwargs: extra replay buffer arguments
    :param target_update_interval: env steps between target network updates (100,000)
    :param exploration_fraction: fraction of ``learn``'s steps over which epsilon decays; None
        (default): over ``exploration_decay_episodes`` episodes (the authors')
    :param exploration_initial_eps: initial epsilon
    :param exploration_final_eps: final epsilon (0.1)
    :param alpha_initial: initial probability of acting with the proxy
    :param alpha_final: final probability of acting with the proxy
    :param alpha_fraction: fraction of ``learn``'s steps over which alpha decays linearly; None
        (default): the authors' episode schedule (``alpha_warmup_episodes``, ``alpha_decay_episodes``)
    :param alpha_warmup_episodes: episodes at ``alpha_initial`` before alpha decays (100)
    :param alpha_decay_episodes: episodes over which alpha then falls to ``alpha_final`` (10,000)
    :param exploration_decay_episodes: episodes over which epsilon falls to its final value (10,000)
    :param high_exploration_rate: constant epsilon of the high level in training (0.1, the
        authors'); None: the scheduled epsilon
    :param proxy_exploration_rate: constant epsilon of the proxy in training (0.1, the authors');
        None: the scheduled epsilon
    :param option_end: "invalid" (the sub-goal not visible in the last 4 frames ends the option,
        the authors') or "lost" (not in the current frame)
    :param random_option_end: "new_sight" (the "random" option also ends when a sub-goal label
        comes into view that was in none of the earlier frames of the history) or "steps" (after
        ``max_option_steps`` only, the authors')
    :param proxy_terminal: "reached" (the proxy's episode ends only where the sub-goal is reached,
        the authors') or "reached_or_lost"
    :param termination_update: "head" (the authors': termination layer only, loss at s) or
        "trunk" (equation 5 at s' through the whole high-level net)
    :param beta_next_from: network giving beta' in U: "target" (the authors') or "online"
    :param beta_forced: beta' = 1 in U wherever the option ended on its own ("ends", default) or only
        where the sub-goal is no longer valid in s' ("invalid", the authors' HIEM code)
    :param low_random_rows: train Q_l^e on "random"-sub-goal rows too (False: the authors')
    :param exclude_reached: sub-goals already reached in the current frame are not valid choices
        (issue 11: under random acting 32% of chosen object sub-goals were; False: the paper's)
    :param variant: "hiem", "hiem-proxy" (alpha=0), "hiem-low" (alpha=1), "hiem-term"
        (termination fixed to 0) or "h-dqn" (termination 0 and alpha 1)
    :param use_termination: learn and use the termination head (overrides the variant)
    :param fixed_termination: beta' in the targets of a run without the termination head: 0 (the
        paper's term = 0: U bootstraps the running option) to 1 (U is the best valid sub-goal's value,
        the authors' h-DQN and HIEM-term code)
    :param fixed_alpha: constant alpha instead of the schedule (overrides the variant)
    :param max_option_steps: atomic actions after which an option ends (25)
    :param termination_margin: xi of the termination loss (0.005)
    :param deliberation_cost: value charged in the targets for each switch the termination head
        decides, and added to its margin (Harb et al. 2017, against one-step options; 0: the paper's)
    :param return_lower_bound: bound the extrinsic targets of Q_h^e and Q_l^e from below by the
        discounted return observed after each transition (lower-bound Q-learning; sound for the
        env's non-negative rewards): a success's value reaches the whole episode at once instead
        of one step per target-network copy (False: the paper's targets)
    :param hindsight_fraction: share of the replayed rows whose extrinsic target (the input and
        reward of Q_h^e and Q_l^e) is relabelled to another target of the scene, with the reward,
        termination and observed return the success rule gives it on the stored frames
        (:mod:`hiem_sb3.common.hindsight`; 0: the paper's). Sub-goals and the proxy are untouched
    :param future_fraction: share of the relabelled rows that take a target their episode reached
    :param termination_value: V(s') of the termination advantage: "greedy" (max over valid
        sub-goals, the paper's) or "behaviour" (the epsilon-greedy high level's expectation)
    :param intrinsic_threshold: sub-goal share of the image giving intrinsic reward, one for all
        labels or one per label id (default: from ``approach_share`` and ``approach_fraction``)
    :param approach_share: the default intrinsic threshold's cap
    :param approach_fraction: the default intrinsic threshold's share of the largest image
        share each label reaches in the env (``label_best_shares``)
    :param max_grad_norm: gradient norm clipping of each network (40)
    :param concurrent_learner: do the gradient steps in a forked process beside the acting one
        (:mod:`hiem_sb3.common.concurrent`; CPU, Linux or macOS): the same sampling and updates,
        with the acting policy one update period (``train_freq``) behind the serial one
    :param num_threads: calls ``torch.set_num_threads`` (process-wide) at construction: None
        (auto) = 1 thread unless OMP_NUM_THREADS / MKL_NUM_THREADS is set; 0 = leave torch alone
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: log directory for TensorBoard
    :param policy_kwargs: policy arguments (``net_arch``, ``resolution``, ``subgoal_label_ids``...)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": HIEMPolicy,
        "MlpPolicy": HIEMPolicy,
        "MultiInputPolicy": HIEMPolicy,
    }
    policy: HIEMPolicy
    exploration_schedule: Schedule
    # saved before issue 18 ("random_option_end") and issue 22 ("fixed_termination", "beta_forced")
    attributes_before: ClassVar[dict[str, Any]] = {
        "random_option_end": "steps",
        "fixed_termination": 0.0,
        "beta_forced": "ends",
    }

    def __init__(
        self,
        policy: str | type[HIEMPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 10_000,
        learning_starts: int = 1_000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 100,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        target_update_interval: int = 100_000,
        exploration_fraction: float | None = None,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.1,
        alpha_initial: float = 1.0,
        alpha_final: float = 0.0,
        alpha_fraction: float | None = None,
        alpha_warmup_episodes: int = 100,
        alpha_decay_episodes: int = 10_000,
        exploration_decay_episodes: int = 10_000,
        high_exploration_rate: float | None = 0.1,
        proxy_exploration_rate: float | None = 0.1,
        option_end: str = "invalid",
        random_option_end: str = "new_sight",
        proxy_terminal: str = "reached",
        termination_update: str = "head",
        beta_next_from: str = "target",
        beta_forced: str = "ends",
        low_random_rows: bool = False,
        exclude_reached: bool = False,
        variant: str = "hiem",
        use_termination: bool | None = None,
        fixed_termination: float = 0.0,
        fixed_alpha: float | None = None,
        max_option_steps: int = 25,
        termination_margin: float = 0.005,
        deliberation_cost: float = 0.0,
        return_lower_bound: bool = False,
        hindsight_fraction: float = 0.0,
        future_fraction: float = 0.5,
        termination_value: str = "greedy",
        intrinsic_threshold: float | np.ndarray | None = None,
        approach_share: float = 0.05,
        approach_fraction: float = 0.6,
        max_grad_norm: float = 40.0,
        concurrent_learner: bool = False,
        num_threads: int | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # every argument is checked before the env, the networks or the replay buffer is touched
        if variant not in VARIANTS:
            raise ValueError(f"unknown HIEM variant {variant!r}; valid variants: {', '.join(VARIANTS)}")
        for name, value, choices in (
            ("option_end", option_end, OPTION_ENDS),
            ("random_option_end", random_option_end, RANDOM_OPTION_ENDS),
            ("proxy_terminal", proxy_terminal, PROXY_TERMINALS),
            ("termination_update", termination_update, TERMINATION_UPDATES),
            ("beta_next_from", beta_next_from, BETA_SOURCES),
            ("beta_forced", beta_forced, BETA_FORCED),
            ("termination_value", termination_value, TERMINATION_VALUES),
        ):
            if value not in choices:
                raise ValueError(f"HIEM: unknown {name} {value!r}; valid choices: {', '.join(choices)}")
        ranges: tuple[tuple[str, Any, float | None, float | None, dict[str, Any]], ...] = (
            ("target_update_interval", target_update_interval, 1, None, {"integer": True}),
            ("exploration_fraction", exploration_fraction, 0, 1, {"low_open": True, "or_none": True}),
            ("exploration_initial_eps", exploration_initial_eps, 0, 1, {}),
            ("exploration_final_eps", exploration_final_eps, 0, 1, {}),
            ("alpha_initial", alpha_initial, 0, 1, {}),
            ("alpha_final", alpha_final, 0, 1, {}),
            ("alpha_fraction", alpha_fraction, 0, 1, {"or_none": True}),
            ("alpha_warmup_episodes", alpha_warmup_episodes, 0, None, {"integer": True}),
            ("alpha_decay_episodes", alpha_decay_episodes, 0, None, {"integer": True}),
            ("exploration_decay_episodes", exploration_decay_episodes, 0, None, {"integer": True}),
            ("high_exploration_rate", high_exploration_rate, 0, 1, {"or_none": True}),
            ("proxy_exploration_rate", proxy_exploration_rate, 0, 1, {"or_none": True}),
            ("fixed_alpha", fixed_alpha, 0, 1, {"or_none": True}),
            ("fixed_termination", fixed_termination, 0, 1, {}),
            ("max_option_steps", max_option_steps, 1, None, {"integer": True}),
            ("termination_margin", termination_margin, 0, None, {}),
            ("deliberation_cost", deliberation_cost, 0, None, {}),
            ("hindsight_fraction", hindsight_fraction, 0, 1, {}),
            ("future_fraction", future_fraction, 0, 1, {}),
            ("approach_share", approach_share, 0, 1, {"low_open": True}),
            ("approach_fraction", approach_fraction, 0, 1, {"low_open": True}),
            ("max_grad_norm", max_grad_norm, 0, None, {"low_open": True}),
        )
        for name, number, low, high, options in ranges:
            check_range("HIEM", name, number, low, high, **options)
        if intrinsic_threshold is not None:
            _as_threshold(intrinsic_threshold)
        if concurrent_learner:
            check_concurrent_learner(get_device(device))
        super().__init__(policy, env, **base_arguments(locals()))
        if _init_setup_model:  # on load the spaces and the threshold come from the saved model
            check_object_search_space(self.observation_space)
        self.variant = variant
        default_term, default_alpha = VARIANTS[variant]
        self.use_termination = default_term if use_termination is None else bool(use_termination)
        self.fixed_alpha = default_alpha if fixed_alpha is None else float(fixed_alpha)
        self.fixed_termination = float(fixed_termination)
        self.target_update_interval = target_update_interval
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.alpha_initial = alpha_initial
        self.alpha_final = alpha_final
        self.alpha_fraction = alpha_fraction
        self.alpha_warmup_episodes = alpha_warmup_episodes
        self.alpha_decay_episodes = alpha_decay_episodes
        self.exploration_decay_episodes = exploration_decay_episodes
        self.high_exploration_rate = high_exploration_rate
        self.proxy_exploration_rate = proxy_exploration_rate
        self.option_end = option_end
        self.random_option_end = random_option_end
        self.proxy_terminal = proxy_terminal
        self.termination_update = termination_update
        self.beta_next_from = beta_next_from
        self.beta_forced = beta_forced
        self.low_random_rows = low_random_rows
        self.exclude_reached = exclude_reached
        self._n_episodes = 0
        self.max_option_steps = max_option_steps
        self.termination_margin = termination_margin
        self.deliberation_cost = deliberation_cost
        self.return_lower_bound = return_lower_bound
        self.hindsight_fraction, self.future_fraction = float(hindsight_fraction), float(future_fraction)
        self.hindsight_targets: np.ndarray | None = None  # the scene's targets and thresholds, read at set-up
        self.hindsight_thresholds: np.ndarray | None = None
        self.approach_share = approach_share
        self.approach_fraction = approach_fraction
        self.max_grad_norm = max_grad_norm
        self.concurrent_learner = bool(concurrent_learner)
        self._learner: ConcurrentLearner | None = None
        self._due_target_updates = 0  # target copies for the learner's next request
        self.exploration_rate = exploration_initial_eps
        self.alpha = self._alpha_at(1.0)
        self.termination_value = termination_value
        if intrinsic_threshold is None and _init_setup_model:
            intrinsic_threshold = self._env_intrinsic_threshold()
        self.intrinsic_threshold: float | np.ndarray = _as_threshold(intrinsic_threshold)
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    @property
    def trains_proxy(self) -> bool:
        """Whether the proxy Q_l^i is ever used (alpha can be > 0), hence trained."""
        return self.fixed_alpha is None or self.fixed_alpha > 0.0

    @property
    def trains_low(self) -> bool:
        """Whether the extrinsic Q_l^e is ever used (alpha can be < 1), hence trained."""
        return self.fixed_alpha is None or self.fixed_alpha < 1.0

    def _env_intrinsic_threshold(self) -> float | np.ndarray:
        """ "Reached" = the share an object covers when the robot stands close to it.

        Per label: ``approach_fraction`` of the largest share the label reaches in the scene,
        at most ``approach_share``, from the env's ``label_best_shares`` where it has them;
        otherwise the env's ``success_threshold``.
        """
        if self.env is not None:
            try:
                best = self.env.get_attr("label_best_shares")[0]
                return default_intrinsic_thresholds(best, self.approach_share, self.approach_fraction)
            except AttributeError:
                pass
            try:
                return float(self.env.get_attr("success_threshold")[0])
            except AttributeError:
                pass
        raise ValueError(
            "intrinsic_threshold was not given and the env has neither `label_best_shares` nor "
            "`success_threshold`: pass intrinsic_threshold=<share of the image>"
        )

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        kwargs = dict(self.policy_kwargs)
        saved = getattr(self, "subgoal_label_ids", None)  # set by load(): the saved model's space, not today's default
        if saved is not None and "subgoal_label_ids" not in kwargs:
            kwargs["subgoal_label_ids"] = tuple(int(i) for i in saved)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **kwargs
        )
        self.policy = self.policy.to(self.device)
        if self.hindsight_fraction > 0:
            if self.hindsight_targets is None:  # load() brings them back with the model
                self.hindsight_targets, self.hindsight_thresholds = scene_task(self.env, "HIEM")
            self.replay_buffer_kwargs = {
                "target_ids": tuple(int(t) for t in self.hindsight_targets),
                "hindsight_fraction": self.hindsight_fraction,
                "future_fraction": self.future_fraction,
                **self.replay_buffer_kwargs,
            }
        if self.replay_buffer_class is None or issubclass(self.replay_buffer_class, HIEMReplayBuffer):
            # the samples carry each row's sub-goal channel, gathered from the uint8 frames
            ids = tuple(int(i) for i in self.policy.subgoal_label_ids)
            self.replay_buffer_kwargs = {"subgoal_label_ids": ids, **self.replay_buffer_kwargs}
        self._setup_replay(self.policy.n_subgoals)
        if np.ndim(self.intrinsic_threshold) == 1 and len(self.intrinsic_threshold) != self.n_labels:  # type: ignore[arg-type]
            raise ValueError(
                f"intrinsic_threshold has {len(self.intrinsic_threshold)} entries; "  # type: ignore[arg-type]
                f"it needs one per label ({self.n_labels})"
            )
        self.subgoal_label_ids = self.policy.subgoal_label_ids
        self.n_subgoals = self.policy.n_subgoals
        self.random_subgoal = self.policy.random_subgoal
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps,
            self.exploration_final_eps,
            1.0 if self.exploration_fraction is None else self.exploration_fraction,
        )
        self._reset_rollout_state()

    def _reset_rollout_state(self) -> None:
        self._last_valid = np.ones((self.n_envs, self.n_subgoals), dtype=bool)  # of the last _hierarchy_step
        self._train_state: HIEMState | None = None
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self._step_cache: dict[str, Any] = {}
        self._option_lengths: deque[int] = deque(maxlen=1000)
        self._option_successes: deque[bool] = deque(maxlen=1000)
        self._subgoal_counts = np.zeros(self.n_subgoals, dtype=np.int64)
        # how options end: the training loop's, and predict's (evaluations) apart
        self._options, self._eval_options = acting.OptionCounts(self.n_envs), acting.OptionCounts()
        self._n_calls = 0
        self._reduced_maps = acting.ReducedMaps()  # the training loop's, kept from step to step

    def _alpha_at(self, progress_remaining: float) -> float:
        """alpha of the step schedule at ``progress_remaining`` (a fraction None decays over all of ``learn``)."""
        if self.fixed_alpha is not None:
            return self.fixed_alpha
        fraction = 1.0 if self.alpha_fraction is None else self.alpha_fraction
        done = min((1.0 - progress_remaining) / max(fraction, 1e-8), 1.0)
        return self.alpha_initial + done * (self.alpha_final - self.alpha_initial)

    def _alpha_at_episode(self, episodes: int) -> float:
        """alpha of the authors' episode schedule after ``episodes`` finished episodes."""
        if self.fixed_alpha is not None:
            return self.fixed_alpha
        done = min(max(0, episodes - self.alpha_warmup_episodes) / max(self.alpha_decay_episodes, 1), 1.0)
        return self.alpha_initial + done * (self.alpha_final - self.alpha_initial)

    def _epsilon_at_episode(self, episodes: int) -> float:
        """epsilon of the authors' episode schedule after ``episodes`` finished episodes."""
        done = min(episodes / max(self.exploration_decay_episodes, 1), 1.0)
        return self.exploration_initial_eps + done * (self.exploration_final_eps - self.exploration_initial_eps)

    # ------------------------------------------------------------------- acting
    def initial_state(self, n_envs: int = 1) -> HIEMState:
        """An empty hierarchy state for ``n_envs`` envs (``predict`` makes one when ``state=None``).

        :param n_envs: number of envs
        """
        return acting.initial_state(n_envs, self.history, self.resolution, self.n_labels)

    @staticmethod
    def _push(state: HIEMState, frame: HIEMFrame, visible: np.ndarray, starts: np.ndarray) -> HIEMState:
        # Roll the history by one frame; an episode's first frame fills the whole history.
        return acting.push(state, frame, visible, starts)

    def _hierarchy(self, maps: acting.ReducedMaps | None = None) -> OptionHierarchy:
        """The acting hierarchy with this model's networks and current option rules.

        :param maps: the reduced maps kept from step to step (the training loop's), or None
        """
        return OptionHierarchy(
            policy=self.policy,
            device=self.device,
            subgoal_label_ids=self.subgoal_label_ids,
            random_subgoal=self.random_subgoal,
            intrinsic_threshold=self.intrinsic_threshold,
            n_labels=self.n_labels,
            option_end=self.option_end,
            random_option_end=self.random_option_end,
            max_option_steps=self.max_option_steps,
            exclude_reached=self.exclude_reached,
            use_termination=self.use_termination,
            maps=maps,
            head_margin=self.termination_margin + self.deliberation_cost,
        )

    def _valid_mask(self, visible: np.ndarray, shares: np.ndarray) -> np.ndarray:
        """Valid sub-goals (:meth:`OptionHierarchy.valid_mask <hiem_sb3.hiem.acting.OptionHierarchy.valid_mask>`).

        :param visible: ``(n, T, L)`` labels visible in each frame of the history
        :param shares: ``(n, L)`` label shares of the current (last) frame
        """
        return self._hierarchy().valid_mask(visible, shares)

    def _forced_end(
        self, shares: np.ndarray, subgoal: np.ndarray, option_steps: np.ndarray, visible: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """Option ends not decided by the termination head: reached, lost, ended
        (:meth:`OptionHierarchy.forced_end <hiem_sb3.hiem.acting.OptionHierarchy.forced_end>`).

        :param shares: label shares of the current frame ``(n, L)``
        :param subgoal: running sub-goal per env
        :param option_steps: atomic actions taken in the running option
        :param visible: labels visible in each frame of the history ending with the current one ``(n, T, L)``
        """
        return self._hierarchy().forced_end(shares, subgoal, option_steps, visible)

    def _hierarchy_step(
        self,
        obs: dict[str, np.ndarray],
        state: HIEMState,
        episode_start: np.ndarray,
        deterministic: bool,
        epsilon: float,
        alpha: float,
        record: bool = False,
        high_epsilon: float | None = None,
        proxy_epsilon: float | None = None,
    ) -> tuple[np.ndarray, HIEMState]:
        """One atomic action per env (:meth:`OptionHierarchy.step <hiem_sb3.hiem.acting.OptionHierarchy.step>`).

        ``epsilon`` explores the extrinsic low level, ``high_epsilon`` / ``proxy_epsilon`` (None:
        ``epsilon``) the high level and the proxy; ``record`` counts the options that end and the
        sub-goals chosen for the rollout logs.
        """
        frame, shares = self._frame(obs)
        stats = OptionRecord(self._option_lengths, self._option_successes, self._subgoal_counts) if record else None
        hierarchy = self._hierarchy(getattr(self, "_reduced_maps", None) if record else None)
        counts = getattr(self, "_options" if record else "_eval_options", None)
        actions, state, self._last_valid = hierarchy.step(
            frame,
            shares,
            state,
            episode_start,
            deterministic,
            epsilon,
            alpha,
            stats,
            high_epsilon,
            proxy_epsilon,
            counts,
        )
        return actions, state

    def predict(  # type: ignore[override]
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, HIEMState]:
        """Act with the hierarchy; ``state`` carries sub-goal, option length and frame history.

        Works for one raw observation or a VecEnv batch. Pass the returned state back in, with
        ``episode_start`` True where an episode began (as ``evaluate_policy`` does).
        ``deterministic=True`` is greedy at both levels (the termination fires above 0.5; the
        low level uses the proxy when the current alpha > 0.5). Greedy acting can loop forever in a
        deterministic env where aliased inputs map to the same action; ``deterministic=False``
        with ``model.exploration_rate = 0.05`` (the DQN paper's evaluation epsilon) is the protocol
        of the studio learning test, which also reports the greedy figure.

        :param observation: ``ObjectSearch-v0`` observation (a dict, batched or not)
        :param state: the previous :class:`HIEMState` (None at the start)
        :param episode_start: per env, whether ``observation`` starts an episode
        :param deterministic: greedy actions
        :return: actions and the new :class:`HIEMState`
        """
        obs, hstate, starts, vectorized = self._predict_inputs(observation, state, episode_start, HIEMState)
        actions, hstate = self._hierarchy_step(
            obs,
            hstate,
            starts,
            deterministic,
            epsilon=self.exploration_rate,
            alpha=self.alpha,
        )
        if not vectorized:
            return actions[0], hstate
        return actions, hstate

    def subgoal_labels(self, state: tuple[np.ndarray, ...]) -> np.ndarray:
        """Decode a state's running sub-goal per env into a label id (-1: "random" or none yet).

        :param state: a :class:`HIEMState` returned by :meth:`predict`
        :return: int64 ``(n_envs,)`` label ids
        """
        subgoal = np.asarray(HIEMState(*state).subgoal)
        ids = np.asarray([*self.subgoal_label_ids, -1], dtype=np.int64)
        return np.where(subgoal >= 0, ids[np.maximum(subgoal, 0)], -1)

    def subgoal_name(self, subgoal: int) -> str:
        """Human-readable name of a sub-goal index ("random" for the backup sub-goal)."""
        if subgoal == self.random_subgoal:
            return "random"
        label = self.subgoal_label_ids[subgoal]
        try:
            from hiem_envs.scenes.catalogue import LABELS

            return LABELS[label]
        except (ImportError, IndexError):  # pragma: no cover
            return f"label_{label}"

    # -------------------------------------------------------- rollout collection
    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._last_obs is not None and self._train_state is not None
        warmup = self.num_timesteps < learning_starts
        starts = self._episode_starts
        actions, state = self._hierarchy_step(
            self._last_obs,  # type: ignore[arg-type]
            self._train_state,
            starts,
            deterministic=False,
            epsilon=1.0 if warmup else self.exploration_rate,
            alpha=self.alpha,
            record=True,
            high_epsilon=1.0 if warmup else self.high_exploration_rate,
            proxy_epsilon=1.0 if warmup else self.proxy_exploration_rate,
        )
        self._train_state = state
        self._step_cache = {
            "frame": HIEMFrame(
                state.seg[:, -1],
                state.depth[:, -1],
                np.asarray(self._last_obs["target"]).reshape(-1),
            ),  # type: ignore[index]
            "valid": self._last_valid,
            "subgoal": state.subgoal.copy(),
            "option_steps": state.option_steps.copy(),
        }
        return actions, actions

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        assert isinstance(new_obs, dict) and self._train_state is not None
        frame, shares = self._frame(self._next_observations(new_obs, dones, infos))
        cache = self._step_cache
        subgoal = cache["subgoal"]
        visible_next = np.concatenate([self._train_state.visible[:, 1:], (shares > 0)[:, None]], axis=1)
        reached, lost, forced = self._forced_end(shares, subgoal, cache["option_steps"], visible_next)
        terminated = self._terminated(dones, infos)
        assert isinstance(replay_buffer, HIEMReplayBuffer)
        replay_buffer.add(
            cache["frame"],
            frame,
            buffer_action,
            reward,
            dones,
            infos,
            subgoal=subgoal,
            intrinsic_reward=intrinsic_reward(shares, subgoal, self.subgoal_label_ids, self.intrinsic_threshold),
            forced_end=forced,
            proxy_done=reached | terminated | (lost if self.proxy_terminal == "reached_or_lost" else False),
            valid=cache["valid"],
            next_valid=self._valid_mask(visible_next, shares),
            hits=self._hits(shares),
        )
        self._n_episodes += int(np.sum(dones))
        # options cut by the episode's end
        for j in np.flatnonzero(np.asarray(dones, dtype=bool) & (subgoal >= 0)):
            self._option_lengths.append(int(cache["option_steps"][j]))
            self._option_successes.append(bool(reached[j]))
        self._last_obs = new_obs
        self._episode_starts = np.asarray(dones, dtype=bool).copy()

    def _hits(self, shares: np.ndarray) -> np.ndarray | None:
        """The scene targets each next frame shows at their success threshold (for hindsight relabelling)."""
        if self.hindsight_targets is None or self.hindsight_thresholds is None:
            return None
        return hit_masks(shares, self.hindsight_targets, self.hindsight_thresholds)

    def _on_step(self) -> None:
        """Update target networks, epsilon and alpha after each env step (as SB3's DQN)."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            if self._learner is not None:
                self._due_target_updates += 1  # the learner's targets are the ones in use
            else:
                self._update_targets()
        if self.exploration_fraction is None:
            self.exploration_rate = self._epsilon_at_episode(self._n_episodes)
        else:
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        if self.alpha_fraction is None:
            self.alpha = self._alpha_at_episode(self._n_episodes)
        else:
            self.alpha = self._alpha_at(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)
        self.logger.record("rollout/alpha", self.alpha)

    def dump_logs(self) -> None:
        """Add the hierarchy's statistics to SB3's rollout logs."""
        if self._option_lengths:
            self.logger.record("rollout/option_length_mean", float(np.mean(self._option_lengths)))
            self.logger.record("rollout/intrinsic_success_rate", float(np.mean(self._option_successes)))
        total = self._subgoal_counts.sum()
        if total > 0:
            for k in np.flatnonzero(self._subgoal_counts):
                self.logger.record(
                    f"subgoals/{self.subgoal_name(int(k))}",
                    self._subgoal_counts[k] / total,
                )
            self._subgoal_counts[:] = 0
        super().dump_logs()

    # ----------------------------------------------------------------- learning
    def _update_targets(self) -> None:
        """Move the target networks towards the online ones (a copy at ``tau=1``)."""
        for online, target in self.policy.network_pairs():
            polyak_update(online.parameters(), target.parameters(), self.tau)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """Sample the replay buffer and update Q_h^e + termination, Q_l^e and Q_l^i (those not frozen).

        With ``concurrent_learner`` the updates run in the learner process: this draws the batches,
        collects the previous request (whose weights act from now on) and sends the next.
        """
        if self.concurrent_learner:
            logs = self._train_concurrently(gradient_steps, batch_size)
        else:
            self._update_learning_rate(self.policy.optimizers())
            logs = self._gradient_steps(sample_ahead(self.replay_buffer, gradient_steps, batch_size))
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self._record_losses(logs)

    def _record_losses(self, logs: dict[str, list[float]] | None) -> None:
        for key, values in (logs or {}).items():
            if values:  # a frozen proxy has no loss to log
                self.logger.record(f"train/{key}", float(np.mean(values)))

    def _train_concurrently(self, gradient_steps: int, batch_size: int) -> dict[str, list[float]] | None:
        """One update period through the learner process (started, by a fork, at the first)."""
        if self._learner is None:
            check_concurrent_learner(self.device)  # again: a loaded model may have moved to a GPU
            self._learner = ConcurrentLearner(self, gradient_steps, batch_size)
        lr = float(self.lr_schedule(self._current_progress_remaining))
        self.logger.record("train/learning_rate", lr)
        settings = {
            "_current_progress_remaining": self._current_progress_remaining,
            "exploration_rate": self.exploration_rate,
            "num_timesteps": self.num_timesteps,
        }
        logs = self._learner.step(self, gradient_steps, batch_size, lr, settings, self._due_target_updates)
        self._due_target_updates = 0
        return logs

    def _close_learner(self) -> None:
        """End the learner process, first bringing this process's networks and optimisers to its state."""
        learner, self._learner = self._learner, None
        if learner is not None:
            self._record_losses(learner.close(self))
            for _ in range(self._due_target_updates):  # copies that fell due after the last request
                self._update_targets()
            self._due_target_updates = 0

    def get_parameters(self) -> dict[str, dict[str, Any]]:
        """SB3's, after the learner's state (for a ``save`` during ``learn``) has been pulled in."""
        if self._learner is not None:
            self._record_losses(self._learner.pull_state(self))
        return super().get_parameters()

    def _gradient_steps(self, batches: Iterator[Any]) -> dict[str, list[float]]:
        """One update of every network that learns per batch (:class:`HIEMReplayBufferSamples`); the losses.

        The gradients come from :func:`hiem_sb3.hiem.fused.gradient_step` where it serves the model
        (the same math, by hand), else from autograd on :meth:`compute_losses`.
        """
        self.policy.set_training_mode(True)
        logs: dict[str, list[float]] = {
            "high_loss": [],
            "termination_loss": [],
            "low_loss": [],
            "proxy_loss": [],
        }
        by_hand = fused.supports(self)
        learns = fused.learning_parts(self.policy) if by_hand else None
        steppers = {}  # per network: how its gradient is clipped and the network stepped
        for data in batches:
            losses, learning = fused.gradient_step(self, data, learns) if by_hand else self._autograd_step(data)
            for net in learning:
                if id(net) not in steppers:
                    steppers[id(net)] = self._stepper(net)
                steppers[id(net)]()
            for key, value in losses.items():
                logs[key].append(float(value.detach()))
        return logs

    def _stepper(self, net: th.nn.Module) -> Callable[[], None]:
        """Clip ``net``'s gradient and step its optimiser: the termination layer's gradient on its own
        under the authors' termination update; by one call on FlatRMSprop's flat buffers where it can.

        :param net: one of the policy's networks (high level, Q_l^e or proxy)
        """
        optimizer = self._optimizer_of(net)
        head: list[th.nn.Parameter] = []
        if net is self.policy.high and self.termination_update == "head":
            head, rest = self._high_param_groups()
        split = None
        if head and isinstance(optimizer, FlatRMSprop) and len(optimizer.param_groups) == 1:
            params = optimizer.param_groups[0]["params"]
            ids = {id(p) for p in head}
            if {id(p) for p in params[-len(head) :]} == ids:  # the head's gradient: the flat buffer's tail
                split = sum(p.numel() for p in params[: -len(head)])

        def step() -> None:
            if isinstance(optimizer, FlatRMSprop) and (not head or split is not None):
                if optimizer.clip_and_step(self.max_grad_norm, split):
                    return
            if head:
                clip_grad_norm_(rest, self.max_grad_norm)
                clip_grad_norm_(head, self.max_grad_norm)
            else:
                clip_grad_norm_(net.parameters(), self.max_grad_norm)
            optimizer.step()

        return step

    def _optimizer_of(self, net: th.nn.Module) -> th.optim.Optimizer:
        policy = self.policy
        return {id(policy.high): policy.optimizer_high, id(policy.low): policy.optimizer_low}.get(
            id(net), policy.optimizer_proxy
        )

    def _autograd_step(self, data: Any) -> tuple[dict[str, th.Tensor], list[th.nn.Module]]:
        """The gradients of :meth:`compute_losses` by autograd; the losses and the networks that learn."""
        losses = self.compute_losses(data)
        zero = th.zeros((), device=self.device)
        nets = [
            (self.policy.high, losses["high_loss"] + losses["termination_loss"]),
            (self.policy.low, losses["low_loss"]),
            (self.policy.proxy, losses.get("proxy_loss", zero)),
        ]
        learning = [(net, loss) for net, loss in nets if loss.requires_grad]
        for optimizer in self.policy.optimizers():
            optimizer.zero_grad()
        if learning:
            # the three networks share no parameter, so one backward of the sum gives each its own gradient
            th.stack([loss for _, loss in learning]).sum().backward()
        return losses, [net for net, _ in learning]

    def _high_param_groups(self) -> tuple[list[th.nn.Parameter], list[th.nn.Parameter]]:
        """The high level's parameters: the termination head's, and the rest."""
        head = list(self.policy.high.term_head.parameters())
        ids = {id(p) for p in head}
        return head, [p for p in self.policy.high.parameters() if id(p) not in ids]

    def compute_losses(self, data: Any) -> dict[str, th.Tensor]:
        """The four losses of equations (3)-(6) on a batch (:class:`HIEMReplayBufferSamples`).

        The networks are evaluated here; the equations are :mod:`hiem_sb3.hiem.losses`'. A frozen
        proxy (:meth:`init_from` with ``freeze``) gets no ``"proxy_loss"``: it is not computed.

        :param data: a replay batch (:class:`~hiem_sb3.common.buffers.HIEMReplayBufferSamples`)
        """
        values = self._batch_values(data)
        if not self.use_termination:  # beta' fixed, 0 by default (the paper's term = 0)
            beta_u = th.full_like(values.q_next, self.fixed_termination).detach()
        elif self.beta_next_from == "target":
            beta_u = values.beta_next_target
        else:
            beta_u = values.beta_next.detach()
        with th.no_grad():
            switch_cost = self.deliberation_cost if self.use_termination else 0.0
            q_next = values.q_next.detach()
            bound = self.return_lower_bound
            forced = self.beta_forced == "ends"
            target_r = batch_target(data, values.q_next_target, q_next, beta_u, self.gamma, switch_cost, bound, forced)
        is_object = (data.subgoals != self.random_subgoal).float()
        losses = {
            "high_loss": F.mse_loss(chosen(values.q, data.subgoals), target_r),
            "termination_loss": self._termination_loss(data, values),
            "low_loss": self._low_loss(data, values, target_r, is_object),
        }
        if not any(p.requires_grad for p in self.policy.proxy.parameters()):
            return losses  # a frozen proxy (staged training): nothing to compute
        losses["proxy_loss"] = self._proxy_loss(data, values, is_object)
        return losses

    def _batch_values(self, data: Any) -> _BatchValues:
        """The high level's values on a batch, and the sub-goal channels of s and s'."""
        policy, batch = self.policy, data.subgoals.shape[0]
        both = shared_history(data.seg, data.next_seg)
        if both is not None:  # the buffer's s and s' share T - 1 frames: reduce each frame once
            maps = policy.high.reduce_maps(both)
            with th.no_grad():
                maps_target = policy.high_target.reduce_maps(both)[:, 1:]
            maps_pair = th.cat([maps[:, :-1], maps[:, 1:]])
            channels = policy.subgoal_channel(both, data.subgoals)
            channel, next_channel = channels[:, :-1], channels[:, 1:]
        else:
            maps_pair = policy.high.reduce_maps(th.cat([data.seg, data.next_seg]))
            with th.no_grad():
                maps_target = policy.high_target.reduce_maps(data.next_seg)
            channel = policy.subgoal_channel(data.seg, data.subgoals)
            next_channel = policy.subgoal_channel(data.next_seg, data.subgoals)
        features = policy.high.fuse(
            maps_pair, th.cat([data.depth, data.next_depth]), th.cat([data.target, data.target])
        )
        q_both = policy.high.q_head(features)
        q, q_next = q_both[:batch], q_both[batch:]
        with th.no_grad():
            q_next_target, beta_next_target = policy.high_target.heads(
                policy.high_target.fuse(maps_target, data.next_depth, data.target)
            )
        if self.use_termination:
            beta_next = policy.high.termination(features[batch:])  # online, with gradient ("trunk")
        else:
            beta_next = th.zeros_like(q_next)
        return _BatchValues(features, q, q_next, beta_next, q_next_target, beta_next_target, channel, next_channel)

    def _termination_loss(self, data: Any, values: _BatchValues) -> th.Tensor:
        """Equation 5 at s' (``termination_update="trunk"``) or the authors' head loss at s."""
        if not self.use_termination:
            return th.zeros((), device=self.device)
        margin = self.termination_margin + self.deliberation_cost
        if self.termination_update == "head":
            # the authors': the termination layer alone learns, from the trunk's features at s
            beta_s = self.policy.high.termination(values.features[: len(values.q)].detach())
            weights = chosen(data.valid, data.subgoals).float()
            return head_termination_loss(beta_s, values.q, data.subgoals, data.valid, weights, margin)
        weights = termination_weights(data.dones, data.forced_ends, chosen(data.next_valid, data.subgoals))
        epsilon = self.exploration_rate if self.termination_value == "behaviour" else 0.0
        return termination_loss(
            values.beta_next, values.q_next, data.subgoals, data.next_valid, weights, margin, epsilon
        )

    def _low_loss(self, data: Any, values: _BatchValues, target_r: th.Tensor, is_object: th.Tensor) -> th.Tensor:
        """Q_l^e's loss towards the extrinsic target R (equation 4)."""
        if not self.trains_low:
            return th.zeros((), device=self.device)
        q_low = chosen(self.policy.low(values.channel, data.depth, data.target), data.actions)
        if self.low_random_rows:
            return F.mse_loss(q_low, target_r)
        return weighted_mse(q_low, target_r, is_object)  # the "random" sub-goal never acts with Q_l^e

    def _proxy_loss(self, data: Any, values: _BatchValues, is_object: th.Tensor) -> th.Tensor:
        """Q_l^i's double-DQN loss on intrinsic reward (equation 6), over the object sub-goals' rows."""
        policy = self.policy
        if not (self.trains_proxy and is_object.sum() > 0):
            return th.zeros((), device=self.device)
        with th.no_grad():
            best = policy.proxy(values.next_channel, data.next_depth).argmax(dim=1)
            q_next = chosen(policy.proxy_target(values.next_channel, data.next_depth), best)
            target_i = intrinsic_target(data.intrinsic_rewards, data.proxy_dones, q_next, self.gamma)
        q_proxy = chosen(policy.proxy(values.channel, data.depth), data.actions)
        return weighted_mse(q_proxy, target_i, is_object)

    # --------------------------------------------------------------- save / load
    def _excluded_save_params(self) -> list[str]:
        excluded = ["_last_valid", "_learner", "_due_target_updates", "_reduced_maps", "_options", "_eval_options"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return [
            "policy",
            "policy.optimizer_high",
            "policy.optimizer_low",
            "policy.optimizer_proxy",
        ], []

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HIEM",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> Self:
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        finally:
            # the updates in flight finish, and this process gets the learner's optimisers and targets
            self._close_learner()


__all__ = [
    "HIEM",
    "HISTORY_LENGTH",
    "VARIANTS",
    "HIEMState",
    "head_termination_loss",
    "high_level_target",
    "termination_loss",
]
