"""HIEM's high-level trunk as an SB3 features extractor, for the DQN and A2C (A3C row) baselines.

The paper's fairness rule (section IV-B): all methods "share similar network architectures"
and "take the predicted semantic segmentation and the depth map as the inputs". So
:class:`HIEMTrunkExtractor` turns the raw ``ObjectSearch-v0`` observation into exactly the
inputs HIEM feeds its high-level network (per-label area shares of the segmentation and the
mean depth, both downsampled to 10 x 10 and quantised to uint8 like HIEM's replay buffer does,
with :mod:`hiem_sb3.common.subgoals`), and applies the trunk of
:class:`hiem_sb3.hiem.policies.HighLevelNetwork` (1x1 convolution over the label maps, separate
segmentation / depth / target layers, fusion). SB3 then puts its own linear heads on top
(``net_arch=[]``: the Q head of DQN, the policy and value heads of A2C).

History: DQN and A2C see the last 4 observations through Gymnasium's
``FrameStackObservation`` (see :func:`wrap_history`), which stacks every key of the Dict
observation and, like HIEM, fills the history with the first frame of an episode
(``padding_type="reset"``). SB3's ``VecFrameStack`` was not used because it cannot stack the
``Discrete`` target and pads with zeros. The extractor also accepts an unstacked observation
(history 1).

Pooled maps: where the observation also has the vector env's per-pose pooled maps
(``pooled_segmentation`` and ``pooled_depth``, from ``pooled_resolution=10``, or
:class:`hiem_envs.pooling.PooledObservation` on a single env), the extractor reads them instead of
pooling the raw maps in every forward: they are the same uint8 numbers, so the features are the
same bit for bit, and the parameters are the same either way (a model trained on one path acts on
the other).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.wrappers import FilterObservation, FrameStackObservation
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from hiem_envs.memory import check_memory
from hiem_sb3.common.buffers import unit_float
from hiem_sb3.common.networks import HighLevelNetwork
from hiem_sb3.common.subgoals import (
    HISTORY_LENGTH,
    downsample_depth,
    downsample_segmentation,
    quantize_depth,
    quantize_shares,
)

#: keys of the observation the baselines see (the same inputs as HIEM: no RGB)
INPUT_KEYS = ("segmentation", "depth", "target")
#: the env's pooled maps of ``segmentation`` and ``depth``, kept beside them where the env has them
POOLED_MAP_KEYS = ("pooled_segmentation", "pooled_depth")


def input_keys(space: spaces.Space) -> list[str]:
    """The keys of ``space`` the baselines' trunk reads: :data:`INPUT_KEYS`, and :data:`POOLED_MAP_KEYS`
    where the space has them.

    :param space: an ``ObjectSearch-v0`` observation space
    """
    present = set(space.spaces) if isinstance(space, spaces.Dict) else set()
    return [*INPUT_KEYS, *(k for k in POOLED_MAP_KEYS if k in present)]


def wrap_history(env: gym.Env, history: int = HISTORY_LENGTH) -> gym.Env:
    """Keep HIEM's inputs (segmentation, depth, target) and stack the last ``history`` observations.

    The wrappers pass ``reset`` options and ``info`` through, so
    :func:`hiem_sb3.evaluate` and :class:`hiem_sb3.ObjectSearchEvalCallback` work on the result.

    The env's pooled maps (:data:`POOLED_MAP_KEYS`, e.g. from
    :class:`hiem_envs.pooling.PooledObservation`) are kept too where it has them.

    :param env: an ``ObjectSearch-v0`` env
    :param history: number of stacked observations (4 in the paper); 1 disables stacking
    :return: the wrapped env
    """
    if isinstance(history, bool) or not isinstance(history, int | np.integer):
        raise TypeError(f"history must be an int, got {type(history).__name__}")
    if history < 1:
        raise ValueError(f"history must be >= 1, got {history}")
    space = env.observation_space
    keys = input_keys(space)
    if isinstance(space, spaces.Dict) and all(k in space.spaces for k in INPUT_KEYS):
        frame = sum(int(np.prod(space[k].shape or (1,))) * np.dtype(space[k].dtype or np.int64).itemsize for k in keys)
        # the wrapper keeps ``history`` frames and returns a stacked copy of them
        check_memory(lambda history: 2 * history * frame, {"history": int(history)}, "the frame stack of one env")
    wrapped: gym.Env = FilterObservation(env, keys)
    if history > 1:
        wrapped = FrameStackObservation(wrapped, history, padding_type="reset")
    return wrapped


def _space_info(observation_space: spaces.Dict) -> tuple[int, int, float]:
    """(n_labels, history, max_depth) of a stacked or unstacked ObjectSearch Dict space."""
    missing = [k for k in INPUT_KEYS if k not in observation_space.spaces]
    if missing:
        raise ValueError(
            f"HIEMTrunkExtractor needs an ObjectSearch-v0 Dict observation with keys {list(INPUT_KEYS)}; "
            f"missing {missing} (got {list(observation_space.spaces)})"
        )
    seg, depth, target = (observation_space[k] for k in INPUT_KEYS)
    if not isinstance(seg, spaces.Box) or not isinstance(depth, spaces.Box) or seg.shape != depth.shape:
        raise ValueError(f"'segmentation' and 'depth' must be Boxes of the same shape, got {seg} and {depth}")
    if len(seg.shape) not in (2, 3):
        raise ValueError(f"'segmentation' must be (H, W) or stacked (T, H, W), got shape {seg.shape}")
    history = 1 if len(seg.shape) == 2 else int(seg.shape[0])
    if isinstance(target, spaces.Discrete):
        n_labels = int(target.n)
    elif isinstance(target, spaces.MultiDiscrete) and len(set(target.nvec.tolist())) == 1:
        n_labels = int(target.nvec[0])
    else:
        raise ValueError(f"'target' must be Discrete(n_labels) (or its frame stack), got {target}")
    max_depth = float(np.max(depth.high))
    if not np.isfinite(max_depth) or max_depth <= 0:
        max_depth = 10.0
    return n_labels, history, max_depth


def _has_pooled_maps(observation_space: spaces.Dict, history: int, resolution: int, n_labels: int) -> bool:
    """Whether the space has the pooled maps at this history, resolution and label count (else the
    raw maps are pooled)."""
    if not all(k in observation_space.spaces for k in POOLED_MAP_KEYS):
        return False
    cells = resolution * resolution
    lead = () if len(observation_space["segmentation"].shape or ()) == 2 else (history,)  # unstacked or stacked
    return observation_space["pooled_segmentation"].shape == (*lead, cells * n_labels) and observation_space[
        "pooled_depth"
    ].shape == (*lead, cells)


class HIEMTrunkExtractor(BaseFeaturesExtractor):
    """HIEM's high-level trunk on ``ObjectSearch-v0`` observations, for SB3's ``MultiInputPolicy``.

    Use with ``policy_kwargs={"features_extractor_class": HIEMTrunkExtractor, "net_arch": []}``
    on an env wrapped by :func:`wrap_history`. The output is the trunk's fused features
    (``hidden`` units).

    :param observation_space: the ``ObjectSearch-v0`` Dict space (optionally frame-stacked)
    :param hidden: units of every fully connected layer (256 in the paper, as HIEM's ``net_arch``)
    :param resolution: side of the downsampled maps (10, as HIEM)
    """

    def __init__(self, observation_space: spaces.Dict, hidden: int = 256, resolution: int = 10) -> None:
        super().__init__(observation_space, features_dim=hidden)
        self.n_labels, self.history, self.max_depth = _space_info(observation_space)
        self.resolution = resolution
        # the Q and termination heads of HighLevelNetwork are unused here (n_subgoals=1)
        self.trunk = HighLevelNetwork(self.n_labels, 1, resolution, self.history, hidden)
        self.pooled = _has_pooled_maps(observation_space, self.history, resolution, self.n_labels)

    def preprocess(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Raw (SB3-preprocessed) observations -> HIEM's inputs.

        :param observations: ``segmentation`` ``(B, [T,] H, W)`` label ids as floats, ``depth``
            the same shape in metres, ``target`` one-hot ``(B, [T *] n_labels)`` (SB3's preprocessing);
            read instead of the raw maps where the space has them: ``pooled_segmentation``
            ``(B, [T,] r * r * L)`` and ``pooled_depth`` ``(B, [T,] r * r)``, uint8 values as floats
        :return: seg ``(B, T, r, r, L)`` and depth ``(B, T, r, r)`` in [0, 1], target ids ``(B,)``
        """
        batch = observations["target"].shape[0]
        # the target is the same in every stacked frame: take the newest one-hot block
        target = observations["target"].reshape(batch, -1)[:, -self.n_labels :].argmax(dim=1)
        seg, depth = self._pooled_maps(observations) if self.pooled else self._pool(observations)
        return seg, depth, target

    def _pool(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        seg_raw = observations["segmentation"]
        device = seg_raw.device
        height, width = seg_raw.shape[-2:]
        batch = seg_raw.shape[0]
        seg_ids = seg_raw.detach().reshape(-1, height, width).round().to(th.int64).cpu().numpy()
        depth_raw = observations["depth"].detach().reshape(-1, height, width).float().cpu().numpy()
        r, t = self.resolution, self.history
        seg = quantize_shares(downsample_segmentation(seg_ids, self.n_labels, r, channels_last=True))
        depth = quantize_depth(downsample_depth(depth_raw, r), self.max_depth)
        return unit_float(seg, device).view(batch, t, r, r, self.n_labels), unit_float(depth, device).view(
            batch, t, r, r
        )

    def _pooled_maps(self, observations: dict[str, th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
        pooled_seg = observations["pooled_segmentation"]
        batch, r, t = pooled_seg.shape[0], self.resolution, self.history
        # float32 x / 255: unit_float's bits on the uint8 maps the raw path pools
        seg = pooled_seg.detach().to(th.float32).reshape(batch, t, r, r, self.n_labels) / 255.0
        depth = observations["pooled_depth"].detach().to(th.float32).reshape(batch, t, r, r) / 255.0
        return seg, depth

    def forward(self, observations: dict[str, Any]) -> th.Tensor:  # type: ignore[override]
        """:return: the trunk's fused features ``(B, hidden)``

        :param observations: the preprocessed Dict observation batch
        """
        seg, depth, target = self.preprocess(observations)
        return self.trunk.features(seg, depth, target)


__all__ = ["INPUT_KEYS", "POOLED_MAP_KEYS", "HIEMTrunkExtractor", "input_keys", "wrap_history"]
