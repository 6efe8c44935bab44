"""Sub-goal space, visibility, intrinsic reward and input downsampling for HIEM.

Everything here is computed from the ``segmentation`` (and ``depth``) observations of
``ObjectSearch-v0``, never from ``info``.

Sub-goal indices: ``0 .. len(subgoal_label_ids) - 1`` mean "approach the object with label
``subgoal_label_ids[k]``"; the last index ``len(subgoal_label_ids)`` is the backup "random"
sub-goal, which is always valid and acts uniformly at random.

The default sub-goal space (issue 18) is the catalogue's objects plus the door frames, a door
frame counting as reached only in or right at its doorway (:data:`DOOR_FRAME_THRESHOLD`); with
``door_frames=False`` it is the authors' (objects only).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hiem_envs.cache import label_areas
from hiem_envs.envs.object_search import AUTO_THRESHOLD_FRACTION, DEFAULT_SUCCESS_THRESHOLD, auto_thresholds
from hiem_envs.pooling import mean_depth_maps, share_maps
from hiem_envs.pooling import quantize_depth as quantize_depth  # re-exported: HIEM's frame code imports them here
from hiem_envs.pooling import quantize_shares as quantize_shares

#: Number of past frames the policy sees (and over which visibility counts).
HISTORY_LENGTH = 4
#: Structural label ids of the catalogue (nothing, wall, floor, ceiling, door frame).
N_STRUCTURAL_LABELS = 5
#: Label id of the door frames: structural, yet a sub-goal by default (leaving a room is one).
DOOR_FRAME_LABEL_ID = 4
#: Share of the image at which a door frame counts as reached: met only in or right at a doorway
#: (in the doorway a post fills the view), where the env's 0.05 is met a metre in front of it.
DOOR_FRAME_THRESHOLD = 0.25
#: How the "random" option ends by itself: "new_sight" (as soon as a sub-goal comes into view,
#: the default) or "steps" (after ``max_option_steps`` atomic actions only, the authors')
RANDOM_OPTION_ENDS = ("new_sight", "steps")


def default_subgoal_label_ids(n_labels: int, door_frames: bool = True) -> tuple[int, ...]:
    """HIEM's default sub-goal space: the door frames and ``hiem_envs``' catalogue objects.

    :param n_labels: number of labels of the segmentation observation
    :param door_frames: the door frame label comes first (False: the objects only, the authors' space)
    :return: label ids (walls, floors, ceilings and "nothing" excluded)
    """
    try:
        from hiem_envs.scenes.catalogue import N_LABELS, SUBGOAL_LABEL_IDS
    except ImportError:  # pragma: no cover - hiem_envs ships with hiem_sb3
        objects = tuple(range(N_STRUCTURAL_LABELS, n_labels))
    else:
        objects = tuple(SUBGOAL_LABEL_IDS) if N_LABELS == n_labels else tuple(range(N_STRUCTURAL_LABELS, n_labels))
    if door_frames and n_labels > DOOR_FRAME_LABEL_ID:
        return (DOOR_FRAME_LABEL_ID, *(i for i in objects if i != DOOR_FRAME_LABEL_ID))
    return objects


def default_intrinsic_thresholds(
    best_shares: np.ndarray,
    cap: float = DEFAULT_SUCCESS_THRESHOLD,
    fraction: float = AUTO_THRESHOLD_FRACTION,
    door_threshold: float = DOOR_FRAME_THRESHOLD,
) -> np.ndarray:
    """HIEM's default "reached" share per label: the env's rule for objects, ``door_threshold`` for door frames.

    Objects: ``min(cap, fraction x best share)`` (:func:`hiem_envs.envs.object_search.auto_thresholds`).
    Door frames: ``min(door_threshold, fraction x best share)``, so that a door frame is reached in
    or at its doorway and not, as at 0.05, a metre in front of it.

    :param best_shares: the largest image share each label reaches in the scene ``(n_labels,)``
        (the env's ``label_best_shares``)
    :param cap: the largest object threshold
    :param fraction: share of each label's best share
    :param door_threshold: the largest door frame threshold
    :return: float32 ``(n_labels,)``
    """
    best = np.asarray(best_shares, dtype=np.float32)
    if best.ndim != 1 or best.shape[0] <= DOOR_FRAME_LABEL_ID:
        raise ValueError(f"best_shares must be one share per label id, got shape {best.shape}")
    if not 0.0 < door_threshold <= 1.0:
        raise ValueError(f"door_threshold must be a share in (0, 1], got {door_threshold}")
    out = auto_thresholds(best, cap, fraction)
    door = best[DOOR_FRAME_LABEL_ID]
    out[DOOR_FRAME_LABEL_ID] = min(door_threshold, fraction * door) if door > 0 else door_threshold
    return out


def door_frame_subgoals(
    thresholds: np.ndarray,
    subgoal_label_ids: Sequence[int] | None = None,
    door_threshold: float = DOOR_FRAME_THRESHOLD,
) -> tuple[tuple[int, ...], np.ndarray]:
    """A sub-goal space with door frames added to given thresholds: leaving a room becomes a sub-goal (issue 11).

    The default space (:func:`default_subgoal_label_ids`, :func:`default_intrinsic_thresholds`)
    has the door frames since issue 18; this adds them to any thresholds and object set. Use it as
    ``HIEM(..., policy_kwargs={"subgoal_label_ids": ids}, intrinsic_threshold=thresholds)``.

    :param thresholds: per-label intrinsic thresholds ``(n_labels,)``, e.g. the env's
        ``label_thresholds`` or ``hiem_envs.envs.object_search.auto_thresholds(env.label_best_shares)``
    :param subgoal_label_ids: the object sub-goals (default: the catalogue's)
    :param door_threshold: share of the image at which a door frame counts as reached
    :return: the sub-goal label ids (door frames first) and the thresholds with the door frames'
    """
    per_label = np.asarray(thresholds, dtype=np.float32)
    if per_label.ndim != 1 or per_label.shape[0] <= DOOR_FRAME_LABEL_ID:
        raise ValueError(f"thresholds must be one share per label id, got shape {per_label.shape}")
    if not 0.0 < door_threshold <= 1.0:
        raise ValueError(f"door_threshold must be a share in (0, 1], got {door_threshold}")
    ids = tuple(
        default_subgoal_label_ids(per_label.shape[0], door_frames=False)
        if subgoal_label_ids is None
        else subgoal_label_ids
    )
    out = per_label.copy()
    out[DOOR_FRAME_LABEL_ID] = door_threshold
    return (DOOR_FRAME_LABEL_ID, *(int(i) for i in ids if i != DOOR_FRAME_LABEL_ID)), out


def subgoal_lookup(subgoal_label_ids: Sequence[int], n_labels: int) -> np.ndarray:
    """Map label id -> sub-goal index (``-1`` for labels that are not sub-goals).

    :param subgoal_label_ids: label id of each object sub-goal
    :param n_labels: number of labels
    :return: int64 array of shape ``(n_labels,)``
    """
    lookup = np.full(n_labels, -1, dtype=np.int64)
    lookup[np.asarray(subgoal_label_ids, dtype=np.int64)] = np.arange(len(subgoal_label_ids))
    return lookup


def label_shares(segmentation: np.ndarray, n_labels: int) -> np.ndarray:
    """Share of the image covered by each label.

    :param segmentation: label ids, shape ``(B, H, W)`` (or ``(H, W)``)
    :param n_labels: number of labels
    :return: float32 array ``(B, n_labels)`` summing to 1 per image
    """
    return label_areas(segmentation, n_labels)


def downsample_segmentation(
    segmentation: np.ndarray, n_labels: int, resolution: int = 10, channels_last: bool = False
) -> np.ndarray:
    """Per-label area pooling of the one-hot segmentation maps (:func:`hiem_envs.pooling.share_maps`).

    Cell ``(l, i, j)`` of the result is the share of output cell ``(i, j)`` covered by label ``l``
    (so a label is visible in the image iff some of its cells are non-zero).

    :param segmentation: label ids, shape ``(B, H, W)``
    :param n_labels: number of labels
    :param resolution: side of the square output
    :param channels_last: return ``(B, r, r, n_labels)`` (the layout HIEM stores and feeds)
    :return: float32 array ``(B, n_labels, resolution, resolution)``
    """
    seg = np.asarray(segmentation)
    if seg.ndim == 2:
        seg = seg[None]
    height, width = seg.shape[1:]
    if height < resolution or width < resolution:
        raise ValueError(f"segmentation {height}x{width} is smaller than the policy resolution {resolution}")
    maps = share_maps(seg, n_labels, resolution)
    return maps if channels_last else np.ascontiguousarray(maps.transpose(0, 3, 1, 2))


def downsample_depth(depth: np.ndarray, resolution: int = 10) -> np.ndarray:
    """Area-mean of a depth map (:func:`hiem_envs.pooling.mean_depth_maps`).

    :param depth: shape ``(B, H, W)``
    :param resolution: side of the square output
    :return: float32 array ``(B, resolution, resolution)``
    """
    dep = np.asarray(depth, dtype=np.float32)
    return mean_depth_maps(dep[None] if dep.ndim == 2 else dep, resolution)


def valid_subgoal_mask(visible_history: np.ndarray, subgoal_label_ids: Sequence[int]) -> np.ndarray:
    """Valid sub-goals: labels visible in any frame of the history, plus "random" (always).

    :param visible_history: bool ``(B, T, n_labels)`` (or ``(B, n_labels)`` for one frame)
    :param subgoal_label_ids: label id of each object sub-goal
    :return: bool ``(B, len(subgoal_label_ids) + 1)``
    """
    vis = np.asarray(visible_history, dtype=bool)
    if vis.ndim == 3:
        vis = np.asarray(vis.any(axis=1))
    mask = np.ones((vis.shape[0], len(subgoal_label_ids) + 1), dtype=bool)
    mask[:, :-1] = vis[:, np.asarray(subgoal_label_ids, dtype=np.int64)]
    return mask


def appeared_subgoals(visible_history: np.ndarray, subgoal_label_ids: Sequence[int]) -> np.ndarray:
    """Whether some sub-goal label is in the last frame of the history and in none of the earlier ones.

    Ends the "random" option under ``random_option_end="new_sight"``: something new to approach
    has come into view. An episode's first frame fills the history, so nothing "appears" there.

    :param visible_history: bool ``(B, T, n_labels)``, the last frame last
    :param subgoal_label_ids: label id of each object sub-goal
    :return: bool ``(B,)``
    """
    vis = np.asarray(visible_history, dtype=bool)[:, :, np.asarray(subgoal_label_ids, dtype=np.int64)]
    return np.asarray((vis[:, -1] & ~vis[:, :-1].any(axis=1)).any(axis=1))


def subgoal_shares(shares: np.ndarray, subgoals: np.ndarray, subgoal_label_ids: Sequence[int]) -> np.ndarray:
    """Image share of each env's sub-goal object (0 for the "random" sub-goal).

    :param shares: ``(B, n_labels)`` from :func:`label_shares`
    :param subgoals: sub-goal index per env, ``(B,)``
    :param subgoal_label_ids: label id of each object sub-goal
    :return: float32 ``(B,)``
    """
    ids = np.asarray(subgoal_label_ids, dtype=np.int64)
    subgoals = np.asarray(subgoals, dtype=np.int64)
    is_object = (subgoals >= 0) & (subgoals < len(ids))
    labels = ids[np.where(is_object, subgoals, 0)]
    return np.where(is_object, shares[np.arange(len(subgoals)), labels], 0.0).astype(np.float32)


def intrinsic_reward(
    shares: np.ndarray,
    subgoals: np.ndarray,
    subgoal_label_ids: Sequence[int],
    threshold: float | np.ndarray,
) -> np.ndarray:
    """Binary intrinsic reward: 1 where the sub-goal object's share of the image >= threshold.

    The "random" sub-goal never gets intrinsic reward.

    :param shares: ``(B, n_labels)`` from :func:`label_shares`
    :param subgoals: sub-goal index per env, ``(B,)``
    :param subgoal_label_ids: label id of each object sub-goal
    :param threshold: share of the image, one for all labels or one per label id ``(n_labels,)``
    :return: float32 ``(B,)`` of 0/1
    """
    share = subgoal_shares(shares, subgoals, subgoal_label_ids)
    is_object = np.asarray(subgoals) < len(subgoal_label_ids)
    return ((share >= subgoal_thresholds(threshold, subgoals, subgoal_label_ids)) & is_object).astype(np.float32)


def subgoal_thresholds(
    threshold: float | np.ndarray, subgoals: np.ndarray, subgoal_label_ids: Sequence[int]
) -> np.ndarray:
    """The intrinsic threshold of each env's sub-goal (inf for "random" and no sub-goal).

    :param threshold: one share for all labels or one per label id ``(n_labels,)``
    :param subgoals: sub-goal index per env, ``(B,)``
    :param subgoal_label_ids: label id of each object sub-goal
    :return: float32 ``(B,)``
    """
    subgoals = np.asarray(subgoals, dtype=np.int64)
    ids = np.asarray(subgoal_label_ids, dtype=np.int64)
    is_object = (subgoals >= 0) & (subgoals < len(ids))
    per_label = np.asarray(threshold, dtype=np.float32)
    if per_label.ndim == 0:
        per_label = np.full(int(ids.max()) + 1, per_label, dtype=np.float32)
    return np.where(is_object, per_label[ids[np.where(is_object, subgoals, 0)]], np.inf).astype(np.float32)
