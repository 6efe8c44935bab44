"""Decomposed oracles: where does a hierarchy over HIEM's sub-goal space lose its success and path quality?

**Privileged diagnostics, for evaluation and research only; never use them in training.** The
oracles read the environment's true pose, its pose graph and every pose's label shares
(``env.unwrapped.grid``, ``table.areas``, ``distances``), which the agent never sees.

A hierarchy here is a high level over HIEM's sub-goals (approach object X, or the backup
"random" sub-goal) and a low level that acts for the running sub-goal. Each level is either
*oracle* or *learned* (taken from a trained :class:`hiem_sb3.HIEM`):

- **oracle high** (:meth:`SubgoalMaps.costs`): among the valid sub-goals, the one whose arrival
  pose (where the oracle low would reach it) lies closest by BFS to the target's goal poses,
  counting the steps there; "random" when no valid sub-goal brings the robot closer to the target.
  With ``oracle_switch`` it also plays the termination head: it switches as soon as another valid
  sub-goal is strictly better than the running one.
- **oracle low** (:meth:`SubgoalMaps.action`): walks a shortest BFS path to the sub-goal's
  *reached* poses (share of the image >= the intrinsic threshold), breaking ties towards the
  target; by default (``low_keeps_view``) among those paths one that keeps the sub-goal in view
  often enough for the option to stay valid (:meth:`SubgoalMaps.view_table`), as a learned low
  level that sees the object only in its last 4 frames must; "random" acts uniformly at random,
  as in HIEM.
- **learned high**: HIEM's Q_h^e over the valid sub-goals (epsilon-greedy) and, if the model
  uses it, its termination head.
- **learned low**: HIEM's proxy Q_l^i (``low="proxy"``) or extrinsic Q_l^e (``low="extrinsic"``).

Option ends are HIEM's: reached, no longer valid (not visible in the last 4 frames, the
authors'; or ``option_end="lost"``: not in the current frame; ``option_patience`` widens the
authors' window for a what-if), ``max_option_steps``, for "random" a sub-goal coming into view
(``random_option_end="new_sight"``, HIEM's default), or the high level's termination. Valid
sub-goals are those visible in the last 4 frames, plus "random".

:class:`DecomposedPolicy` has SB3's ``predict``, so :func:`hiem_sb3.evaluate` runs it on the
fixed episodes; ``benchmarks/oracle_decomposition.py`` prints the decomposition table.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from hiem_sb3.common.subgoals import (
    HISTORY_LENGTH,
    RANDOM_OPTION_ENDS,
    appeared_subgoals,
    default_intrinsic_thresholds,
    default_subgoal_label_ids,
    label_shares,
)

HIGH_LEVELS = ("oracle", "learned")
LOW_LEVELS = ("oracle", "proxy", "extrinsic")
OPTION_ENDS = ("invalid", "lost")
_FAR = np.iinfo(np.int32).max // 4


class SubgoalMaps:
    """Privileged per-scene tables of a sub-goal space: reached poses, BFS distances, arrival poses.

    :param env: an ObjectSearch-v0 env (wrapped or not)
    :param subgoal_label_ids: label id of each object sub-goal
    :param thresholds: intrinsic threshold ("reached": share of the image >= it), one for all
        labels or one per label id
    :param reached_masks: label id -> bool ``(n_poses,)``: replaces the share rule for that label
        (to measure what a sub-goal definition would give before making it observable)
    """

    privileged = True

    def __init__(
        self,
        env: gym.Env,
        subgoal_label_ids: Sequence[int],
        thresholds: float | np.ndarray,
        reached_masks: dict[int, np.ndarray] | None = None,
    ) -> None:
        u: Any = env.unwrapped
        for name in ("grid", "table", "distances"):
            if not hasattr(u, name):
                raise TypeError(f"SubgoalMaps needs an ObjectSearch-v0 env (its unwrapped env has no {name!r})")
        self.env: Any = u
        self.grid = u.grid
        self.subgoal_label_ids = tuple(int(i) for i in subgoal_label_ids)
        areas = np.asarray(u.table.areas)
        per_label = np.asarray(thresholds, dtype=np.float32)
        if per_label.ndim == 0:
            per_label = np.full(areas.shape[1], float(per_label), dtype=np.float32)
        self.thresholds = per_label
        overrides = reached_masks or {}
        self.reached = np.stack(
            [
                np.asarray(overrides[lab], dtype=bool) if lab in overrides else areas[:, lab] >= per_label[lab]
                for lab in self.subgoal_label_ids
            ]
        )  # (K, n_poses)
        self.distances = np.stack([self._bfs(mask) for mask in self.reached])  # (K, n_poses), -1: none
        self._next = self.grid.next_pose  # (n_poses, 6)
        self._tables: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._view_tables: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _bfs(self, mask: np.ndarray) -> np.ndarray:
        if not mask.any():
            return np.full(self.grid.n_poses, -1, dtype=np.int32)
        return np.asarray(self.grid.distances_to(mask), dtype=np.int32)

    def pose_index(self) -> int:
        """Index of the env's current pose."""
        return int(self.grid.index_of(*self.env.pose))

    def target_distances(self, target: int) -> np.ndarray:
        """BFS distance of every pose to the target's goal poses."""
        return np.asarray(self.env.distances[int(target)], dtype=np.int64)

    def _table(self, k: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Arrival pose and first action of the oracle low walking to sub-goal ``k``, per pose.

        Among the shortest paths to the reached poses, the one arriving closest to the target
        (dynamic programming level by level of the BFS distance).
        """
        key = (k, int(target))
        if key in self._tables:
            return self._tables[key]
        dist = self.distances[k]
        d_target = self.target_distances(target)
        n = self.grid.n_poses
        arrival = np.where(dist == 0, np.arange(n), -1)
        action = np.zeros(n, dtype=np.int64)
        for level in range(1, int(dist.max()) + 1 if dist.max() > 0 else 1):
            poses = np.flatnonzero(dist == level)
            if not poses.size:
                continue
            nbr = self._next[poses]  # (m, 6)
            down = dist[nbr] == level - 1
            value = np.where(down, d_target[np.maximum(arrival[nbr], 0)], _FAR)
            best = np.argmin(value, axis=1)
            action[poses] = best
            arrival[poses] = arrival[nbr[np.arange(poses.size), best]]
        self._tables[key] = (arrival, action)
        return arrival, action

    def view_table(
        self, k: int, target: int, window: int = HISTORY_LENGTH
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The oracle low that keeps sub-goal ``k`` in view: arrival, first action and feasibility per pose and run.

        A *run* is the number of frames, the current one included, that the sub-goal has been out
        of view (0: in view now); at ``window`` frames the option ends as no longer valid. Among the
        shortest paths to the reached poses, those along which the run stays below ``window``; of
        them the one arriving closest to the target. Where none is left the plain shortest path
        (:meth:`_table`) is taken and ``feasible`` is False.

        :param k: object sub-goal index
        :param target: the target's label id
        :param window: frames out of view that end the option (4: the authors' validity)
        :return: ``arrival``, ``action`` and ``feasible``, each ``(n_poses, window)``, indexed by pose and run
        """
        key = (k, int(target), window)
        if key in self._view_tables:
            return self._view_tables[key]
        dist = self.distances[k]
        seen = self.visible()[k]
        d_target = self.target_distances(target)
        plain_arrival, plain_action = self._table(k, target)
        arrival = np.repeat(np.where(dist == 0, np.arange(self.grid.n_poses), -1)[:, None], window, axis=1)
        action = np.repeat(plain_action[:, None], window, axis=1)
        feasible = np.repeat((dist == 0)[:, None], window, axis=1)
        for level in range(1, int(dist.max()) + 1):
            poses = np.flatnonzero(dist == level)
            if not poses.size:
                continue
            nbr = self._next[poses]  # (m, 6)
            down = dist[nbr] == level - 1
            for run in range(window):
                after = np.where(seen[nbr], 0, run + 1)  # the run once the step is taken
                clipped = np.minimum(after, window - 1)
                ok = down & (after < window) & feasible[nbr, clipped]
                ends = arrival[nbr, clipped]
                best = np.argmin(np.where(ok, d_target[np.maximum(ends, 0)], _FAR), axis=1)
                found = ok.any(axis=1)
                feasible[poses, run] = found
                action[poses, run] = np.where(found, best, plain_action[poses])
                arrival[poses, run] = np.where(found, ends[np.arange(poses.size), best], plain_arrival[poses])
        self._view_tables[key] = (arrival, action, feasible)
        return arrival, action, feasible

    def visible(self) -> np.ndarray:
        """Per object sub-goal and pose, whether the label is in that pose's frame ``(K, n_poses)``."""
        if not hasattr(self, "_visible"):
            areas = np.asarray(self.env.table.areas)
            self._visible = (areas[:, np.asarray(self.subgoal_label_ids, dtype=np.int64)] > 0).T
        return self._visible

    def plan_values(self, target: int, max_hops: int = 64) -> np.ndarray:
        """Fewest atomic actions to the target through a chain of options, per pose (``_FAR``: none).

        Value iteration over the option graph: at a pose the options are the sub-goals visible
        in its frame, each walked by the oracle low to its arrival pose; a goal pose is worth 0.
        "random" is left out (it is the fallback where no chain exists).

        :param target: the target's label id
        :param max_hops: most options chained
        """
        key = (-1, int(target))
        if key in self._tables:
            return self._tables[key][0]
        values = np.where(self.target_distances(target) == 0, 0, _FAR).astype(np.int64)
        visible = self.visible()
        for _ in range(max_hops):
            best = values.copy()
            for k in range(len(self.subgoal_label_ids)):
                rows = np.flatnonzero(visible[k] & (self.distances[k] > 0))
                if not rows.size:
                    continue
                arrival, _ = self._table(k, target)
                cand = self.distances[k, rows] + values[arrival[rows]]
                best[rows] = np.minimum(best[rows], cand)
            if np.array_equal(best, values):
                break
            values = best
        self._tables[key] = (values, values)
        return values

    def plan_costs(self, pose: int, target: int) -> np.ndarray:
        """Per object sub-goal: steps to reach it plus the planned value of its arrival pose ``(K,)``.

        :param pose: the current pose index
        :param target: the target's label id
        """
        values = self.plan_values(target)
        cost = np.full(len(self.subgoal_label_ids), _FAR, dtype=np.int64)
        for k in range(len(self.subgoal_label_ids)):
            if self.distances[k, pose] <= 0:
                continue
            arrival, _ = self._table(k, target)
            cost[k] = min(int(self.distances[k, pose]) + int(values[arrival[pose]]), _FAR)
        return cost

    def costs(self, pose: int, target: int) -> tuple[np.ndarray, np.ndarray]:
        """Per object sub-goal: steps to reach it plus the target's BFS distance from the arrival pose.

        :param pose: the current pose index
        :param target: the target's label id
        :return: ``cost`` ``(K,)`` (a large int where a sub-goal cannot be reached) and the target
            distance of each arrival pose ``(K,)``
        """
        d_target = self.target_distances(target)
        cost = np.full(len(self.subgoal_label_ids), _FAR, dtype=np.int64)
        after = np.full(len(self.subgoal_label_ids), _FAR, dtype=np.int64)
        for k in range(len(self.subgoal_label_ids)):
            if self.distances[k, pose] < 0:
                continue
            arrival, _ = self._table(k, target)
            after[k] = d_target[arrival[pose]]
            cost[k] = int(self.distances[k, pose]) + after[k]
        return cost, after

    def action(
        self, pose: int, k: int, target: int, unseen: int | None = None, window: int = HISTORY_LENGTH
    ) -> int | None:
        """The oracle low's action towards sub-goal ``k``; None where it is reached or unreachable.

        :param pose: the current pose index
        :param k: object sub-goal index
        :param target: the target's label id (ties between shortest paths go towards it)
        :param unseen: frames the sub-goal has been out of view, the current one included: keep it
            in view (:meth:`view_table`); None: any shortest path
        :param window: frames out of view that end the option (with ``unseen``)
        """
        if self.distances[k, pose] <= 0:
            return None
        if unseen is None:
            _, action = self._table(k, target)
            return int(action[pose])
        _, actions, _ = self.view_table(k, target, window)
        return int(actions[pose, min(int(unseen), window - 1)])


class DecomposedPolicy:
    """A hierarchy over HIEM's sub-goal space whose high and low levels are each oracle or learned.

    **Privileged diagnostic**: the oracle parts read the true pose and map (see the module
    docstring). It acts in one env (``evaluate`` gives it batches of one) and keeps its
    hierarchy internally, resetting it where ``episode_start`` is True.

    :param env: the ObjectSearch-v0 env it is evaluated in (wrapped or not)
    :param high: "oracle" or "learned" (needs ``model``)
    :param low: "oracle", "proxy" or "extrinsic" (the last two need ``model``)
    :param model: a trained :class:`hiem_sb3.HIEM` supplying the learned parts, its sub-goal space
        and its intrinsic thresholds
    :param subgoal_label_ids: object sub-goals (default: the model's, else HIEM's default space,
        :func:`~hiem_sb3.common.subgoals.default_subgoal_label_ids`)
    :param intrinsic_threshold: "reached" threshold, one or one per label (default: the model's,
        else HIEM's default, :func:`~hiem_sb3.common.subgoals.default_intrinsic_thresholds`)
    :param reached_masks: label id -> privileged reached-pose mask overriding the share rule (what-if
        measurements of sub-goal definitions; oracle parts only)
    :param max_option_steps: atomic actions after which an option ends (25)
    :param option_end: "invalid" (not visible in the last 4 frames, the authors') or "lost" (not
        in the current frame)
    :param option_patience: with ``option_end="invalid"``, frames in a row a running object
        sub-goal may be out of view before its option ends (4, the history: the authors'; more is a
        what-if that a learned low level, which sees 4 frames, could not use)
    :param random_option_end: "new_sight" (the "random" option also ends when a sub-goal comes into
        view, HIEM's default) or "steps" (after ``max_option_steps`` only, the authors'); default:
        the model's, else "new_sight"
    :param low_keeps_view: the oracle low prefers the shortest paths that keep its sub-goal in
        view until it arrives (:meth:`SubgoalMaps.view_table`; False: any shortest path)
    :param oracle_switch: the oracle high also terminates options, switching to a strictly better
        valid sub-goal at any step (False: it decides only when an option ends by itself)
    :param exclude_reached: sub-goals already reached in the current frame are not valid choices
    :param oracle_plan: the oracle high plans chains of options (value iteration over the option
        graph, :meth:`SubgoalMaps.plan_values`) instead of the greedy one-option look-ahead
    :param exploration_rate: epsilon of the learned parts when ``deterministic=False``
    :param seed: seed of the random sub-goal's actions and the exploration
    """

    privileged = True
    visible: np.ndarray  # (history, n_labels) bool, labels visible in the last frames

    def __init__(
        self,
        env: gym.Env,
        high: str = "oracle",
        low: str = "oracle",
        model: Any = None,
        subgoal_label_ids: Sequence[int] | None = None,
        intrinsic_threshold: float | np.ndarray | None = None,
        reached_masks: dict[int, np.ndarray] | None = None,
        max_option_steps: int = 25,
        option_end: str = "invalid",
        option_patience: int = HISTORY_LENGTH,
        random_option_end: str | None = None,
        low_keeps_view: bool = True,
        oracle_switch: bool = True,
        exclude_reached: bool = False,
        oracle_plan: bool = False,
        exploration_rate: float = 0.05,
        seed: int | None = 0,
    ) -> None:
        if high not in HIGH_LEVELS:
            raise ValueError(f"unknown high level {high!r}; valid choices: {', '.join(HIGH_LEVELS)}")
        if low not in LOW_LEVELS:
            raise ValueError(f"unknown low level {low!r}; valid choices: {', '.join(LOW_LEVELS)}")
        if option_end not in OPTION_ENDS:
            raise ValueError(f"unknown option_end {option_end!r}; valid choices: {', '.join(OPTION_ENDS)}")
        if random_option_end is None:
            random_option_end = getattr(model, "random_option_end", "steps") if model is not None else "new_sight"
        if random_option_end not in RANDOM_OPTION_ENDS:
            raise ValueError(
                f"unknown random_option_end {random_option_end!r}; valid choices: {', '.join(RANDOM_OPTION_ENDS)}"
            )
        if isinstance(option_patience, bool) or not isinstance(option_patience, int) or option_patience < 1:
            raise ValueError(f"option_patience must be an int >= 1, got {option_patience!r}")
        if option_end == "lost" and option_patience != HISTORY_LENGTH:
            raise ValueError("option_patience applies to option_end='invalid' only (a 'lost' option ends at 1 frame)")
        if model is None and (high == "learned" or low != "oracle"):
            raise ValueError(f"high={high!r}, low={low!r} needs a trained HIEM as `model`")
        if isinstance(max_option_steps, bool) or not isinstance(max_option_steps, int) or max_option_steps < 1:
            raise ValueError(f"max_option_steps must be an int >= 1, got {max_option_steps!r}")
        if not hasattr(env.unwrapped, "grid"):
            raise TypeError("DecomposedPolicy needs an ObjectSearch-v0 env (its unwrapped env has no pose grid)")
        self.env, self.high, self.low, self.model = env, high, low, model
        self.n_labels = int(env.observation_space["target"].n)  # type: ignore[index]
        if subgoal_label_ids is None:
            subgoal_label_ids = (
                model.subgoal_label_ids if model is not None else default_subgoal_label_ids(self.n_labels)
            )
        if model is not None and tuple(subgoal_label_ids) != tuple(model.subgoal_label_ids):
            raise ValueError("subgoal_label_ids must be the model's sub-goal space when a model is given")
        self.subgoal_label_ids = tuple(int(i) for i in subgoal_label_ids)
        if intrinsic_threshold is None:
            intrinsic_threshold = (
                model.intrinsic_threshold
                if model is not None
                else default_intrinsic_thresholds(env.unwrapped.label_best_shares)  # type: ignore[attr-defined]
            )
        self.intrinsic_threshold = intrinsic_threshold
        self.maps = SubgoalMaps(env, self.subgoal_label_ids, intrinsic_threshold, reached_masks)
        self.thresholds = self.maps.thresholds
        self.random_subgoal = len(self.subgoal_label_ids)
        self.max_option_steps = max_option_steps
        self.option_end = option_end
        self.option_patience = option_patience
        self.random_option_end = random_option_end
        self.low_keeps_view = low_keeps_view
        self._window = 1 if option_end == "lost" else option_patience  # frames out of view ending an option
        self.oracle_switch = oracle_switch
        self.exclude_reached = exclude_reached
        self.oracle_plan = oracle_plan
        self.exploration_rate = exploration_rate
        self.rng = np.random.default_rng(seed)
        self._ids = np.asarray(self.subgoal_label_ids, dtype=np.int64)
        self.reset_stats()
        self._start_episode()

    # ------------------------------------------------------------------ statistics
    def reset_stats(self) -> None:
        """Forget the option and choice statistics."""
        self.option_lengths: list[int] = []
        self.option_reached: list[bool] = []
        self.option_lost: list[bool] = []  # per object option: ended as no longer valid
        self.choices: list[int] = []

    def stats(self) -> dict[str, float]:
        """Mean option length, intrinsic success rate (options ending reached), share of "random"
        choices and share of object options ended as no longer valid ("lost")."""
        n = len(self.choices)
        return {
            "n_choices": float(n),
            "random_share": float(np.mean(np.asarray(self.choices) == self.random_subgoal)) if n else float("nan"),
            "option_length": float(np.mean(self.option_lengths)) if self.option_lengths else float("nan"),
            "intrinsic_success": float(np.mean(self.option_reached)) if self.option_reached else float("nan"),
            "lost_share": float(np.mean(self.option_lost)) if self.option_lost else float("nan"),
        }

    # ------------------------------------------------------------------ hierarchy
    def _start_episode(self) -> None:
        self.subgoal = -1
        self.option_steps = 0
        self.visible = np.zeros((HISTORY_LENGTH, self.n_labels), dtype=bool)
        self.unseen = np.full(self.n_labels, _FAR, dtype=np.int64)  # frames out of view, the current one included
        self.hstate: Any = None

    def _end_option(self, reached: bool, lost: bool = False) -> None:
        if self.subgoal >= 0:
            self.option_lengths.append(self.option_steps)
            self.option_reached.append(reached)
            if self.subgoal != self.random_subgoal:
                self.option_lost.append(lost)
        self.subgoal = -1

    def _valid(self, shares: np.ndarray) -> np.ndarray:
        mask = np.ones(self.random_subgoal + 1, dtype=bool)
        mask[:-1] = np.asarray(self.visible.any(axis=0))[self._ids]
        if self.exclude_reached:
            mask[:-1] &= shares[self._ids] < self.thresholds[self._ids]
        return mask

    def _oracle_choice(self, valid: np.ndarray, pose: int, target: int) -> tuple[int, np.ndarray]:
        cost, after = self.maps.costs(pose, target)
        if self.oracle_plan:
            planned = self.maps.plan_costs(pose, target)
            useful = valid[:-1] & (planned < _FAR)
            if useful.any():  # ties go to the sub-goal arriving closest to the target
                key = planned[useful] * (_FAR // 2**20) + np.minimum(after[useful], 2**20 - 1)
                return int(np.flatnonzero(useful)[np.argmin(key)]), planned
        here = int(self.maps.target_distances(target)[pose])
        useful = valid[:-1] & (after < here)
        if not useful.any():
            return self.random_subgoal, cost
        key = cost[useful] * (_FAR // 2**20) + after[useful]
        return int(np.flatnonzero(useful)[np.argmin(key)]), cost

    def _learned_high(self, seg: th.Tensor, depth: th.Tensor, target: th.Tensor) -> tuple[np.ndarray, np.ndarray]:
        with th.no_grad():
            q, beta = self.model.policy.high(seg, depth, target)
        return q[0].cpu().numpy(), beta[0].cpu().numpy()

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """One atomic action: end/choose the option at the current observation, then act.

        :param observation: an ObjectSearch-v0 observation, single or a batch of one
        :param state: passed back unchanged (the hierarchy is kept in the object)
        :param episode_start: whether ``observation`` starts an episode
        :param deterministic: greedy learned parts (the oracles are deterministic anyway, but
            "random" stays random)
        :return: the action (shape ``(1,)`` for a batch, ``()`` otherwise) and ``state``
        """
        seg_obs = np.asarray(observation["segmentation"])
        batched = seg_obs.ndim == 3
        if batched and seg_obs.shape[0] != 1:
            raise ValueError(f"DecomposedPolicy acts in one env; got a batch of {seg_obs.shape[0]}")
        obs = observation if batched else {k: np.asarray(v)[None] for k, v in observation.items()}
        if episode_start is None:
            start = self.hstate is None
        else:
            start = bool(np.asarray(episode_start).reshape(-1)[0])
        if start:
            if self.subgoal >= 0:
                self._end_option(False)
            self._start_episode()
        shares = label_shares(np.asarray(obs["segmentation"]), self.n_labels)[0]
        visible = shares > 0
        if start:
            self.visible[:] = visible
        else:
            self.visible = np.concatenate([self.visible[1:], visible[None]])
        self.unseen = np.where(visible, 0, self.unseen + 1)
        seg = depth = target_t = None
        if self.model is not None:
            frame, _ = self.model._frame(obs)
            if self.hstate is None:
                self.hstate = self.model.initial_state(1)
            self.hstate = self.model._push(self.hstate, frame, visible[None], np.array([start]))
            seg, depth = self.model._as_tensors(self.hstate.seg, self.hstate.depth)
            target_t = th.as_tensor(frame.target, device=self.model.device)
        else:
            self.hstate = True  # marks an episode in progress
        target = int(np.asarray(obs["target"]).reshape(-1)[0])
        pose = self.maps.pose_index()
        valid = self._valid(shares)
        self._last_valid = valid
        epsilon = 0.0 if deterministic else self.exploration_rate

        # forced ends: reached, no longer valid / lost, too long, something new in view for "random"
        if self.subgoal >= 0:
            k = self.subgoal
            if k != self.random_subgoal and shares[self._ids[k]] >= self.thresholds[self._ids[k]]:
                self._end_option(True)
            elif k != self.random_subgoal and self.unseen[self._ids[k]] >= self._window:
                self._end_option(False, lost=True)
            elif self.option_steps >= self.max_option_steps or (
                k == self.random_subgoal
                and self.random_option_end == "new_sight"
                and appeared_subgoals(self.visible[None], self.subgoal_label_ids)[0]
            ):
                self._end_option(False)

        # the high level: termination of a running option, then a choice
        q = beta = None
        if self.high == "learned":
            assert seg is not None and depth is not None and target_t is not None
            q, beta = self._learned_high(seg, depth, target_t)
            if self.subgoal >= 0 and self.model.use_termination:
                b = float(beta[self.subgoal])
                if (b > 0.5) if deterministic else (self.rng.random() < b):
                    self._end_option(False)
            if self.subgoal < 0:
                if self.rng.random() < epsilon:
                    choice = int(self.rng.choice(np.flatnonzero(valid)))
                else:
                    choice = int(np.flatnonzero(valid)[np.argmax(q[valid])])
                self._choose(choice)
        else:
            choice, cost = self._oracle_choice(valid, pose, target)
            if self.subgoal >= 0 and self.oracle_switch and choice != self.subgoal:
                running = self.subgoal
                # (a running object option is still valid here: the forced ends came first)
                better = choice != self.random_subgoal and (
                    running == self.random_subgoal or cost[choice] < cost[running]
                )
                if better:
                    self._end_option(False)
            if self.subgoal < 0:
                self._choose(choice)

        action = self._low_action(pose, target, seg, depth, target_t, epsilon)
        self.option_steps += 1
        out = np.array([action], dtype=np.int64)
        return (out if batched else out.reshape(())), state

    def _choose(self, choice: int) -> None:
        self.subgoal = choice
        self.option_steps = 0
        self.choices.append(choice)

    def _low_action(
        self,
        pose: int,
        target: int,
        seg: th.Tensor | None,
        depth: th.Tensor | None,
        target_t: th.Tensor | None,
        epsilon: float,
    ) -> int:
        n_actions = int(self.env.action_space.n)  # type: ignore[attr-defined]
        k = self.subgoal
        if k == self.random_subgoal:
            return int(self.rng.integers(n_actions))
        if self.low == "oracle":
            unseen = int(self.unseen[self._ids[k]]) if self.low_keeps_view else None
            action = self.maps.action(pose, k, target, unseen=unseen, window=self._window)
            return int(self.rng.integers(n_actions)) if action is None else action
        if self.rng.random() < epsilon:
            return int(self.rng.integers(n_actions))
        assert seg is not None and depth is not None and target_t is not None
        policy = self.model.policy
        channel = policy.subgoal_channel(seg, th.as_tensor([k], device=self.model.device))
        with th.no_grad():
            q = policy.proxy(channel, depth) if self.low == "proxy" else policy.low(channel, depth, target_t)
        return int(q.argmax(dim=1)[0])


__all__ = ["HIGH_LEVELS", "LOW_LEVELS", "OPTION_ENDS", "DecomposedPolicy", "SubgoalMaps"]
