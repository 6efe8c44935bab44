"""HindsightDQN: the flat DQN row on HIEM's inputs, with the remedies that make it learn the apartment."""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple, Self

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, polyak_update
from torch.nn import functional as F

from hiem_envs.memory import check_memory
from hiem_sb3.common.buffers import HIEMFrame
from hiem_sb3.common.frames import max_depth_of
from hiem_sb3.common.hindsight import MAX_TARGETS, hit_masks, scene_task
from hiem_sb3.common.networks import check_object_search_space
from hiem_sb3.common.off_policy import ObjectSearchOffPolicyAlgorithm, base_arguments, check_range
from hiem_sb3.common.optim import clip_grad_norm_
from hiem_sb3.dqn.buffers import HindsightReplayBuffer, HindsightSamples
from hiem_sb3.dqn.policies import HindsightDQNPolicy


class DQNState(NamedTuple):
    """What ``predict`` carries in ``state``: each env's frame history."""

    seg: np.ndarray  # (n, T, r, r, L) uint8 (channels last)
    depth: np.ndarray  # (n, T, r, r) uint8


def td_targets(
    samples: HindsightSamples, q_boot_online: th.Tensor, q_boot_target: th.Tensor, lower_bound: bool
) -> th.Tensor:
    """Double-DQN n-step targets, optionally raised to the observed return.

    ``y = returns + boot_discount * Q'(s_boot, argmax_a Q(s_boot, a))``; with ``lower_bound``,
    ``max(y, observed return)`` (lower-bound Q-learning: in a deterministic env with rewards >= 0
    any return actually observed after ``(s, a)`` is at most ``Q*(s, a)``).

    :param samples: the batch
    :param q_boot_online: online Q at the bootstrap states ``(B, A)``
    :param q_boot_target: target-network Q there ``(B, A)``
    :param lower_bound: raise the targets to ``samples.lower_bounds``
    """
    best = q_boot_online.argmax(dim=1, keepdim=True)
    y = samples.returns + samples.boot_discounts * q_boot_target.gather(1, best).squeeze(1)
    return th.maximum(y, samples.lower_bounds) if lower_bound else y


