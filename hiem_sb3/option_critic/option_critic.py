"""Option-Critic (Bacon et al. 2017), the OC baseline of the paper, as an SB3 off-policy algorithm."""

from __future__ import annotations

from collections import deque
from typing import Any, ClassVar, NamedTuple, Self

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, polyak_update
from torch.nn import functional as F

from hiem_sb3.common.buffers import HIEMFrame, HIEMReplayBuffer, sample_ahead
from hiem_sb3.common.frames import empty_history, push_frame
from hiem_sb3.common.networks import check_object_search_space
from hiem_sb3.common.off_policy import ObjectSearchOffPolicyAlgorithm, base_arguments, check_range
from hiem_sb3.common.optim import clip_grad_norm_
from hiem_sb3.option_critic.policies import OptionCriticPolicy


class OptionCriticState(NamedTuple):
    """What ``predict`` carries in ``state``, one row per env (same layout as :class:`HIEMState`).

    ``option`` is the running option (``-1`` before the first choice of an episode).
    """

    option: np.ndarray  # (n,) int64
    option_steps: np.ndarray  # (n,) int64, atomic actions taken in the running option
    episode_steps: np.ndarray  # (n,) int64
    seg: np.ndarray  # (n, T, r, r, L) uint8 frame history (channels last)
    depth: np.ndarray  # (n, T, r, r) uint8
    visible: np.ndarray  # (n, T, L) bool, label visible in each frame


class FreshTransitions(NamedTuple):
    """On-policy transitions collected since the last update (for the actor's gradients)."""

    seg: th.Tensor  # (B, T, r, r, L) in [0, 1]
    depth: th.Tensor  # (B, T, r, r) in [0, 1]
    target: th.Tensor  # (B,) long
    next_seg: th.Tensor
    next_depth: th.Tensor
    actions: th.Tensor  # (B,) long
    options: th.Tensor  # (B,) long
    rewards: th.Tensor  # (B,) float
    dones: th.Tensor  # (B,) float, terminated (time-outs excluded)


