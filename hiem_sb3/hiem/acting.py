"""HIEM's acting hierarchy: the option state machine shared by rollouts and ``predict``.

At each step and in each env the running option may end on its own (sub-goal reached or lost,
too long, a "random" option seeing a sub-goal appear: :meth:`OptionHierarchy.forced_end`) or by
the termination head; where none runs, the high level picks a valid sub-goal
(:meth:`OptionHierarchy.valid_mask`) epsilon-greedily; the low level then acts with the proxy
Q_l^i (probability alpha) or the extrinsic Q_l^e, and uniformly at random for the "random"
sub-goal (:meth:`OptionHierarchy.low_level_actions`). :class:`OptionCounts` counts the options that
end, by how they ended, which low level drove them and their length; :func:`option_summary` sums
them up.
"""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch as th

from hiem_sb3.common.buffers import HIEMFrame, unit_float
from hiem_sb3.common.frames import empty_history, push_frame
from hiem_sb3.common.subgoals import appeared_subgoals, subgoal_shares, subgoal_thresholds, valid_subgoal_mask
from hiem_sb3.hiem import fused
from hiem_sb3.hiem.policies import HIEMPolicy, masked_argmax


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


class OptionRecord(NamedTuple):
    """Where a training step records the options that end and the sub-goals chosen (for the logs)."""

    option_lengths: deque[int]  # atomic actions of each option that ended
    option_successes: deque[bool]  # whether it reached its sub-goal
    subgoal_counts: np.ndarray  # (G,) int64, incremented per sub-goal chosen


#: how an option ended (the first axis of :attr:`OptionCounts.ends`): its sub-goal reached; lost
#: (``option_end``); the termination head; ``max_option_steps``; a "random" option seeing a sub-goal
#: appear (``random_option_end="new_sight"``); the episode's end (success or time limit) while it ran
END_REASONS = ("reached", "lost", "head", "cap", "new_sight", "episode")
#: which low level acted in an option (the second axis): an object option whose every step was
#: Q_l^e's, one whose every step was the proxy's, one with steps of both (alpha draws per step), the
#: "random" sub-goal's
OPTION_KINDS = ("extrinsic", "proxy", "mixed", "random")
#: option lengths counted one by one (the third axis); longer options share the last count
MAX_COUNTED_LENGTH = 64
_REACHED, _LOST, _HEAD, _CAP, _NEW_SIGHT, _EPISODE = range(len(END_REASONS))
#: the first axis's last row, past END_REASONS: options the head ended after which the high level
#: chose the same sub-goal again (a "head" end in every summary, and its ``head_same_share``)
_HEAD_SAME = len(END_REASONS)
_EXTRINSIC, _PROXY, _MIXED, _RANDOM = range(len(OPTION_KINDS))


