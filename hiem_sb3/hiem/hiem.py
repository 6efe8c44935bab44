"""HIEM: hierarchical policy with intrinsic-extrinsic modelling, as an SB3 off-policy algorithm."""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Iterator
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
from hiem_sb3.common.frames import push_frame
from hiem_sb3.common.hindsight import hit_masks, scene_task
from hiem_sb3.common.off_policy import ObjectSearchOffPolicyAlgorithm, check_range
from hiem_sb3.common.optim import clip_grad_norm_
from hiem_sb3.common.subgoals import (
    HISTORY_LENGTH,
    RANDOM_OPTION_ENDS,
    appeared_subgoals,
    default_intrinsic_thresholds,
    intrinsic_reward,
    subgoal_shares,
    subgoal_thresholds,
    valid_subgoal_mask,
)
from hiem_sb3.hiem.policies import (
    HIEMPolicy,
    check_object_search_space,
    masked_argmax,
    masked_max,
)

TERMINATION_VALUES = ("greedy", "behaviour")
#: option_end choices: not valid in the last 4 frames (the authors'), not in the current frame (ours before)
OPTION_ENDS = ("invalid", "lost")
#: proxy_terminal choices: reached only (the authors'), reached or lost (ours before)
PROXY_TERMINALS = ("reached", "reached_or_lost")
#: termination_update choices: the head only, loss at s (the authors'), the whole net at s' (ours before)
TERMINATION_UPDATES = ("head", "trunk")
#: beta_next_from choices: the target network (the authors'), the online network (ours before)
BETA_SOURCES = ("target", "online")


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


class HIEMState(NamedTuple):
    """The hierarchy carried through ``predict``'s ``state``, one row per env.

    ``subgoal`` is the running sub-goal index (``-1`` before the first choice); decode it with
    :meth:`HIEM.subgoal_labels`.
    """

    subgoal: np.ndarray  # (n,) int64
    option_steps: np.ndarray  # (n,) int64, atomic actions taken in the running option
    episode_steps: np.ndarray  # (n,) int64
    seg: np.ndarray  # (n, T, r, r, L) uint8 frame history (channels last)
    depth: np.ndarray  # (n, T, r, r) uint8
    visible: np.ndarray  # (n, T, L) bool, label visible in each frame of the history


def high_level_target(
    q_next_target: th.Tensor,
    q_next_online: th.Tensor,
    beta_next: th.Tensor,
    subgoals: th.Tensor,
    next_valid: th.Tensor,
    forced_ends: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    gamma: float,
    switch_cost: float = 0.0,
) -> tuple[th.Tensor, th.Tensor]:
    """R_1^e = r^e + gamma (1 - done) U(g, sg, s'), shared by Q_h^e and Q_l^e (equations 3-4).

    U = (1 - beta') Q'_h(s', sg) + beta' Q'_h(s', sg*), sg* = argmax over valid sub-goals of the
    online Q_h(s', .) (double DQN); beta' = term(s', sg), forced to 1 where the option ended
    anyway or sg is no longer valid in s'. ``switch_cost`` (a deliberation cost, Harb et al. 2017)
    is charged where the termination head chose to switch: U -= beta' * switch_cost there.

    :param q_next_target: target-network Q_h(s', .), ``(B, G)``
    :param q_next_online: online Q_h(s', .), ``(B, G)``
    :param beta_next: termination probability of each sub-goal in s', ``(B, G)``
    :param subgoals: running sub-goal, ``(B,)``
    :param next_valid: valid sub-goals in s', ``(B, G)`` bool
    :param forced_ends: 1 where the option ended at s' regardless of the termination head
    :param rewards: extrinsic rewards ``(B,)``
    :param dones: episode terminated ``(B,)``
    :param gamma: discount
    :param switch_cost: value lost by a switch the termination head decides (0: the paper's)
    :return: the target R ``(B,)`` and U ``(B,)``
    """
    sg = subgoals.long().unsqueeze(1)
    beta = beta_next.gather(1, sg).squeeze(1)
    still_valid = next_valid.gather(1, sg).squeeze(1)
    chosen = still_valid & (forced_ends < 0.5)
    beta = th.where(chosen, beta, th.ones_like(beta))
    best = masked_argmax(q_next_online, next_valid).unsqueeze(1)
    u = (1.0 - beta) * q_next_target.gather(1, sg).squeeze(1) + beta * q_next_target.gather(1, best).squeeze(1)
    u = u - switch_cost * beta * chosen.to(u.dtype)
    return rewards + gamma * (1.0 - dones) * u, u


