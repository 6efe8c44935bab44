"""Replay buffer of HIEM.

Frames (downsampled per-label segmentation maps and depth, uint8) are stored once, in a ring
per env; each transition keeps the ring indices of its own and its successor's frame history.
So a transition costs one frame (two at an episode's start), not ``2 * history`` frames.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from hiem_envs.memory import check_memory
from hiem_sb3.common.hindsight import NOT_REACHED, relabel_targets, steps_to_first_hit
from hiem_sb3.common.subgoals import HISTORY_LENGTH, default_subgoal_label_ids


def unit_float(array: np.ndarray, device: th.device | str) -> th.Tensor:
    """uint8 maps as a float32 tensor in [0, 1] (``x / 255``, bit for bit, on any device).

    On the CPU NumPy's divide converts and scales in one pass (about 1.5x torch's ``float().div_()``);
    elsewhere the uint8 array goes to the device first (a quarter of the transfer) and is converted there.

    :param array: uint8 maps
    :param device: torch device of the result
    """
    if th.device(device).type == "cpu":
        return th.from_numpy(scale_maps(array))
    return th.as_tensor(array, device=device).float().div_(255.0)


def scale_maps(array: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """uint8 maps as float32 in [0, 1], :func:`unit_float`'s bits on the CPU, into ``out`` if given.

    :param array: uint8 maps
    :param out: a float32 array of the same shape to write into (None: a new one)
    """
    return np.divide(array, np.float32(255.0), dtype=np.float32, out=out)


def per_env_capacity(buffer_size: int, n_envs: int) -> int:
    """Transitions each env keeps of a replay of ``buffer_size`` in all (SB3's rule: at least one).

    :param buffer_size: transitions, all envs together
    :param n_envs: number of envs
    """
    return max(int(buffer_size) // int(n_envs), 1)


class HIEMFrame(NamedTuple):
    """One downsampled frame per env, as stored in the buffer."""

    seg: np.ndarray  # uint8 (n_envs, r, r, n_labels): per-label area share * 255 (channels last)
    depth: np.ndarray  # uint8 (n_envs, r, r): depth / max_depth * 255
    target: np.ndarray  # int (n_envs,): target label id


class HIEMReplayBufferSamples(NamedTuple):
    """A batch for HIEM's four updates (``B`` = batch size, ``T`` = history, ``G`` = sub-goals)."""

    seg: th.Tensor  # (B, T, r, r, L) float in [0, 1]
    depth: th.Tensor  # (B, T, r, r) float in [0, 1]
    target: th.Tensor  # (B,) long
    next_seg: th.Tensor
    next_depth: th.Tensor
    actions: th.Tensor  # (B,) long
    subgoals: th.Tensor  # (B,) long, the option running when the action was taken
    extrinsic_rewards: th.Tensor  # (B,) float
    intrinsic_rewards: th.Tensor  # (B,) float
    dones: th.Tensor  # (B,) float, episode terminated (time-outs excluded)
    forced_ends: th.Tensor  # (B,) float, option ended at s' whatever the termination head says
    proxy_dones: th.Tensor  # (B,) float, terminal for the proxy (sub-goal reached or lost)
    valid: th.Tensor  # (B, G) bool, valid sub-goals in s
    next_valid: th.Tensor  # (B, G) bool, valid sub-goals in s'
    returns: th.Tensor  # (B,) float, discounted extrinsic return observed from s (0 until the episode ends)
    #: (B, T + 1, r, r) float: the running sub-goal's label channel of the T + 1 frames of s and s' (zeros for
    #: "random"), where the buffer knows the sub-goals' labels (``subgoal_label_ids``); else ``(B, 0)``
    channel: th.Tensor | None = None


class HIEMReplayBuffer(ReplayBuffer):
    """Replay buffer storing each downsampled frame once, plus the hierarchy's per-step data.

    ``add`` takes :class:`HIEMFrame` observations (already downsampled by HIEM), not raw ones.

    :param buffer_size: max number of transitions, all envs together (as SB3's): each env keeps
        ``max(buffer_size // n_envs, 1)``, which :attr:`buffer_size` holds once built
    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :param action_space: Discrete atomic actions
    :param device: PyTorch device of the sampled tensors
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: not supported (frames are already shared), must be False
    :param handle_timeout_termination: treat time-outs as non-terminal (bootstrap through them)
    :param resolution: side of the downsampled maps
    :param history: frames per stacked observation
    :param n_subgoals: number of sub-goals including "random" (default: catalogue's + 1)
    :param gamma: discount of the observed returns (``returns``), written when an episode ends
    :param target_ids: the scene's target label ids, for hindsight relabelling (``add(hits=...)``
        then records which of them each next frame shows at its success threshold)
    :param hindsight_fraction: share of sampled rows replayed for another target of the scene, with
        that target's reward, termination and observed return (0: none, the paper's)
    :param future_fraction: share of the relabelled rows that take a target their episode reached
    :param subgoal_label_ids: label id of each object sub-goal (the last sub-goal, "random", has
        none): samples then carry each row's sub-goal channel (``channel``), gathered from the
        uint8 frames, which spares the learner gathering it from the float maps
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
        history: int = HISTORY_LENGTH,
        n_subgoals: int | None = None,
        gamma: float = 0.99,
        target_ids: tuple[int, ...] = (),
        hindsight_fraction: float = 0.0,
        future_fraction: float = 0.5,
        subgoal_label_ids: tuple[int, ...] = (),
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("HIEMReplayBuffer shares frames already; optimize_memory_usage must be False")
        assert isinstance(observation_space, spaces.Dict)
        target_space = observation_space["target"]
        assert isinstance(target_space, spaces.Discrete)
        n_labels = int(target_space.n)
        n_subgoals = n_subgoals or len(default_subgoal_label_ids(n_labels)) + 1
        if hindsight_fraction > 0 and not target_ids:
            raise ValueError("hindsight relabelling needs the scene's target label ids (target_ids)")
        # before any array exists: a refused size leaves nothing half-built
        check_memory(
            lambda buffer_size, history: self.memory_needed(
                buffer_size, n_envs, resolution, history, n_labels, n_subgoals, len(target_ids)
            ),
            {"buffer_size": int(buffer_size), "history": int(history)},
            f"HIEMReplayBuffer ({n_envs} envs, {resolution} x {resolution} maps of {n_labels} labels)",
        )
        buffer_size = per_env_capacity(buffer_size, n_envs)
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.n_labels = n_labels
        self.n_subgoals = n_subgoals
        self.resolution = resolution
        self.history = history
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        # at most two frames are written per step, and a row looks back ``history - 1`` steps
        self.n_frames = 2 * buffer_size + 2 * history
        r, n = resolution, n_envs
        self.frame_seg = np.zeros((self.n_frames, n, r, r, self.n_labels), dtype=np.uint8)
        self.frame_depth = np.zeros((self.n_frames, n, r, r), dtype=np.uint8)
        self.obs_frames = np.zeros((buffer_size, n, history), dtype=np.int32)
        self.next_obs_frames = np.zeros((buffer_size, n, history), dtype=np.int32)
        self.targets = np.zeros((buffer_size, n), dtype=np.int16)
        self.actions = np.zeros((buffer_size, n), dtype=np.int16)
        self.subgoals = np.zeros((buffer_size, n), dtype=np.int16)
        self.rewards = np.zeros((buffer_size, n), dtype=np.float32)
        self.intrinsic_rewards = np.zeros((buffer_size, n), dtype=np.float32)
        self.dones = np.zeros((buffer_size, n), dtype=np.float32)
        self.timeouts = np.zeros((buffer_size, n), dtype=np.float32)
        self.forced_ends = np.zeros((buffer_size, n), dtype=bool)
        self.proxy_dones = np.zeros((buffer_size, n), dtype=bool)
        self.valid = np.zeros((buffer_size, n, self.n_subgoals), dtype=bool)
        self.next_valid = np.zeros((buffer_size, n, self.n_subgoals), dtype=bool)
        # Observed discounted return-to-go of each row, filled in once its episode has ended; 0
        # before that, which with non-negative rewards is still a lower bound of the value.
        self.gamma = gamma
        self.returns = np.zeros((buffer_size, n), dtype=np.float32)
        self._episode_rows: list[deque[int]] = [deque(maxlen=buffer_size) for _ in range(n)]
        self.target_ids = np.asarray(target_ids, dtype=np.int64)
        self.slot_of = np.full(n_labels, -1, dtype=np.int64)
        self.slot_of[self.target_ids] = np.arange(self.target_ids.size)
        self.hindsight_fraction, self.future_fraction = float(hindsight_fraction), float(future_fraction)
        self.hits = np.zeros((buffer_size, n), dtype=np.int64)
        self.to_hit = np.full((buffer_size, n, self.target_ids.size), NOT_REACHED, dtype=np.uint16)
        # label of each sub-goal index, -1 for "random" (and any index past the objects')
        self.subgoal_labels = np.full(self.n_subgoals, -1, dtype=np.int64)
        ids = np.asarray(subgoal_label_ids, dtype=np.int64)[: self.n_subgoals - 1]
        self.subgoal_labels[: len(ids)] = ids
        self._channels = len(ids) > 0
        self._frame_pos = np.zeros(n, dtype=np.int64)
        self._history = np.zeros((n, history), dtype=np.int32)
        self._episode_start = np.ones(n, dtype=bool)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a buffer pickled before the buffer served sub-goal channels: the nets gather them from the frames
        self.__dict__.update(state)
        if "_channels" not in state:
            self.subgoal_labels = np.full(self.n_subgoals, -1, dtype=np.int64)
            self._channels = False

    @staticmethod
    def memory_needed(
        buffer_size: int, n_envs: int, resolution: int, history: int, n_labels: int, n_subgoals: int, n_targets: int = 0
    ) -> int:
        """Bytes the arrays of a buffer with these sizes take (what :meth:`memory_bytes` reports once built).

        :param buffer_size: transitions, all envs together (each keeps ``max(buffer_size // n_envs, 1)``)
        :param n_envs: number of envs
        :param resolution: side of the downsampled maps
        :param history: frames per stacked observation
        :param n_labels: labels of the catalogue
        :param n_subgoals: sub-goals including "random"
        :param n_targets: the scene's targets kept for hindsight relabelling (``target_ids``)
        """
        buffer_size = per_env_capacity(buffer_size, n_envs)
        frames = (2 * buffer_size + 2 * history) * n_envs * resolution * resolution * (n_labels + 1)
        # per row: 2 x history int32 frame indices, 3 int16, 5 float32, 2 bool, 2 x n_subgoals bool, int64 hits,
        # uint16 steps to each target
        rows = buffer_size * n_envs * (8 * history + 6 + 20 + 2 + 2 * n_subgoals + 8 + 2 * n_targets)
        # + ring positions, history, episode starts; the target ids and their slot per label; the sub-goals' labels
        return int(frames + rows + n_envs * (4 * history + 8 + 1) + 8 * (n_targets + n_labels + n_subgoals))

    def memory_bytes(self) -> int:
        """Bytes held by the buffer's arrays (allocated, whether filled or not)."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))

    def _write_frame(self, envs: np.ndarray, frame: HIEMFrame) -> np.ndarray:
        slots = self._frame_pos[envs]
        self.frame_seg[slots, envs] = frame.seg[envs]
        self.frame_depth[slots, envs] = frame.depth[envs]
        self._frame_pos[envs] = (slots + 1) % self.n_frames
        return slots.astype(np.int32)

    def add(  # type: ignore[override]
        self,
        obs: HIEMFrame,
        next_obs: HIEMFrame,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        *,
        subgoal: np.ndarray,
        intrinsic_reward: np.ndarray,
        forced_end: np.ndarray,
        proxy_done: np.ndarray,
        valid: np.ndarray,
        next_valid: np.ndarray,
        hits: np.ndarray | None = None,
    ) -> None:
        """Store one step of every env.

        :param obs: frame of s (only written at an episode's start; later it is the previous s')
        :param next_obs: frame of s' (the terminal observation where the episode ended)
        :param action: atomic action per env
        :param reward: extrinsic reward per env
        :param done: episode ended (terminated or truncated) per env
        :param infos: per-env infos (``TimeLimit.truncated`` marks time-outs)
        :param subgoal: sub-goal index running when the action was taken
        :param intrinsic_reward: 0/1 intrinsic reward at s'
        :param forced_end: the option ended at s' for a reason other than the termination head
        :param proxy_done: terminal for the proxy (sub-goal reached or lost, or episode end)
        :param valid: valid sub-goal mask in s, ``(n_envs, n_subgoals)``
        :param next_valid: valid sub-goal mask in s'
        :param hits: ``(n_envs,)`` int64 bit masks of the ``target_ids`` that s' shows at their
            success threshold (:func:`~hiem_sb3.common.hindsight.hit_masks`; None: none)
        """
        all_envs = np.arange(self.n_envs)
        starts = all_envs[self._episode_start]
        if starts.size:
            self._history[starts] = self._write_frame(starts, obs)[:, None]
        new_slots = self._write_frame(all_envs, next_obs)
        next_history = np.concatenate([self._history[:, 1:], new_slots[:, None]], axis=1)

        pos = self.pos
        self.obs_frames[pos] = self._history
        self.next_obs_frames[pos] = next_history
        self.targets[pos] = np.asarray(obs.target)
        self.actions[pos] = np.asarray(action).reshape(self.n_envs)
        self.subgoals[pos] = subgoal
        self.rewards[pos] = np.asarray(reward).reshape(self.n_envs)
        self.intrinsic_rewards[pos] = intrinsic_reward
        self.dones[pos] = np.asarray(done).reshape(self.n_envs)
        if self.handle_timeout_termination:
            self.timeouts[pos] = np.array([info.get("TimeLimit.truncated", False) for info in infos])
        self.forced_ends[pos] = forced_end
        self.proxy_dones[pos] = proxy_done
        self.valid[pos] = valid
        self.next_valid[pos] = next_valid
        self.returns[pos] = 0.0
        self.hits[pos] = 0 if hits is None else np.asarray(hits, dtype=np.int64).reshape(self.n_envs)
        self.to_hit[pos] = NOT_REACHED
        ended = np.asarray(done, dtype=bool).reshape(self.n_envs)
        for j in range(self.n_envs):
            self._episode_rows[j].append(pos)
            if ended[j]:
                self._write_returns(j)

        self._history = next_history
        self._episode_start = ended.copy()
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _write_returns(self, env: int) -> None:
        """Fill in the discounted return-to-go of env ``env``'s finished episode (0 after its end)."""
        g = 0.0
        rows = self._episode_rows[env]
        if self.target_ids.size and rows:
            ordered = np.asarray(rows, dtype=np.int64)
            self.to_hit[ordered, env] = steps_to_first_hit(self.hits[ordered, env], self.target_ids.size)
        while rows:
            pos = rows.pop()
            g = float(self.rewards[pos, env]) + self.gamma * g
            self.returns[pos, env] = g

    def sample(  # type: ignore[override]
        self, batch_size: int, env: VecNormalize | None = None
    ) -> HIEMReplayBufferSamples:
        """Sample ``batch_size`` transitions uniformly (over rows and envs)."""
        return self.samples_from_raw(self.raw_sample(batch_size))

    def raw_sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """The NumPy half of :meth:`sample`: draw the transitions and gather their arrays (frames as uint8).

        ``samples_from_raw(raw_sample(n))`` is ``sample(n)``, bit for bit and with the same draws;
        the concurrent learner (:mod:`hiem_sb3.common.concurrent`) gathers in the acting process
        and converts in the learning one.

        :param batch_size: transitions to draw
        :return: arrays named as :meth:`raw_layout` says
        """
        upper = self.buffer_size if self.full else self.pos
        return self._raw(np.random.randint(0, upper, size=batch_size))

    def raw_layout(self, batch_size: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Shape and dtype of each array of :meth:`raw_sample`.

        :param batch_size: transitions per batch
        """
        r, t, b = self.resolution, self.history, batch_size
        per_transition = {
            "seg": ((t + 1, r, r, self.n_labels), self.frame_seg.dtype),
            "depth": ((t + 1, r, r), self.frame_depth.dtype),
            "valid": ((self.n_subgoals,), self.valid.dtype),
            "next_valid": ((self.n_subgoals,), self.next_valid.dtype),
        }
        if self._channels:
            per_transition["channel"] = ((t + 1, r, r), self.frame_seg.dtype)
        scalars = {name: ((), getattr(self, name).dtype) for name in _RAW_SCALARS}
        return {name: ((b, *shape), np.dtype(dtype)) for name, (shape, dtype) in {**per_transition, **scalars}.items()}

    def _raw(self, batch_inds: np.ndarray) -> dict[str, np.ndarray]:
        envs = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        # s' is s's history shifted by one frame (``add``), so the T + 1 frames of s and s' are
        # gathered once, as (B, T + 1, ...): s and s' are views of it, which :func:`shared_history`
        # gets back, and each frame is converted (and reduced by the high level) once, not twice
        frames = np.concatenate([self.obs_frames[batch_inds, envs], self.next_obs_frames[batch_inds, envs][:, -1:]], 1)
        raw = {
            "seg": self.frame_seg[frames, envs[:, None]],
            "depth": self.frame_depth[frames, envs[:, None]],
            "valid": self.valid[batch_inds, envs],
            "next_valid": self.next_valid[batch_inds, envs],
        }
        for name in _RAW_SCALARS:
            raw[name] = getattr(self, name)[batch_inds, envs]
        if self._channels:  # the sub-goal's channel of each frame, zeros for "random"
            labels = self.subgoal_labels[raw["subgoals"].astype(np.int64)]
            channel = self.frame_seg[frames, envs[:, None], :, :, np.maximum(labels, 0)[:, None]]
            channel[labels < 0] = 0
            raw["channel"] = channel
        if self.hindsight_fraction > 0:
            self._relabel(raw, batch_inds, envs)
        return raw

    def _relabel(self, raw: dict[str, np.ndarray], batch_inds: np.ndarray, envs: np.ndarray) -> None:
        """Hindsight relabelling of the extrinsic target (:func:`~hiem_sb3.common.hindsight.relabel_targets`):
        a relabelled row gets its new target's reward and termination at s' (its hit bit) and its
        observed discounted return; sub-goals, options and validity do not depend on the target."""
        own = self.slot_of[np.asarray(raw["targets"], dtype=np.int64)]
        to_hit = self.to_hit[batch_inds, envs]  # (B, K)
        rng = np.random.default_rng(np.random.randint(2**31))  # drawn from the seeded global generator
        slots = relabel_targets(own, to_hit < NOT_REACHED, self.hindsight_fraction, self.future_fraction, rng)
        moved = np.flatnonzero(slots != own)
        if moved.size == 0:
            return
        s = slots[moved]
        hit = ((self.hits[batch_inds[moved], envs[moved]] >> s) & 1).astype(np.float32)
        steps = to_hit[moved, s].astype(np.float64)
        raw["targets"][moved] = self.target_ids[s]
        raw["rewards"][moved] = hit
        raw["dones"][moved] = hit
        raw["timeouts"][moved] = 0.0
        raw["returns"][moved] = np.where(steps < NOT_REACHED, self.gamma**steps, 0.0)

    def samples_from_raw(self, raw: dict[str, np.ndarray]) -> HIEMReplayBufferSamples:
        """The tensor half of :meth:`sample`: a :class:`HIEMReplayBufferSamples` of :meth:`raw_sample`'s arrays.

        :param raw: arrays named as :meth:`raw_layout` says (``seg``, ``depth`` and ``channel`` may be
            float32 in [0, 1] already, as :func:`unit_float` makes them)
        """

        def unit(a: np.ndarray) -> th.Tensor:  # float32: scaled already (the concurrent learner's slots)
            return th.from_numpy(a).to(self.device) if a.dtype == np.float32 else unit_float(a, self.device)

        seg_both, depth_both = unit(raw["seg"]), unit(raw["depth"])
        seg, next_seg, depth, next_depth = seg_both[:, :-1], seg_both[:, 1:], depth_both[:, :-1], depth_both[:, 1:]
        dones = raw["dones"] * (1.0 - raw["timeouts"])

        # as_tensor: no copy on the CPU (the raw arrays are the sample's own, or a learner slot's for its request)
        def f32(a: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.asarray(a, dtype=np.float32), device=self.device)

        def i64(a: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.asarray(a, dtype=np.int64), device=self.device)

        return HIEMReplayBufferSamples(
            seg=seg,
            depth=depth,
            target=i64(raw["targets"]),
            next_seg=next_seg,
            next_depth=next_depth,
            actions=i64(raw["actions"]),
            subgoals=i64(raw["subgoals"]),
            extrinsic_rewards=f32(raw["rewards"]),
            intrinsic_rewards=f32(raw["intrinsic_rewards"]),
            dones=f32(dones),
            forced_ends=f32(raw["forced_ends"]),
            proxy_dones=f32(raw["proxy_dones"]),
            valid=th.as_tensor(raw["valid"], device=self.device),
            next_valid=th.as_tensor(raw["next_valid"], device=self.device),
            returns=f32(raw["returns"]),
            channel=unit(raw["channel"])
            if "channel" in raw
            else th.zeros((len(raw["subgoals"]), 0), device=self.device),
        )

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> HIEMReplayBufferSamples:
        return self.samples_from_raw(self._raw(batch_inds))


#: per-transition scalar arrays of the buffer that a sample gathers
_RAW_SCALARS = (
    "targets",
    "actions",
    "subgoals",
    "rewards",
    "intrinsic_rewards",
    "dones",
    "timeouts",
    "forced_ends",
    "proxy_dones",
    "returns",
)


def shared_history(seg: th.Tensor, next_seg: th.Tensor) -> th.Tensor | None:
    """The ``(B, T + 1, ...)`` frames that s and s' are views of, as :class:`HIEMReplayBuffer` samples them.

    :param seg: s's history ``(B, T, ...)``
    :param next_seg: s''s history ``(B, T, ...)``
    :return: the shared frames, or None where ``seg`` and ``next_seg`` are not views of one such tensor
    """
    base = seg._base
    if (
        base is None
        or next_seg._base is not base
        or base.dim() != seg.dim()
        or base.shape[0] != seg.shape[0]
        or base.shape[1] != seg.shape[1] + 1
        or base.shape[2:] != seg.shape[2:]
        or seg.data_ptr() != base.data_ptr()
        or next_seg.data_ptr() != base[:, 1:].data_ptr()
        or seg.stride() != base.stride()
        or next_seg.stride() != base.stride()
    ):
        return None
    return base


_sampler: tuple[int, ThreadPoolExecutor] | None = None


def _sampler_thread() -> ThreadPoolExecutor:
    """The process's replay-sampling thread (a fresh one in a forked child, where the parent's is gone)."""
    global _sampler
    if _sampler is None or _sampler[0] != os.getpid():
        _sampler = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="hiem-replay-sampler"))
    return _sampler[1]


def sample_ahead(buffer: ReplayBuffer, n_batches: int, batch_size: int) -> Iterator[Any]:
    """``n_batches`` calls of ``buffer.sample(batch_size)``, each drawn on a worker thread while the
    caller trains on the one before.

    The gather and the uint8-to-float conversion of a batch release the GIL, so on a second core
    they cost the update next to nothing. The draws are the same, in the same order, as
    ``n_batches`` calls in a loop: only the sampling thread draws from NumPy's global generator
    meanwhile, and no batch is drawn past the last (so the generator's state after the loop is
    that of the loop's). The buffer must not change while the batches are consumed, as it does not
    inside an SB3 ``train`` call.

    :param buffer: the replay buffer
    :param n_batches: number of batches (gradient steps)
    :param batch_size: transitions per batch
    """
    if n_batches <= 1:  # nothing to overlap
        for _ in range(n_batches):
            yield buffer.sample(batch_size)
        return
    pool = _sampler_thread()
    future = pool.submit(buffer.sample, batch_size)
    for k in range(n_batches):
        batch = future.result()
        if k + 1 < n_batches:
            future = pool.submit(buffer.sample, batch_size)
        yield batch


def stack_frames(history: Sequence[HIEMFrame]) -> HIEMFrame:
    """Stack a list of per-env frames along a new time axis 1 (helper for tests/tools)."""
    return HIEMFrame(
        seg=np.stack([f.seg for f in history], axis=1),
        depth=np.stack([f.depth for f in history], axis=1),
        target=history[-1].target,
    )