class OptionCounts:
    """Counts of the options that ended, by end reason, low level and length, kept as numpy arrays.

    :meth:`OptionHierarchy.step` adds to it (a few vector operations per step); the difference of
    two copies of :attr:`ends` counts the options between them (:func:`option_summary`).

    :param n_envs: envs of the running options (refitted, and their Q_l^e step counts cleared,
        when a step has another number)
    """

    def __init__(self, n_envs: int = 0) -> None:
        #: (reasons + 1, kinds, MAX_COUNTED_LENGTH + 1) int64: options that ended, by
        #: :data:`END_REASONS` and, last, the head's ends that chose the same sub-goal again
        self.ends = np.zeros((len(END_REASONS) + 1, len(OPTION_KINDS), MAX_COUNTED_LENGTH + 1), dtype=np.int64)
        #: (n,) int64: steps of each env's running option taken by Q_l^e
        self.extrinsic = np.zeros(n_envs, dtype=np.int64)
        #: (n,) bool or None: envs whose options are counted (None: all), e.g. an evaluation's
        #: envs still playing the episodes it keeps
        self.active: np.ndarray | None = None
        #: (2, 2) float64: the states where the termination head decided whether a running option
        #: ends, and the sum of its beta there; row 0 where the running sub-goal's Q_h is within the
        #: termination margin of the best valid one's ("keep" states), row 1 where it is not
        self.head = np.zeros((2, 2), dtype=np.float64)

    def fit(self, n_envs: int) -> None:
        """Make room for ``n_envs`` running options (the counts of the running ones start afresh).

        :param n_envs: envs of the step
        """
        if self.extrinsic.shape[0] != n_envs:
            self.extrinsic = np.zeros(n_envs, dtype=np.int64)
            self.active = None

    def add(
        self, rows: np.ndarray, subgoal: np.ndarray, steps: np.ndarray, reason: int | np.ndarray, random_subgoal: int
    ) -> None:
        """Count the options of ``rows`` (env indices) as ended.

        :param rows: envs whose option ended
        :param subgoal: running sub-goal per env
        :param steps: atomic actions of each env's running option
        :param reason: index in :data:`END_REASONS` (or the head's same-sub-goal row past them), one or per row
        :param random_subgoal: index of the "random" sub-goal
        """
        reasons = np.asarray(reason, dtype=np.int64)
        counted = self._counted(rows)
        if counted is not None:
            rows = rows[counted]
            reasons = reasons if reasons.ndim == 0 else reasons[counted]
        if not rows.size:
            return
        length, extrinsic = steps[rows], self.extrinsic[rows]
        # an option has taken one step at least: "all of them Q_l^e's" and "none" exclude each other
        kind = _MIXED - (_MIXED - _EXTRINSIC) * (extrinsic >= length) - (_MIXED - _PROXY) * (extrinsic == 0)
        kind[subgoal[rows] == random_subgoal] = _RANDOM
        np.add.at(self.ends, (reasons, kind, np.minimum(length, MAX_COUNTED_LENGTH)), 1)

    def _counted(self, rows: np.ndarray) -> np.ndarray | None:
        """Which of ``rows`` (env indices) are counted under :attr:`active` (None: all of them)."""
        active = self.active
        return active[rows] if active is not None and active.shape[0] == self.extrinsic.shape[0] else None

    def add_head(self, rows: np.ndarray, keep: np.ndarray, beta: np.ndarray) -> None:
        """Count the termination head's decisions at ``rows`` (env indices).

        :param rows: envs where the head decided whether the running option ends
        :param keep: per row, whether the running sub-goal was within the margin of the best valid one
        :param beta: per row, the head's termination probability for the running sub-goal
        """
        counted = self._counted(rows)
        if counted is not None:
            keep, beta = keep[counted], beta[counted]
        # row 0 the keep states, row 1 the others; columns: one state, its beta
        np.add.at(self.head, (~keep).astype(np.int64), np.column_stack([np.ones(len(keep)), beta]))

    def end_episodes(self, state: HIEMState, rows: np.ndarray, random_subgoal: int) -> None:
        """Count the options running in ``state`` at ``rows`` as ended with their episode (for the
        last episodes of an evaluation: no later step sees them end).

        :param state: the hierarchy after the episodes' last step
        :param rows: bool ``(n,)``, envs whose episode ended
        :param random_subgoal: index of the "random" sub-goal
        """
        if self.extrinsic.shape[0] != len(state.subgoal):
            return
        cut = np.flatnonzero(np.asarray(rows, dtype=bool) & (state.subgoal >= 0))
        self.add(cut, state.subgoal, state.option_steps, _EPISODE, random_subgoal)
        self.extrinsic[cut] = 0

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the counts and the running options' Q_l^e steps (for a checkpoint)."""
        return {"ends": self.ends.copy(), "extrinsic": self.extrinsic.copy(), "head": self.head.copy()}

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of :attr:`ends` and :attr:`head`, for :meth:`summary` of what follows them."""
        return self.ends.copy(), self.head.copy()

    def summary(self, since: tuple[np.ndarray, np.ndarray] | None = None) -> dict[str, Any]:
        """:func:`option_summary` of the options counted since a :meth:`snapshot` (None: all), with the
        head's decisions.

        :param since: an earlier :meth:`snapshot` of these counts, or None
        """
        if since is None:
            return option_summary(self.ends, self.head)
        return option_summary(self.ends - since[0], self.head - since[1])

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Restore :meth:`state`.

        :param state: from :meth:`state`
        """
        self.ends = upgrade_ends(state["ends"])
        self.extrinsic = np.array(state["extrinsic"], dtype=np.int64)
        # a checkpoint from before the head's counts has none
        self.head = np.array(state.get("head", np.zeros((2, 2))), dtype=np.float64)
        self.active = None


