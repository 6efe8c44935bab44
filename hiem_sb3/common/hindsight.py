"""Hindsight pieces shared by HindsightDQN and HIEM: hit masks, steps to a target, relabelling, n-step windows.

A step "hits" a target when its next frame shows the target at its success threshold (the env's
success rule, computed from the segmentation the agent sees). Stored as one bit per scene target,
hits let a replay buffer serve a step for any target of the scene: the reward it would have had,
whether it ended that target's episode, and the discounted return observed for it afterwards.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: ``steps_to_first_hit`` where the target was not reached in the rest of the stored episode
NOT_REACHED = np.iinfo(np.uint16).max
#: scene targets that fit one int64 hit mask
MAX_TARGETS = 63


def steps_to_first_hit(hits: np.ndarray, n_targets: int) -> np.ndarray:
    """Per step of one episode and per target, the steps until the target is first reached.

    :param hits: ``(L,)`` int64 bit masks, bit ``k`` set where step ``t`` reached target ``k``
        (its next frame met the success rule)
    :param n_targets: number of targets (bits)
    :return: ``(L, n_targets)`` uint16: 0 where step ``t`` itself reached it, ``j`` where step
        ``t + j`` did first, :data:`NOT_REACHED` where no later step of the episode did
    """
    hits = np.asarray(hits, dtype=np.int64)
    bits = ((hits[:, None] >> np.arange(n_targets, dtype=np.int64)[None]) & 1).astype(bool)
    out = np.full((hits.shape[0], n_targets), NOT_REACHED, dtype=np.int64)
    nxt = np.full(n_targets, NOT_REACHED, dtype=np.int64)
    for t in range(hits.shape[0] - 1, -1, -1):
        nxt = np.where(bits[t], 0, np.where(nxt < NOT_REACHED, np.minimum(nxt + 1, NOT_REACHED - 1), nxt))
        out[t] = nxt
    return out.astype(np.uint16)


def nstep_window(
    hit: np.ndarray, ended: np.ndarray, available: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n-step target pieces from windows of stored steps: ``y = returns + boot_discount * V(s_boot)``.

    Row ``j`` of a window is step ``t + j`` of the trajectory. The window stops at the first
    step that reaches the target (a terminal success: reward 1, no bootstrap), at the first
    step that ended the episode otherwise (bootstrapped from its terminal frame) or after its
    last available step.

    :param hit: ``(B, n)`` bool, step ``t + j`` reached the target
    :param ended: ``(B, n)`` bool, the episode ended after step ``t + j``
    :param available: ``(B, n)`` bool, step ``t + j`` is stored with its next frame (column 0
        must be True; a False column ends the window before it)
    :param gamma: discount
    :return: ``returns`` ``(B,)``, ``boot_discount`` ``(B,)`` and ``last`` ``(B,)``, the offset
        ``j`` of the step whose next frame is the bootstrap state
    """
    hit, ended, available = (np.asarray(a, dtype=bool) for a in (hit, ended, available))
    batch, n = hit.shape
    if not available[:, 0].all():
        raise ValueError("nstep_window: the first step of every window must be available")
    # a step is used if it is available and no earlier step stopped the window
    stop = hit | ended
    earlier_stop = np.concatenate([np.zeros((batch, 1), bool), np.cumsum(stop, axis=1)[:, :-1] > 0], axis=1)
    usable = np.cumprod(available, axis=1).astype(bool) & ~earlier_stop
    last = usable.sum(axis=1) - 1
    rows = np.arange(batch)
    reached = hit[rows, last] & usable[rows, last]
    powers = gamma ** np.arange(n + 1, dtype=np.float64)
    returns = np.where(reached, powers[last], 0.0)
    boot_discount = np.where(reached, 0.0, powers[last + 1])
    return returns, boot_discount, last


def relabel_targets(
    targets: np.ndarray,
    reached_later: np.ndarray,
    fraction: float,
    future_fraction: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Hindsight relabelling: replace a share of the rows' targets by other targets of the scene.

    A relabelled row takes, with probability ``future_fraction``, a target that the rest of its
    episode reached (HER's "future" strategy) where there is one, and otherwise any target of
    the scene, uniformly.

    :param targets: ``(B,)`` target slots (indices into the scene's targets)
    :param reached_later: ``(B, K)`` bool, target ``k`` was reached later in the row's episode
    :param fraction: share of rows relabelled
    :param future_fraction: share of the relabelled rows that take a reached target when possible
    :param rng: random generator
    :return: ``(B,)`` the new target slots
    """
    out = np.array(targets, dtype=np.int64, copy=True)
    batch, n_targets = reached_later.shape
    chosen = np.flatnonzero(rng.random(batch) < fraction)
    if chosen.size == 0:
        return out
    uniform = rng.integers(0, n_targets, size=chosen.size)
    # a uniform draw among each row's reached targets: the first k with cumsum > u * count
    reached = reached_later[chosen]
    counts = reached.sum(axis=1)
    pick = np.floor(rng.random(chosen.size) * np.maximum(counts, 1)).astype(np.int64)
    future = (np.cumsum(reached, axis=1) > pick[:, None]).argmax(axis=1)
    use_future = (counts > 0) & (rng.random(chosen.size) < future_fraction)
    out[chosen] = np.where(use_future, future, uniform)
    return out


def hit_masks(shares: np.ndarray, target_ids: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Bit masks of the targets each frame shows at their success threshold (the env's success rule).

    :param shares: ``(n, L)`` share of the image of every label
    :param target_ids: ``(K,)`` the scene's target label ids (bit ``k`` is ``target_ids[k]``)
    :param thresholds: ``(K,)`` their success thresholds
    :return: ``(n,)`` int64
    """
    reached = np.asarray(shares)[:, target_ids] >= np.asarray(thresholds)[None]
    return (reached.astype(np.int64) << np.arange(len(target_ids), dtype=np.int64)[None]).sum(axis=1)


def scene_task(env: Any, owner: str) -> tuple[np.ndarray, np.ndarray]:
    """The scene's target label ids and their success thresholds, read from an (SB3 Vec) env.

    They define the task (which labels are searched for, and when one counts as found), as the
    success rule itself does; they are not privileged state.

    :param env: an SB3 VecEnv over ``ObjectSearch-v0`` (``targets`` and ``label_thresholds``)
    :param owner: the algorithm asking, for the error message
    :return: ``(K,)`` int64 label ids and ``(K,)`` float32 thresholds
    """
    try:
        targets = np.asarray(env.get_attr("targets")[0], dtype=np.int64)
        thresholds = np.asarray(env.get_attr("label_thresholds")[0], dtype=np.float32)
    except AttributeError:
        targets, thresholds = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32)
    if env is None or targets.size == 0 or thresholds.ndim != 1:
        raise ValueError(
            f"{owner}: hindsight relabelling needs an env with target labels and success thresholds "
            "(ObjectSearch-v0's `targets` and `label_thresholds`) to compute the rewards of relabelled targets"
        )
    if targets.size > MAX_TARGETS:
        raise ValueError(f"{owner}: at most {MAX_TARGETS} targets fit the hit masks, got {targets.size}")
    return targets, thresholds[targets]


__all__ = [
    "MAX_TARGETS",
    "NOT_REACHED",
    "hit_masks",
    "nstep_window",
    "relabel_targets",
    "scene_task",
    "steps_to_first_hit",
]