class HindsightDQN(ObjectSearchOffPolicyAlgorithm):
    """DQN on HIEM's inputs with n-step returns, hindsight target relabelling and observed-return bounds.

    The network is the DQN row's (HIEM's high-level trunk and a linear head over the 6 actions,
    :class:`~hiem_sb3.dqn.policies.QNetwork`), on the same inputs as HIEM: per-label maps and
    depth downsampled to 10 x 10, the last 4 frames, the target label. What differs from the
    paper's DQN is the learning rule, each part a well-known remedy
    (``benchmarks/dqn_ladder.py`` measures each one):

    - **n-step returns** (``n_steps``; Sutton 1988, Rainbow): the sparse success reward reaches
      ``n`` steps back per update instead of one.
    - **Hindsight relabelling** over the scene's targets (``hindsight_fraction``; Andrychowicz et
      al. 2017): a stored step is replayed for another target, with the reward the success rule
      gives that target on the stored next frame (its share of the image at its threshold, computed
      from the segmentation the agent sees). An episode that fills the view with the sofa while
      looking for the television is a success for "sofa". ``future_fraction`` of the relabelled
      rows take a target the rest of their episode reached (HER's "future" strategy).
    - **Observed-return lower bounds** (``return_lower_bound``; He et al. 2017, Oh et al. 2018):
      the env is deterministic and rewards are >= 0, so the discounted return that followed a
      step, for the original or the relabelled target, bounds ``Q*`` from below; targets are
      raised to it, so a success is worth its discounted value at every earlier step of the
      episode at once.
    - Double DQN targets (van Hasselt et al. 2016), Huber loss, optional dueling heads
      (``policy_kwargs={"dueling": True}``) and proportional prioritised replay (``prioritized``).

    Relabelling needs the scene's target labels and their success thresholds, which it reads
    from the env (``targets`` and ``label_thresholds``, as the success rule itself): they are the
    task's definition, not privileged state. No pose, distance or goal mask is read.

    :param policy: policy class or alias ("CnnPolicy", "MlpPolicy", "MultiInputPolicy": all
        :class:`HindsightDQNPolicy`)
    :param env: an ``ObjectSearch-v0`` env (or VecEnv, or its registered id)
    :param learning_rate: Adam learning rate, constant or schedule
    :param buffer_size: replay capacity in transitions, all envs together (as SB3's)
    :param learning_starts: env steps of uniform random actions before the first update
    :param batch_size: minibatch size
    :param tau: soft update coefficient of the target network (1 = hard copy)
    :param gamma: discount factor (0.95: the action gaps of 0.99 with one sparse reward are ~1% of the values)
    :param train_freq: update every ``train_freq`` steps (of all envs at once)
    :param gradient_steps: gradient steps per update
    :param target_update_interval: env steps (all envs together) between target-network copies
    :param exploration_fraction: share of training over which epsilon decays
    :param exploration_initial_eps: initial epsilon
    :param exploration_final_eps: final epsilon
    :param n_steps: steps of the n-step returns (1: one-step DQN)
    :param hindsight_fraction: share of sampled rows replayed for another target (0: no relabelling)
    :param future_fraction: share of the relabelled rows that take a target their episode reached
    :param return_lower_bound: raise the TD targets to the observed discounted return
    :param prioritized: proportional prioritised replay
    :param priority_alpha: exponent of the priorities
    :param priority_beta: exponent of the importance weights
    :param loss: "huber" (SB3 DQN's) or "mse"
    :param max_grad_norm: gradient norm clipping
    :param replay_buffer_class: replay buffer class (default :class:`HindsightReplayBuffer`)
    :param replay_buffer_kwargs: extra replay buffer arguments
    :param num_threads: ``torch.set_num_threads`` at construction, as HIEM: None = 1 thread unless
        OMP_NUM_THREADS / MKL_NUM_THREADS is set; 0 = leave torch alone
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: log directory for TensorBoard
    :param policy_kwargs: policy arguments (``net_arch``, ``dueling``, ``resolution``, ``history``...)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": HindsightDQNPolicy,
        "MlpPolicy": HindsightDQNPolicy,
        "MultiInputPolicy": HindsightDQNPolicy,
    }
    policy: HindsightDQNPolicy
    replay_buffer: HindsightReplayBuffer  # type: ignore[assignment]
    exploration_schedule: Schedule

    def __init__(
        self,
        policy: str | type[HindsightDQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 5e-4,
        buffer_size: int = 100_000,
        learning_starts: int = 5_000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.95,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 4,
        target_update_interval: int = 10_000,
        exploration_fraction: float = 0.3,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.1,
        n_steps: int = 5,
        hindsight_fraction: float = 0.5,
        future_fraction: float = 0.5,
        return_lower_bound: bool = True,
        prioritized: bool = False,
        priority_alpha: float = 0.6,
        priority_beta: float = 0.4,
        loss: str = "huber",
        max_grad_norm: float = 10.0,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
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
        checks: tuple[tuple[str, Any, float, float | None, dict[str, Any]], ...] = (
            ("target_update_interval", target_update_interval, 1, None, {"integer": True}),
            ("exploration_fraction", exploration_fraction, 0, 1, {"low_open": True}),
            ("exploration_initial_eps", exploration_initial_eps, 0, 1, {}),
            ("exploration_final_eps", exploration_final_eps, 0, 1, {}),
            ("n_steps", n_steps, 1, None, {"integer": True}),
            ("hindsight_fraction", hindsight_fraction, 0, 1, {}),
            ("future_fraction", future_fraction, 0, 1, {}),
            ("priority_alpha", priority_alpha, 0, None, {}),
            ("priority_beta", priority_beta, 0, 1, {}),
            ("max_grad_norm", max_grad_norm, 0, None, {"low_open": True}),
        )
        for name, value, low, high, kwargs in checks:
            check_range("HindsightDQN", name, value, low, high, **kwargs)
        if loss not in ("huber", "mse"):
            raise ValueError(f"HindsightDQN: loss must be 'huber' or 'mse', got {loss!r}")
        super().__init__(policy, env, **base_arguments(locals()))
        if getattr(self, "observation_space", None) is not None:
            try:
                check_object_search_space(self.observation_space)
            except ValueError as error:
                raise ValueError(f"HindsightDQN: {error}") from None
        self.target_update_interval = int(target_update_interval)
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.n_steps = int(n_steps)
        self.hindsight_fraction = float(hindsight_fraction)
        self.future_fraction = float(future_fraction)
        self.return_lower_bound = bool(return_lower_bound)
        self.prioritized = bool(prioritized)
        self.priority_alpha, self.priority_beta = float(priority_alpha), float(priority_beta)
        self.loss = loss
        self.max_grad_norm = float(max_grad_norm)
        self.exploration_rate = exploration_initial_eps
        self.target_ids: np.ndarray | None = None
        self.thresholds: np.ndarray | None = None
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _check_memory(self) -> None:
        """Refuse a ``buffer_size`` whose replay would not fit, before anything is built."""
        space = getattr(self, "observation_space", None)
        if space is None or not hasattr(space, "spaces") or "target" not in space.spaces:
            return
        res = int(self.policy_kwargs.get("resolution", 10))
        n_labels = int(space["target"].n)
        n_envs = self.n_envs
        check_memory(
            lambda buffer_size: HindsightReplayBuffer.memory_needed(buffer_size, n_envs, res, n_labels, MAX_TARGETS),
            {"buffer_size": int(self.buffer_size)},
            f"HindsightDQN's replay buffer ({self.n_envs} envs, {res} x {res} maps)",
        )

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self.policy_kwargs
        )
        self.policy = self.policy.to(self.device)
        self.resolution, self.history = int(self.policy.resolution), int(self.policy.history)
        self.n_labels = int(self.policy.n_labels)
        self.max_depth = max_depth_of(self.observation_space)
        if self.target_ids is None or self.thresholds is None:  # load() brings them back with the model
            self.target_ids, self.thresholds = scene_task(self.env, "HindsightDQN")
        target_ids = self.target_ids
        if self.replay_buffer_class is None:
            self.replay_buffer_class = HindsightReplayBuffer
        buffer_kwargs: dict[str, Any] = {
            "resolution": self.resolution,
            "history": self.history,
            "target_ids": tuple(int(t) for t in target_ids),
            "gamma": self.gamma,
            "n_steps": self.n_steps,
            "hindsight_fraction": self.hindsight_fraction,
            "future_fraction": self.future_fraction,
            "prioritized": self.prioritized,
            "priority_alpha": self.priority_alpha,
            "priority_beta": self.priority_beta,
            "seed": self.seed,
            **self.replay_buffer_kwargs,
        }
        self.replay_buffer = self.replay_buffer_class(  # type: ignore[assignment]
            self.buffer_size,
            self.observation_space,
            self.action_space,
            device=self.device,
            n_envs=self.n_envs,
            **buffer_kwargs,
        )
        self._convert_train_freq()
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self._train_state = None
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self._n_calls = 0

    def _reset_training_state(self) -> None:
        self._train_state = self.initial_state(self.n_envs)
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self.replay_buffer.reset_episodes()

    # -------------------------------------------------------------- acting
    def initial_state(self, n_envs: int = 1) -> DQNState:
        """An empty state for ``n_envs`` envs (``predict`` makes one when ``state=None``).

        :param n_envs: number of envs
        """
        t, r = self.history, self.resolution
        return DQNState(
            seg=np.zeros((n_envs, t, r, r, self.n_labels), dtype=np.uint8),
            depth=np.zeros((n_envs, t, r, r), dtype=np.uint8),
        )

    @staticmethod
    def _push(state: DQNState, frame: HIEMFrame, starts: np.ndarray) -> DQNState:
        # HIEM's frame history: roll by one frame; an episode's first frame fills the history
        seg = np.concatenate([state.seg[:, 1:], frame.seg[:, None]], axis=1)
        depth = np.concatenate([state.depth[:, 1:], frame.depth[:, None]], axis=1)
        seg[starts], depth[starts] = frame.seg[starts, None], frame.depth[starts, None]
        return DQNState(seg, depth)

    def _step(
        self, obs: dict[str, np.ndarray], state: DQNState, episode_start: np.ndarray, epsilon: float
    ) -> tuple[np.ndarray, DQNState, HIEMFrame]:
        frame, _ = self._frame(obs)
        state = self._push(state, frame, np.asarray(episode_start, dtype=bool))
        seg, depth = self._as_tensors(state.seg, state.depth)
        with th.no_grad():
            q = self.policy.q_net(seg, depth, th.as_tensor(frame.target, device=self.device))
        actions = q.argmax(dim=1).cpu().numpy()
        explore = np.random.rand(actions.size) < epsilon
        actions[explore] = np.random.randint(self.action_space.n, size=int(explore.sum()))  # type: ignore[attr-defined]
        return actions.astype(np.int64), state, frame

    def predict(  # type: ignore[override]
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, DQNState]:
        """Act epsilon-greedily (greedily with ``deterministic=True``); ``state`` carries the frame history.

        Works for one raw observation or a VecEnv batch. Pass the returned state back in, with
        ``episode_start`` True where an episode began (as ``evaluate_policy`` does).

        :param observation: ``ObjectSearch-v0`` observation (a dict, batched or not)
        :param state: the previous :class:`DQNState` (None at the start)
        :param episode_start: per env, whether ``observation`` starts an episode
        :param deterministic: greedy actions
        :return: actions and the new :class:`DQNState`
        """
        obs, dstate, starts, vectorized = self._predict_inputs(observation, state, episode_start, DQNState)
        epsilon = 0.0 if deterministic else self.exploration_rate
        actions, dstate, _ = self._step(obs, dstate, starts, epsilon)
        return (actions if vectorized else actions[0]), dstate

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._last_obs is not None and self._train_state is not None
        warmup = self.num_timesteps < learning_starts
        epsilon = 1.0 if warmup else self.exploration_rate
        actions, state, frame = self._step(self._last_obs, self._train_state, self._episode_starts, epsilon)  # type: ignore[arg-type]
        self._train_state = state
        self._step_cache = {"frame": frame}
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
        assert isinstance(new_obs, dict) and isinstance(replay_buffer, HindsightReplayBuffer)
        frame, shares = self._frame(self._next_observations(new_obs, dones, infos))
        replay_buffer.add(
            self._step_cache["frame"],
            frame,
            buffer_action,
            reward,
            dones,
            infos,
            hits=hit_masks(shares, self.target_ids, self.thresholds),  # type: ignore[arg-type]
        )
        self._last_obs = new_obs
        self._episode_starts = np.asarray(dones, dtype=bool).copy()

    def _on_step(self) -> None:
        """Target copies and epsilon after each env step (as SB3's DQN)."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            polyak_update(self.policy.q_net.parameters(), self.policy.q_net_target.parameters(), self.tau)
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    # ----------------------------------------------------------------- learning
    def loss_on(self, samples: HindsightSamples) -> tuple[th.Tensor, th.Tensor]:
        """The weighted TD loss of a batch and its per-row TD errors (for the priorities).

        :param samples: a batch of :class:`HindsightReplayBuffer`
        """
        with th.no_grad():
            boot_online = self.policy.q_net(samples.boot_seg, samples.boot_depth, samples.target)
            boot_target = self.policy.q_net_target(samples.boot_seg, samples.boot_depth, samples.target)
            y = td_targets(samples, boot_online, boot_target, self.return_lower_bound)
        q = self.policy.q_net(samples.seg, samples.depth, samples.target)
        q_a = q.gather(1, samples.actions.long().unsqueeze(1)).squeeze(1)
        if self.loss == "huber":
            per_row = F.smooth_l1_loss(q_a, y, reduction="none")
        else:
            per_row = F.mse_loss(q_a, y, reduction="none")
        return (samples.weights * per_row).mean(), (q_a - y).detach()

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """``gradient_steps`` updates of the Q network.

        :param gradient_steps: gradient steps
        :param batch_size: minibatch size
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        losses = []
        for _ in range(gradient_steps):
            samples = self.replay_buffer.sample(batch_size)
            loss, td = self.loss_on(samples)
            self.policy.optimizer.zero_grad()
            loss.backward()
            clip_grad_norm_(self.policy.q_net.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            if self.prioritized:
                self.replay_buffer.update_priorities(samples.indices, td.cpu().numpy())
            losses.append(float(loss.detach()))
            self._n_updates += 1
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if losses:
            self.logger.record("train/loss", float(np.mean(losses)))

    # --------------------------------------------------------------- save / load
    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HindsightDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> Self:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )


__all__ = ["DQNState", "HindsightDQN", "td_targets"]