def _share(part: int | np.integer, whole: int | np.integer) -> float | None:
    return float(part) / float(whole) if whole else None


def _median(by_length: np.ndarray) -> float:
    """Median of the lengths counted per length (``by_length[k]`` options of length ``k``), as np.median's."""
    n = int(by_length.sum())
    cumulative = np.cumsum(by_length)
    low, high = (np.searchsorted(cumulative, k) for k in ((n + 1) // 2, n // 2 + 1))
    return (float(low) + float(high)) / 2


def option_summary(ends: np.ndarray, head: np.ndarray | None = None) -> dict[str, Any]:
    """The options of a window (:attr:`OptionCounts.ends`, or the difference of two copies) summed up.

    Keys: ``n_options``; ``length_mean``, ``length_median`` (atomic actions), ``length1_share``
    (options of one step); ``ends`` and ``kinds``: the share of each end reason
    (:data:`END_REASONS`) and of each low level (:data:`OPTION_KINDS`); ``head_length1_share``:
    options the termination head ended after one step; ``head_same_share``: of the options the
    head ended, those after which the high level chose the same sub-goal again (an end that
    changed nothing but the option's step count); ``success_rate``: options ending with
    their sub-goal reached, of all ("random" ones, never reached, included); ``object_success_rate``:
    of the object options; ``extrinsic_success_rate``, ``proxy_success_rate``: of the object
    options driven by Q_l^e (every step), by the proxy (every step); ``extrinsic_ends``: how
    Q_l^e's object options ended (None without any). An option the episode cut counts as not
    reached, as in the imitation ceilings' "object options reached". Shares of nothing are None.
    With ``head``, ``head_decisions`` sums up the termination head's decisions: ``states`` where it
    decided, ``keep_share`` of them where the running sub-goal was within the margin of the best
    valid one, and the mean beta there (``beta_keep``) and elsewhere (``beta_switch``): a head that
    tells the two apart has the first low and the second high.

    :param ends: ``(reasons, kinds, lengths)`` counts
    :param head: :attr:`OptionCounts.head` over the same window (None: no ``head_decisions``)
    """
    ends = np.asarray(ends, dtype=np.int64)
    n = int(ends.sum())
    decisions = {} if head is None else {"head_decisions": head_summary(head)}
    if not n:
        return {"n_options": 0, **decisions}
    ends = upgrade_ends(ends)
    same = ends[_HEAD_SAME].sum()
    ends = _head_ends_merged(ends)
    by_length = ends.sum(axis=(0, 1))
    lengths = np.arange(len(by_length))
    objects = ends[:, [_EXTRINSIC, _PROXY, _MIXED]]
    extrinsic, proxy = ends[:, _EXTRINSIC], ends[:, _PROXY]
    n_extrinsic = int(extrinsic.sum())
    return {
        "n_options": n,
        "length_mean": float((by_length * lengths).sum()) / n,
        "length_median": _median(by_length),
        "length1_share": _share(by_length[1], n),
        "head_length1_share": _share(ends[_HEAD, :, 1].sum(), n),
        "head_same_share": _share(same, ends[_HEAD].sum()),
        "ends": {name: _share(ends[i].sum(), n) for i, name in enumerate(END_REASONS)},
        "kinds": {name: _share(ends[:, k].sum(), n) for k, name in enumerate(OPTION_KINDS)},
        "success_rate": _share(ends[_REACHED].sum(), n),
        "object_success_rate": _share(objects[_REACHED].sum(), objects.sum()),
        "extrinsic_success_rate": _share(extrinsic[_REACHED].sum(), n_extrinsic),
        "proxy_success_rate": _share(proxy[_REACHED].sum(), proxy.sum()),
        "extrinsic_ends": (
            {name: _share(extrinsic[i].sum(), n_extrinsic) for i, name in enumerate(END_REASONS)}
            if n_extrinsic
            else None
        ),
        **decisions,
    }


def head_summary(head: np.ndarray) -> dict[str, float | None]:
    """:func:`option_summary`'s ``head_decisions`` of :attr:`OptionCounts.head` counts.

    :param head: ``(2, 2)``: states and beta sums, where the running option was best (row 0) and not
    """
    head = np.asarray(head, dtype=np.float64)
    states = float(head[:, 0].sum())
    return {
        "states": states,
        "keep_share": head[0, 0] / states if states else None,
        "beta_keep": head[0, 1] / head[0, 0] if head[0, 0] else None,
        "beta_switch": head[1, 1] / head[1, 0] if head[1, 0] else None,
    }


def upgrade_ends(ends: np.ndarray) -> np.ndarray:
    """Counts of :attr:`OptionCounts.ends` in today's layout: a checkpoint's from before the head's
    same-sub-goal row (one row per :data:`END_REASONS`) gets that row, empty.

    :param ends: ``(reasons [+ 1], kinds, lengths)`` counts
    """
    ends = np.array(ends, dtype=np.int64)
    if ends.shape[0] == len(END_REASONS):
        ends = np.concatenate([ends, np.zeros_like(ends[:1])])
    return ends


def _head_ends_merged(ends: np.ndarray) -> np.ndarray:
    """``ends`` (today's layout) with :data:`END_REASONS`'s rows only, the head's same-sub-goal ends in its own."""
    merged = ends[: len(END_REASONS)].copy()
    merged[_HEAD] += ends[_HEAD_SAME]
    return merged


def initial_state(n_envs: int, history: int, resolution: int, n_labels: int) -> HIEMState:
    """An empty hierarchy state: no sub-goal yet (-1), an all-zero frame history.

    :param n_envs: number of envs
    :param history: frames in the history
    :param resolution: side of the downsampled maps
    :param n_labels: segmentation labels
    """
    return HIEMState(*empty_history(n_envs, history, resolution, n_labels))


def push(state: HIEMState, frame: HIEMFrame, visible: np.ndarray, starts: np.ndarray) -> HIEMState:
    """Roll the history by one frame; an episode's first frame fills the whole history.

    :param state: the state before the frame
    :param frame: the new downsampled frame per env
    :param visible: ``(n, L)`` labels visible in it
    :param starts: per env, whether the frame starts an episode
    """
    return HIEMState(*push_frame(state, frame, visible, starts))


def reduce_frames(reduce: th.nn.Linear, seg: np.ndarray, device: th.device) -> th.Tensor:
    """The high level's 1x1 convolution of uint8 label maps: ``(n, F, r, r, L)`` -> ``(n, F, r r)``.

    :param reduce: the high level's ``reduce`` layer (one output)
    :param seg: label maps as the buffer stores them (share x 255)
    :param device: torch device of the result
    """
    n, frames, n_labels = seg.shape[0], seg.shape[1], seg.shape[-1]
    rows = unit_float(seg, device).view(-1, n_labels)
    return th.mv(rows, reduce.weight[0]).add_(reduce.bias).view(n, frames, -1)


class ReducedMaps:
    """The training loop's reduced label maps (:func:`reduce_frames`), kept from step to step.

    The 1x1 convolution acts on each frame alone, so each step reduces only its new frame and rolls
    the maps as :func:`push` rolls the frames; the whole history is reduced again when the weights
    changed (after an update) or the state is not the one the maps were made for. The result is
    that of reducing the whole history each step.
    """

    def __init__(self) -> None:
        self.maps: th.Tensor | None = None  # (n, T, r r)
        self.weights: th.Tensor | None = None  # the reduce layer's weight and bias they were made with
        self.seg: np.ndarray | None = None  # the history (uint8) they belong to

    def update(
        self, reduce: th.nn.Linear, before: HIEMState, after: HIEMState, frame: HIEMFrame, starts: np.ndarray
    ) -> th.Tensor:
        """The reduced maps of ``after`` (``before`` pushed by ``frame``), ``(n, T r r)``.

        :param reduce: the high level's ``reduce`` layer
        :param before: the state before the push
        :param after: the state after it
        :param frame: the pushed frame
        :param starts: where it filled the whole history
        """
        device = reduce.weight.device
        weights = th.cat([reduce.weight.detach().view(-1), reduce.bias.detach().view(-1)])
        fresh = (
            self.maps is None
            or self.weights is None
            or before.seg is not self.seg
            or self.maps.shape[0] != after.seg.shape[0]
            or not th.equal(weights, self.weights)
        )
        if fresh:
            maps = reduce_frames(reduce, after.seg, device)
        else:
            assert self.maps is not None
            new = reduce_frames(reduce, frame.seg[:, None], device)
            maps = th.cat([self.maps[:, 1:], new], dim=1)
            rows = th.as_tensor(np.flatnonzero(starts), device=device)
            maps[rows] = new[rows]
        self.maps, self.weights, self.seg = maps, weights.clone(), after.seg
        return maps.view(maps.shape[0], -1)


@dataclass(frozen=True, eq=False)
class OptionHierarchy:
    """The acting hierarchy of one HIEM model: its networks and its option rules.

    :param policy: the networks (``high``, ``low``, ``proxy``)
    :param device: torch device of the networks
    :param subgoal_label_ids: label id of each object sub-goal
    :param random_subgoal: index of the backup "random" sub-goal
    :param intrinsic_threshold: share of the image at which a sub-goal is reached, one or per label
    :param n_labels: segmentation labels
    :param option_end: "invalid" (a sub-goal in none of the history's frames is lost), "lost"
        (not in the current frame) or "never" (never lost: options end reached or capped)
    :param random_option_end: "new_sight" (the "random" option also ends when a sub-goal comes
        into view) or "steps"
    :param max_option_steps: atomic actions after which an option ends
    :param exclude_reached: sub-goals reached in the current frame are not valid choices
    :param use_termination: the termination head may end options
    :param head_margin: how close to the best valid sub-goal's Q_h a running one counts as best, in
        the head's counts (:attr:`OptionCounts.head`; the termination loss's margin)
    """

    policy: HIEMPolicy
    device: th.device
    subgoal_label_ids: Sequence[int]
    random_subgoal: int
    intrinsic_threshold: float | np.ndarray
    n_labels: int
    option_end: str
    random_option_end: str
    max_option_steps: int
    exclude_reached: bool
    use_termination: bool
    maps: ReducedMaps | None = None
    head_margin: float = 0.005

    @property
    def by_hand(self) -> bool:
        """Whether the networks are the standard ones, evaluated here by :mod:`hiem_sb3.hiem.fused`'s code."""
        return fused.standard_networks(self.policy)

    def valid_mask(self, visible: np.ndarray, shares: np.ndarray) -> np.ndarray:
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

    def forced_end(
        self, shares: np.ndarray, subgoal: np.ndarray, option_steps: np.ndarray, visible: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Option ends not decided by the termination head: reached, lost (``option_end``), too long,
        and under ``random_option_end="new_sight"`` a "random" option seeing a sub-goal appear.

        :param shares: label shares of the current frame ``(n, L)``
        :param subgoal: running sub-goal per env
        :param option_steps: atomic actions taken in the running option
        :param visible: labels visible in each frame of the history ending with the current one
            ``(n, T, L)``; with ``option_end="invalid"`` a sub-goal is lost when it is in none of them
        :return: per env, whether the sub-goal is reached, lost, and whether the option ended
        """
        reached, lost, capped, new_sight = self.end_causes(shares, subgoal, option_steps, visible)
        return reached, lost, reached | lost | capped | new_sight

    def end_causes(
        self, shares: np.ndarray, subgoal: np.ndarray, option_steps: np.ndarray, visible: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`forced_end`'s causes apart: per env, whether the sub-goal is reached, lost, the option
        ran ``max_option_steps``, and a "random" option sees a new sub-goal (each may hold with others).

        :param shares: label shares of the current frame ``(n, L)``
        :param subgoal: running sub-goal per env
        :param option_steps: atomic actions taken in the running option
        :param visible: labels visible in each frame of the history ending with the current one ``(n, T, L)``
        """
        is_object = (subgoal >= 0) & (subgoal != self.random_subgoal)
        share = subgoal_shares(shares, np.maximum(subgoal, 0), self.subgoal_label_ids)
        reached = is_object & (share >= subgoal_thresholds(self.intrinsic_threshold, subgoal, self.subgoal_label_ids))
        if self.option_end == "invalid" and visible is not None:
            ids = np.asarray(self.subgoal_label_ids, dtype=np.int64)
            labels = ids[np.clip(subgoal, 0, len(ids) - 1)]
            seen = np.asarray(np.asarray(visible, dtype=bool).any(axis=1))[np.arange(len(subgoal)), labels]
            lost = is_object & ~seen
        elif self.option_end == "never":
            lost = np.zeros_like(reached)
        else:
            lost = is_object & (share <= 0.0)
        capped = (subgoal >= 0) & (option_steps >= self.max_option_steps)
        if self.random_option_end == "new_sight" and visible is not None:
            new_sight = (subgoal == self.random_subgoal) & appeared_subgoals(visible, self.subgoal_label_ids)
        else:
            new_sight = np.zeros_like(capped)
        return reached, lost, capped, new_sight

    def step(
        self,
        frame: HIEMFrame,
        shares: np.ndarray,
        state: HIEMState,
        episode_start: np.ndarray,
        deterministic: bool,
        epsilon: float,
        alpha: float,
        record: OptionRecord | None = None,
        high_epsilon: float | None = None,
        proxy_epsilon: float | None = None,
        counts: OptionCounts | None = None,
    ) -> tuple[np.ndarray, HIEMState, np.ndarray]:
        """One atomic action per env: end/choose options at s_t, then act with the low level.

        :param frame: the downsampled observation s_t per env
        :param shares: ``(n, L)`` its full-resolution label shares
        :param state: the hierarchy before s_t (its arrays are updated in place)
        :param episode_start: per env, whether s_t starts an episode
        :param deterministic: greedy at both levels, the termination firing above 0.5
        :param epsilon: exploration rate of the extrinsic low level
        :param alpha: probability of acting with the proxy
        :param record: where to count the options that end and the sub-goals chosen (None: nowhere)
        :param high_epsilon: exploration rate of the high level (None: ``epsilon``)
        :param proxy_epsilon: exploration rate of the proxy (None: ``epsilon``)
        :param counts: where to count the options that end by reason, low level and length (None:
            nowhere); an option running when its episode ends is counted at the episode's next step
        :return: the actions, the new state, and the valid sub-goals at s_t ``(n, G)``
        """
        high_epsilon = epsilon if high_epsilon is None else high_epsilon
        n = shares.shape[0]
        starts = np.asarray(episode_start, dtype=bool)
        before, state = state, push(state, frame, shares > 0, starts)
        subgoal, option_steps = state.subgoal, state.option_steps
        valid = self.valid_mask(state.visible, shares)
        running = subgoal >= 0
        reached, lost, capped, new_sight = self.end_causes(shares, subgoal, option_steps, state.visible)
        forced = reached | lost | capped | new_sight
        ended = running & forced
        if counts is not None:
            counts.fit(n)
            if starts.any():  # the options the episodes' ends cut
                cut = np.flatnonzero(starts & (before.subgoal >= 0))
                counts.add(cut, before.subgoal, before.option_steps, _EPISODE, self.random_subgoal)
        depth = unit_float(state.depth, self.device)
        target = th.as_tensor(frame.target, device=self.device)
        by_hand = self.by_hand
        seg = None if by_hand else unit_float(state.seg, self.device)

        need_high = (~running | ended).any() or (self.use_termination and running.any())
        if need_high:
            with th.no_grad():
                if by_hand:
                    maps = self._reduced_maps(before, state, frame, starts)
                    q_high, beta = fused.high_heads(self.policy.high, maps, depth.view(n, -1), target)
                else:
                    q_high, beta = self.policy.high(seg, depth, target)
            if self.use_termination:
                beta_sg = beta[th.arange(n), th.as_tensor(np.maximum(subgoal, 0))].cpu().numpy()
                fire = beta_sg > 0.5 if deterministic else np.random.rand(n) < beta_sg
                if counts is not None:
                    self._count_head(counts, q_high, valid, subgoal, beta_sg, running & ~forced)
                ended |= running & ~forced & fire
            if record is not None:
                for i in np.flatnonzero(ended):
                    record.option_lengths.append(int(option_steps[i]))
                    record.option_successes.append(bool(reached[i]))
            # the options that end, as they were (counted once the new sub-goals are known)
            ending = None if counts is None or not ended.any() else (subgoal.copy(), option_steps.copy())
            choose = ~running | ended
            greedy = masked_argmax(q_high, th.as_tensor(valid, device=self.device)).cpu().numpy()
            explore = np.random.rand(n) < (0.0 if deterministic else high_epsilon)
            for i in np.flatnonzero(choose):
                subgoal[i] = np.random.choice(np.flatnonzero(valid[i])) if explore[i] else greedy[i]
            option_steps[choose] = 0
            if counts is not None:
                if ending is not None:
                    self._count_ends(counts, ended, ending, subgoal, (reached, lost, capped, new_sight))
                counts.extrinsic[choose] = 0
            if record is not None:
                np.add.at(record.subgoal_counts, subgoal[choose], 1)

        ext = None if counts is None else counts.extrinsic  # the running options' Q_l^e steps
        actions = self.low_level_actions(state, seg, depth, target, deterministic, epsilon, alpha, proxy_epsilon, ext)
        option_steps += 1
        state.episode_steps[:] += 1
        return actions, state, valid

    def _count_head(
        self,
        counts: OptionCounts,
        q_high: th.Tensor,
        valid: np.ndarray,
        subgoal: np.ndarray,
        beta: np.ndarray,
        decides: np.ndarray,
    ) -> None:
        """Count the head's decisions where it ``decides`` (:meth:`OptionCounts.add_head`)."""
        rows = np.flatnonzero(decides)
        if not rows.size:
            return
        q = q_high.detach().cpu().numpy()[rows]
        best = np.where(valid[rows], q, -np.inf).max(axis=1)
        counts.add_head(rows, best - q[np.arange(len(rows)), subgoal[rows]] <= self.head_margin, beta[rows])

    def _count_ends(
        self,
        counts: OptionCounts,
        ended: np.ndarray,
        ending: tuple[np.ndarray, np.ndarray],
        subgoal: np.ndarray,
        causes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    ) -> None:
        """Count the options that ended by their first cause (the head's where nothing forced them).

        :param counts: where
        :param ended: ``(n,)`` the envs whose option ended
        :param ending: their sub-goals and step counts before the choice
        :param subgoal: the sub-goals chosen after it
        :param causes: reached, lost, capped and new sight per env
        """
        reached, lost, capped, new_sight = causes
        reason = np.full(len(ended), _HEAD)  # the first cause that holds names the end
        for cause, code in ((new_sight, _NEW_SIGHT), (capped, _CAP), (lost, _LOST), (reached, _REACHED)):
            reason[cause] = code
        reason[(reason == _HEAD) & (subgoal == ending[0])] = _HEAD_SAME
        rows = np.flatnonzero(ended)
        counts.add(rows, ending[0], ending[1], reason[rows], self.random_subgoal)

    def _reduced_maps(self, before: HIEMState, after: HIEMState, frame: HIEMFrame, starts: np.ndarray) -> th.Tensor:
        """The high level's reduced maps of ``after``'s history ``(n, T r r)`` (kept by :attr:`maps` if set)."""
        reduce = self.policy.high.reduce
        if self.maps is None:
            maps = reduce_frames(reduce, after.seg, self.device)
            return maps.view(maps.shape[0], -1)
        return self.maps.update(reduce, before, after, frame, starts)

    def _channel(self, state: HIEMState, rows: np.ndarray) -> th.Tensor:
        """The running sub-goal's label channel of the history ``(len(rows), T r r)``, from the uint8
        frames (the same numbers as :meth:`HIEMPolicy.subgoal_channel` of the float ones)."""
        labels = np.asarray([*self.subgoal_label_ids, 0], dtype=np.int64)[state.subgoal[rows]]  # "random": 0
        channel = unit_float(state.seg[rows, ..., labels], self.device).view(len(rows), -1)
        is_object = th.as_tensor(state.subgoal[rows] != self.random_subgoal, device=self.device)
        return channel * is_object.to(channel.dtype).view(-1, 1)

    def low_level_actions(
        self,
        state: HIEMState,
        seg: th.Tensor | None,
        depth: th.Tensor,
        target: th.Tensor,
        deterministic: bool,
        epsilon: float,
        alpha: float,
        proxy_epsilon: float | None = None,
        extrinsic_steps: np.ndarray | None = None,
    ) -> np.ndarray:
        """The low level's atomic action per env for its running sub-goal.

        :param state: the hierarchy, sub-goals chosen
        :param seg: its frame history as floats in [0, 1] (None: the networks are evaluated by hand,
            on the sub-goal channels of the uint8 history)
        :param depth: its depth history as floats in [0, 1]
        :param target: the target label per env
        :param deterministic: greedy, with the proxy where alpha > 0.5; the "random" sub-goal acts
            at random but reproducibly for a given state
        :param epsilon: exploration rate of the extrinsic low level
        :param alpha: probability of acting with the proxy
        :param proxy_epsilon: exploration rate of the proxy (None: ``epsilon``)
        :param extrinsic_steps: ``(n,)`` counts, incremented where Q_l^e (not the proxy) acts (None: none)
        """
        n, n_actions = len(state.subgoal), self.policy.n_actions
        subgoal = th.as_tensor(state.subgoal, device=self.device)
        if deterministic:
            use_proxy = np.full(n, alpha > 0.5)
            explore = np.zeros(n, dtype=bool)
        else:
            use_proxy = np.random.rand(n) < alpha
            rate = np.where(use_proxy, epsilon if proxy_epsilon is None else proxy_epsilon, epsilon)
            explore = np.random.rand(n) < rate
        if extrinsic_steps is not None:
            extrinsic_steps += ~use_proxy
        is_random = state.subgoal == self.random_subgoal
        actions = np.random.randint(n_actions, size=n)
        channel = None if seg is None else self.policy.subgoal_channel(seg, subgoal)
        with th.no_grad():
            for net, picked, with_target in (
                (self.policy.proxy, use_proxy & ~explore & ~is_random, False),
                (self.policy.low, ~use_proxy & ~explore & ~is_random, True),
            ):
                rows_np = np.flatnonzero(picked)
                if not rows_np.size:
                    continue
                rows = th.as_tensor(rows_np, device=self.device)
                if channel is None:
                    inputs = (self._channel(state, rows_np), depth[rows].view(len(rows_np), -1))
                    q = fused.low_q(net, *inputs, target[rows] if with_target else None)
                else:
                    q = net(channel[rows], depth[rows], *((target[rows],) if with_target else ()))
                actions[rows_np] = q.argmax(dim=1).cpu().numpy()
        if deterministic:
            # the "random" sub-goal stays random, but reproducibly so for a given state
            for i in np.flatnonzero(is_random):
                key = int(zlib.crc32(state.seg[i].tobytes())) ^ int(state.episode_steps[i])
                actions[i] = np.random.default_rng(key).integers(n_actions)
        return actions


__all__ = [
    "END_REASONS",
    "OPTION_KINDS",
    "HIEMState",
    "OptionCounts",
    "OptionHierarchy",
    "OptionRecord",
    "initial_state",
    "option_summary",
    "push",
    "upgrade_ends",
]