def head_termination_loss(
    beta: th.Tensor,
    q: th.Tensor,
    subgoals: th.Tensor,
    valid: th.Tensor,
    weights: th.Tensor,
    margin: float,
) -> th.Tensor:
    """The authors' termination loss, taken at s with the sub-goals valid at s.

    With f = Q_h(s, sg) - max over valid sg' of Q_h(s, sg') + xi (no gradient): beta * f where
    f >= 0 (continuing is worth it: push beta down), else (1 - beta) * (-f) (push beta up),
    averaged over the rows with weight 1.

    :param beta: termination probabilities at s with gradient, ``(B, G)``
    :param q: online Q_h(s, .), ``(B, G)`` (detached here)
    :param subgoals: running sub-goal, ``(B,)``
    :param valid: valid sub-goals in s, ``(B, G)``
    :param weights: 1 for the rows that count
    :param margin: xi
    """
    sg = subgoals.long().unsqueeze(1)
    q = q.detach()
    f = q.gather(1, sg).squeeze(1) - masked_max(q, valid) + margin
    b = beta.gather(1, sg).squeeze(1)
    loss = th.where(f >= 0, b * f, (1.0 - b) * (-f))
    return (loss * weights).sum() / weights.sum().clamp(min=1.0)


def termination_loss(
    beta_next: th.Tensor,
    q_next: th.Tensor,
    subgoals: th.Tensor,
    next_valid: th.Tensor,
    weights: th.Tensor,
    margin: float,
    epsilon: float = 0.0,
) -> th.Tensor:
    """Termination objective (equation 5): beta(s', sg) * (Q_h(s', sg) - V(s') + xi), averaged.

    V(s') = (1 - epsilon) max + epsilon mean over the valid sub-goals: the value of the
    epsilon-greedy high level (epsilon 0: the greedy one, the paper's). Gradients flow only through
    beta: where continuing is worth more than switching (advantage + xi > 0) beta is pushed down.

    :param beta_next: termination probabilities in s' with gradient, ``(B, G)``
    :param q_next: online Q_h(s', .), ``(B, G)`` (detached here)
    :param subgoals: running sub-goal, ``(B,)``
    :param next_valid: valid sub-goals in s', ``(B, G)``
    :param weights: 1 where the termination head decides (option not ended anyway, episode on)
    :param margin: xi, a small cost of switching (0.005 in the paper)
    :param epsilon: exploration rate of the high level whose value V is
    """
    sg = subgoals.long().unsqueeze(1)
    q_next = q_next.detach()
    valid = next_valid.float()
    mean = (q_next * valid).sum(1) / valid.sum(1).clamp(min=1.0)
    value = (1.0 - epsilon) * masked_max(q_next, next_valid) + epsilon * mean
    advantage = q_next.gather(1, sg).squeeze(1) - value + margin
    beta = beta_next.gather(1, sg).squeeze(1)
    return (beta * advantage * weights).sum() / weights.sum().clamp(min=1.0)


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
      ``"invalid"`` (theirs); ``"lost"``: as soon as it leaves the current frame (ours before).
      The "random" option (``random_option_end``). Authors: ``max_option_steps`` random actions.
      Default ``"new_sight"``: it also ends as soon as a sub-goal comes into view (issue 18, the
      oracle ceiling in README's "oracle decomposition"); ``"steps"``: theirs.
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
    :param low_random_rows: train Q_l^e on "random"-sub-goal rows too (False: the authors')
    :param exclude_reached: sub-goals already reached in the current frame are not valid choices
        (issue 11: under random acting 32% of chosen object sub-goals were; False: the paper's)
    :param variant: "hiem", "hiem-proxy" (alpha=0), "hiem-low" (alpha=1), "hiem-term"
        (termination fixed to 0) or "h-dqn" (termination 0 and alpha 1)
    :param use_termination: learn and use the termination head (overrides the variant)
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
    attributes_before: ClassVar[dict[str, Any]] = {"random_option_end": "steps"}  # saved before issue 18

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
        low_random_rows: bool = False,
        exclude_reached: bool = False,
        variant: str = "hiem",
        use_termination: bool | None = None,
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
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            replay_buffer_class,
            replay_buffer_kwargs,
            num_threads,
            stats_window_size,
            tensorboard_log,
            policy_kwargs,
            verbose,
            seed,
            device,
        )
        if _init_setup_model:  # on load the spaces and the threshold come from the saved model
            check_object_search_space(self.observation_space)
        self.variant = variant
        default_term, default_alpha = VARIANTS[variant]
        self.use_termination = default_term if use_termination is None else bool(use_termination)
        self.fixed_alpha = default_alpha if fixed_alpha is None else float(fixed_alpha)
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
        self._n_calls = 0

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

    # --------------------------------------------------------------- observations
    def initial_state(self, n_envs: int = 1) -> HIEMState:
        """An empty hierarchy state for ``n_envs`` envs (``predict`` makes one when ``state=None``)."""
        t, r, n_labels = self.history, self.resolution, self.n_labels
        return HIEMState(
            subgoal=np.full(n_envs, -1, dtype=np.int64),
            option_steps=np.zeros(n_envs, dtype=np.int64),
            episode_steps=np.zeros(n_envs, dtype=np.int64),
            seg=np.zeros((n_envs, t, r, r, n_labels), dtype=np.uint8),
            depth=np.zeros((n_envs, t, r, r), dtype=np.uint8),
            visible=np.zeros((n_envs, t, n_labels), dtype=bool),
        )

    @staticmethod
    def _push(state: HIEMState, frame: HIEMFrame, visible: np.ndarray, starts: np.ndarray) -> HIEMState:
        # Roll the history by one frame; an episode's first frame fills the whole history.
        return HIEMState(*push_frame(state, frame, visible, starts))

    def _valid_mask(self, visible: np.ndarray, shares: np.ndarray) -> np.ndarray:
        """Valid sub-goals: visible in the frame history (+ "random"), less the reached ones if
        ``exclude_reached``.

        :param visible: ``(n, T, L)`` labels visible in each frame of the history
        :param shares: ``(n, L)`` label shares of the current (last) frame
        """
        valid = valid_subgoal_mask(visible, self.subgoal_label_ids)
        if self.exclude_reached:
            ids = np.asarray(self.subgoal_label_ids, dtype=np.int64)
            threshold = np.broadcast_to(np.asarray(self.intrinsic_threshold, dtype=np.float32), (self.n_labels,))
            valid[:, :-1] &= shares[:, ids] < threshold[ids]
        return valid

    def _forced_end(
        self, shares: np.ndarray, subgoal: np.ndarray, option_steps: np.ndarray, visible: np.ndarray | None = None
    ) -> tuple[np.ndarray, ...]:
        """Option ends not decided by the termination head: reached, lost (``option_end``), too long,
        and under ``random_option_end="new_sight"`` a "random" option seeing a sub-goal appear.

        :param shares: label shares of the current frame ``(n, L)``
        :param subgoal: running sub-goal per env
        :param option_steps: atomic actions taken in the running option
        :param visible: labels visible in each frame of the history ending with the current one
            ``(n, T, L)``; with ``option_end="invalid"`` a sub-goal is lost when it is in none of them
        """
        is_object = (subgoal >= 0) & (subgoal != self.random_subgoal)
        share = subgoal_shares(shares, np.maximum(subgoal, 0), self.subgoal_label_ids)
        reached = is_object & (share >= subgoal_thresholds(self.intrinsic_threshold, subgoal, self.subgoal_label_ids))
        if self.option_end == "invalid" and visible is not None:
            ids = np.asarray(self.subgoal_label_ids, dtype=np.int64)
            labels = ids[np.clip(subgoal, 0, len(ids) - 1)]
            seen = np.asarray(np.asarray(visible, dtype=bool).any(axis=1))[np.arange(len(subgoal)), labels]
            lost = is_object & ~seen
        else:
            lost = is_object & (share <= 0.0)
        ended = reached | lost | ((subgoal >= 0) & (option_steps >= self.max_option_steps))
        if self.random_option_end == "new_sight" and visible is not None:
            ended |= (subgoal == self.random_subgoal) & appeared_subgoals(visible, self.subgoal_label_ids)
        return reached, lost, ended

    # ------------------------------------------------------------------- acting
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
        """One atomic action per env: end/choose options at s_t, then act with the low level.

        ``epsilon`` explores the extrinsic low level, ``high_epsilon`` / ``proxy_epsilon`` (None:
        ``epsilon``) the high level and the proxy.
        """
        high_epsilon = epsilon if high_epsilon is None else high_epsilon
        frame, shares = self._frame(obs)
        n = shares.shape[0]
        state = self._push(state, frame, shares > 0, np.asarray(episode_start, dtype=bool))
        subgoal, option_steps = state.subgoal, state.option_steps
        valid = self._valid_mask(state.visible, shares)
        self._last_valid = valid
        running = subgoal >= 0
        reached, _, forced = self._forced_end(shares, subgoal, option_steps, state.visible)
        ended = running & forced
        seg, depth = self._as_tensors(state.seg, state.depth)
        target = th.as_tensor(frame.target, device=self.device)

        need_high = (~running | ended).any() or (self.use_termination and running.any())
        if need_high:
            with th.no_grad():
                q_high, beta = self.policy.high(seg, depth, target)
            if self.use_termination:
                beta_sg = beta[th.arange(n), th.as_tensor(np.maximum(subgoal, 0))].cpu().numpy()
                fire = beta_sg > 0.5 if deterministic else np.random.rand(n) < beta_sg
                ended |= running & ~forced & fire
            if record:
                for i in np.flatnonzero(ended):
                    self._option_lengths.append(int(option_steps[i]))
                    self._option_successes.append(bool(reached[i]))
            choose = ~running | ended
            greedy = masked_argmax(q_high, th.as_tensor(valid, device=self.device)).cpu().numpy()
            explore = np.random.rand(n) < (0.0 if deterministic else high_epsilon)
            for i in np.flatnonzero(choose):
                subgoal[i] = np.random.choice(np.flatnonzero(valid[i])) if explore[i] else greedy[i]
            option_steps[choose] = 0
            if record:
                np.add.at(self._subgoal_counts, subgoal[choose], 1)

        actions = self._low_level_actions(state, seg, depth, target, deterministic, epsilon, alpha, proxy_epsilon)
        option_steps += 1
        state.episode_steps[:] += 1
        return actions, state

    def _low_level_actions(
        self,
        state: HIEMState,
        seg: th.Tensor,
        depth: th.Tensor,
        target: th.Tensor,
        deterministic: bool,
        epsilon: float,
        alpha: float,
        proxy_epsilon: float | None = None,
    ) -> np.ndarray:
        n, n_actions = len(state.subgoal), self.policy.n_actions
        subgoal = th.as_tensor(state.subgoal, device=self.device)
        if deterministic:
            use_proxy = np.full(n, alpha > 0.5)
            explore = np.zeros(n, dtype=bool)
        else:
            use_proxy = np.random.rand(n) < alpha
            rate = np.where(use_proxy, epsilon if proxy_epsilon is None else proxy_epsilon, epsilon)
            explore = np.random.rand(n) < rate
        is_random = state.subgoal == self.random_subgoal
        actions = np.random.randint(n_actions, size=n)
        channel = self.policy.subgoal_channel(seg, subgoal)
        with th.no_grad():
            proxy_rows = np.flatnonzero(use_proxy & ~explore & ~is_random)
            if proxy_rows.size:
                rows = th.as_tensor(proxy_rows)
                q = self.policy.proxy(channel[rows], depth[rows])
                actions[proxy_rows] = q.argmax(dim=1).cpu().numpy()
            low_rows = np.flatnonzero(~use_proxy & ~explore & ~is_random)
            if low_rows.size:
                rows = th.as_tensor(low_rows)
                q = self.policy.low(channel[rows], depth[rows], target[rows])
                actions[low_rows] = q.argmax(dim=1).cpu().numpy()
        if deterministic:
            # the "random" sub-goal stays random, but reproducibly so for a given state
            for i in np.flatnonzero(is_random):
                key = int(zlib.crc32(state.seg[i].tobytes())) ^ int(state.episode_steps[i])
                actions[i] = np.random.default_rng(key).integers(n_actions)
        return actions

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
        """One update of every network that learns per batch (:class:`HIEMReplayBufferSamples`); the losses."""
        self.policy.set_training_mode(True)
        zero = th.zeros((), device=self.device)
        logs: dict[str, list[float]] = {
            "high_loss": [],
            "termination_loss": [],
            "low_loss": [],
            "proxy_loss": [],
        }
        for data in batches:
            losses = self.compute_losses(data)
            nets = [
                (
                    self.policy.optimizer_high,
                    self.policy.high,
                    losses["high_loss"] + losses["termination_loss"],
                ),
                (self.policy.optimizer_low, self.policy.low, losses["low_loss"]),
                (self.policy.optimizer_proxy, self.policy.proxy, losses.get("proxy_loss", zero)),
            ]
            learning = [(optimizer, net, loss) for optimizer, net, loss in nets if loss.requires_grad]
            for optimizer, _net, _loss in nets:
                optimizer.zero_grad()
            if learning:
                # the three networks share no parameter, so one backward of the sum gives each its own gradient
                th.stack([loss for _, _, loss in learning]).sum().backward()
            for optimizer, net, _loss in learning:
                if net is self.policy.high and self.termination_update == "head":
                    # the termination layer's gradient is clipped on its own (the authors')
                    head, rest = self._high_param_groups()
                    clip_grad_norm_(rest, self.max_grad_norm)
                    clip_grad_norm_(head, self.max_grad_norm)
                else:
                    clip_grad_norm_(net.parameters(), self.max_grad_norm)
                optimizer.step()
            for key, value in losses.items():
                logs[key].append(float(value.detach()))
        return logs

    def _high_param_groups(self) -> tuple[list[th.nn.Parameter], list[th.nn.Parameter]]:
        """The high level's parameters: the termination head's, and the rest."""
        head = list(self.policy.high.term_head.parameters())
        ids = {id(p) for p in head}
        return head, [p for p in self.policy.high.parameters() if id(p) not in ids]

    def compute_losses(self, data: Any) -> dict[str, th.Tensor]:
        """The four losses of equations (3)-(6) on a batch (:class:`HIEMReplayBufferSamples`).

        A frozen proxy (:meth:`init_from` with ``freeze``) gets no ``"proxy_loss"``: it is not computed.
        """
        policy, batch = self.policy, data.subgoals.shape[0]
        zero = th.zeros((), device=self.device)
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
        if not self.use_termination:
            beta_next = beta_u = th.zeros_like(q_next)
        else:
            beta_next = policy.high.termination(features[batch:])  # online, with gradient ("trunk")
            beta_u = beta_next_target if self.beta_next_from == "target" else beta_next.detach()
        with th.no_grad():
            target_r, _ = high_level_target(
                q_next_target,
                q_next.detach(),
                beta_u,
                data.subgoals,
                data.next_valid,
                data.forced_ends,
                data.extrinsic_rewards,
                data.dones,
                self.gamma,
                self.deliberation_cost if self.use_termination else 0.0,
            )
            if self.return_lower_bound:
                target_r = th.maximum(target_r, data.returns)
        sg = data.subgoals.unsqueeze(1)
        losses = {"high_loss": F.mse_loss(q.gather(1, sg).squeeze(1), target_r)}
        if self.use_termination and self.termination_update == "head":
            # the authors': the termination layer alone learns, from the trunk's features at s
            beta_s = policy.high.termination(features[:batch].detach())
            losses["termination_loss"] = head_termination_loss(
                beta_s,
                q,
                data.subgoals,
                data.valid,
                data.valid.gather(1, sg).squeeze(1).float(),
                self.termination_margin + self.deliberation_cost,
            )
        elif self.use_termination:
            weights = (1.0 - data.dones) * (1.0 - data.forced_ends) * data.next_valid.gather(1, sg).squeeze(1).float()
            losses["termination_loss"] = termination_loss(
                beta_next,
                q_next,
                data.subgoals,
                data.next_valid,
                weights,
                self.termination_margin + self.deliberation_cost,
                self.exploration_rate if self.termination_value == "behaviour" else 0.0,
            )
        else:
            losses["termination_loss"] = zero
        actions = data.actions.unsqueeze(1)
        is_object = (data.subgoals != self.random_subgoal).float()
        if self.trains_low:
            q_low = policy.low(channel, data.depth, data.target).gather(1, actions).squeeze(1)
            if self.low_random_rows:
                losses["low_loss"] = F.mse_loss(q_low, target_r)
            else:  # the "random" sub-goal never acts with Q_l^e
                losses["low_loss"] = ((q_low - target_r) ** 2 * is_object).sum() / is_object.sum().clamp(min=1.0)
        else:
            losses["low_loss"] = zero
        if not any(p.requires_grad for p in policy.proxy.parameters()):
            return losses  # a frozen proxy (staged training): nothing to compute
        if self.trains_proxy and is_object.sum() > 0:
            with th.no_grad():
                best = policy.proxy(next_channel, data.next_depth).argmax(dim=1, keepdim=True)
                q_next_proxy = policy.proxy_target(next_channel, data.next_depth).gather(1, best).squeeze(1)
                target_i = data.intrinsic_rewards + self.gamma * (1.0 - data.proxy_dones) * q_next_proxy
            q_proxy = policy.proxy(channel, data.depth).gather(1, actions).squeeze(1)
            losses["proxy_loss"] = ((q_proxy - target_i) ** 2 * is_object).sum() / is_object.sum()
        else:
            losses["proxy_loss"] = zero
        return losses

    # --------------------------------------------------------------- save / load
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_last_valid", "_learner", "_due_target_updates"]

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
