"""Per-pose pooled features: what HIEM-style agents compute from every frame, computed once per pose.

HIEM (and the baselines' trunk) turn each observation into per-label area shares of the
segmentation and the mean depth, both pooled to ``r x r`` cells and quantised to uint8, plus
each label's share of the whole image. These are functions of the ``segmentation`` and
``depth`` images alone, and the image of a pose never changes, so the env can pool every pose
of its observation table once and hand the results out as extra observation keys
(``ObjectSearchVectorEnv(pooled_resolution=r)``). Nothing here reads a pose, a cell or a
distance: the keys carry no privileged quantity.

:mod:`hiem_sb3.common.subgoals` pools every frame with these same functions, so the keys equal
what the agent would compute itself, bit for bit (a test pins it). :class:`PooledObservation` adds
the same keys to a single env, pooling each frame as it comes.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from hiem_envs.cache import label_areas
from hiem_envs.scenes import N_LABELS

#: extra observation keys: flat so that SB3 does not take them for images
POOLED_KEYS = ("pooled_segmentation", "pooled_depth", "label_shares")
_CHUNK = 256  # poses pooled at a time (bounds the bincount arrays)


def _bins(size: int, out: int) -> np.ndarray:
    return (np.arange(size, dtype=np.int64) * out) // size


def share_maps(segmentation: np.ndarray, n_labels: int, resolution: int) -> np.ndarray:
    """Per-label area share of each of ``resolution x resolution`` cells (area pooling of the one-hot maps).

    :param segmentation: ``(B, H, W)`` label ids
    :param n_labels: number of labels
    :param resolution: cells per side
    :return: float32 ``(B, resolution, resolution, n_labels)`` (channels last)
    """
    seg = np.asarray(segmentation)
    batch, height, width = seg.shape
    rows, cols = _bins(height, resolution), _bins(width, resolution)
    cell = (rows[:, None] * resolution + cols[None, :])[None]
    n_cells = resolution * resolution
    flat = (np.arange(batch, dtype=np.int64)[:, None, None] * n_cells + cell) * n_labels + seg.astype(np.int64)
    counts = np.bincount(flat.ravel(), minlength=batch * n_cells * n_labels).astype(np.float32)
    area = np.bincount(cell.ravel(), minlength=n_cells).astype(np.float32)
    return (counts.reshape(batch, n_cells, n_labels) / area[:, None]).reshape(batch, resolution, resolution, n_labels)


def mean_depth_maps(depth: np.ndarray, resolution: int) -> np.ndarray:
    """Mean depth of each of ``resolution x resolution`` cells (area pooling).

    :param depth: ``(B, H, W)`` metres
    :param resolution: cells per side
    :return: float32 ``(B, resolution, resolution)``
    """
    dep = np.asarray(depth, dtype=np.float32)
    batch, height, width = dep.shape
    rows, cols = _bins(height, resolution), _bins(width, resolution)
    n_cells = resolution * resolution
    cell = (rows[:, None] * resolution + cols[None, :]).ravel()
    flat = (np.arange(batch, dtype=np.int64)[:, None] * n_cells + cell[None]).ravel()
    sums = np.bincount(flat, weights=dep.reshape(batch, -1).ravel(), minlength=batch * n_cells)
    area = np.bincount(cell, minlength=n_cells)
    return (sums.reshape(batch, n_cells) / area).astype(np.float32).reshape(batch, resolution, resolution)


def quantize_shares(shares: np.ndarray) -> np.ndarray:
    """Shares in [0, 1] -> uint8, rounding up so that a visible label never becomes 0.

    :param shares: shares in [0, 1]
    """
    return np.ceil(np.clip(shares, 0.0, 1.0) * 255.0 - 1e-4).astype(np.uint8)


def quantize_depth(depth: np.ndarray, max_depth: float) -> np.ndarray:
    """Depth in metres -> uint8 share of ``max_depth`` (rounded).

    :param depth: metres
    :param max_depth: depth that maps to 255
    """
    return np.round(np.clip(depth / max_depth, 0.0, 1.0) * 255.0).astype(np.uint8)


def pool_segmentation(segmentation: np.ndarray, n_labels: int, resolution: int) -> np.ndarray:
    """:func:`share_maps`, quantised (rounded up) to uint8.

    :param segmentation: ``(B, H, W)`` label ids
    :param n_labels: number of labels
    :param resolution: cells per side
    :return: uint8 ``(B, resolution, resolution, n_labels)`` (channels last)
    """
    return quantize_shares(share_maps(segmentation, n_labels, resolution))


def pool_depth(depth: np.ndarray, resolution: int, max_depth: float) -> np.ndarray:
    """:func:`mean_depth_maps` as a share of ``max_depth``, quantised (rounded) to uint8.

    :param depth: ``(B, H, W)`` metres
    :param resolution: cells per side
    :param max_depth: depth that maps to 255
    :return: uint8 ``(B, resolution, resolution)``
    """
    return quantize_depth(mean_depth_maps(depth, resolution), max_depth)


def pooled_table(
    segmentation: np.ndarray,
    depth: np.ndarray,
    n_labels: int,
    resolution: int,
    max_depth: float,
    areas: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The :data:`POOLED_KEYS` of every pose of an observation table.

    :param segmentation: ``(n_poses, H, W)`` label ids
    :param depth: ``(n_poses, H, W)`` metres
    :param n_labels: number of labels
    :param resolution: cells per side
    :param max_depth: depth that maps to 255
    :param areas: the table's label shares (``ObservationTable.areas``), if already computed
    :return: ``pooled_segmentation`` uint8 ``(n_poses, r * r * n_labels)``, ``pooled_depth`` uint8
        ``(n_poses, r * r)``, ``label_shares`` float32 ``(n_poses, n_labels)``
    """
    n = segmentation.shape[0]
    seg = np.empty((n, resolution * resolution * n_labels), dtype=np.uint8)
    dep = np.empty((n, resolution * resolution), dtype=np.uint8)
    for start in range(0, n, _CHUNK):
        stop = min(start + _CHUNK, n)
        seg[start:stop] = pool_segmentation(segmentation[start:stop], n_labels, resolution).reshape(stop - start, -1)
        dep[start:stop] = pool_depth(depth[start:stop], resolution, max_depth).reshape(stop - start, -1)
    return {
        "pooled_segmentation": seg,
        "pooled_depth": dep,
        "label_shares": label_areas(segmentation, n_labels) if areas is None else areas,
    }


