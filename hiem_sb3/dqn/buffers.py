"""Replay for :class:`~hiem_sb3.dqn.HindsightDQN`: frames stored once, n-step windows, hindsight targets.

Every row ``(t, e)`` holds the downsampled frame ``o_t`` of env ``e`` (the newest frame of the
stacked observation the action was taken on), the action, the episode's target and, as a bit
mask over the scene's targets, which of them the next frame ``o_{t+1}`` shows at their success
threshold. Stacks are rebuilt from the rows behind ``t`` (clipped at the episode's start, as the
acting history is), and the next frame is row ``t + 1``, or the stored terminal frame where the
episode ended. From that one record the buffer serves, for any target:

- n-step returns along the stored trajectory (:func:`nstep_window`), cut where the target is
  reached (terminal), where the episode ended (the terminal frame is bootstrapped: the episode
  ended for another reason) or at the newest row, whose next frame is not known yet;
- hindsight relabelling (:func:`relabel_targets`): a row may be replayed for another target of
  the scene, preferably one that the rest of its episode reached, with the reward the success
  rule would have given for it;
- the discounted return observed for the target (:func:`steps_to_first_hit`): ``gamma ** k`` when
  the target was reached ``k`` steps later in the same episode, a lower bound of ``Q*`` in this
  deterministic env; 0 where it was not (yet) reached.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer

from hiem_envs.memory import check_memory
from hiem_sb3.common.buffers import HIEMFrame, per_env_capacity, unit_float
from hiem_sb3.common.hindsight import MAX_TARGETS, NOT_REACHED, nstep_window, relabel_targets, steps_to_first_hit


class HindsightSamples(NamedTuple):
    """A batch of :class:`HindsightReplayBuffer` (``B`` = batch size, ``T`` = history)."""

    seg: th.Tensor  # (B, T, r, r, L) float in [0, 1]
    depth: th.Tensor  # (B, T, r, r)
    target: th.Tensor  # (B,) long, the (possibly relabelled) target label id
    actions: th.Tensor  # (B,) long
    boot_seg: th.Tensor  # (B, T, r, r, L): the state the n-step target bootstraps from
    boot_depth: th.Tensor
    returns: th.Tensor  # (B,) float, discounted reward within the window
    boot_discounts: th.Tensor  # (B,) float, gamma ** m, 0 where the window ended on the target
    lower_bounds: th.Tensor  # (B,) float, observed discounted return (0 where not reached)
    weights: th.Tensor  # (B,) float, importance weights of prioritised replay (1 without it)
    indices: np.ndarray  # (B,) flat row indices, for priority updates


class HindsightReplayBuffer(ReplayBuffer):
    """Frames stored once per step; n-step, hindsight-relabelled, lower-bounded samples.

    ``add`` takes :class:`~hiem_sb3.common.buffers.HIEMFrame` observations (downsampled by the
    algorithm) and the per-env hit masks. ``buffer_size`` counts transitions in all, as SB3's:
    each env keeps ``max(buffer_size // n_envs, 1)`` rows.

    :param buffer_size: capacity in transitions, all envs together
    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param device: PyTorch device of the sampled tensors
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: not supported (frames are stored once already), must be False
    :param handle_timeout_termination: kept for SB3's signature; time-outs are always bootstrapped
    :param resolution: side of the downsampled maps
    :param history: frames per stacked observation
    :param target_ids: the scene's target label ids (the bits of the hit masks, in order)
    :param gamma: discount of the n-step returns and the lower bounds
    :param n_steps: steps of the n-step returns (1: one-step TD)
    :param hindsight_fraction: share of sampled rows relabelled to another target (0: none)
    :param future_fraction: share of relabelled rows that take a target their episode reached
    :param prioritized: proportional prioritised replay (Schaul et al. 2016)
    :param priority_alpha: exponent of the priorities
    :param priority_beta: exponent of the importance weights
    :param seed: seed of the sampling and relabelling draws
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        resolution: int = 10,
        history: int = 4,
        target_ids: tuple[int, ...] = (),
        gamma: float = 0.99,
        n_steps: int = 1,
        hindsight_fraction: float = 0.0,
        future_fraction: float = 0.5,
        prioritized: bool = False,
        priority_alpha: float = 0.6,
        priority_beta: float = 0.4,
        seed: int | None = None,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("HindsightReplayBuffer stores each frame once; optimize_memory_usage must be False")
        assert isinstance(observation_space, spaces.Dict)
        target_space = observation_space["target"]
        assert isinstance(target_space, spaces.Discrete)
        n_labels = int(target_space.n)
        if not target_ids:
            raise ValueError("HindsightReplayBuffer needs the scene's target label ids (target_ids)")
        if len(target_ids) > MAX_TARGETS:
            raise ValueError(f"at most {MAX_TARGETS} targets fit the hit masks, got {len(target_ids)}")
        rows = per_env_capacity(buffer_size, n_envs)
        check_memory(
            lambda buffer_size: self.memory_needed(buffer_size, n_envs, resolution, n_labels, len(target_ids)),
            {"buffer_size": int(buffer_size)},
            f"HindsightReplayBuffer ({n_envs} envs, {resolution} x {resolution} maps of {n_labels} labels)",
        )
        BaseBuffer.__init__(self, rows, observation_space, action_space, device, n_envs=n_envs)
        self.n_labels, self.resolution, self.history = n_labels, resolution, history
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self.target_ids = np.asarray(target_ids, dtype=np.int64)
        self.slot_of = np.full(n_labels, -1, dtype=np.int64)
        self.slot_of[self.target_ids] = np.arange(len(target_ids))
        self.gamma, self.n_steps = float(gamma), int(n_steps)
        self.hindsight_fraction, self.future_fraction = float(hindsight_fraction), float(future_fraction)
        self.prioritized = prioritized
        self.priority_alpha, self.priority_beta = float(priority_alpha), float(priority_beta)
        self.rng = np.random.default_rng(seed)
        n, cells = n_envs, resolution * resolution
        self.seg = np.zeros((rows, n, cells * n_labels), dtype=np.uint8)
        self.depth = np.zeros((rows, n, cells), dtype=np.uint8)
        self.final_seg = np.zeros((rows, n, cells * n_labels), dtype=np.uint8)  # where the episode ended
        self.final_depth = np.zeros((rows, n, cells), dtype=np.uint8)
        self.offsets = np.zeros((rows, n), dtype=np.int32)  # steps since the episode's first frame
        self.actions = np.zeros((rows, n), dtype=np.int64)
        self.target_slots = np.zeros((rows, n), dtype=np.int64)
        self.hits = np.zeros((rows, n), dtype=np.int64)
        self.dones = np.zeros((rows, n), dtype=bool)  # episode ended after this step, whatever the reason
        self.to_hit = np.full((rows, n, len(target_ids)), NOT_REACHED, dtype=np.uint16)
        self.priorities = np.zeros((rows, n), dtype=np.float64)
        self.max_priority = 1.0
        self._episode_rows: list[list[int]] = [[] for _ in range(n)]
        self._offset = np.zeros(n, dtype=np.int32)

    @staticmethod
    def memory_needed(buffer_size: int, n_envs: int, resolution: int, n_labels: int, n_targets: int) -> int:
        """Bytes of the arrays of a buffer of this size (:meth:`memory_bytes` once built).

        :param buffer_size: transitions in all
        :param n_envs: number of envs
        :param resolution: side of the downsampled maps
        :param n_labels: labels of the catalogue
        :param n_targets: targets of the scene
        """
        rows = per_env_capacity(buffer_size, n_envs) * n_envs
        frame = resolution * resolution * (n_labels + 1)
        return int(rows * (2 * frame + 4 + 8 * 3 + 1 + 2 * n_targets + 8))

    def memory_bytes(self) -> int:
        """Bytes held by the buffer's arrays."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))

    def size(self) -> int:
        """Rows stored per env."""
        return self.buffer_size if self.full else self.pos

    # ------------------------------------------------------------------ writing
    def add(  # type: ignore[override]
        self,
        obs: HIEMFrame,
        next_obs: HIEMFrame,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        *,
        hits: np.ndarray,
    ) -> None:
        """Store one step of every env.

        :param obs: frame of ``o_t`` per env
        :param next_obs: frame of ``o_{t+1}`` (the terminal one where the episode ended; only
            stored there, since elsewhere it is the next row)
        :param action: action per env
        :param reward: extrinsic reward per env (the target's hit bit carries it)
        :param done: the episode ended (terminated or truncated) per env
        :param infos: per-env infos (unused: time-outs and other ends are both bootstrapped)
        :param hits: ``(n_envs,)`` int64 bit masks of the targets ``o_{t+1}`` shows at threshold
        """
        p, n = self.pos, self.n_envs
        ended = np.asarray(done, dtype=bool).reshape(n)
        self.seg[p] = obs.seg.reshape(n, -1)
        self.depth[p] = obs.depth.reshape(n, -1)
        self.offsets[p] = self._offset
        self.actions[p] = np.asarray(action).reshape(n)
        self.target_slots[p] = self.slot_of[np.asarray(obs.target, dtype=np.int64).reshape(n)]
        self.hits[p] = np.asarray(hits, dtype=np.int64).reshape(n)
        self.dones[p] = ended
        self.to_hit[p] = NOT_REACHED
        self.priorities[p] = self.max_priority
        idx = np.flatnonzero(ended)
        if idx.size:
            self.final_seg[p, idx] = next_obs.seg[idx].reshape(idx.size, -1)
            self.final_depth[p, idx] = next_obs.depth[idx].reshape(idx.size, -1)
        for e in range(n):
            rows = self._episode_rows[e]
            rows.append(p)
            if ended[e]:
                self._close_episode(e)
            elif len(rows) >= self.buffer_size:  # the episode's first rows are being overwritten
                del rows[0]
        self._offset = np.where(ended, 0, self._offset + 1).astype(np.int32)
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _close_episode(self, env: int) -> None:
        rows = np.asarray(self._episode_rows[env], dtype=np.int64)
        self.to_hit[rows, env] = steps_to_first_hit(self.hits[rows, env], len(self.target_ids))
        self._episode_rows[env] = []

    def reset_episodes(self) -> None:
        """Forget the open episodes (a new ``learn`` call restarts them)."""
        self._episode_rows = [[] for _ in range(self.n_envs)]
        self._offset[:] = 0

    # ------------------------------------------------------------------ sampling
    def _sampleable(self) -> np.ndarray:
        """``(rows, n_envs)`` mask of the rows whose next frame is stored."""
        mask = np.zeros((self.buffer_size, self.n_envs), dtype=bool)
        mask[: self.size()] = True
        newest = (self.pos - 1) % self.buffer_size
        mask[newest] = self.dones[newest]
        if self.full:  # the oldest rows' stacks would look back into the newest rows
            mask[(self.pos + np.arange(self.history - 1)) % self.buffer_size] = False
        return mask

    def _draw(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        mask = self._sampleable().ravel()
        if not mask.any():
            raise ValueError("HindsightReplayBuffer: nothing to sample yet (no complete transition stored)")
        if not self.prioritized:
            flat = np.flatnonzero(mask)
            return flat[self.rng.integers(0, flat.size, size=batch_size)], np.ones(batch_size)
        p = np.where(mask, self.priorities.ravel(), 0.0) ** self.priority_alpha
        p /= p.sum()
        flat = self.rng.choice(p.size, size=batch_size, p=p)
        weights = (mask.sum() * p[flat]) ** (-self.priority_beta)
        return flat, weights / weights.max()

    def stacks(self, rows: np.ndarray, envs: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame stacks ending at ``rows``: ``(B, T, cells * L)`` and ``(B, T, cells)`` uint8.

        :param rows: newest row of each stack
        :param envs: env of each stack
        :param offsets: steps since the episode's first frame at ``rows`` (the lookback is clipped there)
        """
        t = self.history
        seg = np.empty((rows.size, t, self.seg.shape[2]), dtype=np.uint8)
        depth = np.empty((rows.size, t, self.depth.shape[2]), dtype=np.uint8)
        for k in range(t):
            back = (rows - np.minimum(t - 1 - k, offsets)) % self.buffer_size
            seg[:, k], depth[:, k] = self.seg[back, envs], self.depth[back, envs]
        return seg, depth

    def _window(
        self, rows: np.ndarray, envs: np.ndarray, slots: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = self.n_steps
        steps = (rows[:, None] + np.arange(n)[None]) % self.buffer_size
        e = envs[:, None]
        hit = (self.hits[steps, e] >> slots[:, None]) & 1 == 1
        ended = self.dones[steps, e]
        # a step is available if it was written after row t (not past the newest row) with its next frame
        age = (self.pos - 1 - rows) % self.buffer_size  # steps from row t to the newest row
        newest = np.arange(n)[None] == age[:, None]
        available = (np.arange(n)[None] <= age[:, None]) & ~(newest & ~ended)
        available[:, 0] = True
        return hit, ended, available

    def sample(  # type: ignore[override]
        self, batch_size: int, env: Any = None
    ) -> HindsightSamples:
        """A batch of n-step, hindsight-relabelled samples.

        :param batch_size: number of rows
        :param env: unused (no normalisation)
        """
        flat, weights = self._draw(batch_size)
        rows, envs = flat // self.n_envs, flat % self.n_envs
        reached_later = self.to_hit[rows, envs] < NOT_REACHED
        slots = relabel_targets(
            self.target_slots[rows, envs], reached_later, self.hindsight_fraction, self.future_fraction, self.rng
        )
        hit, ended, available = self._window(rows, envs, slots)
        returns, boot_discount, last = nstep_window(hit, ended, available, self.gamma)
        boot_rows = (rows + last) % self.buffer_size
        boot_done = self.dones[boot_rows, envs]
        next_rows = (boot_rows + 1) % self.buffer_size
        boot_seg, boot_depth = self.stacks(next_rows, envs, self.offsets[boot_rows, envs] + 1)
        boot_seg[:, -1] = np.where(boot_done[:, None], self.final_seg[boot_rows, envs], self.seg[next_rows, envs])
        boot_depth[:, -1] = np.where(boot_done[:, None], self.final_depth[boot_rows, envs], self.depth[next_rows, envs])
        seg, depth = self.stacks(rows, envs, self.offsets[rows, envs])
        to_hit = self.to_hit[rows, envs, slots].astype(np.float64)
        lower = np.where(to_hit < NOT_REACHED, self.gamma**to_hit, 0.0)
        boot = (boot_seg, boot_depth, returns, boot_discount)
        return self._to_samples(seg, depth, slots, rows, envs, *boot, lower, weights, flat)

    def _to_samples(
        self,
        seg: np.ndarray,
        depth: np.ndarray,
        slots: np.ndarray,
        rows: np.ndarray,
        envs: np.ndarray,
        boot_seg: np.ndarray,
        boot_depth: np.ndarray,
        returns: np.ndarray,
        boot_discount: np.ndarray,
        lower: np.ndarray,
        weights: np.ndarray,
        flat: np.ndarray,
    ) -> HindsightSamples:
        b, t, r, n_labels = seg.shape[0], self.history, self.resolution, self.n_labels

        def f32(a: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)

        return HindsightSamples(
            seg=unit_float(seg, self.device).view(b, t, r, r, n_labels),
            depth=unit_float(depth, self.device).view(b, t, r, r),
            target=th.as_tensor(self.target_ids[slots], device=self.device),
            actions=th.as_tensor(self.actions[rows, envs], device=self.device),
            boot_seg=unit_float(boot_seg, self.device).view(b, t, r, r, n_labels),
            boot_depth=unit_float(boot_depth, self.device).view(b, t, r, r),
            returns=f32(returns),
            boot_discounts=f32(boot_discount),
            lower_bounds=f32(lower),
            weights=f32(weights),
            indices=flat,
        )

    def update_priorities(self, indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Set the priorities of sampled rows to their absolute TD errors (plus a small floor).

        :param indices: flat row indices of the batch (``HindsightSamples.indices``)
        :param td_errors: their TD errors
        """
        priorities = np.abs(np.asarray(td_errors, dtype=np.float64)) + 1e-3
        self.priorities.reshape(-1)[indices] = priorities
        self.max_priority = max(self.max_priority, float(priorities.max()))


__all__ = [
    "NOT_REACHED",
    "HindsightReplayBuffer",
    "HindsightSamples",
    "nstep_window",
    "relabel_targets",
    "steps_to_first_hit",
]