def critic_target(
    q_next_target: th.Tensor,
    beta_next: th.Tensor,
    options: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """r + gamma (1 - done) [(1 - beta') Q'(s', w) + beta' max_w' Q'(s', w')], beta' = beta(s', w).

    :param q_next_target: target-network Q'(s', .) over options, ``(B, K)``
    :param beta_next: termination probabilities in s', ``(B, K)``
    :param options: running option w, ``(B,)``
    :param rewards: ``(B,)``
    :param dones: 1 where the episode terminated at s' (time-outs excluded), ``(B,)``
    :param gamma: discount
    :return: ``(B,)``
    """
    w = options.long().unsqueeze(1)
    beta = beta_next.gather(1, w).squeeze(1)
    u = (1.0 - beta) * q_next_target.gather(1, w).squeeze(1) + beta * q_next_target.max(dim=1).values
    return rewards + gamma * (1.0 - dones) * u


def termination_loss(
    beta_next: th.Tensor, q_next: th.Tensor, options: th.Tensor, dones: th.Tensor, xi: float
) -> th.Tensor:
    """Termination gradient objective: mean of beta(s', w) (Q(s', w) - V(s') + xi) (1 - done).

    V(s') = max_w' Q(s', w'); gradients flow only through beta. Minimising it lowers beta where
    the running option is worth at least V - xi (keep it) and raises it elsewhere (switch).

    :param beta_next: termination probabilities in s' with gradient, ``(B, K)``
    :param q_next: Q(s', .) over options (detached here), ``(B, K)``
    :param options: running option w, ``(B,)``
    :param dones: 1 where the episode terminated at s', ``(B,)``
    :param xi: termination regulariser (0.01), a small cost of switching
    """
    w = options.long().unsqueeze(1)
    q_next = q_next.detach()
    advantage = q_next.gather(1, w).squeeze(1) - q_next.max(dim=1).values + xi
    return (beta_next.gather(1, w).squeeze(1) * advantage * (1.0 - dones)).mean()


def intra_option_policy_loss(
    logits: th.Tensor, options: th.Tensor, actions: th.Tensor, advantages: th.Tensor, entropy_coef: float
) -> tuple[th.Tensor, th.Tensor]:
    """Intra-option policy gradient with an entropy bonus: -log pi(a|s, w) A - c H(pi(.|s, w)).

    :param logits: intra-option logits ``(B, K, A)``
    :param options: running option w, ``(B,)``
    :param actions: actions taken, ``(B,)``
    :param advantages: ``g - Q(s, w)`` (detached here), ``(B,)``
    :param entropy_coef: weight c of the entropy bonus (0.01)
    :return: the loss (a scalar) and the mean entropy
    """
    w = options.long().view(-1, 1, 1).expand(-1, 1, logits.shape[2])
    log_pi = F.log_softmax(logits.gather(1, w).squeeze(1), dim=1)  # (B, A)
    entropy = -(log_pi.exp() * log_pi).sum(dim=1)
    log_pi_a = log_pi.gather(1, actions.long().unsqueeze(1)).squeeze(1)
    loss = -(log_pi_a * advantages.detach()).mean() - entropy_coef * entropy.mean()
    return loss, entropy.mean()


class OptionCritic(ObjectSearchOffPolicyAlgorithm):
    """Option-Critic: options with learned intra-option policies and terminations, end to end.

    Paper: Bacon, Harb & Precup, "The Option-Critic Architecture", AAAI 2017,
    https://arxiv.org/abs/1609.05140 (the OC row of the HIEM paper, with 4 options).

    As in the public implementations, the critic Q(s, w) is trained from replay like a DQN (with
    a target network), while the intra-option policies and terminations get on-policy gradients
    from the transitions collected since the previous update. Inputs and trunk are HIEM's
    high-level ones (the paper's fairness rule): per-label segmentation maps, depth and target
    one-hot, downsampled and stacked over 4 frames. Options are picked epsilon-greedily on Q.

    :param policy: policy class or alias ("CnnPolicy", "MlpPolicy", "MultiInputPolicy": all
        :class:`OptionCriticPolicy`)
    :param env: an ``ObjectSearch-v0`` env (or VecEnv, or its registered id)
    :param n_options: number of options (4)
    :param learning_rate: RMSProp learning rate (1e-4 as the paper's methods), constant or schedule
    :param buffer_size: replay capacity in transitions, all envs together, as SB3's: each env keeps
        ``max(buffer_size // n_envs, 1)``
    :param learning_starts: env steps (options chosen uniformly) before the first update
    :param batch_size: critic minibatch size
    :param tau: soft update coefficient of the target network (1 = hard copy)
    :param gamma: discount factor
    :param train_freq: update every ``train_freq`` steps or ``(n, "episode")``; the actor uses the
        transitions of those steps, all collected with the current parameters
    :param gradient_steps: critic gradient steps per update (the actor takes one)
    :param replay_buffer_class: replay buffer class (default :class:`HIEMReplayBuffer`)
    :param replay_buffer_kwargs: extra replay buffer arguments
    :param target_update_interval: env steps between target network updates
    :param exploration_fraction: fraction of training over which epsilon decays
    :param exploration_initial_eps: initial epsilon of the option choice
    :param exploration_final_eps: final epsilon of the option choice
    :param termination_reg: xi added to the termination advantage (0.01)
    :param entropy_coef: entropy bonus of the intra-option policies (0.01)
    :param max_grad_norm: gradient norm clipping
    :param num_threads: ``torch.set_num_threads`` at construction, as HIEM: None = 1 thread unless
        OMP_NUM_THREADS / MKL_NUM_THREADS is set; 0 = leave torch alone
    :param stats_window_size: window of the rollout statistics
    :param tensorboard_log: log directory for TensorBoard
    :param policy_kwargs: policy arguments (``net_arch``, ``resolution``, ``history``...)
    :param verbose: 0 none, 1 info, 2 debug
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks at construction
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "CnnPolicy": OptionCriticPolicy,
        "MlpPolicy": OptionCriticPolicy,
        "MultiInputPolicy": OptionCriticPolicy,
    }
    policy: OptionCriticPolicy
    exploration_schedule: Schedule

    def __init__(
        self,
        policy: str | type[OptionCriticPolicy],
        env: GymEnv | str,
        n_options: int = 4,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 10_000,
        learning_starts: int = 1_000,
        batch_size: int = 64,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        target_update_interval: int = 10_000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.1,
        termination_reg: float = 0.01,
        entropy_coef: float = 0.01,
        max_grad_norm: float = 40.0,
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
        ranges: tuple[tuple[str, Any, float | None, float | None, dict[str, Any]], ...] = (
            ("n_options", n_options, 1, None, {"integer": True}),
            ("target_update_interval", target_update_interval, 1, None, {"integer": True}),
            ("exploration_fraction", exploration_fraction, 0, 1, {"low_open": True}),
            ("exploration_initial_eps", exploration_initial_eps, 0, 1, {}),
            ("exploration_final_eps", exploration_final_eps, 0, 1, {}),
            ("termination_reg", termination_reg, 0, None, {}),
            ("entropy_coef", entropy_coef, 0, None, {}),
            ("max_grad_norm", max_grad_norm, 0, None, {"low_open": True}),
        )
        for name, number, low, high, options in ranges:
            check_range("OptionCritic", name, number, low, high, **options)
        super().__init__(policy, env, **base_arguments(locals()))
        if getattr(self, "observation_space", None) is not None:
            try:
                check_object_search_space(self.observation_space)
            except ValueError as error:
                raise ValueError(f"OptionCritic: {error}") from None
        self.n_options = int(n_options)
        self.target_update_interval = target_update_interval
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.termination_reg = termination_reg
        self.entropy_coef = entropy_coef
        self.max_grad_norm = max_grad_norm
        self.exploration_rate = exploration_initial_eps
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ set-up
    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        kwargs = {"n_options": self.n_options, **self.policy_kwargs}
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **kwargs
        )
        self.policy = self.policy.to(self.device)
        self._setup_replay(self.n_options)  # the buffer's "sub-goal" column holds the option
        self.exploration_schedule = LinearSchedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_fraction
        )
        self._reset_rollout_state()

    def _reset_rollout_state(self) -> None:
        self._train_state: OptionCriticState | None = None
        self._episode_starts = np.ones(self.n_envs, dtype=bool)
        self._step_cache: dict[str, Any] = {}
        self._fresh: list[tuple[np.ndarray, ...]] = []
        self._option_lengths: deque[int] = deque(maxlen=1000)
        self._option_counts = np.zeros(self.n_options, dtype=np.int64)
        self._n_calls = 0

    # -------------------------------------------------------------- observations
    def initial_state(self, n_envs: int = 1) -> OptionCriticState:
        """An empty state for ``n_envs`` envs (``predict`` makes one when ``state=None``)."""
        return OptionCriticState(*empty_history(n_envs, self.history, self.resolution, self.n_labels))

    @staticmethod
    def _push(state: OptionCriticState, frame: HIEMFrame, shares: np.ndarray, starts: np.ndarray) -> OptionCriticState:
        # HIEM's frame history: roll by one frame, an episode's first frame fills the history
        return OptionCriticState(*push_frame(state, frame, shares > 0, starts))

    # ------------------------------------------------------------------- acting
    def _step(
        self,
        obs: dict[str, np.ndarray],
        state: OptionCriticState,
        episode_start: np.ndarray,
        deterministic: bool,
        epsilon: float,
        record: bool = False,
    ) -> tuple[np.ndarray, OptionCriticState]:
        """One atomic action per env: terminate / choose options at s_t, act with pi(.|s_t, w)."""
        frame, shares = self._frame(obs)
        state = self._push(state, frame, shares, np.asarray(episode_start, dtype=bool))
        option, option_steps = state.option, state.option_steps
        n = len(option)
        seg, depth = self._as_tensors(state.seg, state.depth)
        with th.no_grad():
            q, beta, logits = self.policy.net(seg, depth, th.as_tensor(frame.target, device=self.device))
        running = option >= 0
        beta_w = beta[th.arange(n), th.as_tensor(np.maximum(option, 0))].cpu().numpy()
        fire = beta_w > 0.5 if deterministic else np.random.rand(n) < beta_w
        ended = running & fire
        if record:
            self._option_lengths.extend(int(k) for k in option_steps[ended])
        choose = ~running | ended
        greedy = q.argmax(dim=1).cpu().numpy()
        explore = np.random.rand(n) < (0.0 if deterministic else epsilon)
        option[choose] = np.where(explore, np.random.randint(self.n_options, size=n), greedy)[choose]
        option_steps[choose] = 0
        if record:
            np.add.at(self._option_counts, option[choose], 1)
        pi_logits = logits[th.arange(n), th.as_tensor(option)]
        if deterministic:
            actions = pi_logits.argmax(dim=1).cpu().numpy()
        else:
            actions = th.distributions.Categorical(logits=pi_logits).sample().cpu().numpy()
        option_steps += 1
        state.episode_steps[:] += 1
        return actions.astype(np.int64), state

    def predict(  # type: ignore[override]
        self,
        observation: dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, OptionCriticState]:
        """Act; ``state`` carries the running option, its length and the frame history.

        Works for one raw observation or a VecEnv batch. Pass the returned state back in, with
        ``episode_start`` True where an episode began (as ``evaluate_policy`` does).
        ``deterministic=True``: greedy option, termination above 0.5, most likely action.

        :param observation: ``ObjectSearch-v0`` observation (a dict, batched or not)
        :param state: the previous :class:`OptionCriticState` (None at the start)
        :param episode_start: per env, whether ``observation`` starts an episode
        :param deterministic: greedy choices
        :return: actions and the new :class:`OptionCriticState`
        """
        obs, ostate, starts, vectorized = self._predict_inputs(observation, state, episode_start, OptionCriticState)
        actions, ostate = self._step(obs, ostate, starts, deterministic, epsilon=self.exploration_rate)
        return (actions if vectorized else actions[0]), ostate

    # -------------------------------------------------------- rollout collection
    def _reset_training_state(self) -> None:
        super()._reset_training_state()
        self._fresh = []

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        assert self._last_obs is not None and self._train_state is not None
        warmup = self.num_timesteps < learning_starts
        actions, state = self._step(
            self._last_obs,  # type: ignore[arg-type]
            self._train_state,
            self._episode_starts,
            deterministic=False,
            epsilon=1.0 if warmup else self.exploration_rate,
            record=True,
        )
        self._train_state = state
        self._step_cache = {
            "frame": HIEMFrame(state.seg[:, -1], state.depth[:, -1], np.asarray(self._last_obs["target"]).reshape(-1)),  # type: ignore[index]
            "seg": state.seg.copy(),
            "depth": state.depth.copy(),
            "option": state.option.copy(),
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
        assert isinstance(new_obs, dict) and isinstance(replay_buffer, HIEMReplayBuffer)
        frame, _ = self._frame(self._next_observations(new_obs, dones, infos))
        cache, n = self._step_cache, self.n_envs
        terminated = self._terminated(dones, infos)
        replay_buffer.add(
            cache["frame"],
            frame,
            buffer_action,
            reward,
            dones,
            infos,
            subgoal=cache["option"],
            intrinsic_reward=np.zeros(n, dtype=np.float32),
            forced_end=np.zeros(n, dtype=bool),
            proxy_done=terminated,
            valid=np.ones((n, self.n_options), dtype=bool),
            next_valid=np.ones((n, self.n_options), dtype=bool),
        )
        if self.num_timesteps >= self.learning_starts:  # on-policy data for the next actor update
            next_seg = np.concatenate([cache["seg"][:, 1:], frame.seg[:, None]], axis=1)
            next_depth = np.concatenate([cache["depth"][:, 1:], frame.depth[:, None]], axis=1)
            self._fresh.append(
                (
                    cache["seg"],
                    cache["depth"],
                    cache["frame"].target,
                    next_seg,
                    next_depth,
                    np.asarray(buffer_action).reshape(n),
                    cache["option"],
                    np.asarray(reward, dtype=np.float32).reshape(n),
                    terminated.astype(np.float32),
                )
            )
            if len(self._fresh) > 4096:  # bounded, for long (n, "episode") train_freq
                del self._fresh[0]
        # options cut by the episode's end
        self._option_lengths.extend(int(k) for k in cache["option_steps"][np.asarray(dones, dtype=bool)])
        self._last_obs = new_obs
        self._episode_starts = np.asarray(dones, dtype=bool).copy()

    def _on_step(self) -> None:
        """Update the target network and epsilon after each env step (as SB3's DQN)."""
        self._n_calls += 1
        if self._n_calls % max(self.target_update_interval // self.n_envs, 1) == 0:
            polyak_update(self.policy.net.parameters(), self.policy.net_target.parameters(), self.tau)
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
        self.logger.record("rollout/exploration_rate", self.exploration_rate)

    def dump_logs(self) -> None:
        """Add mean option length and option frequencies to SB3's rollout logs."""
        if self._option_lengths:
            self.logger.record("rollout/option_length_mean", float(np.mean(self._option_lengths)))
        total = self._option_counts.sum()
        if total > 0:
            for k in range(self.n_options):
                self.logger.record(f"options/option_{k}", float(self._option_counts[k] / total))
            self._option_counts[:] = 0
        super().dump_logs()

    # ----------------------------------------------------------------- learning
    def _fresh_batch(self) -> FreshTransitions | None:
        if not self._fresh:
            return None
        seg, depth, target, next_seg, next_depth, actions, options, rewards, dones = (
            np.concatenate(column) for column in zip(*self._fresh, strict=True)
        )
        self._fresh = []
        seg_t, depth_t = self._as_tensors(seg, depth)
        next_seg_t, next_depth_t = self._as_tensors(next_seg, next_depth)

        def t(a: np.ndarray, dtype: th.dtype) -> th.Tensor:
            return th.as_tensor(a, device=self.device).to(dtype)

        return FreshTransitions(
            seg=seg_t,
            depth=depth_t,
            target=t(target, th.long),
            next_seg=next_seg_t,
            next_depth=next_depth_t,
            actions=t(actions, th.long),
            options=t(options, th.long),
            rewards=t(rewards, th.float32),
            dones=t(dones, th.float32),
        )

    def critic_loss(self, data: Any) -> th.Tensor:
        """TD loss of Q(s, w) on a replay batch (:class:`HIEMReplayBufferSamples`)."""
        net, options = self.policy.net, data.subgoals
        q, _, _ = net(data.seg, data.depth, data.target)
        with th.no_grad():
            q_next_target, _, _ = self.policy.net_target(data.next_seg, data.next_depth, data.target)
            _, beta_next, _ = net(data.next_seg, data.next_depth, data.target)
            target = critic_target(q_next_target, beta_next, options, data.extrinsic_rewards, data.dones, self.gamma)
        return F.mse_loss(q.gather(1, options.unsqueeze(1)).squeeze(1), target)

    def actor_losses(self, data: FreshTransitions) -> dict[str, th.Tensor]:
        """Termination and intra-option policy losses on on-policy transitions."""
        batch = data.options.shape[0]
        q_both, beta_both, logits_both = self.policy.net(
            th.cat([data.seg, data.next_seg]),
            th.cat([data.depth, data.next_depth]),
            th.cat([data.target, data.target]),
        )
        q, logits = q_both[:batch], logits_both[:batch]
        q_next, beta_next = q_both[batch:], beta_both[batch:]
        with th.no_grad():
            q_next_target, _, _ = self.policy.net_target(data.next_seg, data.next_depth, data.target)
            g = critic_target(q_next_target, beta_next, data.options, data.rewards, data.dones, self.gamma)
            advantage = g - q.gather(1, data.options.unsqueeze(1)).squeeze(1)
        policy_loss, entropy = intra_option_policy_loss(
            logits, data.options, data.actions, advantage, self.entropy_coef
        )
        return {
            "termination_loss": termination_loss(beta_next, q_next, data.options, data.dones, self.termination_reg),
            "policy_loss": policy_loss,
            "entropy": entropy.detach(),
        }

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """One actor update on the fresh transitions and ``gradient_steps`` critic updates."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        logs: dict[str, list[float]] = {"critic_loss": [], "termination_loss": [], "policy_loss": [], "entropy": []}
        fresh = self._fresh_batch()
        for step, data in enumerate(sample_ahead(self.replay_buffer, gradient_steps, batch_size)):
            loss = self.critic_loss(data)
            logs["critic_loss"].append(float(loss.detach()))
            if step == 0 and fresh is not None:
                actor = self.actor_losses(fresh)
                loss = loss + actor["termination_loss"] + actor["policy_loss"]
                for key, value in actor.items():
                    logs[key].append(float(value.detach()))
            self.policy.optimizer.zero_grad()
            loss.backward()
            clip_grad_norm_(self.policy.net.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for key, values in logs.items():
            if values:
                self.logger.record(f"train/{key}", float(np.mean(values)))

    # --------------------------------------------------------------- save / load
    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_fresh"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "OptionCritic",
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


__all__ = [
    "FreshTransitions",
    "OptionCritic",
    "OptionCriticState",
    "critic_target",
    "intra_option_policy_loss",
    "termination_loss",
]