def pooled_spaces(n_labels: int, resolution: int) -> dict[str, spaces.Box]:
    """Observation spaces of the :data:`POOLED_KEYS`.

    :param n_labels: number of labels
    :param resolution: cells per side
    """
    cells = resolution * resolution
    return {
        "pooled_segmentation": spaces.Box(0, 255, (cells * n_labels,), np.uint8),
        "pooled_depth": spaces.Box(0, 255, (cells,), np.uint8),
        "label_shares": spaces.Box(0.0, 1.0, (n_labels,), np.float32),
    }


def pooled_bytes(n_labels: int, resolution: int) -> int:
    """Bytes of the :data:`POOLED_KEYS` of one observation.

    :param n_labels: number of labels
    :param resolution: cells per side
    """
    return resolution * resolution * (n_labels + 1) + 4 * n_labels


class PooledObservation(gym.ObservationWrapper):
    """The vector env's per-pose pooled keys (:data:`POOLED_KEYS`) on one ``ObjectSearch-v0`` env,
    pooled from each observation's ``segmentation`` and ``depth`` (the same functions, so the same
    bits as ``ObjectSearchVectorEnv(pooled_resolution=resolution)``).

    A model trained on the vector env's pooled keys through SB3's own policies (which need every key
    of their observation space) then acts on a single env too.

    :param env: an ``ObjectSearch-v0`` env (wrapped or not), whose observation has ``segmentation`` and ``depth``
    :param resolution: cells per side (10, as HIEM)
    """

    def __init__(self, env: gym.Env, resolution: int = 10) -> None:
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or not all(k in space.spaces for k in ("segmentation", "depth")):
            raise ValueError(f"PooledObservation needs a Dict observation with 'segmentation' and 'depth', got {space}")
        height, width = space["segmentation"].shape or (0, 0)
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer) or resolution < 1:
            raise ValueError(f"resolution must be an int >= 1, got {resolution!r}")
        if resolution > min(height, width):
            raise ValueError(f"resolution {resolution} is larger than the image ({height} x {width})")
        super().__init__(env)
        self.resolution = int(resolution)
        target = space.spaces.get("target")
        self.n_labels = int(target.n) if isinstance(target, spaces.Discrete) else N_LABELS
        depth = space["depth"]
        assert isinstance(depth, spaces.Box)
        self.max_depth = float(np.max(depth.high))  # the env's camera.max_depth, as the vector env pools with
        self.observation_space = spaces.Dict({**space.spaces, **pooled_spaces(self.n_labels, self.resolution)})

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        """``observation`` with the pooled keys added.

        :param observation: the wrapped env's observation
        """
        seg = np.asarray(observation["segmentation"])[None]
        depth = np.asarray(observation["depth"])[None]
        pooled = pooled_table(seg, depth, self.n_labels, self.resolution, self.max_depth)  # a table of one pose
        return {**observation, **{k: v[0] for k, v in pooled.items()}}


__all__ = [
    "POOLED_KEYS",
    "PooledObservation",
    "pool_depth",
    "pool_segmentation",
    "pooled_bytes",
    "pooled_spaces",
    "pooled_table",
]
