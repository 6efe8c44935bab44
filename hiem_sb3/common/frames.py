"""Frame processing shared by HIEM and the Option-Critic baseline.

Both algorithms see the same inputs: each raw ``ObjectSearch-v0`` observation becomes one
downsampled uint8 frame (per-label area shares, channels last; depth as a share of the
observation space's ``max_depth``; the target label), and the policy gets the last
``history`` frames, an episode's first frame filling the whole history.

The hierarchy state of either algorithm is a 6-tuple ``(subgoal-or-option, option_steps,
episode_steps, seg, depth, visible)`` of per-env arrays (:class:`hiem_sb3.hiem.hiem.HIEMState`,
:class:`hiem_sb3.option_critic.option_critic.OptionCriticState`); :func:`push_frame` rolls it.
"""

from __future__ import annotations

import os

import numpy as np
import torch as th
from gymnasium import spaces

from hiem_envs.pooling import POOLED_KEYS
from hiem_sb3.common.buffers import HIEMFrame
from hiem_sb3.common.subgoals import (
    downsample_depth,
    downsample_segmentation,
    label_shares,
    quantize_depth,
    quantize_shares,
)

#: depth scale used when the observation space has no finite positive upper bound
DEFAULT_MAX_DEPTH = 10.0


def max_depth_of(observation_space: spaces.Space) -> float:
    """Depth scale of the uint8 depth maps: the ``depth`` Box's upper bound.

    :param observation_space: the ``ObjectSearch-v0`` Dict observation space
    :return: ``max(depth.high)``, or :data:`DEFAULT_MAX_DEPTH` if that is not finite and positive
    """
    depth_space = observation_space["depth"]  # type: ignore[index]
    max_depth = float(np.max(depth_space.high))
    if not np.isfinite(max_depth) or max_depth <= 0:
        return DEFAULT_MAX_DEPTH
    return max_depth


def make_frame(
    obs: dict[str, np.ndarray], n_labels: int, resolution: int, max_depth: float
) -> tuple[HIEMFrame, np.ndarray]:
    """Downsampled uint8 frame of a batched raw observation, and the full-resolution label shares.

    Where the observation carries the env's per-pose pooled keys at this ``resolution``
    (:mod:`hiem_envs.pooling`) they are used as they are: the same numbers, computed once per pose.

    :param obs: batched ``ObjectSearch-v0`` observation (``segmentation`` ``(B, H, W)``,
        ``depth`` ``(B, H, W)``, ``target`` ``(B,)``)
    :param n_labels: number of segmentation labels
    :param resolution: side of the downsampled maps
    :param max_depth: depth that maps to 255 (see :func:`max_depth_of`)
    :return: the :class:`HIEMFrame` (seg ``(B, r, r, L)``, depth ``(B, r, r)``, target ``(B,)``)
        and the label shares ``(B, L)`` of the full-resolution image (``shares > 0`` = visible)
    """
    seg = np.asarray(obs["segmentation"])
    pooled = _pooled_frame(obs, n_labels, resolution)
    if pooled is not None:
        return pooled
    shares = label_shares(seg, n_labels)
    frame = HIEMFrame(
        seg=quantize_shares(downsample_segmentation(seg, n_labels, resolution, channels_last=True)),
        depth=quantize_depth(downsample_depth(obs["depth"], resolution), max_depth),
        target=np.asarray(obs["target"], dtype=np.int64).reshape(seg.shape[0]),
    )
    return frame, shares


def _pooled_frame(obs: dict[str, np.ndarray], n_labels: int, resolution: int) -> tuple[HIEMFrame, np.ndarray] | None:
    """The frame from the env's per-pose pooled keys (``ObjectSearchVectorEnv(pooled_resolution=...)``),
    None when they are absent or pooled at another resolution. They are the same numbers
    :func:`make_frame` computes from ``segmentation`` and ``depth``, looked up instead of recomputed."""
    if not all(k in obs for k in POOLED_KEYS):
        return None
    seg, depth, shares = (np.asarray(obs[k]) for k in POOLED_KEYS)
    batch, cells = seg.shape[0], resolution * resolution
    if seg.shape != (batch, cells * n_labels) or depth.shape != (batch, cells) or shares.shape != (batch, n_labels):
        return None
    frame = HIEMFrame(
        seg=seg.reshape(batch, resolution, resolution, n_labels),
        depth=depth.reshape(batch, resolution, resolution),
        target=np.asarray(obs["target"], dtype=np.int64).reshape(batch),
    )
    return frame, shares


def empty_history(n_envs: int, history: int, resolution: int, n_labels: int) -> tuple[np.ndarray, ...]:
    """The fields of an empty option state (HIEM's and Option-Critic's, in their order): no option yet (-1),
    no steps, an all-zero frame history.

    :param n_envs: number of envs
    :param history: frames in the history
    :param resolution: side of the downsampled maps
    :param n_labels: segmentation labels
    :return: option, option steps, episode steps, segmentation, depth and visible-label histories
    """
    t, r = history, resolution
    return (
        np.full(n_envs, -1, dtype=np.int64),
        np.zeros(n_envs, dtype=np.int64),
        np.zeros(n_envs, dtype=np.int64),
        np.zeros((n_envs, t, r, r, n_labels), dtype=np.uint8),
        np.zeros((n_envs, t, r, r), dtype=np.uint8),
        np.zeros((n_envs, t, n_labels), dtype=bool),
    )


def push_frame(
    state: tuple[np.ndarray, ...], frame: HIEMFrame, visible: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Roll a hierarchy state's frame history by one frame (the inputs are not modified).

    Where ``starts`` is True (an episode's first observation) the frame fills the whole history
    and the running sub-goal/option is cleared (``-1``) with its option and episode step counts.

    :param state: ``(choice, option_steps, episode_steps, seg, depth, visible)`` per-env arrays
        (seg ``(n, T, r, r, L)``, depth ``(n, T, r, r)``, visible ``(n, T, L)``)
    :param frame: the new frame of each env
    :param visible: ``(n, L)`` bool, labels visible in the new frame
    :param starts: ``(n,)`` bool, envs whose episode starts with this frame
    :return: the new 6-tuple, in the same order (wrap it in the caller's NamedTuple)
    """
    choice, option_steps, episode_steps, seg, depth, vis = state
    seg = np.concatenate([seg[:, 1:], frame.seg[:, None]], axis=1)
    depth = np.concatenate([depth[:, 1:], frame.depth[:, None]], axis=1)
    vis = np.concatenate([vis[:, 1:], visible[:, None]], axis=1)
    seg[starts] = frame.seg[starts, None]
    depth[starts] = frame.depth[starts, None]
    vis[starts] = visible[starts, None]
    choice, option_steps, episode_steps = choice.copy(), option_steps.copy(), episode_steps.copy()
    choice[starts], option_steps[starts], episode_steps[starts] = -1, 0, 0
    return choice, option_steps, episode_steps, seg, depth, vis


def configure_threads(num_threads: int | None) -> None:
    """Set ``torch.set_num_threads`` (process-wide) as HIEM and OptionCritic do at construction.

    Small nets gain little from more threads, and OpenMP threads slow down badly when the cores
    are shared (measured 3x slower learn with 2 threads on a busy 2-core machine).

    :param num_threads: ``0`` = leave torch alone; ``None`` = 1 thread unless the user chose via
        ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS``; otherwise that many threads
    """
    if num_threads == 0:
        return
    if num_threads is None:
        if os.environ.get("OMP_NUM_THREADS") or os.environ.get("MKL_NUM_THREADS"):
            return
        num_threads = 1
    th.set_num_threads(num_threads)
